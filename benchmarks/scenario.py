r"""The benchmark scenario of issue 3: the RLC of section 6.1 under FBLC.

Load family $P(t) = P_0 + a_1 \sigma(10(t - t_1)) + a_2 \sigma(10(t - t_2)) + A \sin(\pi t)$,
$P_0 \sim U(700, 1300)$ W, $a_{1,2} \sim U(-300, 300)$ W, $t_1 \sim U(1, 4)$ s,
$t_2 \sim U(5, 8)$ s, $A \sim U(0, 100)$ W; initial state $(P_0/79, 79, 79)$;
$K_1 = K_2 = 10$; horizon 10 s, 201 saved points; rtol 1e-6, atol 1e-8.

`closed_loop` is written by hand (every derivative derived on paper) for the
peers: the energy terms (`rlc_energy_terms`, the hand derivation that
`tests/reference_equations.py` also holds) and the load over an `ops` namespace, so
SciPy (numpy) and CasADi (SX) integrate the same equations
(`tests/test_benchmark_scenario.py` checks them against energyjax's loop).
"""

import jax.numpy as jnp
import numpy as np

import energyjax as ej

R, L, C, V_REF = 0.1, 1.12e-3, 6.8e-3, 80.0  # the RLC of section 6.1: ohm, H, F; V
K1, K2 = 10.0, 10.0
T1, N_SAVE = 10.0, 201
RTOL, ATOL = 1e-6, 1e-8
PARAMS = ("P0", "a1", "a2", "t1", "t2", "A")


def profiles(n, seed=0):
    """`n` load profiles; the first `m` of `profiles(n)` are `profiles(m)`."""
    rng = np.random.default_rng(seed)
    lo = np.array([700.0, -300.0, -300.0, 1.0, 5.0, 0.0])
    hi = np.array([1300.0, 300.0, 300.0, 4.0, 8.0, 100.0])
    return lo + (hi - lo) * rng.random((n, len(PARAMS)))


def initial_state(prof):
    """`(i1, v1, u1)`: (P0/79 A, 79 V, 79 V)."""
    prof = np.atleast_2d(prof)
    return np.stack([prof[:, 0] / 79.0, np.full(len(prof), 79.0), np.full(len(prof), 79.0)], 1)


def load(prof):
    """The energyjax load of one profile (or a batch: leading axis on every leaf)."""
    P0, a1, a2, t1, t2, A = (prof[..., k] for k in range(6))
    return (
        ej.ConstantLoad(P0)
        + ej.SigmoidStep(a1, t1, 10.0)
        + ej.SigmoidStep(a2, t2, 10.0)
        + ej.Sinusoid(A, 0.5, 0.0)
    )


def simulate(prof, stepsize_controller, solver=None, quadratures=True):
    """energyjax's solve of one profile: the RLC under FBLC from `initial_state`, 201
    saves, interaction variables off (and with `quadratures=False` the cost integrals);
    `solver` defaults to `simulate`'s."""
    return ej.simulate(
        ej.InverterRLC(R, L, C), load(prof), ej.FeedbackLinearization(K1, K2),
        jnp.stack([prof[0] / 79.0, 79.0]), T1, y_ref=V_REF, u0=79.0, n_save=N_SAVE,
        interactions=False, quadratures=quadratures, stepsize_controller=stepsize_controller,
        solver=solver)


def simulate_pooled(profs, stepsize_controller, solver=None, lanes=64, devices=None,
                    quadratures=True):
    """`simulate` over a batch of profiles (leading axis) with `batching=ej.Pooled(lanes,
    devices)`: lanes refilled as profiles end."""
    profs = jnp.asarray(profs)
    x0 = jnp.stack([profs[:, 0] / 79.0, jnp.full(profs.shape[0], 79.0)], 1)
    return ej.simulate(
        ej.InverterRLC(R, L, C), load(profs), ej.FeedbackLinearization(K1, K2), x0, T1,
        y_ref=V_REF, u0=79.0, n_save=N_SAVE, interactions=False, quadratures=quadratures,
        stepsize_controller=stepsize_controller, solver=solver,
        batching=ej.Pooled(lanes, devices))


def load_by_hand(t, prof, ops):
    """$(P, \\dot P, \\ddot P)$."""
    P0, a1, a2, t1, t2, A = prof
    s1 = 1 / (1 + ops.exp(-10 * (t - t1)))
    s2 = 1 / (1 + ops.exp(-10 * (t - t2)))
    d1, d2 = 10 * s1 * (1 - s1), 10 * s2 * (1 - s2)
    dd1, dd2 = 10 * d1 * (1 - 2 * s1), 10 * d2 * (1 - 2 * s2)
    w = np.pi
    P = P0 + a1 * s1 + a2 * s2 + A * ops.sin(w * t)
    Pd = a1 * d1 + a2 * d2 + A * w * ops.cos(w * t)
    Pdd = a1 * dd1 + a2 * dd2 - A * w**2 * ops.sin(w * t)
    return P, Pd, Pdd


def rlc_energy_terms(t, i, v, u, load, V=V_REF):
    r"""`(di1, dv1, e, de, base)` by hand: the RLC's rates, the energy error
    $e = E - E^{ref}$, its rate $\dot e = p - p^{ref}$ and the terms of the FBLC input
    that are not feedback ($u_z = \mathrm{base} + K_1 e + K_2 \dot e$). `load(t)` gives
    $(P, \dot P, \ddot P)$; arithmetic only, so numpy and CasADi both evaluate it."""
    P, Pd, Pdd = load(t)
    di = (-R * i - v + u) / L
    dv = (i - P / v) / C
    E = 0.5 * L * i**2 + 0.5 * C * v**2
    p = -R * i**2 + u * i - P
    Et = 0.5 * L * di**2 + 0.5 * C * dv**2
    vdd = (di - Pd / v + P * dv / v**2) / C
    QC = C * v * vdd - C * dv**2
    Q2 = Pd - 2 * P * dv / v
    Eref = 0.5 * L * (P / V) ** 2 + 0.5 * C * V**2
    pref = L * P * Pd / V**2
    pdref = L * (Pd**2 + P * Pdd) / V**2
    return di, dv, E - Eref, p - pref, 4 * Et + 2 * QC + Q2 - pdref


def closed_loop(t, state, prof, gains, ops):
    r"""Rates of (i1, v1, u1) under FBLC, and the tracking-cost integrand.

    The energy terms are `rlc_energy_terms`, the map back the paper's
    $\dot u_1 = (u_1 \dot i_1 - u_z)/i_1$; the load is written over `ops`.
    """
    i, v, u = state
    k1, k2 = gains
    load = lambda s: load_by_hand(s, prof, ops)  # noqa: E731
    di, dv, e, de, base = rlc_energy_terms(t, i, v, u, load)
    uz = base + k1 * e + k2 * de
    return (di, dv, (u * di - uz) / i), (v - V_REF) ** 2
