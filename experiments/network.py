"""`energyjax network`: one run of a DC network case, its traces, per-node metrics and
a drawing of the network coloured by each node's worst voltage error."""

import dataclasses
import time
from pathlib import Path

import numpy as np

from .configs import NetworkConfig
from .report import markdown_table, save_figure, subplots, write_csv

#: the files a run writes into its folder
FILES = ("voltages.csv", "currents.csv", "metrics.csv", "metrics.json", "voltages.png",
         "network.png")
_NODE_COLUMNS = ("node", "kind", "v_ref", "final_voltage", "peak_error", "steady_state_error",
                 "settling_time", "current", "current_share", "effort", "wear")


def controller(cfg: NetworkConfig):
    import energyjax as ej

    from .presets import energy_law

    law = {
        "none": lambda: None,
        "fblc": lambda: energy_law("fblc", dict(K1=cfg.K1, K2=cfg.K2)),
        "smc": lambda: energy_law("smc", dict(M0=cfg.M0, M1=cfg.M1), switch="tanh",
                                  width=cfg.smc_width),
        "proportional": lambda: ej.Proportional(),
        "droop": lambda: ej.VoltageDroop(cfg.droop_R),
    }[cfg.controller]()
    return ej.IntegralAction(law, cfg.integral) if cfg.integral > 0 else law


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
    if cfg.sampling > 0:
        net = net.with_digital(ej.Digital(cfg.sampling * 1e-6))
    if cfg.draw_filter > 0:
        net = net.with_draw_filter(ej.DrawFilter(cfg.draw_filter))
    if cfg.handover > 0:
        net = net.with_handover(ej.Handover(ej.Proportional(), cfg.handover))
    return net


def _communication(cfg):
    digital = f", sampled at {cfg.sampling:g} µs" if cfg.sampling > 0 else ""
    if cfg.draw_filter > 0:
        digital += f", draw filtered at {cfg.draw_filter:g} rad/s"
    if cfg.integral > 0:
        digital += f", integral action {cfg.integral:g}/s"
    if cfg.handover > 0:
        digital += f", handover {cfg.handover:g} A"
    if cfg.period > 0:
        sends = ", sent at events too" if cfg.on_events else ""
        return f"T_c = {cfg.period:g} ms" + sends + digital
    return ("ideal communication" + ("" if cfg.rates else ", the draw without its rates")
            + digital)


def simulate(cfg: NetworkConfig, net, n_save, y0=None):
    """`net` from `y0` (default its steady state) over `cfg.horizon`, saved at `n_save`
    points: evenly, or with sampled communication (`cfg.period` > 0) as evenly as whole
    periods allow."""
    import jax.numpy as jnp

    import energyjax as ej

    y0 = net.initial_state() if y0 is None else y0
    if cfg.period > 0:
        T = cfg.period * 1e-3
        per = max(1, int(round((n_save - 1) / np.ceil(cfg.horizon / T))))
        return ej.simulate(net, y0, cfg.horizon, communication=ej.Sampled(
                               T, on_events=cfg.on_events), saves_per_period=per)
    return ej.simulate(net, y0, cfg.horizon, ts=jnp.linspace(0.0, cfg.horizon, n_save),
                       communication=ej.Ideal(rates=cfg.rates))


def run(cfg: NetworkConfig, out, echo=print):
    """Simulate `cfg`, write `FILES` into `out`; returns the metrics dict."""
    import jax

    import energyjax as ej
    from energyjax.io import provenance, write_json

    net = build(cfg)
    start = time.perf_counter()
    sol = simulate(cfg, net, cfg.n_save)
    jax.block_until_ready(sol.ys)
    wall = time.perf_counter() - start
    m = ej.network_metrics(net, sol, band=cfg.band)
    m["network"].update(steps=int(sol.stats["num_steps"]), wall_s=wall)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    ts = np.asarray(sol.ts)
    v = np.asarray(jax.vmap(net.voltages)(sol.ys))
    i = np.asarray(sol.ys["i"])
    write_csv(out / "voltages.csv", ["t"] + list(net.nodes),
              np.column_stack([ts, v]).tolist())
    write_csv(out / "currents.csv", ["t"] + [f"{a}-{b}" for a, b in net.line_ends],
              np.column_stack([ts, i]).tolist())
    write_csv(out / "metrics.csv", _NODE_COLUMNS,
              [[row.get(k, "") for k in _NODE_COLUMNS] for row in m["nodes"]])
    write_json(out / "metrics.json", dict(
        config=dataclasses.asdict(cfg), network=m["network"], nodes=m["nodes"],
        provenance=provenance()))
    power = np.asarray(jax.vmap(net.draws)(sol.ts, sol.ys))  # each source's output
    plot_voltages(net, cfg, ts, v, out / "voltages.png", power=power, currents=i)
    draw(net, m, out / "network.png", title=f"{cfg.case}, {cfg.controller}"
         + ", " + _communication(cfg), band=cfg.band, flows=i[-1])
    echo(f"simulated {cfg.horizon:g} s in {wall:.1f} s ({m['network']['steps']} steps): "
         f"{m['network']['result']}")
    return m


