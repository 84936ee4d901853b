"""Boundaries: kinematic polygon bodies (base, walls) moved by prescribed functions of time.

A boundary body is a polygon with infinite mass. Its pose and velocity at time ``t`` come from
a :class:`Motion`; grains meet boundaries through the same point-line contact law in both
directions (grain vertices against boundary edges, boundary corners against grains).
"""

from __future__ import annotations

import dataclasses
import math

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._config import concrete_array, first_bad

__all__ = ["Motion", "box_polygons", "box_interior"]


class Motion(eqx.Module):
    r"""Sinusoidal prescribed motion of the boundary bodies about their reference poses,
    switched on at `t_start`, off at `t_end`, with a smooth ramp of the amplitude at both ends:

    .. math::  q_b(t) = q_b^0 + s(t)\,A_b \odot \sin(2\pi\nu_b (t - t_0) + \varphi_b)

    per axis ``(x, y, phi)``, plus an optional keyframed path ``p_b(t)`` (below), with the
    envelope ``s(t) = r(t - t_0)\,r(t_1 - t)``,
    ``r(\tau) = (1 - \cos(\pi \tau / T_r))/2`` for ``0 <= tau < T_r`` (0 before, 1 after;
    a step when ``T_r = 0``). The velocity is the exact derivative,
    ``s A \omega \cos(.) + s' A \sin(.)``: continuous through the ramps (a step in velocity
    at the ends when ``T_r = 0``). A phase per axis gives elliptical motion (``x`` and ``y``
    a quarter period apart: an ellipse of semi-axes ``A_x``, ``A_y``).

    **Path.** Keyframe times ``t_0 < ... < t_{K-1}`` and offsets ``p_{b,k}`` ``(B, K, 3)``
    from the reference pose: between two keyframes the offset moves along
    ``p_k + (p_{k+1} - p_k) S(tau)``, ``S(tau) = 3 tau^2 - 2 tau^3``,
    ``tau = (t - t_k)/(t_{k+1} - t_k)``, so the body rests at every keyframe (velocity 0
    there and continuous everywhere): penetrate, squeeze, hold and withdraw a tamping tine,
    or lower a plate. Before ``t_0`` the offset is ``p_0``, after ``t_{K-1}`` it is
    ``p_{K-1}``.

    **Harmonics.** A periodic waveform of any shape as a Fourier series on the fundamental
    ``nu_b``: sine and cosine coefficients ``S_{b,k}``, ``C_{b,k}`` ``(B, H, 3)`` of the
    harmonics ``k = 1 .. H`` add

    .. math::  s(t) \sum_{k=1}^{H} S_{b,k} \sin(k \omega_b \tau) + C_{b,k} \cos(k \omega_b \tau)

    (``omega_b = 2 pi nu_b``, ``tau = t - t_0``) to the pose, under the same envelope; the
    velocity is again the exact derivative. The phase `phase` applies to the sinusoid
    `amplitude` only (the coefficients carry their own).

    **Fields:** `pose0` ``(B, 3)`` reference poses (m, m, rad); `amplitude` ``(B, 3)`` (m, m,
    rad); `frequency` ``(B,)`` (Hz); `phase` ``(B, 3)`` (rad, per axis); `t_start`, `t_end`
    ``()`` (s); `ramp` ``()`` (s); `path_times` ``(K,)`` (s) and `path` ``(B, K, 3)`` (m, m,
    rad), or both None (no path; nothing of it is traced); `harmonic_sin` and
    `harmonic_cos` ``(B, H, 3)`` (m, m, rad), or both None (no harmonics; nothing of them is
    traced). With zero amplitude (the default), no path and no harmonics the boundaries are
    fixed.

    **Arguments:** `pose0` ``(B, 3)``; `amplitude` ``(B, 3)`` or ``(3,)`` (the same for every
    body; default zeros); `frequency` ``(B,)`` or a scalar (default 0); `phase` ``(B, 3)``,
    ``(1, 3)`` (per axis, every body), ``(B,)`` (per body, every axis: a 1-D phase is
    always per body) or a scalar (default 0);
    `t_start` a scalar (default 0); `t_end` a scalar > `t_start` (default ``inf``: never
    off); `ramp` a scalar >= 0 with ``2 ramp <= t_end - t_start`` (default 0); `path_times`
    ``(K,)`` increasing, ``K >= 2``, with `path` ``(B, K, 3)`` (default none);
    `harmonic_sin` and `harmonic_cos` ``(B, H, 3)``, ``H >= 1`` (default none; one given
    alone means zeros for the other). Concrete
    values must be finite (`t_end` may be ``inf``), and frequencies >= 0; a wrong shape or
    value raises a ``ValueError`` naming the field. Traced values pass unchecked.
    """

    pose0: Float[Array, "B 3"]
    amplitude: Float[Array, "B 3"]
    frequency: Float[Array, " B"]
    phase: Float[Array, "B 3"]
    t_start: Float[Array, ""]
    t_end: Float[Array, ""]
    ramp: Float[Array, ""]
    path_times: Float[Array, " K"] | None = None
    path: Float[Array, "B K 3"] | None = None
    harmonic_sin: Float[Array, "B H 3"] | None = None
    harmonic_cos: Float[Array, "B H 3"] | None = None

    def __init__(
        self, pose0, amplitude=None, frequency=None, phase=None, t_start=0.0, t_end=math.inf,
        ramp=0.0, path_times=None, path=None, harmonic_sin=None, harmonic_cos=None,
    ):  # fmt: skip
        pose0 = _as_float_array("Motion.pose0", pose0)
        if pose0.ndim != 2 or pose0.shape[1] != 3:
            raise ValueError(f"Motion.pose0 must have shape (B, 3); got {pose0.shape}")
        nb = pose0.shape[0]
        _check_values("Motion.pose0", pose0, "finite (m, m, rad)")
        self.pose0 = pose0
        self.amplitude = _field("amplitude", amplitude, (nb, 3), "finite (m, m, rad)")
        self.frequency = _field("frequency", frequency, (nb,), "finite and >= 0 (Hz)", low=0.0)
        self.phase = _phase(phase, nb)
        self.t_start = _scalar("t_start", t_start, "finite (s)")
        self.t_end = _scalar("t_end", t_end, "a time (s) or inf", finite=False)
        self.ramp = _scalar("ramp", ramp, "finite and >= 0 (s)", low=0.0)
        _check_window(self.t_start, self.t_end, self.ramp)
        self.path_times, self.path = _path(path_times, path, nb)
        self.harmonic_sin, self.harmonic_cos = _harmonics(harmonic_sin, harmonic_cos, nb)

    def moves(self) -> bool | None:
        """Whether the boundaries move: True when any amplitude, path offset or harmonic
        coefficient is non-zero, False when all are zero, None when one is traced (unknown
        until run time)."""
        parts = [
            ("amplitude", self.amplitude),
            ("path", self.path),
            ("harmonic_sin", self.harmonic_sin),
            ("harmonic_cos", self.harmonic_cos),
        ]
        values = []
        for name, a in parts:
            if a is None:
                continue
            c = concrete_array(f"Motion.{name}", a)
            if c is None:
                return None
            values.append(c.reshape(-1))
        return bool(np.any(np.concatenate(values) != 0.0))

    def replace(self, **changes) -> Motion:
        """The same motion with the fields in `changes` (by name) replaced, checked again."""
        fields = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        return Motion(**(fields | changes))

    def harmonic_offset(self, t, w, s, ds) -> tuple[Float[Array, "B 3"], Float[Array, "B 3"]]:
        """The harmonics' offset and rate ``(B, 3)`` at ``t`` (s), for angular frequencies
        `w` ``(B, 1)`` (rad/s) and the envelope `s`, `ds` (the motion has harmonics)."""
        k = jnp.arange(1, self.harmonic_sin.shape[1] + 1, dtype=self.pose0.dtype)
        kw = k[None, :, None] * w[:, :, None]  # (B, H, 1) rad/s
        arg = kw * (t - self.t_start)
        sin, cos = jnp.sin(arg), jnp.cos(arg)
        a, b = self.harmonic_sin, self.harmonic_cos
        wave = jnp.sum(a * sin + b * cos, axis=1)
        slope = jnp.sum(kw * (a * cos - b * sin), axis=1)
        return s * wave, s * slope + ds * wave

    def path_offset(self, t) -> tuple[Float[Array, "B 3"], Float[Array, "B 3"]]:
        """The path's offset from the reference poses and its rate ``(B, 3)`` at ``t`` (s);
        zeros without a path."""
        if self.path is None:
            z = jnp.zeros_like(self.pose0)
            return z, z
        times, path = self.path_times, self.path
        k = jnp.clip(jnp.searchsorted(times, t, side="right") - 1, 0, times.shape[0] - 2)
        span = times[k + 1] - times[k]
        tau = jnp.clip((t - times[k]) / span, 0.0, 1.0)
        inside = (t > times[k]) & (t < times[k + 1])
        step = path[:, k + 1] - path[:, k]
        offset = path[:, k] + step * (tau * tau * (3.0 - 2.0 * tau))
        rate = step * jnp.where(inside, 6.0 * tau * (1.0 - tau) / span, 0.0)
        return offset, rate

    def envelope(self, t: Float[Array, ""]) -> tuple[Float[Array, ""], Float[Array, ""]]:
        """The amplitude envelope ``s(t)`` (0 to 1) and its rate ``s'(t)`` (1/s)."""
        r, dr = _rise(t - self.t_start, self.ramp)
        f, df = _rise(self.t_end - t, self.ramp)
        return r * f, dr * f - r * df

    def __call__(self, t: Float[Array, ""]) -> tuple[Float[Array, "B 3"], Float[Array, "B 3"]]:
        """Poses and velocities ``(B, 3)`` at time ``t`` (s)."""
        s, ds = self.envelope(jnp.asarray(t, self.pose0.dtype))
        w = (2.0 * math.pi * self.frequency)[:, None]
        arg = w * (t - self.t_start) + self.phase
        sin, cos = jnp.sin(arg), jnp.cos(arg)
        q = self.pose0 + s * self.amplitude * sin
        v = self.amplitude * (s * w * cos + ds * sin)
        if self.path is not None:
            offset, rate = self.path_offset(t)
            q, v = q + offset, v + rate
        if self.harmonic_sin is not None:
            offset, rate = self.harmonic_offset(t, w, s, ds)
            q, v = q + offset, v + rate
        return q, v

    def at_rest(self) -> tuple[Float[Array, "B 3"], Float[Array, "B 3"]]:
        """The reference poses and zero velocities (used when moving boundaries are off)."""
        return self.pose0, jnp.zeros_like(self.pose0)


