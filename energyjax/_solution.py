"""The result of a closed-loop simulation, its status codes, and its labelled
forms (names and units: `Solution.to_dataframe`, `Solution.to_xarray`)."""

import enum
import importlib

import diffrax as dfx
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._plants._base import AbstractPlant

class _StatusType(enum.EnumMeta):
    """`Status(code)` checks its argument: one integer (a Python or NumPy integer, or a
    one-element array such as an unbatched `sol.status`) in range, or a clear error."""

    def __call__(cls, value, *args, **kwargs):
        if args or kwargs or not cls._member_map_:
            return super().__call__(value, *args, **kwargs)
        return super().__call__(_code(value, len(cls._member_map_)))


def _code(value, n):
    if isinstance(value, enum.Enum):
        value = value.value
    arr = np.asarray(value)
    if arr.size != 1 or not (np.issubdtype(arr.dtype, np.integer) or
                             (np.issubdtype(arr.dtype, np.floating) and float(arr) == int(arr))):
        raise TypeError(f"a status is one integer code, got {value!r}: index a batch's "
                        "`sol.status[i]` first")
    code = int(arr.reshape(()))
    if not 0 <= code < n:
        raise ValueError(f"status code must be an integer in 0..{n - 1} "
                         f"({', '.join(m.label for m in Status)}), got {code}")
    return code


class Status(enum.IntEnum, metaclass=_StatusType):
    """The outcome of a solve. `Solution.status` holds the integer codes (they batch
    under `vmap`); `ej.Status(sol.status)` is the member of one solution (or of
    `sol.status[i]`), `.label` its name in files and reports, `sol.message` the line
    with the time and a hint. The members compare equal to their codes:
    `sol.status == ej.Status.OK` works on a batch."""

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
    #: a running integral of a nonnegative quantity (the cost quadratures) ended
    #: negative, by more than the solve's rtol (at least 1e-9) of the integrals' scale:
    #: the solve did not resolve the trajectory, its numbers are not to be
    #: trusted (tighten the tolerances, or the gains are beyond what it can integrate)
    INACCURATE = 8

    @property
    def label(self) -> str:
        """The status's name as files and reports write it: `"singular_control_map"`."""
        return self.name.lower()


#: the labels of the status codes, in code order (`STATUS_NAMES[code]`)
STATUS_NAMES = tuple(m.label for m in Status)

#: what a status line adds, where a status has a likely cause a user can check
_HINTS = {
    Status.SINGULAR_CONTROL_MAP: (
        " (the map back from energy space to the input became singular: the operating "
        "point left the law's region, or, for a component of your own, an energy identity "
        "may not hold: ej.check_plant(plant) names the one that fails)"),
    Status.PORT_COLLAPSE: " (the port variable fell to map_tol: the component collapsed)",
}


def status_name(code) -> str:
    """The label of a status code: `status_name(c) == ej.Status(c).label`.

    Raises `ValueError` for an integer that is not a status code, and `TypeError` for a
    non-integer or an array with more than one element.
    """
    return Status(code).label


def solve_status(sol, events):
    """The `Status` of a diffrax solve saved with `SaveAt(subs=[SubSaveAt(ts=...),
    SubSaveAt(t1=True)])`: the one status assembly of the single loop and the network.

    The solver's result gives `OK`, `OUT_OF_STEPS`, `NONFINITE` or `SOLVER_FAILED`; a
    boolean event of `events` (its name → the status it means) that ended the solve
    gives its status; a non-finite state at the end gives `NONFINITE` whatever the rest
    says (a solve can end "successfully" on a state it can no longer trust).

    **Returns:** `(status, t_end)`.
    """
    results = dfx.RESULTS
    y_end = jax.tree.map(lambda a: a[-1], sol.ys[1])
    status = jnp.where(
        sol.result == results.successful, Status.OK,
        jnp.where(sol.result == results.max_steps_reached, Status.OUT_OF_STEPS,
                  Status.SOLVER_FAILED))
    status = jnp.where(sol.result == results.nonfinite, Status.NONFINITE, status)
    ended = sol.result == results.event_occurred
    for name, code in events.items():
        if sol.event_mask is not None and name in sol.event_mask:
            status = jnp.where(ended & jnp.asarray(sol.event_mask[name]), code, status)
    finite = jnp.all(jnp.array([jnp.all(jnp.isfinite(a)) for a in jax.tree.leaves(y_end)]))
    return jnp.where(finite, status, Status.NONFINITE), sol.ts[1][-1]