def table(m) -> str:
    """The per-node metrics as a Markdown table, the network's line last."""
    rows = [[r["node"], r["kind"], f"{r['final_voltage']:.3f}", f"{r['peak_error']:.3g}",
             f"{r['steady_state_error']:.3g}", f"{r['settling_time']:.3g}",
             *((f"{r['current']:.2f}", f"{r['current_share']:.3f}") if "current" in r
               else ("–", "–"))]
            for r in m["nodes"]]
    n = m["network"]
    header = ("node", "kind", "final v [V]", "peak error [V]", "steady-state error [V]",
              "settling [s]", "current [A]", "share")
    return (markdown_table(header, rows)
            + f"\n\nworst node {n['worst_node']} (peak error {n['peak_error']:.3g} V), "
            f"sharing spread {n['sharing_spread']:.3f}, result {n['result']}")


def plot_voltages(net, cfg, ts, v, path, *, power=None, currents=None):
    """The run as a power engineer reads it, on one time axis: every node's voltage
    deviation from its steady state in mV (at a source, its reference), the sources'
    output powers (how they share the load) and the line currents with their direction
    (positive from a line's first node to its second); the load step and the unplug
    marked on each, the metrics' band drawn where the deviations reach it."""
    rows = 1 + (power is not None) + (currents is not None)
    fig, axes = subplots(rows, 1, figsize=(9, 2.6 + 2.2 * rows), sharex=True, squeeze=False)
    axes = axes[:, 0]
    many = len(net.nodes) > 8
    styles = ("-", "--", ":", "-.")
    dev = 1e3 * (v - v[:1])
    ax = axes[0]
    for k, name in enumerate(net.nodes):
        src = name in net.source_nodes
        j = net.source_nodes.index(name) if src else k
        ax.plot(ts, dev[:, k], lw=1.4 if src else 0.8, ls=styles[j % 4] if src else "-",
                alpha=1.0 if src or not many else 0.6, label=None if many and not src else name)
    top = np.nanmax(np.abs(dev)) if np.any(np.isfinite(dev)) else 0.0
    band = 1e3 * cfg.band
    if top >= 0.1 * band:
        for sign in (1, -1):
            ax.axhline(sign * band, color="0.4", ls=(0, (4, 3)), lw=0.8,
                       label="band" if sign > 0 else None)
    ax.set(ylabel="v − v_ref [mV]")
    ax.set_title(f"{cfg.case}, {cfg.controller}, {_communication(cfg)}: node voltages from "
                 f"their steady state (band ±{band:g} mV"
                 + (", off the axes)" if top < 0.1 * band else ")"), fontsize=9)
    if power is not None:
        ax = axes[1]
        for j, name in enumerate(net.source_nodes):
            ax.plot(ts, 1e-3 * power[:, j], ls=styles[j % 4], lw=1.2, label=name)
        ax.set(ylabel="source output [kW]")
        ax.set_title("power sharing: each source's output", fontsize=9)
        ax.legend(fontsize=7, ncol=4)
    if currents is not None:
        ax = axes[-1]
        for k, (a, b) in enumerate(net.line_ends):
            ax.plot(ts, currents[:, k], lw=0.9, label=None if len(net.line_ends) > 8
                    else f"{a}→{b}")
        ax.axhline(0.0, color="0.6", lw=0.6)
        ax.set(ylabel="line current [A]")
        ax.set_title("line flows (positive from a line's first node to its second)",
                     fontsize=9)
        if len(net.line_ends) <= 8:
            ax.legend(fontsize=7, ncol=4)
    for ax in axes:
        if cfg.step != 0:
            node = net.nodes[2] if cfg.step_node is None else cfg.step_node
            ax.axvline(cfg.step_time, color="C3", lw=0.8, ls=":")
            ax.annotate(f"{cfg.step:+g} W at {node}", (cfg.step_time, 1.0),
                        xycoords=("data", "axes fraction"), fontsize=7, color="C3",
                        ha="left", va="top", xytext=(3, -3), textcoords="offset points")
        if cfg.unplug is not None:
            ax.axvspan(cfg.unplug_start, min(cfg.unplug_end, cfg.horizon), color="0.9",
                       zorder=0, label=f"{cfg.unplug} unplugged" if ax is axes[0] else None)
    axes[0].legend(fontsize=7, ncol=4 if many else 2, loc="best")
    axes[-1].set(xlabel="t [s]")
    save_figure(fig, path, dpi=120)


