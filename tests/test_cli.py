"""The `energyjax` command: usage errors as one line with exit code 2 (the traceback
with `--debug`), no empty folders left behind, `--strict`'s exit code, strict JSON,
results on stdout and progress on stderr, and resumed checkpoints validated in full.

The tuning runs here replace the two simulation-backed evaluations (the batch cost
and gradient of the loop, the validation table's runs) by deterministic stand-ins:
what is tested is the command and its files, not the physics (tests/test_tuning.py).
"""

import json
import pathlib
import shutil
import subprocess
import sys

import numpy as np
import pytest
from click.testing import CliRunner

import energyjax as ej
import energyjax.experiments.tune as et
from energyjax import tuning as tn
import energyjax.tuning._optimise as opt
from energyjax.experiments.cli import EXIT_FAILED, main

#: from the paper's gains only (a global start has its own test); the stand-in cost is
#: sized to Adam's steps
GLOBAL = ("tune", "--train", "2", "--val", "2", "--steps", "2", "--checkpoint-every", "1",
          "--optimizer", "adam", "--lr", "0.2")
TUNE = GLOBAL + ("--local",)


def invoke(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def strict_json(text):
    def refuse(token):
        raise ValueError(f"not strict JSON: {token}")

    return json.loads(text, parse_constant=refuse)


def assert_usage_error(result, *needles):
    """Exit 2, nothing on stdout, one `Error:` line on stderr (the last) naming `needles`."""
    assert result.exit_code == 2, (result.exit_code, result.output, result.exception)
    assert "Traceback" not in result.output
    assert result.stdout == ""
    lines = result.stderr.strip().splitlines()
    errors = [line for line in lines if line.startswith("Error:")]
    assert len(errors) == 1 and lines[-1] == errors[0], result.stderr
    for needle in needles:
        assert needle in errors[0], (needle, errors[0])
    return lines


# -- usage errors ---------------------------------------------------------------------


@pytest.mark.parametrize(
    "args, option",
    [
        (("tune", "--steps", "0"), "'--steps'"),
        (("montecarlo", "--samples", "0"), "'--samples'"),
        (("tune", "--out", "{file}"), "'--out'"),
        (("paper", "--out", "{file}/sub"), "'--out'"),
        (("montecarlo-report", "--tuning", "{missing}"), "'--tuning'"),
        (("tune", "--lr", "nan"), "'--lr'"),
        (("tune", "--lr", "-inf"), "'--lr'"),
        (("paper", "--rlc-band", "0"), "'--rlc-band'"),
        (("montecarlo", "--gains", "1", "inf"), "'--gains'"),
        (("network", "--no-rates", "--period", "1"), "'--rates'"),
        (("tune", "--period", "0"), "'--period'"),
        (("tune", "--spread", "1"), "'--spread'"),
        (("tune", "--ideal", "--period", "1e-4"), "--deployable"),
        (("tune", "--controller", "smc", "--integral"), "'--integral'"),
    ],
    ids=["steps-0", "samples-0", "out-is-a-file", "out-under-a-file", "tuning-missing",
         "lr-nan", "lr-inf", "band-0", "gains-inf", "no-rates-sampled", "period-0",
         "spread-1", "ideal-with-period", "integral-smc"],
)
def test_a_bad_option_is_one_line_and_exit_2(tmp_path, args, option):
    (tmp_path / "file").write_text("")
    args = [a.format(file=tmp_path / "file", missing=tmp_path / "missing") for a in args]
    lines = assert_usage_error(invoke(*args), option)
    assert len(lines) == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]


def test_a_config_error_names_the_option_and_leaves_no_folder(tmp_path):
    # MonteCarloConfig refuses exact-sign SMC with a plant-model mismatch
    out = tmp_path / "mc" / "run"
    r = invoke("montecarlo", "--controller", "smc", "--mismatch", "--samples", 2, "--out", out)
    assert_usage_error(r, "'--mismatch'", "smc_switch")
    assert not (tmp_path / "mc").exists()


