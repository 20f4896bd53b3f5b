"""The paper's Fig. 6 on its six objects at r1 and r2: accepted, Stable %, Dynamic %, Rounds.

    python experiments/fig6.py --out experiments/results                 # the full sizes (GPU)
    python experiments/fig6.py --quick --out /tmp/fig6                   # small sizes (CPU)
    python experiments/fig6.py --mu 1.0 --cases bunny:r1,cup:r2          # some rows, another μ
    python experiments/fig6.py --table experiments/results/fig6.json     # the README's table
    python experiments/fig6.py --merge A/fig6.json B/fig6.json --out DIR  # rows of several runs

For every (object, radius, μ) :func:`fsjax.evaluation.run_pipeline` runs C chains of Alg. 1
with up to ``max_rounds`` restarts, realisation in the final check (so an accepted grasp is a
realised, force-closed one) and the dynamic test of every accepted grasp in MJX; a sample of
them is then replayed from the saved batch in plain MuJoCo and the verdicts compared.  Rows
are appended to ``fig6.csv`` and ``fig6.json`` (device, commit, date, funnel, times) as they
finish, so a run cut short keeps what it measured.  An object with no fingertip units, or one
the hand cannot hold at all, gets a row that says so.  All problems are padded to one
hierarchy width and tabulate only the top level, so one search compile serves every row.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import dataclasses
import json
import os
import tempfile
import time
from pathlib import Path

import jax
import numpy as np

import provenance  # experiments/provenance.py

import fsjax
from fsjax import dynamic, evaluation, realisation, search
from fsjax.fingertip import NoUnitsError

ROOT = Path(__file__).resolve().parents[1]
CSV_COLUMNS = ("object", "radius", "units", "chains", "accepted", "stable_pct", "dynamic_pct", "rounds",
               "time_per_round_s", "mu", "dynamic_tested", "replay_agree_pct", "note", "device", "commit")
# Fig. 6 of the paper: (object, radius) -> (units, Stable %, Rounds, Time/Round s).
PAPER = {("bunny", "r1"): (3276, 98, 1.73, 13.08), ("bunny", "r2"): (293, 100, 1.64, 6.03),
         ("plane", "r1"): (579, 75, 3.16, 8.35), ("plane", "r2"): (96, 89, 3.98, 5.97),
         ("waschmittel", "r1"): (4236, 95, 1.51, 17.25), ("waschmittel", "r2"): (644, 95, 1.22, 9.13),
         ("cup", "r1"): (3068, 98, 1.42, 13.00), ("cup", "r2"): (730, 97, 1.51, 8.19),
         ("spoon", "r1"): (91, 88, 1.83, 8.22), ("spoon", "r2"): (49, 91, 1.91, 3.31),
         ("milk_box", "r1"): (3936, 100, 2.69, 13.68), ("milk_box", "r2"): (842, 100, 3.73, 9.98)}


@dataclasses.dataclass(frozen=True)
class Fig6Settings:
    """The experiment's sizes (the paper: 100 runs per row, here the chains of one batch)."""

    chains: int = 1024
    max_rounds: int = 10  # the budget of restarts
    max_iter: int = 100  # maxIter of Alg. 1
    pad_units: int = 8192  # one hierarchy width for every object (one search compile)
    memo_tuples: int = 20 ** 3  # the top level only, the same table shape for every object
    replay: int = 64  # accepted grasps per row replayed in plain MuJoCo
    processes: int = 8  # plain-MuJoCo replay workers
    dynamic_sample: int | None = None  # dynamic test on this many accepted grasps (None: all)
    seed: int = 0
    # realisation's candidates per hypothesis: nearest samples per finger assignment, realised
    # (None: RealisationSettings' defaults)
    neighbours: int | None = None
    realised: int | None = None
    beta: float | None = None  # β of θ's penetration term (None: Params.default's)
    alpha: float | None = None  # α of θ's reachability term (None: Params.default's)
    settle_limit: float | None = None  # m, realisation's settle check (0: off; None: RealisationSettings')
    tiers: int | None = None  # realisation's candidate tiers (None: RealisationSettings')


QUICK = Fig6Settings(chains=16, max_rounds=2, max_iter=20, pad_units=2048, replay=4, processes=1)


