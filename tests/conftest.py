"""Shared test settings: float64 everywhere (set at import time, before any array exists),
and XLA's backend optimisation level 0. The suite's time is mostly compilation of many small
programs, which level 0 makes about 30 % cheaper; results stay IEEE-exact (no fast math), so
every test, the comparisons of two runs included, checks the same arithmetic."""

import os

if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (
        os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0"
    ).strip()

import jax  # noqa: E402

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
