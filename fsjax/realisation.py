"""Grasp realisation (Sec. IV-D) and validation (Sec. V-A, V-C), batched and jitted.

For each synthesised grasp (planned contacts C_g* with inward normals, the nearest manifold
sample's fingertips and joints Joint_g^):

1. ``align``: the rigid transform that best maps the sample's fingertips onto C_g* in the least
   squares sense (Kabsch), the paper's "affine transform" of Fig. 4.
2. ``close``: open the fingers that collide with the object by proportional joint increments,
   then close every finger until contact, with the Barrett breakaway (a proximal link that meets
   the object stops, its distal link keeps closing).  This is done KINEMATICALLY: per finger the
   first-contact flexion is found by a fixed sweep plus bisection of the hand's forward
   kinematics (``mjx.kinematics``) and the signed distance between the hand's geoms and the
   object's sphere union (:mod:`fsjax.scene`).  No dynamics is integrated here; the simulated
   contacts C_g+ are the points where the links first touch.
3. ``optimise``: gradient descent (optax Adam) on Pose_g and the non-flexion joints (the
   Barrett spread) to minimise rho = ||C_g+ - C_g*||.  Default gradient: autodiff of one
   closure with the first-contact joints differentiated by the implicit function theorem
   (exact for the piecewise-smooth closure, about 12x cheaper); the paper's numerical
   gradient (central differences, 2n + 1 closures per step, batched) is ``gradient="fd"``.
   The two agree (cosine ~0.999 at h = 1 mm); see ``experiments/results/realisation.md``.
4. ``verdict``: reject if the hand touches the object anywhere but at the fingertip pads (the
   collision check of Sec. V-A), or if a finger misses the object; the paper's verdict is the
   exact L1 quality Q_mu of the realised contacts (positions and normals from the simulation).

All stages are pure functions of one grasp in the functional style ``s = stage(model, s)``,
vmapped once over the batch; the host API :func:`realise` validates input, chunks, and turns
every failure into a reason code (never an exception in the middle of a batch).

The dynamic test (:mod:`fsjax.dynamic`) and the positioning-error tolerance of Fig. 9
(:func:`fsjax.evaluation.positioning_tolerance`) are separate verdicts.

Shapes: C grasps, K fingers, A actuated coordinates, J joints, U actuators, G hand geoms,
S object spheres.  Frames: the object frame (that of the point cloud) unless said otherwise;
the hand frame is the frame of the hand's MJCF world (its base fixed at the origin).
"""

from __future__ import annotations

import dataclasses
from typing import Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import optax
from scipy.spatial import cKDTree

from fsjax import quality as _quality
from fsjax._batch import chunked_calls
from fsjax._cache import array_digest, cache_key, persistent_jit
from fsjax.grasps import CLEAN, FORCE_CLOSED, Reason
from fsjax.hand import GEOM_SDF, MIN_CONDITION, aligned_clearance, kabsch
from fsjax.scene import ObjectModel

__all__ = [
    "RealisationSettings",
    "Realiser",
    "hand_boxes",
    "kabsch",
    "make_collision_check",
    "make_realise_kernel",
    "prepare",
    "candidates",
    "realise",
    "realise_batch",
    "size_problem",
]

# The verdicts realisation gives (fsjax.grasps.Reason); the first failing check wins.
NOT_RUN = Reason.NOT_RUN  # a candidate of a later tier that was not needed
OK, OFF_OBJECT, ALIGN_FAILED, PALM, BLOCKED, MISSED, NON_PAD, NOT_FC, WEAK, PUSHED, COLLIDING = (
    Reason.ACCEPTED, Reason.OFF_OBJECT, Reason.ALIGN_FAILED, Reason.PALM, Reason.BLOCKED, Reason.MISSED,
    Reason.NON_PAD, Reason.NOT_FORCE_CLOSED, Reason.WEAK, Reason.PUSHED, Reason.COLLIDING)

# geom roles in the hand
_PAD, _DISTAL, _PROXIMAL, _PALM = 0, 1, 2, 3


@dataclasses.dataclass(frozen=True)
class RealisationSettings:
    """Constants of realisation (Sec. IV-D); lengths in metres, angles in radians."""

    open_steps: int = 8  # proportional opening increments of a colliding finger
    close_steps: int = 12  # samples per multisection round of the first-contact search
    close_iters: int = 3  # multisection rounds: resolution = range / (close_steps + 1)^iters
    align_tol: float = 0.03  # rms Kabsch residual above which the alignment failed
    surface_tol: float = 0.005  # a planned contact farther than this from the surface is off it
    contact_tol: float = 0.001  # a distal link within this of the object touches it
    link_clearance: float = 0.005  # least gap between the object and the proximal links and palm
    opt_steps: int = 12  # optax steps of the contact optimisation (0 switches it off)
    opt_lr: float = 0.05  # Adam learning rate, in the scaled variables below
    pos_scale: float = 0.01  # m per unit of the translation variables
    rot_scale: float = 0.1  # rad per unit of the rotation variables
    joint_scale: float = 0.1  # rad per unit of the non-flexion joint variables
    gradient: str = "implicit"  # "implicit" (autodiff + implicit function) or "fd" (central)
    fd_step: float = 0.1  # central-difference step, scaled units (1 mm, 0.01 rad)
    # Candidates per hypothesis: the `neighbours` nearest manifold samples for each finger
    # assignment the hand's symmetry allows; the `realised` best of them (collision free
    # first, then by residual) are realised and the one whose verdict is best is kept.
    neighbours: int = 16
    realised: int = 4
    # A hypothesis none of whose `realised` candidates passes every verdict realises the next
    # `realised` (by the same order), up to `tiers` groups in all: fewer restarts for the
    # price of closing only the failing ones again; 8 tiers of 4 reach every candidate of the
    # Barrett hand's two assignments (experiments/results/fig6_settled/).
    tiers: int = 8
    # The contact optimisation (most of realisation's cost) runs only for the
    # hypotheses none of whose candidates the plain align-and-close already accepts; True
    # optimises every candidate.
    optimise_all: bool = False
    # Load bearing: the realised contacts must resist a force through the centre of mass of
    # hold_ratio per unit of their total normal force in every direction
    # (fsjax.quality.force_resistance_exact); 0 turns it off.  The dynamic test loads one body
    # weight (0.98 N for 100 g) along six axes on a squeeze of 6-10 N in all; calibrated there
    # (experiments/results/load_bearing.md).
    hold_ratio: float = 0.075
    # Settling: closing and squeezing the hand on the free object (the dynamic test's approach
    # and squeeze, ``realise``'s ``settle``) may move it at most this far (m).  A hand that
    # pushes the object away grips it elsewhere than realised (experiments/results/settle_check/).
    settle_limit: float = 0.015


# What fsjax.synthesize realises with: no contact optimisation and one tier of the 4 nearest
# candidates per assignment.  A hypothesis none of whose plain closures passes restarts its
# chain instead, which costs about an eighth as much per accepted grasp; the share that then
# holds is the same (experiments/results/throughput.md); a second tier cost 25 % more for no
# grasp more (experiments/results/settle_check/).
THROUGHPUT_SETTINGS = RealisationSettings(opt_steps=0, neighbours=4, tiers=1)


# ----------------------------------------------------------------------------------------
# Small geometry kernels (pure JAX, one grasp)
# ----------------------------------------------------------------------------------------


def _rotvec(w: jax.Array) -> jax.Array:
    """Rotation matrix of a rotation vector (Rodrigues); smooth, with finite gradients, at 0."""
    th2 = jnp.sum(w * w)
    small = th2 < 1e-8
    th = jnp.sqrt(jnp.where(small, 1.0, th2))  # the untaken branch must not make NaN gradients
    k = jnp.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]], w.dtype)
    a = jnp.where(small, 1.0 - th2 / 6.0, jnp.sin(th) / th)
    b = jnp.where(small, 0.5 - th2 / 24.0, (1.0 - jnp.cos(th)) / jnp.where(small, 1.0, th2))
    return jnp.eye(3, dtype=w.dtype) + a * k + b * (k @ k)


