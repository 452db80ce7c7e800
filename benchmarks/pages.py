"""The figures on the user pages, rendered from the results files that hold them.

    python benchmarks/pages.py            # rewrite every marked figure in place
    python benchmarks/pages.py --check    # exit 1 and list each figure that disagrees
    python benchmarks/pages.py --list     # every marked figure: page, source, key, text

A figure that a run produced is written on a page between two HTML comments, which
GitHub and the documentation site do not show:

    at matched accuracy <!-- fig work_precision_pooled.json casadi_ratio_default -->5.3–6.7×<!-- /fig -->

The opening comment names the results file and a key of `FIGURES`. Several runs are
joined with `+` (`work_precision_pooled.json+work_precision_pooled_2.json`): the figure
is then computed over all of them, a range over two runs for instance. A file is looked
up in `benchmarks/results/`, then in `docs/results/` (a path inside either, such as
`network/case33bw-mc-1ms.json`, works too); `.json` files are parsed, any other file
(a `.log`) is passed as text. Each key is a small function of the loaded files that
returns the figure's text; the functions compute as the scripts that wrote the files do
(the work-precision ratios by the same log-log interpolation as `work_precision.py`).

The pages are README.md, BENCHMARKS.md and docs/**/*.md. The site's `docs/benchmarks.md`
is not written by hand: it is BENCHMARKS.md with its links re-rooted in `docs/` and its
plots copied to `docs/bench/` (`site_copy`), rewritten with the figures and checked
with them. A marker may not open a
Markdown block (a line after a blank line): Python-Markdown would read it as an HTML
block. Only the standard library is imported, so the check runs in a fraction of a
second (`tests/test_pages.py`).
"""

import argparse
import json
import math
import pathlib
import re

ROOT = pathlib.Path(__file__).resolve().parent.parent
RESULTS = ("benchmarks/results", "docs/results")
MARKER = re.compile(
    r"<!-- fig (?P<source>\S+) (?P<key>[\w.-]+) -->(?P<text>.*?)<!-- /fig -->"
)
OPENS_BLOCK = re.compile(r"(?:\A|\n[ \t]*\n)[ \t]*<!-- fig ")

FIGURES = {}


def figure(key):
    """Register `fn(*files) -> str` as the figure `key`."""

    def register(fn):
        if key in FIGURES:
            raise ValueError(f"figure {key!r} registered twice")
        FIGURES[key] = fn
        return fn

    return register


# -------------------------------------------------------------------- formatting


def num(x, sig=2):
    """`x` to `sig` significant figures, but every integer digit from 10**sig on (126, not
    130); digits grouped by a space from 1 000 on, as the pages write them (1 168)."""
    if x == 0:
        return "0"
    dec = max(0, sig - 1 - math.floor(math.log10(abs(x))))
    x = round(x, dec)
    dec = max(0, sig - 1 - math.floor(math.log10(abs(x)))) if x else 0  # 9.96 -> 10
    if dec == 0:
        return count(x)
    return f"{x:.{dec}f}"


def fixed(x, dec=1):
    return f"{x:.{dec}f}"


def fixed2(x):
    return fixed(x, 2)


def count(x):
    """An integer, grouped as `num` groups it (2 718, 10 258)."""
    x = round(x)
    return f"{x:,}".replace(",", " ") if abs(x) >= 1000 else str(x)


def rounded(x, sig=2):
    """`x` rounded to `sig` significant figures in every digit (6 447 -> 6 400)."""
    digits = math.floor(math.log10(abs(x))) + 1
    return count(round(x, sig - digits)) if digits > sig else num(x, sig)


def sci(x, sig=2):
    """`x` as 1.2e-7 (no exponent padding, as the pages write it)."""
    mant, exp = f"{x:.{sig - 1}e}".split("e")
    return f"{mant}e{int(exp)}"


def span(values, fmt=num, suffix=""):
    """min–max of `values` as formatted text ("5.3–7.3×"); one value if they agree."""
    lo, hi = fmt(min(values)), fmt(max(values))
    return (lo if lo == hi else f"{lo}–{hi}") + suffix


def listing(items):
    """ "a", "a and b", "a, b and c"."""
    items = list(items)
    return items[0] if len(items) == 1 else ", ".join(items[:-1]) + " and " + items[-1]


def runs(count, of):
    words = {1: "one", 2: "two", 3: "three"}
    if count == of:
        return "both runs" if of == 2 else f"all {words.get(of, of)} runs"
    if count == 0:
        return "neither run" if of == 2 else "no run"
    return f"{words.get(count, count)} run of {words.get(of, of)}"


def json_lines(text):
    """The JSON objects of a log, one a line (the lines that start with `{`)."""
    return [json.loads(line) for line in text.splitlines() if line.startswith("{")]


def log_table(text):
    """The rows of the first Markdown table in a log, as dicts by header."""
    lines = [line for line in text.splitlines() if line.startswith("|")]
    cells = [[c.strip() for c in line.strip("|").split("|")] for line in lines]
    return [dict(zip(cells[0], row)) for row in cells[2:]]


# ----------------------------------------------------------- provenance of a run


def _meta(doc):
    if not isinstance(doc, dict):
        return {}
    return doc.get("meta") or doc.get("provenance") or doc.get("machine") or {}


@figure("commit")
def _commit(*docs):
    """The commits the runs were made at (`git_commit` of their provenance)."""
    return listing(dict.fromkeys(_meta(d)["git_commit"][:7] for d in docs))


@figure("date")
def _date(*docs):
    """The dates the runs were made (`created` of their provenance)."""
    return listing(dict.fromkeys(_meta(d)["created"][:10] for d in docs))


@figure("machine")
def _machine(*docs):
    """The machine the provenance records: cores, OS and architecture, jax."""
    out = []
    for d in docs:
        m = _meta(d)
        cores = m.get("cores") or m.get("cpus")
        if cores is None:
            devices = m.get("devices")
            cores = devices if isinstance(devices, int) else len(devices)
        platform = m.get("platform") or m.get("machine") or ""
        system = platform.split("-")[0]
        arch = next((p for p in ("x86_64", "aarch64", "arm64") if p in platform), "")
        jax = (m.get("versions") or {}).get("jax") or m.get("jax")
        text = f"{cores} CPU cores, {system} {arch}".rstrip()
        out.append(text + (f", jax {jax}" if jax else ""))
    return listing(dict.fromkeys(out))


# ------------------------------------------------------------- work-precision

TARGET = (1e-4, 1e-2)  # V: the accuracies the targets are stated at (work_precision.py)
SOLVERS = {
    "default": "energyjax rodas5",
    "pooled": "energyjax rodas5-pooled",
    "unrolled": "energyjax rodas5-unrolled",
    "rodas4": "energyjax rodas4",
    "rodas3p": "energyjax rodas3p",
    # without the cost quadratures (simulate(..., quadratures=False)), chunks and pooled
    "state": "energyjax rodas5-state",
    "statepooled": "energyjax rodas5-state-pooled",
}
PEERS = {
    "casadi": "casadi cvodes",
    "lsoda": "scipy LSODA",
    "bdf": "scipy BDF",
    "radau": "scipy Radau",
    # the peers in their leanest form: the three states alone (SciPy's with the exact
    # Jacobian)
    "casadilean": "casadi cvodes, state only",
    "lsodalean": "scipy LSODA, state only, exact Jacobian",
    "bdflean": "scipy BDF, state only, exact Jacobian",
}
PEER_TARGETS = {"casadi": 5.0, "lsoda": 100.0, "casadilean": 5.0, "lsodalean": 100.0}


def interpolate(points, x):
    """log-log interpolation of y at `x` from (x, y) points; None outside their range
    (`work_precision.interpolate`, `network_scaling.interpolate`)."""
    pts = sorted((a, b) for a, b in points if a and a > 0 and b and b > 0)
    if len(pts) < 2 or not pts[0][0] <= x <= pts[-1][0]:
        return None
    lx = math.log(x)
    for i in range(len(pts) - 1):
        (x0, y0), (x1, y1) = pts[i], pts[i + 1]
        if x0 <= x <= x1:
            if x1 == x0:
                return y0
            t = (lx - math.log(x0)) / (math.log(x1) - math.log(x0))
            return math.exp(math.log(y0) + t * (math.log(y1) - math.log(y0)))
    return None


#: the leanest peers' targets are stated from 1e-5 V (the performance issue's range)
LEAN_TARGET = (1e-5, 1e-2)


def wp_ratios(doc, tool, peer):
    """energyjax `tool`'s throughput over `peer`'s at each peer error in the target
    range (`LEAN_TARGET` for a peer in its leanest form), the energyjax points
    interpolated log-log."""
    lo, hi = LEAN_TARGET if "state only" in peer else TARGET
    rows = doc["rows"]
    ours = [(r["error_V"], r["traj_per_s"]) for r in rows if r["tool"] == tool]
    out = []
    for r in rows:
        if r["tool"] != peer or not r.get("traj_per_s"):
            continue
        if not lo <= r["error_V"] <= hi:
            continue
        w = interpolate(ours, r["error_V"])
        if w is not None:
            out.append(w / r["traj_per_s"])
    return out


def _ratio_span(solver, peer):
    def fn(*docs):
        return span(
            [q for d in docs for q in wp_ratios(d, SOLVERS[solver], PEERS[peer])],
            suffix="×",
        )

    fn.__doc__ = (
        f"{SOLVERS[solver]} over {PEERS[peer]} at the peer's errors in "
        "1e-4 to 1e-2 V, min–max over the runs."
    )
    return fn


def _runs_met(solver, peer):
    def fn(*docs):
        target = PEER_TARGETS[peer]
        met = sum(min(wp_ratios(d, SOLVERS[solver], PEERS[peer])) >= target for d in docs)
        return runs(met, len(docs))

    fn.__doc__ = (
        f"In how many runs {SOLVERS[solver]} reached {PEER_TARGETS[peer]:g}× "
        f"{PEERS[peer]} at every matched point."
    )
    return fn


for _s in SOLVERS:
    for _p in PEERS:
        figure(f"{_p}_ratio_{_s}")(_ratio_span(_s, _p))
        if _p in PEER_TARGETS:
            figure(f"{_p}_runs_met_{_s}")(_runs_met(_s, _p))


@figure("us_per_step")
def _us_per_step(*docs):
    """µs per step per trajectory per core, every energyjax row of the runs."""
    return span(
        [
            r["us_per_step_per_core"]
            for d in docs
            for r in d["rows"]
            if r["tool"].startswith("energyjax")
        ]
    )


def _us_per_step_of(solver):
    def fn(*docs):
        return span([r["us_per_step_per_core"] for d in docs for r in d["rows"]
                     if r["tool"] == SOLVERS[solver]])

    fn.__doc__ = f"µs per step per trajectory per core of {SOLVERS[solver]}, over the runs."
    return fn


for _s in ("default", "state", "statepooled"):
    figure(f"us_per_step_{_s}")(_us_per_step_of(_s))


@figure("us_per_step_rodas3p")
def _us_per_step_rodas3p(*docs):
    return span(
        [
            r["us_per_step_per_core"]
            for d in docs
            for r in d["rows"]
            if r["tool"] == SOLVERS["rodas3p"]
        ]
    )


