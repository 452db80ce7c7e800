r"""Tuning the energy laws of every source of a DC network jointly.

`NetworkTuningProblem` has what `tune`, `batch_cost` and `batch_value_and_grad` use
(`gain_map`, `gain_names`, `gains()`, `sample_cost`, `gradient`, `chunk_size`, `devices`),
so the optimiser, its stopping rules, checkpoints and failed-sample masking are the
single loop's. A profile is a load step at every node (`NetworkProfiles`) or a disturbed
run of the Monte Carlo's (`energyjax.NetworkScenarios`: load steps, plant spread, a trip
or an unplug, starts off the references). Besides the energy laws' gains it tunes
integral action's `KI` and the draw filter's bandwidth where the network has them.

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
from ._risk import AbstractRisk, Mean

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


#: the default bounds of each kind of network parameter
NETWORK_BOUNDS = {"gain": (1e-2, 1e4), "KI": (1e-3, 1e3), "omega": (1e2, 1e5),
                  "pole": (1e-2, 1e4), "width": (1e-2, 1e1)}


def _slow_rate(k1, k2):
    """The rate of the slow root of s^2 + K2 s + K1 (real roots), in its
    cancellation-free form, the square root kept off zero."""
    return 2 * k1 / (k2 + jnp.sqrt(jnp.maximum(k2 * k2 - 4 * k1, 1e-300)))


def _law_fields(controller):
    """`(names, paths)` of the tuned controller fields: the energy law's gains (its own,
    or under `ej.IntegralAction` its law's) and `KI`; `paths` are attribute chains from
    the controller."""
    if isinstance(controller, ej.IntegralAction):
        law = type(controller.law)
        if law not in GAIN_NAMES:
            raise TypeError(f"NetworkTuningProblem tunes FBLC or SMC at the sources (or "
                            f"IntegralAction around one), got IntegralAction({law.__name__})")
        pair = GAIN_NAMES[law]
        return pair + ("KI",), tuple(("law", g) for g in pair) + (("KI",),)
    law = type(controller)
    if law not in GAIN_NAMES:
        raise TypeError(f"NetworkTuningProblem tunes FBLC or SMC at the sources (or "
                        f"IntegralAction around one), got {law.__name__}")
    pair = GAIN_NAMES[law]
    return pair, tuple((g,) for g in pair)


def _tuned_fields(controller, poles, tune_filter, tune_handover=False):
    """What is tuned at each source, in order: the law's fields (with `poles`, FBLC's
    `p1`, `p2` in place of `K1`, `K2`), then `omega` where the filter is tuned and
    `width` where the handover is."""
    law = _law_fields(controller)[0]
    if poles:
        law = ("p1", "p2") + law[2:]
    return law + (("omega",) if tune_filter else ()) + (("width",) if tune_handover else ())


def _get(obj, path):
    for a in path:
        obj = getattr(obj, a)
    return obj


class NetworkTuningProblem(eqx.Module):
    r"""The sources' energy-law parameters of `network`, tuned jointly over
    `NetworkProfiles` (load steps) or `energyjax.NetworkScenarios` (load steps, plant
    spread, trips, unplugs and off-reference starts: the Monte Carlo's samples).

    What is tuned, per source (`n1.K1`, `n1.K2`, ...; the default) or one value for all
    (`shared=True`: `K1`, `K2`, ...):

    - the energy law's gains (FBLC's `K1`, `K2`, SMC's `M0`, `M1`), within `bounds`
      (default 1e-2 .. 1e4);
    - where every source runs `ej.IntegralAction` around the law, its `KI` [1/s] too,
      within `integral_bounds` (default 1e-3 .. 1e3);
    - with `tune_filter=True` (the network has a `DrawFilter`), the filter's bandwidth
      `omega` [rad/s] too, within `filter_bounds` (default 1e2 .. 1e5);
    - with `tune_handover=True` (the network has a `Handover`, and `shared=True`: the
      handover is the network's, one for every source), its `width` [A] too, within
      `handover_bounds` (default 1e-2 .. 10).

    - `horizon` [s], `band` [V] (the cost's scale), `effort_weight` ($w_u$).
    - `gradient`: `"reverse"` (a backward pass through each solve, whose cost does not
      grow with the parameters), `"forward"` (through the solver),
      `"sensitivity"` (`ej.ForwardSensitivity`: the sensitivities integrated in the dense
      Rosenbrock steps, every direction in one solve, each costing about one more forward
      pass; not with the sparse solver or an explicit one) or `"auto"` (the default:
      `"sensitivity"` for at most `tuning.SENSITIVITY_MAX_PARAMETERS` (5) parameters where
      the solver takes it, else `"reverse"`; `gradient_mode` says which).
    - `communication`: `None` (ideal) or `ej.Sampled(period)`. With ideal communication
      the energy laws reject the load steps almost exactly whatever their gains (the
      cost is flat); the gains matter through a sampled link.

    - `poles=True` (FBLC only): FBLC's gains tuned as the rates of its designed error
      dynamics instead. The energy error obeys $\ddot e + K_2\dot e + K_1 e = 0$, whose
      roots are $-p_1$ and $-p_2$ with $K_1 = p_1 p_2$, $K_2 = p_1 + p_2$; the tuned
      names are `p1`, `p2` [1/s] within `pole_bounds` (default 1e-2 .. 1e4), so the
      lower bound is the slowest rate the designed mode can have. With $K_1$ and $K_2$
      tuned apart a short horizon's cost barely sees the slow root ($\approx K_1/K_2$
      where $K_2^2 \gg K_1$), and the tuner can drive it to a time constant of tens of
      seconds. A network whose gains give a complex pair cannot be written so
      (`gains` refuses it). `design_rates` reads the slow rate of any network.

    - `risk`: how the batch's per-sample costs combine into the tuned cost
      (`tuning.Mean()`, the default; `Quantile(q)`, `CVaR(alpha)`, as for a single
      loop). `CVaR(0.75)` tunes the mean of the worst quarter of the samples: the
      trips and unplugs rather than the load steps that most samples are.

    `evaluate` costs any controlled network (droop, the paper's gains) on the same
    profiles, for the comparison a tuned law is judged by.
    """

    network: ej.Network
    horizon: float
    band: float
    effort_weight: float
    gain_map: GainMap
    shared: bool = eqx.field(static=True)
    tune_filter: bool = eqx.field(static=True, default=False)
    tune_handover: bool = eqx.field(static=True, default=False)
    rtol: float = 1e-8
    atol: float = 1e-8
    max_steps: int = eqx.field(static=True, default=20_000)
    chunk_size: int = eqx.field(static=True, default=ej.DEFAULT_CHUNK_SIZE)
    devices: str | None = eqx.field(static=True, default=None)
    gradient: str = eqx.field(static=True, default="auto")
    communication: ej.Sampled | None = eqx.field(static=True, default=None)
    solver: object = None
    poles: bool = eqx.field(static=True, default=False)
    risk: AbstractRisk = Mean()

    def __init__(self, network, *, horizon=1.0, band=0.8, effort_weight=0.01, shared=False,
                 bounds=NETWORK_BOUNDS["gain"], integral_bounds=NETWORK_BOUNDS["KI"],
                 tune_filter=False, filter_bounds=NETWORK_BOUNDS["omega"], rtol=1e-8,
                 atol=1e-8, max_steps=20_000, chunk_size=ej.DEFAULT_CHUNK_SIZE, devices=None,
                 gradient="auto", communication=None, solver=None, projected_bounds=False,
                 poles=False, pole_bounds=NETWORK_BOUNDS["pole"], risk=Mean(),
                 tune_handover=False, handover_bounds=NETWORK_BOUNDS["width"]):
        if not isinstance(network, ej.Network) or not network.controlled:
            raise TypeError("NetworkTuningProblem needs an energyjax Network whose sources run "
                            "controllers")
        fields, _ = _law_fields(network.sources.controller)
        if gradient not in NETWORK_GRADIENT_MODES:
            raise ValueError(f"NetworkTuningProblem.gradient must be one of "
                             f"{NETWORK_GRADIENT_MODES}, got {gradient!r}")
        if gradient == "sensitivity":
            reason = ej.ForwardSensitivity.refusal(solver=solver)
            if reason is not None:
                raise ValueError(f"NetworkTuningProblem(gradient='sensitivity'): {reason}")
        for flag, on, part, what, how in (
                ("tune_filter", tune_filter, network.draw_filter, "the draw filter's bandwidth",
                 "network.with_draw_filter(ej.DrawFilter(omega))"),
                ("tune_handover", tune_handover, network.handover, "the handover's width",
                 "network.with_handover(ej.Handover(ej.Proportional(), width))")):
            if not isinstance(on, bool):
                raise TypeError(f"NetworkTuningProblem.{flag} must be True or False, got "
                                f"{on!r}")
            if on and part is None:
                raise ValueError(f"NetworkTuningProblem({flag}=True) tunes {what}: give the "
                                 f"network one ({how})")
        if tune_handover and not shared:
            raise ValueError("NetworkTuningProblem(tune_handover=True): the handover is the "
                             "network's, one width for every source; tune it with "
                             "shared=True")
        for name, v in (("horizon", horizon), ("band", band)):
            ej.check_positive(f"NetworkTuningProblem.{name}", v)
        ej.check_nonnegative("NetworkTuningProblem.effort_weight", effort_weight)
        if not isinstance(risk, AbstractRisk):
            raise TypeError(f"NetworkTuningProblem.risk must be tuning.Mean(), Quantile(q) or "
                            f"CVaR(alpha), got {risk!r}")
        if not isinstance(poles, bool):
            raise TypeError(f"NetworkTuningProblem.poles must be True or False, got {poles!r}")
        if poles and fields[:2] != ("K1", "K2"):
            raise ValueError("NetworkTuningProblem(poles=True) tunes FBLC's designed "
                             "error dynamics (K1, K2): the sources run another law")
        fields = _tuned_fields(network.sources.controller, poles, tune_filter, tune_handover)
        kinds = {"KI": integral_bounds, "omega": filter_bounds, "p1": pole_bounds,
                 "p2": pole_bounds, "width": handover_bounds}
        box = [kinds.get(f, bounds) for f in fields]
        for f, b in zip(fields, box):
            if len(b) != 2 or not (0 < float(b[0]) < float(b[1]) < np.inf):
                raise ValueError(f"NetworkTuningProblem: the bounds of {f} must be (lower, "
                                 f"upper) with 0 < lower < upper < inf, got {b}")
        if shared:
            names = fields
        else:
            names = tuple(f"{n}.{g}" for n in network.source_nodes for g in fields)
            box = box * len(network.source_nodes)
        self.network, self.horizon, self.band = network, float(horizon), float(band)
        self.effort_weight, self.shared = float(effort_weight), bool(shared)
        self.tune_filter, self.tune_handover = tune_filter, tune_handover
        self.gain_map = GainMap(names, jnp.asarray([float(b[0]) for b in box]),
                                jnp.asarray([float(b[1]) for b in box]),
                                projected=projected_bounds)
        self.rtol, self.atol, self.max_steps = rtol, atol, max_steps
        self.chunk_size, self.devices, self.gradient = chunk_size, devices, gradient
        if communication is not None and not isinstance(communication, ej.Sampled):
            raise TypeError(f"NetworkTuningProblem.communication must be None or Sampled, got "
                            f"{type(communication).__name__}")
        self.communication = communication
        self.solver = solver
        self.poles = poles
        self.risk = risk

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
    def fields(self) -> tuple[str, ...]:
        """What is tuned at each source, in order (`K1`, `K2`, or with `poles` `p1`, `p2`;
        then `KI`, `omega`, `width` where tuned)."""
        return _tuned_fields(self.network.sources.controller, self.poles, self.tune_filter,
                             self.tune_handover)

    def _leaves(self, net):
        """The tuned leaves of `net`, in `fields` order (each per source or a scalar)."""
        c = net.sources.controller
        leaves = [_get(c, p) for p in _law_fields(c)[1]]
        if self.tune_filter:
            leaves.append(net.draw_filter.omega)
        if self.tune_handover:
            leaves.append(net.handover.width)
        return leaves

    def gains(self, network=None):
        """The parameters of `network` (default the problem's), in `gain_names` order."""
        net = self.network if network is None else network
        s = len(net.source_nodes)
        cols = [jnp.broadcast_to(jnp.asarray(a, float), (s,)) for a in self._leaves(net)]
        if self.poles:
            k1, k2 = cols[0], cols[1]
            if not bool(jnp.all(k2 * k2 >= 4 * k1)):
                raise ValueError(f"NetworkTuningProblem(poles=True): the gains K1 = "
                                 f"{np.asarray(k1).tolist()}, K2 = {np.asarray(k2).tolist()} "
                                 f"give a complex pair of error modes (K2^2 < 4 K1), which "
                                 f"real rates p1, p2 cannot write")
            slow = _slow_rate(k1, k2)
            cols = [slow, k2 - slow] + cols[2:]
        if self.shared:
            return jnp.stack([c[0] for c in cols])
        return jnp.stack(cols, axis=1).ravel()

    def network_with(self, gains) -> ej.Network:
        """The network with every source's tuned parameters replaced by `gains`."""
        gains = jnp.asarray(gains, float)
        s, m = len(self.network.source_nodes), len(self.fields)
        cols = jnp.broadcast_to(gains, (s, m)) if self.shared else gains.reshape(s, m)
        if self.poles:  # K1 = p1 p2, K2 = p1 + p2
            p1, p2 = cols[:, 0], cols[:, 1]
            cols = jnp.concatenate([(p1 * p2)[:, None], (p1 + p2)[:, None], cols[:, 2:]], 1)
        c_paths = _law_fields(self.network.sources.controller)[1]

        def where(n):
            c = n.sources.controller
            out = [_get(c, p) for p in c_paths]
            if self.tune_filter:
                out.append(n.draw_filter.omega)
            if self.tune_handover:
                out.append(n.handover.width)
            return tuple(out)

        # the handover's width is one for the network (tuned shared): a scalar
        return eqx.tree_at(where, self.network, tuple(
            cols[0, j] if f == "width" else cols[:, j] for j, f in enumerate(self.fields)))

    def _cost(self, net, profile, adjoint=None, final=False, solver=None):
        """`(cost, terms, status)` of `net` on one profile; with `final`, also the node
        voltages at the horizon and where the sample should settle."""
        if isinstance(profile, ej.NetworkScenarios):
            net = profile.network(net)
            y0 = profile.initial_state(net)
        else:
            net = net.with_load_steps(profile.amplitude, profile.t_step, profile.rate)
            y0 = net.initial_state()
        kw = dict(stepsize_controller=ej.default_stepsize_controller(self.rtol, self.atol),
                  max_steps=self.max_steps, solver=self.solver if solver is None else solver,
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
        out = cost, {"tracking": tracking, "effort": effort}, sol.status
        if final:
            y_end = jax.tree.map(lambda a: a[-1], sol.ys)
            out += (net.voltages(y_end), net.voltages(net.equilibrium(self.horizon)[0]))
        return out

    def design_rates(self, network=None):
        """Per source of `network` (default the problem's; FBLC at the sources), the rate
        $r$ [1/s] of the law's slow designed error mode: $-r$ is the slow root of
        $s^2 + K_2 s + K_1$ (the real part where the roots are a complex pair)."""
        net = self.network if network is None else network
        c = net.sources.controller
        law = c.law if isinstance(c, ej.IntegralAction) else c
        if not isinstance(law, ej.FeedbackLinearization):
            raise TypeError(f"design_rates reads FBLC's gains, the sources run "
                            f"{type(law).__name__}")
        s = len(net.source_nodes)
        k1, k2 = (jnp.broadcast_to(jnp.asarray(k, float), (s,)) for k in (law.K1, law.K2))
        return jnp.where(k2 * k2 >= 4 * k1, _slow_rate(k1, k2), k2 / 2)

    def sample_cost(self, theta, profile, adjoint=None):
        """`(cost, terms, status)` of one profile at parameters `theta`."""
        return self._cost(self.network_with(self.gain_map.to_gains(theta)), profile, adjoint)

    def evaluate(self, profiles, network=None, *, solver=None, store=None,
                 progress=None) -> dict:
        """Per profile, `network` (default the problem's as it stands; any network of the
        same nodes whose sources run controllers, V–I droop included) under this
        problem's cost, horizon and communication; `solver` for it (default the
        problem's; a sparse solver is per network structure, so another law's network
        takes its own, `network.sparse_solver()`). `store`: a folder that receives each
        chunk's results as it finishes (`energyjax.run_chunks`), so a killed evaluation
        resumes where it stopped; the folder is tied to the network, the problem's
        settings and the profiles, and refused for another. `progress(done, total)`
        (samples) after each chunk, with a store. NumPy arrays:

        - `cost`: the cost (NaN where the sample stopped);
        - `status`: its `energyjax.Status`;
        - `final`: the worst node's relative deviation at the horizon from where the
          sample should settle (its steady state at its final loads and line
          resistances, every source at its reference: `Network.equilibrium`); NaN where
          it stopped. Droop settles below its references by design, and that is in it.
        """
        net = self.network if network is None else network
        if not isinstance(net, ej.Network) or not net.controlled:
            raise TypeError("NetworkTuningProblem.evaluate needs a Network whose sources "
                            "run controllers")
        if net.nodes != self.network.nodes:
            raise ValueError(f"NetworkTuningProblem.evaluate: the network's nodes "
                             f"{net.nodes} are not the problem's {self.network.nodes}")

        def one(p):
            c, _, st, v_end, settled = self._cost(net, p, final=True, solver=solver)
            ok = st == ej.Status.OK
            dev = jnp.max(jnp.abs(v_end - settled) / jnp.abs(settled))
            return dict(cost=jnp.where(ok, c, jnp.nan), status=st,
                        final=jnp.where(ok, dev, jnp.nan))

        if store is None:
            fn = ej.chunked_vmap(one, self.chunk_size, devices=self.devices)
            return {k: np.asarray(v) for k, v in fn(profiles).items()}
        from energyjax.io import tree_digest
        arrays, static = eqx.partition(net, eqx.is_array)
        fingerprint = dict(
            evaluate="NetworkTuningProblem.evaluate",
            network=tree_digest(jax.tree.map(np.asarray, arrays), static),
            settings=repr((self.horizon, self.band, self.effort_weight, self.rtol, self.atol,
                           self.max_steps, self.communication,
                           type(self.solver if solver is None else solver).__name__)))
        out = ej.run_chunks(one, profiles, self.chunk_size, devices=self.devices,
                            store=store, fingerprint=fingerprint, progress=progress)
        return {k: np.array(v) for k, v in out.items()}