# ----------------------------------------------------------------------------------------
# The static structure of hand + object (host side, built once)
# ----------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, eq=False)
class Realiser:
    """Hand and object prepared for realisation: numpy tables (static) and device arrays.

    Build with :meth:`Realiser.build`; hashes by identity so it can be closed over by jit.
    """

    hand: object  # fsjax.hand.Hand
    obj: ObjectModel
    settings: RealisationSettings
    geom_type: np.ndarray  # (G,) mjtGeom
    geom_size: np.ndarray  # (G, 3)
    geom_role: np.ndarray  # (G,) _PAD/_DISTAL/_PROXIMAL/_PALM
    geom_finger: np.ndarray  # (G,) finger index, -1 for the palm
    pad_geom: np.ndarray  # (K,) the pad geom of each finger
    site_id: np.ndarray  # (K,) site fingertip_k
    flex_coord: np.ndarray  # (K,) actuated index of each finger's flexion
    shape_coords: np.ndarray  # (n,) actuated indices that are not flexions (Barrett: spread)
    prox_joint: np.ndarray  # (K,) qpos index of the proximal joint
    dist_joint: np.ndarray  # (K,) qpos index of the distal joint
    prox_ratio: np.ndarray  # (K,) d prox / d flexion of the nominal coupling
    dist_ratio: np.ndarray  # (K,) d dist / d flexion
    dist_upper: np.ndarray  # (K,) distal joint upper limit
    act_joint: np.ndarray  # (U,) qpos index driven by each actuator
    centres: jax.Array  # (S, 3) float32
    radii: jax.Array  # (S,) float32
    span: float  # largest fingertip distance the hand reaches, m

    @staticmethod
    def build(hand, obj: ObjectModel, settings: RealisationSettings = RealisationSettings()) -> "Realiser":
        """Read the finger structure from the hand's MJCF and put both on the device."""
        model = hand.model
        K = hand.num_fingers
        site_id = np.array([mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, n) for n in hand.site_names])
        if np.any(site_id < 0):
            raise ValueError(f"hand {hand.name!r} lacks fingertip sites {hand.site_names}")
        pad_geom = np.array([mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, f"pad_{k}") for k in range(K)])
        if np.any(pad_geom < 0):
            raise ValueError(f"hand {hand.name!r} needs geoms pad_0..pad_{K - 1}")
        dist_body = model.site_bodyid[site_id]
        if np.any(model.geom_bodyid[pad_geom] != dist_body):
            raise ValueError("each pad_k must belong to the body of site fingertip_k")
        prox_body = model.body_parentid[dist_body]

        def body_joint(b):
            if model.body_jntnum[b] != 1:
                raise ValueError(f"body {model.body(b).name!r} must have exactly one joint")
            return int(model.jnt_qposadr[model.body_jntadr[b]])

        dist_joint = np.array([body_joint(b) for b in dist_body])
        prox_joint = np.array([body_joint(b) for b in prox_body])
        coupling = np.asarray(hand.coupling)
        flex_coord = np.array([int(np.argmax(np.abs(coupling[j]))) for j in prox_joint])
        for k in range(K):
            drives = np.nonzero(np.abs(coupling[:, flex_coord[k]]) > 0)[0]
            if not set(drives) <= {prox_joint[k], dist_joint[k]}:
                raise ValueError(f"flexion coordinate of finger {k} drives joints of other fingers")
        shape_coords = np.array([a for a in range(hand.num_actuated) if a not in set(flex_coord)], dtype=np.int64)
        prox_ratio = coupling[prox_joint, flex_coord]
        dist_ratio = coupling[dist_joint, flex_coord]
        if np.any(prox_ratio <= 0):
            raise ValueError("flexion must close the proximal joint with a positive ratio")
        jnt_of_qpos = {int(model.jnt_qposadr[j]): j for j in range(model.njnt)}
        dist_upper = np.array([model.jnt_range[jnt_of_qpos[j], 1] for j in dist_joint])

        geometry = hand.geometry  # raises on geom types without a distance function
        finger = geometry.finger
        role = np.where(finger < 0, _PALM, np.where(geometry.distal, _DISTAL, _PROXIMAL))
        role[pad_geom] = _PAD
        gtype = geometry.type
        act_joint = np.array([int(model.jnt_qposadr[model.actuator_trnid[u, 0]]) for u in range(model.nu)])

        # The largest fingertip spread, from random configurations (host, once).
        rng = np.random.default_rng(0)
        qs = hand.sample_q(rng, 256)
        tips = np.asarray(jax.jit(jax.vmap(lambda q: hand.grasp_contacts(q)[0]))(jnp.asarray(qs, jnp.float32)))
        span = float(np.max(np.linalg.norm(tips[:, :, None] - tips[:, None], axis=-1)))

        hand.kinematics  # raises unless the hand is a fixed-base tree of hinges
        return Realiser(
            hand=hand, obj=obj, settings=settings,
            geom_type=gtype, geom_size=np.asarray(model.geom_size, np.float64), geom_role=role,
            geom_finger=finger, pad_geom=pad_geom, site_id=site_id, flex_coord=flex_coord,
            shape_coords=shape_coords, prox_joint=prox_joint, dist_joint=dist_joint,
            prox_ratio=prox_ratio, dist_ratio=dist_ratio, dist_upper=dist_upper, act_joint=act_joint,
            centres=jnp.asarray(obj.centres, jnp.float32), radii=jnp.asarray(obj.radii, jnp.float32),
            span=span,
        )

    # -- masks -----------------------------------------------------------------------------
    @property
    def num_fingers(self) -> int:
        return int(self.pad_geom.shape[0])

    def _mask(self, roles) -> np.ndarray:
        """(K, G) bool: geoms of finger k with one of the given roles."""
        K = self.num_fingers
        return np.stack([(self.geom_finger == k) & np.isin(self.geom_role, roles) for k in range(K)])


# ----------------------------------------------------------------------------------------
# Kinematics and distances (one configuration)
# ----------------------------------------------------------------------------------------


def _kinematics(rz: Realiser, qpos: jax.Array):
    """Forward kinematics of the hand for one qpos (J,): geom frames (G,3), (G,3,3), sites (K,3).

    :meth:`fsjax.hand.Hand.link_frames`, written out over the static tree: a much smaller
    graph than ``mjx.kinematics`` (which also fills every other Data field), so the many
    closing evaluations compile in seconds instead of minutes.
    """
    return rz.hand.link_frames(qpos)


def _geom_phi(rz: Realiser, geom_xpos, geom_xmat, centres_h, geoms=None) -> tuple[jax.Array, jax.Array]:
    """Signed distance (G',) of hand geoms to the sphere union, and each one's nearest sphere.

    ``geoms``: static indices of the geoms to evaluate (default all G); the others get +inf.
    """
    G = rz.geom_type.shape[0]
    geoms = np.arange(G) if geoms is None else np.asarray(geoms)
    size = jnp.asarray(rz.geom_size, centres_h.dtype)
    phi = jnp.full((G, centres_h.shape[0]), jnp.inf, centres_h.dtype)
    for gtype in np.unique(rz.geom_type[geoms]):
        idx = geoms[rz.geom_type[geoms] == gtype]
        local = jnp.einsum("gji,gsj->gsi", geom_xmat[idx], centres_h[None] - geom_xpos[idx][:, None])
        phi = phi.at[idx].set(jax.vmap(GEOM_SDF[int(gtype)])(local, size[idx]) - rz.radii[None])
    return jnp.min(phi, axis=1), jnp.argmin(phi, axis=1)


def _masked_min(phi: jax.Array, mask: np.ndarray) -> jax.Array:
    """(K,) minimum of phi (G,) over each finger's masked geoms."""
    return jnp.min(jnp.where(jnp.asarray(mask), phi[None], jnp.inf), axis=1)


def _box_contact(local: jax.Array, half: jax.Array) -> jax.Array:
    """Unit direction (3,), in the box frame, from the box towards a point ``local``."""
    cl = jnp.clip(local, -half, half)
    diff = local - cl
    dn = jnp.linalg.norm(diff)
    q = jnp.abs(local) - half
    axis = jnp.argmax(q)
    inside_dir = jnp.zeros(3, local.dtype).at[axis].set(jnp.sign(local[axis]) + (local[axis] == 0))
    return jnp.where(dn > 1e-9, diff / jnp.maximum(dn, 1e-12), inside_dir)