@figure("rodas3p_over_rodas5")
def _rodas3p_over_rodas5(*docs):
    """Rodas3P's throughput over Rodas5's at every peer point in the target range."""
    out = []
    for d in docs:
        for peer in PEERS.values():
            a = wp_ratios(d, SOLVERS["rodas3p"], peer)
            b = wp_ratios(d, SOLVERS["default"], peer)
            out += [x / y for x, y in zip(a, b)]
    return span(out)


@figure("rodas3p_error_over_rodas5")
def _rodas3p_error(*docs):
    """Rodas3P's error over Rodas5's at the same rtol."""
    out = []
    for d in docs:
        ours = {
            r["rtol"]: r["error_V"] for r in d["rows"] if r["tool"] == SOLVERS["default"]
        }
        out += [
            r["error_V"] / ours[r["rtol"]]
            for r in d["rows"]
            if r["tool"] == SOLVERS["rodas3p"] and r["rtol"] in ours
        ]
    return span(out, suffix="×")


# ---------------------------------------------------- compile time, step profile


def _compile(solver, field):
    def fn(*logs):
        return span(
            [r[field] for log in logs for r in json_lines(log) if r["solver"] == solver],
            fmt=fixed,
        )

    fn.__doc__ = f"`{field}` of `compile_time.py {solver}`, min–max over its runs [s]."
    return fn


for _solver, _name in (
    ("rodas5", "default"),
    ("rodas5-pooled", "pooled"),
    ("rodas5-unrolled", "unrolled"),
    ("rodas5-state", "state"),
):
    figure(f"compile_solve_{_name}")(_compile(_solver, "batched_solve_compile_s"))
    figure(f"compile_trace_{_name}")(_compile(_solver, "of_which_trace_s"))
    figure(f"compile_xla_{_name}")(_compile(_solver, "xla_compile_s"))
    figure(f"compile_tuning_forward_{_name}")(_compile(_solver, "tuning_first_forward_s"))
    figure(f"compile_tuning_grad_{_name}")(
        _compile(_solver, "tuning_first_value_and_grad_s")
    )


def _fused(chunk, variant, field):
    def fn(doc):
        (row,) = [r for r in doc["rows"] if (r["chunk"], r["variant"]) == (chunk, variant)]
        if field == "us":
            return num(row["us_per_step_per_trajectory"])
        if field == "kernels":
            return str(round(row["kernels_per_step"]))
        if field == "steps":
            return f"{row['steps_max']} ({num(row['steps_mean'], 3)})"
        if field == "compile":
            return fixed(row["trace_s"] + row["compile_s"])
        raise KeyError(field)

    fn.__doc__ = f"`fused_step.py`'s {variant} at a chunk of {chunk}: {field}."
    return fn


for _chunk in (128, 512, 2048):
    for _variant in ("energyjax", "energyjax-state", "fused-quadratures", "fused-state"):
        for _field in ("us", "kernels", "steps", "compile"):
            figure(f"fused_{_chunk}_{_variant}_{_field}")(_fused(_chunk, _variant, _field))


def _profile(log, n_save=201):
    return next(r for r in json_lines(log) if r.get("n_save") == n_save)


@figure("profile_kernels")
def _profile_kernels(log):
    """XLA kernels a batched step launches (`step_profile.py`, 201 save points)."""
    return num(_profile(log)["kernels_per_step"], 3)


@figure("profile_us")
def _profile_us(log):
    return num(_profile(log)["us_per_step_per_trajectory"])


@figure("profile_gflops")
def _profile_gflops(log):
    return num(_profile(log)["gflop_per_s"])


@figure("profile_flops")
def _profile_flops(log):
    return rounded(
        next(r for r in json_lines(log) if "flops_per_step_per_trajectory" in r)[
            "flops_per_step_per_trajectory"
        ]
    )


# ----------------------------------------------------------------- step control


@figure("pi_steps_scenario")
def _pi_steps_scenario(doc):
    """PI (0.2, 0.4) steps at the same error over integral control's, the scenario."""
    return span(doc["relative_work"]["scenario"]["PI 0.2/0.4"], fmt=fixed2)


@figure("pi_fewer_steps_scenario")
def _pi_fewer(doc):
    w = doc["relative_work"]["scenario"]["PI 0.2/0.4"]
    return span([100 * (1 - x) for x in w], suffix=" %")


def _pi_loops(*loops):
    def fn(doc):
        return span(
            [x for loop in loops for x in doc["relative_work"][loop]["PI 0.2/0.4"]],
            fmt=fixed2,
        )

    fn.__doc__ = f"PI (0.2, 0.4) over integral control's steps: {', '.join(loops)}."
    return fn


figure("pi_steps_brayton_moser")(_pi_loops("rlc-timevarying Brayton-Moser"))
figure("pi_steps_generator_fblc")(_pi_loops("generator FBLC"))
figure("pi_steps_rlc_fblc")(_pi_loops("rlc-constant FBLC", "rlc-timevarying FBLC"))
figure("pi_steps_other_loops")(
    _pi_loops(
        "rlc-constant proportional",
        "rlc-constant SMC",
        "rlc-timevarying SMC",
        "generator droop",
        "generator SMC",
    )
)


@figure("pi_error_at_1e-2")
def _pi_error(doc):
    """The scenario's error at rtol 1e-2: integral control's, then PI (0.2, 0.4)'s [V]."""
    e = {r["controller"]: r["error"] for r in doc["scenario"] if r["rtol"] == 1e-2}
    return f"{num(e['I'])} V under it and {num(e['PI 0.2/0.4'])} V"


# -------------------------------------------------------------------- first step


def _first_step(dt0, rtol):
    def fn(doc):
        return fixed(
            next(
                r["mean_steps"]
                for r in doc["rows"]
                if r["dt0"] == dt0 and r["rtol"] == rtol
            )
        )

    fn.__doc__ = f"Mean steps with dt0 = {dt0} at rtol {rtol:g}."
    return fn


for _dt0 in ("1e-6", "1e-4", "none"):
    for _rtol in (1e-2, 1e-4, 1e-6, 1e-8):
        figure(f"first_step_{_dt0}_{_rtol:.0e}".replace("e-0", "e-"))(
            _first_step(_dt0, _rtol)
        )


def _first_step_saving(rtol):
    def fn(doc):
        m = {(r["dt0"], r["rtol"]): r["mean_steps"] for r in doc["rows"]}
        return num(100 * (1 - m["1e-4", rtol] / m["1e-6", rtol])) + " %"

    fn.__doc__ = (
        f"The share of steps a fixed 1e-4 s first step saves against 1e-6 s, rtol {rtol:g}."
    )
    return fn


for _rtol in (1e-2, 1e-4, 1e-6, 1e-8):
    figure(f"first_step_saving_{_rtol:.0e}".replace("e-0", "e-"))(_first_step_saving(_rtol))


# --------------------------------------------------------------- batches, pooling


# the pooled strategy's label: `Pooled` since the front door took a batching argument,
# `simulate_batch` in the runs made before
_POOLED = ("Pooled", "simulate_batch")


def _pool_median(doc, config):
    """The median throughput of `config`; a `{pooled}` in it matches either label."""
    names = {config.format(pooled=p) for p in _POOLED}
    return next(r["traj_per_s_median"] for r in doc["rows"] if r["config"] in names)


@figure("pooling_gain")
def _pooling_gain(doc):
    """`simulate_batch` with 64 and 128 lanes over `chunked_vmap`'s median throughput,
    2 devices."""
    base = _pool_median(doc, "chunked_vmap 128, 2 devices")
    return span(
        [
            _pool_median(doc, f"{{pooled}} {n} lanes, 2 devices") / base
            for n in (64, 128)
        ],
        fmt=lambda x: num(x, 3),
        suffix="×",
    )


@figure("pooling_gain_one_device")
def _pooling_gain_one(doc):
    return (
        num(
            _pool_median(doc, "{pooled} 64 lanes, 1 device")
            / _pool_median(doc, "chunked_vmap 128, 1 device"),
            3,
        )
        + "×"
    )


@figure("pooling_idle")
def _pooling_idle(doc):
    """The share of lane-steps idle in chunks of 128 under `vmap` (1 - mean/max)."""
    return num(100 * (1 - doc["meta"]["chunked_mean_over_max"])) + " %"


def _mc_pool(experiment):
    def fn(doc):
        rate = {
            r["config"].split(",")[0]: r["rate_median"]
            for r in doc["rows"]
            if r["experiment"] == experiment
        }
        pooled = next(rate[p] for p in _POOLED if p in rate)
        return num(pooled / rate["vmap"], 3) + "×"

    fn.__doc__ = (
        f"Monte Carlo samples/s after the first chunk, pooled over vmap: {experiment}."
    )
    return fn


figure("mc_pooling_gain_rlc")(_mc_pool("rlc-timevarying"))
figure("mc_pooling_gain_generator")(_mc_pool("generator"))


@figure("mc_rate")
def _mc_rate(*docs):
    """Monte Carlo samples/s after the first (compiling) chunk, over every N of the runs."""
    return span([r["samples_per_s_after_first_chunk"] for d in docs for r in d["rows"]])


@figure("mc_first_chunk")
def _mc_first_chunk(*docs):
    return span([r["first_chunk_s"] for d in docs for r in d["rows"]], fmt=fixed)


@figure("mc_peak_rss")
def _mc_peak_rss(*docs):
    """Peak RSS [MiB] for each N, in increasing N."""
    rows = sorted((r for d in docs for r in d["rows"]), key=lambda r: r["n"])
    return listing(
        [
            num(r["peak_rss_mib"], 3)
            if r["peak_rss_mib"] < 1000
            else num(r["peak_rss_mib"], 4)
            for r in rows
        ]
    )


@figure("mc_wall_100k")
def _mc_wall_100k(doc):
    return fixed(next(r["wall_s"] for r in doc["rows"] if r["n"] == 100_000))


# ------------------------------------------------------- one tuning step, gradient


@figure("tuning_step_ratio")
def _tuning_step_ratio(doc):
    """Value and gradient over the forward pass, every preset."""
    return span([r["ratio"] for r in doc["rows"]], suffix="×")


def _tuning_vg(experiment):
    def fn(doc):
        return fixed(next(r["value_and_grad_s"] for r in doc["rows"]
                          if r["experiment"] == experiment), 3)

    fn.__doc__ = f"One tuning value and gradient [s], compiled: {experiment}."
    return fn


for _exp in ("rlc-constant", "rlc-timevarying", "generator"):
    figure(f"tuning_vg_{_exp}")(_tuning_vg(_exp))


@figure("tuning_first_vg")
def _tuning_first_vg(doc):
    """The first call of value and gradient (compile included) [s], over the presets."""
    return span([r["first_call_value_and_grad_s"] for r in doc["rows"]], fmt=fixed)


@figure("mc_rate_wall")
def _mc_rate_wall(*docs):
    """Monte Carlo samples/s over the whole run, compile included."""
    return span([r["samples_per_s"] for d in docs for r in d["rows"]])


@figure("wall")
def _wall(doc):
    """A run's wall time [s] (`{"wall_s": ...}`)."""
    return fixed(doc["wall_s"])


@figure("tuning_one_tangent_ratio")
def _tuning_one_tangent(doc):
    return span([r["one_tangent_ratio"] for r in doc["rows"]], suffix="×")


@figure("tuning_tangent_cost")
def _tuning_tangent_cost(doc):
    """Forward passes one tangent adds to the primal (one-tangent ratio less one)."""
    return span([r["one_tangent_ratio"] - 1 for r in doc["rows"]])


