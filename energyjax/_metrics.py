"""Performance metrics of a closed-loop `Solution` (the paper-experiments table).

All are computed on the save grid, so times have its resolution; the integrals
(effort, wear) are integrated along the solve as extra states, not on the grid.
Written in `jax.numpy` so that they vmap over a batch of solutions.
"""

import equinox as eqx
import jax
import jax.numpy as jnp

from ._validation import check_nonnegative, check_positive

METRIC_NAMES = (
    "settling_time",
    "peak_error",
    "overshoot",
    "undershoot",
    "steady_state_error",
    "effort",
    "wear",
    "num_steps",
)


def settling_time(sol, band):
    """Time after which $|y - y^{ref}|$ stays within `band` (`inf` if it does not
    end inside, 0 if it never leaves). `band` > 0, in units of y."""
    check_positive("band (settling band, units of y)", band)
    err = jnp.abs(sol.y - sol.y_ref)
    outside = ~(err <= band)  # nan counts as outside
    idx = jnp.arange(sol.ts.shape[0])
    last = jnp.max(jnp.where(outside, idx, -1))
    n = sol.ts.shape[0]
    t_next = sol.ts[jnp.clip(last + 1, 0, n - 1)]
    return jnp.where(last < 0, sol.ts[0], jnp.where(last == n - 1, jnp.inf, t_next))


def _after_first_entry(sol, band):
    err = jnp.abs(sol.y - sol.y_ref)
    inside = err <= band
    first = jnp.argmax(inside)
    entered = jnp.any(inside)
    idx = jnp.arange(sol.ts.shape[0])
    return jnp.where(entered, idx >= first, True)


def overshoot(sol, band):
    """Largest excursion above $y^{ref}$ after $y$ first enters the band
    (whole horizon if it never does)."""
    keep = _after_first_entry(sol, band)
    return jnp.max(jnp.where(keep, jnp.maximum(sol.y - sol.y_ref, 0.0), 0.0))


def undershoot(sol, band):
    """Largest excursion below $y^{ref}$ after $y$ first enters the band."""
    keep = _after_first_entry(sol, band)
    return jnp.max(jnp.where(keep, jnp.maximum(sol.y_ref - sol.y, 0.0), 0.0))


def peak_error(sol):
    """Largest $|y - y^{ref}|$ over the whole horizon."""
    return jnp.max(jnp.abs(sol.y - sol.y_ref))


def steady_state_error(sol, fraction=0.1):
    """Mean $|y - y^{ref}|$ over the last `fraction` of the horizon."""
    n = sol.ts.shape[0]
    start = int(n * (1 - fraction))
    return jnp.mean(jnp.abs(sol.y[start:] - sol.y_ref))


def metrics(sol, band) -> dict:
    r"""Every metric of the table for one solution.

    - `settling_time` [s] into $|y - y^{ref}| \le$ `band`;
    - `peak_error`: largest $|y - y^{ref}|$ over the horizon;
    - `overshoot`, `undershoot` [units of y] after first entry into the band;
    - `steady_state_error`: mean $|y - y^{ref}|$ over the last 10 % of the horizon;
    - `effort`: $\int (u - u_{ss})^2 dt$, $u_{ss}$ = `plant.steady_input(y_ref, P(t))`;
    - `wear`: $\int \dot u^2 dt$; `num_steps`: the solver's steps.

    `band` must be > 0 (a `ValueError` otherwise, where it is concrete).

    **Returns:** a dict of Python numbers (`float`, `num_steps` an `int`) for one concrete
    solution; of arrays inside `jit` or `vmap` (`jax.vmap(lambda s: metrics(s, band))`
    gives one value per sample of a batch).
    """
    check_positive("band (settling band, units of y)", band)
    if "effort" not in sol.quadratures:
        raise ValueError("metrics: the solution has no cost quadratures (effort and wear "
                         "are their integrals): pass simulate(..., quadratures=True)")
    out = dict(
        settling_time=settling_time(sol, band),
        peak_error=peak_error(sol),
        overshoot=overshoot(sol, band),
        undershoot=undershoot(sol, band),
        steady_state_error=steady_state_error(sol),
        effort=sol.quadratures["effort"][-1],
        wear=sol.quadratures["wear"][-1],
        num_steps=sol.num_steps,
    )
    if any(isinstance(v, jax.core.Tracer) or jnp.ndim(v) for v in out.values()):
        return out
    return {k: int(v) if k == "num_steps" else float(v) for k, v in out.items()}


class Specification(eqx.Module):
    r"""A settling specification: the output inside $y^{ref} \pm$ `band` from
    `settling_time` [s] (absolute, from $t = 0$) to the end of the horizon.

    - `met(sol)`: whether a solution meets it: it ended `ok`, its
      `settling_time` is at most `settling_time` and its `steady_state_error` (the mean
      over the last tenth) within `band`: the Monte Carlo report's rule.
    - `excess(t, err)`: the integrand of the `band_excess` quadrature that `simulate(...,
      specification=...)` adds, $\mathbb 1[t \ge t_s]\,\max(0, |e| - b)^2$: zero on every
      trajectory that meets the specification, and a smooth (C¹ in the state) measure of
      how far one misses it, which a tuning cost can price (`CostWeights.band_excess`).
    """

    band: jnp.ndarray
    settling_time: jnp.ndarray

    def __init__(self, band, settling_time):
        self.band = jnp.asarray(band, float)
        self.settling_time = jnp.asarray(settling_time, float)

    def __check_init__(self):
        check_positive("Specification.band (units of y)", self.band)
        check_nonnegative("Specification.settling_time (s)", self.settling_time)

    def excess(self, t, err):
        r"""$\mathbb 1[t \ge t_s] \max(0, |e| - b)^2$ at time `t` for output error `err`."""
        out = jnp.maximum(jnp.abs(err) - self.band, 0.0) ** 2
        return jnp.where(t >= self.settling_time, out, 0.0)

    def met(self, sol):
        """Whether `sol` (one solution, or a batch) meets the specification."""
        from ._solution import Status

        if sol.ts.ndim > 1:
            return jax.vmap(self.met)(sol)
        return ((sol.status == Status.OK) & (settling_time(sol, self.band) <= self.settling_time)
                & (steady_state_error(sol) <= self.band))
