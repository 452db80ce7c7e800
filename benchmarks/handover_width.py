"""How wide a hand-over the tuned law wants: the deployable Monte Carlo and the exact
sampled loop at several widths, at the same gains.

    python benchmarks/handover_width.py      # writes benchmarks/results/handover_width.json

FBLC with integral action at the gains tuned with the specification's miss priced and
the 0.05 A hand-over (`deployable_spec_priced_handover_margin0.json`) runs on the same held-out
samples as `deployable_spec.py` (1 000 loads and initial states of the time-varying
RLC's family, seed 1000, on plants within ±10 % of the model, seed 1001), averaged at
10 kHz with a one-period delay and the exact input clip, with
`Handover(Proportional(), width)` at each `--widths`; the first `--exact` samples also in
the exact sampled loop. The RLC's map back has the mode about $-u/(L_1 i_1)$, which
outruns the processor's explicit update of the law's state at light load; the hand-over
scales it by about $i_1^2/(i_1^2 + \\varepsilon^2)$, so a wider one slows it where the
current is small, at the price of the proportional law's share there.
"""

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import energyjax as ej
from energyjax import tuning as tn
from energyjax.experiments.tune import evaluate
from energyjax.io import provenance, write_json

# run as a script, its folder is on the import path
from deployable_spec import PRICED, exact_runs, lowest_load, meets, misses, problem_for

RESULTS = Path(__file__).parent / "results"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--widths", type=float, nargs="+", default=[0.05, 0.5, 1.0, 2.0])
    ap.add_argument("--samples", type=int, default=1000)
    ap.add_argument("--exact", type=int, default=32)
    ap.add_argument("--out", default=str(RESULTS / "handover_width.json"))
    args = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    origin = provenance()
    source = json.loads((RESULTS / "deployable_spec_priced_handover_margin0.json").read_text())
    gains = source["laws"][PRICED]["gains"]
    rows, test, lowest = [], None, None
    for width in args.widths:
        _, spec, problem, _, _ = problem_for("rlc-timevarying", PRICED, 2, 1, 1e4, width)
        if test is None:
            test = tn.sample_profiles(problem.plant, spec.family, spec.initial, args.samples,
                                      seed=1000)
            test = test.with_plants(tn.plant_spread(problem.plant, args.samples, 0.1,
                                                    seed=1001))
            lowest = lowest_load(test, problem.horizon)
        controller = problem.controller_with(jnp.asarray(gains))
        run = dataclasses.replace(problem, stability=None, limits=problem.limits.exact())
        start = time.perf_counter()
        ev = evaluate(run, controller, test, n_save=1001)
        ok = meets(ev, float(problem.band))
        mc_wall = time.perf_counter() - start
        exact = dataclasses.replace(run, digital=dataclasses.replace(run.digital, exact=True))
        start = time.perf_counter()
        ex_status, ex_ok, *_ = exact_runs(exact, controller, test, args.exact,
                                         float(problem.band))
        row = dict(width=width, samples=args.samples, meets=int(np.sum(ok)),
                   share=float(np.mean(ok)),
                   misses=misses(ev, ok, float(problem.band), lowest),
                   settling_median=float(np.median(np.asarray(ev["metrics"]["settling_time"]))),
                   cost_mean=float(np.mean(np.asarray(ev["cost"])[ev["status"] == ej.Status.OK])),
                   exact=dict(samples=args.exact, meets=int(np.sum(ex_ok)),
                              ok=int(np.sum(ex_status == ej.Status.OK)),
                              disagree=int(np.sum(ex_ok != ok[:args.exact])),
                              statuses=[ej.status_name(int(s)) for s in ex_status]),
                   mc_wall_s=mc_wall, exact_wall_s=time.perf_counter() - start)
        rows.append(row)
        print({k: v for k, v in row.items() if k != "exact"}, row["exact"]["ok"],
              row["exact"]["meets"], flush=True)
        write_json(args.out, dict(gains=gains, rows=rows,
                                  meta=dict(origin, command="python " + " ".join(sys.argv),
                                            complete=len(rows) == len(args.widths))))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
