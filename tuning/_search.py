r"""A global start for the tuner: a space-filling design of candidate gains evaluated
as one batch, then gradient polish from the best of them.

`tune` is local: from the paper's gains it descends into the basin it starts in (the
RLC's sliding mode has two, and L-BFGS from the paper's gains ends in the worse).
`tune_global` first evaluates `GlobalStart.candidates` points of a Latin hypercube in
log-gain space within the problem's bounds, together with the starting gains, as a
single vmapped batch of (candidate, profile) pairs (value only: each candidate costs
one forward pass over the training profiles, all of them in one compiled call), then
runs `tune` from the `GlobalStart.polish` best, best first, and keeps the polish that
ends at the lowest training cost. Each phase's batch passes are counted in
`GlobalResult.phases` (forward passes; a value and gradient counts as `grad_evals`).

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

from ._optimise import TuneOptions, TuneResult, tune
from ._problem import BatchCost, _risk


@dataclasses.dataclass(frozen=True)
class GlobalStart:
    """How `tune_global` starts.

    **Arguments:**

    - `candidates`: points of the design (default 16, at least 2): a Latin hypercube in
      log-gain space, strictly inside the problem's gain bounds (each gain's log-range
      cut into `candidates` equal strata, one point in each, the strata paired at
      random across gains).
    - `polish`: how many of the best (design and starting gains together) `tune`
      polishes, best first (default 2, at most `candidates + 1`).
    - `seed`: the design's random seed (default 0).
    - `include_start`: also evaluate the problem's (or the given) starting gains as a
      candidate (default `True`).
    """

    candidates: int = 16
    polish: int = 2
    seed: int = 0
    include_start: bool = True

    def __post_init__(self):
        for name, lo in (("candidates", 2), ("polish", 1), ("seed", 0)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
                what = " (a population of one is no search)" if name == "candidates" else ""
                raise ValueError(f"GlobalStart.{name} must be an int >= {lo}{what}, "
                                 f"got {v!r}")
        if self.polish > self.candidates + 1:
            raise ValueError(f"GlobalStart.polish ({self.polish}) must be at most "
                             f"candidates + 1 = {self.candidates + 1}")
        if not isinstance(self.include_start, bool):
            raise ValueError(f"GlobalStart.include_start must be True or False, got "
                             f"{self.include_start!r}")

    def design(self, lower, upper) -> np.ndarray:
        """`(candidates, n)` gains of the Latin hypercube between `lower` and `upper`."""
        lo, hi = np.log(np.asarray(lower, float)), np.log(np.asarray(upper, float))
        rng = np.random.default_rng(self.seed)
        n, m = self.candidates, lo.size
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
    - `polished`: per polish, best first: the candidate's index, its `start` and `end`
      gains, `train_cost` and `val_cost` at the end, `stop_reason`, and `chosen`.
    - `phases`: batch passes per phase, `design` (forward passes over the training set)
      and one `polish <k>` entry each with `value_evals` and `grad_evals` (as `tune`'s
      history rows count them).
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
                start: GlobalStart = GlobalStart(), options: TuneOptions = TuneOptions(),
                *, checkpoint=None, resume=False, fingerprint=None,
                callback=None) -> GlobalResult:
    """`tune` from the best of a batched space-filling start (module docs).

    **Arguments:** as `tune`'s, and `start` (`GlobalStart`). `checkpoint`, a path: the
    design's costs are written to `<checkpoint>.design.json` and each polish
    checkpoints to `<checkpoint>.polish<k>.json`; with `resume`, a design that fits
    (the same candidates, seed, start and training set size) is read back instead of
    evaluated and each polish resumes from its own checkpoint, so a resumed run takes
    the same steps as an uninterrupted one. `callback(row)` gets each polish's history
    rows, with `polish` (its rank) added."""
    if not isinstance(start, GlobalStart):
        raise TypeError(f"start must be a tuning.GlobalStart, got {type(start).__name__}")
    gm = problem.gain_map
    gains0 = np.asarray(problem.gains() if initial_gains is None else initial_gains, float)
    _check_inside(problem, gains0, "initial_gains")
    design = start.design(gm.lower, gm.upper)
    if start.include_start:
        design = np.vstack([gains0[None], design])
    meta = dict(candidates=start.candidates, seed=start.seed,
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
        bc = candidate_costs(problem, jnp.stack([gm.to_theta(g) for g in design]), train)
        costs = np.asarray(bc.cost, float)
        failed = np.asarray(bc.n_failed, int)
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
    for rank, i in enumerate(order[:start.polish]):
        def cb(row, rank=rank):
            if callback is not None:
                callback(dict(row, polish=rank))
        path = None if checkpoint is None else Path(f"{checkpoint}.polish{rank}.json")
        res = tune(problem, train, validation, initial_gains=saved[i]["gains"],
                   options=options, checkpoint=path,
                   resume=resume and path is not None and path.is_file(),
                   fingerprint=dict(user=fingerprint, polish=rank), callback=cb)
        last = [h for h in res.history if h["accepted"]][-1]
        phases[f"polish {rank}"] = res.passes
        polished.append(dict(candidate=i, start=saved[i]["gains"],
                             end=np.asarray(res.gains).tolist(),
                             train_cost=float(last["train_cost"]),
                             val_cost=float(last["val_cost"]),
                             stop_reason=res.stop_reason, chosen=False))
        results.append(res)
    costs = [p["train_cost"] if math.isfinite(p["train_cost"]) else math.inf
             for p in polished]
    best = int(np.argmin(costs))
    polished[best]["chosen"] = True
    return GlobalResult(result=results[best], design=saved, polished=polished,
                        phases=phases)
