"""Realisation (Sec. IV-D) and validation: kernels against numpy/MuJoCo references.

Small sizes throughout (few object spheres, few optimisation steps, short dynamic phases),
one compiled kernel per fixture.
"""

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from fsjax import dynamic as D
from fsjax import realisation as R
from fsjax import reachability
from fsjax.grasps import GraspBatch, Reason
from fsjax.hand import barrett

from cases import BALL_SETTINGS, DYNAMIC_ROWS, MU, ball as _ball, batch_of as _batch, block as _block, make_dynamic_case
from fsjax.scene import SceneSettings

ATOL = 2e-5  # float32 kernels vs float64 references


@pytest.fixture(scope="module")
def hand():
    return barrett()


@pytest.fixture(scope="module")
def ball_rz(hand):
    return R.Realiser.build(hand, _ball(), BALL_SETTINGS)


def _random_rotation(rng):
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    m = np.zeros(9)
    mujoco.mju_quat2Mat(m, q)
    return m.reshape(3, 3)


def test_kabsch_recovers_a_rigid_transform():
    rng = np.random.default_rng(0)
    for _ in range(5):
        src = rng.normal(size=(3, 3)) * 0.05
        rot = _random_rotation(rng)
        t = rng.normal(size=3) * 0.1
        dst = src @ rot.T + t
        r, tt, rms, cond = jax.jit(R.kabsch)(jnp.asarray(src, jnp.float32), jnp.asarray(dst, jnp.float32))
        np.testing.assert_allclose(np.asarray(r), rot, atol=1e-4)
        np.testing.assert_allclose(np.asarray(tt), t, atol=1e-5)
        assert float(rms) < 1e-5 and float(cond) > 1e-3
    # collinear fingertips: the rotation about their line is undefined -> flagged
    src = np.array([[0.0, 0, 0], [0.01, 0, 0], [0.02, 0, 0]], np.float32)
    assert float(R.kabsch(jnp.asarray(src), jnp.asarray(src + 0.1))[3]) < 1e-4


def test_kinematics_matches_mujoco(hand, ball_rz):
    rng = np.random.default_rng(1)
    m = hand.model
    d = mujoco.MjData(m)
    kin = jax.jit(lambda q: R._kinematics(ball_rz, q))
    for _ in range(4):
        qpos = rng.uniform(m.jnt_range[:, 0], m.jnt_range[:, 1])
        d.qpos[:] = qpos
        mujoco.mj_kinematics(m, d)
        xpos, xmat, site = kin(jnp.asarray(qpos, jnp.float32))
        np.testing.assert_allclose(np.asarray(xpos), d.geom_xpos, atol=ATOL)
        np.testing.assert_allclose(np.asarray(xmat), d.geom_xmat.reshape(-1, 3, 3), atol=ATOL)
        np.testing.assert_allclose(np.asarray(site)[ball_rz.site_id], d.site_xpos[ball_rz.site_id], atol=ATOL)


def _np_box_sdf(p, half):
    q = np.abs(p) - half
    return np.linalg.norm(np.maximum(q, 0), axis=-1) + np.minimum(q.max(-1), 0)


def _np_capsule_sdf(p, size):
    z = np.clip(p[..., 2], -size[1], size[1])
    return np.linalg.norm(p - np.stack([0 * z, 0 * z, z], -1), axis=-1) - size[0]


def test_geom_distances_match_numpy(hand, ball_rz):
    m = hand.model
    d = mujoco.MjData(m)
    d.qpos[:] = np.array([0.3, 1.0, 0.3, 0.3, 1.1, 0.35, 0.9, 0.3])
    mujoco.mj_kinematics(m, d)
    rng = np.random.default_rng(3)
    centres = rng.uniform([-0.08, -0.08, 0.0], [0.08, 0.08, 0.2], size=(60, 3))
    obj = dataclasses.replace(ball_rz.obj, centres=centres, radii=rng.uniform(0.002, 0.02, 60))
    rz = R.Realiser.build(hand, obj, ball_rz.settings)
    phi, idx = R._geom_phi(rz, jnp.asarray(d.geom_xpos, jnp.float32),
                           jnp.asarray(d.geom_xmat.reshape(-1, 3, 3), jnp.float32), jnp.asarray(centres, jnp.float32))
    ref = np.empty((m.ngeom, len(centres)))
    for g in range(m.ngeom):
        local = (centres - d.geom_xpos[g]) @ d.geom_xmat[g].reshape(3, 3)
        sdf = _np_capsule_sdf if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_CAPSULE else _np_box_sdf
        ref[g] = sdf(local, m.geom_size[g]) - obj.radii
    np.testing.assert_allclose(np.asarray(phi), ref.min(1), atol=ATOL)
    np.testing.assert_array_equal(np.asarray(idx), ref.argmin(1))


