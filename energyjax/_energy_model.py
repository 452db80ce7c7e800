r"""The third-order energy-space model, eqs. (esp1–esp3) and (energy_dynamics)."""

import jax.numpy as jnp

from ._energy import EnergyState


def energy_matrices(state: EnergyState):
    r"""$A_z$, $B_t$ and $B_z$ of eq. (energy_dynamics) at this instant.

    $A_z = \begin{bmatrix} -1/\tau & 0 & 0 \\ 0 & 0 & 4 \\ 0 & 0 & -1/\tau_t \end{bmatrix}$,
    $B_t = (0, 2, 0)^\top$ and $B_z = \mathrm{diag}(1, -1, 1)$ acting on
    $\dot z = (P, \dot Q, P_t)$. The paper writes "$B_{t} = 2$, $B_{z} = 1$"; the
    row placement and the minus sign on $\dot Q$ are what eqs. (esp1–esp3) say.
    $1/\tau = D/E$ is used so that a lossless component ($D = 0$) is finite.
    """
    inv_tau = jnp.where(state.E == 0, 0.0, state.D / jnp.where(state.E == 0, 1.0, state.E))
    inv_tau_t = jnp.where(
        state.Et == 0, 0.0, state.Dt / jnp.where(state.Et == 0, 1.0, state.Et)
    )
    zero = jnp.zeros_like(inv_tau)
    A = jnp.array(
        [[-inv_tau, zero, zero], [zero, zero, 4.0 + zero], [zero, zero, -inv_tau_t]]
    )
    B_t = jnp.array([0.0, 2.0, 0.0])
    B_z = jnp.diag(jnp.array([1.0, -1.0, 1.0]))
    return A, B_t, B_z


def energy_model(state: EnergyState) -> jnp.ndarray:
    r"""Right-hand side $\dot x_z = A_z x_z + B_t \dot Q_C + B_z(\dot z^r + \dot z^u + \dot z^m)$
    with $x_z = (E, p, E_t)$, i.e. eqs. (esp1), (esp2), (esp3):

    $\dot E = -E/\tau + P^r + P^u + P^m$,
    $\dot p = 4E_t + 2\dot Q_C - \dot Q^r - \dot Q^u - \dot Q^m$,
    $\dot E_t = -E_t/\tau_t + P_t^r + P_t^u + P_t^m$.
    """
    A, B_t, B_z = energy_matrices(state)
    xz = jnp.stack([state.E, state.p, state.Et])
    zdot = state.port.as_array() + state.control.as_array() + state.exogenous.as_array()
    return A @ xz + B_t * state.Qdot_C + B_z @ zdot
