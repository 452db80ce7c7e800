"""Sparse Jacobians in the Rosenbrock step: the pattern, the colouring, the XLA and SuperLU
factorisations, and a run that equals the dense step's (values and gradients)."""

import dataclasses

import diffrax as dfx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import energyjax as ej
from energyjax._sparse import _forest_order, accurate_or_nan, colour_columns, sparse_solve

N = 12  # a chain of stiff nonlinear cells


def _chain(t, y, k):
    """A chain: each cell relaxes fast towards its neighbours' mean, with a cubic
    nonlinearity and a forcing; `q` integrates the squared first cell (a passive cost)."""
    s = y["s"]
    left = jnp.concatenate([s[:1], s[:-1]])
    right = jnp.concatenate([s[1:], s[-1:]])
    ds = k * (0.5 * (left + right) - s) - s**3 + jnp.sin(5.0 * t) * (jnp.arange(N) == 0)
    return {"s": ds, "q": jnp.stack([s[0] ** 2, jnp.sum(s)])}


Y0 = {"s": jnp.linspace(1.0, -1.0, N), "q": jnp.zeros(2)}
SPARSITY = ej.jacobian_sparsity(_chain, 0.0, Y0, 1e3, passive=("q",))


def _solve(k, sparse, adjoint=None):
    solver = ej.Rodas5(passive=("q",), sparsity=SPARSITY if sparse else None)
    sol = dfx.diffeqsolve(dfx.ODETerm(_chain), solver, 0.0, 1.0, None, Y0, args=k,
                          saveat=dfx.SaveAt(ts=jnp.linspace(0.0, 1.0, 5)),
                          stepsize_controller=dfx.PIDController(rtol=1e-9, atol=1e-9),
                          adjoint=adjoint or dfx.RecursiveCheckpointAdjoint())
    return sol


def test_pattern_and_colouring_of_a_chain():
    sp = SPARSITY
    assert (sp.n_stiff, sp.n_passive) == (N, 2)
    J = np.zeros((N + 2, N), bool)
    J[sp.rows, sp.cols] = True
    expect = np.zeros((N + 2, N), bool)
    for i in range(N):
        expect[i, max(i - 1, 0):i + 2] = True
    expect[N, 0] = True  # q0 = s0^2
    expect[N + 1, :] = True  # q1 = sum(s): a dense passive row
    np.testing.assert_array_equal(J, expect)
    # The passive sum row makes every stiff column share a row with every other: the
    # colouring is over the stiff rows and the passive ones alike.
    assert sp.n_colours == N
    stiff = sp.rows < N
    col = colour_columns(sp.rows[stiff], sp.cols[stiff], N)
    assert col.max() + 1 == 3  # a tridiagonal block needs three colours
    for r in range(N):  # no two columns of one colour share a row
        c = col[sp.cols[stiff][sp.rows[stiff] == r]]
        assert len(set(c.tolist())) == c.size


@pytest.fixture(scope="module")
def runs():
    dense = jax.jit(lambda k: _solve(k, False).ys)
    sparse = jax.jit(lambda k: _solve(k, True).ys)
    return dense, sparse


def test_sparse_step_equals_the_dense_step(runs):
    dense, sparse = runs
    a, b = dense(1e3), sparse(1e3)
    for key in a:
        np.testing.assert_allclose(b[key], a[key], rtol=1e-10, atol=1e-12)


def test_gradients_through_the_sparse_solve(runs):
    # Reverse mode (the transposed solve reuses SuperLU's factors) and forward mode equal
    # central differences of the run.
    def cost(k, adjoint=None):
        return jnp.sum(_solve(k, True, adjoint).ys["q"][-1])

    grad = jax.jit(jax.grad(cost))(1e3)
    _, tangent = jax.jit(lambda k: jax.jvp(lambda k: cost(k, dfx.ForwardMode()), (k,), (1.0,)))(1e3)
    _, sparse = runs
    h = 1.0
    fd = (jnp.sum(sparse(1e3 + h)["q"][-1]) - jnp.sum(sparse(1e3 - h)["q"][-1])) / (2 * h)
    np.testing.assert_allclose(tangent, grad, rtol=1e-7)
    np.testing.assert_allclose(grad, fd, rtol=1e-5)


@pytest.mark.parametrize("lu, dense_root", [("xla", 3), ("xla", 0), ("superlu", None)])
def test_singular_matrix_gives_a_nonfinite_solution(lu, dense_root):
    sp = ej.jacobian_sparsity(lambda t, y, a: -y, 0.0, jnp.ones(3), lu=lu)
    sp = dataclasses.replace(sp, dense_root=dense_root)
    x = sparse_solve(sp, jnp.zeros(sp.stiff_entries.size), jnp.ones(3))
    assert not np.any(np.isfinite(x))
    x = sparse_solve(sp, jnp.full(sp.stiff_entries.size, 2.0), jnp.ones(3))
    np.testing.assert_allclose(x, 0.5)


