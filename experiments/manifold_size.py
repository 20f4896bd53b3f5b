"""How large must the sampled reachability manifold be?  R of Eq. (5) against |M̂|.

Builds one large Barrett manifold (rejection sampling is sequential, so its first M samples
ARE the manifold of size M for the same seed and batch) and evaluates the exact residual
R = ||m_g - m_ĝ|| of fixed grasp sets against prefixes of doubling size:

  sphere_30 / sphere_50  three random contacts on a sphere of radius 30 / 50 mm, inward normals
  bunny_units            three random distinct fingertip units (r1) of the bunny, inward normals
  held_out               codes of fresh feasible configurations (another seed): pure sampling
                         density, falls like M^(-1/4) for ever (the manifold is 4-D)

The size where R "stops falling" is the smallest M from which every further doubling lowers
both the mean and the 10 % quantile of R of every object set by less than 2 %.

  .venv/bin/python experiments/manifold_size.py [--quick] [--out experiments/results]
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import platform
import time
from pathlib import Path

import jax
import numpy as np

import provenance  # experiments/provenance.py
from grasp_samples import sphere_grasps


def unit_grasps(rng: np.random.Generator, n: int, positions, outward, k: int = 3):
    idx = np.stack([rng.choice(len(positions), size=k, replace=False) for _ in range(n)])
    return positions[idx], -outward[idx]


def summarise(r: np.ndarray) -> dict:
    return {"mean": float(np.mean(r)), "median": float(np.median(r)),
            "p10": float(np.quantile(r, 0.1)),
            "frac_below_5mm": float(np.mean(r < 0.005)), "frac_below_10mm": float(np.mean(r < 0.01))}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="experiments/results")
    ap.add_argument("--quick", action="store_true", help="sizes 2^12..2^15, 300 grasps per set")
    ap.add_argument("--min-log2", type=int, default=14)
    ap.add_argument("--max-log2", type=int, default=21)
    ap.add_argument("--grasps", type=int, default=2000, help="grasps per query set")
    ap.add_argument("--seed", type=int, default=1,
                    help="seed of the query sets; the held-out configurations use seed + 12344")
    args = ap.parse_args(argv)
    if args.quick:
        args.min_log2, args.max_log2, args.grasps = 12, 15, 300

    import fsjax
    from fsjax.reachability import ReachabilitySettings, load_or_build_manifold, query_exact
    from fsjax.search import DEFAULT_MU as MU

    hand = fsjax.barrett()
    base = ReachabilitySettings()
    settings = dataclasses.replace(base, num_samples=2**args.max_log2)
    t0 = time.perf_counter()
    pool = load_or_build_manifold(hand, settings, field=None, mu=MU, verbose=True)
    t_build = time.perf_counter() - t0
    print(f"pool of {pool.size} samples ready in {t_build:.1f} s")

    rng = np.random.default_rng(args.seed)
    sets = {}
    for name, radius in (("sphere_30", 0.03), ("sphere_50", 0.05)):
        sets[name] = sphere_grasps(rng, args.grasps, radius=radius)
    space = fsjax.fingertip_space(fsjax.load_object("bunny"), "r1")
    sets["bunny_units"] = unit_grasps(rng, args.grasps, np.asarray(space.positions),
                                      np.asarray(space.normals))
    held = fsjax.reachability.sample_manifold(
        hand, dataclasses.replace(base, num_samples=args.grasps, seed=args.seed + 12344, batch=8192), mu=MU)
    sets["held_out"] = (held["positions"], held["normals"])
    codes = {k: np.asarray(pool.encode(p, n), np.float32) for k, (p, n) in sets.items()}

    rows = []
    for lg in range(args.min_log2, args.max_log2 + 1):
        m = 2**lg
        prefix = dataclasses.replace(pool, codes=pool.codes[:m], joints=pool.joints[:m],
                                     positions=pool.positions[:m], normals=pool.normals[:m])
        row = {"num_samples": m}
        t = time.perf_counter()
        for name, c in codes.items():
            r = np.asarray(query_exact(prefix, c)[0])
            row[name] = summarise(r)
        row["query_seconds"] = time.perf_counter() - t
        rows.append(row)
        print(f"M = 2^{lg:2d}: " + "  ".join(
            f"{k} mean {row[k]['mean'] * 1e3:6.2f} mm" for k in codes), flush=True)

    # relative fall of the residual per doubling (mean and 10 % quantile: the best grasps,
    # the ones a search ends at); M "stops" when every later doubling of every object set
    # falls by less than 2 % in both
    objects = ("sphere_30", "sphere_50", "bunny_units")
    falls = []
    for a, b in zip(rows, rows[1:]):
        f = {"num_samples": b["num_samples"]}
        for k in codes:
            f[k] = {s: 1.0 - b[k][s] / a[k][s] for s in ("mean", "p10")}
        falls.append(f)
    chosen = None
    for i in range(len(falls)):
        if all(f[k][s] < 0.02 for f in falls[i:] for k in objects for s in ("mean", "p10")):
            chosen = falls[i]["num_samples"] // 2
            break

    print("\nrelative fall per doubling, mean / p10 (object sets | held-out):")
    for f in falls:
        print(f"  -> M = {f['num_samples']:>8d}: " + "  ".join(
            f"{k} {f[k]['mean'] * 100:5.1f}/{f[k]['p10'] * 100:5.1f}%" for k in (*objects, "held_out")))
    print(f"smallest M from which every object set's mean and p10 R fall < 2 % per doubling: {chosen}")

    commit = provenance.commit()
    result = {
        "what": "reachability manifold size study (experiments/manifold_size.py)",
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "commit": commit,
        "platform": jax.default_backend(),
        "device": str(jax.devices()[0]),
        "host": platform.node(),
        "hand": hand.name,
        "settings": dataclasses.asdict(settings),
        "grasps_per_set": args.grasps,
        "pool_build_seconds": t_build,
        "rows": rows,
        "fall_per_doubling": falls,
        "chosen_num_samples": chosen,
    }
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    name = "reach_manifold_size_quick.json" if args.quick else "reach_manifold_size.json"
    (out / name).write_text(json.dumps(result, indent=1))
    print(f"wrote {out / name}")
    return result


if __name__ == "__main__":
    main()
