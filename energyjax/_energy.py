r"""Lifting a physical state to energy space (the paper's section 3).

Every time derivative here ($\dot x$, $\ddot x$, $\dot e$, $\dot f$) is taken by
`jax.jvp` along the component's own vector field; nothing is hand-derived.
"""

import equinox as eqx
import jax
import jax.numpy as jnp

from ._custom_types import RealScalar, Scalar, State

# Components have a handful of states. Their quadratic forms and port sums are written
# out as elementwise multiply-adds: under `vmap`, XLA's CPU backend hands a batched
# `x @ H @ x` of 2 x 2 blocks to a library kernel (a "ynn_fusion") that cost a quarter
# of a step's time in the batched scenario (`benchmarks/step_profile.py --chunk 2048`);
# elementwise, it fuses with the arithmetic around it.
_WRITE_OUT_MAX = 8


def _total(v):
    """`jnp.sum(v)`, written out for small arrays."""
    v = jnp.asarray(v)
    if v.ndim == 0:
        return v
    if v.size == 0 or v.size > _WRITE_OUT_MAX:
        return jnp.sum(v)
    flat = jnp.ravel(v)
    out = flat[0]
    for k in range(1, flat.shape[0]):
        out = out + flat[k]
    return out


def quadratic_form(a, M, b):
    r"""$a^\top M b$ for state vectors `a`, `b` and a square matrix `M`, written out
    for small sizes."""
    n = a.shape[0]
    if n == 0 or n > _WRITE_OUT_MAX:
        return a @ M @ b
    out = None
    for i in range(n):
        for j in range(n):
            term = a[i] * M[i, j] * b[j]
            out = term if out is None else out + term
    return out


class PortPower(eqx.Module):
    r"""Instantaneous power $P = e f$, reactive-power rate
    $\dot Q = e \dot f - f \dot e$ and tangent-space power $P_t = \dot e \dot f$ of
    one port (Definitions RealPower, ReacPower, PowerTangent). These are the
    rates $\dot z = (P, \dot Q, P_t)$ of the port's interaction variable."""

    P: RealScalar
    Qdot: RealScalar
    Pt: RealScalar

    def as_array(self) -> jnp.ndarray:
        return jnp.stack([self.P, self.Qdot, self.Pt])

    def __neg__(self):
        return PortPower(-self.P, -self.Qdot, -self.Pt)


def port_power(port, x, xdot, xddot, value, value_dot) -> PortPower:
    """Port quantities of a port map `port(x, xdot, value) -> (e, f)`.

    Arrays of efforts and flows (several capacitors) are summed.
    """
    (e, f), (e_dot, f_dot) = jax.jvp(port, (x, xdot, value), (xdot, xddot, value_dot))
    return PortPower(
        P=_total(e * f), Qdot=_total(e * f_dot - f * e_dot), Pt=_total(e_dot * f_dot)
    )


class EnergyState(eqx.Module):
    r"""A component's energy-space quantities at one instant.

    - `E`: stored energy $\tfrac12 x^\top H x$ [J].
    - `p`: its rate $\dot E$ [W].
    - `Et`: tangent-space energy $\tfrac12 \dot x^\top H \dot x$ [J/s²].
    - `D`, `Dt`: dissipation $\tfrac12 x^\top B x$ and $\tfrac12 \dot x^\top B \dot x$.
    - `tau`, `tau_t`: time constants $E/D$, $E_t/D_t$ (`inf` where $D = 0$).
    - `Qdot_C`: reactive-power rate into the capacitors, $\sum e^C \dot f^C - f^C \dot e^C$.
    - `control`, `port`, `exogenous`: `PortPower` of the $u$, $r$ and $m$ ports
      (into $\Sigma_1$).
    - `xdot`, `xddot`: $\dot x$, $\ddot x$ along the dynamics.
    """

    E: RealScalar
    p: RealScalar
    Et: RealScalar
    D: RealScalar
    Dt: RealScalar
    tau: RealScalar
    tau_t: RealScalar
    Qdot_C: RealScalar
    control: PortPower
    port: PortPower
    exogenous: PortPower
    xdot: State
    xddot: State


