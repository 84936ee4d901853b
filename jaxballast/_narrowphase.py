r"""Sensitivity-zone narrow phase: which vertex of one polygon is inside the other, and how deep.

For a vertex ``x`` of body A and edge ``k`` of body B (``d = x - p_k``, world axes):

- depth ``d^e_k = nu_k . d`` with ``nu_k = perp(e_k)`` the inward normal;
- start bound ``b_k x d >= 0`` at a convex vertex k (the bisector), ``e_k . d >= 0`` at a
  reflex one;
- end bound ``(x - p_{k+1}) x b_{k+1} >= 0`` at a convex vertex k+1, ``e_k . d <= l_k`` at a
  reflex one;
- zone ``0 <= d^e_k <= delta_k`` and both bounds;
- optional entry test: A's outer bisector at ``x`` points into B through edge k
  (``nu_k . b^A > 0``) and crosses the edge inside ``0 <= t <= l_k``.

A vertex counts only when it is inside B (crossing-number test), so a zone that reaches
past the far side of a thin body cannot pick up outside points. The ``"convex"`` variant
takes a vertex as inside when every edge depth is ``>= 0`` (no zone cap).

**Which edge** (``PhysicsConfig.edge_choice``):

- ``"exit"`` (default): first, a *facing* edge: an edge of B (in the band) that the vertex
  projects onto and that one of A's two edges at the vertex lies against (outward normals
  antiparallel within 14 degrees), the shallowest such: the overlap of two nearly aligned
  faces, pushed apart along the faces' normal whatever the angles of their corners.
  Otherwise walk from the vertex along A's two edges (as rays ``x + s u``); the
  edge of B through which the first of them leaves B (``n_k . u > 0`` at
  ``s = Delta_k / (n_k . u)``, the crossing on the edge), among the edges whose band holds
  the vertex (``0 <= Delta_k <= delta_k``). This is the edge A's boundary crosses next to the
  vertex, i.e. the side of the overlap the vertex belongs to: at a corner of an overlap
  between aligned or nearly aligned faces (two squares stacked with collinear sides, offset
  by less than they overlap) it is the facing edge, at depth = the overlap, where the
  nearest edge would be the side edge at depth 0 (or the offset) and the stack would sink
  through itself. It needs no bisector bounds, so a vertex next to a reflex corner of B
  (in no zone) is held too. Where no ray leaves through a band edge, the nearest zone.
  ``Delta >= 0`` always: a ray leaving B through edge k starts on its inner side.
  **Past a sharp corner**: a vertex *outside* B counts too when it is behind a facing edge
  of B (within its band, projecting onto it, ``Delta > 0``) and its own facing edge runs
  into B within its length: at a face-to-face overlap that reaches past a corner of B
  sharper than 90 degrees the overlap's end is an edge crossing, with no vertex of either
  body inside the other, and the vertex at the end of the face is the contact there. Such
  a vertex lies at most ``delta cos(alpha)`` outside B (``alpha`` the corner's angle), by
  which B's candidate box is grown (:func:`bounding_boxes`). A corner over a corner of B
  behind a facing edge (up to rounding) counts in the pair's first direction only, so
  coincident corners give one contact.
- ``"nearest"``: the paper's rule, the shallowest of the zones holding the vertex (ties:
  the first edge), so a vertex on a bisector is never counted twice (``"convex"``: the
  smallest depth).

**On the boundary.** A vertex within the boundary tolerance (``1e-9`` of an edge length in
float64; see below) of B's boundary counts as
inside when A is the first body of its pair and as neither inside nor approaching when it
is the second: for exactly aligned faces (every corner of the overlap on the other body's
boundary, inside or not by rounding) the pair then has the same two contacts as when the
faces are slightly offset, in any orientation.

**Approaching.** A vertex outside B within ``gap`` (``Capacity.gap``) of its boundary is
listed behind the edge it faces (the smallest ``|Delta_k| + 2 (distance past the edge's
ends)``) at its negative depth; the force law gives it no force until it touches.

**In B's frame.** Every test reads positions relative to B's centroid: ``x - c_B = r_A +
(c_A - c_B)`` and ``p_k - c_B = r_B``, with ``r`` a vertex's rotated body-frame offset and
``c`` a centroid. The difference of the centroids comes first, so the numbers compared are
of the size of a grain, not of the world coordinates: in float32 a pile a few metres from
the origin rounds its world coordinates at about ``1e-7`` m, the order of a resting
contact's depth, while a grain's offsets round about a hundred times finer. The boundary
tolerance is ``max(1e-9, 4 eps)`` of an edge's length (``eps`` the dtype's machine epsilon),
so in float32 too it covers the rounding of these offsets.

Everything is vmapped over pairs, both directions and all vertices; an ordered pair (A, B)
costs one ``(V, V)`` table.

The stepping path does not test every slot: :func:`vertex_candidates` keeps the vertices that
lie in the other body's (slightly grown) bounding box, the only ones that can be inside it, and
:func:`candidate_hits` runs the same per-vertex test (:func:`_vertex_hit`) on that compact list
only, giving those slots the numbers :func:`pair_hits` would (all other slots are zero). Past
one block of candidates it first keeps, by a cheap test, the candidates that can be active or
deep (:func:`_may_act`), and runs the full test on those.

The method is the sensitivity-zone vertex-in-polygon test described above.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from ._buffers import nonzero
from ._config import PhysicsConfig
from ._geometry import Shapes, rotate_by, rotation

__all__ = [
    "WorldShapes", "to_world", "VertexHits", "vertex_hits", "pair_hits", "bounding_boxes",
    "vertex_candidates", "candidate_hits",
]  # fmt: skip


class WorldShapes(eqx.Module):
    """Vertex tables rotated into the world frame for the current poses (one per body).

    Shapes: ``r`` (each vertex relative to the body's centroid, rotated but not translated),
    ``e``, ``nu``, ``b``, ``b_next`` ``(bodies, V, 2)``; ``c`` ``(bodies, 2)`` the centroids;
    ``y_next`` ``(bodies, V)`` the y of each edge's end (the next valid vertex's) relative to
    the centroid, as ``r``; the scalar tables are those of :class:`Shapes`; ``reach``
    ``(bodies, 1)`` (m) how far outside the body a vertex held past one of its acute corners
    can lie (:func:`_reach`; the same in every pose). The pair tests read ``r`` and ``c``
    (see the module notes); the world vertices :attr:`p` are for world boxes.
    """

    r: Float[Array, "bodies V 2"]
    c: Float[Array, "bodies 2"]
    y_next: Float[Array, "bodies V"]
    e: Float[Array, "bodies V 2"]
    nu: Float[Array, "bodies V 2"]
    b: Float[Array, "bodies V 2"]
    b_next: Float[Array, "bodies V 2"]
    length: Float[Array, "bodies V"]
    depth: Float[Array, "bodies V"]
    convex: Bool[Array, "bodies V"]
    convex_next: Bool[Array, "bodies V"]
    vmask: Bool[Array, "bodies V"]
    reach: Float[Array, "bodies 1"]

    @property
    def p(self) -> Float[Array, "bodies V 2"]:
        """World vertices ``r + c`` (m)."""
        return self.r + self.c[..., None, :]


def to_world(shapes: Shapes, q: Float[Array, "bodies 3"]) -> WorldShapes:
    """Rotate and translate the vertex tables of every body to poses ``q = (x, y, phi)``."""
    cs = rotation(q[:, 2, None])  # one (cos, sin) buffer for the four tables
    turn = lambda a: rotate_by(cs, a)
    e = turn(shapes.e)
    r = turn(shapes.rho)
    return WorldShapes(
        r=r,
        c=q[:, :2],
        y_next=jnp.take_along_axis(r[..., 1], _next(shapes.vmask), axis=-1),
        e=e,
        nu=jnp.stack([-e[..., 1], e[..., 0]], -1),
        b=turn(shapes.bisector),
        b_next=turn(shapes.bisector_next),
        length=shapes.length,
        depth=shapes.depth,
        convex=shapes.convex,
        convex_next=shapes.convex_next,
        vmask=shapes.vmask,
        reach=_reach(shapes.e, shapes.depth, shapes.vmask),
    )


class VertexHits(eqx.Module):
    """Per vertex of the owning body: is it inside the other body, behind which edge, how deep.

    Shapes ``(..., V)``: `active` bool; `edge` int (edge index of the other body, 0 if
    inactive); `depth` penetration ``Delta`` (m, 0 if inactive); `ratio` ``Delta / delta``;
    `deep` the vertex is inside the other polygon but in none of its zones (deeper than the
    zone depth: reported, it gets no force).
    """

    active: Bool[Array, "... V"]
    edge: Int[Array, "... V"]
    depth: Float[Array, "... V"]
    ratio: Float[Array, "... V"]
    deep: Bool[Array, "... V"]

    def masked(self, keep: Bool[Array, "..."]) -> VertexHits:
        """The hits with the entries where ``keep`` is False made inactive and zeroed."""
        return VertexHits(
            active=self.active & keep,
            edge=jnp.where(keep, self.edge, 0),
            depth=jnp.where(keep, self.depth, 0.0),
            ratio=jnp.where(keep, self.ratio, 0.0),
            deep=self.deep & keep,
        )


def _cross(a, b):
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _dot(a, b):
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1]


def _take(w: WorldShapes, i) -> WorldShapes:
    return jax.tree_util.tree_map(lambda a: a[i], w)


def _inside(y, depth, y0, y1, vmask):
    """Crossing-number point-in-polygon of a point of height ``y`` in B, from its edge depths
    ``depth (V,)`` (``nu_k . (x - p_k)``) and the heights ``y0``, ``y1`` ``(V,)`` of the edges'
    ends (``vmask`` the valid edges): the ray from ``x`` towards ``+x`` crosses edge k when
    the edge straddles the ray's line (its ends compared as stored, so two edges meeting at a
    vertex agree) and ``x`` lies on the inner side of an upward edge (``depth > 0``) or the
    outer side of a downward one (``depth < 0``); no division. A point within rounding of an
    edge may go either way: callers treat it as on the boundary."""
    straddle = (y0 > y) != (y1 > y)
    hits = straddle & jnp.where(y1 > y0, depth > 0.0, depth < 0.0) & vmask
    return (jnp.sum(hits, dtype=jnp.int32) & 1) == 1  # odd (& 1: fewer operations than % 2)


def vertex_hits(
    wa: WorldShapes,
    wb: WorldShapes,
    config: PhysicsConfig,
    gap: float = 0.0,
    on_boundary: bool = True,
) -> VertexHits:
    """Vertices of one body (A, tables ``(V, ...)``) against the edges of another (B);
    vertices outside B but within `gap` (m) of its boundary are listed as approaching. A
    vertex on B's boundary (within the rounding tolerance) counts as inside when
    `on_boundary` (the first body of a pair), as neither inside nor approaching otherwise.

    Returns a :class:`VertexHits` of shape ``(V,)``.
    """

    def one(x, b_a, e_a, lengths_a, valid_a):
        return _vertex_hit(x, b_a, e_a, lengths_a, valid_a, wb, config, gap, on_boundary)

    lengths = jnp.stack([wa.length, _incoming_lengths(wa.length, wa.vmask)], axis=-1)
    return jax.vmap(one)(_offset(wa.r, wa.c, wb.c), wa.b, wa.e, lengths, wa.vmask)


def _offset(r_a, c_a, c_b):
    """A's vertices ``r_a (..., 2)`` (relative to its centroid ``c_a (2,)``) relative to B's
    centroid ``c_b (2,)``: the centroids' difference first (see the module notes)."""
    return r_a + (c_a - c_b)


