"""How far the object model bends the surface normal: sphere unions, coacd pieces, the cloud.

Realisation closes the fingertip pads onto the object model and reads the contact normal off
it; the dynamic test collides the same model in MJX.  This script measures, for each bundled
object and each candidate model, against the mesh (the truth):

1. Point error.  For area-uniform samples of the mesh (with their face normals): the angle
   between the true normal and the model's normal at the model-surface point nearest the
   sample (a sphere union: the radial direction of the sphere whose exposed surface is
   nearest; convex pieces: the normal of the nearest exposed face; the cloud: the nearest
   cloud point's normal), and the distance between the surfaces both ways.  Also on
   "contact-like" samples only: those within r1 / 2 of an accepted fingertip unit at r1.
2. Pad error.  A Barrett distal pad (a box of the hand's pad size) laid on an accepted unit at
   r1, tilted by 0, 10 or 20 degrees about a random tangent axis, pushed along the unit's
   normal until it first touches the model (plain MuJoCo collision, bisection): the angle
   between the contact normal MuJoCo reports and the mesh normal at the contact point.  This
   is the normal realisation and the dynamic test actually see.  "cloud" reads the normal of
   the cloud point nearest the contact found on the S = 192 union instead.
3. Cost.  Geoms, vertices, fit time, and plain MuJoCo ``mj_collision`` / ``mj_step`` time of
   the Barrett hand scene (hand half closed around the object), with the MJX collision
   function each hand-object pair goes through.

Candidates: :func:`fsjax.scene.fit_spheres` unions (S and max radius below), a coacd convex
decomposition of the mesh (pieces decimated to at most 64 hull vertices, MJX's advice), and the
cloud itself.  Results: ``experiments/results/object_normals.{json,md}``.

Usage: ``python experiments/object_normals.py [--objects cup spoon] [--out DIR]``
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import platform
import time
from datetime import datetime, timezone
from pathlib import Path

import mujoco
import numpy as np
import trimesh
from scipy.spatial import cKDTree

import provenance  # noqa: E402  (experiments/provenance.py)
from fsjax import OBJECTS, fingertip_space, load_mesh, load_object
from fsjax._cache import cache_dir, cache_key
from fsjax.fingertip import resolve_radius
from fsjax.hand import barrett
from fsjax.pointcloud import sample_surface
from fsjax.scene import ObjectSettings, SceneSettings, fit_spheres, object_model, scene_spec, union_sdf


@dataclasses.dataclass(frozen=True)
class Settings:
    """What is measured; the defaults are the recorded run."""

    objects: tuple[str, ...] = OBJECTS
    # (S, max radius m, exclude m) of ObjectSettings; the library default is (192, 0.05, 0.004)
    spheres: tuple[tuple[int, float, float], ...] = (
        (192, 0.05, 0.004), (384, 0.05, 0.004), (768, 0.05, 0.004), (384, 0.02, 0.004),
        (192, 0.05, 0.001), (384, 0.05, 0.001))
    coacd_thresholds: tuple[float, ...] = (0.1,)  # concavity threshold, every object
    coacd_fine: float = 0.05  # a second threshold, only on the objects named next (cost)
    coacd_fine_objects: tuple[str, ...] = ("milk_box", "waschmittel")  # coacd takes < 30 s on them
    coacd_max_hull_vertices: int = 64  # decimation cap per piece
    test_points: int = 5000  # mesh samples of the point error
    reference_points: int = 200_000  # dense mesh samples (model -> mesh distance, true normals)
    model_points: int = 100_000  # samples of a model's exposed surface
    contact_radius: str = "r1"  # units whose neighbourhood counts as contact-like
    pad_units: int = 150  # units per object of the pad test
    pad_tilts_deg: tuple[float, ...] = (0.0, 10.0, 20.0)
    bisection: int = 18  # pad approach steps (resolution 25 mm / 2^18 ~ 0.1 um)
    step_repeats: int = 300  # mj_step / mj_collision calls timed
    seed: int = 1


# ----------------------------------------------------------------------------------------
# Models: a nearest-surface query, exposed-surface samples, MuJoCo geoms
# ----------------------------------------------------------------------------------------


def _union_sdf(q, centres, radii, chunk=20000):
    """:func:`fsjax.scene.union_sdf` in chunks (its dense fallback is (Q, S) wide)."""
    return np.concatenate([union_sdf(q[lo:lo + chunk], centres, radii) for lo in range(0, len(q), chunk)])


def _fibonacci_sphere(n: int) -> np.ndarray:
    k = np.arange(n) + 0.5
    phi = np.arccos(1.0 - 2.0 * k / n)
    theta = np.pi * (1.0 + 5.0 ** 0.5) * k
    return np.stack([np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)], axis=1)


@dataclasses.dataclass(frozen=True, eq=False)
class Spheres:
    centres: np.ndarray  # (S, 3)
    radii: np.ndarray  # (S,)

    def _signed(self, q):
        return np.linalg.norm(q[:, None] - self.centres[None], axis=-1) - self.radii[None]

    def nearest(self, q: np.ndarray, chunk: int = 1000):
        """Nearest exposed surface point of the union and its outward normal, per query."""
        pts, nrm = np.empty_like(q), np.empty_like(q)
        for lo in range(0, len(q), chunk):
            x = q[lo:lo + chunk]
            d = self._signed(x)  # (Q, S)
            order = np.argsort(np.abs(d), axis=1)[:, :8]  # spheres by |distance to their surface|
            outside = d.min(axis=1) >= 0.0
            order[outside, 0] = d[outside].argmin(axis=1)  # outside: the nearest sphere is exact
            chosen = np.full(len(x), -1)
            for j in range(order.shape[1]):
                todo = np.nonzero(chosen < 0)[0]
                if not todo.size:
                    break
                i = order[todo, j]
                u = x[todo] - self.centres[i]
                u /= np.maximum(np.linalg.norm(u, axis=1, keepdims=True), 1e-15)
                p = self.centres[i] + self.radii[i, None] * u
                exposed = (self._signed(p).min(axis=1) >= -1e-9) | outside[todo]
                chosen[todo[exposed]] = i[exposed]
            chosen = np.where(chosen < 0, order[:, 0], chosen)  # on an intersection circle
            u = x - self.centres[chosen]
            u /= np.maximum(np.linalg.norm(u, axis=1, keepdims=True), 1e-15)
            pts[lo:lo + chunk] = self.centres[chosen] + self.radii[chosen, None] * u
            nrm[lo:lo + chunk] = u
        return pts, nrm

    def distance(self, q):
        return np.abs(_union_sdf(q, self.centres, self.radii))

    def surface(self, count: int):
        """Samples of the union's boundary (those inside no other sphere), about area-uniform."""
        share = self.radii ** 2 / np.sum(self.radii ** 2)
        per = np.maximum(np.round(share * count / 0.6).astype(int), 20)  # ~40% lie inside others
        pts = np.concatenate([c + r * _fibonacci_sphere(n) for c, r, n in zip(self.centres, self.radii, per)])
        return pts[_union_sdf(pts, self.centres, self.radii) > -1e-9]

    def add_geoms(self, body, **geom):
        for i, (c, r) in enumerate(zip(self.centres, self.radii)):
            body.add_geom(name=f"object_sphere_{i}", type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[float(r), 0, 0],
                          pos=[float(x) for x in c], **geom)

    @property
    def mjx_pair(self):
        return "sphere-box: sphere_convex (6 box faces, 1 contact)"


