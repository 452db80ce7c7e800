"""Monte Carlo engine: seeds, chunk sizes, injected failures, sharding, theorem checks,
chunk stores that survive a kill."""

import dataclasses
import json
import os
import signal
import subprocess
import sys

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import energyjax as ej
from energyjax.experiments import montecarlo as mc

CFG = mc.MonteCarloConfig(experiment="rlc-constant", controller="fblc", samples=6, n_save=51)
SPEC = mc.preset("rlc-constant")


def _inputs(seed=0, n=6):
    return mc.sample(CFG.experiment, mc.default_disturbances(CFG.experiment), n, seed)


def _run(inputs, chunk, controller=None, devices=None, cfg=CFG):
    controller = mc.controller_for(cfg, SPEC) if controller is None else controller
    one, _ = mc.sample_function(cfg, SPEC, controller)
    return ej.run_chunks(one, inputs, chunk, devices=devices)


def _equal(a, b, keys=None):
    for k in keys or a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


@pytest.mark.slow
def test_same_seed_same_results_and_chunk_size_does_not_matter():
    inputs, params = _inputs(seed=3)
    again, params2 = _inputs(seed=3)
    for k in params:
        np.testing.assert_array_equal(params[k], params2[k])
    other, params3 = _inputs(seed=4)
    assert not np.array_equal(params["P0"], params3["P0"])
    whole = _run(inputs, 6)
    # chunks of one sample (each padded to two) against one chunk of six: XLA compiles
    # each batch width on its own, so the values agree to round-off (the same bits on
    # the machine of benchmarks/chunk_roundoff.py), the statuses and step counts exactly
    single = _run(again, 1)
    _equal(whole, single, ("status", "num_steps"))
    for k in whole:
        np.testing.assert_allclose(single[k], whole[k], rtol=1e-9, atol=1e-12, err_msg=k)
    assert np.all(whole["status"] == ej.Status.OK)
    assert len(set(np.asarray(whole["peak_error"]).tolist())) == 6


@pytest.mark.slow
def test_an_injected_pathological_sample_is_reported_and_leaves_the_others_alone():
    inputs, _ = _inputs(seed=3)
    bad = eqx.tree_at(lambda d: d["load"].terms[0].power0, inputs,
                      inputs["load"].terms[0].power0.at[2].set(3000.0))
    bad = eqx.tree_at(lambda d: d["x0"], bad, bad["x0"].at[2].set(jnp.array([12.8, 79.0])))
    bad = eqx.tree_at(lambda d: d["u0"], bad, bad["u0"].at[2].set(79.0))
    out_bad = _run(bad, 6)
    out_good = _run(inputs, 6)
    assert ej.status_name(out_bad["status"][2]) in (
        "port_collapse", "singular_control_map", "nonfinite", "left_region")
    keep = np.array([0, 1, 3, 4, 5])
    for k in ("status", "peak_error", "effort", "wear", "fblc_condition_fraction", "y"):
        np.testing.assert_array_equal(out_bad[k][keep], out_good[k][keep], err_msg=k)


def test_pooled_chunks_give_each_sample_its_vmapped_result_and_keep_failures_apart():
    # MonteCarloConfig(lanes=2): each chunk of six through simulate(..., batching=Pooled(...)), two lanes refilled
    cfg = dataclasses.replace(CFG, lanes=2)
    one, _ = mc.sample_function(cfg, SPEC, mc.controller_for(cfg, SPEC))
    inputs, _ = _inputs(seed=3)
    bad = eqx.tree_at(lambda d: d["load"].terms[0].power0, inputs,
                      inputs["load"].terms[0].power0.at[2].set(3000.0))
    bad = eqx.tree_at(lambda d: d["x0"], bad, bad["x0"].at[2].set(jnp.array([12.8, 79.0])))
    bad = eqx.tree_at(lambda d: d["u0"], bad, bad["u0"].at[2].set(79.0))
    pooled = ej.run_chunks(one, bad, 6, batched=True)
    vmapped = _run(bad, 6)
    _equal(pooled, vmapped, ("status",))
    assert ej.status_name(pooled["status"][2]) != "ok"
    keep = np.array([0, 1, 3, 4, 5])
    assert np.all(np.abs(pooled["num_steps"][keep] - vmapped["num_steps"][keep]) <= 3)
    for k in ("peak_error", "effort", "wear", "y"):
        np.testing.assert_allclose(pooled[k][keep], vmapped[k][keep], rtol=1e-5, atol=1e-9,
                                   err_msg=k)


