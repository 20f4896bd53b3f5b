"""The paper's Fig. 6 (and Fig. 9) on its objects: Stable %, Rounds, Time/Round, tolerance.

    python experiments/evaluate_paper.py --out experiments/results                 # GPU
    python experiments/evaluate_paper.py --quick --out experiments/results         # CPU

For every (object, radius) with enough fingertip units, :func:`fsjax.evaluation.run_pipeline`
synthesises C chains (Alg. 1 with restarts), realises the accepted grasps and gives the three
verdicts; :func:`fsjax.evaluation.fig6_row` makes the row.  The paper ran 100 sequential runs
per object; here the C chains of one batch are the runs.  Rows are written as they finish.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax

import provenance  # noqa: E402  (experiments/provenance.py)

import fsjax
from fsjax import evaluation, search

ROOT = Path(__file__).resolve().parents[1]
CASES = [("bunny", "r1"), ("bunny", "r2"), ("cup", "r1"), ("plane", "r1"), ("cup", "r2"),
         ("waschmittel", "r1"), ("milk_box", "r1"), ("spoon", "r1")]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=ROOT / "experiments" / "results")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--chains", type=int, default=None)
    ap.add_argument("--cases", type=int, default=None, help="only the first N cases")
    args = ap.parse_args(argv)
    fsjax.enable_compilation_cache()
    device = jax.devices()[0]
    chains = args.chains or (32 if args.quick else 1024)
    settings = search.SearchSettings(max_iter=30 if args.quick else 100)
    commit = provenance.commit()
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / f"fig6_{device.platform}{'_quick' if args.quick else ''}.json"
    result = dict(experiment="fig6", date=time.strftime("%Y-%m-%d"), commit=commit, platform=device.platform,
                  device=str(getattr(device, "device_kind", device)), chains=chains, max_iter=settings.max_iter,
                  rows=[])
    for obj, radius in CASES[: args.cases or (2 if args.quick else len(CASES))]:
        t0 = time.perf_counter()
        try:
            problem = search.prepare(obj, radius=radius)
            if len(problem.space) < 20:
                raise ValueError(f"only {len(problem.space)} fingertip units")
            res = evaluation.run_pipeline(problem, jax.random.PRNGKey(0), chains, settings=settings, max_rounds=5)
            row = evaluation.fig6_row(res)
        except ValueError as error:
            row = dict(object=obj, radius=radius, skipped=str(error))
        row["wall_s"] = time.perf_counter() - t0
        result["rows"].append(row)
        path.write_text(json.dumps(result, indent=2, default=float))
        print(json.dumps({k: v for k, v in row.items() if k != "times"}, default=float), flush=True)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
