r"""The closed loop plant + load + controller, and the solve's defaults (`simulate` is in
`energyjax._simulate`).

The data flow is the paper's architecture (section 4.1): measure $x$, lift it to
energy space, design $u_z$, map back to the physical input, integrate the plant.
"""

import diffrax as dfx
import equinox as eqx
import jax
import jax.numpy as jnp
import optimistix as optx

from ._controllers import AbstractController
from ._controllers.energy import (
    ControlQuantities,
    ExactSign,
    SlidingMode,
)
from ._digital import Digital
from ._energy import lift, quadratic_form
from ._handover import Handover
from ._limits import Limits
from ._loads import AbstractLoad, ConstantLoad
from ._metrics import Specification
from ._plants import AbstractPlant
from ._solvers import Rodas5
from ._tracing import trace_once
from ._validation import check_positive

_PORTS = ("port", "control", "exogenous")


def _exact_sign(controller) -> bool:
    """Whether `controller` is SMC with the exact sign (the two-phase Filippov solve)."""
    return isinstance(controller, SlidingMode) and isinstance(controller.switch, ExactSign)


class ClosedLoop(eqx.Module):
    """Plant, load, exogenous input, controller and output reference `y_ref`;
    `overshoot_band` is the band of the `overshoot` cost integral; `model`, the plant
    the controller is designed on (`None`: the plant itself, a perfect model);
    `limits`, the actuator and state limits (`Limits`; `None`: none); `digital`, the
    controller's digital implementation (`Digital`; `None`: continuous); `specification`
    (`Specification`; `None`: none), which adds the `band_excess` quadrature; `handover`
    (`Handover`; `None`: none), the conventional law that steers where the energy law's
    map back is singular."""

    plant: AbstractPlant
    load: AbstractLoad
    controller: AbstractController
    exogenous: AbstractLoad
    y_ref: jnp.ndarray
    overshoot_band: jnp.ndarray = 0.0
    model: AbstractPlant | None = None
    limits: Limits | None = None
    digital: Digital | None = None
    specification: Specification | None = None
    handover: Handover | None = None

    def __check_init__(self):
        if not isinstance(self.plant, AbstractPlant):
            raise TypeError(f"plant must be an AbstractPlant, got {type(self.plant).__name__}")
        if not isinstance(self.load, AbstractLoad):
            raise TypeError(f"load must be an AbstractLoad, got {type(self.load).__name__}")
        if not isinstance(self.controller, AbstractController):
            raise TypeError(
                f"controller must be an AbstractController, got {type(self.controller).__name__}"
            )
        kind = self.controller.plant_type
        if kind is not None and not isinstance(self.plant, kind):
            raise TypeError(
                f"{type(self.controller).__name__} is written for {kind.__name__}, "
                f"got plant {type(self.plant).__name__}"
            )
        check_positive("y_ref (output reference)", self.y_ref)
        if self.model is not None and type(self.model) is not type(self.plant):
            raise TypeError(
                f"model must be a {type(self.plant).__name__} like the plant, "
                f"got {type(self.model).__name__}"
            )
        if self.model is not None and _exact_sign(self.controller):
            raise NotImplementedError(
                "exact-sign SMC with a model that differs from the plant: its sliding "
                "phase uses the equivalent sign of a perfect model; use a boundary layer "
                "(TanhSwitch or SaturationSwitch)"
            )
        if self.limits is not None:
            if not isinstance(self.limits, Limits):
                raise TypeError(f"limits must be energyjax.Limits or None, got "
                                f"{type(self.limits).__name__}")
            self.limits.check_states(len(self.plant.state_names), type(self.plant).__name__)
            if _exact_sign(self.controller):
                raise NotImplementedError(
                    "exact-sign SMC with input limits: its sliding phase assumes the "
                    "commanded input is applied; use a boundary layer (TanhSwitch or "
                    "SaturationSwitch)")
        if self.digital is not None:
            if not isinstance(self.digital, Digital):
                raise TypeError(f"digital must be energyjax.Digital or None, got "
                                f"{type(self.digital).__name__}")
            if _exact_sign(self.controller):
                raise NotImplementedError(
                    "exact-sign SMC with a digital implementation: its two-phase solve "
                    "assumes the law acts at once; use a boundary layer (TanhSwitch or "
                    "SaturationSwitch)")
            if self.has_actuator:
                raise NotImplementedError("a digital implementation with a rate-limited "
                                          "actuator (Limits.rate) is not supported yet")
        if self.specification is not None and not isinstance(self.specification,
                                                              Specification):
            raise TypeError(f"specification must be energyjax.Specification or None, got "
                            f"{type(self.specification).__name__}")
        if self.handover is not None:
            self._check_handover()

    def _check_handover(self):
        hand = self.handover
        if not isinstance(hand, Handover):
            raise TypeError(f"handover must be energyjax.Handover or None, got "
                            f"{type(hand).__name__}")
        if not self.controller.uses_energy_map:
            raise TypeError(f"handover: {type(self.controller).__name__} has no map back to "
                            f"hand over (a Handover serves an energy law)")
        if _exact_sign(self.controller):
            raise NotImplementedError(
                "exact-sign SMC with a handover: its two-phase solve assumes the paper's "
                "map back; use a boundary layer (TanhSwitch or SaturationSwitch)")
        if type(self.plant).map_back_equation is AbstractPlant.map_back_equation:
            raise NotImplementedError(
                f"handover: {type(self.plant).__name__} does not write its map back as "
                f"a * c_dot = b (AbstractPlant.map_back_equation)")
        kind = hand.fallback.plant_type
        if kind is not None and not isinstance(self.plant, kind):
            raise TypeError(f"Handover.fallback {type(hand.fallback).__name__} is written for "
                            f"{kind.__name__}, got plant {type(self.plant).__name__}")
        n_x = len(self.plant.state_names)
        c_f = hand.fallback.init_state(self, jnp.ones((n_x,)), jnp.ones(()))
        if jnp.shape(c_f) != (0,):
            raise TypeError(f"Handover.fallback must be a law without a state of its own, "
                            f"got {type(hand.fallback).__name__} with a state of shape "
                            f"{jnp.shape(c_f)}")

    def map_back(self, t, x, c, evaluate):
        """`(u, c_dot, weight)`: the plant's map back (`energy_to_input`) of the energy
        control that `evaluate` gives, and the energy law's share of it (1 without a
        handover; with one, `Handover.weight`)."""
        if self.handover is None:
            u, c_dot = self.plant.energy_to_input(x, c, evaluate)
            return u, c_dot, jnp.ones(())
        u, a, b = self.plant.map_back_equation(x, c, evaluate)
        u_f, _ = self.handover.fallback.input_and_rate(t, x, jnp.zeros((0,)), self)
        return u, self.handover.rate(a, b, u, u_f), self.handover.weight(a)

    @property
    def quadrature_names(self) -> tuple[str, ...]:
        """The running integrals of the loop (`Solution.quadratures`): the cost's,
        `band_excess` where a specification is given and `limit` where state ratings
        are."""
        names = _QUAD
        if self.specification is not None:
            names += ("band_excess",)
        if self.limits is not None and self.limits.x_max is not None:
            names += ("limit",)
        return names

    def applied_input(self, t, x, c):
        """`(u, c_dot)`: the controller's input saturated by `limits` (what the plant
        receives, or with a rate limit what the actuator follows) and the rate of the
        controller's state."""
        u, c_dot = self.controller.input_and_rate(t, x, c, self.controller_view)
        if self.limits is not None:
            u = self.limits.saturate(u)
        return u, c_dot

    @property
    def controller_view(self):
        """The loop as the controller sees it: the plant replaced by `model`. Every
        controller call goes through this; the plant's dynamics and everything
        `Solution` reports use the true plant."""
        if self.model is None:
            return self
        return eqx.tree_at(lambda lp: lp.plant, self, self.model)

    # -- what each layer sees -------------------------------------------------
    def signals(self, t):
        r, r_dot, _ = self.load.derivatives(t)
        m, m_dot, _ = self.exogenous.derivatives(t)
        return r, r_dot, m, m_dot

    def reference(self, t, shift=None):
        r"""$(E^{ref}, p^{ref}, \dot p^{ref})$ at `t`, by AD in time.

        `shift`: `None`, or `(d, d_dot, d_ddot)`, a shift of the output reference and its
        first two rates at `t` (integral action): the reference is then that of the
        output $y^{ref} + d(s)$, $d(s)$ the shift's second-order Taylor polynomial at
        `t`, so that its rates enter $p^{ref}$ and $\dot p^{ref}$ exactly."""
        t = jnp.asarray(t, dtype=float)

        def y_ref(s):
            if shift is None:
                return self.y_ref
            d, d_dot, d_ddot = shift
            return self.y_ref + d + d_dot * (s - t) + 0.5 * d_ddot * (s - t) ** 2

        def e_ref(s):
            return self.plant.energy_reference(y_ref(s), self.load.power(s))

        def first(s):
            return jax.jvp(e_ref, (s,), (jnp.ones_like(s),))

        (E, p), (_, p_dot) = jax.jvp(first, (t,), (jnp.ones_like(t),))
        return E, p, p_dot

    def tangent_reference(self, t):
        r"""$E_t^{ref} = \tfrac12 \dot x^{ref\top} H(x^{ref}) \dot x^{ref}$ of the
        equilibrium trajectory $x^{ref}(t)$ = `plant.equilibrium(y_ref, P(t))`, whose
        stored energy is $E^{ref}$; $\dot x^{ref}$ by AD in time. `nan` for a plant
        that does not define `equilibrium`."""
        t = jnp.asarray(t, dtype=float)
        try:
            x_ref, x_ref_dot = jax.jvp(
                lambda s: self.plant.equilibrium(self.y_ref, self.load.power(s)), (t,),
                (jnp.ones_like(t),))
        except NotImplementedError:
            return jnp.full_like(t, jnp.nan)
        return 0.5 * quadratic_form(x_ref_dot, self.plant.inertia(x_ref), x_ref_dot)

    @trace_once
    def control_quantities(self, t, x, u) -> ControlQuantities:
        """Lift for the controller: local energy state and the load's message."""
        r, r_dot, m, m_dot = self.signals(t)
        zero = jnp.zeros_like(r)
        st = lift(self.plant, x, u, r, m, zero, r_dot, m_dot)
        s, s_dot = jax.jvp(self.plant.port_variable, (x,), (st.xdot,))
        load_msg = self.load.port_power(t, s, s_dot, self.plant.port_shared)
        E_ref, p_ref, pdot_ref = self.reference(t)
        return ControlQuantities(
            E=st.E,
            p=st.p,
            Et=st.Et,
            Qdot_C=st.Qdot_C,
            Qdot_load=load_msg.Qdot,
            E_ref=E_ref,
            p_ref=p_ref,
            pdot_ref=pdot_ref,
            Qdot_m=st.exogenous.Qdot,
            xdot=st.xdot,
        )

    def linearized_input(self, t, x, c):
        """`(u, along, c_dot)` from one trace of the controller: `applied_input`'s input,
        its linearisation in `(t, x, c)` (`along(dt, dx, dc)`) and the rate of the
        controller's state."""
        return jax.linearize(self.applied_input, jnp.asarray(t, dtype=float), x, c,
                             has_aux=True)

    def input_rate(self, t, x, c, x_dot, c_dot):
        """$\\dot u$ along the closed loop: `linearized_input` along `(1, x_dot, c_dot)`."""
        along = self.linearized_input(t, x, c)[1]
        return along(jnp.ones_like(jnp.asarray(t, dtype=float)), x_dot, c_dot)

    @property
    def has_actuator(self) -> bool:
        """Whether the loop carries a rate-limited actuator state `a` (`Limits.rate`)."""
        return self.limits is not None and self.limits.has_actuator

    def initial_actuator(self, t, x, c):
        """The actuator's initial output: the saturated command at `(t, x, c)`."""
        return self.applied_input(t, x, c)[0]

    def _rates(self, t, y, r, m):
        """`(u, u_dot, x_dot, rates of the loop's states but the cost's)`: the input the
        plant receives and its rate, with the actuator's state where the limits have a
        rate limit (then u = a, u_dot = a_dot); without, the saturated command and its
        rate from one linearisation of the controller (`linearized_input`)."""
        x, c = y["x"], y["c"]
        if self.digital is not None:
            return self._digital_rates(t, y, r, m)
        if not self.has_actuator:
            # u and its linearisation from one trace of the controller: u_dot is the
            # linear map along (1, x_dot, c_dot)
            u, along, c_dot = self.linearized_input(t, x, c)
            x_dot = self.plant.vector_field(x, u, r, m)
            u_dot = along(jnp.ones_like(jnp.asarray(t, dtype=float)), x_dot, c_dot)
            return u, u_dot, x_dot, {"x": x_dot, "c": c_dot}
        if "a" not in y:
            raise ValueError("a loop whose limits have a rate limit needs the actuator's "
                             "state y['a'] (ClosedLoop.initial_actuator)")
        u_c, c_dot = self.controller.input_and_rate(t, x, c, self.controller_view)
        u = y["a"]
        u_dot = self.limits.actuator_rate(u_c, u)
        x_dot = self.plant.vector_field(x, u, r, m)
        return u, u_dot, x_dot, {"x": x_dot, "c": c_dot, "a": u_dot}

    def digital_command(self, t, x_measured, c, d):
        """`(u, (u_c, c_dot))` under the digital implementation: the input the plant
        receives (the controller's command `u_c` from the measured state, delayed by
        the delay's states `d`, saturated by the limits) and what it is made of."""
        u_c, c_dot = self.controller.input_and_rate(t, x_measured, c, self.controller_view)
        u = self.digital.delayed(u_c, d)
        if self.limits is not None:
            u = self.limits.saturate(u)
        return u, (u_c, c_dot)

    def digital_input(self, t, y):
        """The input the plant receives under the digital implementation, from the
        loop's states `y` (`"x"`, `"c"`, the delay's `"d"`, the filtered sensors `"s"`
        where there are filters)."""
        dg = self.digital
        z = y["s"] if dg.filtered else dg.measured(t, y["x"])
        return self.digital_command(t, z, y["c"], y["d"])[0]

    def initial_digital(self, t, x, c):
        """The digital implementation's initial states: the delay at rest at the initial
        command, the filtered sensors (if any) at `x`."""
        dg = self.digital
        u_c, _ = self.controller.input_and_rate(t, dg.measured(t, x), c, self.controller_view)
        out = {"d": dg.initial_delay(u_c)}
        if dg.filtered:
            out["s"] = x
        return out

    def _digital_rates(self, t, y, r, m):
        """`_rates` under the digital implementation (see `Digital`): the law reads the
        filtered sensors `s` where there are filters, else the state plus the noise."""
        dg, x, c, d = self.digital, y["x"], y["c"], y["d"]
        t = jnp.asarray(t, dtype=float)

        def command(t, z, c, d):
            return self.digital_command(t, z if dg.filtered else dg.measured(t, z), c, d)

        z = y["s"] if dg.filtered else x
        # the command and its linearisation in one trace (as in `_rates`)
        u, along, (u_c, c_dot) = jax.linearize(command, t, z, c, d, has_aux=True)
        d_dot = dg.delay_rate(u_c, d)
        x_dot = self.plant.vector_field(x, u, r, m)
        z_dot = dg.sensor_rate(t, x, z) if dg.filtered else x_dot
        u_dot = along(jnp.ones_like(t), z_dot, c_dot, d_dot)
        out = {"x": x_dot, "c": c_dot, "d": d_dot}
        if dg.filtered:
            out["s"] = z_dot
        return u, u_dot, x_dot, out

    def observe(self, t, y):
        """Everything `Solution` reports at one instant."""
        x = y["x"]
        r, r_dot, m, m_dot = self.signals(t)
        u, u_dot, x_dot, _ = self._rates(t, y, r, m)
        st = lift(self.plant, x, u, r, m, u_dot, r_dot, m_dot)
        E_ref, p_ref, _ = self.reference(t)
        return dict(
            u=u, u_dot=u_dot, r=r, y=self.plant.output(x), st=st, E_ref=E_ref, p_ref=p_ref,
            Et_ref=self.tangent_reference(t),
        )

    @trace_once
    def controller_quantities(self, t, x, c) -> ControlQuantities:
        """What the controller computes at `(t, x, c)` (with its model, if any)."""
        view = self.controller_view
        u, _ = self.controller.input_and_rate(t, x, c, view)
        return view.control_quantities(t, x, u)

    def exogenous_rate(self, t, x, c):
        r"""$\dot Q^m$ as the controller's quantities compute it (what `PhasedSign` uses)."""
        return self.controller_quantities(t, x, c).Qdot_m

    def observed_sigma(self, st, p_ref, E_ref):
        """SMC's sliding surface along saved values (`st` the lifted states, `p_ref`,
        `E_ref` the references); NaN for any other controller."""
        if isinstance(self.controller, SlidingMode):
            return (st.p - p_ref) + self.controller.M1 * (st.E - E_ref)
        return jnp.full_like(st.E, jnp.nan)

    def sigma(self, t, x, c, M1):
        q = self.controller_quantities(t, x, c)
        return q.error_rate + M1 * q.error

    @trace_once  # traced once per solve, not at every place a step needs it
    def vector_field(self, t, y, args):
        x = y["x"]
        r, r_dot, m, m_dot = self.signals(t)
        u, u_dot, x_dot, out = self._rates(t, y, r, m)
        if "z" not in y and "q" not in y:  # the loop's own states alone
            return out
        st = lift(self.plant, x, u, r, m, u_dot, r_dot, m_dot)
        if "z" in y:
            out["z"] = jnp.stack([getattr(st, k).as_array() for k in _PORTS])
        if "q" in y:  # the cost quadratures (simulate(..., quadratures=True))
            out["q"] = self.running_costs(t, x, u, u_dot, st, r)
        return out

    def running_costs(self, t, x, u, u_dot, st, r):
        """The integrands of the quadratures (`quadrature_names`) at one instant: `st`
        the lifted energy state at `(x, u, u_dot)`, `r` the load power."""
        E_ref, p_ref, _ = self.reference(t)
        u_ss = self.plant.steady_input(self.y_ref, r)
        err = self.plant.output(x) - self.y_ref
        q = [
            err**2,
            (u - u_ss) ** 2,
            u_dot**2,
            (st.E - E_ref) ** 2,
            (st.p - p_ref) ** 2,
            t * err**2,
            jnp.maximum(err - self.overshoot_band, 0.0) ** 2,
        ]
        if self.specification is not None:
            q.append(self.specification.excess(t, err))
        if self.limits is not None and self.limits.x_max is not None:
            q.append(self.limits.excess(x))
        return jnp.stack(q)


