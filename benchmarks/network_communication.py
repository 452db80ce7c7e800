"""Sampled communication on ring4: what the paper's guarantees become when each source's
controller receives its node's draw through a zero-order hold of period T_c.

    python benchmarks/network_communication.py [--periods 0.1,0.5,1,2,5] [--t1 1.0]
        [--out benchmarks/results/network_communication.json]

ring4 (four of the paper's RLC inverters in a ring of 0.2 ohm, 2 uH lines; references 80,
79.6, 80.4, 80 V; loads 800, 1 000, 1 200, 900 W) starts at its steady state and takes a
300 W load step at n3 at 0.1 s (a sigmoid of rate 200/s). Every source runs the same law:
FBLC (K1, K2) = (10, 10) or SMC (M0, M1) = (5.4, 2.9) with a tanh boundary layer of
0.01 W; with ideal communication, and sampled at each period T_c [ms] (`Sampled`).
Reported per run: the solver's result, the worst node's peak voltage error and its
steady-state error (last 10 % of the horizon), and from `Network.law_residual` on 8
points per period: the largest |Q^m| (the estimation error the held draw puts into each
node's energy dynamics) over t > 0.1 s, the fraction of instants where the FBLC theorem's
condition |Q^m| <= K2 |p - p_ref| holds (worst node), and for SMC whether M0 exceeds
max |Q^m| (the reaching bound's premise). The conventional laws (proportional, V-I droop
with R_d = 0.1 ohm) run the same step with ideal communication, for comparison.
"""

import argparse
import json
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

import energyjax as ej
from energyjax.io import dumps, provenance

K1 = K2 = 10.0
M0, M1 = 5.4, 2.9
SAVES = 8


def laws():
    return {
        "fblc": ej.FeedbackLinearization(K1, K2),
        "smc-tanh": ej.SlidingMode(M0, M1, ej.TanhSwitch(0.01)),
        "proportional": ej.Proportional(),
        "droop": ej.VoltageDroop(0.1),
    }


def network(law):
    nodes = ("n1", "n2", "n3", "n4")
    loads = {n: ej.ConstantLoad(p) for n, p in zip(nodes, (800.0, 1000.0, 1200.0, 900.0))}
    loads["n3"] = loads["n3"] + ej.SigmoidStep(300.0, 0.1, 200.0)
    return ej.ring4(controller=law, loads=loads)


def run(name, law, period, t1):
    net = network(law)
    y0 = net.initial_state()
    start = time.perf_counter()
    if period is None:
        sol = ej.simulate(net, y0, t1, ts=jnp.linspace(0.0, t1, 2001))
        held = None
    else:
        sol = ej.simulate(net, y0, t1, communication=ej.Sampled(period * 1e-3),
                          saves_per_period=SAVES)
        held = sol.held
    jax.block_until_ready(sol.ys)
    wall = time.perf_counter() - start
    m = ej.network_metrics(net, sol)["network"]
    row = dict(law=name, period_ms=period, result=m["result"], worst_node=m["worst_node"],
               peak_error_V=m["peak_error"], steady_state_error_V=m["steady_state_error"],
               steps=int(sol.stats["num_steps"]), wall_s=wall)
    if law.uses_energy_map and m["result"] == "ok":
        late = np.asarray(sol.ts) > 0.1
        ts, ys = sol.ts[late], jax.tree.map(lambda a: a[late], sol.ys)
        hs = None if held is None else jax.tree.map(lambda a: a[late], held)
        res = np.asarray(jax.vmap(net.law_residual)(ts, ys, hs))
        q = jax.vmap(net.control_quantities)(ts, ys, hs)
        pe = np.abs(np.asarray(q.p - q.p_ref))
        row["max_abs_Qm"] = float(np.max(np.abs(res)))
        if name == "fblc":
            row["fblc_condition_worst_node"] = float(np.min(np.mean(np.abs(res) <= K2 * pe, 0)))
        else:
            row["M0_exceeds_max_Qm"] = bool(M0 > np.max(np.abs(res)))
    return row


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--periods", default="0.1,0.5,1,2,5", help="T_c values [ms]")
    ap.add_argument("--t1", type=float, default=1.0)
    ap.add_argument("--out", default="benchmarks/results/network_communication.json")
    args = ap.parse_args()
    periods = [float(p) for p in args.periods.split(",")]
    rows = []
    for name, law in laws().items():
        for period in [None] + (periods if law.uses_energy_map else []):
            row = run(name, law, period, args.t1)
            rows.append(row)
            print(json.dumps(row), flush=True)
    meta = dict(provenance(), cpus=os.cpu_count(), command="python " + " ".join(sys.argv))
    with open(args.out, "w") as f:
        f.write(dumps(dict(meta=meta, rows=rows)))
    print("| law | T_c [ms] | result | worst node | peak error [V] | steady-state error [V] "
          "| max abs Q^m | FBLC condition holds | M0 > max abs Q^m |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        fmt = lambda k, f: (f.format(r[k]) if k in r else "–")  # noqa: E731
        print(f"| {r['law']} | {'ideal' if r['period_ms'] is None else r['period_ms']} | "
              f"{r['result']} | {r['worst_node']} | {r['peak_error_V']:.3g} | "
              f"{r['steady_state_error_V']:.3g} | {fmt('max_abs_Qm', '{:.3g}')} | "
              f"{fmt('fblc_condition_worst_node', '{:.1%}')} | {fmt('M0_exceeds_max_Qm', '{}')} |")


if __name__ == "__main__":
    main()
