r"""Rosenbrock (linearly implicit) solvers for small stiff closed loops.

Why not diffrax's ESDIRK methods: the energy-based loops are stiff (the RLC loop
under FBLC has a mode at $-5.7\cdot10^3$ 1/s) *and* strongly nonlinear in the stiff
direction (the map back divides by $i_1$). Kvaerno5's chord iteration, which
freezes the Jacobian over a step, then fails to converge on most steps: on one
profile of the benchmark scenario it rejected 2 231 of 3 900 steps
(`benchmarks/implicit_steps.py`). A Rosenbrock method needs no
iteration at all: one Jacobian per step and one linear solve per stage, with the
matrix $I/(h\gamma) - J$ factorised once.

Two things make it cheap under `jax.vmap` on a CPU:

- the linear algebra is unrolled into elementwise operations (Gaussian
  elimination with partial pivoting, written out for the small stiff block), so
  a batch of $N$ trajectories costs $N$-wide vector instructions rather than $N$
  calls into LAPACK;
- *passive* states, whose rates depend on the others but that no rate depends
  on (cost quadratures, integrated interaction variables), are kept out of the
  Jacobian and the factorisation. Their stage increments follow exactly from the
  block-triangular structure, $k_p = h\gamma\,(\mathrm{rhs}_p + J_{ps} k_s)$.

Coefficients: Hairer & Wanner, *Solving ODEs II* (RODAS), and Di Marzo (1993)
for Rodas5, in the $(a, C, c, d, \gamma, H)$ form used by OrdinaryDiffEq.jl.
"""

import dataclasses
from collections.abc import Callable
from typing import ClassVar

import diffrax as dfx
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from ._sparse import (
    JacobianSparsity,
    accurate_or_nan,
    compressed_jacobian,
    jvps,
    sparse_factor,
    sparse_matvec,
    sparse_solve,
)
from ._sensitivity import Sens
from ._tracing import trace_once


@dataclasses.dataclass(frozen=True, eq=False)
class RosenbrockTableau:
    r"""Stage $i$: $(I/(h\gamma) - J)\,k_i = f(t_0 + c_i h, y_0 + \sum_j a_{ij} k_j)
    + d_i h \partial_t f + \sum_j (C_{ij}/h) k_j$; $y_1 = y_0 + \sum_j b_j k_j$,
    error $\sum_j \tilde b_j k_j$; dense output from the rows of `H`."""

    a: np.ndarray
    C: np.ndarray
    c: np.ndarray
    d: np.ndarray
    gamma: float
    b: np.ndarray
    b_error: np.ndarray
    H: np.ndarray
    order: int


def _stiffly_accurate(a, C, c, d, gamma, H, order, b_error=None):
    a, C, H = (np.asarray(m, dtype=float) for m in (a, C, H))
    s = a.shape[0]
    b = np.append(a[-1, : s - 1], 1.0)
    if b_error is None:  # the last stage's increment: y1 less the embedded solution
        b_error = np.zeros(s)
        b_error[-1] = 1.0
    b_error = np.asarray(b_error, dtype=float)
    Cfull = np.zeros((s, s))
    Cfull[:, : s - 1] = C
    return RosenbrockTableau(
        a=a, C=Cfull, c=np.asarray(c, float), d=np.asarray(d, float), gamma=float(gamma),
        b=b, b_error=b_error, H=H, order=order,
    )


_RODAS4 = _stiffly_accurate(
    a=[
        [0, 0, 0, 0, 0, 0],
        [1.544, 0, 0, 0, 0, 0],
        [0.9466785280815826, 0.2557011698983284, 0, 0, 0, 0],
        [3.314825187068521, 2.896124015972201, 0.9986419139977817, 0, 0, 0],
        [1.221224509226641, 6.019134481288629, 12.53708332932087, -0.687886036105895, 0, 0],
        [1.221224509226641, 6.019134481288629, 12.53708332932087, -0.687886036105895, 1, 0],
    ],
    C=[
        [0, 0, 0, 0, 0],
        [-5.6688, 0, 0, 0, 0],
        [-2.430093356833875, -0.2063599157091915, 0, 0, 0],
        [-0.1073529058151375, -9.594562251023355, -20.47028614809616, 0, 0],
        [7.496443313967647, -10.24680431464352, -33.99990352819905, 11.7089089320616, 0],
        [8.083246795921522, -7.981132988064893, -31.52159432874371, 16.31930543123136,
         -6.058818238834054],
    ],
    c=[0, 0.386, 0.21, 0.63, 1, 1],
    d=[0.25, -0.1043, 0.1035, -0.0362, 0, 0],
    gamma=0.25,
    H=[
        [10.12623508344586, -7.487995877610167, -34.80091861555747, -7.992771707568823,
         1.025137723295662, 0],
        [-0.6762803392801253, 6.087714651680015, 16.43084320892478, 24.76722511418386,
         -6.594389125716872, 0],
    ],
    order=4,
)

