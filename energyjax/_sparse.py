r"""Sparse Jacobians for the Rosenbrock step: a pattern, a colouring, a sparse LU.

A network's Jacobian follows its graph: a node's rates depend on the states of the
components within a hop or two, so a row has a bounded number of entries however large
the network. Two things then make a step cost about linear in the number of states $n$
instead of the dense $O(n^3)$:

- **Compressed Jacobian.** Columns that share no row are given one colour (greedy
  distance-2 colouring, Curtis–Powell–Reid) and probed with one Jacobian-vector
  product each: the step takes `colours + 1` jvps (the time derivative too) instead of
  $n + 1$, and reads the entries back from the pattern.
- **Sparse LU.** $W = I/(h\gamma) - J$ is factorised once per step by SuperLU
  (`scipy.sparse.linalg.splu`, through `jax.pure_callback`) and the factors serve every
  stage: a solve is keyed by the matrix's entries, and the last factorisations are kept.
  `jax.lax.custom_linear_solve` makes the solve differentiable (forward and reverse
  mode: the transposed solve reuses the factors).

The pattern is found numerically (`jacobian_sparsity`): the union of the nonzeros of the
dense Jacobian at a few random perturbations of a state. An entry that is zero at every
probe but not always (a `where` whose other branch is never taken there) would be
missed; the probes are spread to make that unlikely. A batch under `vmap` solves sample
by sample on the host, and past 16 samples each stage factorises anew.
"""

import collections
import dataclasses
import functools
import threading

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse
import scipy.sparse.linalg
from jax.flatten_util import ravel_pytree


@dataclasses.dataclass(frozen=True, eq=False)
class JacobianSparsity:
    """The pattern of a vector field's Jacobian with respect to its stiff states.

    `rows`, `cols`: the entries, rows over the stiff states then the passive ones
    (`n_stiff + n_passive`), columns over the stiff states; every stiff diagonal entry is
    in the pattern. `colours`: a colour per stiff column, no two columns of one colour
    sharing a row. Build it with `jacobian_sparsity`.
    """

    n_stiff: int
    n_passive: int
    rows: np.ndarray
    cols: np.ndarray
    colours: np.ndarray

    def __post_init__(self):
        rows, cols = np.asarray(self.rows), np.asarray(self.cols)
        if rows.shape != cols.shape or rows.ndim != 1:
            raise ValueError("JacobianSparsity: rows and cols must be 1-d and of one length")
        if self.colours.shape != (self.n_stiff,):
            raise ValueError(f"JacobianSparsity: colours must have one entry per stiff "
                             f"state ({self.n_stiff}), got shape {self.colours.shape}")
        if rows.size and (rows.max() >= self.n_stiff + self.n_passive or cols.max() >= self.n_stiff):
            raise ValueError("JacobianSparsity: an entry lies outside the Jacobian")

    @property
    def n_colours(self) -> int:
        return int(self.colours.max()) + 1 if self.colours.size else 0

    @property
    def nnz(self) -> int:
        return int(self.rows.size)

    @property
    def stiff_entries(self) -> np.ndarray:
        """Indices (into `rows`, `cols`) of the entries of the stiff block."""
        return np.flatnonzero(self.rows < self.n_stiff)

    @property
    def passive_entries(self) -> np.ndarray:
        return np.flatnonzero(self.rows >= self.n_stiff)

    def seeds(self, dtype=float) -> np.ndarray:
        """The tangents of the compressed Jacobian: `(colours, n_stiff)`, one per colour."""
        s = np.zeros((self.n_colours, self.n_stiff), dtype)
        s[self.colours, np.arange(self.n_stiff)] = 1.0
        return s

    @functools.cached_property
    def _lu(self):
        """The SuperLU holder of this pattern, made on first use."""
        e = self.stiff_entries
        return _SuperLU(self.n_stiff, self.rows[e], self.cols[e])


