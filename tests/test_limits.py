"""Actuator and state limits (`energyjax.Limits`): the saturation is respected along
trajectories, inactive limits change nothing, the smooth limit is differentiable
(gradients equal central finite differences) and the excess over a rating is
integrated."""

import math

import diffrax as dfx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest

import energyjax as ej
from energyjax import tuning as tn

RLC = ej.InverterRLC()
# 1.5 kW from 78 V: the steady input is 81.9 V, fast FBLC gains ask for 89 V on the way
LOAD = ej.ConstantLoad(1500.0)
X0 = jnp.array([12.8, 78.0])
U_MAX = 85.0


def _run(controller, limits, **kw):
    kw = dict(dict(y_ref=80.0, u0=78.0, n_save=1001), **kw)
    return ej.simulate(RLC, LOAD, controller, X0, 0.05, limits=limits, **kw, quadratures=True)


@pytest.fixture(scope="module")
def fast_fblc():
    """FBLC at gains fast enough to ask for more than an 85 V DC link."""
    return ej.FeedbackLinearization(1e4, 3249.0)


def test_saturation_is_respected_and_the_integrator_winds_up(fast_fblc):
    free = _run(fast_fblc, None)
    assert ej.status_name(free.status) == "ok"
    assert float(jnp.max(free.u)) > 88.0  # the free loop asks for more
    limits = ej.Limits(u_min=0.0, u_max=U_MAX)
    sol = _run(fast_fblc, limits)
    assert ej.status_name(sol.status) == "ok", sol.message
    u = np.asarray(sol.u)
    assert u.max() <= U_MAX and u.min() >= 0.0
    assert np.isclose(u.max(), U_MAX)  # it is active
    # the energy law's integrated voltage (its state) is not limited: it winds up
    assert float(jnp.max(sol.c[:, 0])) > U_MAX + 1.0
    smooth = _run(fast_fblc, limits.smooth(0.5))
    assert float(jnp.max(smooth.u)) <= U_MAX + 1e-12
    assert float(jnp.max(smooth.u)) > U_MAX - 0.5 * math.log(2) - 1e-9


def test_a_rate_limited_actuator_slews_and_a_fast_one_is_the_free_loop(fast_fblc):
    """A slew limit of 200 V/s: |u'| never exceeds it (nor do the differences between
    saved inputs), u stays in range, the loop is slower than the free one; an actuator
    100x faster than the loop's transient, with no binding rate, is the free loop to
    the lag tau·|u'|."""
    free = _run(fast_fblc, None)
    limits = ej.Limits(u_min=0.0, u_max=U_MAX, rate=200.0, tau=1e-4)
    sol = _run(fast_fblc, limits)
    assert ej.status_name(sol.status) == "ok", sol.message
    u, t = np.asarray(sol.u), np.asarray(sol.ts)
    assert np.max(np.abs(np.asarray(sol.u_dot))) <= 200.0 * (1 + 1e-9)
    # The saved inputs are the solver's dense output: across a kink in u (the slew
    # letting go for a moment) its interpolant is off by 1e-7 to 1e-6 V (as the step
    # sequence falls), up to 1e-4 of a difference between saves.
    assert np.max(np.abs(np.diff(u) / np.diff(t))) <= 200.0 * (1 + 1e-3)
    assert np.isclose(np.max(np.abs(np.asarray(sol.u_dot))), 200.0)  # it binds
    assert u.min() >= 0.0 and u.max() <= U_MAX
    assert u[0] == pytest.approx(78.0)  # the actuator starts at the (saturated) command
    err = lambda s: np.abs(np.asarray(s.y) - 80.0)  # noqa: E731
    assert err(sol)[-1] > err(free)[-1] + 1.0  # slower (3.6 V against 2.2 V at 50 ms)
    fast = _run(fast_fblc, ej.Limits(rate=1e9, tau=1e-7))
    lag = 1e-7 * np.max(np.abs(np.asarray(free.u_dot)))
    np.testing.assert_allclose(np.asarray(fast.u)[10:], np.asarray(free.u)[10:],
                               atol=10 * lag + 1e-6)
    np.testing.assert_allclose(np.asarray(fast.y), np.asarray(free.y), atol=1e-4)
    for bad in (dict(rate=0.0), dict(rate=-1.0), dict(rate=10.0, tau=float("nan"))):
        with pytest.raises(ValueError, match=r"Limits\.(rate|tau)"):
            ej.Limits(**bad)
    assert ej.Limits(rate=5.0, tau=0.1).as_dict()["rate"] == 5.0


def test_inactive_limits_change_nothing(fast_fblc):
    free = _run(fast_fblc, None)
    wide = _run(fast_fblc, ej.Limits(u_min=-1e6, u_max=1e6))
    # the clip is the identity there; another compiled program moves round-off only
    np.testing.assert_allclose(np.asarray(free.x), np.asarray(wide.x), rtol=1e-10)
    assert int(free.num_steps) == int(wide.num_steps)
    assert "limit" not in wide.quadratures


