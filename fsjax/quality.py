"""Grasp quality Q_μ: the L1 epsilon of the contact wrench hull (Sec. IV-A of the paper).

Definition (the paper's Q = Q_μ, from Ferrari and Canny's L1 metric as in Borst et al. 2003).
Contact k has position p_k and INWARD unit normal n_k.  Its Coulomb friction cone (coefficient
μ) is approximated by E edges with unit normal component

    f_kj = n_k + μ (cos a_j t1_k + sin a_j t2_k),      a_j = 2π j / E,   j = 0..E-1,

where (t1_k, t2_k) is the tangent frame of :func:`tangent_frame` (a fixed, documented choice,
because the E-gon's rotation about n_k changes Q slightly).  The primitive wrenches are

    w_kj = [f_kj, (p_k - c) × f_kj / ρ]   in R^6,

with c the object's centre of mass (the paper takes the centroid of the point cloud) and ρ a
torque scale; the default the callers use is the object radius, the largest distance of the
object's points from c (``PointCloud.radius``).  Q is the signed distance from the origin to
the boundary of W = conv{w_kj}:

    Q = min over unit u in R^6 of  h(u),    h(u) = max_kj <u, w_kj>,

positive exactly when the grasp is force closed (then Q is the L1 epsilon, the largest ball
about the origin inside W), and Q = -dist(0, W) otherwise.

The batched method (:func:`l1_quality`, :func:`hull_quality`).  Every unit u gives an upper
bound h(u) >= Q, so the kernel gathers a few candidate directions and returns the least h
among them; its error is one-sided (Q_est >= Q up to float32 rounding of h).

* Inside part (Q > 0: the least facet offset).
  - K = 3 (``method="enumerate"``, the default there): the E wrenches of one contact lie on a
    2-flat, so a facet meets each contact in a vertex, an edge or its whole E-gon and is
    spanned by one of E^3 + 6 E^2 patterns of 6 wrenches (:func:`_pattern_wrenches`).  For
    each pattern S the polar vertex y = W_S^{-1} 1 is found and h(y/|y|) evaluated; the
    optimal facet is among them, so the result is exact for every full-dimensional K = 3
    hull (896 candidates for E = 8).  The 6 x 6 system of a pattern is reduced to a 3 x 3 one
    on per-grasp tables (:func:`_reduced_tables`): writing w_kj = A_k g_j with
    g_j = (1, cos a_j, sin a_j), each contact's share b_k = A_k^T y is e0 plus the pattern's
    free directions, and b must satisfy three linear conditions known in closed form (one
    per pair of contacts), so a candidate costs about 150 flops instead of about 800
    (``method="enumerate6"`` keeps the direct pivoted 6 x 6 solve as the reference).
  - Any K (``method="walk"``, the default for K >= 4): a multi-start vertex walk on the polar
    P° = {y : <w_i, y> <= 1}, whose vertices y = a/b are the facets (normal a, offset b), so
    Q = 1 / max |y|: a ray-shooting LP along a start direction (simplex pivots on max <u, y>:
    the facet hit by the ray), then pivots to the neighbouring vertex of largest |y| (the
    adjacent facet of least offset) until none is larger (:func:`_polar_walk`).  It stops at
    a facet whose foot point lies inside it, a local minimum: starts from -mean(w) and from
    the best sampled direction of several groups guard against that; not exact.
* Outside part (Q <= 0: -dist(0, W)): the min-norm point x* of W by Wolfe's algorithm in
  fixed slots, with a Gram-Schmidt corral solve (:func:`_min_norm_direction`); u = -x*/|x*|.
  It is written as a structure of arrays (every small vector a list of scalars) so that one
  Wolfe cycle is one fused elementwise kernel over the batch.
* Degenerate hulls: the normals of the 5-spaces holding two contacts' wrenches
  (:func:`_pair_normals`) certify Q <= 0 where the min-norm point is the origin (K = 2,
  coincident contacts).
* Fixed iteration counts, ``jnp.where`` selections, no data-dependent branches: the kernel
  is jit- and vmap-able and runs in float32 on the device.

The exact reference (:func:`l1_quality_exact`, :func:`hull_quality_exact`) uses qhull on the
6-D points for the inside case, a float64 min-norm-point solve for the outside case, and
treats lower-dimensional hulls (empty interior, Q <= 0) explicitly.  Where qhull's least
offset is tiny the min-norm point decides, so that a grasp with the origin on the hull's
boundary gets Q <= 0, not a rounding-level positive.  Such grasps are common: two contacts
that can squeeze (the origin is in their hull) and a third whose cone lies on one side of the
plane through the contacts resist no torque about the pair's axis in one sense: Q = 0 exactly.

The verdict.  ``Q > 0`` in floating point is not force closure (Q = 0 grasps score 1e-17 in
float64 and 1e-8 in float32); :func:`force_closed` asks Q > ``FORCE_CLOSURE_MARGIN``.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from fsjax._cache import persistent_jit

__all__ = [
    "QualitySettings",
    "tangent_frame",
    "cone_wrenches",
    "hull_quality",
    "l1_quality",
    "l1_quality_unchecked",
    "l1_quality_exact",
    "hull_quality_exact",
    "force_resistance_exact",
    "hull_force_resistance_exact",
    "cone_wrenches_np",
    "ContactTables",
    "contact_tables_of",
    "quality_from_tables",
    "QualityBound",
    "quality_bound_from_tables",
    "quality_finish",
    "BARRIERS",
    "value_settings",
    "FORCE_CLOSURE_MARGIN",
    "force_closed",
]


# Wolfe cycles of the min-norm part when it starts from the enumeration's farthest separating
# facet, and from the shortest wrench: the fewest after which 2 x 3,000 random sphere and bunny
# grasps outside force closure all match the exact distance (16 and 24; 12 and 16 leave errors).
MIN_NORM_STEPS_WARM = 16
MIN_NORM_STEPS_COLD = 24

# Q above which a grasp counts as force closed: it resists every wrench of norm 1e-3 per unit
# total normal force, far above the float32 kernel's error and far below a good grasp's Q.
FORCE_CLOSURE_MARGIN = 1e-3

# The exact reference's tolerances, relative to the wrench scale max |w_ij|: float64 rounding of a
# facet offset or a min-norm gap (about 1e3 eps, so that it is never mistaken for a margin), and
# the least offset below which qhull's verdict is checked by the min-norm point (far above the
# rounding of qhull's offsets, far below any Q a verdict turns on; the check is one Wolfe solve).
_EXACT_ZERO = 1e-12
_EXACT_CHECK = 1e-8

BARRIERS = ("edge_factors", "gon_factors", "values")  # QualitySettings.enumeration_barriers
METHODS = ("auto", "enumerate", "enumerate_bound", "enumerate6", "walk", "sample")


@dataclasses.dataclass(frozen=True)
class QualitySettings:
    """Static settings of the batched quality kernel (the paper fixes none of them).

    Attributes:
        method: "auto" (= "enumerate" for K = 3 contacts, "walk" otherwise); "enumerate"
            (every generic facet of a K = 3 hull, exact, by 3 x 3 reduced solves, scoring the
            patterns that are facets); "enumerate_bound" (the same solves, every pattern
            scored by h, an upper bound whatever the rounding); "enumerate6" (the same
            candidates by direct 6 x 6 solves: the reference);
            "walk" (multi-start polar vertex walk, any K); "sample" (the naive baseline: least h over ``num_directions``
            fixed directions, no min-norm part; for the cost-accuracy study only).
        num_starts: starts of the polar vertex walk ("walk" only).
        walk_steps: vertex-walk pivots on the facet offset, per start ("walk" only).
        lp_steps: ray-shooting LP pivots before the offset walk, per start ("walk" only).
        num_directions: fixed sampled directions on S^5 ("walk": the starts are the best
            of each group of them; "sample": the whole method).
        min_norm_steps: Wolfe cycles of the min-norm-point (outside) part; None: 16 when
            the K = 3 enumeration warm-starts it, else 24 (``MIN_NORM_STEPS_*``); 0: none.
        min_norm_loop: how the Wolfe cycles run (the values are the same): "scalars" (the
            default: a loop carrying ~100 per-grasp scalars), "packed" (a loop carrying them
            packed into 7 arrays), "unrolled" (straight-line code, several times the compile
            time).  See :func:`_min_norm_direction` for what each is for.
        min_norm_chunks, min_norm_chunk: under vmap, the gated min-norm part solves the
            grasps that need it in chunks of ``min_norm_chunk`` grasps, or where that is None
            of 1 / ``min_norm_chunks`` of the batch (at least 256).  A chunk costs about its
            size in flops (what counts on a CPU) and a fixed number of kernel launches (what
            counts on a GPU for small chunks): dense needs (random grasps, half of them not
            force closed) want few large chunks, sparse ones (the search's bound-gated
            calls, under 1 % of a batch) smaller ones.
        enumeration_barriers: which intermediates of the K = 3 enumeration are materialised
            (an optimisation barrier each) rather than fused by XLA into their consumers:
            "edge_factors" (the shared per-axis factors of the E^3 edge-edge-edge grid, on
            E^2 planes), "gon_factors" (those of the six E^2 gon-edge-vertex grids, where
            fusing recomputes only per-axis terms) and "values" (the 896 candidate values
            before their min).  Fused: fewer bytes moved, more flops; the values are the
            same up to rounding (bit-identical on the CPU).  () fuses everything; None (the
            default) picks by backend: () on the CPU and all three elsewhere, the faster on
            each (experiments/results/design_notes.md).
        seed: seed of the fixed directions (a trace-time constant, not a PRNG key).
    """

    method: str = "auto"
    num_starts: int = 8
    walk_steps: int = 16
    lp_steps: int = 8
    num_directions: int = 64
    min_norm_steps: int | None = None
    min_norm_loop: str = "scalars"
    min_norm_chunks: int = 4
    min_norm_chunk: int | None = None
    enumeration_barriers: tuple | None = None
    seed: int = 0

    def __post_init__(self):
        if self.min_norm_loop not in ("scalars", "packed", "unrolled"):
            raise ValueError(f"QualitySettings.min_norm_loop must be scalars, packed or unrolled, "
                             f"got {self.min_norm_loop!r}")
        if self.method not in METHODS:
            raise ValueError(f"QualitySettings.method must be one of {METHODS}, got {self.method!r}")
        steps = (self.walk_steps, self.lp_steps, self.min_norm_steps or 0)
        if self.num_starts < 1 or min(steps) < 0:
            raise ValueError(f"QualitySettings: step counts must be >= 0, starts >= 1: {self}")
        if self.min_norm_chunks < 1 or (self.min_norm_chunk is not None and self.min_norm_chunk < 1):
            raise ValueError(f"QualitySettings: min_norm_chunks must be >= 1 and min_norm_chunk >= 1 or None, "
                             f"got {self.min_norm_chunks}, {self.min_norm_chunk}")
        if self.enumeration_barriers is not None and (
                not isinstance(self.enumeration_barriers, tuple) or not set(self.enumeration_barriers) <= set(BARRIERS)):
            raise ValueError(f"QualitySettings.enumeration_barriers must be None or a tuple of {BARRIERS}, "
                             f"got {self.enumeration_barriers!r}")
        if self.num_directions < self.num_starts:
            raise ValueError(f"QualitySettings: num_directions < num_starts: {self}")


# The fields of QualitySettings that change how Q is computed but not its value (beyond float32
# rounding): loop layouts, chunk sizes, what is materialised.
LAYOUT_FIELDS = ("min_norm_loop", "min_norm_chunks", "min_norm_chunk", "enumeration_barriers")


def value_settings(settings: QualitySettings) -> QualitySettings:
    """``settings`` with its layout fields (LAYOUT_FIELDS) at their defaults: two settings with
    the same value_settings compute the same Q up to rounding."""
    defaults = QualitySettings()
    return dataclasses.replace(settings, **{f: getattr(defaults, f) for f in LAYOUT_FIELDS})


# --------------------------------------------------------------------------------------------
# Wrenches
# --------------------------------------------------------------------------------------------


def tangent_frame(normals: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Orthonormal tangents (t1, t2) of unit normals (..., 3), branch-free.

    The frame of Duff et al. (2017, "Building an orthonormal basis, revisited"), with
    s = sign(n_z) (+1 at n_z = 0): t1 = (1 - s n_x^2/(s+n_z), -s n_x n_y/(s+n_z), -s n_x),
    t2 = (-n_x n_y/(s+n_z), s - n_y^2/(s+n_z), -n_y).  (n, t1, t2) is right-handed.
    """
    nx, ny, nz = normals[..., 0], normals[..., 1], normals[..., 2]
    s = jnp.where(nz >= 0, 1.0, -1.0).astype(normals.dtype)
    a = -1.0 / (s + nz)
    b = nx * ny * a
    t1 = jnp.stack([1.0 + s * nx * nx * a, s * b, -s * nx], axis=-1)
    t2 = jnp.stack([b, s + ny * ny * a, -ny], axis=-1)
    return t1, t2


