"""Boundaries: kinematic polygon bodies (base, walls) moved by prescribed functions of time.

A boundary body is a polygon with infinite mass. Its pose and velocity at time ``t`` come from
a :class:`Motion`; grains meet boundaries through the same point-line contact law in both
directions (grain vertices against boundary edges, boundary corners against grains).
"""

from __future__ import annotations

import math

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

__all__ = ["Motion", "box_polygons"]


class Motion(eqx.Module):
    r"""Sinusoidal prescribed motion of the boundary bodies about their reference poses:

    .. math::  q_b(t) = q_b^0 + s(t)\,A_b \sin(2\pi\nu_b (t - t_0) + \varphi_b),\quad
               s(t) = [t \ge t_0]

    **Fields:** `pose0` ``(B, 3)`` reference poses (m, m, rad); `amplitude` ``(B, 3)`` (m, m,
    rad); `frequency` ``(B,)`` (Hz); `phase` ``(B,)`` (rad); `t_start` ``()`` (s). With zero
    amplitude (the default) the boundaries are fixed.
    """

    pose0: Float[Array, "B 3"]
    amplitude: Float[Array, "B 3"]
    frequency: Float[Array, " B"]
    phase: Float[Array, " B"]
    t_start: Float[Array, ""]

    def __init__(self, pose0, amplitude=None, frequency=None, phase=None, t_start=0.0):
        pose0 = jnp.asarray(pose0, dtype=float)
        nb = pose0.shape[0]
        self.pose0 = pose0
        self.amplitude = jnp.zeros((nb, 3)) if amplitude is None else jnp.asarray(amplitude, float)
        self.frequency = jnp.zeros(nb) if frequency is None else jnp.asarray(frequency, float)
        self.phase = jnp.zeros(nb) if phase is None else jnp.asarray(phase, float)
        self.t_start = jnp.asarray(t_start, float)

    def __call__(self, t: Float[Array, ""]) -> tuple[Float[Array, "B 3"], Float[Array, "B 3"]]:
        """Poses and velocities ``(B, 3)`` at time ``t`` (s)."""
        on = (t >= self.t_start).astype(self.pose0.dtype)
        w = 2.0 * math.pi * self.frequency
        arg = w * (t - self.t_start) + self.phase
        q = self.pose0 + on * self.amplitude * jnp.sin(arg)[:, None]
        v = on * self.amplitude * (w * jnp.cos(arg))[:, None]
        return q, v

    def at_rest(self) -> tuple[Float[Array, "B 3"], Float[Array, "B 3"]]:
        """The reference poses and zero velocities (used when moving boundaries are off)."""
        return self.pose0, jnp.zeros_like(self.pose0)


def box_polygons(
    width: float, height: float, thickness: float | None = None, x0: float = 0.0, y0: float = 0.0
) -> list[np.ndarray]:
    """Base and two walls of an open box whose inner floor spans ``[x0, x0 + width]`` at height
    ``y0`` and whose walls reach ``y0 + height`` (m). Returns three CCW rectangles
    (base, left wall, right wall) of thickness ``thickness`` (default ``0.1 width``)."""
    for name, val in (("width", width), ("height", height)):
        if not (math.isfinite(val) and val > 0):
            raise ValueError(f"box {name} must be a finite length > 0 (m); got {val!r}")
    t = 0.1 * width if thickness is None else float(thickness)
    if not (math.isfinite(t) and t > 0):
        raise ValueError(f"box thickness must be a finite length > 0 (m); got {thickness!r}")
    rect = lambda xa, ya, xb, yb: np.array([[xa, ya], [xb, ya], [xb, yb], [xa, yb]], float)
    x1, y1 = x0 + width, y0 + height
    return [
        rect(x0 - t, y0 - t, x1 + t, y0),
        rect(x0 - t, y0, x0, y1),
        rect(x1, y0, x1 + t, y1),
    ]
