"""The studies' report kit: how numbers, tables, CSV files and figures are written.

`paper`, `tune`, `montecarlo` and `network` write their results through these, so that a
number, a missing value or a unit reads the same in every report:

- numbers: `fmt` (a table cell), `percent`, `label` (`"name [unit]"`);
- strict JSON rows: `nonfinite` and `NULL_NOTE` (what a `null` stood for);
- tables: `markdown_table`, and `METRIC_COLUMNS`, the metrics' column titles;
- files: `write_csv` (atomic, like every file the studies write: `energyjax.io`),
  `subplots` and `save_figure` (matplotlib's object API, no pyplot state).
"""

import csv
import io
import math
from pathlib import Path

from energyjax.io import atomic_file, write_text

#: what a `null` in the JSON results stands for; `nonfinite` says which it was
NULL_NOTE = (
    "null is a number JSON cannot hold; each row's `nonfinite` names them: 'inf' "
    "(settling_time: did not settle into the band within the horizon) or 'nan' (not "
    "defined: reaching_time of a controller without a sliding surface or of one that "
    "never reached it, metrics of a run that did not end ok)"
)

#: `(metric, column title)` of the studies' tables: `energyjax.metrics`' names, the
#: solve's steps, the SMC reaching time and the run's status
METRIC_COLUMNS = (
    ("settling_time", "settling [s]"),
    ("peak_error", "peak error"),
    ("overshoot", "overshoot"),
    ("undershoot", "undershoot"),
    ("steady_state_error", "steady-state error"),
    ("effort", "effort ∫(u−u_ss)²dt"),
    ("wear", "wear ∫u̇²dt"),
    ("num_steps", "steps"),
    ("reaching_time", "SMC reaching [s]"),
    ("status", "status"),
)


def fmt(v) -> str:
    """A table cell: strings as they are, `None` and NaN as `–`, infinity as `not
    settled` (the metric that can be infinite is the settling time), 4 significant
    digits, in scientific notation from 1e4 on and below 1e-3."""
    if isinstance(v, str):
        return v
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "–"
    if isinstance(v, float) and math.isinf(v):
        return "not settled"
    if abs(v) >= 1e4 or (0 < abs(v) < 1e-3):
        return f"{v:.3e}"
    return f"{v:.4g}"


def percent(v) -> str:
    """A fraction as a percentage with one decimal (`0.25` → `25.0%`); `None` as `–`."""
    return "–" if v is None else f"{100 * v:.1f}%"


def label(name: str, unit: str) -> str:
    """`"name [unit]"`, or `name` alone where the unit is empty (not declared): the form
    of `Solution.to_dataframe`'s columns, used for CSV headers and axis labels."""
    return f"{name} [{unit}]" if unit else name


def nonfinite(row: dict) -> dict:
    """`row` (one result's numbers) with `nonfinite`: `{key: "nan" | "inf" | "-inf"}`
    for each non-finite float, which strict JSON writes as `null`."""
    bad = {
        k: "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf")
        for k, v in row.items()
        if isinstance(v, float) and not math.isfinite(v)
    }
    return dict(row, nonfinite=bad)


def markdown_table(header, rows) -> str:
    """A Markdown table of the column titles `header` and the `rows` (each a sequence of
    cells, formatted already), without a final newline."""
    lines = ["| " + " | ".join(header) + " |", "|---" * len(header) + "|"]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def write_csv(path, header, rows) -> None:
    """`path` as CSV (the `csv` module's dialect), written atomically: the `header` row,
    then `rows`."""
    text = io.StringIO(newline="")
    w = csv.writer(text)
    w.writerow(header)
    w.writerows(rows)
    write_text(path, text.getvalue())


def subplots(*args, figsize, **kw):
    """`(fig, axes)` from matplotlib's object API: no pyplot state, so plotting
    headless needs no backend switch and a notebook's inline backend is left alone."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize)
    return fig, fig.subplots(*args, **kw)


def save_figure(fig, path, *, dpi: int = 100) -> None:
    """Lay out `fig` (`tight_layout`) and write it to `path`, atomically, in the format
    its suffix names (`.png`)."""
    path = Path(path)
    fig.tight_layout()
    with atomic_file(path, "wb") as f:
        fig.savefig(f, format=path.suffix.lstrip(".") or "png", dpi=dpi)