def test_resume_without_a_checkpoint_names_it_and_leaves_no_folder(tmp_path):
    out = tmp_path / "new" / "run"
    assert_usage_error(invoke(*TUNE, "--resume", "--out", out), "'--resume'",
                       str(out / "checkpoint.json"))
    assert not (tmp_path / "new").exists()


def test_debug_shows_the_traceback(tmp_path):
    """A real process: `--debug` lets the error through, Python prints the traceback."""
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "energyjax.experiments.cli", "--debug", *TUNE, "--resume", "--out", out]
    p = subprocess.run([str(c) for c in cmd], capture_output=True, text=True, timeout=120)
    assert p.returncode == 1, p.stderr
    assert "Traceback (most recent call last)" in p.stderr
    assert "CheckpointError: no checkpoint to resume from" in p.stderr
    assert not out.exists()


@pytest.mark.parametrize("error, code", [(tn.CheckpointError("bad"), 2),
                                         (RuntimeError("bug"), 1)], ids=["usage", "bug"])
def test_a_failed_run_removes_the_empty_folders_it_made(tmp_path, monkeypatch, error, code):
    def failing_run(out, cfg, **kw):
        pathlib.Path(out).mkdir(parents=True, exist_ok=True)
        raise error

    monkeypatch.setattr(et, "run", failing_run)
    made = tmp_path / "a" / "b"
    assert invoke(*TUNE, "--out", made).exit_code == code
    assert list(tmp_path.iterdir()) == []
    kept = tmp_path / "empty"  # a folder that was there before stays
    kept.mkdir()
    assert invoke(*TUNE, "--out", kept).exit_code == code
    assert kept.is_dir()


def test_version():
    r = invoke("--version")
    assert r.exit_code == 0 and r.stdout.startswith("energyjax, version ")


# -- a tuning run with stand-in evaluations -------------------------------------------


def _fake_batch(problem, theta, train, validation, grad=True):
    """The loop's evaluation: a quadratic cost falling along +theta; moving more than
    0.3 from the start makes a validation sample fail (Adam's steps are 0.2: step 1
    is accepted, step 2 rejected). One cost term is NaN (the checkpoint must tag it)."""
    d = np.asarray(theta) - np.asarray(problem.gain_map.to_theta(problem.gains()))
    c = float(np.sum((d - 10.0) ** 2))
    return dict(train_cost=c, grad=[float(g) for g in 2 * (d - 10.0)], train_failed=0,
                val_cost=c, val_failed=int(np.max(d) > 0.3),
                train_terms={k: c for k in tn.TERMS}, val_terms={"tracking": float("nan")})


def _fake_evaluate(problem, controller, profiles, n_save=401):
    """The validation table's runs: sample 0 fails, the other does not settle."""
    n = len(profiles)
    status = np.full(n, int(ej.Status.OK))
    status[0] = int(ej.Status.PORT_COLLAPSE)
    metrics = {k: np.ones(n) for k in ej.METRIC_NAMES}
    metrics["settling_time"] = np.full(n, np.inf)
    return dict(metrics=metrics, cost=np.ones(n), terms={k: np.ones(n) for k in tn.TERMS},
                status=status, y=np.full((n, n_save), 80.0), u=np.zeros((n, n_save)),
                reaching=np.full(n, np.nan), ts=np.linspace(0.0, problem.horizon, n_save))


def _patch(mp):
    mp.setattr(opt, "_evaluate", _fake_batch)
    mp.setattr(et, "evaluate", _fake_evaluate)


@pytest.fixture
def fakes(monkeypatch):
    _patch(monkeypatch)


@pytest.fixture(scope="module")
def tuned(tmp_path_factory):
    """One tiny `energyjax tune` run (steps 1 accepted, 2 rejected), its folder and result."""
    out = tmp_path_factory.mktemp("tune") / "run"
    with pytest.MonkeyPatch.context() as mp:
        _patch(mp)
        result = invoke(*TUNE, "--out", out)
    return out, result


