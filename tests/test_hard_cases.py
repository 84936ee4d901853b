"""Hard cases for the integrators (implicit Park, explicit semi-implicit Euler): stiff
contacts, needle-like and non-convex grains, a 1:1000 mass ratio, deep initial overlaps, a
tall column, a base vibrating above the bed's natural frequency, and the degenerate contact
(depth exactly 0, tangential load exactly ``f lambda``). Each run must end with finite
numbers, bounded energy and a result code (never a crash).

Scenes of four grains in three boundary bodies with vertex capacity 12 (and the same
static configuration, moving boundaries on) share one compiled runner per solver (``n`` and
``dt`` traced). Units: m, kg per m thickness, s, J per m.

Notes (limitations found here, in the zone narrow phase, not in the integrators):

- Collinear side edges (equal squares stacked exactly aligned): the upper square's
  bottom-left vertex lies exactly on the lower one's left edge line. Of the zones it is in,
  the shallowest wins, and that is the side edge at depth 0, so the vertex is listed with
  no force; the right vertices are outside by the half-open crossing-number test. The upper
  square sinks into the lower one without resistance (4.4 mm in the vibrated bed before it
  was shifted). :func:`test_aligned_squares_hold_each_other` is a strict xfail for it.
- Near-coincident corners (side edges of neighbours within about the contact depth, e.g.
  10 um in a column of near-squares): once the vertex is nearer the side edge than the
  bottom edge, the shallowest-zone rule gives a sideways normal and the column tips (0.1 rad
  in 50 ms, with either integrator, with or without friction). The column here keeps side
  edges 0.3 mm apart.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import shapely
from helpers import random_convex_polygon, random_nonconvex_polygon, square_on

import jaxballast as jb
from jaxballast import Kin, Park, Status
from jaxballast._dynamics import fresh_loads, kinetic_energy
from jaxballast._forces import friction_force
from jaxballast._narrowphase import pair_hits, to_world

N_GRAINS = 4  # every small scene: four grains, three boundaries, 12 vertices
V_CAP = 12
G = 9.81
HARD = Status.OVERFLOW | Status.NONFINITE


class Peaks(eqx.Module):
    """Extremes over every step of a run: largest kinetic energy `ke` (J), largest
    ``KE + PE - PE_0`` `energy` (J, gravity potential relative to the start), largest centroid
    speed of each grain `speed` ``(grains,)`` (m/s), and whether every state was finite."""

    ke: jax.Array
    energy: jax.Array
    speed: jax.Array
    finite: jax.Array


CONFIG = jb.PhysicsConfig(moving_boundaries=True)  # fixed unless a Motion moves them


def _box_scene(polys, boundaries, density=2600.0, config=CONFIG, motion=None, **params):
    """A scene of grains in the given boundary polygons (capacity ``V_CAP`` vertices; every
    small scene has the same static configuration, so one program per solver serves all)."""
    return jb.make_scene(
        polys, boundaries, density=density, max_vertices=V_CAP, params=jb.Params(**params),
        config=config, motion=motion, allow_overlap=True,
    )  # fmt: skip


def _box(width=0.2, height=0.2, thickness=0.02):
    return jb.box_polygons(width, height, thickness)


def _rect(x0, y0, x1, y1):
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], float)


_square = square_on


def _run(solver, scene, q, v, n, dt):
    """``n`` fixed steps of ``dt`` from ``(q, v)`` at t = 0 (``n``, ``dt`` traced). Returns the
    final :class:`Kin`, the solver state and the :class:`Peaks`."""
    return _run_jit(solver, scene, q, v, jnp.asarray(n), jnp.asarray(dt, q.dtype))


@eqx.filter_jit
def _run_jit(solver, scene, q, v, n, dt):
    y = Kin(q, v, jnp.zeros((), q.dtype))
    state = solver.init(None, jnp.zeros((), q.dtype), dt, y, scene)
    weight = scene.shapes.mass[: scene.n_grains] * scene.params.g

    def body(i, carry):
        y, state, pk = carry
        y, _, _, state, _ = solver.step(None, i * dt, (i + 1) * dt, y, scene, state, False)
        ke = kinetic_energy(scene, y.v)
        energy = ke + jnp.sum(weight * (y.q[:, 1] - q[:, 1]))
        speed = jnp.hypot(y.v[:, 0], y.v[:, 1])
        finite = jnp.all(jnp.isfinite(y.q)) & jnp.all(jnp.isfinite(y.v))
        pk = Peaks(
            jnp.maximum(pk.ke, ke), jnp.maximum(pk.energy, energy),
            jnp.maximum(pk.speed, speed), pk.finite & finite,
        )  # fmt: skip
        return y, state, pk

    zero = jnp.zeros((), q.dtype)
    pk = Peaks(
        zero, jnp.full((), -jnp.inf, q.dtype), jnp.zeros(q.shape[0], q.dtype), jnp.ones((), bool)
    )
    return jax.lax.fori_loop(0, n, body, (y, state, pk))


def _contacts(state):
    """The :class:`ContactState` of a solver state (Park keeps it in ``.contacts``)."""
    return getattr(state, "contacts", state) if not isinstance(state, jb.ContactState) else state


def _reactions(scene, y, state, t):
    """Boundary reactions ``(B, 3)`` (N per m) at the end of a run."""
    return jb.boundary_reactions(scene, jb.State(jnp.asarray(t, float), y.q, y.v, _contacts(state)))


def _weights(scene):
    return np.asarray(scene.shapes.mass[: scene.n_grains]) * G


def _assert_clean(y, pk):
    assert bool(pk.finite), "non-finite state"
    assert int(y.status) & HARD == 0, int(y.status)


def _solver_and_step(kind: str, scene):
    """Semi-implicit Euler at ``jb.stable_step`` (``kind == "explicit"``) or Park at 1e-4 s."""
    if kind == "explicit":
        return jb.SemiImplicitEuler(), float(jb.stable_step(scene.params, scene.shapes, 4))
    return Park(), 1e-4


# --- 1. stiff contacts ---------------------------------------------------------------------


def _stiff_grains(seed):
    """Four random convex grains (at most 4 cm across) side by side, 1 mm above the floor."""
    rng = np.random.default_rng(seed)
    polys = []
    for x in (0.028, 0.076, 0.124, 0.172):
        p = random_convex_polygon(rng, n_points=8, scale=0.02)
        p = (p - p.mean(0)) * min(1.0, 0.04 / np.ptp(p[:, 0])) + np.array([x, 0.0])
        polys.append(p - np.array([0.0, p[:, 1].min() - 0.001]))
    shp = [shapely.Polygon(p) for p in polys]
    others = lambda i: shp[i + 1 :] + [shapely.Polygon(b) for b in _box()]
    assert all(not a.intersects(b) for i, a in enumerate(shp) for b in others(i))
    return polys


@pytest.mark.optimized
@pytest.mark.parametrize("seed", [3, 7])
def test_stiff_contacts_park_bounded_explicit_diverges(seed):
    """k_c = 20000 rad/s (ten times the default), h k_c = 0.7, about four times the explicit
    stable step; four random grains dropped 1 mm. Reference energy ``E_d = sum m g 4 cm``
    (more than the drop and any toppling can release). Semi-implicit Euler creates energy:
    its ``KE + PE - PE_0`` exceeds 100 E_d (measured 2.5e3 and 7.6e4 E_d) or goes non-finite
    (then the status says so). Park stays finite, ``KE + PE - PE_0 <= 1e-9 E_d`` at every step
    (measured -1e-16: never above the start), its kinetic energy stays below E_d (measured
    0.13 and 0.09 E_d) and after 0.2 s the grains rest in the box: KE below 1e-12 E_d
    (measured 1e-24; grains rocking on a round side need longer, hence these seeds).
    Relative bounds with wide margins, so the test does not hinge on round-off (the
    k_c = 20000 test in test_park.py asserts an absolute 1e-8 J after 0.1 s)."""
    k_c = 20000.0
    scene, q0 = _box_scene(_stiff_grains(seed), _box(), k_c=k_c)
    dt = 0.7 / k_c
    assert dt > 3.0 * float(jb.stable_step(scene.params, scene.shapes, N_GRAINS))
    e_d = float(np.sum(_weights(scene))) * 0.04
    v0 = jnp.zeros_like(q0)
    y, _, pk = _run(jb.SemiImplicitEuler(), scene, q0, v0, int(0.1 / dt), dt)
    finite = bool(pk.finite)
    assert finite == (int(y.status) & Status.NONFINITE == 0)
    assert not finite or float(pk.energy) > 100 * e_d, float(pk.energy) / e_d

    n = int(0.2 / dt)
    y, state, pk = _run(Park(), scene, q0, v0, n, dt)
    _assert_clean(y, pk)
    ke_end = float(kinetic_energy(scene, y.v))
    print(f"stiff seed {seed}: peak KE/E_d {float(pk.ke) / e_d:.3g}, "
          f"peak energy/E_d {float(pk.energy) / e_d:.3g}, end KE/E_d {ke_end / e_d:.3g}, "
          f"failed {int(state.failed)}/{n}")  # fmt: skip
    assert float(pk.energy) <= 1e-9 * e_d
    assert float(pk.ke) < e_d
    assert ke_end < 1e-12 * e_d
    q = np.asarray(y.q)
    assert np.all((q[:, 0] > 0) & (q[:, 0] < 0.2) & (q[:, 1] > 0) & (q[:, 1] < 0.04))
    assert int(state.failed) <= 0.01 * n


# --- 2. needle-like and non-convex grains ----------------------------------------------------


def _turned(p, phi, centre):
    c, s = np.cos(phi), np.sin(phi)
    p = np.asarray(p, float)
    return (p - p.mean(0)) @ np.array([[c, s], [-s, c]]) + np.asarray(centre)


def _needles_and_stars(seed=0):
    """Two needles (a 5-degree triangle 8 cm long and a 6 mm x 8 cm rhombus, sharp ends cut
    by :func:`jb.chamfer` at 70 degrees) turned 25 and -40 degrees, and two non-convex
    star-shaped grains (6 vertices before chamfering), 1 to 6 cm above the floor."""
    rng = np.random.default_rng(seed)
    tri = np.array([[0.0, -0.0035], [0.08, 0.0], [0.0, 0.0035]])
    rhombus = np.array([[-0.04, 0.0], [0.0, -0.003], [0.04, 0.0], [0.0, 0.003]])
    stars = [random_nonconvex_polygon(rng, n=6, scale=0.02) for _ in range(2)]
    raw = [(tri, 0.45, (0.06, 0.05)), (rhombus, -0.7, (0.15, 0.05)),
           (stars[0], 0.0, (0.05, 0.015)), (stars[1], 0.0, (0.14, 0.1))]  # fmt: skip
    polys = [jb.chamfer(_turned(p, phi, c)) for p, phi, c in raw]
    for p in polys:
        p[:, 1] += 0.001 - min(0.0, p[:, 1].min())
    shp = [shapely.Polygon(p) for p in polys]
    others = lambda i: shp[i + 1 :] + [shapely.Polygon(b) for b in _box()]
    assert all(not a.intersects(b) for i, a in enumerate(shp) for b in others(i))
    assert all(len(p) <= V_CAP for p in polys)
    return polys


@pytest.mark.optimized
def test_needles_and_nonconvex_grains_energy_bounded():
    """Needles (tip angle 5 degrees before chamfering, so the sliver ends are about a
    millimetre wide) and non-convex grains dropped into the box with Park (default k_c,
    h = 1e-4 s, 0.3 s): every state finite, no hard status bit, and the energy never grows:
    ``KE(t) + PE(t) - PE(0) <= 1e-3 E_d`` at every step with ``E_d = sum m g 1 cm`` (measured
    -1e-15 E_d: never above the start; peak KE 2 E_d), the grains end nearly at rest (KE
    below 1e-4 E_d; measured 5e-24) inside the box."""
    polys = _needles_and_stars()
    scene, q0 = _box_scene(polys, _box())
    n, dt = 3000, 1e-4
    y, state, pk = _run(Park(), scene, q0, jnp.zeros_like(q0), n, dt)
    _assert_clean(y, pk)
    e_d = float(np.sum(_weights(scene))) * 0.01
    ke_end = float(kinetic_energy(scene, y.v))
    print(f"needles: peak energy/E_d {float(pk.energy) / e_d:.3g}, peak KE/E_d "
          f"{float(pk.ke) / e_d:.3g}, end KE/E_d {ke_end / e_d:.3g}, "
          f"failed {int(state.failed)}/{n}")  # fmt: skip
    assert float(pk.energy) <= 1e-3 * e_d
    assert float(pk.ke) > 0.1 * e_d  # they did fall
    assert ke_end < 1e-4 * e_d
    q = np.asarray(y.q)
    assert np.all((q[:, 0] > 0) & (q[:, 0] < 0.2) & (q[:, 1] > 0) & (q[:, 1] < 0.05))


# --- 3. mass ratio 1:1000 --------------------------------------------------------------------

RATIO = 1000.0  # block mass / mass of each light grain


def _block_on_light_grains():
    """Three light 2 cm squares on the floor (x = 3, 10, 17 cm) under a 17 x 2 cm block
    whose density makes its mass ``RATIO`` times each square's, all touching (depth 0)."""
    lights = [_square(x, 0.0, 0.02) for x in (0.03, 0.1, 0.17)]
    block = _rect(0.015, 0.02, 0.185, 0.04)
    dens = 2600.0 * RATIO * 0.02**2 / (0.17 * 0.02)
    density = [2600.0] * 3 + [dens] + [1.0] * 3
    return _box_scene([*lights, block], _box(), density=density)


