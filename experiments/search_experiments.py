"""The search's two experiments (issue 5): the ζ sweep, and Alg. 1 against its baselines.

    python experiments/search_experiments.py --out experiments/results            # GPU sizes
    python experiments/search_experiments.py --quick --out experiments/results    # 2-core CPU

ζ sweep: one call of :func:`fsjax.search.sweep` (every ζ's C chains in one run_chains) runs C
chains per ζ; every chain's hypothesis goes through the exact final check (exact Q > 0, exact residual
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
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import provenance  # noqa: E402  (experiments/provenance.py)
from timing import timed  # experiments/timing.py

import fsjax
from fsjax import dynamic, realisation, search
from fsjax.fingertip import NoUnitsError
from fsjax.grasps import GraspBatch, Reason

ROOT = Path(__file__).resolve().parents[1]


def zeta_sweep(problem, zetas, num_chains, settings, params, seed: int = 1):
    keys = jax.random.split(jax.random.PRNGKey(seed), num_chains)
    p = len(zetas)
    swept = search.Params(zeta=jnp.asarray(zetas, jnp.float32), alpha=jnp.full(p, params.alpha),
                          residual_threshold=jnp.full(p, params.residual_threshold), beta=jnp.full(p, params.beta))
    traced = dataclasses.replace(settings, trace=True)
    seconds, (state, info) = timed(lambda: search.sweep(keys, problem.data, swept, traced, problem.num_fingers), 1)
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
        t_search, state = timed(lambda: fn(keys), 1)
        t0 = time.perf_counter()
        chk = search.final_check(problem, np.asarray(state.units), params, np.asarray(state.quality))
        t_check = time.perf_counter() - t0
        ok = chk["reason"] == Reason.ACCEPTED
        out[name] = dict(evaluations=num_chains * evals, accepted=int(ok.sum()), search_s=t_search, check_s=t_check,
                         units=np.asarray(state.units)[ok])
    # random sampling: the same number of θ evaluations, in blocks of chains
    rkeys = jax.random.split(jax.random.PRNGKey(seed + 1), num_chains * evals)
    block = num_chains
    fn = lambda k: search.run_random(k, problem.data, params, problem.num_fingers, settings)  # noqa: E731
    jax.block_until_ready(fn(rkeys[:block]))
    t_search = t_check = 0.0
    found = []
    for b in range(evals):
        t0 = time.perf_counter()
        state = jax.block_until_ready(fn(rkeys[b * block:(b + 1) * block]))
        t_search += time.perf_counter() - t0
        t0 = time.perf_counter()
        chk = search.final_check(problem, np.asarray(state.units), params, np.asarray(state.quality))
        t_check += time.perf_counter() - t0
        found.append(np.asarray(state.units)[chk["reason"] == Reason.ACCEPTED])
    units = np.concatenate(found)
    out["random"] = dict(evaluations=num_chains * evals, accepted=len(units), search_s=t_search, check_s=t_check,
                         units=units)
    for name, r in out.items():
        r["accepted_per_evaluation"] = r["accepted"] / r["evaluations"]
        r["accepted_per_second"] = r["accepted"] / (r["search_s"] + r["check_s"])
        print(f"{name:>10}: {r['accepted']:>6} accepted of {r['evaluations']} θ evaluations "
              f"({r['accepted_per_evaluation']:.2e}/eval, {r['accepted_per_second']:.1f}/s; "
              f"search {r['search_s']:.2f} s, check {r['check_s']:.2f} s)")
    return out


def holds(problem, found: dict, *, max_realise: int = 2048) -> dict:
    """The baselines' accepted hypotheses counted in grasps that hold: realised as
    :func:`fsjax.synthesize` realises them (``THROUGHPUT_SETTINGS``: pads only, force closed,
    bearing the load) and then the dynamic test (MJX on an accelerator, MuJoCo on a CPU).

    ``found``: :func:`baselines`' result (accepted level-0 ``units`` per method).  A method
    with more than ``max_realise`` accepted hypotheses has an even spread of that many
    realised, and its held count is estimated from their share (``realised_sample``).
    Reported per method: hypotheses, realised and held counts, held per 1,000 θ evaluations,
    held per second of the whole path (search, check, realisation, dynamic test) and the
    distinct held grasps (unit sets).
    """
    rz = realisation.for_problem(problem, settings=realisation.THROUGHPUT_SETTINGS)
    kernels = realisation.Kernels.build(rz)
    ds = dynamic.DynamicScene.build(rz, None, dynamic.DynamicSettings())
    use_mjx = jax.default_backend() != "cpu"
    pos0 = np.asarray(problem.data.positions[0], np.float64)
    nrm0 = np.asarray(problem.data.normals[0], np.float64)
    out = {}
    for name, r in found.items():
        units = np.asarray(r["units"]).reshape(-1, problem.num_fingers)
        n = len(units)
        pick = np.arange(n) if n <= max_realise else np.linspace(0, n - 1, max_realise).astype(int)
        row = dict(evaluations=r["evaluations"], hypotheses=n, realised_sample=int(pick.size))
        t_realise = t_dynamic = 0.0
        held_units = np.zeros((0, problem.num_fingers), np.int64)
        realised_ok = held = 0
        if pick.size:
            u = units[pick]
            t0 = time.perf_counter()
            batch = realisation.realise_batch(_batch_of(problem, u, pos0[u], nrm0[u]), rz, problem.manifold,
                                              kernels=kernels)
            t_realise = time.perf_counter() - t0
            realised_ok = int(np.sum(batch.realised["reason"] == Reason.ACCEPTED))
            t0 = time.perf_counter()
            tested = dynamic.dynamic_test(batch, rz, ds, use_mjx=use_mjx).realised
            t_dynamic = time.perf_counter() - t0
            stable = np.asarray(tested["dynamic_stable"], bool)
            held = int(stable.sum())
            held_units = np.sort(u[stable], axis=1)
        scale = n / max(pick.size, 1)
        seconds = r["search_s"] + r["check_s"] + scale * (t_realise + t_dynamic)
        row.update(realised=realised_ok, held=held, held_estimate=held * scale,
                   held_share_of_hypotheses=held / pick.size if pick.size else None,
                   held_per_1000_evaluations=1e3 * held * scale / r["evaluations"],
                   held_per_second=held * scale / seconds if seconds > 0 else 0.0,
                   distinct_held=int(len(np.unique(held_units, axis=0))) if held else 0,
                   search_s=r["search_s"], check_s=r["check_s"], realise_s=t_realise, dynamic_s=t_dynamic)
        out[name] = row
        print(f"{name:>10}: {n:>6} hypotheses, {realised_ok}/{pick.size} realised, {held} held "
              f"({row['held_per_1000_evaluations']:.2f} per 1,000 evaluations, {row['held_per_second']:.2f}/s, "
              f"{row['distinct_held']} distinct)", flush=True)
    return out


def _batch_of(problem, units, positions, normals) -> GraspBatch:
    """The final check's accepted hypotheses as a batch for realisation."""
    C = len(units)
    nan = np.full(C, np.nan)
    return GraspBatch(units=units.astype(np.int32), positions=positions, normals=normals, quality=nan,
                      residual=nan.copy(), theta=nan.copy(), sample=np.zeros(C, np.int32),
                      joints=np.zeros((C, problem.hand.num_actuated)), accepted=np.ones(C, bool),
                      rounds=np.ones(C, np.int32), reason=np.zeros(C, np.int8),
                      object_name=getattr(problem.cloud, "name", ""), mu=problem.mu)


