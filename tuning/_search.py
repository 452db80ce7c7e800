r"""A global start for the tuner: a space-filling design of candidate gains evaluated
as one batch, then gradient polish from the best of them.

`tune` is local: from the paper's gains it descends into the basin it starts in (the
RLC's sliding mode has two, and L-BFGS from the paper's gains ends in the worse).
`tune_global` first evaluates `GlobalStart.candidates` points of a Latin hypercube in
log-gain space within the problem's bounds, together with the starting gains (value
only: each candidate costs one forward pass over the training profiles; on an
accelerator all of them as one vmapped batch of (candidate, profile) pairs). Then it
polishes the `GlobalStart.polish` best by gradient:

- with `screen_steps` (default 10), each of them is *screened*, best first: `tune`
  runs from it for at most that many iterations, and stops early where its train cost
  falls by less than `screen_ftol` (relative, default 1e-3) over two iterations, which
  spares a basin's slow tail. The screen that ends lowest in training cost is then
  *refined*: continued where it stopped (its optimiser state, curvature pairs and
  history carry on) with the caller's options, to convergence, as if it had run so
  from the start. A basin that looks worse at the design's points but falls faster
  (the RLC sliding mode's better one) is found this way without polishing the others
  to convergence;
- with `screen_steps=None`, each is polished to convergence, and the lowest is kept.

The polish runs with the bounds projected (`GlobalStart(projected=True)`, the default:
θ = log g, slope 1 up to the bounds, each step projected onto the box), whatever the
problem's own map: the design puts candidates across the whole box, and in the sigmoid
map a gain near its bound has almost no gradient (a polish from there stops, "converged",
with the gain stuck at the bound).

Each phase's batch passes are counted in `GlobalResult.phases` (forward passes; a value
and gradient counts as `grad_evals`).

A candidate whose samples fail is costed as failed: its cost is the mean over the
samples that ended ok (`inf` when none did) and `GlobalResult.design` names how many
failed, so a candidate is never dropped from the ranking without a trace; a candidate
on which any training sample failed ranks after every candidate on which none did.
"""

import dataclasses
import json
import math
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import energyjax as ej
from energyjax.io import dumps, encode_floats, write_json

from ._optimise import TuneOptions, TuneResult, _tune
from ._problem import BatchCost, _risk, batch_cost


