"""The abstract component of the paper's eq. (StateGeneralDyn)."""

import abc
from collections.abc import Callable, Mapping
from types import MappingProxyType
from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp

from .._custom_types import RealScalar, Scalar, State

EffortFlow = tuple[RealScalar, RealScalar]


class AbstractPlant(eqx.Module):
    r"""A single-input component $\Sigma_1$ in the paper's general form

    $\dot x = f(x) + g^r(x)\, r + g^m(x)\, m + g^u(x)\, u$,

    with $u$ the physical control input, $r$ the port input (the load power
    communicated by $\Sigma_2$) and $m$ an exogenous input.

    A concrete plant declares its vector-field pieces, its inertia and dissipation
    matrices $H(x)$, $B(x)$ (so that $E = \tfrac12 x^\top H x$ and
    $D = \tfrac12 x^\top B x$), the effort/flow maps $(e, f)$ of its ports, its
    energy-space reference map, and how an energy-space control $u_z = \dot Q^u$
    maps back to the physical input. Everything else (energy-space lifting,
    controllers, simulation) is generic.

    Port maps take `(x, xdot, input)` and return `(e, f)`; their time derivatives
    are taken by `jax.jvp` along the dynamics. The capacitor ports must not depend
    on the input rate $\dot u$ (the capacitor voltage has relative degree two).

    Class attributes:

    - `state_names`: names of the entries of `x`.
    - `input_name`: name of the physical input `u`.
    - `output_name`: name of the regulated output `y`.
    - `port_shared`: `"effort"` if the port variable imposed by $\Sigma_1$ on the
      load is an effort (a voltage), `"flow"` if it is a flow (a speed).
    - `n_map_states`: number of states the map back from $u_z$ carries
      (1 for the RLC's integrated applied voltage, 0 for an algebraic map).

    Optional units, as plain strings such as `"V"`, `"rad/s"`, `"kg m^2"` (they label
    results: `Solution.to_dataframe`, `Solution.to_xarray`, the Monte Carlo CSV and
    plots). Each defaults to empty, meaning "not declared", and results are then
    labelled by name alone:

    - `state_units`: one unit per entry of `state_names` (RLC: `("A", "V")`), or `()`.
    - `input_unit`, `output_unit`: units of `u` and `y`.
    - `exogenous_unit`: unit of the exogenous input `m` (RLC: `"A"`).
    - `parameter_units`: unit of each parameter field by name (RLC: `R` `"ohm"`).
    """

    state_names: ClassVar[tuple[str, ...]]
    input_name: ClassVar[str]
    output_name: ClassVar[str]
    port_shared: ClassVar[str]
    n_map_states: ClassVar[int]
    state_units: ClassVar[tuple[str, ...]] = ()
    input_unit: ClassVar[str] = ""
    output_unit: ClassVar[str] = ""
    exogenous_unit: ClassVar[str] = ""
    parameter_units: ClassVar[Mapping[str, str]] = MappingProxyType({})

    # -- physical model -------------------------------------------------------
    @abc.abstractmethod
    def drift(self, x: State) -> State:
        """$f(x)$."""

    @abc.abstractmethod
    def g_u(self, x: State) -> State:
        """$g^u(x)$, the control input vector."""

    @abc.abstractmethod
    def g_r(self, x: State) -> State:
        """$g^r(x)$, the port (load) input vector."""

    @abc.abstractmethod
    def g_m(self, x: State) -> State:
        """$g^m(x)$, the exogenous input vector."""

    @abc.abstractmethod
    def inertia(self, x: State):
        """$H(x)$: stored energy is $E = \\tfrac12 x^\\top H x$."""

    @abc.abstractmethod
    def dissipation(self, x: State):
        """$B(x)$: dissipated power is $D = \\tfrac12 x^\\top B x$."""

    @abc.abstractmethod
    def output(self, x: State) -> RealScalar:
        """The regulated output $y$."""

    # -- ports (effort, flow) -------------------------------------------------
    @abc.abstractmethod
    def control_port(self, x: State, xdot: State, u: Scalar) -> EffortFlow:
        """$(e^u, f^u)$ of the control port."""

    @abc.abstractmethod
    def load_port(self, x: State, xdot: State, r: Scalar) -> EffortFlow:
        """$(e_1^r, f_1^r)$: the port as seen from $\\Sigma_1$ (power *into* it)."""

    @abc.abstractmethod
    def exogenous_port(self, x: State, xdot: State, m: Scalar) -> EffortFlow:
        """$(e^m, f^m)$ of the exogenous input."""

    @abc.abstractmethod
    def capacitor_ports(self, x: State, xdot: State) -> EffortFlow:
        r"""$(e^C, f^C)$ of every internal port whose reactive power enters eq. (esp2),
        as two 1-d arrays of one shape.

        Their reactive-power rate $\dot Q_C = \sum_j e^C_j \dot f^C_j - f^C_j \dot e^C_j$
        closes (esp2), $\dot p = 4E_t + 2\dot Q_C - \dot Q^r - \dot Q^u - \dot Q^m$
        (these ports are internal: their power $e^C f^C$ is no term of (esp1)).
        List each capacitor ($e = v$, $f = C\dot v$) and each internal
        coupling between storage states, such as the back-EMF (a gyrator) of a DC
        motor with $L\dot i = \dots - k\omega$, $J\dot\omega = k i - \dots$: the port
        $e = k\omega$, $f = i$. Return shape `(0,)` only where there is none (a single
        R–L branch, a rotor alone); a missing port leaves E, p and $E_t$ right but the
        model off, which `check_plant` reports as an `esp2` residual.
        """

    @abc.abstractmethod
    def port_variable(self, x: State) -> RealScalar:
        """The port variable $\\Sigma_1$ imposes on the load (see `port_shared`)."""

    # -- energy-space control -------------------------------------------------
    @abc.abstractmethod
    def energy_reference(self, y_ref: Scalar, load_power: Scalar) -> RealScalar:
        """$E^{ref}$ as a function of the output reference and the load power.

        $p^{ref}$ and $\\dot p^{ref}$ are its time derivatives, taken by AD.
        """

    @abc.abstractmethod
    def steady_input(self, y_ref: Scalar, load_power: Scalar) -> RealScalar:
        """$u_{ss}$: the physical input that holds $y = y^{ref}$ at this load."""

    @abc.abstractmethod
    def energy_to_input(
        self,
        x: State,
        c: State,
        evaluate: Callable[[RealScalar], tuple[RealScalar, State]],
    ) -> tuple[RealScalar, State]:
        r"""Map the energy-space control $u_z = \dot Q^u$ back to the physical input.

        The energy-space controllers choose $u_z$, the reactive-power rate of the
        control port, $\dot Q^u = e^u \dot f^u - f^u \dot e^u$ in eq. (esp2); this
        returns the physical input at which the control port delivers it.

        **Arguments:**

        - `x`: the plant state.
        - `c`: the map's own state, shape `(n_map_states,)` (the RLC's: the applied
          voltage, which the map integrates).
        - `evaluate`: `u -> (u_z, xdot)`: for a candidate physical input `u`, the
          energy-space control $u_z$ the controller demands (it may depend on `u`
          through $E_t$ and $\dot Q_C$) and the state rate
          $\dot x = f(x) + g^r(x) r + g^m(x) m + g^u(x) u$.

        **Returns:** `(u, c_dot)`: the physical input now and the rate of the map's
        state, shape `(n_map_states,)`, such that the control port's $\dot Q^u$ at
        $(x, u, \dot u)$ equals $u_z$, $\dot u$ being the rate of `u` along the loop.
        A map that integrates $u$ (`c = (u,)`, $e^u = u$) returns
        $\dot u = (u \dot f^u - u_z)/f^u$; an algebraic map (`n_map_states = 0`)
        solves $\dot Q^u(x, u) = u_z$ for $u$.

        `check_plant` checks this (its `map_back` row) and the energy model the
        controllers rely on (eqs. esp1–esp3).
        """

    def map_back_equation(self, x: State, c: State, evaluate) -> tuple[RealScalar, State,
                                                                       State]:
        r"""The map back written as the linear equation $a \odot \dot c = b$ that it
        solves, for a map that integrates its input (`c = (u,)`): returns `(u, a, b)`,
        with `energy_to_input`'s `c_dot` $= b / a$, singular where $a = 0$ (the RLC's
        $a = i_1$, $b = u \dot i_1 - u_z$). `Handover` blends its regularised solution
        with a conventional law near the singularity. Optional: a plant that does not
        write its map back so raises."""
        raise NotImplementedError(
            f"{type(self).__name__} does not write its map back as a * c_dot = b "
            f"(AbstractPlant.map_back_equation): a Handover needs it")

    @abc.abstractmethod
    def energy_map_init(self, x0: State, u0: Scalar) -> State:
        """Initial state of the map back, shape `(n_map_states,)`."""

    @abc.abstractmethod
    def map_margin(self, x: State) -> RealScalar:
        """Distance to the singularity of the map back (e.g. $|i_1|$)."""

    @abc.abstractmethod
    def port_margin(self, x: State) -> RealScalar:
        """Distance to the singularity of the port map (e.g. $v_1$)."""

    def equilibrium(self, y: Scalar, load_power: Scalar) -> State:
        """The state at rest with output `y` under the load power, with the input
        `steady_input(y, load_power)`. Optional: used to sample initial states
        consistent with a load (`tuning`); components that do not provide it raise."""
        raise NotImplementedError(
            f"{type(self).__name__} does not define equilibrium(y, load_power); "
            "pass initial states explicitly"
        )

    # -- final, generic -------------------------------------------------------
    def vector_field(self, x: State, u: Scalar, r: Scalar, m: Scalar) -> State:
        """$\\dot x = f(x) + g^r(x) r + g^m(x) m + g^u(x) u$."""
        return self.drift(x) + self.g_r(x) * r + self.g_m(x) * m + self.g_u(x) * u

    def check_state(self, x, name: str = "x0") -> jnp.ndarray:
        """Return `x` as a float array, raising `ValueError` on a wrong shape."""
        x = jnp.asarray(x, dtype=float)
        n = len(self.state_names)
        if x.shape != (n,):
            raise ValueError(
                f"{name} must have shape ({n},) = {self.state_names} for "
                f"{type(self).__name__}, got shape {x.shape}"
            )
        return x
