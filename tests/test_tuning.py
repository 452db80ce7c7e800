"""The tuning package: gradients of the batch cost, masking of failed samples,
the loop's acceptance rule, checkpoints and resume."""

import json

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from shared_networks import central_differences, two_node

import energyjax as ej
from energyjax import tuning as tn

PLANT = ej.InverterRLC()
FAMILY = tn.LoadFamily.constant(base=(700.0, 1300.0))
INITIAL = tn.InitialStates(output=(78.5, 79.5), consistent=False, spread=0.01)


def _problem(controller, **kw):
    kw.setdefault("rtol", 1e-10)
    kw.setdefault("atol", 1e-10)
    return tn.make_problem(PLANT, controller, horizon=1.5, y_ref=80.0, band=0.1,
                           nominal_load=1000.0, **kw)


def _profiles(n=3, seed=0):
    return tn.sample_profiles(PLANT, FAMILY, INITIAL, n, seed)


def _central_difference(problem, theta, profiles, h=1e-3):
    grad = []
    for j in range(theta.shape[0]):
        e = jnp.zeros_like(theta).at[j].set(h)
        up = tn.batch_cost(problem, theta + e, profiles).cost
        down = tn.batch_cost(problem, theta - e, profiles).cost
        grad.append((up - down) / (2 * h))
    return jnp.stack(grad)


@pytest.mark.slow
@pytest.mark.parametrize(
    "controller, params",
    [(ej.FeedbackLinearization(10.0, 10.0), ("K1", "K2", "plant.C")),
     (ej.SlidingMode(5.4, 2.9, ej.TanhSwitch(1.0)), None)],
    ids=["fblc-and-the-capacitor", "smc-tanh"],
)
def test_batch_gradient_matches_central_differences(controller, params):
    problem = _problem(controller, params=params)
    theta = problem.gain_map.to_theta(problem.gains())
    profiles = _profiles()
    vg = tn.batch_value_and_grad(problem, theta, profiles)
    assert int(vg.n_failed) == 0
    fd = _central_difference(problem, theta, profiles)
    np.testing.assert_allclose(vg.grad, fd, rtol=1e-4)
    # the forward-mode value is the value-only batch cost
    # Two separately compiled programs: the same cost to round-off, as far as the adaptive
    # steps (rtol 1e-10) let it through (4e-10 and 9e-10 of it seen).
    np.testing.assert_allclose(vg.cost, tn.batch_cost(problem, theta, profiles).cost, rtol=1e-8)
    assert np.all(np.abs(np.asarray(vg.grad)) > 1e-3 * float(vg.cost))  # not a trivial zero


def test_vmapped_batch_cost_is_the_mean_of_per_profile_costs():
    problem = _problem(ej.FeedbackLinearization(10.0, 10.0))
    theta = problem.gain_map.to_theta(jnp.array([30.0, 15.0]))
    profiles = _profiles()
    batch = tn.batch_cost(problem, theta, profiles)
    one_by_one = [float(tn.sample_cost(problem, theta, profiles[i])[0]) for i in range(3)]
    np.testing.assert_allclose(batch.costs, one_by_one, rtol=1e-10)
    np.testing.assert_allclose(batch.cost, np.mean(one_by_one), rtol=1e-10)
    assert len(set(one_by_one)) == 3  # the profiles differ


def _with_unstable_profile(profiles, i=1):
    """Profile `i` gets a 3 kW load at the paper's (12.8 A, 79 V): the voltage collapses."""
    p = eqx.tree_at(lambda p: p.load.terms[0].power0, profiles,
                    profiles.load.terms[0].power0.at[i].set(3000.0))
    p = eqx.tree_at(lambda p: p.x0, p, p.x0.at[i].set(jnp.array([12.8, 79.0])))
    return eqx.tree_at(lambda p: p.u0, p, p.u0.at[i].set(79.0))


@pytest.mark.slow
def test_an_unstable_profile_is_masked_counted_and_reported():
    problem = _problem(ej.FeedbackLinearization(10.0, 10.0))
    theta = problem.gain_map.to_theta(problem.gains())
    good = _profiles()
    bad = _with_unstable_profile(good)
    vg = tn.batch_value_and_grad(problem, theta, bad)
    assert int(vg.n_failed) == 1
    assert bool(vg.failed[1]) and not bool(vg.failed[0]) and not bool(vg.failed[2])
    assert ej.status_name(vg.status[1]) in ("port_collapse", "singular_control_map", "nonfinite")
    assert np.isfinite(float(vg.cost)) and np.all(np.isfinite(np.asarray(vg.grad)))
    # the batch is the mean of the two good samples, unpoisoned: the mean of the batches
    # (0, 2, 0) and (2, 0, 2), of the same size so that the compiled function is reused
    ref = [tn.batch_value_and_grad(problem, theta, good[jnp.array(k)])
           for k in ([0, 2, 0], [2, 0, 2])]
    np.testing.assert_allclose(vg.cost, (ref[0].cost + ref[1].cost) / 2, rtol=1e-10)
    np.testing.assert_allclose(vg.grad, (ref[0].grad + ref[1].grad) / 2, rtol=1e-10)


def test_all_failed_batch_has_infinite_cost_and_zero_gradient():
    costs = jnp.array([jnp.nan, 1.0])
    jac = jnp.array([[jnp.nan, 0.0], [1.0, 1.0]])
    status = jnp.array([ej.Status.OK, ej.Status.PORT_COLLAPSE])
    out = tn.BatchCost.from_samples(costs, {"tracking": costs}, status, jac=jac)
    assert int(out.n_failed) == 2 and np.isinf(float(out.cost))
    np.testing.assert_array_equal(out.grad, [0.0, 0.0])
    assert [int(s) for s in out.status] == [ej.Status.NONFINITE, ej.Status.PORT_COLLAPSE]


class _Interrupt(Exception):
    pass


