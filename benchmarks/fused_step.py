"""A design measurement for a step of few kernels: the benchmark scenario's closed loop
(RLC under FBLC) integrated by a Rodas5 written for one trajectory in scalars, with its
own while loop, then `vmap`ped, against energyjax's `simulate` (diffrax's loop around
`ej.Rodas5`) on the same chunk, in one process.

    python benchmarks/fused_step.py [--chunks 128,512,2048] [--rtol 1e-6] [--atol 1e-8]
        [--variants energyjax,energyjax-state,fused-quadratures,fused-state]
        [--out benchmarks/results/fused_step.json]

The prototype (`solve_one`, not part of the library) is the step the performance issue
describes: the state a tuple of scalars (under `vmap`, a structure of arrays over the
batch), the Jacobian from one jvp per state, the 3 x 3 factorisation and its solves
written out, the stages kept as values (no stage array), the PI step-size control of
`ej.default_stepsize_controller` (pcoeff 0.2, icoeff 0.4, safety 0.9, factors 0.2-10,
the RMS norm). It computes either the three states alone (`state`) or, as `simulate`
does, the seven cost quadratures too as passive states under the same error control
(`quadratures`); it saves the final state only, so `simulate` runs with `n_save=2`,
with its quadratures (`energyjax`) and without (`energyjax-state`,
`simulate(..., quadratures=False)`).

Reported per chunk and variant: trace and XLA compile [s], wall (best of 3), steps (the
chunk runs to its slowest sample: max, and the mean), µs per step per trajectory (wall /
(max steps x chunk)), XLA kernels per step (a `jax.profiler` trace, as
`step_profile.py`), and the largest difference of the final capacitor voltage from
`simulate`'s at rtol 1e-10 (the same accuracy check for each).
"""

import argparse
import collections
import json
import time

import jax
import jax.numpy as jnp
import numpy as np
import scenario as sc
from network_scaling import trace_kernels

import energyjax as ej
from energyjax.io import provenance, write_json

# Rodas5 (Di Marzo 1993) as energyjax's `Rodas5` holds it
TAB = ej.Rodas5.tableau
PCOEFF, ICOEFF = 0.2, 0.4  # ej.default_stepsize_controller's


def lu_factor(M):
    """LU with partial pivoting of a small matrix given as nested lists of scalars."""
    n = len(M)
    M = [list(r) for r in M]
    swaps = []
    for k in range(n):
        col = []
        for i in range(k + 1, n):
            s = jnp.abs(M[i][k]) > jnp.abs(M[k][k])
            M[k], M[i] = ([jnp.where(s, a, b) for a, b in zip(M[i], M[k])],
                          [jnp.where(s, b, a) for a, b in zip(M[i], M[k])])
            col.append(s)
        swaps.append(col)
        inv = 1.0 / M[k][k]
        for i in range(k + 1, n):
            m = M[i][k] * inv
            M[i][k] = m
            for j in range(k + 1, n):
                M[i][j] = M[i][j] - m * M[k][j]
    return M, swaps


def lu_solve(fac, b):
    M, swaps = fac
    n = len(M)
    x = list(b)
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
        x[k] = acc / M[k][k]  # a divide: XLA keeps it a fusion's boundary (see below)
    return x


def lsum(w, K, m):
    """sum_j w_j K_j[m] over the non-zero weights (Python floats: constants)."""
    terms = [float(wj) * K[j][m] for j, wj in enumerate(w) if wj != 0]
    out = terms[0] if terms else 0.0
    for t in terms[1:]:
        out = out + t
    return out


