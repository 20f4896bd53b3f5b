"""The K = 3 facet enumeration (module docstring of :mod:`fsjax.quality`): per-contact
:class:`ContactTables`, the per-grasp reduced tables that turn each candidate pattern's 6 x 6
system into a 3 x 3 one, and the patterns' solves and facet tests.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from fsjax.quality.soa import _cross_l, _dot_l

# The enumeration's intermediates that may be materialised (an optimisation barrier each)
# rather than fused by XLA into their consumers: the shared per-axis factors of the E^3
# edge-edge-edge grid (on E^2 planes), those of the six E^2 gon-edge-vertex grids (where fusing
# recomputes only per-axis terms), and the 896 candidate values before their min.  Fused moves
# fewer bytes and does more flops; the values are the same up to rounding.
BARRIERS = ("edge_factors", "gon_factors", "values")


def _default_barriers() -> tuple:
    """The materialised intermediates on the default backend, read at trace time: none on the
    CPU, all of them elsewhere, the faster on each (experiments/results/design_notes.md)."""
    return () if jax.default_backend() == "cpu" else BARRIERS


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


def _solve_patterns_factored(nu, cols, vdirs, y0, barrier: bool = True):
    """Each broadcast pattern's coefficients t (C t = -nu by Cramer's rule) and |y|^2 of its
    polar vertex y = y0 + Σ t_a v_a, the factors shared along grid axes computed once.

    cols are 3 lists of 3 broadcastable arrays (the constraint columns), vdirs 3 lists of 6
    (the y-directions); nu (3,) and y0 (6,) are per-grasp scalars.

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


def _pattern_values_valid(nu, cols, vdirs, y0, kinds, num_edges, barrier: bool = True):
    """±1/|y| of the broadcast patterns that are facets, from their solved coefficients alone.

    ``kinds`` names each free direction: "edge" (d_j, coefficient t) or the vertex pair
    "v1"/"v2" (coefficients s1, s2).  In cone coordinates the pattern's hyperplane supports
    contact k's E-gon (max_j g_j . b_k = 1) iff t < 0 for an edge and |s1| <= s2 tan(π/E)
    for a vertex, and has it on its far side (min_j g_j . b_k = 1) iff t > 0, resp.
    |s1| <= -s2 tan(π/E); a whole E-gon is always on the hyperplane.  A pattern supporting
    every contact is a facet with offset 1/|y| (an upper bound of Q when the origin is
    inside, the exact Q at the least one); one with every contact on its far side separates
    the origin from W, so Q <= -1/|y|.  No h evaluation: about half the flops of evaluating
    h(y/|y|) for every pattern, exact in exact arithmetic, and float32 only misjudges patterns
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
    :func:`_pattern_grids` lays the candidates out in this order.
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


def _pattern_grids(reduced, num_edges: int):
    """The candidate patterns of :func:`_pattern_wrenches`, in its order, on broadcast grids.

    ``reduced`` is :func:`_reduced_tables`' result.  Yields, per grid, (cols, vdirs, kinds):
    the constraint columns and y-directions of the pattern's three free directions (3 lists
    of 3 and of 6 arrays that broadcast to the grid) and the directions' kinds.  First the
    E^3 edge-edge-edge grid (j0, j1, j2), then for each ordered (k2, k3) the E^2 grid of the
    gon at k, edge j at k2 (axis 0) and vertex i at k3 (axis 1).
    """
    E = num_edges
    _, _, _, ((cd, vd), (c1, v1), (c2, v2)) = reduced

    def comps(x, k, shape):  # (3, E, n) table -> list of n arrays of a broadcast shape
        return [x[k, :, i].reshape(shape) for i in range(x.shape[-1])]

    shapes = ((E, 1, 1), (1, E, 1), (1, 1, E))
    cols = tuple(comps(cd, k, shapes[k]) for k in range(3))
    vdirs = tuple(comps(vd, k, shapes[k]) for k in range(3))
    yield cols, vdirs, ("edge", "edge", "edge")
    for k2 in range(3):
        for k3 in range(3):
            if k2 == k3:
                continue
            cols = (comps(cd, k2, (E, 1)), comps(c1, k3, (1, E)), comps(c2, k3, (1, E)))
            vdirs = (comps(vd, k2, (E, 1)), comps(v1, k3, (1, E)), comps(v2, k3, (1, E)))
            yield cols, vdirs, ("edge", "v1", "v2")


def _enumerated_quality(W: jax.Array, num_edges: int, tables: ContactTables | None = None,
                        barriers: tuple | None = None):
    """The least ±1/|y| over the candidate patterns of a K = 3 hull that are facets or
    separate the origin from W, by 3 x 3 solves.

    The candidates are those of :func:`_pattern_wrenches` (E^3 edge-edge-edge patterns and
    6 E^2 gon-edge-vertex ones); :func:`_reduced_tables` turns each pattern's 6 x 6 system
    W_S y = 1 into a 3 x 3 one on per-grasp tables, so a candidate costs about 150 flops
    instead of about 800, and :func:`_pattern_values_valid` scores it.  Exact for a
    full-dimensional K = 3 hull with the origin inside; a negative value is minus the
    distance of a separating facet's plane (Q <= it); +inf where no pattern qualifies.
    ``barriers`` names the intermediates materialised (:data:`BARRIERS`; None: those of the
    default backend, :func:`_default_barriers`).

    Returns:
        (the least value, the index of its pattern in :func:`_pattern_wrenches`).
    """
    E = num_edges
    barriers = _default_barriers() if barriers is None else barriers
    reduced = _reduced_tables(W, E, tables)
    _, nu, y0, _ = reduced
    parts = []
    for cols, vdirs, kinds in _pattern_grids(reduced, E):
        barrier = ("edge_factors" if kinds[1] == "edge" else "gon_factors") in barriers
        parts.append(_pattern_values_valid(nu, cols, vdirs, y0, kinds, E, barrier).reshape(-1))
    vals = jnp.concatenate(parts)
    vals = jax.lax.optimization_barrier(vals) if "values" in barriers else vals
    return jnp.min(vals), jnp.argmin(vals).astype(jnp.int32)
