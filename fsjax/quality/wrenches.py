"""Contact wrenches (module docstring of :mod:`fsjax.quality`): the tangent frame, the E-edge
friction cone's primitive wrenches w_kj in JAX and as a float64 numpy twin, the certificates of
degenerate hulls, and the host-side checks of contact inputs.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np


def tangent_frame(normals: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Orthonormal tangents (t1, t2) of unit normals (..., 3), branch-free.

    The frame of Duff et al. (2017, "Building an orthonormal basis, revisited"), with
    s = sign(n_z) (+1 at n_z = 0): t1 = (1 - s n_x^2/(s+n_z), -s n_x n_y/(s+n_z), -s n_x),
    t2 = (-n_x n_y/(s+n_z), s - n_y^2/(s+n_z), -n_y).  (n, t1, t2) is right-handed.
    """
    nx, ny, nz = normals[..., 0], normals[..., 1], normals[..., 2]
    s = jnp.where(nz >= 0, 1.0, -1.0).astype(normals.dtype)
    a = -1.0 / (s + nz)
    b = nx * ny * a
    t1 = jnp.stack([1.0 + s * nx * nx * a, s * b, -s * nx], axis=-1)
    t2 = jnp.stack([b, s + ny * ny * a, -ny], axis=-1)
    return t1, t2