def solve_one(f, n_s, t1, y0, rtol, atol, h0, max_steps=100_000):
    """Rodas5 from 0 to `t1` for one trajectory. `f(t, y)` maps a tuple of scalars (the
    `n_s` stiff states, then the passive ones) to their rates. Returns the final state
    and the steps taken."""
    n = len(y0)
    S = len(TAB.c)
    order = float(TAB.order)
    c1, c2 = (ICOEFF + PCOEFF) / order, -PCOEFF / order

    def step(t, h, y):
        f0, ft = jax.jvp(lambda tt: f(tt, y), (t,), (jnp.ones_like(t),))
        cols = []  # d f / d y_j for the stiff states, one jvp each
        for j in range(n_s):
            e = tuple(jnp.ones_like(v) if k == j else jnp.zeros_like(v)
                      for k, v in enumerate(y))
            cols.append(jax.jvp(lambda *yy: f(t, yy), y, e)[1])
        hg = h * TAB.gamma
        W = [[(1.0 / hg if i == j else 0.0) - cols[j][i] for j in range(n_s)]
             for i in range(n_s)]
        fac = lu_factor(W)
        K = []
        for i in range(S):
            if i == 0:
                fi = f0
            elif not (TAB.c[i] == TAB.c[i - 1] and np.array_equal(TAB.a[i], TAB.a[i - 1])):
                fi = f(t + float(TAB.c[i]) * h,
                       tuple(y[m] + lsum(TAB.a[i], K, m) for m in range(n)))
            r = [fi[m] + float(TAB.d[i]) * h * ft[m] + lsum(TAB.C[i], K, m) / h
                 for m in range(n)]
            ks = lu_solve(fac, r[:n_s])
            # passive states: k_p = h gamma (r_p + J_ps k_s)
            kp = [hg * (r[m] + sum(cols[j][m] * ks[j] for j in range(n_s)))
                  for m in range(n_s, n)]
            K.append(tuple(ks) + tuple(kp))
        y1 = tuple(y[m] + lsum(TAB.b, K, m) for m in range(n))
        err = tuple(lsum(TAB.b_error, K, m) for m in range(n))
        return y1, err

    def cond(c):
        t, h, y, prev, steps = c
        return (t < t1) & (steps < max_steps)

    def body(c):
        t, h, y, prev, steps = c
        h = jnp.minimum(h, t1 - t)
        y1, err = step(t, h, y)
        scaled = [e / (atol + rtol * jnp.maximum(jnp.abs(a), jnp.abs(b)))
                  for e, a, b in zip(err, y, y1)]
        norm = jnp.sqrt(sum(s * s for s in scaled) / n)
        norm = jnp.where(jnp.isfinite(norm), norm, jnp.inf)
        keep = norm < 1
        inv = 1.0 / norm
        factor = jnp.clip(0.9 * inv**c1 * prev**c2, jnp.where(keep, 1.0, 0.2),
                          jnp.where(keep, 10.0, 0.9))
        inv = jnp.where((inv == 0) | jnp.isinf(inv), 1.0, inv)
        return (jnp.where(keep, t + h, t), h * factor,
                tuple(jnp.where(keep, a, b) for a, b in zip(y1, y)),
                jnp.where(keep, inv, prev), steps + 1)

    init = (jnp.asarray(0.0), jnp.asarray(h0, float), tuple(jnp.asarray(v, float) for v in y0),
            jnp.asarray(1.0), jnp.asarray(0))
    _, _, y, _, steps = jax.lax.while_loop(cond, body, init)
    return y, steps


def scalar_loop(prof, quadratures):
    """The scenario's closed loop as `f(t, y)` on a tuple of scalars."""
    loop = ej.ClosedLoop(ej.InverterRLC(sc.R, sc.L, sc.C), sc.load(prof),
                         ej.FeedbackLinearization(sc.K1, sc.K2), ej.ConstantLoad(0.0),
                         jnp.asarray(sc.V_REF), jnp.asarray(0.0))
    nq = len(loop.quadrature_names)

    def f(t, y):
        q = jnp.stack(y[3:]) if quadratures else jnp.zeros(nq)
        out = loop.vector_field(t, {"x": jnp.stack(y[:2]), "c": jnp.stack(y[2:3]), "q": q},
                                None)
        rates = (out["x"][0], out["x"][1], out["c"][0])
        return rates + (tuple(out["q"][k] for k in range(nq)) if quadratures else ())

    return f, 3 + (nq if quadratures else 0)


