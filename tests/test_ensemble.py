"""Ensembles (jaxballast/_ensemble.py): many beds as one batched program, vmapped on one
device and sharded over several. Units: m, s."""

import dataclasses
import json
import os
import subprocess
import sys

import jax
import numpy as np
import pytest

import jaxballast as jb
from jaxballast._ensemble import _batched
from jaxballast.scenes import FillSpec, fill_scene

DT, T, SAVES = 1e-4, 0.1, 4


def _members(seeds, **spec):
    """Four-grain pours into one 0.3 m box, one per seed: ``(scenes, states)``."""
    built = [fill_scene(FillSpec(n_grains=4, seed=s, width=0.3, wall_height=0.3, **spec))
             for s in seeds]  # fmt: skip
    return [b[0] for b in built], [b[1] for b in built]


def test_an_ensemble_equals_its_members_run_one_by_one():
    """Three seeds whose grains have different vertex counts and buffers: padded and sized
    to the largest, run as one vmapped program, each member's saves equal its own run."""
    scenes, states = _members([0, 1, 2])
    assert len({s.shapes.max_vertices for s in scenes}) > 1  # the padding is exercised
    ens = jb.ensemble(scenes, states, T, DT, n_saves=SAVES)
    assert ens.solution.q.shape == (3, SAVES, 4, 3) and ens.retries == 0
    for i, (scene, state) in enumerate(zip(scenes, states, strict=True)):
        one = jb.solve(scene, state, T, DT, n_saves=SAVES)
        np.testing.assert_allclose(np.asarray(ens.member(i).q), np.asarray(one.q), atol=1e-12)
        assert np.max(np.abs(np.asarray(one.q[-1]) - np.asarray(state.q))) > 1e-3  # they fell


@pytest.mark.slow  # two more programs (tiny and grown buffers); the equality test is CI's
def test_overflowing_buffers_are_grown_and_the_batch_run_again():
    """Members given buffers far too small (the batch takes the largest of them): the
    overflow grows every member's and the batch runs again, to each member's own result."""
    scenes, states = _members([0, 1])
    tiny = jb.Capacity(pairs=2, cell=2, contacts=4, skin=scenes[0].capacity.skin)
    small = [s.with_capacity(tiny) for s in scenes]
    starts = [jb.initial_state(s, st.q) for s, st in zip(small, states, strict=True)]
    ens = jb.ensemble(small, starts, T, DT, n_saves=SAVES)
    assert ens.retries >= 1 and int(np.max(np.asarray(ens.solution.status))) == 0
    # a batch that overflows: the member that overflows first stops every member at once
    # (room for 4 vertex contacts: each member alone overflows as its grains land, at its
    # own time)
    late = dataclasses.replace(scenes[0].capacity, contacts=4, candidates=None)
    short = [s.with_capacity(late) for s in scenes]
    starts = [jb.initial_state(s, st.q) for s, st in zip(short, states, strict=True)]
    alone = [float(jb.solve(s, st, T, DT).final.t) for s, st in zip(short, starts, strict=True)]
    assert alone[0] != alone[1] and max(alone) < T
    first = _batched(*jb.stack_members(short, starts), T, DT, SAVES, False, None, None)
    assert np.any(np.asarray(first.status) & jb.Status.OVERFLOW)
    np.testing.assert_array_equal(np.asarray(first.final.t), min(alone))
    assert ens.scene.capacity.contacts > tiny.contacts
    for i, (scene, state) in enumerate(zip(scenes, states, strict=True)):
        one = jb.solve(scene, state, T, DT, n_saves=SAVES)
        np.testing.assert_allclose(np.asarray(ens.member(i).q), np.asarray(one.q), atol=1e-12)


def test_members_that_cannot_share_a_program_are_refused():
    scenes, states = _members([0, 1])
    other = fill_scene(FillSpec(n_grains=4, seed=3))[0]  # another box
    with pytest.raises(ValueError, match="member 1 has container"):
        jb.ensemble([scenes[0], other], states, T, DT)
    five = fill_scene(FillSpec(n_grains=5, seed=3, width=0.3, wall_height=0.3))
    with pytest.raises(ValueError, match="member 1 has n_grains = 5"):
        jb.ensemble([scenes[0], five[0]], [states[0], five[1]], T, DT)
    with pytest.raises(ValueError, match="as many states as scenes"):
        jb.ensemble(scenes, states[:1], T, DT)
    with pytest.raises(ValueError, match="duration must be a time > 0"):
        jb.ensemble(scenes, states, -1.0, DT)
    with pytest.raises(ValueError, match="3 devices do not divide the 2 members"):
        jb.ensemble(scenes, states, T, DT, devices=jax.devices() * 3)