def negative_quadratures(q, names, rtol):
    """Whether a quadrature of a nonnegative integrand (every one of `names` but
    `tracking_t`, t·e², negative for t < 0) ended, at `q`, below zero by more than
    the solve's tolerance allows: `rtol` of the integrals' scale (at least 1e-9 of it),
    the error control being on all states at once. Such a solve is `INACCURATE`."""
    nonneg = jnp.array([k != "tracking_t" for k in names])
    slack = jnp.maximum(rtol, 1e-9) * (1.0 + jnp.sum(jnp.abs(q)))
    return jnp.any(nonneg & (q < -slack))


def label(name: str, unit: str) -> str:
    """`"name [unit]"`, or `name` alone where the unit is empty (not declared)."""
    return f"{name} [{unit}]" if unit else name


def _group(unit):
    return unit if unit.replace("_", "").isalnum() else f"({unit})"


def _square(unit):
    return f"{_group(unit)}^2" if unit else ""


def _per_second(unit):
    return f"{_group(unit)}/s" if unit else ""


def _times_second(unit, power=""):
    return f"{unit} s{power}" if unit else ""


def _plant_type(plant):
    cls = plant if isinstance(plant, type) else type(plant)
    if not (isinstance(cls, type) and issubclass(cls, AbstractPlant)):
        raise TypeError(f"plant must be an AbstractPlant (instance or class) or None, "
                        f"got {plant!r}")
    return cls


def state_labels(plant, n_x: int | None = None) -> tuple[tuple[str, str], ...]:
    """`((name, unit), ...)` of the state entries of `plant` (an instance or a class).

    The unit is `""` for a plant that declares no `state_units`. `ValueError` if the
    plant declares units of another length than `state_names`, or `n_x` (the
    solution's number of states) differs from it.
    """
    cls = _plant_type(plant)
    names, units = tuple(cls.state_names), tuple(cls.state_units)
    if units and len(units) != len(names):
        raise ValueError(f"{cls.__name__}.state_units must have one unit per state "
                         f"{names}, got {units}")
    if n_x is not None and n_x != len(names):
        raise ValueError(f"this Solution has {n_x} states, {cls.__name__} has "
                         f"{len(names)} {names}: pass the plant it was simulated with")
    return tuple(zip(names, units or ("",) * len(names)))


def quantity_units(plant=None) -> dict[str, str]:
    r"""Units of a `Solution`'s saved quantities, by field (and quadrature) name.

    SI throughout: `ts` s, `load_power` and `p` W, `E` J, `Et` (${\tfrac12}\dot x^\top
    H \dot x$) and `Qdot_m` W/s, `sigma` W; `u`, `u_dot`, `y`, `y_ref` and the
    quadratures in the plant's `input_unit` and `output_unit` (empty where the plant
    declares none, or `plant` is `None`), e.g. `effort` $\int (u - u_{ss})^2 dt$ in
    `V^2 s`. Interactions $z = \int (P, \dot Q, P_t)$: J, W, W/s.
    """
    u = y = ""
    if plant is not None:
        cls = _plant_type(plant)
        u, y = cls.input_unit, cls.output_unit
    return dict(
        ts="s", u=u, u_dot=_per_second(u), y=y, y_ref=y, load_power="W",
        E="J", p="W", Et="W/s", E_ref="J", p_ref="W", Et_ref="W/s", sigma="W",
        Qdot_m="W/s", t_final="s", reaching_time="s",
        tracking=_times_second(_square(y)), effort=_times_second(_square(u)),
        wear=_times_second(_square(_per_second(u))), energy="J^2 s", power="W^2 s",
        tracking_t=_times_second(_square(y), "^2"), overshoot=_times_second(_square(y)),
        band_excess=_times_second(_square(y)),
        z_P="J", z_Qdot="W", z_Pt="W/s",
    )