@dataclasses.dataclass(frozen=True, eq=False)
class Pieces:
    """Convex pieces (outward hulls); the exposed surface is sampled once at build."""

    hulls: tuple  # trimesh.Trimesh, convex, outward
    samples: np.ndarray  # (M, 3) exposed surface samples
    sample_normals: np.ndarray  # (M, 3) their face normals
    spacing: float  # typical sample spacing, m

    @staticmethod
    def build(parts, count: int, seed: int) -> "Pieces":
        hulls = tuple(trimesh.convex.convex_hull(np.asarray(v, np.float64)) for v, _ in parts)
        area = np.array([h.area for h in hulls])
        pts, nrm, own = [], [], []
        for j, (h, a) in enumerate(zip(hulls, area)):
            p, n = sample_surface(h, max(int(count * a / area.sum()), 10), seed=seed + j)
            pts.append(p), nrm.append(n), own.append(np.full(len(p), j))
        pts, nrm, own = np.concatenate(pts), np.concatenate(nrm), np.concatenate(own)
        inside = np.zeros(len(pts), bool)
        for j, h in enumerate(hulls):
            lo, hi = h.bounds
            cand = np.nonzero(np.all((pts >= lo) & (pts <= hi), axis=1) & (own != j))[0]
            if cand.size:
                offsets = np.einsum("fi,fi->f", h.face_normals, h.triangles[:, 0])
                depth = (pts[cand] @ h.face_normals.T - offsets).max(axis=1)
                inside[cand[depth < -1e-5]] = True
        keep = ~inside
        spacing = float(np.sqrt(area.sum() / len(pts)))
        return Pieces(hulls, pts[keep], nrm[keep], spacing)

    def nearest(self, q):
        d, i = cKDTree(self.samples).query(q)
        return self.samples[i], self.sample_normals[i]

    def distance(self, q):
        return _surface_distance(q, self.samples, self.sample_normals, self.spacing)

    def surface(self, count: int):
        take = np.random.default_rng(0).choice(len(self.samples), min(count, len(self.samples)), replace=False)
        return self.samples[take]

    def add_geoms(self, body, spec, **geom):
        for j, h in enumerate(self.hulls):
            spec.add_mesh(name=f"piece_{j}", uservert=h.vertices.ravel().tolist(), userface=h.faces.ravel().tolist())
            body.add_geom(name=f"object_piece_{j}", type=mujoco.mjtGeom.mjGEOM_MESH, meshname=f"piece_{j}", **geom)

    @property
    def mjx_pair(self):
        return "box-mesh: convex_convex (SAT over faces and edge pairs, 4 contacts)"


