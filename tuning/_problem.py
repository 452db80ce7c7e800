r"""A tuning problem: plant, controller, horizon, cost; batch costs and gradients.

Gradients are forward-mode (one tangent per gain, by default integrated as
sensitivities with the state, `ej.ForwardSensitivity`): for the
two gains of FBLC or SMC that is cheaper than reverse mode (BENCHMARKS.md) and
it runs on every device. A sample is *failed* when its solve did not end `ok`
or its cost or gradient is not finite; failed samples are left out of the batch
mean (masked, so their NaN never reaches the sum), counted and reported.
"""

import diffrax as dfx
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import energyjax as ej

from ._costs import CostScales, CostWeights, cost_scales, trajectory_cost
from ._risk import AbstractRisk, Mean
from ._stability import SampledStability


class GainMap(eqx.Module):
    r"""Unconstrained parameters $\theta$ ↔ positive gains.

    Without bounds $g = e^{\theta}$. With bounds $0 < l < g < h$ and
    $\Delta = \log h - \log l$, $\log g = \log l + \Delta\,\mathrm{sigmoid}(4\theta/\Delta)$,
    whose slope $d\log g/d\theta$ is 1 mid-range. Either way a step in $\theta$ is
    a relative change of the gain, so one learning rate suits gains of any size.

    The sigmoid's slope vanishes towards the bounds, so a gain the cost drives there
    loses its gradient on the way. `projected=True` (with bounds) keeps $g = e^\theta$,
    slope 1 everywhere, and holds $\theta$ in the box $[\log l, \log h]$ instead: `tune`
    projects each step onto it (`project`) and its gradient test leaves out the
    components that point out of the box at a bound (`free_gradient`), so a gain can
    end on its bound with the gradient that pushes it there.
    """

    names: tuple[str, ...] = eqx.field(static=True)
    lower: jnp.ndarray | None = None
    upper: jnp.ndarray | None = None
    projected: bool = eqx.field(static=True, default=False)

    def __check_init__(self):
        if (self.lower is None) != (self.upper is None):
            raise ValueError("GainMap: give both lower and upper bounds, or neither")
        if self.lower is not None:
            lo, hi = np.asarray(self.lower, float), np.asarray(self.upper, float)
            if lo.shape != (len(self.names),) or hi.shape != lo.shape:
                raise ValueError(
                    f"GainMap bounds must have shape ({len(self.names)},) for gains "
                    f"{self.names}, got {lo.shape} and {hi.shape}"
                )
            if not (np.all(lo > 0) and np.all(hi > lo) and np.all(np.isfinite(hi))):
                raise ValueError(
                    f"GainMap bounds must satisfy 0 < lower < upper < inf, got {lo} and {hi}"
                )
        if not isinstance(self.projected, bool):
            raise ValueError(f"GainMap.projected must be True or False, got "
                             f"{self.projected!r}")
        if self.projected and self.lower is None:
            raise ValueError("GainMap.projected holds the gains in their bounds: give "
                             "lower and upper bounds")

    def to_gains(self, theta):
        if self.lower is None or self.projected:
            return jnp.exp(theta)
        lo, hi = jnp.log(self.lower), jnp.log(self.upper)
        return jnp.exp(lo + (hi - lo) * jax.nn.sigmoid(4 * theta / (hi - lo)))

    def to_theta(self, gains):
        gains = jnp.asarray(gains, float)
        if gains.shape != (len(self.names),) or not bool(jnp.all(gains > 0)):
            raise ValueError(
                f"gains {self.names} must be {len(self.names)} positive numbers, got {gains}"
            )
        if self.lower is None:
            return jnp.log(gains)
        if self.projected:
            if not bool(jnp.all((gains >= self.lower) & (gains <= self.upper))):
                raise ValueError(
                    f"gains {self.names} = {gains} must lie within the bounds "
                    f"{np.asarray(self.lower)} .. {np.asarray(self.upper)}"
                )
            return jnp.log(gains)
        lo, hi = jnp.log(self.lower), jnp.log(self.upper)
        if not bool(jnp.all((gains > self.lower) & (gains < self.upper))):
            raise ValueError(
                f"gains {self.names} = {gains} must lie strictly inside the bounds "
                f"{np.asarray(self.lower)} .. {np.asarray(self.upper)}"
            )
        s = (jnp.log(gains) - lo) / (hi - lo)
        return (hi - lo) / 4 * (jnp.log(s) - jnp.log1p(-s))

    def project(self, theta):
        """`theta` held in the box of the bounds (`projected`); otherwise unchanged."""
        if not self.projected:
            return theta
        return jnp.clip(theta, jnp.log(self.lower), jnp.log(self.upper))

    def free_gradient(self, theta, grad):
        """`grad` less its components that point out of the box at a bound (a descent
        step would leave it there; `projected` only, otherwise unchanged)."""
        if not self.projected:
            return grad
        theta, grad = jnp.asarray(theta), jnp.asarray(grad)
        lo, hi = jnp.log(self.lower), jnp.log(self.upper)
        out = ((theta >= hi) & (grad < 0)) | ((theta <= lo) & (grad > 0))
        return jnp.where(out, 0.0, grad)


