r"""Stability read off the network's model: its linearisation at an operating point,
the modes and the node each lives on, and the transient amplification that the
eigenvalues hide on a non-normal loop.

The linearised network $\delta\dot z = A\,\delta z$ (every state but the passive cost
integrals, by forward-mode AD of `Network.vector_field`) can be stable with every
eigenvalue well in the left half-plane and still amplify a disturbance by orders of
magnitude before it decays: where $A$ is far from normal (its eigenvectors nearly
parallel) $\|e^{At}\|$ rises far above 1 first. What a power engineer reads off is the
node voltages, so the amplification is taken on them: the peak over time of
$\|C e^{At} B\|_2$, $C$ the node voltages' rows of the linearisation and $B$ the
smallest state change that moves each node's voltage by 1 V: the largest voltage
deviation (2-norm over the nodes) that a unit voltage disturbance (2-norm) at the
operating point can grow to.
"""

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg
from jax.flatten_util import ravel_pytree

from .._closed_loop import _PASSIVE


@dataclasses.dataclass(frozen=True)
class NetworkModes:
    """What `network_modes` returns (NumPy values, one operating point).

    - `eigenvalues` [1/s] and, for each, `nodes`: the node whose voltage the mode moves
      most (`None` for a mode that moves no node's voltage, a controller's own state);
    - `slowest`, `slowest_node`: the eigenvalue of largest real part and its node;
    - `least_damped`, `least_damped_node`, `damping`: the eigenvalue of smallest damping
      ratio −Re λ/|λ| and that ratio (1 for a real mode);
    - `transient_peak` [V/V], `peak_time` [s], `peak_node`: the peak over time of the
      node voltages' response to a unit voltage disturbance (see the module docs), when
      it happens, and the node where the worst such response is largest (an unstable
      network: `inf`, NaN, and the growing mode's node); `worst_disturbance`: the node
      voltage disturbance (unit 2-norm, in `nodes` order) that grows to that peak;
    - `eigenvector_condition`: the condition number of the eigenvector matrix (1 for a
      normal A; large where the modes are nearly parallel and transients can grow);
    - `stable`: every eigenvalue's real part below zero;
    - `state_names`: the rows of the linearisation, `(entry, index...)`;
    - `held_states`: the states the linearised loop neither moves nor reads (their row
      and column of the linearisation exactly zero, and no node voltage made of them: an
      `IntegralAction`'s integral that holds while its source's `Handover` fallback
      steers). A disturbance of one stays
      as it is and reaches nothing, so it is neither a mode that decays nor one that
      grows: left out of `eigenvalues` and of `stable` (it would be an eigenvalue 0,
      and `stable` False for a network whose voltages all return)."""

    eigenvalues: np.ndarray
    nodes: tuple
    slowest: complex
    slowest_node: str | None
    least_damped: complex
    least_damped_node: str | None
    damping: float
    transient_peak: float
    peak_time: float
    peak_node: str
    worst_disturbance: np.ndarray
    eigenvector_condition: float
    stable: bool
    state_names: tuple
    held_states: tuple = ()

    def by_node(self) -> dict:
        """The slowest mode living on each node (`None` where none does)."""
        out = {}
        for lam, node in zip(self.eigenvalues, self.nodes):
            if node is not None and (node not in out or lam.real > out[node].real):
                out[node] = lam
        return out


@eqx.filter_jit
def _linearisation(network, t, y, rates):
    """`(A, C)`: the Jacobian of the network's vector field in its non-passive states and
    the node voltages' rows, at `(t, y)`. Compiled once per network structure (its gains
    and loads are traced), so a sweep over gains or operating points compiles once."""
    dyn = {k: v for k, v in y.items() if k not in _PASSIVE}
    z0, unravel = ravel_pytree(dyn)

    def field(z):
        out = network.vector_field(t, dict(y, **unravel(z)), rates=rates)
        return ravel_pytree({k: out[k] for k in dyn})[0]

    def volts(z):
        return network.voltages(dict(y, **unravel(z)))

    return jax.jacfwd(field)(z0), jax.jacfwd(volts)(z0)


