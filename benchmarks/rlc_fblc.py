"""energyjax against SciPy and CasADi on the issue-3 scenario (see scenario.py).

    python benchmarks/rlc_fblc.py --out benchmarks/results/rlc_fblc.json

One process, one run. For each tool: wall time of the forward solve of N
trajectories (after compilation, where there is one), its accuracy against a
SciPy Radau reference at rtol = atol = 1e-10 on the first `--n-ref` profiles,
and, for the gradient of the batch tracking cost with respect to (K1, K2), the
value-and-gradient time. energyjax is timed with its defaults (Rodas5, chunked
vmap); compile time and XLA's buffer sizes come from the compiled program.
"""

import argparse
import json
import os
import platform
import resource
import sys
import time

# One XLA CPU device per core, before JAX starts (energyjax.chunked_vmap(devices="all")).
os.environ.setdefault(
    "XLA_FLAGS", f"--xla_force_host_platform_device_count={os.cpu_count() or 1}"
)

import diffrax as dfx
import jax
import jax.numpy as jnp
import numpy as np
from scipy.integrate import solve_ivp

import scenario as sc

import energyjax as ej
from energyjax.io import dumps as strict_dumps  # NaN/inf as null

TS = np.linspace(0.0, sc.T1, sc.N_SAVE)
MAX_ERR = 1e-3  # V: a result whose error exceeds this does not count
TIGHT_RTOL, TIGHT_ATOL = 1e-8, 1e-10
FIXED_X0 = (12.8, 79.0, 79.0)  # the paper's initial state, used for every profile


def peak_rss_mb():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


# -- energyjax --------------------------------------------------------------
def ej_one(prof, gains, fixed_x0=False, unroll=False, adjoint=None):
    x0 = jnp.array(FIXED_X0[:2]) if fixed_x0 else jnp.stack([prof[0] / 79.0, 79.0])
    sol = ej.simulate(
        ej.InverterRLC(sc.R, sc.L, sc.C),
        sc.load(prof),
        ej.FeedbackLinearization(gains[0], gains[1]),
        x0,
        sc.T1,
        quadratures=True, y_ref=sc.V_REF,
        u0=79.0,
        n_save=sc.N_SAVE,
        interactions=False,
        stepsize_controller=ej.default_stepsize_controller(sc.RTOL, sc.ATOL),
        solver=ej.Rodas5(passive=("q", "z"), unroll_stages=unroll),
        adjoint=adjoint,
    )
    return dict(
        v=sol.y, status=sol.status, steps=sol.num_steps, cost=sol.quadratures["tracking"][-1]
    )


def ej_forward(chunk, fixed_x0=False, devices="all", unroll=False):
    gains = jnp.array([sc.K1, sc.K2])
    one = lambda prof: ej_one(prof, gains, fixed_x0, unroll)  # noqa: E731
    return jax.jit(ej.chunked_vmap(one, chunk, devices=devices))


def ej_value_and_grad(chunk):
    def cost(gains, profs):
        out = ej.chunked_vmap(lambda prof: ej_one(prof, gains), chunk)(profs)
        return jnp.mean(out["cost"])

    return jax.jit(jax.value_and_grad(cost))


def ej_value_and_jacfwd(chunk, devices="all"):
    """Forward mode: one tangent per gain, through diffrax's `ForwardMode` adjoint.
    It runs under `pmap` (reverse mode does not), so it uses every core."""

    def cost(gains, profs):
        one = lambda prof: ej_one(prof, gains, adjoint=dfx.ForwardMode())  # noqa: E731
        return jnp.mean(ej.chunked_vmap(one, chunk, devices=devices)(profs)["cost"])

    def value_and_jac(gains, profs):
        tangents = jnp.eye(gains.shape[0])
        return jax.vmap(lambda t: jax.jvp(lambda g: cost(g, profs), (gains,), (t,)),
                        out_axes=(None, 0))(tangents)

    return jax.jit(value_and_jac)


def timed(fn, *args, repeat=1):
    best = np.inf
    for _ in range(repeat):
        start = time.perf_counter()
        out = jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - start)
    return out, best