@pytest.mark.optimized
def test_mass_ratio_light_grains_under_heavy_block():
    """Three light grains carry a block 1000 times heavier. Every contact's stiffness is
    ``m* k_c^2`` with ``m*`` about the light mass m, so the static depths are
    ``(M/3 + m) g / (2 m k_c^2) = 0.41 mm`` at the floor and ``M g / (6 m k_c^2) = 0.41 mm``
    under the block (sag s = 0.82 mm), below the 2.8 mm zone depth of a light square.
    Released touching (depth 0), the block oscillates on the soft light grains with
    ``omega = k_c sqrt(3 m/M) = 110 rad/s`` and damping ratio ``beta sqrt(3 m/M) = 0.05``
    (1.5 s to decay to 1e-3): Park at h = 1e-3 s (h k_c = 2; the light grains' own modes,
    ``omega ~ 2 k_c``, are stiff and damped by the method). Speed bounds: the block at most
    ``omega s = 0.090 m/s`` (undamped, released at amplitude s), the light grains half of it
    (their centres move half the block's sag), 0.045 m/s; measured 0.083 and 0.042. Asserted:
    finite, no hard status bit, those speed bounds, the base reaction equal to the total
    weight to 1e-3 (measured 3.7e-4), no wall load, the light grains in place."""
    scene, q0 = _block_on_light_grains()
    m = np.asarray(scene.shapes.mass[:4])
    assert m[3] / m[0] == pytest.approx(RATIO, rel=1e-12)
    n, dt = 1500, 1e-3
    y, state, pk = _run(Park(), scene, q0, jnp.zeros_like(q0), n, dt)
    _assert_clean(y, pk)
    react = np.asarray(_reactions(scene, y, state, n * dt))
    w = float(np.sum(_weights(scene)))
    speed = np.asarray(pk.speed)
    print(
        f"mass ratio: base Fy/W {react[0, 1] / w:.6f}, walls {react[1:, :2].ravel() / w}, "
        f"peak speeds {speed}, failed {int(state.failed)}/{n}, end v {np.asarray(y.v)}"
    )
    assert react[0, 1] == pytest.approx(-w, rel=1e-3)
    omega = 2000.0 * np.sqrt(3.0 / RATIO)
    sag = 2.0 * (RATIO / 3.0 + 1.0) * G / (2.0 * 2000.0**2)
    assert speed[3] < omega * sag and np.all(speed[:3] < 0.5 * omega * sag), speed
    assert np.all(react[1:, :2] == 0.0)
    q = np.asarray(y.q)
    np.testing.assert_allclose(q[:3, 0], [0.03, 0.1, 0.17], atol=2e-3)