def test_one_status_enumeration_with_bounds_checked_names():
    assert ej.status_name(ej.Status.LEFT_REGION) == "left_region"
    assert len(ej.STATUS_NAMES) == ej.Status.INACCURATE + 1
    for code in (-1, len(ej.STATUS_NAMES)):
        with pytest.raises(ValueError, match="status code"):
            ej.status_name(code)
    with pytest.raises(TypeError, match="one integer"):
        ej.status_name(np.array([0, 1]))
    assert ej.status_name(np.int32(2)) == "nonfinite"
    # the one enumeration: a member from a code (a solution's 0-d status included)
    assert ej.Status(jnp.asarray(3)) is ej.Status.SINGULAR_CONTROL_MAP
    assert ej.Status(ej.Status.OK) is ej.Status.OK and ej.Status.OK.label == "ok"
    assert [m.label for m in ej.Status] == list(ej.STATUS_NAMES)
    with pytest.raises(ValueError, match="status code"):
        ej.Status(9)
    with pytest.raises(TypeError, match="index a batch"):
        ej.Status(jnp.array([0, 3]))


@pytest.mark.slow
def test_theorem_checks_on_simulated_cases():
    """FBLC without exogenous input: the condition holds at every instant and the
    error converges; with a large exogenous current it is violated part of the time.
    Exact-sign SMC without exogenous input reaches sigma = 0 at the bound."""
    inputs, _ = _inputs(seed=3)
    quiet = eqx.tree_at(lambda d: (d["exogenous"].terms[0].amplitude, d["exogenous"].terms[1].amplitude),
                        inputs, (jnp.zeros(6), jnp.zeros(6)))
    loud = eqx.tree_at(lambda d: d["exogenous"].terms[0].amplitude, quiet, jnp.full(6, 5.0))
    out_q, out_l = _run(quiet, 6), _run(loud, 6)
    np.testing.assert_array_equal(out_q["fblc_condition_fraction"], 1.0)
    assert np.all(out_q["error_converged"])
    assert np.sum(out_l["fblc_condition_fraction"] < 0.9) >= 4  # violated part of the time
    smc = _run(quiet, 6, controller=ej.SlidingMode(60.0, 37.0),
               cfg=dataclasses.replace(CFG, controller="smc"))  # exact sign: no limits
    assert np.all(smc["bound_applies"]) and np.all(smc["within_bound"])
    np.testing.assert_allclose(smc["reaching_time"], smc["reaching_bound"], rtol=1e-5)


def test_theorem_checks_on_hand_made_arrays():
    Q = jnp.array([0.0, 1.0, -2.0, 3.0, jnp.nan])
    p_err = jnp.array([1.0, 1.0, 1.0, -1.0, 1.0])
    # K2 = 2: |Q| <= 2|p_err| at 0, 1, 2 but not 3; the nan instant is not counted
    np.testing.assert_allclose(ej.fblc_condition(Q, p_err, 2.0), 3 / 4)
    np.testing.assert_allclose(ej.fblc_condition(Q, p_err, 10.0), 1.0)
    assert bool(ej.converged(jnp.array([5.0, 1.0, 1e-4]), 1e-3))
    assert not bool(ej.converged(jnp.array([5.0, 1.0, 1e-2]), 1e-3))
    assert not bool(ej.converged(jnp.array([5.0, jnp.nan]), 1e-3))
    bound, applies = ej.smc_reaching_bound(-6.0, 5.0, jnp.array([0.5, -2.0, 1.0]))
    np.testing.assert_allclose(bound, 6.0 / 3.0)
    assert bool(applies)
    bound, applies = ej.smc_reaching_bound(6.0, 1.5, jnp.array([0.5, -2.0]))
    assert not bool(applies) and np.isinf(float(bound))


def test_run_chunks_errors_name_the_problem():
    with pytest.raises(ValueError, match="chunk_size"):
        ej.run_chunks(lambda s: s, {"a": jnp.zeros(3)}, 0)
    with pytest.raises(ValueError, match="leading batch axis"):
        ej.run_chunks(lambda s: s, {"a": jnp.zeros(3), "b": jnp.zeros(4)}, 2)
    with pytest.raises(ValueError, match="multiple of the number of devices"):
        ej.run_chunks(lambda s: s, {"a": jnp.zeros(3)}, 3, devices=[jax.devices()[0]] * 2)


