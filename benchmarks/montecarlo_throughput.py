"""Monte Carlo throughput (issue 5): RLC + FBLC, time-varying load, 10 s.

    python benchmarks/montecarlo_throughput.py --out benchmarks/results/montecarlo_throughput.json

Each N runs in its own process (so that its peak resident memory is its own):
`experiments.montecarlo.run` with the default disturbances, chunks of 128, one
device. Reported: wall time of the evaluation (the first chunk compiles, so it is
also reported without the first chunk), samples per second, peak RSS.
"""

import argparse
import json
import os
import platform
import subprocess
import sys

from energyjax.io import dumps as strict_dumps  # NaN/inf as null

CHILD = r"""
import json, resource, time
from energyjax.experiments import montecarlo as mc
import energyjax as ej
n = {n}
cfg = mc.MonteCarloConfig(experiment="rlc-timevarying", controller="fblc", samples=n, chunk_size=128)
spec = mc.study(cfg.experiment)
inputs, _ = mc.sample(cfg.experiment, mc.default_disturbances(cfg.experiment), n, cfg.seed)
one, _ = mc.sample_function(cfg, spec, mc.controller_for(cfg, spec))
marks = []
def progress(done, total):
    marks.append((done, time.perf_counter()))
start = time.perf_counter()
out = ej.run_chunks(one, inputs, cfg.chunk_size, progress=progress)
wall = time.perf_counter() - start
first_done, first_t = marks[0]
rest = (n - first_done) / (marks[-1][1] - first_t) if n > first_done else float("nan")
print(json.dumps(dict(n=n, wall_s=wall, samples_per_s=n / wall, first_chunk_s=first_t - start,
                      samples_per_s_after_first_chunk=rest,
                      ok=float((out["status"] == 0).mean()),
                      peak_rss_mib=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)))
"""


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="benchmarks/results/montecarlo_throughput.json")
    ap.add_argument("--n", type=int, nargs="*", default=[1000, 10000])
    args = ap.parse_args()
    rows = []
    for n in args.n:
        res = subprocess.run([sys.executable, "-c", CHILD.format(n=n)],
                             capture_output=True, text=True, check=True)
        row = json.loads(res.stdout.strip().splitlines()[-1])
        rows.append(row)
        print(row, flush=True)
    payload = dict(machine=dict(platform=platform.platform(), cpus=os.cpu_count()),
                   command=" ".join(sys.argv), rows=rows)
    with open(args.out, "w") as f:
        f.write(strict_dumps(payload, indent=2))
    print("| N | wall [s] | samples/s | samples/s after the first (compiling) chunk | "
          "first chunk [s] | ok | peak RSS [MiB] |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['n']} | {r['wall_s']:.1f} | {r['samples_per_s']:.0f} | "
              f"{r['samples_per_s_after_first_chunk']:.0f} | {r['first_chunk_s']:.1f} | "
              f"{r['ok']:.3f} | {r['peak_rss_mib']:.0f} |")


if __name__ == "__main__":
    main()
