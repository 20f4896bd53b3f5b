"""The object collision model (sphere union) and the MJCF scene."""

import mujoco
import numpy as np
import pytest
import trimesh

from fsjax.hand import barrett
from fsjax.scene import ObjectSettings, SceneSettings, fit_spheres, object_model, scene_model, union_sdf

TOL = 1e-9


def _sphere_cloud(n=2000, radius=0.03, centre=(0.0, 0.0, 0.1), seed=0):
    rng = np.random.default_rng(seed)
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return np.asarray(centre) + radius * u, u


def test_union_sdf_matches_brute_force():
    rng = np.random.default_rng(1)
    centres = rng.uniform(-0.05, 0.05, size=(80, 3))
    radii = rng.uniform(0.002, 0.02, size=80)
    q = rng.uniform(-0.08, 0.08, size=(500, 3))
    ref = (np.linalg.norm(q[:, None] - centres[None], axis=-1) - radii[None]).min(axis=1)
    np.testing.assert_allclose(union_sdf(q, centres, radii), ref, atol=TOL)


def test_fit_spheres_on_a_sphere_recovers_it():
    pts, nrm = _sphere_cloud()
    centres, radii = fit_spheres(pts, nrm, ObjectSettings(num_spheres=16, max_radius=0.05))
    # every sphere tangent from inside a ball of radius R is the ball itself (up to noise-free
    # sampling): the shrinking-ball radius is R and the centre is the ball's centre
    np.testing.assert_allclose(radii, 0.03, atol=2e-4)
    np.testing.assert_allclose(centres, np.tile([0.0, 0.0, 0.1], (16, 1)), atol=2e-4)


def _l_shape(n, seed):
    """Surface points/normals of an L-shaped solid (two boxes, the shared parts cut away)."""
    boxes = [((0.0, 0.0, 0.0), (0.04, 0.015, 0.015)), ((-0.025, 0.0, 0.025), (0.015, 0.015, 0.04))]
    pts, nrm = [], []
    for i, (c, h) in enumerate(boxes):
        m = trimesh.creation.box(extents=2 * np.asarray(h))
        m.apply_translation(c)
        p, fi = trimesh.sample.sample_surface_even(m, n, seed=seed + i)
        oc, oh = boxes[1 - i]
        inside = np.all(np.abs(p - np.asarray(oc)) <= np.asarray(oh) + 1e-9, axis=1)
        pts.append(p[~inside])
        nrm.append(m.face_normals[fi][~inside])
    return np.concatenate(pts), np.concatenate(nrm)


def test_fit_spheres_follows_a_concave_surface():
    pts, nrm = _l_shape(3000, 0)
    centres, radii = fit_spheres(pts, nrm, ObjectSettings(num_spheres=96, max_radius=0.05, exclude=0.002))
    test, _ = _l_shape(2000, 7)
    err = np.abs(union_sdf(test, centres, radii))
    assert err.mean() < 0.002
    # the inner corner (x > -0.01, z > 0.015) is empty space, which the convex hull would fill:
    # no sphere reaches into it
    corner = np.array([0.015, 0.0, 0.035])
    assert union_sdf(corner[None], centres, radii)[0] > 0.01


@pytest.mark.parametrize("bad", ["shape", "nan", "norm", "few"])
def test_fit_spheres_rejects_bad_input(bad):
    pts, nrm = _sphere_cloud(200)
    if bad == "shape":
        pts = pts[:, :2]
    elif bad == "nan":
        pts = pts.copy()
        pts[3, 1] = np.nan
    elif bad == "norm":
        nrm = nrm * 2.0
    with pytest.raises(ValueError):
        fit_spheres(pts, nrm, ObjectSettings(num_spheres=150 if bad == "few" else 8))


def test_scene_compiles_with_free_object_and_filtered_collisions():
    pts, nrm = _sphere_cloud(800)
    obj = object_model(pts, nrm, name="ball", settings=ObjectSettings(num_spheres=8, max_radius=0.05),
                       mu=0.7, use_cache=False)
    hand = barrett()
    settings = SceneSettings()
    m = scene_model(hand, obj, settings)
    ob = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "object")
    assert m.nmocap == 1 and m.body_mocapid[1] == 0  # the hand's root body is the mocap body
    assert m.nq == hand.num_joints + 7
    np.testing.assert_allclose(m.body_mass[ob], obj.mass)
    np.testing.assert_allclose(m.body_ipos[ob], pts.mean(axis=0), atol=1e-9)
    assert np.all(m.opt.gravity == 0)
    hand_geoms = m.geom_bodyid != ob
    ct, ca = m.geom_contype, m.geom_conaffinity
    # hand-object pairs collide, hand-hand and object-object pairs do not
    g_h, g_o = np.nonzero(hand_geoms)[0][0], np.nonzero(~hand_geoms)[0][0]
    assert (ct[g_h] & ca[g_o]) or (ct[g_o] & ca[g_h])
    assert not (ct[g_h] & ca[g_h]) and not (ct[g_o] & ca[g_o])
    # the protocol's options, the problem's mu on every geom, stiff hand geoms, mixed contacts
    assert m.opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC and m.opt.impratio == settings.impratio
    assert m.opt.timestep == settings.timestep
    np.testing.assert_allclose(m.geom_friction[:, 0], 0.7)
    np.testing.assert_allclose(m.geom_friction[:, 1], settings.torsional_friction)
    assert np.all(m.geom_condim == settings.condim) and np.all(m.geom_priority == 0)
    np.testing.assert_allclose(m.geom_solref[hand_geoms], np.tile(settings.hand_solref, (hand_geoms.sum(), 1)))
    d = mujoco.MjData(m)
    d.qpos[:] = m.qpos0
    g = int(np.nonzero(~hand_geoms)[0][0])
    d.qpos[-7:-4] = np.array([0.0, 0.0, 0.021]) - m.geom_pos[g]  # a sphere into the palm's wrist box
    mujoco.mj_forward(m, d)
    assert d.ncon > 0
    # the contact mixes the stiff hand geom and the object's default softness
    np.testing.assert_allclose(d.contact.solref[0], [(settings.hand_solref[0] + 0.02) / 2, 1.0])
