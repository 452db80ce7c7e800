"""The `energyjax` command.

Exit codes:

- 0: done.
- 1: an unexpected error (a bug, or the machine ran out of something): Python's traceback.
- 2: a usage error: a bad option or combination of options, an output folder that is
  a file, a missing folder, `--resume` without a checkpoint or with one that does not
  fit the run. One line `Error: ...` on stderr naming the option; `energyjax --debug`
  shows the traceback instead.
- 3 (`EXIT_FAILED`): with `--strict`, the run finished and wrote its results, but some
  of its samples or experiments did not end `ok`; one line on stderr says which.

Results (tables, the JSON summary) go to stdout; banners, progress bars and the list of
files written go to stderr. A run that fails removes the output folders it created if
they are still empty.
"""

import contextlib
import dataclasses
import functools
import json
import math
import os
import re
import sys
from pathlib import Path

import click

from . import configs
from .configs import MonteCarloConfig, NetworkConfig, PaperConfig, TuneConfig

EXIT_USAGE = 2
EXIT_FAILED = 3

_info = functools.partial(click.echo, err=True)

_STRICT_HELP = (f"Exit with code {EXIT_FAILED} (one line saying what) if a sample or "
                "experiment did not end ok.")


class RunFailed(click.ClickException):
    """The run finished, but with samples or experiments that did not end ok (`--strict`)."""

    exit_code = EXIT_FAILED


# -- errors as one line ---------------------------------------------------------------


@contextlib.contextmanager
def _one_line():
    """Usage errors as one line `Error: ...`: without their context click prints no
    usage block above it."""
    try:
        yield
    except click.UsageError as e:
        if _debug():  # `--debug`: the traceback, then the one line
            import traceback

            traceback.print_exc(file=sys.stderr)
        if type(e).__name__ != "NoArgsIsHelpError":  # `energyjax` alone: the help
            e.ctx = None
        raise


class _Command(click.Command):
    def make_context(self, *args, **kwargs):
        with _one_line():
            return super().make_context(*args, **kwargs)


class _Group(click.Group):
    command_class = _Command

    def make_context(self, *args, **kwargs):
        with _one_line():
            return super().make_context(*args, **kwargs)

    def invoke(self, ctx):
        with _one_line():
            return super().invoke(ctx)


def _debug() -> bool:
    ctx = click.get_current_context(silent=True)
    return bool(ctx is not None and ctx.find_root().params.get("debug"))


def _param_named_in(command, message):
    """The option whose name appears first in `message` (the configs' errors name their
    fields, which are the options' names)."""
    found = []
    for p in command.params:
        if p.name:
            m = re.search(rf"(?<!\w){re.escape(p.name)}(?!\w)", message, re.IGNORECASE)
            if m:
                found.append((m.start(), -len(p.name), p))
    return min(found, key=lambda f: f[:2])[2] if found else None


@contextlib.contextmanager
def _user_errors(*types, hint=None):
    """Exceptions of `types` raised inside are the user's errors: exit 2 with their
    message on one line, naming the option (`hint`, else the one the message names);
    with `--debug` they propagate with their traceback."""
    try:
        yield
    except types as e:
        if _debug():
            raise
        message = " ".join(str(e).split()) or type(e).__name__
        param = None if hint else _param_named_in(click.get_current_context().command, message)
        if hint or param:
            raise click.BadParameter(message, param=param, param_hint=hint) from e
        raise click.UsageError(message) from e


@contextlib.contextmanager
def _output_folder(out):
    """The folders a run creates for `out` are removed again if it fails while they are
    still empty (the deepest first)."""
    path = Path(out).absolute()
    new = []
    while not path.exists():
        new.append(path)
        path = path.parent
    try:
        yield
    except BaseException:
        for folder in new:
            if not folder.exists():
                continue
            try:
                folder.rmdir()
            except OSError:
                break
        raise


def _check(strict, failed: dict, what: str):
    """`--strict`: exit 3 with one line if anything `failed`; else a warning line."""
    if not failed:
        return
    items = ", ".join(f"{k} {v}" for k, v in failed.items())
    if strict:
        raise RunFailed(f"{what} did not end ok: {items}")
    _info(f"warning: {what} did not end ok: {items} (--strict makes this exit {EXIT_FAILED})")


