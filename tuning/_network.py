r"""Tuning the energy laws of every source of a DC network jointly.

`NetworkTuningProblem` has what `tune`, `batch_cost` and `batch_value_and_grad` use
(`gain_map`, `gain_names`, `gains()`, `sample_cost`, `gradient`, `chunk_size`, `devices`),
so the optimiser, its stopping rules, checkpoints and failed-sample masking are the
single loop's. A profile (`NetworkProfiles`) is a load step at every node.

The cost of one sample, with $T$ the horizon and $b$ the band:

$$J = \frac{1}{S}\sum_{s=1}^{S}\left[\frac{1}{b^2 T}\int_0^T (v_s - v_s^{ref})^2\,dt
  + w_u \frac{1}{b^2 T}\int_0^T (u_s - u_s^{ss})^2\,dt\right]$$

over the $S$ sources (their own integrals, `Network`'s `q` states).
"""

import diffrax as dfx
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import energyjax as ej

from ._problem import GAIN_NAMES, SENSITIVITY_MAX_PARAMETERS, GainMap

#: a network's solve takes diffrax's modes (not `ej.ForwardSensitivity`)
NETWORK_GRADIENT_MODES = ("auto", "forward", "sensitivity", "reverse")


class NetworkProfiles(eqx.Module):
    """A batch of per-node load steps: `amplitude` [W] and `t_step` [s], each
    `(samples, nodes)` (a sigmoid of rate `rate` 1/s added to every node's load)."""

    amplitude: jnp.ndarray
    t_step: jnp.ndarray
    rate: float = 200.0

    def __len__(self):
        return int(self.amplitude.shape[0])

    def __getitem__(self, i):
        return NetworkProfiles(self.amplitude[i], self.t_step[i], self.rate)


def network_profiles(network: ej.Network, n, *, seed=0, spread=0.3, window=(0.1, 0.5),
                     horizon=1.0) -> NetworkProfiles:
    """`n` seeded profiles: every node's load steps by a uniform fraction in ± `spread`
    of its load at t = 0, at a uniform time in `window` × `horizon`."""
    rng = np.random.default_rng(seed)
    nominal = np.asarray(network.load_powers(0.0))
    k = len(network.nodes)
    return NetworkProfiles(
        jnp.asarray(rng.uniform(-spread, spread, (n, k)) * nominal),
        jnp.asarray(rng.uniform(window[0] * horizon, window[1] * horizon, (n, k))))


def _source_quadratures(network: ej.Network) -> tuple[str, ...]:
    """The names of each source's cost integrals, in the order of the network's `"q"`
    states: `ClosedLoop.quadrature_names` of a source's single loop (the network runs
    its sources so; the load does not change the names)."""
    s = jax.tree.map(lambda a: a[0], network.sources)
    return ej.ClosedLoop(s.plant, ej.ConstantLoad(0.0), s.controller, ej.ConstantLoad(0.0),
                         jnp.asarray(s.v_ref, float)).quadrature_names


