"""Forward against reverse mode for the tuning gradient, as the parameters grow.

    python benchmarks/tuning_gradient_mode.py [--n 64] [--repeats 3]
        [--out benchmarks/results/tuning_gradient_mode.json]

The RLC constant-load FBLC preset of `energyjax tune` (its training profiles, seed 0, the
rated limits smoothed as in tuning), one device. The tuned parameters grow from the two
gains to the gains and the plant's R, L and C (`make_problem(params=...)`); every sample
depends on every parameter. For each set and each `TuningProblem.gradient` mode: the
first call (compile and run) and the median wall time of `tuning.batch_value_and_grad`
over the batch, against the value alone (`tuning.batch_cost`), and the largest relative
difference between the two modes' gradients. Forward mode carries one tangent per
parameter through each solve; reverse mode runs the solve, then a backward pass through
its checkpoints (`diffrax.RecursiveCheckpointAdjoint`).
"""

import argparse
import dataclasses
import json
import os
import platform
import sys
import time

import jax
import numpy as np

from energyjax import tuning as tn
from energyjax.io import dumps
from energyjax.experiments.configs import TuneConfig
from energyjax.experiments.tune import build

SETS = (("K1", "K2"), ("K1", "K2", "plant.C"), ("K1", "K2", "plant.R", "plant.L", "plant.C"))


def timed(fn, repeats):
    start = time.perf_counter()
    out = jax.block_until_ready(fn())
    first = time.perf_counter() - start
    ts = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn())
        ts.append(time.perf_counter() - start)
    return out, first, float(np.median(ts))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=64)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default="benchmarks/results/tuning_gradient_mode.json")
    args = ap.parse_args()
    cfg = TuneConfig(ideal=True, experiment="rlc-constant", controller="fblc", n_train=args.n, n_val=2)
    _, base, train, _ = build(cfg)
    base = dataclasses.replace(base, devices=None)
    rows = []
    for names in SETS:
        problem = dataclasses.replace(base, gain_map=tn.GainMap(names))
        theta = problem.gain_map.to_theta(problem.gains())
        value, v_first, v_wall = timed(lambda: tn.batch_cost(problem, theta, train),
                                       args.repeats)
        grads = {}
        for mode in ("forward", "reverse"):
            p = dataclasses.replace(problem, gradient=mode)
            out, first, wall = timed(lambda: tn.batch_value_and_grad(p, theta, train),
                                     args.repeats)
            grads[mode] = np.asarray(out.grad)
            row = dict(params=list(names), n_params=len(names), mode=mode, first_call_s=first,
                       wall_s=wall, value_wall_s=v_wall, ratio_to_value=wall / v_wall,
                       cost=float(out.cost), value_cost=float(value.cost),
                       failed=int(out.n_failed))
            rows.append(row)
            print(f"{len(names)} params, {mode}: first call {first:.1f} s, {wall:.3f} s "
                  f"({wall / v_wall:.2f}x the value, {v_wall:.3f} s)", flush=True)
        diff = float(np.max(np.abs(grads["reverse"] - grads["forward"])
                            / np.maximum(np.abs(grads["forward"]), 1e-300)))
        for row in rows[-2:]:
            row["max_rel_grad_difference"] = diff
        print(f"  gradients agree to {diff:.1e} (relative)", flush=True)
    meta = dict(machine=platform.platform(), cpus=os.cpu_count(), n=args.n,
                repeats=args.repeats, jax=jax.__version__,
                command="python " + " ".join(sys.argv))
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    with open(args.out, "w") as f:
        f.write(dumps(dict(meta=meta, rows=rows)))
    lines = ["| parameters | mode | value+grad [s] | × value | first call [s] | "
             "modes agree to |", "|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['n_params']} ({', '.join(r['params'])}) | {r['mode']} | "
                     f"{r['wall_s']:.3f} | {r['ratio_to_value']:.2f} | {r['first_call_s']:.0f} | "
                     f"{r['max_rel_grad_difference']:.0e} |")
    table = "\n".join(lines) + "\n"
    with open(os.path.splitext(args.out)[0] + ".md", "w") as f:
        f.write(table)
    print(table)
    print(json.dumps(meta))


if __name__ == "__main__":
    main()
