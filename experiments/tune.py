"""Tuning runs for the paper's three experiments: presets, evaluation, results folder.

`run(out, experiment, controller, ...)` tunes one energy controller on one
experiment's load family and writes:

- `gains.json`: paper and tuned gains, stop reason, the validation table's numbers,
  the samples that failed (`failed`; strict JSON: NaN and infinities as `null`, each
  row's `nonfinite` says which);
- `history.csv`: one row per iteration (gains, costs, terms, failures, accepted);
- `convergence.png`, `before_after.png` (validation profiles, paper vs tuned gains
  vs the experiment's benchmark controller);
- `comparison.md`: the comparison table (the docs' tuning page shows them);
- `checkpoint.json`: the loop's state, for `--resume`.
"""

import dataclasses
import json
import math
import time
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import energyjax as ej
from energyjax import tuning as tn
from energyjax.io import provenance, write_json, write_text

from .configs import STUDY_NAMES as EXPERIMENTS
from .configs import TUNE_CONTROLLERS as CONTROLLERS
from .configs import TuneConfig
from .presets import preset, study
from .report import (METRIC_COLUMNS, NULL_NOTE, fmt, label, markdown_table, nonfinite,
                     save_figure, subplots, write_csv)


#: how the report names each gradient mode
_GRADIENT_WORDS = {
    "sensitivity": "gradients from sensitivities integrated with the state",
    "forward": "forward-mode gradients through the solver",
    "reverse": "reverse-mode gradients",
}


def _controller_and_bounds(spec, cfg: TuneConfig):
    """`(controller, params, bounds)` of a run: the controller from its paper gains, the
    names it tunes (`None`: the default ones) and `(lower, upper)` of each."""
    params = None
    if cfg.controller == "benchmark":
        controller = spec.benchmark[1]
        params = type(controller).tunable_names()
        declared = np.array([t.bounds for t in type(controller).tunable])
        bounds = (declared[:, 0], declared[:, 1]) if cfg.bounds is None else (
            np.full(len(params), cfg.bounds[0]), np.full(len(params), cfg.bounds[1]))
    else:
        # SMC is tuned with a tanh layer (its gradient); the study works out its width
        controller = spec.controller(
            cfg.controller, switch="tanh" if cfg.controller == "smc" else "exact",
            width=cfg.smc_width)
        lo, hi = spec.gain_bounds if cfg.bounds is None else cfg.bounds
        if cfg.integral:
            controller = ej.IntegralAction(controller, KI=1.0)
        n = 3 if cfg.integral else 2
        bounds = (np.full(n, lo), np.full(n, hi))
    return controller, params, bounds


def check_start(cfg: TuneConfig, spec=None):
    """Refuse a `cfg.start` that does not fit the gains the run tunes (their number, their
    bounds): `ValueError` naming them."""
    if cfg.start is None:
        return
    spec = study(cfg.experiment) if spec is None else spec
    controller, params, (lo, hi) = _controller_and_bounds(spec, cfg)
    if params is not None:
        names = tuple(params)
    elif isinstance(controller, ej.IntegralAction):
        names = tuple(f"law.{n}" for n in type(controller.law).tunable_names()) + ("KI",)
    else:
        names = type(controller).tunable_names()
    if len(cfg.start) != len(names):
        raise ValueError(f"start: {len(names)} gains are tuned ({', '.join(names)}), "
                         f"got {len(cfg.start)}: {list(cfg.start)}")
    start = np.asarray(cfg.start)
    if not np.all((start > np.asarray(lo)) & (start < np.asarray(hi))):
        raise ValueError(f"start: the gains {', '.join(names)} = {list(cfg.start)} must "
                         f"lie inside their bounds {np.asarray(lo).tolist()} .. "
                         f"{np.asarray(hi).tolist()}")