#: the energy laws' gains, as their classes declare them (`AbstractController.tunable`)
GAIN_NAMES = {law: law.tunable_names() for law in (ej.FeedbackLinearization, ej.SlidingMode)}


def default_gain_names(controller) -> tuple[str, ...] | None:
    """The gains `make_problem` tunes by default: an energy law's (`GAIN_NAMES`), and
    around `ej.IntegralAction` its law's (`law.K1`, ...) and `KI`; `None` for any other
    controller."""
    if isinstance(controller, ej.IntegralAction):
        inner = GAIN_NAMES.get(type(controller.law))
        return None if inner is None else tuple(f"law.{n}" for n in inner) + ("KI",)
    return GAIN_NAMES.get(type(controller))
GRADIENT_MODES = ("auto", "forward", "sensitivity", "reverse")
#: `gradient="auto"` integrates the sensitivities (or, where the solve cannot take them,
#: runs forward mode) up to this many parameters, and reverse mode above. Each direction
#: costs about one forward pass more (a value and gradient cost 2.84, 4.17 and 5.68
#: forward passes at 2, 3 and 5 parameters on the RLC FBLC preset; 2.85 at 2 and 8.78 at
#: 8 through ring4's 1 ms link), reverse mode 6.2-7.4 at any number
#: (`benchmarks/tuning_gradient_mode.py`): they meet near 6.
SENSITIVITY_MAX_PARAMETERS = 5


