"""Per-node and network-wide metrics of a network run (`network_metrics`)."""

import jax
import numpy as np

from .._closed_loop import _QUAD
from .._validation import check_positive
from ._model import Network
from ._solve import NetworkSolution


def network_metrics(network: Network, sol: NetworkSolution, *, band=0.8,
                    v_nominal=None) -> dict:
    r"""Per-node and network-wide metrics of a run (computed on the host from the save
    grid, so times have its resolution).

    A node's reference is its source's `v_ref`, or for a bus `v_nominal` (default: the
    mean of the sources' references). Per node (`"nodes"`, a list in `nodes` order):
    `peak_error` (largest $|v - v^{ref}|$), `steady_state_error` (mean over the last 10 %
    of the horizon), `settling_time` into `band` [V] (`inf` if it does not end inside),
    `final_voltage`; at a source also `current` (its output current r/v at the end),
    `current_share` (that over the mean of the sources'), and with controllers `effort`
    ($\int (u - u_{ss})^2$) and `wear` ($\int \dot u^2$). Network-wide (`"network"`):
    `worst_node` (the largest peak error) and its `peak_error`, the worst
    `steady_state_error` and `settling_time`, `sharing_spread` (max − min of the
    sources' current shares) and the run's `result`."""
    check_positive("band (settling band, V)", band)
    ts = np.asarray(sol.ts)
    v = np.asarray(jax.vmap(network.voltages)(sol.ys))  # (time, nodes)
    refs = network.reference_voltages(v_nominal)
    err = np.abs(v - refs)
    tail = err[int(len(ts) * 0.9):]
    outside = ~(err <= band)
    last = np.where(outside.any(0), len(ts) - 1 - np.argmax(outside[::-1], 0), -1)
    settle = np.where(last < 0, ts[0], np.where(last == len(ts) - 1, np.inf,
                                                 ts[np.clip(last + 1, 0, len(ts) - 1)]))
    r_end = np.asarray(network.draws(sol.ts[-1], jax.tree.map(lambda a: a[-1], sol.ys)))
    i_src = r_end / v[-1, network._source_index]
    share = i_src / np.mean(i_src)
    quad = {}
    if network.controlled:
        q_end = np.asarray(sol.ys["q"][-1])
        quad = {k: q_end[:, _QUAD.index(k)] for k in ("effort", "wear")}
    nodes = []
    src_pos = {int(n): j for j, n in enumerate(network._source_index)}
    for k, name in enumerate(network.nodes):
        row = dict(node=name, kind="source" if k in src_pos else "bus", v_ref=float(refs[k]),
                   peak_error=float(np.max(err[:, k])),
                   steady_state_error=float(np.mean(tail[:, k])),
                   settling_time=float(settle[k]), final_voltage=float(v[-1, k]))
        if k in src_pos:
            j = src_pos[k]
            row.update(current=float(i_src[j]), current_share=float(share[j]))
            row.update({q: float(vals[j]) for q, vals in quad.items()})
        nodes.append(row)
    peak = np.where(np.isnan(err).any(0), np.inf, err.max(0))
    worst = int(np.argmax(peak))
    net = dict(worst_node=network.nodes[worst], peak_error=float(peak[worst]),
               steady_state_error=float(np.max(tail.mean(0))),
               settling_time=float(np.max(settle)),
               sharing_spread=float(np.max(share) - np.min(share)),
               result=sol.describe(network))
    return {"nodes": nodes, "network": net}
