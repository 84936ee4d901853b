"""The one run driver (jaxballast._simulate): every solver on one save grid and one solution
layout, traced durations, bounded memory, the checked loop's errors, Ctrl-C, series saved
inside the solve. float64 (conftest). One small scene keeps the number of compiles down."""

import functools
import math

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import count_compiles, kill_once_written, square

import jaxballast as jb
from jaxballast import _simulate
from jaxballast._state import decode_status, encode_status


@functools.cache
def drop():
    """Two squares released just above the floor of a box, the upper one turned: they land,
    bounce and come to rest within ~0.1 s."""
    grains = [square(0.10, 0.0252, 0.05), square(0.105, 0.0905, 0.05, phi=0.3)]
    scene, q0 = jb.make_scene(grains, jb.box_polygons(0.3, 0.2, 0.02))
    scene = scene.with_config(friction="regularized")  # so the reference solver runs too
    return scene, jb.initial_state(scene, q0)


DT = 1e-4
CHECKED = dict(n_saves=5, chunk_steps=100)  # every simulate call here shares one program


def test_every_solver_saves_at_the_same_times_in_the_same_layout():
    scene, state = drop()  # n_saves=5: the explicit program is test_chunked_simulate's
    pid = diffrax.PIDController(rtol=1e-3, atol=1e-6, pcoeff=0.3, icoeff=0.3)
    runs = {
        "explicit": jb.solve(scene, state, 0.03, DT, n_saves=5),
        "park": jb.solve(scene, state, 0.03, DT, n_saves=5, solver=jb.Park()),
        "park_adaptive": jb.solve(
            scene, state, 0.03, DT, n_saves=5, solver=jb.Park(), stepsize_controller=pid
        ),
        "reference": jb.solve(  # any diffrax solver (Tsit5 compiles fastest)
            scene, state, 0.03, DT, n_saves=5, solver=diffrax.Tsit5(), stepsize_controller=pid
        ),
        "park_alias": jb.park_solve(scene, state, 300, DT, n_saves=5)[0],
    }
    grid = 0.0 + DT * np.round(300 * np.arange(1, 6) / 5)
    for name, sol in runs.items():
        np.testing.assert_allclose(np.asarray(sol.ts), grid, rtol=0, atol=1e-15, err_msg=name)
        assert sol.q.shape == (5, 2, 3) and sol.v.shape == (5, 2, 3), name
        assert int(sol.status) == 0, (name, jb.Status.of(sol.status).describe())
        assert float(sol.final.t) == pytest.approx(0.03, abs=1e-15), name
    # the same physics: saved poses agree to the integrators' accuracy (~1e-4 m here)
    for name in ("park", "park_adaptive", "reference"):
        err = np.max(np.abs(np.asarray(runs[name].q - runs["explicit"].q)))
        assert err < 2e-3, (name, err)
    assert isinstance(runs["park"].final.contacts, jb.ParkState)
    assert isinstance(runs["explicit"].final.contacts, jb.ContactState)


def test_status_is_a_named_flag_type_and_its_float_encoding_is_hidden():
    code = jb.Status.OVERFLOW | jb.Status.NEWTON
    assert code.describe() == "OVERFLOW|NEWTON" and jb.Status.of(0).describe() == "OK"
    assert jb.Status.NEWTON not in jb.HARD and jb.Status.NONFINITE in jb.HARD
    back = decode_status(encode_status(int(code)))
    assert back.dtype == jnp.int32 and jb.Status.of(back) == code


def test_a_new_duration_reuses_the_compiled_program():
    scene, state = drop()
    jb.solve(scene, state, 0.010, DT)  # warm
    with count_compiles() as compiles:
        a = jb.solve(scene, state, 0.012, DT)  # 120 steps: the same checkpoint bucket
    assert compiles == [] and float(a.final.t) == pytest.approx(0.012, abs=1e-15)