@pytest.mark.slow
def test_tuning_lowers_validation_cost_and_resume_reproduces_it(tmp_path):
    problem = _problem(ej.FeedbackLinearization(10.0, 10.0), rtol=1e-8, atol=1e-8,
                       bounds=(jnp.full(2, 1e-2), jnp.full(2, 1e4)))
    train, val = tn.train_validation(PLANT, FAMILY, INITIAL, 3, 3, seed=1)
    opts = tn.TuneOptions(optimizer=tn.adam(0.3), require_descent=False, max_steps=4,
                          checkpoint_every=2)
    full = tn.tune(problem, train, val, options=opts, checkpoint=tmp_path / "a.json",
                   fingerprint={"seed": 1})
    first, last = full.history[0], [h for h in full.history if h["accepted"]][-1]
    assert last["val_cost"] < 0.85 * first["val_cost"]
    assert all(h["val_cost"] <= first["val_cost"] for h in full.history if h["accepted"])

    def stop_at_3(row):
        if row["step"] == 3:
            raise _Interrupt

    with pytest.raises(_Interrupt):
        tn.tune(problem, train, val, options=opts, checkpoint=tmp_path / "b.json",
                fingerprint={"seed": 1}, callback=stop_at_3)
    saved = json.loads((tmp_path / "b.json").read_text())
    assert saved["step"] == 2  # the last checkpoint before the kill
    resumed = tn.tune(problem, train, val, options=opts, checkpoint=tmp_path / "b.json",
                      resume=True, fingerprint={"seed": 1})
    assert resumed.resumed_from == 2
    np.testing.assert_array_equal(resumed.gains, full.gains)
    assert resumed.history == full.history
    with pytest.raises(ValueError, match="different run"):
        tn.tune(problem, train, val, options=opts, checkpoint=tmp_path / "b.json",
                resume=True, fingerprint={"seed": 2})


def test_a_checkpoint_is_strict_json_and_resumes_every_float_exactly(tmp_path, monkeypatch):
    """A stand-in evaluation whose cost terms hold NaN and inf (and rows with terms it
    lacks): the checkpoint is strict JSON, and an interrupted, resumed run equals an
    uninterrupted one bit for bit, NaN for NaN."""
    import energyjax.tuning._optimise as opt
    from energyjax.io import encode_floats

    def fake_evaluate(problem, theta, train, validation, grad=True):
        t = np.asarray(theta)
        c = float(np.sum((t - 3.0) ** 2)) / 3.0
        return dict(train_cost=c, grad=[float(g) for g in 2 * (t - 3.0) / 3.0], train_failed=0,
                    val_cost=c * 1.1, val_failed=0, train_terms={"tracking": c / 7.0},
                    val_terms={"tracking": float("nan"), "effort": float("inf")})

    monkeypatch.setattr(opt, "_evaluate", fake_evaluate)
    problem = _problem(ej.FeedbackLinearization(10.0, 10.0))
    prof = _profiles(2)
    opts = tn.TuneOptions(optimizer=tn.adam(0.1), require_descent=False, max_steps=5,
                          checkpoint_every=2)
    full = tn.tune(problem, prof, prof, options=opts, checkpoint=tmp_path / "a.json")

    def stop_at_3(row):
        if row["step"] == 3:
            raise _Interrupt

    with pytest.raises(_Interrupt):
        tn.tune(problem, prof, prof, options=opts, checkpoint=tmp_path / "b.json",
                callback=stop_at_3)

    def refuse(token):
        raise ValueError(token)

    saved = json.loads((tmp_path / "b.json").read_text(), parse_constant=refuse)
    assert saved["step"] == 2 and saved["ev"]["val_terms"]["effort"] == {"float": "inf"}
    resumed = tn.tune(problem, prof, prof, options=opts, checkpoint=tmp_path / "b.json",
                      resume=True)
    assert resumed.resumed_from == 2 and resumed.steps == full.steps == 5
    np.testing.assert_array_equal(resumed.gains, full.gains)
    assert encode_floats(resumed.history) == encode_floats(full.history)
    assert np.isnan(full.history[-1]["val_tracking"])  # the NaNs were there to lose
    # a checkpoint that does not fit is refused with a CheckpointError (a ValueError)
    saved["theta"] = saved["theta"][:1]
    (tmp_path / "b.json").write_text(json.dumps(saved))
    with pytest.raises(tn.CheckpointError, match=r"b\.json: theta has 1 values, expected 2"):
        tn.tune(problem, prof, prof, options=opts, checkpoint=tmp_path / "b.json", resume=True)


def test_a_step_that_raises_validation_cost_is_rejected(monkeypatch):
    """With a fake batch cost whose validation cost rises after the first step,
    the loop rejects, halves the step and stops after `max_backtracks`."""
    import energyjax.tuning._optimise as opt

    problem = _problem(ej.FeedbackLinearization(10.0, 10.0))
    calls = []

    def fake_evaluate(problem, theta, train, validation, grad=True):
        calls.append(np.asarray(theta))
        first = len(calls) == 1
        return dict(train_cost=1.0 if first else 0.5, grad=[1.0, 1.0], train_failed=0,
                    val_cost=1.0 if first else 2.0, val_failed=0, train_terms={}, val_terms={})

    monkeypatch.setattr(opt, "_evaluate", fake_evaluate)
    res = tn.tune(problem, _profiles(2), _profiles(2, seed=5),
                  options=tn.TuneOptions(optimizer=tn.adam(0.1), require_descent=False,
                                         max_steps=10, max_backtracks=3))
    assert res.stop_reason.startswith("3 rejected")
    assert [h["accepted"] for h in res.history] == [True, False, False, False]
    np.testing.assert_allclose(res.gains, [10.0, 10.0])
    steps = [np.linalg.norm(c - calls[0]) for c in calls[1:]]
    np.testing.assert_allclose(steps[1] / steps[0], 0.5)
    np.testing.assert_allclose(steps[2] / steps[0], 0.25)


def test_failures_rising_rejects_the_step(monkeypatch):
    import energyjax.tuning._optimise as opt

    problem = _problem(ej.FeedbackLinearization(10.0, 10.0))
    n = []

    def fake_evaluate(problem, theta, train, validation, grad=True):
        n.append(1)
        first = len(n) == 1
        return dict(train_cost=1.0 if first else 0.1, grad=[1.0, 1.0], train_failed=0 if first else 1,
                    val_cost=1.0 if first else 0.1, val_failed=0, train_terms={}, val_terms={})

    monkeypatch.setattr(opt, "_evaluate", fake_evaluate)
    options = tn.TuneOptions(optimizer=tn.adam(0.1), require_descent=False, max_backtracks=2)
    res = tn.tune(problem, _profiles(2), _profiles(2), options=options)
    assert not any(h["accepted"] for h in res.history[1:])