def _surface_distance(q, samples, normals, spacing):
    """Distance to a surface given by dense samples with face normals: the distance to the
    nearest sample's face plane where the foot is near that sample, else to the sample."""
    d, i = cKDTree(samples).query(q)
    v = q - samples[i]
    along = np.einsum("qi,qi->q", v, normals[i])
    across = np.linalg.norm(v - along[:, None] * normals[i], axis=1)
    return np.where(across < 2.0 * spacing, np.abs(along), d)


def coacd_pieces(name: str, mesh, threshold: float, max_vertices: int):
    """coacd's decomposition of the mesh, cached on disk (it takes seconds to minutes)."""
    import coacd

    digest = hashlib.sha256(np.asarray(mesh.vertices).tobytes() + np.asarray(mesh.faces).tobytes()).hexdigest()[:16]
    key = cache_key(kind="coacd", mesh=digest, threshold=threshold, max_vertices=max_vertices,
                    version=getattr(coacd, "__version__", "?"))
    path = cache_dir("coacd") / f"{name}-{key}.npz"
    if path.exists():
        with np.load(path) as f:
            n = int(f["count"])
            return [(f[f"v{j}"], f[f"f{j}"]) for j in range(n)], float(f["seconds"])
    coacd.set_log_level("error")
    t = time.perf_counter()
    parts = coacd.run_coacd(coacd.Mesh(np.asarray(mesh.vertices), np.asarray(mesh.faces)), threshold=threshold,
                            decimate=True, max_ch_vertex=max_vertices, seed=0)
    seconds = time.perf_counter() - t
    arrays = {f"v{j}": np.asarray(v) for j, (v, _) in enumerate(parts)}
    arrays.update({f"f{j}": np.asarray(f) for j, (_, f) in enumerate(parts)})
    np.savez(path, count=len(parts), seconds=seconds, **arrays)
    return [(np.asarray(v), np.asarray(f)) for v, f in parts], seconds


# ----------------------------------------------------------------------------------------
# Measurements
# ----------------------------------------------------------------------------------------


