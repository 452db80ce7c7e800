"""Closed-loop physics: FBLC error dynamics, SMC reaching bound, agreement with an
independent SciPy integration, gradients, and failure reporting."""

import diffrax as dfx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

import energyjax as ej
import reference_equations as ref
from energyjax.experiments.paper import PaperConfig, experiments, make_solver

TIGHT = ej.default_stepsize_controller(1e-10, 1e-10)
RLC_X0 = jnp.array([12.8, 79.0])


def test_fblc_energy_error_is_linear_second_order():
    K1, K2 = 10.0, 10.0
    sol = ej.simulate(
        ej.InverterRLC(), ref_load_tv(), ej.FeedbackLinearization(K1, K2), RLC_X0, 3.0,
        y_ref=80.0, u0=79.0, n_save=301, stepsize_controller=TIGHT, interactions=False,
        quadratures=True,
    )
    assert ej.status_name(sol.status) == "ok"
    e, de = np.asarray(sol.E - sol.E_ref), np.asarray(sol.p - sol.p_ref)
    A = np.array([[0.0, 1.0], [-K1, -K2]])
    expect = np.stack([scipy.linalg.expm(A * t) @ np.array([e[0], de[0]]) for t in np.asarray(sol.ts)])
    np.testing.assert_allclose(e, expect[:, 0], atol=1e-7 * abs(e[0]))
    np.testing.assert_allclose(de, expect[:, 1], atol=1e-6 * np.max(np.abs(de)))
    # without the cost quadratures (the default): the loop's states alone, the same energy
    # dynamics, in no more steps (the error control no longer steps for the integrals' sake)
    lean = ej.simulate(
        ej.InverterRLC(), ref_load_tv(), ej.FeedbackLinearization(K1, K2), RLC_X0, 3.0,
        y_ref=80.0, u0=79.0, n_save=301, stepsize_controller=TIGHT, interactions=False,
    )
    assert ej.status_name(lean.status) == "ok" and lean.quadratures == {}
    assert int(lean.num_steps) <= int(sol.num_steps)
    np.testing.assert_allclose(np.asarray(lean.E - lean.E_ref), expect[:, 0],
                               atol=1e-7 * abs(e[0]))
    with pytest.raises(ValueError, match="no cost quadratures"):
        ej.metrics(lean, 0.8)


def ref_load_tv():
    from energyjax.experiments.paper import timevarying_load

    return timevarying_load()


def test_smc_reaching_time_within_bound():
    """Exact sign: t_r <= |sigma(0)| / (M0 - Mbar) with Mbar = 0 (no exogenous input);
    in the ideal loop sigma decreases at exactly M0, so the bound is attained."""
    M0, M1 = 5.4, 2.9
    sol = ej.simulate(
        ej.InverterRLC(), ej.ConstantLoad(1000.0), ej.SlidingMode(M0, M1), RLC_X0, 2.0,
        y_ref=80.0, u0=79.0, n_save=401, stepsize_controller=TIGHT, interactions=False,
    )
    bound = abs(float(sol.sigma[0])) / M0
    tr = float(sol.reaching_time)
    assert tr <= bound * (1 + 1e-8)
    assert tr >= 0.999 * bound
    after = np.asarray(sol.ts) > tr + 1e-3
    assert np.max(np.abs(np.asarray(sol.sigma)[after])) < 1e-6 * abs(float(sol.sigma[0]))


def test_exact_smc_with_an_exogenous_input_reaches_the_surface():
    """At rtol 1e-6 the last step before sigma = 0 is long and the event's Newton
    iteration needs more than two iterates. optimistix 0.1.0 reported that as
    divergence (optimistix#221), and this solve ended `solver_failed`."""
    M0, M1 = 55.0, 37.0
    sol = ej.simulate(
        ej.InverterRLC(), ej.ConstantLoad(1000.0), ej.SlidingMode(M0, M1), RLC_X0, 2.0,
        y_ref=80.0, u0=79.0, n_save=401, exogenous=ej.Sinusoid(0.05, 0.5, 0.0),
        interactions=False, stepsize_controller=ej.default_stepsize_controller(1e-6, 1e-8),
    )
    assert ej.status_name(sol.status) == "ok"
    bound, applies = ej.smc_reaching_bound(sol.sigma[0], M0, sol.Qdot_m)
    tr = float(sol.reaching_time)
    assert bool(applies) and 0.0 < tr <= float(bound)
    after = np.asarray(sol.ts) > tr + 1e-3
    assert np.max(np.abs(np.asarray(sol.sigma)[after])) < 1e-4 * abs(float(sol.sigma[0]))


