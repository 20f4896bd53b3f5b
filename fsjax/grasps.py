"""The result of grasp synthesis: a batch of grasps, one per chain, with named arrays.

``GraspBatch`` is produced by :func:`fsjax.search.synthesize` (the contact-level fields) and
extended by :mod:`fsjax.realisation` (hand pose, joints, realised contacts and verdicts).
Shapes: C grasps, K fingers, A actuated hand coordinates.
"""

from __future__ import annotations

import dataclasses
import enum
from pathlib import Path
from typing import ClassVar, Optional

import numpy as np


class Reason(enum.IntEnum):
    """Why a grasp left the funnel, one code for every stage, in the order the stages run:
    a larger code got further (search, final check, realisation, verdicts)."""

    ACCEPTED = 0  # held by every verdict that was run
    NO_UNITS = 1  # the object has no (or too few) fingertip units at this radius
    SIZE = 2  # the object is too large or too small for the hand
    NOT_RUN = 3  # the chain never got a result (a budget ran out first)
    UNSTABLE = 4  # planned contacts not force closed (Q <= the margin)
    UNREACHABLE = 5  # reachability residual R above the threshold
    COLLIDING = 6  # every candidate's aligned hand touches the object away from the pads
    OFF_OBJECT = 7  # a planned contact is not on the object
    ALIGN_FAILED = 8  # the hand could not be aligned on the contacts
    PALM = 9  # after closing, the palm or a knuckle touches the object
    BLOCKED = 10  # a finger collides even fully open
    MISSED = 11  # a finger closed without touching the object
    NON_PAD = 12  # the object touches the hand somewhere other than the pads
    NOT_FORCE_CLOSED = 13  # realised contacts not force closed (Q <= the margin)
    WEAK = 14  # realised contacts force closed but resist too small a load for their grip
    PUSHED = 15  # closing the hand on the free object moves it past realisation's settle limit
    DROPPED = 16  # the dynamic test: the object moved or turned past the limits


REASONS = {
    Reason.ACCEPTED: "accepted",
    Reason.NO_UNITS: "no fingertip units on the object",
    Reason.SIZE: "object too large or too small for the hand",
    Reason.NOT_RUN: "not run",
    Reason.UNSTABLE: "planned contacts not force closed",
    Reason.UNREACHABLE: "reachability residual above threshold",
    Reason.COLLIDING: "aligned hand collides away from the pads",
    Reason.OFF_OBJECT: "contact not on the object",
    Reason.ALIGN_FAILED: "alignment failed",
    Reason.PALM: "palm or knuckle touches the object",
    Reason.BLOCKED: "a finger collides even fully open",
    Reason.MISSED: "a finger closed without touching the object",
    Reason.NON_PAD: "contact other than at the fingertip pads",
    Reason.NOT_FORCE_CLOSED: "realised contacts not force closed",
    Reason.WEAK: "realised contacts bear too little load",
    Reason.PUSHED: "closing the hand pushes the free object away",
    Reason.DROPPED: "dropped in the dynamic test",
}


# Realised verdicts, by what they certify: the hand touches the object with its pads only
# (collision free), and the realised contacts are also force closed (the paper's "Stable").
CLEAN = (Reason.ACCEPTED, Reason.NOT_FORCE_CLOSED, Reason.WEAK, Reason.PUSHED)
FORCE_CLOSED = (Reason.ACCEPTED, Reason.WEAK, Reason.PUSHED)

