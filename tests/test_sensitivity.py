"""`ej.ForwardSensitivity`: sensitivities integrated with the state in the Rosenbrock
steps give the derivative `diffrax.ForwardMode` gives (both the derivative of the
discrete solution at the steps taken), with the same trajectory, and refuse the solves
they cannot take."""

import dataclasses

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
                      stepsize_controller=ej.default_stepsize_controller(1e-10, 1e-10))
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


def test_sensitivities_match_central_differences():
    """To 1e-4: the differences re-adapt the steps, the sensitivities differentiate the
    solution at the steps taken (the input's wear integral, whose integrand peaks in the
    start's fast transient, is the furthest apart: 5e-5 seen)."""
    K = jnp.array([800.0, 40.0])
    f = eqx.filter_jit(lambda K: _final(ej.ForwardSensitivity(), K, X0)[0])
    J = np.asarray(jax.jacfwd(f)(K))
    for j, h in ((0, 1e-3), (1, 1e-4)):
        e = jnp.zeros(2).at[j].set(h)
        fd = (np.asarray(f(K + e)) - np.asarray(f(K - e))) / (2 * h)
        np.testing.assert_allclose(J[:, j], fd, rtol=1e-4, atol=1e-6 * np.max(np.abs(fd)))


def test_the_tuning_gradient_in_sensitivity_mode_is_forward_modes():
    problem = tn.make_problem(PLANT, ej.FeedbackLinearization(10.0, 10.0), horizon=0.3,
                              y_ref=80.0, band=0.1, nominal_load=1000.0, rtol=1e-10,
                              atol=1e-10, params=("K1", "K2", "plant.C"))
    profiles = tn.sample_profiles(PLANT, tn.LoadFamily.constant(base=(700.0, 1300.0)),
                                  tn.InitialStates(output=(78.5, 79.5), consistent=False,
                                                   spread=0.01), 2, 0)
    # the second profile made unstable (3 kW at 12.8 A, 79 V: the voltage collapses):
    # masked in both, never poisoning the batch
    bad = eqx.tree_at(lambda p: p.load.terms[0].power0, profiles,
                      profiles.load.terms[0].power0.at[1].set(3000.0))
    bad = eqx.tree_at(lambda p: p.x0, bad, bad.x0.at[1].set(jnp.array([12.8, 79.0])))
    bad = eqx.tree_at(lambda p: p.u0, bad, bad.u0.at[1].set(79.0))
    theta = problem.gain_map.to_theta(problem.gains())
    out = {m: tn.batch_value_and_grad(dataclasses.replace(problem, gradient=m), theta, bad)
           for m in ("forward", "sensitivity")}
    assert [bool(f) for f in out["sensitivity"].failed] == [False, True]
    assert [bool(f) for f in out["forward"].failed] == [False, True]
    np.testing.assert_allclose(out["sensitivity"].cost, out["forward"].cost, rtol=1e-12)
    np.testing.assert_allclose(out["sensitivity"].grad, out["forward"].grad, rtol=1e-9)
    assert np.all(np.isfinite(np.asarray(out["sensitivity"].grad)))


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
    src = ej.Source(PLANT, v_ref=80.0, controller=fblc)
    net = ej.Network(("a", "b"), {"a": src}, {"b": 2.2e-3}, [ej.Line("a", "b", 0.1, 2e-6)],
                     {"a": ej.ConstantLoad(400.0), "b": ej.ConstantLoad(600.0)})
    with pytest.raises(ValueError, match=r"one of \('forward', 'reverse'\)"):
        tn.NetworkTuningProblem(net, gradient="sensitivity")
    with pytest.raises(TypeError, match="a network's solve"):
        ej.simulate(net, net.initial_state(), 0.001, adjoint=ej.ForwardSensitivity())