def test_event_newton_converges_in_more_than_two_iterates():
    from energyjax._simulate import _EventNewton
    import optimistix as optx

    def f(t, _):  # from the far end of the step, Newton needs four iterates
        return {"sigma": 67.6 * (t - 0.3857) + 30.0 * (t - 0.3857) ** 2, "other": 0.0 * t}

    sol = optx.root_find(f, _EventNewton(rtol=1e-10, atol=1e-10, cauchy_termination=False),
                         jnp.asarray(0.3979), options=dict(lower=0.3556, upper=0.3979), throw=False)
    assert sol.result == optx.RESULTS.successful
    assert int(sol.stats["num_steps"]) > 2
    np.testing.assert_allclose(sol.value, 0.3857, rtol=0, atol=1e-12)


@pytest.mark.slow
def test_exact_smc_with_a_steep_sliding_surface_reaches_it():
    """Generator at the tuned M0 = 1.7e4 W/s: sigma crosses zero steeply. Newton's
    default test |sigma| < atol failed on round-off there, under jit, for these
    validation profiles of `energyjax tune --experiment generator` (ended
    `solver_failed`); now every one reaches the surface at |sigma(0)|/M0."""
    from energyjax.experiments.tune import TuneConfig, build

    # without limits: exact-sign SMC does not run under them
    spec, problem, _, val = build(TuneConfig(ideal=True, experiment="generator", controller="smc",
                                             n_train=2, n_val=64, limits=False))
    profiles = val[jnp.array([1, 8, 10, 22])]
    M0, M1 = 1.698e4, 1.387
    ts = jnp.linspace(0.0, 15.0, 151)

    def one(profile):
        sol = problem.simulate(ej.SlidingMode(M0, M1), profile, ts=ts)
        return sol.status, sol.reaching_time, sol.sigma[0], sol.y[-1]

    status, reaching, sigma0, y_end = jax.jit(ej.chunked_vmap(one, 4))(profiles)
    assert [ej.status_name(s) for s in status] == ["ok"] * 4
    np.testing.assert_allclose(reaching, np.abs(sigma0) / M0, rtol=1e-6)
    assert np.all(np.abs(np.asarray(y_end) - 377.0) < 1e-3)


def test_smc_boundary_layer_enters_layer_within_bound():
    M0, M1 = 5.4, 2.9
    width = 1e-3 * 6.74  # much narrower than |sigma(0)| ~ 6.74 W
    sol = ej.simulate(
        ej.InverterRLC(), ej.ConstantLoad(1000.0), ej.SlidingMode(M0, M1, ej.TanhSwitch(width)),
        RLC_X0, 2.0, y_ref=80.0, u0=79.0, n_save=2001, solver=dfx.Tsit5(), interactions=False,
    )
    sigma = np.abs(np.asarray(sol.sigma))
    bound = sigma[0] / M0
    entered = np.asarray(sol.ts)[np.argmax(sigma <= width)]
    assert np.any(sigma <= width)
    assert entered <= bound


HAND = {
    ("rlc-constant", "proportional"): lambda: ref.solve(ref.rlc_prop(ref.load_constant(1000.0)), [12.8, 79.0], TS5),
    ("rlc-constant", "FBLC"): lambda: ref.solve(ref.rlc_fblc(ref.load_constant(1000.0)), [12.8, 79.0, 79.0], TS5),
    ("rlc-constant", "SMC"): lambda: ref.solve_smc(
        lambda s: ref.rlc_smc(ref.load_constant(1000.0), s), ref.rlc_smc(ref.load_constant(1000.0), 0)[1], [12.8, 79.0, 79.0], TS5
    )[0],
    ("rlc-timevarying", "Brayton-Moser"): lambda: ref.solve(ref.rlc_bm(ref.load_timevarying), [12.8, 79.0], TS10),
    ("rlc-timevarying", "FBLC"): lambda: ref.solve(ref.rlc_fblc(ref.load_timevarying), [12.8, 79.0, 79.0], TS10),
    ("rlc-timevarying", "SMC"): lambda: ref.solve_smc(
        lambda s: ref.rlc_smc(ref.load_timevarying, s), ref.rlc_smc(ref.load_timevarying, 0)[1], [12.8, 79.0, 79.0], TS10
    )[0],
    ("generator", "droop"): lambda: ref.solve(ref.gen_droop(ref.load_generator), [373.23, 1000.0, 1.0], TS15),
    ("generator", "FBLC"): lambda: ref.solve(ref.gen_fblc(ref.load_generator), [373.23, 1000.0], TS15),
    ("generator", "SMC"): lambda: ref.solve_smc(
        lambda s: ref.gen_smc(ref.load_generator, s), ref.gen_smc(ref.load_generator, 0)[1], [373.23, 1000.0], TS15
    )[0],
}
TS5, TS10, TS15 = (np.linspace(0.0, h, 201) for h in (5.0, 10.0, 15.0))


