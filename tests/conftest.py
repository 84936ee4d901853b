"""Shared test settings: float64 everywhere (set at import time, before any array exists)."""

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402
import pytest  # noqa: E402


@pytest.fixture
def rng():
    """A fresh seeded numpy generator per test."""
    return np.random.default_rng(20240607)


@pytest.fixture
def strict_promotion():
    """Opt-in strict dtype promotion (``jax.numpy_dtype_promotion("strict")``) for a test."""
    with jax.numpy_dtype_promotion("strict"):
        yield
