"""The `energyjax` command."""

import click


@click.group()
def main():
    """energyjax: energy-space control of power-system components."""


@main.command()
@click.option("--out", default="results/paper", show_default=True, help="Output folder.")
@click.option("--smc-switch", type=click.Choice(["exact", "tanh", "sat"]), default="exact",
              show_default=True, help="Realisation of sign(sigma) in the SMC law.")
@click.option("--smc-width", default=0.01, show_default=True, help="Boundary-layer width [W].")
@click.option("--droop-tg", default=0.2, show_default=True, help="Governor time constant T_g [s].")
@click.option("--droop-a0", default=None, type=float, help="Initial valve [cm] (default: Pm(0)/K_t).")
@click.option("--gen-step", default=1000.0, show_default=True, help="Generator load step [W].")
@click.option("--gen-step-time", default=5.0, show_default=True, help="Step time [s].")
@click.option("--gen-step-rate", default=5.0, show_default=True, help="Sigmoid rate [1/s].")
@click.option("--rlc-constant-horizon", default=5.0, show_default=True)
@click.option("--rlc-timevarying-horizon", default=10.0, show_default=True)
@click.option("--generator-horizon", default=15.0, show_default=True)
@click.option("--rlc-band", default=0.1, show_default=True, help="Settling band [V].")
@click.option("--generator-band", default=0.1, show_default=True, help="Settling band [rad/s].")
@click.option("--solver", type=click.Choice(["auto", "rodas5", "kvaerno5", "tsit5"]), default="auto",
              show_default=True)
@click.option("--workers", default=2, show_default=True, help="Parallel processes.")
def paper(out, **options):
    """Run the paper's three experiments (section 6): figures and metrics table."""
    import time

    from experiments.paper import PaperConfig, run_all

    start = time.perf_counter()
    options["droop_Tg"] = options.pop("droop_tg")
    cfg = PaperConfig(**options)
    click.echo(f"energyjax paper -> {out}")
    _, table = run_all(out, cfg, echo=click.echo)
    click.echo("")
    click.echo(table)
    click.echo(f"wrote {out}/{{rlc_constant,rlc_timevarying,generator_step}}.png, "
               f"metrics.md, metrics.json in {time.perf_counter() - start:.1f} s")


@main.command()
@click.option("--experiment", type=click.Choice(["rlc-constant", "rlc-timevarying", "generator"]),
              default="rlc-constant", show_default=True)
@click.option("--controller", type=click.Choice(["fblc", "smc"]), default="fblc", show_default=True)
@click.option("--out", default=None, help="Results folder (default results/tune/<experiment>-<controller>).")
@click.option("--train", "n_train", default=64, show_default=True, help="Training profiles.")
@click.option("--val", "n_val", default=64, show_default=True, help="Validation profiles.")
@click.option("--seed", default=0, show_default=True, help="Seed of the profile samplers.")
@click.option("--steps", default=60, show_default=True, help="Maximum optimiser iterations.")
@click.option("--optimizer", type=click.Choice(["adam", "lbfgs"]), default="adam", show_default=True)
@click.option("--lr", "learning_rate", default=0.2, show_default=True,
              help="Learning rate (Adam: relative change of the gains per step).")
@click.option("--checkpoint-every", default=5, show_default=True)
@click.option("--smc-width", default=None, type=float,
              help="tanh boundary layer for tuning SMC [W] (default: the cost's power scale).")
@click.option("--resume", is_flag=True, help="Continue from the checkpoint in the results folder.")
def tune(out, resume, **options):
    """Tune FBLC or SMC gains on a batch of load profiles (optax, forward-mode gradients)."""
    from experiments.tune import TuneConfig, run

    cfg = TuneConfig(**options)
    out = out or f"results/tune/{cfg.experiment}-{cfg.controller}"
    click.echo(f"energyjax tune {cfg.experiment} {cfg.controller} -> {out}"
               f"{' (resuming)' if resume else ''}; compiling the batch cost and its gradient ...")
    with click.progressbar(length=cfg.steps, label="tuning", show_pos=True,
                           item_show_func=lambda r: r) as bar:
        def progress(row):
            bar.update(0 if row["step"] == 0 else 1,
                       f"cost {row['train_cost']:.4g} val {row['val_cost']:.4g} "
                       f"failed {row['train_failed'] + row['val_failed']}"
                       f"{'' if row['accepted'] else ' (rejected)'}")

        _, table = run(out, cfg, resume=resume, echo=click.echo, progress=progress)
    click.echo("")
    click.echo(table)
    click.echo(f"wrote {out}/{{gains.json,history.csv,convergence.png,before_after.png,comparison.md}}")


