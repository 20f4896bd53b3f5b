"""Realisation's candidates per hypothesis against what it accepts, on the same hypotheses.

    python experiments/candidate_width.py --object plane --radius r1 --chains 128

One round of Alg. 1 gives the hypotheses; each variant (``neighbours`` nearest manifold
samples per finger order, the best ``realised`` of them realised, ``THROUGHPUT_SETTINGS``
otherwise) realises all of them twice (the second call timed) and prints the accepted count,
the hypotheses with any collision-free candidate, and the reasons.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import jax
import numpy as np

import fsjax
from fsjax import realisation, search

VARIANTS = ((4, 4), (16, 4), (16, 8), (32, 8))  # (neighbours, realised); (4, 4) is the default


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--object", default="plane")
    ap.add_argument("--radius", default="r1")
    ap.add_argument("--chains", type=int, default=128)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    fsjax.enable_compilation_cache()
    problem = fsjax.prepare(args.object, radius=args.radius)
    rz = realisation.for_problem(problem, settings=realisation.THROUGHPUT_SETTINGS)
    batch = search.synthesize(problem, jax.random.PRNGKey(args.seed), args.chains, None, search.SearchSettings(),
                              max_rounds=1)
    pos, nrm = np.asarray(batch.positions), np.asarray(batch.normals)
    print(f"{args.object} {args.radius}: {len(pos)} hypotheses")
    for neighbours, realised in VARIANTS:
        variant = dataclasses.replace(rz, settings=dataclasses.replace(rz.settings, neighbours=neighbours,
                                                                       realised=realised))
        kernels = realisation.Kernels.build(variant)
        for _ in range(2):
            t0 = time.perf_counter()
            out = realisation.realise(variant, problem.manifold, pos, nrm, kernels=kernels)
            seconds = time.perf_counter() - t0
        print(f"neighbours {neighbours:>2}, realised {realised}: accepted {int(out['ok'].sum())}, any collision-free "
              f"{int(out['any_free'].sum())}, any clean {int(out['any_clean'].sum())}, any force closed "
              f"{int(out['any_force_closed'].sum())}, {seconds:.1f} s, reasons "
              f"{np.bincount(out['reason'], minlength=16).tolist()}", flush=True)


if __name__ == "__main__":
    main()
