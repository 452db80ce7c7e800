"""Idle lanes in a batch: `chunked_vmap(simulate)` against `simulate(..., batching=Pooled(...))` (lanes refilled
as samples end) on the benchmark scenario, measured in one run.

    python benchmarks/pooling.py [--n 10000] [--seed 2026] [--chunk 128] [--lanes 32,64,128]
        [--repeats 5] [--out benchmarks/results/pooling.json]

Held-out profiles (`--seed`, as in `work_precision.py`), rtol 1e-6, the default solver and
step-size control, one XLA device per core (`devices="all"`) and one device. For each
configuration: the compile time and the wall time of `--repeats` runs, interleaved
(configuration by configuration, round by round) so that the machine's drift falls on
all alike; the minimum and the median are reported, with traj/s and µs per step per
trajectory per core (wall × devices ÷ total steps). Also the idle fraction of the chunked
batch: 1 - mean/max of the step counts per chunk (chunks of `--chunk`).
"""

import argparse
import json
import os
import sys
import time

os.environ.setdefault(
    "XLA_FLAGS", f"--xla_force_host_platform_device_count={os.cpu_count() or 1}")

import jax
import jax.numpy as jnp
import numpy as np
import scenario as sc

import energyjax as ej
from energyjax.io import dumps, provenance


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=10_000)
    ap.add_argument("--seed", type=int, default=2026)
    ap.add_argument("--chunk", type=int, default=128)
    ap.add_argument("--lanes", default="32,64,128")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out", default="benchmarks/results/pooling.json")
    args = ap.parse_args()
    jax.config.update("jax_enable_x64", True)
    profs = jnp.asarray(sc.profiles(args.n, seed=args.seed))
    ctrl = ej.default_stepsize_controller(sc.RTOL, sc.ATOL)
    n_all = len(jax.devices())

    def chunked(devices):
        def one(p):
            sol = sc.simulate(p, ctrl)
            return dict(v=sol.y, steps=sol.num_steps, status=sol.status)
        return jax.jit(lambda p: ej.chunked_vmap(one, args.chunk, devices=devices)(p))

    def pooled(lanes, devices):
        def batch(p):
            sol = sc.simulate_pooled(p, ctrl, lanes=lanes, devices=devices)
            return dict(v=sol.y, steps=sol.num_steps, status=sol.status)
        return jax.jit(batch)

    configs = [(f"chunked_vmap {args.chunk}, {n_all} devices", chunked("all"), n_all),
               (f"chunked_vmap {args.chunk}, 1 device", chunked(None), 1)]
    for lanes in (int(s) for s in args.lanes.split(",")):
        configs.append((f"Pooled {lanes} lanes, {n_all} devices", pooled(lanes, "all"),
                        n_all))
    configs.append(("Pooled 64 lanes, 1 device", pooled(64, None), 1))

    rows = {}
    for name, fn, devs in configs:
        start = time.perf_counter()
        out = jax.block_until_ready(fn(profs))
        rows[name] = dict(config=name, devices=devs, first_call_s=time.perf_counter() - start,
                          walls=[], steps_total=int(np.asarray(out["steps"]).sum()),
                          ok=int(np.sum(np.asarray(out["status"]) == 0)))
        rows[name]["v"] = np.asarray(out["v"])
        print(f"{name}: first call {rows[name]['first_call_s']:.1f} s", flush=True)
    for _ in range(args.repeats):
        for name, fn, _ in configs:
            start = time.perf_counter()
            jax.block_until_ready(fn(profs))
            rows[name]["walls"].append(time.perf_counter() - start)

    steps = np.asarray(jax.block_until_ready(chunked(None)(profs))["steps"])
    # chunked_vmap's chunks are consecutive blocks of `--chunk` samples, padded with the first
    pad = -len(steps) % args.chunk
    chunk_max = np.concatenate([steps, np.repeat(steps[:1], pad)]).reshape(-1, args.chunk).max(1)
    reference = rows[configs[0][0]]["v"]
    table = []
    for name, _, devs in configs:
        r = rows.pop(name)
        w = np.asarray(r["walls"])
        v = r.pop("v")
        table.append(dict(
            r, wall_min_s=float(w.min()), wall_median_s=float(np.median(w)),
            traj_per_s_best=args.n / float(w.min()),
            traj_per_s_median=args.n / float(np.median(w)),
            us_per_step_per_core_best=1e6 * float(w.min()) * devs / r["steps_total"],
            max_abs_dv_against_first_V=float(np.nanmax(np.abs(v - reference)))))
    meta = dict(provenance(), command="python " + " ".join(sys.argv), n=args.n, seed=args.seed,
                rtol=sc.RTOL, atol=sc.ATOL, chunk=args.chunk, repeats=args.repeats,
                devices=n_all, mean_steps=float(steps.mean()),
                chunked_mean_over_max=float(steps.sum() / (chunk_max.sum() * args.chunk)))
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        f.write(dumps(dict(meta=meta, rows=table)))
    print(f"\nN = {args.n}, mean steps {meta['mean_steps']:.1f}; chunks of {args.chunk}: "
          f"mean/max steps {meta['chunked_mean_over_max']:.3f}")
    print("| configuration | traj/s (best) | traj/s (median) | µs per step per core (best) "
          "| first call [s] | max |Δv| against the first [V] |")
    print("|---|---|---|---|---|---|")
    for r in table:
        print(f"| {r['config']} | {r['traj_per_s_best']:.0f} | {r['traj_per_s_median']:.0f} | "
              f"{r['us_per_step_per_core_best']:.2f} | {r['first_call_s']:.1f} | "
              f"{r['max_abs_dv_against_first_V']:.1e} |")
    print(json.dumps({r["config"]: round(r["traj_per_s_median"]) for r in table}))


if __name__ == "__main__":
    main()
