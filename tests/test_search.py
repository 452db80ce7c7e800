"""The global start (`tuning.tune_global`): a batched space-filling design, then gradient
polish from the best candidates."""

import json
import shutil
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import energyjax as ej
from energyjax import tuning as tn

PLANT = ej.InverterRLC()
FAMILY = tn.LoadFamily.constant(base=(700.0, 1300.0))
INITIAL = tn.InitialStates(output=(78.5, 79.5), consistent=False, spread=0.01)
BOUNDS = (jnp.full(2, 1e-3), jnp.full(2, 1e3))


def _problem(**kw):
    kw.setdefault("bounds", BOUNDS)
    return tn.make_problem(PLANT, ej.FeedbackLinearization(10.0, 10.0), horizon=1.0,
                           y_ref=80.0, band=0.1, nominal_load=1000.0, rtol=1e-8,
                           atol=1e-8, **kw)


def _profiles(n=2, seed=0):
    return tn.sample_profiles(PLANT, FAMILY, INITIAL, n, seed)


def test_the_design_fills_the_log_box_one_point_per_stratum():
    start = tn.GlobalStart(candidates=8, seed=3)
    lo, hi = np.array([1e-2, 1.0]), np.array([1e4, 1e2])
    g = start.design(lo, hi)
    assert g.shape == (8, 2) and np.all((g > lo) & (g < hi))
    u = (np.log(g) - np.log(lo)) / (np.log(hi) - np.log(lo))
    for j in range(2):  # a Latin hypercube: each eighth of each log-range once
        assert sorted(np.floor(8 * u[:, j]).astype(int).tolist()) == list(range(8))
    np.testing.assert_array_equal(g, tn.GlobalStart(candidates=8, seed=3).design(lo, hi))
    assert not np.allclose(g, tn.GlobalStart(candidates=8, seed=4).design(lo, hi))


def test_candidate_costs_are_each_candidates_batch_cost():
    import diffrax as dfx

    problem, train = _problem(solver=dfx.Tsit5()), _profiles()  # the cheaper compile
    gains = np.array([[10.0, 10.0], [300.0, 40.0], [2.0, 0.5]])
    thetas = jnp.stack([problem.gain_map.to_theta(g) for g in gains])
    bc = tn.candidate_costs(problem, thetas, train)
    assert bc.costs.shape == (3, 2)
    for i in range(3):
        one = tn.batch_cost(problem, thetas[i], train)
        np.testing.assert_allclose(float(bc.cost[i]), float(one.cost), rtol=1e-10)
        assert int(bc.n_failed[i]) == int(one.n_failed)


def test_candidate_costs_take_a_network_problem():
    """A network's tuning problem and profiles (whose rate is a static field) batch the
    same way: each candidate's cost is its batch_cost."""
    src = ej.Source(ej.InverterRLC(), v_ref=80.0,
                    controller=ej.FeedbackLinearization(10.0, 10.0))
    net = ej.Network(("a", "b"), {"a": src}, {"b": 2.2e-3}, [ej.Line("a", "b", 0.1, 2e-6)],
                     {"a": ej.ConstantLoad(400.0), "b": ej.ConstantLoad(600.0)})
    import diffrax as dfx

    # an explicit solver: half the compile of the Rosenbrock default
    prob = tn.NetworkTuningProblem(net, horizon=0.01, chunk_size=4, shared=True,
                                   solver=dfx.Tsit5())
    prof = tn.network_profiles(net, 2, seed=0, horizon=0.01)
    thetas = jnp.stack([prob.gain_map.to_theta(jnp.array(g)) for g in ([10.0, 10.0],
                                                                       [200.0, 30.0])])
    bc = tn.candidate_costs(prob, thetas, prof)
    for i in range(2):
        np.testing.assert_allclose(float(bc.cost[i]),
                                   float(tn.batch_cost(prob, thetas[i], prof).cost), rtol=1e-9)


