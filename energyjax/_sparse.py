r"""Sparse Jacobians for the Rosenbrock step: a pattern, a colouring, a sparse LU.

A network's Jacobian follows its graph: a node's rates depend on the states of the
components within a hop or two, so a row has a bounded number of entries however large
the network. Two things then make a step cost about linear in the number of states $n$
instead of the dense $O(n^3)$:

- **Compressed Jacobian.** Columns that share no row are given one colour (greedy
  distance-2 colouring, Curtis–Powell–Reid) and probed with one Jacobian-vector
  product each: the step takes `colours + 1` jvps (the time derivative too) instead of
  $n + 1$, and reads the entries back from the pattern.
- **Sparse LU**, once per step, its factors serving every stage; `lu` chooses how.
  `"xla"` (the default, `_LevelLU`): LU without pivoting in a fill-reducing order found
  once, computed level by level of the elimination tree inside the compiled step, so
  that it needs no host round trip and vectorises under `vmap`; the narrow top of the
  tree (`dense_root`) is one dense block, factorised with partial pivoting by LAPACK,
  where level by level it would be a few kernel launches per state. `"superlu"`
  (`_SuperLU`): SciPy's SuperLU with threshold pivoting, through `jax.pure_callback`,
  a solve keyed by the matrix's entries and the last factorisations kept; a vmapped
  batch is solved sample by sample on the host, and past 16 samples each stage
  factorises anew. Either way `jax.lax.custom_linear_solve` makes the solve
  differentiable (forward and reverse mode: the transposed solve reuses the factors).

The pattern is found numerically (`jacobian_sparsity`): the union of the nonzeros of the
dense Jacobian at a few random perturbations of a state. An entry that is zero at every
probe but not always (a `where` whose other branch is never taken there) would be
missed; the probes are spread to make that unlikely.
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
    sharing a row. `lu`: the factorisation, `"xla"` or `"superlu"` (module docstring).
    `dense_root`: with `"xla"`, the top levels of the elimination tree, as many as hold
    at most this many states, are factorised as one dense block with partial pivoting
    (0: none); `None` (default): at most 96 states and half of them, and only where
    that replaces 8 levels or more. A root of every state made a step slower (on 30
    meshed nodes 0.12 ms against 0.075 ms with none), a root of 30 of their 71 states
    faster (0.062 ms), and 96 states did best at 1 000 nodes
    (`benchmarks/network_scaling.py --step`). Build it with `jacobian_sparsity`.
    """

    n_stiff: int
    n_passive: int
    rows: np.ndarray
    cols: np.ndarray
    colours: np.ndarray
    lu: str = "xla"
    dense_root: int | None = None

    def __post_init__(self):
        if self.lu not in ("xla", "superlu"):
            raise ValueError(f"JacobianSparsity: lu must be 'xla' or 'superlu', got {self.lu!r}")
        if not (self.dense_root is None or (isinstance(self.dense_root, (int, np.integer))
                                            and not isinstance(self.dense_root, bool)
                                            and self.dense_root >= 0)):
            raise ValueError(f"JacobianSparsity: dense_root must be None or an int >= 0, got "
                             f"{self.dense_root!r}")
        rows, cols = np.asarray(self.rows), np.asarray(self.cols)
        if rows.shape != cols.shape or rows.ndim != 1:
            raise ValueError("JacobianSparsity: rows and cols must be 1-d and of one length")
        if self.colours.shape != (self.n_stiff,):
            raise ValueError(f"JacobianSparsity: colours must have one entry per stiff "
                             f"state ({self.n_stiff}), got shape {self.colours.shape}")
        if rows.size and (rows.max() >= self.n_stiff + self.n_passive or cols.max() >= self.n_stiff):
            raise ValueError("JacobianSparsity: an entry lies outside the Jacobian")
        if rows.size and np.unique(rows.astype(np.int64) * self.n_stiff + cols).size != rows.size:
            raise ValueError("JacobianSparsity: an entry (row, col) appears more than once")
        diagonal = np.zeros(self.n_stiff, bool)
        diagonal[cols[rows == cols]] = True
        if not diagonal.all():
            raise ValueError(f"JacobianSparsity: the stiff diagonal entries "
                             f"{np.flatnonzero(~diagonal)[:5].tolist()} are missing: W = "
                             f"I/(hγ) - J needs every one")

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

    def jacobian(self, f_t, t, s):
        """`(f, ∂f/∂t, entries)` of `f_t(t, s)` (flat rates, stiff states then passive)
        at `(t, s)` from `colours + 1` jvps: `entries`, those of `∂f/∂s` at `rows`,
        `cols`."""
        return compressed_jacobian(f_t, self, t, s)

    def factor(self, data):
        """The factors of the stiff block whose entries (at `stiff_entries`) are `data`,
        for `solve`: made once, they serve every right-hand side."""
        return sparse_factor(self, data)

    def solve(self, data, b, factors=None):
        """`x` with `A x = b`, `A` the stiff block whose entries are `data`, by this
        pattern's `lu` (`factors` from `factor`, made here if not given); differentiable
        in `data` and `b`. A singular matrix gives inf or NaN."""
        return sparse_solve(self, data, b, factors)

    @functools.cached_property
    def _lu(self):
        """The factorisation of this pattern (`_LevelLU` or the `_SuperLU` holder), made
        on first use."""
        e = self.stiff_entries
        if self.lu == "xla":
            return _LevelLU(self.n_stiff, self.rows[e], self.cols[e], self.dense_root)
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
                      seed=0, lu="xla", dense_root=None) -> JacobianSparsity:
    """Detect the pattern of `vector_field`'s Jacobian at and around the state `y`.

    The union of the nonzeros of the dense Jacobian (`jax.jacfwd`, once, compiled) at `y`
    and at `probes - 1` random perturbations of it (each state scaled by a factor in
    1 ± `spread`, plus `spread` × its mean magnitude). `passive`: the keys kept out of
    the Jacobian's columns, as the solver's. `lu`: how a step factorises
    `I/(hγ) - J`: `"xla"` (the default: LU without pivoting in a fixed order, inside the
    compiled step, vectorised under vmap) or `"superlu"` (SciPy's SuperLU with threshold
    pivoting, through a host callback). `dense_root`: with `"xla"`, the top levels of
    the elimination tree holding at most this many states are factorised as one dense
    block with partial pivoting (0: none; default: by size, `JacobianSparsity`). Costs
    one dense Jacobian per probe: meant for once per network structure, not per step."""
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
                            cols.astype(np.int32), colour_columns(rows, cols, n_s), lu,
                            dense_root)


