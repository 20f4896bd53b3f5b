"""Object collision models for MJX: fidelity against the mesh and simulation speed.

Compares, per object: the convex hull (what MJX makes of a mesh), unions of S spheres fitted
by :func:`fsjax.scene.fit_spheres` (the chosen model), and a shell of surface voxel boxes with
about as many boxes.  Fidelity: distances between the model's surface and the mesh's surface,
both ways (mesh -> model: where the model is too small or too big at the object's surface;
model -> mesh: bulges and hull-filled concavities), mean, 95th percentile and worst, in mm.
Also the same sphere fit from a noisy, partial cloud (1 mm noise, one side cut away).
Speed: plain MuJoCo ``mj_step`` (one thread) and MJX ``step`` (vmapped, jitted) of the Barrett
hand + object scene, holding the hand close around the object.

Usage: ``python experiments/collision_models.py --out experiments/results [--quick]``
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

import provenance  # noqa: E402  (experiments/provenance.py)
import trimesh
from scipy.spatial import cKDTree

from fsjax.hand import barrett
from fsjax.pointcloud import load_mesh, load_object
from fsjax.scene import ObjectModel, ObjectSettings, SceneSettings, fit_spheres, scene_spec, union_sdf


def surface_samples(mesh, n, seed):
    pts, _ = trimesh.sample.sample_surface(mesh, n, seed=seed)
    return np.asarray(pts)


def sphere_union_surface(centres, radii, per_sphere=200):
    """Points on the boundary of a union of spheres (those not inside another sphere)."""
    k = np.arange(per_sphere) + 0.5
    phi = np.arccos(1 - 2 * k / per_sphere)
    theta = np.pi * (1 + 5 ** 0.5) * k
    u = np.stack([np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)], 1)
    pts = (centres[:, None] + radii[:, None, None] * u[None]).reshape(-1, 3)
    sdf = union_sdf(pts, centres, radii)
    return pts[sdf > -1e-6]


def fidelity(mesh_pts, model_sdf, model_surface, mesh_tree):
    """Both-way surface distances (mm): mesh -> model via the model's SDF, model -> mesh."""
    a = np.abs(model_sdf(mesh_pts)) * 1e3
    b = mesh_tree.query(model_surface)[0] * 1e3
    return {
        "mesh_to_model_mean_mm": float(a.mean()), "mesh_to_model_p95_mm": float(np.percentile(a, 95)),
        "mesh_to_model_max_mm": float(a.max()),
        "model_to_mesh_mean_mm": float(b.mean()), "model_to_mesh_p95_mm": float(np.percentile(b, 95)),
        "model_to_mesh_max_mm": float(b.max()),
    }


def hull_model(mesh, seed: int = 3):
    hull = mesh.convex_hull
    normals, offsets = hull.face_normals, np.einsum("fi,fi->f", hull.face_normals, hull.triangles[:, 0])

    def sdf(q):  # exact for points inside a convex polytope, a lower bound outside
        return np.max(q @ normals.T - offsets, axis=1)

    surf = surface_samples(hull, 40000, seed)
    return hull, sdf, surf


def voxel_boxes(points, count, seed: int = 0):
    """A shell of equal cubes over the occupied surface voxels, edge chosen to give ~count."""
    lo, hi = points.min(0), points.max(0)
    edge = (hi - lo).max() / 4
    for _ in range(40):
        cells = np.unique(np.floor((points - lo) / edge).astype(int), axis=0)
        if len(cells) >= count:
            break
        edge *= 0.9
    centres = lo + (cells + 0.5) * edge
    half = edge / 2

    def sdf(q):
        tree = cKDTree(centres)
        _, idx = tree.query(q, k=min(8, len(centres)))
        d = np.abs(q[:, None] - centres[idx]) - half
        out = np.linalg.norm(np.maximum(d, 0), axis=-1) + np.minimum(d.max(-1), 0)
        return out.min(1)

    # box surface samples: points on faces not inside another box
    rng = np.random.default_rng(seed)
    u = rng.uniform(-1, 1, size=(len(centres), 60, 3))
    ax = rng.integers(0, 3, size=(len(centres), 60))
    np.put_along_axis(u, ax[..., None], np.sign(rng.uniform(-1, 1, size=(len(centres), 60, 1))), axis=2)
    pts = (centres[:, None] + half * u).reshape(-1, 3)
    surf = pts[sdf(pts) > -1e-9]
    return centres, half, sdf, surf


def partial_noisy(cloud_pts, cloud_nrm, rng, noise=0.001):
    """Cut away the third of the cloud with the largest x, add 1 mm Gaussian noise to points."""
    cut = np.quantile(cloud_pts[:, 0], 2 / 3)
    keep = cloud_pts[:, 0] < cut
    pts = cloud_pts[keep] + rng.normal(scale=noise, size=(keep.sum(), 3))
    return pts, cloud_nrm[keep]


