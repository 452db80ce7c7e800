r"""The cost of one closed-loop trajectory: named, weighted, normalised terms.

Every term is a time average over the horizon $T$ divided by the square of a
scale, so that it is dimensionless and a weight means the same for the RLC
(volts) and the generator (rad/s):

| term | definition | scale |
|---|---|---|
| `tracking` | $\frac1T\int (y - y^{ref})^2 dt / s_y^2$ | $s_y$ = the settling band |
| `tracking_late` | $\frac1T\int \frac{2(t - t_0)}{T} (y - y^{ref})^2 dt / s_y^2$ (weights late errors; the weight averages 1) | $s_y$ |
| `energy` | $\frac1T\int (E - E^{ref})^2 dt / s_E^2$ | $s_E = \lvert\partial E^{ref}/\partial y^{ref}\rvert\, s_y$: the energy error of a band-sized output error |
| `power` | $\frac1T\int (p - p^{ref})^2 dt / s_p^2$ | $s_p = s_E / t_c$ |
| `effort` | $\frac1T\int (u - u_{ss})^2 dt / s_u^2$ | $s_u$ = `u_fraction` (10 %) of the nominal steady input |
| `wear` | $\frac1T\int \dot u^2 dt / s_{\dot u}^2$ | $s_{\dot u} = s_u / t_c$ |
| `overshoot` | $\frac1T\int \max(0, y - y^{ref} - b)^2 dt / s_y^2$ (soft: zero inside the band $b$) | $s_y$ |
| `band_excess` | $\frac1T\int_{t \ge t_s} \max(0, \lvert y - y^{ref}\rvert - b)^2 dt / s_y^2$: how far the output misses a settling specification (`TuningProblem.specification`: band $b$ from $t_s$ on; zero on a trajectory that meets it) | $s_y$ |
| `limit` | $\frac1T\int \sum_j \max(0, \lvert x_j\rvert / x_{max,j} - 1)^2 dt$: the relative excess over the state ratings of the loop's `Limits` (0 without) | the ratings |

$t_c$ = 1 s is the time scale that turns energies into powers. A weight of 1 on
`effort`, say, prices an RMS input deviation of 10 % of the steady input as
much as an RMS output error of one band. Every integral is a state of the solve
(`Solution.quadratures`), error-controlled with the trajectory, so a cost needs
only the final point of the save grid.
"""

import equinox as eqx
import jax
import jax.numpy as jnp

TERMS = ("tracking", "tracking_late", "energy", "power", "effort", "wear", "overshoot",
         "band_excess", "limit")


class CostWeights(eqx.Module):
    r"""Weights of the cost terms (see the module docs) and the overshoot band.

    The defaults price output tracking first. With tracking alone the best gains
    are unbounded (faster error dynamics always track better); the `power` term
    bounds them, because for an error decaying at rate λ, $\int \dot e^2 = e_0^2 λ/2$
    grows with λ while $\int e^2 = e_0^2/(2λ)$ shrinks. Effort, wear and overshoot
    carry small weights. Chosen by looking at the terms over a grid of gains
    (docs: "Tune gains").
    """

    tracking: float = 1.0
    tracking_late: float = 0.0
    energy: float = 0.0
    power: float = 0.1
    effort: float = 0.01
    wear: float = 0.01
    overshoot: float = 1.0
    #: the miss of the problem's settling specification (needs
    #: `TuningProblem.specification`): 100 prices the output one band outside the band
    #: for 1 % of the horizon like an RMS output error of one band
    band_excess: float = 0.0
    #: the excess over the state ratings (a current limit): 1 prices a rating exceeded
    #: by 10 % for 1 % of the horizon (1e-4) like an RMS output error of 1 % of a band
    limit: float = 1.0
    #: band of the overshoot penalty, in units of the output's scale s_y
    overshoot_band: float = 0.5

    def __check_init__(self):
        for name in TERMS + ("overshoot_band",):
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or not value >= 0:
                raise ValueError(f"CostWeights.{name} must be a number >= 0, got {value!r}")

    def as_dict(self):
        return {name: getattr(self, name) for name in TERMS + ("overshoot_band",)}


class CostScales(eqx.Module):
    """The scales $s_y, s_E, s_p, s_u, s_{\\dot u}$ of the cost terms."""

    y: jnp.ndarray
    E: jnp.ndarray
    p: jnp.ndarray
    u: jnp.ndarray
    u_dot: jnp.ndarray

    def as_dict(self):
        return {k: float(getattr(self, k)) for k in ("y", "E", "p", "u", "u_dot")}


def cost_scales(plant, y_ref, load_power, band, *, t_c=1.0, u_fraction=0.1) -> CostScales:
    """Scales for `plant` at the output reference `y_ref` and the nominal
    `load_power`: $s_y$ = `band`, $s_E$ from $\\partial E^{ref}/\\partial y^{ref}$ by AD,
    $s_u$ = `u_fraction` of the steady input, $t_c$ [s] turning energies into powers."""
    for name, value in (("band", band), ("t_c", t_c), ("u_fraction", u_fraction)):
        if not float(value) > 0:
            raise ValueError(f"cost_scales: {name} must be > 0, got {value!r}")
    y_ref, load_power = jnp.asarray(y_ref, float), jnp.asarray(load_power, float)
    dE = jax.grad(plant.energy_reference)(y_ref, load_power)
    s_y = jnp.asarray(band, float)
    s_E = jnp.abs(dE) * s_y
    s_u = u_fraction * jnp.abs(plant.steady_input(y_ref, load_power))
    return CostScales(y=s_y, E=s_E, p=s_E / t_c, u=s_u, u_dot=s_u / t_c)


def cost_terms(sol, scales: CostScales) -> dict:
    """The normalised terms of one trajectory (unweighted), from its quadratures
    at the last saved point. `nan` where the solve failed (see `Solution.status`)."""
    q = {k: v[-1] for k, v in sol.quadratures.items()}
    t0, T = sol.ts[0], sol.ts[-1] - sol.ts[0]
    sy2 = scales.y**2
    return dict(
        tracking=q["tracking"] / (T * sy2),
        tracking_late=2 * (q["tracking_t"] - t0 * q["tracking"]) / (T**2 * sy2),
        energy=q["energy"] / (T * scales.E**2),
        power=q["power"] / (T * scales.p**2),
        effort=q["effort"] / (T * scales.u**2),
        wear=q["wear"] / (T * scales.u_dot**2),
        overshoot=q["overshoot"] / (T * sy2),
        band_excess=(q["band_excess"] / (T * sy2) if "band_excess" in q
                     else jnp.zeros_like(T)),
        limit=q["limit"] / T if "limit" in q else jnp.zeros_like(T),
    )


def trajectory_cost(sol, weights: CostWeights, scales: CostScales):
    """`(total, terms)`: the weighted sum of `cost_terms` and the terms themselves."""
    terms = cost_terms(sol, scales)
    total = sum(getattr(weights, k) * terms[k] for k in TERMS if getattr(weights, k) != 0)
    return total, terms
