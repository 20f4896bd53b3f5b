"""Evaluation (Sec. V): the whole pipeline on an object, and the paper's statistics.

:func:`run_pipeline` is the main job: synthesis (Alg. 1 with the final check of Sec. V-A,
whose rule (c) realises each hypothesis, so an accepted grasp is a realised one), then the
dynamic test of the accepted grasps and, optionally, the positioning-error tolerance of
Sec. V-C, with the time of every stage and the funnel (chains -> hypotheses -> force closed
-> reachable -> collision free -> realised -> realised force closed -> accepted -> dynamic).
:func:`fig6_row` turns one run into a row of the paper's Fig. 6 (Stable %, Rounds,
Time/Round).
"""

from __future__ import annotations

import dataclasses
import time
from typing import Callable, Optional

import jax
import numpy as np

from fsjax import dynamic, realisation, search
from fsjax import quality as _quality
from fsjax.grasps import GraspBatch, Reason, REASONS

__all__ = ["PipelineResult", "run_pipeline", "synthesize_grasps", "fig6_row", "summary_lines", "FUNNEL_STAGES",
           "positioning_tolerance"]

# The funnel as printed: (label, key of stats["funnel"]), each stage a subset of the one before
# within a round; hypotheses count every round's, the last three count chains.
FUNNEL_STAGES = (
    ("chains", "chains"),
    ("hypotheses (all rounds)", "hypotheses"),
    ("  planned Q > margin", "force_closed"),
    ("  reachable (R <= threshold)", "reachable"),
    ("  aligned hand collision free", "collision_free"),
    ("  realised, pads only", "realised"),
    ("  realised force closed", "realised_force_closed"),
    ("  bears the load", "load_bearing"),
    ("  stays put while the hand closes", "settled"),
    ("accepted chains", "accepted"),
    ("dynamically stable", "dynamic"),
)


@dataclasses.dataclass(frozen=True)
class PipelineResult:
    """A synthesised, realised and validated batch with its timings (seconds per stage)."""

    problem: search.Problem
    batch: GraspBatch  # realised fields filled for every chain's last realised hypothesis
    realiser: Optional[realisation.Realiser]
    times: dict
    tolerance: Optional[dict]  # {factor: (n,) share of perturbed grasps still force closed}

    @property
    def accepted(self) -> np.ndarray:
        return np.asarray(self.batch.accepted)

    @property
    def funnel(self) -> dict:
        return self.batch.stats["funnel"]


