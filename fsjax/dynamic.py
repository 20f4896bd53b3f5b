"""The dynamic test: does a realised grasp hold the free object under external loads?

The protocol is DexGraspBench's force-closure test (``src/task/eval_func/fc_mocap.py`` there),
in the scene of :func:`fsjax.scene.scene_model` (4 ms step, no gravity, elliptic cones,
impratio 10, condim 4, stiff contacts): for each of the six directions +-x, +-y, +-z the hand
starts at its realised pose with every flexion opened by ``open_angle`` (the pre-grasp), its
position targets move linearly to the realised joints (the grasp) and on by ``squeeze`` (the
squeeze), and then one body weight pulls on the object along that direction for ``hold_time``.
The grasp holds if in every direction the object's centre of mass stays within
``max_displacement`` of where the squeezing hand left it and its orientation within
``max_rotation_deg`` (the squeeze itself may settle the object by a few millimetres; that
shift is reported as ``settle_shift``).

The simulation is deterministic, so the six runs share their first two phases exactly: both
implementations close the hand once and fork the squeezed state into the six loaded holds, the
MJX kernel in one ``vmap``, :func:`dynamic_test_mujoco` (plain MuJoCo, float64, also the replay
of a saved batch) in ``mujoco.rollout`` calls from the squeezed state and its solver warmstart.

Shapes: C grasps, J hand joints, U actuators.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import io
import os
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import rollout

from fsjax._batch import chunked_calls, replicate
from fsjax._cache import persistent_jit

from fsjax.grasps import Reason

__all__ = [
    "DIRECTIONS",
    "DynamicScene",
    "DynamicSettings",
    "SceneFiles",
    "dynamic_test",
    "dynamic_test_mujoco",
    "squeeze_mujoco",
    "make_dynamic_kernel",
    "make_settle_kernel",
    "settle_check",
    "settle_mujoco",
    "load_saved",
    "replay",
    "scene_files",
]

DIRECTIONS = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], float)


@dataclasses.dataclass(frozen=True)
class DynamicSettings:
    """The dynamic test's protocol (DexGraspBench's force-closure test; stricter limits)."""

    force_factor: float = 1.0  # external force = force_factor x the object's weight m g
    gravity: float = 9.81  # m/s^2, for the weight only (the scene itself has no gravity)
    open_angle: float = 0.2  # rad, the pre-grasp opens every flexion joint by this much
    approach_time: float = 0.4  # s, targets move from the pre-grasp to the realised joints
    squeeze_time: float = 0.4  # s, then on to the squeeze targets
    # rad past the realised joints (~18 mm of fingertip travel into the object): the grip, about
    # 0.45 N m on each proximal joint (kp 3), 30 % of its force range; deeper pushes grasps out
    squeeze: float = 0.15

    hold_time: float = 2.0  # s under the load, per direction
    max_displacement: float = 0.02  # m of centre-of-mass travel allowed (DexGraspBench: 0.05)
    max_rotation_deg: float = 15.0  # deg of object rotation allowed

    def steps(self, timestep: float) -> tuple[int, int, int]:
        """Steps of the approach, squeeze and hold phases at ``timestep``."""
        n = [max(1, int(round(t / timestep))) for t in (self.approach_time, self.squeeze_time, self.hold_time)]
        return n[0], n[1], n[2]


@dataclasses.dataclass(frozen=True, eq=False)
class DynamicScene:
    """The compiled scene and the index tables the dynamic test needs (host side, static)."""

    model: mujoco.MjModel
    hand_qpos_adr: np.ndarray  # (J,) scene qpos address of each hand joint (hand model order)
    object_qpos_adr: int  # first qpos address of the object's free joint
    object_body: int
    actuator_joint: np.ndarray  # (U,) hand joint index (hand model order) driven by actuator u
    flexion_actuator: np.ndarray  # (U,) bool, the actuator closes a finger (proximal or distal)
    flexion_joint: np.ndarray  # (J,) bool, the joint closes a finger
    joint_lower: np.ndarray  # (J,) hand joint limits
    ctrl_range: np.ndarray  # (U, 2) actuator target limits
    settings: DynamicSettings
    scene_settings: object = None  # fsjax.scene.SceneSettings the model was built with (None: read from a file)

    @staticmethod
    def build(rz, scene_settings=None, settings: DynamicSettings = DynamicSettings()) -> "DynamicScene":
        """The scene of a :class:`fsjax.realisation.Realiser` (its hand and object)."""
        from fsjax.scene import SceneSettings, scene_spec

        scene_settings = SceneSettings() if scene_settings is None else scene_settings
        # Compiled from its MJCF text, as the saved scene is read back: the text rounds numbers,
        # and contact simulations amplify a difference in the seventh digit.
        model = mujoco.MjModel.from_xml_string(scene_spec(rz.hand, rz.obj, scene_settings).to_xml())
        flex_joints = np.concatenate([rz.prox_joint, rz.dist_joint])
        ds = DynamicScene.from_model(model, rz.hand.joint_names, flex_joints, settings)
        return dataclasses.replace(ds, scene_settings=scene_settings)

    @staticmethod
    def from_model(model: mujoco.MjModel, joint_names, flexion_joints, settings: DynamicSettings) -> "DynamicScene":
        """Index tables of a compiled scene whose hand joints are ``joint_names`` (hand order)."""
        adr = np.array([model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n)]
                        for n in joint_names])
        oj = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, "object_free")
        ob = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "object")
        if oj < 0 or ob < 0:
            raise ValueError("the scene has no free body 'object' with joint 'object_free'")
        jid = {int(model.jnt_qposadr[j]): j for j in range(model.njnt)}
        act_joint = np.array([list(adr).index(int(model.jnt_qposadr[model.actuator_trnid[u, 0]]))
                              for u in range(model.nu)])
        flex_joint = np.isin(np.arange(len(adr)), np.asarray(flexion_joints))
        lower = np.array([model.jnt_range[jid[int(a)], 0] for a in adr])
        return DynamicScene(model, adr, int(model.jnt_qposadr[oj]), ob, act_joint, flex_joint[act_joint],
                            flex_joint, lower, np.array(model.actuator_ctrlrange), settings)

    def targets(self, hand_qpos: np.ndarray) -> dict:
        """The protocol's states of realised joints ``hand_qpos (C, J)``: named (C, J) / (C, U).

        ``qpos_pregrasp``: the starting joints (flexions opened by ``open_angle``);
        ``ctrl_pregrasp``, ``ctrl_grasp``, ``ctrl_squeeze``: position targets of the phases.
        """
        s = self.settings
        hand_qpos = np.asarray(hand_qpos, np.float64)
        pre = np.maximum(hand_qpos - s.open_angle * self.flexion_joint, self.joint_lower)
        lo, hi = self.ctrl_range[:, 0], self.ctrl_range[:, 1]
        grasp = np.clip(hand_qpos[:, self.actuator_joint], lo, hi)
        return dict(qpos_pregrasp=pre, ctrl_pregrasp=np.clip(pre[:, self.actuator_joint], lo, hi),
                    ctrl_grasp=grasp, ctrl_squeeze=np.clip(grasp + s.squeeze * self.flexion_actuator, lo, hi))

    @property
    def load(self) -> float:
        """Magnitude of the external force, N."""
        s = self.settings
        return s.force_factor * float(self.model.body_mass[self.object_body]) * s.gravity

    def control_schedule(self, ctrl_pregrasp, ctrl_grasp, ctrl_squeeze):
        """(T, U) position targets of the approach and squeeze phases (linear ramps)."""
        na, ns, _ = self.settings.steps(self.model.opt.timestep)
        fa = ((np.arange(na) + 1) / na)[:, None]
        fs = ((np.arange(ns) + 1) / ns)[:, None]
        return np.concatenate([ctrl_pregrasp + fa * (ctrl_grasp - ctrl_pregrasp),
                               ctrl_grasp + fs * (ctrl_squeeze - ctrl_grasp)])


def _quat_angle(q, q0):
    """Rotation angle (rad) between unit quaternions q and q0 (wxyz)."""
    dot = jnp.abs(jnp.sum(q * q0, axis=-1)) / (jnp.linalg.norm(q, axis=-1) * jnp.linalg.norm(q0, axis=-1))
    return 2.0 * jnp.arccos(jnp.clip(dot, 0.0, 1.0))


@persistent_jit(name="dynamic.mjx", identity=f"mujoco {mujoco.__version__}",
                static_argnames=("steps", "object_body", "object_adr", "hand_adr", "hand_body"))
def _dynamic_batch(m, qpos0, forces, hold_steps, hand_pos, hand_quat, qpos_pre, ctrl_pre, ctrl_grasp, ctrl_squeeze, *,
                   steps: tuple, object_body: int, object_adr: int, hand_adr: tuple, hand_body: int):
    """The MJX test of a batch of grasps in scene ``m`` (an ``mjx.Model``, an argument so that
    every scene of the same structure shares the compile); see :func:`make_dynamic_kernel`.
    ``hold_steps`` is traced, so the closing alone (0 steps, the settle check) is this program too."""
    from mujoco import mjx  # here, not at import: MJX's import costs ~0.4 s and only this kernel needs it

    na, ns = steps
    m0 = m
    ob, oadr = object_body, object_adr
    adr = jnp.asarray(hand_adr)
    d0 = mjx.make_data(m)
    fa = ((jnp.arange(na, dtype=jnp.float32) + 1) / na)[:, None]
    fs = ((jnp.arange(ns, dtype=jnp.float32) + 1) / ns)[:, None]

    def one(hand_pos, hand_quat, qpos_pre, ctrl_pre, ctrl_grasp, ctrl_squeeze):
        # MJX places a mocap body's children from its model pose, not its mocap pose (MuJoCo
        # uses the mocap pose): the hand's base pose goes into the model too, so both agree.
        m = m0.replace(body_pos=m0.body_pos.at[hand_body].set(hand_pos),
                       body_quat=m0.body_quat.at[hand_body].set(hand_quat))
        d = d0.replace(qpos=qpos0.at[adr].set(qpos_pre), ctrl=ctrl_pre, mocap_pos=hand_pos[None],
                       mocap_quat=hand_quat[None])
        # kinematics alone places the object (each step runs the full forward pass itself), a
        # far smaller program than mjx.forward's collision and solver
        start = mjx.kinematics(m, d).xipos[ob]
        schedule = jnp.concatenate([ctrl_pre + fa * (ctrl_grasp - ctrl_pre),
                                    ctrl_grasp + fs * (ctrl_squeeze - ctrl_grasp)])

        def drive(d, u):
            return mjx.step(m, d.replace(ctrl=u)), None

        d, _ = jax.lax.scan(drive, d, schedule)
        com0, quat0 = d.xipos[ob], d.qpos[oadr + 3:oadr + 7]

        def hold(f):
            def step(_, carry):
                d, dmax, rmax = carry
                d = mjx.step(m, d)
                disp = jnp.linalg.norm(d.xipos[ob] - com0)
                rot = _quat_angle(d.qpos[oadr + 3:oadr + 7], quat0)
                bad = ~(jnp.isfinite(disp) & jnp.isfinite(rot))
                return (d, jnp.where(bad, jnp.inf, jnp.maximum(dmax, disp)),
                        jnp.where(bad, jnp.inf, jnp.maximum(rmax, rot)))

            loaded = d.replace(xfrc_applied=d.xfrc_applied.at[ob, :3].set(f))
            _, dmax, rmax = jax.lax.fori_loop(0, hold_steps, step, (loaded, jnp.zeros(()), jnp.zeros(())))
            return dmax, rmax

        dmax, rmax = jax.vmap(hold)(forces)
        return dmax, rmax, jnp.linalg.norm(com0 - start)

    return jax.vmap(one)(hand_pos, hand_quat, qpos_pre, ctrl_pre, ctrl_grasp, ctrl_squeeze)


def make_dynamic_kernel(ds: DynamicScene):
    """The MJX dynamic test of a scene as a function of a batch of grasps.

    ``kernel(hand_pos (C,3), hand_quat (C,4), qpos_pregrasp (C,J), ctrl_pregrasp (C,U),
    ctrl_grasp (C,U), ctrl_squeeze (C,U)) -> (displacement (C,6), rotation (C,6), settle (C,))``:
    the largest centre-of-mass travel (m) and rotation (rad) of the object during the hold of
    each direction, measured from its pose after the squeeze, and how far closing and
    squeezing moved it (m).  The six directions fork from one closing: the simulation is
    deterministic, so this equals resetting and closing again for each.
    """
    m, qpos0, forces, hold, static = _kernel_args(ds)
    return lambda *args: _dynamic_batch(m, qpos0, forces, hold, *args, **static)


def _kernel_args(ds: DynamicScene, hold_steps: int | None = None):
    """The arguments of :func:`_dynamic_batch` for scene ``ds`` but the grasps: the model,
    its qpos0, the six loads and the hold's steps (the protocol's if None), and the statics."""
    from mujoco import mjx

    na, ns, nh = ds.settings.steps(ds.model.opt.timestep)
    # JAX's default float width (float32; float64 with jax_enable_x64), as put_model's arrays;
    # the steps an int32 array, so that every length is one program
    m, qpos0, forces, hold = replicate((mjx.put_model(ds.model), jnp.asarray(ds.model.qpos0),
                                        jnp.asarray(ds.load * DIRECTIONS),
                                        jnp.asarray(nh if hold_steps is None else hold_steps, jnp.int32)))
    static = dict(steps=(na, ns), object_body=int(ds.object_body), object_adr=int(ds.object_qpos_adr),
                  hand_adr=tuple(int(a) for a in ds.hand_qpos_adr),
                  hand_body=int(np.flatnonzero(ds.model.body_mocapid >= 0)[0]))
    return m, qpos0, forces, hold, static


def make_settle_kernel(ds: DynamicScene):
    """The MJX approach and squeeze alone: ``kernel(hand_pos (C,3), hand_quat (C,4),
    qpos_pregrasp (C,J), ctrl_pregrasp (C,U), ctrl_grasp (C,U), ctrl_squeeze (C,U)) -> (C,)``,
    how far closing and squeezing moved the free object (m), the ``settle`` of
    :func:`make_dynamic_kernel`: its program with holds of no step."""
    m, qpos0, forces, hold, static = _kernel_args(ds, hold_steps=0)
    return lambda *args: _dynamic_batch(m, qpos0, forces, hold, *args, **static)[2]


def _verdict(settings: DynamicSettings, disp: np.ndarray, rot: np.ndarray) -> np.ndarray:
    """(C,) stable: within both limits in every direction (disp, rot (C, 6))."""
    return np.all((disp < settings.max_displacement) & (rot < np.deg2rad(settings.max_rotation_deg)), axis=-1)


def squeeze_mujoco(ds: DynamicScene, d: mujoco.MjData, hand_pos, hand_quat, qpos_pregrasp, ctrl_pregrasp,
                   schedule) -> np.ndarray:
    """Reset ``d`` to one grasp's pre-grasp and run its approach and squeeze (``schedule``, from
    :meth:`DynamicScene.control_schedule`) in plain MuJoCo; returns the object's centre of mass
    before them (3,)."""
    m = ds.model
    mujoco.mj_resetData(m, d)
    d.qpos[ds.hand_qpos_adr] = qpos_pregrasp
    d.ctrl[:] = ctrl_pregrasp
    d.mocap_pos[0] = hand_pos
    d.mocap_quat[0] = hand_quat
    mujoco.mj_forward(m, d)
    start = d.xipos[ds.object_body].copy()
    for u in schedule:
        d.ctrl[:] = u
        mujoco.mj_step(m, d)
    return start


# Worker threads of the plain-MuJoCo test, one MjData each; the results do not depend on it.
MUJOCO_THREADS = os.cpu_count() or 1

# What each rollout step sets: the position targets, the load and the hand's base pose.
_CONTROL_SPEC = int(mujoco.mjtState.mjSTATE_CTRL | mujoco.mjtState.mjSTATE_XFRC_APPLIED
                    | mujoco.mjtState.mjSTATE_MOCAP_POS | mujoco.mjtState.mjSTATE_MOCAP_QUAT)
_FULL = int(mujoco.mjtState.mjSTATE_FULLPHYSICS)


def _object_com(ds: DynamicScene, qpos: np.ndarray) -> np.ndarray:
    """(..., 3) object centre of mass of scene ``qpos (..., nq)``, as ``mj_kinematics`` places it."""
    m, a = ds.model, ds.object_qpos_adr
    q = qpos[..., a + 3:a + 7] / np.linalg.norm(qpos[..., a + 3:a + 7], axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    rot = np.stack([np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
                    np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
                    np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1)], -2)
    return qpos[..., a:a + 3] + rot @ m.body_ipos[ds.object_body]


def _pack(ds: DynamicScene, d: mujoco.MjData, spec: int) -> np.ndarray:
    """The ``spec`` state of ``d`` as one vector."""
    out = np.empty(mujoco.mj_stateSize(ds.model, spec))
    mujoco.mj_getState(ds.model, d, out, spec)
    return out


def _squeeze_rollout(ds: DynamicScene, d: mujoco.MjData, hand_pos, hand_quat, qpos_pregrasp, ctrl_pregrasp,
                     ctrl_grasp, ctrl_squeeze):
    """One grasp's approach and squeeze in one rollout: (the FULLPHYSICS start state, the
    (1, T, .) states after each step, the settle shift (m)); ``d`` is left at the last step."""
    m = ds.model
    nq = m.nq
    mujoco.mj_resetData(m, d)
    d.qpos[ds.hand_qpos_adr] = qpos_pregrasp
    d.mocap_pos[0], d.mocap_quat[0] = hand_pos, hand_quat
    start = _pack(ds, d, _FULL)
    schedule = ds.control_schedule(ctrl_pregrasp, ctrl_grasp, ctrl_squeeze)
    controls = []
    for u in schedule:
        d.ctrl[:] = u
        controls.append(_pack(ds, d, _CONTROL_SPEC))
    squeeze, _ = rollout.rollout(m, d, start, np.stack(controls)[None], control_spec=_CONTROL_SPEC)
    # After each step, d.xipos is the pose that step started from: the squeezed pose is that of
    # the last step's start (the approach and squeeze take two steps or more).
    com0 = _object_com(ds, squeeze[0, -2, 1:1 + nq])
    return start, squeeze, float(np.linalg.norm(com0 - _object_com(ds, start[1:1 + nq])))


def _one_grasp(ds: DynamicScene, d: mujoco.MjData, hand_pos, hand_quat, qpos_pregrasp, ctrl_pregrasp, ctrl_grasp,
               ctrl_squeeze):
    """(displacement (6,), rotation (6,), settle) of one grasp: one squeeze rollout, then the six
    loaded holds forked from its final state (warmstart included, so each equals a re-squeeze)."""
    m = ds.model
    ob, oadr, nq = ds.object_body, ds.object_qpos_adr, m.nq
    _, _, nh = ds.settings.steps(m.opt.timestep)
    start, squeeze, settle = _squeeze_rollout(ds, d, hand_pos, hand_quat, qpos_pregrasp, ctrl_pregrasp,
                                              ctrl_grasp, ctrl_squeeze)
    warmstart = d.qacc_warmstart.copy()  # the data is left at the rollout's last step
    squeezed = squeeze[0, -1]
    loads = []
    for direction in DIRECTIONS:
        d.xfrc_applied[ob, :3] = ds.load * direction
        loads.append(_pack(ds, d, _CONTROL_SPEC))
    hold, _ = rollout.rollout(m, d, squeezed, np.stack(loads)[:, None], control_spec=_CONTROL_SPEC, nstep=nh,
                              initial_warmstart=warmstart)
    qpos = hold[..., 1:1 + nq]  # (6, nh, nq): the FULLPHYSICS state is time, qpos, qvel, act...
    # After each step, d.xipos is the pose that step started from: the squeezed one, then the hold's.
    measured = np.concatenate([np.broadcast_to(squeezed[1:1 + nq], (len(DIRECTIONS), 1, nq)), qpos[:, :-1]], 1)
    com0 = _object_com(ds, squeeze[0, -2, 1:1 + nq])  # the approach and squeeze take two steps or more
    quat0 = squeezed[1 + oadr + 3:1 + oadr + 7]
    disp = np.linalg.norm(_object_com(ds, measured) - com0, axis=-1)
    q = qpos[..., oadr + 3:oadr + 7]
    dot = np.abs(q @ quat0) / (np.linalg.norm(q, axis=-1) * np.linalg.norm(quat0))
    rot = 2.0 * np.arccos(np.clip(dot, 0.0, 1.0))
    bad = ~(np.isfinite(disp) & np.isfinite(rot)).all(axis=1)
    disp, rot = disp.max(axis=1), rot.max(axis=1)
    disp[bad] = rot[bad] = np.inf
    return disp, rot, settle


_STATE_KEYS = ("hand_pos", "hand_quat", "qpos_pregrasp", "ctrl_pregrasp", "ctrl_grasp", "ctrl_squeeze")


MJX_CHUNK = 256  # grasps per MJX call of the dynamic test (one compiled shape)


def dynamic_test_mujoco(ds: DynamicScene, hand_pos, hand_quat, qpos_pregrasp, ctrl_pregrasp, ctrl_grasp,
                        ctrl_squeeze, *, threads: int = MUJOCO_THREADS):
    """The same test in plain MuJoCo (host, float64), ``mujoco.rollout`` on ``threads`` threads.

    Returns (displacement (C,6), rotation (C,6), settle (C,)) like :func:`make_dynamic_kernel`.
    """
    args = [np.asarray(a, np.float64) for a in (hand_pos, hand_quat, qpos_pregrasp, ctrl_pregrasp, ctrl_grasp,
                                                 ctrl_squeeze)]
    C = len(args[0])
    disp = np.zeros((C, len(DIRECTIONS)))
    rot = np.zeros((C, len(DIRECTIONS)))
    settle = np.zeros(C)

    def one(d, c):
        disp[c], rot[c], settle[c] = _one_grasp(ds, d, *(a[c] for a in args))

    _threaded(ds, C, threads, one)
    return disp, rot, settle


def _threaded(ds: DynamicScene, C: int, threads: int, one) -> None:
    """``one(d, c)`` for every grasp c < C on ``threads`` worker threads, one MjData each."""
    n = max(1, min(int(threads), C))

    def work(t):
        d = mujoco.MjData(ds.model)
        for c in range(t, C, n):
            one(d, c)

    if n == 1:
        work(0)
    else:
        with concurrent.futures.ThreadPoolExecutor(n) as pool:
            list(pool.map(work, range(n)))  # list(): a worker's exception is raised here


def settle_mujoco(ds: DynamicScene, hand_pos, hand_quat, qpos_pregrasp, ctrl_pregrasp, ctrl_grasp, ctrl_squeeze,
                  *, threads: int = MUJOCO_THREADS) -> np.ndarray:
    """The approach and squeeze of :func:`dynamic_test_mujoco` alone: (C,) settle shifts (m)."""
    args = [np.asarray(a, np.float64) for a in (hand_pos, hand_quat, qpos_pregrasp, ctrl_pregrasp, ctrl_grasp,
                                                 ctrl_squeeze)]
    settle = np.zeros(len(args[0]))

    def one(d, c):
        settle[c] = _squeeze_rollout(ds, d, *(a[c] for a in args))[2]

    _threaded(ds, len(settle), threads, one)
    return settle


def settle_check(ds: DynamicScene, *, use_mjx: bool, chunk: int = MJX_CHUNK):
    """How far the free object moves while the hand closes on it, for realisation's verdict.

    Returns ``shift(hand_pos (n,3), hand_quat (n,4) wxyz, hand_qpos (n,J)) -> (n,)`` metres: the
    dynamic test's approach and squeeze (its ``settle_shift``) from the realised hand, without
    the loaded holds; MJX (one compiled shape of ``chunk`` grasps) or plain MuJoCo.
    """
    kernel = make_settle_kernel(ds) if use_mjx else None

    def shift(hand_pos, hand_quat, hand_qpos) -> np.ndarray:
        states = ds.targets(hand_qpos)
        states.update(hand_pos=hand_pos, hand_quat=hand_quat)
        args = [np.asarray(states[k], np.float64) for k in _STATE_KEYS]
        if not len(args[0]):
            return np.zeros(0)
        if not use_mjx:
            return settle_mujoco(ds, *args)
        return np.asarray(chunked_calls(kernel, args, _mjx_chunk(len(args[0]), chunk)), np.float64)

    return shift


def _run(ds: DynamicScene, states: dict, use_mjx: bool, kernel=None, chunk: int = MJX_CHUNK):
    """(displacement (n,6), rotation (n,6), settle (n,)) of the protocol states (named (n, ...))."""
    args = [np.asarray(states[k], np.float64) for k in _STATE_KEYS]
    n = len(args[0])
    if not use_mjx:
        return dynamic_test_mujoco(ds, *args)
    kernel = make_dynamic_kernel(ds) if kernel is None else kernel
    return tuple(np.asarray(x, np.float64) for x in chunked_calls(kernel, args, _mjx_chunk(n, chunk)))


def _mjx_chunk(n: int, chunk: int) -> int:
    """Rows per MJX call for n grasps: one compiled shape, the last chunk padded with its first
    grasp (on a CPU, a small batch is not padded up to the chunk, whose cost there grows with
    its size)."""
    return min(chunk, n) if jax.default_backend() == "cpu" else chunk


def dynamic_test(batch, rz, ds: DynamicScene, *, kernel=None, use_mjx: bool = True, chunk: int = MJX_CHUNK):
    """Run the dynamic test on realised grasps (``batch.realised``, from realisation).

    Adds to ``batch.realised``: the protocol states (``qpos_pregrasp``, ``ctrl_pregrasp``,
    ``ctrl_grasp``, ``ctrl_squeeze``), ``displacement`` and ``rotation`` (C,) (the worst
    direction; NaN where not simulated), ``dynamic_stable`` (C,), the reason code
    ``Reason.DROPPED`` where a realised grasp drops the object, and the replayable ``scene``.
    Only grasps whose realisation passed every verdict (realised reason ``ACCEPTED``) are
    simulated.  ``use_mjx=False`` runs plain MuJoCo.
    """
    r = dict(batch.realised)
    C = len(r["reason"])
    run = r["reason"] == Reason.ACCEPTED
    states = ds.targets(np.where(run[:, None], r["hand_qpos"], 0.0))
    states.update(hand_pos=r["hand_pos"], hand_quat=r["hand_quat"])
    disp = np.full(C, np.nan)
    rot = np.full(C, np.nan)
    settle = np.full(C, np.nan)
    idx = np.flatnonzero(run)
    if idx.size:
        d_, r_, settle[idx] = _run(ds, {k: np.asarray(states[k])[idx] for k in _STATE_KEYS}, use_mjx, kernel, chunk)
        disp[idx], rot[idx] = d_.max(axis=1), r_.max(axis=1)
    stable = np.zeros(C, bool)
    if idx.size:
        stable[idx] = _verdict(ds.settings, d_, r_)
    reason = r["reason"].copy()
    reason[run & ~stable] = Reason.DROPPED
    r.update({k: np.asarray(states[k], np.float64) for k in _STATE_KEYS[2:]})
    r.update(displacement=disp, rotation=rot, settle_shift=settle, dynamic_stable=stable,
             reason=reason.astype(np.int8), scene=scene_files(rz, ds))
    return dataclasses.replace(batch, realised=r)


@dataclasses.dataclass(frozen=True)
class SceneFiles:
    """A replayable MuJoCo scene: the MJCF text and its asset files (name -> bytes)."""

    xml: str
    assets: dict
    dynamic: DynamicSettings
    mu: float
    scale: object  # the object's file-to-metre scale (a float or per-axis factors)
    flexion_joints: tuple  # names of the hand joints that close a finger


def scene_files(rz, ds: DynamicScene) -> SceneFiles:
    """The scene of ``ds`` as MJCF text (mesh ``object.obj`` beside it, if the object has one)."""
    from fsjax.scene import SceneSettings, scene_spec

    obj = rz.obj
    assets = {}
    mesh_file = ""
    if obj.mesh_vertices is not None:
        buf = io.StringIO()
        buf.write("# fsjax object mesh (object frame, metres)\n")
        np.savetxt(buf, obj.mesh_vertices, fmt="v %.7f %.7f %.7f")
        np.savetxt(buf, obj.mesh_faces + 1, fmt="f %d %d %d")
        assets["object.obj"] = buf.getvalue().encode()
        mesh_file = "object.obj"
    spec = scene_spec(rz.hand, obj, ds.scene_settings or SceneSettings(), mesh_file=mesh_file)
    if mesh_file:
        spec.assets = {mesh_file: assets[mesh_file]}
    names = tuple(n for n, f in zip(rz.hand.joint_names, ds.flexion_joint) if f)
    return SceneFiles(xml=spec.to_xml(), assets=assets, dynamic=ds.settings, mu=float(obj.mu),
                      scale=getattr(obj, "scale", 1.0), flexion_joints=names)


def load_saved(folder) -> tuple[DynamicScene, dict]:
    """A saved batch (``GraspBatch.save``): its ``scene.xml`` as a :class:`DynamicScene` with the
    batch's dynamic-test settings, and the arrays of its ``grasps.npz``."""
    folder = Path(folder)
    model = mujoco.MjModel.from_xml_path(str(folder / "scene.xml"))
    with np.load(folder / "grasps.npz") as f:
        g = {k: f[k] for k in f.files}
    fields = {f.name for f in dataclasses.fields(DynamicSettings)}
    settings = DynamicSettings(**{k[len("dynamic_"):]: g[k].item() for k in g
                                  if k.startswith("dynamic_") and k[len("dynamic_"):] in fields})
    names = [model.joint(j).name for j in range(model.njnt) if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE]
    flex = [names.index(str(n)) for n in g["flexion_joints"]]
    return DynamicScene.from_model(model, names, flex, settings), g


