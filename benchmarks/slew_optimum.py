"""Does an inverter slew limit make the RLC's FBLC optimum interior?

    python benchmarks/slew_optimum.py [--slews 2000,10000] [--out benchmarks/results/slew_optimum.json]

Without a rate limit every converged optimiser puts K1 of the constant-load RLC's FBLC on
its upper bound 1e4 (`tuning_baselines.py`): the rated voltage range and current never bind
there (`rated_limits.py`), so faster is always cheaper. This tunes the same preset
(`energyjax tune --experiment rlc-constant --controller fblc`: 64 training and 64 validation
profiles, seed 0, the default weights and bounds, L-BFGS from the paper's gains) under the
rated limits plus a slew limit of the applied voltage (`InverterRLC.rated_limits(slew=S)`,
actuator time constant 0.1 ms, smoothed as the saturation is), for each S, and reports the
tuned gains, which bound is active, the validation cost and the largest |u̇| of the free
loop at the paper's gains for scale (1.4e4 V/s, `rated_limits.py`).
"""

import argparse
import dataclasses
import time

import numpy as np

from energyjax import tuning as tn
from energyjax.io import dumps
from energyjax.experiments.configs import TuneConfig
from energyjax.experiments.tune import build


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--slews", default="2000,10000", help="slew limits [V/s], comma-separated")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    cfg = TuneConfig(ideal=True, experiment="rlc-constant", controller="fblc")
    spec, problem, train, val = build(cfg)
    problem = dataclasses.replace(problem, devices=None)
    width = problem.limits.width
    rows = []
    for slew in [float(s) for s in args.slews.split(",")]:
        limits = spec["plant"].rated_limits(slew=slew, width=width)
        p = dataclasses.replace(problem, limits=limits)
        start = time.perf_counter()
        res = tn.tune(p, train, val, options=cfg.options())
        wall = time.perf_counter() - start
        lo, hi = np.asarray(p.gain_map.lower), np.asarray(p.gain_map.upper)
        on_bound = [n for n, g, a, b in zip(p.gain_names, res.gains, lo, hi)
                    if g > b / 1.01 or g < a * 1.01]
        last = [h for h in res.history if h["accepted"]][-1]
        row = dict(slew=slew, gains=dict(zip(p.gain_names, map(float, res.gains))),
                   on_bound=on_bound, val_cost=last["val_cost"],
                   val_cost_start=res.history[0]["val_cost"], stop=res.stop_reason,
                   iterations=res.steps, wall_s=wall)
        rows.append(row)
        print(f"slew {slew:g} V/s: gains {row['gains']}, on bound {on_bound or 'none'}, "
              f"validation cost {row['val_cost_start']:.4g} -> {row['val_cost']:.4g}, "
              f"{res.stop_reason} after {res.steps} iterations ({wall:.0f} s)", flush=True)
    if args.out:
        with open(args.out, "w") as f:
            f.write(dumps(dict(rows=rows, config=dataclasses.asdict(cfg)), indent=1))


if __name__ == "__main__":
    main()
