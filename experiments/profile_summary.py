"""Where a jitted call spends its device time: a JAX profiler trace, summarised.

    from profile_summary import profile_call
    summary = profile_call(lambda: fn(*args), out_dir)   # runs fn once under the profiler

The trace (an XSpace) is read back with ``jax.profiler.ProfileData`` and its device planes'
events are summed by name: per line (on a GPU "XLA Ops", "XLA Modules", the streams), the
total, the number of events and the top ops by time, each with the stats of its first event
(``tf_op`` there names the JAX source op).  A host-only trace (CPU) summarises the host
planes instead.  Returns a JSON-ready dict.
"""

from __future__ import annotations

import collections
import glob
import os
import tempfile
import time

import jax


def _stats(event) -> dict:
    out = {}
    try:
        for name, value in event.stats:
            out[str(name)] = str(value)[:300]
    except Exception as error:  # stats of an unknown type: note it, go on
        out["_error"] = repr(error)[:200]
    return out


def summarise_xspace(path: str, top: int = 40) -> dict:
    from jax.profiler import ProfileData

    pd = ProfileData.from_file(path)
    planes = [p for p in pd.planes if p.name.startswith("/device:")]
    on_device = bool(planes)
    if not planes:
        planes = [p for p in pd.planes if p.name.startswith("/host:CPU")]
    result = dict(file=os.path.basename(path), bytes=os.path.getsize(path), device_planes=on_device, planes=[])
    for plane in planes:
        lines = []
        for line in plane.lines:
            total = collections.Counter()
            count = collections.Counter()
            first = {}
            start, end = None, None
            for e in line.events:
                d = float(e.duration_ns)
                total[e.name] += d
                count[e.name] += 1
                if e.name not in first:
                    first[e.name] = e
                s = float(e.start_ns)
                start = s if start is None else min(start, s)
                end = s + d if end is None else max(end, s + d)
            if not count:
                continue
            busy = sum(total.values())
            ops = [dict(name=n, ms=t / 1e6, count=count[n], share=t / busy if busy else 0.0,
                        stats=_stats(first[n])) for n, t in total.most_common(top)]
            lines.append(dict(line=line.name, events=sum(count.values()), distinct=len(count),
                              busy_ms=busy / 1e6, span_ms=(end - start) / 1e6, top=ops))
        result["planes"].append(dict(plane=plane.name, lines=lines))
    return result


def profile_call(fn, out_dir: str | None = None, top: int = 40) -> dict:
    """Run ``fn()`` (blocking on its result) once under the profiler and summarise the trace."""
    trace_dir = tempfile.mkdtemp(prefix="fsjax_trace_", dir=out_dir)
    t0 = time.perf_counter()
    jax.profiler.start_trace(trace_dir)
    try:
        jax.block_until_ready(fn())
    finally:
        jax.profiler.stop_trace()
    wall = time.perf_counter() - t0
    paths = sorted(glob.glob(os.path.join(trace_dir, "**", "*.xplane.pb"), recursive=True))
    if not paths:
        return dict(error=f"no .xplane.pb under {trace_dir}", wall_s=wall)
    summary = summarise_xspace(paths[-1], top)
    summary["wall_s"] = wall
    return summary


def print_summary(summary: dict, lines: int = 25) -> None:
    for plane in summary.get("planes", []):
        for ln in plane["lines"]:
            print(f"{plane['plane']} | {ln['line']}: {ln['events']} events ({ln['distinct']} distinct), "
                  f"busy {ln['busy_ms']:.1f} ms over {ln['span_ms']:.1f} ms")
            if ln["events"] < 50:
                continue
            for op in ln["top"][:lines]:
                where = op["stats"].get("tf_op", "") or op["stats"].get("long_name", "")
                print(f"    {op['ms']:9.2f} ms {op['share']:6.1%} x{op['count']:<6} {op['name'][:48]:48} {where[:110]}")
