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


def check_scalar(name: str, value) -> None:
    """Raise `TypeError` if a concrete `value` is not a scalar (a list or an array of
    several numbers where one is meant). Tracers and batched leaves (under `vmap`) pass."""
    if isinstance(value, jax.core.Tracer):
        return
    if isinstance(value, (list, tuple, dict, str)):
        raise TypeError(f"{name} must be a real scalar, got {type(value).__name__} {value!r}")
    try:
        shape = np.shape(value)
    except Exception:  # noqa: BLE001  (not array-like at all)
        raise TypeError(f"{name} must be a real scalar, got {type(value).__name__}") from None
    if shape != ():
        raise TypeError(f"{name} must be a real scalar, got an array of shape {shape}")
