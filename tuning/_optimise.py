r"""The tuning loop: optax steps on the batch cost, guarded by a validation set,
with atomic checkpoints that make a resumed run equal an uninterrupted one.

One iteration: from the accepted point $\theta$ (train cost, gradient, failures;
validation cost, failures) the optimiser proposes $\theta' = \theta + s\,\Delta$
($s$ the step scale, 1 at first). $\theta'$ is evaluated on both sets and
*accepted* only if the validation cost did not rise (beyond `val_tol`), the
failure count (train + validation) did not rise and the train cost is finite;
with `require_descent` (set it for L-BFGS) the train cost must also fall by the Armijo
rule (`armijo`), which makes the backtracking a line search, and a proposed direction
that does not descend (∇J·Δ ≥ 0: L-BFGS after a pair of negative curvature) restarts the
optimiser's state at θ. A set whose failed samples fell is not held to its cost (its
mean now takes in the samples that failed before, often its largest): fewer failures
there count as better. A
rejected step halves $s$ and retries from $\theta$ with the same optimiser state
(so the same direction); an accepted one doubles $s$ back towards 1. A retry is a
backtrack: its train and validation costs are evaluated first (value only), and the
gradient only if it is accepted, so a rejected backtrack costs two forward passes.
Each history row records why a trial was rejected (`reason`) and the batch passes it
took (`value_evals`, `grad_evals`).

The line search ends when a rejected trial changes no gain by more than `xtol`
(relative; 1e-3 by default): below that the step cannot be told from the cost's
resolution. If the optimiser has curvature memory, its state is restarted at θ (L-BFGS
then steps along −∇J) and the search starts again at $s = 1$; if a fresh state also
finds no acceptable step, θ is converged in the gains.

Stops at the first of: `max_steps` iterations; $\lVert\nabla_\theta J\rVert / J$ <
`gtol` on the train set (θ is the log-gain, so that is the relative change of J per
relative change of the gains); a relative improvement of the *validation* cost below
`ftol` over the last `patience` accepted steps (`improvement_on="train"` measures it on
the train cost instead, as does `validation="end"`, which evaluates the validation cost
only once, at the tuned gains); convergence in the gains (`xtol`, above); `max_backtracks`
rejections in a row (a safety net: with the defaults `xtol` ends a line search first).

The gradient test stays on the train set: at the train optimum the validation gradient
is not zero but the slope of the generalisation gap, of the order of the spread between
the two sets, so a test on it would either never stop or need a tolerance as loose as
that spread; and it would cost a second gradient per iteration. To read the gap,
`batch_value_and_grad(problem, theta, validation)` gives it at the tuned point.
"""

import dataclasses
import json
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax

from energyjax.io import ResumeError, decode_floats, dumps, encode_floats, refusal, short, write_json

from ._costs import TERMS
from ._network import NetworkTuningProblem
from ._problem import batch_cost, batch_value_and_grad

_CHECKPOINT_VERSION = 3  # 2: strict JSON, the state's tree; 3: rows with reason and
#   the batch passes, the state's `fresh` flag (xtol restarts)


def _is_int(v):
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v):
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _check_learning_rate(learning_rate):
    lr = learning_rate
    if not (_is_number(lr) and math.isfinite(lr) and lr > 0):
        raise ValueError(f"learning_rate must be a finite number > 0, got {lr!r}")


def adam(learning_rate: float = 0.1) -> optax.GradientTransformation:
    """Adam, `optax.adam(learning_rate)`: θ is the log-gain, so the default 0.1 is
    about a 10 % change of each gain per step. For many noisy parameters; use it with
    `TuneOptions(require_descent=False)` for the classic step guarded by validation only."""
    _check_learning_rate(learning_rate)
    return optax.adam(learning_rate)


def lbfgs(learning_rate: float = 1.0) -> optax.GradientTransformation:
    """L-BFGS without optax's line search: `optax.chain(optax.scale_by_lbfgs(),
    optax.scale(-learning_rate))` (1.0: the full quasi-Newton step). The loop's
    backtracking is the line search; use it with `TuneOptions(require_descent=True)`
    so that only a step that lowers the train cost is accepted."""
    _check_learning_rate(learning_rate)
    return optax.chain(optax.scale_by_lbfgs(), optax.scale(-learning_rate))


