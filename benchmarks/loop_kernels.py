"""XLA kernels launched per iteration of a batched solve's loop, chunked against pooled:
a count that does not depend on the machine's load, beside the timings that do.

    python benchmarks/loop_kernels.py [--n 128] [--lanes 64] [--chunk 128]
        [--rtols 1e-2,1e-5,1e-8] [--out benchmarks/results/loop_kernels.json]

The benchmark scenario (`scenario.py`), state only (`quadratures=False`), on one XLA
device and one core. For each rtol (atol = rtol / 100): `ej.chunked_vmap(simulate, chunk)`
and `simulate(..., batching=ej.Pooled(lanes))`, each traced once with `jax.profiler`; a
kernel is a complete event that XLA names (a fusion, a custom call, a copy), loops and
conditionals left out (`network_scaling.trace_kernels`). Reported: kernels per step of a
trajectory (all kernels / all steps), and per iteration of the loop, where the chunked
loop's iterations are the sum over chunks of the chunk's most steps and the pooled loop's
are estimated as the total steps / lanes (its tail, with idle lanes, makes the true count
somewhat higher, so its figure per iteration is an upper bound). Keep `--n` small: the profiler keeps about 500 000
events, past which the count is cut short (the script refuses such a trace).
"""

import argparse
import json
import os

os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=1")
if hasattr(os, "sched_setaffinity"):
    os.sched_setaffinity(0, set(sorted(os.sched_getaffinity(0))[:1]))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import scenario as sc  # noqa: E402
from network_scaling import trace_kernels  # noqa: E402
from work_precision import ej_batch  # noqa: E402

import energyjax as ej  # noqa: E402
from energyjax.io import provenance, write_json  # noqa: E402

CAP = 450_000  # events: above this the profiler may have dropped some


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=128)
    ap.add_argument("--lanes", type=int, default=64)
    ap.add_argument("--chunk", type=int, default=128)
    ap.add_argument("--rtols", default="1e-2,1e-5,1e-8")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--out", default="benchmarks/results/loop_kernels.json")
    args = ap.parse_args()
    jax.config.update("jax_enable_x64", True)
    profs = jnp.asarray(sc.profiles(args.n, seed=args.seed))
    rows = []
    for name in ("chunks", "pooled"):
        fn = ej_batch(ej.Rodas5, args.chunk, pooled=name == "pooled", lanes=args.lanes,
                      quadratures=False)
        for rtol in (float(s) for s in args.rtols.split(",")):
            out = jax.block_until_ready(fn(profs, rtol, rtol / 100))
            steps = np.asarray(out["steps"])
            events = trace_kernels(fn, profs, rtol, rtol / 100)
            if len(events) > CAP:
                raise SystemExit(f"{name} at rtol {rtol:g}: {len(events)} events, past what "
                                 f"the profiler keeps; use a smaller --n")
            kernels = [e for e in events
                       if not e["name"].startswith(("while", "conditional", "cond", "call"))]
            if name == "chunks":
                iterations = sum(int(steps[i:i + args.chunk].max())
                                 for i in range(0, args.n, args.chunk))
                lanes = min(args.chunk, args.n)
            else:
                lanes = min(args.lanes, args.n)
                iterations = steps.sum() / lanes
            row = dict(batching=name, rtol=rtol, n=args.n, lanes=lanes,
                       steps_total=int(steps.sum()), iterations=float(iterations),
                       kernels_per_iteration=len(kernels) / iterations,
                       kernels_per_step=len(kernels) / steps.sum())
            rows.append(row)
            print(json.dumps(row), flush=True)
    write_json(args.out, dict(meta=dict(provenance(), **vars(args),
                                        command="python benchmarks/loop_kernels.py"),
                              rows=rows), indent=1)


if __name__ == "__main__":
    main()
