"""Geometry: validation, mass properties, vertex tables, padding, chamfering (float64).

Oracles: shapely (area, centroid, inside/outside, validity, constrained triangulation) and
closed-form moments of inertia. Tolerances: relative 1e-12 for sums of a few terms, 1e-9
where shapely's own arithmetic is compared.
"""

import jax.numpy as jnp
import numpy as np
import pytest
import shapely
from helpers import (
    corner_angles_deg,
    has_reflex,
    random_convex_polygon,
    random_nonconvex_polygon,
    to_shapely,
    triangulated_inertia,
    turn_cross,
)

from jaxballast._geometry import (
    chamfer,
    interior_angles,
    mass_properties,
    pack_shapes,
    polygon_area,
    validate_polygon,
    vertex_tables,
    world_vertices,
)

SQUARE = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
TRIANGLE = np.array([[0.0, 0.0], [1.0, 0.0], [0.5, np.sqrt(3) / 2]])  # equilateral, side 1
BOWTIE = np.array([[0.0, 0.0], [2.0, 2.0], [2.0, 0.0], [0.0, 1.0]])  # edges 0 and 2 cross
CLAW = np.array([(0, 0), (1, -0.3), (1, -0.1), (0.12, 0), (1, 0.1), (1, 0.3)], float)


def _polygons(seed, n=25):
    """``n`` convex and ``n`` non-convex seeded random polygons (m)."""
    rng = np.random.default_rng(seed)
    return [random_convex_polygon(rng) for _ in range(n)] + [
        random_nonconvex_polygon(rng) for _ in range(n)
    ]


# --- validate_polygon -------------------------------------------------------------------


@pytest.mark.parametrize(
    "vertices, message",
    [
        ([[0, 0], [1, 0]], "at least 3 vertices"),
        ([[0, 0], [1, 0], [np.nan, 1]], "finite"),
        ([[0, 0], [1, 0], [1, 0], [0, 1]], "repeated point"),
        ([[0, 0], [1, 0], [2, 0]], "zero area"),
        (BOWTIE, "self-intersection"),
        ([0.0, 1.0, 2.0], "shape"),
    ],
)
def test_validate_polygon_errors(vertices, message):
    with pytest.raises(ValueError, match=message):
        validate_polygon(vertices, name="grain 7")
    with pytest.raises(ValueError, match="grain 7"):
        validate_polygon(vertices, name="grain 7")


def test_validate_polygon_returns_ccw_float():
    cw = SQUARE[::-1]
    assert polygon_area(cw) < 0
    out = validate_polygon(cw.astype(int))
    assert out.dtype == np.float64
    assert polygon_area(out) == pytest.approx(1.0)
    assert to_shapely(out).exterior.is_ccw
    np.testing.assert_array_equal(validate_polygon(SQUARE), SQUARE)


# --- mass_properties --------------------------------------------------------------------


def test_mass_properties_match_shapely():
    density = 2650.0 * 0.04  # kg/m^2
    for v in _polygons(seed=1):
        poly = to_shapely(v)
        mass, centroid, inertia = mass_properties(v, density)
        assert mass == pytest.approx(density * poly.area, rel=1e-12)
        np.testing.assert_allclose(centroid, poly.centroid.coords[0], rtol=0, atol=1e-12)
        assert inertia == pytest.approx(triangulated_inertia(v, density), rel=1e-9)


def test_inertia_of_rectangle_and_right_triangle():
    a, b, rho = 0.06, 0.025, 100.0
    rect = np.array([[0, 0], [a, 0], [a, b], [0, b]])
    m, c, j = mass_properties(rect, rho)
    assert m == pytest.approx(rho * a * b, rel=1e-14)
    np.testing.assert_allclose(c, [a / 2, b / 2], atol=1e-15)
    assert j == pytest.approx(m * (a * a + b * b) / 12, rel=1e-12)
    tri = np.array([[0, 0], [a, 0], [0, b]])
    m, c, j = mass_properties(tri, rho)
    assert m == pytest.approx(rho * a * b / 2, rel=1e-14)
    np.testing.assert_allclose(c, [a / 3, b / 3], atol=1e-15)
    assert j == pytest.approx(m * (a * a + b * b) / 18, rel=1e-12)


