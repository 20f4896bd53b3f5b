"""Objects and point clouds: the input ``P = {(p_i, n_i)}`` of the paper's Sec. III-A.

Host-side numpy only.  A :class:`PointCloud` holds points and OUTWARD unit normals in metres.
:func:`load_object` samples one from a bundled object (by name) or from a file; :func:`load_mesh`
gives the mesh in the same frame and scale, so that a grasp found on the cloud can be realised on
the mesh without any further transform (the cloud is NOT recentred).

Bundled objects and their scales (see ``fsjax/data/objects/README.md`` for the reasons).  A scale
is a factor per axis (:data:`OBJECT_SCALES`, ``(x, y, z)``); one number stands for three equal ones.

======== ============================= ============================ ====================
name     file                          scale of the file's coords   size (mm)
======== ============================= ============================ ====================
bunny    ``bunny.ply`` (Stanford)      1 (metres)                   156 x 154 x 121
plane    ``plane.off`` (Princeton 61)  ``PLANE_SPAN / 1.964948``    329 x 600 x 101
waschm.  ``waschmittel.obj`` (YCB 021) 1 (bleach bottle, true size) 102 x 68 x 251
cup      ``cup.obj`` (YCB 025 mug)     1                            117 x 93 x 81
spoon    ``spoon.obj`` (YCB 031)       1 (true size)                186 x 83 x 21
milk_box ``milk_box.stl`` (robosuite)  ``MILK_BOX_SIZE`` / file:    70 x 70 x 200
                                       (1.586, 1.586, 1.25)
======== ============================= ============================ ====================

The plane's 0.60 m wingspan (a 1:18 model) is the realistic size whose r1 / r2 unit counts come
nearest to Fig. 6's ratio; the milk box is stretched to a 1-litre gable-top carton.  A mesh
scaled per axis keeps outward unit normals: samples take the normals of the scaled faces, and the
stored normals of a cloud file are mapped by the inverse transpose ``diag(1 / scale)``.  The
Dex-Net KIT Waschmittel (43 x 45 x 131 mm) is ``data/objects/alternates/``, loadable by path.

Normals of a cloud that comes without them are estimated by local PCA and oriented by
propagation over a minimum spanning tree of the k-NN graph (Hoppe et al., SIGGRAPH 1992), the
sign of each connected component fixed by its point farthest from the cloud's centroid, whose
outward normal must point away from the centroid.  This works for open scans (the bunny's open
bottom) as well as for closed surfaces.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import numpy as np
import scipy.sparse
import scipy.sparse.csgraph
from scipy.spatial import cKDTree

__all__ = [
    "MILK_BOX_SIZE",
    "OBJECTS",
    "OBJECT_SCALES",
    "PLANE_SPAN",
    "PointCloud",
    "bounding_sphere",
    "denoise",
    "estimate_normals",
    "load_mesh",
    "load_object",
    "object_path",
    "sample_surface",
    "subsample",
    "virtual_scan",
]

DATA_DIR = Path(__file__).parent / "data" / "objects"

OBJECTS = ("bunny", "plane", "waschmittel", "cup", "spoon", "milk_box")

_FILES = {
    "bunny": "bunny.ply",
    "plane": "plane.off",
    "waschmittel": "waschmittel.obj",
    "cup": "cup.obj",
    "spoon": "spoon.obj",
    "milk_box": "milk_box.stl",
}

# Every bundled file's coordinates are multiplied by per-axis factors (x, y, z): one
# representation for all objects, a uniform scale being three equal factors.  The reasons for
# each size are in fsjax/data/objects/README.md.

# The Princeton benchmark normalises every model to a maximum extent of about 2 (no unit).  A
# 0.60 m wingspan, a 1:18 display model of a light aircraft, is the size of a model or toy
# aircraft whose r1 / r2 unit counts come nearest to Fig. 6's 579 / 96
# (experiments/results/object_scales.md).
PLANE_SPAN = 0.60  # metres, wingspan (the file's y extent)
_PLANE_FILE_SPAN = 1.964948

# The robosuite carton (44 x 44 x 160 mm) stretched to a 1-litre gable-top carton: a non-uniform
# scale, 1.586 across and 1.25 up.
MILK_BOX_SIZE = (0.070, 0.070, 0.200)  # metres, base x, base y, height (gable and fin included)
_MILK_BOX_FILE_SIZE = (0.04413386, 0.04413386, 0.16)


def _uniform(factor: float) -> tuple[float, float, float]:
    return (factor, factor, factor)


OBJECT_SCALES = {
    "bunny": _uniform(1.0),
    "plane": _uniform(PLANE_SPAN / _PLANE_FILE_SPAN),
    "waschmittel": _uniform(1.0),
    "cup": _uniform(1.0),
    "spoon": _uniform(1.0),
    "milk_box": tuple(size / file for size, file in zip(MILK_BOX_SIZE, _MILK_BOX_FILE_SIZE)),
}

MESH_SUFFIXES = (".ply", ".obj", ".stl", ".off")
DEFAULT_NUM_POINTS = 100_000


@dataclasses.dataclass(frozen=True, eq=False)
class PointCloud:
    """Points with outward unit normals, in metres.

    Validated on build: points and normals must be finite ``(N, 3)`` arrays with ``N >= 1`` and
    every normal non-zero; normals are rescaled to unit length.

    Attributes:
      points: ``(N, 3)`` float64 positions ``p_i``.
      normals: ``(N, 3)`` float64 outward unit normals ``n_i``.
      name: a label (object name or file stem).
    """

    points: np.ndarray  # (N, 3)
    normals: np.ndarray  # (N, 3)
    name: str = ""

    def __post_init__(self):
        points = _as_points(self.points, "points")
        if self.normals is None:
            raise ValueError(
                "PointCloud needs normals; use PointCloud.from_points(points) to estimate them")
        normals = _as_points(self.normals, "normals")
        if normals.shape != points.shape:
            raise ValueError(
                f"points and normals shapes differ: {points.shape} vs {normals.shape}")
        norm = np.linalg.norm(normals, axis=1)
        bad = norm < 1e-12
        if bad.any():
            raise ValueError(
                f"{int(bad.sum())} zero-length normals (first at index {int(np.argmax(bad))})")
        points.setflags(write=False)
        normals = normals / norm[:, None]
        normals.setflags(write=False)
        object.__setattr__(self, "points", points)
        object.__setattr__(self, "normals", normals)
        object.__setattr__(self, "name", str(self.name))

    @classmethod
    def from_points(cls, points, *, k: int = 16, name: str = "") -> "PointCloud":
        """Builds a cloud from points alone, estimating normals (see :func:`estimate_normals`)."""
        points = _as_points(points, "points")
        return cls(points, estimate_normals(points, k=k), name=name)

    def __len__(self) -> int:
        return self.points.shape[0]

    @property
    def centroid(self) -> np.ndarray:
        """``(3,)`` mean of the points (the paper's centre of mass, Sec. I)."""
        return self.points.mean(axis=0)

    @property
    def radius(self) -> float:
        """Largest distance of a point from the centroid."""
        return float(np.linalg.norm(self.points - self.centroid, axis=1).max())

    def select(self, index) -> "PointCloud":
        """The cloud of the points ``index`` (an index array or boolean mask)."""
        return PointCloud(self.points[index], self.normals[index], name=self.name)


def _as_points(array, what: str) -> np.ndarray:
    if array is None:
        raise ValueError(f"{what} missing")
    array = np.array(array, dtype=np.float64)
    if array.ndim != 2 or array.shape[1] != 3:
        raise ValueError(f"{what} must have shape (N, 3), got {array.shape}")
    if array.shape[0] == 0:
        raise ValueError(f"{what} is empty (N = 0)")
    finite = np.isfinite(array).all(axis=1)
    if not finite.all():
        raise ValueError(
            f"{what} has {int((~finite).sum())} rows with NaN or inf "
            f"(first at index {int(np.argmin(finite))})")
    return array


def object_path(name_or_path) -> Path:
    """The file of a bundled object name, or the given path (which must exist)."""
    if isinstance(name_or_path, str) and name_or_path in _FILES:
        return DATA_DIR / _FILES[name_or_path]
    path = Path(name_or_path)
    if not path.exists():
        raise ValueError(
            f"unknown object {str(name_or_path)!r}: not one of {OBJECTS} and no such file")
    return path


def _scale_of(name_or_path, scale=None) -> np.ndarray:
    """``(3,)`` per-axis factors: ``scale`` (a number or three) if given, else the documented
    scale of a bundled object, else 1."""
    if scale is None:
        bundled = isinstance(name_or_path, str) and name_or_path in _FILES
        scale = OBJECT_SCALES[name_or_path] if bundled else 1.0
    factors = np.asarray(scale, dtype=np.float64)
    if factors.shape not in ((), (3,)) or not (np.isfinite(factors).all() and (factors > 0).all()):
        raise ValueError(f"scale must be a positive number or three, got {scale!r}")
    return np.broadcast_to(factors, (3,)).copy()


def _scale_mesh(mesh, factors: np.ndarray) -> None:
    """Scales a mesh in place by per-axis factors.  Positive factors keep the winding, and the
    face normals follow from the scaled faces, which is the inverse transpose
    ``diag(1 / factors)`` applied to the old normals."""
    if (factors != 1.0).any():
        mesh.apply_transform(np.diag([*factors, 1.0]))


def _scale_cloud(points: np.ndarray, normals, factors: np.ndarray):
    """Points times ``factors`` and normals by the inverse transpose ``diag(1 / factors)``
    (unit length is restored by :class:`PointCloud`)."""
    return points * factors, None if normals is None else np.asarray(normals) / factors


def _load_geometry(path: Path):
    """The processed mesh of a file, kept as positions and faces in the user cache folder (the
    bunny's ASCII PLY takes half a second to parse; the cached arrays a few milliseconds)."""
    import trimesh

    from fsjax._cache import cache_dir, cache_key

    stat = path.stat()
    key = cache_key(path=str(path.resolve()), size=stat.st_size, mtime=stat.st_mtime_ns,
                    trimesh=trimesh.__version__)
    cached = cache_dir("meshes") / f"{path.stem}-{key}.npz"
    if cached.exists():
        try:
            with np.load(cached) as data:
                return trimesh.Trimesh(data["vertices"], data["faces"], process=False)
        except (OSError, KeyError, ValueError):
            pass  # a damaged cache entry: parse the file again
    try:
        geometry = trimesh.load(str(path), force="mesh", process=True)
    except Exception as error:  # trimesh raises a variety of types for unreadable files
        raise ValueError(f"cannot read {path}: {error}") from error
    if len(geometry.faces):
        partial = cached.with_suffix(f".{os.getpid()}.tmp.npz")
        np.savez(partial, vertices=np.asarray(geometry.vertices),
                 faces=np.asarray(geometry.faces))
        os.replace(partial, cached)  # atomic: concurrent runs never read half a file
    return geometry


def load_mesh(name_or_path, *, scale=None):
    """The object's triangle mesh (a ``trimesh.Trimesh``) in the same frame and scale as
    :func:`load_object`.

    Args:
      name_or_path: one of :data:`OBJECTS` or a path to a ``.ply .obj .stl .off`` mesh.
      scale: a positive number or per-axis factors ``(3,)``; overrides the documented scale
        (bundled objects, :data:`OBJECT_SCALES`) or 1 (files).
    """
    path = object_path(name_or_path)
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise ValueError(f"{path}: not a mesh file (expected one of {MESH_SUFFIXES})")
    mesh = _load_geometry(path)
    if len(mesh.faces) == 0:
        raise ValueError(f"{path} holds no faces (a point cloud, not a mesh)")
    _scale_mesh(mesh, _scale_of(name_or_path, scale))
    return mesh


def sample_surface(mesh, num_points: int, seed: int = 0):
    """Area-weighted uniform samples of a mesh surface with the face normals.

    Returns:
      ``points (N, 3)``, ``normals (N, 3)``: the normals follow the mesh's winding (outward
      for the bundled meshes, whose winding is consistent and outward).
    """
    if num_points < 1:
        raise ValueError(f"num_points must be >= 1, got {num_points}")
    triangles = np.asarray(mesh.triangles, dtype=np.float64)  # (F, 3, 3)
    edge1 = triangles[:, 1] - triangles[:, 0]
    edge2 = triangles[:, 2] - triangles[:, 0]
    cross = np.cross(edge1, edge2)
    double_area = np.linalg.norm(cross, axis=1)
    keep = double_area > 0
    if not keep.any():
        raise ValueError("mesh has zero surface area")
    triangles, edge1, edge2 = triangles[keep], edge1[keep], edge2[keep]
    cross, double_area = cross[keep], double_area[keep]
    rng = np.random.default_rng(seed)
    cumulative = np.cumsum(double_area)
    face = np.searchsorted(cumulative, rng.random(num_points) * cumulative[-1], side="right")
    face = np.minimum(face, len(cumulative) - 1)
    u, v = rng.random((2, num_points))
    flip = u + v > 1.0  # reflect into the triangle: uniform barycentric samples
    u[flip], v[flip] = 1.0 - u[flip], 1.0 - v[flip]
    points = triangles[face, 0] + u[:, None] * edge1[face] + v[:, None] * edge2[face]
    normals = cross[face] / double_area[face, None]
    return points, normals


def load_object(name_or_path, *, num_points: int = DEFAULT_NUM_POINTS, seed: int = 0,
                scale=None, k_normals: int = 16) -> PointCloud:
    """A dense point cloud of an object, in the mesh's file frame times its documented scale.

    Args:
      name_or_path: one of :data:`OBJECTS`, a mesh file (``.ply .obj .stl .off``), a point-cloud
        ``.ply`` without faces, or an ``.npz`` with ``points (N,3)`` and optional ``normals (N,3)``.
      num_points: surface samples drawn from a mesh (area-weighted, seeded); ignored for clouds.
      seed: the sampling seed (same seed, same cloud).
      scale: a positive number or per-axis factors ``(3,)``; overrides the documented scale
        (:data:`OBJECT_SCALES` for bundled objects, 1 for files).  Normals of a cloud file are
        scaled by the inverse transpose, so they stay normal to the scaled surface.
      k_normals: neighbours for normal estimation when a cloud file has no normals.

    Returns:
      A :class:`PointCloud` with outward unit normals.
    """
    path = object_path(name_or_path)
    name = name_or_path if isinstance(name_or_path, str) and name_or_path in _FILES else path.stem
    s = _scale_of(name_or_path, scale)
    suffix = path.suffix.lower()
    if suffix == ".npz":
        with np.load(path) as data:
            if "points" not in data:
                raise ValueError(f"{path}: .npz must hold an array 'points' (N, 3)")
            points = _as_points(data["points"], f"{path.name}: points")
            normals = data["normals"] if "normals" in data else None
        points, normals = _scale_cloud(points, normals, s)
        if normals is None:
            return PointCloud(points, estimate_normals(points, k=k_normals), name=name)
        return PointCloud(points, normals, name=name)
    if suffix not in MESH_SUFFIXES:
        raise ValueError(f"{path}: unsupported file type {suffix!r} "
                         f"(meshes {MESH_SUFFIXES}, clouds .ply/.npz)")
    bundled = isinstance(name_or_path, str) and name_or_path in _FILES
    if suffix == ".ply" and not bundled:  # a PLY file may hold a mesh or a bare cloud
        import trimesh

        try:
            geometry = trimesh.load(str(path), process=False)
        except Exception as error:  # trimesh raises a variety of types for unreadable files
            raise ValueError(f"cannot read {path}: {error}") from error
        if not isinstance(geometry, trimesh.Trimesh) or len(geometry.faces) == 0:
            points = _as_points(np.asarray(geometry.vertices), f"{path.name}: vertices")
            points, normals = _scale_cloud(points, _ply_normals(geometry), s)
            if normals is None:
                return PointCloud(points, estimate_normals(points, k=k_normals), name=name)
            return PointCloud(points, normals, name=name)
        _scale_mesh(geometry, s)
        points, normals = sample_surface(geometry, num_points, seed)
        return PointCloud(points, normals, name=name)
    mesh = load_mesh(path, scale=s)
    points, normals = sample_surface(mesh, num_points, seed)
    return PointCloud(points, normals, name=name)


def _ply_normals(geometry):
    """Normals stored as vertex properties nx, ny, nz in a point-cloud PLY, if any."""
    meta = getattr(geometry, "metadata", {}) or {}
    ply = meta.get("_ply_raw", {}).get("vertex", {}).get("data")
    if ply is None:
        return None
    names = ply.dtype.names if hasattr(ply, "dtype") else tuple(ply)  # array or dict of columns
    if not names or not all(key in names for key in ("nx", "ny", "nz")):
        return None
    return np.stack([np.asarray(ply[key]).ravel() for key in ("nx", "ny", "nz")],
                    axis=1).astype(np.float64)


def subsample(cloud: PointCloud, spacing: float) -> PointCloud:
    """Uniform subsampling on a voxel grid of side ``spacing`` (Sec. V-A).

    Keeps, in every occupied voxel, the point closest to the voxel's centre (as PCL's
    ``UniformSampling`` does), so the result is deterministic and holds at most one point per
    ``spacing``-sized cube.  The kept points are returned in increasing input order.
    """
    if not (np.isfinite(spacing) and spacing > 0):
        raise ValueError(f"subsample spacing must be > 0, got {spacing}")
    return cloud.select(subsample_indices(cloud.points, spacing))


def subsample_indices(points: np.ndarray, spacing: float) -> np.ndarray:
    """Indices (sorted) of the voxel-grid subsample of :func:`subsample`."""
    origin = points.min(axis=0)
    scaled = (points - origin) / spacing
    cell = np.floor(scaled).astype(np.int64)
    offset = scaled - cell - 0.5
    dist = np.einsum("ij,ij->i", offset, offset)
    dims = cell.max(axis=0) + 1
    key = (cell[:, 0] * dims[1] + cell[:, 1]) * dims[2] + cell[:, 2]
    order = np.lexsort((dist, key))  # by voxel, then by distance to its centre
    first = np.ones(len(order), dtype=bool)
    first[1:] = key[order[1:]] != key[order[:-1]]
    return np.sort(order[first])


def _pca_normals(points: np.ndarray, k: int):
    """Unoriented unit normals by local PCA of the ``k`` nearest neighbours, and those (N, k)."""
    _, nbr = cKDTree(points).query(points, k=k, workers=-1)  # (N, k)
    local = points[nbr]  # (N, k, 3)
    local -= local.mean(axis=1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", local, local)
    _, vectors = np.linalg.eigh(cov)
    return vectors[:, :, 0], nbr  # eigenvalues ascending


def denoise(points, normals, k: int = 24) -> np.ndarray:
    """Points moved along their normals onto the plane through the mean of their ``k`` nearest
    neighbours: one tangent-plane projection, which removes most of a scan's noise along the
    normals and moves points of a smooth surface by about k / density times its curvature."""
    points = _as_points(points, "points")
    normals = _as_points(normals, "normals")
    if normals.shape != points.shape or k < 2:
        raise ValueError(f"denoise needs (N, 3) points and normals and k >= 2, got {points.shape}, "
                         f"{normals.shape}, k = {k}")
    _, nbr = cKDTree(points).query(points, k=min(int(k), len(points)), workers=-1)
    mean = points[nbr].mean(axis=1)
    return points - np.einsum("ij,ij->i", points - mean, normals)[:, None] * normals


def bounding_sphere(mesh) -> tuple[np.ndarray, float]:
    """The centre of a mesh's bounding box and the largest distance of a vertex from it."""
    centre = np.asarray(mesh.bounds, np.float64).mean(axis=0)
    return centre, float(np.linalg.norm(np.asarray(mesh.vertices) - centre, axis=1).max())


def virtual_scan(mesh, cameras, *, noise: float = 0.0, pixels: int = 192, samples: int = 400_000,
                 k_normals: int = 16, seed: int = 0, name: str = "scan") -> PointCloud:
    """What a depth sensor sees of a mesh from ``cameras`` (V, 3), each aimed at its centre.

    Each camera's image (``pixels`` x ``pixels``, its field of view just holding the mesh's
    bounding sphere) keeps, per pixel, the nearest of ``samples`` area-weighted surface samples
    that face it (a z-buffer over a dense sampling: the first hit of the pixel's ray, to the
    samples' spacing).  Gaussian noise of standard deviation ``noise`` (m) then moves each
    point along its viewing ray, and its normal is estimated from its own view's noisy points
    (local PCA, ``k_normals`` neighbours) and turned towards that camera.  The views are merged.

    Returns:
      a :class:`PointCloud` of the visible, noisy points with estimated outward normals.
    """
    cameras = np.atleast_2d(np.asarray(cameras, np.float64))
    if cameras.ndim != 2 or cameras.shape[1] != 3 or not np.all(np.isfinite(cameras)):
        raise ValueError(f"cameras must be finite (V, 3) positions, got shape {cameras.shape}")
    if not noise >= 0 or pixels < 8:
        raise ValueError(f"noise must be >= 0 and pixels >= 8, got {noise}, {pixels}")
    pts, nrm = sample_surface(mesh, samples, seed)
    centre, radius = bounding_sphere(mesh)
    rng = np.random.default_rng(seed)
    clouds, normals = [], []
    for cam in cameras:
        fwd = centre - cam
        dist = float(np.linalg.norm(fwd))
        if dist <= radius:
            raise ValueError(f"camera {cam.tolist()} is inside the object's bounding sphere")
        fwd /= dist
        up = np.array([0.0, 0.0, 1.0]) if abs(fwd[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
        right = np.cross(fwd, up)
        right /= np.linalg.norm(right)
        upv = np.cross(right, fwd)
        rel = pts - cam
        depth = rel @ fwd
        half = radius / np.sqrt(dist ** 2 - radius ** 2)  # tan of the half field of view
        u, v = (rel @ right) / depth / half, (rel @ upv) / depth / half
        facing = np.einsum("ij,ij->i", nrm, rel) < 0
        keep = facing & (np.abs(u) < 1) & (np.abs(v) < 1) & (depth > 0)
        px = np.minimum(((u[keep] + 1) * 0.5 * pixels).astype(np.int64), pixels - 1)
        py = np.minimum(((v[keep] + 1) * 0.5 * pixels).astype(np.int64), pixels - 1)
        pid, idx = py * pixels + px, np.flatnonzero(keep)
        order = np.lexsort((depth[idx], pid))
        first = np.r_[True, pid[order][1:] != pid[order][:-1]]
        seen = pts[idx[order][first]]
        ray = seen - cam
        ray /= np.linalg.norm(ray, axis=1, keepdims=True)
        seen = seen + rng.normal(0.0, noise, len(seen))[:, None] * ray
        n, _ = _pca_normals(seen, min(k_normals, len(seen)))
        n *= np.where(np.einsum("ij,ij->i", n, ray) > 0, -1.0, 1.0)[:, None]  # towards the camera
        clouds.append(seen)
        normals.append(n)
    return PointCloud(np.concatenate(clouds), np.concatenate(normals), name=name)


def estimate_normals(points, *, k: int = 16) -> np.ndarray:
    """Outward unit normals of a cloud by local PCA, consistently oriented.

    1. The normal of each point is the eigenvector of least eigenvalue of the covariance of its
       ``k`` nearest neighbours (itself included).
    2. Orientation: a minimum spanning tree of the symmetric k-NN graph with edge weights
       ``1 - |n_i . n_j|`` (so propagation prefers nearly parallel neighbours), walked
       breadth-first; each point's sign is chosen to agree with its tree parent (Hoppe 1992).
    3. Global sign, per connected component: the component's point farthest from the cloud's
       centroid lies where the surface touches the enclosing sphere, so its outward normal points
       away from the centroid; the component is flipped if it does not.

    Args:
      points: ``(N, 3)`` positions, ``N >= 3``.
      k: neighbours for PCA and the graph (clipped to ``N``).

    Returns:
      ``(N, 3)`` unit normals.
    """
    points = _as_points(points, "points")
    n = points.shape[0]
    if n < 3:
        raise ValueError(f"estimating normals needs at least 3 points, got {n}")
    if k < 3:
        raise ValueError(f"k must be >= 3 for normal estimation, got {k}")
    k = min(k, n)
    from tqdm import tqdm

    bar = tqdm(total=3, desc="estimating normals", unit="stage", leave=False,
               disable=n < 50_000)  # a few seconds from about 100k points on
    normals, nbr = _pca_normals(points, k)
    bar.update()

    rows = np.repeat(np.arange(n), k - 1)
    cols = nbr[:, 1:].ravel()
    weight = 1.0 - np.abs(np.einsum("ij,ij->i", normals[rows], normals[cols])) + 1e-9
    graph = scipy.sparse.coo_matrix((weight, (rows, cols)), shape=(n, n)).tocsr()
    graph = graph.maximum(graph.T)
    tree_graph = scipy.sparse.csgraph.minimum_spanning_tree(graph)
    tree_graph = tree_graph.maximum(tree_graph.T)
    num_comp, comp = scipy.sparse.csgraph.connected_components(tree_graph, directed=False)
    bar.update()
    centroid = points.mean(axis=0)
    far = np.linalg.norm(points - centroid, axis=1)
    sign = [0.0] * n
    for c in range(num_comp):
        members = np.flatnonzero(comp == c)
        root = members[np.argmax(far[members])]
        order, pred = scipy.sparse.csgraph.breadth_first_order(
            tree_graph, root, directed=False, return_predecessors=True)
        sign[root] = 1.0 if normals[root] @ (points[root] - centroid) >= 0 else -1.0
        agree = np.where(np.einsum("ij,ij->i", normals[order[1:]],
                                   normals[pred[order[1:]]]) >= 0, 1.0, -1.0)
        # A node's sign is its parent's times the agreement of the two: walk in BFS order.
        for node, parent, a in zip(order[1:].tolist(), pred[order[1:]].tolist(), agree.tolist()):
            sign[node] = sign[parent] * a
    bar.update()
    bar.close()
    return normals * np.asarray(sign)[:, None]
