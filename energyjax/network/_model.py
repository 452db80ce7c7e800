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
run controllers, and `"d": (sources, delay states)` (and `"s": (sources, sensor states)`
with filtered sensors) where they run under a digital implementation
(`Network.with_digital`); the node voltages are gathered from the sources' port variables
and the buses' states.
"""

import copy
import dataclasses
from collections.abc import Mapping, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from .._closed_loop import _PASSIVE, ClosedLoop
from .._controllers import AbstractController
from .._controllers.energy import ExactSign, IntegralAction, SlidingMode
from .._digital import Digital
from .._handover import Handover
from .._energy import PortPower
from .._loads import AbstractLoad, ConstantLoad, SigmoidStep
from .._plants import AbstractPlant
from .._solvers import Rodas5
from .._sparse import jacobian_sparsity
from .._tracing import trace_once
from .._validation import check_finite, check_positive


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
    polynomial forward instead (a first-order prediction of $r$).

    `on_events=True`: the link also sends at every edge of a line's trip window (`Trip`,
    `Network.unplug`), at its start and once its ramp is over, so that the neighbours of
    a trip or unplug receive the changed draw then rather than at the next sample (an
    event-triggered message, as protection sends a breaker's change of state). The run
    is then integrated interval by interval between the periodic samples and those
    instants: four per line of the network (a window edge outside the horizon is an
    empty interval at its end, saved as its final state), so `ts` holds
    `saves_per_period` points per interval, not per period."""

    period: float
    extrapolate: bool = False
    on_events: bool = False

    def __post_init__(self):
        check_positive("Sampled.period (communication period, s)", self.period)
        for name in ("extrapolate", "on_events"):
            if not isinstance(getattr(self, name), bool):
                raise TypeError(f"Sampled.{name} must be a bool, got "
                                f"{getattr(self, name)!r}")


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


