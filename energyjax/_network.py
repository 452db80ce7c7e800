r"""DC networks of components: sources, RL lines, bus capacitors and loads at nodes.

A network is a graph. At each node sits exactly one component that holds the node's
voltage as a state (a source, whose port capacitor it is, or a bus capacitor), a load
(a power demand $P_n(t)$, the load family's classes) and the ends of any number of
RL lines. The node voltage is the common effort of every port at the node, and
Kirchhoff's current law makes the flows into them sum to zero, so the port powers at a
node sum to zero and so do their reactive-power rates (Tellegen's theorem: the paper's
interconnection condition $\dot z_i^r = -\sum_j \dot z_j^r$).

A source is a plant of the single-component closed loop (`InverterRLC`, or a plant of
one's own whose port variable is the voltage) dropped in unchanged: its port input is
the power the rest of the network draws from its node, $r_n = v_n\,i_n^{net}$, with
$i_n^{net}$ the currents into the lines and the load. A source with a controller runs the
single loop's law with its node as its load (`NodeDraw`: $r$ and its first two rates,
what the neighbours' port powers sum to; ideal communication); one without holds its
plant's steady input at its reference (`Source.v_ref`, for `Source.nominal_load`).

State `y = {"x": (sources, plant states), "v": (buses,), "i": (lines,)}`, with
`"c": (sources, controller states)` and `"q": (sources, cost integrals)` where the sources
run controllers; the node voltages are gathered from the sources' port variables and the
buses' states.
"""

import dataclasses
from collections.abc import Mapping, Sequence

import diffrax as dfx
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from ._closed_loop import _PASSIVE, _QUAD, ClosedLoop, default_solver
from ._controllers import AbstractController
from ._controllers.energy import ExactSign, SlidingMode
from ._energy import PortPower
from ._loads import AbstractLoad, ConstantLoad, SigmoidStep
from ._plants import AbstractPlant, InverterRLC
from ._solution import Status, status_name
from ._solvers import Rodas5
from ._sparse import jacobian_sparsity
from ._tracing import trace_once
from ._validation import check_positive


class NetworkError(ValueError):
    """A network that cannot be built: names the node or line and what is wrong."""


class Line(eqx.Module):
    r"""An RL line from node `a` to node `b`: $L\,di/dt = v_a - v_b - R\,i$, the current
    $i$ flowing from `a` to `b` [Ω, H]."""

    a: str = eqx.field(static=True)
    b: str = eqx.field(static=True)
    R: jnp.ndarray
    L: jnp.ndarray

    def __check_init__(self):
        check_positive(f"Line {self.a}-{self.b} R (resistance, ohm)", self.R)
        check_positive(f"Line {self.a}-{self.b} L (inductance, H)", self.L)


@dataclasses.dataclass(frozen=True)
class Trip:
    """A line's resistance multiplied by `factor` from `t_start` to `t_end` [s] (a line
    trip: the default 100×; a disconnection: 1e4× and more), reached over `ramp` [s]
    (the breaker's opening time, default 1 ms: the energy laws feed the node draw's
    rates forward, and an instant step of the resistance makes them unbounded). One
    window per line."""

    a: str
    b: str
    t_start: float
    t_end: float = float("inf")
    factor: float = 100.0
    ramp: float = 1e-3


@dataclasses.dataclass(frozen=True)
class Sampled:
    """Sampled communication: what a source's controller receives from its node (the
    draw $r$ and its two rates, what the neighbours send) is sampled every `period` [s]
    and held (zero-order hold) until the next sample; the source's own state is measured
    continuously. With `extrapolate=True` the controller runs the held samples' Taylor
    polynomial forward instead (a first-order prediction of $r$)."""

    period: float
    extrapolate: bool = False

    def __post_init__(self):
        check_positive("Sampled.period (communication period, s)", self.period)


@dataclasses.dataclass(frozen=True)
class Ideal:
    r"""Ideal communication (the default, `communication=None`): every controller receives
    its node's draw $r$ at every instant and, with `rates=True`, its two rates, which the
    energy reference feeds forward (the reference's rates are built from $\dot r$ and
    $\ddot r$).
    `rates=False`: the draw alone, its rates taken as zero, as if it were constant; what
    that leaves out shows in `Network.law_residual(..., rates=False)`. On a network whose
    lines are stiff the rates are large at a disturbance and, fed forward, can drive the
    loop away (the networks guide)."""

    rates: bool = True

    def __post_init__(self):
        if not isinstance(self.rates, bool):
            raise TypeError(f"Ideal.rates must be a bool, got {self.rates!r}")


class _PowerOnly(eqx.Module):
    """The network's vector field with `Ideal(rates=False)`: a module, not a closure, so
    that another run of a network of the same structure reuses the compiled solve."""

    network: "Network"

    def __call__(self, t, y, args):
        return self.network.vector_field(t, y, args, rates=False)


class Source(eqx.Module):
    """A source at a node: a plant whose port variable is the node voltage (its
    `port_shared` is `"effort"`), with its output reference `v_ref` [V].

    With a `controller` (any controller of the single loop: `FeedbackLinearization`,
    `SlidingMode` with a boundary layer, `Proportional`, ...) the source runs it from its
    own state and its node's draw (see `Network`); without, it holds its plant's steady
    input for `v_ref` and the power `nominal_load` (a constant voltage command).
    `nominal_load` [W] also sets the initial state (`Network.initial_state`)."""

    plant: AbstractPlant
    v_ref: float = 80.0
    nominal_load: float = 1000.0
    controller: AbstractController | None = None

    def __check_init__(self):
        if not isinstance(self.plant, AbstractPlant):
            raise TypeError(f"Source.plant must be an AbstractPlant, got "
                            f"{type(self.plant).__name__}")
        if self.plant.port_shared != "effort":
            raise NetworkError(
                f"a source's plant must share its port effort (a voltage) with the node; "
                f"{type(self.plant).__name__} shares its {self.plant.port_shared}")
        c = self.controller
        if c is not None:
            if not isinstance(c, AbstractController):
                raise TypeError(f"Source.controller must be an energyjax controller or None, "
                                f"got {type(c).__name__}")
            if c.plant_type is not None and not isinstance(self.plant, c.plant_type):
                raise TypeError(f"{type(c).__name__} is written for {c.plant_type.__name__}, "
                                f"got plant {type(self.plant).__name__}")
            if isinstance(c, SlidingMode) and isinstance(c.switch, ExactSign):
                raise NotImplementedError(
                    "exact-sign SMC at a network's source: its two-phase (reaching, then "
                    "Filippov sliding) integration is built for the single loop; use a "
                    "boundary layer (TanhSwitch or SaturationSwitch)")

    def u(self, t):
        return self.plant.steady_input(self.v_ref, self.nominal_load) + 0.0 * t


class NodeDraw(AbstractLoad):
    r"""What a source's controller receives from its node: the power the rest of the
    network draws, $r$, and its first two rates at the instant `t0`, as the load of a
    single loop (`power(t)` is their Taylor polynomial about `t0`, exact with its first
    two derivatives there). With ideal communication these are the sums of what the
    neighbours at the node send (their port powers and rates)."""

    t0: jnp.ndarray
    r: jnp.ndarray
    r_dot: jnp.ndarray
    r_ddot: jnp.ndarray

    def power(self, t):
        s = t - self.t0
        return self.r + self.r_dot * s + 0.5 * self.r_ddot * s**2


def _stack(plants):
    return jax.tree.map(lambda *xs: jnp.stack(xs), *plants)


