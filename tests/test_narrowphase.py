"""Sensitivity-zone narrow phase: seeded random pairs against shapely, and the
edge cases of §3.4, in float64.

Oracles: shapely's point-in-polygon (``contains_xy``) and distance from a vertex to the other
body's boundary (``exterior.distance``), a plain-numpy nearest segment, and the ``"convex"``
mode (§3.5). Bodies are ~0.05 m across and lie within ~2 m of the origin, so depths are
compared to 1e-12 m (a few thousand ulps of the coordinates). The hand-built cases use dyadic
coordinates (exact in binary) wherever a vertex sits exactly on a zone boundary.

Layout of every batch: bodies ``2i`` (A) and ``2i + 1`` (B) form pair ``i``; direction 0 of
:func:`pair_hits` is A's vertices in B, direction 1 B's in A.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import shapely
from helpers import random_convex_polygon, random_nonconvex_polygon, to_shapely, turn_cross

from jaxballast import _narrowphase
from jaxballast._config import Params, PhysicsConfig
from jaxballast._forces import depth, normal_force
from jaxballast._geometry import (
    interior_angles,
    mass_properties,
    pack_shapes,
    validate_polygon,
    vertex_tables,
)
from jaxballast._narrowphase import (
    _take,
    candidate_hits,
    pair_hits,
    to_world,
    vertex_candidates,
    vertex_hits,
)

pytestmark = pytest.mark.usefixtures("strict_promotion")  # conftest.py: float64 on, strict

V = 16  # vertex capacity of every batch: one compiled evaluation per (bodies, pairs, config)
TOL = 1e-12  # m
ZONE = PhysicsConfig(edge_choice="nearest")  # the paper's zone test alone
ENTRY = PhysicsConfig(edge_choice="nearest", entry_test=True)  # zone test + entry test
CONVEX = PhysicsConfig(narrow_phase="convex", edge_choice="nearest")
EXIT = PhysicsConfig()  # the default: the edge through which the vertex's edges leave B first
N_PAIRS = 240  # random pairs per batch: 120 convex-convex, 120 with a non-convex B


@functools.partial(jax.jit, static_argnames="config")
def _hits(shapes, q, idx, mask, config):
    return pair_hits(to_world(shapes, q), idx, mask, config)


_one = jax.jit(vertex_hits, static_argnames="config")


# --- building bodies (m) -----------------------------------------------------------------------


class Batch:
    """Packed bodies (capacity ``V``) at the poses where they were given, paired ``(2i, 2i+1)``."""

    def __init__(self, polygons):
        self.shapes, centroids = pack_shapes(polygons, 2600.0, max_vertices=V)
        self.q = jnp.asarray(np.concatenate([centroids, np.zeros((len(polygons), 1))], axis=1))
        n = len(polygons) // 2
        self.idx = jnp.asarray(np.arange(2 * n).reshape(n, 2), dtype=jnp.int32)
        self.mask = jnp.ones(n, bool)

    def hits(self, config, q=None):
        """:class:`VertexHits` ``(pairs, 2, V)`` as numpy arrays."""
        h = _hits(self.shapes, self.q if q is None else q, self.idx, self.mask, config)
        return jax.tree_util.tree_map(np.asarray, h)

    def world_polygons(self, q=None):
        """World vertices of every body, exactly as the narrow phase sees them."""
        p = np.asarray(to_world(self.shapes, self.q if q is None else q).p)
        return [p[i, :c] for i, c in enumerate(np.asarray(self.shapes.count))]


def _zone_depths(poly):
    """Zone depth of each edge (m) of a world polygon, as :func:`pack_shapes` will set it."""
    return vertex_tables(poly - mass_properties(poly, 1.0)[1])["depth"]


def _inward(poly, k):
    """Start, unit direction, length and inward unit normal of edge ``k``."""
    p, e = poly[k], poly[(k + 1) % len(poly)] - poly[k]
    length = np.linalg.norm(e)
    e = e / length
    return p, e, length, np.array([-e[1], e[0]])


def _place(rng, a, b, frac):
    """Translate A so that its vertex furthest along the inward normal of a random edge k of B
    sits ``frac * delta_k`` behind the middle part of that edge (``frac < 0``: outside)."""
    k = int(rng.integers(len(b)))
    p, e, length, nu = _inward(b, k)
    target = p + rng.uniform(0.15, 0.85) * length * e + frac * _zone_depths(b)[k] * nu
    return a + (target - a[np.argmax(a @ nu)])


def _random_polygons(rng, nonconvex):
    """``(A, B)`` with B non-convex when asked, A convex or not at random."""
    if nonconvex:
        b = random_nonconvex_polygon(rng)
        a = random_nonconvex_polygon(rng) if rng.random() < 0.5 else random_convex_polygon(rng)
    else:
        a, b = random_convex_polygon(rng), random_convex_polygon(rng)
    return a, b


def _mixed(rng, make):
    """``N_PAIRS`` pairs ``[A_0, B_0, A_1, B_1, ...]``, A moved by ``make(rng, a, b)``; the first
    half convex-convex, the second half with a non-convex B."""
    polys = []
    for i in range(N_PAIRS):
        a, b = _random_polygons(rng, nonconvex=i >= N_PAIRS // 2)
        polys += [make(rng, a, b), b]
    return polys


@functools.cache
def _shallow_batch():
    """Random pairs touching at shallow depth: 75 % with A's leading vertex 2-48 % of the zone
    depth inside B, 25 % with it 2-50 % outside (its other vertices fall where they may)."""
    rng = np.random.default_rng(7)

    def make(rng, a, b):
        frac = rng.uniform(0.02, 0.48) if rng.random() < 0.75 else -rng.uniform(0.02, 0.5)
        return _place(rng, a, b, frac)

    return Batch(_mixed(rng, make))


@functools.cache
def _separated_batch():
    """Random pairs split by a line of random direction with a gap of 1e-9 to 1e-2 m."""
    rng = np.random.default_rng(11)

    def make(rng, a, b):
        u = rng.normal(size=2)
        u /= np.linalg.norm(u)
        gap = 10.0 ** rng.uniform(-9, -2)
        return a + (gap + (b @ u).max() - (a @ u).min()) * u

    return Batch(_mixed(rng, make))


# --- the oracle ----------------------------------------------------------------------------------


def _segment_distances(x, poly):
    """Distance ``(m, n)`` from points ``x (m, 2)`` to each edge of ``poly``, and the clamped
    parameter ``t`` in [0, 1] of the foot."""
    a, ab = poly[None], (np.roll(poly, -1, 0) - poly)[None]
    t = np.clip(np.sum((x[:, None] - a) * ab, -1) / np.sum(ab * ab, -1), 0.0, 1.0)
    return np.linalg.norm(x[:, None] - (a + t[..., None] * ab), axis=-1), t


def _oracle(x, poly):
    """Per point: strictly inside (shapely), distance to the boundary (shapely), distances to
    every edge (numpy), nearest edge, and whether the nearest boundary point is a reflex vertex
    (the fan between the two edge normals belongs to the vertex, not to an edge)."""
    shp = to_shapely(poly)
    inside = shapely.contains_xy(shp, x[:, 0], x[:, 1])
    dist = shapely.distance(shp.exterior, shapely.points(x))
    seg, t = _segment_distances(x, poly)
    k = np.argmin(seg, axis=1)
    tk = t[np.arange(len(x)), k]
    corner = np.where(tk <= 0.0, k, np.where(tk >= 1.0, (k + 1) % len(poly), -1))
    fan = (corner >= 0) & (turn_cross(poly)[corner] < 0)
    return inside, dist, seg, k, fan


def _check_direction(h, x, poly, zone_depth, fails, tally):
    """Compare one direction's hits ``h`` (fields ``(V,)``) of vertices ``x`` in ``poly``."""
    n = len(x)
    act, edge, depth, ratio, deep = h.active[:n], h.edge[:n], h.depth[:n], h.ratio[:n], h.deep[:n]
    inside, dist, seg, nearest, fan = _oracle(x, poly)
    own_seg = seg[np.arange(n), edge]
    shallow = inside & ~fan & (dist <= 0.5 * zone_depth[nearest])
    checks = {
        "outside but active or deep": ~inside & (act | deep),
        "active but depth != shapely distance": act & (np.abs(depth - dist) > TOL),
        "active but reported edge not nearest": act & (np.abs(own_seg - depth) > TOL),
        "active but ratio != depth/delta": act & (np.abs(ratio - depth / zone_depth[edge]) > TOL),
        "shallow inside vertex missed": shallow & ~act,
        "deeper than every zone but not deep": inside & (dist > zone_depth.max()) & ~deep,
        "deep and active": deep & act,
        "inactive with data": ~act & ((edge != 0) | (depth != 0.0) | (ratio != 0.0)),
    }
    for name, bad in checks.items():
        if bad.any():
            fails.append((name, np.flatnonzero(bad).tolist(), dist[bad].tolist()))
    tally["shallow"] += int(shallow.sum())
    tally["outside"] += int((~inside).sum())
    tally["fan"] += int((inside & fan).sum())
    tally["deep"] += int(deep.sum())