def colour_columns(rows, cols, n_cols) -> np.ndarray:
    """Greedy colouring of the columns of a sparse pattern so that no two columns of one
    colour have an entry in the same row (largest-first order)."""
    rows, cols = np.asarray(rows, int), np.asarray(cols, int)
    P = scipy.sparse.csc_matrix((np.ones(rows.size), (rows, cols)),
                                shape=(int(rows.max(initial=-1)) + 1, n_cols))
    R = P.tocsr()
    colour = -np.ones(n_cols, int)
    for j in np.argsort(-np.diff(P.indptr), kind="stable"):
        used = set()
        for r in P.indices[P.indptr[j]:P.indptr[j + 1]]:
            used.update(colour[R.indices[R.indptr[r]:R.indptr[r + 1]]].tolist())
        c = 0
        while c in used:
            c += 1
        colour[j] = c
    return colour


def _split(y, passive):
    if not passive:
        return y, {}
    return ({k: v for k, v in y.items() if k not in passive},
            {k: v for k, v in y.items() if k in passive})


def _flat_field(vector_field, t, y, args, passive):
    """The vector field as a function of the flat stiff state, returning the flat stiff
    and passive rates (the passive states held at `y`'s)."""
    stiff, pas = _split(y, passive)
    s0, unravel = ravel_pytree(stiff)

    def f(s):
        out = vector_field(t, {**unravel(s), **pas} if passive else unravel(s), args)
        fs, fp = _split(out, passive)
        return jnp.concatenate([ravel_pytree(fs)[0], ravel_pytree(fp)[0]])

    return f, s0, sum(int(np.size(v)) for v in jax.tree.leaves(pas))


def jacobian_sparsity(vector_field, t, y, args=None, *, passive=(), probes=3, spread=0.1,
                      seed=0) -> JacobianSparsity:
    """Detect the pattern of `vector_field`'s Jacobian at and around the state `y`.

    The union of the nonzeros of the dense Jacobian (`jax.jacfwd`, once, compiled) at `y`
    and at `probes - 1` random perturbations of it (each state scaled by a factor in
    1 ± `spread`, plus `spread` × its mean magnitude). `passive`: the keys kept out of
    the Jacobian's columns, as the solver's. Costs one dense Jacobian per probe: meant
    for once per network structure, not per step."""
    if not (isinstance(probes, int) and probes >= 1):
        raise ValueError(f"jacobian_sparsity: probes must be an int >= 1, got {probes!r}")
    passive = tuple(k for k in passive if isinstance(y, dict) and k in y)
    f, s0, _ = _flat_field(vector_field, t, y, args, passive)
    jac = jax.jit(jax.jacfwd(f))
    s0 = np.asarray(s0, float)
    rng = np.random.default_rng(seed)
    scale = spread * (np.mean(np.abs(s0)) + 1.0)
    pattern = None
    for k in range(probes):
        s = s0 if k == 0 else s0 * (1 + spread * rng.uniform(-1, 1, s0.shape)) + scale * rng.uniform(-1, 1, s0.shape)
        J = np.asarray(jac(jnp.asarray(s)))
        if not np.all(np.isfinite(J)):
            raise ValueError(f"jacobian_sparsity: the Jacobian is not finite at probe {k} "
                             f"(spread {spread}); pass a state where the vector field is defined")
        nz = J != 0
        pattern = nz if pattern is None else pattern | nz
    n_s = s0.size
    pattern[np.arange(n_s), np.arange(n_s)] = True
    rows, cols = np.nonzero(pattern)
    return JacobianSparsity(n_s, pattern.shape[0] - n_s, rows.astype(np.int32),
                            cols.astype(np.int32), colour_columns(rows, cols, n_s))


def jvps(f_t, t0, s0, seeds):
    """`f(t0, s0)` and the jvps of `f_t(t, s)` (flat rates) at `(t0, s0)` along the rows of
    `seeds` (`(k, 1 + n_stiff)`: the time's tangent, then the state's), as `(k, n_rates)`."""
    v0 = jnp.concatenate([jnp.reshape(t0, (1,)).astype(s0.dtype), s0])
    return jax.vmap(lambda dv: jax.jvp(lambda v: f_t(v[0], v[1:]), (v0,), (dv,)),
                    out_axes=(None, 0))(jnp.asarray(seeds, s0.dtype))