def test_gain_map_round_trip_and_errors():
    m = tn.GainMap(("K1", "K2"))
    g = jnp.array([10.0, 0.5])
    np.testing.assert_allclose(m.to_gains(m.to_theta(g)), g, rtol=1e-14)
    b = tn.GainMap(("K1", "K2"), jnp.array([1e-2, 1e-2]), jnp.array([1e4, 1e4]))
    np.testing.assert_allclose(b.to_gains(b.to_theta(g)), g, rtol=1e-12)
    assert float(b.to_gains(jnp.array([1e3, -1e3]))[0]) <= 1e4 * (1 + 1e-12)
    assert float(b.to_gains(jnp.array([1e3, -1e3]))[1]) >= 1e-2 * (1 - 1e-12)
    # slope 1 mid-range: a step in theta is a relative change of the gain
    mid = jnp.sqrt(jnp.array([1e-2 * 1e4] * 2))
    d = jax.jacfwd(lambda t: jnp.log(b.to_gains(t)))(b.to_theta(mid))
    np.testing.assert_allclose(jnp.diag(d), [1.0, 1.0], rtol=1e-12)
    with pytest.raises(ValueError, match="positive"):
        m.to_theta(jnp.array([1.0, -1.0]))
    with pytest.raises(ValueError, match="inside the bounds"):
        b.to_theta(jnp.array([1e5, 1.0]))
    with pytest.raises(ValueError, match="lower < upper"):
        tn.GainMap(("K1", "K2"), jnp.array([1.0, 1.0]), jnp.array([0.5, 2.0]))
    with pytest.raises(TypeError, match="has no default gains to tune"):
        tn.make_problem(PLANT, ej.Proportional(), horizon=1.0, y_ref=80.0, band=0.1,
                        nominal_load=1e3)


def test_projected_bounds_keep_the_slope_and_end_a_gain_on_its_bound(monkeypatch):
    """On J = |θ - 3|²/3 (optimum at gains e³ ≈ 20) with the first gain bounded by 5:
    with projected bounds every step stays in the box, the run ends with that gain on
    its bound, the other at its optimum, and stops on the gradient that is left (the
    component pushing out of the box does not count); the sigmoid map's slope at the
    same point is nearly gone."""
    import energyjax.tuning._optimise as opt

    monkeypatch.setattr(opt, "_evaluate", _quadratic)
    bounds = (jnp.array([1e-2, 1e-2]), jnp.array([5.0, 1e4]))
    problem = _problem(ej.FeedbackLinearization(1.0, 1.0), bounds=bounds,
                       projected_bounds=True)
    gm = problem.gain_map
    assert gm.projected and float(jax.jacfwd(lambda t: jnp.log(gm.to_gains(t))[0])(
        jnp.log(jnp.array([4.9, 1.0])))[0]) == 1.0  # slope 1 up to the bound
    res = tn.tune(problem, _profiles(2), _profiles(2),
                  options=tn.TuneOptions(optimizer=tn.lbfgs(1.0), max_steps=30))
    np.testing.assert_allclose(res.gains, [5.0, np.exp(3.0)], rtol=1e-9)
    assert res.stop_reason.startswith("relative gradient")
    assert all(h["K1"] <= 5.0 for h in res.history)  # never out of the box
    sig = tn.GainMap(("K1", "K2"), *bounds)
    slope = jax.jacfwd(lambda t: jnp.log(sig.to_gains(t))[0])(
        sig.to_theta(jnp.array([4.99, 1.0])))[0]
    assert float(slope) < 0.01
    # the box: clipped in θ, gains on a bound accepted, outside refused
    np.testing.assert_allclose(gm.project(jnp.array([10.0, -10.0])),
                               np.log([5.0, 1e-2]), rtol=1e-14)
    np.testing.assert_allclose(gm.to_theta(jnp.array([5.0, 1.0])), np.log([5.0, 1.0]))
    with pytest.raises(ValueError, match="within the bounds"):
        gm.to_theta(jnp.array([6.0, 1.0]))
    with pytest.raises(ValueError, match="GainMap.projected holds the gains in their "
                                         "bounds: give lower and upper"):
        tn.GainMap(("K1", "K2"), projected=True)


def test_samplers_are_seeded_and_share_one_structure():
    fam = tn.LoadFamily.sums()
    a = tn.sample_profiles(PLANT, fam, INITIAL, 5, seed=3)
    b = tn.sample_profiles(PLANT, fam, INITIAL, 5, seed=3)
    c = tn.sample_profiles(PLANT, fam, INITIAL, 5, seed=4)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(a.x0, c.x0)
    assert all(leaf.shape[0] == 5 for leaf in jax.tree.leaves(a))
    assert len(a.load.terms) == 1 + 2 + 1 + 1
    # consistent initial states are equilibria of the plant under P(0)
    cons = tn.sample_profiles(PLANT, fam, tn.InitialStates(output=(79.0, 80.0)), 4, seed=0)
    P0 = jax.vmap(type(cons.load).power)(cons.load, jnp.zeros(4))
    rates = jax.vmap(PLANT.vector_field)(cons.x0, cons.u0, P0, jnp.zeros(4))
    np.testing.assert_allclose(rates, 0.0, atol=1e-9)
    train, val = tn.train_validation(PLANT, fam, INITIAL, 4, 4, seed=0)
    assert not np.array_equal(train.x0, val.x0)


def test_band_limited_loads_have_bounded_first_and_second_derivatives():
    f_max = 0.5
    prof = tn.sample_profiles(PLANT, tn.LoadFamily.band_limited(n=6, f_max=f_max), INITIAL, 16, seed=1)
    ts = jnp.linspace(0.0, 20.0, 2001)
    amps = sum(prof.params[f"sine{k}_amplitude"] for k in range(6))
    freqs = jnp.stack([prof.params[f"sine{k}_frequency"] for k in range(6)])
    assert float(freqs.min()) >= f_max / 10 and float(freqs.max()) <= f_max

    def rates(load):
        d1 = jax.vmap(jax.grad(load.power))(ts)
        d2 = jax.vmap(jax.grad(jax.grad(load.power)))(ts)
        return jnp.max(jnp.abs(d1)), jnp.max(jnp.abs(d2))

    d1, d2 = jax.vmap(rates)(prof.load)
    w = 2 * np.pi * f_max
    assert np.all(d1 <= w * amps * (1 + 1e-12)) and np.all(d2 <= w**2 * amps * (1 + 1e-12))
    assert np.all(d1 > 0.1 * w / 10 * amps)  # not trivially flat
    with pytest.raises(ValueError, match="f_max"):
        tn.LoadFamily.band_limited(f_max=0.0)


def test_bad_inputs_name_the_quantity():
    with pytest.raises(ValueError, match="n_steps"):
        tn.LoadFamily(n_steps=-1)
    with pytest.raises(ValueError, match="step_rate"):
        tn.LoadFamily(step_rate=(0.0, 1.0))
    with pytest.raises(ValueError, match="base"):
        tn.LoadFamily(base=(2.0, 1.0))
    with pytest.raises(ValueError, match="spread"):
        tn.InitialStates(output=(79.0, 80.0), spread=1.5)
    with pytest.raises(ValueError, match="wear"):
        tn.CostWeights(wear=-1.0)
    with pytest.raises(TypeError, match="optimizer must be an optax"):
        tn.TuneOptions(optimizer="sgd")
    with pytest.raises(ValueError, match="band"):
        tn.cost_scales(PLANT, 80.0, 1e3, 0.0)


