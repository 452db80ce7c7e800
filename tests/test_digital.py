"""The averaged digital implementation: delay, hold, sensors and noise in the loop."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import energyjax as ej

PLANT = ej.InverterRLC()
V, P = 80.0, 1000.0
X0 = PLANT.equilibrium(V, P) * jnp.array([1.0, 0.99])
U0 = PLANT.steady_input(V, P)
FAST = ej.FeedbackLinearization(9949.0, 3244.0)
TS = jnp.linspace(0.0, 0.2, 5)


@pytest.fixture(scope="module")
def run():
    @jax.jit
    def solve(digital, controller=FAST):
        return ej.simulate(PLANT, ej.ConstantLoad(P), controller, X0, 0.2, y_ref=V, u0=U0,
                           ts=TS, digital=digital)

    return solve


def test_the_averaged_delay_vanishes_with_the_period_and_its_orders_agree(run):
    cont = run(None)
    fine = run(ej.Digital(1e-7))
    first, second = run(ej.Digital(1e-4, pade=1)), run(ej.Digital(1e-4))
    for sol in (cont, fine, first, second):
        assert int(sol.status) == ej.Status.OK
    np.testing.assert_allclose(np.asarray(fine.y), np.asarray(cont.y), atol=1e-5)
    np.testing.assert_allclose(np.asarray(first.y), np.asarray(second.y), atol=1e-4)
    # a 150 µs delay moves this loop by millivolts, not more
    assert 1e-5 < float(jnp.max(jnp.abs(second.y - cont.y))) < 1e-2


def _probe(digital, K=(9949.0, 3244.0)):
    """The loop's eigenvalues at the operating point, delay states included."""
    from jax.flatten_util import ravel_pytree

    x0, u0 = PLANT.equilibrium(V, P), PLANT.steady_input(V, P)
    loop = ej.ClosedLoop(PLANT, ej.ConstantLoad(P), ej.FeedbackLinearization(*K),
                         ej.ConstantLoad(0.0), jnp.asarray(V), digital=digital)
    c0 = loop.controller.init_state(loop, x0, u0)
    y = {"x": x0, "c": c0, **loop.initial_digital(jnp.asarray(0.0), x0, c0)}
    flat, unravel = ravel_pytree(y)

    def f(w):
        out = loop.vector_field(0.0, {**unravel(w), "q": jnp.zeros(7)}, None)
        out.pop("q")
        return ravel_pytree(out)[0]

    return np.linalg.eigvals(np.asarray(jax.jacfwd(f)(flat)))


def test_the_delay_adds_its_pade_modes_to_the_loop():
    T = 1.5e-4  # one period's computation delay and half a period's hold
    ev = _probe(ej.Digital(1e-4))
    assert ev.shape == (5,) and np.all(ev.real < 0)
    # the second-order Padé denominator's roots are (-3 ± i√3)/T; in the loop they move,
    # but the delay's modes stay at the scale 1/T
    fast = ev[np.abs(ev) > 2e4]
    assert fast.size == 2 and np.all(np.abs(fast) < 20 / T)


def test_noise_is_band_limited_reproducible_and_of_its_level():
    noise = ej.MeasurementNoise([0.5, 0.1], bandwidth=2 * math.pi * 1000, seed=7)
    t = jnp.linspace(0.0, 2.0, 40_001)
    n = jax.vmap(lambda s: noise(s, 2))(t)
    assert n.shape == (40_001, 2)
    np.testing.assert_allclose(np.std(np.asarray(n), axis=0), [0.5, 0.1], rtol=0.25)
    np.testing.assert_allclose(np.asarray(jax.vmap(lambda s: noise(s, 2))(t[:5])),
                               np.asarray(n[:5]), rtol=1e-13, atol=1e-15)
    other = ej.MeasurementNoise([0.5, 0.1], bandwidth=2 * math.pi * 1000, seed=8)
    assert float(jnp.max(jnp.abs(other(t[7], 2) - n[7]))) > 1e-3
    # no power above the bandwidth (1 kHz): the windowed spectrum is empty beyond it
    spec = np.abs(np.fft.rfft(np.asarray(n[:, 0]) * np.hanning(n.shape[0])))
    freq = np.fft.rfftfreq(n.shape[0], d=float(t[1] - t[0]))
    assert spec[freq > 1010].max() < 1e-4 * spec.max()
    assert spec[(freq > 100) & (freq < 1000)].max() > 0.1 * spec.max()
    # one seed per sample of a batch: each sample's noise is its own seed's
    seeds = jnp.array([7, 8], jnp.uint32)
    batch = jax.vmap(lambda s: ej.MeasurementNoise([0.5, 0.1], 2 * math.pi * 1000, s)(t[7], 2))(
        seeds)
    np.testing.assert_allclose(np.asarray(batch), np.asarray(jnp.stack([n[7], other(t[7], 2)])),
                               rtol=1e-12)


