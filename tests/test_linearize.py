"""The closed loop's linearisation: FBLC's designed energy modes and the RLC's zero
dynamics to round-off, Jacobians against central finite differences of an independently
assembled vector field, python-control's poles and DC gains against hand formulas, and
the errors for bad input."""

import sys

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest

import energyjax as ej

K1, K2 = 10.0, 10.0  # the paper's FBLC gains
P, V = 1000.0, 80.0  # RLC: 1 kW at 80 V
RLC = ej.InverterRLC()
GEN = ej.SynchronousGenerator()
DESIGNED = np.sort(np.roots([1.0, K2, K1]).real)  # -8.873, -1.127 1/s


def rlc_zero_dynamics(v):
    """The RLC's FBLC zero dynamics at the equilibrium (P/v, v): on E = E^ref, p = 0,
    i = sqrt((2 E^ref - C v^2)/L), so dv/dt = (i - P/v)/C linearises to
    lambda = -v/(L i) + P/(C v^2) = -v^2/(L P) + P/(C v^2)."""
    L, C = float(RLC.L), float(RLC.C)
    return -(v**2) / (L * P) + P / (C * v**2)


@pytest.fixture(scope="module")
def rlc_fblc():
    return ej.linearize(RLC, ej.ConstantLoad(P), ej.FeedbackLinearization(K1, K2), y_ref=V)


@pytest.fixture(scope="module")
def droop():
    """The droop governor settles off y_ref: Newton moves the point to its equilibrium."""
    return ej.linearize(GEN, ej.ConstantLoad(P), ej.DroopGovernor(0.2, 0.2), y_ref=377.0,
                        root_finder=optx.Newton(1e-12, 1e-12))


