r"""The host loop: `run_chunks` evaluates a batch chunk by chunk from Python, sharded
over devices, each chunk stored as it finishes (`ChunkStore`) so that a killed run
resumes. The engine of batched Monte Carlo, beside `chunked_vmap` and `pooled_solve`.

`run_chunks(fn, inputs, chunk_size, devices=...)` evaluates a per-sample function
over a batch, one chunk at a time from a host loop: every chunk has the same shape
(the last is padded by repeating sample 0, whose copies are dropped), so one
compiled program serves the whole run and memory is bounded by the chunk. With
several devices each chunk is split over them with `jax.shard_map` on a 1-D mesh
(axis `"samples"`): JAX's own sharding, no per-device code. With `store=` each
chunk's outputs go to disk as the chunk finishes (`ChunkStore`), so a killed run
continues from its complete chunks and ends with the same bits as an
uninterrupted one.

Samples never interact, but a sample's result depends at round-off on the width
XLA compiled the chunk for: a batch of one sample is compiled as unbatched code
(so `run_chunks` gives every device at least two samples), and wide batches get
other loop code; an adaptive solve can amplify the difference. Measured with
`benchmarks/chunk_roundoff.py` on an AVX-512 CPU (8 samples against chunk size 8;
FBLC, SMC and the benchmark controller): every chunk size measured from 1 to 32
(1, 2, 3, 5, 6, 7, 16, 32; not each with every controller) gave the same bits, 64
too but for one value at 2e-16; chunk size 128 differed by at most 1e-11 (FBLC),
3e-7 (SMC) and 4e-6 (benchmark controller, `wear`) of the largest value of an
output over the batch, and four devices by 5e-12 (FBLC); statuses and step counts
were always the same. Those runs were under integral-only step-size control. Under the
PI default (`benchmarks/results/chunk_roundoff_pi.log`: FBLC, `--devices 4`) chunk sizes
1 to 128 on one device gave the same bits, unpadded batches of one differed by 1.9e-8 and
four devices by 1.2e-7 of the largest value of an output (`overshoot`, a small
difference of voltages), with the same statuses and step counts; in the sharded test's
case (RLC + FBLC, constant load, `tests/test_montecarlo.py`) by up to 2e-8.

Across hosts: after `jax.distributed.initialize(...)` on every process,
`devices="all"` is the global device list. Every process runs the same host loop
over the same inputs, puts its own shards of each chunk on its own devices
(`jax.make_array_from_callback`), and gathers the results from every process
(`multihost_utils.process_allgather`), so each process returns the whole batch.
Tested with two CPU processes of two devices each (`tests/test_montecarlo.py`).
"""

import hashlib
import json
import os
import zipfile
from pathlib import Path

import equinox as eqx
import jax
import numpy as np

from ..io import ResumeError, atomic_file, dumps, refusal, short, tree_digest, write_json
from ._chunks import DEFAULT_CHUNK_SIZE
from ._devices import batch_size, resolve_devices, sample_mesh, shard_over

#: the fields every manifest holds (`run_chunks` writes them all)
_MANIFEST_KEYS = ("format", "n", "chunk_size", "devices", "inputs", "fingerprint", "outputs")
#: `manifest.json`'s layout version
STORE_FORMAT = 1


def chunk_function(fn, devices=None, *, batched=False):
    """`jit(vmap(fn))` over one chunk (`jit(fn)` with `batched`: `fn` maps a whole chunk),
    sharded over `devices` with `jax.shard_map` when there are several (the chunk's
    leading axis is split over them)."""
    devs = resolve_devices(devices)
    mapped = fn if batched else jax.vmap(fn)
    if len(devs) == 1:
        return jax.jit(mapped), None
    from jax.sharding import NamedSharding

    return jax.jit(shard_over(mapped, devs)), NamedSharding(*sample_mesh(devs))


