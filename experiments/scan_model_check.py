"""Why few grasps are accepted on noisy scans (fig11.py): the planner's own realisation check.

    python experiments/scan_model_check.py [--object waschmittel]

One round of Alg. 1 (64 chains, maxIter 20, r2) on the object's six-view scan, with 1 mm of
noise and without.  The hypotheses that pass the final check's rules (a) and (b) are realised
against the spheres fitted to the scan (what the planner checks) and against the true object's
spheres, and the realisation reasons of each are printed.
"""

from __future__ import annotations

import argparse

import jax
import numpy as np

import fig11  # experiments/fig11.py

import fsjax
from fsjax import REASONS, Reason, pointcloud, realisation, search


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--object", default="waschmittel")
    args = ap.parse_args(argv)
    fsjax.enable_compilation_cache()
    s = fig11.QUICK
    kw = dict(radius=s.radius, mu=s.mu, pad_units=s.pad_units, memo_tuples=s.memo_tuples)
    mesh = pointcloud.load_mesh(args.object)
    rz_true = realisation.for_problem(search.prepare(args.object, **kw))
    for noise in (0.001, 0.0):
        cloud = pointcloud.virtual_scan(mesh, fig11.cameras(mesh, fig11.AXES, s.distance), noise=noise,
                                        pixels=s.pixels)
        problem = search.prepare(cloud, **kw)
        batch = search.synthesize(problem, jax.random.PRNGKey(0), s.chains, None,
                                  search.SearchSettings(max_iter=s.max_iter), max_rounds=1)
        ok = batch.reason == Reason.ACCEPTED
        for name, rz in (("scan model", realisation.for_problem(problem)), ("true model", rz_true)):
            out = realisation.realise(rz, problem.manifold, batch.positions[ok], batch.normals[ok])
            codes, counts = np.unique(out["reason"], return_counts=True)
            print(f"{args.object}, noise {1e3 * noise:g} mm, {name}: {int(ok.sum())} hypotheses,",
                  {REASONS[Reason(int(c))]: int(n) for c, n in zip(codes, counts)}, flush=True)


if __name__ == "__main__":
    main()
