"""The ballast prism in cross-section: a trapezoid (crest width, height, shoulder slopes) on
a flat subgrade, filled with grains placed in rows inside it and dropped under gravity.

Units: m. The subgrade's top is ``y = 0`` and the prism is centred on ``x = 0``.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from .. import metrics
from .._config import Capacity, Params, PhysicsConfig
from .._grading import Grading, generate_polygons
from .._scene import default_capacity, make_scene
from .._simulate import initial_state
from ._fill import place_in_region

__all__ = ["PrismSpec", "prism_polygon", "prism_core", "prism_measure", "prism_scene"]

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
    fraction of the largest grain size.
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

    def __post_init__(self):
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
    sample = generate_polygons(200, spec.grading, seed=spec.seed + 1)
    d_mean = float(np.mean([2 * np.linalg.norm(p, axis=1).max() for p in sample]))
    n = spec.n_grains or max(1, round(spec.area / (_AREA_PER_GRAIN * d_mean**2)))
    polys = generate_polygons(n, spec.grading, seed=spec.seed)
    d_max = max(2 * float(np.linalg.norm(p, axis=1).max()) for p in polys)
    region = prism_polygon(spec)
    placed = place_in_region(polys, region, spec.gap, spec.seed)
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
    capacity = capacity or default_capacity(n, skin=0.1 * d_mean)
    scene, q0 = make_scene(
        placed, [subgrade, *kerbs], density=spec.density, params=params, config=config,
        capacity=capacity,
    )  # fmt: skip
    return scene, initial_state(scene, q0), region
