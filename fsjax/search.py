"""Multilevel refinement with stochastic hill climbing (Sec. II-C, IV-C and Alg. 1 of the paper).

The search works on the packed fingertip hierarchy (:class:`fsjax.hierarchy.PackedHierarchy`):
a grasp hypothesis is a tuple of K node indices of one hierarchy level, one per finger, and
its objective is Eq. (1)'s

    θ(C_g) = Q(C_g) - α R(C_g) - β P(C_g),

with Q the L1 quality of Sec. IV-A on the nodes' positions and inward normals
(:mod:`fsjax.quality`) and R the reachability residual of Eq. (5) (:mod:`fsjax.reachability`).
The paper writes θ = Q + αR with α < 0 and reports α = 0.4 as the penalty's weight; here
``alpha`` is that positive weight.  P, which the paper's θ lacks, is how deep the object
reaches into the palm or proximal links of the hand placed on the contacts (the near
manifold sample, aligned as the final check aligns it: :func:`reach_terms`), capped, and the
cap for grasps that are not force closed (:func:`penetration_term`); β = 0 or
``prepare(obstacle_spheres=0)`` gives the paper's θ.

One chain runs Alg. 1:

* level l-1 (the top, ``top`` cells per finger): K nodes drawn uniformly (line 3);
* every lower level: *extension* (line 5) takes the best child combination of the previous
  level's solution, the argmax of θ over all products of the K nodes' children; where that
  product exceeds ``SearchSettings.max_children`` combinations, a uniform random subset of
  ``max_children`` combinations (drawn with replacement) is evaluated instead;
* then ``max_iter`` refinement steps (lines 7-12): a proposal moves ONE finger, chosen
  uniformly, to a node drawn uniformly from its unit's neighbourhood in G_Φ (its siblings and
  cousins, i.e. every other node of the level with the same grandparent), and is accepted with
  the probability of Eq. (6), ``(1 + exp((θ(C_g) - θ(C_g'))/ζ))^-1``.  Moving one finger at a
  time makes the proposal graph the product graph of the K hierarchy levels (a proposal is a
  grasp at Hamming distance one), which keeps steps local so θ changes by bounded amounts, the
  regime in which Eq. (6) trades off exploration and ascent as the paper describes; moving all
  K fingers at once would be closer to a random restart.

The kernel is written for one chain in the house style (``init`` / ``step`` / ``extend``),
vmapped over chains once in :func:`run_chains`; the levels are a ``lax.scan`` with the level
a traced index, and the iterations of a level are a ``lax.scan``.  The top levels are small (20 cells per
finger: 20^3 grasps), so :func:`prepare` tabulates θ's Q and R for every K-tuple of those with
few enough (``memo_tuples``; :class:`MemoLevel`) and a chain there reads them: the same exact
θ for a lookup.  Randomness is drawn only through
:func:`_draw_init`, :func:`_draw_step` and :func:`_draw_extend`, so the sequential numpy
reference in the tests can be fed the very same numbers.

:func:`synthesize` adds the final check of Sec. V-A (exact Q > 0, exact residual under a
threshold, and optionally the aligned hand being collision free) with batched restarts.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from typing import Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from fsjax import quality as _quality
from fsjax._gate import gated
from fsjax._batch import chunked_calls, pad_rows, padded_size, put_rows, rows_multiple, to_host
from fsjax._cache import array_digest, atomic_savez, cache_dir, cache_key, code_digest, persistent_jit
from fsjax import reachability as _reach
from fsjax.grasps import CLEAN, FORCE_CLOSED, GraspBatch, Reason
from fsjax.hand import MIN_CONDITION, aligned_clearance

# The friction coefficient of a problem unless the caller says otherwise.  The paper only says μ
# is known; the authors' planner uses 1.0.  0.5 is rubber on a dry, smooth household surface at
# its low end, so a grasp held at 0.5 is held at any larger μ as well.
DEFAULT_MU = 0.5


# ----------------------------------------------------------------------------------------
# Settings (static), parameters (dynamic, sweepable) and the problem data (arrays).
# ----------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class SearchSettings:
    """Static settings of the search kernel (changing one recompiles)."""

    max_iter: int = 100  # maxIter of Alg. 1, refinement steps per level
    max_children: int = 64  # bound on child combinations evaluated in an extension
    num_edges: int = 8  # friction-cone edges E of Q_mu
    trace: bool = False  # record θ, Q, R per iteration in Info (Fig. 13)
    levels: Optional[int] = None  # use levels 0..levels-1 only (start lower); None: all
    # Q inside the search: the batched kernel of fsjax.quality (for K = 3 its facet
    # enumeration, exact where force closed, and its min-norm part, exact where not).
    # Dropping the min-norm part (QualitySettings(min_norm_steps=0)) is cheaper but leaves
    # grasps that are not force closed with the distance of the farthest separating facet
    # plane, a bound of -dist(0, W) rather than the value: the default keeps θ exact.  The
    # final check uses the exact reference (qhull) where the kernel's Q does not settle it.
    quality: _quality.QualitySettings = _quality.QualitySettings()
    extend_chunk: int = 8  # child combinations evaluated at once (memory: chunk x chains)
    # Read θ's Q and R from the problem's memo tables on the levels that have them (the top
    # levels, whose every K-tuple prepare() evaluated once: SearchData.memo).  Used only when
    # the memo was built with this setting's cone and QualitySettings (layout fields aside:
    # quality.value_settings); exact either way.
    memo: bool = True
    chain_block: Optional[int] = None  # chains run at once by run_chains (memory); None: all


# prepare()'s default bound on a tabulated level's K-tuples (memo_tuples=None), by backend: on
# the bunny at r1 the top level (20^3) on a CPU, where tabulating the next (86^3) takes ~15 s,
# and both on an accelerator.
MEMO_TUPLES_CPU = 2 ** 16
MEMO_TUPLES_ACCELERATOR = 2 ** 20


def default_memo_tuples() -> int:
    return MEMO_TUPLES_CPU if jax.default_backend() == "cpu" else MEMO_TUPLES_ACCELERATOR


PAPER_ALPHA = 0.4  # α of Sec. V-A, in the authors' code units (each code axis scaled to [0, 1])
DEFAULT_ALPHA = 5.0  # α per metre of our code (Params.default explains the choice)
DEFAULT_BETA = 5.0  # β per metre of penetration of the aligned hand (Params.default)
OBSTACLE_SPHERES = 96  # spheres of the object model the penetration term reads (prepare)
# P of contacts the hand cannot be aligned on (collinear or coincident), θ's cap on P and its P
# of grasps that are not force closed: deeper than the penetrations aligned hands show (p90
# about 21 mm, experiments/results/aligned_collisions.md)
UNPLACED_PENETRATION = 0.05


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Params:
    """Swept hyperparameters, a dynamic pytree: a sweep is a ``vmap``, not a recompile."""

    zeta: jax.Array  # ζ of Eq. (6), the acceptance temperature
    alpha: jax.Array  # α, the weight of the reachability penalty in θ = Q - αR - βP (R in metres)
    residual_threshold: jax.Array  # final check (b): largest accepted exact residual
    beta: jax.Array  # β, the weight of the aligned hand's penetration P (metres); 0: the paper's θ

    @staticmethod
    def default(zeta: float = 3e-3, alpha: float = DEFAULT_ALPHA,
                residual_threshold: float = 0.03, beta: float = DEFAULT_BETA) -> "Params":
        """The defaults: ζ from the sweep (experiments/search_experiments.py), α = 5.

        The paper's α = 0.4 weights R measured in the authors' code, whose every axis the
        planner scales to [0, 1] by the range of the manifold's codes (kth-ros-pkg/
        hfts_grasp_planner, ``ReachabilityKDTree``).  Our code keeps metres; the precision-grasp
        manifold's axes span 0.1 to 0.24 m, so the paper's trade-off is α of about 2 to 4 per
        metre here.  Measured on the bunny at r1 (experiments/results/grasps_that_hold.md), α = 5
        makes 4x as many hypotheses reachable as α = 2 at a small cost in Q, and larger values
        gain little more while the chains collapse onto fewer grasps.  The residual threshold,
        which the paper does not give, is 30 mm of code distance.

        β weights θ's P (:func:`penetration_term`), which the paper's θ lacks: without it a
        third to a half of the plane's and the waschmittel's hypotheses end with the palm or a
        proximal link 4-10 mm inside the object and restart
        (experiments/results/aligned_collisions.md).  β = 5 makes 5 mm of penetration cost
        0.025, the Q of a typical force-closed grasp on the plane.  With P capped where force
        closed and the cap elsewhere, β = 5 passes 80-96 % of first-round hypotheses through
        rules (a)-(c) on the plane r1, the waschmittel r2 and the bunny r2 against 53-86 % for
        β = 0; β = 10 gains on the waschmittel and loses on the plane
        (experiments/results/fc_term/).
        """
        f = jnp.float32
        return Params(zeta=f(zeta), alpha=f(alpha), residual_threshold=f(residual_threshold), beta=f(beta))


class MemoLevel(NamedTuple):
    """Q, R and P of every ordered K-tuple of one level's nodes, indexed [u_0, ..., u_{K-1}]."""

    quality: jax.Array  # (s,)*K exact Q (the search's kernel, min-norm part included)
    residual: jax.Array  # (s,)*K fast R
    penetration: jax.Array  # (s,)*K θ's P (penetration_term; 0 without an obstacle)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Obstacle:
    """The object as the hand placed on a hypothesis meets it (the collision check of Sec. V-A):
    the sphere union of :func:`fsjax.scene.object_model`, object frame, and the hand."""

    centres: jax.Array  # (S, 3)
    radii: jax.Array  # (S,)
    hand: object = dataclasses.field(metadata=dict(static=True))  # fsjax.hand.Hand (hashes by id)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class SearchData:
    """Everything a chain reads, as device arrays (levels 0..L-1; L search levels)."""

    positions: jax.Array  # (L, Z, 3) node positions
    normals: jax.Array  # (L, Z, 3) node INWARD unit normals
    size: jax.Array  # (L,) int32, nodes per level z_i
    child_start: jax.Array  # (L, Z) int32
    child_count: jax.Array  # (L, Z) int32
    nbr_start: jax.Array  # (L, Z) int32
    nbr_count: jax.Array  # (L, Z) int32
    center: jax.Array  # (3,) object centre of mass (cloud centroid)
    mu: jax.Array  # () friction coefficient
    torque_scale: jax.Array  # () ρ of the wrench, largest point distance from the centre
    reach: object  # ReachabilityManifold: its distance field serves the fast residual
    tables: _quality.ContactTables  # (L, Z, ...) each node's quality tables, built once
    # MemoLevel of levels L-1, L-2, ... (top first): the top levels whose s^K tuples are few
    # enough (prepare's memo_tuples) have θ's parts tabulated once, so a chain there pays a
    # lookup instead of Q.  memo_key: (num_edges, quality.value_settings) they were computed with.
    memo: tuple = ()
    memo_key: Optional[tuple] = dataclasses.field(default=None, metadata=dict(static=True))
    obstacle: Optional[Obstacle] = None  # None: θ without the penetration term

    @property
    def num_levels(self) -> int:
        return int(self.positions.shape[0])


