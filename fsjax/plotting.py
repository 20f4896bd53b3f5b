"""Figures of the fingertip space and its hierarchy, like the paper's Fig. 3 and Fig. 5.

matplotlib with the Agg backend (no display needed); host-side only.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["plot_fingertip_space"]

# The bundled meshes' up axes: the Stanford bunny is y-up, the others z-up.
UP_AXIS = {"bunny": 1}


def _view(points: np.ndarray, up: int) -> np.ndarray:
    """Reorders coordinates so that ``up`` becomes the plot's vertical axis."""
    others = [a for a in range(3) if a != up]
    return points[:, others + [up]]


def plot_fingertip_space(space, hierarchy=None, path=None, *, cloud=None, top_level=None,
                         title: str | None = None, up: int | None = None, max_points=20000):
    """Draws, side by side: the cloud, the units (blue) and rejected candidates (red), and the
    top cells of the hierarchy in distinct colours (Fig. 3).

    Args:
      space: a :class:`~fsjax.fingertip.FingertipSpace`.
      hierarchy: a :class:`~fsjax.hierarchy.FingertipHierarchy` of ``space`` (optional).
      path: where to save the PNG (None: do not save).
      cloud: the dense input cloud for the first panel (default: the candidates).
      top_level: the hierarchy level whose cells are coloured (default ``l - 1``, the top).
      title: figure title.
      up: the object's vertical axis (0, 1, 2); default from the cloud's name.
      max_points: the first panel shows at most this many points (evenly strided).

    Returns:
      The matplotlib figure.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    name = space.cloud.name
    up = UP_AXIS.get(name, 2) if up is None else up
    dense = space.cloud if cloud is None else cloud
    panels = 3 if hierarchy is not None else 2
    fig = plt.figure(figsize=(5 * panels, 5.2))
    everything = _view(dense.points, up)
    centre = 0.5 * (everything.min(axis=0) + everything.max(axis=0))
    half = 0.5 * (everything.max(axis=0) - everything.min(axis=0)).max()

    def axes(k, label):
        ax = fig.add_subplot(1, panels, k, projection="3d")
        ax.set_title(label, fontsize=10)
        ax.set_xlim(centre[0] - half, centre[0] + half)
        ax.set_ylim(centre[1] - half, centre[1] + half)
        ax.set_zlim(centre[2] - half, centre[2] + half)
        ax.set_box_aspect((1, 1, 1))
        ax.view_init(elev=20, azim=-60)
        ax.set_axis_off()
        return ax

    shown = everything[:: max(1, len(everything) // max_points)]
    ax = axes(1, f"point cloud ({len(dense)} points)")
    ax.scatter(*shown.T, s=0.3, c="0.4", alpha=0.5, linewidths=0)

    ax = axes(2, f"units {len(space)} (blue), rejected {int((~space.accepted).sum())} (red)")
    candidates = _view(space.cloud.points, up)
    ax.scatter(*candidates[~space.accepted].T, s=3, c="tab:red", linewidths=0)
    ax.scatter(*candidates[space.accepted].T, s=3, c="tab:blue", linewidths=0)

    if hierarchy is not None:
        level = hierarchy.num_levels - 1 if top_level is None else top_level
        z = hierarchy.level_sizes[level]
        colours = plt.get_cmap("tab20" if z <= 20 else "hsv")(np.linspace(0, 1, z, endpoint=z > 20))
        label = np.empty(len(space), np.int64)
        for j in range(z):
            label[hierarchy.members(level, j)] = j
        ax = axes(3, f"{z} cells of level {level} (eta = {hierarchy.eta:g})")
        units = _view(space.positions, up)
        ax.scatter(*units.T, s=4, c=colours[label], linewidths=0)
        reps = _view(hierarchy.positions[level], up)
        ax.scatter(*reps.T, s=30, c=colours, edgecolors="k", linewidths=0.6)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    if path is not None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, dpi=110)
    return fig
