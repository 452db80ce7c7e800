r"""The exact sampled loop: the law at the sampling instants, its output held and delayed.

`simulate(..., digital=Digital(period, exact=True))` integrates the closed loop as the
processor runs it. At each instant $t_k = t_0 + kT_s$ the law reads the measurement (the
filtered sensors' state, or the state plus the noise) and computes its command $u_k$ and
its own state's rate; its own state then advances by one step over the period (what
the processor computes: explicit Euler by default, the linearly implicit Euler step with
`Digital(law_update="implicit")`). The plant receives the previous command until
$t_k + t_d$ and $u_k$ from then to $t_{k+1}$ (zero-order hold after the computation
delay $t_d \le T_s$), saturated by the loop's limits. The plant (with the sensors'
filters and the cost integrals) is integrated by the loop's solver over each piece of a
period, restarting at every instant and switch, so that with fixed instants the
solution is smooth in the gains and differentiable.

The cost integrals are the averaged loop's, with the input held: within a hold
$\dot u = 0$, and the `wear` integral $\int \dot u^2 dt$ takes each switch's jump as a
rate over the period, $(\Delta u / T_s)^2 T_s$. `Solution.ts` are the sampling instants
nearest the requested save times.
"""

import math

import diffrax as dfx
import equinox as eqx
import jax
import jax.flatten_util
import jax.numpy as jnp
from ._energy import lift
from ._loads import ConstantLoad
from ._solution import Solution, Status, negative_quadratures, solve_status
from ._validation import _concrete

_SAVE = dfx.SaveAt(subs=[dfx.SubSaveAt(t1=True), dfx.SubSaveAt(t1=True)])
_COUNTS = ("num_steps", "num_accepted_steps", "num_rejected_steps")


def n_periods(digital, t0, t1) -> int:
    """The number of sampling periods of the horizon (the last may be cut short); the
    period, the delay and the horizon must be concrete."""
    vals = [_concrete(jnp.asarray(v, float)) for v in (digital.period, digital.delay, t0, t1)]
    if any(v is None for v in vals):
        raise TypeError("Digital(exact=True): the sampling period, the delay and the horizon "
                        "must be concrete numbers (the number of periods shapes the solve), "
                        "not traced values")
    digital.check_one_period("Digital(exact=True)")
    Ts, td, a, b = (float(v) for v in vals)
    return max(1, math.ceil((b - a) / Ts - 1e-9))


def _segment_field(loop):
    plant, dg = loop.plant, loop.digital

    def field(t, y, u):
        x = y["x"]
        r, r_dot, m, m_dot = loop.signals(t)
        out = {"x": plant.vector_field(x, u, r, m)}
        if "q" in y:
            st = lift(plant, x, u, r, m, jnp.zeros_like(u), r_dot, m_dot)
            out["q"] = loop.running_costs(t, x, u, jnp.zeros_like(u), st, r)
        if "s" in y:
            out["s"] = dg.sensor_rate(t, x, y["s"])
        return out

    return field


def _period_step(loop, term, solve_kw, events, tk, te, y, c, u_held, t1):
    """One sampling period from the instant `tk` to `te`: the law reads the measurement
    and commands `u_new`, the plant receives `u_held` until the delay has passed and
    `u_new` from then on, and the law's state advances by one step (`_law_update`).

    **Returns:** `(y, c, u_new, status, t_end, counts)` at `te`."""
    dg, controller = loop.digital, loop.controller
    switch = jnp.minimum(tk + dg.delay, te)
    measured = y["s"] if "s" in y else dg.measured(tk, y["x"])
    u_new, c_dot = controller.input_and_rate(tk, measured, c, loop.controller_view)

    def piece(y, a, b, u):
        sol = dfx.diffeqsolve(term, t0=a, t1=b, dt0=b - a, y0=y, args=u, saveat=_SAVE,
                              event=events, throw=False, **solve_kw)
        status, t_end = solve_status(sol, {"port": Status.PORT_COLLAPSE,
                                           "map": Status.SINGULAR_CONTROL_MAP})
        counts = jnp.stack([sol.stats[k] for k in _COUNTS])
        return jax.tree.map(lambda v: v[-1], sol.ys[1]), status, t_end, counts

    held, new = _applied(loop, u_held), _applied(loop, u_new)
    y1, s1, e1, n1 = piece(y, tk, switch, held)
    if "q" in y:
        # the switch to the new command, inside this period or at its end (td = Ts)
        jump = ((new - held) / dg.period) ** 2 * dg.period
        wear = loop.quadrature_names.index("wear")
        y1 = dict(y1, q=y1["q"].at[wear].add(jnp.where(switch < t1, jump, 0.0)))
    y2, s2, e2, n2 = piece(y1, switch, te, new)
    status = jnp.where(s1 != Status.OK, s1, s2)
    end = jnp.where(s1 != Status.OK, e1, e2)
    return y2, _law_update(loop, tk, measured, c, c_dot, te - tk), u_new, status, end, n1 + n2


