"""The paper's Fig. 12: grasps synthesised on partial views, executed on the whole objects (Sec. V-E).

    python experiments/fig12.py --out experiments/results            # 1,024 chains, 10 rounds
    python experiments/fig12.py --quick --out /tmp/fig12             # 64 chains, 2 rounds (CPU)

Per object (bunny, plane, Waschmittel at r2) and per view (one virtual camera: along +x, +y, +z
of the object's frame, or with ``--views oblique`` 45 degrees above the horizon in front, at
the side and behind), :func:`fsjax.pointcloud.virtual_scan` keeps only
what that camera sees (no noise unless ``--noise``), so the fingertip space, the hierarchy and
every planned contact lie on the visible part.  The planner runs on that cloud alone, and its
accepted grasps are executed on the whole object as in ``fig11.py`` (:func:`fig11.scan_row`):
Stable % (realised on the true object, touching only at the pads, force closed), the share that
also bears the load, and the dynamic test.  The paper shows examples only (no numbers), so
there is no paper column.  Rows go to ``fig12.csv`` / ``fig12.json`` as they finish.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np

import fig11  # experiments/fig11.py

from fsjax import pointcloud

VIEWS = {
    # cameras along the object's axes
    "axes": {"front": (1.0, 0.0, 0.0), "side": (0.0, 1.0, 0.0), "top": (0.0, 0.0, 1.0)},
    # cameras 45 degrees above the horizon
    "oblique": {"front, above": (1.0, 0.0, 1.0), "side, above": (0.0, 1.0, 1.0), "back, above": (-1.0, -1.0, 1.4)},
}
SETTINGS = dataclasses.replace(fig11.ScanSettings(), noise=0.0)
QUICK = dataclasses.replace(fig11.QUICK, noise=0.0)


def main(argv=None):
    args, s = fig11.parse(argv, __doc__, SETTINGS, QUICK, extra=lambda ap: ap.add_argument(
        "--views", choices=sorted(VIEWS), default="axes", help="the cameras (default: along the axes)"))
    stem = ("fig12" + ("_quick" if args.quick else "") + ("" if args.views == "axes" else f"_{args.views}")
            + fig11.sized(s, QUICK if args.quick else SETTINGS))
    result = fig11.header(s, "fig12", None)
    for obj in s.objects:
        mesh = pointcloud.load_mesh(obj)
        for view, direction in VIEWS[args.views].items():
            cam = fig11.cameras(mesh, np.asarray([direction]), s.distance)
            cloud = pointcloud.virtual_scan(mesh, cam, noise=s.noise, pixels=s.pixels, seed=s.seed,
                                            name=f"{obj}_{view.replace(', ', '_')}")
            row = fig11.scan_row(obj, view, cloud, s)
            result["rows"].append(row)
            fig11.write(result["rows"], result, args.out, stem)
            print(json.dumps({k: v for k, v in row.items() if k != "funnel"}, default=float), flush=True)
    print(f"wrote {args.out / stem}.csv and .json")


if __name__ == "__main__":
    main()
