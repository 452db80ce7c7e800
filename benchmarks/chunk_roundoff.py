"""Do Monte Carlo results depend on the chunk size or the number of devices?

    python benchmarks/chunk_roundoff.py [--experiment rlc-timevarying] [--controller fblc]
        [--samples 8] [--chunks 1,2,3,8,128] [--reference 8] [--devices 1]

Runs `experiments.montecarlo`'s per-sample function over the same `--samples`
samples (seed 3, 51 saved instants) with `energyjax.run_chunks` at every chunk size
of `--chunks`, and compares each with `--reference` on one device, bit for bit. The
row "1, unpadded" evaluates batches of a single sample, as `run_chunks` did before
it gave every device at least two samples. `--devices N` (N > 1) adds the runs
sharded over N CPU devices (the script sets `XLA_FLAGS` itself).
"""

import argparse
import os


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--experiment", default="rlc-timevarying")
    ap.add_argument("--controller", default="fblc")
    ap.add_argument("--samples", type=int, default=8)
    ap.add_argument("--chunks", default="1,2,3,8,128")
    ap.add_argument("--reference", type=int, default=8)
    ap.add_argument("--devices", type=int, default=1)
    args = ap.parse_args()
    if args.devices > 1:
        os.environ["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={args.devices}"

    import equinox as eqx
    import jax
    import numpy as np

    import energyjax as ej
    from energyjax.experiments import montecarlo as mc

    n = args.samples
    cfg = mc.MonteCarloConfig(experiment=args.experiment, controller=args.controller,
                              samples=n, n_save=51)
    spec = mc.study(cfg.experiment)
    inputs, _ = mc.sample(cfg.experiment, mc.default_disturbances(cfg.experiment), n, 3)
    one, _ = mc.sample_function(cfg, spec, mc.controller_for(cfg, spec))
    ref = ej.run_chunks(one, inputs, args.reference)

    def unpadded_width_one():
        arrays, static = eqx.partition(inputs, eqx.is_array)
        compiled, _ = ej.chunk_function(lambda a: one(eqx.combine(a, static)))
        parts = [jax.tree.map(np.asarray,
                              compiled(jax.tree.map(lambda a: a[i:i + 1], arrays)))
                 for i in range(n)]
        return jax.tree.map(lambda *p: np.concatenate(p), *parts)

    runs = [(f"{c}", 1, lambda c=c: ej.run_chunks(one, inputs, c))
            for c in map(int, args.chunks.split(","))]
    runs.append(("1, unpadded", 1, unpadded_width_one))
    if args.devices > 1:
        d = args.devices
        runs += [(f"{c}", d, lambda c=c: ej.run_chunks(one, inputs, c, devices="all"))
                 for c in (d, 2 * d, 4 * d)]
    print(f"{cfg.experiment}, {cfg.controller}, {n} samples; reference chunk "
          f"{args.reference} on one device. Relative difference: per value "
          "|a - b| / |b|; per output |a - b| / max |b| over the batch (the worst output "
          "named)\n\n| chunk size | devices | samples differing | max relative difference "
          "per value | per output | statuses equal | step counts equal |\n"
          "|---|---|---|---|---|---|---|")
    for label, devices, call in runs:
        out = call()
        differing, worst, normwise = set(), 0.0, (0.0, "-")
        for k in ref:
            a = np.asarray(out[k], float).reshape(n, -1)
            b = np.asarray(ref[k], float).reshape(n, -1)
            fin = np.isfinite(a) & np.isfinite(b)
            scale = np.max(np.abs(b[fin]), initial=0.0)
            if scale > 0 and fin.any():
                diff = float(np.max(np.abs(a[fin] - b[fin])))
                normwise = max(normwise, (diff / scale, k))
            for i in range(n):
                if not np.array_equal(a[i], b[i], equal_nan=True):
                    differing.add(i)
                    f = fin[i] & (b[i] != 0)
                    if f.any():
                        worst = max(worst, float(np.max(np.abs(a[i][f] - b[i][f])
                                                        / np.abs(b[i][f]))))
        print(f"| {label} | {devices} | {len(differing)} of {n} | {worst:.2g} | "
              f"{normwise[0]:.2g} ({normwise[1]}) | "
              f"{np.array_equal(out['status'], ref['status'])} | "
              f"{np.array_equal(out['num_steps'], ref['num_steps'])} |", flush=True)


if __name__ == "__main__":
    main()
