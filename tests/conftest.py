"""Shared fixtures. Randomness is seeded; no test reads ../shared/data."""

from __future__ import annotations

import numpy as np
import pytest


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)