def build(cfg: TuneConfig):
    """`(spec, problem, train, validation)` for a run."""
    spec = study(cfg.experiment)
    plant = spec.plant
    scales = spec.cost_scales
    controller, params, bounds = _controller_and_bounds(spec, cfg)
    check_start(cfg, spec)
    limits = spec.limits if cfg.limits else None
    if limits is not None:
        width = (0.01 * float(limits.u_max - limits.u_min) if cfg.limit_width is None
                 else cfg.limit_width)
        limits = limits.smooth(width)
    dep = spec.deployment
    digital = None if cfg.ideal or dep is None else dep.digital(cfg.period)
    problem = tn.make_problem(
        plant, controller, horizon=spec.horizon, y_ref=spec.y_ref, band=spec.band,
        nominal_load=spec.nominal_load, scales=scales,
        bounds=tuple(jnp.asarray(b, float) for b in bounds), params=params,
        projected_bounds=cfg.projected_bounds,
        rtol=cfg.rtol, atol=cfg.atol,
        devices="all" if len(jax.devices()) > 1 else None, limits=limits, digital=digital,
        stability=None if digital is None else tn.SampledStability(),
        weights=tn.CostWeights(band_excess=float(cfg.spec_weight)),
        specification=(ej.Specification(spec.band * (1.0 - cfg.spec_margin),
                                        cfg.spec_settling) if cfg.spec_weight else None),
    )
    if cfg.start is not None:
        problem = dataclasses.replace(
            problem, controller=problem.controller_with(jnp.asarray(cfg.start, float)))
    if cfg.handover is not None:
        problem = dataclasses.replace(
            problem, handover=ej.Handover(ej.Proportional(), cfg.handover))
    train, val = tn.train_validation(plant, spec.family, spec.initial, cfg.n_train,
                                     cfg.n_val, seed=cfg.seed)
    spread = deployed_spread(spec, cfg)
    if spread:
        # the validation plants are drawn from other seeds: held out from training
        train = train.with_plants(tn.plant_spread(plant, cfg.n_train, spread,
                                                  seed=2 * cfg.seed + 100))
        val = val.with_plants(tn.plant_spread(plant, cfg.n_val, spread,
                                              seed=2 * cfg.seed + 101))
    return spec, problem, train, val


def deployed_spread(spec, cfg: TuneConfig) -> float:
    """The plant spread of a run: none for the ideal problem, else the config's or the
    study's."""
    if cfg.ideal or spec.deployment is None:
        return 0.0
    return spec.deployment.spread if cfg.spread is None else float(cfg.spread)


def deployment_lines(spec, problem, cfg: TuneConfig) -> list[str]:
    """What the run assumes of the hardware, one line each, with where each value
    comes from (the report prints them)."""
    hand = [] if problem.handover is None else [
        f"hand-over (--handover): below {float(problem.handover.width):g} A of inductor "
        f"current the {type(problem.handover.fallback).__name__} law steers the input "
        f"(followed within {float(problem.handover.tau):g} s), where the paper's map back "
        f"is singular (an integral action holds meanwhile)"]
    if problem.specification is not None:
        sp = problem.specification
        hand = hand + [
            f"specification priced (--spec-weight {float(problem.weights.band_excess):g}): "
            f"the output's excess over ±{float(sp.band):g} from "
            f"{float(sp.settling_time):g} s on (the study's band ±{spec.band:g} "
            f"tightened by --spec-margin {cfg.spec_margin:g})"]
    if problem.digital is None:
        return ["the paper's idealised problem (--ideal): the continuous law on exact "
                "measurements, the plant its model"] + hand
    d = problem.digital
    lines = [f"digital implementation: period {float(d.period):g} s, delay "
             f"{float(d.delay):g} s, averaged (Padé order {d.pade}); sensor filter "
             + ("none" if d.sensor_bandwidth is None else f"{float(d.sensor_bandwidth):g} rad/s")
             + "; noise " + ("none" if d.noise is None else "on"),
             f"plants: every profile on its own plant within ±{100 * deployed_spread(spec, cfg):g} % "
             f"of the model's parameters (validation plants held out from training)"]
    if problem.stability is not None:
        st = problem.stability
        lines.append(f"stability guard: the exact sampled loop's modes at each profile's "
                     f"lowest load kept within |mu| <= {float(st.radius):g} or "
                     f"|mu - 1/2| <= 1/2 (penalty weight {float(st.weight):g})")
    return lines + hand + ["where the values come from: "
                           + "; ".join(spec.deployment.sources)]


# -- evaluation on the validation profiles ---------------------------------------


