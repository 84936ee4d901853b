"""Grain generation from size and shape statistics (host side, pure numpy, seeded).

A grain is a plane polygon. Its *sieve size* is its width: the smaller of its two extents
measured along its principal axes of area inertia (:func:`principal_extents`); its length is
the larger one, and the elongation is length / width. A grain passes a square sieve hole of
side ``d`` when its width is at most ``d``.

Recipe of one grain (:func:`generate_polygons`):

1. a star-shaped polygon from sorted, jittered angles and radii ``1 + irregularity u``,
   ``u ~ U(-1/2, 1/2)``, replaced by its convex hull;
2. for a non-convex grain, one or two non-adjacent vertices pushed towards the centre past
   the chord of their neighbours (each becomes a reflex vertex);
3. a stretch along the principal axes to width 1 and length ``elongation`` (a stretch along
   the principal axes keeps them principal, and keeps convexity and simplicity);
4. sharp corners chamfered (:func:`jaxballast._geometry.chamfer`), which shortens elongated
   grains a little (the sample mean elongation is about 0.2 % low at the defaults, 1.4 %
   with 30 % non-convex grains, 7 % at elongation 2, irregularity 1, all non-convex);
5. scaled to the drawn sieve size (m), moved to its centroid, turned by a random angle.

Sizes are drawn by inverse-CDF sampling of the grading curve, piecewise linear in
``log(size)`` between sieves. The curve is read as the **number** fraction of grains passing
each sieve (a laboratory curve by mass weights large grains more; convert it first).
"""

from __future__ import annotations

import dataclasses
import math
from numbers import Integral, Real

import numpy as np

from ._geometry import chamfer_ccw, convex_hull, interior_angles, validate_polygon

__all__ = ["Grading", "generate_polygons", "sieve_size", "principal_extents"]

_ANGLE_JITTER = 0.22  # angular jitter as a share of the mean gap 2 pi / n (keeps gaps < pi)
_PUSH_RANGE = (0.55, 0.85)  # a pushed vertex ends this share of the way out to its chord
_EXACT_TRIES = 12  # tries to hit the drawn vertex count before any count in range is taken
_MAX_TRIES = 200


@dataclasses.dataclass(frozen=True)
class Grading:
    """Size and shape statistics of a ballast fraction (static, hashable).

    **Fields:**

    - `sieves`: square-hole sieve sizes (mm), strictly increasing, > 0, at least two.
    - `passing`: number fraction of grains passing each sieve, in [0, 1], non-decreasing,
      first 0 (the finest sieve bounds the sizes from below), last 1.
      The default is a 25-60 mm railway ballast fraction.
    - `vertices`: ``(min, max)`` vertex count of a finished (chamfered) grain, ``3 <= min
      <= max``.
    - `elongation`: mean length / width (-), >= 1.
    - `elongation_spread`: standard deviation of length / width (-), >= 0; ``elongation - 1``
      is log-normal with this mean and spread (with ``elongation = 1`` every grain has 1).
    - `irregularity`: radial jitter of the raw star polygon (-), in [0, 1].
    - `nonconvex_fraction`: share of grains made non-convex (-), in [0, 1].
    - `chamfer_angle_deg`: corners sharper than this are cut (degrees), in [0, 180);
      0 turns chamfering off.
    - `chamfer_fraction`: each cut as a fraction of the shorter adjacent edge, in (0, 0.45].
    """

    sieves: tuple[float, ...] = (25.0, 31.5, 40.0, 50.0, 60.0)
    passing: tuple[float, ...] = (0.0, 0.15, 0.45, 0.80, 1.0)
    vertices: tuple[int, int] = (5, 9)
    elongation: float = 1.4
    elongation_spread: float = 0.2
    irregularity: float = 0.25
    nonconvex_fraction: float = 0.0
    chamfer_angle_deg: float = 70.0
    chamfer_fraction: float = 0.15

    def __post_init__(self):
        object.__setattr__(self, "sieves", _float_tuple("sieves", self.sieves))
        object.__setattr__(self, "passing", _float_tuple("passing", self.passing))
        object.__setattr__(self, "vertices", _vertex_range(self.vertices))
        _check_curve(self.sieves, self.passing)
        _check("elongation", self.elongation, "[1, inf)")
        _check("elongation_spread", self.elongation_spread, "[0, inf)")
        _check("irregularity", self.irregularity, "[0, 1]")
        _check("nonconvex_fraction", self.nonconvex_fraction, "[0, 1]")
        _check("chamfer_angle_deg", self.chamfer_angle_deg, "[0, 180)", "degrees")
        _check("chamfer_fraction", self.chamfer_fraction, "(0, 0.45]")
        _check_feasible(self)

    def cdf(self, size_mm) -> np.ndarray:
        """Number fraction of grains of sieve size at most ``size_mm`` (mm): the grading curve,
        piecewise linear in ``log(size)``; 0 below the finest sieve, 1 above the coarsest."""
        return np.interp(np.log(np.asarray(size_mm, float)), np.log(self.sieves), self.passing)

    def quantile(self, u) -> np.ndarray:
        """Inverse of :meth:`cdf`: the sieve size (mm) below which a share ``u`` in [0, 1] of
        the grains lies. Flat parts of the curve (no grains) are skipped."""
        p, logs = np.asarray(self.passing), np.log(self.sieves)
        u = np.clip(np.asarray(u, float), 0.0, 1.0)
        i = np.clip(np.searchsorted(p, u, side="right") - 1, 0, len(p) - 2)
        rise = p[i + 1] - p[i]
        w = np.where(rise > 0, (u - p[i]) / np.where(rise > 0, rise, 1.0), 1.0)
        return np.exp(logs[i] + np.clip(w, 0.0, 1.0) * (logs[i + 1] - logs[i]))


