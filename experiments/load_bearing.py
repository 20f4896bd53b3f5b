"""Load bearing against the dynamic test, on saved batches (`fsjax synthesize --out DIR`).

    python experiments/load_bearing.py calibrate DIR [DIR ...]   # threshold table
    python experiments/load_bearing.py trace DIR ROW[,ROW ...]   # per-direction replay
    python experiments/load_bearing.py torque DIR [DIR ...]      # Q(ρ) against it

``calibrate``: for the accepted grasps of each batch, the exact force resistance of the realised
contacts (``fsjax.quality.force_resistance_exact``) against the dynamic verdict, and for a few
thresholds how many grasps are kept and how many of those held.  ``trace``: replays grasps in
plain MuJoCo direction by direction and prints, per pad, the contacts' normal and tangential
force at the squeeze and when the object first passes the displacement limit.  The numbers of
``torque``: Spearman correlation of the planned contacts' Q at several torque scales ρ with
their force resistance.  The numbers of ``experiments/results/load_bearing.md`` came from these.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import mujoco
import numpy as np

from fsjax import dynamic, pointcloud, quality

THRESHOLDS = (0.0, 0.05, 0.075, 0.1)


def calibrate(folders) -> None:
    resistance, held = [], []
    for folder in folders:
        with np.load(Path(folder) / "grasps.npz", allow_pickle=True) as z:
            acc = np.flatnonzero(z["accepted"])
            com = pointcloud.load_object(str(z["object_name"])).centroid
            r = quality.force_resistance_exact(z["contacts"][acc], z["contact_normals"][acc], center=com,
                                               mu=float(z["friction"]))
            resistance.append(r)
            held.append(np.asarray(z["dynamic_stable"][acc], bool))
            for i, ri, h in sorted(zip(acc, r, held[-1]), key=lambda t: t[1]):
                print(f"{folder} grasp {i}: resistance {ri:.3f} held {bool(h)}")
    r, h = np.concatenate(resistance), np.concatenate(held)
    print(f"{r.size} accepted, {int(h.sum())} held")
    threshold_table(r, h)


def threshold_table(resistance, held, thresholds=THRESHOLDS, indent: str = "") -> None:
    """For each least force resistance: the grasps kept, how many of them held, and the holding
    grasps lost."""
    print(f"{indent}threshold  kept  held among kept  holding grasps lost")
    for t in thresholds:
        keep = resistance >= t
        print(f"{indent}{t:9.3f} {int(keep.sum()):5d} {int(held[keep].sum()):5d} ({100 * held[keep].mean():.1f} %) "
              f"{int((held & ~keep).sum()):5d}")


def torque(folders) -> None:
    from scipy.stats import spearmanr

    for folder in folders:
        with np.load(Path(folder) / "grasps.npz", allow_pickle=True) as z:
            cloud = pointcloud.load_object(str(z["object_name"]))
            p, n, mu = z["positions"], z["normals"], float(z["friction"])
        r = quality.force_resistance_exact(p, n, center=cloud.centroid, mu=mu)
        print(f"{folder}: object radius {cloud.radius:.3f} m, {len(p)} planned grasps")
        for rho in (cloud.radius, 0.1, 0.05, 0.03, 0.02, 0.01):
            q = quality.l1_quality_exact(p, n, center=cloud.centroid, mu=mu, radius=rho)
            print(f"  rho {rho:.3f} m: Spearman(Q, resistance) {spearmanr(q, r)[0]:.3f}")


def pad_forces(m, d, body) -> dict:
    """{hand geom: (contacts, normal force N, tangential force N)} of the object's contacts now."""
    out = {}
    f = np.zeros(6)
    for i in range(d.ncon):
        c = d.contact[i]
        if body not in (m.geom_bodyid[c.geom1], m.geom_bodyid[c.geom2]):
            continue
        other = c.geom2 if m.geom_bodyid[c.geom1] == body else c.geom1
        mujoco.mj_contactForce(m, d, i, f)  # contact frame: the normal force first
        name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, other)
        n, fn, ft = out.get(name, (0, 0.0, 0.0))
        out[name] = (n + 1, fn + float(f[0]), ft + float(np.linalg.norm(f[1:3])))
    return out


def trace(folder, rows) -> None:
    ds, g = dynamic.load_saved(folder)
    m, s = ds.model, ds.settings
    d = mujoco.MjData(m)
    _, _, hold = s.steps(m.opt.timestep)
    body = ds.object_body
    for c in rows:
        print(f"grasp {c}")
        schedule = ds.control_schedule(g["ctrl_pregrasp"][c], g["ctrl_grasp"][c], g["ctrl_squeeze"][c])
        for k, direction in enumerate(dynamic.DIRECTIONS):
            start = dynamic.squeeze_mujoco(ds, d, g["hand_pos"][c], g["hand_quat"][c], g["qpos_pregrasp"][c],
                                           g["ctrl_pregrasp"][c], schedule)
            com0 = d.xipos[body].copy()
            if k == 0:
                print(f"  settle {1e3 * np.linalg.norm(com0 - start):.1f} mm; at the squeeze { {k: (n, round(fn, 2), round(ft, 2)) for k, (n, fn, ft) in pad_forces(m, d, body).items()} }")
            d.xfrc_applied[body, :3] = ds.load * direction
            for t in range(hold):
                mujoco.mj_step(m, d)
                if np.linalg.norm(d.xipos[body] - com0) > s.max_displacement:
                    print(f"  load {direction.astype(int)}: past the limit at {t * m.opt.timestep:.3f} s, "
                          f"touching { {k: (n, round(fn, 2), round(ft, 2)) for k, (n, fn, ft) in pad_forces(m, d, body).items()} }")
                    break
            else:
                print(f"  load {direction.astype(int)}: held, {1e3 * np.linalg.norm(d.xipos[body] - com0):.1f} mm")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="command", required=True)
    sub.add_parser("calibrate").add_argument("folders", nargs="+")
    t = sub.add_parser("trace")
    t.add_argument("folder")
    t.add_argument("rows")
    sub.add_parser("torque").add_argument("folders", nargs="+")
    args = ap.parse_args(argv)
    if args.command == "calibrate":
        calibrate(args.folders)
    elif args.command == "torque":
        torque(args.folders)
    else:
        trace(args.folder, [int(r) for r in args.rows.split(",")])


if __name__ == "__main__":
    main()
