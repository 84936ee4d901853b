"""Polygons: validation, mass properties, sensitivity-zone vertex tables, padded body tables.

Conventions: polygons run counter-clockwise (interior to the left of each edge);
``a x b = a_x b_y - a_y b_x``; ``perp(a) = (-a_y, a_x)``. A body's frame sits at its centroid;
the world position of body-frame point ``rho`` is ``r + R(phi) rho``. Units: m, kg, s, rad.

Building happens on the host in numpy (it validates and raises clear errors); the result is a
:class:`Shapes` pytree of fixed-capacity arrays used inside jit.
"""

from __future__ import annotations

from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from ._compile import computed_once

__all__ = [
    "Shapes",
    "validate_polygon",
    "polygon_area",
    "mass_properties",
    "vertex_tables",
    "pack_shapes",
    "world_vertices",
    "rotate",
    "chamfer",
    "interior_angles",
]

_EPS_LEN = 1e-12


def _cross(a, b):
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def polygon_area(vertices: np.ndarray) -> float:
    """Signed area (m^2) of a closed polygon ``(n, 2)``: positive when counter-clockwise."""
    v = np.asarray(vertices, dtype=float)
    return 0.5 * float(np.sum(_cross(v, np.roll(v, -1, axis=0))))


def _segments_intersect(p1, p2, q1, q2) -> bool:
    """Proper or touching intersection of closed segments p1p2 and q1q2."""
    d1, d2 = orient(q1, q2, p1), orient(q1, q2, p2)
    d3, d4 = orient(p1, p2, q1), orient(p1, p2, q2)
    if ((d1 > 0) != (d2 > 0)) and ((d3 > 0) != (d4 > 0)) and d1 * d2 < 0 and d3 * d4 < 0:
        return True
    tol = 1e-14 * max(1.0, np.abs(np.concatenate([p1, p2, q1, q2])).max() ** 2)
    for a, b, c, d in ((q1, q2, p1, d1), (q1, q2, p2, d2), (p1, p2, q1, d3), (p1, p2, q2, d4)):
        if abs(d) <= tol and _on_segment(a, b, c):
            return True
    return False


def orient(a, b, c) -> float:
    """Twice the signed area of the triangle ``a, b, c`` (> 0 for a left turn)."""
    return float((b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]))


def convex_hull(points: np.ndarray) -> np.ndarray:
    """Convex hull ``(h, 2)``, CCW, of points ``(n, 2)`` (Andrew's monotone chain; collinear
    points dropped)."""
    points = np.asarray(points, float)
    pts = points[np.lexsort((points[:, 1], points[:, 0]))]

    def chain(seq):
        out = []
        for p in seq:
            while len(out) >= 2 and orient(out[-2], out[-1], p) <= 0:
                out.pop()
            out.append(p)
        return out[:-1]

    return np.asarray(chain(pts) + chain(pts[::-1]))


def _on_segment(a, b, c) -> bool:
    return min(a[0], b[0]) <= c[0] <= max(a[0], b[0]) and min(a[1], b[1]) <= c[1] <= max(a[1], b[1])


def validate_polygon(vertices, name: str = "polygon") -> np.ndarray:
    """Check a simple polygon and return it counter-clockwise as a float ``(n, 2)`` array.

    Raises `ValueError` naming the problem: fewer than 3 vertices, non-finite numbers, repeated
    points, zero area, or self-intersection. Clockwise input is reversed.
    """
    v = np.asarray(vertices, dtype=float)
    if v.ndim != 2 or v.shape[1] != 2:
        raise ValueError(f"{name}: vertices must have shape (n, 2); got {v.shape}")
    n = v.shape[0]
    if n < 3:
        raise ValueError(f"{name}: a polygon needs at least 3 vertices; got {n}")
    if not np.all(np.isfinite(v)):
        raise ValueError(f"{name}: vertices must be finite numbers; got NaN or inf")
    scale = max(float(np.ptp(v, axis=0).max()), _EPS_LEN)
    dists = np.linalg.norm(v[:, None, :] - v[None, :, :], axis=-1)
    np.fill_diagonal(dists, np.inf)
    if dists.min() <= 1e-9 * scale:
        i, j = np.unravel_index(np.argmin(dists), dists.shape)
        raise ValueError(f"{name}: repeated point: vertices {min(i, j)} and {max(i, j)} coincide")
    area = polygon_area(v)
    if abs(area) <= 1e-12 * scale**2:
        raise ValueError(f"{name}: zero area (collinear vertices)")
    for i in range(n):
        for j in range(i + 1, n):
            if j == i + 1 or (i == 0 and j == n - 1):
                continue
            if _segments_intersect(v[i], v[(i + 1) % n], v[j], v[(j + 1) % n]):
                raise ValueError(f"{name}: self-intersection between edges {i} and {j}")
    if area < 0:
        v = v[::-1].copy()
    return v