def _generic_contact(rz: Realiser, g: int, local: jax.Array) -> jax.Array:
    """Direction from geom g (its frame) to the point ``local``: the SDF gradient."""
    if int(rz.geom_type[g]) == int(mujoco.mjtGeom.mjGEOM_BOX):
        return _box_contact(local, jnp.asarray(rz.geom_size[g], local.dtype))
    grad = jax.grad(lambda x: GEOM_SDF[int(rz.geom_type[g])](x, jnp.asarray(rz.geom_size[g], x.dtype)))(local)
    return grad / jnp.maximum(jnp.linalg.norm(grad), 1e-12)


# ----------------------------------------------------------------------------------------
# The pipeline state and its stages
# ----------------------------------------------------------------------------------------


class Closure(NamedTuple):
    """The hand after open-and-close (hand frame), for one grasp."""

    qpos: jax.Array  # (J,) joint positions
    phi: jax.Array  # (G,) signed distance of every hand geom to the object
    sphere: jax.Array  # (G,) nearest object sphere of every geom
    geom_xpos: jax.Array  # (G, 3)
    geom_xmat: jax.Array  # (G, 3, 3)
    site: jax.Array  # (K, 3) fingertip site positions
    blocked: jax.Array  # (K,) finger collides even fully open
    missed: jax.Array  # (K,) finger closed to its limit without a distal contact
    breakaway: jax.Array  # (K,) proximal link stopped on the object, distal closed on
    palm_phi: jax.Array  # () distance of the palm/knuckle geoms to the object
    flex: jax.Array  # (K,) flexion where phase 0 stopped (first contact, or the upper limit)
    hit: jax.Array  # (K,) phase 0 found a contact
    dist: jax.Array  # (K,) distal joint value at the end (breakaway fingers: phase 1's result)
    hit_dist: jax.Array  # (K,) phase 1 found a distal contact


def _pose_apply(rot, trans, centre, z, rz: Realiser):
    """Perturbed hand pose: rotation about the contact centroid, then translation."""
    s = rz.settings
    dr = _rotvec(z[:3] * s.rot_scale)
    r = dr @ rot
    t = dr @ (trans - centre) + centre + z[3:6] * s.pos_scale
    return r, t


def _close(rz: Realiser, q0: jax.Array, centres_h: jax.Array) -> Closure:
    """Open colliding fingers, then close all until contact, with breakaway (Sec. IV-D).

    Opening: a finger that collides at q0 is opened by proportional increments
    a0 - i/T (a0 - lower), i = 0..T (``open_steps``), to the first collision-free one.
    Closing, in two phases run by one scan: (1) every finger's flexion closes along the nominal
    coupling from its opened value until any of its links touches; (2) a finger whose
    proximal link touched first (and not its distal link) keeps its proximal joint and closes
    its distal joint alone until the distal link touches (breakaway).  Each phase finds the
    first contact by multisection: ``close_iters`` rounds of ``close_steps`` samples of the
    bracket, so the flexion resolution is range / (close_steps + 1)^close_iters.

    Args:
        q0: (A,) actuated coordinates to start from (Joint_g).
        centres_h: (S, 3) object sphere centres in the hand frame.
    """
    s = rz.settings
    hand = rz.hand
    dtype = centres_h.dtype
    K = rz.num_fingers
    m_fin = jnp.asarray(rz._mask([_PAD, _DISTAL, _PROXIMAL]))
    m_dist = jnp.asarray(rz._mask([_PAD, _DISTAL]))
    m_prox = jnp.asarray(rz._mask([_PROXIMAL]))
    palm = jnp.asarray(rz.geom_role == _PALM)
    lower = jnp.asarray(hand.lower[rz.flex_coord], dtype)
    upper = jnp.asarray(hand.upper[rz.flex_coord], dtype)
    prox_r = jnp.asarray(rz.prox_ratio, dtype)
    dist_r = jnp.asarray(rz.dist_ratio, dtype)
    dist_up = jnp.asarray(rz.dist_upper, dtype)
    base = hand.qpos(q0)  # (J,) spread etc. from q0
    pj, dj = rz.prox_joint, rz.dist_joint

    def qpos_of(prox, dist):
        return base.at[pj].set(prox).at[dj].set(jnp.minimum(dist, dist_up))

    finger_geoms = np.nonzero(rz.geom_finger >= 0)[0]  # the palm does not move while closing

    def phis(prox, dist, geoms=finger_geoms):
        xpos, xmat, _ = _kinematics(rz, qpos_of(prox, dist))
        return _geom_phi(rz, xpos, xmat, centres_h, geoms)[0]

    def masked(phi, mask):  # (G,), (K,G) -> (K,)
        return jnp.min(jnp.where(mask, phi[None], jnp.inf), axis=1)

    a0 = jnp.clip(q0[rz.flex_coord], lower, upper)

    # Opening: the first collision-free proportional increment per finger.
    frac = jnp.linspace(0.0, 1.0, s.open_steps + 1, dtype=dtype)
    a_cand = a0[None] - frac[:, None] * (a0 - lower)[None]  # (T_o+1, K)
    phi_open = jax.vmap(lambda a: phis(prox_r * a, dist_r * a))(a_cand)  # (T_o+1, G)
    free = jax.vmap(lambda p: masked(p, m_fin))(phi_open) >= 0.0  # (T_o+1, K)
    blocked = ~jnp.any(free, axis=0)
    a_open = jnp.take_along_axis(a_cand, jnp.argmax(free, axis=0)[None], axis=0)[0]
    a_open = jnp.where(blocked, lower, a_open)

    # Closing: per phase, joints are affine in the searched parameter x (K,):
    # prox = p0 + p1 x, dist = d0 + d1 x; contact = min phi over the phase's geoms <= 0.
    steps = s.close_steps
    fr = jnp.linspace(0.0, 1.0, steps + 1, dtype=dtype)[1:]

    def first_contact(p0, p1, d0, d1, mask, lo, hi):
        def rnd(carry, _):
            lo, hi, found = carry
            xs = lo[None] + fr[:, None] * (hi - lo)[None]  # (T, K)
            hit = jax.vmap(lambda x: masked(phis(p0 + p1 * x, d0 + d1 * x), mask))(xs) <= 0.0
            anyh = jnp.any(hit, axis=0)
            j = jnp.argmax(hit, axis=0)
            new_hi = jnp.take_along_axis(xs, j[None], axis=0)[0]
            new_lo = jnp.where(j == 0, lo, jnp.take_along_axis(xs, jnp.maximum(j - 1, 0)[None], axis=0)[0])
            return (jnp.where(anyh, new_lo, lo), jnp.where(anyh, new_hi, hi), found | anyh), None

        (lo, hi, found), _ = jax.lax.scan(rnd, (lo, hi, jnp.zeros(K, bool)), None, length=s.close_iters)
        return hi, found

    zeros = jnp.zeros(K, dtype)

    def phase(carry, ph):
        a_c, any_hit, brk = carry
        first = ph == 0
        prox_c = prox_r * a_c
        dist_c = jnp.minimum(dist_r * a_c, dist_up)
        p0 = jnp.where(first, zeros, prox_c)
        p1 = jnp.where(first, prox_r, zeros)
        d1 = jnp.where(first, dist_r, jnp.ones(K, dtype))
        mask = jnp.where(first, m_fin, m_dist)
        lo = jnp.where(first, a_open, dist_c)
        hi = jnp.where(first, upper, dist_up)
        x, found = first_contact(p0, p1, zeros, d1, mask, lo, hi)
        return (jnp.where(first, x, a_c), jnp.where(first, found, any_hit), brk), (x, found)

    init = (a_open, jnp.zeros(K, bool), jnp.zeros(K, bool))
    # phase 0 sets a_c; phase 1 closes the distal joints from there (used only on breakaway)
    (a_c, any_hit, _), (xs, founds) = jax.lax.scan(phase, init, jnp.arange(2))
    a_c = jnp.where(any_hit, a_c, upper)
    prox_c = prox_r * a_c
    dist_c = jnp.minimum(dist_r * a_c, dist_up)
    # which link stopped phase 0: recomputed cheaply from the final-state distances below
    dist_b = jnp.where(founds[1], xs[1], dist_up)

    # One evaluation at the end of phase 0 decides breakaway (proximal touched, distal not).
    phi_c = phis(prox_c, dist_c)
    breakaway = any_hit & (masked(phi_c, m_prox) <= 0.0) & (masked(phi_c, m_dist) > 0.0)
    dist_f = jnp.where(breakaway, dist_b, dist_c)
    missed = (~any_hit) | (breakaway & ~founds[1])

    qpos = qpos_of(prox_c, dist_f)
    xpos, xmat, site = _kinematics(rz, qpos)
    phi, sphere = _geom_phi(rz, xpos, xmat, centres_h)
    palm_phi = jnp.min(jnp.where(palm, phi, jnp.inf))
    return Closure(qpos=qpos, phi=phi, sphere=sphere, geom_xpos=xpos, geom_xmat=xmat,
                   site=site, blocked=blocked, missed=missed, breakaway=breakaway, palm_phi=palm_phi,
                   flex=a_c, hit=any_hit, dist=dist_f, hit_dist=founds[1])


