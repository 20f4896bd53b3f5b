"""The search kernel (Alg. 1) against a sequential numpy reference, and its invariants."""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import search_reference as ref
from fsjax import quality, reachability, search
from fsjax.grasps import Reason

# One static setting for the whole file: every distinct setting is another (slow) compile.
SETTINGS = search.SearchSettings(max_iter=12, max_children=16, trace=True)
CHAINS = 16  # likewise one batch size
# 2 Wolfe cycles: a step cheap enough to run eagerly (test_jit_equals_eager), compiled once
FEW_MIN_NORM = dataclasses.replace(SETTINGS, quality=dataclasses.replace(SETTINGS.quality, min_norm_steps=2))


@pytest.fixture(scope="module")
def problem(small_manifold_settings):
    return search.prepare("bunny", radius="r2", manifold_settings=small_manifold_settings)


@pytest.fixture(scope="module")
def params():
    return search.Params.default(zeta=0.01)


@pytest.fixture(scope="module")
def loose():
    """The final check with a loose residual threshold: the Barrett hand's precision grasps
    leave residuals of 5 cm and more on the bunny's few r2 units, and these tests are about the
    restart logic, not the hand."""
    return search.Params.default(zeta=0.01, residual_threshold=0.2)


@functools.lru_cache(maxsize=None)
def _jitted(name, **static):
    return jax.jit(functools.partial(getattr(search, name), **static))


_ORACLES = {}


def _parts_oracle(problem, params):
    """θ, Q, R and P of one grasp, computed (never read from the memo tables); one jitted
    function per problem and params, so that the tests using the module's fixtures trace it once."""
    key = (id(problem), id(params))
    if key not in _ORACLES:
        computed = dataclasses.replace(SETTINGS, memo=False)
        # the level traced, as in the kernel's scan over levels: one compile for every level;
        # the data an argument, not a closure (its manifold and field would be constants to compile)
        obj = jax.jit(lambda data, p, level, u: search.objective_units(data, p, level, u, computed))
        _ORACLES[key] = (problem, params, obj)  # holding them keeps the ids unique
    obj = _ORACLES[key][2]
    return lambda level, units: tuple(float(v) for v in obj(problem.data, params, int(level),
                                                            jnp.asarray(list(units), jnp.int32)))


def _theta_oracle(problem, params):
    parts = _parts_oracle(problem, params)
    return lambda level, units: parts(level, units)[0]


def test_kernel_matches_sequential_reference(problem, params):
    """Same random numbers, same θ: the jitted vmapped kernel (on the memo tables where it has
    them) and plain Alg. 1 (every θ computed) agree step by step."""
    settings = SETTINGS
    keys = jax.random.split(jax.random.PRNGKey(3), CHAINS)
    state, info = search.run_chains(keys, problem.data, params, settings, problem.num_fingers)
    theta_fn = _theta_oracle(problem, params)
    for c in range(4):
        uniforms = ref.chain_uniforms(keys[c], problem.data.num_levels, settings, problem.num_fingers)
        units, trace = ref.alg1(problem.data, theta_fn, uniforms, settings, problem.num_fingers,
                                float(params.zeta))
        np.testing.assert_array_equal(np.asarray(state.units[c]), units)
        # batched and single evaluations of Q round differently in float32
        np.testing.assert_allclose(np.asarray(info.theta[c]), trace, rtol=0, atol=1e-4)


def test_theta_parts_match_the_numpy_reference(problem, params):
    """θ = Q - αR - βP of a chain against the sequential numpy side (experiments/numpy_pipeline.py):
    qhull's Q, the field's simplex R, and the penetration of the field's near sample aligned by
    numpy Kabsch, plain MuJoCo kinematics and numpy box distances to the object's spheres (θ's
    P: capped where force closed, the cap elsewhere)."""
    from numpy_pipeline import ThetaOracle

    reference = ThetaOracle(problem, params, cache=False)
    parts = _parts_oracle(problem, params)
    rng = np.random.default_rng(21)
    data = problem.data
    penetrating = 0
    for level in (0, 1):
        for units in rng.integers(0, int(data.size[level]), (60, problem.num_fingers)):
            theta, q, r, p = parts(level, units)
            q_ref, r_ref, p_ref = reference.parts(level, units)
            assert q == pytest.approx(q_ref, abs=2e-4) and r == pytest.approx(r_ref, abs=1e-5)
            assert p == pytest.approx(reference.term(q_ref, p_ref), abs=2e-5)
            assert theta == pytest.approx(reference(level, units), abs=3e-4)
            penetrating += (q_ref > quality.FORCE_CLOSURE_MARGIN) and p_ref > 1e-3
    # the term is exercised: some force-closed grasps' aligned hands go into the bunny
    assert penetrating >= 3