def _next(vmask: Bool[Array, "... V"]) -> Int[Array, "... V"]:
    """Index of the vertex after each vertex, cyclic over the valid ones (0 at padding)."""
    v = jnp.arange(vmask.shape[-1])
    count = jnp.sum(vmask, axis=-1, keepdims=True)
    return jnp.where(v + 1 < count, v + 1, 0)


def _previous(vmask: Bool[Array, "... V"]) -> Int[Array, "... V"]:
    """Index of the vertex before each vertex, cyclic over the valid ones (0 at padding of
    an empty body)."""
    v = jnp.arange(vmask.shape[-1])
    count = jnp.sum(vmask, axis=-1, keepdims=True)
    return jnp.maximum(jnp.where(v == 0, count - 1, v - 1), 0)


def _incoming_lengths(length: Float[Array, "... V"], vmask: Bool[Array, "... V"]):
    """Length of the edge that ends at each vertex (edge k - 1, cyclic over the valid
    vertices) ``(..., V)``; 0 at padding."""
    return jnp.where(vmask, jnp.take_along_axis(length, _previous(vmask), axis=-1), 0.0)


# Geometric tolerance as a fraction of each edge's length: a vertex this close to B's
# boundary counts as on it (inside), so a configuration of exactly collinear faces does not
# depend on how the rounding of its coordinates falls. At least four machine epsilons of the
# dtype: the offsets the tests compare round at about one epsilon of a grain's size.
_ON_EDGE = 1e-9


