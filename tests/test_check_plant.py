"""`check_plant` on a user's DC motor: the naive model (no back-EMF port) is caught,
the right one and the library's plants pass, and a flipped port sign is named."""

from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import energyjax as ej

Y_REF, LOAD = 300.0, 100.0  # rad/s, W


class DCMotor(ej.AbstractPlant):
    r"""Armature $R$–$L$ with back-EMF $k\omega$ driving a rotor $J$ with viscous
    damping $b$; a mechanical power load $P$ on the shaft, a disturbance torque $m$.

    $L \dot i = -R i - k\omega + u$, $\;J\dot\omega = k i - b\omega - P/\omega + m$.

    State $(i, \omega)$ [A, rad/s], input the armature voltage $u$ [V], output and
    port variable the speed $\omega$ (a flow). The back-EMF is a gyrator between the
    two storages: declared as the internal port $(e, f) = (k\omega, i)$ it closes
    eq. (esp2). The map back integrates $u$, as the RLC's does.
    """

    R: jnp.ndarray
    L: jnp.ndarray
    J: jnp.ndarray
    b: jnp.ndarray
    k: jnp.ndarray

    state_names: ClassVar = ("i", "omega")
    input_name: ClassVar = "u"
    output_name: ClassVar = "omega"
    port_shared: ClassVar = "flow"
    n_map_states: ClassVar = 1

    def __init__(self, R=0.5, L=1.5e-3, J=0.01, b=1e-3, k=0.1):
        self.R, self.L, self.J, self.b, self.k = (
            jnp.asarray(v, dtype=float) for v in (R, L, J, b, k)
        )

    def __check_init__(self):
        for name in ("R", "L", "J", "k"):
            ej.check_positive(f"DCMotor.{name}", getattr(self, name))
        ej.check_nonnegative("DCMotor.b", self.b)

    def drift(self, x):
        i, w = x
        return jnp.stack(
            [(-self.R * i - self.k * w) / self.L, (self.k * i - self.b * w) / self.J]
        )

    def g_u(self, x):
        return jnp.stack([1 / self.L, jnp.zeros_like(self.L)])

    def g_r(self, x):
        return jnp.stack([jnp.zeros_like(x[1]), -1 / (self.J * x[1])])

    def g_m(self, x):
        return jnp.stack([jnp.zeros_like(self.J), 1 / self.J])

    def inertia(self, x):
        return jnp.diag(jnp.stack([self.L, self.J]))

    def dissipation(self, x):
        return jnp.diag(jnp.stack([2 * self.R, 2 * self.b]))

    def output(self, x):
        return x[1]

    def control_port(self, x, xdot, u):
        return u, x[0]

    def load_port(self, x, xdot, r):
        return -r / x[1], x[1]

    def exogenous_port(self, x, xdot, m):
        return m, x[1]

    def capacitor_ports(self, x, xdot):
        return self.k * x[1:2], x[0:1]  # the back-EMF gyrator: e = k omega, f = i

    def port_variable(self, x):
        return x[1]

    def _current(self, y, P):
        return (P / y + self.b * y) / self.k

    def energy_reference(self, y_ref, load_power):
        i_ref = self._current(y_ref, load_power)
        return 0.5 * self.L * i_ref**2 + 0.5 * self.J * y_ref**2

    def steady_input(self, y_ref, load_power):
        return self.R * self._current(y_ref, load_power) + self.k * y_ref

    def equilibrium(self, y, load_power):
        y = jnp.asarray(y, dtype=float)
        return jnp.stack([self._current(y, load_power), y])

    def energy_to_input(self, x, c, evaluate):
        u = c[0]
        u_z, xdot = evaluate(u)
        return u, jnp.stack([(u * xdot[0] - u_z) / x[0]])

    def energy_map_init(self, x0, u0):
        return jnp.reshape(jnp.asarray(u0, dtype=float), (1,))

    def map_margin(self, x):
        return jnp.abs(x[0])

    def port_margin(self, x):
        return x[1]