def test_rlc_fblc_has_the_designed_energy_modes_and_the_fast_zero_dynamics(rlc_fblc):
    lin = rlc_fblc
    assert lin.state_names == ("i1", "v1", "u1")
    assert lin.input_names == ("m", "P_load") and lin.output_names == ("v1", "u1")
    np.testing.assert_allclose(lin.x_op, [P / V, V, V + float(RLC.R) * P / V], rtol=1e-15)
    np.testing.assert_allclose(lin.y_op, [V, V + float(RLC.R) * P / V], rtol=1e-15)
    np.testing.assert_allclose(lin.u_op, [0.0, P])
    np.testing.assert_allclose(lin.xdot_op, 0.0, atol=1e-9)  # an equilibrium
    eig = np.asarray(lin.eigenvalues)
    np.testing.assert_allclose(eig.imag, 0.0, atol=1e-9)
    eig = np.sort(eig.real)
    assert abs(eig[0] - rlc_zero_dynamics(V)) < 1e-10 * abs(rlc_zero_dynamics(V))  # -5691.3
    np.testing.assert_allclose(eig[1:], DESIGNED, rtol=1e-10)
    assert bool(lin.is_stable)
    # y = v1 and u = u1 are states: C picks them, and nothing passes through
    np.testing.assert_array_equal(lin.C, [[0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    np.testing.assert_array_equal(lin.D, 0.0)


def test_a_batch_over_gains_moves_the_designed_modes_and_not_the_zero_dynamics(rlc_fblc):
    """vmap over K1: each model has the roots of s^2 + K2 s + K1 (complex at K1 = 30)
    and the same zero dynamics, which the gains do not reach; the batch's member at the
    paper's gains equals the unbatched model."""
    K1s = jnp.array([4.0, 10.0, 30.0])
    batch = jax.vmap(lambda k: ej.linearize(RLC, ej.ConstantLoad(P),
                                            ej.FeedbackLinearization(k, K2), y_ref=V))(K1s)
    assert batch.A.shape == (3, 3, 3) and batch.state_names == ("i1", "v1", "u1")
    np.testing.assert_array_equal(batch.is_stable, [True, True, True])
    np.testing.assert_allclose(batch.A[1], rlc_fblc.A, rtol=1e-14, atol=0)
    for k, eig in zip(np.asarray(K1s), np.asarray(batch.eigenvalues)):
        fast = eig[np.argmin(eig.real)]
        np.testing.assert_allclose(fast, rlc_zero_dynamics(V), rtol=1e-10)
        slow = np.sort_complex(eig[np.abs(eig) < 100])
        np.testing.assert_allclose(slow, np.sort_complex(np.roots([1.0, K2, k])),
                                   rtol=1e-9)


def test_fblc_at_the_low_voltage_equilibrium_is_unstable_through_its_zero_dynamics():
    """E = E^ref has a second root, v* = sqrt(L/C) P/V = 5.07 V (i = 197 A). FBLC holds
    the energy there with the same designed modes, but the constant-power load makes the
    zero dynamics unstable: +5691.3 1/s, the mirror of the high-voltage mode."""
    v = np.sqrt(float(RLC.L) / float(RLC.C)) * P / V
    x = jnp.array([P / v, v])
    lin = ej.linearize(RLC, ej.ConstantLoad(P), ej.FeedbackLinearization(K1, K2), x,
                       y_ref=V, u0=RLC.steady_input(v, P))
    np.testing.assert_allclose(lin.xdot_op, 0.0, atol=1e-8)
    eig = np.sort(np.asarray(lin.eigenvalues).real)
    np.testing.assert_allclose(eig[:2], DESIGNED, rtol=1e-8)
    np.testing.assert_allclose(eig[2], rlc_zero_dynamics(v), rtol=1e-10)
    np.testing.assert_allclose(eig[2], -rlc_zero_dynamics(V), rtol=1e-10)
    assert not bool(lin.is_stable)


def _hand_loop(plant, controller, y_ref, n_x):
    """(w, v) -> (w_dot, (y, u)) assembled from the plant's vector field and the
    controller, as a reader would write it (not through `ClosedLoop.vector_field`)."""

    def f(w, v):
        loop = ej.ClosedLoop(plant, ej.ConstantLoad(P + v[1]), controller,
                             ej.ConstantLoad(v[0]), jnp.asarray(y_ref))
        x, c = w[:n_x], w[n_x:]
        u, c_dot = controller.input_and_rate(0.0, x, c, loop)
        w_dot = jnp.concatenate([plant.vector_field(x, u, P + v[1], v[0]), c_dot])
        return w_dot, jnp.stack([plant.output(x), u])

    return jax.jit(f)


def _central_differences(f, w, v):
    def jac(g, z):
        cols = []
        for j in range(z.shape[0]):
            h = 1e-5 * max(1.0, abs(float(z[j])))
            dz = jnp.zeros_like(z).at[j].set(h)
            cols.append([(a - b) / (2 * h) for a, b in zip(g(z + dz), g(z - dz))])
        return [np.stack([col[k] for col in cols], axis=-1) for k in range(2)]

    (A, C) = jac(lambda z: f(z, v), w)
    (B, D) = jac(lambda z: f(w, z), v)
    return A, B, C, D


@pytest.mark.parametrize("case", ["rlc", "generator"])
def test_jacobians_match_central_finite_differences(case, rlc_fblc):
    """A, B, C, D against central differences (steps 1e-5 relative) of the loop written
    out by hand. On the generator the valve law is algebraic: D is not zero."""
    if case == "rlc":
        lin, plant, y_ref = rlc_fblc, RLC, V
    else:
        plant, y_ref = GEN, 377.0
        lin = ej.linearize(plant, ej.ConstantLoad(P), ej.FeedbackLinearization(K1, K2),
                           y_ref=y_ref)
    f = _hand_loop(plant, ej.FeedbackLinearization(K1, K2), y_ref, len(plant.state_names))
    fd = _central_differences(f, lin.x_op, jnp.zeros(2))
    for name, ad, num in zip("ABCD", (lin.A, lin.B, lin.C, lin.D), fd):
        scale = max(1.0, float(np.max(np.abs(num))))
        np.testing.assert_allclose(ad, num, rtol=1e-6, atol=1e-7 * scale, err_msg=name)
    if case == "generator":
        assert float(np.max(np.abs(lin.D))) > 1e-3  # the valve feeds the load through
        # FBLC on the rotor: (e, e_dot) is a change of coordinates of (omega, Pm), so
        # its modes are exactly the designed ones, no zero dynamics
        np.testing.assert_allclose(np.sort(lin.eigenvalues.real), DESIGNED, rtol=1e-10)
        np.testing.assert_allclose(lin.eigenvalues.imag, 0.0, atol=1e-12)
        assert lin.state_names == ("omega1", "Pm1") and bool(lin.is_stable)


def test_generator_under_droop_is_stable_at_its_equilibrium(droop):
    """The droop equilibrium: a = -(omega - y_ref)/r, P_m = K_t a = P + D omega^2; the
    loop's modes (third order: swing, turbine, governor) all decay."""
    r, K_t, D = 0.2, float(GEN.K_t), float(GEN.D)
    w, Pm, a = np.asarray(droop.x_op)
    np.testing.assert_allclose(droop.xdot_op, 0.0, atol=1e-9)
    np.testing.assert_allclose(a, -(w - 377.0) / r, rtol=1e-12)
    np.testing.assert_allclose(Pm, P + D * w**2, rtol=1e-12)
    np.testing.assert_allclose(Pm, K_t * a, rtol=1e-12)
    assert droop.state_names == ("omega1", "Pm1", "a1")
    assert droop.output_names == ("omega1", "a1")
    assert bool(droop.is_stable)
    assert float(np.max(np.asarray(droop.eigenvalues).real)) < -0.5  # about -0.678
    # without the root find the point is the plant's rest state, not the governor's
    off = ej.linearize(GEN, ej.ConstantLoad(P), ej.DroopGovernor(0.2, 0.2), y_ref=377.0)
    assert abs(float(off.xdot_op[2])) > 1.0


def test_statespace_poles_and_dc_gains(rlc_fblc, droop):
    """python-control's poles are the eigenvalues; its DC gains from the load are the
    derivatives of the steady state: RLC under FBLC, y = V exactly at every load (0) and
    u = V + R P/V (R/V = 1.25e-3 V/W); droop, d omega/dP = -1/(K_t/r + 2 D omega)."""
    control = pytest.importorskip("control")
    sys_rlc = rlc_fblc.to_statespace()
    assert isinstance(sys_rlc, control.StateSpace)
    assert sys_rlc.state_labels == ["i1", "v1", "u1"]
    assert sys_rlc.input_labels == ["m", "P_load"]
    assert sys_rlc.output_labels == ["v1", "u1"]
    eig = np.sort_complex(np.asarray(rlc_fblc.eigenvalues))
    np.testing.assert_allclose(np.sort_complex(sys_rlc.poles()), eig, rtol=1e-12)
    gain = sys_rlc.dcgain()
    R = float(RLC.R)
    # to round-off in A (entries up to 5.6e3 that cancel): 1.4e-13 and 1.1e-10 measured
    assert abs(gain[0, 1]) < 1e-8 * R / V
    np.testing.assert_allclose(gain[1, 1], R / V, rtol=1e-8)

    r, K_t, D = 0.2, float(GEN.K_t), float(GEN.D)
    w = float(droop.x_op[0])
    dw_dP = -1.0 / (K_t / r + 2 * D * w)  # -1.997e-4 rad/s per W
    gain = droop.to_statespace().dcgain()
    np.testing.assert_allclose(gain[:, 1], [dw_dP, -dw_dP / r], rtol=1e-10)
    np.testing.assert_allclose(gain[:, 0], -gain[:, 1], rtol=1e-10)  # m: shaft power


def test_is_stable_and_batching_of_the_model(rlc_fblc):
    A = jnp.stack([jnp.diag(jnp.array([-1.0, -2.0])),
                   jnp.array([[0.0, 1.0], [-1.0, 1e-3]])])
    batch = ej.LinearModel(A=A, B=jnp.zeros((2, 2, 1)), C=jnp.zeros((2, 1, 2)),
                           D=jnp.zeros((2, 1, 1)), x_op=jnp.zeros((2, 2)),
                           u_op=jnp.zeros((2, 1)), y_op=jnp.zeros((2, 1)),
                           xdot_op=jnp.zeros((2, 2)), state_names=("a", "b"),
                           input_names=("w",), output_names=("z",))
    np.testing.assert_array_equal(batch.is_stable, [True, False])  # 1e-3 > 0: unstable
    with pytest.raises(ValueError, match="got a batch"):
        batch.to_statespace()
    with pytest.raises(ValueError, match=r"LinearModel.B must end in shape \(3, 2\)"):
        ej.LinearModel(A=rlc_fblc.A, B=rlc_fblc.B[:, :1], C=rlc_fblc.C, D=rlc_fblc.D,
                       x_op=rlc_fblc.x_op, u_op=rlc_fblc.u_op, y_op=rlc_fblc.y_op,
                       xdot_op=rlc_fblc.xdot_op, state_names=rlc_fblc.state_names,
                       input_names=rlc_fblc.input_names, output_names=rlc_fblc.output_names)


def test_to_statespace_without_python_control(rlc_fblc, monkeypatch):
    monkeypatch.setitem(sys.modules, "control", None)  # `import control` raises
    with pytest.raises(ImportError, match=r"pip install energyjax\[control\]"):
        rlc_fblc.to_statespace()


def test_bad_input_raises_a_clear_error():
    fblc, load = ej.FeedbackLinearization(K1, K2), ej.ConstantLoad(P)
    with pytest.raises(ValueError, match=r"x must have shape \(2,\) = \('i1', 'v1'\)"):
        ej.linearize(RLC, load, fblc, jnp.array([12.5, 80.0, 81.25]), y_ref=V)
    with pytest.raises(ValueError, match="x must be finite"):
        ej.linearize(RLC, load, fblc, jnp.array([jnp.nan, 80.0]), y_ref=V)
    with pytest.raises(TypeError, match="DroopGovernor is written for SynchronousGen"):
        ej.linearize(RLC, load, ej.DroopGovernor(), y_ref=V)
    with pytest.raises(TypeError, match="Proportional is written for InverterRLC"):
        ej.linearize(GEN, load, ej.Proportional(), y_ref=377.0)
    with pytest.raises(TypeError, match="load must be an AbstractLoad"):
        ej.linearize(RLC, 1000.0, fblc, y_ref=V)
    with pytest.raises(TypeError, match="exogenous must be an AbstractLoad"):
        ej.linearize(RLC, load, fblc, y_ref=V, exogenous=0.0)
    with pytest.raises(TypeError, match="y_ref must be a real scalar"):
        ej.linearize(RLC, load, fblc, y_ref=jnp.array([80.0, 80.0]))
    with pytest.raises(TypeError, match=r"plant parameter InverterRLC.R must be a scalar"):
        ej.linearize(ej.InverterRLC(R=jnp.array([0.1, 0.2])), load, fblc, y_ref=V)
    with pytest.raises(TypeError, match="root_finder must be an optimistix root finder"):
        ej.linearize(RLC, load, fblc, y_ref=V, root_finder="newton")
