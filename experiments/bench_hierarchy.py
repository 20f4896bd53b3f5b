"""Benchmark of the first stage: mesh -> point cloud -> fingertip space (Eq. 2) -> packed
hierarchy (Eqs. 3-4), and the unit counts of the six paper objects (Fig. 6).

    .venv/bin/python experiments/bench_hierarchy.py --out experiments/results [--quick]
    .venv/bin/python experiments/bench_hierarchy.py --out experiments/results --counts-only

Writes ``hierarchy_bench_<platform>.json`` (timings, not with ``--counts-only``) and, unless
``--quick``, ``units_counts.json`` (counts beside the paper's; ``units_counts.md`` is written by
hand from it) to ``--out``.
The stage is host-side numpy/scipy; the only device work is the transfer of the packed arrays
(``to_jax``), timed with ``block_until_ready``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import shutil
import sys
import tempfile
import time
from datetime import datetime, timezone
from pathlib import Path

import jax
import numpy as np

import provenance  # noqa: E402  (experiments/provenance.py)
from timing import timed  # experiments/timing.py
from tqdm import tqdm

from fsjax.fingertip import FINGERTIP_RADII, FingertipSettings, fingertip_space
from fsjax.hierarchy import build_hierarchy, hierarchy_from_units
from fsjax._cache import cache_dir
from fsjax.pointcloud import OBJECT_SCALES, OBJECTS, PointCloud, estimate_normals, load_object, object_path

MIN_UNITS = 20  # rows with fewer units at a radius are flagged in the table

PAPER_COUNTS = {  # Fig. 6 of the paper: units at r1 / r2
    "bunny": (3276, 293), "plane": (579, 96), "waschmittel": (4236, 644),
    "cup": (3068, 730), "spoon": (91, 49), "milk_box": (3936, 842),
}


def bunny_pipeline(num_points, radius, source="bunny"):
    stages = {}
    t = time.perf_counter()
    cloud = load_object(source, num_points=num_points)
    stages["load_object"] = time.perf_counter() - t
    t = time.perf_counter()
    space = fingertip_space(cloud, radius)
    stages["fingertip_space"] = time.perf_counter() - t
    t = time.perf_counter()
    hierarchy = build_hierarchy(space)
    packed = hierarchy.packed()
    stages["hierarchy+packed"] = time.perf_counter() - t
    return stages, space, hierarchy, packed


def raw_cloud_pipeline(points, radius):
    stages = {}
    t = time.perf_counter()
    cloud = PointCloud(points, estimate_normals(points))
    stages["estimate_normals"] = time.perf_counter() - t
    t = time.perf_counter()
    space = fingertip_space(cloud, radius)
    stages["fingertip_space"] = time.perf_counter() - t
    t = time.perf_counter()
    hierarchy = build_hierarchy(space)
    hierarchy.packed()
    stages["hierarchy+packed"] = time.perf_counter() - t
    return stages, space, hierarchy


def unit_counts():
    rows = []
    for name in tqdm(OBJECTS, desc="unit counts", unit="object"):
        cloud = load_object(name)
        row = {"object": name, "extent_mm": float(np.ptp(cloud.points, axis=0).max() * 1e3),
               "extents_mm": (np.ptp(cloud.points, axis=0) * 1e3).round(1).tolist(),
               "scale": list(OBJECT_SCALES[name])}
        for key, radius in FINGERTIP_RADII.items():
            try:
                space = fingertip_space(cloud, radius)
                row[key] = {"units": len(space), "candidates": len(space.cloud)}
            except ValueError as error:
                row[key] = {"units": 0, "candidates": None, "error": str(error)}
        rows.append(row)
    return rows


def git_commit():
    return provenance.commit()


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="experiments/results", help="folder for the results")
    parser.add_argument("--quick", action="store_true", help="small sizes, no count table")
    parser.add_argument("--counts-only", action="store_true", help="the count table, no timings")
    parser.add_argument("--seed", type=int, default=0,
                        help="seed of the clustering's synthetic units; the raw cloud's sampling: seed + 1")
    args = parser.parse_args(argv)
    if args.quick and args.counts_only:
        parser.error("--quick and --counts-only exclude each other")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    repeats = 1 if args.quick else 3
    device = jax.devices()[0]
    meta = {
        "platform": device.platform, "device": device.device_kind,
        "host": platform.processor() or platform.machine(), "cpu_count": _cpu_count(),
        "python": sys.version.split()[0], "jax": jax.__version__, "commit": git_commit(),
        "date": datetime.now(timezone.utc).isoformat(timespec="seconds"), "quick": args.quick,
        "load_average_1min_at_start": os.getloadavg()[0], "seed": args.seed,
    }
    if not args.counts_only:
        run_timings(args, out, meta, repeats)
    if not args.quick:
        write_counts(out, meta)


def run_timings(args, out, meta, repeats):
    device = jax.devices()[0]
    results = {"meta": meta, "cases": []}

    # 1. bunny, mesh to packed hierarchy, at r1 and r2
    num_points = 20_000 if args.quick else 100_000
    for key in ("r1", "r2"):
        with tempfile.TemporaryDirectory() as folder:  # first call: a copy no cache has seen
            copy = Path(folder) / f"bunny-cold-{os.getpid()}-{key}.ply"
            shutil.copyfile(object_path("bunny"), copy)
            cold, (cold_stages, *_) = timed(
                lambda: bunny_pipeline(num_points, FINGERTIP_RADII[key], copy), 1, warmup=False)
            for entry in cache_dir("meshes").glob(f"{copy.stem}-*.npz"):
                entry.unlink()
        bunny_pipeline(num_points, FINGERTIP_RADII[key])  # fills the user cache
        total, (stages, space, hierarchy, packed) = timed(
            lambda: bunny_pipeline(num_points, FINGERTIP_RADII[key]), repeats, warmup=False)
        jax.block_until_ready(packed.to_jax())  # warm-up
        transfer, _ = timed(lambda: jax.block_until_ready(packed.to_jax()), repeats, warmup=False)
        results["cases"].append({
            "case": f"bunny mesh -> packed, {key}", "points": num_points,
            "candidates": len(space.cloud), "units": len(space),
            "level_sizes": list(hierarchy.level_sizes), "seconds": total, "stages": stages,
            "seconds_cold": cold, "stages_cold": cold_stages, "to_jax_seconds": transfer})

    # 2. a raw cloud without normals (normal estimation included)
    raw_points = 20_000 if args.quick else 200_000
    points = load_object("bunny", num_points=raw_points, seed=args.seed + 1).points
    for key in ("r1", "r2"):
        total, (stages, space, hierarchy) = timed(
            lambda: raw_cloud_pipeline(points, FINGERTIP_RADII[key]), 1, warmup=False)
        results["cases"].append({
            "case": f"raw bunny cloud (no normals) -> packed, {key}", "points": raw_points,
            "candidates": len(space.cloud), "units": len(space),
            "level_sizes": list(hierarchy.level_sizes), "seconds": total, "stages": stages})

    # 3. clustering alone at 20,000 units (memory: Ward keeps 4 U^2 bytes)
    num_units = 2_000 if args.quick else 20_000
    rng = np.random.default_rng(args.seed)
    normals = rng.normal(size=(num_units, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    positions = 0.1 * normals + rng.normal(scale=0.002, size=(num_units, 3))
    rss_before = _max_rss_gb()
    total, hierarchy = timed(lambda: hierarchy_from_units(positions, normals), 1, warmup=False)
    hierarchy.packed()
    results["cases"].append({
        "case": "hierarchy_from_units (Ward) + packed", "units": num_units,
        "level_sizes": list(hierarchy.level_sizes), "seconds": total,
        "peak_rss_gb": _max_rss_gb(), "peak_rss_before_gb": rss_before})

    name = f"hierarchy_bench_{device.platform}{'_quick' if args.quick else ''}.json"
    (out / name).write_text(json.dumps(results, indent=2) + "\n")
    print(f"{'case':52s} {'points':>8s} {'units':>6s} {'seconds':>8s} {'cold':>6s}")
    for case in results["cases"]:
        cold = f"{case['seconds_cold']:6.2f}" if "seconds_cold" in case else ""
        print(f"{case['case']:52s} {case.get('points', ''):>8} {case['units']:>6} "
              f"{case['seconds']:8.2f} {cold:>6s}")
    print(f"wrote {out / name} ({meta['platform']}, {meta['device']}, commit {meta['commit']})")


def write_counts(out, meta):
    rows = unit_counts()
    (out / "units_counts.json").write_text(
        json.dumps({"meta": meta, "lam": FingertipSettings().lam, "min_units": MIN_UNITS,
                    "rows": rows}, indent=2) + "\n")
    print(f"{'object':12s} {'r1 units/cand':>14s} {'paper':>6s} {'r2 units/cand':>14s} "
          f"{'paper':>6s}")
    for row in rows:
        p1, p2 = PAPER_COUNTS[row["object"]]
        low = [key for key in FINGERTIP_RADII if row[key]["units"] < MIN_UNITS]
        print(f"{row['object']:12s} {_cell(row['r1']):>14s} {p1:6d} {_cell(row['r2']):>14s} "
              f"{p2:6d}" + (f"  fewer than {MIN_UNITS} units at {', '.join(low)}" if low else ""))
    print(f"wrote {out / 'units_counts.json'} (the table in units_counts.md is written "
          "by hand from it)")


def _cell(entry):
    return f"{entry['units']}/{entry['candidates']}" if entry["candidates"] else "0"


def _max_rss_gb():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6  # kB on Linux


def _cpu_count():
    import os

    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()


if __name__ == "__main__":
    main()