def compile_stats(fn, *args):
    start = time.perf_counter()
    lowered = fn.lower(*args)
    compiled = lowered.compile()
    seconds = time.perf_counter() - start
    mem = compiled.memory_analysis()
    mb = lambda b: b / 2**20  # noqa: E731
    return compiled, dict(
        compile_s=seconds,
        temp_mb=mb(mem.temp_size_in_bytes),
        argument_mb=mb(mem.argument_size_in_bytes),
        output_mb=mb(mem.output_size_in_bytes),
    )


# -- SciPy ------------------------------------------------------------------
def scipy_solve(prof, method, rtol=sc.RTOL, atol=sc.ATOL, gains=(sc.K1, sc.K2)):
    def f(t, y):
        rates, q = sc.closed_loop(t, y[:3], prof, gains, np)
        return [*rates, q]

    y0 = [*sc.initial_state(prof[None])[0], 0.0]
    sol = solve_ivp(f, (0.0, sc.T1), y0, method=method, t_eval=TS, rtol=rtol, atol=atol)
    if not sol.success or sol.y.shape[1] != len(TS):
        return np.full(len(TS), np.nan), np.nan
    return sol.y[1], sol.y[3, -1]


def scipy_batch(profs, method, **kw):
    v = np.empty((len(profs), len(TS)))
    cost = np.empty(len(profs))
    for k, prof in enumerate(profs):
        v[k], cost[k] = scipy_solve(prof, method, **kw)
    return v, cost


def casadi_jacobian():
    """The closed loop's Jacobian d(rates)/d(i1, v1, u1), exact (CasADi's symbolic AD of
    `scenario.closed_loop`, the same hand-derived equations), as a CasADi function of
    `(t, x, p)` with `p` the profile and the gains."""
    ca, x, p, t, ode, _ = casadi_loop()
    return ca.Function("J", [t, x, p], [ca.jacobian(ode, x)])


def scipy_lean(prof, method, jac, rtol=sc.RTOL, atol=sc.ATOL, gains=(sc.K1, sc.K2)):
    """SciPy's `solve_ivp` in its leanest form here: the three states alone and the exact
    Jacobian `jac` (`casadi_jacobian()`), which LSODA, BDF and Radau take."""
    p = np.concatenate([prof, gains])

    def f(t, y):
        return sc.closed_loop(t, y, prof, gains, np)[0]

    def J(t, y):
        return np.asarray(jac(t, y, p))

    sol = solve_ivp(f, (0.0, sc.T1), sc.initial_state(prof[None])[0], method=method,
                    t_eval=TS, rtol=rtol, atol=atol, jac=J)
    if not sol.success or sol.y.shape[1] != len(TS):
        return np.full(len(TS), np.nan)
    return sol.y[1]


# -- CasADi -----------------------------------------------------------------
def casadi_loop():
    """`(casadi, x, p, t, ode, quad)`: the hand-derived closed loop over CasADi SX, `p` the
    profile's six parameters then the two gains, `quad` the tracking cost's integrand."""
    import casadi as ca

    x = ca.SX.sym("x", 3)
    prof = ca.SX.sym("prof", 6)
    gains = ca.SX.sym("gains", 2)
    t = ca.SX.sym("t")
    rates, q = sc.closed_loop(t, [x[0], x[1], x[2]], [prof[k] for k in range(6)],
                              [gains[0], gains[1]], ca)
    return ca, x, ca.vertcat(prof, gains), t, ca.vertcat(*rates), q


def casadi_functions(n, threads, rtol=sc.RTOL, atol=sc.ATOL, gradient=False):
    ca, x, p, t, ode, q = casadi_loop()
    dae = dict(x=x, p=p, t=t, ode=ode, quad=q)
    opts = dict(reltol=rtol, abstol=atol, max_num_steps=100_000)
    integ = ca.integrator("F", "cvodes", dae, 0.0, list(TS[1:]), opts)
    # Forward pass: voltages on the grid and the final tracking cost.
    X0, P, G = ca.MX.sym("x0", 3), ca.MX.sym("prof", 6), ca.MX.sym("g", 2)
    res = integ(x0=X0, p=ca.vertcat(P, G))
    fwd = ca.Function("fwd", [X0, P, G], [res["xf"][1, :], res["qf"][-1]])
    if not gradient:
        return fwd.map(n, "thread", threads), None
    # Value and gradient by CVODES forward sensitivities in the two gain directions.
    cost = res["qf"][-1]
    vg = ca.Function("vg", [X0, P, G], [cost, ca.jacobian(cost, G)])
    return fwd.map(n, "thread", threads), vg.map(n, "thread", threads)