def test_any_duration_runs_the_same_loop_and_gradients_keep_their_checkpoints(monkeypatch):
    """A fixed-step run is bounded by no step count it could reach: the runs of 100 and of
    10^4 steps lower to the same program (only the checkpoint count of the adjoint, which
    the run does not hold, follows the bucket), and simulate's chunks too."""
    scene, state = drop()
    seen = []
    solve = _simulate._solve
    spy = lambda *a, **k: seen.append((a, k)) or solve(*a, **k)
    monkeypatch.setattr(_simulate, "_solve", spy)
    jb.solve(scene, state, 0.010, DT)
    jb.solve(scene, state, 1.0, DT, n_saves=0)
    jb.simulate(scene, state, 0.010, DT, check_energy=False)
    (a1, k1), (a2, k2), (a3, k3) = seen
    assert k1["max_steps"] == k2["max_steps"] == k3["max_steps"] == _simulate._FIXED_BOUND
    points = [k["adjoint"].checkpoints for k in (k1, k2)]
    assert points == [_simulate._checkpoints(128), _simulate._checkpoints(65536)]
    assert _simulate.max_steps_for(1.0, DT) == 65536 and points[1] > points[0]
    text = lambda a, k: solve.lower(*a, **k).as_text()
    assert text(a1, k1) == text(a2, dict(k2, adjoint=k1["adjoint"]))  # the same run
    assert text(a1, k1) == text(a2, k2)  # the checkpoint count is not in the run
    # an explicit max_steps is the bound, as given
    jb.solve(scene, state, 0.010, DT, max_steps=128)
    assert seen[-1][1]["max_steps"] == 128


@pytest.mark.parametrize("columns", [0, -2, 1.5, True, "3"])
def test_a_bad_bed_column_count_is_refused_before_any_work(columns, monkeypatch):
    scene, state = drop()
    monkeypatch.setattr(_simulate, "_solve", lambda *a, **k: pytest.fail("a run started"))
    with pytest.raises(ValueError, match="bed_columns must be an integer >= 1 or None"):
        jb.solve(scene, state, 0.010, DT, n_saves=2, series=True, bed_columns=columns)


def test_memory_does_not_grow_with_the_number_of_steps():
    """10^8 steps asked for, 128 allowed: the solve returns at once with STEPS raised (before,
    a grid of every step was allocated first). 128 is the bucket of the 100-step runs above:
    the same program."""
    scene, state = drop()
    sol = jb.solve(scene, state, 1e4, DT, max_steps=128)
    assert jb.Status.STEPS in jb.Status.of(sol.status)
    assert float(sol.final.t) == pytest.approx(128 * DT)


def test_simulate_refuses_a_step_above_the_stable_step_and_accepts_jax_scalars():
    scene, state = drop()
    stable = jb.stable_step(scene)  # a JAX scalar is accepted as dt
    run = jb.simulate(scene, state, 50 * float(stable), stable, **CHECKED)
    assert float(run.final.t) == pytest.approx(50 * float(stable))
    with pytest.raises(jb.SimulationError, match="above the stable step"):
        jb.simulate(scene, state, 0.01, 2.0 * float(stable))
    with pytest.raises(ValueError, match="dt must be a finite time > 0"):
        jb.simulate(scene, state, 0.01, -1e-4)
    # the pure solve refuses them too (before, 10x the step put grains 60 m up, status 0)
    with pytest.raises(jb.SimulationError, match="above the stable step"):
        jb.solve(scene, state, 0.01, 10.0 * float(stable))
    with pytest.raises(ValueError, match="dt must be a finite time > 0"):
        jb.solve(scene, state, 0.01, -1e-4)


def test_solve_traces_inside_a_callers_jit_with_the_scene_closed_over():
    """The step check and the default step are worked out from the concrete scene even when a
    caller's jit traces the solve (before, the check raised TracerArrayConversionError). Only
    traced here (``jax.eval_shape``): no extra program is compiled."""
    scene, state = drop()
    out = jax.eval_shape(lambda st: jb.solve(scene, st, 0.01, DT).final.q, state)
    assert out.shape == state.q.shape
    default = jax.eval_shape(lambda st: jb.solve(scene, st, 0.01).steps, state)
    assert default.shape == ()
    stable = float(jb.stable_step(scene))
    with pytest.raises(jb.SimulationError, match="above the stable step"):
        jax.eval_shape(lambda st: jb.solve(scene, st, 0.01, 3.0 * stable).final.q, state)


def test_energy_growth_of_an_undriven_damped_scene_is_an_error():
    """At 3x the stable step (allowed explicitly) the explicit scheme pumps energy into the
    contacts; the checked loop stops with a clear error instead of returning grains flying."""
    scene, state = drop()
    stable = float(jb.stable_step(scene))
    with pytest.raises(jb.SimulationError, match="left its stable regime|non-finite"):
        jb.simulate(scene, state, 0.2, 3.0 * stable, allow_unstable=True, **CHECKED)


