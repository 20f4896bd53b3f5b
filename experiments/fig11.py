"""The paper's Fig. 11: grasps synthesised on noisy scans, executed on the true objects (Sec. V-D).

    python experiments/fig11.py --out experiments/results            # 1,024 chains, 10 rounds
    python experiments/fig11.py --quick --out /tmp/fig11             # 64 chains, 2 rounds (CPU)

Per object (bunny, plane, Waschmittel, at r2 as in the paper) a virtual depth sensor
(:func:`fsjax.pointcloud.virtual_scan`) looks at the mesh from the six axis directions and adds
Gaussian noise of ``noise`` (m) along each viewing ray; normals are estimated from the noisy
points.  The whole planner runs on that cloud alone: fingertip space, hierarchy, Alg. 1 with
restarts and realisation in the final check against a sphere model fitted to the scan (smoothed
first by ``pointcloud.denoise`` when the scan is noisy).  Its
accepted grasps are then executed on the true object: the planned contacts realised again
(align, open, close, optimise) against the true object's model, the paper's verdict on the
realised contacts (touching only at the pads, force closed: Stable %), whether they also bear
the load, and the dynamic test in the true object's scene.  Rows go to ``fig11.csv`` and
``fig11.json`` (device, commit, date) as they finish.

:func:`scan_row` is shared with ``fig12.py`` (partial views).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import time
from pathlib import Path

import jax
import numpy as np

import provenance  # experiments/provenance.py

import fsjax
from fsjax import dynamic, evaluation, pointcloud, realisation, search
from fsjax.fingertip import NoUnitsError
from fsjax.grasps import Reason
from fsjax.scene import ObjectSettings

ROOT = Path(__file__).resolve().parents[1]
# Fig. 11 of the paper: object -> (units, Stable %, Rounds, Time/Round s), noisy, r2.
PAPER = {"bunny": (122, 92, 2.12, 7.63), "plane": (111, 83, 4.16, 7.24), "waschmittel": (582, 90, 2.05, 9.75)}
AXES = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], float)
COLUMNS = ("object", "view", "noise_mm", "units", "true_units", "chains", "accepted", "stable_pct",
           "load_bearing_pct", "dynamic_pct", "rounds", "time_per_round_s", "mu", "note")


@dataclasses.dataclass(frozen=True)
class ScanSettings:
    """The experiment's sizes and the sensor (the paper states no noise level)."""

    objects: tuple = ("bunny", "plane", "waschmittel")
    radius: str = "r2"
    # m, standard deviation along the viewing ray; the paper gives none.  At 1 mm the noisy
    # clouds keep 0.68, 1.16 and 0.89 of the noise-free units (bunny, plane, Waschmittel at
    # r2), the paper's Fig. 11 / Fig. 6 ratios being 0.42, 1.16 and 0.90.
    noise: float = 0.001
    # the planner's sphere fit smooths its scan first (ObjectSettings.denoise), when noisy
    denoise: int = 24
    distance: float = 3.0  # camera distance from the object's centre, in bounding radii
    pixels: int = 192
    chains: int = 1024
    max_rounds: int = 10
    max_iter: int = 100
    pad_units: int = 2048  # one hierarchy width for every cloud (one search compile)
    memo_tuples: int = 20 ** 3  # the top level only
    mu: float = search.DEFAULT_MU
    seed: int = 0


QUICK = ScanSettings(chains=64, max_rounds=2, max_iter=20)


def cameras(mesh, directions, distance: float) -> np.ndarray:
    """Camera positions: the mesh's centre plus ``distance`` bounding radii along each direction."""
    centre, radius = pointcloud.bounding_sphere(mesh)
    d = np.atleast_2d(np.asarray(directions, float))
    return centre + distance * radius * d / np.linalg.norm(d, axis=1, keepdims=True)


