import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from shapely.geometry import Polygon  # noqa: E402
from shapely.geometry import box as shapely_box  # noqa: E402

from jaxballast import _metrics as M  # noqa: E402
from jaxballast._geometry import pack_shapes, polygon_area  # noqa: E402

# --------------------------------------------------------------------------------------------
# helpers


def star_polygon(rng, n, convex, center=(0.0, 0.0), scale=1.0):
    """Star-shaped polygon about `center` with jittered sorted angles (gaps at least
    ``0.3 * 2 pi / n``), made CCW.

    Convex: every vertex on one circle. Non-convex: strongly varying radii."""
    ang = 2 * np.pi * (np.arange(n) + 0.7 * rng.uniform(size=n)) / n + rng.uniform(0, 2 * np.pi)
    rad = np.ones(n) if convex else rng.uniform(0.15, 1.0, n)
    p = np.asarray(center) + scale * np.stack([rad * np.cos(ang), rad * np.sin(ang)], 1)
    return p if polygon_area(p) > 0 else p[::-1].copy()


def random_window(rng, kind):
    """A box around the unit disc: containing it, cutting it, inside it, or missing it."""
    if kind == "contain":
        lo, hi = rng.uniform(-2.0, -1.05, 2), rng.uniform(1.05, 2.0, 2)
    elif kind == "inside":
        lo = rng.uniform(-0.4, 0.0, 2)
        hi = lo + rng.uniform(0.05, 0.4, 2)
    elif kind == "miss":
        lo = np.array([rng.uniform(1.05, 2.0), rng.uniform(-2.0, 2.0)])
        hi = lo + rng.uniform(0.1, 1.0, 2)
    else:
        lo, hi = rng.uniform(-1.5, 0.5, 2), rng.uniform(-0.5, 1.5, 2)
        lo, hi = np.minimum(lo, hi - 0.05), np.maximum(hi, lo + 0.05)
    return np.array([lo[0], lo[1], hi[0], hi[1]])


def pad(p, cap, rng=None):
    """Pad ``(n, 2)`` vertices to ``(cap, 2)`` with junk; with `rng` the padding is scattered."""
    n = len(p)
    slots = np.arange(cap) if rng is None else np.sort(rng.choice(cap, n, replace=False))
    out = np.full((cap, 2), 7.0)
    out[slots[:n]] = p
    mask = np.zeros(cap, bool)
    mask[slots[:n]] = True
    return out, mask


def square(x, y, s=1.0):
    return np.array([[x, y], [x + s, y], [x + s, y + s], [x, y + s]])


def scene(polys, density=2600.0, kinematic=None):
    shapes, c = pack_shapes(polys, density, kinematic=kinematic, max_vertices=12)
    q = jnp.asarray(np.concatenate([c, np.zeros((len(c), 1))], 1))
    return shapes, q


# --------------------------------------------------------------------------------------------
# clip_area


def test_clip_area_matches_shapely():
    rng = np.random.default_rng(1234)
    kinds = ["contain", "cut", "cut", "inside", "miss"]
    cap = 16
    verts, masks, boxes, refs, nonconvex = [], [], [], [], 0
    for i in range(240):
        convex = i % 2 == 0
        p = star_polygon(rng, int(rng.integers(3, 13)), convex)
        poly = Polygon(p)
        assert poly.is_valid
        nonconvex += poly.convex_hull.area > poly.area * (1 + 1e-9)
        window = random_window(rng, kinds[i % len(kinds)])
        v, m = pad(p, cap, rng if i % 3 == 0 else None)
        verts.append(v)
        masks.append(m)
        boxes.append(window)
        refs.append(poly.intersection(shapely_box(*window)).area)
    assert nonconvex >= 80
    got = jax.jit(jax.vmap(M.clip_area))(jnp.asarray(verts), jnp.asarray(masks), jnp.asarray(boxes))
    refs, boxes = np.asarray(refs), np.asarray(boxes)
    box_area = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
    assert np.sum(refs > 0) >= 150 and np.sum(refs == 0) >= 30
    np.testing.assert_array_less(np.abs(np.asarray(got) - refs), 1e-9 * refs + 1e-14 * box_area)