@eqx.filter_jit
def _evaluate(problem, controller, profiles, ts):
    def one(profile):
        sol = problem.simulate(controller, profile, ts=ts)
        m = ej.metrics(sol, problem.band)
        cost, terms = tn.trajectory_cost(sol, problem.weights, problem.scales)
        return dict(metrics=m, cost=cost, terms=terms, status=sol.status, y=sol.y,
                    u=sol.u, reaching=sol.reaching_time)

    return ej.chunked_vmap(one, problem.chunk_size, devices=problem.devices)(profiles)


def evaluate(problem, controller, profiles, n_save=401) -> dict:
    """Metrics, cost and status of `controller` on every profile (numpy)."""
    ts = jnp.linspace(0.0, problem.horizon, n_save)
    out = jax.tree.map(np.asarray, _evaluate(problem, controller, profiles, ts))
    out["ts"] = np.asarray(ts)
    return out


def summarise(ev: dict) -> dict:
    """Batch summary: means over the samples that ended `ok` (settling time: the
    median, as some samples may not settle), failures by status, mean cost."""
    ok = ev["status"] == ej.Status.OK
    row = {}
    for k, v in ev["metrics"].items():
        v = np.asarray(v, float)[ok]
        if not len(v):
            row[k] = float("nan")
        elif k == "settling_time":
            row[k] = float(np.median(v))
        else:
            row[k] = float(np.mean(v))
    row["not_settled"] = int(np.sum(~np.isfinite(np.asarray(ev["metrics"]["settling_time"])[ok])))
    reach = np.asarray(ev["reaching"])[ok]
    row["reaching_time"] = float(np.nanmean(reach)) if np.any(np.isfinite(reach)) else float("nan")
    row["not_reached"] = int(np.sum(~np.isfinite(reach)))
    cost = np.asarray(ev["cost"])[ok & np.isfinite(ev["cost"])]
    row["cost"] = float(np.mean(cost)) if len(cost) else float("nan")
    row["failed"] = int(np.sum(~ok))
    row["failures"] = {
        ej.STATUS_NAMES[s]: int(np.sum(ev["status"] == s))
        for s in np.unique(ev["status"]) if s != ej.Status.OK
    }
    return row


# the paper-experiments table's columns, with the batch's summaries
COLUMNS = (
    (("settling_time", "settling [s] (median)"),)
    + METRIC_COLUMNS[1:-1]
    + (("cost", "cost"), ("failed", "failed"))
)


def comparison_table(title, rows: dict, n_val) -> str:
    """`comparison.md`: a Markdown table of `rows` (`{controller: (gains, summary)}`,
    `summarise`'s summaries over the `n_val` validation profiles)."""
    cells = []
    for name, (gains, r) in rows.items():
        row = [name, gains]
        for key, _ in COLUMNS:
            cell = fmt(r[key])
            if key == "settling_time" and r.get("not_settled"):
                cell += f" ({r['not_settled']} not settled)"
            if key == "reaching_time" and not math.isnan(r[key]) and r.get("not_reached"):
                cell += f" ({r['not_reached']} not reached)"
            if key == "failed" and r["failures"]:
                cell += " (" + ", ".join(f"{k} {v}" for k, v in r["failures"].items()) + ")"
            row.append(cell)
        cells.append(row)
    return (f"**{title}** ({n_val} validation profiles; means over the samples that did "
            "not fail, settling time the median)\n\n"
            + markdown_table(["controller", "gains"] + [t for _, t in COLUMNS], cells)
            + "\n")


# -- files ----------------------------------------------------------------------


#: the energy laws' gains: FBLC's K1 [1/s²], K2 [1/s]; SMC's M0 [W/s], M1 [1/s]
_GAIN_UNITS = {"K1": "1/s^2", "K2": "1/s", "M0": "W/s", "M1": "1/s"}


def _gain_label(name):
    return label(name, _GAIN_UNITS.get(name, ""))


def write_history(path, history):
    """`history.csv`, written atomically: one row per iteration, the gain columns
    with their units (`K1 [1/s^2]`); costs and terms are dimensionless (scaled)."""
    keys = list(history[0])
    write_csv(path, [_gain_label(k) if k in _GAIN_UNITS else k for k in keys],
              [[row[k] for k in keys] for row in history])


def _log_limits(ax, values):
    """Explicit log-scale y-limits, set before plotting, where every finite positive
    value is the same (one accepted point: matplotlib's autoscale would warn of
    identical limits)."""
    v = np.asarray(values, float)
    v = v[np.isfinite(v) & (v > 0)]
    if len(v) and v.min() == v.max():
        ax.set_yscale("log")
        ax.set_autoscaley_on(False)
        ax.set_ylim(v.min() / 2, v.max() * 2)


