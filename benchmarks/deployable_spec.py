"""Which tuned law meets the specification on the deployable problem: a held-out Monte
Carlo over loads, initial states and plants, under the digital implementation.

    python benchmarks/deployable_spec.py     # writes benchmarks/results/deployable_spec.json
    python benchmarks/deployable_spec.py --experiment generator   # ..._generator.json
    python benchmarks/deployable_spec.py --laws fblc-integral-spec  # ..._priced.json
    python benchmarks/deployable_spec.py --laws fblc-integral-spec --handover 0.05
                                                          # ..._priced_handover.json
    python benchmarks/deployable_spec.py --laws fblc-integral-spec --handover 2 --exact 100
                                                          # ..._priced_handover_2A.json
    python benchmarks/deployable_spec.py --laws fblc-integral-spec --spec-margin 0
                                                          # ..._priced_margin0.json
    python benchmarks/deployable_spec.py --samples 100 --profiles 8 --steps 5 --out /tmp/d.json

Each law is tuned on `energyjax tune`'s deployable problem for the time-varying RLC
(`rlc-timevarying`: the law averaged at 10 kHz with a one-period delay, every profile on
its own plant within ±10 % of the model, the guard on the sampled loop's modes, the
rated input limits smoothed for tuning), `--profiles` training and as many validation
profiles, at most `--steps` L-BFGS steps, from the paper's gains: FBLC with integral
action (`--integral`), FBLC, SMC (its tanh layer), the Brayton–Moser benchmark and the
proportional controller (its gains within 1/100 to 100 times the paper's).
`--laws fblc-integral-spec` (written to `deployable_spec_priced.json`) tunes FBLC with
integral action once more, its cost pricing the miss of the specification
(`--spec-weight` on its `band_excess` term: the output's excess from 3 s on over the
band tightened by `--spec-margin`, default half the band, as `energyjax tune`'s), from
the gains the plain cost tuned (this run's, or the committed results'). On the
generator (`--experiment generator`: sampled at 10 ms, under its valve travel limit,
with the integral's anti-windup) the laws are FBLC with integral action, FBLC, SMC and
the droop governor. `--handover WIDTH` (the RLC's FBLC laws) tunes and runs them with
`ej.Handover(ej.Proportional(), WIDTH)`: below WIDTH [A] of inductor current the
proportional law steers, so a regenerating load no longer stops the map back
(`_handover` appended to the file's name; `_handover_<WIDTH>A` for a width other than
0.05 A).

Every tuned law then runs on the same `--samples` held-out samples (loads and initial
states from the study's family, seed 1000; plants within ±10 % of the model, seed 1001,
the controller designed on the model) under the same averaged digital implementation
and the exact input clip. A sample meets the specification where it ends ok, settles
into the study's band (±0.1 V; ±0.1 rad/s on the generator) within 3 s and keeps a
steady-state error within it (the Monte Carlo report's rule). The first `--exact`
samples of each law also run in the exact sampled loop at the study's period: how many
meet the specification there, on how many the two models disagree, and how far apart
their costs are on the samples that end ok in both, over the horizon and from 10 ms on
(the start's first periods excite the map back's fast mode, which no averaged model
follows: on each sample more than 2 % apart, how far the averaged cost moves with half a
period more delay); `--law-update` is how the exact loop's processor advances the law's state
(`ej.Digital.law_update`: explicit Euler by default; `exponential` integrates the law's
linearised state equation over each period, as the continuous law the averaged model
runs does). Each law's
`misses` say why the others miss: failed (of those, on a load that goes negative, which
reverses the inductor current the RLC's map back divides by), left the band after 3 s
with a steady state inside it (late), or ended off the band.
"""

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import energyjax as ej
from energyjax import tuning as tn
from energyjax.experiments.configs import TuneConfig
from energyjax.experiments.tune import build, evaluate
from energyjax.io import provenance, write_json

RESULTS = Path(__file__).parent / "results"
LAWS = {"rlc-timevarying": ("fblc-integral", "fblc", "smc", "brayton-moser", "proportional"),
        "generator": ("fblc-integral", "fblc", "smc", "droop")}