def run_row(obj: str, radius: str, mu: float, s: Fig6Settings, save: Path | None = None) -> dict:
    """One row: the pipeline, the paper's statistics, the funnel and the replay agreement;
    with ``save``, the row's batch is saved in a folder under it."""
    t0 = time.perf_counter()
    row = dict(object=obj, radius=radius, mu=mu, chains=s.chains, note="")
    try:
        problem = search.prepare(obj, radius=radius, mu=mu, memo_tuples=s.memo_tuples, pad_units=s.pad_units)
    except NoUnitsError as error:
        return dict(row, units=0, accepted=0, note=str(error), wall_s=time.perf_counter() - t0)
    units = len(problem.space)
    settings = search.SearchSettings(max_iter=s.max_iter)
    width = {k: v for k, v in dict(neighbours=s.neighbours, realised=s.realised,
                                   settle_limit=s.settle_limit, tiers=s.tiers).items() if v is not None}
    rsettings = dataclasses.replace(realisation.RealisationSettings(), **width)
    terms = {k: v for k, v in dict(alpha=s.alpha, beta=s.beta).items() if v is not None}
    params = search.Params.default(**terms) if terms else None
    res = evaluation.run_pipeline(problem, jax.random.PRNGKey(s.seed), s.chains, params=params, settings=settings,
                                  max_rounds=s.max_rounds, progress=True, dynamic_sample=s.dynamic_sample,
                                  realisation_settings=rsettings)
    fig = evaluation.fig6_row(res)
    b = res.batch
    row.update(units=units, accepted=fig["accepted"], stable_pct=fig["stable_pct"], dynamic_pct=fig["dynamic_pct"],
               rounds=fig["rounds"], time_per_round_s=fig["time_per_round_batch_s"], funnel=fig["funnel"],
               times=fig["times"], paper_check=fig.get("paper_check"), note=b.stats.get("message", "") or ("fewer than 20 units" if units < 20 else ""))
    row["dynamic_tested"] = fig["dynamic_tested"]
    saved = None if save is None else b.save(save / f"{obj}_{radius}_mu{mu:g}")
    acc = np.flatnonzero(b.accepted)
    tested = acc[np.isfinite(b.realised["displacement"][acc])] if "displacement" in (b.realised or {}) else acc[:0]
    if tested.size:
        pick = tested[np.linspace(0, tested.size - 1, min(s.replay, tested.size)).astype(int)]
        # the replay reads a saved batch: the one --save wrote, else a temporary copy
        with contextlib.nullcontext(saved) if saved else tempfile.TemporaryDirectory() as folder:
            if not saved:
                b.save(folder)
            _, _, stable = dynamic.replay(folder, rows=pick, processes=s.processes)
        mjx_stable = np.asarray(b.realised["dynamic_stable"])[pick]
        row.update(replay_agree_pct=100.0 * float(np.mean(stable[pick] == mjx_stable)), replayed=int(pick.size),
                   replay_dynamic_pct=100.0 * float(np.mean(stable[pick])))
        r = b.realised
        row["median"] = dict(residual_mm=1e3 * float(np.median(b.residual[acc])),
                             rho_mm=1e3 * float(np.nanmedian(r["rho"][acc])),
                             quality_planned=float(np.nanmedian(b.quality[acc])),
                             quality_realised=float(np.nanmedian(r["quality"][acc])),
                             settle_mm=1e3 * float(np.nanmedian(r["settle_shift"][acc])),
                             unique_grasps=int(len(np.unique(np.round(r["hand_pos"][acc], 5), axis=0))))
    row["wall_s"] = time.perf_counter() - t0
    return row


