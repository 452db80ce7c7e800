"""Gradient tuning against derivative-free optimisers on the same batch cost.

    python benchmarks/tuning_baselines.py [--experiment rlc-constant] [--controller fblc]
        [--n 64] [--budget 300] [--out benchmarks/results/tuning_baselines.json]

One preset of `energyjax tune` (its training profiles, seed 0, the default weights and
gain bounds, the same parametrisation θ of the gains), one device. Every method
minimises the *training* batch cost J(θ) (`tuning.batch_cost`); each is charged in
forward-equivalent evaluations: one value is 1, one value and gradient
(`tuning.batch_value_and_grad` in the problem's default gradient mode, recorded as
`gradient_mode`) is the ratio of their wall times measured here, in interleaved rounds. energyjax's own loop also evaluates the validation
cost at every trial point (charged as 1 more; the others do not need it), and a
backtracked trial by value first (its gradient only once it is accepted).

Methods: energyjax's `tune` with L-BFGS (`tuning.lbfgs`, backtracking with Armijo
descent) and with Adam (as the CLI runs it); `tuning.tune_global` with its defaults
(design seeds 0 and 1: the start and a Latin hypercube of 4 candidates per gain, at least
8, each charged one forward pass; the best two screened by three L-BFGS iterations each,
the lower one refined to convergence, each polish validated once where it ends); SciPy's L-BFGS-B with energyjax's gradient;
SciPy's Nelder–Mead (initial simplex: θ0 plus a unit step per coordinate); CMA-ES
(`cma`, σ0 = 1, seeds 0 and 1; skipped if `cma` is not installed, extra `bench`); evosax's
CMA-ES (σ0 = 1, the same population size, keys 0 and 1; skipped if `evosax` is not
installed, extra `bench`);
random search (θ uniform in the box where the gains span their bounds, seed 0).

Reported per method: the best J found, the forward-equivalent evaluations and the wall
time to come within 1 % of the best J any method found, and the gains there.

`--schedule G`: many parameters. A gain schedule over the load: the training profiles are
split into G equal-count bands of their base load P0, each band with its own (K1, K2), so
2G parameters; J is the mean cost over all profiles, each under its band's gains. The
gradient is forward mode with two tangents per sample (a sample depends on its own band's
two gains only), so one value and gradient costs the same few forward passes for any G;
reverse mode (adjoint with checkpointing) would be the choice where every sample depends on
every parameter. Methods: SciPy L-BFGS-B with that gradient, CMA-ES, Nelder–Mead, and
`tuning.tune_global` with its defaults (design seeds 0 and 1) on the schedule as an
ordinary tuning problem (`ScheduledProblem`: the tuner does not know the structure, and
its gradient is the default's for 2G parameters, reverse mode above 5), charged its own
measured ratio; validated on the validation profiles under the same bands.
"""

import argparse
import dataclasses
import math
import os
import platform
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import energyjax as ej
from energyjax import tuning as tn
from energyjax.io import dumps
from energyjax.experiments.configs import TuneConfig
from energyjax.experiments.tune import build


@eqx.filter_jit
def schedule_cost(problem, theta, profiles, bands):
    """The batch cost with gains `theta[band]` (shape (G, 2)) per sample."""
    def one(profile, band):
        return problem.sample_cost(theta[band], profile)
    costs, terms, status = ej.chunked_vmap(one, problem.chunk_size)(profiles, bands)
    return tn.BatchCost.from_samples(costs, terms, status)


@eqx.filter_jit
def schedule_value_and_grad(problem, theta, profiles, bands):
    """Value and gradient in all 2G parameters: per sample, forward mode along its own
    band's two gains, scattered into the (G, 2) gradient."""
    basis = jnp.eye(theta.shape[1], dtype=theta.dtype)

    def one(profile, band):
        def f(th):
            c, terms, status = problem.sample_cost(th, profile)
            return c, (terms, status)
        c, dc, (terms, status) = jax.vmap(
            lambda v: jax.jvp(f, (theta[band],), (v,), has_aux=True))(basis)
        return c[0], dc, jax.tree.map(lambda a: a[0], terms), status[0]

    costs, jac, terms, status = ej.chunked_vmap(one, problem.chunk_size)(profiles, bands)
    n = costs.shape[0]
    full = jnp.zeros((n,) + theta.shape, theta.dtype).at[jnp.arange(n), bands].set(jac)
    return tn.BatchCost.from_samples(costs, terms, status, jac=full.reshape(n, -1))