def _angle_deg(a, b):
    return np.degrees(np.arccos(np.clip(np.einsum("qi,qi->q", a, b), -1.0, 1.0)))


def _stats(values, which=("median", "p90", "p99")):
    values = np.asarray(values, np.float64)
    out = {}
    for w in which:
        if not values.size:
            out[w] = float("nan")
        elif w == "mean":
            out[w] = float(values.mean())
        elif w == "median":
            out[w] = float(np.median(values))
        else:
            out[w] = float(np.percentile(values, float(w[1:])))
    return out


def point_errors(model, test_pts, test_nrm, contact_like, ref_pts, ref_nrm, ref_spacing, count):
    """Normal error (deg) at the nearest model-surface point; distances (mm) both ways."""
    _, n_model = model.nearest(test_pts)
    angle = _angle_deg(n_model, test_nrm)
    out = {"normal_deg": _stats(angle), "normal_contact_deg": _stats(angle[contact_like])}
    if not hasattr(model, "surface"):  # the cloud: points, no surface
        return out
    out["mesh_to_model_mm"] = _stats(model.distance(test_pts) * 1e3, ("mean", "p95"))
    surf = model.surface(count)
    out["model_to_mesh_mm"] = _stats(_surface_distance(surf, ref_pts, ref_nrm, ref_spacing) * 1e3, ("mean", "p95"))
    return out


@dataclasses.dataclass(frozen=True, eq=False)
class Cloud:
    """The oriented cloud as a 'model': the nearest cloud point and its normal."""

    points: np.ndarray
    normals: np.ndarray

    def nearest(self, q):
        _, i = cKDTree(self.points).query(q)
        return self.points[i], self.normals[i]


def _pad_spec(model, pad_half):
    """World-fixed object geoms and a free pad box; they collide only with each other."""
    spec = mujoco.MjSpec()
    spec.option.gravity = [0.0, 0.0, 0.0]
    geom = dict(contype=2, conaffinity=1, condim=3)
    if isinstance(model, Pieces):
        model.add_geoms(spec.worldbody, spec, **geom)
    else:
        model.add_geoms(spec.worldbody, **geom)
    pad = spec.worldbody.add_body(name="pad")
    pad.add_freejoint()
    pad.add_geom(name="pad", type=mujoco.mjtGeom.mjGEOM_BOX, size=[float(x) for x in pad_half], contype=1,
                 conaffinity=2, condim=3)
    return spec.compile()


def _frame(n, tilt, rng):
    """A pad frame whose z axis is n tilted by ``tilt`` about a random tangent axis, spun randomly."""
    a = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(n, a)
    phi = rng.uniform(0, 2 * np.pi)
    axis = np.cos(phi) * a + np.sin(phi) * b
    z = np.cos(tilt) * n + np.sin(tilt) * np.cross(axis, n)
    x = np.cross(z, [1.0, 0.0, 0.0] if abs(z[0]) < 0.9 else [0.0, 1.0, 0.0])
    x /= np.linalg.norm(x)
    spin = rng.uniform(0, 2 * np.pi)
    y = np.cross(z, x)
    x, y = np.cos(spin) * x + np.sin(spin) * y, -np.sin(spin) * x + np.cos(spin) * y
    return np.stack([x, y, z], axis=1)  # columns: pad axes in the object frame