def _progressbar(**kw):
    return click.progressbar(file=sys.stderr, show_pos=True, **kw)


# -- option types ---------------------------------------------------------------------


class _Float(click.FloatRange):
    """A finite float, optionally in a range (click's `FloatRange` lets `nan` and `inf`
    through)."""

    name = "float"

    def _describe_range(self):
        return "finite" if self.min is None and self.max is None else super()._describe_range()

    def convert(self, value, param, ctx):
        v = click.FLOAT.convert(value, param, ctx)
        if not math.isfinite(v):
            self.fail(f"{value!r} is not a finite number.", param, ctx)
        return super().convert(v, param, ctx)


FINITE = _Float()
POSITIVE = _Float(min=0.0, min_open=True)
NONNEGATIVE = _Float(min=0.0)


class _Gains(click.ParamType):
    """Comma-separated positive numbers, as a tuple."""

    name = "GAINS"

    def convert(self, value, param, ctx):
        if isinstance(value, tuple):
            return value
        try:
            out = tuple(float(v) for v in str(value).split(","))
        except ValueError:
            self.fail(f"{value!r} is not a comma-separated list of numbers", param, ctx)
        if not all(math.isfinite(v) and v > 0 for v in out):
            self.fail(f"{value!r}: every gain must be finite and > 0", param, ctx)
        return out
COUNT = click.IntRange(min=1)
SEED = click.IntRange(min=0)


class _OutDir(click.Path):
    """A folder to write into: not a file, and its nearest existing parent a writable
    folder."""

    def __init__(self):
        super().__init__(file_okay=False, dir_okay=True)

    def convert(self, value, param, ctx):
        value = super().convert(value, param, ctx)
        path = Path(value).absolute()
        for parent in (path, *path.parents):
            if parent.exists():
                if not parent.is_dir():
                    self.fail(f"{str(parent)!r} is a file, not a folder.", param, ctx)
                if not os.access(parent, os.W_OK | os.X_OK) or not _can_write(parent):
                    self.fail(f"{str(parent)!r} is not writable.", param, ctx)
                break
        return value


def _can_write(folder) -> bool:
    """Whether a file can be made in `folder` (tried: `os.access` says yes to root on a
    read-only file system or a folder without write permission)."""
    import tempfile

    try:
        with tempfile.TemporaryFile(dir=folder):
            return True
    except OSError:
        return False


def _default_out(ctx, default):
    """`--out`'s computed default, checked as if it had been given."""
    param = next(p for p in ctx.command.params if p.name == "out")
    return _OutDir().convert(default, param, ctx)


def _option(config, field, *decls, **kw):
    """A click option for field `field` of the config dataclass `config`, named
    `--<field with dashes>` unless `decls` are given, with the field's default (a
    `None` default is the study's value: said in the help)."""
    value = configs.default(config, field)
    decls = decls or (f"--{field.replace('_', '-').lower()}",)
    if value is None:
        help_ = kw.pop("help", "").rstrip()
        if "(default" not in help_:
            help_ = f"{help_} (default: the study's; see `energyjax studies`)".lstrip()
        return click.option(*decls, field, default=None, help=help_, **kw)
    return click.option(*decls, field, default=value, show_default=True, **kw)


# -- the commands ---------------------------------------------------------------------


@click.group(cls=_Group)
@click.option("--debug", is_flag=True,
              help="Show the traceback of a usage error instead of one line.")
@click.version_option(package_name="energyjax", prog_name="energyjax")
def main(debug):
    """energyjax: energy-space control of power-system components.

    Exit codes: 0 done, 1 unexpected error (a bug), 2 usage error, 3 with --strict:
    samples or experiments that did not end ok.
    """