_SHARDED = r"""
import json, sys
import jax
jax.config.update("jax_enable_x64", True)
sys.path.insert(0, sys.argv[1])
import numpy as np
import jaxballast as jb
from test_ensemble import DT, SAVES, T, _members

assert len(jax.devices()) == 2
scenes, states = _members([0, 1])
ens = jb.ensemble(scenes, states, T, DT, n_saves=SAVES)
shards = {str(s.device) for s in ens.solution.q.addressable_shards}
print(json.dumps(dict(q=np.asarray(ens.solution.q).tolist(), devices=len(shards))))
"""


@pytest.mark.slow  # a fresh process compiles the batch again (~20 s)
def test_an_ensemble_sharded_over_two_devices_equals_one_device():
    """In a process with two (host) devices the batch axis is split over both, and the
    results equal the one-device run here."""
    scenes, states = _members([0, 1])
    here = jb.ensemble(scenes, states, T, DT, n_saves=SAVES)
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    tests = os.path.dirname(__file__)
    done = subprocess.run([sys.executable, "-c", _SHARDED, tests], env=env,
                          capture_output=True, text=True, timeout=600)  # fmt: skip
    assert done.returncode == 0, done.stderr[-2000:]
    out = json.loads(done.stdout.strip().splitlines()[-1])
    assert out["devices"] == 2
    np.testing.assert_allclose(np.array(out["q"]), np.asarray(here.solution.q), atol=1e-12)


_PROCESS = r"""
import json, sys
import jax
jax.config.update("jax_enable_x64", True)
jax.config.update("jax_cpu_collectives_implementation", "gloo")  # CPU collectives across processes
port, pid = sys.argv[1], int(sys.argv[2])
jax.distributed.initialize(f"localhost:{port}", num_processes=2, process_id=pid)
sys.path.insert(0, sys.argv[3])
import numpy as np
import jaxballast as jb
from test_ensemble import DT, SAVES, T, _members

assert jax.process_count() == 2 and len(jax.devices()) == 2 and len(jax.local_devices()) == 1
scenes, states = _members([0, 1])
ens = jb.ensemble(scenes, states, T, DT, n_saves=SAVES)  # default: every device of the job
# the batch as the ensemble places it: a global array, this process holding one member
from jaxballast._ensemble import _place
_, placed = _place(*jb.stack_members(scenes, states), 2, None)
shards = placed.q.addressable_shards
assert not placed.q.is_fully_addressable and len(shards) == 1 and shards[0].data.shape[0] == 1
q, ts = np.asarray(ens.solution.q).tolist(), np.asarray(ens.solution.ts).tolist()
print(json.dumps(dict(q=q, t=ts, member=shards[0].index[0].start or 0)))
"""


def _free_port() -> int:
    import socket

    with socket.socket() as sock:
        sock.bind(("localhost", 0))
        return sock.getsockname()[1]


@pytest.mark.slow  # two fresh processes compile the batch again (~30 s)
def test_two_processes_with_jax_distributed_give_the_results_of_one():
    """Two processes on localhost joined by ``jax.distributed`` (one CPU device each) run
    one ensemble of two members, a member on each: both get the whole result, equal to the
    one-process run here."""
    scenes, states = _members([0, 1])
    here = jb.ensemble(scenes, states, T, DT, n_saves=SAVES)
    port, tests = str(_free_port()), os.path.dirname(__file__)
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}  # one device each
    procs = [subprocess.Popen([sys.executable, "-c", _PROCESS, port, str(pid), tests], env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for pid in (0, 1)]  # fmt: skip
    outs = []
    try:
        for proc in procs:
            stdout, stderr = proc.communicate(timeout=600)
            assert proc.returncode == 0, stderr[-2000:]
            outs.append(json.loads(stdout.strip().splitlines()[-1]))
    finally:
        for proc in procs:
            proc.kill()
    assert sorted(out["member"] for out in outs) == [0, 1]  # a member on each process
    for out in outs:
        np.testing.assert_allclose(np.array(out["q"]), np.asarray(here.solution.q), atol=1e-12)
        np.testing.assert_array_equal(np.array(out["t"]), np.asarray(here.solution.ts))
