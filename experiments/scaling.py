"""Throughput and peak device memory against the number of chains and the fingertip space's size.

    python experiments/scaling.py --quick --out experiments/results   # 2-core CPU: a few minutes
    python experiments/scaling.py --out experiments/results           # full sizes: about 5 min on an H100

Two sweeps on one object and unit radius (the bunny at r1 by default), 4 levels x maxIter
iterations per chain (Alg. 1 with the paper's settings):

* **chains**: :func:`fsjax.search.run_chains` on C chains in one call, for C from 1 up to
  ``chains[-1]`` (10^6 at full size), on the problem as ``fsjax.prepare`` makes it.  Where
  C <= ``check_up_to`` the final check of Sec. V-A (:func:`fsjax.search.final_check`: exact
  residual, force closure) follows on the same chains, as in every round of
  ``fsjax.synthesize``; above it, the search alone.  Counts above ``blocked`` also run with
  ``SearchSettings(chain_block=blocked)`` (blocks of that many chains inside the one call), beside
  the plain call.  A count that does not fit the device's memory, or fails for any other reason,
  is a record with its error; the sweep goes on.
* **units**: the same search and final check at ``units_chains`` chains, then realisation
  (:func:`fsjax.realisation.realise` with ``THROUGHPUT_SETTINGS``, what ``fsjax.synthesize``
  runs: candidates, collision checks, closures, verdicts) of a fixed ``realise_hypotheses``
  hypotheses that passed the final check (repeated if fewer passed).  The fingertip spaces have
  about 100 to 20,000 units.  They come from one object, radius and cloud (100,000 surface
  samples); only the candidate spacing of the subsampling before Eq. (2) changes
  (``FingertipSettings.spacing``, the candidates' voxel as a fraction of r; Sec. V-A's "half of
  the fingertip unit size" is 0.5).  So the object's surface, the manifold, realisation's sphere
  model and the torque scale stay the same.  Each record names its spacing, units, candidates,
  level sizes and memo tables (the top level only, on every size: ``units_memo_tuples``).

Every problem is prepared first, then every search kernel is lowered and compiled
(``jit(...).lower(...).compile()``, in ``compile_workers`` threads at full size: XLA's compiles
dominate a GPU run's time otherwise), then the timed calls run one after another, so no timed
call compiles.  The chain counts above ``units_chains`` run last, being the likeliest to fail.
Each search record has XLA's buffer assignment of its kernel (``compiled_*_bytes``: arguments,
outputs, temporaries, their sum ``compiled_bytes``, on any backend) and the runtime's device
memory counters after it (``jax.devices()[0].memory_stats()``, GPU): ``device_peak_bytes`` is
the process's peak so far (the runtime has no reset), so it is the record's own only while the
sizes grow, and ``device_bytes_in_use`` is what is held then.  On a CPU ``memory_stats()`` gives
None, so those fields are None; ``host_max_rss_bytes`` (this process's maximum resident set, also
cumulative) stands beside them.

Records are appended to ``scaling_<platform>.json`` as each finishes, so a run cut short keeps
what it measured; the growth exponents (log-log least-squares slopes) of time and memory against
chains and against units are updated with every record and printed at the end, and
``scaling_<platform>.png`` is plotted.
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import resource
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Optional

import jax
import numpy as np

import provenance  # experiments/provenance.py
from timing import timed_calls  # experiments/timing.py

import fsjax
from fsjax import pointcloud, realisation, search
from fsjax.fingertip import FingertipSettings
from fsjax.grasps import Reason

ROOT = Path(__file__).resolve().parents[1]


@dataclasses.dataclass(frozen=True)
class ScalingSettings:
    """Sizes of the two sweeps (full: an H100's; ``QUICK``: the 2-core CPU's)."""

    object: str = "bunny"
    radius: str = "r1"
    mu: float = 0.5
    max_iter: int = 100  # maxIter of Alg. 1
    chains: tuple = (1, 100, 10_000, 100_000, 1_000_000)  # the chain sweep, ascending
    check_up_to: int = 100_000  # the final check follows the search up to this many chains
    # counts above this also run in blocks of this many inside their one call (chain_block),
    # beside the plain call that may not fit (0: none)
    blocked: int = 100_000
    # the units sweep: FingertipSettings.spacing of each fingertip space (0.5: the paper's);
    # on the bunny at r1, 2.0 / 0.5 / 0.125 give about 100 / 1,600 / 20,000 units
    spacings: tuple = (2.0, 0.5, 0.125)
    units_chains: int = 10_000  # chains per search in the units sweep
    # memo tables of the units sweep: the top level only (20^3 tuples) on every fingertip space, so
    # that each computes the same levels (the library's default tabulates more levels where they
    # are small enough, which would change with the size)
    units_memo_tuples: int = 20 ** 3
    realise_hypotheses: int = 1024  # hypotheses realised per fingertip space
    repeats: int = 3  # timed calls per record at most (the median is kept) ...
    min_seconds: float = 1.0  # ... and no more once this much was timed
    compile_workers: int = 8  # kernels compiled at once, before the timed calls (1: each just before its own)
    seed: int = 0


QUICK = ScalingSettings(chains=(1, 16, 256, 4096), check_up_to=4096, blocked=0, spacings=(2.0, 0.5, 0.3),
                        units_chains=256, realise_hypotheses=64, compile_workers=1)


def memory_now() -> dict:
    """The runtime's device memory counters (None on a CPU) and the host's maximum RSS."""
    stats = jax.devices()[0].memory_stats() or {}
    return dict(device_bytes_in_use=stats.get("bytes_in_use"), device_peak_bytes=stats.get("peak_bytes_in_use"),
                device_bytes_limit=stats.get("bytes_limit"),
                host_max_rss_bytes=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024)


def compiled_memory(compiled) -> dict:
    """XLA's buffer assignment of a compiled executable (bytes)."""
    try:
        m = compiled.memory_analysis()
    except Exception:  # not every backend reports it
        return {}
    if m is None:
        return {}
    parts = dict(compiled_argument_bytes=int(m.argument_size_in_bytes), compiled_output_bytes=int(m.output_size_in_bytes),
                 compiled_temp_bytes=int(m.temp_size_in_bytes), compiled_alias_bytes=int(m.alias_size_in_bytes))
    parts["compiled_bytes"] = (parts["compiled_argument_bytes"] + parts["compiled_output_bytes"]
                               + parts["compiled_temp_bytes"] - parts["compiled_alias_bytes"])
    return parts


