r"""The controller as a processor runs it, averaged: sampling, delay, sensors and noise.

A converter's law runs on a processor sampled at $T_s$ (10–20 kHz for an inverter), its
output is held over the period (zero-order hold) and applied about one period later
(computation and PWM update), and it reads filtered, noisy sensors. `Digital` puts these
into the closed loop as continuous dynamics, the way power-electronics control design
models them (the *averaged* model):

- the **hold and the delay** together delay the controller's output by
  $T = t_d + T_s/2$ (the hold's half-period lag plus the computation delay $t_d$), as a
  Padé approximant of $e^{-sT}$: first order, $(1 - sT/2)/(1 + sT/2)$, or second order
  (the default), $(1 - sT/2 + s^2T^2/12)/(1 + sT/2 + s^2T^2/12)$. Its states are the
  loop's `"d"`, at rest at the initial command;
- the **sensors**: a first-order low-pass filter of bandwidth $\omega_s$ [rad/s] on every
  state the law measures, $\dot{\hat x} = \omega_s (x + n(t) - \hat x)$ (the loop's state
  `"s"`, starting at $x_0$); the law computes from $\hat x$;
- the **measurement noise** $n(t)$ (`MeasurementNoise`): band-limited, a sum of tones of
  random frequency and phase drawn from a seed, so that a run is reproducible, smooth in
  time and differentiable in the gains.

The plant receives the delayed command, saturated by the loop's limits if any;
`Solution.u` is that input and `Solution.c` the controller's own state. What the
averaged model leaves out (the sampled law's aliasing and the exact hold) is what it
cannot show; see the docs' page on digital control.
"""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._validation import _concrete


def _check(name, value, *, positive=True, allow_zero=False):
    v = _concrete(value)
    if v is None:
        return
    v = np.asarray(v)
    ok = np.all(np.isfinite(v)) and (np.all(v >= 0) if allow_zero else np.all(v > 0))
    if not ok:
        want = ">= 0" if allow_zero else "> 0"
        raise ValueError(f"{name} must be finite and {want}, got {v.tolist()!r}")


class MeasurementNoise(eqx.Module):
    r"""Band-limited measurement noise on the states the law measures.

    $n_j(t) = \sigma_j \sqrt{2/K} \sum_{k=1}^{K} \cos(\omega_{jk} t + \phi_{jk})$ with
    $\omega_{jk}$ uniform in $[0, \omega_n]$ and $\phi_{jk}$ uniform in $[0, 2\pi)$, drawn
    from `seed` (`jax.random`): standard deviation $\sigma_j$ over time, no power above
    $\omega_n$, the same signal for the same seed in any batch, smooth in $t$.

    **Arguments:** `level` $\sigma$: one standard deviation per state, or a scalar for
    all (units of the states, ≥ 0); `bandwidth` $\omega_n$ [rad/s] > 0; `seed`: an
    integer (an array leaf: one per sample of a batch gives each its own noise);
    `tones` $K$ (default 32).
    """

    level: jnp.ndarray
    bandwidth: jnp.ndarray
    seed: jnp.ndarray
    tones: int = eqx.field(static=True, default=32)

    def __init__(self, level, bandwidth, seed=0, tones=32):
        self.level = jnp.asarray(level, float)
        self.bandwidth = jnp.asarray(bandwidth, float)
        self.seed = jnp.asarray(seed, jnp.uint32)
        if not (isinstance(tones, int) and tones >= 1):
            raise ValueError(f"MeasurementNoise.tones must be an integer >= 1, got {tones!r}")
        self.tones = tones

    def __check_init__(self):
        _check("MeasurementNoise.level (standard deviation, units of the states)", self.level,
               allow_zero=True)
        _check("MeasurementNoise.bandwidth (rad/s)", self.bandwidth)

    def __call__(self, t, n_states):
        """The noise on `n_states` states at time `t`."""
        key = jax.random.PRNGKey(self.seed)
        kw, kp = jax.random.split(key)
        w = self.bandwidth * jax.random.uniform(kw, (n_states, self.tones), float)
        phi = 2 * math.pi * jax.random.uniform(kp, (n_states, self.tones), float)
        level = jnp.broadcast_to(self.level, (n_states,))
        return level * math.sqrt(2 / self.tones) * jnp.sum(jnp.cos(w * t + phi), axis=-1)


#: how the exact sampled loop advances the law's own state over a period (`Digital`)
LAW_UPDATES = ("euler", "implicit", "exponential")


