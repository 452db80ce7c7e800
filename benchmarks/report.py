"""Markdown tables from a `rlc_fblc.py` results file.

    python benchmarks/report.py benchmarks/results/rlc_fblc.json
"""

import json
import sys


def fmt(x, digits=3):
    if x is None:
        return ""
    if isinstance(x, float):
        return f"{x:.{digits}g}"
    return str(x)


def main(path):
    r = json.load(open(path))
    rows = r["rows"]
    print(f"Machine: {r['machine']['platform']}, {r['machine']['cpus']} CPUs, "
          f"jax {r['machine']['jax']}, devices {r['machine']['devices']}\n")
    print("| tool | N | wall [s] | traj/s | max error vs reference [V] | counts (≤ 1e-3 V) | "
          "steps mean / max | compile [s] | XLA temp [MiB] |")
    print("|---|---|---|---|---|---|---|---|---|")
    for row in rows:
        if row["task"] != "forward":
            continue
        steps = (f"{row['steps_mean']:.0f} / {row['steps_max']}" if "steps_mean" in row else "")
        print(f"| {row['tool']}{' (' + row['note'] + ')' if row.get('note') else ''} | "
              f"{row['n']} | {fmt(row['seconds'])} | {fmt(row.get('traj_per_s'), 4)} | "
              f"{fmt(row.get('max_err_v'))} | {'yes' if row.get('counts') else 'no'} | {steps} | "
              f"{fmt(row.get('compile_s'))} | {fmt(row.get('temp_mb'))} |")
    print("\n| gradient of the mean tracking cost | N | wall [s] | value | dJ/dK1, dJ/dK2 | "
          "ratio to forward | compile [s] |")
    print("|---|---|---|---|---|---|---|")
    for row in rows:
        if row["task"] == "forward":
            continue
        grad = ", ".join(f"{g:.5g}" for g in row["grad"])
        print(f"| {row['tool']} {row['task']} ({row.get('note', 'reverse mode')}) | {row['n']} | "
              f"{fmt(row['seconds'])} | {row['value']:.6g} | {grad} | "
              f"{fmt(row.get('ratio_to_forward'))} | {fmt(row.get('compile_s'))} |")
    fwd = {(x["tool"], x["n"]): x for x in rows if x["task"] == "forward" and x.get("traj_per_s")}
    print("\n| energyjax (all cores) against | N | ratio of throughputs | peer counts? |")
    print("|---|---|---|---|")
    for (tool, n), x in sorted(fwd.items()):
        ours = fwd.get(("energyjax", n))
        if tool.startswith("energyjax") or not ours:
            continue
        print(f"| {tool}{' (' + x['note'] + ')' if x.get('note') else ''} | {n} | "
              f"{ours['traj_per_s'] / x['traj_per_s']:.2f}x | {'yes' if x.get('counts') else 'no'} |")
    if "fixed_x0" in r:
        fx = r["fixed_x0"]
        counts = ", ".join(f"{name} {c}" for name, c in zip(fx["status_names"],
                                                            fx["energyjax_status_counts"]) if c)
        print(f"\nFrom the paper's fixed initial state, N = {fx['n']}: energyjax {counts}; "
              f"CasADi: {fx.get('casadi')}")
    print(f"\nReference: SciPy Radau at rtol = atol = 1e-10, {r['reference_s']:.0f} s.")


if __name__ == "__main__":
    main(sys.argv[1])
