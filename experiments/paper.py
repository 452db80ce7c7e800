"""The paper's three studies of section 6, with its parameters and gains.

What the paper leaves open is a field of `PaperConfig`, with a documented default
and a flag of `energyjax paper`.
"""

import dataclasses
import time
from pathlib import Path

import jax.numpy as jnp
import numpy as np

import energyjax as ej
from energyjax.io import provenance, write_json, write_text

from .configs import PaperConfig
from .presets import STUDIES
from .report import (METRIC_COLUMNS, NULL_NOTE, fmt, markdown_table, nonfinite,
                     save_figure, subplots)


def failures(results) -> dict:
    """`{"<study>/<controller>": status}` for every run of `run_all`'s results that did
    not end `ok` (read from `metrics.json`'s `results` too)."""
    return {f"{name}/{label}": m["status"] for name, rows in results.items()
            for label, m in rows.items() if m["status"] != "ok"}


def _switch(cfg):
    if cfg.smc_switch == "exact":
        return ej.ExactSign()
    if cfg.smc_switch == "tanh":
        return ej.TanhSwitch(cfg.smc_width)
    if cfg.smc_switch == "sat":
        return ej.SaturationSwitch(cfg.smc_width)
    raise ValueError(f"smc_switch must be exact, tanh or sat, got {cfg.smc_switch!r}")


def timevarying_load():
    """The paper's time-varying RLC load (the `rlc-timevarying` study's `paper_load`)."""
    return STUDIES["rlc-timevarying"].paper_load


def _generator_step(study):
    """The `SigmoidStep` of the generator study's paper load."""
    return next(t for t in study.paper_load.terms if isinstance(t, ej.SigmoidStep))


def resolve(cfg: PaperConfig = PaperConfig()) -> PaperConfig:
    """`cfg` with every `None` replaced by its study's value in the registry: the
    horizons and bands, the generator's load step and the droop governor's `T_g`
    (`droop_a0` stays `None`, the turbine's equilibrium; `rlc_band` is filled only
    where both RLC studies have one band). `metrics.json` records this."""
    rc, rt, gen = STUDIES["rlc-constant"], STUDIES["rlc-timevarying"], STUDIES["generator"]
    step = _generator_step(gen)
    study_values = dict(
        rlc_constant_horizon=rc.horizon, rlc_timevarying_horizon=rt.horizon,
        generator_horizon=gen.horizon, gen_step=float(step.amplitude),
        gen_step_time=float(step.t_step), gen_step_rate=float(step.rate),
        droop_Tg=float(gen.benchmark[1].T_g), generator_band=gen.band,
        rlc_band=rc.band if rc.band == rt.band else None,
    )
    return dataclasses.replace(cfg, **{k: v for k, v in study_values.items()
                                       if getattr(cfg, k) is None})


def experiments(cfg: PaperConfig = PaperConfig()):
    """The paper's three runs as `study name -> dict` of plant, load, x0, horizon,
    band and `{controller label: (controller, u0)}`, from the registry
    (`experiments.presets`) with `cfg`'s choices: horizons, bands, the generator's
    load step, the SMC switch and the droop governor's time constant and initial
    valve."""
    bands = {"rlc-constant": cfg.rlc_band, "rlc-timevarying": cfg.rlc_band,
             "generator": cfg.generator_band}
    cfg = resolve(cfg)
    horizons = {"rlc-constant": cfg.rlc_constant_horizon,
                "rlc-timevarying": cfg.rlc_timevarying_horizon,
                "generator": cfg.generator_horizon}
    out = {}
    for name, s in STUDIES.items():
        bench_label, bench = s.benchmark
        generator = isinstance(s.plant, ej.SynchronousGenerator)
        load = s.paper_load
        if generator:
            bench = ej.DroopGovernor(bench.r, cfg.droop_Tg,
                                     bench.a0 if cfg.droop_a0 is None else cfg.droop_a0)
            step = _generator_step(s)
            new = ej.SigmoidStep(cfg.gen_step, cfg.gen_step_time, cfg.gen_step_rate)
            load = ej.SumLoad(tuple(new if t is step else t for t in s.paper_load.terms))
        u0 = s.paper_u0  # the energy laws' initial applied voltage (RLC)
        spec = dict(
            title=s.title,
            plant=s.plant,
            load=load,
            x0=jnp.array(s.paper_x0),
            y_ref=s.y_ref,
            horizon=horizons[name],
            band=s.band if bands[name] is None else bands[name],
            controllers={
                bench_label: (bench, None),
                "FBLC": (s.paper_controller("fblc"), u0),
                "SMC": (s.paper_controller("smc", _switch(cfg)), u0),
            },
        )
        if generator:
            # P_m settling is measured from the start of the step (10 % of its rise).
            spec["Pm_settle_from"] = cfg.gen_step_time - 2.197 / cfg.gen_step_rate
        out[name] = spec
    return out