@dataclasses.dataclass(frozen=True)
class TuneOptions:
    """Options of `tune` (see the module docs).

    **Arguments:**

    - `optimizer`: any optax `GradientTransformation` (default L-BFGS, `lbfgs(1.0)` =
      `optax.chain(optax.scale_by_lbfgs(), optax.scale(-1.0))`, for a few gains), e.g.
      `adam(0.2)` = `optax.adam(0.2)` for many noisy ones, or `optax.sgd(0.05)`. Its
      `update(grad, state, theta, value=J)` is called once per iteration (`value`,
      the train cost, reaches transformations that take it, such as
      `optax.contrib.reduce_on_plateau`); one that needs more (a line search's
      `value_fn`, as in `optax.lbfgs()`) is refused by `tune` with a `TypeError`.
    - `require_descent`: accept a step only if it also lowers the train cost by the
      Armijo rule (default `True`). Quasi-Newton methods such as L-BFGS need it, as
      their curvature pairs assume descent; set it `False` with Adam or SGD for a step
      guarded by the validation cost only. It is not inferred from the transformation.
    - `optimizer_name`: a label of the optimiser and its hyper-parameters (e.g.
      `"adam(learning_rate=0.2)"`) for the checkpoint's fingerprint (default
      `None`). The fingerprint always holds the structure of the optimiser's state
      and its updates for three fixed probe gradients, which tell apart optimisers
      and their hyper-parameters; a difference that only shows after three steps
      (a learning-rate schedule) is told apart only by the name.
    - `armijo`: with `require_descent`, the sufficient decrease a step must bring,
      J(θ') ≤ J(θ) + c ∇J·(θ' − θ) with c = `armijo` (default 1e-4): the loop's
      backtracking is then an Armijo line search.
    - `max_steps`, `gtol`, `ftol`, `patience`, `xtol`, `max_backtracks`: stopping (module
      docs).
    - `validation`: when the validation cost is evaluated: `"steps"` (default) at the
      start and at every trial point, where it guards each step; `"end"` only once, at
      the tuned gains, which saves a forward pass over the validation set per
      iteration. With `"end"` nothing is rejected for the validation cost and `ftol`
      tests the train cost.
    - `improvement_on`: the cost whose relative improvement `ftol` tests,
      `"validation"` or `"train"` (default `None`: the validation cost where it is
      evaluated at every step, else the train cost; `"validation"` with
      `validation="end"` is refused).
    - `val_tol`: relative rise of the validation cost still accepted (default 0).
    - `checkpoint_every`: iterations between checkpoints (and one at the end).
    """

    optimizer: optax.GradientTransformation = lbfgs(1.0)
    require_descent: bool = True
    optimizer_name: str | None = None
    max_steps: int = 100
    gtol: float = 1e-4
    ftol: float = 1e-5
    patience: int = 5
    xtol: float = 1e-3
    max_backtracks: int = 20
    val_tol: float = 0.0
    checkpoint_every: int = 5
    armijo: float = 1e-4
    improvement_on: str | None = None
    validation: str = "steps"

    def __post_init__(self):
        if not isinstance(self.optimizer, optax.GradientTransformation):
            hint = (" (the strings are the CLI's: use tuning.adam(lr) or tuning.lbfgs(lr))"
                    if isinstance(self.optimizer, str) else "")
            raise TypeError(
                "TuneOptions.optimizer must be an optax.GradientTransformation, e.g. "
                f"optax.adam(0.1), got {_short(self.optimizer)} of type "
                f"{type(self.optimizer).__name__}{hint}"
            )
        if not isinstance(self.require_descent, bool):
            raise TypeError(f"TuneOptions.require_descent must be True or False, got "
                            f"{self.require_descent!r}")
        if self.optimizer_name is not None and not isinstance(self.optimizer_name, str):
            raise TypeError(f"TuneOptions.optimizer_name must be a string or None, got "
                            f"{self.optimizer_name!r}")
        if self.validation not in ("steps", "end"):
            raise ValueError(f"TuneOptions.validation must be 'steps' or 'end', got "
                             f"{_short(self.validation)}")
        if self.improvement_on not in (None, "validation", "train"):
            raise ValueError(f"TuneOptions.improvement_on must be 'validation' or 'train', "
                             f"got {_short(self.improvement_on)}")
        if self.improvement_on == "validation" and self.validation == "end":
            raise ValueError("TuneOptions.improvement_on='validation' needs the validation "
                             "cost at every step: with validation='end' it is evaluated "
                             "only at the tuned gains (use improvement_on='train')")
        for name in ("max_steps", "patience", "max_backtracks", "checkpoint_every"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"TuneOptions.{name} must be an int >= 1, got {v!r}")
        for name in ("gtol", "ftol", "xtol", "val_tol", "armijo"):
            v = getattr(self, name)
            if not (_is_number(v) and math.isfinite(v) and v >= 0):
                raise ValueError(f"TuneOptions.{name} must be a finite number >= 0, got {v!r}")

    @property
    def improvement(self) -> str:
        """The cost `ftol` tests: `improvement_on`, or by default the validation cost
        where it is evaluated at every step and the train cost otherwise."""
        if self.improvement_on is not None:
            return self.improvement_on
        return "validation" if self.validation == "steps" else "train"


