"""Host-side batching of jitted calls: fixed chunk sizes, so that calls of any length share a
few compiled shapes (every stage that runs a kernel over a varying number of grasps)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def padded_size(n: int, floor: int = 64) -> int:
    """The power of two at or above ``n`` (and ``floor``): one of a few compiled sizes."""
    return max(int(floor), 1 << max(int(n) - 1, 0).bit_length())


def chunked_calls(fn, args, size: int):
    """``fn`` on (n, ...) host arrays in chunks of ``size``, the last padded with its first row;
    the outputs (a pytree of (size, ...) arrays per call) cut back to (n, ...) numpy arrays.
    The arguments go in as float32."""
    n = len(args[0])
    outs = []
    for s in range(0, n, size):
        k = min(size, n - s)
        part = [np.concatenate([a[s:s + k], np.repeat(a[s:s + 1], size - k, axis=0)]) for a in args]
        o = fn(*[jnp.asarray(a, jnp.float32) for a in part])
        outs.append(jax.tree_util.tree_map(lambda x: np.asarray(x)[:k], o))
    return jax.tree_util.tree_map(lambda *xs: np.concatenate(xs), *outs)