def make_solver(name, plant=None):
    import diffrax as dfx

    if name == "auto":
        name = "tsit5" if isinstance(plant, ej.SynchronousGenerator) else "rodas5"
    solvers = {"rodas5": ej.default_solver, "kvaerno5": dfx.Kvaerno5, "tsit5": dfx.Tsit5}
    if name not in solvers:
        raise ValueError(f"solver must be one of {sorted(solvers)}, got {name!r}")
    return solvers[name]()


def _run_one(job):
    name, label, cfg = job
    spec = experiments(cfg)[name]
    controller, u0 = spec["controllers"][label]
    start = time.perf_counter()
    sol = ej.simulate(
        spec["plant"],
        spec["load"],
        controller,
        spec["x0"],
        spec["horizon"],
        y_ref=spec["y_ref"],
        u0=u0,
        n_save=cfg.n_save,
        solver=make_solver(cfg.solver, spec["plant"]),
        quadratures=True,  # metrics' effort and wear
    )
    sol.y.block_until_ready()
    import jax

    return name, label, jax.tree.map(np.asarray, sol), time.perf_counter() - start


def state_settling_after(sol, index, t_start, rel=0.01):
    """Seconds after `t_start` until state `index` stays within `rel` of its final value."""
    ts, v = np.asarray(sol.ts), np.asarray(sol.x[:, index])
    final = v[-1]
    outside = (np.abs(v - final) > rel * abs(final)) & (ts >= t_start)
    if not outside.any():
        return 0.0
    last = np.nonzero(outside)[0][-1]
    return float(ts[min(last + 1, len(ts) - 1)] - t_start)


def _row(sol, band, wall, spec=None):
    m = {k: float(v) for k, v in ej.metrics(sol, band).items()}
    if spec is not None and "Pm_settle_from" in spec:
        m["Pm_settling_after_step"] = state_settling_after(sol, 1, spec["Pm_settle_from"])
    m["status"] = ej.status_name(sol.status)
    m["t_final"] = float(sol.t_final)
    m["reaching_time"] = float(sol.reaching_time)
    m["wall_time_s"] = wall
    return m


def metrics_table(results, specs) -> str:
    """`metrics.md`: per study, a Markdown table of each controller's metrics
    (`METRIC_COLUMNS`), and the generator's P_m settling after the load step."""
    lines = []
    for name, rows in results.items():
        spec = specs[name]
        unit = spec["plant"].output_unit
        lines.append(
            f"**{spec['title']}** (band ±{spec['band']} {unit}, horizon {spec['horizon']} s; "
            f"overshoot/undershoot/error in {unit})\n"
        )
        lines.append(markdown_table(
            ["controller"] + [title for _, title in METRIC_COLUMNS],
            [[label] + [fmt(m[key]) for key, _ in METRIC_COLUMNS]
             for label, m in rows.items()]))
        if any("Pm_settling_after_step" in m for m in rows.values()):
            lines.append("")
            lines.append(
                "P_m settling after the step (within 1 % of its final value, from 10 % of the "
                "step's rise): "
                + ", ".join(f"{k} {fmt(m['Pm_settling_after_step'])} s"
                            for k, m in rows.items())
            )
        lines.append("")
    return "\n".join(lines)


