"""The exact sampled loop's stability read off its one-period map, against its simulation.

    python benchmarks/sampled_modes.py       # writes benchmarks/results/sampled_modes.json

For FBLC on the RLC (1 kW, 80 V, a one-period delay) at five gain pairs and five sampling
periods: the spectral radius of the one-period map at the operating point
(`ej.sampled_modes`), and how a 0.2 s exact sampled simulation from 0.8 V below the
reference ends (`simulate(..., digital=Digital(period, exact=True))`), the processor
advancing the law's state by explicit Euler. Then at 10 kHz, for the same gain pairs at
four loads from 1 kW down to 30 W, at the paper's gains, the deployable tuning's and two
higher pairs (the map back's mode grows as the current falls), the
same two readings with each of the processor's updates of the law's state
(`Digital(law_update="euler" | "implicit")`).
"""

import argparse
import sys

import jax
import jax.numpy as jnp

import energyjax as ej
from energyjax.io import provenance, write_json

GAINS = ((10.0, 10.0), (9949.0, 3244.0), (19000.0, 5969.0), (1e5, 1e4), (3.616e5, 3.062e4))
PERIODS = (2e-5, 5e-5, 1e-4, 2e-4, 5e-4)
LOADS = (1000.0, 300.0, 100.0, 30.0)
#: the paper's, `energyjax tune`'s deployable default (guarded, explicit Euler), and two
#: higher pairs
LOAD_GAINS = ((10.0, 10.0), (58071.0, 3032.0), (1e5, 1e4), (3.616e5, 3.062e4))
UPDATES = ("euler", "implicit")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="benchmarks/results/sampled_modes.json")
    args = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    plant, load, V = ej.InverterRLC(), ej.ConstantLoad(1000.0), 80.0
    x0 = plant.equilibrium(V, 1000.0) * jnp.array([1.0, 0.99])
    u0 = plant.steady_input(V, 1000.0)
    rows = []
    for gains in GAINS:
        law = ej.FeedbackLinearization(*gains)
        for Ts in PERIODS:
            modes = ej.sampled_modes(plant, load, law, ej.Digital(Ts, law_update="euler"),
                                     y_ref=V)
            sol = ej.simulate(plant, load, law, x0, 0.2, quadratures=True, y_ref=V, u0=u0,
                              ts=jnp.array([0.0, 0.2]),
                              digital=ej.Digital(Ts, exact=True, law_update="euler"))
            row = dict(gains=list(gains), period=Ts,
                       spectral_radius=float(modes.spectral_radius),
                       slowest_rate=float(modes.slowest_rate(Ts)),
                       fixed_point_error=float(modes.fixed_point_error),
                       exact_status=ej.status_name(sol.status), exact_t_final=float(sol.t_final))
            rows.append(row)
            print(row, flush=True)
    by_load = []
    for gains in LOAD_GAINS:
        law = ej.FeedbackLinearization(*gains)
        for power in LOADS:
            x0 = plant.equilibrium(V, power) * jnp.array([1.0, 0.99])
            u0 = plant.steady_input(V, power)
            for update in UPDATES:
                modes = ej.sampled_modes(plant, ej.ConstantLoad(power), law,
                                         ej.Digital(1e-4, law_update=update), y_ref=V)
                sol = ej.simulate(plant, ej.ConstantLoad(power), law, x0, 0.2,
                                  quadratures=True, y_ref=V, u0=u0,
                                  ts=jnp.array([0.0, 0.2]),
                                  digital=ej.Digital(1e-4, exact=True, law_update=update))
                row = dict(gains=list(gains), load=power, law_update=update,
                           spectral_radius=float(modes.spectral_radius),
                           exact_status=ej.status_name(sol.status),
                           exact_t_final=float(sol.t_final))
                by_load.append(row)
                print(row, flush=True)
    write_json(args.out, {"meta": dict(provenance(), command="python " + " ".join(sys.argv)),
                          "rows": rows, "by_load": by_load})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
