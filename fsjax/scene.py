"""The object in simulation: a collision model that keeps concavities, and the MJCF scene.

MJX collides a mesh as its convex hull, which fills every concavity of the object (the bunny's
ears, a cup's inside).  The model used here is a union of S spheres, each tangent to the object's
surface at one point of the (possibly noisy, partial) point cloud and lying inside it: the
"shrinking ball" construction of the medial axis, run on the oriented point cloud.  Why spheres
(numbers in ``experiments/results/collision_models.md``, script ``experiments/collision_models.py``):

- they follow concavities (a sphere's radius shrinks until it touches no other cloud point);
- they need only points with outward normals, so a noisy partial cloud works like a mesh;
- a sphere against a capsule, box or sphere is a closed-form distance, both in MJX (no GJK/EPA)
  and in the kinematic closing of :mod:`fsjax.realisation`, which uses the same spheres;
- their surface error is measured and bounded (mean and worst distance to the mesh, both ways).

The object is one free body with the paper's assumptions: the centre of mass is the centroid of
the point cloud (Sec. I), the friction coefficient mu is known (the prepared problem owns it and
passes it here), and its inertia is that of a solid box of the cloud's bounding box (axes of the
object frame) with the stated mass.  Everything is built once per object on the host and
cached on disk (:func:`object_model`).
"""

from __future__ import annotations

import dataclasses
import hashlib
from pathlib import Path
from typing import Optional

import mujoco
import numpy as np
from scipy.spatial import cKDTree

from fsjax._cache import cache_dir, cache_key
from fsjax.pointcloud import denoise

__all__ = [
    "ObjectSettings",
    "ObjectModel",
    "SceneSettings",
    "fit_spheres",
    "object_model",
    "scene_spec",
    "scene_model",
    "union_sdf",
]


@dataclasses.dataclass(frozen=True)
class ObjectSettings:
    """How the object's collision model and body are built.

    The sphere model: ``num_spheres`` centres, placed first by farthest-point sampling of the
    cloud (half of them) and then greedily where the union's surface is farthest from the cloud.
    """

    num_spheres: int = 384  # S, spheres in the union
    max_radius: float = 0.05  # m, cap of a sphere's radius (a partial cloud has no far side)
    min_radius: float = 0.002  # m, floor (noise and thin shells)
    exclude: float = 0.001  # m, cloud points this close to a sphere's tangent point are ignored
    shrink_iters: int = 24  # iterations of the shrinking-ball radius update
    neighbours: int = 24  # cloud points tested per shrinking-ball iteration
    max_points: int = 20000  # a larger cloud is subsampled (deterministically) before fitting
    mass: float = 0.1  # kg, object mass (DexGraspBench's 100 g)
    # neighbours of the tangent-plane projection that smooths a noisy scan before the fit
    # (pointcloud.denoise); 0: none.  Sensor noise otherwise puts the spheres' surface off
    # the planned contacts (experiments/results/scan_model_check_cpu_2026-12-16.log).
    denoise: int = 0


@dataclasses.dataclass(frozen=True)
class ObjectModel:
    """An object ready for simulation: sphere union plus rigid-body properties (object frame)."""

    name: str
    centres: np.ndarray  # (S, 3) sphere centres, m
    radii: np.ndarray  # (S,) sphere radii, m
    com: np.ndarray  # (3,) centre of mass = centroid of the cloud
    inertia: np.ndarray  # (3,) principal moments about com, axes of the object frame, kg m^2
    mass: float
    mu: float
    extent: np.ndarray  # (3,) axis-aligned bounding box size of the cloud, m
    radius: float  # max distance of a cloud point from com, m
    mesh_vertices: Optional[np.ndarray] = None  # (V, 3) visual mesh, object frame, or None
    mesh_faces: Optional[np.ndarray] = None  # (F, 3) int
    scale: float = 1.0  # the scale applied to the object's file coordinates (for the record)

    @property
    def num_spheres(self) -> int:
        return int(self.radii.shape[0])


