r"""Disturbed runs of a network, drawn once and applied the same way everywhere: the
Monte Carlo of `energyjax network --samples`, the remedies' benchmark and the network
tuner's batches share them, so a law compared, tuned and reported on "the same
samples" is on the same samples.

One scenario is: a load step at every node, the sources' plant parameters spread, in
two thirds of the samples a line tripped or a node unplugged for a while, and every
source started off its steady-state voltage.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._model import Network

#: what a scenario's `kind` codes: nothing but the loads, a line trip, an unplug
EVENT_KINDS = ("loads only", "line trip", "unplug")


class NetworkScenarios(eqx.Module):
    """A batch of disturbed runs of one network (`network_scenarios` draws them). Every
    array's first axis is the sample; `scenarios[i]` is sample `i` (a
    `NetworkScenarios` without that axis), which `network` and `initial_state` apply.

    - `amplitude` [W], `t_step` [s]: `(n, nodes)`, a `SigmoidStep` of rate `rate` 1/s
      added to each node's load;
    - `spread`: `(n, len(spread_fields), sources)`, the factors on the sources' plant
      parameters `spread_fields` (default R, L, C);
    - `kind`: `(n,)`, an index into `EVENT_KINDS`; `line`: the line tripped (kind 1,
      by `factor_trip` from `t_event` on); `node`: the node unplugged (kind 2, every line
      at it by `factor_unplug` from `t_event` to `t_clear`);
    - `offset` [V]: `(n, sources)`, added to each source's port variable at the start.
    """

    amplitude: jnp.ndarray
    t_step: jnp.ndarray
    spread: jnp.ndarray
    kind: jnp.ndarray
    line: jnp.ndarray
    node: jnp.ndarray
    t_event: jnp.ndarray
    t_clear: jnp.ndarray
    offset: jnp.ndarray
    rate: float = eqx.field(static=True, default=200.0)
    spread_fields: tuple[str, ...] = eqx.field(static=True, default=("R", "L", "C"))
    factor_trip: float = eqx.field(static=True, default=100.0)
    factor_unplug: float = eqx.field(static=True, default=1e4)

    def __len__(self):
        return int(self.kind.shape[0]) if self.kind.ndim else 1

    def __getitem__(self, i):
        return jax.tree.map(lambda a: a[i], self)

    def network(self, net: Network) -> Network:
        """`net` disturbed as one scenario (traced values are fine, as under vmap)."""
        net = net.with_load_steps(self.amplitude, self.t_step, self.rate)
        plant = net.sources.plant
        net = eqx.tree_at(
            lambda n: tuple(getattr(n.sources.plant, f) for f in self.spread_fields), net,
            tuple(getattr(plant, f) * self.spread[j] for j, f in enumerate(self.spread_fields)))
        lines = jnp.arange(len(net.line_ends))
        trip = (self.kind == 1) & (lines == self.line)
        cut = (self.kind == 2) & jnp.asarray(net.incidence)[self.node]
        start = jnp.where(trip | cut, self.t_event, jnp.inf)
        end = jnp.where(cut, self.t_clear, jnp.inf)
        factor = jnp.where(trip, self.factor_trip, jnp.where(cut, self.factor_unplug, 1.0))
        return eqx.tree_at(lambda n: (n.trip_start, n.trip_end, n.trip_factor), net,
                           (start, end, factor))

    def initial_state(self, net: Network, y0=None) -> dict:
        """`y0` (default `net.initial_state()`, the undisturbed steady state) with each
        source's port variable moved by `offset`; the rest (controller, filter, the
        integrals) as in `y0`."""
        y0 = net.initial_state() if y0 is None else y0

        def move(p, x, d):  # along the port variable's gradient: exact where it is linear
            g = jax.grad(p.port_variable)(x)
            return x + d * g / jnp.sum(g * g)

        return dict(y0, x=jax.vmap(move)(net.plant, y0["x"], self.offset))

    def describe(self, net: Network, i) -> str:
        """Sample `i`'s event in words: `""`, `"trip n1-n2 at 0.12 s"` or
        `"unplug n3 0.12-0.27 s"`."""
        k = int(self.kind[i])
        if k == 1:
            a, b = net.line_ends[int(self.line[i])]
            return f"trip {a}-{b} at {float(self.t_event[i]):.3g} s"
        if k == 2:
            return (f"unplug {net.nodes[int(self.node[i])]} "
                    f"{float(self.t_event[i]):.3g}-{float(self.t_clear[i]):.3g} s")
        return ""

    def islanded(self, net: Network) -> list[tuple[str, ...]]:
        """Per sample, the nodes with a load that its event leaves with no source (an
        unplug that islands a load; a trip is a high resistance, not an opening, but a
        trip of a line that is a bridge islands the far side too): `()` where none."""
        n_nodes, ends = len(net.nodes), net.line_ends
        index = {name: k for k, name in enumerate(net.nodes)}
        has_source = np.zeros(n_nodes, bool)
        has_source[list(net.source_index)] = True
        loaded = np.abs(np.asarray(net.load_powers(0.0))) > 0
        kinds, lines, nodes = (np.atleast_1d(np.asarray(a))
                               for a in (self.kind, self.line, self.node))
        out = []
        for i in range(len(self)):  # NumPy values: no device round trip per sample
            k = int(kinds[i])
            cut = set()
            if k == 1:
                cut = {int(lines[i])}
            elif k == 2:
                node = net.nodes[int(nodes[i])]
                cut = {j for j, e in enumerate(ends) if node in e}
            if not cut:
                out.append(())
                continue
            parent = list(range(n_nodes))

            def find(a):
                while parent[a] != a:
                    parent[a] = parent[parent[a]]
                    a = parent[a]
                return a

            for j, (a, b) in enumerate(ends):
                if j not in cut:
                    parent[find(index[a])] = find(index[b])
            fed = {find(j) for j in range(n_nodes) if has_source[j]}
            alone = tuple(net.nodes[j] for j in range(n_nodes)
                          if loaded[j] and find(j) not in fed)
            out.append(alone)
        return out


def network_scenarios(net: Network, n: int, *, seed=0, horizon=1.0, load_spread=0.3,
                      spread=0.1, events=True, offset=0.0, outage=0.3,
                      spread_fields=("R", "L", "C")) -> NetworkScenarios:
    """`n` seeded scenarios of `net` over a run of `horizon` [s]:

    - every node's load steps by a uniform fraction in ± `load_spread` of its load at
      t = 0, at a uniform time in the first 10-50 % of the horizon;
    - each source's `spread_fields` each scaled by a uniform factor in 1 ± `spread`;
    - with `events`, a third of the samples trip a random line (100×) and a third unplug
      a random source's node (1e4×) for `outage` × horizon, each from a uniform time in
      20-40 % of the horizon;
    - every source's port variable started a uniform `offset` [V] at most off.

    The draws, in this order from `numpy.random.default_rng(seed)` (and the offsets from
    `default_rng(seed + 1)`), are those `energyjax network --samples` has always made, so
    its committed runs reproduce.
    """
    if not isinstance(net, Network):
        raise TypeError(f"network_scenarios needs an energyjax Network, got {type(net).__name__}")
    n = int(n)
    if n < 1:
        raise ValueError(f"network_scenarios: the number of samples n must be >= 1, got {n}")
    for name, v in (("horizon", horizon),):
        if not (np.isfinite(v) and v > 0):
            raise ValueError(f"network_scenarios: {name} must be a positive number, got {v}")
    for name, v in (("load_spread", load_spread), ("spread", spread), ("offset", offset),
                    ("outage", outage)):
        if not (np.isfinite(v) and v >= 0):
            raise ValueError(f"network_scenarios: {name} must be a number >= 0, got {v}")
    if spread >= 1:
        raise ValueError(f"network_scenarios: spread must be < 1 (a factor 1 ± spread on "
                         f"each plant parameter), got {spread}")
    rng = np.random.default_rng(seed)
    nodes, lines, sources = len(net.nodes), len(net.line_ends), len(net.source_nodes)
    nominal = np.asarray(net.load_powers(0.0))
    h = float(horizon)
    amp = rng.uniform(-load_spread, load_spread, (n, nodes)) * nominal
    t_step = rng.uniform(0.1 * h, 0.5 * h, (n, nodes))
    factors = rng.uniform(1 - spread, 1 + spread, (n, len(spread_fields), sources))
    kind = rng.integers(0, len(EVENT_KINDS), n)
    line = rng.integers(0, max(lines, 1), n)
    node = rng.choice(np.asarray(net.source_index), n)
    t_event = rng.uniform(0.2 * h, 0.4 * h, n)
    off = np.random.default_rng(seed + 1).uniform(-offset, offset, (n, sources))
    if not events or lines == 0:
        kind = np.zeros_like(kind)
    return NetworkScenarios(
        jnp.asarray(amp), jnp.asarray(t_step), jnp.asarray(factors), jnp.asarray(kind),
        jnp.asarray(line), jnp.asarray(node), jnp.asarray(t_event),
        jnp.asarray(t_event + outage * h), jnp.asarray(off),
        spread_fields=tuple(spread_fields))
