r"""The closed loop plant + load + controller, and `simulate`.

The data flow is the paper's architecture (section 4.1): measure $x$, lift it to
energy space, design $u_z$, map back to the physical input, integrate the plant.
"""

import diffrax as dfx
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from ._batch import chunked_vmap, resolve_devices, shard_over
from ._controllers import AbstractController
from ._controllers.energy import (
    ControlQuantities,
    ExactSign,
    PhasedSign,
    SlidingMode,
)
from ._energy import lift, quadratic_form
from ._fail_fast import fail_fast
from ._limits import Limits
from ._loads import AbstractLoad, ConstantLoad
from ._plants import AbstractPlant
from ._pool import pooled_solve
from ._solution import Solution, Status
from ._solvers import Rodas5
from ._tracing import trace_once
from ._validation import _concrete, check_finite, check_positive, check_scalar

_PORTS = ("port", "control", "exogenous")


def _exact_sign(controller) -> bool:
    """Whether `controller` is SMC with the exact sign (the two-phase Filippov solve)."""
    return isinstance(controller, SlidingMode) and isinstance(controller.switch, ExactSign)


class ClosedLoop(eqx.Module):
    """Plant, load, exogenous input, controller and output reference `y_ref`;
    `overshoot_band` is the band of the `overshoot` cost integral; `model`, the plant
    the controller is designed on (`None`: the plant itself, a perfect model);
    `limits`, the actuator and state limits (`Limits`; `None`: none)."""

    plant: AbstractPlant
    load: AbstractLoad
    controller: AbstractController
    exogenous: AbstractLoad
    y_ref: jnp.ndarray
    overshoot_band: jnp.ndarray = 0.0
    model: AbstractPlant | None = None
    limits: Limits | None = None

    def __check_init__(self):
        if not isinstance(self.plant, AbstractPlant):
            raise TypeError(f"plant must be an AbstractPlant, got {type(self.plant).__name__}")
        if not isinstance(self.load, AbstractLoad):
            raise TypeError(f"load must be an AbstractLoad, got {type(self.load).__name__}")
        if not isinstance(self.controller, AbstractController):
            raise TypeError(
                f"controller must be an AbstractController, got {type(self.controller).__name__}"
            )
        kind = self.controller.plant_type
        if kind is not None and not isinstance(self.plant, kind):
            raise TypeError(
                f"{type(self.controller).__name__} is written for {kind.__name__}, "
                f"got plant {type(self.plant).__name__}"
            )
        check_positive("y_ref (output reference)", self.y_ref)
        if self.model is not None and type(self.model) is not type(self.plant):
            raise TypeError(
                f"model must be a {type(self.plant).__name__} like the plant, "
                f"got {type(self.model).__name__}"
            )
        if self.model is not None and _exact_sign(self.controller):
            raise NotImplementedError(
                "exact-sign SMC with a model that differs from the plant: its sliding "
                "phase uses the equivalent sign of a perfect model; use a boundary layer "
                "(TanhSwitch or SaturationSwitch)"
            )
        if self.limits is not None:
            if not isinstance(self.limits, Limits):
                raise TypeError(f"limits must be energyjax.Limits or None, got "
                                f"{type(self.limits).__name__}")
            self.limits.check_states(len(self.plant.state_names), type(self.plant).__name__)
            if _exact_sign(self.controller):
                raise NotImplementedError(
                    "exact-sign SMC with input limits: its sliding phase assumes the "
                    "commanded input is applied; use a boundary layer (TanhSwitch or "
                    "SaturationSwitch)")

    @property
    def quadrature_names(self) -> tuple[str, ...]:
        """The running integrals of the loop (`Solution.quadratures`): the cost's, and
        `limit` where state ratings are given."""
        if self.limits is not None and self.limits.x_max is not None:
            return _QUAD + ("limit",)
        return _QUAD

    def applied_input(self, t, x, c):
        """`(u, c_dot)`: the controller's input saturated by `limits` (what the plant
        receives, or with a rate limit what the actuator follows) and the rate of the
        controller's state."""
        u, c_dot = self.controller.input_and_rate(t, x, c, self.controller_view)
        if self.limits is not None:
            u = self.limits.saturate(u)
        return u, c_dot

    @property
    def controller_view(self):
        """The loop as the controller sees it: the plant replaced by `model`. Every
        controller call goes through this; the plant's dynamics and everything
        `Solution` reports use the true plant."""
        if self.model is None:
            return self
        return eqx.tree_at(lambda lp: lp.plant, self, self.model)

    # -- what each layer sees -------------------------------------------------
    def signals(self, t):
        r, r_dot, _ = self.load.derivatives(t)
        m, m_dot, _ = self.exogenous.derivatives(t)
        return r, r_dot, m, m_dot

    def reference(self, t):
        r"""$(E^{ref}, p^{ref}, \dot p^{ref})$ at `t`, by AD in time."""

        def e_ref(s):
            return self.plant.energy_reference(self.y_ref, self.load.power(s))

        def first(s):
            return jax.jvp(e_ref, (s,), (jnp.ones_like(s),))

        t = jnp.asarray(t, dtype=float)
        (E, p), (_, p_dot) = jax.jvp(first, (t,), (jnp.ones_like(t),))
        return E, p, p_dot

    def tangent_reference(self, t):
        r"""$E_t^{ref} = \tfrac12 \dot x^{ref\top} H(x^{ref}) \dot x^{ref}$ of the
        equilibrium trajectory $x^{ref}(t)$ = `plant.equilibrium(y_ref, P(t))`, whose
        stored energy is $E^{ref}$; $\dot x^{ref}$ by AD in time. `nan` for a plant
        that does not define `equilibrium`."""
        t = jnp.asarray(t, dtype=float)
        try:
            x_ref, x_ref_dot = jax.jvp(
                lambda s: self.plant.equilibrium(self.y_ref, self.load.power(s)), (t,),
                (jnp.ones_like(t),))
        except NotImplementedError:
            return jnp.full_like(t, jnp.nan)
        return 0.5 * quadratic_form(x_ref_dot, self.plant.inertia(x_ref), x_ref_dot)

    @trace_once
    def control_quantities(self, t, x, u) -> ControlQuantities:
        """Lift for the controller: local energy state and the load's message."""
        r, r_dot, m, m_dot = self.signals(t)
        zero = jnp.zeros_like(r)
        st = lift(self.plant, x, u, r, m, zero, r_dot, m_dot)
        s, s_dot = jax.jvp(self.plant.port_variable, (x,), (st.xdot,))
        load_msg = self.load.port_power(t, s, s_dot, self.plant.port_shared)
        E_ref, p_ref, pdot_ref = self.reference(t)
        return ControlQuantities(
            E=st.E,
            p=st.p,
            Et=st.Et,
            Qdot_C=st.Qdot_C,
            Qdot_load=load_msg.Qdot,
            E_ref=E_ref,
            p_ref=p_ref,
            pdot_ref=pdot_ref,
            Qdot_m=st.exogenous.Qdot,
            xdot=st.xdot,
        )

    def input_rate(self, t, x, c, x_dot, c_dot):
        """$\\dot u$ along the closed loop, by `jax.jvp` of the controller."""

        def u_of(t, x, c):
            return self.applied_input(t, x, c)[0]

        t = jnp.asarray(t, dtype=float)
        return jax.jvp(u_of, (t, x, c), (jnp.ones_like(t), x_dot, c_dot))[1]

    @property
    def has_actuator(self) -> bool:
        """Whether the loop carries a rate-limited actuator state `a` (`Limits.rate`)."""
        return self.limits is not None and self.limits.has_actuator

    def initial_actuator(self, t, x, c):
        """The actuator's initial output: the saturated command at `(t, x, c)`."""
        return self.applied_input(t, x, c)[0]

    def _rates(self, t, y, r, m):
        """`(u, u_dot, x_dot, rates of the loop's states but the cost's)`: the input the
        plant receives and its rate, with the actuator's state where the limits have a
        rate limit (then u = a, u_dot = a_dot); without, the saturated command and its
        rate by `jax.jvp` of the controller."""
        x, c = y["x"], y["c"]
        if not self.has_actuator:
            u, c_dot = self.applied_input(t, x, c)
            x_dot = self.plant.vector_field(x, u, r, m)
            u_dot = self.input_rate(t, x, c, x_dot, c_dot)
            return u, u_dot, x_dot, {"x": x_dot, "c": c_dot}
        if "a" not in y:
            raise ValueError("a loop whose limits have a rate limit needs the actuator's "
                             "state y['a'] (ClosedLoop.initial_actuator)")
        u_c, c_dot = self.controller.input_and_rate(t, x, c, self.controller_view)
        u = y["a"]
        u_dot = self.limits.actuator_rate(u_c, u)
        x_dot = self.plant.vector_field(x, u, r, m)
        return u, u_dot, x_dot, {"x": x_dot, "c": c_dot, "a": u_dot}

    def observe(self, t, y):
        """Everything `Solution` reports at one instant."""
        x = y["x"]
        r, r_dot, m, m_dot = self.signals(t)
        u, u_dot, x_dot, _ = self._rates(t, y, r, m)
        st = lift(self.plant, x, u, r, m, u_dot, r_dot, m_dot)
        E_ref, p_ref, _ = self.reference(t)
        return dict(
            u=u, u_dot=u_dot, r=r, y=self.plant.output(x), st=st, E_ref=E_ref, p_ref=p_ref,
            Et_ref=self.tangent_reference(t),
        )

    @trace_once
    def controller_quantities(self, t, x, c) -> ControlQuantities:
        """What the controller computes at `(t, x, c)` (with its model, if any)."""
        view = self.controller_view
        u, _ = self.controller.input_and_rate(t, x, c, view)
        return view.control_quantities(t, x, u)

    def exogenous_rate(self, t, x, c):
        r"""$\dot Q^m$ as the controller's quantities compute it (what `PhasedSign` uses)."""
        return self.controller_quantities(t, x, c).Qdot_m

    def sigma(self, t, x, c, M1):
        q = self.controller_quantities(t, x, c)
        return q.error_rate + M1 * q.error

    @trace_once  # traced once per solve, not at every place a step needs it
    def vector_field(self, t, y, args):
        x = y["x"]
        r, r_dot, m, m_dot = self.signals(t)
        u, u_dot, x_dot, out = self._rates(t, y, r, m)
        st = lift(self.plant, x, u, r, m, u_dot, r_dot, m_dot)
        if "z" in y:
            out["z"] = jnp.stack([getattr(st, k).as_array() for k in _PORTS])
        E_ref, p_ref, _ = self.reference(t)
        u_ss = self.plant.steady_input(self.y_ref, r)
        err = self.plant.output(x) - self.y_ref
        q = [
            err**2,
            (u - u_ss) ** 2,
            u_dot**2,
            (st.E - E_ref) ** 2,
            (st.p - p_ref) ** 2,
            t * err**2,
            jnp.maximum(err - self.overshoot_band, 0.0) ** 2,
        ]
        if len(self.quadrature_names) > len(_QUAD):
            q.append(self.limits.excess(x))
        out["q"] = jnp.stack(q)
        return out


