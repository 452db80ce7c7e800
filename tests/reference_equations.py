"""Hand-written closed-loop equations of the paper's experiments, for SciPy.

Independent of energyjax: every derivative below is derived by hand.
"""

import numpy as np
from scipy.integrate import solve_ivp

R, L, C = 0.1, 1.12e-3, 6.8e-3
J, D, TT, KT = 10.0, 0.01, 0.5, 1000.0


def sig(k, t, ts):
    s = 1 / (1 + np.exp(-k * (t - ts)))
    return s, k * s * (1 - s), k**2 * s * (1 - s) * (1 - 2 * s)


def load_constant(P0):
    return lambda t: (P0, 0.0, 0.0)


def load_timevarying(t):
    s1, d1, dd1 = sig(4.0, t, 2.0)
    s2, d2, dd2 = sig(4.0, t, 6.0)
    w = 2 * np.pi * 0.25
    P = 1000 + 400 * s1 - 600 * s2 + 100 * np.sin(w * t)
    Pd = 400 * d1 - 600 * d2 + 100 * w * np.cos(w * t)
    Pdd = 400 * dd1 - 600 * dd2 - 100 * w**2 * np.sin(w * t)
    return P, Pd, Pdd


def load_generator(t):
    s, d, dd = sig(5.0, t, 5.0)
    return 1000 + 1000 * s, 1000 * d, 1000 * dd


# -- RLC ---------------------------------------------------------------------
def rlc_energy_terms(t, i, v, u, load, V=80.0):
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


def rlc_rates(i, di, dv, u, uz):
    """(di, dv, du) with the paper's map back du/dt = (u di - u_z)/i."""
    return [di, dv, (u * di - uz) / i]


def rlc_fblc(load, K1=10.0, K2=10.0):
    def f(t, y):
        i, v, u = y
        di, dv, e, de, base = rlc_energy_terms(t, i, v, u, load)
        return rlc_rates(i, di, dv, u, base + K1 * e + K2 * de)

    return f


def rlc_smc(load, s, M0=5.4, M1=2.9):
    def f(t, y):
        i, v, u = y
        di, dv, e, de, base = rlc_energy_terms(t, i, v, u, load)
        return rlc_rates(i, di, dv, u, base + M1 * de + M0 * s)

    def sigma(t, y):
        _, _, e, de, _ = rlc_energy_terms(t, *y, load)
        return de + M1 * e

    return f, sigma


def rlc_prop(load, Ki=5.0, Kv=0.5, V=80.0):
    def f(t, y):
        i, v = y
        P = load(t)[0]
        u = V + R * P / V - Ki * (i - P / V) - Kv * (v - V)
        return [(-R * i - v + u) / L, (i - P / v) / C]

    return f


def rlc_bm(load, N1=8.0, N2=1.0, N3=2.0, Pi=3000.0, V=80.0):
    def f(t, y):
        i, v = y
        P = load(t)[0]
        dv = (i - P / v) / C
        u = V + R * i - L * (Pi / v**2 + N3) * dv - (N1 * (v - V) + N2 * dv)
        return [(-R * i - v + u) / L, dv]

    return f


# -- generator ---------------------------------------------------------------
def gen_terms(t, w, pm, load, V=377.0):
    P, Pd, _ = load(t)
    dw = (-D * w + pm / w - P / w) / J
    E = 0.5 * J * w**2
    p = J * w * dw
    Et = 0.5 * J * dw**2
    Q2 = 2 * P * dw / w - Pd
    return dw, E - 0.5 * J * V**2, p, 4 * Et + Q2


def gen_rates(w, pm, dw, uz):
    """(dw, dPm) with the paper's valve law a = (T_t(2 dw Pm/w - u_z) + Pm)/K_t."""
    a = (TT * (2 * dw * pm / w - uz) + pm) / KT
    return [dw, (-pm + KT * a) / TT]


def gen_fblc(load, K1=10.0, K2=10.0):
    def f(t, y):
        w, pm = y
        dw, e, de, base = gen_terms(t, w, pm, load)
        return gen_rates(w, pm, dw, base + K1 * e + K2 * de)

    return f


def gen_smc(load, s, M0=10.0, M1=1.0):
    def f(t, y):
        w, pm = y
        dw, e, de, base = gen_terms(t, w, pm, load)
        return gen_rates(w, pm, dw, base + M1 * de + M0 * s)

    def sigma(t, y):
        _, e, de, _ = gen_terms(t, *y, load)
        return de + M1 * e

    return f, sigma


def gen_droop(load, r=0.2, Tg=0.2, V=377.0):
    def f(t, y):
        w, pm, a = y
        P = load(t)[0]
        dw = (-D * w + pm / w - P / w) / J
        return [dw, (-pm + KT * a) / TT, -a / Tg - (w - V) / (r * Tg)]

    return f


def solve(f, y0, ts, method="Radau"):
    sol = solve_ivp(f, (ts[0], ts[-1]), y0, method=method, t_eval=ts, rtol=1e-11, atol=1e-11)
    assert sol.success, sol.message
    return sol.y.T


def solve_smc(f_of_s, sigma, y0, ts):
    """Exact-sign SMC: reaching with the sign frozen, event sigma = 0, then s = 0."""
    s0 = np.sign(sigma(ts[0], y0))
    f1, _ = f_of_s(s0)
    event = lambda t, y: sigma(t, y)  # noqa: E731
    event.terminal = True
    sol1 = solve_ivp(f1, (ts[0], ts[-1]), y0, method="Radau", events=event, dense_output=True, rtol=1e-11, atol=1e-11)
    assert sol1.success, sol1.message
    if not sol1.t_events[0].size:
        return sol1.sol(ts).T, np.nan
    tr = sol1.t_events[0][0]
    f2, _ = f_of_s(0.0)
    sol2 = solve_ivp(f2, (tr, ts[-1]), sol1.y_events[0][0], method="Radau", dense_output=True, rtol=1e-11, atol=1e-11)
    out = np.where((ts < tr)[:, None], sol1.sol(np.minimum(ts, tr)).T, sol2.sol(np.maximum(ts, tr)).T)
    return out, tr
