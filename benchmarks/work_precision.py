"""Work-precision on the benchmark scenario: error against throughput for energyjax's
solvers and the peers over a sweep of tolerances, in one run, on held-out profiles.

    python benchmarks/work_precision.py [--n 10000] [--tols 1e-4,1e-5,1e-6,1e-7,1e-8]
        [--ej-tols 1e-2,1e-3,1e-4,1e-5,1e-6,1e-7,1e-8]
        [--solvers rodas5,rodas5-pooled,rodas5-unrolled,rodas4,rodas3p] [--lanes 64]
        [--peers casadi-lean,casadi,LSODA-lean,LSODA,BDF-lean,BDF,Radau]
        [--peer-n 100] [--ref-n 32] [--seed 2026] [--threads 2] [--controller default|i|pi]
        [--out benchmarks/results/work_precision.json]

The scenario is `scenario.py`'s (the RLC under FBLC, 10 s, 201 saved points), with
profiles drawn from `--seed` (default 2026; the scenario's development runs use seed 0):
`profiles(n, seed)`. The peers run at each `--tols` rtol and energyjax at each
`--ej-tols` one (down to 1e-2: at the same rtol it is 10-100x more accurate than the
peers, so its points must go looser to meet theirs), all with `atol = rtol / 100`.

- energyjax: `simulate` per profile, `chunked_vmap` over one XLA device per core, the
  `--solvers` in turn (`rodas5`: the default solver, a loop over its stages;
  `rodas5-state`, `rodas5-state-pooled`: the same without the cost quadratures, the
  state alone as the lean CasADi integrates it;
  `rodas5-pooled`: the same through `simulate(..., batching=Pooled(...))`, `--lanes` lanes per device refilled
  as profiles end; `rodas5-unrolled`: its stages unrolled; `rodas4`, unrolled; `rodas3p`), `--n`
  profiles; its step-size control `--controller`: `default`
  (`default_stepsize_controller`: diffrax's `PIDController` with `pcoeff=0.2,
  icoeff=0.4`), `i` (integral only, diffrax's default) or `pi` (`pcoeff=0.4,
  icoeff=0.3`, Hairer's PI constants in diffrax's form);
- CasADi CVODES in its leanest form (`casadi-lean`, `rlc_fblc.casadi_lean`: the
  hand-derived closed loop's three states alone, the integrator itself mapped over
  `--threads` threads) and as before (`casadi`, `rlc_fblc.casadi_functions`: with the
  cost quadratures, through an MX function), `--n` profiles. energyjax integrates its
  cost quadratures (and error-controls them) in either comparison;
- SciPy `solve_ivp` (LSODA, BDF, Radau; one process, one core) on the first `--peer-n`
  profiles: its throughput is per trajectory, and so extrapolates to `--n`. With the cost
  quadrature as a fourth state and finite-difference Jacobians (`LSODA`, ...) or in its
  leanest form (`LSODA-lean`, `BDF-lean`, `Radau-lean`: the three states alone and the
  exact Jacobian, `rlc_fblc.scipy_lean`, from CasADi's symbolic AD of the same
  equations, whose import it needs).

Error: the max over the first `--ref-n` profiles and the 201 save points of
|v1 - v1_ref|, the reference being SciPy Radau at rtol = atol = 1e-10. Reported per run:
the error, throughput (trajectories per second), energyjax's steps (accepted and
rejected, over the batch) and µs per step per trajectory per core (wall × cores ÷ total
steps), and the ratio of energyjax's throughput to each peer's at the peer's error
(energyjax's points interpolated log-log, as SciMLBenchmarks does; none outside their
range).
"""

import argparse
import functools
import json
import os
import sys
import time

# One XLA CPU device per core, before JAX starts (as rlc_fblc.py sets it).
os.environ.setdefault(
    "XLA_FLAGS", f"--xla_force_host_platform_device_count={os.cpu_count() or 1}")
import diffrax as dfx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import rlc_fblc as rf
import scenario as sc

import energyjax as ej
from energyjax.io import dumps, provenance

REF_TOL = 1e-10
# rodas5 is `default_solver()`'s, its stages in a loop; rodas5-unrolled unrolls them (the
# run at 4f01a22, when the default unrolled them, called these rodas5 and rodas5-looped)
SOLVERS = {"rodas5": ej.Rodas5,
           "rodas5-unrolled": functools.partial(ej.Rodas5, unroll_stages=True),
           "rodas4": functools.partial(ej.Rodas4, unroll_stages=True),
           "rodas3p": ej.Rodas3P,
           # the default solver through `simulate(..., batching=Pooled(...))`: lanes refilled as profiles end
           "rodas5-pooled": ej.Rodas5,
           # the state alone, without the cost quadratures (`simulate(..., quadratures=False)`),
           # in chunks and pooled
           "rodas5-state": ej.Rodas5,
           "rodas5-state-pooled": ej.Rodas5}
TARGET = (1e-4, 1e-2)  # V: the accuracies the targets are stated at


