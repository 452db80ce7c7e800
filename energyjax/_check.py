r"""`check_plant`: the energy identities a new component must satisfy, checked at
random states and inputs (what a component author runs before trusting a controller).

Every identity is evaluated by the library's own lifting (`lift`, `energy_rates`,
`energy_model`), so a plant that passes here is one the energy-space controllers
are correct for.
"""

import dataclasses
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._energy import energy_rates, lift, port_power, stored_energy
from ._energy_model import energy_model
from ._loads import AbstractLoad, ConstantLoad, Sinusoid
from ._plants import AbstractPlant

PASS, FAIL, SKIPPED = "pass", "FAIL", "skipped"

_PORTS = (
    # (row suffix, port method, input vector method, input name)
    ("control", "control_port", "g_u", "u"),
    ("load", "load_port", "g_r", "r"),
    ("exogenous", "exogenous_port", "g_m", "m"),
)

_HINTS = {
    "esp1": (
        "eq. (esp1) Edot = -D + P^r + P^u + P^m does not hold: D = x^T B x / 2 must be "
        "the power dissipated, and each input must enter through its port with "
        "P = e f the power it injects (see the port_sign rows)"
    ),
    "esp2": (
        "eq. (esp2) pdot = 4 E_t + 2 Qdot_C - Qdot^r - Qdot^u - Qdot^m does not hold: "
        "capacitor_ports must list every internal port whose reactive power enters "
        "(esp2): each capacitor (e = v, f = C vdot) and each internal coupling; an "
        "internal coupling such as a back-EMF/gyrator must be declared as a port in "
        "capacitor_ports that closes the identity (DC motor: e = k omega, f = i)"
    ),
    "esp3": (
        "eq. (esp3) Etdot = -D_t + P_t^r + P_t^u + P_t^m does not hold: check "
        "B(x) and that each port's (e, f) are the right functions of (x, xdot, input)"
    ),
    "tellegen": (
        "Tellegen across the port: the load port's (e_1, f_1) must be the load's side "
        "negated. With port_shared = 'effort', e_1 = port_variable(x) and "
        "f_1 = -r/e_1; with 'flow', f_1 = port_variable(x) and e_1 = -r/f_1"
    ),
    "port_sign": (
        "P = e f of the {port} port must be the power its input {input} injects into "
        "the stored energy, grad E . g^{input}(x) {input} (the power *into* the "
        "component): the sign of e or f is flipped, or {g} does not match the port"
    ),
    "drift_power": (
        "the drift's power grad E . f(x) must be -D (D = x^T B x / 2) plus what the "
        "ports carry at zero input (e.g. a turbine power held in a state): check "
        "dissipation(x) and the ports' (e, f) at zero input"
    ),
    "rest_point": (
        "vector_field(equilibrium(y, P), steady_input(y, P), P, 0) must vanish: "
        "equilibrium and steady_input do not describe the same rest point"
    ),
    "output_at_rest": "output(equilibrium(y, P)) must equal y",
    "energy_reference": (
        "energy_reference(y, P) must equal stored_energy(equilibrium(y, P)), the energy "
        "of the rest point the controllers regulate to"
    ),
    "map_back": (
        "energy_to_input must return the input u (and the map's rate c_dot) at which "
        "the control port's Qdot^u equals the requested u_z, the first output of "
        "evaluate(u) (for a map that integrates u: u_dot = (u fdot^u - u_z)/f^u)"
    ),
    "state_names": "the state's shape and every vector-field piece must match state_names",
    "n_map_states": (
        "energy_map_init and energy_to_input's c_dot must have shape (n_map_states,)"
    ),
    "capacitor_ports": "capacitor_ports must return two 1-d arrays (e^C, f^C) of one shape",
    "port_shared": "port_shared must be 'effort' (a voltage) or 'flow' (a speed)",
}


@dataclasses.dataclass(frozen=True)
class IdentityCheck:
    """One row of a `PlantCheck`.

    - `name`: the identity (`"esp2"`, `"port_sign[load]"`, ...).
    - `residual`: the largest relative residual over the samples (`nan` for a
      structural check or one that could not be evaluated).
    - `rtol`: the tolerance it was held to.
    - `status`: `"pass"`, `"FAIL"` or `"skipped"`.
    - `detail`: what was found (the failing sample, the shapes, the error).
    - `hint`: what the identity demands of the plant.
    """

    name: str
    residual: float
    rtol: float
    status: str
    detail: str = ""
    hint: str = ""

    @property
    def passed(self) -> bool:
        return self.status != FAIL