def test_close_stops_every_finger_at_first_contact(ball_rz):
    c = jax.jit(lambda q: R._close(ball_rz, q, ball_rz.centres))(jnp.asarray([0.0, 0.5, 0.5, 0.5]))
    phi = np.asarray(c.phi)
    res = 2.45 / (ball_rz.settings.close_steps + 1) ** ball_rz.settings.close_iters  # flexion resolution
    # pads touch (within what one resolution step of flexion moves them), nothing penetrates
    assert np.all(phi[ball_rz.pad_geom] <= 0.0)
    assert np.all(phi[ball_rz.pad_geom] > -0.2 * res)
    assert phi.min() > -0.2 * res
    assert not np.any(np.asarray(c.missed)) and not np.any(np.asarray(c.blocked))
    # one resolution step less flexion and the finger is free (first contact, not a later one)
    q = np.asarray(c.qpos).copy()
    hand = ball_rz.hand
    d = mujoco.MjData(hand.model)
    for k in range(3):
        qq = q.copy()
        qq[ball_rz.prox_joint[k]] -= res
        qq[ball_rz.dist_joint[k]] -= res * ball_rz.dist_ratio[k]
        d.qpos[:] = qq
        mujoco.mj_kinematics(hand.model, d)
        phis = R._geom_phi(ball_rz, jnp.asarray(d.geom_xpos, jnp.float32),
                           jnp.asarray(d.geom_xmat.reshape(-1, 3, 3), jnp.float32), ball_rz.centres)[0]
        assert float(np.asarray(phis)[ball_rz.geom_finger == k].min()) > 0.0


def test_breakaway_closes_the_distal_link_on(hand):
    # an object low between the fingers: the proximal links meet it first
    rz = R.Realiser.build(hand, _ball(radius=0.03, centre=(0.0, 0.0, 0.13)),
                          R.RealisationSettings(opt_steps=0, close_steps=8, close_iters=3))
    c = jax.jit(lambda q: R._close(rz, q, rz.centres))(jnp.asarray([0.0, 0.0, 0.0, 0.0]))
    brk = np.asarray(c.breakaway)
    q = np.asarray(c.qpos)
    for k in np.nonzero(brk)[0]:
        # distal has closed past the nominal 1/3 coupling
        assert q[rz.dist_joint[k]] > rz.dist_ratio[k] * q[rz.prox_joint[k]] + 1e-3


@pytest.fixture(scope="module")
def consistent(ball_rz):
    return _self_consistent(ball_rz)


def _self_consistent(rz):
    """Planned contacts = where the closing hand touches; tips, pad normals and joints of that hand."""
    c = jax.jit(lambda q: R._close(rz, q, rz.centres))(jnp.asarray([0.0, 0.5, 0.5, 0.5]))
    ct = R._contacts(rz, c, rz.centres)
    q = np.asarray(c.qpos)
    qa = np.array([0.0, q[rz.prox_joint[0]], q[rz.prox_joint[1]], q[rz.prox_joint[2]]])
    tips, pads = rz.hand.grasp_contacts_qpos(jnp.asarray(q, jnp.float32))
    return (np.asarray(ct.positions, float), np.asarray(ct.normals, float), np.asarray(tips, float),
            np.asarray(pads, float), qa)


def _manifold(hand, tips, pads, joints):
    """A manifold of the given samples (M, K, 3), (M, A), for realisation's candidates."""
    s = reachability.ReachabilitySettings(num_samples=len(tips))
    data = dict(joints=joints, positions=tips, normals=pads, codes=reachability.encode_np(tips, pads))
    return reachability._to_device(data, None, hand, s, None, f"test{len(tips)}", MU)