def _on_edge(length):
    """The boundary tolerance (m) of edges of lengths ``length`` (see :data:`_ON_EDGE`)."""
    return max(_ON_EDGE, 4.0 * float(jnp.finfo(length.dtype).eps)) * length


def _rays(b_a, e_a):
    """The two directions ``(2, 2)`` along A's edges away from its vertex, the outgoing edge
    ``e_a`` and the reverse of the incoming one, and the two edges' outward normals
    ``(2, 2)``. The incoming edge is ``e_a``'s reflection about the outer bisector ``b_a``
    (``b_a`` bisects the two outward normals)."""
    n = jnp.stack([e_a[1], -e_a[0]])  # outward normal of the outgoing edge
    n_prev = 2.0 * _dot(b_a, n) * b_a - n
    e_prev = jnp.stack([-n_prev[1], n_prev[0]])
    return jnp.stack([e_a, -e_prev]), jnp.stack([n, n_prev])


# A face of A lies against edge k of B when their outward normals are antiparallel within
# this cosine (about 14 degrees).
_FACING = 0.97


def _ray_crossings(depth, t, wb: WorldShapes, rays, tol):
    """Where A's two edges, walked from the vertex as rays ``x + s u`` (``rays (2, 2)``),
    cross the lines of B's edges: per ray and edge ``(2, V)``, the distance ``s``, the rate
    ``n_k . u`` (> 0: the ray leaves B through edge k, < 0: it enters) and whether the
    crossing ``t_k + s e_k . u`` lies on the edge. ``depth``, ``t`` ``(V,)`` are the vertex's
    edge depths and along-edge coordinates; ``Delta_k = 0`` is reached at
    ``s = Delta_k / (n_k . u)``."""
    n_dot = -(rays[:, None, 0] * wb.nu[None, :, 0] + rays[:, None, 1] * wb.nu[None, :, 1])
    e_dot = rays[:, None, 0] * wb.e[None, :, 0] + rays[:, None, 1] * wb.e[None, :, 1]
    crosses = jnp.abs(n_dot) > 1e-12
    s = depth[None, :] / jnp.where(crosses, n_dot, 1.0)
    t_cross = t[None, :] + s * e_dot
    on_edge = (t_cross >= -tol[None, :]) & (t_cross <= wb.length[None, :] + tol[None, :])
    return s, n_dot, on_edge & crosses & (s >= -tol[None, :])


