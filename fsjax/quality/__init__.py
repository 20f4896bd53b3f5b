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
  - K = 3 (:mod:`fsjax.quality.enumeration`): the E wrenches of one contact lie on a 2-flat, so
    a facet meets each contact in a vertex, an edge or its whole E-gon and is spanned by one of
    E^3 + 6 E^2 patterns of 6 wrenches (:func:`_pattern_wrenches`). For each pattern S the polar
    vertex y = W_S^{-1} 1 is found and 1/|y| kept where S is a facet (-1/|y| where it separates
    the origin from W); the optimal facet is among them, so the result is exact for every
    full-dimensional K = 3 hull (896 candidates for E = 8). The 6 x 6 system of a pattern is
    reduced to a 3 x 3 one on per-grasp tables (:func:`_reduced_tables`): writing w_kj = A_k g_j
    with g_j = (1, cos a_j, sin a_j), each contact's share b_k = A_k^T y is e0 plus the
    pattern's free directions, and b must satisfy three linear conditions known in closed form
    (one per pair of contacts), so a candidate costs about 150 flops instead of about 800
    (experiments/quality_variants.py keeps the direct pivoted 6 x 6 solve as the reference).
  - K >= 4 (:mod:`fsjax.quality.walk`): a multi-start vertex walk on the polar
    P° = {y : <w_i, y> <= 1}, whose vertices y = a/b are the facets (normal a, offset b), so
    Q = 1 / max |y|: a ray-shooting LP along a start direction (simplex pivots on max <u, y>:
    the facet hit by the ray), then pivots to the neighbouring vertex of largest |y| (the
    adjacent facet of least offset) until none is larger (:func:`_polar_walk`).  It stops at
    a facet whose foot point lies inside it, a local minimum: starts from -mean(w) and from
    the best sampled direction of several groups guard against that; not exact.
* Outside part (Q <= 0: -dist(0, W)): the min-norm point x* of W by Wolfe's algorithm in
  fixed slots, with a Gram-Schmidt corral solve (:mod:`fsjax.quality.min_norm`); u = -x*/|x*|.
  It is written as a structure of arrays (every small vector a list of scalars) so that one
  Wolfe cycle is one fused elementwise kernel over the batch.
* Degenerate hulls: the normals of the 5-spaces holding two contacts' wrenches
  (:func:`_pair_normals`) certify Q <= 0 where the min-norm point is the origin (K = 2,
  coincident contacts).
* Fixed iteration counts, ``jnp.where`` selections, no data-dependent branches: the kernel
  is jit- and vmap-able and runs in float32 on the device.

The exact reference (:mod:`fsjax.quality.exact`: :func:`l1_quality_exact`,
:func:`hull_quality_exact`) uses qhull on the 6-D points for the inside case, a float64
min-norm-point solve for the outside case, and treats lower-dimensional hulls (empty interior,
Q <= 0) explicitly; where qhull's least offset is tiny the min-norm point decides, so that a
grasp with the origin on the hull's boundary gets Q <= 0, not a rounding-level positive.

The verdict.  ``Q > 0`` in floating point is not force closure (Q = 0 grasps score 1e-17 in
float64 and 1e-8 in float32); :func:`force_closed` asks Q > ``FORCE_CLOSURE_MARGIN``.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from fsjax._cache import persistent_jit
from fsjax.quality.enumeration import ContactTables, _enumerated_quality, _pattern_wrenches, contact_tables
from fsjax.quality.exact import force_resistance_exact
from fsjax.quality.exact import hull_force_resistance_exact
from fsjax.quality.exact import hull_quality_exact
from fsjax.quality.exact import l1_quality_exact
from fsjax.quality.min_norm import MIN_NORM_STEPS_COLD, MIN_NORM_STEPS_WARM
from fsjax.quality.min_norm import _gated_min_norm, _min_norm_direction
from fsjax.quality.walk import _sample_directions, _walk_bound
from fsjax.quality.wrenches import _pair_bound, _validate, _wrenches_and_levers
from fsjax.quality.wrenches import cone_wrenches
from fsjax.quality.wrenches import cone_wrenches_np
from fsjax.quality.wrenches import tangent_frame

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
    "value_settings",
    "FORCE_CLOSURE_MARGIN",
    "force_closed",
]