def timed(fn, s: ScalingSettings) -> tuple[float, list]:
    """The median of up to ``repeats`` calls of ``fn(i)`` (``i`` counts the calls; none once
    ``min_seconds`` were timed; the caller compiled first) and every call's seconds."""
    calls = iter(range(s.repeats))
    seconds, times, _ = timed_calls(lambda: fn(next(calls)), s.repeats, warmup=False, budget_s=s.min_seconds)
    return seconds, times


def _error(e: BaseException) -> str:
    return f"{type(e).__name__}: {str(e)[:400]}"


class Job:
    """One search to time: its problem, chain count and blocking, and its compiled kernel (built
    in the main thread or in a pool; ``compiled()`` waits for it)."""

    def __init__(self, problem, chains: int, s: ScalingSettings, chain_block: Optional[int] = None):
        self.problem, self.chains, self.chain_block = problem, int(chains), chain_block
        self.settings = search.SearchSettings(max_iter=s.max_iter, chain_block=chain_block,
                                              num_edges=problem.num_edges)
        self.params = search.Params.default()
        self.seed = s.seed
        self.lower_s = self.compile_s = None
        self._future = self._compiled = self._error = None

    def keys(self, i: int):
        return jax.random.split(jax.random.PRNGKey(self.seed + i), self.chains)

    def _compile(self, lowered):
        t0 = time.perf_counter()
        out = lowered.compile()
        self.compile_s = time.perf_counter() - t0
        return out

    def start(self, pool=None):
        """Trace and lower (here), then compile (in ``pool`` if given, else here)."""
        try:
            t0 = time.perf_counter()
            lowered = search.run_chains.lower(self.keys(0), self.problem.data, self.params, self.settings,
                                              self.problem.num_fingers)
            self.lower_s = time.perf_counter() - t0
            if pool is None:
                self._compiled = self._compile(lowered)
            else:
                self._future = pool.submit(self._compile, lowered)
        except Exception as e:  # e.g. out of memory while compiling: the record says so
            self._error = e

    def compiled(self):
        if self._compiled is None and self._error is None:
            if self._future is None:
                self.start()
            else:
                try:
                    self._compiled = self._future.result()
                except Exception as e:
                    self._error = e
        if self._error is not None:
            raise self._error
        return self._compiled


