r"""A time step chosen for accuracy: :func:`accurate_step`.

:func:`~jaxballast.stable_step` is the largest explicit step that does not blow up; at that
step an impact is resolved in a handful of steps and its dissipation is wrong (the clipped
restitution of a damped impact is far below the force law's closed form, and an undamped
bounce gains or loses energy). :func:`accurate_step` is the largest step at which one
contact, integrated by the explicit scheme the library uses (semi-implicit Euler with the
dashpot at the old velocity), meets a stated tolerance ``tol`` on both:

- the **restitution** of a damped impact, relative to the closed form of the clipped law
  (:func:`restitution`), for every damping ratio the scene's contacts can have, averaged
  over where in a step the impact begins, and
- the **energy** of an undamped impact, ``|e_h^2 - 1| <= tol``, wherever in a step it
  begins (:func:`impact_error`).

One contact of natural frequency ``omega`` and damping ratio ``zeta`` is the oscillator
``x'' + 2 zeta omega x' + omega^2 x = 0`` while ``x > 0`` and the force is compressive. Its
discrete restitution depends only on ``theta = h omega``, on ``zeta`` and on where in a step
the impact begins; :func:`discrete_restitution` measures it (eight onset phases), and
:func:`accurate_theta` finds the largest ``theta`` meeting ``tol``. The scheme is first
order: the restitution error grows about linearly with ``theta`` (measured: 0.57 theta at
``zeta = 0.9``, 1.1 theta at 1.42), so each tenfold gain in accuracy costs ten times the
steps.

For a scene, ``omega`` and ``zeta`` range over ``k_c sqrt(m*/m_eff)`` and
``beta sqrt(m*/m_eff)``: ``m*/m_eff = 1`` for a face-on impact and ``1 + m R^2 / J`` for a
corner at the circumradius ``R`` (the fastest and most damped contact of the grains).
Several contacts sharing a grain (a packing) raise the frequencies further; the step is
never larger than :func:`~jaxballast.stable_step`.
"""

from __future__ import annotations

import functools
import math

import numpy as np

from ._scene import Scene
from ._simulate import stable_step

__all__ = [
    "DEFAULT_ACCURACY", "accurate_step", "accurate_theta", "beta_for_restitution",
    "discrete_restitution",
    "impact_error", "restitution", "step_for",
]  # fmt: skip

DEFAULT_ACCURACY = 0.1  # the relative impact error the CLI and `fill` choose their step for

_PHASES = 8  # onset phases sampled within one step
_ZETAS = 5  # damping ratios sampled between face-on and corner impacts


def restitution(zeta: float) -> float:
    """Closed-form restitution of the clipped linear viscoelastic contact (compressive force
    only; separation when the force reaches 0) at damping ratio ``zeta >= 0``."""
    if zeta <= 0.0:
        return 1.0
    if zeta < 1.0:
        s = math.sqrt(1.0 - zeta**2)
        if zeta < 1.0 / math.sqrt(2.0):
            return math.exp(-(zeta / s) * (math.pi - math.atan(2 * zeta * s / (1 - 2 * zeta**2))))
        if zeta == 1.0 / math.sqrt(2.0):
            return math.exp(-(zeta / s) * math.pi / 2)
        return math.exp(-(zeta / s) * math.atan(2 * zeta * s / (2 * zeta**2 - 1)))
    if zeta == 1.0:
        return math.exp(-2.0)  # the limit of both neighbouring forms
    s = math.sqrt(zeta**2 - 1.0)
    return math.exp(-(zeta / s) * math.log((zeta + s) / (zeta - s)))


def discrete_restitution(theta: float, zeta, phase, dashpot: str = "explicit") -> np.ndarray:
    """Restitution of impacts integrated by the explicit scheme at ``theta = h omega``, for
    damping ratios `zeta` and onset phases `phase` (broadcast together).

    Units are scaled (``omega = 1``, approach speed 1): the body starts ``phase`` of a step
    above the surface (``0 <= phase < 1``), moves at speed 1 towards it, and is integrated
    with ``v += h (-x - 2 zeta v)`` (force only while ``x > 0`` and compressive, damping
    from the old velocity), ``x += h v``, until it has left the surface; returns the speed
    of separation. ``dashpot="implicit"``: the dashpot of an acting contact takes the new
    velocity, ``v += h (-x - 2 zeta v) / (1 + 2 zeta h)``
    (``SemiImplicitEuler(dashpot="implicit")``)."""
    _check_dashpot(dashpot)
    h = float(theta)
    zeta, phase = np.broadcast_arrays(np.asarray(zeta, float), np.asarray(phase, float))
    x, v = -phase * h, np.ones_like(phase)  # x: penetration depth (> 0 in contact)
    out = np.full(x.shape, np.nan)
    for _ in range(int(60.0 / h) + 100):
        force = np.where(x > 0.0, np.minimum(-x - 2.0 * zeta * v, 0.0), 0.0)
        if dashpot == "implicit":
            force = force / np.where(force < 0.0, 1.0 + 2.0 * zeta * h, 1.0)
        v = v + h * force
        x = x + h * v
        done = (x <= 0.0) & (v < 0.0) & np.isnan(out)
        out = np.where(done, -v, out)
        if not np.isnan(out).any():
            return out
    raise RuntimeError(f"an impact did not end (theta={theta})")