def _phase(value, nb: int):
    """`phase` as ``(B, 3)``: a scalar for all, ``(B,)`` per body (every axis), ``(B, 3)`` or
    ``(1, 3)`` per body and axis."""
    if value is None:
        return jnp.zeros((nb, 3))
    arr = _as_float_array("Motion.phase", value)
    if arr.shape not in ((), (nb,), (nb, 3), (1, 3)):
        raise ValueError(
            f"Motion.phase must have shape (), ({nb},) (per body) or ({nb}, 3) or (1, 3) (per "
            f"body and axis) for {nb} boundary bodies; got {arr.shape}"
        )
    _check_values("Motion.phase", arr, "finite (rad)")
    return jnp.broadcast_to(arr[:, None] if arr.shape == (nb,) else arr, (nb, 3))


def _path(times, path, nb: int):
    """Checked `path_times` ``(K,)`` and `path` ``(B, K, 3)`` (both None: no path)."""
    if times is None and path is None:
        return None, None
    if times is None or path is None:
        raise ValueError("Motion.path_times and Motion.path must be given together")
    times = _as_float_array("Motion.path_times", times)
    path = _as_float_array("Motion.path", path)
    if times.ndim != 1 or times.shape[0] < 2:
        raise ValueError(
            f"Motion.path_times must have shape (K,) with K >= 2 keyframes; got {times.shape}"
        )
    k = times.shape[0]
    if path.shape != (nb, k, 3):
        raise ValueError(
            f"Motion.path must have shape ({nb}, {k}, 3) (bodies, keyframes, axes); got "
            f"{path.shape}"
        )
    _check_values("Motion.path_times", times, "finite (s)")
    _check_values("Motion.path", path, "finite (m, m, rad)")
    t = concrete_array("Motion.path_times", times)
    if t is not None and not np.all(np.diff(t) > 0):
        raise ValueError(f"Motion.path_times must be strictly increasing (s); got {t.tolist()}")
    return times, path