def mass_properties(vertices: np.ndarray, density: float) -> tuple[float, np.ndarray, float]:
    """Mass (kg per m of thickness), centroid ``(2,)`` (m) and polar moment of inertia about
    the centroid (kg m^2) of a CCW polygon of areal density ``density`` (kg/m^2).

    Uses the shoelace sums ``A = 1/2 sum c_i``, ``C = sum (p_i + p_{i+1}) c_i / (6A)``,
    ``J_0 = rho/12 sum c_i (|p_i|^2 + p_i.p_{i+1} + |p_{i+1}|^2)``, ``c_i = p_i x p_{i+1}``.
    """
    v = np.asarray(vertices, dtype=float)
    origin = v.mean(axis=0)
    p = v - origin
    q = np.roll(p, -1, axis=0)
    c = _cross(p, q)
    area = 0.5 * c.sum()
    centroid = (p + q).T @ c / (6.0 * area)
    j_origin = density / 12.0 * np.sum(c * (np.sum(p * p, 1) + np.sum(p * q, 1) + np.sum(q * q, 1)))
    mass = density * area
    inertia = j_origin - mass * float(centroid @ centroid)
    return float(mass), centroid + origin, float(inertia)


def vertex_tables(vertices: np.ndarray, zone_fraction: float = 0.2) -> dict[str, np.ndarray]:
    """Per-vertex tables of the sensitivity-zone method for a CCW polygon ``(n, 2)`` given in
    its body frame.

    Returns a dict of ``(n, ...)`` arrays: ``rho`` (vertex, m), ``e`` (unit edge k -> k+1),
    ``length`` (m), ``normal`` (outward normal of edge k, ``-perp(e)``), ``bisector`` (outer
    bisector at vertex k, ``normalize(n_{k-1} + n_k)``), ``convex`` (vertex k convex),
    ``depth`` (zone depth of edge k: ``zone_fraction`` times the circumradius, capped at a
    third of the local thickness behind the edge), and the
    ``*_next`` copies of vertex k+1's bisector and convexity.
    """
    rho = np.asarray(vertices, dtype=float)
    nxt = np.roll(rho, -1, axis=0)
    edge = nxt - rho
    length = np.linalg.norm(edge, axis=1)
    e = edge / length[:, None]
    normal = np.stack([e[:, 1], -e[:, 0]], axis=1)
    prev_normal = np.roll(normal, 1, axis=0)
    bis = prev_normal + normal
    bis_norm = np.linalg.norm(bis, axis=1)
    # A 180-degree spike cannot occur in a valid polygon; guard anyway.
    bis = np.where(bis_norm[:, None] > 1e-12, bis / np.maximum(bis_norm, 1e-300)[:, None], normal)
    prev_e = np.roll(e, 1, axis=0)
    convex = _cross(prev_e, e) >= -1e-12
    radius = float(np.linalg.norm(rho, axis=1).max())
    depth = np.full(len(rho), zone_fraction * radius)
    depth = np.minimum(depth, _thickness_cap(rho, e, normal))
    return {
        "rho": rho,
        "e": e,
        "length": length,
        "normal": normal,
        "bisector": bis,
        "convex": convex,
        "depth": depth,
        "bisector_next": np.roll(bis, -1, axis=0),
        "convex_next": np.roll(convex, -1, axis=0),
    }


def _thickness_cap(rho, e, normal) -> np.ndarray:
    """For each edge, a third of the smallest inward distance from the edge's line to any
    vertex of the polygon that projects onto the edge and lies behind it (local thickness)."""
    n = len(rho)
    cap = np.full(n, np.inf)
    for k in range(n):
        d = rho - rho[k]
        depth_in = -(d @ normal[k])
        t = d @ e[k]
        length = np.linalg.norm(rho[(k + 1) % n] - rho[k])
        others = [j for j in range(n) if j not in (k, (k + 1) % n)]
        mask = np.zeros(n, bool)
        mask[others] = True
        mask &= (t >= 0) & (t <= length) & (depth_in > 1e-12)
        if mask.any():
            cap[k] = depth_in[mask].min() / 3.0
    return cap