@dataclasses.dataclass(frozen=True)
class GraspBatch:
    """A batch of synthesised (and possibly realised) fingertip grasps.

    Contact normals are INWARD unit normals (the direction each fingertip pushes).
    """

    units: np.ndarray  # (C, K) int32, level-0 node index of each contact in the hierarchy
    positions: np.ndarray  # (C, K, 3) planned contact positions C_g*
    normals: np.ndarray  # (C, K, 3) planned inward contact normals
    quality: np.ndarray  # (C,) exact L1 quality Q_mu of the planned contacts (NaN: not needed, see final_check)
    residual: np.ndarray  # (C,) exact reachability residual R of Eq. (5)
    theta: np.ndarray  # (C,) objective θ = Q + αR - βP of the final solution, α < 0 (search.Params keeps |α|)
    sample: np.ndarray  # (C,) int32, nearest manifold sample
    joints: np.ndarray  # (C, A) that sample's actuated joint values (Joint_g init)
    accepted: np.ndarray  # (C,) bool, passed the final check of Sec. V-A
    rounds: np.ndarray  # (C,) int32, runs of Alg. 1 this chain needed (restarts + 1)
    reason: np.ndarray  # (C,) int8 code of why a grasp was rejected, 0 if accepted
    object_name: str = ""
    mu: float = float("nan")  # the friction coefficient the grasps were planned and judged at
    realised: Optional[dict] = None  # filled by fsjax.realisation: name -> (C, ...) array
    stats: Optional[dict] = None  # run statistics of synthesis (time per stage, evaluations)

    def __len__(self) -> int:
        return int(self.units.shape[0])

    @staticmethod
    def unrun(num_chains: int, num_fingers: int, num_actuated: int, reason: Reason, *, object_name: str = "",
              mu: float = float("nan"), message: str = "") -> "GraspBatch":
        """A batch in which no chain could run, all with one ``reason`` (an object the hand
        cannot grasp at all), so that a batch job still saves a result that names the cause."""
        C, K = int(num_chains), int(num_fingers)
        nan = np.full(C, np.nan)
        funnel = {"chains": C, "hypotheses": 0, "accepted": 0}
        return GraspBatch(units=np.full((C, K), -1, np.int32), positions=np.full((C, K, 3), np.nan),
                          normals=np.full((C, K, 3), np.nan), quality=nan, residual=nan.copy(), theta=nan.copy(),
                          sample=np.full(C, -1, np.int32), joints=np.full((C, int(num_actuated)), np.nan),
                          accepted=np.zeros(C, bool), rounds=np.zeros(C, np.int32),
                          reason=np.full(C, int(reason), np.int8), object_name=object_name, mu=float(mu),
                          stats=dict(funnel=funnel, message=message, rounds_run=0, time_search=0.0))

    @property
    def num_fingers(self) -> int:
        return int(self.units.shape[1])

    # -- saving ------------------------------------------------------------------------------
    _CONTACT_FIELDS: ClassVar[tuple] = ("units", "positions", "normals", "quality", "residual", "theta", "sample",
                       "joints", "accepted", "rounds", "reason")

    def save(self, folder) -> Path:
        """Write ``grasps.npz`` (named arrays) and, once realised, ``scene.xml`` + mesh assets.

        npz keys (C grasps, K fingers, J hand joints, U actuators; object frame, metres):
        the search's fields under their own names (``positions``/``normals`` = planned contacts
        C_g* with inward normals, ``quality`` = planned Q, ``residual`` = R, ...), and after
        :func:`fsjax.realisation.realise` / ``dynamic_test``: ``hand_pos (C,3)``,
        ``hand_quat (C,4)`` (wxyz; the hand base = the scene's mocap body, in the object
        frame), ``hand_qpos (C,J)`` (hand joints in model order), ``qpos_pregrasp``,
        ``ctrl_pregrasp``, ``ctrl_grasp``, ``ctrl_squeeze`` (the dynamic test's start and
        position targets), ``contacts``/``contact_normals (C,K,3)`` (realised C_g+),
        ``quality_realised (C,)``, ``rho (C,)``, ``collision_free``, ``force_closed``,
        ``dynamic_stable (C,)`` (the three verdicts), ``realised_reason (C,)`` (int8
        :class:`Reason`), ``displacement``/``rotation``/``settle_shift (C,)``, the funnel
        (``funnel_*``), and the scalars ``object_name``, ``object_scale``, ``friction``,
        ``flexion_joints`` and the dynamic test's settings (``dynamic_*``).
        """
        out = Path(folder)
        out.mkdir(parents=True, exist_ok=True)
        arrays = {f: np.asarray(getattr(self, f)) for f in self._CONTACT_FIELDS}
        arrays["object_name"] = np.asarray(self.object_name)
        arrays["friction"] = np.asarray(self.mu)
        funnel = (self.stats or {}).get("funnel")
        if funnel:
            for k, v in funnel.items():
                arrays[f"funnel_{k}"] = np.asarray(v)
        scene = None
        if self.realised is not None:
            for key, value in self.realised.items():
                if key == "scene":
                    scene = value
                    continue
                name = {"quality": "quality_realised", "reason": "realised_reason"}.get(key, key)
                arrays[name] = np.asarray(value)
        if scene is not None:
            arrays["object_scale"] = np.asarray(scene.scale)
            arrays["flexion_joints"] = np.asarray(scene.flexion_joints)
            for k, v in dataclasses.asdict(scene.dynamic).items():
                arrays[f"dynamic_{k}"] = np.asarray(v)
            (out / "scene.xml").write_text(scene.xml)
            for name, data in scene.assets.items():
                (out / name).write_bytes(data)
        np.savez(out / "grasps.npz", **arrays)
        return out
