"""Why a row has no reachable hypothesis: the hand's pinch span against the object's.

    python experiments/reach_gap.py --cases cup:r1,bunny:r2,bunny:r1 --mu 0.5 1.0

For each (object, radius, μ): the distribution of the pairwise fingertip distances over the
manifold's samples (what the Barrett can pinch with its pads opposed within the friction
reserve), the same over the hypotheses one round of Alg. 1 finds, and their residuals R
(Eq. 5) against the final check's threshold.  Writes ``reach_gap.json`` and ``reach_gap.md``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax
import numpy as np

import provenance  # experiments/provenance.py

import fsjax
from fsjax import search

ROOT = Path(__file__).resolve().parents[1]
PAIRS = ((0, 1), (0, 2), (1, 2))


def spans(pos: np.ndarray) -> dict:
    """Percentiles (5, 50, 95) and min/max in mm of the three pairwise distances of (n, 3, 3)."""
    out = {}
    for a, b in PAIRS:
        d = 1e3 * np.linalg.norm(pos[:, a] - pos[:, b], axis=-1)
        out[f"d{a}{b}"] = [float(np.min(d)), *map(float, np.percentile(d, [5, 50, 95])), float(np.max(d))]
    return out


def row(obj: str, radius: str, mu: float, chains: int) -> dict:
    problem = search.prepare(obj, radius=radius, mu=mu)
    params = search.Params.default()
    batch = search.synthesize(problem, jax.random.PRNGKey(0), chains, params, max_rounds=1)
    pos = np.asarray(problem.manifold.positions, np.float64)
    res = np.asarray(batch.residual, np.float64)
    ext = np.ptp(problem.cloud.points, axis=0)
    return dict(object=obj, radius=radius, mu=mu, chains=chains, units=len(problem.space),
                extent_mm=[float(1e3 * e) for e in ext], manifold_samples=int(pos.shape[0]),
                manifold_spans_mm=spans(pos), hypothesis_spans_mm=spans(np.asarray(batch.positions, np.float64)),
                residual_mm=[float(1e3 * x) for x in np.nanpercentile(res, [0, 5, 50, 95])],
                threshold_mm=float(1e3 * float(params.residual_threshold)))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cases", default="cup:r1,bunny:r2,bunny:r1")
    ap.add_argument("--mu", type=float, nargs="+", default=[0.5, 1.0])
    ap.add_argument("--chains", type=int, default=256)
    ap.add_argument("--out", type=Path, default=ROOT / "experiments" / "results")
    args = ap.parse_args(argv)
    fsjax.enable_compilation_cache()
    rows = [row(o, r, mu, args.chains) for mu in args.mu for o, r in (c.split(":") for c in args.cases.split(","))]
    result = dict(experiment="reach_gap", date=time.strftime("%Y-%m-%d"), commit=provenance.commit(),
                  device=str(jax.devices()[0]), rows=rows)
    provenance.write_json(args.out, "reach_gap.json", result)
    lines = ["# Pinch span of the manifold against the hypotheses", "",
             f"`experiments/reach_gap.py`, commit {result['commit']}, {result['date']}, {result['device']}; "
             f"{args.chains} chains, one round of Alg. 1. Distances in mm: min / p5 / median / p95 / max.", "",
             "| object | r | μ | extent (mm) | manifold d01 · d02 · d12 | hypotheses d01 · d02 · d12 | R min / p5 / median / p95 (threshold) |",
             "|---|---|---|---|---|---|---|"]
    fmt = lambda v: "/".join(f"{x:.0f}" for x in v)
    for r in rows:
        m, h = r["manifold_spans_mm"], r["hypothesis_spans_mm"]
        lines.append(f"| {r['object']} | {r['radius']} | {r['mu']} | {' × '.join(f'{e:.0f}' for e in r['extent_mm'])} | "
                     f"{' · '.join(fmt(m[k]) for k in ('d01', 'd02', 'd12'))} | {' · '.join(fmt(h[k]) for k in ('d01', 'd02', 'd12'))} | "
                     f"{fmt(r['residual_mm'])} ({r['threshold_mm']:.0f}) |")
    (args.out / "reach_gap.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
