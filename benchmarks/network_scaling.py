"""The cost of a network simulation against its size: dense and sparse Rodas5 against
SciPy's BDF with a sparse Jacobian, at matched accuracy.

    python benchmarks/network_scaling.py [--sizes 10,100,1000] [--kinds radial,meshed]
        [--t1 0.05] [--tols 1e-4,1e-5,1e-6,1e-7,1e-8] [--looser-tols 1e-3,1e-2]
        [--cores 1] [--dense-max 300] [--repeats 3]
        [--out benchmarks/results/network_scaling.json] [--solver rodas5|rodas4] [--unroll-stages]
    python benchmarks/network_scaling.py --profile 1000,radial   # where a SuperLU step goes
    python benchmarks/network_scaling.py --step 1000,meshed [--roots 0,32,64,128]
        # one XLA-LU step alone, per dense root size (best of 7 runs of 50 steps);
        # --parts: also its vector field, Jacobian, factorisation and one solve alone

Seeded synthetic networks (`energyjax.synthetic_network`, seed 0): a source (the paper's
RLC, holding its steady input) at every fifth node, bus capacitors at the others,
100-300 W at every node; meshed networks add n/5 chords. Each starts at its steady state
with every source's voltage 0.05 V below it and runs `t1` seconds.

Per network, each in its own process (so that its peak memory is its own):
- the reference: sparse Rodas5 at rtol = atol = 1e-11;
- energyjax: `simulate(network, ...)` with `Network.sparse_solver()` (the Jacobian's pattern
  detected once, compressed jvps, the LU in XLA: `sparse`), from 100 nodes the same
  with SciPy's SuperLU through a host callback (`superlu`) and, up to `--dense-max`
  nodes, the default dense Rodas5, at each tolerance (rtol = atol) and at the
  `--looser-tols` too: at a tolerance energyjax's error is smaller than BDF's, so
  without them BDF's loosest points would have no energyjax run to be matched with;
- SciPy: `solve_ivp(method="BDF", jac_sparsity=...)` on the same vector field (compiled
  with jax.jit, called from NumPy), the pattern energyjax detected, each of `--tols`.
Each run's process is held to `--cores` cores (default 1, `os.sched_setaffinity`),
energyjax and SciPy alike: BDF runs on one thread, and one network's solve in XLA is
faster on one core than spread over two (its kernels are too small to share).
`--solver rodas4` (6 stages, order 4) and `--unroll-stages` replace energyjax's sparse
Rodas5 (8 stages, order 5, its stages in a loop) in the `sparse` runs and in `--step`;
the reference stays Rodas5.
Reported: the error (max over 11 save times and all nodes of |v - v_ref|), steps (accepted
and rejected; SciPy: its steps and its function evaluations), wall time (the best of
`--repeats` calls after the first; SciPy: the best of as many calls), wall time per
simulated second, µs per step per component (nodes + lines), compile time (the first call
less the best), and the process's peak RSS.
"""

import argparse
import json
import os
import resource
import subprocess
import sys
import time

REF_TOL = 1e-11


SOLVER = dict(name="rodas5", unroll_stages=False)  # set from the command line


def with_solver(base):
    """`base` (a sparse `Rodas5`) as the `--solver` and `--unroll-stages` chosen."""
    import energyjax as ej

    cls = {"rodas5": ej.Rodas5, "rodas4": ej.Rodas4}[SOLVER["name"]]
    return cls(passive=base.passive, sparsity=base.sparsity,
               unroll_stages=SOLVER["unroll_stages"])


def network(n, kind):
    import energyjax as ej

    net = ej.synthetic_network(n, kind, seed=0)
    y0 = net.initial_state()
    return net, dict(y0, x=y0["x"].at[:, 1].add(-0.05))