def pad_contacts(mj, units_pos, units_nrm, tilts, pad_half, bisection, seed):
    """First contact of a tilted pad pushed along each unit's normal: point and outward normal.

    Returns positions (T, U, 3), normals (T, U, 3) (NaN where the pad touches at the start
    height or never), for T tilts and U units.
    """
    d = mujoco.MjData(mj)
    pad_id = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_GEOM, "pad")
    rng = np.random.default_rng(seed)
    T, U = len(tilts), len(units_pos)
    pos, nrm = np.full((T, U, 3), np.nan), np.full((T, U, 3), np.nan)
    quat = np.empty(4)
    for t, tilt in enumerate(tilts):
        for u in range(U):
            p, n = units_pos[u], units_nrm[u]
            rot = _frame(n, np.radians(tilt), rng)
            mujoco.mju_mat2Quat(quat, rot.ravel())
            d.qpos[3:7] = quat

            def touch(h):
                d.qpos[:3] = p + h * n + pad_half[2] * rot[:, 2]
                mujoco.mj_kinematics(mj, d)
                mujoco.mj_collision(mj, d)
                return d.ncon > 0

            hi, lo = 0.02, -0.005
            if touch(hi) or not touch(lo):
                continue
            for _ in range(bisection):
                mid = 0.5 * (hi + lo)
                hi, lo = (hi, mid) if touch(mid) else (mid, lo)
            touch(lo)
            c = min(d.contact[: d.ncon], key=lambda c: c.dist)
            normal = np.array(c.frame[:3])  # from geom1 to geom2
            normal = -normal if c.geom1 == pad_id else normal  # outward: object -> pad
            pos[t, u], nrm[t, u] = c.pos, normal
    return pos, nrm


def pad_errors(contacts, ref_tree, ref_nrm, cloud: Cloud | None = None):
    """Angle (deg) between the reported normal and the mesh normal at the contact point."""
    pos, nrm = contacts
    out = {}
    for t in range(pos.shape[0]):
        ok = np.isfinite(pos[t, :, 0])
        _, i = ref_tree.query(pos[t, ok])
        n = cloud.nearest(pos[t, ok])[1] if cloud is not None else nrm[t, ok]
        out[t] = {"count": int(ok.sum()), **_stats(_angle_deg(n, ref_nrm[i]), ("median", "p90"))}
    return out


def _place_hand(m, d, com, extent):
    """Hand base below the object's bottom, fingers half closed, spread 0 (same pose every model)."""
    d.mocap_pos[0] = com - np.array([0.0, 0.0, 0.5 * extent[2] + 0.03])
    d.ctrl[:] = np.where(np.arange(m.nu) == 0, 0.0, 0.8)


def step_cost(hand, obj, model, repeats):
    """Plain MuJoCo time of mj_collision and mj_step (us) in the Barrett scene, and contacts."""
    spec = scene_spec(hand, obj, SceneSettings(draw_mesh=False))
    body = spec.body("object")
    for g in list(body.geoms):
        spec.delete(g)
    geom = dict(contype=2, conaffinity=1, condim=3, priority=1, friction=[obj.mu, 0.005, 0.0001])
    if isinstance(model, Pieces):
        model.add_geoms(body, spec, **geom)
    else:
        model.add_geoms(body, **geom)
    m = spec.compile()
    d = mujoco.MjData(m)
    _place_hand(m, d, obj.com, obj.extent)
    for _ in range(200):  # let the fingers close onto the object
        mujoco.mj_step(m, d)
    t = time.perf_counter()
    for _ in range(repeats):
        mujoco.mj_collision(m, d)
    collision_us = (time.perf_counter() - t) / repeats * 1e6
    t = time.perf_counter()
    for _ in range(repeats):
        mujoco.mj_step(m, d)
    step_us = (time.perf_counter() - t) / repeats * 1e6
    return {"mj_collision_us": collision_us, "mj_step_us": step_us, "ncon": int(d.ncon), "ngeom_object": int(
        np.sum(m.geom_bodyid == mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "object")))}


# ----------------------------------------------------------------------------------------
# One object
# ----------------------------------------------------------------------------------------


