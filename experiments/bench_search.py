"""Benchmark of the multilevel stochastic hill-climbing kernel (issue 5).

    python experiments/bench_search.py --out experiments/results            # GPU sizes
    python experiments/bench_search.py --quick --out experiments/results    # 2-core CPU

Times :func:`fsjax.search.run_chains` (4 levels x 100 iterations per chain, the paper's
settings) on the bunny at r1 after a warm-up compile, and the sequential numpy reference of
Alg. 1 (tests/search_reference.py) on a few chains in the same run, as a ratio.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import sys
import time
from pathlib import Path

import jax
import numpy as np

import provenance  # noqa: E402  (experiments/provenance.py)

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

import fsjax  # noqa: E402
from fsjax import search  # noqa: E402
from fsjax.quality import QualitySettings  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=ROOT / "experiments" / "results")
    ap.add_argument("--quick", action="store_true", help="small sizes for the 2-core CPU")
    ap.add_argument("--object", default="bunny")
    ap.add_argument("--radius", default="r1")
    ap.add_argument("--chains", type=int, nargs="*", default=None)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--reference-chains", type=int, default=None)
    ap.add_argument("--chain-block", type=int, default=None, help="SearchSettings.chain_block")
    ap.add_argument("--variants", nargs="*", default=None,
                    help="subset of the Q variants (default, no_min_norm, edges4, loop_packed, loop_unrolled)")
    ap.add_argument("--tag", default="", help="suffix of the result file name")
    args = ap.parse_args(argv)
    fsjax.enable_compilation_cache()

    t0 = time.perf_counter()
    problem = search.prepare(args.object, radius=args.radius)
    t_prepare = time.perf_counter() - t0
    base = search.SearchSettings(chain_block=args.chain_block)
    # Q inside the search: the default (E = 8, the full kernel of fsjax.quality), the kernel
    # without its min-norm part (cheaper, batch-dependent where not force closed), and a
    # 4-edge cone (cheaper, coarser).
    variants = {
        "default": base,
        "no_min_norm": dataclasses.replace(base, quality=QualitySettings(min_norm_steps=0)),
        "edges4": dataclasses.replace(base, num_edges=4),
        # the min-norm part's loop with its state packed into 7 arrays (no copies at loop entry
        # on a GPU; slower on the CPU), and unrolled (no device loop; longer compiles)
        "loop_packed": dataclasses.replace(base, quality=QualitySettings(min_norm_loop="packed")),
        "loop_unrolled": dataclasses.replace(base, quality=QualitySettings(min_norm_loop="unrolled")),
    }
    if args.quick:
        variants = {"default": base}
    if not args.variants:
        variants.pop("loop_unrolled", None)  # on request only: its compile takes minutes
    if args.variants:
        variants = {k: v for k, v in variants.items() if k in args.variants}
    settings = base
    params = search.Params.default()
    chain_counts = args.chains or ([256, 1024] if args.quick else [10_000, 100_000])
    device = jax.devices()[0]
    rows = []
    for name, st in variants.items():
        for c in chain_counts:
            if name != "default" and c != chain_counts[-1]:
                continue
            keys = jax.random.split(jax.random.PRNGKey(0), c)
            t0 = time.perf_counter()
            try:
                jax.block_until_ready(search.run_chains(keys, problem.data, params, st, problem.num_fingers))
            except Exception as error:  # e.g. out of device memory: record it, go on
                print(f"{name:>9} chains {c:>7}: failed: {type(error).__name__}: {str(error)[:120]}")
                rows.append(dict(variant=name, chains=c, error=str(error)[:300]))
                continue
            t_compile = time.perf_counter() - t0
            times = []
            for r in range(args.repeats):
                keys = jax.random.split(jax.random.PRNGKey(r + 1), c)
                t0 = time.perf_counter()
                jax.block_until_ready(search.run_chains(keys, problem.data, params, st, problem.num_fingers))
                times.append(time.perf_counter() - t0)
            best = min(times)
            evals = search.evaluations_per_chain(st, problem.data.num_levels)
            rows.append(dict(variant=name, chains=c, seconds=best, chains_per_s=c / best, first_call_s=t_compile,
                             num_edges=st.num_edges, min_norm_steps=st.quality.min_norm_steps,
                             theta_evals_per_s=c * evals / best))
            print(f"{name:>9} chains {c:>7}: {best:.4f} s  ({c / best:,.0f} chains/s, "
                  f"{c * evals / best:.3g} θ/s; first call {t_compile:.1f} s)")

    # The sequential numpy reference of Alg. 1, same θ oracle, a few chains.
    import search_reference as ref

    obj = jax.jit(lambda lv_pos, lv_nrm: search.objective(problem.data, params, lv_pos, lv_nrm, settings.num_edges,
                                                           settings.quality))
    pos0 = [np.asarray(problem.data.positions[i]) for i in range(problem.data.num_levels)]
    nrm0 = [np.asarray(problem.data.normals[i]) for i in range(problem.data.num_levels)]

    def theta_fn(level, units):
        return float(obj(pos0[level][units], nrm0[level][units])[0])

    n_ref = args.reference_chains or (2 if args.quick else 3)
    t0 = time.perf_counter()
    for i in range(n_ref):
        u = ref.chain_uniforms(jax.random.PRNGKey(100 + i), problem.data.num_levels, settings, problem.num_fingers)
        ref.alg1(problem.data, theta_fn, u, settings, problem.num_fingers, float(params.zeta))
    t_ref = (time.perf_counter() - t0) / n_ref
    print(f"numpy reference: {t_ref:.2f} s per chain ({1 / t_ref:.2f} chains/s)")

    result = dict(
        benchmark="search", date=time.strftime("%Y-%m-%d"), commit=provenance.commit(), platform=device.platform,
        device=str(getattr(device, "device_kind", device)), host=platform.node(), object=args.object,
        radius=args.radius, level_sizes=list(problem.level_sizes), prepare_s=t_prepare,
        settings=dict(max_iter=settings.max_iter, max_children=settings.max_children, levels=problem.data.num_levels,
                      chain_block=settings.chain_block),
        kernel=rows, reference_s_per_chain=t_ref,
        speedup_vs_reference=[r["chains_per_s"] * t_ref for r in rows if "chains_per_s" in r],
    )
    args.out.mkdir(parents=True, exist_ok=True)
    name = f"search_{device.platform}{'_quick' if args.quick else ''}{args.tag}.json"
    (args.out / name).write_text(json.dumps(result, indent=2))
    print(f"wrote {args.out / name}")


if __name__ == "__main__":
    main()
