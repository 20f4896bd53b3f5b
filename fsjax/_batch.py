"""Host-side batching of jitted calls: fixed chunk sizes, so that calls of any length share a
few compiled shapes (every stage that runs a kernel over a varying number of grasps), and the
rows of each call split over every device (a 1-D mesh on the batch axis, ``jax.sharding``).

With several devices (GPUs, or ``XLA_FLAGS=--xla_force_host_platform_device_count=N`` on a CPU)
every batched call of the pipeline runs data parallel: its rows are placed on the mesh and the
jitted kernel, written for one row and vmapped, is partitioned by XLA; the rows are independent,
so the results equal the one-device run.  Under ``jax.distributed`` (several processes, one per
host) the mesh spans every process's devices; each process holds the whole host batch and
places only its own shards, and the outputs are gathered back to every process.
"""

from __future__ import annotations

import contextlib
import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

AXIS = "rows"


def padded_size(n: int, floor: int = 64) -> int:
    """The power of two at or above ``n`` (and ``floor``): one of a few compiled sizes."""
    return max(int(floor), 1 << max(int(n) - 1, 0).bit_length())


_USE: list = []  # the device counts of the open on_devices contexts, innermost last


@functools.lru_cache(maxsize=None)
def _mesh(devices: tuple) -> Mesh:
    return Mesh(np.asarray(devices), (AXIS,))


def _devices() -> tuple:
    devices = jax.devices()
    return tuple(devices[:_USE[-1]]) if _USE else tuple(devices)


def num_shards() -> int:
    """How many devices a batch is split over: every device of every process, or the first
    ``n`` inside :func:`on_devices`."""
    return len(_devices())


@contextlib.contextmanager
def on_devices(n: int):
    """Split the batches of the calls inside over the first ``n`` devices only (1: no mesh),
    e.g. to measure how throughput scales with the number of GPUs."""
    if not 1 <= int(n) <= jax.device_count():
        raise ValueError(f"on_devices({n}): this process sees {jax.device_count()} device(s)")
    _USE.append(int(n))
    try:
        yield
    finally:
        _USE.pop()


def rows_multiple(n: int) -> int:
    """``n`` rounded up to a multiple of the device count, so that rows split evenly."""
    d = num_shards()
    return -(-int(n) // d) * d


def put_rows(a):
    """A batch (n, ...), host or device, on the devices, split along its first axis when there
    are several devices (n must then be a multiple of their count, see :func:`rows_multiple`)."""
    if num_shards() == 1:
        return jnp.asarray(a)
    a = np.asarray(a)
    if a.shape[0] % num_shards():
        raise ValueError(f"{a.shape[0]} rows do not split over {num_shards()} devices")
    sharding = NamedSharding(_mesh(_devices()), PartitionSpec(AXIS))
    return jax.make_array_from_callback(a.shape, sharding, lambda index: a[index])


def replicate(tree):
    """Device arrays committed to one device (``mjx.put_model``) copied to every device, so
    that they meet batches split by :func:`put_rows` in one computation."""
    if num_shards() == 1:
        return tree
    return jax.device_put(tree, NamedSharding(_mesh(_devices()), PartitionSpec()))


def to_host(x) -> np.ndarray:
    """A device array as numpy; one split over several processes is gathered first."""
    if isinstance(x, jax.Array) and not x.is_fully_addressable:
        from jax.experimental import multihost_utils

        return np.asarray(multihost_utils.process_allgather(x, tiled=True))
    return np.asarray(x)


def pad_rows(a, n: int):
    """``a`` (m, ...) with its first row repeated to n >= m rows (host or device arrays)."""
    m = a.shape[0]
    if n == m:
        return a
    xp = np if isinstance(a, np.ndarray) else jnp
    return xp.concatenate([a, xp.repeat(a[:1], n - m, axis=0)])


def chunked_calls(fn, args, size: int):
    """``fn`` on (n, ...) host arrays in chunks of ``size`` (rounded up to a multiple of the
    device count), the last padded with its first row, each chunk split over the devices;
    the outputs (a pytree of (size, ...) arrays per call) cut back to (n, ...) numpy arrays.
    The arguments go in as float32."""
    n = len(args[0])
    size = rows_multiple(size)
    outs = []
    for s in range(0, n, size):
        k = min(size, n - s)
        part = [pad_rows(np.asarray(a[s:s + k], np.float32), size) for a in args]
        o = fn(*[put_rows(a) for a in part])
        outs.append(jax.tree_util.tree_map(lambda x: to_host(x)[:k], o))
    return jax.tree_util.tree_map(lambda *xs: np.concatenate(xs), *outs)
