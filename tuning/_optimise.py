r"""The tuning loop: optax steps on the batch cost, guarded by a validation set,
with atomic checkpoints that make a resumed run equal an uninterrupted one.

One iteration: from the accepted point $\theta$ (train cost, gradient, failures;
validation cost, failures) the optimiser proposes $\theta' = \theta + s\,\Delta$
($s$ the step scale, 1 at first). $\theta'$ is evaluated on both sets and
*accepted* only if the validation cost did not rise (beyond `val_tol`), the
failure count (train + validation) did not rise and the train cost is finite;
with L-BFGS the train cost must also fall. A rejected step halves $s$ and
retries from $\theta$ with the same optimiser state (so the same direction);
an accepted one doubles $s$ back towards 1.

Stops at the first of: `max_steps` iterations; $\lVert\nabla_\theta J\rVert / J$ <
`gtol` (θ is the log-gain, so that is the relative change of J per relative change
of the gains); a relative improvement of the train cost below `ftol` over the last
`patience` accepted steps; `max_backtracks` rejections in a row.
"""

import dataclasses
import json
import os
import tempfile
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax

from ._costs import TERMS
from ._problem import batch_cost, batch_value_and_grad

_CHECKPOINT_VERSION = 1


@dataclasses.dataclass(frozen=True)
class TuneOptions:
    """Options of `tune` (see the module docs).

    - `optimizer`: `"adam"` (default) or `"lbfgs"`; `learning_rate` (default 0.1
      for Adam: about 10 % change of each gain per step; use 1.0 for L-BFGS).
    - `max_steps`, `gtol`, `ftol`, `patience`, `max_backtracks`: stopping.
    - `val_tol`: relative rise of the validation cost still accepted (default 0).
    - `checkpoint_every`: iterations between checkpoints (and one at the end).
    """

    optimizer: str = "adam"
    learning_rate: float = 0.1
    max_steps: int = 50
    gtol: float = 1e-4
    ftol: float = 1e-5
    patience: int = 5
    max_backtracks: int = 6
    val_tol: float = 0.0
    checkpoint_every: int = 5

    def __post_init__(self):
        if self.optimizer not in ("adam", "lbfgs"):
            raise ValueError(f"TuneOptions.optimizer must be 'adam' or 'lbfgs', got {self.optimizer!r}")
        for name in ("learning_rate",):
            if not getattr(self, name) > 0:
                raise ValueError(f"TuneOptions.{name} must be > 0, got {getattr(self, name)!r}")
        for name in ("max_steps", "patience", "max_backtracks", "checkpoint_every"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"TuneOptions.{name} must be an int >= 1, got {v!r}")
        for name in ("gtol", "ftol", "val_tol"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"TuneOptions.{name} must be >= 0, got {getattr(self, name)!r}")

    def optax_transform(self):
        if self.optimizer == "adam":
            return optax.adam(self.learning_rate)
        return optax.chain(optax.scale_by_lbfgs(), optax.scale(-self.learning_rate))


@dataclasses.dataclass
class TuneResult:
    """`gains` (tuned), `initial_gains`, `names`, `history` (one dict per
    iteration, the first for the starting point), `stop_reason`, `steps`
    (iterations run), `resumed_from` (the checkpoint's step, or `None`)."""

    gains: np.ndarray
    initial_gains: np.ndarray
    names: tuple
    history: list
    stop_reason: str
    steps: int
    resumed_from: int | None = None


def _evaluate(problem, theta, train, validation):
    tr = batch_value_and_grad(problem, theta, train)
    va = batch_cost(problem, theta, validation)
    return dict(
        train_cost=float(tr.cost),
        grad=[float(g) for g in tr.grad],
        train_failed=int(tr.n_failed),
        val_cost=float(va.cost),
        val_failed=int(va.n_failed),
        train_terms={k: float(v) for k, v in tr.terms.items()},
        val_terms={k: float(v) for k, v in va.terms.items()},
    )


def _row(step, problem, theta, ev, *, accepted, scale):
    gains = np.asarray(problem.gain_map.to_gains(jnp.asarray(theta)))
    row = dict(step=step, accepted=accepted, scale=scale)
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


# -- checkpoints ---------------------------------------------------------------


def _leaves_to_json(tree):
    return [
        dict(dtype=str(np.asarray(x).dtype), shape=list(np.shape(x)), data=np.asarray(x).ravel().tolist())
        for x in jax.tree.leaves(tree)
    ]


def _leaves_from_json(template, items):
    treedef = jax.tree.structure(template)
    if treedef.num_leaves != len(items):
        raise ValueError("checkpoint: optimiser state does not match this optimiser")
    leaves = [jnp.asarray(np.asarray(it["data"], dtype=it["dtype"]).reshape(it["shape"])) for it in items]
    return jax.tree.unflatten(treedef, leaves)


