"""Forward, sensitivity and reverse mode for the tuning gradient, as the parameters grow.

    python benchmarks/tuning_gradient_mode.py [--n 64] [--repeats 7]
        [--out benchmarks/results/tuning_gradient_mode.json]

`--preset rlc-fblc` (the default): the RLC constant-load FBLC preset of `energyjax tune`
(its training profiles, seed 0, the rated limits smoothed as in tuning), one device. The
tuned parameters grow from the two gains to the gains and the plant's R, L and C
(`make_problem(params=...)`); every sample depends on every parameter. `--preset
deployable` (the time-varying RLC's deployable problem: FBLC with integral action
averaged at 10 kHz with its delay, the rated limits, the priced specification, the 2 A
hand-over and the sampled-stability guard; its three gains) and `--preset generator-fblc`
(two gains) write `tuning_gradient_mode_<preset>.json`; so do `--preset ring4-link` and
`ring4-link-per-source` (ring4's sources tuned through a 1 ms link, the problem of
`network_tuning_baselines.py`: one gain pair for all, or one per source, 8 parameters;
`--n 8`, the profiles there); `--modes` picks the modes. The
deployable problem's solves are long: its committed run is `--n 8 --repeats 3 --gains
benchmarks/results/deployable_spec_priced_handover_2A_exponential.json`, at the tuned
gains (at the paper's, six of its eight samples fail and the one left is so close to
collapse that its cost differs by 1e-6 between compiled programs and its derivative is
noise). For each set and each `TuningProblem.gradient` mode: the
first call (compile and run) and the wall time of `tuning.batch_value_and_grad` over the
batch against the value alone (`tuning.batch_cost`): the functions are timed in
interleaved rounds, and the ratio is the median of the rounds' ratios; and the largest relative
difference of each mode's gradient from forward mode's. Forward mode carries one tangent
per parameter through each solve (`diffrax.ForwardMode`, differentiating the solver's
internals); sensitivity mode integrates the sensitivities with the state in the same
steps (`ej.ForwardSensitivity`); reverse mode runs the solve, then a backward pass
through its checkpoints (`diffrax.RecursiveCheckpointAdjoint`).
"""

import argparse
import dataclasses
import json
import os
import platform
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from energyjax import tuning as tn
from energyjax.io import dumps
from energyjax.experiments.configs import TuneConfig
from energyjax.experiments.tune import build

SETS = (("K1", "K2"), ("K1", "K2", "plant.C"), ("K1", "K2", "plant.R", "plant.L", "plant.C"))


MODES = ("forward", "sensitivity", "reverse")


def first_call(fn):
    start = time.perf_counter()
    out = jax.block_until_ready(fn())
    return out, time.perf_counter() - start


def rounds(fns, repeats):
    """Each function's wall times over `repeats` rounds, the functions interleaved in
    each round (so that a ratio is taken within a round, on the same machine state)."""
    ts = {k: [] for k in fns}
    for _ in range(repeats):
        for k, fn in fns.items():
            start = time.perf_counter()
            jax.block_until_ready(fn())
            ts[k].append(time.perf_counter() - start)
    return {k: np.asarray(v) for k, v in ts.items()}


#: the problems: `energyjax tune` configurations (the parameter sets grow on the first)
PRESETS = {
    "rlc-fblc": dict(ideal=True, experiment="rlc-constant", controller="fblc"),
    # the deployable problem: averaged 10 kHz law with delay, rated limits, integral
    # action, the priced specification, the 2 A hand-over, the sampled-stability guard
    "deployable": dict(experiment="rlc-timevarying", controller="fblc", integral=True,
                       spec_weight=100.0, handover=2.0),
    "generator-fblc": dict(ideal=True, experiment="generator", controller="fblc"),
}
#: ring4 through a 1 ms link (`network_tuning_baselines.py`'s problem: horizon 0.3 s,
#: chunks of 8), one gain pair for all sources or one per source
NETWORK_PRESETS = {"ring4-link": True, "ring4-link-per-source": False}


