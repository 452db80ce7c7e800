r"""The loop broken at the plant's input: the loop gain, its margins, and the plant alone.

A converter designer reads a loop through its loop gain $L(s)$ at the operating point:
the loop opened at one point, a small signal injected there, what comes back. Here the
loop is opened at the plant's physical input $u$ (the RLC's applied voltage, the
generator's valve): the plant receives $u^{op} + \delta u_{in}$, the controller reads
the plant's state (through the digital implementation's sensor filters, if any) and
commands $u_c$, and, under a digital implementation, the command reaches the plant
after the delay $T = t_d + T_s/2$ (`Digital.total_delay`). With $G(s)$ the linearised
transfer from $\delta u_{in}$ to $\delta u_c$ (by forward-mode AD, as `linearize`),

$$L(s) = -G(s)\,e^{-sT},$$

and closing $L$ with unit negative feedback gives back the closed loop's modes. The
delay enters as a Padé approximant of the order asked for, in python-control, where the
margins are computed (`control.stability_margins`). The plant alone, $P(s)$ from
$\delta u$ to $\delta y$, is `LoopGain.plant_statespace()`.

What the linearisation leaves out: the input limits (the operating point is taken
inside the range), the measurement noise, and the processor's once-a-period update of
the law's state, which the sampled loop's one-period map does show (`sampled_modes`).
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._closed_loop import ClosedLoop, exogenous_input
from ._digital import Digital
from ._validation import check_finite, check_scalar


def _control():
    try:
        import control
    except ImportError as err:
        raise ImportError("the loop gain's python-control views need python-control: pip "
                          "install energyjax[control] (or pip install 'control>=0.10')"
                          ) from err
    return control


class LoopGain(eqx.Module):
    r"""The loop opened at the plant's input, linearised at an operating point (module
    docs): $G(s) = C (sI - A)^{-1} B + D$ from the injected input deviation to the
    controller's command, and the plant $P(s) = C_p (sI - A_p)^{-1} B_p + D_p$ from
    its input to its output.

    **Fields:** `A`, `B`, `C`, `D` of $G$ (states: the plant's, the controller's, the
    sensor filters'); `A_p`, `B_p`, `C_p`, `D_p` of $P$; `delay` $T$ [s] (0 without a
    digital implementation); `x_op`, `u_op`, `xdot_op` (the plant's rate at the
    point: zero at an equilibrium); `state_names`.
    """

    A: jnp.ndarray
    B: jnp.ndarray
    C: jnp.ndarray
    D: jnp.ndarray
    A_p: jnp.ndarray
    B_p: jnp.ndarray
    C_p: jnp.ndarray
    D_p: jnp.ndarray
    delay: jnp.ndarray
    x_op: jnp.ndarray
    u_op: jnp.ndarray
    xdot_op: jnp.ndarray
    state_names: tuple[str, ...] = eqx.field(static=True)

    def plant_statespace(self):
        """$P(s)$, the plant from its input to its output, as a python-control
        `StateSpace`."""
        control = _control()
        return control.ss(*(np.asarray(a) for a in (self.A_p, self.B_p, self.C_p, self.D_p)))

    def to_statespace(self, pade: int = 6):
        """$L(s) = -G(s)\\,e^{-sT}$ as a python-control `StateSpace`, the delay as a
        Padé approximant of order `pade` (`control.pade`; none where $T = 0$)."""
        control = _control()
        G = control.ss(*(np.asarray(a) for a in (self.A, self.B, self.C, self.D)))
        T = float(self.delay)
        if T > 0:
            num, den = control.pade(T, pade)
            G = control.series(control.tf2ss(control.tf(num, den)), G)
        return -G

    def closed_loop_poles(self, pade: int = 6) -> np.ndarray:
        """The poles of $L$ closed with unit negative feedback (the loop's own modes,
        with the delay's Padé poles)."""
        control = _control()
        return np.asarray(control.feedback(self.to_statespace(pade), 1).poles())

    def margins(self, pade: int = 6) -> dict:
        r"""The stability margins of `to_statespace(pade)`, from
        `control.stability_margins(..., returnall=True)` and the DC loop gain:

        - `gain_margin`: the least factor $k > 1$ on the loop gain at which the loop
          goes unstable (`inf` if none), and `gain_margin_frequency` [rad/s] where
          the phase crosses -180° there (0: at DC, a real mode through the origin);
          `gain_reduction_margin`: the largest $k < 1$ that does (0 if none);
        - `phase_margins` [deg] and `gain_crossovers` [rad/s]: at every crossing of
          $|L| = 1$, by frequency;
        - `delay_margin` [s]: the least extra delay that rotates a crossing's phase to
          -180° (the phase lag it takes, over its frequency);
        - `stability_margin`: $\min_\omega |1 + L(j\omega)|$, DC included;
        - `dc_loop_gain`: $L(0)$.
        """
        control = _control()
        L = self.to_statespace(pade)
        # python-control's polynomial method overflows on the Padé's high powers in
        # places and checks itself against the frequency response ("best")
        with np.errstate(all="ignore"):
            found = control.stability_margins(L, returnall=True)
        gm, pm, sm, wpc, wgc, wms = (np.atleast_1d(np.asarray(a, float)) for a in found)
        dc = float(np.real(control.dcgain(L)))
        up = [(g, w) for g, w in zip(gm, wpc) if g > 1]
        down = [g for g in gm if g < 1]
        g_up, w_up = min(up) if up else (np.inf, np.nan)
        order = np.argsort(wgc)  # the crossings by frequency
        pm, wgc = pm[order], wgc[order]
        lags = [np.mod(p, 360.0) * np.pi / 180.0 / w for p, w in zip(pm, wgc) if w > 0]
        return dict(
            gain_margin=float(g_up), gain_margin_frequency=float(w_up),
            gain_reduction_margin=float(max(down)) if down else 0.0,
            phase_margins=[float(p) for p in pm], gain_crossovers=[float(w) for w in wgc],
            delay_margin=float(min(lags)) if lags else np.inf,
            stability_margin=float(min([abs(1.0 + dc), *sm])), dc_loop_gain=dc)


@eqx.filter_jit
def _loop_gain(loop, x, u0, t):
    plant, controller, view, dg = loop.plant, loop.controller, loop.controller_view, loop.digital
    c = controller.init_state(view, x, u0)
    n_x, n_c = x.shape[0], c.shape[0]
    filtered = dg is not None and dg.filtered
    w0 = jnp.concatenate([x, c] + ([x] if filtered else []))
    r, _, m, _ = loop.signals(t)

    def f(w, v):
        xx, cc = w[:n_x], w[n_x:n_x + n_c]
        z = w[n_x + n_c:] if filtered else xx
        x_dot = plant.vector_field(xx, u0 + v, r, m)
        u_c, c_dot = controller.input_and_rate(t, z, cc, view)
        rates = [x_dot, c_dot] + ([dg.sensor_bandwidth * (xx - z)] if filtered else [])
        return jnp.concatenate(rates), u_c

    def p(xx, v):
        return plant.vector_field(xx, u0 + v, r, m), plant.output(xx)

    zero = jnp.zeros(())
    (A, B), (C, D) = jax.jacfwd(f, argnums=(0, 1))(w0, zero)
    (A_p, B_p), (C_p, D_p) = jax.jacfwd(p, argnums=(0, 1))(x, zero)
    return (A, B[:, None], C[None, :], jnp.reshape(D, (1, 1)), A_p, B_p[:, None],
            C_p[None, :], jnp.reshape(D_p, (1, 1)), p(x, zero)[0])


def loop_gain(plant, load, controller, x=None, *, y_ref, u0=None, t=0.0, model=None,
              digital=None, exogenous=None) -> LoopGain:
    r"""Open the closed loop at the plant's input and linearise it (module docs).

    **Arguments:** as `linearize`: `plant`, `load`, `controller`, the plant state `x`
    (default `plant.equilibrium(y_ref, P(t))`), `y_ref`, `u0` (the input at the
    operating point, default the steady input), `t`, `model`, `exogenous`; and
    `digital`: an `ej.Digital` whose delay and sensor filters enter the loop (the
    averaged model's; default `None`, the continuous law on exact measurements).

    **Example:** FBLC on the RLC, its margins at 10 kHz with a one-period delay:

    ```python
    lg = ej.loop_gain(ej.InverterRLC(), ej.ConstantLoad(1000.0),
                      ej.FeedbackLinearization(9949.0, 3244.0), y_ref=80.0,
                      digital=ej.Digital(1e-4))
    lg.margins()  # gain margin, phase margin [deg], crossovers [rad/s]
    ```
    """
    if digital is not None and not isinstance(digital, Digital):
        raise TypeError(f"loop_gain: digital must be energyjax.Digital or None, got "
                        f"{type(digital).__name__}")
    for name, value in (("y_ref", y_ref), ("t", t)):
        check_scalar(name, value)
        check_finite(name, value)
    loop = ClosedLoop(plant, load, controller, exogenous_input(exogenous),
                      jnp.asarray(y_ref, float), model=model, digital=digital)
    t = jnp.asarray(t, float)
    P = load.power(t)
    x = plant.equilibrium(loop.y_ref, P) if x is None else plant.check_state(x, "x")
    u0 = (plant.steady_input(plant.output(x), P) if u0 is None
          else jnp.asarray(u0, float))
    check_finite("x", x)
    A, B, C, D, A_p, B_p, C_p, D_p, xdot = _loop_gain(loop, x, u0, t)
    n_c = A.shape[0] - x.shape[0] - (x.shape[0] if digital is not None and digital.filtered
                                      else 0)
    names = (tuple(plant.state_names) + tuple(f"c{i}" for i in range(n_c))
             + (tuple(f"s_{n}" for n in plant.state_names)
                if digital is not None and digital.filtered else ()))
    delay = jnp.asarray(0.0) if digital is None else digital.total_delay
    return LoopGain(A=A, B=B, C=C, D=D, A_p=A_p, B_p=B_p, C_p=C_p, D_p=D_p, delay=delay,
                    x_op=x, u_op=u0, xdot_op=xdot, state_names=names)