def plot_convergence(history, names, path):

    acc = [h for h in history if h["accepted"]]
    rej = [h for h in history if not h["accepted"]]
    fig, axes = subplots(1, 3, figsize=(13, 3.6))
    ax = axes[0]
    _log_limits(ax, [h[k] for h in history for k in ("train_cost", "val_cost")])
    ax.semilogy([h["step"] for h in acc], [h["train_cost"] for h in acc], "o-", ms=3, label="train")
    ax.semilogy([h["step"] for h in acc], [h["val_cost"] for h in acc], "s-", ms=3, label="validation")
    if rej:
        ax.semilogy([h["step"] for h in rej], [h["val_cost"] for h in rej], "rx", label="rejected (val)")
    ax.set_xlabel("iteration")
    ax.set_ylabel("batch cost (scaled, dimensionless)")
    ax.legend()
    ax.grid(alpha=0.3)
    ax = axes[1]
    _log_limits(ax, [h[n] for h in acc for n in names])
    for n in names:
        ax.semilogy([h["step"] for h in acc], [h[n] for h in acc], label=_gain_label(n))
    ax.set_xlabel("iteration")
    ax.set_ylabel("gain (accepted steps)")
    ax.legend()
    ax.grid(alpha=0.3)
    ax = axes[2]
    ax.plot([h["step"] for h in history], [h["train_failed"] + h["val_failed"] for h in history], ".-")
    ax.set_xlabel("iteration")
    ax.set_ylabel("failed samples (train + val)")
    ax.grid(alpha=0.3)
    save_figure(fig, path)


def curve_limits(curves, include=(), margin=0.05):
    """`(lower, upper)` y-limits that show every finite value of `curves` (arrays)
    and of `include` (e.g. the reference), widened by `margin` of the span on each
    side; `None` where nothing is finite."""
    values = [np.asarray(c, float).reshape(-1) for c in curves]
    values.append(np.asarray(include, float).reshape(-1))
    v = np.concatenate(values)
    v = v[np.isfinite(v)]
    if not len(v):
        return None
    lo, hi = float(v.min()), float(v.max())
    pad = margin * (hi - lo) if hi > lo else max(abs(hi), 1.0) * margin
    return lo - pad, hi + pad


def plot_before_after(spec, evs: dict, path, n_show=6):

    n_show = min(n_show, len(next(iter(evs.values()))["status"]))
    plant = spec.plant
    fig, axes = subplots(2, 3, figsize=(13, 6.5), sharex=True)
    styles = ["-", "-", "--", ":"]
    for i, ax in enumerate(axes.flat[:n_show]):
        for (name, ev), ls in zip(evs.items(), styles):
            ax.plot(ev["ts"], ev["y"][i], ls, lw=1.3, label=name)
        ax.axhline(spec.y_ref, color="k", lw=0.6, ls=":")
        ax.set_title(f"validation profile {i}", fontsize=9)
        ax.grid(alpha=0.3)
        # every curve in full: a fixed window around y_ref clipped the paper gains'
        limits = curve_limits([ev["y"][i] for ev in evs.values()], include=spec.y_ref)
        if limits is not None:
            ax.set_ylim(*limits)
    for ax in axes[1]:
        ax.set_xlabel("t [s]")
    for ax in axes[:, 0]:
        ax.set_ylabel(label(plant.output_name, plant.output_unit))
    axes[0, 0].legend(fontsize=8)
    save_figure(fig, path)


# -- one run -----------------------------------------------------------------------


def _gain_str(names, gains):
    return ", ".join(f"{n}={g:.4g}" for n, g in zip(names, gains))


def _paper_gains(law):
    """The paper's gains of `law`, named (the row of the law without integral)."""
    names = [t.name for t in type(law).tunable]
    return _gain_str(names, [float(getattr(law, n)) for n in names]) + " (no integral)"


def _held(out, cfg: TuneConfig) -> Path:
    """The file that says a run into `out` was started: its checkpoint, or with a global
    start its design."""
    return Path(out) / ("checkpoint.json" if cfg.local else "checkpoint.design.json")