_QUAD = ("tracking", "effort", "wear", "energy", "power", "tracking_t", "overshoot")


_PASSIVE = ("q", "z")


def default_solver():
    """`Rodas5` with the cost quadratures and interaction variables passive.

    L-stable and linearly implicit: no Newton iteration to fail on these stiff,
    nonlinear loops (see `energyjax._solvers` and BENCHMARKS.md). Its stages run in a
    loop: `Rodas5(passive=("q", "z"), unroll_stages=True)` runs the batched benchmark
    loop 1.05-1.41x faster but compiles 15-17 % longer, and its forward-mode gradient
    about 50 % longer (BENCHMARKS.md).
    """
    return Rodas5(passive=_PASSIVE)


def physical_norm(error) -> jnp.ndarray:
    """RMS norm over the physical and controller states only.

    Not the default: the cost integrals and interaction variables are then not
    error-controlled, and where a fast transient is left unresolved their values
    are wrong (RLC + Brayton-Moser: wear -3.0e9 instead of 8.93e6 with Rodas5,
    9.77e6 with Kvaerno5). Pass it to `default_stepsize_controller` when only the
    physical trajectory matters (30x fewer steps on that loop under integral-only
    step-size control: 131 against 4 006).
    """
    return optx.rms_norm({k: error[k] for k in ("x", "c", "a") if k in error})