def network_modes(network, y=None, t=0.0, *, rates=True, horizon=None,
                  n_times=240) -> NetworkModes:
    """The linearised `network` at the state `y` (default `network.initial_state(t)`,
    its steady state) and time `t`, its controllers receiving the draw and, with `rates`
    (default), its rates (`rates=False`: as under `Ideal(rates=False)`): its modes, the node each lives on, and the transient
    amplification of the node voltages (see `NetworkModes`; module docs). `horizon` [s]:
    the times over which the peak is sought: 0 and `n_times` log-spaced from 1 µs
    (default: 5 time constants of the slowest stable mode, at most 1 000 s). Concrete
    values only (an analysis, not traced)."""
    y = network.initial_state(t) if y is None else network.check_state(y, name="y")
    dyn = {k: v for k, v in y.items() if k not in _PASSIVE}
    A, C = (np.asarray(m) for m in _linearisation(network, jnp.asarray(t, float), y, rates))
    if not (np.all(np.isfinite(A)) and np.all(np.isfinite(C))):
        raise ValueError("network_modes: the linearisation is not finite at this state (a "
                         "map back at its singularity, a node at zero voltage?)")
    names = tuple((k,) + idx for k in sorted(dyn) for idx in np.ndindex(np.shape(dyn[k])))
    # a state with its row and column exactly zero, and no node's voltage reading it, is
    # decoupled from the loop: left out
    held = np.all(A == 0, axis=1) & np.all(A == 0, axis=0) & np.all(C == 0, axis=0)
    keep = ~held
    A, C = A[np.ix_(keep, keep)], C[:, keep]
    ev, V = np.linalg.eig(A)
    cv = np.abs(C @ V)  # each mode's reach into each node's voltage
    scale = np.linalg.norm(V, axis=0) * np.linalg.norm(C, 2)
    nodes = tuple(network.nodes[int(np.argmax(cv[:, j]))]
                  if cv[:, j].max() > 1e-9 * scale[j] else None for j in range(len(ev)))
    slow = int(np.argmax(ev.real))
    mag = np.abs(ev)
    damping = np.where(mag > 0, -ev.real / np.where(mag > 0, mag, 1.0), 1.0)
    weak = int(np.argmin(damping))
    stable = bool(np.all(ev.real < 0))
    if stable:
        B = np.linalg.pinv(C)  # the least state change per volt at each node
        if horizon is None:
            horizon = min(5.0 / -ev.real.max(), 1e3)
        times = np.concatenate([[0.0], np.geomspace(1e-6, max(float(horizon), 2e-6),
                                                    int(n_times))])
        responses = [C @ scipy.linalg.expm(A * s) @ B for s in times]
        gains = [np.linalg.norm(m, 2) for m in responses]
        k = int(np.argmax(gains))
        u, _, vt = np.linalg.svd(responses[k])
        peak, when, where = float(gains[k]), float(times[k]), network.nodes[
            int(np.argmax(np.abs(u[:, 0])))]
        worst = vt[0] * np.sign(vt[0][np.argmax(np.abs(vt[0]))])
    else:  # a growing mode: no peak
        peak, when, where = float("inf"), float("nan"), nodes[slow]
        worst = np.full(len(network.nodes), np.nan)
    return NetworkModes(
        eigenvalues=ev, nodes=nodes, slowest=complex(ev[slow]), slowest_node=nodes[slow],
        least_damped=complex(ev[weak]), least_damped_node=nodes[weak],
        damping=float(damping[weak]), transient_peak=peak, peak_time=when, peak_node=where,
        worst_disturbance=worst,
        eigenvector_condition=float(np.linalg.cond(V)), stable=stable,
        state_names=tuple(n for n, k in zip(names, keep) if k),
        held_states=tuple(n for n, h in zip(names, held) if h))