@dataclasses.dataclass(frozen=True)
class PlantCheck:
    """The report of `check_plant`: one `IdentityCheck` per identity.

    `report.ok` says whether everything passed, `report["esp2"]` gives one row,
    `report.failures` the failing rows, `str(report)` a table with a hint for each
    failure, and `report.raise_if_failed()` raises `ValueError` listing them.
    """

    plant: str
    n_samples: int
    rows: tuple[IdentityCheck, ...]

    @property
    def ok(self) -> bool:
        return all(row.passed for row in self.rows)

    @property
    def failures(self) -> tuple[IdentityCheck, ...]:
        return tuple(row for row in self.rows if not row.passed)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(row.name for row in self.rows)

    def __getitem__(self, name: str) -> IdentityCheck:
        for row in self.rows:
            if row.name == name:
                return row
        raise KeyError(f"no check named {name!r}; the checks are {self.names}")

    def table(self) -> str:
        width = max(len(n) for n in self.names)
        lines = [f"  {'identity':<{width}}  {'max rel. residual':>17}  {'rtol':>7}  status"]
        for row in self.rows:
            structural = math.isnan(row.rtol)
            res = "-" if structural or row.status == SKIPPED else f"{row.residual:.2e}"
            tol = "-" if structural else f"{row.rtol:.0e}"
            lines.append(f"  {row.name:<{width}}  {res:>17}  {tol:>7}  {row.status}")
        return "\n".join(lines)

    def failure_summary(self) -> str:
        lines = []
        for row in self.failures:
            res = (
                "" if math.isnan(row.residual)
                else f" (max rel. residual {row.residual:.3g} > rtol {row.rtol:.0e})"
            )
            lines.append(f"- {row.name}{res}: {row.detail}")
            lines.append(f"  hint: {row.hint}")
        return "\n".join(lines)

    def __str__(self) -> str:
        n_fail = len(self.failures)
        verdict = f"{n_fail} of {len(self.rows)} checks fail" if n_fail else "all pass"
        head = f"check_plant({self.plant}, {self.n_samples} samples): {verdict}"
        text = head + "\n" + self.table()
        if n_fail:
            text += "\nFailures:\n" + self.failure_summary()
        return text

    def raise_if_failed(self) -> None:
        """Raise `ValueError` naming each failing identity, its residual and a hint."""
        if not self.ok:
            raise ValueError(
                f"check_plant({self.plant}) failed:\n{self.failure_summary()}"
            )


# -- the residuals, per sample ---------------------------------------------------


def _rel(residual, *terms):
    """|residual| relative to the largest term of the identity (where every term
    vanishes, so does the residual)."""
    scale = jnp.max(jnp.abs(jnp.stack([jnp.asarray(t) for t in terms])), axis=0)
    return jnp.abs(residual) / jnp.where(scale == 0, 1.0, scale)


def _energy_group(plant, s, varying):
    st = lift(plant, s["x"], s["u"], s["r"], s["m"], s["u_dot"], s["r_dot"], s["m_dot"])
    truth = jnp.stack(energy_rates(plant, s["x"], s["u"], s["r"], s["m"],
                                   s["u_dot"], s["r_dot"], s["m_dot"]))
    model = energy_model(st)
    ports = (st.port, st.control, st.exogenous)
    return {
        "esp1": _rel(model[0] - truth[0], truth[0], st.D, *(q.P for q in ports)),
        "esp2": _rel(model[1] - truth[1], truth[1], 4 * st.Et, 2 * st.Qdot_C,
                     *(q.Qdot for q in ports)),
        "esp3": _rel(model[2] - truth[2], truth[2], st.Dt, *(q.Pt for q in ports)),
    }


def _rates(plant, x, u, r, m, u_dot, r_dot, m_dot):
    r"""$(x, \dot x, \ddot x)$ along the dynamics, as `lift` takes them."""
    args = (x, u, r, m)
    xdot = plant.vector_field(*args)
    return x, xdot, jax.jvp(plant.vector_field, args, (xdot, u_dot, r_dot, m_dot))[1]