# --- 4. release from deep overlaps -----------------------------------------------------------

DELTA0 = 0.003  # initial overlap (m); the zone depths involved are 6.7 mm (floor), 7.1 mm


def _overlapping():
    """Grains pressed ``DELTA0`` into what they touch: a 5 cm square into the floor with a
    3 cm square pressed into its top (two vertex contacts each), a 3 cm square turned 45
    degrees on one corner, a 2 cm square flat. Returns the scene, q0, and the vertex-contact
    list ``(a, b, n_vertices)`` (b = 4 is the floor)."""
    d = DELTA0
    h = 0.015 * np.sqrt(2.0)
    diamond = np.array([[0.13, -d], [0.13 + h, h - d], [0.13, 2 * h - d], [0.13 - h, h - d]])
    polys = [_square(0.05, -d, 0.05), _square(0.05, 0.05 - 2 * d, 0.03), diamond,
             _square(0.18, -d, 0.02)]  # fmt: skip
    scene, q0 = _box_scene(polys, _box())
    return scene, q0, ((0, 4, 2), (1, 0, 2), (2, 4, 1), (3, 4, 2))


def _elastic_energy(scene, pairs, depth):
    """``sum n c Delta^2 / 2`` with ``c = m* k_c^2`` (J per m)."""
    inv = np.asarray(scene.shapes.inv_mass)
    k_c = float(scene.params.k_c)
    return sum(n * 0.5 * k_c**2 * depth**2 / (inv[a] + inv[b]) for a, b, n in pairs)


