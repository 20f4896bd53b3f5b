"""The paper's Fig. 9: positioning-error tolerance of synthesised grasps (Sec. V-C).

    python experiments/fig9.py --out experiments/results            # 100 grasps per object
    python experiments/fig9.py --quick --out /tmp/f9                 # 10 grasps, maxIter 20 (CPU)

Per object (bunny, plane, Waschmittel; the paper's three), ``fsjax.synthesize`` returns
``grasps`` accepted grasps (realised, touching only at the pads, force closed, bearing the
load).  Then, as in the paper, each contact of a planned grasp is moved independently to a
cloud point within one and within two fingertip unit sizes (the unit radius r), and the share
of such nearby grasps that stay force closed (exact Q > 0) is recorded per grasp
(:func:`fsjax.evaluation.positioning_tolerance`).  The figure is the mean share with its
standard deviation over the grasps, per object and error limit.  Beside it, the errors
realisation really made (Fig. 8): the share of grasps whose realised contacts all lie within
1 r and within 2 r of the planned ones, which is what the paper's "the positioning errors
recorded in our experiments were smaller than two fingertip unit size" is about.

Writes ``fig9.csv``, ``fig9.json`` (device, commit, date, settings, per-grasp shares) and
``fig9.png`` (``fig9_quick.*`` with ``--quick``).  The paper gives Fig. 9 only as a bar
plot, without the values in its text.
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
from fsjax import realisation

ROOT = Path(__file__).resolve().parents[1]


@dataclasses.dataclass(frozen=True)
class Fig9Settings:
    objects: tuple = ("bunny", "plane", "waschmittel")
    radius: str = "r1"
    grasps: int = 100  # the paper: 100 grasps per object
    factors: tuple = (1.0, 2.0)  # error limits in fingertip unit sizes
    samples: int = 64  # nearby grasps per grasp and limit
    max_iter: int = 100
    mu: float = 0.5
    seed: int = 0


QUICK = Fig9Settings(grasps=10, max_iter=20)


def run_object(obj: str, s: Fig9Settings) -> dict:
    t0 = time.perf_counter()
    problem = fsjax.prepare(obj, radius=s.radius, mu=s.mu)
    res = fsjax.synthesize(problem, jax.random.PRNGKey(s.seed), s.grasps,
                           settings=fsjax.SearchSettings(max_iter=s.max_iter), progress=True)
    b = res.batch
    st = b.stats
    row = dict(object=obj, radius=s.radius, radius_mm=1e3 * problem.radius, mu=s.mu, requested=s.grasps,
               found=int(st["found"]), chains_run=int(st["chains_run"]), message=st["message"])
    if not st["found"]:
        return dict(row, wall_s=time.perf_counter() - t0)
    cloud = problem.cloud
    tol = evaluation.positioning_tolerance(b.positions, cloud.points, cloud.normals, problem.radius,
                                            center=cloud.centroid, mu=problem.mu, torque_radius=cloud.radius,
                                            factors=s.factors, samples=s.samples, seed=s.seed)
    err = np.linalg.norm(b.realised["contacts"] - b.positions, axis=-1).max(axis=1) / problem.radius  # (C,) in r
    for f, share in tol.items():
        row[f"tolerance_{f:g}r_mean_pct"] = 100.0 * float(np.mean(share))
        row[f"tolerance_{f:g}r_std_pct"] = 100.0 * float(np.std(share))
        row[f"tolerance_{f:g}r_per_grasp"] = share.tolist()
        row[f"realised_within_{f:g}r_pct"] = 100.0 * float(np.mean(err <= f))
    row["realised_error_median_r"] = float(np.median(err))
    row["wall_s"] = time.perf_counter() - t0
    return row


def plot(rows: list[dict], s: Fig9Settings, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [r for r in rows if r.get("found")]
    fig, ax = plt.subplots(figsize=(6, 3.5))
    width = 0.8 / len(s.factors)
    x = np.arange(len(rows))
    for i, f in enumerate(s.factors):
        mean = [r[f"tolerance_{f:g}r_mean_pct"] for r in rows]
        std = [r[f"tolerance_{f:g}r_std_pct"] for r in rows]
        ax.bar(x + (i - (len(s.factors) - 1) / 2) * width, mean, width, yerr=std, capsize=3,
               label=f"error within {f:g} unit size{'s' if f != 1 else ''}")
    ax.set_xticks(x, [f"{r['object']} ({r['found']})" for r in rows])
    ax.set_ylabel("stable nearby grasps (%)")
    ax.set_ylim(0, 105)
    ax.legend(loc="lower right", fontsize=8)
    ax.set_title(f"Positioning-error tolerance (Fig. 9), {s.radius}, μ = {s.mu:g}")
    fig.tight_layout()
    fig.savefig(path, dpi=150)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=ROOT / "experiments" / "results")
    ap.add_argument("--quick", action="store_true", help="small sizes for the CPU")
    ap.add_argument("--grasps", type=int, default=None)
    ap.add_argument("--iters", type=int, default=None, help="maxIter of Alg. 1")
    ap.add_argument("--objects", default=None, help="comma-separated (default: bunny,plane,waschmittel)")
    ap.add_argument("--seed", type=int, default=None, help="seed of the search and of the nearby grasps (default 0)")
    args = ap.parse_args(argv)
    fsjax.enable_compilation_cache()
    s = QUICK if args.quick else Fig9Settings()
    s = dataclasses.replace(s, **{k: v for k, v in dict(grasps=args.grasps, max_iter=args.iters).items() if v})
    if args.seed is not None:
        s = dataclasses.replace(s, seed=args.seed)
    if args.objects:
        s = dataclasses.replace(s, objects=tuple(args.objects.split(",")))
    device = jax.devices()[0]
    args.out.mkdir(parents=True, exist_ok=True)
    stem = "fig9" + ("_quick" if args.quick else "")
    rows = []
    result = dict(experiment="fig9", date=time.strftime("%Y-%m-%d"), commit=provenance.commit(),
                  device=str(getattr(device, "device_kind", device)), settings=dataclasses.asdict(s), rows=rows)
    for obj in s.objects:
        rows.append(run_object(obj, s))
        (args.out / f"{stem}.json").write_text(json.dumps(result, indent=1, default=float))
        print({k: v for k, v in rows[-1].items() if not k.endswith("per_grasp")}, flush=True)
    columns = ["object", "radius", "found", "requested"] + [
        f"{what}_{f:g}r_{stat}" for f in s.factors for what, stat in (("tolerance", "mean_pct"), ("tolerance", "std_pct"))
    ] + [f"realised_within_{f:g}r_pct" for f in s.factors] + ["realised_error_median_r", "mu"]
    with open(args.out / f"{stem}.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=columns, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: (f"{v:.4g}" if isinstance(v, float) else v) for k, v in r.items() if k in columns})
    plot(rows, s, args.out / f"{stem}.png")
    print(f"wrote {args.out / stem}.csv, .json and .png")


if __name__ == "__main__":
    main()
