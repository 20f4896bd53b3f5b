"""The plain-MuJoCo dynamic test (``mujoco.rollout``) against a per-step ``mj_step`` loop."""

import dataclasses

import mujoco
import numpy as np
import pytest

from fsjax import dynamic as D
from fsjax.hand import barrett

from cases import make_dynamic_case

TOL = 1e-9  # float64 on both sides; only the centre of mass is computed differently


def reference_mujoco(ds, hand_pos, hand_quat, qpos_pregrasp, ctrl_pregrasp, ctrl_grasp, ctrl_squeeze):
    """The protocol literally: every direction reset and squeezed again, one ``mj_step`` at a
    time, every hold run to its end (so a dropped object's largest travel is comparable too)."""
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
            disp[c, k], rot[c, k] = dmax, rmax
    return disp, rot, settle


@pytest.fixture(scope="module")
def case():
    rz, ds, b = make_dynamic_case(barrett())
    r = b.realised
    # the held grasp, the open hand, and the held grasp half opened (a weaker grip)
    hand_qpos = np.stack([r["hand_qpos"][0], r["hand_qpos"][1], 0.5 * r["hand_qpos"][0]])
    states = ds.targets(hand_qpos)
    states.update(hand_pos=r["hand_pos"][:3], hand_quat=r["hand_quat"][:3])
    return ds, [np.asarray(states[k], np.float64) for k in D._STATE_KEYS]


def test_object_com_is_mujocos_xipos(case):
    ds, args = case
    d = mujoco.MjData(ds.model)
    rng = np.random.default_rng(0)
    d.qpos[ds.object_qpos_adr:ds.object_qpos_adr + 3] = rng.normal(size=3)
    d.qpos[ds.object_qpos_adr + 3:ds.object_qpos_adr + 7] = rng.normal(size=4)  # not normalised
    mujoco.mj_kinematics(ds.model, d)
    assert np.linalg.norm(ds.model.body_ipos[ds.object_body]) > 1e-3  # the offset is exercised
    np.testing.assert_allclose(D._object_com(ds, d.qpos.copy()), d.xipos[ds.object_body], rtol=0, atol=1e-14)


def test_rollout_equals_step_loop(case):
    ds, args = case
    ref = reference_mujoco(ds, *args)
    new = D.dynamic_test_mujoco(ds, *args, threads=2)
    for a, b in zip(new, ref):
        np.testing.assert_allclose(a, b, rtol=0, atol=TOL)
    stable = D._verdict(ds.settings, *ref[:2])
    assert stable[0] and not stable[1]  # one grasp holds, the open hand drops the block
    np.testing.assert_array_equal(D._verdict(ds.settings, *new[:2]), stable)


def test_threads_do_not_change_results(case):
    ds, args = case
    one = D.dynamic_test_mujoco(ds, *args, threads=1)
    two = D.dynamic_test_mujoco(ds, *args, threads=2)
    for a, b in zip(one, two):
        np.testing.assert_array_equal(a, b)