class Contacts(NamedTuple):
    """Realised contacts of one grasp, in the HAND frame."""

    positions: jax.Array  # (K, 3) contact points on the object (fingertip site if none)
    normals: jax.Array  # (K, 3) inward object normals at them
    on_pad: jax.Array  # (K,) the finger touches the object with its pad
    touching: jax.Array  # (K,) the finger's distal link touches the object
    non_pad: jax.Array  # () some geom other than a pad touches the object


def _contacts(rz: Realiser, c: Closure, centres_h: jax.Array) -> Contacts:
    """Contact points and normals of each finger's distal link at the closed configuration.

    For the geom g nearest the object and its nearest sphere (centre x, radius r): the
    inward object normal is the unit vector u from g towards x, the contact point x - r u.
    """
    s = rz.settings
    m_dist = rz._mask([_PAD, _DISTAL])
    positions, normals = [], []
    for k in range(rz.num_fingers):
        idx = np.nonzero(m_dist[k])[0]
        phis = c.phi[idx]
        j = jnp.argmin(phis)
        pts, nrms = [], []
        for g in idx:
            sph = c.sphere[g]
            centre = centres_h[sph]
            local = c.geom_xmat[g].T @ (centre - c.geom_xpos[g])
            u = c.geom_xmat[g] @ _generic_contact(rz, int(g), local)
            pts.append(centre - rz.radii[sph] * u)
            nrms.append(u)
        touch = phis[j] <= s.contact_tol
        positions.append(jnp.where(touch, jnp.stack(pts)[j], c.site[k]))
        normals.append(jnp.stack(nrms)[j])
    touching = _masked_min(c.phi, m_dist) <= s.contact_tol
    on_pad = c.phi[rz.pad_geom] <= s.contact_tol
    # The distal shells must not touch; every other link must keep its clearance, because the
    # squeeze settles the object by millimetres and a link it then meets knocks it out.
    shell = jnp.asarray(rz.geom_role == _DISTAL)
    links = jnp.asarray(np.isin(rz.geom_role, (_PROXIMAL, _PALM)))
    non_pad = ((jnp.min(jnp.where(shell, c.phi, jnp.inf)) <= 0.0)
               | (jnp.min(jnp.where(links, c.phi, jnp.inf)) <= s.link_clearance))
    return Contacts(jnp.stack(positions), jnp.stack(normals), on_pad, touching, non_pad)


class Candidate(NamedTuple):
    """One grasp to realise (object frame unless said)."""

    targets: jax.Array  # (K, 3) planned contacts C_g*
    tips: jax.Array  # (K, 3) the manifold sample's fingertips, hand frame
    q0: jax.Array  # (A,) the sample's actuated coordinates Joint_g^


class Placement(NamedTuple):
    """The realisation of one grasp as it moves through the stages."""

    rot: jax.Array  # (3, 3) hand base orientation in the object frame (Pose_g), aligned
    trans: jax.Array  # (3,) hand base position, aligned
    align_rms: jax.Array  # () Kabsch residual
    align_ok: jax.Array  # () bool
    z: jax.Array  # (n,) optimised variables (pose and non-flexion joints), scaled
    rho_init: jax.Array  # () rho after the first open-and-close
    rho: jax.Array  # () rho at z


def align(rz: Realiser, p: Candidate) -> Placement:
    """Stage 1: Kabsch alignment of the sample's fingertips onto C_g* (Fig. 4)."""
    r, t, rms, cond = kabsch(p.tips, p.targets)
    ok = (rms <= rz.settings.align_tol) & (cond > MIN_CONDITION) & jnp.all(jnp.isfinite(r))
    r = jnp.where(ok, r, jnp.eye(3, dtype=r.dtype))
    t = jnp.where(ok, t, jnp.zeros(3, t.dtype))
    zero = jnp.zeros((), p.targets.dtype)
    return Placement(r, t, rms, ok, jnp.zeros(_num_vars(rz), p.targets.dtype), zero, zero)


def _perturbed(rz: Realiser, p: Candidate, st: Placement, z: jax.Array):
    """Hand pose (R, t) and actuated coordinates q for scaled variables z."""
    r, t = _pose_apply(st.rot, st.trans, p.targets.mean(axis=0), z, rz)
    q = p.q0
    if rz.shape_coords.size:
        sc = rz.shape_coords
        lo = jnp.asarray(rz.hand.lower[sc], q.dtype)
        hi = jnp.asarray(rz.hand.upper[sc], q.dtype)
        q = q.at[sc].set(jnp.clip(q[sc] + z[6:] * rz.settings.joint_scale, lo, hi))
    return r, t, q


def _closure_at(rz: Realiser, p: Candidate, st: Placement, z: jax.Array):
    """Open-and-close at the pose/joints given by z: rho^2 and the pieces (hand frame)."""
    r, t, q = _perturbed(rz, p, st, z)
    centres_h = (rz.centres - t) @ r  # R^T (c - t), row form
    c = _close(rz, q, centres_h)
    ct = _contacts(rz, c, centres_h)
    realised = ct.positions @ r.T + t
    rho2 = jnp.sum((realised - p.targets) ** 2)
    return rho2, c, ct


def _rho2_implicit(rz: Realiser, p: Candidate, st: Placement, z: jax.Array, c: Closure) -> jax.Array:
    """rho^2 at z, differentiable: the closure's first-contact joints by the implicit function.

    ``c`` is the closure computed at (a stop-gradient copy of) z.  Where finger k stopped at a
    contact, phi_k(x_k, z) = 0 defines its joint x_k(z) (phase 0: the flexion; breakaway: then
    the distal joint); one Newton step x = x* - (phi(x*, z) - [phi(x*, z)]) / [dphi/dx] with
    [.] = stop_gradient has value x* and derivative dx/dz = -(dphi/dz) / (dphi/dx), so forward
    or reverse autodiff of rho^2 gives the exact gradient of the piecewise-smooth closure.  The
    searches themselves are not differentiated.
    """
    sg = jax.lax.stop_gradient
    hand = rz.hand
    r, t, q = _perturbed(rz, p, st, z)
    centres_h = (rz.centres - t) @ r
    dtype = centres_h.dtype
    K = rz.num_fingers
    m_fin = jnp.asarray(rz._mask([_PAD, _DISTAL, _PROXIMAL]))
    m_dist = jnp.asarray(rz._mask([_PAD, _DISTAL]))
    prox_r = jnp.asarray(rz.prox_ratio, dtype)
    dist_r = jnp.asarray(rz.dist_ratio, dtype)
    dist_up = jnp.asarray(rz.dist_upper, dtype)
    base = hand.qpos(q)
    pj, dj = rz.prox_joint, rz.dist_joint
    finger_geoms = np.nonzero(rz.geom_finger >= 0)[0]

    def qpos_of(prox, dist):
        return base.at[pj].set(prox).at[dj].set(jnp.minimum(dist, dist_up))

    def masked(phi, mask):
        return jnp.min(jnp.where(mask, phi[None], jnp.inf), axis=1)

    def phis(qpos):
        xpos, xmat, _ = _kinematics(rz, qpos)
        return _geom_phi(rz, xpos, xmat, centres_h, finger_geoms)[0]

    def newton(fun, x, active):
        val, slope = jax.jvp(fun, (x,), (jnp.ones(K, dtype),))
        slope = sg(slope)
        ok = active & (jnp.abs(slope) > 1e-4)  # grazing contact: no usable sensitivity
        step = (val - sg(val)) / jnp.where(ok, slope, 1.0)
        return jnp.where(ok, x - step, x)

    a = newton(lambda a_: masked(phis(qpos_of(prox_r * a_, dist_r * a_)), m_fin), sg(c.flex), c.hit)
    prox = prox_r * a
    brk = c.breakaway & c.hit_dist
    d = newton(lambda d_: masked(phis(qpos_of(prox, d_)), m_dist), sg(c.dist), brk)
    dist = jnp.where(c.breakaway, d, jnp.minimum(dist_r * a, dist_up))
    qpos = qpos_of(prox, dist)
    xpos, xmat, site = _kinematics(rz, qpos)
    phi, sphere = _geom_phi(rz, xpos, xmat, centres_h)
    c2 = c._replace(qpos=qpos, phi=phi, sphere=sg(sphere), geom_xpos=xpos, geom_xmat=xmat, site=site)
    ct = _contacts(rz, c2, centres_h)
    realised = ct.positions @ r.T + t
    return jnp.sum((realised - p.targets) ** 2)


