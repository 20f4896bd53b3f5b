"""fsjax.reachability: the code of Eq. (5), the sampled manifold, exact and fast queries."""

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

import fsjax.reachability as reach
from fsjax import quality
from fsjax.hand import barrett, synthetic_hand
from fsjax.reachability import (FieldSettings, ReachabilitySettings, build_distance_field,
                                build_manifold, encode, encode_np, load_or_build_manifold,
                                query_exact, query_fast, query_grasps, sample_manifold)

ENC_TOL = 1e-6  # float32 encode vs float64 reference, metres
RES_TOL = 2e-6  # float32 exact residual vs cKDTree float64 distance, metres
MU = 0.5  # the friction coefficient the test manifolds are sampled at

HANDS = {"barrett": barrett, "synthetic_2": lambda: synthetic_hand(2),
         "synthetic_4": lambda: synthetic_hand(4)}


@pytest.fixture(scope="module")
def manifolds():
    """Small manifolds (built once per module) of every test hand, with a small field."""
    out = {}
    for name, make in HANDS.items():
        # synthetic_4's force closure (the K >= 4 walk) costs most: one round of candidates
        settings = ReachabilitySettings(num_samples={"barrett": 6000, "synthetic_2": 3000}.get(name, 1000),
                                        batch=8192)
        out[name] = build_manifold(make(), settings, FieldSettings(bins=6), mu=MU)
    return out


def random_grasps(rng, n, k):
    p = rng.normal(size=(n, k, 3)) * 0.05
    nrm = rng.normal(size=(n, k, 3))
    return p, nrm / np.linalg.norm(nrm, axis=-1, keepdims=True)


def box_queries(codes, n, rng, grow=0.1):
    lo, hi = codes.min(0), codes.max(0)
    ext = hi - lo
    return rng.uniform(lo - grow * ext, hi + grow * ext, (n, codes.shape[1])).astype(np.float32)


# -- the code ------------------------------------------------------------------------------------
@pytest.mark.parametrize("k", [2, 3, 4])
def test_encode_matches_reference_and_is_rigid_invariant(k):
    rng = np.random.default_rng(k)
    p, n = random_grasps(rng, 50, k)
    ref = encode_np(p, n)
    assert ref.shape == (50, k * (k - 1))
    got = np.asarray(jax.jit(encode)(jnp.asarray(p, jnp.float32), jnp.asarray(n, jnp.float32)))
    np.testing.assert_allclose(got, ref, atol=ENC_TOL)
    # explicit values for pair (0, 1)
    np.testing.assert_allclose(ref[:, 0], np.linalg.norm(p[:, 0] - p[:, 1], axis=-1))
    half = k * (k - 1) // 2
    np.testing.assert_allclose(ref[:, half], reach.NORMAL_WEIGHT * np.linalg.norm(n[:, 0] - n[:, 1], axis=-1))
    rot = Rotation.random(random_state=k).as_matrix()
    moved = encode_np(p @ rot.T + np.array([0.3, -1.0, 2.0]), n @ rot.T)
    np.testing.assert_allclose(moved, ref, atol=1e-12)
    # the opposition code: (n_0 - n_1) . e_01, e_01 the unit vector from p_0 to p_1
    opp = encode_np(p, n, normal_code="opposition")
    e = (p[:, 1] - p[:, 0]) / np.linalg.norm(p[:, 1] - p[:, 0], axis=-1, keepdims=True)
    np.testing.assert_allclose(opp[:, half], reach.NORMAL_WEIGHT * np.sum((n[:, 0] - n[:, 1]) * e, -1), atol=1e-12)
    got = jax.jit(lambda a, b: encode(a, b, normal_code="opposition"))(jnp.asarray(p, jnp.float32), jnp.asarray(n, jnp.float32))
    np.testing.assert_allclose(np.asarray(got), opp, atol=ENC_TOL)
    np.testing.assert_allclose(encode_np(p @ rot.T + 1.0, n @ rot.T, normal_code="opposition"), opp, atol=1e-12)


