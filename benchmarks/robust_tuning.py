"""Gains tuned on the model alone against gains tuned over a spread of plants, both judged
on plants held out from tuning.

    python benchmarks/robust_tuning.py                       # ±10 %, 32 training profiles
    python benchmarks/robust_tuning.py --spread 0.1 --n-train 32 --n-test 128 --steps 30

The problem is `energyjax tune`'s default (`rlc-constant`, FBLC from the paper's gains,
the rated limits as a smooth saturation), with `--n-train` training and as many
validation profiles. Three tunings, the first two from the same start:

- `nominal`: every profile on the model (the mean cost, as `energyjax tune` does);
- `robust`: every training and validation profile on its own plant drawn around the
  model (`tuning.plant_spread`, uniform ±`--spread` on R, L and C), the controller
  designed on the model, the cost `CVaR(--alpha)` over the samples;
- `robust-from-nominal`: the robust cost, started at the nominal tuning's optimum.

Each tuned gain pair (and the paper's) is then evaluated on `--n-test` new profiles on
new plants (other seeds): the mean cost, the CVaR, the worst cost and how many samples
failed, under the exact limits and under the smooth ones that tuning used.
"""

import argparse
import dataclasses
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from energyjax import tuning as tn
from energyjax.experiments.configs import TuneConfig
from energyjax.experiments.tune import build
from energyjax.io import provenance, write_json


def evaluate(problem, gains, test, alpha):
    theta = problem.gain_map.to_theta(jnp.asarray(gains, float))
    mean = tn.batch_cost(problem, theta, test)
    costs = np.asarray(mean.costs)[~np.asarray(mean.failed)]
    tail = tn.batch_cost(dataclasses.replace(problem, risk=tn.CVaR(alpha)), theta, test)
    return {"mean_cost": float(mean.cost), "cvar_cost": float(tail.cost),
            "worst_cost": float(costs.max()) if costs.size else float("inf"),
            "failed": int(mean.n_failed), "terms": {k: float(v) for k, v in mean.terms.items()}}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--spread", type=float, default=0.1)
    ap.add_argument("--alpha", type=float, default=0.9)
    ap.add_argument("--n-train", type=int, default=32)
    ap.add_argument("--n-test", type=int, default=128)
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--out", default="benchmarks/results/robust_tuning.json")
    args = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", True)

    spec, problem, train, val = build(TuneConfig(ideal=True, n_train=args.n_train, n_val=args.n_train))
    plant = problem.plant
    n = args.n_train
    robust = dataclasses.replace(problem, risk=tn.CVaR(args.alpha))
    train_p = train.with_plants(tn.plant_spread(plant, n, args.spread, seed=10))
    val_p = val.with_plants(tn.plant_spread(plant, n, args.spread, seed=11))
    test = tn.sample_profiles(plant, spec.family, spec.initial, args.n_test, seed=12)
    test = test.with_plants(tn.plant_spread(plant, args.n_test, args.spread, seed=13))
    options = tn.TuneOptions(max_steps=args.steps)

    runs = {}
    for name, prob, tr, va in (("nominal", problem, train, val), ("robust", robust, train_p, val_p),
                               ("robust-from-nominal", robust, train_p, val_p)):
        if name == "robust-from-nominal":  # the robust cost, started at the nominal optimum
            prob = prob.with_gains(jnp.asarray(runs["nominal"]["gains"], float))
        start = time.perf_counter()
        res = tn.tune(prob, tr, va, options=options)
        runs[name] = {"gains": [float(g) for g in res.gains], "stop_reason": res.stop_reason,
                      "iterations": res.steps, "wall_s": time.perf_counter() - start}
        print(name, runs[name], flush=True)
    rows = []
    gains = {"paper": [float(g) for g in problem.gains()]}
    gains.update({k: v["gains"] for k, v in runs.items()})
    for name, g in gains.items():
        for limits in ("smooth (as tuned)", "exact"):
            prob = problem if limits.startswith("smooth") else dataclasses.replace(
                problem, limits=problem.limits.exact())
            row = {"gains_from": name, "gains": g, "limits": limits,
                   **evaluate(prob, g, test, args.alpha)}
            rows.append(row)
            print(row, flush=True)
    meta = dict(provenance(), command="python " + " ".join(sys.argv), spread=args.spread,
                alpha=args.alpha, n_train=n, n_test=args.n_test, steps=args.steps,
                gain_names=list(problem.gain_names))
    write_json(args.out, {"meta": meta, "runs": runs, "rows": rows})
    print("\n| gains | limits | K | mean cost | CVaR | worst | failed |\n|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['gains_from']} | {r['limits']} | {', '.join(f'{g:.4g}' for g in r['gains'])} "
              f"| {r['mean_cost']:.4g} | {r['cvar_cost']:.4g} | {r['worst_cost']:.4g} "
              f"| {r['failed']} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
