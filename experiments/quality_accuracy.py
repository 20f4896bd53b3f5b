"""Accuracy study and cost-accuracy curve of the batched grasp quality (fsjax.quality).

Two sets of random K = 3 grasps (E = 8, μ = 0.5 by default), each scored by the exact
numpy/scipy reference and by the JAX kernel in several settings:
  * ``sphere``: contacts uniform on the unit sphere, inward normals, c = 0, ρ = 1;
  * ``bunny``: random triples of the bunny's fingertip units (``fingertip_space(cloud, "r1")``),
    inward normals, c = the cloud's centroid, ρ = the cloud's radius (max |p - c|).
Reported per setting and set: force-closure verdict disagreements where |Q_exact| > 1e-4, the
relative error where Q_exact > 0.01 (median, 99th percentile, worst, count above 2%), the
absolute error everywhere, and the CPU cost per evaluation of the jitted kernel (batch 4096,
median of 3, compile excluded).  The curve: the naive direction sampling (M directions), the
polar vertex walk (S starts) and the facet enumeration (the K = 3 default), the first two and
the enumeration's other forms being the baselines of experiments/quality_variants.py.

    .venv/bin/python experiments/quality_accuracy.py --out experiments/results
    .venv/bin/python experiments/quality_accuracy.py --out /tmp/q --quick

Writes ``quality_accuracy[_quick].json`` and ``quality_cost_accuracy[_quick].png`` into ``--out``.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import provenance  # noqa: E402  (experiments/provenance.py)
from quality_variants import quality_kernel  # experiments/quality_variants.py

from fsjax import quality as Q

VERDICT_MARGIN = 1e-4
REL_FLOOR = 0.01
REL_LIMIT = 0.02


def curve_settings() -> dict[str, tuple]:
    """name: (baseline of quality_variants.VARIANTS, or None for the library's kernel; settings)."""
    s = {}
    for m in (64, 256, 1024, 4096, 16384):
        s[f"sample_M{m}"] = ("sample", Q.QualitySettings(num_directions=m))
    for k in (1, 2, 4, 8, 16):
        s[f"walk_S{k}"] = ("walk", Q.QualitySettings(num_starts=k, num_directions=max(64, 8 * k)))
    s["enumerate_no_min_norm"] = (None, Q.QualitySettings(min_norm_steps=0))
    s["enumerate6"] = ("enumerate6", Q.QualitySettings())  # direct 6 x 6 solves
    s["enumerate_bound"] = ("enumerate_bound", Q.QualitySettings())  # every pattern bounded
    s["enumerate"] = (None, Q.QualitySettings())  # the K = 3 default
    return s


def sphere_set(num: int, seed: int):
    rng = np.random.default_rng(seed)
    d = rng.standard_normal((num, 3, 3))
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    return dict(positions=d, normals=-d, center=np.zeros(3), radius=1.0)


def bunny_set(num: int, seed: int):
    from fsjax.fingertip import fingertip_space
    from fsjax.pointcloud import load_object

    cloud = load_object("bunny")
    space = fingertip_space(cloud, "r1")
    rng = np.random.default_rng(seed)
    units = rng.integers(0, len(space.positions), size=(num, 3))
    units = units[(units[:, 0] != units[:, 1]) & (units[:, 1] != units[:, 2]) & (units[:, 0] != units[:, 2])]
    return dict(positions=space.positions[units], normals=-space.normals[units],
                center=np.asarray(cloud.centroid), radius=float(cloud.radius),
                num_units=int(len(space.positions)))


def evaluate(kernel, data, mu, chunk=4096):
    out = []
    P, N = data["positions"], data["normals"]
    quality = jax.jit(quality_kernel(*kernel))
    center = jnp.asarray(data["center"], jnp.float32)
    for i in range(0, len(P), chunk):
        p, n = (jnp.asarray(a[i:i + chunk], jnp.float32) for a in (P, N))
        out.append(np.asarray(quality(p, n, center=center, mu=mu, radius=data["radius"]), np.float64))
    return np.concatenate(out)


def cost_per_eval(kernel, mu, batch=4096, repeats=3):
    d = sphere_set(batch, 99)
    p = jnp.asarray(d["positions"], jnp.float32)
    n = jnp.asarray(d["normals"], jnp.float32)
    quality = quality_kernel(*kernel)
    f = jax.jit(lambda p, n: quality(p, n, center=jnp.zeros(3), mu=mu, radius=1.0))
    f(p, n).block_until_ready()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        f(p, n).block_until_ready()
        times.append(time.perf_counter() - t0)
    return float(np.median(times)) / batch


def metrics(qa, qe):
    err = qa - qe
    decided = np.abs(qe) > VERDICT_MARGIN
    big = qe > REL_FLOOR
    rel = np.abs(err[big]) / qe[big]
    outside = qe < -VERDICT_MARGIN
    pct = lambda a, q: float(np.percentile(a, q)) if a.size else None  # noqa: E731
    return dict(
        verdict_disagreements=int(np.sum((qa > 0)[decided] != (qe > 0)[decided])),
        decided=int(decided.sum()),
        rel_count=int(big.sum()),
        rel_median=pct(rel, 50), rel_p99=pct(rel, 99), rel_max=float(rel.max()) if rel.size else None,
        rel_above_limit=int(np.sum(rel > REL_LIMIT)),
        abs_median=pct(np.abs(err), 50), abs_p99=pct(np.abs(err), 99), abs_max=float(np.abs(err).max()),
        below_exact_max=float(max(0.0, -err.min())),  # the kernel is an upper bound: should be ~0
        outside_abs_median=pct(np.abs(err[outside]), 50), outside_abs_max=(
            float(np.abs(err[outside]).max()) if outside.any() else None),
    )


def git_commit() -> str:
    return provenance.commit("fsjax/quality", "experiments/quality_variants.py")


def plot(result, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    families = {"sample": ("o-", "direction sampling (M)"), "walk": ("s-", "polar vertex walk (S starts)"),
                "enumerate": ("*", "facet enumeration (K=3)")}
    for ax, dataset in zip(axes, result["datasets"]):
        for fam, (style, label) in families.items():
            xs, ys, names = [], [], []
            for name, r in result["settings"].items():
                if name.split("_")[0] != fam:
                    continue
                m = r["metrics"][dataset]
                xs.append(r["us_per_eval_cpu"])
                ys.append(max(m["rel_p99"] or 0.0, 1e-8))
                names.append(name)
            if not xs:
                continue
            order = np.argsort(xs)
            ax.plot(np.array(xs)[order], np.array(ys)[order], style, label=label, ms=9 if fam == "enumerate" else 6)
            for x, y, nm in zip(xs, ys, names):
                ax.annotate(nm.split("_", 1)[1] if "_" in nm else "", (x, y), fontsize=7,
                            textcoords="offset points", xytext=(3, 3))
        ax.axhline(REL_LIMIT, color="grey", ls=":", lw=1)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("CPU µs per evaluation (2 cores, batch 4096)")
        ax.set_ylabel("99th-percentile relative error (Q_exact > 0.01)")
        ax.set_title(f"{dataset}: {result['datasets'][dataset]['num']} K=3 grasps, μ={result['mu']}")
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--quick", action="store_true", help="500 grasps per set")
    ap.add_argument("--num", type=int, default=None, help="grasps per set (default 10000)")
    ap.add_argument("--mu", type=float, default=0.5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--settings", nargs="*", default=None, choices=list(curve_settings()),
                    help="run only these settings (default: all)")
    ap.add_argument("--merge", action="store_true",
                    help="update the entries of an existing JSON in --out instead of replacing it")
    args = ap.parse_args(argv)
    num = args.num or (500 if args.quick else 10_000)

    sets = {"sphere": sphere_set(num, args.seed), "bunny": bunny_set(int(num * 1.01) + 10, args.seed)}
    sets["bunny"] = {**sets["bunny"], "positions": sets["bunny"]["positions"][:num],
                     "normals": sets["bunny"]["normals"][:num]}
    result = dict(study="quality_accuracy", platform=jax.devices()[0].platform, commit=git_commit(),
                  date=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
                  load_average_at_start=list(os.getloadavg()),
                  mu=args.mu, num_edges=8, verdict_margin=VERDICT_MARGIN, rel_floor=REL_FLOOR,
                  datasets={}, settings={})
    exact = {}
    for name, d in sets.items():
        t0 = time.perf_counter()
        exact[name] = Q.l1_quality_exact(d["positions"], d["normals"], center=d["center"], mu=args.mu,
                                         radius=d["radius"])
        dt = time.perf_counter() - t0
        qe = exact[name]
        result["datasets"][name] = dict(
            num=int(len(qe)), force_closed=int(np.sum(qe > 0)), above_rel_floor=int(np.sum(qe > REL_FLOOR)),
            near_zero=int(np.sum(np.abs(qe) <= VERDICT_MARGIN)), exact_seconds=dt,
            exact_us_per_eval=dt / len(qe) * 1e6, q_median=float(np.median(qe)), q_max=float(qe.max()),
            **({"num_units": d["num_units"]} if "num_units" in d else {}))
        print(f"{name}: {len(qe)} grasps, {np.sum(qe > 0)} force closed, {np.sum(qe > REL_FLOOR)} with Q > 0.01, "
              f"exact reference {dt / len(qe) * 1e6:.0f} µs/grasp")

    hdr = (f"{'setting':<24}{'µs/eval':>9}  " + "  ".join(
        f"{s + ' verd':>11}{'rel p50':>9}{'rel p99':>9}{'rel max':>9}{'>2%':>6}" for s in sets))
    print(hdr)
    chosen = {k: v for k, v in curve_settings().items() if args.settings is None or k in args.settings}
    for name, st in chosen.items():
        us = cost_per_eval(st, args.mu) * 1e6
        row = dict(variant=st[0] or "library", settings=repr(st[1]), us_per_eval_cpu=us, metrics={})
        line = f"{name:<24}{us:>9.1f}  "
        for ds, d in sets.items():
            m = metrics(evaluate(st, d, args.mu), exact[ds])
            row["metrics"][ds] = m
            f = lambda v: f"{v:>9.1e}" if v is not None else f"{'-':>9}"  # noqa: E731
            line += f"{m['verdict_disagreements']:>11}{f(m['rel_median'])}{f(m['rel_p99'])}{f(m['rel_max'])}" \
                    f"{m['rel_above_limit']:>6}  "
        result["settings"][name] = row
        print(line, flush=True)

    args.out.mkdir(parents=True, exist_ok=True)
    tag = "_quick" if args.quick else ""
    old_path = args.out / f"quality_accuracy{tag}.json"
    if args.merge and old_path.exists():
        old = json.loads(old_path.read_text())
        for name, row in result["settings"].items():
            row["rerun"] = dict(commit=result["commit"], date=result["date"],
                                load_average_at_start=result["load_average_at_start"])
        old["settings"].update(result["settings"])
        result = old
    (args.out / f"quality_accuracy{tag}.json").write_text(json.dumps(result, indent=1))
    plot(result, args.out / f"quality_cost_accuracy{tag}.png")
    print(f"wrote {args.out / f'quality_accuracy{tag}.json'} and the plot")


if __name__ == "__main__":
    main()
