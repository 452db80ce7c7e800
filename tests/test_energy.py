"""Energy-space identities (eqs. esp1–esp3), Tellegen across the port, loads, errors."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import energyjax as ej

PLANTS = {
    "rlc": (ej.InverterRLC(), (12.5, 80.0), (0.5, 3.0)),
    "generator": (ej.SynchronousGenerator(), (377.0, 2000.0), (3.0, 500.0)),
}


def random_point(key, centre, spread):
    k = jax.random.split(key, 7)
    x = jnp.asarray(centre) + jnp.asarray(spread) * jax.random.normal(k[0], (2,))
    u, r, m, u_dot, r_dot, m_dot = (
        s * jax.random.normal(kk, ())
        for s, kk in zip((80.0, 1000.0, 0.5, 50.0, 300.0, 2.0), k[1:])
    )
    return x, u + 80.0, r + 1000.0, m, u_dot, r_dot, m_dot


@pytest.mark.parametrize("name", PLANTS)
def test_energy_model_equals_ad_rates(name, key):
    """(esp1), (esp2), (esp3) reproduce the AD derivatives of E, p, E_t."""
    plant, centre, spread = PLANTS[name]
    for k in jax.random.split(key, 20):
        args = random_point(k, centre, spread)
        model = ej.energy_model(ej.lift(plant, *args))
        truth = jnp.stack(ej.energy_rates(plant, *args))
        np.testing.assert_allclose(model, truth, rtol=1e-10, atol=1e-9 * jnp.max(jnp.abs(truth)))


def test_rlc_esp2_hand_derived():
    """Right-hand side of (esp2) for the RLC from hand-derived formulas (with the
    NOTES' correction Q_C = C v v'' - C v'^2) equals the AD second derivative of E."""
    R, L, C = 0.1, 1.12e-3, 6.8e-3
    plant = ej.InverterRLC(R, L, C)
    i, v, u, P, u_dot, P_dot = 12.3, 78.4, 81.0, 1100.0, 40.0, -250.0
    di = (-R * i - v + u) / L
    dv = (i - P / v) / C
    vdd = (di - P_dot / v + P * dv / v**2) / C
    Et = 0.5 * L * di**2 + 0.5 * C * dv**2
    QC = C * v * vdd - C * dv**2
    Qu = u * di - i * u_dot
    Q1r = -(P_dot - 2 * P * dv / v)
    rhs = 4 * Et + 2 * QC - Q1r - Qu
    # Independently: d/dt (-R i^2 + u i - P) by hand.
    lhs = -2 * R * i * di + u_dot * i + u * di - P_dot
    np.testing.assert_allclose(rhs, lhs, rtol=1e-10)
    st = ej.lift(plant, jnp.array([i, v]), u, P, 0.0, u_dot, P_dot, 0.0)
    np.testing.assert_allclose(st.Qdot_C, QC, rtol=1e-10)
    np.testing.assert_allclose(st.Et, Et, rtol=1e-12)
    np.testing.assert_allclose(st.control.Qdot, Qu, rtol=1e-12)
    _, p_dot, _ = ej.energy_rates(plant, jnp.array([i, v]), u, P, 0.0, u_dot, P_dot, 0.0)
    np.testing.assert_allclose(p_dot, lhs, rtol=1e-10)


@pytest.mark.parametrize("name", PLANTS)
def test_tellegen_across_port(name, key):
    """Sigma_1's port rates (from its own port map) and the load's sum to zero."""
    plant, centre, spread = PLANTS[name]
    load = ej.ConstantLoad(900.0) + ej.SigmoidStep(300.0, 0.4, 8.0) + ej.Sinusoid(80.0, 1.3)
    for k in jax.random.split(key, 10):
        x, u, _, m, u_dot, _, m_dot = random_point(k, centre, spread)
        t = jax.random.uniform(k, (), minval=0.0, maxval=1.0)
        P, P_dot, _ = load.derivatives(t)
        st = ej.lift(plant, x, u, P, m, u_dot, P_dot, m_dot)
        s, s_dot = jax.jvp(plant.port_variable, (x,), (st.xdot,))
        msg = load.port_power(t, s, s_dot, plant.port_shared)
        total = st.port.as_array() + msg.as_array()
        np.testing.assert_allclose(total, 0.0, atol=1e-9 * float(jnp.max(jnp.abs(msg.as_array()))))
        np.testing.assert_allclose(msg.P, P, rtol=1e-12)


def test_lossless_rlc_conserves_energy():
    plant = ej.InverterRLC(R=1e-300)  # effectively lossless, still > 0
    st = ej.lift(plant, jnp.array([3.0, 50.0]), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    np.testing.assert_allclose(st.p, 0.0, atol=1e-12)


def test_load_derivatives_against_hand_formulas():
    k, ts, A = 4.0, 2.0, 400.0
    step = ej.SigmoidStep(A, ts, k)
    sine = ej.Sinusoid(100.0, 0.25, 0.3)
    for t in (0.3, 1.9, 2.2, 5.0):
        s = 1 / (1 + np.exp(-k * (t - ts)))
        expect = (A * s, A * k * s * (1 - s), A * k**2 * s * (1 - s) * (1 - 2 * s))
        np.testing.assert_allclose(step.derivatives(t), expect, rtol=1e-12)
        w = 2 * np.pi * 0.25
        expect = (100 * np.sin(w * t + 0.3), 100 * w * np.cos(w * t + 0.3), -100 * w**2 * np.sin(w * t + 0.3))
        np.testing.assert_allclose(sine.derivatives(t), expect, rtol=1e-12, atol=1e-12)
    total = ej.ConstantLoad(1000.0) + step + sine
    np.testing.assert_allclose(total.power(1.0), 1000.0 + step.power(1.0) + sine.power(1.0))


def test_loads_vmap_over_parameters():
    amps = jnp.array([100.0, 200.0, 300.0])
    loads = jax.vmap(lambda a: ej.SigmoidStep(a, 1.0, 5.0))(amps)
    p = jax.vmap(lambda ld: ld.power(1.0))(loads)
    np.testing.assert_allclose(p, amps / 2)


@pytest.mark.parametrize(
    "make, name",
    [
        (lambda: ej.InverterRLC(R=-0.1), "InverterRLC.R"),
        (lambda: ej.InverterRLC(L=0.0), "InverterRLC.L"),
        (lambda: ej.InverterRLC(C=float("nan")), "InverterRLC.C"),
        (lambda: ej.SynchronousGenerator(J=-1.0), "SynchronousGenerator.J"),
        (lambda: ej.SynchronousGenerator(T_t=0.0), "SynchronousGenerator.T_t"),
        (lambda: ej.SynchronousGenerator(K_t=-5.0), "SynchronousGenerator.K_t"),
        (lambda: ej.FeedbackLinearization(K1=-1.0), "FeedbackLinearization.K1"),
        (lambda: ej.FeedbackLinearization(K2=0.0), "FeedbackLinearization.K2"),
        (lambda: ej.SlidingMode(M0=0.0), "SlidingMode.M0"),
        (lambda: ej.SlidingMode(M1=-2.0), "SlidingMode.M1"),
        (lambda: ej.TanhSwitch(0.0), "TanhSwitch.width"),
        (lambda: ej.Proportional(K_i=-5.0), "Proportional.K_i"),
        (lambda: ej.DroopGovernor(T_g=0.0), "DroopGovernor.T_g"),
        (lambda: ej.ConstantLoad(float("inf")), "ConstantLoad.power"),
        (lambda: ej.SigmoidStep(float("nan"), 1.0, 1.0), "SigmoidStep.amplitude"),
    ],
)
def test_bad_parameters_raise_with_name(make, name):
    with pytest.raises(ValueError, match=name.replace(".", r"\.")):
        make()


def test_wrong_shaped_state_raises():
    with pytest.raises(ValueError, match=r"x0 must have shape \(2,\)"):
        ej.simulate(
            ej.InverterRLC(), ej.ConstantLoad(1e3), ej.FeedbackLinearization(), jnp.ones(3), 1.0, y_ref=80.0
        )
    with pytest.raises(ValueError, match="x0 must be finite"):
        ej.simulate(
            ej.InverterRLC(), ej.ConstantLoad(1e3), ej.FeedbackLinearization(),
            jnp.array([1.0, jnp.nan]), 1.0, y_ref=80.0,
        )


def test_benchmark_on_wrong_plant_raises():
    with pytest.raises(TypeError, match="DroopGovernor is written for SynchronousGenerator"):
        ej.simulate(ej.InverterRLC(), ej.ConstantLoad(1e3), ej.DroopGovernor(), jnp.array([12.5, 80.0]), 1.0, y_ref=80.0)


def test_energy_control_does_not_depend_on_valve():
    """The generator's algebraic map assumes u_z and omega_dot do not depend on a1."""
    from energyjax._closed_loop import ClosedLoop

    loop = ClosedLoop(ej.SynchronousGenerator(), ej.ConstantLoad(1e3), ej.FeedbackLinearization(), ej.ConstantLoad(0.0), jnp.asarray(377.0))
    x = jnp.array([375.0, 1500.0])

    def uz(a):
        q = loop.control_quantities(0.3, x, a)
        return loop.controller.energy_control(q)

    assert float(jax.grad(uz)(2.0)) == 0.0


def test_capacitor_quantity_does_not_depend_on_input_rate():
    plant = ej.InverterRLC()
    x = jnp.array([12.0, 79.0])
    f = lambda ud: ej.lift(plant, x, 80.0, 1e3, 0.0, ud, 0.0, 0.0).Qdot_C  # noqa: E731
    assert float(jax.grad(f)(3.0)) == 0.0
