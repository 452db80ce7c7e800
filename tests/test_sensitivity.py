"""`ej.ForwardSensitivity`: sensitivities integrated with the state in the Rosenbrock
steps give the derivative `diffrax.ForwardMode` gives (both the derivative of the
discrete solution at the steps taken), with the same trajectory, and refuse the solves
they cannot take. The tuning gradient runs in this mode by default, so tests/test_tuning.py
checks it against central differences and its failed samples' masking."""


import diffrax as dfx
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import energyjax as ej
from energyjax import tuning as tn

PLANT = ej.InverterRLC()
X0 = jnp.array([12.0, 79.0])


def _final(adjoint, K, x0, *, solver=None, interactions=True):
    """The final state and quadratures of a short FBLC run (gains `K`, start `x0`)."""
    sol = ej.simulate(PLANT, ej.SumLoad((ej.ConstantLoad(800.0), ej.SigmoidStep(400.0, 0.01, 2000.0))), ej.FeedbackLinearization(*K),
                      x0, 0.03, y_ref=80.0, ts=jnp.array([0.0, 0.015, 0.03]),
                      adjoint=adjoint, solver=solver, interactions=interactions,
                      stepsize_controller=ej.default_stepsize_controller(1e-10, 1e-10), quadratures=True)
    out = jnp.concatenate([sol.x[-1], jnp.stack(list(sol.quadratures.values()))[:, -1],
                           sol.x[1]])
    return out, sol


def test_sensitivities_give_forward_modes_jacobian_and_the_same_trajectory():
    """Rodas4 (the step is the tableau's, written once for every Rosenbrock method)."""
    solver = ej.Rodas4(passive=("q", "z"))
    K = jnp.array([800.0, 40.0])

    def jac(adjoint):
        f = eqx.filter_jit(lambda K, x0: _final(adjoint, K, x0, solver=solver)[0])
        return f(K, X0), jax.jit(jax.jacfwd(f, argnums=(0, 1)))(K, X0)

    (v_ad, (dK_ad, dx_ad)), (v_s, (dK_s, dx_s)) = jac(dfx.ForwardMode()), jac(
        ej.ForwardSensitivity())
    np.testing.assert_allclose(v_s, v_ad, rtol=1e-12)
    for a, b in ((dK_s, dK_ad), (dx_s, dx_ad)):
        scale = np.max(np.abs(np.asarray(b)), axis=-1, keepdims=True)
        np.testing.assert_allclose(a / scale, b / scale, atol=1e-9)
    assert np.all(np.abs(np.asarray(dK_s)[:2]) > 0)  # the gains do move the final state
    # the same solve: the trajectory is the value-only solve's, step for step
    sol = _final(ej.ForwardSensitivity(), K, X0, solver=solver)[1]
    ref = _final(None, K, X0, solver=solver)[1]
    assert int(sol.num_steps) == int(ref.num_steps)
    np.testing.assert_allclose(sol.x, ref.x, rtol=1e-12)


def test_solves_it_cannot_take_are_refused_with_the_reason():
    args = (PLANT, ej.ConstantLoad(1000.0))
    kw = dict(y_ref=80.0, n_save=3, adjoint=ej.ForwardSensitivity())
    with pytest.raises(TypeError, match="Rosenbrock solver"):
        ej.simulate(*args, ej.FeedbackLinearization(10.0, 10.0), X0, 0.01,
                    solver=dfx.Kvaerno5(), **kw)
    with pytest.raises(TypeError, match="exact-sign SMC"):
        ej.simulate(*args, ej.SlidingMode(5.4, 2.9, ej.ExactSign()), X0, 0.01, **kw)
    with pytest.raises(TypeError, match="exact sampled loop"):
        ej.simulate(*args, ej.FeedbackLinearization(10.0, 10.0), X0, 0.001,
                    digital=ej.Digital(period=1e-4, exact=True), **kw)
    with pytest.raises(TypeError, match="not to diffrax.diffeqsolve"):
        dfx.diffeqsolve(dfx.ODETerm(lambda t, y, a: -y), dfx.Tsit5(), 0.0, 1.0, 0.1,
                        jnp.ones(1), adjoint=ej.ForwardSensitivity())