_COUNTS = ("shallow", "outside", "fan", "deep")  # what _check_direction tallies


def _compare_with_oracle(batch, hits, q=None, check=None, counts=_COUNTS):
    """Run ``check`` (default :func:`_check_direction`) on both directions of every pair;
    returns the failures (tagged with pair and direction) and the tally of ``counts``."""
    check = _check_direction if check is None else check
    polys = batch.world_polygons(q)
    depth = np.asarray(batch.shapes.depth)
    fails, tally = [], dict.fromkeys(counts, 0)
    for i, (ia, ib) in enumerate(np.asarray(batch.idx)):
        for d, (own, other) in enumerate(((ia, ib), (ib, ia))):
            h = jax.tree_util.tree_map(lambda a, i=i, d=d: a[i, d], hits)
            before = len(fails)
            check(h, polys[own], polys[other], depth[other, : len(polys[other])], fails, tally)
            fails[before:] = [(i, d, *f) for f in fails[before:]]
    return fails, tally


# --- random pairs against shapely ---------------------------------------------------------------


def _first_exits(x, a_poly, b_poly):
    """Per vertex ``x[i]`` of A: the point where A's boundary, walked from the vertex along
    either of its two edges (as rays), first meets B's boundary (shapely), and its distance."""
    shp = to_shapely(b_poly).exterior
    n = len(a_poly)
    out, dist = np.full((len(x), 2), np.nan), np.full(len(x), np.inf)
    for i, xi in enumerate(x):
        for nb in (a_poly[(i + 1) % n], a_poly[i - 1]):
            u = (nb - xi) / np.linalg.norm(nb - xi)
            cut = shapely.LineString([xi, xi + 10.0 * u]).intersection(shp)
            for g in getattr(cut, "geoms", [cut]):
                if g.is_empty:
                    continue
                for c in np.asarray(g.coords):
                    s = float(np.dot(c - xi, u))
                    if 1e-13 < s < dist[i]:
                        out[i], dist[i] = c, s
    return out, dist


def _faces(a_poly, i, b_poly, k, x, cos=0.97):
    """Whether one of the two edges of A at its vertex ``i`` faces edge ``k`` of B
    (outward normals antiparallel within ``cos``) and ``x`` projects onto edge k."""
    n = len(a_poly)
    p, e, length, nu = _inward(b_poly, k)
    t = float(np.dot(x - p, e))
    for j in (i, (i - 1) % n):
        _, _, _, nu_a = _inward(a_poly, j)
        if float(np.dot(nu_a, nu)) < -cos and -1e-9 <= t <= length + 1e-9:
            return True
    return False


def _check_exits(h, x, b_poly, zone_depth, fails, tally):
    """The default rule in one direction: every shallow inside vertex acts; its edge holds
    the first exit point of A's boundary (when that edge is within its zone depth), and
    ``Delta`` is the distance to that edge's line, >= 0."""
    n, a_poly = len(x), x
    act, edge, depth = h.active[:n], h.edge[:n], h.depth[:n]
    inside, dist, seg, nearest, _ = _oracle(x, b_poly)
    shallow = inside & (dist <= 0.5 * zone_depth[nearest])
    point, _ = _first_exits(x, a_poly, b_poly)
    for i in np.flatnonzero(shallow):
        if not act[i]:
            fails.append(("shallow inside vertex missed", i))
            continue
        k = int(edge[i])
        p, e, _, nu = _inward(b_poly, k)
        if abs(depth[i] - float(np.dot(nu, x[i] - p))) > TOL or depth[i] < -TOL:
            fails.append(("depth is not the distance to the edge's line", i, depth[i]))
        if _faces(a_poly, i, b_poly, k, x[i]):
            tally["facing"] += 1  # a face of A against edge k, the vertex over it: chosen
            continue
        exit_seg, _ = _segment_distances(point[i][None], b_poly)
        k_exit = int(np.argmin(exit_seg[0]))
        p_x, _, _, nu_x = _inward(b_poly, k_exit)
        if float(np.dot(nu_x, x[i] - p_x)) <= zone_depth[k_exit]:
            tally["exits"] += 1
            if exit_seg[0, k] > 1e-9:
                fails.append(("edge does not hold the first exit", i, k, k_exit))
    tally["shallow"] += int(shallow.sum())
    for i in np.flatnonzero(~inside & act & (depth > TOL)):
        k = int(edge[i])
        p, _, _, nu = _inward(b_poly, k)
        if _faces_into(a_poly, i, b_poly, k, x[i]):  # held past a corner of B
            tally["held outside"] += 1
            if abs(depth[i] - float(np.dot(nu, x[i] - p))) > TOL:
                fails.append(("held: depth is not the distance to the edge's line", i))
        else:
            tally["outside active"] += 1