def _mode_rows(doc, mode):
    return sorted(
        (r for r in doc["rows"] if r["mode"] == mode), key=lambda r: r["n_params"]
    )


@figure("reverse_mode_ratio")
def _reverse_ratio(doc):
    """Reverse mode's value and gradient over a value, at every parameter count."""
    return span([r["ratio_to_value"] for r in _mode_rows(doc, "reverse")], suffix="×")


@figure("sensitivity_ratio_2")
def _sensitivity_ratio_2(doc):
    """Sensitivity mode's value and gradient over a value at the fewest parameters."""
    return num(_mode_rows(doc, "sensitivity")[0]["ratio_to_value"]) + "×"


def _ratios(mode):
    def fn(doc):
        """A mode's value and gradient over a value, at each parameter count."""
        return listing([f"{num(r['ratio_to_value'])}× at {r['n_params']}"
                        for r in _mode_rows(doc, mode)])
    return fn


for _mode in ("sensitivity", "forward"):
    figure(f"{_mode}_ratios")(_ratios(_mode))


@figure("sensitivity_per_parameter")
def _sensitivity_per_parameter(doc):
    """The forward passes each parameter adds in sensitivity mode (first to last count)."""
    rows = _mode_rows(doc, "sensitivity")
    a, b = rows[0], rows[-1]
    return num(
        (b["ratio_to_value"] - a["ratio_to_value"]) / (b["n_params"] - a["n_params"])
    )


@figure("sensitivity_speedup")
def _sensitivity_speedup(doc):
    """Forward mode's wall time over sensitivity mode's, over the parameter counts."""
    fwd = {r["n_params"]: r["wall_s"] for r in _mode_rows(doc, "forward")}
    return span([fwd[r["n_params"]] / r["wall_s"] for r in _mode_rows(doc, "sensitivity")],
                suffix="×")


@figure("sensitivity_agreement")
def _sensitivity_agreement(doc):
    """The largest relative difference of sensitivity mode's gradient from forward's."""
    worst = max(r["max_rel_grad_difference"] for r in _mode_rows(doc, "sensitivity"))
    return f"{worst:.0e}"


@figure("gradient_modes_compile")
def _gradient_modes_compile(doc):
    """First calls [s]: reverse mode's, then forward mode's."""
    first = {
        m: [r["first_call_s"] for r in _mode_rows(doc, m)] for m in ("reverse", "forward")
    }
    return (
        f"{span(first['reverse'], fmt=lambda x: num(x))} s against "
        f"{span(first['forward'], fmt=lambda x: num(x))} s"
    )


# ----------------------------------------------------- tuning against derivative-free

METHODS = {
    "nelder_mead": ("SciPy Nelder-Mead",),
    "lbfgsb": ("SciPy L-BFGS-B (energyjax gradient)",),
    "energyjax_lbfgs": ("energyjax tune, L-BFGS",),
    "cmaes": ("CMA-ES (cma, sigma0 1, seed 0)", "CMA-ES (cma, sigma0 1, seed 1)"),
    "evosax": ("CMA-ES (evosax, sigma0 1, seed 0)", "CMA-ES (evosax, sigma0 1, seed 1)"),
    "energyjax_global": ("energyjax tune_global (default, design seed 0)",
                         "energyjax tune_global (default, design seed 1)",
                         "energyjax tune_global (16 candidates, 2 polishes)"),
}


def _evals(method):
    def fn(doc):
        found = [
            doc["methods"][m]["within_1pct"]["evals"]
            for m in METHODS[method]
            if m in doc["methods"] and doc["methods"][m]["within_1pct"]
        ]
        return span(found) if found else "not reached"

    fn.__doc__ = f"Forward-equivalent evaluations to 1 % of the best cost: {method}."
    return fn


def _best(method):
    def fn(doc):
        return span([doc["methods"][m]["best"] for m in METHODS[method]
                     if m in doc["methods"]], fmt=lambda x: num(x, 4))

    fn.__doc__ = f"The lowest training cost each run of {method} found."
    return fn


for _m in METHODS:
    figure(f"evals_{_m}")(_evals(_m))
    figure(f"best_{_m}")(_best(_m))


@figure("baseline_grad_ratio")
def _baseline_grad_ratio(doc):
    """The value and gradient's cost in forward passes in a baseline run."""
    return num(doc["ratio"])


def _reached(method):
    def fn(doc):
        ran = [m for m in METHODS[method] if m in doc["methods"]]
        hit = sum(1 for m in ran if doc["methods"][m]["within_1pct"])
        words = {1: "one", 2: "two", 3: "three"}
        if hit == len(ran):
            return f"{words.get(hit, hit)} seeds" if hit > 1 else "one seed"
        return f"{words.get(hit, hit)} of {words.get(len(ran), len(ran))} seeds"

    fn.__doc__ = f"How many of the seeds of {method} came within 1 % of the best cost."
    return fn


figure("cmaes_reached")(_reached("cmaes"))
figure("global_reached")(_reached("energyjax_global"))
figure("evosax_reached")(_reached("evosax"))


@figure("best_any")
def _best_any(doc):
    """The lowest training cost any method found."""
    return num(doc["best"], 4)


def _over(doc, method, reference):
    """`method`'s evaluations to 1 % over `reference`'s slowest seed's; where no seed of
    `method` came within 1 % in its budget, more than the budget over them."""
    m = doc["methods"]
    ref = max(m[k]["within_1pct"]["evals"] for k in METHODS[reference]
              if k in m and m[k]["within_1pct"])
    hits = [m[k]["within_1pct"]["evals"] for k in METHODS[method]
            if k in m and m[k]["within_1pct"]]
    if not hits:
        return f"more than {num(doc['budget'] / ref)}×"
    return num(min(hits) / ref) + "×"


@figure("cmaes_over_gradient")
def _cmaes_over_gradient(doc):
    """CMA-ES's evaluations to 1 % over L-BFGS-B's (energyjax gradient)."""
    return _over(doc, "cmaes", "lbfgsb")


@figure("schedule_global_ratio")
def _schedule_global_ratio(doc):
    """A value and gradient of the schedule as an ordinary tuning problem, in forward
    passes (the default's gradient mode for its parameters)."""
    return num(doc["global_ratio"])


@figure("cmaes_over_global")
def _cmaes_over_global(doc):
    """CMA-ES's evaluations to 1 % over the global start's (its slower design seed)."""
    return _over(doc, "cmaes", "energyjax_global")


def _scaling(method):
    def fn(doc):
        return span(
            [
                r["methods"][method]["within_1pct"]["evals"]
                for r in doc["runs"]
                if method in r["methods"] and r["methods"][method]["within_1pct"]
            ]
        )

    fn.__doc__ = f"Evaluations to 1 % over the gain schedules that reached it: {method}."
    return fn


figure("scaling_evals_gradient")(_scaling(METHODS["lbfgsb"][0]))
figure("scaling_evals_cmaes")(_scaling(METHODS["cmaes"][0]))


@figure("scaling_parameters")
def _scaling_parameters(doc):
    """The parameter counts of the sweep (two gains per band)."""
    return span([2 * r["schedule"] for r in doc["runs"]], fmt=count)


@figure("rlc_applied_voltage")
def _rlc_applied_voltage(doc):
    """The RLC's applied voltage over every gain and study measured, without limits [V]."""
    rows = [r for r in doc["rows"] if r["study"].startswith("rlc")]
    return f"{num(min(r['u_min'] for r in rows))}–{num(max(r['u_max'] for r in rows))}"


@figure("rlc_rated_input")
def _rlc_rated_input(doc):
    lo, hi = next(r["rated_u"] for r in doc["rows"] if r["study"].startswith("rlc"))
    return f"{num(lo)}–{num(hi)}"


def _valve(gains):
    def fn(doc):
        return num(
            next(
                r["u_max"]
                for r in doc["rows"]
                if r["study"] == "generator" and r["gains"] == gains
            )
        )

    fn.__doc__ = (
        f"The valve travel the generator's FBLC asks for at the {gains} gains [cm]."
    )
    return fn


figure("generator_valve_paper")(_valve("paper"))
figure("generator_valve_tuned")(_valve("published tuned"))


@figure("generator_valve_rated")
def _valve_rated(doc):
    return num(next(r["rated_u"][1] for r in doc["rows"] if r["study"] == "generator"), 3)


# ------------------------------------------------------------------------ networks


def _net_rows(doc, n, kind, method):
    return [
        r
        for r in doc["rows"]
        if r["n"] in n and r["kind"] in kind and r["method"] == method
    ]


def _net_us(n, kind, method):
    def fn(*docs):
        return span(
            [
                r["us_per_step_per_component"]
                for d in docs
                for r in _net_rows(d, n, kind, method)
            ]
        )

    fn.__doc__ = f"µs per step per component: {method}, N in {n}, {kind}."
    return fn


def _net_ratio(n, kind, method):
    def fn(*docs):
        out = []
        for d in docs:
            for size in n:
                for k in kind:
                    ours = [
                        (r["error_V"], r["wall_s"])
                        for r in _net_rows(d, (size,), (k,), method)
                    ]
                    for r in _net_rows(d, (size,), (k,), "scipy"):
                        w = interpolate(ours, r["error_V"]) if r["error_V"] else None
                        if w is not None:
                            out.append(r["wall_s"] / w)
        return span(out, suffix="×")

    fn.__doc__ = (
        f"Throughput over SciPy BDF's at its accuracy: {method}, N in {n}, {kind} "
        "(`network_scaling.report`)."
    )
    return fn


BOTH = ("radial", "meshed")
for _name, _n, _kind in (
    ("1000", (1000,), BOTH),
    ("1000_radial", (1000,), ("radial",)),
    ("1000_meshed", (1000,), ("meshed",)),
    ("100", (100,), BOTH),
    ("10", (10,), BOTH),
    ("up_to_100", (10, 100), BOTH),
):
    figure(f"net_us_sparse_{_name}")(_net_us(_n, _kind, "sparse"))
    figure(f"net_ratio_sparse_{_name}")(_net_ratio(_n, _kind, "sparse"))
for _n in (10, 100):
    figure(f"net_us_dense_{_n}")(_net_us((_n,), BOTH, "dense"))
    figure(f"net_ratio_dense_{_n}")(_net_ratio((_n,), BOTH, "dense"))
figure("net_ratio_superlu_1000")(_net_ratio((1000,), BOTH, "superlu"))


def _net_compile_at(n, method):
    def fn(doc):
        return span([max(r["compile_s"] for r in _net_rows(doc, (n,), (kind,), method))
                     for kind in BOTH], fmt=fixed)

    fn.__doc__ = f"The {method} step's compile at N = {n} [s], radial and meshed."
    return fn


figure("net_compile_sparse_100")(_net_compile_at(100, "sparse"))
figure("net_compile_dense_100")(_net_compile_at(100, "dense"))


@figure("net_detect")
def _net_detect(doc):
    """The sparsity pattern's detection [s], over the networks."""
    return span([r["detect_s"] for r in doc["rows"] if r["method"] == "sparse"], fmt=fixed)


@figure("net_scipy_njev_1000")
def _net_njev(doc):
    """The Jacobians SciPy's BDF evaluates per run at N = 1 000."""
    return span([r["njev"] for r in _net_rows(doc, (1000,), BOTH, "scipy")], fmt=count)


@figure("net_cores")
def _net_cores(doc):
    """The cores each run's process was held to ('both cores' where not held)."""
    c = doc["meta"].get("cores")
    return "both cores" if not c else ("one core" if c == 1 else f"{c} cores")


