r"""The closed loop's linearisation at an operating point: $(A, B, C, D)$ by AD.

A control engineer's first question about a loop is its linear model at the
operating point: its modes, its stability margins, its DC gains. The closed loop
plant + load + controller (`ClosedLoop.vector_field`) is differentiated there by
forward-mode AD over its physical and controller states, $w = (x, c)$; the cost
quadratures and interaction variables that `simulate` also integrates are not
states of the model.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from ._closed_loop import ClosedLoop, exogenous_input
from ._controllers import AbstractController
from ._loads import AbstractLoad, ConstantLoad
from ._plants import AbstractPlant
from ._validation import check_finite, check_scalar


class LinearModel(eqx.Module):
    r"""The closed loop's linear model about an operating point,

    $\delta\dot w = A\,\delta w + B\,\delta v$, $\;\delta z = C\,\delta w + D\,\delta v$,

    with the state $w = (x, c)$ (the plant's states, then the controller's), the
    inputs $v = (m, P)$ (the exogenous input and the load power: the disturbances of
    the loop) and the outputs $z = (y, u)$ (the regulated output and the physical
    input the controller applies). Deviations are from the operating point
    $(w^{op}, v^{op}, z^{op})$. An input deviation is a *level* change: the
    controllers' feedforward of $\dot P$, $\ddot P$ (through $\dot p^{ref}$ and the
    load's $\dot Q_2^r$) sees a step as an impulse, which a state-space model cannot
    carry; DC gains are unaffected.

    A batch of models (from `jax.vmap` of `linearize`) is the same object with
    leading axes on every array; `eigenvalues` and `is_stable` batch along.

    **Fields:**

    - `A`: $\partial \dot w/\partial w$, shape `(n, n)` [1/s].
    - `B`: $\partial \dot w/\partial v$, shape `(n, 2)`.
    - `C`: $\partial z/\partial w$, shape `(2, n)`.
    - `D`: $\partial z/\partial v$, shape `(2, 2)`.
    - `x_op`: $w^{op} = (x, c)$ at the operating point, shape `(n,)`.
    - `u_op`: $v^{op} = (m(t), P(t))$, shape `(2,)`.
    - `y_op`: $z^{op} = (y, u)$, shape `(2,)`.
    - `xdot_op`: $\dot w$ at the operating point, shape `(n,)`: zero (to round-off)
      at an equilibrium. Where it is not (a point given off the loop's equilibrium,
      or a root find that did not converge), $A, \dots, D$ are the Jacobians about a
      moving point and the eigenvalues are no proof of local stability.
    - `state_names`, `input_names`, `output_names`: tuples of names.
    """

    A: jnp.ndarray
    B: jnp.ndarray
    C: jnp.ndarray
    D: jnp.ndarray
    x_op: jnp.ndarray
    u_op: jnp.ndarray
    y_op: jnp.ndarray
    xdot_op: jnp.ndarray
    state_names: tuple[str, ...] = eqx.field(static=True)
    input_names: tuple[str, ...] = eqx.field(static=True)
    output_names: tuple[str, ...] = eqx.field(static=True)

    def __check_init__(self):
        n, k, p = len(self.state_names), len(self.input_names), len(self.output_names)
        for name, value, shape in (("A", self.A, (n, n)), ("B", self.B, (n, k)),
                                   ("C", self.C, (p, n)), ("D", self.D, (p, k))):
            if jnp.shape(value)[-2:] != shape:
                raise ValueError(f"LinearModel.{name} must end in shape {shape} "
                                 f"(states {self.state_names}, inputs {self.input_names}, "
                                 f"outputs {self.output_names}), got {jnp.shape(value)}")

    @property
    def eigenvalues(self) -> jnp.ndarray:
        """The eigenvalues of `A` [1/s], complex, shape `(..., n)` (unordered)."""
        return jnp.linalg.eigvals(self.A)

    @property
    def is_stable(self) -> jnp.ndarray:
        r"""Whether every eigenvalue of `A` has $\mathrm{Re}\,\lambda < 0$ (a boolean
        array, one per model of a batch): the operating point is locally
        exponentially stable, where it is an equilibrium (see `xdot_op`)."""
        return jnp.all(jnp.real(self.eigenvalues) < 0, axis=-1)

    def to_statespace(self):
        """This model as a python-control `StateSpace`, with its state, input and
        output names (so that `sys["v1", "P_load"]` picks one channel).

        Needs the optional dependency python-control (`pip install energyjax[control]`).

        **Returns:** a `control.StateSpace` (continuous time) of `A, B, C, D`.
        """
        try:
            import control
        except ImportError as err:
            raise ImportError(
                "LinearModel.to_statespace needs python-control: "
                "pip install energyjax[control] (or pip install 'control>=0.10')"
            ) from err
        if jnp.ndim(self.A) != 2:
            raise ValueError(f"to_statespace converts one model, got a batch: A has shape "
                             f"{jnp.shape(self.A)}; index it first (jax.tree.map(lambda a: "
                             f"a[i], model))")
        return control.ss(
            *(np.asarray(a) for a in (self.A, self.B, self.C, self.D)),
            states=list(self.state_names),
            inputs=list(self.input_names),
            outputs=list(self.output_names),
        )


_INPUT_NAMES: tuple[str, str] = ("m", "P_load")


def _controller_state_names(plant: AbstractPlant, controller: AbstractController, n_c: int):
    """A controller may name its states (a `state_names` class attribute). Otherwise a
    single controller state is the physical input it holds (the RLC's energy map
    integrates the applied voltage `u1`, the droop governor holds the valve `a1`);
    several are `c0, c1, ...`."""
    names = getattr(type(controller), "state_names", None)
    if names is not None:
        names = tuple(names)
        if len(names) != n_c:
            raise ValueError(f"{type(controller).__name__}.state_names has {len(names)} "
                             f"names for {n_c} controller states")
        return names
    if n_c == 1:
        return (plant.input_name,)
    return tuple(f"c{i}" for i in range(n_c))


def _perturbed(loop: ClosedLoop, v) -> ClosedLoop:
    """The loop with the input deviations `v = (dm, dP)` added as constant levels."""
    dm, dP = v[0], v[1]
    return eqx.tree_at(
        lambda lp: (lp.exogenous, lp.load), loop,
        (loop.exogenous + ConstantLoad(dm), loop.load + ConstantLoad(dP)),
    )


def _rate_and_output(loop: ClosedLoop, t, n_x: int, w, v):
    """$(\\dot w, z)$ of the loop at state `w = (x, c)` and input deviation `v`."""
    lp = _perturbed(loop, v)
    x, c = w[:n_x], w[n_x:]
    out = lp.vector_field(t, {"x": x, "c": c}, None)
    u, _ = lp.controller.input_and_rate(t, x, c, lp.controller_view)
    rate = jnp.concatenate([out["x"], out["c"]])
    return rate, jnp.stack([lp.plant.output(x), u])


@eqx.filter_jit
def _linearize(loop: ClosedLoop, x, u0, t, root_finder):
    P = loop.load.power(t)
    c = loop.controller.init_state(loop.controller_view, x, u0)
    w0 = jnp.concatenate([x, c])
    v0 = jnp.zeros(2)
    n_x = x.shape[0]

    def f(w, v):
        return _rate_and_output(loop, t, n_x, w, v)

    if root_finder is not None:
        sol = optx.root_find(lambda w, _: f(w, v0)[0], root_finder, w0, throw=False)
        # a failed root find leaves its last iterate; `xdot_op` then shows the residual
        w0 = sol.value
    (A, B), (C, D) = jax.jacfwd(f, argnums=(0, 1))(w0, v0)
    rate, z = f(w0, v0)
    u_op = jnp.stack([loop.exogenous.power(t), P])
    return A, B, C, D, w0, u_op, z, rate


def linearize(
    plant: AbstractPlant,
    load: AbstractLoad,
    controller: AbstractController,
    x=None,
    *,
    y_ref,
    u0=None,
    t=0.0,
    exogenous: AbstractLoad | None = None,
    model: AbstractPlant | None = None,
    root_finder: optx.AbstractRootFinder | None = None,
) -> LinearModel:
    r"""Linearise the closed loop plant + load + controller at an operating point.

    The Jacobians of the loop's vector field (the one `simulate` integrates) by
    forward-mode AD (`jax.jacfwd`) at $(t, x, c)$, over the physical and controller
    states $w = (x, c)$: $A = \partial \dot w/\partial w$; over the inputs
    $v = (m, P)$, the exogenous input and the load power added as constant levels:
    $B = \partial \dot w/\partial v$; and of the outputs $z = (y, u)$, the plant's
    output and the controller's physical input: $C = \partial z/\partial w$,
    $D = \partial z/\partial v$.

    Under FBLC (eq. FBLC) the energy error obeys $\ddot e = -K_1 e - K_2 \dot e$, so
    the roots of $s^2 + K_2 s + K_1$ are modes of the loop; the RLC adds the fast
    zero dynamics of its integrated voltage.

    **Arguments:**

    - `plant`, `load`, `controller`: the three layers, as for `simulate`.
    - `x`: the plant state at the operating point, shape `(n_x,)`. Default `None`:
      `plant.equilibrium(y_ref, P(t))`, the state at rest at the reference.
    - `y_ref`: output reference (80 V, 377 rad/s).
    - `u0`: the physical input from which the controller's state starts
      (`controller.init_state`; the RLC's applied voltage under the energy laws)
      [V, cm]. Default: `plant.steady_input(y_ref, P(t))` where `x` is `None`,
      otherwise `plant.steady_input(y(x), P(t))` as in `simulate`.
    - `t`: the time of the operating point [s] (the load and exogenous input are
      evaluated there; default 0).
    - `exogenous`: the exogenous input $m(t)$ (default zero), units of the plant's
      $m$ (A on the RLC, W on the generator).
    - `model`: the plant the controller is designed on (default: the plant itself).
    - `root_finder`: an optimistix root finder, e.g. `optx.Newton(1e-10, 1e-10)`,
      to move $(x, c)$ from the point above to a zero of the loop's vector field
      before linearising (a controller whose equilibrium is not the plant's, such as
      the droop governor's, which settles off `y_ref`). Default `None`: linearise at
      the point as given; `xdot_op` of the result shows how far it is from rest.

    **Returns:** a `LinearModel`, with states `plant.state_names` followed by the
    controller's (one controller state is named after the plant's input: `u1` on
    the RLC, `a1` on the generator), inputs `("m", "P_load")` and outputs
    `(plant.output_name, plant.input_name)`.

    **Raises:** `TypeError` for a layer of the wrong type or a controller written
    for another plant; `ValueError` for a state of the wrong shape or a non-finite
    one; `NotImplementedError` where `x` is `None` and the plant defines no
    `equilibrium`.

    **Example:** the RLC under FBLC at the paper's gains, 1 kW, 80 V:

    ```python
    import energyjax as ej

    lin = ej.linearize(ej.InverterRLC(), ej.ConstantLoad(1000.0),
                       ej.FeedbackLinearization(10.0, 10.0), y_ref=80.0)
    lin.state_names  # ('i1', 'v1', 'u1')
    lin.eigenvalues  # -1.127, -8.873 (s^2 + 10 s + 10) and -5691.3 1/s
    lin.is_stable  # True
    sys = lin.to_statespace()  # python-control; sys.dcgain()[1, 1] = R/V = 1.25e-3 V/W
    ```
    """
    if not isinstance(plant, AbstractPlant):
        raise TypeError(f"plant must be an AbstractPlant, got {type(plant).__name__}")
    exogenous = exogenous_input(exogenous)
    if root_finder is not None and not isinstance(root_finder, optx.AbstractRootFinder):
        raise TypeError(f"root_finder must be an optimistix root finder (e.g. "
                        f"optx.Newton(1e-10, 1e-10)), got {type(root_finder).__name__}")
    if y_ref is None:
        raise TypeError("linearize: y_ref (the output reference) is required, got None")
    for name, value in (("y_ref", y_ref), ("u0", u0), ("t", t)):
        if value is not None:
            check_scalar(name, value)
            check_finite(name, value)
    if x is not None:
        x = plant.check_state(x, "x")
        check_finite("x", x)
    # One model per call, as in `simulate` (for a batch, vmap over the leading axis).
    for who, module in (("plant", plant), ("controller", controller), ("model", model)):
        arrays = eqx.filter(module, eqx.is_array)
        for path, leaf in jax.tree_util.tree_leaves_with_path(arrays):
            if not isinstance(leaf, jax.core.Tracer) and jnp.ndim(leaf) != 0:
                raise TypeError(f"{who} parameter {type(module).__name__}"
                                f"{jax.tree_util.keystr(path)} must be a scalar, got shape "
                                f"{jnp.shape(leaf)} (for a batch, vmap linearize)")
    # ClosedLoop checks the layers' types, the controller's plant type and y_ref > 0.
    loop = ClosedLoop(plant, load, controller, exogenous, jnp.asarray(y_ref, dtype=float),
                      model=model)
    # The default point is set here, so that it and a given one share one compilation
    # (and arrays, not Python floats: filter_jit would compile once per float value).
    t = jnp.asarray(t, dtype=float)
    if x is None:
        x = plant.equilibrium(loop.y_ref, load.power(t))
        if u0 is None:
            u0 = plant.steady_input(loop.y_ref, load.power(t))
    elif u0 is None:
        u0 = plant.steady_input(plant.output(x), load.power(t))
    u0 = jnp.asarray(u0, dtype=float)
    A, B, C, D, w0, u_op, z, rate = _linearize(loop, x, u0, t, root_finder)
    n_c = w0.shape[-1] - len(plant.state_names)
    names = tuple(plant.state_names) + _controller_state_names(plant, controller, n_c)
    return LinearModel(
        A=A, B=B, C=C, D=D, x_op=w0, u_op=u_op, y_op=z, xdot_op=rate,
        state_names=names,
        input_names=_INPUT_NAMES,
        output_names=(plant.output_name, plant.input_name),
    )