class NodeLoads(eqx.Module):
    """The nodes' loads, stacked by kind: the loads of one structure (class, fields and
    leaf shapes) are stacked into one and their powers evaluated by one `vmap`, instead
    of one trace per node, so that the traced vector field does not grow with the number
    of nodes. Loads whose leaves are not all arrays (a Python number may be used as a
    static value) are kept one by one. `loads` gives them back in node order."""

    groups: tuple  # a stacked load per kind, or a tuple of loads (kept one by one)
    stacked: tuple[bool, ...] = eqx.field(static=True)
    index: tuple[tuple[int, ...], ...] = eqx.field(static=True)  # node indices per group
    order: tuple[int, ...] = eqx.field(static=True)  # node k's position in the groups

    def __init__(self, loads: Sequence[AbstractLoad]):
        kinds: dict = {}
        for k, ld in enumerate(loads):
            leaves, treedef = jax.tree.flatten(ld)
            key = ("one", k)
            if all(eqx.is_array(x) for x in leaves):  # not Python numbers: they may be static
                try:
                    key = (treedef, tuple(np.shape(x) for x in leaves))
                    hash(key)
                except TypeError:  # an unhashable static field: kept on its own
                    key = ("one", k)
            kinds.setdefault(key, []).append(k)
        groups, stacked, index = [], [], []
        for key, idx in kinds.items():
            members = [loads[k] for k in idx]
            one_by_one = key[0] == "one"
            groups.append(tuple(members) if one_by_one else _stack(members))
            stacked.append(not one_by_one)
            index.append(tuple(idx))
        self.groups, self.stacked, self.index = tuple(groups), tuple(stacked), tuple(index)
        position = np.empty(len(loads), int)
        position[np.concatenate([np.asarray(i, int) for i in index]) if index else []] = (
            np.arange(len(loads)))
        self.order = tuple(int(p) for p in position)

    @property
    def loads(self) -> tuple[AbstractLoad, ...]:
        out = [None] * len(self.order)
        for g, st, idx in zip(self.groups, self.stacked, self.index):
            for j, k in enumerate(idx):
                out[k] = jax.tree.map(lambda x, j=j: x[j], g) if st else g[j]
        return tuple(out)

    def power(self, t):
        """Every node's load power at `t`, in node order."""
        parts = [jax.vmap(lambda ld: ld.power(t))(g) if st
                 else jnp.stack([ld.power(t) for ld in g])
                 for g, st in zip(self.groups, self.stacked)]
        for p, idx in zip(parts, self.index):
            if p.shape != (len(idx),):
                raise NetworkError(f"the loads at node indices {list(idx[:5])} have powers "
                                   f"of shape {p.shape[1:]}; a load's power must be a scalar")
        return jnp.concatenate(parts)[np.asarray(self.order)]