def test_extension_is_true_argmax(problem, params):
    """Extension returns the best of all child combinations when they fit the bound (on a
    level without memo tables: the children's θ computed)."""
    data = problem.data
    level = data.num_levels - 1 - len(data.memo)
    assert level >= 0 and search._memo_level(data, level, SETTINGS) is None
    theta_fn = _theta_oracle(problem, params)
    cs, cc = np.asarray(data.child_start[level + 1]), np.asarray(data.child_count[level + 1])
    rng = np.random.default_rng(0)
    checked = 0
    for _ in range(40):
        parent = rng.integers(0, int(data.size[level + 1]), problem.num_fingers)
        counts = cc[parent]
        if np.prod(counts) > 64:
            continue
        th = theta_fn(level + 1, parent)
        state = search.State(jnp.asarray(parent, jnp.int32), jnp.float32(th), *[jnp.float32(0)] * 3)
        out = _jitted("extend", level=level, settings=dataclasses.replace(SETTINGS, max_children=64))(
            jax.random.PRNGKey(0), state, data, params)
        grids = np.meshgrid(*[np.arange(c) for c in counts], indexing="ij")
        combos = np.stack([g.ravel() for g in grids], 1) + cs[parent][None, :]
        thetas = np.array([theta_fn(level, u) for u in combos])
        assert float(out.theta) == pytest.approx(thetas.max(), abs=1e-4)
        assert tuple(np.asarray(out.units)) in {tuple(u) for u in combos}
        # every child really is a child of its finger's parent
        for k in range(problem.num_fingers):
            assert cs[parent[k]] <= int(out.units[k]) < cs[parent[k]] + counts[k]
        checked += 1
    assert checked >= 10


def test_memo_tables_are_the_kernels_values(problem, params):
    """prepare() tabulates the top levels with at most memo_tuples K-tuples (r2 on a CPU: 20^3
    and 39^3), by the kernel's own Q and R; settings it was not built for do not read it."""
    data = problem.data
    sizes = np.asarray(data.size)
    top = data.num_levels - 1
    assert [m.quality.shape for m in data.memo] == [(int(sizes[top - j]),) * 3 for j in range(len(data.memo))]
    assert int(sizes[top - len(data.memo)]) ** 3 > search.default_memo_tuples() >= int(sizes[top]) ** 3
    assert data.memo_key == (SETTINGS.num_edges, SETTINGS.quality)  # the defaults: no layout changed
    computed = dataclasses.replace(SETTINGS, memo=False)
    parts = _parts_oracle(problem, params)  # computed, one grasp at a time (compiled once)
    rng = np.random.default_rng(4)
    for j, memo in enumerate(data.memo):
        level = top - j
        units = rng.integers(0, int(sizes[level]), (32, 3))
        _, q, r, p = np.array([parts(level, u) for u in units]).T
        idx = tuple(units.T)
        # the tables' blocks and single grasps round differently in float32
        np.testing.assert_allclose(np.asarray(memo.quality)[idx], q, atol=2e-6, rtol=0)
        np.testing.assert_allclose(np.asarray(memo.residual)[idx], r, atol=2e-6, rtol=0)
        np.testing.assert_allclose(np.asarray(memo.penetration)[idx], p, atol=2e-6, rtol=0)
        got = search.objective_units(data, params, level, jnp.asarray(units[0], jnp.int32), SETTINGS)
        assert float(got[1]) == float(np.asarray(memo.quality)[idx][0])
    assert search._memo_levels(data, SETTINGS, top) == len(data.memo) == 2
    assert search._memo_levels(data, computed, top) == 0
    other = dataclasses.replace(SETTINGS, quality=dataclasses.replace(SETTINGS.quality, min_norm_steps=2))
    assert search._memo_levels(data, other, top) == 0
    layout = dataclasses.replace(SETTINGS, quality=dataclasses.replace(  # rounding only: still served
        SETTINGS.quality, min_norm_chunks=2, min_norm_chunk=512))
    assert search._memo_levels(data, layout, top) == 2
    assert search.build_memo(data, 3, 0).memo == ()
    for bad in (-1, 1.5, True):
        with pytest.raises(ValueError, match="memo_tuples"):
            search.build_memo(data, 3, bad)
    with pytest.raises(ValueError, match="memo_tuples"):
        search.prepare("bunny", radius="r2", memo_tuples=-5)