class Scheduled:
    """`problem` with its gains scheduled over G load bands: the same interface as the
    plain problem for `Counted` (θ flat, 2G long)."""

    def __init__(self, problem, train, G):
        self.problem, self.G = problem, G
        P0 = np.asarray(train.params["P0"])
        edges = np.quantile(P0, np.linspace(0, 1, G + 1)[1:-1])
        self.bands = jnp.asarray(np.searchsorted(edges, P0), jnp.int32)
        self.gain_map = self
        self.gain_names = tuple(f"{n}[{g}]" for g in range(G) for n in problem.gain_names)

    def to_gains(self, theta):
        return jax.vmap(self.problem.gain_map.to_gains)(jnp.reshape(theta, (self.G, -1))
                                                        ).ravel()

    def value(self, theta, train):
        return schedule_cost(self.problem, jnp.reshape(theta, (self.G, -1)), train,
                             self.bands)

    def value_and_grad(self, theta, train):
        return schedule_value_and_grad(self.problem, jnp.reshape(theta, (self.G, -1)), train,
                                       self.bands)


class ScheduledProblem(eqx.Module):
    """The same schedule as a tuning problem that `tuning.tune_global` takes: θ flat,
    2G long, under the problem's gain map tiled over the bands; each profile's band is its
    `params["band"]` (`banded`). Its gradient is the default's for 2G > 5 parameters,
    reverse mode (`tuning.SENSITIVITY_MAX_PARAMETERS`): the tuner sees an ordinary
    problem and does not know that a sample depends on two of the parameters only."""

    problem: tn.TuningProblem
    gain_map: tn.GainMap
    G: int = eqx.field(static=True)

    def __init__(self, problem, G):
        gm = problem.gain_map
        names = tuple(f"{n}[{g}]" for g in range(G) for n in problem.gain_names)
        tile = (lambda b: None if b is None else jnp.tile(b, G))
        self.problem, self.G = problem, G
        self.gain_map = tn.GainMap(names, tile(gm.lower), tile(gm.upper),
                                   projected=gm.projected)

    gain_names = property(lambda self: self.gain_map.names)
    chunk_size = property(lambda self: self.problem.chunk_size)
    devices = property(lambda self: self.problem.devices)
    risk = property(lambda self: self.problem.risk)

    @property
    def gradient_mode(self):
        """The problem's own choice, made for the schedule's parameters."""
        return eqx.tree_at(lambda p: p.gain_map, self.problem, self.gain_map).gradient_mode

    def gains(self):
        return jnp.tile(self.problem.gains(), self.G)

    def sample_cost(self, theta, profile, adjoint=None):
        th = jnp.reshape(theta, (self.G, -1))[profile.params["band"]]
        return self.problem.sample_cost(th, profile, adjoint=adjoint)


def banded(profiles, edges):
    """`profiles` with each one's band of base load (`edges`: the bands' inner edges in
    P0) in `params["band"]`."""
    band = np.searchsorted(edges, np.asarray(profiles.params["P0"])).astype(np.int32)
    return eqx.tree_at(lambda p: p.params, profiles, dict(profiles.params, band=band))