class Network(eqx.Module):
    r"""A DC network: `nodes` (names), `sources` and `buses` (node → `Source` or bus
    capacitance [F]), `lines` (`Line`s between nodes) and `loads` (node → `AbstractLoad`,
    a power demand; nodes without one draw nothing).

    Refused at construction, with the node or line named: a node with no component
    holding its voltage or with two (a source and a bus capacitor: the model would be
    algebraic or over-determined), a line to an unknown node or to itself, two lines
    between the same nodes, a node with no path to a source, sources of different plant
    types (they are vmapped together).
    """

    nodes: tuple[str, ...] = eqx.field(static=True)
    source_nodes: tuple[str, ...] = eqx.field(static=True)
    bus_nodes: tuple[str, ...] = eqx.field(static=True)
    line_ends: tuple[tuple[str, str], ...] = eqx.field(static=True)
    sources: Source  # stacked over the sources (one plant type)
    bus_C: jnp.ndarray
    line_R: jnp.ndarray
    line_L: jnp.ndarray
    node_loads: NodeLoads  # the nodes' loads, stacked by kind (`loads`: one per node)
    source_index: tuple[int, ...] = eqx.field(static=True)  # node index of each source
    bus_index: tuple[int, ...] = eqx.field(static=True)
    line_a: tuple[int, ...] = eqx.field(static=True)  # node index of each line's ends
    line_b: tuple[int, ...] = eqx.field(static=True)
    trip_start: jnp.ndarray  # (lines,): each line's trip window and factor (`Trip`)
    trip_end: jnp.ndarray
    trip_factor: jnp.ndarray
    trip_ramp: jnp.ndarray

    def __init__(self, nodes: Sequence[str], sources: Mapping[str, Source],
                 buses: Mapping[str, float], lines: Sequence[Line],
                 loads: Mapping[str, AbstractLoad] | None = None, trips: Sequence[Trip] = ()):
        nodes = tuple(str(n) for n in nodes)
        loads = dict(loads or {})
        _validate(nodes, sources, buses, lines, loads)
        index = {n: k for k, n in enumerate(nodes)}
        self.nodes = nodes
        self.source_nodes = tuple(n for n in nodes if n in sources)
        self.bus_nodes = tuple(n for n in nodes if n in buses)
        self.line_ends = tuple((ln.a, ln.b) for ln in lines)
        self.sources = _stack([sources[n] for n in self.source_nodes])
        self.bus_C = jnp.asarray([float(buses[n]) for n in self.bus_nodes], float)
        self.line_R = jnp.asarray([ln.R for ln in lines], float)
        self.line_L = jnp.asarray([ln.L for ln in lines], float)
        self.node_loads = NodeLoads([loads.get(n, ConstantLoad(0.0)) for n in nodes])
        self.source_index = tuple(index[n] for n in self.source_nodes)
        self.bus_index = tuple(index[n] for n in self.bus_nodes)
        self.line_a = tuple(index[ln.a] for ln in lines)
        self.line_b = tuple(index[ln.b] for ln in lines)
        windows = _trip_windows(self.line_ends, trips)
        self.trip_start, self.trip_end, self.trip_factor, self.trip_ramp = (
            jnp.asarray(w, float).reshape(len(lines)) for w in zip(*windows)) if lines else (
            jnp.zeros(0), jnp.zeros(0), jnp.zeros(0), jnp.zeros(0))

    @property
    def _source_index(self):
        return np.asarray(self.source_index, int)

    @property
    def _bus_index(self):
        return np.asarray(self.bus_index, int)

    @property
    def _a(self):
        return np.asarray(self.line_a, int)

    @property
    def _b(self):
        return np.asarray(self.line_b, int)

    @property
    def loads(self) -> tuple[AbstractLoad, ...]:
        """Each node's load, in `nodes` order."""
        return self.node_loads.loads

    @property
    def plant(self):
        """The sources' plants, stacked (one leading axis over the sources)."""
        return self.sources.plant

    @property
    def controlled(self) -> bool:
        """Whether the sources run controllers (all of them or none)."""
        return self.sources.controller is not None

    def _loops(self, t, draw):
        """The sources' single loops (stacked), each with its node's draw as its load
        (`draw`: a `NodeDraw` whose rates have one entry per source)."""

        def make(s, d):
            return ClosedLoop(s.plant, d, s.controller, ConstantLoad(0.0),
                              jnp.asarray(s.v_ref, float), jnp.zeros(()))

        return jax.vmap(make, in_axes=(0, NodeDraw(None, 0, 0, 0)))(self.sources, draw)

    def line_resistance(self, t):
        r"""The lines' resistances at `t`, their trips (`Trip`) applied [Ω]: a line's
        resistance is multiplied by $f^{w(t)}$, $w$ rising from 0 to 1 over `ramp`
        seconds from `t_start` and falling back from `t_end` (a smoothstep: $w$ and its
        rate are continuous)."""
        def rise(t0):
            s = jnp.clip((t - jnp.where(jnp.isfinite(t0), t0, 0.0)) / self.trip_ramp, 0.0, 1.0)
            return jnp.where(jnp.isfinite(t0), s * s * (3.0 - 2.0 * s), 0.0)

        w = rise(self.trip_start) - rise(self.trip_end)
        return self.line_R * self.trip_factor**w

    @property
    def incidence(self) -> np.ndarray:
        """`(nodes, lines)` booleans: whether each line ends at each node."""
        out = np.zeros((len(self.nodes), len(self.line_ends)), bool)
        out[self._a, np.arange(len(self.line_ends))] = True
        out[self._b, np.arange(len(self.line_ends))] = True
        return out

    def line_index(self, a, b) -> int:
        """The index of the line between nodes `a` and `b` (either way round)."""
        for k, ends in enumerate(self.line_ends):
            if set(ends) == {a, b}:
                return k
        raise NetworkError(f"no line between {a!r} and {b!r}")

    def with_load(self, node, load: AbstractLoad):
        """This network with `load` added to `node`'s load (their sum)."""
        if node not in self.nodes:
            raise NetworkError(f"with_load: unknown node {node!r}")
        if not isinstance(load, AbstractLoad):
            raise NetworkError(f"with_load: the load at {node!r} must be an AbstractLoad, got "
                               f"{type(load).__name__}")
        k = self.nodes.index(node)
        return self._with_loads(self.loads[:k] + (self.loads[k] + load,) + self.loads[k + 1:])

    def _with_loads(self, loads):
        return eqx.tree_at(lambda n: n.node_loads, self, NodeLoads(loads))

    def with_load_steps(self, amplitude, t_step, rate=200.0):
        """This network with a `SigmoidStep(amplitude[k], t_step[k], rate)` added to the
        load of every node k (`amplitude` [W], `t_step` [s]: one entry per node; traced
        values are fine, as under vmap)."""
        return self._with_loads(tuple(ld + SigmoidStep(amplitude[k], t_step[k], rate)
                                      for k, ld in enumerate(self.loads)))

    def reference_voltages(self, v_nominal=None) -> np.ndarray:
        """Each node's voltage reference: its source's `v_ref`, or at a bus `v_nominal`
        (default: the mean of the sources' references) [V]."""
        v_src = np.asarray(self.sources.v_ref, float)
        refs = np.full(len(self.nodes), np.mean(v_src) if v_nominal is None else float(v_nominal))
        refs[self._source_index] = v_src
        return refs

    def with_trip(self, a, b, t_start, t_end=float("inf"), factor=100.0, ramp=1e-3):
        """This network with the line `a`–`b` tripped (`Trip`); replaces its window."""
        return self._with_windows([self.line_index(a, b)], t_start, t_end, factor, ramp)

    def unplug(self, node, t_start, t_end=float("inf"), factor=1e4, ramp=1e-3):
        """This network with `node` (its source or bus and its load) cut off from its
        neighbours from `t_start` to `t_end` [s]: the resistance of every line at it
        multiplied by `factor` (default 1e4: 0.2 Ω becomes 2 kΩ) over `ramp` [s], then
        restored (the replug, over `ramp` too)."""
        if node not in self.nodes:
            raise NetworkError(f"unplug: unknown node {node!r}")
        idx = [k for k, ends in enumerate(self.line_ends) if node in ends]
        if not idx:
            raise NetworkError(f"unplug: node {node!r} has no line")
        return self._with_windows(idx, t_start, t_end, factor, ramp)

    def _with_windows(self, idx, t_start, t_end, factor, ramp):
        _check_window(f"trip of line(s) {[self.line_ends[k] for k in idx]}", t_start, t_end,
                      factor, ramp)
        idx = np.asarray(idx, int)
        return eqx.tree_at(
            lambda n: (n.trip_start, n.trip_end, n.trip_factor, n.trip_ramp), self,
            (self.trip_start.at[idx].set(t_start), self.trip_end.at[idx].set(t_end),
             self.trip_factor.at[idx].set(factor), self.trip_ramp.at[idx].set(ramp)))

    # -- the physics ------------------------------------------------------------------
    def voltages(self, y):
        """Node voltages, in `nodes` order."""
        v_src = jax.vmap(lambda p, x: p.port_variable(x))(self.plant, y["x"])
        v = jnp.zeros(len(self.nodes))
        return v.at[self._source_index].set(v_src).at[self._bus_index].set(y["v"])

    def load_powers(self, t):
        """Every node's load power at `t` [W], in `nodes` order."""
        return self.node_loads.power(t)

    def net_currents(self, t, y):
        """$i_n^{net}$: the current the lines and the load draw from each node."""
        v = self.voltages(y)
        n = len(self.nodes)
        out = (jax.ops.segment_sum(y["i"], self._a, n)
               - jax.ops.segment_sum(y["i"], self._b, n))
        return out + self.load_powers(t) / v

    def draws(self, t, y):
        r"""$r$ at every source: the power its node's lines and load draw, $v\,i^{net}$."""
        v = self.voltages(y)
        return v[self._source_index] * self.net_currents(t, y)[self._source_index]

    def source_inputs(self, t, y=None, held=None):
        """The sources' applied inputs: their controllers' (which may read the node's
        draw, not its rates; `held`: the draw as sampled, `received`), or the constant
        commands."""
        if not self.controlled:
            return jax.vmap(lambda s: s.u(t))(self.sources)
        if held is None:
            r = self.draws(t, y)
            draw = NodeDraw(t, r, jnp.zeros_like(r), jnp.zeros_like(r))
        else:
            draw = self.received(t, held)
        loops = self._loops(t, draw)
        return jax.vmap(lambda lp, x, c: lp.applied_input(t, x, c)[0])(loops, y["x"], y["c"])

    def physics(self, t, y, u):
        """The rates of the plants, buses and lines for the sources' inputs `u`."""
        v = self.voltages(y)
        i_net = self.net_currents(t, y)
        r = v[self._source_index] * i_net[self._source_index]
        x_dot = jax.vmap(lambda p, x, u, r: p.vector_field(x, u, r, jnp.zeros_like(r)))(
            self.plant, y["x"], u, r)
        v_dot = -i_net[self._bus_index] / self.bus_C
        i_dot = (v[self._a] - v[self._b] - self.line_resistance(t) * y["i"]) / self.line_L
        return {"x": x_dot, "v": v_dot, "i": i_dot}

    def draw_rates(self, t, y, u):
        r"""`NodeDraw`'s $(r, \dot r, \ddot r)$ at every source, by `jax.jvp` of the draws
        along the physics with the inputs `u` held: $\ddot r$ needs the plants' and lines'
        rates but not $\dot u$, as long as a source's port voltage rate does not depend on
        its input (true of the RLC: $C\dot v = i_1 - i^{net}$)."""
        phys = {k: y[k] for k in ("x", "v", "i")}
        t = jnp.asarray(t, float)

        def first(t, yp):
            return jax.jvp(self.draws, (t, yp), (jnp.ones_like(t), self.physics(t, yp, u)))

        (r, r_dot), (_, r_ddot) = jax.jvp(first, (t, phys),
                                          (jnp.ones_like(t), self.physics(t, phys, u)))
        return NodeDraw(t, r, r_dot, r_ddot)

    @staticmethod
    def received(t, held):
        """What the controllers receive at `t` from a draw `held` since its sample (a
        `NodeDraw`): under a zero-order hold the held values (`held.t0` is NaN: they are
        read as the draw and its rates at `t`); else their Taylor polynomial from the
        sample time."""
        return eqx.tree_at(lambda d: d.t0, held, jnp.where(jnp.isnan(held.t0), t, held.t0))

    @trace_once  # traced once per solve, not at every place a step needs it
    def vector_field(self, t, y, args=None, *, rates=True):
        """The network's rates. `args`: `None` (ideal communication: each controller
        receives its node's draw and, with `rates`, its rates at `t`; `Ideal`), or the
        `NodeDraw` sampled and held (`Sampled`; see `received`)."""
        u = self.source_inputs(t, y, args)
        out = self.physics(t, y, u)
        if not self.controlled:
            return out
        if args is not None:
            draw = self.received(t, args)
        elif rates:
            draw = self.draw_rates(t, y, u)
        else:
            r = self.draws(t, y)
            draw = NodeDraw(jnp.asarray(t, float), r, jnp.zeros_like(r), jnp.zeros_like(r))
        loops = self._loops(t, draw)
        rates = jax.vmap(lambda lp, x, c, q: lp.vector_field(t, {"x": x, "c": c, "q": q}, None))(
            loops, y["x"], y["c"], y["q"])
        return dict(out, c=rates["c"], q=rates["q"])

    def control_quantities(self, t, y, held=None):
        """Each source's `ControlQuantities` (its energy, the reference from its node's
        draw, the neighbours' Q̇ it receives), stacked: with its true draw and rates at
        `t`, at the inputs the controllers apply (with `held`, from the sampled draw)."""
        u = self.source_inputs(t, y, held)
        loops = self._loops(t, self.draw_rates(t, y, u))
        return jax.vmap(lambda lp, x, u: lp.control_quantities(t, x, u))(loops, y["x"], u)

    @trace_once  # one compile for eager calls too (op by op, its jvps took seconds)
    def law_residual(self, t, y, held=None, *, rates=True):
        r"""Each energy-law source's $\dot Q^m$ as its node sees it: $\ddot e + $ the law's
        feedback, with $e = E - E^{ref}$ from the true draw and $\ddot e$ by `jax.jvp`
        along the network's dynamics (`held`: the sampled draw the controllers use). The
        law makes $\ddot e$ = −feedback from what it receives, so this is zero to
        round-off with ideal communication; under sampling it is the paper's estimation
        error absorbed into $\dot z^m$, the term its FBLC condition
        ($|\dot Q^m| \le K_2 |p - p^{ref}|$) and SMC reaching bound ($M_\circ > |\dot Q^m|$)
        are about. `rates=False`: the controllers received the draw without its rates
        (`Ideal(rates=False)`)."""
        if not self.controlled or not self.sources.controller.uses_energy_map:
            raise TypeError("law_residual needs energy laws (FBLC, SMC) at the sources")
        t = jnp.asarray(t, float)

        def e_rate(t, y):
            q = self.control_quantities(t, y, held)
            return q.p - q.p_ref

        e_dot, e_ddot = jax.jvp(e_rate, (t, y),
                                (jnp.ones_like(t), self.vector_field(t, y, held, rates=rates)))
        q = self.control_quantities(t, y, held)
        fb = jax.vmap(lambda c, q: c.feedback(q))(self.sources.controller, q)
        return e_ddot + fb

    # -- what the ports see -----------------------------------------------------------
    def port_powers(self, t, y):
        r"""Every port's `PortPower` (into its component, from the node), by
        `jax.jvp` of each component's effort and flow along the network's dynamics:
        `{"source": (sources,), "bus": (buses,), "load": (nodes,), "line_a": (lines,),
        "line_b": (lines,)}`. At every node they sum to zero (`node_balance`)."""
        y_dot = self.vector_field(t, y)
        t = jnp.asarray(t, float)

        def ports(t, y):
            v = self.voltages(y)
            dyn = self.vector_field(t, y)
            # the source's port as its plant defines it, at the power the node draws
            r = self.draws(t, y)
            vs, i_src = jax.vmap(lambda p, x, xd, r: p.load_port(x, xd, r))(
                self.plant, y["x"], dyn["x"], r)
            cap = self.bus_C * dyn["v"]
            i_load = self.load_powers(t) / v
            return dict(source=(vs, i_src), bus=(y["v"], cap), load=(v, i_load),
                        line_a=(v[self._a], y["i"]), line_b=(v[self._b], -y["i"]))

        tangent = (jnp.ones_like(t), y_dot)
        out, d = jax.jvp(ports, (t, y), tangent)
        return {k: PortPower(P=e * f, Qdot=e * d[k][1] - f * d[k][0], Pt=d[k][0] * d[k][1])
                for k, (e, f) in out.items()}

    def node_balance(self, t, y):
        r"""Per node, the sums of the port powers $P$, of their reactive-power rates
        $\dot Q$ and of the tangent powers $P_t$ of every port at the node: `(3, nodes)`;
        zero to round-off by Kirchhoff's current law and its time derivative."""
        pp = self.port_powers(t, y)
        n = len(self.nodes)
        nodes = dict(source=self._source_index, bus=self._bus_index,
                     load=np.arange(n), line_a=self._a, line_b=self._b)
        total = jnp.zeros((3, n))
        for k, idx in nodes.items():
            vals = jnp.stack([pp[k].P, pp[k].Qdot, pp[k].Pt])
            total = total + jax.vmap(lambda q: jax.ops.segment_sum(q, idx, n))(vals)
        return total

    def stored_energy(self, y):
        """Energy in the sources' plants, the bus capacitors and the lines [J]."""
        e_src = jax.vmap(lambda p, x: 0.5 * x @ p.inertia(x) @ x)(self.plant, y["x"])
        return (jnp.sum(e_src) + 0.5 * jnp.sum(self.bus_C * y["v"] ** 2)
                + 0.5 * jnp.sum(self.line_L * y["i"] ** 2))

    def power_terms(self, t, y):
        r"""`(supplied, dissipated, consumed)`: the sources' input power $\sum u\,f^u$,
        the losses in the sources and lines, and the loads' power; along the dynamics
        $\dot E$ = supplied − dissipated − consumed."""
        u = self.source_inputs(t, y)
        x_dot = self.physics(t, y, u)["x"]

        def supplied(p, x, xd, u):
            e, f = p.control_port(x, xd, u)
            return jnp.sum(e * f)

        sup = jax.vmap(supplied)(self.plant, y["x"], x_dot, u)
        # the sources' dissipation D = x^T B x / 2 (RLC: R i1^2) and the lines' R i^2
        diss = jnp.sum(jax.vmap(lambda p, x: 0.5 * x @ p.dissipation(x) @ x)(
            self.plant, y["x"])) + jnp.sum(self.line_resistance(t) * y["i"] ** 2)
        return jnp.sum(sup), diss, jnp.sum(self.load_powers(t))

    def equilibrium(self, t=0.0):
        """The steady state for the loads at time `t` with every source's node at its
        `v_ref`: the bus voltages solve Kirchhoff's current law with the constant-power
        loads (Newton, `optimistix`), the lines carry (v_a − v_b)/R and each source's plant
        is at its equilibrium for the power its node draws. Raises `NetworkError` where
        no such state is found (loads beyond what the lines can carry); traced (under
        vmap or jit) the bus voltages are NaN instead, and a run from them ends
        `nonfinite`."""
        v_src = jnp.asarray(self.sources.v_ref, float)
        n, a, b = len(self.nodes), self._a, self._b
        P = self.load_powers(t)
        R = self.line_resistance(t)

        def volts(vb):
            return jnp.zeros(n).at[self._source_index].set(v_src).at[self._bus_index].set(vb)

        def currents(v):
            i = (v[a] - v[b]) / R
            i_net = jax.ops.segment_sum(i, a, n) - jax.ops.segment_sum(i, b, n) + P / v
            return i, i_net

        vb = jnp.full(len(self.bus_nodes), jnp.mean(v_src))
        if len(self.bus_nodes):
            sol = optx.root_find(lambda vb, _: currents(volts(vb))[1][self._bus_index],
                                 optx.Newton(rtol=1e-12, atol=1e-9), vb, throw=False)
            ok = ((sol.result == optx.RESULTS.successful) & jnp.all(jnp.isfinite(sol.value))
                  & jnp.all(sol.value > 0))
            try:
                concrete = bool(ok)
            except jax.errors.ConcretizationTypeError:  # traced (a batch of networks):
                vb = jnp.where(ok, sol.value, jnp.nan)  # NaN, and the run ends nonfinite
            else:
                if not concrete:
                    raise NetworkError(
                        f"no steady state at t = {float(t)}: Kirchhoff's current law at the "
                        "bus nodes has no solution from the sources' references (the loads "
                        "may be beyond what the lines can carry)")
                vb = sol.value
        v = volts(vb)
        i, i_net = currents(v)
        r = v[self._source_index] * i_net[self._source_index]
        x = jax.vmap(lambda p, y, r: p.equilibrium(y, r))(self.plant, v_src, r)
        return {"x": x, "v": vb, "i": i}, r

    def sparse_solver(self, y=None, *, probes=3, lu="xla", dense_root=None):
        r"""`Rodas5` with this network's sparse Jacobian: its pattern detected at and around
        `y` (default `initial_state()`, `jacobian_sparsity`), probed by `colours + 1` jvps
        and factorised once per step (`lu`: `"xla"`, inside the compiled step, or
        `"superlu"`, SciPy's, with pivoting, on the host; `dense_root`: with `"xla"`, the
        top of the elimination tree, up to this many states, factorised as one dense block
        with partial pivoting, 0 for none, by default by size: `JacobianSparsity`). A step
        then costs about linear in the number of components instead of the dense
        $O(n^3)$: with `"xla"` it cost about the dense default's at 10 nodes and 4-10x
        less from 100 on, at a slightly longer compile (BENCHMARKS.md). Detect once per
        network structure and pass the solver to every run of it (`simulate_network`'s
        `solver`): the pattern holds for other parameters, loads and states."""
        y = self.initial_state() if y is None else y
        return Rodas5(passive=_PASSIVE, sparsity=jacobian_sparsity(
            self.vector_field, 0.0, y, passive=_PASSIVE, probes=probes, lu=lu,
            dense_root=dense_root))

    def initial_state(self, t=0.0):
        """The network at its steady state for the loads at `t` (`equilibrium`), each
        source's controller state at its plant's steady input there."""
        y, r = self.equilibrium(t)
        if self.controlled:
            u0 = jax.vmap(lambda p, y, r: p.steady_input(y, r))(
                self.plant, jnp.asarray(self.sources.v_ref, float), r)
            zero = jnp.zeros_like(r)
            loops = self._loops(t, NodeDraw(t, r, zero, zero))
            y["c"] = jax.vmap(lambda lp, x, u: lp.controller.init_state(lp.controller_view, x, u))(
                loops, y["x"], u0)
            y["q"] = jnp.zeros((len(self.source_nodes), len(loops.quadrature_names)))
        return y


