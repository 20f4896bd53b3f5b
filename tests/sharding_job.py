"""A small run of every batched stage (search with restarts and realisation in the final check,
then the MJX dynamic test) whose results the sharding test compares between one device and
several.  Its shapes are those of ``test_search`` and ``cases``, so the one-device run reuses
their compiles.

    XLA_FLAGS=--xla_force_host_platform_device_count=4 python tests/sharding_job.py OUT.npz

Imported by ``test_sharding.py`` for the one-device run in the test process; run as a script
in a subprocess with several host devices.
"""

from __future__ import annotations

import sys

import jax
import numpy as np

from fsjax import dynamic, realisation, reachability, search
from fsjax.hand import barrett
from fsjax.scene import ObjectSettings

from cases import BALL_SETTINGS, DYNAMIC_ROWS, make_dynamic_case

SETTINGS = search.SearchSettings(max_iter=12, max_children=16, trace=True)  # test_search's
CHAINS = 16
# the bunny as few spheres as the test ball: realisation's kernels of cases.ball serve it
BUNNY_SPHERES = ObjectSettings(num_spheres=24, max_radius=0.05)


def run() -> dict:
    problem = search.prepare("bunny", radius="r2",
                             manifold_settings=reachability.ReachabilitySettings(num_samples=20_000))
    rz = realisation.for_problem(problem, object_settings=BUNNY_SPHERES, settings=BALL_SETTINGS)
    kernels = realisation.Kernels.build(rz)
    params = search.Params.default(zeta=0.01, residual_threshold=0.2)

    def realise(p, n):
        return realisation.realise(rz, problem.manifold, p, n, kernels=kernels, chunk=4)

    batch = search.synthesize(problem, jax.random.PRNGKey(5), CHAINS, params, SETTINGS, max_rounds=2,
                              realise=realise)
    out = dict(units=batch.units, accepted=batch.accepted, reason=batch.reason, rounds=batch.rounds,
               theta=batch.theta, funnel=np.array(list(batch.stats["funnel"].values())))
    for k in ("reason", "hand_qpos", "hand_pos", "contacts", "rho"):
        out["realised_" + k] = batch.realised[k]
    rz_d, ds, b = make_dynamic_case(barrett())
    d = dynamic.dynamic_test(b, rz_d, ds, use_mjx=True, chunk=DYNAMIC_ROWS).realised
    out.update(displacement=d["displacement"], rotation=d["rotation"], dynamic_stable=d["dynamic_stable"])
    out["devices"] = np.array(jax.device_count())
    # programs of the kernels traced here rather than loaded from an export (PersistentJit)
    out["traced"] = np.array(sum(f.traced() for f in (search.run_chains, dynamic._dynamic_batch)))
    return out


if __name__ == "__main__":
    from fsjax._cache import enable_compilation_cache

    enable_compilation_cache()
    np.savez(sys.argv[1], **run())
