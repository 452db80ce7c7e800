"""Batched evaluation in chunks: `vmap` inside, a sequential loop over chunks,
and the chunks shared out over every JAX device.

A vmapped adaptive solve runs every sample of a batch to the batch's largest
step count, and holds every sample's working memory at once. Chunks bound both:
memory grows with the chunk, not with the batch, and the step-count penalty is
taken per chunk. Samples never interact, and padding repeats a real sample whose
results are dropped, but results depend at round-off on the chunk size and the
number of devices: XLA compiles each batch width separately. A batch of one
sample is compiled as unbatched code, which is furthest from the others (up to
0.6 % and other step counts with the benchmark controller, 4e-10 relative with
FBLC); `energyjax.run_chunks` pads such chunks to two, `chunked_vmap` does not.
Chunk sizes from 2 to 32 gave the same bits, 64 (the default) too but for one value
at 2e-16, and 128 differed by at most 4e-6 of an output's largest value, with the same statuses and step counts
(`benchmarks/chunk_roundoff.py`, via `run_chunks`; see `energyjax._batch._host`).

XLA runs a vmapped CPU computation on one core. To use more, ask for one CPU
device per core before JAX starts, ``XLA_FLAGS=--xla_force_host_platform_device_count=2``,
and pass ``devices="all"``.

One engine, two drivers: both split a batch into chunks of `DEFAULT_CHUNK_SIZE` samples
(64: the fastest of 32–256 on the benchmark scenario, 7–29 % ahead of 128 in each of
three runs, BENCHMARKS.md) and share
the chunks over several devices with `jax.shard_map` on the 1-D mesh `sample_mesh`.
`chunked_vmap` loops over the chunks inside one traced program (`jax.lax.map`), so it
composes with `jit` and differentiation (tuning); `energyjax.run_chunks` loops from
the host, so each chunk can be stored as it finishes (Monte Carlo).
"""

import equinox as eqx
import jax

from ._devices import batch_size, device_split, pad, shard_over

#: samples per chunk, for `chunked_vmap`, `run_chunks` and the tuning problems
DEFAULT_CHUNK_SIZE = 64


def chunked_vmap(fn, chunk_size: int = DEFAULT_CHUNK_SIZE, *, devices=None):
    """`vmap(fn)` over the leading axis of every array leaf of the arguments,
    evaluated `chunk_size` samples at a time on each device (`jax.lax.map` over
    `vmap`). 64 and 128 were the fastest of 32–256 on the benchmark scenario
    (BENCHMARKS.md): larger chunks fall out of cache, smaller ones pay the loop
    overhead.

    `devices`: `None` (default) runs on the default device; `"all"` (every device
    of `jax.devices()`) or a list splits the chunks over them with `jax.shard_map`.
    Forward-mode gradients (`diffrax.ForwardMode`, what tuning uses) work on every
    device; reverse mode through the multi-device map is not tested.

    Non-array leaves are shared by all samples. Quantities common to the batch
    (gains being tuned, say) go in by closure. Batch sizes that are not a
    multiple of `chunk_size` times the number of devices are padded up to one.
    Results agree across chunk sizes and device counts to round-off, not bit for bit
    (the module's docstring has the measured sizes); a chunk of one sample
    (`chunk_size=1`, or a batch of one per device) differs the most.
    """
    if not isinstance(chunk_size, int) or chunk_size < 1:
        raise ValueError(f"chunk_size must be a positive int, got {chunk_size!r}")

    def mapped(*args):
        arrays, static = eqx.partition(args, eqx.is_array)
        n = batch_size(arrays, "chunked_vmap")
        devs, per_device = device_split(n, devices)
        n_dev = len(devs)
        chunk = min(chunk_size, per_device)
        per_dev = -(-n // (chunk * n_dev))
        total = per_dev * chunk * n_dev

        def split(a):
            return a.reshape((n_dev * per_dev, chunk) + a.shape[1:])

        def run(chunk_arrays):
            return jax.vmap(lambda arr: fn(*eqx.combine(arr, static)))(chunk_arrays)

        def loop(chunks):
            return jax.lax.map(run, chunks)

        chunks = jax.tree.map(split, pad(arrays, total))
        # each device maps over its `per_dev` consecutive chunks
        out = loop(chunks) if n_dev == 1 else shard_over(loop, devs)(chunks)
        return jax.tree.map(lambda a: a.reshape((total,) + a.shape[2:])[:n], out)

    return mapped
