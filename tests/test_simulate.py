"""Entry points (`jaxballast._simulate`): batching, gradients, buffer growth, events, saving,
errors, friction history across neighbour-list rebuilds, JIT hygiene. float64 (conftest).

Every scene has six square grains (4 vertices) in one box and most runs share one step count,
so ``jb.solve`` compiles only a handful of times for the whole module (a compile costs
seconds; a run of a few hundred steps milliseconds).
"""

import contextlib
import math

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import agrees_on_a_plateau, count_compiles, has_plateau

import jaxballast as jb
from jaxballast import Status, _simulate
from jaxballast._dynamics import kinetic_energy

DT = 5e-5  # s; stable_step proposes ~1.2e-4 s for these grains at k_c = 2000 rad/s
N1 = 200  # steps of a short run (10 ms)
N = 4 * N1  # steps of a long run (40 ms)
SIDE = 0.02  # m, grain side
BOX = jb.box_polygons(0.3, 0.15, 0.02)  # floor y = 0, walls at x = 0 and 0.3 (m)
CAP = jb.Capacity(pairs=32, cell=8, skin=0.002, contacts=64)
TINY = jb.Capacity(pairs=2, cell=2, contacts=4, skin=0.002)
TOL = 1e-12  # m, m/s: agreement of runs that must be equal up to round-off


def rect(cx, cy, w=SIDE, h=SIDE, phi=0.0):
    """CCW rectangle ``(4, 2)`` of size ``w x h`` (m) centred at ``(cx, cy)``, turned ``phi``."""
    c, s = math.cos(phi), math.sin(phi)
    base = np.array([[-w, -h], [w, -h], [w, h], [-w, h]]) / 2
    return base @ np.array([[c, -s], [s, c]]).T + [cx, cy]


def scene_of(polygons, capacity=CAP, **params):
    """Scene of six grains in ``BOX`` and its initial poses ``(6, 3)``."""
    return jb.make_scene(
        polygons, BOX, capacity=capacity, params=jb.Params(**params), allow_overlap=True
    )


def pile(seed):
    """Six squares in two rows of three: the bottom row resting on the floor, the top row
    tilted by up to 0.1 rad and dropped from 0.05-0.2 mm (it lands within ~6 ms), with random
    shifts."""
    rng = np.random.default_rng(seed)
    grains = []
    for k in range(6):
        row, col = divmod(k, 3)
        x = 0.1 + 0.022 * col + (0.0 if row == 0 else rng.uniform(-3e-3, 3e-3))
        if row == 0:
            grains.append(rect(x, SIDE / 2))
        else:
            tilt = rng.uniform(-0.1, 0.1)
            reach = SIDE / 2 * (abs(math.sin(tilt)) + math.cos(tilt))  # half height
            lift = rng.uniform(5e-5, 2e-4)
            grains.append(rect(x, SIDE + reach + lift, phi=tilt))
    return grains


def spectators(n):
    """``n`` grains far outside the box, 1 m apart: they fall freely and meet nothing."""
    return [rect(2.0 + k, 0.5) for k in range(n)]


def run(scene, state, n_steps, *, n_saves=0, settle=None):
    """``jb.solve`` called as ``jb.simulate`` calls it (the same run program), with the
    loop bound and checkpoints a concrete duration would get (traced under ``jax.grad``)."""
    dt = jnp.asarray(DT, state.q.dtype)
    points = _simulate._checkpoints(_simulate.max_steps_for(n_steps * DT, DT))
    return jb.solve(
        scene, state, n_steps * dt, dt, n_saves=n_saves, settle=settle, solver=None,
        progress=False, max_steps=_simulate._FIXED_BOUND,
        adjoint=diffrax.RecursiveCheckpointAdjoint(checkpoints=points),
    )  # fmt: skip


def chain(scene, state, times):
    """Final states of ``times`` consecutive runs of ``N1`` steps, each from the last."""
    out = []
    for _ in range(times):
        state = run(scene, state, N1).final
        out.append(state)
    return out


def assert_close(a, b, tol=TOL):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=0, atol=tol)


# --------------------------------------------------------------------------------------------
# batching


def stack(trees):
    return jax.tree_util.tree_map(lambda *x: jnp.stack(x), *trees)


