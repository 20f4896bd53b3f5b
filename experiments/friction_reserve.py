"""The manifold's friction reserve against what holds: bunny r1, the whole pipeline per reserve.

    python experiments/friction_reserve.py --reserves 0.5 1.0 --chains 64 --rounds 3

A manifold sample is kept if its pads' contacts are force closed at ``friction_reserve x μ``
(`ReachabilitySettings`).  A smaller reserve keeps fewer poses (narrower spans, fewer
reachable hypotheses) whose grasps need less friction.  Writes ``friction_reserve.json``.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import jax
import numpy as np

import provenance  # experiments/provenance.py

import fsjax
from fsjax import evaluation, search
from fsjax.reachability import ReachabilitySettings

ROOT = Path(__file__).resolve().parents[1]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--object", default="bunny")
    ap.add_argument("--radius", default="r1")
    ap.add_argument("--mu", type=float, default=search.DEFAULT_MU)
    ap.add_argument("--reserves", type=float, nargs="+", default=[0.5, 1.0])
    ap.add_argument("--chains", type=int, default=64)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--out", type=Path, default=ROOT / "experiments" / "results")
    args = ap.parse_args(argv)
    fsjax.enable_compilation_cache()
    rows = []
    for reserve in args.reserves:
        t0 = time.perf_counter()
        ms = dataclasses.replace(ReachabilitySettings(), friction_reserve=reserve)
        problem = search.prepare(args.object, radius=args.radius, mu=args.mu, manifold_settings=ms)
        res = evaluation.run_pipeline(problem, jax.random.PRNGKey(0), args.chains, max_rounds=args.rounds)
        b = res.batch
        acc = np.asarray(b.accepted)
        held = np.asarray(b.realised["dynamic_stable"]) if "dynamic_stable" in (b.realised or {}) else np.zeros_like(acc)
        row = dict(friction_reserve=reserve, accepted=int(acc.sum()), dynamic=int((held & acc).sum()),
                   dynamic_pct=100.0 * float((held & acc).sum()) / max(1, int(acc.sum())),
                   rounds=float(np.mean(np.asarray(b.rounds)[acc])) if acc.any() else float("nan"),
                   funnel={k: int(v) for k, v in res.funnel.items()}, wall_s=time.perf_counter() - t0)
        print(row, flush=True)
        rows.append(row)
    result = dict(experiment="friction_reserve", date=time.strftime("%Y-%m-%d"), commit=provenance.commit(),
                  device=str(jax.devices()[0]), object=args.object, radius=args.radius, mu=args.mu,
                  chains=args.chains, max_rounds=args.rounds, rows=rows)
    provenance.write_json(args.out, "friction_reserve.json", result)


if __name__ == "__main__":
    main()