@figure("net_superlu_over_sparse")
def _net_superlu_over_sparse(doc):
    """A SuperLU step's cost over the sparse (XLA) step's, per size, kind and tolerance."""
    out = []
    for r in doc["rows"]:
        if r["method"] != "superlu":
            continue
        s = [
            q
            for q in _net_rows(doc, (r["n"],), (r["kind"],), "sparse")
            if q["tol"] == r["tol"]
        ]
        out.append(r["us_per_step_per_component"] / s[0]["us_per_step_per_component"])
    return span(out, suffix="×")


@figure("net_compile_sparse_1000")
def _net_compile(*docs):
    """The sparse step's compile at N = 1 000 [s], radial and meshed (the first call less
    the best; the rows after a network's first reuse its compiled code)."""
    return span(
        [
            max(r["compile_s"] for r in _net_rows(d, (1000,), (kind,), "sparse"))
            for d in docs
            for kind in BOTH
        ],
        fmt=fixed,
    )


def _lk(batching, key):
    def fn(doc):
        return span([r[key] for r in doc["rows"] if r["batching"] == batching])

    fn.__doc__ = f"XLA kernels {key.replace('_', ' ')}, {batching} (`loop_kernels.py`)."
    return fn


for _b in ("chunks", "pooled"):
    figure(f"lk_{_b}_per_step")(_lk(_b, "kernels_per_step"))
    figure(f"lk_{_b}_per_iteration")(_lk(_b, "kernels_per_iteration"))


@figure("lk_lanes")
def _lk_lanes(doc):
    """Lanes per loop iteration, chunked and pooled."""
    lanes = {r["batching"]: r["lanes"] for r in doc["rows"]}
    return f"{lanes['chunks']} and {lanes['pooled']}"


@figure("gp_ratio")
def _gp_ratio(*docs):
    """energyjax's value and gradient over CasADi's, wall at CasADi's gradient error
    (`gradient_peers.py`), at every CasADi point within energyjax's range."""
    return span([r["ratio"] for d in docs for r in d["ratios"] if r["ratio"] is not None],
                suffix="×")


@figure("gp_casadi_errors")
def _gp_casadi_errors(*docs):
    """CasADi's largest relative gradient error over its tolerances."""
    errs = [r["grad_rel_error"] for d in docs for r in d["rows"] if r["tool"] == "casadi"]
    return f"{sci(min(errs))} to {sci(max(errs))}"


@figure("gp_compile")
def _gp_compile(*docs):
    """The compile of energyjax's batched value and gradient [s]."""
    return span([r["compile_s"] for d in docs for r in d["rows"] if r["tool"] == "energyjax"],
                fmt=fixed)


@figure("gp_n")
def _gp_n(doc):
    """The profiles in the batch."""
    return count(doc["meta"]["n"])


M0_COMMUNICATION = (
    5.4  # W/s: the SMC gain M∘ of network_communication.py (M0, M1 = 5.4, 2.9)
)


def _sampled(doc, law=None):
    return [
        r
        for r in doc["rows"]
        if r["period_ms"] is not None and (law is None or r["law"] == law)
    ]


@figure("comm_ideal_error")
def _comm_ideal(doc):
    """The energy laws' worst peak error with ideal communication [V]."""
    return sci(
        max(
            r["peak_error_V"]
            for r in doc["rows"]
            if r["period_ms"] is None and r["law"] in ("fblc", "smc-tanh")
        )
    )


@figure("comm_error_fastest_mV")
def _comm_fastest(doc):
    """The worst node's peak error at the shortest period, the worse law [mV]."""
    fastest = min(r["period_ms"] for r in _sampled(doc))
    return num(
        1e3 * max(r["peak_error_V"] for r in _sampled(doc) if r["period_ms"] == fastest)
    )


@figure("comm_error_slowest")
def _comm_slowest(doc):
    """The worst node's peak error at the longest period, the worse law [V]."""
    slowest = max(r["period_ms"] for r in _sampled(doc))
    return num(max(r["peak_error_V"] for r in _sampled(doc) if r["period_ms"] == slowest))


@figure("comm_periods")
def _comm_periods(doc):
    return span([r["period_ms"] for r in _sampled(doc)], fmt=lambda x: f"{x:g}")


@figure("comm_fblc_condition")
def _comm_condition(doc):
    """Share of instants where the FBLC condition holds at the worst node, sampled."""
    return span(
        [100 * r["fblc_condition_worst_node"] for r in _sampled(doc, "fblc")], suffix=" %"
    )


@figure("comm_qm_over_m0")
def _comm_qm(doc):
    """The largest estimation error |Q̇ᵐ| over the SMC gain M∘, sampled."""
    return span(
        [r["max_abs_Qm"] / M0_COMMUNICATION for r in _sampled(doc, "smc-tanh")], suffix="×"
    )


def _comm_law(law):
    def fn(doc):
        return num(next(r["steady_state_error_V"] for r in doc["rows"] if r["law"] == law))

    fn.__doc__ = (
        f"The worst node's steady-state error under {law}, ideal communication [V]."
    )
    return fn


figure("comm_droop_error")(_comm_law("droop"))
figure("comm_proportional_error")(_comm_law("proportional"))


def _change(before, after):
    def fn(doc):
        return num(100 * abs(doc[after] / doc[before] - 1)) + " %"

    fn.__doc__ = f"|{after} / {before} − 1|, in per cent."
    return fn


figure("net_train_change")(_change("train_before", "train_after"))
figure("net_val_change")(_change("val_before", "val_after"))


@figure("net_iterations")
def _net_iterations(doc):
    return str(doc["steps"])


@figure("net_gains")
def _net_gains(doc):
    return (
        "("
        + ", ".join(
            num(g) if g < 1 else num(g, 4) if g >= 1000 else num(g) for g in doc["gains"]
        )
        + ")"
    )


@figure("net_max_gain_change")
def _net_max_gain_change(doc):
    change = max(abs(g / g0 - 1) for g, g0 in zip(doc["gains"], doc["initial_gains"]))
    return num(100 * change) + " %"


def _baseline(*methods):
    def fn(doc):
        best = next(r["best"] for r in doc["rows"] if r["method"] in methods)
        return num(doc["start_cost"] / best) + "×"

    fn.__doc__ = f"The start cost over {methods[0]}'s best (ring4, one shared pair)."
    return fn


figure("net_cmaes_factor")(_baseline("CMA-ES"))
figure("net_nelder_mead_factor")(_baseline("Nelder-Mead"))
figure("net_global_factor")(_baseline("energyjax global start (16 candidates, 1 polish)",
                                      "energyjax global start"))


@figure("net_grad_ratio")
def _net_grad_ratio(doc):
    """A value and gradient over a value in a network baseline run."""
    return num(doc["grad_ratio"])


@figure("net_evals_to_1pct")
def _net_evals_to_1pct(doc):
    """Forward-pass equivalents to 1 % of the best, per method (ring4, one shared pair)."""
    names = {"CMA-ES": "CMA-ES", "Nelder-Mead": "Nelder–Mead",
             "energyjax L-BFGS": "L-BFGS",
             "energyjax global start (16 candidates, 1 polish)": "the global start",
             "energyjax global start": "the global start"}
    return ", ".join(f"{names.get(r['method'], r['method'])} "
                     + ("not reached" if r["evals_to_1pct"] is None
                        else num(r["evals_to_1pct"]))
                     for r in doc["rows"])


def _net_change(method):
    def fn(doc):
        best = next(r["best"] for r in doc["rows"] if r["method"] == method)
        return num(100 * (1 - best / doc["start_cost"]), 1) + " %"

    fn.__doc__ = f"How far {method} lowered the start cost."
    return fn


figure("net_lbfgs_change")(_net_change("energyjax L-BFGS"))
figure("net_projected_change")(_net_change("energyjax L-BFGS, projected bounds"))


@figure("net_cmaes_gains")
def _net_cmaes_gains(doc):
    gains = next(r["gains"] for r in doc["rows"] if r["method"] == "CMA-ES")
    return "(" + ", ".join(num(g, 3) if g < 1000 else num(g, 4) for g in gains) + ")"


@figure("net_winner_sources")
def _net_winner_sources(doc):
    """The ring sizes at which CMA-ES found the lowest cost."""
    wins = [
        str(r["sources"])
        for r in doc["runs"]
        if min(r["rows"], key=lambda q: q["best"])["method"] == "CMA-ES"
    ]
    return listing(wins)


@figure("net_gradient_cost")
def _net_gradient_cost(doc):
    """A reverse-mode value and gradient through the sampled link, in values."""
    return span([r["grad_ratio"] for r in doc["runs"]])


@figure("net_sources")
def _net_sources(doc):
    return span([r["sources"] for r in doc["runs"]], fmt=count)


@figure("fixed_x0_collapsed")
def _fixed_x0_collapsed(doc):
    """From the paper's fixed initial state: the profiles that lose the operating point
    (`port_collapse`), of those run (`rlc_fblc.py`)."""
    fx = doc["fixed_x0"]
    counts = dict(zip(fx["status_names"], fx["energyjax_status_counts"]))
    return f"{counts['port_collapse']} of {fx['n']}"


@figure("fixed_x0_finished")
def _fixed_x0_finished(doc):
    fx = doc["fixed_x0"]
    return str(dict(zip(fx["status_names"], fx["energyjax_status_counts"]))["ok"])


# ------------------------------------------------------------------ solver choice


def _steps(doc, experiment, controller, solver):
    return next(
        r
        for r in doc
        if r["experiment"] == experiment
        and r["controller"] == controller
        and r["solver"] == solver
    )


def _sc_steps(experiment, controller, solver):
    def fn(doc):
        r = _steps(doc, experiment, controller, solver)
        return (
            count(r["steps"])
            if r["status"] == "ok"
            else f"out of steps ({count(r['steps'])})"
        )

    fn.__doc__ = f"Steps of {experiment} {controller} under {solver}."
    return fn


for _exp, _ctrl, _name in (
    ("rlc-constant", "FBLC", "rlc_fblc"),
    ("rlc-timevarying", "Brayton-Moser", "brayton_moser"),
    ("rlc-timevarying", "FBLC", "rlc_tv_fblc"),
    ("generator", "FBLC", "generator_fblc"),
):
    for _solver in ("rodas5", "kvaerno5", "tsit5"):
        figure(f"steps_{_name}_{_solver}")(_sc_steps(_exp, _ctrl, _solver))


def _over_rodas5(solver):
    def fn(doc):
        out = [
            r["steps"] / _steps(doc, r["experiment"], r["controller"], "rodas5")["steps"]
            for r in doc
            if r["solver"] == solver
            and r["status"] == "ok"
            and r["experiment"].startswith("rlc")
        ]
        return span(out, suffix="×")

    fn.__doc__ = f"{solver}'s steps over Rodas5's on the RLC loops it finishes."
    return fn


figure("kvaerno5_over_rodas5")(_over_rodas5("kvaerno5"))
figure("tsit5_over_rodas5")(_over_rodas5("tsit5"))


# ------------------------------------------------------ round-off, chunks, devices


def _roundoff_rows(log, devices):
    return [r for r in log_table(log) if (r["devices"] == "1") == (devices == 1)]


@figure("roundoff_chunk_sizes")
def _roundoff_chunk_sizes(log):
    """The padded chunk sizes on one device that gave the reference's bits."""
    same = [
        r["chunk size"]
        for r in _roundoff_rows(log, 1)
        if r["chunk size"].isdigit() and r["samples differing"].startswith("0 ")
    ]
    return f"{same[0]} to {same[-1]}"


