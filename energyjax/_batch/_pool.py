r"""A batch of adaptive solves with no idle lanes: finished samples retire and the
freed lane takes the next sample.

Under `jax.vmap`, diffrax's step loop runs every sample of a batch until the batch's
slowest one ends; a finished sample's lane keeps computing steps that are thrown away.
On the benchmark scenario (chunks of 64-128 profiles, rtol 1e-6) the mean over the max
of the step counts in a chunk is 0.80-0.82: a fifth of the work is idle.

`pooled_solve` runs its own step loop over `lanes` lanes. It uses the solver's
`step`, the step-size controller's `init` and `adapt_step_size` and the solver's
dense interpolation exactly as `diffrax.diffeqsolve` does, and does the same
book-keeping (the clip to `t1`, NaN errors as inf, results, step counts, saves at
`ts`, the state at the end, boolean events checked after every step and at `t0`). A
lane whose sample has ended writes that sample's results into the batch's output
and loads the next unsolved sample. The loop ends when every sample has ended, so
the idle work is only the tail, when fewer samples than lanes are left.

Each lane's arithmetic is that of the sample solved alone, so the results are those
of `vmap(diffeqsolve)` with the same steps and statuses, to round-off (XLA fuses
the two programs differently). Only boolean events (which end the solve at the end
of the step) are supported: a real-valued event's root find is not. Forward-mode
derivatives pass through the loop; reverse mode does not (it is a `while_loop` of
unknown length).
"""

import diffrax as dfx
import equinox as eqx
import equinox.internal as eqxi
import jax
import jax.numpy as jnp
RESULTS = dfx.RESULTS

# What this loop copies of diffrax's own (`diffrax._integrate`, `diffrax._solution`),
# written against the diffrax versions that pyproject.toml admits; tests/test_pool.py
# checks that a lane takes diffeqsolve's steps and gives its values.


def is_successful(result):
    """diffrax's `is_successful`: the solve has not (yet) ended in a failure or event."""
    return result == RESULTS.successful


def is_okay(result):
    """diffrax's `is_okay`: successful, or ended by an event."""
    return is_successful(result) | (result == RESULTS.event_occurred)


class PooledSolution(eqx.Module):
    """What `energyjax`'s packaging reads of a `diffrax.Solution` for one sample saved
    at `SaveAt(subs=[SubSaveAt(ts=ts), SubSaveAt(t1=True)])`: `ys = (at ts, at the
    end)`, `ts = (ts, (t_end,))`, `result`, `stats` (step counts) and `event_mask`."""

    ys: tuple
    ts: tuple
    result: RESULTS
    stats: dict
    event_mask: dict | None


SAVES_PER_PASS = 8  # save times interpolated per lane in one pass of a step's save loop


def _results(values):
    """A `RESULTS` item holding the integer codes `values`."""
    return jax.tree.map(lambda _: values, RESULTS.successful)


def _clip_to_end(tprev, tnext, t1, floor, keep):
    # diffrax's `_clip_to_end`: within 100 ulp of t1 the step goes to t1 exactly.
    tclip = jnp.where(keep, t1, tprev + 0.5 * (t1 - tprev))
    return jnp.where(tnext > floor, tclip, tnext)


def _event_masks(events, p, t, y):
    """diffrax's boolean event masks at (t, y): the first true condition (in the
    events' tree order) only, and whether any is true."""
    names = sorted(events)
    masks, had = {}, jnp.array(False)
    for name in names:
        value = jnp.asarray(events[name](p, t, y))
        if value.dtype != jnp.bool_:
            raise TypeError(f"pooled_solve supports boolean events only; {name!r} returned "
                            f"{value.dtype}")
        masks[name] = value & ~had
        had = had | value
    return masks, had


