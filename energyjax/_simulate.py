r"""`simulate`: the one front door. A closed loop (plant + load + controller) or a
network, one sample or a batch, the batch run by a strategy (`Chunks`, `Pooled`).

The single loop's solve is here: its arguments checked before anything is traced, the
initial state, the stop conditions, the two-phase solve of exact-sign SMC and the
packaging of a `Solution`. A network's solve is `energyjax.network`'s, reached through
the same `simulate` with the same argument names and defaults.
"""

import diffrax as dfx
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from ._batch import AbstractBatching, Chunks, Pooled, device_split, pad, pooled_solve, shard_over
from ._closed_loop import (
    _PORTS,
    _QUAD,
    ClosedLoop,
    _exact_sign,
    default_solver,
    default_stepsize_controller,
    exogenous_input,
)
from ._controllers import AbstractController
from ._controllers.energy import PhasedSign
from ._fail_fast import fail_fast
from ._digital import Digital
from ._sampled import n_periods, solve_sampled
from ._limits import Limits
from ._loads import AbstractLoad
from ._plants import AbstractPlant
from ._sensitivity import ForwardSensitivity, SolveRun, sensitive_solve
from ._solution import Solution, Status, negative_quadratures, solve_status
from ._validation import _concrete, check_finite, check_positive, check_scalar


class _EventNewton(optx.Newton):
    """`optx.Newton` for the sliding-surface event, with optimistix#221 worked around.

    In optimistix 0.1.0, `Newton(cauchy_termination=False)` reports
    `nonlinear_divergence` at every iterate from the second on that has not yet
    passed its convergence test, and the loop stops there: a Newton iteration that
    needs three steps "diverges". The event then ends the solve `solver_failed`
    (94-99 % of Monte Carlo samples of exact-sign SMC with an exogenous input,
    where the last step before sigma = 0 is long). Here, as in the upstream fix
    (optimistix#230, unreleased), divergence is reported only where the rate test
    says the iterates grow.
    """

    def terminate(self, fn, y, args, options, state, tags):
        terminate, result = super().terminate(fn, y, args, options, state, tags)
        rate = state.diffsize / state.diffsize_prev
        resolution = 10 ** (2 - jnp.finfo(state.diffsize.dtype).precision)
        diverged = (state.step >= 2) & (state.diffsize >= resolution) & (
            ~jnp.isfinite(rate) | (rate > 2))
        spurious = (result == optx.RESULTS.nonlinear_divergence) & ~diverged
        return terminate, optx.RESULTS.where(spurious, optx.RESULTS.successful, result)


def _solve(loop, y0, t0, t1, ts, *, solver, controller, dt0, max_steps, events, adjoint):
    saveat = dfx.SaveAt(subs=[dfx.SubSaveAt(ts=ts), dfx.SubSaveAt(t1=True)])
    event = None
    if events:
        # Boolean conditions stop at the end of the step; only a real-valued one
        # (the sliding surface) needs its crossing located by a root find. Newton
        # stops on the step in time alone (1e-10 s): its default test also asks
        # |sigma| < atol, which round-off in sigma (W, built from energies of order
        # 1e6 J on the generator) can miss; in a batch of 64 generator profiles at
        # M0 = 1.7e4 W/s, 58 (tolerance 1e-12) and 11 (1e-10) ended `solver_failed`.
        root_finder = (
            _EventNewton(rtol=1e-10, atol=1e-10, cauchy_termination=False)
            if "sigma" in events
            else None
        )
        event = dfx.Event(events, root_finder=root_finder)
    return dfx.diffeqsolve(
        dfx.ODETerm(loop.vector_field),
        solver,
        t0,
        t1,
        dt0,
        y0,
        saveat=saveat,
        stepsize_controller=controller,
        max_steps=max_steps,
        event=event,
        throw=False,
        adjoint=adjoint,
    )


