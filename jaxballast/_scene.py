"""The scene (geometry, parameters, boundary motion, static configuration) and the state.

A :class:`Scene` is a pytree: its arrays (shapes, parameters, motion) are traced and can be
batched with ``jax.vmap``; its ``config`` and ``capacity`` are static (a change recompiles).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._boundaries import Motion
from ._config import Capacity, Params, PhysicsConfig
from ._geometry import Shapes, pack_shapes

__all__ = ["Scene", "make_scene"]


class Scene(eqx.Module):
    """Everything that defines a simulation except its state.

    **Fields:**

    - `shapes`: :class:`Shapes` of ``n_grains`` grains followed by the boundary bodies.
    - `params`: :class:`Params` (traced, differentiable).
    - `motion`: :class:`Motion` of the boundary bodies (traced).
    - `n_grains`: number of grains (static).
    - `config`: :class:`PhysicsConfig` (static).
    - `capacity`: :class:`Capacity` buffer sizes (static).
    """

    shapes: Shapes
    params: Params
    motion: Motion
    n_grains: int = eqx.field(static=True)
    config: PhysicsConfig = eqx.field(static=True)
    capacity: Capacity = eqx.field(static=True)

    @property
    def n_bodies(self) -> int:
        return self.shapes.n_bodies

    @property
    def n_boundaries(self) -> int:
        return self.shapes.n_bodies - self.n_grains

    def with_capacity(self, capacity: Capacity) -> Scene:
        """The same scene with other buffer sizes."""
        return dataclasses.replace(self, capacity=capacity)

    def with_config(self, **changes) -> Scene:
        """The same scene with some :class:`PhysicsConfig` fields changed."""
        return dataclasses.replace(self, config=dataclasses.replace(self.config, **changes))

    def with_params(self, **changes) -> Scene:
        """The same scene with some parameters replaced (values may be traced)."""
        p = self.params
        for k, val in changes.items():
            p = eqx.tree_at(lambda x, k=k: getattr(x, k), p, jnp.asarray(val, dtype=float))
        return eqx.tree_at(lambda s: s.params, self, p)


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
) -> tuple[Scene, Float[Array, "grains 3"]]:
    """Build a scene from grain and boundary polygons given in world coordinates (m).

    **Arguments:**

    - `grains`: list of ``(n_i, 2)`` vertex arrays, placed where the grains start.
    - `boundaries`: list of boundary polygons (kinematic bodies), e.g. :func:`box_polygons`.
    - `density`: areal density of the grains (kg/m^2 per metre thickness; solid rock
      2600 kg/m^3 times 1 m).
    - `params`, `config`: defaults :class:`Params()` and :class:`PhysicsConfig()`.
    - `capacity`: default sized from the number of grains.
    - `zone_fraction`: sensitivity-zone depth as a fraction of each body's circumradius.
    - `max_vertices`: vertex capacity (default the largest polygon).
    - `motion`: boundary motion (default: fixed at their reference poses).

    **Returns:** ``(scene, q0)`` with ``q0 (grains, 3)`` the initial poses ``(x, y, 0)``.
    """
    grains, boundaries = list(grains), list(boundaries)
    if len(grains) == 0:
        raise ValueError("make_scene: need at least one grain")
    kinematic = [False] * len(grains) + [True] * len(boundaries)
    shapes, centroids = pack_shapes(
        grains + boundaries, density, zone_fraction, max_vertices, kinematic
    )
    n = len(grains)
    poses = np.concatenate([centroids, np.zeros((len(centroids), 1))], axis=1)
    if motion is None:
        motion = Motion(poses[n:])
    elif motion.pose0.shape != (len(boundaries), 3):
        raise ValueError(
            f"motion.pose0 must have shape ({len(boundaries)}, 3); got {motion.pose0.shape}"
        )
    capacity = default_capacity(n) if capacity is None else capacity
    scene = Scene(
        shapes=shapes,
        params=Params() if params is None else params,
        motion=motion,
        n_grains=n,
        config=PhysicsConfig() if config is None else config,
        capacity=capacity,
    )
    return scene, jnp.asarray(poses[:n])


def default_capacity(n_grains: int, skin: float = 0.005) -> Capacity:
    """Buffer sizes for a dense 2-D packing of ``n_grains``: a settled bed of ballast grains
    uses about 2.7 candidate pairs, 1.8 vertex contacts and 4.3 edge-test candidates per
    grain (experiments/README.md); the margins here are about 1.2-1.5x, and ``simulate``
    grows any buffer that overflows."""
    n = n_grains
    return Capacity(
        pairs=3 * n + 16, cell=8, skin=skin, contacts=3 * n + 64, candidates=6 * n + 128
    )