def test_memo_tables_are_cached_on_disk(problem, tmp_path, monkeypatch):
    """The second build of the same tables reads them from disk (bit for bit); another μ, or
    another top level, is another entry."""
    monkeypatch.setenv("FSJAX_CACHE_DIR", str(tmp_path))
    data, settings = problem.data, search.SearchSettings(num_edges=problem.num_edges)
    top = int(np.asarray(data.size)[data.num_levels - 1]) ** 3  # the top level only: one block
    built = search.load_or_build_memo(data, 3, top, settings)
    assert len(list((tmp_path / "memo").glob("*.npz"))) == 1

    def not_again(*args, **kwargs):
        raise AssertionError("built again")

    monkeypatch.setattr(search, "build_memo", not_again)
    loaded = search.load_or_build_memo(data, 3, top, settings)
    assert len(loaded.memo) == len(built.memo) == 1 and loaded.memo_key == built.memo_key
    np.testing.assert_array_equal(np.asarray(loaded.memo[0].quality), np.asarray(built.memo[0].quality))
    np.testing.assert_array_equal(np.asarray(loaded.memo[0].residual), np.asarray(built.memo[0].residual))
    with pytest.raises(AssertionError, match="built again"):  # μ is part of the key
        search.load_or_build_memo(dataclasses.replace(data, mu=data.mu * 2), 3, top, settings)


def test_proposals_are_valid_neighbours(problem, params):
    """Every state visited is a valid node; each move is to a G_Φ neighbour (level 0, from a
    random start, with test_jit_equals_eager's compiled step: Q's accuracy plays no part here)."""
    data = problem.data
    units = np.random.default_rng(2).integers(0, int(data.size[0]), problem.num_fingers)
    state = search.State(jnp.asarray(units, jnp.int32), *map(jnp.float32, _parts_oracle(problem, params)(0, units)))
    step = _jitted("step", level=0, settings=FEW_MIN_NORM)
    ns, nc = np.asarray(data.nbr_start[0]), np.asarray(data.nbr_count[0])
    prev = np.asarray(state.units)
    moves = 0
    for k in jax.random.split(jax.random.PRNGKey(2), 60):
        state, _ = step(k, state, data, params)
        cur = np.asarray(state.units)
        assert np.all((cur >= 0) & (cur < int(data.size[0])))
        moved = np.flatnonzero(cur != prev)
        assert len(moved) <= 1
        for f in moved:
            assert ns[prev[f]] <= cur[f] < ns[prev[f]] + nc[prev[f]]
            assert problem.hierarchy.neighbours(0, int(prev[f])).tolist().count(int(cur[f])) == 1
        moves += len(moved)
        prev = cur
    assert moves > 0


def test_acceptance_limits(problem):
    """ζ -> 0 is hill climbing (θ never falls); large ζ is a random walk (accepts about half)."""
    data = problem.data
    keys = jax.random.split(jax.random.PRNGKey(5), CHAINS)
    settings = SETTINGS
    cold = search.Params.default(zeta=1e-7)
    _, info = search.run_chains(keys, data, cold, settings, problem.num_fingers)
    theta = np.asarray(info.theta)
    per_level = theta.reshape(len(keys), data.num_levels, settings.max_iter)
    assert np.all(np.diff(per_level, axis=2) >= -1e-7)
    hot = search.Params.default(zeta=1e4)
    _, info = search.run_chains(keys, data, hot, settings, problem.num_fingers)
    rate = float(np.mean(np.asarray(info.accepted)))
    assert 0.45 < rate < 0.55, rate  # sigmoid(~0) = 1/2