@pytest.mark.parametrize("kind", ["explicit", "park"])
def test_release_from_deep_overlap(kind):
    r"""Grains released from rest at overlaps ``Delta0 = 3 mm`` (0.45 of the smallest zone
    depth involved, but 1200 times the static depth ``g / (2 k_c^2)``) separate without
    exploding.

    Bound: with the clipped law ``lambda = max(0, c Delta + mu dDelta)`` the contact power
    ``-lambda dDelta`` on the bodies is at most ``-c Delta dDelta`` (when separating,
    ``lambda <= c Delta``; when closing, ``lambda >= c Delta``), and the stick springs and
    slip only store or dissipate, so ``KE + PE + sum c Delta^2 / 2`` never grows:
    ``KE(t) + PE(t) - PE(0) <= E_el = sum_contacts c Delta0^2 / 2``, ``c = m* k_c^2``. One
    undamped contact alone gives the relative speed ``k_c Delta0`` and a body of mass m
    ``k_c Delta0 sqrt(m*/m)``; for the whole set, grain i's centroid speed obeys
    ``m_i v_i^2 / 2 <= E_el + sum_j m_j g Delta0`` (its fall back after the release is less
    than the overlap). Asserted for semi-implicit Euler at ``jb.stable_step`` and Park at
    ``h k_c = 0.2``: finite, no hard status bit, the energy inequality with 2 % slack
    (measured: 15-16 % of ``E_el`` becomes kinetic energy, the dashpot of the clipped law
    cannot pull and lets the grains go, so they fly up to 0.3-0.9 m: the model, not the
    integrator; one mass released by the clipped law at beta = 0.9, integrated finely, keeps
    15.5 % of ``c Delta0^2 / 2`` with one contact and 9.7 % with two), every grain's peak
    speed below its bound (measured 0.10-0.28 of it), and after 50 ms every overlap is
    gone and the grains moved straight up (the placement is symmetric: x and phi unchanged
    to 1e-6)."""
    scene, q0, pairs = _overlapping()
    zone = np.asarray(scene.shapes.depth)
    assert DELTA0 < 0.5 * min(zone[4].max(), zone[0].max())
    e_el = _elastic_energy(scene, pairs, DELTA0)
    m = np.asarray(scene.shapes.mass[:4])
    bound = np.sqrt(2.0 * (e_el + np.sum(m) * G * DELTA0) / m)
    solver, dt = _solver_and_step(kind, scene)
    n = int(0.05 / dt)
    y, state, pk = _run(solver, scene, q0, jnp.zeros_like(q0), n, dt)
    _assert_clean(y, pk)
    speed = np.asarray(pk.speed)
    cf = jb.contacts_of(scene, jb.State(jnp.asarray(n * dt), y.q, y.v, _contacts(state)))
    deepest = float(jnp.max(jnp.where(cf.mask, cf.depth, 0.0)))
    ke_end = float(kinetic_energy(scene, y.v))
    print(f"overlap {kind}: dt {dt:.3g}, peak energy/E_el {float(pk.energy) / e_el:.4f}, "
          f"speed/bound {speed / bound}, end KE/E_el {ke_end / e_el:.3g}, deepest/Delta0 "
          f"{deepest / DELTA0:.3g}, q {np.asarray(y.q)}")  # fmt: skip
    assert float(pk.energy) <= 1.02 * e_el
    assert np.all(speed < bound), speed / bound
    assert deepest == 0.0 and int(jnp.sum(cf.mask)) == 0
    q = np.asarray(y.q)
    assert np.all(q[:, 1] > np.asarray(q0)[:, 1] + DELTA0)
    np.testing.assert_allclose(q[:, 0], np.asarray(q0)[:, 0], atol=1e-6)
    np.testing.assert_allclose(q[:, 2], 0.0, atol=1e-6)


