r"""The checks of the paper's two theorems on saved trajectories (Monte Carlo reads them).

The theorem checks are pure functions of saved trajectories:

- FBLC (eq. FBLC): with $\dot Q^m = 0$ the error obeys $\ddot e = -K_1 e - K_2 \dot e$;
  $\dot Q^m$ drives it, and the paper's condition for convergence is
  $|\dot Q^m| \le K_2 |p - p^{ref}|$. `fblc_condition` returns the fraction of the
  saved instants where it held, `converged` whether the error ended within a tolerance.
- SMC: with $|\dot Q^m| \le \bar M < M_\circ$, the surface is reached within
  $|\sigma(0)| / (M_\circ - \bar M)$; `smc_reaching_bound` returns that bound with
  $\bar M = \max_t |\dot Q^m|$ and whether it applies ($M_\circ > \bar M$).
"""

import jax.numpy as jnp


def fblc_condition(Qdot_m, p_error, K2, valid=None):
    r"""Fraction of the saved instants where $|\dot Q^m| \le K_2 |p - p^{ref}|$
    (the condition of the FBLC theorem), over `valid` instants (default: finite ones)."""
    Qdot_m, p_error = jnp.asarray(Qdot_m), jnp.asarray(p_error)
    if valid is None:
        valid = jnp.isfinite(Qdot_m) & jnp.isfinite(p_error)
    held = (jnp.abs(Qdot_m) <= K2 * jnp.abs(p_error)) & valid
    return jnp.sum(held) / jnp.maximum(jnp.sum(valid), 1)


def converged(error, tol):
    """Whether `error` (on the save grid) ends within `tol` and is finite."""
    last = jnp.asarray(error)[-1]
    return jnp.isfinite(last) & (jnp.abs(last) <= tol)


def smc_reaching_bound(sigma0, M0, Qdot_m):
    r"""`(bound, applies)`: $|\sigma(0)| / (M_\circ - \bar M)$ with
    $\bar M = \max_t |\dot Q^m|$ over the finite saved values; it applies where
    $M_\circ > \bar M$ (`bound` is `inf` otherwise)."""
    Qdot_m = jnp.asarray(Qdot_m)
    M_bar = jnp.max(jnp.where(jnp.isfinite(Qdot_m), jnp.abs(Qdot_m), 0.0))
    applies = M0 > M_bar
    bound = jnp.where(applies, jnp.abs(sigma0) / jnp.where(applies, M0 - M_bar, 1.0), jnp.inf)
    return bound, applies
