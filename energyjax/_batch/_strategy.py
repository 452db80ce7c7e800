"""How `simulate` runs a batch: strategy objects, as diffrax takes `solver=Rodas5()`.

- `Chunks(size, devices)`: `vmap` over chunks of `size` samples, the chunks looped over
  on each device (`chunked_vmap`). Composes with `jit` and with both modes of
  differentiation. Under `vmap` a chunk runs until its slowest sample ends.
- `Pooled(lanes, devices)`: `lanes` samples integrated at once per device; a lane whose
  sample has ended takes the next one (`pooled_solve`), so only the batch's tail runs
  with idle lanes. Forward-mode derivatives only.

Both split the samples over `devices` (`None`: the default device; `"all"`; a list) with
the one padding rule of `energyjax._batch._devices`.
"""

import dataclasses

from ._chunks import DEFAULT_CHUNK_SIZE, chunked_vmap

#: lanes per device of `Pooled`
DEFAULT_LANES = 64


def _devices(devices):
    if devices is None or devices == "all":
        return devices
    if isinstance(devices, str):
        raise ValueError(f"devices must be None, 'all' or a sequence of jax devices, got "
                         f"{devices!r}")
    try:
        return tuple(devices)
    except TypeError:
        raise TypeError(f"devices must be None, 'all' or a sequence of jax devices, got "
                        f"{type(devices).__name__}") from None


def _count(name, value):
    if not isinstance(value, int) or isinstance(value, bool) or value < 1:
        raise ValueError(f"{name} must be an int >= 1, got {value!r}")


@dataclasses.dataclass(frozen=True)
class AbstractBatching:
    """How a batch of samples is integrated (`simulate(..., batching=...)`)."""

    def __post_init__(self):
        object.__setattr__(self, "devices", _devices(self.devices))


@dataclasses.dataclass(frozen=True)
class Chunks(AbstractBatching):
    """`vmap` in chunks of `size` samples, looped over on each of `devices`.

    64 and 128 were the fastest chunk sizes of 32–256 on the benchmark scenario (larger
    chunks fall out of cache, smaller ones pay the loop's overhead). Results agree across
    chunk sizes and device counts to round-off, not bit for bit: XLA compiles each batch
    width separately, and a chunk of one sample differs the most.
    """

    size: int = DEFAULT_CHUNK_SIZE
    devices: object = None

    def __post_init__(self):
        _count("Chunks.size", self.size)
        super().__post_init__()

    def map(self, fn):
        """`fn` mapped over the leading axis of its array arguments, in chunks."""
        return chunked_vmap(fn, self.size, devices=self.devices)


@dataclasses.dataclass(frozen=True)
class Pooled(AbstractBatching):
    """`lanes` samples integrated at once on each of `devices`, a finished sample's lane
    refilled with the next one.

    Only the batch's tail runs with idle lanes. The statuses, steps and values are
    those of each sample solved alone, to round-off (which, as between chunk sizes under
    `vmap`, can move a step decision and change a sample's steps by a few). Forward-mode
    derivatives pass through the loop, reverse mode does not. Exact-sign SMC (a root find
    and two phases per sample) is not pooled: it runs as `Chunks(devices=devices)`.
    """

    lanes: int = DEFAULT_LANES
    devices: object = None

    def __post_init__(self):
        _count("Pooled.lanes", self.lanes)
        super().__post_init__()