_RODAS5 = _stiffly_accurate(
    a=[
        [0, 0, 0, 0, 0, 0, 0, 0],
        [2.0, 0, 0, 0, 0, 0, 0, 0],
        [3.040894194418781, 1.041747909077569, 0, 0, 0, 0, 0, 0],
        [2.576417536461461, 1.62208306077664, -0.9089668560264532, 0, 0, 0, 0, 0],
        [2.760842080225597, 1.446624659844071, -0.3036980084553738, 0.2877498600325443,
         0, 0, 0, 0],
        [-14.09640773051259, 6.925207756232704, -41.47510893210728, 2.343771018586405,
         24.13215229196062, 0, 0, 0],
        [-14.09640773051259, 6.925207756232704, -41.47510893210728, 2.343771018586405,
         24.13215229196062, 1, 0, 0],
        [-14.09640773051259, 6.925207756232704, -41.47510893210728, 2.343771018586405,
         24.13215229196062, 1, 1, 0],
    ],
    C=[
        [0, 0, 0, 0, 0, 0, 0],
        [-10.31323885133993, 0, 0, 0, 0, 0, 0],
        [-21.04823117650003, -7.234992135176716, 0, 0, 0, 0, 0],
        [32.22751541853323, -4.943732386540191, 19.44922031041879, 0, 0, 0, 0],
        [-20.69865579590063, -8.816374604402768, 1.260436877740897, -0.7495647613787146,
         0, 0, 0],
        [-46.22004352711257, -17.49534862857472, -289.6389582892057, 93.60855400400906,
         318.3822534212147, 0, 0],
        [34.20013733472935, -14.1553540271769, 57.823356409884, 25.83362985412365,
         1.408950972071624, -6.551835421242162, 0],
        [42.57076742291101, -13.80770672017997, 93.98938432427124, 18.77919633714503,
         -31.5835918722337, -6.685968952921985, -5.810979938412932],
    ],
    c=[0, 0.38, 0.3878509998321533, 0.483971893787384, 0.457047700881958, 1, 1, 1],
    d=[0.19, -0.1823079225333714636, -0.319231832186874912, 0.3449828624725343,
       -0.377417564392089818, 0, 0, 0],
    gamma=0.19,
    H=[
        [27.354592673333357, -6.925207756232857, 26.40037733258859, 0.5635230501052979,
         -4.699151156849391, -1.6008677469422725, -1.5306074446748028, -1.3929872940716344],
        [44.19024239501722, 1.3677947663381929e-13, 202.93261852171622, -35.5669339789154,
         -181.91095152160645, 3.4116351403665033, 2.5793540257308067, 2.2435122582734066],
        [-44.0988150021747, -5.755396159656812e-13, -181.26175034586677, 56.99302194811676,
         183.21182741427398, -7.480257918273637, -5.792426076169686, -5.32503859794143],
    ],
    order=5,
)