def _num_vars(rz: Realiser) -> int:
    return 6 + int(rz.shape_coords.size)


def _penalty(c: Closure, ct: Contacts) -> jax.Array:
    """1 where the closure is not a clean pad grasp (used to rank optimisation iterates)."""
    bad = jnp.any(c.blocked) | jnp.any(c.missed) | ct.non_pad | ~jnp.all(ct.on_pad)
    return bad.astype(jnp.float32)


def optimise(rz: Realiser, p: Candidate, st: Placement) -> tuple[Placement, Closure, Contacts, jax.Array]:
    """Stages 2-3: open-and-close, then minimise rho = ||C_g+ - C_g*|| (Sec. IV-D).

    Variables: the pose (rotation about the contacts' centroid, translation) and the
    non-flexion joints (the Barrett spread); the flexions follow from closing.  Gradient:
    ``settings.gradient == "implicit"`` (default) is reverse-mode autodiff of rho^2 through
    one closure whose first-contact joints are differentiated implicitly
    (:func:`_rho2_implicit`); ``"fd"`` is the paper's numerical gradient, central differences
    in every variable, 2n + 1 closures per step as one vmap (probe 0 is the current point).
    optax Adam either way.
    The best evaluated iterate (clean pad grasps first, then lowest rho) is kept, so the
    optimisation never returns a worse grasp than the plain alignment.  The closure is
    traced once (one vmapped call inside one scan), which keeps the compile short.
    """
    s = rz.settings
    if s.gradient not in ("implicit", "fd"):
        raise ValueError(f"gradient must be 'implicit' or 'fd', got {s.gradient!r}")
    n = _num_vars(rz)
    dtype = p.targets.dtype
    h = s.fd_step
    eye = jnp.eye(n, dtype=dtype) * h
    probes = jnp.concatenate([jnp.zeros((1, n), dtype), eye, -eye])  # (2n+1, n)
    opt = optax.adam(s.opt_lr)
    steps = max(s.opt_steps, 0) + 1  # the last round only evaluates

    def evaluate(z):
        if s.opt_steps > 0 and s.gradient == "implicit":
            rho2, c, ct = _closure_at(rz, p, st, jax.lax.stop_gradient(z))
            grad = jax.grad(lambda zz: _rho2_implicit(rz, p, st, zz, c))(z)
            return (rho2, c, ct), grad
        if s.opt_steps > 0:
            rho2, c, ct = jax.vmap(lambda dz: _closure_at(rz, p, st, z + dz))(probes)
            grad = (rho2[1:n + 1] - rho2[n + 1:]) / (2.0 * h)
            first = jax.tree_util.tree_map(lambda x: x[0], (rho2, c, ct))
            return first, grad
        return _closure_at(rz, p, st, z), jnp.zeros(n, dtype)

    def step(carry, _):
        z, opt_state, best = carry
        (rho2, c, ct), grad = evaluate(z)
        score = jnp.sqrt(rho2) + _penalty(c, ct)
        better = score < best[0]
        best = jax.tree_util.tree_map(lambda new, old: jnp.where(better, new, old),
                                      (score, z, jnp.sqrt(rho2), c, ct), best)
        upd, opt_state = opt.update(grad, opt_state, z)
        return (optax.apply_updates(z, upd), opt_state, best), jnp.sqrt(rho2)

    z0 = st.z
    (rho2_0, c0, ct0), _ = jax.eval_shape(evaluate, z0)
    init_best = (jnp.asarray(jnp.inf, dtype), z0, jnp.zeros((), dtype),
                 jax.tree_util.tree_map(lambda x: jnp.zeros(x.shape, x.dtype), c0),
                 jax.tree_util.tree_map(lambda x: jnp.zeros(x.shape, x.dtype), ct0))
    (_, _, best), trace = jax.lax.scan(step, (z0, opt.init(z0), init_best), None, length=steps)
    _, z_best, rho_best, c, ct = best
    return st._replace(z=z_best, rho_init=trace[0], rho=rho_best), c, ct, trace


class Outcome(NamedTuple):
    """Everything realisation reports for one grasp (object frame)."""

    rot: jax.Array  # (3, 3) hand base orientation
    trans: jax.Array  # (3,) hand base position
    q: jax.Array  # (A,) actuated coordinates (non-flexion ones optimised)
    qpos: jax.Array  # (J,) hand joints
    positions: jax.Array  # (K, 3) realised contacts C_g+
    normals: jax.Array  # (K, 3) inward normals at C_g+
    on_pad: jax.Array  # (K,) bool
    rho_init: jax.Array  # () ||C_g+ - C_g*|| after alignment and closing
    rho: jax.Array  # () after contact optimisation
    align_rms: jax.Array  # ()
    surface_dist: jax.Array  # (K,) |signed distance| of the planned contacts to the object
    reason: jax.Array  # () int32, geometric reason code (0..7)
    breakaway: jax.Array  # (K,)


def verdict(rz: Realiser, p: Candidate, st: Placement, c: Closure, ct: Contacts) -> Outcome:
    """Stage 4: the geometric verdict of Sec. V-A at the optimised configuration."""
    r, t, q = _perturbed(rz, p, st, st.z)
    sd = jnp.min(jnp.linalg.norm(p.targets[:, None] - rz.centres[None], axis=-1) - rz.radii[None], axis=1)
    off = jnp.any(jnp.abs(sd) > rz.settings.surface_tol) | ~jnp.all(jnp.isfinite(p.targets))
    reason = jnp.select(
        [off, ~st.align_ok, c.palm_phi < 0.0, jnp.any(c.blocked), jnp.any(c.missed) | ~jnp.all(ct.touching),
         ct.non_pad | ~jnp.all(ct.on_pad)],
        [OFF_OBJECT, ALIGN_FAILED, PALM, BLOCKED, MISSED, NON_PAD], OK)
    return Outcome(
        rot=r, trans=t, q=q, qpos=c.qpos, positions=ct.positions @ r.T + t, normals=ct.normals @ r.T,
        on_pad=ct.on_pad, rho_init=st.rho_init, rho=st.rho, align_rms=st.align_rms,
        surface_dist=jnp.abs(sd), reason=reason.astype(jnp.int32), breakaway=c.breakaway)


def realise_one(rz: Realiser, p: Candidate) -> Outcome:
    """The whole realisation of one grasp: ``align -> optimise (open, close) -> verdict``."""
    return realise_traced(rz, p)[0]


def realise_traced(rz: Realiser, p: Candidate) -> tuple[Outcome, jax.Array]:
    """:func:`realise_one` and rho at every evaluated iterate of the optimisation
    ``(opt_steps + 1,)`` (the realisation curve of Fig. 13)."""
    st = align(rz, p)
    st, c, ct, trace = optimise(rz, p, st)
    return verdict(rz, p, st, c, ct), trace


def make_realise_kernel(rz: Realiser):
    """A jitted, vmapped ``(targets (C,K,3), tips (C,K,3), q0 (C,A)) -> Outcome`` (leading C)."""
    return jax.jit(jax.vmap(lambda a, b, c: realise_one(rz, Candidate(a, b, c))))