@pytest.mark.slow  # CI: test_ensemble's members against runs one by one
def test_vmap_over_scenes_matches_runs_one_by_one():
    betas, frictions = (0.3, 0.6, 0.9), (0.2, 0.5, 0.8)
    scenes, states = [], []
    for seed, beta, f in zip(range(3), betas, frictions, strict=True):
        scene, q0 = scene_of(pile(seed), beta=beta, friction=f)
        scenes.append(scene)
        states.append(jb.initial_state(scene, q0))
    batched = jax.vmap(lambda sc, st: jb.solve(sc, st, N1 * DT, DT))(stack(scenes), stack(states))
    assert batched.final.q.shape == (3, 6, 3)
    for k in range(3):
        one = run(scenes[k], states[k], N1)
        assert int(one.status) == 0 and int(batched.status[k]) == 0
        assert int(one.final.contacts.flags.contacts_needed) > 6  # the grains are in contact
        assert_close(batched.final.q[k], one.final.q)
        assert_close(batched.final.v[k], one.final.v)
        assert_close(batched.final.contacts.xi[k], one.final.contacts.xi, 1e-15)
    # the three runs really differ (seeds and parameters), so the comparison means something
    assert np.abs(np.asarray(batched.final.q[0] - batched.final.q[1])).max() > 1e-4


# --------------------------------------------------------------------------------------------
# gradients against central finite differences

DROP = 5e-3  # m, free fall of the dropped grain's lowest point before it meets the floor
# Fall 31.9 ms, contact ~1 ms. At beta = 0.5 the grain rebounds at ~0.09 m/s (restitution 0.3),
# so at N * DT = 40 ms it is still rising in its first rebound flight.


def drop_scene(corner: bool):
    """Grain 0 dropped face-on (or corner-first, turned 45 deg) from ``DROP`` above the floor;
    grains 1-5 are far-away spectators."""
    half = SIDE / math.sqrt(2) if corner else SIDE / 2
    grain = rect(0.15, DROP + half, phi=math.pi / 4 if corner else 0.0)
    return scene_of([grain, *spectators(5)])


def _height(scene, q0, theta, adjoint=None, n_saves=0):
    """Run with grain 0 starting at centre height ``theta[0]`` (m) and with the damping ratio
    ``theta[1]`` (-)."""
    scene = scene.with_params(beta=theta[1])
    state = jb.initial_state(scene, q0.at[0, 1].set(theta[0]))
    if adjoint is None:
        return run(scene, state, N, n_saves=n_saves)
    dt = jnp.asarray(DT, q0.dtype)
    return jb.solve(scene, state, N * dt, dt, adjoint=adjoint, max_steps=_simulate._FIXED_BOUND)


@eqx.filter_jit
def grad_height(scene, q0, theta):
    """d y_0(T) / d theta by reverse mode (the default checkpointed adjoint)."""
    return jax.grad(lambda th: _height(scene, q0, th).final.q[0, 1])(theta)


@eqx.filter_jit
def jvp_height(scene, q0, theta, tangent):
    """d y_0(T) / d theta . tangent by forward mode (``diffrax.ForwardMode``)."""
    f = lambda th: _height(scene, q0, th, diffrax.ForwardMode()).final.q[0, 1]
    return jax.jvp(f, (theta,), (tangent,))[1]


def _probe(scene, q0, theta):
    """``y_0(T)`` and the per-step contact mask of grain 0 against the floor: for each step
    and vertex, whether it is below the floor (``Delta > 0``) and whether the unclipped
    normal force ``c Delta + mu dDelta/dt`` is positive, from the saved poses and velocities
    (every step is saved)."""
    sol = _height(scene, q0, jnp.asarray(theta), n_saves=N)
    q, v = np.asarray(sol.q[:, 0]), np.asarray(sol.v[:, 0])
    rho = np.asarray(scene.shapes.rho[0, :4])
    c, s = np.cos(q[:, 2]), np.sin(q[:, 2])
    y = q[:, 1:2] + s[:, None] * rho[:, 0] + c[:, None] * rho[:, 1]
    vy = v[:, 1:2] + v[:, 2:3] * (c[:, None] * rho[:, 0] - s[:, None] * rho[:, 1])
    k_c = float(scene.params.k_c)
    pushing = -y * k_c**2 - 2 * theta[1] * k_c * vy > 0
    return float(sol.final.q[0, 1]), np.concatenate([y < 0, (y < 0) & pushing], 1)


