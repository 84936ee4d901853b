"""The standard peer-benchmark scene: N random convex polygons falling into an open box.

Every engine of the benchmark builds exactly these grains from :func:`make_scene`.

- Grains: ``k ~ U{5..8}`` points on a jittered circle (angular jitter of +-30 % of the even
  spacing, radii ``U(0.8, 1.0) d/2``), their convex hull re-centred on its area centroid;
  ``d ~ U(25, 60) mm``. Density 2600 kg/m^3 per metre of thickness (areal 2600 kg/m^2).
- Box: floor ``y = 0``, walls ``x = 0`` and ``x = W = sqrt(N) 0.05 1.2`` m, open top.
- Start: a loose grid of pitch 65 mm (jitter +-2.5 mm), row by row from ``y = 32.5`` mm
  up, random orientation, at rest.
- Physics: gravity 9.81 m/s^2, friction 0.6, restitution 0.1, 2 s of model time; the
  compliant engines use the contact frequency ``2 pi 1000`` rad/s.

The porosity every engine reports is the same: ``1 - sum(A) / (W h)`` with ``h`` the 95th
percentile of the grains' top heights (grains inside the box only). Units: SI.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

DENSITY = 2600.0  # kg/m^2 (per metre of thickness)
FRICTION = 0.6
RESTITUTION = 0.1
GRAVITY = 9.81  # m/s^2
DURATION = 2.0  # s
D_MIN, D_MAX = 0.025, 0.060  # m
PITCH, JITTER = 0.065, 0.0025  # m
OMEGA_C = 2.0 * math.pi * 1000.0  # rad/s: the contact frequency of the compliant engines


@dataclasses.dataclass
class Scene:
    """The grains (local vertices about their centroids, CCW), their start and the box."""

    n: int
    width: float  # m, inner width of the box
    wall_height: float  # m
    pos: np.ndarray  # (N, 2) m, centroids at the start
    angle: np.ndarray  # (N,) rad
    verts: list[np.ndarray]  # (k_i, 2) m, about the centroid
    area: np.ndarray  # (N,) m^2

    def world(self, i: int, pos=None, angle=None) -> np.ndarray:
        """Grain ``i``'s vertices in the world at ``pos``, ``angle`` (default the start)."""
        p = self.pos[i] if pos is None else pos
        a = self.angle[i] if angle is None else angle
        c, s = math.cos(a), math.sin(a)
        return self.verts[i] @ np.array([[c, -s], [s, c]]).T + p


def _hull(points: np.ndarray) -> np.ndarray:
    """Convex hull, counter-clockwise, by the monotone chain (no repeated point)."""
    pts = sorted(map(tuple, points))

    def turn(o, a, b):
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    lower: list = []
    upper: list = []
    for p in pts:
        while len(lower) >= 2 and turn(lower[-2], lower[-1], p) <= 0:
            lower.pop()
        lower.append(p)
    for p in reversed(pts):
        while len(upper) >= 2 and turn(upper[-2], upper[-1], p) <= 0:
            upper.pop()
        upper.append(p)
    return np.array(lower[:-1] + upper[:-1])


def _area_centroid(v: np.ndarray) -> tuple[float, np.ndarray]:
    x, y = v[:, 0], v[:, 1]
    x1, y1 = np.roll(x, -1), np.roll(y, -1)
    c = x * y1 - x1 * y
    a = 0.5 * c.sum()
    return a, np.array([((x + x1) * c).sum(), ((y + y1) * c).sum()]) / (6.0 * a)


def _polygon(rng: np.random.Generator, d: float) -> np.ndarray:
    k = int(rng.integers(5, 9))
    angles = 2 * math.pi * np.arange(k) / k
    angles = angles + rng.uniform(-0.3, 0.3, k) * (2 * math.pi / k) + rng.uniform(0, 2 * math.pi)
    r = 0.5 * d * rng.uniform(0.80, 1.00, k)
    return _hull(np.stack([r * np.cos(angles), r * np.sin(angles)], axis=1))


def make_scene(n: int, seed: int = 12345) -> Scene:
    """The standard scene of ``n`` grains (the same grains for a given seed)."""
    rng = np.random.default_rng(seed)
    width = math.sqrt(n) * 0.05 * 1.2
    diam = rng.uniform(D_MIN, D_MAX, n)
    verts, areas = [], []
    for i in range(n):
        v = _polygon(rng, diam[i])
        a, c = _area_centroid(v)
        verts.append(v - c)
        areas.append(a)
    cols = int(math.floor(width / PITCH))
    x0 = 0.5 * (width - (cols - 1) * PITCH)
    idx = np.arange(n)
    pos = np.stack([x0 + (idx % cols) * PITCH, 0.5 * PITCH + (idx // cols) * PITCH], axis=1)
    pos = pos + rng.uniform(-JITTER, JITTER, (n, 2))
    angle = rng.uniform(0, 2 * math.pi, n)
    return Scene(n, width, float(pos[:, 1].max() + 0.5), pos, angle, verts, np.array(areas))


def porosity(scene: Scene, pos: np.ndarray, angle: np.ndarray) -> tuple[float, float]:
    """``(porosity, h)`` of a final state: ``1 - sum(A) / (W h)``, ``h`` the 95th percentile
    of the top heights of the grains inside the box (m)."""
    tops = np.array([scene.world(i, pos[i], angle[i])[:, 1].max() for i in range(scene.n)])
    inside = (pos[:, 0] > 0) & (pos[:, 0] < scene.width) & (pos[:, 1] > 0)
    h = float(np.percentile(tops[inside], 95.0))
    return 1.0 - float(scene.area[inside].sum()) / (scene.width * h), h