def make_collision_check(rz: Realiser):
    """Restart rule (c) of Sec. V-A as a pure, jittable function.

    Returns ``check(targets (..., K, 3), tips (..., K, 3), q (..., A)) -> (...,) bool``: True
    when the hand, aligned by Kabsch (sample fingertips ``tips`` in the hand frame onto the
    contacts ``targets`` in the object frame) with the sample's joints ``q`` (nominal coupling),
    touches the object at no link but the fingertip (distal) links, which realisation opens
    if they collide (Sec. IV-D).  "Touches" is a signed distance <= -``settings.contact_tol``.
    Cost: one kinematics and G x S box distances per grasp.
    """
    tol = rz.settings.contact_tol

    def one(targets, tips, q):
        phi, rms, cond = aligned_clearance(rz.hand, tips, targets, q, rz.centres, rz.radii)
        return (rms <= rz.settings.align_tol) & (cond > MIN_CONDITION) & (phi > -tol)

    def check(targets, tips, q):
        batch = targets.shape[:-2]
        f = one
        for _ in batch:
            f = jax.vmap(f)
        return f(targets, tips, q)

    return check


# ----------------------------------------------------------------------------------------
# Host API
# ----------------------------------------------------------------------------------------


def _mat_to_quat(r: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 4) unit quaternions, wxyz (MuJoCo's order)."""
    flat = r.reshape(-1, 3, 3)
    out = np.zeros((flat.shape[0], 4))
    for i, m in enumerate(flat):
        mujoco.mju_mat2Quat(out[i], np.ascontiguousarray(m, np.float64).reshape(9))
    return out.reshape(r.shape[:-2] + (4,))


def size_problem(rz: Realiser) -> str:
    """A non-empty message when the object cannot be grasped by this hand at all.

    Too large: its smallest bounding-box side exceeds the largest fingertip spread the hand
    reaches.  Too small: its largest side is shorter than a pad's width (no three pads fit).
    """
    ext = np.asarray(rz.obj.extent)
    if ext.min() > rz.span:
        return f"object too large: smallest extent {ext.min():.3f} m > hand span {rz.span:.3f} m"
    if ext.max() < rz.hand.pad_size[1]:
        return f"object too small: largest extent {ext.max():.4f} m < pad width {rz.hand.pad_size[1]} m"
    return ""


_CODE_TREES: dict = {}


def _code_tree(manifold) -> cKDTree:
    """k-d tree of the manifold's codes (host), built once per manifold (by its samples' key)."""
    key = (manifold.key, manifold.size)
    if key not in _CODE_TREES:
        if len(_CODE_TREES) >= 4:
            _CODE_TREES.pop(next(iter(_CODE_TREES)))
        _CODE_TREES[key] = cKDTree(np.asarray(manifold.codes, np.float64))
    return _CODE_TREES[key]


def candidates(manifold, symmetries, positions: np.ndarray, normals: np.ndarray, neighbours: int):
    """Hand configurations to realise the contacts with: Sec. IV-D's nearest sample, widened.

    For every finger assignment ``perm`` the hand's symmetry allows (finger f takes contact
    ``perm[f]``), the ``neighbours`` manifold samples nearest to the assigned contacts' code.

    Args:
        manifold: the :class:`fsjax.reachability.ReachabilityManifold`.
        symmetries: the hand's finger permutations (``Hand.symmetries``), identity first.
        positions, normals: (n, K, 3) contacts and inward normals.
        neighbours: samples per assignment.

    Returns:
        ``sample (n, P)``, ``perm (n, P)`` (index into ``symmetries``) and the exact code
        ``residual (n, P)``, P = len(symmetries) x neighbours, nearest first per assignment.
    """
    from fsjax.reachability import encode_np

    tree = _code_tree(manifold)
    k = int(min(neighbours, manifold.size))
    samples, perms, residuals = [], [], []
    for j, perm in enumerate(symmetries):
        perm = list(perm)
        codes = encode_np(positions[:, perm], normals[:, perm], manifold.settings.normal_weight,
                          manifold.settings.normal_code)
        dist, idx = tree.query(codes, k=k)
        dist, idx = dist.reshape(len(codes), k), idx.reshape(len(codes), k)
        samples.append(idx)
        residuals.append(dist)
        perms.append(np.full_like(idx, j))
    return (np.concatenate(samples, 1).astype(np.int32), np.concatenate(perms, 1).astype(np.int32),
            np.concatenate(residuals, 1))


def _padded_calls(fn, args, chunk: int):
    """fn on (n, ...) arrays in chunks of one compiled size, the last padded; outputs (n, ...).

    On an accelerator every chunk is ``chunk`` long; on a CPU, where a call's cost grows with
    its size, chunks of at most ``CPU_CHUNK``, so that padding wastes little.  Either way one
    compile serves every round of a synthesis."""
    size = int(chunk)
    if jax.default_backend() == "cpu":
        size = min(size, CPU_CHUNK)
    return chunked_calls(fn, args, size)


CPU_CHUNK = 64  # rows per realisation call on a CPU


def hypotheses_per_call(rz: Realiser, chunk: int = 1024) -> int:
    """Hypotheses whose realised candidates fill one call of :func:`realise`'s kernels."""
    rows = min(chunk, CPU_CHUNK) if jax.default_backend() == "cpu" else chunk
    return max(1, rows // max(rz.settings.realised, 1))
_SHARED_KERNELS: dict = {}


def _shared_kernels(rz: Realiser):
    """Jitted collision check and realisation taking the object's spheres as arguments, one
    pair per hand, settings and sphere count: every object of that size reuses the compile."""
    key = (id(rz.hand), rz.settings, int(rz.radii.shape[0]))
    if key not in _SHARED_KERNELS:
        template = rz  # only its hand, settings and static tables are read inside

        def bound(centres, radii):
            return dataclasses.replace(template, centres=centres, radii=radii)

        def vmapped(settings):
            def one(c, r, a, b, q):
                return realise_one(dataclasses.replace(bound(c, r), settings=settings), Candidate(a, b, q))
            return persistent_jit(jax.vmap(one, in_axes=(None, None, 0, 0, 0)), name="realisation.realise",
                                  identity=_kernel_identity(rz, settings))

        check = persistent_jit(lambda c, r, t, tips, q: make_collision_check(bound(c, r))(t, tips, q),
                               name="realisation.check", identity=_kernel_identity(rz, rz.settings))
        realise = vmapped(rz.settings)
        plain = vmapped(dataclasses.replace(rz.settings, opt_steps=0)) if rz.settings.opt_steps > 0 else realise
        _SHARED_KERNELS[key] = (check, realise, plain)
    return _SHARED_KERNELS[key]


def _kernel_identity(rz: Realiser, settings: RealisationSettings) -> str:
    """What a shared kernel closes over: the hand, the settings and the static tables."""
    tables = [v for f in dataclasses.fields(rz) if isinstance(v := getattr(rz, f.name), np.ndarray)]
    return cache_key(hand=rz.hand.digest, settings=repr(settings), tables=array_digest(*tables), span=rz.span)


@dataclasses.dataclass(frozen=True, eq=False)
class Kernels:
    """The compiled pieces realisation runs, bound to one object's spheres."""

    check: object  # (targets, tips, q) -> free, the collision check of make_collision_check
    realise: object  # (targets, tips, q0) -> Outcome, realise_one vmapped
    plain: object  # the same without the contact optimisation (opt_steps = 0)

    @staticmethod
    def build(rz: Realiser) -> "Kernels":
        check, realise, plain = _shared_kernels(rz)
        c, r = rz.centres, rz.radii
        return Kernels(check=lambda t, tips, q: check(c, r, t, tips, q),
                       realise=lambda a, b, q: realise(c, r, a, b, q),
                       plain=lambda a, b, q: plain(c, r, a, b, q))


def _realised_quality(rz: Realiser, positions: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """Q of realised contacts (n, K, 3): the batched kernel where it is exact (K = 3), else the
    exact reference (the walk for K >= 4 is only an upper bound)."""
    if len(positions) == 0:
        return np.zeros(0)
    normals = normals / np.linalg.norm(normals, axis=-1, keepdims=True)
    args = dict(center=rz.obj.com, mu=rz.obj.mu, radius=rz.obj.radius)
    if rz.num_fingers == 3:
        return np.asarray(_quality.l1_quality(positions, normals, **args), np.float64)
    return _quality.l1_quality_exact(positions, normals, **args)


def realise(rz: Realiser, manifold, positions, normals, *, kernels: Kernels | None = None,
            chunk: int = 1024, settle: Optional[Callable] = None) -> dict:
    """Realise planned contacts (Sec. IV-D) and give the paper's verdict, several candidates each.

    Per hypothesis: the :func:`candidates`, restart rule (c) on each one's aligned hand
    (:func:`make_collision_check`), then the ``settings.realised`` best (collision free
    first, then nearest) and collision free are aligned and closed, then optimised
    (:func:`realise_one`) only for the hypotheses none of whose plain closures passes every
    verdict (``settings.optimise_all`` optimises every one), and the one with the best verdict
    is kept: clean, force closed and bearing the load (``settings.hold_ratio``) with the
    largest force resistance, else the one that got furthest.  With ``settle``, a candidate
    bearing the load must also stay put while the hand closes on the free object: the
    candidates are tried in that order until one moves it at most ``settings.settle_limit``
    (else ``Reason.PUSHED``).

    Args:
        rz: the prepared hand + object (:func:`for_problem`).
        manifold: the problem's reachability manifold.
        positions, normals: (n, K, 3) planned contacts C_g* and inward normals (object frame).
        kernels: compiled :class:`Kernels` to reuse (built if None).
        chunk: grasps per device call (one compiled size).
        settle: ``settle(hand_pos (m,3), hand_quat (m,4) wxyz, hand_qpos (m,J)) -> (m,)``, how far
            (m) closing the hand moves the free object (:func:`fsjax.dynamic.settle_check`);
            None skips the check.

    Returns:
        named (n, ...) arrays: ``ok`` (passed every verdict: reason ``ACCEPTED``), ``reason``
        (:class:`fsjax.grasps.Reason`), the chosen candidate's ``perm (n, K)`` (finger f took
        contact perm[f]), ``sample``, ``joints (n, A)``, ``residual``, and its realisation:
        ``hand_pos``, ``hand_quat`` (wxyz), ``hand_rot``, ``hand_q``, ``hand_qpos``,
        ``contacts``, ``contact_normals``, ``on_pad``, ``breakaway``, ``rho_init``, ``rho``,
        ``align_rms``, ``surface_dist``, ``quality`` (realised Q, NaN unless clean),
        ``force_resistance`` (NaN unless force closed), ``closing_shift`` (the ``settle``
        shift, NaN unless measured), and the funnel of the candidates: ``any_free``,
        ``any_clean``, ``any_force_closed``, ``any_load_bearing`` (n,) bool.

    Bad rows (non-finite contacts) get a reason code, not an error; inconsistent shapes raise.
    """
    hand = rz.hand
    s = rz.settings
    pos = np.asarray(positions, np.float64)
    nrm = np.asarray(normals, np.float64)
    K = rz.num_fingers
    if pos.ndim != 3 or pos.shape[1:] != (K, 3) or nrm.shape != pos.shape:
        raise ValueError(f"positions and normals must be (n, {K}, 3) for hand {hand.name!r}, got "
                         f"{pos.shape}, {nrm.shape}")
    if manifold.num_fingers != K:
        raise ValueError(f"the manifold is for K = {manifold.num_fingers} fingers, the hand has {K}")
    n = len(pos)
    kernels = Kernels.build(rz) if kernels is None else kernels
    bad = ~np.all(np.isfinite(pos).reshape(n, -1) & np.isfinite(nrm).reshape(n, -1), axis=1)
    pos = np.where(bad[:, None, None], rz.obj.com, pos)
    nrm = np.where(bad[:, None, None], np.array([0.0, 0.0, 1.0]), nrm)
    sample, perm_id, resid = candidates(manifold, hand.symmetries, pos, nrm, s.neighbours)
    P = sample.shape[1]
    perms = np.asarray(hand.symmetries)[perm_id]  # (n, P, K)
    targets = np.take_along_axis(pos[:, None], perms[..., None], axis=2)  # (n, P, K, 3)
    tips = np.asarray(manifold.positions)[sample]
    q0 = np.asarray(manifold.joints)[sample]
    free = _padded_calls(kernels.check, [targets.reshape(-1, K, 3), tips.reshape(-1, K, 3),
                                         q0.reshape(-1, q0.shape[-1])], chunk).reshape(n, P)
    M = int(min(max(s.realised, 1), P))
    Me = int(min(M * max(s.tiers, 1), P))  # every tier's candidates, tier t in columns [tM, (t+1)M)
    order = np.argsort(np.where(free, 0.0, 1e3) + resid, axis=1, kind="stable")[:, :Me]  # (n, Me)
    tier_of = np.arange(Me) // M

    def pick(a):
        return np.take_along_axis(a, order.reshape(order.shape + (1,) * (a.ndim - 2)), axis=1)

    t_m, tips_m, q_m, free_m = pick(targets), pick(tips), pick(q0), pick(free)

    def judged(kernel, rows, tier):
        """Realise the collision-free candidates of tier ``tier`` of hypotheses ``rows`` with
        ``kernel``: outcomes (r, Me, ...), reason, realised Q and force resistance (r, Me).  A
        colliding candidate is not realised: it keeps its aligned targets and NaN measures;
        the other tiers' candidates are ``NOT_RUN``."""
        cols = tier_of == tier
        run = free_m[rows] & ~bad[rows, None] & cols
        o = _unrealised(t_m[rows], q_m[rows], hand.num_joints)
        if run.any():
            got = _padded_calls(kernel, [t_m[rows][run], tips_m[rows][run], q_m[rows][run]], chunk)
            o = Outcome(*[_scatter_mask(a, run, np.asarray(b)) for a, b in zip(o, got)])
        reason = np.where(run, o.reason, np.where(cols, COLLIDING, NOT_RUN)).astype(np.int64)
        reason[bad[rows]] = OFF_OBJECT
        clean = reason == OK
        quality = np.full((len(rows), Me), np.nan)
        quality[clean] = _realised_quality(rz, o.positions[clean].astype(np.float64),
                                           o.normals[clean].astype(np.float64))
        reason[clean & ~_quality.force_closed(quality)] = NOT_FC
        resistance = np.full((len(rows), Me), np.nan)
        closed = reason == OK
        if s.hold_ratio > 0 and closed.any():
            resistance[closed] = _quality.force_resistance_exact(
                o.positions[closed].astype(np.float64), o.normals[closed].astype(np.float64),
                center=rz.obj.com, mu=rz.obj.mu)
            reason[closed & ~(resistance >= s.hold_ratio)] = WEAK
        shift = np.full((len(rows), Me), np.nan)
        return [o, reason, quality, resistance, shift]

    def settled(part):
        """The settle check (if any) on a part's load-bearing candidates."""
        o, reason, quality, resistance, _ = part
        if settle is not None and s.settle_limit > 0:
            part[1], part[4] = _settled(settle, s.settle_limit, o, reason, resistance if s.hold_ratio > 0 else quality)
        return part

    def merged(full, rows, tier, part):
        """``full`` with tier ``tier``'s columns of hypotheses ``rows`` taken from ``part``."""
        cols = np.flatnonzero(tier_of == tier)

        def one(a, b):
            a = np.array(a, copy=True)
            a[rows[:, None], cols[None]] = np.asarray(b)[:, cols]
            return a

        return [jax.tree_util.tree_map(one, full[0], part[0])] + [one(a, b) for a, b in zip(full[1:], part[1:])]

    # The plain align-and-close of the first tier; the next tier only for the hypotheses none
    # of whose candidates passed every verdict, and then the optimisation of the first tier for
    # those none of whose candidates passed.
    rows = np.arange(n)
    full = judged(kernels.realise if s.optimise_all else kernels.plain, rows, 0)
    load_bearing = np.any(full[1] == OK, axis=1)
    full = settled(full)

    def retry(full, kernel, tier):
        """Tier ``tier`` again with ``kernel`` for the hypotheses none of whose candidates passed
        and which have a collision-free candidate there."""
        again = rows[~np.any(full[1] == OK, axis=1) & ~bad]
        again = again[np.any(free_m[again] & (tier_of == tier), axis=1)]
        if not again.size:
            return full
        part = judged(kernel, again, tier)
        load_bearing[again] |= np.any(part[1] == OK, axis=1)
        return merged(full, again, tier, settled(part))

    for tier in range(1, int(tier_of[-1]) + 1):
        full = retry(full, kernels.realise if s.optimise_all else kernels.plain, tier)
    if s.opt_steps > 0 and not s.optimise_all:
        full = retry(full, kernels.realise, 0)
    o, reason, quality, resistance, shift = full
    merit = resistance if s.hold_ratio > 0 else quality
    # The best candidate: accepted ones by the load they bear (else realised Q), the others by
    # how far they got.
    score = np.where(reason == OK, 1e6 + np.nan_to_num(merit, nan=0.0), reason.astype(np.float64))
    best = np.argmax(score, axis=1)

    def chosen(a):
        return np.take_along_axis(a, best.reshape((n, 1) + (1,) * (a.ndim - 2)), axis=1)[:, 0]

    rot = chosen(o.rot).astype(np.float64)
    out = dict(
        ok=chosen(reason) == OK,
        reason=chosen(reason).astype(np.int8),
        perm=chosen(pick(perms)).astype(np.int32),
        sample=chosen(pick(sample)).astype(np.int32),
        joints=chosen(q_m).astype(np.float64),
        residual=chosen(pick(resid)),
        hand_pos=chosen(o.trans).astype(np.float64),
        hand_quat=_mat_to_quat(rot),
        hand_rot=rot,
        hand_q=chosen(o.q).astype(np.float64),
        hand_qpos=chosen(o.qpos).astype(np.float64),
        contacts=chosen(o.positions).astype(np.float64),
        contact_normals=chosen(o.normals).astype(np.float64),
        on_pad=chosen(o.on_pad).astype(bool),
        breakaway=chosen(o.breakaway).astype(bool),
        rho_init=chosen(o.rho_init).astype(np.float64),
        rho=chosen(o.rho).astype(np.float64),
        align_rms=chosen(o.align_rms).astype(np.float64),
        surface_dist=chosen(o.surface_dist).astype(np.float64),
        quality=chosen(quality),
        force_resistance=chosen(resistance),
        closing_shift=chosen(shift),
        any_free=np.any(free, axis=1) & ~bad,
        any_clean=np.any(np.isin(reason, CLEAN), axis=1),
        any_force_closed=np.any(np.isin(reason, FORCE_CLOSED), axis=1),
        any_load_bearing=load_bearing,
    )
    return out


def _settled(settle: Callable, limit: float, o: "Outcome", reason: np.ndarray, merit: np.ndarray):
    """The settle check on the accepted candidates (n, M) of ``reason``, best ``merit`` first: each
    pass tries every hypothesis's next one until one of them stays within ``limit``.  Returns
    the reasons with ``PUSHED`` where a tried candidate moved the object, and the shifts (NaN
    where not tried)."""
    n, M = reason.shape
    reason = reason.copy()
    shift = np.full((n, M), np.nan)
    accepted = reason == OK
    rank = np.argsort(-np.where(accepted, np.nan_to_num(merit, nan=0.0), -np.inf), axis=1, kind="stable")
    for j in range(M):
        col = rank[:, j]
        done = np.any(np.isfinite(shift) & (reason == OK), axis=1)  # tried and stayed put
        rows = np.flatnonzero(accepted[np.arange(n), col] & ~done)
        if not rows.size:
            break
        c = col[rows]
        got = np.asarray(settle(o.trans[rows, c].astype(np.float64), _mat_to_quat(o.rot[rows, c].astype(np.float64)),
                                o.qpos[rows, c].astype(np.float64)), np.float64)
        shift[rows, c] = got
        # a non-finite shift (the simulation failed) does not pass
        reason[rows[~(got <= limit)], c[~(got <= limit)]] = PUSHED
    return reason, shift


def _unrealised(targets: np.ndarray, q: np.ndarray, num_joints: int) -> "Outcome":
    """Outcomes (n, M, ...) of candidates that were not realised: identity pose, the planned
    targets as contacts, NaN measures, reason COLLIDING."""
    n, M, K, _ = targets.shape
    nan = np.full((n, M), np.nan)
    return Outcome(rot=np.broadcast_to(np.eye(3), (n, M, 3, 3)).copy(), trans=np.zeros((n, M, 3)), q=q.copy(),
                   qpos=np.full((n, M, num_joints), np.nan), positions=targets.copy(),
                   normals=np.full((n, M, K, 3), np.nan), on_pad=np.zeros((n, M, K), bool), rho_init=nan.copy(),
                   rho=nan.copy(), align_rms=nan.copy(), surface_dist=np.full((n, M, K), np.nan),
                   reason=np.full((n, M), int(COLLIDING), np.int32), breakaway=np.zeros((n, M, K), bool))


def _scatter_mask(a: np.ndarray, mask: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a`` (n, M, ...) with the entries where ``mask`` (n, M) holds set to ``b`` (mask.sum(), ...)."""
    out = np.array(a, dtype=np.result_type(a.dtype, b.dtype), copy=True)
    out[mask] = b
    return out


def realise_batch(batch, rz: Realiser, manifold, **kwargs):
    """:func:`realise` the planned contacts of a :class:`~fsjax.grasps.GraspBatch`: a copy whose
    ``realised`` dict holds the results, with ``force_closed`` and ``collision_free`` read
    off each grasp's verdict."""
    r = realise(rz, manifold, batch.positions, batch.normals, **kwargs)
    del r["ok"]
    r["force_closed"] = np.isin(r["reason"], FORCE_CLOSED)
    r["collision_free"] = np.isin(r["reason"], CLEAN)
    return dataclasses.replace(batch, realised=r)


# ----------------------------------------------------------------------------------------
# Glue for the search and the CLI
# ----------------------------------------------------------------------------------------


def for_problem(problem, *, object_settings=None, settings: RealisationSettings = RealisationSettings(),
                mesh=None) -> Realiser:
    """The hand and object of a prepared synthesis problem, ready for realisation.

    The object model is the problem's (:func:`fsjax.search.prepare`'s sphere fit, which the
    search's penetration term also reads), with the problem's friction coefficient, so that
    realisation, the verdicts and the dynamic test's scene share the planner's object and μ.
    ``object_settings`` other than the problem's fit another model (cached); ``mesh`` is
    kept for drawing and the dynamic test's scene.
    """
    from fsjax.scene import object_model

    cloud = problem.cloud
    object_settings = problem.object_settings if object_settings is None else object_settings
    obj = problem.obj
    if object_settings != problem.object_settings or mesh is not None:
        obj = object_model(cloud.points, cloud.normals, name=getattr(cloud, "name", ""), settings=object_settings,
                           mu=problem.mu, mesh=mesh, scale=getattr(cloud, "scale", 1.0))
    return Realiser.build(problem.hand, obj, settings)


def hand_boxes(rz: Realiser, rot, trans, qpos) -> np.ndarray:
    """Corners (G, 8, 3) of every hand geom's box in the object frame, for drawing a realised grasp.

    Args:
        rot: (3, 3) hand base orientation, trans: (3,) position (``realised["hand_rot"][i]``,
            ``["hand_pos"][i]``), qpos: (J,) hand joints (``["hand_qpos"][i]``).
    """
    xpos, xmat, _ = _kinematics(rz, jnp.asarray(qpos, jnp.float32))
    xpos, xmat = np.asarray(xpos, np.float64), np.asarray(xmat, np.float64)
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
    half = rz.geom_size.copy()
    r, h = rz.geom_size[:, 0], rz.geom_size[:, 1]
    # other primitives are drawn as their bounding boxes
    for gtype, box in ((mujoco.mjtGeom.mjGEOM_CAPSULE, (r, r, h + r)), (mujoco.mjtGeom.mjGEOM_SPHERE, (r, r, r)),
                       (mujoco.mjtGeom.mjGEOM_CYLINDER, (r, r, h))):
        sel = rz.geom_type == int(gtype)
        half[sel] = np.stack(box, -1)[sel]
    local = signs[None] * half[:, None, :]  # (G, 8, 3) box corners
    world_h = xpos[:, None] + np.einsum("gij,gcj->gci", xmat, local)
    return world_h @ np.asarray(rot, np.float64).T + np.asarray(trans, np.float64)
