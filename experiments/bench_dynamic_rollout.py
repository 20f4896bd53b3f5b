"""The plain-MuJoCo dynamic test: the per-step ``mj_step`` loop it replaced against
``mujoco.rollout`` on 1 and 2 threads, on the same bunny grasps, in one process: ``--grasps``
realised ones and the same again loosened.

The baseline below is the loop as it was in the library: every direction reset and squeezed
again, stopping a hold early once the object is 10 x the displacement limit away.  Prints
seconds per grasp and the verdict agreement as JSON.

Usage: python experiments/bench_dynamic_rollout.py [--grasps 20] [--loosen 0.1]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax
import numpy as np

import dynamic_reference  # the tests' per-step loop

import fsjax
from fsjax import dynamic as D


def baseline_mujoco(ds, *states):
    """The replaced implementation: one grasp, one direction, one ``mj_step`` at a time."""
    return dynamic_reference.reference_mujoco(ds, *states, early_stop=True)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--grasps", type=int, default=20)
    ap.add_argument("--loosen", type=float, default=0.1)
    args = ap.parse_args()
    res = fsjax.synthesize(fsjax.prepare("bunny"), jax.random.PRNGKey(0), args.grasps)
    ds = D.DynamicScene.build(res.realiser)
    r = res.batch.realised
    # the grasps as realised (they hold), then the same with every flexion opened by
    # --loosen rad, so that some drop the object
    hand_qpos = np.concatenate([r["hand_qpos"], r["hand_qpos"] - args.loosen * ds.flexion_joint])
    states = ds.targets(hand_qpos)
    states.update(hand_pos=np.tile(r["hand_pos"], (2, 1)), hand_quat=np.tile(r["hand_quat"], (2, 1)))
    states = [np.asarray(states[k], np.float64) for k in D._STATE_KEYS]
    C = len(states[0])
    runs = {"mj_step loop": lambda: baseline_mujoco(ds, *states)}
    for n in (1, 2):
        runs[f"rollout, {n} thread{'s' * (n > 1)}"] = lambda n=n: D.dynamic_test_mujoco(ds, *states, threads=n)
    out, seconds = {}, {}
    for name, f in runs.items():
        t = time.perf_counter()
        out[name] = f()
        seconds[name] = (time.perf_counter() - t) / C
    ref = out["mj_step loop"]
    held = D._verdict(ds.settings, *ref[:2])
    report = dict(grasps=C, held=int(held.sum()), held_as_realised=int(held[:C // 2].sum()),
                  held_loosened=int(held[C // 2:].sum()), seconds_per_grasp=seconds, agreement={})
    for name, (disp, rot, settle) in out.items():
        lost = ref[0] >= 10 * ds.settings.max_displacement  # the baseline stopped these holds early
        report["agreement"][name] = dict(
            verdicts_equal=int((D._verdict(ds.settings, disp, rot) == held).sum()),
            max_abs_disp_diff_not_stopped=float(np.abs(disp - ref[0])[~lost].max(initial=0.0)),
            max_abs_rot_diff_not_stopped=float(np.abs(rot - ref[1])[~lost].max(initial=0.0)),
            max_abs_settle_diff=float(np.abs(settle - ref[2]).max()),
            stopped_early_directions=int(lost.sum()))
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
