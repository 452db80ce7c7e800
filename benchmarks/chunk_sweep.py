"""Throughput of energyjax's default batched solve against the chunk size.

    python benchmarks/chunk_sweep.py [--n 2000] [--chunks 32,64,128,256]

The issue-3 scenario on every core (`chunked_vmap(devices="all")`); chunk sizes
are per device. Best of two runs after compilation. (The table in BENCHMARKS.md was
measured when the default error control covered the physical states only.)
"""

import argparse
import os

os.environ.setdefault(
    "XLA_FLAGS", f"--xla_force_host_platform_device_count={os.cpu_count() or 1}"
)

import jax.numpy as jnp

import rlc_fblc as bench
import scenario as sc


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=2000)
    ap.add_argument("--chunks", default="32,64,128,256")
    args = ap.parse_args()
    profs = jnp.asarray(sc.profiles(args.n))
    print("| chunk per device | compile [s] | wall [s] | traj/s | XLA temp [MiB] |\n|---|---|---|---|---|")
    for chunk in (int(c) for c in args.chunks.split(",")):
        compiled, stats = bench.compile_stats(bench.ej_forward(chunk), profs)
        _, seconds = bench.timed(compiled, profs, repeat=2)
        print(f"| {chunk} | {stats['compile_s']:.1f} | {seconds:.3f} | {args.n / seconds:.0f} | "
              f"{stats['temp_mb']:.1f} |", flush=True)


if __name__ == "__main__":
    main()
