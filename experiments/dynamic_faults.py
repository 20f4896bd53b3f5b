"""The two faults of the dynamic test found on 2026-12-16, measured on a saved batch.

    python experiments/dynamic_faults.py out/demo/grasps

1. MJX places a mocap body's children from the body's model pose: the hand's geoms against
   plain MuJoCo's, with the base pose in ``mocap_pos``/``mocap_quat`` only (before) and also in
   the model's ``body_pos``/``body_quat`` (the kernel now).
2. Plain MuJoCo's Newton solve at 20 / 8 iterations (before) against 100 / 50 (now): the
   verdicts of every simulated grasp of the batch.
Writes ``dynamic_faults.json``.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import jax
import mujoco
import numpy as np
from mujoco import mjx

import provenance  # experiments/provenance.py

from fsjax import dynamic as D


def geom_offsets(ds, g, rows) -> dict:
    """Largest |geom position| difference (m) between MJX and MuJoCo over the grasps' pre-grasp states."""
    m = ds.model
    mx = mjx.put_model(m)
    body = int(np.flatnonzero(m.body_mocapid >= 0)[0])
    fwd = jax.jit(mjx.forward)
    d = mujoco.MjData(m)
    worst = {"mocap_only": 0.0, "mocap_and_model_pose": 0.0}
    for c in rows:
        mujoco.mj_resetData(m, d)
        d.qpos[ds.hand_qpos_adr] = g["qpos_pregrasp"][c]
        d.mocap_pos[0], d.mocap_quat[0] = g["hand_pos"][c], g["hand_quat"][c]
        mujoco.mj_forward(m, d)
        for name, model in (("mocap_only", mx),
                            ("mocap_and_model_pose", mx.replace(body_pos=mx.body_pos.at[body].set(g["hand_pos"][c]),
                                                                body_quat=mx.body_quat.at[body].set(g["hand_quat"][c])))):
            dx = fwd(model, mjx.put_data(m, d))
            worst[name] = max(worst[name], float(np.abs(np.asarray(dx.geom_xpos) - d.geom_xpos).max()))
    return worst


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("folder", type=Path)
    ap.add_argument("--out", type=Path, default=Path("experiments/results"))
    args = ap.parse_args(argv)
    ds, g = D.load_saved(args.folder)
    rows = np.flatnonzero(np.isfinite(g["displacement"]))
    states = {k: g[k][rows] for k in D._STATE_KEYS}
    result = dict(experiment="dynamic_faults", date=time.strftime("%Y-%m-%d"), commit=provenance.commit(),
                  device="cpu (plain MuJoCo, MJX kinematics)", folder=str(args.folder), grasps=int(rows.size),
                  geom_offset_m=geom_offsets(ds, g, rows[:8]))
    for it, ls in ((20, 8), (100, 50)):
        m = mujoco.MjModel.from_xml_path(str(args.folder / "scene.xml"))
        m.opt.iterations, m.opt.ls_iterations = it, ls
        d_, r_, _ = D._run(dataclasses.replace(ds, model=m), states, False)
        result[f"mujoco_{it}_{ls}_stable_pct"] = 100.0 * float(D._verdict(ds.settings, d_, r_).mean())
    provenance.write_json(args.out, "dynamic_faults.json", result)
    print(result)


if __name__ == "__main__":
    main()