def beta_for_restitution(e: float, theta: float = 0.0, dashpot: str = "explicit") -> float:
    """The damping ratio ``zeta`` that gives one contact's impact the restitution `e` in
    ``(0, 1)`` (``zeta = beta`` for a contact of frequency ``k_c``; a face-on square on two
    contacts has ``sqrt(2)`` times both): of the clipped law's closed form
    (:func:`restitution`) for ``theta = 0``, else of the explicit scheme at ``theta = h
    omega`` (:func:`discrete_restitution` averaged over
    onset phases, with the dashpot treatment `dashpot`), so that a scene run at that step
    keeps the restitution asked for. Bisection on ``zeta`` in ``[0, 5]`` (for the explicit
    dashpot, up to half its stability limit ``(4 - theta^2) / (4 theta)``; the
    restitution falls as the damping grows); raises ``ValueError`` when no ratio
    reaches `e` at that step."""
    ok = isinstance(e, (int, float, np.floating)) and not isinstance(e, bool)
    if not (ok and 0.0 < e < 1.0):
        raise ValueError(f"e must be a restitution in (0, 1); got {e!r}")
    if not (isinstance(theta, (int, float, np.floating)) and 0.0 <= theta < 2.0):
        raise ValueError(f"theta must be h k_c in [0, 2); got {theta!r}")
    _check_dashpot(dashpot)
    phases = (np.arange(_PHASES) + 0.5) / _PHASES

    def rest(z):
        if theta == 0.0:
            return restitution(z)
        return float(np.mean(discrete_restitution(theta, z, phases, dashpot)))

    lo, hi = 0.0, 5.0  # restitution 0.01 for the closed form
    if dashpot == "explicit" and theta > 0.0:  # well within the scheme's stability limit
        hi = min(hi, 0.5 * (4.0 - theta**2) / (4.0 * theta))
    if not rest(hi) <= e <= rest(lo):
        raise ValueError(
            f"no damping ratio in [0, {hi:.3g}] gives restitution {e} at theta = {theta} "
            f"({dashpot} dashpot): it spans {rest(hi):.3g}..{rest(lo):.3g}"
        )
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if rest(mid) > e else (lo, mid)
    return 0.5 * (lo + hi)


def _check_dashpot(dashpot):
    if dashpot not in ("explicit", "implicit"):
        raise ValueError(f"dashpot must be 'explicit' or 'implicit'; got {dashpot!r}")


def impact_error(theta: float, zetas: tuple[float, ...], dashpot: str = "explicit") -> float:
    """The largest error of the explicit scheme's impacts at ``theta = h omega``: for each
    damping ratio in `zetas` the restitution averaged over onset phases, relative to the
    closed form (the systematic error of the dissipation: an impact begins anywhere within
    a step, and single impacts scatter about the mean with either sign, about twice as
    wide), and for the undamped impact the worst ``|e^2 - 1|`` over onset phases, its
    energy (those errors do not cancel on average over a few bounces: they random-walk)."""
    phases = (np.arange(_PHASES) + 0.5) / _PHASES
    z = np.asarray((0.0,) + tuple(zetas))[:, None]
    e = discrete_restitution(theta, z, phases[None, :], dashpot)
    exact = np.asarray([restitution(float(v)) for v in z[:, 0]])
    rel = np.abs(np.mean(e, axis=1) - exact) / exact
    rel[0] = float(np.max(np.abs(e[0] ** 2 - 1.0)))  # the undamped impact: its energy
    return float(np.max(rel))