def one(n, kind, method, tols, t1, ref_path, repeats=1, looser=(), cores=None):
    """Run one method on one network over the tolerances (energyjax's also over
    `looser`); print one JSON row per run."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    import energyjax as ej

    net, y0 = network(n, kind)
    ts = jnp.linspace(0.0, t1, 11)
    components = len(net.nodes) + len(net.line_ends)
    base = dict(n=n, kind=kind, method=method, lines=len(net.line_ends),
                states=sum(int(np.size(v)) for v in y0.values()), components=components,
                cores=cores)
    if method == "sparse":
        base.update(solver=SOLVER["name"], unroll_stages=SOLVER["unroll_stages"])
    ref = None if method == "reference" else np.load(ref_path)
    rows = []

    def err(v):
        return float(np.max(np.abs(np.asarray(v) - ref)))

    if method in ("reference", "sparse", "superlu", "dense"):
        start = time.perf_counter()
        solver = (None if method == "dense" else
                  net.sparse_solver(y0, lu="superlu" if method == "superlu" else "xla"))
        if method == "sparse":
            solver = with_solver(solver)
        detect = time.perf_counter() - start
        solve = jax.jit(lambda y, tol: ej.simulate(
            net, y, t1, ts=ts, stepsize_controller=ej.default_stepsize_controller(tol, tol),
            solver=solver))
        for tol in ([REF_TOL] if method == "reference" else sorted(set(tols) | set(looser),
                                                                   reverse=True)):
            start = time.perf_counter()
            sol = jax.block_until_ready(solve(y0, tol))
            first = time.perf_counter() - start
            wall = float("inf")
            for _ in range(repeats):
                start = time.perf_counter()
                sol = jax.block_until_ready(solve(y0, tol))
                wall = min(wall, time.perf_counter() - start)
            v = jax.vmap(net.voltages)(sol.ys)
            steps = int(sol.stats["num_steps"])
            row = dict(base, tol=tol, status=sol.describe(net), steps=steps, wall_s=wall,
                       compile_s=first - wall, detect_s=detect, wall_per_sim_s=wall / t1,
                       us_per_step_per_component=1e6 * wall / steps / components)
            if solver is not None:
                row.update(nnz=solver.sparsity.nnz, colours=solver.sparsity.n_colours)
            if method == "reference":
                np.save(ref_path, np.asarray(v))
            else:
                row["error_V"] = err(v)
            rows.append(row)
    elif method == "scipy":
        import scipy.integrate
        import scipy.sparse
        from jax.flatten_util import ravel_pytree

        sparsity = net.sparse_solver(y0).sparsity
        flat0, unravel = ravel_pytree(y0)
        # The pattern over the whole state: the stiff block as detected, plus the cost
        # integrals' rows (none here: the sources run no controllers).
        n_s = sparsity.n_stiff
        if flat0.size != n_s:
            raise SystemExit("scipy peer: expected a state with no passive entries")
        pattern = scipy.sparse.csr_matrix(
            (np.ones(sparsity.nnz), (sparsity.rows, sparsity.cols)), shape=(n_s, n_s))
        f = jax.jit(lambda t, s: ravel_pytree(net.vector_field(t, unravel(s)))[0])
        f(0.0, flat0).block_until_ready()

        def fun(t, s):
            return np.asarray(f(t, s))

        # Warm up with SciPy's own argument types (a NumPy float t): no compile is timed.
        scipy.integrate.solve_ivp(fun, (0.0, 1e-6), np.asarray(flat0), method="BDF",
                                  jac_sparsity=pattern)

        for tol in tols:
            wall = float("inf")
            for _ in range(repeats):
                start = time.perf_counter()
                out = scipy.integrate.solve_ivp(fun, (0.0, t1), np.asarray(flat0),
                                                method="BDF", t_eval=np.asarray(ts), rtol=tol,
                                                atol=tol, jac_sparsity=pattern)
                wall = min(wall, time.perf_counter() - start)
            v = np.stack([np.asarray(net.voltages(unravel(jnp.asarray(y)))) for y in out.y.T])
            ok = out.status == 0 and v.shape[0] == ts.size
            rows.append(dict(base, tol=tol, status="ok" if ok else out.message,
                             nfev=int(out.nfev), njev=int(out.njev), nlu=int(out.nlu),
                             steps=None, wall_s=wall, wall_per_sim_s=wall / t1,
                             error_V=err(v) if ok else None))  # BDF reports no step count
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB -> MiB
    for row in rows:
        row["peak_rss_MiB_process"] = peak
        print("ROW " + json.dumps(row), flush=True)


def profile(n, kind, t1, tol=1e-8):
    """Where a sparse step's time goes: the host time inside SuperLU's factorisations and
    solves (timed in the callbacks), per step, against the step's wall time."""
    import jax
    import jax.numpy as jnp

    import energyjax as ej

    net, y0 = network(n, kind)
    solver = net.sparse_solver(y0, lu="superlu")
    lu = solver.sparsity._lu
    spent = {"factorise": 0.0, "solve": 0.0, "calls": 0}
    factors, solve = lu.factors, lu.solve

    def timed_factors(data):
        start = time.perf_counter()
        out = factors(data)
        spent["factorise"] += time.perf_counter() - start
        return out

    def timed_solve(*a, **k):
        start = time.perf_counter()
        out = solve(*a, **k)
        spent["solve"] += time.perf_counter() - start
        spent["calls"] += 1
        return out

    lu.factors, lu.solve = timed_factors, timed_solve  # before the trace binds them
    run = jax.jit(lambda y: ej.simulate(
        net, y, t1, ts=jnp.array([0.0, t1]),
        stepsize_controller=ej.default_stepsize_controller(tol, tol), solver=solver))
    jax.block_until_ready(run(y0))
    spent.update(factorise=0.0, solve=0.0, calls=0)
    start = time.perf_counter()
    sol = jax.block_until_ready(run(y0))
    wall = time.perf_counter() - start
    steps = int(sol.stats["num_steps"])
    ms = 1e3 / steps
    row = dict(n=n, kind=kind, tol=tol, steps=steps, callbacks_per_step=spent["calls"] / steps,
               wall_ms_per_step=wall * ms, factorise_ms_per_step=spent["factorise"] * ms,
               solves_ms_per_step=(spent["solve"] - spent["factorise"]) * ms,
               rest_ms_per_step=(wall - spent["solve"]) * ms)
    print(json.dumps(row))