def simulate(
    plant: AbstractPlant,
    load: AbstractLoad | None = None,
    controller: AbstractController | None = None,
    x0=None,
    t1=None,
    *,
    y_ref=None,
    u0=None,
    exogenous: AbstractLoad | None = None,
    t0=0.0,
    ts=None,
    n_save: int = 1001,
    solver: dfx.AbstractSolver | None = None,
    stepsize_controller: dfx.AbstractStepSizeController | None = None,
    dt0=1e-6,
    max_steps: int = 100_000,
    interactions: bool = True,
    quadratures: bool = False,
    adjoint: dfx.AbstractAdjoint | None = None,
    map_tol=1e-3,
    overshoot_band=0.0,
    model: AbstractPlant | None = None,
    limits: Limits | None = None,
    digital: Digital | None = None,
    specification=None,
    handover=None,
    communication=None,
    saves_per_period: int = 1,
    batching: AbstractBatching | None = None,
):
    r"""Integrate a closed loop (plant + load + controller) or a network in float64 with
    diffrax: one sample, or a batch run by a `batching` strategy.

    Two forms, one set of argument names and defaults:

    - `simulate(plant, load, controller, x0, t1, *, y_ref, ...)`: the closed loop;
      returns a `Solution`.
    - `simulate(network, y0, t1, ...)`: a `Network` from its state dict `y0`
      (`network.initial_state()`); returns a `NetworkSolution`. `communication`
      (`None`: ideal, `Ideal(rates=False)`, `Sampled(period)`) and `saves_per_period`
      are the network's; `y_ref`, `u0`, `exogenous`, `interactions`, `overshoot_band`,
      `model` and `limits` the loop's.

    **Arguments:**

    - `plant`, `load`, `controller`: the three layers.
    - `x0`: initial physical state, shape `(n_x,)`; with `batching`, `(n, n_x)`.
    - `t1`: horizon [s] (from `t0`, default 0).
    - `y_ref`: output reference (80 V, 377 rad/s).
    - `u0`: initial physical input where the controller integrates it (the RLC's
      applied voltage under the energy laws). Default: `plant.steady_input(y(x0), P(t0))`.
    - `exogenous`: the exogenous input $m(t)$ as a load-like signal (default zero).
    - `ts` (or `n_save` evenly spaced points): the save grid.
    - `solver`: default `default_solver()`, `Rodas5(passive=("q", "z"))`;
      `stepsize_controller`: default
      `default_stepsize_controller()`, `PIDController(rtol=1e-8, atol=1e-8, pcoeff=0.2,
      icoeff=0.4)` over every state; `dt0` (the first step [s]; `None`: diffrax's
      selection from the vector field at `t0`), `max_steps`, `adjoint`: passed on.
    - `interactions`: integrate the interaction variables $z$ as extra states.
    - `quadratures`: also integrate the cost quadratures (`Solution.quadratures`: what
      `metrics`' effort and wear and a tuning cost read) as extra states, error-controlled
      with the rest. Off by default: the loop's own states alone are a cheaper step, and
      the solver takes no steps for the integrals' sake; `Solution.quadratures` is then
      empty and `metrics` asks for them. (A network's cost integrals are part of its
      state: `Network.initial_state` gives them where the sources run controllers.)
    - `map_tol`: the solve stops with `SINGULAR_CONTROL_MAP` at the end of the step
      on which `plant.map_margin(x)` falls below this (RLC: $|i_1| < 1$ mA by
      default), and with `PORT_COLLAPSE` when `plant.port_margin(x)` does.
    - `overshoot_band`: the band of the `overshoot` quadrature,
      $\int \max(0, y - y^{ref} - \text{band})^2 dt$ (units of y, default 0).
    - `model`: the plant the controller is designed on, of the plant's type, for
      plant-model mismatch (e.g. nominal parameters against a perturbed plant).
      Default `None`: the controller knows the plant. Not with exact-sign SMC.
    - `limits`: actuator and state limits (`Limits`, e.g. `plant.rated_limits()`):
      the plant receives the controller's input saturated to `[u_min, u_max]`
      (`Solution.u` is that applied input; a controller's own state, such as the
      RLC energy laws' integrated voltage in `Solution.c`, is not limited and can
      wind up), and the relative excess over the state ratings is integrated as
      the quadrature `limit`. Default `None`: no limits. Not with exact-sign SMC.
    - `digital`: the controller as a processor runs it (`Digital`: sampling period,
      computation delay, sensor filters, measurement noise), averaged into continuous
      dynamics, or with `Digital(..., exact=True)` the exact sampled loop (the law at the
      sampling instants, `Solution.ts` the instants nearest `ts`, no interaction
      variables). Default `None`: the law acts continuously on exact measurements. Not
      with exact-sign SMC or a rate-limited actuator.
    - `specification`: a settling specification (`Specification(band, settling_time)`)
      whose miss is integrated as the quadrature `band_excess`,
      $\int_{t \ge t_s} \max(0, |y - y^{ref}| - \text{band})^2 dt$ (what a tuning cost
      prices with `CostWeights.band_excess`). Default `None`: no such quadrature.
    - `handover`: `Handover(fallback, width)`, a conventional law that steers where an
      energy law's map back is singular (the RLC at zero inductor current: a start-up
      from rest, a regenerating load); the solve then has no `SINGULAR_CONTROL_MAP`
      stop. Default `None`: the paper's map back, stopped where it is singular.
    - `batching`: `None` (default) solves one sample. `Chunks(size, devices)` or
      `Pooled(lanes, devices)` solve a batch: `x0` has shape `(n, n_x)`, an array leaf of
      `plant`, `load`, `controller`, `exogenous`, `model` or `limits` whose leading axis
      has length `n` is per sample (a load parameter drawn for each, say) and every other
      leaf is shared; `u0` is `None`, a scalar or one value per sample. The result has a
      leading batch axis. `jax.vmap(simulate)` still works, and is what `Chunks` does in
      chunks.

    Exact-sign SMC has a discontinuous right-hand side. It is integrated in two
    smooth phases: a reaching phase with the sign frozen at $\mathrm{sign}(\sigma(0))$
    that ends at the event $\sigma = 0$ (located by Newton's method), then the
    Filippov sliding motion, in which the sign takes its equivalent value
    $\mathrm{clip}(-\dot Q^m/M_\circ, -1, 1)$ that keeps $\dot\sigma = 0$. No
    chattering is simulated; the reaching time is returned. Where $|\dot Q^m|$ exceeds
    $M_\circ$ while sliding, the surface cannot be held and the solve stops with
    `SLIDING_LOST`.

    **Errors and statuses.** Concrete arguments are checked before anything is traced:
    a wrong type, shape or value raises `TypeError`/`ValueError` naming the argument
    ($t_0 < t_1$, `dt0` $> 0$, `ts` finite, strictly increasing, inside $[t_0, t_1]$,
    at least two points, `n_save` $\ge 2$, `map_tol` $> 0$, scalar `y_ref`, `u0`
    and plant/controller parameters, the solver and step-size controller's types and
    tolerances). What can only be seen during the solve is a
    status: a non-finite state, stage or rate (a NaN load power or gain passed as a
    traced value) ends the solve `NONFINITE` within a few steps of where it appears,
    a step that cannot advance (a traced `dt0 = 0`) ends it `SOLVER_FAILED`: the
    step-size controller is wrapped so that such a sample never runs to `max_steps`
    (see `energyjax._fail_fast`). A failure in one sample of a batch stays that sample's.

    **Returns:** a `Solution` (a `NetworkSolution` for a network); failures are reported
    in `status`, never raised.
    """
    from .network import Network

    _check_strategies(solver, stepsize_controller, batching)
    if isinstance(plant, Network):
        from .network._solve import solve_network

        loop_only = dict(y_ref=y_ref, u0=u0, exogenous=exogenous, model=model, limits=limits,
                         digital=digital, specification=specification, handover=handover)
        given = [k for k, v in loop_only.items() if v is not None]
        given += [k for k, v, d in (("interactions", interactions, True),
                                    ("quadratures", quadratures, False),
                                    ("overshoot_band", overshoot_band, 0.0))
                  if not (isinstance(v, (bool, int, float)) and v == d)]
        if given:
            why = (" (a network's cost integrals are part of its state: Network.initial_state "
                   "gives them, \"q\", where the sources run controllers)"
                   if "quadratures" in given else "")
            raise TypeError(f"simulate(network, y0, t1, ...): {', '.join(given)} "
                            f"belong to a single closed loop, not to a network{why}")
        y0 = _one_of("y0", load, "x0", x0)
        horizon = _one_of("t1", controller, "t1", t1)
        return solve_network(plant, y0, horizon, t0=t0, ts=ts, n_save=n_save, solver=solver,
                             stepsize_controller=stepsize_controller, dt0=dt0,
                             max_steps=max_steps, adjoint=adjoint, map_tol=map_tol,
                             communication=communication, saves_per_period=saves_per_period,
                             batching=batching)
    if communication is not None or saves_per_period != 1:
        raise TypeError("simulate: communication and saves_per_period belong to a network "
                        "(simulate(network, y0, t1, ...)), not to a single closed loop")
    for name, value in (("load", load), ("controller", controller), ("x0", x0), ("t1", t1)):
        if value is None:
            raise TypeError(f"simulate(plant, load, controller, x0, t1, *, y_ref, ...): "
                            f"{name} is missing")
    if y_ref is None:
        raise TypeError("simulate: y_ref (the output reference, e.g. 80.0 V for the RLC, "
                        "377.0 rad/s for the generator) is required")
    if not isinstance(quadratures, bool):
        raise TypeError(f"simulate: quadratures must be True or False, got {quadratures!r}")
    exogenous = exogenous_input(exogenous)
    if batching is not None:
        return _simulate_batched(
            plant, load, controller, x0, t1, batching, y_ref=y_ref, u0=u0,
            exogenous=exogenous, model=model, limits=limits, digital=digital,
            specification=specification, handover=handover, overshoot_band=overshoot_band,
            adjoint=adjoint,
            kw=dict(t0=t0, ts=ts, n_save=n_save, solver=solver,
                    stepsize_controller=stepsize_controller, dt0=dt0, max_steps=max_steps,
                    interactions=interactions, quadratures=quadratures, map_tol=map_tol))
    x0 = plant.check_state(x0)
    check_finite("x0", x0)
    _check_arguments(plant, controller, model, t0=t0, t1=t1, ts=ts, n_save=n_save, dt0=dt0,
                     max_steps=max_steps, map_tol=map_tol, y_ref=y_ref, u0=u0,
                     overshoot_band=overshoot_band)
    loop = ClosedLoop(
        plant, load, controller, exogenous, jnp.asarray(y_ref, dtype=float),
        jnp.asarray(overshoot_band, dtype=float), model, limits, digital, specification,
        handover,
    )
    _check_digital(loop, x0, u0, t0, t1)
    args = (loop, x0, t1)
    kwargs = dict(u0=u0, t0=t0, ts=ts, n_save=n_save, solver=solver,
                  stepsize_controller=stepsize_controller, dt0=dt0, max_steps=max_steps,
                  interactions=interactions, quadratures=quadratures, adjoint=adjoint,
                  map_tol=map_tol, periods=_periods(digital, t0, t1))
    # Called on concrete values, inside a jit or under a gradient, the body runs as one
    # compiled program (cached): an eager `jax.grad` traced in place would compile each
    # of the solve's inner programs and their transposes apart (192 compiles, 30 s for a
    # four-parameter gradient of the RLC loop, against 26 s through the jit). Under vmap it
    # is traced in place: through its own jit, vmap would trace it and then batch the
    # traced program a second time (the results are the same bits).
    if _vmapped((args, kwargs)):
        return _simulate_body(*args, **kwargs)
    return _simulate(*args, **kwargs)