def search_record(job: Job, s: ScalingSettings, check: bool = True) -> tuple[dict, Optional[dict]]:
    """One search of ``job.chains`` chains (its kernel compiled before), and the final check
    where asked (up to ``check_up_to`` chains).  Returns the record and the final check's output
    of the last timed call (None without it)."""
    problem, chains = job.problem, job.chains
    rec = dict(chains=chains, variant="one call" if job.chain_block is None else f"chain_block={job.chain_block}",
               ok=False)
    checked = None
    try:
        compiled = job.compiled()
        rec.update(lower_s=job.lower_s, compile_s=job.compile_s, **compiled_memory(compiled))
        out = {}

        def run(i):
            out["state"] = compiled(job.keys(i), problem.data, job.params)[0]
            return out["state"].units

        median, times = timed(run, s)
        rec.update(search_s=median, search_times=times, chains_per_s=chains / median,
                   theta_evals_per_s=chains * search.evaluations_per_chain(job.settings, problem.data.num_levels) / median)
        rec.update(memory_now())
        if check and chains <= s.check_up_to:
            state = out.pop("state")
            units, q = np.asarray(state.units), np.asarray(state.quality)
            del state
            t0 = time.perf_counter()
            search.final_check(problem, units, job.params, q)  # its first call at this size compiles the exact R
            rec["check_first_s"] = time.perf_counter() - t0
            result = {}

            def check_once(i):
                result["c"] = search.final_check(problem, units, job.params, q)
                return 0

            median_c, times_c = timed(check_once, s)
            checked = result["c"]
            passed = int(np.sum(checked["reason"] == Reason.ACCEPTED))
            rec.update(check_s=median_c, check_times=times_c, passed=passed,
                       search_check_chains_per_s=chains / (median + median_c))
        rec["ok"] = True
    except Exception as e:  # out of memory, above all: recorded, the sweep goes on
        rec["error"] = _error(e)
    finally:
        job._compiled = job._future = None  # the executable is not needed again
        gc.collect()
    rec.update({k: v for k, v in memory_now().items() if k not in rec})
    return rec, checked


def realise_record(problem, rz, kernels, checked: dict, s: ScalingSettings, warm: bool) -> dict:
    """Realisation of ``realise_hypotheses`` hypotheses that passed the final check."""
    passed = np.flatnonzero(checked["reason"] == Reason.ACCEPTED)
    rec = dict(realise_hypotheses=s.realise_hypotheses, distinct_hypotheses=int(min(passed.size, s.realise_hypotheses)))
    if passed.size == 0:
        rec["realise_error"] = "no hypothesis passed the final check"
        return rec
    pick = passed[np.arange(s.realise_hypotheses) % passed.size]
    pos, nrm = checked["positions"][pick], checked["normals"][pick]
    try:
        if warm:  # the kernels' first call compiles (once per process: every fingertip space shares them)
            t0 = time.perf_counter()
            realisation.realise(rz, problem.manifold, pos, nrm, kernels=kernels)
            rec["realise_first_s"] = time.perf_counter() - t0
        result = {}

        def run(i):
            result["r"] = realisation.realise(rz, problem.manifold, pos, nrm, kernels=kernels)
            return 0

        median, times = timed(run, s)
        rec.update(realise_s=median, realise_times=times, hypotheses_per_s=s.realise_hypotheses / median,
                   realise_accepted=int(np.sum(result["r"]["ok"])))
    except Exception as e:
        rec["realise_error"] = _error(e)
    rec.update({f"realise_{k}": v for k, v in memory_now().items()})
    return rec


