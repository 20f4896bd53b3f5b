"""Sweeps of η, ζ, α and maxIter, counted in grasps that hold (issue 16).

    python experiments/sweeps.py --out experiments/results                 # 128 chains, 10 rounds
    python experiments/sweeps.py --quick --out /tmp/sweeps                 # 16 chains, 2 rounds (CPU)

One object and radius (default the Waschmittel at r2, the Fig. 6 row furthest from the paper's
rounds). Each grid value runs the whole Fig. 6 pipeline once
(:func:`fsjax.evaluation.run_pipeline`: Alg. 1 with restarts, realisation in the final check,
the dynamic test of every accepted grasp), every other parameter at its default and the same
keys. The grid is one parameter at a time around the defaults:
  * η of Eq. (4), the hierarchy's weight of normals against positions (the hierarchy is rebuilt);
  * ζ of Eq. (6) and α of θ (``search.Params``);
  * maxIter of Alg. 1 (each value is another compiled search).

Reported per value: accepted chains, mean rounds, Stable % and the share that holds. Also held
grasps per second of the row's search, check, realisation and dynamic test, with every compile
done beforehand, and the funnel.
ζ and α alone sweep in one compiled call without restarts (``search.sweep``,
``notebooks/sweeps.ipynb``); here every value gets the restarts and the realisation that decide
what holds. Writes ``sweeps_OBJ_R_PLATFORM[_quick].{json,csv,png}`` with device, commit and date.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import time
from pathlib import Path

import jax
import numpy as np

import provenance  # experiments/provenance.py

import fsjax
from fsjax import evaluation, search

ROOT = Path(__file__).resolve().parents[1]
COLUMNS = ("parameter", "value", "default", "chains", "accepted", "rounds", "stable_pct", "dynamic_pct",
           "held", "held_per_s", "seconds")


@dataclasses.dataclass(frozen=True)
class SweepSettings:
    """The grid and the sizes (each grid value is one Fig. 6 row of ``chains`` chains)."""

    object: str = "waschmittel"
    radius: str = "r2"
    mu: float = search.DEFAULT_MU
    chains: int = 128
    max_rounds: int = 10
    max_iter: int = 100  # the paper's maxIter, the default of every row but maxIter's own
    eta: float = 1.0  # the paper's η
    etas: tuple = (0.25, 0.5, 1.0, 2.0, 3.0)
    zetas: tuple = (1e-3, 3e-3, 1e-2, 3e-2)
    alphas: tuple = (0.0, 2.0, 5.0, 10.0)
    max_iters: tuple = (25, 50, 100, 200)
    pad_units: int = 8192  # one hierarchy width for every η (one search compile per maxIter)
    memo_tuples: int = 20 ** 3  # the top level tabulated, as in fig6.py
    seed: int = 0


QUICK = SweepSettings(chains=16, max_rounds=2, max_iter=20, etas=(1.0, 3.0), zetas=(3e-3, 3e-2), alphas=(0.0, 5.0),
                      max_iters=(10, 20), pad_units=2048)


def grid(s: SweepSettings) -> list[tuple[str, float]]:
    """(parameter, value) rows: the defaults' row first, then each parameter's other values."""
    d = search.Params.default()
    defaults = dict(eta=s.eta, zeta=float(d.zeta), alpha=float(d.alpha), max_iter=s.max_iter)
    rows = [("default", 0.0)]
    for name, values in (("eta", s.etas), ("zeta", s.zetas), ("alpha", s.alphas), ("max_iter", s.max_iters)):
        rows += [(name, float(v)) for v in values if not np.isclose(v, defaults[name])]
    return rows


def _warm(problem, settings: search.SearchSettings, params, chains: int) -> None:
    """Compile (or load) the search at this shape, so that the row's times are the run's."""
    keys = jax.random.split(jax.random.PRNGKey(12345), chains)
    jax.block_until_ready(search.run_chains(keys, problem.data, params, settings, problem.num_fingers)[0].units)


def run_row(s: SweepSettings, name: str, value: float, problems: dict) -> dict:
    eta = value if name == "eta" else s.eta
    if eta not in problems:
        problems[eta] = search.prepare(s.object, radius=s.radius, mu=s.mu, eta=eta, memo_tuples=s.memo_tuples,
                                       pad_units=s.pad_units)
    problem = problems[eta]
    params = search.Params.default(**({name: value} if name in ("zeta", "alpha") else {}))
    settings = search.SearchSettings(max_iter=int(value) if name == "max_iter" else s.max_iter)
    _warm(problem, settings, params, s.chains)
    res = evaluation.run_pipeline(problem, jax.random.PRNGKey(s.seed), s.chains, params=params, settings=settings,
                                  max_rounds=s.max_rounds)
    fig = evaluation.fig6_row(res)
    seconds = sum(res.times.get(k, 0.0) for k in ("search", "final_check", "realise", "dynamic"))
    held = int(fig["funnel"].get("dynamic", 0))
    row = dict(parameter=name, value=value, default=name == "default", chains=s.chains, accepted=fig["accepted"],
               rounds=fig["rounds"], stable_pct=fig["stable_pct"], dynamic_pct=fig["dynamic_pct"], held=held,
               held_per_s=held / seconds if seconds > 0 else 0.0, seconds=seconds, funnel=fig["funnel"],
               paper_check=fig.get("paper_check"), units=len(problem.space), eta=eta, zeta=float(params.zeta),
               alpha=float(params.alpha), max_iter=settings.max_iter)
    print({k: row[k] for k in COLUMNS}, flush=True)
    return row


def plot(rows: list[dict], s: SweepSettings, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    base = next(r for r in rows if r["parameter"] == "default")
    fig, axes = plt.subplots(2, 4, figsize=(13, 5.5))
    for j, name in enumerate(("eta", "zeta", "alpha", "max_iter")):
        pts = sorted([(r[name], r) for r in rows if r["parameter"] in (name, "default")], key=lambda t: t[0])
        x = [p[0] for p in pts]
        for i, (key, label) in enumerate((("rounds", "mean rounds"), ("dynamic_pct", "held % of accepted"))):
            ax = axes[i, j]
            ax.plot(x, [p[1][key] for p in pts], "o-")
            ax.plot([base[name]], [base[key]], "r*", ms=12)
            if name == "zeta":
                ax.set_xscale("log")
            ax.set_xlabel({"eta": "η", "zeta": "ζ", "alpha": "α (per m)", "max_iter": "maxIter"}[name])
            ax.set_ylabel(label)
    fig.suptitle(f"{s.object} {s.radius}, {s.chains} chains, up to {s.max_rounds} rounds (red: the defaults)")
    provenance.save_figure(fig, path, dpi=110)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=ROOT / "experiments" / "results")
    ap.add_argument("--quick", action="store_true", help="small sizes for the CPU")
    ap.add_argument("--case", default=None, help="object:radius (default waschmittel:r2)")
    ap.add_argument("--chains", type=int, default=None)
    ap.add_argument("--seed", type=int, default=None, help="seed of the search's keys (default 0)")
    args = ap.parse_args(argv)
    s = QUICK if args.quick else SweepSettings()
    if args.case:
        obj, radius = args.case.split(":")
        s = dataclasses.replace(s, object=obj, radius=radius)
    if args.chains:
        s = dataclasses.replace(s, chains=args.chains)
    if args.seed is not None:
        s = dataclasses.replace(s, seed=args.seed)
    fsjax.enable_compilation_cache()
    device = jax.devices()[0]
    result = dict(experiment="sweeps", date=time.strftime("%Y-%m-%d"), commit=provenance.commit(),
                  device=str(getattr(device, "device_kind", device)), platform=device.platform,
                  settings=dataclasses.asdict(s), rows=[])
    stem = f"sweeps_{s.object}_{s.radius}_{device.platform}{'_quick' if args.quick else ''}"
    problems = {}
    args.out.mkdir(parents=True, exist_ok=True)
    for name, value in grid(s):
        result["rows"].append(run_row(s, name, value, problems))
        provenance.write_json(args.out, f"{stem}.json", result)  # a cut-short run keeps its rows
    with open(args.out / f"{stem}.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=COLUMNS, extrasaction="ignore")
        w.writeheader()
        for r in result["rows"]:
            w.writerow({k: (f"{v:.4g}" if isinstance(v, float) else v) for k, v in r.items() if k in COLUMNS})
    plot(result["rows"], s, args.out / f"{stem}.png")


if __name__ == "__main__":
    main()