def _traced(tree) -> bool:
    return any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree.leaves(tree))


def _vmapped(tree) -> bool:
    # by the tracer's name: JAX keeps its batching tracer's class private. Were it renamed,
    # vmap would go through the jit too, which costs time, not results.
    return any(type(leaf).__name__ == "BatchTracer" for leaf in jax.tree.leaves(tree))


def _one_of(name, positional, keyword_name, keyword):
    if positional is not None and keyword is not None:
        raise TypeError(f"simulate(network, y0, t1): {name} given twice (positionally and "
                        f"as {keyword_name}=)")
    value = positional if positional is not None else keyword
    if value is None:
        raise TypeError(f"simulate(network, y0, t1, ...): {name} is missing")
    return value


def _check_strategies(solver, stepsize_controller, batching):
    """The strategy objects' types and, where concrete, their tolerances: a string or a
    NaN tolerance fails here, not deep inside diffrax or as a bare `solver_failed`."""
    if solver is not None and not isinstance(solver, dfx.AbstractSolver):
        raise TypeError(f"solver must be a diffrax solver object (e.g. ej.Rodas5(), "
                        f"ej.default_solver()), got {solver!r}")
    if stepsize_controller is not None:
        if not isinstance(stepsize_controller, dfx.AbstractStepSizeController):
            raise TypeError(
                f"stepsize_controller must be a diffrax step-size controller (e.g. "
                f"ej.default_stepsize_controller(rtol=1e-6, atol=1e-8)), got "
                f"{stepsize_controller!r}")
        if isinstance(stepsize_controller, dfx.PIDController):
            rtol = _concrete(stepsize_controller.rtol)
            atol = _concrete(stepsize_controller.atol)
            for name, value in (("rtol", rtol), ("atol", atol)):
                if value is not None and not (np.all(np.isfinite(value)) and np.all(value >= 0)):
                    raise ValueError(f"stepsize_controller: {name} must be finite and >= 0, "
                                     f"got {float(np.max(value))}")
            if rtol is not None and atol is not None and np.all(rtol == 0) and np.all(atol == 0):
                raise ValueError("stepsize_controller: rtol and atol are both 0: no step "
                                 "can meet that tolerance")
    if batching is not None and not isinstance(batching, AbstractBatching):
        raise TypeError(f"batching must be None, ej.Chunks(...) or ej.Pooled(...), got "
                        f"{batching!r}")


