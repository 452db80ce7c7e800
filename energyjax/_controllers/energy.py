r"""Energy-space controllers written once for any component (section 5).

Both laws design the primary control $u_z = \dot Q^u$ from energy-space
quantities and the load's communicated $\dot Q_2^r$; the plant maps $u_z$ back
to its physical input (`AbstractPlant.energy_to_input`).
"""

import abc

import equinox as eqx
import jax
import jax.numpy as jnp

from .._validation import as_float, check_nonnegative, check_positive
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

        u, c_dot, _ = loop.map_back(t, x, c, evaluate)
        return u, c_dot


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


# -- integral action -----------------------------------------------------------


class IntegralAction(AbstractEnergyController):
    r"""An energy law with integral action on the output error.

    The integral $\xi = \int (y^{ref} - y)\,dt$ shifts the output reference that the
    wrapped `law` designs its energy reference on, to $y^{ref} + K_I\,\xi$: the law
    then makes $E$ track $E^{ref}(y^{ref} + K_I \xi, P)$, whose rates $p^{ref}$ and
    $\dot p^{ref}$ include the integral's ($K_I \dot\xi$, $K_I \ddot\xi$ with
    $\ddot\xi = -\dot y$ along the loop). Where the model differs from the plant the
    law alone settles with $E = E^{ref}$ at an output off $y^{ref}$; the integral moves
    the reference until $y = y^{ref}$. With $K_I = 0$ the law is the wrapped law's
    (to the solver's tolerance: the integral is one more state); the paper's laws are
    the law without this wrapper.

    **Anti-windup** (conditional integration): under the loop's input limits
    (`ej.Limits`) the integral's rate is scaled by the slope of the saturation at the
    commanded input, $\dot\xi = \mathrm{sat}'(u_c)(y^{ref} - y)$: it integrates while
    the actuator is inside its range (slope 1) and holds while it saturates (slope 0;
    between them under a smooth saturation, so the cost stays differentiable). The
    slope is taken at the input the law commands with the integral running, and the
    reference's rates use the same scaled rate. A rate-limited actuator's slewing is
    not seen by the anti-windup. Under a `Handover` the rate is scaled as well by the
    energy law's share of the map back (`Handover.weight`): the integral holds while
    the fallback law steers.

    The controller's state is the wrapped law's followed by $\xi$ (starts at 0).

    **Arguments:** `law`: `FeedbackLinearization` or `SlidingMode` with a boundary
    layer (the exact sign's two-phase solve assumes the paper's law); `KI` [1/s] ≥ 0.
    Tuned by name as `law.K1`, `law.K2`, `KI` (`tuning.make_problem`'s default).
    """

    law: AbstractEnergyController
    KI: jnp.ndarray
    tunable = (Tunable("KI", "1/s", (1e-3, 1e3)),)

    def __init__(self, law, KI=1.0):
        self.law = law
        self.KI = as_float(KI)

    def __check_init__(self):
        if not isinstance(self.law, (FeedbackLinearization, SlidingMode)):
            raise TypeError(f"IntegralAction.law must be FeedbackLinearization or SlidingMode, "
                            f"got {type(self.law).__name__}")
        if isinstance(self.law, SlidingMode) and isinstance(self.law.switch, ExactSign):
            raise NotImplementedError(
                "IntegralAction around exact-sign SMC: its two-phase solve assumes the "
                "paper's law; use a boundary layer (TanhSwitch or SaturationSwitch)")
        check_nonnegative("IntegralAction.KI (integral gain, 1/s)", self.KI)

    def feedback(self, q):
        return self.law.feedback(q)

    def init_state(self, loop, x0, u0):
        c = self.law.init_state(loop, x0, u0)
        return jnp.concatenate([c, jnp.zeros((1,), c.dtype)])

    def input_and_rate(self, t, x, c, loop):
        c_law, xi = c[:-1], c[-1]
        err = loop.y_ref - loop.plant.output(x)

        def command(slope):
            def evaluate(u):
                q = loop.control_quantities(t, x, u)
                y_dot = jax.jvp(loop.plant.output, (x,), (q.xdot,))[1]
                shift = (self.KI * xi, self.KI * slope * err, -self.KI * slope * y_dot)
                E_ref, p_ref, pdot_ref = loop.reference(t, shift)
                q = eqx.tree_at(lambda q: (q.E_ref, q.p_ref, q.pdot_ref), q,
                                (E_ref, p_ref, pdot_ref))
                return self.law.energy_control(q), q.xdot

            return loop.map_back(t, x, c_law, evaluate)

        slope = jnp.ones_like(err)
        if loop.limits is not None or loop.handover is not None:
            # the commanded input (for the saturation's slope) and the energy law's share
            # of the map back (which does not depend on the slope), from one evaluation
            u, _, weight = command(slope)
            if loop.limits is not None:
                slope = jax.grad(loop.limits.saturate)(u)
            if loop.handover is not None:  # the integral holds while the fallback steers
                slope = slope * weight
        u, c_dot, _ = command(slope)
        return u, jnp.concatenate([c_dot, jnp.reshape(slope * err, (1,))])