def test_clip_area_simple_cases():
    sq = jnp.asarray(square(0.0, 0.0, 2.0))
    ones = jnp.ones(4, bool)
    assert M.clip_area(sq, ones, jnp.array([1.0, 1.0, 5.0, 5.0])) == pytest.approx(1.0, 1e-14)
    assert M.clip_area(sq, ones, jnp.array([-1.0, -1.0, 3.0, 3.0])) == pytest.approx(4.0, 1e-14)
    assert M.clip_area(sq, ones, jnp.array([0.5, 0.5, 1.0, 1.5])) == pytest.approx(0.5, 1e-14)
    assert M.clip_area(sq, ones, jnp.array([3.0, 0.0, 4.0, 1.0])) == 0.0
    # Clockwise polygons give the negative area; all-padding gives 0.
    assert M.clip_area(sq[::-1], ones, jnp.array([1.0, 1.0, 5.0, 5.0])) == pytest.approx(-1.0)
    assert M.clip_area(sq, jnp.zeros(4, bool), jnp.array([-1.0, -1.0, 3.0, 3.0])) == 0.0


def test_clip_area_gradient_matches_finite_differences():
    rng = np.random.default_rng(7)
    p = jnp.asarray(star_polygon(rng, 9, convex=False))
    m, window = jnp.ones(9, bool), jnp.array([-0.3, -0.5, 0.6, 0.4])
    g = jax.grad(M.clip_area)(p, m, window)
    assert np.all(np.isfinite(np.asarray(g)))
    d = jnp.asarray(rng.normal(size=p.shape))
    h = 1e-6
    fd = (M.clip_area(p + h * d, m, window) - M.clip_area(p - h * d, m, window)) / (2 * h)
    assert float(jnp.sum(g * d)) == pytest.approx(float(fd), rel=1e-6, abs=1e-9)


# --------------------------------------------------------------------------------------------
# porosity


def test_porosity_known_arrangements():
    tiles = [square(x, y) for x in range(3) for y in range(2)]
    wall = np.array([[-1.0, -1.0], [4.0, -1.0], [4.0, 0.5], [-1.0, 0.5]])
    shapes, q = scene(tiles + [wall], kinematic=[False] * 6 + [True])
    assert M.porosity(shapes, q, jnp.array([0.0, 0.0, 3.0, 2.0])) == pytest.approx(0.0, abs=1e-14)
    shapes, q = scene([square(0.0, 0.0)])
    assert M.porosity(shapes, q, jnp.array([0.0, 0.0, 2.0, 2.0])) == pytest.approx(0.75, 1e-14)
    # Rotating the grain about its centre by 90 degrees changes nothing.
    q_rot = q.at[0, 2].set(jnp.pi / 2)
    assert M.porosity(shapes, q_rot, jnp.array([0.0, 0.0, 2.0, 2.0])) == pytest.approx(0.75)


def random_bed(rng, n=40, width=4.0, height=3.0, size=0.4):
    """`n` random star grains (overlaps allowed) of radius <= `size` and a boundary base."""
    polys = [
        star_polygon(
            rng,
            7,
            convex=bool(i % 2),
            center=rng.uniform(0, 1, 2) * (width, height),
            scale=rng.uniform(0.5, 1.0) * size,
        )
        for i in range(n)
    ]
    base = np.array([[-0.5, -0.5], [width + 0.5, -0.5], [width + 0.5, 0.1], [-0.5, 0.1]])
    return scene(polys + [base], kinematic=[False] * n + [True])


