"""Grasp quality Q_μ (fsjax.quality): the batched JAX kernel against the exact numpy/scipy one.

The exact reference is itself checked against closed forms (cross-polytopes), a brute-force
facet enumeration over all 6-subsets, and the sampled upper bound h(u) >= Q; the baselines of
experiments/quality_variants.py against the kernel and the reference.
"""

from __future__ import annotations

import itertools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from grasp_samples import sphere_grasps  # experiments/grasp_samples.py
from quality_variants import MIN_NORM_LOOPS, l1_quality_variant, warm_starts  # experiments/quality_variants.py

from fsjax import quality as Q
from fsjax.quality.enumeration import _enumerated_quality
from fsjax.quality.exact import _min_norm_point_np
from fsjax.quality.min_norm import _gated_min_norm, _min_norm_value
from fsjax.quality.wrenches import _tangent_frame_np

# Tolerances, set once for the file.
ATOL_EXACT = 1e-9  # float64 reference vs closed forms / brute force
ATOL = 2e-5  # float32 kernel vs the reference (measured worst ~1e-6)
RTOL = 1e-3  # relative, where Q > 0.01 (the issue asks 2%)
VERDICT_MARGIN = 1e-4  # verdicts must agree where |Q| exceeds this
SIGN_ATOL = 1e-10  # the exact reference vs an independent min-norm solve, near the boundary


@pytest.fixture(scope="module")
def bunny_units():
    from fsjax.fingertip import fingertip_space
    from fsjax.pointcloud import load_object

    cloud = load_object("bunny", num_points=20_000)
    space = fingertip_space(cloud, "r1")
    return space.positions, -space.normals, np.asarray(cloud.centroid), float(cloud.radius)


def brute_force_quality(W):
    """Q from every hyperplane through 6 of the points (tiny N only), float64."""
    best_in = np.inf
    inside = True
    for S in itertools.combinations(range(W.shape[0]), 6):
        P = W[list(S)]
        try:
            y = np.linalg.solve(P, np.ones(6))  # hyperplane <y, w> = 1 (misses the origin)
        except np.linalg.LinAlgError:
            continue
        v = W @ y
        if np.all(v <= 1 + 1e-9):
            best_in = min(best_in, 1.0 / np.linalg.norm(y))
        elif np.all(v >= 1 - 1e-9):
            inside = False  # a facet with the origin on its outer side
    return best_in if inside else None


def cross_polytope(dim=6):
    return np.concatenate([np.eye(6)[:dim], -np.eye(6)[:dim]])


def nnls_distance(W):
    """dist(0, conv W) by NNLS on the homogenised points (w_i, 1): independent of Wolfe.

    min_{λ >= 0} |Σ λ_i (w_i, 1) - (0, 1)| projects (0, 1) onto the cone of the (w_i, 1); on
    the ray t (x, 1), x in conv W, the least residual is |x|^2 / (1 + |x|^2), increasing in
    |x|, so the projection's ray meets the plane of the 1s at the min-norm point.
    """
    from scipy.optimize import nnls

    A = np.vstack([W.T, np.ones(W.shape[0])])
    lam = nnls(A, np.eye(W.shape[1] + 1)[-1], maxiter=100 * W.shape[0])[0]
    return float(np.linalg.norm(lam @ W / lam.sum()))


def unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def cone_polygon(n, num_edges=8, half_step=False):
    """The E-gon's vertex (or, with half_step, edge-normal) directions at normal n (E, 3)."""
    t1, t2 = _tangent_frame_np(n)
    a = 2 * np.pi * (np.arange(num_edges) + (0.5 if half_step else 0.0)) / num_edges
    return np.cos(a)[:, None] * t1 + np.sin(a)[:, None] * t2


def mu_touching_plane(n, g, num_edges=8):
    """The μ at which the E-gon cone at n first reaches the plane <g, f> = 0 (<g, n> > 0)."""
    return float(n @ g / np.max(-cone_polygon(n, num_edges) @ g))


def mu_holding_direction(n, d, num_edges=8):
    """The least μ at which the E-gon cone at n holds the direction d (<d, n> > 0)."""
    v = d / (d @ n) - n  # d's tangential part at unit normal part
    return float(np.max(cone_polygon(n, num_edges, half_step=True) @ v) / math.cos(math.pi / num_edges))


