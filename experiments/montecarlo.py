"""Monte Carlo over disturbances for the paper's experiments (issue 5).

`run(out, MonteCarloConfig(...))` draws `samples` disturbance scenarios (load
profile, plant parameters, exogenous input m(t), initial state), simulates each
under the chosen controller with `energyjax.run_chunks`, and writes

- `chunks/`: each chunk's results as it finishes (the layout of
  `energyjax.run_chunks(store=...)`: `manifest.json`, `00000.npz`, ..., and
  `outputs/<name>.npy`, the whole batch per output, e.g. `outputs/y.npy`, the
  output on the save grid), so that a killed run continues with
  `run(out, cfg, resume=True)` (CLI: `--resume`);
- `samples.csv`: one row per sample: every sampled input, every metric, status
  (`energyjax.status_name`), theorem checks (pandas: `pd.read_csv`), the headers
  with units (`param_R [ohm]`, `settling_time [s]`, `x0_v1 [V]`; `column_unit`);
- `summary.json` (strict JSON, `null` for a missing value): quantiles,
  specification and failure fractions, theorem checks, and the wall time of this
  invocation (`wall_s`; `samples_per_s` counts the samples it computed, not those
  loaded from `chunks/`);
- `fan.png` (quantiles of the output over time), `histograms.png` (each title
  counts the samples it leaves out, e.g. those that did not settle), `failures.png`
  (failures against the two inputs most rank-correlated with failing, and, apart,
  specification misses among the ok samples against those most correlated with
  missing).

A resumed run ends with the same `samples.csv`, `summary.json` (but for its two
timing fields) and output arrays, bit for bit, as an uninterrupted one (a resume
needs the same configuration, chunk size included). Another `chunk_size` or device
count moves the results at round-off, with the same statuses and step counts:
chunk sizes 1 to 32 gave the same bits, 64 (the default) too but for one value at
2e-16, and 128 differed from them
by at most 1e-11 of an output's largest value with FBLC, 3e-7 with SMC and 4e-6
with the benchmark controller (`benchmarks/chunk_roundoff.py`; see
`energyjax.run_chunks`).
"""

import dataclasses
import json
import re
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import energyjax as ej
from energyjax import tuning as tn
from energyjax.io import provenance, write_json, write_text

from . import report
from .configs import FAMILIES, MonteCarloConfig
from .configs import MONTECARLO_CONTROLLERS as CONTROLLERS
from .configs import STUDY_NAMES as EXPERIMENTS
from .presets import preset, study
from .report import label, markdown_table, percent, save_figure, subplots

Range = tuple[float, float]

#: plant parameters drawn around their nominal values


@dataclasses.dataclass(frozen=True)
class Disturbances:
    """What is drawn per sample, each uniformly.

    - `family`, `initial`: the load profile and initial state (`tuning`).
    - `parameter_spread`: each plant parameter is nominal × (1 + U(−s, s)).
    - The exogenous input $m(t) = A \\sin(2\\pi f t + \\varphi) + B\\,\\sigma(5(t - t_B))$
      (units of the plant's m: A on the RLC, W on the generator), with
      `exo_amplitude` A, `exo_frequency` f, `exo_step` B, `exo_step_time` t_B. It also
      stands for the error in the communicated port interaction, which the paper
      absorbs into $\\dot Q^m$.
    """

    family: tn.LoadFamily
    initial: tn.InitialStates
    parameter_spread: float = 0.1
    exo_amplitude: Range = (0.0, 0.0)
    exo_frequency: Range = (0.1, 1.0)
    exo_step: Range = (0.0, 0.0)
    exo_step_time: Range = (1.0, 4.0)


def band_limited_family(experiment):
    """The preset's base load plus a six-tone random multisine
    (`LoadFamily.band_limited`): up to 50 W per tone below 0.5 Hz on the RLC,
    up to 100 W below 0.2 Hz on the slower generator."""
    base = study(experiment).family.base
    if experiment == "generator":
        return tn.LoadFamily.band_limited(n=6, f_max=0.2, amplitude=(0.0, 100.0), base=base)
    return tn.LoadFamily.band_limited(n=6, f_max=0.5, amplitude=(0.0, 50.0), base=base)


def default_disturbances(experiment, family="preset"):
    if family not in FAMILIES:
        raise ValueError(f"family must be one of {FAMILIES}, got {family!r}")
    spec = study(experiment)
    if family == "band-limited":
        spec = dataclasses.replace(spec, family=band_limited_family(experiment))
    if experiment == "generator":
        return Disturbances(spec.family, spec.initial, 0.1, (0.0, 20.0), (0.1, 1.0),
                            (-50.0, 50.0), (2.0, 10.0))
    T = spec.horizon
    return Disturbances(spec.family, spec.initial, 0.1, (0.0, 0.1), (0.1, 1.0),
                        (-0.1, 0.1), (1.0, T - 1.0))


