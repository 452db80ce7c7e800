"""Where a step of the benchmark scenario's batched solve goes, from a `jax.profiler`
trace: one chunk (`--chunk` profiles under `vmap`, one device), Rodas5, rtol 1e-6 and
atol 1e-8, saving `--n-save` points (201, the scenario's, and 2, the end alone).

    python benchmarks/step_profile.py [--chunk 128] [--n-save 201,2] [--top 12]

The kernels XLA launches are grouped by how often they ran: once per stage of a step
(the stage loop's body: the vector field, the stage's solve and sums), once per step (the
Jacobian, the factorisation, the first stage, the error estimate, the step-size control
and the loop's own bookkeeping), once per save point, and the rest. Reported per
variant: wall time (best of 3, no profiler), steps (the chunk runs to its slowest
sample), µs per step per trajectory, kernels per step, and each group's share of the
kernels' time (the profiler's own overhead inflates the kernels' times, so the shares,
not the sums, are what to read). The wall times of the two variants give the save
loop's cost. Also XLA's count of floating-point operations in one step (its cost
analysis of the step compiled alone) and the rate the batched solve reaches with it.
"""

import argparse
import collections
import json
import time

import jax
import jax.numpy as jnp
import numpy as np
import scenario as sc
from network_scaling import trace_kernels

import energyjax as ej


def batch(n_save):
    def one(prof):
        sol = ej.simulate(
            ej.InverterRLC(sc.R, sc.L, sc.C), sc.load(prof),
            ej.FeedbackLinearization(sc.K1, sc.K2), jnp.stack([prof[0] / 79.0, 79.0]),
            sc.T1, quadratures=True, y_ref=sc.V_REF, u0=79.0, n_save=n_save, interactions=False,
            stepsize_controller=ej.default_stepsize_controller(sc.RTOL, sc.ATOL))
        return sol.y, sol.num_steps

    return jax.jit(jax.vmap(one))


def flops_per_step(profs):
    """XLA's count of floating-point operations (its cost analysis, elementwise
    operations and transcendentals included) in one Rodas5 step of the scenario's closed
    loop, per trajectory: the step alone, under `vmap`, compiled on its own, its stages
    unrolled so that each is counted."""
    import diffrax as dfx

    def one(prof):
        loop = ej.ClosedLoop(ej.InverterRLC(sc.R, sc.L, sc.C), sc.load(prof),
                             ej.FeedbackLinearization(sc.K1, sc.K2), ej.ConstantLoad(0.0),
                             jnp.asarray(sc.V_REF), jnp.asarray(0.0))
        y0 = {"x": jnp.stack([prof[0] / 79.0, 79.0]), "c": jnp.array([79.0]),
              "q": jnp.zeros(len(loop.quadrature_names))}
        # unrolled: XLA's cost analysis counts a loop's body once, not once per stage
        solver = ej.Rodas5(passive=("q", "z"), unroll_stages=True)
        y1, err, *_ = solver.step(dfx.ODETerm(loop.vector_field), 1.0, 1.01, y0, None, None,
                                  False)
        return y1, err

    cost = jax.jit(jax.vmap(one)).lower(profs).compile().cost_analysis()
    cost = cost[0] if isinstance(cost, list) else cost
    return (cost.get("flops", 0.0) + cost.get("transcendentals", 0.0)) / len(profs)


def group(calls, stages, n_steps, n_save):
    """Which loop a kernel that ran `calls` times belongs to."""
    if calls >= stages * n_steps * 0.9:
        return "per stage"
    if calls >= n_steps * 0.9:
        return "per step"
    if n_save > 2 and calls >= n_save * 0.9:
        return "per save point"
    return "other"


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--chunk", type=int, default=128)
    ap.add_argument("--n-save", default="201,2")
    ap.add_argument("--top", type=int, default=12)
    ap.add_argument("--seed", type=int, default=2026)
    args = ap.parse_args()
    jax.config.update("jax_enable_x64", True)
    profs = jnp.asarray(sc.profiles(args.chunk, seed=args.seed))
    flops = flops_per_step(profs)
    print(json.dumps(dict(flops_per_step_per_trajectory=flops)), flush=True)
    for n_save in (int(s) for s in args.n_save.split(",")):
        fn = batch(n_save)
        _, steps = jax.block_until_ready(fn(profs))
        wall = np.inf
        for _ in range(3):
            start = time.perf_counter()
            jax.block_until_ready(fn(profs))
            wall = min(wall, time.perf_counter() - start)
        n_steps = int(np.max(steps))  # the chunk runs to its slowest sample
        ks = trace_kernels(fn, profs)
        count = collections.Counter(e["name"] for e in ks)
        dur = collections.Counter()
        for e in ks:
            dur[e["name"]] += e["dur"]
        loops = {k for k in count if k.startswith(("while", "conditional", "call"))}
        leaves = {k: v for k, v in dur.items() if k not in loops}
        total = sum(leaves.values())
        stages = len(ej.Rodas5.tableau.c) - 1  # the first stage runs outside the loop

        share = collections.defaultdict(float)
        kinds = collections.defaultdict(int)
        groups = {k: group(count[k], stages, n_steps, n_save) for k in leaves}
        for k, v in leaves.items():
            share[groups[k]] += v / total
            kinds[groups[k]] += 1
        print(json.dumps(dict(
            n_save=n_save, chunk=args.chunk, wall_s=wall, steps_max=n_steps,
            steps_mean=float(np.mean(steps)),
            us_per_step_per_trajectory=1e6 * wall / (n_steps * args.chunk),
            gflop_per_s=flops * n_steps * args.chunk / wall / 1e9,
            kernels_per_step=sum(count[k] for k in leaves) / n_steps,
            share={g: round(s, 3) for g, s in sorted(share.items())},
            distinct_kernels=dict(kinds))), flush=True)
        for k, v in sorted(leaves.items(), key=lambda kv: -kv[1])[: args.top]:
            print(f"  {100 * v / total:5.1f} %  {count[k]:7d} calls  {groups[k]:14s}  {k[:70]}")


if __name__ == "__main__":
    main()