def _harmonics(sine, cosine, nb: int):
    """Checked `harmonic_sin` and `harmonic_cos` ``(B, H, 3)`` (both None: no harmonics; one
    None: zeros like the other)."""
    if sine is None and cosine is None:
        return None, None
    sine, cosine = (None if v is None else _harmonic(f"Motion.{name}", v, nb)
                    for name, v in (("harmonic_sin", sine), ("harmonic_cos", cosine)))  # fmt: skip
    sine = jnp.zeros_like(cosine) if sine is None else sine
    cosine = jnp.zeros_like(sine) if cosine is None else cosine
    if sine.shape != cosine.shape:
        raise ValueError(
            "Motion.harmonic_sin and Motion.harmonic_cos must have the same shape (bodies, "
            f"harmonics, axes); got {sine.shape} and {cosine.shape}"
        )
    return sine, cosine


def _harmonic(owner: str, value, nb: int):
    arr = _as_float_array(owner, value)
    if arr.ndim != 3 or arr.shape[0] != nb or arr.shape[1] < 1 or arr.shape[2] != 3:
        raise ValueError(
            f"{owner} must have shape ({nb}, H, 3) (bodies, harmonics H >= 1, axes); got "
            f"{arr.shape}"
        )
    _check_values(owner, arr, "finite (m, m, rad)")
    return arr


