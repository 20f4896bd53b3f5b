"""The test suite's l1_quality calls replayed under the library's batch rule and a blocked one.

The suite (29ec6d9, 2026-12-18, logged by ``quality_calls.py``) called ``quality.l1_quality``
108 times from its two worker processes; by the padded batch, with K contacts and E cone edges
(default settings): K = 3, E = 8: 84 calls padded to 64 grasps, 5 to 256, 5 to 2048, 2 to 4096,
2 to 8192, 1 to 65536; K = 4, E = 8: 2 to 256, 1 to 8192; K = 2: 1 to 64; E = 4: 5 to 256.  This replays the
K = 3 and K = 4 calls at E = 8 in one process with the persistent compilation cache off, grasps
of a size inside each bucket (40, 200, 1500, 3000, 6000, 40000; experiments/grasp_samples.py's sphere grasps): the library's rule (one call
padded to a power of two, at least 64) against the rule 9df12b5 tried and reverted (at most
1024, larger batches in blocks of 1024), the sum of compile and run time of each, each rule in its
own process (a process keeps its compiled programs), then the largest difference of Q.

    PYTHONPATH=experiments JAX_PLATFORMS=cpu \
        XLA_FLAGS="--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true" \
        python experiments/suite_compiles/quality_blocks.py
"""

import subprocess
import sys
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np

from fsjax import quality as Q

from grasp_samples import sphere_grasps  # experiments/grasp_samples.py: PYTHONPATH=experiments

CALLS = {3: [(40, 84), (200, 5), (1500, 5), (3000, 2), (6000, 2), (40000, 1)], 4: [(200, 2), (6000, 1)]}


def _call(p, n, size, **args):
    B = p.shape[0]
    pad = np.zeros(size - B, np.int64)
    p, n = np.concatenate([p, p[pad]]), np.concatenate([n, n[pad]])
    return np.asarray(Q._l1_quality_jit(jnp.asarray(p, jnp.float32), jnp.asarray(n, jnp.float32), **args))[:B]


def power_of_two(p, n, **args):
    return _call(p, n, max(64, 1 << max(p.shape[0] - 1, 0).bit_length()), **args)


def blocked(p, n, block=1024, **args):
    if p.shape[0] <= block:
        return power_of_two(p, n, **args)
    return np.concatenate([_call(p[i:i + block], n[i:i + block], block, **args) for i in range(0, p.shape[0], block)])


def run(rule: str, out: str):
    jax.config.update("jax_enable_compilation_cache", False)
    rng = np.random.default_rng(0)
    args = dict(center=jnp.zeros(3, jnp.float32), mu=jnp.float32(0.5), radius=jnp.float32(1.0), num_edges=8,
                settings=Q.QualitySettings())
    grasps = {(K, B): sphere_grasps(rng, B, K) for K, calls in CALLS.items() for B, _ in calls}
    fn = power_of_two if rule == "power_of_two" else blocked
    results = {}
    t0 = time.perf_counter()
    for K, calls in CALLS.items():
        for B, count in calls:
            p, n = grasps[(K, B)]
            for _ in range(count):
                results[f"{K}_{B}"] = np.asarray(fn(p, n, **args))
    print(f"{rule} rule: {time.perf_counter() - t0:.1f} s", flush=True)
    np.savez(out, **results)


def main():
    if len(sys.argv) == 3:
        return run(*sys.argv[1:])
    with tempfile.TemporaryDirectory() as tmp:
        for rule in ("power_of_two", "blocked"):
            subprocess.run([sys.executable, __file__, rule, f"{tmp}/{rule}.npz"], check=True)
        with np.load(f"{tmp}/power_of_two.npz") as a, np.load(f"{tmp}/blocked.npz") as b:
            diff = max(float(np.max(np.abs(a[k] - b[k]))) for k in a.files)
            flips = sum(int(np.sum(Q.force_closed(a[k]) != Q.force_closed(b[k]))) for k in a.files)
    print(f"largest |Q difference| {diff:.2e}; force-closure verdicts that differ: {flips}")


if __name__ == "__main__":
    main()
