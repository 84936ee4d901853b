"""Determinism: a seeded run gives bit-identical results, in one process and in a fresh one,
in float64 and in float32 (the hash of the final state per precision)."""

import json
import subprocess
import sys

import jax
import pytest

SCRIPT = r"""
import hashlib, json, sys
import jax
import pytest
import numpy as np
import jaxballast as jb
from jaxballast.scenes import FillSpec, fill_scene

def digest(x64):
    with jax.enable_x64(x64):
        scene, state, _ = fill_scene(FillSpec(n_grains=4, seed=3))
        sol = jb.solve(scene, state, 0.03, n_saves=2)
        leaves = [sol.final.t, sol.final.q, sol.final.v, sol.q]
        h = hashlib.sha256()
        for leaf in leaves:
            h.update(np.asarray(leaf).tobytes())
        return [str(np.asarray(sol.final.q).dtype), h.hexdigest()]

def digests():
    return {str(x64): digest(x64) for x64 in (True, False)}
"""


def _digests() -> dict:
    """The digests computed in this process (the script's functions, run here)."""
    namespace: dict = {}
    exec(compile(SCRIPT, "determinism", "exec"), namespace)
    return namespace["digests"]()


@pytest.mark.slow  # compiles the run again in a fresh process
def test_seeded_run_hash_is_the_same_in_this_process_and_a_fresh_one():
    first, second = _digests(), _digests()
    assert first == second
    assert first["True"][0] == "float64" and first["False"][0] == "float32"
    assert first["True"][1] != first["False"][1]  # the precisions really differ
    code = SCRIPT + "\nprint(json.dumps(digests()))"
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=600, check=True
    )
    fresh = json.loads(out.stdout.strip().splitlines()[-1])
    assert fresh == first, (fresh, first)
    assert jax.config.jax_enable_x64  # the test left the global precision as it was