def stored_energy(plant, x: State) -> RealScalar:
    """$E(x) = \\tfrac12 x^\\top H(x) x$."""
    return 0.5 * quadratic_form(x, plant.inertia(x), x)


def _safe_ratio(num, den):
    safe = jnp.where(den == 0, 1.0, den)
    return jnp.where(den == 0, jnp.inf, num / safe)


def lift(
    plant,
    x: State,
    u: Scalar,
    r: Scalar,
    m: Scalar,
    u_dot: Scalar,
    r_dot: Scalar,
    m_dot: Scalar,
) -> EnergyState:
    r"""Lift the physical state and inputs of `plant` to energy space.

    **Arguments:**

    - `plant`: an `AbstractPlant`.
    - `x`: its state.
    - `u`, `r`, `m`: control, port (load power) and exogenous inputs.
    - `u_dot`, `r_dot`, `m_dot`: their time derivatives.

    **Returns:** an `EnergyState`.
    """
    x = jnp.asarray(x, dtype=float)
    u, r, m, u_dot, r_dot, m_dot = (
        jnp.asarray(v, dtype=float) for v in (u, r, m, u_dot, r_dot, m_dot)
    )
    xdot, xddot = jax.jvp(
        plant.vector_field, (x, u, r, m), (plant.vector_field(x, u, r, m), u_dot, r_dot, m_dot)
    )
    H = plant.inertia(x)
    B = plant.dissipation(x)
    E = 0.5 * quadratic_form(x, H, x)
    _, p = jax.jvp(lambda y: stored_energy(plant, y), (x,), (xdot,))
    Et = 0.5 * quadratic_form(xdot, H, xdot)
    D = 0.5 * quadratic_form(x, B, x)
    Dt = 0.5 * quadratic_form(xdot, B, xdot)
    qc = port_power(lambda y, yd, _: plant.capacitor_ports(y, yd), x, xdot, xddot, 0.0, 0.0)
    return EnergyState(
        E=E,
        p=p,
        Et=Et,
        D=D,
        Dt=Dt,
        tau=_safe_ratio(E, D),
        tau_t=_safe_ratio(Et, Dt),
        Qdot_C=qc.Qdot,
        control=port_power(plant.control_port, x, xdot, xddot, u, u_dot),
        port=port_power(plant.load_port, x, xdot, xddot, r, r_dot),
        exogenous=port_power(plant.exogenous_port, x, xdot, xddot, m, m_dot),
        xdot=xdot,
        xddot=xddot,
    )


def energy_rates(plant, x, u, r, m, u_dot, r_dot, m_dot):
    r"""The true rates $(\dot E, \ddot E, \dot E_t)$ along the physical dynamics,
    by AD of $E$, $p$ and $E_t$ as functions of $(x, u, r, m)$. The energy model
    (esp1–esp3) must reproduce these."""
    x = jnp.asarray(x, dtype=float)
    args = tuple(jnp.asarray(v, dtype=float) for v in (x, u, r, m))
    tangents = (plant.vector_field(*args),) + tuple(
        jnp.asarray(v, dtype=float) for v in (u_dot, r_dot, m_dot)
    )

    def quantities(x, u, r, m):
        xdot = plant.vector_field(x, u, r, m)
        E = stored_energy(plant, x)
        _, p = jax.jvp(lambda y: stored_energy(plant, y), (x,), (xdot,))
        Et = 0.5 * quadratic_form(xdot, plant.inertia(x), xdot)
        return E, p, Et

    _, (E_dot, p_dot, Et_dot) = jax.jvp(quantities, args, tangents)
    return E_dot, p_dot, Et_dot
