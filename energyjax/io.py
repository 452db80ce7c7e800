r"""Files that energyjax and its studies write: strict JSON, atomic writes, digests and
provenance.

Python's `json` writes `NaN` and `Infinity`, which are not JSON: a results file holding
them does not parse in a browser, in `jq` or with a strict parser. What energyjax
writes is strict JSON, in one of two encodings of the non-finite floats:

- `jsonable` (the default of `dumps` and `write_json`): as `null`. For results that
  people and other programs read; a row can say which `null` was which (the studies'
  `nonfinite` fields).
- `encode_floats` / `decode_floats`: tagged as `{"float": "nan" | "inf" | "-inf"}`,
  so that `decode_floats(json.loads(text))` gives back every float exactly. For
  files that must round-trip, such as the tuning loop's checkpoints.

Writes are atomic by default (`atomic_file`): the text goes to a temporary file in the
same folder, is flushed to disk and `os.replace`d over the old file, so a run killed
mid-write leaves the old file or the new one, never half of one. The chunk store of
`energyjax.run_chunks` and the tuning checkpoints rely on that to resume.

`tree_digest` is the fingerprint of a batch of inputs that a resumed run compares;
`provenance` records what produced a result (versions, devices, git commit).

**Example:**

```python
from energyjax.io import provenance, write_json

write_json("results/run/metrics.json", {"settling_time": float("inf")})  # null
write_json("results/run/provenance.json", provenance())
```
"""

import contextlib
import hashlib
import json
import math
import os
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import IO, Any

import numpy as np

__all__ = ["ResumeError", "atomic_file", "decode_floats", "differences", "dumps",
           "encode_floats", "jsonable", "refusal", "short",
           "provenance", "tree_digest", "write_json", "write_text"]

_TAGS = {"nan": math.nan, "inf": math.inf, "-inf": -math.inf}


def _plain(obj):
    """NumPy scalars and arrays as Python numbers and lists; tuples as lists."""
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if hasattr(obj, "__array__") and not isinstance(obj, (str, bytes)):
        return np.asarray(obj).tolist()
    return obj


def _map_floats(obj, on_float):
    """`obj` as plain Python values (`_plain`, dictionary keys as strings, tuples as
    lists), each float replaced by `on_float(x)`."""
    obj = _plain(obj)
    if isinstance(obj, float):
        return on_float(obj)
    if isinstance(obj, dict):
        return {str(k): _map_floats(v, on_float) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_map_floats(v, on_float) for v in obj]
    return obj


def jsonable(obj: Any) -> Any:
    """`obj` with every non-finite float replaced by `None` (JSON `null`), NumPy and
    JAX values as Python ones, tuples as lists and dictionary keys as strings.

    **Arguments:**

    - `obj`: nested dicts, lists and tuples of numbers, strings, booleans, `None`,
      NumPy or JAX arrays and scalars.

    **Returns:** the same structure of plain Python values, which `json.dumps(...,
    allow_nan=False)` accepts.
    """
    return _map_floats(obj, lambda x: x if math.isfinite(x) else None)


def encode_floats(obj: Any) -> Any:
    """`obj` as `jsonable` makes it, but with each non-finite float as
    `{"float": "nan" | "inf" | "-inf"}`: strict JSON that `decode_floats` turns back
    into the same floats."""
    def tag(x):
        if math.isfinite(x):
            return x
        return {"float": "nan" if math.isnan(x) else ("inf" if x > 0 else "-inf")}

    return _map_floats(obj, tag)