def draw(net, m, path, title="", *, band, flows=None):
    """The network's graph (networkx's Kamada–Kawai layout), sources as squares, every
    node coloured by its worst |v − v_ref| over the run on a fixed scale, 0 to the
    metrics' `band` [V] (beyond it: the top colour; red: no finite error); with `flows`
    (each line's current at the end [A]) the lines drawn as arrows in the direction of
    their flow, their width growing with it."""
    import matplotlib
    import networkx as nx

    g = nx.Graph()
    g.add_nodes_from(net.nodes)
    g.add_edges_from(net.line_ends)
    pos = nx.kamada_kawai_layout(g)
    norm = matplotlib.colors.Normalize(0.0, float(band))
    cmap = matplotlib.colormaps["viridis"]
    fig, ax = subplots(figsize=(7, 6))
    if flows is None or not np.all(np.isfinite(flows)):
        nx.draw_networkx_edges(g, pos, ax=ax, edge_color="0.6")
    else:
        d = nx.DiGraph()
        d.add_nodes_from(net.nodes)
        edges = [(a, b) if f >= 0 else (b, a) for (a, b), f in zip(net.line_ends, flows)]
        d.add_edges_from(edges)
        big = float(np.max(np.abs(flows))) or 1.0
        widths = [0.6 + 3.0 * abs(f) / big for f in flows]
        nx.draw_networkx_edges(d, pos, edgelist=edges, ax=ax, edge_color="0.5", width=widths,
                               arrows=True, arrowstyle="-|>", arrowsize=12,
                               node_size=260)
    for shape, kind in (("s", "source"), ("o", "bus")):
        names = [r["node"] for r in m["nodes"] if r["kind"] == kind]
        colors = [cmap(norm(min(r["peak_error"], band))) if np.isfinite(r["peak_error"])
                  else "red" for r in m["nodes"] if r["kind"] == kind]
        if names:
            nx.draw_networkx_nodes(g, pos, nodelist=names, node_color=colors, node_shape=shape,
                                   node_size=260 if kind == "source" else 140, ax=ax,
                                   edgecolors="k", linewidths=0.6)
    nx.draw_networkx_labels(g, pos, ax=ax, font_size=7)
    sm = matplotlib.cm.ScalarMappable(norm=norm, cmap=cmap)
    fig.colorbar(sm, ax=ax, extend="max", label=f"worst |v − v_ref| [V] (0 to the band, "
                 f"{band:g} V)")
    ax.set_title(title + "\n(squares: sources; red: no finite error"
                 + ("; arrows: line flows at the end" if flows is not None else "") + ")",
                 fontsize=10)
    ax.set_axis_off()
    save_figure(fig, path, dpi=120)


# -- Monte Carlo over disturbances ----------------------------------------------------

#: the files a Monte Carlo run writes (and its chunks in `chunks/`)
MC_FILES = ("samples.csv", "nodes.csv", "summary.json", "network.png")
#: a node's status in one sample
NODE_STATUSES = ("ok", "outside_band", "stopped_here", "stopped_elsewhere")


def draw_samples(net, cfg: NetworkConfig):
    """The samples (`energyjax.NetworkScenarios`, seeded by `cfg.seed`)."""
    import energyjax as ej

    return ej.network_scenarios(net, cfg.samples, seed=cfg.seed, horizon=cfg.horizon,
                                load_spread=cfg.load_spread, spread=cfg.spread,
                                offset=cfg.start_offset)