def pooled_solve(vector_field, batched, shared, y0s, t0, t1, ts, *, solver, controller, dt0,
                 max_steps, events=None, lanes=64):
    """Solve `n` initial-value problems, `lanes` at a time, refilling lanes as samples end.

    **Arguments:**

    - `vector_field(p)`: the vector field `f(t, y, args)` of sample parameters `p`,
      where `p = eqx.combine(batched_i, shared)` (`batched_i` if `shared` is `None`)
      and `batched_i` is sample `i` of `batched` (every array leaf of `batched` has
      the leading batch axis).
    - `y0s`: the initial states, leading axis `n` on every leaf.
    - `t0`, `t1`, `ts`: the span and the save times, shared by the batch.
    - `solver`, `controller` (an adaptive step-size controller), `dt0`, `max_steps`:
      as for `diffrax.diffeqsolve`.
    - `events`: a dict of boolean conditions `cond(p, t, y)`; the solve of a sample
      ends at the end of the step after which one holds (`RESULTS.event_occurred`).
    - `lanes`: how many samples are integrated at once (at most `n`).

    **Returns:** a `PooledSolution` with a leading batch axis.
    """
    events = dict(events or {})
    leaves = jax.tree.leaves(y0s)
    n = leaves[0].shape[0]
    n_lanes = max(1, min(int(lanes), n))
    ts = jnp.asarray(ts)
    n_ts = ts.shape[0]
    t0 = jnp.asarray(t0, dtype=ts.dtype)
    t1 = jnp.asarray(t1, dtype=ts.dtype)
    floor = t1
    for _ in range(100):
        floor = eqxi.prevbefore(floor)
    controller = controller.wrap(1)
    wide = min(SAVES_PER_PASS, n_ts)

    def params(b):
        return b if shared is None else eqx.combine(b, shared)

    def terms_of(b):
        return dfx.ODETerm(vector_field(params(b)))

    def sample(i):
        return jax.tree.map(lambda a: a[i], batched)

    error_order = solver.error_order(terms_of(sample(0)))

    def start(b, y0):
        terms = terms_of(b)
        tnext, cstate = controller.init(terms, t0, t1, y0, dt0, None, solver.func, error_order)
        tnext = jnp.minimum(tnext, t1)
        sstate = solver.init(terms, t0, tnext, y0, None)
        masks, had = _event_masks(events, params(b), t0, y0)
        result = RESULTS.where(had, RESULTS.event_occurred, RESULTS.successful)
        return dict(tnext=tnext, cstate=cstate, sstate=sstate, mask=masks, result=result)

    first = jax.vmap(start)(batched, y0s)

    def load(i):
        """The lane state of sample `i` before its first step."""
        take = jax.tree.map(lambda a: a[i], first)
        zero = jnp.zeros_like(i)
        return dict(sid=i, p=sample(i), tprev=jnp.full(i.shape, t0), tnext=take["tnext"],
                    y=jax.tree.map(lambda a: a[i], y0s), cstate=take["cstate"],
                    sstate=take["sstate"], made_jump=jnp.zeros(i.shape, bool),
                    result=take["result"], mask=take["mask"], num_steps=zero,
                    num_accepted=zero, num_rejected=zero, save_index=zero)

    def advance(b, lane):
        """One step of one lane, as diffrax's loop body takes it."""
        terms = terms_of(b)
        tprev, tnext, y = lane["tprev"], lane["tnext"], lane["y"]
        y1, y_error, dense, sstate, solver_result = solver.step(
            terms, tprev, tnext, y, None, lane["sstate"], lane["made_jump"])
        y_error = jax.tree.map(lambda x: jnp.where(jnp.isnan(x), jnp.inf, x), y_error)
        keep, tp, tn, made_jump, cstate, controller_result = controller.adapt_step_size(
            tprev, tnext, y, y1, None, y_error, error_order, lane["cstate"])
        tp = jnp.minimum(tp, t1)
        tn = _clip_to_end(tp, tn, t1, floor, keep)

        def kept(a, b_):
            return jnp.where(keep, a, b_)

        y = jax.tree.map(kept, y1, y)
        sstate = jax.tree.map(kept, sstate, lane["sstate"])
        made_jump = jnp.where(keep, made_jump, lane["made_jump"])
        solver_result = RESULTS.where(keep, solver_result, RESULTS.successful)
        result = lane["result"]
        result = RESULTS.where(is_okay(result), solver_result, result)
        result = RESULTS.where(is_okay(result), controller_result, result)
        masks, had = _event_masks(events, params(b), tp, y)
        result = RESULTS.where(had, RESULTS.event_occurred, result)
        new = dict(lane, tprev=tp, tnext=tn, y=y, cstate=cstate, sstate=sstate,
                   made_jump=made_jump, result=result, mask=masks,
                   num_steps=lane["num_steps"] + 1,
                   num_accepted=lane["num_accepted"] + jnp.where(keep, 1, 0),
                   num_rejected=lane["num_rejected"] + jnp.where(keep, 0, 1))
        return new, keep, dense

    def interpolate(tprev, tnext, dense, t):
        return solver.interpolation_cls(t0=tprev, t1=tnext, **dense).evaluate(t)

    def running(lane):
        return (lane["tprev"] < t1) & is_successful(lane["result"]) & (
            lane["num_steps"] < max_steps)

    y_struct = jax.tree.map(lambda a: a[0], y0s)
    out = dict(
        ys=jax.tree.map(lambda a: jnp.full((n, n_ts) + a.shape, jnp.inf, a.dtype), y_struct),
        y_end=jax.tree.map(lambda a: jnp.zeros((n,) + a.shape, a.dtype), y_struct),
        t_end=jnp.zeros(n, ts.dtype),
        result=jnp.zeros(n, RESULTS.successful._value.dtype),
        stats=jnp.zeros((n, 3), jnp.asarray(0).dtype),
        mask={k: jnp.zeros(n, bool) for k in events},
    )

    def step_all(carry):
        lanes_, out_, next_sid, active = carry
        t_lo, t_hi = lanes_["tprev"], lanes_["tnext"]  # the step about to be taken
        was_running = active & running(lanes_)
        # each lane carries its sample's parameters (loaded with it, not gathered per step)
        new, keep, dense = jax.vmap(advance)(lanes_["p"], lanes_)
        lanes_ = jax.tree.map(
            lambda a, o: jnp.where(was_running.reshape((-1,) + (1,) * (a.ndim - 1)), a, o),
            new, lanes_)

        # saves at ts inside the accepted step [tprev, tnext] just taken
        saving = was_running & keep

        def pending(ks):
            """Whether the save times `ks` (lanes first) are due in this step, and their
            slots."""
            slot = jnp.minimum(ks, n_ts - 1)
            return saving[:, None] & (ks < n_ts) & (ts[slot] <= t_hi[:, None]), slot

        def save_cond(c):
            return jnp.any(pending(c[0][:, None])[0])

        def save_body(c):
            # the next `wide` save times of every lane at once (a prefix of them due, as
            # ts increase): one pass where a loose step spans several save times
            index, ys = c
            due, slot = pending(index[:, None] + jnp.arange(wide))
            value = jax.vmap(lambda a, b_, d, t: jax.vmap(
                lambda tt: interpolate(a, b_, d, tt))(t))(t_lo, t_hi, dense, ts[slot])
            row = jnp.where(due, lanes_["sid"][:, None], n)  # out of range: dropped
            ys = jax.tree.map(lambda o, v: o.at[row, slot].set(v, mode="drop"), ys, value)
            return index + jnp.sum(due, axis=1), ys

        index, ys = jax.lax.while_loop(save_cond, save_body, (lanes_["save_index"], out_["ys"]))
        lanes_ = dict(lanes_, save_index=index)

        # retire the samples that have ended, then refill their lanes: only on the steps
        # where some lane ended (about one in lanes / steps per sample), not on every step
        done = active & ~running(lanes_)
        out_ = dict(out_, ys=ys)
        return jax.lax.cond(jnp.any(done), retire, lambda *a: a[:4],
                            lanes_, out_, next_sid, active, done)

    def retire(lanes_, out_, next_sid, active, done):
        out_of_steps = (lanes_["tprev"] < t1) & is_successful(lanes_["result"]) & (
            lanes_["num_steps"] >= max_steps)
        result = jnp.where(out_of_steps, RESULTS.max_steps_reached._value,
                           lanes_["result"]._value)
        row = jnp.where(done, lanes_["sid"], n)

        def put(o, v):
            return o.at[row].set(v, mode="drop")

        out_ = dict(
            ys=out_["ys"],
            y_end=jax.tree.map(put, out_["y_end"], lanes_["y"]),
            t_end=put(out_["t_end"], lanes_["tprev"]),
            result=put(out_["result"], result),
            stats=put(out_["stats"], jnp.stack(
                [lanes_["num_steps"], lanes_["num_accepted"], lanes_["num_rejected"]], -1)),
            mask={k: put(out_["mask"][k], lanes_["mask"][k]) for k in events},
        )
        rank = jnp.cumsum(done) - 1
        new_sid = next_sid + rank
        fresh = done & (new_sid < n)
        loaded = load(jnp.where(fresh, new_sid, 0))
        lanes_ = jax.tree.map(
            lambda a, o: jnp.where(fresh.reshape((-1,) + (1,) * (a.ndim - 1)), a, o),
            loaded, lanes_)
        active = (active & ~done) | fresh
        return lanes_, out_, next_sid + jnp.sum(done), active

    lanes0 = load(jnp.arange(n_lanes))
    carry = (lanes0, out, jnp.asarray(n_lanes), jnp.ones(n_lanes, bool))
    _, out, _, _ = jax.lax.while_loop(lambda c: jnp.any(c[3]), step_all, carry)

    stats = {"num_steps": out["stats"][:, 0], "num_accepted_steps": out["stats"][:, 1],
             "num_rejected_steps": out["stats"][:, 2]}
    return PooledSolution(
        ys=(out["ys"], jax.tree.map(lambda a: a[:, None], out["y_end"])),
        ts=(jnp.broadcast_to(ts, (n, n_ts)), out["t_end"][:, None]),
        result=_results(out["result"]),
        stats=stats,
        event_mask=out["mask"] if events else None,
    )