@figure("roundoff_unpadded")
def _roundoff_unpadded(log):
    return next(
        r["per output"].split()[0]
        for r in log_table(log)
        if r["chunk size"].endswith("unpadded")
    ).replace("e-0", "e-")


@figure("roundoff_devices")
def _roundoff_devices(log):
    """The largest difference per output on several devices, of an output's largest value."""
    rows = _roundoff_rows(log, 4)
    worst = max(rows, key=lambda r: float(r["per output"].split()[0]))
    return sci(float(worst["per output"].split()[0]))


@figure("roundoff_device_count")
def _roundoff_device_count(log):
    return {"2": "two", "4": "four", "8": "eight"}[_roundoff_rows(log, 4)[0]["devices"]]


@figure("roundoff_same_statuses")
def _roundoff_same(log):
    rows = log_table(log)
    same = all(
        r["statuses equal"] == "True" and r["step counts equal"] == "True" for r in rows
    )
    return "the same" if same else "not always the same"


# --------------------------------------------------------------- XLA's CPU emitters

_LLVM_IR = "--xla_cpu_use_fusion_emitters=false"


def _emitter_ratios(results, key):
    """Per round, the LLVM IR emitters' `key` over the default emitters'."""
    rows = results["rows"]
    by = {(r["round"], r["setting"]): r[key] for r in rows}
    return [by[(n, _LLVM_IR)] / v for (n, setting), v in by.items() if setting != _LLVM_IR]


def _median_and_span(values):
    """ "0.64 (0.37–0.83)": the median of the rounds, and their range."""
    v = sorted(values)
    mid = len(v) // 2
    median = v[mid] if len(v) % 2 else 0.5 * (v[mid - 1] + v[mid])
    return f"{fixed2(median)} ({span(v, fixed2)})"


# the LLVM IR emitters' compile, first batch call, first gradient and batch run time over
# the default emitters', per round: the median and the range
for _key, _field in (("emitters_compile_ratio", "compile_s"),
                     ("emitters_batch_first_ratio", "batch_first_s"),
                     ("emitters_grad_first_ratio", "grad_first_s"),
                     ("emitters_run_ratio", "batch_run_s")):
    figure(_key)(lambda results, field=_field: _median_and_span(_emitter_ratios(results, field)))


@figure("emitters_rounds")
def _emitters_rounds(results):
    return str(len({r["round"] for r in results["rows"]}))


# ------------------------------------------------------------- robust tuning

def _robust_row(doc, run):
    """The held-out evaluation of a run's gains under the exact limits."""
    (row,) = [r for r in doc["rows"] if r["gains_from"] == run and r["limits"] == "exact"]
    return row


# per tuning run (`paper`: the paper's gains, untuned): its gains and its held-out costs
for _run, _tag in (("paper", "paper"), ("nominal", "nominal"), ("robust", "robust"),
                   ("robust-from-nominal", "warm")):
    figure(f"robust_gains_{_tag}")(
        lambda doc, run=_run: ", ".join(num(g, 3) for g in _robust_row(doc, run)["gains"]))
    for _field in ("mean_cost", "cvar_cost", "worst_cost"):
        figure(f"robust_{_field.split('_')[0]}_{_tag}")(
            lambda doc, run=_run, field=_field: num(_robust_row(doc, run)[field], 3))
    figure(f"robust_failed_{_tag}")(
        lambda doc, run=_run: str(_robust_row(doc, run)["failed"]))


@figure("robust_n_test")
def _robust_n_test(doc):
    return str(doc["meta"]["n_test"])


@figure("robust_mean_gain")
def _robust_mean_gain(doc):
    """How many times lower the warm-started robust tuning's held-out mean cost is."""
    return fixed(_robust_row(doc, "nominal")["mean_cost"]
                 / _robust_row(doc, "robust-from-nominal")["mean_cost"]) + "×"


# ------------------------------------------------------------- digital control

_DIGITAL_GAINS = {"tuned": [9949.0, 3244.0], "paper": [10.0, 10.0]}


@figure("digital_periods")
def _digital_periods(doc):
    return ", ".join(f"{r['period'] * 1e6:g}" for r in doc["agreement"]
                     if r["gains"] == _DIGITAL_GAINS["tuned"]) + " µs"


def _agreement(doc, gains, period):
    (row,) = [r for r in doc["agreement"]
              if r["gains"] == _DIGITAL_GAINS[gains] and math.isclose(r["period"], period)]
    exact, averaged = row["status"]
    if exact != "ok" or averaged != "ok":
        return f"exact {exact}, averaged {averaged}"
    return (f"{num(100 * row['cost_rel_diff']['tracking'], 2)} %, "
            f"{num(1e3 * row['max_dy_exact_averaged'], 2)} mV")


for _gains in _DIGITAL_GAINS:
    for _period in (2e-5, 5e-5, 1e-4, 2e-4, 5e-4, 1e-3):
        figure(f"digital_agree_{_gains}_{_period * 1e6:g}us")(
            lambda doc, g=_gains, p=_period: _agreement(doc, g, p))

for _name in ("continuous", "pade1", "pade2", "pade2_sensors", "pade2_sensors_noise"):
    figure(f"digital_steps_{_name}")(lambda doc, n=_name: count(doc["solver"][n]["steps"]))


def _tuning_row(doc, ideal, widen, guard, val_stop=True):
    (row,) = [r for r in doc["tuning"]
              if r["ideal"] == ideal and r["widen"] == widen and r["guard"] == guard
              and r["val_stop"] == val_stop]
    return row


_TUNINGS = (("deployable", False, True), ("unguarded", False, False), ("ideal", True, False),
            ("trainopt", False, True))
for _tag, _ideal, _guard in _TUNINGS:
    for _wtag, _widen in (("x1", 1.0), ("x100", 100.0)):
        if _tag == "unguarded" and _widen != 1.0:
            continue

        def _row(doc, i=_ideal, w=_widen, g=_guard, v=_tag != "trainopt"):
            return _tuning_row(doc, i, w, g, v)

        figure(f"digital_tune_{_tag}_{_wtag}_gains")(
            lambda doc, r=_row: ", ".join(num(g, 3) for g in r(doc)["gains"]))
        figure(f"digital_tune_{_tag}_{_wtag}_bounds")(
            lambda doc, r=_row: "{} .. {}".format(*(sci(b[0], 1) for b in r(doc)["bounds"])))
        figure(f"digital_tune_{_tag}_{_wtag}_cost")(
            lambda doc, r=_row: num(r(doc)["val_cost"], 4))
        figure(f"digital_tune_{_tag}_{_wtag}_exact")(
            lambda doc, r=_row: _exact_summary(r(doc)))
        figure(f"digital_tune_{_tag}_{_wtag}_wall")(
            lambda doc, r=_row: num(r(doc)["wall_s"], 3) + " s")


def _exact_summary(row):
    """`"16 of 16 ok"`, or how many ended how, of the tuned gains in the exact loop, and
    the samples where the exact loop and the averaged model disagree on ending ok."""
    checks = [c["exact"]["status"] for c in row["exact_check"]]
    n_ok = checks.count("ok")
    bad = sorted({c for c in checks if c != "ok"})
    split = sum((c["exact"]["status"] == "ok") != (c["averaged"]["status"] == "ok")
                for c in row["exact_check"])
    out = f"{n_ok} of {len(checks)} ok" + (f" ({', '.join(bad)})" if bad else "")
    return out + (f"; {split} ok in one and not the other" if split else "")


def _exact_costs(row):
    """The exact and averaged mean costs over the samples ok in both."""
    both = [c for c in row["exact_check"]
            if c["exact"]["status"] == "ok" and c["averaged"]["status"] == "ok"]
    return (sum(c["exact"]["cost"] for c in both) / max(len(both), 1),
            sum(c["averaged"]["cost"] for c in both) / max(len(both), 1), both)


for _tag, _ideal, _guard in _TUNINGS:
    figure(f"digital_tune_{_tag}_x1_cost_agreement")(
        lambda doc, i=_ideal, g=_guard, v=_tag != "trainopt": _cost_agreement(
            _tuning_row(doc, i, 1.0, g, v)))
    figure(f"digital_tune_{_tag}_x1_worst_sample")(
        lambda doc, i=_ideal, g=_guard, v=_tag != "trainopt": _worst_sample(
            _tuning_row(doc, i, 1.0, g, v)))
    figure(f"digital_tune_{_tag}_x1_tracking_agreement")(
        lambda doc, i=_ideal, g=_guard, v=_tag != "trainopt": _tracking_agreement(
            _tuning_row(doc, i, 1.0, g, v)))


def _tracking_agreement(row):
    """The mean tracking term's relative difference, exact against averaged."""
    both = _exact_costs(row)[2]
    if not both:
        return "–"
    exact = sum(c["exact"]["tracking"] for c in both)
    averaged = sum(c["averaged"]["tracking"] for c in both)
    return num(100 * abs(exact / averaged - 1), 2) + " %"


def _cost_agreement(row):
    exact, averaged, both = _exact_costs(row)
    if not both:
        return "no sample ok in both"
    return num(100 * abs(exact / averaged - 1), 2) + " %"


def _worst_sample(row):
    both = _exact_costs(row)[2]
    if not both:
        return "–"
    return num(100 * max(abs(c["exact"]["cost"] / c["averaged"]["cost"] - 1)
                         for c in both), 2) + " %"


def _shift(doc, ideal, guard, key, val_stop=True):
    a, b = (_tuning_row(doc, ideal, w, guard, val_stop) for w in (1.0, 100.0))
    if key == "gains":
        return num(100 * max(abs(y / x - 1) for x, y in zip(a["gains"], b["gains"])), 2) + " %"
    return num(100 * abs(b["val_cost"] / a["val_cost"] - 1), 2) + " %"


for _tag, _ideal, _guard in (("deployable", False, True), ("ideal", True, False),
                             ("trainopt", False, True)):
    figure(f"digital_{_tag}_gain_shift")(
        lambda doc, i=_ideal, g=_guard, v=_tag != "trainopt": _shift(doc, i, g, "gains", v))
    figure(f"digital_{_tag}_cost_shift")(
        lambda doc, i=_ideal, g=_guard, v=_tag != "trainopt": _shift(doc, i, g, "cost", v))


@figure("digital_exact_profiles")
def _digital_exact_profiles(doc):
    return str(len(doc["tuning"][0]["exact_check"]))


@figure("digital_tune_profiles")
def _digital_tune_profiles(doc):
    return str(doc["meta"]["profiles"])


# ----------------------------------------------------- the loop gain's margins

_LM_LAWS = {"paper": "FBLC, paper's gains", "ideal": "FBLC, tuned (ideal)",
            "deployable": "FBLC, tuned (deployable)",
            "integral": "FBLC with integral action, tuned (deployable)"}


def _lm(doc, law):
    return doc["laws"][_LM_LAWS[law]]


def _lm_gain_margin(doc, law, load):
    m = _lm(doc, law)["margins"][f"{load} W, continuous"]
    g = m["gain_margin"]
    if not math.isfinite(g):
        return "none"
    return (fixed(g, 4) if g < 1.01 else fixed2(g)) + (
        " (DC)" if m["gain_margin_frequency"] == 0 else
        f" at {num(m['gain_margin_frequency'])} rad/s")


