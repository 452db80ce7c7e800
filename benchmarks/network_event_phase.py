"""One sample of `network_tuned.py`'s test set with its event (the trip or the unplug)
moved across the 1 ms period of the link, under each law: whether a sample's cost is
the law's or the phase at which its event fell between two samples of the link.

    python benchmarks/network_event_phase.py [--results benchmarks/results/network_tuned_256.json]
        [--case ring4-0.05] [--laws droop,tuned] [--sample worst:tuned] [--phases 20]
        [--on-events] [--out benchmarks/results/network_event_phase.json]

`--sample` is a test sample's index, or `worst:LAW` (the sample where LAW's cost in
`--results` is highest). The event starts at `--phases` evenly spaced phases of the
period it fell in (the middle of each of as many slices), its duration kept; every
other draw of the sample (loads, spread, start) is as in the test set. Each law is
evaluated as `network_tuned.py` evaluates it (its cost, horizon and link), the tuned
variants at the gains in `--results`. `--laws` takes several result files' variants
with `FILE:LAW` (e.g. a `--cvar` run's law). `--on-events`: the link also sends at the
event's edges (`Sampled(period, on_events=True)`), not only at its periodic samples.
"""

import argparse
import json

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from network_tuned import CASES, PERIOD, law_network, remedies, scenarios

import energyjax as ej
import energyjax.tuning as tn
from energyjax.io import provenance, write_json


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--results", default="benchmarks/results/network_tuned_256.json")
    ap.add_argument("--case", default="ring4-0.05")
    ap.add_argument("--laws", default="droop,tuned")
    ap.add_argument("--sample", default="worst:tuned")
    ap.add_argument("--phases", type=int, default=20)
    ap.add_argument("--on-events", action="store_true",
                    help="the link also sends at the event's edges (Sampled(..., "
                         "on_events=True))")
    ap.add_argument("--out", default="benchmarks/results/network_event_phase.json")
    args = ap.parse_args()
    jax.config.update("jax_enable_x64", True)

    def rows_of(path):
        with open(path) as fh:
            doc = json.load(fh)
        return doc["meta"], {r["law"]: r for r in doc["rows"] if r["case"] == args.case}

    meta, rows = rows_of(args.results)
    horizon, n_test = meta["horizon"], meta["samples"]
    net = remedies(CASES[args.case])
    test = scenarios(net, n_test, "test", horizon)
    if args.sample.startswith("worst:"):
        cost = rows[args.sample.removeprefix("worst:")]["per_sample"]["cost"]
        sample = max((i for i, c in enumerate(cost) if c is not None), key=lambda i: cost[i])
    else:
        sample = int(args.sample)
    one = test[sample]
    if int(one.kind) == 0:
        raise SystemExit(f"sample {sample} has no event to move")
    t_event, length = float(one.t_event), float(one.t_clear - one.t_event)
    start = np.floor(t_event / PERIOD) * PERIOD
    phase = (np.arange(args.phases) + 0.5) / args.phases
    batch = jax.tree.map(lambda a: jnp.repeat(jnp.asarray(a)[None], args.phases, 0), one)
    batch = eqx.tree_at(lambda s: (s.t_event, s.t_clear), batch,
                        (jnp.asarray(start + phase * PERIOD),
                         jnp.asarray(start + phase * PERIOD + length)))
    prob = tn.NetworkTuningProblem(net, horizon=horizon, communication=ej.Sampled(
                                       PERIOD, on_events=args.on_events), chunk_size=8)
    out = []
    for spec in args.laws.split(","):
        path, _, law = spec.rpartition(":")
        src = rows if not path else rows_of(path)[1]
        row = src[law]
        law_net = law_network(args.case, law, row.get("tuning"), horizon)
        ev = prob.evaluate(batch, law_net)
        out.append(dict(
            law=law, results=path or args.results,
            test_cost=row["per_sample"]["cost"][sample],
            cost=[None if not np.isfinite(c) else float(c) for c in ev["cost"]],
            status=[ej.status_name(int(s)) for s in ev["status"]],
            final_pct=[None if not np.isfinite(f) else float(100 * f) for f in ev["final"]]))
        print(law, np.round(ev["cost"], 4), flush=True)
    doc = dict(meta=dict(provenance(), **vars(args), horizon=horizon, period=PERIOD,
                         command="python benchmarks/network_event_phase.py"),
               case=args.case, sample=sample, event=test.describe(net, sample),
               phase_in_test=(t_event - start) / PERIOD, phases=phase.tolist(), rows=out)
    write_json(args.out, doc, indent=1)


if __name__ == "__main__":
    main()
