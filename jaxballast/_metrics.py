"""Metrics of a ballast bed: porosity, surface height, energies, speeds, contact statistics.

All functions are pure JAX (``jit``/``vmap``/``grad`` friendly) and act on the padded
:class:`~jaxballast._geometry.Shapes` tables. Grains are the bodies with ``inv_mass > 0``;
boundary bodies (walls, base) have ``inv_mass = 0`` and never count as solid, mass or speed.
Quantities are per metre of thickness in the plane model: areas m^2, masses kg/m, energies
J/m. Boxes are ``(4,)`` arrays ``(x_min, y_min, x_max, y_max)`` in m.

**Exact areas.** :func:`clip_area` integrates over the polygon boundary (Green's theorem):
for a counter-clockwise polygon ``P`` and a box ``[x_0, x_1] x [y_0, y_1]``,

$$|P \\cap B| = -\\oint_{\\partial P} \\mathbf 1_{[x_0,x_1]}(x)\\,F(y)\\,dx, \\qquad
F(y) = \\operatorname{clip}(y, y_0, y_1) - y_0,$$

since ``dF/dy`` is the indicator of ``[y_0, y_1]``. Along each straight edge ``F(y(x))`` is
piecewise linear with kinks where the edge crosses ``y_0`` or ``y_1``, so a trapezoid sum over
those kinks is exact. This is valid for convex and non-convex simple polygons, costs ``O(V)``
per polygon and window, and needs no output buffer. (Sutherland-Hodgman clipping would also
give the exact area, but for a non-convex polygon one clip stage can emit up to ``1.5 n``
vertices, so a fixed ``V + 4`` capacity per stage is not enough.)
"""

# jaxtyping shape strings are not forward references.
# ruff: noqa: F722

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from ._compile import one_shot_jit
from ._geometry import Shapes, world_vertices

__all__ = [
    "grain_mask",
    "clip_area",
    "porosity",
    "local_porosity",
    "surface_height",
    "settlement",
    "kinetic_energy",
    "cog_height",
    "speed_stats",
    "contact_force_per_grain",
    "contact_partners",
    "coordination_number",
    "ForceChains",
    "force_chain_segments",
    "summary",
    "series",
]


# --------------------------------------------------------------------------------------------
# Polygon edges and exact clipped areas


def grain_mask(shapes: Shapes) -> Bool[Array, " bodies"]:
    """``(bodies,)`` True for grains (``inv_mass > 0``), False for boundary bodies."""
    return shapes.inv_mass > 0


def _edges(vertices: Float[Array, "V 2"], vmask: Bool[Array, " V"]):
    """Directed edges ``(start (V, 2), end (V, 2), mask (V,))`` of the closed polygon formed by
    the valid vertices in order (valid vertices need not be a prefix)."""
    order = jnp.argsort(~vmask, stable=True)
    p = vertices[order]
    n = jnp.sum(vmask)
    k = jnp.arange(vertices.shape[0])
    return p, p[jnp.where(k + 1 < n, k + 1, 0)], k < n


def _edges_area(p, r, emask, box: Float[Array, " 4"]) -> Float[Array, ""]:
    """Area (m^2) of the polygon with edges ``p -> r`` (mask ``emask``) inside ``box``."""
    x0, y0, x1, y1 = box[0], box[1], box[2], box[3]
    w, h = x1 - x0, y1 - y0
    px, py, rx, ry = p[:, 0] - x0, p[:, 1] - y0, r[:, 0] - x0, r[:, 1] - y0
    dx, dy = rx - px, ry - py
    lo = jnp.clip(jnp.minimum(px, rx), 0.0, w)
    hi = jnp.clip(jnp.maximum(px, rx), 0.0, w)
    sdx = jnp.where(dx == 0, 1.0, dx)
    sdy = jnp.where(dy == 0, 1.0, dy)

    def kink(level):  # x where the edge crosses y = level, clamped into [lo, hi]
        x = px + (level - py) * dx / sdy
        return jnp.clip(jnp.where(dy == 0, lo, x), lo, hi)

    k0, k1 = kink(0.0), kink(h)
    xs = jnp.stack([lo, jnp.minimum(k0, k1), jnp.maximum(k0, k1), hi])  # (4, V) sorted
    f = jnp.clip(py + (xs - px) / sdx * dy, 0.0, h)
    integral = jnp.sum(jnp.diff(xs, axis=0) * 0.5 * (f[1:] + f[:-1]), axis=0)
    return -jnp.sum(jnp.where(emask, jnp.sign(dx) * integral, 0.0))