def step_cost(n, kind, roots, repeats=7, steps=50):
    """One sparse (XLA LU) Rodas5 step alone, `steps` of them in a compiled loop, per
    `dense_root`: the best of `repeats` runs, interleaved, and the compile time."""
    import dataclasses

    import diffrax as dfx
    import jax

    import energyjax as ej

    net, y0 = network(n, kind)
    base = net.sparse_solver(y0)
    term = dfx.ODETerm(lambda t, y, a: net.vector_field(t, y))
    runs = {}
    for root in roots:
        solver = with_solver(ej.Rodas5(
            passive=base.passive, sparsity=dataclasses.replace(base.sparsity, dense_root=root)))

        def loop(y, solver=solver):
            return jax.lax.fori_loop(
                0, steps, lambda i, y: solver.step(term, 0.0, 1e-5, y, None, None, False)[0], y)

        run = jax.jit(loop)
        start = time.perf_counter()
        jax.block_until_ready(run(y0))
        runs[root] = (run, solver.sparsity._lu, time.perf_counter() - start)
    best = {root: float("inf") for root in roots}
    for _ in range(repeats):
        for root, (run, _, _) in runs.items():
            start = time.perf_counter()
            jax.block_until_ready(run(y0))
            best[root] = min(best[root], (time.perf_counter() - start) / steps)
    for root, (run, lu, compile_s) in runs.items():
        print(json.dumps(dict(n=n, kind=kind, solver=SOLVER["name"],
                              unroll_stages=SOLVER["unroll_stages"], dense_root=root, states=lu.n,
                              levels=lu.top, root_states=lu.n - lu.r0,
                              step_ms=best[root] * 1e3, compile_s=compile_s,
                              **kernels(run, y0, steps))))


