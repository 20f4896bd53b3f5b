"""The persistent caches: a kernel's exported program reused by a fresh process."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]

# A kernel with the features the library's kernels have: a pytree dataclass in, a NamedTuple
# out, a static settings argument between dynamic ones, a closed-over numpy constant.
_JOB = r'''
import dataclasses, json, sys
from typing import NamedTuple
import jax, jax.numpy as jnp, numpy as np
from fsjax import _cache

@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Data:
    a: jax.Array
    b: jax.Array

class Out(NamedTuple):
    total: jax.Array
    scaled: jax.Array

@dataclasses.dataclass(frozen=True)
class Settings:
    power: int = 2

TABLE = np.linspace(0.0, 1.0, 5, dtype=np.float32)

def kernel(x, settings, data, scale=1.5):
    y = (x ** settings.power) @ data.a + data.b
    return Out(jnp.sum(y) + jnp.sum(TABLE), y * scale)

k = _cache.persistent_jit(kernel, name="test.kernel", static_argnames=("settings",))
x = jnp.arange(6.0, dtype=jnp.float32).reshape(2, 3)
data = Data(jnp.ones((3, 4), jnp.float32), jnp.arange(4.0, dtype=jnp.float32))
out = k(x, Settings(3), data, scale=jnp.float32(0.5))
ref = jax.jit(kernel, static_argnames="settings")(x, Settings(3), data, scale=jnp.float32(0.5))
vm = jax.vmap(lambda xi: k(xi[None], Settings(3), data).total)(x)  # under a trace: the plain jit
files = sorted(p.name for p in _cache.cache_dir("export").glob("test.kernel-*.pkl"))
print(json.dumps(dict(type=type(out).__name__, total=float(out.total), scaled=np.asarray(out.scaled).tolist(),
                      ref_total=float(ref.total), ref_scaled=np.asarray(ref.scaled).tolist(),
                      vmapped=np.asarray(vm).tolist(), files=files)))
'''


def _run(cache: Path, **env) -> dict:
    env = dict(os.environ, FSJAX_CACHE_DIR=str(cache), PYTHONPATH=str(ROOT), JAX_PLATFORMS="cpu", **env)
    out = subprocess.run([sys.executable, "-c", _JOB], env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_exported_kernel_is_saved_then_loaded_by_a_fresh_process(tmp_path):
    pytest.importorskip("flatbuffers")
    first = _run(tmp_path)
    assert len(first["files"]) == 1  # exported once, by the top-level call only
    path = tmp_path / "export" / first["files"][0]
    stamp = path.stat().st_mtime_ns
    second = _run(tmp_path)
    assert second["files"] == first["files"] and path.stat().st_mtime_ns == stamp  # loaded, not rewritten
    for r in (first, second):
        assert r["type"] == "Out"
        assert r["total"] == r["ref_total"] and r["scaled"] == r["ref_scaled"]  # the same program
        np.testing.assert_allclose(r["vmapped"], np.sum(np.asarray(r["ref_scaled"]) * 2, axis=1)
                                   + np.linspace(0, 1, 5).sum(), rtol=1e-6)


def test_export_switched_off_and_a_corrupt_file_is_replaced(tmp_path):
    pytest.importorskip("flatbuffers")
    off = _run(tmp_path, FSJAX_EXPORT="0")
    assert off["files"] == [] and off["total"] == off["ref_total"]
    first = _run(tmp_path)
    path = tmp_path / "export" / first["files"][0]
    path.write_bytes(b"not a pickle")
    again = _run(tmp_path)  # warns, exports again, same result
    assert again["total"] == first["total"] and path.read_bytes() != b"not a pickle"


class _Wrapped:
    """A NumPy array held as a pytree's static data, as MJX's models hold some."""

    def __init__(self, array):
        self.array = np.asarray(array)

    def __hash__(self):
        return hash(self.array.tobytes())

    def __eq__(self, other):
        return isinstance(other, _Wrapped) and np.array_equal(self.array, other.array)


class _Model(NamedTuple):
    x: object
    table: _Wrapped


def _register_model():
    import jax

    jax.tree_util.register_pytree_node(_Model, lambda m: ((m.x,), (m.table,)), lambda aux, ch: _Model(ch[0], aux[0]))


_register_model()


def test_tree_key_names_static_arrays_by_content_not_address():
    import jax

    from fsjax import _cache

    key = lambda table: _cache._tree_key(jax.tree_util.tree_structure(_Model(np.zeros(2), _Wrapped(table))))
    a, b, c = key([1, 2, 3]), key([1, 2, 3]), key([1, 2, 4])
    assert a is not None and "0x" not in a
    assert a == b and a != c  # two objects of one content share a key; another content does not

    class Opaque:  # static data that prints only its address: no key, the plain jit serves it
        def __hash__(self):
            return 0

        def __eq__(self, other):
            return isinstance(other, Opaque)

    assert _cache._tree_key(jax.tree_util.tree_structure(_Model(np.zeros(2), Opaque()))) is None
