"""The network's solve: `simulate(network, y0, t1, ...)` (`solve_network`) integrates a `Network` (ideal or sampled
communication, line trips as jumps, stop conditions on the node voltages and the
map-back margins) and returns a `NetworkSolution` with its `Status`."""

import diffrax as dfx
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._batch import Chunks
from .._closed_loop import default_solver, default_stepsize_controller
from .._fail_fast import fail_fast
from .._sensitivity import ForwardSensitivity, SolveRun, sensitive_solve
from .._simulate import check_grid
from .._solution import Status, solve_status, status_name
from ._model import Ideal, Network, NodeDraw, Sampled


class _Loop(eqx.Module):
    """The network's vector field with the draw its controllers hold (`held`: `None`
    under ideal communication, the period's `NodeDraw` when sampled) and `rates=False`
    for `Ideal(rates=False)`. A module, not a closure, so that another run of a network
    of the same structure reuses the compiled solve; and the `loop` of a sensitivity
    solve (`ForwardSensitivity`), where the held draw's tangent enters the
    sensitivities."""

    network: "Network"
    held: object = None
    rates: bool = eqx.field(static=True, default=True)

    def vector_field(self, t, y, args=None):
        return self.network.vector_field(t, y, self.held, rates=self.rates)


class _LoopMargin(eqx.Module):
    """`_Margin` as a sensitivity solve's stop condition, `cond(loop, t, y)`."""

    map_tol: float
    which: int

    def __call__(self, loop, t, y):
        return jnp.any(_margins(loop.network, y)[self.which] < self.map_tol)


def _conds(map_tol):
    return {"port": _LoopMargin(float(map_tol), 0), "map": _LoopMargin(float(map_tol), 1)}


def _solve(network, held, rates, solver, t0, t1, dt0, y0, saveat, controller, max_steps,
           map_tol, adjoint):
    """One `diffeqsolve` of the network (`held`: the draw held over a sampled period),
    or with `ForwardSensitivity` the same solve with the sensitivities integrated in its
    steps (`sensitive_solve`)."""
    loop = _Loop(network, held, rates)
    if isinstance(adjoint, ForwardSensitivity):
        run = SolveRun(solver, controller, t0, t1, dt0, saveat, max_steps, _conds(map_tol))
        return sensitive_solve(loop, y0, run=run)
    return dfx.diffeqsolve(dfx.ODETerm(loop.vector_field), solver, t0, t1, dt0, y0,
                           saveat=saveat, stepsize_controller=controller,
                           max_steps=max_steps, event=dfx.Event(_events(network, map_tol)),
                           throw=False, adjoint=adjoint)


class NetworkSolution(eqx.Module):
    """What `simulate(network, ...)` returns: the save times `ts`, the states `ys` (the
    network's state dict, a leading time axis), the solver's `result` (a
    `diffrax.RESULTS`; a sampled run reports its first failing period's, and saves NaN
    from there on), `stats` (`num_steps`, accepted and rejected, summed), `status` (a
    `Status` code: `PORT_COLLAPSE` where a node's voltage fell to `map_tol`,
    `SINGULAR_CONTROL_MAP` where an energy-law source's map back reached its
    singularity, RLC: i1 = 0; the run stops there), `t_end` and `node` (the index of
    the node that stopped it, −1 if none; `describe` says it in words) and, for a
    sampled run, `held`: the `NodeDraw` the controllers held at each saved instant (what
    `Network.law_residual` and `vector_field` take as `held`/`args`)."""

    ts: jnp.ndarray
    ys: dict
    result: dfx.RESULTS
    stats: dict
    status: jnp.ndarray  # a `Status` code
    t_end: jnp.ndarray  # where the run ended (t1, or where it stopped)
    node: jnp.ndarray  # index into `nodes` of the node that stopped it (-1: none)
    held: NodeDraw | None = None  # sampled runs: the draw the controllers held at each ts

    def describe(self, network) -> str:
        """`"ok"`, or what stopped the run, at which node and when (one sample)."""
        code = int(self.status)
        if code == Status.OK:
            return "ok"
        where = f" at node {network.nodes[int(self.node)]}" if int(self.node) >= 0 else ""
        return f"{status_name(code)}{where}, t = {float(self.t_end):.6g} s"