def _faces_into(a_poly, i, b_poly, k, x, cos=0.97):
    """Whether an edge of A at its vertex ``i`` faces edge ``k`` of B (:func:`_faces`) and
    runs into B's interior (shapely: a part of positive length inside B)."""
    n, shp = len(a_poly), to_shapely(b_poly)
    p, e, length, nu = _inward(b_poly, k)
    t = float(np.dot(x - p, e))
    for j, nb in ((i, a_poly[(i + 1) % n]), ((i - 1) % n, a_poly[i - 1])):
        _, _, _, nu_a = _inward(a_poly, j)
        faces = float(np.dot(nu_a, nu)) < -cos and -1e-9 <= t <= length + 1e-9
        if faces and shapely.LineString([x, nb]).intersection(shp).length > 1e-12:
            return True
    return False


@functools.cache
def _mirrored_batch(sharp=False):
    """Random convex A and its mirror image B across one of A's edges whose end corners are
    not acute (`sharp`: at least one of them acute; the two share that face, corner on
    corner), B pushed into A by ``d`` (2-40 % of the smallest zone depth) along the face's
    normal and shifted along it by ``s`` (0, 1e-12 m, or up to 0.9 d, of either sign), the
    pair turned by a random angle about a random point. Returns the batch and per pair
    ``(d, A's outward unit face normal)``."""
    rng = np.random.default_rng(23)
    polys, info = [], []
    while len(info) < N_PAIRS:
        a = random_convex_polygon(rng)
        angles = np.degrees(interior_angles(a))
        ends = [min(angles[k], angles[(k + 1) % len(a)]) for k in range(len(a))]
        faces = [k for k in range(len(a)) if (ends[k] < 90.0) == sharp]
        if not faces:
            continue
        k = int(rng.choice(faces))
        p, e, _, nu = _inward(a, k)
        n = -nu
        rel = a - p
        b = (p + rel - 2.0 * np.outer(rel @ n, n))[::-1]  # mirror across the face line, CCW
        d = rng.uniform(0.02, 0.4) * min(_zone_depths(a).min(), _zone_depths(b).min())
        s = [0.0, 1e-12, rng.uniform(-0.9, 0.9) * d][len(info) % 3]
        b = b - d * n + s * e
        turn, centre = rng.uniform(0, 2 * np.pi), rng.uniform(-1, 1, size=2)
        rot = np.array([[np.cos(turn), -np.sin(turn)], [np.sin(turn), np.cos(turn)]])
        polys += [(a - centre) @ rot.T + centre, (b - centre) @ rot.T + centre]
        info.append((d, rot @ n))
    return Batch(polys), info


def _net_push(batch, hits, info):
    """Per pair: the sum over its acting contacts of depth times the outward normal of the
    edge, as a force on A, split into its components against A's face normal (the push
    apart) and along the face (sideways), in units of the overlap d."""
    polys = batch.world_polygons()
    out = []
    for i, (d, n) in enumerate(info):
        f = np.zeros(2)
        for direction in (0, 1):
            for v in np.flatnonzero(hits.active[i, direction] & (hits.depth[i, direction] > 0)):
                other = polys[2 * i + 1 - direction]
                _, _, _, nu_k = _inward(other, int(hits.edge[i, direction, v]))
                push = hits.depth[i, direction, v] * -nu_k  # on the vertex's owner
                f += push if direction == 0 else -push
        out.append((-f @ n / d, abs(f @ np.array([-n[1], n[0]])) / d))
    return np.array(out)


@pytest.mark.parametrize("sharp", [False, True], ids=["square_or_obtuse", "acute"])
def test_faces_meeting_face_to_face_are_pushed_apart_along_their_normal(sharp):
    """Random convex pairs overlapping face to face (the mirrored batch: equal faces whose
    corners coincide or are offset by less than the overlap, in any orientation; corners of
    90 degrees or more, or at least one acute). With the default rule every pair is pushed
    apart along the face normal by two contacts or more at depth d, one at each end of the
    overlap (a face of the vertex lies against the other face, so that face is chosen),
    with a sideways part below 0.35 of the push, none when the corners coincide. With acute
    corners the end of the overlap can have no vertex of either body inside the other (its
    corners are edge crossings): the vertex behind the facing edge, just outside the other
    body, acts there. The batch has such vertex-free pairs."""
    batch, info = _mirrored_batch(sharp)
    push = _net_push(batch, batch.hits(EXIT), info)
    assert np.all(push[:, 0] >= 1.9), np.sort(push[:, 0])[:5]  # two contacts at depth d
    coincident = np.arange(len(info)) % 3 < 2
    np.testing.assert_allclose(push[coincident, 1], 0.0, atol=1e-6)
    assert np.all(push[:, 1] <= 0.35 * push[:, 0]), np.max(push[:, 1] / push[:, 0])
    if sharp:
        polys = [to_shapely(p) for p in batch.world_polygons()]
        vertex_free = sum(
            not any(polys[2 * i + 1 - j].contains(shapely.Point(x)) for j in (0, 1)
                    for x in np.asarray(polys[2 * i + j].exterior.coords))
            for i in range(len(info))
        )  # fmt: skip
        assert vertex_free >= 10, vertex_free
        return
    # the paper's rule leaves some pairs nearly without a push (the corner contacts found
    # behind the side edges at a small depth)
    weak = _net_push(batch, batch.hits(ZONE), info)[:, 0] < 0.5
    assert weak.sum() >= 5, weak.sum()