def _exits(s, n_dot, on_edge, band):
    """Per edge of B ``(V,)``: the distance along A's boundary, walking from the vertex along
    A's two edges, at which it leaves B through that edge (``inf`` where it does not, or
    where not ``band``); the nearer of the two rays. Arguments from
    :func:`_ray_crossings`."""
    ok = band[None, :] & (n_dot > 1e-12) & on_edge
    return jnp.min(jnp.where(ok, s, jnp.inf), axis=0)


def _enters(s, n_dot, on_edge, lengths):
    """Per ray ``(2,)``: whether A's edge along it (of length ``lengths (2,)``) enters B,
    crossing B's boundary inward within its length. Arguments from :func:`_ray_crossings`."""
    ok = (n_dot < -1e-12) & on_edge & (s <= lengths[:, None])
    return jnp.any(ok, axis=1)


def _in_box(x, wb: WorldShapes, gap):
    """Whether ``x (2,)`` (relative to B's centroid) lies in B's grown bounding box
    (:func:`bounding_boxes`)."""
    lo, hi = _box(wb.r, wb.vmask, wb.reach, gap)
    return jnp.all((x >= lo) & (x <= hi))


def _vertex_hit(
    x,
    b_a,
    e_a,
    lengths_a,
    valid_a,
    wb: WorldShapes,
    config: PhysicsConfig,
    gap: float = 0.0,
    on_boundary=True,
    in_box=None,
) -> VertexHits:
    """One vertex ``x (2,)`` of A relative to B's centroid (:func:`_offset`), with its outer
    bisector ``b_a (2,)``, its outgoing edge direction ``e_a (2,)``, the lengths ``(2,)`` of
    its outgoing and incoming edges (m) and validity, against the ``V`` edges of B (tables
    ``(V, ...)``, relative to B's centroid: ``r``, ``y_next``);
    `on_boundary` (bool): whether a vertex on B's boundary counts as inside; `in_box` (bool):
    whether the vertex is in B's grown box (:func:`bounding_boxes`; None: test it here; a
    candidate of :func:`vertex_candidates` is, by its selection)
    Returns a :class:`VertexHits` of scalars (see the module notes for the rules)."""
    d = x[None, :] - wb.r  # (V, 2) from each edge start of B
    depth = _dot(wb.nu, d)
    t = _dot(wb.e, d)
    valid = valid_a & wb.vmask
    tol = _on_edge(wb.length)
    off = t - jnp.clip(t, 0.0, wb.length)  # along-edge distance past the edge's ends
    dist2 = jnp.where(valid, depth**2 + off**2, jnp.inf)  # squared distance to each edge
    touching = jnp.any(dist2 <= tol**2)  # on B's boundary, up to rounding
    if config.narrow_phase == "convex":
        within = jnp.all(jnp.where(wb.vmask, depth >= 0.0, True))
        cap = jnp.full_like(depth, jnp.inf)
    else:
        within = _inside(x[1], depth, wb.r[:, 1], wb.y_next, wb.vmask)
        cap = wb.depth
    inside = valid_a & jnp.where(touching, on_boundary, within)
    band = valid & (depth >= -tol) & (depth <= cap)
    # the paper's rule: of the zones holding the vertex, the shallowest (convex: min depth)
    if config.narrow_phase == "convex":
        zone = band
    else:
        start_ok = jnp.where(wb.convex, _cross(wb.b, d) >= 0.0, t >= 0.0)
        d_end = d - wb.length[:, None] * wb.e
        end_ok = jnp.where(wb.convex_next, _cross(d_end, wb.b_next) >= 0.0, t <= wb.length)
        zone = band & start_ok & end_ok
    # deep: inside but beyond every zone, before the entry test (which only drops hits)
    unreached = ~jnp.any(zone) if config.edge_choice == "nearest" else ~jnp.any(band)
    if config.entry_test:
        entered = _entry_ok(b_a[None, :], wb.e, wb.nu, d, wb.length)
        band, zone = band & entered, zone & entered
    # One selection over the edges by (tier, value): inside, a facing edge (tier 0, by
    # depth), else the first exit (1, by distance along A's edges), else the nearest zone
    # (2, by depth); outside, the edge the vertex faces (0, by |Delta| + 2 x its distance
    # past the edge's ends, so at a corner the edge it faces wins), kept when within `gap`.
    none = jnp.full_like(depth, 3)
    outside = ~inside & ~touching & valid_a
    if config.edge_choice == "exit":
        rays, normals = _rays(b_a, e_a)
        s, n_dot, on_edge = _ray_crossings(depth, t, wb, rays, tol)
        first = _exits(s, n_dot, on_edge, band)
        # n_A . n_k < -cos, with n_k = -nu_k: n_A . nu_k > cos; per ray (2, V)
        facing = normals[:, None, 0] * wb.nu[None, :, 0] + normals[:, None, 1] * wb.nu[None, :, 1]
        facing = facing > _FACING
        over = band & (t >= -tol) & (t <= wb.length + tol)
        along = over & jnp.any(facing, axis=0)
        exits = jnp.isfinite(first)
        tier_in = jnp.where(along, 0, jnp.where(exits, 1, jnp.where(zone, 2, none)))
        value_in = jnp.where(~along & exits, first, depth)
        # outside, yet behind a facing edge that its own facing edge runs into B beside: the
        # end of a face-to-face overlap past a corner of B sharper than 90 degrees
        entering = facing & _enters(s, n_dot, on_edge, lengths_a)[:, None]
        past = over & (depth > tol) & jnp.any(entering, axis=0)
        in_box = _in_box(x, wb, gap) if in_box is None else in_box
        held = outside & jnp.any(past) & in_box
        tier_in = jnp.where(held, jnp.where(past, 0, none), tier_in)
    else:
        tier_in, value_in = jnp.where(zone, 0, none), depth
        held = jnp.zeros((), bool)
    faces = valid & (depth <= tol)
    acts = inside | held
    tier = jnp.where(acts, tier_in, jnp.where(outside & faces, 0, none))
    value = jnp.where(acts, value_in, jnp.abs(depth) + 2.0 * jnp.abs(off))
    best = jnp.min(tier)
    edge = jnp.argmin(jnp.where(tier == best, value, jnp.inf))
    chosen = jnp.arange(depth.shape[0]) == edge
    found = best < 3
    if config.edge_choice == "exit":
        # a corner of A over a corner of B (up to rounding) behind a facing edge: counted in
        # the pair's first direction only, so coincident corners give one contact, not two
        corner = over & (jnp.minimum(jnp.abs(t), jnp.abs(t - wb.length)) <= tol)
        found &= on_boundary | ~(acts & (best == 0) & jnp.any(corner & chosen))
    penetrating = acts & found
    approaching = outside & ~held & found & (dist2[edge] <= gap**2)
    active = penetrating | approaching
    delta = jnp.where(active, depth[edge], 0.0)
    if config.narrow_phase == "convex":
        ratio = jnp.zeros_like(delta)  # no zone cap
    else:
        ratio = jnp.where(penetrating, jnp.maximum(delta, 0.0) / wb.depth[edge], 0.0)
    deep = inside & unreached
    return VertexHits(active, jnp.where(active, edge, 0).astype(jnp.int32), delta, ratio, deep)


