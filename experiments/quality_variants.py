"""Variants of the batched grasp quality kept only to be measured against (baselines), built
from :mod:`fsjax.quality`'s parts: the K = 3 facet enumeration by direct 6 x 6 solves (the
reference of the library's reduced 3 x 3 solves) and with every pattern bounded by h, the naive
direction sampling, the vertex walk on K = 3, and the min-norm part's other loop layouts.

:func:`l1_quality_variant` is :func:`fsjax.quality.l1_quality_unchecked` with the per-grasp
kernel replaced by one of ``VARIANTS`` (jit it with the name static; :func:`quality_kernel`
names the library's kernel or a baseline alike); ``MIN_NORM_LOOPS`` holds the min-norm
direction in each loop layout.  tests/test_quality.py checks them against the
library and the exact reference; bench_quality.py, quality_accuracy.py and bench_components.py
time them.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from fsjax.quality import QualitySettings, _batched, _generic_bound, _min_norm_steps, _with_min_norm
from fsjax.quality import l1_quality_unchecked
from fsjax.quality.enumeration import _default_barriers, _enumerated_quality, _pattern_grids
from fsjax.quality.enumeration import _pattern_wrenches, _reduced_tables
from fsjax.quality.min_norm import _min_norm_direction, _wolfe_cycle, _wolfe_direction, _wolfe_start
from fsjax.quality.soa import _cross_l, _dot_l, _solve6_soa
from fsjax.quality.walk import _sample_directions
from fsjax.quality.wrenches import _pair_bound, _wrenches_and_levers

# ---------------------------------------------------------------------------------------------
# The K = 3 enumeration: direct 6 x 6 solves, and every pattern bounded by h
# ---------------------------------------------------------------------------------------------


def enumerated_quality_6x6(W: jax.Array, num_edges: int) -> jax.Array:
    """min over the candidate facets of h(±y/|y|), y the polar vertex W_S y = 1 (K = 3).

    The direct form: one pivoted 6 x 6 solve per candidate, the reference of the library's
    reduced 3 x 3 solves (:func:`fsjax.quality.enumeration._enumerated_quality`).

    Exact for a full-dimensional K = 3 hull with the origin inside (the least facet offset
    is attained by a candidate); an upper bound of Q in every case.  The candidates' rows are
    gathered with constant indices; the solve and the evaluation are one elementwise
    expression over the C candidates.
    """
    table = _pattern_wrenches(num_edges)
    M = [[W[table[:, r], c] for c in range(6)] for r in range(6)]  # each (C,)
    y = _solve6_soa(M)
    norm2 = sum(v * v for v in y)
    hmax = hmin = None
    for i in range(W.shape[0]):
        s = sum(W[i, c] * y[c] for c in range(6))
        hmax = s if hmax is None else jnp.maximum(hmax, s)
        hmin = s if hmin is None else jnp.minimum(hmin, s)
    ok = jnp.isfinite(hmax) & jnp.isfinite(hmin) & jnp.isfinite(norm2) & (norm2 > 0)
    rs = jax.lax.rsqrt(jnp.where(ok, norm2, 1.0))
    # u = +y/|y| (the facet's outward normal when the origin is inside) and u = -y/|y| (when
    # the facet separates the origin from W: h(u) = -(its distance), a force-closure
    # certificate without the min-norm part).
    # (A second output of this expression, e.g. the argmin of the separating candidates to
    # warm-start the min-norm part, made XLA's CPU code 50x slower: keep one reduction.)
    return jnp.min(jnp.where(ok, jnp.minimum(hmax, -hmin) * rs, jnp.inf))


def _solve_patterns(nu, cols, vdirs, y0):
    """Each broadcast pattern's coefficients and polar vertex (structure of arrays).

    cols are 3 lists of 3 broadcastable arrays (the constraint columns), vdirs 3 lists of 6
    (the y-directions); nu (3,) and y0 (6,) are per-grasp scalars.  Solves C t = -nu by
    Cramer's rule and returns (t: 3 arrays, y = y0 + Σ t_a v_a: 6 arrays, |y|^2).
    """
    (ca, cb, cc), (va, vb, vc) = cols, vdirs
    nu = [nu[i] for i in range(3)]
    xbc = _cross_l(cb, cc)
    inv = 1.0 / _dot_l(ca, xbc)
    coef = [-_dot_l(nu, xbc) * inv, -_dot_l(nu, _cross_l(cc, ca)) * inv,
            -_dot_l(nu, _cross_l(ca, cb)) * inv]
    y = [y0[c] + coef[0] * va[c] + coef[1] * vb[c] + coef[2] * vc[c] for c in range(6)]
    return coef, y, _dot_l(y, y)



def _pattern_values(A, nu, cols, vdirs, y0, num_edges):
    """min(h(y/|y|), -h(-y/|y|)) of broadcast patterns from their 3 free directions.

    Structure of arrays: cols are 3 lists of 3 broadcastable arrays (the constraint columns),
    vdirs 3 lists of 6 (the y-directions); A (3, 6, 3), nu (3,) and y0 (6,) are per-grasp
    scalars.  Solves C t = -nu by Cramer's rule, y = y0 + Σ t_a v_a, then evaluates
    <w_kj, y> = g_j . (A_k^T y) from y itself (not from the solve), so every value is an
    honest bound whatever the solve's accuracy.  Everything is elementwise: XLA fuses the
    whole candidate evaluation and the min over candidates into one kernel.
    """
    _, y, norm2 = _solve_patterns(nu, cols, vdirs, y0)
    E = num_edges
    ang = 2.0 * math.pi * np.arange(E) / E
    hmax = hmin = None
    for k in range(3):
        beta = [_dot_l([A[k, c, i] for c in range(6)], y) for i in range(3)]  # A_k^T y
        if E % 2 == 0:  # the E-gon is centrally symmetric: max_j |.| over half of it
            m = functools.reduce(jnp.maximum, [
                jnp.abs(float(np.cos(a)) * beta[1] + float(np.sin(a)) * beta[2])
                for a in ang[: E // 2]])
            hi, lo = beta[0] + m, beta[0] - m
        else:
            vals = [float(np.cos(a)) * beta[1] + float(np.sin(a)) * beta[2] for a in ang]
            hi = beta[0] + functools.reduce(jnp.maximum, vals)
            lo = beta[0] + functools.reduce(jnp.minimum, vals)
        hmax = hi if hmax is None else jnp.maximum(hmax, hi)
        hmin = lo if hmin is None else jnp.minimum(hmin, lo)
    ok = jnp.isfinite(hmax) & jnp.isfinite(hmin) & jnp.isfinite(norm2) & (norm2 > 0)
    rs = jax.lax.rsqrt(jnp.where(ok, norm2, 1.0))
    return jnp.where(ok, jnp.minimum(hmax, -hmin) * rs, jnp.inf)


def enumerated_quality_bound(W: jax.Array, num_edges: int, tables=None):
    """The reduced K = 3 enumeration with every pattern scored by h(±y/|y|) (:func:`_pattern_values`)
    instead of the library's facet tests: an upper bound of Q whatever the solves' rounding.

    Returns:
        (the least value, the index of its pattern in ``_pattern_wrenches``).
    """
    reduced = _reduced_tables(W, num_edges, tables)
    A, nu, y0, _ = reduced
    vals = jnp.concatenate([_pattern_values(A, nu, cols, vdirs, y0, num_edges).reshape(-1)
                            for cols, vdirs, _ in _pattern_grids(reduced, num_edges)])
    vals = jax.lax.optimization_barrier(vals) if "values" in _default_barriers() else vals
    return jnp.min(vals), jnp.argmin(vals).astype(jnp.int32)


# ---------------------------------------------------------------------------------------------
# Per-grasp kernels: one(W (N, 6), num_edges, dirs (M, 6), settings, levers (K, 3)) -> Q
# ---------------------------------------------------------------------------------------------


def _enumerate6(W, num_edges, dirs, settings, levers):
    """The 6 x 6 enumeration with the pair certificates and a cold min-norm part."""
    cand = [_pair_bound(W, levers), enumerated_quality_6x6(W, num_edges)]
    return _with_min_norm(W, cand, _min_norm_steps(settings, False)).bound


def _enumerate_bound(W, num_edges, dirs, settings, levers):
    """The every-pattern-bounded enumeration with the pair certificates and a cold min-norm part."""
    cand = [_pair_bound(W, levers), enumerated_quality_bound(W, num_edges)[0]]
    return _with_min_norm(W, cand, _min_norm_steps(settings, False)).bound


def _sample(W, num_edges, dirs, settings, levers):
    """The least h over ``settings.num_directions`` fixed directions, nothing else."""
    return jnp.min(jnp.max(dirs @ W.T, axis=1))


def _walk(W, num_edges, dirs, settings, levers):
    """The K >= 4 path (sampled directions, vertex walk, min-norm part) on any K."""
    return _generic_bound(W, num_edges, dirs, settings, levers).bound


VARIANTS = {"enumerate6": _enumerate6, "enumerate_bound": _enumerate_bound, "sample": _sample, "walk": _walk}


def l1_quality_variant(variant: str, positions, normals, *, center, mu, radius, num_edges: int = 8,
                       settings: QualitySettings = QualitySettings()) -> jax.Array:
    """Q (...) of contacts (..., K, 3) by the per-grasp kernel ``VARIANTS[variant]``, batched
    like :func:`fsjax.quality.l1_quality_unchecked` (no host checks)."""
    one = VARIANTS[variant]
    w, levers = _wrenches_and_levers(positions, normals, center, mu, radius, num_edges)
    with jax.default_matmul_precision("highest"):
        dirs = jnp.asarray(_sample_directions(settings.num_directions, settings.seed), w.dtype)
        return _batched(lambda W, r, t: one(W, num_edges, dirs, settings, r), w, levers)


def quality_kernel(variant: str | None = None, settings: QualitySettings = QualitySettings()):
    """``(positions, normals, *, center, mu, radius, num_edges=8) -> Q`` of the library's kernel
    (variant None: :func:`fsjax.quality.l1_quality_unchecked`) or of a baseline, to jit."""
    if variant is None:
        return functools.partial(l1_quality_unchecked, settings=settings)
    return functools.partial(l1_quality_variant, variant, settings=settings)


# ---------------------------------------------------------------------------------------------
# The min-norm part's loop layouts (the same values)
# ---------------------------------------------------------------------------------------------


def min_norm_direction_packed(W: jax.Array, steps: int, start=None) -> jax.Array:
    """The min-norm direction with the Wolfe loop carrying its state packed into 7 arrays.

    The library's loop carries ~100 separate per-grasp scalars, many of them starting from one
    shared zero, which XLA's GPU code copies into buffers of their own before every loop;
    packed, those copies go away (experiments/results/gpu/README.md has the timings).
    """
    body = _wolfe_cycle(W)
    init = _wolfe_start(W, start)
    m = len(init[0])

    def pack(c):
        idx, lam, P, x, Qc, major, done = c
        return (jnp.stack(idx), jnp.stack(lam), jnp.stack([jnp.stack(p) for p in P]), jnp.stack(x),
                jnp.stack([jnp.stack(q) for q in Qc]), major, done)

    def unpack(c):
        idx, lam, P, x, Qc, major, done = c
        return ([idx[s] for s in range(m)], [lam[s] for s in range(m)],
                [[P[s, k] for k in range(6)] for s in range(m)], [x[k] for k in range(6)],
                [[Qc[s, k] for k in range(6)] for s in range(m)], major, done)

    out = jax.lax.fori_loop(0, steps, lambda i, c: pack(body(i, unpack(c))), pack(init))
    _, _, _, x, Qc, _, _ = unpack(out)
    return _wolfe_direction(x, Qc)


def min_norm_direction_unrolled(W: jax.Array, steps: int, start=None) -> jax.Array:
    """The min-norm direction with the Wolfe cycles unrolled: straight-line code, no loop-carried
    state, several times the compile time."""
    body = _wolfe_cycle(W)
    init = _wolfe_start(W, start)
    _, _, _, x, Qc, _, _ = jax.lax.fori_loop(0, steps, body, init, unroll=True if steps else None)
    return _wolfe_direction(x, Qc)


MIN_NORM_LOOPS = {"scalars": _min_norm_direction, "packed": min_norm_direction_packed,
                  "unrolled": min_norm_direction_unrolled}


def warm_starts(W: jax.Array, num_edges: int = 8):
    """The library's warm starts of the min-norm part for a batch W (B, 3E, 6): the farthest
    separating facet's wrench rows (B, 6) and whether there is one (B,)."""
    q, best = jax.vmap(lambda w: _enumerated_quality(w, num_edges))(W)
    return jnp.asarray(_pattern_wrenches(num_edges))[best], q < 0
