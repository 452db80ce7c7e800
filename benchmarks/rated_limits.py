"""Do the rated limits bind? Peak input, input rate and states over a preset's
validation profiles, without limits, at several gains.

    python benchmarks/rated_limits.py [--out benchmarks/results/rated_limits.json]

For the RLC presets (`rlc-constant`, `rlc-timevarying`, FBLC) and the generator
(FBLC): the 64 validation profiles of `energyjax tune` (seed 0), simulated without
limits at the paper's gains, at the gains the published tuning report found, and at
the optimum of the training cost that every converged method found (K1 on its upper
bound 1e4, K2 ≈ 3 249, `benchmarks/tuning_baselines.py`). Printed: the range of the
applied input, the largest |u̇|, the largest inductor current (RLC), against the
plant's `rated_limits()` (RLC: 0..160 V, 25 A; generator: valve 0..4.84 cm).
"""

import argparse
import json
import os

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import energyjax as ej
from energyjax.io import dumps
from energyjax.experiments.configs import TuneConfig
from energyjax.experiments.tune import build

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")


@eqx.filter_jit
def peaks(problem, controller, profiles, ts):
    def one(p):
        sol = problem.simulate(controller, p, ts=ts)
        return dict(u_min=jnp.min(sol.u), u_max=jnp.max(sol.u),
                    u_dot=jnp.max(jnp.abs(sol.u_dot)), x0=jnp.max(jnp.abs(sol.x[:, 0])),
                    ok=sol.status == ej.Status.OK)
    return ej.chunked_vmap(one, problem.chunk_size)(profiles)


def published(experiment):
    path = os.path.join(ROOT, "docs", "results", "tuning", f"{experiment}-fblc", "gains.json")
    with open(path) as f:
        return tuple(json.load(f)["tuned_gains"].values())


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    rows = []
    print("| study | gains (K1, K2) | ok | u range | max abs(u_dot) | max abs(x0) | rated |")
    print("|---|---|---|---|---|---|---|")
    for experiment in ("rlc-constant", "rlc-timevarying", "generator"):
        _, problem, _, val = build(TuneConfig(ideal=True, experiment=experiment, n_train=2, n_val=64,
                                              limits=False))  # the free loop
        rated = problem.plant.rated_limits()
        ts = jnp.linspace(0.0, problem.horizon, 20001)
        gains = {"paper": (10.0, 10.0), "published tuned": published(experiment)}
        if experiment.startswith("rlc"):
            gains["bound optimum"] = (1e4, 3249.0)
        for label, (k1, k2) in gains.items():
            out = jax.tree.map(np.asarray, peaks(problem, ej.FeedbackLinearization(k1, k2),
                                                 val, ts))
            ok = out["ok"]
            row = dict(study=experiment, gains=label, K1=k1, K2=k2, ok=int(ok.sum()),
                       n=len(ok), u_min=float(out["u_min"][ok].min()),
                       u_max=float(out["u_max"][ok].max()),
                       u_dot=float(out["u_dot"][ok].max()), x0=float(out["x0"][ok].max()),
                       rated_u=[float(rated.u_min), float(rated.u_max)],
                       rated_x0=None if rated.x_max is None else float(rated.x_max[0]))
            rows.append(row)
            name = problem.plant.state_names[0]
            print(f"| {experiment} | {label} ({k1:.4g}, {k2:.4g}) | {row['ok']}/{row['n']} | "
                  f"{row['u_min']:.3g} .. {row['u_max']:.3g} | {row['u_dot']:.3g} | "
                  f"{name} {row['x0']:.3g} | u {row['rated_u'][0]:.3g} .. "
                  f"{row['rated_u'][1]:.3g}"
                  + ("" if row["rated_x0"] is None else f", {name} {row['rated_x0']:.3g}")
                  + " |", flush=True)
    if args.out:
        with open(args.out, "w") as f:
            f.write(dumps(dict(rows=rows), indent=1))


if __name__ == "__main__":
    main()