# --- 5. a tall column ------------------------------------------------------------------------

N_COLUMN = 30


def _column(seed=1):
    """``N_COLUMN`` near-square rectangles (sides 19-21 mm) stacked touching (depth 0), centres
    within 0.5 mm of the axis of a box 26 mm wide and 0.7 m tall. Neighbours' side edges are
    kept at least 0.3 mm apart: two corners closer than the contact depths make the
    shallowest-zone rule pick the side edge for a vertex pressed into the other body's
    bottom, a sideways normal that tips the column (see the module notes)."""
    rng = np.random.default_rng(seed)
    polys, y, last = [], 0.0, None
    while len(polys) < N_COLUMN:
        w, h = rng.uniform(0.019, 0.021, 2)
        x = 0.013 + rng.uniform(-5e-4, 5e-4)
        sides = np.array([x - 0.5 * w, x + 0.5 * w])
        if last is not None and np.min(np.abs(sides - last)) < 3e-4:
            continue
        polys.append(_rect(sides[0], y, sides[1], y + h))
        y, last = y + h, sides
    scene, q0 = jb.make_scene(polys, jb.box_polygons(0.026, 0.7, 0.02))
    return scene, q0.at[:, 1].add(-_static_sink(scene))


def _static_sink(scene):
    """How far each grain of the column sinks at rest (m) with no rotation: interface k
    (k = 0 the floor) carries the weight above it on two vertex contacts of stiffness
    ``c_k = m*_k k_c^2``, so it closes by ``L_k / (2 c_k)``; grain k sinks by the sum up to k."""
    m = np.asarray(scene.shapes.mass[: scene.n_grains])
    load = np.cumsum(m[::-1])[::-1] * G
    m_star = np.concatenate([[m[0]], m[1:] * m[:-1] / (m[1:] + m[:-1])])
    return np.cumsum(load / (2.0 * m_star * float(scene.params.k_c) ** 2))


@pytest.mark.slow  # the base reaction of a stack is checked by the aligned-stack test
def test_tall_column_base_carries_the_weight():
    """30 near-squares in a narrow box with stick-slip friction, placed at the static
    overlaps of a column without rotation (:func:`_static_sink`; 0.4 mm in all). Released
    touching instead, the column rings for long: its lowest mode (interface stiffness
    ``m k_c^2``) has ``omega_1 = 2 k_c sin(pi / (2 (2 N + 1))) = 103 rad/s`` and damping ratio
    ``beta omega_1 / k_c = 0.05``, and the measured base load was still 10 % off after 1 s.
    Park at h = 2.5e-4 s (h k_c = 0.5; at h k_c = 1 the block iteration fails on most steps
    of this strongly coupled chain) for 0.25 s: finite, no hard status bit, no Newton
    failure, base reaction equal to the total weight to 1e-3 (measured 2.2e-4), no load on
    the walls (the grains never touch them) and tilts below 0.01 rad (measured 1.2e-3: the
    slow rocking of the column towards its static lean)."""
    scene, q0 = _column()
    n, dt = 1000, 2.5e-4
    y, state, pk = _run(Park(), scene, q0, jnp.zeros_like(q0), n, dt)
    _assert_clean(y, pk)
    react = np.asarray(_reactions(scene, y, state, n * dt))
    w = float(np.sum(_weights(scene)))
    print(f"column: base/W {-react[0, 1] / w:.6f}, walls/W {react[1:, :2].ravel() / w}, "
          f"failed {int(state.failed)}/{n}, iters {int(state.total_iters) / n:.2f}/step, "
          f"end KE {float(kinetic_energy(scene, y.v)):.3g}")  # fmt: skip
    assert -react[0, 1] == pytest.approx(w, rel=1e-3)
    assert np.all(react[1:] == 0.0)
    assert np.max(np.abs(np.asarray(y.q[:, 2]))) < 0.01
    assert int(state.failed) == 0


# --- 6. a base vibrating above the bed's natural frequency -----------------------------------

NU = 800.0  # Hz
AMP = 1e-5  # m, vertical


