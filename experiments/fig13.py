"""The paper's Fig. 13: θ, Q and R along one multilevel run of Alg. 1, and ρ along one realisation.

    python experiments/fig13.py --out experiments/results          # bunny r1, 8 chains
    python experiments/fig13.py --object plane --radius r2 --out /tmp/f13
    python experiments/fig13.py --quick --out /tmp/f13            # 4 chains, maxIter 25 (CPU)

A few chains of Alg. 1 run with ``SearchSettings(trace=True)``; the curves are each chain's θ,
Q and (fast) R after every iteration, level by level from the top (the boundaries marked).
The best final hypothesis is then realised (:func:`fsjax.realisation.realise` picks the
candidate), and that candidate again, optimised, with
:func:`fsjax.realisation.realise_traced`, whose trace
is ρ = ||C_g+ - C_g*|| at every iterate of the contact optimisation (Sec. IV-D).  Writes
``fig13_<platform>.png`` and ``.json`` (device, commit, date, the curves; ``_quick`` added with
``--quick``).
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

import provenance  # experiments/provenance.py

import fsjax
from fsjax import realisation, search

ROOT = Path(__file__).resolve().parents[1]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=ROOT / "experiments" / "results")
    ap.add_argument("--quick", action="store_true", help="4 chains of maxIter 25 (unless given)")
    ap.add_argument("--object", default="bunny")
    ap.add_argument("--radius", default="r1")
    ap.add_argument("--chains", type=int, default=None, help="chains (default 8)")
    ap.add_argument("--iters", type=int, default=None, help="maxIter of Alg. 1 (default 100)")
    ap.add_argument("--mu", type=float, default=0.5)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    args.chains = args.chains or (4 if args.quick else 8)
    args.iters = args.iters or (25 if args.quick else 100)
    fsjax.enable_compilation_cache()
    problem = fsjax.prepare(args.object, radius=args.radius, mu=args.mu)
    # the problem's friction-cone edges, as search.synthesize sets them
    settings = dataclasses.replace(search.SearchSettings(max_iter=args.iters, trace=True), num_edges=problem.num_edges)
    params = search.Params.default()
    keys = jax.random.split(jax.random.PRNGKey(args.seed), args.chains)
    state, info = search.run_chains(keys, problem.data, params, settings, problem.num_fingers)
    theta, q, r = (np.asarray(x, np.float64) for x in (info.theta, info.quality, info.residual))  # (C, T)
    best = int(np.argmax(np.asarray(state.theta)))
    units = np.asarray(state.units)[best]
    pos = np.asarray(problem.data.positions[0], np.float64)[units][None]
    nrm = np.asarray(problem.data.normals[0], np.float64)[units][None]

    # Realise the best chain's hypothesis (realise picks its candidate), then replay that
    # candidate with the trace of its optimisation.
    rz = realisation.for_problem(problem)
    chosen = realisation.realise(rz, problem.manifold, pos, nrm)
    sample, perm = int(chosen["sample"][0]), chosen["perm"][0]
    traced = jax.jit(lambda a, b, c: realisation.realise_traced(rz, realisation.Candidate(a, b, c)))
    outcome, rho = traced(jnp.asarray(pos[0][perm], jnp.float32),
                          jnp.asarray(np.asarray(problem.manifold.positions)[sample], jnp.float32),
                          jnp.asarray(np.asarray(problem.manifold.joints)[sample], jnp.float32))
    rho = np.asarray(rho, np.float64)
    reason = int(outcome.reason)
    levels = settings.levels or problem.data.num_levels

    device = jax.devices()[0]
    result = dict(experiment="fig13", date=time.strftime("%Y-%m-%d"), commit=provenance.commit(),
                  device=str(getattr(device, "device_kind", device)), object=args.object, radius=args.radius,
                  mu=args.mu, chains=args.chains, max_iter=args.iters, levels=int(levels),
                  level_sizes=[int(x) for x in problem.level_sizes], best_chain=best,
                  theta=theta.tolist(), quality=q.tolist(), residual=r.tolist(),
                  realisation=dict(reason=reason, sample=sample, rho_mm=(1e3 * rho).tolist(),
                                   rho_best_mm=1e3 * float(outcome.rho)))
    args.out.mkdir(parents=True, exist_ok=True)
    stem = args.out / f"fig13_{device.platform}{'_quick' if args.quick else ''}"
    stem.with_suffix(".json").write_text(json.dumps(result, indent=1))
    plot(result, theta, q, r, rho, stem.with_suffix(".png"))
    print(f"best chain {best}: θ {theta[best, -1]:.4f}, Q {q[best, -1]:.4f}, R {r[best, -1]:.4f}; "
          f"ρ {1e3 * rho[0]:.1f} -> {1e3 * float(outcome.rho):.1f} mm, reason {reason}")
    print(f"wrote {stem.with_suffix('.png')} and .json")


def plot(result, theta, q, r, rho, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 4, figsize=(14, 3.2))
    it = np.arange(1, theta.shape[1] + 1)
    best = result["best_chain"]
    for ax, y, name in zip(axes[:3], (theta, q, r), ("θ = Q − αR", "Q (L1 quality)", "R (fast residual)")):
        for c in range(len(y)):
            ax.plot(it, y[c], lw=1.6 if c == best else 0.6, color="C0" if c == best else "0.7")
        for b in range(1, result["levels"]):
            ax.axvline(b * result["max_iter"], color="k", lw=0.5, ls=":")
        ax.set_xlabel("iteration (levels top to bottom)")
        ax.set_title(name)
    axes[3].plot(np.arange(len(rho)), 1e3 * rho, "o-")
    axes[3].set_xlabel("optimisation step")
    axes[3].set_ylabel("ρ (mm)")
    axes[3].set_title("ρ along the realisation")
    fig.suptitle(f"Fig. 13: {result['object']} {result['radius']}, {result['chains']} chains "
                 f"(best in colour), μ = {result['mu']:g}", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


if __name__ == "__main__":
    main()
