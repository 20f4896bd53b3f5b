"""How far realised contacts lie from the planned ones, against the dynamic verdict.

    python experiments/plan_distance.py DIR [DIR ...]

DIR: a batch saved by ``experiments/fig6.py --save`` (``OBJECT_RADIUS_muMU/grasps.npz``, every
accepted grasp dynamically tested).  For the accepted grasps: the largest distance of a
realised contact from its planned one, in units of the fingertip radius r of the folder's
radius (Sec. V-B), the held and dropped grasps' medians, the distinct grasps (hand poses)
among the drops, and for a few limits how many dropped and held grasps a rule "no realised
contact farther than that from its planned one" would reject, with the held share of the rest;
and how far the object moved while the dynamic test's hand closed (``settle_shift``) and the
realised contacts' force resistance, for the held and the dropped grasps, and what a higher
least force resistance (``RealisationSettings.hold_ratio``) would have kept, and what a limit on
that shift (``RealisationSettings.settle_limit``) would have rejected.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from fsjax import fingertip
from load_bearing import threshold_table  # experiments/load_bearing.py: the least-resistance table

LIMITS = (0.5, 0.75, 1.0, 1.25, 1.5)  # in fingertip radii
HOLD_RATIOS = (0.075, 0.1, 0.125, 0.15)  # RealisationSettings.hold_ratio (0.075) and higher ones
SETTLE_LIMITS = (5.0, 10.0, 12.5, 15.0, 20.0)  # mm, candidates for RealisationSettings.settle_limit


def _median(x) -> float:
    return float(np.median(x)) if x.size else float("nan")


def report(folder: Path) -> None:
    radius = folder.name.split("_mu")[0].rsplit("_", 1)[1]
    r = fingertip.resolve_radius(radius)
    with np.load(folder / "grasps.npz", allow_pickle=True) as z:
        acc = np.flatnonzero(z["accepted"])
        tested = acc[np.isfinite(z["displacement"][acc])]
        held = np.asarray(z["dynamic_stable"][tested], bool)
        far = np.linalg.norm(z["contacts"][tested] - z["positions"][tested], axis=-1).max(axis=1) / r
        poses = np.round(z["hand_pos"][tested], 5)
        settle = 1e3 * np.asarray(z["settle_shift"][tested], float)
        resistance = np.asarray(z["force_resistance"][tested], float)
    dropped = ~held
    print(f"{folder.name}: {tested.size} tested, {held.sum()} held ({100 * held.mean():.1f} %); "
          f"largest contact distance / r (median): held {_median(far[held]):.2f}, "
          f"dropped {_median(far[dropped]):.2f}; {len(np.unique(poses[dropped], axis=0))} distinct dropped grasps")
    print(f"  object shift while closing (mm, median): held {_median(settle[held]):.1f}, dropped "
          f"{_median(settle[dropped]):.1f}; over 10 mm: {int((settle[dropped] > 10).sum())} of "
          f"{int(dropped.sum())} dropped, {int((settle[held] > 10).sum())} held")
    print(f"  force resistance (median): held {_median(resistance[held]):.3f}, dropped "
          f"{_median(resistance[dropped]):.3f}")
    threshold_table(resistance, held, HOLD_RATIOS, indent="  ")
    for limit in SETTLE_LIMITS:
        out = ~(settle <= limit)
        share = 100 * (held & ~out).sum() / max((~out).sum(), 1)
        print(f"  settle limit {limit:4.1f} mm: rejects {int((out & dropped).sum())} dropped, {int((out & held).sum())} "
              f"held; held share of the rest {share:.1f} %")
    for limit in LIMITS:
        out = far > limit
        share = 100 * (held & ~out).sum() / max((~out).sum(), 1)
        distinct = len(np.unique(poses[out & dropped], axis=0))
        print(f"  limit {limit:.2f} r ({1e3 * limit * r:.1f} mm): rejects {int((out & dropped).sum())} dropped "
              f"({distinct} distinct), {int((out & held).sum())} held; held share of the rest {share:.2f} %")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folders", nargs="+", type=Path)
    for folder in ap.parse_args(argv).folders:
        report(folder)


if __name__ == "__main__":
    main()