def sample(experiment, disturbances: Disturbances, n, seed):
    """`(inputs, params)`: the per-sample PyTree (plant, load, exogenous, x0, u0,
    leading axis n) and the sampled numbers by name."""
    spec = study(experiment)
    nominal = spec.plant
    names = tuple(type(nominal).parameter_units)  # the plant's physical parameters
    rng = np.random.default_rng([seed, 1])
    s = disturbances.parameter_spread
    values = {k: float(getattr(nominal, k)) * (1 + rng.uniform(-s, s, n)) for k in names}
    plant = type(nominal)(**{k: jnp.asarray(v) for k, v in values.items()})
    # the load, and an initial state consistent with each sample's own plant
    prof = tn.sample_profiles(nominal, disturbances.family, disturbances.initial, n, seed)
    params = {k: np.asarray(v) for k, v in prof.params.items()}
    y0 = jnp.asarray(params["y0"])
    P_start = jax.vmap(type(prof.load).power)(prof.load, jnp.zeros(n))
    x0 = jax.vmap(lambda p, y, P: p.equilibrium(y, P))(plant, y0, P_start)
    u0 = jax.vmap(lambda p, y, P: p.steady_input(y, P))(plant, y0, P_start)
    if not disturbances.initial.consistent:  # the sampler's perturbation, same draw
        x0 = x0 * (prof.x0 / jax.vmap(nominal.equilibrium)(y0, P_start))
        u0 = u0 * (prof.u0 / jax.vmap(nominal.steady_input)(y0, P_start))
    d = disturbances
    draw = lambda r: r[0] + (r[1] - r[0]) * rng.random(n)  # noqa: E731
    A, f, B, tB = (draw(r) for r in (d.exo_amplitude, d.exo_frequency, d.exo_step, d.exo_step_time))
    phase = draw((0.0, 2 * np.pi))
    exogenous = ej.Sinusoid(A, f, phase) + ej.SigmoidStep(B, tB, np.full(n, 5.0))
    params.update({f"param_{k}": v for k, v in values.items()})
    # the lowest load power over the horizon (on a 5 ms grid): where it reaches zero the
    # RLC's reference current P/v1 does too, and the energy laws' map back divides by i1
    grid = jnp.linspace(0.0, spec.horizon, int(round(spec.horizon / 5e-3)) + 1)
    params["load_min"] = np.asarray(jnp.min(jax.vmap(lambda ld: jax.vmap(ld.power)(grid))(
        prof.load), axis=1))
    params.update(exo_amplitude=A, exo_frequency=f, exo_phase=phase, exo_step=B, exo_step_time=tB)
    for j, name in enumerate(nominal.state_names):
        params[f"x0_{name}"] = np.asarray(x0[:, j])
    params["u0"] = np.asarray(u0)
    inputs = dict(plant=plant, load=prof.load, exogenous=exogenous, x0=x0, u0=u0)
    return inputs, params


def controller_for(cfg, spec):
    """The run's controller: `Study.controller` of the study `spec` describes, at
    `cfg.gains` (in the order of the law's tunable fields; default the paper's)."""
    return spec.controller(
        cfg.controller, None if cfg.controller == "benchmark" else cfg.gains,
        switch=cfg.smc_switch, width=cfg.smc_width)