@pytest.mark.parametrize("span", [2, 1, None])
def test_local_porosity_consistent_with_global(span):
    # grains <= 0.5 m wide, windows 0.6 x 0.7 m: span 2 takes the sparse path, span 1 overflows
    # and falls back to the dense path, None is dense.
    shapes, q = random_bed(np.random.default_rng(3), size=0.25)
    box = jnp.array([0.2, 0.1, 3.8, 2.9])
    sparse = jax.jit(M._sparse_solid, static_argnums=(3, 4, 5))
    _, overflow = sparse(M._grain_edges(shapes, q), M.grain_mask(shapes), box, 6, 4, span or 2)
    assert bool(overflow) == (span == 1)
    local = M.local_porosity(shapes, q, box, 6, 4, span)
    assert local.shape == (4, 6)
    assert float(jnp.mean(local)) == pytest.approx(float(M.porosity(shapes, q, box)), abs=1e-12)
    dense = M.local_porosity(shapes, q, box, 6, 4, span=None)
    np.testing.assert_allclose(np.asarray(local), np.asarray(dense), rtol=0, atol=1e-12)


def test_local_porosity_windows():
    shapes, q = scene([square(0.0, 0.0), square(1.5, 1.0, 0.5)])
    local = M.local_porosity(shapes, q, jnp.array([0.0, 0.0, 2.0, 2.0]), 2, 2)
    np.testing.assert_allclose(np.asarray(local), [[0.0, 1.0], [1.0, 0.75]], atol=1e-14)


# --------------------------------------------------------------------------------------------
# surface height and settlement


def test_surface_height_hand_made_stack():
    triangle = np.array([[3.0, 0.0], [5.0, 0.0], [5.0, 2.0]])  # top edge y = x - 3
    lid = np.array([[0.0, 5.0], [6.0, 5.0], [6.0, 6.0], [0.0, 6.0]])  # boundary: ignored
    polys = [square(0.0, 0.0), square(0.0, 1.0), square(1.0, 0.0), triangle, lid]
    shapes, q = scene(polys, kinematic=[False] * 4 + [True])
    x_edges = jnp.array([0.0, 1.0, 2.0, 3.5, 4.0, 5.0, 6.0])
    h = M.surface_height(shapes, q, x_edges)
    np.testing.assert_allclose(np.asarray(h[:5]), [2.0, 1.0, 0.5, 1.0, 2.0], atol=1e-14)
    assert h[5] == -jnp.inf
    # A diamond (square rotated 45 degrees) peaks at its top vertex.
    shapes, q = scene([square(-0.5, -0.5)])
    q = q.at[0, 2].set(jnp.pi / 4)
    h = M.surface_height(shapes, q, jnp.array([-1.0, -0.5, 0.5]))
    np.testing.assert_allclose(np.asarray(h), [np.sqrt(0.5) - 0.5, np.sqrt(0.5)], atol=1e-14)
    np.testing.assert_allclose(np.asarray(M.settlement(h, h - 0.1)), [0.1, 0.1], atol=1e-14)


# --------------------------------------------------------------------------------------------
# energies and speeds


def test_energy_cog_speed_against_numpy():
    rng = np.random.default_rng(5)
    shapes, q = random_bed(rng, n=10)
    v = jnp.asarray(rng.normal(size=(11, 3)))
    m, j = np.asarray(shapes.mass)[:10], np.asarray(shapes.inertia)[:10]
    vn = np.asarray(v)[:10]
    ke = 0.5 * np.sum(m * (vn[:, 0] ** 2 + vn[:, 1] ** 2) + j * vn[:, 2] ** 2)
    assert float(M.kinetic_energy(shapes, v)) == pytest.approx(ke, rel=1e-13)
    y = np.asarray(q)[:10, 1]
    assert float(M.cog_height(shapes, q)) == pytest.approx(np.sum(m * y) / np.sum(m), rel=1e-13)
    speed = np.hypot(vn[:, 0], vn[:, 1])
    mean, top = M.speed_stats(shapes, v)
    assert float(mean) == pytest.approx(speed.mean(), rel=1e-13)
    assert float(top) == pytest.approx(speed.max(), rel=1e-13)
    np.testing.assert_array_equal(np.asarray(M.grain_mask(shapes)), [True] * 10 + [False])


# --------------------------------------------------------------------------------------------
# contact statistics: grains 0, 1, 2 and boundary body 3


