"""The Rosenbrock solvers and chunked batching, on problems with known solutions."""

import diffrax as dfx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import energyjax as ej
from energyjax._solvers import lu_factor, lu_solve


@pytest.mark.parametrize("n", [1, 2, 3, 4, 6])
def test_unrolled_lu_matches_lapack(n):
    rng = np.random.default_rng(n)
    for _ in range(5):
        A = jnp.asarray(rng.normal(size=(n, n)))
        b = jnp.asarray(rng.normal(size=n))
        np.testing.assert_allclose(lu_solve(lu_factor(A), b), jnp.linalg.solve(A, b), rtol=1e-10)


def test_unrolled_lu_pivots():
    A = jnp.array([[0.0, 1.0, 2.0], [1.0, 0.0, 3.0], [4.0, -3.0, 8.0]])  # a zero leading pivot
    b = jnp.array([1.0, 2.0, 3.0])
    np.testing.assert_allclose(A @ lu_solve(lu_factor(A), b), b, rtol=1e-12)
    batched = jax.vmap(lambda a, r: lu_solve(lu_factor(a), r))(jnp.stack([A, 2 * A]), jnp.stack([b, b]))
    np.testing.assert_allclose(batched[1], 0.5 * batched[0], rtol=1e-12)


def _problem(t, y, args):
    # y1 = 1/(1+t); y2 = sin t (a mildly stiff Prothero-Robinson component); q = log(1+t)
    s = y["s"]
    return {"s": jnp.stack([-s[0] ** 2, -20.0 * (s[1] - jnp.sin(t)) + jnp.cos(t)]), "q": s[:1]}


def _exact(t):
    t = np.asarray(t)
    return np.stack([1 / (1 + t), np.sin(t)], -1), np.log1p(t)[..., None]


Y0 = {"s": jnp.array([1.0, 0.0]), "q": jnp.array([0.0])}
TS = jnp.linspace(0.0, 2.0, 9)


def _fixed_step_error(solver, n):
    sol = dfx.diffeqsolve(
        dfx.ODETerm(_problem), solver, 0.0, 2.0, 2.0 / n, Y0, saveat=dfx.SaveAt(ts=TS),
        max_steps=10 * n,
    )
    s, q = _exact(sol.ts)
    return max(np.max(np.abs(sol.ys["s"] - s)), np.max(np.abs(sol.ys["q"] - q)))


@pytest.mark.parametrize("cls", [ej.Rodas3P, ej.Rodas4, ej.Rodas5])
def test_order_of_convergence(cls):
    solver = cls(passive=("q",))
    errors = [_fixed_step_error(solver, n) for n in (32, 64, 128)]
    observed = np.log2(errors[1] / errors[2])
    # The save points fall on step ends, so these are the method's own errors.
    assert abs(observed - solver.order(None)) < 0.5, (errors, observed)


