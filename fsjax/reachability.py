"""The sampled reachability manifold and the reachability residual R of Eq. (5) (Sec. IV-B).

Host side (numpy, MuJoCo): rejection-sample feasible hand configurations, encode their
fingertip poses, cache the result on disk; partition the codes into the leaves of a
balanced k-d tree (``build_partition``, rebuilt in a second or so whenever a manifold is
loaded, not cached).  Device side (JAX): the exact nearest-neighbour residual
``R(C_g) = ||m_g - m_ĝ||`` (Eq. 5) by branch and bound over those leaves (``query_exact``;
the tiled brute force stays as ``method="brute"``), and a fast approximate residual for the
search's inner loop, read from a distance field on a regular grid over the code space.

The code (``encode``): for K fingertips with positions p_k and push (= inward contact)
normals n_k, in pair order (0,1), (0,2), ..., (K-2,K-1):

    m = ( |p_i - p_j|            for i < j,     metres
          w * |n_i - n_j|        for i < j )    metres, w = ``normal_weight``

D = K (K - 1).  Both parts are invariant to rigid motions of the grasp, which is what makes a
free-floating hand's configurations comparable with contacts on an object (Sec. IV-B).  The
weight w converts a normal difference (a chord on the unit sphere, 0..2) into metres: with
the default w = 0.05 m, two normals 60 degrees apart (chord 1) weigh as much as 5 cm of
fingertip distance; the sampled Barrett codes then spread over comparable ranges in both
halves (distances 0.01..0.27 m, weighted chords 0..0.1 m).
"""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import time
from functools import partial

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from fsjax._batch import chunked_calls
from fsjax._cache import atomic_savez, cache_dir, cache_key, code_digest
from fsjax.hand import Hand

__all__ = [
    "NORMAL_WEIGHT",
    "ReachabilitySettings",
    "FieldSettings",
    "DistanceField",
    "ReachabilityManifold",
    "LeafPartition",
    "code_size",
    "encode",
    "encode_np",
    "sample_manifold",
    "build_manifold",
    "build_distance_field",
    "build_partition",
    "with_partition",
    "load_or_build_manifold",
    "query_exact",
    "query_fast",
    "query_grasps",
]

NORMAL_WEIGHT = 0.05  # w: metres per unit of normal difference |n_i - n_j| (see module doc)
MANIFOLD_VERSION = 3  # bump when the sampler or the file layout changes (cache key)
FORCE_CLOSURE_CHUNK = 8192  # grasps per quality call of the sampler's force-closure rule
DEFAULT_BLOCK_BYTES = 256 * 2**20  # exact query: largest temporary array held (see _plan)
SUB_BLOCK = 128  # brute-force exact query: samples per recheck group (see _nearest_kernel)
PRUNE_MAX_DIM = 8  # exact query: the k-d branch and bound serves codes of at most this D ("auto")
LEAF_SIZE = 256  # L: samples per leaf of the exact query's partition (build_partition)
TILE = 32  # T: queries per (leaf, queries) work item of the pruned exact query


# --------------------------------------------------------------------------------------------
# Settings
# --------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class ReachabilitySettings:
    """How the manifold M̂ of Sec. IV-B is sampled: hand configurations that can make a
    fingertip grasp (rejection sampling).

    A configuration q, uniform within the hand's grasp range (``Hand.grasp_lower`` /
    ``grasp_upper``; for the Barrett hand ``hand.BARRETT_GRASP_UPPER``), is kept iff
      * its pads can hold an object between them with friction in reserve: the K pad
        contacts (``Hand.grasp_contacts``: the pad-face centres, or on rounded fingertips the
        tip point nearest the grasp centre, with their push normals) are force closed at
        ``friction_reserve`` times the problem's friction coefficient μ (Q above
        ``quality.FORCE_CLOSURE_MARGIN``, torques about the fingertips' centroid over their
        largest distance from it).  A realised grasp's contact normals are its pads' (a pad
        face touches where the surface is tangent to it), so this is the friction a grasp
        realised from the sample needs; DexGraspBench judges force closure at half the
        simulated μ for the same reason;
      * the palm is clear of the grasp: the fingertips, their centroid and the midpoints of
        every pair of them are at least ``palm_clearance`` from every geom not on a finger;
      * it is not degenerate: every pair of fingertips is at least ``min_distance`` apart;
      * the hand does not collide with itself (MuJoCo collision of the hand model alone,
        nominal coupling, any penetrating contact rejects).
    """

    # |M̂| = 2^20: the smallest size from which every further doubling lowers the mean and the
    # 10 % quantile of R of random sphere / bunny-unit grasps by < 2 %
    # (experiments/manifold_size.py, experiments/results/reach_manifold_size.json)
    num_samples: int = 1_048_576
    normal_weight: float = NORMAL_WEIGHT  # w of the code
    normal_code: str = "difference"  # the code's normal half (NORMAL_CODES)
    min_distance: float = 0.01  # metres between any two fingertips
    palm_clearance: float = 0.01  # metres from the grasp to the palm and knuckles
    friction_reserve: float = 0.5  # the pads' force closure is judged at this fraction of μ
    seed: int = 0
    batch: int = 65_536  # candidates per rejection round (host memory only)


@dataclasses.dataclass(frozen=True)
class FieldSettings:
    """The fast path: a distance field over the code space on a regular grid.

    Nodes: ``bins`` per axis over the bounding box of the manifold codes grown by ``margin``
    of its extent on each side; each node stores the exact distance to the nearest manifold
    code.  ``lookup`` reads it by linear interpolation on the Kuhn simplex of the cell that
    holds the query ("simplex": D + 1 nodes, sorted fractional coordinates), by multilinear
    interpolation ("multilinear": 2^D nodes) or at the nearest node ("nearest"); outside the
    box it adds the distance to the box in quadrature (a lower bound there).  All three are
    within sum_v w_v |m - v| of the exact R inside the box (R is 1-Lipschitz; w_v are the
    interpolation weights of nodes v), given exact node values.  If
    bins^D > max_cells (e.g. K = 4, D = 12) no field is built and ``query_fast`` falls back
    to the exact query.
    """

    bins: int = 16
    margin: float = 0.1
    lookup: str = "simplex"
    max_cells: int = 2**25
    method: str = "auto"  # node values: "exact", "sweep" or "auto" (build_distance_field)


# --------------------------------------------------------------------------------------------
# The code m (Eq. 5)
# --------------------------------------------------------------------------------------------
def code_size(num_fingers: int) -> int:
    """D = K (K - 1): K(K-1)/2 distances and as many normal differences."""
    return num_fingers * (num_fingers - 1)


def _pairs(num_fingers: int) -> tuple[np.ndarray, np.ndarray]:
    i, j = np.triu_indices(num_fingers, k=1)
    return i, j


def _check_poses(positions, normals, num_fingers: int | None = None) -> None:
    p_shape, n_shape = np.shape(positions), np.shape(normals)
    if len(p_shape) < 2 or p_shape[-1] != 3:
        raise ValueError(f"positions must have shape (..., K, 3), got {p_shape}")
    if p_shape != n_shape:
        raise ValueError(f"positions {p_shape} and normals {n_shape} must have the same shape")
    if p_shape[-2] < 2:
        raise ValueError(f"a grasp needs at least 2 fingertips, got K = {p_shape[-2]}")
    if num_fingers is not None and p_shape[-2] != num_fingers:
        raise ValueError(
            f"wrong number of fingers: the manifold is for K = {num_fingers}, "
            f"the grasps have K = {p_shape[-2]}")


NORMAL_CODES = ("difference", "opposition")