class TuningProblem(eqx.Module):
    """What is tuned, on what, against which cost.

    **Arguments:**

    - `plant`, `controller`: the controller's gains (`GAIN_NAMES`: K1, K2 for FBLC,
      M0, M1 for SMC) are what is tuned; its other fields (the SMC switch) stay.
    - `horizon` [s], `y_ref`, `band` (the cost's output scale, units of y).
    - `weights` (`CostWeights`), `scales` (`CostScales`; default from `cost_scales`
      at `y_ref` and `nominal_load`).
    - `gain_map`: `GainMap` (default: exp, no bounds).
    - `rtol`, `atol`, `max_steps`, `solver` (default `simulate`'s): the solve.
    - `chunk_size`, `devices`: passed to `ej.chunked_vmap`.
    - `gradient`: how `batch_value_and_grad` differentiates each sample:
      `"sensitivity"` (the sensitivities integrated with the state in the same
      Rosenbrock steps, one direction per parameter in one solve, `ej.ForwardSensitivity`),
      `"forward"` (`diffrax.ForwardMode`, differentiating the solver's internals: the
      same gradient to round-off, at a higher cost: each parameter's tangent goes through
      the steps' Jacobians and factorisations), `"reverse"` (a backward pass through the solve,
      `diffrax.RecursiveCheckpointAdjoint`: a cost about independent of the number of
      parameters, against a longer compile and memory for the checkpoints) or `"auto"`
      (the default: up to `SENSITIVITY_MAX_PARAMETERS` (5) parameters `"sensitivity"`
      where the solve can take it, else `"forward"`; above, `"reverse"`; see
      `gradient_mode`). `benchmarks/tuning_gradient_mode.py` measures them.
    - `limits`: actuator and state limits of the loop (`ej.Limits`, e.g.
      `plant.rated_limits(width=...)`; default `None`). Tune with a smooth saturation
      (`width > 0`: the cost is differentiable) and evaluate with `limits.exact()`;
      the state ratings enter the cost through its `limit` term.
    - `risk`: how the batch's per-sample costs combine into the tuned cost
      (`tuning.Mean()`, the default; `Quantile(q)`, `CVaR(alpha)`). With profiles on
      a spread of plants (`Profiles.with_plants(plant_spread(...))`), `CVaR(0.9)`
      tunes the mean of the worst tenth of the plants and loads.
    - `digital`: the controller's digital implementation (`ej.Digital`: sampling
      period, computation delay, sensor filters, noise), averaged into the loop;
      default `None`, the continuous law on exact measurements.
    - `stability`: `tuning.SampledStability()` or `None` (default): with `digital`, a
      penalty on the exact sampled loop's modes at each profile's lowest load, added
      to its cost (the averaged model cannot see the processor's once-a-period update
      of the law's state, which is what bounds the gains; see `SampledStability`).
    - `specification`: `ej.Specification(band, settling_time)` or `None` (default): the
      settling specification whose miss the cost's `band_excess` term prices (the
      integral of the output's excess over the band from the settling time on).
    - `handover`: `ej.Handover(fallback, width)` or `None` (default): the conventional
      law that steers where the energy law's map back is singular (see `ej.simulate`).
    """

    plant: ej.AbstractPlant
    controller: ej.AbstractController
    horizon: float
    y_ref: float
    band: float
    weights: CostWeights
    scales: CostScales
    gain_map: GainMap
    rtol: float = 1e-8
    atol: float = 1e-8
    max_steps: int = eqx.field(static=True, default=20_000)
    solver: dfx.AbstractSolver | None = None
    chunk_size: int = eqx.field(static=True, default=ej.DEFAULT_CHUNK_SIZE)
    devices: str | None = eqx.field(static=True, default=None)
    limits: ej.Limits | None = None
    gradient: str = eqx.field(static=True, default="auto")
    risk: AbstractRisk = Mean()
    digital: ej.Digital | None = None
    stability: SampledStability | None = None
    specification: ej.Specification | None = None
    handover: ej.Handover | None = None

    def __check_init__(self):
        if self.specification is not None and not isinstance(self.specification,
                                                              ej.Specification):
            raise TypeError(f"TuningProblem.specification must be ej.Specification or None, "
                            f"got {type(self.specification).__name__}")
        if self.weights.band_excess != 0 and self.specification is None:
            raise ValueError("CostWeights.band_excess prices the miss of a settling "
                             "specification: give TuningProblem.specification="
                             "ej.Specification(band, settling_time)")
        if self.stability is not None and not isinstance(self.stability, SampledStability):
            raise TypeError(f"TuningProblem.stability must be tuning.SampledStability or "
                            f"None, got {type(self.stability).__name__}")
        if self.stability is not None and self.digital is None:
            raise ValueError("TuningProblem.stability guards the sampled loop: it needs a "
                             "digital implementation (digital=ej.Digital(...))")
        if self.stability is not None:
            self.digital.check_one_period("TuningProblem.stability (the sampled loop's "
                                          "one-period map)")
        if self.gradient not in GRADIENT_MODES:
            raise ValueError(f"TuningProblem.gradient must be one of {GRADIENT_MODES}, got "
                             f"{self.gradient!r}")
        why = self._sensitivity_refusal() if self.gradient == "sensitivity" else None
        if why is not None:
            raise ValueError(f"TuningProblem.gradient='sensitivity' cannot differentiate this "
                             f"problem's solve: {why}")
        if not isinstance(self.risk, AbstractRisk):
            raise TypeError(f"TuningProblem.risk must be tuning.Mean(), Quantile(q) or "
                            f"CVaR(alpha), got {self.risk!r}")

    def _sensitivity_refusal(self):
        return ej.ForwardSensitivity.refusal(solver=self.solver, controller=self.controller,
                                             digital=self.digital)

    @property
    def gradient_mode(self) -> str:
        """The mode `batch_value_and_grad` runs: `gradient`, with `"auto"` resolved, up to
        `SENSITIVITY_MAX_PARAMETERS` parameters, to `"sensitivity"` where the solve can
        take it (a dense Rosenbrock solver, one solve phase: not exact-sign SMC, not
        `Digital(exact=True)`), else `"forward"`; above, to `"reverse"`."""
        if self.gradient != "auto":
            return self.gradient
        if len(self.gain_names) > SENSITIVITY_MAX_PARAMETERS:
            return "reverse"
        return "forward" if self._sensitivity_refusal() is not None else "sensitivity"

    @property
    def gain_names(self):
        return self.gain_map.names

    def gains(self, controller=None):
        """The tuned parameters' current values, in `gain_names` order (those named
        `plant.<field>` from the plant, the others from `controller`, default the
        problem's)."""
        c = self.controller if controller is None else controller
        return jnp.stack([jnp.asarray(getattr(*_owner(self.plant, c, n)), float)
                          for n in self.gain_names])

    def controller_with(self, gains):
        """The controller with its tuned fields replaced by `gains` (in `gain_names`
        order; the `plant.<field>` entries are left to `with_gains`)."""
        return self.with_gains(gains).controller

    def with_gains(self, gains) -> "TuningProblem":
        """The problem with every tuned parameter, of the controller and of the plant,
        replaced by `gains` (in `gain_names` order)."""
        names = self.gain_names

        def where(p):
            return tuple(getattr(*_owner(p.plant, p.controller, n)) for n in names)

        return eqx.tree_at(where, self, tuple(gains[i] for i in range(len(names))))

    def simulate(self, controller, profile, *, ts, adjoint=None):
        """One closed loop for one profile (`Profiles[i]`): on the profile's own plant
        where it has one (`Profiles.with_plants`), the controller designed on the
        problem's plant (`model`)."""
        own = getattr(profile, "plant", None)
        tuned = [n for n in self.gain_names if n.startswith("plant.")]
        if own is not None and tuned:
            raise ValueError(f"profiles on their own plants (Profiles.with_plants) cannot "
                             f"also tune the plant's {tuned}: tune the controller's gains")
        return ej.simulate(
            self.plant if own is None else own,
            profile.load,
            controller,
            profile.x0,
            self.horizon,
            y_ref=self.y_ref,
            u0=profile.u0,
            ts=ts,
            solver=self.solver,
            stepsize_controller=ej.default_stepsize_controller(self.rtol, self.atol),
            max_steps=self.max_steps,
            interactions=False,
            quadratures=True,  # the cost's integrals
            adjoint=adjoint,
            overshoot_band=self.weights.overshoot_band * self.scales.y,
            limits=self.limits,
            model=None if own is None else self.plant,
            digital=self.digital,
            specification=self.specification,
            handover=self.handover,
        )

    def sample_cost(self, theta, profile, adjoint=None):
        """`(cost, terms, status)` of one profile at parameters `theta` (`adjoint`: the
        solve's, default `diffrax.ForwardMode()`, for values and forward-mode tangents)."""
        problem = self.with_gains(self.gain_map.to_gains(theta))
        ts = jnp.array([0.0, self.horizon])
        sol = problem.simulate(problem.controller, profile, ts=ts,
                               adjoint=dfx.ForwardMode() if adjoint is None else adjoint)
        cost, terms = trajectory_cost(sol, self.weights, self.scales)
        if self.stability is not None:
            penalty = self.stability(problem, problem.controller, profile)
            cost, terms = cost + penalty, dict(terms, sampled_stability=penalty)
        return cost, terms, sol.status