def casadi_lean(n, threads, rtol=sc.RTOL, atol=sc.ATOL):
    """CasADi CVODES as its expert user writes it for this comparison: the closed loop's
    three states alone (no quadratures, no MX function around the integrator), the
    integrator itself mapped over `n` trajectories on `threads` threads; its outputs are
    the states on the grid."""
    ca, x, p, t, ode, _ = casadi_loop()
    opts = dict(reltol=rtol, abstol=atol, max_num_steps=100_000)
    return ca.integrator("F", "cvodes", dict(x=x, p=p, t=t, ode=ode), 0.0, list(TS[1:]),
                         opts).map(n, "thread", threads)


def casadi_lean_forward(mapped, profs, gains=(sc.K1, sc.K2)):
    """The capacitor voltage on the grid `(n, len(TS))` from `casadi_lean`'s map."""
    x0 = sc.initial_state(profs).T
    p = np.vstack([profs.T, np.tile(np.asarray(gains, float)[:, None], (1, len(profs)))])
    xf = np.asarray(mapped(x0=x0, p=p)["xf"])  # (3, (len(TS) - 1) n), trajectory-major
    return np.concatenate([x0[1][:, None], xf[1].reshape(len(profs), len(TS) - 1)], axis=1)


def casadi_forward(mapped, profs, gains=(sc.K1, sc.K2), x0=None):
    x0 = sc.initial_state(profs).T if x0 is None else x0
    v, cost = mapped(x0, profs.T, np.tile(np.asarray(gains)[:, None], (1, len(profs))))
    v = np.asarray(v).reshape(len(TS) - 1, len(profs), order="F").T
    v = np.concatenate([x0[1][:, None], v], axis=1)
    return v, np.asarray(cost).ravel()


def casadi_value_and_grad(mapped, profs):
    x0 = sc.initial_state(profs).T
    cost, grad = mapped(x0, profs.T, np.tile(np.array([[sc.K1], [sc.K2]]), (1, len(profs))))
    return float(np.mean(np.asarray(cost))), np.asarray(grad).reshape(len(profs), 2).mean(0)