def global_line(searched, names) -> str:
    """The report's line on a global start: the design, each polish, the budget."""
    design = searched.design
    failed = sum(d["failed"] > 0 for d in design)
    polishes = "; ".join(
        f"{p['phase']} from {_gain_str(names, p['start'])} to {_gain_str(names, p['end'])}, "
        f"train cost {p['train_cost']:.5g} ({p['stop_reason']})"
        + (" [chosen]" if p["chosen"] else "")
        for p in searched.polished)
    phases = ", ".join(f"{k}: {v} forward passes" if isinstance(v, int) else
                       f"{k}: {v['value_evals']} values and {v['grad_evals']} gradients"
                       for k, v in searched.phases.items())
    return (f"Global start: {len(design)} candidates (the start and a Latin hypercube in "
            f"log-gain space)"
            + (f", {failed} with failed training samples (ranked last)" if failed else "")
            + f"; {polishes}. Batch passes: {phases}")


def run_staged(out, cfg: TuneConfig, *, resume=False, echo=print, progress=None,
               callback=None):
    """`cfg.staged`: `run` on the plain cost from the paper's gains into `<out>/plain`
    (skipped where its `gains.json` is there already), then on the priced cost from its
    tuned gains into `out`. `resume` continues whichever stage was stopped."""
    out = Path(out)
    plain_out = out / "plain"
    done = plain_out / "gains.json"
    if not done.is_file():
        plain = dataclasses.replace(cfg, spec_weight=0.0, staged=False)  # global if asked
        echo(f"stage 1 of 2: the plain cost, from the paper's gains -> {plain_out}")
        run(plain_out, plain, resume=resume and _held(plain_out, plain).is_file(),
            echo=echo, progress=progress, callback=callback)
    payload = json.loads(done.read_text())
    start = tuple(payload["tuned_gains"].values())
    priced = dataclasses.replace(cfg, start=start, staged=False, global_start=None,
                                 local=True)
    echo(f"stage 2 of 2: the specification's miss priced (weight {cfg.spec_weight:g}), "
         f"from {', '.join(f'{g:.5g}' for g in start)} -> {out}")
    return run(out, priced, resume=resume and _held(out, priced).is_file(),
               echo=echo, progress=progress, callback=callback)