def _validate(nodes, sources, buses, lines, loads):
    if len(set(nodes)) != len(nodes):
        dup = sorted({n for n in nodes if nodes.count(n) > 1})
        raise NetworkError(f"node names must be unique, {dup} appear twice")
    known = set(nodes)
    for kind, mapping in (("source", sources), ("bus capacitor", buses), ("load", loads)):
        for n in mapping:
            if n not in known:
                raise NetworkError(f"{kind} at unknown node {n!r}")
    for n in nodes:
        if n in sources and n in buses:
            raise NetworkError(f"node {n!r} has a source and a bus capacitor: exactly one "
                               "component holds a node's voltage")
        if n not in sources and n not in buses:
            raise NetworkError(f"node {n!r} has no capacitance (no source, no bus "
                               "capacitor): its voltage would be algebraic")
    for n, c in buses.items():
        if not (np.isfinite(float(c)) and float(c) > 0):
            raise NetworkError(f"bus capacitor at node {n!r} must be > 0 F, got {c!r}")
    for n, ld in loads.items():
        if not isinstance(ld, AbstractLoad):
            raise NetworkError(f"load at node {n!r} must be an AbstractLoad, got "
                               f"{type(ld).__name__}")
    if not sources:
        raise NetworkError("a network needs at least one source")
    types = {type(s.plant) for s in sources.values()}
    if len(types) > 1:
        raise NetworkError(f"sources must share one plant type, got "
                           f"{sorted(t.__name__ for t in types)}")
    seen = set()
    adj = {n: set() for n in nodes}
    for k, ln in enumerate(lines):
        if not isinstance(ln, Line):
            raise NetworkError(f"lines[{k}] must be a Line, got {type(ln).__name__}")
        for end in (ln.a, ln.b):
            if end not in known:
                raise NetworkError(f"line {ln.a}-{ln.b} ends at unknown node {end!r}")
        if ln.a == ln.b:
            raise NetworkError(f"line {ln.a}-{ln.b} connects node {ln.a!r} to itself")
        key = frozenset((ln.a, ln.b))
        if key in seen:
            raise NetworkError(f"two lines between {ln.a!r} and {ln.b!r}: give one line "
                               "with their parallel impedance")
        seen.add(key)
        adj[ln.a].add(ln.b)
        adj[ln.b].add(ln.a)
    reached, frontier = set(sources), list(sources)
    while frontier:
        for m in adj[frontier.pop()]:
            if m not in reached:
                reached.add(m)
                frontier.append(m)
    unreached = [n for n in nodes if n not in reached]
    if unreached:
        raise NetworkError(f"node {unreached[0]!r} has no path to a source"
                           + (f" (nor {len(unreached) - 1} more)" if len(unreached) > 1 else ""))


