"""Benchmark of the grasp quality Q_μ (fsjax.quality): the jitted kernel beside the exact reference.

Runs on whatever JAX platform is present.  K = 3 contacts, E = 8 cone edges, random grasps on
the unit sphere, about half of them force closed.  The default kernel's cost depends on that
share: its min-norm part runs only for the grasps the facet enumeration leaves undecided
(the others' loops all have fixed lengths).
Timed: the jit-internal entry ``l1_quality_unchecked`` on device-resident arrays (the search's
use) for a few settings, and the baselines of experiments/quality_variants.py, after a warm-up
compile, with ``block_until_ready``; and the exact numpy/scipy reference ``l1_quality_exact``
on the host, in the same run.

    .venv/bin/python experiments/bench_quality.py --out experiments/results --quick
    .venv/bin/python experiments/bench_quality.py --out DIR            # the GPU run

Writes ``DIR/quality_bench_<platform>[_quick].json`` and prints a table.
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import provenance  # experiments/provenance.py
from grasp_samples import sphere_grasps
from quality_variants import quality_kernel  # experiments/quality_variants.py

from fsjax import quality as Q

# name: (baseline of quality_variants.VARIANTS, or None for the library's kernel; settings)
KERNELS = {
    # the default: exact facet enumeration (K = 3) + Wolfe min-norm point (exact outside)
    "default": (None, Q.QualitySettings()),
    # enumeration only: exact inside and exact verdict, outside value an upper bound
    "no_min_norm": (None, Q.QualitySettings(min_norm_steps=0)),
    # the reduced solves with every pattern scored by h (an upper bound whatever the rounding),
    # min-norm part not warm-started
    "enumerate_bound": ("enumerate_bound", Q.QualitySettings()),
    # the same candidates by direct pivoted 6 x 6 solves (the reduced 3 x 3 form's reference)
    "enumerate6": ("enumerate6", Q.QualitySettings()),
    "enumerate6_no_min_norm": ("enumerate6", Q.QualitySettings(min_norm_steps=0)),
    # the generic-K vertex walk (8 starts), for comparison
    "walk": ("walk", Q.QualitySettings()),
    # the naive baseline: 1024 sampled directions
    "sample_1024": ("sample", Q.QualitySettings(num_directions=1024)),
}


def git_commit() -> str:
    return provenance.commit("fsjax/quality", "experiments/quality_variants.py")


def time_kernel(name: str, batch: int, repeats: int, seed: int = 0) -> dict:
    """Median wall time of the jitted kernel on a device-resident batch (compile excluded)."""
    p, n = sphere_grasps(np.random.default_rng(seed), batch)
    p = jax.device_put(jnp.asarray(p, jnp.float32))
    n = jax.device_put(jnp.asarray(n, jnp.float32))
    center = jnp.zeros(3, jnp.float32)
    quality = quality_kernel(*KERNELS[name])

    @jax.jit
    def kernel(p, n):
        return quality(p, n, center=center, mu=0.5, radius=1.0, num_edges=8)

    t0 = time.perf_counter()
    compiled = kernel.lower(p, n).compile()
    compile_s = time.perf_counter() - t0
    flops = None
    try:
        cost = compiled.cost_analysis()
        cost = cost[0] if isinstance(cost, (list, tuple)) else cost
        flops = float(cost.get("flops", float("nan"))) / batch
    except Exception:  # cost analysis is optional on some backends
        pass
    compiled(p, n).block_until_ready()  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        compiled(p, n).block_until_ready()
        times.append(time.perf_counter() - t0)
    t = float(np.median(times))
    return dict(batch=batch, seconds=t, evals_per_s=batch / t, compile_s=compile_s,
                xla_flops_per_eval=flops, times=times)


def time_exact(count: int, seed: int = 1) -> dict:
    p, n = sphere_grasps(np.random.default_rng(seed), count)
    t0 = time.perf_counter()
    Q.l1_quality_exact(p, n, center=np.zeros(3), mu=0.5, radius=1.0, num_edges=8)
    t = time.perf_counter() - t0
    return dict(count=count, seconds=t, evals_per_s=count / t)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True, help="folder for the JSON result")
    ap.add_argument("--quick", action="store_true", help="small sizes for a CPU run")
    ap.add_argument("--batches", type=int, nargs="*", default=None,
                    help="batch sizes (default: 4096 quick, 2^16 2^18 2^20 otherwise)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--exact-count", type=int, default=None,
                    help="grasps for the exact reference (default 300 quick, 2000 otherwise)")
    ap.add_argument("--methods", nargs="*", default=list(KERNELS), choices=list(KERNELS))
    ap.add_argument("--seed", type=int, default=0, help="the kernel's grasps; the exact reference's: seed + 1")
    args = ap.parse_args(argv)

    batches = args.batches or ([4096] if args.quick else [1 << 16, 1 << 18, 1 << 20])
    exact_count = args.exact_count or (300 if args.quick else 2000)
    dev = jax.devices()[0]
    result = dict(
        benchmark="quality",
        platform=dev.platform,
        device=str(getattr(dev, "device_kind", dev)),
        num_devices=jax.device_count(),
        host=platform.node(),
        cpu_count=os.cpu_count(),
        load_average_at_start=list(os.getloadavg()),  # other jobs share this machine's cores
        jax_version=jax.__version__,
        commit=git_commit(),
        date=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        num_contacts=3,
        num_edges=8,
        quick=args.quick,
        seed=args.seed,
        kernel={},
    )
    print(f"# quality benchmark on {result['platform']} ({result['device']}), commit {result['commit']}")
    print(f"{'method':<14}{'batch':>10}{'seconds':>12}{'evals/s':>14}{'compile s':>11}{'XLA flop/eval':>15}")
    for name in args.methods:
        rows = []
        for b in batches:
            try:
                r = time_kernel(name, b, args.repeats, args.seed)
            except Exception as e:  # e.g. out of device memory at the largest batch
                r = dict(batch=b, error=f"{type(e).__name__}: {str(e)[:200]}")
                print(f"{name:<14}{b:>10}  failed: {r['error'][:60]}")
                rows.append(r)
                continue
            rows.append(r)
            fl = r["xla_flops_per_eval"]
            print(f"{name:<14}{b:>10}{r['seconds']:>12.4f}{r['evals_per_s']:>14.3e}"
                  f"{r['compile_s']:>11.1f}{(fl if fl is not None else float('nan')):>15.3e}")
        variant, settings = KERNELS[name]
        result["kernel"][name] = dict(variant=variant or "library", settings=repr(settings), runs=rows)
    ex = time_exact(exact_count, args.seed + 1)
    result["exact"] = ex
    print(f"{'exact (host)':<14}{ex['count']:>10}{ex['seconds']:>12.4f}{ex['evals_per_s']:>14.3e}")
    provenance.write_json(args.out, f"quality_bench_{result['platform']}{'_quick' if args.quick else ''}.json", result)


if __name__ == "__main__":
    main()