def measure_object(name: str, s: Settings, hand) -> list[dict]:
    mesh = load_mesh(name)
    cloud = load_object(name)
    obj = object_model(cloud.points, cloud.normals, name=name)  # body properties for the scene
    test_pts, test_nrm = sample_surface(mesh, s.test_points, seed=s.seed)
    ref_pts, ref_nrm = sample_surface(mesh, s.reference_points, seed=s.seed + 1)
    ref_tree = cKDTree(ref_pts)
    ref_spacing = float(np.sqrt(mesh.area / s.reference_points))
    r1 = resolve_radius(s.contact_radius)
    space = fingertip_space(cloud, s.contact_radius)
    d, i = cKDTree(space.positions).query(test_pts)
    contact_like = (d < 0.5 * r1) & (np.einsum("qi,qi->q", space.normals[i], test_nrm) > 0.0)
    pick = np.random.default_rng(s.seed).permutation(len(space.positions))[: s.pad_units]
    units_pos, units_nrm = space.positions[pick], space.normals[pick]
    pad_half = hand.model.geom_size[mujoco.mj_name2id(hand.model, mujoco.mjtObj.mjOBJ_GEOM, "pad_0")].copy()
    base = {"object": name, "test_points": s.test_points, "contact_like_points": int(contact_like.sum()),
            "units_r1": int(len(space.positions)), "pad_units": int(len(pick))}

    models = []
    for count, max_radius, exclude in s.spheres:
        t = time.perf_counter()
        c, r = fit_spheres(cloud.points, cloud.normals,
                           ObjectSettings(num_spheres=count, max_radius=max_radius, exclude=exclude))
        fit_s = time.perf_counter() - t
        models.append((f"spheres S={count}, r<={max_radius * 1e3:.0f} mm, excl {exclude * 1e3:g} mm", Spheres(c, r),
                       {"geoms": count, "fit_s": fit_s, "radius_median_mm": float(np.median(r) * 1e3)}))
    thresholds = list(s.coacd_thresholds) + ([s.coacd_fine] if name in s.coacd_fine_objects else [])
    for th in thresholds:
        parts, seconds = coacd_pieces(name, mesh, th, s.coacd_max_hull_vertices)
        pieces = Pieces.build(parts, s.model_points, s.seed)
        models.append((f"coacd t={th:g}", pieces, {
            "geoms": len(parts), "fit_s": seconds,
            "vertices_total": int(sum(len(h.vertices) for h in pieces.hulls)),
            "vertices_max": int(max(len(h.vertices) for h in pieces.hulls)),
            "faces_total": int(sum(len(h.faces) for h in pieces.hulls)),
            "volume_excess": float(sum(h.volume for h in pieces.hulls) / mesh.volume - 1.0) if mesh.is_watertight
            else float("nan")}))

    rows = []
    first_contacts = None
    for label, model, extra in models:
        t = time.perf_counter()
        row = {**base, "model": label, **extra,
               **point_errors(model, test_pts, test_nrm, contact_like, ref_pts, ref_nrm, ref_spacing, s.model_points)}
        contacts = pad_contacts(_pad_spec(model, pad_half), units_pos, units_nrm, s.pad_tilts_deg, pad_half,
                                s.bisection, s.seed)
        if first_contacts is None:
            first_contacts = contacts
        row["pad_deg"] = {f"{tilt:g}": v for tilt, v in zip(s.pad_tilts_deg,
                                                            pad_errors(contacts, ref_tree, ref_nrm).values())}
        row["mjx_pair"] = model.mjx_pair
        row.update(step_cost(hand, obj, model, s.step_repeats))
        row["measure_s"] = time.perf_counter() - t
        rows.append(row)
        print(json.dumps(row), flush=True)
    cloud_model = Cloud(cloud.points, cloud.normals)
    row = {**base, "model": "cloud normals (nearest point)", "geoms": 0,
           **point_errors(cloud_model, test_pts, test_nrm, contact_like, ref_pts, ref_nrm, ref_spacing, 0)}
    row["mesh_to_cloud_mm"] = _stats(cKDTree(cloud.points).query(test_pts)[0] * 1e3, ("mean", "p95"))
    row["pad_deg"] = {f"{tilt:g}": v for tilt, v in zip(
        s.pad_tilts_deg, pad_errors(first_contacts, ref_tree, ref_nrm, cloud_model).values())}
    row["pad_note"] = f"cloud normal at the contact found on '{models[0][0]}'"
    rows.append(row)
    print(json.dumps(row), flush=True)
    return rows


# ----------------------------------------------------------------------------------------
# Report
# ----------------------------------------------------------------------------------------


def _fmt(x, digits=1):
    return "–" if x is None or not np.isfinite(x) else f"{x:.{digits}f}"