def test_stable_step_respects_the_configuration():
    scene, _ = drop()
    base = float(jb.stable_step(scene.with_config(friction="stick_slip")))
    undamped = float(jb.stable_step(scene.with_config(damping=False, friction="stick_slip")))
    no_stick = float(jb.stable_step(scene.with_config(friction="none")))
    beta, kappa = float(scene.params.beta), float(scene.params.kappa_t)
    ratio = (math.sqrt(1 + beta**2) - beta) * 1.0
    assert undamped == pytest.approx(base / ratio, rel=1e-12)
    assert no_stick == pytest.approx(base * math.sqrt(1 + kappa), rel=1e-12)


def test_ctrl_c_stops_between_chunks_with_the_last_state(monkeypatch):
    scene, state = drop()
    calls = []
    real = jax.block_until_ready

    def interrupt_second(x):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(x)

    monkeypatch.setattr(_simulate.jax, "block_until_ready", interrupt_second)
    with pytest.raises(jb.Interrupted, match="interrupted at t = ") as info:
        jb.simulate(scene, state, 0.05, DT, **CHECKED)
    assert isinstance(info.value, KeyboardInterrupt)
    assert float(info.value.state.t) == pytest.approx(100 * DT)


def test_chunked_simulate_equals_one_solve():
    scene, state = drop()
    one = jb.solve(scene, state, 0.02, DT, n_saves=5)
    run = jb.simulate(scene, state, 0.02, DT, n_saves=5, chunk_steps=70)  # same program
    np.testing.assert_array_equal(np.asarray(run.solution.ts), np.asarray(one.ts))
    np.testing.assert_allclose(np.asarray(run.solution.q), np.asarray(one.q), atol=1e-12)
    assert int(run.solution.steps) == 200


def test_series_are_saved_inside_the_solve():
    """Energies and speeds equal the metrics of the saved states; at rest the base carries
    the weight of both squares (Park: forces at the end of the step)."""
    scene, state = drop()
    sol = jb.solve(scene, state, 0.3, DT, n_saves=3, series=True, solver=jb.Park())
    s = sol.series
    for i in range(3):
        st = jb.State(sol.ts[i], sol.q[i], sol.v[i], None)
        assert float(s["kinetic_energy"][i]) == pytest.approx(
            float(jb.metrics.kinetic_energy(scene, st)), rel=1e-9, abs=1e-15
        )
        assert float(s["cog_height"][i]) == pytest.approx(float(jb.metrics.cog_height(scene, st)))
    weight = float(jnp.sum(scene.shapes.mass[:2]) * scene.params.g)
    base_fy = -float(s["reactions"][-1, 0, 1])
    assert base_fy == pytest.approx(weight, rel=1e-3)
    assert float(s["contacts"][-1]) >= 4 and float(s["coordination"][-1]) == pytest.approx(1.5)


# --------------------------------------------------------------------------------------------
# checkpoints: long runs that survive


def _same_run(a, b):
    """Two runs' saves, final states and steps are bit for bit the same."""
    for x, y in ((a.solution.ts, b.solution.ts), (a.solution.q, b.solution.q),
                 (a.solution.v, b.solution.v), (a.final.q, b.final.q), (a.final.v, b.final.v),
                 (a.final.contacts.xi, b.final.contacts.xi)):  # fmt: skip
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert int(a.solution.steps) == int(b.solution.steps) and a.retries == b.retries


