"""Compile time of the batched scenario solve and of a tuning gradient, for one solver,
in a fresh process (run it once per solver: a process's first compile pays one-off
costs that its later ones do not).

    python benchmarks/compile_time.py rodas5            # the default: a loop over stages
    python benchmarks/compile_time.py rodas5-unrolled
    python benchmarks/compile_time.py rodas5-pooled     # through simulate(..., batching=Pooled(...)), 64 lanes
    python benchmarks/compile_time.py rodas5-state      # simulate(..., quadratures=False)

Reported: the compile of `work_precision.py`'s batched solve (10 000 held-out profiles,
chunks of 128 over one XLA device per core; in all, and its tracing to a jaxpr, lowering
and XLA's compile; `rodas5-pooled`: the same solve through `simulate(..., batching=Pooled(...))`, 64 lanes per
device), and the first calls (compile included) of
`tuning.batch_cost` and `tuning.batch_value_and_grad` on the `rlc-constant` preset of
`experiments/tune.py` (FBLC, 64 training profiles) with that solver (the tuning batches
through `chunked_vmap`, so `rodas5-pooled` gives `rodas5`'s there).
"""

import os
import sys

os.environ.setdefault("XLA_FLAGS", f"--xla_force_host_platform_device_count={os.cpu_count() or 1}")

import dataclasses
import json
import time

import jax
import jax.numpy as jnp
import scenario as sc
import work_precision as wp

from energyjax import tuning as tn
from energyjax.experiments.tune import TuneConfig, build


def main():
    name = sys.argv[1] if len(sys.argv) > 1 else "rodas5"
    jax.config.update("jax_enable_x64", True)
    p = jnp.asarray(sc.profiles(10_000, seed=2026))
    start = time.perf_counter()
    traced = wp.ej_batch(wp.SOLVERS[name], 128, pooled=name.endswith("-pooled"),
                         quadratures="-state" not in name).trace(
        p, 1e-6, 1e-8)
    trace_s = time.perf_counter() - start
    lowered = traced.lower()
    lower_s = time.perf_counter() - start - trace_s
    lowered.compile()
    solve_s = time.perf_counter() - start

    _, problem, train, _ = build(TuneConfig(ideal=True, experiment="rlc-constant", controller="fblc",
                                            n_train=64, n_val=2))
    problem = dataclasses.replace(problem, solver=wp.SOLVERS[name](passive=("q", "z")))
    theta = problem.gain_map.to_theta(problem.gains())
    start = time.perf_counter()
    jax.block_until_ready(tn.batch_cost(problem, theta, train))
    forward_s = time.perf_counter() - start
    start = time.perf_counter()
    jax.block_until_ready(tn.batch_value_and_grad(problem, theta, train))
    grad_s = time.perf_counter() - start
    print(json.dumps(dict(solver=name, batched_solve_compile_s=round(solve_s, 1),
                          of_which_trace_s=round(trace_s, 1), lower_s=round(lower_s, 1),
                          xla_compile_s=round(solve_s - trace_s - lower_s, 1),
                          tuning_first_forward_s=round(forward_s, 1),
                          tuning_first_value_and_grad_s=round(grad_s, 1))), flush=True)


if __name__ == "__main__":
    main()
