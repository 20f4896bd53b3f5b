"""Small objects and grasps shared by the realisation, dynamic and sharding tests (one compile
of each kernel serves all of them)."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import trimesh

from fsjax import dynamic as D
from fsjax import realisation as R
from fsjax.grasps import GraspBatch, Reason
from fsjax.scene import ObjectSettings, SceneSettings, object_model

MU = 0.5  # friction coefficient of the test objects
# realisation's small kernel: few closing samples, two optimisation steps; two tiers of the 4
# nearest candidates per assignment (the tier tests count on them)
BALL_SETTINGS = R.RealisationSettings(opt_steps=2, close_steps=8, close_iters=3, neighbours=4, tiers=2)


def ball(radius=0.035, centre=(0.0, 0.0, 0.15), n=1500, spheres=24):
    rng = np.random.default_rng(0)
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return object_model(np.asarray(centre) + radius * u, u, name="ball", mu=MU,
                        settings=ObjectSettings(num_spheres=spheres, max_radius=0.05), use_cache=False)


def block(zc=0.15, half_y=0.03, spheres=48, transform=None):
    box = trimesh.creation.box(extents=[0.08, 2 * half_y, 0.08])
    box.apply_translation([0, 0, zc])
    if transform is not None:
        box.apply_transform(transform)
    pts, fi = trimesh.sample.sample_surface_even(box, 2000, seed=0)
    return object_model(pts, box.face_normals[fi], name="block", mesh=box, mu=MU,
                        settings=ObjectSettings(num_spheres=spheres, max_radius=0.05, exclude=0.002),
                        use_cache=False)


def batch_of(pos, nrm, sample, joints):
    C = len(pos)
    return GraspBatch(units=np.zeros((C, 3), np.int32), positions=pos, normals=nrm,
                      quality=np.zeros(C), residual=np.zeros(C), theta=np.zeros(C), sample=sample,
                      joints=joints, accepted=np.ones(C, bool), rounds=np.ones(C, np.int32),
                      reason=np.zeros(C, np.int8), object_name="ball", mu=MU)


# The grasp in a frame where the hand's base is not at the origin: a rotation by 120 degrees
# about (1, 1, 1) (x -> y -> z -> x) and a shift, the hand's base pose with the object moved alike.
HAND_QUAT = np.array([0.5, 0.5, 0.5, 0.5])
HAND_POS = np.array([0.05, -0.02, 0.03])
POSE = np.eye(4)
POSE[:3, :3] = [[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]
POSE[:3, 3] = HAND_POS
DYNAMIC_ROWS = 4  # the MJX kernel's one compiled batch size in the tests


def make_dynamic_case(hand):
    """A block held by the pads and an open hand, alternating over ``DYNAMIC_ROWS`` rows:
    (realiser, scene, batch with the realised fields the dynamic test reads)."""
    settings = R.RealisationSettings(opt_steps=0, close_steps=8, close_iters=3)
    local = R.Realiser.build(hand, block(zc=0.13, spheres=24), settings)  # in the hand's frame
    c = jax.jit(lambda q: R._close(local, q, local.centres))(jnp.asarray([0.8, 0.0, 0.0, 0.0]))
    held = np.asarray(c.qpos, float)  # closing from open lands the pads on the block's top edges
    rz = R.Realiser.build(hand, block(zc=0.13, spheres=24, transform=POSE), settings)
    settings = D.DynamicSettings(approach_time=0.2, squeeze_time=0.2, hold_time=0.2)
    ds = D.DynamicScene.build(rz, SceneSettings(), settings)
    C = DYNAMIC_ROWS
    realised = dict(hand_pos=np.tile(HAND_POS, (C, 1)), hand_quat=np.tile(HAND_QUAT, (C, 1)),
                    hand_qpos=np.stack([held, np.zeros(8)] * (C // 2)),
                    reason=np.full(C, Reason.ACCEPTED, np.int8))
    b = dataclasses.replace(batch_of(np.zeros((C, 3, 3)), np.zeros((C, 3, 3)), np.zeros(C, int), np.zeros((C, 4))),
                            realised=realised)
    return rz, ds, b
