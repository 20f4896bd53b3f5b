"""The fingertip hierarchy G_Phi of Sec. III-B (Eqs. 3-4, Fig. 2), built on the host and packed
once into padded arrays for the search kernel.

Distance, Eq. (4): ``d(phi_i, phi_j) = ||(p_i - p_j) + eta (n_i - n_j)||``, which is the Euclidean
distance between the embedded points ``x = p + eta n`` in R^3.  So the clustering runs on the
``(U, 3)`` array ``x`` and needs no precomputed ``U x U`` matrix of Eq. (4) from us.

Linkage: the paper says only "AHC".  We use Ward's linkage on ``x``:

* it is exact for a Euclidean distance, which Eq. (4) is in the embedded space;
* it minimises the within-cell variance of ``x``, i.e. of positions and (weighted by ``eta``)
  normals, so cells are compact patches of similar units of comparable size, as in Fig. 3
  (single linkage chains along a smooth surface and puts almost all units in one cell; centroid
  and median linkage are not monotone and their cuts would not nest);
* it is monotone, so the cut into ``z`` cells is the state after the first ``U - z`` merges and
  every coarser partition nests the finer one, as Eq. (3) needs.

scipy's Ward (nearest-neighbour chain) keeps the condensed distances of ``x``: ``4 U^2`` bytes,
1.6 GB at ``U = 20,000``; ``MAX_UNITS`` guards against more than a few GB.

Level sizes from an incrementation ratio (Sec. III-B, "an incrementation ratio and m_{l-1}"):
with ``l`` levels, ``z_0 = U``, ``z_{l-1} = top`` and ``z_l = 1``,

    ratio = (z_0 / top)^(1 / (l - 1)),   z_i = round(top * ratio^(l - 1 - i)),

adjusted to be strictly decreasing.  For the paper's ``l = 4, top = 20`` and ``U = 2000`` that is
(2000, 431, 93, 20, 1).  With few units there are fewer levels: ``l`` is cut to ``U - top + 1``
when ``U - top + 1 < l`` (a warning says so), and if ``U <= top`` the units themselves are the top
level (``l = 1``); fewer than 2 units is an error.

Representatives: the parent ``phi_{i,j}`` of a cell is the component-wise median position and the
normalised mean normal of all fingertip units in the cell (Sec. III-B); if the mean normal
vanishes (a cell with opposite normals, possible near the root) the normal of the unit nearest
to the median position is used.

Node order: every level lists its nodes in the depth-first (left-to-right) order of the
dendrogram, so each cell is a contiguous range of level-0 nodes, the children of a node are a
contiguous range of the level below, and all nodes that share a grandparent (its siblings and
cousins, Fig. 2) are a contiguous range of the same level.
"""

from __future__ import annotations

import dataclasses
import warnings

import jax
import numpy as np
import scipy.cluster.hierarchy

from fsjax.fingertip import FingertipSpace

__all__ = [
    "MAX_UNITS",
    "FingertipHierarchy",
    "PackedHierarchy",
    "build_hierarchy",
    "hierarchy_from_units",
    "level_sizes",
]

MAX_UNITS = 40_000  # Ward keeps 4 U^2 bytes of distances: 6.4 GB here


def level_sizes(num_units: int, levels: int = 4, top: int = 20) -> tuple[int, ...]:
    """The cell counts ``(z_0, ..., z_l)`` of the hierarchy (see module doc).

    Args:
      num_units: ``|Phi| = z_0``.
      levels: ``l``, the number of levels below the root.
      top: ``z_{l-1}``, the number of top cells (the paper's ``m_{l-1} = 20``).
    """
    num_units, levels, top = int(num_units), int(levels), int(top)
    if levels < 1:
        raise ValueError(f"levels must be >= 1, got {levels}")
    if top < 1:
        raise ValueError(f"top must be >= 1, got {top}")
    if num_units < 2:
        raise ValueError(f"a hierarchy needs at least 2 fingertip units, got {num_units}")
    if levels == 1 or num_units <= top:
        if levels > 1:
            warnings.warn(f"{num_units} fingertip units <= top = {top}: the hierarchy has one "
                          "level (the units are the top cells)", stacklevel=2)
        return (num_units, 1)
    l = min(levels, num_units - top + 1)
    if l < levels:
        warnings.warn(f"only {num_units} fingertip units for top = {top}: {l} levels instead "
                      f"of {levels}", stacklevel=2)
    ratio = (num_units / top) ** (1.0 / (l - 1))
    z = [int(round(top * ratio ** (l - 1 - i))) for i in range(l)]
    z[0], z[-1] = num_units, top
    for i in range(l - 2, 0, -1):  # strictly decreasing, room guaranteed by l <= U - top + 1
        z[i] = max(z[i], z[i + 1] + 1)
    for i in range(1, l - 1):
        z[i] = min(z[i], z[i - 1] - 1)
    return tuple(z) + (1,)


