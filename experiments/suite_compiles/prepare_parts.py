"""Where the tests' problem (``search.prepare("bunny", radius="r2")`` on the 20,000-sample test
manifold) spends its time from an empty cache: the wall time of each building step.

    FSJAX_CACHE_DIR=/tmp/prepare_parts JAX_PLATFORMS=cpu \
        XLA_FLAGS="--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true" \
        python experiments/suite_compiles/prepare_parts.py     # FSJAX_CACHE_DIR must be empty

``load_or_build_memo`` includes ``build_memo`` and waits for its results (JAX dispatches them
asynchronously), so its time beyond ``build_memo``'s is the tables' computation.
"""

import functools
import time

from fsjax import reachability, search
from fsjax._cache import enable_compilation_cache


def timed(module, name):
    f = getattr(module, name)

    @functools.wraps(f)
    def g(*args, **kwargs):
        t = time.perf_counter()
        out = f(*args, **kwargs)
        print(f"  {module.__name__}.{name}: {time.perf_counter() - t:.1f} s", flush=True)
        return out

    setattr(module, name, g)


def main():
    enable_compilation_cache()
    for name in ("sample_manifold", "build_distance_field", "build_partition", "_load_or_build"):
        timed(reachability, name)
    for name in ("build_memo", "load_or_build_memo"):
        timed(search, name)
    t = time.perf_counter()
    search.prepare("bunny", radius="r2", manifold_settings=reachability.ReachabilitySettings(num_samples=20_000))
    print(f"prepare: {time.perf_counter() - t:.1f} s")


if __name__ == "__main__":
    main()