def _normal_part(xp, positions, normals, kind: str):
    """The code's normal half for pairs (i, j), i < j: ``difference`` |n_i - n_j| (Eq. 5's
    normal differences) or ``opposition`` (n_i - n_j) . e_ij with e_ij the unit vector from
    p_i to p_j, which says how squarely the two pads push towards each other along their edge."""
    i, j = _pairs(positions.shape[-2])
    dn = normals[..., i, :] - normals[..., j, :]
    if kind == "difference":
        return xp.linalg.norm(dn, axis=-1)
    if kind == "opposition":
        e = positions[..., j, :] - positions[..., i, :]
        e = e / xp.maximum(xp.linalg.norm(e, axis=-1, keepdims=True), 1e-12)
        return xp.sum(dn * e, axis=-1)
    raise ValueError(f"normal code must be one of {NORMAL_CODES}, got {kind!r}")


def encode(positions, normals, normal_weight: float = NORMAL_WEIGHT, normal_code: str = "difference") -> jax.Array:
    """Affine-invariant code m (..., D) of fingertip poses (..., K, 3) (Eq. 5; module doc).

    Jittable; ``normals`` are push / inward contact normals (unit).
    """
    _check_poses(positions, normals)
    positions = jnp.asarray(positions)
    normals = jnp.asarray(normals)
    i, j = _pairs(positions.shape[-2])
    dist = jnp.linalg.norm(positions[..., i, :] - positions[..., j, :], axis=-1)
    return jnp.concatenate([dist, normal_weight * _normal_part(jnp, positions, normals, normal_code)], axis=-1)


def encode_np(positions: np.ndarray, normals: np.ndarray, normal_weight: float = NORMAL_WEIGHT,
              normal_code: str = "difference") -> np.ndarray:
    """numpy float64 twin of :func:`encode` (host builds and references)."""
    _check_poses(positions, normals)
    positions = np.asarray(positions, np.float64)
    normals = np.asarray(normals, np.float64)
    i, j = _pairs(positions.shape[-2])
    dist = np.linalg.norm(positions[..., i, :] - positions[..., j, :], axis=-1)
    return np.concatenate([dist, normal_weight * _normal_part(np, positions, normals, normal_code)], axis=-1)


# --------------------------------------------------------------------------------------------
# Containers (pytrees: arrays are leaves, settings are static)
# --------------------------------------------------------------------------------------------
@partial(jax.tree_util.register_dataclass,
         data_fields=["values", "lo", "step", "nearest"], meta_fields=["bins", "lookup"])
@dataclasses.dataclass(frozen=True)
class DistanceField:
    """Distance to the nearest manifold code at the nodes of a regular grid (fast path)."""

    values: jax.Array  # (bins,)*D float32, exact distance node -> nearest code
    lo: jax.Array  # (D,) first node
    step: jax.Array  # (D,) node spacing
    bins: int
    lookup: str  # "simplex", "multilinear" or "nearest" (FieldSettings)
    nearest: jax.Array | None = None  # (bins,)*D int32, the sample each node's value measures


@partial(jax.tree_util.register_dataclass,
         data_fields=["codes", "index", "lo", "hi", "split_axis", "split_value"],
         meta_fields=["num_samples"])
@dataclasses.dataclass(frozen=True)
class LeafPartition:
    """A balanced k-d partition of the manifold codes into N leaves of at most L samples.

    Built on the host by :func:`build_partition` (median splits along the axis of largest
    spread); the exact query (:func:`query_exact`) prunes whole leaves with it.  N is a power
    of two; internal nodes are in heap order (node i has children 2i + 1 and 2i + 2, leaf l
    is node N - 1 + l), and leaf l holds the samples ``index[l]`` in the order of ``codes[l]``.
    """

    codes: jax.Array  # (N, L, D) samples in leaf order, +inf in the padding slots
    index: jax.Array  # (N, L) int32 index of each slot into the manifold's arrays (0 if padding)
    lo: jax.Array  # (N, D) bounding box of each leaf's samples
    hi: jax.Array  # (N, D)
    split_axis: jax.Array  # (N - 1,) int32 split axis of each internal node
    split_value: jax.Array  # (N - 1,) a query goes right iff its coordinate is > this
    num_samples: int  # M of the codes it was built from (a stale partition is refused)

    @property
    def num_leaves(self) -> int:
        return int(self.codes.shape[0])

    @property
    def leaf_size(self) -> int:
        return int(self.codes.shape[1])


@partial(jax.tree_util.register_dataclass,
         data_fields=["codes", "joints", "positions", "normals", "field", "partition"],
         meta_fields=["settings", "hand_name", "num_fingers", "key", "mu"])
@dataclasses.dataclass(frozen=True)
class ReachabilityManifold:
    """The sampled reachability manifold M̂ = {m_ĝ} of Sec. IV-B, on the device (float32)."""

    codes: jax.Array  # (M, D)
    joints: jax.Array  # (M, A) actuated coordinates q of each sample
    positions: jax.Array  # (M, K, 3) fingertip positions, hand frame
    normals: jax.Array  # (M, K, 3) fingertip push normals, hand frame
    field: DistanceField | None  # fast path; None where bins^D is too large
    settings: ReachabilitySettings
    hand_name: str
    num_fingers: int
    key: str  # cache key of the samples
    partition: LeafPartition | None = None  # exact query's leaves (with_partition); None: none
    mu: float = float("nan")  # friction coefficient the samples' pads are force closed at

    @property
    def size(self) -> int:
        return int(self.codes.shape[0])

    @property
    def code_size(self) -> int:
        return int(self.codes.shape[1])

    def encode(self, positions, normals) -> jax.Array:
        """The code of grasps (..., K, 3) with this manifold's weighting."""
        _check_poses(positions, normals, self.num_fingers)
        return encode(positions, normals, self.settings.normal_weight, self.settings.normal_code)


# --------------------------------------------------------------------------------------------
# Host side: rejection sampling
# --------------------------------------------------------------------------------------------
def _apart(pos: np.ndarray, s: ReachabilitySettings) -> np.ndarray:
    """(n,) bool: every pair of fingertips (n, K, 3) at least ``min_distance`` apart."""
    i, j = _pairs(pos.shape[1])
    return np.linalg.norm(pos[:, i] - pos[:, j], axis=-1).min(axis=1) >= s.min_distance


def _grasp_points(pos: jax.Array) -> jax.Array:
    """(P, 3) points an object held by fingertips (K, 3) occupies: the tips, their centroid
    and the midpoint of every pair."""
    i, j = _pairs(pos.shape[0])
    return jnp.concatenate([pos, pos.mean(axis=0, keepdims=True), 0.5 * (pos[i] + pos[j])])


def _palm_clearance_fn(hand: Hand):
    """Jitted (n, A) q, (n, K, 3) grasp contacts -> (n,) least distance of the grasp points
    to the non-finger geoms."""
    geometry = hand.geometry
    palm = np.flatnonzero(geometry.finger < 0)
    if palm.size == 0:
        return jax.jit(lambda q, contacts: jnp.full(q.shape[:1], jnp.inf, q.dtype))

    def one(q, contacts):
        xpos, xmat, _ = hand.link_frames(hand.qpos(q))
        return jnp.min(geometry.distances(xpos, xmat, _grasp_points(contacts), palm))

    return jax.jit(jax.vmap(one))


def _pads_force_closed(pos: np.ndarray, nrm: np.ndarray, mu: float) -> np.ndarray:
    """(n,) bool: the pad contacts (n, K, 3) can hold an object at friction μ.

    K >= 3: force closed (batched Q, exact for K = 3), each grasp moved to its fingertips'
    centroid and scaled by their largest distance from it, so that one call serves all (the
    torque scale of each is its own size).  K = 2, where point contacts never resist the torque
    about the line through them: antipodal, each push direction within the friction cone about
    the line to the other fingertip.
    """
    from fsjax import quality

    if pos.shape[1] == 2:
        e = pos[:, 1] - pos[:, 0]
        e = e / np.maximum(np.linalg.norm(e, axis=-1, keepdims=True), 1e-12)
        cos = np.minimum(np.sum(nrm[:, 0] * e, axis=-1), -np.sum(nrm[:, 1] * e, axis=-1))
        return cos > 1.0 / np.sqrt(1.0 + mu * mu)
    centroid = pos.mean(axis=1, keepdims=True)
    size = np.linalg.norm(pos - centroid, axis=-1).max(axis=1)[:, None, None]
    unit = (pos - centroid) / np.maximum(size, 1e-9)
    # chunks of one size: whatever the batch and the share that passed the rules before, every
    # call runs one compiled program
    q = chunked_calls(lambda p, n: quality.l1_quality(p, n, center=np.zeros(3), mu=mu, radius=1.0),
                      (unit, nrm), FORCE_CLOSURE_CHUNK)
    return quality.force_closed(q)