def pinch_and_press_grasp(rng, delta, kappa=None):
    """Three contacts with Q = 0 (kappa None) or just below (1 > kappa > 0), in general position.

    Contacts 0 and 1 are opposed across an axis of length 2; contact 2 lies delta beside
    contact 0 with its normal tilted away from the plane through the axis and itself, so its
    cone (at 0.8 of the μ that reaches that plane) resists torque about the axis in one
    sense only: the pair squeezes (the origin is in the hull) but the torque about its axis
    is one-signed, Q = 0 exactly, the hull ``delta`` thin in that torque.  With kappa the
    normal at contact 1 is tilted 0.2 off the axis and μ is (1 - kappa) times the least that
    lets the pair squeeze: the origin is then outside, at a distance of order kappa / 10.
    """
    a = unit(rng.standard_normal(3))
    s = unit(np.cross(a, rng.standard_normal(3)))
    g = np.cross(a, s)  # the normal of the plane through the axis and contact 2
    o = 0.3 * rng.standard_normal(3)
    n2 = unit(a + 0.4 * g)
    mu = 0.8 * mu_touching_plane(n2, g)
    n1 = -a
    if kappa is not None:
        n1 = unit(-a + 0.2 * unit(np.cross(a, rng.standard_normal(3))))
        mu_pair = mu_holding_direction(n1, -a)
        assert mu_pair < mu
        mu = (1 - kappa) * mu_pair
    return np.stack([o, o + 2 * a, o + delta * s]), np.stack([a, n1, n2]), mu


def box_pinch_and_press(rng):
    """A box [-1, 1] x [-0.5, 0.5] x [-0.25, 0.25] pinched across x, pressed on top beside a finger.

    The top finger is off the pinch axis by more than μ times its height above it, so the box
    can still roll about the axis one way: Q = 0.  Randomly rotated and moved.
    """
    p = np.array([[-1.0, 0.2, 0.0], [1.0, 0.2, 0.0], [-0.8, -0.2, 0.25]])
    n = np.array([[1.0, 0, 0], [-1.0, 0, 0], [0, 0, -1.0]])
    R = np.linalg.qr(rng.standard_normal((3, 3)))[0]
    t = rng.standard_normal(3)
    return p @ R.T + t, n @ R.T, t  # the box's centre moves to t


# ---------------------------------------------------------------------------------------
# The exact reference
# ---------------------------------------------------------------------------------------


def test_exact_closed_forms():
    W = cross_polytope()
    assert Q.hull_quality_exact(W) == pytest.approx(1 / math.sqrt(6), abs=ATOL_EXACT)
    e0 = np.eye(6)[0]
    # shifted, origin still inside: nearest facet s.x = 1 + 0.5 s_0 with s_0 = -1
    assert Q.hull_quality_exact(W + 0.5 * e0) == pytest.approx(0.5 / math.sqrt(6), abs=ATOL_EXACT)
    # shifted, origin outside: nearest point e_0 of the L1 ball about 2 e_0
    assert Q.hull_quality_exact(W + 2.0 * e0) == pytest.approx(-1.0, abs=ATOL_EXACT)
    # lower-dimensional hulls (no interior): Q = -dist, 0 when the origin is in the flat
    W5 = cross_polytope(5)
    assert Q.hull_quality_exact(W5) == pytest.approx(0.0, abs=ATOL_EXACT)
    assert Q.hull_quality_exact(W5 + 2.0 * e0) == pytest.approx(-1.0, abs=ATOL_EXACT)
    assert Q.hull_quality_exact(W5 + 0.3 * np.eye(6)[5]) == pytest.approx(-0.3, abs=ATOL_EXACT)


def test_exact_matches_brute_force_and_bounds():
    rng = np.random.default_rng(0)
    U = rng.standard_normal((20000, 6))
    U /= np.linalg.norm(U, axis=1, keepdims=True)
    checked_inside = 0
    for shift in np.linspace(0.0, 1.0, 12):
        G = rng.standard_normal((12, 6))
        W = G - G.mean(axis=0) + shift * rng.standard_normal(6)  # centred: inside at shift 0
        q = Q.hull_quality_exact(W)
        bf = brute_force_quality(W)
        if bf is not None:
            checked_inside += 1
            assert q == pytest.approx(bf, abs=ATOL_EXACT)
        else:
            assert q <= 0
        # every direction bounds Q from above; near-optimal directions come close
        assert np.min(np.max(U @ W.T, axis=1)) >= q - ATOL_EXACT
    assert checked_inside >= 3


def test_exact_outside_is_min_norm_point():
    rng = np.random.default_rng(1)
    for _ in range(10):
        W = rng.standard_normal((24, 6)) + 3.0 * rng.standard_normal(6)
        x = _min_norm_point_np(W)
        # KKT: x in the hull's supporting hyperplane in direction -x
        assert np.min(W @ x) >= x @ x - 1e-9
        assert Q.hull_quality_exact(W) == pytest.approx(-np.linalg.norm(x), abs=ATOL_EXACT)