_PI = dict(pcoeff=0.2, icoeff=0.4)


def default_stepsize_controller(rtol=1e-8, atol=1e-8, norm=optx.rms_norm):
    """`PIDController(rtol, atol, pcoeff=0.2, icoeff=0.4)`: PI step-size control with
    error control on every state, the cost integrals and interaction variables
    included (see `physical_norm`).

    PI rather than diffrax's integral-only default (`benchmarks/step_control.py`, steps
    at the same error): on the benchmark scenario's disturbance profiles under `vmap` it
    takes 13-20 % fewer steps, on RLC + Brayton-Moser 28-44 % fewer, and at loose
    tolerances it does not let the error run (rtol 1e-2: 0.021 V against 0.10 V); on the
    other paper loops, smooth single runs, it takes up to 18 % more. For integral
    control pass `diffrax.PIDController(rtol=..., atol=..., norm=optimistix.rms_norm)`.
    """
    return dfx.PIDController(rtol=rtol, atol=atol, norm=norm, **_PI)


def exogenous_input(exogenous) -> AbstractLoad:
    """`exogenous` checked to be an `AbstractLoad`; `None` is no input (zero)."""
    if exogenous is None:
        return ConstantLoad(0.0)
    if not isinstance(exogenous, AbstractLoad):
        raise TypeError(
            f"exogenous must be an AbstractLoad (e.g. ej.ConstantLoad(0.0), ej.Sinusoid(...)), "
            f"got {type(exogenous).__name__}")
    return exogenous
