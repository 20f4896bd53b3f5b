"""The fingertip hierarchy (Sec. III-B, Eqs. 3-4): invariants, a hand-made example, packing."""

import dataclasses
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fsjax.hierarchy as hierarchy_module
from fsjax.fingertip import fingertip_space
from fsjax.hierarchy import (PackedHierarchy, build_hierarchy, hierarchy_from_units,
                             level_sizes)
from fsjax.pointcloud import PointCloud


def random_units(num=300, seed=0):
    rng = np.random.default_rng(seed)
    normals = rng.normal(size=(num, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    return 0.1 * normals + rng.normal(scale=0.002, size=(num, 3)), normals


def test_level_sizes_ratio():
    assert level_sizes(2000, 4, 20) == (2000, 431, 93, 20, 1)
    assert level_sizes(20000, 4, 20) == (20000, 2000, 200, 20, 1)
    assert level_sizes(8, 3, 2) == (8, 4, 2, 1)
    for u in (25, 60, 333, 5000):
        z = level_sizes(u, 4, 20)
        assert z[0] == u and z[-2] == 20 and z[-1] == 1
        assert all(a > b for a, b in zip(z, z[1:]))


def test_level_sizes_few_units():
    with pytest.warns(UserWarning, match="3 levels instead of 4"):
        assert level_sizes(22, 4, 20) == (22, 21, 20, 1)
    with pytest.warns(UserWarning, match="one level"):
        assert level_sizes(15, 4, 20) == (15, 1)
    assert level_sizes(15, 1, 20) == (15, 1)
    for bad, match in [((1, 4, 20), "at least 2"), ((100, 0, 20), "levels"),
                       ((100, 4, 0), "top")]:
        with pytest.raises(ValueError, match=match):
            level_sizes(*bad)


def test_invariants_and_representatives():
    positions, normals = random_units()
    h = hierarchy_from_units(positions, normals, levels=4, top=20, eta=1.0)
    assert h.level_sizes == level_sizes(300, 4, 20)
    l = h.num_levels
    assert l == 4
    # level 0 is the units in depth-first order
    np.testing.assert_array_equal(np.sort(h.unit_index), np.arange(300))
    np.testing.assert_array_equal(h.positions[0], positions[h.unit_index])
    for i in range(l + 1):
        z = h.level_sizes[i]
        assert h.positions[i].shape == (z, 3) and h.normals[i].shape == (z, 3)
        assert h.cell_count[i].sum() == 300 and (h.cell_count[i] > 0).all()
        np.testing.assert_array_equal(h.cell_start[i], np.cumsum(h.cell_count[i]) -
                                      h.cell_count[i])  # contiguous cells, in order
        np.testing.assert_allclose(np.linalg.norm(h.normals[i], axis=1), 1.0)
        for j in range(z):
            members = h.members(i, j)
            np.testing.assert_allclose(h.positions[i][j], np.median(positions[members], axis=0))
            mean = normals[members].mean(axis=0)
            np.testing.assert_allclose(h.normals[i][j], mean / np.linalg.norm(mean), atol=1e-12)
    for i in range(l):
        parent = h.parent[i]
        assert parent.shape == (h.level_sizes[i],)  # exactly one parent each
        assert parent.min() == 0 and parent.max() == h.level_sizes[i + 1] - 1  # none childless
        assert (np.diff(parent) >= 0).all()  # children are contiguous
        for j in range(h.level_sizes[i]):  # Eq. (3): the child's cell is inside the parent's
            assert set(h.members(i, j)) <= set(h.members(i + 1, parent[j]))
        for k in range(h.level_sizes[i + 1]):
            union = np.concatenate([h.members(i, c) for c in h.children(i + 1, k)])
            np.testing.assert_array_equal(np.sort(union), np.sort(h.members(i + 1, k)))


def hand_made():
    """8 units: 2 groups far apart (x), each of 2 pairs (y), each pair 2 units 1 mm apart (z)."""
    positions = np.array([[gx, py, uz] for gx in (0.0, 1.0) for py in (0.0, 0.1)
                          for uz in (0.0, 0.001)])
    shuffle = np.array([5, 2, 7, 0, 3, 6, 1, 4])
    normals = np.tile([0.0, 0.0, 1.0], (8, 1))
    return positions[shuffle], normals, shuffle


def test_hand_made_siblings_and_cousins():
    positions, normals, shuffle = hand_made()
    h = hierarchy_from_units(positions, normals, levels=3, top=2, eta=1.0)
    assert h.level_sizes == (8, 4, 2, 1)
    original = np.empty(8, int)
    original[np.arange(8)] = shuffle  # space index -> index before shuffling
    unit_of = lambda j: original[h.unit_index[j]]  # noqa: E731
    # before shuffling, unit u = 4 g + 2 p + k (group g, pair p, unit k)
    for j in range(8):
        u = unit_of(j)
        siblings = {unit_of(s) for s in h.siblings(0, j)}
        cousins = {unit_of(c) for c in h.cousins(0, j)}
        assert siblings == {u ^ 1}
        assert cousins == {4 * (u // 4) + 2 * (1 - (u // 2) % 2) + k for k in (0, 1)}
        assert {unit_of(n) for n in h.neighbours(0, j)} == {u} | siblings | cousins
    for j in range(4):  # level 1: pairs; siblings = the other pair of the group, no cousins
        assert len(h.siblings(1, j)) == 1 and len(h.cousins(1, j)) == 2
        members = {original[u] // 4 for u in h.members(1, j)}
        assert len(members) == 1
    assert list(h.siblings(2, 0)) == [1] and len(h.cousins(2, 0)) == 0
    # symmetry on every level
    for i in range(h.num_levels):
        for j in range(h.level_sizes[i]):
            for k in h.siblings(i, j):
                assert j in h.siblings(i, k)
            for k in h.cousins(i, j):
                assert j in h.cousins(i, k)


def check_packed(h, p):
    l, width = h.num_levels, h.level_sizes[0]
    assert p.positions.shape == (l, width, 3) and p.positions.dtype == np.float32
    assert p.parent.dtype == np.int32 and p.valid.dtype == bool
    np.testing.assert_array_equal(p.size, h.level_sizes[:l])
    np.testing.assert_array_equal(p.unit_index, h.unit_index)
    for i in range(l):
        z = h.level_sizes[i]
        assert p.valid[i, :z].all() and not p.valid[i, z:].any()
        np.testing.assert_array_equal(p.positions[i, :z], h.positions[i].astype(np.float32))
        np.testing.assert_array_equal(p.normals[i, :z], h.normals[i].astype(np.float32))
        assert not p.positions[i, z:].any() and not p.normals[i, z:].any()
        assert (p.parent[i, z:] == -1).all()
        assert (p.child_count[i, z:] == 0).all() and (p.nbr_count[i, z:] == 0).all()
        for j in range(z):
            assert p.parent[i, j] == (0 if i == l - 1 else h.parent[i][j])
            kids = np.arange(p.child_start[i, j], p.child_start[i, j] + p.child_count[i, j])
            np.testing.assert_array_equal(kids, h.children(i, j))
            nbrs = np.arange(p.nbr_start[i, j], p.nbr_start[i, j] + p.nbr_count[i, j])
            np.testing.assert_array_equal(nbrs, h.neighbours(i, j))
    assert (p.child_count[0] == 0).all()
    assert (p.nbr_count[l - 1, :h.level_sizes[l - 1]] == h.level_sizes[l - 1]).all()


def test_packed_equals_unpacked():
    positions, normals = random_units(200, seed=3)
    h = hierarchy_from_units(positions, normals, levels=4, top=10)
    check_packed(h, h.packed())
    positions, normals, _ = hand_made()
    h = hierarchy_from_units(positions, normals, levels=3, top=2)
    check_packed(h, h.packed())


def test_ties_and_duplicates():
    # a lattice (equal merge heights everywhere) with 30 exact duplicates still nests
    g = np.arange(20) * 0.005
    x, y = np.meshgrid(g, g)
    positions = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=1)
    positions = np.concatenate([positions, positions[:30]])
    normals = np.tile([0.0, 0.0, 1.0], (len(positions), 1))
    h = hierarchy_from_units(positions, normals)
    assert h.level_sizes == level_sizes(430, 4, 20)
    check_packed(h, h.packed())
    for i in range(h.num_levels):
        assert np.bincount(h.parent[i]).min() >= 1


def test_packed_is_a_pytree():
    positions, normals = random_units(100, seed=4)
    packed = hierarchy_from_units(positions, normals, levels=3, top=10).packed()
    leaves = jax.tree_util.tree_leaves(packed)
    assert len(leaves) == len(dataclasses.fields(PackedHierarchy))
    device = packed.to_jax()
    assert isinstance(device.positions, jax.Array)

    @jax.jit
    def top_mean(p):
        top = p.size.shape[0] - 1
        w = p.valid[top][:, None]
        return jnp.sum(jnp.where(w, p.positions[top], 0.0), axis=0) / jnp.sum(w)

    np.testing.assert_allclose(top_mean(device), packed.positions[2, :10].mean(axis=0),
                               rtol=1e-5)


def test_deterministic_on_a_fingertip_space():
    rng = np.random.default_rng(0)
    v = rng.normal(size=(6000, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    space = fingertip_space(PointCloud(0.05 * v, v), 0.01)
    a, b = build_hierarchy(space), build_hierarchy(space)
    assert a.space is space and a.level_sizes == b.level_sizes
    pa, pb = a.packed(), b.packed()
    for field in dataclasses.fields(PackedHierarchy):
        np.testing.assert_array_equal(getattr(pa, field.name), getattr(pb, field.name))
    # level-0 units map back to the space
    np.testing.assert_array_equal(a.positions[0], space.positions[a.unit_index])


def test_few_units_give_fewer_levels():
    positions, normals = random_units(22, seed=5)
    with warnings.catch_warnings(record=True):
        warnings.simplefilter("always")
        h = hierarchy_from_units(positions, normals, levels=4, top=20)
    assert h.level_sizes == (22, 21, 20, 1)
    check_packed(h, h.packed())
    with pytest.warns(UserWarning):
        h = hierarchy_from_units(positions[:12], normals[:12], levels=4, top=20)
    assert h.level_sizes == (12, 1)
    p = h.packed()
    assert p.positions.shape == (1, 12, 3) and (p.nbr_count[0] == 12).all()


def test_bad_input(monkeypatch):
    positions, normals = random_units(50)
    with pytest.raises(ValueError, match="shape"):
        hierarchy_from_units(positions[:, :2], normals[:, :2])
    with pytest.raises(ValueError, match="differ"):
        hierarchy_from_units(positions, normals[:10])
    bad = positions.copy()
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match="NaN or inf"):
        hierarchy_from_units(bad, normals)
    zero = normals.copy()
    zero[7] = 0.0
    with pytest.raises(ValueError, match="zero length"):
        hierarchy_from_units(positions, zero)
    with pytest.raises(ValueError, match="eta"):
        hierarchy_from_units(positions, normals, eta=-1.0)
    with pytest.raises(ValueError, match="at least 2"):
        hierarchy_from_units(positions[:1], normals[:1])
    with pytest.raises(ValueError, match="FingertipSpace"):
        build_hierarchy((positions, normals))
    monkeypatch.setattr(hierarchy_module, "MAX_UNITS", 40)
    with pytest.raises(ValueError, match="MAX_UNITS"):
        hierarchy_from_units(positions, normals)


def test_cli_units(tmp_path, capsys):
    import trimesh

    from fsjax.cli import main

    mesh = trimesh.creation.icosphere(subdivisions=3, radius=0.05)
    path = tmp_path / "ball.stl"
    mesh.export(path)
    assert main(["units", "--object", str(path), "--radius", "0.01", "--num-points", "20000",
                 "--out", str(tmp_path)]) == 0
    printed = capsys.readouterr().out
    assert "units" in printed and "level sizes" in printed
    assert (tmp_path / "units_ball_0.01.png").stat().st_size > 10_000
    assert main(["units", "--object", str(path), "--radius", "-1", "--out",
                 str(tmp_path)]) == 2
    assert "radius must be > 0" in capsys.readouterr().err