class NetworkSolution(eqx.Module):
    """What `simulate_network` returns: the save times `ts`, the states `ys` (the
    network's state dict, a leading time axis), the solver's `result` (a
    `diffrax.RESULTS`; a sampled run reports its first failing period's, and saves NaN
    from there on), `stats` (`num_steps`, accepted and rejected, summed), `status` (a
    `Status` code: `PORT_COLLAPSE` where a node's voltage fell to `map_tol`,
    `SINGULAR_CONTROL_MAP` where an energy-law source's map back reached its
    singularity, RLC: i1 = 0; the run stops there), `t_end` and `node` (the index of
    the node that stopped it, −1 if none; `describe` says it in words) and, for a
    sampled run, `held`: the `NodeDraw` the controllers held at each saved instant (what
    `Network.law_residual` and `vector_field` take as `held`/`args`)."""

    ts: jnp.ndarray
    ys: dict
    result: dfx.RESULTS
    stats: dict
    status: jnp.ndarray  # a `Status` code
    t_end: jnp.ndarray  # where the run ended (t1, or where it stopped)
    node: jnp.ndarray  # index into `nodes` of the node that stopped it (-1: none)
    held: NodeDraw | None = None  # sampled runs: the draw the controllers held at each ts

    def describe(self, network) -> str:
        """`"ok"`, or what stopped the run, at which node and when (one sample)."""
        code = int(self.status)
        if code == Status.OK:
            return "ok"
        where = f" at node {network.nodes[int(self.node)]}" if int(self.node) >= 0 else ""
        return f"{status_name(code)}{where}, t = {float(self.t_end):.6g} s"


