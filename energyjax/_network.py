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
$i_n^{net}$ the currents into the lines and the load. In this version a source holds a
constant input, its plant's steady input at its own reference (`Source.v_ref`, for the
power `Source.nominal_load`): the network's physics and its interconnection checks. The
energy laws at every source, from what the neighbours communicate, are not built yet.

State `y = {"x": (sources, plant states), "v": (buses,), "i": (lines,)}`; the node
voltages are gathered from the sources' port variables and the buses' states.
"""

import dataclasses
from collections.abc import Mapping, Sequence

import diffrax as dfx
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._energy import PortPower
from ._loads import AbstractLoad, ConstantLoad
from ._plants import AbstractPlant, InverterRLC
from ._validation import check_positive


class NetworkError(ValueError):
    """A network that cannot be built: names the node or line and what is wrong."""


class Line(eqx.Module):
    """An RL line from node `a` to node `b`: $L\\,di/dt = v_a - v_b - R\\,i$, the current
    $i$ flowing from `a` to `b` [Ω, H]."""

    a: str = eqx.field(static=True)
    b: str = eqx.field(static=True)
    R: jnp.ndarray
    L: jnp.ndarray

    def __check_init__(self):
        check_positive(f"Line {self.a}-{self.b} R (resistance, ohm)", self.R)
        check_positive(f"Line {self.a}-{self.b} L (inductance, H)", self.L)


class Source(eqx.Module):
    """A source at a node: a plant whose port variable is the node voltage (its
    `port_shared` is `"effort"`), held at its steady input for the output `v_ref` and
    the power `nominal_load` (a constant voltage command)."""

    plant: AbstractPlant
    v_ref: float = 80.0
    nominal_load: float = 1000.0

    def __check_init__(self):
        if not isinstance(self.plant, AbstractPlant):
            raise TypeError(f"Source.plant must be an AbstractPlant, got "
                            f"{type(self.plant).__name__}")
        if self.plant.port_shared != "effort":
            raise NetworkError(
                f"a source's plant must share its port effort (a voltage) with the node; "
                f"{type(self.plant).__name__} shares its {self.plant.port_shared}")

    def u(self, t):
        return self.plant.steady_input(self.v_ref, self.nominal_load) + 0.0 * t


def _stack(plants):
    return jax.tree.map(lambda *xs: jnp.stack(xs), *plants)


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
    loads: tuple  # one AbstractLoad per node, in `nodes` order
    source_index: tuple[int, ...] = eqx.field(static=True)  # node index of each source
    bus_index: tuple[int, ...] = eqx.field(static=True)
    line_a: tuple[int, ...] = eqx.field(static=True)  # node index of each line's ends
    line_b: tuple[int, ...] = eqx.field(static=True)

    def __init__(self, nodes: Sequence[str], sources: Mapping[str, Source],
                 buses: Mapping[str, float], lines: Sequence[Line],
                 loads: Mapping[str, AbstractLoad] | None = None):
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
        self.loads = tuple(loads.get(n, ConstantLoad(0.0)) for n in nodes)
        self.source_index = tuple(index[n] for n in self.source_nodes)
        self.bus_index = tuple(index[n] for n in self.bus_nodes)
        self.line_a = tuple(index[ln.a] for ln in lines)
        self.line_b = tuple(index[ln.b] for ln in lines)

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
    def plant(self):
        """The sources' plants, stacked (one leading axis over the sources)."""
        return self.sources.plant

    # -- the physics ------------------------------------------------------------------
    def voltages(self, y):
        """Node voltages, in `nodes` order."""
        v_src = jax.vmap(lambda p, x: p.port_variable(x))(self.plant, y["x"])
        v = jnp.zeros(len(self.nodes))
        return v.at[self._source_index].set(v_src).at[self._bus_index].set(y["v"])

    def load_powers(self, t):
        return jnp.stack([ld.power(t) for ld in self.loads])

    def net_currents(self, t, y):
        """$i_n^{net}$: the current the lines and the load draw from each node."""
        v = self.voltages(y)
        n = len(self.nodes)
        out = (jax.ops.segment_sum(y["i"], self._a, n)
               - jax.ops.segment_sum(y["i"], self._b, n))
        return out + self.load_powers(t) / v

    def source_inputs(self, t):
        return jax.vmap(lambda s: s.u(t))(self.sources)

    def vector_field(self, t, y, args=None):
        v = self.voltages(y)
        i_net = self.net_currents(t, y)
        r = v[self._source_index] * i_net[self._source_index]
        u = self.source_inputs(t)
        x_dot = jax.vmap(lambda p, x, u, r: p.vector_field(x, u, r, jnp.zeros_like(r)))(
            self.plant, y["x"], u, r)
        v_dot = -i_net[self._bus_index] / self.bus_C
        i_dot = (v[self._a] - v[self._b] - self.line_R * y["i"]) / self.line_L
        return {"x": x_dot, "v": v_dot, "i": i_dot}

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
            r = v[self._source_index] * self.net_currents(t, y)[self._source_index]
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
        """Per node, the sums of the port powers $P$, of their reactive-power rates
        $\\dot Q$ and of the tangent powers $P_t$ of every port at the node: `(3, nodes)`;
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
        """`(supplied, dissipated, consumed)`: the sources' input power $\\sum u\\,f^u$,
        the losses in the sources and lines, and the loads' power; along the dynamics
        $\\dot E$ = supplied − dissipated − consumed."""
        u = self.source_inputs(t)

        def supplied(p, x, u):
            e, f = p.control_port(x, x, u)
            return jnp.sum(e * f)

        sup = jax.vmap(supplied)(self.plant, y["x"], u)
        # the sources' dissipation D = x^T B x / 2 (RLC: R i1^2) and the lines' R i^2
        diss = jnp.sum(jax.vmap(lambda p, x: 0.5 * x @ p.dissipation(x) @ x)(
            self.plant, y["x"])) + jnp.sum(self.line_R * y["i"] ** 2)
        return jnp.sum(sup), diss, jnp.sum(self.load_powers(t))

    def initial_state(self, v0=None):
        """All node voltages at `v0` (default each source's `v_ref`), the sources'
        plants at their equilibrium for their share of the total load, lines at zero
        current."""
        v_ref = self.sources.v_ref
        v0 = jnp.mean(jnp.asarray(v_ref, float)) if v0 is None else float(v0)
        share = jnp.sum(self.load_powers(0.0)) / len(self.source_nodes)
        x = jax.vmap(lambda p: p.equilibrium(v0, share))(self.plant)
        return {"x": x, "v": jnp.full(len(self.bus_nodes), v0),
                "i": jnp.zeros(len(self.line_ends))}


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


def simulate_network(network: Network, y0, t1, *, ts=None, rtol=1e-8, atol=1e-8,
                     solver=None, max_steps=100_000):
    """Integrate `network` from `y0` over [0, `t1`] (diffrax, Kvaerno5 by default: the
    lines are stiff), saving at `ts` (default 201 points). Returns the diffrax solution."""
    ts = jnp.linspace(0.0, t1, 201) if ts is None else jnp.asarray(ts, float)
    return dfx.diffeqsolve(
        dfx.ODETerm(network.vector_field), dfx.Kvaerno5() if solver is None else solver,
        0.0, float(t1), None, y0, saveat=dfx.SaveAt(ts=ts),
        stepsize_controller=dfx.PIDController(rtol=rtol, atol=atol),
        max_steps=max_steps, throw=False)


# -- cases --------------------------------------------------------------------------


def ring4(*, plant=None, R=0.05, L=2.0e-6, loads=None, v_refs=(80.0, 79.6, 80.4, 80.0),
          nominal_load=1000.0):
    """Four sources (each the paper's RLC inverter, default) in a ring of RL lines
    (`R` [Ω], `L` [H] each), a load at every node (default constant 800, 1 000, 1 200 and
    900 W), each source commanded to its steady input at its own `v_refs` [V] so that the
    lines carry power."""
    plant = InverterRLC() if plant is None else plant
    nodes = ("n1", "n2", "n3", "n4")
    if loads is None:
        loads = {n: ConstantLoad(p) for n, p in zip(nodes, (800.0, 1000.0, 1200.0, 900.0))}
    sources = {n: Source(plant, v_ref=float(v), nominal_load=nominal_load)
               for n, v in zip(nodes, v_refs)}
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


def case33bw(options: Case33bwOptions = Case33bwOptions(), *, plant=None):
    """The Baran–Wu 33-bus feeder read through pandapower (extra `[networks]`) and recast
    as a DC network (`Case33bwOptions`); node names are the bus indices as strings."""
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
    srcs = {str(s): Source(plant, v_ref=o.v_dc, nominal_load=o.total_load / len(o.sources))
            for s in o.sources}
    buses = {n: o.bus_capacitance for n in nodes if n not in srcs}
    return Network(nodes, srcs, buses, lines, loads)