def _import(module):
    try:
        return importlib.import_module(module)
    except ImportError as e:
        raise ImportError(f"{module} is needed for labelled results: install it with "
                          f"`pip install 'energyjax[results]'`") from e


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
      $\int \max(0, y - y^{ref} - b)^2$ with $b$ = `simulate`'s `overshoot_band`;
      with a `specification`, `band_excess` $\int_{t \ge t_s} \max(0, |y - y^{ref}| -
      b)^2$; with state ratings, `limit`. Empty unless `simulate(..., quadratures=True)`.

    Scalars: `y_ref`; `status` (see `Status`); `t_final`, where the solve stopped
    (the failure time when `status != 0`); `reaching_time`, when exact-sign SMC first
    reached $\sigma = 0$ (`nan` otherwise or if never); `num_steps`,
    `num_accepted_steps`, `num_rejected_steps`. Values saved past `t_final` are `nan`.

    `stats`: the step counts as a dict, as diffrax's `Solution.stats`. `plant_type`: the
    class of the plant simulated, whose names and units the labelled forms use:
    `to_dataframe()` (pandas) and `to_xarray()` (xarray), `pip install
    'energyjax[results]'`.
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
    #: the class of the plant simulated (static): where the names and units come from
    plant_type: type | None = eqx.field(static=True, default=None)

    @property
    def ok(self):
        return self.status == Status.OK

    @property
    def stats(self) -> dict:
        """The solver's step counts, as diffrax's `Solution.stats` names them."""
        return {"num_steps": self.num_steps, "num_accepted_steps": self.num_accepted_steps,
                "num_rejected_steps": self.num_rejected_steps}

    @property
    def message(self) -> str:
        """A human-readable status line (unbatched solutions only)."""
        name = status_name(self.status)
        if int(self.status) == Status.OK:
            return "ok"
        return f"{name} at t = {float(self.t_final):.6g} s{_HINTS.get(int(self.status), '')}"

    # -- labelled results (pandas, xarray: `pip install 'energyjax[results]'`) ------
    def _batch_size(self):
        ts = np.asarray(self.ts)
        if ts.ndim == 1:
            return None
        if ts.ndim == 2:
            return ts.shape[0]
        raise ValueError(f"a Solution with one batch axis or none can be labelled; this one "
                         f"has batch shape {ts.shape[:-1]}: index or reshape it first")

    def _series(self, plant):
        """`[(name, unit, values)]` of every quantity on the save grid, values of the
        shape of `ts` (`(n,)` or `(batch, n)`), in the order of the columns."""
        plant = self.plant_type if plant is None else plant
        units = quantity_units(plant)
        x = np.asarray(self.x)
        if plant is None:
            states = tuple((f"x{j}", "") for j in range(x.shape[-1]))
            u_name = "u"
        else:
            states = state_labels(plant, x.shape[-1])
            u_name = _plant_type(plant).input_name
        c = np.asarray(self.c)
        shape = np.shape(self.ts)
        y_ref = np.broadcast_to(np.asarray(self.y_ref)[..., None], shape)
        out = [(name, unit, x[..., j]) for j, (name, unit) in enumerate(states)]
        out += [(f"c{j}", "", c[..., j]) for j in range(c.shape[-1])]
        out += [(u_name, units["u"], self.u), (f"{u_name}_dot", units["u_dot"], self.u_dot),
                ("y", units["y"], self.y), ("y_ref", units["y_ref"], y_ref),
                ("P_load", "W", self.load_power)]
        out += [(k, units[k], getattr(self, k)) for k in
                ("E", "p", "Et", "E_ref", "p_ref", "Et_ref", "sigma", "Qdot_m")]
        out += [(k, units.get(k, ""), v) for k, v in self.quadratures.items()]
        for port, z in (self.interactions or {}).items():
            z = np.asarray(z)
            out += [(f"z_{port}_{k}", units[f"z_{k}"], z[..., i])
                    for i, k in enumerate(("P", "Qdot", "Pt"))]
        names = [n for n, _, _ in out]
        clash = sorted({n for n in names if names.count(n) > 1} | ({"t", "sample"} & set(names)))
        if clash:
            raise ValueError(f"names {clash} are used twice (a state named like a saved "
                             "quantity, or 't'/'sample'): rename the plant's state_names "
                             "or input_name")
        return [(n, unit, np.asarray(v, dtype=float)) for n, unit, v in out]

    def to_dataframe(self, plant=None):
        """The saved trajectory as a `pandas.DataFrame`, one row per saved time.

        **Arguments:**

        - `plant`: the plant (or its class) whose names and units label the columns.
          `None` (default): the plant the solution was simulated with (`plant_type`);
          for a Solution that does not know it, the states are `x0`, `x1`, ..., the
          input `u`, and the plant's units are left out.

        **Returns:** a frame with the columns `t [s]`; each state by name and unit
        (`i1 [A]`, `v1 [V]`); each controller state (`c0`, ...; no unit); the input
        and its rate (`u1 [V]`, `u1_dot [V/s]`); `y [V]`, `y_ref [V]`; `P_load [W]`;
        `E [J]`, `p [W]`, `Et [W/s]`, `E_ref [J]`, `p_ref [W]`, `Et_ref [W/s]`,
        `sigma [W]`, `Qdot_m [W/s]`; the quadratures by name (`effort [V^2 s]`, ...);
        the interactions, where integrated (`z_port_P [J]`, `z_port_Qdot [W]`,
        `z_port_Pt [W/s]`, and `control`, `exogenous`). A column is named alone where
        its unit is not declared (see `AbstractPlant`). Values are the Solution's
        arrays unchanged (`nan` past `t_final`).

        A batched Solution (one leading axis, as `jax.vmap` returns it) gives a long
        frame: one row per sample and saved time, with a first column `sample`
        (0, 1, ...); more batch axes raise `ValueError`. The per-run scalars
        (`status`, `t_final`, ...) are in `to_xarray`.

        Needs pandas (`pip install 'energyjax[results]'`).
        """
        pd = _import("pandas")
        batch = self._batch_size()
        ts = np.asarray(self.ts, dtype=float)
        cols = {label("t", "s"): ts}
        cols.update({label(n, unit): v for n, unit, v in self._series(plant)})
        if batch is None:
            return pd.DataFrame(cols)
        n = ts.shape[1]
        flat = {"sample": np.repeat(np.arange(batch), n)}
        flat.update({k: v.reshape(-1) for k, v in cols.items()})
        return pd.DataFrame(flat)

    def to_xarray(self, plant=None):
        """The solution as an `xarray.Dataset`.

        Each saved quantity of `to_dataframe` is a data variable on the dimension `t`
        (a coordinate, the save grid, in s), named without its unit (`i1`, `v1`,
        `u1`, `y`, `P_load`, `E`, ..., `effort`, ...) and with the unit as its
        `units` attribute where one is known. The per-run scalars are variables
        without `t`: `y_ref`, `status` (integer codes; `flag_values` and
        `flag_meanings` attributes name them, see `Status`), `t_final`,
        `reaching_time`, `num_steps`, `num_accepted_steps`, `num_rejected_steps`.

        A batched Solution (one leading axis) adds the dimension `sample` (first) to
        every variable; its samples must share one save grid (`ValueError`
        otherwise). `plant` as in `to_dataframe`.

        Needs xarray (`pip install 'energyjax[results]'`).
        """
        xr = _import("xarray")
        batch = self._batch_size()
        ts = np.asarray(self.ts, dtype=float)
        dims, scalar_dims, coords = ("t",), (), {}
        if batch is not None:
            if not np.array_equal(ts, np.broadcast_to(ts[:1], ts.shape)):
                raise ValueError("to_xarray needs the samples of a batched Solution to share "
                                 "one save grid ts; use to_dataframe for different grids")
            ts, dims, scalar_dims = ts[0], ("sample", "t"), ("sample",)
            coords["sample"] = ("sample", np.arange(batch))
        coords["t"] = ("t", ts, {"units": "s", "long_name": "time"})
        attrs = lambda unit: {"units": unit} if unit else {}  # noqa: E731
        data = {n: (dims, v, attrs(unit)) for n, unit, v in self._series(plant)
                if n != "y_ref"}
        units = quantity_units(plant)
        data["y_ref"] = (scalar_dims, np.asarray(self.y_ref, dtype=float), attrs(units["y"]))
        data["status"] = (scalar_dims, np.asarray(self.status), {
            "flag_values": list(range(len(STATUS_NAMES))),
            "flag_meanings": " ".join(STATUS_NAMES)})
        for k in ("t_final", "reaching_time"):
            data[k] = (scalar_dims, np.asarray(getattr(self, k), dtype=float), attrs("s"))
        for k in ("num_steps", "num_accepted_steps", "num_rejected_steps"):
            data[k] = (scalar_dims, np.asarray(getattr(self, k)))
        meta = {} if plant is None else {"plant": _plant_type(plant).__name__,
                                         "output_name": _plant_type(plant).output_name}
        return xr.Dataset(data, coords=coords, attrs=meta)