def test_min_norm_point_matches_nnls_on_near_flat_hulls():
    """Wolfe's point equals the NNLS distance where the hull is delta thin (1e-6 .. 0.05)."""
    rng = np.random.default_rng(30)
    for kappa in (None, 1e-5, 1e-3):
        for delta in (1e-6, 1e-5, 1e-3, 0.05):
            for _ in range(3):
                p, n, mu = pinch_and_press_grasp(rng, delta, kappa)
                W = Q.cone_wrenches_np(p, n, 0.3 * rng.standard_normal(3), mu, rng.uniform(0.5, 2.0))
                x = _min_norm_point_np(W)
                assert np.linalg.norm(x) == pytest.approx(nnls_distance(W), abs=SIGN_ATOL)


def assert_sign_agrees(qe, W):
    """The exact Q against the NNLS distance d: -d where the origin is outside, else >= 0."""
    d = nnls_distance(W)
    if d > SIGN_ATOL:
        assert qe == pytest.approx(-d, abs=SIGN_ATOL)
    else:
        assert qe >= -SIGN_ATOL
    return d


def test_exact_is_zero_not_positive_on_the_boundary():
    """Q = 0 grasps (a squeezing pair, a third finger on one side): the reference gives no Q > 0.

    qhull's least facet offset there is a rounding-level positive (1e-18 .. 1e-16), the
    issue's accepted grasps of zero quality; the float32 kernel's Q lies below the margin.
    """
    rng = np.random.default_rng(31)
    cases = [pinch_and_press_grasp(rng, delta) for delta in (1e-6, 1e-5, 1e-3, 0.05) for _ in range(4)]
    boxes = [box_pinch_and_press(rng) for _ in range(8)]
    cases += [(p, n, 0.5) for p, n, _ in boxes]
    centers = [0.3 * rng.standard_normal(3) for _ in range(16)] + [t for _, _, t in boxes]
    for (p, n, mu), c in zip(cases, centers):
        args = dict(center=c, mu=mu, radius=1.3)
        qe = float(Q.l1_quality_exact(p, n, **args))
        d = assert_sign_agrees(qe, Q.cone_wrenches_np(p, n, c, mu, 1.3))
        assert d <= SIGN_ATOL  # the construction: the origin is in the hull
        assert -SIGN_ATOL <= qe <= 0.0
        qa = float(Q.l1_quality(p, n, **args))
        assert abs(qa - qe) <= ATOL
        assert not Q.force_closed(qe) and not Q.force_closed(qa)


def test_exact_just_outside_is_minus_the_distance():
    """The origin 1e-7 .. 1e-3 outside (the pair cannot quite squeeze): Q = -dist, not rounded to 0."""
    rng = np.random.default_rng(32)
    for kappa in (1e-5, 1e-4, 1e-3):
        for delta in (1e-6, 1e-5, 1e-3, 0.05):
            p, n, mu = pinch_and_press_grasp(rng, delta, kappa)
            args = dict(center=0.3 * rng.standard_normal(3), mu=mu, radius=rng.uniform(0.5, 2.0))
            qe = float(Q.l1_quality_exact(p, n, **args))
            d = assert_sign_agrees(qe, Q.cone_wrenches_np(p, n, **args))
            assert 1e-7 < d < 1e-3  # the construction: just outside
            qa = float(Q.l1_quality(p, n, **args))
            assert abs(qa - qe) <= ATOL
            assert not Q.force_closed(qe) and not Q.force_closed(qa)


def test_exact_sign_agrees_with_nnls_on_bunny_grasps(bunny_units):
    """Random bunny triples: some have Q = 0 exactly (the boundary grasps arise by themselves)."""
    pos, nrm, c, rho = bunny_units
    rng = np.random.default_rng(33)
    units = rng.choice(len(pos), size=(200, 3))
    p, n = pos[units], nrm[units]
    args = dict(center=c, mu=0.8, radius=rho)
    qe = Q.l1_quality_exact(p, n, **args)
    W = Q.cone_wrenches_np(p, n, c, 0.8, rho)
    d = np.array([assert_sign_agrees(q, w) for q, w in zip(qe, W)])
    boundary = (d <= SIGN_ATOL) & (qe <= 0)
    assert boundary.sum() >= 2 and (qe > 0).sum() >= 10
    assert np.all((qe <= 0) | (qe > 1e-9))  # no rounding-level positives
    qa = np.asarray(Q.l1_quality(p, n, **args))
    assert not np.any(Q.force_closed(qa[boundary]))


# ---------------------------------------------------------------------------------------
# The force-closure verdict
# ---------------------------------------------------------------------------------------