def _tellegen_group(plant, s, varying):
    out = {}
    constant = ConstantLoad(s["r"])
    for name, load in (("constant", constant), ("varying", varying)):
        t = s["t"]
        P, P_dot, _ = load.derivatives(t)
        x, xdot, xddot = _rates(
            plant, s["x"], s["u"], P, s["m"], s["u_dot"], P_dot, s["m_dot"]
        )
        own = port_power(plant.load_port, x, xdot, xddot, P, P_dot).as_array()
        v, v_dot = jax.jvp(plant.port_variable, (x,), (xdot,))
        msg = load.port_power(t, v, v_dot, plant.port_shared).as_array()
        out[f"tellegen[{name}]"] = _rel(own + msg, own, msg)  # (P, Qdot, Pt)
    return out


def _port_sign_group(plant, s, varying):
    x = s["x"]
    xdot = plant.vector_field(x, s["u"], s["r"], s["m"])

    def injected(g, value):
        return jax.jvp(lambda y: stored_energy(plant, y), (x,), (g(x) * value,))[1]

    def power(port, value):
        e, f = port(x, xdot, value)
        return jnp.sum(e * f)

    out, at_zero = {}, []
    for name, port, g, inp in _PORTS:
        port, g, value = getattr(plant, port), getattr(plant, g), s[inp]
        P0 = power(port, jnp.zeros_like(value))
        dP = power(port, value) - P0
        inj = injected(g, value)
        out[f"port_sign[{name}]"] = _rel(dP - inj, dP, inj)
        at_zero.append(P0)
    drift = injected(plant.drift, 1.0)
    D = 0.5 * x @ plant.dissipation(x) @ x
    out["drift_power"] = _rel(drift - (-D + sum(at_zero)), drift, D, *at_zero)
    return out


def _map_back_group(plant, s, varying):
    x, r, m = s["x"], s["r"], s["m"]
    c = plant.energy_map_init(x, s["u"])
    # a requested u_z of the order of the control port's Qdot^u and of 4 E_t
    _, xdot, xddot = _rates(plant, x, s["u"], r, m, s["u_dot"], s["r_dot"], s["m_dot"])
    qdot_u = port_power(plant.control_port, x, xdot, xddot, s["u"], s["u_dot"]).Qdot
    four_Et = 2 * xdot @ plant.inertia(x) @ xdot
    u_z = qdot_u + s["w"] * (jnp.abs(qdot_u) + jnp.abs(four_Et))

    def inverse(x, c):
        return plant.energy_to_input(x, c, lambda v: (u_z, plant.vector_field(x, v, r, m)))

    u, c_dot = inverse(x, c)
    xdot = plant.vector_field(x, u, r, m)
    # u_z is held fixed: a map whose Qdot^u depends on u_dot integrates u as a state.
    u_dot = jax.jvp(lambda x, c: inverse(x, c)[0], (x, c), (xdot, c_dot))[1]
    tangents = (xdot, u_dot, s["r_dot"], s["m_dot"])
    xddot = jax.jvp(plant.vector_field, (x, u, r, m), tangents)[1]
    (e, f), (e_dot, f_dot) = jax.jvp(plant.control_port, (x, xdot, u), (xdot, xddot, u_dot))
    qdot = e * f_dot - f * e_dot
    return {"map_back": _rel(qdot - u_z, u_z, e * f_dot, f * e_dot)}


def _rest_group(plant, s, varying):
    y, P = s["y"], s["r"]
    x = plant.equilibrium(y, P)
    u = plant.steady_input(y, P)
    terms = jnp.stack([plant.drift(x), plant.g_r(x) * P, plant.g_u(x) * u])
    E = stored_energy(plant, x)
    E_ref = plant.energy_reference(y, P)
    return {
        "rest_point": jnp.max(_rel(jnp.sum(terms, axis=0), *terms)),
        "output_at_rest": _rel(plant.output(x) - y, y, plant.output(x)),
        "energy_reference": _rel(E_ref - E, E_ref, E),
    }


