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