@one_shot_jit
def clip_area(
    vertices: Float[Array, "V 2"], vmask: Bool[Array, " V"], box: Float[Array, " 4"]
) -> Float[Array, ""]:
    """Exact area (m^2) of a simple polygon intersected with an axis-aligned rectangle.

    **Arguments:**

    - `vertices`: ``(V, 2)`` polygon vertices (m), counter-clockwise, padded.
    - `vmask`: ``(V,)`` valid-vertex mask; the valid vertices, in order, form the polygon.
    - `box`: ``(4,)`` rectangle ``(x_min, y_min, x_max, y_max)`` (m).

    **Returns:** ``|P \\cap box|`` (m^2). Convex and non-convex polygons alike; a clockwise
    polygon gives minus the area. See the module docstring for the method.
    """
    box = jnp.asarray(box, dtype=vertices.dtype)
    return _edges_area(*_edges(vertices, vmask), box)


def _grain_edges(shapes: Shapes, q: Float[Array, "bodies 3"]):
    """World-frame edges of every body: ``(bodies, V, 2)`` starts, ends, ``(bodies, V)`` mask."""
    return jax.vmap(_edges)(world_vertices(shapes, q), shapes.vmask)


def _solid_area(edges, grain, box) -> Float[Array, ""]:
    """Summed area (m^2) of grains inside one box."""
    areas = jax.vmap(_edges_area, (0, 0, 0, None))(*edges, box)
    return jnp.sum(jnp.where(grain, areas, 0.0))


def _box_area(box):
    return (box[2] - box[0]) * (box[3] - box[1])


@one_shot_jit
def porosity(shapes: Shapes, q: Float[Array, "bodies 3"], box: Float[Array, " 4"]):
    """Porosity (-) of the grains inside ``box``:
    ``n = 1 - sum_grains |grain \\cap box| / |box|``, with exact clipped areas.

    `q`: ``(bodies, 3)`` poses ``(x, y, phi)`` (m, m, rad); `box`: ``(4,)`` (m).
    """
    box = jnp.asarray(box, dtype=q.dtype)
    return 1.0 - _solid_area(_grain_edges(shapes, q), grain_mask(shapes), box) / _box_area(box)


# --------------------------------------------------------------------------------------------
# Local porosity on a grid of windows


def _window(box, nx, ny, ix, iy):
    """Box ``(..., 4)`` of window column ``ix``, row ``iy`` of an ``ny x nx`` grid."""
    xs = box[0] + (box[2] - box[0]) * jnp.stack([ix, ix + 1], -1) / nx
    ys = box[1] + (box[3] - box[1]) * jnp.stack([iy, iy + 1], -1) / ny
    return jnp.stack([xs[..., 0], ys[..., 0], xs[..., 1], ys[..., 1]], -1)


def _dense_solid(edges, grain, box, nx, ny):
    """``(ny, nx)`` solid area (m^2): every grain against every window, row by row."""
    ix = jnp.arange(nx, dtype=box.dtype)

    def row(iy):
        windows = _window(box, nx, ny, ix, jnp.full_like(ix, iy))
        return jax.vmap(_solid_area, (None, None, 0))(edges, grain, windows)

    return jax.lax.map(row, jnp.arange(ny, dtype=box.dtype))


