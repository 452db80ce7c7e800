"""How each method's cost grows with the number of parameters.

    python benchmarks/tuning_scaling.py [--bands 1,2,5,10,20] [--budget 4000]
        [--out benchmarks/results/tuning_scaling]

`tuning_baselines.py --schedule G` for each G: the RLC constant-load FBLC preset with its
gains scheduled over G load bands (2G parameters, 64 training profiles, seed 0, the rated
limits), minimised by SciPy L-BFGS-B with energyjax's forward-mode gradient (two tangents
per sample: a sample depends on its own band's gains only), CMA-ES (`cma`, σ0 = 1, seed 0)
and Nelder–Mead (only up to `--nm-max` parameters, default 20: it fails there), each within
`--budget` forward-equivalent evaluations. Writes `OUT.json` (every run's table, after each
G), `OUT.md` (evaluations to 1 % of the best cost found at each G, against the parameter
count) and `OUT.png`. A sweep that is killed resumes: the band counts already in
`OUT.json` (with the same budget and n) are not run again.
"""

import argparse
import json
import os

import tuning_baselines as tb


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--bands", default="1,2,5,10,20")
    ap.add_argument("--budget", type=int, default=4000)
    ap.add_argument("--n", type=int, default=64)
    ap.add_argument("--out", default="benchmarks/results/tuning_scaling")
    ap.add_argument("--nm-max", type=int, default=20,
                    help="run Nelder-Mead up to this many parameters")
    args = ap.parse_args()
    bands = [int(g) for g in args.bands.split(",")]

    import dataclasses

    from energyjax.io import dumps
    from energyjax.experiments.configs import TuneConfig
    from energyjax.experiments.tune import build

    cfg = TuneConfig(ideal=True, experiment="rlc-constant", controller="fblc", n_train=args.n,
                     n_val=args.n)
    _, problem, train, _ = build(cfg)
    problem = dataclasses.replace(problem, devices=None)
    runs = []
    if os.path.exists(args.out + ".json"):
        with open(args.out + ".json") as f:
            held = json.load(f)
        if (held["budget"], held["n"]) == (args.budget, args.n):
            runs = [r for r in held["runs"] if r["schedule"] in bands]
            print(f"resuming: bands {[r['schedule'] for r in runs]} from {args.out}.json")
    done = {r["schedule"] for r in runs}
    for G in bands:
        if G in done:
            continue
        run_args = argparse.Namespace(schedule=G, budget=args.budget, n=args.n, out=None,
                                      experiment="rlc-constant", controller="fblc",
                                      nelder_mead=2 * G <= args.nm_max)
        runs.append(tb.scheduled(run_args, problem, train))
        runs.sort(key=lambda r: r["schedule"])
        with open(args.out + ".json", "w") as f:  # after every G: a killed sweep keeps its runs
            f.write(dumps(dict(budget=args.budget, n=args.n, runs=runs), indent=1))

    methods = list(dict.fromkeys(m for r in runs for m in r["methods"]))
    lines = ["| parameters | value+gradient / value | "
             + " | ".join(methods) + " |", "|---" * (len(methods) + 2) + "|"]
    for r in runs:
        cells = []
        for m in methods:
            if m not in r["methods"]:
                cells.append("not run")
                continue
            hit = r["methods"][m]["within_1pct"]
            cells.append("not within 1 %" if hit is None else f"{hit['evals']:.0f}")
        lines.append(f"| {2 * r['schedule']} | {r['ratio']:.2f} | " + " | ".join(cells) + " |")
    table = "\n".join(lines)
    print("\nforward-equivalent evaluations to 1 % of the best cost found at each size:\n")
    print(table)
    with open(args.out + ".md", "w") as f:
        f.write(table + "\n")

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    fig, ax = plt.subplots(figsize=(6, 4))
    for m in methods:
        pts = [(2 * r["schedule"], r["methods"][m]["within_1pct"]["evals"]) for r in runs
               if m in r["methods"] and r["methods"][m]["within_1pct"] is not None]
        if pts:
            ax.plot(*zip(*pts), "o-", label=m)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xticks([2 * r["schedule"] for r in runs], [str(2 * r["schedule"]) for r in runs])
    ax.xaxis.set_minor_locator(matplotlib.ticker.NullLocator())
    ax.set_xlabel("parameters (2 gains × load bands)")
    ax.set_ylabel("forward-equivalent evaluations to 1 %")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(args.out + ".png", dpi=120)
    print(json.dumps({"written": [args.out + e for e in (".json", ".md", ".png")]}))


if __name__ == "__main__":
    main()