def _owner(plant, controller, name):
    """`(object, field)` of a tuned parameter's name: `plant.<path>` is the plant's, any
    other name a path in the controller; a path is fields joined by dots (`K1`,
    `plant.C`, `inner.K_i` for a field of a controller's sub-module)."""
    root, path = (plant, name[len("plant."):]) if name.startswith("plant.") else (
        controller, name)
    *parents, field = path.split(".")
    for p in parents:
        root = getattr(root, p, None)
    return root, field


class _Marker:
    """A stand-in leaf that remembers where it was (see `_selected_names`)."""

    def __init__(self, path):
        self.path = path


def _selected_names(plant, controller, where):
    """The names (`_owner` paths) of the leaves that `where(plant, controller)` selects,
    as `eqx.tree_at`'s `where` does: it is called on copies whose leaves are markers."""
    def name(path):
        keys = [getattr(k, "name", None) for k in path[1:]]
        if None in keys:  # an item of a list or dict: not a named field
            return None
        return ".".join((["plant"] if path[0].idx == 0 else []) + keys)

    tree = (plant, controller)
    paths = [p for p, _ in jax.tree_util.tree_flatten_with_path(tree)[0]]
    marked = jax.tree_util.tree_unflatten(jax.tree.structure(tree),
                                          [_Marker(name(p)) for p in paths])
    try:
        picked = where(*marked)
    except (TypeError, AttributeError) as e:
        raise ValueError(
            "make_problem: params(plant, controller) must select fields of the plant or the "
            f"controller, as eqx.tree_at's where does, not compute with them ({e})") from None
    picked = tuple(picked) if isinstance(picked, (tuple, list)) else (picked,)
    names = []
    for i, leaf in enumerate(picked):
        if not isinstance(leaf, _Marker) or leaf.path is None:
            raise ValueError(
                f"make_problem: params(plant, controller) must return fields of the plant "
                f"or the controller (array leaves, as eqx.tree_at's where does), but item {i}"
                f" is {type(leaf).__name__}{'' if isinstance(leaf, _Marker) else ' (computed)'}"
            )
        names.append(leaf.path)
    if len(set(names)) != len(names):
        raise ValueError(f"make_problem: params selects a field twice: {names}")
    return tuple(names)