@main.command("tune-report")
@click.option("--out", default="docs/tuning", show_default=True)
@click.option("--train", "n_train", default=64, show_default=True)
@click.option("--val", "n_val", default=64, show_default=True)
@click.option("--steps", default=60, show_default=True)
def tune_report(out, **overrides):
    """Tune FBLC and SMC on all three experiments; write <out>/report.md (the README's tables)."""
    import time

    from experiments.tune import run_all

    start = time.perf_counter()
    report = run_all(out, echo=click.echo, **overrides)
    click.echo(report)
    click.echo(f"wrote {out}/report.md in {time.perf_counter() - start:.0f} s")


@main.command()
@click.option("--experiment", type=click.Choice(["rlc-constant", "rlc-timevarying", "generator"]),
              default="rlc-timevarying", show_default=True)
@click.option("--controller", type=click.Choice(["fblc", "smc", "benchmark"]), default="fblc",
              show_default=True)
@click.option("--samples", default=1000, show_default=True)
@click.option("--seed", default=0, show_default=True)
@click.option("--chunk-size", default=128, show_default=True)
@click.option("--gains", nargs=2, type=float, default=None,
              help="Two gains (K1 K2 or M0 M1); default the paper's.")
@click.option("--devices", type=click.Choice(["one", "all"]), default="one", show_default=True,
              help="'all': shard chunks over every JAX device (on a CPU, export "
                   "XLA_FLAGS=--xla_force_host_platform_device_count=N first).")
@click.option("--smc-switch", type=click.Choice(["exact", "tanh"]), default="exact", show_default=True,
              help="SMC sign: exact (the paper's, two-phase Filippov solve) or the tanh layer "
                   "SMC is tuned with (width --smc-width, default the cost's power scale).")
@click.option("--family", type=click.Choice(["preset", "band-limited"]), default="preset",
              show_default=True, help="Load family: the experiment's preset or a random multisine.")
@click.option("--smc-width", default=None, type=float)
@click.option("--mismatch", is_flag=True,
              help="Design the controller on the nominal plant (the sampled parameters unknown to it).")
@click.option("--out", default=None, help="Results folder (default results/montecarlo/<experiment>-<controller>).")
def montecarlo(out, devices, gains, **options):
    """Monte Carlo over load, parameter, exogenous and initial-state disturbances."""
    from experiments.montecarlo import MonteCarloConfig, run

    cfg = MonteCarloConfig(devices=None if devices == "one" else "all",
                           gains=tuple(gains) if gains else None, **options)
    out = out or f"results/montecarlo/{cfg.experiment}-{cfg.controller}"
    click.echo(f"energyjax montecarlo {cfg.experiment} {cfg.controller}: {cfg.samples} samples "
               f"-> {out} (the first chunk compiles)")
    with click.progressbar(length=cfg.samples, label="samples", show_pos=True) as bar:
        state = {"done": 0}

        def progress(done, total):
            bar.update(done - state["done"])
            state["done"] = done

        summary, _, _ = run(out, cfg, echo=click.echo, progress=progress)
    import json

    click.echo(json.dumps({k: summary[k] for k in summary if k not in ("config", "quantiles")},
                          indent=2))
    click.echo(f"wrote {out}/{{samples.csv,summary.json,fan.png,histograms.png,failures.png}}")


@main.command("montecarlo-report")
@click.option("--out", default="docs/montecarlo", show_default=True)
@click.option("--samples", default=1000, show_default=True)
@click.option("--seed", default=0, show_default=True)
@click.option("--tuning", "tuning_root", default="docs/tuning", show_default=True,
              help="Folder of `energyjax tune-report` (the tuned gains).")
def montecarlo_report(out, samples, seed, tuning_root):
    """Paper against tuned gains, every experiment and controller; writes <out>/report.md."""
    from experiments.montecarlo import run_report

    click.echo(run_report(out, samples=samples, seed=seed, tuning_root=tuning_root,
                          echo=click.echo))


if __name__ == "__main__":
    main()
