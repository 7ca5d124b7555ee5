"""Shared test fixtures.

``rng``: a NumPy generator seeded from the test's own id, so a test draws the same numbers whichever tests run
before it, in whatever order (a module-level generator would hand each test what the previous ones left)."""

from __future__ import annotations

import zlib

import numpy as np
import pytest


@pytest.fixture
def rng(request) -> np.random.Generator:
    """A generator seeded by the test's node id (file, name and parameters): reproducible per test."""
    return np.random.default_rng(zlib.crc32(request.node.nodeid.encode()))
