"""fsjax.hand: the Barrett MJCF, the nominal coupling and the JAX fingertip kinematics."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from fsjax.hand import BARRETT_MJCF, barrett, synthetic_hand

FK_TOL_F64 = 1e-6  # the tolerance, float64 JAX vs C MuJoCo (double)
FK_TOL_F32 = 2e-6  # float32 JAX vs C MuJoCo: a few ulps of ~0.2 m positions / unit normals

HANDS = {"barrett": barrett, "synthetic_2": lambda: synthetic_hand(2),
         "synthetic_4": lambda: synthetic_hand(4)}


def mujoco_sites(hand, qpos):
    """Reference: C MuJoCo mj_kinematics site positions and z-axes, (K,3) each."""
    m = hand.model
    d = mujoco.MjData(m)
    d.qpos[:] = qpos
    mujoco.mj_kinematics(m, d)
    ids = [m.site(n).id for n in hand.site_names]
    return d.site_xpos[ids].copy(), d.site_xmat[ids].reshape(-1, 3, 3)[:, :, 2].copy()


def random_q(hand, n, seed=0):
    return np.random.default_rng(seed).uniform(hand.lower, hand.upper, (n, hand.num_actuated))


@pytest.mark.parametrize("name", list(HANDS))
def test_fingertip_poses_match_mujoco_float64(name):
    hand = HANDS[name]()
    qs = random_q(hand, 64, seed=1)
    qs[0] = hand.lower
    qs[1] = hand.upper
    with jax.enable_x64(True):
        fk = jax.jit(jax.vmap(hand.fingertip_poses))
        pos, nrm = fk(jnp.asarray(qs, jnp.float64))
        assert pos.dtype == jnp.float64
        for i, q in enumerate(qs):
            p_ref, n_ref = mujoco_sites(hand, np.asarray(hand.qpos(q)))
            np.testing.assert_allclose(pos[i], p_ref, atol=FK_TOL_F64, rtol=0)
            np.testing.assert_allclose(nrm[i], n_ref, atol=FK_TOL_F64, rtol=0)


@pytest.mark.parametrize("name", list(HANDS))
def test_fingertip_poses_float32_shapes_and_units(name):
    hand = HANDS[name]()
    qs = random_q(hand, 32, seed=2)
    pos, nrm = jax.jit(jax.vmap(hand.fingertip_poses))(jnp.asarray(qs, jnp.float32))
    k = hand.num_fingers
    assert pos.shape == (32, k, 3) and nrm.shape == (32, k, 3) and pos.dtype == jnp.float32
    assert np.all(np.isfinite(pos)) and np.all(np.isfinite(nrm))
    np.testing.assert_allclose(np.linalg.norm(nrm, axis=-1), 1.0, atol=1e-6)
    for i in range(0, 32, 4):
        p_ref, n_ref = mujoco_sites(hand, hand.coupling @ qs[i])
        np.testing.assert_allclose(pos[i], p_ref, atol=FK_TOL_F32, rtol=0)
        np.testing.assert_allclose(nrm[i], n_ref, atol=FK_TOL_F32, rtol=0)


def test_breakaway_qpos_is_independent():
    """fingertip_poses_qpos takes any distal angle (TorqueSwitch breakaway), not only q/3."""
    hand = barrett()
    qpos = np.array(hand.qpos(np.array([0.3, 0.9, 0.5, 1.2])))
    qpos[hand.joint_names.index("f0_dist")] = 0.8  # distal kept closing
    with jax.enable_x64(True):
        pos, nrm = hand.fingertip_poses_qpos(jnp.asarray(qpos))
    p_ref, n_ref = mujoco_sites(hand, qpos)
    np.testing.assert_allclose(pos, p_ref, atol=FK_TOL_F64)
    np.testing.assert_allclose(nrm, n_ref, atol=FK_TOL_F64)


def test_jit_equals_eager_and_vmap_equals_loop():
    hand = barrett()
    qs = random_q(hand, 3, seed=3).astype(np.float32)
    batched = jax.vmap(hand.fingertip_poses)(jnp.asarray(qs))
    for i, q in enumerate(qs):
        eager = hand.fingertip_poses(q)
        jitted = jax.jit(hand.fingertip_poses)(q)
        for b, e, j in zip(batched, eager, jitted):
            np.testing.assert_allclose(b[i], e, atol=1e-6)
            np.testing.assert_allclose(j, e, atol=1e-6)


def test_barrett_coupling_and_limits():
    hand = barrett()
    assert hand.num_fingers == 3 and hand.num_actuated == 4 and hand.num_joints == 8
    np.testing.assert_allclose(hand.lower, 0.0)
    np.testing.assert_allclose(hand.upper, [np.pi] + [np.deg2rad(140.0)] * 3)
    q = np.array([1.0, 0.6, 0.9, 1.5])
    qp = dict(zip(hand.joint_names, np.asarray(hand.qpos(q))))
    assert qp["f0_spread"] == pytest.approx(1.0) and qp["f1_spread"] == pytest.approx(1.0)
    for k, flex in enumerate(q[1:]):
        assert qp[f"f{k}_prox"] == pytest.approx(flex)
        assert qp[f"f{k}_dist"] == pytest.approx(flex / 3.0)
    ctrl = dict(zip(hand.actuator_names, np.asarray(hand.ctrl(q))))
    assert ctrl["spread"] == pytest.approx(1.0) and ctrl["f2_dist"] == pytest.approx(0.5)
    # nominal distal never leaves its joint range
    m = hand.model
    for k in range(3):
        j = m.joint(f"f{k}_dist")
        assert hand.upper[1 + k] / 3.0 <= j.range[1] + 1e-9


def test_barrett_mjcf_structure():
    hand = barrett()
    m = hand.model
    assert hand.mjcf_path == str(BARRETT_MJCF)
    # every joint is driven: an actuator of its own, or (f1_spread) the spread gear equality
    driven = {m.joint(m.actuator_trnid[u, 0]).name for u in range(m.nu)}
    assert driven == set(hand.joint_names) - {"f1_spread"}
    assert m.neq == 1 and m.eq_type[0] == mujoco.mjtEq.mjEQ_JOINT
    assert {m.joint(m.eq_obj1id[0]).name, m.joint(m.eq_obj2id[0]).name} == {"f0_spread", "f1_spread"}
    # fixed base at the origin (no free joint), masses from the public model
    assert m.body("palm").jntnum[0] == 0
    np.testing.assert_allclose(m.body("palm").pos, 0.0)
    assert m.body_mass[m.body("palm").id] == pytest.approx(0.50573)
    for k in range(3):
        assert m.body_mass[m.body(f"f{k}_dist").id] == pytest.approx(0.041377)
    # geoms are MJX-friendly primitives only
    allowed = {int(mujoco.mjtGeom.mjGEOM_BOX), int(mujoco.mjtGeom.mjGEOM_CAPSULE),
               int(mujoco.mjtGeom.mjGEOM_SPHERE)}
    assert {int(t) for t in m.geom_type} <= allowed
    # pads: capsules as long as the 52 x 23 mm pad, 16 mm thick, along the link; each fingertip
    # site on the middle of the capsule's inner line, site x = capsule axis, site z = face normal
    assert hand.pad_size == pytest.approx((0.052, 0.023))
    d = mujoco.MjData(m)
    d.qpos[:] = np.asarray(hand.qpos(np.array([0.7, 1.0, 0.4, 0.8])))
    mujoco.mj_kinematics(m, d)
    for k in range(3):
        g = m.geom(f"pad_{k}")
        assert g.type == mujoco.mjtGeom.mjGEOM_CAPSULE
        assert 2 * (g.size[0] + g.size[1]) == pytest.approx(hand.pad_size[0]) and 2 * g.size[0] < hand.pad_size[1]
        gmat = d.geom_xmat[g.id].reshape(3, 3)
        smat = d.site_xmat[m.site(f"fingertip_{k}").id].reshape(3, 3)
        np.testing.assert_allclose(smat[:, 0], gmat[:, 2], atol=1e-6)
        face = d.geom_xpos[g.id] + g.size[0] * smat[:, 2]
        np.testing.assert_allclose(d.site_xpos[m.site(f"fingertip_{k}").id], face, atol=1e-6)


def _capsule_distance(p, a, b, r):
    """Signed distance of point p to the capsule of axis segment a-b, radius r (reference)."""
    t = np.clip(np.dot(p - a, b - a) / np.dot(b - a, b - a), 0.0, 1.0)
    return np.linalg.norm(p - (a + t * (b - a))) - r


def test_barrett_grasp_contacts_on_the_rounded_tips():
    """Reference: C MuJoCo's capsule frames and a brute-force search of each tip arc.

    Each contact lies on its capsule's surface with the outward surface normal there; on the
    tip it is the arc point nearest the centroid of the contacts (the fixed point), else the
    face centre; flexed fingers reach spans that flat pads cannot.
    """
    hand = barrett()
    m = hand.model
    d = mujoco.MjData(m)
    rng = np.random.default_rng(3)
    many = hand.sample_q(rng, 4000, grasp_range=True)  # for the spans below
    with jax.enable_x64(True):  # one compile: the brute-force check takes the first 48
        contacts = [np.asarray(a) for a in jax.jit(jax.vmap(hand.grasp_contacts))(jnp.asarray(many))]
    qs = many[:48]
    pos, nrm = (a[:48] for a in contacts)
    beta = np.linspace(0.0, 0.5 * np.pi, 4001)
    tips = 0
    for i, q in enumerate(qs):
        d.qpos[:] = np.asarray(hand.qpos(q))
        mujoco.mj_kinematics(m, d)
        centre = pos[i].mean(axis=0)
        for k in range(3):
            g = m.geom(f"pad_{k}")
            r, h = g.size[0], g.size[1]
            gm = d.geom_xmat[g.id].reshape(3, 3)
            a, b = d.geom_xpos[g.id] - h * gm[:, 2], d.geom_xpos[g.id] + h * gm[:, 2]
            assert abs(_capsule_distance(pos[i, k], a, b, r)) < 1e-6  # the MJCF quats to 8 digits
            axis_pt = a + np.clip(np.dot(pos[i, k] - a, b - a) / np.dot(b - a, b - a), 0, 1) * (b - a)
            out = pos[i, k] - axis_pt
            np.testing.assert_allclose(nrm[i, k], out / np.linalg.norm(out), atol=1e-4)
            sm = d.site_xmat[m.site(f"fingertip_{k}").id].reshape(3, 3)
            site = d.site_xpos[m.site(f"fingertip_{k}").id]
            arc = b[None] + r * (np.sin(beta)[:, None] * sm[:, 0] + np.cos(beta)[:, None] * sm[:, 2])
            j = np.argmin(np.linalg.norm(arc - centre, axis=1))
            if 0 < j < len(beta) - 1:  # the nearest tip point is inside the arc: the contact
                np.testing.assert_allclose(pos[i, k], arc[j], atol=2e-4)
                tips += 1
            elif j == 0:
                np.testing.assert_allclose(pos[i, k], site, atol=1e-6)
    assert tips > 0.3 * 3 * len(qs)  # the tip arcs are used, not only the face centres
    # flexed fingers pinch with their tips across spans that the pad-face centres cannot:
    # force closed (at half of mu = 0.5) thumb-to-finger spans below 100 mm
    from fsjax.reachability import _pads_force_closed

    with jax.enable_x64(True):
        faces = [np.asarray(a) for a in jax.jit(jax.vmap(hand.fingertip_poses))(jnp.asarray(many))]
        for (p, n), short in ((contacts, True), (faces, False)):
            ok = _pads_force_closed(p, n, 0.25)
            span = np.linalg.norm(p[:, :2] - p[:, 2:], axis=-1).max(axis=1)
            assert ok.any() and (span[ok].min() < 0.1) == short


def test_barrett_pads_face_each_other_in_a_pinch():
    """Spread 0, equal flexion: fingers 0, 1 oppose finger 2; pads push towards each other."""
    hand = barrett()
    pos, nrm = hand.fingertip_poses(np.array([0.0, 1.2, 1.2, 1.2], np.float32))
    pos, nrm = np.asarray(pos), np.asarray(nrm)
    # mirror symmetry of fingers 0 and 1 about x = 0
    np.testing.assert_allclose(pos[0] * [-1, 1, 1], pos[1], atol=1e-6)
    for k in (0, 1):
        towards = pos[2] - pos[k]
        assert np.dot(nrm[k], towards / np.linalg.norm(towards)) > 0.5
        assert np.dot(nrm[2], -towards / np.linalg.norm(towards)) > 0.5
    assert np.all(pos[:, 2] > 0.0754)  # in front of the palm


def test_open_hand_has_no_self_collision():
    hand = barrett()
    m = hand.model
    d = mujoco.MjData(m)
    for q in ([0.0, 0.5, 0.5, 0.5], [np.pi / 2, 0.0, 0.0, 0.0], [np.pi, 0.3, 0.3, 0.3]):
        d.qpos[:] = np.asarray(hand.qpos(np.array(q)))
        mujoco.mj_kinematics(m, d)
        mujoco.mj_collision(m, d)
        assert d.ncon == 0, q
    # and a closed fist with the fingers spread round the palm does collide (the tips meet)
    d.qpos[:] = np.asarray(hand.qpos(np.array([np.pi / 2, hand.upper[1], hand.upper[2], hand.upper[3]])))
    mujoco.mj_kinematics(m, d)
    mujoco.mj_collision(m, d)
    assert d.ncon > 0


def test_mjx_accepts_the_model():
    from mujoco import mjx

    mx = mjx.put_model(barrett().model)
    assert mx.nq == 8


@pytest.mark.parametrize("bad, msg", [
    (np.array([0.0, 0.5, 0.5]), "shape"),
    (np.array([0.0, 0.5, 0.5, np.nan]), "NaN"),
    (np.array([-0.1, 0.5, 0.5, 0.5]), "spread"),
    (np.array([0.0, 0.5, 2.6, 0.5]), "flex_1"),
])
def test_bad_q_raises(bad, msg):
    hand = barrett()
    with pytest.raises(ValueError, match=msg):
        hand.fingertip_poses(bad)
    with pytest.raises(ValueError, match=msg):
        hand.qpos(bad)


def test_fingertip_poses_rejects_batches_and_synthetic_bad_k():
    with pytest.raises(ValueError, match="vmap"):
        barrett().fingertip_poses(np.zeros((2, 4)))
    with pytest.raises(ValueError, match="num_fingers"):
        synthetic_hand(1)


def test_hands_namespace_names_every_hand():
    """``fsjax.hands`` is where a user picks a hand: the same hands as fsjax.hand's builders."""
    import fsjax

    assert fsjax.hands.barrett().joint_names == barrett().joint_names
    four = fsjax.hands.synthetic(4)
    assert four.num_fingers == 4 and four.joint_names == synthetic_hand(4).joint_names
    with pytest.raises(ValueError, match="num_fingers"):
        fsjax.hands.synthetic(1)
