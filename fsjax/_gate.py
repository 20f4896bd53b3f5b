"""Work done only where it is needed, also under ``vmap``.

Under ``vmap`` a ``lax.cond`` becomes a select that computes both branches for every lane.
:func:`gated` wraps a per-item function so that its batching rule compacts the lanes that
need it to the front and computes them a chunk at a time in a while loop: a batch where a
quarter of the lanes need it costs about a quarter (plus a fixed number of kernel launches
per chunk).  The search gates Q's min-norm part and the aligned hand's penetration this way.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

# Chunk of the compacted work when the caller names none: 1 / ``chunks`` of the batch, but
# at least CHUNK_MIN lanes, as many kernel launches per chunk make small chunks launch-bound.
CHUNK_MIN = 256


def gated(fn, fill, chunk: int | None = None, chunks: int = 4):
    """``g(consts, xs, need)``: ``fn(consts, xs)`` where ``need``, ``fill`` elsewhere (one item).

    ``fn`` computes one item's outputs (a pytree of arrays) from ``consts`` (shared by every
    item: under vmap they must be unbatched, else the batch falls back to computing every
    lane) and the item's ``xs``.  Its outputs equal the ungated ones up to rounding: the same
    per-item computation runs on the same inputs (XLA may round a differently shaped batch
    differently).  Nested vmaps (chains x candidates, a parameter sweep over those) are
    flattened into one batch first.
    """

    def filled(consts, xs):
        shapes = jax.eval_shape(fn, consts, xs)
        return jax.tree_util.tree_map(lambda s: jnp.full(s.shape, fill, s.dtype), shapes)

    def where_all(consts, xs, need):  # the plain select: every lane computed
        return jax.tree_util.tree_map(lambda v, f: jnp.where(need, v, f), fn(consts, xs), filled(consts, xs))

    @jax.custom_batching.custom_vmap
    def one(consts, xs, need):
        return jax.lax.cond(need, lambda: fn(consts, xs), lambda: filled(consts, xs))

    @jax.custom_batching.custom_vmap
    def flat(consts, xs, need):  # a flat batch (N, ...) of xs and need: the compacted work
        N = need.shape[0]
        T = min(N, chunk if chunk is not None else max(CHUNK_MIN, -(-N // chunks)))
        most = -(-N // T)
        count = jnp.sum(need.astype(jnp.int32))
        order = jnp.nonzero(need, size=most * T, fill_value=N)[0].astype(jnp.int32)
        item = jax.tree_util.tree_map(lambda a: a[0], xs)
        out = jax.tree_util.tree_map(lambda f: jnp.broadcast_to(f, (N,) + f.shape), filled(consts, item))

        def body(carry):
            c, out = carry
            ids = jax.lax.dynamic_slice(order, (c * T,), (T,))
            safe = jnp.minimum(ids, N - 1)
            vals = jax.vmap(fn, in_axes=(None, 0))(consts, jax.tree_util.tree_map(lambda a: a[safe], xs))
            # padding ids (= N) are dropped
            return c + 1, jax.tree_util.tree_map(lambda o, v: o.at[ids].set(v, mode="drop"), out, vals)

        n_chunks = (count + T - 1) // T
        return jax.lax.while_loop(lambda cr: cr[0] < n_chunks, body, (jnp.int32(0), out))[1]

    def _broadcast(axis_size, batched, tree):
        return jax.tree_util.tree_map(
            lambda a, b: a if b else jnp.broadcast_to(a, (axis_size,) + jnp.shape(a)), tree, batched)

    def _any(batched):
        return any(jax.tree_util.tree_leaves(batched))

    def _all_batched(out):
        return jax.tree_util.tree_map(lambda _: True, out)

    @flat.def_vmap
    def flat_rule(axis_size, in_batched, consts, xs, need):  # a vmap over a flat batch: merge the axes
        cb, xb, nb = in_batched
        if _any(cb):
            out = jax.vmap(jax.vmap(where_all, in_axes=(None, 0, 0)))(
                _broadcast(axis_size, cb, consts), _broadcast(axis_size, xb, xs), _broadcast(axis_size, nb, need))
            return out, _all_batched(out)
        xs, need = _broadcast(axis_size, xb, xs), _broadcast(axis_size, nb, need)
        merged = jax.tree_util.tree_map(lambda a: a.reshape((-1,) + a.shape[2:]), (xs, need))
        out = flat(consts, *merged)
        out = jax.tree_util.tree_map(lambda a: a.reshape((axis_size, -1) + a.shape[1:]), out)
        return out, _all_batched(out)

    @one.def_vmap
    def one_rule(axis_size, in_batched, consts, xs, need):
        cb, xb, nb = in_batched
        if _any(cb):
            out = jax.vmap(where_all)(_broadcast(axis_size, cb, consts), _broadcast(axis_size, xb, xs),
                                      _broadcast(axis_size, nb, need))
        else:
            out = flat(consts, _broadcast(axis_size, xb, xs), _broadcast(axis_size, nb, need))
        return out, _all_batched(out)

    return one