def _two_wells(theta):
    """A deeper well at θ = (3, 3) and a shallower one at (-3, -3): from θ = -3 a local
    method stays in the shallow one."""
    a = jnp.sum((theta - 3.0) ** 2)
    b = jnp.sum((theta + 3.0) ** 2)
    return -jnp.log(jnp.exp(-a / 4) + 0.5 * jnp.exp(-b / 4)) + 1.0


def _fakes(monkeypatch, calls, failed_best=False):
    """`tune`'s evaluation and the design's batch replaced by the two wells (train
    cost; validation the same), recording what is evaluated."""
    import energyjax.tuning._optimise as opt
    import energyjax.tuning._search as search

    def evaluate(problem, theta, train, validation, grad=True):
        t = jnp.asarray(theta)
        c, g = jax.value_and_grad(_two_wells)(t)
        calls.append(("polish", np.asarray(t)))
        return dict(train_cost=float(c), grad=[float(x) for x in g], train_failed=0,
                    val_cost=float(c), val_failed=0, train_terms={}, val_terms={})

    def candidates(problem, thetas, profiles):
        calls.append(("design", np.asarray(thetas)))
        cost = np.asarray(jax.vmap(_two_wells)(jnp.asarray(thetas)))
        n_failed = np.zeros(len(cost), int)
        if failed_best:
            n_failed[int(np.argmin(cost))] = 1
        return types.SimpleNamespace(cost=cost, n_failed=n_failed)

    def each(problem, theta, profiles):  # the design on CPU: one candidate at a time
        calls.append(("design", np.asarray(theta)[None]))
        return types.SimpleNamespace(cost=float(_two_wells(jnp.asarray(theta))), n_failed=0)

    monkeypatch.setattr(opt, "_evaluate", evaluate)
    monkeypatch.setattr(search, "candidate_costs", candidates)
    monkeypatch.setattr(search, "batch_cost", each)


OPTIONS = tn.TuneOptions(max_steps=40, gtol=1e-6, ftol=0.0, checkpoint_every=1)


def _start_gains(problem, theta):
    return np.asarray(problem.gain_map.to_gains(jnp.full(2, theta)))


def test_the_global_start_finds_the_deeper_well_a_local_start_misses(monkeypatch):
    calls = []
    _fakes(monkeypatch, calls)
    problem = _problem(projected_bounds=True)  # the map the polish runs in
    g0 = _start_gains(problem, -3.0)
    local = tn.tune(problem, _profiles(), _profiles(seed=1), initial_gains=g0,
                    options=OPTIONS)
    theta_local = np.asarray(problem.gain_map.to_theta(local.gains))
    np.testing.assert_allclose(theta_local, -3.0, atol=0.05)  # stays in the shallow well
    for one_batch in (True, False):
        calls.clear()
        res = tn.tune_global(problem, _profiles(), _profiles(seed=1), initial_gains=g0,
                             start=tn.GlobalStart(candidates=12, polish=2, one_batch=one_batch,
                                                  screen_steps=1),
                             options=OPTIONS)
        theta = np.asarray(problem.gain_map.to_theta(res.gains))
        np.testing.assert_allclose(theta, 3.0, atol=0.05)
        # the design (the start and 12 candidates: one batch, or one call each), then
        # the polishes
        design = [c for c in calls if c[0] == "design"]
        assert calls[:len(design)] == design
        assert [c[1].shape for c in design] == ([(13, 2)] if one_batch else [(1, 2)] * 13)
        assert len(res.design) == 13 and res.design[0]["start"]
        # two screens of one iteration, best first, then the lower one refined
        assert [p["phase"] for p in res.polished] == ["screen 0", "screen 1", "refine"]
        ranked = sorted(res.design, key=lambda d: d["train_cost"])
        assert [p["start"] for p in res.polished[:2]] == [d["gains"] for d in ranked[:2]]
        screens = res.polished[:2]
        won = min(screens, key=lambda p: p["train_cost"])
        assert res.polished[2]["start"] == won["end"] and res.polished[2]["chosen"]
        assert [p["chosen"] for p in res.polished] == [False, False, True]
        assert won["stop_reason"] == "max_steps (1)"  # so it is refined
        assert res.polished[2]["train_cost"] <= won["train_cost"]
        # the phases count every batch pass each polish's history records
        assert res.phases["design"] == 13
        assert res.phases["screen 0"]["grad_evals"] >= 1 and "refine" in res.phases
        # the refine continues its screen: the same steps as one polish from its start
        plain = tn.tune(problem, _profiles(), _profiles(seed=1), initial_gains=won["start"],
                        options=OPTIONS)
        assert json.dumps(plain.history) == json.dumps(res.result.history)
        screen = f"screen {res.polished.index(won)}"
        assert {k: res.phases["refine"][k] + res.phases[screen][k]
                for k in ("value_evals", "grad_evals")} == plain.passes