def run_pipeline(problem: search.Problem, key, num_chains: int, *, params=None,
                 settings: search.SearchSettings = search.SearchSettings(), max_rounds: int = 10,
                 realisation_settings: realisation.RealisationSettings = realisation.RealisationSettings(),
                 dynamic_settings: dynamic.DynamicSettings = dynamic.DynamicSettings(), scene_settings=None,
                 run_dynamic: bool = True, tolerance: bool = False, use_mjx: Optional[bool] = None,
                 mesh=None, progress: bool = False, realiser: Optional[realisation.Realiser] = None,
                 enough: Optional[int] = None, dynamic_sample: Optional[int] = None,
                 scene: Optional[dynamic.DynamicScene] = None) -> PipelineResult:
    """Synthesise ``num_chains`` grasps with realisation in the final check, then test them.

    ``use_mjx`` picks MJX or plain MuJoCo for the dynamic test (default: MJX on an
    accelerator, plain MuJoCo on the CPU, where it is faster; both give the same verdicts).
    An object the hand cannot grasp at all (``realisation.size_problem``) is not searched: every
    chain gets ``Reason.SIZE`` and the batch says why.  ``realiser``: one prepared for this
    problem (:func:`fsjax.realisation.for_problem`) to reuse; ``realisation_settings`` and ``mesh``
    are then not read.  ``enough``: stop restarting once this many chains are accepted
    (:func:`fsjax.search.synthesize`).  ``dynamic_sample``: run the dynamic test on at most this
    many accepted grasps, spread evenly over them (``funnel["dynamic_tested"]`` says how many;
    the others keep NaN displacements), for rows whose every grasp would cost too long.
    Realisation's settle check (``RealisationSettings.settle_limit`` > 0) closes the hand on
    the free object in the dynamic test's scene, with MJX or plain MuJoCo as ``use_mjx`` says;
    ``scene``: that scene (:class:`fsjax.dynamic.DynamicScene`) to reuse, built from
    ``scene_settings`` and ``dynamic_settings`` if None.
    """
    times = {}
    t0 = time.perf_counter()
    rz = realiser or realisation.for_problem(problem, settings=realisation_settings, mesh=mesh)
    kernels = realisation.Kernels.build(rz)
    times["prepare_realisation"] = time.perf_counter() - t0
    problem_text = realisation.size_problem(rz)
    if problem_text:
        batch = GraspBatch.unrun(num_chains, problem.num_fingers, problem.hand.num_actuated, Reason.SIZE,
                                 object_name=getattr(problem.cloud, "name", ""), mu=problem.mu,
                                 message=problem_text)
        return PipelineResult(problem, batch, rz, times, None)

    if use_mjx is None:
        use_mjx = jax.default_backend() != "cpu"
    settle = None
    if rz.settings.settle_limit > 0 or run_dynamic:
        t0 = time.perf_counter()
        scene = scene or dynamic.DynamicScene.build(rz, scene_settings, dynamic_settings)
        times["prepare_scene"] = time.perf_counter() - t0
    if rz.settings.settle_limit > 0:
        settle = dynamic.settle_check(scene, use_mjx=use_mjx)

    def realise(positions, normals):
        return realisation.realise(rz, problem.manifold, positions, normals, kernels=kernels, settle=settle)

    batch = search.synthesize(problem, key, num_chains, params, settings, max_rounds=max_rounds,
                              realise=realise, progress=progress, enough=enough,
                              realise_group=realisation.hypotheses_per_call(rz))
    times["search"] = batch.stats["time_search"]
    times["final_check"] = batch.stats["time_check"]
    times["realise"] = batch.stats["time_realise"]
    funnel = dict(batch.stats["funnel"], chains=len(batch))
    tol = None
    acc = np.flatnonzero(batch.accepted)
    tested = acc
    if dynamic_sample is not None and acc.size > dynamic_sample:
        tested = acc[np.linspace(0, acc.size - 1, int(dynamic_sample)).astype(int)]
    if run_dynamic and acc.size:
        t0 = time.perf_counter()
        sub = dynamic.dynamic_test(_take(batch, tested), rz, scene, use_mjx=use_mjx)
        times["dynamic"] = time.perf_counter() - t0
        batch = _scatter(batch, tested, sub.realised)
        funnel["dynamic"] = int(np.sum(batch.realised["dynamic_stable"]))
        if tested.size < acc.size:
            funnel["dynamic_tested"] = int(tested.size)
    if tolerance and acc.size:
        t0 = time.perf_counter()
        cloud = problem.cloud
        tol = positioning_tolerance(
            batch.positions[acc], cloud.points, cloud.normals, problem.radius, center=cloud.centroid,
            mu=problem.mu, torque_radius=cloud.radius)
        times["tolerance"] = time.perf_counter() - t0
    batch = dataclasses.replace(batch, stats=dict(batch.stats, funnel=funnel))
    return PipelineResult(problem, batch, rz, times, tol)


def default_block(num_grasps: int) -> int:
    """Chains per block of :func:`synthesize_grasps`: the power of two above 1.25 N, in 64..4096."""
    return min(4096, max(64, 1 << int(np.ceil(np.log2(1.25 * max(int(num_grasps), 1))))))