# -- accuracy ---------------------------------------------------------------
def max_error(v, ref):
    m = min(len(v), len(ref))
    err = np.abs(np.asarray(v)[:m] - ref[:m])
    return float(np.nanmax(err)) if np.isfinite(err).all() else float("inf")


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", default=None)
    ap.add_argument("--sizes", default="1,100,1000,10000")
    ap.add_argument("--scipy-sizes", default="1,100,1000", help="LSODA sizes")
    ap.add_argument("--radau-sizes", default="1,100")
    ap.add_argument("--casadi-sizes", default="1,100,1000,10000")
    ap.add_argument("--tight-sizes", default="100,1000",
                    help="sizes for the peers at rtol 1e-8, atol 1e-10")
    ap.add_argument("--collapse-size", type=int, default=256,
                    help="profiles run from the paper's fixed initial state")
    ap.add_argument("--grad-size", type=int, default=1000)
    ap.add_argument("--chunk", type=int, default=128, help="samples per device per chunk")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--n-ref", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--plot", default=None, help="write the log-log plot here")
    args = ap.parse_args()
    ints = lambda s: [int(v) for v in s.split(",") if v]  # noqa: E731
    sizes = ints(args.sizes)
    n_max = max(sizes + ints(args.casadi_sizes) + [args.grad_size])
    profs = sc.profiles(n_max, args.seed)
    report = dict(
        machine=dict(platform=platform.platform(), processor=platform.processor(),
                     cpus=os.cpu_count(), python=platform.python_version(),
                     jax=jax.__version__, devices=str(jax.devices())),
        command=" ".join(sys.argv), chunk=args.chunk, rows=[],
    )
    rows = report["rows"]

    def add(**row):
        if "max_err_v" in row:
            row["counts"] = bool(row["max_err_v"] <= MAX_ERR)
        rows.append(row)
        rate = row.get("traj_per_s")
        print(
            f"{row['tool']:22s} {row['task']:8s} N={row['n']:6d} "
            f"{row['seconds']:9.3f} s  {'' if rate is None else f'{rate:9.1f} traj/s'}  "
            f"err {row.get('max_err_v', float('nan')):.2e}  {row.get('note', '')}",
            flush=True,
        )

    print(f"reference: SciPy Radau rtol=atol=1e-10 on {args.n_ref} profiles", flush=True)
    start = time.perf_counter()
    ref, ref_cost = scipy_batch(profs[: args.n_ref], "Radau", rtol=1e-10, atol=1e-10)
    report["reference_s"] = time.perf_counter() - start

    # energyjax forward: the defaults on every core; on one core (the gradient's
    # baseline); and with the Rodas5 stages unrolled.
    configs = [("energyjax", "all", False, sizes),
               ("energyjax 1 core", None, False, sorted({args.grad_size, max(sizes)})),
               ("energyjax unrolled", "all", True, [max(sizes)])]
    for tool, devices, unroll, ns in configs:
        for n in ns:
            fn = ej_forward(args.chunk, devices=devices, unroll=unroll)
            p = jnp.asarray(profs[:n])
            compiled, stats = compile_stats(fn, p)
            out, seconds = timed(compiled, p, repeat=2)
            status = np.bincount(np.asarray(out["status"]), minlength=6).tolist()
            add(tool=tool, task="forward", n=n, seconds=seconds, traj_per_s=n / seconds,
                max_err_v=max_error(out["v"], ref), steps_mean=float(np.mean(out["steps"])),
                steps_max=int(np.max(out["steps"])), status_counts=status,
                peak_rss_mb=peak_rss_mb(), **stats)

    # energyjax value and gradient
    n = args.grad_size
    p = jnp.asarray(profs[:n])
    g = jnp.array([sc.K1, sc.K2])
    # Reverse mode on one core (it does not run under pmap), forward mode on all;
    # each against the forward pass on the same devices.
    for task, make, baseline, note in (
        ("val+grad", ej_value_and_grad, "energyjax 1 core", "reverse mode, one core"),
        ("val+jvp", ej_value_and_jacfwd, "energyjax", "forward mode, all cores"),
    ):
        compiled, stats = compile_stats(make(args.chunk), g, p)
        (value, grad), seconds = timed(compiled, g, p)
        fwd = next(r for r in rows if r["tool"] == baseline and r["n"] == n)
        add(tool="energyjax", task=task, n=n, seconds=seconds, value=float(value),
            grad=np.asarray(grad).tolist(), ratio_to_forward=seconds / fwd["seconds"],
            note=note, peak_rss_mb=peak_rss_mb(), **stats)

    # SciPy
    for method, ns in (("LSODA", ints(args.scipy_sizes)), ("Radau", ints(args.radau_sizes))):
        for n in ns:
            (v, _), seconds = timed(lambda: scipy_batch(profs[:n], method))
            add(tool=f"scipy {method}", task="forward", n=n, seconds=seconds,
                traj_per_s=n / seconds, max_err_v=max_error(v, ref))

    # CasADi
    try:
        import casadi  # noqa: F401
    except ImportError:
        print("casadi not installed: pip install -e '.[bench]'", flush=True)
    else:
        for n in ints(args.casadi_sizes):
            start = time.perf_counter()
            fwd_map, vg_map = casadi_functions(n, args.threads, gradient=n == args.grad_size)
            build = time.perf_counter() - start
            try:
                (v, _), seconds = timed(lambda: casadi_forward(fwd_map, profs[:n]))
            except RuntimeError as exc:  # a failed sample aborts CasADi's whole batch
                add(tool="casadi cvodes", task="forward", n=n, seconds=float("nan"),
                    note=f"failed: {str(exc).splitlines()[0][:80]}")
                continue
            add(tool="casadi cvodes", task="forward", n=n, seconds=seconds,
                traj_per_s=n / seconds, max_err_v=max_error(v, ref), build_s=build)
            if n == args.grad_size:
                (value, grad), seconds = timed(lambda: casadi_value_and_grad(vg_map, profs[:n]))
                add(tool="casadi cvodes", task="val+grad", n=n, seconds=seconds,
                    value=value, grad=grad.tolist(), note="forward sensitivities")
                # Central finite differences of the same batch cost (4 extra forward solves).
                start = time.perf_counter()
                fd = []
                for k in range(2):
                    costs = []
                    for s in (1, -1):
                        gains = np.array([sc.K1, sc.K2])
                        h = 1e-4 * gains[k]
                        gains[k] += s * h
                        costs.append(np.mean(casadi_forward(fwd_map, profs[:n], gains)[1]))
                    fd.append((costs[0] - costs[1]) / (2 * h))
                _, c0 = casadi_forward(fwd_map, profs[:n])
                seconds = time.perf_counter() - start
                add(tool="casadi cvodes", task="val+fd", n=n, seconds=seconds,
                    value=float(np.mean(c0)), grad=fd, note="central differences")

        # Accuracy-matched: the peers at tolerances tight enough to meet 1e-3 V.
        for n in ints(args.tight_sizes):
            fwd_map, _ = casadi_functions(n, args.threads, TIGHT_RTOL, TIGHT_ATOL)
            (v, _), seconds = timed(lambda: casadi_forward(fwd_map, profs[:n]))
            add(tool="casadi cvodes tight", task="forward", n=n, seconds=seconds,
                traj_per_s=n / seconds, max_err_v=max_error(v, ref),
                note=f"rtol {TIGHT_RTOL:g} atol {TIGHT_ATOL:g}")
    for n in ints(args.tight_sizes):
        if n > 1000:
            continue
        (v, _), seconds = timed(
            lambda: scipy_batch(profs[:n], "LSODA", rtol=TIGHT_RTOL, atol=TIGHT_ATOL))
        add(tool="scipy LSODA tight", task="forward", n=n, seconds=seconds,
            traj_per_s=n / seconds, max_err_v=max_error(v, ref),
            note=f"rtol {TIGHT_RTOL:g} atol {TIGHT_ATOL:g}")

    # The paper's fixed initial state: part of the family collapses.
    n = args.collapse_size
    if n:
        out = ej_forward(args.chunk, fixed_x0=True)(jnp.asarray(profs[:n]))
        report["fixed_x0_v_end"] = np.asarray(out["v"][:, -1]).tolist()
        counts = np.bincount(np.asarray(out["status"]), minlength=6).tolist()
        report["fixed_x0"] = dict(n=n, energyjax_status_counts=counts,
                                  status_names=list(ej.STATUS_NAMES))
        print(f"fixed x0 {FIXED_X0}, N={n}: energyjax status counts {counts}", flush=True)
        try:
            fwd_map, _ = casadi_functions(n, args.threads)
            x0 = np.tile(np.array(FIXED_X0)[:, None], (1, n))
            casadi_forward(fwd_map, profs[:n], x0=x0)
            report["fixed_x0"]["casadi"] = "finished"
        except ImportError:
            pass
        except RuntimeError as exc:
            report["fixed_x0"]["casadi"] = f"aborted: {str(exc).splitlines()[0][:200]}"
        print(f"fixed x0: casadi {report['fixed_x0'].get('casadi')}", flush=True)

    report["ref_cost_mean"] = float(np.mean(ref_cost))
    if args.out:
        os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
        with open(args.out, "w") as f:
            f.write(strict_dumps(report, indent=2))
    summarise(report)
    if args.plot:
        plot(report, args.plot)