def _periods(digital, t0, t1):
    """The number of sampling periods of an exact sampled solve (which integrates no
    interaction variables), `None` for any other."""
    if digital is None or not digital.exact:
        return None
    return n_periods(digital, t0, t1)


def _check_digital(loop, x0, u0, t0, t1):
    """`Digital.check_horizon` of the loop's digital implementation, if any, with the
    plant linearised at `x0` and `u0` (default the steady input) under the load at `t0`."""
    if loop.digital is None:
        return
    r0 = loop.load.power(jnp.asarray(t0, float))
    if u0 is None:
        u0 = loop.plant.steady_input(loop.plant.output(x0), r0)
    loop.digital.check_horizon(t0, t1, loop.plant, x0, u0, r0)


def _simulate_batched(plant, load, controller, x0, t1, batching, *, y_ref, u0, exogenous,
                      model, limits, digital, specification, handover, overshoot_band, adjoint,
                      kw):
    """`simulate` over a batch (`x0` of shape `(n, n_x)`) by `batching`."""
    x0 = jnp.asarray(x0, dtype=float)
    if x0.ndim != 2 or x0.shape[0] < 1:
        raise ValueError(f"simulate(..., batching={type(batching).__name__}(...)): x0 must "
                         f"have shape (n_samples, n_x), got shape {x0.shape}")
    n = x0.shape[0]
    if u0 is not None:
        u0 = jnp.asarray(u0, dtype=float)
        if u0.shape not in ((), (n,)):
            raise ValueError(f"simulate(..., batching=...): u0 must be None, a scalar or one "
                             f"value per sample (shape ({n},)), got shape {u0.shape}")
        u0 = jnp.broadcast_to(u0, (n,))
    loop = ClosedLoop(
        plant, load, controller, exogenous, jnp.asarray(y_ref, dtype=float),
        jnp.asarray(overshoot_band, dtype=float), model, limits, digital, specification,
        handover,
    )

    def per_sample(a):
        return eqx.is_array(a) and a.ndim >= 1 and a.shape[0] == n

    batched, shared = eqx.partition(loop, per_sample)
    first = eqx.combine(jax.tree.map(lambda a: a[0], batched), shared)
    # the front-door checks of a single solve, on the first sample
    first.plant.check_state(x0[0])
    check_finite("x0", x0)
    _check_arguments(first.plant, first.controller, first.model, y_ref=y_ref,
                     u0=None if u0 is None else u0[0], overshoot_band=overshoot_band,
                     batch=n, t1=t1, **{k: kw[k] for k in ("t0", "ts", "n_save", "dt0",
                                                           "max_steps", "map_tol")})
    _check_digital(first, x0[0], None if u0 is None else u0[0], kw["t0"], t1)
    per = dict(loop=batched, x0=x0, u0=u0)
    periods = _periods(first.digital, kw["t0"], t1)
    if periods is not None:
        kw = dict(kw, periods=periods)
    if isinstance(batching, Pooled) and (_exact_sign(controller) or periods is not None):
        batching = Chunks(devices=batching.devices)
    if isinstance(batching, Pooled):
        if adjoint is not None:
            raise ValueError("simulate(..., batching=Pooled(...)) takes no adjoint: "
                             "forward-mode derivatives pass through its loop, reverse mode "
                             "does not (use batching=Chunks(...) for an adjoint)")
        devs, per_device = device_split(n, batching.devices)
        if len(devs) == 1:
            return _simulate_pooled(per, shared, t1, lanes=batching.lanes, **kw)
        padded = pad(per, per_device * len(devs))
        out = _simulate_pooled_sharded(padded, shared, t1, lanes=batching.lanes,
                                       devices=tuple(devs), **kw)
        return jax.tree.map(lambda a: a[:n], out)
    run = _chunks_body if _traced((per, shared, t1)) else _simulate_chunks
    return run(per, shared, t1, batching, adjoint=adjoint, **kw)