def synthesize_grasps(problem: search.Problem, key, num_grasps: int, *, dynamic: bool = False,
                      block: Optional[int] = None, max_chains: Optional[int] = None, params=None,
                      settings: search.SearchSettings = search.SearchSettings(), max_rounds: int = 1,
                      realisation_settings: realisation.RealisationSettings = realisation.THROUGHPUT_SETTINGS,
                      dynamic_settings: dynamic.DynamicSettings = dynamic.DynamicSettings(), scene_settings=None,
                      use_mjx: Optional[bool] = None, mesh=None, progress: bool = False,
                      on_grasps: Optional[Callable] = None) -> PipelineResult:
    """Ask for grasps, not chains: ``num_grasps`` grasps that hold, or as many as a budget allows.

    Runs :func:`run_pipeline` on blocks of ``block`` chains (one compiled shape; block ``i``
    uses ``fold_in(key, i)``) until ``num_grasps`` grasps hold, and returns the first of them.
    One round per block by default: every chain of a fresh block brings a usable hypothesis,
    where a restart round searches every chain again for the few still pending (Fig. 6's
    rounds are :func:`run_pipeline`'s).  With ``max_rounds`` > 1 a block stops restarting its
    chains once it has accepted as many as are still missing (with ``dynamic``, 10 % more, for
    the grasps the dynamic test will drop).
    A grasp holds when it is accepted (the paper's verdict: realised touching only at the pads,
    force closed, bearing the load) and, with ``dynamic=True``, also passes the dynamic test,
    which then runs on a block's accepted grasps in order until enough hold
    (``funnel["dynamic_tested"]`` counts those tested).
    Realisation skips the contact optimisation by default (``realisation.THROUGHPUT_SETTINGS``:
    a chain whose closures all fail restarts, which is cheaper per grasp that holds); pass
    ``realisation_settings=RealisationSettings()`` for the paper's optimisation of Sec. IV-D.

    Args:
        num_grasps: how many grasps to return (>= 1).
        block: chains per block (default: the next power of two above 1.25 x num_grasps,
            within 64..4096).
        max_chains: the budget: no block starts once this many chains have run (default 16 x
            num_grasps, at least one block).
        on_grasps: ``on_grasps(grasps, seconds)``, called with each new batch of grasps that
            hold as soon as they are known (a block's accepted grasps; with ``dynamic``, each
            chunk of the dynamic test's), and the seconds since the call began.

    Returns:
        a :class:`PipelineResult` whose batch holds the grasps found (at most ``num_grasps``,
        all accepted; if none, the last block's chains with their reasons) with ``stats``:
        ``requested``, ``found``, ``blocks``, ``chains_run``,
        ``seconds`` (wall, realisation's preparation included), ``grasps_per_s``, ``first_s``
        (seconds until the first grasp that holds was known; None if none), the funnel
        summed over every chain run, and ``message`` naming why fewer were found.
    """
    n = int(num_grasps)
    if n < 1:
        raise ValueError(f"num_grasps must be >= 1, got {num_grasps}")
    block = int(block or default_block(n))
    max_chains = int(max_chains if max_chains is not None else 16 * n)
    if block < 1 or max_chains < 1:
        raise ValueError(f"block and max_chains must be >= 1, got {block}, {max_chains}")
    t0 = time.perf_counter()
    rz = realisation.for_problem(problem, settings=realisation_settings, mesh=mesh)
    parts, funnel, chains_run, blocks, message = [], {}, 0, 0, ""
    times = {"prepare_realisation": time.perf_counter() - t0}
    if use_mjx is None:
        use_mjx = jax.default_backend() != "cpu"
    scene = _dynamic_scene(rz, scene_settings, dynamic_settings) if dynamic or rz.settings.settle_limit > 0 else None
    found, first_s = 0, None

    def deliver(b, idx):
        nonlocal found, first_s
        parts.append(_take(b, idx))
        found += idx.size
        first_s = time.perf_counter() - t0 if first_s is None else first_s
        if on_grasps is not None:
            on_grasps(parts[-1], time.perf_counter() - t0)

    while found < n and chains_run < max_chains:
        res = run_pipeline(problem, jax.random.fold_in(key, blocks), block, params=params, settings=settings,
                           max_rounds=max_rounds, run_dynamic=False, progress=progress, realiser=rz, scene=scene,
                           use_mjx=use_mjx,
                           enough=int(np.ceil((1.1 if dynamic else 1.0) * (n - found))))
        blocks += 1
        chains_run += block
        b = res.batch
        for k, v in b.stats["funnel"].items():
            funnel[k] = funnel.get(k, 0) + int(v)
        for k, v in res.times.items():
            times[k] = times.get(k, 0.0) + v
        if b.stats.get("message"):  # the hand cannot grasp this object: no block will do better
            message = b.stats["message"]
            break
        holds = np.asarray(b.accepted)
        if dynamic and holds.any():
            t1 = time.perf_counter()
            b, held, tested = _dynamic_until(b, np.flatnonzero(holds), n - found, rz, scene, use_mjx, deliver)
            funnel["dynamic"] = funnel.get("dynamic", 0) + int(held.sum())
            funnel["dynamic_tested"] = funnel.get("dynamic_tested", 0) + tested
            times["dynamic"] = times.get("dynamic", 0.0) + time.perf_counter() - t1
        elif holds.any():
            deliver(b, np.flatnonzero(holds)[: n - found])
        if progress:
            print(f"block {blocks}: {found}/{n} grasps hold after {chains_run} chains, "
                  f"{time.perf_counter() - t0:.1f} s", flush=True)
    # none found: the last block's chains, each with the reason it was rejected
    out = _concat(parts) if found else b
    if found < n and not message:
        message = (f"{found} of {n} grasps {'hold' if dynamic else 'accepted'} within the budget of "
                   f"{max_chains} chains ({blocks} block{'s' * (blocks != 1)} of {block})")
    seconds = time.perf_counter() - t0
    stats = dict(funnel=funnel, requested=n, found=found, blocks=blocks, chains_run=chains_run, block=block,
                 seconds=seconds, grasps_per_s=found / seconds, message=message, first_s=first_s,
                 rounds_run=int(b.stats.get("rounds_run", 0)),
                 **{"time_" + {"final_check": "check"}.get(k, k): v for k, v in times.items()})
    out = dataclasses.replace(out, stats=stats)
    return PipelineResult(problem, out, rz, times, None)


