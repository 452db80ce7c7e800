"""Monte Carlo with and without idle lanes: `energyjax montecarlo`'s chunks under `vmap`
(the default) against chunks through `simulate(..., batching=Pooled(...))` (`MonteCarloConfig(lanes=...)`),
measured in one run.

    python benchmarks/montecarlo_pooling.py [--n 8192] [--experiments rlc-timevarying,generator]
        [--repeats 3] [--out benchmarks/results/montecarlo_pooling.json]

For each experiment preset (FBLC at the paper's gains, the default disturbances, seed 0,
`--n` samples, one XLA device per core, `devices="all"`): `run_chunks` over the sampled
inputs with chunks of 64 under `vmap` and with chunks of 1 024 through `simulate(..., batching=Pooled(...))`
(64 lanes per device). Every call compiles (as a run of `energyjax montecarlo` does), so
each is reported twice: its wall time, and its throughput after the first chunk (the
first chunk's call traces and compiles; the rest is the run proper). The calls of the two
configurations are interleaved, `--repeats` of each, and the median reported. Also reported: the statuses' agreement, the largest output difference, and mean/max of
the step counts in the chunks of 64 (the idle fraction the vmapped chunks pay).
"""

import argparse
import json
import os
import sys
import time

os.environ.setdefault(
    "XLA_FLAGS", f"--xla_force_host_platform_device_count={os.cpu_count() or 1}")

import jax
import numpy as np
from energyjax.experiments import montecarlo as mc
from energyjax.experiments.configs import MonteCarloConfig

import energyjax as ej
from energyjax.io import dumps, provenance

CONFIGS = {"vmap, chunks of 64": dict(lanes=None, chunk_size=64),
           "Pooled, 64 lanes, chunks of 1024": dict(lanes=64, chunk_size=1024)}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=8192)
    ap.add_argument("--experiments", default="rlc-timevarying,generator")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default="benchmarks/results/montecarlo_pooling.json")
    args = ap.parse_args()
    rows = []
    for exp in args.experiments.split(","):
        runs = {}
        for name, kw in CONFIGS.items():
            cfg = MonteCarloConfig(experiment=exp, samples=args.n, devices="all", **kw)
            spec = mc.study(exp)
            inputs, _ = mc.sample(exp, mc.default_disturbances(exp, cfg.family), args.n, cfg.seed)
            fn, _ = mc.sample_function(cfg, spec, mc.controller_for(cfg, spec))
            runs[name] = (cfg, fn, inputs)

        def call(name, runs=runs):
            cfg, fn, inputs = runs[name]
            marks = []
            start = time.perf_counter()
            out = ej.run_chunks(fn, inputs, cfg.chunk_size, devices="all",
                                batched=cfg.lanes is not None,
                                progress=lambda done, total: marks.append(
                                    (done, time.perf_counter())))
            (done0, t0), (_, t_end) = marks[0], marks[-1]
            return out, t_end - start, (args.n - done0) / (t_end - t0)

        outs, walls, rates = {}, {name: [] for name in CONFIGS}, {name: [] for name in CONFIGS}
        for _ in range(args.repeats):
            for name in CONFIGS:
                outs[name], wall, rate = call(name)
                walls[name].append(wall)
                rates[name].append(rate)
                print(f"{exp}, {name}: {wall:.1f} s, {rate:.0f} samples/s after the first "
                      "chunk", flush=True)
        a, b = (outs[name] for name in CONFIGS)
        steps = np.asarray(a["num_steps"])
        chunks = np.concatenate([steps, np.repeat(steps[:1], -len(steps) % 64)]).reshape(-1, 64)
        for name in CONFIGS:
            w = np.asarray(walls[name])
            rows.append(dict(experiment=exp, config=name, walls=list(w),
                             wall_median_s=float(np.median(w)),
                             samples_per_s_after_first_chunk=list(rates[name]),
                             rate_median=float(np.median(rates[name])),
                             ok=int(np.sum(np.asarray(outs[name]["status"]) == 0))))
        rows[-1].update(
            statuses_equal=bool(np.all(np.asarray(a["status"]) == np.asarray(b["status"]))),
            max_abs_dy=float(np.nanmax(np.abs(np.asarray(a["y"]) - np.asarray(b["y"])))),
            steps_equal=float(np.mean(np.asarray(a["num_steps"]) == np.asarray(b["num_steps"]))),
            vmap_chunk_mean_over_max=float(steps.sum() / (chunks.max(1).sum() * 64)),
            mean_steps=float(steps.mean()), max_steps=int(steps.max()))
    meta = dict(provenance(), command="python " + " ".join(sys.argv), n=args.n,
                repeats=args.repeats, devices=len(jax.devices()))
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        f.write(dumps(dict(meta=meta, rows=rows)))
    print("\n| experiment | configuration | wall, median [s] | samples/s after the first chunk, "
          "median |")
    print("|---|---|---|---|")
    for r in rows:
        print(f"| {r['experiment']} | {r['config']} | {r['wall_median_s']:.1f} | "
              f"{r['rate_median']:.0f} |")
    for r in rows[1::2]:
        print(json.dumps({k: r[k] for k in ("experiment", "statuses_equal", "max_abs_dy",
                                            "steps_equal", "vmap_chunk_mean_over_max",
                                            "mean_steps", "max_steps")}))


if __name__ == "__main__":
    main()