def _chunks_body(per, shared, t1, batching, *, adjoint, **kw):
    def one(p):
        return _simulate_body(eqx.combine(p["loop"], shared), p["x0"], t1, u0=p["u0"],
                              adjoint=adjoint, **kw)

    return batching.map(one)(per)


_simulate_chunks = eqx.filter_jit(_chunks_body)


def _pooled_body(per, shared, t1, *, t0, ts, n_save, solver, stepsize_controller, dt0,
                 max_steps, interactions, quadratures, map_tol, lanes):
    t0, t1, ts = _grid(t0, t1, ts, n_save)

    def loop_of(b):
        return eqx.combine(b, shared)

    y0s = jax.vmap(lambda p: _initial_state(loop_of(p["loop"]), p["x0"], p["u0"], t0,
                                            interactions, quadratures))(per)
    solver = default_solver() if solver is None else solver
    template = loop_of(jax.tree.map(lambda a: a[0], per["loop"]))
    stepsize_controller = fail_fast(_step_to_specification(
        template, default_stepsize_controller() if stepsize_controller is None
        else stepsize_controller))
    sols = pooled_solve(
        lambda lp: lp.vector_field, per["loop"], shared, y0s, t0, t1, ts, solver=solver,
        controller=stepsize_controller, dt0=dt0, max_steps=max_steps,
        events=_stop_conditions(template, map_tol), lanes=lanes)
    rtol = _rtol(stepsize_controller)
    return jax.vmap(lambda b, sol, y0: _package(loop_of(b), ts, [sol], y0, t0,
                                                reaching=jnp.nan, rtol=rtol))(
        per["loop"], sols, y0s)


_simulate_pooled = eqx.filter_jit(_pooled_body)


@eqx.filter_jit
def _simulate_pooled_sharded(per, shared, t1, *, devices, **kw):
    return shard_over(lambda p: _pooled_body(p, shared, t1, **kw), list(devices))(per)


def _check_arguments(plant, controller, model, *, t0, t1, ts, n_save, dt0, max_steps, map_tol,
                     y_ref, u0, overshoot_band, batch=None):
    """Front-door checks of `simulate`'s concrete arguments (tracers pass); `batch`: the
    batch size where a batched `simulate` checks its first sample (whose shared parameters
    must then be scalars, traced or not)."""
    for name, value in (("y_ref", y_ref), ("u0", u0), ("overshoot_band", overshoot_band)):
        if value is not None:
            check_scalar(name, value)
    for name, value in (("u0", u0), ("overshoot_band", overshoot_band)):
        if value is not None:
            check_finite(name, value)
    check_grid(t0=t0, t1=t1, ts=ts, n_save=n_save, dt0=dt0, max_steps=max_steps,
               map_tol=map_tol)
    _check_parameters(plant, controller, model, batch)