def controller(kind, rtol, atol):
    if kind == "default":
        return ej.default_stepsize_controller(rtol, atol)
    if kind == "i":  # integral-only control, diffrax's default (energyjax's before PI)
        return dfx.PIDController(rtol=rtol, atol=atol, norm=optx.rms_norm)
    return dfx.PIDController(rtol=rtol, atol=atol, norm=optx.rms_norm, pcoeff=0.4, icoeff=0.3)


def ej_batch(solver_cls, chunk, kind="default", pooled=False, lanes=64, quadratures=True):
    """The jitted batch solve of `solver_cls`, tolerances traced (one compile); `pooled`:
    through `simulate(..., batching=Pooled(...))` with `lanes` lanes per device;
    `quadratures=False`: the state alone."""
    if pooled:
        def batch(profs, rtol, atol):
            sol = sc.simulate_pooled(profs, controller(kind, rtol, atol),
                                    solver_cls(passive=("q", "z")), lanes, devices="all",
                                    quadratures=quadratures)
            return dict(v=sol.y, status=sol.status, steps=sol.num_steps)

        return jax.jit(batch)

    def one(prof, rtol, atol):
        sol = sc.simulate(prof, controller(kind, rtol, atol), solver_cls(passive=("q", "z")),
                          quadratures=quadratures)
        return dict(v=sol.y, status=sol.status, steps=sol.num_steps)

    def batch(profs, rtol, atol):
        return ej.chunked_vmap(lambda p: one(p, rtol, atol), chunk, devices="all")(profs)

    return jax.jit(batch)