def time_mujoco(model, steps):
    import mujoco

    d = mujoco.MjData(model)
    _place_hand(model, d)
    mujoco.mj_forward(model, d)
    t = time.perf_counter()
    for _ in range(steps):
        mujoco.mj_step(model, d)
    return steps / (time.perf_counter() - t), int(d.ncon)


def _place_hand(model, d, com=None):
    """Hand base below the object, fingers half closed (the same pose for every model)."""
    import mujoco

    oid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "object")
    c = model.body_ipos[oid] if com is None else com
    d.mocap_pos[0] = c - np.array([0.0, 0.0, 0.12])
    d.ctrl[:] = np.where(np.arange(model.nu) == 0, 0.0, 0.8)


def time_mjx(model, batch, steps):
    import jax
    import mujoco
    from mujoco import mjx

    m = mjx.put_model(model)
    d0 = mujoco.MjData(model)
    _place_hand(model, d0)
    d = mjx.put_data(model, d0)
    db = jax.tree_util.tree_map(lambda x: jax.numpy.broadcast_to(x, (batch,) + x.shape), d)

    @jax.jit
    def run(db):
        def body(dd, _):
            return jax.vmap(mjx.step, in_axes=(None, 0))(m, dd), None
        return jax.lax.scan(body, db, None, length=steps)[0]

    t = time.perf_counter()
    jax.block_until_ready(run(db))
    compile_s = time.perf_counter() - t
    t = time.perf_counter()
    jax.block_until_ready(run(db))
    return batch * steps / (time.perf_counter() - t), compile_s


def model_with_geoms(hand, obj_like, kind, payload):
    """Scene with the object's collision geoms replaced by ``kind`` (hull mesh or boxes)."""
    import mujoco

    spec = scene_spec(hand, obj_like, SceneSettings())
    body = spec.body("object")
    for g in list(body.geoms):
        spec.delete(g)
    if kind == "hull":
        hull = payload
        spec.add_mesh(name="hull", uservert=hull.vertices.ravel().tolist(), userface=hull.faces.ravel().tolist())
        body.add_geom(name="object_hull", type=mujoco.mjtGeom.mjGEOM_MESH, meshname="hull", contype=2,
                      conaffinity=1, condim=3, priority=1, friction=[obj_like.mu, 0.005, 0.0001])
    elif kind == "boxes":
        centres, half = payload
        for i, c in enumerate(centres):
            body.add_geom(name=f"object_box_{i}", type=mujoco.mjtGeom.mjGEOM_BOX, size=[half] * 3,
                          pos=c.tolist(), contype=2, conaffinity=1, condim=3, priority=1,
                          friction=[obj_like.mu, 0.005, 0.0001])
    return spec.compile()


