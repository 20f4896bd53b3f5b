"""End to end: grasps that hold per second, asked for as grasps (``fsjax.synthesize``).

    python experiments/bench_e2e.py --out experiments/results                     # bunny r1, r2
    python experiments/bench_e2e.py --cases bunny:r1 --grasps 100 --out /tmp/e2e  # a CPU size

Per (object, radius): the problem is prepared (fingertip space, hierarchy, manifold and memo
tables from the disk cache), one warm-up call compiles every shape (a block of the same size,
so the timed calls compile nothing), then two timed calls: ``num_grasps`` accepted grasps (the
paper's verdict: realised touching only at the pads, force closed, bearing the load) and
``num_grasps`` that also pass the dynamic test.  Each record carries ``device``, ``commit``,
``date``, ``stable_grasps_per_s``, ``dynamic_grasps_per_s``, the funnel and the time of every
stage; the records are appended to ``e2e_<platform>.json`` as they finish.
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
from fsjax import evaluation

ROOT = Path(__file__).resolve().parents[1]


def run_case(obj: str, radius: str, n: int, block: int | None, mu: float, max_iter: int) -> dict:
    t0 = time.perf_counter()
    problem = fsjax.prepare(obj, radius=radius, mu=mu)
    prepare_s = time.perf_counter() - t0
    settings = fsjax.SearchSettings(max_iter=max_iter)
    rec = dict(object=obj, radius=radius, mu=mu, units=len(problem.space), requested=n, max_iter=max_iter,
               prepare_s=prepare_s)
    block = block or evaluation.default_block(n)
    t0 = time.perf_counter()
    fsjax.synthesize(problem, jax.random.PRNGKey(99), 1, block=block, settings=settings, max_chains=1, dynamic=True)
    rec.update(warmup_s=time.perf_counter() - t0, block=block)
    for label, dyn in (("stable", False), ("dynamic", True)):
        res = fsjax.synthesize(problem, jax.random.PRNGKey(0), n, block=block, settings=settings, dynamic=dyn)
        st = res.batch.stats
        rec[f"{label}_grasps_per_s"] = st["grasps_per_s"]
        rec[label] = {k: st[k] for k in ("found", "blocks", "chains_run", "seconds", "message")}
        rec[label]["funnel"] = st["funnel"]
        rec[label]["times"] = {k: round(v, 3) for k, v in res.times.items()}
        print(f"{obj} {radius} {label}: {st['found']}/{n} in {st['seconds']:.1f} s "
              f"({st['grasps_per_s']:.2f}/s, {st['chains_run']} chains) {res.times}", flush=True)
    return rec


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=ROOT / "experiments" / "results")
    ap.add_argument("--cases", default="bunny:r1,bunny:r2", help="object:radius,...")
    ap.add_argument("--grasps", type=int, default=1000)
    ap.add_argument("--block", type=int, default=None, help="chains per block (default: fsjax.synthesize's)")
    ap.add_argument("--mu", type=float, default=0.5)
    ap.add_argument("--iters", type=int, default=100, help="maxIter of Alg. 1")
    args = ap.parse_args(argv)
    fsjax.enable_compilation_cache()
    device = jax.devices()[0]
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / f"e2e_{device.platform}.json"
    result = json.loads(path.read_text()) if path.exists() else dict(records=[])
    for case in args.cases.split(","):
        obj, radius = case.split(":")
        rec = run_case(obj, radius, args.grasps, args.block, args.mu, args.iters)
        rec.update(device=str(getattr(device, "device_kind", device)), platform=device.platform,
                   commit=provenance.commit(), date=time.strftime("%Y-%m-%d"))
        result["records"].append(rec)
        path.write_text(json.dumps(result, indent=1, default=float))
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
