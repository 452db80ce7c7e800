"""The networked energy law tuned through a 1 ms link, against the paper's law, V–I
droop and the untuned remedies, on the same disturbed samples.

    python benchmarks/network_tuned.py [--cases ring4] [--samples 64] [--train 8]
        [--val 8] [--horizon 0.5] [--steps 10] [--out benchmarks/results/network_tuned.json]
        [--resume] [--tuned-from FILE[:CASE]] [--per-source] [--sparse] [--cvar ALPHA]
        [--nyquist] [--start-from FILE[:CASE]] [--laws paper,droop,remedies,tuned]
        [--on-events] [--tune-handover] [--modes-only]

Cases: `ring4`, `ring4-0.05` (0.05 ohm lines), `synthetic10`, `synthetic100`,
`synthetic100-meshed` (seed 0) and `case33bw` (through pandapower). `--tuned-from
FILE:CASE` takes CASE's tuned gains from FILE for every case instead of tuning (the row
records `tuned_on`). `--per-source` tunes each source's four parameters apart (the
row's law `tuned-per-source`; reverse-mode gradients, as the tuner picks for more than
five parameters). `--slowest R` tunes FBLC's gains as the rates p1, p2 of its error
dynamics (K1 = p1 p2, K2 = p1 + p2), bounded below by R (`NetworkTuningProblem(...,
poles=True)`; the row's law gets `-slowest<R>`). `--cvar ALPHA` tunes the mean of the
worst `1 - ALPHA` of the training samples instead of the mean of all
(`NetworkTuningProblem(..., risk=tuning.CVaR(ALPHA))`, the validation guard under the
same measure; the row's law gets `-cvar<ALPHA>`). `--nyquist` bounds the filter's
bandwidth omega by the link's Nyquist frequency pi/period (3 142 rad/s at 1 ms; the
row's law gets `-nyquist`): a draw held over each period steps at every sample, and a
low-pass above pi/period passes those steps to the law almost whole. `--start-from
FILE[:CASE]` starts the tuning at a row's tuned gains (clipped to 10 % inside the bounds) instead
of the untuned remedies'. `--tune-handover` tunes the handover's width too
(`NetworkTuningProblem(..., tune_handover=True)`; the row's law gets `-width`).
`--on-events` runs every law (and the tuning) through a link
that also sends at each edge of a trip or unplug window (`Sampled(period,
on_events=True)`; the file's `meta.on_events`). `--sparse` solves
the test samples with each law's sparse solver. `--laws` picks the laws run on the test
samples (default the paper's, droop, the remedies untuned and tuned; each remedy alone
or in pairs too: `REMEDIES`).

Per case:

- the law tuned: every source runs integral action around FBLC (`IntegralAction`), its
  draw through a second-order low-pass (`DrawFilter`) and a handover to the
  proportional law near the map back's singularity (`Handover`, 0.5 A); one shared set
  of K1, K2, K_I and the filter's bandwidth omega, tuned with `tuning.tune` (L-BFGS,
  forward sensitivities) on `--train` samples, guarded by `--val` others, from the
  untuned remedies' values (K1 = K2 = 10, K_I = 10/s, omega = 1e4 rad/s);
- the samples (`energyjax.network_scenarios`, seeds 0, 1 and 2 for train, validation
  and test): every node's load steps by up to ±30 % of its load, the sources' R, L, C
  within ±10 %, in two thirds a random line tripped (100×) or a source's node unplugged
  for 0.3 of the horizon, every source started up to ±0.5 V off;
- on the `--samples` test samples, every law through the same link (and, read off the
  model at the undisturbed steady state, its stability, slowest mode and transient
  amplification, `network_modes`): the paper's law
  (FBLC, K1 = K2 = 10, the raw draw and rates), V–I droop (0.02 ohm), the remedies
  untuned and tuned. Per law: the share that ran to the end, the share that ended with
  every node within ±1 % of where it should settle, the worst final deviation, the mean
  and the worst cost among those that ran (`NetworkTuningProblem.evaluate`), and how
  many of the samples it missed (stopped, or ended outside ±1 %) are samples whose event
  leaves a load with no source (`NetworkScenarios.islanded`), which no law can hold.

Each case's tuning is checkpointed (`<out>.<case>.ckpt.json`) and every finished cell
is written at once, and each cell keeps its finished chunks of samples in a folder beside
`--out` (removed once the cell is written), so a killed run resumes (`--resume`) where it
stopped, within a cell too.
"""

