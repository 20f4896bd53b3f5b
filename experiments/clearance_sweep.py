"""θ's penetration weight β against the final check: one round of Alg. 1 per β, same keys.

    python experiments/clearance_sweep.py --cases plane:r1,waschmittel:r2 --betas 0 2 5 10 --chains 256

For each (object, radius) and β, C chains of Alg. 1 (the keys of ``fsjax.synthesize``'s first
round), the final check's rules (a) force closure and (b) residual, and restart rule (c)'s
collision check on every candidate realisation would try (``RealisationSettings.neighbours``
nearest samples per finger assignment): how many hypotheses pass (a), (a)-(b), and (a)-(c),
with the median planned Q and the search's own P of the final solutions.  This is the part of
the funnel β acts on; realisation, force closure of the realised contacts and the load come
after (``fig6.py --beta``).  One search compile serves every β (β is a dynamic parameter).
Rows go to ``clearance_sweep_<platform>.json`` with device, commit and date.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import provenance  # experiments/provenance.py

import fsjax
from fsjax import realisation as R
from fsjax import search
from fsjax.grasps import Reason

ROOT = Path(__file__).resolve().parents[1]


def one_round(problem, rz, check, beta: float, chains: int, seed: int) -> dict:
    params = search.Params.default(beta=beta)
    t0 = time.perf_counter()
    batch = search.synthesize(problem, jax.random.PRNGKey(seed), chains, params, max_rounds=1)
    seconds = time.perf_counter() - t0
    fc = batch.reason != Reason.UNSTABLE
    keep = batch.reason == Reason.ACCEPTED  # rules (a) and (b)
    pos, nrm = np.asarray(batch.positions)[keep], np.asarray(batch.normals)[keep]
    free = np.zeros(0, bool)
    if keep.any():
        sample, perm_id, _ = R.candidates(problem.manifold, rz.hand.symmetries, pos, nrm, rz.settings.neighbours)
        perms = np.asarray(rz.hand.symmetries)[perm_id]
        targets = np.take_along_axis(pos[:, None], perms[..., None], axis=2)
        tips = np.asarray(problem.manifold.positions)[sample]
        q0 = np.asarray(problem.manifold.joints)[sample]
        free = np.asarray(check(jnp.asarray(targets, jnp.float32), jnp.asarray(tips, jnp.float32),
                                jnp.asarray(q0, jnp.float32))).any(axis=1)
    passed = np.flatnonzero(keep)[free]
    return dict(beta=beta, chains=chains, force_closed=int(fc.sum()), reachable=int(keep.sum()),
                collision_free=int(free.sum()), passed_a_to_c_pct=100.0 * free.sum() / chains,
                quality_median_passed=float(np.median(batch.quality[passed])) if passed.size else None,
                quality_median_all=float(np.median(batch.quality)), seconds=seconds)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cases", default="plane:r1,waschmittel:r2", help="object:radius,...")
    ap.add_argument("--betas", type=float, nargs="+", default=[0.0, 2.0, 5.0, 10.0])
    ap.add_argument("--chains", type=int, default=256)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--obstacle-spheres", type=int, default=None,
                    help="spheres of the penetration term's object model (default: prepare's)")
    ap.add_argument("--out", type=Path, default=ROOT / "experiments" / "results")
    args = ap.parse_args(argv)
    fsjax.enable_compilation_cache()
    device = jax.devices()[0]
    result = dict(experiment="clearance_sweep", date=time.strftime("%Y-%m-%d"), commit=provenance.commit(),
                  device=str(getattr(device, "device_kind", device)), platform=device.platform, rows=[])
    tag = "" if args.obstacle_spheres is None else f"_s{args.obstacle_spheres}"
    path = args.out / f"clearance_sweep_{device.platform}{tag}.json"
    for case in args.cases.split(","):
        obj, radius = case.split(":")
        kw = {} if args.obstacle_spheres is None else dict(obstacle_spheres=args.obstacle_spheres)
        problem = fsjax.prepare(obj, radius=radius, **kw)
        rz = R.for_problem(problem)
        check = jax.jit(R.make_collision_check(rz))
        for beta in args.betas:
            row = dict(object=obj, radius=radius, obstacle_spheres=int(problem.data.obstacle.radii.shape[0]),
                       **one_round(problem, rz, check, beta, args.chains, args.seed))
            result["rows"].append(row)
            print(json.dumps(row), flush=True)
            path.write_text(json.dumps(result, indent=1))
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
