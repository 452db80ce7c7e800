r"""Forward sensitivities integrated with the state, in the same Rosenbrock steps.

`diffrax.ForwardMode` differentiates the solver's internals: the tangent of a
Rosenbrock step carries a tangent through the Jacobian's jvps (second derivatives of
the closed loop, one per state and parameter), through the factorisation of
$W = I/(h\gamma) - J$, the stage solves, the error estimate and the step-size
controller. `ForwardSensitivity` integrates the sensitivity equations
$\dot S = J S + \partial f/\partial\theta$ instead, as extra states of the same
solve (the augmented system $z = (y, S)$), with the steps chosen on $y$ alone:

- the augmented Jacobian is block lower triangular,
  $\begin{pmatrix} J & 0 \\ M & J \end{pmatrix}$ with $M = \partial(J S +
  f_\theta)/\partial y$, so every stage of $S$ is solved with the step's one
  factorisation of $W$ (as CVODES's staggered sensitivities reuse the Newton matrix);
- $M$ comes with $J$ from the step's $n + 1$ jvps, and the stages' rates of $S$ from
  one jvp of the vector field at each stage point;
- the steps, and so the state's trajectory, are those of the solve without
  sensitivities: the step-size controller sees only $y$.

With the exact $M$ this is the Rosenbrock method applied to the augmented system,
which is the derivative of the state's discrete solution at the steps taken.
`diffrax.ForwardMode` computes the same derivative (its step-size controller holds
the step sizes' tangents at zero), so the two agree to round-off; what differs is
the cost. Under `jax.vmap` over tangents (`jax.jacfwd`, a vmapped `jax.jvp`: one
direction per parameter) every direction is integrated in one solve whose state's
part, the Jacobian and the factorisation are computed once; differentiating the
solver's internals also carries each direction through the factorisation, the stage
solves and the step-size control.

Used through `ej.simulate(..., adjoint=ej.ForwardSensitivity())`: the solve is a
`jax.custom_jvp` in the closed loop and its initial state, so `jax.jvp` and
`jax.jacfwd` of anything computed from the solution use it (under `vmap` over the
tangents the state's part of the solve stays unbatched).
"""

import diffrax as dfx
import equinox as eqx
import jax
import jax.numpy as jnp

from ._fail_fast import InnerTolerances


class Sens(eqx.Module):
    """The augmented state: `y` and its tangent `s` (the same structure)."""

    y: object
    s: object


class ForwardSensitivity(dfx.AbstractAdjoint):
    """Forward-mode derivatives of `ej.simulate` from sensitivity equations integrated
    with the state in the same Rosenbrock steps (see the module docs). Needs a dense
    Rosenbrock solver (`Rodas3P`, `Rodas4`, `Rodas5`: the default) and one solve phase
    (not exact-sign SMC, not the exact sampled loop `Digital(exact=True)`). Forward mode
    only (`jax.jvp`, `jax.jacfwd`): `jax.grad` through it fails, JAX saying that
    "linearization failed to produce known values" (the tangent solve is a loop it cannot
    transpose); reverse mode takes `diffrax.RecursiveCheckpointAdjoint()`."""

    def loop(self, **kwargs):
        raise TypeError("ForwardSensitivity is energyjax's: pass it to ej.simulate(..., "
                        "adjoint=ej.ForwardSensitivity()), not to diffrax.diffeqsolve")

    @staticmethod
    def refusal(*, solver=None, controller=None, digital=None):
        """Why a closed loop's solve cannot take `ForwardSensitivity` (a sentence), or
        `None` where it can: `solver` (`None`: the default Rodas5), `controller` and
        `digital` as given to `ej.simulate`."""
        from ._closed_loop import _exact_sign
        from ._solvers import AbstractRosenbrock  # circular: the solvers import Sens

        if solver is not None and not isinstance(solver, AbstractRosenbrock):
            return (f"it integrates the sensitivities in a Rosenbrock solver's steps "
                    f"(ej.Rodas5, Rodas4, Rodas3P), got solver={type(solver).__name__}: "
                    f"use diffrax.ForwardMode() there")
        if solver is not None and solver.sparsity is not None:
            return ("it needs a dense Rosenbrock solver (sparsity=None); a sparse solve "
                    "takes diffrax.ForwardMode() or RecursiveCheckpointAdjoint()")
        if controller is not None and _exact_sign(controller):
            return ("it integrates one solve phase: exact-sign SMC (a reaching and a "
                    "sliding phase) takes diffrax.ForwardMode()")
        if digital is not None and digital.exact:
            return ("it integrates one solve: the exact sampled loop (Digital(exact=True)) "
                    "solves one per period and takes diffrax.ForwardMode()")
        return None


