"""Grain generation: validity, chamfering, vertex counts, determinism, and the size and shape
statistics of a 2000-grain sample against the requested grading.

Statistical tolerances (2000 grains, fixed seed): the empirical passing fraction at each
sieve within 0.05 of the curve (its binomial sd is <= 0.011); the mean elongation within
0.03 and its sd within 0.05 of the requested ones.
"""

import dataclasses

import numpy as np
import pytest
from helpers import corner_angles_deg, has_reflex, to_shapely, turn_cross

from jaxballast._geometry import validate_polygon
from jaxballast._grading import Grading, generate_polygons, principal_extents, sieve_size

N_SAMPLE = 2000


@pytest.fixture(scope="module")
def sample():
    return generate_polygons(N_SAMPLE, Grading(), seed=123)


def test_grains_are_valid_centred_and_chamfered(sample):
    g = Grading()
    for v in sample:
        poly = to_shapely(v)
        assert poly.is_valid and poly.exterior.is_ccw
        np.testing.assert_array_equal(validate_polygon(v), v)
        np.testing.assert_allclose(poly.centroid.coords[0], 0.0, atol=1e-15)
        assert corner_angles_deg(v).min() >= g.chamfer_angle_deg - 1e-9
        assert g.vertices[0] <= len(v) <= g.vertices[1]
        assert not has_reflex(v)


def test_vertex_counts_cover_the_range(sample):
    counts = np.bincount([len(v) for v in sample], minlength=10)[5:]
    assert np.all(counts > 0.1 * N_SAMPLE)


def test_sizes_follow_the_grading_curve(sample):
    g = Grading()
    sizes_mm = 1e3 * np.array([sieve_size(v) for v in sample])
    assert sizes_mm.min() >= g.sieves[0] - 1e-9 and sizes_mm.max() <= g.sieves[-1] + 1e-9
    passing = np.array([(sizes_mm <= s).mean() for s in g.sieves])
    assert np.abs(passing - np.array(g.passing)).max() <= 0.05
    mids = np.sqrt(np.array(g.sieves[1:]) * np.array(g.sieves[:-1]))  # log-midpoints
    passing_mid = np.array([(sizes_mm <= s).mean() for s in mids])
    assert np.abs(passing_mid - g.cdf(mids)).max() <= 0.05


def test_elongation_statistics(sample):
    g = Grading()
    ext = np.array([principal_extents(v) for v in sample])
    elongation = ext[:, 0] / ext[:, 1]
    assert np.all(elongation >= 1.0)
    assert abs(elongation.mean() - g.elongation) <= 0.03
    assert abs(elongation.std() - g.elongation_spread) <= 0.05


def test_grain_size_measures_of_a_rectangle():
    phi = 0.3
    rot = np.array([[np.cos(phi), -np.sin(phi)], [np.sin(phi), np.cos(phi)]])
    rect = np.array([[0, 0], [0.05, 0], [0.05, 0.03], [0, 0.03]]) @ rot.T + [2.0, -1.0]
    assert principal_extents(rect) == pytest.approx((0.05, 0.03), rel=1e-12)
    assert sieve_size(rect[::-1]) == pytest.approx(0.03, rel=1e-12)


def test_deterministic_with_a_seed():
    a = generate_polygons(30, seed=5)
    b = generate_polygons(30, seed=5)
    c = generate_polygons(30, seed=6)
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    assert not any(x.shape == y.shape and np.allclose(x, y) for x, y in zip(a, c, strict=True))
    assert generate_polygons(0) == []


@pytest.mark.parametrize("fraction", [0.3, 1.0])
def test_nonconvex_fraction(fraction):
    g = Grading(nonconvex_fraction=fraction, irregularity=0.6)
    grains = generate_polygons(200, g, seed=7)
    reflex = np.array([has_reflex(v) for v in grains])
    assert reflex.sum() == round(fraction * 200)
    for v in grains:
        assert to_shapely(v).is_valid
        assert corner_angles_deg(v).min() >= g.chamfer_angle_deg - 1e-9
        assert g.vertices[0] <= len(v) <= g.vertices[1]
    assert all(np.all(turn_cross(v) > 0) for v, r in zip(grains, reflex, strict=True) if not r)