class Counted:
    """J(θ) and ∇J(θ) on the training batch, counting forward-equivalent evaluations
    and recording (evaluations, wall, J, gains) after each call."""

    def __init__(self, problem, train, grad_cost):
        self.problem, self.train, self.grad_cost = problem, train, grad_cost
        self.evals, self.trace, self.start = 0.0, [], time.perf_counter()

    def _record(self, theta, J):
        gains = np.asarray(self.problem.gain_map.to_gains(jnp.asarray(theta)))
        self.trace.append((self.evals, time.perf_counter() - self.start, J, gains.tolist()))

    def value(self, theta):
        if isinstance(self.problem, Scheduled):
            out = self.problem.value(jnp.asarray(theta, float), self.train)
        else:
            out = tn.batch_cost(self.problem, jnp.asarray(theta, float), self.train)
        J = float(out.cost)
        self.evals += 1
        self._record(theta, J)
        return J if math.isfinite(J) else 1e30

    def value_and_grad(self, theta):
        if isinstance(self.problem, Scheduled):
            out = self.problem.value_and_grad(jnp.asarray(theta, float), self.train)
        else:
            out = tn.batch_value_and_grad(self.problem, jnp.asarray(theta, float), self.train)
        J = float(out.cost)
        self.evals += self.grad_cost
        self._record(theta, J)
        if not math.isfinite(J):
            return 1e30, np.zeros(len(theta))
        return J, np.asarray(out.grad, float)


def wall_ratio(problem, theta, train, repeats=7):
    """Wall time of value+gradient over value, both compiled: timed in interleaved
    rounds, the median of the rounds' ratios (and the median times)."""
    fns = (tn.batch_cost, tn.batch_value_and_grad)
    for fn in fns:
        jax.block_until_ready(fn(problem, theta, train))  # compile
    ts = [[], []]
    for _ in range(repeats):
        for k, fn in enumerate(fns):
            t = time.perf_counter()
            jax.block_until_ready(fn(problem, theta, train))
            ts[k].append(time.perf_counter() - t)
    fwd, vg = np.asarray(ts[0]), np.asarray(ts[1])
    return float(np.median(vg / fwd)), float(np.median(fwd)), float(np.median(vg))


def run_tune(problem, train, val, optimizer, require_descent, budget_steps, grad_cost):
    """energyjax's loop, each iteration charged the batch passes its history row records:
    a value (train or validation) 1, a value and gradient `grad_cost` (a first trial:
    value+grad on train and a value on validation; a backtrack: two values, and the
    value+grad once accepted)."""
    start = time.perf_counter()
    trace = []
    ev = {"n": 0.0}

    def cb(row):
        ev["n"] += row["value_evals"] + grad_cost * row["grad_evals"]
        if row["accepted"]:
            trace.append((ev["n"], time.perf_counter() - start, row["train_cost"],
                          [row[n] for n in problem.gain_names]))
    opts = tn.TuneOptions(optimizer=optimizer, require_descent=require_descent,
                          max_steps=budget_steps, checkpoint_every=budget_steps)
    result = tn.tune(problem, train, val, options=opts, callback=cb)
    return trace, result.stop_reason


def run_global(problem, train, val, grad_cost, seed):
    """`tuning.tune_global` with its defaults (design `seed`): its design (the start and
    the candidates) charged one forward pass per candidate, all at once when the design
    returns; then each screen's and the refine's rows as `run_tune` charges them."""
    start = time.perf_counter()
    trace, ev = [], {"n": 0.0}
    gs = tn.GlobalStart(seed=seed)
    n_design = gs.size(len(problem.gain_names)) + gs.include_start

    def cb(row):
        if not trace:  # the first polish row: the design has returned
            ev["n"] = float(n_design)
        ev["n"] += row["value_evals"] + grad_cost * row["grad_evals"]
        if row["accepted"]:
            trace.append((ev["n"], time.perf_counter() - start, row["train_cost"],
                          [row[n] for n in problem.gain_names]))

    res = tn.tune_global(problem, train, val, start=gs, callback=cb)
    # the design's candidates, each known once the design returned
    design_wall = trace[0][1] if trace else time.perf_counter() - start
    first = [(float(n_design), design_wall, d["train_cost"], d["gains"])
             for d in res.design if d["train_cost"] is not None]
    note = "; ".join(f"{p['phase']} (candidate {p['candidate']}): {p['stop_reason']}"
                     for p in res.polished)
    phases = ", ".join(f"{k} {v if isinstance(v, int) else v['value_evals'] + grad_cost * v['grad_evals']:.1f}"
                       for k, v in res.phases.items())
    return first + trace, (f"{n_design - 1} candidates + start, {gs.polish} screens of "
                           f"{gs.screen_steps} iterations, then the refine ({note}); "
                           f"forward-pass equivalents per phase: {phases}")


