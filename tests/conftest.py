"""Shared fixtures: small sizes so the suite runs in minutes on a 2-core CPU."""

from __future__ import annotations

import os

import pytest

# Keep the persistent caches of a test run out of the user's cache folder.
os.environ.setdefault("FSJAX_CACHE_DIR", os.path.join(os.path.dirname(__file__), "..", ".cache", "test"))
# The suite is mostly XLA compiles of small shapes: skip the costly LLVM passes (about 20 %
# less compile time, measured on test_contact_tables_path_equals_direct; results within the
# tests' tolerances).  Set XLA_FLAGS to override.
os.environ.setdefault("XLA_FLAGS", "--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true")


# Files in the order the xdist workers should take them, the longest first (measured on the
# 2-core CPU): with `--dist loadfile` a worker takes its next file when two of its tests are
# left, so a long file taken last (the sharding test's subprocess) leaves the other worker idle
# at the end.  A file that loads another's compiled programs comes after it has finished on the
# other worker, else both compile them: the sharding job after the realisation file (its MJX
# kernel) and the search file (in the first worker), the notebooks after the CLI's exports.
# The Makefile passes --no-loadscope-reorder, which keeps this order (xdist would otherwise sort
# the files by their number of tests).  Files not named follow in their own order.
LONGEST_FIRST = ("test_search.py", "test_realisation.py", "test_quality.py", "test_sharding.py",
                 "test_reachability.py", "test_cli.py", "test_hand.py", "test_cache.py", "test_notebooks.py")


def pytest_collection_modifyitems(session, config, items):
    def rank(item):
        name = item.path.name
        return LONGEST_FIRST.index(name) if name in LONGEST_FIRST else len(LONGEST_FIRST)

    items.sort(key=rank)  # stable: a file's tests keep their order


def pytest_configure(config):
    # The persistent compilation cache: the two worker processes (and tests that jit the same
    # computation under another wrapper) compile each executable once.
    from fsjax._cache import enable_compilation_cache

    enable_compilation_cache()


@pytest.fixture(scope="session")
def small_manifold_settings():
    """A reachability manifold small enough to build in seconds (the default is far larger)."""
    from fsjax.reachability import ReachabilitySettings

    return ReachabilitySettings(num_samples=20_000)
