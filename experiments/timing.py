"""The experiments' one timing rule: the median wall time of several calls, after a warm-up
call that compiles (each call blocked until its outputs are ready)."""

from __future__ import annotations

import time

import jax
import numpy as np


def timed(fn, repeats: int = 3, *, warmup: bool = True) -> tuple[float, object]:
    """(median seconds of ``repeats`` calls of ``fn()``, the last call's output).

    ``warmup=False`` times the first calls too (a cold start: caches empty, nothing compiled).
    """
    if repeats < 1:
        raise ValueError(f"repeats must be >= 1, got {repeats}")
    if warmup:
        jax.block_until_ready(fn())
    times, out = [], None
    for _ in range(repeats):
        t = time.perf_counter()
        out = jax.block_until_ready(fn())
        times.append(time.perf_counter() - t)
    return float(np.median(times)), out