def _tangent_frame_np(normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """float64 numpy twin of :func:`tangent_frame` (same formula)."""
    nx, ny, nz = normals[..., 0], normals[..., 1], normals[..., 2]
    s = np.where(nz >= 0, 1.0, -1.0)
    a = -1.0 / (s + nz)
    b = nx * ny * a
    t1 = np.stack([1.0 + s * nx * nx * a, s * b, -s * nx], axis=-1)
    t2 = np.stack([b, s + ny * ny * a, -ny], axis=-1)
    return t1, t2


def cone_wrenches(positions, normals, center, mu, radius, num_edges: int = 8) -> jax.Array:
    """Primitive wrenches w_kj = [f_kj, (p_k - c) × f_kj / ρ] (module docstring), JAX.

    Args:
        positions: (..., K, 3) contact points.
        normals: (..., K, 3) inward normals (normalised here).
        center: (3,) (or broadcastable (..., 1, 3)) centre of mass c.
        mu: friction coefficient μ >= 0 (scalar, may be traced).
        radius: torque scale ρ > 0 (scalar, may be traced).
        num_edges: E, static.

    Returns:
        (..., K*E, 6) wrenches, contact-major (row k*E + j is w_kj).
    """
    n = normals / jnp.linalg.norm(normals, axis=-1, keepdims=True)
    t1, t2 = tangent_frame(n)
    ang = 2.0 * math.pi * np.arange(num_edges) / num_edges
    cos = jnp.asarray(np.cos(ang), n.dtype)
    sin = jnp.asarray(np.sin(ang), n.dtype)
    mu = jnp.asarray(mu, n.dtype)
    f = n[..., None, :] + mu * (cos[:, None] * t1[..., None, :] + sin[:, None] * t2[..., None, :])
    r = (positions - jnp.asarray(center, n.dtype))[..., None, :]  # (..., K, 1, 3)
    tau = jnp.cross(jnp.broadcast_to(r, f.shape), f) / jnp.asarray(radius, n.dtype)
    w = jnp.concatenate([f, tau], axis=-1)  # (..., K, E, 6)
    return w.reshape(w.shape[:-3] + (w.shape[-3] * num_edges, 6))


def cone_wrenches_np(positions, normals, center, mu, radius, num_edges: int = 8) -> np.ndarray:
    """float64 numpy twin of :func:`cone_wrenches`: (..., K*E, 6)."""
    positions = np.asarray(positions, np.float64)
    n = np.asarray(normals, np.float64)
    n = n / np.linalg.norm(n, axis=-1, keepdims=True)
    t1, t2 = _tangent_frame_np(n)
    ang = 2.0 * math.pi * np.arange(num_edges) / num_edges
    f = n[..., None, :] + mu * (
        np.cos(ang)[:, None] * t1[..., None, :] + np.sin(ang)[:, None] * t2[..., None, :]
    )
    r = (positions - np.asarray(center, np.float64))[..., None, :]
    tau = np.cross(np.broadcast_to(r, f.shape), f) / float(radius)
    w = np.concatenate([f, tau], axis=-1)
    return w.reshape(w.shape[:-3] + (w.shape[-3] * num_edges, 6))


# --------------------------------------------------------------------------------------------
# Batched kernel
# --------------------------------------------------------------------------------------------


def _sample_directions(settings: QualitySettings) -> np.ndarray:
    """(M, 6) fixed unit directions on S^5 (a trace-time constant of the seed).

    The first 12 are ±e_i (force and torque axes), the rest Gaussian-normalised.
    """
    rng = np.random.default_rng(settings.seed)
    axes = np.concatenate([np.eye(6), -np.eye(6)])
    rand = rng.standard_normal((max(settings.num_directions - 12, 0), 6))
    d = np.concatenate([axes, rand / np.linalg.norm(rand, axis=1, keepdims=True)])
    return d[: settings.num_directions]


def _householder_frame(u: jax.Array) -> jax.Array:
    """(6, 6) symmetric orthogonal H with H e_0 = u (row 0 of H is u), for unit u."""
    e0 = jnp.zeros_like(u).at[0].set(1.0)
    flip = u[0] > 0  # reflect e_0 to -u then negate, to keep v = e_0 -/+ u well away from 0
    v = jnp.where(flip, e0 + u, e0 - u)
    H = jnp.eye(6, dtype=u.dtype) - 2.0 * jnp.outer(v, v) / (v @ v)
    return jnp.where(flip, H.at[0].multiply(-1.0), H)


def _unit(v: jax.Array) -> jax.Array:
    nv = jnp.linalg.norm(v)
    safe = nv > 1e-30
    return jnp.where(safe, v / jnp.where(safe, nv, 1.0), jnp.zeros_like(v).at[0].set(1.0))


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


def _enumerated_quality_6x6(W: jax.Array, num_edges: int) -> jax.Array:
    """min over the candidate facets of h(±y/|y|), y the polar vertex W_S y = 1 (K = 3).

    The direct form (``method="enumerate6"``): one pivoted 6 x 6 solve per candidate; kept
    as the reference of :func:`_enumerated_quality` and as the benchmark's baseline.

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


# --- The reduced enumeration (K = 3): 3x3 solves on per-grasp tables ------------------------


def _cone_directions(num_edges: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Constant directions in a contact's 3-D "cone coordinates" (see :func:`_reduced_tables`).

    With g_j = (1, cos a_j, sin a_j), every b with g_j . b = 1 for the wrenches a pattern puts
    on the contact is e0 + (a combination of these):
      edge (j, j+1): d_j = (cos(π/E), -cos m_j, -sin m_j), m_j = (a_j + a_{j+1})/2
        (orthogonal to g_j and g_{j+1});
      vertex i: v1_i = (0, -sin a_i, cos a_i) and v2_i = (-1, cos a_i, sin a_i)
        (orthogonal to g_i);
      whole E-gon: nothing free (b = e0).
    Returns (E, 3) arrays d, v1, v2 (float64).
    """
    E = num_edges
    a = 2.0 * math.pi * np.arange(E) / E
    m = a + math.pi / E
    d = np.stack([np.full(E, math.cos(math.pi / E)), -np.cos(m), -np.sin(m)], -1)
    v1 = np.stack([np.zeros(E), -np.sin(a), np.cos(a)], -1)
    v2 = np.stack([-np.ones(E), np.cos(a), np.sin(a)], -1)
    return d, v1, v2


def _inv3(F: jax.Array) -> jax.Array:
    """Inverse of (..., 3, 3) matrices by the adjugate (non-finite where singular)."""
    c0, c1, c2 = F[..., :, 0], F[..., :, 1], F[..., :, 2]
    r0, r1, r2 = jnp.cross(c1, c2), jnp.cross(c2, c0), jnp.cross(c0, c1)
    det = jnp.sum(c0 * r0, axis=-1)
    return jnp.stack([r0, r1, r2], axis=-2) / det[..., None, None]


class ContactTables(NamedTuple):
    """Per-contact quantities of the K = 3 reduced enumeration (:func:`_reduced_tables`).

    Functions of one contact's E wrenches alone, so a caller that evaluates many grasps on a
    fixed set of contacts (the search, on the hierarchy's units) computes them once per
    contact and gathers them (:func:`contact_tables`).  Leading axes are the caller's.
    """

    wrenches: jax.Array  # (..., E, 6) the contact's cone wrenches w_kj
    A: jax.Array  # (..., 6, 3) w_kj = A g_j, g_j = (1, cos a_j, sin a_j)
    lever: jax.Array  # (..., 3) r_k = (p_k - c)/ρ, recovered from A
    s0: jax.Array  # (..., 3) F_k^{-T} e0
    S: jax.Array  # (..., 3, E, 3) F_k^{-T} of the free directions (d, v1, v2) of _cone_directions


def contact_tables(wrenches: jax.Array, num_edges: int) -> ContactTables:
    """:class:`ContactTables` of contacts given by their wrenches (..., E, 6)."""
    E = num_edges
    dt = wrenches.dtype
    ang = 2.0 * math.pi * np.arange(E) / E
    cos = jnp.asarray(np.cos(ang), dt)
    sin = jnp.asarray(np.sin(ang), dt)
    Wk = wrenches
    # Small contractions are written as multiply-and-sum throughout: under vmap a dot of tiny
    # per-grasp matrices becomes a batched GEMM call, which XLA does not fuse.
    a0 = jnp.mean(Wk, axis=-2)
    a1 = (2.0 / E) * jnp.sum(cos[:, None] * Wk, axis=-2)
    a2 = (2.0 / E) * jnp.sum(sin[:, None] * Wk, axis=-2)
    A = jnp.stack([a0, a1, a2], axis=-1)  # (..., 6, 3)
    F, T = A[..., :3, :], A[..., 3:, :]
    Finv = _inv3(F)
    X = jnp.sum(T[..., :, :, None] * Finv[..., None, :, :], axis=-2)  # T @ Finv = [r_k]x
    r = 0.5 * jnp.stack([X[..., 2, 1] - X[..., 1, 2], X[..., 0, 2] - X[..., 2, 0],
                         X[..., 1, 0] - X[..., 0, 1]], axis=-1)
    FinvT = jnp.swapaxes(Finv, -1, -2)
    s0 = FinvT[..., :, 0]
    dirs = jnp.asarray(np.stack(_cone_directions(E)), dt)  # (3, E, 3)
    S = jnp.sum(FinvT[..., None, None, :, :] * dirs[:, :, None, :], axis=-1)  # (..., 3, E, 3)
    return ContactTables(Wk, A, r, s0, S)


def _reduced_tables(W: jax.Array, num_edges: int, tables: ContactTables | None = None):
    """Per-grasp tables of the reduced K = 3 facet enumeration (:func:`_enumerated_quality`).

    Contact k's wrenches are w_kj = A_k g_j, g_j = (1, cos a_j, sin a_j), A_k = [a0 a1 a2]
    (6 x 3: the wrenches of n_k, μ t1_k, μ t2_k), recovered from W by the E-gon's discrete
    Fourier sums.  For y in R^6 let b_k = A_k^T y, so <w_kj, y> = g_j . b_k: a pattern's
    equations W_S y = 1 fix b_k up to its free directions (:func:`_cone_directions`),
    b_k = e0 + Σ t δ, and b = (b_0, b_1, b_2) must lie in the 6-space range(M),
    M = [A_0^T; A_1^T; A_2^T].  That space is cut out by 3 linear equations known in closed
    form: A_k = [F_k; [r_k]x F_k] (force part F_k, lever r_k), so with s_k = F_k^{-T} b_k,
    b = M y for y = (y_f, y_t) iff s_k = y_f + y_t x r_k, i.e. iff
    (r_a - r_b) . (s_a - s_b) = 0 for the pairs (0,1), (1,2), (2,0).  Each pattern is then
    a 3 x 3 solve for its t, and y follows from b by a fixed left inverse L of M
    (y_t from the differences s_0 - s_1, s_0 - s_2; y_f = s_0 - y_t x r_0).

    Everything of one contact alone (A_k, r_k and F_k^{-T} of e0 and of the free directions)
    is in its :class:`ContactTables`, taken from ``tables`` (3 contacts) when given, else
    computed from W; what is left here is the cross-contact part: the constraint
    (r_a - r_b) . (s_a - s_b) = 0 on each direction, and L on it.

    Returns:
        A (3, 6, 3); nu (3,) the constraints' value at b = (e0, e0, e0); y0 (6,) = L (e0, e0, e0);
        and for each direction family (d, v1, v2) a pair (c, v) of (3, E, 3) constraint
        columns and (3, E, 6) y-directions, indexed [contact, j].
    """
    E = num_edges
    if tables is None:
        tables = contact_tables(W.reshape(3, E, 6), E)
    A, r, s0, S = tables.A, tables.lever, tables.s0, tables.S
    pairs = ((0, 1), (1, 2), (2, 0))
    dpair = [r[a] - r[b] for a, b in pairs]  # (3,) each
    # Constraint i on b: (r_a - r_b) . (s_a - s_b) = 0, s_k = F_k^{-T} b_k.  A direction δ in
    # block k has s_k = F_k^{-T} δ (from the tables) and enters constraint i with the sign of
    # k in pair i: +1 first, -1 second, 0 absent.
    sign = np.zeros((3, 3))
    for i, (a, b) in enumerate(pairs):
        sign[a, i], sign[b, i] = 1.0, -1.0

    def columns(s):  # s (3 k, ..., 3) -> (3 k, ..., 3 i)
        return jnp.stack([jnp.stack([float(sign[k, i]) * jnp.sum(dpair[i] * s[k], axis=-1)
                                     for i in range(3)], -1) for k in range(3)])

    d1, d2 = r[0] - r[1], r[0] - r[2]
    n = jnp.cross(d1, d2)
    nn = jnp.sum(n * n)
    nd1 = jnp.cross(n, d1)
    gam_scale = 1.0 / (nn * jnp.sum(d1 * d1))

    def from_s(s0_, e1, e2):  # y = L b from s_0 and the differences e1 = s0 - s1, e2 = s0 - s2
        yt = (jnp.sum(e2 * n, -1)[..., None] * d1 - jnp.sum(e1 * n, -1)[..., None] * d2) / nn \
            + (jnp.sum(e1 * nd1, -1) * gam_scale)[..., None] * n
        yf = s0_ - jnp.cross(yt, jnp.broadcast_to(r[0], yt.shape))
        return jnp.concatenate([yf, yt], axis=-1)

    nu = jnp.sum(columns(s0), axis=0)  # Σ_k N_k e0
    y0 = from_s(s0[0], s0[0] - s0[1], s0[0] - s0[2])
    families = []
    for f in range(3):
        Sf = S[:, f]  # (3 k, E, 3)
        c = columns(Sf)  # (3, E, 3)
        zero = jnp.zeros_like(Sf[0])
        v = jnp.stack([from_s(Sf[0], Sf[0], Sf[0]),  # direction in block 0: e1 = e2 = s
                       from_s(zero, -Sf[1], zero),  # block 1: e1 = -s
                       from_s(zero, zero, -Sf[2])])  # block 2: e2 = -s
        families.append((c, v))
    return A, nu, y0, families


def _cross_l(a, b):
    """Cross product of 3-vectors held as lists of arrays (structure of arrays)."""
    return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]