def test_force_closed_margin():
    rng = np.random.default_rng(34)
    p, n = sphere_grasps(rng, 256)  # the kernel's batch of 256 (compiled above): its first 128 were the test's
    args = dict(center=np.zeros(3), mu=0.5, radius=1.0)
    qe = Q.l1_quality_exact(p, n, **args)
    qa = Q.l1_quality(p, n, **args)
    clear = qe > 0.01
    assert clear.sum() > 20
    np.testing.assert_array_equal(Q.force_closed(qe)[clear], True)
    np.testing.assert_array_equal(np.asarray(Q.force_closed(qa))[clear], True)
    np.testing.assert_array_equal(Q.force_closed(qe), qe > Q.FORCE_CLOSURE_MARGIN)
    jitted = np.asarray(jax.jit(Q.force_closed)(qa))
    np.testing.assert_array_equal(jitted, np.asarray(qa) > Q.FORCE_CLOSURE_MARGIN)
    # force closed by a hair: a third finger beside the first on the same face twists the
    # box about the pinch axis both ways, but only with a lever of 1e-4
    p = np.array([[-1.0, 0.2, 0.0], [1.0, 0.2, 0.0], [-1.0, 0.2 + 1e-4, 0.0]])
    n = np.array([[1.0, 0, 0], [-1.0, 0, 0], [1.0, 0, 0]])
    q_hair = float(Q.l1_quality_exact(p, n, **args))
    assert 0.0 < q_hair < Q.FORCE_CLOSURE_MARGIN / 10
    assert not Q.force_closed(q_hair) and Q.force_closed(q_hair, margin=0.0)
    assert not Q.force_closed(float(Q.l1_quality(p, n, **args)))
    np.testing.assert_array_equal(Q.force_closed(np.array([np.nan, -1.0, 0.0, 1.0])),
                                  [False, False, False, True])
    nan = Q.force_closed(jnp.float32(jnp.nan))
    assert nan.dtype == jnp.bool_ and not nan


# ---------------------------------------------------------------------------------------
# Wrenches
# ---------------------------------------------------------------------------------------


def test_wrenches_match_numpy_twin_and_definition():
    rng = np.random.default_rng(2)
    p, n = sphere_grasps(rng, 5, 4)
    c = np.array([0.1, -0.2, 0.05])
    w = np.asarray(Q.cone_wrenches(jnp.asarray(p, jnp.float32), jnp.asarray(n, jnp.float32),
                                   c, 0.4, 1.7, 6))
    w64 = Q.cone_wrenches_np(p, n, c, 0.4, 1.7, 6)
    assert w.shape == (5, 24, 6)
    np.testing.assert_allclose(w, w64, atol=1e-6)
    f = w64[..., :3].reshape(5, 4, 6, 3)
    # unit normal component, tangential part of length μ, torque (p - c) x f / ρ
    np.testing.assert_allclose(np.einsum("bkej,bkj->bke", f, n), 1.0, atol=1e-12)
    tang = f - n[:, :, None, :]
    np.testing.assert_allclose(np.linalg.norm(tang, axis=-1), 0.4, atol=1e-12)
    tau = np.cross((p - c)[:, :, None, :], f) / 1.7
    np.testing.assert_allclose(w64[..., 3:].reshape(5, 4, 6, 3), tau, atol=1e-12)
    t1, t2 = Q.tangent_frame(jnp.asarray(n))
    frame = np.stack([np.asarray(t1), np.asarray(t2), n], axis=-1)
    np.testing.assert_allclose(np.einsum("...ji,...jk->...ik", frame, frame),
                               np.broadcast_to(np.eye(3), frame.shape), atol=1e-6)


# ---------------------------------------------------------------------------------------
# The batched kernel against the reference
# ---------------------------------------------------------------------------------------


def assert_close_to_exact(qa, qe, atol=ATOL):
    qa = np.asarray(qa, np.float64)
    decided = np.abs(qe) > VERDICT_MARGIN
    assert np.all((qa > 0)[decided] == (qe > 0)[decided]), "force-closure verdict differs"
    big = qe > 0.01
    assert np.all(np.abs(qa - qe)[big] <= RTOL * qe[big])
    np.testing.assert_allclose(qa, qe, atol=atol)


def test_sphere_grasps_match_exact():
    rng = np.random.default_rng(3)
    p, n = sphere_grasps(rng, 256)
    args = dict(center=np.zeros(3), mu=0.5, radius=1.0)
    qe = Q.l1_quality_exact(p, n, **args)
    assert 0.2 < np.mean(qe > 0) < 0.8  # both verdicts are exercised
    qa = Q.l1_quality(p, n, **args)
    assert qa.dtype == jnp.float32 and qa.shape == (256,)
    assert_close_to_exact(qa, qe)
    # an upper bound up to float32 rounding
    assert np.all(np.asarray(qa) >= qe - 1e-6)


def test_bunny_grasps_match_exact(bunny_units):
    pos, nrm, c, rho = bunny_units
    rng = np.random.default_rng(4)
    units = rng.choice(len(pos), size=(256, 3))
    p, n = pos[units], nrm[units]
    args = dict(center=c, mu=0.8, radius=rho)
    qe = Q.l1_quality_exact(p, n, **args)
    assert np.mean(qe > 0) > 0.05
    assert_close_to_exact(Q.l1_quality(p, n, **args), qe)


