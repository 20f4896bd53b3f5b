"""Where fsjax keeps what it builds once: manifolds, collision models, compiled kernels."""

from __future__ import annotations

import hashlib
import json
import os
import re
from pathlib import Path

import numpy as np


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
    # every compile: a fresh process otherwise recompiles ~100 small host-side ops (~3 s on a CPU)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
    return path


def code_digest(*modules: str) -> str:
    """A short hash of the source of fsjax modules or packages (names like "quality"): cached
    results that those modules compute are keyed by it, so that a change to the code rebuilds them."""
    h = hashlib.sha256()
    here = Path(__file__).resolve().parent
    for name in modules:
        module = here / f"{name}.py"
        for path in [module] if module.exists() else sorted((here / name).glob("*.py")):
            h.update(path.read_bytes())
    return h.hexdigest()[:16]


def atomic_savez(path: Path, **arrays) -> None:
    """``np.savez`` to ``path`` through a temporary file: parallel processes never read a partial one."""
    tmp = path.with_name(f"{path.stem}.{os.getpid()}.tmp.npz")
    np.savez(tmp, **arrays)
    os.replace(tmp, path)


def array_digest(*arrays) -> str:
    """A short hash of arrays' shapes, dtypes and bytes."""
    h = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(np.asarray(a))
        h.update(f"{a.shape}{a.dtype}".encode())
        h.update(a.tobytes())
    return h.hexdigest()[:16]


def all_code_digest() -> str:
    """:func:`code_digest` of every fsjax module, computed once per process."""
    global _ALL_CODE
    if _ALL_CODE is None:
        here = Path(__file__).resolve().parent
        _ALL_CODE = code_digest(*sorted(p.stem for p in here.glob("*.py")),
                                *sorted(p.parent.name for p in here.glob("*/__init__.py")))
    return _ALL_CODE


_ALL_CODE = None


class PersistentJit:
    """``jax.jit(fn)`` whose traced program also persists across processes (``jax.export``).

    JAX's compilation cache skips the compile in a fresh process but not the Python tracing
    and lowering, which for the search kernel takes longer than running it.  A top-level call
    saves the exported (traced and lowered) program under the cache folder, keyed by the code
    of every fsjax module, ``identity``, the static arguments and the arguments' shapes and
    dtypes; a later process loads it and only lowers a call to it, whose compile the
    compilation cache then serves.  The program is exported for one device; called with
    inputs spread over several (a mesh of ``fsjax._batch``), the compiler partitions it as it
    would the traced function, so a process on several devices skips the tracing too.
    Calls under a trace (vmap, grad, an enclosing jit) or without the ``flatbuffers`` package
    that serialisation needs run the plain ``jax.jit``, the same program; so does every call
    with ``FSJAX_EXPORT=0`` in the environment.

    Args:
        fn: the function to compile.
        name: a stable name for the cache files.
        static_argnames: ``fn``'s static arguments, as for ``jax.jit``; they must have a
            ``repr`` that identifies them (frozen dataclasses, numbers, tuples).
        identity: a string naming what ``fn`` closes over (arrays captured as constants),
            for functions built at run time.
    """

    def __init__(self, fn, name: str, static_argnames=(), identity: str = ""):
        import functools
        import inspect

        import jax

        self._fn = fn
        self._name = name
        self._static = tuple(static_argnames)
        self._identity = identity
        self._signature = inspect.signature(fn)
        self._jit = jax.jit(fn, static_argnames=self._static)
        self._loaded: dict = {}
        functools.update_wrapper(self, fn)

    def lower(self, *args, **kwargs):
        return self._jit.lower(*args, **kwargs)

    def programs(self) -> int:
        """How many programs this function holds: signatures exported or loaded, and those
        the plain jit traced."""
        return sum(call is not None for call, _ in self._loaded.values()) + self.traced()

    def traced(self) -> int:
        """How many programs the plain jit traced in this process (none were loaded for them)."""
        return self._jit._cache_size()

    def __call__(self, *args, **kwargs):
        import warnings

        import jax

        bound = self._signature.bind(*args, **kwargs)
        bound.apply_defaults()
        static = {k: v for k, v in bound.arguments.items() if k in self._static}
        dynamic = {k: v for k, v in bound.arguments.items() if k not in self._static}
        leaves, in_tree = jax.tree_util.tree_flatten(dynamic)
        if not _exportable(leaves):
            return self._jit(*args, **kwargs)
        avals = [(tuple(np.shape(x)), str(x.dtype if hasattr(x, "dtype") else np.result_type(x)),
                  bool(getattr(x, "weak_type", False))) for x in leaves]
        tree = _tree_key(in_tree)
        if tree is None:  # static data whose content the key cannot name
            return self._jit(*args, **kwargs)
        key = cache_key(name=self._name, code=all_code_digest(), identity=self._identity,
                        static=repr(sorted(static.items())), tree=tree, avals=avals,
                        backend=jax.default_backend(), jax=jax.__version__)
        if key not in self._loaded:
            self._loaded[key] = self._load_or_export(key, static, in_tree, leaves)
        call, out_tree = self._loaded[key]
        if call is None:  # export failed for this signature: the plain jit serves it
            out = self._jit(*args, **kwargs)  # raises the caller's own error, if that was it
            if out_tree is not None:
                warnings.warn(f"fsjax: {self._name} is not exported, it is traced in every process ({out_tree})")
                self._loaded[key] = (None, None)
            return out
        return jax.tree_util.tree_unflatten(out_tree, call(*leaves))

    def _load_or_export(self, key, static, in_tree, leaves):
        import inspect
        import pickle
        import warnings

        import jax

        path = cache_dir("export") / f"{self._name}-{key}.pkl"
        if path.exists():
            try:
                blob, out_tree = pickle.loads(path.read_bytes())
                return jax.jit(jax.export.deserialize(bytearray(blob)).call), out_tree
            except Exception as error:  # a stale or partial file: export it again
                warnings.warn(f"fsjax: re-exporting {self._name} ({type(error).__name__}: {error})")
        box = {}

        def flat(*flat_leaves):
            arguments = dict(jax.tree_util.tree_unflatten(in_tree, list(flat_leaves)), **static)
            ordered = {k: arguments[k] for k in self._signature.parameters if k in arguments}
            bound = inspect.BoundArguments(self._signature, ordered)
            out = self._fn(*bound.args, **bound.kwargs)
            out_leaves, box["tree"] = jax.tree_util.tree_flatten(out)
            return out_leaves

        # abstract arguments: the program is exported for one device whatever the inputs' sharding
        specs = [jax.ShapeDtypeStruct(a.shape, a.dtype, weak_type=a.weak_type) for a in map(jax.typeof, leaves)]
        try:
            exported = jax.export.export(jax.jit(flat))(*specs)
            blob = exported.serialize()
        except Exception as error:  # the failure, to report once the plain jit has run
            return None, f"{type(error).__name__}: {error}"
        tmp = path.with_suffix(f".{os.getpid()}.tmp")
        tmp.write_bytes(pickle.dumps((bytes(blob), box["tree"])))
        tmp.replace(path)  # atomic: a concurrent process reads the old file or the new one
        return jax.jit(exported.call), box["tree"]