def _entry_ok(b_a, e, nu, d, length):
    """The vertex's outer bisector ``b_a`` points into B through edge k and crosses it within
    the edge: ``nu.b_a > 0`` and ``0 <= t <= l`` with ``t = (d x b_a)/(e x b_a)``."""
    den = _cross(e, b_a)  # = nu . b_a
    safe = jnp.where(jnp.abs(den) > 1e-12, den, 1.0)
    t_cross = _cross(d, b_a) / safe
    return (den > 1e-12) & (t_cross >= 0.0) & (t_cross <= length)


def pair_hits(
    world: WorldShapes,
    idx: Int[Array, "P 2"],
    mask: Bool[Array, " P"],
    config: PhysicsConfig,
    gap: float = 0.0,
) -> VertexHits:
    """Both directions for every pair: vertices of ``idx[:, 0]`` in ``idx[:, 1]`` (direction 0)
    and vertices of ``idx[:, 1]`` in ``idx[:, 0]`` (direction 1).

    Returns :class:`VertexHits` of shape ``(P, 2, V)``; rows with ``mask`` False are inactive.
    """

    def one(i, j):
        wi, wj = _take(world, i), _take(world, j)
        h0 = vertex_hits(wi, wj, config, gap, True)
        h1 = vertex_hits(wj, wi, config, gap, False)
        return jax.tree_util.tree_map(lambda a, b: jnp.stack([a, b]), h0, h1)

    return jax.vmap(one)(idx[:, 0], idx[:, 1]).masked(mask[:, None, None])