def simulate_network(network: Network, y0, t1, *, ts=None, rtol=1e-8, atol=1e-8,
                     solver=None, max_steps=100_000, communication=None,
                     saves_per_period=1, map_tol=1e-3, adjoint=None) -> NetworkSolution:
    """Integrate `network` from `y0` over [0, `t1`] (diffrax; by default the single loop's
    `Rodas5`, linearly implicit: diffrax's Kvaerno5, whose Newton iterations diverge on
    these stiff lines, left a network with energy laws at rest blowing up within 0.2 s).

    - `communication`: `None` (ideal: every controller receives its node's draw and rates
      at every instant), `Ideal(rates=False)` (the draw without its rates), or
      `Sampled(period)`: they are sampled every period and held,
      the run is integrated period by period (each `max_steps`) and saved
      `saves_per_period` times per period, evenly, the last at its end (`ts` must then be
      `None`).
    - `ts`: the save times (default 201 points).
    - Line trips (`Trip`, `Network.unplug`) are steps the solver is told about.
    - The run stops, with its `status`, at the end of the step where a node's voltage
      or (energy laws) a source's map-back margin falls below `map_tol`.
    - A second run of a network of the same structure (other parameters, loads, initial
      state or horizon) reuses the compiled solve; a sampled run's period count is
      static, so another horizon or period compiles anew.
    - `solver`: `network.sparse_solver()` for a sparse Jacobian and LU (faster per step
      from 100 nodes on, compiles a little longer; the dense Rodas5 by default).
    - `adjoint`: the solve's (each period's, when sampled), for gradients: default
      diffrax's `RecursiveCheckpointAdjoint`, `diffrax.ForwardMode()` for jvp."""
    check_positive("map_tol (singular-map margin)", map_tol)
    event = dfx.Event(_events(network, map_tol))
    solver = default_solver() if solver is None else solver
    starts = jnp.concatenate([network.trip_start, network.trip_end])
    jumps = jnp.concatenate([starts, starts + jnp.concatenate([network.trip_ramp] * 2)])
    try:  # no trips (every window at infinity): no jump times
        tripped = bool(jnp.any(jnp.isfinite(starts)))
    except jax.errors.ConcretizationTypeError:  # a batch of trips
        tripped = True
    jumps = jnp.where(jnp.isfinite(jumps), jumps, float(t1) + 1.0)
    controller = dfx.PIDController(rtol=rtol, atol=atol, jump_ts=jumps if tripped else None)
    term = dfx.ODETerm(network.vector_field)
    if isinstance(communication, Ideal):
        if not communication.rates:
            term = dfx.ODETerm(_PowerOnly(network))
        communication = None
    if communication is not None:
        if not isinstance(communication, Sampled):
            raise TypeError(f"communication must be None or Ideal (ideal) or Sampled, got "
                            f"{type(communication).__name__}")
        if ts is not None:
            raise ValueError("a sampled run is saved at its sample times: leave ts=None")
        if network.controlled is False:
            raise ValueError("sampled communication needs sources with controllers")
        if not (isinstance(saves_per_period, int) and saves_per_period >= 1):
            raise ValueError(f"saves_per_period must be an int >= 1, got {saves_per_period!r}")
        return _simulate_sampled(network, y0, solver, controller, float(t1), communication,
                                 max_steps, saves_per_period, float(map_tol),
                                 dfx.RecursiveCheckpointAdjoint() if adjoint is None else adjoint)
    ts = jnp.linspace(0.0, t1, 201) if ts is None else jnp.asarray(ts, float)
    # t0 and t1 as arrays: traced, so that another horizon reuses the compiled solve
    sol = dfx.diffeqsolve(term, solver, jnp.zeros(()), jnp.asarray(t1, float), None, y0,
                          saveat=dfx.SaveAt(subs=[dfx.SubSaveAt(ts=ts), dfx.SubSaveAt(t1=True)]),
                          stepsize_controller=controller, max_steps=max_steps, event=event,
                          throw=False,
                          adjoint=dfx.RecursiveCheckpointAdjoint() if adjoint is None else adjoint)
    stats = {k: sol.stats[k] for k in _STATS}
    status, t_end, node = _status(network, sol)
    return NetworkSolution(sol.ts[0], sol.ys[0], sol.result, stats, status, t_end, node)


_STATS = ("num_steps", "num_accepted_steps", "num_rejected_steps")


def _margins(network, y):
    """`(port, map)` margins per node: every node's voltage, and at the sources under
    energy laws the plant's map-back margin (elsewhere +inf)."""
    n = len(network.nodes)
    port = jnp.full(n, jnp.inf).at[network._source_index].set(
        jax.vmap(lambda p, x: p.port_margin(x))(network.plant, y["x"])).at[
        network._bus_index].set(y["v"])
    mapm = jnp.full(n, jnp.inf)
    if network.controlled and network.sources.controller.uses_energy_map:
        mapm = mapm.at[network._source_index].set(
            jax.vmap(lambda p, x: p.map_margin(x))(network.plant, y["x"]))
    return port, mapm


class _Margin(eqx.Module):
    """A stop condition of `simulate_network`: a module (not a closure), so that a second
    run of a network of the same structure reuses the compiled solve."""

    network: "Network"
    map_tol: float
    which: int = eqx.field(static=True)  # 0: a node's voltage, 1: a source's map back

    def __call__(self, t, y, args, **kwargs):
        return jnp.any(_margins(self.network, y)[self.which] < self.map_tol)


def _events(network, map_tol):
    return {"port": _Margin(network, map_tol, 0), "map": _Margin(network, map_tol, 1)}


def _status(network, sol):
    """`(status, t_end, node)` of a solve saved with `SubSaveAt(ts)`, `SubSaveAt(t1)`."""
    y_end = jax.tree.map(lambda a: a[-1], sol.ys[1])
    t_end = sol.ts[1][-1]
    port, mapm = _margins(network, y_end)
    status = jnp.where(sol.result == dfx.RESULTS.successful, Status.OK,
                       jnp.where(sol.result == dfx.RESULTS.max_steps_reached,
                                 Status.OUT_OF_STEPS, Status.SOLVER_FAILED))
    status = jnp.where(sol.result == dfx.RESULTS.nonfinite, Status.NONFINITE, status)
    hit = sol.result == dfx.RESULTS.event_occurred
    status = jnp.where(hit & sol.event_mask["port"], Status.PORT_COLLAPSE, status)
    status = jnp.where(hit & sol.event_mask["map"], Status.SINGULAR_CONTROL_MAP, status)
    finite = jnp.all(jnp.array([jnp.all(jnp.isfinite(a)) for a in jax.tree.leaves(y_end)]))
    status = jnp.where(finite | (status != Status.OK), status, Status.NONFINITE)
    node = jnp.where(status == Status.PORT_COLLAPSE, jnp.argmin(port),
                     jnp.where(status == Status.SINGULAR_CONTROL_MAP, jnp.argmin(mapm), -1))
    return status, t_end, node