def test_an_inaccurate_unpivoted_solve_is_made_nan():
    # [[d, 1], [1, d]] with a tiny d: in either order the first pivot is d, LU without
    # pivoting loses the solution (its growth is 1/d), and the step's check turns it
    # into NaN so that the step is rejected; with d = 3 the same solve passes. As a
    # dense root (partial pivoting) the matrix solves accurately at either d.
    pivoted = ej.jacobian_sparsity(lambda t, y, a: a @ y, 0.0, jnp.ones(2), jnp.ones((2, 2)),
                                   dense_root=2)
    assert pivoted._lu.r0 == 0  # all of it the root
    sp = dataclasses.replace(pivoted, dense_root=0)
    e = sp.stiff_entries
    b = jnp.array([1.0, 2.0])
    for d, ok in ((1e-17, False), (3.0, True)):
        A = jnp.array([[d, 1.0], [1.0, d]])
        data = A[sp.rows[e], sp.cols[e]]
        x = accurate_or_nan(sp, data, b, sparse_solve(sp, data, b))
        assert bool(jnp.all(jnp.isfinite(x))) == ok, d
        if ok:
            np.testing.assert_allclose(A @ x, b, atol=1e-14)
        x = accurate_or_nan(pivoted, data, b, sparse_solve(pivoted, data, b))
        np.testing.assert_allclose(A @ x, b, atol=1e-14)


def test_the_xla_and_superlu_factorisations_solve_alike():
    # A meshed network's pattern (fill-in, several levels of the elimination tree), a
    # random matrix on it with a dominant diagonal: the solves, plain and transposed
    # (the reverse-mode path), against the dense solve. The XLA LU all in levels, with
    # its top levels as a dense root, and all of it dense; SuperLU.
    net = ej.synthetic_network(30, "meshed", seed=2)
    y0 = net.initial_state()
    sp = ej.jacobian_sparsity(net.vector_field, 0.0, y0, passive=("c", "q"), probes=1)
    e = sp.stiff_entries
    rows, cols, n = sp.rows[e], sp.cols[e], sp.n_stiff
    sps = {f"xla, dense root {k}": dataclasses.replace(sp, dense_root=k) for k in (0, 16, n)}
    sps["superlu"] = dataclasses.replace(sp, lu="superlu")
    levels = sps["xla, dense root 0"]._lu
    assert levels.levels > 3 and levels.nnz > e.size and levels.r0 == n  # levels, fill
    part = sps["xla, dense root 16"]._lu
    assert 0 < part.top < part.levels and 0 < n - part.r0 <= 16
    assert sps[f"xla, dense root {n}"]._lu.r0 == 0
    # By default, by size: up to half of the 71 states here; none on 10 radial nodes.
    assert 0 < n - sp._lu.r0 <= n // 2 and sp._lu.levels - sp._lu.top >= 8
    small = ej.synthetic_network(10, "radial", seed=0).sparse_solver().sparsity._lu
    assert small.levels < 8 and small.r0 == small.n
    rng = np.random.default_rng(0)
    data = np.where(rows == cols, 20.0, 0.0) + rng.normal(size=rows.size)
    A = np.zeros((n, n))
    A[rows, cols] = data
    b = rng.normal(size=n)
    for lu, s in sps.items():
        x = jax.jit(lambda d, bb, s=s: sparse_solve(s, d, bb))(data, b)
        np.testing.assert_allclose(A @ x, b, atol=1e-12, err_msg=lu)
        g = jax.jit(jax.grad(lambda bb, s=s: jnp.sum(sparse_solve(s, jnp.asarray(data), bb) ** 2)))(b)
        np.testing.assert_allclose(g, 2 * np.linalg.solve(A.T, np.linalg.solve(A, b)),
                                   rtol=1e-9, err_msg=lu)
    # A batch under vmap: one matrix per sample, each solved as alone.
    scale = np.array([1.0, 2.0, 0.5])
    for s in (sp, sps["xla, dense root 16"]):
        xs = jax.jit(jax.vmap(lambda c, s=s: sparse_solve(s, c * jnp.asarray(data),
                                                          jnp.asarray(b))))(scale)
        for c, x in zip(scale, xs):
            np.testing.assert_allclose(c * (A @ x), b, atol=1e-12)


