"""Per test file: wall time (pytest's --durations), and how much of it JAX spent tracing,
lowering and compiling; then the programs compiled more than once with the same shapes.

    python experiments/suite_compiles/summarise.py COMPILE_LOG_FOLDER PYTEST_LOG
"""

import argparse
import collections
import re
from pathlib import Path

KINDS = {"tracing": "trace", "MLIR": "lower", "XLA compilation": "compile"}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folder", type=Path)
    ap.add_argument("pytest_log", type=Path)
    ap.add_argument("--top", type=int, default=25, help="list this many of the longest compiles")
    args = ap.parse_args(argv)
    per_file = collections.defaultdict(lambda: collections.Counter())
    compiles = collections.defaultdict(list)  # (program, shapes) -> [(s, process, test)]
    for f in sorted(args.folder.glob("*.log")):
        shapes = None
        for line in f.read_text().splitlines():
            parts = line.split("|", 2)
            if len(parts) < 3:
                continue
            _, test, msg = parts
            if msg.startswith("Compiling "):
                shapes = msg.split(". Argument mapping")[0]
                continue
            m = re.search(r"in ([0-9.]+) sec", msg)
            kind = next((v for k, v in KINDS.items() if k in msg), None)
            if not (m and kind):
                continue
            per_file[test.split("::")[0]][kind] += float(m.group(1))
            if kind == "compile" and shapes:
                compiles[shapes].append((float(m.group(1)), f.stem, test.split("::")[-1]))
    durations = collections.Counter()
    for m in re.finditer(r"^([0-9.]+)s (?:call|setup|teardown)\s+(tests/\S+?)::", args.pytest_log.read_text(), re.M):
        durations[m.group(2)] += float(m.group(1))
    print(f"{'file':34s} {'wall':>7s} {'compile':>8s} {'trace':>6s} {'lower':>6s} {'rest':>7s}")
    for name, wall in durations.most_common():
        c = per_file.get(name, collections.Counter())
        rest = wall - c["compile"] - c["trace"] - c["lower"]
        print(f"{name:34s} {wall:7.1f} {c['compile']:8.1f} {c['trace']:6.1f} {c['lower']:6.1f} {rest:7.1f}")
    total = sum(per_file.values(), collections.Counter())
    print(f"all: wall {sum(durations.values()):.0f} s, compile {total['compile']:.0f}, trace {total['trace']:.0f}, "
          f"lower {total['lower']:.0f}")
    print("\ncompiled more than once with the same shapes (the sharding job's partitioned programs among them):")
    for shapes, runs in sorted(compiles.items(), key=lambda kv: -sum(r[0] for r in kv[1][1:])):
        if len(runs) > 1 and max(r[0] for r in runs) > 1:
            print(f"  {sum(r[0] for r in runs[1:]):6.1f} s again: {shapes[:120]}")
            for s, proc, test in runs:
                print(f"      {s:6.1f} s  process {proc}  {test[:70]}")
    print(f"\nthe {args.top} longest compiles:")
    flat = sorted(((s, proc, test, shapes) for shapes, runs in compiles.items() for s, proc, test in runs),
                  reverse=True)
    for s, proc, test, shapes in flat[:args.top]:
        print(f"  {s:6.1f} s  {test[:60]:60s} {shapes[10:110]}")


if __name__ == "__main__":
    main()
