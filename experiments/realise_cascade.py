"""Realisation's cascade against optimising every candidate, on the same hypotheses.

    python experiments/realise_cascade.py [--object bunny --radius r1 --chains 64]

One round of Alg. 1 (maxIter 20) gives the hypotheses; each variant then realises all of them
twice (the second call is timed, the first compiles) and prints the accepted count, the
reasons and the seconds.  Variants: the plain align-and-close alone (``opt_steps=0``), every
candidate optimised (``optimise_all=True``), and the cascade (the default).  The numbers of
``experiments/results/grip_and_cascade.md`` section 2 came from this comparison.

``--settle``: instead, the cascade without and with the settle check (plain MuJoCo, the
dynamic test's scene) and with one and two candidate tiers, each also as the throughput
settings (no contact optimisation), on the same hypotheses
(``experiments/results/settle_check/``).
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import jax
import numpy as np

import fsjax
from fsjax import dynamic, realisation, search


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--object", default="bunny")
    ap.add_argument("--radius", default="r1")
    ap.add_argument("--chains", type=int, default=64)
    ap.add_argument("--settle", action="store_true", help="the settle check and tiers' variants")
    args = ap.parse_args(argv)
    fsjax.enable_compilation_cache()
    problem = fsjax.prepare(args.object, radius=args.radius)
    rz = realisation.for_problem(problem)
    batch = search.synthesize(problem, jax.random.PRNGKey(0), args.chains, None, search.SearchSettings(max_iter=20),
                              max_rounds=1)
    pos, nrm = np.asarray(batch.positions), np.asarray(batch.normals)
    variants = (("plain only", dict(opt_steps=0), False), ("optimise all", dict(optimise_all=True), False),
                ("cascade", {}, False))
    if args.settle:
        variants = tuple((f"{label}, {tiers} tier{'s' * (tiers > 1)}, {'settle check' if check else 'no check'}",
                          dict(base, tiers=tiers), check)
                         for label, base in (("cascade", {}), ("throughput", dict(opt_steps=0)))
                         for tiers in (1, 2) for check in (False, True))
    settle = dynamic.settle_check(dynamic.DynamicScene.build(rz), use_mjx=jax.default_backend() != "cpu")
    for name, change, check in variants:
        variant = dataclasses.replace(rz, settings=dataclasses.replace(rz.settings, **change))
        kernels = realisation.Kernels.build(variant)
        seconds = []
        for _ in range(2):
            t0 = time.perf_counter()
            out = realisation.realise(variant, problem.manifold, pos, nrm, kernels=kernels,
                                      settle=settle if check else None)
            seconds.append(time.perf_counter() - t0)
        print(f"{name}: {int(out['ok'].sum())} of {len(pos)} accepted, {seconds[1]:.1f} s (first call "
              f"{seconds[0]:.1f} s), reasons {np.bincount(out['reason'], minlength=17).tolist()}", flush=True)


if __name__ == "__main__":
    main()