@main.command()
def studies():
    """List the studies of the registry: plant, reference and band, horizon, the
    paper's gains and the benchmark (the values the other commands default to)."""
    from .paper import resolve
    from .presets import STUDIES

    for s in STUDIES.values():
        unit = s.plant.output_unit
        gains = ", ".join(f"{law.upper()} {a:g} {b:g}" for law, (a, b) in s.paper_gains.items())
        label, bench = s.benchmark
        click.echo(f"{s.name}: {s.title}\n"
                   f"  plant {type(s.plant).__name__}, output {s.plant.output_name}, "
                   f"reference {s.y_ref:g} {unit}, band ±{s.band:g} {unit}, "
                   f"horizon {s.horizon:g} s\n"
                   f"  paper gains {gains}; benchmark {label} ({type(bench).__name__}); "
                   f"tuned gains in [{s.gain_bounds[0]:g}, {s.gain_bounds[1]:g}]\n"
                   f"  paper run: x0 " + ", ".join(
                       f"{n} = {v:g} {u}" for n, v, u in
                       zip(s.plant.state_names, s.paper_x0, s.plant.state_units)))
    cfg = dataclasses.asdict(resolve())
    click.echo("energyjax paper, from the studies: " + ", ".join(
        f"--{k.replace('_', '-').lower()} {v:g}" for k, v in cfg.items()
        if configs.default(PaperConfig, k) is None and v is not None))


@main.command()
@click.option("--out", default="results/paper", show_default=True, type=_OutDir(),
              help="Output folder.")
@_option(PaperConfig, "smc_switch", type=click.Choice(configs.SMC_SWITCHES),
         help="Realisation of sign(sigma) in the SMC law.")
@_option(PaperConfig, "smc_width", type=POSITIVE, help="Boundary-layer width [W].")
@_option(PaperConfig, "droop_Tg", "--droop-tg", type=POSITIVE,
         help="Governor time constant T_g [s].")
@_option(PaperConfig, "droop_a0", type=FINITE, help="Initial valve [cm] (default: Pm(0)/K_t).")
@_option(PaperConfig, "gen_step", type=FINITE, help="Generator load step [W].")
@_option(PaperConfig, "gen_step_time", type=NONNEGATIVE, help="Step time [s].")
@_option(PaperConfig, "gen_step_rate", type=POSITIVE, help="Sigmoid rate [1/s].")
@_option(PaperConfig, "rlc_constant_horizon", type=POSITIVE, help="Horizon [s].")
@_option(PaperConfig, "rlc_timevarying_horizon", type=POSITIVE, help="Horizon [s].")
@_option(PaperConfig, "generator_horizon", type=POSITIVE, help="Horizon [s].")
@_option(PaperConfig, "rlc_band", type=POSITIVE, help="Settling band [V].")
@_option(PaperConfig, "generator_band", type=POSITIVE, help="Settling band [rad/s].")
@_option(PaperConfig, "solver", type=click.Choice(configs.SOLVERS),
         help="ODE solver (auto: Rodas5 on the RLC, Tsit5 on the generator).")
@_option(PaperConfig, "workers", type=COUNT, help="Parallel processes.")
@click.option("--strict", is_flag=True, help=_STRICT_HELP)
def paper(out, strict, **options):
    """Run the paper's three experiments (section 6): figures and metrics table."""
    import time

    from .paper import failures, run_all

    start = time.perf_counter()
    with _user_errors(ValueError, TypeError):
        cfg = PaperConfig(**options)
    _info(f"energyjax paper -> {out}")
    with _output_folder(out):
        results, table = run_all(out, cfg, echo=_info)
    click.echo(table)
    _info(f"wrote {out}/{{{','.join(configs.STUDY_NAMES)}}}.png, "
          f"metrics.md, metrics.json in {time.perf_counter() - start:.1f} s")
    failed = failures(results)
    _check(strict, failed, f"{len(failed)} of {sum(map(len, results.values()))} experiments")


@main.command()
@_option(TuneConfig, "experiment", type=click.Choice(configs.STUDY_NAMES),
         help="The study (`energyjax studies` lists them).")
@_option(TuneConfig, "controller", type=click.Choice(configs.TUNE_CONTROLLERS))
@click.option("--out", default=None, type=_OutDir(),
              help="Results folder (default results/tune/<experiment>-<controller>, "
                   "-integral appended with --integral).")
