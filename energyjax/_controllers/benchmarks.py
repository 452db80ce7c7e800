"""The paper's conventional benchmark controllers (section 6)."""

import equinox as eqx
import jax.numpy as jnp

from .._plants import InverterRLC, SynchronousGenerator
from .._validation import as_float, check_nonnegative, check_positive
from ._base import AbstractController, Tunable, no_state


def _around(name, unit, paper):
    """`Tunable` with bounds two decades either side of the paper's value."""
    return Tunable(name, unit, (paper / 100, paper * 100))


class Proportional(AbstractController):
    r"""Eq. (prop_control): $u = u_{ref} - K_i (i_1 - P/y^{ref}) - K_v (v_1 - y^{ref})$,
    $u_{ref} = y^{ref} + R_1 P / y^{ref}$. For `InverterRLC`.

    **Arguments:** `K_i` [Ω], `K_v` [-], both > 0 (paper: 5 and 0.5).
    """

    K_i: jnp.ndarray
    K_v: jnp.ndarray
    tunable = (_around("K_i", "ohm", 5.0), _around("K_v", "-", 0.5))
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
    tunable = (_around("N1", "-", 8.0), _around("N2", "s", 1.0), _around("N3", "S", 2.0),
               _around("Pi", "W", 3000.0))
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
    tunable = (_around("r", "rad/(s cm)", 0.2), _around("T_g", "s", 0.2))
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


class VoltageDroop(AbstractController):
    r"""Decentralised V–I droop, the usual first choice for DC microgrids: the voltage
    reference falls with the source's output current, $v^\star = y^{ref} - R_d\,i_o$,
    $i_o = P/v_1$ (P the power drawn from the source's port: its node's draw in a
    network), and an `inner` law tracks $v^\star$ with the steady power P
    (default `Proportional(K_i=5, K_v=5)`). At steady state the sources share the
    current in inverse proportion to their `R_d` and the voltage sits $R_d\,i_o$ below
    the reference. For `InverterRLC`.

    The inner law must hold the voltage tightly: on `ring4` with the paper's
    proportional gains (5, 0.5) the droop adds a real unstable mode (+1.2/s at
    R_d = 0.02 Ω, +21/s at 0.1 Ω, linearised at the steady state); with K_v = 5, or
    Brayton–Moser inside, every mode is stable.

    **Arguments:** `R_d` [Ω] ≥ 0 (0: the inner law alone), `inner` a conventional law
    (`Proportional`, `BraytonMoser`; an energy law is refused: its reference rates
    assume a constant $y^{ref}$).
    """

    R_d: jnp.ndarray
    inner: AbstractController
    plant_type = InverterRLC

    def __init__(self, R_d=0.1, inner=None):
        self.R_d = as_float(R_d)
        self.inner = Proportional(5.0, 5.0) if inner is None else inner

    def __check_init__(self):
        check_nonnegative("VoltageDroop.R_d (droop resistance, ohm)", self.R_d)
        if not isinstance(self.inner, AbstractController) or self.inner.uses_energy_map:
            raise TypeError(f"VoltageDroop.inner must be a conventional controller "
                            f"(Proportional, BraytonMoser), got {type(self.inner).__name__}")

    def init_state(self, loop, x0, u0):
        return self.inner.init_state(loop, x0, u0)

    def input_and_rate(self, t, x, c, loop):
        i_o = loop.load.power(t) / loop.plant.output(x)
        drooped = eqx.tree_at(lambda lp: lp.y_ref, loop, loop.y_ref - self.R_d * i_o)
        return self.inner.input_and_rate(t, x, c, drooped)