def _dynamic_scene(rz, scene_settings, dynamic_settings):
    return dynamic.DynamicScene.build(rz, scene_settings, dynamic_settings)


def _dynamic_until(batch: GraspBatch, accepted: np.ndarray, need: int, rz, scene, use_mjx: bool, deliver):
    """The dynamic test of the ``accepted`` grasps, in order, until ``need`` of them hold;
    ``deliver(batch, rows)`` gets each chunk's grasps that held (``need`` in all).

    Plain MuJoCo tests one grasp per thread: a first chunk of 4 (the first grasps come early),
    then a quarter more than are still needed; MJX, chunks of its compiled shape.  Returns
    the batch with the tested grasps' verdicts, (n,) held, and how many were tested."""
    held = np.zeros(len(batch), bool)
    start = given = 0
    while start < accepted.size and given < need:
        step = dynamic.MJX_CHUNK if use_mjx else (4 if start == 0 else max(4, int(np.ceil(1.25 * (need - given)))))
        part = accepted[start:start + step]
        sub = dynamic.dynamic_test(_take(batch, part), rz, scene, use_mjx=use_mjx)
        batch = _scatter(batch, part, sub.realised)
        held[part] = np.asarray(sub.realised["dynamic_stable"])
        new = part[held[part]][: need - given]
        if new.size:
            deliver(batch, new)
            given += new.size
        start += part.size
    return batch, held, start


def _concat(batches: list[GraspBatch]) -> GraspBatch:
    """The batches' rows one after the other (realised fields too; shared entries from the first)."""
    first = batches[0]
    fields = {}
    for f in dataclasses.fields(first):
        value = getattr(first, f.name)
        if isinstance(value, np.ndarray) and value.ndim and value.shape[0] == len(first):
            value = np.concatenate([np.asarray(getattr(b, f.name)) for b in batches])
        fields[f.name] = value
    if first.realised is not None:
        fields["realised"] = {
            k: (np.concatenate([np.asarray(b.realised[k]) for b in batches])
                if isinstance(v, np.ndarray) and v.ndim and v.shape[0] == len(first) else v)
            for k, v in first.realised.items()}
    return dataclasses.replace(first, **fields)


def _take(batch: GraspBatch, index) -> GraspBatch:
    """The sub-batch of grasps ``index`` (its realised fields too)."""
    fields = {f.name: getattr(batch, f.name) for f in dataclasses.fields(batch)}
    for name, value in fields.items():
        if isinstance(value, np.ndarray) and value.ndim and value.shape[0] == len(batch):
            fields[name] = value[index]
    if batch.realised is not None:
        fields["realised"] = {k: (v[index] if isinstance(v, np.ndarray) and v.ndim and v.shape[0] == len(batch)
                                  else v) for k, v in batch.realised.items()}
    return dataclasses.replace(batch, **fields)