def _lm_phase(doc, law):
    ms = _lm(doc, law)["margins"]
    a, b = ms["1000 W, continuous"], ms["1000 W, 10 kHz"]
    return (f"{num(a['phase_margins'][-1])}° → {num(b['phase_margins'][-1])}° at "
            f"{num(a['gain_crossovers'][-1])} rad/s")


def _lm_delay(doc, law):
    return num(1e6 * _lm(doc, law)["margins"]["1000 W, 10 kHz"]["delay_margin"]) + " µs"


def _lm_actuator(doc, law, k):
    r = _lm(doc, law)["actuator_gain_error"][k]
    if r["status"] != "ok":
        return f"{r['status']} at {num(r['t_final'])} s"
    return num(r["y_end"], 3) + " V"


for _law in _LM_LAWS:
    for _load in ("500", "1000", "1500"):
        figure(f"lm_gm_{_law}_{_load}")(
            lambda doc, a=_law, p=_load: _lm_gain_margin(doc, a, p))
    figure(f"lm_pm_{_law}")(lambda doc, a=_law: _lm_phase(doc, a))
    figure(f"lm_dm_{_law}")(lambda doc, a=_law: _lm_delay(doc, a))
    for _k in ("0.98", "1.02", "1.05"):
        figure(f"lm_act_{_law}_{_k}")(lambda doc, a=_law, k=_k: _lm_actuator(doc, a, k))


# ------------------------------------------- the deployable problem's specification

_DS_LAWS = ("fblc-integral", "fblc", "smc", "brayton-moser", "proportional", "droop",
            "fblc-integral-spec")


def _ds(doc, law):
    return doc["laws"][law]


for _law in _DS_LAWS:
    figure(f"ds_share_{_law}")(lambda doc, a=_law: "{} % ({} of {})".format(
        num(100 * _ds(doc, a)["share"], 3), count(_ds(doc, a)["meets"]),
        count(_ds(doc, a)["samples"])))
    figure(f"ds_gains_{_law}")(lambda doc, a=_law: ", ".join(
        f"{n.replace('law.', '')} = {num(g, 3)}"
        for n, g in zip(_ds(doc, a)["names"], _ds(doc, a)["gains"])))
    figure(f"ds_settling_{_law}")(
        lambda doc, a=_law: num(_ds(doc, a)["settling_median"], 2) + " s"
        if _ds(doc, a)["settling_median"] is not None
        and math.isfinite(_ds(doc, a)["settling_median"]) else "not settled")
    figure(f"ds_sse_{_law}")(lambda doc, a=_law: _small(_ds(doc, a)["steady_state_error_p99"]))
    figure(f"ds_failed_{_law}")(lambda doc, a=_law: count(
        _ds(doc, a)["samples"] - _ds(doc, a)["statuses"].get("ok", 0)))
    figure(f"ds_exact_{_law}")(lambda doc, a=_law: "{} of {} end ok, {} meet{}".format(
        _ds(doc, a)["exact"]["ok"], _ds(doc, a)["exact"]["samples"],
        _ds(doc, a)["exact"]["meets"],
        f" ({_ds(doc, a)['exact']['disagree']} unlike the averaged model)"
        if _ds(doc, a)["exact"]["disagree"] else " (as in the averaged model)"))


def _misses(row):
    """Why the samples that miss the specification miss it."""
    if "misses" not in row:  # a row from a run before the misses were counted
        return "–"
    m = row["misses"]
    failed = f"{count(m['failed'])} failed"
    if m["failed"]:
        failed += f" ({count(m['failed_regenerating'])} on a regenerating load)"
    return f"{failed}, {count(m['late'])} late, {count(m['off'])} off the band"


for _law in _DS_LAWS:
    figure(f"ds_misses_{_law}")(lambda doc, a=_law: _misses(_ds(doc, a)))
    figure(f"ds_start_misses_{_law}")(
        lambda doc, a=_law: _misses(dict(misses=_ds(doc, a)["start_misses"])))
    figure(f"ds_start_share_{_law}")(lambda doc, a=_law: "{} % ({} of {})".format(
        num(100 * _ds(doc, a)["start_share"], 3), count(_ds(doc, a)["start_meets"]),
        count(_ds(doc, a)["samples"])))
    figure(f"ds_weight_{_law}")(lambda doc, a=_law: num(_ds(doc, a)["spec_weight"], 3))
    figure(f"ds_start_{_law}")(lambda doc, a=_law: ", ".join(
        f"{n.replace('law.', '')} = {num(g, 3)}"
        for n, g in zip(_ds(doc, a)["names"], _ds(doc, a)["start"])))


def _ds_exact_cost(row, key="cost"):
    c = row["exact"][key]
    over = "" if c.get("over_2pct") is None else f", {count(c['over_2pct'])} over 2 %"
    return "{} % (median), {} % at most, over {} samples{}".format(
        num(100 * c["median"], 2), num(100 * c["max"], 2), count(c["samples"]), over)


def _ds_start_sensitivity(row):
    """On the samples whose exact and averaged costs are more than 2 % apart: the range
    of the disagreement and of the averaged cost's move under half a period more delay."""
    rows = row["exact"]["start_sensitivity"]
    if not rows:
        return "no sample more than 2 % apart"

    def percent(key):
        return span([100 * abs(r[key]) for r in rows], fmt=lambda x: num(x, 2), suffix=" %")

    return (f"on the {count(len(rows))} samples more than 2 % apart "
            f"({percent('exact_vs_averaged')}), half a period more delay moves the "
            f"averaged cost by {percent('half_period_more_delay')}")


for _law in _DS_LAWS:
    figure(f"ds_exact_cost_{_law}")(lambda doc, a=_law: _ds_exact_cost(_ds(doc, a)))
    # the cost from 10 ms on: the start's first periods left out
    figure(f"ds_exact_cost_after_{_law}")(
        lambda doc, a=_law: _ds_exact_cost(_ds(doc, a), "cost_after_start"))
    figure(f"ds_start_sensitivity_{_law}")(
        lambda doc, a=_law: _ds_start_sensitivity(_ds(doc, a)))
    figure(f"ds_margin_{_law}")(lambda doc, a=_law: num(100 * _ds(doc, a)["spec_margin"], 2)
                                + " %")


@figure("ds_regenerating")
def _ds_regenerating(doc):
    return count(doc["regenerating_samples"])


def _small(x):
    """A number that may be tiny, or missing ("–")."""
    if x is None or not math.isfinite(x):
        return "–"
    return num(x, 2) if abs(x) >= 1e-3 else sci(x, 2)


@figure("ds_samples")
def _ds_samples(doc):
    return count(doc["meta"]["samples"])


@figure("ds_profiles")
def _ds_profiles(doc):
    return count(doc["meta"]["profiles"])


# ------------------------------------------------ start-ups from rest (hand-over)

_HO_LAWS = ("fblc-paper", "fblc-tuned", "fblc-integral-priced")
_HO_STARTS = ("rest-1kW", "rest-30W", "discharged")
_HO_WIDTHS = {"none": None, "0.05": 0.05, "0.5": 0.5, "2": 2.0}


def _ho_rows(doc, law, start):
    return [r for r in doc["rows"] if r["law"] == law and r["start"] == start]


def _ho_cell(doc, law, start, width):
    """How one start-up ends: its status (and when a stop came), its settling time."""
    (row,) = [r for r in _ho_rows(doc, law, start) if r["width"] == width]
    if row["status"] != "ok":
        where = "at t = 0" if row["t_final"] == 0 else f"at {num(row['t_final'])} s"
        return f"{row['status'].replace('_', ' ')} {where}"
    t = row["settling_time"]
    settled = ("stays in the band" if t == 0 else f"settles in {num(t)} s"
               if t is not None and math.isfinite(t) else "not settled")
    return settled + ("" if row["meets"] else " (misses)")


for _law in _HO_LAWS:
    for _start in _HO_STARTS:
        for _w, _width in _HO_WIDTHS.items():
            figure(f"ho_{_law}_{_start}_{_w}")(
                lambda doc, a=_law, b=_start, w=_width: _ho_cell(doc, a, b, w))
        figure(f"ho_max_i_{_law}_{_start}")(lambda doc, a=_law, b=_start: span(
            [r["max_i"] for r in _ho_rows(doc, a, b) if r["max_i"] is not None],
            suffix=" A"))


# --------------------------------------- the networked law run digitally (ring4)

def _nd(doc, gains, link, digital):
    (row,) = [r for r in doc["rows"]
              if (r["gains"], r["link"], r["digital"]) == (gains, link, digital)]
    return row


def _nd_cell(doc, gains, link, digital, key):
    row = _nd(doc, gains, link, digital)
    if row["status"] != "ok":
        return f"{row['status'].replace('_', ' ')} at {num(row['t_end'])} s"
    return _small(row[key])


for _g in ("paper", "fast"):
    for _link in ("ideal", "sampled-1ms"):
        for _dig in ("continuous", "10kHz", "10kHz-filtered"):
            for _key in ("peak_error", "final_error"):
                figure(f"nd_{_g}_{_link}_{_dig}_{_key}")(
                    lambda doc, g=_g, a=_link, d=_dig, k=_key: _nd_cell(doc, g, a, d, k))


# ------------------------------------------------------ how wide a hand-over

def _hw(doc, width):
    (row,) = [r for r in doc["rows"] if math.isclose(r["width"], width)]
    return row


for _w in (0.05, 0.5, 1.0, 2.0):
    figure(f"hw_share_{_w:g}")(lambda doc, w=_w: "{} % ({} of {})".format(
        num(100 * _hw(doc, w)["share"], 3), count(_hw(doc, w)["meets"]),
        count(_hw(doc, w)["samples"])))
    figure(f"hw_misses_{_w:g}")(lambda doc, w=_w: _misses(_hw(doc, w)))
    figure(f"hw_exact_{_w:g}")(lambda doc, w=_w: "{} of {} end ok, {} meet".format(
        _hw(doc, w)["exact"]["ok"], _hw(doc, w)["exact"]["samples"],
        _hw(doc, w)["exact"]["meets"]))


@figure("hw_gains")
def _hw_gains(doc):
    return ", ".join(f"{n} = {num(g, 3)}" for n, g in zip(("K1", "K2", "KI"), doc["gains"]))


# ------------------------------------------------- what sensor filters cost a gradient

@figure("sg_grad_ratio")
def _sg_grad_ratio(doc):
    return fixed(doc["ratios"]["grad"], 1) + "×"


@figure("sg_value_ratio")
def _sg_value_ratio(doc):
    return fixed2(doc["ratios"]["value"]) + "×"


@figure("sg_steps")
def _sg_steps(doc):
    r = doc["rows"]
    return f"{count(r['no filter']['steps'])} and {count(r['filters at 2 kHz']['steps'])}"


@figure("sg_states")
def _sg_states(doc):
    r = doc["rows"]
    return f"{r['no filter']['state_dimension']} to {r['filters at 2 kHz']['state_dimension']}"


# ------------------------------------------------------- the sampled loop's modes

_MODE_GAINS = {"paper": [10.0, 10.0], "tuned": [9949.0, 3244.0], "wide": [19000.0, 5969.0],
               "high": [1e5, 1e4], "higher": [3.616e5, 3.062e4]}


