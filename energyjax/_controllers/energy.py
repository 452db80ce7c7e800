r"""Energy-space controllers written once for any component (section 5).

Both laws design the primary control $u_z = \dot Q^u$ from energy-space
quantities and the load's communicated $\dot Q_2^r$; the plant maps $u_z$ back
to its physical input (`AbstractPlant.energy_to_input`).
"""

import abc

import equinox as eqx
import jax.numpy as jnp

from .._validation import as_float, check_positive
from ._base import AbstractController, Tunable


class ControlQuantities(eqx.Module):
    r"""What an energy controller sees at one instant.

    `E`, `p`, `Et`, `Qdot_C`: local energy state and capacitor reactive-power rate;
    `Qdot_load`: $\dot Q_2^r$ communicated by the load ($= \sum_j \dot Q_j^r$);
    `E_ref`, `p_ref`, `pdot_ref`: the energy reference and its rates;
    `Qdot_m`: the true exogenous $\dot Q^m$ (unknown to the controller; used only
    by the simulator for the Filippov sliding motion); `xdot`: $\dot x$.
    """

    E: jnp.ndarray
    p: jnp.ndarray
    Et: jnp.ndarray
    Qdot_C: jnp.ndarray
    Qdot_load: jnp.ndarray
    E_ref: jnp.ndarray
    p_ref: jnp.ndarray
    pdot_ref: jnp.ndarray
    Qdot_m: jnp.ndarray
    xdot: jnp.ndarray

    @property
    def error(self):
        """$E - E^{ref}$."""
        return self.E - self.E_ref

    @property
    def error_rate(self):
        """$p - p^{ref}$."""
        return self.p - self.p_ref


class AbstractEnergyController(AbstractController):
    r"""$u_z = 4E_t + 2\dot Q_C + \dot Q_2^r - \dot p^{ref} + \text{feedback}$,
    where the concrete law supplies the feedback term."""

    uses_energy_map = True

    @abc.abstractmethod
    def feedback(self, q: ControlQuantities): ...

    def energy_control(self, q: ControlQuantities):
        """The primary control $u_z = \\dot Q^u$ (eqs. FBLC, SMCcontrol)."""
        return 4 * q.Et + 2 * q.Qdot_C + q.Qdot_load - q.pdot_ref + self.feedback(q)

    def init_state(self, loop, x0, u0):
        return loop.plant.energy_map_init(x0, u0)

    def input_and_rate(self, t, x, c, loop):
        def evaluate(u):
            q = loop.control_quantities(t, x, u)
            return self.energy_control(q), q.xdot

        return loop.plant.energy_to_input(x, c, evaluate)


class FeedbackLinearization(AbstractEnergyController):
    r"""Energy-based FBLC, eq. (FBLC): feedback $K_1 (E - E^{ref}) + K_2 (p - p^{ref})$.

    With $\dot Q^m = 0$ the error obeys $\ddot e = -K_1 e - K_2 \dot e$.

    **Arguments:** `K1` [1/s²], `K2` [1/s], both > 0.
    """

    K1: jnp.ndarray
    K2: jnp.ndarray
    tunable = (Tunable("K1", "1/s^2", (1e-2, 1e4)), Tunable("K2", "1/s", (1e-2, 1e4)))

    def __init__(self, K1=10.0, K2=10.0):
        self.K1, self.K2 = as_float(K1), as_float(K2)

    def __check_init__(self):
        check_positive("FeedbackLinearization.K1", self.K1)
        check_positive("FeedbackLinearization.K2", self.K2)

    def feedback(self, q):
        return self.K1 * q.error + self.K2 * q.error_rate


# -- switching functions for SMC ---------------------------------------------


class AbstractSwitch(eqx.Module):
    """The realisation of $\\mathrm{sign}(\\sigma)$ in the SMC law."""

    @abc.abstractmethod
    def __call__(self, sigma, q: ControlQuantities, M0): ...


class ExactSign(AbstractSwitch):
    r"""$\mathrm{sign}(\sigma)$ exactly (fidelity). `simulate` integrates it as a
    reaching phase (sign frozen, event at $\sigma = 0$) followed by the Filippov
    sliding motion; see `simulate`'s docs."""

    def __call__(self, sigma, q, M0):
        return jnp.sign(sigma)


class TanhSwitch(AbstractSwitch):
    r"""Boundary layer $\tanh(\sigma/w)$. **Arguments:** `width` $w$ (> 0, units of $\sigma$: W)."""

    width: jnp.ndarray

    def __init__(self, width):
        self.width = as_float(width)

    def __check_init__(self):
        check_positive("TanhSwitch.width", self.width)

    def __call__(self, sigma, q, M0):
        return jnp.tanh(sigma / self.width)


class SaturationSwitch(AbstractSwitch):
    r"""Boundary layer $\mathrm{sat}(\sigma/w)$. **Arguments:** `width` $w$ (> 0, W)."""

    width: jnp.ndarray

    def __init__(self, width):
        self.width = as_float(width)

    def __check_init__(self):
        check_positive("SaturationSwitch.width", self.width)

    def __call__(self, sigma, q, M0):
        return jnp.clip(sigma / self.width, -1.0, 1.0)


class PhasedSign(AbstractSwitch):
    r"""Exact sign as `simulate` integrates it: held at `frozen` ($\mathrm{sign}(\sigma(0))$)
    during the reaching phase and, once `sliding`, the Filippov equivalent value
    $\mathrm{clip}(-\dot Q^m/M_\circ, -1, 1)$ that makes $\dot\sigma = 0$. Both are array
    leaves, so the two phases share one structure."""

    frozen: jnp.ndarray
    sliding: jnp.ndarray

    def __call__(self, sigma, q, M0):
        return jnp.where(self.sliding, jnp.clip(-q.Qdot_m / M0, -1.0, 1.0), self.frozen)


class SlidingMode(AbstractEnergyController):
    r"""Energy-based SMC, eq. (SMCcontrol): feedback
    $M_1 (p - p^{ref}) + M_\circ\,\mathrm{sign}(\sigma)$ with the sliding surface
    $\sigma = (p - p^{ref}) + M_1 (E - E^{ref})$.

    **Arguments:** `M0` ($M_\circ$, W/s) and `M1` (1/s), both > 0; `switch`, the
    realisation of the sign: `ExactSign()` (default), `TanhSwitch(w)`,
    `SaturationSwitch(w)`.
    """

    M0: jnp.ndarray
    M1: jnp.ndarray
    tunable = (Tunable("M0", "W/s", (1e-2, 1e4)), Tunable("M1", "1/s", (1e-2, 1e4)))
    switch: AbstractSwitch

    def __init__(self, M0=5.4, M1=2.9, switch=None):
        self.M0, self.M1 = as_float(M0), as_float(M1)
        self.switch = ExactSign() if switch is None else switch

    def __check_init__(self):
        check_positive("SlidingMode.M0", self.M0)
        check_positive("SlidingMode.M1", self.M1)
        if not isinstance(self.switch, AbstractSwitch):
            raise TypeError(f"SlidingMode.switch must be an AbstractSwitch, got {self.switch!r}")

    def sigma(self, q):
        return q.error_rate + self.M1 * q.error

    def feedback(self, q):
        return self.M1 * q.error_rate + self.M0 * self.switch(self.sigma(q), q, self.M0)