def test_inertia_is_invariant_under_shift_and_turn(rng):
    for v in _polygons(seed=2, n=5):
        m, c, j = mass_properties(v, 3.0)
        phi = rng.uniform(0, 2 * np.pi)
        rot = np.array([[np.cos(phi), -np.sin(phi)], [np.sin(phi), np.cos(phi)]])
        shift = np.array([1234.5, -678.9])
        m2, c2, j2 = mass_properties(v @ rot.T + shift, 3.0)
        assert m2 == pytest.approx(m, rel=1e-12)
        assert j2 == pytest.approx(j, rel=1e-7)  # far from the origin: cancellation
        np.testing.assert_allclose(c2, rot @ c + shift, rtol=0, atol=1e-9)


# --- vertex_tables ----------------------------------------------------------------------


def _outward_checks(v, tab):
    poly, scale = to_shapely(v), np.ptp(v, axis=0).max()
    eps = 1e-6 * scale
    for k in range(len(v)):
        mid = 0.5 * (v[k] + v[(k + 1) % len(v)])
        assert not poly.contains(shapely.Point(mid + eps * tab["normal"][k]))
        assert poly.contains(shapely.Point(mid - eps * tab["normal"][k]))
        assert not poly.contains(shapely.Point(v[k] + eps * tab["bisector"][k]))