_ADDRESS = re.compile(r" at 0x[0-9a-fA-F]+")


def _tree_key(treedef) -> str | None:
    """A key of a pytree's structure that is the same in every process: its text, with the
    NumPy arrays held as static data (MJX's models keep some) named by their bytes rather than
    their address.  None when other static objects print only their address."""
    arrays, opaque = [], []

    def walk(node):
        data = node.node_data()
        if data is not None:
            for x in (data[1] if isinstance(data[1], (tuple, list)) else (data[1],)):
                a = x if isinstance(x, np.ndarray) else getattr(x, "array", None)
                if isinstance(a, np.ndarray):
                    arrays.append(a)
                elif _ADDRESS.search(repr(x)):
                    opaque.append(x)
        for child in node.children():
            walk(child)

    walk(treedef)
    text = str(treedef)
    if opaque or len(_ADDRESS.findall(text)) != len(arrays):
        return None
    return _ADDRESS.sub("", text) + array_digest(*arrays)


def _exportable(leaves) -> bool:
    """Concrete arrays, and serialisation available."""
    import jax

    if not _HAVE_FLATBUFFERS or os.environ.get("FSJAX_EXPORT", "1") == "0":
        return False
    return not any(isinstance(x, jax.core.Tracer) for x in leaves)


def persistent_jit(fn=None, *, name: str | None = None, static_argnames=(), identity: str = ""):
    """:class:`PersistentJit` as a decorator (``@persistent_jit(static_argnames=...)``) or call."""
    def wrap(f):
        return PersistentJit(f, name or f"{f.__module__.rsplit('.', 1)[-1]}.{f.__qualname__}",
                             static_argnames, identity)
    return wrap if fn is None else wrap(fn)


try:
    import flatbuffers  # noqa: F401  (jax.export's serialisation needs it)

    _HAVE_FLATBUFFERS = True
except ImportError:
    _HAVE_FLATBUFFERS = False