def test_jit_equals_eager(problem, params):
    """Un-jitted equals jitted, on one refinement step from a state that is not force closed,
    so the bound-gated min-norm part runs (a whole eager chain takes minutes, and so do 16
    eager Wolfe cycles: 2 of them here).  The vmapped kernel against chains run one by one is
    test_kernel_matches_sequential_reference."""
    from fsjax import quality

    data = problem.data
    rng = np.random.default_rng(11)
    pos, nrm = np.asarray(data.positions[0], np.float64), np.asarray(data.normals[0], np.float64)
    args = dict(center=np.asarray(data.center, np.float64), mu=float(data.mu), radius=float(data.torque_scale))
    for _ in range(50):  # a random level-0 triple that is not force closed (most are not)
        units = rng.integers(0, int(data.size[0]), problem.num_fingers)
        q = float(quality.l1_quality_exact(pos[units][None], nrm[units][None], **args)[0])
        if q < 0:
            break
    assert q < 0
    state = search.State(jnp.asarray(units, jnp.int32), *map(jnp.float32, _parts_oracle(problem, params)(0, units)))
    key = jax.random.PRNGKey(9)
    jitted, _ = _jitted("step", level=0, settings=FEW_MIN_NORM)(key, state, data, params)
    with jax.disable_jit():
        eager, _ = search.step(key, state, data, params, level=0, settings=FEW_MIN_NORM)
    np.testing.assert_array_equal(np.asarray(eager.units), np.asarray(jitted.units))
    np.testing.assert_allclose(float(eager.theta), float(jitted.theta), atol=1e-4)


def test_sweep_is_run_chains_per_params(problem):
    """search.sweep of P values on C keys runs the P x C chains as one call (here the kernel
    test's 16 chains, its compiled program): each value's rows equal run_chains with that
    value shared by every chain, and so do per-chain Params."""
    keys = jax.random.split(jax.random.PRNGKey(4), CHAINS)
    zetas = (1e-3, 1e-1)
    C = CHAINS // len(zetas)
    d = search.Params.default()
    n = len(zetas)
    swept = search.Params(zeta=jnp.asarray(zetas, jnp.float32), alpha=jnp.full(n, d.alpha),
                          residual_threshold=jnp.full(n, d.residual_threshold), beta=jnp.full(n, d.beta))
    out, info = search.sweep(keys[:C], problem.data, swept, SETTINGS, problem.num_fingers)
    programs = search.run_chains.programs()
    assert out.units.shape == (n, C, problem.num_fingers) and info.theta.shape[:2] == (n, C)
    for i, z in enumerate(zetas):
        single, _ = search.run_chains(keys, problem.data, search.Params.default(zeta=z), SETTINGS,
                                      problem.num_fingers)
        np.testing.assert_array_equal(np.asarray(out.units[i]), np.asarray(single.units[:C]))
        np.testing.assert_array_equal(np.asarray(out.theta[i]), np.asarray(single.theta[:C]))
    assert np.any(np.asarray(out.units[0]) != np.asarray(out.units[1]))  # the temperature matters
    mixed = dataclasses.replace(d, zeta=jnp.repeat(jnp.asarray(zetas, jnp.float32), C))
    both, _ = search.run_chains(jnp.tile(keys[:C], (n, 1)), problem.data, mixed, SETTINGS, problem.num_fingers)
    np.testing.assert_array_equal(np.asarray(both.units), np.asarray(out.units).reshape(-1, problem.num_fingers))
    assert search.run_chains.programs() == programs  # one program of 16 chains served them all
    with pytest.raises(ValueError, match="one value per chain"):
        search.run_chains(keys, problem.data, dataclasses.replace(d, zeta=jnp.ones(3)), SETTINGS,
                          problem.num_fingers)
    with pytest.raises(ValueError, match="leading axis"):
        search.sweep(keys, problem.data, d, SETTINGS, problem.num_fingers)