def test_filtered_noisy_sensors_run_reproducibly():
    def solve(seed):
        dg = ej.Digital(1e-4, sensor_bandwidth=2 * math.pi * 2000,
                        noise=ej.MeasurementNoise([0.05, 0.05], 2 * math.pi * 500, seed))
        return ej.simulate(PLANT, ej.ConstantLoad(P), FAST, X0, 0.02, y_ref=V, u0=U0,
                           ts=jnp.array([0.0, 0.01, 0.02]), digital=dg)

    a, b, c = (jax.jit(solve)(jnp.uint32(s)) for s in (1, 1, 2))
    assert int(a.status) == int(c.status) == ej.Status.OK
    np.testing.assert_array_equal(np.asarray(a.y), np.asarray(b.y))
    assert float(jnp.max(jnp.abs(a.u - c.u))) > 1e-4  # another seed, another noise


def test_bad_digital_implementations_are_refused():
    for kw, match in ((dict(period=0.0), r"Digital.period \(sampling period, s\) must be"),
                      (dict(period=float("nan")), "Digital.period"),
                      (dict(period=1e-4, delay=-1e-4), r"Digital.delay \(computation delay"),
                      (dict(period=1e-4, sensor_bandwidth=0.0), "Digital.sensor_bandwidth"),
                      (dict(period=1e-4, pade=3), "Digital.pade")):
        with pytest.raises(ValueError, match=match):
            ej.Digital(**kw)
    with pytest.raises(ValueError, match=r"MeasurementNoise.level"):
        ej.MeasurementNoise(-0.1, 1e3)
    with pytest.raises(ValueError, match=r"MeasurementNoise.bandwidth"):
        ej.MeasurementNoise(0.1, 0.0)
    with pytest.raises(TypeError, match="Digital.noise must be"):
        ej.Digital(1e-4, noise=0.1)

    def sim(digital, controller=FAST, t1=0.2):
        return ej.simulate(PLANT, ej.ConstantLoad(P), controller, X0, t1, y_ref=V, u0=U0,
                           digital=digital)

    with pytest.raises(ValueError, match=r"Digital.delay \(0.5 s\) must be shorter than the "
                                         r"horizon \(0.2 s\)"):
        sim(ej.Digital(1e-4, delay=0.5))
    with pytest.raises(ValueError, match=r"too coarse for the plant: its fastest open-loop "
                                         r"mode at x0 is 3\d\d.\d rad/s"):
        sim(ej.Digital(0.01))
    with pytest.raises(NotImplementedError, match="exact-sign SMC with a digital"):
        sim(ej.Digital(1e-4), ej.SlidingMode())
    with pytest.raises(TypeError, match="digital must be energyjax.Digital"):
        sim("10 kHz")


def _exact_and_averaged(period, controller=FAST, t1=0.2, **kw):
    ts = jnp.linspace(0.0, t1, 5)

    def one(exact):
        return ej.simulate(PLANT, ej.ConstantLoad(P), controller, X0, t1, y_ref=V, u0=U0,
                           ts=ts, digital=ej.Digital(period, exact=exact, **kw),
                           quadratures=True)

    return one(True), one(False)


def test_the_averaged_model_matches_the_exact_sampled_loop_at_10_kHz():
    exact, avg = _exact_and_averaged(1e-4)
    assert int(exact.status) == int(avg.status) == ej.Status.OK
    np.testing.assert_allclose(np.asarray(exact.ts), np.asarray(avg.ts), atol=1e-12)
    assert float(jnp.max(jnp.abs(exact.y - avg.y))) < 5e-3  # V
    for k in ("tracking", "effort", "energy"):
        a, b = float(exact.quadratures[k][-1]), float(avg.quadratures[k][-1])
        assert abs(a - b) < 0.02 * abs(b), (k, a, b)
    # one sampling instant, one step: the held input is smooth within a period
    assert int(exact.num_steps) == 2000


