"""Batched evaluation in chunks: `vmap` inside, a sequential loop over chunks.

A vmapped adaptive solve runs every sample of a batch to the batch's largest
step count, and holds every sample's working memory at once. Chunks bound both:
memory grows with the chunk, not with the batch, and the step-count penalty is
taken per chunk. Results do not depend on the chunk size: samples never
interact, and padding repeats a real sample whose results are dropped.
"""

import equinox as eqx
import jax
import jax.numpy as jnp


def chunked_vmap(fn, chunk_size: int = 1024):
    """`vmap(fn)` over the leading axis of every array leaf of the arguments,
    evaluated `chunk_size` samples at a time (`jax.lax.map` over `vmap`).

    Non-array leaves are shared by all samples. Quantities common to the batch
    (gains being tuned, say) go in by closure. One trace and one compilation
    serve any batch size that is a multiple of `chunk_size`; other sizes are
    padded up to one.
    """
    if not isinstance(chunk_size, int) or chunk_size < 1:
        raise ValueError(f"chunk_size must be a positive int, got {chunk_size!r}")

    def mapped(*args):
        arrays, static = eqx.partition(args, eqx.is_array)
        leaves = jax.tree.leaves(arrays)
        if not leaves:
            raise ValueError("chunked_vmap needs at least one array argument to map over")
        sizes = {leaf.shape[0] if leaf.ndim else None for leaf in leaves}
        if len(sizes) != 1 or None in sizes:
            raise ValueError(
                f"every array argument must share one leading batch axis, got leading sizes "
                f"{sorted(s for s in sizes if s is not None)}"
                + (" and scalars" if None in sizes else "")
            )
        (n,) = sizes
        chunk = min(chunk_size, n)
        n_chunks = -(-n // chunk)
        pad = n_chunks * chunk - n

        def split(a):
            if pad:
                a = jnp.concatenate([a, jnp.repeat(a[:1], pad, axis=0)])
            return a.reshape((n_chunks, chunk) + a.shape[1:])

        def run(chunk_arrays):
            return jax.vmap(lambda arr: fn(*eqx.combine(arr, static)))(chunk_arrays)

        out = jax.lax.map(run, jax.tree.map(split, arrays))
        return jax.tree.map(lambda a: a.reshape((n_chunks * chunk,) + a.shape[2:])[:n], out)

    return mapped