def problem_for(experiment, law, n, steps, spec_weight=0.0, handover=None, spec_margin=0.5):
    """`(cfg, spec, problem, train, val)` of one law's deployable tuning
    (`fblc-integral-spec`: FBLC with integral action, its cost pricing the miss of the
    specification with weight `spec_weight`, over the band tightened by `spec_margin`;
    `handover`: the FBLC laws' hand-over width [A], or `None`)."""
    controller = {"fblc-integral": "fblc", "fblc-integral-spec": "fblc",
                  "brayton-moser": "benchmark", "droop": "benchmark",
                  "proportional": "benchmark"}.get(law, law)
    cfg = TuneConfig(experiment=experiment, controller=controller, n_train=n, n_val=n,
                     steps=steps, integral=law.startswith("fblc-integral"),
                     spec_weight=spec_weight if law == "fblc-integral-spec" else 0.0,
                     spec_margin=spec_margin,
                     handover=handover if law.startswith("fblc") else None)
    spec, problem, train, val = build(cfg)
    if law == "proportional":
        pi = ej.Proportional()
        declared = np.array([t.bounds for t in type(pi).tunable])
        problem = dataclasses.replace(
            problem, controller=pi,
            gain_map=tn.GainMap(type(pi).tunable_names(), jnp.asarray(declared[:, 0]),
                                jnp.asarray(declared[:, 1])))
    return cfg, spec, problem, train, val


#: FBLC with integral action, its cost pricing the specification's miss
PRICED = "fblc-integral-spec"


def priced_start(rows, experiment):
    """Where the priced tuning starts: the gains of FBLC with integral action tuned on
    the plain cost, in this run or else in the committed results (from the paper's
    gains, the priced cost stalls at gains far too low; the plain optimum is a
    continuation's first stage)."""
    if "fblc-integral" in rows:
        return rows["fblc-integral"]["gains"]
    path = RESULTS / ("deployable_spec.json" if experiment == "rlc-timevarying"
                      else f"deployable_spec_{experiment}.json")
    doc = json.loads(path.read_text())
    return doc["laws"]["fblc-integral"]["gains"]


def lowest_load(profiles, horizon, points=1001):
    """Each profile's lowest load power over the horizon [W]."""
    ts = jnp.linspace(0.0, horizon, points)
    return np.asarray(jax.vmap(lambda load: jnp.min(jax.vmap(load.power)(ts)))(profiles.load))


def misses(ev, ok, band, lowest, settling=3.0):
    """Why the samples that miss the specification miss it: failed (and of those, on a
    load that goes negative: a regenerating load reverses the inductor current, where
    the RLC's map back divides by it), ended ok but left the band after the settling
    time with a steady state inside it (late), or ended off the band."""
    failed = ev["status"] != ej.Status.OK
    sse = np.asarray(ev["metrics"]["steady_state_error"])
    off = ~failed & (sse > band)
    return dict(failed=int(np.sum(failed)),
                failed_regenerating=int(np.sum(failed & (lowest < 0))),
                late=int(np.sum(~failed & ~off & ~ok)), off=int(np.sum(off)))


def meets(ev, band, settling=3.0):
    m = ev["metrics"]
    return ((ev["status"] == ej.Status.OK) & (np.asarray(m["settling_time"]) <= settling)
            & (np.asarray(m["steady_state_error"]) <= band))


#: from when the cost after the start is counted [s] (the save point at 10 ms): the
#: start's first periods excite the map back's fast mode, which no averaged model follows
AFTER_START = 0.01


def cost_from(sol, problem, j):
    """The trajectory cost accrued from the save point `j` on (the running quadratures
    less their values there, over the rest of the horizon)."""
    later = eqx.tree_at(lambda s: (s.ts, s.quadratures), sol,
                        (sol.ts[j:], {k: v[j:] - v[j] for k, v in sol.quadratures.items()}))
    return float(tn.trajectory_cost(later, problem.weights, problem.scales)[0])


def exact_runs(problem, controller, profiles, n, band, averaged=None):
    """The first `n` profiles in the exact sampled loop, one at a time (its number of
    periods must be concrete): each one's status, whether it meets the specification,
    its trajectory cost (as the averaged evaluation computes it) and the cost from
    `AFTER_START` on, the last also of the `averaged` problem's run (else `nan`)."""
    ts = jnp.linspace(0.0, problem.horizon, 1001)
    j = int(np.searchsorted(np.asarray(ts), AFTER_START))
    status, ok, cost, after, avg_after = [], [], [], [], []
    for i in range(n):
        sol = problem.simulate(controller, profiles[i], ts=ts)
        m = ej.metrics(sol, problem.band)
        ev = dict(status=np.asarray([sol.status]),
                  metrics={k: np.asarray([m[k]]) for k in ("settling_time",
                                                           "steady_state_error")})
        status.append(int(sol.status))
        ok.append(bool(meets(ev, band)[0]))
        cost.append(float(tn.trajectory_cost(sol, problem.weights, problem.scales)[0]))
        after.append(cost_from(sol, problem, j))
        avg_after.append(np.nan if averaged is None else
                         cost_from(averaged.simulate(controller, profiles[i], ts=ts),
                                   problem, j))
    return (np.asarray(status), np.asarray(ok), np.asarray(cost), np.asarray(after),
            np.asarray(avg_after))