def _scatter(batch: GraspBatch, index, realised: dict) -> GraspBatch:
    """``batch`` with the realised fields of the grasps ``index`` replaced; new fields are
    NaN / False / -1 elsewhere."""
    n = len(batch)
    full = dict(batch.realised or {})
    for name, value in realised.items():
        if not isinstance(value, np.ndarray) or value.ndim == 0 or value.shape[0] != len(index):
            full[name] = value
            continue
        if name not in full:
            full[name] = search._empty_like(value, n)
        full[name] = full[name].copy()
        full[name][index] = value
    return dataclasses.replace(batch, realised=full)


def fig6_row(result: PipelineResult) -> dict:
    """One row of Fig. 6 from a pipeline run.

    ``stable_pct``: of the accepted grasps, the share realised touching only at the pads with
    force-closed realised contacts (exact Q > the margin), the paper's verdict; with
    realisation in the final check this holds for every accepted grasp, and the share of
    hypotheses it rejected is in the funnel.  ``dynamic_pct``: of the accepted grasps, the
    share that holds in the dynamic test.  ``rounds``: mean runs of Alg. 1 per accepted grasp.
    ``time_per_round``: the wall time of one round of the whole batch (all chains in
    parallel, search, final check and realisation) and that time per chain.  ``paper_check``:
    the same run under the paper's protocol, whose final check (a)-(c) does not realise: the
    chains that passed it, their mean rounds to it and the share of those first hypotheses
    that realised force closed (:func:`fsjax.search.synthesize`).
    """
    b = result.batch
    acc = b.accepted
    r = b.realised or {}
    n_acc = int(acc.sum())
    fc = np.asarray(r.get("force_closed", np.zeros(len(b), bool)))
    dyn = np.asarray(r.get("dynamic_stable", np.zeros(len(b), bool)))
    # the accepted grasps the dynamic test ran on (all, or run_pipeline's dynamic_sample)
    tested = acc & np.isfinite(np.asarray(r.get("displacement", np.zeros(len(b)))))
    rounds_run = max(1, b.stats.get("rounds_run", 1))
    round_time = sum(b.stats.get(k, 0.0) for k in ("time_search", "time_check", "time_realise")) / rounds_run
    row = dict(
        object=result.problem.cloud.name, radius_mm=1e3 * result.problem.radius, units=len(result.problem.space),
        chains=len(b), accepted=n_acc, mu=float(result.problem.mu),
        stable_pct=100.0 * fc[acc].mean() if n_acc else float("nan"),
        dynamic_pct=100.0 * dyn[tested].mean() if tested.any() else float("nan"),
        dynamic_tested=int(tested.sum()),
        rounds=float(b.rounds[acc].mean()) if n_acc else float("nan"),
        time_per_round_batch_s=round_time, time_per_round_per_chain_s=round_time / len(b),
        funnel=dict(b.stats["funnel"]), times=result.times,
    )
    paper = b.stats.get("paper_check")
    if paper:
        row["paper_check"] = {k: paper[k] for k in ("chains", "stable", "stable_pct", "rounds")}
    if result.tolerance is not None:
        for factor, share in result.tolerance.items():
            row[f"tolerance_{factor:g}r_pct"] = 100.0 * float(np.mean(share)) if len(share) else float("nan")
    return row


