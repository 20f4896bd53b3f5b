"""The dynamic test's squeeze depth, replayed on saved batches (`fsjax synthesize --out DIR`).

    python experiments/squeeze_sweep.py DIR/grasps [DIR/grasps ...] [--factors 1 1.5 2]

For the accepted grasps of each batch, the dynamic test is replayed in plain MuJoCo with only
the squeeze targets scaled: ctrl_squeeze = ctrl_grasp + f (ctrl_squeeze - ctrl_grasp),
clipped to the control range (f = 1 is the batch's own squeeze).  Prints, per factor, how many
held and how many were gained and lost against the saved verdicts.  The sweep of
``experiments/results/grip_and_cascade.md`` came from this.
"""

from __future__ import annotations

import argparse

import numpy as np

from fsjax import dynamic


def sweep(folder, factors) -> str:
    ds, g = dynamic.load_saved(folder)
    acc = np.flatnonzero(g["accepted"] & np.isfinite(g["displacement"]))
    states = {k: g[k][acc].astype(np.float64) for k in dynamic._STATE_KEYS}
    saved = g["dynamic_stable"][acc].astype(bool)
    lo, hi = ds.ctrl_range[:, 0], ds.ctrl_range[:, 1]
    line = [f"{folder}: {acc.size} accepted, saved held {saved.sum()}"]
    for f in factors:
        squeeze = states["ctrl_grasp"] + f * (states["ctrl_squeeze"] - states["ctrl_grasp"])
        d, r, _ = dynamic._run(ds, dict(states, ctrl_squeeze=np.clip(squeeze, lo, hi)), False)
        held = dynamic._verdict(ds.settings, d, r)
        line.append(f"x{f:g}: held {held.sum()} (gained {(held & ~saved).sum()}, lost {(~held & saved).sum()})")
    return "; ".join(line)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("folders", nargs="+")
    ap.add_argument("--factors", type=float, nargs="+", default=[1.0, 1.5, 2.0, 2.5])
    args = ap.parse_args(argv)
    for folder in args.folders:
        print(sweep(folder, args.factors), flush=True)


if __name__ == "__main__":
    main()