def slope(x, y) -> Optional[float]:
    """Least-squares slope of log y against log x over the finite positive pairs (None if < 2)."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    ok = np.isfinite(x) & np.isfinite(y) & (x > 0) & (y > 0)
    if np.unique(x[ok]).size < 2:
        return None
    return float(np.polyfit(np.log(x[ok]), np.log(y[ok]), 1)[0])


def fits(records: list) -> dict:
    """Growth exponents d log(quantity) / d log(size) of each sweep."""
    out = {}
    for sweep, size in (("chains", "chains"), ("units", "units")):
        rows = [r for r in records if r["sweep"] == sweep and r.get("ok")]
        if not rows:
            continue
        rows = [r for r in rows if r["variant"] == "one call"] or rows
        x = [r[size] for r in rows]
        f = {}
        for key in ("search_s", "chains_per_s", "check_s", "compiled_bytes", "compiled_temp_bytes",
                    "device_peak_bytes", "realise_s", "prepare_s"):
            got = [(a, r.get(key)) for a, r in zip(x, rows) if r.get(key) is not None]
            if len(got) >= 2:
                f[key] = slope(*zip(*got))
        big = [(a, r["search_s"]) for a, r in zip(x, rows) if "search_s" in r]
        if sweep == "chains" and len(big) >= 3:  # the upper half of the sizes, where a device is busy
            big = big[len(big) // 2:]
            f["search_s_upper_half"] = slope(*zip(*big))
        out[sweep] = dict(sizes=x, slopes=f)
    return out


def plot(result: dict, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    recs = [r for r in result["records"] if r.get("ok")]
    fig, axes = plt.subplots(1, 3, figsize=(12.0, 3.6))
    chains = [r for r in recs if r["sweep"] == "chains"]
    units = sorted([r for r in recs if r["sweep"] == "units"], key=lambda r: r["units"])
    for variant in sorted({r["variant"] for r in chains}):
        rows = [r for r in chains if r["variant"] == variant]
        axes[0].plot([r["chains"] for r in rows], [r["chains_per_s"] for r in rows], "o-", label=f"search, {variant}")
    rows = [r for r in chains if "search_check_chains_per_s" in r]
    axes[0].plot([r["chains"] for r in rows], [r["search_check_chains_per_s"] for r in rows], "s--",
                 label="search + final check")
    axes[0].set(xscale="log", yscale="log", xlabel="chains in one call", ylabel="chains per second")
    for key, label in (("compiled_bytes", "compiled search (XLA), all buffers"),
                       ("compiled_temp_bytes", "compiled search, temporaries"),
                       ("device_peak_bytes", "device peak (runtime, cumulative)"),
                       ("host_max_rss_bytes", "host max RSS (cumulative)")):
        rows = [r for r in chains if r.get(key)]
        if rows:
            axes[1].plot([r["chains"] for r in rows], [r[key] / 2**20 for r in rows], "o-", label=label)
    axes[1].set(xscale="log", yscale="log", xlabel="chains in one call", ylabel="MiB")
    if units:
        u = [r["units"] for r in units]
        axes[2].plot(u, [r["chains_per_s"] for r in units], "o-", label=f"search chains/s ({units[0]['chains']} chains)")
        rows = [r for r in units if "search_check_chains_per_s" in r]
        axes[2].plot([r["units"] for r in rows], [r["search_check_chains_per_s"] for r in rows], "s--",
                     label="search + final check chains/s")
        rows = [r for r in units if "hypotheses_per_s" in r]
        axes[2].plot([r["units"] for r in rows], [r["hypotheses_per_s"] for r in rows], "^-",
                     label=f"realisation hypotheses/s ({result['settings']['realise_hypotheses']})")
        ax2 = axes[2].twinx()
        rows = [r for r in units if r.get("compiled_bytes")]
        ax2.plot([r["units"] for r in rows], [r["compiled_bytes"] / 2**20 for r in rows], "k:")
        ax2.set_ylabel("compiled search MiB (dotted)")
        ax2.set_ylim(bottom=0)
        axes[2].set(xscale="log", yscale="log", xlabel="fingertip units", ylabel="per second")
    for ax in axes:
        ax.legend(fontsize=7)
    fig.suptitle(f"{result['object']} {result['radius']} on {result['device']} ({result['commit']}, {result['date']})",
                 fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=ROOT / "experiments" / "results")
    ap.add_argument("--quick", action="store_true", help="the 2-core CPU sizes (QUICK)")
    ap.add_argument("--sweeps", nargs="+", default=("chains", "units"), choices=("chains", "units"))
    ap.add_argument("--chains", type=int, nargs="+", default=None)
    ap.add_argument("--spacings", type=float, nargs="+", default=None)
    ap.add_argument("--compile-workers", type=int, default=None)
    ap.add_argument("--tag", default="", help="suffix of the result file names")
    ap.add_argument("--seed", type=int, default=None, help="seed of the chains' keys (default 0)")
    args = ap.parse_args(argv)
    s = QUICK if args.quick else ScalingSettings()
    changes = dict(chains=tuple(args.chains) if args.chains else None,
                   spacings=tuple(args.spacings) if args.spacings else None, compile_workers=args.compile_workers,
                   seed=args.seed)
    s = dataclasses.replace(s, **{k: v for k, v in changes.items() if v is not None})
    fsjax.enable_compilation_cache()
    device = jax.devices()[0]
    result = dict(benchmark="scaling", device=str(getattr(device, "device_kind", device)), platform=device.platform,
                  commit=provenance.commit(), date=time.strftime("%Y-%m-%d"), object=s.object, radius=s.radius,
                  mu=s.mu, quick=args.quick, settings=dataclasses.asdict(s), records=[],
                  memory_note=("device_peak_bytes is the runtime's peak since the process started (no reset): the "
                               "record's own peak only while the sizes grow; None on a CPU, where host_max_rss_bytes "
                               "(also cumulative) stands beside it; compiled_bytes is XLA's buffer assignment of the "
                               "compiled search (arguments + outputs + temporaries)"))
    name = f"scaling_{device.platform}{args.tag}"
    t_start = time.perf_counter()

    def save(rec):
        rec["elapsed_s"] = time.perf_counter() - t_start
        result["records"].append(rec)
        result["fits"] = fits(result["records"])
        provenance.write_json(args.out, name + ".json", result)
        brief = {k: (f"{v:.4g}" if isinstance(v, float) else v) for k, v in rec.items()
                 if k in ("sweep", "chains", "units", "variant", "compile_s", "search_s", "chains_per_s", "check_s",
                          "passed", "realise_s", "hypotheses_per_s", "compiled_bytes", "device_peak_bytes", "error")}
        print(brief, flush=True)

    # Every problem first (host work), then every kernel lowered and compiled (in a pool of
    # compile_workers threads: XLA compiles without the GIL), then the timed calls one by one.
    cloud = pointcloud.load_object(s.object)
    t0 = time.perf_counter()
    base = search.prepare(cloud, radius=s.radius, mu=s.mu)
    result["prepare_s"] = time.perf_counter() - t0
    print(f"{s.object} {s.radius}: {len(base.space)} units, levels {list(base.level_sizes)}, memo "
          f"{[list(m.quality.shape) for m in base.data.memo]} on {result['device']}, prepared in "
          f"{result['prepare_s']:.1f} s", flush=True)
    jobs = []  # (sweep, job, extra fields of its record)
    if "chains" in args.sweeps:
        for c in s.chains:
            jobs.append(("chains", Job(base, c, s), {}))
            if s.blocked and c > s.blocked:
                jobs.append(("chains", Job(base, c, s, chain_block=s.blocked), {}))
    if "units" in args.sweeps:
        top_only = [list(m.quality.shape) for m in base.data.memo] == [[20] * base.num_fingers]
        for spacing in s.spacings:
            extra = dict(spacing=spacing)
            t0 = time.perf_counter()
            try:
                if spacing == FingertipSettings().spacing and top_only and s.units_memo_tuples == 20 ** base.num_fingers:
                    problem, extra["prepare_s"] = base, result["prepare_s"]
                else:
                    problem = search.prepare(cloud, radius=s.radius, mu=s.mu, memo_tuples=s.units_memo_tuples,
                                             fingertip_settings=FingertipSettings(spacing=spacing))
                    extra["prepare_s"] = time.perf_counter() - t0
            except Exception as e:
                save(dict(extra, sweep="units", ok=False, error=_error(e)))
                continue
            extra.update(units=len(problem.space), candidates=int(len(problem.space.variance)),
                         level_sizes=list(problem.level_sizes),
                         memo_shapes=[list(m.quality.shape) for m in problem.data.memo])
            print(f"units sweep: spacing {spacing}: {extra['units']} units, levels {extra['level_sizes']}, "
                  f"prepared in {extra['prepare_s']:.1f} s", flush=True)
            shared = next((j for sw, j, _ in jobs if sw == "chains" and j.problem is problem
                           and j.chains == s.units_chains and j.chain_block is None), None)
            jobs.append(("units", shared or Job(problem, s.units_chains, s), extra))
    # the chain counts above the units sweep's run last: the largest, likeliest to fail or to be cut off
    order = sorted(range(len(jobs)), key=lambda i: (jobs[i][0] == "chains" and jobs[i][1].chains > s.units_chains, i))
    jobs = [jobs[i] for i in order]
    pool = ThreadPoolExecutor(s.compile_workers) if s.compile_workers > 1 else None
    if pool is not None:
        started = set()
        for _, job, _ in jobs:
            if id(job) not in started:
                job.start(pool)
                started.add(id(job))
        print(f"{len(started)} kernels lowered, compiling in {s.compile_workers} threads", flush=True)
        t0 = time.perf_counter()
        for _, job, _ in jobs:  # every compile done before anything is timed (they load the host)
            try:
                job.compiled()
            except Exception:
                pass  # its record gets the error
        result["compile_wall_s"] = time.perf_counter() - t0
        print(f"compiled in {result['compile_wall_s']:.1f} s", flush=True)

    rz = kernels = None
    warm = True
    done = {}
    for sweep, job, extra in jobs:
        if id(job) in done:  # the chain sweep's record of the units sweep's problem and count
            got, checked = dict(done[id(job)][0]), done[id(job)][1]
            got.pop("elapsed_s", None)
            got["shared_with_chain_sweep"] = True
        else:
            got, checked = search_record(job, s)
            done[id(job)] = (got, checked)
        rec = dict(got, sweep=sweep, units=len(job.problem.space), level_sizes=list(job.problem.level_sizes))
        rec.update(extra)
        if sweep == "units" and checked is not None:
            if rz is None:
                rz = realisation.for_problem(base, settings=realisation.THROUGHPUT_SETTINGS)  # the same object throughout
                kernels = realisation.Kernels.build(rz)
            rec.update(realise_record(job.problem, rz, kernels, checked, s, warm))
            warm = False
        save(rec)
    if pool is not None:
        pool.shutdown()

    result["fits"] = fits(result["records"])
    result["total_s"] = time.perf_counter() - t_start
    provenance.write_json(args.out, name + ".json", result)
    for sweep, f in result["fits"].items():
        print(f"growth exponents against {sweep} ({f['sizes']}): "
              + ", ".join(f"{k} {v:.2f}" for k, v in f["slopes"].items() if v is not None))
    print(f"wrote {plot(result, args.out / (name + '.png'))}; {result['total_s']:.0f} s in all")


if __name__ == "__main__":
    main()