def _replay_part(args):
    """One process's share of :func:`replay`: plain MuJoCo on the saved scene."""
    folder, states, threads = args
    return dynamic_test_mujoco(load_saved(folder)[0], *[np.asarray(states[k], np.float64) for k in _STATE_KEYS],
                               threads=threads)


def replay(folder, *, use_mjx: bool = False, rows=None, processes: int = 1):
    """Replay saved grasps (``GraspBatch.save``) in the saved ``scene.xml``: the dynamic test.

    Only ``scene.xml`` and ``grasps.npz`` are read (no fsjax model objects), so this is what
    anyone with MuJoCo can do.  ``rows``: the grasps to replay (default: every one that was
    simulated, ``displacement`` saved finite); ``processes``: plain-MuJoCo worker processes.
    Returns (displacement (C,), rotation (C,), stable (C,)), NaN / False where not replayed.
    """
    ds, g = load_saved(folder)
    C = len(g["hand_pos"])
    run = np.isfinite(g["displacement"]) if "displacement" in g else np.ones(C, bool)
    idx = np.flatnonzero(run) if rows is None else np.intersect1d(np.asarray(rows, int), np.flatnonzero(run))
    disp = np.full(C, np.nan)
    rot = np.full(C, np.nan)
    stable = np.zeros(C, bool)
    if idx.size:
        states = {k: g[k][idx] for k in _STATE_KEYS}
        if use_mjx:
            d_, r_, _ = _run(ds, states, True)
        else:
            parts = np.array_split(np.arange(idx.size), max(1, min(int(processes), idx.size)))
            # the processes share the cores: each runs its share of the threads
            threads = max(1, MUJOCO_THREADS // len(parts))
            jobs = [(str(folder), {k: v[p] for k, v in states.items()}, threads) for p in parts]
            if len(jobs) == 1:
                outs = [_run(ds, states, False)]
            else:
                import multiprocessing

                with multiprocessing.get_context("spawn").Pool(len(jobs)) as pool:
                    outs = pool.map(_replay_part, jobs)
            d_ = np.concatenate([o[0] for o in outs])
            r_ = np.concatenate([o[1] for o in outs])
        disp[idx], rot[idx] = d_.max(axis=1), r_.max(axis=1)
        stable[idx] = _verdict(ds.settings, d_, r_)
    return disp, rot, stable