def _self_collision(hand: Hand, qpos: np.ndarray) -> np.ndarray:
    """(n,) bool: the hand model has a penetrating contact at joint positions qpos (n, J)."""
    m = hand.model
    d = mujoco.MjData(m)
    out = np.zeros(len(qpos), bool)
    for n, qp in enumerate(qpos):
        d.qpos[:] = qp
        mujoco.mj_kinematics(m, d)
        mujoco.mj_collision(m, d)
        if d.ncon:
            out[n] = bool(np.any(d.contact.dist[: d.ncon] < 0.0))
    return out


def _fk_batch(hand: Hand):
    return jax.jit(jax.vmap(hand.grasp_contacts))


def sample_manifold(hand: Hand, settings: ReachabilitySettings = ReachabilitySettings(), *, mu: float,
                    verbose: bool = False) -> dict[str, np.ndarray]:
    """Rejection-sample ``settings.num_samples`` fingertip-grasp configurations (host, float64).

    Args:
        hand: the hand.
        settings: sample count and rejection rules (:class:`ReachabilitySettings`).
        mu: the friction coefficient the pads' force closure is judged at (the problem's).
        verbose: a progress bar.

    Returns named arrays: ``joints (M,A)``, ``positions (M,K,3)``, ``normals (M,K,3)``,
    ``codes (M,D)``, ``acceptance`` (the fraction of candidates kept) and ``survival`` (the
    fraction passing each rule in turn: apart, palm clear, force closed, no self-collision).
    """
    from tqdm import tqdm

    if settings.num_samples < 1:
        raise ValueError(f"an empty manifold: num_samples = {settings.num_samples} must be >= 1")
    if not (np.isfinite(mu) and mu > 0):
        raise ValueError(f"the manifold needs a friction coefficient mu > 0, got {mu}")
    rng = np.random.default_rng(settings.seed)
    fk = _fk_batch(hand)
    clearance = _palm_clearance_fn(hand)
    kept_q, kept_p, kept_n = [], [], []
    total, tried = 0, 0
    passed = np.zeros(4, np.int64)
    bar = tqdm(total=settings.num_samples, desc=f"manifold {hand.name}", unit="sample", disable=not verbose)
    with bar:
        while total < settings.num_samples:
            q = hand.sample_q(rng, settings.batch, grasp_range=True)
            with jax.enable_x64(True):
                pos, nrm = (np.asarray(a) for a in fk(jnp.asarray(q)))
            tried += len(q)
            idx = np.flatnonzero(_apart(pos, settings))
            passed[0] += idx.size
            idx = idx[np.asarray(clearance(jnp.asarray(q[idx], jnp.float32), jnp.asarray(pos[idx], jnp.float32)))
                      >= settings.palm_clearance]
            passed[1] += idx.size
            if idx.size:
                idx = idx[_pads_force_closed(pos[idx], nrm[idx], settings.friction_reserve * mu)]
            passed[2] += idx.size
            idx = idx[~_self_collision(hand, q[idx] @ hand.coupling.T + hand.coupling_offset)]
            passed[3] += idx.size
            kept_q.append(q[idx])
            kept_p.append(pos[idx])
            kept_n.append(nrm[idx])
            total += len(idx)
            bar.update(min(len(idx), settings.num_samples - bar.n))
            if tried >= 200 * settings.batch and total == 0:
                raise ValueError(f"hand {hand.name!r}: no configuration can make a fingertip grasp at "
                                 f"mu = {mu} in {tried} tries")
    m = settings.num_samples
    joints = np.concatenate(kept_q)[:m]
    positions = np.concatenate(kept_p)[:m]
    normals = np.concatenate(kept_n)[:m]
    return {
        "joints": joints,
        "positions": positions,
        "normals": normals,
        "codes": encode_np(positions, normals, settings.normal_weight, settings.normal_code),
        "acceptance": np.float64(total / tried),
        "survival": passed / tried,
    }


def _manifold_key(hand: Hand, settings: ReachabilitySettings, mu: float) -> str:
    s = dataclasses.asdict(settings)  # batch included: it sets the order of the draws
    return cache_key(hand=hand.name, mjcf=hand.mjcf_digest, coupling=hand.coupling.tolist(),
                     lower=hand.grasp_lower.tolist(), upper=hand.grasp_upper.tolist(), settings=s,
                     mu=float(mu), version=MANIFOLD_VERSION)


def _field_grid(codes: np.ndarray, settings: FieldSettings) -> tuple[np.ndarray, np.ndarray]:
    cmin, cmax = codes.min(axis=0), codes.max(axis=0)
    extent = np.maximum(cmax - cmin, 1e-6)
    lo = cmin - settings.margin * extent
    step = (cmax + settings.margin * extent - lo) / (settings.bins - 1)
    return lo, step


def _grid_nodes(lo: np.ndarray, step: np.ndarray, bins: int, start: int, stop: int) -> np.ndarray:
    """Coordinates (n, D) of grid nodes start..stop-1 in C order of the (bins,)*D grid."""
    idx = np.stack(np.unravel_index(np.arange(start, stop), (bins,) * len(lo)), axis=-1)
    return lo + idx * step


def _field_exact(codes: np.ndarray, lo, step, bins: int) -> tuple[np.ndarray, np.ndarray]:
    """Exact node values and nearest samples by the device brute force of :func:`query_exact` (GPU, or small)."""
    samples = jnp.asarray(codes, jnp.float32)
    total = bins ** len(lo)
    out = np.empty(total, np.float32)
    index = np.empty(total, np.int32)
    chunk = 1 << 18
    for start in range(0, total, chunk):
        stop = min(start + chunk, total)
        nodes = jnp.asarray(_grid_nodes(lo, step, bins, start, stop), jnp.float32)
        mode = _default_mode()
        qb, mb = _blocks(stop - start, len(codes), DEFAULT_BLOCK_BYTES)
        d, i = _nearest_kernel(samples, nodes, qb, mb, mode)
        out[start:stop], index[start:stop] = np.asarray(d), np.asarray(i)
    return out, index