# Q above which a grasp counts as force closed: it resists every wrench of norm 1e-3 per unit
# total normal force, far above the float32 kernel's error and far below a good grasp's Q.
FORCE_CLOSURE_MARGIN = 1e-3


@dataclasses.dataclass(frozen=True)
class QualitySettings:
    """Static settings of the batched quality kernel (the paper fixes none of them).

    K = 3 contacts take the exact facet enumeration, any other K the sampled directions and
    the polar vertex walk; both add the min-norm part for grasps outside force closure.

    Attributes:
        num_starts: starts of the polar vertex walk (K >= 4).
        walk_steps: vertex-walk pivots on the facet offset, per start (K >= 4).
        lp_steps: ray-shooting LP pivots before the offset walk, per start (K >= 4).
        num_directions: fixed sampled directions on S^5 (K != 3: their least h is a
            candidate, and the walk's starts are the best of each group of them).
        min_norm_steps: Wolfe cycles of the min-norm-point (outside) part; None: 16 when
            the K = 3 enumeration warm-starts it, else 24 (``MIN_NORM_STEPS_*``); 0: none.
        min_norm_chunks, min_norm_chunk: under vmap, the gated min-norm part solves the
            grasps that need it in chunks of ``min_norm_chunk`` grasps, or where that is None
            of 1 / ``min_norm_chunks`` of the batch (at least 256).  A chunk costs about its
            size in flops (what counts on a CPU) and a fixed number of kernel launches (what
            counts on a GPU for small chunks): dense needs (random grasps, half of them not
            force closed) want few large chunks, sparse ones (the search's bound-gated
            calls, under 1 % of a batch) smaller ones.
        seed: seed of the fixed directions (a trace-time constant, not a PRNG key).
    """

    num_starts: int = 8
    walk_steps: int = 16
    lp_steps: int = 8
    num_directions: int = 64
    min_norm_steps: int | None = None
    min_norm_chunks: int = 4
    min_norm_chunk: int | None = None
    seed: int = 0

    def __post_init__(self):
        steps = (self.walk_steps, self.lp_steps, self.min_norm_steps or 0)
        if self.num_starts < 1 or min(steps) < 0:
            raise ValueError(f"QualitySettings: step counts must be >= 0, starts >= 1: {self}")
        if self.min_norm_chunks < 1 or (self.min_norm_chunk is not None and self.min_norm_chunk < 1):
            raise ValueError(f"QualitySettings: min_norm_chunks must be >= 1 and min_norm_chunk >= 1 or None, "
                             f"got {self.min_norm_chunks}, {self.min_norm_chunk}")
        if self.num_directions < self.num_starts:
            raise ValueError(f"QualitySettings: num_directions < num_starts: {self}")


# The fields of QualitySettings that change how Q is computed but not its value (beyond float32
# rounding): the min-norm part's chunk sizes.
LAYOUT_FIELDS = ("min_norm_chunks", "min_norm_chunk")


def value_settings(settings: QualitySettings) -> QualitySettings:
    """``settings`` with its layout fields (LAYOUT_FIELDS) at their defaults: two settings with
    the same value_settings compute the same Q up to rounding."""
    defaults = QualitySettings()
    return dataclasses.replace(settings, **{f: getattr(defaults, f) for f in LAYOUT_FIELDS})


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


def _min_norm_steps(settings: QualitySettings, warm: bool) -> int:
    steps = settings.min_norm_steps
    if steps is None:
        steps = MIN_NORM_STEPS_WARM if warm else MIN_NORM_STEPS_COLD
    return steps


def _with_min_norm(W: jax.Array, cand: list, steps: int, start=None) -> QualityBound:
    """Q of W (N, 6): the least of the candidates ``cand`` and h of W's min-norm direction."""
    u = _min_norm_direction(W, steps, start)
    cand.append(jnp.max(jnp.sum(W * u, axis=1)))
    return QualityBound(jnp.min(jnp.stack(cand)), jnp.asarray(False), None, None, None)