def test_the_exact_loop_holds_and_delays_the_command():
    ts = jnp.arange(5) * 1e-4

    def run(delay, **kw):
        return ej.simulate(PLANT, ej.ConstantLoad(P), FAST, X0, 4e-4, y_ref=V, u0=U0, ts=ts,
                           digital=ej.Digital(1e-4, delay=delay, exact=True), **kw)

    late, now = run(1e-4), run(0.0)
    # the cost integrals only where asked; the held input and the states the same
    costed = run(1e-4, quadratures=True)
    assert late.quadratures == {} and set(costed.quadratures) >= {"tracking", "effort"}
    np.testing.assert_allclose(np.asarray(costed.u), np.asarray(late.u), rtol=1e-7)
    np.testing.assert_allclose(np.asarray(costed.x), np.asarray(late.x), rtol=1e-6)
    u_late, u_now = np.asarray(late.u), np.asarray(now.u)
    # a period's delay applies in each period the command of the one before
    assert u_late[0] == pytest.approx(float(U0)) and u_late[1] == pytest.approx(float(U0))
    assert not np.allclose(u_now[1:3], u_late[1:3])
    with pytest.raises(ValueError, match=r"the delay \(0.0002 s\) must be at most one period"):
        run(2e-4)


def test_a_sample_that_the_sampling_destabilises_fails_alone():
    """High gains (3.6e5, 3.1e4), stable in the averaged model, collapse in the exact loop
    at 10 kHz under the processor's explicit Euler update within about a millisecond;
    (1e5, 1e4) hold. In one batch each keeps its own fate."""
    digital = ej.Digital(1e-4, exact=True, law_update="euler")
    ts = jnp.array([0.0, 0.005, 0.01])
    both = ej.FeedbackLinearization(jnp.array([3.616e5, 1e5]), jnp.array([3.062e4, 1e4]))
    batch = ej.simulate(PLANT, ej.ConstantLoad(P), both, jnp.stack([X0, X0]), 0.01, y_ref=V,
                        u0=U0, ts=ts, digital=digital, batching=ej.Chunks(2))
    alone = ej.simulate(PLANT, ej.ConstantLoad(P), ej.FeedbackLinearization(1e5, 1e4), X0, 0.01,
                        y_ref=V, u0=U0, ts=ts, digital=digital)
    assert [int(s) for s in batch.status] == [ej.Status.PORT_COLLAPSE, ej.Status.OK]
    assert float(batch.t_final[0]) < 0.005 and np.isnan(float(batch.y[0, -1]))
    np.testing.assert_array_equal(np.asarray(batch.y[1]), np.asarray(alone.y))


def test_the_exact_loop_is_differentiable_in_the_gains():
    import diffrax as dfx

    def cost(log_k1):
        law = ej.FeedbackLinearization(jnp.exp(log_k1), 3244.0)
        sol = ej.simulate(PLANT, ej.ConstantLoad(P), law, X0, 0.005, y_ref=V, u0=U0,
                          ts=jnp.array([0.0, 0.005]), digital=ej.Digital(1e-4, exact=True),
                          adjoint=dfx.ForwardMode(), quadratures=True)
        return sol.quadratures["tracking"][-1]

    theta, h = jnp.log(9949.0), 1e-4
    grad = jax.jacfwd(cost)(theta)
    fd = (cost(theta + h) - cost(theta - h)) / (2 * h)
    assert float(grad) != 0.0
    np.testing.assert_allclose(float(grad), float(fd), rtol=1e-5)


