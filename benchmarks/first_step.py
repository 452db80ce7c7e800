"""The first step: `simulate`'s fixed `dt0` against diffrax's selection (`dt0=None`), by
steps taken at each tolerance, on held-out profiles of the benchmark scenario.

    python benchmarks/first_step.py [--n 512] [--seed 2026] [--tols 1e-2,1e-4,1e-6,1e-8]
        [--dt0 1e-6,1e-4,none] [--out benchmarks/results/first_step.json]

Steps (accepted and rejected) are counted, not timed, so the machine's load does not
move them. For each `dt0` (`none`: diffrax's selection from the vector field at t0, two
evaluations of the closed loop; `simulate`'s default is 1e-6 s) and rtol (atol = rtol/100,
the default PI step-size control): the mean steps over the profiles, the chunk-of-128
mean of each chunk's largest count, the statuses, and the max |v1| difference to the
`dt0 = 1e-6` solve (how far the first step moves the result).
"""

import argparse
import json
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np
import scenario as sc

import energyjax as ej
from energyjax.io import dumps, provenance


def batch(dt0):
    def one(prof, rtol, atol):
        sol = ej.simulate(
            ej.InverterRLC(sc.R, sc.L, sc.C), sc.load(prof), ej.FeedbackLinearization(sc.K1, sc.K2),
            jnp.stack([prof[0] / 79.0, 79.0]), sc.T1,
            quadratures=True, y_ref=sc.V_REF, u0=79.0, n_save=sc.N_SAVE,
            interactions=False, stepsize_controller=ej.default_stepsize_controller(rtol, atol),
            dt0=dt0)
        return sol.y, sol.num_steps, sol.status

    return jax.jit(lambda p, rtol, atol: ej.chunked_vmap(lambda q: one(q, rtol, atol), 128)(p))


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=512)
    ap.add_argument("--seed", type=int, default=2026)
    ap.add_argument("--tols", default="1e-2,1e-4,1e-6,1e-8")
    ap.add_argument("--dt0", default="1e-6,1e-4,none")
    ap.add_argument("--out", default="benchmarks/results/first_step.json")
    args = ap.parse_args()
    jax.config.update("jax_enable_x64", True)
    profs = jnp.asarray(sc.profiles(args.n, seed=args.seed))
    tols = [float(t) for t in args.tols.split(",")]
    rows, base = [], {}
    for name in args.dt0.split(","):
        fn = batch(None if name == "none" else float(name))
        for tol in tols:
            y, steps, status = (np.asarray(a) for a in fn(profs, tol, tol / 100))
            if name == args.dt0.split(",")[0]:
                base[tol] = y
            pad = -len(steps) % 128
            chunks = np.concatenate([steps, np.repeat(steps[:1], pad)]).reshape(-1, 128)
            row = dict(dt0=name, rtol=tol, mean_steps=float(steps.mean()),
                       chunk_max_mean=float(chunks.max(1).mean()),
                       ok=int(np.sum(status == 0)),
                       max_abs_dv_against_first_V=float(np.nanmax(np.abs(y - base[tol]))))
            rows.append(row)
            print(json.dumps(row), flush=True)
    meta = dict(provenance(), command="python " + " ".join(sys.argv), n=args.n, seed=args.seed)
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        f.write(dumps(dict(meta=meta, rows=rows)))
    print("\n| dt0 | rtol | mean steps | mean of chunk maxima | ok | max |Δv| [V] |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['dt0']} | {r['rtol']:g} | {r['mean_steps']:.1f} | {r['chunk_max_mean']:.1f} "
              f"| {r['ok']} | {r['max_abs_dv_against_first_V']:.1e} |")


if __name__ == "__main__":
    main()
