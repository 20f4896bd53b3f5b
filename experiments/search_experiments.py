"""The search's two experiments (issue 5): the ζ sweep, and Alg. 1 against its baselines.

    python experiments/search_experiments.py --out experiments/results            # GPU sizes
    python experiments/search_experiments.py --quick --out experiments/results    # 2-core CPU

ζ sweep: one compiled :func:`fsjax.search.sweep` (a vmap over ``Params``) runs C chains per
ζ; every chain's hypothesis goes through the exact final check (exact Q > 0, exact residual
under the threshold).  Reported per ζ: the share of chains that pass, the mean θ, and the
acceptance rate of proposals on the last level.

Baselines, with the same budget of θ evaluations per chain as Alg. 1
(``evaluations_per_chain``), on the same code paths (``init`` / ``step`` / the final check):
  * ``multilevel``: Alg. 1 (this library);
  * ``flat``: stochastic hill climbing on level 0 only, as many steps as Alg. 1 evaluates θ;
  * ``random``: uniformly random contact tuples of level 0, one evaluation each, kept if they
    pass the same final check (the sampling-based planners the paper compares against).
Reported: accepted stable grasps per θ evaluation and per second (search + check).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import provenance  # noqa: E402  (experiments/provenance.py)

import fsjax
from fsjax import search
from fsjax.grasps import Reason

ROOT = Path(__file__).resolve().parents[1]


def _timed(fn, *args):
    jax.block_until_ready(fn(*args))  # compile
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    return out, time.perf_counter() - t0


def zeta_sweep(problem, zetas, num_chains, settings, params, seed: int = 1):
    keys = jax.random.split(jax.random.PRNGKey(seed), num_chains)
    p = len(zetas)
    swept = search.Params(zeta=jnp.asarray(zetas, jnp.float32), alpha=jnp.full(p, params.alpha),
                          residual_threshold=jnp.full(p, params.residual_threshold))
    traced = dataclasses.replace(settings, trace=True)
    (state, info), seconds = _timed(
        lambda k: search.sweep(k, problem.data, swept, traced, problem.num_fingers), keys)
    rows = []
    for i, z in enumerate(zetas):
        units = np.asarray(state.units[i])
        chk = search.final_check(problem, units, params, np.asarray(state.quality[i]))
        acc = chk["reason"] == Reason.ACCEPTED
        last = np.asarray(info.accepted[i])[:, -settings.max_iter:]
        rows.append(dict(zeta=float(z), accepted=float(acc.mean()), mean_theta=float(np.mean(state.theta[i])),
                         mean_quality_accepted=float(np.mean(chk["quality"][acc])) if acc.any() else None,
                         proposal_acceptance_last_level=float(last.mean())))
        print(f"zeta {z:>8.0e}: pass {100 * acc.mean():5.1f}%  mean θ {float(np.mean(state.theta[i])):+.4f}  "
              f"proposals accepted {100 * last.mean():5.1f}%")
    return dict(chains=num_chains, seconds_all_zetas=seconds, rows=rows)


def baselines(problem, num_chains, settings, params, seed: int = 2):
    evals = search.evaluations_per_chain(settings, problem.data.num_levels)
    keys = jax.random.split(jax.random.PRNGKey(seed), num_chains)
    out = {}
    runs = {
        "multilevel": lambda k: search.run_chains(k, problem.data, params, settings, problem.num_fingers)[0],
        "flat": lambda k: search.run_flat(k, problem.data, params, evals - 1, problem.num_fingers, settings),
    }
    for name, fn in runs.items():
        state, t_search = _timed(fn, keys)
        t0 = time.perf_counter()
        chk = search.final_check(problem, np.asarray(state.units), params, np.asarray(state.quality))
        t_check = time.perf_counter() - t0
        n = int(np.sum(chk["reason"] == Reason.ACCEPTED))
        out[name] = dict(evaluations=num_chains * evals, accepted=n, search_s=t_search, check_s=t_check)
    # random sampling: the same number of θ evaluations, in blocks of chains
    rkeys = jax.random.split(jax.random.PRNGKey(seed + 1), num_chains * evals)
    block = num_chains
    fn = lambda k: search.run_random(k, problem.data, params, problem.num_fingers, settings)  # noqa: E731
    jax.block_until_ready(fn(rkeys[:block]))
    t_search = t_check = 0.0
    n = 0
    for b in range(evals):
        t0 = time.perf_counter()
        state = jax.block_until_ready(fn(rkeys[b * block:(b + 1) * block]))
        t_search += time.perf_counter() - t0
        t0 = time.perf_counter()
        chk = search.final_check(problem, np.asarray(state.units), params, np.asarray(state.quality))
        t_check += time.perf_counter() - t0
        n += int(np.sum(chk["reason"] == Reason.ACCEPTED))
    out["random"] = dict(evaluations=num_chains * evals, accepted=n, search_s=t_search, check_s=t_check)
    for name, r in out.items():
        r["accepted_per_evaluation"] = r["accepted"] / r["evaluations"]
        r["accepted_per_second"] = r["accepted"] / (r["search_s"] + r["check_s"])
        print(f"{name:>10}: {r['accepted']:>6} accepted of {r['evaluations']} θ evaluations "
              f"({r['accepted_per_evaluation']:.2e}/eval, {r['accepted_per_second']:.1f}/s; "
              f"search {r['search_s']:.2f} s, check {r['check_s']:.2f} s)")
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=ROOT / "experiments" / "results")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--object", default="bunny")
    ap.add_argument("--radius", default="r2")
    ap.add_argument("--chains", type=int, default=None)
    ap.add_argument("--seed", type=int, default=1,
                    help="key of the ζ sweep; the baselines use seed + 1 and seed + 2")
    args = ap.parse_args(argv)
    fsjax.enable_compilation_cache()
    problem = search.prepare(args.object, radius=args.radius)
    chains = args.chains or (64 if args.quick else 2048)
    settings = search.SearchSettings(max_iter=25 if args.quick else 100)
    params = search.Params.default()
    device = jax.devices()[0]
    zetas = [1e-4, 1e-3, 3e-3, 1e-2, 3e-2, 1e-1, 1.0]
    print(f"# {args.object} {args.radius}: levels {problem.level_sizes}, {chains} chains, device {device}")
    result = dict(
        experiment="search", date=time.strftime("%Y-%m-%d"), commit=provenance.commit(), platform=device.platform,
        device=str(getattr(device, "device_kind", device)), object=args.object, radius=args.radius,
        level_sizes=list(problem.level_sizes), max_iter=settings.max_iter,
        alpha=float(params.alpha), residual_threshold=float(params.residual_threshold), seed=args.seed,
        zeta_sweep=zeta_sweep(problem, zetas, chains, settings, params, args.seed),
        baselines=baselines(problem, chains // 4 if not args.quick else 16, settings, params, args.seed + 1),
    )
    args.out.mkdir(parents=True, exist_ok=True)
    name = f"search_experiments_{args.object}_{args.radius}_{device.platform}{'_quick' if args.quick else ''}.json"
    (args.out / name).write_text(json.dumps(result, indent=2))
    print(f"wrote {args.out / name}")


if __name__ == "__main__":
    main()