_QUAD = ("tracking", "effort", "wear", "energy", "power", "tracking_t", "overshoot")


_PASSIVE = ("q", "z")


def default_solver():
    """`Rodas5` with the cost quadratures and interaction variables passive.

    L-stable and linearly implicit: no Newton iteration to fail on these stiff,
    nonlinear loops (see `energyjax._solvers` and BENCHMARKS.md). Its stages run in a
    loop: `Rodas5(passive=("q", "z"), unroll_stages=True)` runs the batched benchmark
    loop 1.05-1.41x faster but compiles 15-17 % longer, and its forward-mode gradient
    about 50 % longer (BENCHMARKS.md).
    """
    return Rodas5(passive=_PASSIVE)


def physical_norm(error) -> jnp.ndarray:
    """RMS norm over the physical and controller states only.

    Not the default: the cost integrals and interaction variables are then not
    error-controlled, and where a fast transient is left unresolved their values
    are wrong (RLC + Brayton-Moser: wear -3.0e9 instead of 8.93e6 with Rodas5,
    9.77e6 with Kvaerno5). Pass it to `default_stepsize_controller` when only the
    physical trajectory matters (30x fewer steps on that loop under integral-only
    step-size control: 131 against 4 006).
    """
    return optx.rms_norm({k: error[k] for k in ("x", "c", "a") if k in error})