@dataclasses.dataclass(frozen=True)
class PackedHierarchy:
    """The hierarchy as fixed-size padded arrays (levels ``0..L-1``, root left out, ``Z = z_0``).

    A JAX pytree (every field is a leaf), the search kernel's input; see docs/INTERFACES.md.
    """

    positions: np.ndarray  # (L, Z, 3) float32, zero where padded
    normals: np.ndarray  # (L, Z, 3) float32, outward, zero where padded
    size: np.ndarray  # (L,) int32, z_i
    valid: np.ndarray  # (L, Z) bool
    parent: np.ndarray  # (L, Z) int32 index into level i+1 (0 at level L-1), -1 pad
    child_start: np.ndarray  # (L, Z) int32 first child in level i-1
    child_count: np.ndarray  # (L, Z) int32, 0 at level 0 and in padding
    nbr_start: np.ndarray  # (L, Z) int32 first node with the same grandparent
    nbr_count: np.ndarray  # (L, Z) int32, includes the node itself; 0 in padding
    unit_index: np.ndarray  # (Z,) int32 FingertipSpace index of level-0 node j

    @property
    def num_levels(self) -> int:
        return int(self.size.shape[0])

    def to_jax(self) -> "PackedHierarchy":
        """The same hierarchy with ``jax.Array`` leaves (on the default device)."""
        return jax.tree_util.tree_map(jax.numpy.asarray, self)


jax.tree_util.register_dataclass(
    PackedHierarchy,
    data_fields=[f.name for f in dataclasses.fields(PackedHierarchy)],
    meta_fields=[])


@dataclasses.dataclass(frozen=True, eq=False)
class FingertipHierarchy:
    """The fingertip hierarchy G_Phi (Sec. III-B): levels ``0..l``, level 0 = the units, level
    ``l`` = the root.

    Attributes:
      level_sizes: ``(z_0, ..., z_l)``, ``z_l = 1``.
      positions: per level ``i``, ``(z_i, 3)`` representative positions (median of the cell).
      normals: per level ``i``, ``(z_i, 3)`` outward unit normals (normalised mean of the cell).
      parent: per level ``i < l``, ``(z_i,)`` index of the parent in level ``i + 1``, Eq. (3).
      cell_start: per level, ``(z_i,)`` first level-0 node of each node's cell.
      cell_count: per level, ``(z_i,)`` number of fingertip units in each node's cell.
      unit_index: ``(z_0,)`` FingertipSpace index of level-0 node ``j``.
      eta: ``eta`` of Eq. (4).
      linkage: ``(U - 1, 4)`` scipy linkage matrix of the embedded units (in space order).
      space: the :class:`~fsjax.fingertip.FingertipSpace` (None when built from arrays).
    """

    level_sizes: tuple
    positions: tuple  # of (z_i, 3)
    normals: tuple  # of (z_i, 3)
    parent: tuple  # of (z_i,), i < l
    cell_start: tuple  # of (z_i,)
    cell_count: tuple  # of (z_i,)
    unit_index: np.ndarray  # (z_0,)
    eta: float
    linkage: np.ndarray  # (U - 1, 4)
    space: FingertipSpace | None = None

    @property
    def num_levels(self) -> int:
        """``l``: levels below the root."""
        return len(self.level_sizes) - 1

    def _check(self, level: int, node: int):
        if not 0 <= level <= self.num_levels:
            raise ValueError(f"level {level} outside 0..{self.num_levels}")
        if not 0 <= node < self.level_sizes[level]:
            raise ValueError(f"node {node} outside 0..{self.level_sizes[level] - 1} "
                             f"of level {level}")

    def children(self, level: int, node: int) -> np.ndarray:
        """Level ``level - 1`` indices of the children of ``node`` (empty at level 0)."""
        self._check(level, node)
        if level == 0:
            return np.zeros(0, dtype=np.int64)
        return np.flatnonzero(self.parent[level - 1] == node)

    def members(self, level: int, node: int) -> np.ndarray:
        """FingertipSpace indices of the units in the cell of ``node``."""
        self._check(level, node)
        start = self.cell_start[level][node]
        return self.unit_index[start:start + self.cell_count[level][node]]

    def siblings(self, level: int, node: int) -> np.ndarray:
        """Nodes of ``level`` with the same parent, excluding ``node`` (Fig. 2, red edges)."""
        self._check(level, node)
        if level == self.num_levels:
            return np.zeros(0, dtype=np.int64)
        same = self.parent[level] == self.parent[level][node]
        same[node] = False
        return np.flatnonzero(same)

    def cousins(self, level: int, node: int) -> np.ndarray:
        """Nodes of ``level`` whose parents are siblings of ``node``'s parent (Fig. 2, blue)."""
        self._check(level, node)
        if level >= self.num_levels - 1:
            return np.zeros(0, dtype=np.int64)
        parent = self.parent[level]
        uncles = self.siblings(level + 1, parent[node])
        return np.flatnonzero(np.isin(parent, uncles))

    def neighbours(self, level: int, node: int) -> np.ndarray:
        """``node`` with its siblings and cousins: its neighbourhood in G_Phi, sorted."""
        return np.sort(np.concatenate(
            [[node], self.siblings(level, node), self.cousins(level, node)])).astype(np.int64)

    def packed(self, width: int | None = None) -> PackedHierarchy:
        """Packs levels ``0..l-1`` into a :class:`PackedHierarchy` (see docs/INTERFACES.md).

        ``width``: pad every level to at least this many nodes (Z), so that problems of
        different sizes share one compiled search kernel; default the level-0 size.
        """
        l = self.num_levels
        sizes = self.level_sizes
        if width is not None and (not isinstance(width, (int, np.integer)) or width < 1):
            raise ValueError(f"width must be a positive integer, got {width!r}")
        width = max(sizes[0], int(width or 0))
        positions = np.zeros((l, width, 3), np.float32)
        normals = np.zeros((l, width, 3), np.float32)
        valid = np.zeros((l, width), bool)
        parent = np.full((l, width), -1, np.int32)
        child_start = np.zeros((l, width), np.int32)
        child_count = np.zeros((l, width), np.int32)
        nbr_start = np.zeros((l, width), np.int32)
        nbr_count = np.zeros((l, width), np.int32)
        for i in range(l):
            z = sizes[i]
            positions[i, :z] = self.positions[i]
            normals[i, :z] = self.normals[i]
            valid[i, :z] = True
            parent[i, :z] = self.parent[i]
            if i > 0:
                below = self.parent[i - 1]  # sorted: children are contiguous
                child_start[i, :z] = np.searchsorted(below, np.arange(z), side="left")
                child_count[i, :z] = np.bincount(below, minlength=z)
            if i >= l - 2:  # top level, or parents all top nodes (siblings): the whole level
                nbr_start[i, :z] = 0
                nbr_count[i, :z] = z
            else:
                grand = self.parent[i + 1][self.parent[i]]  # (z,), non-decreasing
                first = np.searchsorted(grand, grand, side="left")
                last = np.searchsorted(grand, grand, side="right")
                nbr_start[i, :z] = first
                nbr_count[i, :z] = last - first
        unit_index = np.full(width, -1, np.int32)
        unit_index[:sizes[0]] = self.unit_index
        return PackedHierarchy(
            positions=positions, normals=normals, size=np.asarray(sizes[:l], np.int32),
            valid=valid, parent=parent, child_start=child_start, child_count=child_count,
            nbr_start=nbr_start, nbr_count=nbr_count, unit_index=unit_index)