def jvps(f_t, t0, s0, seeds):
    """`f(t0, s0)` and the jvps of `f_t(t, s)` (flat rates, or a tuple of them) at
    `(t0, s0)` along the rows of `seeds` (`(k, 1 + n_stiff)`: the time's tangent, then the
    state's), as `(k, n_rates)` (each with a leading `k`)."""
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


def sparse_factor(sparsity: JacobianSparsity, data):
    """The factors of the stiff block with entries `data`, for `sparse_solve`: with
    `lu="xla"`, `(V, root)`, the slots of L + U and the dense root's `(lu, perm)` (or
    `None` without a root); with `"superlu"`, `data` itself (SuperLU factorises on the
    host, once per matrix, on its first solve)."""
    return sparsity._lu.factor(data) if sparsity.lu == "xla" else data


def accurate_or_nan(sparsity: JacobianSparsity, data, b, x):
    """`x`, or NaN if it does not solve `A x = b` (`A` the stiff block with entries
    `data`) to √eps of the scale `|b| + |A| |x|` (max norms): what an unpivoted LU's small
    pivot gives. Not differentiated (the test is on the values)."""
    e = sparsity.stiff_entries
    rows, cols, n = sparsity.rows[e], sparsity.cols[e], sparsity.n_stiff
    res = b - sparse_matvec(rows, cols, data, x, n)
    norm = jnp.max(jax.ops.segment_sum(jnp.abs(data), rows, n))
    scale = jnp.max(jnp.abs(b)) + norm * jnp.max(jnp.abs(x))
    bad = jax.lax.stop_gradient(jnp.max(jnp.abs(res)) > jnp.sqrt(jnp.finfo(x.dtype).eps) * scale)
    return jnp.where(bad, jnp.nan, x)