_N_PROBES = 3


def _optimizer_fingerprint(opt, theta, name):
    """What identifies the optimiser in a checkpoint's fingerprint: `name`, the tree
    structure of its state with each leaf's dtype and shape, and its first
    `_N_PROBES` updates from a fresh state at `theta`, each applied, for fixed generic
    gradients (rounded to 12 digits, so that round-off of another build of the same
    maths does not refuse a checkpoint)."""
    state = opt.init(theta)
    structure = dict(tree=str(jax.tree.structure(state)),
                     leaves=[f"{np.asarray(x).dtype}{list(np.shape(x))}"
                             for x in jax.tree.leaves(state)])
    j = np.arange(np.size(theta), dtype=float).reshape(np.shape(theta))
    probes = []
    for k in range(_N_PROBES):
        grad = jnp.asarray(np.cos(1.0 + j + 2.0 * k))
        updates, state = opt.update(grad, state, theta, value=jnp.asarray(1.0 / (k + 1)))
        theta = theta + updates  # quasi-Newton methods learn from the step taken
        probes.append([float(f"{x:.12g}") for x in np.ravel(updates)])
    return dict(name=name, state=structure, probes=probes)


def _with_value(optimizer):
    """`optimizer` whose `update` takes the keyword `value` (ignored by those that do
    not use it); a `TypeError` saying so if it needs arguments the loop does not give."""
    opt = optax.with_extra_args_support(optimizer)
    # compiled once per optimiser: optax's L-BFGS run eagerly compiles its scans on
    # every call (about 0.25 s an iteration)
    jitted = jax.jit(lambda grad, state, params, value: opt.update(grad, state, params,
                                                                    value=value))

    def update(grad, state, params, *, value):
        try:
            return jitted(grad, state, params, value)
        except TypeError as e:
            if "required" not in str(e) or "argument" not in str(e):
                raise
            raise TypeError(
                f"TuneOptions.optimizer needs arguments that tune does not give ({e}): its "
                "update gets the gradient, the state, theta and value= (the train cost). "
                "For L-BFGS use tuning.lbfgs() (optax.scale_by_lbfgs, with the loop's "
                "backtracking as line search) instead of optax.lbfgs()"
            ) from e

    return optax.GradientTransformation(opt.init, update)


@dataclasses.dataclass
class TuneResult:
    """`gains` (tuned), `initial_gains`, `names`, `history` (one dict per
    iteration, the first for the starting point), `stop_reason`, `steps`
    (iterations run; with `validation="end"` its last row, the validation cost at the
    tuned gains, counts as one), `resumed_from` (the checkpoint's step, or `None`), `grad`: the
    gradient of the train cost in θ at the tuned gains."""

    gains: np.ndarray
    initial_gains: np.ndarray
    names: tuple
    history: list
    stop_reason: str
    steps: int
    resumed_from: int | None = None
    grad: np.ndarray | None = None
    # the loop's state at the end, from which `tune_global` continues a screen
    _state: dict | None = dataclasses.field(default=None, repr=False, compare=False)

    @property
    def passes(self) -> dict:
        """The batch passes the run took, as its history rows count them: `value_evals`
        (values, train or validation) and `grad_evals` (values with gradients)."""
        return dict(value_evals=int(sum(h["value_evals"] for h in self.history)),
                    grad_evals=int(sum(h["grad_evals"] for h in self.history)))


def _evaluate(problem, theta, train, validation, grad=True):
    """Train cost (and, with `grad`, its gradient; else NaN) and, unless `validation`
    is `None` (then NaN), the validation cost at `theta`; `train=None`: the validation
    cost alone (the train fields NaN)."""
    nan = float("nan")
    out = dict(train_cost=nan, grad=[nan] * int(np.size(theta)), train_failed=0,
               val_cost=nan, val_failed=0, train_terms={}, val_terms={})
    if train is not None:
        tr = (batch_value_and_grad if grad else batch_cost)(problem, theta, train)
        out.update(train_cost=float(tr.cost), train_failed=int(tr.n_failed),
                   train_terms={k: float(v) for k, v in tr.terms.items()})
        if grad:
            out["grad"] = [float(x) for x in tr.grad]
    if validation is not None:
        va = batch_cost(problem, theta, validation)
        out.update(val_cost=float(va.cost), val_failed=int(va.n_failed),
                   val_terms={k: float(v) for k, v in va.terms.items()})
    return out


_TRAIN = ("train_cost", "grad", "train_failed", "train_terms")
_RESTART = "; the optimiser restarted"
_VALIDATED = "the validation cost at the tuned gains"  # validation="end"'s last row