def test_without_screens_each_polish_runs_to_convergence(monkeypatch):
    calls = []
    _fakes(monkeypatch, calls)
    problem = _problem(projected_bounds=True)  # the map the polish runs in
    res = tn.tune_global(problem, _profiles(), _profiles(seed=1),
                         initial_gains=_start_gains(problem, -3.0),
                         start=tn.GlobalStart(candidates=12, polish=2, screen_steps=None),
                         options=OPTIONS)
    assert [p["phase"] for p in res.polished] == ["polish 0", "polish 1"]
    assert not any(p["stop_reason"].startswith("max_steps") for p in res.polished)
    costs = [p["train_cost"] for p in res.polished]
    assert res.polished[int(np.argmin(costs))]["chosen"]
    np.testing.assert_allclose(np.asarray(problem.gain_map.to_theta(res.gains)), 3.0,
                               atol=0.05)


def test_a_candidate_with_failed_samples_ranks_after_those_without(monkeypatch):
    calls = []
    _fakes(monkeypatch, calls, failed_best=True)
    problem = _problem(projected_bounds=True)
    res = tn.tune_global(problem, _profiles(), _profiles(seed=1),
                         start=tn.GlobalStart(candidates=6, polish=1, one_batch=True),
                         options=OPTIONS)
    failed = [d for d in res.design if d["failed"]]
    assert len(failed) == 1 and failed[0]["train_cost"] is not None  # costed, not dropped
    ok = [d for d in res.design if not d["failed"]]
    best_ok = min(ok, key=lambda d: d["train_cost"])
    assert res.polished[0]["start"] == best_ok["gains"]


def test_a_stopped_global_run_resumes_to_the_uninterrupted_result(monkeypatch, tmp_path):
    calls = []
    _fakes(monkeypatch, calls)
    problem = _problem(projected_bounds=True)  # the map the polish runs in
    start = tn.GlobalStart(candidates=6, polish=2, screen_steps=1)
    full = tn.tune_global(problem, _profiles(), _profiles(seed=1), start=start,
                          options=OPTIONS, checkpoint=tmp_path / "a")

    class Stop(Exception):
        pass

    def stop(row):
        if row["phase"] == "refine" and row["step"] == 2:
            raise Stop

    with pytest.raises(Stop):
        tn.tune_global(problem, _profiles(), _profiles(seed=1), start=start,
                       options=OPTIONS, checkpoint=tmp_path / "b", callback=stop)
    assert (tmp_path / "b.design.json").is_file() and (tmp_path / "b.screen1.json").is_file()
    assert (tmp_path / "b.refine.json").is_file()
    calls.clear()
    again = tn.tune_global(problem, _profiles(), _profiles(seed=1), start=start,
                           options=OPTIONS, checkpoint=tmp_path / "b", resume=True)
    assert not [c for c in calls if c[0] == "design"]  # the design is read back
    assert json.dumps(again.polished) == json.dumps(full.polished)
    assert json.dumps(again.result.history) == json.dumps(full.result.history)
    assert again.design == full.design
    # a design of another seed is evaluated afresh, not read back
    shutil.copy(tmp_path / "b.design.json", tmp_path / "c.design.json")
    calls.clear()
    tn.tune_global(problem, _profiles(), _profiles(seed=1),
                   start=tn.GlobalStart(candidates=6, polish=1, seed=1), options=OPTIONS,
                   checkpoint=tmp_path / "c", resume=True)
    assert [c for c in calls if c[0] == "design"]