class State(NamedTuple):
    """One chain's current solution at its current level."""

    units: jax.Array  # (K,) int32 node indices of the current level
    theta: jax.Array  # () θ of the solution
    quality: jax.Array  # () Q of the solution
    residual: jax.Array  # () fast R of the solution
    penetration: jax.Array  # () θ's P of the solution (penetration_term)


class Info(NamedTuple):
    """Per-iteration diagnostics, stacked by ``lax.scan`` (the curves of Fig. 13)."""

    theta: jax.Array  # θ after the step
    quality: jax.Array  # Q after the step
    residual: jax.Array  # R after the step
    penetration: jax.Array  # θ's P after the step (penetration_term)
    accepted: jax.Array  # bool, the proposal was accepted


# ----------------------------------------------------------------------------------------
# The objective θ = Q - αR - βP.
# ----------------------------------------------------------------------------------------


def reach_terms(data: SearchData, positions: jax.Array, normals: jax.Array):
    """R and P of one grasp (``positions``, inward ``normals`` (K, 3)): the fast residual and
    the penetration of the hand placed on the contacts.

    P: the manifold sample :func:`fsjax.reachability.nearest_fast` finds for the grasp's code,
    aligned by Kabsch onto the contacts as the final check aligns the exact nearest one; how
    deep the object reaches into its palm or proximal links (:func:`fsjax.hand.aligned_clearance`),
    0 where they keep clear, ``UNPLACED_PENETRATION`` where the sample's fingertips or the
    contacts are (nearly) collinear or coincident (no placement), and 0 without ``data.obstacle``.
    """
    r, sample = _residual_and_sample(data, positions, normals)
    return r, _penetration(data, positions, sample, True)


def _residual_and_sample(data: SearchData, positions, normals):
    """The fast R of one grasp and the manifold sample P aligns (None without an obstacle)."""
    codes = data.reach.encode(positions, normals)
    if data.obstacle is None:
        return _reach.query_fast(data.reach, codes), None
    if data.reach.field is None:  # no fast path: one exact query gives both
        return _reach.query_exact(data.reach, codes)
    return _reach.query_fast(data.reach, codes), _reach.nearest_fast(data.reach, codes)


def _penetration(data: SearchData, positions, sample, need):
    """P of one grasp where ``need``, 0 elsewhere; under vmap computed only where needed."""
    if data.obstacle is None:
        return jnp.zeros((), positions.dtype)
    ob = data.obstacle
    xs = (data.reach.positions[sample], positions, data.reach.joints[sample])
    return _penetration_gate(ob.hand)((ob.centres, ob.radii), xs, need)


@functools.lru_cache(maxsize=None)
def _penetration_gate(hand):
    def one(obstacle, xs):
        tips, positions, joints = xs
        phi, _, cond = aligned_clearance(hand, tips, positions, joints, *obstacle)
        # (nearly) collinear fingertips or contacts: the rotation of the placement is undefined
        sv = jnp.linalg.svd(positions - positions.mean(axis=0), compute_uv=False)
        placed = (cond > MIN_CONDITION) & (sv[1] > MIN_CONDITION * sv[0])
        return jnp.where(placed, jnp.maximum(-phi, 0.0), UNPLACED_PENETRATION)

    return gated(one, 0.0)


