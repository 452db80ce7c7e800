"""The value and gradient of a batch's tracking cost against CasADi's, at matched accuracy:
the quadratures and the sensitivities computed on both sides.

    python benchmarks/gradient_peers.py [--n 512] [--tols 1e-4,1e-5,1e-6,1e-7,1e-8]
        [--ej-tols 1e-2,1e-3,...,1e-8] [--threads N] [--out benchmarks/results/gradient_peers.json]

The benchmark scenario (`scenario.py`: the RLC under FBLC, 10 s, 201 saves) on `--n`
held-out load profiles. The quantity: the mean over the profiles of the tracking cost's
integral at the end, and its gradient in the gains (K1, K2).

Each side in its leanest form for this quantity (no save grid: the final cost only):

- energyjax: `simulate(..., quadratures=True, n_save=2, adjoint=ej.ForwardSensitivity())`,
  the tuner's default gradient (the cost integrals and their sensitivities in both gain
  directions integrated with the state in the Rosenbrock steps, both directions in one
  solve), mapped with `ej.chunked_vmap(..., 128, devices="all")`; PI step control
  (`ej.default_stepsize_controller(rtol, rtol / 100)`). It integrates all seven of the
  loop's cost integrals (`quadratures=True` has no subset), of which the cost reads one.
- CasADi: CVODES over the three states with the tracking integrand alone as a
  quadrature, output at the final time only, and `ca.jacobian` of the cost in the gains
  (CVODES sensitivities, forward or adjoint as CasADi chooses), one `ca.Function` mapped
  over the profiles on `--threads` threads; rtol, rtol / 100.

The reference: CasADi at rtol 1e-10, atol 1e-12. The error: the largest relative error of
the two gradient entries (and, reported beside it, of the value). Wall time: the best of
`--repeats` calls after the first (energyjax's compile not counted; it is reported). The
ratio: CasADi's wall over energyjax's, the latter interpolated log-log at CasADi's error.
"""

import argparse
import json
import os
import time

os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=2")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import rlc_fblc as rf  # noqa: E402
import scenario as sc  # noqa: E402
from work_precision import interpolate  # noqa: E402

import energyjax as ej  # noqa: E402
from energyjax.io import provenance, write_json  # noqa: E402

REF_TOL = 1e-10


def casadi_value_and_grad(n, threads, rtol, atol):
    """The mapped `(cost, d cost / d gains)` of CasADi CVODES, its leanest form here."""
    ca, x, p, t, ode, q = rf.casadi_loop()
    opts = dict(reltol=rtol, abstol=atol, max_num_steps=100_000)
    integ = ca.integrator("F", "cvodes", dict(x=x, p=p, t=t, ode=ode, quad=q), 0.0, [sc.T1],
                          opts)
    X0, P, G = ca.MX.sym("x0", 3), ca.MX.sym("prof", 6), ca.MX.sym("g", 2)
    cost = integ(x0=X0, p=ca.vertcat(P, G))["qf"][-1]
    return ca.Function("vg", [X0, P, G], [cost, ca.jacobian(cost, G)]).map(n, "thread",
                                                                             threads)