def solve_network(network: Network, y0, t1, *, t0=0.0, ts=None, n_save=1001, solver=None,
                  stepsize_controller=None, dt0=1e-6, max_steps=100_000, adjoint=None,
                  map_tol=1e-3, communication=None, saves_per_period=1,
                  batching=None) -> NetworkSolution:
    """`simulate(network, y0, t1, ...)`: integrate `network` from `y0` over [`t0`, `t1`]
    with the single loop's defaults (its `Rodas5`, linearly implicit: diffrax's Kvaerno5,
    whose Newton iterations diverge on these stiff lines, left a network with energy laws
    at rest blowing up within 0.2 s; its PI step-size control at rtol = atol = 1e-8; a
    first step of 1e-6 s; 1 001 save points).

    - `communication`: `None` (ideal: every controller receives its node's draw and rates
      at every instant), `Ideal(rates=False)` (the draw without its rates), or
      `Sampled(period)`: they are sampled every period and held,
      the run is integrated period by period (each `max_steps`) and saved
      `saves_per_period` times per period, evenly, the last at its end (`ts` must then be
      `None`; `n_save` does not apply).
    - Line trips (`Trip`, `Network.unplug`) are steps the solver is told about (an
      adaptive step-size controller is wrapped in `diffrax.ClipStepSizeController` with
      their `jump_ts`, unless it is one already).
    - The run stops, with its `status`, at the end of the step where a node's voltage
      or (energy laws) a source's map-back margin falls below `map_tol`.
    - A second run of a network of the same structure (other parameters, loads, initial
      state or horizon) reuses the compiled solve; a sampled run's period count is
      static, so another horizon or period compiles anew.
    - `solver`: `network.sparse_solver()` for a sparse Jacobian and LU (faster per step
      from 100 nodes on, compiles a little longer; the dense Rodas5 by default).
    - `adjoint`: the solve's (each period's, when sampled), for gradients: default
      diffrax's `RecursiveCheckpointAdjoint`, `diffrax.ForwardMode()` for jvp, or
      `ej.ForwardSensitivity()`: forward mode from sensitivities integrated in the
      dense Rosenbrock steps (not the sparse solver); when sampled, the held draw's
      tangent is carried from each period into the next.
    - `batching`: `Chunks(...)` solves a batch of initial states (every leaf of `y0` with
      a leading axis), the network shared; for per-sample network parameters map a
      function that builds the network (`Chunks(...).map(fn)`). `Pooled` is not
      implemented for networks.

    Checked before anything is traced, as for a single loop: the grid and the solve's
    arguments (finite `t0 < t1`, `dt0 > 0`, `ts` or `n_save`, `map_tol`, `max_steps`,
    the solver and step-size controller) and `y0` against `Network.state_shapes` (its
    entries, their shapes, finite values); a `ValueError` or `TypeError` names what is
    wrong. Inside a trace a NaN state or load ends the run `NONFINITE` within a few steps
    (a batch's other samples run on)."""
    if not isinstance(network, Network):
        raise TypeError(f"simulate(network, y0, t1): network must be an energyjax Network, "
                        f"got {type(network).__name__}")
    check_grid(t0=t0, t1=t1, ts=ts, n_save=n_save, dt0=dt0, max_steps=max_steps,
               map_tol=map_tol, who="simulate(network, y0, t1)")
    if batching is not None:
        if not isinstance(batching, Chunks):
            raise NotImplementedError(
                f"simulate(network, ...): batching={type(batching).__name__}(...) is not "
                f"implemented for networks; use batching=ej.Chunks(...)")
        first = jax.tree.leaves(y0)
        batch = int(np.shape(first[0])[0]) if first and np.ndim(first[0]) else None
        if batch is None:
            raise ValueError("simulate(network, ..., batching=Chunks(...)): y0 must be a batch "
                             "of states, every entry with a leading axis over the samples")
        network.check_state(y0, batch=batch)
        kw = dict(t0=t0, ts=ts, n_save=n_save, solver=solver,
                  stepsize_controller=stepsize_controller, dt0=dt0, max_steps=max_steps,
                  adjoint=adjoint, map_tol=map_tol, communication=communication,
                  saves_per_period=saves_per_period)
        return batching.map(lambda y: solve_network(network, y, t1, **kw))(y0)
    y0 = network.check_state(y0)
    _check_digital(network, y0, t0, t1)
    solver = default_solver() if solver is None else solver
    starts = jnp.concatenate([network.trip_start, network.trip_end])
    jumps = jnp.concatenate([starts, starts + jnp.concatenate([network.trip_ramp] * 2)])
    try:  # no trips (every window at infinity): no jump times
        tripped = bool(jnp.any(jnp.isfinite(starts)))
    except jax.errors.ConcretizationTypeError:  # a batch of trips
        tripped = True
    controller = (default_stepsize_controller() if stepsize_controller is None
                  else stepsize_controller)
    if tripped and isinstance(controller, dfx.AbstractAdaptiveStepSizeController) and not \
            isinstance(controller, dfx.ClipStepSizeController):
        jumps = jnp.where(jnp.isfinite(jumps), jumps, jnp.asarray(t1, float) + 1.0)
        controller = dfx.ClipStepSizeController(controller, jump_ts=jumps)
    controller = fail_fast(controller)
    rates = True
    if isinstance(communication, Ideal):
        rates = bool(communication.rates)
        communication = None
    adjoint = dfx.RecursiveCheckpointAdjoint() if adjoint is None else adjoint
    if isinstance(adjoint, ForwardSensitivity):
        reason = ForwardSensitivity.refusal(solver=solver)
        if reason is not None:
            raise TypeError(f"simulate(network, ..., adjoint=ForwardSensitivity()): "
                            f"{reason}")
    if communication is not None:
        if not isinstance(communication, Sampled):
            raise TypeError(f"communication must be None or Ideal (ideal) or Sampled, got "
                            f"{type(communication).__name__}")
        if ts is not None:
            raise ValueError("a sampled run is saved at its sample times: leave ts=None")
        if network.controlled is False:
            raise ValueError("sampled communication needs sources with controllers")
        if not (isinstance(saves_per_period, int) and saves_per_period >= 1):
            raise ValueError(f"saves_per_period must be an int >= 1, got {saves_per_period!r}")
        return _simulate_sampled(network, y0, solver, controller, float(t0), float(t1),
                                 communication, max_steps, saves_per_period, float(map_tol),
                                 adjoint, dt0)
    if ts is None:
        if not isinstance(n_save, int) or isinstance(n_save, bool) or n_save < 2:
            raise ValueError(f"n_save must be an int >= 2 (the grid includes t0 and t1), "
                             f"got {n_save!r}")
        ts = jnp.linspace(t0, t1, n_save)
    ts = jnp.asarray(ts, float)
    # t0 and t1 as arrays: traced, so that another horizon reuses the compiled solve
    sol = _solve(network, None, rates, solver, jnp.asarray(t0, float),
                 jnp.asarray(t1, float), dt0, y0,
                 dfx.SaveAt(subs=[dfx.SubSaveAt(ts=ts), dfx.SubSaveAt(t1=True)]),
                 controller, max_steps, map_tol, adjoint)
    stats = {k: sol.stats[k] for k in _STATS}
    status, t_end, node = _status(network, sol)
    return NetworkSolution(sol.ts[0], sol.ys[0], sol.result, stats, status, t_end, node)