@dataclasses.dataclass(frozen=True)
class GlobalStart:
    """How `tune_global` starts.

    **Arguments:**

    - `candidates`: points of the design (at least 2; default `None`: 4 per gain, at
      least 8): a Latin hypercube in log-gain space, strictly inside the problem's gain
      bounds (each gain's log-range cut into `candidates` equal strata, one point in
      each, the strata paired at random across gains).
    - `polish`: how many of the best (design and starting gains together) are polished,
      best first (default 2, at most `candidates + 1`).
    - `screen_steps`, `screen_ftol`: each polish's screen runs at most `screen_steps`
      iterations (default 10; `None`: every polish to convergence, no screens) and stops
      early when its train cost falls by less than `screen_ftol` (default 1e-3,
      relative) over two; then the best is refined (module docs). With one polish there
      is nothing to screen: it runs to convergence.
    - `seed`: the design's random seed (default 0).
    - `include_start`: also evaluate the problem's (or the given) starting gains as a
      candidate (default `True`).
    - `projected`: polish with the problem's bounds projected (`GainMap(...,
      projected=True)`: θ = log g, slope 1 up to the bounds, each step projected onto
      the box) whatever its own map (default `True`). The design lays candidates across
      the whole box, where the sigmoid map's flat ends would take a gain's gradient
      away; `False`: polish in the problem's own map.
    - `one_batch`: evaluate the design as one batch of (candidate, profile) pairs
      (`candidate_costs`, a program of its own to compile) rather than candidate by
      candidate through the compiled `batch_cost` the polish uses (no compile of its
      own). Default `None`: one batch on an accelerator, where a batch of many
      candidates fills the device, candidate by candidate on CPU, where a batch of
      profiles already does. Either way each candidate costs one forward pass.
    """

    candidates: int | None = None
    polish: int = 2
    seed: int = 0
    include_start: bool = True
    one_batch: bool | None = None
    screen_steps: int | None = 10
    projected: bool = True
    screen_ftol: float = 1e-3

    def __post_init__(self):
        for name, lo in (("candidates", 2), ("polish", 1), ("seed", 0), ("screen_steps", 1)):
            v = getattr(self, name)
            if v is None and name in ("candidates", "screen_steps"):
                continue
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
                what = " (a population of one is no search)" if name == "candidates" else ""
                raise ValueError(f"GlobalStart.{name} must be an int >= {lo}{what}, "
                                 f"got {v!r}")
        if self.candidates is not None and self.polish > self.candidates + 1:
            raise ValueError(f"GlobalStart.polish ({self.polish}) must be at most "
                             f"candidates + 1 = {self.candidates + 1}")
        for name in ("include_start", "projected"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"GlobalStart.{name} must be True or False, got "
                                 f"{getattr(self, name)!r}")
        f = self.screen_ftol
        if isinstance(f, bool) or not isinstance(f, (int, float)) or not (
                math.isfinite(f) and f >= 0):
            raise ValueError(f"GlobalStart.screen_ftol must be a finite number >= 0, got "
                             f"{f!r}")
        if self.one_batch is not None and not isinstance(self.one_batch, bool):
            raise ValueError(f"GlobalStart.one_batch must be True, False or None, got "
                             f"{self.one_batch!r}")

    def size(self, n_gains: int) -> int:
        """The design's candidates for `n_gains` gains: `candidates`, or 4 per gain (at
        least 8)."""
        return self.candidates if self.candidates is not None else max(8, 4 * n_gains)

    def design(self, lower, upper) -> np.ndarray:
        """`(candidates, n)` gains of the Latin hypercube between `lower` and `upper`."""
        lo, hi = np.log(np.asarray(lower, float)), np.log(np.asarray(upper, float))
        rng = np.random.default_rng(self.seed)
        n, m = self.size(lo.size), lo.size
        strata = np.stack([rng.permutation(n) for _ in range(m)], axis=1)
        # strictly inside each stratum, so strictly inside the bounds
        u = (strata + rng.uniform(0.05, 0.95, size=(n, m))) / n
        return np.exp(lo + u * (hi - lo))


@dataclasses.dataclass
class GlobalResult:
    """What `tune_global` found.

    - `result`: the `TuneResult` of the polish that ended lowest in training cost (its
      `gains` are the tuned gains).
    - `design`: per candidate, `gains`, `train_cost` and `failed` (training samples that
      did not end ok), `start` (whether it is the starting gains), in the order
      evaluated.
    - `polished`: per polish, in the order run: its `phase` (`"screen <k>"`,
      `"polish <k>"` or `"refine"`), the candidate's index, its `start` and `end` gains,
      `train_cost` and `val_cost` at the end (`None` where the validation set was not
      evaluated: a screen with `validation="end"`), `stop_reason`, and `chosen` (the
      one whose gains are returned; the refine's `start` is where its screen ended).
    - `phases`: batch passes per phase, `design` (forward passes over the training set)
      and one entry per polish, named by its `phase`, with `value_evals` and
      `grad_evals` (as `tune`'s history rows count them).
    """

    result: TuneResult
    design: list
    polished: list
    phases: dict

    @property
    def gains(self):
        return self.result.gains