class DrawFilter(eqx.Module):
    r"""A second-order low-pass on the draw each source's controller receives
    (`Network.with_draw_filter`): $\ddot r_f = \omega^2 (r - r_f) - 2\zeta\omega\,\dot r_f$,
    and the law is given $(r_f, \dot r_f, \ddot r_f)$, the filter's output and its two
    rates, in place of the raw draw and rates. Those rates come from the filter's state,
    not from differentiating the draw through the lines, so on stiff lines a millivolt
    disturbance no longer feeds forward megawatts per second; in exchange the law tracks
    the draw a filter lag behind (time constant about $2\zeta/\omega$).

    `omega` [rad/s] (> 0; a scalar, or one per source, may be traced for tuning) and
    `zeta` (> 0, default 1: critically damped). Second order because the law takes two
    rates of the draw: a first-order filter supplies one, and the second would again be
    the raw draw's. Under `Sampled` communication the filter runs on what is received
    (the held draw), so its rates are smooth across the holds. The filter's state is
    `y["f"]`: `(sources, 2)`, $(r_f, \dot r_f/\omega)$ (both in W), at rest at the
    draw in `initial_state`."""

    omega: jnp.ndarray = eqx.field(converter=jnp.asarray)
    zeta: jnp.ndarray = eqx.field(converter=jnp.asarray, default=1.0)

    def __check_init__(self):
        check_positive("DrawFilter.omega (filter bandwidth) [rad/s]", self.omega)
        check_positive("DrawFilter.zeta (damping ratio)", self.zeta)

    def received(self, t, f, r):
        r"""The `NodeDraw` the law receives from the filter's state `f` (`(sources, 2)`:
        $r_f$ and $\dot r_f/\omega$, both in W, so that the step-size control weighs them
        alike) and its input `r`, and the filter state's rates."""
        w, z = jnp.asarray(self.omega, float), jnp.asarray(self.zeta, float)
        r_f, s = f[:, 0], f[:, 1]
        acc = w * (r - r_f) - 2.0 * z * w * s  # (d/dt) of s = r_f'/omega
        return NodeDraw(jnp.asarray(t, float), r_f, w * s, w * acc), jnp.stack(
            [w * s, acc], axis=1)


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
        check_positive("Source.v_ref (output reference) [V]", self.v_ref)
        check_finite("Source.nominal_load [W]", self.nominal_load)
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
    digital: Digital | None = None  # every controlled source's (`with_digital`)
    draw_filter: DrawFilter | None = None  # the draw's low-pass (`with_draw_filter`)
    handover: Handover | None = None  # every energy-law source's (`with_handover`)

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
                              jnp.asarray(s.v_ref, float), jnp.zeros(()),
                              digital=self.digital, handover=self.handover)

        return jax.vmap(make, in_axes=(0, NodeDraw(None, 0, 0, 0)))(self.sources, draw)

    def _with(self, field, value, cls, uncontrolled):
        """This network with its option `field` set to `value` (an instance of `cls`, or
        `None`), refused with `uncontrolled` where the sources run no controllers."""
        if value is not None:
            if not isinstance(value, cls):
                raise TypeError(f"{field} must be energyjax.{cls.__name__} or None, got "
                                f"{type(value).__name__}")
            if not self.controlled:
                raise NetworkError(uncontrolled)
        out = copy.copy(self)
        object.__setattr__(out, field, value)  # a frozen module: set on the copy
        return out

    def with_digital(self, digital: Digital | None) -> "Network":
        r"""The network with every source's controller run under `digital` (`Digital`,
        the averaged model: the delay of its command by $t_d + T_s/2$ as a Padé
        approximant, and filtered sensors if it has a `sensor_bandwidth`), as
        `simulate(..., digital=...)` runs a single loop's; `None`: continuous. Each source
        samples its own state; what it receives from its node is as the communication
        gives it. `initial_state` then carries the delay's states `"d"` (and the sensors'
        `"s"`), at rest at each source's initial command.

        Refused: a network without controllers (there is no law to sample), the exact
        sampled loop (`exact=True`: not implemented at a network's sources; the averaged
        model is) and measurement noise (one seed would give every source the same
        noise)."""
        out = self._with("digital", digital, Digital, "with_digital: the sources run no "
                         "controllers, so there is no law to sample")
        if digital is not None:
            if digital.exact:
                raise NotImplementedError(
                    "the exact sampled loop (Digital(exact=True)) at a network's sources is "
                    "not implemented: use the averaged model (exact=False)")
            if digital.noise is not None:
                raise NotImplementedError(
                    "measurement noise at a network's sources: one seed would give every "
                    "source the same noise; not implemented")
        return out

    def with_handover(self, handover: "Handover | None") -> "Network":
        """The network with every energy-law source's map back solved as the single loop's
        `Handover` solves it: where the inductor current nears zero the input follows the
        `handover.fallback` law instead of dividing by it, so the run goes on through
        that point rather than stopping with `SINGULAR_CONTROL_MAP` (a stated fallback:
        `energy_share` says, per source and instant, how much of the map back was the
        energy law's). `None`: the paper's map back, stopped where it is singular."""
        none = ("with_handover: the sources run no energy law, so there is no map back to "
                "hand over")
        out = self._with("handover", handover, Handover, none)
        if handover is not None:  # the single loop's checks, on the first source's loop
            if not self.sources.controller.uses_energy_map:
                raise NetworkError(none)
            zero = jnp.zeros(len(self.source_nodes))
            loops = out._loops(0.0, NodeDraw(0.0, zero, zero, zero))
            jax.tree.map(lambda a: a[0] if eqx.is_array(a) else a, loops)._check_handover()
        return out

    def energy_share(self, t, y):
        """Each energy-law source's share of its map back at `(t, y)`: 1 where the energy
        law maps back alone, towards 0 where the `with_handover` fallback steers (1
        everywhere without a handover)."""
        if self.handover is None:
            return jnp.ones(len(self.source_nodes))
        def share(plant, x, c):  # a, the map back's coefficient, is the plant's
            _, a, _ = plant.map_back_equation(
                x, c, lambda u: (jnp.zeros(()), jnp.zeros_like(x)))
            return self.handover.weight(a)

        return jax.vmap(share)(self.plant, y["x"], y["c"])

    def with_draw_filter(self, draw_filter: "DrawFilter | None") -> "Network":
        """The network with every source's controller receiving its node's draw through
        `draw_filter` (a `DrawFilter`: the filter's output and its rates in place of the
        raw draw's); `None`: the raw draw. `initial_state` then carries the filter's
        state `"f"`. Refused on a network without controllers."""
        out = self._with("draw_filter", draw_filter, DrawFilter, "with_draw_filter: the "
                         "sources run no controllers, so nothing receives the draw")
        w = () if draw_filter is None else np.shape(draw_filter.omega)
        if w not in ((), (len(self.source_nodes),)):
            raise ValueError(f"DrawFilter.omega must be a scalar or one per source "
                             f"({len(self.source_nodes)}), got shape {w}")
        return out

    def _own_states(self, y):
        """The sources' own states in `y` (plant, controller, cost integrals, and under
        a digital implementation the delay's and the sensors'), for their loops."""
        return {k: y[k] for k in ("x", "c", "q", "d", "s") if k in y}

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
        """This network with the line `a`–`b` tripped (`Trip`); refused where the line has a
        trip window already."""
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
        try:
            taken = [k for k in idx if np.isfinite(float(self.trip_start[k]))]
        except (TypeError, jax.errors.ConcretizationTypeError):
            taken = []  # traced windows (a batch of trips): checked by whoever drew them
        if taken:
            ends = ", ".join("-".join(self.line_ends[k]) for k in taken)
            raise NetworkError(f"line {ends} already has a trip window (from t = "
                               f"{float(self.trip_start[taken[0]]):g} s): a line takes one")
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
        if self.draw_filter is not None:
            r = self.draws(t, y) if held is None else self.received(t, held).r
            draw = self.draw_filter.received(t, y["f"], r)[0]
        elif held is None:
            r = self.draws(t, y)
            draw = NodeDraw(t, r, jnp.zeros_like(r), jnp.zeros_like(r))
        else:
            draw = self.received(t, held)
        loops = self._loops(t, draw)
        if self.digital is not None:
            own = {k: v for k, v in self._own_states(y).items() if k != "q"}
            return jax.vmap(lambda lp, ys: lp.digital_input(t, ys))(loops, own)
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
        if self.draw_filter is not None:
            r = self.draws(t, y) if args is None else self.received(t, args).r
            draw, out["f"] = self.draw_filter.received(t, y["f"], r)
        elif args is not None:
            draw = self.received(t, args)
        elif rates:
            draw = self.draw_rates(t, y, u)
        else:
            r = self.draws(t, y)
            draw = NodeDraw(jnp.asarray(t, float), r, jnp.zeros_like(r), jnp.zeros_like(r))
        loops = self._loops(t, draw)
        own = self._own_states(y)
        rates = jax.vmap(lambda lp, ys: lp.vector_field(t, ys, None))(loops, own)
        return dict(out, **{k: rates[k] for k in own if k != "x"})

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
        if isinstance(self.sources.controller, IntegralAction):
            raise NotImplementedError(
                "law_residual with IntegralAction at the sources: the residual is the "
                "paper's law's (ë + its feedback, e from the reference at v_ref); under "
                "integral action the reference moves with the integral and this residual "
                "is not the law's error")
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
        network structure and pass the solver to every run of it (`simulate(network, ...)`'s
        `solver`): the pattern holds for other parameters, loads and states."""
        y = self.initial_state() if y is None else y
        return Rodas5(passive=_PASSIVE, sparsity=jacobian_sparsity(
            self.vector_field, 0.0, y, passive=_PASSIVE, probes=probes, lu=lu,
            dense_root=dense_root))

    def state_shapes(self) -> dict:
        """The shape of each entry of the network's state `y` (one sample): `"x"`,
        `"v"`, `"i"`, and where the sources run controllers `"c"` and `"q"` (under a
        digital implementation `"d"`, and `"s"` with filtered sensors), as
        `initial_state` returns them."""
        n_s = len(self.source_nodes)
        n_x = len(type(self.sources.plant).state_names)
        shapes = {"x": (n_s, n_x), "v": (len(self.bus_nodes),), "i": (len(self.line_ends),)}
        if self.controlled:
            def own():
                zero = jnp.zeros(n_s)
                loops = self._loops(0.0, NodeDraw(0.0, zero, zero, zero))
                x = jnp.zeros((n_s, n_x))
                c = jax.vmap(lambda lp, x, u: lp.controller.init_state(lp.controller_view,
                                                                       x, u))(loops, x, zero)
                out = {"c": c, "q": jnp.zeros((n_s, len(loops.quadrature_names)))}
                if self.digital is not None:
                    out.update(jax.vmap(lambda lp, x, c: lp.initial_digital(0.0, x, c))(
                        loops, x, c))
                return out

            shapes.update({k: v.shape for k, v in jax.eval_shape(own).items()})
            if self.draw_filter is not None:
                shapes["f"] = (n_s, 2)
        return shapes

    def check_state(self, y, name="y0", batch=None):
        """`y` checked against `state_shapes` before a solve: a dict with exactly those
        entries, each of that shape (with a leading axis of length `batch` where a batch
        is solved) and finite where its values are concrete. Raises `ValueError` (or
        `TypeError` for a `y` that is not a dict) naming the entry and what was
        expected; returns `y` with its entries as float arrays."""
        if not isinstance(y, Mapping):
            raise TypeError(f"{name} must be the network's state dict (Network.initial_state() "
                            f"gives one), got {type(y).__name__}")
        want = self.state_shapes()
        missing = [k for k in want if k not in y]
        extra = [k for k in y if k not in want]
        if missing or extra:
            what = "; ".join(
                part for part in (f"missing {missing}" if missing else "",
                                  f"unknown {extra}" if extra else "") if part)
            raise ValueError(f"{name} has the entries {sorted(y)}, the network's state has "
                             f"{list(want)} ({what}): start from Network.initial_state()")
        out = {}
        for k, shape in want.items():
            a = y[k] if isinstance(y[k], jax.core.Tracer) else jnp.asarray(y[k], float)
            full = shape if batch is None else (batch,) + shape
            if jnp.shape(a) != full:
                raise ValueError(f"{name}[{k!r}] must have shape {full}, got {jnp.shape(a)}"
                                 + ("" if batch is None else f" (a leading axis of {batch} "
                                    f"samples)"))
            if not isinstance(a, jax.core.Tracer):
                bad = np.argwhere(~np.isfinite(np.asarray(a)))
                if bad.size:
                    at = tuple(int(i) for i in bad[0])
                    raise ValueError(f"{name}[{k!r}] must be finite, got {np.asarray(a)[at]}"
                                     f" at index {at}"
                                     + (f" (and {len(bad) - 1} more)" if len(bad) > 1 else ""))
            out[k] = a
        return out

    def initial_state(self, t=0.0):
        """The network at its steady state for the loads at `t` (`equilibrium`), each
        source's controller state at its plant's steady input there (under a digital
        implementation, its delay at rest at that command)."""
        y, r = self.equilibrium(t)
        if self.controlled:
            u0 = jax.vmap(lambda p, y, r: p.steady_input(y, r))(
                self.plant, jnp.asarray(self.sources.v_ref, float), r)
            zero = jnp.zeros_like(r)
            loops = self._loops(t, NodeDraw(t, r, zero, zero))
            y["c"] = jax.vmap(lambda lp, x, u: lp.controller.init_state(lp.controller_view, x, u))(
                loops, y["x"], u0)
            y["q"] = jnp.zeros((len(self.source_nodes), len(loops.quadrature_names)))
            if self.digital is not None:
                y.update(jax.vmap(lambda lp, x, c: lp.initial_digital(t, x, c))(
                    loops, y["x"], y["c"]))
            if self.draw_filter is not None:
                y["f"] = jnp.stack([r, jnp.zeros_like(r)], axis=1)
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


def _trip_windows(line_ends, trips):
    windows = [(np.inf, np.inf, 1.0, 1e-3) for _ in line_ends]
    for tr in trips:
        if not isinstance(tr, Trip):
            raise NetworkError(f"trips must be Trip objects, got {type(tr).__name__}")
        hit = [k for k, ends in enumerate(line_ends) if set(ends) == {tr.a, tr.b}]
        if not hit:
            raise NetworkError(f"trip of line {tr.a}-{tr.b}: no such line")
        _check_window(f"trip of line {tr.a}-{tr.b}", tr.t_start, tr.t_end, tr.factor, tr.ramp)
        if np.isfinite(windows[hit[0]][0]):
            raise NetworkError(f"two trips of line {tr.a}-{tr.b}: a line takes one trip "
                               f"window (t_start, t_end)")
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