_SHARDED = r"""
import numpy as np, jax
import energyjax as ej
from energyjax.experiments import montecarlo as mc
assert len(jax.devices()) == 4, jax.devices()
cfg = mc.MonteCarloConfig(experiment="rlc-constant", controller="fblc", samples=8, n_save=51)
spec = mc.preset("rlc-constant")
inputs, _ = mc.sample(cfg.experiment, mc.default_disturbances(cfg.experiment), 8, 3)
one, _ = mc.sample_function(cfg, spec, mc.controller_for(cfg, spec))
a = ej.run_chunks(one, inputs, 8)
b = ej.run_chunks(one, inputs, 4, devices="all")
# The sharded program is compiled separately: the same steps and statuses, and values
# equal to round-off as the adaptive steps amplify it, measured against the largest
# value of each output over the batch: at most 2e-8 (undershoot, a small difference of
# voltages) and 1.5e-9 (y) under the default PI step-size control, 7e-11 under
# integral-only control (benchmarks/chunk_roundoff.py); the solve's rtol is 1e-6.
for k in ("status", "num_steps", "error_converged"):
    np.testing.assert_array_equal(a[k], b[k], err_msg=k)
for k in a:
    scale = np.nanmax(np.abs(np.asarray(a[k], float)))
    np.testing.assert_allclose(a[k], b[k], rtol=0, atol=1e-7 * scale, err_msg=k)
print("SHARDED_OK")
"""


@pytest.mark.slow
def test_sharded_over_four_cpu_devices_equals_unsharded():
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4")
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    res = subprocess.run([sys.executable, "-c", _SHARDED], env=env, cwd=root,
                         capture_output=True, text=True, timeout=600)
    assert "SHARDED_OK" in res.stdout, res.stdout + res.stderr


_DISTRIBUTED = r"""
import sys
import jax
jax.config.update("jax_cpu_collectives_implementation", "gloo")
jax.distributed.initialize(coordinator_address=sys.argv[1], num_processes=2,
                           process_id=int(sys.argv[2]))
import numpy as np
import energyjax as ej
from energyjax.experiments import montecarlo as mc
assert jax.process_count() == 2 and len(jax.devices()) == 4 and len(jax.local_devices()) == 2
import jax.numpy as jnp
inputs, _ = mc.sample("rlc-constant", mc.default_disturbances("rlc-constant"), 10, 3)


def one(s):
    # cheap to compile, but of the Monte Carlo inputs (plants, loads, states as pytrees)
    # and with a loop of its own length per sample, as a closed loop has
    P = s["load"].power(0.0)
    def body(c):
        i, v = c
        return i + 1, v * jnp.exp(-s["plant"].R)
    steps, v = jax.lax.while_loop(lambda c: c[1] > 1e-3 * s["x0"][1], body, (0, P))
    return dict(status=steps % 3, num_steps=steps, v=v, y=s["x0"] * s["plant"].C + s["u0"])


a = ej.run_chunks(one, inputs, 10)                  # this process alone, one device
b = ej.run_chunks(one, inputs, 4, devices="all")    # 4 devices over 2 processes, padded
assert len(set(np.asarray(a["num_steps"]).tolist())) > 1
for k in ("status", "num_steps"):
    np.testing.assert_array_equal(a[k], b[k], err_msg=k)
for k in a:
    np.testing.assert_allclose(a[k], b[k], rtol=1e-9, atol=1e-12, err_msg=k)
print("DISTRIBUTED_OK", jax.process_index())
"""


@pytest.mark.slow
def test_two_processes_with_jax_distributed_equal_one():
    """`jax.distributed` on CPU: two processes of two devices each (gloo collectives)
    return the whole batch on both, equal to a single-device run."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    procs = [subprocess.Popen([sys.executable, "-c", _DISTRIBUTED, f"127.0.0.1:{port}", str(i)],
                              env=env, cwd=root, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True) for i in range(2)]
    outs = []
    try:
        for p in procs:
            outs.append(p.communicate(timeout=600))
    finally:
        for p in procs:
            p.kill()
    for i, (out, err) in enumerate(outs):
        assert f"DISTRIBUTED_OK {i}" in out, out + err[-3000:]


def test_mismatch_config_is_checked():
    with pytest.raises(ValueError, match="mismatch needs smc_switch='tanh'"):
        mc.MonteCarloConfig(controller="smc", mismatch=True)
    cfg = mc.MonteCarloConfig(controller="smc", mismatch=True, smc_switch="tanh")
    assert cfg.mismatch


def test_limits_apply_wherever_the_law_can_run_under_them():
    assert mc.MonteCarloConfig().applied_limits
    assert mc.MonteCarloConfig(controller="benchmark").applied_limits
    assert mc.MonteCarloConfig(controller="smc", smc_switch="tanh").applied_limits
    assert not mc.MonteCarloConfig(controller="smc").applied_limits  # exact sign
    assert not mc.MonteCarloConfig(limits=False).applied_limits
    with pytest.raises(ValueError, match="limits=True needs smc_switch='tanh'"):
        mc.MonteCarloConfig(controller="smc", limits=True)
    with pytest.raises(ValueError, match="limits must be None"):
        mc.MonteCarloConfig(limits="yes")


# -- chunk stores: results on disk as each chunk finishes --------------------------

# a cheap per-sample function with its own loop length per sample; the killed
# subprocess runs the same source
_DECAY = """
import jax
import jax.numpy as jnp
import numpy as np


