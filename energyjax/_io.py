"""Strict JSON output: what `energyjax` writes parses with any JSON parser.

Python's `json` writes `NaN` and `Infinity`, which are not JSON. Results written for
users carry them as `null` (`jsonable`); files that must round-trip every float
exactly (checkpoints) tag them instead (`encode_floats` / `decode_floats`).
"""

import json
import math
import os
import tempfile
from pathlib import Path

import numpy as np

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


def jsonable(obj):
    """`obj` with every non-finite float replaced by `None` (JSON `null`), NumPy and
    JAX values as Python ones."""
    obj = _plain(obj)
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    return obj


def encode_floats(obj):
    """`obj` with non-finite floats as `{"float": "nan" | "inf" | "-inf"}`: strict JSON
    that `decode_floats` turns back into the same floats."""
    obj = _plain(obj)
    if isinstance(obj, float) and not math.isfinite(obj):
        return {"float": "nan" if math.isnan(obj) else ("inf" if obj > 0 else "-inf")}
    if isinstance(obj, dict):
        return {str(k): encode_floats(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [encode_floats(v) for v in obj]
    return obj


def decode_floats(obj):
    """The inverse of `encode_floats`."""
    if isinstance(obj, dict):
        if set(obj) == {"float"} and obj["float"] in _TAGS:
            return _TAGS[obj["float"]]
        return {k: decode_floats(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [decode_floats(v) for v in obj]
    return obj


def dumps(obj, **kw) -> str:
    """Strict JSON text of `obj` (non-finite floats as `null`)."""
    return json.dumps(jsonable(obj), allow_nan=False, **kw)


def write_json(path, obj, *, indent=2, atomic=True):
    """Write `obj` as strict JSON (non-finite floats as `null`) to `path`; atomically
    by default (a temporary file in the same folder, `os.replace`d over the old one,
    so that a kill leaves the old file or the new one)."""
    write_text(path, dumps(obj, indent=indent) + "\n", atomic=atomic)


def write_text(path, text: str, *, atomic=True):
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not atomic:
        path.write_text(text)
        return
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def provenance() -> dict:
    """What produced a result: the versions of energyjax and the libraries it runs on,
    Python, the platform and JAX's devices, the time, and the git commit of the source
    tree (with `dirty` true if it had uncommitted changes or untracked files; `None`
    outside a checkout of energyjax, e.g. an installed copy).
    Every results folder the `energyjax` command writes records it."""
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
