"""Batches through the front door (`simulate(..., batching=Chunks(...) | Pooled(...))`):
lanes refilled as samples end give each sample its own solve, failures stay with their
sample; the pooled step loop takes diffeqsolve's steps."""

import functools

import diffrax as dfx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import energyjax as ej
from energyjax._batch import pooled_solve

# Issue-3 load profiles (P0, a1, a2, t1, t2, A); from (12.8 A, 79 V) the second loses
# the operating point within a second, the fourth has a NaN load power.
PROFILES = jnp.array([
    [1063.981, 137.698, 26.175, 3.805, 7.448, 0.274],
    [1214.443, -279.849, 137.793, 1.527, 7.590, 54.146],
    [879.827, -46.388, -283.008, 1.373, 7.012, 64.719],
    [jnp.nan, 0.0, 0.0, 2.0, 6.0, 0.0],
    [760.0, 250.0, -120.0, 3.1, 5.5, 90.0],
])
X0 = jnp.array([12.8, 79.0])
KW = dict(y_ref=80.0, u0=79.0, n_save=101, interactions=False,
          stepsize_controller=ej.default_stepsize_controller(1e-6, 1e-8))


def _load(prof):
    P0, a1, a2, t1, t2, A = (prof[..., k] for k in range(6))
    return (ej.ConstantLoad(P0) + ej.SigmoidStep(a1, t1, 10.0) + ej.SigmoidStep(a2, t2, 10.0)
            + ej.Sinusoid(A, 0.5, 0.0))


@jax.jit
def _per_sample(profiles):
    return jax.vmap(lambda p: ej.simulate(ej.InverterRLC(), _load(p),
                                          ej.FeedbackLinearization(10.0, 10.0), X0, 10.0,
                                          **KW, quadratures=True))(profiles)


@functools.partial(jax.jit, static_argnums=1)
def _batched(profiles, batching):
    """The profiles through the front door with `batching` (a static strategy)."""
    x0 = jnp.broadcast_to(X0, (profiles.shape[0], 2))
    return ej.simulate(ej.InverterRLC(), _load(profiles),
                       ej.FeedbackLinearization(10.0, 10.0), x0, 10.0, batching=batching,
                       **KW, quadratures=True)


def test_chunked_batch_is_vmap_of_simulate():
    chunked, single = _batched(PROFILES, ej.Chunks(size=2)), _per_sample(PROFILES)
    assert [int(s) for s in chunked.status] == [int(s) for s in single.status]
    ok = jnp.array([0, 2, 4])
    np.testing.assert_array_equal(np.asarray(chunked.num_steps)[ok],
                                  np.asarray(single.num_steps)[ok])
    a, b = np.asarray(chunked.x)[ok], np.asarray(single.x)[ok]
    assert np.max(np.abs(a - b)) <= 1e-9 * np.max(np.abs(b))


def test_pooled_batch_gives_each_sample_its_solve_and_keeps_failures_to_their_sample():
    pooled, single = _batched(PROFILES, ej.Pooled(lanes=2)), _per_sample(PROFILES)
    status = [ej.status_name(s) for s in pooled.status]
    assert status == [ej.status_name(s) for s in single.status]
    assert status[0] == status[2] == status[4] == "ok"
    assert status[1] in ("port_collapse", "singular_control_map"), status
    assert status[3] == "nonfinite"
    assert float(pooled.t_final[1]) < 1.0
    assert np.all(np.isnan(np.asarray(pooled.y[1])[-10:]))  # masked after the failure
    assert int(pooled.num_steps[3]) < 30  # the NaN sample ends at once
    ok = jnp.array([0, 2, 4])
    # The same steps to within round-off's effect on step decisions (measured: the
    # pooled loop gives the steps of the sample solved alone in 38 of 40 profiles,
    # and vmap differs from both by a few steps on some profiles).
    steps = np.asarray(pooled.num_steps)[ok] - np.asarray(single.num_steps)[ok]
    assert np.all(np.abs(steps) <= 5), steps
    for name in ("x", "u", "E"):
        a, b = np.asarray(getattr(pooled, name))[ok], np.asarray(getattr(single, name))[ok]
        assert np.max(np.abs(a - b)) <= 1e-5 * np.max(np.abs(b)), name
    tracking = np.asarray(pooled.quadratures["tracking"])[ok]
    np.testing.assert_allclose(tracking, np.asarray(single.quadratures["tracking"])[ok],
                               rtol=1e-5, atol=1e-9)
    assert np.all(np.abs(np.asarray(pooled.y)[ok, -1] - 80.0) < 0.01)