def _dot_l(a, b):
    return functools.reduce(lambda x, y: x + y, [u * v for u, v in zip(a, b)])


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


def _solve_patterns_factored(nu, cols, vdirs, y0, barrier: bool = True):
    """:func:`_solve_patterns`' coefficients and |y|^2, the shared factors computed once.

    A pattern's three free directions come from different grid axes, so every quantity of
    two of them (the cross products and numerators of Cramer's rule, the Gram entries
    v_a . v_b) lives on a grid of one dimension less, e.g. E^2 instead of E^3.  These are
    computed on their own grids and materialised (an optimisation barrier: fused into the
    full grid, XLA would recompute them per element); per pattern are left the determinant
    c_a . (c_b x c_c), three products and |y|^2 = |y0|^2 + 2 Σ t_a y0.v_a + Σ t_a t_b v_a.v_b,
    about 40 flops instead of about 110.  The expansion of |y|^2 loses relative accuracy only
    where |y| is much smaller than |t_a v_a|, i.e. for facets far from the origin, which do not
    decide Q (the least offset 1/|y| does).
    """
    (ca, cb, cc), (va, vb, vc) = cols, vdirs
    nu = [nu[i] for i in range(3)]
    y0 = [y0[c] for c in range(6)]
    xbc = _cross_l(cb, cc)
    # nu . (c_c x c_a) = c_a . (nu x c_c) and nu . (c_a x c_b) = c_a . (c_b x nu): the cross
    # products with nu live on one axis, the dots with c_a on two.
    factors = dict(
        xbc=xbc,
        na=-_dot_l(nu, xbc), nb=-_dot_l(ca, _cross_l(nu, cc)), nc=-_dot_l(ca, _cross_l(cb, nu)),
        ga=_dot_l(y0, va), gb=_dot_l(y0, vb), gc=_dot_l(y0, vc),
        Gaa=_dot_l(va, va), Gbb=_dot_l(vb, vb), Gcc=_dot_l(vc, vc),
        Gab=_dot_l(va, vb), Gac=_dot_l(va, vc), Gbc=_dot_l(vb, vc), yy=_dot_l(y0, y0))
    f = jax.lax.optimization_barrier(factors) if barrier else factors
    inv = 1.0 / _dot_l(ca, f["xbc"])
    ta, tb, tc = f["na"] * inv, f["nb"] * inv, f["nc"] * inv
    norm2 = (f["yy"] + 2.0 * (ta * f["ga"] + tb * f["gb"] + tc * f["gc"])
             + ta * ta * f["Gaa"] + tb * tb * f["Gbb"] + tc * tc * f["Gcc"]
             + 2.0 * (ta * tb * f["Gab"] + ta * tc * f["Gac"] + tb * tc * f["Gbc"]))
    return [ta, tb, tc], norm2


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


