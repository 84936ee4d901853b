"""Shared test settings: float64 everywhere (set at import time, before any array exists),
and one persistent compilation cache per test session, shared by the pytest-xdist workers
(and the subprocesses tests start), so that a program compiled by one module is loaded, not
compiled again, by another. The cache lives in a temporary folder removed at the end of the
session; ``JAX_COMPILATION_CACHE_DIR`` set by the caller is used as it is."""

import os
import shutil
import tempfile

_OWN_CACHE = None
_USE_CACHE = os.environ.get("JAXBALLAST_TEST_CACHE", "1") != "0"
if (
    _USE_CACHE and "JAX_COMPILATION_CACHE_DIR" not in os.environ
):  # the controller (or a single process)
    _OWN_CACHE = tempfile.mkdtemp(prefix="jaxballast-test-cache-")
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _OWN_CACHE  # workers inherit it
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")
# XLA:CPU's loop emitters compile the suite's programs in about two thirds of the time of its
# fusion emitters (the XLA compile of a small explicit solve: 3.0 s -> 2.0 s; its run no
# slower), and the suite is compile-bound (686 s -> 459 s of pytest on 2 cores). Results can
# differ in the last bits from XLA's defaults; JAXBALLAST_TEST_XLA_DEFAULTS=1 keeps those.
_FAST_COMPILE = "--xla_cpu_use_fusion_emitters=false"
if os.environ.get("JAXBALLAST_TEST_XLA_DEFAULTS", "0") != "1" and _FAST_COMPILE not in (
    os.environ.get("XLA_FLAGS", "")
):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + _FAST_COMPILE).strip()

# Equinox's runtime checks inside diffrax's solve (e.g. "dt0 has the sign of t1 - t0", "the
# save times lie in [t0, t1]") raise through a host callback, and JAX writes no program with a
# host callback to the persistent cache, so no run program was ever cached. Our entry points
# check those arguments before any work (tests show their errors); "nan" makes a failed check
# return NaN instead, and the run programs can then be shared through the cache.
# JAXBALLAST_TEST_EQX_RAISE=1 keeps equinox's default.
if os.environ.get("JAXBALLAST_TEST_EQX_RAISE", "0") != "1":
    os.environ.setdefault("EQX_ON_ERROR", "nan")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
if _USE_CACHE:
    jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
    jax.config.update(
        "jax_persistent_cache_min_compile_time_secs",
        float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]),
    )

import numpy as np  # noqa: E402
import pytest  # noqa: E402


def pytest_unconfigure(config):
    """Remove the session's cache (only the process that made it does)."""
    if _OWN_CACHE is not None and os.environ.get("PYTEST_XDIST_WORKER") is None:
        shutil.rmtree(_OWN_CACHE, ignore_errors=True)


@pytest.fixture
def rng():
    """A fresh seeded numpy generator per test."""
    return np.random.default_rng(20240607)


@pytest.fixture
def strict_promotion():
    """Opt-in strict dtype promotion (``jax.numpy_dtype_promotion("strict")``) for a test."""
    with jax.numpy_dtype_promotion("strict"):
        yield
