"""The case library: `ring4` (four sources in a ring), the Baran-Wu 33-bus feeder read
through pandapower (`case33bw`, `Case33bwOptions`) and seeded random networks for
scaling studies (`synthetic_network`)."""

import dataclasses

import numpy as np

from .._loads import ConstantLoad
from .._plants import InverterRLC
from ._model import Line, Network, NetworkError, Source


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
