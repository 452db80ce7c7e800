"""Devices for a batch: which ones, the 1-D mesh over them, and the one padding rule.

Every batching strategy splits a batch's leading axis over devices the same way: the
batch is padded up to a multiple of what the devices take, by repeating its first
sample (whose extra results are dropped), and each device gets one contiguous part.
"""

import jax
import jax.numpy as jnp
import numpy as np


def sample_mesh(devices):
    """`(mesh, spec)`: the 1-D mesh over `devices` (axis `"samples"`) and the partition
    that splits a leading batch axis over it."""
    from jax.sharding import Mesh, PartitionSpec

    return Mesh(np.array(devices), ("samples",)), PartitionSpec("samples")


def shard_over(fn, devices):
    """`fn` of arrays with a leading axis, that axis split over `devices` with
    `jax.shard_map` (each device runs `fn` on its part)."""
    mesh, spec = sample_mesh(devices)
    return jax.shard_map(fn, mesh=mesh, in_specs=(spec,), out_specs=spec, check_vma=False)


def batch_size(arrays, who: str) -> int:
    """The leading axis that every array leaf of `arrays` shares (`who` names the
    caller in the error)."""
    leaves = jax.tree.leaves(arrays)
    if not leaves:
        raise ValueError(f"{who} needs at least one array argument to map over")
    sizes = {leaf.shape[0] if leaf.ndim else None for leaf in leaves}
    if len(sizes) != 1 or None in sizes:
        raise ValueError(
            f"every array argument must share one leading batch axis, got leading sizes "
            f"{sorted(s for s in sizes if s is not None)}"
            + (" and scalars" if None in sizes else "")
        )
    (n,) = sizes
    return n


def resolve_devices(devices) -> list:
    """`None` → this process's first device; `"all"` → `jax.devices()` (every
    process's, after `jax.distributed.initialize`); a list → itself."""
    if devices is None:
        return jax.local_devices()[:1]
    if isinstance(devices, str):
        if devices != "all":
            raise ValueError(f"devices must be None, 'all' or a list, got {devices!r}")
        return jax.devices()
    return list(devices)


def pad(tree, total: int):
    """Every array leaf of `tree` (leading axis `n <= total`) padded to `total` rows by
    repeating its first row: the one padding rule of every strategy."""

    def grow(a):
        extra = total - a.shape[0]
        return jnp.concatenate([a, jnp.repeat(a[:1], extra, axis=0)]) if extra else a

    return jax.tree.map(grow, tree)


def device_split(n: int, devices) -> tuple[list, int]:
    """`(devices used, samples per device)` for a batch of `n`: at most one device per
    sample."""
    devs = resolve_devices(devices)
    n_dev = max(1, min(len(devs), n))
    return devs[:n_dev], -(-n // n_dev)