@pytest.fixture(scope="module")
def ball_realised(ball_rz, consistent):
    targets, normals, tips, pads, qa = consistent
    # samples: the closing hand itself, and the same hand opened a little (farther in code)
    rng = np.random.default_rng(4)
    qs = [qa] + [np.clip(qa + np.r_[0.0, rng.uniform(-0.2, 0.0, 3)], 0, None) for _ in range(5)]
    fk = [ball_rz.hand.grasp_contacts(jnp.asarray(q, jnp.float32)) for q in qs]
    man = _manifold(ball_rz.hand, np.stack([np.asarray(f[0], float) for f in fk]),
                    np.stack([np.asarray(f[1], float) for f in fk]), np.stack(qs))
    pos = np.stack([targets] * 3)
    nrm = np.stack([normals] * 3)
    pos[1] += 0.05  # off the object
    pos[2, 0, 0] = np.nan  # not a number
    return R.realise(ball_rz, man, pos, nrm, chunk=4), man, targets


def test_candidates_are_the_nearest_samples_per_finger_assignment(ball_rz, ball_realised, consistent):
    _, man, _ = ball_realised
    targets, normals, *_ = consistent
    hand = ball_rz.hand
    sample, perm, resid = R.candidates(man, hand.symmetries, targets[None], normals[None], 3)
    assert sample.shape == perm.shape == resid.shape == (1, 3 * len(hand.symmetries))
    codes = np.asarray(man.codes, np.float64)
    for j, p in enumerate(hand.symmetries):
        q = reachability.encode_np(targets[None][:, list(p)], normals[None][:, list(p)])[0]
        d = np.linalg.norm(codes - q, axis=1)
        np.testing.assert_array_equal(sample[0, 3 * j:3 * j + 3], np.argsort(d, kind="stable")[:3])
        np.testing.assert_allclose(resid[0, 3 * j:3 * j + 3], np.sort(d)[:3], atol=1e-5)
        assert np.all(perm[0, 3 * j:3 * j + 3] == j)


def test_realise_reproduces_a_reachable_grasp_and_flags_bad_rows(ball_realised):
    r, _, targets = ball_realised
    assert list(r["reason"][1:]) == [Reason.OFF_OBJECT, Reason.OFF_OBJECT]
    # grasp 0 is realised with pad contacts only; the verdict is then decided by Q
    assert r["reason"][0] in (Reason.ACCEPTED, Reason.NOT_FORCE_CLOSED, Reason.WEAK)
    assert r["any_free"][0] and r["any_clean"][0] and r["on_pad"][0].all()
    assert r["rho"][0] <= r["rho_init"][0] + 1e-6
    assert r["rho"][0] < 0.03  # m, the sample's contact vs. the realised one, this hand/ball
    np.testing.assert_allclose(np.linalg.norm(r["contact_normals"][0], axis=1), 1.0, atol=1e-4)
    assert np.isfinite(r["quality"][0]) and np.isnan(r["quality"][1:]).all()
    assert r["ok"][0] == (r["quality"][0] > 1e-3 and r["force_resistance"][0] >= R.RealisationSettings().hold_ratio)
    np.testing.assert_allclose(np.linalg.norm(r["hand_quat"], axis=1), 1.0, atol=1e-6)
    # the chosen finger assignment permutes the contacts consistently
    assert sorted(r["perm"][0]) == [0, 1, 2]


def test_realised_quality_is_the_exact_reference(ball_rz, ball_realised):
    r, _, _ = ball_realised
    exact = R._quality.l1_quality_exact(r["contacts"][:1], r["contact_normals"][:1] /
                                        np.linalg.norm(r["contact_normals"][:1], axis=-1, keepdims=True),
                                        center=ball_rz.obj.com, mu=ball_rz.obj.mu, radius=ball_rz.obj.radius)
    np.testing.assert_allclose(r["quality"][0], exact[0], atol=2e-5)