@pytest.mark.parametrize("turn", [0.0, 2.1], ids=["as_built", "turned"])
def test_exit_rule_on_random_shallow_pairs_matches_shapely(turn):
    """The default rule on the random shallow pairs, as built and with every pair turned
    about the origin: each shallow inside vertex acts, behind the edge of B where its own
    edges first leave B (shapely's ray intersections), at Delta = its distance to that edge's
    line (>= 0); no vertex outside B has a positive depth."""
    batch = _shallow_batch()
    q = np.asarray(batch.q)
    rot = np.array([[np.cos(turn), -np.sin(turn)], [np.sin(turn), np.cos(turn)]])
    q = jnp.asarray(np.concatenate([q[:, :2] @ rot.T, q[:, 2:] + turn], axis=1))
    counts = ("shallow", "exits", "facing", "held outside", "outside active")
    fails, tally = _compare_with_oracle(batch, batch.hits(EXIT, q), q, _check_exits, counts)
    assert not fails, fails[:5]
    checked = tally["exits"] + tally["facing"]
    assert tally["shallow"] >= 150 and checked >= 0.9 * tally["shallow"], tally
    assert tally["outside active"] == 0, tally


def test_shallow_penetrations_match_shapely():
    """Active <=> inside and shallow; Delta = distance to B's boundary; the edge is nearest."""
    batch = _shallow_batch()
    fails, tally = _compare_with_oracle(batch, batch.hits(ZONE))
    assert not fails, fails[:5]
    # The sweep is not vacuous: hundreds of shallow hits, many more vertices outside.
    assert tally["shallow"] >= 150 and tally["outside"] >= 10 * tally["shallow"], tally


def test_entry_test_only_removes_hits():
    """With the entry test on, the hits are a subset of the zone-only ones, unchanged; on shallow
    random contacts it keeps most of them (the placed vertex points into B)."""
    batch = _shallow_batch()
    zone, entry = batch.hits(ZONE), batch.hits(ENTRY)
    assert not np.any(entry.active & ~zone.active)
    both = entry.active
    np.testing.assert_array_equal(entry.edge[both], zone.edge[both])
    np.testing.assert_array_equal(entry.depth[both], zone.depth[both])
    assert both.sum() >= 0.8 * zone.active.sum(), (both.sum(), zone.active.sum())


def test_separated_pairs_have_no_hits():
    """A line with a gap of 1e-9 to 1e-2 m between the grains: no vertex is active or deep."""
    batch = _separated_batch()
    for config in (ZONE, ENTRY, CONVEX):
        h = batch.hits(config)
        assert not h.active.any() and not h.deep.any(), config
        assert not h.depth.any() and not h.ratio.any()


def _rigid_motion(q, angle, shift):
    """Poses of all bodies after rotating the whole scene by ``angle`` about the origin and
    translating it by ``shift``."""
    c, s = np.cos(angle), np.sin(angle)
    rot = np.array([[c, -s], [s, c]])
    q = np.asarray(q)
    return jnp.asarray(np.concatenate([q[:, :2] @ rot.T + shift, q[:, 2:] + angle], axis=1))


@pytest.mark.parametrize("angle, shift", [(0.7, (0.3, -1.1)), (-2.9, (-0.8, 0.45))])
def test_rigid_motion_invariance(angle, shift):
    """Same active set, edges, deep flags; Delta and ratio equal to 1e-12 after a rigid motion
    of both grains; and the moved scene still passes the shapely oracle."""
    batch = _shallow_batch()
    moved_q = _rigid_motion(batch.q, angle, np.asarray(shift))
    for config in (ZONE, ENTRY):
        ref, moved = batch.hits(config), batch.hits(config, moved_q)
        np.testing.assert_array_equal(moved.active, ref.active)
        np.testing.assert_array_equal(moved.deep, ref.deep)
        np.testing.assert_array_equal(moved.edge, ref.edge)
        np.testing.assert_allclose(moved.depth, ref.depth, rtol=0, atol=TOL)
        np.testing.assert_allclose(moved.ratio, ref.ratio, rtol=0, atol=1e-10)
    fails, _ = _compare_with_oracle(batch, batch.hits(ZONE, moved_q), moved_q)
    assert not fails, fails[:5]


def test_zone_equals_convex_mode_on_convex_pairs():
    """On convex pairs, wherever the convex mode finds Delta < delta/2, the zone
    mode finds the same edge and depth; the zone mode finds nothing the convex mode does not."""
    batch = _shallow_batch()
    zone, conv = batch.hits(ZONE), batch.hits(CONVEX)
    half = N_PAIRS // 2  # pairs [0, half) are convex-convex
    zone, conv = (jax.tree_util.tree_map(lambda a: a[:half], h) for h in (zone, conv))
    idx = np.asarray(batch.idx)[:half]
    other = np.stack([idx[:, 1], idx[:, 0]], axis=1)[:, :, None]  # body owning the edges
    delta = np.asarray(batch.shapes.depth)[other, conv.edge]
    shallow = conv.active & (conv.depth < 0.5 * delta)
    assert shallow.sum() >= 100
    np.testing.assert_array_equal(zone.active[shallow], True)
    np.testing.assert_array_equal(zone.edge[shallow], conv.edge[shallow])
    np.testing.assert_allclose(zone.depth[shallow], conv.depth[shallow], rtol=0, atol=1e-15)
    assert not np.any(zone.active & ~conv.active)
    np.testing.assert_array_equal(zone.edge[zone.active], conv.edge[zone.active])
    np.testing.assert_allclose(zone.depth[zone.active], conv.depth[zone.active], atol=1e-15)
    # Convex mode: no zone cap, no deep flag, no ratio.
    assert not conv.deep.any() and not conv.ratio.any()


# --- hand-built pairs -------------------------------------------------------------------------
# Dyadic sizes: B is the square of half side H centred at the origin; its edges are
# 0 bottom, 1 right, 2 top, 3 left (CCW from (-H, -H)).

H = 2.0**-4  # 62.5 mm
A_ = 2.0**-6  # 15.6 mm, the half width of the rhombus probes


def _square(half, centre=(0.0, 0.0)):
    c = np.asarray(centre, float)
    return c + half * np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])


def _rhombus(tip, direction, width=1.0):
    """CCW rhombus with its sharp vertex (``2 atan(width / 2)``: 53 degrees) at ``tip`` (vertex
    0), its body lying along ``direction`` ("up", "down", "left", "right" or a vector ``u``):
    it points the opposite way. Length ``4 |u| A_``, width ``2 width |u| A_``."""
    axes = {"up": (0, 1), "down": (0, -1), "left": (-1, 0), "right": (1, 0)}
    u = np.asarray(axes.get(direction, direction) if isinstance(direction, str) else direction,
                   float)  # fmt: skip
    w = width * np.array([u[1], -u[0]])  # u rotated by -90 degrees
    return np.asarray(tip, float) + A_ * np.array([0 * u, 2 * u + w, 4 * u, 2 * u - w])


