r"""Batched Monte Carlo: a chunked, sharded evaluation engine and the theorem checks.

`run_chunks(fn, inputs, chunk_size, devices=...)` evaluates a per-sample function
over a batch, one chunk at a time from a host loop: every chunk has the same shape
(the last is padded by repeating sample 0, whose copies are dropped), so one
compiled program serves the whole run and memory is bounded by the chunk. With
several devices each chunk is split over them with `jax.shard_map` on a 1-D mesh
(axis `"samples"`): JAX's own sharding, no per-device code. Samples never
interact, so results do not depend on the chunk size or the number of devices.

Across hosts: after `jax.distributed.initialize(...)` on every process,
`devices="all"` is the global device list. Every process runs the same host loop
over the same inputs, puts its own shards of each chunk on its own devices
(`jax.make_array_from_callback`), and gathers the results from every process
(`multihost_utils.process_allgather`), so each process returns the whole batch.
Tested with two CPU processes of two devices each (`tests/test_montecarlo.py`).

The theorem checks are pure functions of saved trajectories:

- FBLC (eq. FBLC): with $\dot Q^m = 0$ the error obeys $\ddot e = -K_1 e - K_2 \dot e$;
  $\dot Q^m$ drives it, and the paper's condition for convergence is
  $|\dot Q^m| \le K_2 |p - p^{ref}|$. `fblc_condition` returns the fraction of the
  saved instants where it held, `converged` whether the error ended within a tolerance.
- SMC: with $|\dot Q^m| \le \bar M < M_\circ$, the surface is reached within
  $|\sigma(0)| / (M_\circ - \bar M)$; `smc_reaching_bound` returns that bound with
  $\bar M = \max_t |\dot Q^m|$ and whether it applies ($M_\circ > \bar M$).
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._batch import batch_size, resolve_devices
from ._solution import STATUS_NAMES

#: `Status` codes plus one that only Monte Carlo assigns
MC_STATUS_NAMES = STATUS_NAMES + ("left_region",)
LEFT_REGION = len(STATUS_NAMES)


def chunk_function(fn, devices=None):
    """`jit(vmap(fn))` over one chunk, sharded over `devices` with `jax.shard_map`
    when there are several (the chunk's leading axis is split over them)."""
    devs = resolve_devices(devices)
    batched = jax.vmap(fn)
    if len(devs) == 1:
        return jax.jit(batched), None
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    mesh = Mesh(np.array(devs), ("samples",))
    spec = PartitionSpec("samples")
    mapped = jax.shard_map(batched, mesh=mesh, in_specs=(spec,), out_specs=spec,
                           check_vma=False)
    return jax.jit(mapped), NamedSharding(mesh, spec)


def run_chunks(fn, inputs, chunk_size=256, *, devices=None, progress=None):
    """`fn` (one sample → PyTree of arrays) over the leading axis of `inputs`,
    `chunk_size` samples at a time. Returns the stacked outputs as NumPy arrays.

    `devices`: `None` (this process's first device), `"all"` (every process's, after
    `jax.distributed.initialize`) or a list: each chunk is sharded over them
    (`chunk_size` must then be a multiple of their number).
    `progress(done, total)` is called after every chunk.
    """
    if not isinstance(chunk_size, int) or chunk_size < 1:
        raise ValueError(f"chunk_size must be a positive int, got {chunk_size!r}")
    devs = resolve_devices(devices)
    if chunk_size % len(devs):
        raise ValueError(
            f"chunk_size ({chunk_size}) must be a multiple of the number of devices ({len(devs)})"
        )
    arrays, static = eqx.partition(inputs, eqx.is_array)
    n = batch_size(arrays, "run_chunks")
    host = jax.tree.map(np.asarray, arrays)
    compiled, sharding = chunk_function(lambda a: fn(eqx.combine(a, static)), devs)
    outs = []
    for start in range(0, n, chunk_size):
        stop = min(start + chunk_size, n)

        def take(a):
            part = a[start:stop]
            if stop - start < chunk_size:
                part = np.concatenate([part, np.repeat(a[:1], chunk_size - (stop - start), 0)])
            return part

        chunk = jax.tree.map(take, host)
        if sharding is not None:
            chunk = jax.tree.map(lambda a: _put(a, sharding), chunk)
        out = jax.tree.map(lambda a: _host(a)[: stop - start], compiled(chunk))
        outs.append(out)
        if progress is not None:
            progress(stop, n)
    return jax.tree.map(lambda *parts: np.concatenate(parts), *outs)


def _put(a, sharding):
    """A host array as a global array: each process supplies its own devices' shards."""
    return jax.make_array_from_callback(a.shape, sharding, lambda index: a[index])


def _host(a):
    """A global array as one NumPy array on every process."""
    if a.is_fully_addressable:
        return np.asarray(a)
    from jax.experimental import multihost_utils

    return np.asarray(multihost_utils.process_allgather(a, tiled=True))


def fblc_condition(Qdot_m, p_error, K2, valid=None):
    r"""Fraction of the saved instants where $|\dot Q^m| \le K_2 |p - p^{ref}|$
    (the condition of the FBLC theorem), over `valid` instants (default: finite ones)."""
    Qdot_m, p_error = jnp.asarray(Qdot_m), jnp.asarray(p_error)
    if valid is None:
        valid = jnp.isfinite(Qdot_m) & jnp.isfinite(p_error)
    held = (jnp.abs(Qdot_m) <= K2 * jnp.abs(p_error)) & valid
    return jnp.sum(held) / jnp.maximum(jnp.sum(valid), 1)


def converged(error, tol):
    """Whether `error` (on the save grid) ends within `tol` and is finite."""
    last = jnp.asarray(error)[-1]
    return jnp.isfinite(last) & (jnp.abs(last) <= tol)


def smc_reaching_bound(sigma0, M0, Qdot_m):
    r"""`(bound, applies)`: $|\sigma(0)| / (M_\circ - \bar M)$ with
    $\bar M = \max_t |\dot Q^m|$ over the finite saved values; it applies where
    $M_\circ > \bar M$ (`bound` is `inf` otherwise)."""
    Qdot_m = jnp.asarray(Qdot_m)
    M_bar = jnp.max(jnp.where(jnp.isfinite(Qdot_m), jnp.abs(Qdot_m), 0.0))
    applies = M0 > M_bar
    bound = jnp.where(applies, jnp.abs(sigma0) / jnp.where(applies, M0 - M_bar, 1.0), jnp.inf)
    return bound, applies
