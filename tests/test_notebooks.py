"""The notebooks run at tiny sizes, so that they cannot rot unnoticed.

Each notebook's code cells run in order in a fresh interpreter (this file run as a script),
sharing one namespace as a kernel would, with ``FSJAX_NOTEBOOK_SIZE=test`` (the notebooks'
first code cell picks its small sizes from it) and matplotlib drawing off screen; each
notebook's last cell asserts on its own results.  The notebooks are kept without outputs, so
that no saved output can contradict the code.
"""

from __future__ import annotations

import json
import linecache
import os
import subprocess
import sys
import traceback
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.ipynb"))


def code_cells(path: Path) -> list[str]:
    """The sources of a notebook's code cells, in order (nbformat 4: a string or a list of lines)."""
    cells = json.loads(Path(path).read_text())["cells"]
    return [c["source"] if isinstance(c["source"], str) else "".join(c["source"])
            for c in cells if c["cell_type"] == "code"]


def run_cells(path: Path) -> None:
    """Executes the code cells of ``path`` one after the other in one namespace."""
    namespace = {"__name__": "__main__"}
    for i, source in enumerate(code_cells(path), start=1):
        name = f"{Path(path).name}, code cell {i}"
        # for tracebacks: the cell has no file
        linecache.cache[name] = (len(source), None, source.splitlines(keepends=True), name)
        exec(compile(source, name, "exec"), namespace)


# The runs come first: pytest-xdist (--dist loadfile) gives a worker its next file when two
# of its tests are left, which should then be the cheap checks below, not the runs.
@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_runs(path, tmp_path):
    env = dict(os.environ, FSJAX_NOTEBOOK_SIZE="test", MPLBACKEND="Agg")
    # the notebook imports this checkout's fsjax; its caches are the suite's (conftest.py)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH")) if p)
    done = subprocess.run([sys.executable, __file__, str(path)], cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, f"{path.name} failed:\n{done.stdout[-4000:]}\n{done.stderr[-6000:]}"


def test_every_notebook_is_found():
    assert {p.stem for p in NOTEBOOKS} >= {"quickstart", "sweeps"}


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_is_saved_without_outputs(path):
    cells = json.loads(path.read_text())["cells"]
    stale = [i for i, c in enumerate(cells) if c["cell_type"] == "code" and (c["outputs"] or c["execution_count"])]
    assert not stale, f"{path.name}: cells {stale} (from 0) carry outputs; clear them before committing"


if __name__ == "__main__":
    try:
        run_cells(Path(sys.argv[1]))
    except Exception:
        traceback.print_exc()  # linecache's copy of the cells: the failing line is shown
        sys.exit(1)
