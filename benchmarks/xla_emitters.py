"""Compile and run time of closed-loop solves under XLA's two CPU fusion emitters.

    python benchmarks/xla_emitters.py                     # 2 rounds, both settings each round
    python benchmarks/xla_emitters.py --rounds 3 --out benchmarks/results/xla_emitters.json

XLA's CPU backend emits its fusions through MLIR by default (`--xla_cpu_use_fusion_emitters`,
jaxlib 0.10); `--xla_cpu_use_fusion_emitters=false` goes back to its LLVM IR emitters. The
test suite is almost all compiling, so it runs under the second (`tests/conftest.py`).
Each measurement is a fresh process with no persistent compilation cache; within a round
the settings alternate, so that a noisy machine weighs on both alike. Measured per
process, on the RLC under FBLC (K1 = K2 = 10) with a 1 kW load and a 200 W step at 1 s:

- `trace_lower_s`, `compile_s`: tracing and lowering, then XLA's compile, of one
  unbatched `ej.simulate` (1 s, 11 saved points);
- `batch_first_s`, `batch_run_s`: the first call (compile included) and the best of three
  later calls of a batch of 256 initial states (1 % spread), 5 s, 201 saved points,
  through `ej.Chunks(64)`; every sample must end `ok`;
- `grad_first_s`: the first call of `jax.jacfwd` of a cost of one solve against (K1, K2)
  (what the tuner's forward-mode gradient compiles).
"""

import argparse
import json
import os
import subprocess
import sys

SETTINGS = {"default (MLIR fusion emitters)": "",
            "--xla_cpu_use_fusion_emitters=false": "--xla_cpu_use_fusion_emitters=false"}

CHILD = r"""
import json, time
import diffrax as dfx
import jax, jax.numpy as jnp
jax.config.update("jax_enable_x64", True)
import energyjax as ej
plant, load = ej.InverterRLC(), ej.ConstantLoad(1000.0) + ej.SigmoidStep(200.0, 1.0, 5.0)
x0 = jnp.array([12.8, 79.0])
out = {}

def final(K, adjoint=None):
    s = ej.simulate(plant, load, ej.FeedbackLinearization(K[0], K[1]), x0, 1.0,
                    quadratures=True, y_ref=80.0,
                    u0=79.0, n_save=11, adjoint=adjoint)
    return s.quadratures["tracking"][-1], s.status

t = time.perf_counter()
lowered = jax.jit(lambda K: final(K)[0]).trace(jnp.array([10.0, 10.0])).lower()
out["trace_lower_s"] = time.perf_counter() - t
t = time.perf_counter()
lowered.compile()
out["compile_s"] = time.perf_counter() - t

x0s = x0 * (1 + 0.01 * jax.random.normal(jax.random.PRNGKey(0), (256, 1)))
batch = jax.jit(lambda x: ej.simulate(plant, load, ej.FeedbackLinearization(10.0, 10.0), x, 5.0,
                                      quadratures=True, y_ref=80.0, u0=79.0, n_save=201,
                                      batching=ej.Chunks(64)))
t = time.perf_counter()
sol = jax.block_until_ready(batch(x0s))
out["batch_first_s"] = time.perf_counter() - t
runs = []
for _ in range(3):
    t = time.perf_counter()
    jax.block_until_ready(batch(x0s))
    runs.append(time.perf_counter() - t)
out["batch_run_s"] = min(runs)
out["batch_ok"] = int(jnp.sum(sol.status == ej.Status.OK))
out["batch_steps_mean"] = float(jnp.mean(sol.num_steps))
out["batch_y_end_mean"] = float(jnp.mean(sol.y[:, -1]))

t = time.perf_counter()
g, status = jax.block_until_ready(jax.jacfwd(lambda K: final(K, dfx.ForwardMode()),
                                              has_aux=True)(jnp.array([10.0, 10.0])))
out["grad_first_s"] = time.perf_counter() - t
out["grad"] = [float(v) for v in g]
out["grad_status"] = ej.Status(status).label
assert out["batch_ok"] == 256 and out["grad_status"] == "ok", out  # a failed solve times nothing
print(json.dumps(out))
"""


def measure(flags):
    env = dict(os.environ)
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    env["XLA_FLAGS"] = flags
    done = subprocess.run([sys.executable, "-c", CHILD], env=env, capture_output=True,
                          text=True, check=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--out", default="benchmarks/results/xla_emitters.json")
    args = ap.parse_args(argv)
    from energyjax.io import provenance, write_json

    rows = []
    for r in range(args.rounds):
        for name, flags in SETTINGS.items():
            row = {"round": r, "setting": name, **measure(flags)}
            rows.append(row)
            print(json.dumps(row), flush=True)
    meta = dict(provenance(), command="python " + " ".join(sys.argv))
    write_json(args.out, {"meta": meta, "rows": rows})
    print(f"\n| setting | {' | '.join(k for k in rows[0] if k.endswith('_s'))} |")
    for row in rows:
        print(f"| {row['setting']} | "
              + " | ".join(f"{row[k]:.2f}" for k in row if k.endswith("_s")) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
