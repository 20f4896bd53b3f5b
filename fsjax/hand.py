"""The robot hand: its MJCF model, actuated coordinates and fingertip kinematics (Sec. IV-B).

A :class:`Hand` pairs an MJCF file with the few things the search and the reachability
manifold need: the actuated coordinates ``q`` (A,) and their limits, the nominal map from
``q`` to the model's joints (``qpos``), and a pure JAX forward kinematics of the fingertip
sites (``fingertip_poses``), which is exactly MuJoCo's ``mj_kinematics`` for the same model:
the kinematic tree is read from the compiled ``MjModel`` (body offsets, hinge axes and
anchors, site frames) and replayed in JAX, so the two cannot drift apart.

Conventions: metres, radians; poses in the hand base frame; ``normals`` are the z-axes of
the sites ``fingertip_k``, i.e. the outward pad normals = the direction a pad pushes = the
INWARD contact normal of a grasp (docs/INTERFACES.md).
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
from functools import cached_property
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from fsjax._cache import array_digest, cache_dir, cache_key

__all__ = ["Hand", "aligned_clearance", "barrett", "kabsch", "synthetic_hand", "BARRETT_MJCF"]

BARRETT_MJCF = Path(__file__).resolve().parent / "assets" / "barrett.xml"

# Passes of the grasp-centre fixed point of the rounded fingertips' contacts (_grasp_contacts):
# enough that the contacts move < 0.1 mm on the last one for 99 % of Barrett samples.
GRASP_CENTRE_ITERATIONS = 6
# Slack on the joint limits when validating q: float32 rounding of a limit itself.
LIMIT_TOL = 1e-6
# Kabsch conditioning (second over first singular value of the centred fingertips) below which
# the contacts are (nearly) collinear and the rotation about their line undefined.
MIN_CONDITION = 1e-4


# --------------------------------------------------------------------------------------------
# The hand placed on an object: alignment and clearance (jittable, one grasp)
# --------------------------------------------------------------------------------------------
def kabsch(src: jax.Array, dst: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """Least-squares rigid transform R src + t ~ dst (Kabsch), for (K, 3) correspondences.

    Returns:
        R (3, 3), t (3,), rms residual (), and the ratio of the second to the first singular
        value of the centred source (near 0: the source points are collinear, R is undefined).
    """
    cs = src.mean(axis=0)
    cd = dst.mean(axis=0)
    h = (src - cs).T @ (dst - cd)
    u, s, vt = jnp.linalg.svd(h)
    d = jnp.sign(jnp.linalg.det(vt.T @ u.T))
    d = jnp.where(d == 0, 1.0, d)
    r = vt.T @ jnp.diag(jnp.array([1.0, 1.0, 1.0], src.dtype).at[2].set(d)) @ u.T
    t = cd - r @ cs
    rms = jnp.sqrt(jnp.mean(jnp.sum((src @ r.T + t - dst) ** 2, axis=-1)))
    sv = jnp.linalg.svd(src - cs, compute_uv=False)
    return r, t, rms, sv[1] / jnp.maximum(sv[0], 1e-12)


def aligned_clearance(hand: "Hand", tips: jax.Array, targets: jax.Array, q: jax.Array,
                      centres: jax.Array, radii: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The hand aligned onto contacts, and how far its palm and proximal links keep off the object.

    The hand at actuated coordinates ``q`` (A,) (nominal coupling), moved by the Kabsch
    transform of its fingertips ``tips`` (K, 3) (hand frame) onto ``targets`` (K, 3) (object
    frame); the object a union of spheres ``centres`` (S, 3), ``radii`` (S,) (object frame).

    Returns the least signed distance () between the object and every geom that is not on a
    distal link (the palm, knuckles and proximal links: what must not touch in a fingertip
    grasp), negative where one penetrates, and Kabsch's rms residual and conditioning (see
    :func:`kabsch`).
    """
    r, t, rms, cond = kabsch(tips, targets)
    centres_h = (centres - t) @ r  # object spheres in the hand frame
    xpos, xmat, _ = hand.link_frames(hand.qpos(q))
    geoms = np.nonzero(~hand.geometry.distal)[0]
    phi = hand.geometry.distances(xpos, xmat, centres_h, geoms) - radii[None]
    return jnp.min(phi), rms, cond