def summary_lines(result: PipelineResult) -> list[str]:
    """The main job's summary, as printed by ``fsjax demo`` and ``fsjax synthesize``: the
    funnel stage by stage, where the rejected went, rounds and times."""
    b = result.batch
    funnel = b.stats["funnel"]
    lines = [f"{'funnel':<34}{'count':>8}"]
    message = b.stats.get("message")
    if message:
        lines.append(f"none found: {message}")
    for label, key in FUNNEL_STAGES:
        if key in funnel:
            lines.append(f"{label:<34}{funnel[key]:>8}")
    acc = b.accepted
    if acc.any():
        chains, accepted = funnel.get("chains", len(b)), funnel.get("accepted", int(acc.sum()))
        lines.append(f"{'accepted share of chains':<34}{100.0 * accepted / max(chains, 1):>7.1f}%")
        if "dynamic" in funnel:
            tested = funnel.get("dynamic_tested", accepted)
            lines.append(f"{'dynamic share of tested':<34}{100.0 * funnel['dynamic'] / tested:>7.1f}%"
                         + (f" (of {tested} accepted, sampled)" if tested < accepted else ""))
    codes, counts = np.unique(b.reason[~acc], return_counts=True)
    for code, count in zip(codes, counts):
        lines.append(f"  chain left at: {REASONS[Reason(int(code))]:<44} {count}")
    r = b.realised or {}
    if "dynamic_stable" in r:
        dropped = int(np.sum(acc & ~np.asarray(r["dynamic_stable"])))
        if dropped:
            lines.append(f"  accepted, {REASONS[Reason.DROPPED]:<36} {dropped}")
    if acc.any():
        lines.append(f"rounds per accepted grasp   {b.rounds[acc].mean():.2f}")
    paper = b.stats.get("paper_check")
    if paper and paper["chains"] and b.realised is not None:
        lines.append(f"the paper's final check (a)-(c) alone: {paper['chains']} chains in {paper['rounds']:.2f} rounds, "
                     f"{paper['stable_pct']:.1f}% of those realised force closed")
    lines.append("time: " + ", ".join(f"{k} {v:.2f} s" for k, v in result.times.items()))
    return lines


def positioning_tolerance(positions, cloud_points, cloud_normals, unit_radius, *, center, mu,
                          torque_radius, factors=(1.0, 2.0), samples: int = 32, seed: int = 0,
                          exact: bool = True) -> dict:
    """Share of perturbed grasps that stay force closed (the paper's Fig. 9).

    Each contact of a grasp is moved, independently, to a cloud point drawn uniformly among
    those within ``factor * unit_radius`` of it (one and two fingertip unit sizes; the unit
    size is the unit's radius r, Sec. III-A), with the cloud's normal there (made inward);
    the perturbed grasp is stable if its exact Q_mu > 0.

    Args:
        positions: (C, K, 3) contacts (the synthesised C_g*, object frame).
        cloud_points, cloud_normals: (N, 3) the object's cloud and OUTWARD unit normals.
        unit_radius: fingertip unit radius r (m).
        center, mu, torque_radius: as for :func:`fsjax.quality.l1_quality_exact`.
        factors: error limits in units of r.
        samples: perturbed grasps per grasp and factor.
        exact: use the exact Q (host); False uses the batched JAX Q (an upper bound).

    Returns:
        {factor: (C,) share in [0, 1]}.
    """
    from scipy.spatial import cKDTree

    pos = np.asarray(positions, np.float64)
    pts = np.asarray(cloud_points, np.float64)
    nrm = np.asarray(cloud_normals, np.float64)
    if pos.ndim != 3 or pos.shape[-1] != 3:
        raise ValueError(f"positions must be (C, K, 3), got {pos.shape}")
    if pts.ndim != 2 or pts.shape[1] != 3 or nrm.shape != pts.shape:
        raise ValueError(f"cloud points/normals must be (N, 3), got {pts.shape}, {nrm.shape}")
    if not np.isfinite(pos).all():
        raise ValueError("positions contain non-finite values")
    if not unit_radius > 0 or samples < 1:
        raise ValueError(f"unit_radius must be > 0 and samples >= 1, got {unit_radius}, {samples}")
    C, K, _ = pos.shape
    tree = cKDTree(pts)
    rng = np.random.default_rng(seed)
    out = {}
    for f in factors:
        choice = np.empty((C, samples, K), np.int64)
        for c in range(C):
            for k in range(K):
                near = tree.query_ball_point(pos[c, k], float(f) * unit_radius)
                if not near:  # the contact is farther than the limit from the cloud: itself
                    near = [int(tree.query(pos[c, k])[1])]
                choice[c, :, k] = rng.choice(near, size=samples)
        p = pts[choice]  # (C, S, K, 3)
        n = -nrm[choice]
        args = dict(center=center, mu=mu, radius=torque_radius)
        if exact:
            q = _quality.l1_quality_exact(p.reshape(-1, K, 3), n.reshape(-1, K, 3), **args)
        else:
            q = np.asarray(_quality.l1_quality(p.reshape(-1, K, 3), n.reshape(-1, K, 3), **args))
        out[float(f)] = (q.reshape(C, samples) > 0).mean(axis=1)
    return out
