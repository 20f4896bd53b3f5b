"""``fsjax bench``: the end-to-end benchmark, grasps that hold per second.

Per (object, radius): the problem is prepared from the disk caches (fingertip space,
hierarchy, manifold, memo tables), one warm-up call compiles every shape (a block of the same
size, so the timed calls compile nothing), then two timed calls of :func:`fsjax.synthesize`:
``num_grasps`` accepted grasps (the paper's verdict: realised touching only at the pads, force
closed, bearing the load) and ``num_grasps`` that also pass the dynamic test.  Each record
carries ``device`` (as the runtime names it), ``platform``, ``commit``, ``date``,
``stable_grasps_per_s``, ``dynamic_grasps_per_s``, the funnel and the time of every stage; the
records are appended to ``e2e_<platform>.json`` as they finish, and ``e2e_<platform>.png``
plots this run's.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Optional

import jax

__all__ = ["BenchSettings", "QUICK", "bench_case", "run"]


@dataclasses.dataclass(frozen=True)
class BenchSettings:
    """Sizes of the benchmark (the issue's: 1,000 grasps of the bunny at r1 and r2)."""

    cases: tuple = (("bunny", "r1"), ("bunny", "r2"))
    num_grasps: int = 1000
    block: Optional[int] = None  # chains per block (None: fsjax.synthesize's choice)
    mu: float = 0.5
    max_iter: int = 100  # maxIter of Alg. 1
    manifold_samples: Optional[int] = None  # None: the manifold's default size


QUICK = BenchSettings(cases=(("bunny", "r1"),), num_grasps=100)  # CPU sizes


def bench_case(obj: str, radius: str, s: BenchSettings) -> dict:
    """One case's record (see the module's docstring)."""
    from fsjax import evaluation, reachability, search

    t0 = time.perf_counter()
    manifold = None if s.manifold_samples is None else reachability.ReachabilitySettings(num_samples=s.manifold_samples)
    problem = search.prepare(obj, radius=radius, mu=s.mu, manifold_settings=manifold)
    rec = dict(object=obj, radius=radius, mu=s.mu, units=len(problem.space), requested=s.num_grasps,
               max_iter=s.max_iter, prepare_s=time.perf_counter() - t0)
    settings = search.SearchSettings(max_iter=s.max_iter)
    block = s.block or evaluation.default_block(s.num_grasps)
    t0 = time.perf_counter()
    evaluation.synthesize_grasps(problem, jax.random.PRNGKey(99), 1, block=block, settings=settings, max_chains=1,
                                 dynamic=True)
    rec.update(warmup_s=time.perf_counter() - t0, block=block)
    for label, dyn in (("stable", False), ("dynamic", True)):
        res = evaluation.synthesize_grasps(problem, jax.random.PRNGKey(0), s.num_grasps, block=block,
                                           settings=settings, dynamic=dyn)
        st = res.batch.stats
        rec[f"{label}_grasps_per_s"] = st["grasps_per_s"]
        rec[label] = {k: st[k] for k in ("found", "blocks", "chains_run", "seconds", "message")}
        rec[label]["funnel"] = st["funnel"]
        rec[label]["times"] = {k: round(v, 3) for k, v in res.times.items()}
    return rec


def _plot(records: list, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [f"{r['object']} {r['radius']}" for r in records]
    x = range(len(names))
    fig, ax = plt.subplots(figsize=(max(4.0, 1.6 * len(names)), 3.2))
    ax.bar([i - 0.2 for i in x], [r["stable_grasps_per_s"] for r in records], 0.4, label="accepted")
    ax.bar([i + 0.2 for i in x], [r["dynamic_grasps_per_s"] for r in records], 0.4,
           label="also held in the dynamic test")
    ax.set_xticks(list(x), names)
    ax.set_ylabel("grasps that hold per second")
    first = records[0]
    ax.set_title(f"fsjax end to end on {first['device']} ({first['commit']}, {first['date']})", fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def run(settings: BenchSettings, out, progress=print) -> list:
    """Every case of ``settings``: records appended to ``out/e2e_<platform>.json`` as they
    finish, the plot written, a line per case printed; returns this run's records."""
    from fsjax._provenance import commit

    device = jax.devices()[0]
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"e2e_{device.platform}.json"
    result = json.loads(path.read_text()) if path.exists() else dict(records=[])
    mine = []
    for obj, radius in settings.cases:
        rec = bench_case(obj, radius, settings)
        rec.update(device=str(getattr(device, "device_kind", device)), platform=device.platform,
                   commit=commit(), date=time.strftime("%Y-%m-%d"))
        result["records"].append(rec)
        mine.append(rec)
        path.write_text(json.dumps(result, indent=1, default=float))
        progress(f"{obj:<12} {radius:<3} {rec['stable_grasps_per_s']:>9.2f} {rec['dynamic_grasps_per_s']:>9.2f}"
                 f"   ({rec['stable']['found']}/{settings.num_grasps} in {rec['stable']['seconds']:.1f} s, "
                 f"{rec['dynamic']['found']} in {rec['dynamic']['seconds']:.1f} s)")
    progress(f"wrote {path} and {_plot(mine, out / f'e2e_{device.platform}.png')}")
    return mine
