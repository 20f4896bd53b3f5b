"""The result of grasp synthesis: a batch of grasps, one per chain, with named arrays.

``GraspBatch`` is produced by :func:`fsjax.search.synthesize` (the contact-level fields) and
extended by :mod:`fsjax.realisation` (hand pose, joints, realised contacts and verdicts).
Shapes: C grasps, K fingers, A actuated hand coordinates.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import ClassVar, Optional

import numpy as np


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
    theta: np.ndarray  # (C,) objective theta = Q + alpha R of the final solution
    sample: np.ndarray  # (C,) int32, nearest manifold sample
    joints: np.ndarray  # (C, A) that sample's actuated joint values (Joint_g init)
    accepted: np.ndarray  # (C,) bool, passed the final check of Sec. V-A
    rounds: np.ndarray  # (C,) int32, runs of Alg. 1 this chain needed (restarts + 1)
    reason: np.ndarray  # (C,) int8 code of why a grasp was rejected, 0 if accepted
    object_name: str = ""
    realised: Optional[dict] = None  # filled by fsjax.realisation: name -> (C, ...) array
    stats: Optional[dict] = None  # run statistics of synthesis (time per stage, evaluations)

    def __len__(self) -> int:
        return int(self.units.shape[0])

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
        frame), ``hand_qpos (C,J)`` (hand joints in model order), ``ctrl (C,U)`` (position
        targets of the dynamic test), ``contacts``/``contact_normals (C,K,3)`` (realised C_g+),
        ``quality_realised (C,)``, ``rho (C,)``, ``collision_free``, ``force_closed``,
        ``dynamic_stable (C,)`` (the three verdicts), ``realised_reason (C,)`` (int8, see
        ``fsjax.realisation.REASONS``), ``displacement``/``rotation (C,)``, and the scalars
        ``object_name``, ``object_scale``, ``friction``.
        """
        out = Path(folder)
        out.mkdir(parents=True, exist_ok=True)
        arrays = {f: np.asarray(getattr(self, f)) for f in self._CONTACT_FIELDS}
        arrays["object_name"] = np.asarray(self.object_name)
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
            arrays["friction"] = np.asarray(scene.mu)
            for k, v in dataclasses.asdict(scene.dynamic).items():
                arrays[f"dynamic_{k}"] = np.asarray(v)
            (out / "scene.xml").write_text(scene.xml)
            for name, data in scene.assets.items():
                (out / name).write_bytes(data)
        np.savez(out / "grasps.npz", **arrays)
        return out
