"""Eq. (2): the fingertip-space filter, against a plain per-point reference on synthetic shapes."""

import numpy as np
import pytest

from fsjax.fingertip import (BARRETT_PAD_LENGTH, BARRETT_PAD_WIDTH, FINGERTIP_RADII,
                             FingertipSettings, fingertip_space, neighbourhood_variance,
                             resolve_radius)
from fsjax.pointcloud import PointCloud

RTOL = 1e-9  # vectorised Var vs the plain loop: same float64 sums in another order


def reference_variance(centres, centre_normals, support, support_normals, radius, sectors=8,
                       ignore_far_side=True):
    """Var of Eq. (2) and coverage, one centre at a time, straight from the definition."""
    variance, coverage = [], []
    for p, n in zip(centres, centre_normals):
        near = np.linalg.norm(support - p, axis=1) <= radius
        q, m = support[near], support_normals[near]
        h = (q - p) @ n
        cos = m @ n
        if ignore_far_side:
            keep = cos >= 0
            q, m, h = q[keep], m[keep], h[keep]
        variance.append(np.mean(h**2) / radius**2 + np.mean(np.sum((m - n) ** 2, axis=1)))
        a = np.array([1.0, 0, 0]) if abs(n[0]) < 0.9 else np.array([0, 1.0, 0])
        t1 = np.cross(n, a)
        t1 /= np.linalg.norm(t1)
        t2 = np.cross(n, t1)
        x, y = (q - p) @ t1, (q - p) @ t2
        ring = np.hypot(x, y) >= radius / 2
        occupied = set()
        for angle in np.arctan2(y[ring], x[ring]):
            occupied.add(min(int((angle + np.pi) / (2 * np.pi) * sectors), sectors - 1))
        coverage.append(len(occupied) / sectors)
    return np.array(variance), np.array(coverage)


def square(side=0.1, step=0.001):
    g = np.arange(0, side + step / 2, step)
    x, y = np.meshgrid(g, g)
    points = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=1)
    return PointCloud(points, np.tile([0.0, 0.0, 1.0], (len(points), 1)), name="square")