def _row(step, problem, theta, ev, *, accepted, scale, reason="", evals=(1, 1)):
    gains = np.asarray(problem.gain_map.to_gains(jnp.asarray(theta)))
    row = dict(step=step, accepted=accepted, scale=scale, reason=reason,
               value_evals=evals[0], grad_evals=evals[1])
    row.update({n: float(g) for n, g in zip(problem.gain_names, gains)})
    row.update(
        train_cost=ev["train_cost"],
        val_cost=ev["val_cost"],
        train_failed=ev["train_failed"],
        val_failed=ev["val_failed"],
        grad_norm=float(np.linalg.norm(ev["grad"])),
    )
    row.update({f"train_{k}": ev["train_terms"].get(k, float("nan")) for k in TERMS})
    row.update({f"val_{k}": ev["val_terms"].get(k, float("nan")) for k in TERMS})
    return row


def _rejection(options, ev, new, slope):
    """Why the trial `new` is not accepted from `ev` (`None` if it is)."""
    validated = options.validation == "steps"
    if not (np.isfinite(new["train_cost"]) and (np.isfinite(new["val_cost"]) or not validated)):
        return "a cost is not finite"
    fails_old = ev["train_failed"] + ev["val_failed"]
    fails_new = new["train_failed"] + new["val_failed"]
    if fails_new > fails_old:
        return f"failed samples rose ({fails_old} -> {fails_new})"
    # A set with fewer failed samples than before is better whatever its mean: the mean
    # now takes in samples it left out (a rescued sample's cost is often the largest),
    # so it is not compared with the old one.
    if options.require_descent and new["train_failed"] >= ev["train_failed"] and not (
            new["train_cost"] < ev["train_cost"]
            and new["train_cost"] <= ev["train_cost"] + options.armijo * slope):
        return "the train cost did not fall by the Armijo rule"
    if (validated and new["val_failed"] >= ev["val_failed"]
            and new["val_cost"] > ev["val_cost"] * (1 + options.val_tol)):
        return "the validation cost rose"
    return None


# -- checkpoints ---------------------------------------------------------------


class CheckpointError(ResumeError):
    """A tuning checkpoint that cannot be resumed from: unreadable, not a JSON
    object, of another version or run, or with a field that is missing, of the wrong
    type or shape, not finite, or inconsistent with the rest. The message names the
    file and the field."""


def _leaves_to_json(tree):
    return dict(
        treedef=str(jax.tree.structure(tree)),
        leaves=[
            dict(dtype=str(np.asarray(x).dtype), shape=list(np.shape(x)),
                 data=np.asarray(x).ravel().tolist())
            for x in jax.tree.leaves(tree)
        ],
    )


def _save(path, state, fingerprint):
    """The checkpoint: strict JSON, written atomically, non-finite floats tagged
    (`energyjax.io.encode_floats`) so that `_load` gets back every float exactly."""
    payload = dict(version=_CHECKPOINT_VERSION, fingerprint=fingerprint, **state)
    payload["opt_state"] = _leaves_to_json(state["opt_state"])
    payload["theta"] = np.asarray(state["theta"]).tolist()
    write_json(path, payload, encode=encode_floats, indent=None)


def _same(a, b):
    return a == b or (_is_number(a) and _is_number(b) and math.isnan(a) and math.isnan(b))


class _Checker:
    """Validation of one checkpoint's fields; every failure names the file and field."""

    def __init__(self, path):
        self.path = path

    def fail(self, message):
        raise CheckpointError(f"checkpoint {self.path}: {message}")

    def int(self, v, name, lo=0):
        if not _is_int(v) or v < lo:
            self.fail(f"{name} must be an int >= {lo}, got {_short(v)}")
        return v

    def number(self, v, name, *, finite=False, positive=False):
        if not _is_number(v):
            self.fail(f"{name} must be a number, got {_short(v)}")
        v = float(v)
        if finite and not math.isfinite(v):
            self.fail(f"{name} must be finite, got {v}")
        if positive and not v > 0:
            self.fail(f"{name} must be > 0, got {v}")
        return v

    def numbers(self, v, name, n, *, finite=False, integer=False):
        if not isinstance(v, list):
            self.fail(f"{name} must be a list of {n} numbers, got {_short(v)}")
        if len(v) != n:
            self.fail(f"{name} has {len(v)} values, expected {n}")
        for i, x in enumerate(v):
            if integer and not _is_int(x):
                self.fail(f"{name}[{i}] must be an int, got {_short(x)}")
            self.number(x, f"{name}[{i}]", finite=finite)
        return v

    def dict(self, v, name):
        if not isinstance(v, dict):
            self.fail(f"{name} must be a JSON object, got {_short(v)}")
        return v


def _short(v):
    return short(v, 40)


_KEYS = ("fingerprint", "theta", "opt_state", "step", "scale", "rejections", "fresh", "ev",
         "history", "stop_reason")