def test_load_bearing_is_the_exact_reference_and_gates_the_verdict(ball_rz, ball_realised, consistent):
    r, man, targets = ball_realised
    assert r["quality"][0] > 1e-3  # this grasp is force closed: its load decides
    exact = R._quality.force_resistance_exact(r["contacts"][:1], r["contact_normals"][:1], center=ball_rz.obj.com,
                                              mu=ball_rz.obj.mu)
    np.testing.assert_allclose(r["force_resistance"][0], exact[0], rtol=1e-9)
    assert np.isnan(r["force_resistance"][1:]).all()
    kernels = R.Kernels.build(ball_rz)  # the check is on the host: no new compile
    pos, nrm = targets[None], consistent[1][None]
    # (the kept candidate is the one bearing the most of several, so at or above this one's)
    for ratio, verdict in ((0.0, Reason.ACCEPTED), (exact[0] * 0.99, Reason.ACCEPTED), (10.0, Reason.WEAK)):
        rz = dataclasses.replace(ball_rz, settings=dataclasses.replace(ball_rz.settings, hold_ratio=ratio))
        again = R.realise(rz, man, pos, nrm, kernels=kernels, chunk=4)
        assert again["reason"][0] == verdict and again["ok"][0] == (verdict == Reason.ACCEPTED)
        assert again["any_clean"][0] and again["any_force_closed"][0]
        if verdict == Reason.ACCEPTED and ratio > 0:
            assert again["force_resistance"][0] >= ratio


def test_settle_check_tries_the_load_bearing_candidates_best_first(ball_rz, ball_realised, consistent):
    _, man, targets = ball_realised
    kernels = R.Kernels.build(ball_rz)
    # every force-closed candidate bears the load here (the load check has its own test), and
    # one tier of candidates (the tiers have theirs)
    ball_rz = dataclasses.replace(ball_rz, settings=dataclasses.replace(ball_rz.settings, hold_ratio=0.0, tiers=1))
    pos, nrm = targets[None], consistent[1][None]
    plain = R.realise(ball_rz, man, pos, nrm, kernels=kernels, chunk=4)
    assert plain["reason"][0] == Reason.ACCEPTED and np.isnan(plain["closing_shift"][0])
    limit = ball_rz.settings.settle_limit

    def fake(shifts):  # a settle check returning the given shifts for its successive calls
        calls = []

        def settle(hand_pos, hand_quat, hand_qpos):
            assert hand_pos.shape == (len(hand_qpos), 3) and hand_quat.shape == (len(hand_qpos), 4)
            calls.append((hand_pos.copy(), hand_qpos.copy()))
            return np.full(len(hand_pos), shifts[min(len(calls), len(shifts)) - 1])

        return settle, calls

    # staying put: the best-bearing candidate, tried first and alone, is kept as before
    settle, calls = fake([0.5 * limit])
    kept = R.realise(ball_rz, man, pos, nrm, kernels=kernels, chunk=4, settle=settle)
    assert len(calls) == 1 and kept["reason"][0] == Reason.ACCEPTED and kept["closing_shift"][0] == 0.5 * limit
    np.testing.assert_array_equal(calls[0][0][0], plain["hand_pos"][0])
    np.testing.assert_array_equal(kept["hand_qpos"], plain["hand_qpos"])
    # every candidate pushes the object: each accepted plain closure is tried once, then PUSHED
    plain_only = dataclasses.replace(ball_rz, settings=dataclasses.replace(ball_rz.settings, opt_steps=0))
    settle, calls = fake([2 * limit])
    pushed = R.realise(plain_only, man, pos, nrm, kernels=kernels, chunk=4, settle=settle)
    tried = len(calls)
    assert 1 <= tried <= ball_rz.settings.realised and all(len(c[0]) == 1 for c in calls)
    assert len({c[1].tobytes() for c in calls}) == tried  # a different candidate each pass
    assert pushed["reason"][0] == Reason.PUSHED and not pushed["ok"][0]
    assert pushed["any_load_bearing"][0] and pushed["any_force_closed"][0] and pushed["any_clean"][0]
    assert pushed["closing_shift"][0] == 2 * limit
    # with the contact optimisation, a hypothesis whose plain closures all push gets the
    # optimised ones tried as well
    settle, calls = fake([2 * limit])
    assert R.realise(ball_rz, man, pos, nrm, kernels=kernels, chunk=4, settle=settle)["reason"][0] == Reason.PUSHED
    assert tried < len(calls) <= 2 * ball_rz.settings.realised
    # only the best one pushes: the next best is kept if there is one
    settle, calls = fake([2 * limit, 0.0])
    second = R.realise(plain_only, man, pos, nrm, kernels=kernels, chunk=4, settle=settle)
    assert second["reason"][0] == (Reason.ACCEPTED if tried > 1 else Reason.PUSHED)
    assert len(calls) == min(tried, 2)
    # a failed simulation (NaN) does not pass; a limit of 0 switches the check off
    settle, calls = fake([np.nan])
    assert R.realise(ball_rz, man, pos, nrm, kernels=kernels, chunk=4, settle=settle)["reason"][0] == Reason.PUSHED
    off = dataclasses.replace(ball_rz, settings=dataclasses.replace(ball_rz.settings, settle_limit=0.0))
    settle, calls = fake([1.0])
    assert R.realise(off, man, pos, nrm, kernels=kernels, chunk=4, settle=settle)["ok"][0] and not calls


