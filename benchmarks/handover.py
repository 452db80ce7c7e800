"""Start-ups from rest under the energy laws with a hand-over to the proportional law.

    python benchmarks/handover.py            # writes benchmarks/results/handover.json

The RLC's map back divides by the inductor current, so its energy laws cannot start
with none. Each row starts the nominal RLC with no inductor current, under the
deployable problem's implementation (the law averaged at 10 kHz with a one-period
delay, the rated input clip), from one of:

- `rest`: the capacitor charged to the 80 V reference, a constant load of 1 kW (or a
  light 30 W) from t = 0;
- `discharged`: the capacitor at 1 V, no load until a 1 kW sigmoid step at 1 s;

under FBLC at the paper's gains (10, 10), at the gains tuned on the deployable problem
(the `fblc` row of `deployable_spec.json`), and FBLC with integral action at the gains
tuned with the specification's miss priced (`deployable_spec_priced_margin0.json`), each without a
hand-over and with `ej.Handover(ej.Proportional(), width)` at widths 0.05, 0.5 and 2 A.
Each row records the status, the settling time into ±0.1 V, whether the run meets the
3 s / ±0.1 V specification (ends ok, settles by 3 s, steady-state error within the
band), the undershoot below the reference after the output first enters the band, and
the largest inductor current.
"""

import argparse
import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import energyjax as ej
from energyjax.experiments.presets import study
from energyjax.io import provenance, write_json

RESULTS = Path(__file__).parent / "results"
WIDTHS = (None, 0.05, 0.5, 2.0)
V, BAND, SETTLING, HORIZON = 80.0, 0.1, 3.0, 5.0


def laws():
    """`{name: controller}`: the paper's FBLC and the tuned laws, their gains read from
    the committed results of the deployable Monte Carlo."""
    plain = json.loads((RESULTS / "deployable_spec.json").read_text())["laws"]["fblc"]
    priced = json.loads((RESULTS / "deployable_spec_priced_margin0.json").read_text())
    k1, k2, ki = priced["laws"]["fblc-integral-spec"]["gains"]
    return {"fblc-paper": ej.FeedbackLinearization(10.0, 10.0),
            "fblc-tuned": ej.FeedbackLinearization(*plain["gains"]),
            "fblc-integral-priced": ej.IntegralAction(ej.FeedbackLinearization(k1, k2), ki)}


def starts():
    """`{name: (x0, u0, load)}`."""
    return {"rest-1kW": (jnp.array([0.0, V]), V, ej.ConstantLoad(1000.0)),
            "rest-30W": (jnp.array([0.0, V]), V, ej.ConstantLoad(30.0)),
            "discharged": (jnp.array([0.0, 1.0]), 1.0, ej.SigmoidStep(1000.0, 1.0, 20.0))}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=str(RESULTS / "handover.json"))
    args = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    origin = provenance()
    spec = study("rlc-timevarying")
    plant, limits = spec.plant, spec.limits.exact()
    digital = spec.deployment.digital()
    ts = jnp.linspace(0.0, HORIZON, 2001)

    @jax.jit
    def solve(controller, x0, u0, load, handover):
        return ej.simulate(plant, load, controller, x0, HORIZON,
                           quadratures=True, y_ref=V, u0=u0, ts=ts,
                           limits=limits, digital=digital, handover=handover)

    rows = []
    for law, controller in laws().items():
        for start, (x0, u0, load) in starts().items():
            for width in WIDTHS:
                hand = None if width is None else ej.Handover(ej.Proportional(), width)
                sol = solve(controller, x0, u0, load, hand)
                m = ej.metrics(sol, BAND)
                ok = int(sol.status) == ej.Status.OK
                row = dict(law=law, start=start, width=width,
                           status=ej.status_name(sol.status),
                           t_final=float(sol.t_final),
                           settling_time=float(m["settling_time"]) if ok else None,
                           meets=bool(ok and m["settling_time"] <= SETTLING
                                      and m["steady_state_error"] <= BAND),
                           undershoot=float(m["undershoot"]) if ok else None,
                           max_i=float(np.max(np.asarray(sol.x[:, 0]))) if ok else None)
                rows.append(row)
                print(row, flush=True)
    gains = {k: [float(v) for v in jax.tree.leaves(c)] for k, c in laws().items()}
    write_json(args.out, dict(rows=rows, gains=gains,
                              spec=dict(settling_s=SETTLING, band=BAND, horizon=HORIZON),
                              meta=dict(origin, command="python " + " ".join(sys.argv))))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
