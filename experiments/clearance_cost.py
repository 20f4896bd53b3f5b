"""What θ's penetration term costs per evaluation: θ of N random level-0 triples, vmapped and jitted.

    python experiments/clearance_cost.py --object bunny --radius r2 --triples 4096

The same problem (object, radius, manifold) with the term's object model at several sphere
counts (0: no term), best of ``--repeats`` calls after a warm-up; written to
``clearance_cost_<platform>.json`` with device, commit and date.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import provenance  # experiments/provenance.py

import fsjax
from fsjax import search

ROOT = Path(__file__).resolve().parents[1]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--object", default="bunny")
    ap.add_argument("--radius", default="r2")
    ap.add_argument("--triples", type=int, default=4096)
    ap.add_argument("--spheres", type=int, nargs="+", default=[0, 48, 96, 384])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", type=Path, default=ROOT / "experiments" / "results")
    args = ap.parse_args(argv)
    fsjax.enable_compilation_cache()
    device = jax.devices()[0]
    params = search.Params.default()
    settings = search.SearchSettings(memo=False)
    rows = []
    for spheres in args.spheres:
        problem = search.prepare(args.object, radius=args.radius, obstacle_spheres=spheres)
        data = problem.data
        units = jnp.asarray(np.random.default_rng(0).integers(0, int(data.size[0]), (args.triples, 3)), jnp.int32)
        f = jax.jit(jax.vmap(lambda u: search.objective_units(data, params, 0, u, settings)))
        jax.block_until_ready(f(units))
        times = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(f(units))
            times.append(time.perf_counter() - t0)
        rows.append(dict(spheres=spheres, best_ms=1e3 * min(times), times_ms=[1e3 * t for t in times]))
        print(json.dumps(rows[-1]), flush=True)
    base = next((r["best_ms"] for r in rows if r["spheres"] == 0), None)
    for r in rows:
        r["ratio"] = r["best_ms"] / base if base else None
    out = dict(experiment="clearance_cost", date=time.strftime("%Y-%m-%d"), commit=provenance.commit(),
               device=str(getattr(device, "device_kind", device)), platform=device.platform,
               object=args.object, radius=args.radius, triples=args.triples, rows=rows)
    path = args.out / f"clearance_cost_{device.platform}.json"
    path.write_text(json.dumps(out, indent=1))
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
