"""The fill stage: generate grains, place them without overlap above a box, drop them under
gravity until they settle (kinetic energy below a threshold) or a time limit."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from .._boundaries import box_polygons
from .._config import Capacity, Params, PhysicsConfig
from .._grading import Grading, generate_polygons
from .._scene import Scene, default_capacity, make_scene
from .._simulate import initial_state, simulate
from .._state import Run, Settle
from .._timestep import DEFAULT_ACCURACY, step_for

__all__ = ["FillSpec", "place_above", "place_in_region", "fill_scene", "fill", "fill_members"]


@dataclasses.dataclass(frozen=True)
class FillSpec:
    """A box-filling scene.

    **Fields:** `n_grains`; `grading` (:class:`Grading`); `width` inner box width (m; None:
    ``max(3 d_max, 1.2 d_mean sqrt(n_grains))``, a bed about as high as it is wide);
    `wall_height` (m; None: twice the expected bed height); `density` (kg/m^2 per m
    thickness); `seed`; `gap` spacing between placed grains as a fraction of the largest
    grain size.
    """

    n_grains: int = 300
    grading: Grading = dataclasses.field(default_factory=Grading)
    width: float | None = None
    wall_height: float | None = None
    density: float = 2600.0
    seed: int = 0
    gap: float = 0.05

    def __post_init__(self):
        if not (isinstance(self.n_grains, int) and self.n_grains >= 1):
            raise ValueError(f"FillSpec.n_grains must be an integer >= 1; got {self.n_grains!r}")
        for name in ("width", "wall_height"):
            val = getattr(self, name)
            if val is not None and not (math.isfinite(val) and val > 0):
                raise ValueError(f"FillSpec.{name} must be a length > 0 (m) or None; got {val!r}")
        if not (math.isfinite(self.density) and self.density > 0):
            raise ValueError(f"FillSpec.density must be > 0 (kg/m^2); got {self.density!r}")
        if not (0 <= self.gap < 10):
            raise ValueError(f"FillSpec.gap must be in [0, 10); got {self.gap!r}")

    def in_box(self, container: tuple[float, float, float, float]) -> FillSpec:
        """This spec with the inner box ``container`` ``(x0, y0, x1, y1)`` (m) of another bed
        (its scene's ``container``): beds of other seeds poured into the same box, as the
        members of an ensemble must be (:func:`jaxballast.stack_members`)."""
        x0, y0, x1, y1 = container
        return dataclasses.replace(self, width=x1 - x0, wall_height=y1 - y0)


def place_above(polygons, x0: float, width: float, y0: float, gap: float, seed: int):
    """Translate body-frame polygons, each turned by a random angle, onto shelves (rows)
    above height ``y0`` within ``[x0, x0 + width]`` (m). Grains sit side by side by their
    bounding boxes with a gap of ``gap`` times the largest grain size; each row is as high as
    its tallest grain. No two overlap. Returns world-coordinate polygons."""
    column = np.array([[x0, y0], [x0 + width, y0], [x0 + width, y0 + 1.0], [x0, y0 + 1.0]])
    try:
        return place_in_region(polygons, column, gap, seed)
    except _TooNarrow as err:
        raise ValueError(
            f"box width {width:g} m is smaller than the largest grain ({err.size:g} m)"
        ) from None


class _TooNarrow(ValueError):
    """A region narrower at its top than the largest grain (`size`, m) plus its gaps."""

    def __init__(self, message: str, size: float):
        super().__init__(message)
        self.size = size


def _turn(p, a):
    rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    return p @ rot.T


def _extent(region: np.ndarray, y: float) -> tuple[float, float]:
    """Horizontal extent ``(x_left, x_right)`` of a convex polygon at height ``y`` (clamped
    to its top and bottom)."""
    lo, hi = region[:, 1].min(), region[:, 1].max()
    y = min(max(y, lo), hi)
    xs = []
    for a, b in zip(region, np.roll(region, -1, axis=0), strict=True):
        if (a[1] - y) * (b[1] - y) <= 0 and a[1] != b[1]:
            xs.append(a[0] + (y - a[1]) * (b[0] - a[0]) / (b[1] - a[1]))
        elif a[1] == b[1] == y:
            xs += [a[0], b[0]]
    return min(xs), max(xs)


def _is_convex(region: np.ndarray) -> bool:
    d = np.roll(region, -1, axis=0) - region
    cross = d[:, 0] * np.roll(d, -1, axis=0)[:, 1] - d[:, 1] * np.roll(d, -1, axis=0)[:, 0]
    return bool(np.all(cross > 0))


def _row(region, y, top, pad, spans):
    """The row at height `y` for the grains of `spans` ``(w, h)`` in turn: its extent
    ``(left, right)`` over the row's whole height, the number of grains it takes and its
    height. The height is that of the tallest grain the row takes and the extent is taken
    over that height, so the two are settled together (a taller row is narrower in a
    region that narrows upwards: at most as many grains, at most as tall)."""
    tallest = spans[0][1]
    while True:
        (l0, r0), (l1, r1) = _extent(region, y), _extent(region, min(y + tallest, top))
        left, right = max(l0, l1) + pad, min(r0, r1) - pad
        x, count = left, 0
        while count < len(spans) and x + spans[count][0] <= right:
            x += spans[count][0] + pad
            count += 1
        height = max((h for _, h in spans[:count]), default=tallest)
        if height <= tallest:
            return left, right, count, height
        tallest = height


def place_in_region(polygons, region: np.ndarray, gap: float, seed: int):
    """Translate body-frame polygons, each turned by a random angle, into rows inside a
    convex CCW region ``(n, 2)`` (m), from its bottom up: grains sit side by side by their
    bounding boxes with a gap of ``gap`` times the largest grain size, each row within the
    region's extent over the row's height. Rows past the region's top keep the top's extent
    (the surplus falls onto the fill). No two overlap. Returns world-coordinate polygons."""
    region = np.asarray(region, float)
    if region.ndim != 2 or region.shape[1] != 2 or len(region) < 3 or not _is_convex(region):
        raise ValueError("region must be a convex counter-clockwise polygon (n >= 3, 2)")
    if not (isinstance(gap, (int, float)) and math.isfinite(gap) and 0 <= gap < 10):
        raise ValueError(f"place_in_region: gap must be in [0, 10) (grain sizes); got {gap!r}")
    rng = np.random.default_rng(seed + 7919)
    turned = [_turn(p, rng.uniform(0, 2 * np.pi)) for p in polygons]
    spans = [np.ptp(p, axis=0) for p in turned]
    size = max(float(np.max(sp)) for sp in spans)
    pad = gap * size
    top = float(region[:, 1].max())
    out, i, y = [], 0, float(region[:, 1].min()) + pad
    while i < len(turned):
        left, right, count, tallest = _row(region, y, top, pad, spans[i:])
        if right - left < size:
            if y + tallest >= top:
                width = right - left + 2 * pad
                raise _TooNarrow(f"the region is {width:g} m wide at its top, less than the "
                                 f"largest grain ({size:g} m) with its gaps", size)  # fmt: skip
            y += tallest + pad
            continue
        x = left
        for p, (w, _) in zip(turned[i : i + count], spans[i : i + count], strict=True):
            out.append(p - p.min(axis=0) + np.array([x, y]))
            x += w + pad
        i += count
        y = y + tallest + pad
    return out


def fill_scene(
    spec: FillSpec = FillSpec(),
    params: Params | None = None,
    config: PhysicsConfig | None = None,
    capacity: Capacity | None = None,
    max_vertices: int | None = None,
):
    """Build the fill scene and its initial state (grains at rest above the box).
    `capacity`: the buffers (default :func:`jaxballast.default_capacity` of the bed, with a
    skin of a tenth of its mean grain size); `max_vertices`: the vertex tables' width
    (default the bed's largest grain; e.g. ``spec.grading.vertices[1]`` for beds of several
    seeds that are to share one compiled program).

    Returns ``(scene, state, box)`` with ``box = (x0, y0, x1, y1)`` the inner box (m)."""
    polys = generate_polygons(spec.n_grains, spec.grading, seed=spec.seed)
    sizes = np.array([2 * np.linalg.norm(p, axis=1).max() for p in polys])
    d_mean = float(sizes.mean())
    width = spec.width or max(3.0 * sizes.max(), d_mean * math.sqrt(spec.n_grains) * 1.2)
    bed = spec.n_grains * d_mean**2 * 0.6 / width
    wall = spec.wall_height or max(2.0 * bed, 2 * sizes.max())
    placed = place_above(polys, 0.0, width, 0.2 * d_mean, spec.gap, spec.seed)
    boundaries = box_polygons(width, wall, thickness=max(0.5 * sizes.max(), 0.05 * width))
    capacity = capacity or default_capacity(spec.n_grains, skin=0.1 * d_mean)
    scene, q0 = make_scene(
        placed, boundaries, density=spec.density, params=params, config=config,
        capacity=capacity, container=(0.0, 0.0, width, wall), max_vertices=max_vertices,
    )  # fmt: skip
    return scene, initial_state(scene, q0), (0.0, 0.0, width, wall)


def fill(
    scene: Scene,
    state,
    t_max: float = 3.0,
    dt: float | None = None,
    settle_speed: float = 0.01,
    n_saves: int = 50,
    progress: bool = False,
    series: bool = False,
    accuracy: float | str = DEFAULT_ACCURACY,
    on_chunk=None,
    resume=None,
    porosity_grid=None,
) -> Run:
    """Drop the grains under gravity until they settle or ``t_max`` (s).

    Settled means a kinetic energy below that of every grain moving at ``settle_speed``
    (m/s). ``dt`` defaults to :func:`~jaxballast.accurate_step` for the scene at
    `accuracy` (relative error of an impact's restitution and energy; ``"stable"``: the
    stable step, :func:`~jaxballast.stable_step`, fastest and least accurate). With
    `series`, the metric series of :func:`jaxballast.solve` are saved at the ``n_saves``
    times. `on_chunk`, `resume` and `porosity_grid` are :func:`jaxballast.simulate`'s
    (checkpoints; local porosity maps in the series)."""
    dt = step_for(scene, accuracy) if dt is None else dt
    mass = float(np.asarray(scene.shapes.mass[: scene.n_grains]).sum())
    settle = Settle(kinetic_energy=0.5 * mass * settle_speed**2, min_time=0.1)
    return simulate(
        scene, state, t_max, dt, n_saves=n_saves, settle=settle, progress=progress,
        series=series and n_saves > 0, on_chunk=on_chunk, resume=resume,
        porosity_grid=porosity_grid if series and n_saves > 0 else None,
    )  # fmt: skip


def fill_members(
    spec: FillSpec,
    seeds,
    params: Params | None = None,
    config: PhysicsConfig | None = None,
    **fill_kwargs,
) -> tuple[list[Scene], list]:
    """One bed of `spec` per seed of `seeds` (>= 1), each poured by :func:`fill` (with
    `fill_kwargs`) into the first seed's box (:meth:`FillSpec.in_box`): an ensemble's
    members, ready for :func:`jaxballast.stack_members`. Every bed has the first one's
    buffers and vertex tables as wide as the grading allows (``spec.grading.vertices[1]``),
    so the fills share one compiled program. **Returns:** the settled scenes and their final
    states, in the order of `seeds`."""
    seeds = list(seeds)
    if not seeds:
        raise ValueError("fill_members: give at least one seed")
    scenes, states = [], []
    width, capacity = spec.grading.vertices[1], None
    for seed in seeds:
        scene, state, _ = fill_scene(
            dataclasses.replace(spec, seed=seed), params, config, capacity, max_vertices=width
        )
        if not scenes:
            spec, capacity = spec.in_box(scene.container), scene.capacity
        run = fill(scene, state, **fill_kwargs)
        scenes.append(run.scene)
        states.append(run.final)
    return scenes, states