def _vibrated_bed():
    """Two layers of two 4 cm squares on a base vibrating vertically (``AMP``, ``NU``), the
    top layer shifted 1 cm (stacked squares with collinear sides fall into each other:
    see :func:`test_aligned_squares_hold_each_other`)."""
    polys = [_square(x + 0.25 * y, y, 0.04) for y in (0.0, 0.04) for x in (0.05, 0.15)]
    scene, _ = _box_scene(polys, _box())
    amp = np.zeros((3, 3))
    amp[0, 1] = AMP
    motion = jb.Motion(scene.motion.pose0, amp, np.full(3, NU))
    return _box_scene(polys, _box(), motion=motion)


@pytest.mark.parametrize("kind", ["explicit", "park"])
def test_base_vibration_above_natural_frequency(kind):
    """Bed natural frequencies: two layers of equal squares on springs ``2 c = 2 m k_c^2``
    (two vertex contacts per interface) have ``omega = sqrt(2) k_c (sqrt(5) -+ 1) / 2``, i.e.
    278 Hz and 728 Hz; the base moves at 800 Hz, above both, amplitude 10 um (peak speed
    ``V = A 2 pi nu = 0.050 m/s``, peak acceleration 26 g: the bed hops). Estimate: with the
    contacts' restitution ``e = exp(-pi beta / sqrt(1 - beta^2)) = 0.0015`` a grain hit by
    the base leaves at most at ``V (1 + e) / (1 - e) < 2 V``, and equal masses in nearly
    plastic impacts do not amplify speeds up the bed, so ``KE <= M (2 V)^2 / 2`` (rotation
    included: flat squares hardly spin). 30 ms (24 periods), semi-implicit Euler at
    ``jb.stable_step`` and Park at h = 1e-4 s (12.5 steps per period): finite, no hard status
    bit, peak KE below the estimate and above 1 % of it (measured 0.17 of it with peak grain
    speeds 1.13 V explicit, 0.029 and 0.47 V with Park: at 12.5 steps per period Park's
    numerical damping cuts the forced response), grains within 5 mm of where they
    started."""
    scene, q0 = _vibrated_bed()
    v_peak = AMP * 2 * np.pi * NU
    m_total = float(np.sum(scene.shapes.mass[:4]))
    bound = 0.5 * m_total * (2 * v_peak) ** 2
    solver, dt = _solver_and_step(kind, scene)
    n = int(0.03 / dt)
    y, state, pk = _run(solver, scene, q0, jnp.zeros_like(q0), n, dt)
    _assert_clean(y, pk)
    print(f"vibration {kind}: peak KE/bound {float(pk.ke) / bound:.3g}, peak speed/V "
          f"{np.asarray(pk.speed) / v_peak}, end q {np.asarray(y.q - q0)}")  # fmt: skip
    assert float(pk.ke) < bound
    assert float(pk.ke) > 0.01 * bound  # the base did shake the bed
    q = np.asarray(y.q)
    assert np.all(np.abs(q - np.asarray(q0))[:, :2] < 0.005)


# --- 7. a vertex exactly on an edge, a tangential load exactly f lambda ----------------------

THETA = float(np.arctan(0.6))  # the friction angle of f = 0.6


def _exact_scene():
    """Two 1/16 m squares standing exactly on the floor (dyadic coordinates, so every vertex
    and edge is exact in float64 and the bottom vertices have depth exactly 0), and a 3 cm
    square resting on an incline at the friction angle ``atan(0.6)`` (its bottom face on
    the incline's top face), with a fourth grain free above the floor. Boundaries: floor,
    left wall, incline."""
    s = 0.0625
    floor = _rect(-0.03125, -0.03125, 0.5, 0.0)
    wall = _rect(-0.03125, 0.0, 0.0, 0.25)
    c, sn = np.cos(THETA), np.sin(THETA)
    turn = np.array([[c, -sn], [sn, c]])
    incline = _rect(-0.1, -0.02, 0.1, 0.0) @ turn.T + np.array([0.35, 0.15])
    block = _rect(-0.015, 0.0, 0.015, 0.03) @ turn.T + np.array([0.35, 0.15])
    grains = [_rect(0.03125, 0.0, 0.03125 + s, s), _rect(0.125, 0.0, 0.125 + s, s), block,
              _square(0.22, 0.02, 0.03)]  # fmt: skip
    return _box_scene(grains, [floor, wall, incline])


@eqx.filter_jit
def _floor_hits(scene, q):
    """Narrow-phase hits ``(2, 2, V)`` of the two exact squares against the floor."""
    world = to_world(scene.shapes, jnp.concatenate([q, scene.motion.pose0]))
    idx = jnp.array([[0, N_GRAINS], [1, N_GRAINS]])
    return pair_hits(world, idx, jnp.ones(2, bool), scene.config)


