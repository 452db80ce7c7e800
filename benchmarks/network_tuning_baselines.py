"""Tuning ring4's shared FBLC gains through a sampled link: energyjax's gradient search
against derivative-free methods, counted in evaluations of the batch cost.

    python benchmarks/network_tuning_baselines.py [--evals 80] [--period 1] [--train 8]
        [--horizon 0.3] [--sources 4] [--per-source]
        [--out benchmarks/results/network_tuning_baselines.json]

`--sources 2,4,8 --per-source`: the same comparison against the number of sources, on
rings of that many of ring4's sources (references and loads repeating ring4's; two
sources are joined by one line), one (K1, K2) pair per source (2 x sources parameters).

The problem of `benchmarks/network_tuning.py` with one (K1, K2) pair for every source
(`shared=True`), from the paper's (10, 10), in the optimiser's log-gain coordinates. Each
method may spend `--evals` forward-pass equivalents: SciPy's Nelder-Mead and CMA-ES
(`cma`, sigma0 = 1, seed 0, if installed) on the value; `tuning.tune` (L-BFGS) charged
the batch passes its history rows count (values, train and validation, plus
value-and-gradient passes times their measured cost ratio; its iterations are capped to
fit the budget); `tuning.tune_global` with its defaults (the start and 4 candidates per
gain, at least 8, each charged one forward pass; two screens, the lower refined, each
polish validated where it ends), its iterations capped to fit the budget (the losing
screen a quarter of them) and its trace cut where it would pass the budget; `--gradient` picks `NetworkTuningProblem.gradient` (auto,
its default: sensitivities for the shared pair, reverse mode for a pair per source; or
reverse, forward, sensitivity);
with `--projected`, L-BFGS also with projected bounds (`NetworkTuningProblem(...,
projected_bounds=True)`: slope 1 up to the bounds; `on_bound` counts the gains there).
Reported: the best cost each found, and the evaluations each needed to come within
1 % of the best cost any of them found.
"""

import argparse
import json
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

import energyjax as ej
from energyjax import tuning as tn
from energyjax.io import dumps, provenance


def ring(k, law):
    """`k` of ring4's sources in a ring (ring4 itself for k = 4; one line for k = 2)."""
    if k == 4:
        return ej.ring4(controller=law)
    nodes = tuple(f"n{j + 1}" for j in range(k))
    refs, loads = (80.0, 79.6, 80.4, 80.0), (800.0, 1000.0, 1200.0, 900.0)
    sources = {n: ej.Source(ej.InverterRLC(), v_ref=refs[j % 4], nominal_load=1000.0,
                            controller=law) for j, n in enumerate(nodes)}
    pairs = list(zip(nodes, nodes[1:])) + ([(nodes[-1], nodes[0])] if k > 2 else [])
    return ej.Network(nodes, sources, {}, [ej.Line(a, b, 0.2, 2.0e-6) for a, b in pairs],
                      {n: ej.ConstantLoad(loads[j % 4]) for j, n in enumerate(nodes)})


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--evals", type=int, default=80)
    ap.add_argument("--period", type=float, default=1.0)
    ap.add_argument("--train", type=int, default=8)
    ap.add_argument("--horizon", type=float, default=0.3)
    ap.add_argument("--sources", default="4")
    ap.add_argument("--per-source", action="store_true")
    ap.add_argument("--projected", action="store_true",
                    help="also run L-BFGS with projected bounds (slope 1 up to the bounds) "
                         "beside the sigmoid map's")
    ap.add_argument("--gradient", default="auto",
                    choices=("auto", "reverse", "forward", "sensitivity"),
                    help="NetworkTuningProblem.gradient (default: auto, its default)")
    ap.add_argument("--out", default="benchmarks/results/network_tuning_baselines.json")
    args = ap.parse_args()
    results = [compare(int(k), args) for k in args.sources.split(",")]
    out = results[0] if len(results) == 1 else dict(meta=results[0]["meta"], runs=results)
    with open(args.out, "w") as fh:
        fh.write(dumps(out, indent=2))
    print(json.dumps(out, indent=1, default=str))
    print("| sources | parameters | method | best cost | evaluations to 1 % of the best |")
    print("|---|---|---|---|---|")
    for r in results:
        for row in r["rows"]:
            print(f"| {r['sources']} | {r['parameters']} | {row['method']} | {row['best']:.4g} | "
                  f"{row['evals_to_1pct']} |")


