"""Static configuration (what is traced) and traced parameters (what may be differentiated).

The rule (STYLE.md habit 2): anything that changes shapes, loop counts or which physics is
traced is a field of the frozen, hashable :class:`PhysicsConfig` or :class:`Capacity`; every
number a user may differentiate or ``vmap`` over is an array leaf of :class:`Params`.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Literal

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

FrictionLaw = Literal["none", "stick_slip", "regularized"]
NarrowPhase = Literal["zone", "convex"]


@dataclasses.dataclass(frozen=True)
class PhysicsConfig:
    """Which effects a scene simulates. Static: an effect that is off is never traced.

    **Fields:**

    - `gravity`: apply gravity ``-g e_y`` to every grain.
    - `damping`: apply the contact dashpot ``mu * dDelta/dt`` (normal) and ``d_t v_t`` (stick).
    - `clip_tension`: normal force is compressive only, ``lambda = max(0, c Delta + mu dDelta)``.
      With ``False`` the tensile (sticky) tail is kept (numerics.md §2.3).
    - `friction`: ``"none"``, ``"stick_slip"`` (elastic stick capped by ``f lambda``,
      Cundall-Strack) or ``"regularized"`` (history free ``-f lambda v_t / sqrt(v_t^2+v_eps^2)``).
    - `moving_boundaries`: evaluate the boundary motion ``(pose(t), velocity(t))``; when off the
      boundaries are fixed at their reference pose.
    - `narrow_phase`: ``"zone"`` (the sensitivity-zone method, convex and non-convex grains) or
      ``"convex"`` (inside iff every edge depth >= 0, depth = the smallest, no zone cap).
    - `entry_test`: the paper's extra test that the vertex's outer bisector crosses the edge it
      is found behind (drops false hits in non-convex grains, numerics.md §3.1). Off by
      default: it also drops real corner contacts (a vertex that slides in sideways), and in
      a fill those vertices sink deeper than their zone.
    - `onset_ramp`: scale the dashpot by ``min(1, Delta/Delta_r)`` to smooth contact onset.
    """

    gravity: bool = True
    damping: bool = True
    clip_tension: bool = True
    friction: FrictionLaw = "stick_slip"
    moving_boundaries: bool = False
    narrow_phase: NarrowPhase = "zone"
    entry_test: bool = False
    onset_ramp: bool = False

    def __post_init__(self):
        if self.friction not in ("none", "stick_slip", "regularized"):
            raise ValueError(
                f"PhysicsConfig.friction must be one of 'none', 'stick_slip', 'regularized'; "
                f"got {self.friction!r}"
            )
        if self.narrow_phase not in ("zone", "convex"):
            raise ValueError(
                f"PhysicsConfig.narrow_phase must be 'zone' or 'convex'; got {self.narrow_phase!r}"
            )


@dataclasses.dataclass(frozen=True)
class Capacity:
    """Fixed buffer sizes (static). Overflow is detected inside jit and the entry points grow
    the buffer and retry.

    **Fields:**

    - `pairs`: capacity of the grain-grain candidate pair list.
    - `cell`: grains one grid cell can hold.
    - `contacts`: capacity of the compact list of active vertex contacts.
    - `candidates`: capacity of the compact list of vertex slots that get the full edge test
      (a vertex inside the other body's bounding box); ``None``: the same as `contacts`.
      Read it through :attr:`candidate_capacity`.
    - `skin`: extra distance (m) added to the pair cutoff so the list stays valid while grains
      move; it is rebuilt once any grain has moved more than ``skin / 2``.
    """

    pairs: int = 1024
    cell: int = 8
    skin: float = 0.005
    contacts: int = 2048
    candidates: int | None = None

    def __post_init__(self):
        for name in ("pairs", "cell", "contacts", "candidates"):
            value = getattr(self, name)
            if name == "candidates" and value is None:
                continue
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"Capacity.{name} must be an integer >= 1; got {value!r}")
        if not (math.isfinite(self.skin) and self.skin > 0):
            raise ValueError(f"Capacity.skin must be a finite length > 0 (m); got {self.skin!r}")

    @property
    def candidate_capacity(self) -> int:
        """Rows of the candidate-slot list: `candidates`, or `contacts` when that is None."""
        return self.contacts if self.candidates is None else self.candidates

    def grown(
        self,
        pairs_needed: int = 0,
        cell_needed: int = 0,
        contacts_needed: int = 0,
        candidates_needed: int = 0,
    ) -> Capacity:
        """A capacity at least 1.5x the one needed, for a retry after overflow. `candidates`
        stays None (following `contacts`) while that is enough."""
        grow = lambda have, need, extra: have if need <= have else int(1.5 * need) + extra
        contacts = grow(self.contacts, contacts_needed, 32)
        candidates = self.candidates
        have = contacts if candidates is None else candidates
        if candidates_needed > have:
            candidates = grow(have, candidates_needed, 32)
        return dataclasses.replace(
            self,
            pairs=grow(self.pairs, pairs_needed, 16),
            cell=grow(self.cell, cell_needed, 2),
            contacts=contacts,
            candidates=candidates,
        )


class Params(eqx.Module):
    """Traced physical parameters (SI units). Each is a scalar array; differentiable.

    **Fields:**

    - `k_c`: partial contact frequency (rad/s); normal stiffness ``c = m* k_c^2``.
    - `beta`: contact damping as a fraction of critical; ``mu = 2 beta sqrt(c m*)``.
    - `friction`: Coulomb friction coefficient ``f`` (-).
    - `kappa_t`: tangential (stick) stiffness as a fraction of the normal one, ``k_t = kappa_t c``.
    - `v_eps`: velocity scale of the regularised friction law (m/s).
    - `g`: gravitational acceleration (m/s^2), acting along ``-y``.
    - `ramp`: onset-ramp depth ``Delta_r`` (m), used when ``PhysicsConfig.onset_ramp``.
    """

    k_c: Float[Array, ""]
    beta: Float[Array, ""]
    friction: Float[Array, ""]
    kappa_t: Float[Array, ""]
    v_eps: Float[Array, ""]
    g: Float[Array, ""]
    ramp: Float[Array, ""]

    def __init__(
        self,
        k_c=2000.0,
        beta=0.9,
        friction=0.6,
        kappa_t=0.5,
        v_eps=1e-3,
        g=9.81,
        ramp=1e-5,
    ):
        _check_range("k_c", k_c, 0.0, math.inf, "rad/s", low_open=True)
        _check_range("beta", beta, 0.0, math.inf, "-")
        _check_range("friction", friction, 0.0, math.inf, "-")
        _check_range("kappa_t", kappa_t, 0.0, math.inf, "-", low_open=True)
        _check_range("v_eps", v_eps, 0.0, math.inf, "m/s", low_open=True)
        _check_range("g", g, 0.0, math.inf, "m/s^2")
        _check_range("ramp", ramp, 0.0, math.inf, "m", low_open=True)
        self.k_c = jnp.asarray(k_c, dtype=float)
        self.beta = jnp.asarray(beta, dtype=float)
        self.friction = jnp.asarray(friction, dtype=float)
        self.kappa_t = jnp.asarray(kappa_t, dtype=float)
        self.v_eps = jnp.asarray(v_eps, dtype=float)
        self.g = jnp.asarray(g, dtype=float)
        self.ramp = jnp.asarray(ramp, dtype=float)


def _check_range(name, value, low, high, unit, low_open=False):
    """Raise a clear error for a concrete out-of-range parameter; traced values pass through."""
    try:
        v = float(value)
    except (TypeError, ValueError, Exception):  # a tracer or an array of many values
        return
    ok = math.isfinite(v) and (v > low if low_open else v >= low) and v <= high
    if not ok:
        bracket = "(" if low_open else "["
        raise ValueError(f"Params.{name} must be in {bracket}{low}, {high}] {unit}; got {value!r}")