def _bisector_checks(tab):
    b, n = tab["bisector"], tab["normal"]
    n_prev = np.roll(n, 1, axis=0)
    np.testing.assert_allclose(np.linalg.norm(b, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(np.sum(b * n_prev, 1), np.sum(b * n, 1), atol=1e-12)
    side_prev = n_prev[:, 0] * b[:, 1] - n_prev[:, 1] * b[:, 0]
    side_next = b[:, 0] * n[:, 1] - b[:, 1] * n[:, 0]
    assert np.all(side_prev * side_next >= -1e-15)  # b lies between the two normals


def test_vertex_tables(rng):
    for i, v in enumerate(_polygons(seed=3, n=10)):
        c = mass_properties(v, 1.0)[1]
        tab = vertex_tables(v - c, zone_fraction=0.2)
        edge = np.roll(v, -1, 0) - v
        np.testing.assert_allclose(tab["length"], np.linalg.norm(edge, axis=1), rtol=1e-14)
        np.testing.assert_allclose(tab["e"], edge / tab["length"][:, None], atol=1e-14)
        np.testing.assert_allclose(tab["rho"], v - c)
        _outward_checks(v - c, tab)
        _bisector_checks(tab)
        np.testing.assert_array_equal(tab["convex"], turn_cross(v) > 0)
        assert tab["convex"].all() == (i < 10)
        radius = np.linalg.norm(v - c, axis=1).max()
        assert np.all(tab["depth"] > 0) and np.all(tab["depth"] <= 0.2 * radius * (1 + 1e-12))
        np.testing.assert_array_equal(tab["convex_next"], np.roll(tab["convex"], -1))
        np.testing.assert_array_equal(tab["bisector_next"], np.roll(tab["bisector"], -1, 0))


# --- pack_shapes ------------------------------------------------------------------------


def _scene():
    rng = np.random.default_rng(4)
    grains = [random_convex_polygon(rng), random_nonconvex_polygon(rng), TRIANGLE * 0.04]
    wall = np.array([[-1.0, -0.1], [1.0, -0.1], [1.0, 0.0], [-1.0, 0.0]])
    return grains + [wall[::-1]]  # a clockwise wall


def test_pack_shapes_padding_and_frames():
    polys = _scene()
    shapes, centroids = pack_shapes(polys, 2650.0 * 0.05, max_vertices=16, kinematic=[0, 0, 0, 1])
    counts = np.array([len(p) for p in polys])
    assert shapes.max_vertices == 16 and shapes.n_bodies == 4
    assert shapes.rho.dtype == jnp.float64
    np.testing.assert_array_equal(shapes.count, counts)
    np.testing.assert_array_equal(shapes.vmask.sum(1), counts)
    pad = ~np.asarray(shapes.vmask)
    for name in ("length", "depth"):
        assert np.all(np.asarray(getattr(shapes, name))[pad] == 0)
    for name in ("rho", "e", "normal", "bisector"):
        assert np.all(np.asarray(getattr(shapes, name))[pad] == 0)
    for i, p in enumerate(polys):
        np.testing.assert_allclose(centroids[i], to_shapely(p).centroid.coords[0], atol=1e-12)
        rho = np.asarray(shapes.rho[i, : counts[i]])
        np.testing.assert_allclose(to_shapely(rho).centroid.coords[0], 0.0, atol=1e-12)
        assert shapes.area[i] == pytest.approx(to_shapely(p).area, rel=1e-12)


def test_pack_shapes_masses_and_kinematic_bodies():
    polys = _scene()
    density = [100.0, 120.0, 140.0, np.nan]  # the wall's density is ignored
    shapes, _ = pack_shapes(polys, density, kinematic=[False, False, False, True])
    for i in range(3):
        m, _, j = mass_properties(validate_polygon(polys[i]), density[i])
        assert shapes.mass[i] == pytest.approx(m, rel=1e-12)
        assert shapes.inertia[i] == pytest.approx(j, rel=1e-12)
        assert shapes.inv_mass[i] == pytest.approx(1 / m, rel=1e-12)
    assert shapes.inv_mass[3] == 0 and shapes.inv_inertia[3] == 0
    assert np.isinf(shapes.mass[3]) and np.isinf(shapes.inertia[3])
    assert shapes.max_vertices == max(len(p) for p in polys)


def test_world_vertices_at_the_returned_centroids():
    polys = _scene()
    shapes, centroids = pack_shapes(polys, 1.0)
    q = jnp.concatenate([jnp.asarray(centroids), jnp.zeros((len(polys), 1))], axis=1)
    world = np.asarray(world_vertices(shapes, q))
    for i, p in enumerate(polys):
        np.testing.assert_allclose(world[i, : len(p)], validate_polygon(p), atol=1e-12)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"density": 0.0}, "density"),
        ({"density": -1.0}, "density"),
        ({"density": np.nan}, "density"),
        ({"density": np.inf}, "density"),
        ({"zone_fraction": 0.0}, "zone_fraction"),
        ({"zone_fraction": 1.0}, "zone_fraction"),
        ({"max_vertices": 3}, "max_vertices"),
    ],
)
def test_pack_shapes_errors(kwargs, message):
    args = {"density": 1.0, **kwargs}
    with pytest.raises(ValueError, match=message):
        pack_shapes(_scene(), **args)


def test_pack_shapes_rejects_empty_and_invalid():
    with pytest.raises(ValueError, match="at least one polygon"):
        pack_shapes([], 1.0)
    with pytest.raises(ValueError, match="polygon 1: self-intersection"):
        pack_shapes([SQUARE, BOWTIE], 1.0)


# --- chamfer ----------------------------------------------------------------------------


def _sharp_polygons():
    """Seeded convex (some elongated and sharp) and non-convex polygons (m)."""
    rng = np.random.default_rng(5)
    thin = [random_convex_polygon(rng, n_points=4) * [1.0, 0.3] for _ in range(10)]
    return _polygons(seed=6, n=15) + thin + [TRIANGLE, CLAW]