def interpolate(points, error):
    """log-log interpolation of throughput at `error` from (error, throughput) points;
    None outside their range."""
    pts = sorted((e, w) for e, w in points if e and np.isfinite(e) and e > 0)
    if len(pts) < 2 or not pts[0][0] <= error <= pts[-1][0]:
        return None
    e, w = np.log([p[0] for p in pts]), np.log([p[1] for p in pts])
    return float(np.exp(np.interp(np.log(error), e, w)))


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=10_000)
    ap.add_argument("--tols", default="1e-4,1e-5,1e-6,1e-7,1e-8")
    ap.add_argument("--ej-tols", default="1e-2,1e-3,1e-4,1e-5,1e-6,1e-7,1e-8")
    ap.add_argument("--solvers", default="rodas5,rodas5-pooled,rodas5-unrolled,rodas4,rodas3p")
    ap.add_argument("--lanes", type=int, default=64)
    ap.add_argument("--peers", default="casadi-lean,casadi,LSODA-lean,LSODA,BDF-lean,BDF,Radau")
    ap.add_argument("--peer-n", type=int, default=100)
    ap.add_argument("--ref-n", type=int, default=32)
    ap.add_argument("--seed", type=int, default=2026)
    ap.add_argument("--chunk", type=int, default=128)
    ap.add_argument("--threads", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--controller", choices=("default", "i", "pi"), default="default")
    ap.add_argument("--out", default="benchmarks/results/work_precision.json")
    args = ap.parse_args()
    jax.config.update("jax_enable_x64", True)
    tols = [float(s) for s in args.tols.split(",")]
    ej_tols = [float(s) for s in args.ej_tols.split(",")]
    profs = sc.profiles(args.n, seed=args.seed)
    cores = len(jax.devices())
    rows = []

    def add(**row):
        rows.append(row)
        print(json.dumps(row), flush=True)

    start = time.perf_counter()
    ref, _ = rf.scipy_batch(profs[: args.ref_n], "Radau", rtol=REF_TOL, atol=REF_TOL)
    print(f"reference: Radau {REF_TOL:g} on {args.ref_n} profiles, "
          f"{time.perf_counter() - start:.1f} s", flush=True)

    for name in args.solvers.split(","):
        p = jnp.asarray(profs)
        start = time.perf_counter()
        fn = ej_batch(SOLVERS[name], args.chunk, args.controller, name.endswith("-pooled"),
                      args.lanes, quadratures="-state" not in name).lower(p, ej_tols[0], ej_tols[0] / 100).compile()
        compile_s = time.perf_counter() - start
        jax.block_until_ready(fn(p, ej_tols[0], ej_tols[0] / 100))  # the first run is slower
        for tol in ej_tols:
            out, wall = rf.timed(fn, p, tol, tol / 100)
            steps = np.asarray(out["steps"])
            add(tool=f"energyjax {name}" + {"default": "", "i": ", I", "pi": ", PI"}[args.controller], n=args.n, rtol=tol, atol=tol / 100, wall_s=wall,
                traj_per_s=args.n / wall, error_V=rf.max_error(out["v"][: args.ref_n], ref),
                ok=int(np.sum(np.asarray(out["status"]) == 0)), steps_total=int(steps.sum()),
                steps_mean=float(steps.mean()), steps_max=int(steps.max()),
                us_per_step_per_core=1e6 * wall * cores / float(steps.sum()),
                compile_s=compile_s, cores=cores)

    for peer in args.peers.split(","):
        for tol in tols:
            if peer in ("casadi", "casadi-lean"):
                lean = peer == "casadi-lean"
                tool = "casadi cvodes, state only" if lean else "casadi cvodes"
                try:
                    fwd = (rf.casadi_lean(args.n, args.threads, rtol=tol, atol=tol / 100) if lean
                           else rf.casadi_functions(args.n, args.threads, rtol=tol,
                                                    atol=tol / 100)[0])
                except ImportError:
                    print("casadi not installed: pip install -e '.[bench]'", flush=True)
                    break
                run = ((lambda f=fwd: (rf.casadi_lean_forward(f, profs), None)) if lean
                       else (lambda f=fwd: rf.casadi_forward(f, profs)))
                try:
                    (v, _), wall = rf.timed(run)
                except RuntimeError as exc:  # a failed sample aborts CasADi's whole batch
                    add(tool=tool, n=args.n, rtol=tol, atol=tol / 100,
                        wall_s=None, traj_per_s=None, error_V=None, failed=str(exc)[:200])
                    continue
                add(tool=tool, n=args.n, rtol=tol, atol=tol / 100, wall_s=wall,
                    traj_per_s=args.n / wall, error_V=rf.max_error(v[: args.ref_n], ref),
                    threads=args.threads)
            else:
                m = max(args.peer_n, args.ref_n)
                method, lean = peer.removesuffix("-lean"), peer.endswith("-lean")
                jac = rf.casadi_jacobian() if lean else None
                start = time.perf_counter()
                if lean:
                    v = np.stack([rf.scipy_lean(p, method, jac, rtol=tol, atol=tol / 100)
                                  for p in profs[:m]])
                else:
                    v, _ = rf.scipy_batch(profs[:m], method, rtol=tol, atol=tol / 100)
                wall = time.perf_counter() - start
                tool = (f"scipy {method}, state only, exact Jacobian" if lean
                        else f"scipy {method}")
                add(tool=tool, n=m, rtol=tol, atol=tol / 100, wall_s=wall,
                    traj_per_s=m / wall, error_V=rf.max_error(v[: args.ref_n], ref),
                    ok=int(np.sum(np.isfinite(v).all(axis=1))))

    ratios = []
    ours = sorted({r["tool"] for r in rows if r["tool"].startswith("energyjax")})
    for r in rows:
        if r["tool"].startswith("energyjax") or not r.get("traj_per_s"):
            continue
        for tool in ours:
            pts = [(o["error_V"], o["traj_per_s"]) for o in rows if o["tool"] == tool]
            w = interpolate(pts, r["error_V"])
            ratios.append(dict(energyjax=tool, peer=r["tool"], peer_rtol=r["rtol"],
                               error_V=r["error_V"], in_target_range=bool(
                                   TARGET[0] <= r["error_V"] <= TARGET[1]),
                               ratio=None if w is None else w / r["traj_per_s"]))
    meta = dict(provenance(), command="python " + " ".join(sys.argv), seed=args.seed,
                ref_n=args.ref_n, reference=f"scipy Radau rtol=atol={REF_TOL:g}",
                cores=cores, threads=args.threads)
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        f.write(dumps(dict(meta=meta, rows=rows, ratios=ratios)))
    report(rows, ratios)
    plot(rows, os.path.splitext(args.out)[0] + ".png")


def report(rows, ratios):
    print("\n| tool | rtol | error [V] | traj/s | mean steps | µs per step per core |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        if r.get("traj_per_s") is None:
            print(f"| {r['tool']} | {r['rtol']:.0e} | failed | | | |")
            continue
        per = r.get("us_per_step_per_core")
        print(f"| {r['tool']} | {r['rtol']:.0e} | {r['error_V']:.2g} | {r['traj_per_s']:.4g} | "
              f"{r.get('steps_mean', ''):{'.1f' if 'steps_mean' in r else ''}} | "
              f"{'' if per is None else format(per, '.2f')} |")
    print("\nenergyjax's throughput over the peer's, at the peer's error "
          "(* in 1e-4 to 1e-2 V):")
    for q in ratios:
        ratio = "outside energyjax's range" if q["ratio"] is None else f"{q['ratio']:.2f}x"
        mark = "*" if q["in_target_range"] else " "
        print(f" {mark} {q['energyjax']:18s} / {q['peer']:14s} rtol {q['peer_rtol']:.0e} "
              f"at {q['error_V']:.2g} V: {ratio}")


def plot(rows, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    for tool in dict.fromkeys(r["tool"] for r in rows):
        pts = sorted((r["error_V"], r["traj_per_s"]) for r in rows
                     if r["tool"] == tool and r.get("traj_per_s") and r.get("error_V"))
        if pts:
            ax.loglog(*zip(*pts), "o-" if tool.startswith("energyjax") else "^--", label=tool)
    ax.axvspan(*TARGET, color="0.92", zorder=0, label="1e-4 to 1e-2 V")
    ax.set_xlabel("max |v1 - v1_ref| [V]")
    ax.set_ylabel("trajectories per second")
    ax.set_title("work-precision, RLC under FBLC, 10 s (2 cores)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


if __name__ == "__main__":
    main()