def test_the_polish_runs_with_the_bounds_projected_whatever_the_problems_map(monkeypatch):
    """A problem in the sigmoid map is polished as the same problem with its bounds
    projected (the same steps); `projected=False` keeps its own map."""
    calls = []
    _fakes(monkeypatch, calls)
    start = tn.GlobalStart(candidates=6, polish=2, screen_steps=1)
    sigmoid, projected = _problem(), _problem(projected_bounds=True)
    a = tn.tune_global(sigmoid, _profiles(), _profiles(seed=1), start=start, options=OPTIONS)
    b = tn.tune_global(projected, _profiles(), _profiles(seed=1), start=start,
                       options=OPTIONS)
    assert json.dumps(a.polished) == json.dumps(b.polished)
    assert json.dumps(a.result.history) == json.dumps(b.result.history)
    # in the map the fakes read θ in: the deeper well at log g = 3
    np.testing.assert_allclose(np.log(a.gains), 3.0, atol=0.05)
    own = tn.tune_global(sigmoid, _profiles(), _profiles(seed=1), options=OPTIONS,
                         start=tn.GlobalStart(candidates=6, polish=2, screen_steps=1,
                                              projected=False))
    np.testing.assert_allclose(np.asarray(sigmoid.gain_map.to_theta(own.gains)), 3.0,
                               atol=0.05)


@pytest.mark.parametrize("kw, match", [
    (dict(candidates=1), r"candidates must be an int >= 2 \(a population of one"),
    (dict(candidates=0), "candidates must be an int >= 2"),
    (dict(polish=0), "polish must be an int >= 1"),
    (dict(candidates=4, polish=6), r"polish \(6\) must be at most candidates \+ 1 = 5"),
    (dict(seed=-1), "seed must be an int >= 0"),
    (dict(candidates=2.5), "candidates must be an int"),
    (dict(include_start="yes"), "include_start must be True or False"),
    (dict(projected=1), "projected must be True or False"),
    (dict(screen_steps=0), "screen_steps must be an int >= 1"),
    (dict(screen_ftol=-1.0), "screen_ftol must be a finite number >= 0"),
    (dict(one_batch=1), "one_batch must be True, False or None"),
])
def test_a_bad_global_start_is_refused(kw, match):
    with pytest.raises(ValueError, match=match):
        tn.GlobalStart(**kw)


def test_a_start_outside_the_bounds_or_no_bounds_is_refused():
    problem = _problem()
    with pytest.raises(ValueError, match=r"initial_gains: the gains K1, K2 = \[5000.0, 1.0\] "
                                         r"must lie strictly inside their bounds"):
        tn.tune_global(problem, _profiles(), _profiles(seed=1), initial_gains=[5e3, 1.0])
    unbounded = tn.make_problem(PLANT, ej.FeedbackLinearization(10.0, 10.0), horizon=1.0,
                                y_ref=80.0, band=0.1, nominal_load=1000.0)
    with pytest.raises(ValueError, match="tune_global needs gain bounds"):
        tn.tune_global(unbounded, _profiles(), _profiles(seed=1))
    with pytest.raises(TypeError, match="start must be a tuning.GlobalStart"):
        tn.tune_global(problem, _profiles(), _profiles(seed=1), start=16)
