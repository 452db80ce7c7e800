"""Batches: the strategies `Chunks` (vmap in chunks) and `Pooled` (lanes refilled as
samples end) side by side, their engines (`chunked_vmap`, `pooled_solve`), the host loop
that stores each chunk as it finishes (`run_chunks`, `ChunkStore`) and the one device
split and padding they share."""

from ._chunks import DEFAULT_CHUNK_SIZE as DEFAULT_CHUNK_SIZE
from ._chunks import chunked_vmap as chunked_vmap
from ._devices import batch_size as batch_size
from ._devices import device_split as device_split
from ._devices import pad as pad
from ._devices import resolve_devices as resolve_devices
from ._devices import sample_mesh as sample_mesh
from ._devices import shard_over as shard_over
from ._host import ChunkStore as ChunkStore
from ._host import StoreError as StoreError
from ._host import chunk_function as chunk_function
from ._host import run_chunks as run_chunks
from ._pool import PooledSolution as PooledSolution
from ._pool import pooled_solve as pooled_solve
from ._strategy import DEFAULT_LANES as DEFAULT_LANES
from ._strategy import AbstractBatching as AbstractBatching
from ._strategy import Chunks as Chunks
from ._strategy import Pooled as Pooled