import argparse
import json
import os
import shutil
import time

import jax
import numpy as np

import energyjax as ej
import energyjax.tuning as tn
from energyjax.io import provenance, tree_digest, write_json

K1 = K2 = 10.0
KI = 10.0
OMEGA = 1e4
DROOP_R = 0.02
HANDOVER_WIDTH = 0.5
PERIOD = 1e-3

CASES = {
    "ring4": lambda law: ej.ring4(controller=law),
    "ring4-0.05": lambda law: ej.ring4(controller=law, R=0.05),
    "synthetic10": lambda law: ej.synthetic_network(10, seed=0, controller=law),
    "synthetic100": lambda law: ej.synthetic_network(100, seed=0, controller=law),
    "synthetic100-meshed": lambda law: ej.synthetic_network(100, "meshed", seed=0,
                                                            controller=law),
    "case33bw": lambda law: ej.case33bw(controller=law),
}


def remedies(make, omega=OMEGA, integral=True, handover=True):
    """`make`'s network under FBLC (the paper's gains) with the remedies asked for: its
    draw through `DrawFilter(omega)` (none for `omega=None`), `IntegralAction` (K_I) and a
    `Handover` to the proportional law; all three by default (the law tuned here)."""
    law = ej.FeedbackLinearization(K1, K2)
    net = make(ej.IntegralAction(law, KI) if integral else law)
    if omega is not None:
        net = net.with_draw_filter(ej.DrawFilter(omega))
    if handover:
        net = net.with_handover(ej.Handover(ej.Proportional(), HANDOVER_WIDTH))
    return net


#: each remedy alone and in pairs, untuned (`--laws`): `remedies`' arguments
REMEDIES = {
    "filter1e3": dict(omega=1e3, integral=False, handover=False),
    "filter1e4": dict(omega=1e4, integral=False, handover=False),
    "integral": dict(omega=None, integral=True, handover=False),
    "filter-integral": dict(omega=1e4, integral=True, handover=False),
    "handover": dict(omega=None, integral=False, handover=True),
}


#: the seeds of the training, validation and test samples
SEEDS = dict(train=0, val=1, test=2)


def scenarios(net, n, part, horizon):
    """`n` samples of `part` ("train", "val" or "test"), every source up to 0.5 V off."""
    return ej.network_scenarios(net, n, seed=SEEDS[part], horizon=horizon, offset=0.5)


def law_network(case, law, tuning=None, horizon=0.5):
    """`case`'s network under `law` (a row's law of this script): the paper's gains,
    droop, the untuned remedies, or a tuned variant at the gains of its row's `tuning`."""
    make = CASES[case]
    if law == "paper":
        return make(ej.FeedbackLinearization(K1, K2))
    if law == "droop":
        return make(ej.VoltageDroop(DROOP_R))
    if law in REMEDIES:
        return remedies(make, **REMEDIES[law])
    net = remedies(make)
    if law == "remedies":
        return net
    names = tuple(tuning["gains"])  # "K1" or "n1.K1"; "p1" where tuned as rates
    prob = tn.NetworkTuningProblem(net, horizon=horizon, shared="." not in names[0],
                                   tune_filter=True, communication=ej.Sampled(PERIOD),
                                   poles=names[0].endswith("p1"),
                                   tune_handover="width" in names)
    return prob.network_with(np.asarray([tuning["gains"][n] for n in prob.gain_names]))


def modes(net):
    """The law's linearisation at the undisturbed steady state (ideal communication)."""
    try:
        m = ej.network_modes(net)
    except ValueError as e:
        return dict(error=str(e))
    return dict(stable=m.stable, slowest=m.slowest.real, slowest_node=m.slowest_node,
                least_damped=[m.least_damped.real, m.least_damped.imag],
                damping=m.damping, transient_peak=m.transient_peak,
                eigenvector_condition=m.eigenvector_condition,
                held=[list(h) for h in m.held_states])