def check_grid(*, t0, t1, ts, n_save, dt0, max_steps, map_tol, who="simulate"):
    """The time grid's and the solve's concrete arguments, as `simulate` (a single loop or
    a network) takes them: scalar finite `t0 < t1`, `dt0 > 0` (or `None`), `map_tol > 0`,
    `max_steps >= 1`, and `ts` (finite, strictly increasing, inside `[t0, t1]`, at least
    two points) or `n_save >= 2`. Tracers pass."""
    for name, value in (("t0", t0), ("t1 (horizon)", t1), ("dt0", dt0), ("map_tol", map_tol)):
        if value is not None:
            check_scalar(name, value)
    for name, value in (("t0", t0), ("t1 (horizon)", t1)):
        check_finite(name, value)
    if dt0 is not None:  # None: diffrax picks the first step from the vector field at t0
        check_positive("dt0 (initial step) [s]", dt0)
    check_positive("map_tol (singular-map margin)", map_tol)
    a0, a1 = _concrete(t0), _concrete(t1)
    if a0 is not None and a1 is not None and not a0 < a1:
        raise ValueError(f"{who}: t0 must be < t1, got t0 = {float(a0)} and t1 = {float(a1)}")
    if not isinstance(max_steps, int) or isinstance(max_steps, bool) or max_steps < 1:
        raise ValueError(f"max_steps must be an int >= 1, got {max_steps!r}")
    if ts is None:
        if not isinstance(n_save, int) or isinstance(n_save, bool) or n_save < 2:
            raise ValueError(f"n_save must be an int >= 2 (the grid includes t0 and t1), "
                             f"got {n_save!r}")
    else:
        grid = _concrete(ts)
        if grid is not None:
            if grid.ndim != 1 or grid.shape[0] < 2:
                raise ValueError(f"ts must be a 1-D grid of at least two times, got shape "
                                 f"{grid.shape}")
            if not np.all(np.isfinite(grid)):
                raise ValueError(f"ts must be finite; non-finite at indices "
                                 f"{np.flatnonzero(~np.isfinite(grid)).tolist()}")
            if not np.all(np.diff(grid) > 0):
                i = int(np.flatnonzero(~(np.diff(grid) > 0))[0])
                raise ValueError(f"ts must be strictly increasing; ts[{i}] = {grid[i]} is not "
                                 f"< ts[{i + 1}] = {grid[i + 1]}")
            lo = float(a0) if a0 is not None else None
            hi = float(a1) if a1 is not None else None
            if (lo is not None and grid[0] < lo) or (hi is not None and grid[-1] > hi):
                raise ValueError(f"ts must lie inside [t0, t1] = [{lo}, {hi}], got "
                                 f"[{grid[0]}, {grid[-1]}]")


def _check_parameters(plant, controller, model, batch=None):
    """Parameters are scalars in one simulation (a batch of plants is vmapped, and
    under vmap each leaf is a scalar tracer here)."""
    for who, module in (("plant", plant), ("controller", controller), ("model", model)):
        leaves = jax.tree_util.tree_leaves_with_path(eqx.filter(module, eqx.is_array))
        for path, leaf in leaves:
            if jnp.ndim(leaf) == 0 or (batch is None and isinstance(leaf, jax.core.Tracer)):
                continue
            field = type(module).__name__ + jax.tree_util.keystr(path)
            if batch is not None:
                raise TypeError(
                    f"simulate(..., batching=...): {who} parameter {field} has shape {jnp.shape(leaf)}: "
                    f"a parameter is a scalar shared by the batch or has one value per "
                    f"sample (leading axis {batch}, the length of x0)")
            raise TypeError(
                f"{who} parameter {field} must be a scalar in one simulation, got shape "
                f"{jnp.shape(leaf)} (for a batch, vmap simulate over the leading axis)")


def _step_to_specification(loop, controller):
    """An adaptive controller made to step to the specification's settling time, where
    the `band_excess` integrand switches on (an unresolved jump in a step would be
    integrated wrong: its embedded error estimate does not see it)."""
    spec = loop.specification
    if (spec is None or isinstance(controller, dfx.ClipStepSizeController)
            or not isinstance(controller, dfx.AbstractAdaptiveStepSizeController)):
        return controller
    return dfx.ClipStepSizeController(controller, jump_ts=jnp.reshape(spec.settling_time, (1,)))


