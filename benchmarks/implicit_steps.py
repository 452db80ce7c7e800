"""Why Rodas5: step counts of diffrax's ESDIRK against our Rosenbrock methods.

    python benchmarks/implicit_steps.py

One profile of the issue-3 scenario (`scenario.profiles(1)`, from (P0/79, 79, 79)),
rtol 1e-6, atol 1e-8, error control on the physical states. Prints accepted and
rejected steps and the final voltage for Kvaerno5 with its default chord
iteration (Jacobian frozen over a step), Kvaerno5 with a full Newton iteration,
Rodas4 and Rodas5.
"""

import diffrax as dfx
import jax.numpy as jnp
import optimistix as optx

import scenario as sc

import energyjax as ej


def main():
    prof = jnp.asarray(sc.profiles(1)[0])
    newton = optx.Newton(rtol=sc.RTOL, atol=sc.ATOL, norm=ej.physical_norm)
    solvers = {
        "Kvaerno5 (chord, default)": dfx.Kvaerno5(),
        "Kvaerno5 (Newton)": dfx.Kvaerno5(root_finder=newton),
        "Rodas4": ej.Rodas4(passive=("q", "z")),
        "Rodas5": ej.Rodas5(passive=("q", "z")),
    }
    print("| solver | accepted | rejected | v1(10 s) [V] |\n|---|---|---|---|")
    for name, solver in solvers.items():
        sol = ej.simulate(
            ej.InverterRLC(sc.R, sc.L, sc.C), sc.load(prof), ej.FeedbackLinearization(sc.K1, sc.K2),
            jnp.stack([prof[0] / 79.0, 79.0]), sc.T1,
            quadratures=True, y_ref=sc.V_REF, u0=79.0, n_save=sc.N_SAVE,
            interactions=False, solver=solver,
            stepsize_controller=ej.default_stepsize_controller(sc.RTOL, sc.ATOL, norm=ej.physical_norm),
        )
        print(f"| {name} | {int(sol.num_accepted_steps)} | {int(sol.num_rejected_steps)} | "
              f"{float(sol.y[-1]):.6f} |", flush=True)


if __name__ == "__main__":
    main()