@pytest.mark.parametrize("min_angle", [70.0, 100.0, 150.0])
def test_chamfer_removes_sharp_corners(min_angle):
    for v in _sharp_polygons():
        v = validate_polygon(v)
        out = chamfer(v, min_angle_deg=min_angle)
        angles = corner_angles_deg(out)
        assert angles.min() >= min_angle - 1e-9
        assert to_shapely(out).is_valid and to_shapely(out).exterior.is_ccw
        np.testing.assert_allclose(np.degrees(interior_angles(out)), angles, atol=1e-9)
        assert has_reflex(out) == has_reflex(v)  # convex stays convex, reflex stays reflex
        assert np.sum(turn_cross(out) < 0) == np.sum(turn_cross(v) < 0)
        scale = np.ptp(v, axis=0).max()
        assert to_shapely(v).buffer(1e-9 * scale).contains(to_shapely(out))
        ratio = polygon_area(out) / polygon_area(v)
        assert 0.85 <= ratio <= 1.0


def test_chamfer_keeps_blunt_polygons():
    np.testing.assert_array_equal(chamfer(SQUARE), SQUARE)
    np.testing.assert_array_equal(chamfer(SQUARE[::-1], min_angle_deg=89.0), SQUARE)


def test_chamfer_explicit_cut_and_cap():
    out = chamfer(TRIANGLE, cut=0.1)
    assert len(out) == 6
    np.testing.assert_allclose(corner_angles_deg(out), 120.0, atol=1e-9)
    corner_dist = np.linalg.norm(out[:, None, :] - TRIANGLE[None], axis=-1).min(1)
    np.testing.assert_allclose(corner_dist, 0.1, atol=1e-12)
    capped = chamfer(TRIANGLE, cut=10.0)
    corner_dist = np.linalg.norm(capped[:, None, :] - TRIANGLE[None], axis=-1).min(1)
    np.testing.assert_allclose(corner_dist, 0.45, atol=1e-12)
    default = chamfer(TRIANGLE)
    corner_dist = np.linalg.norm(default[:, None, :] - TRIANGLE[None], axis=-1).min(1)
    np.testing.assert_allclose(corner_dist, 0.15, atol=1e-12)


def test_chamfer_several_passes():
    out = chamfer(TRIANGLE, min_angle_deg=130.0)
    assert len(out) == 12
    assert corner_angles_deg(out).min() >= 130.0


def test_chamfer_shrinks_a_cut_that_would_swallow_a_vertex():
    out = chamfer(CLAW)
    assert to_shapely(out).is_valid
    assert corner_angles_deg(out).min() >= 70.0
    assert np.any(np.all(out == [0.12, 0.0], axis=1))  # the notch vertex is kept
    tip = out[np.linalg.norm(out, axis=1) < 0.1]
    assert len(tip) == 2 and np.all(tip[:, 0] < 0.12)  # and the tip cut stops short of it


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"min_angle_deg": 0.0}, r"min_angle_deg must be in \(0, 180\)"),
        ({"min_angle_deg": 180.0}, r"min_angle_deg must be in \(0, 180\)"),
        ({"min_angle_deg": np.nan}, "min_angle_deg"),
        ({"min_angle_deg": "70"}, "min_angle_deg"),
        ({"cut": 0.0}, "cut must be a finite length > 0"),
        ({"cut": -0.01}, "cut must be"),
        ({"cut": np.inf}, "cut must be"),
        ({"cut_fraction": 0.0}, r"cut_fraction must be in \(0, 0.45\]"),
        ({"cut_fraction": 0.5}, "cut_fraction"),
        ({"cut_fraction": np.nan}, "cut_fraction"),
        ({"cut_fraction": True}, "cut_fraction"),
    ],
)
def test_chamfer_argument_errors(kwargs, message):
    with pytest.raises(ValueError, match=message):
        chamfer(TRIANGLE, **kwargs)


def test_chamfer_rejects_invalid_polygons():
    with pytest.raises(ValueError, match="chamfer: vertices: self-intersection"):
        chamfer(BOWTIE)
