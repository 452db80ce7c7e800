"""The digital implementation: what the averaged model costs the solver, where it stops
matching the exact sampled loop, and where it moves the tuned gains.

    python benchmarks/digital.py            # writes benchmarks/results/digital.json
    python benchmarks/digital.py --profiles 16 --steps 40

Part 1 solves the RLC under FBLC at the gains tuned on the continuous model (0.5 s, a
0.8 V start below the reference, 1 kW) continuously and under `ej.Digital(1e-4)` with
each option in turn, and records the solver's steps and the output's largest distance
from the continuous loop's.

Part 2 solves the same loop (0.2 s) at the tuned and at the paper's gains under the
averaged model and the exact sampled loop over a range of sampling periods, and records
how far the two are apart (the output, the tracking, effort and energy integrals), with
the continuous loop beside them. The timings are of a second, compiled call.

Part 3 tunes `energyjax tune`'s default problem (`rlc-constant`, FBLC from the paper's
gains, `--profiles` training and as many validation profiles, at most `--steps` L-BFGS
steps): deployable (the default: averaged at 10 kHz with a one-period delay, on ±10 %
plants, with the guard on the sampled loop's modes), the same without the guard, and
ideal (`--ideal`), with the preset's gain bounds and (guarded and ideal) with every
bound widened 100× either way, and records where the gains end against their bounds;
the guarded problem also without the tuner's validation stop (every step that lowers
the train cost is taken: the train optimum), at both bounds;
then runs each tuned gain pair on `--exact-profiles` validation profiles in the exact
sampled loop at 10 kHz and in the averaged model, over the whole horizon: each sample's
status and cost.
"""

import argparse
import dataclasses
import math
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

import energyjax as ej
from energyjax import tuning as tn
from energyjax.experiments.configs import TuneConfig
from energyjax.experiments.tune import build
from energyjax.io import provenance, write_json

SENSOR = 2 * math.pi * 2000


def steps():
    plant = ej.InverterRLC()
    V, P = 80.0, 1000.0
    x0 = plant.equilibrium(V, P) * jnp.array([1.0, 0.99])
    u0 = plant.steady_input(V, P)
    law = ej.FeedbackLinearization(9949.0, 3244.0)
    configs = {
        "continuous": None,
        "pade2": ej.Digital(1e-4),
        "pade1": ej.Digital(1e-4, pade=1),
        "pade2_sensors": ej.Digital(1e-4, sensor_bandwidth=SENSOR),
        "pade2_sensors_noise": ej.Digital(
            1e-4, sensor_bandwidth=SENSOR,
            noise=ej.MeasurementNoise([0.05, 0.05], 2 * math.pi * 500, seed=1)),
    }
    ts = jnp.linspace(0.0, 0.5, 51)
    rows, ref = {}, None
    for name, dg in configs.items():
        sol = ej.simulate(plant, ej.ConstantLoad(P), law, x0, 0.5, y_ref=V, u0=u0, ts=ts,
                          digital=dg, quadratures=True)
        start = time.perf_counter()
        sol = ej.simulate(plant, ej.ConstantLoad(P), law, x0, 0.5, y_ref=V, u0=u0, ts=ts,
                          digital=dg, quadratures=True)
        jax.block_until_ready(sol.y)
        wall = time.perf_counter() - start
        y = np.asarray(sol.y)
        ref = y if ref is None else ref
        rows[name] = dict(status=ej.status_name(sol.status), steps=int(sol.num_steps),
                          wall_s=wall, max_dy_from_continuous=float(np.max(np.abs(y - ref))))
        print(name, rows[name], flush=True)
    return rows


def agreement(periods=(2e-5, 5e-5, 1e-4, 2e-4, 5e-4, 1e-3)):
    """The averaged model against the exact sampled loop, over the sampling period."""
    plant = ej.InverterRLC()
    V, P = 80.0, 1000.0
    x0 = plant.equilibrium(V, P) * jnp.array([1.0, 0.99])
    u0 = plant.steady_input(V, P)
    ts = jnp.linspace(0.0, 0.2, 21)
    rows = []
    for gains in ((9949.0, 3244.0), (10.0, 10.0)):
        law = ej.FeedbackLinearization(*gains)
        cont = ej.simulate(plant, ej.ConstantLoad(P), law, x0, 0.2, y_ref=V, u0=u0, ts=ts,
                           quadratures=True)
        for Ts in periods:
            sols = {}
            for exact in (True, False):
                for _ in range(2):  # the second call, compiled
                    start = time.perf_counter()
                    sols[exact] = ej.simulate(plant, ej.ConstantLoad(P), law, x0, 0.2,
                                              quadratures=True, y_ref=V, u0=u0, ts=ts,
                                              digital=ej.Digital(Ts, exact=exact))
                    jax.block_until_ready(sols[exact].y)
                    sols[exact, "wall"] = time.perf_counter() - start
            ex, av = sols[True], sols[False]
            q = {k: (float(ex.quadratures[k][-1]), float(av.quadratures[k][-1]),
                     float(cont.quadratures[k][-1])) for k in ("tracking", "effort", "energy")}
            row = dict(gains=list(gains), period=Ts,
                       status=[ej.status_name(ex.status), ej.status_name(av.status)],
                       max_dy_exact_averaged=float(jnp.max(jnp.abs(ex.y - av.y))),
                       max_dy_exact_continuous=float(jnp.max(jnp.abs(ex.y - cont.y))),
                       cost_rel_diff={k: abs(a - b) / abs(a) for k, (a, b, _) in q.items()},
                       costs={k: dict(exact=a, averaged=b, continuous=c)
                              for k, (a, b, c) in q.items()},
                       exact_steps=int(ex.num_steps), averaged_steps=int(av.num_steps),
                       exact_wall_s=sols[True, "wall"], averaged_wall_s=sols[False, "wall"])
            rows.append(row)
            print(row, flush=True)
    return rows