@eqx.filter_jit
def _simulate_sampled(network, y0, solver, controller, t1, comm, max_steps, m, map_tol, adjoint):
    # jitted as a whole (with the period count static) so that a second run of a network
    # of the same structure reuses the compiled scan
    term = dfx.ODETerm(network.vector_field)
    event = dfx.Event(_events(network, map_tol))
    n = max(1, int(np.ceil(t1 / comm.period - 1e-9)))
    grid = jnp.minimum(jnp.arange(n + 1) * comm.period, t1)
    frac = jnp.arange(1, m + 1) / m
    keys = _STATS

    def period(carry, k):
        y, result, stats, status, t_stop, node = carry
        ok = status == Status.OK
        t0 = grid[k]
        t_end = jnp.where(ok, grid[k + 1], t0)  # after a failure: empty periods
        d = network.draw_rates(t0, y, network.source_inputs(t0, y))
        held = d if comm.extrapolate else eqx.tree_at(lambda d: d.t0, d, jnp.full((), jnp.nan))
        sol = dfx.diffeqsolve(
            term, solver, t0, t_end, None, y, args=held,
            saveat=dfx.SaveAt(subs=[dfx.SubSaveAt(ts=t0 + frac * (t_end - t0)),
                                    dfx.SubSaveAt(t1=True)]),
            stepsize_controller=controller, max_steps=max_steps, event=event, throw=False,
            adjoint=adjoint)
        st, te, nd = _status(network, sol)
        good = ok & (st == Status.OK)
        result = dfx.RESULTS.where(ok, sol.result, result)
        status, t_stop, node = (jnp.where(ok, st, status), jnp.where(ok, te, t_stop),
                                jnp.where(ok, nd, node))
        stats = {k: stats[k] + sol.stats[k] for k in keys}
        saved = jax.tree.map(lambda a: jnp.where(good, a, jnp.nan), sol.ys[0])
        y1 = jax.tree.map(lambda a, b: jnp.where(good, a[-1], b), sol.ys[0], y)
        held_m = jax.tree.map(lambda a: jnp.broadcast_to(a, (m,) + a.shape), held)
        return (y1, result, stats, status, t_stop, node), (saved, held_m)

    zero = jnp.zeros((), int)
    init = (y0, dfx.RESULTS.successful, {k: zero for k in keys}, jnp.asarray(Status.OK),
            jnp.asarray(t1, float), jnp.asarray(-1))
    (_, result, stats, status, t_stop, node), (ys, held) = jax.lax.scan(period, init,
                                                                        jnp.arange(n))
    flat = lambda a: a.reshape((n * m,) + a.shape[2:])  # noqa: E731
    ys = jax.tree.map(lambda a0, a: jnp.concatenate([a0[None], flat(a)]), y0, ys)
    d0 = network.draw_rates(0.0, y0, network.source_inputs(0.0, y0))
    held = jax.tree.map(lambda a0, a: jnp.concatenate([jnp.asarray(a0, float)[None], flat(a)]),
                        eqx.tree_at(lambda d: d.t0, d0, jnp.full((), jnp.nan)) if not comm.extrapolate else d0,
                        held)
    ts = jnp.concatenate([grid[:1], (grid[:-1, None] + frac * jnp.diff(grid)[:, None]).ravel()])
    return NetworkSolution(ts, ys, result, stats, status, t_stop, node, held)


def network_metrics(network: Network, sol: NetworkSolution, *, band=0.8,
                    v_nominal=None) -> dict:
    r"""Per-node and network-wide metrics of a run (computed on the host from the save
    grid, so times have its resolution).

    A node's reference is its source's `v_ref`, or for a bus `v_nominal` (default: the
    mean of the sources' references). Per node (`"nodes"`, a list in `nodes` order):
    `peak_error` (largest $|v - v^{ref}|$), `steady_state_error` (mean over the last 10 %
    of the horizon), `settling_time` into `band` [V] (`inf` if it does not end inside),
    `final_voltage`; at a source also `current` (its output current r/v at the end),
    `current_share` (that over the mean of the sources'), and with controllers `effort`
    ($\int (u - u_{ss})^2$) and `wear` ($\int \dot u^2$). Network-wide (`"network"`):
    `worst_node` (the largest peak error) and its `peak_error`, the worst
    `steady_state_error` and `settling_time`, `sharing_spread` (max − min of the
    sources' current shares) and the run's `result`."""
    check_positive("band (settling band, V)", band)
    ts = np.asarray(sol.ts)
    v = np.asarray(jax.vmap(network.voltages)(sol.ys))  # (time, nodes)
    refs = network.reference_voltages(v_nominal)
    err = np.abs(v - refs)
    tail = err[int(len(ts) * 0.9):]
    outside = ~(err <= band)
    last = np.where(outside.any(0), len(ts) - 1 - np.argmax(outside[::-1], 0), -1)
    settle = np.where(last < 0, ts[0], np.where(last == len(ts) - 1, np.inf,
                                                 ts[np.clip(last + 1, 0, len(ts) - 1)]))
    r_end = np.asarray(network.draws(sol.ts[-1], jax.tree.map(lambda a: a[-1], sol.ys)))
    i_src = r_end / v[-1, network._source_index]
    share = i_src / np.mean(i_src)
    quad = {}
    if network.controlled:
        q_end = np.asarray(sol.ys["q"][-1])
        quad = {k: q_end[:, _QUAD.index(k)] for k in ("effort", "wear")}
    nodes = []
    src_pos = {int(n): j for j, n in enumerate(network._source_index)}
    for k, name in enumerate(network.nodes):
        row = dict(node=name, kind="source" if k in src_pos else "bus", v_ref=float(refs[k]),
                   peak_error=float(np.max(err[:, k])),
                   steady_state_error=float(np.mean(tail[:, k])),
                   settling_time=float(settle[k]), final_voltage=float(v[-1, k]))
        if k in src_pos:
            j = src_pos[k]
            row.update(current=float(i_src[j]), current_share=float(share[j]))
            row.update({q: float(vals[j]) for q, vals in quad.items()})
        nodes.append(row)
    peak = np.where(np.isnan(err).any(0), np.inf, err.max(0))
    worst = int(np.argmax(peak))
    net = dict(worst_node=network.nodes[worst], peak_error=float(peak[worst]),
               steady_state_error=float(np.max(tail.mean(0))),
               settling_time=float(np.max(settle)),
               sharing_spread=float(np.max(share) - np.min(share)),
               result=sol.describe(network))
    return {"nodes": nodes, "network": net}


def _trip_windows(line_ends, trips):
    windows = [(np.inf, np.inf, 1.0, 1e-3) for _ in line_ends]
    for tr in trips:
        if not isinstance(tr, Trip):
            raise NetworkError(f"trips must be Trip objects, got {type(tr).__name__}")
        hit = [k for k, ends in enumerate(line_ends) if set(ends) == {tr.a, tr.b}]
        if not hit:
            raise NetworkError(f"trip of line {tr.a}-{tr.b}: no such line")
        _check_window(f"trip of line {tr.a}-{tr.b}", tr.t_start, tr.t_end, tr.factor, tr.ramp)
        windows[hit[0]] = (float(tr.t_start), float(tr.t_end), float(tr.factor), float(tr.ramp))
    return windows


def _check_window(what, t_start, t_end, factor, ramp):
    try:
        t0, t1, f, w = float(t_start), float(t_end), float(factor), float(ramp)
    except (TypeError, jax.errors.ConcretizationTypeError):
        return  # traced (a batch of trips): checked by whoever drew them
    if not (np.isfinite(t0) and t0 >= 0 and t1 > t0):
        raise NetworkError(f"{what}: needs 0 <= t_start < t_end, got {t_start!r}, {t_end!r}")
    if not (np.isfinite(f) and f > 0):
        raise NetworkError(f"{what}: factor must be a finite number > 0, got {factor!r}")
    if not (np.isfinite(w) and w > 0):
        raise NetworkError(f"{what}: ramp must be a finite number > 0 [s], got {ramp!r}")