def test_optimisation_runs_only_where_the_plain_closure_is_not_accepted(ball_rz, ball_realised, consistent):
    _, man, _ = ball_realised
    targets, normals, *_ = consistent
    k = R.Kernels.build(ball_rz)
    seen = {"plain": [], "full": []}

    def of_first(a):  # (c,) the candidate realises hypothesis 0 (its targets, in some finger order)
        a = np.asarray(a)
        return np.all(np.abs(a[:, 0, None] - targets[None]) < 5e-5, axis=-1).any(axis=1)

    def plain(a, b, q):  # hypothesis 0 fails the plain closure, hypothesis 1 (shifted 0.1 mm) passes
        seen["plain"].append(of_first(a))
        o = k.plain(a, b, q)
        return o._replace(reason=jnp.where(jnp.asarray(of_first(a)), int(Reason.MISSED), o.reason))

    def full(a, b, q):
        seen["full"].append(of_first(a))
        return k.realise(a, b, q)

    pos, nrm = np.stack([targets, targets + np.array([1e-4, 0.0, 0.0])]), np.stack([normals] * 2)
    rz = dataclasses.replace(ball_rz, settings=dataclasses.replace(ball_rz.settings, hold_ratio=0.0))
    # chunks of 4 rows, ball_realised's (one compile of each kernel): hypothesis 0's M = 4
    # candidates are still one call
    r = R.realise(rz, man, pos, nrm, kernels=R.Kernels(check=k.check, realise=full, plain=plain), chunk=4)
    plain_rows = np.concatenate(seen["plain"])
    assert plain_rows.any() and not plain_rows.all()  # both hypotheses ran the plain closure
    assert len(seen["full"]) == 1 and np.concatenate(seen["full"]).all()  # only hypothesis 0 is optimised
    assert r["ok"][1] and r["rho"][1] == r["rho_init"][1]  # hypothesis 1: the plain closure's grasp
    every = dataclasses.replace(rz, settings=dataclasses.replace(rz.settings, optimise_all=True))
    ref = R.realise(every, man, pos[:1], nrm[:1], kernels=k, chunk=4)
    for key in ("reason", "rho", "contacts", "hand_pos", "force_resistance"):
        np.testing.assert_array_equal(r[key][0], ref[key][0])