def objective(data: SearchData, params: Params, positions: jax.Array, normals: jax.Array, num_edges: int,
              quality: _quality.QualitySettings = SearchSettings.quality):
    """θ, Q, R and P for one grasp: ``positions`` and inward ``normals`` (K, 3)."""
    q = _quality.l1_quality_unchecked(
        positions, normals, center=data.center, mu=data.mu, radius=data.torque_scale, num_edges=num_edges,
        settings=quality)
    r, p = reach_terms(data, positions, normals)
    p = penetration_term(data, q, p)
    return q - params.alpha * r - params.beta * p, q, r, p


def penetration_term(data: SearchData, quality, penetration):
    """The P of θ: the aligned hand's penetration, at most ``UNPLACED_PENETRATION``, where the
    grasp is force closed (Q above ``quality.FORCE_CLOSURE_MARGIN``), and that cap where it is
    not; 0 without an obstacle.

    So a force-closed grasp never pays more for its penetration than one that is not force
    closed: the term steers chains to grasps the hand can be placed on without pulling them
    out of force closure, and P is needed only where Q may be positive.
    """
    if data.obstacle is None:
        return jnp.zeros_like(quality)
    capped = jnp.minimum(penetration, UNPLACED_PENETRATION)
    return jnp.where(quality > _quality.FORCE_CLOSURE_MARGIN, capped, UNPLACED_PENETRATION)


def objective_units(data: SearchData, params: Params, level: int, units: jax.Array,
                    settings: SearchSettings = SearchSettings()):
    """θ, Q, R and P of the grasp on the nodes ``units (K,)`` of ``level``: what a chain evaluates.

    Equals :func:`objective` on the nodes' positions and normals up to float32 rounding; Q
    comes from the nodes' precomputed :class:`fsjax.quality.ContactTables` (their cone
    wrenches and the per-contact part of the K = 3 enumeration), built once in
    :func:`prepare`, so a proposal pays only for the part that couples its contacts.
    """
    return _finish_stage(data, params, *_bound_stage(data, params, level, units, settings), True, settings)


def _bound_stage(data, params, level: int, units, settings: SearchSettings, gate=None):
    """θ's upper bound for ``units`` and what finishing it needs: (θ bound, QualityBound, parts).

    θ's bound uses Q's (:func:`fsjax.quality.quality_bound_from_tables`), so θ <= it
    exactly: Q = min(bound, min-norm value), and θ = Q - αR - βP is monotone in Q in floating
    point too; ``parts`` is (R, P).  ``gate(θ's bound with P = 0)`` says where P is needed:
    elsewhere it is left 0 (so θ's bound is that one, which the caller's test failed
    already); None: everywhere.  For a cone other than the tables' (direct
    :func:`objective`) or a tabulated level, θ is exact already, the QualityBound is None
    and ``parts`` is (Q, R, P).
    """
    memo = _memo_level(data, level, settings)
    if memo is not None:  # a tabulated level: θ exact from the lookup
        u = tuple(units)
        q, r, p = memo.quality[u], memo.residual[u], memo.penetration[u]
        return q - params.alpha * r - params.beta * p, None, (q, r, p)
    pos = data.positions[level, units]
    nrm = data.normals[level, units]
    if settings.num_edges != data.tables.wrenches.shape[-2]:  # tables for another cone: direct
        theta, q, r, p = objective(data, params, pos, nrm, settings.num_edges, settings.quality)
        return theta, None, (q, r, p)
    tables = jax.tree_util.tree_map(lambda a: a[level, units], data.tables)
    b = _quality.quality_bound_from_tables(tables, settings.num_edges, settings.quality)
    r, sample = _residual_and_sample(data, pos, nrm)
    if data.obstacle is None:
        return b.bound - params.alpha * r, b, (r, jnp.zeros_like(r))
    def term(p):  # θ's P at Q's bound, at most θ's P at Q; a negative β (never a default)
        # takes the cap, so that the bound still holds
        return jnp.where(params.beta >= 0, penetration_term(data, b.bound, p), UNPLACED_PENETRATION)

    possible = b.bound > _quality.FORCE_CLOSURE_MARGIN  # elsewhere θ's P is the cap: no P needed
    need = possible & (True if gate is None else gate(b.bound - params.alpha * r - params.beta * term(0.0)))
    p = _penetration(data, pos, sample, need)
    return b.bound - params.alpha * r - params.beta * term(p), b, (r, p)


def _memo_level(data: SearchData, level, settings: SearchSettings) -> Optional[MemoLevel]:
    """The MemoLevel of a static ``level`` if it has one usable with ``settings``, else None."""
    if not settings.memo or not isinstance(level, int) or data.memo_key != _memo_key(settings):
        return None
    j = data.num_levels - 1 - level
    return data.memo[j] if 0 <= j < len(data.memo) else None


def _memo_key(settings: SearchSettings) -> tuple:
    """What memo tables must have been built with to serve ``settings``: the cone and Q's
    value-relevant settings (a loop layout or chunk size changes rounding only)."""
    return settings.num_edges, _quality.value_settings(settings.quality)


def _memo_levels(data: SearchData, settings: SearchSettings, top: int) -> int:
    """How many levels from ``top`` down a chain reads from the memo."""
    m = 0
    while top - m >= 0 and _memo_level(data, top - m, settings) is not None:
        m += 1
    return m


def _finish_stage(data, params, theta_bound, b, parts, need, settings: SearchSettings):
    """θ, Q, R, P: exact where ``need`` (or where the grasp is decided), θ's bound elsewhere."""
    if b is None:
        return (theta_bound,) + tuple(parts)
    r, p = parts
    q = _quality.quality_finish(b, need, settings.num_edges, settings.quality)
    p = penetration_term(data, q, p)
    return q - params.alpha * r - params.beta * p, q, r, p


# ----------------------------------------------------------------------------------------
# Random draws: the only places randomness enters a chain.
# ----------------------------------------------------------------------------------------


def _draw_init(key, num_fingers: int):
    return jax.random.uniform(key, (num_fingers,))


def _draw_step(key):
    return jax.random.uniform(key, (3,))  # finger, neighbour, acceptance


def _draw_extend(key, max_children: int, num_fingers: int):
    return jax.random.uniform(key, (max_children, num_fingers))


def _uniform_index(u, n):
    """floor(u * n) clipped to [0, n-1]; the float arithmetic the numpy reference repeats."""
    return jnp.minimum(jnp.floor(u * n.astype(jnp.float32)).astype(jnp.int32), n - 1)


def _level_keys(key, num_levels: int, max_iter: int):
    """Keys of a chain: one for init, and per level one for extension and one per step."""
    k_init, k_levels = jax.random.split(key)
    per_level = []
    for level in range(num_levels):
        k_ext, k_steps = jax.random.split(jax.random.fold_in(k_levels, level))
        per_level.append((k_ext, jax.random.split(k_steps, max_iter)))
    return k_init, per_level