@dataclasses.dataclass(frozen=True)
class _Kinematics:
    """The static kinematic tree of an MjModel, as numpy tables (host side, never traced).

    Bodies are listed in model order (parents first); body 0 (the world) is implicit.
    """

    parent: tuple[int, ...]  # (B,) parent body id, 0 = world
    body_rot: np.ndarray  # (B, 3, 3) rotation of the body frame in its parent frame
    body_pos: np.ndarray  # (B, 3)
    joints: tuple[tuple[tuple[int, np.ndarray, np.ndarray, float], ...], ...]
    # per body: (qpos address, hinge axis (3,), anchor in body frame (3,), qpos0)
    site_body: tuple[int, ...]  # (K,) body id of site fingertip_k
    site_rot: np.ndarray  # (K, 3, 3)
    site_pos: np.ndarray  # (K, 3)

    @staticmethod
    def from_model(model: mujoco.MjModel, site_names: tuple[str, ...]) -> "_Kinematics":
        nb = model.nbody
        rot = np.zeros((nb, 3, 3))
        for b in range(nb):
            mujoco.mju_quat2Mat(rot[b].reshape(9), model.body_quat[b])
        joints = []
        for b in range(nb):
            js = []
            for j in range(model.body_jntadr[b], model.body_jntadr[b] + model.body_jntnum[b]):
                if model.jnt_type[j] != mujoco.mjtJoint.mjJNT_HINGE:
                    raise ValueError(
                        f"hand model joint {model.joint(j).name!r} is not a hinge; "
                        "fsjax hands must be fixed-base trees of hinge joints")
                adr = int(model.jnt_qposadr[j])
                js.append((adr, np.array(model.jnt_axis[j], float), np.array(model.jnt_pos[j], float),
                           float(model.qpos0[adr])))
            joints.append(tuple(js))
        sids = []
        for name in site_names:
            sid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, name)
            if sid < 0:
                raise ValueError(f"hand model has no site {name!r}")
            sids.append(sid)
        srot = np.zeros((len(sids), 3, 3))
        for k, s in enumerate(sids):
            mujoco.mju_quat2Mat(srot[k].reshape(9), model.site_quat[s])
        return _Kinematics(
            parent=tuple(int(p) for p in model.body_parentid),
            body_rot=rot,
            body_pos=np.array(model.body_pos, float),
            joints=tuple(joints),
            site_body=tuple(int(model.site_bodyid[s]) for s in sids),
            site_rot=srot,
            site_pos=np.array([model.site_pos[s] for s in sids], float),
        )


def _axis_rotation(axis: np.ndarray, angle: jax.Array) -> jax.Array:
    """Rotation matrix about a fixed unit axis (Rodrigues), angle traced."""
    dtype = angle.dtype
    kx = jnp.asarray(np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]],
                               [-axis[1], axis[0], 0.0]]), dtype)
    s, c = jnp.sin(angle), jnp.cos(angle)
    return jnp.eye(3, dtype=dtype) + s * kx + (1.0 - c) * (kx @ kx)


def body_frames(kin: _Kinematics, qpos: jax.Array) -> tuple[jax.Array, jax.Array]:
    """MuJoCo's mj_kinematics of a fixed-base hinge tree for one qpos (J,).

    Returns the world rotations (B, 3, 3) and positions (B, 3) of every body (body 0 the
    world), written out over the static tree: pure, jittable, and a far smaller graph than
    ``mjx.kinematics``.  Shared by the hand's fingertip poses and realisation's geom frames.
    """
    dtype = qpos.dtype
    rots = [jnp.eye(3, dtype=dtype)]
    poss = [jnp.zeros(3, dtype)]
    for b in range(1, len(kin.parent)):
        rp, pp = rots[kin.parent[b]], poss[kin.parent[b]]
        r = rp @ jnp.asarray(kin.body_rot[b], dtype)
        p = pp + rp @ jnp.asarray(kin.body_pos[b], dtype)
        for adr, axis, anchor, q0 in kin.joints[b]:
            anchor_j = jnp.asarray(anchor, dtype)
            world_anchor = r @ anchor_j + p
            r = r @ _axis_rotation(axis, qpos[adr] - q0)
            p = world_anchor - r @ anchor_j
        rots.append(r)
        poss.append(p)
    return jnp.stack(rots), jnp.stack(poss)


def box_sdf(local: jax.Array, half: jax.Array) -> jax.Array:
    """Signed distance of points (..., 3) in a box's frame to the box of half sizes (3,)."""
    q = jnp.abs(local) - half
    outside = jnp.linalg.norm(jnp.maximum(q, 0.0), axis=-1)
    inside = jnp.minimum(jnp.max(q, axis=-1), 0.0)
    return outside + inside


def capsule_sdf(local, size):
    z = jnp.clip(local[..., 2], -size[1], size[1])
    d = local - jnp.stack([jnp.zeros_like(z), jnp.zeros_like(z), z], axis=-1)
    return jnp.linalg.norm(d, axis=-1) - size[0]


def sphere_sdf(local, size):
    return jnp.linalg.norm(local, axis=-1) - size[0]


def cylinder_sdf(local, size):
    dxy = jnp.linalg.norm(local[..., :2], axis=-1) - size[0]
    dz = jnp.abs(local[..., 2]) - size[1]
    d = jnp.stack([dxy, dz], axis=-1)
    return jnp.minimum(jnp.max(d, axis=-1), 0.0) + jnp.linalg.norm(jnp.maximum(d, 0.0), axis=-1)