@_option(TuneConfig, "n_train", "--train", type=click.IntRange(min=2), help="Training profiles.")
@_option(TuneConfig, "n_val", "--val", type=click.IntRange(min=2), help="Validation profiles.")
@_option(TuneConfig, "seed", type=SEED, help="Seed of the profile samplers.")
@_option(TuneConfig, "steps", type=COUNT, help="Maximum optimiser iterations.")
@_option(TuneConfig, "optimizer", type=click.Choice(configs.OPTIMIZERS),
         help="L-BFGS (optax.scale_by_lbfgs with an Armijo backtracking line search), or "
              "optax Adam.")
@_option(TuneConfig, "learning_rate", "--lr", type=POSITIVE,
         help="Learning rate (L-BFGS: the fraction of the quasi-Newton step, default 1, the "
              "full step; Adam: about the relative change of the gains per step, default "
              "0.2).")
@_option(TuneConfig, "checkpoint_every", type=COUNT, help="Iterations between checkpoints.")
@_option(TuneConfig, "smc_width", type=POSITIVE,
         help="tanh boundary layer for tuning SMC [W] (default: the cost's power scale).")
@_option(TuneConfig, "limits", "--limits/--no-limits",
         help="Tune under the study's rated limits (input range, state ratings).")
@_option(TuneConfig, "limit_width", type=POSITIVE,
         help="Smoothing of the input saturation while tuning, units of the input "
              "(default: 1 % of its range; evaluated with the exact clip).")
@_option(TuneConfig, "ideal", "--ideal/--deployable",
         help="The paper's idealised problem (the continuous law on exact measurements, the "
              "plant its model), or the deployable one: sampled and delayed (averaged), on "
              "a spread of plants.")
@_option(TuneConfig, "period", type=POSITIVE,
         help="With --deployable: the sampling period [s] (default: the study's, 1e-4 on "
              "the RLC, 1e-2 on the generator).")
@_option(TuneConfig, "spread", type=click.FloatRange(min=0.0, max=1.0, max_open=True),
         help="With --deployable: plant parameters within ±spread of the model's, per "
              "profile (default: the study's, 0.1; 0 for every profile on the model).")
@_option(TuneConfig, "integral", "--integral/--no-integral",
         help="FBLC with integral action on the output error (gains law.K1, law.K2, KI; "
              "anti-windup under the limits).")
@_option(TuneConfig, "spec_weight", type=NONNEGATIVE,
         help="Price the miss of the study's settling specification in the cost (the "
              "weight of its band_excess term; 0: not priced). From the paper's gains it "
              "can stall low: continue a plain run with --start.")
@_option(TuneConfig, "spec_margin", type=click.FloatRange(min=0.0, max=1.0, max_open=True),
         help="With --spec-weight: the fraction of the band kept as margin, the excess "
              "over band x (1 - margin) priced (default 0.5; 0: the band itself, which "
              "the training profiles meet at gains that miss it on others).")
@_option(TuneConfig, "start", type=_Gains(),
         help="The gains to start from, comma-separated in the run's order (e.g. "
              "'15398,633,1.04' for law.K1, law.K2, KI) (default: the paper's)")
@_option(TuneConfig, "staged", "--staged/--no-staged",
         help="With --spec-weight: tune the plain cost first from the paper's gains "
              "(results in <out>/plain), then the priced cost from its optimum.")
@_option(TuneConfig, "handover", type=POSITIVE,
         help="FBLC on the RLC: below this inductor current [A] the proportional law "
              "steers the input, so the loop runs through zero current (a regenerating "
              "load, a start from rest) instead of stopping (default: none, the paper's "
              "map back).")
@_option(TuneConfig, "global_start", type=click.IntRange(min=2), metavar="N",
         help="The global start's candidates: a Latin hypercube of N gains in log-gain "
              "space within the bounds, evaluated with the start, whose best two are "
              "screened by gradient and the lower refined (default: 4 per gain, at "
              "least 8).")
@_option(TuneConfig, "local", "--local/--global",
         help="Descend from the starting gains only, without the global start.")
@_option(TuneConfig, "projected_bounds", "--projected-bounds/--sigmoid-bounds",
         help="Hold the gains in their bounds by projection (slope 1 up to them) instead "
              "of the sigmoid map, whose slope vanishes towards them (default: sigmoid).")
