"""Random grasps with a known answer, shared by the tests and the benchmarks."""

from __future__ import annotations

import numpy as np


def sphere_grasps(rng: np.random.Generator, n: int, num_contacts: int = 3, radius: float = 1.0):
    """(n, K, 3) contacts uniform on a sphere of ``radius`` about the origin, and their inward
    normals (towards the centre)."""
    u = rng.standard_normal((n, num_contacts, 3))
    u /= np.linalg.norm(u, axis=-1, keepdims=True)
    return radius * u, -u
