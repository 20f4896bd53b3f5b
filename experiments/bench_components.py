"""Where the search's time goes: its θ evaluation split into parts, at the search's batch sizes.

    python experiments/bench_components.py --out DIR [--batches 100000] [--repeats 5]

On the bunny at r1 (the search benchmark's problem), B random level-0 unit triples: the
objective θ = Q - αR (:func:`fsjax.search.objective` on positions and normals, and
:func:`fsjax.search.objective_units` on the units' precomputed tables, as a chain does), Q alone (default, and without its
min-norm part), the K = 3 enumeration alone (with and without its per-grasp tables, and with
its intermediates fused or materialised otherwise than the backend's default), the min-norm
part alone in each loop layout of experiments/quality_variants.py, the fast residual R alone,
and one refinement step of the search kernel (proposal, θ, Eq. (6)) vmapped over B chains.
Also the number of device kernels (XLA fusions and custom calls) of each compiled function,
since one search step is launched 400 times per run.  Writes
``DIR/components_<platform>.json`` and prints a table.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import re
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import provenance  # noqa: E402  (experiments/provenance.py)
from quality_variants import MIN_NORM_LOOPS, warm_starts  # experiments/quality_variants.py

import fsjax
from fsjax import quality as Q
from fsjax import reachability as R
from fsjax import search
from fsjax.quality.enumeration import BARRIERS, _enumerated_quality, _reduced_tables


def kernels(compiled) -> int | None:
    """Kernels launched per call (approximately: fusions, custom calls and loops in the entry)."""
    try:
        text = compiled.as_text()
    except Exception:
        return None
    return len(re.findall(r"^\s*(?:ROOT )?\S+ = \S+ (?:fusion|custom-call|while)\(", text, re.M))


def cost(compiled, batch):
    """XLA's own count of flops and bytes accessed per evaluation (loop bodies counted once)."""
    try:
        c = compiled.cost_analysis()
        c = c[0] if isinstance(c, (list, tuple)) else c
        return dict(xla_flops_per_eval=float(c.get("flops", float("nan"))) / batch,
                    xla_bytes_per_eval=float(c.get("bytes accessed", float("nan"))) / batch)
    except Exception:
        return {}