def _bbox_cells(p, emask, box, n, axis):
    """First and last window index ``(bodies,)`` along `axis` touched by each bounding box."""
    coord = p[..., axis]
    cmin = jnp.min(jnp.where(emask, coord, jnp.inf), axis=1)
    cmax = jnp.max(jnp.where(emask, coord, -jnp.inf), axis=1)
    width = (box[axis + 2] - box[axis]) / n
    cell = lambda c: jnp.clip(jnp.floor((c - box[axis]) / width), 0, n - 1).astype(jnp.int32)
    return cell(cmin), cell(cmax)


def _sparse_solid(edges, grain, box, nx, ny, span):
    """``(ny, nx)`` solid area (m^2) from a ``span x span`` block of windows per grain, starting
    at the window holding the grain's bounding-box corner, and an overflow flag (a grain's box
    touches more than `span` windows along an axis)."""
    p, _, emask = edges
    ix0, ix1 = _bbox_cells(p, emask, box, nx, 0)
    iy0, iy1 = _bbox_cells(p, emask, box, ny, 1)
    overflow = jnp.any(grain & ((ix1 - ix0 >= span) | (iy1 - iy0 >= span)))
    off = jnp.arange(span)
    ix = jnp.broadcast_to((ix0[:, None] + off)[:, None, :], (len(ix0), span, span))
    iy = jnp.broadcast_to((iy0[:, None] + off)[:, :, None], ix.shape)
    windows = _window(box, nx, ny, ix.astype(box.dtype), iy.astype(box.dtype))
    per_window = jax.vmap(_edges_area, (None, None, None, 0))
    per_block = jax.vmap(jax.vmap(per_window, (None, None, None, 0)), (0, 0, 0, 0))
    areas = per_block(*edges, windows)  # (bodies, span, span)
    keep = grain[:, None, None] & (ix < nx) & (iy < ny)
    solid = jnp.zeros((ny, nx), box.dtype).at[iy, ix].add(jnp.where(keep, areas, 0.0), mode="drop")
    return solid, overflow


@one_shot_jit(static_argnames=("nx", "ny", "span"))
def local_porosity(
    shapes: Shapes,
    q: Float[Array, "bodies 3"],
    box: Float[Array, " 4"],
    nx: int,
    ny: int,
    span: int | None = 2,
) -> Float[Array, "ny nx"]:
    """Porosity (-) of each window of an ``ny x nx`` grid splitting ``box``, exact areas.

    **Arguments:**

    - `shapes`, `q`: bodies and poses ``(bodies, 3)`` (m, m, rad).
    - `box`: ``(4,)`` region ``(x_min, y_min, x_max, y_max)`` (m).
    - `nx`, `ny`: static window counts along x and y.
    - `span`: static. Each grain is clipped only against the ``span x span`` windows around its
      bounding box (cost ``bodies * span^2 * V``); if any grain's bounding box touches more
      windows, the dense path (every grain against every window, ``bodies * nx * ny * V``) is
      taken instead via ``lax.cond``, so the result is always exact. ``span=2`` suffices
      when grains are smaller than a window. ``None`` always uses the dense path.

    **Returns:** ``(ny, nx)`` porosity; row ``j`` is the ``j``-th window from the bottom.
    Windows have equal areas, so their mean equals :func:`porosity` over ``box``.
    """
    box = jnp.asarray(box, dtype=q.dtype)
    edges, grain = _grain_edges(shapes, q), grain_mask(shapes)
    dense = lambda: _dense_solid(edges, grain, box, nx, ny)
    if span is None:
        solid = dense()
    else:
        solid, overflow = _sparse_solid(edges, grain, box, nx, ny, span)
        solid = jax.lax.cond(overflow, dense, lambda: solid)
    return 1.0 - solid / (_box_area(box) / (nx * ny))


# --------------------------------------------------------------------------------------------
# Surface height and settlement