_EV_KEYS = ("train_cost", "grad", "train_failed", "val_cost", "val_failed", "train_terms",
            "val_terms")


def _row_keys(names):
    return (["step", "accepted", "scale", "reason", "value_evals", "grad_evals", *names,
             "train_cost", "val_cost", "train_failed", "val_failed", "grad_norm"]
            + [f"train_{k}" for k in TERMS] + [f"val_{k}" for k in TERMS])


def _load(path, fingerprint, theta0, opt_template, problem):
    """The loop's state from the checkpoint at `path`, validated in full against this
    run (`fingerprint`), its starting point `theta0`, a freshly initialised optimiser
    state `opt_template` and `problem`; raises `CheckpointError` naming the field."""
    c = _Checker(path)
    try:
        text = Path(path).read_text()
    except (OSError, UnicodeDecodeError) as e:
        c.fail(f"cannot be read ({e})")
    if not text.strip():
        c.fail("is empty")
    try:
        raw = json.loads(text)
    except json.JSONDecodeError as e:
        c.fail(f"is not valid JSON ({e})")
    if not isinstance(raw, dict):
        c.fail(f"is not a JSON object (got {type(raw).__name__})")
    if raw.get("version") != _CHECKPOINT_VERSION:
        c.fail(f"version is {_short(raw.get('version'))}, this energyjax reads version "
               f"{_CHECKPOINT_VERSION} (remove it and start again)")
    if "fingerprint" not in raw:
        c.fail("field 'fingerprint' is missing")
    if raw["fingerprint"] != fingerprint:
        raise CheckpointError(refusal(f"checkpoint {path}", "was written by a different run",
                                      raw["fingerprint"], fingerprint,
                                      "remove it or resume with the same arguments", depth=2))
    for key in _KEYS:
        if key not in raw:
            c.fail(f"field {key!r} is missing")
    st = {k: decode_floats(raw[k]) for k in _KEYS if k != "fingerprint"}
    n = int(np.size(theta0))

    theta = c.numbers(st["theta"], "theta", n, finite=True)
    st["theta"] = jnp.asarray(theta, dtype=float).reshape(np.shape(theta0))
    st["opt_state"] = _opt_state(c, st["opt_state"], opt_template)
    step = c.int(st["step"], "step")
    scale = c.number(st["scale"], "scale", finite=True, positive=True)
    c.int(st["rejections"], "rejections")
    if not isinstance(st["fresh"], bool):
        c.fail(f"fresh must be true or false, got {_short(st['fresh'])}")
    if st["stop_reason"] is not None and not isinstance(st["stop_reason"], str):
        c.fail(f"stop_reason must be a string or null, got {_short(st['stop_reason'])}")

    ev = c.dict(st["ev"], "ev")
    if set(ev) != set(_EV_KEYS):
        c.fail(f"ev must have the keys {list(_EV_KEYS)}, got {list(ev)}")
    for k in ("train_cost", "val_cost"):
        c.number(ev[k], f"ev.{k}")
    for k in ("train_failed", "val_failed"):
        c.int(ev[k], f"ev.{k}")
    c.numbers(ev["grad"], "ev.grad", n, finite=True)
    for k in ("train_terms", "val_terms"):
        for term, v in c.dict(ev[k], f"ev.{k}").items():
            c.number(v, f"ev.{k}.{term}")

    history = st["history"]
    if not isinstance(history, list):
        c.fail(f"history must be a list of rows, got {_short(history)}")
    if len(history) != step + 1:
        c.fail(f"history has {len(history)} rows, expected {step + 1} (one per step and "
               "the starting point)")
    keys = _row_keys(problem.gain_names)
    for i, row in enumerate(history):
        name = f"history[{i}]"
        c.dict(row, name)
        if list(row) != keys:
            c.fail(f"{name} must have the keys {keys}, got {list(row)}")
        if row["step"] != i or not _is_int(row["step"]):
            c.fail(f"{name}.step must be {i}, got {_short(row['step'])}")
        if not isinstance(row["accepted"], bool):
            c.fail(f"{name}.accepted must be true or false, got {_short(row['accepted'])}")
        if not isinstance(row["reason"], str):
            c.fail(f"{name}.reason must be a string, got {_short(row['reason'])}")
        for k in ("train_failed", "val_failed", "value_evals", "grad_evals"):
            c.int(row[k], f"{name}.{k}")
        for k in keys[2:]:
            if k not in ("reason", "train_failed", "val_failed", "value_evals", "grad_evals"):
                c.number(row[k], f"{name}.{k}")
    if not history[0]["accepted"]:
        c.fail("history[0] (the starting point) must be accepted")

    # the state is that of the last accepted row, and the rows after it are rejections
    last = max(i for i, row in enumerate(history) if row["accepted"])
    row = history[last]
    gains = np.asarray(problem.gain_map.to_gains(st["theta"]))
    if not np.allclose(gains, [row[k] for k in problem.gain_names], rtol=1e-12, atol=0):
        c.fail(f"theta does not give the gains of the last accepted step (history[{last}])")
    for k in ("train_cost", "val_cost", "train_failed", "val_failed"):
        if not _same(ev[k], row[k]):
            c.fail(f"ev.{k} ({ev[k]}) differs from history[{last}].{k} ({row[k]})")
    if not _same(float(np.linalg.norm(ev["grad"])), row["grad_norm"]):
        c.fail(f"ev.grad does not have history[{last}].grad_norm")
    since = max(i for i, row in enumerate(history)
                if row["accepted"] or row["reason"].endswith(_RESTART))
    if st["rejections"] != len(history) - 1 - since:
        c.fail(f"rejections is {st['rejections']}, but history ends with "
               f"{len(history) - 1 - since} rejected steps since the last accepted one or "
               "restart")
    if history[-1]["accepted"]:
        expected = history[-1]["scale"]
    elif history[-1]["reason"].endswith(_RESTART):
        expected = 1.0
    else:
        expected = history[-1]["scale"] / 2
    if scale != expected:
        c.fail(f"scale is {scale}, history gives {expected}")
    return st




