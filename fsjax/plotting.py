"""Figures of the fingertip space and its hierarchy, like the paper's Fig. 3 and Fig. 5.

matplotlib with the Agg backend (no display needed) for the PNGs; :func:`interactive_view`
needs the optional ``plotly`` (``pip install fsjax[view]``).  Host-side only.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["interactive_view", "plot_fingertip_space", "plot_grasps"]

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


_QUADS = np.array([[0, 1, 3, 2], [4, 5, 7, 6], [0, 1, 5, 4], [2, 3, 7, 6], [0, 2, 6, 4], [1, 3, 7, 5]])


def plot_grasps(cloud, rz, grasps, path, *, titles=None, max_points: int = 6000, suptitle=None):
    """A row of 3-D views, one per grasp: the object's points, the hand's boxes, the contacts.

    Args:
      cloud: the object (:class:`fsjax.PointCloud`).
      rz: the :class:`fsjax.realisation.Realiser` (hand geometry and kinematics).
      grasps: a list of dicts with ``hand_rot (3, 3)``, ``hand_pos (3,)``, ``hand_qpos (J,)``,
        ``planned (K, 3)`` and optionally ``realised (K, 3)`` (all in the object frame).
      path: PNG to write.
    """
    from fsjax.realisation import hand_boxes

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    n = max(1, len(grasps))
    fig = plt.figure(figsize=(4.2 * n, 4.4))
    rng = np.random.default_rng(0)
    pts = cloud.points
    if len(pts) > max_points:
        pts = pts[rng.choice(len(pts), max_points, replace=False)]
    for i, g in enumerate(grasps):
        ax = fig.add_subplot(1, n, i + 1, projection="3d")
        ax.scatter(*pts.T, s=0.6, c="0.55", alpha=0.35, depthshade=False)
        corners = hand_boxes(rz, g["hand_rot"], g["hand_pos"], g["hand_qpos"])  # (G, 8, 3)
        pads = set(np.asarray(rz.pad_geom).tolist())
        for gi, box in enumerate(corners):
            is_pad = gi in pads
            poly = Poly3DCollection(box[_QUADS], facecolor=("tab:orange" if is_pad else "tab:blue"),
                                    edgecolor="k", linewidths=0.2, alpha=0.8 if is_pad else 0.3)
            ax.add_collection3d(poly)
        planned = np.asarray(g["planned"])
        ax.scatter(*planned.T, s=40, c="red", marker="o", depthshade=False, label="planned $C_g^*$")
        if g.get("realised") is not None:
            ax.scatter(*np.asarray(g["realised"]).T, s=40, c="lime", marker="^", depthshade=False,
                       label="realised $C_g^+$")
        centre = cloud.centroid
        span = 0.6 * max(np.ptp(cloud.points, axis=0).max(), 0.15)
        ax.set_xlim(centre[0] - span, centre[0] + span)
        ax.set_ylim(centre[1] - span, centre[1] + span)
        ax.set_zlim(centre[2] - span, centre[2] + span)
        ax.set_box_aspect((1, 1, 1))
        ax.set_axis_off()
        if titles is not None:
            ax.set_title(titles[i], fontsize=9)
        if i == 0:
            ax.legend(loc="lower left", fontsize=7)
    if suptitle:
        fig.suptitle(suptitle, fontsize=10)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path


# The 12 triangles of a box whose 8 corners are ordered as fsjax.realisation.hand_boxes gives them.
_BOX_TRIANGLES = np.array([q[[0, 1, 2]] for q in _QUADS] + [q[[0, 2, 3]] for q in _QUADS])


def _cell_labels(hierarchy, level: int, num_units: int) -> np.ndarray:
    """(U,) the cell of ``level`` each fingertip unit lies in."""
    label = np.empty(num_units, np.int64)
    for j in range(hierarchy.level_sizes[level]):
        label[hierarchy.members(level, j)] = j
    return label


def interactive_view(space, hierarchy=None, *, rz=None, grasp=None, max_points: int = 20000,
                     title: str | None = None):
    """An interactive 3-D view (plotly) of an object, its fingertip space, every level of its
    hierarchy and one grasp with the hand: each is a legend entry that shows or hides it.

    Args:
      space: a :class:`~fsjax.fingertip.FingertipSpace`; its candidates are drawn as units
        (blue) and rejected points (red, hidden at first).
      hierarchy: its :class:`~fsjax.hierarchy.FingertipHierarchy` (optional): per level the
        units coloured by cell and the cells' representatives; the top level shown at first.
      rz: the :class:`fsjax.realisation.Realiser` whose hand is drawn (with ``grasp``).
      grasp: a dict like :func:`plot_grasps`' (``hand_rot``, ``hand_pos``, ``hand_qpos``,
        ``planned (K, 3)``, optionally ``realised (K, 3)``); without ``rz`` only the contacts.
      max_points: the cloud shows at most this many points (evenly strided).

    Returns:
      a ``plotly.graph_objects.Figure`` (``fig.show()`` in a notebook, ``fig.write_html(path)``).
    """
    try:
        import plotly.graph_objects as go
    except ImportError as error:
        raise ImportError("interactive_view needs plotly: pip install 'fsjax[view]' (or plotly)") from error

    def points(xyz, name, colour, size, visible=True, **marker):
        xyz = np.asarray(xyz, np.float64).reshape(-1, 3)
        return go.Scatter3d(x=xyz[:, 0], y=xyz[:, 1], z=xyz[:, 2], mode="markers", name=name,
                            visible=True if visible else "legendonly",
                            marker=dict(size=size, color=colour, **marker))

    cloud = space.cloud
    traces = [points(cloud.points[:: max(1, len(cloud) // max_points)], f"cloud ({len(cloud)} points)",
                     "rgb(150,150,150)", 1.5, opacity=0.5)]
    traces.append(points(cloud.points[~space.accepted], f"rejected ({int((~space.accepted).sum())})",
                         "rgb(214,39,40)", 2, visible=False))
    traces.append(points(space.positions, f"units ({len(space)})", "rgb(31,119,180)", 2.5))
    if hierarchy is not None:
        for level in range(hierarchy.num_levels):
            top = level == hierarchy.num_levels - 1
            label = _cell_labels(hierarchy, level, len(space))
            traces.append(points(space.positions, f"level {level}: {hierarchy.level_sizes[level]} cells",
                                 label, 3, visible=top, colorscale="Turbo"))
            traces.append(points(hierarchy.positions[level], f"level {level} representatives",
                                 np.arange(hierarchy.level_sizes[level]), 6, visible=top, colorscale="Turbo",
                                 line=dict(color="black", width=1)))
    if grasp is not None:
        if rz is not None:
            from fsjax.realisation import hand_boxes

            corners = hand_boxes(rz, grasp["hand_rot"], grasp["hand_pos"], grasp["hand_qpos"])  # (G, 8, 3)
            pads = np.isin(np.arange(len(corners)), np.asarray(rz.pad_geom))
            for is_pad, name, colour in ((False, "hand", "rgb(31,119,180)"), (True, "fingertip pads", "rgb(255,127,14)")):
                boxes = corners[pads == is_pad]
                if not len(boxes):
                    continue
                faces = (_BOX_TRIANGLES[None] + 8 * np.arange(len(boxes))[:, None, None]).reshape(-1, 3)
                xyz = boxes.reshape(-1, 3)
                traces.append(go.Mesh3d(x=xyz[:, 0], y=xyz[:, 1], z=xyz[:, 2], i=faces[:, 0], j=faces[:, 1],
                                        k=faces[:, 2], name=name, color=colour, opacity=0.9 if is_pad else 0.35,
                                        showlegend=True, flatshading=True))
        traces.append(points(grasp["planned"], "planned contacts C_g*", "red", 7, symbol="circle"))
        if grasp.get("realised") is not None:
            traces.append(points(grasp["realised"], "realised contacts C_g+", "lime", 7, symbol="diamond"))
    fig = go.Figure(traces)
    fig.update_layout(title=title or f"{cloud.name}: fingertip space (r = {1e3 * space.radius:.1f} mm)",
                      scene=dict(aspectmode="data", xaxis_title="x (m)", yaxis_title="y (m)", zaxis_title="z (m)"),
                      legend=dict(itemsizing="constant"), margin=dict(l=0, r=0, t=40, b=0))
    return fig