def test_synthesize_final_check_and_restarts(problem, loose):
    params = loose
    batch = search.synthesize(problem, jax.random.PRNGKey(0), CHAINS, params, SETTINGS, max_rounds=3)
    assert len(batch) == CHAINS and batch.positions.shape == (CHAINS, problem.num_fingers, 3)
    assert np.all((batch.rounds >= 1) & (batch.rounds <= 3))
    acc = batch.accepted
    assert acc.any(), "no grasp found on the bunny at r2 in 3 rounds"
    # accepted grasps satisfy the final check: force closed with the margin (the exact
    # reference agrees with the search's Q), residual under the threshold
    assert np.all(batch.quality[acc] > quality.FORCE_CLOSURE_MARGIN)
    exact = quality.l1_quality_exact(batch.positions[acc], batch.normals[acc], center=problem.cloud.centroid,
                                     mu=problem.mu, radius=problem.cloud.radius)
    np.testing.assert_allclose(batch.quality[acc], exact, atol=2e-5)
    assert np.all(batch.residual[acc] <= float(params.residual_threshold))
    # the funnel counts every round's hypotheses, each stage a subset of the one before
    f = batch.stats["funnel"]
    assert f["hypotheses"] == int(batch.rounds.sum()) >= f["force_closed"] >= f["reachable"] >= f["accepted"]
    assert f["accepted"] == int(acc.sum()) and batch.mu == problem.mu
    # without realisation the paper's final check (a)-(c) is the acceptance itself
    p = batch.stats["paper_check"]
    np.testing.assert_array_equal(p["first_round"], np.where(acc, batch.rounds, 0))
    assert p["chains"] == p["stable"] == int(acc.sum()) and p["rounds"] == pytest.approx(batch.rounds[acc].mean())
    # rejected chains used all rounds and carry a reason
    assert np.all(batch.rounds[~acc] == 3) and np.all(batch.reason[~acc] > 0)
    # contacts are the level-0 units, normals inward unit vectors
    pos0 = problem.hierarchy.positions[0] if hasattr(problem.hierarchy, "positions") else None
    if pos0 is not None:
        np.testing.assert_allclose(batch.positions, np.asarray(pos0)[batch.units], atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(batch.normals, axis=-1), 1.0, atol=1e-5)
    # the exact residual and joints belong to the reported manifold sample
    codes = reachability.encode(jnp.asarray(batch.positions, jnp.float32), jnp.asarray(batch.normals, jnp.float32))
    d = np.linalg.norm(np.asarray(codes) - np.asarray(problem.manifold.codes)[batch.sample], axis=-1)
    np.testing.assert_allclose(d, batch.residual, atol=1e-5)


def test_synthesize_realises_in_the_final_check(problem, loose):
    """With a realisation callback an accepted grasp is a realised one; its finger assignment
    reorders the contacts, and the funnel counts each stage (a stand-in for realisation)."""
    seen = []

    def realise(positions, normals):
        n = len(positions)
        seen.append(positions.copy())
        ok, weak = np.arange(n) % 3 == 0, np.arange(n) % 3 == 1
        reason = np.where(ok, Reason.ACCEPTED, np.where(weak, Reason.WEAK, Reason.NON_PAD))
        return dict(ok=ok, reason=reason.astype(np.int8),
                    perm=np.tile([1, 0, 2], (n, 1)), sample=np.full(n, 7, np.int32), joints=np.zeros((n, 4)),
                    residual=np.full(n, 0.001), any_free=np.ones(n, bool), any_clean=ok | weak,
                    any_force_closed=ok | weak, quality=np.where(ok | weak, 0.1, np.nan))

    batch = search.synthesize(problem, jax.random.PRNGKey(0), CHAINS, loose, SETTINGS, max_rounds=3,
                              realise=realise)
    acc = batch.accepted
    assert acc.any() and not acc.all()
    r = batch.realised
    assert np.all(r["force_closed"][acc]) and np.all(r["quality"][acc] == 0.1)
    assert np.all(batch.sample[acc] == 7) and np.all(batch.residual[acc] == 0.001)
    assert np.all(batch.reason[~acc] != Reason.ACCEPTED)
    # the realised assignment swapped fingers 0 and 1: positions and units follow it
    pos0 = np.asarray(problem.data.positions[0], np.float64)
    np.testing.assert_allclose(batch.positions, pos0[batch.units], atol=1e-6)
    planned = np.concatenate(seen)
    assert any(np.allclose(batch.positions[i], p[[1, 0, 2]]) for i in np.flatnonzero(acc) for p in planned)
    f = batch.stats["funnel"]
    assert f["load_bearing"] == f["accepted"] == int(acc.sum()) < f["realised_force_closed"]
    assert f["realised"] == f["realised_force_closed"] and f["collision_free"] == f["reachable"]
    assert np.any(batch.reason[~acc] == Reason.WEAK)
    weak = batch.reason == Reason.WEAK  # force closed and pads only, though bearing too little
    assert np.all(r["force_closed"][weak]) and np.all(r["collision_free"][weak])
    assert not np.any(r["force_closed"][batch.reason == Reason.NON_PAD])
    # enough: no restart once that many chains are accepted
    first = search.synthesize(problem, jax.random.PRNGKey(0), CHAINS, loose, SETTINGS, max_rounds=3,
                              realise=realise, enough=1)
    assert first.stats["rounds_run"] == 1 < batch.stats["rounds_run"] and first.accepted.any()
    assert np.all(first.rounds == 1)
    # the paper's check passes at a chain's first reachable, collision-free hypothesis, so before
    # (or with) its acceptance; here every reachable one is free
    first = batch.stats["paper_check"]["first_round"]
    assert np.all((first[acc] >= 1) & (first[acc] <= batch.rounds[acc]))


