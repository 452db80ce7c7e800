"""One tuning step against one forward pass (issue 4), measured in one run.

    python benchmarks/tuning_step.py --out benchmarks/results/tuning_step.json

For each experiment preset of `experiments/tune.py` (FBLC at the paper's gains,
64 training profiles, one device): the compile time and the median wall time of
`tuning.batch_cost` (the forward pass: the batch cost) and of
`tuning.batch_value_and_grad` (value and gradient in the two gains, forward mode)
over the same batch, and their ratio. `--devices all` spreads the chunks over
the host's cores (XLA_FLAGS is set here, before JAX starts).
"""

import argparse
import dataclasses
import json
import os
import platform
import sys
import time

if "--devices" in sys.argv and sys.argv[sys.argv.index("--devices") + 1] == "all":
    os.environ.setdefault(
        "XLA_FLAGS", f"--xla_force_host_platform_device_count={os.cpu_count() or 1}"
    )

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import energyjax as ej
from energyjax.io import dumps as strict_dumps  # NaN/inf as null
from energyjax import tuning as tn
from energyjax.experiments.tune import EXPERIMENTS, TuneConfig, build


@eqx.filter_jit
def one_tangent(problem, theta, profiles):
    """The batch's per-sample costs and their derivative along the first gain only."""
    tangent = jnp.zeros_like(theta).at[0].set(1.0)

    def one(profile):
        return jax.jvp(lambda th: problem.sample_cost(th, profile)[0], (theta,), (tangent,))

    return ej.chunked_vmap(one, problem.chunk_size, devices=problem.devices)(profiles)


def measure(experiment, n, repeats, devices):
    cfg = TuneConfig(ideal=True, experiment=experiment, controller="fblc", n_train=n, n_val=2)
    _, problem, train, _ = build(cfg)
    problem = dataclasses.replace(problem, devices=devices)
    theta = problem.gain_map.to_theta(problem.gains())
    start = time.perf_counter()
    fwd = tn.batch_cost(problem, theta, train)
    jax.block_until_ready(fwd)
    compile_fwd = time.perf_counter() - start
    start = time.perf_counter()
    vg = tn.batch_value_and_grad(problem, theta, train)
    jax.block_until_ready(vg)
    compile_vg = time.perf_counter() - start
    jax.block_until_ready(one_tangent(problem, theta, train))
    # interleaved, so that drift in the machine's load hits all three alike
    runs = {"forward": [], "value_and_grad": [], "one_tangent": []}
    calls = {
        "forward": lambda: tn.batch_cost(problem, theta, train).cost,
        "value_and_grad": lambda: tn.batch_value_and_grad(problem, theta, train).grad,
        "one_tangent": lambda: one_tangent(problem, theta, train),
    }
    for _ in range(repeats):
        for name, fn in calls.items():
            start = time.perf_counter()
            jax.block_until_ready(fn())
            runs[name].append(time.perf_counter() - start)
    t_fwd, t_vg, t_one = (float(np.median(runs[k])) for k in calls)
    all_fwd, all_vg = runs["forward"], runs["value_and_grad"]
    return dict(
        experiment=experiment, n=n, devices=devices or "one",
        forward_s=t_fwd, value_and_grad_s=t_vg, ratio=t_vg / t_fwd,
        one_tangent_s=t_one, one_tangent_ratio=t_one / t_fwd,
        first_call_forward_s=compile_fwd, first_call_value_and_grad_s=compile_vg,
        forward_runs=all_fwd, value_and_grad_runs=all_vg,
        cost=float(fwd.cost), grad=[float(g) for g in vg.grad], n_failed=int(vg.n_failed),
    )


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="benchmarks/results/tuning_step.json")
    ap.add_argument("--n", type=int, default=64)
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--devices", default="one", choices=["one", "all"])
    ap.add_argument("--experiments", nargs="*", default=list(EXPERIMENTS))
    args = ap.parse_args()
    devices = "all" if args.devices == "all" else None
    rows = []
    for exp in args.experiments:
        r = measure(exp, args.n, args.repeats, devices)
        rows.append(r)
        print(f"{exp:16s} forward {r['forward_s']:.3f} s  value+grad {r['value_and_grad_s']:.3f} s  "
              f"ratio {r['ratio']:.2f}  one tangent {r['one_tangent_s']:.3f} s "
              f"({r['one_tangent_ratio']:.2f}x)  (first calls {r['first_call_forward_s']:.1f} s / "
              f"{r['first_call_value_and_grad_s']:.1f} s)", flush=True)
    payload = dict(
        machine=dict(platform=platform.platform(), cpus=os.cpu_count(),
                     devices=len(jax.devices()), jax=jax.__version__),
        command=" ".join(sys.argv), rows=rows,
    )
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    with open(args.out, "w") as f:
        f.write(strict_dumps(payload, indent=2))
    print(table(payload))


def table(payload):
    """The BENCHMARKS.md table of a results file."""
    n = payload["rows"][0]["n"]
    lines = [
        f"| experiment (FBLC, {n} profiles) | forward pass [s] | value + gradient [s] | ratio "
        "| one tangent only [s] (ratio) | first call, forward [s] | first call, value + gradient [s] |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in payload["rows"]:
        lines.append(
            f"| {r['experiment']} | {r['forward_s']:.3f} | {r['value_and_grad_s']:.3f} | "
            f"{r['ratio']:.2f} | {r['one_tangent_s']:.3f} ({r['one_tangent_ratio']:.2f}) | "
            f"{r['first_call_forward_s']:.1f} | {r['first_call_value_and_grad_s']:.1f} |"
        )
    return "\n".join(lines)


if __name__ == "__main__":
    main()