@pytest.mark.parametrize("cls", [ej.Rodas3P, ej.Rodas4, ej.Rodas5])
def test_passive_states_change_nothing_but_the_cost(cls):
    full = dfx.diffeqsolve(dfx.ODETerm(_problem), cls(), 0.0, 2.0, 0.05, Y0, saveat=dfx.SaveAt(ts=TS))
    part = dfx.diffeqsolve(
        dfx.ODETerm(_problem), cls(passive=("q",)), 0.0, 2.0, 0.05, Y0, saveat=dfx.SaveAt(ts=TS)
    )
    for k in ("s", "q"):
        np.testing.assert_allclose(part.ys[k], full.ys[k], rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("cls, bound", [(ej.Rodas3P, 1e-3), (ej.Rodas4, 2e-4), (ej.Rodas5, 2e-4)])
def test_dense_output_between_steps(cls, bound):
    # Steps of 0.25 s and saves in between: the interpolant is third order (Rodas3P's
    # steps are too, and its error at the step ends is already 8e-4 here).
    ts = jnp.linspace(0.0, 2.0, 41)
    sol = dfx.diffeqsolve(
        dfx.ODETerm(_problem), cls(passive=("q",)), 0.0, 2.0, 0.25, Y0, saveat=dfx.SaveAt(ts=ts)
    )
    s, q = _exact(ts)
    assert np.max(np.abs(sol.ys["s"] - s)) < bound
    assert np.max(np.abs(sol.ys["q"] - q)) < bound


@pytest.mark.parametrize("cls", [ej.Rodas3P, ej.Rodas4, ej.Rodas5])
def test_stability_function(cls):
    # One step of y' = [[a, -b], [b, a]] y is multiplication by R(z), z = h (a + ib):
    # |R| <= 1 over the left half-plane (A-stability) and R -> 0 at infinity (L).
    def step(a, b):
        def f(t, y, args):
            return jnp.stack([a * y[0] - b * y[1], b * y[0] + a * y[1]])

        y1, *_ = cls().step(dfx.ODETerm(f), 0.0, 1.0, jnp.array([1.0, 0.0]), None, None, False)
        return jnp.hypot(y1[0], y1[1])

    re, im = np.meshgrid(-np.logspace(-3, 4, 15), np.concatenate([[0.0], np.logspace(-3, 4, 15)]))
    gain = jax.vmap(step)(jnp.asarray(re.ravel()), jnp.asarray(im.ravel()))
    assert np.max(gain) <= 1 + 1e-12
    assert step(-1e10, 0.0) < 1e-6


def test_stiff_problem_takes_large_steps():
    # lambda = -1e6: an explicit method would need ~1e6 steps; L-stability needs few.
    def f(t, y, args):
        return -1e6 * (y - jnp.sin(t)) + jnp.cos(t)

    sol = dfx.diffeqsolve(
        dfx.ODETerm(f), ej.Rodas5(), 0.0, 10.0, 1e-3, jnp.array([0.0]),
        saveat=dfx.SaveAt(t1=True), stepsize_controller=dfx.PIDController(rtol=1e-8, atol=1e-10),
    )
    assert int(sol.stats["num_steps"]) < 300
    np.testing.assert_allclose(sol.ys[0, 0], np.sin(10.0), atol=1e-8)


def test_nonfinite_stage_shrinks_the_step():
    # The rate is undefined beyond y = 1.5: a too-large step must be rejected, not
    # turn the step size into NaN.
    def f(t, y, args):
        return jnp.sqrt(1.5 - y)

    sol = dfx.diffeqsolve(
        dfx.ODETerm(f), ej.Rodas5(), 0.0, 1.0, 1.0, jnp.array([0.0]), saveat=dfx.SaveAt(t1=True),
        stepsize_controller=dfx.PIDController(rtol=1e-8, atol=1e-10), throw=False,
    )
    assert sol.result == dfx.RESULTS.successful
    exact = 1.5 - (np.sqrt(1.5) - 0.5) ** 2
    np.testing.assert_allclose(sol.ys[0, 0], exact, rtol=1e-7)


def test_passive_needs_a_dict_state():
    with pytest.raises(TypeError, match="passive states need a dict state"):
        dfx.diffeqsolve(dfx.ODETerm(lambda t, y, a: -y), ej.Rodas5(passive=("q",)), 0.0, 1.0,
                        0.1, jnp.array([1.0]))


# -- chunked batching -------------------------------------------------------
def _cheap(a, b):
    return {"sum": jnp.sum(a) + b, "prod": a * b}


@pytest.mark.parametrize("chunk", [1, 3, 7, 100])
def test_chunk_size_does_not_change_results(chunk):
    rng = np.random.default_rng(0)
    a, b = jnp.asarray(rng.normal(size=(7, 2))), jnp.asarray(rng.normal(size=7))
    out = ej.chunked_vmap(_cheap, chunk)(a, b)
    expected = jax.vmap(_cheap)(a, b)
    for k in expected:
        np.testing.assert_array_equal(out[k], expected[k])


def test_chunked_vmap_errors_name_the_problem():
    with pytest.raises(ValueError, match="chunk_size must be a positive int"):
        ej.chunked_vmap(_cheap, 0)
    with pytest.raises(ValueError, match="one leading batch axis"):
        ej.chunked_vmap(_cheap, 2)(jnp.ones((3, 2)), jnp.ones(4))


_MULTI_DEVICE = """
import jax, jax.numpy as jnp, numpy as np
jax.config.update("jax_enable_x64", True)
import energyjax as ej
assert len(jax.devices()) == 2, jax.devices()
f = lambda a, b: {"s": jnp.sin(a).sum() * b, "p": a * b}
a = jnp.linspace(0.0, 1.0, 22).reshape(11, 2); b = jnp.arange(11.0)
expected = jax.vmap(f)(a, b)
for chunk in (1, 3, 128):
    out = jax.jit(ej.chunked_vmap(f, chunk, devices="all"))(a, b)
    for k in expected:
        np.testing.assert_array_equal(out[k], expected[k])
print("ok")
"""


def test_chunks_over_several_devices_equal_one_device():
    import os
    import subprocess
    import sys

    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    run = subprocess.run([sys.executable, "-c", _MULTI_DEVICE], env=env, capture_output=True,
                         text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-2000:]
    assert run.stdout.strip().endswith("ok")


def test_devices_argument_is_checked():
    with pytest.raises(ValueError, match="devices must be None, 'all' or a list"):
        ej.chunked_vmap(_cheap, 2, devices="gpu")(jnp.ones((3, 2)), jnp.ones(3))


@pytest.mark.parametrize("cls", [ej.Rodas4, ej.Rodas5])
def test_unrolled_stages_are_the_same_method(cls):
    # The unrolled stages (a list, zero weights skipped) against the loop over a stage
    # array: the same steps, to round-off.
    kw = dict(saveat=dfx.SaveAt(ts=TS), stepsize_controller=dfx.PIDController(rtol=1e-8, atol=1e-8))
    loop = dfx.diffeqsolve(dfx.ODETerm(_problem), cls(passive=("q",)), 0.0, 2.0, 0.05, Y0, **kw)
    unrolled = dfx.diffeqsolve(dfx.ODETerm(_problem), cls(passive=("q",), unroll_stages=True),
                               0.0, 2.0, 0.05, Y0, **kw)
    assert int(unrolled.stats["num_steps"]) == int(loop.stats["num_steps"])
    for k in ("s", "q"):
        np.testing.assert_allclose(unrolled.ys[k], loop.ys[k], rtol=1e-12, atol=1e-14)
