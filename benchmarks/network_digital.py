"""The networked energy law run digitally at every source: ring4 under FBLC, continuous
against averaged at 10 kHz with a one-period delay, through ideal and sampled links.

    python benchmarks/network_digital.py     # writes benchmarks/results/network_digital.json

ring4 (four of the paper's RLC inverters in a ring of 0.2 Ω lines, each at its own
reference) from its steady state, a 300 W sigmoid load step at n3 at 0.1 s, 1 s
simulated. Each source runs FBLC at the paper's gains (10, 10) or at (1 000, 100); its
law continuous, or averaged (`Network.with_digital(ej.Digital(1e-4))`, the deployable
RLC problem's 10 kHz with a one-period delay, Padé order 2), or averaged with its
sensors filtered at 20 000 rad/s; what it receives from its node ideal or through a 1 ms
sampled link (`ej.Sampled(1e-3)`). Each row: the run's result, the worst node's peak
deviation from its reference, its deviation at the end, and the largest difference of
any node voltage from the continuous law's run on the same link (on the save grid).
"""

import argparse
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import energyjax as ej
from energyjax.io import provenance, write_json

RESULTS = Path(__file__).parent / "results"
GAINS = {"paper": (10.0, 10.0), "fast": (1000.0, 100.0)}
DIGITAL = {"continuous": None, "10kHz": ej.Digital(1e-4),
           "10kHz-filtered": ej.Digital(1e-4, sensor_bandwidth=2e4)}
LINKS = {"ideal": None, "sampled-1ms": ej.Sampled(1e-3)}
HORIZON = 1.0


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=str(RESULTS / "network_digital.json"))
    args = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    origin = provenance()
    rows = []
    for gains, (k1, k2) in GAINS.items():
        base = ej.ring4(controller=ej.FeedbackLinearization(k1, k2))
        base = base.with_load("n3", ej.SigmoidStep(300.0, 0.1, 200.0))
        refs = np.asarray(base.reference_voltages())
        for link, comm in LINKS.items():
            v_cont = None
            for name, dg in DIGITAL.items():
                net = base.with_digital(dg)
                start = time.perf_counter()
                kw = (dict(communication=comm, saves_per_period=1) if comm is not None
                      else dict(ts=jnp.linspace(0.0, HORIZON, 1001)))
                sol = ej.simulate(net, net.initial_state(), HORIZON, **kw)
                v = np.asarray(jax.vmap(net.voltages)(sol.ys))
                wall = time.perf_counter() - start
                if dg is None:
                    v_cont = v
                err = np.abs(v - refs)
                ok = bool(np.all(np.isfinite(v)))
                row = dict(gains=gains, K1=k1, K2=k2, link=link, digital=name,
                           status=ej.status_name(sol.status), t_end=float(sol.t_end),
                           peak_error=float(np.nanmax(err)) if ok else None,
                           final_error=float(np.max(err[-1])) if ok else None,
                           worst_node=base.nodes[int(np.nanargmax(np.nanmax(err, 0)))],
                           vs_continuous=(float(np.nanmax(np.abs(v - v_cont)))
                                          if ok and v_cont is not None
                                          and v.shape == v_cont.shape else None),
                           steps=int(sol.stats["num_steps"]), wall_s=wall)
                rows.append(row)
                print(row, flush=True)
    write_json(args.out, dict(rows=rows, horizon=HORIZON,
                              meta=dict(origin, command="python " + " ".join(sys.argv))))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