def lbfgsb(c, theta0, budget, maxiter):
    """SciPy's L-BFGS-B on `c.value_and_grad` within `budget` forward equivalents."""
    import scipy.optimize as so

    r = so.minimize(c.value_and_grad, theta0, jac=True, method="L-BFGS-B",
                    options=dict(maxiter=maxiter, maxfun=max(10, int(budget / c.grad_cost))))
    print("L-BFGS-B done", r.fun, flush=True)
    return c.trace, str(r.message)


def nelder_mead(c, theta0, budget, **tolerances):
    """SciPy's Nelder–Mead on `c.value`, simplex θ0 plus a unit step per coordinate."""
    import scipy.optimize as so

    simplex = np.vstack([theta0] + [theta0 + np.eye(theta0.size)[i] for i in range(theta0.size)])
    r = so.minimize(c.value, theta0, method="Nelder-Mead",
                    options=dict(initial_simplex=simplex, maxfev=budget, **tolerances))
    print("Nelder-Mead done", r.fun, flush=True)
    return c.trace, str(r.message)


def cma_es(c, theta0, budget, seed):
    """CMA-ES (`cma`, σ0 = 1) on `c.value`; `seed` 0, 1, ... (cma's seed is seed + 1)."""
    import cma

    es = cma.CMAEvolutionStrategy(theta0.tolist(), 1.0,
                                  dict(seed=seed + 1, maxfevals=budget, verbose=-9))
    while not es.stop():
        xs = es.ask()
        es.tell(xs, [c.value(x) for x in xs])
    print(f"CMA-ES seed {seed} done", es.result.fbest, flush=True)
    return c.trace, str(dict(es.stop()))


def evosax_cma(c, theta0, budget, seed):
    """evosax's CMA-ES (σ0 = 1, the population of `cma`'s default, 4 + ⌊3 ln n⌋) on
    `c.value`, each member charged one forward pass; `seed` the JAX key's."""
    from evosax.algorithms import CMA_ES

    n = len(theta0)
    es = CMA_ES(population_size=4 + int(3 * np.log(n)), solution=jnp.zeros(n))
    params = es.default_params.replace(std_init=1.0)
    key, k = jax.random.split(jax.random.key(seed))
    state = es.init(k, jnp.asarray(theta0, float), params)
    best = math.inf
    while c.evals < budget:
        key, ka, kt = jax.random.split(key, 3)
        xs, state = es.ask(ka, state, params)
        f = [c.value(np.asarray(x)) for x in xs]
        best = min(best, min(f))
        state, _ = es.tell(kt, xs, jnp.asarray(f), state, params)
    print(f"evosax CMA-ES seed {seed} done", best, flush=True)
    return c.trace, f"{budget} evaluations, population {es.population_size}"


def have_evosax():
    try:
        import evosax  # noqa: F401
    except ImportError:
        return False
    return True


def have_cma():
    try:
        import cma  # noqa: F401
    except ImportError:
        return False
    return True


CMA_MISSING = "skipped: cma is not installed (pip install 'energyjax[bench]')"


def first_within(trace, target):
    best = math.inf
    for evals, wall, J, gains in trace:
        best = min(best, J)
        if J <= target:
            return dict(evals=evals, wall_s=wall, cost=J, gains=gains)
    return None


def improvements(traces):
    """Each trace thinned to the evaluations that lowered its best cost (and its last):
    what the 1 % counts are read from, small enough to keep."""
    out = {}
    for name, tr in traces.items():
        best, kept = math.inf, []
        for i, t in enumerate(tr):
            if t[2] < best or i == len(tr) - 1:
                best = min(best, t[2])
                kept.append(t)
        out[name] = kept
    return out