def test_a_run_resumed_from_a_checkpoint_file_is_bit_identical(tmp_path):
    """Checkpoints after each chunk; the one after the second chunk, through a file, resumes
    the same call to the same saves and final state, bit for bit. A checkpoint of another
    run (another dt) is refused naming the difference; a damaged file names itself."""
    scene, state = drop()
    marks = []
    full = jb.simulate(scene, state, 0.05, DT, **CHECKED, on_chunk=marks.append)
    assert [m.done for m in marks] == [100, 200, 300, 400, 500]
    path = jb.save_checkpoint(tmp_path / "run.ckpt.npz", marks[1])
    back = jb.load_checkpoint(path)
    assert back.done == 200 and float(back.state.t) == pytest.approx(0.02)
    resumed = jb.simulate(scene, state, 0.05, DT, **CHECKED, resume=back)
    _same_run(resumed, full)
    with pytest.raises(ValueError, match="another run: dt"):
        jb.simulate(scene, state, 0.05, 0.5 * DT, **CHECKED, resume=back)
    with pytest.raises(ValueError, match="every must be a time > 0"):
        jb.checkpoint_writer(path, every=0.0)
    # by default: the first chunk's checkpoint, then one per `wall` seconds, and on Ctrl-C
    late = tmp_path / "throttled.npz"
    write = jb.checkpoint_writer(late, wall=3600.0)
    write(marks[0])
    write(marks[1])  # too soon after the first: not written
    assert jb.load_checkpoint(late).done == 100
    try:
        raise KeyboardInterrupt
    except KeyboardInterrupt:  # the handler's call: written whatever the time
        write(marks[2])
    assert jb.load_checkpoint(late).done == 300
    write = jb.checkpoint_writer(late, wall=1e-9)
    write(marks[3])
    write(marks[4])
    assert jb.load_checkpoint(late).done == 500
    with pytest.raises(ValueError, match="wall must be a time > 0"):
        jb.checkpoint_writer(late, wall=0.0)
    with pytest.raises(ValueError, match="resume must be a Checkpoint"):
        jb.simulate(scene, state, 0.05, DT, **CHECKED, resume="run.ckpt.npz")
    path.write_bytes(path.read_bytes()[:100])
    with pytest.raises(ValueError, match="run.ckpt.npz is corrupt"):
        jb.load_checkpoint(path)


_KILLED = r"""
import sys, time
import jax
jax.config.update("jax_enable_x64", True)
sys.path.insert(0, sys.argv[2])
import jaxballast as jb
from test_driver import CHECKED, DT, drop

scene, state = drop()
write = jb.checkpoint_writer(sys.argv[1], every=0.005)

def slow(ckpt):  # a run slow enough to be killed half-way
    write(ckpt)
    time.sleep(0.5)

jb.simulate(scene, state, 0.05, DT, **CHECKED, on_chunk=slow)
"""


def test_a_run_killed_with_sigkill_resumes_to_the_same_result(tmp_path):
    """A run in another process writes checkpoints and is killed with SIGKILL half-way; the
    checkpoint it left resumes here to exactly the uninterrupted run's result."""
    import signal
    from pathlib import Path

    scene, state = drop()
    full = jb.simulate(scene, state, 0.05, DT, **CHECKED)  # compiled (and cached) first
    path = tmp_path / "killed.ckpt.npz"
    here = str(Path(__file__).parent)
    assert kill_once_written([_KILLED, str(path), here], path, 240) == -signal.SIGKILL
    ckpt = jb.load_checkpoint(path)
    assert 0 < ckpt.done < 500
    _same_run(jb.simulate(scene, state, 0.05, DT, **CHECKED, resume=ckpt), full)


def test_porosity_grid_is_checked_before_any_work():
    scene, state = drop()  # no container
    with pytest.raises(ValueError, match="porosity_grid needs series=True and a scene"):
        jb.solve(scene, state, 0.01, DT, n_saves=5, series=True, porosity_grid=(2, 3))
    with pytest.raises(ValueError, match=r"porosity_grid must be \(ny, nx\)"):
        jb.simulate(scene, state, 0.01, DT, n_saves=5, series=True, porosity_grid=(0, 3))


def test_a_term_no_solver_evaluates_carries_nan_rates_in_the_true_fields_structure():
    """A fixed-step solve with our own solvers hands diffrax a term whose field is never
    evaluated (diffrax only traces it for a type check): same structure, shapes and dtypes
    as the contact-search field, NaN rates; the reference solver and adaptive solves keep
    the true field (their stages and first step evaluate it)."""
    scene, state = drop()
    y = _simulate.Kin(state.q, state.v, encode_status(0).astype(state.q.dtype))
    t = jnp.zeros((), state.q.dtype)
    unused = _simulate._term_field(jb.SemiImplicitEuler(), False)
    assert unused is _simulate._term_field(jb.Park(), False) is _simulate._unused_field
    for solver, adaptive in ((jb.Park(), True), (diffrax.Kvaerno5(), False)):
        assert _simulate._term_field(solver, adaptive) is _simulate.vector_field
    true, out = jax.eval_shape(_simulate.vector_field, t, y, scene), unused(t, y, scene)
    assert jax.tree.structure(out) == jax.tree.structure(true)
    kind = lambda a: (a.shape, a.dtype)  # noqa: E731
    assert jax.tree.map(kind, out) == jax.tree.map(kind, true)
    assert np.all(np.isnan(np.asarray(out.v)))