def sphere(radius, num=6000, seed=0):
    v = np.random.default_rng(seed).normal(size=(num, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    return PointCloud(radius * v, v, name="sphere")


def cube(side=0.06, num=40000, seed=0):
    rng = np.random.default_rng(seed)
    face = rng.integers(0, 6, num)
    uv = rng.random((num, 2)) * side - side / 2
    axis = face % 3
    sign = np.where(face < 3, 1.0, -1.0)
    points = np.zeros((num, 3))
    normals = np.zeros((num, 3))
    for a in range(3):
        sel = axis == a
        others = [b for b in range(3) if b != a]
        points[np.ix_(sel, others)] = uv[sel]
        points[sel, a] = sign[sel] * side / 2
        normals[sel, a] = sign[sel]
    return PointCloud(points, normals, name="cube")


def test_pad_radii():
    assert FINGERTIP_RADII["r1"] == pytest.approx(0.0115)
    assert FINGERTIP_RADII["r2"] == pytest.approx(0.026)
    assert FINGERTIP_RADII["r1"] == BARRETT_PAD_WIDTH / 2
    assert FINGERTIP_RADII["r2"] == BARRETT_PAD_LENGTH / 2
    from fsjax.hand import BARRETT_PAD  # the hand model's pad (length, width) agrees

    assert (BARRETT_PAD_LENGTH, BARRETT_PAD_WIDTH) == pytest.approx(BARRETT_PAD)
    assert resolve_radius("r2") == FINGERTIP_RADII["r2"]
    assert resolve_radius(0.02) == 0.02


def test_vectorised_matches_reference():
    rng = np.random.default_rng(1)
    cloud = sphere(0.03, num=1500)
    # a noisy, partly open cloud: drop a cap, jitter the normals
    keep = cloud.points[:, 2] < 0.02
    points = cloud.points[keep] + rng.normal(scale=3e-4, size=(keep.sum(), 3))
    normals = cloud.normals[keep] + rng.normal(scale=0.05, size=(keep.sum(), 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    centres = np.arange(0, len(points), 25)
    for far in (True, False):
        got_v, got_c, count = neighbourhood_variance(points[centres], normals[centres], points,
                                                     normals, 0.012, ignore_far_side=far)
        ref_v, ref_c = reference_variance(points[centres], normals[centres], points, normals,
                                          0.012, ignore_far_side=far)
        np.testing.assert_allclose(got_v, ref_v, rtol=RTOL)
        np.testing.assert_array_equal(got_c, ref_c)
    assert (count > 10).all()
    assert 0 < (ref_c < 1).sum() < len(centres)  # the open rim is tested too


def test_flat_square_keeps_interior():
    cloud = square()
    r = 0.01
    space = fingertip_space(cloud, r)
    p = space.cloud.points
    border = np.minimum.reduce([p[:, 0], p[:, 1], 0.1 - p[:, 0], 0.1 - p[:, 1]])
    np.testing.assert_allclose(space.variance[np.isfinite(space.variance)], 0.0, atol=1e-20)
    assert space.accepted[border > r].all()
    assert not space.accepted[border < 0.45 * r].any()
    # the candidates are the subsample at half the radius
    assert len(space.cloud) == pytest.approx((0.1 / (r / 2) + 1) ** 2, rel=0.15)
    np.testing.assert_array_equal(space.positions, p[space.indices])


def test_cube_rejects_edges():
    cloud = cube()
    r = 0.01
    space = fingertip_space(cloud, r)
    p, n = space.cloud.points, space.cloud.normals
    # distance to the nearest edge of the point's own face
    in_face = np.abs(p) * (1 - np.abs(n))
    edge = 0.03 - in_face.max(axis=1)
    assert not space.accepted[edge < 0.3 * r].any()
    assert space.accepted[edge > 1.05 * r].all()
    # reference on a few candidates near and far from the edges
    pick = np.concatenate([np.flatnonzero(edge < 0.3 * r)[:5], np.flatnonzero(edge > r)[:5]])
    s = cloud.points[::3]
    ref_v, ref_c = reference_variance(p[pick], n[pick], s, cloud.normals[::3], r)
    got_v, got_c, _ = neighbourhood_variance(p[pick], n[pick], s, cloud.normals[::3], r)
    np.testing.assert_allclose(got_v, ref_v, rtol=RTOL)
    np.testing.assert_array_equal(got_c, ref_c)
    assert (ref_v[:5] > FingertipSettings().lam).all() and (ref_v[5:] < 1e-12).all()


def test_sphere_radius_against_curvature():
    r = 0.01
    ratio = 3.0
    space = fingertip_space(sphere(ratio * r, num=8000), r)
    assert space.accepted.all()
    # small-angle value of Var on a sphere: 7 r^2 / (12 R^2)
    np.testing.assert_allclose(np.median(space.variance), 7 / (12 * ratio**2), rtol=0.15)
    with pytest.raises(ValueError, match="no fingertip unit passes"):
        fingertip_space(sphere(0.8 * r, num=8000), r)


def test_threshold_separates_spheres():
    # the critical curvature radius R* = r sqrt(7 / (12 lambda)) splits kept from rejected
    r, lam = 0.01, 0.1
    critical = r * np.sqrt(7 / (12 * lam))
    settings = FingertipSettings(lam=lam)
    big = fingertip_space(sphere(1.3 * critical), r, settings)
    assert big.accepted.mean() > 0.95
    with pytest.raises(ValueError, match="no fingertip unit"):
        fingertip_space(sphere(0.75 * critical), r, settings)


def test_no_subsample_setting():
    cloud = square(side=0.04, step=0.002)
    space = fingertip_space(cloud, 0.008, FingertipSettings(subsample=False, support_spacing=0))
    assert len(space.cloud) == len(cloud)
    np.testing.assert_array_equal(space.source_index, np.arange(len(cloud)))


def test_deterministic():
    cloud = cube(num=20000)
    a = fingertip_space(cloud, 0.01)
    b = fingertip_space(cloud, 0.01)
    np.testing.assert_array_equal(a.indices, b.indices)
    np.testing.assert_array_equal(a.variance, b.variance)


def test_bad_input():
    good = square(side=0.04, step=0.002)
    with pytest.raises(ValueError, match="radius must be > 0"):
        fingertip_space(good, 0.0)
    with pytest.raises(ValueError, match="radius must be > 0"):
        fingertip_space(good, -0.01)
    with pytest.raises(ValueError, match="radius must be > 0"):
        fingertip_space(good, float("nan"))
    with pytest.raises(ValueError, match="unknown fingertip radius"):
        fingertip_space(good, "r3")
    with pytest.raises(ValueError, match="must be a PointCloud"):
        fingertip_space(good.points, 0.01)
    with pytest.raises(ValueError, match="no fingertip unit passes"):
        fingertip_space(good, 0.5)  # the pad is far larger than the square
    with pytest.raises(ValueError, match="too sparse"):
        fingertip_space(good, 0.003)  # 2 mm spacing, 3 mm radius
    with pytest.raises(ValueError, match="cloud has 3 points"):
        fingertip_space(good.select(np.arange(3)), 0.01)
    with pytest.raises(ValueError, match="lam"):
        FingertipSettings(lam=0.0)
    with pytest.raises(ValueError, match="spacing"):
        FingertipSettings(spacing=-1.0)


def test_thin_wall_far_side_is_ignored():
    # a hollow ball with a 1.3 mm wall: the far side of the wall is in every neighbourhood
    outer, inner = sphere(0.04, num=12000, seed=1), sphere(0.0387, num=12000, seed=2)
    points = np.concatenate([outer.points, inner.points])
    normals = np.concatenate([outer.normals, -inner.normals])  # the inner face looks inward
    cloud = PointCloud(points, normals)
    space = fingertip_space(cloud, 0.0115)
    assert space.accepted.mean() > 0.95
    # the inner face's far side curves in front of its tangent plane beyond sqrt(2 R t) = 10 mm
    with pytest.raises(ValueError, match="no fingertip unit"):
        fingertip_space(cloud, 0.0115, FingertipSettings(ignore_far_side=False))