_STATS = ("num_steps", "num_accepted_steps", "num_rejected_steps")


def _check_digital(network, y0, t0, t1):
    """Under a digital implementation: `Digital.check_horizon` at every source (each
    plant linearised at its own state and input, under the power its node draws at
    `t0`), where the values are concrete."""
    dg = network.digital
    if dg is None:
        return
    # every source at once (`check_horizon` takes them stacked); inside a trace it
    # checks only what is concrete
    dg.check_horizon(t0, t1, network.plant, y0["x"], network.source_inputs(t0, y0),
                     network.draws(t0, y0))


def _margins(network, y):
    """`(port, map)` margins per node: every node's voltage, and at the sources under
    energy laws the plant's map-back margin (elsewhere +inf)."""
    n = len(network.nodes)
    port = jnp.full(n, jnp.inf).at[network._source_index].set(
        jax.vmap(lambda p, x: p.port_margin(x))(network.plant, y["x"])).at[
        network._bus_index].set(y["v"])
    mapm = jnp.full(n, jnp.inf)
    if (network.controlled and network.sources.controller.uses_energy_map
            and network.handover is None):
        mapm = mapm.at[network._source_index].set(
            jax.vmap(lambda p, x: p.map_margin(x))(network.plant, y["x"]))
    return port, mapm


class _Margin(eqx.Module):
    """A stop condition of a network's solve: a module (not a closure), so that a second
    run of a network of the same structure reuses the compiled solve."""

    network: "Network"
    map_tol: float
    which: int = eqx.field(static=True)  # 0: a node's voltage, 1: a source's map back

    def __call__(self, t, y, args, **kwargs):
        return jnp.any(_margins(self.network, y)[self.which] < self.map_tol)