@partial(jax.jit, static_argnames=("bins", "rounds"))
def _field_sweep_kernel(codes: jax.Array, lo: jax.Array, step: jax.Array, bins: int, rounds: int):
    """Vector propagation of nearest-sample candidates over the grid (Danielsson-style).

    Every node starts with the nearest of the samples in the 2^D cells around it (each
    sample seeds the corners of its cell), then axis-by-axis forward and backward raster
    sweeps let a node adopt its neighbour's candidate when that one is closer.  Values are
    exact distances to the node's final candidate: an upper bound on the true nearest
    distance, equal to it wherever the nearest sample's Voronoi cell is reached through
    grid neighbours (measured in tests and the benchmark).
    """
    num, dim = codes.shape
    total = bins**dim
    strides = np.array([bins ** (dim - 1 - d) for d in range(dim)], np.int64)
    base = jnp.clip(jnp.floor((codes - lo) / step), 0, bins - 2).astype(jnp.int32)  # (M, D)
    corners = np.array(np.unravel_index(np.arange(2**dim), (2,) * dim)).T  # (2^D, D)
    cand = jnp.full((total,), -1, jnp.int32)
    best = jnp.full((total,), jnp.inf, codes.dtype)
    sid = jnp.arange(num, dtype=jnp.int32)
    for c in corners:  # seeding: 2^D scatter-mins of M samples
        node_i = base + jnp.asarray(c, jnp.int32)
        flat = node_i @ jnp.asarray(strides, jnp.int32)
        d2 = jnp.sum((lo + node_i * step - codes) ** 2, axis=-1)
        new_best = best.at[flat].min(d2)
        win = d2 <= new_best[flat]
        cand = cand.at[jnp.where(win, flat, total)].set(sid, mode="drop")
        best = new_best
    cand = cand.reshape((bins,) * dim)
    best = best.reshape((bins,) * dim)

    def sweep_axis(cand, best, axis, reverse):
        c = jnp.moveaxis(cand, axis, 0).reshape(bins, -1)
        b = jnp.moveaxis(best, axis, 0).reshape(bins, -1)
        others = [d for d in range(dim) if d != axis]
        rest = np.stack(np.unravel_index(np.arange(bins ** (dim - 1)), (bins,) * (dim - 1)), -1)
        rest_xyz = lo[np.array(others)] + jnp.asarray(rest, codes.dtype) * step[np.array(others)]

        def body(carry, xs):
            prev_c = carry
            cur_c, cur_b, i = xs
            pc = jnp.maximum(prev_c, 0)
            diff_axis = lo[axis] + i * step[axis] - codes[pc, axis]
            diff_rest = rest_xyz - codes[pc][:, np.array(others)]
            d2 = diff_axis**2 + jnp.sum(diff_rest**2, axis=-1)
            d2 = jnp.where(prev_c >= 0, d2, jnp.inf)
            take = d2 < cur_b
            new_c = jnp.where(take, prev_c, cur_c)
            return new_c, (new_c, jnp.where(take, d2, cur_b))

        idx = jnp.arange(bins, dtype=codes.dtype)
        _, (c2, b2) = jax.lax.scan(body, jnp.full(c.shape[1], -1, jnp.int32), (c, b, idx),
                                   reverse=reverse)
        shape = (bins,) + tuple(bins for _ in others)
        return (jnp.moveaxis(c2.reshape(shape), 0, axis), jnp.moveaxis(b2.reshape(shape), 0, axis))

    for _ in range(rounds):
        for axis in range(dim):
            for reverse in (False, True):
                cand, best = sweep_axis(cand, best, axis, reverse)
    return jnp.sqrt(best), cand


def build_distance_field(codes: np.ndarray, settings: FieldSettings = FieldSettings(),
                         *, method: str | None = None) -> dict[str, np.ndarray] | None:
    """The distance field of the fast path over the manifold codes (M, D).

    ``method`` (default ``settings.method``): "exact" (device brute force over all nodes, as
    :func:`query_exact`), "sweep" (candidate propagation, :func:`_field_sweep_kernel`,
    O(nodes * D) per sweep) or "auto" (exact when nodes * samples <= 2e10, else sweep: the
    default 16^6-node field of a 10^6-sample manifold is a sweep on every backend).  Returns named
    arrays ``values`` ((bins,)*D float32), ``nearest`` ((bins,)*D int32: the sample whose
    distance each node holds), ``lo`` (D,), ``step`` (D,), or None when
    bins^D > ``settings.max_cells`` (the fast query then falls back to the exact one).
    """
    codes = np.asarray(codes, np.float64)
    if codes.ndim != 2 or len(codes) == 0:
        raise ValueError(f"an empty manifold: codes have shape {codes.shape}")
    if settings.bins < 2:
        raise ValueError(f"FieldSettings.bins must be >= 2, got {settings.bins}")
    if settings.lookup not in LOOKUPS:
        raise ValueError(f"FieldSettings.lookup must be one of {LOOKUPS}, got {settings.lookup!r}")
    dim = codes.shape[1]
    if float(settings.bins) ** dim > settings.max_cells:
        return None
    lo, step = _field_grid(codes, settings)
    total = settings.bins**dim
    method = settings.method if method is None else method
    if method == "auto":
        method = "exact" if total * len(codes) <= 2e10 else "sweep"
    if method == "exact":
        values, nearest = _field_exact(codes, lo, step, settings.bins)
    elif method == "sweep":
        values, nearest = _field_sweep_kernel(jnp.asarray(codes, jnp.float32),
                                              jnp.asarray(lo, jnp.float32),
                                              jnp.asarray(step, jnp.float32),
                                              settings.bins, 2)
        values, nearest = np.asarray(values, np.float32), np.asarray(nearest, np.int32)
    else:
        raise ValueError(f"unknown distance-field method {method!r} (auto, exact, sweep)")
    shape = (settings.bins,) * dim
    return {"values": values.reshape(shape), "nearest": nearest.reshape(shape), "lo": lo, "step": step}


def build_partition(codes: np.ndarray, leaf_size: int = LEAF_SIZE) -> dict[str, np.ndarray]:
    """Balanced k-d partition of the codes (M, D) for the exact query (host, numpy).

    N = the smallest power of two with N * leaf_size >= M leaves.  Every node splits its
    samples at the median of the axis of largest spread (the first ceil(n / 2) go left), so
    after log2(N) levels every leaf holds floor(M / N) or ceil(M / N) samples, at least one
    and at most ``leaf_size``.  Returns named arrays for :class:`LeafPartition` (float32
    codes, as on the device: the boxes then bound the device's codes exactly).
    """
    codes = np.asarray(codes, np.float32)
    if codes.ndim != 2 or len(codes) == 0:
        raise ValueError(f"an empty manifold: codes have shape {codes.shape}")
    if leaf_size < 2 or leaf_size & (leaf_size - 1):
        raise ValueError(f"leaf_size must be a power of two >= 2, got {leaf_size}")
    num, dim = codes.shape
    num_leaves = 1
    while num_leaves * leaf_size < num:
        num_leaves *= 2
    x = codes.copy()  # kept in the current order: every node is a contiguous slice
    order = np.arange(num)
    bounds = [0, num]
    split_axis = np.zeros(num_leaves - 1, np.int32)
    split_value = np.zeros(num_leaves - 1, np.float32)
    node = 0
    while len(bounds) - 1 < num_leaves:
        new_bounds = [0]
        for a, b in zip(bounds[:-1], bounds[1:]):
            seg = x[a:b]
            axis = int(np.argmax(seg.max(axis=0) - seg.min(axis=0)))
            left = (b - a + 1) // 2
            p = np.argpartition(seg[:, axis], left - 1)
            x[a:b] = seg[p]
            order[a:b] = order[a:b][p]
            right_min = x[a + left:b, axis].min() if b > a + left else x[a + left - 1, axis]
            split_axis[node] = axis
            split_value[node] = 0.5 * (x[a + left - 1, axis] + right_min)
            node += 1
            new_bounds += [a + left, b]
        bounds = new_bounds
    starts = np.asarray(bounds[:-1])
    sizes = np.diff(bounds)
    leaf = np.repeat(np.arange(num_leaves), sizes)
    slot = np.arange(num) - starts[leaf]
    leaf_codes = np.full((num_leaves, leaf_size, dim), np.inf, np.float32)
    leaf_codes[leaf, slot] = x
    index = np.zeros((num_leaves, leaf_size), np.int32)
    index[leaf, slot] = order
    return {"codes": leaf_codes, "index": index,
            "lo": np.minimum.reduceat(x, starts, axis=0),
            "hi": np.maximum.reduceat(x, starts, axis=0),
            "split_axis": split_axis, "split_value": split_value}


def _partition_to_device(codes: np.ndarray, leaf_size: int = LEAF_SIZE, pdata: dict | None = None) -> LeafPartition:
    pdata = build_partition(codes, leaf_size) if pdata is None else pdata
    return LeafPartition(**{k: jnp.asarray(v) for k, v in pdata.items()},
                         num_samples=int(len(codes)))


def with_partition(manifold: ReachabilityManifold,
                   leaf_size: int = LEAF_SIZE) -> ReachabilityManifold:
    """The manifold with a fresh :class:`LeafPartition` of its codes (host build).

    Manifolds from :func:`build_manifold` / :func:`load_or_build_manifold` already carry one;
    call this after replacing ``codes`` (e.g. a prefix of the samples) or to change L.
    """
    _check_manifold(manifold)
    part = _partition_to_device(np.asarray(manifold.codes), leaf_size)
    return dataclasses.replace(manifold, partition=part)