def test_vertex_exactly_on_an_edge_is_consistent_and_differentiable():
    """Depth exactly 0 (squares standing on the floor, exact in float64) and a tangential load
    exactly ``f lambda`` (a block on an incline at the friction angle): the narrow phase
    treats the two bottom vertices of each square alike (depth exactly 0: no force), the
    loads and their Jacobian in q are finite, a Park run is finite, the squares sink
    symmetrically (both bottom vertices listed with equal forces, together the weight to
    1 %) and the block stays nearly at rest on the incline (peak speed 1.5 mm/s: it creeps
    at the switch). The run's ``jax.jvp``: :func:`test_park_run_jvp_at_the_switches`."""
    scene, q0 = _exact_scene()
    hits = _floor_hits(scene, q0)
    active, depth = np.asarray(hits.active), np.asarray(hits.depth)
    assert np.all(depth == 0.0)
    bottom = active[:, 0, :2]  # vertices 0 and 1 of each square are its bottom corners
    assert np.all(bottom == bottom[:, :1]), active[:, 0]  # both bottom vertices alike
    state = jb.initial_state(scene, q0)
    cs = state.contacts
    load = lambda q: fresh_loads(scene, 0.0, q, jnp.zeros_like(q), cs, jnp.asarray(1e-4))[0]
    f0 = np.asarray(eqx.filter_jit(load)(q0))
    jac = np.asarray(eqx.filter_jit(jax.jacfwd(load))(q0))
    assert np.all(np.isfinite(f0)) and np.all(np.isfinite(jac))
    np.testing.assert_allclose(f0[:2, 1], -_weights(scene)[:2], rtol=1e-12)  # no force yet

    n, dt = 300, 1e-4
    y, state, pk = _run(Park(), scene, q0, jnp.zeros_like(q0), n, dt)
    _assert_clean(y, pk)
    cf = jb.contacts_of(scene, jb.State(jnp.asarray(n * dt), y.q, y.v, _contacts(state)))
    mask = np.asarray(cf.mask)
    a, b = np.asarray(cf.body_a)[mask], np.asarray(cf.body_b)[mask]
    lam = np.asarray(cf.normal_force)[mask]
    for i in (0, 1):
        on_floor = lam[(a == i) & (b == N_GRAINS)]
        assert len(on_floor) == 2, (a, b)
        assert on_floor[0] == pytest.approx(on_floor[1], rel=1e-6)
        assert np.sum(on_floor) == pytest.approx(_weights(scene)[i], rel=1e-2)
    speed = np.asarray(pk.speed)
    print(f"exact: block peak speed {speed[2]:.3g} m/s, end speed "
          f"{float(jnp.hypot(y.v[2, 0], y.v[2, 1])):.3g}")  # fmt: skip
    assert speed[2] < 0.01


@pytest.mark.slow
def test_park_run_jvp_at_the_switches():
    """Forward-mode derivative (``jax.jvp`` through the Newton while-loop) of 100 Park steps
    of :func:`_exact_scene` (depth exactly 0 at the start, a tangential load exactly
    ``f lambda`` on the incline) in k_c and f: finite and not all zero. Slow: its own
    compile (about 20 s)."""
    scene, q0 = _exact_scene()

    def final(k_c, f):
        sc = scene.with_params(k_c=k_c, friction=f)
        return _run(Park(), sc, q0, jnp.zeros_like(q0), 100, 1e-4)[0].q

    one = jnp.ones(())
    jvp = eqx.filter_jit(lambda k_c, f: jax.jvp(final, (k_c, f), (one, one)))
    primal, tangent = jvp(jnp.asarray(2000.0), jnp.asarray(0.6))
    assert np.all(np.isfinite(np.asarray(primal))) and np.all(np.isfinite(np.asarray(tangent)))
    assert np.max(np.abs(np.asarray(tangent))) > 0.0


def test_friction_law_at_the_stick_slip_switch():
    """``v_t = 0`` and the trial force exactly the cap ``f lambda`` (exact numbers: m* = 1,
    k_c = 2, kappa_t = 0.5 so k_t = 2, f = 0.5, lambda = 4, xi = -1): the law sticks with
    ``F_t = f lambda``, and its derivatives in lambda, v_t and xi are finite."""
    params = jb.Params(k_c=2.0, kappa_t=0.5, friction=0.5)
    config = jb.PhysicsConfig()

    def law(x):
        lam, v_t, xi = x
        return jnp.stack(friction_force(lam, v_t, xi, 1.0, 1e-3, params, config))

    x = jnp.array([4.0, 0.0, -1.0])
    f_t, xi = np.asarray(jax.jit(law)(x))
    assert f_t == 2.0 and xi == -1.0
    jac = np.asarray(jax.jit(jax.jacfwd(law))(x))
    grad = np.asarray(jax.jit(jax.grad(lambda x: law(x)[0]))(x))
    assert np.all(np.isfinite(jac)) and np.all(np.isfinite(grad)), jac


@eqx.filter_jit
def _hits_jit(scene, q):
    """Hits of body 1's vertices in body 0 (and back), ``(1, 2, V)``."""
    return pair_hits(
        to_world(scene.shapes, q), jnp.array([[1, 0]]), jnp.ones(1, bool), scene.config
    )


def _stack(x, w, h, n, offsets=None, turn=0):
    """``n`` w x h rectangles stacked on y = 0 at centre x, touching exactly, each shifted
    sideways by ``offsets[i]`` (m), with its vertex list started ``turn + i`` places on."""
    out = []
    for i in range(n):
        dx = 0.0 if offsets is None else offsets[i]
        r = _rect(x - w / 2 + dx, i * h, x + w / 2 + dx, (i + 1) * h)
        out.append(np.roll(r, turn + i, axis=0))
    return out


