"""The cells the crashed run of network_remedies.py finished, from its log (it wrote its
JSON only at the end then; per-sample arrays were not printed). Run from the repository
root: python benchmarks/patches/network_remedies_recover.py; then
python benchmarks/network_remedies.py --resume runs the cells it lacks."""
import ast
import json
import re

line_re = re.compile(r"^(?P<case>\S+)\s+(?P<rest>.*?) ran (?P<ran>\d+)% within 1 % (?P<within>\d+)% "
                     r"worst (?P<worst>\S+) % rms (?P<rms>\S+) mV stops (?P<stops>\{.*?\}) "
                     r"modes (?P<modes>\{.*\}) \((?P<wall>\d+) s\)$")
rows = []
N = 32
for line in open("benchmarks/results/network_remedies.log"):
    m = line_re.match(line.strip())
    if not m:
        continue
    rest = m["rest"].strip()
    comm = "1 ms link" if rest.endswith("1 ms link") else "ideal"
    name = rest[: -len(comm)].strip()
    lit = lambda t: ast.literal_eval(t.replace(": inf", ": 1e999").replace(": nan", ": None"))
    val = lambda t: None if t == "None" else float(t)
    rows.append(dict(case=m["case"], law=name, communication=comm,
                     modes=lit(m["modes"]) if comm == "ideal" else None,
                     wall_s=float(m["wall"]), samples=N,
                     ran=round(int(m["ran"]) / 100 * N) / N,
                     within_1pct=round(int(m["within"]) / 100 * N) / N,
                     worst_final_pct=val(m["worst"]), mean_rms_mV=val(m["rms"]),
                     stops=lit(m["stops"]), recovered_from_log=True))
meta = dict(git_commit="e1011de", git_dirty=True, created="2026-12-24T20:09:27+00:00",
            samples=N, horizon=0.5, seed=0, K1=10.0, K2=10.0, KI=10.0, droop_R=0.02,
            handover_width=0.5, cases="ring4,ring4-0.05,synthetic10",
            command="python benchmarks/network_remedies.py",
            note=("this run crashed at its 49th cell (LLVM could not allocate JIT memory, "
                  "network_remedies.log); its 48 finished cells are recovered from its log "
                  "(counts to 1/32, the rest as printed; no per-sample arrays), the rest run "
                  "with --resume"))
json.dump(dict(meta=meta, rows=rows), open("benchmarks/results/network_remedies.json", "w"), indent=1)
print(len(rows), "cells")