def sparse_solve(sparsity: JacobianSparsity, data, b, factors=None):
    """Solve `A x = b`, `A` the stiff block with entries `data` (at the pattern's stiff
    entries), with `factors` (`sparse_factor`; made here if not given), by the pattern's
    `lu`: differentiable in `data` and `b` either way. A singular matrix gives inf or
    NaN (the Rosenbrock step is then rejected and shrunk)."""
    e = sparsity.stiff_entries
    rows, cols = sparsity.rows[e], sparsity.cols[e]
    n = sparsity.n_stiff
    lu = sparsity._lu

    def matvec(x):
        return sparse_matvec(rows, cols, data, x, n)

    if sparsity.lu == "xla":
        V = lu.factor(data) if factors is None else factors
        return jax.lax.custom_linear_solve(
            matvec, b, lambda _, rhs: lu.solve(V, rhs),
            lambda _, rhs: lu.solve(V, rhs, transpose=True))
    shape = jax.ShapeDtypeStruct(b.shape, b.dtype)

    # One operand per callback: each operand costs a transfer (about 30 µs on a CPU).
    def solve(_, rhs):
        return jax.pure_callback(lu.solve, shape, jnp.concatenate([data, rhs]),
                                 vmap_method="sequential")

    def transpose_solve(_, rhs):
        return jax.pure_callback(lu.solve_transpose, shape, jnp.concatenate([data, rhs]),
                                 vmap_method="sequential")

    return jax.lax.custom_linear_solve(matvec, b, solve, transpose_solve)