# Steinebach's Rodas3P (2024, "Rosenbrock methods within OrdinaryDiffEq.jl", JuliaCon
# proceedings), with the constants of OrdinaryDiffEq.jl's `Rodas3PRodasTableau`. Its
# third stage is taken at (t0, y0) and its fifth at the fourth's point, so a step
# evaluates the vector field at two new points only; the embedded second-order
# solution is the fourth stage's, and the error k5 - k4. Dense output: the first two
# rows of that tableau's H (its third row serves OrdinaryDiffEq.jl's estimate of the
# interpolation error, which is not used here).
_RODAS3P = _stiffly_accurate(
    a=[
        [0, 0, 0, 0, 0],
        [4 / 3, 0, 0, 0, 0],
        [0, 0, 0, 0, 0],
        [2.90625, 3.375, 0.40625, 0, 0],
        [2.90625, 3.375, 0.40625, 0, 0],
    ],
    C=[
        [0, 0, 0, 0],
        [-4.0, 0, 0, 0],
        [8.25, 6.75, 0, 0],
        [1.21875, -5.0625, -1.96875, 0],
        [4.03125, -15.1875, -4.03125, 6.0],
    ],
    c=[0, 4 / 9, 0, 1, 1],
    d=[1 / 3, -1 / 9, 1.0, 0, 0],
    gamma=1 / 3,
    H=[
        [1.78125, 6.75, 0.15625, -6.0, -1.0],
        [4.21875, -15.1875, -3.09375, 9.0, 0],
    ],
    order=3,
    b_error=[0, 0, 0, -1, 1],
)


# -- small dense linear algebra, unrolled -------------------------------------
_UNROLL_MAX = 8


def lu_factor(A):
    """LU with partial pivoting of a small square matrix, written out entry by
    entry so that under `vmap` every operation is elementwise over the batch.

    Returns `(lu, swaps)`: the packed factors (nested lists of scalars) and, per
    column, the compare-and-swap decisions that placed the pivot.
    """
    n = A.shape[0]
    M = [[A[i, j] for j in range(n)] for i in range(n)]
    swaps = []
    for k in range(n):
        col = []
        for i in range(k + 1, n):
            s = jnp.abs(M[i][k]) > jnp.abs(M[k][k])
            M[k], M[i] = (
                [jnp.where(s, a, b) for a, b in zip(M[i], M[k])],
                [jnp.where(s, b, a) for a, b in zip(M[i], M[k])],
            )
            col.append(s)
        swaps.append(col)
        inv = 1.0 / M[k][k]
        for i in range(k + 1, n):
            m = M[i][k] * inv
            M[i][k] = m
            for j in range(k + 1, n):
                M[i][j] = M[i][j] - m * M[k][j]
    return M, swaps


def lu_solve(factors, b):
    """Solve with the factors of `lu_factor`; `b` has shape `(n,)`."""
    M, swaps = factors
    n = len(M)
    x = [b[i] for i in range(n)]
    # The factors hold rows in their final order: permute first, then substitute.
    for k in range(n):
        for s, i in zip(swaps[k], range(k + 1, n)):
            x[k], x[i] = jnp.where(s, x[i], x[k]), jnp.where(s, x[k], x[i])
    for k in range(n):
        for i in range(k + 1, n):
            x[i] = x[i] - M[i][k] * x[k]
    for k in reversed(range(n)):
        acc = x[k]
        for j in range(k + 1, n):
            acc = acc - M[k][j] * x[j]
        x[k] = acc / M[k][k]
    return jnp.stack(x)


def _factor(W):
    if W.shape[0] <= _UNROLL_MAX:
        return lu_factor(W)
    return jax.scipy.linalg.lu_factor(W)


def _solve(factors, b):
    # The same static size test as `_factor` picks the matching solve.
    if b.shape[0] <= _UNROLL_MAX:
        return lu_solve(factors, b)
    return jax.scipy.linalg.lu_solve(factors, b)


def _wsum(w, K):
    """`w @ K` over the stages as a written-out sum of elementwise products: under
    `vmap`, vector arithmetic over the batch instead of many tiny matrix products, and
    one loop fusion. (`jnp.sum(w[:, None] * K, axis=0)` was handed by XLA's CPU backend
    to a library reduction costing 40-65 µs for 8 x 2 199 entries, most of a 1 000-node
    network's step, in a one-off `jax.profiler` trace.)"""
    out = w[0] * K[0]
    for j in range(1, K.shape[0]):
        out = out + w[j] * K[j]
    return out