def _rest(polys, boundaries):
    """0.15 s (β = 0.9) from touching at rest: the solve ends clean with every grain still
    at rest where it started (x within 1 um, angle within 1e-5 rad; sinking is the test's
    to check). Returns the scene, the start poses, the solution and the final poses."""
    scene, q0 = jb.make_scene(polys, boundaries, allow_overlap=True)
    sol = jb.solve(scene, jb.initial_state(scene, q0), 0.15, 5e-5)
    assert int(sol.status) == 0, jb.Status.of(sol.status).describe()
    q, v = np.asarray(sol.final.q), np.asarray(sol.final.v)
    assert np.max(np.abs(v[:, :2])) < 1e-4 and np.max(np.abs(v[:, 2])) < 1e-3, v
    np.testing.assert_allclose(q[:, 0], np.asarray(q0)[:, 0], rtol=0, atol=1e-6)
    np.testing.assert_allclose(q[:, 2], np.asarray(q0)[:, 2], rtol=0, atol=1e-5)
    return scene, q0, sol, q


def test_aligned_stacks_stay_at_rest_on_the_weight():
    """Stacks with collinear side faces (10 squares; 5 lying rectangles; 4 standing ones
    shifted sideways by 0.1-3 um, less than and more than their static overlap; 2 squares
    listed from another vertex) start touching at rest: after 0.15 s (β = 0.9) every grain
    is still at rest where it was, sunk by about the static overlap (``n g / (2 k_c^2)``
    per layer below it), and the floor carries the total weight. (Before the exit rule, the
    corners of an aligned overlap were found behind the side faces at depth 0 and a stack
    sank through itself.)"""
    polys = (
        _stack(0.1, 0.04, 0.04, 10)
        + _stack(0.3, 0.06, 0.03, 5, turn=1)
        + _stack(0.45, 0.02, 0.05, 4, offsets=[0.0, 1e-7, -3e-6, 2e-6])
        + _stack(0.6, 0.04, 0.04, 2, turn=3)
    )
    floor = [_rect(-0.1, -0.05, 0.8, 0.0)]
    scene, q0, sol, q = _rest(polys, floor)
    # static overlaps: two contacts per interface, c = m* k_c^2 (m* = m/2 between equal
    # grains, m on the floor): the floor sinks n g / (2 k_c^2), the interface above grain
    # j - 1 carries n - j grains and sinks (n - j) g / k_c^2
    g_k2 = 9.81 / float(scene.params.k_c) ** 2
    expected = [g_k2 * (n / 2 + sum(n - j for j in range(1, i + 1)))
                for n in (10, 5, 4, 2) for i in range(n)]  # fmt: skip
    np.testing.assert_allclose(np.asarray(q0)[:, 1] - q[:, 1], expected, rtol=0.02)
    reaction = np.asarray(jb.metrics.boundary_reactions(scene, sol.final))
    weight = float(np.sum(np.asarray(scene.shapes.mass[: scene.n_grains]))) * 9.81
    assert -reaction[0, 1] == pytest.approx(weight, rel=1e-3)  # the force on the floor


def _triangle(x0, y0, w, h):
    """A triangle with its base ``[x0, x0 + w]`` on ``y = y0`` and apex ``h`` above (CCW;
    ``h < 0``: the apex below, an inverted triangle)."""
    tri = np.array([[x0, y0], [x0 + w, y0], [x0 + w / 2, y0 + h]], float)
    return tri if h > 0 else tri[::-1]


def test_sharp_cornered_faces_stay_at_rest_face_to_face():
    """Upright triangles (60 degree corners) on inverted ones of the same width, corners
    coinciding or offset by less than the wedge the static overlap opens at a sharp corner
    (0, +-30 nm): once they sink by any amount, neither body has a vertex inside the other
    (the overlap's ends are edge crossings). Each grain rests on the two contacts at the ends
    of the overlap at the analytic static depth ``g / (2 k_c^2)``, and the supports carry the
    weight. (Before vertices behind a facing edge past a sharp corner were held, these fell
    through their supports.)"""
    w, h = 0.04, 0.04 * np.sqrt(3) / 2
    offsets = (0.0, 3e-8, -3e-8)
    polys = [_triangle(0.1 * i + dx, 0.0, w, h) for i, dx in enumerate(offsets)]
    supports = [_triangle(0.1 * i, 0.0, w, -h) for i in range(len(offsets))]
    scene, q0, sol, q = _rest(polys, supports)
    sink = 9.81 / (2.0 * float(scene.params.k_c) ** 2)
    np.testing.assert_allclose(np.asarray(q0)[:, 1] - q[:, 1], sink, rtol=0.02)
    reaction = np.asarray(jb.metrics.boundary_reactions(scene, sol.final))
    weight = np.asarray(scene.shapes.mass[: scene.n_grains]) * 9.81
    np.testing.assert_allclose(-reaction[:, 1], weight, rtol=1e-3)