def ej_value_and_grad(chunk=128):
    """The jitted mean cost and its gradient in the gains, tolerances traced."""

    def cost(gains, profs, rtol, atol):
        def one(prof):
            sol = ej.simulate(
                ej.InverterRLC(sc.R, sc.L, sc.C), sc.load(prof),
                ej.FeedbackLinearization(gains[0], gains[1]),
                jnp.stack([prof[0] / 79.0, 79.0]), sc.T1, y_ref=sc.V_REF, u0=79.0,
                n_save=2, interactions=False, quadratures=True,
                stepsize_controller=ej.default_stepsize_controller(rtol, atol),
                adjoint=ej.ForwardSensitivity())
            return sol.quadratures["tracking"][-1]

        return jnp.mean(ej.chunked_vmap(one, chunk, devices="all")(profs))

    def value_and_grad(gains, profs, rtol, atol):
        value, grad = jax.vmap(
            lambda t: jax.jvp(lambda g: cost(g, profs, rtol, atol), (gains,), (t,)),
            out_axes=(None, 0))(jnp.eye(gains.shape[0]))
        return value, grad

    return jax.jit(value_and_grad)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=512)
    ap.add_argument("--tols", default="1e-4,1e-5,1e-6,1e-7,1e-8", help="CasADi's rtol")
    ap.add_argument("--ej-tols", default="1e-2,1e-3,1e-4,1e-5,1e-6,1e-7,1e-8",
                    help="energyjax's rtol")
    ap.add_argument("--threads", type=int, default=None,
                    help="CasADi's threads (default: as many as energyjax's XLA devices)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seed", type=int, default=2027)
    ap.add_argument("--out", default="benchmarks/results/gradient_peers.json")
    args = ap.parse_args()
    jax.config.update("jax_enable_x64", True)
    args.threads = args.threads or len(jax.devices())  # both sides on the same cores
    profs = sc.profiles(args.n, seed=args.seed)
    gains = np.array([sc.K1, sc.K2])
    rows = []

    def add(**row):
        rows.append(row)
        print(json.dumps(row), flush=True)

    start = time.perf_counter()
    vg_ref = casadi_value_and_grad(args.n, args.threads, REF_TOL, REF_TOL / 100)
    ref_value, ref_grad = rf.casadi_value_and_grad(vg_ref, profs)
    print(f"reference: CasADi at rtol {REF_TOL:g}, {time.perf_counter() - start:.1f} s: "
          f"{ref_value:.10g}, {ref_grad.tolist()}", flush=True)

    def errors(value, grad):
        grad = np.asarray(grad)
        return (float(np.max(np.abs(grad - ref_grad) / np.abs(ref_grad))),
                float(abs(value - ref_value) / abs(ref_value)))

    fn = ej_value_and_grad()
    p = jnp.asarray(profs)
    g = jnp.asarray(gains)
    start = time.perf_counter()
    compiled = fn.lower(g, p, 1e-6, 1e-8).compile()
    compile_s = time.perf_counter() - start
    jax.block_until_ready(compiled(g, p, 1e-6, 1e-8))  # the first call is slower
    for tol in (float(s) for s in args.ej_tols.split(",")):
        (value, grad), wall = rf.timed(compiled, g, p, tol, tol / 100, repeat=args.repeats)
        g_err, v_err = errors(float(value), grad)
        add(tool="energyjax", rtol=tol, atol=tol / 100, n=args.n, wall_s=wall,
            value=float(value), grad=np.asarray(grad).tolist(), grad_rel_error=g_err,
            value_rel_error=v_err, compile_s=compile_s, devices=len(jax.devices()))
    for tol in (float(s) for s in args.tols.split(",")):
        vg = casadi_value_and_grad(args.n, args.threads, tol, tol / 100)
        (value, grad), wall = rf.timed(rf.casadi_value_and_grad, vg, profs,
                                       repeat=max(1, args.repeats - 1))
        g_err, v_err = errors(value, grad)
        add(tool="casadi", rtol=tol, atol=tol / 100, n=args.n, wall_s=wall, value=value,
            grad=np.asarray(grad).tolist(), grad_rel_error=g_err, value_rel_error=v_err,
            threads=args.threads)

    ours = [(r["grad_rel_error"], r["wall_s"]) for r in rows if r["tool"] == "energyjax"]
    ratios = []
    for r in rows:
        if r["tool"] != "casadi":
            continue
        w = interpolate(ours, r["grad_rel_error"])
        ratios.append(dict(casadi_rtol=r["rtol"], grad_rel_error=r["grad_rel_error"],
                           ratio=None if w is None else r["wall_s"] / w))
        print(f"at a gradient error of {r['grad_rel_error']:.1e} (CasADi rtol {r['rtol']:g}): "
              + ("outside energyjax's range" if w is None else
                 f"energyjax {r['wall_s'] / w:.1f}x CasADi"), flush=True)
    write_json(args.out, dict(meta=dict(provenance(), **vars(args), reference_tol=REF_TOL,
                                        reference_value=ref_value,
                                        reference_grad=ref_grad.tolist(),
                                        command="python benchmarks/gradient_peers.py"),
                              rows=rows, ratios=ratios), indent=1)


if __name__ == "__main__":
    main()
