"""Which accepted grasps drop in the dynamic test: the friction their realised contacts need.

    python experiments/friction_demand.py --object waschmittel --radius r1 --chains 128

One pipeline run (Fig. 6's path: realisation with the contact optimisation, the dynamic test
of every accepted grasp), then for each accepted grasp the least friction coefficient μ* at
which its realised contacts are still force closed (the batched Q on a grid of μ, exact for
K = 3), its force resistance, and whether it held.  Printed and written to
``friction_demand_<object>_<radius>.json``: the held share per band of μ*/μ, and what a
verdict "force closed at f μ" would have kept and dropped for several f.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import jax
import numpy as np

import provenance  # experiments/provenance.py

import fsjax
from fsjax import evaluation, quality, search

ROOT = Path(__file__).resolve().parents[1]
GRID = np.round(np.arange(0.02, 1.001, 0.02), 4)  # μ*/μ resolution of 2 %


def least_mu(positions, normals, *, center, radius, mu) -> np.ndarray:
    """(n,) least μ on ``GRID`` x ``mu`` at which the contacts (n, K, 3) are force closed."""
    need = np.full(len(positions), np.inf)
    for f in GRID[::-1]:  # from the top: the last grid value still force closed
        q = np.asarray(quality.l1_quality(positions, normals, center=center, mu=float(f * mu), radius=radius))
        need = np.where(quality.force_closed(q), f * mu, need)
    return need


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--object", default="waschmittel")
    ap.add_argument("--radius", default="r1")
    ap.add_argument("--chains", type=int, default=128)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=ROOT / "experiments" / "results")
    args = ap.parse_args(argv)
    fsjax.enable_compilation_cache()
    problem = fsjax.prepare(args.object, radius=args.radius)
    res = evaluation.run_pipeline(problem, jax.random.PRNGKey(args.seed), args.chains, max_rounds=args.rounds,
                                  settings=search.SearchSettings())
    b, r = res.batch, res.batch.realised
    acc = np.flatnonzero(b.accepted)
    held = np.asarray(r["dynamic_stable"], bool)[acc]
    cloud = problem.cloud
    mu = float(problem.mu)
    need = least_mu(np.asarray(r["contacts"])[acc], np.asarray(r["contact_normals"])[acc],
                    center=np.asarray(cloud.centroid), radius=float(cloud.radius), mu=mu) / mu
    resistance = np.asarray(r["force_resistance"])[acc]
    bands = [(0.0, 0.5), (0.5, 0.7), (0.7, 0.8), (0.8, 0.9), (0.9, 1.01)]
    rows = []
    print(f"{args.object} {args.radius}: {acc.size} accepted, {int(held.sum())} held ({100 * held.mean():.1f} %)")
    for lo, hi in bands:
        m = (need >= lo) & (need < hi)
        rows.append(dict(band=[lo, hi], grasps=int(m.sum()), held=int(held[m].sum())))
        print(f"  μ*/μ in [{lo:.1f}, {hi:.2f}): {int(m.sum()):>4} grasps, {int(held[m].sum()):>4} held")
    cuts = []
    for f in (0.6, 0.7, 0.8, 0.9):
        keep = need <= f
        cuts.append(dict(f=f, kept=int(keep.sum()), kept_held=int(held[keep].sum()),
                         dropped_held=int(held[~keep].sum()), dropped_dropped=int((~held[~keep]).sum())))
        print(f"  force closed at {f:.1f} μ: keeps {int(keep.sum())} ({int(held[keep].sum())} hold, "
              f"{100 * held[keep].mean():.1f} %); loses {int(held[~keep].sum())} that hold, "
              f"{int((~held[~keep]).sum())} that drop")
    provenance.write_json(args.out, f"friction_demand_{args.object}_{args.radius}.json", dict(
        experiment="friction_demand", commit=provenance.commit(), device=jax.devices()[0].platform,
        object=args.object, radius=args.radius, mu=mu, chains=args.chains, rounds=args.rounds, seed=args.seed,
        accepted=int(acc.size), held=int(held.sum()), bands=rows, cuts=cuts,
        need=need.tolist(), resistance=resistance.tolist(), dynamic_stable=held.tolist(),
        funnel=b.stats["funnel"]))


if __name__ == "__main__":
    main()