# -- cases --------------------------------------------------------------------------


def ring4(*, plant=None, controller=None, R=0.2, L=2.0e-6, loads=None,
          v_refs=(80.0, 79.6, 80.4, 80.0), nominal_load=1000.0):
    """Four sources (each the paper's RLC inverter by default) in a ring of RL lines
    (`R` [Ω], `L` [H] each), a load at every node (default constant 800, 1 000, 1 200 and
    900 W) and each source at its own reference `v_refs` [V], so that the lines carry
    power (2, −4, 2 and 0 A at the defaults; every source still delivers power).
    `controller`: the law every source runs (`None`: constant voltage commands)."""
    plant = InverterRLC() if plant is None else plant
    nodes = ("n1", "n2", "n3", "n4")
    if loads is None:
        loads = {n: ConstantLoad(p) for n, p in zip(nodes, (800.0, 1000.0, 1200.0, 900.0))}
    sources = {n: Source(plant, v_ref=float(v), nominal_load=nominal_load,
                         controller=controller) for n, v in zip(nodes, v_refs)}
    lines = [Line(a, b, R, L) for a, b in zip(nodes, nodes[1:] + nodes[:1])]
    return Network(nodes, sources, {}, lines, loads)


@dataclasses.dataclass(frozen=True)
class Case33bwOptions:
    """How the Baran–Wu 33-bus feeder (pandapower's `case33bw`, 12.66 kV, radial: its
    five tie lines are out of service) is recast as a DC network at the paper's level.

    - `sources`: the buses with a source (default 0, the substation, and the ends of the
      main feeder and of three laterals: 17, 21, 24, 32).
    - `v_dc` [V]: the DC level (the paper's 80 V); `total_load` [W]: the case's 3.715 MW
      scaled to this total (default 4 kW, about the paper's 1 kW per source).
    - `impedance`: `"per-unit"` (default) scales the lines' R and X by the ratio of the
      DC to the AC base impedance, v_dc² / total_load against 12.66 kV² / 3.715 MW, so that
      the per-unit voltage drops stay those of the feeder.
    - `frequency` [Hz]: line L = X / (2π f) (default 60, the feeder's).
    - `bus_capacitance` [F]: at every node without a source (default 2.2 mF).
    """

    sources: tuple = (0, 17, 21, 24, 32)
    v_dc: float = 80.0
    total_load: float = 4000.0
    impedance: str = "per-unit"
    frequency: float = 60.0
    bus_capacitance: float = 2.2e-3


def case33bw(options: Case33bwOptions = Case33bwOptions(), *, plant=None, controller=None):
    """The Baran–Wu 33-bus feeder read through pandapower (extra `[networks]`) and recast
    as a DC network (`Case33bwOptions`); node names are the bus indices as strings.
    `controller`: the law every source runs (`None`: constant voltage commands)."""
    try:
        import pandapower.networks as pn
    except ImportError as e:  # an optional dependency
        raise ImportError("case33bw needs pandapower: pip install 'energyjax[networks]'") from e
    net = pn.case33bw()
    plant = InverterRLC() if plant is None else plant
    o = options
    bad = [s for s in o.sources if s not in set(int(b) for b in net.bus.index)]
    if bad:
        raise NetworkError(f"case33bw: source bus {bad[0]} is not a bus of the feeder "
                           f"(0..{len(net.bus) - 1})")
    if o.impedance != "per-unit":
        raise ValueError(f"Case33bwOptions.impedance must be 'per-unit', got {o.impedance!r}")
    p_ac = float(net.load.p_mw[net.load.in_service].sum()) * 1e6
    v_ac = float(net.bus.vn_kv.iloc[0]) * 1e3
    z_scale = (o.v_dc**2 / o.total_load) / (v_ac**2 / p_ac)
    omega = 2 * np.pi * o.frequency
    nodes = tuple(str(int(b)) for b in net.bus.index)
    lines = []
    for _, ln in net.line[net.line.in_service].iterrows():
        R = float(ln.r_ohm_per_km * ln.length_km / ln.parallel) * z_scale
        X = float(ln.x_ohm_per_km * ln.length_km / ln.parallel) * z_scale
        lines.append(Line(str(int(ln.from_bus)), str(int(ln.to_bus)), R, X / omega))
    scale = o.total_load / p_ac
    loads = {}
    for _, ld in net.load[net.load.in_service].iterrows():
        n = str(int(ld.bus))
        p = float(ld.p_mw) * 1e6 * scale
        loads[n] = ConstantLoad(p) if n not in loads else loads[n] + ConstantLoad(p)
    srcs = {str(s): Source(plant, v_ref=o.v_dc, nominal_load=o.total_load / len(o.sources),
                           controller=controller) for s in o.sources}
    buses = {n: o.bus_capacitance for n in nodes if n not in srcs}
    return Network(nodes, srcs, buses, lines, loads)


def synthetic_network(n, kind="radial", *, seed=0, source_every=5, plant=None, controller=None,
                      load=(100.0, 300.0), R=(0.02, 0.1), L=(1e-6, 5e-6),
                      bus_capacitance=2.2e-3, v_ref=80.0, chords=None):
    """A seeded random DC network of `n` nodes, for scaling studies.

    - `kind`: `"radial"` (a random recursive tree: node k joins a uniformly drawn earlier
      node) or `"meshed"` (that tree plus `chords` extra lines between random node pairs
      not yet joined; default `n // 5`).
    - A source (the paper's RLC by default, with `controller`) at every `source_every`-th
      node, node 0 included; a bus capacitor (`bus_capacitance` [F]) at the others.
    - A constant load drawn uniformly in `load` [W] at every node, line `R` [Ω] and `L`
      [H] uniformly in their ranges; every source at `v_ref` [V].
    """
    if not (isinstance(n, int) and n >= 2):
        raise ValueError(f"synthetic_network: n must be an int >= 2, got {n!r}")
    if kind not in ("radial", "meshed"):
        raise ValueError(f"synthetic_network: kind must be 'radial' or 'meshed', got {kind!r}")
    rng = np.random.default_rng(seed)
    plant = InverterRLC() if plant is None else plant
    nodes = tuple(f"n{k}" for k in range(n))
    edges = [(int(rng.integers(0, k)), k) for k in range(1, n)]
    if kind == "meshed":
        joined = {frozenset(e) for e in edges}
        want = n // 5 if chords is None else int(chords)
        tries = 0
        while want > 0 and tries < 100 * n:
            a, b = (int(x) for x in rng.integers(0, n, 2))
            tries += 1
            if a != b and frozenset((a, b)) not in joined:
                joined.add(frozenset((a, b)))
                edges.append((a, b))
                want -= 1
    lines = [Line(nodes[a], nodes[b], float(rng.uniform(*R)), float(rng.uniform(*L)))
             for a, b in edges]
    src_nodes = nodes[::source_every]
    share = np.mean(load) * n / len(src_nodes)
    sources = {m: Source(plant, v_ref=v_ref, nominal_load=float(share), controller=controller)
               for m in src_nodes}
    buses = {m: bus_capacitance for m in nodes if m not in sources}
    loads = {m: ConstantLoad(float(rng.uniform(*load))) for m in nodes}
    return Network(nodes, sources, buses, lines, loads)
