"""The diffrax reference solve (jaxballast/integrators/_reference.py): free fall, the resting
depth, argument checks, overflow handling and the max_steps failure.

Every run uses one scene shape (three 4 cm squares in a 20 cm box, regularised friction) and
one of two programs: ``Kvaerno5`` (the default) for the physics, ``Tsit5`` with ``MAX_STEPS``
for the status paths, whose compile is several times cheaper. The Kvaerno5 runs are marked
slow (about 40 s of compilation); in CI the Tsit5 max_steps path and test_driver's reference
solve run. Units: m, kg per m, s.
"""

import dataclasses

import diffrax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import square_on

import jaxballast as jb
from jaxballast import Status

SIDE, K_C, G = 0.04, 2000.0, 9.81  # square side (m), contact frequency (rad/s), gravity
N_SAVES = 8
MAX_STEPS = 400  # the Tsit5 program's step budget: ~40 steps for 20 ms of contact, not 2 s
TSIT5 = diffrax.Tsit5()


def _square(x, y_bottom):
    return square_on(x, y_bottom, SIDE)


@pytest.fixture(scope="module")
def resting():
    """Three squares standing on the floor of a box at rest, regularised friction:
    ``(scene, state)``."""
    box = jb.box_polygons(0.2, 0.2, 0.02)
    squares = [_square(x, 0.0) for x in (0.04, 0.1, 0.16)]
    config = jb.PhysicsConfig(friction="regularized")
    scene, q0 = jb.make_scene(
        squares, box, config=config, params=jb.Params(k_c=K_C, g=G), allow_overlap=True
    )
    return scene, jb.initial_state(scene, q0)


def _solve(scene, state, t_end, **kw):
    return jb.reference_solve(scene, state, t_end, n_saves=N_SAVES, **kw)


@pytest.mark.slow  # Kvaerno5 compiles long (~40 s); test_driver runs a reference solve (Tsit5)
def test_free_fall_is_the_parabola(resting):
    """Squares thrown upwards and sideways, spinning, 10 cm above the floor and apart, follow
    ``q0 + v0 t - g t^2/2 e_y`` for 0.1 s (the polynomial is integrated exactly; 1e-9 m)."""
    scene, state = resting
    q0 = state.q + jnp.array([0.0, 0.1, 0.0])
    v0 = jnp.array([[-0.05, 0.5, 2.0], [0.0, 0.3, -1.0], [0.05, 0.0, 3.0]])
    sol, stats = _solve(scene, jb.initial_state(scene, q0, v0), 0.1)
    assert int(sol.status) == 0 and int(stats["result"]) == 0
    np.testing.assert_allclose(np.asarray(sol.ts), 0.1 * np.arange(1, N_SAVES + 1) / N_SAVES)
    t = np.asarray(sol.ts)[:, None, None]
    exact = np.asarray(q0) + np.asarray(v0) * t + np.array([0.0, -0.5 * G, 0.0]) * t**2
    np.testing.assert_allclose(np.asarray(sol.q), exact, rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.asarray(sol.final.q), exact[-1], rtol=0, atol=1e-9)
    assert int(sol.steps) == int(stats["accepted"]) + int(stats["rejected"])
    assert float(sol.final.t) == pytest.approx(0.1)


@pytest.mark.slow  # Kvaerno5, as the free fall
def test_resting_depth_is_weight_over_contact_stiffness(resting):
    """From touching the floor, each square settles on its two bottom vertices, each sunk
    ``m g / (2 c) = g / (2 k_c^2)`` (about 1.2 um) within 1e-8 relative, carrying ``m g / 2``;
    the ODE's equilibrium is a fixed point of the Runge-Kutta step (measured 1e-13)."""
    scene, state = resting
    sol, stats = _solve(scene, state, 0.1)
    assert int(sol.status) == 0 and int(stats["result"]) == 0
    cf = jb.contacts_of(scene, sol.final)
    keep = np.asarray(cf.mask)
    assert np.array_equal(np.sort(np.asarray(cf.body_a)[keep]), [0, 0, 1, 1, 2, 2])
    np.testing.assert_allclose(np.asarray(cf.depth)[keep], G / (2 * K_C**2), rtol=1e-8)
    mass = float(scene.shapes.mass[0])
    np.testing.assert_allclose(np.asarray(cf.normal_force)[keep], mass * G / 2, rtol=1e-8)
    assert np.max(np.abs(np.asarray(sol.final.v))) < 1e-9


