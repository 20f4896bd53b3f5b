"""The figures: the interactive 3-D view's parts are the object's, its hierarchy's and the
hand's own geometry, and the PNGs are written."""

from __future__ import annotations

import numpy as np
import pytest

from fsjax import plotting, realisation
from fsjax.fingertip import fingertip_space
from fsjax.hand import barrett
from fsjax.hierarchy import build_hierarchy
from fsjax.pointcloud import load_object

from cases import BALL_SETTINGS, ball

go = pytest.importorskip("plotly.graph_objects")


@pytest.fixture(scope="module")
def bunny():
    space = fingertip_space(load_object("bunny", num_points=5000), "r2")
    return space, build_hierarchy(space)


@pytest.fixture(scope="module")
def grasp():
    rz = realisation.Realiser.build(barrett(), ball(), BALL_SETTINGS)
    q = np.array([0.3, 0.8, 0.8, 0.8, 0.2, 0.2, 0.2, 0.0])[: len(barrett().joint_names)]
    rot = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    return rz, dict(hand_rot=rot, hand_pos=np.array([0.01, -0.02, 0.03]), hand_qpos=q,
                    planned=np.eye(3) * 0.04, realised=np.eye(3) * 0.041)


def _xyz(trace) -> np.ndarray:
    return np.stack([np.asarray(trace.x), np.asarray(trace.y), np.asarray(trace.z)], axis=-1)


def _area(vertices: np.ndarray, faces: np.ndarray) -> float:
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    return 0.5 * float(np.linalg.norm(np.cross(b - a, c - a), axis=1).sum())


def test_view_draws_the_units_and_every_level(bunny):
    space, tree = bunny
    fig = plotting.interactive_view(space, tree)
    by_name = {t.name: t for t in fig.data}
    units = by_name[f"units ({len(space)})"]
    np.testing.assert_allclose(_xyz(units), space.positions)
    rejected = by_name[f"rejected ({int((~space.accepted).sum())})"]
    np.testing.assert_allclose(_xyz(rejected), space.cloud.points[~space.accepted])
    assert rejected.visible == "legendonly"
    for level, size in enumerate(tree.level_sizes[:-1]):
        cells = by_name[f"level {level}: {size} cells"]
        label = np.asarray(cells.marker.color)
        # the units of one cell share its colour, one colour per cell
        assert len(np.unique(label)) == size
        for node in range(0, size, max(1, size // 5)):
            assert np.all(label[tree.members(level, node)] == node)
        reps = by_name[f"level {level} representatives"]
        np.testing.assert_allclose(_xyz(reps), tree.positions[level])
        top = level == tree.num_levels - 1
        assert (cells.visible is True) == top and (reps.visible is True) == top


def test_view_draws_the_hand_as_its_boxes(grasp, bunny):
    rz, g = grasp
    fig = plotting.interactive_view(bunny[0], rz=rz, grasp=g)
    meshes = {t.name: t for t in fig.data if isinstance(t, go.Mesh3d)}
    corners = realisation.hand_boxes(rz, g["hand_rot"], g["hand_pos"], g["hand_qpos"])
    pads = np.isin(np.arange(len(corners)), np.asarray(rz.pad_geom))
    for name, rows in (("hand", ~pads), ("fingertip pads", pads)):
        mesh = meshes[name]
        vertices = _xyz(mesh)
        faces = np.stack([mesh.i, mesh.j, mesh.k], axis=-1)
        np.testing.assert_allclose(vertices, corners[rows].reshape(-1, 3))
        assert len(faces) == 12 * rows.sum()
        # the triangles tile every box's six faces: their areas add up to the boxes' surface
        edges = [np.linalg.norm(corners[rows][:, e] - corners[rows][:, 0], axis=-1) for e in (1, 2, 4)]
        a, b, c = edges
        np.testing.assert_allclose(_area(vertices, faces), float(np.sum(2 * (a * b + b * c + c * a))), rtol=1e-9)
    names = [t.name for t in fig.data]
    assert "planned contacts C_g*" in names and "realised contacts C_g+" in names
    planned = next(t for t in fig.data if t.name == "planned contacts C_g*")
    np.testing.assert_allclose(_xyz(planned), g["planned"])


def test_view_without_plotly_names_the_extra(bunny, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "plotly", None)
    monkeypatch.setitem(sys.modules, "plotly.graph_objects", None)
    with pytest.raises(ImportError, match=r"fsjax\[view\]"):
        plotting.interactive_view(bunny[0])


def test_pngs_are_written(bunny, grasp, tmp_path):
    space, tree = bunny
    rz, g = grasp
    plotting.plot_fingertip_space(space, tree, tmp_path / "space.png")
    path = plotting.plot_grasps(space.cloud, rz, [g, g], tmp_path / "grasps.png", titles=["a", "b"])
    for png in (tmp_path / "space.png", path):
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
