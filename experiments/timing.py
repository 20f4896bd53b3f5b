"""The experiments' one timing rule: the median wall time of several calls, after a warm-up
call that compiles (each call blocked until its outputs are ready)."""

from __future__ import annotations

import time
from typing import Optional

import jax
import numpy as np


def timed_calls(fn, repeats: int = 3, *, warmup: bool = True,
                budget_s: Optional[float] = None) -> tuple[float, list[float], object]:
    """(median seconds of the timed calls of ``fn()``, every call's seconds, the last output).

    At most ``repeats`` calls, and none after ``budget_s`` seconds were timed (at least one
    call is), so a large shape is timed once.  ``warmup=False`` times the first calls too (a
    cold start: caches empty, nothing compiled).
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
        if budget_s is not None and sum(times) >= budget_s:
            break
    return float(np.median(times)), times, out


def timed(fn, repeats: int = 3, *, warmup: bool = True) -> tuple[float, object]:
    """(median seconds of ``repeats`` calls of ``fn()``, the last call's output); see
    :func:`timed_calls`."""
    seconds, _, out = timed_calls(fn, repeats, warmup=warmup)
    return seconds, out