def _pattern_values_valid(nu, cols, vdirs, y0, kinds, num_edges, barrier: bool = True):
    """±1/|y| of the broadcast patterns that are facets, from their solved coefficients alone.

    ``kinds`` names each free direction: "edge" (d_j, coefficient t) or the vertex pair
    "v1"/"v2" (coefficients s1, s2).  In cone coordinates the pattern's hyperplane supports
    contact k's E-gon (max_j g_j . b_k = 1) iff t < 0 for an edge and |s1| <= s2 tan(π/E)
    for a vertex, and has it on its far side (min_j g_j . b_k = 1) iff t > 0, resp.
    |s1| <= -s2 tan(π/E); a whole E-gon is always on the hyperplane.  A pattern supporting
    every contact is a facet with offset 1/|y| (an upper bound of Q when the origin is
    inside, the exact Q at the least one); one with every contact on its far side separates
    the origin from W, so Q <= -1/|y|.  No h evaluation: about half the flops of
    :func:`_pattern_values`, exact in exact arithmetic, and float32 only misjudges patterns
    with a coefficient near 0, whose hyperplanes nearly contain a whole E-gon and so differ
    from a neighbouring facet by that coefficient.
    """
    coef, norm2 = _solve_patterns_factored(nu, cols, vdirs, y0, barrier)
    tan = math.tan(math.pi / num_edges)
    sup = sep = None
    for i, kind in enumerate(kinds):
        if kind == "edge":
            s_up, s_ep = coef[i] < 0, coef[i] > 0
        elif kind == "v1":
            s1, s2 = coef[i], coef[i + 1]
            s_up, s_ep = jnp.abs(s1) <= s2 * tan, jnp.abs(s1) <= -s2 * tan
        else:
            continue
        sup = s_up if sup is None else sup & s_up
        sep = s_ep if sep is None else sep & s_ep
    ok = jnp.isfinite(norm2) & (norm2 > 0)
    rs = jax.lax.rsqrt(jnp.where(ok, norm2, 1.0))
    return jnp.where(ok & sup, rs, jnp.where(ok & sep, -rs, jnp.inf))


