"""What sensor filters cost the deployable tuning: the batch value and its forward-mode
gradient with and without them, in one run.

    python benchmarks/sensor_gradient.py     # writes benchmarks/results/sensor_gradient.json

The deployable problem of `energyjax tune --experiment rlc-timevarying` (FBLC averaged at
10 kHz with a one-period delay, plants within ±10 %, the sampled-mode guard) on
`--profiles` training profiles at the paper's gains, its digital implementation without
sensor filters and with first-order filters at 2π·2 kHz on both measured states. For
each: the compile of `tuning.batch_cost` and `tuning.batch_value_and_grad` (first call)
and the median of `--repeats` calls after it, the solver's steps on the first profile
and the loop's state dimension (what each Rosenbrock step builds its Jacobian over, one
jvp per state, and factorises; forward mode differentiates that build once per gain).
"""

import argparse
import dataclasses
import math
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from energyjax import tuning as tn
from energyjax.experiments.configs import TuneConfig
from energyjax.experiments.tune import build
from energyjax.io import provenance, write_json

RESULTS = Path(__file__).parent / "results"


def timed(f, repeats):
    start = time.perf_counter()
    jax.block_until_ready(f().cost)
    first = time.perf_counter() - start
    walls = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(f().cost)
        walls.append(time.perf_counter() - start)
    return first, float(np.median(walls))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--profiles", type=int, default=8)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out", default=str(RESULTS / "sensor_gradient.json"))
    args = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    origin = provenance()
    cfg = TuneConfig(experiment="rlc-timevarying", n_train=args.profiles, n_val=2)
    _, problem, train, _ = build(cfg)
    theta = problem.gain_map.to_theta(jnp.asarray(problem.gains()))
    rows = {}
    for name, bw in (("no filter", None), ("filters at 2 kHz", 2 * math.pi * 2000)):
        dg = dataclasses.replace(problem.digital,
                                 sensor_bandwidth=None if bw is None else jnp.asarray(bw))
        p = dataclasses.replace(problem, digital=dg)
        v_first, v_run = timed(lambda p=p: tn.batch_cost(p, theta, train), args.repeats)
        g_first, g_run = timed(lambda p=p: tn.batch_value_and_grad(p, theta, train),
                               args.repeats)
        sol = p.simulate(p.controller, train[0], ts=jnp.array([0.0, p.horizon]))
        # the plant's and the law's states, the delay's (its Padé order), the sensors'
        n_x, n_c = sol.x.shape[-1], sol.c.shape[-1]
        n_state = n_x + n_c + dg.pade + (n_x if dg.filtered else 0)
        rows[name] = dict(sensor_bandwidth=bw, value_first_s=v_first, value_s=v_run,
                          grad_first_s=g_first, grad_s=g_run, grad_over_value=g_run / v_run,
                          steps=int(sol.num_steps), rejected=int(sol.num_rejected_steps),
                          state_dimension=n_state)
        print(name, rows[name], flush=True)
    a, b = rows["no filter"], rows["filters at 2 kHz"]
    write_json(args.out, dict(
        rows=rows, ratios=dict(value=b["value_s"] / a["value_s"], grad=b["grad_s"] / a["grad_s"],
                               grad_compile=b["grad_first_s"] / a["grad_first_s"]),
        gains=[float(g) for g in problem.gains()], profiles=args.profiles,
        meta=dict(origin, command="python " + " ".join(sys.argv))))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
