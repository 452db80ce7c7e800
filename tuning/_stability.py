r"""A guard on the exact sampled loop's stability, for tuning on the averaged model.

The averaged digital model (`ej.Digital`) carries the delay and the hold as continuous
dynamics and the law's own state as a continuous state. The processor instead samples
the state once a period, holds its command and advances the law's state by one step.
Where the loop is fast against the period, these part: at light load on the RLC (the map
back's mode grows as the inductor current falls) the sampled loop goes unstable at gains
the averaged model still finds stable, and more so with the explicit Euler update of the
law's state (`Digital(law_update="euler")`), whose own mode leaves the unit circle once
it is faster than $2/T_s$. Tuned on the averaged model alone the gains run past what the
sampled loop takes.

`SampledStability` adds to every profile's cost a penalty on the sampled loop's modes:
the eigenvalues $\mu_i$ of the one-period map's Jacobian (`ej.sampled_modes`), at the
profile's own plant and its lowest load over the horizon (where the map back's mode is
fastest), with the gains being tuned. A mode is admissible inside the region

$$\mathcal D = \{|\mu| \le r\} \cup \{|\mu - \tfrac12| \le \tfrac12\},$$

a pole-placement region in the z-plane: modes that shrink by at least $r$ each period
(fast, whatever their phase), or slow ones in the disc tangent to the unit circle at
$1$ (a continuous mode $e^{(-\zeta\omega + j\omega)T_s}$ lies there when its damping
ratio exceeds about $\omega T_s/2$). Its complement holds the multipliers near $-1$
(the explicit Euler update's instability), the complex pairs that the delay and the
hold push out of the circle at light load and high gains (at 300 W and 10 kHz, (1e5,
1e4) has a pair at $|\mu| = 1.02$, at about 5 800 rad/s, which a zero delay puts back
inside) and every other unstable one. The penalty is

$$w \sum_i \max(0, h_i)^2, \qquad h_i = \min(|\mu_i| - r,\ |\mu_i - \tfrac12| - \tfrac12),$$

zero inside $\mathcal D$ and differentiable in the gains (the multipliers' tangents by
forward-mode AD through the period's solves and the eigenvalues).
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import energyjax as ej


class SampledStability(eqx.Module):
    r"""Penalise sampled-loop modes outside the region $\mathcal D$ (module docs).

    **Arguments:**

    - `weight` $w$ > 0 (default 1e3): the penalty's weight, in units of the cost.
    - `radius` $r$ in (0, 1) (default 0.5): fast modes must shrink by at least this
      factor per period; a multiplier on the negative real axis is admissible down to
      $-r$, so the default keeps a gain margin of about 3 on the explicit Euler
      update's mode (which goes unstable at $-1$).
    - `points` (default 64): the instants of the horizon at which the profile's load
      is read for its lowest power.
    """

    weight: float = 1e3
    radius: float = 0.5
    points: int = eqx.field(static=True, default=64)

    def __check_init__(self):
        w, r = float(self.weight), float(self.radius)
        if not (np.isfinite(w) and w > 0):
            raise ValueError(f"SampledStability.weight must be finite and > 0, got {w!r}")
        if not (0.0 < r < 1.0):
            raise ValueError(f"SampledStability.radius (per-period decay of the fast "
                             f"modes) must be in (0, 1), got {r!r}")
        if not (isinstance(self.points, int) and self.points >= 1):
            raise ValueError(f"SampledStability.points must be an integer >= 1, got "
                             f"{self.points!r}")

    def excess(self, multipliers):
        """$\\max(0, h_i)$ per multiplier: how far each lies outside the region."""
        mu = multipliers
        h = jnp.minimum(jnp.abs(mu) - self.radius, jnp.abs(mu - 0.5) - 0.5)
        # `where`, not `maximum`: a mode inside the region contributes no tangent at all
        # (an ill-conditioned eigenvector basis cannot make it NaN)
        return jnp.where(h > 0, h, 0.0)

    def penalty(self, multipliers):
        """$w \\sum_i \\max(0, h_i)^2$."""
        return self.weight * jnp.sum(self.excess(multipliers) ** 2)

    def worst_instant(self, load, horizon):
        """The instant of the lowest load power on `points` instants of the horizon."""
        ts = jnp.linspace(0.0, horizon, self.points)
        P = jax.vmap(load.power)(ts)
        return jax.lax.stop_gradient(ts[jnp.argmin(P)])

    def modes(self, problem, controller, profile) -> ej.SampledModes:
        """The sampled loop's modes for one profile, at its lowest load."""
        own = getattr(profile, "plant", None)
        plant = problem.plant if own is None else own
        t = self.worst_instant(profile.load, problem.horizon)
        return ej.sampled_modes(plant, profile.load, controller, problem.digital,
                                y_ref=problem.y_ref, t=t,
                                model=None if own is None else problem.plant,
                                limits=problem.limits)

    def __call__(self, problem, controller, profile):
        """The penalty of one profile at the controller's gains."""
        return self.penalty(self.modes(problem, controller, profile).multipliers)