def _pattern_wrenches(num_edges: int) -> np.ndarray:
    """(E^3 + 6 E^2, 6) wrench indices of the candidate facets of a K = 3 grasp hull.

    The E wrenches of one contact lie on a 2-flat, so a facet (5-flat) meets contact k in a
    vertex, an edge or the whole E-gon, and 6 affinely independent points of it come in one
    of three patterns:
      (2, 2, 2): an edge (j, j+1) of every contact, E^3 candidates, (j0, j1, j2) with j0 major;
      (3, 2, 1): the whole E-gon of k (its wrenches 0, E/3, 2E/3 stand for it), an edge j of
        k2 and a vertex i of k3, E^2 candidates (j, i) for each ordered (k2, k3),
        k = 3 - k2 - k3;
      (3, 3, 0): two whole E-gons; their span is a linear 5-space through the origin
        (two contacts cannot resist torque about the line through them), so such a facet
        has offset 0 and is left out (Q > 0 never needs it; :func:`_pair_normals`).
    Both enumerations use this order (:func:`_enumerated_quality` builds its candidates on
    the same grids).
    """
    E = num_edges
    g3 = np.stack(np.meshgrid(*[np.arange(E)] * 3, indexing="ij"), -1).reshape(-1, 3)
    rows = [np.stack([k * E + (g3[:, k] + o) % E for k in range(3) for o in (0, 1)], -1)]
    g2 = np.stack(np.meshgrid(np.arange(E), np.arange(E), indexing="ij"), -1).reshape(-1, 2)
    for k2 in range(3):
        for k3 in range(3):
            if k2 == k3:
                continue
            k = 3 - k2 - k3
            gon = [np.full(len(g2), k * E + o) for o in (0, E // 3, (2 * E) // 3)]
            rows.append(np.stack(gon + [k2 * E + g2[:, 0], k2 * E + (g2[:, 0] + 1) % E,
                                        k3 * E + g2[:, 1]], -1))
    return np.concatenate(rows).astype(np.int32)


def _enumerated_quality(W: jax.Array, num_edges: int, valid_only: bool = False,
                        tables: ContactTables | None = None, barriers: tuple = BARRIERS):
    """min over the candidate facets of h(±y/|y|) for a K = 3 hull, by 3 x 3 solves.

    The candidates are those of :func:`_pattern_wrenches` (E^3 edge-edge-edge patterns and
    6 E^2 gon-edge-vertex ones); :func:`_reduced_tables` turns each pattern's 6 x 6 system
    W_S y = 1 into a 3 x 3 one on per-grasp tables, so a candidate costs about 150 flops
    instead of about 800.  Exact for a full-dimensional K = 3 hull with the origin inside; an
    upper bound of Q in every case (h is evaluated at the y obtained, whatever its error).
    ``valid_only`` scores only the patterns that are facets (:func:`_pattern_values_valid`).
    ``barriers`` names the intermediates materialised (``QualitySettings.enumeration_barriers``).

    Returns:
        (the least value, the index of its pattern in :func:`_pattern_wrenches`).
    """
    E = num_edges
    A, nu, y0, ((cd, vd), (c1, v1), (c2, v2)) = _reduced_tables(W, E, tables)

    def comps(x, k, shape):  # (3, E, n) table -> list of n arrays of a broadcast shape
        return [x[k, :, i].reshape(shape) for i in range(x.shape[-1])]

    if valid_only:
        def values(cols, vdirs, kinds):
            barrier = ("edge_factors" if kinds[1] == "edge" else "gon_factors") in barriers
            return _pattern_values_valid(nu, cols, vdirs, y0, kinds, E, barrier).reshape(-1)
    else:
        def values(cols, vdirs, kinds):
            return _pattern_values(A, nu, cols, vdirs, y0, E).reshape(-1)
    # edge - edge - edge: grid (j0, j1, j2)
    shapes = ((E, 1, 1), (1, E, 1), (1, 1, E))
    cols = tuple(comps(cd, k, shapes[k]) for k in range(3))
    vdirs = tuple(comps(vd, k, shapes[k]) for k in range(3))
    parts = [values(cols, vdirs, ("edge", "edge", "edge"))]
    # gon at k, edge j at k2 (grid axis 0), vertex i at k3 (grid axis 1)
    for k2 in range(3):
        for k3 in range(3):
            if k2 == k3:
                continue
            cols = (comps(cd, k2, (E, 1)), comps(c1, k3, (1, E)), comps(c2, k3, (1, E)))
            vdirs = (comps(vd, k2, (E, 1)), comps(v1, k3, (1, E)), comps(v2, k3, (1, E)))
            parts.append(values(cols, vdirs, ("edge", "v1", "v2")))
    # Materialise the candidates' values before reducing them: the min and the argmin fused
    # into the candidates' expression made XLA's CPU code many times slower.
    vals = jnp.concatenate(parts)
    vals = jax.lax.optimization_barrier(vals) if "values" in barriers else vals
    return jnp.min(vals), jnp.argmin(vals).astype(jnp.int32)


def _first_true_l(flags):
    """One-hot list marking the first True of a list of booleans (all False if none)."""
    seen = jnp.zeros_like(flags[0])
    out = []
    for f in flags:
        out.append(f & ~seen)
        seen = seen | f
    return out


def _corral_geometry_l(P, active, tol):
    """Affine min-norm point of a corral, structure of arrays (:func:`_min_norm_direction`).

    Classical Gram-Schmidt with re-orthogonalisation (CGS2, as stable as modified GS) of the
    corral's difference vectors from its first active slot (the anchor), unrolled over the
    slots; every quantity is a list of scalars so that the whole solve is elementwise.

    Args:
        P: m lists of 6 scalars, the corral's points (stale where a slot is empty).
        active: m booleans.
        tol: length below which a difference vector adds no direction.

    Returns:
        x (6 scalars) the min-norm point of the corral's affine hull, alpha (m) its affine
        weights (0 in empty slots), Q (m lists of 6) orthonormal rows spanning the corral's
        difference vectors (zero rows where a slot adds no new direction).
    """
    m = len(P)
    anchor = _first_true_l(active)
    p0 = [functools.reduce(lambda a, b: a + b, [jnp.where(anchor[s], P[s][c], 0.0) for s in range(m)])
          for c in range(6)]
    use = [active[s] & ~anchor[s] for s in range(m)]
    q_rows = []
    R = [[None] * m for _ in range(m)]  # R[r][i], r <= i: upper triangle
    for i in range(m):
        v = [jnp.where(use[i], P[i][c] - p0[c], 0.0) for c in range(6)]
        c1 = [_dot_l(q, v) for q in q_rows]
        v = [v[c] - sum(cr * q[c] for cr, q in zip(c1, q_rows)) for c in range(6)] if q_rows else v
        c2 = [_dot_l(q, v) for q in q_rows]
        v = [v[c] - sum(cr * q[c] for cr, q in zip(c2, q_rows)) for c in range(6)] if q_rows else v
        rii = jnp.sqrt(_dot_l(v, v))
        ok = use[i] & (rii > tol)
        inv = jnp.where(ok, 1.0 / jnp.where(ok, rii, 1.0), 0.0)
        q_rows.append([vc * inv for vc in v])
        for r in range(i):
            R[r][i] = c1[r] + c2[r]
        R[i][i] = jnp.where(ok, rii, 1.0)
    c = [_dot_l(q, p0) for q in q_rows]
    x = [p0[k] - sum(c[r] * q_rows[r][k] for r in range(m)) for k in range(6)]
    # Project twice ("twice is enough"): Q's loss of orthogonality otherwise leaves a part of
    # x along the corral's face, which float32 shows as spurious Frank-Wolfe gaps.
    cx = [_dot_l(q, x) for q in q_rows]
    x = [x[k] - sum(cx[r] * q_rows[r][k] for r in range(m)) for k in range(6)]
    beta = [None] * m  # back substitution of R beta = -c
    for r in range(m - 1, -1, -1):
        acc = -c[r]
        for i in range(r + 1, m):
            acc = acc - R[r][i] * beta[i]
        beta[r] = acc / R[r][r]
    total = sum(beta)
    alpha = [jnp.where(active[s], jnp.where(anchor[s], 1.0 - total, beta[s]), 0.0) for s in range(m)]
    return x, alpha, q_rows


def _min_norm_direction(W: jax.Array, steps: int, start=None, loop: str = "scalars") -> jax.Array:
    """u ~ -x*/|x*| for x* the min-norm point of conv(W): Wolfe's algorithm (1976), batched.

    The corral (affinely independent wrenches whose affine hull's min-norm point is x) lives
    in 7 fixed slots.  Each step is one Wolfe cycle: after an accepted affine solution, add
    the wrench minimising <w, x> (a major cycle); compute the corral's affine min-norm point
    (:func:`_corral_geometry_l`); accept it when all weights are positive, otherwise move to
    the boundary of the simplex and drop the wrench whose weight hits zero (a minor cycle).
    It freezes once the Frank-Wolfe gap |x|^2 - min <w, x> is below a relative tolerance.

    Written as a structure of arrays: every vector of the state (the corral's slots, weights
    and points, x, the corral's orthonormal frame) is a list of scalars, every reduction a
    python-unrolled sum or compare-and-select tree, so that under ``vmap`` one Wolfe cycle is
    a single elementwise expression over the batch (XLA fuses it into one kernel; with small
    per-grasp arrays it was dozens of kernels per cycle and dominated the GPU time).

    Float32: x is tiny near the boundary, and a direction error with a component along the
    corral's face moves h(u) to first order.  So u is finally projected orthogonal to the
    corral's difference vectors, leaving only a second-order error.  When the origin is
    interior, x -> 0 and u is a harmless extra candidate (h(u) >= Q for every unit u).
    """
    m = 7
    scale = jnp.max(jnp.sum(W * W, axis=1))
    tol = 1e-6 * jnp.max(jnp.abs(W))
    # Indices come from one argmin op and rows from one gather: a compare-and-select tree
    # carrying the rows would be recomputed in several fusions, and with tied values (the
    # E-gon's wrenches often have equal norms) their roundings could disagree.
    i0 = jnp.argmin(jnp.sum(W * W, axis=1)).astype(jnp.int32)
    w0 = [W[i0, c] for c in range(6)]
    zero = jnp.zeros_like(W[0, 0])
    idx = [i0] + [jnp.full_like(i0, -1)] * (m - 1)
    lam = [jnp.ones_like(zero)] + [zero] * (m - 1)
    P = [list(w0)] + [[zero] * 6 for _ in range(m - 1)]
    x = list(w0)
    major = jnp.asarray(True)
    if start is not None:
        # Warm start from a separating facet's 6 wrenches: the corral is the facet, the
        # current point their mean (feasible), and the first cycle a minor one, which moves
        # to the facet's foot point or drops the wrenches whose weights would turn negative.
        rows, use = start
        idx = [jnp.where(use, rows[s], i) for s, i in enumerate(idx[:6])] + idx[6:]
        lam = [jnp.where(use, 1.0 / 6.0, v) for v in lam[:6]] + lam[6:]
        P = [[jnp.where(use, W[rows[s], c], p[c]) for c in range(6)] for s, p in enumerate(P[:6])] + P[6:]
        x = [jnp.where(use, jnp.mean(W[rows, c]), x[c]) for c in range(6)]
        major = ~use
    Qc = [[zero] * 6 for _ in range(m)]

    def sel(keep, a, b):  # where over matching nested lists
        if isinstance(a, list):
            return [sel(keep, u, v) for u, v in zip(a, b)]
        return jnp.where(keep, a, b)

    def body(_, carry):
        idx, lam, P, x, Qc, major, done = carry
        s_ = jnp.sum(W * jnp.stack(x), axis=1)  # multiply-reduce: fused, never a batched GEMV
        j = jnp.argmin(s_).astype(jnp.int32)
        s_j = s_[j]
        wj = [W[j, c] for c in range(6)]
        xx = _dot_l(x, x)
        gap = xx - s_j
        active = [i >= 0 for i in idx]
        empty = _first_true_l([~a for a in active])
        anchor = _first_true_l(active)
        # A best wrench already in the corral's affine hull (e.g. a 4th edge of one contact's
        # E-gon, coplanar with 3 in the corral) has gap 0 in exact arithmetic: stop.
        r = [wj[c] - sum(jnp.where(anchor[s], P[s][c], 0.0) for s in range(m)) for c in range(6)]
        cq = [_dot_l(q, r) for q in Qc]  # Qc spans the corral's face: the last cycle accepted it
        r = [r[c] - sum(cq[s] * Qc[s][c] for s in range(m)) for c in range(6)]
        dependent = _dot_l(r, r) <= (1e-5 ** 2) * scale
        in_corral = functools.reduce(lambda a, b: a | b, [i == j for i in idx])
        all_active = functools.reduce(lambda a, b: a & b, active)
        stop = major & ((gap <= 1e-5 * xx + 1e-11 * scale) | in_corral | all_active | dependent)
        done = done | stop
        add = major & ~done
        fill = [add & e for e in empty]
        idx = [jnp.where(f, j, i) for f, i in zip(fill, idx)]
        lam = [jnp.where(f, 0.0, v) for f, v in zip(fill, lam)]
        P = [[jnp.where(f, wc, pc) for wc, pc in zip(wj, p)] for f, p in zip(fill, P)]
        active = [i >= 0 for i in idx]
        y, alpha, Qy = _corral_geometry_l(P, active, tol)
        pos = [jnp.where(a, al > 1e-7, True) for a, al in zip(active, alpha)]
        ok = functools.reduce(lambda a, b: a & b, pos + [jnp.isfinite(al) for al in alpha])
        th = []
        for a, al, lm in zip(active, alpha, lam):
            neg = a & ~(al > 1e-7)
            den = lm - al
            t = jnp.where(neg & (den > 0), lm / jnp.where(den > 0, den, 1.0), jnp.inf)
            th.append(jnp.where(neg & ~(den > 0), 0.0, t))
        slot_ids = [jnp.asarray(s, jnp.int32) for s in range(m)]
        th = jnp.stack(th)
        k = jnp.argmin(th).astype(jnp.int32)
        th_k = th[k]
        theta = jnp.clip(th_k, 0.0, 1.0)
        lam_c = [jnp.where(k == s, 0.0, jnp.maximum(theta * al + (1.0 - theta) * lm, 0.0))
                 for s, al, lm in zip(slot_ids, alpha, lam)]
        tot = sum(lam_c)
        lam_c = [v / tot for v in lam_c]
        idx_c = [jnp.where(k == s, -1, i) for s, i in zip(slot_ids, idx)]
        x_c = [sum(lam_c[s] * P[s][c] for s in range(m)) for c in range(6)]
        new = (sel(ok, idx, idx_c), sel(ok, alpha, lam_c), P, sel(ok, y, x_c),
               sel(ok, Qy, Qc), ok, done)
        old = (idx, lam, P, x, Qc, major, done)
        return tuple(sel(done, o, nw) for o, nw in zip(old[:5], new[:5])) + (
            jnp.where(done, major, ok), done)

    init = (idx, lam, P, x, Qc, major, jnp.asarray(False))
    if loop == "unrolled" or not steps:
        # Straight-line code: no loop-carried state at all.
        _, _, _, x, Qc, _, _ = jax.lax.fori_loop(0, steps, body, init, unroll=True if steps else None)
    elif loop == "scalars":
        _, _, _, x, Qc, _, _ = jax.lax.fori_loop(0, steps, body, init)
    else:
        # "packed": the loop carries its state packed into 7 arrays.  Carried as ~100
        # separate per-grasp scalars, many of them starting from one shared zero, XLA's GPU
        # code begins every loop with 53 copy kernels (read in the H200's optimised HLO) to
        # give each its own buffer; packed, that goes away, but XLA's CPU code ran 4-5x
        # slower, and on a GPU it is not yet timed: the default stays "scalars".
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
    x = jnp.stack(x)
    u = _unit(-x)
    Qm = jnp.stack([jnp.stack(q) for q in Qc])
    return _unit(u - (Qm @ u) @ Qm)


def _pair_normals(levers: jax.Array) -> jax.Array:
    """(P, 6) unit normals of the linear 5-spaces holding the wrenches of two contacts.

    Contacts k, k' with levers r_k = (p_k - c)/ρ: every w = [f, r × f] of either is
    orthogonal to ν = [r_k × d, d], d = r_k - r_k'.  ±ν are the directions of the (3, 3, 0)
    hyperplanes through the origin; they certify Q <= 0 for K = 2 (h(±ν) = 0) and for
    coincident or collinear contact sets, where the min-norm point sits at the origin.
    """
    K = levers.shape[0]
    nus = []
    for k in range(K):
        for k2 in range(k + 1, K):
            d = levers[k] - levers[k2]
            nu = _unit(jnp.concatenate([jnp.cross(levers[k], d), d]))
            nus += [nu, -nu]
    return jnp.stack(nus)


class QualityBound(NamedTuple):
    """Q's cheap part and what its min-norm part needs (one grasp, or a batch of them).

    ``bound`` is the least of every candidate but the min-norm part's, an upper bound of Q
    (its value where ``undecided`` is False); where ``undecided``, Q = min(bound, h(u*)) with
    u* the min-norm direction of W, which :func:`quality_finish` computes where asked.
    """

    bound: jax.Array  # () upper bound of Q
    undecided: jax.Array  # () bool: the min-norm part may lower it
    # What the gated min-norm part reads; None where Q has no gated part (the bound is Q):
    W: Optional[jax.Array]  # (N, 6) the wrenches
    rows: Optional[jax.Array]  # (6,) int32 the warm start's wrenches (the farthest separating facet)
    use: Optional[jax.Array]  # () bool: the warm start holds


def _hull_bound_one(
    W: jax.Array, num_edges: int, dirs: jax.Array, settings: QualitySettings, levers=None,
    tables: ContactTables | None = None,
) -> QualityBound:
    """:func:`_hull_quality_one` up to its gated min-norm part (K = 3 enumeration only).

    Where the configuration has no gated part (K != 3, other methods, no min-norm steps) the
    bound is Q itself and ``undecided`` is False.
    """
    N = W.shape[0]
    K = N // num_edges
    method = settings.method
    if method == "auto":
        method = "enumerate" if K == 3 else "walk"
    enumerate_ = method in ("enumerate", "enumerate_bound", "enumerate6") and K == 3
    cand = []
    if not enumerate_:
        # Sampled upper bounds: the naive method itself, and the walk's starts.  The K = 3
        # enumeration is exact where the origin is inside and the min-norm part where it is
        # not, so there they would only cost (about a tenth of the kernel's flops).
        h = jnp.max(dirs @ W.T, axis=1)  # (M,) (one real GEMM over the batch)
        if method == "sample":
            return QualityBound(jnp.min(h), jnp.asarray(False), None, None, None)
        cand.append(jnp.min(h))
    start = None
    if levers is not None:
        nus = _pair_normals(levers)
        cand.append(jnp.min(jnp.max(jnp.sum(nus[:, None, :] * W[None, :, :], -1), axis=1)))
    if K >= 3:  # K = 2 hulls have no interior (Q <= 0): the min-norm part is exact
        if method in ("enumerate", "enumerate_bound", "enumerate6"):
            if K != 3:
                raise ValueError(f"method={method!r} needs K = 3 contacts, got K = {K}")
            if method == "enumerate6":
                cand.append(_enumerated_quality_6x6(W, num_edges))
            else:
                q_enum, best = _enumerated_quality(W, num_edges, valid_only=method == "enumerate",
                                                   tables=tables, barriers=_enumeration_barriers(settings))
                cand.append(q_enum)
                if method == "enumerate":
                    # The farthest separating facet (value < 0) starts Wolfe's corral: the
                    # min-norm point is its foot point or lies near it on the hull's boundary.
                    start = (jnp.asarray(_pattern_wrenches(num_edges))[best], q_enum < 0)
        else:
            S = settings.num_starts
            m = -jnp.mean(W, axis=0)
            starts = [_unit(m)[None]]
            if S > 1:  # the best direction of each of S - 1 groups: good and spread out
                g = dirs.shape[0] // (S - 1)
                best = jnp.argmin(h[: g * (S - 1)].reshape(S - 1, g), axis=1)
                starts.append(dirs[best + g * jnp.arange(S - 1)])
            U = jnp.concatenate(starts, axis=0)
            rhs = jnp.ones(N, W.dtype)
            a = jax.vmap(
                lambda u: _polar_walk(W, u, rhs, settings.walk_steps, settings.lp_steps)
            )(U)  # (S, 6)
            cand.append(jnp.min(jnp.max(a @ W.T, axis=1)))
    steps = _min_norm_steps(settings, start is not None)
    if start is not None and steps > 0:
        # Only grasps the enumeration leaves undecided need the min-norm part: a separating
        # facet (value < 0: the origin is outside W) or no facet at all (+inf: W is flat, e.g.
        # frictionless or coincident contacts).
        rows, use = start
        decided = (q_enum > 0) & jnp.isfinite(q_enum)
        return QualityBound(jnp.min(jnp.stack(cand)), ~decided, W, rows, use)
    u = _min_norm_direction(W, steps, start, settings.min_norm_loop)
    cand.append(jnp.max(jnp.sum(W * u, axis=1)))
    return QualityBound(jnp.min(jnp.stack(cand)), jnp.asarray(False), None, None, None)


def _enumeration_barriers(settings: QualitySettings) -> tuple:
    """``settings.enumeration_barriers``, None resolved for the default backend (at trace time)."""
    if settings.enumeration_barriers is None:
        return () if jax.default_backend() == "cpu" else BARRIERS
    return tuple(settings.enumeration_barriers)


def _min_norm_steps(settings: QualitySettings, warm: bool) -> int:
    steps = settings.min_norm_steps
    if steps is None:
        steps = MIN_NORM_STEPS_WARM if warm else MIN_NORM_STEPS_COLD
    return steps


def _finish_one(b: QualityBound, need, settings: QualitySettings) -> jax.Array:
    """Q from its :class:`QualityBound`: the gated min-norm part where ``need`` and undecided.

    Where ``need`` is False an undecided grasp keeps its bound (>= Q); a caller that passes
    False only where no value below the bound changes its decision (the search's acceptance
    test, its argmax over children) loses nothing.  Under vmap the min-norm part is solved
    only for the grasps that need it (:func:`_gated_min_norm`).
    """
    if b.rows is None:  # no gated part: the bound is Q
        return b.bound
    steps = _min_norm_steps(settings, True)
    mn = _gated_min_norm(steps, settings.min_norm_loop, settings.min_norm_chunk, settings.min_norm_chunks)(
        b.W, b.rows, b.use, b.undecided & need)
    return jnp.minimum(b.bound, mn)


def _hull_quality_one(
    W: jax.Array, num_edges: int, dirs: jax.Array, settings: QualitySettings, levers=None,
    tables: ContactTables | None = None,
) -> jax.Array:
    """Q of one point set W (N, 6), N = K * E (module docstring); levers (K, 3) or None.

    ``tables`` (:class:`ContactTables` of the K contacts) spares the K = 3 enumeration their
    per-contact part.
    """
    b = _hull_bound_one(W, num_edges, dirs, settings, levers, tables)
    return _finish_one(b, True, settings)


# Under vmap the gated min-norm part solves the grasps that need it in chunks of a fraction of
# the batch (QualitySettings.min_norm_chunks) but at least MIN_NORM_CHUNK_MIN grasps, as many
# chunks as they fill.
MIN_NORM_CHUNK_MIN = 256


def _min_norm_value(W, rows, use, steps, loop="scalars"):
    u = _min_norm_direction(W, steps, (rows, use), loop)
    return jnp.max(jnp.sum(W * u, axis=1))


@functools.lru_cache(maxsize=None)
def _gated_min_norm(steps: int, loop: str = "scalars", chunk: int | None = None, chunks: int = 4):
    """h(u) of the min-norm direction of W where ``need``, +inf elsewhere (one grasp).

    Its batching rule does the work only for the grasps that need it: their indices are
    compacted to the front and solved ``ceil(n / T)`` chunks of T at a time in a while loop
    (T = ``chunk``, or 1 / ``chunks`` of the batch), so a batch where a quarter of the grasps
    need it costs a quarter of the ungated min-norm part.  (Each chunk also costs a fixed
    number of kernel launches, about 150 on the H200: with few grasps per chunk, fewer
    larger chunks may win.)  Nested vmaps (chains x candidates, a parameter
    sweep over those) are flattened into one batch first.  Values equal the ungated ones
    up to rounding: the same per-grasp computation runs on the same inputs (XLA may round a
    differently shaped batch differently).
    """

    @jax.custom_batching.custom_vmap
    def one(W, rows, use, need):
        return jax.lax.cond(need, lambda: _min_norm_value(W, rows, use, steps, loop),
                            lambda: jnp.asarray(jnp.inf, W.dtype))

    @jax.custom_batching.custom_vmap
    def flat(W, rows, use, need):  # a flat batch (N, ...): the compacted solve
        N = need.shape[0]
        T = min(N, chunk if chunk is not None else max(MIN_NORM_CHUNK_MIN, -(-N // chunks)))
        most = -(-N // T)
        count = jnp.sum(need.astype(jnp.int32))
        order = jnp.nonzero(need, size=most * T, fill_value=N)[0].astype(jnp.int32)
        out = jnp.full((N,), jnp.inf, W.dtype)

        def body(carry):
            c, out = carry
            ids = jax.lax.dynamic_slice(order, (c * T,), (T,))
            safe = jnp.minimum(ids, N - 1)
            vals = jax.vmap(lambda w, r, u: _min_norm_value(w, r, u, steps, loop))(W[safe], rows[safe], use[safe])
            return c + 1, out.at[ids].set(vals, mode="drop")  # padding ids (= N) are dropped

        n_chunks = (count + T - 1) // T
        return jax.lax.while_loop(lambda cr: cr[0] < n_chunks, body, (jnp.int32(0), out))[1]

    def _broadcast(axis_size, in_batched, args):
        return [a if b else jnp.broadcast_to(a, (axis_size,) + a.shape) for a, b in zip(args, in_batched)]

    @flat.def_vmap
    def flat_rule(axis_size, in_batched, *args):  # a vmap over a flat batch: merge the axes
        args = _broadcast(axis_size, in_batched, args)
        merged = [a.reshape((-1,) + a.shape[2:]) for a in args]
        return flat(*merged).reshape(axis_size, -1), True

    @one.def_vmap
    def one_rule(axis_size, in_batched, *args):
        return flat(*_broadcast(axis_size, in_batched, args)), True

    return one


def hull_quality(
    wrenches: jax.Array,
    num_edges: int = 8,
    settings: QualitySettings = QualitySettings(),
    levers: jax.Array | None = None,
) -> jax.Array:
    """Q = min_{|u|=1} max_i <u, w_i> of contact wrench sets (..., K*E, 6), batched JAX.

    Rows k*E .. k*E+E-1 must be the E edges of contact k (as :func:`cone_wrenches` lays
    them out).  ``levers`` (..., K, 3) = (p_k - c)/ρ, when given, adds the certificates of
    :func:`_pair_normals` for degenerate hulls.  No host checks (call it inside jit freely).
    """
    if wrenches.shape[-2] % num_edges:
        raise ValueError(f"{wrenches.shape[-2]} wrenches are not K groups of E = {num_edges}")
    with jax.default_matmul_precision("highest"):  # no TF32 / bf16 passes for float32 dots
        return _hull_quality(wrenches, num_edges, settings, levers)


def _hull_quality(wrenches, num_edges, settings, levers, tables=None, bound_only=False):
    """The batch of :func:`hull_quality`, flattened and vmapped; ``tables`` (..., K, ...) optional.

    ``bound_only``: the :class:`QualityBound` (with the batch's shape) instead of Q.
    """
    dirs = jnp.asarray(_sample_directions(settings), wrenches.dtype)
    batch = wrenches.shape[:-2]

    def flat(a, trailing):  # broadcast to the batch, then one leading axis
        a = jnp.broadcast_to(a, batch + a.shape[a.ndim - trailing:])
        return a.reshape((-1,) + a.shape[len(batch):])

    W = flat(wrenches, 2)
    lev = None if levers is None else flat(levers, 2)
    tab = None if tables is None else jax.tree_util.tree_map(lambda a: flat(a, a.ndim - len(batch)), tables)
    if bound_only:
        b = jax.vmap(lambda W, r, t: _hull_bound_one(W, num_edges, dirs, settings, r, t))(W, lev, tab)
        return jax.tree_util.tree_map(lambda a: a.reshape(batch + a.shape[1:]), b)
    q = jax.vmap(lambda W, r, t: _hull_quality_one(W, num_edges, dirs, settings, r, t))(W, lev, tab)
    return q.reshape(batch)


def l1_quality_unchecked(
    positions,
    normals,
    *,
    center,
    mu,
    radius,
    num_edges: int = 8,
    settings: QualitySettings = QualitySettings(),
) -> jax.Array:
    """:func:`l1_quality` without host-side checks: the entry the search kernel calls inside jit.

    All arguments may be traced except ``num_edges`` and ``settings`` (static).  Garbage in
    (zero normals, ρ <= 0) gives garbage out; validate at the boundary with
    :func:`l1_quality`.
    """
    positions = jnp.asarray(positions)
    dtype = positions.dtype if jnp.issubdtype(positions.dtype, jnp.floating) else jnp.float32
    positions = positions.astype(dtype)
    w = cone_wrenches(positions, jnp.asarray(normals, dtype), center, mu, radius, num_edges)
    levers = (positions - jnp.asarray(center, dtype)) / jnp.asarray(radius, dtype)
    return hull_quality(w, num_edges, settings, levers)


def contact_tables_of(positions, normals, *, center, mu, radius, num_edges: int = 8) -> ContactTables:
    """:class:`ContactTables` of contacts (..., 3) with inward normals: computed once per contact.

    A caller that scores many grasps on a fixed set of contacts (the search, on the units of
    the hierarchy) builds them once and gathers K of them per grasp for
    :func:`quality_from_tables`; the result equals :func:`l1_quality_unchecked` on the
    contacts' positions and normals up to float32 rounding.
    """
    positions = jnp.asarray(positions, jnp.float32)
    w = cone_wrenches(positions[..., None, :], jnp.asarray(normals, jnp.float32)[..., None, :], center, mu,
                      radius, num_edges)  # (..., E, 6)
    return contact_tables(w, num_edges)


def quality_from_tables(tables: ContactTables, num_edges: int = 8,
                        settings: QualitySettings = QualitySettings()) -> jax.Array:
    """Q of grasps given by their contacts' :class:`ContactTables` (..., K, ...): returns (...)."""
    K = tables.wrenches.shape[-3]
    W = tables.wrenches.reshape(tables.wrenches.shape[:-3] + (K * num_edges, 6))
    with jax.default_matmul_precision("highest"):
        return _hull_quality(W, num_edges, settings, tables.lever, tables if K == 3 else None)


def quality_bound_from_tables(tables: ContactTables, num_edges: int = 8,
                              settings: QualitySettings = QualitySettings()) -> QualityBound:
    """:func:`quality_from_tables` split in two: its cheap part, a :class:`QualityBound` (...).

    ``quality_finish(quality_bound_from_tables(t), True)`` equals ``quality_from_tables(t)``
    exactly.  A caller that needs Q exactly only where it could change a decision (the
    search: a proposal whose bound already fails the acceptance test is rejected whatever
    its Q) finishes only those, and so runs the min-norm part for fewer grasps.
    """
    K = tables.wrenches.shape[-3]
    W = tables.wrenches.reshape(tables.wrenches.shape[:-3] + (K * num_edges, 6))
    with jax.default_matmul_precision("highest"):
        return _hull_quality(W, num_edges, settings, tables.lever, tables if K == 3 else None, bound_only=True)


def quality_finish(bound: QualityBound, need=True, num_edges: int = 8,
                   settings: QualitySettings = QualitySettings()) -> jax.Array:
    """Q from a :class:`QualityBound` (...) where ``need`` (broadcast to (...)), the bound elsewhere.

    Where ``need`` is False the result is ``bound.bound`` >= Q (equal where the grasp is
    decided); the min-norm part runs only for the undecided grasps that need it.
    """
    batch = bound.bound.shape
    need = jnp.broadcast_to(jnp.asarray(need, bool), batch)
    flat = jax.tree_util.tree_map(lambda a: a.reshape((-1,) + a.shape[len(batch):]), bound)
    with jax.default_matmul_precision("highest"):
        q = jax.vmap(lambda b, n: _finish_one(b, n, settings))(flat, need.reshape(-1))
    return q.reshape(batch)


_l1_quality_jit = persistent_jit(l1_quality_unchecked, name="quality.l1_quality", static_argnames=("num_edges", "settings"))


def _validate(positions, normals, center, mu, radius, num_edges):
    """Host-side checks shared by :func:`l1_quality` and :func:`l1_quality_exact`."""
    for name, value in (("positions", positions), ("normals", normals), ("center", center),
                        ("mu", mu), ("radius", radius)):
        if isinstance(value, jax.core.Tracer):
            raise ValueError(
                f"l1_quality: {name} is a JAX tracer; inside jit call l1_quality_unchecked"
            )
    p = np.asarray(positions, np.float64)
    n = np.asarray(normals, np.float64)
    c = np.asarray(center, np.float64)
    if p.ndim < 2 or p.shape[-1] != 3:
        raise ValueError(f"positions must have shape (..., K, 3), got {p.shape}")
    if n.shape != p.shape:
        raise ValueError(f"normals shape {n.shape} does not match positions shape {p.shape}")
    if p.shape[-2] < 2:
        raise ValueError(f"need K >= 2 contacts, got K = {p.shape[-2]}")
    if c.shape != (3,):
        raise ValueError(f"center must have shape (3,), got {c.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError("positions contain NaN or inf")
    if not np.all(np.isfinite(c)):
        raise ValueError("center contains NaN or inf")
    if not np.all(np.isfinite(n)):
        raise ValueError("normals contain NaN or inf")
    norms = np.linalg.norm(n, axis=-1)
    if np.any(norms < 1e-6):
        raise ValueError(f"{int(np.sum(norms < 1e-6))} normal(s) have (near) zero length")
    if np.ndim(mu) != 0 or not np.isfinite(mu) or mu < 0:
        raise ValueError(f"mu must be a finite scalar >= 0, got {mu!r}")
    if np.ndim(radius) != 0 or not np.isfinite(radius) or radius <= 0:
        raise ValueError(f"radius (torque scale ρ) must be a finite scalar > 0, got {radius!r}")
    if not isinstance(num_edges, (int, np.integer)) or num_edges < 3:
        raise ValueError(f"num_edges must be an int >= 3, got {num_edges!r}")
    return p, n, c, float(mu), float(radius), int(num_edges)


def l1_quality(
    positions, normals, *, center, mu, radius, num_edges: int = 8, settings: QualitySettings = QualitySettings()
) -> jax.Array:
    """Grasp quality Q_μ of Sec. IV-A (module docstring), batched JAX, float32.

    Args:
        positions: (..., K, 3) contact points, K >= 2, any leading batch axes.
        normals: (..., K, 3) INWARD unit normals (normalised again here).
        center: (3,) centre of mass c (the paper: the point-cloud centroid).
        mu: friction coefficient μ >= 0.
        radius: torque scale ρ > 0; by convention the object radius (max |p - c| over
            the object's points, ``PointCloud.radius``).
        num_edges: E, friction-cone edges (default 8).
        settings: :class:`QualitySettings` of the search (static).

    Returns:
        (...) float32 array of Q, an upper bound of the exact value (error measured in
        ``experiments/quality_accuracy.py``).

    Raises:
        ValueError: zero / NaN normals, μ < 0, ρ <= 0, K < 2, shape mismatch, or a traced
            argument (inside jit use :func:`l1_quality_unchecked`).
    """
    p, n, c, mu, radius, num_edges = _validate(positions, normals, center, mu, radius, num_edges)
    batch, K = p.shape[:-2], p.shape[-2]
    p, n = p.reshape(-1, K, 3), n.reshape(-1, K, 3)
    # Pad the batch to a power of two (at least 64) so that calls of many sizes share a few
    # compiled kernels; the padding repeats the first grasp and is dropped.
    B = p.shape[0]
    size = max(64, 1 << max(B - 1, 0).bit_length())
    pad = np.zeros(size - B, np.int64)
    p, n = np.concatenate([p, p[pad]]), np.concatenate([n, n[pad]])
    f32 = jnp.float32
    q = _l1_quality_jit(
        jnp.asarray(p, f32), jnp.asarray(n, f32), center=jnp.asarray(c, f32), mu=f32(mu),
        radius=f32(radius), num_edges=num_edges, settings=settings,
    )
    return q[:B].reshape(batch)


def force_closed(q, margin: float = FORCE_CLOSURE_MARGIN):
    """The force-closure verdict Q > ``margin`` of qualities ``q`` (...): a bool array (...).

    Q is in units of the unit-normal-force wrench, torques divided by the torque scale ρ, so
    Q > m means the grasp resists every wrench of norm m per unit of total normal force:
    forces of m and torques of m ρ.  The default m = 1e-3 (``FORCE_CLOSURE_MARGIN``) is
    far above rounding, where grasps with the origin on the hull's boundary (Q = 0) land
    (1e-17 in float64, about 1e-7 in the float32 kernel, whose error is about 1e-7 at the 99th
    percentile, ``experiments/quality_accuracy.py``, and held to 2e-5 by the tests), so the
    batched and the exact verdicts differ only for grasps within that error of the margin;
    and far below the Q of a useful grasp (0.05 to 0.3): below it a grasp withstands
    disturbances of under 0.1 % of its grip.  NaN is not force closed.  Takes numpy or JAX
    arrays (inside jit too).
    """
    if isinstance(q, jax.Array):
        return q > margin
    return np.asarray(q) > margin


# --------------------------------------------------------------------------------------------
# Exact reference (numpy / scipy, float64)
# --------------------------------------------------------------------------------------------


def _corral_min_norm(W: np.ndarray, S: list, lam: np.ndarray) -> tuple[list, np.ndarray]:
    """Wolfe's minor cycles: the min-norm point of conv(W[S]) from weights ``lam`` (sum 1).

    Returns the corral that holds it and its weights (all > 0).
    """
    while True:
        P = W[S]
        # least squares on differences, not the Gram KKT system: that squares thin corrals' condition
        z = np.linalg.lstsq((P[1:] - P[0]).T, -P[0], rcond=None)[0]
        alpha = np.concatenate([[1.0 - z.sum()], z])
        if np.all(alpha > 1e-14):
            return S, alpha
        neg = alpha <= 1e-14
        with np.errstate(divide="ignore", invalid="ignore"):
            th = np.where(neg, lam / (lam - alpha), np.inf)
        theta = min(1.0, float(np.min(th)))
        lam = theta * alpha + (1 - theta) * lam
        keep = lam > 1e-14
        keep[int(np.argmin(np.where(neg, th, np.inf)))] = False
        S = [s for s, k in zip(S, keep) if k]
        lam = lam[keep]
        lam = lam / lam.sum()


def _min_norm_point_np(W: np.ndarray, iters: int = 500) -> np.ndarray:
    """Exact min-norm point x* of conv(W) (N, d), Wolfe's algorithm (1976) in float64.

    A major cycle admits the first point outside the corral, in increasing order of
    <w_j, x>, whose corral solve decreases |x|: in exact arithmetic Wolfe's own choice (the
    least <w_j, x>), and x is optimal when no point does.  Under rounding the least
    <w_j, x> can be a false descent (near-flat hulls: the gain |x| t, for a hull t thin, is
    below the rounding of x, eps max|w|), where a later point still makes progress.  It stops
    early where the Wolfe gap |x|^2 - min_j <w_j, x> is at most ``_EXACT_ZERO`` s |x| (s the
    wrench scale: |x| is then the distance to that accuracy) or |x| itself is that small.
    """
    eta = _EXACT_ZERO * max(1.0, float(np.max(np.abs(W))))
    S = [int(np.argmin(np.sum(W * W, axis=1)))]
    lam = np.array([1.0])
    x = W[S[0]].copy()
    for _ in range(iters):
        norm = float(np.linalg.norm(x))
        v = W @ x
        # the gap relative to |x|: an absolute one on |x|^2 passes any |x| below its square root
        if norm <= eta or x @ x - np.min(v) <= eta * norm:
            break
        v[S] = np.inf
        for j in np.argsort(v)[: W.shape[0] - len(S)]:
            S_j, lam_j = _corral_min_norm(W, S + [int(j)], np.append(lam, 0.0))
            x_j = lam_j @ W[S_j]
            if np.linalg.norm(x_j) < norm * (1.0 - 1e-12):
                break
        else:
            break
        S, lam, x = S_j, lam_j, x_j
    return x


def hull_quality_exact(W: np.ndarray) -> float:
    """Exact Q = min_{|u|=1} max_i <u, w_i> of one point set W (N, 6), float64.

    Full-dimensional hull with the origin clearly inside: the least facet offset from qhull's
    equations.  Where that is below ``_EXACT_CHECK`` times the wrench scale s (the origin on
    or near the boundary, e.g. a near-flat hull), the min-norm point x* (Wolfe's algorithm)
    decides: a separating hyperplane, min_i <w_i, x*> > ``_EXACT_ZERO`` s |x*|, proves the
    origin outside and Q = -|x*|; else a least offset above ``_EXACT_ZERO`` s is a genuine,
    tiny interior margin, and below it the origin is on the boundary to rounding:
    Q = -|x*| <= 0, never a rounding-level positive.  Lower-dimensional hull (affine rank < 6,
    e.g. μ = 0 or coplanar contacts): it has no interior, so Q = -dist(0, W) <= 0.
    """
    from scipy.spatial import ConvexHull, QhullError

    W = np.asarray(W, np.float64)
    scale = max(1.0, float(np.max(np.abs(W))))
    sv = np.linalg.svd(W - W.mean(axis=0), compute_uv=False)
    full = sv.size >= 6 and sv[5] > 1e-9 * scale * math.sqrt(W.shape[0])
    q_in = -np.inf
    if full:
        try:
            hull = ConvexHull(W)
        except QhullError:
            hull = ConvexHull(W, qhull_options="QJ")
        # equations: n . x + c <= 0 inside, |n| = 1; the origin's distance to facet is -c.
        q_in = float(np.min(-hull.equations[:, -1]))
        if q_in > _EXACT_CHECK * scale:
            return q_in
    x = _min_norm_point_np(W)
    dist = float(np.linalg.norm(x))
    if dist > _EXACT_ZERO * scale and float(np.min(W @ x)) > _EXACT_ZERO * scale * dist:
        return -dist
    if q_in > _EXACT_ZERO * scale:
        return q_in
    return -dist


def l1_quality_exact(positions, normals, *, center, mu, radius, num_edges: int = 8) -> np.ndarray:
    """Exact Q_μ (same signature and convention as :func:`l1_quality`), numpy + scipy.

    Returns a float64 array of shape (...), looping over the batch on the host.
    """
    p, n, c, mu, radius, num_edges = _validate(positions, normals, center, mu, radius, num_edges)
    w = cone_wrenches_np(p, n, c, mu, radius, num_edges)
    flat = w.reshape((-1,) + w.shape[-2:])
    q = np.array([hull_quality_exact(W) for W in flat], np.float64)
    return q.reshape(w.shape[:-2])


def hull_force_resistance_exact(W: np.ndarray) -> float:
    """The largest pure force every direction of which W (N, 6) resists: the radius of the
    largest ball about the origin in W's slice by the force space (torque 0), float64.

    A ball of radius r in that slice lies inside every facet n . w + c <= 0 iff
    r |n_force| <= -c, so the radius is min over facets of -c / |n_force| (facets parallel to
    the force space bound nothing there).  It does not depend on the torque scale.  0 where
    the origin is not strictly inside a full-dimensional hull (:func:`hull_quality_exact`
    decides wherever qhull's least offset is near 0).
    """
    from scipy.spatial import ConvexHull, QhullError

    W = np.asarray(W, np.float64)
    scale = max(1.0, float(np.max(np.abs(W))))
    try:
        hull = ConvexHull(W)
    except QhullError:  # flat or degenerate: no interior unless joggling finds one
        if not hull_quality_exact(W) > 0:
            return 0.0
        hull = ConvexHull(W, qhull_options="QJ")
    offset = -hull.equations[:, -1]
    if offset.min() <= _EXACT_CHECK * scale and not hull_quality_exact(W) > 0:
        return 0.0
    normal_f = np.linalg.norm(hull.equations[:, :3], axis=1)
    bounds = normal_f > 1e-12
    return float(np.min(offset[bounds] / normal_f[bounds])) if bounds.any() else np.inf


def force_resistance_exact(positions, normals, *, center, mu, num_edges: int = 8) -> np.ndarray:
    """Load bearing of grasps: the largest force through ``center`` that each grasp resists
    in every direction, per unit of total normal force (numpy + scipy, float64).

    A grasp pressing its contacts with total normal force F holds any load through the centre
    of mass (a weight, a pull) of at most F times this value; 0 where it is not force closed.
    Same conventions as :func:`l1_quality_exact` (inward normals, E-edge cones); the torque
    scale drops out.  Returns an array of shape (...).
    """
    p, n, c, mu, _, num_edges = _validate(positions, normals, center, mu, 1.0, num_edges)
    w = cone_wrenches_np(p, n, c, mu, 1.0, num_edges)
    flat = w.reshape((-1,) + w.shape[-2:])
    r = np.array([hull_force_resistance_exact(W) for W in flat], np.float64)
    return r.reshape(w.shape[:-2])
