"""The result of grasp synthesis: a batch of grasps, one per chain, with named arrays.

``GraspBatch`` is produced by :func:`fsjax.search.synthesize` (the contact-level fields) and
extended by :mod:`fsjax.realisation` (hand pose, joints, realised contacts and verdicts).
Shapes: C grasps, K fingers, A actuated hand coordinates.
"""

from __future__ import annotations

import dataclasses
from typing import Optional

import numpy as np


@dataclasses.dataclass(frozen=True)
class GraspBatch:
    """A batch of synthesised (and possibly realised) fingertip grasps.

    Contact normals are INWARD unit normals (the direction each fingertip pushes).
    """

    units: np.ndarray  # (C, K) int32, level-0 node index of each contact in the hierarchy
    positions: np.ndarray  # (C, K, 3) planned contact positions C_g*
    normals: np.ndarray  # (C, K, 3) planned inward contact normals
    quality: np.ndarray  # (C,) exact L1 quality Q_mu of the planned contacts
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
