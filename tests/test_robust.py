"""Tuning over a spread of plants, and risk measures of a batch's costs."""

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest

import energyjax as ej
from energyjax import tuning as tn

COSTS = jnp.array([4.0, 1.0, 3.0, 2.0, jnp.nan])
OK = jnp.array([True, True, True, True, False])


def _measure(risk):
    return float(jnp.sum(jnp.where(OK, risk.weights(jnp.where(OK, COSTS, 0.0), OK) * COSTS, 0.0)))


def test_risk_measures_weigh_the_samples_that_did_not_fail():
    ok_costs = np.array([4.0, 1.0, 3.0, 2.0])
    assert _measure(tn.Mean()) == pytest.approx(ok_costs.mean())
    for q in (0.0, 0.25, 0.5, 0.9, 1.0):
        assert _measure(tn.Quantile(q)) == pytest.approx(np.quantile(ok_costs, q))
    assert _measure(tn.CVaR(0.0)) == pytest.approx(ok_costs.mean())
    assert _measure(tn.CVaR(0.5)) == pytest.approx(3.5)  # the worst half: 4 and 3
    assert _measure(tn.CVaR(0.6)) == pytest.approx((4 + 0.6 * 3) / 1.6)  # 1.6 samples' worth
    assert _measure(tn.CVaR(0.9)) == pytest.approx(4.0)
    for risk in (tn.Quantile(0.3), tn.CVaR(0.7)):
        w = np.asarray(risk.weights(jnp.where(OK, COSTS, 0.0), OK))
        assert w.min() >= 0 and w[4] == 0 and w.sum() == pytest.approx(1.0)
    for bad in (-0.1, 1.5, float("nan")):
        with pytest.raises(ValueError, match="Quantile.q must be in"):
            tn.Quantile(bad)
    with pytest.raises(ValueError, match=r"CVaR.alpha must be in \[0, 1\)"):
        tn.CVaR(1.0)


def test_a_batch_cost_under_a_risk_measure_weighs_costs_terms_and_gradients_alike():
    costs = jnp.array([1.0, 5.0, 2.0])
    terms = {"tracking": jnp.array([0.5, 4.0, 1.0]), "effort": jnp.array([0.5, 1.0, 1.0])}
    status = jnp.array([ej.Status.OK, ej.Status.OK, ej.Status.PORT_COLLAPSE])
    jac = jnp.array([[1.0, 0.0], [0.0, 1.0], [jnp.nan, jnp.nan]])
    worst = tn.BatchCost.from_samples(costs, terms, status, jac=jac, risk=tn.CVaR(0.5))
    assert float(worst.cost) == 5.0 and int(worst.n_failed) == 1
    np.testing.assert_array_equal(np.asarray(worst.grad), [0.0, 1.0])
    assert {k: float(v) for k, v in worst.terms.items()} == {"tracking": 4.0, "effort": 1.0}
    mean = tn.BatchCost.from_samples(costs, terms, status, jac=jac)
    same = tn.BatchCost.from_samples(costs, terms, status, jac=jac, risk=tn.Mean())
    assert float(mean.cost) == float(same.cost) == 3.0
    with pytest.raises(TypeError, match="TuningProblem.risk must be"):
        tn.make_problem(ej.InverterRLC(), ej.FeedbackLinearization(), horizon=1.0, y_ref=80.0,
                        band=0.1, nominal_load=1000.0, risk="cvar")


def test_plant_spread_draws_each_parameter_around_the_nominal_plant():
    plant = ej.InverterRLC()
    spread = tn.plant_spread(plant, 64, 0.1, seed=3)
    for k in type(plant).parameter_units:
        v = np.asarray(getattr(spread, k)) / float(getattr(plant, k))
        assert v.shape == (64,) and 0.9 <= v.min() and v.max() <= 1.1 and v.std() > 0.03
    only_r = tn.plant_spread(plant, 8, {"R": 0.2}, seed=3)
    assert np.all(np.asarray(only_r.L) == float(plant.L))
    # one parameter's spread does not move another's draw
    np.testing.assert_array_equal(np.asarray(only_r.R),
                                  np.asarray(tn.plant_spread(plant, 8, {"R": 0.2, "C": 0.1},
                                                             seed=3).R))
    with pytest.raises(ValueError, match="has no parameter"):
        tn.plant_spread(plant, 4, {"Q": 0.1}, seed=0)
    with pytest.raises(ValueError, match=r"spread of R must be in \[0, 1\)"):
        tn.plant_spread(plant, 4, {"R": 1.0}, seed=0)
    prof = tn.sample_profiles(plant, tn.LoadFamily.constant(), tn.InitialStates(output=(79.0, 80.0)),
                              8, 0)
    with pytest.raises(ValueError, match=r"needs the shape \(8,\)"):
        prof.with_plants(spread)


@pytest.mark.slow
def test_profiles_on_a_spread_of_plants_run_each_on_its_own_plant_with_the_nominal_model():
    plant = ej.InverterRLC()
    problem = tn.make_problem(plant, ej.FeedbackLinearization(10.0, 10.0), horizon=1.0,
                              y_ref=80.0, band=0.1, nominal_load=1000.0, rtol=1e-9, atol=1e-9)
    prof = tn.sample_profiles(plant, tn.LoadFamily.constant(base=(800.0, 1200.0)),
                              tn.InitialStates(output=(79.0, 80.0)), 4, 0)
    theta = problem.gain_map.to_theta(problem.gains())
    nominal = tn.batch_cost(problem, theta, prof)
    # no spread: each profile's own plant is the model, and the costs are the nominal ones
    same = tn.batch_cost(problem, theta, prof.with_plants(tn.plant_spread(plant, 4, 0.0, 1)))
    np.testing.assert_allclose(np.asarray(same.costs), np.asarray(nominal.costs), rtol=1e-9)
    spread = prof.with_plants(tn.plant_spread(plant, 4, 0.1, seed=1))
    assert "plant.R" in spread.params
    off = tn.batch_cost(problem, theta, spread)
    assert int(off.n_failed) == 0
    assert not np.allclose(np.asarray(off.costs), np.asarray(nominal.costs), rtol=1e-3)
    worst = tn.batch_cost(dataclasses.replace(problem, risk=tn.CVaR(0.75)), theta, spread)
    assert float(worst.cost) == pytest.approx(float(np.max(np.asarray(off.costs))), rel=1e-12)
    with pytest.raises(ValueError, match="cannot also tune the plant"):
        tn.batch_cost(tn.make_problem(plant, ej.FeedbackLinearization(10.0, 10.0), horizon=1.0,
                                      y_ref=80.0, band=0.1, nominal_load=1000.0,
                                      params=("K1", "plant.C")),
                      jnp.zeros(2), spread)