def make_problem(plant, controller, *, horizon, y_ref, band, nominal_load, weights=None,
                 scales=None, bounds=None, params=None, projected_bounds=False,
                 **kw) -> TuningProblem:
    """A `TuningProblem` with scales from `cost_scales(plant, y_ref, nominal_load, band)`.
    `bounds`: `None` or `(lower, upper)` arrays of the gains; `projected_bounds=True`
    holds the gains in them by projection rather than the sigmoid map (`GainMap`).
    `params`: the names of the
    controller's fields to tune, each a positive scalar (default: the energy laws'
    gains, `GAIN_NAMES`, and around `ej.IntegralAction` `law.K1`, `law.K2`, `KI`; give
    them to tune another controller, such as a benchmark's `("K_i", "K_v")` for a fair
    comparison). A name `plant.<field>` tunes a positive
    scalar field of the plant, e.g. `("K1", "K2", "plant.C")` sizes the capacitor with
    the gains; the controller is built on the tuned plant (co-design: it knows it). A
    dotted name reaches a field of a sub-module (`inner.K_i`).

    `params` may also select the leaves as `eqx.tree_at` does: a function of `(plant,
    controller)` returning the fields, e.g. `params=lambda p, c: (c.K1, c.K2, p.C)`, the
    same problem as the names above. Every selected field must be a positive scalar."""
    if callable(params):
        params = _selected_names(plant, controller, params)
    names = default_gain_names(controller) if params is None else tuple(params)
    if names is None:
        raise TypeError(
            f"controller {type(controller).__name__} has no default gains to tune "
            f"(those of {[c.__name__ for c in GAIN_NAMES]}, alone or in IntegralAction): "
            f"pass params=(field names)"
        )
    if not isinstance(controller, ej.AbstractController):
        raise TypeError(f"controller must be an energyjax controller, got "
                        f"{type(controller).__name__}")
    for name in names:
        owner, field = _owner(plant, controller, name) if isinstance(name, str) else (
            controller, None)
        value = getattr(owner, field, None) if isinstance(field, str) else None
        if value is None or not eqx.is_array(value) or jnp.ndim(value) != 0:
            raise ValueError(f"make_problem: params must name scalar array fields of "
                             f"{type(controller).__name__} (or plant.<field> of "
                             f"{type(plant).__name__}), got {name!r}")
        if not float(value) > 0:
            raise ValueError(f"make_problem: {type(owner).__name__}.{field} = "
                             f"{float(value)} must be > 0 to be tuned (gains are e^theta)")
    for name, value in (("horizon", horizon), ("y_ref", y_ref), ("band", band),
                        ("nominal_load", nominal_load)):
        ej.check_scalar(f"make_problem: {name}", value)
        if name == "nominal_load":
            ej.check_finite("make_problem: nominal_load (load power, W)", value)
        elif not (np.isfinite(float(value)) and float(value) > 0):
            raise ValueError(f"make_problem: {name} must be finite and > 0, got {value!r}")
    gain_map = GainMap(names) if bounds is None else GainMap(
        names, jnp.asarray(bounds[0], float), jnp.asarray(bounds[1], float),
        projected=projected_bounds,
    )
    return TuningProblem(
        plant=plant,
        controller=controller,
        horizon=float(horizon),
        y_ref=float(y_ref),
        band=float(band),
        weights=CostWeights() if weights is None else weights,
        scales=cost_scales(plant, y_ref, nominal_load, band) if scales is None else scales,
        gain_map=gain_map,
        **kw,
    )


