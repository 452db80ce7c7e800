"""Tuning the FBLC gains of every source of ring4 jointly, through a sampled link.

    python benchmarks/network_tuning.py [--period 1] [--train 8] [--val 8] [--horizon 0.3]
        [--shared] [--steps 30] [--case ring4|case33bw] [--gradient reverse|forward]
        [--out benchmarks/results/network_tuning.json]

`--case case33bw`: the same on the 33-bus feeder as `energyjax network` builds it (FBLC at
its five sources; `--shared` then tunes one pair for all).

ring4 (four RLC inverters, references 80, 79.6, 80.4, 80 V) with FBLC at every source,
communication sampled every `--period` ms (zero-order hold). Profiles: every node's load
steps by up to +-30 % at a random time in the first half of the horizon
(`tuning.network_profiles`, train seed 0, validation seed 1). Cost: the sources' mean
tracking integral over band^2 T (band 0.8 V) plus 0.01 x their effort integral on the
same scale (`tuning.NetworkTuningProblem`). The single loop's optimiser (`tuning.tune`:
L-BFGS with the validation-guarded Armijo search), reverse-mode gradients, the paper's
(10, 10) at every source to start, per-source gains (8 parameters) or `--shared` (2).
Reported: the train and validation costs before and after, the gains, the stop reason,
the iterations and the wall time.
"""

import argparse
import json
import os
import sys
import time

import numpy as np

import energyjax as ej
from energyjax import tuning as tn
from energyjax.io import dumps, provenance


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--period", type=float, default=1.0, help="ms; 0 for ideal")
    ap.add_argument("--train", type=int, default=8)
    ap.add_argument("--val", type=int, default=8)
    ap.add_argument("--horizon", type=float, default=0.3)
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--shared", action="store_true")
    ap.add_argument("--case", choices=("ring4", "case33bw"), default="ring4")
    ap.add_argument("--gradient", choices=("reverse", "forward"), default="reverse")
    ap.add_argument("--out", default="benchmarks/results/network_tuning.json")
    args = ap.parse_args()
    law = ej.FeedbackLinearization(10.0, 10.0)
    net = ej.ring4(controller=law) if args.case == "ring4" else ej.case33bw(controller=law)
    comm = ej.Sampled(args.period * 1e-3) if args.period > 0 else None
    prob = tn.NetworkTuningProblem(net, horizon=args.horizon, communication=comm,
                                   shared=args.shared, chunk_size=8, gradient=args.gradient)
    train = tn.network_profiles(net, args.train, seed=0, horizon=args.horizon)
    val = tn.network_profiles(net, args.val, seed=1, horizon=args.horizon)
    start = time.perf_counter()

    def progress(row):
        print(json.dumps({k: row[k] for k in ("step", "train_cost", "val_cost", "accepted")}),
              flush=True)

    res = tn.tune(prob, train, val, options=tn.TuneOptions(max_steps=args.steps),
                  callback=progress)
    wall = time.perf_counter() - start
    first, last = res.history[0], [r for r in res.history if r["accepted"]][-1]
    out = dict(
        meta=dict(provenance(), cpus=os.cpu_count(), command="python " + " ".join(sys.argv)),
        names=list(res.names), initial_gains=np.asarray(res.initial_gains).tolist(),
        gains=np.asarray(res.gains).tolist(), stop_reason=res.stop_reason, steps=res.steps,
        train_before=first["train_cost"], train_after=last["train_cost"],
        val_before=first["val_cost"], val_after=last["val_cost"],
        train_failed=last["train_failed"], val_failed=last["val_failed"], wall_s=wall,
        value_evals=sum(r.get("value_evals", 0) for r in res.history),
        grad_evals=sum(r.get("grad_evals", 0) for r in res.history))
    with open(args.out, "w") as f:
        f.write(dumps(out, indent=2))
    print(json.dumps({k: v for k, v in out.items() if k != "meta"}, indent=1))


if __name__ == "__main__":
    main()
