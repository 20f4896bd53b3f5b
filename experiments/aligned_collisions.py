"""Where the aligned hand collides: the restart rule (c) of Sec. V-A, link by link.

    python experiments/aligned_collisions.py --object waschmittel --radius r2 --chains 256

One round of Alg. 1 gives the hypotheses; for every candidate hand configuration realisation
would try (``neighbours`` nearest manifold samples per finger assignment), the hand is aligned
by Kabsch as in :func:`fsjax.realisation.make_collision_check`, and the signed distance of each
of its geoms to the object's sphere model is taken.  For the hypotheses none of whose candidates
is collision free it prints which link role of the least-colliding candidate penetrates (palm,
proximal links) and how deep, and how many would pass at a looser tolerance: is rule (c) lost
to the object model's millimetres, or to hands that really pass through the object?
"""

from __future__ import annotations

import argparse
import json

import jax
import jax.numpy as jnp
import numpy as np

import fsjax
from fsjax import realisation as R
from fsjax import search
from fsjax.grasps import Reason
from fsjax.hand import MIN_CONDITION

ROLES = {R._PALM: "palm", R._PROXIMAL: "proximal links"}  # the links rule (c) checks


def geom_phi_kernel(rz: R.Realiser):
    """``phi(targets (n,K,3), tips (n,K,3), q (n,A)) -> (n, G)`` signed distances of the aligned
    hand's geoms (the collision check's own arithmetic, every geom kept) and the Kabsch ok flag."""

    def one(targets, tips, q):
        r, t, rms, cond = R.kabsch(tips, targets)
        ok = (rms <= rz.settings.align_tol) & (cond > MIN_CONDITION)
        centres_h = (rz.centres - t) @ r
        xpos, xmat, _ = R._kinematics(rz, rz.hand.qpos(q))
        phi, _ = R._geom_phi(rz, xpos, xmat, centres_h)
        return phi, ok

    return jax.jit(jax.vmap(one))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--object", default="waschmittel")
    ap.add_argument("--radius", default="r2")
    ap.add_argument("--chains", type=int, default=256)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default=None, help="write the counts here")
    args = ap.parse_args(argv)
    fsjax.enable_compilation_cache()
    problem = fsjax.prepare(args.object, radius=args.radius)
    rz = R.for_problem(problem)
    batch = search.synthesize(problem, jax.random.PRNGKey(args.seed), args.chains, max_rounds=1)
    keep = batch.reason == Reason.ACCEPTED  # passed rules (a) and (b)
    pos, nrm = np.asarray(batch.positions)[keep], np.asarray(batch.normals)[keep]
    K = rz.num_fingers
    sample, perm_id, _ = R.candidates(problem.manifold, rz.hand.symmetries, pos, nrm, rz.settings.neighbours)
    n, P = sample.shape
    perms = np.asarray(rz.hand.symmetries)[perm_id]
    targets = np.take_along_axis(pos[:, None], perms[..., None], axis=2)
    tips = np.asarray(problem.manifold.positions)[sample]
    q0 = np.asarray(problem.manifold.joints)[sample]
    phi, ok = geom_phi_kernel(rz)(jnp.asarray(targets.reshape(-1, K, 3), jnp.float32),
                                  jnp.asarray(tips.reshape(-1, K, 3), jnp.float32),
                                  jnp.asarray(q0.reshape(-1, q0.shape[-1]), jnp.float32))
    phi = np.asarray(phi).reshape(n, P, -1)
    ok = np.asarray(ok).reshape(n, P)
    others = ~np.isin(rz.geom_role, (R._PAD, R._DISTAL))
    depth = np.where(ok, -np.min(np.where(others, phi, np.inf), axis=-1), np.inf)  # penetration, m
    tol = rz.settings.contact_tol
    free = depth < tol
    # the same verdict as the library's check
    lib = np.asarray(R.make_collision_check(rz)(jnp.asarray(targets, jnp.float32), jnp.asarray(tips, jnp.float32),
                                                jnp.asarray(q0, jnp.float32)))
    agree = float(np.mean(lib == free))
    blocked = ~free.any(axis=1)
    best = np.argmin(depth, axis=1)
    bp = phi[np.arange(n), best]  # (n, G) the least-colliding candidate's geoms
    role_hit = {}
    for role, name in ROLES.items():
        hit = np.any((rz.geom_role == role)[None] & (bp < -tol), axis=1) & blocked & np.isfinite(depth[np.arange(n), best])
        role_hit[name] = int(hit.sum())
    d = 1e3 * depth[np.arange(n), best][blocked]
    d = d[np.isfinite(d)]
    out = dict(object=args.object, radius=args.radius, hypotheses=int(n), candidates=int(P),
               library_agreement=agree, blocked=int(blocked.sum()), align_failed=int((~ok.any(axis=1)).sum()),
               blocked_by_role=role_hit,
               depth_mm_of_least_colliding=dict(p10=float(np.percentile(d, 10)) if d.size else None,
                                                median=float(np.median(d)) if d.size else None,
                                                p90=float(np.percentile(d, 90)) if d.size else None),
               pass_at_tolerance_mm={str(t): int(np.sum(np.any(depth < 1e-3 * t, axis=1)))
                                     for t in (1, 2, 3, 5, 10, 20)})
    print(json.dumps(out, indent=1))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
