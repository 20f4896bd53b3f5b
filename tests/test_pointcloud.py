"""Point clouds: validation, bundled objects, file loading, subsampling, normal estimation."""

import numpy as np
import pytest
import trimesh

from fsjax.fingertip import FINGERTIP_RADII
from fsjax.pointcloud import (DATA_DIR, MILK_BOX_SIZE, OBJECT_SCALES, OBJECTS, PLANE_SPAN,
                              PointCloud, estimate_normals, load_mesh, load_object, sample_surface,
                              subsample, subsample_indices, virtual_scan, denoise)


def unit_sphere_points(num=2000, seed=0):
    v = np.random.default_rng(seed).normal(size=(num, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def winding_number(mesh, queries):
    """Generalised winding number (van Oosterom-Strackee solid angles), 1 inside, 0 outside."""
    tri = np.asarray(mesh.triangles)
    out = []
    for q in queries:
        a, b, c = (tri[:, k] - q for k in range(3))
        la, lb, lc = (np.linalg.norm(x, axis=1) for x in (a, b, c))
        num = np.einsum("ij,ij->i", a, np.cross(b, c))
        den = (la * lb * lc + np.einsum("ij,ij->i", a, b) * lc
               + np.einsum("ij,ij->i", b, c) * la + np.einsum("ij,ij->i", c, a) * lb)
        out.append(np.sum(2 * np.arctan2(num, den)) / (4 * np.pi))
    return np.array(out)


def distance_to_mesh(mesh, q):
    """Distance from q to the nearest face whose interior it projects into (plane distance)."""
    tri = np.asarray(mesh.triangles)
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    n = np.cross(e1, e2)
    n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-300
    d = q - tri[:, 0]
    height = np.einsum("ij,ij->i", d, n)
    flat = d - height[:, None] * n
    g11, g12, g22 = (np.einsum("ij,ij->i", x, y) for x, y in ((e1, e1), (e1, e2), (e2, e2)))
    r1, r2 = np.einsum("ij,ij->i", flat, e1), np.einsum("ij,ij->i", flat, e2)
    det = g11 * g22 - g12**2 + 1e-300
    u, v = (g22 * r1 - g12 * r2) / det, (g11 * r2 - g12 * r1) / det
    inside = (u >= -1e-6) & (v >= -1e-6) & (u + v <= 1 + 1e-6)
    return np.abs(height[inside]).min()


def test_pointcloud_validates_and_normalises():
    points = np.array([[0.0, 0, 0], [1, 0, 0], [0, 2, 0]])
    cloud = PointCloud(points, [[0, 0, 2.0], [0, 0, 1], [0, 3.0, 4.0]], name="tri")
    np.testing.assert_allclose(np.linalg.norm(cloud.normals, axis=1), 1.0)
    np.testing.assert_allclose(cloud.normals[2], [0, 0.6, 0.8])
    np.testing.assert_allclose(cloud.centroid, [1 / 3, 2 / 3, 0])
    assert cloud.radius == pytest.approx(np.linalg.norm([1 / 3, 4 / 3, 0]))
    assert len(cloud) == 3 and cloud.name == "tri"
    with pytest.raises(ValueError):
        cloud.points[0, 0] = 1.0  # read-only


@pytest.mark.parametrize("points, normals, match", [
    (np.zeros((0, 3)), np.zeros((0, 3)), "empty"),
    (np.zeros((4, 2)), np.zeros((4, 2)), r"shape \(N, 3\)"),
    ([[0, 0, np.nan]], [[0, 0, 1.0]], "NaN or inf"),
    ([[0, 0, np.inf]], [[0, 0, 1.0]], "NaN or inf"),
    ([[0, 0, 0.0]], [[0, np.nan, 1.0]], "normals has 1 rows with NaN"),
    ([[0, 0, 0.0], [1, 0, 0]], [[0, 0, 1.0]], "shapes differ"),
    ([[0, 0, 0.0], [1, 0, 0]], [[0, 0, 1.0], [0, 0, 0]], "zero-length normals"),
    ([[0, 0, 0.0]], None, "needs normals"),
])
def test_pointcloud_bad_input(points, normals, match):
    with pytest.raises(ValueError, match=match):
        PointCloud(points, normals)


@pytest.mark.parametrize("name", OBJECTS)
def test_bundled_objects(name):
    cloud = load_object(name, num_points=3000)
    mesh = load_mesh(name)
    assert cloud.points.shape == (3000, 3) and cloud.name == name
    np.testing.assert_allclose(np.linalg.norm(cloud.normals, axis=1), 1.0)
    lo, hi = mesh.bounds
    assert (cloud.points >= lo - 1e-9).all() and (cloud.points <= hi + 1e-9).all()
    # same frame: samples lie on the mesh surface
    assert max(distance_to_mesh(mesh, q) for q in cloud.points[:20]) < 1e-9
    # outward normals: stepping out along them leaves the solid (the bunny is open: skipped)
    if mesh.is_watertight:
        outside = cloud.points[:100] + 2e-4 * cloud.normals[:100]
        inside = cloud.points[:100] - 2e-4 * cloud.normals[:100]
        assert np.mean(winding_number(mesh, outside) > 0.5) < 0.05
        assert np.mean(winding_number(mesh, inside) > 0.5) > 0.95
    extent = mesh.extents.max()
    assert 0.1 < extent < 0.61  # metres, not the file's units: the cup (0.12) to the plane (0.60)


def test_plane_scale_and_frames():
    mesh = load_mesh("plane")
    assert mesh.extents[1] == pytest.approx(PLANE_SPAN, rel=1e-5)
    raw = load_mesh("plane", scale=1.0)
    np.testing.assert_allclose(mesh.vertices, raw.vertices * PLANE_SPAN / 1.964948)
    bunny = load_mesh("bunny")
    assert bunny.bounds[0][1] == pytest.approx(0.0330, abs=1e-3)  # not recentred


def test_non_uniform_scale_normals(tmp_path):
    # an icosphere of radius 50 mm stretched into the ellipsoid with semi-axes 0.05 * factors
    factors = np.array([2.0, 0.5, 1.0])
    axes = 0.05 * factors
    path = tmp_path / "ball.off"
    trimesh.creation.icosphere(subdivisions=4, radius=0.05).export(path)
    mesh = load_mesh(path, scale=factors)
    np.testing.assert_allclose(mesh.extents, 2 * axes, rtol=1e-6)
    cloud = load_object(path, num_points=3000, scale=factors)
    np.testing.assert_allclose(np.linalg.norm(cloud.normals, axis=1), 1.0)
    # the ellipsoid's normal is the gradient of sum((x / a)^2): the inverse transpose of the
    # stretch; the stretch itself (normals times factors) would tilt them by up to 62 degrees
    true = cloud.points / axes**2
    true /= np.linalg.norm(true, axis=1, keepdims=True)
    agree = np.einsum("ij,ij->i", cloud.normals, true)
    assert agree.min() > 0.98 and np.median(agree) > 0.9995  # flat facets: a few degrees off
    assert max(distance_to_mesh(mesh, q) for q in cloud.points[:20]) < 1e-9
    outside = cloud.points[:100] + 2e-4 * cloud.normals[:100]
    inside = cloud.points[:100] - 2e-4 * cloud.normals[:100]
    assert np.mean(winding_number(mesh, outside) > 0.5) == 0.0
    assert np.mean(winding_number(mesh, inside) > 0.5) == 1.0
    # a cloud file's stored normals get the same inverse transpose
    v = unit_sphere_points(1500)
    np.savez(tmp_path / "with.npz", points=0.05 * v, normals=v)
    stretched = load_object(tmp_path / "with.npz", scale=factors)
    np.testing.assert_allclose(stretched.points, 0.05 * v * factors)
    expected = v / factors
    np.testing.assert_allclose(stretched.normals,
                               expected / np.linalg.norm(expected, axis=1, keepdims=True))
    for bad in ((1.0, 2.0), (1.0, -1.0, 1.0), (1.0, np.nan, 1.0)):
        with pytest.raises(ValueError, match="scale"):
            load_mesh(path, scale=bad)


def test_documented_sizes():
    r2_disc = 2 * FINGERTIP_RADII["r2"]
    milk = load_mesh("milk_box")  # a 1-litre gable-top carton: 70 x 70 mm base, 200 mm tall
    np.testing.assert_allclose(milk.extents, MILK_BOX_SIZE, rtol=1e-6)
    np.testing.assert_allclose(MILK_BOX_SIZE, (0.070, 0.070, 0.200))
    raw = load_mesh("milk_box", scale=1.0)
    np.testing.assert_allclose(milk.vertices, raw.vertices * OBJECT_SCALES["milk_box"])
    assert OBJECT_SCALES["milk_box"][0] > OBJECT_SCALES["milk_box"][2] * 1.2  # non-uniform
    assert milk.volume == pytest.approx(raw.volume * np.prod(OBJECT_SCALES["milk_box"]), rel=1e-9)
    assert milk.volume == pytest.approx(0.827e-3, rel=0.01)
    bleach = load_mesh("waschmittel")  # YCB 021 at true size
    assert bleach.extents[2] == pytest.approx(0.2506, abs=5e-4)
    assert bleach.extents[:2].min() > r2_disc
    assert OBJECT_SCALES["waschmittel"] == (1.0, 1.0, 1.0)
    kit = load_mesh(DATA_DIR / "alternates" / "waschmittel_kit_dexnet_bathdetergent.obj")
    np.testing.assert_allclose(kit.extents, [0.043468, 0.045, 0.131024], atol=1e-6)
    plane = load_mesh("plane")  # a 1:18 model of a light aircraft
    assert plane.extents[1] == pytest.approx(0.60, rel=1e-5)
    np.testing.assert_allclose(plane.extents, [0.3288, 0.60, 0.1011], atol=2e-4)
    spoon = load_mesh("spoon")  # the YCB spoon at its true size
    np.testing.assert_allclose(spoon.extents, [0.18596, 0.082929, 0.020892], atol=1e-6)


def test_sampling_is_seeded():
    mesh = trimesh.creation.box(extents=(0.1, 0.2, 0.3))
    a, na = sample_surface(mesh, 5000, seed=1)
    b, _ = sample_surface(mesh, 5000, seed=1)
    c, _ = sample_surface(mesh, 5000, seed=2)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    # area-weighted: the two 0.2 x 0.3 faces hold 0.12 of the 0.22 m^2
    frac = np.mean(np.abs(na[:, 0]) > 0.5)
    assert frac == pytest.approx(0.12 / 0.22, abs=0.03)
    with pytest.raises(ValueError, match="num_points"):
        sample_surface(mesh, 0)


def test_subsample_uniform():
    rng = np.random.default_rng(0)
    points = rng.random((20000, 3)) * [0.1, 0.1, 0.0]
    cloud = PointCloud(points, np.tile([0, 0, 1.0], (20000, 1)))
    s = 0.01
    sub = subsample(cloud, s)
    keys = np.floor((sub.points - points.min(axis=0)) / s).astype(int)
    assert len(np.unique(keys, axis=0)) == len(sub)  # at most one per voxel
    assert len(sub) == 100
    # every input point is within a voxel diagonal of a kept one
    from scipy.spatial import cKDTree
    dist, _ = cKDTree(sub.points).query(points)
    assert dist.max() < s * np.sqrt(2)
    idx = subsample_indices(points, s)
    assert (np.diff(idx) > 0).all()
    for bad in (0.0, -1.0, np.nan):
        with pytest.raises(ValueError, match="spacing"):
            subsample(cloud, bad)


def test_estimate_normals_sphere_and_open_scan():
    v = unit_sphere_points()
    normals = estimate_normals(0.05 * v)
    assert (np.einsum("ij,ij->i", normals, v) > 0.95).all()
    # open scan: a hemisphere bowl (like the bunny's open bottom) and a plane offset from it
    bowl = v[v[:, 2] < 0.3]
    normals = estimate_normals(0.05 * bowl + [0.3, 0.1, 0.0])
    assert (np.einsum("ij,ij->i", normals, bowl) > 0.95).all()
    with pytest.raises(ValueError, match="at least 3"):
        estimate_normals(np.zeros((2, 3)))


def test_estimate_normals_box_faces():
    mesh = trimesh.creation.box(extents=(0.1, 0.06, 0.04))
    points, true = sample_surface(mesh, 6000, seed=0)
    normals = estimate_normals(points, k=12)
    agree = np.einsum("ij,ij->i", normals, true)
    assert np.mean(agree > 0.9) > 0.9  # edges blur, faces are right and none flipped
    assert np.mean(agree < -0.5) == 0.0


def test_load_paths(tmp_path):
    mesh = trimesh.creation.icosphere(subdivisions=3, radius=0.05)
    for suffix in (".stl", ".off", ".obj", ".ply"):
        path = tmp_path / f"ball{suffix}"
        mesh.export(path)
        cloud = load_object(path, num_points=500)
        np.testing.assert_allclose(np.linalg.norm(cloud.points, axis=1), 0.05, atol=2e-3)
        assert (np.einsum("ij,ij->i", cloud.normals, cloud.points) > 0).all()
        assert cloud.name == "ball"
    v = unit_sphere_points(1500)
    np.savez(tmp_path / "with.npz", points=0.05 * v, normals=v)
    np.testing.assert_allclose(load_object(tmp_path / "with.npz").normals, v)
    np.savez(tmp_path / "without.npz", points=0.05 * v)
    estimated = load_object(tmp_path / "without.npz").normals
    assert (np.einsum("ij,ij->i", estimated, v) > 0.95).all()
    trimesh.PointCloud(0.05 * v).export(tmp_path / "cloud.ply")
    cloud = load_object(tmp_path / "cloud.ply")
    assert len(cloud) == 1500 and (np.einsum("ij,ij->i", cloud.normals, v) > 0.95).all()
    with open(tmp_path / "oriented.ply", "w") as f:  # a cloud PLY with stored normals
        f.write("ply\nformat ascii 1.0\nelement vertex 1500\n"
                + "".join(f"property float {c}\n" for c in ("x", "y", "z", "nx", "ny", "nz"))
                + "end_header\n")
        for q, m in zip(0.05 * v, -v):  # deliberately inward: stored normals are kept
            f.write(" ".join(f"{x:.6f}" for x in (*q, *m)) + "\n")
    stored = load_object(tmp_path / "oriented.ply").normals
    np.testing.assert_allclose(stored, -v, atol=1e-5)
    np.savez(tmp_path / "bad.npz", pts=v)
    with pytest.raises(ValueError, match="'points'"):
        load_object(tmp_path / "bad.npz")
    (tmp_path / "x.xyz").write_text("0 0 0\n")
    with pytest.raises(ValueError, match="unsupported file type"):
        load_object(tmp_path / "x.xyz")
    with pytest.raises(ValueError, match="unknown object"):
        load_object("teapot")
    with pytest.raises(ValueError, match="not a mesh"):
        load_mesh(tmp_path / "with.npz")
    with pytest.raises(ValueError, match="scale"):
        load_object("bunny", scale=-1.0)


def test_mesh_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("FSJAX_CACHE_DIR", str(tmp_path / "cache"))
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=0.05)
    path = tmp_path / "ball.off"
    mesh.export(path)
    first = load_mesh(path)
    entries = list((tmp_path / "cache" / "meshes").glob("ball-*.npz"))
    assert len(entries) == 1
    second = load_mesh(path)  # from the cache
    np.testing.assert_array_equal(first.vertices, second.vertices)
    np.testing.assert_array_equal(first.faces, second.faces)
    entries[0].write_bytes(b"damaged")
    third = load_mesh(path)  # a damaged entry is parsed again
    np.testing.assert_array_equal(first.faces, third.faces)


def test_virtual_scan_sees_the_facing_surface_with_noise_along_the_rays():
    """A unit box scanned from +z only: every point on the top face (the others are hidden),
    normals up; with noise, points leave the face along the viewing rays by about sigma."""
    box = trimesh.creation.box(extents=[0.1, 0.1, 0.1])
    cam = np.array([[0.0, 0.0, 0.5]])
    clean = virtual_scan(box, cam, pixels=64, samples=100_000)
    assert len(clean) > 1000
    np.testing.assert_allclose(clean.points[:, 2], 0.05, atol=1e-9)
    assert np.all(clean.normals[:, 2] > 0.99)
    both = virtual_scan(box, np.array([[0.0, 0.0, 0.5], [0.0, 0.0, -0.5]]), pixels=64, samples=100_000)
    assert set(np.round(both.points[:, 2], 9)) == {0.05, -0.05}
    assert np.all(both.normals[:, 2] * np.sign(both.points[:, 2]) > 0.99)  # each towards its camera
    noisy = virtual_scan(box, cam, noise=0.002, pixels=64, samples=100_000)
    off = noisy.points - clean.points  # same pixels, same samples: only the noise differs
    ray = clean.points - cam
    ray /= np.linalg.norm(ray, axis=1, keepdims=True)
    along = np.einsum("ij,ij->i", off, ray)
    np.testing.assert_allclose(off, along[:, None] * ray, atol=1e-12)
    assert 0.0017 < along.std() < 0.0023 and abs(along.mean()) < 3e-4
    with pytest.raises(ValueError, match="inside"):
        virtual_scan(box, np.array([[0.0, 0.0, 0.05]]))
    with pytest.raises(ValueError, match="cameras"):
        virtual_scan(box, np.array([0.0, 0.5]))


def test_denoise_flattens_noise_along_the_normals():
    rng = np.random.default_rng(0)
    xy = rng.uniform(-0.05, 0.05, (5000, 2))
    z = rng.normal(0.0, 0.001, 5000)
    out = denoise(np.c_[xy, z], np.tile([0.0, 0.0, 1.0], (5000, 1)), 24)
    assert out[:, 2].std() < 0.3 * z.std()  # about 1 / sqrt(24) of it
    np.testing.assert_array_equal(out[:, :2], xy)  # moved along the normals only
    with pytest.raises(ValueError, match="k >= 2"):
        denoise(np.c_[xy, z], np.tile([0.0, 0.0, 1.0], (5000, 1)), 1)