def test_encode_bad_input():
    with pytest.raises(ValueError, match="same shape"):
        encode(np.zeros((3, 3)), np.zeros((2, 3)))
    with pytest.raises(ValueError, match="at least 2"):
        encode(np.zeros((1, 3)), np.zeros((1, 3)))
    with pytest.raises(ValueError, match=r"\(\.\.\., K, 3\)"):
        encode(np.zeros((3, 2)), np.zeros((3, 2)))


# -- the sampler ------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", list(HANDS))
def test_samples_are_feasible(name, manifolds):
    hand = HANDS[name]()
    man = manifolds[name]
    s = man.settings
    q = np.asarray(man.joints, np.float64)
    assert man.size == s.num_samples and q.shape == (s.num_samples, hand.num_actuated)
    assert np.all(q >= hand.grasp_lower) and np.all(q <= hand.grasp_upper)
    pos, nrm = np.asarray(man.positions, np.float64), np.asarray(man.normals, np.float64)
    # poses are the grasp contacts of the joints, codes their encoding
    fk_p, fk_n = jax.vmap(hand.grasp_contacts)(jnp.asarray(q[:200], jnp.float32))
    np.testing.assert_allclose(pos[:200], fk_p, atol=1e-5)
    np.testing.assert_allclose(nrm[:200], fk_n, atol=1e-5)
    np.testing.assert_allclose(np.asarray(man.codes), encode_np(pos, nrm, s.normal_weight), atol=1e-5)
    # the pads hold an object with friction in reserve (exact reference for K = 3)
    mu = s.friction_reserve * man.mu
    if hand.num_fingers == 3:
        c = pos[:60].mean(1, keepdims=True)
        size = np.linalg.norm(pos[:60] - c, axis=-1).max(1)[:, None, None]
        qual = quality.l1_quality_exact((pos[:60] - c) / size, nrm[:60], center=np.zeros(3), mu=mu, radius=1.0)
        assert np.all(qual > quality.FORCE_CLOSURE_MARGIN - 1e-5)
    if hand.num_fingers == 2:
        e = (pos[:, 1] - pos[:, 0]) / np.linalg.norm(pos[:, 1] - pos[:, 0], axis=-1, keepdims=True)
        assert np.sum(nrm[:, 0] * e, -1).min() >= 1 / np.sqrt(1 + mu * mu) - 1e-5
    # the palm clear of the grasp
    xpos, xmat, site = jax.vmap(lambda qq: hand.link_frames(hand.qpos(qq)))(jnp.asarray(q[:100], jnp.float32))
    palm = np.flatnonzero(hand.geometry.finger < 0)
    if palm.size:
        dist = jax.vmap(lambda a, b, c: hand.geometry.distances(a, b, reach._grasp_points(c), palm))(xpos, xmat, site)
        assert float(np.min(dist)) >= s.palm_clearance - 1e-5
    i, j = np.triu_indices(hand.num_fingers, 1)
    assert np.linalg.norm(pos[:, i] - pos[:, j], axis=-1).min() >= s.min_distance - 1e-6
    # no self-collision (recheck with MuJoCo)
    m = hand.model
    d = mujoco.MjData(m)
    for qq in q[:300]:
        d.qpos[:] = hand.coupling @ qq
        mujoco.mj_kinematics(m, d)
        mujoco.mj_collision(m, d)
        assert not np.any(d.contact.dist[: d.ncon] < 0)