def _float_tuple(name, value) -> tuple[float, ...]:
    try:
        out = tuple(float(x) for x in value)
    except (TypeError, ValueError):
        raise ValueError(f"Grading.{name} must be a sequence of numbers; got {value!r}") from None
    if not all(math.isfinite(x) for x in out):
        raise ValueError(f"Grading.{name} must hold finite numbers; got {value!r}")
    return out


def _vertex_range(value) -> tuple[int, int]:
    ok = (
        isinstance(value, (tuple, list))
        and len(value) == 2
        and all(isinstance(x, Integral) and not isinstance(x, bool) for x in value)
    )
    if not ok or not (3 <= value[0] <= value[1]):
        raise ValueError(
            f"Grading.vertices must be two integers (min, max) with 3 <= min <= max; got {value!r}"
        )
    return int(value[0]), int(value[1])


def _check(name, value, interval: str, unit: str = "-"):
    """Raise unless ``value`` is a real number in ``interval``, written like ``"(0, 0.45]"``."""
    low, high = (float(x) for x in interval[1:-1].split(","))
    ok = isinstance(value, Real) and not isinstance(value, bool) and not math.isnan(value)
    ok = ok and (value > low if interval[0] == "(" else value >= low)
    ok = ok and (value < high if interval[-1] == ")" else value <= high)
    if not ok:
        raise ValueError(f"Grading.{name} must be in {interval} ({unit}); got {value!r}")


def _check_curve(sieves, passing):
    if len(sieves) < 2 or any(s <= 0 for s in sieves) or np.any(np.diff(sieves) <= 0):
        raise ValueError(
            f"Grading.sieves must be at least two sizes > 0 (mm), strictly increasing; "
            f"got {sieves!r}"
        )
    if len(passing) != len(sieves):
        raise ValueError(
            f"Grading.passing must have one value per sieve ({len(sieves)}); got {len(passing)}"
        )
    p = np.asarray(passing)
    if np.any(p < 0) or np.any(p > 1) or np.any(np.diff(p) < 0) or p[0] != 0 or p[-1] != 1:
        raise ValueError(
            "Grading.passing must be fractions in [0, 1], non-decreasing, starting at 0 at the "
            f"finest sieve and ending at 1 at the coarsest; got {passing!r}"
        )


def _check_feasible(g: Grading):
    """The largest vertex count must allow every corner to reach the chamfer angle: a convex
    n-gon's mean angle is ``180 (n - 2) / n``, a non-convex one's convex corners have a mean
    below ``180 (n - 3) / (n - 1)``."""
    theta = g.chamfer_angle_deg
    if theta == 0:
        return
    need = math.ceil(360.0 / (180.0 - theta) - 1e-9)
    if g.nonconvex_fraction > 0:
        need = max(need, 4, math.floor((540.0 - theta) / (180.0 - theta)) + 1)
    if g.vertices[1] < need:
        raise ValueError(
            f"Grading.vertices: max must be >= {need} for chamfer_angle_deg={theta:g}"
            f"{' with non-convex grains' if g.nonconvex_fraction > 0 else ''} (fewer vertices "
            f"always leave a corner below it); got {g.vertices!r}"
        )


# --- size and shape measures ------------------------------------------------------------