def compare(k, args):
    net = ring(k, ej.FeedbackLinearization(10.0, 10.0))
    prob = tn.NetworkTuningProblem(net, horizon=args.horizon, shared=not args.per_source,
                                   chunk_size=8, communication=ej.Sampled(args.period * 1e-3),
                                   gradient=args.gradient)
    train = tn.network_profiles(net, args.train, seed=0, horizon=args.horizon)
    theta0 = np.asarray(prob.gain_map.to_theta(prob.gains()))
    traces, points = {}, {}

    def value(name):
        trace = traces.setdefault(name, [])
        where = points.setdefault(name, [])

        def f(theta):
            c = float(tn.batch_cost(prob, jnp.asarray(theta, float), train).cost)
            c = c if np.isfinite(c) else 1e9
            trace.append(c)
            where.append(np.asarray(theta, float))
            return c

        return f

    f0 = value("warm-up")
    f0(theta0)
    start = time.perf_counter()
    f0(theta0)
    t_value = time.perf_counter() - start
    jax.block_until_ready(tn.batch_value_and_grad(prob, jnp.asarray(theta0), train).cost)
    start = time.perf_counter()
    jax.block_until_ready(tn.batch_value_and_grad(prob, jnp.asarray(theta0), train).cost)
    ratio = (time.perf_counter() - start) / t_value
    print(f"value {t_value:.2f} s, value+grad / value {ratio:.2f}", flush=True)

    import scipy.optimize

    scipy.optimize.minimize(value("Nelder-Mead"), theta0, method="Nelder-Mead",
                            options=dict(maxfev=args.evals, xatol=1e-4, fatol=1e-9))
    try:
        import cma

        es = cma.CMAEvolutionStrategy(theta0, 1.0, {"seed": 0, "maxfevals": args.evals,
                                                    "verbose": -9})
        f = value("CMA-ES")
        while not es.stop():
            xs = es.ask()
            es.tell(xs, [f(x) for x in xs])
    except ImportError:
        print("cma not installed: CMA-ES skipped", flush=True)
    # the gradient search, charged in forward-pass equivalents
    # iterations within the budget: each costs a value and gradient and a validation value
    val = tn.network_profiles(net, args.train, seed=1, horizon=args.horizon)
    steps = max(1, int(args.evals / (ratio + 1.0)))
    res = tn.tune(prob, train, val, options=tn.TuneOptions(max_steps=steps))
    lbfgs, spent = [], 0.0
    for row in res.history:
        spent += row.get("value_evals", 0) + ratio * row.get("grad_evals", 0)
        lbfgs.append((spent, row["train_cost"]))
    # the global start with its defaults (the start and 4 candidates per gain, at least 8,
    # each charged one forward pass; two screens, the lower refined; each polish validated
    # where it ends), its iterations capped to fit the budget (after the design, the two
    # screens' starting gradients and the final validation): the losing screen a quarter
    # of them, the winner (its screen and refine) the rest; what a backtrack spends past
    # the budget is cut from its trace
    start = tn.GlobalStart()
    n_design = start.size(len(theta0)) + 1
    gsteps = max(2, int((args.evals - n_design - 2 * ratio - 1) / ratio))
    start = tn.GlobalStart(screen_steps=max(1, gsteps // 4))
    rows_in_order = []  # every screen's rows, then the refine's, as run
    glob = tn.tune_global(prob, train, val, start=start,
                          options=tn.TuneOptions(validation="end",
                                                 max_steps=max(1, gsteps - gsteps // 4)),
                          callback=rows_in_order.append)
    design_best = min((d["train_cost"] for d in glob.design if d["train_cost"] is not None),
                      default=float("inf"))
    spent = float(n_design)
    global_trace = [(spent, design_best)]
    for row in rows_in_order:
        spent += row.get("value_evals", 0) + ratio * row.get("grad_evals", 0)
        if spent > args.evals:
            break
        global_trace.append((spent, min(global_trace[-1][1], row["train_cost"])))
    best = min([min(t) for n, t in traces.items() if n != "warm-up"] + [c for _, c in lbfgs]
               + [c for _, c in global_trace])
    rows = []
    for name, trace in traces.items():
        if name == "warm-up":
            continue
        run_best = np.minimum.accumulate(trace)
        hit = np.nonzero(run_best <= best * 1.01)[0]
        at = points[name][int(np.argmin(trace))]
        rows.append(dict(method=name, evals=len(trace), best=float(run_best[-1]),
                         evals_to_1pct=int(hit[0]) + 1 if hit.size else None,
                         gains=np.asarray(prob.gain_map.to_gains(jnp.asarray(at))).tolist()))
    hit = [s for s, c in lbfgs if c <= best * 1.01]
    rows.append(dict(method="energyjax L-BFGS", evals=round(lbfgs[-1][0], 1),
                     best=float(min(c for _, c in lbfgs)),
                     evals_to_1pct=round(hit[0], 1) if hit else None,
                     gains=np.asarray(res.gains).tolist(), stop=res.stop_reason))
    projected = []
    if args.projected:
        pprob = tn.NetworkTuningProblem(net, horizon=args.horizon, shared=not args.per_source,
                                        chunk_size=8, communication=ej.Sampled(args.period * 1e-3),
                                        projected_bounds=True)
        pres = tn.tune(pprob, train, val, options=tn.TuneOptions(max_steps=steps))
        spent = 0.0
        for row in pres.history:
            spent += row.get("value_evals", 0) + ratio * row.get("grad_evals", 0)
            projected.append((spent, row["train_cost"]))
        best = min(best, min(c for _, c in projected))
    hit = [s for s, c in global_trace if c <= best * 1.01]
    rows.append(dict(method="energyjax global start",
                     evals=round(global_trace[-1][0], 1), best=float(global_trace[-1][1]),
                     evals_to_1pct=round(hit[0], 1) if hit else None,
                     gains=np.asarray(glob.gains).tolist(), stop=glob.result.stop_reason,
                     design_best=design_best))
    if projected:
        hit = [s for s, c in projected if c <= best * 1.01]
        lo, hi = np.log(np.asarray(pprob.gain_map.lower)), np.log(np.asarray(pprob.gain_map.upper))
        th = np.log(np.asarray(pres.gains))
        rows.append(dict(method="energyjax L-BFGS, projected bounds",
                         evals=round(projected[-1][0], 1),
                         best=float(min(c for _, c in projected)),
                         evals_to_1pct=round(hit[0], 1) if hit else None,
                         gains=np.asarray(pres.gains).tolist(), stop=pres.stop_reason,
                         on_bound=int(np.sum((th <= lo) | (th >= hi)))))
    return dict(meta=dict(provenance(), cpus=os.cpu_count(),
                          command="python " + " ".join(sys.argv)),
                sources=k, parameters=len(theta0), gradient=prob.gradient_mode,
                start_cost=traces["warm-up"][0],
                value_s=t_value, grad_ratio=ratio, best=best, rows=rows)


if __name__ == "__main__":
    main()