def decay(s):
    def body(c):
        i, y = c
        return i + 1, y * jnp.exp(-0.1 * s["rate"])

    steps, y = jax.lax.while_loop(lambda c: c[1] > 1e-3, body, (0, s["y0"]))
    return dict(steps=steps, y=y, path=s["y0"] * jnp.tanh(jnp.arange(4.0) * s["rate"]))


INPUTS = dict(rate=np.linspace(0.5, 2.0, 7), y0=np.linspace(1.0, 3.0, 7))
"""
_NS = {}
exec(_DECAY, _NS)
decay, DECAY_INPUTS = _NS["decay"], _NS["INPUTS"]

_KILLED = _DECAY + """
import os, sys
import energyjax as ej


def progress(done, total):
    if done == 4:  # chunks 0 and 1 are on disk
        os.kill(os.getpid(), 9)


ej.run_chunks(decay, INPUTS, 2, store=sys.argv[1], fingerprint={"run": "decay"},
              progress=progress)
print("NOT KILLED")
"""


def _inodes(store):
    return {p.name: p.stat().st_ino for p in store.glob("*.npz")}


def test_a_store_killed_by_sigkill_resumes_bit_identically(tmp_path):
    store = tmp_path / "chunks"
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    res = subprocess.run([sys.executable, "-c", _KILLED, str(store)], cwd=root,
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == -signal.SIGKILL, res.stdout + res.stderr
    assert sorted(_inodes(store)) == ["00000.npz", "00001.npz"]
    assert not list((store / "outputs").glob("*.npy"))  # only the unfinished temporaries
    (store / ".00002.npz.killed.tmp").write_bytes(b"half a chunk")  # a kill mid-write
    before = _inodes(store)
    calls = []
    out = ej.run_chunks(decay, DECAY_INPUTS, 2, store=store, fingerprint={"run": "decay"},
                        progress=lambda done, total: calls.append((done, total)))
    assert calls == [(2, 7), (4, 7), (6, 7), (7, 7)]
    after = _inodes(store)
    assert {k: after[k] for k in before} == before  # loaded, not rewritten
    assert sorted(after) == [f"{k:05d}.npz" for k in range(4)]
    assert not list(store.rglob("*.tmp"))
    whole = ej.run_chunks(decay, DECAY_INPUTS, 7)  # uninterrupted, in memory, one chunk
    assert set(out) == set(whole)
    for k in whole:
        assert isinstance(out[k], np.memmap)  # the batch is read back from the store
        np.testing.assert_array_equal(out[k], whole[k], err_msg=k)
    assert len(set(np.asarray(whole["steps"]).tolist())) > 3  # the loop lengths differ


def test_a_store_recomputes_unusable_chunks_and_refuses_another_run(tmp_path):
    store = tmp_path / "chunks"
    fp = {"run": "decay", "seed": 0}
    first = ej.run_chunks(decay, DECAY_INPUTS, 2, store=store, fingerprint=fp)
    first = {k: np.array(v) for k, v in first.items()}
    ej.run_chunks(decay, DECAY_INPUTS, 2, store=tmp_path / "other", fingerprint={"run": 2})
    data = (store / "00001.npz").read_bytes()
    (store / "00001.npz").write_bytes(data[: len(data) // 2])  # truncated
    # samples 0 and 1 in the file of samples 4 and 5: the same shapes, other rows
    (store / "00002.npz").write_bytes((store / "00000.npz").read_bytes())
    data = bytearray((store / "00003.npz").read_bytes())
    at = bytes(data).find(np.asarray(first["path"][6:7]).tobytes())
    assert at > 0
    data[at + 3] ^= 0x10  # one flipped bit: the zip's CRC-32 no longer matches
    (store / "00003.npz").write_bytes(bytes(data))
    # the same chunk of a run with another fingerprint
    (store / "00000.npz").write_bytes((tmp_path / "other" / "00000.npz").read_bytes())
    before = _inodes(store)
    again = ej.run_chunks(decay, DECAY_INPUTS, 2, store=store, fingerprint=fp)
    after = _inodes(store)
    assert all(after[f"0000{k}.npz"] != before[f"0000{k}.npz"] for k in range(4))
    for k in first:
        np.testing.assert_array_equal(again[k], first[k], err_msg=k)
    before = _inodes(store)
    ej.run_chunks(decay, DECAY_INPUTS, 2, store=store, fingerprint=fp)
    assert _inodes(store) == before  # whole chunks are loaded, not recomputed

    def refused(match, inputs=DECAY_INPUTS, chunk=2, fn=decay, fingerprint=fp):
        with pytest.raises(ValueError, match=match):
            ej.run_chunks(fn, inputs, chunk, store=store, fingerprint=fingerprint)

    refused(r"another run \(chunk_size: 2 there, 3 here\)", chunk=3)
    refused(r"fingerprint.seed: 0 there, 1 here", fingerprint=dict(fp, seed=1))
    other = dict(DECAY_INPUTS, rate=DECAY_INPUTS["rate"] * 1.01)
    refused(r"inputs: digest \w+ there, digest \w+ here", inputs=other)
    refused(r"n: 7 there, 6 here", inputs={k: v[:6] for k, v in DECAY_INPUTS.items()})
    refused(r"outputs: \[path: float64\[4\], steps: int64\[\], y: float64\[\]\] there, "
            r"\[path: float64\[4\], steps: int64\[\], y: float32\[\]\] here",
            fn=lambda s: dict(decay(s), y=decay(s)["y"].astype(jnp.float32)))
    assert _inodes(store) == after  # a refused run touches nothing


@pytest.mark.slow
def test_montecarlo_run_refuses_other_runs_and_resumes_bit_identically(tmp_path):
    quiet = lambda *a: None  # noqa: E731
    folder = tmp_path / "mc"
    # region 1.5 % of y_ref (1.2 V): three samples leave it (peak errors 0.9 to 1.5 V),
    # and are counted under that name
    cfg = mc.MonteCarloConfig(experiment="rlc-constant", controller="fblc", samples=5,
                              chunk_size=2, n_save=11, region=0.015)
    with pytest.raises(ej.StoreError, match="nothing to resume"):
        mc.run(folder, cfg, resume=True, echo=quiet)
    assert not folder.exists()
    s1, o1, p1 = mc.run(folder, cfg, echo=quiet)
    assert s1["limits"] == dict(u_min=0.0, u_max=160.0, x_max=[25.0, None], width=0.0)
    o1 = {k: np.array(v) for k, v in o1.items()}
    csv1 = (folder / "samples.csv").read_bytes()
    text = (folder / "summary.json").read_text()
    summary1 = json.loads(text, parse_constant=lambda c: pytest.fail(f"{c} in the JSON"))
    with pytest.raises(ValueError, match="already holds a Monte Carlo run"):
        mc.run(folder, cfg, echo=quiet)
    with pytest.raises(ValueError, match="fingerprint.seed: 0 there, 1 here"):
        mc.run(folder, dataclasses.replace(cfg, seed=1), resume=True, echo=quiet)
    # what a kill during chunk 2 leaves: chunks 0, 1 and a half-written temporary
    # (here: chunk 1 truncated too), no stacked outputs, no results
    chunks = folder / "chunks"
    (chunks / "00002.npz").unlink()
    data = (chunks / "00001.npz").read_bytes()
    (chunks / "00001.npz").write_bytes(data[:100])
    for name in ("samples.csv", "summary.json"):
        (folder / name).unlink()
    for path in (chunks / "outputs").glob("*.npy"):
        path.unlink()
    s2, o2, p2 = mc.run(folder, cfg, resume=True, echo=quiet)
    assert (folder / "samples.csv").read_bytes() == csv1
    summary2 = json.loads((folder / "summary.json").read_text())
    timing = ("wall_s", "samples_per_s")
    assert {k: v for k, v in summary2.items() if k not in timing} == {
        k: v for k, v in summary1.items() if k not in timing}
    assert set(o2) == set(o1) and "y" in o1
    for k in o1:
        np.testing.assert_array_equal(o2[k], o1[k], err_msg=k)
    status = o1["status"]
    assert np.any(status == ej.Status.LEFT_REGION) and np.any(status == ej.Status.OK)
    assert set(summary1["failures"]) == {"left_region"}
    rows = (folder / "samples.csv").read_text().splitlines()
    col = rows[0].split(",").index("status")
    assert sorted({r.split(",")[col] for r in rows[1:]}) == ["left_region", "ok"]