def report(traces, notes, names, args, extra):
    best = min(min(t[2] for t in tr) for tr in traces.values() if tr)
    rows = {}
    print(f"\nbest training cost found: {best:.6g}\n")
    print("| method | best J | forward-equivalent evaluations to 1 % of the best | "
          "wall [s] to 1 % | gains there | stop |")
    print("|---|---|---|---|---|---|")
    for name, tr in traces.items():
        hit = first_within(tr, best * 1.01)
        bestJ = min(t[2] for t in tr) if tr else math.nan
        rows[name] = dict(best=bestJ, within_1pct=hit, note=notes.get(name),
                          evaluations=tr[-1][0] if tr else 0)
        cell = ("not reached" if hit is None else f"{hit['evals']:.0f}")
        wall = "–" if hit is None else f"{hit['wall_s']:.1f}"
        gains = "–" if hit is None else ", ".join(f"{g:.4g}" for g in hit["gains"][:4]) + (
            ", ..." if len(hit["gains"]) > 4 else "")
        print(f"| {name} | {bestJ:.5g} | {cell} | {wall} | {gains} | {notes.get(name, '')} |")
    if args.out:
        os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
        with open(args.out, "w") as f:
            f.write(dumps(dict(
                experiment=args.experiment, controller=args.controller, n=args.n,
                deployable=bool(getattr(args, "deployable", False)),
                budget=args.budget, best=best, methods=rows, traces=improvements(traces),
                gain_names=list(names), **extra,
                machine=dict(platform=platform.platform(), cpus=os.cpu_count(),
                             devices=[str(d) for d in jax.devices()])), indent=1))
    return best, rows


