"""A step-size controller wrapper that ends a solve at once when it cannot go on.

diffrax rejects a step whose candidate state or error estimate is not finite and
retries with a smaller one. That is right for a step that was merely too long (it
jumped out of the region where the vector field is defined), but where the state,
a rate or an input is already non-finite (a NaN load power or gain under `jit`),
every retry fails too, the step size shrinks geometrically, and the solve runs to
`max_steps`: under `vmap` its whole chunk waits for it. A step of zero length
(`dt0 = 0`) never advances and never ends either.
"""

import diffrax as dfx
import equinox as eqx
import jax
import jax.numpy as jnp


def _all_finite(tree):
    leaves = [jnp.all(jnp.isfinite(leaf)) for leaf in jax.tree.leaves(tree)]
    return jnp.all(jnp.stack(leaves)) if leaves else jnp.array(True)


class FailFast(dfx.AbstractStepSizeController):
    """Wrap `inner` so that the solve ends with `RESULTS.nonfinite` after `patience`
    consecutive steps whose candidate state or error estimate is not finite (or at
    the first one, if `inner` would accept it), and with `RESULTS.stagnation` when
    the next step would not advance time. Healthy steps are untouched: the decisions
    and step sizes are `inner`'s. With the default `PIDController` each rejection
    shrinks the step five-fold, so `patience = 10` gives up after a 1e7-fold
    reduction, far beyond what a step that only jumped too far needs. A non-finite
    candidate from a step shorter than 1e-10 |t| ends the solve too (see below).
    """

    inner: dfx.AbstractStepSizeController
    patience: int = eqx.field(static=True, default=10)

    def wrap(self, direction):
        return type(self)(self.inner.wrap(direction), self.patience)

    def init(self, terms, t0, t1, y0, dt0, args, func, error_order):
        t_next, state = self.inner.init(terms, t0, t1, y0, dt0, args, func, error_order)
        return t_next, (state, jnp.array(0))

    def adapt_step_size(self, t0, t1, y0, y1_candidate, args, y_error, error_order,
                        controller_state):
        inner_state, count = controller_state
        keep, next_t0, next_t1, made_jump, inner_state, result = self.inner.adapt_step_size(
            t0, t1, y0, y1_candidate, args, y_error, error_order, inner_state)
        finite = _all_finite(y1_candidate) & _all_finite(y_error)
        count = jnp.where(finite, 0, count + 1)
        dt = next_t1 - next_t0
        # Give up on a non-finite candidate when the inner controller would keep it,
        # after `patience` rejections in a row, when the step size is no longer finite,
        # or when the step was already at round-off size: a NaN that begins at some
        # t* (a load undefined beyond it) is approached by ever shorter accepted steps
        # that reset the count, and ends here once the steps reach t* to 1e-10.
        tiny = jnp.abs(t1 - t0) <= 1e-10 * jnp.abs(t1)
        nonfinite = ~finite & (keep | (count >= self.patience) | ~jnp.isfinite(dt) | tiny)
        stalled = ~(dt > 0)
        # never accept a non-finite state: the solve ends at the last finite one
        next_t0 = jnp.where(keep & ~finite, t0, next_t0)
        keep = keep & finite
        ok = result == dfx.RESULTS.successful
        result = dfx.RESULTS.where(ok & nonfinite, dfx.RESULTS.nonfinite, result)
        result = dfx.RESULTS.where(ok & ~nonfinite & stalled, dfx.RESULTS.stagnation, result)
        return keep, next_t0, next_t1, made_jump, (inner_state, count), result


class InnerTolerances:
    """`rtol`, `atol` and `norm` of the adaptive controller a wrapper holds as `inner`."""

    @property
    def rtol(self):
        return self.inner.rtol

    @property
    def atol(self):
        return self.inner.atol

    @property
    def norm(self):
        return self.inner.norm


class AdaptiveFailFast(InnerTolerances, FailFast, dfx.AbstractAdaptiveStepSizeController):
    """`FailFast` around an adaptive controller: still adaptive to diffrax, so that an
    implicit solver's root finder takes its tolerances (Kvaerno5)."""


def fail_fast(controller, patience: int = 10):
    """`controller` wrapped in `FailFast` (once; adaptive stays adaptive)."""
    if isinstance(controller, FailFast):
        return controller
    if isinstance(controller, dfx.AbstractAdaptiveStepSizeController):
        return AdaptiveFailFast(controller, patience)
    return FailFast(controller, patience)
