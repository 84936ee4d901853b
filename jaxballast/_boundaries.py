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

from ._config import concrete_array, first_bad

__all__ = ["Motion", "box_polygons", "box_interior"]


class Motion(eqx.Module):
    r"""Sinusoidal prescribed motion of the boundary bodies about their reference poses:

    .. math::  q_b(t) = q_b^0 + s(t)\,A_b \sin(2\pi\nu_b (t - t_0) + \varphi_b),\quad
               s(t) = [t \ge t_0]

    **Fields:** `pose0` ``(B, 3)`` reference poses (m, m, rad); `amplitude` ``(B, 3)`` (m, m,
    rad); `frequency` ``(B,)`` (Hz); `phase` ``(B,)`` (rad); `t_start` ``()`` (s). With zero
    amplitude (the default) the boundaries are fixed.

    **Arguments:** `pose0` ``(B, 3)``; `amplitude` ``(B, 3)`` or ``(3,)`` (the same for every
    body; default zeros); `frequency` and `phase` ``(B,)`` or a scalar (default 0);
    `t_start` a scalar. Concrete values must be finite, and frequencies >= 0; a wrong shape
    or value raises a ``ValueError`` naming the field. Traced values pass unchecked.
    """

    pose0: Float[Array, "B 3"]
    amplitude: Float[Array, "B 3"]
    frequency: Float[Array, " B"]
    phase: Float[Array, " B"]
    t_start: Float[Array, ""]

    def __init__(self, pose0, amplitude=None, frequency=None, phase=None, t_start=0.0):
        pose0 = _as_float_array("Motion.pose0", pose0)
        if pose0.ndim != 2 or pose0.shape[1] != 3:
            raise ValueError(f"Motion.pose0 must have shape (B, 3); got {pose0.shape}")
        nb = pose0.shape[0]
        _check_values("Motion.pose0", pose0, "finite (m, m, rad)")
        self.pose0 = pose0
        self.amplitude = _field("amplitude", amplitude, (nb, 3), "finite (m, m, rad)")
        self.frequency = _field("frequency", frequency, (nb,), "finite and >= 0 (Hz)", low=0.0)
        self.phase = _field("phase", phase, (nb,), "finite (rad)")
        t = _as_float_array("Motion.t_start", t_start)
        if t.shape != ():
            raise ValueError(f"Motion.t_start must be a scalar (s); got shape {t.shape}")
        _check_values("Motion.t_start", t, "finite (s)")
        self.t_start = t

    def moves(self) -> bool | None:
        """Whether the boundaries move: True when any amplitude is non-zero, False when all
        are zero, None when the amplitude is traced (unknown until run time)."""
        amp = concrete_array("Motion.amplitude", self.amplitude)
        return None if amp is None else bool(np.any(amp != 0.0))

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


def _as_float_array(owner: str, value):
    try:
        return jnp.asarray(value, dtype=float)
    except (TypeError, ValueError) as err:
        raise ValueError(
            f"{owner} must be a real number or an array of them; got {value!r}"
        ) from err


def _check_values(owner: str, arr, what: str, low: float | None = None) -> None:
    """Raise naming `owner` when a concrete `arr` has a non-finite element (or one below
    `low`); traced arrays pass."""
    a = concrete_array(owner, arr)
    if a is None:
        return
    ok = np.isfinite(a) if low is None else np.isfinite(a) & (a >= low)
    if not np.all(ok):
        raise ValueError(f"{owner} must be {what}; got {first_bad(a, ok)}")


def _field(name: str, value, shape: tuple[int, ...], what: str, low: float | None = None):
    """A Motion field of `shape` (``(B, 3)`` or ``(B,)``): zeros for None, else `value`
    broadcast from its per-body shape or from the shape of one body's entry."""
    owner = f"Motion.{name}"
    if value is None:
        return jnp.zeros(shape)
    arr = _as_float_array(owner, value)
    allowed = [shape, (1,) + shape[1:], shape[1:]]
    if arr.shape not in allowed:
        forms = " or ".join(str(s) for s in dict.fromkeys(allowed))
        raise ValueError(
            f"{owner} must have shape {forms} for {shape[0]} boundary bodies; got {arr.shape}"
        )
    _check_values(owner, arr, what, low)
    return jnp.broadcast_to(arr, shape)


def box_interior(
    width: float, height: float, x0: float = 0.0, y0: float = 0.0
) -> tuple[float, float, float, float]:
    """The interior ``(x0, y0, x0 + width, y0 + height)`` (m) of the box of
    :func:`box_polygons` with the same arguments: the `container` of
    :func:`~jaxballast.make_scene`."""
    _check_box(width, height, x0, y0)
    return (float(x0), float(y0), float(x0) + float(width), float(y0) + float(height))


def _check_box(width, height, x0, y0) -> None:
    for name, val in (("width", width), ("height", height)):
        if not (_is_real(val) and math.isfinite(val) and val > 0):
            raise ValueError(f"box {name} must be a finite length > 0 (m); got {val!r}")
    for name, val in (("x0", x0), ("y0", y0)):
        if not (_is_real(val) and math.isfinite(val)):
            raise ValueError(f"box {name} must be a finite coordinate (m); got {val!r}")


def _is_real(x) -> bool:
    try:
        float(x)
    except (TypeError, ValueError):
        return False
    return not isinstance(x, (bool, str))


def box_polygons(
    width: float, height: float, thickness: float | None = None, x0: float = 0.0, y0: float = 0.0
) -> list[np.ndarray]:
    """Base and two walls of an open box whose inner floor spans ``[x0, x0 + width]`` at height
    ``y0`` and whose walls reach ``y0 + height`` (m). Returns three CCW rectangles
    (base, left wall, right wall) of thickness ``thickness`` (default ``0.1 width``). The
    interior they enclose is :func:`box_interior` ``(width, height, x0, y0)``."""
    _check_box(width, height, x0, y0)
    if thickness is not None and not _is_real(thickness):
        raise ValueError(f"box thickness must be a finite length > 0 (m); got {thickness!r}")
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