def _simulate_body(loop, x0, t1, *, u0, t0, ts, n_save, solver, stepsize_controller, dt0,
                   max_steps, interactions, adjoint, map_tol, quadratures=True, periods=None):
    controller = loop.controller
    t0, t1, ts = _grid(t0, t1, ts, n_save)
    solver = default_solver() if solver is None else solver
    stepsize_controller = fail_fast(_step_to_specification(
        loop, default_stepsize_controller() if stepsize_controller is None
        else stepsize_controller))
    events = {name: (lambda t, y, args, cond=cond, **kw: cond(loop, t, y))
              for name, cond in _stop_conditions(loop, map_tol).items()}
    if isinstance(adjoint, ForwardSensitivity):
        why = ForwardSensitivity.refusal(solver=solver, controller=controller,
                                         digital=loop.digital)
        if why is not None:
            raise TypeError(f"adjoint=ForwardSensitivity() cannot take this solve: {why}")
    if periods is not None:  # the exact sampled loop (Digital(exact=True))
        return solve_sampled(
            loop, x0, t1, u0=u0, t0=t0, ts=ts, solver=solver,
            stepsize_controller=stepsize_controller, dt0=dt0, max_steps=max_steps,
            adjoint=dfx.RecursiveCheckpointAdjoint() if adjoint is None else adjoint,
            map_tol=map_tol, events=dfx.Event(events), initial_state=_initial_state,
            periods=periods, rtol=_rtol(stepsize_controller), quadratures=quadratures)
    y0 = _initial_state(loop, x0, u0, t0, interactions, quadratures)
    kw = dict(
        solver=solver,
        controller=stepsize_controller,
        dt0=dt0,
        max_steps=max_steps,
        adjoint=dfx.RecursiveCheckpointAdjoint() if adjoint is None else adjoint,
    )

    exact_smc = _exact_sign(controller)
    if isinstance(adjoint, ForwardSensitivity):
        run = SolveRun(solver=solver, controller=stepsize_controller, t0=t0, t1=t1, dt0=dt0,
                       saveat=dfx.SaveAt(subs=[dfx.SubSaveAt(ts=ts), dfx.SubSaveAt(t1=True)]),
                       max_steps=max_steps, conds=_stop_conditions(loop, map_tol))
        sol = sensitive_solve(loop, y0, run=run)
        return _package(loop, ts, [sol], y0, t0, reaching=jnp.nan,
                        rtol=_rtol(stepsize_controller))
    if not exact_smc:
        sol = _solve(loop, y0, t0, t1, ts, events=events, **kw)
        return _package(loop, ts, [sol], y0, t0, reaching=jnp.nan,
                        rtol=_rtol(stepsize_controller))

    # Exact sign: reaching phase, then Filippov sliding.
    sigma0 = loop.sigma(t0, x0, y0["c"], controller.M1)

    def phase(sliding):
        switch = PhasedSign(jnp.sign(sigma0), jnp.asarray(sliding))
        return eqx.tree_at(lambda lp: lp.controller.switch, loop, switch)

    loop1, loop2 = phase(False), phase(True)
    events1 = dict(events)
    events1["sigma"] = lambda t, y, args, **kw: loop1.sigma(t, y["x"], y["c"], controller.M1)
    sol1 = _solve(loop1, y0, t0, t1, ts, events=events1, **kw)
    reached = _event(sol1, "sigma")
    t_switch = jnp.where(reached, sol1.ts[1][-1], t1)
    # Not reached: phase 1 ran to t1 (or failed) and phase 2 has zero length.
    y_end = jax.tree.map(lambda a: a[-1], sol1.ys[1])
    end_ok = jnp.all(jnp.array([jnp.all(jnp.isfinite(a)) for a in jax.tree.leaves(y_end)]))
    y_switch = jax.tree.map(lambda a, b: jnp.where(end_ok, a, b), y_end, y0)
    ts2 = jnp.clip(ts, t_switch, t1)
    # The equivalent sign clip(-Qdot_m/M0, -1, 1) keeps sigma = 0 only while
    # |Qdot_m| <= M0; beyond, sigma leaves the surface and the model is no longer the
    # Filippov solution: stop there, at the end of the step, with `SLIDING_LOST`.
    events2 = dict(events)
    events2["sliding"] = lambda t, y, args, **kw: reached & (
        jnp.abs(loop2.exogenous_rate(t, y["x"], y["c"])) > controller.M0)
    sol2 = _solve(loop2, y_switch, t_switch, t1, ts2, events=events2, **kw)
    return _package(
        loop2,
        ts,
        [sol1, sol2],
        y0,
        t0,
        reaching=jnp.where(reached, t_switch, jnp.nan),
        switch_time=t_switch,
        reached=reached,
        rtol=_rtol(stepsize_controller),
    )


_simulate = eqx.filter_jit(_simulate_body)


def _grid(t0, t1, ts, n_save):
    t0 = jnp.asarray(t0, dtype=float)
    t1 = jnp.asarray(t1, dtype=float)
    if ts is None:
        ts = jnp.linspace(t0, t1, n_save)
    return t0, t1, jnp.asarray(ts, dtype=float)


def _initial_state(loop, x0, u0, t0, interactions, quadratures=True):
    """The solve's initial state: `x0`, the controller's state, zero quadratures (unless
    `quadratures` is False; and the actuator, and zero interaction variables)."""
    plant = loop.plant
    if u0 is None:
        u0 = plant.steady_input(plant.output(x0), loop.load.power(t0))
    c0 = loop.controller.init_state(loop.controller_view, x0, u0)
    y0 = {"x": x0, "c": c0}
    if quadratures:
        y0["q"] = jnp.zeros(len(loop.quadrature_names))
    if loop.has_actuator:
        y0["a"] = loop.initial_actuator(t0, x0, c0)
    if loop.digital is not None:
        y0.update(loop.initial_digital(jnp.asarray(t0, float), x0, c0))
    if interactions:
        y0["z"] = jnp.zeros((3, 3))
    return y0


def _stop_conditions(loop, map_tol):
    """Boolean conditions `cond(loop, t, y)`: the solve stops at the end of the step on
    which a margin falls below `map_tol` (a root find on a near-singular condition can
    fail)."""
    conds = {"port": lambda lp, t, y: lp.plant.port_margin(y["x"]) < map_tol}
    if loop.controller.uses_energy_map and loop.handover is None:
        conds["map"] = lambda lp, t, y: lp.plant.map_margin(y["x"]) < map_tol
    return conds


def _event(sol, name):
    if sol.event_mask is None or name not in sol.event_mask:
        return jnp.array(False)
    return jnp.asarray(sol.event_mask[name]) & (sol.result == dfx.RESULTS.event_occurred)


def _rtol(controller):
    """The relative tolerance of an adaptive step-size controller (through `FailFast`),
    0 for a constant step."""
    while hasattr(controller, "inner"):
        controller = controller.inner
    return jnp.asarray(getattr(controller, "rtol", 0.0), dtype=float)