def events(test, net, row):
    """Each test sample's event in words and the loads it leaves with no source, and
    how many of the samples that stopped or ended outside the band are those."""
    islanded = test.islanded(net)
    status = row["per_sample"]["status"]
    final = row["per_sample"]["final_pct"]
    # a sample that ran with no final deviation (no steady state to settle at: a load
    # left with no source) is missed too
    missed = [i for i, (s, f) in enumerate(zip(status, final))
              if s != "ok" or f is None or f > 1.0]
    return dict(islanded=[list(x) for x in islanded],
                event=[test.describe(net, i) for i in range(len(test))],
                missed=len(missed), missed_islanded=sum(bool(islanded[i]) for i in missed),
                islanding=sum(bool(x) for x in islanded))


def summarise(ev):
    ran = ev["status"] == ej.Status.OK
    inside = ran & (ev["final"] <= 0.01)
    return dict(
        samples=int(ran.size), ran=float(ran.mean()), within_1pct=float(inside.mean()),
        worst_final_pct=float(100 * np.nanmax(ev["final"])) if ran.any() else None,
        mean_cost=float(np.nanmean(ev["cost"])) if ran.any() else None,
        worst_cost=float(np.nanmax(ev["cost"])) if ran.all() else None,
        stops={ej.status_name(int(c)): int(np.sum(ev["status"] == c))
               for c in np.unique(ev["status"]) if c != ej.Status.OK},
        per_sample=dict(status=[ej.status_name(int(s)) for s in ev["status"]],
                        cost=[None if not np.isfinite(c) else float(c) for c in ev["cost"]],
                        final_pct=[None if not np.isfinite(f) else float(100 * f)
                                   for f in ev["final"]]))


def row_from(spec, case, law):
    """The row of `law` for `case` in the results file `spec` ("FILE", or "FILE:CASE" for
    that case's row instead)."""
    path, _, source = spec.partition(":")
    with open(path) as fh:
        return next(r for r in json.load(fh)["rows"]
                    if (r["case"], r["law"]) == (source or case, law))