def decode_floats(obj: Any) -> Any:
    """The inverse of `encode_floats`, on what `json.loads` read: each
    `{"float": "nan" | "inf" | "-inf"}` back as the float it stands for."""
    if isinstance(obj, dict):
        if set(obj) == {"float"} and obj["float"] in _TAGS:
            return _TAGS[obj["float"]]
        return {k: decode_floats(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [decode_floats(v) for v in obj]
    return obj


def dumps(obj: Any, *, encode: Callable[[Any], Any] = jsonable, **kw) -> str:
    """Strict JSON text of `obj`.

    **Arguments:**

    - `obj`: what `jsonable` takes.
    - `encode`: how non-finite floats are written: `jsonable` (the default) as `null`,
      `encode_floats` tagged (to read back exactly with `decode_floats`).
    - `**kw`: passed to `json.dumps` (`indent`, `sort_keys`, ...).
    """
    return json.dumps(encode(obj), allow_nan=False, **kw)


@contextlib.contextmanager
def atomic_file(path, mode: str = "w") -> Iterator[IO]:
    """A file object whose contents replace `path` when the `with` block ends, all at
    once; if the block raises, `path` is left as it was.

    It writes a hidden temporary file in the same folder (`.<name>.<random>.tmp`),
    flushes it to disk, makes it readable by all (mode 0644) and `os.replace`s it over
    `path`, which a kill cannot leave half-written. Missing parent folders are made.

    **Arguments:**

    - `path`: the file to write.
    - `mode`: `"w"` (text) or `"wb"` (bytes), as for `open`.
    """
    if mode not in ("w", "wb"):
        raise ValueError(f"atomic_file: mode must be 'w' or 'wb', got {mode!r}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, mode) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_text(path, text: str, *, atomic: bool = True) -> None:
    """Write `text` to `path` (parent folders made); atomically by default
    (`atomic_file`)."""
    path = Path(path)
    if not atomic:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
        return
    with atomic_file(path) as f:
        f.write(text)


def write_json(path, obj: Any, *, encode: Callable[[Any], Any] = jsonable,
               indent: int | None = 2, atomic: bool = True) -> None:
    """Write `obj` to `path` as strict JSON (`dumps`), with a final newline; atomically
    by default (`atomic_file`).

    **Arguments:**

    - `path`: the file to write (parent folders made).
    - `obj`: what `jsonable` takes.
    - `encode`: `jsonable` (the default: non-finite floats as `null`) or
      `encode_floats` (tagged, to read back exactly with `decode_floats`).
    - `indent`: passed to `json.dumps` (`None`: one line).
    - `atomic`: replace `path` all at once (the default) or write it in place.
    """
    write_text(path, dumps(obj, encode=encode, indent=indent) + "\n", atomic=atomic)


def tree_digest(arrays, static=None) -> str:
    """The SHA-256 hex digest of a PyTree's array leaves (each leaf's path, dtype,
    shape and bytes) and of the plain-Python leaves of `static` (their `repr`; other
    objects by type name): what the chunk store of `energyjax.run_chunks` records as a
    run's `inputs` and compares on resume.

    **Arguments:**

    - `arrays`: a PyTree of NumPy arrays (on the host).
    - `static`: a PyTree of the non-array leaves that also define the inputs
      (default none).
    """
    import jax

    h = hashlib.sha256()
    for path, a in jax.tree.flatten_with_path(arrays)[0]:
        a = np.ascontiguousarray(a)
        h.update(f"{jax.tree_util.keystr(path)}|{a.dtype.str}|{a.shape}|".encode())
        h.update(a.tobytes())
    for path, v in jax.tree.flatten_with_path(static)[0]:
        plain = isinstance(v, (bool, int, float, complex, str))
        text = repr(v) if plain else type(v).__name__
        h.update(f"{jax.tree_util.keystr(path)}={text}|".encode())
    return h.hexdigest()


def provenance() -> dict:
    """What produced a result: the versions of energyjax and the libraries it runs on,
    Python, the platform and JAX's devices, whether 64-bit mode is on, the time (UTC),
    and the git commit of the source tree (with `git_dirty` true if it had uncommitted
    changes or untracked files; both `None` outside a checkout of energyjax, e.g. an
    installed copy). Every results folder the `energyjax` command writes records it
    (`provenance.json`)."""
    import datetime
    import importlib.metadata
    import platform
    import subprocess
    import sys

    import jax

    versions = {}
    for dist in ("energyjax", "jax", "jaxlib", "diffrax", "equinox", "optimistix", "optax",
                 "numpy"):
        try:
            versions[dist] = importlib.metadata.version(dist)
        except importlib.metadata.PackageNotFoundError:
            versions[dist] = None
    source = Path(__file__).resolve().parent.parent
    commit = dirty = None
    try:
        run = dict(cwd=source, capture_output=True, text=True, timeout=10, check=True)
        top = subprocess.run(["git", "rev-parse", "--show-toplevel"], **run).stdout.strip()
        # only a checkout of energyjax itself (not one that holds an installed copy)
        if Path(top).resolve() == source:
            commit = subprocess.run(["git", "rev-parse", "HEAD"], **run).stdout.strip()
            # untracked files count (a new module is a change), ignored ones do not
            dirty = bool(subprocess.run(["git", "status", "--porcelain"],
                                        **run).stdout.strip())
    except (OSError, subprocess.SubprocessError):
        pass
    return dict(
        versions=versions,
        python=sys.version.split()[0],
        platform=platform.platform(),
        devices=[str(d) for d in jax.devices()],
        x64=bool(jax.config.jax_enable_x64),
        git_commit=commit,
        git_dirty=dirty,
        created=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
    )


# -- resuming a run --------------------------------------------------------------------
# The tuning loop's checkpoint and the Monte Carlo chunk store both refuse to resume a run
# that is not the one they saved, and say how the two differ, in these words.


class ResumeError(ValueError):
    """A saved run that cannot be resumed from: unreadable, of another version, or
    written by another run (the message names the file and what differs). The tuning
    checkpoint's `CheckpointError` and the chunk store's `StoreError` are both one."""


def short(value: Any, limit: int = 60) -> str:
    """`value` as a refusal quotes it: JSON (floats by `repr`), cut to `limit` characters."""
    text = repr(value) if isinstance(value, float) else json.dumps(value, default=repr)
    return text if len(text) <= limit else text[:limit - 3] + "..."


_MISSING = object()


def differences(saved: Any, current: Any, *, describe: Callable[[str, Any], str] | None = None,
                depth: int | None = None, prefix: str = "") -> list[str]:
    """How two fingerprints (JSON-able trees of dicts) differ, one entry per differing
    field: `"options.seed: 3 there, 4 here"` (`there`: the saved run, `here`: this one;
    a field one of them lacks is `absent`). `describe(name, value)` may word a field's
    value (default `short`); `depth` stops the descent into nested objects at that many
    levels (default: to the leaves)."""
    word = describe or (lambda name, value: short(value))

    def show(name, value):
        return "absent" if value is _MISSING else word(name, value)

    deeper = depth is None or prefix.count(".") < depth
    if isinstance(saved, dict) and isinstance(current, dict) and deeper:
        out = []
        for key in list(current) + [k for k in saved if k not in current]:
            a, b = saved.get(key, _MISSING), current.get(key, _MISSING)
            if a != b:
                out += differences(a, b, describe=describe, depth=depth,
                                   prefix=f"{prefix}{key}.")
        return out
    name = prefix.rstrip(".") or "fingerprint"
    return [f"{name}: {show(name, saved)} there, {show(name, current)} here"]


def refusal(path, what: str, saved: Any, current: Any, remedy: str, **kw) -> str:
    """The one message of a refused resume: `"<path> <what> (<differences>): <remedy>"`."""
    return f"{path} {what} ({'; '.join(differences(saved, current, **kw))}): {remedy}"