# -- dense output -----------------------------------------------------------
class RosenbrockInterpolation(dfx.AbstractLocalInterpolation):
    r"""The Rodas continuous extension
    $y(t_0 + \theta h) = (1-\theta) y_0 + \theta\,(y_1 + (1-\theta)(K_1 + \theta(K_2 + \dots)))$."""

    t0: jnp.ndarray
    t1: jnp.ndarray
    y0: dict
    y1: dict
    k: tuple

    def _at(self, t):
        span = self.t1 - self.t0
        theta = jnp.where(span == 0, 0.0, (t - self.t0) / jnp.where(span == 0, 1.0, span))

        def leaf(y0, y1, *ks):
            acc = jnp.zeros_like(y0)
            for kk in reversed(ks):
                acc = kk + theta * acc
            return (1 - theta) * y0 + theta * (y1 + (1 - theta) * acc)

        return jax.tree.map(leaf, self.y0, self.y1, *self.k)

    def evaluate(self, t0, t1=None, left=True):
        del left
        if t1 is None:
            return self._at(t0)
        return jax.tree.map(lambda a, b: a - b, self._at(t1), self._at(t0))


class AbstractRosenbrock(dfx.AbstractAdaptiveSolver):
    """A stiffly accurate Rosenbrock method with an embedded error estimate.

    `passive`: keys of a dict state whose entries no rate depends on (quadratures);
    keys the state does not have are ignored. They are integrated with the same stages but kept out of the Jacobian. Marking
    a state passive that some rate does depend on loses the method's order.

    `sparsity`: a `JacobianSparsity` (`jacobian_sparsity`) for large sparse systems
    (networks): the Jacobian from `colours + 1` jvps instead of `n + 1` and `W`
    factorised once per step by a sparse LU (its `lu`: in XLA, or SciPy's SuperLU)
    instead of a dense one; `None` (default): dense.

    `unroll_stages`: trace the vector field once per stage instead of once in a
    loop over the stages (longer compilation; see BENCHMARKS.md for the run time).
    """

    passive: tuple[str, ...] = eqx.field(static=True, default=())
    sparsity: JacobianSparsity | None = eqx.field(static=True, default=None)
    unroll_stages: bool = eqx.field(static=True, default=False)
    tableau: ClassVar[RosenbrockTableau]
    term_structure: ClassVar = dfx.AbstractTerm
    interpolation_cls: ClassVar[Callable[..., RosenbrockInterpolation]] = (
        RosenbrockInterpolation
    )

    def order(self, terms):
        return self.tableau.order

    def error_order(self, terms):
        return self.tableau.order

    def init(self, terms, t0, t1, y0, args):
        return None

    def func(self, terms, t0, y0, args):
        return terms.vf(t0, y0, args)

    def _split(self, y):
        if not self.passive:
            return y, {}
        if not isinstance(y, dict):
            raise TypeError(f"passive states need a dict state, got {type(y).__name__}")
        stiff = {k: v for k, v in y.items() if k not in self.passive}
        return stiff, {k: v for k, v in y.items() if k in self.passive}

    def step(self, terms, t0, t1, y0, args, solver_state, made_jump):
        del solver_state, made_jump
        if isinstance(y0, Sens):
            return self._sens_step(terms, t0, t1, y0, args)
        return self._step(terms, t0, t1, y0, args)

    @trace_once
    def _sens_step(self, terms, t0, t1, z0, args):
        """A step of the state and its sensitivities (`ForwardSensitivity`; the tangent's
        leaves carry a leading axis, one entry per direction). The state's part is
        `_step`'s; the tangents' stages solve with the same factors of W, the augmented
        Jacobian's lower block M = d(J s + f_theta)/dy coming from the same jvps as J.
        The state and the tangents are kept in separate arrays, so that the state's part
        is computed once for all directions."""
        tab = self.tableau  # dense: simulate refuses a sparse solver (`refusal`)
        zero_step = (t1 - t0) == 0
        h = jnp.where(zero_step, 1.0, t1 - t0)
        s0_tree, p0_tree = self._split(z0.y)
        s0, unravel_s = ravel_pytree(s0_tree)
        p0, unravel_p = ravel_pytree(p0_tree)
        n_s = s0.shape[0]

        def tree(s, p):
            y = unravel_s(s)
            return {**y, **unravel_p(p)} if self.passive else y

        def flat(tr):
            fs, fp = self._split(tr)
            return ravel_pytree(fs)[0], ravel_pytree(fp)[0]

        def flat_t(tr):  # tangents: (directions, n)
            return jax.vmap(flat)(tr)

        def tree_t(a, b):
            return jax.vmap(tree)(a, b)

        a0, b0 = flat_t(z0.s)

        def rates(t, s, p, a, b):
            F = terms.vf(t, Sens(tree(s, p), tree_t(a, b)), args)
            return (*flat(F.y), *flat_t(F.s))

        hg = h * tab.gamma
        # f, the tangents' rates and their derivatives in t and in the stiff state at
        # (t0, y0): J, J_ps and the lower blocks M_s, M_p, from n_s + 1 jvps.
        (fs0, fp0, fa0, fb0), tan = jvps(lambda t, s: rates(t, s, p0, a0, b0), t0, s0,
                                         np.eye(n_s + 1))
        slopes = tuple(x[0] for x in tan)
        # (n_s, rows) -> (rows, n_s); the tangents' (n_s, P, rows) -> (P, rows, n_s)
        J, J_ps = (jnp.moveaxis(x[1:], 0, -1) for x in tan[:2])
        M_s, M_p = (jnp.moveaxis(x[1:], 0, -1) for x in tan[2:])
        factors = _factor(jnp.eye(n_s, dtype=s0.dtype) / hg - J)

        def matvec(A, x):  # A @ x over the last axes, written out (see `_wsum`)
            if n_s > _UNROLL_MAX:
                return jnp.einsum("...ij,...j->...i", A, x)
            out = x[..., 0, None] * A[..., :, 0]
            for j in range(1, A.shape[-1]):
                out = out + x[..., j, None] * A[..., :, j]
            return out

        def solve_t(r):
            return jax.vmap(lambda rr: _solve(factors, rr))(r)

        S = len(tab.c)
        a, C = jnp.asarray(tab.a, s0.dtype), jnp.asarray(tab.C, s0.dtype)
        c, d = jnp.asarray(tab.c, s0.dtype), jnp.asarray(tab.d, s0.dtype)
        parts = (s0, p0, a0, b0)

        def stage(i, f, K):
            r = [fx + (d[i] * h) * ft + _wsum(C[i], Kx) / h
                 for fx, ft, Kx in zip(f, slopes, K)]
            ks = _solve(factors, r[0])
            kp = hg * (r[1] + matvec(J_ps, ks))
            ka = solve_t(r[2] + matvec(M_s, ks))
            kb = hg * (r[3] + matvec(M_p, ks) + matvec(J_ps, ka))
            return tuple(Kx.at[i].set(k) for Kx, k in zip(K, (ks, kp, ka, kb)))

        def body(i, K):
            f = rates(t0 + c[i] * h, *(x0 + _wsum(a[i], Kx) for x0, Kx in zip(parts, K)))
            return stage(i, f, K)

        K = tuple(jnp.zeros((S,) + x.shape, s0.dtype) for x in parts)
        K = stage(0, (fs0, fp0, fa0, fb0), K)
        K = jax.lax.fori_loop(1, S, body, K)

        def combine(weights, base=None):
            w = jnp.asarray(weights, s0.dtype)
            out = [_wsum(w, Kx) for Kx in K]
            return out if base is None else [x0 + o for x0, o in zip(base, out)]

        def sens(x):
            return Sens(tree(x[0], x[1]), tree_t(x[2], x[3]))

        new = [jnp.where(zero_step, x0, x1) for x0, x1 in zip(parts, combine(tab.b, parts))]
        errs = [jnp.where(zero_step, 0.0, e) for e in combine(tab.b_error)]
        # Accepted or rejected on the state's part alone (so the steps are the state's).
        ok = jnp.all(jnp.isfinite(errs[0])) & jnp.all(jnp.isfinite(new[0])) & jnp.all(
            jnp.isfinite(new[1]))
        errs[0], errs[1] = jnp.where(ok, errs[0], jnp.inf), jnp.where(ok, errs[1], jnp.inf)
        z1 = sens(new)
        dense = dict(y0=z0, y1=z1, k=tuple(sens(combine(row)) for row in tab.H))
        return z1, sens(errs), dense, None, dfx.RESULTS.successful

    @trace_once  # diffrax traces a step several times per solve
    def _step(self, terms, t0, t1, y0, args):
        tab = self.tableau
        # Under vmap, samples that have finished take steps of length zero (then
        # discarded). 1/h must stay finite there, or reverse mode multiplies the
        # zero cotangent of the discarded step by inf and returns NaN gradients.
        zero_step = (t1 - t0) == 0
        h = jnp.where(zero_step, 1.0, t1 - t0)
        s0_tree, p0_tree = self._split(y0)
        s0, unravel_s = ravel_pytree(s0_tree)
        p0, unravel_p = ravel_pytree(p0_tree)
        n_s, n_p = s0.shape[0], p0.shape[0]

        def rates(t, s, p):
            y = unravel_s(s)
            if self.passive:
                y = {**y, **unravel_p(p)}
            f = terms.vf(t, y, args)
            fs, fp = self._split(f)
            return ravel_pytree(fs)[0], ravel_pytree(fp)[0]

        hg = h * tab.gamma
        if self.sparsity is None:
            # f, df/dt and df/ds at (t0, y0): one forward pass with n_s + 1 tangents.
            f0, tangents = jvps(lambda t, s: jnp.concatenate(rates(t, s, p0)), t0, s0,
                                np.eye(n_s + 1))
            jac = tangents.T
            f_t = jac[:, 0]
            J_ps = jac[n_s:, 1:]
            factors = _factor(jnp.eye(n_s, dtype=s0.dtype) / hg - jac[:n_s, 1:])

            def solve(r, check=False):  # a dense LU pivots: nothing to check
                return _solve(factors, r)

            def passive_rate(ks):
                # J_ps @ ks written out over the stiff states (see `_wsum`): as a
                # reduction, XLA's CPU backend gave it to a library kernel that took a
                # quarter of a batched step (`benchmarks/step_profile.py --chunk 2048`).
                return _wsum(ks, J_ps.T) if n_s <= _UNROLL_MAX else J_ps @ ks
        else:
            sp = self.sparsity
            if (sp.n_stiff, sp.n_passive) != (n_s, n_p):
                raise ValueError(
                    f"{type(self).__name__}: the sparsity pattern is for {sp.n_stiff} stiff "
                    f"and {sp.n_passive} passive states, the state has {n_s} and {n_p}")
            f0, f_t, entries = compressed_jacobian(
                lambda t, s: jnp.concatenate(rates(t, s, p0)), sp, t0, s0)
            se, pe = sp.stiff_entries, sp.passive_entries
            on_diagonal = jnp.asarray(sp.rows[se] == sp.cols[se])
            w_data = jnp.where(on_diagonal, 1.0 / hg, 0.0) - entries[se]
            w_factors = sparse_factor(sp, w_data)  # once per step, for every stage

            def solve(r, check=False):
                x = sparse_solve(sp, w_data, r, w_factors)
                # LU without pivoting: a small pivot gives a finite but inaccurate solve,
                # which the error estimate (from the same solves) would not see. The
                # first stage's solve is checked (the factors are the same for all).
                return accurate_or_nan(sp, w_data, r, x) if check and sp.lu == "xla" else x

            def passive_rate(ks):
                return sparse_matvec(sp.rows[pe] - n_s, sp.cols[pe], entries[pe], ks, n_p)

        S = len(tab.c)
        a, C = jnp.asarray(tab.a, s0.dtype), jnp.asarray(tab.C, s0.dtype)
        c, d = jnp.asarray(tab.c, s0.dtype), jnp.asarray(tab.d, s0.dtype)

        def stage(i, fs, fp, Ks, Kp, check=False):
            rs = fs + (d[i] * h) * f_t[:n_s] + _wsum(C[i], Ks) / h
            rp = fp + (d[i] * h) * f_t[n_s:] + _wsum(C[i], Kp) / h
            ks = solve(rs, check)
            kp = hg * (rp + passive_rate(ks))
            return Ks.at[i].set(ks), Kp.at[i].set(kp)

        def body(i, carry):
            Ks, Kp = carry
            fs, fp = rates(t0 + c[i] * h, s0 + _wsum(a[i], Ks), p0 + _wsum(a[i], Kp))
            return stage(i, fs, fp, Ks, Kp)

        if self.unroll_stages:
            # Stages as a list of arrays with the tableau's weights as constants: no
            # stage array to write into and slice out of, and zero weights skipped.
            def lsum(w, K, like):
                terms = [float(wj) * kj for wj, kj in zip(w, K) if wj != 0]
                out = terms[0] if terms else jnp.zeros_like(like)
                for term in terms[1:]:
                    out = out + term
                return out

            Ks, Kp = [], []
            for i in range(S):
                if i == 0 or (tab.c[i] == 0 and not np.any(tab.a[i])):
                    fs, fp = f0[:n_s], f0[n_s:]  # at (t0, y0) again
                elif tab.c[i] == tab.c[i - 1] and np.array_equal(tab.a[i], tab.a[i - 1]):
                    pass  # at the previous stage's point again: its rates
                else:
                    fs, fp = rates(t0 + float(tab.c[i]) * h, s0 + lsum(tab.a[i], Ks, s0),
                                   p0 + lsum(tab.a[i], Kp, p0))
                rs = fs + (float(tab.d[i]) * h) * f_t[:n_s] + lsum(tab.C[i], Ks, s0) / h
                rp = fp + (float(tab.d[i]) * h) * f_t[n_s:] + lsum(tab.C[i], Kp, p0) / h
                ks = solve(rs, i == 0)
                Ks.append(ks)
                Kp.append(hg * (rp + passive_rate(ks)))

            def combine(weights, base=None):
                s, p = lsum(weights, Ks, s0), lsum(weights, Kp, p0)
                return (s, p) if base is None else (base[0] + s, base[1] + p)
        else:
            Ks = jnp.zeros((S, n_s), s0.dtype)
            Kp = jnp.zeros((S, n_p), s0.dtype)
            Ks, Kp = stage(0, f0[:n_s], f0[n_s:], Ks, Kp, check=True)
            # One trace of the vector field for all stages: compile time drops ~S-fold.
            Ks, Kp = jax.lax.fori_loop(1, S, body, (Ks, Kp))

            def combine(weights, base=None):
                w = jnp.asarray(weights, s0.dtype)
                s, p = _wsum(w, Ks), _wsum(w, Kp)
                return (s, p) if base is None else (base[0] + s, base[1] + p)

        def tree(s, p):
            y = unravel_s(s)
            return {**y, **unravel_p(p)} if self.passive else y

        s1, p1 = combine(tab.b, (s0, p0))
        s1, p1 = jnp.where(zero_step, s0, s1), jnp.where(zero_step, p0, p1)
        y1 = tree(s1, p1)
        err_s, err_p = combine(tab.b_error)
        err_s, err_p = jnp.where(zero_step, 0.0, err_s), jnp.where(zero_step, 0.0, err_p)
        ok = jnp.all(jnp.isfinite(err_s)) & jnp.all(jnp.isfinite(s1)) & jnp.all(jnp.isfinite(p1))
        # A non-finite step is rejected and shrunk, not propagated as NaN step sizes.
        err_s = jnp.where(ok, err_s, jnp.inf)
        y_error = tree(err_s, jnp.where(ok, err_p, jnp.inf))
        dense = dict(y0=y0, y1=y1, k=tuple(tree(*combine(row)) for row in tab.H))
        return y1, y_error, dense, None, dfx.RESULTS.successful


class Rodas3P(AbstractRosenbrock):
    """Rodas3P: 5 stages, order 3(2), stiffly accurate, with a third-order dense output
    (Steinebach 2024). Two new evaluations of the vector field per step (its stages
    reuse the start point's and each other's), so its steps are the cheapest here; it is
    meant for loose tolerances, but on the benchmark scenario it takes so many more
    steps that Rodas5 is faster at every accuracy measured (BENCHMARKS.md). Its stages
    are unrolled by default (the loop over stages cannot skip the repeated evaluations)."""

    tableau: ClassVar[RosenbrockTableau] = _RODAS3P
    unroll_stages: bool = eqx.field(static=True, default=True)


class Rodas4(AbstractRosenbrock):
    """Rodas4: 6 stages, order 4(3), L-stable, stiffly accurate (Hairer & Wanner)."""

    tableau: ClassVar[RosenbrockTableau] = _RODAS4


class Rodas5(AbstractRosenbrock):
    """Rodas5: 8 stages, order 5(4), L-stable, stiffly accurate (Di Marzo 1993)."""

    tableau: ClassVar[RosenbrockTableau] = _RODAS5