def test_the_next_tier_is_realised_only_for_hypotheses_the_first_fails(ball_rz, ball_realised, consistent):
    _, man, _ = ball_realised
    targets, normals, *_ = consistent
    k = R.Kernels.build(ball_rz)
    rows = []

    def plain(a, b, q):  # counts the candidates realised (chunks of 4 rows)
        rows.append(len(a))
        return k.plain(a, b, q)

    kernels = R.Kernels(check=k.check, realise=k.realise, plain=plain)
    base = dataclasses.replace(ball_rz.settings, hold_ratio=0.0, opt_steps=0)
    one, two = (dataclasses.replace(ball_rz, settings=dataclasses.replace(base, tiers=t)) for t in (1, 2))
    pos, nrm = targets[None], normals[None]
    limit = base.settle_limit
    tried = []

    def settle(shift):
        def f(hand_pos, hand_quat, hand_qpos):
            tried.append(hand_qpos.copy())
            return np.full(len(hand_pos), shift)
        return f

    # accepted in the first tier: the second is never realised, and the grasp is the same
    r1 = R.realise(one, man, pos, nrm, kernels=kernels, chunk=4, settle=settle(0.0))
    calls = len(rows)
    r2 = R.realise(two, man, pos, nrm, kernels=kernels, chunk=4, settle=settle(0.0))
    assert r1["ok"][0] and len(rows) == 2 * calls
    for key in ("reason", "sample", "perm", "hand_pos", "hand_qpos", "contacts", "quality"):
        np.testing.assert_array_equal(r1[key], r2[key])
    # every candidate pushes the object: the second tier is realised and its load-bearing
    # candidates are tried too, each different from the first tier's
    tried.clear()
    assert R.realise(one, man, pos, nrm, kernels=kernels, chunk=4, settle=settle(2 * limit))["reason"][0] == Reason.PUSHED
    first = [q.tobytes() for q in np.concatenate(tried)]
    tried.clear()
    rows.clear()
    pushed = R.realise(two, man, pos, nrm, kernels=kernels, chunk=4, settle=settle(2 * limit))
    assert pushed["reason"][0] == Reason.PUSHED and len(rows) == 2
    every = [q.tobytes() for q in np.concatenate(tried)]
    assert every[:len(first)] == first and len(every) > len(first) and not set(every[len(first):]) & set(first)
    # only the first tier pushes: a second-tier candidate is kept
    tried.clear()
    shifts = iter([2 * limit] * len(first) + [0.0] * len(every))

    def first_tier_pushes(hand_pos, hand_quat, hand_qpos):
        tried.append(hand_qpos.copy())
        return np.array([next(shifts) for _ in hand_pos])

    kept = R.realise(two, man, pos, nrm, kernels=kernels, chunk=4, settle=first_tier_pushes)
    assert kept["ok"][0] and kept["hand_qpos"][0].tobytes() in set(every[len(first):])


def test_colliding_candidates_are_not_realised(ball_rz, ball_realised, consistent):
    _, man, _ = ball_realised
    targets, normals, *_ = consistent
    k = R.Kernels.build(ball_rz)
    ran = []

    def never(t, tips, q):  # every aligned hand collides
        return jnp.zeros(len(t), bool)

    def count(kernel):
        def run(a, b, q):
            ran.append(len(a))
            return kernel(a, b, q)
        return run

    r = R.realise(ball_rz, man, targets[None], normals[None],
                  kernels=R.Kernels(check=never, realise=count(k.realise), plain=count(k.plain)))
    assert ran == [] and r["reason"][0] == Reason.COLLIDING and not r["any_free"][0]
    assert np.isnan(r["rho"][0]) and np.isnan(r["quality"][0]) and not r["ok"][0]


def test_realise_traced_reports_rho_at_every_iterate(ball_rz, consistent):
    targets, _, tips, _, qa = consistent
    out, trace = jax.jit(lambda a, b, c: R.realise_traced(ball_rz, R.Candidate(a, b, c)))(
        jnp.asarray(targets, jnp.float32), jnp.asarray(tips, jnp.float32), jnp.asarray(qa, jnp.float32))
    trace = np.asarray(trace)
    assert trace.shape == (ball_rz.settings.opt_steps + 1,) and np.all(np.isfinite(trace))
    assert float(out.rho_init) == trace[0]
    assert np.any(np.isclose(trace, float(out.rho), rtol=0, atol=1e-7))  # the kept iterate is one of them


def test_realise_rejects_inconsistent_shapes(ball_rz, ball_realised, consistent):
    _, man, _ = ball_realised
    targets, normals, *_ = consistent
    with pytest.raises(ValueError, match="positions and normals"):
        R.realise(ball_rz, man, targets[None, :2], normals[None, :2])
    with pytest.raises(ValueError, match="positions and normals"):
        R.realise(ball_rz, man, targets[None], normals[None, :, :2])


def test_collision_check_sees_non_pad_contact(ball_rz, consistent):
    targets, _, tips, _, qa = consistent
    check = jax.jit(R.make_collision_check(ball_rz))
    free = check(jnp.asarray(targets[None], jnp.float32), jnp.asarray(tips[None], jnp.float32),
                 jnp.asarray(qa[None], jnp.float32))
    # the same grasp with the fingers curled far in: the proximal links cut into the ball
    qa_in = qa.copy()
    qa_in[1:] = 2.2
    hit = check(jnp.asarray(targets[None], jnp.float32), jnp.asarray(tips[None], jnp.float32),
                jnp.asarray(qa_in[None], jnp.float32))
    assert bool(free[0]) and not bool(hit[0])


