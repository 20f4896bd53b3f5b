"""MJX's dynamic test against plain MuJoCo on a saved batch: float32 matmul precisions, and
how many collision pairs MJX keeps.

    python experiments/mjx_precision.py out/demo/grasps --out experiments/results
    python experiments/mjx_precision.py DIR/grasps --rows 16 --precisions default --pairs 48:24 128:24

On a GPU, JAX's default float32 matmul precision may use reduced-precision (TF32) passes;
MJX's Newton solve is matmuls and Cholesky factors.  This replays every simulated grasp of
the batch in MJX at the default precision and at "highest", and in plain MuJoCo (float64,
the saved scene), and compares verdicts, displacements and rotations.  ``--pairs G:C`` also
replays in MJX at the default precision with the scene's ``max_geom_pairs`` = G and
``max_contact_points`` = C (plain MuJoCo ignores both: it collides every pair), each timed
again once compiled.  With ``JAX_ENABLE_X64=1`` MJX runs in float64.  Writes
``mjx_precision_<device>.json``.
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import tempfile
import time
from pathlib import Path

import jax
import numpy as np

import provenance  # experiments/provenance.py

from fsjax import dynamic as D


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("folder", type=Path)
    ap.add_argument("--out", type=Path, default=Path("experiments/results"))
    ap.add_argument("--processes", type=int, default=8)
    ap.add_argument("--rows", type=int, default=None, help="only the first N simulated grasps")
    ap.add_argument("--precisions", nargs="+", default=["default", "highest"])
    ap.add_argument("--pairs", nargs="*", default=[], metavar="G:C",
                    help="MJX's max_geom_pairs:max_contact_points variants of the saved scene")
    args = ap.parse_args(argv)
    folder = args.folder
    ds, g = D.load_saved(folder)
    rows = np.flatnonzero(np.isfinite(g["displacement"]))[:args.rows]
    states = {k: g[k][rows] for k in D._STATE_KEYS}
    result = dict(experiment="mjx_precision", date=time.strftime("%Y-%m-%d"), commit=provenance.commit(),
                  device=str(jax.devices()[0].device_kind), grasps=int(rows.size), folder=str(folder))
    t = time.perf_counter()
    mj_disp, mj_rot, mj_stable = D.replay(folder, rows=rows, processes=args.processes)
    result["mujoco_s"] = time.perf_counter() - t
    verdicts = {"mujoco": mj_stable[rows]}
    for precision in args.precisions:
        t = time.perf_counter()
        with jax.default_matmul_precision(precision):
            d_, r_, s_ = D._run(ds, states, True)
        result[f"mjx_{precision}_s"] = time.perf_counter() - t
        v = D._verdict(ds.settings, d_, r_)
        verdicts[precision] = v
        dd, rr = d_.max(axis=1), r_.max(axis=1)
        result[precision] = dict(
            stable_pct=100.0 * float(v.mean()), agree_pct=100.0 * float(np.mean(v == mj_stable[rows])),
            disp_abs_diff_mm_median=1e3 * float(np.median(np.abs(dd - mj_disp[rows]))),
            rot_abs_diff_deg_median=float(np.rad2deg(np.median(np.abs(rr - mj_rot[rows])))),
            disagreeing=[dict(row=int(rows[i]), mjx_mm=1e3 * float(dd[i]), mujoco_mm=1e3 * float(mj_disp[rows][i]),
                              mjx_deg=float(np.rad2deg(rr[i])), mujoco_deg=float(np.rad2deg(mj_rot[rows][i])))
                         for i in np.flatnonzero(v != mj_stable[rows])])
    for pairs in args.pairs:
        geom_pairs, contacts = (int(x) for x in pairs.split(":"))
        with tempfile.TemporaryDirectory() as tmp:
            copy = Path(tmp) / "grasps"
            shutil.copytree(folder, copy)
            xml = (copy / "scene.xml").read_text()
            for name, value in (("max_geom_pairs", geom_pairs), ("max_contact_points", contacts)):
                xml, n = re.subn(rf'(<numeric name="{name}" size="1" data=")[-0-9.]+(")', rf"\g<1>{value}\g<2>", xml)
                if n != 1:
                    raise SystemExit(f"{folder}/scene.xml has no numeric {name}")
            (copy / "scene.xml").write_text(xml)
            ds_p, _ = D.load_saved(copy)
        kernel = D.make_dynamic_kernel(ds_p)
        t = time.perf_counter()
        d_, r_, _ = D._run(ds_p, states, True, kernel)
        first = time.perf_counter() - t
        t = time.perf_counter()
        D._run(ds_p, states, True, kernel)
        v = D._verdict(ds.settings, d_, r_)
        dd, rr = d_.max(axis=1), r_.max(axis=1)
        result[f"pairs_{pairs}"] = dict(
            max_geom_pairs=geom_pairs, max_contact_points=contacts, first_call_s=first,
            warm_s=time.perf_counter() - t, stable_pct=100.0 * float(v.mean()),
            agree_pct=100.0 * float(np.mean(v == mj_stable[rows])),
            disp_abs_diff_mm_median=1e3 * float(np.median(np.abs(dd - mj_disp[rows]))),
            disagreeing=[dict(row=int(rows[i]), mjx_mm=1e3 * float(dd[i]), mujoco_mm=1e3 * float(mj_disp[rows][i]))
                         for i in np.flatnonzero(v != mj_stable[rows])])
    result["mujoco_stable_pct"] = 100.0 * float(verdicts["mujoco"].mean())
    provenance.write_json(args.out, f"mjx_precision_{result['device'].replace(' ', '_').lower()}.json", result)
    print(json.dumps({k: (v if not isinstance(v, dict) else {kk: vv for kk, vv in v.items() if kk != "disagreeing"})
                      for k, v in result.items()}, indent=1))


if __name__ == "__main__":
    main()