# E = 4 (the pyramid some experiments run), the E of test_reduced_enumeration_equals_direct_6x6 and
# its batch of 200 (padded to 256): one compile serves both; the default 8 is checked throughout
@pytest.mark.parametrize("num_edges", [4])
def test_other_edge_counts_match_exact(num_edges):
    rng = np.random.default_rng(5)
    p, n = sphere_grasps(rng, 200)
    args = dict(center=np.zeros(3), mu=0.6, radius=1.0, num_edges=num_edges)
    assert_close_to_exact(Q.l1_quality(p, n, **args), Q.l1_quality_exact(p, n, **args))


def test_contact_tables_path_equals_direct(bunny_units):
    """Q from per-contact precomputed tables (the search's path) equals Q from the contacts."""
    pos, nrm, c, rho = bunny_units
    rng = np.random.default_rng(21)
    for K in (3, 4):
        units = rng.choice(len(pos), size=(256, K))
        args = dict(center=jnp.asarray(c, jnp.float32), mu=0.5, radius=rho)
        tables = Q.contact_tables_of(pos, nrm, **args)  # once per contact
        gathered = jax.tree_util.tree_map(lambda a: a[units], tables)  # (256, K, ...)
        q_tab = np.asarray(jax.jit(Q.quality_from_tables)(gathered))
        q_dir = np.asarray(Q.l1_quality(pos[units], nrm[units], **args))
        assert q_tab.shape == (256,) and np.isfinite(q_tab).all()
        q_ex = Q.l1_quality_exact(pos[units], nrm[units], **args)
        if K == 3:  # the exact enumeration: equal up to rounding, and to the reference
            np.testing.assert_allclose(q_tab, q_dir, atol=2e-6, rtol=1e-5)
            assert_close_to_exact(q_tab, q_ex)
            # split in two (the search's bound gate): the bound is >= Q, equal where decided;
            # finished everywhere it is Q, finished nowhere it stays the bound
            b = jax.jit(Q.quality_bound_from_tables)(gathered)
            bound, undecided = np.asarray(b.bound), np.asarray(b.undecided)
            assert 0.2 < undecided.mean() < 1.0
            assert np.all(bound >= q_tab) and np.all(bound[~undecided] == q_tab[~undecided])
            finish = jax.jit(Q.quality_finish)
            every, none = jnp.ones(256, bool), jnp.zeros(256, bool)  # the shape of `some` below: one compile
            np.testing.assert_allclose(np.asarray(finish(b, every)), q_tab, atol=1e-7, rtol=0)
            np.testing.assert_array_equal(np.asarray(finish(b, none)), bound)
            some = np.arange(256) % 3 == 0
            got = np.asarray(finish(b, jnp.asarray(some)))
            np.testing.assert_allclose(got[some], q_tab[some], atol=1e-7, rtol=0)
            np.testing.assert_array_equal(got[~some], bound[~some])
        else:  # the vertex walk (not exact): rounding may end a walk elsewhere, rarely
            assert np.mean(np.abs(q_tab - q_dir) <= 2e-6) > 0.97
            assert np.all(q_tab >= q_ex - 1e-6)  # an upper bound either way


@pytest.fixture(scope="module")
def sphere_min_norm():
    """1200 sphere grasps' wrenches W, the kernel's own warm starts of the min-norm part (the
    farthest separating facet, where there is one), which grasps need that part, and its
    ungated value h(u*) there (+inf elsewhere): one compile serves the two tests below."""
    rng = np.random.default_rng(22)
    p, n = sphere_grasps(rng, 1200)  # chunks of 300: the grasps that need it fill 2 to 4 of them
    steps = Q.MIN_NORM_STEPS_WARM

    @jax.jit
    def prepare(p, n):
        W = Q.cone_wrenches(p, n, jnp.zeros(3), 0.5, 1.0, 8)
        rows, use = warm_starts(W)  # experiments/quality_variants.py: the library's own
        q_enum = jax.vmap(lambda w: _enumerated_quality(w, 8))(W)[0]  # (the same enumeration, once under jit)
        need = ~((q_enum > 0) & jnp.isfinite(q_enum))
        want = jax.vmap(lambda w, r, u: _min_norm_value(w, r, u, steps))(W, rows, use)
        return W, rows, use, need, jnp.where(need, want, jnp.inf)

    return prepare(jnp.asarray(p, jnp.float32), jnp.asarray(n, jnp.float32))