def _forest_order(n, rows, cols):
    """Nested dissection by centroids where the graph of Aᵀ + A is a forest (a radial
    network's): each component's centroid, the state whose removal leaves no part of more
    than half of it, is eliminated after the parts, recursively. The elimination tree is
    then O(log n) deep: 10 levels on a 1 000-node radial network, where minimum degree
    gave 29 (at 35 % more fill). `position[state]`, or `None` if the graph has a cycle."""
    rows, cols = np.asarray(rows, np.int64), np.asarray(cols, np.int64)
    off = rows != cols
    lo, hi = np.minimum(rows[off], cols[off]), np.maximum(rows[off], cols[off])
    edges = np.unique(lo * n + hi)
    adj = [[] for _ in range(n)]
    for u, v in zip((edges // n).tolist(), (edges % n).tolist()):
        adj[u].append(v)
        adj[v].append(u)
    removed = np.zeros(n, bool)

    def component(start):  # the states reachable from `start` past the removed ones
        seen, out, k = {start}, [start], 0
        while k < len(out):
            for w in adj[out[k]]:
                if not removed[w] and w not in seen:
                    seen.add(w)
                    out.append(w)
            k += 1
        return out

    components, covered = [], np.zeros(n, bool)
    for s in range(n):
        if not covered[s]:
            components.append(component(s))
            covered[components[-1]] = True
    if edges.size != n - len(components):
        return None
    order, tasks = [], [("split", c) for c in components]
    while tasks:  # post-order: a centroid after the parts it separates
        kind, item = tasks.pop()
        if kind == "emit":
            order.append(item)
            continue
        parent, bfs = {item[0]: -1}, item  # `item` is in breadth-first order from item[0]
        for u in bfs:
            for w in adj[u]:
                if not removed[w] and w not in parent:
                    parent[w] = u
        size = dict.fromkeys(bfs, 1)
        for u in reversed(bfs[1:]):
            size[parent[u]] += size[u]
        c = bfs[0]
        while True:  # down to the heavy child while one holds more than half
            heavy = [w for w in adj[c] if not removed[w] and parent[w] == c
                     and size[w] > len(bfs) // 2]
            if not heavy:
                break
            c = heavy[0]
        removed[c] = True
        tasks.append(("emit", c))
        tasks.extend(("split", component(w)) for w in adj[c] if not removed[w])
    position = np.empty(n, int)
    position[np.asarray(order, int)] = np.arange(n)
    return position


def _fill_reducing_order(n, rows, cols):
    """The order in which to factorise the pattern (`rows`, `cols`): `position[state]`.
    Nested dissection by centroids where its graph is a forest (`_forest_order`), else
    SuperLU's minimum-degree order on Aᵀ + A, found on a matrix of the pattern with a
    dominant diagonal."""
    tree = _forest_order(n, np.asarray(rows), np.asarray(cols))
    if tree is not None:
        return tree
    probe = np.where(rows == cols, 1.0 + n, np.random.default_rng(0).uniform(-1, 1, rows.size))
    A = scipy.sparse.csc_matrix((probe, (rows, cols)), shape=(n, n))
    return scipy.sparse.linalg.splu(A, permc_spec="MMD_AT_PLUS_A").perm_c


class _SuperLU:
    """SuperLU factorisations of matrices of one pattern, the last few kept: the stages
    of a step solve with the same matrix, so each step factorises once.

    The fill-reducing order (`_fill_reducing_order`) is found once, and every later
    matrix is factorised in that order (`permc_spec="NATURAL"` on the permuted matrix):
    recomputing the order at each factorisation took half its time on a 1 000-node
    network."""

    keep = 16

    def __init__(self, n, rows, cols):
        self.n = n
        rows, cols = np.asarray(rows, int), np.asarray(cols, int)
        position = _fill_reducing_order(n, rows, cols)
        self.inverse = np.argsort(position)  # the permuted matrix is A[inverse][:, inverse]
        rows, cols = position[rows], position[cols]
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
            lu = scipy.sparse.linalg.splu(A, permc_spec="NATURAL", diag_pivot_thresh=0.1)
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
        x = np.empty_like(b)
        x[self.inverse] = lu.solve(b[self.inverse], trans="T" if transpose else "N")
        return x

    def solve_transpose(self, data_rhs):
        return self.solve(data_rhs, transpose=True)


def _lu_permutation(pivots):
    """LAPACK's row interchanges (row k swapped with `pivots[k]`, in turn) as the
    permutation `perm` with `A[perm] = L U`: the product of the transpositions, taken
    pairwise in log2(m) batched gathers. (`jax.scipy.linalg.lu_solve` and
    `jax.lax.linalg.lu` compute it in a loop of m iterations: in a one-off profile of a
    1 000-node network's step with a 113-state root, more time than the rest of the
    step.)"""
    m = pivots.shape[-1]
    eye = jnp.arange(m, dtype=pivots.dtype)
    k = jnp.arange(m)
    T = jnp.broadcast_to(eye, (m, m))
    T = T.at[k, pivots].set(k.astype(pivots.dtype)).at[k, k].set(pivots)  # T[k] swaps k, piv[k]
    while T.shape[0] > 1:
        if T.shape[0] % 2:
            T = jnp.concatenate([T, eye[None]])
        T = jnp.take_along_axis(T[0::2], T[1::2], axis=1)  # (a ∘ b)[i] = a[b[i]]
    return T[0]


def _dense_lu_solve(root, b, transpose=False):
    """Solve `A x = b` (or `Aᵀ x = b`) with `A[perm] = L U` (`root = (lu, perm)`)."""
    lu, perm = root
    tri = jax.lax.linalg.triangular_solve
    if transpose:  # Aᵀ = Uᵀ Lᵀ P: Uᵀ z = b, Lᵀ w = z, x[perm] = w
        z = tri(lu, b[:, None], left_side=True, lower=False, transpose_a=True)
        w = tri(lu, z, left_side=True, lower=True, unit_diagonal=True, transpose_a=True)
        return jnp.zeros_like(b).at[perm].set(w[:, 0])
    y = tri(lu, b[perm][:, None], left_side=True, lower=True, unit_diagonal=True)
    return tri(lu, y, left_side=True, lower=False)[:, 0]


def _products(V, products):
    """Per entry, the sum of its products `V[a] V[b]` (`products`: `_LevelLU`'s flat
    lists `(a, b, entry, n_entries)`, sorted by entry)."""
    a, b, seg, n = products
    if a.size == 0:
        return jnp.zeros(n, V.dtype)
    return jax.ops.segment_sum(V[a] * V[b], seg, n, indices_are_sorted=True)


class _LevelLU:
    r"""LU of matrices of one pattern, in XLA, without pivoting below its dense root: a
    schedule found once.

    The order is `_fill_reducing_order`'s (centroids on a forest, else minimum degree),
    found once, then renumbered by the level of each state in the elimination
    tree (the same fill). A level's rows of U depend only on entries at lower levels, and
    its columns of L on those and on the level's own pivots, so each is computed at once:
    one gather, multiply and sum over their lists of products, listed one after another
    (a padded layout, every entry as long as the longest, was 96 % padding on a meshed
    network's root and 80 % on its levels, most of the factorisation's time). The
    triangular solves go level by level too (padded: there a flat sum's scatter costs more
    than the padding), up and down the tree. A step's factorisation and its
    stages' solves then stay inside the compiled loop (no host callback) and vectorise
    under `vmap`. Without pivoting, a zero pivot gives inf or NaN, and the Rosenbrock step
    makes a solve whose residual exceeds √eps of its scale NaN too (a small pivot): the
    step is then rejected and shrunk, and a smaller step makes `I/(hγ) - J` diagonally
    dominant.

    The top of the tree is narrow (a meshed network's separators: a chain of one state
    per level), and each level is a few kernels whose cost is their launch, not their
    arithmetic (`benchmarks/network_scaling.py --step` counts them). So the top levels
    holding at most `dense_root` states are one block (`None`: up to `AUTO_ROOT` states
    and half of them, if that replaces `AUTO_ROOT_LEVELS` levels or more): its Schur
    complement (from the lower levels' factors, in one step) is factorised dense,
    with partial pivoting, and solved with by LAPACK."""

    AUTO_ROOT, AUTO_ROOT_LEVELS = 96, 8

    def __init__(self, n, rows, cols, dense_root=0):
        rows, cols = np.asarray(rows, int), np.asarray(cols, int)
        mmd = _fill_reducing_order(n, rows, cols)
        r, c = mmd[rows], mmd[cols]
        # Symbolic factorisation on the structure of A + Aᵀ: the elimination tree, the fill.
        higher = [set() for _ in range(n)]
        for a, b in zip(r, c):
            if a != b:
                higher[min(a, b)].add(max(a, b))
        parent = np.full(n, -1)
        for k in range(n):
            if higher[k]:
                parent[k] = p = min(higher[k])
                higher[p] |= higher[k] - {p}
        level = np.zeros(n, int)
        for k in range(n):  # children come before their parents
            if parent[k] >= 0:
                level[parent[k]] = max(level[parent[k]], level[k] + 1)
        # Renumber by level (a topological order of the tree: the same fill).
        by_level = np.lexsort((np.arange(n), level))
        new = np.empty(n, int)
        new[by_level] = np.arange(n)
        self.position = new[mmd]  # state -> position in the factorised order
        upper = [sorted(new[j] for j in higher[k]) for k in by_level]  # per new position
        lev = level[by_level]
        self.n, self.levels = n, int(lev.max()) + 1 if n else 0
        self.bounds = np.searchsorted(lev, np.arange(self.levels + 1))  # positions per level
        # The dense root: the top levels, from `self.top` on, positions from `self.r0`.
        self.top = self.levels
        limit = min(self.AUTO_ROOT, n // 2) if dense_root is None else dense_root
        while self.top > 0 and n - self.bounds[self.top - 1] <= limit:
            self.top -= 1
        if dense_root is None and self.levels - self.top < self.AUTO_ROOT_LEVELS:
            self.top = self.levels
        self.r0 = int(self.bounds[self.top])
        lower = [[] for _ in range(n)]
        for i in range(n):
            for j in upper[i]:
                lower[j].append(i)
        # The entries of L + U, ordered level by level: a level's U rows (diagonal first),
        # then its L columns.
        slot = {}
        u_blocks, l_blocks = [], []
        for ell in range(self.levels):
            lo, hi = self.bounds[ell], self.bounds[ell + 1]
            u = [(k, k) for k in range(lo, hi)] + [(k, j) for k in range(lo, hi) for j in upper[k]]
            l_ = [(i, k) for k in range(lo, hi) for i in upper[k]]
            for blk, out in ((u, u_blocks), (l_, l_blocks)):
                start = len(slot)
                for e in blk:
                    slot[e] = len(slot)
                out.append((start, len(slot)))
        self.nnz = len(slot)
        zero = self.nnz  # a slot that stays 0: the padding's
        low = [set(x) for x in lower]

        def products(i, j, below=n):
            ms = sorted(m for m in low[i] & low[j] if m < below)
            return [slot[(i, m)] for m in ms], [slot[(m, j)] for m in ms]

        def flat(entries, below=n):
            # Each entry's products, one after another, with the entry each belongs to.
            pa, pb, seg = [], [], []
            for k, (i, j) in enumerate(entries):
                x, y = products(i, j, below)
                pa += x
                pb += y
                seg += [k] * len(x)
            return (np.asarray(pa, np.int32), np.asarray(pb, np.int32),
                    np.asarray(seg, np.int32), len(entries))

        entries = list(slot)  # in slot order (insertion order)
        self.u_steps, self.l_steps = [], []
        for ell in range(self.top):
            u0, u1 = u_blocks[ell]
            l0, l1 = l_blocks[ell]
            self.u_steps.append((u0, u1, flat(entries[u0:u1])))
            diag = np.asarray([slot[(j, j)] for (_, j) in entries[l0:l1]], np.int32)
            self.l_steps.append((l0, l1, flat(entries[l0:l1]), diag))
        # The root's Schur complement: its entries less the products over lower levels.
        root = [(i, j) for (i, j) in entries if i >= self.r0 and j >= self.r0]
        self.root_slots = np.asarray([slot[e] for e in root], np.int32)
        self.root_index = tuple(np.asarray([e[k] - self.r0 for e in root], np.int32)
                                for k in (0, 1))
        self.root_products = flat(root, below=self.r0)
        # The matrix's entries into the slots of L + U.
        pr, pc = self.position[rows], self.position[cols]
        self.data_slot = np.asarray([slot[(a, b)] for a, b in zip(pr, pc)], np.int32)
        # Triangular solves, pull form, one level at a time: for each position, the slots
        # and positions of its row of L (left of the diagonal) and of U (right of it).
        def ell_rows(lists, ranges=None):
            out = []
            if ranges is None:
                ranges = [self.bounds[ell:ell + 2] for ell in range(self.top)]
            for lo, hi in ranges:
                w = max((len(lists[k]) for k in range(lo, hi)), default=0)
                S = np.full((hi - lo, w), zero, np.int32)
                P = np.full((hi - lo, w), n, np.int32)
                for k in range(lo, hi):
                    for q, (s_, p_) in enumerate(lists[k]):
                        S[k - lo, q], P[k - lo, q] = s_, p_
                out.append((lo, hi, S, P))
            return out

        self.fwd = ell_rows([[(slot[(i, m)], m) for m in lower[i]] for i in range(n)])  # L y = b
        self.bwd = ell_rows([[(slot[(i, j)], j) for j in upper[i]] for i in range(n)])  # U x = y
        self.fwd_t = ell_rows([[(slot[(m, i)], m) for m in lower[i]] for i in range(n)])  # Uᵀ z = b
        self.bwd_t = ell_rows([[(slot[(j, i)], j) for j in upper[i]] for i in range(n)])  # Lᵀ x = z
        self.diag = np.asarray([slot[(k, k)] for k in range(n)], np.int32)
        # The root's right-hand side less the lower levels' part: L's rows (plain), U's
        # columns (transposed) at the root, over the positions below it.
        at_root = [(self.r0, n)] if self.r0 < n else []
        self.root_fwd = ell_rows([[(slot[(i, m)], m) for m in lower[i] if m < self.r0]
                                  for i in range(n)], at_root)
        self.root_fwd_t = ell_rows([[(slot[(m, i)], m) for m in lower[i] if m < self.r0]
                                    for i in range(n)], at_root)

    def factor(self, data):
        """The slots of L + U (then a zero) for the matrix's entries `data`, and the dense
        root's LU (`jax.scipy.linalg.lu_factor`) and row permutation (`_lu_permutation`),
        or `None` without a root."""
        V = jnp.zeros(self.nnz + 1, data.dtype).at[self.data_slot].set(data)
        for (u0, u1, up), (l0, l1, lp, diag) in zip(self.u_steps, self.l_steps):
            V = V.at[u0:u1].set(V[u0:u1] - _products(V, up))
            V = V.at[l0:l1].set((V[l0:l1] - _products(V, lp)) / V[diag])
        if self.r0 == self.n:
            return V, None
        schur = V[self.root_slots] - _products(V, self.root_products)
        m = self.n - self.r0
        S = jnp.zeros((m, m), data.dtype).at[self.root_index].set(schur)
        lu, pivots = jax.scipy.linalg.lu_factor(S)
        return V, (lu, _lu_permutation(pivots))

    def _sweep(self, V, x, steps, diag):
        # x: a state vector with a trailing 0 (the padding's position).
        for lo, hi, S, P in steps:
            xl = x[lo:hi] - jnp.sum(V[S] * x[P], axis=1)
            x = x.at[lo:hi].set(xl if diag is None else xl / V[diag[lo:hi]])
        return x

    def solve(self, factors, b, transpose=False):
        V, root = factors
        x = jnp.zeros(self.n + 1, b.dtype).at[self.position].set(b)
        fwd, bwd, root_fwd = ((self.fwd_t, self.bwd_t, self.root_fwd_t) if transpose else
                              (self.fwd, self.bwd, self.root_fwd))
        x = self._sweep(V, x, fwd, self.diag if transpose else None)
        if root is not None:
            x = self._sweep(V, x, root_fwd, None)
            x = x.at[self.r0:self.n].set(_dense_lu_solve(root, x[self.r0:self.n], transpose))
        x = self._sweep(V, x, bwd[::-1], None if transpose else self.diag)
        return x[self.position]