def _tangent_frame_np(normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """float64 numpy twin of :func:`tangent_frame` (same formula)."""
    nx, ny, nz = normals[..., 0], normals[..., 1], normals[..., 2]
    s = np.where(nz >= 0, 1.0, -1.0)
    a = -1.0 / (s + nz)
    b = nx * ny * a
    t1 = np.stack([1.0 + s * nx * nx * a, s * b, -s * nx], axis=-1)
    t2 = np.stack([b, s + ny * ny * a, -ny], axis=-1)
    return t1, t2


def cone_wrenches(positions, normals, center, mu, radius, num_edges: int = 8) -> jax.Array:
    """Primitive wrenches w_kj = [f_kj, (p_k - c) × f_kj / ρ] (module docstring), JAX.

    Args:
        positions: (..., K, 3) contact points.
        normals: (..., K, 3) inward normals (normalised here).
        center: (3,) (or broadcastable (..., 1, 3)) centre of mass c.
        mu: friction coefficient μ >= 0 (scalar, may be traced).
        radius: torque scale ρ > 0 (scalar, may be traced).
        num_edges: E, static.

    Returns:
        (..., K*E, 6) wrenches, contact-major (row k*E + j is w_kj).
    """
    n = normals / jnp.linalg.norm(normals, axis=-1, keepdims=True)
    t1, t2 = tangent_frame(n)
    ang = 2.0 * math.pi * np.arange(num_edges) / num_edges
    cos = jnp.asarray(np.cos(ang), n.dtype)
    sin = jnp.asarray(np.sin(ang), n.dtype)
    mu = jnp.asarray(mu, n.dtype)
    f = n[..., None, :] + mu * (cos[:, None] * t1[..., None, :] + sin[:, None] * t2[..., None, :])
    r = (positions - jnp.asarray(center, n.dtype))[..., None, :]  # (..., K, 1, 3)
    tau = jnp.cross(jnp.broadcast_to(r, f.shape), f) / jnp.asarray(radius, n.dtype)
    w = jnp.concatenate([f, tau], axis=-1)  # (..., K, E, 6)
    return w.reshape(w.shape[:-3] + (w.shape[-3] * num_edges, 6))


def cone_wrenches_np(positions, normals, center, mu, radius, num_edges: int = 8) -> np.ndarray:
    """float64 numpy twin of :func:`cone_wrenches`: (..., K*E, 6)."""
    positions = np.asarray(positions, np.float64)
    n = np.asarray(normals, np.float64)
    n = n / np.linalg.norm(n, axis=-1, keepdims=True)
    t1, t2 = _tangent_frame_np(n)
    ang = 2.0 * math.pi * np.arange(num_edges) / num_edges
    f = n[..., None, :] + mu * (
        np.cos(ang)[:, None] * t1[..., None, :] + np.sin(ang)[:, None] * t2[..., None, :]
    )
    r = (positions - np.asarray(center, np.float64))[..., None, :]
    tau = np.cross(np.broadcast_to(r, f.shape), f) / float(radius)
    w = np.concatenate([f, tau], axis=-1)
    return w.reshape(w.shape[:-3] + (w.shape[-3] * num_edges, 6))


def _wrenches_and_levers(positions, normals, center, mu, radius, num_edges: int):
    """:func:`cone_wrenches` (..., K*E, 6) and the levers (p_k - c)/ρ (..., K, 3) of contacts,
    in the positions' float dtype (float32 for integer positions)."""
    positions = jnp.asarray(positions)
    dtype = positions.dtype if jnp.issubdtype(positions.dtype, jnp.floating) else jnp.float32
    positions = positions.astype(dtype)
    w = cone_wrenches(positions, jnp.asarray(normals, dtype), center, mu, radius, num_edges)
    levers = (positions - jnp.asarray(center, dtype)) / jnp.asarray(radius, dtype)
    return w, levers


def _unit(v: jax.Array) -> jax.Array:
    """v / |v|, or e_0 where v is (nearly) zero."""
    nv = jnp.linalg.norm(v)
    safe = nv > 1e-30
    return jnp.where(safe, v / jnp.where(safe, nv, 1.0), jnp.zeros_like(v).at[0].set(1.0))



def _pair_normals(levers: jax.Array) -> jax.Array:
    """(P, 6) unit normals of the linear 5-spaces holding the wrenches of two contacts.

    Contacts k, k' with levers r_k = (p_k - c)/ρ: every w = [f, r × f] of either is
    orthogonal to ν = [r_k × d, d], d = r_k - r_k'.  ±ν are the directions of the (3, 3, 0)
    hyperplanes through the origin; they certify Q <= 0 for K = 2 (h(±ν) = 0) and for
    coincident or collinear contact sets, where the min-norm point sits at the origin.
    """
    K = levers.shape[0]
    nus = []
    for k in range(K):
        for k2 in range(k + 1, K):
            d = levers[k] - levers[k2]
            nu = _unit(jnp.concatenate([jnp.cross(levers[k], d), d]))
            nus += [nu, -nu]
    return jnp.stack(nus)


def _pair_bound(W: jax.Array, levers: jax.Array) -> jax.Array:
    """The least h(u) = max_i <u, w_i> over the :func:`_pair_normals` of ``levers`` (K, 3)."""
    nus = _pair_normals(levers)
    return jnp.min(jnp.max(jnp.sum(nus[:, None, :] * W[None, :, :], -1), axis=1))


def _validate(positions, normals, center, mu, radius, num_edges):
    """Host-side checks shared by :func:`l1_quality` and :func:`l1_quality_exact`."""
    for name, value in (("positions", positions), ("normals", normals), ("center", center),
                        ("mu", mu), ("radius", radius)):
        if isinstance(value, jax.core.Tracer):
            raise ValueError(
                f"l1_quality: {name} is a JAX tracer; inside jit call l1_quality_unchecked"
            )
    p = np.asarray(positions, np.float64)
    n = np.asarray(normals, np.float64)
    c = np.asarray(center, np.float64)
    if p.ndim < 2 or p.shape[-1] != 3:
        raise ValueError(f"positions must have shape (..., K, 3), got {p.shape}")
    if n.shape != p.shape:
        raise ValueError(f"normals shape {n.shape} does not match positions shape {p.shape}")
    if p.shape[-2] < 2:
        raise ValueError(f"need K >= 2 contacts, got K = {p.shape[-2]}")
    if c.shape != (3,):
        raise ValueError(f"center must have shape (3,), got {c.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError("positions contain NaN or inf")
    if not np.all(np.isfinite(c)):
        raise ValueError("center contains NaN or inf")
    if not np.all(np.isfinite(n)):
        raise ValueError("normals contain NaN or inf")
    norms = np.linalg.norm(n, axis=-1)
    if np.any(norms < 1e-6):
        raise ValueError(f"{int(np.sum(norms < 1e-6))} normal(s) have (near) zero length")
    if np.ndim(mu) != 0 or not np.isfinite(mu) or mu < 0:
        raise ValueError(f"mu must be a finite scalar >= 0, got {mu!r}")
    if np.ndim(radius) != 0 or not np.isfinite(radius) or radius <= 0:
        raise ValueError(f"radius (torque scale ρ) must be a finite scalar > 0, got {radius!r}")
    if not isinstance(num_edges, (int, np.integer)) or num_edges < 3:
        raise ValueError(f"num_edges must be an int >= 3, got {num_edges!r}")
    return p, n, c, float(mu), float(radius), int(num_edges)