def test_gated_min_norm_equals_ungated(sphere_min_norm):
    """The min-norm part solved only where needed, in compacted chunks, under nested vmaps."""
    W, rows, use, need, want = sphere_min_norm
    assert 0.3 < float(jnp.mean(need)) < 0.8
    want = np.asarray(want)
    gated = _gated_min_norm(Q.MIN_NORM_STEPS_WARM)
    got = np.asarray(jax.jit(jax.vmap(gated))(W, rows, use, need))
    # the same per-grasp solve; only XLA's rounding may differ with the batch's shape
    np.testing.assert_array_equal(np.isinf(got), ~np.asarray(need))
    np.testing.assert_allclose(got, want, atol=1e-6, rtol=0)
    nested = jax.jit(jax.vmap(jax.vmap(gated)))  # e.g. chains x candidates
    shape = (40, 30)
    got2 = np.asarray(nested(W.reshape(shape + W.shape[1:]), rows.reshape(shape + (6,)), use.reshape(shape),
                             need.reshape(shape)))
    np.testing.assert_allclose(got2.reshape(-1), want, atol=1e-6, rtol=0)


def test_two_contacts_never_force_close():
    rng = np.random.default_rng(6)
    p, n = sphere_grasps(rng, 40, 2)
    args = dict(center=np.zeros(3), mu=1.0, radius=1.0)
    qe = Q.l1_quality_exact(p, n, **args)
    assert np.all(qe <= 1e-12)
    assert_close_to_exact(Q.l1_quality(p, n, **args), qe)


def test_four_contacts_walk_against_exact():
    rng = np.random.default_rng(7)
    p, n = sphere_grasps(rng, 256, 4)  # K = 4 at the batch of test_contact_tables_path_equals_direct (one compile)
    args = dict(center=np.zeros(3), mu=0.5, radius=1.0)
    qe = Q.l1_quality_exact(p, n, **args)
    qa = np.asarray(Q.l1_quality(p, n, **args), np.float64)
    assert np.mean(qe > 0) > 0.5
    decided = np.abs(qe) > VERDICT_MARGIN
    assert np.all((qa > 0)[decided] == (qe > 0)[decided])
    assert np.all(qa >= qe - 1e-6)
    big = qe > 0.01
    assert np.median(np.abs(qa - qe)[big] / qe[big]) < 1e-4


def test_frictionless_and_coincident_contacts_are_degenerate():
    rng = np.random.default_rng(8)
    p, n = sphere_grasps(rng, 20)
    args = dict(center=np.zeros(3), radius=1.0)
    qe = Q.l1_quality_exact(p, n, mu=0.0, **args)  # 3 wrenches: no interior in R^6
    assert np.all(qe <= 0)
    assert_close_to_exact(Q.l1_quality(p, n, mu=0.0, **args), qe)
    p2, n2 = p.copy(), n.copy()
    p2[:, 2], n2[:, 2] = p2[:, 1], n2[:, 1]  # two fingers on one spot
    qe2 = Q.l1_quality_exact(p2, n2, mu=0.5, **args)
    assert np.all(qe2 <= 1e-12)
    assert_close_to_exact(Q.l1_quality(p2, n2, mu=0.5, **args), qe2)


# ---------------------------------------------------------------------------------------
# Batching, jit, invariances
# ---------------------------------------------------------------------------------------


def test_batch_axes_vmap_and_jit_agree():
    rng = np.random.default_rng(10)
    p, n = sphere_grasps(rng, 6)
    args = dict(center=np.zeros(3), mu=0.5, radius=1.0)
    flat = np.asarray(Q.l1_quality(p, n, **args))
    batched = np.asarray(Q.l1_quality(p.reshape(2, 3, 3, 3), n.reshape(2, 3, 3, 3), **args))
    assert batched.shape == (2, 3)
    np.testing.assert_allclose(batched.reshape(-1), flat, atol=1e-6)
    single = np.array([float(Q.l1_quality(p[i], n[i], **args)) for i in range(6)])
    np.testing.assert_allclose(single, flat, atol=1e-6)

    @jax.jit
    def inside(pp, nn, mu):  # the search's use: traced μ, no host checks
        return jax.vmap(
            lambda a, b: Q.l1_quality_unchecked(a, b, center=jnp.zeros(3), mu=mu, radius=1.0)
        )(pp, nn)

    np.testing.assert_allclose(np.asarray(inside(p, n, 0.5)), flat, atol=1e-6)
    with pytest.raises(ValueError, match="tracer"):
        jax.jit(lambda a: Q.l1_quality(a, n, **args))(p)


def test_invariant_to_finger_order_and_normal_scale():
    rng = np.random.default_rng(11)
    p, n = sphere_grasps(rng, 50)
    args = dict(center=np.zeros(3), mu=0.5, radius=1.0)
    q = np.asarray(Q.l1_quality(p, n, **args))
    perm = [2, 0, 1]
    np.testing.assert_allclose(np.asarray(Q.l1_quality(p[:, perm], n[:, perm], **args)), q, atol=1e-5)
    np.testing.assert_allclose(np.asarray(Q.l1_quality(p, 3.0 * n, **args)), q, atol=1e-5)