_GROUPS = {
    "energy": (_energy_group, ("esp1", "esp2", "esp3")),
    "tellegen": (_tellegen_group, ("tellegen[constant]", "tellegen[varying]")),
    "port_sign": (
        _port_sign_group,
        tuple(f"port_sign[{p[0]}]" for p in _PORTS) + ("drift_power",),
    ),
    "rest": (_rest_group, ("rest_point", "output_at_rest", "energy_reference")),
    "map_back": (_map_back_group, ("map_back",)),
}


def _vmapped(plant, samples, varying, groups):
    def one(s):
        out = {}
        for g in groups:
            out.update(_GROUPS[g][0](plant, s, varying))
        return out

    return jax.vmap(one)(samples)


# A one-shot diagnostic: unoptimised code compiles in about half the time, and still
# runs in milliseconds.
_residuals = eqx.filter_jit(
    _vmapped, compiler_options={"xla_backend_optimization_level": 0}
)


def _error_text(err):
    text = str(err).strip().splitlines()
    text = text[0] if text else ""
    return f"could not be evaluated: {type(err).__name__}: {text[:300]}"


def _evaluate(plant, samples, varying, groups):
    """The residuals of `groups` (one compilation), and the error of each identity
    that cannot be evaluated (found by tracing each group alone)."""
    try:
        return _residuals(plant, samples, varying, groups), {}
    except Exception:  # noqa: BLE001  (reported per identity below)
        pass
    errors, good = {}, []
    for g in groups:
        try:
            eqx.filter_eval_shape(_vmapped, plant, samples, varying, (g,))
            good.append(g)
        except Exception as err:  # noqa: BLE001
            errors.update({row: _error_text(err) for row in _GROUPS[g][1]})
    if good:
        try:
            return _residuals(plant, samples, varying, tuple(good)), errors
        except Exception as err:  # noqa: BLE001  (raised at run time, e.g. eqx.error_if)
            errors.update({row: _error_text(err) for g in good for row in _GROUPS[g][1]})
    return {}, errors


# -- structure --------------------------------------------------------------------


def _shape_of(fn, *args):
    return jax.eval_shape(fn, *args).shape


def _structure(plant, x, u):
    """The structural rows: `(name, ok, detail)`."""
    rows = []
    n = len(plant.state_names)

    shared = getattr(plant, "port_shared", None)
    rows.append(("port_shared", shared in ("effort", "flow"), f"port_shared = {shared!r}"))

    problems = []
    try:
        plant.check_state(x, name="the sampled state")
        for name in ("drift", "g_u", "g_r", "g_m"):
            shape = _shape_of(getattr(plant, name), x)
            if shape != (n,):
                problems.append(f"{name}(x) has shape {shape}, expected ({n},)")
        for name in ("inertia", "dissipation"):
            shape = _shape_of(getattr(plant, name), x)
            if shape != (n, n):
                problems.append(f"{name}(x) has shape {shape}, expected ({n}, {n})")
        shape = _shape_of(plant.output, x)
        if shape != ():
            problems.append(f"output(x) has shape {shape}, expected ()")
    except Exception as err:  # noqa: BLE001  (reported, not raised)
        problems.append(f"{type(err).__name__}: {err}")
    rows.append((
        "state_names", not problems,
        "; ".join(problems) or f"{n} states {tuple(plant.state_names)}",
    ))

    k = plant.n_map_states
    try:
        c = plant.energy_map_init(x, u)
        shapes = [("energy_map_init", jnp.shape(c))]
        xdot = plant.vector_field(x, u, 0.0, 0.0)
        _, c_dot = jax.eval_shape(
            lambda x, c: plant.energy_to_input(x, c, lambda v: (jnp.zeros(()), xdot)), x, c
        )
        shapes.append(("energy_to_input's c_dot", c_dot.shape))
        bad = [f"{name} has shape {shape}" for name, shape in shapes if shape != (k,)]
        detail = f"n_map_states = {k}" + (" but " + ", ".join(bad) if bad else "")
        rows.append(("n_map_states", not bad, detail))
    except Exception as err:  # noqa: BLE001
        rows.append(("n_map_states", False, f"{type(err).__name__}: {err}"))

    try:
        e, f = jax.eval_shape(plant.capacitor_ports, x, plant.vector_field(x, u, 0.0, 0.0))
        ok = e.shape == f.shape and len(e.shape) == 1
        rows.append(("capacitor_ports", ok, f"e^C shape {e.shape}, f^C shape {f.shape}"))
    except Exception as err:  # noqa: BLE001
        rows.append(("capacitor_ports", False, f"{type(err).__name__}: {err}"))
    return rows