def sample_function(cfg, spec, controller):
    """`(fn, ts)`: one sample → metrics, status, theorem checks and the output on the grid
    (with `cfg.lanes`: one chunk → the same for each of its samples, through
    `simulate(..., batching=ej.Pooled(cfg.lanes))`; give it to
    `run_chunks(..., batched=True)`)."""
    T, y_ref, band = spec.horizon, spec.y_ref, spec.band
    ts = jnp.linspace(0.0, T, cfg.n_save)
    scales = spec.cost_scales
    model = spec.plant if cfg.mismatch else None
    limits = spec.limits.exact() if cfg.applied_limits else None

    kw = dict(y_ref=y_ref, ts=ts, interactions=False, quadratures=True, max_steps=cfg.max_steps,
              stepsize_controller=ej.default_stepsize_controller(cfg.rtol, cfg.atol),
              model=model, limits=limits)

    def one(s):
        return outputs(ej.simulate(s["plant"], s["load"], controller, s["x0"], T, u0=s["u0"],
                                   exogenous=s["exogenous"], **kw))

    def chunk(c):
        sol = ej.simulate(c["plant"], c["load"], controller, c["x0"], T, u0=c["u0"],
                          exogenous=c["exogenous"], batching=ej.Pooled(cfg.lanes), **kw)
        return jax.vmap(outputs)(sol)

    def outputs(sol):
        m = ej.metrics(sol, band)
        left = (sol.status == ej.Status.OK) & (
            jnp.max(jnp.abs(sol.y - y_ref)) > cfg.region * abs(y_ref))
        status = jnp.where(left, ej.Status.LEFT_REGION, sol.status)
        out = dict(status=status, t_final=sol.t_final, y=sol.y, **m)
        out["max_abs_Qdot_m"] = jnp.nanmax(jnp.abs(sol.Qdot_m))
        if isinstance(controller, ej.FeedbackLinearization):
            out["fblc_condition_fraction"] = ej.fblc_condition(sol.Qdot_m, sol.p - sol.p_ref,
                                                               controller.K2)
            out["error_converged"] = ej.converged(sol.E - sol.E_ref, scales.E)
        if isinstance(controller, ej.SlidingMode):
            bound, applies = ej.smc_reaching_bound(sol.sigma[0], controller.M0, sol.Qdot_m)
            reaching, slack = sol.reaching_time, 0.0
            if isinstance(controller.switch, ej.TanhSwitch):
                # boundary layer: the first saved instant inside |sigma| <= width, so
                # the comparison allows one interval of the save grid
                inside = jnp.abs(sol.sigma) <= controller.switch.width
                reaching = jnp.where(jnp.any(inside), ts[jnp.argmax(inside)], jnp.nan)
                slack = ts[1] - ts[0]
            # not reached within the horizon and the bound lies beyond it: the run
            # cannot say whether the bound held (neither a hit nor a miss)
            beyond = applies & ~jnp.isfinite(reaching) & (bound > T)
            out.update(reaching_time=reaching, reaching_bound=bound,
                       bound_applies=applies, bound_beyond_horizon=beyond,
                       within_bound=applies & (reaching <= bound * (1 + 1e-6) + slack))
        return out

    return (one if cfg.lanes is None else chunk), ts


def meets_spec(cfg, spec, out):
    """Per sample: ended `ok`, settled into the band within `cfg.spec_settling` and a
    steady-state error within the band."""
    return (out["status"] == ej.Status.OK) & (out["settling_time"] <= cfg.spec_settling) & (
        out["steady_state_error"] <= spec.band)


def summarise(cfg, spec, out):
    status = out["status"]
    ok = status == ej.Status.OK
    n = len(status)
    q = (5, 25, 50, 75, 95)
    quantiles = {}
    for k in ej.METRIC_NAMES:
        v = np.asarray(out[k], float)[ok]
        v = v[np.isfinite(v)]
        quantiles[k] = {f"p{p}": float(np.percentile(v, p)) for p in q} if len(v) else None
    meets = meets_spec(cfg, spec, out)
    summary = dict(
        config=dataclasses.asdict(cfg),
        limits=spec.limits.exact().as_dict() if cfg.applied_limits else None,
        samples=n,
        fraction_ok=float(np.mean(ok)),
        fraction_meeting_spec=float(np.mean(meets)),
        specification=f"settling into ±{spec.band} within {cfg.spec_settling} s and "
                      f"steady-state error ≤ {spec.band}",
        failures={ej.status_name(code): float(np.mean(status == code))
                  for code in np.unique(status) if code != ej.Status.OK},
        quantiles=quantiles,
    )
    if "fblc_condition_fraction" in out:
        frac = out["fblc_condition_fraction"][ok]
        summary["fblc"] = dict(
            condition_fraction_mean=float(np.mean(frac)) if len(frac) else None,
            condition_always_held=float(np.mean(frac == 1.0)) if len(frac) else None,
            error_converged=float(np.mean(out["error_converged"][ok])) if len(frac) else None,
        )
    if "reaching_time" in out:
        applies = out["bound_applies"] & ok
        testable = applies & ~out["bound_beyond_horizon"]
        summary["smc"] = dict(
            bound_applies=float(np.mean(applies)),
            bound_beyond_horizon=float(np.mean(out["bound_beyond_horizon"] & ok)),
            reached=float(np.mean(np.isfinite(out["reaching_time"]) & ok)),
            within_bound_where_testable=(float(np.mean(out["within_bound"][testable]))
                                         if np.any(testable) else None),
        )
    return summary, meets


