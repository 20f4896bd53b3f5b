"""The paper's statistics of Sec. V (fsjax.evaluation) on hand-made grasps."""

import numpy as np
import pytest

import fsjax


def test_positioning_tolerance_counts_force_closed_neighbours():
    rng = np.random.default_rng(0)
    u = rng.normal(size=(4000, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    ang = np.array([0.0, 2 * np.pi / 3, 4 * np.pi / 3])
    good = 0.03 * np.stack([np.cos(ang), np.sin(ang), 0 * ang], 1)  # 120 deg on the equator
    bad = 0.03 * np.stack([np.cos(0.3 * ang), np.sin(0.3 * ang), 0 * ang], 1)  # all on one side
    args = dict(center=np.zeros(3), mu=0.5, torque_radius=0.03)
    share = fsjax.positioning_tolerance(np.stack([good, bad]), 0.03 * u, u, 0.004, samples=16, **args)
    np.testing.assert_array_equal(share[1.0], [1.0, 0.0])
    np.testing.assert_array_equal(share[2.0], [1.0, 0.0])
    # a limit far beyond the object: the contacts are anywhere, some grasps fail
    wide = fsjax.positioning_tolerance(good[None], 0.03 * u, u, 0.06, factors=(1.0,), samples=64, **args)
    assert 0.0 < wide[1.0][0] < 1.0
    with pytest.raises(ValueError):
        fsjax.positioning_tolerance(good, 0.03 * u, u, 0.004, **args)