def test_a_pattern_for_another_state_is_refused():
    solver = ej.Rodas5(sparsity=ej.jacobian_sparsity(lambda t, y, a: -y, 0.0, jnp.ones(3)))
    with pytest.raises(ValueError, match="sparsity pattern is for 3 stiff and 0 passive"):
        dfx.diffeqsolve(dfx.ODETerm(lambda t, y, a: -y), solver, 0.0, 1.0, 0.1, jnp.ones(4))


def test_a_pattern_with_a_duplicate_or_without_a_diagonal_entry_is_refused():
    with pytest.raises(ValueError, match="more than once"):
        ej.JacobianSparsity(2, 0, np.array([0, 0, 1]), np.array([0, 0, 1]), np.array([0, 1]))
    with pytest.raises(ValueError, match=r"diagonal entries \[1\] are missing"):
        ej.JacobianSparsity(2, 0, np.zeros(2, np.int32), np.array([0, 1]), np.array([0, 1]))


def test_detection_refuses_a_nonfinite_jacobian():
    with pytest.raises(ValueError, match="not finite at probe 0"):
        ej.jacobian_sparsity(lambda t, y, a: jnp.sqrt(y), 0.0, jnp.zeros(2))


def test_network_sparse_solver_equals_dense():
    net = ej.synthetic_network(10, "meshed", seed=1)
    y0 = net.initial_state()
    y0 = dict(y0, x=y0["x"].at[:, 1].add(-0.05))
    solver = net.sparse_solver(y0)
    assert solver.sparsity.n_colours < solver.sparsity.n_stiff
    a = ej.simulate(net, y0, 0.005, ts=jnp.linspace(0.0, 0.005, 3))
    b = ej.simulate(net, y0, 0.005, ts=jnp.linspace(0.0, 0.005, 3), solver=solver)
    assert b.describe(net) == "ok"
    np.testing.assert_array_equal(a.stats["num_steps"], b.stats["num_steps"])
    for key in a.ys:
        np.testing.assert_allclose(b.ys[key], a.ys[key], rtol=1e-9, atol=1e-9)


def test_a_radial_pattern_is_ordered_by_centroids():
    # A radial network's graph is a tree: nested dissection by centroids keeps its
    # elimination tree O(log n) deep (minimum degree gave 17 levels here), and the
    # factorisation in that order solves as the dense solve. A cycle: no tree order.
    sp = ej.synthetic_network(100, "radial", seed=0).sparse_solver().sparsity
    e = sp.stiff_entries
    rows, cols, n = sp.rows[e], sp.cols[e], sp.n_stiff
    position = _forest_order(n, rows, cols)
    assert sorted(position) == list(range(n))
    assert sp._lu.levels <= np.log2(n)  # 7 levels for 219 states
    rng = np.random.default_rng(1)
    data = np.where(rows == cols, 20.0, 0.0) + rng.normal(size=rows.size)
    A = np.zeros((n, n))
    A[rows, cols] = data
    b = rng.normal(size=n)
    x = jax.jit(lambda d, bb: sparse_solve(sp, d, bb))(data, b)
    np.testing.assert_allclose(A @ x, b, atol=1e-12)
    ring = np.array([0, 1, 2, 0, 1, 2, 1, 2, 0]), np.array([0, 1, 2, 1, 2, 0, 0, 1, 2])
    assert _forest_order(3, *ring) is None


@pytest.mark.parametrize("lu", ["xla", "superlu"])
def test_the_pattern_gives_the_jacobian_and_solves_with_it(lu):
    # f(t, y) = A y + t for a tridiagonal A: the compressed Jacobian reads A's entries and
    # the time derivative (ones) from colours + 1 jvps, and the factors solve A x = b.
    n = 6
    A = (jnp.diag(jnp.full(n, -4.0)) + jnp.diag(jnp.arange(1.0, n), 1)
         + jnp.diag(jnp.full(n - 1, 0.5), -1))
    sp = ej.jacobian_sparsity(lambda t, y, a: A @ y + t, 0.0, jnp.ones(n), lu=lu)
    assert sp.nnz == 3 * n - 2 and sp.n_colours == 3
    f0, dfdt, entries = sp.jacobian(lambda t, s: A @ s + t, 0.5, jnp.ones(n))
    np.testing.assert_allclose(f0, A @ jnp.ones(n) + 0.5, rtol=1e-14)
    np.testing.assert_allclose(dfdt, 1.0, rtol=1e-14)
    np.testing.assert_allclose(entries, A[sp.rows, sp.cols], rtol=1e-14)
    b = jnp.arange(1.0, n + 1)
    data = entries[sp.stiff_entries]
    x = sp.solve(data, b, sp.factor(data))
    np.testing.assert_allclose(A @ x, b, rtol=1e-12)
    np.testing.assert_allclose(sp.solve(data, b), x, rtol=1e-14)