@eqx.filter_jit
def candidate_costs(problem, thetas, profiles) -> BatchCost:
    """The batch cost of each of `thetas` (`(candidates, n)`) on `profiles`, value only,
    as one batch of (candidate, profile) pairs: a `BatchCost` whose fields have a
    leading candidates axis."""
    k = thetas.shape[0]
    n = len(profiles)
    pairs_theta = jnp.repeat(thetas, n, axis=0)
    # the batched leaves repeated per candidate; static ones (a profile's rate) kept
    pairs_profile = jax.tree.map(
        lambda a: jnp.tile(a, (k,) + (1,) * (a.ndim - 1)) if eqx.is_array(a) else a, profiles)

    def one(theta, profile):
        return problem.sample_cost(theta, profile)

    costs, terms, status = ej.chunked_vmap(one, problem.chunk_size,
                                           devices=problem.devices)(pairs_theta, pairs_profile)
    costs, status = costs.reshape(k, n), status.reshape(k, n)
    terms = {key: v.reshape(k, n) for key, v in terms.items()}
    risk = _risk(problem)
    return jax.vmap(lambda c, t, s: BatchCost.from_samples(c, t, s, risk=risk))(
        costs, terms, status)


def _check_inside(problem, gains, who):
    gm = problem.gain_map
    if gm.lower is None:
        raise ValueError("tune_global needs gain bounds to lay its design in (the "
                         "problem's GainMap has none): give make_problem bounds=")
    g = np.asarray(gains, float)
    lo, hi = np.asarray(gm.lower), np.asarray(gm.upper)
    if g.shape != lo.shape or not np.all((g > lo) & (g < hi)):
        raise ValueError(f"{who}: the gains {', '.join(problem.gain_names)} = "
                         f"{g.tolist()} must lie strictly inside their bounds "
                         f"{lo.tolist()} .. {hi.tolist()}")