def _pair(a, b, config, exact=True):
    """Hits ``(2, V)`` of the single pair (A, B), and the packed bodies. ``exact``: the
    coordinates are dyadic, so the world vertices are bit-for-bit the given ones."""
    batch = Batch([a, b])
    for got, want in zip(batch.world_polygons(), (a, b), strict=True):
        np.testing.assert_allclose(got, validate_polygon(want), rtol=0, atol=0 if exact else 1e-15)
    return jax.tree_util.tree_map(lambda x: x[0], batch.hits(config)), batch


def test_notch_mouth_is_not_a_contact():
    """A vertex in a narrow notch, outside B but within delta of the notch walls and bottom, is
    not reported (in any mode), and its precondition holds: it is that close."""
    w, top, bottom = 0.01, 0.1, 0.05
    b = np.array([(-0.1, 0), (0.1, 0), (0.1, top), (w / 2, top), (w / 2, bottom),
                  (-w / 2, bottom), (-w / 2, top), (-0.1, top)])  # fmt: skip
    delta = _zone_depths(b)
    for tip in [(0.0, 0.095), (0.0, 0.06), (0.004, 0.051), (-0.0045, 0.07)]:
        a = np.array([tip, (0.001, 0.15), (-0.001, 0.15)])  # a sliver down into the notch
        inside, dist, _, k, _ = _oracle(np.asarray([tip]), b)
        assert not inside[0] and dist[0] < delta[k[0]]
        assert not to_shapely(a).intersects(to_shapely(b).exterior)  # only the tip is near
        for config in (ZONE, ENTRY, CONVEX):
            h, _ = _pair(a, b, config, exact=False)
            assert not h.active.any() and not h.deep.any(), (tip, config)


def test_zone_reaching_past_a_thin_body_is_not_a_contact():
    """A thin trapezoid whose long edge's zone (uncapped: no vertex projects onto it) reaches
    beyond the far edge: a vertex just outside the far edge is in that zone, yet not a hit."""
    b = np.array([(0.0, 0.0), (0.1, 0.0), (0.15, 0.002), (-0.05, 0.002)])
    tip = np.array([0.05, 0.003])
    assert _zone_depths(b)[0] > tip[1]  # inside edge 0's band (its bisectors are ~vertical)
    a = tip + np.array([(0.0, 0.0), (0.01, 0.03), (-0.01, 0.03)])
    for config in (ZONE, ENTRY):
        h, _ = _pair(a, b, config, exact=False)
        assert not h.active.any() and not h.deep.any()
    # Control: just inside the far edge, it is found behind the far edge.
    h, _ = _pair(a - np.array([0.0, 0.0015]), b, ZONE, exact=False)
    assert h.active[0, 0] and h.edge[0, 0] == 2 and abs(h.depth[0, 0] - 0.0005) < TOL


# L-shaped B: the reflex vertex 3 at (0.04, 0.04) joins edge 2 (top of the arm, interior below)
# and edge 3 (side of the post, interior to the left).
ELL = np.array([(0, 0), (0.1, 0), (0.1, 0.04), (0.04, 0.04), (0.04, 0.1), (0, 0.1)], float)


@pytest.mark.parametrize(
    "tip, direction, edge",
    [((0.045, 0.037), "up", 2), ((0.037, 0.045), "right", 3), ((0.043, 0.0385), "up", 2)],
)
def test_vertex_near_a_reflex_vertex(tip, direction, edge):
    """Inside B next to its reflex vertex, within one edge's slab: reported behind the nearest
    edge with Delta = shapely's distance (not the depth behind the other edge's line)."""
    a = _rhombus(tip, direction, width=0.1)  # a 5.7-degree sliver: only its tip is in B
    inside, dist, _, nearest, fan = _oracle(np.asarray([tip]), ELL)
    assert inside[0] and not fan[0] and nearest[0] == edge
    for config in (ZONE, ENTRY):
        h, _ = _pair(a, ELL, config, exact=False)
        assert h.active[0, 0] and h.edge[0, 0] == edge and abs(h.depth[0, 0] - dist[0]) < TOL
        assert h.active.sum() == 1 and not h.deep.any()


@pytest.mark.parametrize("tip", [(0.0365, 0.038), (0.038, 0.0365)])
def test_vertex_in_the_fan_of_a_reflex_vertex(tip):
    """Documented limitation (the fan between the two perpendiculars belongs to
    the vertex): a tip inside B whose nearest boundary point is B's reflex vertex is in no zone,
    so it is flagged deep and gets no force. The contact is still caught by the reverse pass:
    B's reflex vertex is inside A, near A's tip, at shapely's distance. (The two tips, on
    either side of the inner bisector, would be claimed by edge 3 or edge 2 if the reflex end
    were bounded by the bisector instead of the perpendicular.)"""
    tip = np.asarray(tip)
    a = tip + np.array([(0, 0), (0.03, 0.01), (0.04, 0.04), (0.01, 0.03)])
    inside, _, _, _, fan = _oracle(tip[None], ELL)
    assert inside[0] and fan[0]
    for config in (ZONE, ENTRY):
        h, _ = _pair(a, ELL, config, exact=False)
        assert not h.active[0].any() and h.deep[0, 0] and h.deep[0].sum() == 1
        assert h.active[1].sum() == 1 and h.active[1, 3]
        x = ELL[3:4]
        _, dist, seg, _, _ = _oracle(x, validate_polygon(a))
        assert abs(h.depth[1, 3] - dist[0]) < TOL and abs(seg[0, h.edge[1, 3]] - dist[0]) < TOL


