"""One trace per argument structure for the functions a solve traces many times.

diffrax traces a solver's step several times per solve (the loop's body, its shape, the
first step, the event's root find), and a step traces the vector field once per place
it is needed: its value, the Jacobian's jvps, the stages, the dense output. Each trace
of a closed loop is thousands of operations built in Python. Wrapped here, a method is
traced once per structure of its arguments (their shapes, dtypes and the static fields
of its module) and each later call reuses that trace: a `jit` inside the computation,
which XLA inlines, so the compiled program is the same. vmap, jvp and grad transform
the one trace rather than tracing the function again.
"""

import functools

import equinox as eqx
import jax.numpy as jnp


def trace_once(method):
    """Decorate a method of an `eqx.Module` so that it is traced once per argument
    structure (`eqx.filter_jit`: arrays are traced, other leaves are static). Positional
    arguments that are Python floats (a time) are made arrays, so that they are traced
    too, not static values that would compile anew for each time."""
    jitted = eqx.filter_jit(method)

    @functools.wraps(method)
    def wrapper(self, *args, **kwargs):
        args = [jnp.asarray(a) if isinstance(a, float) else a for a in args]
        return jitted(self, *args, **kwargs)

    return wrapper
