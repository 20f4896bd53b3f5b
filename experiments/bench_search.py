"""Benchmark of the multilevel stochastic hill-climbing kernel (issue 5).

    python experiments/bench_search.py --out experiments/results            # GPU sizes
    python experiments/bench_search.py --quick --out experiments/results    # 2-core CPU

Times :func:`fsjax.search.run_chains` (4 levels x 100 iterations per chain, the paper's
settings) on the bunny at r1 after a warm-up compile, and the sequential numpy reference of
Alg. 1 (experiments/search_reference.py) on a few chains in the same run, as a ratio.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import platform
import time
from pathlib import Path

import jax
import numpy as np

import provenance  # experiments/provenance.py

import fsjax
from fsjax import search

ROOT = Path(__file__).resolve().parents[1]


def variant_settings(base: search.SearchSettings, name: str) -> search.SearchSettings:
    """SearchSettings of a named variant: "default", or "+"-joined changes to ``base``.

    chunkN: min-norm chunks of N grasps; splitN: chunks of 1/N of the batch; quarter: chunks
    of a quarter of the batch; memo / no_memo: SearchSettings.memo (the problem's tabulated
    top levels, --memo-tuples); no_min_norm; edges4.  (The enumeration's barriers and the
    min-norm loop layouts are timed on their own by bench_components.py.)
    """
    st, q = base, base.quality
    if name == "default":
        return st
    for part in name.split("+"):
        if part.startswith("chunk"):
            q = dataclasses.replace(q, min_norm_chunk=int(part[5:]))
        elif part.startswith("split"):
            q = dataclasses.replace(q, min_norm_chunk=None, min_norm_chunks=int(part[5:]))
        elif part == "quarter":
            q = dataclasses.replace(q, min_norm_chunk=None)
        elif part == "no_min_norm":
            q = dataclasses.replace(q, min_norm_steps=0)
        elif part in ("memo", "no_memo"):
            st = dataclasses.replace(st, memo=part == "memo")
        elif part == "edges4":
            st = dataclasses.replace(st, num_edges=4)
        else:
            raise ValueError(f"unknown variant part {part!r} in {name!r}")
    return dataclasses.replace(st, quality=q)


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
                    help="variants: default, no_min_norm, edges4, or +-joined changes (see variant_settings)")
    ap.add_argument("--memo-tuples", type=int, default=None,
                    help="prepare(memo_tuples=...): tabulate the top levels of at most this many K-tuples "
                         "(default: search.default_memo_tuples())")
    ap.add_argument("--profile", nargs="*", default=(),
                    help="variants to run once more under the JAX profiler (summary in the JSON, printed)")
    ap.add_argument("--tag", default="", help="suffix of the result file name")
    ap.add_argument("--seed", type=int, default=0,
                    help="key of the compile run; the timed repeats use seed + 1.., the reference chains seed + 100..")
    args = ap.parse_args(argv)
    fsjax.enable_compilation_cache()

    t0 = time.perf_counter()
    problem = search.prepare(args.object, radius=args.radius, memo_tuples=0)
    t_prepare = time.perf_counter() - t0
    t0 = time.perf_counter()
    if args.memo_tuples is None:
        args.memo_tuples = search.default_memo_tuples()
    memo_data = jax.block_until_ready(search.build_memo(problem.data, problem.num_fingers, args.memo_tuples))
    t_memo = time.perf_counter() - t0
    problem = dataclasses.replace(problem, data=memo_data)
    memo_shapes = [list(m.quality.shape) for m in memo_data.memo]
    print(f"prepare {t_prepare:.1f} s; memo of the top levels {memo_shapes} {t_memo:.2f} s (compile included)")
    base = search.SearchSettings(chain_block=args.chain_block)
    # Q inside the search: the default, the kernel without its min-norm part (cheaper,
    # batch-dependent where not force closed), and a 4-edge cone (cheaper, coarser).  Any
    # other name is a "+"-joined list of changes to the default (variant_settings), e.g.
    # chunk4096, split32+no_memo.
    variants = {name: variant_settings(base, name) for name in ("default", "no_min_norm", "edges4")}
    if args.quick:
        variants = {"default": base}
    if args.variants:
        variants = {k: variant_settings(base, k) for k in args.variants}
    settings = base
    params = search.Params.default()
    chain_counts = args.chains or ([256, 1024] if args.quick else [10_000, 100_000])
    device = jax.devices()[0]
    rows = []

    def write(rows, t_ref):
        result = dict(
            benchmark="search", date=time.strftime("%Y-%m-%d"), commit=provenance.commit(),
            platform=device.platform, device=str(getattr(device, "device_kind", device)), host=platform.node(),
            object=args.object, radius=args.radius, level_sizes=list(problem.level_sizes), prepare_s=t_prepare,
            memo_tuples=args.memo_tuples, memo_shapes=memo_shapes, memo_s=t_memo, seed=args.seed,
            settings=dict(max_iter=settings.max_iter, max_children=settings.max_children,
                          levels=problem.data.num_levels, chain_block=settings.chain_block),
            kernel=rows, reference_s_per_chain=t_ref,
            speedup_vs_reference=[r["chains_per_s"] * t_ref for r in rows if "chains_per_s" in r],
        )
        args.out.mkdir(parents=True, exist_ok=True)
        name = f"search_{device.platform}{'_quick' if args.quick else ''}{args.tag}.json"
        (args.out / name).write_text(json.dumps(result, indent=2))
        return args.out / name

    # The sequential numpy reference of Alg. 1, same θ oracle, a few chains (first: a timeout
    # in the variants below keeps it).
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
        u = ref.chain_uniforms(jax.random.PRNGKey(args.seed + 100 + i), problem.data.num_levels, settings,
                               problem.num_fingers)
        ref.alg1(problem.data, theta_fn, u, settings, problem.num_fingers, float(params.zeta))
    t_ref = (time.perf_counter() - t0) / n_ref
    print(f"numpy reference: {t_ref:.2f} s per chain ({1 / t_ref:.2f} chains/s)")

    for name, st in variants.items():
        for c in chain_counts:
            if name != "default" and c != chain_counts[-1]:
                continue
            keys = jax.random.split(jax.random.PRNGKey(args.seed), c)
            t0 = time.perf_counter()
            try:
                state, _ = jax.block_until_ready(search.run_chains(keys, problem.data, params, st,
                                                                   problem.num_fingers))
            except Exception as error:  # e.g. out of device memory: record it, go on
                print(f"{name:>9} chains {c:>7}: failed: {type(error).__name__}: {str(error)[:120]}")
                rows.append(dict(variant=name, chains=c, error=str(error)[:300]))
                continue
            t_compile = time.perf_counter() - t0
            # what the chains found: equal digests, equal grasps (a before/after check)
            digest = hashlib.sha256(np.asarray(state.units).tobytes()).hexdigest()[:16]
            times = []
            for r in range(args.repeats):
                keys = jax.random.split(jax.random.PRNGKey(args.seed + r + 1), c)
                t0 = time.perf_counter()
                jax.block_until_ready(search.run_chains(keys, problem.data, params, st, problem.num_fingers))
                times.append(time.perf_counter() - t0)
            best = min(times)
            evals = search.evaluations_per_chain(st, problem.data.num_levels)
            rows.append(dict(variant=name, chains=c, seconds=best, times=times, chains_per_s=c / best,
                             first_call_s=t_compile, units_digest=digest, num_edges=st.num_edges, memo=st.memo,
                             quality=dataclasses.asdict(st.quality), theta_evals_per_s=c * evals / best))
            print(f"{name:>9} chains {c:>7}: {best:.4f} s  ({c / best:,.0f} chains/s, "
                  f"{c * evals / best:.3g} θ/s; first call {t_compile:.1f} s)")
            if name in args.profile:
                import profile_summary  # experiments/profile_summary.py
                try:
                    summary = profile_summary.profile_call(
                        lambda: search.run_chains(keys, problem.data, params, st, problem.num_fingers))
                    profile_summary.print_summary(summary)
                except Exception as error:  # a profiler that fails must not lose the timings
                    summary = dict(error=f"{type(error).__name__}: {str(error)[:300]}")
                    print(f"profile failed: {summary['error']}")
                rows[-1]["profile"] = summary

        write(rows, t_ref)  # after every variant: a timeout keeps what was measured

    print(f"wrote {write(rows, t_ref)}")


if __name__ == "__main__":
    main()