# --- the compacted path: only vertices that can be inside the other body get the edge test ---

# A vertex outside the world box of a body, grown by this fraction of the box's extent, cannot
# be inside it (nor in the kernel the "convex" test accepts), whatever the rounding.
_BOX_MARGIN = 1e-3


def _box(p, vmask, reach, gap):
    """Grown axis-aligned box ``(lo, hi)`` of the valid vertices ``p (..., V, 2)``: by
    ``_BOX_MARGIN`` of its larger side, by `gap` and by the reach of its acute corners
    (:func:`_reach`)."""
    valid = vmask[..., None]
    lo = jnp.min(jnp.where(valid, p, jnp.inf), axis=-2)
    hi = jnp.max(jnp.where(valid, p, -jnp.inf), axis=-2)
    grow = _BOX_MARGIN * jnp.max(hi - lo, axis=-1, keepdims=True) + gap + reach
    return lo - grow, hi + grow


def _reach(e, depth, vmask):
    """How far ``(..., 1)`` (m) a vertex held behind a facing edge past a corner sharper than
    90 degrees can lie outside the body: ``delta cos(alpha)`` at a corner of interior angle
    ``alpha``, the largest over the corners (0 where none is acute). ``e (..., V, 2)``,
    ``depth``, ``vmask`` ``(..., V)`` the edge tables."""
    prev = _previous(vmask)
    e_prev = jnp.take_along_axis(e, prev[..., None], axis=-2)
    depth_prev = jnp.take_along_axis(depth, prev, axis=-1)
    cos = -jnp.sum(e_prev * e, axis=-1)  # cos of the interior angle at vertex k
    reach = jnp.where(vmask & (cos > 0.0), cos * jnp.maximum(depth, depth_prev), 0.0)
    return jnp.max(reach, axis=-1, keepdims=True)


def bounding_boxes(
    world: WorldShapes, gap: float = 0.0
) -> tuple[Float[Array, "bodies 2"], Float[Array, "bodies 2"]]:
    """World axis-aligned box ``(lo, hi)`` (m) of every body's valid vertices, grown by
    ``_BOX_MARGIN`` of its larger side, by `gap` (m) and by the reach of its acute corners
    (a vertex held past one lies outside the body)."""
    return _box(world.p, world.vmask, world.reach, gap)


def vertex_candidates(
    world: WorldShapes, idx: Int[Array, "P 2"], mask: Bool[Array, " P"], gap: float = 0.0
) -> Bool[Array, "P 2 V"]:
    """Slots of :func:`pair_hits` that can be active or deep: valid vertices of ``idx[p, d]``
    inside the grown box of ``idx[p, 1 - d]`` (rows with ``mask`` False: none). Every other
    slot of :func:`pair_hits` (with the same `gap`) is all zeros."""
    lo, hi = bounding_boxes(world, gap)
    x, y = world.p[..., 0], world.p[..., 1]
    other = idx[:, ::-1]

    def inside(axis_values, axis):
        v = axis_values[idx]  # (P, 2, V)
        return (v >= lo[other, axis][..., None]) & (v <= hi[other, axis][..., None])

    return inside(x, 0) & inside(y, 1) & world.vmask[idx] & mask[:, None, None]