def _events(network, map_tol):
    return {"port": _Margin(network, map_tol, 0), "map": _Margin(network, map_tol, 1)}


def _status(network, sol):
    """`(status, t_end, node)` of a solve saved with `SubSaveAt(ts)`, `SubSaveAt(t1)`."""
    status, t_end = solve_status(sol, {"port": Status.PORT_COLLAPSE,
                                       "map": Status.SINGULAR_CONTROL_MAP})
    port, mapm = _margins(network, jax.tree.map(lambda a: a[-1], sol.ys[1]))
    node = jnp.where(status == Status.PORT_COLLAPSE, jnp.argmin(port),
                     jnp.where(status == Status.SINGULAR_CONTROL_MAP, jnp.argmin(mapm), -1))
    return status, t_end, node


@eqx.filter_jit
def _simulate_sampled(network, y0, solver, controller, t0, t1, comm, max_steps, m, map_tol,
                      adjoint, dt0):
    # jitted as a whole (with the period count static) so that a second run of a network
    # of the same structure reuses the compiled scan
    n = max(1, int(np.ceil((t1 - t0) / comm.period - 1e-9)))
    grid = jnp.minimum(t0 + jnp.arange(n + 1) * comm.period, t1)
    if comm.on_events:  # a message at each edge of a trip window and at its ramp's end
        edges = jnp.concatenate([network.trip_start, network.trip_end])
        ev = jnp.concatenate([edges, edges + jnp.concatenate([network.trip_ramp] * 2)])
        ev = jnp.clip(jnp.where(jnp.isfinite(ev), ev, t1), t0, t1)
        grid = jnp.sort(jnp.concatenate([grid, ev]))
        n = n + ev.shape[0]
    frac = jnp.arange(1, m + 1) / m
    keys = _STATS

    def period(carry, k):
        y, result, stats, status, t_stop, node = carry
        ok = status == Status.OK
        t0 = grid[k]
        t_end = jnp.where(ok, grid[k + 1], t0)  # after a failure: empty periods
        d = network.draw_rates(t0, y, network.source_inputs(t0, y))
        held = d if comm.extrapolate else eqx.tree_at(lambda d: d.t0, d, jnp.full((), jnp.nan))
        sol = _solve(network, held, True, solver, t0, t_end, dt0, y,
                     dfx.SaveAt(subs=[dfx.SubSaveAt(ts=t0 + frac * (t_end - t0)),
                                      dfx.SubSaveAt(t1=True)]),
                     controller, max_steps, map_tol, adjoint)
        st, te, nd = _status(network, sol)
        good = ok & (st == Status.OK)
        result = dfx.RESULTS.where(ok, sol.result, result)
        status, t_stop, node = (jnp.where(ok, st, status), jnp.where(ok, te, t_stop),
                                jnp.where(ok, nd, node))
        stats = {k: stats[k] + sol.stats[k] for k in keys}
        saved = jax.tree.map(lambda a: jnp.where(good, a, jnp.nan), sol.ys[0])
        y1 = jax.tree.map(lambda a, b: jnp.where(good, a[-1], b), sol.ys[0], y)
        held_m = jax.tree.map(lambda a: jnp.broadcast_to(a, (m,) + a.shape), held)
        return (y1, result, stats, status, t_stop, node), (saved, held_m)

    zero = jnp.zeros((), int)
    init = (y0, dfx.RESULTS.successful, {k: zero for k in keys}, jnp.asarray(Status.OK),
            jnp.asarray(t1, float), jnp.asarray(-1))
    (_, result, stats, status, t_stop, node), (ys, held) = jax.lax.scan(period, init,
                                                                        jnp.arange(n))
    flat = lambda a: a.reshape((n * m,) + a.shape[2:])  # noqa: E731
    ys = jax.tree.map(lambda a0, a: jnp.concatenate([a0[None], flat(a)]), y0, ys)
    d0 = network.draw_rates(t0, y0, network.source_inputs(t0, y0))
    held = jax.tree.map(lambda a0, a: jnp.concatenate([jnp.asarray(a0, float)[None], flat(a)]),
                        eqx.tree_at(lambda d: d.t0, d0, jnp.full((), jnp.nan)) if not comm.extrapolate else d0,
                        held)
    ts = jnp.concatenate([grid[:1], (grid[:-1, None] + frac * jnp.diff(grid)[:, None]).ravel()])
    return NetworkSolution(ts, ys, result, stats, status, t_stop, node, held)