def test_bad_input_raises():
    rng = np.random.default_rng(12)
    p, n = sphere_grasps(rng, 2)
    ok = dict(center=np.zeros(3), mu=0.5, radius=1.0)
    for fn in (Q.l1_quality, Q.l1_quality_exact):
        bad_n = n.copy()
        bad_n[0, 1] = 0.0
        with pytest.raises(ValueError, match="zero length"):
            fn(p, bad_n, **ok)
        bad_n[0, 1] = np.nan
        with pytest.raises(ValueError, match="normals contain NaN"):
            fn(p, bad_n, **ok)
        with pytest.raises(ValueError, match="mu"):
            fn(p, n, **{**ok, "mu": -0.1})
        with pytest.raises(ValueError, match="radius"):
            fn(p, n, **{**ok, "radius": 0.0})
        with pytest.raises(ValueError, match="K >= 2"):
            fn(p[:, :1], n[:, :1], **ok)
        with pytest.raises(ValueError, match="does not match"):
            fn(p, n[:, :2], **ok)
        with pytest.raises(ValueError, match="center"):
            fn(p, n, **{**ok, "center": np.zeros(2)})
        with pytest.raises(ValueError, match="num_edges"):
            fn(p, n, **ok, num_edges=2)
    with pytest.raises(ValueError, match="starts"):
        Q.QualitySettings(num_starts=0)


# ---------------------------------------------------------------------------------------
# The baselines of experiments/quality_variants.py
# ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("num_edges", [4])  # test_other_edge_counts_match_exact's; 8 (the default) throughout
def test_reduced_enumeration_equals_direct_6x6(num_edges, bunny_units):
    """The library's 3 x 3 reduced facet solves give the direct 6 x 6 enumeration's Q.

    Where force closed the enumerations alone agree (facets only, the 6 x 6 reference); with
    the min-norm part (warm-started in the library, cold in the baselines) they agree
    everywhere, and so does the reduced enumeration with every pattern bounded by h.
    """
    rng = np.random.default_rng(12)
    p, n = sphere_grasps(rng, 200)
    pos, nrm, c, rho = bunny_units
    units = rng.choice(len(pos), size=(200, 3))
    variant = jax.jit(l1_quality_variant, static_argnames=("variant", "num_edges"))
    for pp, nn, args in ((p, n, dict(center=np.zeros(3), mu=0.5, radius=1.0)),
                         (pos[units], nrm[units], dict(center=c, mu=0.5, radius=rho))):
        def q(steps=None):
            return np.asarray(Q.l1_quality(pp, nn, **args, num_edges=num_edges,
                                           settings=Q.QualitySettings(min_norm_steps=steps)))
        f32 = dict(center=jnp.asarray(args["center"], jnp.float32), mu=args["mu"], radius=args["radius"])
        ref = np.asarray(variant("enumerate6", pp, nn, **f32, num_edges=num_edges))
        inside = ref > 1e-4
        assert inside.sum() > 10
        # the default K = 3 path; the search's bound-and-finish split of it is checked in
        # test_contact_tables_path_equals_direct
        np.testing.assert_allclose(q(), ref, atol=2e-6, rtol=1e-4)
        np.testing.assert_allclose(q(0)[inside], ref[inside], rtol=1e-4)
        np.testing.assert_allclose(np.asarray(variant("enumerate_bound", pp, nn, **f32, num_edges=num_edges)), ref,
                                   atol=2e-6, rtol=1e-4)


def test_sampling_and_walk_baselines_are_upper_bounds():
    """K = 3 by direction sampling (loose: why the enumeration exists) and by the vertex walk."""
    rng = np.random.default_rng(9)
    p, n = sphere_grasps(rng, 100)
    args = dict(center=np.zeros(3), mu=0.5, radius=1.0)
    qe = Q.l1_quality_exact(p, n, **args)
    variant = jax.jit(l1_quality_variant, static_argnames="variant")
    qs = np.asarray(variant("sample", p, n, **args))
    assert np.all(qs >= qe - 1e-6)
    assert np.median(qs - qe) > 0.05
    qw = np.asarray(variant("walk", p, n, **args))
    assert np.all(qw >= qe - 1e-6)
    assert np.median(np.abs(qw - qe)[qe > 0.01] / qe[qe > 0.01]) < 1e-4


def test_min_norm_loop_layouts_agree(sphere_min_norm):
    """The packed Wolfe loop gives the library's h(u) of the min-norm direction u where the
    origin is outside the hull (inside, u is rounding noise); the unrolled one, whose compile
    alone takes half a minute, is the benchmarks' concern."""
    W, rows, use = (a[:64] for a in sphere_min_norm[:3])
    assert 0.2 < float(jnp.mean(use)) < 0.8
    for loop, steps in (("packed", Q.MIN_NORM_STEPS_WARM),):
        def h(name):
            return np.asarray(jax.jit(jax.vmap(lambda w, r, u: jnp.max(w @ MIN_NORM_LOOPS[name](w, steps, (r, u)))))(
                W, rows, use))
        want = h("scalars")
        outside = want < -1e-4
        assert outside.mean() > 0.2
        np.testing.assert_allclose(h(loop)[outside], want[outside], atol=1e-6, rtol=0)


