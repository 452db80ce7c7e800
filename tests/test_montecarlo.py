"""Monte Carlo engine: seeds, chunk sizes, injected failures, sharding, theorem checks."""

import os
import subprocess
import sys

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import energyjax as ej
from experiments import montecarlo as mc

CFG = mc.MonteCarloConfig(experiment="rlc-constant", controller="fblc", samples=6, n_save=51)
SPEC = mc.preset("rlc-constant")


def _inputs(seed=0, n=6):
    return mc.sample(CFG.experiment, mc.default_disturbances(CFG.experiment), n, seed)


def _run(inputs, chunk, controller=None, devices=None):
    controller = mc.controller_for(CFG, SPEC) if controller is None else controller
    one, _ = mc.sample_function(CFG, SPEC, controller)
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
    padded = _run(again, 4)  # two chunks, the second padded
    _equal(whole, padded)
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
    assert ej.MC_STATUS_NAMES[int(out_bad["status"][2])] in (
        "port_collapse", "singular_control_map", "nonfinite", "left_region")
    keep = np.array([0, 1, 3, 4, 5])
    for k in ("status", "peak_error", "effort", "wear", "fblc_condition_fraction", "y"):
        np.testing.assert_array_equal(out_bad[k][keep], out_good[k][keep], err_msg=k)


def test_left_region_is_its_own_status():
    assert ej.MC_STATUS_NAMES[ej.LEFT_REGION] == "left_region"
    assert ej.LEFT_REGION == len(ej.STATUS_NAMES)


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
    smc = _run(quiet, 6, controller=ej.SlidingMode(60.0, 37.0))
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
from experiments import montecarlo as mc
assert len(jax.devices()) == 4, jax.devices()
cfg = mc.MonteCarloConfig(experiment="rlc-constant", controller="fblc", samples=8, n_save=51)
spec = mc.preset("rlc-constant")
inputs, _ = mc.sample(cfg.experiment, mc.default_disturbances(cfg.experiment), 8, 3)
one, _ = mc.sample_function(cfg, spec, mc.controller_for(cfg, spec))
a = ej.run_chunks(one, inputs, 8)
b = ej.run_chunks(one, inputs, 4, devices="all")
# the sharded program is compiled separately: equal to round-off, same steps and statuses
for k in ("status", "num_steps", "error_converged"):
    np.testing.assert_array_equal(a[k], b[k], err_msg=k)
for k in a:
    np.testing.assert_allclose(a[k], b[k], rtol=1e-9, atol=1e-12, err_msg=k)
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
from experiments import montecarlo as mc
assert jax.process_count() == 2 and len(jax.devices()) == 4 and len(jax.local_devices()) == 2
cfg = mc.MonteCarloConfig(experiment="rlc-constant", controller="fblc", samples=10, n_save=51)
spec = mc.preset("rlc-constant")
inputs, _ = mc.sample(cfg.experiment, mc.default_disturbances(cfg.experiment), 10, 3)
one, _ = mc.sample_function(cfg, spec, mc.controller_for(cfg, spec))
a = ej.run_chunks(one, inputs, 10)                  # this process alone, one device
b = ej.run_chunks(one, inputs, 4, devices="all")    # 4 devices over 2 processes, padded
for k in ("status", "num_steps", "error_converged"):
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