def _edges_top(p, r, emask, xa, xb) -> Float[Array, ""]:
    """Largest y (m) of the polygon inside the strip ``xa <= x <= xb``; ``-inf`` if none.

    The maximum of y over ``P \\cap strip`` sits at a vertex of that set: a polygon vertex in
    the strip or a crossing of an edge with ``x = xa`` or ``x = xb``, i.e. at an end of an
    edge's part inside the strip. Edges meeting the strip with zero width (vertical edges,
    touching at a boundary line) are skipped: a vertex strictly inside the strip is also the
    end of a neighbouring edge that overlaps it with positive width."""
    dx, dy = r[:, 0] - p[:, 0], r[:, 1] - p[:, 1]
    a = jnp.maximum(jnp.minimum(p[:, 0], r[:, 0]), xa)
    b = jnp.minimum(jnp.maximum(p[:, 0], r[:, 0]), xb)
    hit = emask & (a < b)  # so dx != 0 on the edges that count
    sdx = jnp.where(hit, dx, 1.0)
    t = lambda x: jnp.clip((x - p[:, 0]) / sdx, 0.0, 1.0)
    top = p[:, 1] + jnp.maximum(t(a) * dy, t(b) * dy)
    return jnp.max(jnp.where(hit, top, -jnp.inf))


@one_shot_jit
def surface_height(
    shapes: Shapes, q: Float[Array, "bodies 3"], x_edges: Float[Array, " K1"]
) -> Float[Array, " K"]:
    """Top-surface height profile (m) of the grain bed.

    For each column ``x_edges[k] <= x <= x_edges[k+1]`` this is the exact maximum y of grain
    material inside the column: the maximum over grains of the top of the grain clipped to the
    column (not merely the highest vertex of a grain that overlaps it). A grain that only
    touches the column along its boundary line (zero-width overlap) does not count. Boundary
    bodies are ignored. A column no grain reaches gives ``-inf``.

    `q`: ``(bodies, 3)`` poses; `x_edges`: ``(K+1,)`` increasing column edges (m).
    **Returns:** ``(K,)`` heights (m).
    """
    edges, grain = _grain_edges(shapes, q), grain_mask(shapes)
    per_grain = jax.vmap(_edges_top, (0, 0, 0, None, None))

    def column(xa, xb):
        return jnp.max(jnp.where(grain, per_grain(*edges, xa, xb), -jnp.inf))

    return jax.vmap(column)(x_edges[:-1], x_edges[1:])


def settlement(h0: Float[Array, " *shape"], h: Float[Array, " *shape"]) -> Float[Array, " *shape"]:
    """Settlement (m), positive when the surface went down: ``s = h0 - h``, elementwise, for
    heights (e.g. :func:`surface_height` profiles) before (`h0`) and after (`h`)."""
    return jnp.asarray(h0) - jnp.asarray(h)


# --------------------------------------------------------------------------------------------
# Energies and speeds


def _grain_sum(shapes: Shapes, x):
    return jnp.sum(jnp.where(grain_mask(shapes), x, 0.0))


@jax.jit
def kinetic_energy(shapes: Shapes, v: Float[Array, "bodies 3"]) -> Float[Array, ""]:
    """Kinetic energy of the grains (J per m of thickness):
    ``E = sum_grains 1/2 m |v_xy|^2 + 1/2 J omega^2``.

    `v`: ``(bodies, 3)`` velocities ``(v_x, v_y, omega)`` (m/s, m/s, rad/s). Boundary bodies
    (infinite mass) are excluded.
    """
    grain = grain_mask(shapes)
    m = jnp.where(grain, shapes.mass, 0.0)
    j = jnp.where(grain, shapes.inertia, 0.0)
    return 0.5 * jnp.sum(m * jnp.sum(v[:, :2] ** 2, -1) + j * v[:, 2] ** 2)


@jax.jit
def cog_height(shapes: Shapes, q: Float[Array, "bodies 3"]) -> Float[Array, ""]:
    """Height (m) of the grains' centre of gravity, ``sum m_i y_i / sum m_i`` over grains."""
    m = jnp.where(grain_mask(shapes), shapes.mass, 0.0)
    return jnp.sum(m * q[:, 1]) / jnp.sum(m)


def _safe_norm(x):
    """Euclidean norm over the last axis with a zero (not NaN) gradient at 0."""
    sq = jnp.sum(x**2, -1)
    return jnp.where(sq > 0, jnp.sqrt(jnp.where(sq > 0, sq, 1.0)), 0.0)


