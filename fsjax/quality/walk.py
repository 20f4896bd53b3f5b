"""Q's upper bound for any K (module docstring of :mod:`fsjax.quality`): fixed sampled
directions on S^5 and a multi-start vertex walk on the polar P° = {y : <w_i, y> <= 1}, whose
vertices are the hull's facets; the K >= 4 path, not exact.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from fsjax.quality.soa import _solve6_soa
from fsjax.quality.wrenches import _unit


def _sample_directions(num_directions: int, seed: int) -> np.ndarray:
    """(M, 6) fixed unit directions on S^5 (a trace-time constant of the seed).

    The first 12 are ±e_i (force and torque axes), the rest Gaussian-normalised.
    """
    rng = np.random.default_rng(seed)
    axes = np.concatenate([np.eye(6), -np.eye(6)])
    rand = rng.standard_normal((max(num_directions - 12, 0), 6))
    d = np.concatenate([axes, rand / np.linalg.norm(rand, axis=1, keepdims=True)])
    return d[:num_directions]


def _householder_frame(u: jax.Array) -> jax.Array:
    """(6, 6) symmetric orthogonal H with H e_0 = u (row 0 of H is u), for unit u."""
    e0 = jnp.zeros_like(u).at[0].set(1.0)
    flip = u[0] > 0  # reflect e_0 to -u then negate, to keep v = e_0 -/+ u well away from 0
    v = jnp.where(flip, e0 + u, e0 - u)
    H = jnp.eye(6, dtype=u.dtype) - 2.0 * jnp.outer(v, v) / (v @ v)
    return jnp.where(flip, H.at[0].multiply(-1.0), H)


_FIRST, _CRASH, _LP, _NORM = 0, 1, 2, 3  # pivot kinds of the walk's schedule


def _polar_walk(
    W: jax.Array, u: jax.Array, rhs: jax.Array, walk_steps: int, lp_steps: int = 0
) -> jax.Array:
    """One start of the polar vertex walk from unit direction u; returns a unit facet normal.

    A fixed schedule of simplex pivots on P° = {y : W y <= rhs} (rhs = 1), one ``scan``
    body for all of them:
      first: shoot the ray along u from y = 0 (to y = u / h(u)), the first row of an
        orthonormal start frame (``_householder_frame``) leaving the basis;
      crash (5): pivot out the other artificial frame rows, each moved either way, picking
        the move that gains most (in <u, y> when an LP phase follows, else in |y|);
      LP (``lp_steps``): simplex pivots on max <u, y>, the ray-shooting LP, whose optimum is
        the facet of W hit by the ray along u;
      norm (``walk_steps``): move to the neighbouring vertex of largest |y| while |y| grows,
        i.e. to an adjacent facet of smaller offset 1/|y|; stops at a facet whose foot point
        lies inside it.
    At a degenerate vertex an ascent edge blocked at t = 0 is still pivoted (Bland's rule),
    so the walk does not stall on the grasp hull's coplanar E-gons.

    State: basis (6,) slot -> wrench index (-1: an artificial frame row), binv (6, 6) the
    inverse of the basis rows (its columns span the edges), y (6,) the current point of P°,
    is_basic (N,), stuck (the polar is unbounded: the origin is not interior, or the crash
    found no move).  W (N, 6), rhs (N,).
    """
    N = W.shape[0]
    dtype = W.dtype
    eye = jnp.eye(6, dtype=dtype)
    tol = jnp.asarray(1e-6, dtype)
    slack_tol = jnp.asarray(1e-6, dtype)
    schedule = np.array([_FIRST] + [_CRASH] * 5 + [_LP] * lp_steps + [_NORM] * walk_steps)
    crash_linear = np.array([False] + [lp_steps > 0] * 5 + [True] * lp_steps + [False] * walk_steps)
    C = 12
    cand = jnp.arange(C)
    slot_of = cand % 6

    def pivot(state, step):
        kind, linear = step
        basis, binv, y, is_basic, stuck = state
        crash = kind <= _CRASH
        # Column i of -binv relaxes basis row i (a real constraint moves inwards); an
        # artificial row may also be moved the other way (+binv, candidates 6..11).
        dirs = jnp.concatenate([-binv, binv], axis=1)  # (6, 12)
        leaving = basis[slot_of]  # (12,) wrench index each move relaxes (-1: artificial)
        allowed = jnp.where(crash, leaving < 0, (leaving >= 0) & (cand < 6))
        allowed = jnp.where(kind == _FIRST, cand == 6, allowed)  # +binv[:, 0] = u
        A = W @ dirs  # (N, 12): rate of change of <w_j, y> along each direction
        slack = rhs - W @ y  # (N,)
        # Constraints tight up to rounding count as exactly tight, so that ratio-test ties at
        # a degenerate vertex are exact and broken by index (Bland's rule).
        slack = jnp.where(slack > slack_tol, slack, 0.0)
        block = (A > tol) & ~is_basic[:, None]
        ratio = jnp.where(block, slack[:, None] / jnp.where(block, A, 1.0), jnp.inf)
        j = jnp.argmin(ratio, axis=0)  # (12,) first index among ties
        t = jnp.min(ratio, axis=0)  # (12,)
        bounded = jnp.isfinite(t)
        yy = y @ y
        ts = jnp.where(bounded, t, 0.0)
        dd = jnp.sum(dirs * dirs, axis=0)
        yd = y @ dirs
        ud = u @ dirs
        # the ray-shooting LP scores the gain in <u, y>; the offset walk the new |y|^2
        new = jnp.where(linear, ts * ud, yy + 2.0 * ts * yd + ts * ts * dd)
        base = jnp.where(linear, 0.0, yy)
        slope = jnp.where(linear, ud, yd)
        slope_scale = jnp.where(linear, jnp.sqrt(dd), jnp.sqrt(yy * dd))
        score = jnp.where(allowed & bounded, new, -jnp.inf)
        c_best = jnp.argmax(score)
        strict = jnp.where(
            crash, jnp.isfinite(score[c_best]), score[c_best] > base + 1e-6 * jnp.maximum(yy, 1e-12)
        )
        # At a degenerate vertex an ascent edge may be blocked at t = 0: pivot anyway (y
        # stays put), choosing the smallest leaving then entering index (Bland), which cannot
        # cycle because the linear objective there is fixed meanwhile.
        degen = allowed & bounded & (ts == 0.0) & (slope > 1e-5 * slope_scale)
        c_deg = jnp.argmin(jnp.where(degen, leaving, N))
        use_deg = ~crash & ~strict & jnp.any(degen)
        c = jnp.where(strict, c_best, c_deg)
        # An allowed unbounded edge means P° is unbounded: the origin is not interior to W
        # (the min-norm part then supplies Q <= 0); stop moving.
        unbounded = jnp.any(allowed & ~bounded)
        go = (strict | use_deg) & ~unbounded & ~stuck
        i = slot_of[c]
        jn = j[c]
        g = W[jn] @ binv  # (6,): <w_j, column> for every column; g[i] is the pivot
        gi = jnp.where(go, g[i], 1.0)
        binv_new = binv - jnp.outer(binv[:, i], g - eye[i]) / gi
        y_new = y + ts[c] * dirs[:, c]
        old = basis[i]
        is_basic_new = is_basic.at[jnp.maximum(old, 0)].set(
            jnp.where(old >= 0, False, is_basic[jnp.maximum(old, 0)])
        )
        is_basic_new = is_basic_new.at[jn].set(True)
        basis = jnp.where(go, basis.at[i].set(jn), basis)
        binv = jnp.where(go, binv_new, binv)
        y = jnp.where(go, y_new, y)
        is_basic = jnp.where(go, is_basic_new, is_basic)
        stuck = stuck | unbounded | (crash & ~go)
        return (basis, binv, y, is_basic, stuck), None

    state = (
        -jnp.ones(6, jnp.int32),
        _householder_frame(u).T,
        jnp.zeros(6, dtype),
        jnp.zeros(N, bool),
        jnp.asarray(False),
    )
    state, _ = jax.lax.scan(pivot, state, (jnp.asarray(schedule), jnp.asarray(crash_linear)))
    basis, binv, y, _, stuck = state
    # Rebuild the facet from the basis wrenches: solve W_S y = 1 afresh (the rank-one
    # updated inverse drifts in float32).  If the crash did not finish (origin not
    # interior), fall back to the current point's direction: still a valid u.
    rows = W[jnp.maximum(basis, 0)]  # (6, 6)
    ys = jnp.stack(_solve6_soa([[rows[r, c] for c in range(6)] for r in range(6)]))
    done = ~stuck & jnp.all(basis >= 0) & jnp.all(jnp.isfinite(ys))
    return jnp.where(done, _unit(jnp.where(jnp.isfinite(ys), ys, 0.0)), _unit(y))


def _walk_bound(W: jax.Array, dirs: jax.Array, h: jax.Array, num_starts: int, walk_steps: int,
                lp_steps: int) -> jax.Array:
    """The least h over the facets that ``num_starts`` polar walks on W (N, 6) end at.

    The starts are -mean(w) and the best of each of num_starts - 1 groups of the sampled
    directions ``dirs`` (M, 6), whose values h = max_i <d, w_i> (M,) the caller has.
    """
    S = num_starts
    m = -jnp.mean(W, axis=0)
    starts = [_unit(m)[None]]
    if S > 1:  # the best direction of each of S - 1 groups: good and spread out
        g = dirs.shape[0] // (S - 1)
        best = jnp.argmin(h[: g * (S - 1)].reshape(S - 1, g), axis=1)
        starts.append(dirs[best + g * jnp.arange(S - 1)])
    U = jnp.concatenate(starts, axis=0)
    rhs = jnp.ones(W.shape[0], W.dtype)
    a = jax.vmap(lambda u: _polar_walk(W, u, rhs, walk_steps, lp_steps))(U)  # (S, 6)
    return jnp.min(jnp.max(a @ W.T, axis=1))