def exact_check(problem, digital, gains, val, n):
    """The tuned gains on the first `n` validation profiles (their own plants, if any)
    in the exact sampled loop and in the averaged model of `digital`: each sample's
    status, cost (the problem's trajectory cost, without the guard) and tracking
    integral."""
    controller = problem.controller_with(jnp.asarray(gains, float))
    ts = jnp.array([0.0, problem.horizon])
    out = []
    for i in range(n):
        row = {}
        for name, exact in (("exact", True), ("averaged", False)):
            pr = dataclasses.replace(problem, stability=None,
                                     digital=dataclasses.replace(digital, exact=exact))
            sol = pr.simulate(controller, val[i], ts=ts)
            cost, _ = tn.trajectory_cost(sol, problem.weights, problem.scales)
            row[name] = dict(status=ej.status_name(sol.status), cost=float(cost),
                             tracking=float(sol.quadratures["tracking"][-1]))
        out.append(row)
    return out


def tunings(max_steps, n, n_exact):
    """`energyjax tune`'s default problem (deployable, with the sampled-loop guard),
    the same without the guard, and the ideal one, at the preset's bounds and with
    every bound widened 100× either way (the unguarded one at the preset's only)."""
    out = []
    for ideal, guard, widen, val_stop in (
            (False, True, 1.0, True), (False, True, 100.0, True),
            (False, True, 1.0, False), (False, True, 100.0, False),
            (False, False, 1.0, True), (True, False, 1.0, True), (True, False, 100.0, True)):
        cfg = TuneConfig(n_train=n, n_val=n, ideal=ideal)
        lo, hi = build(cfg)[0].gain_bounds
        cfg = dataclasses.replace(cfg, bounds=(lo / widen, hi * widen))
        spec, problem, train, val = build(cfg)
        if not guard:
            problem = dataclasses.replace(problem, stability=None)
        start = time.perf_counter()
        options = cfg.options()
        if not val_stop:  # every step that lowers the train cost: its optimum
            options = dataclasses.replace(options, val_tol=1e9)
        res = tn.tune(problem, train, val, options=options)
        wall = time.perf_counter() - start
        gains = np.asarray(res.gains)
        lo, hi = np.asarray(problem.gain_map.lower), np.asarray(problem.gain_map.upper)
        final = [h for h in res.history if h["accepted"]][-1]
        digital = problem.digital if problem.digital is not None else spec.deployment.digital()
        checks = exact_check(problem, digital, gains, val, n_exact)
        row = dict(ideal=ideal, guard=guard, widen=widen, val_stop=val_stop,
                   bounds=[lo.tolist(), hi.tolist()],
                   digital=None if problem.digital is None else problem.digital.as_dict(),
                   gains=gains.tolist(),
                   near_bound=bool(np.any((gains < 1.05 * lo) | (gains > hi / 1.05))),
                   train_cost=float(final["train_cost"]), val_cost=float(final["val_cost"]),
                   stop_reason=res.stop_reason, iterations=res.steps,
                   wall_s=wall, exact_check=checks)
        out.append(row)
        print(row, flush=True)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=100, help="L-BFGS steps per tuning")
    ap.add_argument("--profiles", type=int, default=64,
                    help="training and validation profiles each (energyjax tune's default)")
    ap.add_argument("--exact-profiles", type=int, default=16,
                    help="validation profiles the tuned gains are run on in the exact "
                         "sampled loop")
    ap.add_argument("--out", default="benchmarks/results/digital.json")
    args = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    doc = {"solver": steps(), "agreement": agreement(),
           "tuning": tunings(args.steps, args.profiles, args.exact_profiles)}
    doc["meta"] = dict(provenance(), command="python " + " ".join(sys.argv),
                       max_steps=args.steps, profiles=args.profiles)
    write_json(args.out, doc)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