@pytest.mark.slow  # CI: the damping's forward mode (test_explicit) and test_tune's FD checks
@pytest.mark.parametrize("corner", [False, True], ids=["face_on", "corner_first"])
def test_gradient_of_rebound_height_matches_finite_differences(corner):
    scene, q0 = drop_scene(corner)
    theta = jnp.array([float(q0[0, 1]), 0.5])  # (start height m, beta -)
    grad = np.asarray(grad_height(scene, q0, theta))
    assert np.all(np.isfinite(grad))
    fwd = np.array([float(jvp_height(scene, q0, theta, e)) for e in jnp.eye(2)])
    np.testing.assert_allclose(fwd, grad, rtol=1e-9)

    y_t, mask = _probe(scene, q0, np.asarray(theta))
    assert y_t > float(q0[0, 1]) - DROP  # airborne again, above its resting height
    assert mask[:, 4:].any(axis=1).sum() >= 5  # it did push on the floor for several steps
    assert grad[1] < 0  # more damping, lower rebound
    # Central differences over a sweep of steps. A drop-height step of ~1e-6 m or more moves
    # the step at which the grain meets the floor (it falls ~1.6e-5 m per step): the contact
    # mask changes and the difference quotient jumps. Where the masks at theta +- h equal the
    # nominal one, the quotient must agree with the gradient on a plateau of two decades.
    for i, steps in enumerate((np.logspace(-4, -9, 6), np.logspace(-5, -10, 6))):

        def check(h, i=i):
            up, mask_up = _probe(scene, q0, np.asarray(theta) + h * np.eye(2)[i])
            down, mask_down = _probe(scene, q0, np.asarray(theta) - h * np.eye(2)[i])
            error = abs((up - down) / (2 * h) - grad[i]) / abs(grad[i])
            same = np.array_equal(mask_up, mask) and np.array_equal(mask_down, mask)
            return same and error <= 1e-5

        flags = agrees_on_a_plateau(check, steps, run=3)  # stops at the first 3 in a row
        assert has_plateau(flags, run=3), (i, flags)


# --------------------------------------------------------------------------------------------
# buffer growth


def test_simulate_grows_overflowing_buffers_and_redoes_the_run_exactly():
    grains = pile(3)
    tiny, q0 = scene_of(grains, capacity=TINY)
    state = jb.initial_state(tiny, q0)
    first = run(tiny, state, N1)  # what simulate's first attempt sees: overflow, stopped
    assert int(first.status) & Status.OVERFLOW
    assert int(first.steps) < N1

    grown = jb.simulate(tiny, state, N1 * DT, DT)
    cap, flags = grown.scene.capacity, grown.final.contacts.flags
    assert grown.retries > 0
    assert cap.pairs > TINY.pairs and cap.contacts > TINY.contacts
    assert int(flags.pairs_needed) <= cap.pairs and int(flags.cell_needed) <= cap.cell
    assert int(flags.contacts_needed) <= cap.contacts
    assert int(flags.contacts_needed) > TINY.contacts and int(grown.solution.status) == 0
    assert int(grown.solution.steps) == N1

    # an uninterrupted run at the grown capacity (its program is the retry's)
    ample = tiny.with_capacity(cap)
    ref = jb.simulate(ample, jb.initial_state(ample, q0), N1 * DT, DT)
    assert ref.retries == 0
    assert_close(grown.final.q, ref.final.q)
    assert_close(grown.final.v, ref.final.v)


# --------------------------------------------------------------------------------------------
# events and status


def test_settle_event_stops_early_below_the_energy_threshold():
    scene, q0 = scene_of(pile(4))
    settle = jb.Settle(kinetic_energy=2e-6, min_time=0.01)  # J/m, s
    t_max = 0.2
    out = jb.simulate(scene, jb.initial_state(scene, q0), t_max, DT, settle=settle)
    sol = out.solution
    assert bool(sol.settled)
    assert settle.min_time <= float(out.final.t) < t_max - 10 * DT
    assert int(sol.steps) < round(t_max / DT)
    assert float(kinetic_energy(scene, out.final.v)) < settle.kinetic_energy
    # it did have energy to lose: the top row fell
    assert float(out.final.q[3, 1]) < float(q0[3, 1]) - 4e-5


def test_non_finite_state_is_reported_by_status_and_raised():
    scene, q0 = scene_of(pile(5))
    v = jnp.zeros_like(q0).at[2, 0].set(jnp.nan)
    state = jb.initial_state(scene, q0, v)
    sol = run(scene, state, N1)
    assert int(sol.status) & Status.NONFINITE
    assert int(sol.steps) == 1  # the status event stops the solve at once
    with pytest.raises(jb.SimulationError, match="non-finite.*stable step"):
        jb.simulate(scene, state, N1 * DT, DT)


