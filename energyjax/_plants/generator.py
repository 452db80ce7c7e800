"""Synchronous generator with an IEEE Type-1 turbine (paper's section 6.2)."""

from collections.abc import Mapping
from types import MappingProxyType
from typing import ClassVar

import jax.numpy as jnp

from .._limits import Limits
from .._validation import as_float, check_nonnegative, check_positive
from ._base import AbstractPlant


class SynchronousGenerator(AbstractPlant):
    r"""Swing equation with a linear IEEE Type-1 turbine (section 6.2).

    State $x = (\omega_1, P_{m,1})$ [rad/s, W], input $u = a_1$ (valve position,
    cm), port input $r = P_{load}$ [W], exogenous input $m$ [W] (a disturbance
    power on the shaft; zero in the paper).

    $J_1 \dot\omega_1 = -D_1 \omega_1 + (P_{m,1} - P_{load} + m)/\omega_1$,
    $\;T_t \dot P_{m,1} = -P_{m,1} + K_t a_1$.

    Only the rotor stores energy, $E = \tfrac12 J_1 \omega_1^2$, so
    $H = \mathrm{diag}(J_1, 0)$ is positive *semi*-definite: the turbine power is
    the effort of the control port ($e^u = P_{m,1}/\omega_1$, $f^u = \omega_1$),
    not a storage state. The map back is the paper's algebraic valve law
    $a_1 = (T_t(2\dot\omega_1 P_{m,1}/\omega_1 - u_z) + P_{m,1})/K_t$.

    **Arguments:** `J` [kg m²], `D` [N m s/rad] (≥ 0), `T_t` [s], `K_t` [W/cm]
    (defaults: the paper's).
    """

    J: jnp.ndarray
    D: jnp.ndarray
    T_t: jnp.ndarray
    K_t: jnp.ndarray

    state_names: ClassVar[tuple[str, ...]] = ("omega1", "Pm1")
    input_name: ClassVar[str] = "a1"
    output_name: ClassVar[str] = "omega1"
    port_shared: ClassVar[str] = "flow"
    n_map_states: ClassVar[int] = 0
    state_units: ClassVar[tuple[str, ...]] = ("rad/s", "W")
    input_unit: ClassVar[str] = "cm"
    output_unit: ClassVar[str] = "rad/s"
    exogenous_unit: ClassVar[str] = "W"
    parameter_units: ClassVar[Mapping[str, str]] = MappingProxyType(
        {"J": "kg m^2", "D": "N m s/rad", "T_t": "s", "K_t": "W/cm"})

    def __init__(self, J=10.0, D=0.01, T_t=0.5, K_t=1000.0):
        self.J, self.D = as_float(J), as_float(D)
        self.T_t, self.K_t = as_float(T_t), as_float(K_t)

    def __check_init__(self):
        check_positive("SynchronousGenerator.J (inertia, kg m^2)", self.J)
        check_nonnegative("SynchronousGenerator.D (damping, N m s/rad)", self.D)
        check_positive("SynchronousGenerator.T_t (turbine time constant, s)", self.T_t)
        check_positive("SynchronousGenerator.K_t (turbine gain, W/cm)", self.K_t)

    def drift(self, x):
        w, pm = x
        return jnp.stack([(-self.D * w + pm / w) / self.J, -pm / self.T_t])

    def g_u(self, x):
        return jnp.stack([jnp.zeros_like(self.K_t), self.K_t / self.T_t])

    def g_r(self, x):
        return jnp.stack([-1 / (self.J * x[0]), jnp.zeros_like(x[0])])

    def g_m(self, x):
        return jnp.stack([1 / (self.J * x[0]), jnp.zeros_like(x[0])])

    def inertia(self, x):
        return jnp.diag(jnp.stack([self.J, jnp.zeros_like(self.J)]))

    def dissipation(self, x):
        return jnp.diag(jnp.stack([2 * self.D, jnp.zeros_like(self.D)]))

    def output(self, x):
        return x[0]

    def control_port(self, x, xdot, u):
        return x[1] / x[0], x[0]

    def load_port(self, x, xdot, r):
        return -r / x[0], x[0]

    def exogenous_port(self, x, xdot, m):
        return m / x[0], x[0]

    def capacitor_ports(self, x, xdot):
        return jnp.zeros((0,)), jnp.zeros((0,))

    def port_variable(self, x):
        return x[0]

    def energy_reference(self, y_ref, load_power):
        return 0.5 * self.J * y_ref**2 + 0.0 * load_power

    def steady_input(self, y_ref, load_power):
        return (load_power + self.D * y_ref**2) / self.K_t

    def rated_limits(self, *, travel=2.0, y_ref=377.0, load_power=1000.0,
                     width=0.0, rate=None, tau=0.05) -> Limits:
        r"""The valve's travel range (`Limits`): $a_1 \in [0, a_{max}]$ with $a_{max}$ =
        `travel` × the steady valve at `y_ref` [rad/s] and `load_power` [W] (default
        2 × 2.42 cm = 4.84 cm at the paper's 377 rad/s and 1 kW). No state ratings.
        `width` [cm]: the saturation's smoothing (0: the exact clip). `rate` [cm/s]:
        the valve's rate limit, with its servo's time constant `tau` (default 50 ms);
        default `None`, none: the valve follows its command at once."""
        a_max = travel * self.steady_input(jnp.asarray(y_ref, float), load_power)
        return Limits(u_min=0.0, u_max=a_max, width=width, rate=rate, tau=tau)

    def equilibrium(self, y, load_power):
        y = jnp.asarray(y, dtype=float)
        return jnp.stack([y, load_power + self.D * y**2])

    def energy_to_input(self, x, c, evaluate):
        w, pm = x
        # u_z and the rotor acceleration do not depend on the valve position.
        u_z, xdot = evaluate(jnp.zeros_like(w))
        a = (self.T_t * (2 * xdot[0] * pm / w - u_z) + pm) / self.K_t
        return a, c

    def energy_map_init(self, x0, u0):
        return jnp.zeros((0,))

    def map_margin(self, x):
        return jnp.abs(x[0])

    def port_margin(self, x):
        return x[0]