def fused(quadratures, rtol, atol):
    def one(prof):
        f, n = scalar_loop(prof, quadratures)
        y0 = (prof[0] / 79.0, 79.0, 79.0) + (0.0,) * (n - 3)
        y, steps = solve_one(f, 3, sc.T1, y0, rtol, atol, 1e-6)
        return y[1], steps

    return jax.jit(jax.vmap(one))


def energyjax(rtol, atol, quadratures=True):
    def one(prof):
        sol = ej.simulate(
            ej.InverterRLC(sc.R, sc.L, sc.C), sc.load(prof),
            ej.FeedbackLinearization(sc.K1, sc.K2), jnp.stack([prof[0] / 79.0, 79.0]),
            sc.T1, y_ref=sc.V_REF, u0=79.0, n_save=2, interactions=False,
            quadratures=quadratures,
            stepsize_controller=ej.default_stepsize_controller(rtol, atol))
        return sol.y[-1], sol.num_steps

    return jax.jit(jax.vmap(one))


def measure(fn, profs, reference):
    start = time.perf_counter()
    lowered = fn.trace(profs).lower()
    trace_s = time.perf_counter() - start
    compiled = lowered.compile()
    compile_s = time.perf_counter() - start - trace_s
    v, steps = jax.block_until_ready(compiled(profs))
    wall = np.inf
    for _ in range(3):
        start = time.perf_counter()
        jax.block_until_ready(compiled(profs))
        wall = min(wall, time.perf_counter() - start)
    n_steps = int(np.max(steps))
    ks = trace_kernels(compiled, profs)
    count = collections.Counter(e["name"] for e in ks)
    leaves = sum(v for k, v in count.items()
                 if not k.startswith(("while", "conditional", "call", "ThreadpoolListener")))
    return dict(trace_s=trace_s, compile_s=compile_s, wall_s=wall, steps_max=n_steps,
                steps_mean=float(np.mean(steps)),
                us_per_step_per_trajectory=1e6 * wall / (n_steps * len(profs)),
                kernels_per_step=leaves / n_steps,
                final_v_error=float(np.max(np.abs(np.asarray(v) - reference))))


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--chunks", default="128,512,2048")
    ap.add_argument("--rtol", type=float, default=sc.RTOL)
    ap.add_argument("--atol", type=float, default=sc.ATOL)
    ap.add_argument("--seed", type=int, default=2026)
    ap.add_argument("--variants", default="energyjax,energyjax-state,fused-quadratures,fused-state",
                    help="which of the four to run (default all)")
    ap.add_argument("--out", default="benchmarks/results/fused_step.json")
    args = ap.parse_args()
    jax.config.update("jax_enable_x64", True)
    rows = []
    variants = {"energyjax": lambda: energyjax(args.rtol, args.atol),
                "energyjax-state": lambda: energyjax(args.rtol, args.atol, False),
                "fused-quadratures": lambda: fused(True, args.rtol, args.atol),
                "fused-state": lambda: fused(False, args.rtol, args.atol)}
    if unknown := set(args.variants.split(",")) - set(variants):
        ap.error(f"--variants: unknown {', '.join(sorted(unknown))}; expected some of "
                 f"{', '.join(variants)}")
    for chunk in (int(c) for c in args.chunks.split(",")):
        profs = jnp.asarray(sc.profiles(chunk, seed=args.seed))
        reference = np.asarray(energyjax(1e-10, 1e-12)(profs)[0])
        for name in args.variants.split(","):
            make = variants[name]
            row = dict(chunk=chunk, variant=name, **measure(make(), profs, reference))
            rows.append(row)
            print(json.dumps(row), flush=True)
    write_json(args.out, dict(meta=dict(provenance(), **vars(args),
                                        command="python benchmarks/fused_step.py"),
                              rows=rows), indent=1)


if __name__ == "__main__":
    main()
