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

from .._boundaries import box_polygons
from .._config import Params, PhysicsConfig
from .._geometry import world_vertices
from .._scene import Scene, default_capacity, make_scene
from .._simulate import initial_state, simulate, stable_step
from .._state import State
from ._fill import FillSpec, fill, fill_scene

__all__ = ["grain_polygons", "tile_bed", "filled_bed", "settled_packing"]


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


def filled_bed(
    base: int = 250,
    *,
    seed: int = 0,
    fill_time: float = 1.0,
    params: Params | None = None,
    config: PhysicsConfig | None = None,
) -> tuple[list[np.ndarray], float, Scene]:
    """A real fill of ``base`` grains (:func:`~jaxballast.scenes.fill`, at most ``fill_time``
    s, at the stable step: a packing to start from, whose impacts need not dissipate
    accurately). Returns ``(polygons, width, scene)``: the settled world polygons (m), the
    inner box width (m) and the fill scene (its parameters, configuration and skin)."""
    scene0, state0, box0 = fill_scene(FillSpec(n_grains=base, seed=seed), params, config)
    bed = fill(scene0, state0, t_max=fill_time, n_saves=0, accuracy="stable")
    return grain_polygons(bed.scene, bed.final.q), box0[2], bed.scene


def settled_packing(
    n_grains: int,
    *,
    bed: tuple[list[np.ndarray], float, Scene] | None = None,
    relax_time: float = 0.1,
) -> tuple[Scene, State, tuple[float, float, float, float]]:
    """A dense bed of ``n_grains`` grains in a box, with contacts, nearly at rest.

    The settled ``bed`` (default :func:`filled_bed` ``()``: 250 grains) is tiled by
    :func:`tile_bed` into a box wide enough for ``n_grains`` and relaxed for ``relax_time`` s
    under gravity with the bed's parameters and configuration (the state keeps the velocities
    of the relaxation: "settled" means a dense bed with its contact network, not exactly
    static). Deterministic.

    **Returns:** ``(scene, state, box)`` with ``box = (x0, y0, x1, y1)`` the inner box (m).
    """
    polygons, width0, scene0 = filled_bed() if bed is None else bed
    gap = 0.02 * width0 / math.sqrt(len(polygons))
    tiled, width, height = tile_bed(polygons, width0, n_grains, gap)
    walls = box_polygons(width, 1.5 * height, thickness=0.05 * width)
    scene, q0 = make_scene(  # settled grains overlap by their contact depths: allowed here
        tiled, walls, params=scene0.params, config=scene0.config,
        capacity=default_capacity(len(tiled), skin=scene0.capacity.skin), allow_overlap=True,
    )  # fmt: skip
    dt = float(stable_step(scene))
    run = simulate(scene, initial_state(scene, q0), relax_time, dt)
    return run.scene, run.final, (0.0, 0.0, width, 1.5 * height)