def table(result: dict, mu: float) -> str:
    """The README's table of a fig6 JSON at one μ: ours beside the paper's, each of the issue's
    targets (accepted >= 95 % of chains, Stable >= 95 %, Dynamic >= 90 %, rounds at or below the
    paper's) marked where missed."""
    lines = ["| object | r | units (paper) | accepted / chains | Stable % (paper) | Dynamic % (tested) | "
             "Rounds (paper) | s / round: batch, per chain (paper, one run) | missed |",
             "|---|---|---|---|---|---|---|---|---|"]
    order = {(o, r): i for i, (o, r) in enumerate(PAPER)}
    rows = sorted((r for r in result["rows"] if abs(r["mu"] - mu) < 1e-9),
                  key=lambda r: order.get((r["object"], r["radius"]), 99))
    for r in rows:
        units, stable, rounds, seconds = PAPER.get((r["object"], r["radius"]), (None,) * 4)
        acc, chains = r.get("accepted", 0), r["chains"]
        missed = []
        if acc < 0.95 * chains:
            missed.append("accepted")
        if not acc:
            lines.append(f"| {r['object']} | {r['radius']} | {r.get('units', 0)} ({units}) | 0 / {chains} | – ({stable}) "
                         f"| – | – ({rounds}) | – ({seconds}) | {r.get('note') or 'accepted'} |")
            continue
        if r["stable_pct"] < 95:
            missed.append("stable")
        if not r["dynamic_pct"] >= 90:
            missed.append("dynamic")
        if rounds is not None and r["rounds"] > rounds:
            missed.append("rounds")
        lines.append(f"| {r['object']} | {r['radius']} | {r['units']} ({units}) | {acc} / {chains} | "
                     f"{r['stable_pct']:.0f} ({stable}) | {r['dynamic_pct']:.1f} ({r.get('dynamic_tested', acc)}) | "
                     f"{r['rounds']:.2f} ({rounds}) | {r['time_per_round_s']:.1f}, {r['time_per_round_s'] / chains:.3f} ({seconds}) | "
                     f"{', '.join(missed) or '–'} |")
    lines += ["", "| object | r | hypotheses (all rounds) | force closed | reachable | aligned hand free | realised, pads "
              "only | realised force closed | bears the load | stays put while closing = accepted | held |",
              "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        f = r.get("funnel")
        if not f:
            continue
        stages = ("hypotheses", "force_closed", "reachable", "collision_free", "realised", "realised_force_closed",
                  "load_bearing", "settled")
        lines.append(f"| {r['object']} | {r['radius']} | " + " | ".join(str(f.get(k, "–")) for k in stages)
                     + f" | {f.get('dynamic', '–')} of {r.get('dynamic_tested', '–')} |")
    checked = [r for r in rows if r.get("paper_check")]
    if checked:
        lines += ["", "| object | r | passed (a)-(c) / chains | Stable % of them (paper) | Rounds to (a)-(c) (paper) |",
                  "|---|---|---|---|---|"]
        for r in checked:
            p = r["paper_check"]
            _, stable, rounds, _ = PAPER.get((r["object"], r["radius"]), (None,) * 4)
            lines.append(f"| {r['object']} | {r['radius']} | {p['chains']} / {r['chains']} | {p['stable_pct']:.1f} "
                         f"({stable}) | {p['rounds']:.2f} ({rounds}) |")
    return "\n".join(lines)


def _key(row: dict) -> tuple:
    return row["object"], row["radius"], row["mu"]


def merge(results: list[dict]) -> dict:
    """The rows of several fig6 results, a later result's row replacing an earlier one's of the
    same (object, radius, μ), in the paper's object order; each row keeps its own device, commit
    and date (a row without them takes its file's), the merged record lists the files' settings."""
    rows = {}
    for res in results:
        for row in res["rows"]:
            row = dict(row)
            for k in ("device", "commit", "date"):
                row.setdefault(k, res.get(k))
            row.setdefault("settings", res.get("settings"))
            rows[_key(row)] = row
    order = {(o, r): i for i, (o, r) in enumerate(PAPER)}
    ordered = sorted(rows.values(), key=lambda r: (r["mu"], order.get((r["object"], r["radius"]), 99)))
    return dict(experiment="fig6", merged=True, date=time.strftime("%Y-%m-%d"),
                commits=sorted({str(r["commit"]) for r in ordered}), devices=sorted({str(r["device"]) for r in ordered}),
                paper={f"{o}:{r}": v for (o, r), v in PAPER.items()}, rows=ordered)


def write(result: dict, json_path: Path, csv_path: Path) -> None:
    """``result`` as JSON and its rows' CSV_COLUMNS as CSV (floats to 4 significant digits)."""
    json_path.write_text(json.dumps(result, indent=1, default=float))
    with open(csv_path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=CSV_COLUMNS, extrasaction="ignore")
        w.writeheader()
        for r in result["rows"]:
            w.writerow({k: (f"{v:.4g}" if isinstance(v, float) else v) for k, v in r.items() if k in CSV_COLUMNS})


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=ROOT / "experiments" / "results")
    ap.add_argument("--quick", action="store_true", help="small sizes for the CPU")
    ap.add_argument("--mu", type=float, nargs="+", default=[search.DEFAULT_MU, 1.0])
    ap.add_argument("--cases", default=None, help="object:radius,... (default: all twelve)")
    ap.add_argument("--chains", type=int, default=None)
    ap.add_argument("--dynamic-sample", type=int, default=None,
                    help="run the dynamic test on this many accepted grasps per row, spread evenly")
    ap.add_argument("--seed", type=int, default=None, help="seed of the search's keys (default 0)")
    ap.add_argument("--candidates", default=None, metavar="NB:M",
                    help="realisation's candidates: NB nearest samples per finger assignment, M realised "
                         "(written to fig6_candNBxM.*)")
    ap.add_argument("--beta", type=float, default=None,
                    help="β of θ's penetration term (0: the paper's θ; written to fig6_betaB.*)")
    ap.add_argument("--alpha", type=float, default=None,
                    help="α of θ's reachability term, per metre (written to fig6_alphaA.*)")
    ap.add_argument("--settle-limit", type=float, default=None,
                    help="m the free object may move while the hand closes (0: no settle check; "
                         "written to fig6_settleL.*)")
    ap.add_argument("--tiers", type=int, default=None,
                    help="realisation's candidate tiers (written to fig6_tiersT.*)")
    ap.add_argument("--save", type=Path, default=None,
                    help="save each row's batch under this folder (OBJECT_RADIUS_muMU/grasps.npz, scene)")
    ap.add_argument("--table", type=Path, default=None,
                    help="print the markdown table of this fig6 JSON at the first --mu, run nothing")
    ap.add_argument("--merge", type=Path, nargs="+", default=None, metavar="JSON",
                    help="join the rows of these fig6 JSONs (a later file's row replaces an earlier one's of "
                         "the same object, radius and μ) into --out's fig6.json and fig6.csv, run nothing")
    args = ap.parse_args(argv)
    if args.table:
        print(table(json.loads(args.table.read_text()), float(args.mu[0])))
        return
    if args.merge:
        merged = merge([json.loads(p.read_text()) for p in args.merge])
        args.out.mkdir(parents=True, exist_ok=True)
        write(merged, args.out / "fig6.json", args.out / "fig6.csv")
        print(f"wrote {len(merged['rows'])} rows to {args.out / 'fig6.csv'} and {args.out / 'fig6.json'}")
        return
    fsjax.enable_compilation_cache()
    s = QUICK if args.quick else Fig6Settings()
    if args.chains:
        s = dataclasses.replace(s, chains=args.chains)
    if args.dynamic_sample:
        s = dataclasses.replace(s, dynamic_sample=args.dynamic_sample)
    if args.seed is not None:
        s = dataclasses.replace(s, seed=args.seed)
    if args.candidates:
        nb, m = (int(v) for v in args.candidates.split(":"))
        if nb < 1 or m < 1:
            raise ValueError(f"--candidates needs NB, M >= 1, got {args.candidates}")
        s = dataclasses.replace(s, neighbours=nb, realised=m)
    if args.beta is not None:
        s = dataclasses.replace(s, beta=args.beta)
    if args.alpha is not None:
        s = dataclasses.replace(s, alpha=args.alpha)
    if args.settle_limit is not None:
        s = dataclasses.replace(s, settle_limit=args.settle_limit)
    if args.tiers is not None:
        s = dataclasses.replace(s, tiers=args.tiers)
    cases = ([tuple(c.split(":")) for c in args.cases.split(",")] if args.cases
             else [(o, r) for o in fsjax.OBJECTS for r in ("r1", "r2")])
    device = jax.devices()[0]
    args.out.mkdir(parents=True, exist_ok=True)
    stem = ("fig6" + ("_quick" if args.quick else "") + (f"_cand{s.neighbours}x{s.realised}" if args.candidates else "")
            + (f"_beta{s.beta:g}" if args.beta is not None else "")
            + (f"_alpha{s.alpha:g}" if args.alpha is not None else "")
            + (f"_settle{s.settle_limit:g}" if args.settle_limit is not None else "")
            + (f"_tiers{s.tiers}" if args.tiers is not None else ""))
    json_path, csv_path = args.out / f"{stem}.json", args.out / f"{stem}.csv"
    result = json.loads(json_path.read_text()) if json_path.exists() else dict(rows=[])
    result.update(experiment="fig6", date=time.strftime("%Y-%m-%d"), commit=provenance.commit(),
                  device=str(getattr(device, "device_kind", device)), platform=device.platform,
                  settings=dataclasses.asdict(s), paper={f"{o}:{r}": v for (o, r), v in PAPER.items()})
    for mu in args.mu:
        for obj, radius in cases:
            row = run_row(obj, radius, float(mu), s, args.save)
            row.update(device=result["device"], commit=result["commit"])
            result["rows"] = [r for r in result["rows"] if _key(r) != (obj, radius, mu)]
            result["rows"].append(row)
            write(result, json_path, csv_path)
            print(json.dumps({k: v for k, v in row.items() if k not in ("times",)}, default=float), flush=True)
    print(f"wrote {csv_path} and {json_path}")


if __name__ == "__main__":
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    main()