@click.option("--resume", is_flag=True, help="Continue from the checkpoint in the results folder.")
@click.option("--strict", is_flag=True, help=_STRICT_HELP)
def tune(out, resume, strict, **options):
    """Tune FBLC or SMC gains on a batch of load profiles (optax, forward-mode gradients)."""
    from energyjax import tuning as tn
    from .tune import check_start, failures, run, run_staged

    with _user_errors(ValueError, TypeError):
        cfg = TuneConfig(**options)
        check_start(cfg)
    ctx = click.get_current_context()
    out = out or _default_out(ctx, f"results/tune/{cfg.experiment}-{cfg.controller}"
                                   + ("-integral" if cfg.integral else ""))
    held = [p for p in (Path(out) / "checkpoint.json", Path(out) / "plain" / "checkpoint.json",
                        Path(out) / "checkpoint.design.json",
                        Path(out) / "plain" / "checkpoint.design.json")
            if p.exists()]
    if not resume and held:
        raise click.UsageError(f"{out} already holds a tuning run ({held[0]}): "
                               "pass '--resume' to continue it, or choose another '--out' (or "
                               "delete the folder) to start over")
    _info(f"energyjax tune {cfg.experiment} {cfg.controller} -> {out}"
          f"{' (resuming)' if resume else ''}; compiling the batch cost and its gradient ...")
    with (_output_folder(out), _user_errors(tn.CheckpointError, hint="'--resume'"),
          _progressbar(length=cfg.steps * (2 if cfg.staged else 1)
                       * (1 if cfg.local else 2), label="tuning",
                       item_show_func=lambda r: r) as bar):
        def progress(row):
            bar.update(0 if row["step"] == 0 else 1,
                       f"cost {row['train_cost']:.4g} val {row['val_cost']:.4g} "
                       f"failed {row['train_failed'] + row['val_failed']}"
                       f"{'' if row['accepted'] else ' (rejected)'}")

        payload, table = (run_staged if cfg.staged else run)(
            out, cfg, resume=resume, echo=_info, progress=progress)
    click.echo(table)
    held = ("checkpoint.json" if cfg.local
            else "checkpoint.{design,screen0,screen1,refine}.json")
    _info(f"wrote {out}/{{gains.json,history.csv,convergence.png,before_after.png,"
          f"comparison.md}} and {held}")
    _check(strict, failures(payload), "samples")


@main.command("tune-report")
@click.option("--out", default="results/tuning", show_default=True, type=_OutDir())
@_option(TuneConfig, "n_train", "--train", type=click.IntRange(min=2), help="Training profiles.")
@_option(TuneConfig, "n_val", "--val", type=click.IntRange(min=2), help="Validation profiles.")
@_option(TuneConfig, "steps", type=COUNT, help="Maximum optimiser iterations.")
@_option(TuneConfig, "optimizer", type=click.Choice(configs.OPTIMIZERS),
         help="L-BFGS (Armijo line search) or Adam.")
@_option(TuneConfig, "learning_rate", "--lr", type=POSITIVE,
         help="Learning rate (default: L-BFGS 1, Adam 0.2).")
@_option(TuneConfig, "ideal", "--ideal/--deployable",
         help="The paper's idealised problem, or the deployable one (sampled, delayed, on "
              "a spread of plants).")
@click.option("--strict", is_flag=True, help=_STRICT_HELP)
def tune_report(out, strict, **overrides):
    """Tune FBLC, SMC and the benchmark on all three experiments; write <out>/report.md."""
    import time

    from .tune import CONTROLLERS, EXPERIMENTS, failures, run_all

    with _user_errors(ValueError, TypeError):
        TuneConfig(**overrides)
    start = time.perf_counter()
    with _output_folder(out):
        report = run_all(out, echo=_info, **overrides)
    click.echo(report)
    _info(f"wrote {out}/report.md in {time.perf_counter() - start:.0f} s")
    failed = {}
    for name in (f"{e}-{c}" for e in EXPERIMENTS for c in CONTROLLERS):
        payload = json.loads((Path(out) / name / "gains.json").read_text())
        failed.update({f"{name} {k}": n for k, n in failures(payload).items()})
    _check(strict, failed, "samples")


def _montecarlo_failures(summary) -> dict:
    return {name: f"{fraction:.1%}" for name, fraction in summary["failures"].items()}


