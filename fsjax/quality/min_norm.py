"""Q's outside part (module docstring of :mod:`fsjax.quality`): the min-norm point of the
wrench hull by Wolfe's algorithm in fixed slots, as a structure of arrays, and its gated form
that solves it under vmap only for the grasps that need it.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from fsjax._gate import gated
from fsjax.quality.soa import _dot_l, _first_true_l
from fsjax.quality.wrenches import _unit

# Wolfe cycles of the min-norm part when it starts from the enumeration's farthest separating
# facet, and from the shortest wrench: the fewest after which 2 x 3,000 random sphere and bunny
# grasps outside force closure all match the exact distance (16 and 24; 12 and 16 leave errors).
MIN_NORM_STEPS_WARM = 16
MIN_NORM_STEPS_COLD = 24

# Slots of Wolfe's corral: up to 7 affinely independent points in R^6.
_SLOTS = 7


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


def _wolfe_start(W: jax.Array, start=None):
    """The first carry (idx, lam, P, x, Qc, major, done) of :func:`_wolfe_cycle` on W (N, 6):
    the shortest wrench, or the facet of the 6 wrenches ``rows`` where ``start = (rows, use)``
    has ``use``."""
    m = _SLOTS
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
    return (idx, lam, P, x, Qc, major, jnp.asarray(False))


def _wolfe_cycle(W: jax.Array):
    """One Wolfe cycle on W (N, 6) as a ``fori_loop`` body, (i, carry) -> carry: a major cycle
    after an accepted corral, else a minor one; frozen once done (:func:`_min_norm_direction`)."""
    m = _SLOTS
    scale = jnp.max(jnp.sum(W * W, axis=1))
    tol = 1e-6 * jnp.max(jnp.abs(W))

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

    return body


def _wolfe_direction(x, Qc) -> jax.Array:
    """u = -x/|x| projected orthogonal to the corral's frame Qc (7 lists of 6), normalised."""
    u = _unit(-jnp.stack(x))
    Qm = jnp.stack([jnp.stack(q) for q in Qc])
    return _unit(u - (Qm @ u) @ Qm)


def _min_norm_direction(W: jax.Array, steps: int, start=None) -> jax.Array:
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
    body = _wolfe_cycle(W)
    _, _, _, x, Qc, _, _ = jax.lax.fori_loop(0, steps, body, _wolfe_start(W, start))
    return _wolfe_direction(x, Qc)


def _min_norm_value(W, rows, use, steps):
    """h(u) of the min-norm direction u of W (N, 6), warm-started from the facet ``rows``."""
    u = _min_norm_direction(W, steps, (rows, use))
    return jnp.max(jnp.sum(W * u, axis=1))


@functools.lru_cache(maxsize=None)
def _gated_min_norm(steps: int, chunk: int | None = None, chunks: int = 4):
    """h(u) of the min-norm direction of W where ``need``, +inf elsewhere (one grasp):
    ``f(W, rows, use, need)``, whose batching rule solves only the grasps that need it
    (:func:`fsjax._gate.gated`; ``chunk``, ``chunks`` its chunking)."""
    g = gated(lambda consts, xs: _min_norm_value(*xs, steps), jnp.inf, chunk, chunks)
    return lambda W, rows, use, need: g((), (W, rows, use), need)
