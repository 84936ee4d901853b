"""Shared test helpers: seeded random polygons and independent (shapely / plain numpy)
oracles. Units: m."""

from __future__ import annotations

import contextlib

import numpy as np
import shapely
from shapely.geometry.polygon import orient


def to_shapely(vertices) -> shapely.Polygon:
    """A shapely polygon of an ``(n, 2)`` vertex array."""
    return shapely.Polygon(np.asarray(vertices, dtype=float))


def _ccw_coords(poly: shapely.Polygon) -> np.ndarray:
    """Counter-clockwise exterior vertices ``(n, 2)`` of a shapely polygon, not closed."""
    return np.asarray(orient(poly, 1.0).exterior.coords)[:-1]


def random_convex_polygon(rng, n_points: int | None = None, scale: float = 0.05) -> np.ndarray:
    """CCW convex hull (by shapely) of 5-15 points in an ellipse of semi-axes up to ``scale``
    (m), shifted and turned at random. At least 3 vertices."""
    while True:
        k = int(rng.integers(5, 16)) if n_points is None else n_points
        axes = scale * rng.uniform(0.3, 1.0, 2)
        pts = rng.normal(size=(k, 2)) * axes
        hull = shapely.MultiPoint(_turn(pts, rng) + rng.uniform(-1, 1, 2)).convex_hull
        if isinstance(hull, shapely.Polygon) and len(hull.exterior.coords) >= 4:
            return _ccw_coords(hull)


def random_nonconvex_polygon(rng, n: int | None = None, scale: float = 0.05) -> np.ndarray:
    """CCW star-shaped polygon of 6-12 vertices (radii 0.3-1 times ``scale``, m) with at least
    one reflex vertex, valid per shapely, shifted and turned at random."""
    while True:
        k = int(rng.integers(6, 13)) if n is None else n
        theta = 2 * np.pi * (np.arange(k) + rng.uniform(-0.3, 0.3, k)) / k
        r = scale * rng.uniform(0.3, 1.0, k)
        v = _turn(np.stack([r * np.cos(theta), r * np.sin(theta)], 1), rng) + rng.uniform(-1, 1, 2)
        if to_shapely(v).is_valid and has_reflex(v):
            return v


def _turn(points, rng):
    phi = rng.uniform(0, 2 * np.pi)
    rot = np.array([[np.cos(phi), -np.sin(phi)], [np.sin(phi), np.cos(phi)]])
    return points @ rot.T


def turn_cross(vertices) -> np.ndarray:
    """``(p_k - p_{k-1}) x (p_{k+1} - p_k)`` at each vertex: > 0 convex, < 0 reflex (CCW)."""
    v = np.asarray(vertices, float)
    a, b = v - np.roll(v, 1, 0), np.roll(v, -1, 0) - v
    return a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]


def has_reflex(vertices) -> bool:
    """Whether a CCW polygon has a reflex vertex."""
    return bool(np.any(turn_cross(vertices) < 0))


def corner_angles_deg(vertices) -> np.ndarray:
    """Interior angle (degrees) at each vertex of a CCW polygon, from ``arccos`` of the two
    edge directions (an oracle independent of ``interior_angles``)."""
    v = np.asarray(vertices, float)
    back, fwd = np.roll(v, 1, 0) - v, np.roll(v, -1, 0) - v
    cos = np.sum(back * fwd, 1) / (np.linalg.norm(back, axis=1) * np.linalg.norm(fwd, axis=1))
    inner = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    return np.where(turn_cross(v) >= 0, inner, 360.0 - inner)


def triangulated_inertia(vertices, density: float) -> float:
    """Polar moment of inertia about the centroid (kg m^2) by a constrained Delaunay
    triangulation (shapely) and the triangle formula ``J_c = m (a^2 + b^2 + c^2) / 36``."""
    poly = to_shapely(vertices)
    tris = shapely.constrained_delaunay_triangles(poly).geoms
    centre = np.array(poly.centroid.coords[0])
    total = 0.0
    for tri in tris:
        p = np.asarray(tri.exterior.coords)[:3]
        m = density * tri.area
        sides = np.sum((p - np.roll(p, 1, 0)) ** 2)
        total += m * sides / 36.0 + m * np.sum((p.mean(0) - centre) ** 2)
    return total