def refresh_modes(path):
    """Every row's `modes` in the results file `path` read off the model again (the
    file's provenance of that reading under `meta["modes_read"]`)."""
    with open(path) as fh:
        doc = json.load(fh)
    horizon = doc["meta"].get("horizon", 0.5)
    for row in doc["rows"]:
        row["modes"] = modes(law_network(row["case"], row["law"], row.get("tuning"),
                                         horizon))
        print(row["case"], row["law"], {k: row["modes"].get(k) for k in (
            "stable", "slowest", "held", "error")}, flush=True)
    doc["meta"]["modes_read"] = provenance()
    write_json(path, doc, indent=1)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cases", default="ring4")
    ap.add_argument("--samples", type=int, default=64)
    ap.add_argument("--train", type=int, default=8)
    ap.add_argument("--val", type=int, default=8)
    ap.add_argument("--horizon", type=float, default=0.5)
    ap.add_argument("--steps", type=int, default=10, help="tuning iterations at most")
    ap.add_argument("--chunk", type=int, default=8)
    ap.add_argument("--out", default="benchmarks/results/network_tuned.json")
    ap.add_argument("--resume", action="store_true")
    ap.add_argument("--per-source", action="store_true",
                    help="tune every source's K1, K2, K_I and omega apart (the row's law: "
                         "tuned-per-source) instead of one shared set")
    ap.add_argument("--slowest", type=float, default=None, metavar="R",
                    help="tune FBLC's gains as its error dynamics' rates p1, p2, bounded "
                         "below by R [1/s] (NetworkTuningProblem poles=True; the row's law "
                         "gets -slowest<R>)")
    ap.add_argument("--cvar", type=float, default=None, metavar="ALPHA",
                    help="tune the mean of the worst 1 - ALPHA of the training samples "
                         "(tuning.CVaR(ALPHA)) instead of their mean (the row's law gets "
                         "-cvar<ALPHA>)")
    ap.add_argument("--nyquist", action="store_true",
                    help="bound the filter's bandwidth omega by the link's Nyquist frequency "
                         "pi/period (the row's law gets -nyquist)")
    ap.add_argument("--start-from", default=None, metavar="FILE[:CASE]",
                    help="start the tuning at the tuned gains of FILE's row for the case (or "
                         "CASE), each clipped to 10 % inside its bounds (default: the untuned "
                         "remedies' values)")
    ap.add_argument("--tune-handover", action="store_true",
                    help="tune the handover's width with the rest (NetworkTuningProblem "
                         "tune_handover=True, 1e-2 .. 10 A; the row's law gets -width)")
    ap.add_argument("--on-events", action="store_true",
                    help="the link also sends at every edge of a trip or unplug window "
                         "(Sampled(period, on_events=True)), for every law and the tuning")
    ap.add_argument("--sparse", action="store_true",
                    help="solve the test samples with each law's sparse solver "
                         "(Network.sparse_solver; faster from 100 nodes on)")
    ap.add_argument("--tuned-from", default=None, metavar="FILE[:CASE]",
                    help="a results file of this script: take each case's tuned gains from "
                         "it instead of tuning (a larger test set on the same gains); with "
                         ":CASE, that case's gains for every case (the gains carried over "
                         "to networks they were not tuned on)")
    ap.add_argument("--laws", default="paper,droop,remedies,tuned",
                    help="the laws run on the test samples: paper, droop, remedies (the "
                         "three, untuned), tuned, and each remedy alone or in pairs: "
                         + ", ".join(REMEDIES))
    ap.add_argument("--modes-only", action="store_true",
                    help="read every row of --out again off the model (network_modes at "
                         "each law's steady state) and run nothing else")
    args = ap.parse_args()
    jax.config.update("jax_enable_x64", True)
    if args.modes_only:
        return refresh_modes(args.out)
    known = ("paper", "droop", "remedies", "tuned") + tuple(REMEDIES)
    laws_asked = args.laws.split(",")
    if unknown := [n for n in laws_asked if n not in known]:
        ap.error(f"--laws: unknown law(s) {', '.join(unknown)}; expected some of "
                 f"{', '.join(known)}")
    if unknown := [c for c in args.cases.split(",") if c not in CASES]:
        ap.error(f"--cases: unknown case(s) {', '.join(unknown)}; expected some of "
                 f"{', '.join(CASES)}")
    meta = dict(provenance(), **{k: v for k, v in vars(args).items()
                                 if k not in ("resume", "modes_only")},
                K1=K1, K2=K2, KI=KI, omega=OMEGA, droop_R=DROOP_R,
                handover_width=HANDOVER_WIDTH, period=PERIOD,
                command="python benchmarks/network_tuned.py")
    rows = []
    if args.resume and os.path.exists(args.out):
        with open(args.out) as fh:
            done = json.load(fh)
        rows = done["rows"]
        # the runs that wrote the rows already there (each row names its commit)
        meta["resumed"] = done["meta"].get("resumed", []) + [
            {k: v for k, v in done["meta"].items() if k != "resumed"}]

    def save():  # after every cell, atomically; `cases` names every case in the file
        meta["cases"] = ",".join(dict.fromkeys(r["case"] for r in rows))
        write_json(args.out, dict(meta=meta, rows=rows), indent=1)

    comm = ej.Sampled(PERIOD, on_events=args.on_events)
    tuned = ("tuned-per-source" if args.per_source else "tuned") + (
        f"-slowest{args.slowest:g}" if args.slowest else "") + (
        f"-cvar{args.cvar:g}" if args.cvar is not None else "") + (
        "-nyquist" if args.nyquist else "") + ("-width" if args.tune_handover else "")
    for case in args.cases.split(","):
        make = CASES[case]
        # under --nyquist the filter starts inside its bound, at half of it
        net = remedies(make, omega=0.5 * np.pi / PERIOD if args.nyquist else OMEGA)
        prob = tn.NetworkTuningProblem(net, horizon=args.horizon, shared=not args.per_source,
                                       tune_filter=True, communication=comm,
                                       chunk_size=args.chunk,
                                       risk=tn.Mean() if args.cvar is None else tn.CVaR(
                                           args.cvar),
                                       **({} if args.slowest is None else dict(
                                           poles=True, pole_bounds=(args.slowest, 1e4))),
                                       **({} if not args.nyquist else dict(
                                           filter_bounds=(1e2, np.pi / PERIOD))),
                                       tune_handover=args.tune_handover)
        train, val, test = (scenarios(net, n, part, args.horizon) for n, part in (
            (args.train, "train"), (args.val, "val"), (args.samples, "test")))
        tuned_row = next((r for r in rows if (r["case"], r["law"]) == (case, tuned)), None)
        if tuned_row is None and args.tuned_from:
            tuned_row = row_from(args.tuned_from, case, tuned)
            tuned_row = dict(tuned_row, tuning=dict(tuned_row["tuning"],
                                                    tuned_on=tuned_row["case"]))
        initial = None
        if args.start_from:  # another row's tuned gains, each clipped into its bounds
            g = row_from(args.start_from, case, "tuned")["tuning"]["gains"]
            lo, hi = (np.asarray(b) for b in (prob.gain_map.lower, prob.gain_map.upper))
            # a parameter the row did not tune (the handover's width) starts untuned
            own = dict(zip(prob.gain_names, np.asarray(prob.gains()).tolist()))
            initial = np.clip([g.get(n, own[n]) for n in prob.gain_names], lo * 1.1, hi * 0.9)
        if tuned_row is None and "tuned" in laws_asked:
            start = time.perf_counter()
            res = tn.tune(prob, train, val, initial, options=tn.TuneOptions(max_steps=args.steps),
                          checkpoint=args.out.removesuffix(".json") + f".{case}.{tuned}.ckpt.json",
                          resume=args.resume, fingerprint=dict(case=case, **meta),
                          verbose=True)
            tuning = dict(tuned_on=case, gains=dict(zip(res.names, map(float, res.gains))),
                          initial=dict(zip(res.names, map(float, res.initial_gains))),
                          stop_reason=res.stop_reason, steps=res.steps, **res.passes,
                          accepted=[dict(train_cost=h["train_cost"], val_cost=h["val_cost"])
                                    for h in res.history if h["accepted"]],
                          wall_s=time.perf_counter() - start)
            gains = res.gains
        elif tuned_row is not None:
            tuning = tuned_row["tuning"]
            gains = np.asarray([tuning["gains"][n] for n in prob.gain_names])
        laws = {name: law_network(case, name) for name in laws_asked if name != "tuned"}
        if "tuned" in laws_asked:
            laws[tuned] = prob.network_with(gains)
        # which samples: a digest of the test set, to tell two files ran the same ones
        meta.setdefault("test_digest", {})[case] = tree_digest(
            jax.tree.map(np.asarray, test))[:16]
        for name, law_net in laws.items():
            done = next((r for r in rows if (r["case"], r["law"]) == (case, name)), None)
            if done is not None:  # filled in where a row predates a field
                if "modes" not in done:
                    done["modes"] = modes(law_net)
                if "islanded" not in done:
                    done.update(events(test, net, done))
                save()
                continue
            start = time.perf_counter()
            # the sparse solver's pattern is the law's network's (detected at its start)
            solver = law_net.sparse_solver() if args.sparse else None
            # each chunk of samples is kept as it finishes, so a killed cell resumes
            store = args.out.removesuffix(".json") + f".{case}.{name}.chunks"
            ev = prob.evaluate(test, law_net, solver=solver, store=store,
                               progress=lambda d, t: print(f"  {case} {name}: {d}/{t}",
                                                           flush=True))
            row = dict(case=case, law=name, wall_s=time.perf_counter() - start,
                       git_commit=meta["git_commit"], **summarise(ev), modes=modes(law_net))
            row.update(events(test, net, row))
            if name == tuned:
                row["tuning"] = tuning
            rows.append(row)
            save()
            shutil.rmtree(store, ignore_errors=True)
            jax.clear_caches()
            print(case, name, {k: row[k] for k in ("ran", "within_1pct", "worst_final_pct",
                                                  "mean_cost", "worst_cost")}, flush=True)


if __name__ == "__main__":
    main()
