"""The standard scene (``scene.py``) in two rigid-body game engines, for the side-by-side
benchmark: Box2D 2.3 (pybox2d, ``pip install box2d``) and pymunk 7 (Chipmunk2D, ``pip install
pymunk``). Neither is a project dependency: run this file with a Python that has them.

    python experiments/bench_peers/peers.py {box2d,pymunk} N DT [T]   # prints one JSON line

Both are impulse-based solvers at a fixed step ``DT`` (s), sleeping off (every engine does
the whole work every step), with the scene's friction 0.6 and restitution 0.1 per contact:

- **Box2D** has fixed length tolerances (linear slop 5 mm, polygon skin 10 mm in its units)
  of the grains' size, so the scene runs in a world scaled by 10 (lengths and gravity x10,
  times unchanged; the tolerances become 0.5 and 1 mm) and each polygon's core is shrunk by
  the skin so that core plus skin is the grain. It mixes friction as ``sqrt(f1 f2)`` and
  restitution as ``max``: every fixture gets 0.6 and 0.1. 8 velocity, 3 position iterations.
- **pymunk** multiplies the two shapes' friction and elasticity: each shape gets
  ``sqrt(0.6)`` and ``sqrt(0.1)``. Its collision slop is set to 0.1 mm (the default, 0.1,
  is meant for pixels); 10 iterations; walls are segments of radius 20 mm whose inner faces
  are the box's.

``T`` (s, default 2) is the model time. Timed: the steps alone (building the world apart).
Output: engine, version, N, dt, steps, wall_s, body_steps_per_s, porosity and pile height
(``scene.porosity``), grains escaped.
"""

from __future__ import annotations

import fractions
import json
import math
import sys
import time

import numpy as np
import scene as sc


def _shrunk(v: np.ndarray, d: float) -> np.ndarray:
    """A convex CCW polygon moved inward by ``d`` (m) along every edge normal."""
    e = np.roll(v, -1, axis=0) - v
    n = np.stack([e[:, 1], -e[:, 0]], 1) / np.linalg.norm(e, axis=1)[:, None]  # outward
    p = v - d * n  # a point of each moved edge line
    out = []
    for i in range(len(v)):  # vertex i: moved edges i-1 and i meet there
        j = i - 1
        a = np.array([e[j], -e[i]]).T
        s = np.linalg.solve(a, p[i] - p[j])
        out.append(p[j] + s[0] * e[j])
    return np.array(out)


def box2d(s: sc.Scene, dt: float, steps: int, scale: float = 10.0) -> dict:
    import Box2D

    world = Box2D.b2World(gravity=(0.0, -sc.GRAVITY * scale), doSleep=False)
    ground = world.CreateStaticBody(position=(0, 0))
    w, h, t = s.width * scale, s.wall_height * scale, 0.1 * scale
    for hx, hy, cx, cy in [(0.5 * w + t, 0.5 * t, 0.5 * w, -0.5 * t),
                           (0.5 * t, 0.5 * h + t, -0.5 * t, 0.5 * h),
                           (0.5 * t, 0.5 * h + t, w + 0.5 * t, 0.5 * h)]:  # fmt: skip
        ground.CreatePolygonFixture(
            box=(hx, hy, (cx, cy), 0.0), friction=sc.FRICTION, restitution=sc.RESTITUTION
        )
    skin = Box2D.b2_polygonRadius / scale
    bodies = []
    for i in range(s.n):
        b = world.CreateDynamicBody(
            position=tuple(float(x) for x in s.pos[i] * scale), angle=float(s.angle[i]),
            allowSleep=False,
        )  # fmt: skip
        b.CreatePolygonFixture(
            vertices=[tuple(float(x) for x in p * scale) for p in _shrunk(s.verts[i], skin)],
            density=sc.DENSITY / scale**2, friction=sc.FRICTION, restitution=sc.RESTITUTION,
        )  # fmt: skip
        bodies.append(b)
    t0 = time.perf_counter()
    for _ in range(steps):
        world.Step(dt, 8, 3)
    wall = time.perf_counter() - t0
    pos = np.array([(b.position.x, b.position.y) for b in bodies]) / scale
    return dict(engine="Box2D", version=f"pybox2d {Box2D.__version__}", wall_s=wall, pos=pos,
                angle=np.array([b.angle for b in bodies]))  # fmt: skip


def pymunk(s: sc.Scene, dt: float, steps: int) -> dict:
    import pymunk as pm

    space = pm.Space()
    space.gravity = (0.0, -sc.GRAVITY)
    space.collision_slop = 1e-4
    fr, el = math.sqrt(sc.FRICTION), math.sqrt(sc.RESTITUTION)
    r, h, w = 0.02, s.wall_height, s.width
    walls = [pm.Segment(space.static_body, (-r - 0.1, -r), (w + r + 0.1, -r), r),
             pm.Segment(space.static_body, (-r, -r), (-r, h), r),
             pm.Segment(space.static_body, (w + r, -r), (w + r, h), r)]  # fmt: skip
    for seg in walls:
        seg.friction, seg.elasticity = fr, el
    space.add(*walls)
    bodies = []
    for i in range(s.n):
        b = pm.Body()
        b.position = tuple(float(x) for x in s.pos[i])
        b.angle = float(s.angle[i])
        poly = pm.Poly(b, [tuple(float(x) for x in p) for p in s.verts[i]])
        poly.density, poly.friction, poly.elasticity = sc.DENSITY, fr, el
        space.add(b, poly)
        bodies.append(b)
    t0 = time.perf_counter()
    for _ in range(steps):
        space.step(dt)
    wall = time.perf_counter() - t0
    return dict(engine="pymunk", version=f"pymunk {pm.version}", wall_s=wall,
                pos=np.array([tuple(b.position) for b in bodies]),
                angle=np.array([b.angle for b in bodies]))  # fmt: skip


def main(argv=None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) not in (3, 4) or argv[0] not in ("box2d", "pymunk"):
        raise SystemExit("usage: peers.py {box2d,pymunk} N DT [T]")
    engine, n = argv[0], int(argv[1])
    dt = float(fractions.Fraction(argv[2]))  # e.g. 1/1000
    s = sc.make_scene(n)
    duration = float(argv[3]) if len(argv) == 4 else sc.DURATION  # s of model time
    steps = int(round(duration / dt))
    out = box2d(s, dt, steps) if engine == "box2d" else pymunk(s, dt, steps)
    pos, angle = out.pop("pos"), out.pop("angle")
    phi, h = sc.porosity(s, pos, angle)
    inside = (pos[:, 0] > 0) & (pos[:, 0] < s.width) & (pos[:, 1] > 0)
    out.update(N=n, dt=dt, steps=steps, body_steps_per_s=n * steps / out["wall_s"],
               porosity=phi, pile_h=h, escaped=int((~inside).sum()))  # fmt: skip
    print(json.dumps(out))


if __name__ == "__main__":
    main()
