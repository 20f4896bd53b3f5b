"""Evaluation (Sec. V): the whole pipeline on an object, and the paper's statistics.

:func:`run_pipeline` is the main job: synthesis (Alg. 1 with the final check of Sec. V-A,
restart rule (c) included), realisation of the accepted grasps (Sec. IV-D), the three
stability verdicts (the paper's exact Q of the realised contacts, the dynamic test, and the
positioning-error tolerance of Sec. V-C), with the time of every stage.
:func:`fig6_row` turns one run into a row of the paper's Fig. 6 (Stable %, Rounds,
Time/Round).
"""

from __future__ import annotations

import dataclasses
import time
from typing import Optional

import jax
import numpy as np

from fsjax import realisation, search

__all__ = ["PipelineResult", "run_pipeline", "fig6_row", "summary_lines"]


@dataclasses.dataclass(frozen=True)
class PipelineResult:
    """A synthesised, realised and validated batch with its timings (seconds per stage)."""

    problem: search.Problem
    batch: object  # fsjax.grasps.GraspBatch, realised fields filled for the accepted grasps
    realiser: realisation.Realiser
    times: dict
    tolerance: Optional[dict]  # {factor: (n,) share of perturbed grasps still force closed}

    @property
    def accepted(self) -> np.ndarray:
        return np.asarray(self.batch.accepted)


def run_pipeline(problem: search.Problem, key, num_chains: int, *, params=None,
                 settings: search.SearchSettings = search.SearchSettings(), max_rounds: int = 10,
                 dynamic: bool = True, tolerance: bool = True, use_mjx: Optional[bool] = None,
                 collision: str = "palm", progress: bool = False) -> PipelineResult:
    """Synthesise ``num_chains`` grasps, realise the accepted ones and give every verdict.

    ``collision`` is the scope of restart rule (c) on the aligned hand: "palm" (palm and
    knuckles must be clear: realisation opens colliding fingers, Sec. IV-D, so only what it
    cannot cure restarts the search) or "all" (every geom but the pads, the literal Sec. V-A
    rule).  The realised grasp is always held to "all": contact only at the pads.

    ``use_mjx`` picks MJX or plain MuJoCo for the dynamic test (default: MJX on an
    accelerator, plain MuJoCo on the CPU, where it is faster; both give the same verdicts).
    """
    times = {}
    t0 = time.perf_counter()
    rz = realisation.prepare(problem.cloud, problem.hand)
    check = realisation.search_collision_check(rz, which=collision)
    times["prepare_realisation"] = time.perf_counter() - t0
    batch = search.synthesize(problem, key, num_chains, params, settings, max_rounds=max_rounds,
                              collision_check=check, progress=progress)
    times["search"] = batch.stats["time_search"]
    times["final_check"] = batch.stats["time_check"]
    acc = np.flatnonzero(batch.accepted)
    tol = None
    if acc.size:
        sub = _take(batch, acc)
        t0 = time.perf_counter()
        sub = realisation.realise(sub, rz, np.asarray(problem.manifold.positions))
        times["realise"] = time.perf_counter() - t0
        if dynamic:
            if use_mjx is None:
                use_mjx = jax.default_backend() != "cpu"
            t0 = time.perf_counter()
            ds = realisation.DynamicScene.build(rz)
            sub = realisation.dynamic_test(sub, rz, ds, use_mjx=use_mjx)
            times["dynamic"] = time.perf_counter() - t0
        if tolerance:
            t0 = time.perf_counter()
            cloud = problem.cloud
            tol = realisation.positioning_tolerance(
                sub.positions, cloud.points, cloud.normals, problem.radius, center=cloud.centroid,
                mu=problem.mu, torque_radius=cloud.radius)
            times["tolerance"] = time.perf_counter() - t0
        batch = _scatter(batch, acc, sub.realised)
    return PipelineResult(problem, batch, rz, times, tol)


def _take(batch, index):
    """The sub-batch of grasps ``index``."""
    fields = {f.name: getattr(batch, f.name) for f in dataclasses.fields(batch)}
    for name, value in fields.items():
        if isinstance(value, np.ndarray) and value.ndim and value.shape[0] == len(batch):
            fields[name] = value[index]
    return dataclasses.replace(batch, **fields)


