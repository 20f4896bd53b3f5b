"""Benchmark of the reachability residual R (Eq. 5): exact JAX query, cKDTree, fast path.

Runs on whatever JAX platform is present.  Full run (the issue's sizes, meant for one H100):
10^6 queries against a 10^6-sample Barrett manifold (exact: the pruned default method and
the brute force with both tile kernels, in the same run), the fast distance-field path on
2^24 queries (simplex, multilinear and nearest-node lookups), cKDTree on the same manifold
for a 10^4-query subset (its per-query time on far-off queries grows with M), and the fast
path's error against the exact R.  ``--quick``: 10^5 samples, 10^4 queries, 10^6 fast
queries (a CPU run).  ``--brute-modes`` picks the brute-force kernels timed (e.g. ``dot``
alone on CPU, or none: ``--brute-modes ""``); the first one is the reference of the
agreement figures.  The pruned entry reports its work: sample distances evaluated (items
processed x T x L, home and final leaves included) against brute force's Q x M.

Query codes: half are grasps (three random contacts on spheres of radius 30..80 mm and
random triples of bunny fingertip units, inward normals), half uniform in the field's box.

  .venv/bin/python experiments/bench_reachability.py --out experiments/results [--quick]
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import os
import platform
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import provenance  # noqa: E402  (experiments/provenance.py)
from timing import timed  # experiments/timing.py


def grasp_codes(manifold, rng, n: int) -> np.ndarray:
    import fsjax

    half = n // 2
    radius = rng.uniform(0.03, 0.08, size=(half, 1, 1))
    u = rng.normal(size=(half, 3, 3))
    u /= np.linalg.norm(u, axis=-1, keepdims=True)
    sphere = manifold.encode(radius * u, -u)
    space = fsjax.fingertip_space(fsjax.load_object("bunny"), "r1")
    idx = np.stack([rng.choice(len(space.positions), 3, replace=False) for _ in range(n - half)])
    bunny = manifold.encode(np.asarray(space.positions)[idx], -np.asarray(space.normals)[idx])
    return np.concatenate([np.asarray(sphere), np.asarray(bunny)]).astype(np.float32)


def error_stats(approx: np.ndarray, exact: np.ndarray) -> dict:
    e = approx - exact
    a = np.abs(e)
    out = {"mean_abs": float(a.mean()), "median_abs": float(np.median(a)),
           "p95_abs": float(np.quantile(a, 0.95)), "p99_abs": float(np.quantile(a, 0.99)),
           "max_abs": float(a.max()), "mean_signed": float(e.mean())}
    far = exact > 0.01
    if far.any():
        out["mean_rel_where_exact_above_10mm"] = float(np.mean(a[far] / exact[far]))
    for cut in (0.01, 0.02):
        sel = exact < cut
        out[f"n_exact_below_{int(cut * 1e3)}mm"] = int(sel.sum())
        if sel.any():
            out[f"mean_abs_where_exact_below_{int(cut * 1e3)}mm"] = float(a[sel].mean())
            out[f"max_abs_where_exact_below_{int(cut * 1e3)}mm"] = float(a[sel].max())
    # ranking agreement: does the fast path order grasps like the exact R?
    k = min(len(exact), 20000)
    ra = np.argsort(np.argsort(approx[:k]))
    rb = np.argsort(np.argsort(exact[:k]))
    out["spearman"] = float(np.corrcoef(ra, rb)[0, 1])
    return out


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True, help="folder for the JSON result")
    ap.add_argument("--quick", action="store_true", help="small CPU-sized run")
    ap.add_argument("--samples", type=int, default=None, help="manifold size M")
    ap.add_argument("--queries", type=int, default=None, help="exact-query count Q")
    ap.add_argument("--fast-queries", type=int, default=None, help="fast-path query count")
    ap.add_argument("--kdtree-queries", type=int, default=10_000)
    ap.add_argument("--brute-modes", default="fused,dot",
                    help="comma-separated brute-force exact kernels to time (may be empty)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--tag", default="", help="suffix of the result file name")
    ap.add_argument("--seed", type=int, default=0, help="seed of the queries")
    args = ap.parse_args(argv)
    samples = args.samples or (100_000 if args.quick else 1_000_000)
    queries = args.queries or (10_000 if args.quick else 1_000_000)
    fast_queries = args.fast_queries or (1 << 20 if args.quick else 1 << 24)

    import fsjax
    from fsjax import reachability as reach
    from fsjax.search import DEFAULT_MU
    from scipy.spatial import cKDTree

    fsjax.enable_compilation_cache()
    hand = fsjax.barrett()
    settings = dataclasses.replace(reach.ReachabilitySettings(), num_samples=samples)
    t = time.perf_counter()
    man = reach.load_or_build_manifold(hand, settings, reach.FieldSettings(), mu=DEFAULT_MU, verbose=True)
    t_build = time.perf_counter() - t
    print(f"manifold M = {man.size} (+ field {man.field.values.shape}) ready in {t_build:.1f} s")

    rng = np.random.default_rng(args.seed)
    n_grasp = queries // 2
    codes_np = np.asarray(man.codes)
    lo = np.asarray(man.field.lo)
    hi = lo + np.asarray(man.field.step) * (man.field.bins - 1)
    q_np = np.concatenate([grasp_codes(man, rng, n_grasp),
                           rng.uniform(lo, hi, (queries - n_grasp, man.code_size)).astype(np.float32)])
    q = jnp.asarray(q_np)
    result = {"exact": {}, "fast": {}}

    # -- exact ---------------------------------------------------------------------------------
    exact_r = exact_i = None
    ref_mode = None
    brute_pairs = queries * man.size
    for mode in [m for m in args.brute_modes.split(",") if m]:
        fn = lambda: jax.block_until_ready(  # noqa: E731
            reach.query_exact(man, q, method="brute", mode=mode))
        sec, (r, i) = timed(fn, args.repeats)
        qb, mb = reach._blocks(queries, man.size, reach.DEFAULT_BLOCK_BYTES)
        result["exact"][mode] = {"seconds": sec, "pairs_per_second": brute_pairs / sec,
                                 "q_block": qb, "m_block": mb, "pairs_evaluated": brute_pairs}
        print(f"exact [{mode:6s}] {queries} x {man.size}: {sec:.3f} s "
              f"({brute_pairs / sec:.3g} pairs/s)", flush=True)
        if exact_r is None:
            exact_r, exact_i, ref_mode = np.asarray(r), np.asarray(i), mode
        else:
            result["exact"][mode][f"same_index_as_{ref_mode}"] = float(np.mean(np.asarray(i) == exact_i))

    # the pruned default (branch and bound over the leaves of the k-d partition)
    t = time.perf_counter()
    reach.build_partition(codes_np)
    t_part = time.perf_counter() - t
    fn = lambda: jax.block_until_ready(reach.query_exact(man, q))  # noqa: E731
    sec, (r, i) = timed(fn, args.repeats)
    _, _, work = jax.block_until_ready(reach._query_pruned(man, q, reach.DEFAULT_BLOCK_BYTES))
    evaluated = float(work["distances"])
    pruned = {"seconds": sec, "pairs_per_second": brute_pairs / sec,  # brute-force equivalent
              "pairs_evaluated": evaluated, "ratio_to_brute": evaluated / brute_pairs,
              "candidate_leaf_pairs": int(np.sum(np.asarray(work["pairs"], np.int64))),
              "candidate_leaves_per_query": float(np.sum(np.asarray(work["pairs"], np.int64)) / queries),
              "work_items": int(np.sum(np.asarray(work["items"], np.int64))),
              "while_loop_rounds": int(np.sum(np.asarray(work["rounds"], np.int64))),
              "blocks": int(np.asarray(work["rounds"]).shape[0]),
              "block": work["block"], "chunk": work["chunk"], "tile": work["tile"],
              "leaf_size": work["leaf_size"], "num_leaves": man.partition.num_leaves,
              "partition_build_seconds": t_part}
    pruned_r, pruned_i = np.asarray(r), np.asarray(i)
    if exact_r is None:
        exact_r, exact_i = pruned_r, pruned_i
    else:
        pruned[f"same_index_as_{ref_mode}"] = float(np.mean(np.asarray(i) == exact_i))
        pruned[f"max_residual_diff_vs_{ref_mode}"] = float(np.max(np.abs(np.asarray(r) - exact_r)))
        for mode in result["exact"]:
            pruned[f"speedup_vs_{mode}"] = result["exact"][mode]["seconds"] / sec
    result["exact"]["pruned"] = pruned
    print(f"exact [pruned] {queries} x {man.size}: {sec:.3f} s; {evaluated:.3g} distances = "
          f"{evaluated / brute_pairs * 100:.2f} % of brute force "
          f"({pruned['candidate_leaves_per_query']:.1f} of {man.partition.num_leaves} leaves per query, "
          f"{pruned['while_loop_rounds']} rounds)", flush=True)

    # -- cKDTree on a subset ---------------------------------------------------------------------
    nk = min(args.kdtree_queries, queries)
    t = time.perf_counter()
    tree = cKDTree(codes_np.astype(np.float64))
    t_tree = time.perf_counter() - t
    t = time.perf_counter()
    kd_d, kd_i = tree.query(q_np[:nk].astype(np.float64), workers=-1)
    t_kd = time.perf_counter() - t
    result["ckdtree"] = {"build_seconds": t_tree, "queries": nk, "query_seconds": t_kd,
                         "queries_per_second": nk / t_kd,
                         "extrapolated_seconds_for_all_queries": t_kd * queries / nk,
                         "workers": os.cpu_count(),
                         "same_index_as_exact": float(np.mean(kd_i == exact_i[:nk])),
                         "same_index_as_pruned": float(np.mean(kd_i == pruned_i[:nk])),
                         "max_residual_diff_pruned": float(np.max(np.abs(kd_d - pruned_r[:nk]))),
                         "max_residual_diff": float(np.max(np.abs(kd_d - exact_r[:nk])))}
    print(f"cKDTree: build {t_tree:.2f} s, {nk} queries {t_kd:.2f} s "
          f"({nk / t_kd:.3g} q/s, all {queries}: ~{t_kd * queries / nk:.0f} s); "
          f"same NN as exact: {result['ckdtree']['same_index_as_exact'] * 100:.2f} %", flush=True)

    # -- fast path --------------------------------------------------------------------------------
    reps = -(-fast_queries // queries)
    fq = jnp.tile(q, (reps, 1))[:fast_queries]
    for name in reach.LOOKUPS:
        m2 = dataclasses.replace(man, field=dataclasses.replace(man.field, lookup=name))
        fn = lambda: jax.block_until_ready(reach.query_fast(m2, fq))  # noqa: E731
        sec, _ = timed(fn, args.repeats)
        approx = np.asarray(reach.query_fast(m2, q))
        result["fast"][name] = {"queries": fast_queries, "seconds": sec,
                                "queries_per_second": fast_queries / sec,
                                "error_vs_exact": error_stats(approx, exact_r)}
        es = result["fast"][name]["error_vs_exact"]
        print(f"fast [{name:11s}] {fast_queries} queries: {sec:.4f} s ({fast_queries / sec:.3g} q/s); "
              f"|err| mean {es['mean_abs'] * 1e3:.2f} mm, p95 {es['p95_abs'] * 1e3:.2f} mm, "
              f"max {es['max_abs'] * 1e3:.2f} mm, spearman {es['spearman']:.3f}", flush=True)

    commit = provenance.commit()
    result.update({
        "what": "reachability benchmark (experiments/bench_reachability.py)",
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "commit": commit,
        "platform": jax.default_backend(),
        "device": str(jax.devices()[0]),
        "device_kind": jax.devices()[0].device_kind,
        "host": platform.node(),
        "cpu_count": os.cpu_count(),
        "load_average": os.getloadavg(),
        "quick": args.quick,
        "seed": args.seed,
        "samples": man.size,
        "queries": queries,
        "code_size": man.code_size,
        "field_bins": man.field.bins,
        "manifold_ready_seconds": t_build,
        "residual_exact_median": float(np.median(exact_r)),
    })
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    tag = f"{jax.default_backend()}{'_quick' if args.quick else ''}{'_' + args.tag if args.tag else ''}"
    path = out / f"reach_bench_{tag}.json"
    path.write_text(json.dumps(result, indent=1))
    print(f"wrote {path}")
    return result


if __name__ == "__main__":
    main()
