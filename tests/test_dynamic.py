"""The plain-MuJoCo dynamic test (``mujoco.rollout``) against a per-step ``mj_step`` loop."""

import dataclasses

import mujoco
import numpy as np
import pytest

from fsjax import dynamic as D
from fsjax.hand import barrett

from cases import make_dynamic_case
from dynamic_reference import reference_mujoco

TOL = 1e-9  # float64 on both sides; only the centre of mass is computed differently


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


def test_settle_is_the_tests_approach_and_squeeze(case):
    ds, args = case
    _, _, settle = D.dynamic_test_mujoco(ds, *args, threads=2)
    np.testing.assert_array_equal(D.settle_mujoco(ds, *args, threads=2), settle)
    assert settle[1] == 0.0 < settle[0]  # the open hand never touches the block; the grasp moves it a little