def _mode_cell(doc, gains, period):
    (row,) = [r for r in doc["rows"]
              if r["gains"] == _MODE_GAINS[gains] and math.isclose(r["period"], period)]
    rho = row["spectral_radius"]
    # next to 1 (the slow energy modes over a period) the digits that tell it from 1
    return f"{fixed(rho, 6 if abs(rho - 1) < 1e-3 else 4)}, {row['exact_status']}"


for _gains in _MODE_GAINS:
    for _period in (2e-5, 5e-5, 1e-4, 2e-4, 5e-4):
        figure(f"modes_{_gains}_{_period * 1e6:g}us")(
            lambda doc, g=_gains, p=_period: _mode_cell(doc, g, p))


@figure("modes_agree")
def _modes_agree(doc):
    """In how many of the cases the spectral radius and the simulation agree."""
    agree = sum((r["spectral_radius"] < 1) == (r["exact_status"] == "ok") for r in doc["rows"])
    return f"{agree} of {len(doc['rows'])}"


_LOAD_GAINS = {"paper": [10.0, 10.0], "deployable": [58071.0, 3032.0], "high": [1e5, 1e4],
               "higher": [3.616e5, 3.062e4]}


def _load_cell(doc, gains, load, update):
    (row,) = [r for r in doc["by_load"] if r["gains"] == _LOAD_GAINS[gains]
              and r["load"] == load and r["law_update"] == update]
    rho = row["spectral_radius"]
    return f"{fixed(rho, 6 if abs(rho - 1) < 1e-3 else 4)}, {row['exact_status']}"


for _gains in _LOAD_GAINS:
    for _load in (1000.0, 300.0, 100.0, 30.0):
        for _update in ("euler", "implicit"):
            figure(f"modes_{_gains}_{_load:g}W_{_update}")(
                lambda doc, g=_gains, p=_load, u=_update: _load_cell(doc, g, p, u))


@figure("modes_load_agree")
def _modes_load_agree(doc):
    rows = doc["by_load"]
    agree = sum((r["spectral_radius"] < 1) == (r["exact_status"] == "ok") for r in rows)
    return f"{agree} of {len(rows)}"


# ------------------------------------------- the distributed law and its remedies

#: `network_remedies.py`'s laws, by the short names the figure keys use
REMEDY_LAWS = {"paper": "paper (draw and rates)", "norates": "draw alone (no rates)",
               "filt1e3": "filtered draw, 1e3 rad/s", "filt1e4": "filtered draw, 1e4 rad/s",
               "integral": "integral action, K_I = 10/s",
               "filtint": "filtered 1e4 rad/s and integral action",
               "handover": "paper with a handover (0.5 A)",
               "all": "filtered, integral action and a handover",
               "droop": "V-I droop (0.02 ohm)"}
REMEDY_COMMS = {"ideal": "ideal", "link": "1 ms link"}


def _row_of(doc, script, **match):
    """The row of `doc` (a results file of `script`) whose fields equal `match`."""
    for row in doc["rows"]:
        if all(row[k] == v for k, v in match.items()):
            return row
    raise KeyError(f"{script}: no row {match}")


def _remedy_row(doc, case, law, comm):
    return _row_of(doc, "network_remedies", case=case, law=REMEDY_LAWS[law],
                   communication=REMEDY_COMMS[comm])


def _batch_cell(row, field):
    """A Monte Carlo row's share that ran, share within ±1 % or worst final deviation
    (the remedies' and the tuned law's rows alike); `None` for another field."""
    if field == "ran":
        return f"{round(100 * row['ran'])} %"
    if field == "within":
        return f"{round(100 * row['within_1pct'])} %"
    if field == "worst":
        return "–" if row["worst_final_pct"] is None else num(row["worst_final_pct"]) + " %"
    return None


def _remedy_figure(case, law, comm, field):
    def fig(doc):
        row = _remedy_row(doc, case, law, comm)
        cell = _batch_cell(row, field)
        if cell is not None:
            return cell
        if field == "rms":
            return "–" if row["mean_rms_mV"] is None else num(row["mean_rms_mV"]) + " mV"
        modes = _remedy_row(doc, case, law, "ideal")["modes"]
        if field == "peak":
            return "unstable" if not modes["stable"] else num(modes["transient_peak"])
        if field == "slowest":
            return num(modes["slowest"], 3)
        if field == "cond":
            return sci(modes["eigenvector_condition"])
        raise KeyError(field)

    return fig


for _case in ("ring4", "ring4-0.05", "synthetic10"):
    for _law in REMEDY_LAWS:
        for _comm in REMEDY_COMMS:
            for _field in ("ran", "within", "worst", "rms", "peak", "slowest", "cond"):
                figure(f"rem_{_case}_{_law}_{_comm}_{_field}")(
                    _remedy_figure(_case, _law, _comm, _field))


@figure("rem_samples")
def _remedy_samples(doc):
    return str(doc["meta"]["samples"])


# ----------------------------------------------- the networked law tuned through the link

TUNED_LAWS = ("paper", "droop", "remedies", "tuned")
#: each remedy alone or in pairs, untuned (`network_tuned.py --laws`, its `REMEDIES`)
TUNED_REMEDIES = ("filter1e3", "filter1e4", "integral", "filter-integral", "handover")
#: the tuned law's variants (`network_tuned.py --per-source`, `--slowest 1`, `--cvar 0.75`,
#: `--nyquist`, `--nyquist --tune-handover`)
TUNED_VARIANTS = ("tuned", "tuned-per-source", "tuned-slowest1", "tuned-cvar0.75",
                  "tuned-nyquist", "tuned-nyquist-width")
TUNED_CASES = ("ring4", "ring4-0.05", "synthetic10", "synthetic100", "synthetic100-meshed",
               "case33bw")


def _tuned_row(doc, case, law):
    return _row_of(doc, "network_tuned", case=case, law=law)


def _tuned_figure(case, law, field):
    def fig(doc):
        row = _tuned_row(doc, case, law)
        cell = _batch_cell(row, field)
        if cell is not None:
            return cell
        if field == "mean":
            return "–" if row["mean_cost"] is None else num(row["mean_cost"], 3)
        if field == "worstcost":
            if row["worst_cost"] is None:
                return "–" if row["mean_cost"] is None else "a sample stopped"
            return num(row["worst_cost"], 3)
        if field == "stops":
            return ", ".join(f"{n} {k.replace('_', ' ')}" for k, n in row["stops"].items()) or "none"
        if field == "missed":
            return (f"{row['missed']} ({row['missed_islanded']} of them leave a load with "
                    f"no source)") if row["missed"] else "0"
        if field == "missedshort":
            return f"{row['missed']} ({row['missed_islanded']})"
        if field == "islanding":
            return str(row["islanding"])
        if field == "persample":  # wall time of the row's evaluation per sample
            return f"{num(row['wall_s'] / row['samples'], 2)} s"
        if field in ("worstsample", "nextworst"):
            cost = row["per_sample"]["cost"]
            order = sorted((i for i, c in enumerate(cost) if c is not None),
                           key=lambda i: -cost[i])
            if len(order) < 2:
                return "–"
            if field == "nextworst":
                return num(cost[order[1]], 3)
            i = order[0]
            droop = _tuned_row(doc, case, "droop")["per_sample"]["cost"][i]
            return (f"{row['event'][i] or 'no event'}: {num(cost[i], 3)}, droop "
                    f"{'stopped' if droop is None else num(droop, 3)} on the same sample")
        if field == "target":  # the targets: 256 samples, every miss an islanding one,
            # mean and worst (over the samples that ran) below droop's on the same samples
            droop = _tuned_row(doc, case, "droop")
            worst = [max((c for c in r["per_sample"]["cost"] if c is not None), default=None)
                     for r in (row, droop)]
            why = []
            if row["samples"] < 256:
                why.append(f"{row['samples']} samples, not 256")
            if row["missed"] > row["missed_islanded"]:
                why.append(f"{row['missed'] - row['missed_islanded']} missed that island "
                           f"no load")
            if row["mean_cost"] is None or (droop["mean_cost"] is not None
                                            and row["mean_cost"] >= droop["mean_cost"]):
                why.append("mean cost not below droop's")
            if worst[0] is None or (worst[1] is not None and worst[0] >= worst[1]):
                why.append("worst sample above droop's worst")
            return "met" if not why else "not met: " + "; ".join(why)
        m = row["modes"]
        if field == "peak":
            return num(m["transient_peak"], 3) if m["stable"] else "unstable"
        if field == "slowest":
            return num(m["slowest"], 3)
        if field == "held":  # the states the loop neither moves nor reads, left out
            return ", ".join(f"{h[0]}[{', '.join(map(str, h[1:]))}]"
                             for h in m.get("held", [])) or "none"
        if field == "slowestnode":
            return m["slowest_node"]
        if field == "cond":
            return sci(m["eigenvector_condition"])
        raise KeyError(field)

    return fig


def _tuned_gains(case, what, variant="tuned"):
    def fig(doc):
        t = _tuned_row(doc, case, variant)["tuning"]
        g = t["gains"] if what == "gains" else t["initial"]
        units = {"KI": "/s", "omega": " rad/s", "width": " A"}
        return ", ".join(f"{n.replace('omega', 'ω')} = {num(v, 3)}{units.get(n, '')}"
                         for n, v in g.items())
    return fig


def _tuned_run(case, what, variant="tuned"):
    def fig(doc):
        t = _tuned_row(doc, case, variant)["tuning"]
        if what == "steps":
            return str(t["steps"])
        if what == "stop":
            return t["stop_reason"]
        if what == "train":
            a = t["accepted"]
            return f"{num(a[0]['train_cost'], 3)} → {num(a[-1]['train_cost'], 3)}"
        if what == "val":
            a = t["accepted"]
            return f"{num(a[0]['val_cost'], 3)} → {num(a[-1]['val_cost'], 3)}"
        if what == "wall":
            return f"{round(t['wall_s'] / 60)} min"
        if what == "tunedon":  # rows that predate the field were tuned on their case
            return t.get("tuned_on", case)
        if what in ("slowroot", "lawgains") and "p1" in t["gains"]:  # tuned as rates
            p1, p2 = sorted((t["gains"]["p1"], t["gains"]["p2"]))
            if what == "lawgains":
                return f"K1 = {num(p1 * p2, 3)}, K2 = {num(p1 + p2, 3)}"
            return num(-p1, 3)
        if what == "slowroot":  # the slow root of the error dynamics s^2 + K2 s + K1
            k1, k2 = t["gains"]["K1"], t["gains"]["K2"]
            if k2 * k2 < 4 * k1:  # a complex pair: its real part
                return num(-k2 / 2, 3)
            return num(-2 * k1 / (k2 + math.sqrt(k2 * k2 - 4 * k1)), 3)
        raise KeyError(what)
    return fig


for _case in TUNED_CASES:
    for _law in TUNED_LAWS + TUNED_REMEDIES + TUNED_VARIANTS[1:]:
        for _field in ("ran", "within", "worst", "mean", "worstcost", "stops", "peak",
                       "slowest", "slowestnode", "held", "cond", "missed", "missedshort",
                       "islanding", "worstsample", "nextworst", "persample", "target"):
            figure(f"tuned_{_case}_{_law}_{_field}")(_tuned_figure(_case, _law, _field))
    for _variant in TUNED_VARIANTS:
        _key = f"tuned_{_case}" + ("" if _variant == "tuned" else f"_{_variant}")
        for _what in ("gains", "initial"):
            figure(f"{_key}_{_what}")(_tuned_gains(_case, _what, _variant))
        for _what in ("steps", "stop", "train", "val", "wall", "tunedon", "slowroot",
                      "lawgains"):
            figure(f"{_key}_{_what}")(_tuned_run(_case, _what, _variant))