def test_sampler_rejects_and_is_deterministic():
    hand = barrett()
    s = ReachabilitySettings(num_samples=500, batch=2048, seed=3)
    a, b = sample_manifold(hand, s, mu=MU), sample_manifold(hand, s, mu=MU)
    np.testing.assert_array_equal(a["joints"], b["joints"])
    assert 0.05 < a["acceptance"] < 0.8  # some configurations are infeasible
    # each rule keeps a subset of the one before it; force closure rejects the most
    surv = a["survival"]
    assert np.all(np.diff(surv) <= 0) and surv[-1] == pytest.approx(a["acceptance"])
    assert surv[2] < 0.8 * surv[1]
    c = sample_manifold(hand, dataclasses.replace(s, seed=4), mu=MU)
    assert not np.allclose(a["joints"], c["joints"])
    # less friction, fewer configurations can hold
    assert sample_manifold(hand, s, mu=0.2)["acceptance"] < a["acceptance"]
    # the self-collision filter is live: a closed fist, fingers spread round the palm, collides
    fist = np.array([np.pi / 2, *hand.upper[1:]])
    assert reach._self_collision(hand, (hand.coupling @ fist)[None])[0]


# -- exact query ------------------------------------------------------------------------------------
def mixed_queries(codes, n, rng):
    """Box queries, a tenth of them pushed far outside the codes' box (up to 3 extents)."""
    q = box_queries(codes, n, rng)
    far = rng.random(n) < 0.1
    lo = codes.min(0)
    q[far] = (lo + (q[far] - lo) * rng.uniform(2.0, 3.0, (far.sum(), 1))).astype(np.float32)
    return q


def assert_nearest(codes, queries, residual, index, tree=None):
    """index / residual are cKDTree's nearest neighbour, a different index only for a float32
    tie (its distance equal to the nearest one's)."""
    tree = cKDTree(codes) if tree is None else tree
    dist, idx = tree.query(queries.astype(np.float64))
    index = np.asarray(index)
    np.testing.assert_allclose(np.asarray(residual), dist, atol=RES_TOL)
    differ = np.flatnonzero(index != idx)
    own = np.linalg.norm(codes[index[differ]] - queries[differ], axis=-1)
    np.testing.assert_allclose(own, dist[differ], rtol=1e-6, atol=1e-7)
    assert len(differ) <= len(queries) // 1000


@pytest.mark.parametrize("name", list(HANDS))
def test_exact_query_equals_ckdtree(name, manifolds):
    man = manifolds[name]
    codes = np.asarray(man.codes, np.float64)
    queries = mixed_queries(codes, 10_000 if name == "barrett" else 3000, np.random.default_rng(7))
    res, got = query_exact(man, queries, method="pruned")  # the default for D <= 8 only
    assert res.dtype == jnp.float32 and got.dtype == jnp.int32
    assert_nearest(codes, queries, res, got)
    res, got = query_exact(man, queries)  # "auto": brute force for K = 4 (D = 12)
    assert_nearest(codes, queries, res, got)