@main.command()
@_option(MonteCarloConfig, "experiment", type=click.Choice(configs.STUDY_NAMES),
         help="The study (`energyjax studies` lists them).")
@_option(MonteCarloConfig, "controller", type=click.Choice(configs.MONTECARLO_CONTROLLERS),
         help="An energy law, or the study's conventional benchmark.")
@_option(MonteCarloConfig, "samples", type=COUNT, help="Disturbance samples.")
@_option(MonteCarloConfig, "seed", type=SEED, help="Seed of the disturbance samplers.")
@_option(MonteCarloConfig, "chunk_size", type=COUNT, help="Samples per compiled chunk.")
@click.option("--lanes", type=COUNT, default=None,
              help="Integrate each chunk in pooled lanes, this many per "
                   "device, a lane taking the next sample as soon as its own ends (default: "
                   "the chunk under vmap, which waits for its slowest sample; with --lanes "
                   "make --chunk-size several times larger, e.g. --lanes 64 --chunk-size 1024).")
@click.option("--gains", nargs=2, type=FINITE, default=None,
              help="Two gains (K1 K2 or M0 M1); default the paper's.")
@click.option("--devices", type=click.Choice(["one", "all"]), default="one", show_default=True,
              help="'all': shard chunks over every JAX device (on a CPU, export "
                   "XLA_FLAGS=--xla_force_host_platform_device_count=N first).")
@_option(MonteCarloConfig, "smc_switch", type=click.Choice(configs.MONTECARLO_SMC_SWITCHES),
         help="SMC sign: exact (the paper's, two-phase Filippov solve) or the tanh layer "
              "SMC is tuned with (width --smc-width, default the cost's power scale).")
@_option(MonteCarloConfig, "family", type=click.Choice(configs.FAMILIES),
         help="Load family: the study's, or a random multisine on its base load.")
@_option(MonteCarloConfig, "smc_width", type=POSITIVE,
         help="tanh boundary layer [W] (default: the cost's power scale).")
@click.option("--mismatch", is_flag=True,
              help="Design the controller on the nominal plant (the sampled parameters unknown to it).")
@click.option("--limits/--no-limits", "limits", default=None,
              help="Run under the study's rated limits (input range as the exact clip, state "
                   "ratings). Default: under them wherever the law can run so, which is all "
                   "but exact-sign SMC.")
@click.option("--out", default=None, type=_OutDir(),
              help="Results folder (default results/montecarlo/<experiment>-<controller>).")
@click.option("--resume", is_flag=True,
              help="Continue from the chunks already in the results folder (same options).")
@click.option("--strict", is_flag=True, help=_STRICT_HELP)
def montecarlo(out, devices, gains, resume, strict, **options):
    """Monte Carlo over load, parameter, exogenous and initial-state disturbances."""
    from energyjax import StoreError
    from energyjax.io import dumps
    from .montecarlo import run

    with _user_errors(ValueError, TypeError):
        cfg = MonteCarloConfig(devices=None if devices == "one" else "all",
                               gains=tuple(gains) if gains else None, **options)
    ctx = click.get_current_context()
    out = out or _default_out(ctx, f"results/montecarlo/{cfg.experiment}-{cfg.controller}")
    _info(f"energyjax montecarlo {cfg.experiment} {cfg.controller}: {cfg.samples} samples "
          f"-> {out}{' (resuming)' if resume else ''} (the first chunk compiles)")
    with _user_errors(ValueError):
        import jax

        cfg.check_devices(len(jax.devices()) if cfg.devices == "all" else 1)
    with (_output_folder(out), _user_errors(StoreError, hint="'--out' / '--resume'"),
          _progressbar(length=cfg.samples, label="samples") as bar):
        state = {"done": 0}

        def progress(done, total):
            bar.update(done - state["done"])
            state["done"] = done

        summary, _, _ = run(out, cfg, resume=resume, echo=_info, progress=progress)
    click.echo(dumps({k: summary[k] for k in summary if k not in ("config", "quantiles")},
                     indent=2))
    _info(f"wrote {out}/{{samples.csv,summary.json,fan.png,histograms.png,failures.png}}")
    n_bad = round((1 - summary["fraction_ok"]) * summary["samples"])
    _check(strict, _montecarlo_failures(summary) if n_bad else {},
           f"{n_bad} of {summary['samples']} samples")