def tune_global(problem, train, validation, initial_gains=None,
                start: GlobalStart = GlobalStart(), options: TuneOptions | None = None,
                *, checkpoint=None, resume=False, fingerprint=None,
                callback=None) -> GlobalResult:
    """`tune` from the best of a batched space-filling start (module docs).

    **Arguments:** as `tune`'s, and `start` (`GlobalStart`). `options` are each
    polish's (default `TuneOptions(validation="end")`: each polish evaluates the
    validation set once, where it ends; a screen runs them with `max_steps` set to
    `start.screen_steps`). `checkpoint`, a path: the
    design's costs are written to `<checkpoint>.design.json` and each polish
    checkpoints to `<checkpoint>.polish<k>.json`; with `resume`, a design that fits
    (the same candidates, seed, start and training set size) is read back instead of
    evaluated and each polish resumes from its own checkpoint, so a resumed run takes
    the same steps as an uninterrupted one (a screen checkpoints to
    `<checkpoint>.screen<k>.json`, the refine to `<checkpoint>.refine.json`).
    `callback(row)` gets each polish's history rows, with `polish` (the rank of the
    candidate it started from) and `phase` added."""
    if not isinstance(start, GlobalStart):
        raise TypeError(f"start must be a tuning.GlobalStart, got {type(start).__name__}")
    if options is None:
        options = TuneOptions(validation="end")
    elif not isinstance(options, TuneOptions):
        raise TypeError(f"options must be a tuning.TuneOptions, got "
                        f"{type(options).__name__}")
    gm = problem.gain_map
    gains0 = np.asarray(problem.gains() if initial_gains is None else initial_gains, float)
    _check_inside(problem, gains0, "initial_gains")
    if start.projected and not gm.projected:
        gm = type(gm)(gm.names, gm.lower, gm.upper, projected=True)
        problem = eqx.tree_at(lambda p: p.gain_map, problem, gm)
    design = start.design(gm.lower, gm.upper)
    if start.polish > len(design) + start.include_start:
        raise ValueError(f"GlobalStart.polish ({start.polish}) must be at most the "
                         f"candidates ({len(design) + start.include_start})")
    if start.include_start:
        design = np.vstack([gains0[None], design])
    meta = dict(candidates=len(design) - start.include_start, seed=start.seed,
                include_start=start.include_start, gains0=gains0.tolist(),
                names=list(problem.gain_names), n_train=len(train), user=fingerprint)
    meta = json.loads(dumps(meta, encode=encode_floats))
    saved = None
    design_path = None if checkpoint is None else Path(str(checkpoint) + ".design.json")
    if resume and design_path is not None and design_path.is_file():
        doc = json.loads(design_path.read_text())
        if doc.get("meta") == meta:
            saved = doc["design"]
    if saved is None:
        thetas = jnp.stack([gm.to_theta(g) for g in design])
        one_batch = (jax.default_backend() != "cpu" if start.one_batch is None
                     else start.one_batch)
        if one_batch:
            bc = candidate_costs(problem, thetas, train)
            costs, failed = np.asarray(bc.cost, float), np.asarray(bc.n_failed, int)
        else:
            each = [batch_cost(problem, th, train) for th in thetas]
            costs = np.array([float(b.cost) for b in each])
            failed = np.array([int(b.n_failed) for b in each])
        saved = [dict(gains=g.tolist(), train_cost=float(c) if math.isfinite(c) else None,
                      failed=int(f), start=bool(start.include_start and i == 0))
                 for i, (g, c, f) in enumerate(zip(design, costs, failed))]
        if design_path is not None:
            write_json(design_path, dict(meta=meta, design=saved), encode=encode_floats)
    # rank: no failed sample first, then by cost (a failed candidate is never dropped)
    order = sorted(range(len(saved)), key=lambda i: (
        saved[i]["failed"] > 0,
        math.inf if saved[i]["train_cost"] is None else saved[i]["train_cost"]))
    phases = {"design": len(saved)}
    polished, results = [], []

    def polish(phase, rank, i, gains, opts, screen=False, screened=None):
        def cb(row):
            if callback is not None:
                callback(dict(row, polish=rank, phase=phase))
        name = phase.replace(" ", "")
        path = None if checkpoint is None else Path(f"{checkpoint}.{name}.json")
        res = _tune(problem, train, validation, gains, opts, checkpoint=path,
                    resume=resume and path is not None and path.is_file(),
                    fingerprint=dict(user=fingerprint, polish=rank, **(
                        {} if phase.startswith("polish") else dict(phase=phase))),
                    callback=cb, validate_end=not screen,
                    continue_from=None if screened is None else results[screened])
        passes = res.passes
        if screened is not None:  # the refine's own passes, after its screen's
            before = results[screened].passes
            passes = {k: v - before[k] for k, v in passes.items()}
        phases[phase] = passes
        last = [h for h in res.history if h["accepted"]][-1]
        val = float(last["val_cost"])
        polished.append(dict(phase=phase, candidate=i,
                             start=list(gains) if screened is None else polished[screened]["end"],
                             end=np.asarray(res.gains).tolist(),
                             train_cost=float(last["train_cost"]),
                             val_cost=val if math.isfinite(val) else None,
                             stop_reason=res.stop_reason, chosen=False))
        results.append(res)

    def lowest():
        return int(np.argmin([p["train_cost"] if math.isfinite(p["train_cost"]) else math.inf
                              for p in polished]))

    top = order[:start.polish]
    if start.screen_steps is None or len(top) == 1:
        for rank, i in enumerate(top):
            polish(f"polish {rank}", rank, i, saved[i]["gains"], options)
        best = lowest()
    else:
        screen = dataclasses.replace(options, max_steps=start.screen_steps,
                                     ftol=start.screen_ftol, patience=2,
                                     improvement_on="train")
        for rank, i in enumerate(top):
            polish(f"screen {rank}", rank, i, saved[i]["gains"], screen, screen=True)
        won = lowest()
        # the lowest screen goes on where it stopped, with the caller's options
        polish("refine", won, top[won], saved[top[won]]["gains"], options, screened=won)
        best = len(polished) - 1
    polished[best]["chosen"] = True
    return GlobalResult(result=results[best], design=saved, polished=polished,
                        phases=phases)