class NaiveDCMotor(DCMotor):
    """The motor as written from the old docstring: "no capacitors", shape (0,)."""

    def capacitor_ports(self, x, xdot):
        return jnp.zeros((0,)), jnp.zeros((0,))


class FlippedLoadPortMotor(DCMotor):
    """The load port written from the load's side: its power is out of the motor."""

    def load_port(self, x, xdot, r):
        return r / x[1], x[1]


class MisdeclaredMotor(DCMotor):
    """Structural slips: a port kind that does not exist, a wrong map-state count and
    capacitor efforts and flows of different shapes."""

    port_shared: ClassVar = "speed"
    n_map_states: ClassVar = 2

    def capacitor_ports(self, x, xdot):
        return self.k * x[1:2], jnp.stack([x[0], x[0]])


@pytest.fixture(scope="module")
def naive_report():
    return ej.check_plant(NaiveDCMotor(), Y_REF, LOAD)


@pytest.fixture(scope="module")
def motor_report():
    return ej.check_plant(DCMotor(), Y_REF, LOAD)


def failing(report):
    return {row.name for row in report.failures}


def test_naive_motor_fails_esp2_alone_with_a_residual_of_order_one(naive_report):
    assert not naive_report.ok
    assert failing(naive_report) == {"esp2"}  # E, p, E_t and the ports are all right
    assert 0.1 < naive_report["esp2"].residual < 10.0
    text = str(naive_report)
    assert "esp2" in text and "FAIL" in text and "back-EMF" in text


def test_naive_esp2_residual_is_the_undeclared_gyrator():
    """Hand-derived: the naive model misses 2 Qdot_C = 2k(omega i' - i omega'); the
    declared port (k omega, i) supplies exactly that reactive-power rate."""
    R, L, J, b, k = 0.5, 1.5e-3, 0.01, 1e-3, 0.1
    i, w, u, P, m, u_dot, P_dot, m_dot = 7.0, 290.0, 35.0, 120.0, 0.02, 40.0, -30.0, 0.5
    di = (-R * i - k * w + u) / L
    dw = (k * i - b * w - P / w + m) / J
    gyrator = k * (w * di - i * dw)
    args = (jnp.array([i, w]), u, P, m, u_dot, P_dot, m_dot)

    @jax.jit
    def residuals(args):
        out = []
        for plant in (NaiveDCMotor(R, L, J, b, k), DCMotor(R, L, J, b, k)):
            model = ej.energy_model(ej.lift(plant, *args))
            p_dot = ej.energy_rates(plant, *args)[1]
            out.append((model[1] - p_dot, ej.lift(plant, *args).Qdot_C))
        return out

    (naive_res, naive_qc), (res, qc) = residuals(args)
    np.testing.assert_allclose(naive_res, -2 * gyrator, rtol=1e-10)
    assert naive_qc == 0.0
    np.testing.assert_allclose(qc, gyrator, rtol=1e-12)
    assert abs(res) < 1e-9 * abs(gyrator)


def test_motor_with_back_emf_port_passes(motor_report):
    assert motor_report.ok, str(motor_report)
    assert "8 samples): all pass" in str(motor_report)
    for name in ("esp1", "esp2", "esp3", "tellegen[varying]", "port_sign[load]",
                 "drift_power", "rest_point", "energy_reference", "map_back"):
        assert motor_report[name].status == "pass"
        assert motor_report[name].residual < 1e-12, name


@pytest.mark.parametrize(
    "plant, y, P",
    [(ej.InverterRLC(), 80.0, 1000.0), (ej.SynchronousGenerator(), 377.0, 2000.0)],
    ids=["rlc", "generator"],
)
def test_library_plants_pass(plant, y, P):
    report = ej.check_plant(plant, y, P, n=4)
    assert report.ok, str(report)
    assert all(row.status == "pass" for row in report.rows)  # nothing skipped either