@main.command("montecarlo-report")
@click.option("--out", default="results/montecarlo", show_default=True, type=_OutDir())
@_option(MonteCarloConfig, "samples", type=COUNT, help="Disturbance samples per study.")
@_option(MonteCarloConfig, "seed", type=SEED, help="Seed of the disturbance samplers.")
@click.option("--tuning", "tuning_root", default="results/tuning", show_default=True,
              type=click.Path(exists=True, file_okay=False),
              help="Folder of `energyjax tune-report` (the tuned gains).")
@click.option("--resume", is_flag=True,
              help="Continue the studies whose folders hold chunks of an interrupted run.")
@click.option("--strict", is_flag=True, help=_STRICT_HELP)
def montecarlo_report(out, samples, seed, tuning_root, resume, strict):
    """Paper against tuned gains, every experiment and controller; writes <out>/report.md."""
    from energyjax import StoreError
    from .montecarlo import run_report, studies

    with _user_errors(FileNotFoundError, ValueError, hint="'--tuning'"):
        names = studies(tuning_root)  # reads the tuned gains
    with _output_folder(out), _user_errors(StoreError, hint="'--out' / '--resume'"):
        report = run_report(out, samples=samples, seed=seed, tuning_root=tuning_root,
                            resume=resume, echo=_info)
    click.echo(report)
    failed = {}
    for name in names:
        summary = json.loads((Path(out) / name / "summary.json").read_text())
        failed.update({f"{name} {k}": v for k, v in _montecarlo_failures(summary).items()})
    _check(strict, failed, "samples")


@main.command()
@_option(NetworkConfig, "case", type=click.Choice(configs.NETWORK_CASES),
         help="ring4: four RLC inverters in a ring; case33bw: the Baran-Wu feeder (pandapower).")
@_option(NetworkConfig, "controller", type=click.Choice(configs.NETWORK_CONTROLLERS),
         help="The law every source runs (none: constant voltage commands).")
@click.option("--out", default=None, type=_OutDir(),
              help="Output folder (default: results/network/<case>-<controller>).")
@_option(NetworkConfig, "horizon", type=POSITIVE, help="Simulated time [s].")
@_option(NetworkConfig, "period", type=NONNEGATIVE,
         help="Sampled communication: zero-order hold at this period [ms]; 0: ideal.")
@_option(NetworkConfig, "sampling", type=NONNEGATIVE,
         help="Every source's law run digitally at this sampling period [us], averaged "
              "with a one-period delay; 0: continuous.")
@_option(NetworkConfig, "on_events", "--on-events/--periodic",
         help="Sampled communication: the link also sends at each edge of a trip or "
              "unplug window (--periodic: at its period only).")
@_option(NetworkConfig, "rates", "--rates/--no-rates",
         help="Ideal communication: the controllers receive the draw's rates too "
              "(--no-rates: the draw alone).")
@_option(NetworkConfig, "draw_filter", type=NONNEGATIVE,
         help="Each source's law receives its node's draw through a second-order "
              "low-pass of this bandwidth [rad/s], its rates from the filter; 0: the raw "
              "draw.")
@_option(NetworkConfig, "integral", type=NONNEGATIVE,
         help="fblc, smc: integral action on each source's node voltage, K_I [1/s]; 0: none.")
@_option(NetworkConfig, "handover", type=NONNEGATIVE,
         help="fblc, smc: where a source's inductor current nears zero its input follows "
              "the proportional law, over a hand-over this wide [A]; 0: none (the run "
              "stops there).")
@_option(NetworkConfig, "K1", "--k1", type=POSITIVE, help="FBLC gain K1.")
@_option(NetworkConfig, "K2", "--k2", type=POSITIVE, help="FBLC gain K2.")
@_option(NetworkConfig, "M0", "--m0", type=POSITIVE, help="SMC gain M0.")
@_option(NetworkConfig, "M1", "--m1", type=POSITIVE, help="SMC gain M1.")
@_option(NetworkConfig, "smc_width", type=POSITIVE, help="SMC tanh boundary layer [W].")
@_option(NetworkConfig, "droop_R", "--droop-r", type=NONNEGATIVE,
         help="Droop resistance R_d [ohm].")
