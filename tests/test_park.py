"""Park's implicit integrator (jaxballast/integrators/_park.py): order, stiff stability,
Newton convergence, the fixed point, the start-up history and the solve entry points.

Every scene has 3 grains (vertex capacity 8) in the same box, so the jitted runners compile
once per solver. Units: m, kg per m thickness, s.
"""

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import random_convex_polygon, square_on

import jaxballast as jb
from jaxballast import Kin, Park, ParkState, Status, park_solve, park_state
from jaxballast._contacts import detect
from jaxballast._dynamics import all_bodies, kinetic_energy
from jaxballast.integrators._park import NEWTON, _history, park_residual, resample_history

WIDTH = 0.2  # inner width of the box (m)
N_SAVE = 256  # poses kept by the runner
TOLS = (1e-3, 1e-4, 1e-5, 1e-6)  # relative tolerances of the adaptive test


def _scene(polys, **params):
    """Three grains in an open box; every scene has the same static structure."""
    box = jb.box_polygons(WIDTH, 0.2, 0.02)
    scene, q0 = jb.make_scene(
        polys, box, max_vertices=8, params=jb.Params(**params), allow_overlap=True
    )
    return scene, q0


_square = square_on


def _random_grains(seed=3):
    """Three random convex grains (about 5 cm) 1 mm above the floor, apart."""
    rng = np.random.default_rng(seed)
    polys = []
    for x in (0.04, 0.1, 0.16):
        p = random_convex_polygon(rng, n_points=8, scale=0.025)
        p = p - p.mean(0) + np.array([x, 0.0])
        polys.append(p - np.array([0.0, p[:, 1].min() - 0.001]))
    return polys


def _run(solver, scene, q, v, n, dt):
    """``n`` fixed steps of ``dt`` from ``(q, v)`` at t = 0 (``n`` and ``dt`` traced: one
    compile per solver). Returns the final :class:`Kin`, the solver state, the poses after
    every ``stride``-th step ``(N_SAVE, grains, 3)`` with the stride, and the largest kinetic
    energy."""
    return _run_jit(solver, scene, q, v, jnp.asarray(n), jnp.asarray(dt, q.dtype))