_PI = dict(pcoeff=0.2, icoeff=0.4)


def default_stepsize_controller(rtol=1e-8, atol=1e-8, norm=optx.rms_norm):
    """`PIDController(rtol, atol, pcoeff=0.2, icoeff=0.4)`: PI step-size control with
    error control on every state, the cost integrals and interaction variables
    included (see `physical_norm`).

    PI rather than diffrax's integral-only default (`benchmarks/step_control.py`, steps
    at the same error): on the benchmark scenario's disturbance profiles under `vmap` it
    takes 13-20 % fewer steps, on RLC + Brayton-Moser 28-44 % fewer, and at loose
    tolerances it does not let the error run (rtol 1e-2: 0.021 V against 0.10 V); on the
    other paper loops, smooth single runs, it takes up to 18 % more. For integral
    control pass `diffrax.PIDController(rtol=..., atol=..., norm=optimistix.rms_norm)`.
    """
    return dfx.PIDController(rtol=rtol, atol=atol, norm=norm, **_PI)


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
    load: AbstractLoad,
    controller: AbstractController,
    x0,
    t1,
    *,
    y_ref,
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
    adjoint: dfx.AbstractAdjoint | None = None,
    map_tol=1e-3,
    overshoot_band=0.0,
    model: AbstractPlant | None = None,
    limits: Limits | None = None,
) -> Solution:
    r"""Integrate the closed loop plant + load + controller in float64 with diffrax.

    **Arguments:**

    - `plant`, `load`, `controller`: the three layers.
    - `x0`: initial physical state, shape `(n_x,)`.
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
    and plant/controller parameters). What can only be seen during the solve is a
    status: a non-finite state, stage or rate (a NaN load power or gain passed as a
    traced value) ends the solve `NONFINITE` within a few steps of where it appears,
    a step that cannot advance (a traced `dt0 = 0`) ends it `SOLVER_FAILED`: the
    step-size controller is wrapped so that such a sample never runs to `max_steps`
    (see `energyjax._fail_fast`).

    **Returns:** a `Solution`; failures are reported in `status`, never raised.
    """
    x0 = plant.check_state(x0)
    check_finite("x0", x0)
    exogenous = exogenous_input(exogenous)
    _check_arguments(plant, controller, model, t0=t0, t1=t1, ts=ts, n_save=n_save, dt0=dt0,
                     max_steps=max_steps, map_tol=map_tol, y_ref=y_ref, u0=u0,
                     overshoot_band=overshoot_band)
    loop = ClosedLoop(
        plant, load, controller, exogenous, jnp.asarray(y_ref, dtype=float),
        jnp.asarray(overshoot_band, dtype=float), model, limits,
    )
    args = (loop, x0, t1)
    kwargs = dict(u0=u0, t0=t0, ts=ts, n_save=n_save, solver=solver,
                  stepsize_controller=stepsize_controller, dt0=dt0, max_steps=max_steps,
                  interactions=interactions, adjoint=adjoint, map_tol=map_tol)
    # Called inside a trace (vmap, jit, a gradient) the body is traced in place: through its
    # own jit, vmap would trace it and then batch the traced program a second time (the
    # results are the same bits). Called on concrete values, the compiled program is cached.
    if any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree.leaves((args, kwargs))):
        return _simulate_body(*args, **kwargs)
    return _simulate(*args, **kwargs)