def test_shape_options():
    spheres = generate_polygons(50, Grading(elongation=1.0, irregularity=0.0), seed=8)
    ext = np.array([principal_extents(v) for v in spheres])
    assert np.all(ext[:, 0] / ext[:, 1] < 1.05)
    triangles = generate_polygons(20, Grading(vertices=(3, 3), chamfer_angle_deg=0.0), seed=9)
    assert all(len(v) == 3 for v in triangles)
    fixed = Grading(sieves=[30, 30.001], passing=[0, 1], elongation=2.0, elongation_spread=0.0)
    ext = np.array([principal_extents(v) for v in generate_polygons(50, fixed, seed=10)])
    np.testing.assert_allclose(ext[:, 1], 0.030, rtol=1e-4)
    assert abs(np.mean(ext[:, 0] / ext[:, 1]) - 2.0) < 0.1


def test_cdf_and_quantile():
    g = Grading()
    np.testing.assert_allclose(g.cdf(g.sieves), g.passing, atol=1e-15)
    u = np.linspace(0, 1, 101)
    np.testing.assert_allclose(g.cdf(g.quantile(u)), u, atol=1e-12)
    gap = Grading(sieves=(10, 20, 30, 40), passing=(0, 0.5, 0.5, 1))
    sizes = gap.quantile(np.random.default_rng(0).random(1000))
    assert not np.any((sizes > 20.0 + 1e-9) & (sizes < 30.0 - 1e-9))  # no grains in the gap


def test_grading_is_hashable_and_normalised():
    g = Grading(sieves=[25, 60], passing=[0, 1], vertices=[5, 7])
    assert g.sieves == (25.0, 60.0) and g.vertices == (5, 7)
    assert hash(g) == hash(Grading(sieves=(25.0, 60.0), passing=(0.0, 1.0), vertices=(5, 7)))


@pytest.mark.parametrize(
    "field, value",
    [
        ("sieves", (25.0, 25.0, 60.0)),
        ("sieves", (60.0, 25.0)),
        ("sieves", (0.0, 25.0)),
        ("sieves", (25.0,)),
        ("sieves", "coarse"),
        ("sieves", (25.0, np.nan)),
        ("passing", (0.0, 0.5, 0.4, 0.8, 1.0)),
        ("passing", (0.0, 0.2, 0.5, 0.8, 0.9)),
        ("passing", (0.1, 0.2, 0.5, 0.8, 1.0)),
        ("passing", (0.0, 0.2, 0.5, 1.0)),
        ("passing", (0.0, 0.2, 0.5, 1.2, 1.0)),
        ("vertices", (2, 6)),
        ("vertices", (8, 6)),
        ("vertices", (5.0, 9.0)),
        ("vertices", (5, 9, 11)),
        ("vertices", (3, 3)),
        ("elongation", 0.9),
        ("elongation", np.nan),
        ("elongation_spread", -0.1),
        ("irregularity", 1.5),
        ("irregularity", -0.1),
        ("nonconvex_fraction", 1.1),
        ("nonconvex_fraction", -0.5),
        ("chamfer_angle_deg", 180.0),
        ("chamfer_angle_deg", -1.0),
        ("chamfer_fraction", 0.0),
        ("chamfer_fraction", 0.5),
        ("chamfer_fraction", "0.1"),
    ],
)
def test_grading_field_errors(field, value):
    with pytest.raises(ValueError, match=f"Grading.{field}"):
        Grading(**{field: value})


def test_grading_feasibility_errors():
    with pytest.raises(ValueError, match=r"Grading.vertices: max must be >= 5 .*non-convex"):
        Grading(vertices=(4, 4), nonconvex_fraction=0.2)
    with pytest.raises(ValueError, match=r"Grading.vertices: max must be >= 12"):
        Grading(chamfer_angle_deg=150.0)
    Grading(vertices=(4, 4), nonconvex_fraction=0.2, chamfer_angle_deg=0.0)


def test_generate_polygons_errors():
    for n in (-1, 2.5, True):
        with pytest.raises(ValueError, match="n must be an integer >= 0"):
            generate_polygons(n)
    with pytest.raises(ValueError, match="grading must be a Grading"):
        generate_polygons(3, grading={"elongation": 1.2})
    hopeless = dataclasses.replace(Grading(), vertices=(4, 4), elongation=3.0, chamfer_angle_deg=89)
    with pytest.raises(RuntimeError, match="no grain with 4-4 vertices"):
        generate_polygons(1, hopeless, seed=0)
