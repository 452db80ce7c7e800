"""The result of a closed-loop simulation and its status codes."""

import equinox as eqx
import jax.numpy as jnp
import numpy as np

STATUS_NAMES = (
    "ok",
    "out_of_steps",
    "nonfinite",
    "singular_control_map",
    "port_collapse",
    "solver_failed",
    "sliding_lost",
    "left_region",
)


class Status:
    """Integer status codes of `Solution.status` (vmap-friendly)."""

    OK = 0
    OUT_OF_STEPS = 1  #: the solver used `max_steps` before the horizon
    NONFINITE = 2  #: a state or a saved quantity became non-finite
    SINGULAR_CONTROL_MAP = 3  #: the map back from u_z crossed its singularity (RLC: i1 = 0)
    PORT_COLLAPSE = 4  #: the port variable reached zero (RLC: v1 = 0; generator: omega1 = 0)
    SOLVER_FAILED = 5  #: any other solver failure (e.g. step size underflow)
    #: exact-sign SMC: |Qdot_m| exceeded M0 while sliding, where the two-phase model
    #: stops being the Filippov solution; the solve stops there
    SLIDING_LOST = 6
    #: Monte Carlo: the run ended `ok` but the output left the operating region
    #: (assigned by the study, not by `simulate`)
    LEFT_REGION = 7


def status_name(code) -> str:
    """The name of a status code, e.g. `status_name(sol.status)`.

    Raises `ValueError` for an integer that is not a status code, and `TypeError` for a
    non-integer or an array with more than one element.
    """
    arr = np.asarray(code)
    if arr.size != 1 or not (np.issubdtype(arr.dtype, np.integer) or
                             (np.issubdtype(arr.dtype, np.floating) and float(arr) == int(arr))):
        raise TypeError(f"status_name expects one integer status code, got {code!r}")
    value = int(arr.reshape(()))
    if not 0 <= value < len(STATUS_NAMES):
        raise ValueError(
            f"status code must be an integer in 0..{len(STATUS_NAMES) - 1} "
            f"({', '.join(STATUS_NAMES)}), got {value}")
    return STATUS_NAMES[value]


class Solution(eqx.Module):
    r"""One closed-loop trajectory (a batch of them is the same object with a
    leading axis).

    Saved on the grid `ts` [s]:

    - `x`: physical state, shape `(n, n_x)`; `c`: controller state `(n, n_c)`.
    - `u`, `u_dot`: physical control input and its rate; `y`: regulated output.
    - `load_power`: $P_{load}(t)$.
    - `E`, `p`, `Et`: energy state; `E_ref`, `p_ref`, `Et_ref`: their references,
      those of the equilibrium trajectory $x^{ref}(t)$ at $y^{ref}$ under $P(t)$
      (`Et_ref` $= \tfrac12 \dot x^{ref\top} H \dot x^{ref}$: zero under a constant
      load, `nan` for a plant without `equilibrium`).
    - `sigma`: the SMC sliding variable (`nan` for other controllers).
    - `Qdot_m`: the exogenous reactive-power rate $\dot Q^m$ (what the theorems bound).
    - `interactions`: dict `port`/`control`/`exogenous` of $z = \int (P, \dot Q, P_t)$,
      shape `(n, 3)` each, or `None` when not integrated.
    - `quadratures`: dict of running integrals, shape `(n,)` each: `tracking`
      $\int (y - y^{ref})^2$, `effort` $\int (u - u_{ss})^2$, `wear` $\int \dot u^2$,
      `energy` $\int (E - E^{ref})^2$, `power` $\int (p - p^{ref})^2$, `tracking_t`
      $\int t\,(y - y^{ref})^2$ (for time-weighted costs) and `overshoot`
      $\int \max(0, y - y^{ref} - b)^2$ with $b$ = `simulate`'s `overshoot_band`.

    Scalars: `y_ref`; `status` (see `Status`); `t_final`, where the solve stopped
    (the failure time when `status != 0`); `reaching_time`, when exact-sign SMC first
    reached $\sigma = 0$ (`nan` otherwise or if never); `num_steps`,
    `num_accepted_steps`, `num_rejected_steps`. Values saved past `t_final` are `nan`.
    """

    ts: jnp.ndarray
    x: jnp.ndarray
    c: jnp.ndarray
    u: jnp.ndarray
    u_dot: jnp.ndarray
    y: jnp.ndarray
    load_power: jnp.ndarray
    E: jnp.ndarray
    p: jnp.ndarray
    Et: jnp.ndarray
    E_ref: jnp.ndarray
    p_ref: jnp.ndarray
    Et_ref: jnp.ndarray
    sigma: jnp.ndarray
    Qdot_m: jnp.ndarray
    interactions: dict | None
    quadratures: dict
    y_ref: jnp.ndarray
    status: jnp.ndarray
    t_final: jnp.ndarray
    reaching_time: jnp.ndarray
    num_steps: jnp.ndarray
    num_accepted_steps: jnp.ndarray
    num_rejected_steps: jnp.ndarray

    @property
    def ok(self):
        return self.status == Status.OK

    @property
    def message(self) -> str:
        """A human-readable status line (unbatched solutions only)."""
        name = status_name(self.status)
        if int(self.status) == Status.OK:
            return "ok"
        return f"{name} at t = {float(self.t_final):.6g} s"