def _opt_state(c, saved, template):
    """The optimiser state from its JSON form, checked against a fresh one (`template`):
    tree structure, every leaf's dtype and shape, integer or finite data."""
    c.dict(saved, "opt_state")
    for key in ("treedef", "leaves"):
        if key not in saved:
            c.fail(f"field 'opt_state.{key}' is missing")
    treedef = jax.tree.structure(template)
    if saved["treedef"] != str(treedef):
        c.fail("opt_state has another tree structure than this optimiser's state")
    items, leaves = saved["leaves"], jax.tree.leaves(template)
    if not isinstance(items, list) or len(items) != len(leaves):
        c.fail(f"opt_state.leaves must be a list of {len(leaves)} leaves, got {_short(items)}")
    out = []
    for i, (it, leaf) in enumerate(zip(items, leaves)):
        name = f"opt_state.leaves[{i}]"
        c.dict(it, name)
        leaf = np.asarray(leaf)
        if set(it) != {"dtype", "shape", "data"}:
            c.fail(f"{name} must have the keys dtype, shape and data, got {list(it)}")
        if it["dtype"] != str(leaf.dtype):
            c.fail(f"{name}.dtype is {_short(it['dtype'])}, expected {str(leaf.dtype)!r}")
        if it["shape"] != list(leaf.shape):
            c.fail(f"{name}.shape is {_short(it['shape'])}, expected {list(leaf.shape)}")
        integer = np.issubdtype(leaf.dtype, np.integer)
        data = c.numbers(it["data"], f"{name}.data", leaf.size, finite=True, integer=integer)
        try:
            arr = np.asarray(data, dtype=leaf.dtype)
        except OverflowError:
            c.fail(f"{name}.data does not fit {leaf.dtype}")
        out.append(jnp.asarray(arr.reshape(leaf.shape)))
    return jax.tree.unflatten(treedef, out)


# -- the loop -----------------------------------------------------------------


def _printing(callback, n_train, n_val, network=False):
    """`callback` preceded by a printed line per history row (`tune(verbose=True)`);
    `network`: the problem is a network's (its samples are not a load family's)."""
    hint = ("Check that the samples (their loads, events and off-reference starts) and the "
            "initial gains fit the network and the horizon: problem.evaluate(samples) "
            "gives each sample's status" if network else
            "Check that the load family and the initial states fit the plant and the "
            "horizon (LoadFamily's defaults are the paper's: about 1 kW, events at 1-8 s)")

    def printed(row):
        line = (f"tune: step {row['step']:3d}  train {row['train_cost']:.6g}  "
                f"validation {row['val_cost']:.6g}  failed {row['train_failed']}/{n_train} "
                f"train, {row['val_failed']}/{n_val} validation")
        print(line + ("" if row["accepted"] else f"  (rejected: {row['reason']})"), flush=True)
        if row["step"] == 0 and row["train_failed"] + row["val_failed"]:
            print(f"tune: warning: {row['train_failed']} of {n_train} training and "
                  f"{row['val_failed']} of {n_val} validation profiles did not end ok at "
                  f"the initial gains; their cost is left out. {hint}", flush=True)
        if callback is not None:
            callback(row)

    return printed