def build_hierarchy(space: FingertipSpace, levels: int = 4, top: int = 20,
                    eta: float = 1.0) -> FingertipHierarchy:
    """Builds the fingertip hierarchy of a fingertip space (Sec. III-B, Eqs. 3-4).

    Args:
      space: the :class:`~fsjax.fingertip.FingertipSpace`.
      levels: ``l`` (the paper uses 4).
      top: ``z_{l-1}`` (the paper's ``m_{l-1} = 20``).
      eta: ``eta`` of Eq. (4) (the paper uses 1; Fig. 3 shows 3), in metres per unit normal.

    Returns:
      The :class:`FingertipHierarchy`.
    """
    if not isinstance(space, FingertipSpace):
        raise ValueError(f"space must be a FingertipSpace, got {type(space).__name__}")
    return hierarchy_from_units(space.positions, space.normals, levels=levels, top=top,
                                eta=eta, space=space)


def hierarchy_from_units(positions, normals, *, levels: int = 4, top: int = 20,
                         eta: float = 1.0, space: FingertipSpace | None = None
                         ) -> FingertipHierarchy:
    """:func:`build_hierarchy` on raw unit arrays ``positions (U, 3)``, ``normals (U, 3)``."""
    positions = np.array(positions, dtype=np.float64)
    normals = np.array(normals, dtype=np.float64)
    if positions.ndim != 2 or positions.shape[1] != 3:
        raise ValueError(f"unit positions must have shape (U, 3), got {positions.shape}")
    if normals.shape != positions.shape:
        raise ValueError(f"unit positions and normals shapes differ: {positions.shape} vs "
                         f"{normals.shape}")
    if not (np.isfinite(positions).all() and np.isfinite(normals).all()):
        raise ValueError("unit positions or normals contain NaN or inf")
    norm = np.linalg.norm(normals, axis=1)
    if (norm < 1e-12).any():
        raise ValueError(f"{int((norm < 1e-12).sum())} unit normals have zero length")
    normals = normals / norm[:, None]
    try:
        eta = float(eta)
    except (TypeError, ValueError):
        raise ValueError(f"eta must be a number, got {eta!r}")
    if not (np.isfinite(eta) and eta >= 0):
        raise ValueError(f"eta (η of Eq. 4) must be >= 0 and finite, got {eta}")
    n = positions.shape[0]
    if n > MAX_UNITS:
        raise ValueError(f"{n} fingertip units exceed MAX_UNITS = {MAX_UNITS} (Ward needs "
                         f"{4 * n * n / 1e9:.1f} GB): use a larger radius or spacing")
    sizes = level_sizes(n, levels, top)
    l = len(sizes) - 1

    from tqdm import tqdm

    bar = tqdm(total=2, desc=f"clustering {n} units", unit="stage", leave=False,
               disable=n < 5_000)  # Ward is quadratic: seconds from about 5,000 units on
    embedded = positions + eta * normals  # Eq. (4) is Euclidean in x = p + eta n
    linkage = scipy.cluster.hierarchy.linkage(embedded, method="ward")
    bar.update()
    left = linkage[:, 0].astype(np.int64)
    right = linkage[:, 1].astype(np.int64)
    count = np.concatenate([np.ones(n, np.int64), linkage[:, 3].astype(np.int64)])
    # Leaf-order position of each dendrogram node's first leaf, root first (parents have
    # larger ids than their children, so a descending sweep visits parents first).
    lo = [0] * (2 * n - 1)
    left_l, right_l, count_l = left.tolist(), right.tolist(), count.tolist()
    for k in range(n - 2, -1, -1):
        start = lo[n + k]
        lo[left_l[k]] = start
        lo[right_l[k]] = start + count_l[left_l[k]]
    lo = np.asarray(lo, np.int64)
    parent_merge = np.full(2 * n - 1, n - 1, np.int64)  # merge index that absorbs the node
    parent_merge[left] = np.arange(n - 1)
    parent_merge[right] = np.arange(n - 1)
    unit_index = np.empty(n, np.int64)
    unit_index[lo[:n]] = np.arange(n)  # depth-first leaf order
    node_id = np.arange(2 * n - 1)

    sorted_pos = positions[unit_index]
    sorted_nrm = normals[unit_index]
    cell_start, cell_count, level_pos, level_nrm = [], [], [], []
    for z in sizes:
        merges = n - z
        if z == n:
            starts = np.arange(n)
            counts = np.ones(n, np.int64)
        else:
            active = (node_id < n + merges) & (parent_merge >= merges)
            if z == 1:
                active = node_id == 2 * n - 2
            nodes = node_id[active]
            nodes = nodes[np.argsort(lo[nodes], kind="stable")]
            starts, counts = lo[nodes], count[nodes]
        cell_start.append(starts)
        cell_count.append(counts)
        if z == n:
            level_pos.append(sorted_pos.copy())
            level_nrm.append(sorted_nrm.copy())
        else:
            pos, nrm = _representatives(sorted_pos, sorted_nrm, starts, counts)
            level_pos.append(pos)
            level_nrm.append(nrm)
    bar.update()
    bar.close()
    parents = []
    for i in range(l):
        parents.append(np.searchsorted(cell_start[i + 1], cell_start[i], side="right") - 1)

    return FingertipHierarchy(
        level_sizes=sizes, positions=_frozen(level_pos), normals=_frozen(level_nrm),
        parent=_frozen(parents), cell_start=_frozen(cell_start),
        cell_count=_frozen(cell_count), unit_index=_readonly(unit_index), eta=eta,
        linkage=_readonly(linkage), space=space)


def _representatives(sorted_pos, sorted_nrm, starts, counts):
    """Median position and normalised mean normal of each contiguous cell (Sec. III-B)."""
    z = starts.shape[0]
    pos = np.empty((z, 3))
    for k, (s, c) in enumerate(zip(starts.tolist(), counts.tolist())):
        pos[k] = np.median(sorted_pos[s:s + c], axis=0)
    total = np.add.reduceat(sorted_nrm, starts, axis=0)
    norm = np.linalg.norm(total, axis=1)
    nrm = total / np.maximum(norm, 1e-300)[:, None]
    for k in np.flatnonzero(norm < 1e-6 * counts):
        s, c = starts[k], counts[k]
        nearest = np.argmin(np.linalg.norm(sorted_pos[s:s + c] - pos[k], axis=1))
        nrm[k] = sorted_nrm[s + nearest]
    return pos, nrm


def _frozen(arrays) -> tuple:
    return tuple(_readonly(a) for a in arrays)


def _readonly(array):
    array = np.asarray(array)
    array.setflags(write=False)
    return array