#: units of the sampled load-profile numbers (`tuning.sample_profiles`) and of the
#: per-sample outputs that do not depend on the plant; a key matching none has no unit
_UNITS = (
    (r"P0|(step|ramp|sine)\d+_amplitude|load_min", "W"),
    (r"(step\d+|exo_step)_time|ramp\d+_(start|duration)", "s"),
    (r"step\d+_rate", "1/s"),
    (r"(sine\d+|exo)_frequency", "Hz"),
    (r"(sine\d+|exo)_phase", "rad"),
    (r"t_final|settling_time|reaching_time|reaching_bound", "s"),
    (r"max_abs_Qdot_m", "W/s"),
)


def column_unit(key, plant=None) -> str:
    """The unit of a `samples.csv` column (`""`: none, or not declared by the plant):
    `param_R` ohm, `x0_v1` V, `y0` and the output errors in the plant's output unit,
    `u0` in its input unit, `exo_amplitude` in its exogenous unit, load powers W,
    times s, `effort` and `wear` as `energyjax.quantity_units`."""
    for pattern, unit in _UNITS:
        if re.fullmatch(pattern, key):
            return unit
    if plant is None:
        return ""
    cls = plant if isinstance(plant, type) else type(plant)
    if key.startswith("param_"):
        return cls.parameter_units.get(key[len("param_"):], "")
    if key.startswith("x0_"):
        return dict(ej.state_labels(cls)).get(key[len("x0_"):], "")
    if key in ("y0", "peak_error", "overshoot", "undershoot", "steady_state_error"):
        return cls.output_unit
    if key == "u0":
        return cls.input_unit
    if key in ("exo_amplitude", "exo_step"):
        return cls.exogenous_unit
    if key in ("effort", "wear"):
        return ej.quantity_units(cls)[key]
    return ""


def write_csv(path, params, out, meets, plant=None):
    """`samples.csv`, written atomically (one row per sample, the status by name).
    Headers carry units where known (`param_R [ohm]`, `settling_time [s]`,
    `x0_v1 [V]`; `column_unit`); `sample`, `status`, `meets_spec` and the counts and
    checks have none."""
    cols = {k: np.asarray(v) for k, v in params.items()}
    for k, v in out.items():
        if k != "y":
            cols[k] = np.asarray(v)
    cols["status"] = np.array([ej.status_name(s) for s in out["status"]])
    cols["meets_spec"] = meets
    keys = list(cols)
    def cell(v):
        return v.item() if hasattr(v, "item") else v

    report.write_csv(path, ["sample"] + [label(k, column_unit(k, plant)) for k in keys],
                     ([i] + [cell(cols[k][i]) for k in keys]
                      for i in range(len(cols["status"]))))


def rank_inputs(params, bad, among=None):
    """`[(name, score)]`: the sampled inputs by the strength of their rank
    correlation with `bad` (a boolean per sample), strongest first, over the samples
    `among` (default all). Empty where `bad` is constant there (nothing to explain);
    inputs constant there are left out."""
    among = np.ones(len(bad), bool) if among is None else np.asarray(among, bool)
    b = np.asarray(bad, float)[among]
    if len(b) < 2 or b.std() == 0:
        return []
    scores = {}
    for k, v in params.items():
        v = np.asarray(v, float)[among]
        if v.std() == 0:
            continue
        r = np.argsort(np.argsort(v)).astype(float)
        scores[k] = float(abs(np.corrcoef(r, b)[0, 1]))
    return sorted(scores.items(), key=lambda kv: kv[1], reverse=True)


def influential(params, bad):
    """The two sampled inputs most rank-correlated with `bad` (the first two inputs
    where `bad` is constant)."""
    ranked = rank_inputs(params, bad)
    return [k for k, _ in ranked[:2]] if ranked else list(params)[:2]


def failure_causes(params, out, meets, k=2):
    """The inputs that best explain failures and, separately, specification misses:
    `{"failures": [(name, score)] * k, "misses": [...]}`, `rank_inputs` of
    "did not end ok" over every sample and of "missed the specification" over the
    samples that ended ok (a failure is no miss, so frequent misses with one cause do
    not hide rarer failures with another)."""
    ok = np.asarray(out["status"]) == ej.Status.OK
    return dict(failures=rank_inputs(params, ~ok)[:k],
                misses=rank_inputs(params, ~np.asarray(meets, bool), among=ok)[:k])


def histogram_values(key, values, unit=""):
    """`(finite values, title)` for a histogram of `values`: the title is
    `label(key, unit)` and, where any were left out, how many of how many: `(789 of
    981 not settled, not shown)` for infinite settling times, `(3 of 981 non-finite,
    not shown)` otherwise."""
    v = np.asarray(values, float).reshape(-1)
    finite = np.isfinite(v)
    title = label(key, unit)
    dropped = int(np.sum(~finite))
    if dropped:
        settled = key == "settling_time" and np.all(np.isposinf(v[~finite]))
        title += (f" ({dropped} of {len(v)} {'not settled' if settled else 'non-finite'}, "
                  "not shown)")
    return v[finite], title


