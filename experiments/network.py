"""`energyjax network`: one run of a DC network case, its traces, per-node metrics and
a drawing of the network coloured by each node's worst voltage error."""

import csv
import dataclasses
import time
from pathlib import Path

import numpy as np

from .configs import NetworkConfig
from .paper import subplots

#: the files a run writes into its folder
FILES = ("voltages.csv", "currents.csv", "metrics.csv", "metrics.json", "voltages.png",
         "network.png")
_NODE_COLUMNS = ("node", "kind", "v_ref", "final_voltage", "peak_error", "steady_state_error",
                 "settling_time", "current", "current_share", "effort", "wear")


def controller(cfg: NetworkConfig):
    import energyjax as ej

    return {
        "none": lambda: None,
        "fblc": lambda: ej.FeedbackLinearization(cfg.K1, cfg.K2),
        "smc": lambda: ej.SlidingMode(cfg.M0, cfg.M1, ej.TanhSwitch(cfg.smc_width)),
        "proportional": lambda: ej.Proportional(),
        "droop": lambda: ej.VoltageDroop(cfg.droop_R),
    }[cfg.controller]()


def build(cfg: NetworkConfig):
    """The case's network with the run's controller, load step and unplug. Raises
    `ValueError` naming the option where a node named is not in the case."""
    import energyjax as ej

    law = controller(cfg)
    net = ej.ring4(controller=law) if cfg.case == "ring4" else ej.case33bw(controller=law)
    node = net.nodes[2] if cfg.step_node is None else cfg.step_node
    if node not in net.nodes:
        raise ValueError(f"step_node {node!r} is not a node of {cfg.case} ({', '.join(net.nodes)})")
    if cfg.step != 0:
        net = net.with_load(node, ej.SigmoidStep(cfg.step, cfg.step_time, 200.0))
    if cfg.unplug is not None:
        if cfg.unplug not in net.nodes:
            raise ValueError(f"unplug {cfg.unplug!r} is not a node of {cfg.case} "
                             f"({', '.join(net.nodes)})")
        net = net.unplug(cfg.unplug, cfg.unplug_start, cfg.unplug_end)
    return net