def test_the_one_period_map_tells_the_sampled_loops_stability():
    """Its spectral radius agrees with the exact simulations above (the explicit Euler
    update): (3.6e5, 3.1e4) is unstable at 10 kHz, (1e5, 1e4) stable, with the
    continuous loop's slowest mode."""
    def modes(K1, K2, period=1e-4):
        law = ej.FeedbackLinearization(K1, K2)
        return ej.sampled_modes(PLANT, ej.ConstantLoad(P), law,
                                ej.Digital(period, law_update="euler"), y_ref=V)

    fast, held = modes(3.616e5, 3.062e4), modes(1e5, 1e4)
    assert not bool(fast.is_stable) and float(fast.spectral_radius) > 2
    assert bool(held.is_stable) and float(held.fixed_point_error) < 1e-12
    assert float(held.slowest_rate(1e-4)) == pytest.approx(-1e5 / 1e4, rel=0.01)  # -K1/K2
    assert not bool(modes(9949.0, 3244.0, 2e-4).is_stable)  # the collapse at 200 µs
    with pytest.raises(TypeError, match="sampled_modes: digital must be energyjax.Digital"):
        ej.sampled_modes(PLANT, ej.ConstantLoad(P), FAST, 1e-4, y_ref=V)
    with pytest.raises(ValueError, match="must be at most one period"):
        ej.sampled_modes(PLANT, ej.ConstantLoad(P), FAST, ej.Digital(1e-4, delay=2e-4), y_ref=V)


def test_the_implicit_law_update_holds_the_map_back_at_light_load():
    """The RLC map back's mode grows as the current falls: at 100 W the processor's
    explicit Euler step of the law's state is unstable at gains the guard tuned at
    (58 071, 3 032), the linearly implicit step is not, and at 1 kW they agree."""
    law = ej.FeedbackLinearization(58071.0, 3032.0)

    def radius(power, update):
        return float(ej.sampled_modes(PLANT, ej.ConstantLoad(power), law,
                                      ej.Digital(1e-4, law_update=update),
                                      y_ref=V).spectral_radius)

    assert radius(100.0, "euler") > 2 and radius(100.0, "implicit") < 1
    assert radius(1000.0, "implicit") == pytest.approx(radius(1000.0, "euler"), abs=1e-3)
    with pytest.raises(ValueError, match=r"Digital.law_update .* must be one of"):
        ej.Digital(1e-4, law_update="rk4")


def _one_period(update, Ts=1e-4):
    """The exact loop's first period under `law_update=update`, from the equilibrium's
    neighbour: the law's state after it, and its state, rate and Jacobian
    J = dc_dot/dc at the first sample."""
    from energyjax._closed_loop import ClosedLoop

    dg = ej.Digital(Ts, law_update=update, exact=True)
    sol = ej.simulate(PLANT, ej.ConstantLoad(P), FAST, X0, 2 * Ts, y_ref=V, u0=U0,
                      ts=jnp.array([0.0, Ts]), digital=dg)
    loop = ClosedLoop(PLANT, ej.ConstantLoad(P), FAST, ej.ConstantLoad(0.0), jnp.asarray(V),
                      digital=dg)
    c0 = FAST.init_state(loop, X0, U0)

    def rate(c):
        return FAST.input_and_rate(0.0, X0, c, loop)[1]

    after = np.asarray(sol.c[1])
    assert abs(float(after[0] - (c0 + Ts * rate(c0))[0])) > 1e-6  # not the Euler step
    return after, c0, rate(c0), float(jax.jacfwd(rate)(c0)[0, 0])


def test_the_implicit_update_is_one_linearised_backward_euler_step():
    """The law's state moves by h (1 - h J)^-1 c_dot over the first period."""
    Ts = 1e-4
    after, c0, c_dot, J = _one_period("implicit", Ts)
    np.testing.assert_allclose(after, np.asarray(c0 + Ts * c_dot / (1 - Ts * J)), rtol=1e-12)


def test_the_exponential_update_integrates_the_linearised_law_over_the_period():
    """The law's state moves by (e^{hJ} - 1)/J c_dot over the first period, the exact
    solution of its rate linearised at the sample with the measurement held; at 100 W
    it holds the map back where explicit Euler does not."""
    Ts = 1e-4
    after, c0, c_dot, J = _one_period("exponential", Ts)
    np.testing.assert_allclose(after, np.asarray(c0 + np.expm1(Ts * J) / J * c_dot),
                               rtol=1e-12)
    law = ej.FeedbackLinearization(58071.0, 3032.0)
    radius = float(ej.sampled_modes(PLANT, ej.ConstantLoad(100.0), law,
                                    ej.Digital(1e-4, law_update="exponential"),
                                    y_ref=V).spectral_radius)
    assert radius < 1
