r"""Actuator and state limits of a closed loop.

A real inverter cannot apply more than its DC link, a valve has a travel range, an
inductor a current rating. `Limits` puts these into the loop:

- the **input range** $[u_{min}, u_{max}]$ is a saturation between the controller and
  the plant: the controller computes its input $u_c$ as before (it does not know
  about the limit), the plant receives $\mathrm{sat}(u_c)$. With `width = 0` the
  saturation is the exact clip (for evaluation); with `width > 0` it is a smooth,
  differentiable saturation (for tuning by gradients),
  $\mathrm{sat}_w(u) = u + w\,\mathrm{sp}((u_{min} - u)/w) - w\,\mathrm{sp}((u - u_{max})/w)$,
  $\mathrm{sp}$ the softplus, which is within $w \ln 2$ of the clip and equal to it far
  from the bounds;
- a **rate limit** $r$ (`rate`, units of u per second) makes the actuator a state of
  the loop: its output $a$ follows the saturated command through
  $\dot a = r\,\tanh\big((\mathrm{sat}(u_c) - a)/(r\,\tau)\big)$ (`width > 0`, smooth)
  or $\dot a = \mathrm{clip}\big((\mathrm{sat}(u_c) - a)/\tau, -r, r\big)$ (`width = 0`):
  a first-order lag of time constant $\tau$ (`tau`, s) for small steps, a slew at
  $|\dot a| = r$ for large ones. The plant receives $a$, which starts at the saturated
  command, and $\dot u = \dot a$ (what the `wear` integral and $E_t$ see);
- **state ratings** $x_{max}$ (a magnitude per state, `inf` for none) are not
  enforced on the plant (a current limit is a protection, not a model of it): the
  loop integrates their relative excess
  $\int \sum_j \max(|x_j|/x_{max,j} - 1,\,0)^2\,dt$ as the quadrature `limit`, which
  a tuning cost weights (`tuning.CostWeights(limit=...)`).
"""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._validation import _concrete