def test_cost_terms_are_normalised_by_their_scales():
    """A hand-made solution: constant errors give terms equal to (error/scale)^2."""
    scales = tn.cost_scales(PLANT, 80.0, 1000.0, 0.1)
    T, e_y, e_u = 2.0, 0.3, 1.2
    ts = jnp.array([0.0, T])
    q = dict(tracking=jnp.array([0.0, T * e_y**2]), tracking_t=jnp.array([0.0, T**2 / 2 * e_y**2]),
             effort=jnp.array([0.0, T * e_u**2]), wear=jnp.array([0.0, 0.0]),
             energy=jnp.array([0.0, 0.0]), power=jnp.array([0.0, 0.0]),
             overshoot=jnp.array([0.0, 0.0]))

    class Sol:
        pass

    sol = Sol()
    sol.ts, sol.quadratures = ts, q
    terms = tn.cost_terms(sol, scales)
    np.testing.assert_allclose(terms["tracking"], (e_y / 0.1) ** 2)
    np.testing.assert_allclose(terms["tracking_late"], (e_y / 0.1) ** 2)
    np.testing.assert_allclose(terms["effort"], (e_u / float(scales.u)) ** 2)
    np.testing.assert_allclose(float(scales.E), PLANT.C * 80.0 * 0.1 - PLANT.L * 1e6 / 80**3 * 0.1,
                               rtol=1e-12)
    total, _ = tn.trajectory_cost(sol, tn.CostWeights(), scales)
    w = tn.CostWeights()
    np.testing.assert_allclose(total, w.tracking * 9.0 + w.effort * terms["effort"])


@pytest.mark.slow
def test_lbfgs_option_takes_decreasing_steps():
    # same problem and sizes as the resume test: the compiled batch functions are reused
    problem = _problem(ej.FeedbackLinearization(10.0, 10.0), rtol=1e-8, atol=1e-8,
                       bounds=(jnp.full(2, 1e-2), jnp.full(2, 1e4)))
    train, val = tn.train_validation(PLANT, FAMILY, INITIAL, 3, 3, seed=1)
    res = tn.tune(problem, train, val,
                  options=tn.TuneOptions(optimizer=tn.lbfgs(1.0), require_descent=True,
                                         max_steps=5))
    accepted = [h["train_cost"] for h in res.history if h["accepted"]]
    assert len(accepted) >= 3
    assert all(b < a for a, b in zip(accepted, accepted[1:]))
    assert accepted[-1] < 0.8 * accepted[0]


# -- the optimiser: any optax transformation; its acceptance rule an explicit option -----


def _quadratic(problem, theta, train, validation, grad=True):
    """A stand-in evaluation: J = |θ - 3|² / 3 on train, 1.1 J on validation."""
    t = np.asarray(theta)
    c = float(np.sum((t - 3.0) ** 2)) / 3.0
    return dict(train_cost=c, grad=[float(g) for g in 2 * (t - 3.0) / 3.0], train_failed=0,
                val_cost=1.1 * c, val_failed=0, train_terms={}, val_terms={})


@pytest.mark.parametrize(
    "optimizer, require_descent, accepted",
    [("sgd", False, [True] * 4), ("sgd", True, [True, False, False]),
     ("lbfgs", True, [True, False, False])],
    ids=["sgd", "sgd-descent", "lbfgs-descent"],
)
def test_a_user_transformation_steps_and_require_descent_decides(monkeypatch, optimizer,
                                                                 require_descent, accepted):
    """Every trial point after the start raises the train cost (1 -> 2) and lowers the
    validation cost (1 -> 0.5): accepted unless `require_descent`, whatever the
    transformation; the trial points are those of the transformation passed."""
    import optax

    import energyjax.tuning._optimise as opt

    calls = []

    def fake_evaluate(problem, theta, train, validation, grad=True):
        calls.append(np.asarray(theta))
        first = len(calls) == 1
        return dict(train_cost=1.0 if first else 2.0, grad=[1.0, -2.0], train_failed=0,
                    val_cost=1.0 if first else 0.5, val_failed=0, train_terms={},
                    val_terms={})

    monkeypatch.setattr(opt, "_evaluate", fake_evaluate)
    problem = _problem(ej.FeedbackLinearization(10.0, 10.0))
    transform = (optax.sgd(0.25) if optimizer == "sgd"
                 else optax.chain(optax.scale_by_lbfgs(), optax.scale(-1.0)))
    options = tn.TuneOptions(optimizer=transform, require_descent=require_descent,
                             max_steps=3, max_backtracks=2)
    res = tn.tune(problem, _profiles(2), _profiles(2), options=options)
    assert [h["accepted"] for h in res.history] == accepted
    step = calls[1] - calls[0]
    if optimizer == "sgd":  # -0.25 ∇J
        np.testing.assert_allclose(step, [-0.25, 0.5], rtol=1e-14)
    else:  # L-BFGS starts along -∇J
        np.testing.assert_allclose(step / np.linalg.norm(step),
                                   np.array([-1.0, 2.0]) / 5**0.5, rtol=1e-14)
    if accepted[1]:  # θ_k = θ_0 + k step, the gradient being fixed
        for k, theta in enumerate(calls):
            np.testing.assert_allclose(theta, calls[0] + k * step, rtol=1e-14)
    else:  # rejected: half the step from the same point, with the same optimiser state
        np.testing.assert_allclose(calls[2] - calls[0], step / 2, rtol=1e-14)
        np.testing.assert_allclose(res.gains, [10.0, 10.0], rtol=1e-14)


def test_the_lbfgs_chain_minimises_a_quadratic_in_two_steps(monkeypatch):
    """On J = |θ - 3|²/3 the first L-BFGS step is along -∇J and the second, with the
    curvature learnt from the first, lands on the minimum (θ = 3, gains e³)."""
    import energyjax.tuning._optimise as opt

    monkeypatch.setattr(opt, "_evaluate", _quadratic)
    problem = _problem(ej.FeedbackLinearization(10.0, 10.0))
    res = tn.tune(problem, _profiles(2), _profiles(2),
                  options=tn.TuneOptions(optimizer=tn.lbfgs(1.0), require_descent=True,
                                         max_steps=2))
    costs = [h["train_cost"] for h in res.history]
    assert all(h["accepted"] for h in res.history) and costs[2] < costs[1] < costs[0]
    np.testing.assert_allclose(res.gains, np.exp(3.0), rtol=1e-12)