def union_sdf(query: np.ndarray, centres: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """Signed distance of query points (Q, 3) to the union of spheres (exact outside the union).

    Negative inside.  Inside, the value is the depth below the deepest-reaching sphere's surface,
    a lower bound on the depth below the union's surface (exact where one sphere covers).
    """
    tree = cKDTree(centres)
    k = min(len(radii), 32)
    dist, idx = tree.query(query, k=k)
    dist = np.atleast_2d(dist.T).T if k == 1 else dist
    idx = np.atleast_2d(idx.T).T if k == 1 else idx
    # the nearest centres do not always give the smallest |q-c|-r; 32 neighbours of a union
    # whose radii vary by < 10x cover it in practice; the exact check is a dense fallback.
    d = dist - radii[idx]
    best = d.min(axis=1)
    if len(radii) > k:
        far_bound = dist[:, -1] - radii.max()
        todo = np.nonzero(far_bound < best)[0]
        if todo.size:
            full = np.linalg.norm(query[todo, None, :] - centres[None], axis=-1) - radii[None]
            best[todo] = full.min(axis=1)
    return best


def _shrinking_ball(
    points: np.ndarray,
    normals: np.ndarray,
    tree: cKDTree,
    seeds: np.ndarray,
    settings: ObjectSettings,
) -> np.ndarray:
    """Radius of the largest ball tangent at each seed (inside, along -normal) with no cloud point.

    A ball with centre p - r n (n the outward normal at p) passes through a cloud point q when
    r = |q - p|^2 / (2 (p - q) . n); the radius shrinks to the smallest such r over the cloud
    points inside the ball, until none is inside.  Points within ``settings.exclude`` of p are
    ignored (they are p's own noisy neighbourhood).
    """
    p = points[seeds]
    n = normals[seeds]
    r = np.full(len(seeds), settings.max_radius)
    k = min(settings.neighbours, len(points))
    for _ in range(settings.shrink_iters):
        c = p - r[:, None] * n
        dist, idx = tree.query(c, k=k)
        dist = dist.reshape(len(seeds), k)
        idx = idx.reshape(len(seeds), k)
        q = points[idx]  # (s, k, 3)
        qp = q - p[:, None, :]
        far_from_p = np.linalg.norm(qp, axis=-1) > settings.exclude
        inside = (dist < r[:, None] * (1.0 - 1e-6)) & far_from_p
        below = -np.einsum("skc,sc->sk", qp, n)  # (p - q) . n
        with np.errstate(divide="ignore", invalid="ignore"):
            r_through = np.einsum("skc,skc->sk", qp, qp) / (2.0 * below)
        r_through = np.where(inside & (below > 0), r_through, np.inf)
        # a point inside the ball but above p's tangent plane cannot be cleared by shrinking
        # along n; halve the radius then (it only happens at sharp edges and in noise).
        r_halve = np.where(inside & (below <= 0), 0.5 * r[:, None], np.inf)
        r_new = np.minimum(r, np.minimum(r_through.min(axis=1), r_halve.min(axis=1)))
        r_new = np.maximum(r_new, settings.min_radius)
        if np.allclose(r_new, r):
            break
        r = r_new
    return r


def _farthest_points(points: np.ndarray, count: int, start: int = 0) -> np.ndarray:
    """Indices of ``count`` points chosen by farthest-point sampling (deterministic)."""
    chosen = np.empty(count, dtype=np.int64)
    chosen[0] = start
    d = np.linalg.norm(points - points[start], axis=1)
    for i in range(1, count):
        chosen[i] = int(np.argmax(d))
        d = np.minimum(d, np.linalg.norm(points - points[chosen[i]], axis=1))
    return chosen


def fit_spheres(
    points: np.ndarray, normals: np.ndarray, settings: ObjectSettings = ObjectSettings()
) -> tuple[np.ndarray, np.ndarray]:
    """Fit a union of spheres, tangent to the cloud from inside, to an oriented point cloud.

    Args:
        points: (N, 3) surface points.
        normals: (N, 3) OUTWARD unit normals.
        settings: sphere count and radius limits.

    Returns:
        centres (S, 3) and radii (S,), float64.

    Raises:
        ValueError: on malformed input or too few points for the requested spheres.
    """
    points = np.asarray(points, dtype=np.float64)
    normals = np.asarray(normals, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or normals.shape != points.shape:
        raise ValueError(f"points and normals must both be (N, 3), got {points.shape}, {normals.shape}")
    if not (np.isfinite(points).all() and np.isfinite(normals).all()):
        raise ValueError("points/normals contain non-finite values")
    norm = np.linalg.norm(normals, axis=1)
    if np.any(np.abs(norm - 1.0) > 1e-3):
        raise ValueError("normals must be unit vectors")
    count = settings.num_spheres
    if count < 1 or len(points) < 2 * count:
        raise ValueError(f"need at least 2*num_spheres={2 * count} points, got {len(points)}")
    if len(points) > settings.max_points:
        keep = np.random.default_rng(0).choice(len(points), settings.max_points, replace=False)
        points, normals = points[np.sort(keep)], normals[np.sort(keep)]
    tree = cKDTree(points)
    centroid = points.mean(axis=0)
    first = int(np.argmax(np.linalg.norm(points - centroid, axis=1)))
    seeds = list(_farthest_points(points, max(1, count // 2), start=first))
    radii = list(_shrinking_ball(points, normals, tree, np.asarray(seeds), settings))
    # Greedy refinement: add spheres where the union's surface is farthest from the cloud,
    # in small rounds, spread over the worst region by farthest-point sampling among the worst.
    rounds = 8
    while len(seeds) < count:
        seed_arr = np.asarray(seeds)
        centres = points[seed_arr] - np.asarray(radii)[:, None] * normals[seed_arr]
        err = np.abs(union_sdf(points, centres, np.asarray(radii)))
        err[seed_arr] = -1.0
        add = min(count - len(seeds), max(1, count // (2 * rounds)))
        worst = np.argsort(-err)[: max(add * 8, add)]
        pick = worst[_farthest_points(points[worst], add, start=0)]
        seeds.extend(int(i) for i in pick)
        radii.extend(_shrinking_ball(points, normals, tree, pick, settings))
    seed_arr = np.asarray(seeds)
    radii_arr = np.asarray(radii)
    centres = points[seed_arr] - radii_arr[:, None] * normals[seed_arr]
    return centres, radii_arr


def _box_inertia(mass: float, extent: np.ndarray) -> np.ndarray:
    """Principal moments of a solid box of the given size (axes of the object frame)."""
    a, b, c = extent
    return mass / 12.0 * np.array([b * b + c * c, a * a + c * c, a * a + b * b])


def object_model(
    points: np.ndarray,
    normals: np.ndarray,
    *,
    name: str = "",
    settings: ObjectSettings = ObjectSettings(),
    mu: float,
    mesh=None,
    scale: float = 1.0,
    use_cache: bool = True,
) -> ObjectModel:
    """Build (or load from the cache) the simulation model of an object from its oriented cloud.

    Args:
        points: (N, 3) cloud in the object frame (m).
        normals: (N, 3) outward unit normals.
        name: object name (kept in the model and the saved scene).
        settings: collision model and body settings.
        mu: the Coulomb friction coefficient of its surface (the problem's).
        mesh: optional ``trimesh.Trimesh`` in the same frame, used only for drawing.
        use_cache: read/write the sphere fit under the fsjax cache folder.

    Returns:
        an :class:`ObjectModel`.
    """
    points = np.asarray(points, dtype=np.float64)
    normals = np.asarray(normals, dtype=np.float64)
    if settings.mass <= 0 or not mu > 0:
        raise ValueError(f"mass and mu must be positive, got {settings.mass}, {mu}")
    if settings.denoise < 0:
        raise ValueError(f"ObjectSettings.denoise must be >= 0, got {settings.denoise}")
    digest = hashlib.sha256(points.tobytes() + normals.tobytes()).hexdigest()[:16]
    fields = dataclasses.asdict(settings)
    if not settings.denoise:
        del fields["denoise"]  # the key of a fit without it, as before the field existed
    key = cache_key(kind="spheres-v1", cloud=digest, settings=fields)
    path = cache_dir("objects") / f"{key}.npz" if use_cache else None
    if path is not None and path.exists():
        with np.load(path) as f:
            centres, radii = f["centres"], f["radii"]
    else:
        fit = denoise(points, normals, settings.denoise) if settings.denoise else points
        centres, radii = fit_spheres(fit, normals, settings)
        if path is not None:
            tmp = path.with_suffix(".tmp.npz")
            np.savez(tmp, centres=centres, radii=radii)
            tmp.replace(path)
    com = points.mean(axis=0)
    extent = points.max(axis=0) - points.min(axis=0)
    verts = faces = None
    if mesh is not None:
        verts = np.asarray(mesh.vertices, dtype=np.float64)
        faces = np.asarray(mesh.faces, dtype=np.int32)
    return ObjectModel(
        name=name,
        centres=centres,
        radii=radii,
        com=com,
        inertia=_box_inertia(settings.mass, extent),
        mass=float(settings.mass),
        mu=float(mu),
        extent=extent,
        radius=float(np.linalg.norm(points - com, axis=1).max()),
        mesh_vertices=verts,
        mesh_faces=faces,
        scale=float(scale),
    )


def _write_mesh_obj(path: Path, vertices: np.ndarray, faces: np.ndarray) -> None:
    """Write a triangle mesh as a Wavefront OBJ (MuJoCo reads it as a mesh asset)."""
    with open(path, "w") as f:
        f.write("# fsjax object mesh (object frame, metres)\n")
        np.savetxt(f, vertices, fmt="v %.7f %.7f %.7f")
        np.savetxt(f, faces + 1, fmt="f %d %d %d")


@dataclasses.dataclass(frozen=True)
class SceneSettings:
    """Simulation options of the hand + object scene (the dynamic test, :mod:`fsjax.dynamic`).

    DexGraspBench's force-closure protocol (``src/util/hand_util.py`` there): a 4 ms step, no
    gravity, elliptic friction cones with impratio 10, condim 4 (sliding and torsional
    friction) and the same friction on every geom, stiff hand geoms (``hand_solref``,
    ``hand_solimp``: large forces at small penetration) against an object with MuJoCo's
    default contact softness; the contact mixes the two (no geom has priority).  MJX and
    plain MuJoCo read the same compiled model, and the saved scene is it.
    """

    timestep: float = 0.004  # s
    gravity: bool = False  # the test applies one body weight along +-x, +-y, +-z instead
    cone: str = "elliptic"  # friction cone model: "elliptic" or "pyramidal"
    impratio: float = 10.0  # frictional-to-normal impedance ratio (less slip under load)
    condim: int = 4  # contact dimensionality: 3 sliding, 4 also torsional friction
    torsional_friction: float = 0.005  # m, torsional coefficient: a pad's contact patch radius
    hand_solref: tuple = (0.005, 1.0)  # time constant (s) and damping ratio of the hand's geoms
    hand_solimp: tuple = (0.5, 0.99, 1e-4)  # their impedance: dmin, dmax, width (m)
    # MuJoCo's defaults: at 20 / 8 plain MuJoCo's Newton solve stops unconverged under load and
    # ejects objects that MJX (and MuJoCo at 100 / 50) hold; both stop early at the tolerance.
    solver_iterations: int = 100  # Newton iterations
    ls_iterations: int = 50  # line search iterations
    # MJX: nearest sphere-box pairs collided per step (-1: all); at 48 MJX dropped grasps that
    # plain MuJoCo (every pair) holds (experiments/results/mjx_pairs.md)
    max_geom_pairs: int = 96
    max_contact_points: int = 24  # MJX: deepest contacts kept per step (-1: all)
    draw_mesh: bool = True  # add the object's mesh as a visual-only geom (if the model has one)


_CONES = {"elliptic": mujoco.mjtCone.mjCONE_ELLIPTIC, "pyramidal": mujoco.mjtCone.mjCONE_PYRAMIDAL}


def scene_spec(hand, obj: ObjectModel, settings: SceneSettings = SceneSettings(), mesh_file: str = ""):
    """The MJCF scene as an ``mujoco.MjSpec``: the hand (its base a mocap body) and the object.

    The object is the free body ``object`` at the origin of the object frame, with the sphere
    union as its collision geoms (``object_sphere_i``; contype 2, conaffinity 1), and an explicit inertial: mass, centre of mass at the cloud centroid, box
    inertia (:class:`ObjectModel`).  The hand keeps its MJCF, its root body becomes a mocap body
    (moved with ``mocap_pos`` / ``mocap_quat``); its geoms get contype 1, conaffinity 2, so the
    hand collides with the object but not with itself.  Every geom has the object's friction
    coefficient mu and the settings' condim (SceneSettings).

    Args:
        hand: an :class:`fsjax.hand.Hand`.
        obj: the object model.
        settings: simulation options.
        mesh_file: if given (and ``settings.draw_mesh``), a mesh file name (relative to the
            saved scene) drawn as the object's visual geom.
    """
    spec = mujoco.MjSpec.from_file(str(hand.mjcf_path))
    spec.modelname = f"fsjax_{hand.name}_{obj.name or 'object'}"
    spec.option.timestep = settings.timestep
    spec.option.gravity = [0.0, 0.0, -9.81] if settings.gravity else [0.0, 0.0, 0.0]
    spec.option.iterations = settings.solver_iterations
    spec.option.ls_iterations = settings.ls_iterations
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    if settings.cone not in _CONES:
        raise ValueError(f"cone must be one of {sorted(_CONES)}, got {settings.cone!r}")
    spec.option.cone = _CONES[settings.cone]
    spec.option.impratio = float(settings.impratio)
    root = spec.worldbody.first_body()
    root.mocap = True
    friction = [float(obj.mu), float(settings.torsional_friction), 0.0001]
    for g in spec.geoms:
        g.contype = 1
        g.conaffinity = 2
        g.condim = int(settings.condim)
        g.friction = friction
        g.solref = [float(x) for x in settings.hand_solref]
        g.solimp = [float(x) for x in settings.hand_solimp] + [0.5, 2.0]
    body = spec.worldbody.add_body(name="object")
    body.add_freejoint(name="object_free")
    body.explicitinertial = True
    body.mass = float(obj.mass)
    body.ipos = [float(x) for x in obj.com]
    body.inertia = [float(x) for x in obj.inertia]
    for i, (c, r) in enumerate(zip(obj.centres, obj.radii)):
        body.add_geom(name=f"object_sphere_{i}", type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[float(r), 0, 0],
                      pos=[float(x) for x in c], contype=2, conaffinity=1, condim=int(settings.condim),
                      friction=friction, rgba=[0.9, 0.6, 0.3, 0.35], group=3)
    if mesh_file and settings.draw_mesh:
        spec.add_mesh(name="object_mesh", file=mesh_file)
        body.add_geom(name="object_visual", type=mujoco.mjtGeom.mjGEOM_MESH, meshname="object_mesh",
                      contype=0, conaffinity=0, group=1, density=0, rgba=[0.85, 0.8, 0.7, 1.0])
    if settings.max_geom_pairs >= 0:
        spec.add_numeric(name="max_geom_pairs", data=[float(settings.max_geom_pairs)])
    if settings.max_contact_points >= 0:
        spec.add_numeric(name="max_contact_points", data=[float(settings.max_contact_points)])
    return spec


def scene_model(hand, obj: ObjectModel, settings: SceneSettings = SceneSettings()) -> mujoco.MjModel:
    """The compiled scene (collision spheres only, no mesh asset)."""
    return scene_spec(hand, obj, settings).compile()
