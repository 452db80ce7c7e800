"""The paper's conventional benchmark controllers (section 6)."""

import jax.numpy as jnp

from .._plants import InverterRLC, SynchronousGenerator
from .._validation import as_float, check_positive
from ._base import AbstractController, no_state


class Proportional(AbstractController):
    r"""Eq. (prop_control): $u = u_{ref} - K_i (i_1 - P/y^{ref}) - K_v (v_1 - y^{ref})$,
    $u_{ref} = y^{ref} + R_1 P / y^{ref}$. For `InverterRLC`.

    **Arguments:** `K_i` [Ω], `K_v` [-], both > 0 (paper: 5 and 0.5).
    """

    K_i: jnp.ndarray
    K_v: jnp.ndarray
    plant_type = InverterRLC

    def __init__(self, K_i=5.0, K_v=0.5):
        self.K_i, self.K_v = as_float(K_i), as_float(K_v)

    def __check_init__(self):
        check_positive("Proportional.K_i", self.K_i)
        check_positive("Proportional.K_v", self.K_v)

    def init_state(self, loop, x0, u0):
        return no_state()

    def input_and_rate(self, t, x, c, loop):
        i, v = x
        V, P = loop.y_ref, loop.load.power(t)
        u_ref = V + loop.plant.R * P / V
        return u_ref - self.K_i * (i - P / V) - self.K_v * (v - V), c


class BraytonMoser(AbstractController):
    r"""Eq. (brayton_moser), Cucuzzella et al. 2019:
    $u = y^{ref} + R_1 i_1 - L_1(\Pi/v_1^2 + N_3)\dot v_1 - (N_1 (v_1 - y^{ref}) + N_2 \dot v_1)$.
    For `InverterRLC`; $\dot v_1$ is the measured rate (it does not depend on $u$).

    **Arguments:** `N1`, `N2`, `N3`, `Pi` (W), all > 0 (paper: 8, 1, 2, 3000).
    """

    N1: jnp.ndarray
    N2: jnp.ndarray
    N3: jnp.ndarray
    Pi: jnp.ndarray
    plant_type = InverterRLC

    def __init__(self, N1=8.0, N2=1.0, N3=2.0, Pi=3000.0):
        self.N1, self.N2, self.N3, self.Pi = (as_float(v) for v in (N1, N2, N3, Pi))

    def __check_init__(self):
        for name in ("N1", "N2", "N3", "Pi"):
            check_positive(f"BraytonMoser.{name}", getattr(self, name))

    def init_state(self, loop, x0, u0):
        return no_state()

    def input_and_rate(self, t, x, c, loop):
        pl = loop.plant
        i, v = x
        r, m = loop.load.power(t), loop.exogenous.power(t)
        v_dot = pl.vector_field(x, jnp.zeros_like(v), r, m)[1]
        V = loop.y_ref
        u = (
            V
            + pl.R * i
            - pl.L * (self.Pi / v**2 + self.N3) * v_dot
            - (self.N1 * (v - V) + self.N2 * v_dot)
        )
        return u, c


class DroopGovernor(AbstractController):
    r"""Eq. (valve_conv): $\dot a_1 = -a_1/T_g - (\omega_1 - y^{ref})/(r T_g)$.
    For `SynchronousGenerator`.

    **Arguments:** `r` (droop, > 0; paper 0.2), `T_g` (governor time constant
    [s], > 0; the paper leaves it open, default 0.2 s), `a0` (initial valve
    position [cm]; the paper leaves it open, default `None`: the turbine's
    equilibrium $P_{m,1}(0)/K_t$).
    """

    r: jnp.ndarray
    T_g: jnp.ndarray
    a0: jnp.ndarray | None
    plant_type = SynchronousGenerator

    def __init__(self, r=0.2, T_g=0.2, a0=None):
        self.r, self.T_g = as_float(r), as_float(T_g)
        self.a0 = None if a0 is None else as_float(a0)

    def __check_init__(self):
        check_positive("DroopGovernor.r (droop)", self.r)
        check_positive("DroopGovernor.T_g (governor time constant, s)", self.T_g)

    def init_state(self, loop, x0, u0):
        a0 = x0[1] / loop.plant.K_t if self.a0 is None else self.a0
        return jnp.reshape(a0, (1,))

    def input_and_rate(self, t, x, c, loop):
        a = c[0]
        a_dot = -a / self.T_g - (x[0] - loop.y_ref) / (self.r * self.T_g)
        return a, jnp.stack([a_dot])