def test_a_checkpoint_is_refused_by_another_optimiser(tmp_path, monkeypatch):
    """The optimiser's fingerprint tells apart another transformation, the same one with
    another learning rate, another name and another acceptance rule; an equal
    transformation built again resumes."""
    import optax

    import energyjax.tuning._optimise as opt

    monkeypatch.setattr(opt, "_evaluate", _quadratic)
    problem = _problem(ej.FeedbackLinearization(10.0, 10.0))
    prof = _profiles(2)
    path = tmp_path / "ck.json"

    def run(**kw):
        return tn.tune(problem, prof, prof, checkpoint=path, resume=True,
                       options=tn.TuneOptions(max_steps=2, **kw))

    assert run(optimizer=optax.adam(0.1), require_descent=False).resumed_from is None
    for kw, field in [(dict(optimizer=optax.adam(0.2)), "options.optimizer"),
                      (dict(optimizer=optax.adam(0.1, b1=0.8)), "options.optimizer"),
                      (dict(optimizer=optax.sgd(0.1)), "options.optimizer"),
                      (dict(optimizer_name="adam 0.1"), "options.optimizer"),
                      (dict(require_descent=True), "options.require_descent"),
                      (dict(improvement_on="train"), "options.improvement_on")]:
        kw = dict(dict(optimizer=optax.adam(0.1), require_descent=False), **kw)
        message = rf"different run \({field}: .* there, .* here\)"
        with pytest.raises(tn.CheckpointError, match=message):
            run(**kw)
    assert run(optimizer=tn.adam(0.1), require_descent=False).resumed_from == 2
    path.unlink()
    assert run().resumed_from is None  # TuneOptions' default: L-BFGS with descent
    assert run(optimizer=tn.lbfgs(1.0), require_descent=True).resumed_from == 2


def test_an_optimiser_that_is_not_an_optax_transformation_is_a_type_error():
    import optax

    adam = optax.adam(0.1)
    for bad in ("adam", (adam.init, adam.update), None):
        with pytest.raises(TypeError, match="optimizer must be an optax.GradientTransform"):
            tn.TuneOptions(optimizer=bad)
    with pytest.raises(TypeError, match="require_descent must be True or False"):
        tn.TuneOptions(require_descent="yes")
    with pytest.raises(ValueError, match="learning_rate"):
        tn.lbfgs(float("nan"))
    # optax.lbfgs()'s zoom line search needs a value_fn the loop does not give
    problem = _problem(ej.FeedbackLinearization(10.0, 10.0))
    with pytest.raises(TypeError, match=r"value_fn.*tuning\.lbfgs\(\)"):
        tn.tune(problem, _profiles(2), _profiles(2),
                options=tn.TuneOptions(optimizer=optax.lbfgs()))


def test_with_require_descent_a_step_needs_the_armijo_decrease(monkeypatch):
    """A fall of the train cost smaller than c ∇J·Δθ is rejected; with c = 0 it is taken."""
    import energyjax.tuning._optimise as opt

    problem = _problem(ej.FeedbackLinearization(10.0, 10.0))

    def run(armijo):
        calls = []

        def fake_evaluate(problem, theta, train, validation, grad=True):
            calls.append(np.asarray(theta))
            # the first trial lowers J by 1e-6 only, along a gradient of norm ~1.4
            J = 1.0 if len(calls) == 1 else 1.0 - 1e-6
            return dict(train_cost=J, grad=[1.0, 1.0], train_failed=0, val_cost=1.0,
                        val_failed=0, train_terms={}, val_terms={})

        monkeypatch.setattr(opt, "_evaluate", fake_evaluate)
        options = tn.TuneOptions(optimizer=tn.lbfgs(1.0), require_descent=True, max_steps=1,
                                 armijo=armijo)
        return tn.tune(problem, _profiles(2), _profiles(2, seed=5), options=options)

    assert [h["accepted"] for h in run(1e-4).history] == [True, False]
    assert [h["accepted"] for h in run(0.0).history] == [True, True]
    with pytest.raises(ValueError, match="TuneOptions.armijo"):
        tn.TuneOptions(armijo=-1.0)


def test_the_relative_improvement_rule_reads_the_validation_cost(monkeypatch):
    """The train cost keeps falling by 1 % a step while the validation cost is flat: the
    default stops on the validation cost after `patience` accepted steps; measured on
    the train cost the loop runs to `max_steps`."""
    import energyjax.tuning._optimise as opt

    problem = _problem(ej.FeedbackLinearization(10.0, 10.0))

    def run(**kw):
        calls = []

        def fake_evaluate(problem, theta, train, validation, grad=True):
            calls.append(1)
            J = 0.99 ** len(calls)
            return dict(train_cost=J, grad=[-1.0, -1.0], train_failed=0, val_cost=1.0,
                        val_failed=0, train_terms={}, val_terms={})

        monkeypatch.setattr(opt, "_evaluate", fake_evaluate)
        options = tn.TuneOptions(optimizer=tn.adam(0.01), require_descent=False, max_steps=12,
                                 patience=3, **kw)
        return tn.tune(problem, _profiles(2), _profiles(2, seed=5), options=options)

    res = run()
    assert res.steps == 3 and res.stop_reason.startswith("relative improvement of the "
                                                          "validation cost over 3 steps")
    assert run(improvement_on="train").stop_reason == "max_steps (12)"
    with pytest.raises(ValueError, match="improvement_on must be 'validation' or 'train'"):
        tn.TuneOptions(improvement_on="val")


def test_limits_enter_the_tuning_cost():
    """A current rating below the transient's peak shows in the `limit` term, weighted
    into the cost, with a finite gradient through the smooth saturation."""
    limits = ej.Limits(u_min=0.0, u_max=160.0, x_max=jnp.array([12.0, jnp.inf]), width=0.5)
    weights = tn.CostWeights(limit=2.0)
    problem = _problem(ej.FeedbackLinearization(10.0, 10.0), limits=limits, weights=weights)
    theta = problem.gain_map.to_theta(problem.gains())
    out = tn.batch_value_and_grad(problem, theta, _profiles(2))
    assert int(out.n_failed) == 0 and float(out.terms["limit"]) > 0
    total = sum(getattr(weights, k) * float(v) for k, v in out.terms.items())
    assert float(out.cost) == pytest.approx(total, rel=1e-12)
    assert np.all(np.isfinite(np.asarray(out.grad)))