def _tuned_ratio(case, law, field, variant="tuned"):
    """The tuned law's cost against `law`'s, with its direction ("146× below", "7.4×
    above"), so that the sentence around it holds whichever way a run comes out."""
    def fig(doc):
        a, b = _tuned_row(doc, case, law), _tuned_row(doc, case, variant)
        key = "mean_cost" if field == "mean" else "worst_cost"
        if a[key] is None or b[key] is None:
            return "–"
        if b[key] <= a[key]:
            return num(a[key] / b[key]) + "× below"
        return num(b[key] / a[key]) + "× above"
    return fig


for _case in TUNED_CASES:
    for _variant in TUNED_VARIANTS:
        _key = f"tuned_{_case}" + ("" if _variant == "tuned" else f"_{_variant}")
        for _law in ("droop", "remedies") + (("tuned",) if _variant != "tuned" else ()):
            for _field in ("mean", "worst"):
                figure(f"{_key}_vs_{_law}_{_field}")(
                    _tuned_ratio(_case, _law, _field, _variant))


@figure("tuned_test")
def _tuned_test(doc):
    return str(doc["meta"]["samples"])


@figure("tuned_sizes")
def _tuned_sizes(doc):
    m = doc["meta"]
    return (f"{m['train']} training and {m['val']} validation samples, "
            f"{m['samples']} test samples of {m['horizon']:g} s")


# -------------------------------------- one sample with its event moved across the period

#: `network_event_phase.py`'s laws, by the names its rows take
PHASE_LAWS = ("droop", "tuned", "tuned-cvar0.75", "tuned-nyquist")


def _phase_row(doc, law):
    (row,) = [r for r in doc["rows"] if r["law"] == law]
    return row


def _phase_figure(law, field):
    def fig(doc):
        cost = [c for c in _phase_row(doc, law)["cost"] if c is not None]
        if field == "range":
            return f"{num(min(cost), 3)} to {num(max(cost), 3)}"
        if field == "test":  # the cost at the test set's own phase
            return num(_phase_row(doc, law)["test_cost"], 3)
        if field == "bad":  # the phases whose cost exceeds ten times the law's median
            srt = sorted(cost)
            med = (srt[(len(srt) - 1) // 2] + srt[len(srt) // 2]) / 2
            bad = [f"{p:.3g}" for p, c in zip(doc["phases"], _phase_row(doc, law)["cost"])
                   if c is None or c > 10 * med]
            return ", ".join(bad) if bad else "none"
        if field == "stopped":
            return str(sum(st != "ok" for st in _phase_row(doc, law)["status"]))
        if field == "belowdroop":  # phases at which it costs less than droop at the same
            pairs = zip(_phase_row(doc, law)["cost"], _phase_row(doc, "droop")["cost"])
            below = sum(a is not None and b is not None and a < b for a, b in pairs)
            return f"{below} of {len(doc['phases'])}"
        raise KeyError(field)
    return fig


for _law in PHASE_LAWS:
    for _field in ("range", "test", "bad", "stopped", "belowdroop"):
        figure(f"phase_{_law}_{_field}")(_phase_figure(_law, _field))


@figure("phase_sample")
def _phase_sample(doc):
    return f"sample {doc['sample']} ({doc['event']})"


@figure("phase_count")
def _phase_count(doc):
    return str(len(doc["phases"]))


@figure("phase_at")
def _phase_at(doc):
    return f"{doc['phase_in_test']:.2f}"


# ------------------------------------------------------------------ the site's copy

#: BENCHMARKS.md (the repository's page) and its copy for the documentation site
SITE_COPY = ("BENCHMARKS.md", "docs/benchmarks.md")
SITE_NOTE = (
    "This page is `BENCHMARKS.md` at the root of the repository, rendered for the site."
)
_LINK = re.compile(r"(?P<bang>!?)\[(?P<text>[^\]]*)\]\((?P<target>[^)\s]+)\)")


def _site_link(m):
    target = m["target"]
    if target.startswith(("http://", "https://", "#")):
        return m[0]
    if target.startswith("docs/"):
        return f"{m['bang']}[{m['text']}]({target[len('docs/'):]})"
    if m["bang"] and target.startswith("benchmarks/results/"):
        return f"![{m['text']}](bench/{pathlib.PurePosixPath(target).name})"
    # a file of the repository outside the site: named, not linked
    code = f"`{target}`"
    return code if m["text"].strip("`") == target else f"{m['text']} ({code})"


def site_copy(text):
    """`docs/benchmarks.md` from the text of BENCHMARKS.md, and the plots it shows:
    `(copy's text, [(results plot, site plot)])`. Links into `docs/` are re-rooted there,
    plots from `benchmarks/results/` are shown from `docs/bench/`, and other files of the
    repository are named as code, as the site does not hold them."""
    body = _LINK.sub(_site_link, text)
    plots = [
        (f"benchmarks/results/{name}", f"docs/bench/{name}")
        for name in re.findall(r"!\[[^\]]*\]\(bench/([^)\s]+)\)", body)
    ]
    title, sep, rest = body.partition("\n\n")
    return f"{title}{sep}{SITE_NOTE} {rest}" if sep else body, plots


def _stale_site_files(root):
    """`[(path, what it should hold, message)]` for the site's copy of BENCHMARKS.md and
    each of its plots where the file is missing or differs."""
    root = pathlib.Path(root)
    source, copy = (root / p for p in SITE_COPY)
    if not source.exists():
        return []
    text, plots = site_copy(source.read_text(encoding="utf-8"))
    wanted = [(copy, text.encode("utf-8"), f"{SITE_COPY[1]}: not the site's copy of "
               f"{SITE_COPY[0]} (python benchmarks/pages.py rewrites it)")]
    wanted += [(root / dst, (root / src).read_bytes(),
                f"{dst}: not a copy of {src} (python benchmarks/pages.py copies it)")
               for src, dst in plots]
    return [(path, data, message) for path, data, message in wanted
            if not path.exists() or path.read_bytes() != data]


def site_disagreements(root=ROOT):
    """Where `docs/benchmarks.md` or its plots are not what `site_copy` makes."""
    return [message for _, _, message in _stale_site_files(root)]


def write_site_copy(root=ROOT):
    """Write `docs/benchmarks.md` and its plots; returns the paths changed."""
    stale = _stale_site_files(root)
    for path, data, _ in stale:
        path.write_bytes(data)
    return [path for path, _, _ in stale]


# ------------------------------------------------------------------ the machinery


def pages(root=ROOT):
    """The user pages: README.md, BENCHMARKS.md and docs/**/*.md."""
    root = pathlib.Path(root)
    found = [root / "README.md", root / "BENCHMARKS.md"]
    return [p for p in found if p.exists()] + sorted((root / "docs").rglob("*.md"))


def locate(name, root=ROOT):
    for folder in RESULTS:
        path = pathlib.Path(root) / folder / name
        if path.is_file():
            return path
    raise FileNotFoundError(f"{name} is in none of {', '.join(RESULTS)}")


_CACHE = {}


def load(name, root=ROOT):
    path = locate(name, root)
    key = (path, path.stat().st_mtime_ns)
    if key not in _CACHE:
        text = path.read_text(encoding="utf-8")
        _CACHE[key] = json.loads(text) if path.suffix == ".json" else text
    return _CACHE[key]


def compute(source, key, root=ROOT):
    """The text of figure `key` over the `+`-joined results files of `source`."""
    if key not in FIGURES:
        raise KeyError(f"no figure {key!r} in benchmarks/pages.py")
    return FIGURES[key](*(load(name, root) for name in source.split("+")))


# What a figure can raise on a file that lacks what it reads: reported, not raised.
FIGURE_ERRORS = (
    OSError,
    LookupError,
    ValueError,
    TypeError,
    ArithmeticError,
    StopIteration,
)


def _figures(text, root, where):
    """(marker match, computed text or None) for each figure of `text`, and the
    problems: a figure that cannot be computed, a marker that opens a Markdown block."""
    problems = [
        f"{where}:{_line(text, m.end())}: a figure marker opens a Markdown block "
        "(put text before it on the line)"
        for m in OPENS_BLOCK.finditer(text)
    ]
    found = []
    for m in MARKER.finditer(text):
        try:
            found.append((m, compute(m["source"], m["key"], root)))
        except FIGURE_ERRORS as exc:
            problems.append(
                f"{where}:{_line(text, m.start())}: {m['source']} {m['key']}: "
                f"{type(exc).__name__}: {exc}"
            )
            found.append((m, None))
    return found, problems


def _line(text, at):
    return text.count("\n", 0, at) + 1


def render(text, root=ROOT, where="page"):
    """`text` with every marked figure recomputed, and the problems found."""
    found, problems = _figures(text, root, where)
    out, end = [], 0
    for m, new in found:
        out.append(text[end : m.start()])
        out.append(
            m[0]
            if new is None
            else f"<!-- fig {m['source']} {m['key']} -->{new}<!-- /fig -->"
        )
        end = m.end()
    return "".join(out) + text[end:], problems


def disagreements(text, root=ROOT, where="page"):
    """Every figure of `text` whose written text is not what its file gives, and every
    problem `render` finds."""
    found, out = _figures(text, root, where)
    for m, new in found:
        if new is not None and new != m["text"]:
            out.append(
                f"{where}:{_line(text, m.start())}: {m['source']} {m['key']}: "
                f"the page says {m['text']!r}, the file gives {new!r}"
            )
    return out


def check(root=ROOT, paths=None):
    """Every disagreement on the pages (or on `paths`), as 'page:line: ...' strings; with
    every page, also where the site's copy of BENCHMARKS.md is not its copy."""
    root = pathlib.Path(root)
    out = site_disagreements(root) if paths is None else []
    for path in paths if paths is not None else pages(root):
        path = pathlib.Path(path)
        where = path.relative_to(root) if path.is_relative_to(root) else path
        out += disagreements(path.read_text(encoding="utf-8"), root, str(where))
    return out


def update(root=ROOT, paths=None):
    """Rewrite every marked figure in place; returns the pages changed and the problems."""
    root = pathlib.Path(root)
    changed, problems = [], []
    for path in paths if paths is not None else pages(root):
        path = pathlib.Path(path)
        text = path.read_text(encoding="utf-8")
        new, found = render(text, root, str(path))
        problems += found
        if new != text:
            path.write_text(new, encoding="utf-8")
            changed.append(path)
    if paths is None:
        changed += write_site_copy(root)
    return changed, problems


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--check",
        action="store_true",
        help="change nothing; exit 1 and list every figure that disagrees",
    )
    ap.add_argument("--list", action="store_true", help="list every marked figure")
    args = ap.parse_args(argv)
    if args.list:
        for path in pages():
            text = path.read_text(encoding="utf-8")
            for m in MARKER.finditer(text):
                line = text.count("\n", 0, m.start()) + 1
                print(
                    f"{path.relative_to(ROOT)}:{line}: {m['source']} {m['key']}: {m['text']}"
                )
        return 0
    if args.check:
        found = check()
        for line in found:
            print(line)
        return 1 if found else 0
    changed, problems = update()
    for path in changed:
        print(f"rewrote {path.relative_to(ROOT)}")
    for line in problems:
        print(line)
    return 1 if problems else 0


if __name__ == "__main__":
    raise SystemExit(main())