def cost_agreement(ex_status, ex_cost, ev, n, avg_cost=None):
    """The exact loop's cost against the averaged model's on the first `n` samples that
    end ok in both: the median and largest relative difference, and how many (against
    `avg_cost` where given, else the averaged evaluation's)."""
    both = (ex_status == ej.Status.OK) & (np.asarray(ev["status"][:n]) == ej.Status.OK)
    if not np.any(both):
        return dict(samples=0, median=None, max=None, over_2pct=None)
    avg = (np.asarray(ev["cost"])[:n] if avg_cost is None else avg_cost)[both]
    rel = np.abs(ex_cost[both] - avg) / np.abs(avg)
    return dict(samples=int(np.sum(both)), median=float(np.median(rel)),
                max=float(np.max(rel)), over_2pct=int(np.sum(rel > 0.02)))


def delay_sensitivity(run, controller, profiles, ex_status, ex_cost, ev, n):
    """On each of the first `n` samples that end ok in both models with costs more than
    2 % apart: the exact loop's cost against the averaged model's, and how far the
    averaged model's own cost moves when its delay is lengthened by half a period (a
    sample whose averaged cost moves by more than the disagreement has no averaged
    delay that would match it)."""
    cost = np.asarray(ev["cost"])[:n]
    both = (ex_status == ej.Status.OK) & (np.asarray(ev["status"][:n]) == ej.Status.OK)
    d = run.digital
    longer = dataclasses.replace(run, digital=dataclasses.replace(
        d, delay=d.delay + 0.5 * d.period))
    ts = jnp.linspace(0.0, run.horizon, 1001)
    out = []
    for i in np.flatnonzero(both & (np.abs(ex_cost / cost - 1) > 0.02)):
        sol = longer.simulate(controller, profiles[int(i)], ts=ts)
        c = float(tn.trajectory_cost(sol, run.weights, run.scales)[0])
        out.append(dict(sample=int(i), exact_vs_averaged=float(ex_cost[i] / cost[i] - 1),
                        half_period_more_delay=float(c / cost[i] - 1)))
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--samples", type=int, default=1000, help="held-out Monte Carlo samples")
    ap.add_argument("--profiles", type=int, default=32,
                    help="training and validation profiles each")
    ap.add_argument("--steps", type=int, default=100, help="L-BFGS steps per tuning")
    ap.add_argument("--exact", type=int, default=32,
                    help="samples of each law also run in the exact sampled loop")
    ap.add_argument("--experiment", default="rlc-timevarying", choices=tuple(LAWS))
    ap.add_argument("--spec-weight", type=float, default=1e4,
                    help="fblc-integral-spec's cost weight on the miss of the specification "
                         "(band_excess)")
    ap.add_argument("--spec-margin", type=float, default=0.5,
                    help="fblc-integral-spec: the fraction of the band kept as margin, the "
                         "excess over band x (1 - margin) priced (default 0.5, the CLI's; "
                         "files of another margin get _margin<M> in their name)")
    ap.add_argument("--laws", nargs="*", default=None,
                    choices=sorted({law for laws in LAWS.values() for law in laws} | {PRICED}),
                    help="default: every law of the experiment")
    ap.add_argument("--handover", type=float, default=None, metavar="WIDTH",
                    help="the FBLC laws with ej.Handover(ej.Proportional(), WIDTH [A]) "
                         "(RLC only; default: the paper's map back)")
    ap.add_argument("--law-update", default="euler",
                    choices=("euler", "implicit", "exponential"),
                    help="how the exact sampled loop's processor advances the law's state "
                         "(ej.Digital.law_update; default euler; files of another get "
                         "_<update> in their name)")
    ap.add_argument("--keep-others", action="store_true",
                    help="keep the rows of the laws not run from the results file already "
                         "there (each row says the commit it was run at)")
    ap.add_argument("--out", default=None,
                    help="default benchmarks/results/deployable_spec.json, "
                         "deployable_spec_generator.json for the generator")
    args = ap.parse_args(argv)
    laws = LAWS[args.experiment] if args.laws is None else args.laws
    stem = "deployable_spec" + ("" if args.experiment == "rlc-timevarying"
                                else f"_{args.experiment}")
    if args.handover is not None and args.experiment != "rlc-timevarying":
        ap.error("--handover serves the RLC's map back only")
    out = args.out or str(RESULTS / (stem + ("_priced" if list(laws) == [PRICED] else "")
                                     + ("" if args.handover is None else "_handover"
                                        if args.handover == 0.05
                                        else f"_handover_{args.handover:g}A")
                                     + ("" if PRICED not in laws or args.spec_margin == 0.5
                                        else f"_margin{args.spec_margin:g}")
                                     + ("" if args.law_update == "euler"
                                        else f"_{args.law_update}")
                                     + ".json"))
    jax.config.update("jax_enable_x64", True)
    # the code's state at the start: the results file this run writes is not part of it
    origin = provenance()

    rows, kept = {}, {}
    if args.keep_others and Path(out).is_file():
        before = json.loads(Path(out).read_text())
        kept = {k: dict(v, git_commit=v.get("git_commit", before["meta"]["git_commit"]))
                for k, v in before["laws"].items() if k not in laws}
    for law in laws:
        cfg, spec, problem, train, val = problem_for(args.experiment, law, args.profiles,
                                                     args.steps, args.spec_weight,
                                                     args.handover, args.spec_margin)
        initial = None
        if law == PRICED:
            initial = priced_start(rows, args.experiment)
            problem = dataclasses.replace(
                problem, controller=problem.controller_with(jnp.asarray(initial)))
        spec_band = float(problem.band)
        plant = problem.plant
        if not rows:
            test = tn.sample_profiles(plant, spec.family, spec.initial, args.samples,
                                      seed=1000)
            test = test.with_plants(tn.plant_spread(plant, args.samples, 0.1, seed=1001))
            lowest = lowest_load(test, problem.horizon)
        start = time.perf_counter()
        res = tn.tune(problem, train, val, options=cfg.options())
        wall = time.perf_counter() - start
        controller = problem.controller_with(jnp.asarray(res.gains))
        run = dataclasses.replace(problem, stability=None, limits=problem.limits.exact())
        start = time.perf_counter()
        ev = evaluate(run, controller, test, n_save=1001)
        mc_wall = time.perf_counter() - start
        ok = meets(ev, spec_band)
        at_start = {}
        if initial is not None:  # the priced row: where it started, on the same samples
            ev0 = evaluate(run, problem.controller_with(jnp.asarray(initial)), test,
                           n_save=1001)
            ok0 = meets(ev0, spec_band)
            at_start = dict(start_share=float(np.mean(ok0)), start_meets=int(np.sum(ok0)),
                            start_misses=misses(ev0, ok0, spec_band, lowest))
        exact = dataclasses.replace(run, digital=dataclasses.replace(
            run.digital, exact=True, law_update=args.law_update))
        ex_status, ex_ok, ex_cost, ex_after, avg_after = exact_runs(
            exact, controller, test, args.exact, spec_band, averaged=run)
        statuses = {ej.status_name(s): int(np.sum(ev["status"] == s))
                    for s in np.unique(ev["status"])}
        rows[law] = dict(
            names=list(problem.gain_names), gains=np.asarray(res.gains).tolist(),
            stop_reason=res.stop_reason, iterations=res.steps, tune_wall_s=wall,
            samples=args.samples, meets=int(np.sum(ok)), share=float(np.mean(ok)),
            statuses=statuses, misses=misses(ev, ok, spec_band, lowest),
            spec_weight=float(cfg.spec_weight), start=initial,
            spec_margin=float(cfg.spec_margin) if law == PRICED else None, **at_start,
            git_commit=origin["git_commit"],
            settling_median=float(np.median(np.asarray(ev["metrics"]["settling_time"]))),
            # over the samples that ended ok (a failed one has no steady state)
            steady_state_error_p99=float(np.quantile(
                np.asarray(ev["metrics"]["steady_state_error"])[ev["status"] == ej.Status.OK],
                0.99)),
            cost_mean=float(np.mean(np.asarray(ev["cost"])[ev["status"] == ej.Status.OK])),
            mc_wall_s=mc_wall,
            exact=dict(samples=args.exact, meets=int(np.sum(ex_ok)),
                       disagree=int(np.sum(ex_ok != ok[:args.exact])),
                       ok=int(np.sum(ex_status == ej.Status.OK)),
                       averaged_ok=int(np.sum(ev["status"][:args.exact] == ej.Status.OK)),
                       ok_disagree=int(np.sum((ex_status == ej.Status.OK)
                                              != (ev["status"][:args.exact] == ej.Status.OK))),
                       law_update=args.law_update,
                       cost=cost_agreement(ex_status, ex_cost, ev, args.exact),
                       # the start's first periods left out (AFTER_START)
                       cost_after_start=dict(
                           cost_agreement(ex_status, ex_after, ev, args.exact, avg_after),
                           from_s=AFTER_START),
                       start_sensitivity=delay_sensitivity(run, controller, test, ex_status,
                                                           ex_cost, ev, args.exact)))
        print(law, rows[law], flush=True)
        # written after every law: a run that is stopped keeps the laws it finished
        doc = dict(experiment=args.experiment, laws=dict(kept, **rows),
                   regenerating_samples=int(np.sum(lowest < 0)),
                   spec=dict(settling_s=3.0, band=spec_band),
                   meta=dict(origin, command="python " + " ".join(sys.argv),
                             profiles=args.profiles, steps=args.steps, samples=args.samples,
                             spec_weight=args.spec_weight, handover=args.handover,
                             spec_margin=args.spec_margin,
                             complete=len(rows) == len(laws)))
        write_json(out, doc)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