def test_any_positive_scalar_field_of_a_controller_can_be_tuned():
    """A benchmark tuned like an energy law: params names its fields."""
    bench = ej.Proportional(5.0, 0.5)
    problem = _problem(bench, params=("K_i", "K_v"))
    assert problem.gain_names == ("K_i", "K_v")
    np.testing.assert_allclose(problem.gains(), [5.0, 0.5])
    moved = problem.controller_with(jnp.array([6.0, 0.7]))
    assert isinstance(moved, ej.Proportional)
    assert (float(moved.K_i), float(moved.K_v)) == (6.0, 0.7)
    with pytest.raises(TypeError, match="pass params"):
        _problem(bench)
    with pytest.raises(ValueError, match="params must name scalar array fields"):
        _problem(bench, params=("K_i", "gain"))
    with pytest.raises(ValueError, match=r"plant\.<field> of InverterRLC\), got 'plant\.Q'"):
        _problem(bench, params=("K_i", "plant.Q"))
    # a plant parameter, tuned with the controller's
    both = _problem(bench, params=("K_i", "plant.C"))
    np.testing.assert_allclose(both.gains(), [5.0, float(PLANT.C)])
    moved = both.with_gains(jnp.array([6.0, 1e-2]))
    assert (float(moved.controller.K_i), float(moved.plant.C)) == (6.0, 1e-2)
    assert float(moved.plant.L) == float(PLANT.L)


class _Outer(eqx.Module):
    """A controller-like module holding another: its fields are reached by dotted names."""

    inner: ej.Proportional
    K: jnp.ndarray


def test_params_selected_as_eqx_tree_at_does_name_the_same_problem():
    """`params=lambda plant, controller: (...)` selects fields as `eqx.tree_at`'s where
    does: the same problem as their names; nested fields get dotted names; computing
    with a field, or selecting one twice, is refused."""
    from energyjax.tuning._problem import _selected_names

    bench = ej.Proportional(5.0, 0.5)
    by_name = _problem(bench, params=("K_i", "plant.C"))
    by_where = _problem(bench, params=lambda p, c: (c.K_i, p.C))
    assert by_where.gain_names == ("K_i", "plant.C")
    assert bool(eqx.tree_equal(by_name, by_where))
    assert _problem(bench, params=lambda p, c: c.K_v).gain_names == ("K_v",)
    outer = _Outer(bench, jnp.asarray(2.0))
    assert _selected_names(PLANT, outer, lambda p, c: (c.inner.K_i, c.K, p.R)) == (
        "inner.K_i", "K", "plant.R")
    with pytest.raises(ValueError, match="must select fields .* not compute with them"):
        _problem(bench, params=lambda p, c: (2 * c.K_i,))
    with pytest.raises(ValueError, match="selects a field twice"):
        _problem(bench, params=lambda p, c: (c.K_i, c.K_i))
    with pytest.raises(ValueError, match="item 0 is float"):
        _problem(bench, params=lambda p, c: (1.0,))


def test_lbfgs_restarts_where_its_direction_does_not_descend(monkeypatch):
    """After a curvature pair of negative curvature, L-BFGS proposes an uphill step;
    the loop restarts the optimiser and steps along -grad instead."""
    import energyjax.tuning._optimise as opt

    problem = _problem(ej.FeedbackLinearization(10.0, 10.0))
    calls = []

    def fake_evaluate(problem, theta, train, validation, grad=True):
        calls.append(np.asarray(theta))
        k = len(calls)
        grad = [1.0, 0.0] if k == 1 else [3.0, 0.0]  # the slope grows along the step
        J = {1: 1.0, 2: 0.5}.get(k, 0.4)
        return dict(train_cost=J, grad=grad, train_failed=0, val_cost=J, val_failed=0,
                    train_terms={}, val_terms={})

    monkeypatch.setattr(opt, "_evaluate", fake_evaluate)
    options = tn.TuneOptions(optimizer=tn.lbfgs(1.0), require_descent=True, max_steps=2)
    res = tn.tune(problem, _profiles(2), _profiles(2, seed=5), options=options)
    assert [h["accepted"] for h in res.history] == [True, True, True]
    first, second = calls[1] - calls[0], calls[2] - calls[1]
    assert first[0] < 0 and second[0] < 0  # both steps descend along -grad


def _valley(calls):
    """A stand-in evaluation recording `(theta, grad, validation given)`: J = |θ - 3|²/3 on
    train; on validation the same until θ has moved 0.5 from the start, beyond which it
    rises steeply: the first L-BFGS step (0.71 in each θ) is rejected and its half
    accepted; the steps that follow creep up to that edge until none is accepted. The
    start is θ = 0 (gains 1)."""

    def evaluate(problem, theta, train, validation, grad=True):
        t = np.asarray(theta)
        calls.append((t, grad, validation is not None))
        c = float(np.sum((t - 3.0) ** 2)) / 3.0
        moved = float(np.max(np.abs(t)))
        val = c if moved <= 0.5 + 1e-12 else c + 100.0 * (moved - 0.5)
        return dict(train_cost=c, grad=[float(g) for g in 2 * (t - 3.0) / 3.0],
                    train_failed=0, val_cost=val, val_failed=0, train_terms={},
                    val_terms={})

    return evaluate


def _valley_run(monkeypatch, **kw):
    import energyjax.tuning._optimise as opt

    calls = []
    monkeypatch.setattr(opt, "_evaluate", _valley(calls))
    problem = _problem(ej.FeedbackLinearization(1.0, 1.0))
    options = dict(optimizer=tn.lbfgs(1.0), xtol=1e-2, max_steps=60, gtol=0.0, ftol=0.0)
    options = tn.TuneOptions(**{**options, **kw.pop("options", {})})
    res = tn.tune(problem, _profiles(2), _profiles(2, seed=5), options=options, **kw)
    return res, calls


def test_a_backtrack_is_evaluated_by_value_and_its_gradient_only_once_accepted(monkeypatch):
    res, calls = _valley_run(monkeypatch, options=dict(max_steps=2))
    # the start and the first trial: value and gradient with validation; the backtrack:
    # value only; accepted, so its train gradient follows (without validation)
    assert [(g, v) for _, g, v in calls] == [(True, True), (True, True), (False, True),
                                             (True, False)]
    np.testing.assert_array_equal(calls[3][0], calls[2][0])
    rows = res.history
    assert [(r["accepted"], r["value_evals"], r["grad_evals"]) for r in rows] == [
        (True, 1, 1), (False, 1, 1), (True, 2, 1)]
    assert rows[1]["reason"] == "the validation cost rose" and rows[2]["reason"] == ""
    assert np.isfinite(rows[2]["grad_norm"])