def test_pooled_solve_on_a_linear_decay_and_its_forward_derivative():
    # y' = -k y with a passive quadrature of y^2: exact values and d/dk, with refills
    # (3 lanes, 7 samples) and samples of very different stiffness.
    ts = jnp.linspace(0.0, 2.0, 9)

    def solve(ks):
        return pooled_solve(
            lambda k: (lambda t, y, args: {"s": -k * y["s"], "q": y["s"] ** 2}),
            ks, None, {"s": jnp.ones_like(ks), "q": jnp.zeros_like(ks)}, 0.0, 2.0, ts,
            solver=ej.Rodas5(passive=("q",)),
            controller=dfx.PIDController(rtol=1e-9, atol=1e-12), dt0=1e-3, max_steps=10_000,
            lanes=3)

    ks = jnp.array([0.5, 2.0, 300.0, 1.0, 40.0, 0.1, 7.0])
    sol = solve(ks)
    assert np.all(np.asarray(sol.result._value) == dfx.RESULTS.successful._value)
    exact = np.exp(-np.outer(np.asarray(ks), np.asarray(ts)))
    np.testing.assert_allclose(sol.ys[0]["s"], exact, rtol=1e-6, atol=1e-12)
    np.testing.assert_allclose(sol.ys[1]["q"][:, 0], (1 - np.exp(-4 * ks)) / (2 * ks),
                               rtol=1e-6)
    assert np.all(np.asarray(sol.ts[1][:, 0]) == 2.0)
    steps = np.asarray(sol.stats["num_steps"])
    assert steps[2] > steps[5]  # the stiff sample took more steps than the slow one
    _, tangent = jax.jvp(lambda k: solve(k).ys[0]["s"], (ks,), (jnp.ones_like(ks),))
    np.testing.assert_allclose(tangent, -np.asarray(ts) * exact, rtol=1e-5, atol=1e-9)

    # step for step what diffeqsolve does with the same solver and controller (the loop
    # follows diffrax's own; pyproject.toml bounds the diffrax versions it was written for)
    def alone(k):
        return dfx.diffeqsolve(
            dfx.ODETerm(lambda t, y, args: {"s": -k * y["s"], "q": y["s"] ** 2}),
            ej.Rodas5(passive=("q",)), 0.0, 2.0, 1e-3, {"s": 1.0, "q": 0.0},
            saveat=dfx.SaveAt(ts=ts), stepsize_controller=dfx.PIDController(rtol=1e-9, atol=1e-12),
            max_steps=10_000)

    ref = jax.vmap(alone)(ks)
    for name in ("num_steps", "num_accepted_steps", "num_rejected_steps"):
        np.testing.assert_array_equal(sol.stats[name], ref.stats[name], err_msg=name)
    np.testing.assert_allclose(sol.ys[0]["s"], ref.ys["s"], rtol=1e-12, atol=1e-15)


def test_pooled_saves_where_a_step_spans_more_save_times_than_one_pass_takes():
    # Loose steps over a fine save grid: a step covers more save times than a pass of the
    # save loop interpolates (SAVES_PER_PASS), so the loop takes several passes; the saved
    # values are diffeqsolve's interpolation at the same steps.
    from energyjax._batch._pool import SAVES_PER_PASS

    ts = jnp.linspace(0.0, 2.0, 61)
    ks = jnp.array([0.1, 0.3, 2.0])
    ctrl = dfx.PIDController(rtol=1e-4, atol=1e-6)
    sol = pooled_solve(lambda k: (lambda t, y, args: {"s": -k * y["s"]}), ks, None,
                       {"s": jnp.ones_like(ks)}, 0.0, 2.0, ts, solver=ej.Rodas5(),
                       controller=ctrl, dt0=1e-3, max_steps=1_000, lanes=2)
    ref = jax.vmap(lambda k: dfx.diffeqsolve(
        dfx.ODETerm(lambda t, y, args: {"s": -k * y["s"]}), ej.Rodas5(), 0.0, 2.0, 1e-3,
        {"s": 1.0}, saveat=dfx.SaveAt(ts=ts), stepsize_controller=ctrl, max_steps=1_000))(ks)
    assert int(ref.stats["num_steps"][0]) * SAVES_PER_PASS < ts.size  # passes were needed
    np.testing.assert_array_equal(sol.stats["num_steps"], ref.stats["num_steps"])
    np.testing.assert_allclose(sol.ys[0]["s"], ref.ys["s"], rtol=1e-12, atol=1e-15)