def candidate_hits(
    world: WorldShapes,
    owner: Int[Array, " K"],
    other: Int[Array, " K"],
    vertex: Int[Array, " K"],
    valid: Bool[Array, " K"],
    config: PhysicsConfig,
    gap: float = 0.0,
    first: Bool[Array, " K"] | None = None,
) -> VertexHits:
    """Vertex ``vertex[k]`` of body ``owner[k]`` against the edges of body ``other[k]``, for a
    compact list of candidate slots: the same numbers :func:`pair_hits` gives those slots.
    The valid rows must be candidates of :func:`vertex_candidates` (with the same `gap`):
    each vertex is taken to lie in the other body's grown box.

    Beyond one block of ``_BLOCK`` rows, two passes. A cheap one (:func:`_may_act`: edge
    depths, distances and the inside test) keeps the rows that can be active or deep, a
    superset by construction; the full test (:func:`_vertex_hit`) runs on the kept rows only,
    compacted. Both passes visit blocks of rows only up to the last row they need (a loop
    whose trip count is traced), so the cost follows the number of candidates, not the
    capacity ``K``. Up to one block, the full test runs on every row in one vectorised pass
    (the same numbers; a smaller program to compile).

    Detection is not differentiated (the force law recomputes depths from the poses of the
    listed contacts): the inputs are cut from the gradient, so the loops need no adjoint.

    Returns :class:`VertexHits` of shape ``(K,)``; rows with ``valid`` False are inactive."""
    world = jax.lax.stop_gradient(world)
    table = _edge_table(world)
    first = jnp.ones_like(valid) if first is None else first
    lengths = jnp.stack([world.length, _incoming_lengths(world.length, world.vmask)], axis=-1)
    n_rows = valid.shape[0]

    def vertex_of(owner, other, vertex, valid):  # relative to the other body's centroid
        x = _offset(world.r[owner, vertex], world.c[owner], world.c[other])
        return x, world.vmask[owner, vertex] & valid

    def full(owner, other, vertex, valid, first):  # one row's full test
        x, valid_a = vertex_of(owner, other, vertex, valid)
        b_a, e_a = world.b[owner, vertex], world.e[owner, vertex]
        rows = _from_table(table[other])  # one gather of (17, V) rows
        lengths_a = lengths[owner, vertex]
        return _vertex_hit(x, b_a, e_a, lengths_a, valid_a, rows, config, gap, first, True)

    if n_rows <= _BLOCK:  # one block: the full test on every row (a smaller program)
        return jax.vmap(full)(owner, other, vertex, valid, first).masked(valid)

    near_table = _near_table(world, config)

    def near(args):
        owner, other, vertex, valid = args
        x, valid_a = vertex_of(owner, other, vertex, valid)
        return _may_act(x, valid_a, near_table[other], config, gap)

    keep = _in_blocks(near, (owner, other, vertex, valid), _last(valid))
    row = nonzero(keep, n_rows)  # the kept rows first, in order; then n_rows
    one = lambda r: full(owner[r], other[r], vertex[r], keep[r], first[r])
    safe = jnp.minimum(row, n_rows - 1)
    hits = _in_blocks(one, safe, jnp.sum(keep, dtype=jnp.int32))
    back = lambda a: jnp.zeros_like(a).at[row].set(a, mode="drop", unique_indices=True)
    return jax.tree_util.tree_map(back, hits).masked(valid)


def _may_act(x, valid_a, rows: Float[Array, "8 V"], config: PhysicsConfig, gap: float):
    """Whether :func:`_vertex_hit` can find the vertex ``x (2,)`` (relative to B's centroid)
    active or deep against B (``rows``: B's :func:`_near_table`): it is inside B, on or
    within `gap` of its boundary, or (``"exit"``) in the band of an edge of B that it
    projects onto, where a vertex past a sharp corner is held. The bounds are those of
    :func:`_vertex_hit`, widened by a rounding margin, so the set is a superset. Returns a
    bool scalar."""
    px, py, y_next, ex, ey, length, cap, vmask = rows
    vmask = vmask > 0.5
    dx, dy = x[0] - px, x[1] - py
    depth = -ey * dx + ex * dy  # nu . d with nu = perp(e), as _vertex_hit computes it
    t = ex * dx + ey * dy
    valid = valid_a & vmask
    tol = _on_edge(length)
    off = t - jnp.clip(t, 0.0, length)
    dist2 = jnp.where(valid, depth**2 + off**2, jnp.inf)
    reach2 = (1.0 + 1e-6) * jnp.maximum(gap**2, (2.0 * tol) ** 2)
    close = jnp.any(dist2 <= reach2)
    if config.narrow_phase == "convex":
        within = jnp.all(jnp.where(vmask, depth >= 0.0, True))
    else:
        within = _inside(x[1], depth, py, y_next, vmask)
    keep = within | close
    if config.edge_choice == "exit":
        over = (t >= -2.0 * tol) & (t <= length + 2.0 * tol)
        keep |= jnp.any(valid & over & (depth > 0.5 * tol) & (depth <= cap + tol))
    return valid_a & keep