# -- sampling ---------------------------------------------------------------------


def _scale(v):
    """|v|, or 1 where v = 0 (a sensible spread for a quantity at zero)."""
    a = np.abs(np.asarray(v, dtype=float))
    return np.where(a > 0, a, 1.0)


def _samples(plant, y, load_power, states, x_eq, spread, seed, n):
    rng = np.random.default_rng(seed)
    if states is None:
        states = x_eq + spread * _scale(x_eq) * rng.standard_normal((n, x_eq.shape[0]))
    n = states.shape[0]
    u_ss = float(plant.steady_input(y, load_power))
    s_u, s_r = float(_scale(u_ss)), float(_scale(load_power))
    # m in the units that inject a power of the order of the load's at the first state
    x0 = jnp.asarray(states[0])
    try:
        gm = jax.jvp(lambda z: stored_energy(plant, z), (x0,), (plant.g_m(x0),))[1]
        gm_power = abs(float(gm))
    except Exception:  # noqa: BLE001  (a broken g_m is reported by the checks)
        gm_power = 0.0
    s_m = s_r / gm_power if np.isfinite(gm_power) and gm_power > 0 else 1.0
    N = lambda: rng.standard_normal(n)  # noqa: E731
    samples = {
        "x": states,
        "u": u_ss + spread * s_u * N(),
        "r": load_power + spread * s_r * N(),
        "m": spread * s_m * N(),
        "u_dot": s_u * N(),
        "r_dot": s_r * N(),
        "m_dot": s_m * N(),
        "t": rng.uniform(0.0, 1.0, n),
        "y": np.full(n, float(y)),
        "w": N(),
    }
    return {k: jnp.asarray(v, dtype=float) for k, v in samples.items()}, s_r


# -- the public check -------------------------------------------------------------