def _scatter(batch, index, realised: dict):
    """``batch`` with the realised fields of the grasps ``index``; NaN / False / -1 elsewhere."""
    n = len(batch)
    full = {}
    for name, value in realised.items():
        if not isinstance(value, np.ndarray) or value.ndim == 0 or value.shape[0] != len(index):
            full[name] = value
            continue
        if value.dtype == bool:
            out = np.zeros((n,) + value.shape[1:], bool)
        elif np.issubdtype(value.dtype, np.integer):
            out = np.full((n,) + value.shape[1:], -1, value.dtype)
        else:
            out = np.full((n,) + value.shape[1:], np.nan, value.dtype)
        out[index] = value
        full[name] = out
    return dataclasses.replace(batch, realised=full)


def fig6_row(result: PipelineResult) -> dict:
    """One row of Fig. 6 from a pipeline run.

    ``stable_pct``: of the accepted (synthesised) grasps, the share whose realisation is
    collision free at every geom but the pads and whose realised contacts are force closed
    (exact Q > 0), the paper's verdict; ``dynamic_pct`` the same with the dynamic test on top.
    ``rounds``: mean runs of Alg. 1 per accepted grasp.  ``time_per_round``: the wall time of
    one round of the whole batch (all chains in parallel) and that time per chain.
    """
    b = result.batch
    acc = b.accepted
    r = b.realised or {}
    n_acc = int(acc.sum())
    fc = np.asarray(r.get("force_closed", np.zeros(len(b), bool)))
    dyn = np.asarray(r.get("dynamic_stable", np.zeros(len(b), bool)))
    rounds_run = b.stats["rounds_run"]
    round_time = b.stats["time_search"] / rounds_run
    row = dict(
        object=result.problem.cloud.name, radius_mm=1e3 * result.problem.radius, units=len(result.problem.space),
        chains=len(b), accepted=n_acc,
        stable_pct=100.0 * fc[acc].mean() if n_acc else float("nan"),
        dynamic_pct=100.0 * dyn[acc].mean() if n_acc else float("nan"),
        rounds=float(b.rounds[acc].mean()) if n_acc else float("nan"),
        time_per_round_batch_s=round_time, time_per_round_per_chain_s=round_time / len(b),
        times=result.times,
    )
    if result.tolerance is not None:
        for factor, share in result.tolerance.items():
            ok = np.asarray(fc[acc])
            row[f"tolerance_{factor:g}r_pct"] = 100.0 * float(np.mean(share[ok])) if ok.any() else float("nan")
    return row


def summary_lines(result: PipelineResult) -> list[str]:
    """The main job's summary table, as printed by ``fsjax demo`` and ``fsjax synthesize``."""
    row = fig6_row(result)
    b = result.batch
    r = b.realised or {}
    lines = [
        f"{'stage':<28}{'count':>8}{'share':>9}",
        f"{'chains (synthesised)':<28}{len(b):>8}",
        f"{'accepted by final check':<28}{row['accepted']:>8}{100.0 * row['accepted'] / len(b):>8.1f}%",
    ]
    if r:
        acc = b.accepted
        for label, name in [("realised, pads only", "collision_free"), ("stable: exact Q > 0", "force_closed"),
                            ("stable: dynamic test", "dynamic_stable")]:
            if name in r:
                n = int(np.asarray(r[name])[acc].sum())
                lines.append(f"{label:<28}{n:>8}{100.0 * n / max(1, row['accepted']):>8.1f}%")
        for key, value in row.items():
            if key.startswith("tolerance_"):
                lines.append(f"{'tolerance ' + key.split('_')[1] + ' (mean)':<28}{'':>8}{value:>8.1f}%")
        reasons, counts = np.unique(np.asarray(r["reason"])[acc], return_counts=True)
        for code, count in zip(reasons, counts):
            if code != realisation.OK:
                lines.append(f"  rejected: {realisation.REASONS[int(code)]:<40} {count}")
    lines.append(f"rounds per accepted grasp   {row['rounds']:.2f}")
    lines.append("time: " + ", ".join(f"{k} {v:.2f} s" for k, v in result.times.items()))
    return lines
