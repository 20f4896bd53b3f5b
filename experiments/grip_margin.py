"""Does the load check leave a margin for the hand's grip?  The squeezed grip of each accepted
grasp of a saved batch, beside its force resistance and whether it held.

    fsjax synthesize --object waschmittel --radius r1 --chains 128 --rounds 2 --out DIR
    python experiments/grip_margin.py DIR/grasps

For each accepted grasp the dynamic test ran on, the hand is closed and squeezed in plain
MuJoCo (the test's first two phases) and the contact normal forces on the object summed
(the grip, N).  The grasp resists ``resistance x grip`` newtons through the centre of mass in
every direction (``fsjax.quality.force_resistance_exact``, per unit normal force), so
``margin = resistance x grip / load`` > 1 is what the load check
(``RealisationSettings.hold_ratio``) is meant to ensure.  Printed, and written next to the
batch as ``grip_margin.json``: held and dropped by grip, resistance and margin, and what a
threshold on the resistance or on the margin would keep.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import mujoco
import numpy as np

import provenance  # experiments/provenance.py
from load_bearing import pad_forces  # experiments/load_bearing.py

from fsjax import dynamic


def grips(folder: Path) -> tuple[list[dict], float]:
    """Per tested accepted grasp: its row, held, resistance, grip (N) and hand geoms touching."""
    ds, g = dynamic.load_saved(folder)
    m = ds.model
    d = mujoco.MjData(m)
    tested = np.flatnonzero(g["accepted"] & np.isfinite(g["displacement"]))
    rows = []
    for c in tested:
        schedule = ds.control_schedule(g["ctrl_pregrasp"][c], g["ctrl_grasp"][c], g["ctrl_squeeze"][c])
        dynamic.squeeze_mujoco(ds, d, g["hand_pos"][c], g["hand_quat"][c], g["qpos_pregrasp"][c],
                               g["ctrl_pregrasp"][c], schedule)
        forces = pad_forces(m, d, ds.object_body)
        rows.append(dict(row=int(c), held=bool(g["dynamic_stable"][c]), resistance=float(g["force_resistance"][c]),
                         grip_n=sum(fn for _, fn, _ in forces.values()), geoms=len(forces),
                         settle_mm=1e3 * float(g["settle_shift"][c])))
    return rows, float(ds.load)


def kept(held: np.ndarray, keep: np.ndarray) -> dict:
    return dict(kept=int(keep.sum()), held=int(held[keep].sum()), holders_lost=int(np.sum(held & ~keep)))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("batch", type=Path, help="a saved batch folder (GraspBatch.save: grasps.npz, scene.xml)")
    args = ap.parse_args(argv)
    rows, load = grips(args.batch)
    if not rows:
        raise SystemExit(f"{args.batch}: no accepted grasp was dynamically tested")
    held = np.array([r["held"] for r in rows])
    res = np.array([r["resistance"] for r in rows])
    grip = np.array([r["grip_n"] for r in rows])
    margin = res * grip / load
    print(f"{len(rows)} tested, {int(held.sum())} held; load {load:.3f} N")
    for name, v in (("grip N", grip), ("resistance", res), ("margin", margin)):
        quartiles = np.percentile(v[held], [5, 50, 95]) if held.any() else []
        print(f"{name:<11} held p5/50/95 {np.round(quartiles, 3)}   dropped {np.round(np.sort(v[~held]), 3)}")
    by_resistance = {f"{t:g}": kept(held, res >= t) for t in (0.075, 0.09, 0.1, 0.125)}
    by_margin = {f"{t:g}": kept(held, margin >= t) for t in (1.0, 1.2, 1.5, 2.0)}
    for label, table in (("resistance >=", by_resistance), ("margin >=", by_margin)):
        for t, k in table.items():
            print(f"{label} {t}: kept {k['kept']}, held {k['held']}, holders lost {k['holders_lost']}")
    provenance.write_json(args.batch, "grip_margin.json", dict(
        experiment="grip_margin", commit=provenance.commit(), device="cpu (plain MuJoCo)", load_n=load,
        rows=rows, by_resistance=by_resistance, by_margin=by_margin))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