def check_plant(
    plant: AbstractPlant,
    y,
    load_power,
    *,
    states=None,
    n: int = 8,
    seed: int = 0,
    spread: float = 0.1,
    rtol: float = 1e-8,
    load: AbstractLoad | None = None,
    throw: bool = False,
) -> PlantCheck:
    r"""Check that a component satisfies the energy identities the library relies on.

    At `n` random states and inputs it compares, each with its largest relative
    residual (relative to the largest term of the identity):

    - `esp1`, `esp2`, `esp3`: the third-order model `energy_model(lift(...))`
      against the AD rates `energy_rates(...)` (eqs. esp1–esp3);
    - `tellegen[constant]`, `tellegen[varying]`: the plant's load-port rates plus
      the load's `port_power` message vanish ($P$, $\dot Q$, $P_t$) for a
      `ConstantLoad` and for a time-varying load;
    - `port_sign[control|load|exogenous]`: the power $P = e f$ of each port equals
      the power its input $v \in \{u, r, m\}$ injects into the stored energy,
      $\nabla E \cdot g^v(x)\, v$ (by `jax.jvp` of `stored_energy`), and
      `drift_power`: $\nabla E \cdot f(x) = -D$ plus the ports' power at zero input;
    - `rest_point`, `output_at_rest`, `energy_reference`, where `equilibrium` is
      defined: `equilibrium`/`steady_input` are a rest point with output `y`, and
      `energy_reference(y, P)` is its stored energy (at the sampled loads);
    - `map_back`: `energy_to_input` returns an input at which $\dot Q^u = u_z$;
    - structural rows `port_shared`, `state_names`, `n_map_states`, `capacitor_ports`.

    Non-finite residuals fail. Structural rows are checked first; an identity whose
    evaluation raises fails with the error as its detail.

    **Arguments:**

    - `plant`: the component, an `AbstractPlant`.
    - `y`: an output reference (e.g. 80 V, 377 rad/s).
    - `load_power`: a load power $P$ [W]; the sampled port inputs lie around it.
    - `states`: the states to check at, shape `(k, n_x)` (or `(n_x,)`). Default:
      `n` states scattered by `spread` (relative) around `plant.equilibrium(y, P)`;
      required where the plant does not define `equilibrium`.
    - `n`: the number of random states (when `states` is not given).
    - `seed`: the seed of the states, inputs and rates.
    - `spread`: the relative scatter of states and inputs around the rest point and
      `steady_input(y, P)`; input rates are of the order of the input per second.
    - `rtol`: the largest relative residual that passes (round-off gives ~1e-14).
    - `load`: the time-varying load of the Tellegen check (default
      $P + $ a 1 Hz sinusoid of amplitude `spread` $P$).
    - `throw`: raise `ValueError` listing the failures instead of returning a
      failing report (for use in a test).

    **Returns:** a `PlantCheck`; `print` it for the table and hints.
    """
    if not isinstance(plant, AbstractPlant):
        raise TypeError(f"plant must be an AbstractPlant, got {type(plant).__name__}")
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    y, load_power = float(y), float(load_power)
    name = type(plant).__name__

    try:
        x_eq = np.asarray(plant.equilibrium(y, load_power), dtype=float)
    except NotImplementedError:
        x_eq = None
    if states is None and x_eq is None:
        raise ValueError(
            f"{name} does not define equilibrium(y, load_power): pass the states "
            "to check at, check_plant(plant, y, P, states=...) of shape (k, n_x)"
        )
    if states is not None:
        states = np.atleast_2d(np.asarray(states, dtype=float))
        for i, x in enumerate(states):
            plant.check_state(x, name=f"states[{i}]")

    samples, s_r = _samples(plant, y, load_power, states, x_eq, spread, seed, n)
    n_samples = int(samples["x"].shape[0])
    if load is None:
        load = ConstantLoad(load_power) + Sinusoid(spread * s_r, 1.0, 0.3)

    rows = []
    structure = _structure(plant, samples["x"][0], samples["u"][0])
    for row_name, ok, detail in structure:
        rows.append(IdentityCheck(row_name, math.nan, math.nan, PASS if ok else FAIL,
                                  "" if ok else detail, "" if ok else _HINTS[row_name]))

    groups = tuple(g for g in _GROUPS if g != "rest" or x_eq is not None)
    values, errors = _evaluate(plant, samples, load, groups)

    for g, (_, row_names) in _GROUPS.items():
        for row_name in row_names:
            rows.append(_numeric_row(row_name, g, values, errors, rtol, samples, x_eq))

    report = PlantCheck(plant=name, n_samples=n_samples, rows=tuple(rows))
    if throw:
        report.raise_if_failed()
    return report


def _hint(row_name):
    if row_name.startswith("tellegen"):
        return _HINTS["tellegen"]
    if row_name.startswith("port_sign"):
        port = row_name[len("port_sign["):-1]
        (_, _, g, inp), = (p for p in _PORTS if p[0] == port)
        return _HINTS["port_sign"].format(port=port, input=inp, g=g)
    return _HINTS[row_name]


def _numeric_row(row_name, group, values, errors, rtol, samples, x_eq):
    if group == "rest" and x_eq is None:
        return IdentityCheck(row_name, math.nan, rtol, SKIPPED,
                             "the plant does not define equilibrium(y, load_power)")
    if row_name in errors:
        return IdentityCheck(
            row_name, math.nan, rtol, FAIL, errors[row_name], _hint(row_name)
        )
    res = np.asarray(values[row_name], dtype=float)
    per_sample = res.reshape(res.shape[0], -1)
    worst = np.where(np.isfinite(per_sample), per_sample, np.inf).max(axis=1)
    k = int(np.argmax(worst))
    residual = float(worst[k]) if np.isfinite(worst[k]) else math.nan
    ok = bool(np.all(np.isfinite(per_sample)) and np.all(per_sample <= rtol))
    if ok:
        return IdentityCheck(row_name, residual, rtol, PASS)
    x = np.asarray(samples["x"][k]).tolist()
    detail = f"at sample {k}, x = {x}"
    if row_name.startswith("tellegen"):
        which = int(np.argmax(np.where(np.isfinite(per_sample[k]), per_sample[k], np.inf)))
        detail += f", in {('P', 'Qdot', 'Pt')[which]}"
    if not np.isfinite(worst[k]):
        detail += ": non-finite residual (the plant is singular or not finite there)"
    return IdentityCheck(row_name, residual, rtol, FAIL, detail, _hint(row_name))
