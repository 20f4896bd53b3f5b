"""The exact reference of Q (numpy / scipy, float64): qhull's facets inside, Wolfe's min-norm
point outside, lower-dimensional hulls treated explicitly; and the load bearing of a grasp.

Where qhull's least offset is tiny the min-norm point decides, so that a grasp with the origin
on the hull's boundary gets Q <= 0, not a rounding-level positive.  Such grasps are common: two
contacts that can squeeze (the origin is in their hull) and a third whose cone lies on one side
of the plane through the contacts resist no torque about the pair's axis in one sense: Q = 0
exactly.
"""

from __future__ import annotations

import math

import numpy as np

from fsjax.quality.wrenches import _validate, cone_wrenches_np

# The exact reference's tolerances, relative to the wrench scale max |w_ij|: float64 rounding of a
# facet offset or a min-norm gap (about 1e3 eps, so that it is never mistaken for a margin), and
# the least offset below which qhull's verdict is checked by the min-norm point (far above the
# rounding of qhull's offsets, far below any Q a verdict turns on; the check is one Wolfe solve).
_EXACT_ZERO = 1e-12
_EXACT_CHECK = 1e-8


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