def _status(sol, rtol=0.0):
    status, t_end = solve_status(sol, {"port": Status.PORT_COLLAPSE,
                                       "map": Status.SINGULAR_CONTROL_MAP,
                                       "sliding": Status.SLIDING_LOST})
    # A negative integral of a nonnegative quantity beyond the solve's tolerance is no
    # solution. (At 1e-9 alone, without the rtol, Rodas5 at rtol 1e-4 and looser flagged
    # nearly every sample of the benchmark scenario: its overshoot integral, zero but for
    # kinks, ended at -7e-5 among integrals summing to 3.6e3.)
    if "q" not in sol.ys[1]:  # simulate(..., quadratures=False)
        return status, t_end
    q = sol.ys[1]["q"][-1]
    names = _QUAD + ("limit",) * (q.shape[0] - len(_QUAD))
    negative = negative_quadratures(q, names, rtol)
    status = jnp.where((status == Status.OK) & negative, Status.INACCURATE, status)
    return status, t_end


def _package(loop, ts, sols, y0, t0, *, reaching, switch_time=None, reached=None, rtol=0.0):
    """Join the phases' saved states, observe them, and fill a `Solution`."""
    if len(sols) == 1:
        ys = sols[0].ys[0]
        status, t_final = _status(sols[0], rtol)
        second = jnp.zeros_like(ts, dtype=bool)
    else:
        sol1, sol2 = sols
        second = ts >= switch_time
        ys = jax.tree.map(
            lambda a, b: jnp.where(second.reshape((-1,) + (1,) * (a.ndim - 1)), b, a),
            sol1.ys[0],
            sol2.ys[0],
        )
        s1, t1_end = _status(sol1, rtol)
        # A successful reaching phase ends in the sigma event: that is not a failure.
        s1 = jnp.where(reached & (s1 == Status.SOLVER_FAILED), Status.OK, s1)
        s2, t2_end = _status(sol2, rtol)
        status = jnp.where(s1 != Status.OK, s1, s2)
        t_final = jnp.where(s1 != Status.OK, t1_end, t2_end)

    # A save time at t0 holds the initial state, also when the solve failed before its
    # first accepted step (diffrax leaves unreached save times at inf).
    at_t0 = ts == t0
    ys = jax.tree.map(
        lambda a, b: jnp.where(at_t0.reshape((-1,) + (1,) * (a.ndim - 1)), b, a), ys, y0)

    def obs(t, y, sliding):
        if len(sols) == 1:
            return loop.observe(t, y)
        # One trace for both phases: only the switch's `sliding` leaf differs.
        return eqx.tree_at(lambda lp: lp.controller.switch.sliding, loop, sliding).observe(t, y)

    valid = ts <= t_final + 1e-12 * jnp.maximum(1.0, jnp.abs(t_final))
    # Rows past a failure are replaced by the (finite) first row before observing.
    safe_ys = jax.tree.map(
        lambda a: jnp.where(valid.reshape((-1,) + (1,) * (a.ndim - 1)), a, a[:1]), ys
    )
    o = jax.vmap(obs)(ts, safe_ys, second)

    def mask(a):
        return jnp.where(valid.reshape((-1,) + (1,) * (a.ndim - 1)), a, jnp.nan)

    st = o["st"]
    # A quantity that is non-finite where the solve says it is valid is a failure.
    observed_finite = jnp.all(
        jnp.array(
            [jnp.all(jnp.isfinite(jnp.where(valid, v, 0.0))) for v in (o["u"], o["u_dot"], st.E, st.p)]
        )
    )
    status = jnp.where((status == Status.OK) & ~observed_finite, Status.NONFINITE, status)
    sigma = loop.observed_sigma(st, o["p_ref"], o["E_ref"])
    n_steps, n_acc, n_rej = (
        sum(sol.stats[k] for sol in sols)
        for k in ("num_steps", "num_accepted_steps", "num_rejected_steps")
    )
    interactions = None
    if "z" in ys:
        interactions = {k: mask(ys["z"][:, i, :]) for i, k in enumerate(_PORTS)}
    return Solution(
        ts=ts,
        x=mask(ys["x"]),
        c=mask(ys["c"]),
        u=mask(o["u"]),
        u_dot=mask(o["u_dot"]),
        y=mask(o["y"]),
        load_power=o["r"],
        E=mask(st.E),
        p=mask(st.p),
        Et=mask(st.Et),
        E_ref=o["E_ref"],
        p_ref=o["p_ref"],
        Et_ref=o["Et_ref"],
        sigma=mask(sigma),
        Qdot_m=mask(st.exogenous.Qdot),
        interactions=interactions,
        quadratures={} if "q" not in ys else {
            k: mask(ys["q"][:, i]) for i, k in enumerate(loop.quadrature_names)},
        y_ref=loop.y_ref,
        status=jnp.asarray(status),
        t_final=t_final,
        reaching_time=jnp.asarray(reaching, dtype=float),
        num_steps=n_steps,
        num_accepted_steps=n_acc,
        num_rejected_steps=n_rej,
        plant_type=type(loop.plant),
    )