def tables(rows, s: Settings) -> str:
    lines = []
    tilts = [f"{t:g}" for t in s.pad_tilts_deg]
    head = ("| model | geoms (verts) | normal ° med / p90 / p99 | contact-like ° med / p90 | "
            + " | ".join(f"pad {t}° med / p90" for t in tilts)
            + " | pad n | mesh→model mm mean / p95 | model→mesh mm mean / p95 | fit s | mj_collision µs | mj_step µs |")
    sep = "|" + "---|" * (head.count("|") - 1)
    for name in dict.fromkeys(r["object"] for r in rows):
        rs = [r for r in rows if r["object"] == name]
        r0 = rs[0]
        lines += ["", f"### {name}", "",
                  f"{r0['test_points']} mesh samples, {r0['contact_like_points']} contact-like (within r1/2 of "
                  f"one of {r0['units_r1']} units at r1); pad test on {r0['pad_units']} units.", "", head, sep]
        for r in rs:
            n, c = r["normal_deg"], r["normal_contact_deg"]
            geoms = str(r["geoms"]) + (f" ({r['vertices_total']})" if "vertices_total" in r else "")
            pads = " | ".join(f"{_fmt(r['pad_deg'][t]['median'])} / {_fmt(r['pad_deg'][t]['p90'])}" for t in tilts)
            a = r.get("mesh_to_model_mm") or r.get("mesh_to_cloud_mm")
            b = r.get("model_to_mesh_mm")
            lines.append(
                f"| {r['model']} | {geoms} | {_fmt(n['median'])} / {_fmt(n['p90'])} / {_fmt(n['p99'])} | "
                f"{_fmt(c['median'])} / {_fmt(c['p90'])} | {pads} | {min(v['count'] for v in r['pad_deg'].values())} | "
                f"{_fmt(a['mean'], 2)} / {_fmt(a['p95'], 2)} | "
                + (f"{_fmt(b['mean'], 2)} / {_fmt(b['p95'], 2)}" if b else "–")
                + f" | {_fmt(r.get('fit_s'))} | {_fmt(r.get('mj_collision_us'), 0)} | {_fmt(r.get('mj_step_us'), 0)} |")
    return "\n".join(lines) + "\n"


def write_report(out: Path, result: dict, s: Settings) -> None:
    """Replace the generated part of the note (between the markers), keeping the prose."""
    path = out / "object_normals.md"
    begin, end = "<!-- tables: generated by experiments/object_normals.py -->", "<!-- /tables -->"
    meta = result["meta"]
    body = (f"{begin}\n\nRun of {meta['date']}, commit {meta['commit']}, {meta['cpu']}, MuJoCo {meta['mujoco']}, "
            f"coacd {meta['coacd']}.\n" + tables(result["rows"], s) + f"\n{end}")
    text = path.read_text() if path.exists() else f"# Object model normals\n\n{begin}\n{end}\n"
    head, _, rest = text.partition(begin)
    _, _, tail = rest.partition(end)
    path.write_text(head + body + tail)
    print(f"wrote {path}")


def run(s: Settings, out: Path) -> dict:
    from importlib.metadata import version

    hand = barrett()
    rows = []
    for name in s.objects:
        t = time.perf_counter()
        rows += measure_object(name, s, hand)
        print(f"{name}: {time.perf_counter() - t:.0f} s", flush=True)
    meta = {"date": datetime.now(timezone.utc).isoformat(timespec="seconds"),
            "commit": provenance.commit("experiments/object_normals.py", "fsjax"),
            "cpu": platform.processor() or platform.machine(), "mujoco": mujoco.__version__,
            "coacd": version("coacd"), "settings": dataclasses.asdict(s)}
    result = {"meta": meta, "rows": rows}
    provenance.write_json(out, "object_normals.json", result)
    write_report(out, result, s)
    return result


def main(argv=None):
    import argparse

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--objects", nargs="*", default=list(OBJECTS))
    ap.add_argument("--out", default="experiments/results")
    args = ap.parse_args(argv)
    run(Settings(objects=tuple(args.objects)), Path(args.out))


if __name__ == "__main__":
    main()
