r"""A conventional law that holds the input where an energy law's map back is singular.

The energy laws design $u_z = \dot Q^u$ and the plant maps it back to its input. For the
RLC the map back is $i_1 \dot u = u \dot i_1 - u_z$: it divides by the inductor current,
so the paper's laws cannot start from rest ($i_1 = 0$) or follow a load that reverses the
current. `Handover` replaces the division by its damped (Tikhonov) solution and lets a
conventional law steer the input while the current is small:

$$\dot u = \frac{a\,b + \varepsilon^2 (u_f - u)/\tau}{a^2 + \varepsilon^2},$$

$a \dot u = b$ the plant's map back (`AbstractPlant.map_back_equation`), $u_f$ the
fallback law's input, $\varepsilon$ the `width` and $\tau$ the time constant with which
the input follows the fallback. Where $|a| \gg \varepsilon$ this is the energy law's map
back to a relative $\varepsilon^2/a^2$; at $a = 0$ it is $\dot u = (u_f - u)/\tau$, the
input following the fallback; in between a smooth blend, so the loop stays
differentiable in the gains and the input continuous (the hand-over is bumpless both
ways). The energy law's integral action (`IntegralAction`) integrates with the weight
$a^2/(a^2 + \varepsilon^2)$: it holds while the fallback steers.
"""

import equinox as eqx
import jax.numpy as jnp

from ._controllers import AbstractController
from ._validation import as_float, check_positive


class Handover(eqx.Module):
    r"""Where an energy law's map back is singular, hand the input to `fallback`.

    `simulate(..., handover=Handover(fallback, width))` (and `TuningProblem.handover`):
    the map back $a \dot u = b$ is solved as
    $\dot u = (a b + \varepsilon^2 (u_f - u)/\tau)/(a^2 + \varepsilon^2)$ (see the
    module), so the loop runs through $a = 0$ (the RLC: a start-up from rest at zero
    inductor current, a load that regenerates) instead of stopping with
    `SINGULAR_CONTROL_MAP`.

    **Arguments:**

    - `fallback`: a controller without a state of its own that gives the input near the
      singularity (for the RLC, `Proportional()`, the paper's conventional law).
    - `width` $\varepsilon$ > 0, in the units of the map back's $a$ (the RLC: A of
      inductor current). Below about $\varepsilon$ the fallback steers; above a few
      $\varepsilon$ the energy law does, its map back off by $\varepsilon^2/a^2$. Choose
      it well below the smallest current the energy law should run at (the RLC at 30 W
      and 80 V draws 0.375 A: $\varepsilon$ = 0.05 A changes its map back by 1.8 %).
    - `tau` [s] > 0: how fast the input follows the fallback where it steers (default
      1 ms, ten periods of a 10 kHz inverter).
    """

    fallback: AbstractController
    width: jnp.ndarray
    tau: jnp.ndarray
    one_sided: bool = eqx.field(static=True, default=True)

    def __init__(self, fallback, width, tau=1e-3, one_sided=True):
        self.fallback = fallback
        self.width, self.tau = as_float(width), as_float(tau)
        self.one_sided = one_sided

    def __check_init__(self):
        if not isinstance(self.fallback, AbstractController):
            raise TypeError(f"Handover.fallback must be a controller (e.g. ej.Proportional()), "
                            f"got {type(self.fallback).__name__}")
        if self.fallback.uses_energy_map:
            raise TypeError(f"Handover.fallback must be a conventional law, not an energy "
                            f"law ({type(self.fallback).__name__} maps back through the same "
                            f"singular map)")
        if not isinstance(self.one_sided, bool):
            raise TypeError(f"Handover.one_sided must be True or False, got "
                            f"{self.one_sided!r}")
        check_positive("Handover.width (the map back's hand-over width)", self.width)
        check_positive("Handover.tau (time constant of following the fallback) [s]",
                       self.tau)

    def _a(self, a):
        return jnp.maximum(a, 0.0) if self.one_sided else a

    def weight(self, a):
        r"""The energy law's share $a^2/(a^2 + \varepsilon^2)$ of the map back."""
        a = self._a(a)
        return jnp.prod(a**2 / (a**2 + self.width**2))

    def rate(self, a, b, u, u_f):
        r"""$\dot u = (a b + \varepsilon^2 (u_f - u)/\tau)/(a^2 + \varepsilon^2)$."""
        a, e2 = self._a(a), self.width**2
        return (a * b + e2 * (u_f - u) / self.tau) / (a**2 + e2)