@jax.jit
def speed_stats(shapes: Shapes, v: Float[Array, "bodies 3"]):
    """Mean and maximum speed (m/s) ``|v_xy|`` of the grain centroids; returns ``(mean, max)``.

    `v`: ``(bodies, 3)`` velocities ``(v_x, v_y, omega)``.
    """
    grain = grain_mask(shapes)
    speed = _safe_norm(v[:, :2])
    mean = _grain_sum(shapes, speed) / jnp.sum(grain)
    return mean, jnp.max(jnp.where(grain, speed, -jnp.inf))


# --------------------------------------------------------------------------------------------
# Contact statistics. A contact list is ``body_a (C,) int``, ``body_b (C,) int``,
# ``point (C, 2)`` m, ``force (C, 2)`` N (on body_a; body_b gets -force), ``active (C,) bool``.


@one_shot_jit(static_argnames=("n_bodies",))
def contact_force_per_grain(
    n_bodies: int,
    body_a: Int[Array, " C"],
    body_b: Int[Array, " C"],
    force: Float[Array, "C 2"],
    active: Bool[Array, " C"],
) -> Float[Array, " bodies"]:
    """Sum of contact force magnitudes ``sum |F_c|`` (N per m of thickness) acting on each
    body, over the active contacts it takes part in (either end; self-pairs ``a == b`` are
    ignored). `n_bodies` is static; indices outside ``[0, n_bodies)`` are dropped."""
    mag = jnp.where(active & (body_a != body_b), _safe_norm(force), 0.0)
    out = jnp.zeros(n_bodies, force.dtype)
    return out.at[body_a].add(mag, mode="drop").at[body_b].add(mag, mode="drop")


class _Pairs(NamedTuple):
    lo: Int[Array, " C"]  # smaller body index, contacts sorted by pair
    hi: Int[Array, " C"]  # larger body index
    order: Int[Array, " C"]  # sorted position -> original contact index
    valid: Bool[Array, " C"]  # active, not a self-pair (valid ones come first)
    first: Bool[Array, " C"]  # first contact of a distinct pair
    segment: Int[Array, " C"]  # distinct pair id of each sorted contact (C if invalid)


def _distinct_pairs(body_a, body_b, active) -> _Pairs:
    """Sort contacts by unordered body pair, valid contacts first, and mark distinct pairs."""
    lo, hi = jnp.minimum(body_a, body_b), jnp.maximum(body_a, body_b)
    valid = active & (body_a != body_b)
    order = jnp.lexsort((hi, lo, (~valid).astype(jnp.int32)))
    lo, hi, valid = lo[order], hi[order], valid[order]
    same = (lo == jnp.roll(lo, 1)) & (hi == jnp.roll(hi, 1)) & (jnp.arange(len(lo)) > 0)
    first = valid & ~same
    segment = jnp.where(valid, jnp.cumsum(first) - 1, len(lo))
    return _Pairs(lo, hi, order, valid, first, segment)


@one_shot_jit(static_argnames=("n_bodies",))
def contact_partners(
    n_bodies: int, body_a: Int[Array, " C"], body_b: Int[Array, " C"], active: Bool[Array, " C"]
) -> Int[Array, " bodies"]:
    """Number of distinct bodies each body touches through active contacts (``(bodies,)``).

    Several contact points between the same two bodies count once; self-pairs are ignored.
    Bodies with index ``>= n_bodies`` (static) are not counted as receivers.
    """
    pairs = _distinct_pairs(body_a, body_b, active)
    one = pairs.first.astype(jnp.int32)
    out = jnp.zeros(n_bodies, jnp.int32)
    return out.at[pairs.lo].add(one, mode="drop").at[pairs.hi].add(one, mode="drop")