def test_vertex_exactly_on_an_edge_gives_zero_force():
    """A vertex exactly on B's edge has Delta = 0, so with damping off the normal
    force is exactly 0 whatever dDelta/dt; just inside, Delta = c * depth (continuous)."""
    b = _square(H)
    m_star = jnp.asarray(1.0)
    off = PhysicsConfig(damping=False)
    for tip, direction in [((0.0, -H), "down"), ((0.0, H), "up"), ((H, 2.0**-5), "right")]:
        h, _ = _pair(_rhombus(tip, direction), b, ZONE)
        # The crossing-number rule is half open, so an on-edge vertex may count as inside or
        # not; either way its depth is exactly 0.
        assert h.depth[0, 0] == 0.0 and h.ratio[0, 0] == 0.0 and not h.deep[0, 0]
        assert not h.active[0, 1:].any() and not h.active[1].any()
        for ddelta in (-0.3, 0.0, 0.3):
            lam = normal_force(jnp.asarray(h.depth[0, 0]), jnp.asarray(ddelta), m_star,
                               Params(), off)  # fmt: skip
            assert float(lam) == 0.0
    # With the dashpot on, an approaching vertex at Delta = 0 jumps to mu dDelta/dt > 0 (the
    # onset jump of §3.4); the onset ramp removes it.
    zero, v = jnp.asarray(0.0), jnp.asarray(0.3)
    assert float(normal_force(zero, v, m_star, Params(), PhysicsConfig())) > 0.0
    assert float(normal_force(zero, v, m_star, Params(), PhysicsConfig(onset_ramp=True))) == 0.0
    s = 2.0**-20
    h, _ = _pair(_rhombus((0.0, -H + s), "down"), b, ZONE)
    assert h.active[0, 0] and h.edge[0, 0] == 0 and h.depth[0, 0] == s
    lam = normal_force(jnp.asarray(h.depth[0, 0]), jnp.asarray(0.0), m_star, Params(), off)
    assert float(lam) == pytest.approx(2000.0**2 * s, rel=1e-14)


def test_vertex_exactly_on_a_bisector_is_counted_once():
    """A tip on B's corner bisector is at the same depth behind edges 1 and 2: it is reported
    once, deterministically, behind the first of them (edge 1); with the entry test behind the
    edge it came through (edge 2, it points down). The convex mode also takes edge 1."""
    s = 2.0**-9
    a = _rhombus((H - s, H - s), "up")
    for config, edge in [(ZONE, 1), (ENTRY, 2), (CONVEX, 1)]:
        for _ in range(2):
            h, _ = _pair(a, _square(H), config)
            assert h.active.sum() == 1 and h.active[0, 0], config
            assert h.edge[0, 0] == edge and h.depth[0, 0] == s, config


def test_vertex_in_the_zones_of_two_bodies():
    """A tip inside two overlapping squares B and C is a contact with each (two real
    contacts), each behind that body's top edge at its own depth."""
    s, t = 2.0**-9, 2.0**-10
    a = _rhombus((H - s, H - t), "up")
    b, c = _square(H), _square(H, (2 * H - 2.0**-8, 0.0))  # overlapping strip 2^-8 wide
    shapes, q = _three([a, b, c])
    idx = jnp.asarray([[0, 1], [0, 2], [0, 1], [0, 1]], dtype=jnp.int32)  # 4 pairs: see _three
    mask = jnp.asarray([True, True, False, False])
    for config in (ZONE, ENTRY):
        h = _hits(shapes, q, idx, mask, config)
        assert bool(h.active[0, 0, 0]) and bool(h.active[1, 0, 0])
        assert int(h.edge[0, 0, 0]) == 2 and int(h.edge[1, 0, 0]) == 2
        assert float(h.depth[0, 0, 0]) == t and float(h.depth[1, 0, 0]) == t
        assert int(h.active[:, 0].sum()) == 2 and not h.active[:, 1].any()


@pytest.mark.parametrize(
    "half, centre_x, count",
    [(H, H, (1, 1)), (H / 2, 0.0, (2, 0)), (2 * H, 0.0, (0, 2))],
    ids=["offset", "narrower", "wider"],
)
def test_parallel_faces(half, centre_x, count):
    """Documented: face-to-face overlap s gives only vertex contacts: offset
    equal squares 1 + 1 (a corner of each in the other), a narrower top square 2 + 0, a wider
    one 0 + 2. All at Delta = s behind the facing edge (B's top 2, A's bottom 0), so the face
    stiffness depends on how many corners overlap."""
    s = 2.0**-8
    a = _square(half, (centre_x, H - s + half))
    for config in (ZONE, ENTRY):
        h, _ = _pair(a, _square(H), config)
        assert tuple(h.active.sum(axis=1)) == count, config
        np.testing.assert_array_equal(h.depth[h.active], s)
        np.testing.assert_array_equal(h.edge[0][h.active[0]], 2)
        np.testing.assert_array_equal(h.edge[1][h.active[1]], 0)
        assert not h.deep.any()


def test_aligned_equal_faces_with_the_paper_rule_meet_at_zero_depth():
    """The paper's rule (``edge_choice="nearest"``) on equal, exactly aligned squares
    overlapping by s: the corners of the first body that reach into the other lie on its side
    edges (on the boundary: they count in the pair's first direction only), nearest the side
    edges at Delta = 0: no force. Shifted sideways by eps < s, the two corners inside are
    nearer the side edges than the facing edges: Delta = eps, a sideways force only."""
    s, eps = 2.0**-8, 2.0**-20
    h, _ = _pair(_square(H, (0.0, 2 * H - s)), _square(H), ZONE)
    assert tuple(h.active.sum(axis=1)) == (2, 0)
    np.testing.assert_array_equal(h.depth, 0.0)
    h, _ = _pair(_square(H, (eps, 2 * H - s)), _square(H), ZONE)
    assert tuple(h.active.sum(axis=1)) == (1, 1)
    np.testing.assert_array_equal(h.depth[h.active], eps)
    assert h.edge[0][h.active[0]].tolist() == [3] and h.edge[1][h.active[1]].tolist() == [1]


@pytest.mark.parametrize("turn", [0.0, 0.3, 1.0, 2.5])
@pytest.mark.parametrize("shift", [0.0, 2.0**-30, 2.0**-20, -(2.0**-20)])
def test_aligned_equal_faces_push_along_their_normal(turn, shift):
    """The default rule on the same squares, shifted sideways by ``shift`` (0 to below the
    overlap s) and the pair turned about the origin: two corners act, one at each end of the
    overlap, each at Delta = s behind the facing edge (B's top edge, A's bottom edge), so the
    faces' normal carries the overlap whatever the rounding of the turned coordinates."""
    s = 2.0**-8
    rot = np.array([[np.cos(turn), -np.sin(turn)], [np.sin(turn), np.cos(turn)]])
    a = _square(H, (shift, 2 * H - s)) @ rot.T
    b = _square(H) @ rot.T
    h, _ = _pair(a, b, EXIT, exact=turn == 0.0)
    assert int(h.active.sum()) == 2, h.active
    np.testing.assert_allclose(h.depth[h.active], s, rtol=1e-9)
    facing = {(0, 2), (1, 0)}  # A's vertices behind B's top edge, B's behind A's bottom edge
    for direction, vertex in zip(*np.nonzero(h.active), strict=True):
        assert (int(direction), int(h.edge[direction, vertex])) in facing