def test_the_excess_over_a_rating_is_integrated(fast_fblc):
    rating = ej.Limits(x_max=jnp.array([15.0, math.inf]))
    sol = _run(fast_fblc, rating)
    i1 = np.asarray(sol.x[:, 0])
    assert i1.max() > 17.0
    ts = np.asarray(sol.ts)
    expect = np.trapezoid(np.maximum(np.abs(i1) / 15.0 - 1.0, 0.0) ** 2, ts)
    assert float(sol.quadratures["limit"][-1]) == pytest.approx(expect, rel=2e-3)
    rated = RLC.rated_limits()
    assert float(rated.u_max) == 160.0 and float(rated.x_max[0]) == 25.0


@pytest.mark.parametrize("rate", [None, 300.0], ids=["saturation", "saturation+slew"])
def test_the_smooth_limit_has_the_gradient_of_finite_differences(rate):
    """Through the smooth saturation, and through it and a binding smooth slew limit."""
    limits = ej.Limits(u_min=0.0, u_max=U_MAX, x_max=jnp.array([15.0, math.inf]), width=0.5,
                       rate=rate, tau=1e-3)
    ts = jnp.array([0.0, 0.05])

    def cost(log_k1):
        c = ej.FeedbackLinearization(jnp.exp(log_k1), 3249.0)
        sol = _run(c, limits, ts=ts, adjoint=dfx.ForwardMode())
        q = sol.quadratures
        return q["tracking"][-1] + q["limit"][-1] + 1e-4 * q["effort"][-1]

    # one compile: the values for the differences come from the same call
    along = jax.jit(lambda x: jax.jvp(cost, (x,), (1.0,)))
    x = jnp.log(5e3)
    value, slope = along(x)
    h = 1e-4
    fd = (along(x + h)[0] - along(x - h)[0]) / (2 * h)
    assert np.isfinite(float(value))
    assert float(slope) == pytest.approx(float(fd), rel=1e-4)


def test_bad_limits_are_refused():
    with pytest.raises(ValueError, match="u_min must be < u_max"):
        ej.Limits(u_min=5.0, u_max=1.0)
    with pytest.raises(ValueError, match="Limits.width"):
        ej.Limits(width=-1.0)
    with pytest.raises(ValueError, match="one rating per state of InverterRLC"):
        _run(ej.FeedbackLinearization(10.0, 10.0), ej.Limits(x_max=jnp.ones(3)))
    with pytest.raises(NotImplementedError, match="exact-sign SMC with input limits"):
        _run(ej.SlidingMode(5.4, 2.9), ej.Limits(u_max=100.0))
    with pytest.raises(TypeError, match="limits must be energyjax.Limits"):
        _run(ej.FeedbackLinearization(10.0, 10.0), (0.0, 100.0))
    assert tn  # the tuning package imports with limits defined


def test_a_negative_integral_of_a_square_is_reported_inaccurate():
    """FBLC at gains near 1e6 on the valve-limited generator: the solve ends with a
    negative wear integral (the step resolves nothing), which `simulate` reports as
    `inaccurate` instead of `ok` (it was `ok`, with a negative tuning cost). The case was
    found under integral-only step-size control, which it keeps: under the default PI
    control the same solve resolves the wear (1.8e7, `ok`). At 1e-7 (the case was found
    at 1e-8, where round-off now decides between this and running out of steps) the
    wear ends negative under both of XLA's CPU emitters."""
    gen = ej.SynchronousGenerator()
    load = ej.ConstantLoad(816.3894095744779) + ej.SigmoidStep(
        699.5154439682133, 5.344492259250931, 7.891656158760237)
    sol = ej.simulate(gen, load, ej.FeedbackLinearization(790907.8691594481, 588503.5080545963),
                      jnp.array([374.1252562707416, 2216.086483370959]), 15.0, y_ref=377.0,
                      u0=2.216086483370959, n_save=2, interactions=False,
                      limits=gen.rated_limits(width=0.0484258),
                      stepsize_controller=dfx.PIDController(rtol=1e-7, atol=1e-7,
                                                            norm=optx.rms_norm), quadratures=True)
    assert float(sol.quadratures["wear"][-1]) < 0
    assert ej.status_name(sol.status) == "inaccurate"


def test_a_loose_tolerance_is_not_reported_inaccurate():
    """At rtol 1e-3 the RLC under FBLC (a profile of the benchmark scenario) ends its
    overshoot integral, zero but for kinks, at about -7e-5 among integrals summing to
    3.6e3: within what the tolerance allows, so `ok` (it was `inaccurate`, for nearly
    every sample of the scenario at rtol 1e-4 and looser). The check scales with the solve's
    rtol."""
    load = (ej.ConstantLoad(807.3608882052617)
            + ej.SigmoidStep(83.94789942909273, 2.111501581324144, 10.0)
            + ej.SigmoidStep(-19.638959313908913, 6.0647520029289534, 10.0)
            + ej.Sinusoid(79.0518245853265, 0.5, 0.0))
    sol = ej.simulate(ej.InverterRLC(), load, ej.FeedbackLinearization(10.0, 10.0),
                      jnp.array([807.3608882052617 / 79.0, 79.0]), 10.0, y_ref=80.0, u0=79.0,
                      n_save=2, interactions=False,
                      stepsize_controller=ej.default_stepsize_controller(1e-3, 1e-5), quadratures=True)
    q = float(sol.quadratures["overshoot"][-1])
    assert -1e-2 < q < -1e-9 * sum(abs(float(v[-1])) for v in sol.quadratures.values())
    assert ej.status_name(sol.status) == "ok"