def time_fn(fn, args, repeats, dump=None):
    f = jax.jit(fn)
    t0 = time.perf_counter()
    compiled = f.lower(*args).compile()
    compile_s = time.perf_counter() - t0
    if dump is not None:  # the optimised HLO, to read which fusions the device runs
        import gzip
        with gzip.open(dump, "wt") as fh:
            fh.write(compiled.as_text())
    jax.block_until_ready(compiled(*args))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        times.append(time.perf_counter() - t0)
    batch = int(jax.tree_util.tree_leaves(args)[0].shape[0])
    return dict(seconds=float(np.median(times)), compile_s=compile_s, kernels=kernels(compiled), times=times,
                **cost(compiled, batch))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--batches", type=int, nargs="*", default=[100_000])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--dump-hlo", action="store_true", help="write the optimised HLO of Q default (gzip)")
    ap.add_argument("--parts", nargs="*", default=None, help="a subset of the parts, spaces as _ (default: all)")
    args = ap.parse_args(argv)
    fsjax.enable_compilation_cache()
    problem = search.prepare("bunny", radius="r1")
    d = problem.data
    params = search.Params.default()
    settings = search.SearchSettings()
    dev = jax.devices()[0]
    result = dict(benchmark="components", platform=dev.platform, device=str(getattr(dev, "device_kind", dev)),
                  jax_version=jax.__version__, commit=provenance.commit("fsjax"),
                  date=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"), rows=[])
    rng = np.random.default_rng(0)
    qkw = dict(center=d.center, mu=d.mu, radius=d.torque_scale)
    print(f"# θ components on {result['platform']} ({result['device']}), commit {result['commit']}")
    print(f"{'part':<30}{'batch':>9}{'ms':>10}{'evals/s':>12}{'kernels':>9}{'flop/eval':>11}{'byte/eval':>11}")
    for B in args.batches:
        units = jnp.asarray(rng.integers(0, int(d.size[0]), (B, 3)), jnp.int32)
        pos, nrm = d.positions[0][units], d.normals[0][units]
        W = Q.cone_wrenches(pos, nrm, d.center, d.mu, d.torque_scale, 8)
        state = jax.vmap(lambda u: search.State(u, *search.objective_units(d, params, 0, u, settings)))(units)
        keys = jax.random.split(jax.random.PRNGKey(1), B)
        rows, use = warm_starts(W)
        parts = {
            "objective": (jax.vmap(lambda p, n: search.objective(d, params, p, n, 8)), (pos, nrm)),
            "objective (tables)": (jax.vmap(lambda u: search.objective_units(d, params, 0, u, settings)), (units,)),
            "Q default": (lambda p, n: Q.l1_quality_unchecked(p, n, **qkw), (pos, nrm)),
            "Q no_min_norm": (lambda p, n: Q.l1_quality_unchecked(
                p, n, **qkw, settings=Q.QualitySettings(min_norm_steps=0)), (pos, nrm)),
            "enumeration": (jax.vmap(lambda w: _enumerated_quality(w, 8)), (W,)),
            "tables": (jax.vmap(lambda w: jax.tree_util.tree_leaves(_reduced_tables(w, 8))), (W,)),
            "Q bound (tables)": (lambda u: Q.quality_bound_from_tables(
                jax.tree_util.tree_map(lambda a: a[0][u], d.tables), 8).bound, (units,)),
            "R fast": (jax.vmap(lambda p, n: R.query_fast(d.reach, d.reach.encode(p, n))), (pos, nrm)),
            "search step": (jax.vmap(lambda k, s: search.step(k, s, d, params, level=0, settings=settings)[0]),
                            (keys, state)),
        }
        # the enumeration with other intermediates materialised than the backend's default
        for name, barriers in (("fused", ()), ("materialised", BARRIERS), ("values-only", ("values",)),
                               ("edge+values", ("edge_factors", "values"))):
            parts[f"enumeration {name}"] = (jax.vmap(lambda w, b=barriers: _enumerated_quality(w, 8, barriers=b)), (W,))
        # the min-norm part alone on every grasp, warm-started as in the kernel
        for loop, direction in MIN_NORM_LOOPS.items():
            parts[f"min-norm {loop}"] = (jax.vmap(lambda w, r, u, f=direction: jnp.max(jnp.sum(
                w * f(w, Q.MIN_NORM_STEPS_WARM, (r, u)), axis=1))), (W, rows, use))
        chunked = dataclasses.replace(settings, quality=Q.QualitySettings(min_norm_chunk=4096))
        parts["search step chunk4096"] = (jax.vmap(
            lambda k, s: search.step(k, s, d, params, level=0, settings=chunked)[0]), (keys, state))
        if args.parts:
            parts = {k: v for k, v in parts.items() if k in args.parts or k.replace(" ", "_") in args.parts}
        for name, (fn, a) in parts.items():
            try:
                dump = args.out / f"hlo_q_default_{dev.platform}.txt.gz" if args.dump_hlo and name == "Q default" else None
                if dump is not None:
                    args.out.mkdir(parents=True, exist_ok=True)
                r = time_fn(fn, a, args.repeats, dump)
            except Exception as e:  # record and go on
                r = dict(error=f"{type(e).__name__}: {str(e)[:200]}")
                print(f"{name:<30}{B:>9}  failed: {r['error'][:60]}")
                result["rows"].append(dict(part=name, batch=B, **r))
                continue
            result["rows"].append(dict(part=name, batch=B, evals_per_s=B / r["seconds"], **r))
            print(f"{name:<30}{B:>9}{r['seconds'] * 1e3:>10.2f}{B / r['seconds']:>12.3e}{str(r['kernels']):>9}"
                  f"{r.get('xla_flops_per_eval', float('nan')):>11.3g}{r.get('xla_bytes_per_eval', float('nan')):>11.3g}")
    provenance.write_json(args.out, f"components_{result['platform']}.json", result)


if __name__ == "__main__":
    main()
