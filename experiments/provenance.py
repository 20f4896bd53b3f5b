"""Provenance for the experiments' result files: the commit (``fsjax._provenance.commit``, one
helper for the library's benchmark and every script here) and a JSON writer.
"""

from __future__ import annotations

from pathlib import Path

from fsjax._provenance import commit  # noqa: F401  (re-exported for the scripts)


def write_json(folder: Path, name: str, result: dict) -> Path:
    """Write one experiment's result dict as ``folder/name`` (indented JSON) and say where."""
    import json

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / name
    path.write_text(json.dumps(result, indent=1))
    print(f"wrote {path}")
    return path


def save_figure(fig, path: Path, dpi: int = 120) -> Path:
    """Lay out, save and close a matplotlib figure, and say where."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    print(f"wrote {path}")
    return path