def test_partition_is_a_balanced_kd_tree(manifolds):
    man = manifolds["barrett"]
    codes = np.asarray(man.codes)
    part = reach.build_partition(codes, 64)
    n_leaves, size = 128, 64  # 6000 samples: the smallest power of two with n * 64 >= 6000
    assert part["codes"].shape == (n_leaves, size, 6) and part["split_axis"].shape == (n_leaves - 1,)
    real = np.isfinite(part["codes"][..., 0])
    counts = real.sum(1)
    assert set(counts) <= {6000 // n_leaves, -(-6000 // n_leaves)}  # floor or ceil of M / N
    assert np.all(real[:, :counts.min()])  # samples first, then the +inf padding
    # every sample exactly once, at its own code, inside its leaf's box
    np.testing.assert_array_equal(np.sort(part["index"][real]), np.arange(6000))
    np.testing.assert_array_equal(part["codes"][real], codes[part["index"][real]])
    inf_lo = np.where(real[..., None], part["codes"], np.inf).min(1)
    np.testing.assert_array_equal(part["lo"], inf_lo)
    np.testing.assert_array_equal(part["hi"], np.where(real[..., None], part["codes"], -np.inf).max(1))
    # the descent takes every sample to its own leaf (no ties among continuous codes)
    pm = dataclasses.replace(man, partition=reach.LeafPartition(
        **{k: jnp.asarray(v) for k, v in part.items()}, num_samples=6000))
    leaf_of = np.empty(6000, int)
    leaf_of[part["index"][real]] = np.nonzero(real)[0]
    np.testing.assert_array_equal(np.asarray(reach._descend(pm.partition, man.codes)), leaf_of)
    with pytest.raises(ValueError, match="power of two"):
        reach.build_partition(codes, 48)
    with pytest.raises(ValueError, match="empty manifold"):
        reach.build_partition(codes[:0])


def test_exact_query_methods_blocks_and_jit(manifolds):
    man = manifolds["barrett"]
    codes = np.asarray(man.codes, np.float64)
    tree = cKDTree(codes)
    rng = np.random.default_rng(8)
    queries = mixed_queries(codes, 777, rng)  # odd sizes: padded blocks
    r0, i0 = query_exact(man, queries, method="brute")
    assert_nearest(codes, queries, r0, i0, tree)
    for mode in ("dot", "fused"):
        for budget in (4 * 128 * 64, 4 * 2048 * 512):  # many tiny tiles / a few large ones
            r, i = query_exact(man, queries, block_bytes=budget, method="brute", mode=mode)
            np.testing.assert_array_equal(np.asarray(i), np.asarray(i0))
            np.testing.assert_allclose(np.asarray(r), np.asarray(r0), atol=1e-7)
    # pruned: leaves of 256 and of 32 samples (then 256 leaves, several candidate words per
    # leaf and many while-loop rounds), the smallest budget, a large one
    for leaf_size, budget in ((256, 4 * 32 * 256), (32, 4 * 32 * 32 * 16),
                              (32, reach.DEFAULT_BLOCK_BYTES)):
        m = reach.with_partition(man, leaf_size)
        r, i, work = reach._query_pruned(m, jnp.asarray(queries), budget)
        assert_nearest(codes, queries, r, i, tree)
        block, chunk, tile = work["block"], work["chunk"], work["tile"]
        assert chunk * tile * leaf_size * 4 <= budget
        assert block == 32 or block * 4 * max(m.partition.num_leaves, leaf_size * 6) <= budget
        assert np.all(np.asarray(work["rounds"]) >= np.asarray(work["items"]) / chunk)
        assert int(np.sum(work["items"])) * tile >= int(np.sum(work["pairs"]))
    with pytest.raises(ValueError, match="below one"):
        query_exact(man, queries, block_bytes=4 * 32 * 255)
    rj, ij = jax.jit(lambda m, c: query_exact(m, c))(man, jnp.asarray(queries))
    assert_nearest(codes, queries, rj, ij, tree)
    _, ip = query_exact(man, queries)
    np.testing.assert_array_equal(np.asarray(ij), np.asarray(ip))
    # batched leading axes
    r2, i2 = query_exact(man, queries[:770].reshape(7, 110, -1))
    np.testing.assert_array_equal(np.asarray(i2).ravel(), np.asarray(ip)[:770])


def test_pruned_query_prunes(manifolds):
    """Most (query, leaf) pairs are pruned, on the manifold and far from it: the work counts
    are what the pruning does, not the answer (which the other tests check)."""
    man = manifolds["barrett"]
    codes = np.asarray(man.codes, np.float64)
    queries = jnp.asarray(mixed_queries(codes, 4096, np.random.default_rng(5)))
    _, _, work = reach._query_pruned(man, queries, reach.DEFAULT_BLOCK_BYTES)
    pairs = int(np.sum(work["pairs"]))
    assert pairs < 0.35 * 4096 * man.partition.num_leaves  # of 32 leaves, < 11 per query
    assert float(work["distances"]) < 0.5 * 4096 * man.size


def test_pruned_query_finds_samples_and_gpu_plan(monkeypatch, manifolds):
    man = manifolds["barrett"]
    r, i = query_exact(man, man.codes)  # every sample is its own nearest neighbour
    np.testing.assert_array_equal(np.asarray(i), np.arange(man.size))
    np.testing.assert_array_equal(np.asarray(r), 0.0)
    # the GPU plan (one block of all queries, large chunks) gives the same answer on this CPU
    queries = jnp.asarray(box_queries(np.asarray(man.codes), 500, np.random.default_rng(3)))
    monkeypatch.setattr(reach.jax, "default_backend", lambda: "gpu")
    block, chunk, tile = reach._plan(500, man.partition, reach.DEFAULT_BLOCK_BYTES)
    assert (block, chunk) == (512, man.partition.num_leaves * 512 // tile)
    monkeypatch.undo()
    i_gpu, _, _ = reach._pruned_kernel(man.partition, queries, block, chunk, tile)
    _, i0 = query_exact(man, queries)
    np.testing.assert_array_equal(np.asarray(i_gpu), np.asarray(i0))


def test_pruned_query_rebuilds_a_stale_partition(manifolds):
    man = manifolds["barrett"]
    prefix = dataclasses.replace(man, codes=man.codes[:1000])  # partition of all 6000 samples
    queries = box_queries(np.asarray(man.codes), 300, np.random.default_rng(4))
    r, i = query_exact(prefix, queries)  # concrete: the partition is rebuilt on the host
    assert_nearest(np.asarray(man.codes[:1000], np.float64), queries, r, i)
    with pytest.raises(ValueError, match="with_partition"):
        jax.jit(lambda m, c: query_exact(m, c))(prefix, jnp.asarray(queries))
    fresh = reach.with_partition(prefix)
    assert fresh.partition.num_samples == 1000
    _, ij = jax.jit(lambda m, c: query_exact(m, c))(fresh, jnp.asarray(queries))
    np.testing.assert_array_equal(np.asarray(ij), np.asarray(i))


@pytest.mark.parametrize("backend", ["cpu", "gpu"])
def test_blocks_respect_the_budget(backend, monkeypatch, manifolds):
    monkeypatch.setattr(reach.jax, "default_backend", lambda: backend)
    for q, m, budget in [(10**6, 10**6, 256 * 2**20), (10**6, 10**6, 2**20), (5, 300, 4 * 128 * 8),
                         (777, 6000, 4 * 2048 * 512)]:
        qb, mb = reach._blocks(q, m, budget)
        assert qb * mb * 4 <= budget and mb % reach.SUB_BLOCK == 0 and 1 <= qb <= q
    # the GPU tiling (one large tile here) gives the same answer on this CPU
    man = manifolds["barrett"]
    queries = jnp.asarray(box_queries(np.asarray(man.codes), 500, np.random.default_rng(3)))
    qb, mb = reach._blocks(500, man.size, reach.DEFAULT_BLOCK_BYTES)
    r, i = reach._nearest_kernel(man.codes, queries, qb, mb, "fused")
    monkeypatch.undo()
    r0, i0 = query_exact(man, queries, method="brute")
    np.testing.assert_array_equal(np.asarray(i), np.asarray(i0))


def test_query_grasps_returns_joints_and_finds_own_samples(manifolds):
    man = manifolds["barrett"]
    sel = np.array([0, 17, 4242])
    res, joints, idx = query_grasps(man, man.positions[sel], man.normals[sel])
    np.testing.assert_allclose(np.asarray(res), 0.0, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(idx), sel)
    np.testing.assert_allclose(np.asarray(joints), np.asarray(man.joints)[sel])
    # a rigidly moved sample is still a perfect match (the code is invariant)
    rot = Rotation.from_euler("xyz", [0.3, -1.1, 2.0]).as_matrix().astype(np.float32)
    p = np.asarray(man.positions[sel]) @ rot.T + 0.5
    n = np.asarray(man.normals[sel]) @ rot.T
    res, _, idx = query_grasps(man, p, n)
    np.testing.assert_array_equal(np.asarray(idx), sel)
    assert np.all(np.asarray(res) < 1e-6)


# -- fast path ------------------------------------------------------------------------------------
def test_field_sweep_is_an_upper_bound_close_to_exact(manifolds):
    codes = np.asarray(manifolds["barrett"].codes, np.float64)
    fs = FieldSettings(bins=6)
    exact = build_distance_field(codes, fs, method="exact")
    sweep = build_distance_field(codes, fs, method="sweep")
    np.testing.assert_allclose(sweep["lo"], exact["lo"])
    e = sweep["values"] - exact["values"]
    assert e.min() > -1e-6  # never below the true distance
    assert np.mean(e) < 2e-3  # and close to it on average (coarse 6-bin grid)
    # node values are the exact nearest distances (spot check against cKDTree)
    nodes = reach._grid_nodes(exact["lo"], exact["step"], 6, 0, 6**6)
    pick = np.random.default_rng(0).integers(0, 6**6, 300)
    dist, index = cKDTree(codes).query(nodes[pick])
    np.testing.assert_allclose(exact["values"].ravel()[pick], dist, atol=RES_TOL)
    # each node keeps the sample its value measures: the nearest one (exact), its candidate (sweep)
    np.testing.assert_array_equal(exact["nearest"].ravel()[pick], index)
    cand = sweep["nearest"].ravel()
    np.testing.assert_allclose(sweep["values"].ravel(), np.linalg.norm(codes[cand] - nodes, axis=-1), atol=RES_TOL)


def simplex_np(t, base):
    """The Kuhn simplex of each query: its D + 1 nodes (grid coordinates) and weights."""
    dim = t.shape[1]
    order = np.argsort(-t, axis=1, kind="stable")
    ts = np.take_along_axis(t, order, 1)
    w = np.concatenate([1 - ts[:, :1], ts[:, :-1] - ts[:, 1:], ts[:, -1:]], axis=1)
    steps = np.zeros((len(t), dim + 1, dim))
    for k in range(1, dim + 1):
        steps[:, k] = steps[:, k - 1]
        steps[np.arange(len(t)), k, order[:, k - 1]] = 1
    return base[:, None] + steps, w


def field_lookup_np(fdata, bins, queries, lookup):
    """numpy reference of the fast path inside the grid box: value and the Lipschitz bound
    sum_v w_v |m - v| of the lookup's nodes v and weights w_v."""
    dim = queries.shape[1]
    values = fdata["values"].reshape(-1).astype(np.float64)
    strides = np.array([bins ** (dim - 1 - d) for d in range(dim)])
    u = (queries - fdata["lo"]) / fdata["step"]
    if lookup == "nearest":
        node = np.round(u)
        return values[node.astype(int) @ strides], np.linalg.norm((u - node) * fdata["step"], axis=-1)
    base = np.clip(np.floor(u), 0, bins - 2)
    t = u - base
    if lookup == "multilinear":
        corners = np.array(np.unravel_index(np.arange(2**dim), (2,) * dim)).T
        w = np.prod(np.where(corners[None], t[:, None], 1 - t[:, None]), -1)
        verts = base[:, None] + corners[None]
    else:
        verts, w = simplex_np(t, base)
    value = np.sum(w * values[verts.astype(int) @ strides], -1)
    bound = np.sum(w * np.linalg.norm((u[:, None] - verts) * fdata["step"], axis=-1), -1)
    return value, bound


def test_nearest_fast_is_the_best_sample_of_the_simplex_nodes(manifolds):
    """The search's near sample: of the nodes' samples of the query's Kuhn simplex, the one
    nearest to the query (numpy reference); often the exact nearest, never nearer than it."""
    man = manifolds["barrett"]
    codes = np.asarray(man.codes, np.float64)
    fdata = build_distance_field(codes, FieldSettings(bins=6), method="exact")
    field = reach.DistanceField(values=jnp.asarray(fdata["values"]), lo=jnp.asarray(fdata["lo"], jnp.float32),
                                step=jnp.asarray(fdata["step"], jnp.float32), bins=6, lookup="simplex",
                                nearest=jnp.asarray(fdata["nearest"]))
    man = dataclasses.replace(man, field=field)
    queries = box_queries(codes, 2000, np.random.default_rng(5), grow=0.05)
    got = np.asarray(jax.jit(reach.nearest_fast)(man, queries))
    u = (queries.astype(np.float64) - fdata["lo"]) / fdata["step"]
    base = np.clip(np.floor(u), 0, 4)
    verts, _ = simplex_np(u - base, base)
    strides = np.array([6 ** (5 - d) for d in range(6)])
    cand = fdata["nearest"].reshape(-1)[verts.astype(int) @ strides]  # (Q, D + 1)
    d = np.linalg.norm(codes[cand] - queries[:, None].astype(np.float64), axis=-1)
    ref = np.take_along_axis(cand, d.argmin(1)[:, None], 1)[:, 0]
    np.testing.assert_array_equal(got, ref)
    exact_d, exact_i = cKDTree(codes).query(queries.astype(np.float64))
    assert np.all(np.linalg.norm(codes[got] - queries, axis=-1) >= exact_d - 1e-6)
    assert np.mean(got == exact_i) > 0.25  # 0.30 on this coarse 6-bin grid
    # without a field: the exact query's sample
    bare = dataclasses.replace(man, field=None)
    np.testing.assert_array_equal(np.asarray(reach.nearest_fast(bare, queries[:50])), exact_i[:50])


@pytest.mark.parametrize("lookup", ["simplex", "multilinear", "nearest"])
@pytest.mark.parametrize("name", ["barrett", "synthetic_2"])
def test_fast_query_matches_reference_and_lipschitz_bound(name, lookup, manifolds):
    """The kernel equals the numpy reference, and since R is 1-Lipschitz, |fast - R| <=
    sum_v w_v |m - v| for queries inside the grid box when node values are exact."""
    man = manifolds[name]
    codes = np.asarray(man.codes, np.float64)
    fdata = build_distance_field(codes, FieldSettings(bins=6), method="exact")
    field = reach.DistanceField(values=jnp.asarray(fdata["values"]), lo=jnp.asarray(fdata["lo"], jnp.float32),
                                step=jnp.asarray(fdata["step"], jnp.float32), bins=6, lookup=lookup)
    man = dataclasses.replace(man, field=field)
    rng = np.random.default_rng(9)
    queries = box_queries(codes, 4000, rng, grow=0.05)  # inside the grid box (margin 0.1)
    fast = np.asarray(jax.jit(query_fast)(man, queries))
    ref, bound = field_lookup_np(fdata, 6, queries.astype(np.float64), lookup)
    np.testing.assert_allclose(fast, ref, atol=2e-6)
    exact = cKDTree(codes).query(queries.astype(np.float64))[0]
    assert np.all(np.abs(fast - exact) <= bound + 1e-5)
    assert np.mean(np.abs(fast - exact)) < 0.7 * np.mean(bound)  # not trivially at the bound
    # at the nodes themselves every lookup returns the node value
    nodes = reach._grid_nodes(fdata["lo"], fdata["step"], 6, 0, 6 ** codes.shape[1])[::37]
    np.testing.assert_allclose(np.asarray(query_fast(man, nodes.astype(np.float32))),
                               fdata["values"].reshape(-1)[::37], atol=2e-5)
    # far outside the box the residual grows with the distance to the box
    far = codes.max(0) + 1.0
    assert float(query_fast(man, far[None].astype(np.float32))[0]) >= 1.0 - 1e-5


def test_fast_query_falls_back_to_exact_for_k4(manifolds):
    man = manifolds["synthetic_4"]
    assert man.field is None  # 6^12 nodes > max_cells
    q = box_queries(np.asarray(man.codes), 200, np.random.default_rng(1))
    np.testing.assert_allclose(np.asarray(query_fast(man, q)), np.asarray(query_exact(man, q)[0]))


# -- cache --------------------------------------------------------------------------------------------
def test_cache_roundtrip(tmp_path, monkeypatch):
    monkeypatch.setenv("FSJAX_CACHE_DIR", str(tmp_path))
    hand = synthetic_hand(2)
    s = ReachabilitySettings(num_samples=400, batch=1024)
    fs = FieldSettings(bins=8)
    a = load_or_build_manifold(hand, s, fs, mu=MU)
    files = sorted(p.name for p in (tmp_path / "reachability").iterdir() if p.suffix != ".lock")
    # the samples, the distance field and the exact query's partition
    assert len(files) == 3 and all(f.endswith(".npz") for f in files)

    def no_build(*args, **kwargs):
        raise AssertionError("rebuilt although cached")

    monkeypatch.setattr(reach, "sample_manifold", no_build)
    monkeypatch.setattr(reach, "build_distance_field", no_build)
    monkeypatch.setattr(reach, "build_partition", no_build)
    b = load_or_build_manifold(hand, s, fs, mu=MU)
    for f in ("codes", "joints", "positions", "normals"):
        np.testing.assert_array_equal(np.asarray(getattr(a, f)), np.asarray(getattr(b, f)))
    for f in ("codes", "index", "lo", "hi", "split_axis", "split_value"):  # the partition, from disk
        np.testing.assert_array_equal(np.asarray(getattr(a.partition, f)), np.asarray(getattr(b.partition, f)))
    np.testing.assert_array_equal(np.asarray(a.field.values), np.asarray(b.field.values))
    assert a.key == b.key
    with pytest.raises(AssertionError, match="rebuilt"):  # other settings: another key
        load_or_build_manifold(hand, dataclasses.replace(s, seed=1), fs, mu=MU)
    with pytest.raises(AssertionError, match="rebuilt"):  # another friction: another key
        load_or_build_manifold(hand, s, fs, mu=2 * MU)


# -- bad input ----------------------------------------------------------------------------------------
def test_bad_input(manifolds):
    man = manifolds["barrett"]
    with pytest.raises(ValueError, match="NaN"):
        query_exact(man, np.full((3, 6), np.nan, np.float32))
    with pytest.raises(ValueError, match=r"\(\.\.\., 6\)"):
        query_exact(man, np.zeros((3, 5), np.float32))
    with pytest.raises(ValueError, match="NaN"):
        query_fast(man, np.array([[0.1] * 5 + [np.inf]], np.float32))
    with pytest.raises(ValueError, match="wrong number of fingers"):
        query_grasps(man, np.zeros((2, 4, 3)), np.ones((2, 4, 3)))
    with pytest.raises(ValueError, match="empty manifold"):
        sample_manifold(barrett(), ReachabilitySettings(num_samples=0), mu=MU)
    with pytest.raises(ValueError, match="mu > 0"):
        sample_manifold(barrett(), ReachabilitySettings(num_samples=10), mu=0.0)
    with pytest.raises(ValueError, match="empty manifold"):
        query_exact(dataclasses.replace(man, codes=man.codes[:0]), np.zeros((2, 6), np.float32))
    with pytest.raises(ValueError, match="empty manifold"):
        query_exact(dataclasses.replace(man, codes=man.codes[:0]), np.zeros((2, 6), np.float32),
                    method="brute")
    with pytest.raises(ValueError, match="unknown exact-query method"):
        query_exact(man, np.zeros((2, 6), np.float32), method="kdtree")
    with pytest.raises(ValueError, match="method='brute'"):
        query_exact(man, np.zeros((2, 6), np.float32), method="pruned", mode="dot")
    r, i = query_exact(man, np.zeros((0, 6), np.float32))  # no queries: empty results
    assert r.shape == (0,) and i.shape == (0,) and i.dtype == jnp.int32
    with pytest.raises(ValueError, match="empty manifold"):
        build_distance_field(np.zeros((0, 6)))