def ablation(objects, radius: str, num_chains: int, settings, params, seed: int) -> dict:
    """Alg. 1 against flat hill climbing and random sampling on every object, in grasps that hold."""
    rows = {}
    for obj in objects:
        print(f"# ablation: {obj} {radius}, {num_chains} chains per method", flush=True)
        try:
            problem = search.prepare(obj, radius=radius)
        except NoUnitsError as error:
            rows[obj] = dict(note=str(error))
            print(f"  {error}")
            continue
        t0 = time.perf_counter()
        found = baselines(problem, num_chains, settings, params, seed)
        rows[obj] = dict(units=len(problem.space), holds=holds(problem, found),
                         wall_s=time.perf_counter() - t0)
    return rows


def plot_ablation(rows: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    objects = [o for o, r in rows.items() if "holds" in r]
    methods = ("multilevel", "flat", "random")
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.6))
    width = 0.27
    for j, m in enumerate(methods):
        x = np.arange(len(objects)) + (j - 1) * width
        axes[0].bar(x, [rows[o]["holds"][m]["held_per_1000_evaluations"] for o in objects], width, label=m)
        axes[1].bar(x, [100 * (rows[o]["holds"][m]["held_share_of_hypotheses"] or 0) for o in objects], width, label=m)
    for ax, title in zip(axes, ("grasps that hold per 1,000 θ evaluations", "share of accepted hypotheses that hold (%)")):
        ax.set_xticks(np.arange(len(objects)), objects, rotation=20)
        ax.set_title(title, fontsize=10)
    axes[0].legend(fontsize=8)
    provenance.save_figure(fig, path)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=ROOT / "experiments" / "results")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--object", default="bunny")
    ap.add_argument("--radius", default="r2")
    ap.add_argument("--chains", type=int, default=None)
    ap.add_argument("--ablation", action="store_true",
                    help="the baselines on every object, counted in grasps that hold (no ζ sweep)")
    ap.add_argument("--seed", type=int, default=1,
                    help="key of the ζ sweep; the baselines use seed + 1 and seed + 2")
    args = ap.parse_args(argv)
    fsjax.enable_compilation_cache()
    settings = search.SearchSettings(max_iter=25 if args.quick else 100)
    params = search.Params.default()
    device = jax.devices()[0]
    result = dict(date=time.strftime("%Y-%m-%d"), commit=provenance.commit(), platform=device.platform,
                  device=str(getattr(device, "device_kind", device)), radius=args.radius, max_iter=settings.max_iter,
                  alpha=float(params.alpha), residual_threshold=float(params.residual_threshold), seed=args.seed)
    suffix = f"{args.radius}_{device.platform}{'_quick' if args.quick else ''}"
    if args.ablation:
        chains = args.chains or (64 if args.quick else 1024)
        rows = ablation(fsjax.OBJECTS, args.radius, chains, settings, params, args.seed + 1)
        for r in rows.values():  # the unit tuples stay out of the record
            for h in r.get("holds", {}).values():
                h.pop("units", None)
        result.update(experiment="search_ablation_holds", chains_per_method=chains, rows=rows)
        provenance.write_json(args.out, f"search_ablation_holds_{suffix}.json", result)
        plot_ablation(rows, args.out / f"search_ablation_holds_{suffix}.png")
        return
    problem = search.prepare(args.object, radius=args.radius)
    chains = args.chains or (64 if args.quick else 2048)
    zetas = [1e-4, 1e-3, 3e-3, 1e-2, 3e-2, 1e-1, 1.0]
    print(f"# {args.object} {args.radius}: levels {problem.level_sizes}, {chains} chains, device {device}")
    base = baselines(problem, chains // 4 if not args.quick else 16, settings, params, args.seed + 1)
    for r in base.values():
        r.pop("units")
    result.update(experiment="search", object=args.object, level_sizes=list(problem.level_sizes),
                  zeta_sweep=zeta_sweep(problem, zetas, chains, settings, params, args.seed), baselines=base)
    provenance.write_json(args.out, f"search_experiments_{args.object}_{suffix}.json", result)


if __name__ == "__main__":
    main()
