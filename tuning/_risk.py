r"""How a batch's per-sample costs become the one cost that is tuned.

Each measure gives weights $w_i \ge 0$ over the samples that did not fail, summing to
one; the batch cost is $\sum_i w_i J_i$, its terms $\sum_i w_i\,\text{term}_i$ and its
gradient $\sum_i w_i \nabla J_i$. The weights are chosen from the costs' values (which
samples are the worst) and held fixed under differentiation: away from ties that is
the measure's gradient.

- `Mean()`: $w_i = 1/n$: the mean over the samples (the default).
- `Quantile(q)`: the $q$-quantile of the costs, linearly interpolated between the two
  order statistics around rank $q (n - 1)$ (NumPy's default `quantile`).
- `CVaR(alpha)`: the mean of the worst $1 - \alpha$ of the samples (conditional
  value at risk, Rockafellar–Uryasev), the boundary sample weighted by the fraction of
  it inside: `CVaR(0)` is the mean, `CVaR(alpha)` tends to the worst sample as
  $\alpha \to 1$.
"""

import abc

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np


class AbstractRisk(eqx.Module):
    """A measure of a batch's costs: `weights(costs, ok)`."""

    @abc.abstractmethod
    def weights(self, costs, ok):
        """`(samples,)` weights, zero where `ok` is false, summing to one where any
        sample is ok."""


def _sorted(costs, ok):
    """The ok samples' order (ascending cost, failed ones last) and their number."""
    key = jnp.where(ok, jax.lax.stop_gradient(costs), jnp.inf)
    return jnp.argsort(key), jnp.sum(ok)


class Mean(AbstractRisk):
    """The mean over the samples that did not fail."""

    def weights(self, costs, ok):
        return jnp.where(ok, 1.0, 0.0) / jnp.maximum(jnp.sum(ok), 1)


def _probability(name, value, upper_open):
    v = float(value)
    ok = np.isfinite(v) and 0.0 <= v and (v < 1.0 if upper_open else v <= 1.0)
    if not ok:
        raise ValueError(f"{name} must be in [0, 1{')' if upper_open else ']'}, got {value!r}")
    return v


class Quantile(AbstractRisk):
    """The `q`-quantile of the ok samples' costs (`0.5`: the median, `0.9`: the cost
    that 90 % of the samples stay below)."""

    q: float = eqx.field(static=True)

    def __init__(self, q):
        self.q = _probability("Quantile.q", q, upper_open=False)

    def weights(self, costs, ok):
        order, n = _sorted(costs, ok)
        pos = self.q * (jnp.maximum(n, 1) - 1)
        lo = jnp.floor(pos)
        frac = pos - lo
        rank = jnp.arange(costs.shape[0])
        w_sorted = jnp.where(rank == lo, 1.0 - frac, 0.0) + jnp.where(rank == lo + 1, frac, 0.0)
        w_sorted = jnp.where(rank < n, w_sorted, 0.0)
        return jnp.zeros_like(costs).at[order].set(w_sorted)


class CVaR(AbstractRisk):
    """The mean of the worst `1 - alpha` of the ok samples (`alpha` in [0, 1): 0 gives
    the mean, 0.9 the mean of the worst tenth)."""

    alpha: float = eqx.field(static=True)

    def __init__(self, alpha):
        self.alpha = _probability("CVaR.alpha", alpha, upper_open=True)

    def weights(self, costs, ok):
        order, n = _sorted(costs, ok)
        nf = jnp.maximum(n, 1).astype(costs.dtype)
        tail = (1.0 - self.alpha) * nf  # how many samples' worth of weight, from the top
        rank = jnp.arange(costs.shape[0])
        from_top = nf - rank  # the worst ok sample is 1, the next 2, ...
        inside = jnp.clip(tail - (from_top - 1.0), 0.0, 1.0)
        w_sorted = jnp.where(rank < n, inside, 0.0) / tail
        return jnp.zeros_like(costs).at[order].set(w_sorted)