def test_shared_kernels_serve_every_object_of_one_size(hand, ball_rz):
    other = R.Realiser.build(hand, _ball(radius=0.03, centre=(0.0, 0.01, 0.16)), ball_rz.settings)
    assert R._shared_kernels(other) is R._shared_kernels(ball_rz)
    # and bind each object's own spheres (4 rows: the compile of ball_realised's chunks)
    a, b = R.Kernels.build(ball_rz), R.Kernels.build(other)
    t = jnp.zeros((4, 3, 3), jnp.float32) + jnp.asarray([0.0, 0.0, 0.15], jnp.float32)
    tips = jnp.asarray(np.tile(np.eye(3)[None] * 0.03, (4, 1, 1)), jnp.float32)
    q = jnp.zeros((4, 4), jnp.float32)
    oa, ob = a.realise(t, tips, q), b.realise(t, tips, q)
    assert np.asarray(oa.reason).shape == (4,)
    # the planned contact's distance to the surface differs: each call saw its own spheres
    assert not np.allclose(np.asarray(oa.surface_dist), np.asarray(ob.surface_dist))


# -- dynamic test: MJX vs plain MuJoCo, and replay of saved grasps ---------------------------


@pytest.fixture(scope="module")
def dynamic_case(hand):
    return make_dynamic_case(hand)


def test_dynamic_verdicts_mjx_equal_mujoco_and_replay(dynamic_case, tmp_path):
    rz, ds, b = dynamic_case
    mj = D.dynamic_test(b, rz, ds, use_mjx=False).realised
    mx = D.dynamic_test(b, rz, ds, use_mjx=True, chunk=DYNAMIC_ROWS).realised
    # grasp 0 holds the block; grasp 1 is an open hand: the object leaves under the first force
    assert mj["dynamic_stable"][0] and mj["displacement"][0] < ds.settings.max_displacement
    assert not mj["dynamic_stable"][1] and mj["displacement"][1] > ds.settings.max_displacement
    assert mj["reason"][1] == Reason.DROPPED and mj["reason"][0] == Reason.ACCEPTED
    np.testing.assert_array_equal(mj["dynamic_stable"], mx["dynamic_stable"])
    # MJX forks the six loads from one closing, MuJoCo closes again for each: the same states
    np.testing.assert_allclose(mx["displacement"][0], mj["displacement"][0], atol=3e-3)
    np.testing.assert_allclose(mx["settle_shift"][0], mj["settle_shift"][0], atol=3e-3)
    # realisation's settle check is the same approach and squeeze, without the holds; in MJX the
    # test's own program (holds of no step), not a compile of its own
    r = b.realised
    programs = D._dynamic_batch.programs()
    for use_mjx, full in ((False, mj), (True, mx)):
        shift = D.settle_check(ds, use_mjx=use_mjx, chunk=DYNAMIC_ROWS)(r["hand_pos"], r["hand_quat"], r["hand_qpos"])
        run = np.isfinite(full["settle_shift"])
        np.testing.assert_allclose(shift[run], full["settle_shift"][run], rtol=0, atol=1e-6 if use_mjx else 0)
    assert D._dynamic_batch.programs() == programs
    saved = dataclasses.replace(b, realised=mj)
    saved.save(tmp_path)
    assert (tmp_path / "scene.xml").exists() and (tmp_path / "object.obj").exists()
    with np.load(tmp_path / "grasps.npz") as f:
        for key in ("hand_pos", "hand_quat", "hand_qpos", "qpos_pregrasp", "ctrl_pregrasp", "ctrl_grasp",
                    "ctrl_squeeze", "positions", "dynamic_stable", "friction", "flexion_joints"):
            assert key in f.files
        assert float(f["friction"]) == MU
    disp, rot, stable = D.replay(tmp_path)
    np.testing.assert_array_equal(stable, mj["dynamic_stable"])
    np.testing.assert_allclose(disp, mj["displacement"], atol=1e-6)
    # the saved scene has the protocol's options
    m = mujoco.MjModel.from_xml_path(str(tmp_path / "scene.xml"))
    assert m.opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC and m.opt.impratio == SceneSettings().impratio