def test_deeper_than_the_zone_is_flagged():
    """Just below delta: active, ratio ~ 1. Beyond delta: not active, flagged deep, no data."""
    b = _square(H)
    delta = float(_zone_depths(b)[2])
    for frac in (0.5, 0.999, 0.999999):
        h, _ = _pair(_rhombus((0.0, H - frac * delta), "up"), b, ENTRY)
        assert h.active[0, 0] and h.edge[0, 0] == 2 and not h.deep.any()
        assert abs(h.ratio[0, 0] - frac) < 1e-12 and abs(h.depth[0, 0] - frac * delta) < TOL
    for frac in (1.000001, 1.25, 1.6):  # A's other vertices stay outside
        h, _ = _pair(_rhombus((0.0, H - frac * delta), "up"), b, ENTRY)
        assert not h.active.any() and h.deep[0, 0] and h.deep.sum() == 1
        assert h.depth[0, 0] == 0.0 and h.ratio[0, 0] == 0.0


def test_entry_test_drops_a_vertex_that_did_not_enter_through_its_zone():
    """A tip pointing left (it came in through B's right edge) that now
    sits in the zone of B's top edge. The zone test alone reports it behind the top edge; the
    entry test drops it. Control: the same tip pointing down is kept by both."""
    s = 2.0**-8
    tip = (H - 3 * s, H - s)
    h_zone, _ = _pair(_rhombus(tip, "right"), _square(H), ZONE)
    h_entry, _ = _pair(_rhombus(tip, "right"), _square(H), ENTRY)
    assert h_zone.active[0, 0] and h_zone.edge[0, 0] == 2 and h_zone.depth[0, 0] == s
    assert not h_entry.active[0, 0]
    assert not h_entry.deep[0, 0]  # it is in a zone, only not through its entry edge
    for config in (ZONE, ENTRY):
        h, _ = _pair(_rhombus(tip, "up"), _square(H), config)
        assert h.active[0, 0] and h.edge[0, 0] == 2 and h.depth[0, 0] == s


@pytest.mark.parametrize("side", [1.0, -1.0], ids=["right-end", "left-end"])
def test_entry_test_needs_the_crossing_within_the_edge(side):
    """The tip is nearest B's top edge and its outer bisector points into B through that edge's
    line (nu . b > 0), but the line crosses it beyond the corner (t < 0 at the right end,
    t > l at the left): the entry test drops it. Control: a steeper approach crossing within
    the edge is kept."""
    s = 2.0**-9
    tip = (side * (H - 2 * s), H - s)
    shallow, steep = (side * 0.75, 0.25), (side * 0.25, 0.75)  # crossings at x = +-(H + s)
    h, _ = _pair(_rhombus(tip, shallow), _square(H), ZONE)
    assert h.active[0, 0] and h.edge[0, 0] == 2 and h.depth[0, 0] == s
    h, _ = _pair(_rhombus(tip, shallow), _square(H), ENTRY)
    assert not h.active[0, 0] and not h.deep[0, 0]
    h, _ = _pair(_rhombus(tip, steep), _square(H), ENTRY)
    assert h.active[0, 0] and h.edge[0, 0] == 2 and h.depth[0, 0] == s


@pytest.mark.parametrize(
    "vertices",
    [
        [(0, 0), (0.1, 0), (0.1, 0), (0, 0.1)],
        [(0, 0), (0.1, 0), (0.1 + 1e-13, 1e-13), (0, 0.1)],
        [(0, 0), (0.1, 0), (0.1, 0.1), (0, 0.1), (0, 0)],
    ],
    ids=["repeated", "near-repeated", "closed-ring"],
)
def test_degenerate_edges_are_rejected(vertices):
    """Edges must have l_k > eps; a repeated point is refused at construction."""
    with pytest.raises(ValueError, match="repeated point"):
        validate_polygon(np.asarray(vertices, float))
    with pytest.raises(ValueError, match="repeated point"):
        pack_shapes([_square(H), np.asarray(vertices, float)], 2600.0)


# --- pair_hits plumbing ---------------------------------------------------------------------------


def _three(polys):
    """Three packed bodies and their poses (used with 4 pairs: one compiled evaluation)."""
    shapes, centroids = pack_shapes(polys, 2600.0, max_vertices=V)
    return shapes, jnp.asarray(np.concatenate([centroids, np.zeros((3, 1))], axis=1))


def _three_bodies():
    """Offset overlapping squares A, B (one corner of each in the other) and a far body C."""
    s = 2.0**-8
    return _three([_square(H, (H, 2 * H - s)), _square(H), _square(H, (1.0, 1.0))])


def test_pair_hits_directions_and_mask():
    """Direction 0 is vertices of idx[:, 0] in idx[:, 1], direction 1 the reverse (equal to
    vertex_hits on the taken bodies); a swapped pair swaps the directions; masked pairs and a
    far pair are inactive, with zero data."""
    shapes, q = _three_bodies()
    idx = jnp.asarray([[0, 1], [1, 0], [0, 2], [0, 1]], dtype=jnp.int32)
    mask = jnp.asarray([True, True, True, False])
    h = jax.tree_util.tree_map(np.asarray, _hits(shapes, q, idx, mask, ENTRY))
    world = to_world(shapes, q)
    ab = _one(_take(world, 0), _take(world, 1), ENTRY)
    ba = _one(_take(world, 1), _take(world, 0), ENTRY)
    assert int(ab.active.sum()) == 1 and int(ba.active.sum()) == 1
    for field in ("active", "edge", "depth", "ratio", "deep"):
        get = lambda x, f=field: np.asarray(getattr(x, f))
        np.testing.assert_array_equal(get(h)[0, 0], get(ab))
        np.testing.assert_array_equal(get(h)[0, 1], get(ba))
        np.testing.assert_array_equal(get(h)[1, 0], get(ba))
        np.testing.assert_array_equal(get(h)[1, 1], get(ab))
    for p in (2, 3):  # far pair; masked pair (the same geometry as pair 0)
        assert not h.active[p].any() and not h.deep[p].any()
        assert not h.depth[p].any() and not h.ratio[p].any()
        np.testing.assert_array_equal(h.edge[p], 0)  # VertexHits: edge 0 if inactive