def _area_moments(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centroid ``(2,)`` and second moments of area about it ``(2, 2)`` (``[[Ixx, Ixy],
    [Ixy, Iyy]]``, m^4) of a CCW polygon ``(n, 2)``."""
    p = v - v.mean(axis=0)
    q = np.roll(p, -1, axis=0)
    c = p[:, 0] * q[:, 1] - p[:, 1] * q[:, 0]
    area = 0.5 * c.sum()
    centre = (p + q).T @ c / (6.0 * area)
    x0, y0, x1, y1 = p[:, 0], p[:, 1], q[:, 0], q[:, 1]
    ixx = np.sum(c * (x0 * x0 + x0 * x1 + x1 * x1)) / 12.0
    iyy = np.sum(c * (y0 * y0 + y0 * y1 + y1 * y1)) / 12.0
    ixy = np.sum(c * (x0 * y1 + 2 * x0 * y0 + 2 * x1 * y1 + x1 * y0)) / 24.0
    m = np.array([[ixx, ixy], [ixy, iyy]]) - area * np.outer(centre, centre)
    return centre + v.mean(axis=0), m


def _principal_frame(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centroid and a proper rotation ``(2, 2)`` whose columns are the principal axes."""
    centre, m = _area_moments(v)
    _, axes = np.linalg.eigh(m)
    if np.linalg.det(axes) < 0:
        axes[:, 1] = -axes[:, 1]
    return centre, axes


def _extents(v: np.ndarray) -> np.ndarray:
    """Extents ``(2,)`` of a CCW polygon along its two principal axes (same unit as ``v``)."""
    centre, axes = _principal_frame(v)
    return np.ptp((v - centre) @ axes, axis=0)


def principal_extents(vertices) -> tuple[float, float]:
    """``(length, width)`` of a simple polygon ``(n, 2)`` (m): its extents along its two
    principal axes of area inertia, larger first. ``length / width`` is the elongation."""
    e = _extents(validate_polygon(vertices, name="principal_extents: vertices"))
    return float(e.max()), float(e.min())


def sieve_size(vertices) -> float:
    """Sieve size (m) of a simple polygon ``(n, 2)`` (m): its width, the smaller of its
    extents along its principal axes (:func:`principal_extents`). The grain passes a square
    sieve hole of this side."""
    return principal_extents(vertices)[1]


# --- raw shapes -------------------------------------------------------------------------


def _star(rng, n: int, irregularity: float) -> np.ndarray:
    """Convex hull of ``n`` points at sorted, jittered angles and radii about 1."""
    jitter = rng.uniform(-_ANGLE_JITTER, _ANGLE_JITTER, n)
    theta = 2 * np.pi * (np.arange(n) + jitter) / n + rng.uniform(0, 2 * np.pi)
    r = 1.0 + irregularity * rng.uniform(-0.5, 0.5, n)
    return convex_hull(np.stack([r * np.cos(theta), r * np.sin(theta)], axis=1))


def _push_share(v: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """Per vertex k of a convex CCW polygon, the share ``t`` of the ray ``centre -> p_k`` at
    which it crosses the chord ``p_{k-1} p_{k+1}`` (``nan`` where it does not)."""
    a, b = np.roll(v, 1, axis=0) - centre, np.roll(v, -1, axis=0) - centre
    p = v - centre
    chord = b - a
    den = p[:, 0] * chord[:, 1] - p[:, 1] * chord[:, 0]
    num = a[:, 0] * chord[:, 1] - a[:, 1] * chord[:, 0]
    spans = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0] > 0
    t = num / np.where(den != 0, den, np.nan)
    return np.where(spans & (t > 0) & (t < 0.95), t, np.nan)


def _make_nonconvex(rng, v: np.ndarray) -> np.ndarray | None:
    """Push one or two non-adjacent vertices of a convex CCW polygon inward past the chord of
    their neighbours, so each becomes reflex; None if no vertex can be pushed."""
    centre = v.mean(axis=0)
    t = _push_share(v, centre)
    ok = np.flatnonzero(np.isfinite(t))
    if len(ok) == 0:
        return None
    n = len(v)
    picks = [int(rng.choice(ok))]
    far = [k for k in ok if min((k - picks[0]) % n, (picks[0] - k) % n) > 1]
    if far and rng.random() < 0.5:
        picks.append(int(rng.choice(far)))
    out = v.copy()
    for k in picks:
        out[k] = centre + t[k] * rng.uniform(*_PUSH_RANGE) * (v[k] - centre)
    return out


def _stretch(v: np.ndarray, elongation: float) -> np.ndarray:
    """The polygon in its principal frame, scaled to extents ``(elongation, 1)``."""
    centre, axes = _principal_frame(v)
    local = (v - centre) @ axes
    return local * (np.array([elongation, 1.0]) / np.ptp(local, axis=0))


# --- one grain, many grains -------------------------------------------------------------


def _attempt(rng, n_raw: int, elongation: float, nonconvex: bool, g: Grading):
    """One try at a unit-width grain: ``(vertices, ok)``; ``ok`` is False if a corner is still
    sharper than the chamfer angle or a wanted reflex vertex could not be made."""
    v = _star(rng, n_raw, g.irregularity)
    if nonconvex:
        v = _make_nonconvex(rng, v) if len(v) >= 4 else None
        if v is None:
            return None, False
    v = _stretch(v, elongation)
    theta = np.deg2rad(g.chamfer_angle_deg)
    if theta > 0:
        v = chamfer_ccw(v, theta, None, g.chamfer_fraction)
    return v, bool(interior_angles(v).min() >= theta - 1e-9)


def _grain_shape(rng, n_target: int, elongation: float, nonconvex: bool, g: Grading):
    """A unit-width grain with ``n_target`` vertices if that is reached within a few tries,
    else any count in ``g.vertices``. Chamfering adds vertices, so the raw count is lowered
    by the excess after each try."""
    lo, hi = g.vertices
    n_raw = n_target
    for attempt in range(_MAX_TRIES):
        v, ok = _attempt(rng, n_raw, elongation, nonconvex, g)
        k = n_raw if v is None else len(v)
        if ok and (k == n_target or (attempt >= _EXACT_TRIES and lo <= k <= hi)):
            return v
        n_raw = max(4 if nonconvex else 3, n_raw + n_target - k)
    raise RuntimeError(
        f"generate_polygons: no grain with {lo}-{hi} vertices, elongation {elongation:.3g} and "
        f"no corner below {g.chamfer_angle_deg:g} degrees in {_MAX_TRIES} tries; widen "
        "Grading.vertices or lower chamfer_angle_deg"
    )


def _place(rng, v: np.ndarray, size_m: float) -> np.ndarray:
    """Scale to sieve size ``size_m`` (m), move to the centroid, turn by a random angle."""
    v = v * (size_m / _extents(v).min())
    centre, _ = _area_moments(v)
    phi = rng.uniform(0.0, 2 * np.pi)
    rot = np.array([[np.cos(phi), -np.sin(phi)], [np.sin(phi), np.cos(phi)]])
    return (v - centre) @ rot.T


def _draw_elongations(rng, n: int, g: Grading) -> np.ndarray:
    """``1 + X`` with ``X`` log-normal of mean ``elongation - 1`` and sd ``elongation_spread``."""
    mean = g.elongation - 1.0
    if mean == 0.0 or g.elongation_spread == 0.0:
        return np.full(n, g.elongation)
    s2 = math.log1p((g.elongation_spread / mean) ** 2)
    return 1.0 + rng.lognormal(math.log(mean) - 0.5 * s2, math.sqrt(s2), n)


def generate_polygons(n: int, grading: Grading | None = None, seed: int = 0) -> list[np.ndarray]:
    """``n`` random grains matching a grading's size and shape statistics.

    **Arguments:**

    - `n`: number of grains, an integer >= 0.
    - `grading`: a :class:`Grading` (default ``Grading()``, 25-60 mm ballast).
    - `seed`: seed of ``numpy.random.default_rng``; the same seed gives the same grains.

    **Returns:** a list of ``n`` vertex arrays ``(n_i, 2)`` in metres, each counter-clockwise,
    centred on its own centroid, valid (:func:`validate_polygon`), with every corner at least
    ``chamfer_angle_deg``, ``n_i`` in ``grading.vertices`` and :func:`sieve_size` equal to the
    drawn size. Exactly ``round(nonconvex_fraction * n)`` grains have a reflex vertex.
    """
    if not isinstance(n, Integral) or isinstance(n, bool) or n < 0:
        raise ValueError(f"n must be an integer >= 0; got {n!r}")
    g = Grading() if grading is None else grading
    if not isinstance(g, Grading):
        raise ValueError(f"grading must be a Grading; got {type(grading).__name__}")
    rng = np.random.default_rng(seed)
    sizes_m = 1e-3 * g.quantile(rng.random(n))
    elongations = _draw_elongations(rng, n, g)
    counts = rng.integers(g.vertices[0], g.vertices[1] + 1, n)
    nonconvex = np.zeros(n, bool)
    nonconvex[rng.permutation(n)[: int(round(g.nonconvex_fraction * n))]] = True
    out = []
    for i in range(n):
        v = _grain_shape(rng, int(counts[i]), float(elongations[i]), bool(nonconvex[i]), g)
        v = validate_polygon(_place(rng, v, float(sizes_m[i])), name=f"grain {i}")
        out.append(v)
    return out