class Shapes(eqx.Module):
    """Padded polygon tables of all bodies: grains first, then boundary bodies.

    ``V`` is the vertex capacity. Entries past ``count[i]`` are padding: ``vmask`` is False,
    ``length`` and ``depth`` are 0, vectors are 0. Boundary bodies have ``inv_mass = 0`` and
    ``inv_inertia = 0`` (kinematic, prescribed motion).

    **Fields:** (shapes; units)

    - `rho`: ``(bodies, V, 2)`` vertex positions in the body frame (m).
    - `count`: ``(bodies,)`` number of vertices.
    - `vmask`: ``(bodies, V)`` valid-vertex mask.
    - `e`, `normal`: ``(bodies, V, 2)`` unit direction of edge k (k -> k+1), outward normal.
    - `length`: ``(bodies, V)`` edge length (m).
    - `bisector`, `bisector_next`: ``(bodies, V, 2)`` outer bisector at vertex k and k+1.
    - `convex`, `convex_next`: ``(bodies, V)`` whether vertex k (k+1) is convex.
    - `depth`: ``(bodies, V)`` sensitivity-zone depth of edge k (m).
    - `radius`: ``(bodies,)`` circumradius about the centroid (m).
    - `area`: ``(bodies,)`` (m^2).
    - `mass`, `inertia`: ``(bodies,)`` kg per m thickness and kg m^2 (``inf`` for boundaries).
    - `inv_mass`, `inv_inertia`: ``(bodies,)`` reciprocals (0 for boundaries).
    """

    rho: Float[Array, "bodies V 2"]
    count: Int[Array, " bodies"]
    vmask: Bool[Array, "bodies V"]
    e: Float[Array, "bodies V 2"]
    normal: Float[Array, "bodies V 2"]
    length: Float[Array, "bodies V"]
    bisector: Float[Array, "bodies V 2"]
    bisector_next: Float[Array, "bodies V 2"]
    convex: Bool[Array, "bodies V"]
    convex_next: Bool[Array, "bodies V"]
    depth: Float[Array, "bodies V"]
    radius: Float[Array, " bodies"]
    area: Float[Array, " bodies"]
    mass: Float[Array, " bodies"]
    inertia: Float[Array, " bodies"]
    inv_mass: Float[Array, " bodies"]
    inv_inertia: Float[Array, " bodies"]

    @property
    def n_bodies(self) -> int:
        return self.rho.shape[0]

    @property
    def max_vertices(self) -> int:
        return self.rho.shape[1]


def pack_shapes(
    polygons: Sequence[np.ndarray],
    density: float | Sequence[float] | None,
    zone_fraction: float = 0.2,
    max_vertices: int | None = None,
    kinematic: Sequence[bool] | None = None,
) -> tuple[Shapes, np.ndarray]:
    """Validate polygons given in world coordinates, move each to its centroid frame, and pad
    them into a :class:`Shapes`.

    **Arguments:**

    - `polygons`: list of ``(n_i, 2)`` vertex arrays (m), any orientation.
    - `density`: areal density (kg/m^2), one value or one per polygon. Ignored for kinematic
      bodies.
    - `zone_fraction`: zone depth as a fraction of the circumradius, in (0, 1).
    - `max_vertices`: capacity ``V``; default the largest ``n_i``.
    - `kinematic`: per polygon, True for a boundary body (infinite mass).

    **Returns:** ``(shapes, centroids)`` where ``centroids`` ``(bodies, 2)`` are the world
    positions of the body frames (the initial ``x, y``; the angle is 0).
    """
    if len(polygons) == 0:
        raise ValueError("pack_shapes: need at least one polygon")
    if not (0.0 < zone_fraction < 1.0):
        raise ValueError(f"zone_fraction must be in (0, 1); got {zone_fraction!r}")
    polys = [validate_polygon(p, name=f"polygon {i}") for i, p in enumerate(polygons)]
    nb = len(polys)
    kin = np.zeros(nb, bool) if kinematic is None else np.asarray(kinematic, bool)
    dens = np.broadcast_to(np.asarray(1.0 if density is None else density, float), (nb,))
    if np.any(~kin & ~(np.isfinite(dens) & (dens > 0))):
        raise ValueError(f"density must be a finite number > 0 (kg/m^2); got {density!r}")
    cap = max(len(p) for p in polys) if max_vertices is None else int(max_vertices)
    if cap < max(len(p) for p in polys):
        raise ValueError(
            f"max_vertices={cap} is smaller than the largest polygon "
            f"({max(len(p) for p in polys)} vertices)"
        )
    fields = {k: [] for k in Shapes.__dataclass_fields__}
    centroids = np.zeros((nb, 2))
    for i, p in enumerate(polys):
        m, c, j = mass_properties(p, dens[i])
        centroids[i] = c
        tab = vertex_tables(p - c, zone_fraction)
        n = len(p)
        for key, val in tab.items():
            pad = np.zeros((cap - n,) + val.shape[1:], val.dtype)
            fields[key].append(np.concatenate([val, pad]))
        fields["count"].append(n)
        fields["vmask"].append(np.arange(cap) < n)
        fields["radius"].append(np.linalg.norm(p - c, axis=1).max())
        fields["area"].append(polygon_area(p))
        fields["mass"].append(np.inf if kin[i] else m)
        fields["inertia"].append(np.inf if kin[i] else j)
        fields["inv_mass"].append(0.0 if kin[i] else 1.0 / m)
        fields["inv_inertia"].append(0.0 if kin[i] else 1.0 / j)
    arrays = {k: jnp.asarray(np.stack([np.asarray(x) for x in v])) for k, v in fields.items()}
    return Shapes(**arrays), centroids