def network_problems(preset, n, modes):
    """`(problems by mode, train)` of a network preset, one problem per gradient mode."""
    import energyjax as ej

    net = ej.ring4(controller=ej.FeedbackLinearization(10.0, 10.0))
    train = tn.network_profiles(net, n, seed=0, horizon=0.3)
    probs = {m: tn.NetworkTuningProblem(net, horizon=0.3, shared=NETWORK_PRESETS[preset],
                                        chunk_size=8, communication=ej.Sampled(1e-3),
                                        gradient=m) for m in modes}
    return probs, train


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--preset", choices=tuple(PRESETS) + tuple(NETWORK_PRESETS),
                    default="rlc-fblc")
    ap.add_argument("--n", type=int, default=64)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--modes", default=",".join(MODES),
                    help="comma-separated, from forward,sensitivity,reverse")
    ap.add_argument("--gains", default=None,
                    help="a results file of deployable_spec.py: time at its tuned gains "
                         "(the deployable preset), not the paper's")
    ap.add_argument("--out", default=None,
                    help="default benchmarks/results/tuning_gradient_mode[_PRESET].json")
    args = ap.parse_args()
    modes = tuple(m for m in args.modes.split(",") if m)
    if "forward" not in modes:  # the reference every other mode is compared with
        modes = ("forward",) + modes
    if args.out is None:
        suffix = "" if args.preset == "rlc-fblc" else f"_{args.preset}"
        args.out = f"benchmarks/results/tuning_gradient_mode{suffix}.json"
    network = args.preset in NETWORK_PRESETS
    if network:
        probs, train = network_problems(args.preset, args.n, modes)
        base = probs["forward"]
    else:
        cfg = TuneConfig(n_train=args.n, n_val=2, **PRESETS[args.preset])
        _, base, train, _ = build(cfg)
        base = dataclasses.replace(base, devices=None)
    rows = []
    sets = SETS if args.preset == "rlc-fblc" else (base.gain_names,)
    for names in sets:
        if network:
            problem = base
        elif args.preset != "rlc-fblc":
            problem = base  # its own gain map (bounds)
        else:
            problem = dataclasses.replace(base, gain_map=tn.GainMap(names))
        if args.gains:
            doc = json.loads(open(args.gains).read())
            gains = jnp.asarray(doc["laws"]["fblc-integral-spec"]["gains"], float)
            problem = problem.with_gains(gains)
        theta = problem.gain_map.to_theta(problem.gains())
        fns = {"value": lambda: tn.batch_cost(problem, theta, train)}
        for mode in modes:
            p = probs[mode] if network else dataclasses.replace(problem, gradient=mode)
            fns[mode] = lambda p=p: tn.batch_value_and_grad(p, theta, train)
        outs, firsts = {}, {}
        for k, fn in fns.items():
            outs[k], firsts[k] = first_call(fn)
        ts = rounds(fns, args.repeats)
        v_wall = float(np.median(ts["value"]))
        forward = np.asarray(outs["forward"].grad)
        for mode in modes:
            grad = np.asarray(outs[mode].grad)
            ratio = ts[mode] / ts["value"]  # per round
            row = dict(params=list(names), n_params=len(names), mode=mode,
                       first_call_s=firsts[mode], wall_s=float(np.median(ts[mode])),
                       value_wall_s=v_wall, ratio_to_value=float(np.median(ratio)),
                       ratio_range=[float(ratio.min()), float(ratio.max())],
                       cost=float(outs[mode].cost), value_cost=float(outs["value"].cost),
                       failed=int(outs[mode].n_failed),
                       max_rel_grad_difference=float(np.max(
                           np.abs(grad - forward) / np.maximum(np.abs(forward), 1e-300))))
            rows.append(row)
            print(f"{len(names)} params, {mode}: first call {row['first_call_s']:.1f} s, "
                  f"{row['wall_s']:.3f} s ({row['ratio_to_value']:.2f}x the value, rounds "
                  f"{ratio.min():.2f}-{ratio.max():.2f}); gradient agrees with forward mode's "
                  f"to {row['max_rel_grad_difference']:.1e}", flush=True)
    config = (dict(network="ring4", shared=NETWORK_PRESETS[args.preset], horizon=0.3,
                   communication="Sampled(1e-3)") if network else PRESETS[args.preset])
    meta = dict(machine=platform.platform(), cpus=os.cpu_count(), n=args.n,
                preset=args.preset, config=config, gains_from=args.gains,
                repeats=args.repeats, jax=jax.__version__,
                command="python " + " ".join(sys.argv))
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    with open(args.out, "w") as f:
        f.write(dumps(dict(meta=meta, rows=rows)))
    lines = ["| parameters | mode | value+grad [s] | × value | first call [s] | "
             "agrees with forward to |", "|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['n_params']} ({', '.join(r['params'])}) | {r['mode']} | "
                     f"{r['wall_s']:.3f} | {r['ratio_to_value']:.2f} | {r['first_call_s']:.0f} | "
                     f"{r['max_rel_grad_difference']:.0e} |")
    table = "\n".join(lines) + "\n"
    with open(os.path.splitext(args.out)[0] + ".md", "w") as f:
        f.write(table)
    print(table)
    print(json.dumps(meta))


if __name__ == "__main__":
    main()