def rect(cx, cy, w, h, phi=0.0) -> np.ndarray:
    """CCW rectangle ``(4, 2)`` (m) of width ``w`` and height ``h`` centred at ``(cx, cy)``
    and turned by ``phi`` (rad): the shared test grain."""
    c, s = np.cos(phi), np.sin(phi)
    base = np.array([[-w, -h], [w, -h], [w, h], [-w, h]], float) / 2
    return base @ np.array([[c, -s], [s, c]]).T + [cx, cy]


def square(cx, cy, side, phi=0.0) -> np.ndarray:
    """CCW square ``(4, 2)`` (m) of side ``side`` centred at ``(cx, cy)``, turned by ``phi``."""
    return rect(cx, cy, side, side, phi)


def square_on(x, y_bottom, width) -> np.ndarray:
    """CCW square ``(4, 2)`` (m) of side ``width`` centred at ``x`` whose bottom edge lies
    at ``y_bottom``: a block standing on a floor there."""
    return square(x, y_bottom + 0.5 * width, width)


@contextlib.contextmanager
def count_compiles(name: str = ""):
    """Count the programs built inside the block (lowered to MLIR: then compiled, or loaded
    from the persistent compilation cache) of functions whose name contains `name` (a list
    of their names, one per program)."""
    import jax

    seen = []

    def listen(event, duration, **kw):
        fun = str(kw.get("fun_name", ""))
        if event == "/jax/core/compile/jaxpr_to_mlir_module_duration" and name in fun:
            seen.append(fun)

    jax.monitoring.register_event_duration_secs_listener(listen)
    try:
        yield seen
    finally:
        jax.monitoring.unregister_event_duration_listener(listen)


def agrees_on_a_plateau(check, steps, run: int = 2) -> list[bool]:
    """Evaluate ``check(h)`` (a finite-difference step agrees with a gradient) over the sweep
    `steps` until `run` neighbouring steps agree; the flags seen (the caller asserts that the
    last `run` of them hold). Stopping there costs nothing: later steps could only add
    another plateau."""
    flags: list[bool] = []
    for h in steps:
        flags.append(bool(check(h)))
        if len(flags) >= run and all(flags[-run:]):
            break
    return flags


def has_plateau(flags, run: int = 2) -> bool:
    """`run` neighbouring True flags."""
    return len(flags) >= run and all(flags[-run:])


def interrupt_run(monkeypatch, scene_file, folder, stop) -> None:
    """Run `scene_file` with its checkpoints in `folder` and press Ctrl-C (a
    ``KeyboardInterrupt``) just after the chunk checkpoint for which ``stop(path, n)`` holds
    (``n`` the checkpoints written to ``path`` so far); the real writer is put back after."""
    import pytest

    from jaxballast import _io, scenefile

    real = _io.checkpoint_writer

    def interrupting(path, every=None):
        write, calls = real(path, every, wall=1e-9), []  # every chunk's checkpoint written

        def call(ckpt):
            write(ckpt)
            calls.append(1)
            if stop(path, len(calls)):
                raise KeyboardInterrupt

        return call

    monkeypatch.setattr(_io, "checkpoint_writer", interrupting)
    with pytest.raises(KeyboardInterrupt):
        scenefile.run(scene_file, checkpoints=folder)
    monkeypatch.setattr(_io, "checkpoint_writer", real)


def kill_once_written(args, path, timeout: float = 300.0, **popen) -> int:
    """Start ``python -c args...`` in another process, wait until it has written `path`,
    kill it with SIGKILL and return its exit code (asserting that the file appeared)."""
    import os
    import signal
    import subprocess
    import sys
    import time

    proc = subprocess.Popen([sys.executable, "-c", *args], **popen)
    try:
        deadline = time.monotonic() + timeout
        while not path.exists() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        assert path.exists(), f"the run wrote no {path.name}"
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.kill()
        proc.wait()
    return proc.returncode