def build_manifold(hand: Hand, settings: ReachabilitySettings = ReachabilitySettings(),
                   field: FieldSettings | None = FieldSettings(), *, mu: float, verbose: bool = False):
    """Sample M̂ at friction ``mu`` and its distance field (no cache): a :class:`ReachabilityManifold`."""
    data = sample_manifold(hand, settings, mu=mu, verbose=verbose)
    fdata = build_distance_field(data["codes"], field) if field is not None else None
    return _to_device(data, fdata, hand, settings, field, _manifold_key(hand, settings, mu), mu)


def _to_device(data, fdata, hand, settings, field_settings, key, mu, pdata=None) -> ReachabilityManifold:
    codes = np.asarray(data["codes"])
    if codes.ndim != 2 or len(codes) == 0:
        raise ValueError(f"an empty manifold for hand {hand.name!r}: codes {codes.shape}")
    if codes.shape[1] != code_size(hand.num_fingers):
        raise ValueError(f"manifold codes have D = {codes.shape[1]}, hand {hand.name!r} "
                         f"needs D = {code_size(hand.num_fingers)}")
    f = None
    if fdata is not None:
        f = DistanceField(values=jnp.asarray(fdata["values"], jnp.float32),
                          lo=jnp.asarray(fdata["lo"], jnp.float32),
                          step=jnp.asarray(fdata["step"], jnp.float32),
                          bins=int(fdata["values"].shape[0]),
                          lookup=str(field_settings.lookup),
                          nearest=jnp.asarray(fdata["nearest"], jnp.int32))
    codes = np.asarray(codes, np.float32)
    return ReachabilityManifold(
        codes=jnp.asarray(codes),
        joints=jnp.asarray(data["joints"], jnp.float32),
        positions=jnp.asarray(data["positions"], jnp.float32),
        normals=jnp.asarray(data["normals"], jnp.float32),
        field=f, settings=settings, hand_name=hand.name, num_fingers=hand.num_fingers, key=key,
        partition=_partition_to_device(codes, pdata=pdata), mu=float(mu))


def load_or_build_manifold(hand: Hand, settings: ReachabilitySettings = ReachabilitySettings(),
                           field: FieldSettings | None = FieldSettings(), *, mu: float,
                           verbose: bool = False) -> ReachabilityManifold:
    """The manifold of ``hand`` at friction ``mu`` from the disk cache, building (and caching)
    it if missing.

    Cache: ``cache_dir("reachability")``, one ``.npz`` for the samples keyed by the hand (name,
    MJCF digest, coupling, grasp range), ``settings`` and ``mu``, one for the field keyed
    additionally by ``field``.
    """
    if settings.num_samples < 1:
        raise ValueError(f"an empty manifold: num_samples = {settings.num_samples} must be >= 1")
    folder = cache_dir("reachability")
    key = _manifold_key(hand, settings, mu)
    path = folder / f"{hand.name}_{key}.npz"
    with _build_lock(folder / f"{hand.name}_{key}.lock"):  # parallel processes build it once
        return _load_or_build(hand, settings, field, mu, verbose, folder, key, path)


