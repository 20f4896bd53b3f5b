"""fsjax._gate.gated: the work done only where needed equals the plain select, however batched."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from fsjax._gate import gated


def _fn(consts, xs):
    """A pytree in and out, with a loop, as the gated parts of the search have."""
    scale, shift = consts
    a, b = xs
    v = jax.lax.fori_loop(0, 5, lambda i, v: jnp.sin(v) * scale + shift, a @ b)
    return {"value": v, "vec": b * v}


def _want(consts, xs, need):
    out = jax.vmap(_fn, in_axes=(None, 0))(consts, xs)
    return {"value": np.where(need, out["value"], -1.0), "vec": np.where(need[:, None], out["vec"], -1.0)}


def _data(n, seed=0):
    rng = np.random.default_rng(seed)
    a = jnp.asarray(rng.normal(size=(n, 3)), jnp.float32)
    b = jnp.asarray(rng.normal(size=(n, 3)), jnp.float32)
    need = jnp.asarray(rng.random(n) < 0.3)
    return (jnp.float32(1.5), jnp.float32(0.25)), (a, b), need


def test_gated_equals_select_flat_and_nested():
    g = gated(_fn, -1.0, chunk=16)  # 600 lanes, about 180 needed: 12 chunks of 16
    consts, xs, need = _data(600)
    want = _want(consts, xs, np.asarray(need))
    got = jax.jit(jax.vmap(g, in_axes=(None, 0, 0)))(consts, xs, need)
    for k in want:
        np.testing.assert_allclose(np.asarray(got[k]), want[k], rtol=0, atol=1e-6)
    nested = jax.jit(jax.vmap(jax.vmap(g, in_axes=(None, 0, 0)), in_axes=(None, 0, 0)))
    shaped = jax.tree_util.tree_map(lambda a: a.reshape((20, 30) + a.shape[1:]), (xs, need))
    got2 = nested(consts, *shaped)
    for k in want:
        np.testing.assert_allclose(np.asarray(got2[k]).reshape(want[k].shape), want[k], rtol=0, atol=1e-6)


def test_gated_without_vmap_and_with_batched_consts():
    """One item runs its cond; consts that vary over the batch (a sweep) fall back to computing
    every lane, with the same values."""
    g = gated(_fn, -1.0)
    consts, xs, need = _data(64, seed=1)
    one = g(consts, jax.tree_util.tree_map(lambda a: a[3], xs), need[3])
    want = _want(consts, xs, np.asarray(need))
    np.testing.assert_allclose(float(one["value"]), want["value"][3], rtol=0, atol=1e-6)
    scales = jnp.linspace(0.5, 2.0, 64, dtype=jnp.float32)
    got = jax.jit(jax.vmap(g, in_axes=((0, None), 0, 0)))((scales, consts[1]), xs, need)
    for i in (0, 17, 63):
        w = _want((scales[i], consts[1]), jax.tree_util.tree_map(lambda a: a[i:i + 1], xs), np.asarray(need[i:i + 1]))
        np.testing.assert_allclose(float(got["value"][i]), w["value"][0], rtol=0, atol=1e-6)
    assert np.all(np.asarray(got["value"])[~np.asarray(need)] == -1.0)