CONTACTS = dict(
    body_a=jnp.array([0, 0, 1, 1, 3, 0, 1, 2]),
    body_b=jnp.array([1, 1, 0, 2, 2, 2, 1, 0]),
    force=jnp.array(
        [
            [3.0, 4.0],
            [0.0, 1.0],
            [1.0, 0.0],
            [0.0, 2.0],
            [0.0, 5.0],
            [9.0, 9.0],
            [1.0, 1.0],
            [7.0, 7.0],
        ]
    ),
    active=jnp.array([True, True, True, True, True, False, True, False]),
)


def test_coordination_number_hand_made():
    c = CONTACTS
    # distinct valid pairs: {0,1} (3 contacts), {1,2}, {2,3}; (0,2) inactive, (1,1) self
    partners = M.contact_partners(4, c["body_a"], c["body_b"], c["active"])
    np.testing.assert_array_equal(np.asarray(partners), [1, 2, 2, 1])
    z = jax.jit(M.coordination_number, static_argnums=0)(3, c["body_a"], c["body_b"], c["active"])
    assert float(z) == pytest.approx((2 * 2 + 1) / 3)


def test_contact_force_per_grain_hand_made():
    c = CONTACTS
    f = M.contact_force_per_grain(4, c["body_a"], c["body_b"], c["force"], c["active"])
    # inactive contacts and body 1's self contact are ignored
    np.testing.assert_allclose(np.asarray(f), [7.0, 9.0, 7.0, 5.0])


def test_force_chain_segments_hand_made():
    c = CONTACTS
    q = jnp.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 1.0, 0.0], [0.0, -5.0, 0.0]])
    ch = M.force_chain_segments(q, c["body_a"], c["body_b"], c["force"], c["active"])
    assert ch.mask.shape == (8,) and int(jnp.sum(ch.mask)) == 3
    np.testing.assert_array_equal(np.asarray(ch.body[:3]), [[0, 1], [1, 2], [2, 3]])
    np.testing.assert_allclose(np.asarray(ch.magnitude[:3]), [7.0, 2.0, 5.0])
    np.testing.assert_allclose(np.asarray(ch.start[:3]), [[0, 0], [1, 0], [1, 1]])
    np.testing.assert_allclose(np.asarray(ch.end[:3]), [[1, 0], [1, 1], [0, -5]])
    assert np.all(np.asarray(ch.magnitude[3:]) == 0)
    grains_only = M.force_chain_segments(q, **c, n_grains=3)
    assert int(jnp.sum(grains_only.mask)) == 2


# --------------------------------------------------------------------------------------------
# summaries, jit and vmap


def test_summary_and_series_vmap():
    rng = np.random.default_rng(11)
    shapes, q = random_bed(rng, n=12)
    box = jnp.array([0.0, 0.1, 4.0, 3.0])
    t = 5
    qs = q[None] + jnp.asarray(rng.normal(scale=0.05, size=(t,) + q.shape))
    vs = jnp.asarray(rng.normal(size=(t,) + q.shape))
    s = jax.jit(M.series)(shapes, qs, vs, box)
    assert set(s) == {"porosity", "kinetic_energy", "cog_height", "mean_speed", "max_speed"}
    for k in range(t):
        one = M.summary(shapes, qs[k], vs[k], box)
        for name, value in one.items():
            assert value.shape == () and s[name].shape == (t,)
            assert float(s[name][k]) == pytest.approx(float(value), rel=1e-12)


def test_local_porosity_vmap_over_time_and_no_retrace():
    rng = np.random.default_rng(2)
    shapes, q = random_bed(rng, n=12)
    box = jnp.array([0.0, 0.1, 4.0, 3.0])
    qs = q[None] + jnp.asarray(rng.normal(scale=0.05, size=(3,) + q.shape))
    traces = []

    def f(shapes, q, box):
        traces.append(1)
        return M.local_porosity(shapes, q, box, 3, 2)

    batched = jax.jit(jax.vmap(f, (None, 0, None)))
    out = batched(shapes, qs, box)
    batched(shapes, qs + 0.01, box)
    assert out.shape == (3, 2, 3) and len(traces) == 1
    np.testing.assert_allclose(np.asarray(out[1]), np.asarray(f(shapes, qs[1], box)), atol=1e-12)
