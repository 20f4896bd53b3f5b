"""The plain-MuJoCo dynamic test as a per-step ``mj_step`` loop: the reference of
``tests/test_dynamic.py`` and the baseline of ``experiments/bench_dynamic_rollout.py``."""

import mujoco
import numpy as np

from fsjax import dynamic as D


def reference_mujoco(ds, hand_pos, hand_quat, qpos_pregrasp, ctrl_pregrasp, ctrl_grasp, ctrl_squeeze, *,
                     early_stop: bool = False):
    """The protocol literally: every direction reset and squeezed again, one ``mj_step`` at a
    time, every hold run to its end (so a dropped object's largest travel is comparable too);
    ``early_stop`` ends a hold once the object is 10 x the displacement limit away, as the
    library's loop did before ``mujoco.rollout`` (the baseline of
    ``experiments/bench_dynamic_rollout.py``)."""
    m = ds.model
    _, _, nh = ds.settings.steps(m.opt.timestep)
    C = len(hand_pos)
    disp = np.zeros((C, len(D.DIRECTIONS)))
    rot = np.zeros((C, len(D.DIRECTIONS)))
    settle = np.zeros(C)
    d = mujoco.MjData(m)
    ob, oadr = ds.object_body, ds.object_qpos_adr
    for c in range(C):
        schedule = ds.control_schedule(ctrl_pregrasp[c], ctrl_grasp[c], ctrl_squeeze[c])
        for k, direction in enumerate(D.DIRECTIONS):
            start = D.squeeze_mujoco(ds, d, hand_pos[c], hand_quat[c], qpos_pregrasp[c], ctrl_pregrasp[c], schedule)
            com0 = d.xipos[ob].copy()
            quat0 = d.qpos[oadr + 3:oadr + 7].copy()
            settle[c] = np.linalg.norm(com0 - start)
            d.xfrc_applied[ob, :3] = ds.load * direction
            dmax = rmax = 0.0
            for _ in range(nh):
                mujoco.mj_step(m, d)
                q = d.qpos[oadr + 3:oadr + 7]
                dot = abs(float(q @ quat0)) / (np.linalg.norm(q) * np.linalg.norm(quat0))
                dmax = max(dmax, float(np.linalg.norm(d.xipos[ob] - com0)))
                rmax = max(rmax, 2.0 * float(np.arccos(np.clip(dot, 0.0, 1.0))))
                if early_stop and (not np.isfinite(dmax) or dmax > 10 * ds.settings.max_displacement):
                    dmax = dmax if np.isfinite(dmax) else np.inf
                    break
            disp[c, k], rot[c, k] = dmax, rmax
    return disp, rot, settle