def test_synthesize_counts_the_papers_final_check(problem, loose):
    """Rounds to Sec. V-A's check (a)-(c): the first round whose hypothesis' aligned hand is
    collision free, whatever realisation then makes of it."""
    calls = []

    def realise(positions, normals):
        n, free = len(positions), len(calls) > 0  # every aligned hand collides in the first call
        calls.append(n)
        ok = np.full(n, free) & (np.arange(n) % 2 == 0)  # of the free ones, every other realises
        reason = np.where(ok, Reason.ACCEPTED, Reason.NON_PAD if free else Reason.COLLIDING)
        return dict(ok=ok, reason=reason.astype(np.int8), perm=np.tile([0, 1, 2], (n, 1)),
                    sample=np.zeros(n, np.int32), joints=np.zeros((n, 4)), residual=np.zeros(n),
                    any_free=np.full(n, free), any_clean=ok, any_force_closed=ok, quality=np.where(ok, 0.1, np.nan))

    batch = search.synthesize(problem, jax.random.PRNGKey(0), CHAINS, loose, SETTINGS, max_rounds=4,
                              realise=realise)
    p, f, acc = batch.stats["paper_check"], batch.stats["funnel"], batch.accepted
    first, stable = p["first_round"], p["first_stable"]
    assert len(calls) >= 2 and f["collision_free"] == f["reachable"] - calls[0]
    # no chain passes in round 1; of those that pass, some first hypotheses realise, some do not
    assert np.all(first != 1) and p["chains"] == int(np.sum(first > 0)) and acc.any()
    assert p["rounds"] == pytest.approx(first[first > 0].mean()) and p["stable"] == int(stable.sum())
    assert 0 < p["stable"] < p["chains"] and not np.any(stable & (first == 0))
    # a chain accepted in a round passed the check then or earlier; one whose first free
    # hypothesis realised was accepted in that very round
    assert np.all((first[acc] >= 2) & (first[acc] <= batch.rounds[acc]))
    np.testing.assert_array_equal(batch.rounds[stable], first[stable])
    assert np.all(acc[stable])


def test_bad_input(problem, params):
    with pytest.raises(ValueError, match="num_chains"):
        search.synthesize(problem, jax.random.PRNGKey(0), 0, params)
    with pytest.raises(ValueError, match="zeta"):
        search.synthesize(problem, jax.random.PRNGKey(0), 4, search.Params.default(zeta=0.0))
    with pytest.raises(ValueError, match="mu"):
        search.prepare("bunny", radius="r2", mu=-1.0)


def test_no_grasp_found_is_explicit(problem):
    """An impossible residual threshold: nothing passes, and every chain says why."""
    strict = search.Params.default(residual_threshold=-1.0)
    batch = search.synthesize(problem, jax.random.PRNGKey(0), CHAINS, strict, SETTINGS, max_rounds=2)
    assert not batch.accepted.any()
    assert np.all(np.isin(batch.reason, (Reason.UNREACHABLE, Reason.UNSTABLE)))
    assert np.any(batch.reason == Reason.UNREACHABLE)
