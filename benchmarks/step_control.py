"""Step-size controllers compared by their steps at matched accuracy: a measure of work
that the machine's load does not move.

    python benchmarks/step_control.py [--n 512] [--chunk 128] [--seed 2026]
        [--out benchmarks/results/step_control.json]

For each controller (integral-only, diffrax's default; PI with the (pcoeff, icoeff) that
diffrax's documentation suggests for moderately difficult problems: (0.4, 0.3),
(0.3, 0.3), (0.2, 0.4)), all with Rodas5 and error control on every state:

- **scenario**: the work-precision benchmark's loop (`scenario.py`, RLC under FBLC,
  10 s) on `--n` held-out profiles (`--seed`), rtol 1e-2 ... 1e-8, atol = rtol / 100.
  Work is the steps (accepted and rejected) that a chunk of `--chunk` profiles under
  `vmap` runs for, its slowest sample's, per trajectory; error the max |v1 - v1_ref| over
  the first 32 profiles and 201 saves against SciPy Radau at 1e-10 (as
  `work_precision.py` measures it).
- **paper loops**: the nine loops of `energyjax paper`, rtol = atol in 1e-6, 1e-7, 1e-8;
  work is the steps of the one solve, error the max |y - y_ref| over 2 001 saves against
  the same loop at 1e-11 with the integral-only controller.

The table is each PI controller's work relative to the integral-only one's at the same
error (log-log interpolation of work against error over the tolerances, at the errors
the integral controller reaches inside both ranges): below 1 means fewer steps.
"""

import argparse
import json
import sys

import diffrax as dfx
import jax
import numpy as np
import optimistix as optx
import rlc_fblc as rf
import scenario as sc

import energyjax as ej
from energyjax.io import dumps, provenance
from energyjax.experiments.paper import PaperConfig, experiments

CONTROLLERS = {"I": (0.0, 1.0), "PI 0.4/0.3": (0.4, 0.3), "PI 0.3/0.3": (0.3, 0.3),
               "PI 0.2/0.4": (0.2, 0.4)}
SCENARIO_TOLS = (1e-2, 1e-3, 1e-4, 1e-5, 1e-6, 1e-7, 1e-8)
LOOP_TOLS = (1e-6, 1e-7, 1e-8)
MAX_STEPS = 1_000_000  # the references of the stiffest loop take more than the default


def pid(coeffs, rtol, atol):
    p, i = coeffs
    return dfx.PIDController(rtol=rtol, atol=atol, norm=optx.rms_norm, pcoeff=p, icoeff=i)


def scenario_solve(coeffs):
    def one(prof, rtol, atol):
        sol = sc.simulate(prof, pid(coeffs, rtol, atol))
        return sol.y, sol.num_steps, sol.status

    return jax.jit(jax.vmap(one, in_axes=(0, None, None)))


def loop_solve(spec, controller, u0, coeffs):
    def one(tol):
        sol = ej.simulate(spec["plant"], spec["load"], controller, spec["x0"], spec["horizon"],
                          quadratures=True, y_ref=spec["y_ref"], u0=u0, n_save=2001,
                          stepsize_controller=pid(coeffs, tol, tol), max_steps=MAX_STEPS)
        return sol.y, sol.num_steps, sol.status

    return jax.jit(one)


def relative_work(rows, name):
    """`name`'s work over the integral controller's at the integral controller's errors
    (those inside both ranges)."""
    def curve(c):
        pts = sorted((r["error"], r["work"]) for r in rows if r["controller"] == c
                     and r["error"] > 0 and np.isfinite(r["error"]))
        return np.log([p[0] for p in pts]), np.log([p[1] for p in pts])

    ei, wi = curve("I")
    ec, wc = curve(name)
    if len(ec) < 2 or len(ei) < 2:
        return []
    out = []
    for e in ei:
        if max(ei[0], ec[0]) <= e <= min(ei[-1], ec[-1]):
            out.append(float(np.exp(np.interp(e, ec, wc) - np.interp(e, ei, wi))))
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=512)
    ap.add_argument("--chunk", type=int, default=128)
    ap.add_argument("--seed", type=int, default=2026)
    ap.add_argument("--out", default="benchmarks/results/step_control.json")
    args = ap.parse_args()
    jax.config.update("jax_enable_x64", True)
    if args.n % args.chunk:
        sys.exit(f"--n must be a multiple of --chunk ({args.chunk}), got {args.n}")
    result = dict(provenance=provenance(), args=vars(args), scenario=[], loops=[])

    profs = sc.profiles(args.n, seed=args.seed)
    ref, _ = rf.scipy_batch(profs[:32], "Radau", rtol=1e-10, atol=1e-10)
    for name, coeffs in CONTROLLERS.items():
        f = scenario_solve(coeffs)
        for tol in SCENARIO_TOLS:
            y, steps, status = (np.asarray(a) for a in f(profs, tol, tol / 100))
            row = dict(controller=name, rtol=tol, error=float(np.max(np.abs(y[:32] - ref))),
                       mean_steps=float(steps.mean()),
                       work=float(steps.reshape(-1, args.chunk).max(1).mean()),
                       failed=int(np.sum(status != 0)))
            result["scenario"].append(row)
            print(json.dumps(row), flush=True)

    for exp, spec in experiments(PaperConfig()).items():
        for label, (controller, u0) in spec["controllers"].items():
            y_ref, _, ref_status = loop_solve(spec, controller, u0, CONTROLLERS["I"])(1e-11)
            if ej.status_name(ref_status) != "ok":
                sys.exit(f"the reference of {exp} {label} ended {ej.status_name(ref_status)}")
            y_ref = np.asarray(y_ref)
            for name, coeffs in CONTROLLERS.items():
                f = loop_solve(spec, controller, u0, coeffs)
                for tol in LOOP_TOLS:
                    y, steps, status = f(tol)
                    row = dict(loop=f"{exp} {label}", controller=name, rtol=tol,
                               error=float(np.max(np.abs(np.asarray(y) - y_ref))),
                               work=int(steps), status=ej.status_name(status))
                    result["loops"].append(row)
                    print(json.dumps(row), flush=True)

    summary = {}
    print("\nwork relative to integral-only control at the same error (min-max):")
    groups = [("scenario", result["scenario"])] + [
        (loop, [r for r in result["loops"] if r["loop"] == loop])
        for loop in dict.fromkeys(r["loop"] for r in result["loops"])]
    for group, rows in groups:
        summary[group] = {name: relative_work(rows, name) for name in CONTROLLERS if name != "I"}
        cells = [f"{name} " + (f"{min(v):.2f}-{max(v):.2f}" if v else "n/a")
                 for name, v in summary[group].items()]
        print(f"  {group:34s} " + "   ".join(cells))
    result["relative_work"] = summary
    if args.out:
        with open(args.out, "w") as fh:
            fh.write(dumps(result, indent=2))


if __name__ == "__main__":
    main()
