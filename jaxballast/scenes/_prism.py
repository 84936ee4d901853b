"""The ballast prism in cross-section: a trapezoid (crest width, height, shoulder slopes) on
a flat subgrade, filled with grains placed in rows inside it and dropped under gravity.

Units: m. The subgrade's top is ``y = 0`` and the prism is centred on ``x = 0``.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence

import numpy as np

from .. import metrics
from .._config import Capacity, Params, PhysicsConfig
from .._geometry import polygon_area, world_vertices
from .._grading import Grading, generate_polygons
from .._scene import default_capacity, make_scene
from .._simulate import initial_state
from .._state import Run
from .._timestep import DEFAULT_ACCURACY
from ._fill import fill, place_in_region

__all__ = [
    "PrismSpec", "prism_polygon", "prism_core", "prism_measure", "prism_scene", "fill_in_lifts",
    "Lift",
]  # fmt: skip

# Bed area one grain takes in a loose fill, in units of its squared mean size (the same
# figure the box fill uses to size its walls).
_AREA_PER_GRAIN = 0.6


@dataclasses.dataclass(frozen=True)
class PrismSpec:
    """A ballast prism on a flat subgrade.

    **Fields:** `crest_width` width of the prism's top (m, > 0); `height` (m, > 0);
    `slope` run per unit rise of each shoulder (-, > 0; 1.5 is a 1:1.5 shoulder, about 34
    degrees); `n_grains` (None: the prism's area over the area a grain takes in a loose fill,
    ``0.6 d_mean^2``); `grading`; `subgrade_margin` how far the subgrade reaches past each toe
    (m, >= 0; None: half the base width), where a kerb one grain size high ends it;
    `density` (kg/m^2 per m thickness); `seed`; `gap` spacing between placed grains as a
    fraction of the largest grain size; `lift` the thickness of the layers a scene file's
    fill places one after the other (m, > 0; None: one pour, :func:`fill_in_lifts`).
    """

    crest_width: float = 0.6
    height: float = 0.3
    slope: float = 1.5
    n_grains: int | None = None
    grading: Grading = dataclasses.field(default_factory=Grading)
    subgrade_margin: float | None = None
    density: float = 2600.0
    seed: int = 0
    gap: float = 0.05
    lift: float | None = None

    def __post_init__(self):
        lift = self.lift
        if lift is not None and not (_real(lift) and 0 < lift):
            raise ValueError(f"PrismSpec.lift must be a thickness > 0 (m) or None; got {lift!r}")
        for name in ("crest_width", "height", "slope"):
            val = getattr(self, name)
            if not (_real(val) and val > 0):
                raise ValueError(f"PrismSpec.{name} must be finite and > 0; got {val!r}")
        n = self.n_grains
        if n is not None and not (isinstance(n, int) and not isinstance(n, bool) and n >= 1):
            raise ValueError(f"PrismSpec.n_grains must be an integer >= 1 or None; got {n!r}")
        m = self.subgrade_margin
        if m is not None and not (_real(m) and m >= 0):
            raise ValueError(f"PrismSpec.subgrade_margin must be >= 0 (m) or None; got {m!r}")
        if not (_real(self.density) and self.density > 0):
            raise ValueError(f"PrismSpec.density must be > 0 (kg/m^2); got {self.density!r}")
        if not (_real(self.gap) and 0 <= self.gap < 10):
            raise ValueError(f"PrismSpec.gap must be in [0, 10); got {self.gap!r}")

    @property
    def base_width(self) -> float:
        """Width of the prism at the subgrade (m): ``crest_width + 2 slope height``."""
        return self.crest_width + 2.0 * self.slope * self.height

    @property
    def area(self) -> float:
        """Cross-section area of the prism (m^2)."""
        return 0.5 * (self.crest_width + self.base_width) * self.height


def _real(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def prism_polygon(spec: PrismSpec) -> np.ndarray:
    """The prism's cross-section ``(4, 2)`` (CCW, m): toes on ``y = 0``, crest at
    ``y = height``, centred on ``x = 0``."""
    b, c, h = spec.base_width / 2, spec.crest_width / 2, spec.height
    return np.array([[-b, 0.0], [b, 0.0], [c, h], [-c, h]])


def prism_core(spec: PrismSpec, top: float | None = None) -> tuple[float, float, float, float]:
    """The core of the prism, the rectangle under its crest ``(x0, y0, x1, y1)`` (m): the
    region where porosity and settlement of a prism are measured (the shoulders slump). `top`
    defaults to the prism's height; pass the bed's height there less a grain size to keep
    the rough surface out."""
    top = spec.height if top is None else top
    if not (_real(top) and top > 0):
        raise ValueError(f"prism_core: top must be a height > 0 (m); got {top!r}")
    c = spec.crest_width / 2
    return (-c, 0.0, c, float(top))


def prism_measure(scene, state, spec: PrismSpec) -> tuple[float, float]:
    """The crest height and the core's porosity of a prism bed ``(h, n)`` (m, -): `h` the
    mean top of the grain material over columns about one grain size wide across the crest
    (:func:`jaxballast.metrics.surface_height`; an empty column counts as the subgrade), `n`
    the porosity in :func:`prism_core` up to ``h - d`` (``d`` the mean grain size; the loose
    surface left out, as in a box's bed region); NaN for a core lower than a grain."""
    d = float(metrics.mean_grain_size(scene))
    c = spec.crest_width / 2
    n_columns = max(1, round(spec.crest_width / d))
    tops = np.asarray(metrics.surface_height(scene, state, np.linspace(-c, c, n_columns + 1)))
    h = float(np.mean(np.where(np.isfinite(tops), tops, 0.0)))
    if h - d <= 0:
        return h, float("nan")
    return h, float(metrics.porosity(scene, state, region=prism_core(spec, top=h - d)))


def _grains(spec: PrismSpec):
    """The prism's grains (body frame), their mean and largest sizes (m)."""
    sample = generate_polygons(200, spec.grading, seed=spec.seed + 1)
    d_mean = float(np.mean([2 * np.linalg.norm(p, axis=1).max() for p in sample]))
    n = spec.n_grains or max(1, round(spec.area / (_AREA_PER_GRAIN * d_mean**2)))
    polys = generate_polygons(n, spec.grading, seed=spec.seed)
    d_max = max(2 * float(np.linalg.norm(p, axis=1).max()) for p in polys)
    return polys, d_mean, d_max


def _subgrade(spec: PrismSpec, d_max: float) -> list[np.ndarray]:
    """The subgrade slab and its two kerbs (CCW polygons, m)."""
    margin = spec.base_width / 2 if spec.subgrade_margin is None else spec.subgrade_margin
    half = spec.base_width / 2 + margin
    thick = max(0.5 * d_max, 0.05 * spec.base_width)
    subgrade = np.array([[-half, -thick], [half, -thick], [half, 0.0], [-half, 0.0]])
    kerbs = [  # one grain size high at each end, so that no grain rolls off the subgrade
        np.array(
            [[-half - thick, -thick], [-half, -thick], [-half, d_max], [-half - thick, d_max]]
        ),
        np.array([[half, -thick], [half + thick, -thick], [half + thick, d_max], [half, d_max]]),
    ]
    return [subgrade, *kerbs]


def _slice(spec: PrismSpec, y0: float, y1: float) -> np.ndarray:
    """The prism between heights ``y0 < y1`` (clamped to it; above the crest, the crest's
    column), a convex CCW polygon."""
    h = spec.height
    half = lambda y: spec.crest_width / 2 + spec.slope * max(h - min(y, h), 0.0)  # noqa: E731
    a, b = half(y0), half(y1)
    return np.array([[-a, y0], [a, y0], [b, y1], [-b, y1]])


def prism_scene(
    spec: PrismSpec = PrismSpec(),
    params: Params | None = None,
    config: PhysicsConfig | None = None,
    capacity: Capacity | None = None,
):
    """Build the prism scene: grains at rest in rows inside the prism (and above its crest
    where they do not fit), over a subgrade slab with a kerb at each end (boundaries 0, 1,
    2: fixed unless a motion moves them). Drop them with :func:`~jaxballast.scenes.fill`.
    The scene has no container: the bed metrics whose default region is the container's
    (porosity, bed height) raise unless given a region, e.g. :func:`prism_core`, since a
    box's bed region would count the empty space beside the shoulders.

    Returns ``(scene, state, region)`` with ``region`` the prism polygon (:func:`prism_polygon`)."""
    polys, d_mean, d_max = _grains(spec)
    region = prism_polygon(spec)
    placed = place_in_region(polys, region, spec.gap, spec.seed)
    capacity = capacity or default_capacity(len(polys), skin=0.1 * d_mean)
    scene, q0 = make_scene(
        placed, _subgrade(spec, d_max), density=spec.density, params=params, config=config,
        capacity=capacity,
    )  # fmt: skip
    return scene, initial_state(scene, q0), region


@dataclasses.dataclass(frozen=True)
class Lift:
    """One lift of :func:`fill_in_lifts`: the state it started from (the grains below at
    rest, the new ones placed above them) and its run."""

    initial: object
    run: Run


def fill_in_lifts(
    spec: PrismSpec,
    lift: float | None = None,
    params: Params | None = None,
    config: PhysicsConfig | None = None,
    t_max: float = 3.0,
    settle_speed: float = 0.01,
    accuracy: float | str = DEFAULT_ACCURACY,
    n_saves: int = 0,
    progress: bool = False,
    done: Sequence[Lift] = (),
    on_lift: Callable[[int, Lift], None] | None = None,
    on_chunk=None,
    resume=None,
) -> list[Lift]:
    """Build the prism in lifts, as track builders place ballast: the grains of the slice
    ``[k lift, (k + 1) lift]`` of the prism (their share of its area) are placed in rows in
    that slice, above the grains already settled, and dropped until they settle (or
    `t_max` s of model time each, continuing from the last lift's end) before the next
    lift. Each lift is a scene of its own (its program compiles
    once; the friction history of the grains below starts afresh, their velocities at zero,
    as after a pause). ``lift`` is the thickness (m, > 0; default ``spec.lift``).

    **Long runs.** `done` are the lifts of an earlier call that finished (e.g. read back from
    checkpoints, in order): they are not run again, and the next lift starts from the last
    of them, so the lifts after them are the ones an uninterrupted call builds, bit for
    bit. ``on_lift(j, lift)`` is called as each lift ``j`` (from 1, counting the lifts that
    hold grains) finishes; `on_chunk` (every lift's chunks) and `resume` (a checkpoint of
    the first lift that runs, :class:`jaxballast.Checkpoint`) are
    :func:`jaxballast.simulate`'s.

    Returns the :class:`Lift` s in order (each lift's start state and run; `done` first);
    the last run's scene and final state are the finished prism's."""
    lift = spec.lift if lift is None else lift
    if not (_real(lift) and lift > 0):
        raise ValueError(f"fill_in_lifts: lift must be a thickness > 0 (m); got {lift!r}")
    polys, d_mean, d_max = _grains(spec)
    n_lifts = max(1, math.ceil(spec.height / lift - 1e-9))
    tops = [min(spec.height, (k + 1) * lift) for k in range(n_lifts)]
    areas = np.array([polygon_area(_slice(spec, k * lift, top)) for k, top in enumerate(tops)])
    counts = np.diff(np.round(np.cumsum(areas) / areas.sum() * len(polys)).astype(int),
                     prepend=0)  # fmt: skip
    runs, settled, start, t = [], [], 0, 0.0
    done = list(done)
    for k, count in enumerate(counts):
        new = polys[start : start + count]
        start += count
        if not new:
            continue
        if len(runs) < len(done):  # finished before: go on from where it ended
            runs.append(done[len(runs)])
            t, settled = _settled(runs[-1].run)
            continue
        floor = max([float(p[:, 1].max()) for p in settled], default=0.0)
        y0 = max(k * lift, floor)
        region = _slice(spec, y0, max(tops[k], y0 + d_max))
        placed = settled + place_in_region(new, region, spec.gap, spec.seed + k)
        capacity = default_capacity(len(placed), skin=0.1 * d_mean)
        scene, q0 = make_scene(
            placed, _subgrade(spec, d_max), density=spec.density, params=params,
            config=config, capacity=capacity, allow_overlap=True,
        )  # fmt: skip
        start_state = initial_state(scene, q0, t=t)
        run = fill(scene, start_state, t_max=t_max, settle_speed=settle_speed,
                   accuracy=accuracy, n_saves=n_saves, series=n_saves > 0,
                   progress=progress, on_chunk=on_chunk, resume=resume)  # fmt: skip
        resume = None  # only the first lift that runs continues a checkpoint
        runs.append(Lift(start_state, run))
        if on_lift is not None:
            on_lift(len(runs), runs[-1])
        t, settled = _settled(run)
    if len(runs) < len(done):
        raise ValueError(
            f"fill_in_lifts: {len(done)} finished lifts given, but this prism has {len(runs)}"
        )
    return runs


def _settled(run) -> tuple[float, list[np.ndarray]]:
    """The time a lift's run ended (the next lift goes on from there) and its grains' world
    vertices."""
    verts = np.asarray(world_vertices(run.scene.shapes, _poses(run)))
    vmask = np.asarray(run.scene.shapes.vmask)
    return float(run.final.t), [verts[i][vmask[i]] for i in range(run.scene.n_grains)]


def _poses(run):
    q = np.asarray(run.final.q)
    return np.concatenate([q, np.asarray(run.scene.motion.pose0)])