@eqx.filter_jit
def _run_jit(solver, scene, q, v, n, dt):
    y = Kin(q, v, jnp.zeros((), q.dtype))
    state = solver.init(None, jnp.zeros((), q.dtype), dt, y, scene)
    stride = (n + N_SAVE - 1) // N_SAVE
    saved = jnp.zeros((N_SAVE,) + q.shape, q.dtype)

    def body(i, carry):
        y, state, saved, ke = carry
        y, _, _, state, _ = solver.step(None, i * dt, (i + 1) * dt, y, scene, state, False)
        keep = (i + 1) % stride == 0
        saved = jnp.where(keep, saved.at[(i + 1) // stride - 1].set(y.q), saved)
        return y, state, saved, jnp.maximum(ke, kinetic_energy(scene, y.v))

    start = (y, state, saved, jnp.zeros((), q.dtype))
    y, state, saved, ke = jax.lax.fori_loop(0, n, body, start)
    return y, state, saved, stride, ke


def _one_step(solver, scene, y: Kin, state: ParkState, t0, dt):
    """One Park step, and the residual ``(grains, 3)`` (N) of that step's equation on the same
    frozen contact list at the result and at the predictor."""
    t0, dt = jnp.asarray(t0, y.q.dtype), jnp.asarray(dt, y.q.dtype)
    return _one_step_jit(solver, scene, y, state, t0, dt)


@eqx.filter_jit
def _one_step_jit(solver, scene, y: Kin, state: ParkState, t0, dt):
    y1, _, _, state1, _ = solver.step(None, t0, t0 + dt, y, scene, state, False)
    hist = _history(y.q, y.v, state, dt, "park")
    q_all, _ = all_bodies(scene, t0 + dt, hist.q_pred, y.v)
    fc, _ = detect(scene, q_all, state.contacts)
    r = park_residual(scene, fc, t0 + dt, y1.q, hist)[0]
    r_pred = park_residual(scene, fc, t0 + dt, hist.q_pred, hist)[0]
    return y1, state1, r, r_pred


# --- order ---------------------------------------------------------------------------------


def _oscillator(t, k_c, beta, d0, g=9.81):
    """Depth ``Delta(t)`` (m) of a flat square on the floor (two vertex contacts, no
    rotation) released from rest at depth ``d0``: ``m Delta'' + 2 mu Delta' + 2 c Delta = m g``
    with ``c = m k_c^2``, ``mu = 2 beta sqrt(c m)``; it stays in compression."""
    w = np.sqrt(2.0) * k_c
    zeta = np.sqrt(2.0) * beta
    wd = w * np.sqrt(1.0 - zeta**2)
    d_eq = g / w**2
    a = d0 - d_eq
    return d_eq + a * np.exp(-zeta * w * t) * (np.cos(wd * t) + zeta * w / wd * np.sin(wd * t))


@pytest.mark.slow  # convergence orders of three schemes (Park: fixed-point and driver tests)
def test_order_two_park_bdf2_one_explicit():
    """Three squares pressed into the floor oscillate (k_c = 200 rad/s, beta = 0.1, default
    physics: friction and clipping never act). Log-log slope of the largest error over
    1.3 periods against the step: 2 for Park and BDF2, 1 for semi-implicit Euler; Park's
    error constant (local error h^3 y'''/10) is below BDF2's (2 h^3 y'''/9)."""
    k_c, beta, width, duration = 200.0, 0.1, 0.04, 0.03
    d_eq = 9.81 / (2.0 * k_c**2)
    d0 = d_eq * np.array([1.3, 1.5, 1.7])
    polys = [_square(x, -d, width) for x, d in zip((0.04, 0.1, 0.16), d0, strict=True)]
    scene, q0 = _scene(polys, k_c=k_c, beta=beta)
    steps = np.array([32, 64, 128, 256])
    errors = {}
    solvers = (
        ("park", Park()),
        ("bdf2", Park(method="bdf2")),
        ("explicit", jb.SemiImplicitEuler()),
    )
    for name, solver in solvers:
        errs = []
        for n in steps:
            dt = duration / n
            y, state, saved, stride, _ = _run(solver, scene, q0, jnp.zeros_like(q0), n, dt)
            t = dt * np.arange(1, n + 1)
            depth = 0.5 * width - np.asarray(saved)[:n, :, 1]
            exact = _oscillator(t[:, None], k_c, beta, d0[None, :])
            errs.append(np.max(np.abs(depth - exact)) / d_eq)
            assert int(y.status) == 0
            assert np.max(np.abs(np.asarray(saved)[:n, :, 2])) < 1e-9  # round-off rotation only
        errors[name] = np.array(errs)
    slope = lambda e: np.polyfit(np.log(duration / steps), np.log(e), 1)[0]
    assert slope(errors["park"]) == pytest.approx(2.0, abs=0.3), errors
    assert slope(errors["bdf2"]) == pytest.approx(2.0, abs=0.3), errors
    assert np.all(errors["park"] < 0.7 * errors["bdf2"]), errors
    assert slope(errors["explicit"]) == pytest.approx(1.0, abs=0.3), errors
    assert errors["park"][-1] < 1e-3 and errors["park"][-1] < 0.05 * errors["explicit"][-1]


# --- Newton ---------------------------------------------------------------------------------
# (stiff contacts: tests/test_hard_cases.py)


@pytest.mark.slow  # a comparison of convergence rates, not of results
def test_block_jacobian_beats_fixed_point():
    """At h k_c = 0.25 the per-body blocks converge in fewer iterations than the plain
    fixed point G = M a0/h^2 (which fails on many steps)."""
    scene, q0 = _scene(_random_grains())
    dt = 0.25 / 2000.0
    n = int(0.03 / dt)  # landing at 14 ms
    counts = {}
    for kind in ("block", "none"):
        _, state, _, _, _ = _run(Park(jacobian=kind), scene, q0, jnp.zeros_like(q0), n, dt)
        counts[kind] = (int(state.total_iters), int(state.failed))
    assert counts["block"][0] < counts["none"][0], counts
    assert counts["block"][1] < counts["none"][1], counts
    assert counts["block"][1] <= 0.01 * n, counts


# --- Newton convergence and the fixed point -------------------------------------------------


def test_resting_stack_converges_in_few_iterations():
    """A pyramid of three squares on the floor (default k_c = 2000 rad/s, h k_c = 0.2)."""
    widths, x = (0.06, 0.045, 0.03), 0.1
    bottoms = np.cumsum([0.0, *widths[:-1]])
    polys = [_square(x, b, w) for b, w in zip(bottoms, widths, strict=True)]
    scene, q0 = _scene(polys)
    n, dt = 500, 1e-4
    y, state, saved, stride, _ = _run(Park(), scene, q0, jnp.zeros_like(q0), n, dt)
    assert int(state.failed) == 0 and int(y.status) == 0
    assert int(state.total_iters) <= 2 * n
    assert int(state.iters) <= 2
    assert float(kinetic_energy(scene, y.v)) < 1e-10
    # static overlaps of the stack: m_above g / (2 c) per vertex pair, about 1e-6 m
    assert np.all(np.abs(np.asarray(y.q - q0)[:, :2]) < 2e-5)


@pytest.fixture(scope="module")
def impact_state():
    """Three grains 1 mm above the floor, 17.5 ms later (landing, toppling): a state with
    fresh, moving contacts (default k_c, h k_c = 0.2), as ``(scene, y, park_state, t, dt)``."""
    scene, q0 = _scene(_random_grains())
    dt, n = 1e-4, 175
    y, state, _, _, _ = _run(Park(), scene, q0, jnp.zeros_like(q0), n, dt)
    assert int(jnp.sum(state.contacts.edge >= 0)) >= 3  # in contact
    return scene, y, state, n * dt, dt


@pytest.mark.slow  # the dense variant is for small N only; the block one is tested throughout
def test_dense_equals_block_at_convergence(impact_state):
    """From a landing state the dense Newton and the block iteration reach the same q (to
    the tolerance), the dense one in no more iterations."""
    scene, y, state, t, dt = impact_state
    tight = dict(atol=1e-12, rtol=0.0, max_iters=40)
    out = {}
    for kind in ("dense", "block"):
        y1, s1, _, _ = _one_step(Park(jacobian=kind, **tight), scene, y, state, t, dt)
        assert int(s1.failed) == 0
        out[kind] = (np.asarray(y1.q), int(s1.iters))
    assert np.max(np.abs(out["dense"][0] - out["block"][0])) < 1e-10
    assert np.max(np.abs(out["dense"][0] - np.asarray(y.q))) > 1e-6  # it moved
    assert out["dense"][1] <= out["block"][1]


def test_fixed_point_is_the_park_solution(impact_state):
    """With a tight tolerance R(q) vanishes (1e-9 of the weight, near the round-off of
    ``M a0 q / h^2``), far below its value at the predictor."""
    scene, y, state, t, dt = impact_state
    weight = float(jnp.max(scene.shapes.mass[:3])) * 9.81
    solver = Park(atol=1e-12, rtol=0.0, max_iters=40)
    _, s1, r, r_pred = _one_step(solver, scene, y, state, t, dt)
    assert int(s1.failed) == 0
    assert float(jnp.max(jnp.abs(r))) < 1e-8 * weight
    assert float(jnp.max(jnp.abs(r_pred))) > 1e4 * float(jnp.max(jnp.abs(r)))


def test_unrolled_iteration_equals_while_loop(impact_state):
    """``unroll=True`` (fixed-count scan, masked after convergence) gives the while-loop result."""
    scene, y, state, t, dt = impact_state
    tight = dict(atol=1e-12, rtol=0.0, max_iters=40)
    y_w, s_w, _, _ = _one_step(Park(**tight), scene, y, state, t, dt)
    y_u, s_u, _, _ = _one_step(Park(unroll=True, **tight), scene, y, state, t, dt)
    np.testing.assert_allclose(np.asarray(y_u.q), np.asarray(y_w.q), rtol=0, atol=1e-14)
    assert int(s_u.iters) == int(s_w.iters)


@pytest.mark.slow
def test_unrolled_step_gradient_matches_finite_differences(impact_state):
    """Reverse mode through one unrolled step: d(sum of heights)/d k_c against central FD."""
    scene, y, state, t, dt = impact_state
    solver = Park(unroll=True, atol=1e-12, rtol=0.0, max_iters=40)

    def heights(k_c):
        y1, _, _, _ = _one_step(solver, scene.with_params(k_c=k_c), y, state, t, dt)
        return jnp.sum(y1.q[:, 1])

    g = jax.grad(heights)(2000.0)
    eps = 1e-2
    fd = (heights(2000.0 + eps) - heights(2000.0 - eps)) / (2 * eps)
    assert float(g) == pytest.approx(float(fd), rel=1e-4)


# --- start-up and entry points ---------------------------------------------------------------


def test_taylor_history_of_a_falling_grain():
    """Away from contacts a0 = -g: q_{-j} = q0 - j h v0 - (j h)^2 g / 2, v_{-j} = v0 + j h g."""
    polys = [p + np.array([0.0, 0.05]) for p in _random_grains()]
    scene, q0 = _scene(polys)
    v0 = jnp.array([[0.1, -0.2, 1.0]] * 3)
    h = 1e-3
    st = park_state(scene, jb.initial_state(scene, q0, v0), h).contacts
    a = np.array([0.0, -9.81, 0.0])
    for j, (qj, vj) in enumerate(((st.q1, st.v1), (st.q2, st.v2)), start=1):
        np.testing.assert_allclose(qj, q0 - j * h * v0 + 0.5 * (j * h) ** 2 * a, atol=1e-15)
        np.testing.assert_allclose(vj, v0 - j * h * a, atol=1e-15)
    assert float(st.h) == h and int(st.total_iters) == 0


@pytest.mark.slow  # the alias and save grid are test_driver's; this is the longer run of both
def test_runs_through_solve_and_park_solve():
    """``jb.solve`` (from a plain state or a Park state) and :func:`park_solve` take the same
    steps as the runner, and hand back the Park state (history included), whose plain
    contact state is ``final.contact_state``; a continued run goes on exactly."""
    scene, q0 = _scene(_random_grains())
    state = jb.initial_state(scene, q0)
    n, dt = 40, 1e-4
    plain = jb.solve(scene, state, n * dt, dt, solver=Park())  # the alias: test_driver.py
    park = plain.final.contacts
    y, ref, _, _, _ = _run(Park(), scene, q0, jnp.zeros_like(q0), n, dt)
    np.testing.assert_allclose(plain.final.q, y.q, rtol=0, atol=1e-12)  # times round apart
    assert isinstance(park, jb.ParkState) and int(plain.steps) == n
    assert isinstance(plain.final.contact_state, jb.ContactState)
    assert int(park.total_iters) == int(ref.total_iters)
    assert int(plain.stats["newton_iters"]) == int(ref.total_iters)

    via_solve = jb.solve(scene, park_state(scene, state, dt), n * dt, dt, solver=Park())
    np.testing.assert_allclose(via_solve.final.q, plain.final.q, rtol=0, atol=1e-15)
    assert isinstance(via_solve.final.contacts, jb.ParkState)
    half = jb.solve(scene, state, (n // 2) * dt, dt, solver=Park())  # the same program
    rest = jb.solve(scene, half.final, (n - n // 2) * dt, dt, solver=Park())  # the same program
    np.testing.assert_allclose(rest.final.q, plain.final.q, rtol=0, atol=1e-13)


def test_options_are_checked():
    with pytest.raises(ValueError, match="jacobian"):
        Park(jacobian="full")
    with pytest.raises(ValueError, match="max_iters"):
        Park(max_iters=0)
    with pytest.raises(ValueError, match="method"):
        Park(method="bdf3")
    assert NEWTON not in (Status.OVERFLOW, Status.NONFINITE) and NEWTON & 3 == 0


@pytest.mark.slow  # a property of the BDF2 variant, not of the default
def test_bdf2_damps_an_undamped_oscillation_more():
    """beta = 0: the squares' bounce on the floor (omega = sqrt(2) k_c, h omega = 0.28) keeps
    its amplitude exactly; after 10 periods both methods have damped it numerically, BDF2
    more than Park."""
    k_c, width, dt, n = 200.0, 0.04, 1e-3, 220
    d_eq = 9.81 / (2.0 * k_c**2)
    d0 = d_eq * np.array([1.3, 1.5, 1.7])
    polys = [_square(x, -d, width) for x, d in zip((0.04, 0.1, 0.16), d0, strict=True)]
    scene, q0 = _scene(polys, k_c=k_c, beta=0.0)
    period = 2.0 * np.pi / (np.sqrt(2.0) * k_c)
    last = int(np.ceil(period / dt))
    kept = {}
    for name, solver in (("park", Park()), ("bdf2", Park(method="bdf2"))):
        y, _, saved, stride, _ = _run(solver, scene, q0, jnp.zeros_like(q0), n, dt)
        assert stride == 1 and int(y.status) == 0
        depth = 0.5 * width - np.asarray(saved)[n - last : n, :, 1]
        kept[name] = np.max(np.abs(depth - d_eq), axis=0) / (d0 - d_eq)  # amplitude kept
    # measured: Park keeps 0.991 of the amplitude, BDF2 0.762
    assert np.all((kept["park"] > 0.97) & (kept["park"] < 1.0)), kept
    assert np.all((kept["bdf2"] > 0.5) & (kept["bdf2"] < 0.9)), kept


# --- adaptive step ----------------------------------------------------------------------------


def test_resampling_is_exact_for_a_quadratic():
    """History points of y(t) = a + b t + c t^2 at t = 0, -h, -2h respaced to r h give the
    values at -r h and -2 r h (to round-off); r = 1 returns the points."""
    rng = np.random.default_rng(0)
    a, b, c = (rng.normal(size=(3, 3)) for _ in range(3))
    h = 1e-3
    y = lambda t: a + b * t + c * t**2
    for r in (0.2, 0.5, 1.0, 1.7, 2.0):
        y1, y2 = resample_history(y(0.0), y(-h), y(-2 * h), r)
        np.testing.assert_allclose(y1, y(-r * h), rtol=0, atol=1e-14)
        np.testing.assert_allclose(y2, y(-2 * r * h), rtol=0, atol=1e-14)
    y1, y2 = resample_history(y(0.0), y(-h), y(-2 * h), 1.0)
    np.testing.assert_allclose(y1, y(-h), rtol=0, atol=1e-15)
    # a cubic is not reproduced: the test can fail
    cubic = lambda t: y(t) + 1e3 * t**3
    y1, _ = resample_history(cubic(0.0), cubic(-h), cubic(-2 * h), 0.5)
    assert np.max(np.abs(y1 - cubic(-0.5 * h))) > 1e-7


@pytest.mark.slow  # CI: adaptive Park on the save grid, against explicit (test_driver)
def test_adaptive_park_runs_and_converges_with_tolerance():
    """Three squares dropped 1 to 4 mm onto the floor bounce and settle (beta = 0.3, 40 ms).
    With ``PIDController(rtol, atol = rtol/100)`` Park reaches the end, rejects some steps
    (landings, bounces) and its error against a tight-tolerance run (rtol 1e-8) falls as the
    tolerance is tightened (about fivefold a decade: the force jump at contact onsets,
    not the smooth local error, limits it). Down to rtol 1e-6 no ``dtmin`` is needed (the
    contact list of a step holds the contacts about to begin); the reference at 1e-7 is
    given ``dtmin`` with ``force_dtmin`` to pass the onsets, where the dashpot force jumps
    by ``mu dDelta`` (``PhysicsConfig(onset_ramp=True)`` removes the jump). A reference
    at 1e-8 took 7004 accepted and 996 rejected steps, all of its 8000."""
    polys = [_square(0.05, 0.002, 0.04), _square(0.1, 0.004, 0.03), _square(0.155, 0.001, 0.035)]
    scene, q0 = _scene(polys, beta=0.3)
    state = jb.initial_state(scene, q0)
    duration, dt0 = 0.04, 1e-4
    n = int(round(duration / dt0))
    finals, counts = [], []
    for tol in (*TOLS, 1e-7):  # the last: the reference
        floor = dict(dtmin=jnp.asarray(1e-8), force_dtmin=True) if tol < TOLS[-1] else {}
        ctrl = diffrax.PIDController(
            rtol=jnp.asarray(tol), atol=jnp.asarray(0.01 * tol), pcoeff=0.3, icoeff=0.3, **floor
        )  # fmt: skip
        solver = Park(atol=0.01 * tol, rtol=0.01 * tol)  # Newton tolerances below the step's
        sol, park = park_solve(
            scene, state, n, dt0, solver=solver, stepsize_controller=ctrl, max_steps=8000
        )
        accepted = int(park.steps)
        counts.append((accepted, int(sol.steps) - accepted))
        assert float(sol.final.t) == pytest.approx(duration, abs=1e-12), counts
        assert int(sol.status) == 0 and int(park.failed) == 0
        finals.append(np.asarray(sol.final.q))
        if tol == TOLS[1]:  # jb.solve takes the same controller and steps
            via = jb.solve(
                scene, state, n * dt0, dt0, solver=solver, stepsize_controller=ctrl,
                max_steps=8000,
            )  # fmt: skip
            assert int(via.steps) == int(sol.steps)
            np.testing.assert_allclose(via.final.q, sol.final.q, rtol=0, atol=1e-12)
    errors = [float(np.max(np.abs(q - finals[-1]))) for q in finals[:-1]]
    print("adaptive Park (accepted, rejected):", counts, "errors (m):", errors)
    assert all(r > 0 for _, r in counts), counts  # the landings are caught
    assert all(a1 > a0 for (a0, _), (a1, _) in zip(counts, counts[1:], strict=False)), counts
    assert all(e1 < e0 for e0, e1 in zip(errors, errors[1:], strict=False)), errors
    assert errors[-1] < 0.05 * errors[0] and errors[0] < 1e-4, errors  # 17 um at rtol 1e-3