def step_parts(n, kind, repeats=7, steps=50):
    """A sparse step's parts alone, each `steps` times in a compiled loop (best of
    `repeats`), with the default dense root: one vector-field evaluation, the Jacobian
    (`colours + 1` jvps), the factorisation of W and one solve with it. A Rodas5 step
    takes one Jacobian, one factorisation, 8 evaluations and 8 solves (and a residual
    check of the first solve)."""
    import jax
    import jax.numpy as jnp
    from jax.flatten_util import ravel_pytree

    net, y0 = network(n, kind)
    sp = net.sparse_solver(y0).sparsity
    s0, unravel = ravel_pytree(y0)

    def f(t, s):
        return ravel_pytree(net.vector_field(t, unravel(s)))[0]

    _, _, entries = sp.jacobian(f, 0.0, s0)
    se = sp.stiff_entries
    w = jnp.where(jnp.asarray(sp.rows[se] == sp.cols[se]), 1.0 / 1e-5, 0.0) - entries[se]
    factors = sp.factor(w)
    # Each part feeds a vanishing multiple of its result back into its argument, so
    # that XLA cannot hoist it out of the loop.
    parts = {
        "vector_field": (lambda s: s + 1e-30 * f(0.0, s), s0),
        "jacobian": (lambda s: s + 1e-30 * jnp.sum(sp.jacobian(f, 0.0, s)[2]), s0),
        "factor": (lambda d: d + 1e-30 * sum(jnp.sum(a) for a in jax.tree.leaves(
            sp.factor(d))), w),
        "solve": (lambda r: r + 1e-30 * sp.solve(w, r, factors), s0[:sp.n_stiff]),
    }
    out = {}
    for name, (body, x) in parts.items():
        run = jax.jit(lambda x, body=body: jax.lax.fori_loop(0, steps, lambda i, x: body(x), x))
        jax.block_until_ready(run(x))
        best = float("inf")
        for _ in range(repeats):
            start = time.perf_counter()
            jax.block_until_ready(run(x))
            best = min(best, (time.perf_counter() - start) / steps)
        out[name + "_us"] = best * 1e6
        out[name + "_kernels"] = kernels(run, x, steps)["kernels_per_step"]
    print(json.dumps(dict(n=n, kind=kind, dense_root_states=sp._lu.n - sp._lu.r0, **out)))


def trace_kernels(run, *args):
    """The XLA kernels (thunks) one call of `run(*args)` launches, as the complete events
    of a `jax.profiler` trace named by XLA (fusions, custom calls, loops), not the
    runtime's own spans (ThunkExecutor, PjRt, Python)."""
    import glob
    import gzip
    import tempfile

    import jax

    with tempfile.TemporaryDirectory() as d:
        jax.block_until_ready(run(*args))
        jax.profiler.start_trace(d)
        jax.block_until_ready(run(*args))
        jax.profiler.stop_trace()
        (path,) = glob.glob(os.path.join(d, "**", "*.trace.json.gz"), recursive=True)
        with gzip.open(path) as f:
            events = json.load(f)["traceEvents"]
    own = ("ThunkExecutor", "PjitFunction", "PjRt", "Pjrt", "$", "Slinky", "end:", "Execute",
           "ThreadpoolListener")
    return [e for e in events if e.get("ph") == "X" and not e["name"].startswith(own)
            and "Executable" not in e["name"]]