# ---------------------------------------------------------------------------------------
# Load bearing: the largest force through the centre resisted in every direction
# ---------------------------------------------------------------------------------------


def lp_force_capacity(W, d):
    """max t with t (d, 0) in conv(W ∪ {0}) scaled to unit total weight: an LP, float64."""
    from scipy.optimize import linprog

    m = W.shape[0]
    target = np.r_[d, 0.0, 0.0, 0.0]
    res = linprog(np.r_[np.zeros(m), -1.0], A_eq=np.c_[W.T, -target], b_eq=np.zeros(6),
                  A_ub=np.r_[np.ones(m), 0.0][None], b_ub=[1.0], bounds=[(0, None)] * (m + 1),
                  method="highs")
    assert res.status == 0
    return -res.fun


def test_force_resistance_closed_form_and_torque_scale():
    # the 6-D cross-polytope's slice by the force space is the 3-D one: inradius 1/sqrt(3)
    W = cross_polytope()
    assert Q.hull_force_resistance_exact(W) == pytest.approx(1 / math.sqrt(3), abs=ATOL_EXACT)
    # scaling the torque axes (the torque scale) leaves it unchanged
    assert Q.hull_force_resistance_exact(W * np.r_[1, 1, 1, 7, 0.2, 3]) == pytest.approx(1 / math.sqrt(3), abs=ATOL_EXACT)
    # not force closed: nothing is borne
    assert Q.hull_force_resistance_exact(W + 2.0 * np.eye(6)[0]) == 0.0
    assert Q.hull_force_resistance_exact(cross_polytope(5)) == 0.0


def test_force_resistance_is_the_least_lp_capacity_over_directions():
    """The exact value bounds every direction's LP capacity from below, and a local search
    over directions from the best of 200 lands on it."""
    from scipy.optimize import minimize

    rng = np.random.default_rng(3)
    p, n = sphere_grasps(rng, 12)
    centre = 0.1 * rng.standard_normal(3)
    r = Q.force_resistance_exact(p, n, center=centre, mu=0.5)
    closed = Q.l1_quality_exact(p, n, center=centre, mu=0.5, radius=1.0) > 0
    assert np.all(r[~closed] == 0) and closed.sum() >= 3
    D = rng.standard_normal((200, 3))
    D /= np.linalg.norm(D, axis=1, keepdims=True)
    for i in np.flatnonzero(closed)[:3]:
        W = Q.cone_wrenches_np(p[i], n[i], centre, 0.5, 1.0)
        cap = np.array([lp_force_capacity(W, d) for d in D])
        assert np.all(cap >= r[i] - 1e-9)

        def f(x):
            return lp_force_capacity(W, x / np.linalg.norm(x))

        best = minimize(f, D[np.argmin(cap)], method="Nelder-Mead", options=dict(xatol=1e-7, fatol=1e-10))
        assert best.fun == pytest.approx(r[i], rel=1e-4, abs=1e-7)


def test_force_resistance_of_a_ring_pinch():
    """Three contacts 120 degrees apart on a ring, pressing inwards: along the axis only
    friction holds, mu per unit normal force; in the ring's plane one contact pushes, the
    other two slide along their cones' edges."""
    mu = 0.4
    a = 2 * np.pi * np.arange(3) / 3
    p = np.stack([np.cos(a), np.sin(a), np.zeros(3)], -1)
    W = Q.cone_wrenches_np(p, -p, np.zeros(3), mu, 1.0, num_edges=64)
    along_axis = lp_force_capacity(W, np.array([0.0, 0.0, 1.0]))
    assert along_axis == pytest.approx(mu, rel=1e-3)
    r = Q.hull_force_resistance_exact(W)
    assert r <= along_axis + 1e-9
    D = np.array([[np.cos(t), np.sin(t), 0.0] for t in np.linspace(0, 2 * np.pi, 25)])
    assert r <= min(lp_force_capacity(W, d) for d in D) + 1e-9


def test_force_resistance_rejects_bad_input():
    p, n = sphere_grasps(np.random.default_rng(0), 2)
    with pytest.raises(ValueError, match="positions"):
        Q.force_resistance_exact(p[..., :2], n[..., :2], center=np.zeros(3), mu=0.5)
    with pytest.raises(ValueError, match="mu"):
        Q.force_resistance_exact(p, n, center=np.zeros(3), mu=-1.0)
    with pytest.raises(ValueError, match="NaN"):
        Q.force_resistance_exact(np.full_like(p, np.nan), n, center=np.zeros(3), mu=0.5)