def test_a_tuning_problem_refuses_a_sensitivity_gradient_its_solve_cannot_take():
    kw = dict(horizon=0.3, y_ref=80.0, band=0.1, nominal_load=1000.0)
    fblc = ej.FeedbackLinearization(10.0, 10.0)
    with pytest.raises(ValueError, match="gradient='sensitivity' cannot.*Kvaerno5"):
        tn.make_problem(PLANT, fblc, solver=dfx.Kvaerno5(), gradient="sensitivity", **kw)
    # the default picks what the solve can take
    assert tn.make_problem(PLANT, fblc, **kw).gradient_mode == "sensitivity"
    assert tn.make_problem(PLANT, fblc, solver=dfx.Kvaerno5(), **kw).gradient_mode == "forward"
    assert tn.make_problem(PLANT, ej.SlidingMode(5.4, 2.9, ej.ExactSign()),
                           **kw).gradient_mode == "forward"
    # above SENSITIVITY_MAX_PARAMETERS (5) parameters, reverse mode
    six = ej.IntegralAction(fblc, 1.0)
    names = ("law.K1", "law.K2", "KI", "plant.R", "plant.L", "plant.C")
    assert tn.SENSITIVITY_MAX_PARAMETERS == 5
    assert tn.make_problem(PLANT, six, params=names, **kw).gradient_mode == "reverse"
    assert tn.make_problem(PLANT, six, params=names[:5], **kw).gradient_mode == "sensitivity"
    src = ej.Source(PLANT, v_ref=80.0, controller=fblc)
    net = ej.Network(("a", "b"), {"a": src}, {"b": 2.2e-3}, [ej.Line("a", "b", 0.1, 2e-6)],
                     {"a": ej.ConstantLoad(400.0), "b": ej.ConstantLoad(600.0)})
    with pytest.raises(ValueError, match="gradient='sensitivity'.*Kvaerno5"):
        tn.NetworkTuningProblem(net, gradient="sensitivity", solver=dfx.Kvaerno5())
    with pytest.raises(ValueError, match="gradient='sensitivity'.*dense Rosenbrock"):
        tn.NetworkTuningProblem(net, gradient="sensitivity", solver=net.sparse_solver())
    with pytest.raises(TypeError, match="adjoint=ForwardSensitivity.*Tsit5"):
        ej.simulate(net, net.initial_state(), 0.001, adjoint=ej.ForwardSensitivity(),
                    solver=dfx.Tsit5())


def test_directions_outside_a_batch_of_samples_take_the_batched_path():
    """`jax.jacfwd` around a `vmap` over samples: the solve's state is batched there,
    so the directions are batched with it (no sharing); the same Jacobians as with the
    samples outside."""
    x0s = jnp.array([[12.0, 79.0], [12.5, 79.5]])
    K = jnp.array([800.0, 40.0])

    def final(K, x0):
        sol = ej.simulate(PLANT, ej.ConstantLoad(1000.0), ej.FeedbackLinearization(*K), x0,
                          0.01, y_ref=80.0, ts=jnp.array([0.0, 0.01]), interactions=False,
                          adjoint=ej.ForwardSensitivity())
        return sol.x[-1]

    outside = jax.jit(jax.jacfwd(lambda K: jax.vmap(lambda x0: final(K, x0))(x0s)))(K)
    inside = jax.jit(jax.vmap(lambda x0: jax.jacfwd(lambda K: final(K, x0))(K)))(x0s)
    np.testing.assert_allclose(outside, inside, rtol=1e-12, atol=1e-18)
    assert np.all(np.abs(np.asarray(inside)) > 0)