def tune(problem, train, validation, initial_gains=None, options: TuneOptions = TuneOptions(),
         *, checkpoint=None, resume=False, fingerprint=None, callback=None,
         verbose: bool = False) -> TuneResult:
    """Tune `problem`'s gains on the `train` profiles, guarded by `validation`.

    **Arguments:**

    - `initial_gains`: in `problem.gain_names` order (default: the controller's).
    - `checkpoint`: path of a JSON checkpoint, written atomically every
      `options.checkpoint_every` iterations and at the end.
    - `resume`: continue from `checkpoint` if it exists. Every number the loop
      carries is in the checkpoint (floats round-trip exactly through its strict
      JSON), so the resumed run takes the same steps as an uninterrupted one. The
      checkpoint is validated in full first (fields, types, shapes, finiteness, the
      optimiser state against a fresh one, the state against its history): one
      that does not fit raises `CheckpointError`, naming the field.
    - `fingerprint`: any JSON-able description of the run (data seed, sizes,
      experiment). A checkpoint is refused if it differs in it or in the options,
      the starting gains, the gain names or the set sizes; the optimiser enters as
      `options.optimizer_name`, the structure of its state and its first updates
      for fixed probe gradients (see `TuneOptions`).
    - `callback(row)`: called after every iteration with its history row.
    - `verbose`: print a line per iteration (costs, failed samples, rejections) and why
      the loop stopped; at the start, how many profiles did not end ok at the initial
      gains (a load family that does not fit the plant or the horizon shows there).
    """
    return _tune(problem, train, validation, initial_gains, options, checkpoint=checkpoint,
                 resume=resume, fingerprint=fingerprint, callback=callback, verbose=verbose)


