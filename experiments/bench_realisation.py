"""Benchmark of realisation (Sec. IV-D: align, open/close, contact optimisation, verdicts).

Times, on whatever JAX platform is present, after a warm-up compile:
  * the realisation kernel (steps 1-4: Kabsch, open-and-close with breakaway, optimisation,
    collision verdict) on a batch of bunny grasps, plus the paper's verdict (exact Q on the
    host, and the batched JAX Q for comparison): realisations per second;
  * the restart-rule (c) collision check the search calls: checks per second;
  * the dynamic test (MJX, vmapped) and, for reference, plain MuJoCo on one CPU thread:
    grasps per second.
The grasps are synthetic (random pad configurations of the hand, aligned onto nearby bunny
surface points): every stage runs its full fixed-size computation whatever the verdict, so
the timing does not depend on how many succeed.

Usage: python experiments/bench_realisation.py --out experiments/results [--quick]
"""

from __future__ import annotations

import argparse
import json
import time
from datetime import datetime, timezone
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import provenance  # noqa: E402  (experiments/provenance.py)
from timing import timed  # experiments/timing.py
from scipy.spatial import cKDTree

from fsjax import quality as Q
from fsjax import dynamic as D
from fsjax import realisation as R
from fsjax.grasps import REASONS, Reason
from fsjax.search import DEFAULT_MU
from fsjax.hand import barrett
from fsjax.pointcloud import load_object
from fsjax.scene import object_model