@one_shot_jit(static_argnames=("n_grains",))
def coordination_number(
    n_grains: int, body_a: Int[Array, " C"], body_b: Int[Array, " C"], active: Bool[Array, " C"]
) -> Float[Array, ""]:
    """Mean coordination number ``Z`` (-): distinct contacting partners per grain.

    Grains are bodies ``0 .. n_grains - 1`` (static; :class:`Shapes` puts grains first).
    ``Z = (2 N_gg + N_gb) / n_grains`` with ``N_gg`` the distinct grain-grain pairs and
    ``N_gb`` the distinct grain-boundary pairs: a boundary partner counts for the grain, the
    boundary body itself is not averaged over. Grains with no contact (rattlers) are included.
    """
    count = contact_partners(n_grains, body_a, body_b, active)
    return jnp.sum(count) / n_grains


class ForceChains(NamedTuple):
    """Force-chain segments, one slot per contact (fixed size ``C``), distinct pairs first.

    - `start`, `end`: ``(C, 2)`` centres (m) of the two bodies of the pair (lower index first).
    - `magnitude`: ``(C,)`` summed contact force magnitude ``sum |F_c|`` of the pair (N/m).
    - `body`: ``(C, 2)`` body indices of the pair.
    - `mask`: ``(C,)`` True for the slots that hold a pair.
    """

    start: Float[Array, "C 2"]
    end: Float[Array, "C 2"]
    magnitude: Float[Array, " C"]
    body: Int[Array, "C 2"]
    mask: Bool[Array, " C"]


@one_shot_jit(static_argnames=("n_grains",))
def force_chain_segments(
    q: Float[Array, "bodies 3"],
    body_a: Int[Array, " C"],
    body_b: Int[Array, " C"],
    force: Float[Array, "C 2"],
    active: Bool[Array, " C"],
    n_grains: int | None = None,
) -> ForceChains:
    """Segments between the centres of contacting bodies, weighted by transmitted force.

    Active contacts are grouped by unordered body pair; each pair gets one segment from centre
    to centre (``q[:, :2]``, m) with ``magnitude = sum |F_c|`` over the pair's contacts (N/m).
    With `n_grains` (static) given, pairs touching a boundary body (index ``>= n_grains``) are
    dropped, which keeps only grain-grain chains.

    **Returns:** a :class:`ForceChains` of fixed size ``C`` with a validity mask.
    """
    if n_grains is not None:
        active = active & (body_a < n_grains) & (body_b < n_grains)
    pairs = _distinct_pairs(body_a, body_b, active)
    size = len(body_a)
    mag = jnp.where(pairs.valid, _safe_norm(force[pairs.order]), 0.0)
    magnitude = jnp.zeros(size, force.dtype).at[pairs.segment].add(mag, mode="drop")
    (pos,) = jnp.nonzero(pairs.first, size=size, fill_value=0)
    body = jnp.stack([pairs.lo[pos], pairs.hi[pos]], -1)
    mask = jnp.arange(size) < jnp.sum(pairs.first)
    body = jnp.where(mask[:, None], body, 0)
    return ForceChains(q[body[:, 0], :2], q[body[:, 1], :2], magnitude, body, mask)


# --------------------------------------------------------------------------------------------
# Summaries


@one_shot_jit
def summary(
    shapes: Shapes, q: Float[Array, "bodies 3"], v: Float[Array, "bodies 3"], box
) -> dict[str, Float[Array, ""]]:
    """Scalar state metrics: ``porosity`` (-, in `box`), ``kinetic_energy`` (J/m),
    ``cog_height`` (m), ``mean_speed`` and ``max_speed`` (m/s)."""
    mean, top = speed_stats(shapes, v)
    return {
        "porosity": porosity(shapes, q, box),
        "kinetic_energy": kinetic_energy(shapes, v),
        "cog_height": cog_height(shapes, q),
        "mean_speed": mean,
        "max_speed": top,
    }


@one_shot_jit
def series(
    shapes: Shapes, qs: Float[Array, "T bodies 3"], vs: Float[Array, "T bodies 3"], box
) -> dict[str, Float[Array, " T"]]:
    """:func:`summary` over a trajectory: ``(T, bodies, 3)`` poses and velocities give a dict
    of ``(T,)`` arrays."""
    return jax.vmap(summary, (None, 0, 0, None))(shapes, qs, vs, box)