# Signed distance functions of the geom types a hand may use, by mjtGeom.
GEOM_SDF = {
    int(mujoco.mjtGeom.mjGEOM_BOX): box_sdf,
    int(mujoco.mjtGeom.mjGEOM_CAPSULE): capsule_sdf,
    int(mujoco.mjtGeom.mjGEOM_SPHERE): sphere_sdf,
    int(mujoco.mjtGeom.mjGEOM_CYLINDER): cylinder_sdf,
}


@dataclasses.dataclass(frozen=True, eq=False)
class _Geometry:
    """The hand's collision geoms as numpy tables (static): frames on their bodies, shapes,
    and which finger link (if any) carries each one."""

    body: np.ndarray  # (G,) body of each geom
    rot: np.ndarray  # (G, 3, 3) geom frame in its body frame
    pos: np.ndarray  # (G, 3)
    type: np.ndarray  # (G,) mjtGeom
    size: np.ndarray  # (G, 3)
    finger: np.ndarray  # (G,) finger k whose proximal or distal link holds the geom, -1 palm
    distal: np.ndarray  # (G,) bool, on a distal link (the one holding site fingertip_k)

    @staticmethod
    def from_hand(hand: "Hand") -> "_Geometry":
        model = hand.model
        rot = np.zeros((model.ngeom, 3, 3))
        for g in range(model.ngeom):
            mujoco.mju_quat2Mat(rot[g].reshape(9), model.geom_quat[g])
        finger = np.full(model.ngeom, -1)
        distal = np.zeros(model.ngeom, bool)
        for k, b in enumerate(hand.kinematics.site_body):
            on_dist = model.geom_bodyid == b
            finger[on_dist | (model.geom_bodyid == model.body_parentid[b])] = k
            distal |= on_dist
        gtype = np.asarray(model.geom_type)
        for g in range(model.ngeom):
            if int(gtype[g]) not in GEOM_SDF:
                raise ValueError(f"hand geom {model.geom(g).name!r}: type {gtype[g]} not supported "
                                 "(use boxes, capsules, spheres or cylinders)")
        return _Geometry(body=np.array(model.geom_bodyid), rot=rot, pos=np.array(model.geom_pos, float),
                         type=gtype, size=np.array(model.geom_size, float), finger=finger, distal=distal)

    def distances(self, xpos, xmat, points, geoms=None) -> jax.Array:
        """Signed distance (G', P) of each of ``geoms`` (static indices; default all) to points (P, 3)."""
        geoms = np.arange(len(self.body)) if geoms is None else np.asarray(geoms)
        out = jnp.zeros((len(geoms), points.shape[0]), points.dtype)
        for gtype in np.unique(self.type[geoms]):
            sel = np.nonzero(self.type[geoms] == gtype)[0]
            idx = geoms[sel]
            local = jnp.einsum("gji,gpj->gpi", xmat[idx], points[None] - xpos[idx][:, None])
            size = jnp.asarray(self.size[idx], points.dtype)
            out = out.at[sel].set(jax.vmap(GEOM_SDF[int(gtype)])(local, size))
        return out


def _site_frames(kin: _Kinematics, rots: jax.Array, poss: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Fingertip site rotations (K,3,3) and positions (K,3) from the body frames of body_frames."""
    dtype = rots.dtype
    sb = np.asarray(kin.site_body)
    frame = rots[sb] @ jnp.asarray(kin.site_rot, dtype)
    site = poss[sb] + jnp.einsum("kij,kj->ki", rots[sb], jnp.asarray(kin.site_pos, dtype))
    return frame, site


def _site_poses(kin: _Kinematics, qpos: jax.Array) -> tuple[jax.Array, jax.Array]:
    """MuJoCo's mj_kinematics for one qpos (J,): fingertip site positions and z-axes (K,3)."""
    frame, site = _site_frames(kin, *body_frames(kin, qpos))
    return site, frame[:, :, 2]


@dataclasses.dataclass(frozen=True)
class _TipProfile:
    """Where each finger's rounded fingertip lies in its site frame (static numpy tables).

    A capsule pad along the site's x axis, its flat-most line through the site: the face runs
    from -half to +half along x, then the tip rounds over a circle of ``radius`` about
    ``half`` x - ``radius`` z, its normal turning from z (the face) to x (the link direction).
    Fingers with box pads have ``rounded`` False: their contact is the site.
    """

    rounded: np.ndarray  # (K,) bool
    radius: np.ndarray  # (K,)
    half: np.ndarray  # (K,) half-length of the flat face

    @staticmethod
    def from_model(model: mujoco.MjModel, kin: _Kinematics) -> "_TipProfile":
        K = len(kin.site_body)
        rounded, radius, half = np.zeros(K, bool), np.zeros(K), np.zeros(K)
        for k in range(K):
            g = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, f"pad_{k}")
            if g < 0 or model.geom_type[g] != mujoco.mjtGeom.mjGEOM_CAPSULE:
                continue
            if model.geom_bodyid[g] != kin.site_body[k]:
                raise ValueError(f"pad_{k} must belong to the body of site fingertip_{k}")
            grot = np.zeros(9)
            mujoco.mju_quat2Mat(grot, model.geom_quat[g])
            srot = kin.site_rot[k]
            axis = srot.T @ grot.reshape(3, 3)[:, 2]
            r, h = float(model.geom_size[g, 0]), float(model.geom_size[g, 1])
            centre = srot.T @ (np.asarray(model.geom_pos[g]) - kin.site_pos[k])
            if abs(abs(axis[0]) - 1.0) > 1e-6 or np.max(np.abs(centre - [0.0, 0.0, -r])) > 1e-6:
                raise ValueError(f"capsule pad_{k} must lie along the x axis of site fingertip_{k}, "
                                 "its surface through the site (site = face centre, z = face normal)")
            rounded[k], radius[k], half[k] = True, r, h
        return _TipProfile(rounded, radius, half)