class BatchCost(eqx.Module):
    """The batch cost at one point.

    `cost`: mean over the samples that did not fail (`inf` if all failed); `grad`:
    its gradient in θ (`None` for a value-only evaluation); `terms`: the mean of each
    unweighted term over the same samples; `n_failed`; per sample: `costs`,
    `status` (`energyjax.Status` codes; `NONFINITE` also when the solve was ok but
    the cost or its gradient was not finite) and `failed`.
    """

    cost: jnp.ndarray
    grad: jnp.ndarray | None
    terms: dict
    n_failed: jnp.ndarray
    costs: jnp.ndarray
    status: jnp.ndarray
    failed: jnp.ndarray

    @classmethod
    def from_samples(cls, costs, terms, status, jac=None, risk=None) -> "BatchCost":
        """The batch cost of per-sample results, for a batch evaluated another way than
        `batch_cost` (e.g. gains that differ between samples).

        **Arguments:**

        - `costs`: `(samples,)`; `terms`: `{name: (samples,)}`; `status`: `(samples,)`
          `energyjax.Status` codes.
        - `jac`: `(samples, parameters)`, each sample's gradient, or `None` (value only).

        - `risk`: how the samples' costs are combined (`tuning.Mean()`, the default;
          `Quantile(q)`, `CVaR(alpha)`): `cost`, `grad` and `terms` are then the
          measure's weighted sums over the samples that did not fail.

        A sample fails where its status is not `OK` or its cost or gradient is not
        finite; the means leave it out.
        """
        finite = jnp.isfinite(costs)
        if jac is not None:
            finite = finite & jnp.all(jnp.isfinite(jac), axis=-1)
        status = jnp.where((status == ej.Status.OK) & ~finite, ej.Status.NONFINITE, status)
        ok = status == ej.Status.OK
        n_ok = jnp.sum(ok)
        if risk is not None and not isinstance(risk, Mean):
            w = risk.weights(jnp.where(ok, costs, 0.0), ok)

            def wsum(v):
                return jnp.sum(jnp.where(ok, w * v, 0.0))

            grad = None if jac is None else jnp.sum(
                jnp.where(ok[:, None], w[:, None] * jac, 0.0), axis=0)
            return cls(
                cost=jnp.where(n_ok > 0, wsum(costs), jnp.inf), grad=grad,
                terms={k: wsum(v) for k, v in terms.items()}, n_failed=jnp.sum(~ok),
                costs=costs, status=status, failed=~ok)
        denom = jnp.maximum(n_ok, 1)
        cost = jnp.where(n_ok > 0, jnp.sum(jnp.where(ok, costs, 0.0)) / denom, jnp.inf)
        grad = None
        if jac is not None:
            grad = jnp.sum(jnp.where(ok[:, None], jac, 0.0), axis=0) / denom
        mean_terms = {k: jnp.sum(jnp.where(ok, v, 0.0)) / denom for k, v in terms.items()}
        return cls(
            cost=cost, grad=grad, terms=mean_terms, n_failed=jnp.sum(~ok), costs=costs,
            status=status, failed=~ok,
        )


