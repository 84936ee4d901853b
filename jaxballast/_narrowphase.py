r"""Sensitivity-zone narrow phase: which vertex of one polygon is inside the other, and how deep.

For a vertex ``x`` of body A and edge ``k`` of body B (world frame, ``d = x - p_k``):

- depth ``d^e_k = nu_k . d`` with ``nu_k = perp(e_k)`` the inward normal;
- start bound ``b_k x d >= 0`` at a convex vertex k (the bisector), ``e_k . d >= 0`` at a reflex one;
- end bound ``(x - p_{k+1}) x b_{k+1} >= 0`` at a convex vertex k+1, ``e_k . d <= l_k`` at a reflex one;
- zone ``0 <= d^e_k <= delta_k`` and both bounds (numerics.md §3.1, with the OCR fixes);
- optional entry test: A's outer bisector at ``x`` points into B through edge k
  (``nu_k . b^A > 0``) and crosses the edge inside ``0 <= t <= l_k``.

A vertex counts only when it is inside B (crossing-number test), so a zone that reaches
past the far side of a thin body cannot pick up outside points. Of the zones a vertex is in,
the shallowest wins (ties: the first edge), so a vertex on a
bisector is never counted twice. The ``"convex"`` variant takes a vertex as inside when every
edge depth is ``>= 0`` and reports the smallest (no zone cap). Everything is vmapped over
pairs, both directions and all vertices; an ordered pair (A, B) costs one ``(V, V)`` table.

Reference: the seed paper's method; corrections in numerics.md §3.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from ._config import PhysicsConfig
from ._geometry import Shapes, rotation

__all__ = ["WorldShapes", "to_world", "VertexHits", "vertex_hits", "pair_hits"]


class WorldShapes(eqx.Module):
    """Vertex tables rotated into the world frame for the current poses (one per body).

    Shapes: ``p``, ``e``, ``nu``, ``b``, ``b_next`` ``(bodies, V, 2)``; the scalar tables are
    those of :class:`Shapes`.
    """

    p: Float[Array, "bodies V 2"]
    e: Float[Array, "bodies V 2"]
    nu: Float[Array, "bodies V 2"]
    b: Float[Array, "bodies V 2"]
    b_next: Float[Array, "bodies V 2"]
    length: Float[Array, "bodies V"]
    depth: Float[Array, "bodies V"]
    convex: Bool[Array, "bodies V"]
    convex_next: Bool[Array, "bodies V"]
    vmask: Bool[Array, "bodies V"]


def to_world(shapes: Shapes, q: Float[Array, "bodies 3"]) -> WorldShapes:
    """Rotate and translate the vertex tables of every body to poses ``q = (x, y, phi)``."""
    rot = rotation(q[:, 2])
    turn = lambda a: jnp.einsum("bij,bvj->bvi", rot, a)
    e = turn(shapes.e)
    return WorldShapes(
        p=turn(shapes.rho) + q[:, None, :2],
        e=e,
        nu=jnp.stack([-e[..., 1], e[..., 0]], -1),
        b=turn(shapes.bisector),
        b_next=turn(shapes.bisector_next),
        length=shapes.length,
        depth=shapes.depth,
        convex=shapes.convex,
        convex_next=shapes.convex_next,
        vmask=shapes.vmask,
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


def _cross(a, b):
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _dot(a, b):
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1]


def _take(w: WorldShapes, i) -> WorldShapes:
    return jax.tree_util.tree_map(lambda a: a[i], w)


def _inside(x, p, e, length, vmask):
    """Crossing-number point-in-polygon of points ``x (V, 2)`` in polygon ``p (V, 2)``."""
    a = p[None, :, :]
    b = (p + length[:, None] * e)[None, :, :]
    xx = x[:, None, :]
    straddle = (a[..., 1] > xx[..., 1]) != (b[..., 1] > xx[..., 1])
    dy = jnp.where(straddle, b[..., 1] - a[..., 1], 1.0)
    x_cross = a[..., 0] + (xx[..., 1] - a[..., 1]) * (b[..., 0] - a[..., 0]) / dy
    hits = straddle & (xx[..., 0] < x_cross) & vmask[None, :]
    return (jnp.sum(hits, axis=1) % 2) == 1


def vertex_hits(wa: WorldShapes, wb: WorldShapes, config: PhysicsConfig) -> VertexHits:
    """Vertices of one body (A, tables ``(V, ...)``) against the edges of another (B).

    Returns a :class:`VertexHits` of shape ``(V,)``.
    """
    x = wa.p[:, None, :]  # (V, 1, 2) vertices of A
    d = x - wb.p[None, :, :]  # (V, V, 2) from each edge start of B
    depth = _dot(wb.nu[None], d)
    valid = wa.vmask[:, None] & wb.vmask[None, :]
    if config.narrow_phase == "convex":
        inside = jnp.all(jnp.where(wb.vmask[None, :], depth >= 0.0, True), axis=1)
        masked = jnp.where(valid, depth, jnp.inf)
        edge = jnp.argmin(masked, axis=1)
        delta = jnp.take_along_axis(masked, edge[:, None], axis=1)[:, 0]
        active = inside & wa.vmask
        delta = jnp.where(active, delta, 0.0)
        ratio = jnp.zeros_like(delta)
        edge = jnp.where(active, edge, 0).astype(jnp.int32)
        return VertexHits(active, edge, delta, ratio, jnp.zeros_like(active))
    t = _dot(wb.e[None], d)
    length = wb.length[None, :]
    start_ok = jnp.where(wb.convex[None], _cross(wb.b[None], d) >= 0.0, t >= 0.0)
    d_end = d - length[..., None] * wb.e[None]
    end_ok = jnp.where(wb.convex_next[None], _cross(d_end, wb.b_next[None]) >= 0.0, t <= length)
    inside = _inside(wa.p, wb.p, wb.e, wb.length, wb.vmask)
    in_zone = valid & (depth >= 0.0) & (depth <= wb.depth[None]) & start_ok & end_ok
    zone = in_zone & inside[:, None]
    if config.entry_test:
        zone = zone & _entry_ok(wa.b[:, None, :], wb.e[None], wb.nu[None], d, length)
    masked = jnp.where(zone, depth, jnp.inf)
    edge = jnp.argmin(masked, axis=1)
    active = jnp.any(zone, axis=1)
    delta = jnp.where(active, jnp.take_along_axis(masked, edge[:, None], axis=1)[:, 0], 0.0)
    ratio = jnp.where(active, delta / jnp.maximum(wb.depth[edge], 1e-300), 0.0)
    deep = wa.vmask & ~jnp.any(in_zone, axis=1) & inside
    return VertexHits(active, jnp.where(active, edge, 0).astype(jnp.int32), delta, ratio, deep)


def _entry_ok(b_a, e, nu, d, length):
    """The vertex's outer bisector ``b_a`` points into B through edge k and crosses it within
    the edge: ``nu.b_a > 0`` and ``0 <= t <= l`` with ``t = (d x b_a)/(e x b_a)``."""
    den = _cross(e, b_a)  # = nu . b_a
    safe = jnp.where(jnp.abs(den) > 1e-12, den, 1.0)
    t_cross = _cross(d, b_a) / safe
    return (den > 1e-12) & (t_cross >= 0.0) & (t_cross <= length)


def pair_hits(
    world: WorldShapes, idx: Int[Array, "P 2"], mask: Bool[Array, " P"], config: PhysicsConfig
) -> VertexHits:
    """Both directions for every pair: vertices of ``idx[:, 0]`` in ``idx[:, 1]`` (direction 0)
    and vertices of ``idx[:, 1]`` in ``idx[:, 0]`` (direction 1).

    Returns :class:`VertexHits` of shape ``(P, 2, V)``; rows with ``mask`` False are inactive.
    """

    def one(i, j):
        wi, wj = _take(world, i), _take(world, j)
        h0 = vertex_hits(wi, wj, config)
        h1 = vertex_hits(wj, wi, config)
        return jax.tree_util.tree_map(lambda a, b: jnp.stack([a, b]), h0, h1)

    hits = jax.vmap(one)(idx[:, 0], idx[:, 1])
    keep = mask[:, None, None]
    return VertexHits(
        active=hits.active & keep,
        edge=hits.edge,
        depth=jnp.where(keep, hits.depth, 0.0),
        ratio=jnp.where(keep, hits.ratio, 0.0),
        deep=hits.deep & keep,
    )
