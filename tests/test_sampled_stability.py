"""The tuning's guard on the exact sampled loop's modes (`tuning.SampledStability`)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import energyjax as ej
from energyjax import tuning as tn

PLANT = ej.InverterRLC()
V = 80.0
# the explicit update of the law's state, whose fast mode the guard is tested on
DIGITAL = ej.Digital(1e-4, pade=1, law_update="euler")
GUARD = tn.SampledStability()


def _problem(**kw):
    kw = dict(dict(digital=DIGITAL, stability=GUARD), **kw)
    return tn.make_problem(PLANT, ej.FeedbackLinearization(1e4, 3e3), horizon=0.02, y_ref=V,
                           band=0.1, nominal_load=1000.0, **kw)


@pytest.fixture(scope="module")
def profiles():
    family = tn.LoadFamily.constant(base=(990.0, 1010.0))
    initial = tn.InitialStates(output=(79.9, 80.0), consistent=True)
    return tn.sample_profiles(PLANT, family, initial, 2, seed=0)


def test_the_region_admits_slow_and_fast_modes_and_refuses_the_euler_mode():
    mu = jnp.array([0.9997, 0.71 + 0.24j, -0.3, 0.0, -0.8, 1.2, 0.5 + 0.6j])
    np.testing.assert_allclose(GUARD.excess(mu), [0, 0, 0, 0, 0.3, 0.2, 0.1], atol=1e-12)
    assert float(GUARD.penalty(mu)) == pytest.approx(1e3 * (0.09 + 0.04 + 0.01))


def test_the_guard_penalises_what_the_sampled_loop_cannot_take(profiles):
    """At 1 kW and 10 kHz: (9 949, 3 244) keeps its Euler mode at -0.32, inside the
    region; (1e5, 1e4) puts it at -0.89 (stable, a gain margin of 1.1), penalised, and
    more so as K2 grows, with the tangent of central differences."""
    problem = _problem()

    def penalty(log_gains):
        controller = problem.controller_with(jnp.exp(log_gains))
        return GUARD(problem, controller, profiles[0])

    @jax.jit  # one compile: the values for the differences come from the same call
    def along_K2(theta):
        return jax.jvp(penalty, (theta,), (jnp.array([0.0, 1.0]),))

    assert float(along_K2(jnp.log(jnp.array([9949.0, 3244.0])))[0]) == 0.0
    theta = jnp.log(jnp.array([1e5, 1e4]))
    value, slope = along_K2(theta)
    assert float(value) > 100.0 and float(slope) > 0
    h = 1e-4
    fd = (along_K2(theta.at[1].add(h))[0] - along_K2(theta.at[1].add(-h))[0]) / (2 * h)
    np.testing.assert_allclose(float(slope), float(fd), rtol=1e-4)


def test_the_penalty_enters_each_samples_cost(profiles):
    problem = _problem(bounds=(jnp.array([1e-2, 1e-2]), jnp.array([1e6, 1e6])))
    theta = problem.gain_map.to_theta(jnp.array([1e5, 1e4]))
    cost, terms, status = tn.sample_cost(problem, theta, profiles[0])
    assert int(status) == ej.Status.OK
    guard = GUARD(problem, problem.controller_with(jnp.array([1e5, 1e4])), profiles[0])
    np.testing.assert_allclose(float(terms["sampled_stability"]), float(guard), rtol=1e-9)
    assert float(cost) > float(guard) > 0


def test_bad_guards_are_refused():
    with pytest.raises(ValueError, match="SampledStability.weight must be finite and > 0"):
        tn.SampledStability(weight=0.0)
    with pytest.raises(ValueError, match=r"SampledStability.radius .* must be in \(0, 1\)"):
        tn.SampledStability(radius=1.0)
    with pytest.raises(ValueError, match="SampledStability.points must be an integer"):
        tn.SampledStability(points=0)
    with pytest.raises(ValueError, match="it needs a digital implementation"):
        _problem(digital=None)
    with pytest.raises(ValueError, match="must be at most one period"):
        _problem(digital=ej.Digital(1e-4, delay=2e-4))
    with pytest.raises(TypeError, match="TuningProblem.stability must be"):
        _problem(stability="yes")