@_option(NetworkConfig, "step", type=FINITE, help="Load step [W] (0: none).")
@_option(NetworkConfig, "step_node", help="Node of the load step (default: the case's third).")
@_option(NetworkConfig, "step_time", type=NONNEGATIVE, help="Time of the load step [s].")
@_option(NetworkConfig, "unplug", help="A node to cut off from its neighbours (default: none).")
@_option(NetworkConfig, "unplug_start", type=NONNEGATIVE, help="Unplug time [s].")
@_option(NetworkConfig, "unplug_end", type=NONNEGATIVE, help="Replug time [s].")
@_option(NetworkConfig, "band", type=POSITIVE, help="Settling band of the metrics [V].")
@_option(NetworkConfig, "n_save", type=click.IntRange(min=2), help="Points saved.")
@_option(NetworkConfig, "samples", type=click.IntRange(min=0),
         help="Monte Carlo samples (0: one run). Each: load steps at every node, the "
              "sources' R, L, C spread, and in thirds nothing more, a line trip or an unplug.")
@_option(NetworkConfig, "seed", type=SEED, help="Monte Carlo seed.")
@_option(NetworkConfig, "load_spread", type=NONNEGATIVE, help="Load steps up to this "
         "fraction of each node's load.")
@_option(NetworkConfig, "spread", type=NONNEGATIVE, help="Sources' R, L, C within this "
         "fraction of nominal.")
@_option(NetworkConfig, "start_offset", type=NONNEGATIVE, help="Monte Carlo: every source "
         "starts up to this far off its steady-state voltage [V].")
@_option(NetworkConfig, "chunk_size", type=COUNT, help="Monte Carlo samples per compiled call.")
@click.option("--resume", is_flag=True,
              help="Monte Carlo: continue from the chunks an interrupted run left in --out.")
@click.option("--strict", is_flag=True, help=_STRICT_HELP)
def network(out, resume, strict, **options):
    """Simulate a DC network case: node voltages and line currents (CSV), per-node
    metrics (CSV, JSON), the voltages' plot and a drawing of the network coloured by
    each node's worst voltage error. With --samples N, a Monte Carlo over disturbances
    at every node (samples.csv, nodes.csv, summary.json, network.png; resumable)."""
    from .network import FILES, MC_FILES, montecarlo, montecarlo_table, run, table

    with _user_errors(ValueError, TypeError):
        cfg = NetworkConfig(**options)
    if out is None:
        out = _default_out(click.get_current_context(),
                           f"results/network/{cfg.case}-{cfg.controller}")
    _info(f"energyjax network {cfg.case} ({cfg.controller}) -> {out}")
    import energyjax as ej

    error_types = (ValueError, ej.NetworkError, ImportError)
    if cfg.samples > 0:
        if not resume and (Path(out) / "chunks").exists():
            raise click.UsageError(f"{out} holds chunks of an earlier run: pass --resume to "
                                   "continue it, or choose another --out")
        # the store's refusal names its fields (chunk_size, ...), not the options: hinted
        with (_output_folder(out), _user_errors(*error_types),
              _user_errors(ej.StoreError, hint="'--out' / '--resume'")):
            summary = montecarlo(cfg, out, echo=_info)
        click.echo(montecarlo_table(summary))
        _info(f"wrote {out}/{{{','.join(MC_FILES)}}}")
        failed = {k: v["samples"] - v.get("ok", 0) for k, v in summary["by_kind"].items()
                  if v["samples"] - v.get("ok", 0)}
        _check(strict, failed, "network samples")
        return
    if resume:
        raise click.UsageError("--resume is for a Monte Carlo run (--samples N)")
    with _output_folder(out), _user_errors(*error_types):
        m = run(cfg, out, echo=_info)
    click.echo(table(m))
    _info(f"wrote {out}/{{{','.join(FILES)}}}")
    result = m["network"]["result"]
    _check(strict, {} if result == "ok" else {"the run": result}, "the network run")


if __name__ == "__main__":
    main()