def test_dynamic_kernel_is_shared_by_scenes_of_one_structure(dynamic_case, hand):
    rz, ds, _ = dynamic_case
    other = R.Realiser.build(hand, _block(zc=0.14, spheres=24), rz.settings)
    ds2 = D.DynamicScene.build(other, SceneSettings(), ds.settings)
    before = D._dynamic_batch.programs()
    # the shapes of the test above, whose compile this reuses
    C = DYNAMIC_ROWS
    args = [np.zeros((C, 3)), np.tile([1.0, 0, 0, 0], (C, 1)), np.zeros((C, 8)), np.zeros((C, 7)), np.zeros((C, 7)),
            np.zeros((C, 7))]
    for scene in (ds, ds2):
        D.make_dynamic_kernel(scene)(*[jnp.asarray(a, jnp.float32) for a in args])
    assert D._dynamic_batch.programs() - before <= 1


def test_implicit_gradient_matches_central_differences(ball_rz, consistent):
    targets, _, tips, _, qa = consistent
    rng = np.random.default_rng(5)
    prob = R.Candidate(jnp.asarray(targets + rng.normal(scale=0.003, size=(3, 3)), jnp.float32),
                     jnp.asarray(tips, jnp.float32), jnp.asarray(qa, jnp.float32))
    st = R.align(ball_rz, prob)
    n = R._num_vars(ball_rz)
    h = 0.1  # scaled units: 1 mm, 0.01 rad

    @jax.jit
    def both(z):
        c = R._closure_at(ball_rz, prob, st, z)[1]
        g = jax.grad(lambda zz: R._rho2_implicit(ball_rz, prob, st, zz, c))(z)
        e = jnp.eye(n, dtype=jnp.float32) * h
        f = jax.vmap(lambda dz: R._closure_at(ball_rz, prob, st, z + dz)[0])
        return g, (f(e) - f(-e)) / (2 * h)

    g_imp, g_fd = [np.asarray(x) for x in both(jnp.zeros(n, jnp.float32))]
    assert np.all(np.isfinite(g_imp))
    cos = g_imp @ g_fd / (np.linalg.norm(g_imp) * np.linalg.norm(g_fd))
    assert cos > 0.99


def test_hand_boxes_match_mujoco_geom_frames(hand, ball_rz):
    rng = np.random.default_rng(2)
    m = hand.model
    d = mujoco.MjData(m)
    d.qpos[:] = rng.uniform(m.jnt_range[:, 0], m.jnt_range[:, 1])
    mujoco.mj_kinematics(m, d)
    rot, t = _random_rotation(rng), rng.normal(size=3) * 0.1
    corners = R.hand_boxes(ball_rz, rot, t, d.qpos)
    # the corners' mean is the geom centre, moved by the hand pose
    np.testing.assert_allclose(corners.mean(axis=1), d.geom_xpos @ rot.T + t, atol=ATOL)
    # the edge from corner 0 to corner 4 is 2 * size_x along the geom's x axis
    edge = corners[:, 4] - corners[:, 0]
    ref = 2 * m.geom_size[:, :1] * (d.geom_xmat.reshape(-1, 3, 3)[:, :, 0] @ rot.T)
    np.testing.assert_allclose(edge, ref, atol=ATOL)


def test_an_object_the_hand_cannot_hold_is_named_and_saved(hand, tmp_path):
    big = _ball(radius=0.4, centre=(0.0, 0.0, 0.6), spheres=8)
    small = _ball(radius=0.005, centre=(0.0, 0.0, 0.15), spheres=8)
    settings = R.RealisationSettings(opt_steps=0)
    assert "too large" in R.size_problem(R.Realiser.build(hand, big, settings))
    assert "too small" in R.size_problem(R.Realiser.build(hand, small, settings))
    assert R.size_problem(R.Realiser.build(hand, _ball(), settings)) == ""
    # the batch a job saves then: every chain with the reason, the funnel, the message
    b = GraspBatch.unrun(5, 3, 4, Reason.SIZE, object_name="boulder", mu=MU, message="object too large")
    b.save(tmp_path)
    with np.load(tmp_path / "grasps.npz") as z:
        assert np.all(z["reason"] == Reason.SIZE) and not z["accepted"].any()
        assert int(z["funnel_chains"]) == 5 and int(z["funnel_accepted"]) == 0 and float(z["friction"]) == MU
