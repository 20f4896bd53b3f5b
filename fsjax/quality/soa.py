"""Small linear algebra as structure of arrays: every vector a list of arrays of one shape (the
grasps, or the candidates), so that many small solves are one elementwise expression, which XLA
fuses into a single kernel instead of launching one per small matrix operation.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp


def _cross_l(a, b):
    """Cross product of 3-vectors held as lists of arrays (structure of arrays)."""
    return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]


def _dot_l(a, b):
    """Dot product of vectors held as lists of arrays."""
    return functools.reduce(lambda x, y: x + y, [u * v for u, v in zip(a, b)])


def _first_true_l(flags):
    """One-hot list marking the first True of a list of booleans (all False if none)."""
    seen = jnp.zeros_like(flags[0])
    out = []
    for f in flags:
        out.append(f & ~seen)
        seen = seen | f
    return out


def _solve6_soa(M: list[list[jax.Array]]) -> list[jax.Array]:
    """Solve M y = 1 for many 6x6 systems at once, written as elementwise array arithmetic.

    M[r][c] are arrays of one shape (the candidates); Gaussian elimination with partial
    pivoting, the pivot search done by compare-and-swap selects so that the whole solve is
    one elementwise expression (XLA fuses it into a single kernel; no 6x6 array is ever
    materialised per candidate).  Singular systems give non-finite entries.
    """
    n = 6
    one = jnp.ones_like(M[0][0])
    A = [list(M[r]) + [one] for r in range(n)]
    for k in range(n):
        for r in range(k + 1, n):
            swap = jnp.abs(A[r][k]) > jnp.abs(A[k][k])
            rk, rr = A[k], A[r]
            A[k] = [jnp.where(swap, b, a) for a, b in zip(rk, rr)]
            A[r] = [jnp.where(swap, a, b) for a, b in zip(rk, rr)]
        inv = 1.0 / A[k][k]
        for r in range(k + 1, n):
            f = A[r][k] * inv
            A[r] = A[r][: k + 1] + [A[r][c] - f * A[k][c] for c in range(k + 1, n + 1)]
        A[k] = [a * inv for a in A[k]]
    y = [None] * n
    for k in range(n - 1, -1, -1):
        acc = A[k][n]
        for c in range(k + 1, n):
            acc = acc - A[k][c] * y[c]
        y[k] = acc
    return y