@pytest.mark.slow
@pytest.mark.parametrize("case", list(HAND), ids=lambda c: f"{c[0]}-{c[1]}")
def test_paper_experiment_matches_scipy(case):
    name, label = case
    spec = experiments(PaperConfig())[name]
    controller, u0 = spec["controllers"][label]
    ts = {5.0: TS5, 10.0: TS10, 15.0: TS15}[spec["horizon"]]
    sol = ej.simulate(
        spec["plant"], spec["load"], controller, spec["x0"], spec["horizon"], y_ref=spec["y_ref"],
        u0=u0, ts=jnp.asarray(ts), solver=make_solver("auto", spec["plant"]),
        stepsize_controller=TIGHT, interactions=False,
    )
    assert ej.status_name(sol.status) == "ok"
    ours = np.concatenate([np.asarray(sol.x), np.asarray(sol.c)], axis=1)
    expect = HAND[case]()
    scale = np.max(np.abs(expect), axis=0)
    err = np.max(np.abs(ours - expect), axis=0) / scale
    assert np.all(err < 1e-6), err


def _fd_check(f, theta, rel=1e-4, h=1e-5):
    # jitted, as a user would: an eager `jax.grad` through the solve compiles each of its
    # inner programs' transposes apart (28 compiles against 7, about 40 % longer)
    theta = jnp.asarray(theta, dtype=float)
    grad = np.asarray(jax.jit(jax.grad(f))(theta))
    f = jax.jit(f)
    fd = []
    for k in range(theta.size):
        dh = h * max(1.0, abs(float(theta[k])))
        e = jnp.zeros_like(theta).at[k].set(dh)
        fd.append((float(f(theta + e)) - float(f(theta - e))) / (2 * dh))
    fd = np.asarray(fd)
    assert np.all(np.isfinite(grad))
    np.testing.assert_allclose(grad, fd, rtol=rel, atol=1e-8 * np.max(np.abs(fd)))


@pytest.mark.slow
def test_gradients_fblc_gains_and_rlc_parameters():
    def cost(theta):
        K1, K2, R, Cap = theta
        sol = ej.simulate(
            ej.InverterRLC(R=R, C=Cap), ej.ConstantLoad(1000.0), ej.FeedbackLinearization(K1, K2),
            RLC_X0, 0.5, y_ref=80.0, u0=79.0, n_save=11, solver=dfx.Tsit5(),
            stepsize_controller=TIGHT, interactions=False, quadratures=True
        )
        q = sol.quadratures
        return q["tracking"][-1] + 1e-3 * q["effort"][-1]

    _fd_check(cost, [10.0, 10.0, 0.1, 6.8e-3])


@pytest.mark.slow
def test_gradients_smoothed_smc_gains_and_generator_parameters():
    def cost(theta):
        M0, M1, Jg = theta
        sol = ej.simulate(
            ej.SynchronousGenerator(J=Jg), ej.ConstantLoad(1000.0),
            ej.SlidingMode(M0, M1, ej.TanhSwitch(100.0)), jnp.array([376.0, 2400.0]), 2.0,
            y_ref=377.0, n_save=11, solver=dfx.Tsit5(), stepsize_controller=TIGHT, interactions=False, quadratures=True
        )
        return sol.quadratures["tracking"][-1] + 1e-6 * sol.quadratures["effort"][-1]

    _fd_check(cost, [500.0, 1.0, 10.0])


def test_failures_are_reported_with_time_and_do_not_poison_a_batch():
    """A 3 kW load at the paper's initial state collapses the voltage under FBLC;
    in a vmapped batch the other samples are unaffected."""

    def run(P):
        return ej.simulate(
            ej.InverterRLC(), ej.ConstantLoad(P), ej.FeedbackLinearization(), RLC_X0, 0.5,
            y_ref=80.0, u0=79.0, n_save=51, solver=dfx.Tsit5(), interactions=False,
        )

    batch = jax.vmap(run)(jnp.array([1000.0, 3000.0, 900.0]))
    names = [ej.status_name(s) for s in batch.status]
    assert names == ["ok", "port_collapse", "ok"]
    assert 0.0 < float(batch.t_final[1]) < 0.5
    assert np.all(np.isnan(np.asarray(batch.y[1])[np.asarray(batch.ts[1]) > float(batch.t_final[1])]))
    single = run(900.0)
    np.testing.assert_allclose(batch.y[2], single.y, rtol=1e-12)


