"""End to end: grasps that hold per second, asked for as grasps (``fsjax.synthesize``).

    python experiments/bench_e2e.py --out experiments/results                     # bunny r1, r2
    python experiments/bench_e2e.py --cases bunny:r1 --grasps 100 --out /tmp/e2e  # a CPU size

The same as ``fsjax bench`` (:mod:`fsjax.bench`, which this calls): per case a warm-up block,
then ``--grasps`` accepted grasps and as many that pass the dynamic test, appended to
``e2e_<platform>.json`` with device, commit, date and both rates, and plotted.
"""

from __future__ import annotations

import sys

from fsjax.cli import main

if __name__ == "__main__":
    sys.exit(main(["bench", *sys.argv[1:]]))
