"""The distributed energy law and its remedies on the same disturbed networks: the
paper's law (FBLC fed the draw and its two rates), the draw alone (`Ideal(rates=False)`),
the draw through a second-order low-pass (`DrawFilter`, two bandwidths), integral action
on each source's node voltage (`IntegralAction`, K_I = 10/s; alone and with the
1e4 rad/s filter), the single loop's `Handover` at every source (the proportional law
where the inductor current nears zero, 0.5 A wide; with the paper's law, and with the
filter and integral action), and V–I droop,
each with ideal communication and through a 1 ms link (`Sampled`).

    python benchmarks/network_remedies.py [--samples 32] [--horizon 0.5]
        [--cases ring4,ring4-0.05,synthetic10] [--out benchmarks/results/network_remedies.json]
        [--resume] [--modes-only]

Per case and law:

- read off the model at the steady state (`ej.network_modes`, ideal communication): stable
  or not, the slowest mode and the transient amplification of the node voltages (V/V);
- a Monte Carlo of `--samples` disturbed runs (the same samples for every law): every
  node's load steps by up to ±30 % of its nominal load at a random time in the first
  half, the sources' R, L, C within ±10 %, in thirds nothing else, a random line tripped
  (100×) or a random source's node unplugged for 0.3 of the horizon, and every source
  started up to ±0.5 V off its steady-state voltage (uniform, independently).

Reported per sample: whether the run ended (status), the worst node's deviation at the
end from where the network should settle (each sample's steady state at its final loads
with every source at its reference, `Network.equilibrium`), and the RMS over time and
nodes of the deviation from it; per law: the share of samples that ran to the end, the
share that ended with every node within ±1 % of that steady state, the worst final
deviation among those that ran, and the mean RMS deviation of those that ran. The ±1 %
band is around the settled state, not the sources' references: on the synthetic network
the bus nodes sit below them at rest, by the lines' drops. Droop settles
R_d·i_o below its references by design (R_d = 0.02 Ω here, a few tenths of a volt); the
settled state is computed with every source at its reference, so droop's final
deviation includes that designed offset.
"""

import argparse
import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

import energyjax as ej
from energyjax.io import provenance, write_json

K1 = K2 = 10.0
KI = 10.0
DROOP_R = 0.02
HANDOVER_WIDTH = 0.5  # [A] of inductor current; the proportional law as the fallback


def cases(names):
    make = {
        "ring4": lambda law: ej.ring4(controller=law),
        "ring4-0.05": lambda law: ej.ring4(controller=law, R=0.05),
        "synthetic10": lambda law: ej.synthetic_network(10, seed=0, controller=law),
    }
    return {n: make[n] for n in names}


#: the laws compared: (name, controller, draw filter bandwidth or None, Ideal rates,
#: with a handover)
LAWS = (("paper (draw and rates)", "fblc", None, True, False),
        ("draw alone (no rates)", "fblc", None, False, False),
        ("filtered draw, 1e3 rad/s", "fblc", 1e3, True, False),
        ("filtered draw, 1e4 rad/s", "fblc", 1e4, True, False),
        (f"integral action, K_I = {KI:g}/s", "integral", None, True, False),
        ("filtered 1e4 rad/s and integral action", "integral", 1e4, True, False),
        (f"paper with a handover ({HANDOVER_WIDTH} A)", "fblc", None, True, True),
        ("filtered, integral action and a handover", "integral", 1e4, True, True),
        (f"V-I droop ({DROOP_R} ohm)", "droop", None, True, False))


def build(make, law, omega, handover=False):
    ctrl = {"fblc": lambda: ej.FeedbackLinearization(K1, K2),
            "integral": lambda: ej.IntegralAction(ej.FeedbackLinearization(K1, K2), KI),
            "droop": lambda: ej.VoltageDroop(DROOP_R)}[law]()
    net = make(ctrl)
    if handover:
        net = net.with_handover(ej.Handover(ej.Proportional(), HANDOVER_WIDTH))
    return net if omega is None else net.with_draw_filter(ej.DrawFilter(omega))


def read_modes(net, rates):
    """The law's linearisation at the steady state (`ej.network_modes`)."""
    try:
        m = ej.network_modes(net, rates=rates)
    except ValueError as e:
        return dict(error=str(e))
    return dict(stable=m.stable, slowest=m.slowest.real, slowest_node=m.slowest_node,
                transient_peak=m.transient_peak,
                eigenvector_condition=m.eigenvector_condition,
                held=[list(h) for h in m.held_states])


def refresh_modes(path, makers):
    """Every ideal row's `modes` in `path` read off the model again, with the rates as
    that row's law received them (the reading's provenance under `meta["modes_read"]`)."""
    with open(path) as fh:
        doc = json.load(fh)
    laws = {name: (law, omega, rates, handover) for name, law, omega, rates, handover in LAWS}
    for row in doc["rows"]:
        if row["communication"] != "ideal":
            continue
        law, omega, rates, handover = laws[row["law"]]
        row["modes"] = read_modes(build(makers[row["case"]], law, omega, handover), rates)
        print(row["case"], row["law"], row["modes"], flush=True)
    doc["meta"]["modes_read"] = provenance()
    write_json(path, doc, indent=1)