def scan_row(obj: str, view: str, cloud: pointcloud.PointCloud, s: ScanSettings) -> dict:
    """Plan on ``cloud`` alone, execute the accepted grasps on the true object ``obj``."""
    t0 = time.perf_counter()
    row = dict(object=obj, view=view, noise_mm=1e3 * s.noise, chains=s.chains, mu=s.mu, points=len(cloud), note="")
    kw = dict(radius=s.radius, mu=s.mu, pad_units=s.pad_units, memo_tuples=s.memo_tuples)
    true_problem = search.prepare(obj, **kw)
    row["true_units"] = len(true_problem.space)
    try:
        problem = search.prepare(cloud, **kw)
    except NoUnitsError as error:
        return dict(row, units=0, accepted=0, note=str(error), wall_s=time.perf_counter() - t0)
    row["units"] = len(problem.space)
    planner = realisation.for_problem(problem, object_settings=ObjectSettings(denoise=s.denoise if s.noise > 0 else 0))
    res = evaluation.run_pipeline(problem, jax.random.PRNGKey(s.seed), s.chains,
                                  settings=search.SearchSettings(max_iter=s.max_iter), max_rounds=s.max_rounds,
                                  run_dynamic=False, realiser=planner)
    fig = evaluation.fig6_row(res)
    row.update(accepted=fig["accepted"], rounds=fig["rounds"], time_per_round_s=fig["time_per_round_batch_s"],
               funnel=fig["funnel"], note=res.batch.stats.get("message", ""))
    acc = np.flatnonzero(res.batch.accepted)
    if acc.size:
        rz_true = realisation.for_problem(true_problem)
        executed = realisation.realise_batch(evaluation._take(res.batch, acc), rz_true, problem.manifold)
        r = executed.realised
        row["stable_pct"] = 100.0 * float(np.mean(r["force_closed"]))
        row["load_bearing_pct"] = 100.0 * float(np.mean(r["reason"] == Reason.ACCEPTED))
        ds = dynamic.DynamicScene.build(rz_true)
        held = dynamic.dynamic_test(executed, rz_true, ds, use_mjx=jax.default_backend() != "cpu")
        row["dynamic_pct"] = 100.0 * float(np.mean(held.realised["dynamic_stable"]))
        reasons, counts = np.unique(r["reason"], return_counts=True)
        row["executed_reasons"] = {fsjax.REASONS[Reason(int(c))]: int(n) for c, n in zip(reasons, counts)}
        row["rho_true_mm"] = 1e3 * float(np.nanmedian(r["rho"]))
    row["wall_s"] = time.perf_counter() - t0
    return row


def write(rows: list, result: dict, out: Path, stem: str) -> None:
    (out / f"{stem}.json").write_text(json.dumps(result, indent=1, default=float))
    with open(out / f"{stem}.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=COLUMNS, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: (f"{v:.4g}" if isinstance(v, float) else v) for k, v in r.items() if k in COLUMNS})


def header(s: ScanSettings, experiment: str, paper) -> dict:
    device = jax.devices()[0]
    return dict(experiment=experiment, date=time.strftime("%Y-%m-%d"), commit=provenance.commit(),
                device=str(getattr(device, "device_kind", device)), settings=dataclasses.asdict(s), paper=paper,
                rows=[])


def sized(s: ScanSettings, default: ScanSettings) -> str:
    """The file stem's marks of a chain count and a radius other than the default ones
    (``_chains256``, ``_r1``)."""
    return (("" if s.chains == default.chains else f"_chains{s.chains}")
            + ("" if s.radius == default.radius else f"_{s.radius}"))


def parse(argv, doc: str, full: ScanSettings, quick: ScanSettings, extra=None):
    """The command line shared with fig12.py (``extra(parser)`` adds its own arguments): (args,
    the settings it picks)."""
    ap = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    if extra is not None:
        extra(ap)
    ap.add_argument("--out", type=Path, default=ROOT / "experiments" / "results")
    ap.add_argument("--quick", action="store_true", help="small sizes for the CPU")
    ap.add_argument("--noise", type=float, default=None, help=f"sensor noise, m (default {full.noise:g})")
    ap.add_argument("--objects", default=None, help="comma-separated (default: bunny,plane,waschmittel)")
    ap.add_argument("--seed", type=int, default=None, help=f"seed of the scan's noise and the search (default {full.seed})")
    ap.add_argument("--chains", type=int, default=None, help=f"chains per row (default {full.chains}; the paper ran 100)")
    ap.add_argument("--radius", choices=("r1", "r2"), default=None, help=f"fingertip unit radius (default {full.radius})")
    args = ap.parse_args(argv)
    fsjax.enable_compilation_cache()
    s = quick if args.quick else full
    if args.seed is not None:
        s = dataclasses.replace(s, seed=args.seed)
    if args.noise is not None:
        s = dataclasses.replace(s, noise=args.noise)
    if args.chains is not None:
        if args.chains < 1:
            raise ValueError(f"--chains must be >= 1, got {args.chains}")
        s = dataclasses.replace(s, chains=args.chains)
    if args.objects:
        s = dataclasses.replace(s, objects=tuple(args.objects.split(",")))
    if args.radius is not None:
        s = dataclasses.replace(s, radius=args.radius)
    args.out.mkdir(parents=True, exist_ok=True)
    return args, s


def main(argv=None):
    args, s = parse(argv, __doc__, ScanSettings(), QUICK)
    stem = "fig11" + ("_quick" if args.quick else "") + sized(s, QUICK if args.quick else ScanSettings())
    result = header(s, "fig11", PAPER)
    for obj in s.objects:
        mesh = pointcloud.load_mesh(obj)
        cloud = pointcloud.virtual_scan(mesh, cameras(mesh, AXES, s.distance), noise=s.noise, pixels=s.pixels,
                                        seed=s.seed, name=f"{obj}_scan")
        row = scan_row(obj, "six axes", cloud, s)
        row.update(paper=PAPER[obj])
        result["rows"].append(row)
        write(result["rows"], result, args.out, stem)
        print(json.dumps({k: v for k, v in row.items() if k != "funnel"}, default=float), flush=True)
    print(f"wrote {args.out / stem}.csv and .json")


if __name__ == "__main__":
    main()