def run_chunks(fn, inputs, chunk_size=DEFAULT_CHUNK_SIZE, *, devices=None, progress=None, store=None,
               fingerprint=None, batched=False):
    """`fn` (one sample → PyTree of arrays) over the leading axis of `inputs`,
    `chunk_size` samples at a time.

    **Arguments:**

    - `fn`: one sample's inputs → a PyTree of arrays (the sample's outputs); with
      `batched=True`, a chunk's inputs (leading axis) → the chunk's outputs (leading
      axis), e.g. through `simulate(..., batching=Pooled(...))`, whose lanes are refilled within the chunk.
    - `inputs`: a PyTree whose array leaves share a leading batch axis of size `n`;
      its other leaves are shared by every sample.
    - `chunk_size`: samples per compiled call (the last chunk is padded with copies of
      sample 0, whose results are dropped).
    - `devices`: `None` (this process's first device), `"all"` (every process's, after
      `jax.distributed.initialize`) or a list: each chunk is sharded over them
      (`chunk_size` must then be a multiple of their number).
    - `progress`: `progress(done, total)` is called after every chunk (computed or
      loaded from `store`).
    - `store`: a folder (`str` or path) that receives each chunk's outputs as the chunk
      finishes (`ChunkStore`). If the folder already holds chunks of this same run
      (same `n`, `chunk_size`, device count, inputs, output structure and
      `fingerprint`), they are loaded instead of recomputed, so a killed run
      continues where it stopped; a folder of another run raises `ValueError` naming
      what differs. Single-process only.
    - `fingerprint`: JSON-able description of the run (e.g. its configuration),
      recorded in the store's manifest and compared on resume.

    **Returns:** the stacked outputs (leading axis `n`) as NumPy arrays. With a
    `store` they are read-only memory-mapped `.npy` files in `<store>/outputs/`, and
    the run holds one chunk in memory at a time.

    The results depend on `chunk_size` and the number of devices at round-off
    only (see the module's docstring for the measured sizes; statuses and step counts
    were the same). Every device gets at least two samples per call (a chunk of one
    is padded to two): XLA compiles a batch of one as unbatched code, which moved
    results by up to 0.6 % and changed step counts (benchmark controller) before.
    A store fixes the chunk size and device count, so a resumed run is bit-identical
    to an uninterrupted one.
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
    if n == 0:
        raise ValueError("run_chunks: the batch is empty (every input has a leading axis of "
                         "length 0); give it at least one sample")
    host = jax.tree.map(np.asarray, arrays)
    if store is not None and not isinstance(store, ChunkStore):
        store = ChunkStore(store)
    if store is not None:
        if jax.process_count() > 1:
            raise ValueError("run_chunks(store=...) runs in one process only (every "
                             "process would write the same files)")
        manifest = dict(format=STORE_FORMAT, n=n, chunk_size=chunk_size,
                        devices=dict(count=len(devs), platform=devs[0].platform),
                        inputs=tree_digest(host, static), fingerprint=fingerprint)
        store.check(manifest)  # another run's folder is refused before any compute
    compiled, sharding = chunk_function(lambda a: fn(eqx.combine(a, static)), devs,
                                        batched=batched)

    # XLA compiles a batch of one as unbatched code, whose round-off differs (and an
    # adaptive solve can amplify it into other step counts): every device gets at
    # least two samples, so that a chunk of one gives the bits of small chunks
    width = max(chunk_size, 2 * len(devs))

    def take(start, stop):
        def one(a):
            part = a[start:stop]
            if stop - start < width:
                part = np.concatenate([part, np.repeat(a[:1], width - (stop - start), 0)])
            return part

        return jax.tree.map(one, host)

    def compute(start, stop):
        chunk = take(start, stop)
        if sharding is not None:
            chunk = jax.tree.map(lambda a: _put(a, sharding), chunk)
        return jax.tree.map(lambda a: _host(a)[: stop - start], compiled(chunk))

    bounds = [(start, min(start + chunk_size, n)) for start in range(0, n, chunk_size)]
    if store is None:
        outs = []
        for start, stop in bounds:
            outs.append(compute(start, stop))
            if progress is not None:
                progress(stop, n)
        return jax.tree.map(lambda *parts: np.concatenate(parts), *outs)

    shapes = jax.eval_shape(compiled, take(*bounds[0]))  # traced once, reused by the call
    leaves, treedef = jax.tree.flatten_with_path(shapes)
    manifest["outputs"] = [
        dict(name=name, shape=list(s.shape[1:]), dtype=np.dtype(s.dtype).str)
        for name, (_, s) in zip(_leaf_names(leaves), leaves)]
    writer = store.open(manifest)
    for k, (start, stop) in enumerate(bounds):
        out = store.load(k, start, stop)
        if out is None:
            out = treedef.flatten_up_to(compute(start, stop))
            store.save(k, start, stop, out)
        writer.write(start, out)
        if progress is not None:
            progress(stop, n)
    return jax.tree.unflatten(treedef, writer.close())


def _leaf_names(leaves):
    """File-name-safe, unique names of output leaves (`y`, `plant.R`, ...)."""
    names = []
    for i, (path, _) in enumerate(leaves):
        name = jax.tree_util.keystr(path, simple=True, separator=".")
        name = "".join(c if c.isalnum() or c in "._-" else "_" for c in name).strip(".")
        if not name or name in names:
            name = f"{name or 'leaf'}-{i}"
        names.append(name)
    return names


class StoreError(ResumeError):
    """A chunk store (`run_chunks(store=...)`) that cannot be used for this run: its
    manifest is not a run's, or it holds the chunks of another run (the message names
    what differs). A `ValueError`."""


class ChunkStore:
    """A folder of `run_chunks` results, one file per chunk, written as each chunk
    finishes, so that a run killed part-way continues from its complete chunks.

    Layout of `path`:

    - `manifest.json`: the run it belongs to: `n`, `chunk_size`, `devices` (count,
      platform), `inputs` (`energyjax.io.tree_digest`), `outputs` (each leaf's name,
      per-sample shape and dtype), the caller's `fingerprint`. A resume with any of
      them different raises `ValueError` naming the fields.
    - `00000.npz`, `00001.npz`, ...: chunk k, samples `k*chunk_size` to
      `min((k+1)*chunk_size, n) - 1`, one array per output leaf (keys `"0"`, `"1"`,
      ... in the manifest's order), `__rows__` (its first and one-past-last sample)
      and `__run__`, the manifest's digest. Written to a temporary file and
      `os.replace`d, so a kill leaves a chunk whole or absent; a file that does not
      load, fails a CRC-32 check, or holds other rows, other shapes or another run's
      digest is recomputed.
    - `outputs/<name>.npy`: the whole batch per leaf, assembled as the chunks are
      done and put in place when the last one is.
    """

    def __init__(self, path):
        self.path = Path(path)

    @property
    def manifest_path(self) -> Path:
        return self.path / "manifest.json"

    def manifest(self):
        """The stored manifest, or `None` if there is none."""
        if not self.manifest_path.exists():
            return None
        try:
            manifest = json.loads(self.manifest_path.read_text())
        except ValueError as e:
            raise StoreError(f"{self.manifest_path} is not a run's manifest ({e}): use "
                             "another folder, or delete it to start over") from None
        missing = (sorted(set(_MANIFEST_KEYS) - set(manifest))
                   if isinstance(manifest, dict) else None)
        if missing is None or missing:
            what = (f"a JSON {type(manifest).__name__}" if missing is None
                    else "missing " + ", ".join(missing))
            raise StoreError(f"{self.manifest_path} is not a run's manifest ({what}): use "
                             "another folder, or delete it to start over")
        return manifest

    def chunk_path(self, k: int) -> Path:
        return self.path / f"{k:05d}.npz"

    def check(self, manifest):
        """Raise `StoreError` if the folder holds another run than `manifest`
        describes (its fields present in both are compared)."""
        old = self.manifest()
        if old is None:
            return
        new = json.loads(dumps(manifest))
        shared = [k for k in new if k in old]
        there, here = {k: old[k] for k in shared}, {k: new[k] for k in shared}
        if there != here:
            raise StoreError(refusal(self.path, "holds the chunks of another run", there, here,
                                     "use another folder, or delete it to start over",
                                     describe=_describe))

    def open(self, manifest):
        """Check `manifest` against the folder (see `check`), record it, clear stale
        temporary files and return the writer of the stacked outputs."""
        self.check(manifest)
        self.path.mkdir(parents=True, exist_ok=True)
        if self.manifest() is None:
            write_json(self.manifest_path, manifest)
        self._run = hashlib.sha256(self.manifest_path.read_bytes()).hexdigest()
        self._outputs = manifest["outputs"]
        for tmp in [*self.path.glob(".*.tmp"), *self.path.glob("outputs/.*.tmp")]:
            tmp.unlink()
        return _Stacked(self.path / "outputs", manifest["n"], self._outputs)

    def load(self, k: int, start: int, stop: int):
        """Chunk `k`'s output leaves (samples `start` to `stop - 1`), or `None` if its
        file is absent or unusable."""
        path = self.chunk_path(k)
        if not path.exists():
            return None
        try:
            with open(path, "rb") as f, np.load(f, allow_pickle=False) as z:
                rows = z["__rows__"].tolist()
                if str(z["__run__"]) != self._run or rows != [start, stop]:
                    return None
                leaves = [z[str(i)] for i in range(len(self._outputs))]
        except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile):
            return None
        for a, spec in zip(leaves, self._outputs):
            if a.shape != (stop - start, *spec["shape"]) or a.dtype.str != spec["dtype"]:
                return None
        return leaves

    def save(self, k: int, start: int, stop: int, leaves):
        """Write chunk `k` atomically (`energyjax.io.atomic_file`)."""
        with atomic_file(self.chunk_path(k), "wb") as f:
            np.savez(f, __run__=np.array(self._run), __rows__=np.array([start, stop]),
                     **{str(i): np.asarray(a) for i, a in enumerate(leaves)})


class _Stacked:
    """The whole batch per output leaf, written chunk by chunk into temporary
    memory-mapped `.npy` files that `close` puts in place."""

    def __init__(self, folder, n, outputs):
        folder.mkdir(parents=True, exist_ok=True)
        self.final = [folder / f"{o['name']}.npy" for o in outputs]
        self.tmp = [p.with_name(f".{p.name}.tmp") for p in self.final]
        self.maps = [np.lib.format.open_memmap(t, mode="w+", dtype=np.dtype(o["dtype"]),
                                               shape=(n, *o["shape"]))
                     for t, o in zip(self.tmp, outputs)]

    def write(self, start, leaves):
        for m, a in zip(self.maps, leaves):
            m[start:start + len(a)] = a

    def close(self):
        for m, t, p in zip(self.maps, self.tmp, self.final):
            m.flush()
            os.replace(t, p)
        del self.maps
        return [np.load(p, mmap_mode="r") for p in self.final]


def _describe(key, value):
    """A manifest field as the refusal names it."""
    if key == "inputs" and isinstance(value, str):
        return f"digest {value[:12]}"
    if key == "outputs" and isinstance(value, list):
        try:
            return "[" + ", ".join(f"{o['name']}: {np.dtype(o['dtype']).name}{o['shape']}"
                                   for o in value) + "]"
        except (KeyError, TypeError):
            pass
    return short(value)


def _put(a, sharding):
    """A host array as a global array: each process supplies its own devices' shards."""
    return jax.make_array_from_callback(a.shape, sharding, lambda index: a[index])


def _host(a):
    """A global array as one NumPy array on every process."""
    if a.is_fully_addressable:
        return np.asarray(a)
    from jax.experimental import multihost_utils

    return np.asarray(multihost_utils.process_allgather(a, tiled=True))
