"""A settled dense packing of any size, cheaply: fill a small box for real, then tile the
settled bed side by side and on top of itself into a wider box and relax it briefly.

A real fill of thousands of grains takes many thousands of steps of the whole bed; tiling a
settled bed of ``base`` grains costs one such fill plus a short relaxation, during which the
seams (where walls were) close and the upper tiles drop into the valleys of the lower ones.
Used by benchmarks and tests that need a bed with realistic contacts.
"""

from __future__ import annotations

import math

import jax
import numpy as np

from .._config import Params, PhysicsConfig
from .._geometry import world_vertices
from .._scene import Scene, default_capacity, make_scene
from .._simulate import State, initial_state, simulate, stable_step
from ._fill import FillSpec, fill, fill_scene

__all__ = ["grain_polygons", "tile_bed", "settled_packing"]


def grain_polygons(scene: Scene, q) -> list[np.ndarray]:
    """World polygons ``(n_i, 2)`` (m) of the grains of ``scene`` at poses ``q (grains, 3)``."""
    g = scene.n_grains
    grains = jax.tree_util.tree_map(lambda a: a[:g], scene.shapes)
    pts = np.asarray(world_vertices(grains, np.asarray(q, float)), float)
    count = np.asarray(scene.shapes.count)
    return [pts[i, : count[i]] for i in range(g)]


def tile_bed(
    polygons: list[np.ndarray], width: float, n_grains: int, gap: float
) -> tuple[list[np.ndarray], float, float]:
    """Copies of a bed of ``polygons`` filling ``[0, width]`` side by side (``nx`` columns,
    ``gap`` m apart) and stacked (``ny`` layers, each above the top of the one below plus
    ``gap``), lowest grains first, until ``n_grains`` polygons. ``nx ~ 2 ny`` keeps the bed
    about as wide as a real fill would be.

    **Returns:** ``(polygons, box_width, bed_height)`` (m).
    """
    tiles = math.ceil(n_grains / len(polygons))
    ny = max(1, round(math.sqrt(tiles / 2)))
    nx = math.ceil(tiles / ny)
    top = max(float(p[:, 1].max()) for p in polygons)
    by_height = sorted(polygons, key=lambda p: float(p[:, 1].mean()))
    pitch_x, pitch_y = width + gap, top + gap
    out = []
    for layer in range(ny):
        for p in by_height:
            for col in range(nx):
                out.append(p + np.array([col * pitch_x + 0.5 * gap, layer * pitch_y]))
    return out[:n_grains], nx * pitch_x, ny * pitch_y


def settled_packing(
    n_grains: int,
    *,
    base: int = 250,
    seed: int = 0,
    fill_time: float = 1.0,
    relax_time: float = 0.1,
    params: Params | None = None,
    config: PhysicsConfig | None = None,
) -> tuple[Scene, State, tuple[float, float, float, float]]:
    """A dense bed of ``n_grains`` grains in a box, with contacts, nearly at rest.

    ``base`` grains are filled into a box (:func:`~jaxballast.scenes.fill`, at most
    ``fill_time`` s), the settled bed is tiled by :func:`tile_bed` into a box wide enough for
    ``n_grains`` and relaxed for ``relax_time`` s under gravity (the state keeps the velocities
    of the relaxation: "settled" means a dense bed with its contact network, not exactly
    static). Deterministic for a given ``seed``.

    **Returns:** ``(scene, state, box)`` with ``box = (x0, y0, x1, y1)`` the inner box (m).
    """
    scene0, state0, box0 = fill_scene(FillSpec(n_grains=base, seed=seed), params, config)
    bed = fill(scene0, state0, t_max=fill_time, n_saves=0)
    polygons = grain_polygons(bed.scene, bed.final.q)
    gap = 0.02 * box0[2] / math.sqrt(base)
    tiled, width, height = tile_bed(polygons, box0[2], n_grains, gap)
    from .._boundaries import box_polygons

    thickness = 0.05 * width
    walls = box_polygons(width, 1.5 * height, thickness=thickness)
    skin = bed.scene.capacity.skin
    scene, q0 = make_scene(
        tiled, walls, params=scene0.params if params is None else params,
        config=scene0.config if config is None else config,
        capacity=default_capacity(len(tiled), skin=skin),
    )  # fmt: skip
    dt = float(stable_step(scene.params, scene.shapes, scene.n_grains))
    run = simulate(scene, initial_state(scene, q0), relax_time, dt)
    return run.scene, run.final, (0.0, 0.0, width, 1.5 * height)