def run_cell(net, draws, horizon, communication, chunk):
    """The Monte Carlo of one case, law and communication: per-sample arrays."""
    base_y0 = net.initial_state()
    n_save = 51

    def one(s):
        sn = s.network(net)
        # off the undisturbed network's steady state (not the sample's own, whose plant
        # parameters are spread): the filter at rest at the initial draw
        y0 = s.initial_state(net, base_y0)
        if isinstance(communication, ej.Sampled):
            per = max(1, int(round((n_save - 1) / np.ceil(horizon / communication.period))))
            sol = ej.simulate(sn, y0, horizon, communication=communication,
                              saves_per_period=per)
        else:
            sol = ej.simulate(sn, y0, horizon, n_save=n_save, communication=communication)
        settled = sn.voltages(sn.equilibrium(horizon)[0])
        v = jax.vmap(sn.voltages)(sol.ys)
        err = v - settled
        finite = jnp.all(jnp.isfinite(err), axis=1)
        last = jnp.max(jnp.where(finite, jnp.arange(err.shape[0]), 0))
        rms = jnp.sqrt(jnp.mean(jnp.where(finite[:, None], err, 0.0) ** 2))
        return dict(status=sol.status, node=sol.node, t_end=sol.t_end,
                    final=jnp.max(jnp.abs(err[last]) / settled), rms=rms,
                    steps=sol.stats["num_steps"])

    fn = ej.chunked_vmap(one, chunk)
    start = time.perf_counter()
    out = jax.tree.map(np.asarray, fn(draws))
    return out, time.perf_counter() - start


def summarise(out):
    ran = out["status"] == ej.Status.OK
    inside = ran & (out["final"] <= 0.01)
    return dict(samples=int(ran.size), ran=float(ran.mean()), within_1pct=float(inside.mean()),
                worst_final_pct=float(100 * out["final"][ran].max()) if ran.any() else None,
                mean_rms_mV=float(1e3 * out["rms"][ran].mean()) if ran.any() else None,
                stops={ej.status_name(int(c)): int(np.sum(out["status"] == c))
                       for c in np.unique(out["status"]) if c != ej.Status.OK},
                mean_steps=float(out["steps"].mean()))


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--samples", type=int, default=32)
    ap.add_argument("--horizon", type=float, default=0.5)
    ap.add_argument("--cases", default="ring4,ring4-0.05,synthetic10")
    ap.add_argument("--chunk", type=int, default=16)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="benchmarks/results/network_remedies.json")
    ap.add_argument("--resume", action="store_true",
                    help="keep the cells already in --out (a killed run's) and run the rest")
    ap.add_argument("--modes-only", action="store_true",
                    help="read the modes of every row of --out again and run nothing else")
    args = ap.parse_args()
    jax.config.update("jax_enable_x64", True)
    makers = cases(args.cases.split(","))
    if args.modes_only:
        return refresh_modes(args.out, makers)
    meta = dict(provenance(), samples=args.samples, horizon=args.horizon, seed=args.seed,
                K1=K1, K2=K2, KI=KI, droop_R=DROOP_R, handover_width=HANDOVER_WIDTH,
                cases=args.cases,
                command="python benchmarks/network_remedies.py")
    rows = []
    if args.resume and os.path.exists(args.out):  # the cells a killed run finished
        with open(args.out) as fh:
            done = json.load(fh)
        rows = done["rows"]
        meta["resumed"] = done["meta"].get("resumed", []) + [
            {k: v for k, v in done["meta"].items() if k != "resumed"}]
    have = {(r["case"], r["law"], r["communication"]) for r in rows}

    def save():  # after every cell, atomically: a killed run loses at most one
        write_json(args.out, dict(meta=meta, rows=rows), indent=1)

    for case, make in makers.items():
        base = make(ej.FeedbackLinearization(K1, K2))
        draws = ej.network_scenarios(base, args.samples, seed=args.seed, horizon=args.horizon,
                                     load_spread=0.3, spread=0.1, offset=0.5)
        for name, law, omega, rates, handover in LAWS:
            comms = ("ideal", "1 ms link") if rates else ("ideal",)
            if all((case, name, c) in have for c in comms):
                continue
            net = build(make, law, omega, handover)
            modes = read_modes(net, rates)
            for comm_name, comm in (("ideal", ej.Ideal(rates=rates)),
                                    ("1 ms link", ej.Sampled(1e-3))):
                if comm_name != "ideal" and not rates:
                    continue  # a sampled link holds the draw and its rates
                if (case, name, comm_name) in have:
                    continue
                out, wall = run_cell(net, draws, args.horizon, comm, args.chunk)
                row = dict(case=case, law=name, communication=comm_name,
                           modes=modes if comm_name == "ideal" else None, wall_s=wall,
                           **summarise(out),
                           per_sample=dict(status=[ej.status_name(int(s)) for s in out["status"]],
                                           final_pct=(100 * out["final"]).tolist(),
                                           kind=[ej.EVENT_KINDS[int(k)] for k in draws.kind]))
                rows.append(row)
                save()
                # every cell compiles its own programs: without this the process's JIT
                # memory grew until LLVM could not allocate (after about 50 cells)
                jax.clear_caches()
                print(f"{case:12s} {name:28s} {comm_name:9s} ran {row['ran']:.0%} within 1 % "
                      f"{row['within_1pct']:.0%} worst {row['worst_final_pct']} % "
                      f"rms {row['mean_rms_mV']} mV stops {row['stops']} "
                      f"modes {modes} ({wall:.0f} s)", flush=True)
    save()
    print(json.dumps([{k: v for k, v in r.items() if k != "per_sample"} for r in rows],
                     indent=1, default=str))


if __name__ == "__main__":
    main()
