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


if __name__ == "__main__":
    main()