def run(cfg: NetworkConfig, out, echo=print):
    """Simulate `cfg`, write `FILES` into `out`; returns the metrics dict."""
    import jax
    import jax.numpy as jnp

    import energyjax as ej
    from energyjax._io import jsonable, provenance, write_json

    net = build(cfg)
    y0 = net.initial_state()
    start = time.perf_counter()
    if cfg.period > 0:
        T = cfg.period * 1e-3
        periods = int(np.ceil(cfg.horizon / T))
        per = max(1, int(round((cfg.n_save - 1) / periods)))
        sol = ej.simulate_network(net, y0, cfg.horizon, communication=ej.Sampled(T),
                                  saves_per_period=per)
    else:
        sol = ej.simulate_network(net, y0, cfg.horizon,
                                  ts=jnp.linspace(0.0, cfg.horizon, cfg.n_save))
    jax.block_until_ready(sol.ys)
    wall = time.perf_counter() - start
    m = ej.network_metrics(net, sol, band=cfg.band)
    m["network"].update(steps=int(sol.stats["num_steps"]), wall_s=wall)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    ts = np.asarray(sol.ts)
    v = np.asarray(jax.vmap(net.voltages)(sol.ys))
    i = np.asarray(sol.ys["i"])
    _write_csv(out / "voltages.csv", ["t"] + list(net.nodes), np.column_stack([ts, v]))
    _write_csv(out / "currents.csv", ["t"] + [f"{a}-{b}" for a, b in net.line_ends],
               np.column_stack([ts, i]))
    with open(out / "metrics.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=_NODE_COLUMNS, restval="")
        w.writeheader()
        for row in m["nodes"]:
            w.writerow({k: row.get(k, "") for k in _NODE_COLUMNS})
    write_json(out / "metrics.json", jsonable(dict(
        config=dataclasses.asdict(cfg), network=m["network"], nodes=m["nodes"],
        provenance=provenance())))
    plot_voltages(net, cfg, ts, v, out / "voltages.png")
    draw(net, m, out / "network.png", title=f"{cfg.case}, {cfg.controller}"
         + (f", T_c = {cfg.period:g} ms" if cfg.period > 0 else ", ideal communication"))
    echo(f"simulated {cfg.horizon:g} s in {wall:.1f} s ({m['network']['steps']} steps): "
         f"{m['network']['result']}")
    return m


def _write_csv(path, header, rows):
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        w.writerows(rows.tolist())


def table(m) -> str:
    """The per-node metrics as a Markdown table, the network's line last."""
    lines = ["| node | kind | final v [V] | peak error [V] | steady-state error [V] | "
             "settling [s] | current [A] | share |", "|---|---|---|---|---|---|---|---|"]
    for r in m["nodes"]:
        cur = f"{r['current']:.2f} | {r['current_share']:.3f}" if "current" in r else "– | –"
        lines.append(f"| {r['node']} | {r['kind']} | {r['final_voltage']:.3f} | "
                     f"{r['peak_error']:.3g} | {r['steady_state_error']:.3g} | "
                     f"{r['settling_time']:.3g} | {cur} |")
    n = m["network"]
    lines.append(f"\nworst node {n['worst_node']} (peak error {n['peak_error']:.3g} V), "
                 f"sharing spread {n['sharing_spread']:.3f}, result {n['result']}")
    return "\n".join(lines)


def plot_voltages(net, cfg, ts, v, path):
    fig, ax = subplots(figsize=(9, 4.5))
    many = len(net.nodes) > 8
    for k, name in enumerate(net.nodes):
        src = name in net.source_nodes
        ax.plot(ts, v[:, k], lw=1.4 if src else 0.8, alpha=1.0 if src or not many else 0.6,
                label=None if many and not src else name)
    if cfg.unplug is not None:
        ax.axvspan(cfg.unplug_start, min(cfg.unplug_end, cfg.horizon), color="0.9",
                   label=f"{cfg.unplug} unplugged")
    comm = f"T_c = {cfg.period:g} ms" if cfg.period > 0 else "ideal communication"
    ax.set(xlabel="t [s]", ylabel="node voltage [V]",
           title=f"{cfg.case}, {cfg.controller}, {comm}" + (" (sources labelled)" if many else ""))
    ax.legend(fontsize=8, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def draw(net, m, path, title=""):
    """The network's graph (networkx's Kamada–Kawai layout), sources as squares, every
    node coloured by its worst |v − v_ref| over the run."""
    import matplotlib
    import networkx as nx

    g = nx.Graph()
    g.add_nodes_from(net.nodes)
    g.add_edges_from(net.line_ends)
    pos = nx.kamada_kawai_layout(g)
    err = np.array([r["peak_error"] for r in m["nodes"]])
    finite = np.where(np.isfinite(err), err, np.nan)
    top = np.nanmax(finite) if np.any(np.isfinite(finite)) else 1.0
    norm = matplotlib.colors.Normalize(0.0, top if top > 0 else 1.0)
    cmap = matplotlib.colormaps["viridis"]
    fig, ax = subplots(figsize=(7, 6))
    nx.draw_networkx_edges(g, pos, ax=ax, edge_color="0.6")
    for shape, kind in (("s", "source"), ("o", "bus")):
        names = [r["node"] for r in m["nodes"] if r["kind"] == kind]
        colors = [cmap(norm(r["peak_error"])) if np.isfinite(r["peak_error"]) else "red"
                  for r in m["nodes"] if r["kind"] == kind]
        if names:
            nx.draw_networkx_nodes(g, pos, nodelist=names, node_color=colors, node_shape=shape,
                                   node_size=260 if kind == "source" else 140, ax=ax,
                                   edgecolors="k", linewidths=0.6)
    nx.draw_networkx_labels(g, pos, ax=ax, font_size=7)
    sm = matplotlib.cm.ScalarMappable(norm=norm, cmap=cmap)
    fig.colorbar(sm, ax=ax, label="worst |v − v_ref| [V]")
    ax.set_title(title + "\n(squares: sources; red: no finite error)", fontsize=10)
    ax.set_axis_off()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
