"""The commit a measurement ran on, for result files (the library's benchmark and the
experiments' scripts share it).

``$FSJAX_COMMIT`` wins (the device machine's copy of the tree has no ``.git``: pass it on the
command line, ``FSJAX_COMMIT=$(git rev-parse --short HEAD)`` composed where the repository
is); else ``git rev-parse`` in this repository, with ``+dirty`` when any of ``paths`` has
uncommitted changes; else "unknown".
"""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def commit(*paths: str) -> str:
    if os.environ.get("FSJAX_COMMIT"):
        return os.environ["FSJAX_COMMIT"]
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              cwd=ROOT, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    if paths:
        dirty = subprocess.run(["git", "status", "--porcelain", "--", *paths], capture_output=True,
                               text=True, cwd=ROOT).stdout.strip()
        head += "+dirty" if dirty else ""
    return head