def test_tune_writes_strict_json_results_to_stdout_progress_to_stderr(tuned):
    out, r = tuned
    assert r.exit_code == 0, (r.output, r.exception)
    assert "| controller |" in r.stdout and "FBLC tuned" in r.stdout
    for info in ("energyjax tune", "tuning", "wrote", "warning: samples did not end ok"):
        assert info in r.stderr and info not in r.stdout
    gains = strict_json((out / "gains.json").read_text())
    row = gains["validation"]["FBLC tuned"]
    assert row["settling_time"] is None and row["reaching_time"] is None
    assert row["nonfinite"] == {"settling_time": "inf", "reaching_time": "nan"}
    assert row["failed"] == 1 and gains["failed"]["train"] == 0
    assert "null" in gains["note"]
    ck = (out / "checkpoint.json").read_text()
    saved = strict_json(ck)
    assert saved["step"] == 2 and saved["rejections"] == 1
    assert saved["ev"]["val_terms"] == {"tracking": {"float": "nan"}}
    assert [h["accepted"] for h in saved["history"]] == [True, True, False]


def test_tune_with_integral_action_tunes_three_gains_beside_the_paper_law(fakes, tmp_path):
    out = tmp_path / "run"
    r = invoke(*TUNE, "--integral", "--out", out)
    assert r.exit_code == 0, (r.output, r.exception)
    gains = strict_json((out / "gains.json").read_text())
    assert gains["names"] == ["law.K1", "law.K2", "KI"]
    assert gains["config"]["integral"] is True
    assert set(gains["validation"]) == {"FBLC paper gains",
                                        "FBLC with integral action, tuned",
                                        "proportional (benchmark)"}
    assert "K1=10, K2=10 (no integral)" in r.stdout
    assert "rlc-constant, FBLC with integral action" in r.stdout


def test_tune_continues_from_a_start_with_the_miss_priced(fakes, tmp_path):
    out = tmp_path / "run"
    r = invoke(*TUNE, "--integral", "--start", "200,50,2", "--spec-weight", "100",
               "--out", out)
    assert r.exit_code == 0, (r.output, r.exception)
    gains = strict_json((out / "gains.json").read_text())
    assert gains["start_gains"] == {"law.K1": 200.0, "law.K2": 50.0, "KI": 2.0}
    assert gains["config"]["spec_weight"] == 100.0
    assert gains["weights"]["band_excess"] == 100.0 and gains["config"]["spec_margin"] == 0.5
    assert {"FBLC paper gains", "FBLC with integral action, start",
            "FBLC with integral action, tuned"} <= set(gains["validation"])
    for bad, says in ((("--start", "1,2"), "3 gains are tuned (law.K1, law.K2, KI), got 2"),
                      (("--start", "1e9,1,1"), "must lie inside their bounds"),
                      (("--start", "1,x,1"), "is not a comma-separated list of numbers"),
                      (("--spec-weight", "-1"), "-1"),
                      (("--spec-weight", "100", "--spec-margin", "1"), "0<=x<1")):
        r = invoke(*TUNE, "--integral", *bad, "--out", tmp_path / "bad")
        assert r.exit_code == 2, (bad, r.output)
        assert says in r.stderr and "Traceback" not in r.output


