"""The black-box load $\\Sigma_2$: a power demand $P(t)$ and its port quantities."""

import abc

import equinox as eqx
import jax
import jax.numpy as jnp

from ._custom_types import RealScalar, Scalar
from ._energy import PortPower
from ._validation import as_float, check_finite, check_nonnegative, check_positive


class AbstractLoad(eqx.Module):
    r"""A load that draws the power $P(t)$ [W] at its port.

    Concrete loads implement `power(t)`; $\dot P$ and $\ddot P$ come from
    `jax.jvp` in $t$. Loads add: `ConstantLoad(1e3) + SigmoidStep(500., 5., 5.)`.
    The same classes serve as exogenous signals $m(t)$.
    """

    @abc.abstractmethod
    def power(self, t: Scalar) -> RealScalar:
        """$P(t)$."""

    def derivatives(self, t: Scalar) -> tuple[RealScalar, RealScalar, RealScalar]:
        """$(P, \\dot P, \\ddot P)$ at time `t`, by forward-mode AD."""
        t = jnp.asarray(t, dtype=float)

        def first(s):
            return jax.jvp(self.power, (s,), (jnp.ones_like(s),))

        (p, p_dot), (_, p_ddot) = jax.jvp(first, (t,), (jnp.ones_like(t),))
        return p, p_dot, p_ddot

    def port_power(self, t: Scalar, s: Scalar, s_dot: Scalar, shared: str) -> PortPower:
        r"""The load's port quantities $(P_2^r, \dot Q_2^r, P_{t,2}^r)$.

        The source imposes the port variable `s` (with rate `s_dot`); `shared` says
        whether it is the effort (a voltage: $e_2 = s$, $f_2 = P/s$) or the flow
        (a speed: $f_2 = s$, $e_2 = P/s$). These are what $\Sigma_2$ communicates.
        """

        def ef(time, var):
            p = self.power(time)
            if shared == "effort":
                return var, p / var
            if shared == "flow":
                return p / var, var
            raise ValueError(f"shared must be 'effort' or 'flow', got {shared!r}")

        t = jnp.asarray(t, dtype=float)
        (e, f), (e_dot, f_dot) = jax.jvp(ef, (t, s), (jnp.ones_like(t), s_dot))
        return PortPower(P=e * f, Qdot=e * f_dot - f * e_dot, Pt=e_dot * f_dot)

    def __add__(self, other):
        if not isinstance(other, AbstractLoad):
            return NotImplemented
        left = self.terms if isinstance(self, SumLoad) else (self,)
        right = other.terms if isinstance(other, SumLoad) else (other,)
        return SumLoad(left + right)


class ConstantLoad(AbstractLoad):
    """$P(t) = P_0$. **Arguments:** `power` [W], finite."""

    power0: jnp.ndarray

    def __init__(self, power):
        self.power0 = as_float(power)

    def __check_init__(self):
        check_finite("ConstantLoad.power (W)", self.power0)

    def power(self, t):
        return self.power0 + 0.0 * t


class SigmoidStep(AbstractLoad):
    r"""A smooth step $P(t) = A / (1 + e^{-k (t - t_s)})$.

    **Arguments:** `amplitude` $A$ [W] (finite), `t_step` $t_s$ [s], `rate` $k$
    [1/s] (> 0; the 10–90 % rise takes $4.39/k$ seconds).
    """

    amplitude: jnp.ndarray
    t_step: jnp.ndarray
    rate: jnp.ndarray

    def __init__(self, amplitude, t_step, rate):
        self.amplitude, self.t_step, self.rate = (
            as_float(amplitude),
            as_float(t_step),
            as_float(rate),
        )

    def __check_init__(self):
        check_finite("SigmoidStep.amplitude (W)", self.amplitude)
        check_finite("SigmoidStep.t_step (s)", self.t_step)
        check_positive("SigmoidStep.rate (1/s)", self.rate)

    def power(self, t):
        return self.amplitude * jax.nn.sigmoid(self.rate * (t - self.t_step))


class Ramp(AbstractLoad):
    r"""A ramp of `amplitude` $A$ [W] over `duration` $d$ [s] from `t_start` $t_s$,
    with corners rounded at `rate` $k$ [1/s] so that $\dot P$ and $\ddot P$ stay smooth:
    $P(t) = \frac{A}{d\,k}\left[\mathrm{sp}(k(t - t_s)) - \mathrm{sp}(k(t - t_s - d))\right]$,
    $\mathrm{sp}$ the softplus. $P \to A$ after the ramp.

    **Arguments:** `amplitude` (finite), `t_start` (finite), `duration` (> 0), `rate` (> 0).
    """

    amplitude: jnp.ndarray
    t_start: jnp.ndarray
    duration: jnp.ndarray
    rate: jnp.ndarray

    def __init__(self, amplitude, t_start, duration, rate=20.0):
        self.amplitude, self.t_start = as_float(amplitude), as_float(t_start)
        self.duration, self.rate = as_float(duration), as_float(rate)

    def __check_init__(self):
        check_finite("Ramp.amplitude (W)", self.amplitude)
        check_finite("Ramp.t_start (s)", self.t_start)
        check_positive("Ramp.duration (s)", self.duration)
        check_positive("Ramp.rate (1/s)", self.rate)

    def power(self, t):
        k, s = self.rate, t - self.t_start
        sp = jax.nn.softplus
        return self.amplitude * (sp(k * s) - sp(k * (s - self.duration))) / (self.duration * k)


class Sinusoid(AbstractLoad):
    r"""A smooth periodic variation $P(t) = A \sin(2\pi f t + \varphi)$.

    **Arguments:** `amplitude` $A$ [W], `frequency` $f$ [Hz] (≥ 0), `phase`
    $\varphi$ [rad]; all finite.
    """

    amplitude: jnp.ndarray
    frequency: jnp.ndarray
    phase: jnp.ndarray

    def __init__(self, amplitude, frequency, phase=0.0):
        self.amplitude = as_float(amplitude)
        self.frequency = as_float(frequency)
        self.phase = as_float(phase)

    def __check_init__(self):
        check_finite("Sinusoid.amplitude (W)", self.amplitude)
        check_nonnegative("Sinusoid.frequency (Hz)", self.frequency)
        check_finite("Sinusoid.phase (rad)", self.phase)

    def power(self, t):
        return self.amplitude * jnp.sin(2 * jnp.pi * self.frequency * t + self.phase)


class SumLoad(AbstractLoad):
    """The sum of several loads' powers. **Arguments:** `terms`, a tuple of loads."""

    terms: tuple[AbstractLoad, ...]

    def __init__(self, terms):
        self.terms = tuple(terms)

    def __check_init__(self):
        if not self.terms or not all(isinstance(t, AbstractLoad) for t in self.terms):
            raise TypeError("SumLoad.terms must be a non-empty tuple of AbstractLoad")

    def power(self, t):
        return sum(term.power(t) for term in self.terms)