def simulate_batch(
    plant: AbstractPlant,
    load: AbstractLoad,
    controller: AbstractController,
    x0,
    t1,
    *,
    y_ref,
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
    map_tol=1e-3,
    overshoot_band=0.0,
    model: AbstractPlant | None = None,
    limits: Limits | None = None,
    lanes: int = 64,
    devices=None,
) -> Solution:
    r"""`simulate` over a batch of samples, with no lane left idle.

    `x0` has shape `(n, n_x)`: `n` samples. An array leaf of `plant`, `load`,
    `controller`, `exogenous`, `model` or `limits` whose leading axis has length `n`
    is per sample (a load parameter drawn for each, say); every other leaf is shared.
    `u0` is `None`, a scalar or one value per sample. The other arguments are
    `simulate`'s, shared by the batch.

    Under `vmap(simulate)` every chunk of samples runs until its slowest sample ends.
    Here `lanes` samples are integrated at once and a lane whose sample has ended
    takes the next one (`energyjax._pool`), so only the batch's tail runs with idle
    lanes. The statuses, steps and values are those of `simulate` on each sample, to
    round-off (which, as between chunk sizes under `vmap`, can move a step decision and
    change a sample's steps by a few). `devices` (`None`, `"all"` or a list, as for `chunked_vmap`) splits the
    samples over several devices, each with its own lanes.

    Exact-sign SMC (two phases and a root find per sample) is not pooled: it runs
    through `chunked_vmap(simulate)` in chunks of `lanes`. Forward-mode derivatives
    pass through the pooled loop, reverse mode does not.

    **Returns:** a `Solution` with a leading batch axis on every array.
    """
    x0 = jnp.asarray(x0, dtype=float)
    if x0.ndim != 2 or x0.shape[0] < 1:
        raise ValueError(f"simulate_batch: x0 must have shape (n_samples, n_x), got shape "
                         f"{x0.shape}")
    n = x0.shape[0]
    if not isinstance(lanes, int) or isinstance(lanes, bool) or lanes < 1:
        raise ValueError(f"lanes must be an int >= 1, got {lanes!r}")
    if u0 is not None:
        u0 = jnp.asarray(u0, dtype=float)
        if u0.shape not in ((), (n,)):
            raise ValueError(f"simulate_batch: u0 must be None, a scalar or one value per "
                             f"sample (shape ({n},)), got shape {u0.shape}")
        u0 = jnp.broadcast_to(u0, (n,))
    exogenous = exogenous_input(exogenous)
    loop = ClosedLoop(
        plant, load, controller, exogenous, jnp.asarray(y_ref, dtype=float),
        jnp.asarray(overshoot_band, dtype=float), model, limits,
    )

    def per_sample(a):
        return eqx.is_array(a) and a.ndim >= 1 and a.shape[0] == n

    batched, shared = eqx.partition(loop, per_sample)
    first = eqx.combine(jax.tree.map(lambda a: a[0], batched), shared)
    # the front-door checks of `simulate`, on the first sample
    first.plant.check_state(x0[0])
    check_finite("x0", x0)
    _check_arguments(first.plant, first.controller, first.model, t0=t0, t1=t1, ts=ts,
                     n_save=n_save, dt0=dt0, max_steps=max_steps, map_tol=map_tol,
                     y_ref=y_ref, u0=None if u0 is None else u0[0],
                     overshoot_band=overshoot_band, batch=n)
    per = dict(loop=batched, x0=x0, u0=u0)
    kw = dict(t0=t0, ts=ts, n_save=n_save, solver=solver,
              stepsize_controller=stepsize_controller, dt0=dt0, max_steps=max_steps,
              interactions=interactions, map_tol=map_tol)
    exact_smc = _exact_sign(controller)
    if exact_smc:
        def one(p):
            return _simulate_body(eqx.combine(p["loop"], shared), p["x0"], t1, u0=p["u0"],
                                  adjoint=dfx.RecursiveCheckpointAdjoint(), **kw)

        return chunked_vmap(one, lanes, devices=devices)(per)
    devs = resolve_devices(devices)
    n_dev = max(1, min(len(devs), n))
    if n_dev == 1:
        return _simulate_pooled(per, shared, t1, lanes=lanes, **kw)
    total = -(-n // n_dev) * n_dev
    padded = jax.tree.map(
        lambda a: jnp.concatenate([a, jnp.repeat(a[:1], total - n, axis=0)]), per)
    out = _simulate_pooled_sharded(padded, shared, t1, lanes=lanes, devices=tuple(devs[:n_dev]),
                                   **kw)
    return jax.tree.map(lambda a: a[:n], out)


def _pooled_body(per, shared, t1, *, t0, ts, n_save, solver, stepsize_controller, dt0,
                 max_steps, interactions, map_tol, lanes):
    t0, t1, ts = _grid(t0, t1, ts, n_save)

    def loop_of(b):
        return eqx.combine(b, shared)

    y0s = jax.vmap(lambda p: _initial_state(loop_of(p["loop"]), p["x0"], p["u0"], t0,
                                            interactions))(per)
    solver = default_solver() if solver is None else solver
    stepsize_controller = fail_fast(
        default_stepsize_controller() if stepsize_controller is None else stepsize_controller
    )
    template = loop_of(jax.tree.map(lambda a: a[0], per["loop"]))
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


def exogenous_input(exogenous) -> AbstractLoad:
    """`exogenous` checked to be an `AbstractLoad`; `None` is no input (zero)."""
    if exogenous is None:
        return ConstantLoad(0.0)
    if not isinstance(exogenous, AbstractLoad):
        raise TypeError(
            f"exogenous must be an AbstractLoad (e.g. ej.ConstantLoad(0.0), ej.Sinusoid(...)), "
            f"got {type(exogenous).__name__}")
    return exogenous


def _check_arguments(plant, controller, model, *, t0, t1, ts, n_save, dt0, max_steps, map_tol,
                     y_ref, u0, overshoot_band, batch=None):
    """Front-door checks of `simulate`'s concrete arguments (tracers pass); `batch`: the
    batch size where `simulate_batch` checks its first sample (whose shared parameters
    must then be scalars, traced or not)."""
    for name, value in (("t0", t0), ("t1 (horizon)", t1), ("dt0", dt0), ("map_tol", map_tol),
                        ("y_ref", y_ref), ("u0", u0), ("overshoot_band", overshoot_band)):
        if value is not None:
            check_scalar(name, value)
    for name, value in (("t0", t0), ("t1 (horizon)", t1), ("u0", u0),
                        ("overshoot_band", overshoot_band)):
        if value is not None:
            check_finite(name, value)
    if dt0 is not None:  # None: diffrax picks the first step from the vector field at t0
        check_positive("dt0 (initial step) [s]", dt0)
    check_positive("map_tol (singular-map margin)", map_tol)
    a0, a1 = _concrete(t0), _concrete(t1)
    if a0 is not None and a1 is not None and not a0 < a1:
        raise ValueError(f"simulate: t0 must be < t1, got t0 = {float(a0)} and t1 = {float(a1)}")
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
    # Parameters are scalars in one simulation (a batch of plants is vmapped, and
    # under vmap each leaf is a scalar tracer here).
    for who, module in (("plant", plant), ("controller", controller), ("model", model)):
        leaves = jax.tree_util.tree_leaves_with_path(eqx.filter(module, eqx.is_array))
        for path, leaf in leaves:
            if jnp.ndim(leaf) == 0 or (batch is None and isinstance(leaf, jax.core.Tracer)):
                continue
            field = type(module).__name__ + jax.tree_util.keystr(path)
            if batch is not None:
                raise TypeError(
                    f"simulate_batch: {who} parameter {field} has shape {jnp.shape(leaf)}: "
                    f"a parameter is a scalar shared by the batch or has one value per "
                    f"sample (leading axis {batch}, the length of x0)")
            raise TypeError(
                f"{who} parameter {field} must be a scalar in one simulation, got shape "
                f"{jnp.shape(leaf)} (for a batch, vmap simulate over the leading axis)")


def _simulate_body(loop, x0, t1, *, u0, t0, ts, n_save, solver, stepsize_controller, dt0,
                   max_steps, interactions, adjoint, map_tol):
    controller = loop.controller
    t0, t1, ts = _grid(t0, t1, ts, n_save)
    y0 = _initial_state(loop, x0, u0, t0, interactions)
    solver = default_solver() if solver is None else solver
    stepsize_controller = fail_fast(
        default_stepsize_controller() if stepsize_controller is None else stepsize_controller
    )
    events = {name: (lambda t, y, args, cond=cond, **kw: cond(loop, t, y))
              for name, cond in _stop_conditions(loop, map_tol).items()}
    kw = dict(
        solver=solver,
        controller=stepsize_controller,
        dt0=dt0,
        max_steps=max_steps,
        adjoint=dfx.RecursiveCheckpointAdjoint() if adjoint is None else adjoint,
    )

    exact_smc = _exact_sign(controller)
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


def _initial_state(loop, x0, u0, t0, interactions):
    """The solve's initial state: `x0`, the controller's state, zero quadratures (and
    the actuator, and zero interaction variables)."""
    plant = loop.plant
    if u0 is None:
        u0 = plant.steady_input(plant.output(x0), loop.load.power(t0))
    c0 = loop.controller.init_state(loop.controller_view, x0, u0)
    y0 = {"x": x0, "c": c0, "q": jnp.zeros(len(loop.quadrature_names))}
    if loop.has_actuator:
        y0["a"] = loop.initial_actuator(t0, x0, c0)
    if interactions:
        y0["z"] = jnp.zeros((3, 3))
    return y0


def _stop_conditions(loop, map_tol):
    """Boolean conditions `cond(loop, t, y)`: the solve stops at the end of the step on
    which a margin falls below `map_tol` (a root find on a near-singular condition can
    fail)."""
    conds = {"port": lambda lp, t, y: lp.plant.port_margin(y["x"]) < map_tol}
    if loop.controller.uses_energy_map:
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
    y_end = jax.tree.map(lambda a: a[-1], sol.ys[1])
    t_end = sol.ts[1][-1]
    finite = jnp.all(jnp.array([jnp.all(jnp.isfinite(leaf)) for leaf in jax.tree.leaves(y_end)]))
    status = jnp.where(
        sol.result == dfx.RESULTS.successful,
        Status.OK,
        jnp.where(
            sol.result == dfx.RESULTS.max_steps_reached, Status.OUT_OF_STEPS, Status.SOLVER_FAILED
        ),
    )
    status = jnp.where(sol.result == dfx.RESULTS.nonfinite, Status.NONFINITE, status)
    status = jnp.where(_event(sol, "port"), Status.PORT_COLLAPSE, status)
    status = jnp.where(_event(sol, "map"), Status.SINGULAR_CONTROL_MAP, status)
    status = jnp.where(_event(sol, "sliding"), Status.SLIDING_LOST, status)
    status = jnp.where(finite, status, Status.NONFINITE)
    # Every quadrature but tracking_t (t err^2, negative for t < 0) integrates a
    # nonnegative quantity: a negative end value beyond what the solve's tolerance
    # allows (`rtol` of the integrals' scale, the error control being on all states at
    # once; at least 1e-9 of it) is no solution. (At 1e-9 alone, Rodas5 at rtol 1e-4 and
    # looser flagged nearly every sample of the benchmark scenario: its overshoot integral, zero
    # but for kinks, ended at -7e-5 among integrals summing to 3.6e3.)
    q = y_end["q"]
    nonneg = jnp.array([k != "tracking_t" for k in _QUAD] + [True] * (q.shape[0] - len(_QUAD)))
    slack = jnp.maximum(rtol, 1e-9) * (1.0 + jnp.sum(jnp.abs(q)))
    negative = jnp.any(nonneg & (q < -slack))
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
    controller = loop.controller
    if isinstance(controller, SlidingMode):
        sigma = (st.p - o["p_ref"]) + controller.M1 * (st.E - o["E_ref"])
    else:
        sigma = jnp.full_like(ts, jnp.nan)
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
        quadratures={k: mask(ys["q"][:, i]) for i, k in enumerate(loop.quadrature_names)},
        y_ref=loop.y_ref,
        status=jnp.asarray(status),
        t_final=t_final,
        reaching_time=jnp.asarray(reaching, dtype=float),
        num_steps=n_steps,
        num_accepted_steps=n_acc,
        num_rejected_steps=n_rej,
    )
