"""Measure the solver choice for the paper's nine closed loops.

    python benchmarks/solver_choice.py [--out BENCHMARKS_solver.json]

For each loop and solver (Rodas5, the default; Kvaerno5; Tsit5; PIDController rtol = atol = 1e-8 with
error control on the physical states): steps, first-call time (compile + run),
second-call time (run only, a perturbed load so nothing is cached but the
compilation) and the final output.
"""

import argparse
import json
import time

import diffrax as dfx
import jax
import jax.numpy as jnp

import energyjax as ej
from energyjax.io import dumps as strict_dumps  # NaN/inf as null
from energyjax.experiments.paper import PaperConfig, experiments


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    rows = []
    for name, spec in experiments(PaperConfig()).items():
        for label, (controller, u0) in spec["controllers"].items():
            for solver_name, solver in (
                ("rodas5", ej.default_solver()), ("kvaerno5", dfx.Kvaerno5()), ("tsit5", dfx.Tsit5())
            ):
                times = []
                for offset in (0.0, 1e-9):  # same structure: the second call reuses the compile
                    load = spec["load"] + ej.ConstantLoad(offset)
                    start = time.perf_counter()
                    sol = ej.simulate(
                        spec["plant"], load, controller, spec["x0"], spec["horizon"],
                        quadratures=True, y_ref=spec["y_ref"], u0=u0, n_save=2001, solver=solver,
                    )
                    jax.block_until_ready(sol.y)
                    times.append(time.perf_counter() - start)
                row = dict(
                    experiment=name, controller=label, solver=solver_name,
                    status=ej.status_name(sol.status), steps=int(sol.num_steps),
                    rejected=int(sol.num_rejected_steps), first_call_s=times[0],
                    run_s=times[1], y_end=float(jnp.nan_to_num(sol.y[-1], nan=-1.0)),
                )
                rows.append(row)
                print(
                    f"{name:16s} {label:14s} {solver_name:9s} {row['status']:13s} "
                    f"steps {row['steps']:7d} first {times[0]:6.1f} s run {times[1]:7.3f} s",
                    flush=True,
                )
    if args.out:
        with open(args.out, "w") as f:
            f.write(strict_dumps(rows, indent=2))


if __name__ == "__main__":
    main()
