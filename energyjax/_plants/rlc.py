"""Inverter-fed RLC circuit of the paper's section 6.1."""

from collections.abc import Mapping
from types import MappingProxyType
from typing import ClassVar

import jax.numpy as jnp

from .._limits import Limits
from .._validation import as_float, check_positive
from ._base import AbstractPlant


class InverterRLC(AbstractPlant):
    r"""Inverter-controlled source $u^{vs}$ behind a series $R_1$–$L_1$ feeding a
    capacitor $C_1$ at the port to a constant-power-type load (section 6.1).

    State $x = (i_1, v_1)$ [A, V], input $u = u^{vs}$ [V], port input
    $r = P_{load}$ [W], exogenous input $m$ [A] (a disturbance current injected
    into the capacitor node; zero in the paper).

    $L_1 \dot i_1 = -R_1 i_1 - v_1 + u$, $\;C_1 \dot v_1 = i_1 - P_{load}/v_1 + m$.

    The map back from $u_z = \dot Q^u = u \dot i_1 - i_1 \dot u$ is the paper's
    $\dot u = (u \dot i_1 - u_z)/i_1$, so the applied voltage is a state of the
    map, singular where $i_1 = 0$.

    **Arguments:** `R` [Ω], `L` [H], `C` [F], all > 0 (defaults: the paper's).
    """

    R: jnp.ndarray
    L: jnp.ndarray
    C: jnp.ndarray

    state_names: ClassVar[tuple[str, ...]] = ("i1", "v1")
    input_name: ClassVar[str] = "u1"
    output_name: ClassVar[str] = "v1"
    port_shared: ClassVar[str] = "effort"
    n_map_states: ClassVar[int] = 1
    state_units: ClassVar[tuple[str, ...]] = ("A", "V")
    input_unit: ClassVar[str] = "V"
    output_unit: ClassVar[str] = "V"
    exogenous_unit: ClassVar[str] = "A"
    parameter_units: ClassVar[Mapping[str, str]] = MappingProxyType(
        {"R": "ohm", "L": "H", "C": "F"})

    def __init__(self, R=0.1, L=1.12e-3, C=6.8e-3):
        self.R, self.L, self.C = as_float(R), as_float(L), as_float(C)

    def __check_init__(self):
        check_positive("InverterRLC.R (resistance, ohm)", self.R)
        check_positive("InverterRLC.L (inductance, H)", self.L)
        check_positive("InverterRLC.C (capacitance, F)", self.C)

    def drift(self, x):
        i, v = x
        return jnp.stack([(-self.R * i - v) / self.L, i / self.C])

    def g_u(self, x):
        return jnp.stack([1 / self.L, jnp.zeros_like(self.L)])

    def g_r(self, x):
        return jnp.stack([jnp.zeros_like(x[1]), -1 / (self.C * x[1])])

    def g_m(self, x):
        return jnp.stack([jnp.zeros_like(self.C), 1 / self.C])

    def inertia(self, x):
        return jnp.diag(jnp.stack([self.L, self.C]))

    def dissipation(self, x):
        return jnp.diag(jnp.stack([2 * self.R, jnp.zeros_like(self.R)]))

    def output(self, x):
        return x[1]

    def control_port(self, x, xdot, u):
        return u, x[0]

    def load_port(self, x, xdot, r):
        return x[1], -r / x[1]

    def exogenous_port(self, x, xdot, m):
        return x[1], m

    def capacitor_ports(self, x, xdot):
        return x[1:2], self.C * xdot[1:2]

    def port_variable(self, x):
        return x[1]

    def energy_reference(self, y_ref, load_power):
        i_ref = load_power / y_ref
        return 0.5 * self.L * i_ref**2 + 0.5 * self.C * y_ref**2

    def steady_input(self, y_ref, load_power):
        return y_ref + self.R * load_power / y_ref

    def rated_limits(self, *, v_dc=160.0, i_rated=25.0, width=0.0, slew=None,
                     tau=1e-4) -> Limits:
        r"""The inverter's limits (`Limits`) at the paper's operating point: the
        applied voltage in $[0, v_{dc}]$ (a half bridge applies 0 to its DC-link
        voltage; default a DC link of 2 × 80 V) and the inductor current rated at
        `i_rated` [A] (default 25 A: twice the 12.5 A that 1 kW draws at 80 V; a
        rating enters a tuning cost through its `limit` term). `width` [V]: the
        saturation's smoothing (0: the exact clip). `slew` [V/s]: a rate limit of the
        applied voltage, with the actuator's time constant `tau` (default 0.1 ms, a
        10 kHz switching period); default `None`, none: the averaged model's voltage
        follows its command at once."""
        return Limits(u_min=0.0, u_max=v_dc, x_max=jnp.array([i_rated, jnp.inf]),
                      width=width, rate=slew, tau=tau)

    def equilibrium(self, y, load_power):
        y = jnp.asarray(y, dtype=float)
        return jnp.stack([load_power / y, y])

    def energy_to_input(self, x, c, evaluate):
        u, a, b = self.map_back_equation(x, c, evaluate)
        return u, b / a

    def map_back_equation(self, x, c, evaluate):
        u = c[0]
        u_z, xdot = evaluate(u)
        return u, x[0:1], jnp.stack([u * xdot[0] - u_z])

    def energy_map_init(self, x0, u0):
        return jnp.reshape(jnp.asarray(u0, dtype=float), (1,))

    def map_margin(self, x):
        return jnp.abs(x[0])

    def port_margin(self, x):
        return x[1]