class _SensTerm(dfx.AbstractTerm):
    """The augmented vector field: `Sens(f, ḟ)`, ḟ the tangent of the loop's vector
    field along the state's tangent and the loop's (its parameters')."""

    loop: object
    loop_dot: object

    def vf(self, t, y, args):
        # The tangents carry a leading axis, one entry per direction: one jvp each,
        # the vector field's value once.
        def along(loop_dot, s):
            return eqx.filter_jvp(lambda lp, x: lp.vector_field(t, x, args),
                                  (self.loop, y.y), (loop_dot, s))

        f, f_dot = jax.vmap(along, out_axes=(None, 0))(self.loop_dot, y.s)
        return Sens(f, f_dot)

    def contr(self, t0, t1, **kwargs):
        return t1 - t0

    def prod(self, vf, control):
        return jax.tree.map(lambda v: v * control, vf)


class _OnPrimal(InnerTolerances, dfx.AbstractAdaptiveStepSizeController):
    """`inner`, deciding on the state's part of an augmented state alone."""

    inner: dfx.AbstractStepSizeController
    term: dfx.AbstractTerm  # the state's own vector field, for the first step's choice

    def wrap(self, direction):
        return _OnPrimal(self.inner.wrap(direction), self.term)

    def init(self, terms, t0, t1, y0, dt0, args, func, error_order):
        def primal_func(_, t, y, a):
            return self.term.vf(t, y, a)

        return self.inner.init(self.term, t0, t1, y0.y, dt0, args, primal_func, error_order)

    def adapt_step_size(self, t0, t1, y0, y1_candidate, args, y_error, error_order,
                        controller_state):
        return self.inner.adapt_step_size(t0, t1, y0.y, y1_candidate.y, args, y_error.y,
                                          error_order, controller_state)


def _zeros_where_none(tangent, primal):
    return jax.tree.map(lambda t, p: jnp.zeros_like(p) if t is None else t, tangent, primal,
                        is_leaf=lambda x: x is None)


class SolveRun(eqx.Module):
    """One diffrax solve of a closed loop, every argument but the loop and its initial
    state fixed: `conds` are the (boolean) stop conditions `cond(loop, t, y)`."""

    solver: dfx.AbstractSolver
    controller: dfx.AbstractStepSizeController
    t0: jnp.ndarray
    t1: jnp.ndarray
    dt0: jnp.ndarray | None
    saveat: dfx.SaveAt
    max_steps: int = eqx.field(static=True)
    conds: dict = eqx.field(static=True)

    def __call__(self, loop, term, y0, sens=False):
        """`term` from `y0` (with `sens`, the augmented `Sens` state, its steps chosen on
        the state's part by the loop's own vector field)."""
        controller = (_OnPrimal(self.controller, dfx.ODETerm(loop.vector_field)) if sens
                      else self.controller)

        def state(y):
            return y.y if sens else y

        event = None
        if self.conds:
            event = dfx.Event({k: (lambda t, y, args, c=c, **kw: c(loop, t, state(y)))
                               for k, c in self.conds.items()})
        return dfx.diffeqsolve(term, self.solver, self.t0, self.t1, self.dt0, y0,
                               saveat=self.saveat, stepsize_controller=controller,
                               max_steps=self.max_steps, event=event, throw=False,
                               adjoint=dfx.ForwardMode())


