"""The RLC's loop gain at the plant's input: margins of the energy laws, and what an
actuator gain error does to them.

    python benchmarks/loop_margins.py        # writes benchmarks/results/loop_margins.json

For FBLC at the paper's gains, at the gains `energyjax tune` finds on the ideal and on
the deployable problem (read from `benchmarks/results/digital.json`), and with integral
action at the gains the deployable Monte Carlo tuned (`deployable_spec.json`, where it
has them): `ej.loop_gain` at 500, 1 000 and 1 500 W, continuous and with the 10 kHz
digital implementation's delay (150 µs), and its margins (`LoopGain.margins`, Padé order
6). Then the nonlinear check of the gain margin: the plant's input scaled by a factor
k (an actuator gain error: the DC link's voltage off its nominal, a PWM gain), the
controller designed on the unscaled plant, 5 s at 1 kW from 0.1 % below the reference:
how the run ends and where the output is.
"""

import argparse
import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp

import energyjax as ej
from energyjax.io import provenance, write_json

RESULTS = Path(__file__).parent / "results"


class InputGainRLC(ej.InverterRLC):
    """The RLC with its input scaled by `k` (an actuator gain error)."""

    k: float = 1.0

    def __init__(self, k=1.0):
        super().__init__()
        self.k = k

    def g_u(self, x):
        return self.k * super().g_u(x)


def laws():
    """The controllers measured, by name, with where their gains come from."""
    out = {"FBLC, paper's gains": ej.FeedbackLinearization(10.0, 10.0)}
    digital = json.loads((RESULTS / "digital.json").read_text())
    for tag, ideal in (("ideal", True), ("deployable", False)):
        (row,) = [r for r in digital["tuning"] if r["ideal"] == ideal and r["widen"] == 1.0
                  and r["guard"] == (not ideal) and r.get("val_stop", True)]
        out[f"FBLC, tuned ({tag})"] = ej.FeedbackLinearization(*row["gains"])
    spec = RESULTS / "deployable_spec.json"
    if spec.is_file():
        row = json.loads(spec.read_text())["laws"].get("fblc-integral")
        if row is not None:
            g = dict(zip(row["names"], row["gains"]))
            out["FBLC with integral action, tuned (deployable)"] = ej.IntegralAction(
                ej.FeedbackLinearization(g["law.K1"], g["law.K2"]), g["KI"])
    return out


def margins(controller, loads=(500.0, 1000.0, 1500.0)):
    plant = InputGainRLC()
    rows = {}
    for P in loads:
        for name, digital in (("continuous", None), ("10 kHz", ej.Digital(1e-4))):
            lg = ej.loop_gain(plant, ej.ConstantLoad(P), controller, y_ref=80.0,
                              digital=digital)
            rows[f"{P:g} W, {name}"] = lg.margins()
    return rows


def actuator_errors(controller, factors=(0.98, 1.02, 1.05)):
    model = InputGainRLC()
    x0 = model.equilibrium(80.0, 1000.0) * jnp.array([1.0, 0.999])
    u0 = model.steady_input(80.0, 1000.0)
    out = {}
    for k in factors:
        sol = ej.simulate(InputGainRLC(k), ej.ConstantLoad(1000.0), controller, x0, 5.0,
                          y_ref=80.0, u0=u0, model=model, ts=jnp.linspace(0.0, 5.0, 11),
                          quadratures=True)
        out[f"{k:g}"] = dict(status=ej.status_name(sol.status), t_final=float(sol.t_final),
                             y_end=float(sol.y[-1]))
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=str(RESULTS / "loop_margins.json"))
    args = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    rows = {}
    for name, controller in laws().items():
        rows[name] = dict(margins=margins(controller),
                          actuator_gain_error=actuator_errors(controller))
        print(name, rows[name], flush=True)
    doc = dict(laws=rows, meta=dict(provenance(), command="python " + " ".join(sys.argv)))
    write_json(args.out, doc)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
