"""The settling specification: its rule, its `band_excess` quadrature and cost term."""

import jax.numpy as jnp
import numpy as np
import pytest

import energyjax as ej
from energyjax import tuning as tn

PLANT = ej.InverterRLC()
V, P = 80.0, 1000.0
X0 = PLANT.equilibrium(V, P) * jnp.array([1.0, 0.99])
U0 = PLANT.steady_input(V, P)
SPEC = ej.Specification(0.1, 0.5)


@pytest.fixture(scope="module")
def slow():
    """The paper's gains from 0.8 V below: the output leaves the band late."""
    ts = jnp.linspace(0.0, 2.0, 4001)
    return ej.simulate(PLANT, ej.ConstantLoad(P), ej.FeedbackLinearization(10.0, 10.0), X0,
                       2.0, y_ref=V, u0=U0, ts=ts, specification=SPEC, quadratures=True)


def test_band_excess_integrates_the_miss_after_the_settling_time(slow):
    e = np.asarray(slow.y - slow.y_ref)
    t = np.asarray(slow.ts)
    late = t >= 0.5  # 0.5 s is on the grid
    f = np.maximum(np.abs(e[late]) - 0.1, 0.0) ** 2
    trapezoid = float(np.sum(0.5 * (f[1:] + f[:-1]) * np.diff(t[late])))
    assert trapezoid > 1e-3
    # the solve steps to 0.5 s, where the integrand switches on
    np.testing.assert_allclose(float(slow.quadratures["band_excess"][-1]), trapezoid,
                               rtol=1e-5)
    assert ej.quantity_units(PLANT)["band_excess"] == "V^2 s"


def test_the_rule_is_the_monte_carlo_reports(slow):
    m = ej.metrics(slow, 0.1)
    assert bool(SPEC.met(slow)) == (m["settling_time"] <= 0.5
                                    and m["steady_state_error"] <= 0.1)
    assert not bool(SPEC.met(slow))
    assert bool(ej.Specification(1.0, 0.5).met(slow))  # 0.8 V is inside ±1 V
    within = ej.Specification(0.1, 1.0)  # (9 949, 3 244) settles in 0.68 s
    ok = ej.simulate(PLANT, ej.ConstantLoad(P), ej.FeedbackLinearization(9949.0, 3244.0), X0,
                     2.0, y_ref=V, u0=U0, ts=jnp.linspace(0.0, 2.0, 401), specification=within, quadratures=True)
    assert bool(within.met(ok)) and float(ok.quadratures["band_excess"][-1]) == 0.0


def test_the_cost_prices_the_miss_where_asked():
    kw = dict(horizon=0.2, y_ref=V, band=0.1, nominal_load=P)
    law = ej.FeedbackLinearization(10.0, 10.0)
    weights = tn.CostWeights(band_excess=100.0)
    problem = tn.make_problem(PLANT, law, weights=weights,
                              specification=ej.Specification(0.1, 0.05), **kw)
    family = tn.LoadFamily.constant(base=(990.0, 1010.0))
    initial = tn.InitialStates(output=(79.0, 79.2), consistent=True)
    profile = tn.sample_profiles(PLANT, family, initial, 1, seed=0)[0]
    theta = problem.gain_map.to_theta(jnp.array([10.0, 10.0]))
    cost, terms, status = tn.sample_cost(problem, theta, profile)
    assert int(status) == ej.Status.OK and float(terms["band_excess"]) > 0
    plain = tn.make_problem(PLANT, law, **kw)
    cost0, terms0, _ = tn.sample_cost(plain, theta, profile)
    assert float(terms0["band_excess"]) == 0.0
    np.testing.assert_allclose(float(cost - cost0), 100.0 * float(terms["band_excess"]),
                               rtol=1e-6)
    with pytest.raises(ValueError, match="give TuningProblem.specification"):
        tn.make_problem(PLANT, law, weights=weights, **kw)


def test_bad_specifications_are_refused():
    with pytest.raises(ValueError, match=r"Specification.band \(units of y\) must be"):
        ej.Specification(0.0, 3.0)
    with pytest.raises(ValueError, match=r"Specification.settling_time \(s\) must be"):
        ej.Specification(0.1, -1.0)
    with pytest.raises(TypeError, match="specification must be energyjax.Specification"):
        ej.simulate(PLANT, ej.ConstantLoad(P), ej.FeedbackLinearization(), X0, 0.1, y_ref=V,
                    specification=(0.1, 3.0))