def _obj_like(name, centres, radii, cloud):
    com = cloud.points.mean(0)
    ext = cloud.points.max(0) - cloud.points.min(0)
    return ObjectModel(name=name, centres=centres, radii=radii, com=com,
                       inertia=0.1 / 12 * np.array([ext[1] ** 2 + ext[2] ** 2, ext[0] ** 2 + ext[2] ** 2,
                                                    ext[0] ** 2 + ext[1] ** 2]),
                       mass=0.1, mu=0.5, extent=ext, radius=float(np.linalg.norm(cloud.points - com, axis=1).max()))


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="experiments/results")
    ap.add_argument("--quick", action="store_true", help="bunny only, fewer variants, tiny MJX batch")
    ap.add_argument("--objects", nargs="*", default=None)
    ap.add_argument("--hull-mjx", action="store_true", help="also time MJX on the convex hull (slow)")
    ap.add_argument("--seed", type=int, default=0,
                    help="seed of the noisy partial cloud and the boxes' samples; the surface samples use seed + 1..3")
    args = ap.parse_args()
    import jax

    objects = args.objects or (["bunny"] if args.quick else ["bunny", "cup", "plane"])
    counts = [64, 192] if args.quick else [64, 128, 192, 256, 512]
    mjx_batch, mjx_steps = (16, 20)
    hand = barrett()
    rows = []
    for name in objects:
        mesh = load_mesh(name)
        cloud = load_object(name)
        mesh_pts = surface_samples(mesh, 30000, args.seed + 1)
        dense = surface_samples(mesh, 300000, args.seed + 2)
        tree = cKDTree(dense)
        # convex hull
        hull, hsdf, hsurf = hull_model(mesh, args.seed + 3)
        r = {"object": name, "model": "convex hull", "geoms": 1, "hull_vertices": int(len(hull.vertices)),
             "fit_s": 0.0, **fidelity(mesh_pts, hsdf, hsurf, tree)}
        ol = _obj_like(name, np.zeros((1, 3)), np.ones(1) * 0.01, cloud)
        mm = model_with_geoms(hand, ol, "hull", hull)
        r["mj_steps_per_s"], r["ncon"] = time_mujoco(mm, 2000)
        if name == objects[0] and args.hull_mjx:
            # 1.5k hull vertices: MJX steps at ~4/s on the CPU, so only on request
            r["mjx_steps_per_s"], r["mjx_compile_s"] = time_mjx(mm, mjx_batch, mjx_steps)
        rows.append(r)
        print(r)
        for S in counts:
            t = time.perf_counter()
            centres, radii = fit_spheres(cloud.points, cloud.normals, ObjectSettings(num_spheres=S))
            fit_s = time.perf_counter() - t
            r = {"object": name, "model": f"spheres S={S}", "geoms": S, "fit_s": fit_s,
                 "radius_min_mm": float(radii.min() * 1e3), "radius_median_mm": float(np.median(radii) * 1e3),
                 **fidelity(mesh_pts, lambda q: union_sdf(q, centres, radii),
                            sphere_union_surface(centres, radii), tree)}
            ol = _obj_like(name, centres, radii, cloud)
            mm = scene_spec(hand, ol, SceneSettings()).compile()
            r["mj_steps_per_s"], r["ncon"] = time_mujoco(mm, 2000)
            if name == objects[0] and S == 192:
                r["mjx_steps_per_s"], r["mjx_compile_s"] = time_mjx(mm, mjx_batch, mjx_steps)
                full = scene_spec(hand, ol, SceneSettings(max_geom_pairs=-1, max_contact_points=-1)).compile()
                r["mjx_all_pairs_steps_per_s"], r["mjx_all_pairs_compile_s"] = time_mjx(full, mjx_batch, mjx_steps)
            rows.append(r)
            print(r)
            if S == 192:
                rng = np.random.default_rng(args.seed)
                pts, nrm = partial_noisy(cloud.points, cloud.normals, rng)
                c2, r2 = fit_spheres(pts, nrm, ObjectSettings(num_spheres=S))
                keep = mesh_pts[:, 0] < np.quantile(cloud.points[:, 0], 2 / 3)  # the seen part
                r = {"object": name, "model": f"spheres S={S}, noisy partial cloud (seen part)", "geoms": S,
                     **fidelity(mesh_pts[keep], lambda q: union_sdf(q, c2, r2),
                                sphere_union_surface(c2, r2), tree)}
                rows.append(r)
                print(r)
        centres, half, bsdf, bsurf = voxel_boxes(cloud.points, 192, args.seed)
        r = {"object": name, "model": f"surface voxel boxes ({len(centres)}, edge {2 * half * 1e3:.1f} mm)",
             "geoms": int(len(centres)), **fidelity(mesh_pts, bsdf, bsurf, tree)}
        mm = model_with_geoms(hand, _obj_like(name, np.zeros((1, 3)), np.ones(1), cloud), "boxes", (centres, half))
        r["mj_steps_per_s"], r["ncon"] = time_mujoco(mm, 2000)
        if name == objects[0]:
            r["mjx_steps_per_s"], r["mjx_compile_s"] = time_mjx(mm, mjx_batch, mjx_steps)
        rows.append(r)
        print(r)

    dev = jax.devices()[0]
    commit = provenance.commit()
    meta = {"platform": dev.platform, "device": str(dev.device_kind), "cpu": platform.processor() or platform.machine(),
            "commit": commit, "date": datetime.now(timezone.utc).isoformat(timespec="seconds"),
            "mjx_batch": mjx_batch, "mjx_steps": mjx_steps, "quick": args.quick, "seed": args.seed}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / f"collision_models_{dev.platform}.json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=1))
    print(f"\n{'object':8s} {'model':52s} {'m->M mean/p95/max mm':>22s} {'M->m mean/p95/max mm':>22s} {'mj st/s':>8s} {'mjx st/s':>9s}")
    for r in rows:
        a = f"{r['mesh_to_model_mean_mm']:.2f}/{r['mesh_to_model_p95_mm']:.1f}/{r['mesh_to_model_max_mm']:.1f}"
        b = f"{r['model_to_mesh_mean_mm']:.2f}/{r['model_to_mesh_p95_mm']:.1f}/{r['model_to_mesh_max_mm']:.1f}"
        print(f"{r['object']:8s} {r['model']:52s} {a:>22s} {b:>22s} {r.get('mj_steps_per_s', float('nan')):8.0f} "
              f"{r.get('mjx_steps_per_s', float('nan')):9.0f}")


if __name__ == "__main__":
    main()