def _law_update(loop, tk, measured, c, c_dot, h):
    """The law's state at the end of a period of length `h` (`Digital.law_update`)."""
    if loop.digital.law_update == "euler" or c.shape[0] == 0:
        return c + h * c_dot

    def rate(c):
        return loop.controller.input_and_rate(tk, measured, c, loop.controller_view)[1]

    J = jax.jacfwd(rate)(c)
    if loop.digital.law_update == "implicit":
        return c + h * jnp.linalg.solve(jnp.eye(c.shape[0]) - h * J, c_dot)
    # exponential: the law's ODE linearised at the sample, integrated exactly over the
    # period, c + h phi1(h J) c_dot, from the exponential of the augmented matrix
    n = c.shape[0]
    m = jnp.zeros((n + 1, n + 1), c.dtype).at[:n, :n].set(h * J).at[:n, n].set(h * c_dot)
    return c + jax.scipy.linalg.expm(m)[:n, n]


def _applied(loop, u):
    return u if loop.limits is None else loop.limits.saturate(u)


def solve_sampled(loop, x0, t1, *, u0, t0, ts, solver, stepsize_controller, dt0, max_steps,
                  adjoint, map_tol, events, initial_state, periods, rtol, quadratures=True):
    """The exact sampled solve (see the module docs); returns a `Solution`."""
    del dt0, map_tol  # each piece starts with a step of its own length; events hold map_tol
    dg, controller = loop.digital, loop.controller
    t0 = jnp.asarray(t0, float)
    t1 = jnp.asarray(t1, float)
    Ts, td = dg.period, dg.delay
    y0 = initial_state(loop, x0, u0, t0, False, quadratures)
    c0 = y0.pop("c")
    y0.pop("d", None)
    u_first = controller.input_and_rate(t0, dg.measured(t0, x0), c0, loop.controller_view)[0]
    term = dfx.ODETerm(_segment_field(loop))
    solve_kw = dict(solver=solver, stepsize_controller=stepsize_controller,
                    max_steps=max_steps, adjoint=adjoint)

    def period(carry, k):
        y, c, u_held, status, t_final, steps = carry
        tk = t0 + k * Ts
        te = jnp.minimum(tk + Ts, t1)
        y2, c2, u_new, new_status, end, n = _period_step(loop, term, solve_kw, events, tk,
                                                         te, y, c, u_held, t1)
        saved = (tk, y, c, _applied(loop, jnp.where(td > 0, u_held, u_new)))
        failed_now = (status == Status.OK) & (new_status != Status.OK)
        ok = (status == Status.OK) & (new_status == Status.OK)

        def keep(new, old):
            return jax.tree.map(lambda a, b: jnp.where(ok, a, b), new, old)

        carry = (keep(y2, y), keep(c2, c), jnp.where(ok, u_new, u_held),
                 jnp.where(failed_now, new_status, status),
                 jnp.where(failed_now, end, t_final), steps + n)
        return carry, saved

    carry0 = (y0, c0, u_first, jnp.asarray(Status.OK), t1, jnp.zeros(3, int))
    (y_end, c_end, u_end, status, t_final, steps), (tks, ys, cs, us) = jax.lax.scan(
        period, carry0, jnp.arange(periods))
    # the instants and the end of the horizon
    tks = jnp.concatenate([tks, t1[None]])
    ys = jax.tree.map(lambda a, b: jnp.concatenate([a, b[None]]), ys, y_end)
    cs = jnp.concatenate([cs, c_end[None]])
    us = jnp.concatenate([us, _applied(loop, u_end)[None]])
    idx = jnp.clip(jnp.round((ts - t0) / Ts).astype(int), 0, periods)
    idx = jnp.where(ts >= t1, periods, idx)
    return _package(loop, tks[idx], jax.tree.map(lambda a: a[idx], ys), cs[idx], us[idx],
                    status, t_final, steps, rtol)