def _risk(problem):
    """The problem's risk measure (`None` for a problem without one: the mean)."""
    return getattr(problem, "risk", None)


@eqx.filter_jit
def batch_cost(problem: TuningProblem, theta, profiles) -> BatchCost:
    """The batch cost at `theta` (value only), vmapped in chunks over `profiles`."""

    def one(profile):
        return problem.sample_cost(theta, profile)

    costs, terms, status = ej.chunked_vmap(one, problem.chunk_size, devices=problem.devices)(
        profiles
    )
    return BatchCost.from_samples(costs, terms, status, risk=_risk(problem))


@eqx.filter_jit
def batch_value_and_grad(problem: TuningProblem, theta, profiles) -> BatchCost:
    """The batch cost and its gradient in `theta`, per sample by `problem.gradient_mode`:
    sensitivity or forward mode (each sample's cost and Jacobian row from one solve with
    `len(theta)` tangents) or reverse mode (a backward pass through each sample's solve);
    failed samples are masked out of both."""
    mode = problem.gradient_mode
    if mode == "reverse":
        return _reverse(problem, theta, profiles)
    basis = jnp.eye(theta.shape[0], dtype=theta.dtype)
    adjoint = ej.ForwardSensitivity() if mode == "sensitivity" else None

    def one(profile):
        def f(th):
            c, terms, status = problem.sample_cost(th, profile, adjoint=adjoint)
            return c, (terms, status)

        def along(v):
            return jax.jvp(f, (theta,), (v,), has_aux=True)

        c, dc, (terms, status) = jax.vmap(along)(basis)
        return c[0], dc, jax.tree.map(lambda a: a[0], terms), status[0]

    costs, jac, terms, status = ej.chunked_vmap(
        one, problem.chunk_size, devices=problem.devices
    )(profiles)
    return BatchCost.from_samples(costs, terms, status, jac=jac, risk=_risk(problem))


def _reverse(problem, theta, profiles):
    adjoint = dfx.RecursiveCheckpointAdjoint()

    def one(profile):
        def f(th):
            c, terms, status = problem.sample_cost(th, profile, adjoint=adjoint)
            return c, (terms, status)

        (c, (terms, status)), g = jax.value_and_grad(f, has_aux=True)(theta)
        return c, g, terms, status

    costs, jac, terms, status = ej.chunked_vmap(
        one, problem.chunk_size, devices=problem.devices
    )(profiles)
    return BatchCost.from_samples(costs, terms, status, jac=jac, risk=_risk(problem))


@eqx.filter_jit
def sample_cost(problem: TuningProblem, theta, profile):
    """`(cost, terms, status)` of one profile, unbatched (`Profiles[i]`)."""
    return problem.sample_cost(theta, profile)