def _rise(tau, ramp):
    """``r(tau)`` and ``r'(tau)`` of the half-cosine ramp of length `ramp` (s): 0 for
    ``tau < 0``, 1 from ``tau = ramp`` on (a step at 0 when ``ramp = 0``). ``tau`` may be
    ``inf``; no branch produces a non-finite value."""
    smooth = ramp > 0.0
    length = jnp.where(smooth, ramp, 1.0)
    x = jnp.clip(tau, 0.0, length) / length
    r = jnp.where(smooth, 0.5 * (1.0 - jnp.cos(math.pi * x)), (tau >= 0.0).astype(x.dtype))
    inside = smooth & (tau > 0.0) & (tau < length)
    dr = jnp.where(inside, 0.5 * math.pi / length * jnp.sin(math.pi * x), 0.0)
    return r, dr


def _scalar(name: str, value, what: str, low: float | None = None, finite: bool = True):
    owner = f"Motion.{name}"
    arr = _as_float_array(owner, value)
    if arr.shape != ():
        raise ValueError(f"{owner} must be a scalar (s); got shape {arr.shape}")
    _check_values(owner, arr, what, low, allow_inf=not finite)
    return arr


def _check_window(t_start, t_end, ramp) -> None:
    """`t_end` after `t_start` and room for both ramps (concrete values only)."""
    vals = [concrete_array(f"Motion.{n}", x) for n, x in (("t_start", t_start),
            ("t_end", t_end), ("ramp", ramp))]  # fmt: skip
    if any(v is None for v in vals):
        return
    t0, t1, r = (float(v) for v in vals)
    if not t1 > t0:
        raise ValueError(f"Motion.t_end must be after t_start = {t0:g} s; got {t1:g} s")
    if 2.0 * r > t1 - t0:
        raise ValueError(
            f"Motion.ramp must be at most (t_end - t_start) / 2 = {(t1 - t0) / 2:g} s (a ramp "
            f"up and a ramp down); got {r:g} s"
        )


def _as_float_array(owner: str, value):
    try:
        return jnp.asarray(value, dtype=float)
    except (TypeError, ValueError) as err:
        raise ValueError(
            f"{owner} must be a real number or an array of them; got {value!r}"
        ) from err


def _check_values(
    owner: str, arr, what: str, low: float | None = None, allow_inf: bool = False
) -> None:
    """Raise naming `owner` when a concrete `arr` has a non-finite element (``+inf`` allowed
    with `allow_inf`) or one below `low`; traced arrays pass."""
    a = concrete_array(owner, arr)
    if a is None:
        return
    ok = (~np.isnan(a) & (a > -np.inf)) if allow_inf else np.isfinite(a)
    if low is not None:
        ok &= a >= low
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