def test_a_line_search_below_xtol_restarts_the_optimiser_then_converges(monkeypatch):
    """Where no step is accepted any more (the validation edge), the step halves until no
    gain changes by more than xtol; an optimiser with curvature memory is then restarted
    at θ (scale 1 again), and when a search from a fresh state also ends below xtol the
    run stops, converged in the gains, at the last accepted point."""
    res, _ = _valley_run(monkeypatch)
    rows = res.history
    restarts = [r["step"] for r in rows if r["reason"].endswith("the optimiser restarted")]
    assert restarts and rows[restarts[-1] + 1]["scale"] == 1.0
    for k in restarts:  # a restart follows a trial that moved less than xtol
        moved = np.max(np.abs(np.log([rows[k]["K1"], rows[k]["K2"]])
                              - np.log([rows[k - 1]["K1"], rows[k - 1]["K2"]])))
        assert moved < 1e-2 or not rows[k - 1]["accepted"]
    assert res.stop_reason.startswith("converged in the gains: no step changing a gain by "
                                      "more than xtol = 0.01")
    assert res.stop_reason.endswith("(the last: the validation cost rose)")
    last_accepted = [r for r in rows if r["accepted"]][-1]
    np.testing.assert_allclose(res.gains, [last_accepted["K1"], last_accepted["K2"]])
    assert np.max(np.abs(np.log(res.gains))) <= 0.5 + 1e-12  # inside the edge
    assert np.max(np.abs(np.log([rows[-1]["K1"], rows[-1]["K2"]]) - np.log(res.gains))) < 1e-2
    # a rejected backtrack costs two forward passes and no gradient
    for prev, r in zip(rows, rows[1:]):
        backtrack = not prev["accepted"] and not prev["reason"].endswith("restarted")
        if backtrack and not r["accepted"]:
            assert (r["value_evals"], r["grad_evals"]) == (2, 0)


def test_a_run_resumed_from_any_checkpoint_equals_the_uninterrupted_run(monkeypatch,
                                                                        tmp_path):
    """Checkpoints after every iteration (including the restart and the backtracks):
    resuming from each gives the uninterrupted history, row for row."""
    import shutil

    ck = tmp_path / "ck.json"
    saved = []

    def keep(row):
        if ck.exists():
            shutil.copy(ck, tmp_path / f"ck{row['step']}.json")
            saved.append(row["step"])

    full, _ = _valley_run(monkeypatch, options=dict(checkpoint_every=1), checkpoint=ck,
                          callback=keep)
    assert len(saved) == full.steps >= 10
    for step in saved[:-1]:
        shutil.copy(tmp_path / f"ck{step}.json", ck)
        res, calls = _valley_run(monkeypatch, options=dict(checkpoint_every=1),
                                 checkpoint=ck, resume=True)
        assert res.resumed_from == step
        assert json.dumps(res.history) == json.dumps(full.history)
        assert res.stop_reason == full.stop_reason
        np.testing.assert_array_equal(res.gains, full.gains)


def test_reverse_mode_gives_the_forward_mode_gradient():
    """`gradient="reverse"` (a backward pass through each sample's solve) gives the batch
    cost and gradient of forward mode, plant parameter included. An explicit solver compiles
    in about half the time of the Rosenbrock default, with which the two modes agree to
    1e-9 (`benchmarks/tuning_gradient_mode.py`)."""
    import dataclasses

    import diffrax as dfx

    problem = _problem(ej.FeedbackLinearization(10.0, 10.0), params=("K1", "K2", "plant.C"),
                       solver=dfx.Tsit5(), rtol=1e-8, atol=1e-8)
    theta = problem.gain_map.to_theta(problem.gains())
    profiles = _profiles(2)
    fwd = tn.batch_value_and_grad(problem, theta, profiles)
    rev = tn.batch_value_and_grad(dataclasses.replace(problem, gradient="reverse"), theta,
                                  profiles)
    assert int(fwd.n_failed) == int(rev.n_failed) == 0
    np.testing.assert_allclose(rev.cost, fwd.cost, rtol=1e-10)
    np.testing.assert_allclose(rev.grad, fwd.grad, rtol=1e-7)
    with pytest.raises(ValueError, match="gradient must be one of"):
        dataclasses.replace(problem, gradient="backward")


# -- networks -------------------------------------------------------------------------


def _two_node_problem(**kw):
    net = two_node()
    return net, tn.NetworkTuningProblem(net, horizon=0.01, communication=ej.Sampled(1e-3),
                                        chunk_size=2, rtol=1e-11, atol=1e-11, **kw)


def test_network_gains_per_source_or_shared_round_trip():
    net = ej.ring4(controller=ej.FeedbackLinearization(10.0, 10.0))
    per = tn.NetworkTuningProblem(net)
    assert per.gain_names[:3] == ("n1.K1", "n1.K2", "n2.K1") and len(per.gain_names) == 8
    g = jnp.arange(1.0, 9.0)
    moved = per.network_with(g)
    np.testing.assert_array_equal(moved.sources.controller.K1, [1.0, 3.0, 5.0, 7.0])
    np.testing.assert_array_equal(per.gains(moved), g)
    shared = tn.NetworkTuningProblem(net, shared=True)
    assert shared.gain_names == ("K1", "K2")
    np.testing.assert_array_equal(shared.network_with(jnp.array([2.0, 3.0])).sources.controller.K2,
                                  [3.0] * 4)
    # the default gradient: sensitivities for the shared pair, reverse for the 8 gains
    assert (shared.gradient_mode, per.gradient_mode) == ("sensitivity", "reverse")
    import diffrax as dfx

    assert tn.NetworkTuningProblem(net, shared=True, solver=dfx.Tsit5()).gradient_mode == \
        "reverse"  # an explicit solver cannot take the sensitivities
    assert tn.NetworkTuningProblem(net, gradient="forward").gradient_mode == "forward"
    with pytest.raises(ValueError, match="gradient must be one of"):
        tn.NetworkTuningProblem(net, gradient="adjoint")
    with pytest.raises(TypeError, match="FBLC or SMC at the sources"):
        tn.NetworkTuningProblem(ej.ring4(controller=ej.Proportional()))
    with pytest.raises(TypeError, match="sources run controllers"):
        tn.NetworkTuningProblem(ej.ring4())