def test_singular_control_map_and_out_of_steps():
    sol = ej.simulate(
        ej.InverterRLC(), ej.ConstantLoad(1000.0), ej.FeedbackLinearization(), jnp.array([-2.0, 79.0]),
        0.5, y_ref=80.0, u0=79.0, n_save=51, solver=dfx.Tsit5(), interactions=False,
    )
    assert ej.status_name(sol.status) == "singular_control_map"
    assert "singular_control_map at t =" in sol.message
    sol = ej.simulate(
        ej.InverterRLC(), ej.ConstantLoad(1000.0), ej.FeedbackLinearization(), RLC_X0, 0.5,
        y_ref=80.0, u0=79.0, n_save=51, solver=dfx.Tsit5(), interactions=False, max_steps=20,
    )
    assert ej.status_name(sol.status) == "out_of_steps"
    assert float(sol.t_final) < 0.5


def test_interaction_variables_integrate_port_rates():
    """z = integral of (P, Qdot, P_t); z^r's energy is -integral of P_load (Tellegen)."""
    sol = ej.simulate(
        ej.InverterRLC(), ej.ConstantLoad(1000.0), ej.Proportional(), RLC_X0, 1.0, y_ref=80.0,
        n_save=101, solver=dfx.Tsit5(),
    )
    np.testing.assert_allclose(sol.interactions["port"][:, 0], -1000.0 * np.asarray(sol.ts), rtol=1e-9, atol=1e-9)
    # Energy balance: E(t) - E(0) = z^r_P + z^u_P - integral of D (D = R i^2 >= 0).
    balance = sol.interactions["port"][:, 0] + sol.interactions["control"][:, 0] - (sol.E - sol.E[0])
    assert np.all(np.diff(np.asarray(balance)) >= -1e-9)


def test_fblc_linearisation_has_designed_energy_modes_and_fast_zero_dynamics():
    """At the operating point (12.5 A, 80 V, u = 81.25 V) the RLC+FBLC loop's modes are the
    roots of s^2 + K2 s + K1 plus one fast internal mode (the stiffness the README reports)."""
    from energyjax._closed_loop import ClosedLoop

    K1, K2 = 10.0, 10.0
    plant = ej.InverterRLC()
    loop = ClosedLoop(plant, ej.ConstantLoad(1000.0), ej.FeedbackLinearization(K1, K2), ej.ConstantLoad(0.0), jnp.asarray(80.0))

    def f(w):
        u, c_dot = loop.controller.input_and_rate(0.0, w[:2], w[2:], loop)
        return jnp.concatenate([plant.vector_field(w[:2], u, 1000.0, 0.0), c_dot])

    w_eq = jnp.array([12.5, 80.0, 80.0 + 0.1 * 12.5])
    np.testing.assert_allclose(f(w_eq), 0.0, atol=1e-9)
    eig = np.sort(np.linalg.eigvals(np.asarray(jax.jacfwd(f)(w_eq))).real)
    designed = np.sort(np.roots([1.0, K2, K1]).real)
    np.testing.assert_allclose(eig[1:], designed, rtol=1e-8)
    assert eig[0] < -5000.0  # about -5691 1/s


def test_tangent_energy_reference_of_a_ramp():
    """RLC: x_ref = (P/y_ref, y_ref), so E_t^ref = L (dP/dt / y_ref)^2 / 2; zero where
    the load is constant."""
    plant, load = ej.InverterRLC(), ej.ConstantLoad(1000.0) + ej.Ramp(300.0, 1.0, 1.0)
    sol = ej.simulate(plant, load, ej.FeedbackLinearization(10.0, 10.0), RLC_X0, 3.0,
                      y_ref=80.0, u0=79.0, n_save=61, interactions=False)
    rate = jax.vmap(lambda t: load.derivatives(t)[1])(sol.ts)
    np.testing.assert_allclose(sol.Et_ref, 0.5 * plant.L * (rate / 80.0) ** 2, rtol=1e-12,
                               atol=1e-15)
    assert float(sol.Et_ref[0]) < 1e-15 and float(jnp.max(sol.Et_ref)) > 1e-3  # smooth corners