def plot(report, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4.2))
    tools = sorted({r["tool"] for r in report["rows"] if r["task"] == "forward"})
    for tool in tools:
        pts = sorted((r["n"], r["seconds"], r.get("counts", True)) for r in report["rows"]
                     if r["tool"] == tool and r["task"] == "forward" and np.isfinite(r["seconds"]))
        if not pts:
            continue
        n, t, ok = zip(*pts)
        label = tool + ("" if all(ok) else " (error > 1e-3 V)")
        ax.loglog(n, t, "o-" if all(ok) else "o--", label=label)
    ax.set_xlabel("trajectories N")
    ax.set_ylabel("wall time of the forward solve [s]")
    ax.set_title("RLC + FBLC, 10 s, rtol 1e-6 / atol 1e-8 unless noted")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def summarise(report):
    rows = report["rows"]
    fwd = {(r["tool"], r["n"]): r for r in rows if r["task"] == "forward" and r.get("traj_per_s")}
    for (tool, n), r in sorted(fwd.items()):
        if tool == "energyjax":
            continue
        ours = fwd.get(("energyjax", n))
        if ours:
            print(f"energyjax / {tool} at N={n}: {ours['traj_per_s'] / r['traj_per_s']:.1f}x")


if __name__ == "__main__":
    main()