def _package(loop, ts, ys, cs, us, status, t_final, steps, rtol):
    plant = loop.plant
    valid = ts <= t_final + 1e-12 * jnp.maximum(1.0, jnp.abs(t_final))

    def observe(t, x, u):
        r, r_dot, m, m_dot = loop.signals(t)
        st = lift(plant, x, u, r, m, jnp.zeros_like(u), r_dot, m_dot)
        E_ref, p_ref, _ = loop.reference(t)
        return dict(r=r, y=plant.output(x), st=st, E_ref=E_ref, p_ref=p_ref,
                    Et_ref=loop.tangent_reference(t))

    x = jnp.where(valid[:, None], ys["x"], ys["x"][:1])
    o = jax.vmap(observe)(ts, x, jnp.where(valid, us, us[:1]))

    def mask(a):
        return jnp.where(valid.reshape((-1,) + (1,) * (a.ndim - 1)), a, jnp.nan)

    st = o["st"]
    finite = jnp.all(jnp.array([jnp.all(jnp.isfinite(jnp.where(valid, v, 0.0)))
                                for v in (us, st.E, st.p)]))
    status = jnp.where((status == Status.OK) & ~finite, Status.NONFINITE, status)
    if "q" in ys:
        negative = negative_quadratures(ys["q"][-1], loop.quadrature_names, rtol)
        status = jnp.where((status == Status.OK) & negative, Status.INACCURATE, status)
    sigma = mask(loop.observed_sigma(st, o["p_ref"], o["E_ref"]))
    return Solution(
        ts=ts, x=mask(ys["x"]), c=mask(cs), u=mask(us), u_dot=mask(jnp.zeros_like(us)),
        y=mask(o["y"]), load_power=o["r"], E=mask(st.E), p=mask(st.p), Et=mask(st.Et),
        E_ref=o["E_ref"], p_ref=o["p_ref"], Et_ref=o["Et_ref"],
        sigma=sigma, Qdot_m=mask(st.exogenous.Qdot), interactions=None,
        quadratures={} if "q" not in ys else {
            k: mask(ys["q"][:, i]) for i, k in enumerate(loop.quadrature_names)},
        y_ref=loop.y_ref, status=jnp.asarray(status), t_final=t_final,
        reaching_time=jnp.asarray(jnp.nan), num_steps=steps[0], num_accepted_steps=steps[1],
        num_rejected_steps=steps[2], plant_type=type(plant),
    )



class SampledModes(eqx.Module):
    r"""The exact sampled loop's linearisation over one period at an operating point.

    The sampled loop is a map from one sampling instant to the next, of the plant's
    state, the sensors' filtered state (if any), the law's own state and the held
    command. `multipliers` are the eigenvalues of its Jacobian at the operating point:
    the loop is stable there where every one lies inside the unit circle
    (`spectral_radius` < 1), which the averaged model's eigenvalues cannot tell where
    the processor's once-a-period update of the law's state matters. `fixed_point_error`
    is how far the point is from being a fixed point of the map (the largest change of
    any state over the period, relative to its magnitude).
    """

    multipliers: jnp.ndarray
    fixed_point_error: jnp.ndarray

    @property
    def spectral_radius(self) -> jnp.ndarray:
        return jnp.max(jnp.abs(self.multipliers), axis=-1)

    @property
    def is_stable(self) -> jnp.ndarray:
        return self.spectral_radius < 1.0

    def slowest_rate(self, period) -> jnp.ndarray:
        r"""$\ln(\rho)/T_s$ [1/s]: the slowest decay rate over a period, the
        continuous-time reading of the spectral radius (negative where stable)."""
        return jnp.log(self.spectral_radius) / period