def run(out, cfg: TuneConfig = TuneConfig(), *, resume=False, echo=print, progress=None,
        callback=None):
    """Tune, evaluate on the validation profiles, write the results folder.
    `progress(row)` is called after every iteration (the CLI's progress bar).

    `resume`: continue from `<out>/checkpoint.json` (`tuning.CheckpointError` if
    there is none or it does not fit this run)."""
    out = Path(out)
    checkpoint = out / "checkpoint.json"
    held = _held(out, cfg)
    if resume and not held.is_file():
        raise tn.CheckpointError(f"no checkpoint to resume from: {held} does not exist")
    start = time.perf_counter()
    spec, problem, train, val = build(cfg)
    options = cfg.options()

    def cb(row):
        if progress is not None:
            progress(row)
        if callback is not None:
            callback(row)

    # chunks split over another device count move results at round-off
    fingerprint = dict(dataclasses.asdict(cfg), devices=len(jax.devices()))
    searched = None
    if not cfg.local:
        # the design in checkpoint.design.json, each phase in checkpoint.<phase>.json;
        # each polish validated where it ends, as tune_global's default
        searched = tn.tune_global(problem, train, val,
                                  start=tn.GlobalStart(candidates=cfg.global_start),
                                  options=dataclasses.replace(options, validation="end"),
                                  checkpoint=out / "checkpoint",
                                  resume=resume, callback=cb, fingerprint=fingerprint)
        result = searched.result
        # the run's start (the design's first candidate), not the winning polish's
        initial_gains = np.asarray(searched.design[0]["gains"])
    else:
        result = tn.tune(problem, train, val, options=options, checkpoint=checkpoint,
                         resume=resume, callback=cb, fingerprint=fingerprint)
        initial_gains = result.initial_gains
    t_tune = time.perf_counter() - start
    out.mkdir(parents=True, exist_ok=True)
    names = problem.gain_names
    paper_c = problem.controller_with(jnp.asarray(initial_gains))
    tuned_c = problem.controller_with(jnp.asarray(result.gains))
    label = cfg.controller.upper()
    evs, rows = {}, {}
    if cfg.controller == "smc":
        w = float(problem.controller.switch.width)
        exact = lambda c: eqx.tree_at(lambda s: s.switch, c, ej.ExactSign())  # noqa: E731
        runs = [
            ("SMC paper gains, exact sign", exact(paper_c), initial_gains),
            (f"SMC paper gains, tanh w={w:.3g}", paper_c, initial_gains),
            (f"SMC tuned, tanh w={w:.3g} (as tuned)", tuned_c, result.gains),
            ("SMC tuned, exact sign", exact(tuned_c), result.gains),
        ]
    elif cfg.controller == "benchmark":
        label = spec.benchmark[0]
        runs = [(f"{label} (benchmark), paper's", paper_c, initial_gains),
                (f"{label} (benchmark), tuned", tuned_c, result.gains)]
    elif cfg.integral:
        # the paper's law has no integral: its row is the law alone at the paper's gains
        paper = spec.paper_controller(cfg.controller)
        runs = [(f"{label} paper gains", paper, None),
                (f"{label} with integral action, tuned", tuned_c, result.gains)]
    else:
        runs = [(f"{label} paper gains", paper_c, initial_gains),
                (f"{label} tuned", tuned_c, result.gains)]
    if cfg.start is not None:
        # the rows at the initial gains are at the given start, not the paper's
        runs = [(n.replace("paper gains", "start gains").replace("paper's", "start"), c, g)
                if g is not None else (n, c, g) for n, c, g in runs]
        if cfg.integral:
            runs.insert(1, (f"{label} with integral action, start", paper_c,
                            initial_gains))
    bench_name, bench = spec.benchmark
    if cfg.controller != "benchmark":
        runs.append((f"{bench_name} (benchmark)", bench, None))
    # evaluated with the exact clip; exact-sign SMC cannot run under limits (its
    # Filippov phase assumes the commanded input is applied): those rows run without
    exact_limits = None if problem.limits is None else problem.limits.exact()
    for name, controller, gains in runs:
        exact_sign = (isinstance(controller, ej.SlidingMode)
                      and isinstance(controller.switch, ej.ExactSign))
        if exact_sign and (exact_limits is not None or problem.digital is not None):
            name = f"{name} (continuous, without limits)"
        limited = dataclasses.replace(problem, limits=None if exact_sign else exact_limits,
                                      digital=None if exact_sign else problem.digital,
                                      # a conventional law has no map back to hand over
                                      handover=(problem.handover
                                                if controller.uses_energy_map else None))
        ev = evaluate(limited, controller, val, cfg.n_save)
        evs[name] = ev
        rows[name] = (_gain_str(names, gains) if gains is not None else
                      _paper_gains(controller) if controller is not bench else "paper's",
                      summarise(ev))
    title = f"{cfg.experiment}, {label}" + (" with integral action" if cfg.integral else "")
    table = comparison_table(title, rows, len(val))
    on_bound = active_bounds(problem, result.gains)
    passes = result.passes
    table = (table.rstrip("\n") + f"\n\nTuning stopped: {result.stop_reason}, after "
             f"{result.steps} iterations ({passes['value_evals']} batch values and "
             f"{passes['grad_evals']} values with gradients, "
             f"{_GRADIENT_WORDS[problem.gradient_mode]}); "
             + (", ".join(f"{k} on its {v} bound" for k, v in on_bound.items())
                + " (the cost would take it further)" if on_bound
                else "every tuned gain inside its bounds")
             + ("" if problem.limits is None else
                f"; tuned under limits u in [{float(problem.limits.u_min):g}, "
                f"{float(problem.limits.u_max):g}]")
             + ("" if searched is None else ".\n\n" + global_line(searched, names))
             + ".\n\nThe problem:\n\n"
             + "".join(f"- {line}\n" for line in deployment_lines(spec, problem, cfg)))
    plot_names = [k for k in evs if "tanh" not in k] if cfg.controller == "smc" else list(evs)
    plot_before_after(spec, {k: evs[k] for k in plot_names}, out / "before_after.png")
    plot_convergence(result.history, names, out / "convergence.png")
    write_history(out / "history.csv", result.history)
    final = [h for h in result.history if h["accepted"]][-1]
    payload = dict(
        config=dict(dataclasses.asdict(cfg), learning_rate=cfg.resolved_learning_rate),
        names=list(names),
        **{"start_gains" if cfg.start is not None else "paper_gains":
           dict(zip(names, map(float, initial_gains)))},
        tuned_gains=dict(zip(names, map(float, result.gains))),
        active_bounds=on_bound,
        digital=None if problem.digital is None else problem.digital.as_dict(),
        handover=None if problem.handover is None else dict(
            fallback=type(problem.handover.fallback).__name__,
            width=float(problem.handover.width), tau=float(problem.handover.tau)),
        plant_spread=deployed_spread(spec, cfg),
        limits=None if problem.limits is None else {
            ("tuned_with_width" if k == "width" else k): v
            for k, v in problem.limits.as_dict().items()},
        stop_reason=result.stop_reason,
        iterations=result.steps,
        accepted=sum(h["accepted"] for h in result.history) - 1,
        resumed_from=result.resumed_from,
        weights=problem.weights.as_dict(),
        scales=problem.scales.as_dict(),
        # samples that did not end ok at the tuned gains (the training and validation
        # sets), and in each row of the validation table
        failed=dict(train=final["train_failed"], validation=final["val_failed"],
                    **{k: v[1]["failed"] for k, v in rows.items()}),
        note=NULL_NOTE,
        validation={k: nonfinite(v[1]) for k, v in rows.items()},
        tune_wall_s=t_tune,
        total_wall_s=time.perf_counter() - start,
        global_start=None if searched is None else dict(
            candidates=len(searched.design) - 1, design=searched.design,
            polished=searched.polished, phases=searched.phases),
    )
    write_json(out / "gains.json", payload)
    write_json(out / "provenance.json", provenance())
    write_text(out / "comparison.md", table)
    echo(f"  {title}: {_gain_str(names, initial_gains)} -> "
         f"{_gain_str(names, result.gains)} ({result.stop_reason}; "
         f"tuning {t_tune:.0f} s, total {payload['total_wall_s']:.0f} s)")
    return payload, table


