"""Integral action around the energy laws: what it corrects, its anti-windup, its tuning."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import energyjax as ej
from energyjax import tuning as tn

MODEL = ej.InverterRLC()
V, P = 80.0, 1000.0
X0 = MODEL.equilibrium(V, P) * jnp.array([1.0, 0.99])
U0 = MODEL.steady_input(V, P)
#: gains `energyjax tune` finds on the model (high enough that a 10 % error in R only
#: moves the steady state)
FAST = ej.FeedbackLinearization(9949.0, 3244.0)
TS = jnp.array([0.0, 1.0, 5.0])


@pytest.fixture(scope="module")
def run():
    @jax.jit
    def solve(plant, controller):
        return ej.simulate(plant, ej.ConstantLoad(P), controller, X0, 5.0, y_ref=V, u0=U0,
                           ts=TS, model=MODEL)

    return solve


def test_integral_action_removes_the_offset_of_a_wrong_model(run):
    for f in (0.9, 1.1):  # the plant's R 10 % off the model's
        plant = ej.InverterRLC(R=MODEL.R * f, L=MODEL.L, C=MODEL.C)
        bare = run(plant, FAST)
        held = run(plant, ej.IntegralAction(FAST, 1.0))
        assert int(bare.status) == int(held.status) == ej.Status.OK
        off = float(bare.y[-1]) - V
        assert 2.0 < abs(off) < 3.0 and np.sign(off) == -np.sign(f - 1)  # settled off
        assert abs(float(held.y[-1]) - V) < 0.05  # moved back by the integral
        # the integral is the controller's last state: ∫(y_ref - y) dt, of the offset's sign
        assert np.sign(float(held.c[-1, -1])) == -np.sign(off)


def test_a_zero_integral_gain_is_the_wrapped_law(run):
    plant = ej.InverterRLC(R=MODEL.R * 1.1, L=MODEL.L, C=MODEL.C)
    bare, zero = run(plant, FAST), run(plant, ej.IntegralAction(FAST, 0.0))
    np.testing.assert_allclose(np.asarray(zero.x), np.asarray(bare.x), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(zero.c[:, :-1]), np.asarray(bare.c), rtol=1e-6)
    assert float(jnp.max(jnp.abs(zero.c[:, -1]))) > 0  # the integral still runs


def _rate(limits, u):
    """The integral's rate `c_dot[-1]` with the RLC's commanded voltage `u`."""
    law = ej.IntegralAction(FAST, 2.0)
    loop = ej.ClosedLoop(MODEL, ej.ConstantLoad(P), law, ej.ConstantLoad(0.0),
                         jnp.asarray(V), limits=limits)
    c = jnp.array([u, 0.0])
    return float(law.input_and_rate(0.0, X0, c, loop)[1][-1])


def test_the_integral_holds_while_the_input_saturates():
    err = V - float(X0[1])
    assert _rate(None, 300.0) == pytest.approx(err)
    exact = ej.Limits(u_min=0.0, u_max=200.0)
    assert _rate(exact, 150.0) == pytest.approx(err)
    assert _rate(exact, 250.0) == 0.0
    smooth = exact.smooth(5.0)
    assert 0.0 < _rate(smooth, 200.0) < err and _rate(smooth, 300.0) == pytest.approx(0, abs=1e-6)


def test_integral_action_is_tuned_with_its_law_and_refuses_bad_input():
    ctrl = ej.IntegralAction(ej.FeedbackLinearization(), 0.5)
    problem = tn.make_problem(MODEL, ctrl, horizon=0.5, y_ref=V, band=0.1, nominal_load=P)
    assert problem.gain_names == ("law.K1", "law.K2", "KI")
    np.testing.assert_array_equal(np.asarray(problem.gains()), [10.0, 10.0, 0.5])
    moved = problem.controller_with(jnp.array([20.0, 30.0, 2.0]))
    assert (float(moved.law.K1), float(moved.law.K2), float(moved.KI)) == (20.0, 30.0, 2.0)
    with pytest.raises(ValueError, match=r"IntegralAction.KI \(integral gain, 1/s\)"):
        ej.IntegralAction(ej.FeedbackLinearization(), -1.0)
    with pytest.raises(TypeError, match="IntegralAction.law must be"):
        ej.IntegralAction(ej.Proportional(), 1.0)
    with pytest.raises(NotImplementedError, match="exact-sign SMC"):
        ej.IntegralAction(ej.SlidingMode(), 1.0)