def montecarlo(cfg: NetworkConfig, out, echo=print):
    """`cfg.samples` disturbed runs of the case (resumable from `out/chunks`); writes
    `samples.csv`, `nodes.csv`, `summary.json` and `network.png` (each node coloured by
    its median peak error over the samples). Returns the summary."""
    import jax
    import jax.numpy as jnp

    import energyjax as ej
    from energyjax.io import provenance, write_json

    base = build(dataclasses.replace(cfg, step=0.0, unplug=None))
    draws = draw_samples(base, cfg)
    refs_j = jnp.asarray(base.reference_voltages())

    def one(s):
        net = s.network(base)
        sol = simulate(cfg, net, 101, y0=s.initial_state(net))
        v = jax.vmap(net.voltages)(sol.ys)
        err = jnp.abs(v - refs_j)
        finite = jnp.isfinite(err)
        peak = jnp.max(jnp.where(finite, err, 0.0), axis=0)
        last = jnp.max(jnp.where(finite.all(1), jnp.arange(err.shape[0]), 0))
        return dict(status=sol.status, node=sol.node, t_end=sol.t_end,
                    steps=sol.stats["num_steps"], peak=peak, final=err[last])

    out = Path(out)
    start = time.perf_counter()
    res = ej.run_chunks(one, draws, cfg.chunk_size, store=out / "chunks",
                        fingerprint=dataclasses.asdict(cfg),
                        progress=lambda d, t: echo(f"  {d}/{t} samples"))
    wall = time.perf_counter() - start
    status, node = np.asarray(res["status"]), np.asarray(res["node"])
    final, peak = np.asarray(res["final"]), np.asarray(res["peak"])
    n_nodes = len(base.nodes)
    node_status = np.where(final <= cfg.band, 0, 1)
    stopped = status != ej.Status.OK
    node_status = np.where(stopped[:, None], 3, node_status)
    here = stopped[:, None] & (node[:, None] == np.arange(n_nodes))
    node_status = np.where(here, 2, node_status)
    samples = []
    islanded = draws.islanded(base)
    for i in range(cfg.samples):
        kind = int(draws.kind[i])
        event = ("" if kind == 0 else "-".join(base.line_ends[int(draws.line[i])])
                 if kind == 1 else base.nodes[int(draws.node[i])])
        t_event = "" if kind == 0 else float(draws.t_event[i])
        samples.append([i, ej.EVENT_KINDS[kind], event, t_event, " ".join(islanded[i]),
                        ej.status_name(int(status[i])),
                        base.nodes[int(node[i])] if node[i] >= 0 else "",
                        float(res["t_end"][i]), int(res["steps"][i]),
                        base.nodes[int(np.argmax(peak[i]))], float(np.max(peak[i]))])
    write_csv(out / "samples.csv", ["sample", "kind", "event", "t_event", "islanded", "status",
                                    "stopped_at_node", "t_end", "steps", "worst_node",
                                    "worst_peak_error"], samples)
    per_node = []
    for k, name in enumerate(base.nodes):
        counts = {s: int(np.sum(node_status[:, k] == j)) for j, s in enumerate(NODE_STATUSES)}
        ran = ~stopped
        per_node.append(dict(node=name, kind="source" if name in base.source_nodes else "bus",
                             **counts, median_peak_error=float(np.median(peak[ran, k]))
                             if ran.any() else float("nan"),
                             max_peak_error=float(np.max(peak[ran, k])) if ran.any()
                             else float("nan")))
    write_csv(out / "nodes.csv", list(per_node[0]), [list(r.values()) for r in per_node])
    by_kind = {}
    for j, kind in enumerate(ej.EVENT_KINDS):
        sel = np.asarray(draws.kind) == j
        by_kind[kind] = dict(samples=int(sel.sum()), **{
            ej.status_name(c): int(np.sum(status[sel] == c)) for c in np.unique(status[sel])},
            all_nodes_ok=int(np.sum((node_status[sel] == 0).all(1))))
        by_kind[kind].setdefault("ok", 0)
    summary = dict(config=dataclasses.asdict(cfg), samples=cfg.samples, wall_s=wall,
                   ok=int(np.sum(~stopped)), all_nodes_ok=int(np.sum((node_status == 0).all(1))),
                   by_kind=by_kind, nodes=per_node, provenance=provenance())
    write_json(out / "summary.json", summary)
    m = {"nodes": [dict(node=r["node"], kind=r["kind"], peak_error=r["median_peak_error"])
                   for r in per_node]}
    draw(base, m, out / "network.png", title=f"{cfg.case}, {cfg.controller}, {cfg.samples} "
         "samples: median peak error", band=cfg.band)
    return summary


def montecarlo_table(summary) -> str:
    """A Monte Carlo run's summary as two Markdown tables: by sample kind, and by node."""
    kinds = markdown_table(
        ("sample kind", "samples", "run ended ok", "every node within the band"),
        [[kind, row["samples"], row.get("ok", 0), row["all_nodes_ok"]]
         for kind, row in summary["by_kind"].items()])
    nodes = markdown_table(
        ("node", "ok", "outside band", "stopped here", "stopped elsewhere",
         "median peak error [V]"),
        [[r["node"], r["ok"], r["outside_band"], r["stopped_here"], r["stopped_elsewhere"],
          f"{r['median_peak_error']:.3g}"] for r in summary["nodes"]])
    return kinds + "\n\n" + nodes