class NetworkTuningProblem(eqx.Module):
    """The sources' energy-law gains of `network` (every source runs FBLC or SMC, one law
    for all), tuned jointly over `NetworkProfiles`.

    - `shared`: one pair of gains for every source (`K1`, `K2`), or one pair per source
      (`n1.K1`, `n1.K2`, ...; the default).
    - `horizon` [s], `band` [V] (the cost's scale), `effort_weight` ($w_u$).
    - `bounds`: `(lower, upper)` of every gain (default 1e-2 .. 1e4).
    - `gradient`: `"reverse"` (a backward pass through each solve, whose cost does not
      grow with the 2 × sources parameters), `"forward"` (through the solver),
      `"sensitivity"` (`ej.ForwardSensitivity`: the sensitivities integrated in the dense
      Rosenbrock steps, every direction in one solve, each costing about one more forward
      pass; not with the sparse solver or an explicit one) or `"auto"` (the default:
      `"sensitivity"` for at most `tuning.SENSITIVITY_MAX_PARAMETERS` (5) parameters where
      the solver takes it, else `"reverse"`; `gradient_mode` says which).
    - `communication`: `None` (ideal) or `ej.Sampled(period)`. With ideal communication
      the energy laws reject the load steps almost exactly whatever their gains (the
      cost is flat); the gains matter through a sampled link.
    """

    network: ej.Network
    horizon: float
    band: float
    effort_weight: float
    gain_map: GainMap
    shared: bool = eqx.field(static=True)
    rtol: float = 1e-8
    atol: float = 1e-8
    max_steps: int = eqx.field(static=True, default=20_000)
    chunk_size: int = eqx.field(static=True, default=ej.DEFAULT_CHUNK_SIZE)
    devices: str | None = eqx.field(static=True, default=None)
    gradient: str = eqx.field(static=True, default="auto")
    communication: ej.Sampled | None = eqx.field(static=True, default=None)
    solver: object = None

    def __init__(self, network, *, horizon=1.0, band=0.8, effort_weight=0.01, shared=False,
                 bounds=(1e-2, 1e4), rtol=1e-8, atol=1e-8, max_steps=20_000,
                 chunk_size=ej.DEFAULT_CHUNK_SIZE, devices=None, gradient="auto",
                 communication=None, solver=None, projected_bounds=False):
        if not isinstance(network, ej.Network) or not network.controlled:
            raise TypeError("NetworkTuningProblem needs an energyjax Network whose sources run "
                            "controllers")
        law = type(network.sources.controller)
        if law not in GAIN_NAMES:
            raise TypeError(f"NetworkTuningProblem tunes FBLC or SMC at the sources, got "
                            f"{law.__name__}")
        if gradient not in NETWORK_GRADIENT_MODES:
            raise ValueError(f"NetworkTuningProblem.gradient must be one of "
                             f"{NETWORK_GRADIENT_MODES}, got {gradient!r}")
        if gradient == "sensitivity":
            reason = ej.ForwardSensitivity.refusal(solver=solver)
            if reason is not None:
                raise ValueError(f"NetworkTuningProblem(gradient='sensitivity'): {reason}")
        for name, v in (("horizon", horizon), ("band", band)):
            ej.check_positive(f"NetworkTuningProblem.{name}", v)
        ej.check_nonnegative("NetworkTuningProblem.effort_weight", effort_weight)
        pair = GAIN_NAMES[law]
        names = pair if shared else tuple(f"{n}.{g}" for n in network.source_nodes for g in pair)
        lo, hi = bounds
        self.network, self.horizon, self.band = network, float(horizon), float(band)
        self.effort_weight, self.shared = float(effort_weight), bool(shared)
        self.gain_map = GainMap(names, jnp.full(len(names), float(lo)),
                                jnp.full(len(names), float(hi)), projected=projected_bounds)
        self.rtol, self.atol, self.max_steps = rtol, atol, max_steps
        self.chunk_size, self.devices, self.gradient = chunk_size, devices, gradient
        if communication is not None and not isinstance(communication, ej.Sampled):
            raise TypeError(f"NetworkTuningProblem.communication must be None or Sampled, got "
                            f"{type(communication).__name__}")
        self.communication = communication
        self.solver = solver

    @property
    def gradient_mode(self) -> str:
        """The mode `batch_value_and_grad` runs: `gradient`, with `"auto"` resolved to
        `"sensitivity"` for at most `SENSITIVITY_MAX_PARAMETERS` parameters where the
        solver takes it (a dense Rosenbrock solver), else `"reverse"`."""
        if self.gradient != "auto":
            return self.gradient
        if (len(self.gain_names) <= SENSITIVITY_MAX_PARAMETERS
                and ej.ForwardSensitivity.refusal(solver=self.solver) is None):
            return "sensitivity"
        return "reverse"

    @property
    def gain_names(self):
        return self.gain_map.names

    @property
    def _pair(self):
        return GAIN_NAMES[type(self.network.sources.controller)]

    def gains(self, network=None):
        """The gains of `network` (default the problem's), in `gain_names` order."""
        c = (self.network if network is None else network).sources.controller
        a, b = (jnp.asarray(getattr(c, g), float) for g in self._pair)
        if self.shared:
            return jnp.stack([a[0], b[0]])
        return jnp.stack([a, b], axis=1).ravel()

    def network_with(self, gains) -> ej.Network:
        """The network with every source's gains replaced by `gains`."""
        gains = jnp.asarray(gains, float)
        s = len(self.network.source_nodes)
        pairs = jnp.broadcast_to(gains, (s, 2)) if self.shared else gains.reshape(s, 2)
        g1, g2 = self._pair
        return eqx.tree_at(
            lambda n: (getattr(n.sources.controller, g1), getattr(n.sources.controller, g2)),
            self.network, (pairs[:, 0], pairs[:, 1]))

    def sample_cost(self, theta, profile, adjoint=None):
        """`(cost, terms, status)` of one profile at parameters `theta`."""
        net = self.network_with(self.gain_map.to_gains(theta)).with_load_steps(
            profile.amplitude, profile.t_step, profile.rate)
        y0 = net.initial_state()
        kw = dict(stepsize_controller=ej.default_stepsize_controller(self.rtol, self.atol),
                  max_steps=self.max_steps, solver=self.solver,
                  adjoint=dfx.ForwardMode() if adjoint is None else adjoint)
        if self.communication is None:
            sol = ej.simulate(net, y0, self.horizon, ts=jnp.array([0.0, self.horizon]), **kw)
        else:
            sol = ej.simulate(net, y0, self.horizon, communication=self.communication, **kw)
        q = sol.ys["q"][-1]  # (sources, quadratures)
        names = _source_quadratures(net)
        scale = self.band**2 * self.horizon
        tracking = jnp.mean(q[:, names.index("tracking")]) / scale
        effort = jnp.mean(q[:, names.index("effort")]) / scale
        cost = tracking + self.effort_weight * effort
        return cost, {"tracking": tracking, "effort": effort}, sol.status
