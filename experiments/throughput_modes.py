"""Grasps that hold per second, with and without realisation's contact optimisation.

    python experiments/throughput_modes.py [--cases bunny:r1,waschmittel:r2,plane:r1 --grasps 100]

For each case, ``fsjax.synthesize(..., dynamic=True)`` asks for ``--grasps`` grasps that pass
the dynamic test twice: realising with the cascade (``RealisationSettings()``: the contact
optimisation of Sec. IV-D for hypotheses whose plain closures all fail) and without it (such a
chain restarts: ``realisation.THROUGHPUT_SETTINGS``), with 4, 2 or 1 candidates realised per
hypothesis (``--variants`` picks them).  A warm-up call
of the same block size compiles each variant first.  Prints and appends to
``throughput_modes_<platform>.json``: grasps found, seconds, grasps per second, the accepted and
held counts of the funnel, the rounds run and the time of every stage.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import jax

import provenance  # experiments/provenance.py

import fsjax
from fsjax import evaluation, realisation

ROOT = Path(__file__).resolve().parents[1]
_NO_OPT = realisation.THROUGHPUT_SETTINGS
VARIANTS = {"cascade": realisation.RealisationSettings(), "no optimisation": _NO_OPT,
            "no optimisation 2 candidates": dataclasses.replace(_NO_OPT, realised=2),
            "no optimisation 1 candidate": dataclasses.replace(_NO_OPT, realised=1)}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=ROOT / "experiments" / "results")
    ap.add_argument("--cases", default="bunny:r1,waschmittel:r2,plane:r1")
    ap.add_argument("--grasps", type=int, default=100)
    ap.add_argument("--variants", default="cascade,no optimisation", help=f"comma-separated, of {list(VARIANTS)}")
    args = ap.parse_args(argv)
    fsjax.enable_compilation_cache()
    device = jax.devices()[0]
    path = args.out / f"throughput_modes_{device.platform}.json"
    result = json.loads(path.read_text()) if path.exists() else dict(records=[])
    n = args.grasps
    for case in args.cases.split(","):
        obj, radius = case.split(":")
        problem = fsjax.prepare(obj, radius=radius)
        for name in args.variants.split(","):
            rs = VARIANTS[name]
            fsjax.synthesize(problem, jax.random.PRNGKey(99), 1, block=evaluation.default_block(n), max_chains=1,
                             dynamic=True, realisation_settings=rs)
            res = fsjax.synthesize(problem, jax.random.PRNGKey(0), n, dynamic=True, realisation_settings=rs)
            st, f = res.batch.stats, res.batch.stats["funnel"]
            rec = dict(object=obj, radius=radius, variant=name, found=st["found"], requested=n,
                       seconds=st["seconds"], dynamic_grasps_per_s=st["grasps_per_s"], chains=st["chains_run"],
                       accepted=f.get("accepted"), held=f.get("dynamic"), hypotheses=f.get("hypotheses"),
                       rounds_run=st["rounds_run"], times={k: round(v, 2) for k, v in res.times.items()},
                       device=str(getattr(device, "device_kind", device)), platform=device.platform,
                       commit=provenance.commit(), date=time.strftime("%Y-%m-%d"))
            print(json.dumps(rec), flush=True)
            result["records"].append(rec)
            path.write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