def concat_shapes(a: Shapes, b: Shapes) -> Shapes:
    """Stack two :class:`Shapes` with the same vertex capacity (grains, then boundaries)."""
    if a.max_vertices != b.max_vertices:
        raise ValueError(
            f"concat_shapes: vertex capacities differ ({a.max_vertices} vs {b.max_vertices})"
        )
    keys = a.__dataclass_fields__
    return Shapes(**{k: jnp.concatenate([getattr(a, k), getattr(b, k)]) for k in keys})


@jax.custom_jvp
def rotation(phi: Float[Array, "..."]) -> Float[Array, "2 ..."]:
    """``(cos phi, sin phi)`` stacked, computed once (:func:`computed_once`; see
    :func:`rotate`): for :func:`rotate_by`, when several vectors turn by the same angles."""
    return computed_once(jnp.stack([jnp.cos(phi), jnp.sin(phi)]))


@rotation.defjvp
def _rotation_jvp(primals, tangents):
    """The derivative from the value itself, ``(-sin phi, cos phi) dphi``: with the plain
    rules, the tangent evaluated the sine and cosine a second time. Written in terms of
    :func:`rotation`, so it differentiates again (second derivatives, reverse mode)."""
    (phi,), (dphi,) = primals, tangents
    cs = rotation(phi)
    return cs, jnp.stack([-cs[1], cs[0]]) * dphi


def rotate_by(cs: Float[Array, "2 ..."], a: Float[Array, "... 2"]) -> Float[Array, "... 2"]:
    """``R(phi) a`` from ``cs = rotation(phi)``, broadcast against ``a[..., 0]``."""
    c, s = cs
    x, y = a[..., 0], a[..., 1]
    return jnp.stack([c * x - s * y, s * x + c * y], -1)


def rotate(phi: Float[Array, "..."], a: Float[Array, "... 2"]) -> Float[Array, "... 2"]:
    """``R(phi) a`` for vectors ``a (..., 2)``, ``phi`` (rad) broadcast against ``a[..., 0]``.

    Written out elementwise: XLA on CPU sends a contraction this small (a batch of 2x2
    matrix-vector products) to a library kernel several times slower than the fused
    arithmetic. The cosine and sine are evaluated once per angle (:func:`computed_once`):
    fused into their consumers, they were evaluated again for every element of every
    array that reads them. Several vectors turned by the same angles: :func:`rotation`
    once, then :func:`rotate_by` (one buffer, not one per call)."""
    return rotate_by(rotation(phi), a)


def world_vertices(shapes: Shapes, q: Float[Array, "bodies 3"]) -> Float[Array, "bodies V 2"]:
    """World coordinates (m) of every (padded) vertex for poses ``q = (x, y, phi)``."""
    return rotate(q[:, 2, None], shapes.rho) + q[:, None, :2]


# --- chamfering: sharp corners are cut near the vertex -----------------------------------

_CHAMFER_PASSES = 6
_CHAMFER_MAX_SHARE = 0.45  # the most of an adjacent edge one cut may take
_CHAMFER_SHRINKS = 12  # halvings of a cut that would swallow another vertex before giving up