@contextlib.contextmanager
def _build_lock(path):
    """An exclusive lock on ``path`` (POSIX ``flock``), held while a cache entry is built."""
    with open(path, "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def _load_or_build(hand, settings, field, mu, verbose, folder, key, path) -> ReachabilityManifold:
    if path.exists():
        with np.load(path) as z:
            data = {k: z[k] for k in z.files}
    else:
        if verbose:
            print(f"building reachability manifold {path.name}", flush=True)
        data = sample_manifold(hand, settings, mu=mu, verbose=verbose)
        atomic_savez(path, **{k: (v.astype(np.float32) if k != "joints" and v.ndim else v)
                               for k, v in data.items()})
    fdata = None
    if field is not None:
        node_settings = dataclasses.asdict(field)
        node_settings.pop("lookup")  # read-time only: the node values do not depend on it
        fkey = cache_key(samples=key, field=node_settings, version=MANIFOLD_VERSION)
        fpath = folder / f"{hand.name}_{key}_field_{fkey}.npz"
        if fpath.exists():
            with np.load(fpath) as z:
                fdata = {k: z[k] for k in z.files}
        # files from before the nodes kept their nearest sample are rebuilt
        if fdata is None or ("values" in fdata and "nearest" not in fdata):
            if verbose:
                print(f"building distance field {fpath.name}", flush=True)
            fdata = build_distance_field(data["codes"], field)
            atomic_savez(fpath, **(fdata if fdata is not None else {"none": np.zeros(0)}))
        elif "values" not in fdata:  # no field for these settings (bins^D too large)
            fdata = None
    # the exact query's k-d partition, built once (about 1 s on a CPU for 2^20 samples)
    ppath = folder / f"{hand.name}_{key}_partition_{LEAF_SIZE}_{code_digest('reachability')}.npz"
    if ppath.exists():
        with np.load(ppath) as z:
            pdata = {k: z[k] for k in z.files}
    else:
        pdata = build_partition(np.asarray(data["codes"], np.float32), LEAF_SIZE)
        atomic_savez(ppath, **pdata)
    return _to_device(data, fdata, hand, settings, field, key, mu, pdata)


# --------------------------------------------------------------------------------------------
# Device side: exact query
# --------------------------------------------------------------------------------------------
def _default_mode() -> str:
    """Tile arithmetic: "dot" (a matmul, then min) on CPU; "fused" (the expansion written out
    per code axis, which XLA fuses with the min so no tile is ever stored) elsewhere."""
    return "dot" if jax.default_backend() == "cpu" else "fused"


def _blocks(num_queries: int, num_samples: int, budget_bytes: int) -> tuple[int, int]:
    """Tile sizes (queries, samples) with q_block * m_block * 4 bytes <= budget.

    On CPU tiles stay small (at most 256 x 2048: a tile that fits the caches is several times
    faster there); elsewhere they are as large as the budget allows (up to 2^16 x 16384),
    for parallelism.
    """
    if budget_bytes < 4 * SUB_BLOCK:
        raise ValueError(f"block budget {budget_bytes} bytes is below one sub-block")
    cpu = jax.default_backend() == "cpu"
    m_pad = -(-num_samples // SUB_BLOCK) * SUB_BLOCK
    m_cap = 2048 if cpu else 16_384
    m_block = min(m_pad, m_cap, max(SUB_BLOCK, (budget_bytes // 4 // SUB_BLOCK) * SUB_BLOCK))
    q_cap = 256 if cpu else 1 << 16
    q_block = max(1, min(budget_bytes // (4 * m_block), num_queries, q_cap))
    q_block = 1 << (q_block.bit_length() - 1) if q_block < num_queries else q_block
    return q_block, m_block


@partial(jax.jit, static_argnames=("q_block", "m_block", "mode"))
def _nearest_kernel(samples: jax.Array, queries: jax.Array, q_block: int, m_block: int,
                    mode: str = "fused"):
    """Exact nearest sample (index (Q,), distance (Q,)) by tiled brute force.

    Tiles of q_block x m_block hold ||b||^2 - 2 a.b (the ||a||^2 term is constant per query;
    codes are centred on the sample mean first to keep the expansion well conditioned); each
    tile reduces to the minimum of every SUB_BLOCK group of samples, a running minimum keeps
    the best group per query, and a final pass recomputes ||a - b|| directly for the
    SUB_BLOCK samples of the winning group ("exact recheck of the winner").
    """
    num_samples, dim = samples.shape
    num_queries = queries.shape[0]
    dtype = samples.dtype
    mean = jnp.mean(samples, axis=0)
    s = samples - mean
    x = queries - mean
    nmb = -(-num_samples // m_block)
    m_pad = nmb * m_block
    s = jnp.pad(s, ((0, m_pad - num_samples), (0, 0)))
    valid = jnp.arange(m_pad) < num_samples
    sn = jnp.where(valid, jnp.sum(s * s, axis=1), jnp.inf)
    nqb = -(-num_queries // q_block)
    x = jnp.pad(x, ((0, nqb * q_block - num_queries), (0, 0)))
    s_blocks = s.reshape(nmb, m_block, dim)
    sn_blocks = sn.reshape(nmb, m_block)
    groups = m_block // SUB_BLOCK
    s_groups = s.reshape(m_pad // SUB_BLOCK, SUB_BLOCK, dim)
    valid_groups = valid.reshape(m_pad // SUB_BLOCK, SUB_BLOCK)

    def one_query_block(xb):  # (q_block, D)
        def scan_body(carry, blk):
            best_v, best_g = carry
            sb, snb, b = blk
            if mode == "dot":
                d2 = snb[None, :] - 2.0 * jnp.dot(xb, sb.T, precision="highest")
            else:
                d2 = snb[None, :]
                for d in range(dim):  # unrolled: fused into one elementwise + reduce kernel
                    d2 = d2 - 2.0 * xb[:, d, None] * sb[None, :, d]
            gmin = jnp.min(d2.reshape(q_block, groups, SUB_BLOCK), axis=2)
            g = jnp.argmin(gmin, axis=1)
            v = jnp.min(gmin, axis=1)
            better = v < best_v
            return (jnp.where(better, v, best_v),
                    jnp.where(better, b * groups + g.astype(jnp.int32), best_g)), None

        init = (jnp.full((q_block,), jnp.inf, dtype), jnp.zeros((q_block,), jnp.int32))
        (_, best_g), _ = jax.lax.scan(
            scan_body, init, (s_blocks, sn_blocks, jnp.arange(nmb, dtype=jnp.int32)))
        cand = s_groups[best_g]  # (q_block, SUB_BLOCK, D)
        d2 = jnp.sum((xb[:, None, :] - cand) ** 2, axis=-1)
        d2 = jnp.where(valid_groups[best_g], d2, jnp.inf)
        k = jnp.argmin(d2, axis=1).astype(jnp.int32)
        return best_g * SUB_BLOCK + k

    index = jax.lax.map(one_query_block, x.reshape(nqb, q_block, dim)).reshape(-1)[:num_queries]
    residual = jnp.linalg.norm(queries - samples[index], axis=-1)
    return residual, index


def _check_codes(codes, dim: int, what: str = "codes") -> None:
    shape = np.shape(codes)
    if len(shape) < 1 or shape[-1] != dim:
        raise ValueError(f"{what} must have shape (..., {dim}) for this manifold, got {shape}")
    if isinstance(codes, jax.core.Tracer):
        return
    finite = jnp.all(jnp.isfinite(codes)) if isinstance(codes, jax.Array) else \
        np.all(np.isfinite(np.asarray(codes, np.float64)))
    if not bool(finite):
        raise ValueError(f"{what} contain NaN or inf")


def _check_manifold(manifold: ReachabilityManifold) -> None:
    if manifold.codes.shape[0] == 0:
        raise ValueError("an empty manifold: it has no samples")


def _leaf_d2(queries: jax.Array, samples: jax.Array) -> jax.Array:
    """Squared distances (..., T, L) of queries (..., T, D) to samples (..., L, D).

    Written as differences (not the ||a||^2 - 2 a.b expansion), axis by axis in a fixed order:
    exact float32 distances, and the same rounding wherever this is called.
    """
    d2 = None
    for d in range(queries.shape[-1]):  # unrolled: one fused elementwise kernel
        diff = queries[..., :, None, d] - samples[..., None, :, d]
        d2 = diff * diff if d2 is None else d2 + diff * diff
    return d2


def _descend(part: LeafPartition, queries: jax.Array) -> jax.Array:
    """The leaf (Q,) whose k-d cell holds each query (Q, D): log2(N) fixed steps."""
    num_internal = part.split_axis.shape[0]
    node = jnp.zeros(queries.shape[0], jnp.int32)
    for _ in range(int(num_internal + 1).bit_length() - 1):
        axis = part.split_axis[node]
        x = jnp.take_along_axis(queries, axis[:, None], axis=1)[:, 0]
        node = 2 * node + 1 + (x > part.split_value[node]).astype(jnp.int32)
    return node - num_internal


def _plan(num_queries: int, part: LeafPartition, budget_bytes: int) -> tuple[int, int, int]:
    """Queries per block B, work items per chunk P and queries per item T (= TILE).

    B is a power of two >= 32 (candidate bits are packed 32 to a word).  A block's (N, B)
    box distances and its (B, L, D) home-leaf samples would each take at most
    ``budget_bytes`` as float32 arrays (XLA fuses the first into the bit packing); so would a
    chunk's (P, T, L) distances (fused with their minimum over L).  Below 32 queries' worth
    of budget B stays 32.  Chunks are also capped at 2^20 distances on CPU (cache-sized
    tiles) and 2^24 elsewhere (enough for a GPU, while a
    block's last, partly empty chunk wastes little); blocks at 2^12 queries on CPU and 2^14
    elsewhere.
    """
    num_leaves, leaf_size, dim = part.codes.shape
    if budget_bytes < 4 * TILE * leaf_size:
        raise ValueError(f"block budget {budget_bytes} bytes is below one {TILE} x {leaf_size} "
                         "work item of the pruned exact query")
    cpu = jax.default_backend() == "cpu"
    per_query = 4 * max(num_leaves, leaf_size * dim)
    block = max(32, min(budget_bytes // per_query, 1 << (12 if cpu else 14)))
    block = 1 << (block.bit_length() - 1)
    block = max(32, min(block, 1 << max(0, num_queries - 1).bit_length()))  # what is needed
    item = TILE * leaf_size
    chunk = max(1, min(budget_bytes // (4 * item), (1 << (20 if cpu else 24)) // item))
    return block, min(chunk, num_leaves * -(-block // TILE)), TILE


@partial(jax.jit, static_argnames=("block", "chunk", "tile"))
def _pruned_kernel(part: LeafPartition, queries: jax.Array, block: int, chunk: int,
                   tile: int = TILE):
    """Exact nearest sample by branch and bound over the leaves of ``part``.

    Queries are sorted by the k-d cell that holds them and cut into blocks of B.  Per block:
      1. upper bound: each query's exact nearest distance u within its home leaf, the leaf
         whose box centre is nearest (a better guess than the cell: off the manifold the cells
         are large);
      2. candidates: every other leaf whose bounding box is within u of the query (the box
         distance is a lower bound of the distance to any of its samples, so no leaf holding
         a nearer sample is dropped);
      3. work items: each leaf's candidate queries in groups of T (a leaf's k-th candidate
         found by bisection in the running count of its candidates); a ``while_loop`` takes
         P items at a time, as many rounds as this block needs, computes the T x L exact
         distances of each and merges the per-query minima into the best leaf so far
         (scatter-min, then the winner's leaf);
      4. the nearest sample within each query's best leaf.
    Returns the index (Q,) into the manifold's arrays, and per block the number of work items
    and of candidate (query, leaf) pairs (their T-padding aside, the items hold those).
    """
    num_leaves, leaf_size, dim = part.codes.shape
    num_queries = queries.shape[0]
    order = jnp.argsort(_descend(part, queries))
    num_blocks = -(-num_queries // block)
    pad = num_blocks * block - num_queries
    x = queries[order]
    x = jnp.concatenate([x, jnp.broadcast_to(x[-1:], (pad, dim))])  # duplicates, dropped
    centre = 0.5 * (part.lo + part.hi)
    leaf_ids = jnp.arange(num_leaves, dtype=jnp.int32)
    lanes = jnp.arange(tile, dtype=jnp.int32)
    word_steps = max(1, (block // 32 - 1).bit_length())

    def nearest_in(xb, leaf):  # (B, D), (B,) -> min squared distance, slot in leaf
        d2 = _leaf_d2(xb[:, None, :], part.codes[leaf])[:, 0, :]
        return jnp.min(d2, axis=1), jnp.argmin(d2, axis=1).astype(jnp.int32)

    def one_block(xb):  # (B, D)
        # home leaf: nearest box centre (any leaf gives a valid bound; a matmul finds this one)
        score = jnp.sum(centre * centre, axis=1)[None, :] - 2.0 * jnp.dot(
            xb, centre.T, precision="highest")
        home = jnp.argmin(score, axis=1).astype(jnp.int32)  # (B,)
        best, _ = nearest_in(xb, home)
        # box distances in the rounding of _leaf_d2: rounding is monotone, so a sample's
        # float32 distance is never below its box's, and a leaf with a sample nearer than
        # ``best`` passes the strict test; the slack covers the two compiling to different
        # fused multiply-adds
        xt = xb.T  # (D, B)
        gap2 = None
        for d in range(dim):
            g = jnp.maximum(jnp.maximum(part.lo[:, d, None] - xt[d][None, :],
                                        xt[d][None, :] - part.hi[:, d, None]), 0.0)
            gap2 = g * g if gap2 is None else gap2 + g * g
        cand = (gap2 < best[None, :] * (1.0 + 1e-5)) & (leaf_ids[:, None] != home[None, :])
        # candidate bits packed 32 to a word (leaf, block / 32): the (N, B) mask never exists
        words = jnp.sum(cand.reshape(num_leaves, block // 32, 32).astype(jnp.uint32)
                        << jnp.arange(32, dtype=jnp.uint32), axis=2, dtype=jnp.uint32)
        per_word = jax.lax.population_count(words).astype(jnp.int32)
        word_rank = jnp.cumsum(per_word, axis=1)  # candidates of the leaf up to each word
        count = word_rank[:, -1]
        items = (count + tile - 1) // tile
        item_end = jnp.cumsum(items)
        item_start = item_end - items
        num_items = item_end[-1]

        def body(carry):
            start, best, best_leaf = carry
            j = start + jnp.arange(chunk, dtype=jnp.int32)  # (P,) work items
            leaf = jnp.minimum(jnp.searchsorted(item_end, j, side="right",
                                                method="scan_unrolled"),
                               num_leaves - 1).astype(jnp.int32)
            k = (j - item_start[leaf])[:, None] * tile + lanes[None, :] + 1  # (P, T)
            live = (j < num_items)[:, None] & (k <= count[leaf][:, None])
            # the leaf's k-th candidate: its word by bisection on word_rank, then its bit by
            # bisection on the popcounts of the word's low bits
            row = jnp.broadcast_to(leaf[:, None], k.shape)
            lo = jnp.zeros_like(k)
            hi = jnp.full_like(k, block // 32 - 1)
            for _ in range(word_steps):
                mid = (lo + hi) // 2
                right = word_rank[row, mid] >= k
                hi = jnp.where(right, mid, hi)
                lo = jnp.where(right, lo, mid + 1)
            w = lo
            k_in = k - word_rank[row, w] + per_word[row, w]  # 1-based rank within the word
            word = words[row, w]
            lo = jnp.zeros_like(k)
            hi = jnp.full_like(k, 31)
            for _ in range(5):
                mid = (lo + hi) // 2
                low_bits = (jnp.uint32(2) << mid.astype(jnp.uint32)) - jnp.uint32(1)
                right = jax.lax.population_count(word & low_bits).astype(jnp.int32) >= k_in
                hi = jnp.where(right, mid, hi)
                lo = jnp.where(right, lo, mid + 1)
            q = jnp.where(live, w * 32 + lo, 0)
            d2 = jnp.min(_leaf_d2(xb[q], part.codes[leaf]), axis=-1)  # (P, T)
            slot = jnp.where(live, q, block)
            best = best.at[slot].min(d2, mode="drop")
            won = live & (d2 == best[q])
            best_leaf = best_leaf.at[jnp.where(won, q, block)].set(
                jnp.broadcast_to(leaf[:, None], q.shape), mode="drop")
            return start + chunk, best, best_leaf

        _, best, best_leaf = jax.lax.while_loop(
            lambda c: c[0] < num_items, body, (jnp.int32(0), best, home))
        _, slot = nearest_in(xb, best_leaf)
        return part.index[best_leaf, slot], num_items, jnp.sum(count)

    index, num_items, num_pairs = jax.lax.map(one_block, x.reshape(num_blocks, block, dim))
    index = jnp.zeros(num_queries, jnp.int32).at[order].set(index.reshape(-1)[:num_queries])
    return index, num_items, num_pairs


def _query_pruned(manifold: ReachabilityManifold, flat: jax.Array, block_bytes: int):
    """Pruned exact query of codes (Q, D): residual (Q,), index (Q,), and a dict of work
    counts (per block: ``items`` processed, candidate ``pairs``; ``distances`` evaluated in
    all, home and final leaves included)."""
    part = manifold.partition
    if part is None or part.num_samples != manifold.size:
        if isinstance(manifold.codes, jax.core.Tracer):
            what = "no leaf partition" if part is None else \
                f"a partition of {part.num_samples} samples, not of its {manifold.size}"
            raise ValueError(f"the manifold has {what}: call reachability.with_partition on it "
                             "outside jit, or pass method='brute'")
        part = with_partition(manifold).partition
    block, chunk, tile = _plan(flat.shape[0], part, block_bytes)
    index, num_items, num_pairs = _pruned_kernel(part, flat, block, chunk, tile)
    residual = jnp.linalg.norm(flat - manifold.codes[index], axis=-1)
    rounds = (num_items + chunk - 1) // chunk  # while-loop trips per block
    per_item = float(tile * part.leaf_size)
    distances = (jnp.sum(rounds.astype(jnp.float32)) * chunk * per_item
                 + 2.0 * rounds.shape[0] * block * part.leaf_size)  # float: > 2^31 at 10^6
    work = {"items": num_items, "pairs": num_pairs, "rounds": rounds, "distances": distances,
            "block": block, "chunk": chunk, "tile": tile, "leaf_size": part.leaf_size}
    return residual, index, work


def query_exact(manifold: ReachabilityManifold, codes, *,
                block_bytes: int = DEFAULT_BLOCK_BYTES, method: str = "auto",
                mode: str | None = None) -> tuple[jax.Array, jax.Array]:
    """R of Eq. (5): distance to the nearest manifold code, and that sample's index.

    Two exact methods ("auto", the default: "pruned" for codes of at most
    ``PRUNE_MAX_DIM`` = 8 dimensions, e.g. the Barrett hand's D = 6, else "brute": in more
    dimensions the boxes prune too little to pay for the bookkeeping,
    ``experiments/results/reach_pruning_cpu.md``):
      * "pruned": branch and bound over the leaves of the manifold's k-d partition
        (:class:`LeafPartition`, :func:`_pruned_kernel`): an upper bound from each query's
        home leaf, then only the leaves whose bounding boxes come nearer than that bound, in
        fixed-size work items inside a ``while_loop`` whose trip count is the work actually
        left.  The codes lie near a 4-D manifold in 6-D, so most leaves drop out: for the
        benchmark's grasp / field-box query mix the distances evaluated are about 1.2 % of
        brute force (experiments/results/reach_pruning_cpu.md).  Pruning weakens as D grows
        (K = 4, D = 12) but stays exact.
      * "brute": every query against every sample in tiles (:func:`_nearest_kernel`), with
        tile arithmetic ``mode`` "fused" or "dot" (default: dot on CPU, fused elsewhere).

    Args:
      manifold: the sampled manifold (with its partition, as built by
        :func:`load_or_build_manifold`; without one, or with one of other codes, the pruned
        method builds a partition on the host, which a traced manifold cannot).
      codes: (..., D) query codes (``manifold.encode`` of grasps).
      block_bytes: memory budget of the largest temporary array (queries x samples tile;
        pruned: candidates of a query block, distances of a chunk of work items).
      method: "auto", "pruned" or "brute".
      mode: brute-force tile arithmetic (method "brute" only).
    Returns:
      residual (...,) float32 and index (...,) int32 into the manifold's arrays; the same
      nearest neighbour as scipy's cKDTree up to float32 ties (both methods compare exact
      float32 distances of differences).
    Jittable (the checks on values only run on concrete input).
    """
    _check_manifold(manifold)
    _check_codes(codes, manifold.code_size)
    if method not in ("auto", "pruned", "brute"):
        raise ValueError(f"unknown exact-query method {method!r} (auto, pruned, brute)")
    if method == "auto":
        method = "brute" if mode is not None or manifold.code_size > PRUNE_MAX_DIM else "pruned"
    if mode is not None and method != "brute":
        raise ValueError(f"mode {mode!r} is a brute-force tiling: pass method='brute' with it")
    codes = jnp.asarray(codes, manifold.codes.dtype)
    lead = codes.shape[:-1]
    flat = codes.reshape(-1, codes.shape[-1])
    if flat.shape[0] == 0:
        return jnp.zeros(lead, codes.dtype), jnp.zeros(lead, jnp.int32)
    if method == "pruned":
        residual, index, _ = _query_pruned(manifold, flat, block_bytes)
        return residual.reshape(lead), index.reshape(lead)
    mode = mode or _default_mode()
    if mode not in ("fused", "dot"):
        raise ValueError(f"unknown exact-query mode {mode!r} (fused, dot)")
    qb, mb = _blocks(flat.shape[0], manifold.size, block_bytes)
    residual, index = _nearest_kernel(manifold.codes, flat, qb, mb, mode)
    return residual.reshape(lead), index.reshape(lead)


# --------------------------------------------------------------------------------------------
# Device side: fast approximate query (distance field)
# --------------------------------------------------------------------------------------------
LOOKUPS = ("simplex", "multilinear", "nearest")


def _kuhn_simplex(t: jax.Array, base: jax.Array, strides: np.ndarray) -> tuple[jax.Array, jax.Array]:
    """The D + 1 nodes (Q, D + 1) of the Kuhn simplex holding each query and its interpolation
    weights: the cell's axes ordered by decreasing fractional coordinate ``t`` (Q, D), vertex k
    adds the first k of them to the cell's ``base`` node, and the weights are the gaps between
    consecutive sorted t values."""
    dim = t.shape[-1]
    # rank[d] = position of axis d in the order (ties broken by axis index).
    ti, tj = t[:, :, None], t[:, None, :]
    earlier = np.arange(dim)[None, :] < np.arange(dim)[:, None]  # e < d
    before = (tj > ti) | ((tj == ti) & earlier[None])  # axis e ordered before d
    rank = jnp.sum(before, axis=2)  # (Q, D)
    onehot = rank[:, :, None] == np.arange(dim)[None, None, :]  # (Q, D, k)
    t_sorted = jnp.sum(jnp.where(onehot, t[:, :, None], 0.0), axis=1)  # (Q, D) desc
    step_off = jnp.sum(jnp.where(onehot, jnp.asarray(strides)[None, :, None], 0),
                       axis=1)  # (Q, D): stride of the k-th axis in the order
    vert = base[:, None] + jnp.concatenate(
        [jnp.zeros_like(step_off[:, :1]), jnp.cumsum(step_off, axis=1)], axis=1)
    upper = jnp.concatenate([jnp.ones_like(t_sorted[:, :1]), t_sorted], axis=1)
    lower = jnp.concatenate([t_sorted, jnp.zeros_like(t_sorted[:, :1])], axis=1)
    return vert, upper - lower


def _cell(field: DistanceField, codes: jax.Array):
    """Grid coordinates of codes (Q, D): base node index, fractions in the cell, node strides and
    the squared distance to the grid's box (0 inside)."""
    dim = codes.shape[-1]
    bins = field.bins
    strides = np.array([bins ** (dim - 1 - d) for d in range(dim)], np.int32)
    hi = field.lo + field.step * (bins - 1)
    inside = jnp.clip(codes, field.lo, hi)
    outside2 = jnp.sum((codes - inside) ** 2, axis=-1)
    u = (inside - field.lo) / field.step  # (Q, D) in [0, bins - 1]
    base = jnp.clip(jnp.floor(u), 0, bins - 2)
    return u, base, strides, outside2


@jax.jit
def _field_kernel(field: DistanceField, codes: jax.Array) -> jax.Array:
    """Distance-field residual (Q,) for codes (Q, D) (FieldSettings: the three lookups)."""
    bins = field.bins
    values = field.values.reshape(-1)
    u, base, strides, outside2 = _cell(field, codes)
    dim = codes.shape[-1]
    if field.lookup == "nearest":
        node = jnp.clip(jnp.round(u), 0, bins - 1).astype(jnp.int32) @ strides
        inner = values[node]
    else:
        t = u - base  # (Q, D) in [0, 1]
        base = base.astype(jnp.int32) @ strides
        if field.lookup == "multilinear":
            # weights and node offsets built one axis at a time: 2^D corners
            w = jnp.ones_like(t[:, :1])
            off = jnp.zeros((1,), jnp.int32)
            for d in range(dim):
                w = jnp.concatenate([w * (1.0 - t[:, d:d + 1]), w * t[:, d:d + 1]], axis=1)
                off = jnp.concatenate([off, off + int(strides[d])])
            inner = jnp.sum(w * values[base[:, None] + off[None, :]], axis=-1)
        else:
            vert, weight = _kuhn_simplex(t, base, strides)
            inner = jnp.sum(weight * values[vert], axis=-1)  # D + 1 nodes
    return jnp.sqrt(outside2 + inner**2)


def query_fast(manifold: ReachabilityManifold, codes) -> jax.Array:
    """Approximate R (...,) for the search's inner loop, from the distance field.

    Falls back to :func:`query_exact` when the manifold has no field (bins^D too large,
    e.g. K = 4).  Error bound: see :class:`FieldSettings`; measured errors against the exact R
    are in experiments/results/reach_bench_*.json (experiments/bench_reachability.py).
    Jittable (pass the manifold as an argument).
    """
    _check_manifold(manifold)
    _check_codes(codes, manifold.code_size)
    if manifold.field is None:
        return query_exact(manifold, codes)[0]
    codes = jnp.asarray(codes, jnp.float32)
    lead = codes.shape[:-1]
    return _field_kernel(manifold.field, codes.reshape(-1, codes.shape[-1])).reshape(lead)


def nearest_fast(manifold: ReachabilityManifold, codes) -> jax.Array:
    """A near manifold sample (...,) int32 for codes (..., D), from the distance field: of the
    samples nearest to the D + 1 nodes of the query's Kuhn simplex (``DistanceField.nearest``),
    the one nearest to the query.  The search reads its hand configuration (the aligned hand's
    clearance in θ); the final check and realisation use the exact nearest (:func:`query_grasps`).
    Falls back to the exact query where the manifold has no field.  Jittable.
    """
    _check_manifold(manifold)
    _check_codes(codes, manifold.code_size)
    field = manifold.field
    if field is None or field.nearest is None:
        return query_exact(manifold, codes)[1]
    codes = jnp.asarray(codes, jnp.float32)
    lead = codes.shape[:-1]
    flat = codes.reshape(-1, codes.shape[-1])
    u, base, strides, _ = _cell(field, flat)
    vert, _ = _kuhn_simplex(u - base, base.astype(jnp.int32) @ strides, strides)
    cand = field.nearest.reshape(-1)[vert]  # (Q, D + 1)
    d2 = jnp.sum((manifold.codes[cand] - flat[:, None]) ** 2, axis=-1)
    best = jnp.take_along_axis(cand, jnp.argmin(d2, axis=1)[:, None], axis=1)[:, 0]
    return best.reshape(lead)


def query_grasps(manifold: ReachabilityManifold, positions, normals, *,
                 block_bytes: int = DEFAULT_BLOCK_BYTES):
    """Exact R, the nearest sample's joints q (initial Joint_g) and its index for grasps.

    Args:
      positions, normals: (..., K, 3) contact positions and INWARD normals.
    Returns:
      residual (...,), joints (..., A), index (...,).
    """
    codes = manifold.encode(positions, normals)
    residual, index = query_exact(manifold, codes, block_bytes=block_bytes)
    return residual, manifold.joints[index], index