def test_flipped_load_port_sign_is_reported_for_that_port():
    report = ej.check_plant(FlippedLoadPortMotor(), Y_REF, LOAD)
    names = failing(report)
    assert "port_sign[load]" in names
    assert {"port_sign[control]", "port_sign[exogenous]", "drift_power"}.isdisjoint(names)
    np.testing.assert_allclose(report["port_sign[load]"].residual, 2.0, rtol=1e-9)
    assert "tellegen[constant]" in names and "esp1" in names
    assert "load port must be the power its input r injects" in str(report)


def test_throw_raises_naming_the_failing_identity():
    with pytest.raises(ValueError, match=r"esp2 \(max rel\. residual") as info:
        ej.check_plant(NaiveDCMotor(), Y_REF, LOAD, throw=True)
    message = str(info.value)
    assert "capacitor_ports" in message and "esp1" not in message
    assert ej.check_plant(DCMotor(), Y_REF, LOAD, throw=True).ok


def test_non_finite_residuals_fail():
    states = np.tile(np.asarray(DCMotor().equilibrium(Y_REF, LOAD)), (8, 1))
    states[3, 1] = 0.0  # the load's torque P/omega is infinite at rest
    report = ej.check_plant(DCMotor(), Y_REF, LOAD, states=states)
    assert not report.ok
    assert report["esp1"].detail.startswith("at sample 3, x = [")
    assert "non-finite residual" in report["esp1"].detail
    assert report["rest_point"].passed  # the rest point does not use the states


def test_structural_slips_are_named():
    report = ej.check_plant(MisdeclaredMotor(), Y_REF, LOAD, n=8)
    names = failing(report)
    assert {"port_shared", "n_map_states", "capacitor_ports"} <= names
    assert "state_names" not in names
    assert "'speed'" in report["port_shared"].detail
    detail = report["n_map_states"].detail
    assert "n_map_states = 2 but energy_map_init has shape (1,)" in detail
    assert report["capacitor_ports"].detail == "e^C shape (1,), f^C shape (2,)"
    assert "could not be evaluated: ValueError" in report["tellegen[varying]"].detail
    assert report["map_back"].passed  # the identities that can be evaluated still are


def test_states_are_required_without_equilibrium():
    class NoRestPoint(DCMotor):
        def equilibrium(self, y, load_power):
            raise NotImplementedError

    with pytest.raises(ValueError, match="pass the states"):
        ej.check_plant(NoRestPoint(), Y_REF, LOAD)


def test_fblc_on_the_checked_motor_linearises_the_energy_error():
    """Under FBLC, e'' = -K1 e - K2 e' holds instantaneously (e = E - E_ref) for the
    motor that passes `check_plant`, and not for the naive one (which is why its
    closed loop ran into `singular_control_map`)."""
    K1, K2 = 10.0, 10.0

    @jax.jit
    def closure_residual(x, c):
        out = []
        for plant in (DCMotor(), NaiveDCMotor()):
            loop = ej.ClosedLoop(
                plant, ej.ConstantLoad(LOAD), ej.FeedbackLinearization(K1, K2),
                ej.ConstantLoad(0.0), jnp.asarray(Y_REF),
            )
            u, c_dot = loop.controller.input_and_rate(0.0, x, c, loop)
            x_dot = plant.vector_field(x, u, LOAD, 0.0)
            u_dot = loop.input_rate(0.0, x, c, x_dot, c_dot)
            st = ej.lift(plant, x, u, LOAD, 0.0, u_dot, 0.0, 0.0)
            _, p_dot, _ = ej.energy_rates(plant, x, u, LOAD, 0.0, u_dot, 0.0, 0.0)
            E_ref, p_ref, pdot_ref = loop.reference(0.0)
            e_ddot = p_dot - pdot_ref
            target = -K1 * (st.E - E_ref) - K2 * (st.p - p_ref)
            out.append((e_ddot - target) / jnp.maximum(jnp.abs(e_ddot), jnp.abs(target)))
        return jnp.stack(out)

    x = jnp.array([8.0, 280.0])
    rel = closure_residual(x, jnp.array([30.0]))
    assert abs(rel[0]) < 1e-9
    assert abs(rel[1]) > 1e-2
