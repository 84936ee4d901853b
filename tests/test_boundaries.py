"""Boundaries: prescribed motion and the box builder."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import shapely

import jaxballast as jb


def test_box_polygons_enclose_floor_and_do_not_overlap_it():
    base, left, right = jb.box_polygons(1.0, 0.5, 0.1, x0=0.2, y0=-0.1)
    floor = shapely.box(0.2, -0.1, 1.2, 0.4)
    for p in (base, left, right):
        poly = shapely.Polygon(p)
        assert poly.is_valid and poly.exterior.is_ccw
        assert poly.intersection(floor).area == pytest.approx(0.0, abs=1e-12)
    assert shapely.Polygon(base).bounds == pytest.approx((0.1, -0.2, 1.3, -0.1))


@pytest.mark.parametrize("field, value", [("width", 0.0), ("height", -1.0), ("thickness", np.nan)])
def test_box_polygons_reject_bad_sizes(field, value):
    kwargs = dict(width=1.0, height=1.0, thickness=0.1)
    kwargs[field] = value
    with pytest.raises(ValueError, match=field):
        jb.box_polygons(**kwargs)


def test_motion_velocity_is_the_time_derivative_of_the_pose():
    motion = jb.Motion(
        jnp.zeros((2, 3)),
        amplitude=jnp.array([[0.002, 0.0, 0.0], [0.0, 0.003, 0.01]]),
        frequency=jnp.array([35.0, 20.0]),
        phase=jnp.array([0.3, 1.0]),
        t_start=0.01,
    )
    for t in (0.02, 0.037, 0.5):
        q, v = motion(jnp.asarray(t))
        dq = jax.jacfwd(lambda s: motion(s)[0])(jnp.asarray(t))
        np.testing.assert_allclose(v, dq, rtol=1e-12, atol=1e-14)
    q, v = motion(jnp.asarray(0.005))  # before t_start: at rest at the reference pose
    np.testing.assert_array_equal(q, motion.pose0)
    np.testing.assert_array_equal(v, 0.0)


def _harmonic():
    """Two bodies with three harmonics each on their own fundamentals, on from 0.01 s to
    0.09 s with 0.02 s ramps, a phase and an amplitude on the fundamental too."""
    rng = np.random.default_rng(7)
    sine, cosine = 1e-3 * rng.normal(size=(2, 2, 3, 3))
    return jb.Motion(
        jnp.array([[0.1, 0.0, 0.0], [0.3, 0.2, 0.5]]),
        amplitude=jnp.array([[0.002, 0.0, 0.0], [0.0, 0.001, 0.0]]),
        frequency=jnp.array([40.0, 25.0]), phase=0.3, t_start=0.01, t_end=0.09, ramp=0.02,
        harmonic_sin=sine, harmonic_cos=cosine,
    )  # fmt: skip


def test_harmonics_add_their_fourier_series_under_the_envelope_and_v_is_the_derivative():
    """Against the series written out in numpy, at times in the ramps, on the plateau and
    outside the window; the velocity against forward-mode AD of the pose."""
    m = _harmonic()
    plain = jb.Motion(m.pose0, m.amplitude, m.frequency, m.phase, m.t_start, m.t_end, m.ramp)
    sine, cosine = np.asarray(m.harmonic_sin), np.asarray(m.harmonic_cos)
    for t in (0.0, 0.015, 0.031, 0.05, 0.083, 0.2):
        s = float(m.envelope(jnp.asarray(t))[0])
        k = np.arange(1, 4)[None, :, None]
        arg = k * 2 * np.pi * np.asarray(m.frequency)[:, None, None] * (t - 0.01)
        wave = np.sum(sine * np.sin(arg) + cosine * np.cos(arg), axis=1)
        q, v = m(jnp.asarray(t))
        np.testing.assert_allclose(q, plain(jnp.asarray(t))[0] + s * wave, rtol=0, atol=1e-15)
        dq = jax.jacfwd(lambda u: m(u)[0])(jnp.asarray(t))
        np.testing.assert_allclose(v, dq, rtol=1e-12, atol=1e-14)
    assert m.moves() is True
    zero = jb.Motion(m.pose0, harmonic_sin=np.zeros((2, 3, 3)))
    assert zero.moves() is False and np.all(np.asarray(zero.harmonic_cos) == 0.0)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(harmonic_sin=np.zeros((2, 3))), r"Motion.harmonic_sin must have shape \(2, H, 3\)"),
        (dict(harmonic_cos=np.zeros((3, 1, 3))), r"Motion.harmonic_cos must have shape"),
        (dict(harmonic_sin=np.zeros((2, 0, 3))), r"harmonics H >= 1"),
        (dict(harmonic_sin=np.full((2, 1, 3), np.nan)), r"Motion.harmonic_sin must be finite"),
        (dict(harmonic_sin=np.zeros((2, 1, 3)), harmonic_cos=np.zeros((2, 2, 3))), "same shape"),
    ],
)
def test_bad_harmonics_are_refused_naming_the_field(kwargs, match):
    with pytest.raises(ValueError, match=match):
        jb.Motion(jnp.zeros((2, 3)), **kwargs)


def test_with_harmonics_turns_the_boundaries_on_and_keeps_the_rest_of_the_motion():
    scene, _ = jb.make_scene([np.array([[0.1, 0.05], [0.15, 0.05], [0.12, 0.09]])],
                             jb.box_polygons(0.3, 0.2, 0.02))  # fmt: skip
    assert scene.config.moving_boundaries is False
    sine = np.zeros((3, 2, 3))
    sine[0, 1, 1] = 1e-3
    moved = scene.with_motion(frequency=30.0, ramp=0.0).with_harmonics(sine)
    assert moved.config.moving_boundaries is True
    np.testing.assert_array_equal(moved.motion.harmonic_sin, sine)
    np.testing.assert_array_equal(moved.motion.harmonic_cos, 0.0)
    kept = moved.with_motion(amplitude=[0.0, 0.001, 0.0])  # the harmonics stay
    np.testing.assert_array_equal(kept.motion.harmonic_sin, sine)
    assert kept.with_harmonics(None).motion.harmonic_sin is None
    q, _ = moved.motion(jnp.asarray(1.0 / 240.0))  # a quarter period of the 2nd harmonic
    np.testing.assert_allclose(q[0] - moved.motion.pose0[0], [0.0, 1e-3, 0.0], atol=1e-15)


def _ramped():
    """Two bodies: body 0 on an ellipse (x and y a quarter period apart), body 1 rocking
    (y and phi); on from 0.01 s to 0.09 s with 0.02 s ramps."""
    return jb.Motion(
        jnp.array([[0.1, 0.0, 0.0], [0.3, 0.2, 0.5]]),
        amplitude=jnp.array([[0.002, 0.001, 0.0], [0.0, 0.003, 0.01]]),
        frequency=jnp.array([50.0, 30.0]),
        phase=jnp.array([[0.0, np.pi / 2, 0.0], [0.0, 0.4, 1.3]]),
        t_start=0.01, t_end=0.09, ramp=0.02,
    )  # fmt: skip


def test_ramped_motion_velocity_is_the_derivative_and_everything_is_continuous():
    """Through the ramps, the plateau and outside the window: v = dq/dt (forward-mode AD of
    the pose); the pose and the velocity are continuous at the four corners of the envelope;
    before t_start and after t_end the bodies rest at their reference poses."""
    motion = _ramped()
    pose = jax.jit(lambda t: motion(t)[0])
    ts = jnp.linspace(0.0, 0.1, 101) + 1.234e-4  # off the corners
    q, v = jax.vmap(motion)(ts)
    dq = jax.vmap(jax.jacfwd(pose))(ts)
    np.testing.assert_allclose(v, dq, rtol=1e-10, atol=1e-12)
    for corner in (0.01, 0.03, 0.07, 0.09):
        (qa, va), (qb, vb) = motion(jnp.asarray(corner - 1e-9)), motion(jnp.asarray(corner + 1e-9))
        np.testing.assert_allclose(qa, qb, rtol=0, atol=1e-8)  # |v| < 1 m/s over 2e-9 s
        np.testing.assert_allclose(va, vb, rtol=0, atol=1e-5)  # |a| 1e-9 s: |dv| < 1e-5
    for t in (0.005, 0.0999, 1.0):
        q, v = motion(jnp.asarray(t))
        np.testing.assert_array_equal(q, motion.pose0)
        np.testing.assert_array_equal(v, 0.0)
    s, ds = motion.envelope(jnp.asarray(0.02))  # half way up the ramp
    assert float(s) == pytest.approx(0.5) and float(ds) == pytest.approx(np.pi / 2 / 0.02)


def test_a_quarter_period_phase_gives_an_ellipse_on_the_plateau():
    motion = _ramped()
    q, _ = jax.vmap(motion)(jnp.linspace(0.03, 0.07, 57))
    x, y = (np.asarray(q[:, 0, k] - motion.pose0[0, k]) for k in (0, 1))
    np.testing.assert_allclose((x / 0.002) ** 2 + (y / 0.001) ** 2, 1.0, rtol=1e-12)
    assert x.min() < -0.0019 and x.max() > 0.0019  # it goes all the way round


def test_default_window_is_the_plain_switched_on_sine():
    """No ramp and no end: ``q0 + [t >= t0] A sin(2 pi nu (t - t0) + phi)`` (the motion
    before ramps existed); a 1-D phase is per body, on every axis."""
    motion = jb.Motion(jnp.zeros((3, 3)), jnp.array([0.001, 0.002, 0.003]), 40.0,
                       phase=jnp.array([0.0, 1.0, 2.0]), t_start=0.01)  # fmt: skip
    np.testing.assert_array_equal(motion.phase, np.repeat([[0.0], [1.0], [2.0]], 3, axis=1))
    for t in (0.0, 0.0099, 0.01, 0.3, 12.5):
        arg = 2 * np.pi * 40.0 * (t - 0.01) + np.array([0.0, 1.0, 2.0])[:, None]
        want = (t >= 0.01) * np.array([0.001, 0.002, 0.003]) * np.sin(arg)
        np.testing.assert_allclose(motion(jnp.asarray(t))[0], want, rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(t_start=0.1, t_end=0.1), r"Motion\.t_end must be after t_start"),
        (dict(t_end=np.nan), r"Motion\.t_end"),
        (dict(ramp=-0.01), r"Motion\.ramp must be finite and >= 0"),
        (dict(t_end=0.1, ramp=0.06), r"Motion\.ramp must be at most .* = 0\.05 s"),
        (dict(phase=np.zeros(3)), r"Motion\.phase must have shape .* for 2 boundary bodies"),
        (dict(phase=np.zeros((2, 2))), r"Motion\.phase must have shape"),
        (dict(t_end=[1.0, 2.0]), r"Motion\.t_end must be a scalar"),
    ],
)
def test_motion_window_and_phase_are_checked(kwargs, match):
    with pytest.raises(ValueError, match=match):
        jb.Motion(jnp.zeros((2, 3)), **kwargs)


def test_with_motion_sets_the_window():
    scene, _ = jb.make_scene([np.array([[0.1, 0.01], [0.14, 0.01], [0.14, 0.05], [0.1, 0.05]])],
                             jb.box_polygons(0.3, 0.2, 0.02))  # fmt: skip
    moving = scene.with_motion(amplitude=[0.0, 0.001, 0.0], frequency=40.0, t_end=0.5, ramp=0.1)
    assert float(moving.motion.t_end) == 0.5 and float(moving.motion.ramp) == 0.1
    later = moving.with_motion(phase=[[0.0, 1.0, 0.0]])  # None keeps the window
    assert float(later.motion.ramp) == 0.1 and later.motion.phase.shape == (3, 3)
    with pytest.raises(ValueError, match=r"Motion\.ramp"):
        moving.with_motion(ramp=0.3)


def test_box_interior_is_what_box_polygons_enclose():
    interior = jb._boundaries.box_interior(1.0, 0.5, x0=0.2, y0=-0.1)
    assert interior == pytest.approx((0.2, -0.1, 1.2, 0.4))
    walls = shapely.union_all(
        [shapely.Polygon(p) for p in jb.box_polygons(1.0, 0.5, 0.1, 0.2, -0.1)]
    )
    inner = shapely.box(*interior)
    assert walls.intersection(inner).area == pytest.approx(0.0, abs=1e-12)
    assert walls.buffer(1e-9).intersection(inner).area > 0  # the walls touch it
    with pytest.raises(ValueError, match="width"):
        jb._boundaries.box_interior(-1.0, 0.5)


def test_fixed_boundaries_stay_fixed_and_a_motion_moves_the_grain():
    sq = np.array([[0, 0], [0.04, 0], [0.04, 0.04], [0, 0.04]]) + [0.08, 0.0]
    boxes = jb.box_polygons(0.2, 0.2, 0.02)
    fixed, q0 = jb.make_scene([sq], boxes, params=jb.Params(g=0.0))
    assert fixed.config.moving_boundaries is False  # zero amplitude: decided off
    moving = fixed.with_motion(amplitude=[0.0, 0.002, 0.0], frequency=30.0)
    assert moving.config.moving_boundaries is True  # the scene decides from its motion
    state = jb.initial_state(fixed, q0)
    off = jb.solve(fixed, state, 300 * 1e-4, 1e-4)
    on = jb.solve(moving, state, 300 * 1e-4, 1e-4)
    np.testing.assert_allclose(off.final.q, q0, atol=1e-12)  # no gravity, nothing moves
    assert float(on.final.v[0, 1]) > 0.05  # the rising base kicked the grain upward
    with pytest.raises(ValueError, match="moving_boundaries"):  # it would be ignored
        jb.make_scene(
            [sq], boxes, config=jb.PhysicsConfig(moving_boundaries=False), motion=moving.motion
        )