def _enumeration_bound(W: jax.Array, num_edges: int, settings: QualitySettings, levers=None,
                       tables: ContactTables | None = None) -> QualityBound:
    """The :class:`QualityBound` of a K = 3 point set W (N, 6): the facet enumeration, with the
    min-norm part left to :func:`_finish_one` (done here when ``min_norm_steps`` is 0)."""
    cand = [] if levers is None else [_pair_bound(W, levers)]
    q_enum, best = _enumerated_quality(W, num_edges, tables)
    cand.append(q_enum)
    # The farthest separating facet (value < 0) starts Wolfe's corral: the min-norm point is
    # its foot point or lies near it on the hull's boundary.
    rows, use = jnp.asarray(_pattern_wrenches(num_edges))[best], q_enum < 0
    steps = _min_norm_steps(settings, True)
    if steps > 0:
        # Only grasps the enumeration leaves undecided need the min-norm part: a separating
        # facet (value < 0: the origin is outside W) or no facet at all (+inf: W is flat, e.g.
        # frictionless or coincident contacts).
        decided = (q_enum > 0) & jnp.isfinite(q_enum)
        return QualityBound(jnp.min(jnp.stack(cand)), ~decided, W, rows, use)
    return _with_min_norm(W, cand, steps, (rows, use))


def _generic_bound(W: jax.Array, num_edges: int, dirs: jax.Array, settings: QualitySettings,
                   levers=None) -> QualityBound:
    """Q of a point set W (N, 6) of any K, as a :class:`QualityBound` with nothing undecided:
    the sampled directions ``dirs`` (M, 6), the vertex walk (K >= 3) and the min-norm part."""
    h = jnp.max(dirs @ W.T, axis=1)  # (M,) (one real GEMM over the batch)
    cand = [jnp.min(h)]
    if levers is not None:
        cand.append(_pair_bound(W, levers))
    if W.shape[0] >= 3 * num_edges:  # K = 2 hulls have no interior (Q <= 0): the min-norm part is exact
        cand.append(_walk_bound(W, dirs, h, settings.num_starts, settings.walk_steps, settings.lp_steps))
    return _with_min_norm(W, cand, _min_norm_steps(settings, False))


def _hull_bound_one(
    W: jax.Array, num_edges: int, dirs: jax.Array, settings: QualitySettings, levers=None,
    tables: ContactTables | None = None,
) -> QualityBound:
    """:func:`_hull_quality_one` up to its gated min-norm part: the K = 3 enumeration's
    :class:`QualityBound`, or for any other K the value itself (``undecided`` False)."""
    if W.shape[0] == 3 * num_edges:
        return _enumeration_bound(W, num_edges, settings, levers, tables)
    return _generic_bound(W, num_edges, dirs, settings, levers)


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
    mn = _gated_min_norm(steps, settings.min_norm_chunk, settings.min_norm_chunks)(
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


def _batched(one, wrenches: jax.Array, levers=None, tables=None):
    """``one(W (N, 6), levers (K, 3) | None, tables | None)`` vmapped over the batch axes of
    ``wrenches`` (..., N, 6), with ``levers`` (..., K, 3) and ``tables`` (..., K, ...) broadcast
    to them; every leaf of the result gets the batch's shape in front."""
    batch = wrenches.shape[:-2]

    def flat(a, trailing):  # broadcast to the batch, then one leading axis
        a = jnp.broadcast_to(a, batch + a.shape[a.ndim - trailing:])
        return a.reshape((-1,) + a.shape[len(batch):])

    W = flat(wrenches, 2)
    lev = None if levers is None else flat(levers, 2)
    tab = None if tables is None else jax.tree_util.tree_map(lambda a: flat(a, a.ndim - len(batch)), tables)
    out = jax.vmap(one)(W, lev, tab)
    return jax.tree_util.tree_map(lambda a: a.reshape(batch + a.shape[1:]), out)


def _hull_quality(wrenches, num_edges, settings, levers, tables=None, bound_only=False):
    """The batch of :func:`hull_quality`, flattened and vmapped; ``tables`` (..., K, ...) optional.

    ``bound_only``: the :class:`QualityBound` (with the batch's shape) instead of Q.
    """
    dirs = jnp.asarray(_sample_directions(settings.num_directions, settings.seed), wrenches.dtype)
    one = _hull_bound_one if bound_only else _hull_quality_one
    return _batched(lambda W, r, t: one(W, num_edges, dirs, settings, r, t), wrenches, levers, tables)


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
    w, levers = _wrenches_and_levers(positions, normals, center, mu, radius, num_edges)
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