class Limits(eqx.Module):
    r"""The limits of a closed loop (see the module docs).

    **Arguments:**

    - `u_min`, `u_max`: the range of the applied input, in units of the plant's input
      (default $\mp\infty$: no saturation).
    - `x_max`: `None` (default) or the rating of each state's magnitude, shape
      `(n_states,)`, `inf` where a state has none.
    - `width`: the smoothing of the saturation, in units of the input: `0` (default)
      the exact clip, `> 0` the smooth saturation (within `width · ln 2` of the clip).
    - `rate`: `None` (default: no rate limit, the actuator is algebraic) or the largest
      |u̇| of the actuator, units of u per second; `tau`: the actuator's time constant
      for small steps [s] (default 1e-3; only with `rate`).

    `Limits.exact()` and `Limits.smooth(width)` give the same limits with another
    saturation. Plants give their rated limits: `InverterRLC.rated_limits()`,
    `SynchronousGenerator.rated_limits()`.
    """

    u_min: jnp.ndarray = -math.inf
    u_max: jnp.ndarray = math.inf
    x_max: jnp.ndarray | None = None
    width: float = eqx.field(static=True, default=0.0)
    rate: jnp.ndarray | None = None
    tau: jnp.ndarray = 1e-3

    def __init__(self, u_min=-math.inf, u_max=math.inf, x_max=None, width=0.0, rate=None,
                 tau=1e-3):
        self.u_min = jnp.asarray(u_min, float)
        self.u_max = jnp.asarray(u_max, float)
        self.x_max = None if x_max is None else jnp.asarray(x_max, float)
        self.rate = None if rate is None else jnp.asarray(rate, float)
        self.tau = jnp.asarray(tau, float)
        if not (isinstance(width, (int, float)) and not isinstance(width, bool)
                and math.isfinite(width) and width >= 0):
            raise ValueError(f"Limits.width (smoothing of the saturation, units of u) must "
                             f"be a finite number >= 0, got {width!r}")
        self.width = float(width)

    def __check_init__(self):
        lo, hi = _concrete(self.u_min), _concrete(self.u_max)
        for name, v in (("u_min", lo), ("u_max", hi)):
            if v is not None and (np.ndim(v) != 0 or np.isnan(v)):
                raise ValueError(f"Limits.{name} (input bound) must be a scalar number, "
                                 f"got {v!r}")
        if lo is not None and hi is not None and not lo < hi:
            raise ValueError(f"Limits: u_min must be < u_max, got {float(lo)} and {float(hi)}")
        for name, v in (("rate (largest |du/dt|, units of u per s)", self.rate),
                        ("tau (actuator time constant, s)", self.tau)):
            v = None if v is None else _concrete(v)
            if v is not None and (np.ndim(v) != 0 or not (np.isfinite(v) and v > 0)):
                raise ValueError(f"Limits.{name} must be a finite scalar > 0, got {v!r}")
        xm = None if self.x_max is None else _concrete(self.x_max)
        if xm is not None and (np.ndim(xm) != 1 or not np.all(xm > 0)):
            raise ValueError(f"Limits.x_max (state ratings) must be a 1-d array of numbers "
                             f"> 0 (inf for none), got {xm!r}")

    def exact(self) -> "Limits":
        """The same limits with the exact clip."""
        return Limits(self.u_min, self.u_max, self.x_max, 0.0, self.rate, self.tau)

    def as_dict(self) -> dict:
        """The limits as JSON-able numbers: `u_min`, `u_max`, `x_max` (a list, `None`
        for an unrated state, or `None`), `width`."""
        x_max = None if self.x_max is None else [
            float(v) if np.isfinite(v) else None for v in np.asarray(self.x_max)]
        out = dict(u_min=float(self.u_min), u_max=float(self.u_max), x_max=x_max,
                   width=float(self.width))
        if self.rate is not None:
            out.update(rate=float(self.rate), tau=float(self.tau))
        return out

    def smooth(self, width: float) -> "Limits":
        """The same limits with the smooth saturation of `width` (units of u)."""
        return Limits(self.u_min, self.u_max, self.x_max, width, self.rate, self.tau)

    @property
    def has_actuator(self) -> bool:
        """Whether the actuator is a state of the loop (a rate limit is given)."""
        return self.rate is not None

    def actuator_rate(self, u, a):
        r"""$\dot a$ of the rate-limited actuator at output `a` for the controller's
        input `u` (see the module docs)."""
        target = self.saturate(u)
        if self.width == 0.0:
            return jnp.clip((target - a) / self.tau, -self.rate, self.rate)
        return self.rate * jnp.tanh((target - a) / (self.rate * self.tau))

    def saturate(self, u):
        """The applied input for the controller's input `u`."""
        if self.width == 0.0:
            return jnp.clip(u, self.u_min, self.u_max)
        w = self.width
        # beyond 40 widths of a bound the saturation is that bound to e^-40; clipping
        # there first keeps the sum below well conditioned for any |u| (without it a
        # commanded input of 1e20 loses the bound to cancellation)
        u = jnp.clip(u, self.u_min - 40 * w, self.u_max + 40 * w)
        return (u + w * jax.nn.softplus((self.u_min - u) / w)
                - w * jax.nn.softplus((u - self.u_max) / w))

    def excess(self, x):
        r"""$\sum_j \max(|x_j|/x_{max,j} - 1, 0)^2$ (0 without ratings)."""
        if self.x_max is None:
            return jnp.zeros((), float)
        return jnp.sum(jnp.maximum(jnp.abs(x) / self.x_max - 1.0, 0.0) ** 2)

    def check_states(self, n_states: int, plant_name: str):
        if self.x_max is not None and self.x_max.shape != (n_states,):
            raise ValueError(f"Limits.x_max must have shape ({n_states},), one rating per "
                             f"state of {plant_name}, got shape {self.x_max.shape}")