# ----------------------------------------------------------------------------------------
# The kernel, for one chain.
# ----------------------------------------------------------------------------------------


def init(key, data: SearchData, params: Params, *, level: int, num_fingers: int,
         settings: SearchSettings) -> State:
    """Alg. 1 line 3: K nodes uniformly at random from level ``level``."""
    u = _draw_init(key, num_fingers)
    units = _uniform_index(u, jnp.broadcast_to(data.size[level], (num_fingers,)))
    return State(units, *objective_units(data, params, level, units, settings))


def extend(key, state: State, data: SearchData, params: Params, *, level: int,
           settings: SearchSettings) -> State:
    """Alg. 1 line 5: the best child combination, one level down from ``level + 1``.

    The (at most ``max_children``) combinations are scored ``extend_chunk`` at a time in a
    scan that keeps the first best, which bounds the memory to chunk x chains evaluations.
    """
    num_fingers = state.units.shape[0]
    max_children = settings.max_children
    start = data.child_start[level + 1, state.units]  # (K,)
    count = data.child_count[level + 1, state.units]  # (K,)
    # Saturating product of the counts, so it cannot overflow for large cells.
    cap = max_children + 1
    total = jnp.int32(1)
    strides = []
    for k in range(num_fingers):
        strides.append(total)
        total = jnp.minimum(total * count[k], cap)
    strides = jnp.stack(strides)  # (K,)
    combo = jnp.arange(max_children, dtype=jnp.int32)[:, None]  # (B, 1)
    enumerated = (combo // strides[None, :]) % count[None, :]  # (B, K)
    sampled = _uniform_index(_draw_extend(key, max_children, num_fingers), count[None, :])
    exhaustive = total <= max_children
    digits = jnp.where(exhaustive, enumerated, sampled)
    valid = jnp.where(exhaustive, combo[:, 0] < total, True)
    children = start[None, :] + digits  # (B, K) nodes of `level`
    chunk = max(1, min(settings.extend_chunk, max_children))
    pad = -max_children % chunk
    if pad:
        children = jnp.concatenate([children, jnp.broadcast_to(children[:1], (pad, num_fingers))])
        valid = jnp.concatenate([valid, jnp.zeros(pad, bool)])
    blocks = (children.reshape(-1, chunk, num_fingers), valid.reshape(-1, chunk))

    def body(best, block):
        units, ok = block
        # A child whose θ bound is below the best exact θ so far cannot be the argmax: its P
        # (then, with the decided children's exact θ, its min-norm part) is skipped.
        bound, b, parts = jax.vmap(lambda u, o: _bound_stage(
            data, params, level, u, settings, gate=lambda t: o & (t >= best.theta)))(units, ok)
        decided = ok if b is None else ok & ~b.undecided
        best_exact = jnp.maximum(best.theta, jnp.max(jnp.where(decided, bound, -jnp.inf)))
        need = ok & (bound >= best_exact)
        theta, q, r, p = jax.vmap(lambda t, b_, r_, n: _finish_stage(data, params, t, b_, r_, n, settings))(
            bound, b, parts, need)
        theta = jnp.where(ok, theta, -jnp.inf)
        i = jnp.argmax(theta)
        better = theta[i] > best.theta  # strict: the first best combination wins, as argmax
        cand = State(units[i], theta[i], q[i], r[i], p[i])
        return jax.tree_util.tree_map(lambda a, b: jnp.where(better, a, b), cand, best), None

    first = State(children[0], jnp.float32(-jnp.inf), jnp.float32(0), jnp.float32(0), jnp.float32(0))
    return jax.lax.scan(body, first, blocks)[0]


def step(key, state: State, data: SearchData, params: Params, *, level: int, settings: SearchSettings):
    """Alg. 1 lines 8-11: propose a neighbour, accept it with the probability of Eq. (6)."""
    num_fingers = state.units.shape[0]
    u = _draw_step(key)
    finger = _uniform_index(u[0], jnp.int32(num_fingers))
    node = state.units[finger]
    start = data.nbr_start[level, node]
    count = data.nbr_count[level, node]
    # Uniform over the neighbourhood without the node itself.
    offset = _uniform_index(u[1], jnp.maximum(count - 1, 1))
    candidate = start + offset
    candidate = jnp.where(candidate >= node, candidate + 1, candidate)
    candidate = jnp.where(count > 1, candidate, node)
    units = state.units.at[finger].set(candidate)
    # Eq. (6): (1 + exp((θ - θ')/ζ))^-1 = sigmoid((θ' - θ)/ζ), the overflow-free form.  A
    # proposal whose θ bound fails the test fails it with its exact θ <= bound too: only
    # the others need Q's min-norm part, and first P: the bound without P decides where.
    def passes(bound):
        return jax.nn.sigmoid((bound - state.theta) / params.zeta) >= u[2]

    bound, b, parts = _bound_stage(data, params, level, units, settings, gate=passes)
    need = passes(bound)
    proposal = State(units, *_finish_stage(data, params, bound, b, parts, need, settings))
    prob = jax.nn.sigmoid((proposal.theta - state.theta) / params.zeta)
    accept = prob >= u[2]
    new = jax.tree_util.tree_map(lambda a, b_: jnp.where(accept, a, b_), proposal, state)
    return new, Info(new.theta, new.quality, new.residual, new.penetration, accept)


def run_chain(key, data: SearchData, params: Params, settings: SearchSettings, num_fingers: int):
    """Alg. 1 for one chain: the level-0 solution and, with ``settings.trace``, its Info trace."""
    num_levels = data.num_levels if settings.levels is None else settings.levels
    top = num_levels - 1
    k_init, per_level = _level_keys(key, num_levels, settings.max_iter)
    state = init(k_init, data, params, level=top, num_fingers=num_fingers, settings=settings)

    def refine(state, level, k_steps):
        def body(s, k):
            s, info = step(k, s, data, params, level=level, settings=settings)
            return s, (info if settings.trace else None)

        return jax.lax.scan(body, state, k_steps)

    traces = []
    # The tabulated top levels (memo): a Python loop at trace time with the level static.
    static = _memo_levels(data, settings, top)
    for level in range(top, top - static, -1):
        k_ext, k_steps = per_level[level]
        if level != top:
            state = extend(k_ext, state, data, params, level=level, settings=settings)
        state, info = refine(state, level, k_steps)
        traces.append(info)
    # The other levels: one scan, the level a traced (unbatched) index, so the lax.cond stays
    # a conditional under vmap and the top level skips the extension (taking the top level out
    # of the scan compiles a second copy of the step: experiments/results/design_notes.md).
    order = list(range(top - static, -1, -1))
    if order:
        xs = (jnp.asarray(order, jnp.int32), jnp.stack([per_level[lv][0] for lv in order]),
              jnp.stack([per_level[lv][1] for lv in order]))

        def level_body(state, x):
            level, k_ext, k_steps = x
            if static:
                state = extend(k_ext, state, data, params, level=level, settings=settings)
            else:
                state = jax.lax.cond(
                    level == top, lambda s: s,
                    lambda s: extend(k_ext, s, data, params, level=jnp.minimum(level, top - 1), settings=settings),
                    state)
            return refine(state, level, k_steps)

        state, info = jax.lax.scan(level_body, state, xs)
        if settings.trace:
            traces.append(jax.tree_util.tree_map(lambda a: a.reshape((-1,) + a.shape[2:]), info))
    info = jax.tree_util.tree_map(lambda *xs: jnp.concatenate(xs), *traces) if settings.trace else None
    return state, info


@persistent_jit(name="search.run_chains", static_argnames=("settings", "num_fingers"))
def _run_chains(keys, data: SearchData, params: Params, settings: SearchSettings, num_fingers: int):
    """:func:`run_chains` with ``params`` given per chain (leading axis C)."""
    one = lambda k, p: run_chain(k, data, p, settings, num_fingers)  # noqa: E731
    if settings.chain_block is None or settings.chain_block >= keys.shape[0]:
        return jax.vmap(one)(keys, params)
    return jax.lax.map(lambda kp: one(*kp), (keys, params), batch_size=settings.chain_block)


def _per_chain(params: Params, num_chains: int) -> Params:
    """``params`` with one value per chain (leading axis C): shared scalars are repeated,
    values already per chain kept; on several devices split like the chains' keys."""
    if any(isinstance(a, jax.core.Tracer) for a in jax.tree.leaves(params)):  # under a trace: no device puts
        return jax.tree.map(lambda a: jnp.broadcast_to(a, (num_chains,)), params)

    def one(name, a):
        a = np.asarray(jnp.asarray(a))  # JAX's dtype for it (float32 unless x64)
        if a.shape not in ((), (num_chains,)):
            raise ValueError(f"Params.{name} has shape {a.shape}: expected a scalar or one value per chain "
                             f"({num_chains},)")
        return put_rows(np.broadcast_to(a, (num_chains,)))

    return Params(**{f.name: one(f.name, getattr(params, f.name)) for f in dataclasses.fields(Params)})


def run_chains(keys, data: SearchData, params: Params, settings: SearchSettings, num_fingers: int):
    """Alg. 1 for C chains at once: ``keys (C, 2)``; returns State and Info with a chain axis.

    ``params``: shared by every chain (scalars) or one value per chain (leading axis C); both
    run the one compiled program of C chains, which :func:`sweep` runs too.  With
    ``settings.chain_block`` the chains run in blocks of that many (``lax.map``), which
    bounds device memory for very large C.
    """
    return _run_chains(keys, data, _per_chain(params, keys.shape[0]), settings, num_fingers)


def _lower_run_chains(keys, data, params, settings, num_fingers):
    return _run_chains.lower(keys, data, _per_chain(params, keys.shape[0]), settings, num_fingers)


run_chains.lower = _lower_run_chains  # as jax.jit's, for compile-time measurements
run_chains.traced = _run_chains.traced  # the programs the persistent jit traced (not loaded)
run_chains.programs = _run_chains.programs  # ... and those it exported or loaded


def evaluations_per_chain(settings: SearchSettings, num_levels: int) -> int:
    """θ evaluations one chain of :func:`run_chain` spends (the baselines get the same budget)."""
    return 1 + num_levels * settings.max_iter + (num_levels - 1) * settings.max_children


def sweep(keys, data: SearchData, params: Params, settings: SearchSettings, num_fingers: int):
    """:func:`run_chains` for each of a batch of ``Params`` (leading axis P) on the same C
    ``keys``: State and Info with axes (P, C).  The P x C chains are one call of the program
    of that many chains, one compile for every grid of that size (and for a plain run of as
    many chains)."""
    leaves = jax.tree.leaves(params)
    num_points = int(np.shape(leaves[0])[0]) if leaves and np.ndim(leaves[0]) else 0
    if num_points < 1 or any(np.shape(a) != (num_points,) for a in leaves):
        raise ValueError(f"sweep needs Params with one leading axis of P >= 1 values, got shapes "
                         f"{[np.shape(a) for a in leaves]}")
    num_chains = keys.shape[0]
    every = jax.tree.map(lambda a: jnp.repeat(jnp.asarray(a), num_chains), params)  # point-major
    state, info = run_chains(jnp.tile(keys, (num_points, 1)), data, every, settings, num_fingers)
    return jax.tree.map(lambda a: a.reshape((num_points, num_chains) + a.shape[1:]), (state, info))


# ----------------------------------------------------------------------------------------
# Baselines on the same code paths and θ budget.
# ----------------------------------------------------------------------------------------


@functools.partial(jax.jit, static_argnames=("num_iter", "num_fingers", "settings"))
def run_flat(keys, data: SearchData, params: Params, num_iter: int, num_fingers: int,
             settings: SearchSettings = SearchSettings()):
    """Baseline: stochastic hill climbing on level 0 alone (no hierarchy), ``num_iter`` steps."""

    def chain(key):
        k_init, k_steps = jax.random.split(key)
        state = init(k_init, data, params, level=0, num_fingers=num_fingers, settings=settings)

        def body(s, k):
            return step(k, s, data, params, level=0, settings=settings)[0], None

        return jax.lax.scan(body, state, jax.random.split(k_steps, num_iter))[0]

    return jax.vmap(chain)(keys)


@functools.partial(jax.jit, static_argnames=("num_fingers", "settings"))
def run_random(keys, data: SearchData, params: Params, num_fingers: int,
               settings: SearchSettings = SearchSettings()):
    """Baseline: one uniformly random contact tuple of level 0 per key (sampling planners)."""
    return jax.vmap(lambda k: init(k, data, params, level=0, num_fingers=num_fingers, settings=settings))(keys)


# ----------------------------------------------------------------------------------------
# The host-side driver: prepare a problem once, synthesise batches of grasps from it.
# ----------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Problem:
    """A prepared synthesis problem: the host-side stages and the device data of the search."""

    cloud: object  # fsjax.pointcloud.PointCloud, the object as given
    space: object  # fsjax.fingertip.FingertipSpace
    hierarchy: object  # fsjax.hierarchy.FingertipHierarchy
    hand: object  # fsjax.hand.Hand
    manifold: object  # fsjax.reachability.ReachabilityManifold
    data: SearchData  # device arrays the kernel reads
    radius: float  # fingertip unit radius r of Eq. (2)
    mu: float  # friction coefficient
    num_edges: int  # friction-cone edges E
    obj: object  # fsjax.scene.ObjectModel: the collision model realisation and the dynamic test read
    object_settings: object  # fsjax.scene.ObjectSettings it was built with

    @property
    def num_fingers(self) -> int:
        return int(self.hand.num_fingers)

    @property
    def level_sizes(self) -> tuple:
        return tuple(self.hierarchy.level_sizes)


def prepare(cloud, hand=None, *, radius="r1", levels: int = 4, top: int = 20, eta: float = 1.0,
            mu: float = DEFAULT_MU, num_edges: int = 8, fingertip_settings=None, manifold_settings=None,
            memo_tuples: Optional[int] = None, pad_units: Optional[int] = None, object_settings=None,
            obstacle_spheres: Optional[int] = OBSTACLE_SPHERES, progress: bool = False) -> Problem:
    """Build a synthesis problem: fingertip space, hierarchy and reachability manifold.

    Args:
      cloud: a :class:`fsjax.PointCloud`, or an object name / path for :func:`fsjax.load_object`.
      hand: a :class:`fsjax.hand.Hand`; default the Barrett hand.
      radius: fingertip unit radius in metres, or "r1" / "r2" (Sec. V-B).
      levels, top, eta: l, m_{l-1} and η of the hierarchy (Sec. III-B; paper: 4, 20, 1).
      mu: the (known) friction coefficient of the Coulomb model (``DEFAULT_MU``): the problem
        owns it and every later stage (manifold, quality, realisation, the dynamic test's
        scene, the saved batch) reads it from here.
      num_edges: friction-cone edges of Q_mu.
      memo_tuples: tabulate θ's Q and R once for every K-tuple of each top level with at most
        this many (SearchData.memo; 0: none).  Exact, and a chain on those levels then pays a
        lookup per evaluation.  None: :func:`default_memo_tuples` (2^16 on a CPU: the top
        level, 20^3 tuples for the Barrett hand; 2^20 on an accelerator: also the next).
      pad_units: pad the packed hierarchy to at least this many nodes per level, so that
        problems of different sizes share one compiled search kernel (their memo tables must
        have the same shapes too, e.g. only the top level's).
      object_settings: :class:`fsjax.scene.ObjectSettings` of the object's collision model
        (a sphere union fitted to the cloud, cached on disk), which the search's penetration
        term, realisation and the dynamic test share.
      obstacle_spheres: spheres of the model θ's penetration term measures against: a coarser
        fit of the same cloud with the same settings, since the term's cost grows with them and
        it only steers the search (restart rule (c) checks the full model); None: the full
        model; 0: no term (the paper's θ; ``Params.beta`` then has no effect and the search
        does not pay for it).

    The manifold and the memo tables are cached on disk (keyed by their inputs, see
    :func:`load_or_build_memo`); the rest is rebuilt, which takes about a second for the bunny.
    """
    from fsjax import fingertip, hand as hand_mod, hierarchy, pointcloud, scene

    if not isinstance(cloud, pointcloud.PointCloud):
        cloud = pointcloud.load_object(cloud)
    hand = hand_mod.barrett() if hand is None else hand
    if not (np.isfinite(mu) and mu > 0):
        raise ValueError(f"friction coefficient mu must be finite and > 0, got {mu}")
    memo_tuples = _check_memo_tuples(default_memo_tuples() if memo_tuples is None else memo_tuples)
    r = fingertip.resolve_radius(radius)
    kwargs = {} if fingertip_settings is None else {"settings": fingertip_settings}
    space = fingertip.fingertip_space(cloud, r, **kwargs)
    tree = hierarchy.build_hierarchy(space, levels=levels, top=top, eta=eta)
    manifold = _reach.load_or_build_manifold(
        hand, _reach.ReachabilitySettings() if manifold_settings is None else manifold_settings,
        mu=float(mu), verbose=progress)
    if manifold.num_fingers != hand.num_fingers:
        raise ValueError(f"manifold has {manifold.num_fingers} fingers but the hand has {hand.num_fingers}")
    object_settings = scene.ObjectSettings() if object_settings is None else object_settings
    obj = scene.object_model(cloud.points, cloud.normals, name=getattr(cloud, "name", ""), settings=object_settings,
                             mu=float(mu), scale=getattr(cloud, "scale", 1.0))
    data = _search_data(tree.packed(pad_units), cloud, mu, manifold, num_edges)
    if obstacle_spheres is None or obstacle_spheres > 0:
        coarse = obj if obstacle_spheres is None else scene.object_model(
            cloud.points, cloud.normals, settings=dataclasses.replace(object_settings, num_spheres=int(obstacle_spheres)),
            mu=float(mu))
        data = dataclasses.replace(data, obstacle=Obstacle(jnp.asarray(coarse.centres, jnp.float32),
                                                           jnp.asarray(coarse.radii, jnp.float32), hand))
    data = load_or_build_memo(data, hand.num_fingers, memo_tuples, SearchSettings(num_edges=int(num_edges)))
    return Problem(cloud, space, tree, hand, manifold, data, float(r), float(mu), int(num_edges), obj, object_settings)


def _check_memo_tuples(memo_tuples) -> int:
    if isinstance(memo_tuples, bool) or not isinstance(memo_tuples, (int, np.integer)) or memo_tuples < 0:
        raise ValueError(f"memo_tuples must be an integer >= 0, got {memo_tuples!r}")
    return int(memo_tuples)


MEMO_BLOCK = 8192  # tuples evaluated at once while tabulating (one compile for every level)


@functools.partial(jax.jit, static_argnames=("settings",))
def _memo_block(data: SearchData, level, units, settings: SearchSettings):
    params = Params.default()  # Q, R and P do not depend on the parameters
    return jax.vmap(lambda u: objective_units(data, params, level, u, settings))(units)[1:]


def build_memo(data: SearchData, num_fingers: int, memo_tuples: int,
               settings: SearchSettings = SearchSettings()) -> SearchData:
    """``data`` with :class:`MemoLevel` tables for its top levels of at most ``memo_tuples``
    K-tuples: Q (exact, the kernel of ``settings.quality`` with its min-norm part), R and P of
    each, by the very code a chain runs (:func:`objective_units`), in blocks of MEMO_BLOCK."""
    memo_tuples = _check_memo_tuples(memo_tuples)
    K = int(num_fingers)
    memo = []
    sizes = np.asarray(data.size)
    for level in range(data.num_levels - 1, -1, -1):
        n = int(sizes[level])
        if n ** K > memo_tuples:
            break
        grid = np.stack(np.meshgrid(*[np.arange(n)] * K, indexing="ij"), -1).reshape(-1, K).astype(np.int32)
        parts = []
        for i in range(0, len(grid), MEMO_BLOCK):
            block = grid[i:i + MEMO_BLOCK]
            pad = MEMO_BLOCK - len(block)
            block = np.concatenate([block, np.zeros((pad, K), np.int32)]) if pad else block
            parts.append([a[:MEMO_BLOCK - pad] for a in _memo_block(data, jnp.int32(level), jnp.asarray(block), settings)])
        memo.append(MemoLevel(*[jnp.concatenate(a).reshape((n,) * K) for a in zip(*parts)]))
    return dataclasses.replace(data, memo=tuple(memo), memo_key=_memo_key(settings) if memo else None)


def load_or_build_memo(data: SearchData, num_fingers: int, memo_tuples: int,
                       settings: SearchSettings = SearchSettings()) -> SearchData:
    """:func:`build_memo`, cached on disk (``cache_dir("memo")``): keyed by the hierarchy, the
    object's centre, scale and μ, the obstacle and hand, the manifold's key, the settings, the
    backend (float32 sums round differently there) and the source of the modules that compute
    Q, R and P."""
    memo_tuples = _check_memo_tuples(memo_tuples)
    arrays = array_digest(data.positions, data.normals, data.size, data.child_start, data.child_count,
                          data.nbr_start, data.nbr_count, data.center, data.mu, data.torque_scale)
    ob = data.obstacle
    obstacle = None if ob is None else (array_digest(ob.centres, ob.radii), ob.hand.digest)
    key = cache_key(arrays=arrays, manifold=data.reach.key, fingers=int(num_fingers), tuples=memo_tuples,
                    settings=repr(settings), backend=jax.default_backend(), obstacle=obstacle,
                    code=code_digest("quality", "reachability", "search", "hand"))
    path = cache_dir("memo") / f"memo_{key}.npz"
    if path.exists():
        with np.load(path) as z:
            levels = int(z["levels"])
            memo = tuple(MemoLevel(*[jnp.asarray(z[f"{name}_{i}"]) for name in MemoLevel._fields])
                         for i in range(levels))
        return dataclasses.replace(data, memo=memo, memo_key=_memo_key(settings) if memo else None)
    data = build_memo(data, num_fingers, memo_tuples, settings)
    tables = {f"{name}_{i}": np.asarray(getattr(m, name)) for i, m in enumerate(data.memo)
              for name in MemoLevel._fields}
    atomic_savez(path, levels=len(data.memo), **tables)
    return data


def _search_data(packed, cloud, mu: float, manifold, num_edges: int = 8) -> SearchData:
    f32, i32 = jnp.float32, jnp.int32
    if np.any(np.asarray(packed.size) < 1):
        raise ValueError(f"the hierarchy has an empty level: level sizes {np.asarray(packed.size).tolist()}")
    positions = jnp.asarray(packed.positions, f32)
    normals = -jnp.asarray(packed.normals, f32)  # the hierarchy stores outward normals
    # Padding nodes (beyond a level's size) have zero normals; give them a unit one so their
    # (never read) tables stay finite.
    pad = jnp.sum(normals * normals, axis=-1, keepdims=True) < 0.5
    tables = jax.jit(_quality.contact_tables_of, static_argnames="num_edges")(
        positions, jnp.where(pad, jnp.asarray([0.0, 0.0, 1.0], f32), normals), center=jnp.asarray(cloud.centroid, f32),
        mu=f32(mu), radius=f32(cloud.radius), num_edges=int(num_edges))
    return SearchData(
        positions=positions,
        normals=normals,
        size=jnp.asarray(packed.size, i32),
        child_start=jnp.asarray(packed.child_start, i32),
        child_count=jnp.asarray(packed.child_count, i32),
        nbr_start=jnp.asarray(packed.nbr_start, i32),
        nbr_count=jnp.asarray(packed.nbr_count, i32),
        center=jnp.asarray(cloud.centroid, f32),
        mu=f32(mu),
        torque_scale=f32(cloud.radius),
        reach=manifold,
        tables=tables,
    )


def final_check(problem: Problem, units: np.ndarray, params: Params, quality: Optional[np.ndarray] = None):
    """The final check of Sec. V-A, rules (a) and (b), on level-0 unit tuples ``units (C, K)``.

    Returns a dict of named arrays: ``positions``, ``normals`` (inward), ``quality`` and exact
    ``residual``, nearest manifold ``sample`` and its ``joints``, ``reason``
    (:class:`fsjax.grasps.Reason`; ACCEPTED = passed).  R is the exact nearest neighbour of
    Eq. (5).  Q decides force closure with :data:`fsjax.quality.FORCE_CLOSURE_MARGIN`: for
    K = 3 ``quality`` may be the search's own Q of these tuples (its facet enumeration and
    min-norm part are exact up to float32 rounding, far below the margin); otherwise, and for
    the walk of K >= 4, the exact reference is computed where the residual passes (NaN
    elsewhere: "not needed").
    """
    units = np.asarray(units)
    packed_pos = np.asarray(problem.data.positions[0], np.float64)
    packed_nrm = np.asarray(problem.data.normals[0], np.float64)
    positions, normals = packed_pos[units], packed_nrm[units]
    # Padded to a power of two, so that the rounds' shrinking batches share a few compiles.
    residual, joints, sample = chunked_calls(lambda p, n: _reach.query_grasps(problem.manifold, p, n),
                                             [positions, normals], padded_size(len(units)))
    residual, joints = residual.astype(np.float64), joints.astype(np.float64)
    reach_ok = residual <= float(params.residual_threshold)
    if quality is not None and problem.num_fingers == 3:
        quality = np.asarray(quality, np.float64)
    else:
        quality = np.full(len(units), np.nan)
        if reach_ok.any():
            quality[reach_ok] = _quality.l1_quality_exact(
                positions[reach_ok], normals[reach_ok], center=np.asarray(problem.cloud.centroid), mu=problem.mu,
                radius=float(problem.cloud.radius), num_edges=problem.num_edges)
    stable = _quality.force_closed(quality)
    reason = np.where(~stable, Reason.UNSTABLE, np.where(reach_ok, Reason.ACCEPTED, Reason.UNREACHABLE))
    return dict(positions=positions, normals=normals, quality=quality, residual=residual,
                sample=sample.astype(np.int32), joints=joints, reason=reason.astype(np.int8))


FUNNEL = ("hypotheses", "force_closed", "reachable", "collision_free", "realised", "realised_force_closed",
          "load_bearing", "settled")


def synthesize(problem: Problem, key, num_chains: int, params: Optional[Params] = None,
               settings: SearchSettings = SearchSettings(), *, max_rounds: int = 10,
               realise: Optional[Callable] = None, progress: bool = False,
               enough: Optional[int] = None, realise_group: Optional[int] = None) -> GraspBatch:
    """Synthesise ``num_chains`` grasps: Alg. 1 on every chain, the final check, restarts.

    Every round runs all C chains in one jitted call (one compile per shape).  A chain's
    hypothesis passes the final check of Sec. V-A if (a) its contacts are force closed,
    (b) its exact residual is under ``params.residual_threshold``, and (c) ``realise``
    (if given: ``realise(positions (n,K,3), normals (n,K,3)) -> dict``, see
    :func:`fsjax.realisation.realise`) realises it cleanly, with force-closed contacts that
    bear the load (and a hand that does not push the free object away, if ``realise`` checks
    it); so with ``realise`` an accepted grasp is a realised one.  Chains that fail
    take the next round's result, up to ``max_rounds`` runs.  ``GraspBatch.rounds`` counts runs per chain
    (Fig. 6's "Rounds"); chains that never pass keep their last hypothesis with
    ``accepted = False`` and the ``reason`` of its failure (:class:`fsjax.grasps.Reason`).
    ``stats["funnel"]`` counts, over all rounds, the hypotheses and how many passed each
    stage (``FUNNEL``); ``realised`` holds each chain's last realisation.  ``enough``: no
    restart once this many chains are accepted (the others keep their last rejection); with
    ``realise_group``, a round realises its hypotheses that many at a time and stops once
    ``enough`` are accepted (the rest get ``Reason.NOT_RUN``).
    """
    if int(num_chains) < 1:
        raise ValueError(f"num_chains must be >= 1, got {num_chains}")
    if max_rounds < 1:
        raise ValueError(f"max_rounds must be >= 1, got {max_rounds}")
    params = Params.default() if params is None else params
    if not float(params.zeta) > 0:
        raise ValueError(f"zeta must be > 0, got {float(params.zeta)}")
    if problem.manifold.num_fingers != problem.num_fingers:
        raise ValueError("hierarchy problem and hand have different finger counts")
    settings = dataclasses.replace(settings, num_edges=problem.num_edges)
    num_fingers = problem.num_fingers
    num_chains = int(num_chains)
    result = None
    realised = None
    rounds = np.zeros(num_chains, np.int32)
    # Sec. V-A's final check alone, (a)-(c) without the realisation after it: the round its first
    # hypothesis passed (0: none did) and whether that hypothesis realised force closed.
    paper_round = np.zeros(num_chains, np.int32)
    paper_stable = np.zeros(num_chains, bool)
    pending = np.arange(num_chains)
    times = {"search": 0.0, "check": 0.0, "realise": 0.0}
    funnel = dict.fromkeys(FUNNEL, 0)
    for round_index in range(max_rounds):
        keys = jax.random.split(jax.random.fold_in(key, round_index), num_chains)
        # the chains split over every device: padded to a multiple of their count
        keys = put_rows(pad_rows(keys, rows_multiple(num_chains)))
        t0 = time.perf_counter()
        state, _ = run_chains(keys, problem.data, params, settings, num_fingers)
        units = to_host(jax.block_until_ready(state.units))[:num_chains]
        theta, q_search = to_host(state.theta)[:num_chains], to_host(state.quality)[:num_chains]
        t1 = time.perf_counter()
        checked = final_check(problem, units[pending], params, q_search[pending])
        checked["units"], checked["theta"] = units[pending].copy(), theta[pending].copy()
        times["search"] += t1 - t0
        times["check"] += time.perf_counter() - t1
        passed = np.flatnonzero(checked["reason"] == Reason.ACCEPTED)
        funnel["hypotheses"] += len(pending)
        funnel["force_closed"] += int(np.sum(checked["reason"] != Reason.UNSTABLE))
        funnel["reachable"] += passed.size
        if realise is not None and passed.size:
            t2 = time.perf_counter()
            r, done = _realise_until(realise, checked, passed, realise_group,
                                     None if enough is None else enough - (num_chains - len(pending)))
            checked["reason"][passed[done:]] = Reason.NOT_RUN  # not realised: enough were accepted first
            passed = passed[:done]
            times["realise"] += time.perf_counter() - t2
            funnel["collision_free"] += int(np.sum(r["any_free"]))
            funnel["realised"] += int(np.sum(r["any_clean"]))
            any_fc = r.pop("any_force_closed")
            funnel["realised_force_closed"] += int(np.sum(any_fc))
            first = r["any_free"] & (paper_round[pending[passed]] == 0)
            paper_round[pending[passed[first]]] = round_index + 1
            paper_stable[pending[passed[first]]] = any_fc[first]
            funnel["load_bearing"] += int(np.sum(r.pop("any_load_bearing", r["ok"])))
            funnel["settled"] += int(np.sum(r["ok"]))
            checked["reason"][passed] = np.where(r["ok"], Reason.ACCEPTED, r["reason"])
            perm = r.pop("perm")
            for name in ("positions", "normals", "units"):  # finger f took contact perm[f]
                v = checked[name][passed]
                checked[name][passed] = np.take_along_axis(v, perm.reshape(perm.shape + (1,) * (v.ndim - 2)), axis=1)
            for name in ("sample", "joints", "residual"):
                checked[name][passed] = r.pop(name)
            if realised is None:
                realised = {k: _empty_like(v, num_chains) for k, v in r.items()}
            for k, v in r.items():
                realised[k][pending[passed]] = v
        elif passed.size:
            paper_round[pending[passed]] = round_index + 1
            paper_stable[pending[passed]] = True
        if result is None:
            result = {k: np.zeros((num_chains,) + v.shape[1:], v.dtype) for k, v in checked.items()}
            result["reason"][:] = Reason.NOT_RUN
        for name, value in checked.items():
            result[name][pending] = value
        rounds[pending] += 1
        pending = pending[checked["reason"] != Reason.ACCEPTED]
        if progress:
            print(f"round {round_index + 1}: {num_chains - len(pending)}/{num_chains} accepted", flush=True)
        if len(pending) == 0 or (enough is not None and num_chains - len(pending) >= enough):
            break
    evals = evaluations_per_chain(settings, problem.data.num_levels)
    accepted = result["reason"] == Reason.ACCEPTED
    funnel["accepted"] = int(accepted.sum())
    if realised is not None:
        del realised["ok"]
        realised["force_closed"] = np.isin(realised["reason"], FORCE_CLOSED)
        realised["collision_free"] = np.isin(realised["reason"], CLEAN)
    return GraspBatch(
        units=result["units"].astype(np.int32), positions=result["positions"], normals=result["normals"],
        quality=result["quality"], residual=result["residual"], theta=result["theta"],
        sample=result["sample"], joints=result["joints"], accepted=accepted,
        rounds=rounds, reason=result["reason"], object_name=getattr(problem.cloud, "name", ""),
        mu=problem.mu, realised=realised,
        stats=dict(time_search=times["search"], time_check=times["check"], time_realise=times["realise"],
                   rounds_run=round_index + 1, evaluations_per_run=evals, funnel=funnel,
                   paper_check=_paper_check(paper_round, paper_stable)),
    )


def _paper_check(first_round: np.ndarray, stable: np.ndarray) -> dict:
    """Fig. 6 under the paper's protocol: chains whose hypothesis passed Sec. V-A's final check
    (a)-(c), their mean rounds to it, how many (and what share) of those first hypotheses
    realised force closed (its "Stable"), and per chain (C,) that round (0: never passed) and
    verdict."""
    passed = first_round > 0
    chains, held = int(passed.sum()), int(stable[passed].sum())
    return dict(chains=chains, stable=held, stable_pct=100.0 * held / chains if chains else float("nan"),
                rounds=float(first_round[passed].mean()) if chains else float("nan"),
                first_round=first_round, first_stable=stable)


def _realise_until(realise, checked: dict, passed: np.ndarray, group: Optional[int], need: Optional[int]):
    """``realise`` on the ``passed`` hypotheses, ``group`` at a time until ``need`` are accepted:
    the joined outputs and how many of ``passed`` (a prefix) were realised."""
    if group is None or need is None:
        group = max(len(passed), 1)
    parts, done, ok = [], 0, 0
    while done < len(passed) and (need is None or ok < need):
        rows = passed[done:done + group]
        parts.append(realise(checked["positions"][rows], checked["normals"][rows]))
        ok += int(np.sum(parts[-1]["ok"]))
        done += len(rows)
    joined = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    return joined, done


def _empty_like(value: np.ndarray, n: int) -> np.ndarray:
    """(n, ...) array of ``value``'s trailing shape: False, -1 or NaN (no result yet)."""
    shape = (n,) + value.shape[1:]
    if value.dtype == bool:
        return np.zeros(shape, bool)
    if np.issubdtype(value.dtype, np.integer):
        return np.full(shape, -1, value.dtype)
    return np.full(shape, np.nan, value.dtype)