def test_network_tuning_gradient_under_a_digital_implementation_matches_differences():
    """Every source's law averaged at 10 kHz (`Network.with_digital`): the delay breaks
    the law's exact rejection under ideal communication, so the cost has a gradient in
    the gains; forward mode against central differences (1e-3)."""
    import diffrax as dfx

    net = two_node().with_digital(ej.Digital(1e-4))
    prob = tn.NetworkTuningProblem(net, horizon=0.01, chunk_size=2, rtol=1e-10, atol=1e-10,
                                   shared=True, gradient="forward", solver=dfx.Tsit5())
    prof = tn.network_profiles(net, 2, seed=0, horizon=0.01)
    theta = prob.gain_map.to_theta(jnp.array([10.0, 10.0]))
    bg = tn.batch_value_and_grad(prob, theta, prof)
    assert int(bg.n_failed) == 0
    fd = central_differences(prob, theta, prof, h=3e-2)
    np.testing.assert_allclose(np.asarray(bg.grad), fd, rtol=1e-3)


@pytest.mark.parametrize("mode", ["forward", "sensitivity"])
def test_network_batch_gradient_through_a_sampled_link_matches_central_differences(mode):
    """The network's tuning cost through a zero-order hold (per-period solves in a scan)
    differentiated in forward mode (through the solver, Tsit5; or by sensitivities in the
    default Rodas5's steps, the held draw's tangent carried from period to period)
    equals central differences of its value. The cost is
    flat in the gains (the stale draw, not the gains, sets the error: ∂J/∂θ ~ 1e-3 J),
    so the differences need tight tolerances and a wide step; they agree to 1 % (the
    smaller component to 0.2 % of the gradient's size)."""
    import diffrax as dfx

    # an explicit solver: the gradient's equality with the differences does not depend on
    # it, and without Rodas5's Jacobian of the nested jvps the compile is several times
    # shorter
    net, prob = _two_node_problem(shared=True, gradient=mode,
                                  solver=dfx.Tsit5() if mode == "forward" else None)
    prof = tn.network_profiles(net, 2, seed=0, horizon=0.01)
    theta = prob.gain_map.to_theta(jnp.array([10.0, 10.0]))
    bg = tn.batch_value_and_grad(prob, theta, prof)
    assert int(bg.n_failed) == 0 and float(bg.cost) > 0
    # A step of 3e-3 in log-gain. The differences of the cost are about 1e-9 of it, within
    # reach of the adaptive solve's step decisions: under PI step-size control (the
    # default) the K1 difference was 1.4 % off at h = 1e-2 and 0.013 % at 3e-3; under
    # integral control 0.05 % and 0.03 %. The forward-mode gradient itself was the same to
    # 1e-6 relative under both controllers.
    fd = central_differences(prob, theta, prof, h=3e-3)
    # K1's component is 1/45 of K2's, and its differences sit at the solve's noise: the
    # same code compiled by XLA's other CPU emitters (the suite's, tests/conftest.py) put
    # them 3.9 % from the gradient (3e-8 of 8e-7). So each component to 1 %, or within
    # 0.2 % of the gradient's size.
    np.testing.assert_allclose(np.asarray(bg.grad), fd, rtol=1e-2,
                               atol=2e-3 * float(np.max(np.abs(fd))))
    assert np.all(np.abs(fd) > 1e-4 * float(bg.cost))


def test_a_load_family_that_does_not_fit_the_run_is_named():
    fam = tn.LoadFamily.steps(n=1)  # the paper's: about 1 kW, steps at seconds
    assert tn.check_family(fam, horizon=100.0, nominal_load=1000.0) == []
    problems = tn.check_family(fam, horizon=0.05, nominal_load=50.0)
    assert any("step_time" in p and "horizon 0.05 s" in p for p in problems), problems
    assert any("nominal load 50 W" in p for p in problems), problems
    with pytest.warns(UserWarning, match="does not fit the run"):
        tn.train_validation(ej.InverterRLC(), fam, tn.InitialStates(output=(79.0, 80.0)), 2, 2,
                            horizon=0.05, nominal_load=50.0)


def test_validation_at_the_end_only_evaluates_it_once_at_the_tuned_gains(monkeypatch,
                                                                        tmp_path):
    """`validation="end"`: no trial is evaluated on (or rejected for) the validation set,
    which the valley's edge would stop; the run goes to the train optimum, then adds one
    row with the validation cost there. A finished run resumed adds nothing."""
    path = tmp_path / "ck.json"
    res, calls = _valley_run(monkeypatch, checkpoint=path,
                             options=dict(validation="end", gtol=1e-6))
    assert [v for _, _, v in calls] == [False] * (len(calls) - 1) + [True]
    last = res.history[-1]
    assert last["reason"] == "the validation cost at the tuned gains" and last["accepted"]
    assert (last["value_evals"], last["grad_evals"]) == (1, 0) and last["step"] == res.steps
    np.testing.assert_allclose(np.log(res.gains), 3.0, atol=1e-2)  # past the edge
    assert last["val_cost"] > last["train_cost"] + 100  # the edge's rise, read at the end
    assert "validation" not in res.stop_reason
    again, calls2 = _valley_run(monkeypatch, checkpoint=path, resume=True,
                                options=dict(validation="end", gtol=1e-6))
    key = [(r["step"], r["train_cost"], r["val_cost"], r["K1"]) for r in res.history]
    assert calls2 == [] and [(r["step"], r["train_cost"], r["val_cost"], r["K1"])
                             for r in again.history] == key
    with pytest.raises(ValueError, match="improvement_on='validation' needs the validation"):
        tn.TuneOptions(validation="end", improvement_on="validation")
    with pytest.raises(ValueError, match="validation must be 'steps' or 'end'"):
        tn.TuneOptions(validation="every")


def test_a_trial_that_rescues_a_failed_sample_is_not_held_to_the_larger_mean():
    """The mean over a set whose failed samples fell takes in the samples it left out
    before: a trial that rescues one is accepted on its failures, not rejected because
    the rescued sample's cost lifts the mean; with the failures unchanged the costs are
    compared as before."""
    import energyjax.tuning._optimise as opt

    options = tn.TuneOptions()
    ev = dict(train_cost=1.0, train_failed=0, val_cost=0.05, val_failed=1)
    rescued = dict(train_cost=0.5, train_failed=0, val_cost=0.12, val_failed=0)
    assert opt._rejection(options, ev, rescued, slope=-1.0) is None
    worse = dict(rescued, val_failed=1)
    assert opt._rejection(options, ev, worse, slope=-1.0) == "the validation cost rose"
    train_rescued = dict(train_cost=1.5, train_failed=0, val_cost=0.04, val_failed=1)
    assert opt._rejection(options, dict(ev, train_failed=1), train_rescued, slope=-1.0) is None
    assert opt._rejection(options, ev, train_rescued, slope=-1.0) == \
        "the train cost did not fall by the Armijo rule"
    assert opt._rejection(options, ev, dict(rescued, train_failed=2), slope=-1.0) == \
        "failed samples rose (1 -> 2)"
