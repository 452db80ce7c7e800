"""A user adds a component with one class and no change to the library."""

from typing import ClassVar

import diffrax as dfx
import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg

import energyjax as ej


class SeriesRLFeeder(ej.AbstractPlant):
    """Source u behind series R-L, feeding a power load; regulates the current i.
    L di/dt = -R i + u - P/i + m (the load's voltage is P/i; m a disturbance voltage)."""

    R: jnp.ndarray
    L: jnp.ndarray
    state_names: ClassVar = ("i",)
    input_name: ClassVar = "u"
    output_name: ClassVar = "i"
    port_shared: ClassVar = "flow"
    n_map_states: ClassVar = 1

    drift = lambda self, x: -self.R * x / self.L  # noqa: E731
    g_u = lambda self, x: jnp.ones(1) / self.L  # noqa: E731
    g_r = lambda self, x: -1 / (self.L * x)  # noqa: E731
    g_m = lambda self, x: jnp.ones(1) / self.L  # noqa: E731
    inertia = lambda self, x: self.L * jnp.eye(1)  # noqa: E731
    dissipation = lambda self, x: 2 * self.R * jnp.eye(1)  # noqa: E731
    output = lambda self, x: x[0]  # noqa: E731
    control_port = lambda self, x, xd, u: (u, x[0])  # noqa: E731
    load_port = lambda self, x, xd, r: (-r / x[0], x[0])  # noqa: E731
    exogenous_port = lambda self, x, xd, m: (m, x[0])  # noqa: E731
    capacitor_ports = lambda self, x, xd: (jnp.zeros(0), jnp.zeros(0))  # noqa: E731
    port_variable = lambda self, x: x[0]  # noqa: E731
    energy_reference = lambda self, y_ref, P: 0.5 * self.L * y_ref**2 + 0 * P  # noqa: E731
    steady_input = lambda self, y_ref, P: self.R * y_ref + P / y_ref  # noqa: E731
    energy_map_init = lambda self, x0, u0: jnp.reshape(u0, (1,))  # noqa: E731
    map_margin = lambda self, x: jnp.abs(x[0])  # noqa: E731
    port_margin = lambda self, x: x[0]  # noqa: E731

    def energy_to_input(self, x, c, evaluate):
        u_z, xdot = evaluate(c[0])
        return c[0], jnp.stack([(c[0] * xdot[0] - u_z) / x[0]])


def test_custom_component_energy_identities(key):
    plant = SeriesRLFeeder(jnp.asarray(0.2), jnp.asarray(2e-3))
    for k in jax.random.split(key, 10):
        a = jax.random.normal(k, (7,))
        args = (jnp.array([10.0 + a[0]]), 60 + a[1], 500 + 50 * a[2], a[3], a[4], 30 * a[5], a[6])
        np.testing.assert_allclose(
            ej.energy_model(ej.lift(plant, *args)), jnp.stack(ej.energy_rates(plant, *args)), rtol=1e-10, atol=1e-8
        )


def test_custom_component_under_fblc_follows_linear_error_dynamics():
    plant = SeriesRLFeeder(jnp.asarray(0.2), jnp.asarray(2e-3))
    K1, K2 = 10.0, 10.0
    sol = ej.simulate(
        plant, ej.ConstantLoad(500.0), ej.FeedbackLinearization(K1, K2), jnp.array([8.0]), 2.0,
        y_ref=10.0, u0=70.0, n_save=201, solver=dfx.Tsit5(),
        stepsize_controller=ej.default_stepsize_controller(1e-10, 1e-10), interactions=False,
    )
    assert ej.status_name(sol.status) == "ok"
    e = np.asarray(sol.E - sol.E_ref)
    de = np.asarray(sol.p - sol.p_ref)
    A = np.array([[0.0, 1.0], [-K1, -K2]])
    expect = np.stack([scipy.linalg.expm(A * t) @ np.array([e[0], de[0]]) for t in np.asarray(sol.ts)])
    np.testing.assert_allclose(e, expect[:, 0], atol=1e-6 * abs(e[0]))