def compressed_jacobian(f_t, sparsity: JacobianSparsity, t0, s0):
    """`f(t0)`, `∂f/∂t` and the pattern's entries of `∂f/∂s` of `f_t(t, s)` (flat rates,
    stiff then passive) from `colours + 1` jvps."""
    sp = sparsity
    seeds = np.zeros((sp.n_colours + 1, sp.n_stiff + 1))
    seeds[0, 0] = 1.0
    seeds[1:, 1:] = sp.seeds()
    f0, out = jvps(f_t, t0, s0, seeds)
    return f0, out[0], out[1 + sp.colours[sp.cols], sp.rows]


def sparse_matvec(rows, cols, data, x, n_rows):
    return jax.ops.segment_sum(data * x[cols], rows, n_rows, indices_are_sorted=False)


def sparse_solve(sparsity: JacobianSparsity, data, b):
    """Solve `A x = b`, `A` the stiff block with entries `data` (at the pattern's stiff
    entries), by SuperLU; differentiable in `data` and `b`. A singular matrix gives NaN
    (the Rosenbrock step is then rejected and shrunk)."""
    e = sparsity.stiff_entries
    rows, cols = sparsity.rows[e], sparsity.cols[e]
    n = sparsity.n_stiff
    lu = sparsity._lu
    shape = jax.ShapeDtypeStruct(b.shape, b.dtype)

    def matvec(x):
        return sparse_matvec(rows, cols, data, x, n)

    # One operand per callback: each operand costs a transfer (about 30 µs on a CPU).
    def solve(_, rhs):
        return jax.pure_callback(lu.solve, shape, jnp.concatenate([data, rhs]),
                                 vmap_method="sequential")

    def transpose_solve(_, rhs):
        return jax.pure_callback(lu.solve_transpose, shape, jnp.concatenate([data, rhs]),
                                 vmap_method="sequential")

    return jax.lax.custom_linear_solve(matvec, b, solve, transpose_solve)


class _SuperLU:
    """SuperLU factorisations of matrices of one pattern, the last few kept: the stages
    of a step solve with the same matrix, so each step factorises once."""

    keep = 16

    def __init__(self, n, rows, cols):
        self.n = n
        order = np.lexsort((rows, cols))  # column-major: CSC
        self.order = order
        self.indices = np.asarray(rows[order], np.int32)
        self.indptr = np.searchsorted(cols[order], np.arange(n + 1)).astype(np.int32)
        self.cache = collections.deque(maxlen=self.keep)
        self.lock = threading.Lock()
        self.factorisations = 0

    def factors(self, data):
        data = np.asarray(data)
        with self.lock:
            for k in range(len(self.cache) - 1, -1, -1):  # the latest first
                kept, lu = self.cache[k]
                if np.array_equal(kept, data):
                    return lu
        A = scipy.sparse.csc_matrix((data[self.order], self.indices, self.indptr),
                                    shape=(self.n, self.n))
        try:
            lu = scipy.sparse.linalg.splu(A, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.1)
        except RuntimeError:  # exactly singular
            lu = None
        with self.lock:
            self.factorisations += 1
            self.cache.append((data.copy(), lu))
        return lu

    def solve(self, data_rhs, transpose=False):
        """`data_rhs`: the matrix's entries, then the right-hand side."""
        data_rhs = np.asarray(data_rhs)
        data, b = data_rhs[: -self.n], data_rhs[-self.n:]
        lu = self.factors(data)
        if lu is None or not np.all(np.isfinite(b)):
            return np.full(b.shape, np.nan, b.dtype)
        return lu.solve(b, trans="T" if transpose else "N").astype(b.dtype)

    def solve_transpose(self, data_rhs):
        return self.solve(data_rhs, transpose=True)