def chamfer(
    vertices: np.ndarray,
    min_angle_deg: float = 70.0,
    cut: float | None = None,
    cut_fraction: float = 0.15,
) -> np.ndarray:
    """Cut every convex corner sharper than ``min_angle_deg``: the vertex is replaced by two
    vertices set back along both adjacent edges.

    A corner of interior angle ``theta`` becomes two corners of ``(180 + theta) / 2`` degrees,
    so one pass suffices for thresholds up to 90 degrees; the cut is repeated (at most
    6 passes) until no interior angle is below the threshold. Reflex vertices are never cut.
    A cut that would swallow another vertex of a non-convex polygon is halved until it does
    not (the corner is left as it is if that fails).

    **Arguments:**

    - `vertices`: ``(n, 2)`` simple polygon (m), any orientation.
    - `min_angle_deg`: threshold interior angle (degrees), in (0, 180).
    - `cut`: set-back distance along each adjacent edge (m), > 0; default
      ``cut_fraction`` times the shorter adjacent edge. Never more than 0.45 of either edge.
    - `cut_fraction`: the default cut as a fraction of the shorter adjacent edge, in (0, 0.45].

    **Returns:** the chamfered polygon ``(m, 2)`` (m), counter-clockwise, ``m >= n``, checked
    by :func:`validate_polygon`.
    """
    _check_open("min_angle_deg", min_angle_deg, 0.0, 180.0, "degrees")
    if cut is not None and not (_is_real(cut) and np.isfinite(cut) and cut > 0):
        raise ValueError(f"cut must be a finite length > 0 (m) or None; got {cut!r}")
    if not (_is_real(cut_fraction) and 0.0 < cut_fraction <= _CHAMFER_MAX_SHARE):
        raise ValueError(f"cut_fraction must be in (0, 0.45]; got {cut_fraction!r}")
    v = validate_polygon(vertices, name="chamfer: vertices")
    out = chamfer_ccw(v, np.deg2rad(min_angle_deg), cut, cut_fraction)
    return validate_polygon(out, name="chamfer: result")


def _is_real(x) -> bool:
    return isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(x, bool)


def _check_open(name, value, low, high, unit):
    if not (_is_real(value) and low < value < high):
        raise ValueError(f"{name} must be in ({low:g}, {high:g}) {unit}; got {value!r}")


def interior_angles(vertices: np.ndarray) -> np.ndarray:
    """Interior angle (rad) at each vertex of a CCW polygon ``(n, 2)``; above pi at reflex
    vertices."""
    v = np.asarray(vertices, dtype=float)
    e_in = v - np.roll(v, 1, axis=0)
    e_out = np.roll(v, -1, axis=0) - v
    turn = np.arctan2(_cross(e_in, e_out), np.sum(e_in * e_out, axis=1))
    return np.pi - turn


def chamfer_ccw(v, min_angle, cut, cut_fraction, passes=_CHAMFER_PASSES) -> np.ndarray:
    """Chamfer passes on a valid CCW polygon ``(n, 2)``; ``min_angle`` in rad. No validation."""
    for _ in range(passes):
        sharp = interior_angles(v) < min_angle
        if not sharp.any():
            break
        new = _cut_corners(v, sharp, cut, cut_fraction)
        if len(new) == len(v):  # every sharp corner was blocked
            break
        v = new
    return v


def _cut_corners(v, sharp, cut, cut_fraction) -> np.ndarray:
    """Replace each flagged vertex of the CCW polygon ``v`` by its two set-back points."""
    out = []
    for k in range(len(v)):
        pts = _corner_cut(v, k, cut, cut_fraction) if sharp[k] else None
        out.extend([v[k]] if pts is None else pts)
    return np.asarray(out)


def _corner_cut(v, k, cut, cut_fraction):
    """The two points ``p_k + c u_prev`` and ``p_k + c u_next`` replacing vertex k, with ``c``
    halved while the cut-off triangle holds another vertex; None if it never clears."""
    n = len(v)
    p, prev, nxt = v[k], v[k - 1], v[(k + 1) % n]
    l_prev, l_next = np.linalg.norm(prev - p), np.linalg.norm(nxt - p)
    short = min(l_prev, l_next)
    c = min(cut_fraction * short if cut is None else cut, _CHAMFER_MAX_SHARE * short)
    others = np.delete(v, [k - 1 if k else n - 1, k, (k + 1) % n], axis=0)
    for _ in range(_CHAMFER_SHRINKS):
        a = p + c * (prev - p) / l_prev
        b = p + c * (nxt - p) / l_next
        if not _any_in_triangle(others, p, a, b):
            return [a, b]
        c *= 0.5
    return None


def _any_in_triangle(points, p, a, b) -> bool:
    """Whether any of ``points`` ``(m, 2)`` lies in the closed CCW triangle ``(p, a, b)``."""
    if len(points) == 0:
        return False
    tol = -1e-12 * float(np.sum((a - p) ** 2) + np.sum((b - p) ** 2))
    tri = np.stack([p, b, a])  # a triangle with a before b is clockwise: reverse it
    inside = np.ones(len(points), bool)
    for i in range(3):
        s, t = tri[i], tri[(i + 1) % 3]
        inside &= _cross(t - s, points - s) >= tol
    return bool(inside.any())