def write_json_atomic(path, payload):
    """Write JSON to `path` atomically: a temporary file in the same folder,
    flushed and `os.replace`d over the old one (a kill leaves one or the other)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(payload, f)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _save(path, state, fingerprint):
    payload = dict(version=_CHECKPOINT_VERSION, fingerprint=fingerprint, **state)
    payload["opt_state"] = _leaves_to_json(state["opt_state"])
    payload["theta"] = np.asarray(state["theta"]).tolist()
    write_json_atomic(path, payload)


def _load(path, fingerprint, opt_template):
    payload = json.loads(Path(path).read_text())
    if payload.get("version") != _CHECKPOINT_VERSION:
        raise ValueError(f"checkpoint {path}: unknown version {payload.get('version')!r}")
    if payload["fingerprint"] != fingerprint:
        raise ValueError(
            f"checkpoint {path} was written by a different run (problem, data, options or "
            "seed differ); remove it or resume with the same arguments"
        )
    payload["opt_state"] = _leaves_from_json(opt_template, payload["opt_state"])
    payload["theta"] = jnp.asarray(payload["theta"], dtype=float)
    return payload


# -- the loop -----------------------------------------------------------------


def tune(problem, train, validation, initial_gains=None, options: TuneOptions = TuneOptions(),
         *, checkpoint=None, resume=False, fingerprint=None, callback=None) -> TuneResult:
    """Tune `problem`'s gains on the `train` profiles, guarded by `validation`.

    **Arguments:**

    - `initial_gains`: in `problem.gain_names` order (default: the controller's).
    - `checkpoint`: path of a JSON checkpoint, written atomically every
      `options.checkpoint_every` iterations and at the end.
    - `resume`: continue from `checkpoint` if it exists. Every number the loop
      carries is in the checkpoint (floats round-trip exactly through JSON), so
      the resumed run takes the same steps as an uninterrupted one.
    - `fingerprint`: any JSON-able description of the run (data seed, sizes,
      experiment); a checkpoint with another fingerprint is refused.
    - `callback(row)`: called after every iteration with its history row.
    """
    gains0 = problem.gains() if initial_gains is None else jnp.asarray(initial_gains, float)
    theta = problem.gain_map.to_theta(gains0)
    opt = options.optax_transform()
    opt_state = opt.init(theta)
    fp = dict(
        options=dataclasses.asdict(options), user=fingerprint,
        gains0=np.asarray(gains0).tolist(), names=list(problem.gain_names),
        n_train=len(train), n_val=len(validation),
    )
    fp = json.loads(json.dumps(fp))
    resumed_from = None
    if resume and checkpoint is not None and Path(checkpoint).exists():
        st = _load(checkpoint, fp, opt_state)
        theta, opt_state = st["theta"], st["opt_state"]
        step, scale, rejections, ev = st["step"], st["scale"], st["rejections"], st["ev"]
        history, stop_reason = st["history"], st["stop_reason"]
        resumed_from = step
    else:
        ev = _evaluate(problem, theta, train, validation)
        step, scale, rejections, stop_reason = 0, 1.0, 0, None
        history = [_row(0, problem, theta, ev, accepted=True, scale=scale)]
        if callback is not None:
            callback(history[-1])

    def state():
        return dict(theta=theta, opt_state=opt_state, step=step, scale=scale,
                    rejections=rejections, ev=ev, history=history, stop_reason=stop_reason)

    while stop_reason is None:
        stop_reason = _should_stop(options, step, ev, history, rejections)
        if stop_reason is not None:
            break
        step += 1
        updates, new_opt_state = opt.update(jnp.asarray(ev["grad"]), opt_state, theta)
        trial = theta + scale * updates
        new = _evaluate(problem, trial, train, validation)
        fails_old = ev["train_failed"] + ev["val_failed"]
        fails_new = new["train_failed"] + new["val_failed"]
        accept = (
            np.isfinite(new["train_cost"])
            and np.isfinite(new["val_cost"])
            and new["val_cost"] <= ev["val_cost"] * (1 + options.val_tol)
            and fails_new <= fails_old
        )
        if options.optimizer == "lbfgs":
            accept = accept and new["train_cost"] < ev["train_cost"]
        if accept:
            theta, opt_state, ev = trial, new_opt_state, new
            scale, rejections = min(1.0, 2 * scale), 0
            history.append(_row(step, problem, theta, ev, accepted=True, scale=scale))
        else:
            history.append(_row(step, problem, trial, new, accepted=False, scale=scale))
            scale, rejections = scale / 2, rejections + 1
        if checkpoint is not None and step % options.checkpoint_every == 0:
            _save(checkpoint, state(), fp)
        if callback is not None:
            callback(history[-1])
    if checkpoint is not None:
        _save(checkpoint, state(), fp)
    return TuneResult(
        gains=np.asarray(problem.gain_map.to_gains(theta)),
        initial_gains=np.asarray(gains0),
        names=tuple(problem.gain_names),
        history=history,
        stop_reason=stop_reason,
        steps=step,
        resumed_from=resumed_from,
    )


def _should_stop(options, step, ev, history, rejections):
    if step >= options.max_steps:
        return f"max_steps ({options.max_steps})"
    if rejections >= options.max_backtracks:
        return f"{rejections} rejected steps in a row"
    J = ev["train_cost"]
    gnorm = float(np.linalg.norm(ev["grad"]))
    if np.isfinite(J) and J > 0 and gnorm / J < options.gtol:
        return f"relative gradient {gnorm / J:.2e} < gtol"
    accepted = [h["train_cost"] for h in history if h["accepted"]]
    if len(accepted) > options.patience:
        old, new = accepted[-1 - options.patience], accepted[-1]
        if (old - new) <= options.ftol * abs(old):
            return f"relative improvement over {options.patience} steps < ftol"
    return None
