"""Fingertip units and the fingertip space, Eq. (2) of the paper (Sec. III-A, V-A).

A fingertip unit is a point ``(p_i, n_i)`` of the cloud at which a flat circular pad of radius
``r`` (the fingertip model of Fig. 3) can rest orthogonally to ``n_i``:

    Phi = {(p_i, n_i) in P | Var(N_{p_i}^r) < lambda}                                  (2)

with ``N_{p_i}^r`` the cloud points within distance ``r`` of ``p_i``.  The paper leaves ``Var``
open; here it is, for a neighbourhood ``{(q_j, m_j)}`` of ``p_i``,

    Var(N) = mean_j ((q_j - p_i) . n_i)^2 / r^2  +  mean_j ||m_j - n_i||^2    if N covers the disc
    Var(N) = +inf                                                             otherwise.

* The first term is the squared RMS distance of the neighbourhood from the pad's plane (the
  tangent plane at ``p_i``), relative to ``r``: zero on a plane, ``r^2 / (12 R^2)`` on a sphere
  of radius ``R``, large across an edge or a step.
* The second is the spread of the neighbour normals about ``n_i`` (for small angles the mean
  squared angle in rad^2): ``r^2 / (2 R^2)`` on a sphere, ``r^2 / (4 R^2)`` on a cylinder.
* Coverage: the pad must be supported all round.  The neighbours are projected onto the tangent
  plane and the annulus ``r/2 <= rho <= r`` is split into ``sectors`` equal angular sectors;
  the disc is covered when every sector holds a neighbour.  This rejects points at an open scan
  boundary (the bunny's bottom), at the rim of a face narrower than ``2 r`` (a spoon handle) and
  at holes, independently of the sampling density.

So on a sphere ``Var = 7 r^2 / (12 R^2)`` (small-angle approximation): a unit passes when
``R > r sqrt(7 / (12 lambda))``.  The default ``lambda = 0.4`` accepts spheres with ``R > 1.2 r``
and cylinders with ``R > 0.84 r``, and rejects points within about ``0.7 r`` of a convex 90-degree
edge (nearer, more than 30 % of the neighbourhood lies on the other face).  It was chosen on the
paper's objects (``experiments/results/units_counts.md``): the bunny is the one object that we
have in the paper's own mesh and metric scale, and the ratio of its unit counts at r1 and r2 is
scale-free (it does not depend on how densely the candidates were sampled); lambda = 0.4 gives
10.4 where Fig. 6 has 3276 / 293 = 11.2 (0.3 gives 16, 0.5 gives 9.0).  Fig. 6's counts imply a
lenient filter: nearly every bunny candidate passes at r1.

Neighbourhood statistics are computed on a copy of the input cloud thinned to a voxel grid of
``support_spacing * r`` (about 130 points per disc), which bounds the cost for dense clouds;
candidates ``p_i`` are the cloud subsampled at half the fingertip radius (Sec. V-A: "half of the
fingertip unit size"; we read "size" as the radius ``r`` because that reproduces the paper's unit
counts: on the metre-scale bunny, spacing ``r/2`` gives 2,323 candidates at r1 where the
paper reports 3,276 units, spacing ``r`` (half the diameter) only 582).

Barrett hand pad: the inner face of the BH8-280 distal link is 52 mm long and 23 mm wide.  The
numbers come from the "inner" collision box of the distal link, ``0.052 x 0.011 x 0.023`` m, in
``models/hand.urdf.xacro`` of the public ROS model ``jhu-lcsr/barrett_model`` (commit 119ed74),
the source that ``fsjax.hand.BARRETT_PAD`` and ``assets/barrett.xml`` use too.  ``r1`` is the
pad's centre-to-long-edge distance (half the width) and ``r2`` its centre-to-short-edge distance
(half the length), as in Sec. V-B.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.spatial import cKDTree

from fsjax.pointcloud import PointCloud, subsample_indices

__all__ = [
    "NoUnitsError",
    "BARRETT_PAD_LENGTH",
    "BARRETT_PAD_WIDTH",
    "FINGERTIP_RADII",
    "FingertipSettings",
    "FingertipSpace",
    "fingertip_space",
    "neighbourhood_variance",
    "resolve_radius",
]


class NoUnitsError(ValueError):
    """The object has no fingertip unit at this radius: no fingertip grasp can be planned."""


BARRETT_PAD_LENGTH = 0.052  # m, along the distal link (inner pad)
BARRETT_PAD_WIDTH = 0.023  # m, across the distal link (inner pad)

FINGERTIP_RADII = {
    "r1": BARRETT_PAD_WIDTH / 2,  # 11.5 mm: pad centre to its long edge
    "r2": BARRETT_PAD_LENGTH / 2,  # 26 mm: pad centre to its short edge
}


def resolve_radius(radius) -> float:
    """A fingertip radius in metres from ``"r1"``, ``"r2"`` or a positive number."""
    if isinstance(radius, str):
        if radius not in FINGERTIP_RADII:
            raise ValueError(
                f"unknown fingertip radius {radius!r}: use one of {sorted(FINGERTIP_RADII)} "
                "or a number in metres")
        return FINGERTIP_RADII[radius]
    try:
        value = float(radius)
    except (TypeError, ValueError):
        raise ValueError(f"fingertip radius must be 'r1', 'r2' or a number, got {radius!r}")
    if not np.isfinite(value) or value <= 0:
        raise ValueError(f"fingertip radius must be > 0 and finite, got {radius}")
    return value


@dataclasses.dataclass(frozen=True)
class FingertipSettings:
    """Settings of the fingertip-space filter, Eq. (2).

    Attributes:
      lam: ``lambda`` of Eq. (2), the threshold on ``Var`` (dimensionless, see module doc).
      subsample: subsample the cloud into candidates first (Sec. V-A); off: every point is one.
      spacing: candidate voxel spacing as a fraction of ``r`` (0.5: half the unit radius).
      support_spacing: voxel spacing, as a fraction of ``r``, of the cloud that neighbourhood
        statistics are computed on (0 uses the input cloud as it is).
      sectors: angular sectors of the coverage test.
      ignore_far_side: leave out of ``N`` the neighbours whose normals face away from ``n_i``
        (``m_j . n_i < 0``): the far side of a wall thinner than ``r``, such as a spoon's bowl
        or a mug's wall, which the pad does not touch.  On a curved thin wall the far side can
        even lie in front of the tangent plane (a 1.3 mm mug wall of radius 40 mm does so from
        10 mm on), so only the normals decide.  On a closed surface an obstacle facing away from
        the pad is always shielded by a surface facing it, which is counted.
      min_neighbours: a candidate with fewer neighbours than this is unsupported.
      max_spacing: the input cloud's median nearest-neighbour distance may be at most this
        fraction of ``r``, else the statistics would be meaningless and a ValueError says so.
    """

    lam: float = 0.4  # λ of Eq. (2)
    subsample: bool = True
    spacing: float = 0.5
    support_spacing: float = 0.125
    sectors: int = 8
    ignore_far_side: bool = True
    min_neighbours: int = 16
    max_spacing: float = 0.25

    def __post_init__(self):
        if not (np.isfinite(self.lam) and self.lam > 0):
            raise ValueError(f"lam (λ of Eq. 2) must be > 0, got {self.lam}")
        if not (np.isfinite(self.spacing) and self.spacing > 0):
            raise ValueError(f"spacing must be > 0, got {self.spacing}")
        if not (np.isfinite(self.support_spacing) and self.support_spacing >= 0):
            raise ValueError(f"support_spacing must be >= 0, got {self.support_spacing}")
        if self.sectors < 1:
            raise ValueError(f"sectors must be >= 1, got {self.sectors}")
        if not (np.isfinite(self.max_spacing) and self.max_spacing > 0):
            raise ValueError(f"max_spacing must be > 0, got {self.max_spacing}")
        if self.min_neighbours < 1:
            raise ValueError(f"min_neighbours must be >= 1, got {self.min_neighbours}")


@dataclasses.dataclass(frozen=True, eq=False)
class FingertipSpace:
    """The fingertip space Phi of Eq. (2).

    Attributes:
      positions: ``(U, 3)`` unit positions ``p``.
      normals: ``(U, 3)`` outward unit normals ``n``.
      indices: ``(U,)`` int indices of the units in ``cloud``.
      radius: the fingertip radius ``r`` (m).
      cloud: the candidate cloud (the subsampled input), ``M`` points.
      variance: ``(M,)`` ``Var`` of every candidate (``inf`` where uncovered).
      coverage: ``(M,)`` fraction of coverage sectors holding a neighbour.
      accepted: ``(M,)`` bool, ``variance < lam``.
      source_index: ``(M,)`` index of each candidate in the input cloud.
      settings: the :class:`FingertipSettings` used.
    """

    positions: np.ndarray  # (U, 3)
    normals: np.ndarray  # (U, 3)
    indices: np.ndarray  # (U,)
    radius: float
    cloud: PointCloud
    variance: np.ndarray  # (M,)
    coverage: np.ndarray  # (M,)
    accepted: np.ndarray  # (M,)
    source_index: np.ndarray  # (M,)
    settings: FingertipSettings

    def __len__(self) -> int:
        return self.positions.shape[0]


def neighbourhood_variance(centres: np.ndarray, centre_normals: np.ndarray,
                           support: np.ndarray, support_normals: np.ndarray, radius: float,
                           *, sectors: int = 8, ignore_far_side: bool = True):
    """``Var`` of Eq. (2) (see module doc) and disc coverage of every centre.

    Vectorised over all (centre, neighbour) pairs within ``radius`` found by a KD-tree, so memory
    is linear in the number of pairs (never quadratic in the cloud size).

    Args:
      centres: ``(M, 3)`` candidate positions ``p_i``.
      centre_normals: ``(M, 3)`` their unit normals ``n_i``.
      support: ``(S, 3)`` cloud points ``q_j`` forming the neighbourhoods.
      support_normals: ``(S, 3)`` their unit normals ``m_j``.
      radius: ``r``.
      sectors: angular sectors of the coverage test.
      ignore_far_side: see :class:`FingertipSettings`.

    Returns:
      ``variance (M,)`` (without the coverage rule), ``coverage (M,)`` in [0, 1],
      ``count (M,)`` neighbours used.
    """
    m = centres.shape[0]
    pairs = cKDTree(centres).sparse_distance_matrix(
        cKDTree(support), radius, output_type="ndarray")  # includes zero distances
    i, j = pairs["i"], pairs["j"]
    delta = support[j] - centres[i]  # (pairs, 3)
    n_i = centre_normals[i]
    height = np.einsum("ij,ij->i", delta, n_i)
    cos = np.einsum("ij,ij->i", support_normals[j], n_i)
    if ignore_far_side:
        keep = cos >= 0
        i, delta, n_i, height, cos = i[keep], delta[keep], n_i[keep], height[keep], cos[keep]
    count = np.bincount(i, minlength=m)
    safe = np.maximum(count, 1)
    var_plane = np.bincount(i, weights=height**2, minlength=m) / safe / radius**2
    var_normal = np.bincount(i, weights=2.0 - 2.0 * cos, minlength=m) / safe
    variance = np.where(count > 0, var_plane + var_normal, np.inf)

    t1, t2 = _tangent_basis(centre_normals)
    x = np.einsum("ij,ij->i", delta, t1[i])
    y = np.einsum("ij,ij->i", delta, t2[i])
    outer = x**2 + y**2 >= (0.5 * radius) ** 2
    angle = np.arctan2(y[outer], x[outer])
    sector = np.minimum(((angle + np.pi) / (2 * np.pi) * sectors).astype(np.int64), sectors - 1)
    occupied = np.bincount(i[outer] * sectors + sector, minlength=m * sectors) > 0
    coverage = occupied.reshape(m, sectors).mean(axis=1)
    return variance, coverage, count


def _tangent_basis(normals: np.ndarray):
    """Two unit tangents ``(M, 3)`` orthogonal to each normal and to each other."""
    helper = np.where(np.abs(normals[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    t1 = np.cross(normals, helper)
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    t2 = np.cross(normals, t1)
    return t1, t2


def _typical_spacing(points: np.ndarray, sample: int = 2000) -> float:
    """Median nearest-neighbour distance of (an evenly strided sample of) the cloud."""
    if points.shape[0] < 2:
        return np.inf
    probe = points[:: max(1, points.shape[0] // sample)]
    dist, _ = cKDTree(points).query(probe, k=2, workers=-1)
    return float(np.median(dist[:, 1]))


def fingertip_space(cloud: PointCloud, radius, settings: FingertipSettings = FingertipSettings()
                    ) -> FingertipSpace:
    """Extracts the fingertip space of ``cloud`` for a pad of ``radius``, Eq. (2).

    Args:
      cloud: a :class:`~fsjax.pointcloud.PointCloud` (a raw, dense cloud is fine: it is
        subsampled here unless ``settings.subsample`` is off).
      radius: ``"r1"``, ``"r2"`` or a radius in metres.
      settings: :class:`FingertipSettings`.

    Returns:
      The :class:`FingertipSpace`.

    Raises:
      ValueError: bad cloud or radius, a cloud too sparse for the radius, or no unit passing.
    """
    if not isinstance(cloud, PointCloud):
        raise ValueError(f"cloud must be a PointCloud, got {type(cloud).__name__}")
    if not isinstance(settings, FingertipSettings):
        raise ValueError(f"settings must be FingertipSettings, got {type(settings).__name__}")
    r = resolve_radius(radius)
    points, normals = cloud.points, cloud.normals
    if points.shape[0] < settings.min_neighbours:
        raise ValueError(f"cloud has {points.shape[0]} points: a neighbourhood of Eq. (2) "
                         f"needs at least {settings.min_neighbours}")
    if settings.subsample:
        source_index = subsample_indices(points, settings.spacing * r)
    else:
        source_index = np.arange(points.shape[0])
    if settings.support_spacing > 0:
        support_index = subsample_indices(points, settings.support_spacing * r)
    else:
        support_index = np.arange(points.shape[0])
    centres, centre_normals = points[source_index], normals[source_index]
    variance, coverage, count = neighbourhood_variance(
        centres, centre_normals, points[support_index], normals[support_index], r,
        sectors=settings.sectors, ignore_far_side=settings.ignore_far_side)
    spacing = _typical_spacing(points)
    if spacing > settings.max_spacing * r:
        raise ValueError(
            f"cloud too sparse for fingertip radius {r:.4g} m: its points are {spacing:.3g} m "
            f"apart (median nearest-neighbour distance), more than {settings.max_spacing:g} r; "
            "sample the object more densely or use a larger radius")
    supported = (coverage >= 1.0) & (count >= settings.min_neighbours)
    variance = np.where(supported, variance, np.inf)
    accepted = variance < settings.lam
    if not accepted.any():
        finite = variance[np.isfinite(variance)]
        best = f"smallest Var {finite.min():.3g}" if finite.size else "no candidate covered"
        raise NoUnitsError(
            f"no fingertip unit passes Eq. (2) at radius {r:.4g} m with lambda "
            f"{settings.lam:g} ({best}, {centres.shape[0]} candidates): the pad does not fit "
            f"on {cloud.name or 'the object'}; use a smaller radius")
    indices = np.flatnonzero(accepted)
    candidates = PointCloud(centres, centre_normals, name=cloud.name)
    for array in (variance, coverage, accepted, source_index, indices):
        array.setflags(write=False)
    return FingertipSpace(
        positions=candidates.points[indices], normals=candidates.normals[indices],
        indices=indices, radius=r, cloud=candidates, variance=variance, coverage=coverage,
        accepted=accepted, source_index=source_index, settings=settings)