class Digital(eqx.Module):
    r"""The digital implementation of a closed loop's controller, averaged (see the
    module docs): `simulate(..., digital=Digital(...))`.

    **Arguments:**

    - `period` $T_s$ [s] > 0: the sampling period (1e-4: 10 kHz).
    - `delay` $t_d$ [s] ≥ 0: the computation delay, from sampling to applying the new
      output (default one period).
    - `pade`: 1 or 2 (default), the order of the Padé approximant of the total delay
      $T = t_d + T_s/2$.
    - `sensor_bandwidth` $\omega_s$ [rad/s] > 0, or `None` (default): the law reads
      the states unfiltered.
    - `noise`: `MeasurementNoise` or `None` (default).
    - `exact`: `False` (default) for the averaged model above; `True` for the exact
      sampled loop (`energyjax._sampled`): the law at the instants $kT_s$, its output
      held and applied after the delay ($\le T_s$), the integration restarted at each
      instant. The reference for the averaged model, and far dearer over long horizons.
    - `law_update`: how the processor advances the law's own state $c$ over a period in
      the exact sampled loop: `"euler"` (default), $c_{k+1} = c_k + T_s \dot c_k$, stable
      only for modes slower than $2/T_s$: the RLC's map back, whose mode grows as the
      current falls, breaks it at light load (below about 300 W at 10 kHz at the
      deployable gains); or `"implicit"`, the linearly implicit Euler step $c_{k+1} = c_k
      + T_s (I - T_s J)^{-1} \dot c_k$ with $J = \partial \dot c/\partial c$ at the
      sample (one small linear solve per period: for the RLC's map back, one division),
      stable for every decaying mode of the law's state; or `"exponential"`, the
      exponential Euler step $c_{k+1} = c_k + T_s \varphi_1(T_s J) \dot c_k$,
      $\varphi_1(z) = (e^z - 1)/z$ (for the RLC's map back, one exponential per
      period): the law's state ODE, linearised at the sample, integrated exactly over
      the period from the sampled measurements, so that the processor's law follows the
      continuous one the averaged model runs (its cost closest to the averaged model's,
      see the docs' page on digital control). Neither is yet the default: with the
      implicit step the tuning's guard no longer holds the gains of FBLC with integral
      action on the time-varying RLC. The averaged model is continuous and takes no
      update rule.
    """

    period: jnp.ndarray
    delay: jnp.ndarray
    pade: int = eqx.field(static=True, default=2)
    sensor_bandwidth: jnp.ndarray | None = None
    noise: MeasurementNoise | None = None
    exact: bool = eqx.field(static=True, default=False)
    law_update: str = eqx.field(static=True, default="euler")

    def __init__(self, period, delay=None, pade=2, sensor_bandwidth=None, noise=None,
                 exact=False, law_update="euler"):
        self.period = jnp.asarray(period, float)
        self.delay = self.period if delay is None else jnp.asarray(delay, float)
        if pade not in (1, 2):
            raise ValueError(f"Digital.pade (order of the delay's Padé approximant) must be "
                             f"1 or 2, got {pade!r}")
        self.pade = pade
        self.sensor_bandwidth = (None if sensor_bandwidth is None
                                 else jnp.asarray(sensor_bandwidth, float))
        if noise is not None and not isinstance(noise, MeasurementNoise):
            raise TypeError(f"Digital.noise must be energyjax.MeasurementNoise or None, got "
                            f"{type(noise).__name__}")
        self.noise = noise
        if not isinstance(exact, bool):
            raise TypeError(f"Digital.exact must be True or False, got {exact!r}")
        self.exact = exact
        if law_update not in LAW_UPDATES:
            raise ValueError(f"Digital.law_update (how the processor advances the law's "
                             f"state) must be one of {LAW_UPDATES}, got {law_update!r}")
        self.law_update = law_update

    def __check_init__(self):
        _check("Digital.period (sampling period, s)", self.period)
        _check("Digital.delay (computation delay, s)", self.delay, allow_zero=True)
        if self.sensor_bandwidth is not None:
            _check("Digital.sensor_bandwidth (rad/s)", self.sensor_bandwidth)

    def check_one_period(self, who):
        """Refuse a delay longer than one period, where both are concrete: the exact
        sampled loop and its one-period map hold no longer delay (`who` names the
        caller in the message)."""
        Ts, td = _concrete(self.period), _concrete(self.delay)
        if Ts is not None and td is not None and float(np.max(td)) > float(np.min(Ts)) * (
                1 + 1e-12):
            raise ValueError(f"{who}: the delay ({float(np.max(td))} s) must be at most one "
                             f"period ({float(np.min(Ts))} s); the averaged model takes "
                             f"longer delays")

    @property
    def total_delay(self):
        """$T = t_d + T_s/2$: the computation delay and the hold's half-period lag."""
        return self.delay + 0.5 * self.period

    @property
    def filtered(self) -> bool:
        """Whether the sensors are filtered (the loop carries the state `"s"`)."""
        return self.sensor_bandwidth is not None

    def check_horizon(self, t0, t1, plant, x0, u0, r0):
        """Refuse a delay beyond the horizon and a period too coarse for the plant's
        fastest open-loop mode, where the values are concrete. With `x0` of shape
        `(n, n_x)`, `plant`'s leaves, `u0` and `r0` are stacked over `n` plants (a
        network's sources), each linearised at its own point: the fastest mode of all."""
        span = _concrete(jnp.asarray(t1, float) - jnp.asarray(t0, float))
        d = _concrete(self.delay)
        if span is not None and d is not None and not float(np.max(d)) < float(span):
            raise ValueError(f"Digital.delay ({float(np.max(d))} s) must be shorter than the "
                             f"horizon ({float(span)} s)")
        Ts = _concrete(self.period)
        xs, us, rs = (_concrete(jnp.asarray(v, float)) for v in (x0, u0, r0))
        if Ts is None or xs is None or us is None or rs is None:
            return
        def jacobian(p, x, u, r):
            return jax.jacfwd(lambda x: p.vector_field(x, u, r, 0.0))(x)

        xs, us, rs = jnp.asarray(xs), jnp.asarray(us), jnp.asarray(rs)
        jac = jacobian(plant, xs, us, rs) if xs.ndim == 1 else jax.vmap(jacobian)(
            plant, xs, us, rs)
        fastest = float(np.max(np.abs(np.linalg.eigvals(np.asarray(jac)))))
        if fastest > 0 and float(np.max(Ts)) * fastest > 1.0:
            raise ValueError(
                f"Digital.period ({float(np.max(Ts))} s) is too coarse for the plant: its "
                f"fastest open-loop mode at x0 is {fastest:.4g} rad/s, so the period must be "
                f"at most 1/{fastest:.4g} = {1 / fastest:.3g} s")

    # -- the delay ---------------------------------------------------------------------
    def initial_delay(self, u_c):
        """The delay's states at rest at the command `u_c`."""
        if self.pade == 1:
            return jnp.reshape(u_c, (1,))
        return jnp.stack([u_c, jnp.zeros_like(u_c)])

    def delayed(self, u_c, d):
        """The delayed command (the Padé approximant's output) for command `u_c`."""
        if self.pade == 1:
            return 2 * d[0] - u_c
        return u_c - d[1]

    def delay_rate(self, u_c, d):
        """The rates of the delay's states."""
        T = self.total_delay
        if self.pade == 1:
            return jnp.reshape((u_c - d[0]) * (2 / T), (1,))
        # d = (z, T ż), z = u_c / (1 + sT/2 + s²T²/12): both states in units of u
        return jnp.stack([d[1] / T, 12 / T * (u_c - d[0]) - 6 / T * d[1]])

    # -- the sensors -------------------------------------------------------------------
    def measured(self, t, x):
        """What the sensors deliver before their filter: the state plus the noise."""
        if self.noise is None:
            return x
        return x + self.noise(t, x.shape[0])

    def sensor_rate(self, t, x, s):
        """The filtered measurement's rate."""
        return self.sensor_bandwidth * (self.measured(t, x) - s)

    def as_dict(self) -> dict:
        """The implementation as JSON-able numbers."""
        out = dict(period=float(self.period), delay=float(self.delay), pade=self.pade,
                   exact=self.exact, law_update=self.law_update,
                   total_delay=float(self.total_delay),
                   sensor_bandwidth=None if self.sensor_bandwidth is None
                   else float(self.sensor_bandwidth))
        if self.noise is not None:
            out["noise"] = dict(level=np.asarray(self.noise.level).tolist(),
                                bandwidth=float(self.noise.bandwidth),
                                seed=int(self.noise.seed), tones=self.noise.tones)
        return out