def test_model_mismatch():
    """`model=`: the controller designed on another plant. A model equal to the plant
    changes nothing; a 30 % error in L1 breaks FBLC's exact linear error dynamics (the
    loop still settles); the errors name the problem."""
    plant, load = ej.InverterRLC(), ej.ConstantLoad(1000.0)
    K1, K2 = 10.0, 10.0
    kw = dict(y_ref=80.0, u0=79.0, n_save=201, stepsize_controller=TIGHT, interactions=False)
    run = jax.jit(lambda p, m: ej.simulate(p, load, ej.FeedbackLinearization(K1, K2), RLC_X0,
                                           3.0, model=m, **kw))
    perfect = ej.simulate(plant, load, ej.FeedbackLinearization(K1, K2), RLC_X0, 3.0, **kw)
    same = run(plant, ej.InverterRLC())
    np.testing.assert_allclose(same.y, perfect.y, rtol=1e-12, atol=0)
    off = run(ej.InverterRLC(L=1.3 * 1.12e-3), plant)  # the controller assumes 1.12 mH
    assert ej.status_name(off.status) == "ok" and abs(float(off.y[-1]) - 80.0) < 0.05

    def linear_error(sol):
        e, de = np.asarray(sol.E - sol.E_ref), np.asarray(sol.p - sol.p_ref)
        A = np.array([[0.0, 1.0], [-K1, -K2]])
        pred = np.stack([scipy.linalg.expm(A * t) @ np.array([e[0], de[0]]) for t in np.asarray(sol.ts)])
        return np.max(np.abs(e - pred[:, 0])) / abs(e[0])

    assert linear_error(same) < 1e-6
    assert linear_error(off) > 1e-3
    with pytest.raises(NotImplementedError, match="boundary layer"):
        ej.simulate(plant, load, ej.SlidingMode(5.4, 2.9), RLC_X0, 1.0, model=plant, **kw)
    with pytest.raises(TypeError, match="model must be a InverterRLC"):
        ej.simulate(plant, load, ej.FeedbackLinearization(K1, K2), RLC_X0, 1.0,
                    model=ej.SynchronousGenerator(), **kw)


def test_exact_smc_reports_sliding_lost_where_the_input_exceeds_M0():
    """M0 = 5.4 W/s against an exogenous input with max |Qdot_m| of about 12 W/s: the
    surface is reached but cannot be held; the solve stops with `sliding_lost`, no
    earlier than the reaching time, and reports nothing past it. (At M0 = 55 the same
    input is held: `test_exact_smc_with_an_exogenous_input_reaches_the_surface`.)"""
    sol = ej.simulate(
        ej.InverterRLC(), ej.ConstantLoad(1000.0), ej.SlidingMode(5.4, 2.9), RLC_X0, 5.0,
        y_ref=80.0, u0=79.0, n_save=501, exogenous=ej.Sinusoid(0.05, 0.5, 0.0),
        interactions=False, stepsize_controller=ej.default_stepsize_controller(1e-8, 1e-8),
    )
    assert ej.status_name(sol.status) == "sliding_lost"
    tr, tf = float(sol.reaching_time), float(sol.t_final)
    assert 0.0 < tr <= tf < 5.0
    after = np.asarray(sol.ts) > tf + 1e-9
    assert after.any() and np.all(np.isnan(np.asarray(sol.y)[after]))
    bound, applies = ej.smc_reaching_bound(sol.sigma[0], 5.4, sol.Qdot_m)
    assert not bool(applies)
    # not reached within a shorter horizon: no sliding phase, so nothing to lose
    short = ej.simulate(
        ej.InverterRLC(), ej.ConstantLoad(1000.0), ej.SlidingMode(5.4, 2.9), RLC_X0, 0.5,
        y_ref=80.0, u0=79.0, n_save=501, exogenous=ej.Sinusoid(0.05, 0.5, 0.0),
        interactions=False, stepsize_controller=ej.default_stepsize_controller(1e-8, 1e-8),
    )
    assert ej.status_name(short.status) == "ok" and np.isnan(float(short.reaching_time))


def test_a_solve_traces_the_plant_a_handful_of_times():
    """The closed loop's vector field, the Rodas5 step and the controller's quantities are
    each traced once per argument structure (`trace_once`): diffrax traces a step several
    times per solve and a step needs the field in several places. One FBLC solve traced
    the plant's vector field 70 times before, 8 after (the rest: the initial input, the
    saved outputs, the events)."""
    calls = []

    class Counting(ej.InverterRLC):
        def vector_field(self, x, u, r, m):
            calls.append(None)
            return super().vector_field(x, u, r, m)

    jax.eval_shape(lambda: ej.simulate(
        Counting(), ej.ConstantLoad(1000.0), ej.FeedbackLinearization(10.0, 10.0),
        RLC_X0, 0.1, y_ref=80.0).y)
    assert 0 < len(calls) <= 10