def test_pair_hits_vmaps_over_a_batch_of_poses():
    """vmap of (to_world, pair_hits) over a batch of poses equals one call per pose: A is lifted
    so the overlap is 2^-8, 2^-9, 2^-10 m, then separated by 1 mm."""
    shapes, q = _three_bodies()
    idx = jnp.asarray([[0, 1], [0, 2], [1, 2], [1, 0]], dtype=jnp.int32)
    mask = jnp.asarray([True, True, True, False])
    lifts = jnp.asarray([0.0, 2.0**-9, 3 * 2.0**-10, 2.0**-8 + 1e-3])
    qs = jax.vmap(lambda d: q.at[0, 1].add(d))(lifts)
    batched = jax.jit(jax.vmap(lambda qq: pair_hits(to_world(shapes, qq), idx, mask, ENTRY)))(qs)
    for i in range(len(lifts)):
        single = _hits(shapes, qs[i], idx, mask, ENTRY)
        leaves = zip(*map(jax.tree_util.tree_leaves, (batched, single)), strict=True)
        for a, b in leaves:
            np.testing.assert_array_equal(np.asarray(a[i]), np.asarray(b))
    depth = np.asarray(batched.depth[:, 0]).max(axis=(1, 2))
    np.testing.assert_allclose(depth, [2.0**-8, 2.0**-9, 2.0**-10, 0.0], rtol=0, atol=1e-15)
    assert np.asarray(batched.active).sum(axis=(2, 3)).tolist() == [[2, 0, 0, 0]] * 3 + [[0] * 4]


@pytest.mark.parametrize("config", [EXIT, CONVEX], ids=["exit", "convex-nearest"])
def test_candidate_hits_in_blocks_equal_pair_hits_slot_by_slot(config):
    """The compact path on the slots of the 240 shallow pairs (240 x 2 x 16 = 7680 rows less
    the last 37, so the blocks of ``_BLOCK`` end with a part; the rows that are not candidates
    of :func:`vertex_candidates` made invalid) gives the numbers :func:`pair_hits` gives, bit
    for bit, with the approach gap on: the cheap first pass keeps every row the full test
    finds active or deep. Every slot of :func:`pair_hits` that is not a candidate is all
    zeros."""
    batch, gap = _shallow_batch(), 1e-4
    world = to_world(batch.shapes, batch.q)
    pairs, v = batch.idx.shape[0], V
    p, d, k = (a.reshape(-1) for a in np.meshgrid(np.arange(pairs), [0, 1], np.arange(v),
                                                   indexing="ij"))  # fmt: skip
    idx = np.asarray(batch.idx)
    rows = p.size - 37
    p, d, k = p[:rows], d[:rows], k[:rows]
    owner, other = idx[p, d], idx[p, 1 - d]
    assert owner.size > _narrowphase._BLOCK and owner.size % _narrowphase._BLOCK
    cand = np.asarray(vertex_candidates(world, batch.idx, batch.mask, gap))[p, d, k]
    valid = np.asarray(batch.mask)[p] & cand
    got = jax.jit(candidate_hits, static_argnames="config")(
        world, jnp.asarray(owner), jnp.asarray(other), jnp.asarray(k), jnp.asarray(valid),
        config=config, gap=gap, first=jnp.asarray(d == 0),
    )  # fmt: skip
    want = jax.jit(pair_hits, static_argnames="config")(world, batch.idx, batch.mask, config, gap)
    assert int(np.sum(want.active)) > pairs // 2  # the batch does touch
    assert cand.sum() < 0.9 * cand.size  # the box filter does drop slots
    for field in ("active", "edge", "depth", "ratio", "deep"):
        a = np.asarray(getattr(got, field))
        b = np.asarray(getattr(want, field)).reshape(-1)[:rows]
        np.testing.assert_array_equal(a, b, err_msg=field)


# --- float32 far from the origin ------------------------------------------------------------------


def _cast(tree, dtype):
    to = lambda a: a.astype(dtype) if jnp.issubdtype(a.dtype, jnp.floating) else a  # noqa: E731
    return jax.tree_util.tree_map(to, tree)


def test_float32_far_from_the_origin_finds_the_float64_contacts_of_the_same_state():
    """Shallow contacts (A's leading vertex 1e-7 to 1e-5 m inside B) of a pile 3 m from the
    origin, where float32 rounds world coordinates at 2.4e-7 m. The float32 narrow phase and
    force law agree with float64 evaluated on the same state (the float32 poses and shapes,
    exactly): the same vertices in contact, behind the same edges, the same deep, and depths
    within 1e-8 m. The tests and the force law read offsets from B's centroid; computed from
    world coordinates, 4 of the 7680 slots differed in contact and the depths' error was
    4.7e-8 m at the median, 2.3e-7 m at most (now 1.1e-10 and 3.4e-9 m)."""
    rng = np.random.default_rng(5)

    def make(rng, a, b):
        return _place(rng, a, b, 10.0 ** rng.uniform(-5, -3))  # of a zone depth of ~1e-2 m

    polys = [p + np.array([3.0, 1.5]) for p in _mixed(rng, make)]
    batch = Batch(polys)
    shapes32, q32 = _cast(batch.shapes, jnp.float32), _cast(batch.q, jnp.float32)
    shapes64, q64 = _cast(shapes32, jnp.float64), _cast(q32, jnp.float64)  # the same numbers
    h32, h64 = (
        jax.tree_util.tree_map(np.asarray, _hits(s, q, batch.idx, batch.mask, EXIT))
        for s, q in ((shapes32, q32), (shapes64, q64))
    )
    lead = h64.active[:, 0].any(axis=1)
    assert lead.sum() > 0.8 * N_PAIRS  # nearly every pair touches in float64
    np.testing.assert_array_equal(h32.active, h64.active)
    np.testing.assert_array_equal(h32.edge, h64.edge)
    np.testing.assert_array_equal(h32.deep, h64.deep)  # (the few deep ones: far vertices)
    on = h64.active & (h64.depth > 0)
    err = np.abs(h32.depth[on] - h64.depth[on])
    assert err.max() < 1e-8, np.sort(err)[-5:]  # m; a grain's offsets round at ~4e-9
    # the force law's depth of each of those contacts, recomputed from the poses
    p, d, k = np.nonzero(on)
    a, b = np.asarray(batch.idx)[p, d], np.asarray(batch.idx)[p, 1 - d]
    edge = h64.edge[p, d, k]

    def law(s, q):
        return jax.vmap(
            lambda i, j, v, e: depth(q[i], q[j], s.rho[i, v], s.rho[j, e], s.e[j, e])[0]
        )(a, b, k, edge)

    law32, law64 = np.asarray(law(shapes32, q32)), np.asarray(law(shapes64, q64))
    np.testing.assert_allclose(law64, h64.depth[on], rtol=1e-9)
    assert np.abs(law32 - law64).max() < 1e-8