def kernels(run, y0, steps):
    """The XLA kernels a step launches and their median time, from a trace of one run:
    how much of a step is launch overhead rather than arithmetic."""
    ks = trace_kernels(run, y0)
    n_kernels = len(ks) / steps
    median = sorted(e["dur"] for e in ks)[len(ks) // 2] if ks else 0.0
    return dict(kernels_per_step=n_kernels, median_kernel_us=median)


def interpolate(points, error):
    """log-log interpolation of wall time at `error` from (error, wall) points; None
    outside their range."""
    import numpy as np

    pts = sorted((p for p in points if p[0] and p[0] > 0), key=lambda p: p[0])
    if len(pts) < 2 or not (pts[0][0] <= error <= pts[-1][0]):
        return None
    e, w = np.log([p[0] for p in pts]), np.log([p[1] for p in pts])
    return float(np.exp(np.interp(np.log(error), e, w)))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", default="10,100,1000")
    ap.add_argument("--kinds", default="radial,meshed")
    ap.add_argument("--t1", type=float, default=0.05)
    ap.add_argument("--tols", default="1e-4,1e-5,1e-6,1e-7,1e-8")
    ap.add_argument("--looser-tols", default="1e-3,1e-2",
                    help="energyjax's runs only, beside --tols (empty: none)")
    ap.add_argument("--cores", type=int, default=1,
                    help="cores each run's process is held to (0: all)")
    ap.add_argument("--dense-max", type=int, default=300)
    ap.add_argument("--repeats", type=int, default=3,
                    help="timed calls per run, energyjax and SciPy alike: the best is kept")
    ap.add_argument("--out", default="benchmarks/results/network_scaling.json")
    ap.add_argument("--profile", metavar="N,KIND",
                    help="time a sparse step's parts on one network (e.g. 1000,radial)")
    ap.add_argument("--step", metavar="N,KIND",
                    help="time one XLA-LU step alone per --roots (e.g. 1000,meshed)")
    ap.add_argument("--roots", default="0,32,64,128",
                    help="with --step: the dense_root sizes to time")
    ap.add_argument("--parts", action="store_true",
                    help="with --step: also time the step's parts alone (vector field, "
                         "Jacobian, factorisation, one solve) at the default dense root")
    ap.add_argument("--solver", choices=("rodas5", "rodas4"), default="rodas5",
                    help="energyjax's sparse method (the reference stays Rodas5)")
    ap.add_argument("--unroll-stages", action="store_true",
                    help="energyjax's sparse method with its stages unrolled")
    ap.add_argument("--replot", action="store_true",
                    help="redraw the figure and tables from --out, run nothing")
    ap.add_argument("--one", nargs=3, metavar=("N", "KIND", "METHOD"), help=argparse.SUPPRESS)
    ap.add_argument("--ref", help=argparse.SUPPRESS)
    args = ap.parse_args()
    tols = [float(s) for s in args.tols.split(",")]
    looser = [float(s) for s in args.looser_tols.split(",") if s]
    SOLVER.update(name=args.solver, unroll_stages=args.unroll_stages)
    if args.profile:
        import jax

        jax.config.update("jax_enable_x64", True)
        n, kind = args.profile.split(",")
        profile(int(n), kind, args.t1)
        return
    if args.step:
        import jax

        jax.config.update("jax_enable_x64", True)
        n, kind = args.step.split(",")
        step_cost(int(n), kind, [int(r) for r in args.roots.split(",")])
        if args.parts:
            step_parts(int(n), kind)
        return
    if args.one:
        if args.cores:  # before JAX starts its thread pools
            os.sched_setaffinity(0, set(sorted(os.sched_getaffinity(0))[:args.cores]))
        import jax

        jax.config.update("jax_enable_x64", True)
        n, kind, method = args.one
        one(int(n), kind, method, tols, args.t1, args.ref, args.repeats, looser,
            args.cores or None)
        return
    from energyjax.io import dumps, provenance

    if args.replot:
        with open(args.out) as f:
            rows = json.load(f)["rows"]
        report(rows)
        plot(rows, os.path.splitext(args.out)[0] + ".png")
        return
    rows = []
    ref_dir = os.path.join(os.path.dirname(os.path.abspath(args.out)), "network_scaling_ref")
    os.makedirs(ref_dir, exist_ok=True)
    for n in (int(s) for s in args.sizes.split(",")):
        for kind in args.kinds.split(","):
            ref = os.path.join(ref_dir, f"{kind}-{n}.npy")
            methods = (["reference", "sparse"] + (["superlu"] if n >= 100 else [])
                       + (["dense"] if n <= args.dense_max else []) + ["scipy"])
            for method in methods:
                cmd = [sys.executable, os.path.abspath(__file__), "--one", str(n), kind, method,
                       "--ref", ref, "--t1", str(args.t1), "--tols", args.tols,
                       "--repeats", str(args.repeats), "--solver", args.solver,
                       "--looser-tols", args.looser_tols, "--cores", str(args.cores)]
                cmd += ["--unroll-stages"] if args.unroll_stages else []
                out = subprocess.run(cmd, capture_output=True, text=True, check=False)
                if out.returncode != 0:
                    print(out.stderr[-3000:], file=sys.stderr)
                    raise SystemExit(f"{method} on {kind} N={n} failed")
                for line in out.stdout.splitlines():
                    if line.startswith("ROW "):
                        row = json.loads(line[4:])
                        rows.append(row)
                        print(json.dumps(row), flush=True)
    # The provenance before the output is opened: truncating a tracked file would make
    # the tree read as dirty.
    meta = dict(provenance(), command="python " + " ".join(sys.argv), t1=args.t1,
                reference_tol=REF_TOL, cores=args.cores or None)
    with open(args.out, "w") as f:
        f.write(dumps(dict(meta=meta, rows=rows)))
    report(rows)
    plot(rows, os.path.splitext(args.out)[0] + ".png")


def plot(rows, path):
    """Left: µs per step per component against N (energyjax dense, sparse and SuperLU, at the
    tightest tolerance). Right: work-precision at the largest N (error against wall time
    per simulated second), energyjax sparse against SciPy BDF."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4))
    tol = min(r["tol"] for r in rows if r["method"] != "reference")
    for method, marker in (("dense", "s"), ("sparse", "o"), ("superlu", "x")):
        for kind, ls in (("radial", "-"), ("meshed", "--")):
            pts = sorted((r["n"], r["us_per_step_per_component"]) for r in rows
                         if r["method"] == method and r["kind"] == kind and r["tol"] == tol)
            if pts:
                a.plot(*zip(*pts), ls, marker=marker, label=f"energyjax {method}, {kind}")
    a.set_xscale("log")
    a.set_yscale("log")
    a.set_xlabel("nodes N")
    a.set_ylabel("µs per step per component")
    a.set_title(f"cost of a step (rtol = atol = {tol:g})")
    a.legend(fontsize=8)
    n_max = max(r["n"] for r in rows)
    names = {"sparse": "energyjax sparse Rodas5", "superlu": "energyjax sparse, SuperLU",
             "scipy": "SciPy BDF, jac_sparsity"}
    for method, marker in (("sparse", "o"), ("superlu", "x"), ("scipy", "^")):
        for kind, ls in (("radial", "-"), ("meshed", "--")):
            pts = sorted((r["wall_per_sim_s"], r["error_V"]) for r in rows
                         if r["method"] == method and r["kind"] == kind and r["n"] == n_max
                         and r.get("error_V"))
            if pts:
                name = names[method]
                b.plot(*zip(*pts), ls, marker=marker, label=f"{name}, {kind}")
    b.set_xscale("log")
    b.set_yscale("log")
    b.set_xlabel("wall time per simulated second [s]")
    b.set_ylabel("max |v - v_ref| [V]")
    b.set_title(f"work-precision at N = {n_max}")
    b.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    print(f"wrote {path}")


def report(rows):
    print("| N | kind | method | tol | error [V] | steps | wall per simulated s [s] | "
          "µs per step per component | peak RSS [MiB] |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        if r["method"] == "reference":
            continue
        steps = r["steps"] if r["steps"] is not None else f"{r['nfev']} f-evals"
        per = r.get("us_per_step_per_component")
        print(f"| {r['n']} | {r['kind']} | {r['method']} | {r['tol']:.0e} | "
              f"{r['error_V'] if r['error_V'] is None else format(r['error_V'], '.1e')} | "
              f"{steps} | {r['wall_per_sim_s']:.3g} | {'' if per is None else format(per, '.2f')} | "
              f"{r['peak_rss_MiB_process']:.0f} |")
    print("\nThroughput against SciPy BDF at its accuracy (energyjax interpolated log-log):")
    for key in sorted({(r["n"], r["kind"]) for r in rows}):
        for method in ("sparse", "superlu", "dense"):
            ours = [(r["error_V"], r["wall_s"]) for r in rows
                    if (r["n"], r["kind"]) == key and r["method"] == method]
            if not ours:
                continue
            for r in rows:
                if (r["n"], r["kind"]) == key and r["method"] == "scipy" and r["error_V"]:
                    w = interpolate(ours, r["error_V"])
                    ratio = "outside the range" if w is None else f"{r['wall_s'] / w:.1f}x"
                    print(f"  N={key[0]} {key[1]} {method} at {r['error_V']:.1e} V: {ratio}")


if __name__ == "__main__":
    main()