def sampled_modes(plant, load, controller, digital, *, y_ref, x=None, u0=None, t=0.0,
                  model=None, limits=None, rtol=1e-10, atol=1e-10) -> SampledModes:
    r"""Linearise the exact sampled loop over one period (`SampledModes`).

    The operating point: the plant state `x` (default `plant.equilibrium(y_ref, P(t))`),
    the law's state from `u0` (default the steady input), the held command the law's
    there, the sensors at `x`. The map is the one `simulate(..., digital=Digital(...,
    exact=True))` iterates, from the instant `t` to `t + period`, its Jacobian by
    forward-mode AD through the period's solves (tolerances `rtol`, `atol`).

    Every argument may be traced (under `jax.jit`, `vmap` or a derivative in the gains:
    the tuning's `SampledStability` guard calls it inside its cost); the checks of
    concrete values (a delay of at most one period, a finite `y_ref` and `t`) are made
    where the values are concrete.

    **Example:** FBLC on the RLC at 10 kHz with a one-period delay, at 300 W:

    ```python
    modes = ej.sampled_modes(ej.InverterRLC(), ej.ConstantLoad(300.0),
                             ej.FeedbackLinearization(3.6e5, 3.1e4),
                             ej.Digital(1e-4, law_update="implicit"), y_ref=80.0)
    modes.spectral_radius  # 1.19: the exact loop is unstable at these gains
    ```
    """
    from ._closed_loop import ClosedLoop, default_solver, default_stepsize_controller
    from ._digital import Digital
    from ._validation import check_finite, check_scalar

    if not isinstance(digital, Digital):
        raise TypeError(f"sampled_modes: digital must be energyjax.Digital, got "
                        f"{type(digital).__name__}")
    for name, value in (("y_ref", y_ref), ("t", t)):
        check_scalar(name, value)
        check_finite(name, value)
    digital.check_one_period("sampled_modes")
    loop = ClosedLoop(plant, load, controller, ConstantLoad(0.0), jnp.asarray(y_ref, float),
                      model=model, limits=limits, digital=digital)
    if x is not None:
        x = plant.check_state(x, "x")
    t = jnp.asarray(t, float)
    P = loop.load.power(t)
    x = plant.equilibrium(loop.y_ref, P) if x is None else x
    u0 = plant.steady_input(plant.output(x), P) if u0 is None else jnp.asarray(u0, float)
    c = controller.init_state(loop.controller_view, x, u0)
    u_held = controller.input_and_rate(t, digital.measured(t, x), c, loop.controller_view)[0]
    z0 = {"x": x, "c": c, "u": u_held}
    if digital.filtered:
        z0["s"] = x
    multipliers, moved = _period_map_modes(loop, z0, t, default_solver(),
                                           default_stepsize_controller(rtol, atol))
    return SampledModes(multipliers=multipliers, fixed_point_error=moved)


@eqx.filter_jit
def _period_map_modes(loop, z0, t, solver, stepsize_controller):
    """The eigenvalues of the one-period map's Jacobian at `z0`, and how far `z0` moves."""
    digital = loop.digital
    term = dfx.ODETerm(_segment_field(loop))
    solve_kw = dict(solver=solver, adjoint=dfx.ForwardMode(), max_steps=10_000,
                    stepsize_controller=stepsize_controller)
    flat, unravel = jax.flatten_util.ravel_pytree(z0)

    def step(w):
        z = unravel(w)
        y = {"x": z["x"]}
        if "s" in z:
            y["s"] = z["s"]
        y2, c2, u_new, _, _, _ = _period_step(loop, term, solve_kw, None, t,
                                              t + digital.period, y, z["c"], z["u"], jnp.inf)
        out = {"x": y2["x"], "c": c2, "u": u_new}
        if "s" in z:
            out["s"] = y2["s"]
        return jax.flatten_util.ravel_pytree(out)[0]

    jac = jax.jacfwd(step)(flat)
    moved = jnp.max(jnp.abs(step(flat) - flat) / (1.0 + jnp.abs(flat)))
    return jnp.linalg.eigvals(jac), moved