def test_a_batched_simulate_names_what_is_wrong_with_its_arguments():
    plant, fblc = ej.InverterRLC(), ej.FeedbackLinearization(10.0, 10.0)
    load = _load(PROFILES[:2])
    pooled = ej.Pooled()
    with pytest.raises(ValueError, match=r"x0 must have shape \(n_samples, n_x\)"):
        ej.simulate(plant, load, fblc, X0, 10.0, y_ref=80.0, batching=pooled)
    with pytest.raises(ValueError, match="u0 must be None, a scalar or one value per sample"):
        ej.simulate(plant, load, fblc, jnp.stack([X0, X0]), 10.0, y_ref=80.0,
                    u0=jnp.ones(3), batching=pooled)
    with pytest.raises(ValueError, match="Pooled.lanes must be an int >= 1"):
        ej.Pooled(lanes=0)
    with pytest.raises(ValueError, match="Chunks.size must be an int >= 1"):
        ej.Chunks(size=True)
    with pytest.raises(ValueError, match="devices must be None, 'all'"):
        ej.Chunks(devices="gpu")
    with pytest.raises(TypeError, match="batching must be None, ej.Chunks"):
        ej.simulate(plant, load, fblc, jnp.stack([X0, X0]), 10.0, y_ref=80.0, batching=64)
    with pytest.raises(TypeError, match=r"plant parameter InverterRLC.R has shape \(3,\)"):
        ej.simulate(ej.InverterRLC(R=jnp.ones(3)), load, fblc, jnp.stack([X0, X0]),
                    10.0, y_ref=80.0, batching=pooled)
    with pytest.raises(ValueError, match="t0 must be < t1"):
        ej.simulate(plant, load, fblc, jnp.stack([X0, X0]), -1.0, y_ref=80.0,
                    batching=ej.Chunks())
    with pytest.raises(ValueError, match="takes no adjoint"):
        ej.simulate(plant, load, fblc, jnp.stack([X0, X0]), 1.0, y_ref=80.0,
                    batching=pooled, adjoint=dfx.ForwardMode())


def test_exact_sign_smc_in_a_batch_runs_each_sample_in_two_phases():
    # not pooled (a root find per sample): Pooled runs it as Chunks; the reaching time
    # attains |sigma(0)| / M0 in each sample
    M0, M1, n = 5.4, 2.9, 3
    sol = ej.simulate(
        ej.InverterRLC(), ej.ConstantLoad(jnp.array([990.0, 1000.0, 1010.0])),
        ej.SlidingMode(M0, M1), jnp.tile(X0, (n, 1)), 4.0, y_ref=80.0, u0=79.0, n_save=101,
        interactions=False, batching=ej.Pooled(lanes=2),
        stepsize_controller=ej.default_stepsize_controller(1e-8, 1e-8))
    assert [ej.status_name(s) for s in sol.status] == ["ok"] * n
    bound = np.abs(np.asarray(sol.sigma[:, 0])) / M0
    assert np.all(np.asarray(sol.reaching_time) <= bound * (1 + 1e-6))
    assert np.all(np.asarray(sol.reaching_time) >= 0.999 * bound)


def test_run_chunks_maps_a_batched_function_chunk_by_chunk(tmp_path):
    # batched=True: fn gets a chunk (leading axis), as a function batched with ej.Pooled does
    inputs = {"a": jnp.arange(7.0), "b": jnp.arange(14.0).reshape(7, 2)}
    widths = []

    def chunk_fn(c):
        widths.append(c["a"].shape[0])
        return {"s": c["a"][:, None] + c["b"], "n": jnp.full(c["a"].shape, c["a"].shape[0])}

    out = ej.run_chunks(chunk_fn, inputs, 3, batched=True, store=tmp_path / "chunks")
    np.testing.assert_array_equal(out["s"], np.asarray(inputs["a"])[:, None] + inputs["b"])
    assert np.all(np.asarray(out["n"]) == 3) and widths == [3]  # traced once, chunks of 3


def test_run_chunks_names_an_empty_batch():
    with pytest.raises(ValueError, match="the batch is empty"):
        ej.run_chunks(lambda a: a, jnp.ones(0), 4)