@eqx.filter_custom_jvp
def sensitive_solve(loop, y0, *, run):
    """`run` on the loop's own vector field; its jvp integrates the sensitivities with
    the state (see the module docs)."""
    return run(loop, dfx.ODETerm(loop.vector_field), y0)


def _augmented(loop, loop_dot, y0, y0_dot, run):
    """The solve of the state and `P` tangents (leading axis of every leaf of `loop_dot`
    and `y0_dot`): `(primal solution, tangents of its saved states)`, the tangents with
    the direction's axis first."""
    sol = run(loop, _SensTerm(loop, loop_dot), Sens(y0, y0_dot), sens=True)
    is_sens = lambda x: isinstance(x, Sens)  # noqa: E731
    primal = eqx.tree_at(lambda s: s.ys, sol,
                         jax.tree.map(lambda z: z.y, sol.ys, is_leaf=is_sens))
    # saved as (save, direction, ...): directions first
    tangent_ys = jax.tree.map(lambda z: jax.tree.map(lambda a: jnp.moveaxis(a, 1, 0), z.s),
                              sol.ys, is_leaf=is_sens)
    return primal, tangent_ys


def _one_direction(dynamic, static):
    loop, loop_dot, y0, y0_dot, run = eqx.combine(dynamic, static)
    add = lambda a: a[None]  # noqa: E731
    primal, t_ys = _augmented(loop, jax.tree.map(add, loop_dot), y0,
                              jax.tree.map(add, y0_dot), run)
    return primal, jax.tree.map(lambda a: a[0], t_ys)


def _tangent_solve(dynamic, static):
    """One tangent; under `vmap` over the tangents alone (`jax.jacfwd`, a vmapped
    `jax.jvp`), all of them in one solve whose state's part is computed once."""

    @jax.custom_batching.custom_vmap
    def solve(dynamic):
        return _one_direction(dynamic, static)

    @solve.def_vmap
    def rule(axis_size, in_batched, dynamic):
        loop_b, loop_dot_b, y0_b, y0_dot_b, run_b = in_batched[0]
        if any(jax.tree.leaves((loop_b, y0_b, run_b))):
            # the state itself is batched: no sharing to exploit
            axes = jax.tree.map(lambda b: 0 if b else None, in_batched[0])
            out = jax.vmap(lambda d: _one_direction(d, static), in_axes=(axes,))(dynamic)
            return out, jax.tree.map(lambda _: True, out)
        loop, loop_dot, y0, y0_dot, run = dynamic

        def spread(a, batched):
            return a if batched else jnp.broadcast_to(a, (axis_size,) + a.shape)

        dynamic = (loop, jax.tree.map(spread, loop_dot, loop_dot_b), y0,
                   jax.tree.map(spread, y0_dot, y0_dot_b), run)
        primal, t_ys = _augmented(*eqx.combine(dynamic, static))
        return (primal, t_ys), (jax.tree.map(lambda _: False, primal),
                                jax.tree.map(lambda _: True, t_ys))

    return solve(dynamic)


@sensitive_solve.def_jvp
def _sensitive_solve_jvp(primals, tangents, *, run):
    loop, y0 = primals
    loop_dot, y0_dot = tangents
    y0_dot = jax.tree.map(jnp.zeros_like, y0) if y0_dot is None else _zeros_where_none(
        y0_dot, y0)
    dynamic, static = eqx.partition((loop, loop_dot, y0, y0_dot, run), eqx.is_array)
    primal, tangent_ys = _tangent_solve(dynamic, static)
    tangent = jax.tree.map(lambda a: jnp.zeros_like(a) if eqx.is_inexact_array(a) else None,
                           primal)
    tangent = eqx.tree_at(lambda s: s.ys, tangent, tangent_ys, is_leaf=lambda x: x is None)
    return primal, tangent
