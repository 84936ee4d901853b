"""The scene (geometry, parameters, boundary motion, static configuration).

A :class:`Scene` is a pytree: its arrays (shapes, parameters, motion) are traced and can be
batched with ``jax.vmap``; its ``config``, ``capacity`` and ``container`` are static (a change
recompiles).

:func:`make_scene` checks everything it is given before any work is traced: the scalar
arguments, the parameters, the motion, every polygon, and the initial placement (no two
grains overlap, no grain overlaps a boundary, no grain sticks out of the container). The
scene also decides which effects it simulates: boundaries whose motion has a non-zero
amplitude are simulated as moving (see :class:`PhysicsConfig`).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._boundaries import Motion
from ._config import Capacity, Params, PhysicsConfig, check_param, check_params, concrete_array
from ._geometry import Shapes, convex_hull, orient, pack_shapes, polygon_area
from ._tools import Tools, polygon_inertia_per_mass

__all__ = ["Scene", "make_scene"]


class Scene(eqx.Module):
    """Everything that defines a simulation except its state. Build it with
    :func:`make_scene`, change it with the ``with_*`` methods (each checks its input).

    **Fields:**

    - `shapes`: :class:`Shapes` of ``n_grains`` grains followed by the boundary bodies.
    - `params`: :class:`Params` (traced, differentiable).
    - `motion`: :class:`Motion` of the boundary bodies (traced).
    - `n_grains`: number of grains (static).
    - `config`: :class:`PhysicsConfig` (static); its `moving_boundaries` is always a bool.
    - `capacity`: :class:`Capacity` buffer sizes (static).
    - `container`: the container interior ``(x0, y0, x1, y1)`` (m) the grains were checked
      to start in, or None (static).
    - `tools`: :class:`~jaxballast.Tools`, boundary bodies free in some degrees of freedom
      under applied loads, or None (nothing of them is traced). Set with :meth:`with_tools`.
    """

    shapes: Shapes
    params: Params
    motion: Motion
    n_grains: int = eqx.field(static=True)
    config: PhysicsConfig = eqx.field(static=True)
    capacity: Capacity = eqx.field(static=True)
    container: tuple[float, float, float, float] | None = eqx.field(static=True, default=None)
    tools: Tools | None = None

    def __check_init__(self):
        if not isinstance(self.config, PhysicsConfig):
            raise ValueError(f"Scene.config must be a PhysicsConfig; got {self.config!r}")
        if not isinstance(self.capacity, Capacity):
            raise ValueError(f"Scene.capacity must be a Capacity; got {self.capacity!r}")
        if self.config.moving_boundaries is None:
            raise ValueError(
                "Scene.config.moving_boundaries is None (undecided); build scenes with "
                "make_scene, which decides it from the motion"
            )
        _check_moving(self.config, self.motion, "Scene")

    @property
    def n_bodies(self) -> int:
        return self.shapes.n_bodies

    @property
    def n_boundaries(self) -> int:
        return self.shapes.n_bodies - self.n_grains

    def with_capacity(self, capacity: Capacity) -> Scene:
        """The same scene with other buffer sizes."""
        if not isinstance(capacity, Capacity):
            raise ValueError(f"with_capacity: expected a Capacity; got {capacity!r}")
        return dataclasses.replace(self, capacity=capacity)

    def with_config(self, **changes) -> Scene:
        """The same scene with some :class:`PhysicsConfig` fields changed.

        ``moving_boundaries=None`` lets the scene decide again from its motion;
        ``moving_boundaries=False`` on a scene whose boundaries move is an error (change the
        motion with :meth:`with_motion` first)."""
        _check_fields("with_config", PhysicsConfig, changes)
        config = dataclasses.replace(self.config, **changes)
        config = _resolve_moving(config, self.motion, "with_config")
        return dataclasses.replace(self, config=config)

    def with_params(self, **changes) -> Scene:
        """The same scene with some parameters replaced (values may be traced). Each concrete
        value is checked like :class:`Params` checks it."""
        _check_fields("with_params", Params, changes)
        for k, val in changes.items():
            check_param(k, val)
        p = self.params
        for k, val in changes.items():
            p = eqx.tree_at(lambda x, k=k: getattr(x, k), p, jnp.asarray(val, dtype=float))
        return eqx.tree_at(lambda s: s.params, self, p)

    def with_motion(
        self, amplitude=None, frequency=None, phase=None, t_start=None, t_end=None, ramp=None
    ) -> Scene:
        """The same scene with another sinusoidal boundary motion about its own reference
        poses (``motion.pose0``, the boundary centroids :func:`make_scene` computed).

        **Arguments** (each None keeps the current value; see :class:`Motion`): `amplitude`
        ``(B, 3)`` or ``(3,)`` (m, m, rad); `frequency` ``(B,)`` or a scalar (Hz, >= 0);
        `phase` ``(B,)`` (per body), ``(B, 3)`` or ``(1, 3)`` (per axis) or a scalar (rad);
        `t_start`, `t_end` (s) and `ramp` (s, the amplitude's rise and fall) scalars. Values
        may be traced.

        The configuration follows the motion: a non-zero (or traced) amplitude sets
        ``moving_boundaries=True``; with zero amplitude the current setting is kept (a
        ``True`` never silently turns off; use ``with_config(moving_boundaries=False)``)."""
        given = dict(amplitude=amplitude, frequency=frequency, phase=phase, t_start=t_start,
                     t_end=t_end, ramp=ramp)  # fmt: skip
        motion = self.motion.replace(**{k: v for k, v in given.items() if v is not None})
        return self._moved(motion)

    def with_path(self, times, offsets) -> Scene:
        """The same scene with a keyframed path of the boundary bodies (see
        :class:`Motion`): keyframe `times` ``(K,)`` (s, increasing, ``K >= 2``) and
        `offsets` ``(B, K, 3)`` from the reference poses (m, m, rad), e.g. a tamping tine's
        penetrate, squeeze, hold and withdraw. ``times=None, offsets=None`` removes the path.
        The vibration (:meth:`with_motion`) adds to it. Values may be traced."""
        return self._moved(self.motion.replace(path_times=times, path=offsets))

    def with_harmonics(self, sine, cosine=None) -> Scene:
        """The same scene with a Fourier waveform of the boundary bodies on the frequencies
        of their vibration (:meth:`with_motion`; see :class:`Motion`): sine and cosine
        coefficients ``(B, H, 3)`` (m, m, rad) of the harmonics ``k = 1 .. H``, under the
        vibration's envelope (start, end, ramps). A missing `cosine` is zeros;
        ``sine=None, cosine=None`` removes the harmonics. Values may be traced: a waveform's
        coefficients are many parameters for one reverse-mode gradient."""
        return self._moved(self.motion.replace(harmonic_sin=sine, harmonic_cos=cosine))

    def _moved(self, motion: Motion) -> Scene:
        config = self.config
        if motion.moves() is not False and not config.moving_boundaries:
            config = dataclasses.replace(config, moving_boundaries=True)
        return dataclasses.replace(self, motion=motion, config=config)

    def with_tools(self, tools: Tools | None) -> Scene:
        """The same scene with these :class:`~jaxballast.Tools` (None: no tools; their
        bodies become plain boundaries again). Each tool's body must be a boundary index
        below ``n_boundaries``; a missing moment of inertia is the uniform polygon's for the
        tool's mass. A tool's prescribed degrees of freedom follow the scene's motion
        (:meth:`with_motion`, :meth:`with_path`); its free ones start, in a solve from a state
        without tool state, where the motion puts them."""
        if tools is None:
            return dataclasses.replace(self, tools=None)
        if not isinstance(tools, Tools):
            raise ValueError(f"with_tools: expected a Tools or None; got {tools!r}")
        nb = self.n_boundaries
        bad = [b for b in tools.bodies if b >= nb]
        if bad:
            raise ValueError(
                f"Tools.bodies must be boundary indices < {nb} for this scene; got {bad}"
            )
        inertia = concrete_array("Tools.inertia", tools.inertia)
        if inertia is not None and np.any(np.isnan(inertia)):
            rho = np.asarray(self.shapes.rho)
            count = np.asarray(self.shapes.count)
            ratio = []
            for b in tools.bodies:
                k = self.n_grains + b
                ratio.append(polygon_inertia_per_mass(rho[k, : count[k]]))
            filled = np.where(np.isnan(inertia), np.asarray(tools.mass) * np.array(ratio), inertia)
            tools = eqx.tree_at(lambda t: t.inertia, tools, jnp.asarray(filled))
        return dataclasses.replace(self, tools=tools)


def _check_moving(config: PhysicsConfig, motion, where: str) -> None:
    if config.moving_boundaries is False and isinstance(motion, Motion) and motion.moves():
        raise ValueError(
            f"{where}: PhysicsConfig.moving_boundaries=False, but the boundary motion has a "
            "non-zero amplitude, which would be ignored; leave moving_boundaries as None (the "
            "scene decides) or set it to True, or give a motion with zero amplitude"
        )


def _resolve_moving(config: PhysicsConfig, motion: Motion, where: str) -> PhysicsConfig:
    """`config` with ``moving_boundaries`` decided by `motion` when it is None: True for a
    non-zero amplitude (or a traced one, which cannot be inspected), False for zero. An
    explicit False with a non-zero concrete amplitude is an error."""
    if config.moving_boundaries is None:
        return dataclasses.replace(config, moving_boundaries=motion.moves() is not False)
    _check_moving(config, motion, where)
    return config


def _check_fields(where: str, cls, changes) -> None:
    """Raise a ``ValueError`` naming the keys of `changes` that are not fields of `cls`."""
    names = [f.name for f in dataclasses.fields(cls)]
    unknown = [k for k in changes if k not in names]
    if unknown:
        raise ValueError(
            f"{where}: {cls.__name__} has no field {', '.join(map(repr, unknown))}; "
            f"the fields are {', '.join(names)}"
        )


def make_scene(
    grains: Sequence[np.ndarray],
    boundaries: Sequence[np.ndarray] = (),
    *,
    density: float = 2600.0,
    params: Params | None = None,
    config: PhysicsConfig | None = None,
    capacity: Capacity | None = None,
    zone_fraction: float = 0.2,
    max_vertices: int | None = None,
    motion: Motion | None = None,
    allow_overlap: bool = False,
    container: tuple[float, float, float, float] | None = None,
) -> tuple[Scene, Float[Array, "grains 3"]]:
    """Build a scene from grain and boundary polygons given in world coordinates (m).

    **Arguments:**

    - `grains`: list of ``(n_i, 2)`` vertex arrays, placed where the grains start.
    - `boundaries`: list of boundary polygons (kinematic bodies), e.g. :func:`box_polygons`.
    - `density`: areal density of the grains (kg/m^2 per metre thickness; solid rock
      2600 kg/m^3 times 1 m), finite and > 0: one value, one per grain, or one per body
      (grains then boundaries; the boundary entries are ignored).
    - `params`, `config`: defaults :class:`Params()` and :class:`PhysicsConfig()`. A
      ``config.moving_boundaries`` of None is decided here: True when `motion` has a
      non-zero (or traced) amplitude, False otherwise. An explicit False with a non-zero
      amplitude is an error.
    - `capacity`: default sized from the number of grains.
    - `zone_fraction`: sensitivity-zone depth as a fraction of each body's circumradius, in
      ``(0, 0.5]``.
    - `max_vertices`: vertex capacity (default the largest polygon).
    - `motion`: boundary motion with ``pose0`` of shape ``(B, 3)`` (default: fixed at their
      reference poses, the boundary centroids). To move the boundaries about those poses
      without building the scene twice, use :meth:`Scene.with_motion`.
    - `allow_overlap`: skip the overlap checks (for a deliberately overlapping release).
    - `container`: the container interior ``(x0, y0, x1, y1)`` (m), e.g.
      :func:`box_interior`; a grain with a vertex left of ``x0``, right of ``x1`` or below
      ``y0`` is an error (the top is open: grains may start above the walls). Stored as
      ``scene.container``.

    **Checks** (a ``ValueError`` naming the argument, the grains or the boundary, before
    anything is traced): the arguments above; every polygon (:func:`validate_polygon`); two
    grains, or a grain and a boundary, whose interiors overlap by more than ``1e-9`` of the
    smaller area (the exact intersection area; bodies that only touch are fine); a grain
    outside the container (tolerance 1e-9 m).

    **Returns:** ``(scene, q0)`` with ``q0 (grains, 3)`` the initial poses ``(x, y, 0)``.
    """
    grains, boundaries = list(grains), list(boundaries)
    if len(grains) == 0:
        raise ValueError("make_scene: need at least one grain (n_grains >= 1); got 0 grains")
    dens = _check_density(density, len(grains), len(boundaries))
    _check_scalar("zone_fraction", zone_fraction, "in (0, 0.5]", lambda v: 0 < v <= 0.5)
    if not isinstance(allow_overlap, (bool, np.bool_)):
        raise ValueError(f"make_scene: allow_overlap must be True or False; got {allow_overlap!r}")
    container = _check_container_arg(container)
    params = Params() if params is None else check_params(params)
    config = PhysicsConfig() if config is None else config
    if not isinstance(config, PhysicsConfig):
        raise ValueError(f"make_scene: config must be a PhysicsConfig; got {config!r}")
    if capacity is not None and not isinstance(capacity, Capacity):
        raise ValueError(f"make_scene: capacity must be a Capacity; got {capacity!r}")
    n, nb = len(grains), len(boundaries)
    if motion is not None:
        if not isinstance(motion, Motion):
            raise ValueError(f"make_scene: motion must be a Motion; got {type(motion).__name__}")
        if motion.pose0.shape != (nb, 3):
            raise ValueError(
                f"make_scene: motion.pose0 must have shape ({nb}, 3) for {nb} boundaries; "
                f"got {motion.pose0.shape}"
            )
        config = _resolve_moving(config, motion, "make_scene")
    kinematic = [False] * n + [True] * nb
    shapes, centroids = pack_shapes(
        grains + boundaries, dens, float(zone_fraction), max_vertices, kinematic
    )
    if container is not None or not allow_overlap:
        world = [_ccw(p) for p in grains + boundaries]
        if container is not None:
            _check_container(world[:n], container)
        if not allow_overlap:
            _check_overlaps(world[:n], world[n:])
    poses = np.concatenate([centroids, np.zeros((len(centroids), 1))], axis=1)
    if motion is None:
        motion = Motion(poses[n:])
        config = _resolve_moving(config, motion, "make_scene")
    capacity = default_capacity(n) if capacity is None else capacity
    scene = Scene(
        shapes=shapes,
        params=params,
        motion=motion,
        n_grains=n,
        config=config,
        capacity=capacity,
        container=container,
    )
    return scene, jnp.asarray(poses[:n])


def _check_density(density, n: int, nb: int) -> np.ndarray:
    """Per-body densities ``(n + nb,)`` from one value, one per grain, or one per body (the
    boundary entries are ignored); each grain's must be finite and > 0."""
    arr = concrete_array("make_scene: density", density)
    if arr is None:
        raise ValueError("make_scene: density must be concrete numbers (it is not traced)")
    if arr.shape not in ((), (n,), (n + nb,)):
        raise ValueError(
            f"make_scene: density must be one number, {n} (one per grain) or {n + nb} (one per "
            f"body); got shape {arr.shape}"
        )
    full = np.ones(n + nb)
    full[: arr.size if arr.ndim else n + nb] = arr
    ok = np.isfinite(full[:n]) & (full[:n] > 0)
    if not np.all(ok):
        i = int(np.argmin(ok))
        where = f" (grain {i})" if arr.ndim else ""
        raise ValueError(
            f"make_scene: density must be a finite areal density > 0 (kg/m^2); got "
            f"{float(full[i])!r}{where}"
        )
    return full


def _check_scalar(name, value, what, ok) -> None:
    arr = concrete_array(f"make_scene: {name}", value)
    if arr is None or arr.shape != ():
        raise ValueError(f"make_scene: {name} must be a single number, {what}; got {value!r}")
    v = float(arr)
    if not (math.isfinite(v) and ok(v)):
        raise ValueError(f"make_scene: {name} must be {what}; got {value!r}")


def _check_container_arg(container):
    if container is None:
        return None
    try:
        box = tuple(float(c) for c in container)
    except (TypeError, ValueError):
        box = ()
    if len(box) != 4 or not all(math.isfinite(c) for c in box):
        raise ValueError(
            f"make_scene: container must be four finite numbers (x0, y0, x1, y1) (m); "
            f"got {container!r}"
        )
    x0, y0, x1, y1 = box
    if not (x1 > x0 and y1 > y0):
        raise ValueError(
            f"make_scene: container (x0, y0, x1, y1) must have x1 > x0 and y1 > y0; got {box}"
        )
    return box


def _ccw(p) -> np.ndarray:
    v = np.asarray(p, dtype=float)
    return v[::-1].copy() if polygon_area(v) < 0 else v


def default_capacity(n_grains: int, skin: float = 0.005) -> Capacity:
    """Buffer sizes for a dense 2-D packing of ``n_grains``: a settled bed of ballast grains
    uses about 2.7 candidate pairs, 1.8 vertex contacts and 4.3 edge-test candidates per
    grain (experiments/README.md); the margins here are about 1.2-1.5x, and ``simulate``
    grows any buffer that overflows. A hash bucket of the cell list holds up to 16 grains: a
    settled bed needs 9-15 (its grains and those of other cells hashed to the same bucket),
    and a larger bucket costs a run no measurable time (it is read only when the neighbour
    list is rebuilt), while an overflow costs a rerun."""
    n = n_grains
    return Capacity(
        pairs=3 * n + 16, cell=16, skin=skin, contacts=3 * n + 64, candidates=6 * n + 128
    )


# --------------------------------------------------------------------------------------------
# Host-side checks of the initial placement (numpy, before anything is traced)
#
# Overlap test: axis-aligned bounding boxes first (a sort along one axis, vectorised), then a
# separating-axis test on the convex hulls (vectorised), and only for the pairs left the
# exact intersection area. That area is computed by Sutherland-Hodgman clipping of one
# polygon (any simple polygon) by each convex piece of the other (the polygon itself if it is
# convex, else the triangles of an ear-clipping triangulation). Clipping a simple polygon by a
# half-plane replaces each outside excursion by a segment of the boundary line; the signed
# (shoelace) area of the result is exactly the area inside the half-plane even when the true
# intersection has several parts, so the sum over the pieces is the exact overlap area.

_OVERLAP_RTOL = 1e-9  # an overlap counts when its area exceeds this share of the smaller body
_CONTAINER_TOL = 1e-9  # m
_CHUNK = 1 << 20  # candidate pairs handled at once (bounds the memory of the vectorised steps)
_SHOWN = 5  # offending pairs or grains named in an error message


class _Polys:
    """Padded vertex table of CCW polygons: `v` ``(N, M, 2)`` (rows padded by repeating the
    first vertex), `count` ``(N,)``, bounding boxes `lo`, `hi` ``(N, 2)``, `area` ``(N,)``,
    `convex` ``(N,)``."""

    def __init__(self, polys: list[np.ndarray]):
        self.polys = polys
        self.count = np.array([len(p) for p in polys])
        n, m = len(polys), int(self.count.max())
        flat = np.concatenate(polys)
        starts = np.concatenate([[0], np.cumsum(self.count)[:-1]])
        owner = np.repeat(np.arange(n), self.count)
        pos = np.arange(len(flat)) - starts[owner]
        self.v = np.repeat(flat[starts][:, None, :], m, axis=1)
        self.v[owner, pos] = flat
        self.lo = np.minimum.reduceat(flat, starts, axis=0)
        self.hi = np.maximum.reduceat(flat, starts, axis=0)
        e = _next(self.v, self.count) - self.v
        self.area = 0.5 * np.sum(_cross(self.v, _next(self.v, self.count)), axis=1)
        turn = _cross(e, _next(e, self.count))
        scale = np.sum(e * e, axis=-1)
        valid = np.arange(m)[None] < self.count[:, None]
        self.convex = np.all(~valid | (turn >= -1e-12 * scale), axis=1)
        self._hulls = None
        self._pieces: dict[int, list[np.ndarray]] = {}

    def hulls(self) -> tuple[np.ndarray, np.ndarray]:
        """Padded convex hulls ``(N, H, 2)`` and their vertex counts (the polygon itself when
        it is convex)."""
        if self._hulls is None:
            hulls = [
                p if c else convex_hull(p) for p, c in zip(self.polys, self.convex, strict=True)
            ]
            count = np.array([len(h) for h in hulls])
            h = np.repeat(np.stack([p[0] for p in hulls])[:, None, :], count.max(), axis=1)
            for i, p in enumerate(hulls):
                h[i, : len(p)] = p
            self._hulls = (h, count)
        return self._hulls

    def pieces(self, i: int) -> list[np.ndarray]:
        """Convex CCW polygons with disjoint interiors whose union is polygon `i`."""
        if i not in self._pieces:
            p = self.polys[i]
            self._pieces[i] = [p] if self.convex[i] else [p[t] for t in _triangulate(p)]
        return self._pieces[i]


def _cross(a, b):
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _next(v, count):
    """``v`` shifted by one vertex along each padded row (cyclically within its count)."""
    j = np.arange(v.shape[1])[None]
    nxt = np.where(j + 1 < count[:, None], j + 1, 0)
    return v[np.arange(len(v))[:, None], nxt]


def _triangulate(p: np.ndarray) -> list[list[int]]:
    """Ear-clipping triangulation of a simple CCW polygon: vertex index triples."""
    idx = list(range(len(p)))
    tris = []
    scale = float(np.ptp(p, axis=0).max()) ** 2
    while len(idx) > 3:
        ear = _find_ear(p, idx, strict=True)
        if ear is None:
            ear = _find_ear(p, idx, strict=False)
        if ear is None:  # only near-degenerate corners left: cut the most convex one
            m = len(idx)
            turns = [orient(p[idx[k - 1]], p[idx[k]], p[idx[(k + 1) % m]]) for k in range(m)]
            ear = int(np.argmax(turns))
        m = len(idx)
        tri = [idx[ear - 1], idx[ear], idx[(ear + 1) % m]]
        if abs(orient(*p[tri])) > 1e-14 * scale:  # a straight corner adds no triangle
            tris.append(tri)
        idx.pop(ear)
    tris.append(idx)
    return tris


def _find_ear(p, idx, strict: bool) -> int | None:
    m = len(idx)
    for k in range(m):
        a, b, c = p[idx[k - 1]], p[idx[k]], p[idx[(k + 1) % m]]
        if orient(a, b, c) <= 0:
            continue
        others = p[[idx[t] for t in range(m) if t not in ((k - 1) % m, k, (k + 1) % m)]]
        d = np.stack(
            [_cross(b - a, others - a), _cross(c - b, others - b), _cross(a - c, others - c)]
        )
        inside = np.all(d >= 0, axis=0) if strict else np.all(d > 0, axis=0)
        if not np.any(inside):
            return k
    return None


def _box_pairs(lo, hi) -> np.ndarray:
    """Pairs ``(P, 2)`` ``i < j`` whose bounding boxes overlap with positive area: sorted along
    the axis that gives fewer candidates, each box against the boxes that start inside it."""
    n = len(lo)
    best = None
    for ax in (0, 1):
        order = np.argsort(lo[:, ax], kind="stable")
        end = np.searchsorted(lo[order, ax], hi[order, ax], side="left")
        cnt = np.maximum(end - np.arange(n) - 1, 0)
        if best is None or cnt.sum() < best[1].sum():
            best = (order, cnt)
    order, cnt = best
    out = []
    rows = np.arange(n)
    csum = np.cumsum(cnt)
    start = 0
    while start < n:  # blocks of rows with at most about _CHUNK candidate pairs
        stop = max(
            int(np.searchsorted(csum, csum[start] - cnt[start] + _CHUNK, "right")), start + 1
        )
        c = cnt[start:stop]
        i = np.repeat(rows[start:stop], c)
        j = i + 1 + np.arange(len(i)) - np.repeat(np.cumsum(c) - c, c)
        i, j = order[i], order[j]
        keep = np.all((lo[j] < hi[i]) & (lo[i] < hi[j]), axis=1)
        out.append(np.stack([np.minimum(i, j), np.maximum(i, j)], 1)[keep])
        start = stop
    return np.concatenate(out) if out else np.zeros((0, 2), int)


def _cross_box_pairs(lo_a, hi_a, lo_b, hi_b) -> np.ndarray:
    """Pairs ``(i, j)`` of a body of set a and one of set b whose boxes overlap."""
    out = []
    step = max(1, _CHUNK // max(len(lo_b), 1))
    for s in range(0, len(lo_a), step):
        la, ha = lo_a[s : s + step, None], hi_a[s : s + step, None]
        hit = np.all((lo_b[None] < ha) & (la < hi_b[None]), axis=2)
        i, j = np.nonzero(hit)
        out.append(np.stack([i + s, j], 1))
    return np.concatenate(out) if out else np.zeros((0, 2), int)


def _hulls_disjoint(polys: _Polys, pairs: np.ndarray) -> np.ndarray:
    """Per pair, whether an edge of one convex hull separates it from the other hull (then the
    interiors are disjoint)."""
    h, count = polys.hulls()
    edge = _next(h, count) - h
    normal = np.stack([edge[..., 1], -edge[..., 0]], axis=-1)  # outward for CCW
    offset = np.sum(normal * h, axis=-1)
    valid = np.arange(h.shape[1])[None] < count[:, None]
    out = np.zeros(len(pairs), bool)
    step = max(1, _CHUNK // h.shape[1] ** 2)
    for s in range(0, len(pairs), step):
        a, b = pairs[s : s + step, 0], pairs[s : s + step, 1]
        for x, y in ((a, b), (b, a)):  # edges of x against the vertices of y
            sep = np.einsum("kpd,kqd->kpq", normal[x], h[y]).min(axis=2) - offset[x]
            out[s : s + step] |= np.any(valid[x] & (sep >= 0), axis=1)
    return out


def _overlap_areas(polys: _Polys, pairs: np.ndarray) -> np.ndarray:
    """Exact intersection areas (m^2) of the polygon pairs."""
    subj, clip, owner = [], [], []
    for k, (a, b) in enumerate(pairs):
        if not polys.convex[b] and polys.convex[a]:
            a, b = b, a
        elif not polys.convex[b] and len(polys.pieces(a)) < len(polys.pieces(b)):
            a, b = b, a
        for piece in polys.pieces(b):
            subj.append(polys.polys[a])
            clip.append(piece)
            owner.append(k)
    if not owner:
        return np.zeros(len(pairs))
    s, c = _Polys(subj), _Polys(clip)
    origin = s.v[:, :1]  # clip in coordinates local to each subject (less cancellation)
    areas = _clip_areas(s.v - origin, s.count, c.v - origin, c.count)
    return np.bincount(np.asarray(owner), weights=areas, minlength=len(pairs))


def _clip_areas(p, cnt, c, c_cnt) -> np.ndarray:
    """Signed areas of the subjects ``p (K, W, 2)`` (counts `cnt`) clipped by the convex CCW
    polygons ``c (K, C, 2)`` (counts `c_cnt`), batched Sutherland-Hodgman."""
    k = len(p)
    rows = np.arange(k)[:, None]
    for e in range(c.shape[1]):
        active = (e < c_cnt)[:, None]
        a = c[:, e]
        edge = c[np.arange(k), np.where(e + 1 < c_cnt, e + 1, 0)] - a
        inward = np.stack([-edge[:, 1], edge[:, 0]], axis=1)
        w = p.shape[1]
        valid = np.arange(w)[None] < cnt[:, None]
        d = np.einsum("kwd,kd->kw", p - a[:, None], inward)
        p_next, d_next = _next(p, cnt), _next(d[..., None], cnt)[..., 0]
        inside = d >= 0
        crossing = inside != (d_next >= 0)
        t = np.where(crossing, d / np.where(crossing, d - d_next, 1.0), 0.0)
        x = p + t[..., None] * (p_next - p)
        keep = np.stack([valid & (inside | ~active), valid & crossing & active], axis=2)
        keep = keep.reshape(k, 2 * w)
        pts = np.stack([p, x], axis=2).reshape(k, 2 * w, 2)
        cnt = keep.sum(axis=1)
        order = np.argsort(~keep, axis=1, kind="stable")[:, : max(int(cnt.max()), 1)]
        p = pts[rows, order]
    valid = np.arange(p.shape[1])[None] < cnt[:, None]
    return 0.5 * np.sum(np.where(valid, _cross(p, _next(p, cnt)), 0.0), axis=1)


def _overlapping(polys: _Polys, pairs: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool]:
    """The pairs whose overlap exceeds the tolerance, their areas, and whether the search
    stopped early (after the first block of candidates that had any)."""
    found, areas = [], []
    for s in range(0, len(pairs), _CHUNK // 16):
        block = pairs[s : s + _CHUNK // 16]
        block = block[~_hulls_disjoint(polys, block)]
        if len(block) == 0:
            continue
        area = _overlap_areas(polys, block)
        limit = _OVERLAP_RTOL * np.minimum(polys.area[block[:, 0]], polys.area[block[:, 1]])
        bad = area > limit
        if np.any(bad):
            found.append(block[bad])
            areas.append(area[bad])
            return np.concatenate(found), np.concatenate(areas), s + _CHUNK // 16 < len(pairs)
    return np.zeros((0, 2), int), np.zeros(0), False


def _check_overlaps(grains: list[np.ndarray], boundaries: list[np.ndarray]) -> None:
    """Raise a ``ValueError`` naming grain indices and overlap areas for two grains, or a grain
    and a boundary, whose interiors overlap by more than the tolerance."""
    polys = _Polys(grains + boundaries)
    n = len(grains)
    pairs = _box_pairs(polys.lo[:n], polys.hi[:n])
    bad, area, early = _overlapping(polys, pairs)
    if len(bad):
        raise ValueError(
            _overlap_message(polys, bad, area, early, lambda i, j: f"grains {i} and {j}")
        )
    if boundaries:
        pairs = _cross_box_pairs(polys.lo[:n], polys.hi[:n], polys.lo[n:], polys.hi[n:])
        pairs[:, 1] += n
        bad, area, early = _overlapping(polys, pairs)
        if len(bad):
            name = lambda i, j: f"grain {i} and boundary {j - n}"
            raise ValueError(_overlap_message(polys, bad, area, early, name))


def _overlap_message(polys, bad, area, early, name) -> str:
    share = area / np.minimum(polys.area[bad[:, 0]], polys.area[bad[:, 1]])
    order = np.argsort(-share)
    listed = "; ".join(
        f"{name(int(bad[k, 0]), int(bad[k, 1]))} overlap by {area[k]:.3g} m^2 "
        f"({100 * share[k]:.3g} % of the smaller)"
        for k in order[:_SHOWN]
    )
    more = len(bad) - _SHOWN
    total = (
        f"{'at least ' if early else ''}{len(bad)} overlapping pair{'s' if len(bad) > 1 else ''}"
    )
    return (
        f"make_scene: {total}: {listed}{f'; and {more} more' if more > 0 else ''}. Place the "
        "bodies apart, or pass allow_overlap=True to start from an overlapping release."
    )


def _check_container(grains: list[np.ndarray], container) -> None:
    """Raise naming the grains with a vertex left of ``x0``, right of ``x1`` or below ``y0``
    (the top is open); tolerance 1e-9 m."""
    x0, y0, x1, _ = container
    flat = np.concatenate(grains)
    owner = np.repeat(np.arange(len(grains)), [len(g) for g in grains])
    tol = _CONTAINER_TOL
    out = (flat[:, 0] < x0 - tol) | (flat[:, 0] > x1 + tol) | (flat[:, 1] < y0 - tol)
    if not np.any(out):
        return
    ids = np.unique(owner[out])
    details = []
    for i in ids[:_SHOWN]:
        g = grains[i]
        lo, hi = g.min(axis=0), g.max(axis=0)
        side = []
        if lo[0] < x0 - tol:
            side.append(f"reaches x = {lo[0]:.6g} < x0 = {x0:.6g}")
        if hi[0] > x1 + tol:
            side.append(f"reaches x = {hi[0]:.6g} > x1 = {x1:.6g}")
        if lo[1] < y0 - tol:
            side.append(f"reaches y = {lo[1]:.6g} < y0 = {y0:.6g}")
        details.append(f"grain {i} {' and '.join(side)}")
    more = f"; and {len(ids) - _SHOWN} more" if len(ids) > _SHOWN else ""
    raise ValueError(
        f"make_scene: {len(ids)} grain{'s' if len(ids) > 1 else ''} outside the container "
        f"(x0, y0, x1, y1) = {tuple(container)} m: {'; '.join(details)}{more}"
    )