def _grasp_contacts(kin: _Kinematics, tips: _TipProfile, qpos: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Contact points (K, 3) and push normals (K, 3) of a fingertip grasp at joints qpos (J,).

    An object held between the fingertips is taken to sit at the grasp centre, the centroid
    of the contacts.  A rounded fingertip meets it at the point of its tip arc nearest that
    centre (the normal there points at it); where that nearest point is past the face's end
    towards the palm, and on fingers with flat pads, at the face centre (site).  The centroid
    and the contacts are a fixed point, reached by ``GRASP_CENTRE_ITERATIONS`` passes from
    the sites.
    """
    dtype = qpos.dtype
    frame, site = _site_frames(kin, *body_frames(kin, qpos))
    x, z = frame[:, :, 0], frame[:, :, 2]
    if not tips.rounded.any():
        return site, z
    r = jnp.asarray(tips.radius, dtype)[:, None]
    h = jnp.asarray(tips.half, dtype)[:, None]
    arc_centre = site + h * x - r * z
    rounded = jnp.asarray(tips.rounded)[:, None]

    def contacts(centre):
        d = centre - arc_centre
        beta = jnp.arctan2(jnp.sum(d * x, axis=-1), jnp.sum(d * z, axis=-1))[:, None]
        on_tip = rounded & (beta > 0.0)
        beta = jnp.clip(beta, 0.0, 0.5 * np.pi)
        normal = jnp.sin(beta) * x + jnp.cos(beta) * z
        return jnp.where(on_tip, arc_centre + r * normal, site), jnp.where(on_tip, normal, z)

    pos, nrm = site, z
    for _ in range(GRASP_CENTRE_ITERATIONS):
        pos, nrm = contacts(pos.mean(axis=0))
    return pos, nrm


def _is_concrete(x) -> bool:
    return not isinstance(x, jax.core.Tracer)


@dataclasses.dataclass(frozen=True, eq=False)
class Hand:
    """A fixed-base multi-fingered hand (one MJCF) and its actuated coordinates.

    ``eq=False``: a Hand hashes by identity, so it can be a static argument of ``jax.jit``.
    """

    name: str
    mjcf_path: str  # the hand alone, base fixed at the origin
    num_fingers: int  # K
    actuated: tuple[str, ...]  # (A,) names of the actuated coordinates q
    lower: np.ndarray  # (A,) radians
    upper: np.ndarray  # (A,) radians
    joint_names: tuple[str, ...]  # (J,) model joint order (= qpos order)
    pad_size: tuple[float, float]  # (length, width) of a distal pad, metres
    coupling: np.ndarray  # (J, A) nominal qpos = coupling @ q + coupling_offset
    coupling_offset: np.ndarray  # (J,)
    actuator_names: tuple[str, ...]  # (U,) model actuator order
    actuator_coupling: np.ndarray  # (U, A) nominal ctrl = actuator_coupling @ q
    site_names: tuple[str, ...]  # (K,) "fingertip_0", ...
    # The part of [lower, upper] in which the pads can face each other for a fingertip grasp:
    # what the reachability manifold samples (default the whole range).
    grasp_lower: np.ndarray = None  # (A,) radians
    grasp_upper: np.ndarray = None  # (A,) radians
    # Permutations of the finger roles that the hand's symmetry allows: a contact tuple may be
    # realised with fingers i and j swapped (mirrored grasps); the identity comes first.
    symmetries: tuple[tuple[int, ...], ...] = ()

    def __post_init__(self):
        lo = self.lower if self.grasp_lower is None else self.grasp_lower
        hi = self.upper if self.grasp_upper is None else self.grasp_upper
        object.__setattr__(self, "grasp_lower", np.asarray(lo, float))
        object.__setattr__(self, "grasp_upper", np.asarray(hi, float))
        if np.any(self.grasp_lower < self.lower - LIMIT_TOL) or np.any(self.grasp_upper > self.upper + LIMIT_TOL) \
                or np.any(self.grasp_lower > self.grasp_upper):
            raise ValueError(f"hand {self.name!r}: the grasp range must lie within the joint limits")
        identity = tuple(range(self.num_fingers))
        perms = tuple(tuple(int(i) for i in p) for p in self.symmetries) or (identity,)
        if perms[0] != identity or any(sorted(p) != list(identity) for p in perms):
            raise ValueError(f"hand {self.name!r}: symmetries must be permutations of the fingers, identity first")
        object.__setattr__(self, "symmetries", perms)

    @cached_property
    def mjcf_digest(self) -> str:
        """A short hash of the hand's MJCF file."""
        return hashlib.sha256(Path(self.mjcf_path).read_bytes()).hexdigest()[:16]

    @cached_property
    def digest(self) -> str:
        """A short hash of everything that defines the hand: its MJCF file, coupling and ranges."""
        return cache_key(name=self.name, mjcf=self.mjcf_digest,
                         arrays=array_digest(self.lower, self.upper, self.coupling, self.coupling_offset,
                                             self.actuator_coupling, self.grasp_lower, self.grasp_upper),
                         names=[self.actuated, self.joint_names, self.actuator_names, self.site_names],
                         pad=self.pad_size, symmetries=self.symmetries)

    @cached_property
    def model(self) -> mujoco.MjModel:
        """The compiled MjModel of ``mjcf_path`` (host side)."""
        return mujoco.MjModel.from_xml_path(str(self.mjcf_path))

    @cached_property
    def _kin(self) -> _Kinematics:
        return _Kinematics.from_model(self.model, self.site_names)

    @property
    def kinematics(self) -> _Kinematics:
        """The static kinematic tree (numpy tables) that :func:`body_frames` walks."""
        return self._kin

    @property
    def num_actuated(self) -> int:
        return len(self.actuated)

    @property
    def num_joints(self) -> int:
        return len(self.joint_names)

    # -- validation (host side, at the API boundary) ---------------------------------------
    def check_q(self, q, *, name: str = "q") -> np.ndarray:
        """Raise ValueError unless ``q`` (..., A) is finite and within [lower, upper]."""
        q = np.asarray(q, dtype=np.float64)
        if q.ndim == 0 or q.shape[-1] != self.num_actuated:
            raise ValueError(
                f"{name} must have shape (..., {self.num_actuated}) for hand {self.name!r} "
                f"({', '.join(self.actuated)}), got {q.shape}")
        if not np.all(np.isfinite(q)):
            raise ValueError(f"{name} contains NaN or inf")
        low = q < self.lower - LIMIT_TOL
        high = q > self.upper + LIMIT_TOL
        if low.any() or high.any():
            idx = np.argwhere(low | high)[0]
            a = int(idx[-1])
            raise ValueError(
                f"{name} outside the joint limits of hand {self.name!r}: {self.actuated[a]} = "
                f"{q[tuple(idx)]:.6g} not in [{self.lower[a]:.6g}, {self.upper[a]:.6g}]")
        return q

    # -- kinematics (jittable) ---------------------------------------------------------------
    def qpos(self, q) -> jax.Array:
        """Nominal joint positions (..., J) of actuated coordinates q (..., A).

        The Barrett distal joint follows the proximal at 1/3 here (the TorqueSwitch coupling
        before breakaway); the MJCF itself has no equality between them.
        """
        if _is_concrete(q):
            self.check_q(q)
        q = jnp.asarray(q)
        if not jnp.issubdtype(q.dtype, jnp.floating):
            q = q.astype(jnp.float32)
        c = jnp.asarray(self.coupling, q.dtype)
        return q @ c.T + jnp.asarray(self.coupling_offset, q.dtype)

    def ctrl(self, q) -> jax.Array:
        """Nominal position-actuator targets (..., U) for actuated coordinates q (..., A)."""
        if _is_concrete(q):
            self.check_q(q)
        q = jnp.asarray(q)
        if not jnp.issubdtype(q.dtype, jnp.floating):
            q = q.astype(jnp.float32)
        return q @ jnp.asarray(self.actuator_coupling, q.dtype).T

    def fingertip_poses_qpos(self, qpos) -> tuple[jax.Array, jax.Array]:
        """Fingertip site positions (K,3) and normals (K,3) for model joints qpos (J,).

        Pure and jittable (vmap for batches); equals mj_kinematics' site_xpos / site_xmat z.
        """
        if _is_concrete(qpos):
            a = np.asarray(qpos)
            if a.shape != (self.num_joints,):
                raise ValueError(f"qpos must have shape ({self.num_joints},), got {a.shape}")
            if not np.all(np.isfinite(a)):
                raise ValueError("qpos contains NaN or inf")
        qpos = jnp.asarray(qpos)
        if not jnp.issubdtype(qpos.dtype, jnp.floating):
            qpos = qpos.astype(jnp.float32)
        return _site_poses(self._kin, qpos)

    @cached_property
    def tip_profile(self) -> _TipProfile:
        """The rounded fingertips' geometry in the site frames (capsule pads)."""
        return _TipProfile.from_model(self.model, self._kin)

    def grasp_contacts_qpos(self, qpos) -> tuple[jax.Array, jax.Array]:
        """Where the fingertips touch an object held between them: points (K,3), push normals
        (K,3), for model joints qpos (J,) (see ``_grasp_contacts``; the sites on flat pads).

        Pure and jittable; what the reachability manifold records for a configuration.
        """
        qpos = jnp.asarray(qpos)
        if not jnp.issubdtype(qpos.dtype, jnp.floating):
            qpos = qpos.astype(jnp.float32)
        return _grasp_contacts(self._kin, self.tip_profile, qpos)

    def grasp_contacts(self, q) -> tuple[jax.Array, jax.Array]:
        """``grasp_contacts_qpos`` for actuated coordinates q (A,), nominal coupling."""
        if _is_concrete(q):
            self.check_q(q)
        return self.grasp_contacts_qpos(self.qpos(q))

    def fingertip_poses(self, q) -> tuple[jax.Array, jax.Array]:
        """Fingertip positions (K,3) and push normals (K,3) in the hand frame for q (A,).

        Pure and jittable; vmap for batches. With the nominal coupling ``qpos(q)``.
        """
        if _is_concrete(q):
            qa = self.check_q(q)
            if qa.shape != (self.num_actuated,):
                raise ValueError(
                    f"fingertip_poses takes one configuration q of shape ({self.num_actuated},), "
                    f"got {qa.shape}; vmap it for batches")
        return self.fingertip_poses_qpos(self.qpos(q))

    def sample_q(self, rng: np.random.Generator, n: int, *, grasp_range: bool = False) -> np.ndarray:
        """n configurations drawn uniformly within the limits (or the grasp range), (n, A) (host)."""
        lo, hi = (self.grasp_lower, self.grasp_upper) if grasp_range else (self.lower, self.upper)
        return rng.uniform(lo, hi, size=(n, self.num_actuated))

    # -- geometry of the links (jittable) -----------------------------------------------------
    @cached_property
    def geometry(self) -> "_Geometry":
        """Where the collision geoms sit on the bodies, which are fingers, and their shapes."""
        return _Geometry.from_hand(self)

    def link_frames(self, qpos) -> tuple[jax.Array, jax.Array, jax.Array]:
        """One forward kinematics for joints qpos (J,): geom positions (G, 3), geom rotations
        (G, 3, 3) and fingertip site positions (K, 3), as ``mj_kinematics`` gives them."""
        g = self.geometry
        kin = self._kin
        rot_b, pos_b = body_frames(kin, qpos)
        dtype = qpos.dtype
        xmat = rot_b[g.body] @ jnp.asarray(g.rot, dtype)
        xpos = pos_b[g.body] + jnp.einsum("gij,gj->gi", rot_b[g.body], jnp.asarray(g.pos, dtype))
        _, site = _site_frames(kin, rot_b, pos_b)
        return xpos, xmat, site


def _joint_index(names: tuple[str, ...], name: str) -> int:
    return names.index(name)


def _hand_from_model(name: str, path: Path, num_fingers: int, actuated: tuple[str, ...],
                     lower, upper, pad_size, joint_rules: dict[str, tuple[str, float]],
                     actuator_rules: dict[str, tuple[str, float]], grasp_upper=None,
                     symmetries: tuple = ()) -> Hand:
    """Build a Hand from an MJCF path and {joint: (actuated coord, ratio)} coupling rules."""
    model = mujoco.MjModel.from_xml_path(str(path))
    joint_names = tuple(model.joint(j).name for j in range(model.njnt))
    if model.nq != model.njnt:
        raise ValueError(f"{path}: only hinge joints are supported (nq = {model.nq} != njnt)")
    coupling = np.zeros((model.njnt, len(actuated)))
    for jname, (aname, ratio) in joint_rules.items():
        coupling[_joint_index(joint_names, jname), actuated.index(aname)] = ratio
    missing = [j for j in joint_names if j not in joint_rules]
    if missing:
        raise ValueError(f"{path}: joints {missing} have no coupling rule")
    act_names = tuple(model.actuator(u).name for u in range(model.nu))
    act = np.zeros((model.nu, len(actuated)))
    for uname, (aname, ratio) in actuator_rules.items():
        act[act_names.index(uname), actuated.index(aname)] = ratio
    return Hand(
        name=name,
        mjcf_path=str(path),
        num_fingers=num_fingers,
        actuated=actuated,
        lower=np.asarray(lower, float),
        upper=np.asarray(upper, float),
        joint_names=joint_names,
        pad_size=pad_size,
        coupling=coupling,
        coupling_offset=np.zeros(model.njnt),
        actuator_names=act_names,
        actuator_coupling=act,
        site_names=tuple(f"fingertip_{k}" for k in range(num_fingers)),
        grasp_upper=None if grasp_upper is None else np.asarray(grasp_upper, float),
        symmetries=symmetries,
    )


_HANDS: dict = {}

# Barrett BH8-280 numbers (see the comment block of assets/barrett.xml for the sources).
BARRETT_DISTAL_RATIO = 1.0 / 3.0  # distal / proximal flexion before breakaway
BARRETT_FLEX_MAX = np.deg2rad(140.0)
# The distal pad, length x width (jhu-lcsr primitive model): the fingertip radii r1, r2 of the
# fingertip space derive from it; the MJCF's capsule pad has its length and a 16 mm diameter.
BARRETT_PAD = (0.052, 0.023)
# Fingertip grasps: the spread within the authors' planner's limit (kth-ros-pkg/
# hfts_grasp_planner, models/barrett/hand_config.yaml, 1.5357 rad).  Their flexion limit, about
# 1 rad, is where a flat pad turns towards the palm; the rounded tip still pushes at the grasp
# centre beyond it, and only there do the fingertips come closer than about 110 mm, so the
# flexion runs on to BARRETT_GRASP_FLEX (experiments/results/rounded_tips.md).
BARRETT_GRASP_FLEX = 1.6
BARRETT_GRASP_UPPER = (1.5357, BARRETT_GRASP_FLEX, BARRETT_GRASP_FLEX, BARRETT_GRASP_FLEX)


def barrett() -> Hand:
    """The Barrett BH8-280: A = 4 actuated coordinates (spread, f0/f1/f2 flexion), K = 3.

    q = (spread in [0, pi], flex_0, flex_1, flex_2 in [0, 140 deg]); qpos maps spread to both
    spread joints (mirrored by their axes) and each flexion to its proximal joint and, at
    1/3, to its distal joint.  Fingertip grasps use the range ``BARRETT_GRASP_UPPER``; fingers
    0 and 1 sit on the shared spread as mirror images, so a grasp may swap their roles.
    """
    if "barrett" not in _HANDS:
        r = BARRETT_DISTAL_RATIO
        _HANDS["barrett"] = _hand_from_model(
            "barrett", BARRETT_MJCF, 3,
            ("spread", "flex_0", "flex_1", "flex_2"),
            lower=[0.0, 0.0, 0.0, 0.0],
            upper=[np.pi, BARRETT_FLEX_MAX, BARRETT_FLEX_MAX, BARRETT_FLEX_MAX],
            pad_size=BARRETT_PAD,
            joint_rules={
                "f0_spread": ("spread", 1.0), "f1_spread": ("spread", 1.0),
                "f0_prox": ("flex_0", 1.0), "f0_dist": ("flex_0", r),
                "f1_prox": ("flex_1", 1.0), "f1_dist": ("flex_1", r),
                "f2_prox": ("flex_2", 1.0), "f2_dist": ("flex_2", r),
            },
            actuator_rules={
                "spread": ("spread", 1.0),
                "f0_prox": ("flex_0", 1.0), "f1_prox": ("flex_1", 1.0), "f2_prox": ("flex_2", 1.0),
                "f0_dist": ("flex_0", r), "f1_dist": ("flex_1", r), "f2_dist": ("flex_2", r),
            },
            grasp_upper=BARRETT_GRASP_UPPER,
            symmetries=((0, 1, 2), (1, 0, 2)),
        )
    return _HANDS["barrett"]


# The synthetic hand: K identical two-link planar fingers evenly spaced round a disc palm,
# each closing towards the palm axis; one actuated flexion per finger, distal at 1/2.
SYNTH_BASE_RADIUS = 0.04
SYNTH_LINKS = (0.06, 0.045)
SYNTH_FLEX_MAX = 1.9
SYNTH_DIST_MAX = 1.0
SYNTH_DIST_RATIO = 0.5
SYNTH_PAD = (0.03, 0.02)


def _synthetic_mjcf(num_fingers: int) -> str:
    l1, l2 = SYNTH_LINKS
    fingers = []
    for k in range(num_fingers):
        phi = 2.0 * np.pi * k / num_fingers
        qw, qz = np.cos(phi / 2), np.sin(phi / 2)
        bx, by = SYNTH_BASE_RADIUS * np.cos(phi), SYNTH_BASE_RADIUS * np.sin(phi)
        fingers.append(f"""
      <body name="f{k}_prox" pos="{bx:.9f} {by:.9f} 0.02" quat="{qw:.9f} 0 0 {qz:.9f}">
        <inertial pos="{l1 / 2} 0 0" mass="0.05" diaginertia="2e-6 2e-5 2e-5"/>
        <joint name="f{k}_prox" type="hinge" axis="0 -1 0" range="0 {SYNTH_FLEX_MAX}"/>
        <geom name="f{k}_prox_link" pos="{l1 / 2} 0 0" size="{l1 / 2} 0.008 0.005"/>
        <body name="f{k}_dist" pos="{l1} 0 0" quat="0.96592583 0 -0.25881905 0">
          <inertial pos="{l2 / 2} 0 0" mass="0.03" diaginertia="1e-6 1e-5 1e-5"/>
          <joint name="f{k}_dist" type="hinge" axis="0 -1 0" range="0 {SYNTH_DIST_MAX}"/>
          <geom name="f{k}_dist_link" pos="{l2 / 2} 0 -0.001" size="{l2 / 2} 0.008 0.004"/>
          <geom name="pad_{k}" class="pad" pos="{l2 / 2} 0 0.004" size="{SYNTH_PAD[0] / 2} {SYNTH_PAD[1] / 2} 0.001"/>
          <site name="fingertip_{k}" pos="{l2 / 2} 0 0.005"/>
        </body>
      </body>""")
    acts = "\n".join(
        f'    <position name="f{k}_prox" joint="f{k}_prox" kp="2.0" ctrlrange="0 {SYNTH_FLEX_MAX}"/>\n'
        f'    <position name="f{k}_dist" joint="f{k}_dist" kp="1.0" ctrlrange="0 {SYNTH_DIST_MAX}"/>'
        for k in range(num_fingers))
    excludes = "\n".join(f'    <exclude body1="palm" body2="f{k}_prox"/>' for k in range(num_fingers))
    return f"""<!-- fsjax synthetic {num_fingers}-finger test hand (generated by fsjax.hand.synthetic_hand) -->
<mujoco model="synthetic_{num_fingers}">
  <compiler angle="radian" autolimits="true"/>
  <default>
    <joint damping="0.05" armature="0.001"/>
    <geom type="box" condim="3"/>
    <default class="pad"><geom condim="4"/></default>
    <site type="sphere" size="0.002"/>
  </default>
  <worldbody>
    <body name="palm">
      <inertial pos="0 0 0.01" mass="0.3" diaginertia="1e-4 1e-4 1e-4"/>
      <geom name="palm_disc" pos="0 0 0.01" size="0.03 0.03 0.01"/>{"".join(fingers)}
    </body>
  </worldbody>
  <contact>
{excludes}
  </contact>
  <actuator>
{acts}
  </actuator>
</mujoco>
"""


def synthetic_hand(num_fingers: int) -> Hand:
    """A simple K-finger hand for testing generic code (K != 3): A = K flexions, J = 2K.

    Its MJCF is generated and written once to ``cache_dir("hands")``.
    """
    if not isinstance(num_fingers, (int, np.integer)) or num_fingers < 2:
        raise ValueError(f"synthetic_hand needs an integer num_fingers >= 2, got {num_fingers!r}")
    num_fingers = int(num_fingers)
    key = f"synthetic_{num_fingers}"
    if key not in _HANDS:
        text = _synthetic_mjcf(num_fingers)
        path = cache_dir("hands") / f"{key}.xml"
        if not path.exists() or path.read_text() != text:
            tmp = path.with_suffix(f".{os.getpid()}.tmp")
            tmp.write_text(text)
            os.replace(tmp, path)
        rules, arules = {}, {}
        for k in range(num_fingers):
            rules[f"f{k}_prox"] = (f"flex_{k}", 1.0)
            rules[f"f{k}_dist"] = (f"flex_{k}", SYNTH_DIST_RATIO)
            arules[f"f{k}_prox"] = (f"flex_{k}", 1.0)
            arules[f"f{k}_dist"] = (f"flex_{k}", SYNTH_DIST_RATIO)
        _HANDS[key] = _hand_from_model(
            key, path, num_fingers, tuple(f"flex_{k}" for k in range(num_fingers)),
            lower=np.zeros(num_fingers), upper=np.full(num_fingers, SYNTH_FLEX_MAX),
            pad_size=SYNTH_PAD, joint_rules=rules, actuator_rules=arules,
            symmetries=tuple(tuple((k + j) % num_fingers for k in range(num_fingers)) for j in range(num_fingers)))
    return _HANDS[key]