def _tune(problem, train, validation, initial_gains, options, *, checkpoint, resume,
          fingerprint, callback, verbose=False, continue_from=None, validate_end=True):
    """`tune`, and for `tune_global`: `continue_from`, a `TuneResult` of the same start
    whose options stopped it sooner (fewer steps, a looser `ftol`), continued where this
    run's checkpoint is absent: its state, history and optimiser state carry on, so the
    steps are those of a run with these options from the start; `validate_end=False`
    leaves out `validation="end"`'s last row."""
    if verbose:
        callback = _printing(callback, len(train), len(validation),
                             network=isinstance(problem, NetworkTuningProblem))
    gains0 = problem.gains() if initial_gains is None else jnp.asarray(initial_gains, float)
    theta = problem.gain_map.to_theta(gains0)
    opt = _with_value(options.optimizer)
    opt_state = opt.init(theta)
    fp_options = {f.name: getattr(options, f.name) for f in dataclasses.fields(options)
                  if f.name not in ("optimizer", "optimizer_name", "validation")}
    fp_options["improvement_on"] = options.improvement  # as resolved
    if options.validation != "steps":  # other runs' fingerprints unchanged
        fp_options["validation"] = options.validation
    fp_options["optimizer"] = _optimizer_fingerprint(opt, theta, options.optimizer_name)
    fp = dict(
        options=fp_options, user=fingerprint,
        gains0=np.asarray(gains0).tolist(), names=list(problem.gain_names),
        n_train=len(train), n_val=len(validation),
    )
    if problem.gain_map.projected:  # other runs' fingerprints unchanged
        fp["projected_bounds"] = True
    fp = json.loads(dumps(fp, encode=encode_floats))  # as the checkpoint holds it
    resumed_from = None
    steps_val = validation if options.validation == "steps" else None
    st = None
    if resume and checkpoint is not None and Path(checkpoint).exists():
        st = _load(checkpoint, fp, theta, opt_state, problem)
        resumed_from = st["step"]
    elif continue_from is not None:
        st = dict(continue_from._state, history=list(continue_from._state["history"]))
        # the stopping rules are tested again with these options before the next step;
        # a line search that ended below xtol is the loop's own stop and stays
        if not st["stop_reason"].startswith("converged in the gains"):
            st["stop_reason"] = None
    if st is not None:
        theta, opt_state = st["theta"], st["opt_state"]
        step, scale, rejections, ev = st["step"], st["scale"], st["rejections"], st["ev"]
        history, stop_reason, fresh = st["history"], st["stop_reason"], st["fresh"]
    else:
        ev = _evaluate(problem, theta, train, steps_val)
        step, scale, rejections, stop_reason, fresh = 0, 1.0, 0, None, True
        history = [_row(0, problem, theta, ev, accepted=True, scale=scale)]
        if callback is not None:
            callback(history[-1])

    def state():
        return dict(theta=theta, opt_state=opt_state, step=step, scale=scale,
                    rejections=rejections, fresh=fresh, ev=ev, history=history,
                    stop_reason=stop_reason)

    while stop_reason is None:
        stop_reason = _should_stop(options, step, ev, history, rejections,
                                   problem.gain_map, theta)
        if stop_reason is not None:
            break
        step += 1
        updates, new_opt_state = opt.update(jnp.asarray(ev["grad"]), opt_state, theta,
                                            value=jnp.asarray(ev["train_cost"]))
        if options.require_descent and float(np.dot(ev["grad"], np.asarray(updates))) >= 0:
            # a quasi-Newton direction that does not descend (a curvature pair of
            # negative curvature): restart the optimiser from here
            opt_state, fresh = opt.init(theta), True
            updates, new_opt_state = opt.update(jnp.asarray(ev["grad"]), opt_state, theta,
                                                value=jnp.asarray(ev["train_cost"]))
        trial = problem.gain_map.project(theta + scale * updates)
        slope = float(np.dot(ev["grad"], np.asarray(trial - theta)))
        backtrack = rejections > 0
        # a backtrack is evaluated by value first, its gradient only once accepted
        new = _evaluate(problem, trial, train, steps_val, grad=not backtrack)
        evals = (2, 0) if backtrack else (1, 1)
        reason = _rejection(options, ev, new, slope)
        if reason is None and backtrack:
            full = _evaluate(problem, trial, train, None)
            new.update({k: full[k] for k in _TRAIN})
            evals = (2, 1)
            reason = _rejection(options, ev, new, slope)  # the same numbers, but checked
        if reason is None:
            theta, opt_state, ev, fresh = trial, new_opt_state, new, False
            scale, rejections = min(1.0, 2 * scale), 0
            history.append(_row(step, problem, theta, ev, accepted=True, scale=scale,
                                evals=evals))
        else:
            moved = _largest_change(problem, theta, trial)
            if moved < options.xtol and not fresh:
                # the line search ended without a step: forget the curvature, start again
                opt_state, fresh = opt.init(theta), True
                history.append(_row(step, problem, trial, new, accepted=False, scale=scale,
                                    reason=reason + _RESTART, evals=evals))
                scale, rejections = 1.0, 0
            else:
                history.append(_row(step, problem, trial, new, accepted=False, scale=scale,
                                    reason=reason, evals=evals))
                scale, rejections = scale / 2, rejections + 1
                if moved < options.xtol:
                    stop_reason = (f"converged in the gains: no step changing a gain by "
                                   f"more than xtol = {options.xtol:g} (relative) is "
                                   f"accepted (the last: {reason})")
        if checkpoint is not None and step % options.checkpoint_every == 0:
            _save(checkpoint, state(), fp)
        if callback is not None:
            callback(history[-1])
    if validate_end and steps_val is None and history[-1]["reason"] != _VALIDATED:
        # validation="end": the validation cost once, at the tuned gains (a resumed run
        # that had done it finds it in its last row)
        va = _evaluate(problem, theta, None, validation, grad=False)
        ev = dict(ev, **{k: va[k] for k in ("val_cost", "val_failed", "val_terms")})
        step, rejections = step + 1, 0  # a row of its own: one row per step
        history.append(_row(step, problem, theta, ev, accepted=True, scale=scale,
                            reason=_VALIDATED, evals=(1, 0)))
        if callback is not None:
            callback(history[-1])
    if checkpoint is not None:
        _save(checkpoint, state(), fp)
    if verbose:
        print(f"tune: stopped after {step} iterations: {stop_reason}", flush=True)
    return TuneResult(
        gains=np.asarray(problem.gain_map.to_gains(theta)),
        initial_gains=np.asarray(gains0),
        names=tuple(problem.gain_names),
        history=history,
        stop_reason=stop_reason,
        steps=step,
        resumed_from=resumed_from,
        grad=np.asarray(ev["grad"]),
        _state=state(),
    )


def _largest_change(problem, theta, trial):
    """The largest relative change of a gain from `theta` to `trial`, |Δ log g|."""
    to = problem.gain_map.to_gains
    return float(jnp.max(jnp.abs(jnp.log(to(jnp.asarray(trial))) - jnp.log(to(theta)))))


def _should_stop(options, step, ev, history, rejections, gain_map, theta):
    if step >= options.max_steps:
        return f"max_steps ({options.max_steps})"
    if rejections >= options.max_backtracks:
        return f"{rejections} rejected steps in a row"
    J = ev["train_cost"]
    # with projected bounds, what pushes a gain out of its box does not count
    gnorm = float(np.linalg.norm(gain_map.free_gradient(theta, np.asarray(ev["grad"]))))
    if np.isfinite(J) and J > 0 and gnorm / J < options.gtol:
        return f"relative gradient {gnorm / J:.2e} < gtol"
    key = "val_cost" if options.improvement == "validation" else "train_cost"
    accepted = [h[key] for h in history if h["accepted"]]
    if len(accepted) > options.patience:
        old, new = accepted[-1 - options.patience], accepted[-1]
        if (old - new) <= options.ftol * abs(old):
            return (f"relative improvement of the {options.improvement} cost over "
                    f"{options.patience} steps < ftol")
    return None