_PANELS = {
    "InverterRLC": (
        ("load", "load power P [W]"),
        ("x0", "inductor current i1 [A]"),
        ("x1", "capacitor voltage v1 [V]"),
        ("u", "applied voltage u1 [V]"),
    ),
    "SynchronousGenerator": (
        ("load", "load power P [W]"),
        ("x0", "rotor speed ω1 [rad/s]"),
        ("x1", "mechanical power Pm1 [W]"),
        ("u", "valve position a1 [cm]"),
    ),
}


def plot_experiment(spec, sols, path):

    panels = _PANELS[type(spec["plant"]).__name__]
    fig, axes = subplots(2, 2, figsize=(11, 7), sharex=True)
    for ax, (key, label) in zip(axes.flat, panels):
        for name, (sol, _) in sols.items():
            ts = np.asarray(sol.ts)
            if key == "load":
                val = sol.load_power
            elif key == "u":
                val = sol.u
            else:
                val = sol.x[:, int(key[1])]
            ax.plot(ts, np.asarray(val), label=name, lw=1.4)
            if key == "load":
                break
        if key == "x1" and spec["plant"].output_name == "v1" or key == "x0" and spec[
            "plant"
        ].output_name == "omega1":
            ax.axhline(spec["y_ref"], color="k", ls=":", lw=0.8, label="reference")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    for ax in axes[1]:
        ax.set_xlabel("t [s]")
    axes.flat[1].legend()
    fig.suptitle(spec["title"])
    save_figure(fig, path, dpi=110)


def run_all(outdir="results/paper", cfg: PaperConfig = PaperConfig(), echo=print):
    """Run the three studies; write `<name>.png`, `metrics.md`, `metrics.json`."""
    outdir = Path(outdir)
    specs = experiments(cfg)
    jobs = [(name, label, cfg) for name, spec in specs.items() for label in spec["controllers"]]
    # Exact-sign SMC compiles two solves: start the expensive jobs first.
    jobs.sort(key=lambda j: (j[1] != "SMC", j[1] != "FBLC"))
    if cfg.workers > 1:
        import concurrent.futures as cf
        import multiprocessing as mp

        with cf.ProcessPoolExecutor(cfg.workers, mp_context=mp.get_context("spawn")) as pool:
            done = list(pool.map(_run_one, jobs))
    else:
        done = [_run_one(job) for job in jobs]
    by_name = {name: {} for name in specs}
    for name, label, sol, wall in done:
        by_name[name][label] = (sol, wall)
    # the folder is made once the runs are done: a run that fails leaves none behind
    outdir.mkdir(parents=True, exist_ok=True)
    results = {}
    for name, spec in specs.items():
        sols = {label: by_name[name][label] for label in spec["controllers"]}
        plot_experiment(spec, sols, outdir / f"{name}.png")
        results[name] = {
            label: _row(sol, spec["band"], w, spec) for label, (sol, w) in sols.items()
        }
        for label, (sol, w) in sols.items():
            echo(f"  {name:16s} {label:14s} {sol.message:28s} {w:6.1f} s")
    table = metrics_table(results, specs)
    write_text(outdir / "metrics.md", table)
    write_json(outdir / "metrics.json",
               metrics_payload(dataclasses.asdict(resolve(cfg)), results))
    write_json(outdir / "provenance.json", provenance())
    return results, table


def metrics_payload(config: dict, results: dict) -> dict:
    """`metrics.json`: the config, `NULL_NOTE` and the results, each row with its
    `nonfinite` (strict JSON writes NaN and infinities as `null`)."""
    return {
        "config": config,
        "note": NULL_NOTE,
        "results": {name: {label: nonfinite({k: v for k, v in m.items() if k != "nonfinite"})
                           for label, m in rows.items()}
                    for name, rows in results.items()},
    }