def test_a_vertex_deeper_than_its_zone_is_reported_by_status_and_raised():
    """Soft contacts (k_c = 100 rad/s) and a grain thrown down at 5 m/s onto the one below:
    it sinks ~5 cm, past its sensitivity zone (~3 mm): the solve goes on with UNSTABLE
    raised, and simulate raises naming the deep vertices."""
    scene, q0 = scene_of(pile(5), k_c=100.0)
    state = jb.initial_state(scene, q0, jnp.zeros_like(q0).at[3, 1].set(-5.0))
    sol = run(scene, state, N1)
    status = Status.of(sol.status)
    assert Status.UNSTABLE in status and not (status & jb.HARD), status.describe()
    assert int(sol.steps) == N1 and int(sol.final.flags.deep) > 0
    with pytest.raises(jb.SimulationError, match="stable regime.*deeper than their"):
        jb.simulate(scene, state, N1 * DT, DT)


@contextlib.contextmanager
def no_solve(monkeypatch):
    """Make any call of ``solve`` from ``simulate`` fail: errors must come before work."""

    def boom(*args, **kwargs):
        raise AssertionError("simulate started work before checking its arguments")

    with monkeypatch.context() as m:
        m.setattr(_simulate, "_solve", boom)
        yield


def test_huge_step_raises_naming_the_stable_step(monkeypatch):
    scene, q0 = scene_of(pile(5))
    state = jb.initial_state(scene, q0)
    with no_solve(monkeypatch), pytest.raises(jb.SimulationError, match="stable step"):
        jb.simulate(scene, state, 0.5, 5e-3)  # 10 / k_c


def test_step_check_is_for_the_explicit_solver_only(monkeypatch):
    """An implicit solver may take steps above the stable explicit step: simulate goes on to
    the solve (here replaced by one that fails)."""
    scene, q0 = scene_of(pile(5))
    state = jb.initial_state(scene, q0)
    with no_solve(monkeypatch), pytest.raises(AssertionError, match="started work"):
        jb.simulate(scene, state, 0.5, 5e-3, solver=jb.Park())


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(duration=0.01, dt=0.0), "dt must be a finite time > 0"),
        (dict(duration=0.01, dt=-1e-5), "dt must be a finite time > 0"),
        (dict(duration=float("nan"), dt=DT), "duration must be a finite time > 0"),
        (dict(duration=0.01, dt=DT, n_saves=-1), "n_saves must be an integer >= 0"),
        (dict(duration=DT, dt=2 * DT), "dt must be <= duration"),
    ],
)
def test_simulate_rejects_bad_arguments_before_work(monkeypatch, kwargs, match):
    scene, q0 = scene_of(pile(5))
    state = jb.initial_state(scene, q0)
    with no_solve(monkeypatch), pytest.raises(ValueError, match=match):
        jb.simulate(scene, state, **kwargs)


def test_bad_configuration_raises_clear_errors():
    with pytest.raises(ValueError, match=r"Params\.k_c must be finite and in \(0, inf\) rad/s"):
        jb.Params(k_c=-1)
    with pytest.raises(ValueError, match=r"Params\.beta must be finite and in \[0, inf\)"):
        jb.Params(beta=float("nan"))
    with pytest.raises(ValueError, match=r"Capacity\.pairs must be an integer >= 1"):
        jb.Capacity(pairs=0)
    with pytest.raises(ValueError, match=r"PhysicsConfig\.friction must be one of"):
        jb.PhysicsConfig(friction="bogus")
    with pytest.raises(ValueError, match="Settle.kinetic_energy"):
        jb.Settle(kinetic_energy=0.0)
    bowtie = np.array([[0.0, 0.0], [0.03, 0.02], [0.03, 0.0], [0.0, 0.03]]) + 0.05
    with pytest.raises(ValueError, match="self-intersection between edges"):
        jb.make_scene([bowtie], BOX)


# --------------------------------------------------------------------------------------------
# saving


def test_save_steps_are_evenly_spaced_and_end_at_the_last_step():
    for n_steps, n_saves in ((800, 1), (800, 4), (10, 3), (7, 7)):
        steps = np.asarray(_simulate.save_times(0.0, jnp.asarray(1.0), n_steps, n_saves))
        assert steps.shape == (n_saves,) and steps[-1] == n_steps
        exact = n_steps * np.arange(1, n_saves + 1) / n_saves
        np.testing.assert_allclose(steps, exact, atol=0.5)


