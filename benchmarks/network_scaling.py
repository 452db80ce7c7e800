"""The cost of a network simulation against its size, with today's dense Rosenbrock step.

    python benchmarks/network_scaling.py [--sizes 10,30,100] [--t1 0.1]
        [--out benchmarks/results/network_scaling.json]

Seeded synthetic networks (`energyjax.synthetic_network`, radial and meshed, seed 0): a
source (the paper's RLC, holding its steady input; `--controller fblc` for FBLC (10, 10))
at every fifth node, bus capacitors at the others, 100-300 W at every node. Each starts at
its steady state with every source's voltage 0.05 V below it and runs `t1` seconds with
`simulate_network` (Rodas5, rtol = atol = 1e-8). Reported per network: states, the first call (compile and run), the wall time of
a second call, the steps taken (accepted and rejected) and the wall time per step per
component (nodes + lines). `Rodas5` factorises a dense Jacobian every step, O(n^3) in the
number of states n.
"""

import argparse
import json
import os
import platform
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import energyjax as ej  # noqa: E402
from energyjax._io import dumps  # noqa: E402


def run(n, kind, t1, controller):
    law = ej.FeedbackLinearization(10.0, 10.0) if controller == "fblc" else None
    net = ej.synthetic_network(n, kind, seed=0, controller=law)
    y0 = net.initial_state()
    y0 = dict(y0, x=y0["x"].at[:, 1].add(-0.05))
    ts = jnp.array([0.0, t1])
    solve = jax.jit(lambda y: ej.simulate_network(net, y, t1, ts=ts))
    start = time.perf_counter()
    sol = jax.block_until_ready(solve(y0))
    first = time.perf_counter() - start
    start = time.perf_counter()
    sol = jax.block_until_ready(solve(y0))
    wall = time.perf_counter() - start
    steps = int(sol.stats["num_steps"])
    states = sum(int(np.size(v)) for k, v in y0.items())
    components = len(net.nodes) + len(net.line_ends)
    return dict(n=n, kind=kind, lines=len(net.line_ends), sources=len(net.source_nodes),
                states=states, result=sol.describe(net), first_call_s=first, wall_s=wall,
                steps=steps, us_per_step_per_component=1e6 * wall / max(steps, 1) / components)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", default="10,30,100")
    ap.add_argument("--t1", type=float, default=0.1)
    ap.add_argument("--controller", choices=("none", "fblc"), default="none")
    ap.add_argument("--out", default="benchmarks/results/network_scaling.json")
    args = ap.parse_args()
    rows = []
    for n in (int(s) for s in args.sizes.split(",")):
        for kind in ("radial", "meshed"):
            row = run(n, kind, args.t1, args.controller)
            rows.append(row)
            print(json.dumps(row), flush=True)
    meta = dict(machine=platform.platform(), cpus=os.cpu_count(), jax=jax.__version__,
                command="python " + " ".join(sys.argv))
    with open(args.out, "w") as f:
        f.write(dumps(dict(meta=meta, rows=rows)))
    print("| N | kind | lines | states | steps | first call [s] | wall [s] | µs per step per component |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['n']} | {r['kind']} | {r['lines']} | {r['states']} | {r['steps']} | "
              f"{r['first_call_s']:.1f} | {r['wall_s']:.3f} | {r['us_per_step_per_component']:.2f} |")


if __name__ == "__main__":
    main()
