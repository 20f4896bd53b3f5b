"""Where fsjax keeps what it builds once: manifolds, collision models, compiled kernels."""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path


def cache_dir(*parts: str) -> Path:
    """The user cache folder (``$FSJAX_CACHE_DIR`` or ``~/.cache/fsjax``), created on demand."""
    root = Path(os.environ.get("FSJAX_CACHE_DIR", Path.home() / ".cache" / "fsjax"))
    path = root.joinpath(*parts)
    path.mkdir(parents=True, exist_ok=True)
    return path


def cache_key(**fields) -> str:
    """A short, stable hash of JSON-serialisable settings, used to name cache files."""
    blob = json.dumps(fields, sort_keys=True, default=str).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


def enable_compilation_cache() -> Path:
    """Turn on JAX's persistent compilation cache so a second run skips the compile."""
    import jax

    path = cache_dir("jax")
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
    return path


def code_digest(*modules: str) -> str:
    """A short hash of the source of fsjax modules (names like "quality"): cached results that
    those modules compute are keyed by it, so that a change to the code rebuilds them."""
    h = hashlib.sha256()
    here = Path(__file__).resolve().parent
    for name in modules:
        h.update((here / f"{name}.py").read_bytes())
    return h.hexdigest()[:16]


def array_digest(*arrays) -> str:
    """A short hash of arrays' shapes, dtypes and bytes."""
    import numpy as np

    h = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(np.asarray(a))
        h.update(f"{a.shape}{a.dtype}".encode())
        h.update(a.tobytes())
    return h.hexdigest()[:16]