def test_saved_snapshots_equal_runs_stopped_there():
    # A smooth scene (one grain bounces once): runs chained from a saved time step with
    # times t0 + k dt rounded differently, which a chaotic pile amplifies beyond round-off.
    scene, q0 = drop_scene(corner=False)
    state = jb.initial_state(scene, q0)
    sol = run(scene, state, N, n_saves=N)  # every step
    ts = np.asarray(sol.ts)
    np.testing.assert_allclose(ts, DT * np.arange(1, N + 1), rtol=1e-12)
    np.testing.assert_allclose(np.diff(ts), DT, rtol=1e-9)
    assert ts[-1] == float(sol.final.t)
    assert_close(sol.q[-1], sol.final.q)
    assert np.asarray(sol.v[:, 0, 1]).max() > 0.02  # it bounced in the window
    for k, stopped in enumerate(chain(scene, state, 4)):
        at = (k + 1) * N1 - 1
        assert float(stopped.t) == pytest.approx(ts[at], rel=1e-12)
        assert_close(sol.q[at], stopped.q)
        assert_close(sol.v[at], stopped.v)


# --------------------------------------------------------------------------------------------
# friction history across neighbour-list rebuilds


def slider(skin):
    """A block pushed along a plank that rests on the floor: it slides, then sticks. Four
    spectators fall fast far away, so a small skin rebuilds the neighbour list often."""
    plank = rect(0.15, 0.005, w=0.08, h=0.01)
    block = rect(0.13, 0.01 + SIDE / 2)
    cap = jb.Capacity(pairs=CAP.pairs, cell=CAP.cell, skin=skin, contacts=CAP.contacts)
    scene, q0 = scene_of([plank, block, *spectators(4)], capacity=cap, kappa_t=1.0)
    v0 = jnp.zeros_like(q0).at[1, 0].set(0.05).at[2:, 1].set(-1.0)  # spectators: 1 m/s down
    return scene, jb.initial_state(scene, q0, v0)


def test_friction_history_survives_neighbour_list_rebuilds():
    small = chain(*slider(CAP.skin), 4)
    huge = chain(*slider(10.0), 4)
    assert int(small[-1].contacts.flags.rebuilds) >= 8
    assert int(huge[-1].contacts.flags.rebuilds) == 0
    for a, b in zip(small, huge, strict=True):
        assert_close(a.q, b.q)
        assert_close(a.v, b.v)
    # the block slid and then stuck, with loaded stick springs
    slid = float(small[-1].q[1, 0] - 0.13)
    assert slid > 1e-4
    assert abs(float(small[0].v[1, 0])) < 0.05 / 2
    assert np.count_nonzero(np.asarray(small[-1].contacts.xi)) >= 2


# --------------------------------------------------------------------------------------------
# JIT hygiene


def test_no_recompile_for_new_values_one_compile_for_a_new_config():
    scene, q0 = scene_of(pile(7))
    state = jb.initial_state(scene, q0)
    run(scene, state, N1)  # warm (compiled by earlier tests when run together)
    jb.simulate(scene, state, N1 * DT, DT)  # simulate's chunk program, warm too
    with count_compiles("solve") as compiles:
        run(scene.with_params(beta=0.4, friction=0.3, k_c=2500.0), state, N1)
        run(scene, jb.initial_state(scene, q0 + 1e-3), N1)
        jb.simulate(scene, state, N1 * DT * 1.0001, DT * 1.0001)  # a new dt value
    assert compiles == []
    other = scene.with_config(clip_tension=False)
    with count_compiles("solve") as compiles:
        run(other, state, N1)
        run(other.with_params(beta=0.2), state, N1)
    assert len(compiles) == 1


def test_state_keeps_shapes_and_dtypes_across_steps():
    scene, q0 = scene_of(pile(8))
    state = jb.initial_state(scene, q0)
    final = run(scene, state, N1).final
    spec = lambda tree: jax.tree_util.tree_map(lambda a: (a.shape, a.dtype), tree)
    assert jax.tree_util.tree_structure(final) == jax.tree_util.tree_structure(state)
    assert spec(final) == spec(state)
    assert final.q.dtype == jnp.float64 and final.contacts.edge.dtype == jnp.int32