def test_staged_tune_prices_the_miss_from_the_plain_optimum_and_resumes(fakes, tmp_path):
    out = tmp_path / "run"
    r = invoke(*TUNE, "--integral", "--spec-weight", "100", "--staged", "--out", out)
    assert r.exit_code == 0, (r.output, r.exception)
    plain = strict_json((out / "plain" / "gains.json").read_text())
    priced = strict_json((out / "gains.json").read_text())
    assert plain["config"]["spec_weight"] == 0.0 and plain["weights"]["band_excess"] == 0.0
    assert priced["config"]["spec_weight"] == 100.0
    assert priced["start_gains"] == plain["tuned_gains"]
    assert "stage 1 of 2" in r.stderr and "stage 2 of 2" in r.stderr
    again = invoke(*TUNE, "--integral", "--spec-weight", "100", "--staged", "--out", out)
    assert again.exit_code == 2 and "--resume" in again.stderr  # not replaced unasked
    again = invoke(*TUNE, "--integral", "--spec-weight", "100", "--staged", "--resume",
                   "--out", out)
    assert again.exit_code == 0, (again.output, again.exception)
    assert "stage 1 of 2" not in again.stderr and "stage 2 of 2" in again.stderr
    for bad in (("--staged",), ("--staged", "--spec-weight", "100", "--start", "200,50,2")):
        r = invoke(*TUNE, "--integral", *bad, "--out", tmp_path / "bad")
        assert r.exit_code == 2 and "staged" in r.stderr and "Traceback" not in r.output


def test_tune_with_a_global_start_reports_the_design_and_each_polish(fakes, monkeypatch,
                                                                      tmp_path):
    import types

    import energyjax.tuning._search as search

    def candidates(problem, thetas, profiles):
        d = np.asarray(thetas) - np.asarray(problem.gain_map.to_theta(problem.gains()))
        return types.SimpleNamespace(cost=np.sum((d - 10.0) ** 2, axis=1),
                                     n_failed=np.zeros(len(d), int))

    def each(problem, theta, profiles):  # the design on CPU, one candidate at a time
        c = candidates(problem, np.asarray(theta)[None], profiles)
        return types.SimpleNamespace(cost=float(c.cost[0]), n_failed=0)

    monkeypatch.setattr(search, "candidate_costs", candidates)
    monkeypatch.setattr(search, "batch_cost", each)
    out = tmp_path / "run"
    r = invoke(*GLOBAL, "--global-start", "4", "--out", out)
    assert r.exit_code == 0, (r.output, r.exception)
    gains = strict_json((out / "gains.json").read_text())
    g = gains["global_start"]
    assert g["candidates"] == 4 and len(g["design"]) == 5 and g["design"][0]["start"]
    assert [p["phase"] for p in g["polished"]] == ["screen 0", "screen 1", "refine"]
    assert [p["chosen"] for p in g["polished"]] == [False, False, True]
    assert g["phases"]["design"] == 5 and set(g["phases"]) == {"design", "screen 0",
                                                               "screen 1", "refine"}
    assert gains["paper_gains"] == {"K1": 10.0, "K2": 10.0}  # the run's start, not a polish's
    assert "Global start: 5 candidates" in r.stdout and "[chosen]" in r.stdout
    assert (out / "checkpoint.design.json").is_file()
    again = invoke(*GLOBAL, "--global-start", "4", "--out", out)
    assert again.exit_code == 2 and "--resume" in again.stderr
    again = invoke(*GLOBAL, "--global-start", "4", "--resume", "--out", out)
    assert again.exit_code == 0, (again.output, again.exception)
    assert strict_json((out / "gains.json").read_text())["tuned_gains"] == gains["tuned_gains"]
    r = invoke(*GLOBAL, "--global-start", "1", "--out", tmp_path / "bad")
    assert r.exit_code == 2 and "--global-start" in r.stderr and "Traceback" not in r.output


def _resume(tuned, tmp_path, *extra, edit=None):
    out = tmp_path / "run"
    shutil.copytree(tuned[0], out)
    if edit is not None:
        path = out / "checkpoint.json"
        path.write_text(edit(path.read_text()))
    return invoke(*TUNE, "--resume", "--out", out, *extra)


