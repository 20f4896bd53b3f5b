"""Shared fixtures: small sizes so the suite runs in minutes on a 2-core CPU."""

from __future__ import annotations

import os

import pytest

# Keep the persistent caches of a test run out of the user's cache folder.
os.environ.setdefault("FSJAX_CACHE_DIR", os.path.join(os.path.dirname(__file__), "..", ".cache", "test"))


@pytest.fixture(scope="session")
def small_manifold_settings():
    """A reachability manifold small enough to build in seconds (the default is far larger)."""
    from fsjax.reachability import ReachabilitySettings

    return ReachabilitySettings(num_samples=20_000)