def fan_chart(ax, ts, out, y_ref, plant=None):
    """Quantiles (5–95 %, 25–75 %, median) of the saved output over the `ok` samples
    (y-axis labelled with the plant's output and unit, `v1 [V]`, where `plant` is
    given). `out["y"]` may be memory-mapped: it is read a block of save instants at
    a time."""
    ok = np.asarray(out["status"]) == ej.Status.OK
    y = out["y"]
    if ok.any():
        step = max(1, 2**22 // max(1, int(ok.sum())))  # at most 32 MiB of float64 at once
        p = np.concatenate([np.nanpercentile(np.asarray(y[:, j:j + step])[ok],
                                             [5, 25, 50, 75, 95], axis=0)
                            for j in range(0, y.shape[1], step)], axis=1)
        ax.fill_between(ts, p[0], p[4], alpha=0.25, label="5–95 %")
        ax.fill_between(ts, p[1], p[3], alpha=0.45, label="25–75 %")
        ax.plot(ts, p[2], lw=1.5, label="median")
    ax.axhline(y_ref, color="k", ls=":", lw=0.8)
    ax.set_xlabel("t [s]")
    if plant is not None:
        ax.set_ylabel(label(plant.output_name, plant.output_unit))
    ax.grid(alpha=0.3)
    return int(ok.sum())


def _scatter(ax, params, names, groups, plant):
    """Samples in `groups` (`[(mask, label, marker)]`) against the inputs `names`
    (one input: against the sample index)."""
    n = len(groups[0][0])
    xs = np.asarray(params[names[0]], float)
    ys = np.asarray(params[names[1]], float) if len(names) > 1 else np.arange(n)
    for mask, name, style in groups:
        if np.any(mask):
            ax.plot(xs[mask], ys[mask], style, ms=4, label=f"{name} ({int(mask.sum())})")
    ax.set_xlabel(label(names[0], column_unit(names[0], plant)))
    ax.set_ylabel(label(names[1], column_unit(names[1], plant)) if len(names) > 1
                  else "sample")
    ax.legend(fontsize=8)


def failure_map(axes, out, params, meets, plant=None):
    """Two panels (`axes`, a pair): every sample against the two inputs most
    rank-correlated with failing, by status; and the samples that ended ok against
    the two most rank-correlated with missing the specification among them
    (`failure_causes`). `plant` labels the inputs with units.

    **Returns:** `failure_causes(params, out, meets)`.
    """
    ax_f, ax_m = axes
    status = np.asarray(out["status"])
    ok = status == ej.Status.OK
    meets = np.asarray(meets, bool)
    causes = failure_causes(params, out, meets)
    if causes["failures"]:
        groups = [(ok, "ok", ".")] + [
            (status == code, ej.status_name(code), "o")
            for code in np.unique(status[~ok])]
        _scatter(ax_f, params, [k for k, _ in causes["failures"]], groups, plant)
    else:
        ax_f.text(0.5, 0.5, "no failures" if ok.all() else "every sample failed",
                  ha="center", va="center", transform=ax_f.transAxes)
    ax_f.set_title(f"failures: {int((~ok).sum())} of {len(ok)}", fontsize=10)
    if causes["misses"]:
        _scatter(ax_m, params, [k for k, _ in causes["misses"]],
                 [(ok & meets, "meets spec", "."), (ok & ~meets, "misses spec", "x")], plant)
    else:
        ax_m.text(0.5, 0.5, "no ok samples" if not ok.any() else (
            "every ok sample meets the specification" if meets[ok].all()
            else "no ok sample meets the specification"),
            ha="center", va="center", transform=ax_m.transAxes)
    ax_m.set_title(f"specification misses among the ok: {int((ok & ~meets).sum())} of "
                   f"{int(ok.sum())}", fontsize=10)
    return causes


def plot(out_dir, cfg, spec, ts, out, params, meets):
    plant = spec.plant
    fig, ax = subplots(figsize=(8, 4))
    n_ok = fan_chart(ax, ts, out, spec.y_ref, plant)
    ax.set_title(f"{cfg.experiment}, {cfg.controller}: {n_ok} of {len(meets)} samples ok")
    if n_ok:  # no quantiles to label otherwise
        ax.legend()
    save_figure(fig, out_dir / "fan.png")

    ok = out["status"] == ej.Status.OK
    keys = [k for k in ("settling_time", "peak_error", "overshoot", "steady_state_error",
                        "effort", "wear") if k in out]
    fig, axes = subplots(2, 3, figsize=(12, 6))
    for ax, k in zip(axes.flat, keys):
        v, title = histogram_values(k, np.asarray(out[k], float)[ok], column_unit(k, plant))
        if len(v):
            ax.hist(v, bins=40)
        ax.set_title(title, fontsize=9)
    fig.suptitle(f"over the {int(ok.sum())} of {len(ok)} samples that ended ok", fontsize=10)
    save_figure(fig, out_dir / "histograms.png")

    fig, axes = subplots(1, 2, figsize=(12, 5))
    failure_map(axes, out, params, meets, plant)
    fig.suptitle("failures and specification misses, each against the inputs most "
                 "rank-correlated with it", fontsize=10)
    save_figure(fig, out_dir / "failures.png")


def _fingerprint(cfg):
    """The configuration as the chunk store records it; `lanes` only where set, so that a
    store written before the option existed still resumes."""
    fp = dataclasses.asdict(cfg)
    if cfg.lanes is None:
        del fp["lanes"]
    return fp


def _stored_samples(store, cfg):
    """Samples in the chunk files already in `store` (for the throughput only: a
    file found unusable is recomputed all the same)."""
    n, size = cfg.samples, cfg.chunk_size
    ks = {int(p.stem) for p in Path(store).glob("[0-9]*.npz") if p.stem.isdigit()}
    return sum(min(size, n - k * size) for k in ks if k * size < n)


def run(out, cfg: MonteCarloConfig = MonteCarloConfig(), *, resume=False, echo=print,
        progress=None):
    """Run `cfg` into the folder `out` (see the module's docstring for what it writes).

    Each chunk's results go to `<out>/chunks/` as the chunk finishes. Without
    `resume`, a folder that already holds a run's chunks is refused (`ValueError`),
    so that a forgotten `--resume` cannot overwrite hours of results: delete it to
    start over. `resume=True` loads the complete chunks, recomputes missing or
    unusable (truncated, corrupt) ones and writes every output again;
    `energyjax.StoreError` if `out` holds nothing to resume, or a run while `resume`
    is false, or naming what differs if its chunks are another run's (other config, samples or inputs).
    Nothing is created in `out` before the configuration is checked and the inputs
    are sampled. One process only (the chunk store does not run under
    `jax.distributed`; use `energyjax.run_chunks` without a store there).

    **Returns:** `(summary, out, params)`: the summary dict, the outputs by name
    (`out["y"]` memory-mapped from `<out>/chunks/outputs/y.npy`), the sampled inputs.
    """
    spec = study(cfg.experiment)
    controller = controller_for(cfg, spec)
    inputs, params = sample(cfg.experiment, default_disturbances(cfg.experiment, cfg.family),
                            cfg.samples, cfg.seed)
    one, ts = sample_function(cfg, spec, controller)
    out_dir = Path(out)
    store = out_dir / "chunks"
    held = (store / "manifest.json").exists()
    if resume and not held:
        raise ej.StoreError(f"nothing to resume in {out_dir}: {store / 'manifest.json'} is "
                            "missing (run without resume to start)")
    if held and not resume:
        raise ej.StoreError(f"{out_dir} already holds a Monte Carlo run ({store}): resume "
                            "it (resume=True, CLI --resume), or delete the folder to start "
                            "over")
    stored = _stored_samples(store, cfg) if held else 0
    if stored:
        echo(f"  resuming: {stored} of {cfg.samples} samples in {store}")
    start = time.perf_counter()
    result = ej.run_chunks(one, inputs, cfg.chunk_size, devices=cfg.devices,
                           progress=progress, store=store,
                           fingerprint=_fingerprint(cfg), batched=cfg.lanes is not None)
    wall = time.perf_counter() - start
    # per-sample numbers into memory; the trajectories stay memory-mapped
    out = {k: (v if k == "y" else np.array(v)) for k, v in result.items()}
    summary, meets = summarise(cfg, spec, out)
    summary["wall_s"] = wall
    summary["samples_per_s"] = (cfg.samples - stored) / wall
    write_csv(out_dir / "samples.csv", params, out, meets, spec.plant)
    write_json(out_dir / "summary.json", summary)
    write_json(out_dir / "provenance.json", provenance())
    plot(out_dir, cfg, spec, np.asarray(ts), out, params, meets)
    echo(f"  {cfg.samples} samples in {wall:.1f} s: {summary['fraction_ok']:.1%} ok, "
         f"{summary['fraction_meeting_spec']:.1%} meet the specification")
    return summary, out, params


# -- the study: paper against tuned gains on every experiment ----------------------


def tuned_gains(experiment, controller, root="results/tuning"):
    """The gains `energyjax tune-report` found (`<root>/<experiment>-<controller>/gains.json`):
    `FileNotFoundError` if it is missing, `ValueError` if it is not such a file."""
    path = Path(root) / f"{experiment}-{controller}" / "gains.json"
    if not path.exists():
        raise FileNotFoundError(f"tuned gains for {experiment}/{controller}: {path} is missing "
                                "(run `energyjax tune-report`)")
    law = {"fblc": ej.FeedbackLinearization, "smc": ej.SlidingMode}[controller]
    names = law.tunable_names()
    try:
        saved = json.loads(path.read_text())["tuned_gains"]
        if not isinstance(saved, dict):
            raise TypeError(f"tuned_gains is a JSON {type(saved).__name__}, not an object")
    except (ValueError, KeyError, TypeError) as e:
        raise ValueError(f"{path} is not the gains.json of `energyjax tune` "
                         f"({type(e).__name__}: {e})") from None
    if sorted(saved) != sorted(names):
        raise ValueError(f"{path} holds the gains {sorted(saved)}, not {law.__name__}'s "
                         f"{list(names)}")
    bad = [f"{n} = {saved[n]!r}" for n in names
           if not (isinstance(saved[n], (int, float)) and not isinstance(saved[n], bool)
                   and np.isfinite(saved[n]) and saved[n] > 0)]
    if bad:
        raise ValueError(f"{path}: the tuned gains must be finite numbers > 0, got "
                         f"{', '.join(bad)}")
    return tuple(float(saved[n]) for n in names)


def studies(tuning_root="results/tuning"):
    """`{name: (label, MonteCarloConfig kwargs)}`: per experiment, FBLC and exact-sign
    SMC at the paper's and the tuned gains, tuned SMC with the tanh layer it was
    tuned with, and the conventional benchmark; and the time-varying RLC again
    under the band-limited load family."""
    out = {}
    for experiment in EXPERIMENTS:
        fblc, smc = (tuned_gains(experiment, c, tuning_root) for c in ("fblc", "smc"))
        name = study(experiment).benchmark[0]
        out.update({
            f"{experiment}-fblc": ("FBLC, paper gains", dict(experiment=experiment)),
            f"{experiment}-fblc-tuned": ("FBLC, tuned", dict(experiment=experiment, gains=fblc)),
            f"{experiment}-smc": ("SMC exact sign, paper gains",
                                  dict(experiment=experiment, controller="smc")),
            f"{experiment}-smc-tuned": ("SMC exact sign, tuned",
                                        dict(experiment=experiment, controller="smc", gains=smc)),
            f"{experiment}-smc-tuned-tanh": ("SMC tanh layer, tuned",
                                             dict(experiment=experiment, controller="smc",
                                                  gains=smc, smc_switch="tanh")),
            f"{experiment}-benchmark": (f"{name} (benchmark)",
                                        dict(experiment=experiment, controller="benchmark")),
        })
    for experiment, group in (("rlc-timevarying", "rlc-mismatch"),
                              ("generator", "generator-mismatch")):
        fblc, smc = (tuned_gains(experiment, c, tuning_root) for c in ("fblc", "smc"))
        name = study(experiment).benchmark[0]
        mm = dict(experiment=experiment, mismatch=True)
        out.update({
            f"{group}-fblc": ("FBLC, paper gains", mm),
            f"{group}-fblc-tuned": ("FBLC, tuned", dict(mm, gains=fblc)),
            f"{group}-smc-tuned-tanh": ("SMC tanh layer, tuned",
                                        dict(mm, controller="smc", gains=smc, smc_switch="tanh")),
            f"{group}-benchmark": (f"{name} (benchmark)", dict(mm, controller="benchmark")),
        })
    fblc, smc = (tuned_gains("rlc-timevarying", c, tuning_root) for c in ("fblc", "smc"))
    bl = dict(experiment="rlc-timevarying", family="band-limited")
    out.update({
        "rlc-band-limited-fblc": ("FBLC, paper gains", bl),
        "rlc-band-limited-fblc-tuned": ("FBLC, tuned", dict(bl, gains=fblc)),
        "rlc-band-limited-smc-tuned": ("SMC exact sign, tuned",
                                       dict(bl, controller="smc", gains=smc)),
        "rlc-band-limited-benchmark": ("Brayton-Moser (benchmark)", dict(bl, controller="benchmark")),
    })
    return out


GROUPS = {
    "rlc-constant": "RLC, constant load 500–1 500 W, 5 s",
    "rlc-timevarying": "RLC, time-varying load (steps, ramp, sinusoid), 10 s",
    "generator": "Generator, load step 500–1 500 W, 15 s",
    "rlc-band-limited": "RLC, band-limited load (six-tone multisine ≤ 0.5 Hz), 10 s",
    "rlc-mismatch": "RLC, time-varying load, the ±10 % parameters unknown to the controller "
                    "(designed on the nominal plant), 10 s",
    "generator-mismatch": "Generator, the ±10 % parameters unknown to the controller, 15 s",
}

#: the columns of the report's tables (`table_cells`)
TABLE_COLUMNS = ("controller", "gains", "ok", "meets spec", "failures", "settling p50 [s]",
                 "steady-state error p50 / p95", "peak error p50 / p95", "wear p50",
                 "FBLC: condition held (mean)", "FBLC: converged", "SMC: reached",
                 "SMC: bound applies", "SMC: within bound (testable)",
                 "SMC: bound beyond horizon", "wall [s]")


def _q(summary, key, p):
    q = summary["quantiles"].get(key)
    return "–" if q is None else f"{q[f'p{p}']:.3g}"


def table_cells(name, summary) -> list[str]:
    """One study's row of the report's table (`TABLE_COLUMNS`) from its summary."""
    cfg = summary["config"]
    gains = "–" if cfg["controller"] == "benchmark" else (
        "paper" if cfg["gains"] is None else "(" + ", ".join(f"{g:.4g}" for g in cfg["gains"]) + ")")
    fails = ", ".join(f"{k} {percent(v)}" for k, v in summary["failures"].items()) or "–"
    fb, sm = summary.get("fblc", {}), summary.get("smc", {})
    return [name, gains, percent(summary["fraction_ok"]),
            percent(summary["fraction_meeting_spec"]), fails,
            _q(summary, "settling_time", 50),
            f"{_q(summary, 'steady_state_error', 50)} / "
            f"{_q(summary, 'steady_state_error', 95)}",
            f"{_q(summary, 'peak_error', 50)} / {_q(summary, 'peak_error', 95)}",
            _q(summary, "wear", 50),
            percent(fb.get("condition_fraction_mean")) if fb else "–",
            percent(fb.get("error_converged")) if fb else "–",
            percent(sm.get("reached")) if sm else "–",
            percent(sm.get("bound_applies")) if sm else "–",
            percent(sm.get("within_bound_where_testable")) if sm else "–",
            percent(sm.get("bound_beyond_horizon")) if sm else "–",
            f"{summary['wall_s']:.1f}"]


def _group(name):
    """The longest `GROUPS` key that prefixes a study's name."""
    return max((g for g in GROUPS if name.startswith(g + "-")), key=len)


def write_report(out="results/montecarlo", tuning_root="results/tuning"):
    """`<out>/report.md` from the studies' `summary.json` files (rerunnable alone)."""
    out = Path(out)
    lines = []
    runs = studies(tuning_root)
    for group, title in GROUPS.items():
        names = [n for n in runs if _group(n) == group]
        first = json.loads((out / names[0] / "summary.json").read_text())
        lines.append(f"**{title}**: {first['samples']} samples, seed "
                     f"{first['config']['seed']}, the same samples in every row; "
                     f"specification: {first['specification']}. Quantiles over the samples "
                     "that ended `ok`.\n")
        rows = []
        for n in names:
            summary = json.loads((out / n / "summary.json").read_text())
            unlimited = summary.get("limits") is None
            rows.append(table_cells(runs[n][0] + (" (without limits)" if unlimited else ""),
                                    summary))
        lines += [markdown_table(TABLE_COLUMNS, rows), ""]
    text = "\n".join(lines)
    write_text(out / "report.md", text)
    return text


def run_report(out="results/montecarlo", *, samples=1000, seed=0, tuning_root="results/tuning",
               resume=False, echo=print, progress=None):
    """Run every study (`studies`) and write `<out>/report.md`. `resume=True`
    continues the studies that `<out>/<study>/chunks/` holds and starts the others;
    without it, a study folder that holds chunks is refused (`run`)."""
    out = Path(out)
    for name, (title, kw) in studies(tuning_root).items():
        echo(f"{name}: {title}")
        folder = out / name
        run(folder, MonteCarloConfig(samples=samples, seed=seed, **kw), echo=echo,
            progress=progress,
            resume=resume and (folder / "chunks" / "manifest.json").exists())
    return write_report(out, tuning_root)