def synthetic_grasps(hand, cloud, n, seed=0):
    """Random hand configurations; their fingertips moved onto the nearest bunny points."""
    rng = np.random.default_rng(seed)
    q = hand.sample_q(rng, n)
    q[:, 1:] = rng.uniform(0.4, 1.6, size=(n, 3))
    tips = np.asarray(jax.vmap(lambda x: hand.fingertip_poses(x)[0])(jnp.asarray(q, jnp.float32)), float)
    tree = cKDTree(cloud.points)
    anchors = cloud.points[rng.integers(0, len(cloud.points), n)]
    moved = tips - tips.mean(axis=1, keepdims=True) + anchors[:, None]
    _, idx = tree.query(moved)
    return cloud.points[idx], tips, q


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="experiments/results")
    ap.add_argument("--quick", action="store_true", help="small batches for a CPU run")
    ap.add_argument("--batch", type=int, default=None, help="realisation batch (default 8 quick, 4096)")
    ap.add_argument("--dyn-batch", type=int, default=None, help="dynamic-test batch (default 8 quick, 4096)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the synthetic grasps")
    args = ap.parse_args()
    B = args.batch or (8 if args.quick else 4096)
    BD = args.dyn_batch or (8 if args.quick else 4096)
    hand = barrett()
    cloud = load_object("bunny")
    obj = object_model(cloud.points, cloud.normals, name="bunny", mu=DEFAULT_MU)
    rz = R.Realiser.build(hand, obj)
    targets, tips, q = synthetic_grasps(hand, cloud, B, seed=args.seed)
    T, P, Q0 = (jnp.asarray(x, jnp.float32) for x in (targets, tips, q))
    rows = {}

    kernel = R.make_realise_kernel(rz)
    t = time.perf_counter()
    jax.block_until_ready(kernel(T, P, Q0))
    rows["realise_compile_s"] = time.perf_counter() - t
    dt, out = timed(lambda: kernel(T, P, Q0), 2 if args.quick else 3)
    rows["realise_s"] = dt
    rows["realise_per_s"] = B / dt
    reason = np.asarray(out.reason)
    ok = reason == 0
    pos = np.asarray(out.positions, float)
    nrm = np.asarray(out.normals, float)
    nrm /= np.linalg.norm(nrm, axis=-1, keepdims=True)
    args_q = dict(center=obj.com, mu=obj.mu, radius=obj.radius)
    t = time.perf_counter()
    Q.l1_quality_exact(pos, nrm, **args_q)
    rows["exact_q_s"] = time.perf_counter() - t
    rows["exact_q_per_s"] = B / rows["exact_q_s"]
    Q.l1_quality(pos, nrm, **args_q)
    dq, _ = timed(lambda: Q.l1_quality(pos, nrm, **args_q), 3)
    rows["jax_q_per_s"] = B / dq
    rows["realise_with_exact_q_per_s"] = B / (dt + rows["exact_q_s"])
    rows["realise_with_jax_q_per_s"] = B / (dt + dq)
    rows["reasons"] = {REASONS[Reason(int(k))]: int((reason == k).sum()) for k in np.unique(reason)}
    rows["rho_init_mean_m"] = float(np.mean(np.asarray(out.rho_init)))
    rows["rho_mean_m"] = float(np.mean(np.asarray(out.rho)))

    # the same without contact optimisation (steps 1, 2, 4 only), and with the paper's
    # numerical gradient (central differences) instead of the implicit-function gradient
    import dataclasses

    # (on a subset: central differences hold 2n + 1 closures in memory per grasp)
    Bs = min(B, 512)
    rows["comparison_batch"] = Bs
    rows["rho_mean_m_implicit_subset"] = float(np.mean(np.asarray(out.rho)[:Bs]))
    Ts, Ps, Qs = T[:Bs], P[:Bs], Q0[:Bs]
    for label, change in (("no_opt", dict(opt_steps=0)), ("fd", dict(gradient="fd"))):
        rz_x = R.Realiser.build(hand, obj, dataclasses.replace(rz.settings, **change))
        kernel_x = R.make_realise_kernel(rz_x)
        d_x, out_x = timed(lambda: kernel_x(Ts, Ps, Qs), 1)
        rows[f"realise_{label}_per_s"] = Bs / d_x
        rows[f"rho_mean_m_{label}"] = float(np.mean(np.asarray(out_x.rho)))

    # gradient agreement at the aligned pose: implicit vs central differences (h = 1 mm / 0.01 rad)
    n = R._num_vars(rz)
    h = 0.1

    def grads(t, p_, q_):
        prob = R.Candidate(t, p_, q_)
        st = R.align(rz, prob)
        z = jnp.zeros(n, jnp.float32)
        c = R._closure_at(rz, prob, st, z)[1]
        g_i = jax.grad(lambda zz: R._rho2_implicit(rz, prob, st, zz, c))(z)
        e = jnp.eye(n, dtype=jnp.float32) * h
        f = jax.vmap(lambda dz: R._closure_at(rz, prob, st, dz)[0])
        g_f = (f(e) - f(-e)) / (2 * h)
        return g_i, g_f

    ng = min(B, 64)
    g_i, g_f = [np.asarray(x) for x in jax.jit(jax.vmap(grads))(T[:ng], P[:ng], Q0[:ng])]
    nz = (np.linalg.norm(g_i, axis=1) > 0) & (np.linalg.norm(g_f, axis=1) > 0)
    cos = np.sum(g_i * g_f, axis=1)[nz] / (np.linalg.norm(g_i, axis=1) * np.linalg.norm(g_f, axis=1))[nz]
    rows["grad_cosine_implicit_vs_fd_median"] = float(np.median(cos)) if cos.size else float("nan")
    rows["grad_cosine_implicit_vs_fd_p10"] = float(np.percentile(cos, 10)) if cos.size else float("nan")

    check = jax.jit(R.make_collision_check(rz))
    dc, _ = timed(lambda: check(T, P, Q0), 5)
    rows["collision_check_per_s"] = B / dc

    ds = D.DynamicScene.build(rz)
    dyn = D.make_dynamic_kernel(ds)
    sel = np.arange(BD) % B
    hp = np.asarray(out.trans, float)[sel]
    hq = R._mat_to_quat(np.asarray(out.rot, float))[sel]
    qp = np.asarray(out.qpos, float)[sel]
    st = ds.targets(qp)
    states = [hp, hq, st["qpos_pregrasp"], st["ctrl_pregrasp"], st["ctrl_grasp"], st["ctrl_squeeze"]]
    argsd = [jnp.asarray(x, jnp.float32) for x in states]
    t = time.perf_counter()
    jax.block_until_ready(dyn(*argsd))
    rows["dynamic_compile_s"] = time.perf_counter() - t
    dd, dout = timed(lambda: dyn(*argsd), 1)
    rows["dynamic_s"] = dd
    rows["dynamic_per_s"] = BD / dd
    na, ns, nh = ds.settings.steps(ds.model.opt.timestep)
    steps = na + ns + len(D.DIRECTIONS) * nh  # the six holds fork from one closing
    rows["dynamic_steps_per_grasp"] = steps
    rows["dynamic_mjx_steps_per_s"] = BD * steps / dd
    nm = min(BD, 4)
    t = time.perf_counter()
    mj = D.dynamic_test_mujoco(ds, *[x[:nm] for x in states], threads=1)
    rows["dynamic_mujoco_per_s_1thread"] = nm / (time.perf_counter() - t)
    same = D._verdict(ds.settings, np.asarray(dout[0])[:nm], np.asarray(dout[1])[:nm]) == D._verdict(ds.settings, mj[0], mj[1])
    rows["dynamic_mjx_vs_mujoco_agree"] = int(same.sum())
    rows["dynamic_compared"] = nm

    dev = jax.devices()[0]
    commit = provenance.commit()
    meta = dict(platform=dev.platform, device=str(dev.device_kind), commit=commit,
                date=datetime.now(timezone.utc).isoformat(timespec="seconds"), batch=B, dyn_batch=BD,
                spheres=obj.num_spheres, settings=str(rz.settings), dynamic=str(ds.settings),
                timestep=float(ds.model.opt.timestep), quick=args.quick)
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / f"realisation_bench_{dev.platform}.json"
    path.write_text(json.dumps({"meta": meta, "results": rows}, indent=1))
    print(f"platform {dev.platform} ({dev.device_kind}), batch {B}, dynamic batch {BD}, commit {commit}")
    for k, v in rows.items():
        print(f"  {k:34s} {v:.4g}" if isinstance(v, float) else f"  {k:34s} {v}")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