@functools.lru_cache(maxsize=256)
def accurate_theta(tol: float, zetas: tuple[float, ...], dashpot: str = "explicit") -> float:
    """The largest ``theta = h omega`` at which :func:`impact_error` stays within `tol` for
    the damping ratios `zetas` (and the undamped impact), for the dashpot treatment
    `dashpot` (see :func:`discrete_restitution`): from the explicit stability limit
    down a grid of four steps per octave to the first ``theta`` that meets `tol` with its
    two smaller neighbours (the error is not monotone near the limit), then bisected
    towards the next larger grid point (:func:`impact_error`). Scaled units; ``0 < tol < 1``."""
    _check_dashpot(dashpot)
    zmax = max(zetas, default=0.0) if dashpot == "explicit" else 0.0
    limit = 2.0 * (math.sqrt(1.0 + zmax**2) - zmax)
    grid = limit * 2.0 ** (-np.arange(1, 4 * 20) / 4.0)
    ok = [None] * len(grid)

    def meets(i):
        if ok[i] is None:
            ok[i] = impact_error(float(grid[i]), zetas, dashpot) <= tol
        return ok[i]

    for i in range(len(grid) - 2):
        if meets(i) and meets(i + 1) and meets(i + 2):
            break
    else:
        raise ValueError(f"no step meets tol={tol!r}")
    lo, hi = float(grid[i]), float(grid[i - 1]) if i > 0 else float(grid[0]) * 2.0**0.25
    for _ in range(10):
        mid = math.sqrt(lo * hi)
        lo, hi = (mid, hi) if impact_error(mid, zetas, dashpot) <= tol else (lo, mid)
    return lo


def accurate_step(scene: Scene, tol: float = 0.01, solver=None) -> float:
    """The largest explicit step (s) at which an impact of the scene's contacts keeps its
    restitution within `tol` (relative) of the clipped law's closed form and an undamped
    impact its energy within `tol`; never above :func:`~jaxballast.stable_step` (see the
    module notes for the model). ``0 < tol < 1``; the steps needed grow about as
    ``1 / tol``. `solver`: the explicit scheme's dashpot treatment is taken from it
    (``SemiImplicitEuler(dashpot="implicit")``; default the explicit dashpot).

    Returns a Python float."""
    ok = isinstance(tol, (int, float, np.floating)) and not isinstance(tol, bool)
    if not (ok and 0.0 < tol < 1.0):
        raise ValueError(f"tol must be a relative accuracy in (0, 1); got {tol!r}")
    if not isinstance(scene, Scene):
        raise ValueError(f"scene must be a jaxballast.Scene; got {type(scene).__name__}")
    sh, g = scene.shapes, scene.n_grains
    m, j, r = (np.asarray(a[:g], float) for a in (sh.mass, sh.inertia, sh.radius))
    corner = float(np.sqrt(np.max(1.0 + m * r**2 / j)))  # sqrt(m*/m_eff) of a corner impact
    k_c = float(np.max(np.asarray(scene.params.k_c)))
    beta = float(np.max(np.asarray(scene.params.beta))) if scene.config.damping else 0.0
    zetas = tuple(round(float(z), 9) for z in beta * np.linspace(1.0, corner, _ZETAS))
    dashpot = getattr(solver, "dashpot", "explicit")
    theta = accurate_theta(float(tol), zetas if beta > 0 else (), dashpot)
    limit = float(np.min(np.asarray(stable_step(scene, solver=solver))))
    return min(theta / (corner * k_c), limit)


def step_for(scene: Scene, accuracy: float | str = DEFAULT_ACCURACY, solver=None) -> float:
    """The explicit step (s) for an accuracy request: :func:`accurate_step` at relative
    tolerance `accuracy` in (0, 1), or :func:`~jaxballast.stable_step` for ``"stable"``
    (for the explicit scheme `solver`, default the explicit dashpot)."""
    check_accuracy(accuracy)
    if accuracy == "stable":
        return float(np.min(np.asarray(stable_step(scene, solver=solver))))
    return accurate_step(scene, accuracy, solver)


def check_accuracy(accuracy) -> None:
    """Raise ``ValueError`` naming `accuracy` unless it is a tolerance in (0, 1) or
    ``"stable"`` (before any work: no scene needed)."""
    if isinstance(accuracy, str) and accuracy == "stable":
        return
    number = isinstance(accuracy, (int, float, np.floating)) and not isinstance(accuracy, bool)
    if not (number and 0.0 < accuracy < 1.0):
        raise ValueError(f"accuracy must be a tolerance in (0, 1) or 'stable'; got {accuracy!r}")