def active_bounds(problem, gains, rel=0.01) -> dict:
    """`{gain: "lower" | "upper"}` for each tuned gain within `rel` (relative, in log
    space over the bounds' span) of a bound: the optimum the cost would have lies
    beyond it."""
    if problem.gain_map.lower is None:
        return {}
    lo, hi = np.log(np.asarray(problem.gain_map.lower)), np.log(np.asarray(problem.gain_map.upper))
    g = np.log(np.asarray(gains, float))
    out = {}
    for name, gi, l, h in zip(problem.gain_names, g, lo, hi):
        if gi - l < rel * (h - l):
            out[name] = "lower"
        elif h - gi < rel * (h - l):
            out[name] = "upper"
    return out


def failures(payload) -> dict:
    """`{what: count}` of the samples that did not end ok in a run's `gains.json`
    payload: the training and validation sets at the tuned gains, every row of the
    validation table (empty: none failed)."""
    return {k: n for k, n in payload["failed"].items() if n}


def run_all(out="results/tuning", *, echo=print, **overrides):
    """Every experiment × energy controller with the default `TuneConfig` (plus
    `overrides`); writes `<out>/<experiment>-<controller>/` and `<out>/report.md`."""
    out = Path(out)
    for experiment in EXPERIMENTS:
        for controller in CONTROLLERS:
            cfg = TuneConfig(experiment=experiment, controller=controller, **overrides)
            run(out / f"{experiment}-{controller}", cfg, echo=echo)
    return write_report(out)


def write_report(out="results/tuning"):
    """Join the nine runs' `comparison.md` into `<out>/report.md` and their gains and
    timings into `<out>/summary.json` (also after rerunning one of them)."""
    out = Path(out)
    runs = [f"{e}-{c}" for e in EXPERIMENTS for c in CONTROLLERS]
    report = "\n".join((out / r / "comparison.md").read_text() for r in runs)
    summary = {}
    for r in runs:
        payload = json.loads((out / r / "gains.json").read_text())
        summary[r] = {k: payload.get(k) for k in ("paper_gains", "tuned_gains", "stop_reason",
                                                  "active_bounds", "iterations", "accepted",
                                                  "tune_wall_s", "total_wall_s")}
    write_text(out / "report.md", report)
    write_json(out / "summary.json", summary)
    return report