def _columns(*tables) -> Float[Array, "bodies C V"]:
    """Per-body tables ``(bodies, V)`` or ``(bodies, V, 2)`` (as two columns) stacked into one
    ``(bodies, C, V)`` array, the booleans as 0/1: a candidate gathers its other body with
    one row gather. Each column is a contiguous run of ``V`` (stacking along the last axis
    instead is several times slower to build on CPU)."""
    cols = []
    for a in tables:
        a = a.astype(tables[0].dtype)
        cols += [a[..., 0], a[..., 1]] if a.ndim == 3 else [a]
    return jnp.stack(cols, axis=1)


def _near_table(world: WorldShapes, config: PhysicsConfig) -> Float[Array, "bodies 8 V"]:
    """What :func:`_may_act` reads of each body (:func:`_columns`): ``r`` (2), ``y_next``,
    ``e`` (2), ``length``, the zone cap (``depth``; ``inf`` for ``"convex"``) and ``vmask``;
    a narrower gather than :func:`_edge_table`'s."""
    cap = jnp.full_like(world.depth, jnp.inf) if config.narrow_phase == "convex" else world.depth
    return _columns(world.r, world.y_next, world.e, world.length, cap, world.vmask)


def _last(valid: Bool[Array, " K"]) -> Int[Array, ""]:
    """One past the last True row of ``valid`` (0 if none)."""
    return jnp.max(jnp.where(valid, jnp.arange(1, valid.shape[0] + 1, dtype=jnp.int32), 0))


def _edge_table(world: WorldShapes) -> Float[Array, "bodies 17 V"]:
    """The edge tables of every body (:func:`_columns`). ``nu`` is stored, not recomputed
    from ``e`` where it is read: the depths then round as in :func:`pair_hits`, bit for bit
    (an expression fused with its consumer may be contracted differently)."""
    reach = jnp.broadcast_to(world.reach, world.length.shape)
    return _columns(
        world.r, world.y_next, world.e, world.nu, world.b, world.b_next, world.length,
        world.depth, world.convex, world.convex_next, world.vmask, reach,
    )  # fmt: skip


def _from_table(rows: Float[Array, "17 V"]) -> WorldShapes:
    """The :class:`WorldShapes` of one body back from its :func:`_edge_table` rows, in its
    own centroid's frame (``c = 0``: the pair tests read ``r``)."""
    pair = lambda k: jnp.stack([rows[k], rows[k + 1]], -1)
    return WorldShapes(
        r=pair(0), c=jnp.zeros(2, rows.dtype), y_next=rows[2], e=pair(3),
        nu=pair(5), b=pair(7), b_next=pair(9), length=rows[11], depth=rows[12],
        convex=rows[13] > 0.5, convex_next=rows[14] > 0.5, vmask=rows[15] > 0.5,
        reach=rows[16, 0:1],
    )  # fmt: skip


# Rows per block of :func:`candidate_hits`: the block's tables stay in cache, and a block
# past the rows in use is skipped.
_BLOCK = 512


def _in_blocks(fn, args, count: Int[Array, ""]):
    """``fn`` of one row, vmapped over the leading axis ``K`` of ``args``, for the rows
    ``< count`` only: a loop over blocks of ``_BLOCK`` rows (fewer when ``K`` is smaller) that
    stops after the block holding row ``count - 1``. The rows it does not visit are zeros
    (the program holds ``fn`` once, whatever ``K``)."""
    n = jax.tree_util.tree_leaves(args)[0].shape[0]
    size = min(_BLOCK, n)
    n_blocks = -(-n // size)
    pad = n_blocks * size - n
    padded = jax.tree_util.tree_map(
        lambda a: jnp.pad(a, [(0, pad)] + [(0, 0)] * (a.ndim - 1)), args
    )
    block = lambda b: jax.tree_util.tree_map(
        lambda a: jax.lax.dynamic_slice_in_dim(a, b * size, size), padded
    )
    shapes = jax.eval_shape(jax.vmap(fn), block(0))
    out = jax.tree_util.tree_map(
        lambda s: jnp.zeros((n_blocks * size,) + s.shape[1:], s.dtype), shapes
    )
    todo = jnp.minimum(-(-count.astype(jnp.int32) // size), n_blocks)

    def body(carry):
        b, out = carry
        res = jax.vmap(fn)(block(b))
        put = lambda o, r: jax.lax.dynamic_update_slice_in_dim(o, r, b * size, 0)
        return b + 1, jax.tree_util.tree_map(put, out, res)

    _, out = jax.lax.while_loop(lambda c: c[0] < todo, body, (jnp.zeros((), jnp.int32), out))
    return jax.tree_util.tree_map(lambda a: a[:n], out)