def scheduled(args, problem, train, val=None):
    sp = Scheduled(problem, train, args.schedule)
    theta0 = np.tile(np.asarray(problem.gain_map.to_theta(problem.gains())), args.schedule)

    def timed(fn, repeats=3):
        jax.block_until_ready(fn(jnp.asarray(theta0), train))
        ts = []
        for _ in range(repeats):
            t = time.perf_counter()
            jax.block_until_ready(fn(jnp.asarray(theta0), train))
            ts.append(time.perf_counter() - t)
        return float(np.median(ts))
    t_fwd, t_vg = timed(sp.value), timed(sp.value_and_grad)
    ratio = t_vg / t_fwd
    print(f"schedule of {args.schedule} bands ({theta0.size} parameters): value {t_fwd:.3f} s, "
          f"value+grad {t_vg:.3f} s, ratio {ratio:.2f}", flush=True)
    traces, notes = {}, {}
    name = "SciPy L-BFGS-B (energyjax gradient)"
    traces[name], notes[name] = lbfgsb(Counted(sp, train, ratio), theta0, args.budget, 1000)
    if have_cma():
        name = "CMA-ES (cma, sigma0 1, seed 0)"
        traces[name], notes[name] = cma_es(Counted(sp, train, ratio), theta0, args.budget, 0)
    else:
        notes["CMA-ES"] = CMA_MISSING
    if getattr(args, "nelder_mead", True):
        name = "SciPy Nelder-Mead"
        traces[name], notes[name] = nelder_mead(Counted(sp, train, ratio), theta0, args.budget)
    extra = dict(schedule=args.schedule, value_s=t_fwd, value_and_grad_s=t_vg, ratio=ratio)
    if val is not None:
        # the default tuner on the same schedule as an ordinary problem (its gradient
        # the default's for 2G parameters), charged its own measured ratio
        stp = ScheduledProblem(problem, args.schedule)
        edges = np.quantile(np.asarray(train.params["P0"]),
                            np.linspace(0, 1, args.schedule + 1)[1:-1])
        btrain, bval = banded(train, edges), banded(val, edges)
        np.testing.assert_array_equal(np.asarray(btrain.params["band"]), np.asarray(sp.bands))
        g_ratio, _, g_vg = wall_ratio(stp, jnp.asarray(theta0), btrain)
        print(f"as a tuning problem ({stp.gradient_mode} mode): value+grad {g_vg:.3f} s, "
              f"ratio {g_ratio:.2f}", flush=True)
        extra.update(global_gradient_mode=stp.gradient_mode, global_ratio=g_ratio)
        for seed in (0, 1):
            name = f"energyjax tune_global (default, design seed {seed})"
            traces[name], notes[name] = run_global(stp, btrain, bval, g_ratio, seed)
            print(name, "done", min(t[2] for t in traces[name]), notes[name], flush=True)
    best, rows = report(traces, notes, sp.gain_names, args, extra)
    return dict(extra, best=best, methods=rows)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--experiment", default="rlc-constant")
    ap.add_argument("--controller", default="fblc")
    ap.add_argument("--n", type=int, default=64)
    ap.add_argument("--budget", type=int, default=300,
                    help="forward-equivalent evaluations per derivative-free method")
    ap.add_argument("--schedule", type=int, default=None,
                    help="G load bands with their own gains (2G parameters)")
    ap.add_argument("--random", type=int, default=None,
                    help="random-search samples (default: --budget); on the generator, gains "
                         "near the upper bound 1e6 make stiff solves of up to max_steps each")
    ap.add_argument("--no-limits", action="store_true",
                    help="tune without the study's rated limits (energyjax tune --no-limits)")
    ap.add_argument("--deployable", action="store_true",
                    help="the problem `energyjax tune` tunes by default (sampled at 10 kHz, "
                         "delayed a period, plants within ±10 %%) instead of the ideal one")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    n_random = args.budget if args.random is None else args.random

    cfg = TuneConfig(ideal=not args.deployable, experiment=args.experiment,
                     controller=args.controller,
                     n_train=args.n, n_val=args.n, limits=not args.no_limits)
    _, problem, train, val = build(cfg)
    problem = dataclasses.replace(problem, devices=None)
    theta0 = np.asarray(problem.gain_map.to_theta(problem.gains()))
    if args.schedule:
        return scheduled(args, problem, train, val)
    ratio, t_fwd, t_vg = wall_ratio(problem, jnp.asarray(theta0), train)
    print(f"{args.experiment} {args.controller}: value {t_fwd:.3f} s, value+grad {t_vg:.3f} s, "
          f"ratio {ratio:.2f}", flush=True)

    traces, notes = {}, {}
    name = "SciPy L-BFGS-B (energyjax gradient)"
    traces[name], notes[name] = lbfgsb(Counted(problem, train, ratio), theta0, args.budget, 200)

    for name, opt, descent in (("energyjax tune, L-BFGS", tn.lbfgs(1.0), True),
                               ("energyjax tune, Adam (CLI: lr 0.2)", tn.adam(0.2), False)):
        steps = max(5, int(args.budget / (ratio + 1)))
        traces[name], notes[name] = run_tune(problem, train, val, opt, descent, steps, ratio)
        print(name, "done", traces[name][-1][2], notes[name], flush=True)

    for seed in (0, 1):
        name = f"energyjax tune_global (default, design seed {seed})"
        traces[name], notes[name] = run_global(problem, train, val, ratio, seed)
        print(name, "done", min(t[2] for t in traces[name]), notes[name], flush=True)

    name = "SciPy Nelder-Mead"
    traces[name], notes[name] = nelder_mead(Counted(problem, train, ratio), theta0,
                                            args.budget, xatol=1e-6, fatol=1e-9)
    for lib, have, runner, missing in (
            ("cma", have_cma, cma_es, CMA_MISSING),
            ("evosax", have_evosax, evosax_cma,
             "skipped: evosax is not installed (pip install 'energyjax[bench]')")):
        if not have():
            notes[f"CMA-ES ({lib})"] = missing
            continue
        for seed in (0, 1):
            name = f"CMA-ES ({lib}, sigma0 1, seed {seed})"
            traces[name], notes[name] = runner(Counted(problem, train, ratio), theta0,
                                               args.budget, seed)

    c = Counted(problem, train, ratio)
    rng = np.random.default_rng(0)
    lo, hi = np.log(np.asarray(problem.gain_map.lower)), np.log(np.asarray(problem.gain_map.upper))
    for _ in range(n_random):
        # gains log-uniform inside the bounds, mapped to θ
        g = np.exp(lo + (hi - lo) * rng.uniform(0.01, 0.99, size=len(theta0)))
        c.value(np.asarray(problem.gain_map.to_theta(jnp.asarray(g))))
    traces["random search (log-uniform gains)"] = c.trace
    notes["random search (log-uniform gains)"] = f"{n_random} samples"

    report(traces, notes, problem.gain_names, args,
           dict(value_s=t_fwd, value_and_grad_s=t_vg, ratio=ratio,
                gradient_mode=problem.gradient_mode))


if __name__ == "__main__":
    main()
