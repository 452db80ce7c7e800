"""Construction-time checks of concrete parameter values."""

import jax
import jax.numpy as jnp
import numpy as np


def _concrete(value):
    """Return a NumPy view of `value`, or `None` when it is a tracer."""
    if isinstance(value, jax.core.Tracer):
        return None
    try:
        return np.asarray(value, dtype=float)
    except (TypeError, jax.errors.TracerArrayConversionError):
        return None


def check_positive(name: str, value) -> None:
    """Raise `ValueError` if a concrete `value` is not finite and > 0."""
    arr = _concrete(value)
    if arr is None:
        return
    if not np.all(np.isfinite(arr)) or not np.all(arr > 0):
        raise ValueError(f"{name} must be finite and > 0, got {arr.tolist()}")


def check_nonnegative(name: str, value) -> None:
    arr = _concrete(value)
    if arr is None:
        return
    if not np.all(np.isfinite(arr)) or not np.all(arr >= 0):
        raise ValueError(f"{name} must be finite and >= 0, got {arr.tolist()}")


def check_finite(name: str, value) -> None:
    arr = _concrete(value)
    if arr is None:
        return
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {arr.tolist()}")


def as_float(value):
    return jnp.asarray(value, dtype=float)