@pytest.mark.parametrize(
    "change, field",
    [
        (dict(t_end=0.0), "t_end"),
        (dict(t_end=float("nan")), "t_end"),
        (dict(rtol=0.0), "rtol"),
        (dict(atol=-1e-8), "atol"),
        (dict(dt0=0.0), "dt0"),
        (dict(dtmin=float("inf")), "dtmin"),
        (dict(n_saves=-1), "n_saves"),
        (dict(max_steps=0), "max_steps"),
        (dict(friction="stick_slip"), "PhysicsConfig.friction"),
    ],
)
def test_bad_arguments_raise_naming_the_field(resting, change, field):
    """Bad arguments and a friction law with history raise ValueError before any work."""
    scene, state = resting
    kw = dict(t_end=0.01) | change
    if "friction" in kw:
        scene = scene.with_config(friction=kw.pop("friction"))
    t_end = kw.pop("t_end")
    with pytest.raises(ValueError, match=field):
        jb.reference_solve(scene, state, t_end, **kw)
    with pytest.raises(ValueError, match=field):
        jb.reference_simulate(scene, state, t_end, **kw)


@pytest.mark.slow  # the grow-and-retry loop is simulate's, tested in test_simulate.py
def test_tiny_contact_buffer_overflows_and_the_checked_run_grows_it(resting):
    """With room for 2 contacts (6 needed) the solve stops with OVERFLOW; the checked run
    grows the buffer and then agrees with the default-capacity run (1e-12 m)."""
    scene, state = resting
    tiny = scene.with_capacity(dataclasses.replace(scene.capacity, contacts=2))
    kw = dict(solver=TSIT5, max_steps=MAX_STEPS)
    sol, stats = _solve(tiny, jb.initial_state(tiny, state.q), 0.02, **kw)
    assert int(sol.status) & Status.OVERFLOW
    assert float(sol.final.t) < 0.02  # stopped at the first overflowing step
    assert int(sol.final.contacts.flags.contacts_needed) > 2
    run, _ = jb.reference_simulate(tiny, jb.initial_state(tiny, state.q), 0.02, n_saves=N_SAVES,
                                   **kw)  # fmt: skip
    assert run.retries >= 1 and run.scene.capacity.contacts >= 6
    assert int(run.solution.status) == 0
    ample, _ = _solve(scene, state, 0.02, **kw)
    assert int(ample.status) == 0
    np.testing.assert_allclose(run.solution.q, ample.q, rtol=0, atol=1e-12)
    np.testing.assert_allclose(run.final.q, ample.final.q, rtol=0, atol=1e-12)


def test_max_steps_too_small_sets_the_solver_bit_and_the_checked_run_raises(resting):
    """2 s of contact needs more than MAX_STEPS explicit steps: the SOLVER bit and diffrax's
    max_steps_reached code come back; the checked run raises SimulationError."""
    scene, state = resting
    kw = dict(solver=TSIT5, max_steps=MAX_STEPS)
    sol, stats = _solve(scene, state, 2.0, **kw)
    assert int(sol.status) == Status.SOLVER
    assert int(stats["result"]) == int(diffrax.RESULTS.max_steps_reached._value)
    assert int(stats["steps"]) == MAX_STEPS and float(sol.final.t) < 2.0
    assert np.all(np.isfinite(np.asarray(sol.final.q)))
    with pytest.raises(jb.SimulationError, match="max_steps"):
        jb.reference_simulate(scene, state, 2.0, n_saves=N_SAVES, **kw)