def test_strict_exits_with_its_code_and_one_line(tuned, fakes, tmp_path):
    r = _resume(tuned, tmp_path)
    assert r.exit_code == 0, (r.output, r.exception)  # the valid checkpoint is accepted
    r = _resume(tuned, tmp_path / "strict", "--strict")
    assert r.exit_code == EXIT_FAILED, (r.output, r.exception)
    assert "| controller |" in r.stdout  # the results are still written and shown
    lines = r.stderr.strip().splitlines()
    assert lines[-1].startswith("Error: samples did not end ok: ")
    assert "FBLC tuned 1" in lines[-1] and "Traceback" not in r.output


def _json_edit(change):
    def edit(text):
        d = json.loads(text)
        change(d)
        return json.dumps(d)

    return edit


def _set(*path, value):
    def change(d):
        for k in path[:-1]:
            d = d[k]
        d[path[-1]] = value

    return _json_edit(change)


def _delete(*path):
    def change(d):
        for k in path[:-1]:
            d = d[k]
        del d[path[-1]]

    return _json_edit(change)


def _leaf(i, **kw):
    return _json_edit(lambda d: d["opt_state"]["leaves"][i].update(kw))


CORRUPTIONS = {
    "empty": (lambda t: "", "is empty"),
    "truncated": (lambda t: t[: len(t) // 2], "is not valid JSON"),
    "list": (lambda t: "[]", "is not a JSON object (got list)"),
    "number": (lambda t: "3", "is not a JSON object (got int)"),
    "version": (_set("version", value=1), "version is 1"),
    "fingerprint": (_set("fingerprint", "user", "seed", value=7), "different run"),
    "missing-key": (_delete("rejections"), "field 'rejections' is missing"),
    "step-type": (_set("step", value="2"), "step must be an int"),
    "step-negative": (_set("step", value=-1), "step must be an int >= 0"),
    "scale-zero": (_set("scale", value=0.0), "scale must be > 0"),
    "scale-nan": (_set("scale", value={"float": "nan"}), "scale must be finite"),
    "rejections-type": (_set("rejections", value=True), "rejections must be an int"),
    "history-type": (_set("history", value={}), "history must be a list"),
    "history-truncated": (_json_edit(lambda d: d["history"].pop()), "history has 2 rows"),
    "history-row": (_set("history", 1, value=[]), "history[1] must be a JSON object"),
    "ev-missing-key": (_delete("ev", "grad"), "ev must have the keys"),
    "ev-type": (_set("ev", "train_failed", value=0.5), "ev.train_failed must be an int"),
    "stop-reason-type": (_set("stop_reason", value=3), "stop_reason must be a string"),
    "theta-truncated": (_json_edit(lambda d: d["theta"].pop()), "theta has 1 values, expected 2"),
    "theta-nan": (_set("theta", 0, value={"float": "nan"}), "theta[0] must be finite"),
    "theta-nan-token": (_json_edit(lambda d: d["theta"].__setitem__(0, float("nan"))),
                        "theta[0] must be finite"),  # a bare NaN token
    "theta-moved": (_json_edit(lambda d: d["theta"].__setitem__(0, d["theta"][0] + 1e-3)),
                    "theta does not give the gains"),
    "rejections-inconsistent": (_set("rejections", value=0), "rejections is 0"),
    "opt-leaf-shape": (_leaf(1, shape=[3], data=[0.0, 0.0, 0.0]), "leaves[1].shape is [3]"),
    "opt-leaf-dtype": (_leaf(1, dtype="float32"), "leaves[1].dtype"),
    "opt-leaf-nan": (_leaf(2, data=[{"float": "nan"}, 0.0]), "leaves[2].data[0] must be finite"),
    "opt-leaf-count": (_json_edit(lambda d: d["opt_state"]["leaves"].pop()), "list of 3 leaves"),
    "opt-structure": (_set("opt_state", "treedef", value="PyTreeDef((*, *))"),
                      "another tree structure"),
}


@pytest.mark.parametrize("name", list(CORRUPTIONS))
def test_a_corrupt_checkpoint_is_refused_in_one_line(tuned, fakes, tmp_path, name):
    edit, message = CORRUPTIONS[name]
    r = _resume(tuned, tmp_path, edit=edit)
    assert_usage_error(r, "'--resume'", "checkpoint.json", message)


# no step accepted: the gain plot's one point warns (experiments/tune.py's plot_convergence)
@pytest.mark.filterwarnings("ignore:Attempting to set identical low and high ylims")
def test_tune_lbfgs_runs_and_its_checkpoint_is_refused_by_adam(fakes, monkeypatch,
                                                               tmp_path):
    """`--optimizer lbfgs --lr 1`: L-BFGS's first step is the normalised -grad (0.71 in
    each θ: a validation sample fails, as at half of it), not Adam's 0.2; the
    fingerprint names the optimiser, and Adam cannot resume its checkpoint."""
    thetas = []

    def recording(problem, theta, *args, **kw):
        thetas.append(np.asarray(theta))
        return _fake_batch(problem, theta, *args, **kw)

    monkeypatch.setattr(opt, "_evaluate", recording)
    out = tmp_path / "lbfgs"
    r = invoke(*TUNE, "--optimizer", "lbfgs", "--lr", 1, "--out", out)
    assert r.exit_code == 0, (r.output, r.exception)
    saved = strict_json((out / "checkpoint.json").read_text())
    options = saved["fingerprint"]["options"]
    assert options["require_descent"] is True
    assert options["optimizer"]["name"] == "lbfgs(learning_rate=1.0)"
    assert "ScaleByLBFGSState" in options["optimizer"]["state"]["tree"]
    assert [row["accepted"] for row in saved["history"]] == [True, False, False]
    assert len(thetas) == 3
    for theta, scale in zip(thetas[1:], (1.0, 0.5)):
        np.testing.assert_allclose(theta - thetas[0], scale / 2**0.5, rtol=1e-12)
    r = invoke(*TUNE, "--optimizer", "adam", "--lr", 1, "--resume", "--out", out)
    assert_usage_error(r, "'--resume'", "different run", "options.optimizer")


def test_paper_strict_exits_3_and_its_metrics_are_strict_json(tmp_path, monkeypatch):
    import energyjax.experiments.paper as ep
    from energyjax.io import dumps

    results = {"rlc-constant": {
        "FBLC": {"settling_time": float("inf"), "reaching_time": float("nan"), "status": "ok"},
        "SMC": {"settling_time": 1.5, "reaching_time": 0.5, "status": "max_steps_reached"},
    }}
    monkeypatch.setattr(ep, "run_all", lambda out, cfg, echo: (results, "the table"))
    out = tmp_path / "paper"
    r = invoke("paper", "--out", out)
    assert r.exit_code == 0 and r.stdout.strip() == "the table"
    assert "warning: 1 of 2 experiments did not end ok" in r.stderr
    r = invoke("paper", "--out", out, "--strict")
    assert r.exit_code == EXIT_FAILED and r.stdout.strip() == "the table"
    assert r.stderr.strip().splitlines()[-1] == (
        "Error: 1 of 2 experiments did not end ok: rlc-constant/SMC max_steps_reached")
    m = strict_json(dumps(ep.metrics_payload({}, results)))["results"]["rlc-constant"]
    assert m["FBLC"]["settling_time"] is None and m["FBLC"]["reaching_time"] is None
    assert m["FBLC"]["nonfinite"] == {"settling_time": "inf", "reaching_time": "nan"}
    assert m["SMC"]["nonfinite"] == {} and m["SMC"]["settling_time"] == 1.5


# matplotlib warns about an empty legend when no sample ended ok (experiments/montecarlo.py)
@pytest.mark.filterwarnings("ignore:No artists with labels found")
def test_montecarlo_strict_resume_and_streams(tmp_path):
    """A real two-sample run whose gains (0.01, 0.01) let the voltage leave the region:
    the summary on stdout is strict JSON, `--strict` exits 3; rerunning the folder
    needs `--resume`, which continues from its chunks."""
    out = tmp_path / "mc"
    args = ("montecarlo", "--experiment", "rlc-constant", "--samples", 2, "--chunk-size", 2,
            "--gains", 0.01, 0.01, "--out", out)
    r = invoke(*args, "--strict")
    assert r.exit_code == EXIT_FAILED, (r.output, r.exception)
    summary = strict_json(r.stdout)
    assert summary["samples"] == 2 and summary["fraction_ok"] == 0.0
    assert "energyjax montecarlo" in r.stderr and "wrote" in r.stderr
    assert r.stderr.strip().splitlines()[-1].startswith("Error: 2 of 2 samples did not end ok: ")
    strict_json((out / "summary.json").read_text())
    assert_usage_error(invoke(*args), "'--resume'", "already holds")
    r = invoke(*args, "--resume")
    assert r.exit_code == 0, (r.output, r.exception)
    assert strict_json(r.stdout)["fraction_ok"] == 0.0
    assert "warning: 2 of 2 samples did not end ok" in r.stderr


# -- energyjax network ----------------------------------------------------------------


def test_network_writes_traces_metrics_and_the_drawing(tmp_path):
    out = tmp_path / "ring"
    # the sampled run of tests/test_network.py (20 periods of 1 ms, 2 saves in each): the
    # same compiled scan where the persistent cache has it
    result = invoke("network", "--case", "ring4", "--controller", "fblc", "--horizon", "0.02",
                    "--period", "1", "--n-save", "41", "--step-time", "0.01", "--out", out)
    assert result.exit_code == 0, (result.output, result.exception)
    from energyjax.experiments.network import FILES

    assert sorted(p.name for p in out.iterdir()) == sorted(FILES)
    m = strict_json((out / "metrics.json").read_text())
    assert m["config"]["period"] == 1.0 and m["network"]["result"] == "ok"
    assert [r["node"] for r in m["nodes"]] == ["n1", "n2", "n3", "n4"]
    header, *rows = (out / "voltages.csv").read_text().splitlines()
    assert header == "t,n1,n2,n3,n4" and len(rows) == 41
    assert (out / "currents.csv").read_text().splitlines()[0] == "t,n1-n2,n2-n3,n3-n4,n4-n1"
    assert "| n3 | source |" in result.stdout and "worst node" in result.stdout
    assert "wrote" in result.stderr


@pytest.mark.parametrize("args, needle", [
    (("--step-node", "zz"), "step_node 'zz' is not a node of ring4"),
    (("--controller", "none", "--period", "1"), "sampled communication needs a controller"),
    (("--unplug", "n2", "--unplug-start", "0.5", "--unplug-end", "0.2"), "unplug_end must be >"),
    (("--case", "ring5"), "'--case'"),
    (("--draw-filter", "1e4", "--controller", "none"), "filtering the draw needs a controller"),
    (("--integral", "10", "--controller", "droop"), "integral action wraps an energy law"),
    (("--handover", "0.5", "--controller", "none"), "a handover serves an energy law"),
    (("--period", "1e-6"), "period must be 0 (ideal communication) or at least 0.01 ms"),
    (("--period", "0.01", "--horizon", "2"), "is 200000 periods, more than 100000"),
    (("--period", "300"), "period (300 ms) is longer than the horizon (0.2 s)"),
    (("--on-events",), "sending at events is for a sampled link; give a period > 0"),
    (("--step-time", "0.5"), "step_time (0.5 s) is not inside the horizon (0.2 s)"),
    (("--unplug", "n2", "--unplug-start", "0.3", "--unplug-end", "0.4"),
     "unplug_start (0.3 s) is not inside the horizon"),
])
def test_network_usage_errors_are_one_line(tmp_path, args, needle):
    out = tmp_path / "never"
    result = invoke("network", "--horizon", "0.2", "--out", out, *args)
    assert_usage_error(result, needle)
    assert not out.exists()


def test_network_montecarlo_reports_every_sample_and_node_and_resumes(tmp_path):
    """Four disturbed samples of ring4 under FBLC (chunks of two): one row per sample with
    its status, per node the four statuses summing to the samples; a second run with
    --resume loads the chunks and writes the same files; without --resume it is refused."""
    out = tmp_path / "mc"
    args = ("network", "--samples", "4", "--chunk-size", "2", "--horizon", "0.05",
            "--seed", "3", "--out", out)
    result = invoke(*args)
    assert result.exit_code == 0, (result.output, result.exception)
    from energyjax.experiments.network import MC_FILES

    assert set(MC_FILES) <= {p.name for p in out.iterdir()}
    summary = strict_json((out / "summary.json").read_text())
    assert summary["samples"] == 4 and sum(v["samples"] for v in summary["by_kind"].values()) == 4
    for row in summary["nodes"]:
        assert row["ok"] + row["outside_band"] + row["stopped_here"] + row["stopped_elsewhere"] == 4
    rows = (out / "samples.csv").read_text().splitlines()
    assert len(rows) == 5 and rows[0].startswith("sample,kind,event,t_event,islanded,status")
    before = {name: (out / name).read_text() for name in ("samples.csv", "nodes.csv")}
    assert_usage_error(invoke(*args), "pass --resume")
    again = invoke(*args, "--resume")
    assert again.exit_code == 0, (again.output, again.exception)
    assert {name: (out / name).read_text() for name in before} == before


def test_tune_over_an_existing_run_without_resume_is_refused(tuned, tmp_path):
    # the Monte Carlo and network commands refuse the same: a finished or killed run's
    # checkpoint, gains and history are never silently replaced
    out = tmp_path / "run"
    shutil.copytree(tuned[0], out)
    before = (out / "checkpoint.json").read_text()
    r = invoke(*TUNE, "--out", out)
    assert_usage_error(r, "already holds a tuning run", "'--resume'")
    assert (out / "checkpoint.json").read_text() == before


def test_debug_shows_the_traceback_of_a_click_level_error():
    r = invoke("--debug", "tune", "--steps", "0")
    assert r.exit_code == 2
    assert "Traceback (most recent call last)" in r.stderr and "'--steps'" in r.stderr


@pytest.mark.parametrize("bad", [float("nan"), -3.0, "ten"], ids=["nan", "negative", "text"])
def test_montecarlo_report_checks_every_tuned_gain_before_it_starts(tmp_path, bad):
    root = tmp_path / "tuning"
    shutil.copytree(pathlib.Path(__file__).parent.parent / "docs/results/montecarlo/tuned-gains",
                    root)
    path = root / "generator-smc" / "gains.json"
    saved = json.loads(path.read_text())
    saved["tuned_gains"]["M1"] = bad
    path.write_text(json.dumps(saved))
    out = tmp_path / "mc"
    r = invoke("montecarlo-report", "--samples", "2", "--tuning", root, "--out", out)
    assert_usage_error(r, "'--tuning'", "generator-smc", "M1")
    assert not out.exists()


def test_tune_in_python_prints_its_progress_when_verbose(fakes, capsys):
    from energyjax.experiments.configs import TuneConfig

    _, problem, train, val = et.build(TuneConfig(n_train=2, n_val=2))
    tn.tune(problem, train, val, options=tn.TuneOptions(max_steps=2, optimizer=tn.adam(0.2)),
            verbose=True)
    out = capsys.readouterr().out
    assert "tune: step   0" in out and "tune: step   1" in out and "tune: stopped after" in out
    tn.tune(problem, train, val, options=tn.TuneOptions(max_steps=1, optimizer=tn.adam(0.2)))
    assert capsys.readouterr().out == ""  # quiet by default
