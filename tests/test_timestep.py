"""The step chosen for accuracy (jaxballast/_timestep.py): the closed-form restitution, the
one-contact model of the explicit scheme, and the simulator's impacts and bounces at
``jb.accurate_step`` against the closed form and energy conservation. Float64; m, s."""

import math

import jax.numpy as jnp
import numpy as np
import pytest

import jaxballast as jb
from jaxballast._timestep import (
    accurate_theta,
    discrete_restitution,
    impact_error,
    restitution,
    step_for,
)
from jaxballast.scenes import fill

pytestmark = pytest.mark.optimized  # its accuracy runs are long (see conftest.py)

FLOOR = [np.array([[-0.5, -0.1], [0.5, -0.1], [0.5, 0.0], [-0.5, 0.0]])]
SIDE = 0.04  # m
V_IN = 0.1  # m/s


def test_closed_form_restitution_matches_the_table_and_is_continuous():
    """The clipped law's restitution at the tabulated damping ratios, and no jump where its
    closed form changes branch (zeta = 1/sqrt(2) and 1)."""
    table = {0.1: 0.744, 0.3: 0.451, 0.5: 0.298, 0.7: 0.210, 0.9: 0.155, 1.2: 0.105}
    for zeta, e in table.items():
        assert restitution(zeta) == pytest.approx(e, abs=6e-4)
    assert restitution(0.0) == 1.0
    for z in (1.0 / math.sqrt(2.0), 1.0):
        assert restitution(z - 1e-9) == pytest.approx(restitution(z + 1e-9), rel=1e-6)
        assert restitution(z) == pytest.approx(restitution(z + 1e-9), rel=1e-6)


def test_the_one_contact_model_converges_to_the_closed_form():
    """At theta = h omega -> 0 the explicit scheme's restitution tends to the closed form
    (first order: the error at theta = 0.01 is about a tenth of that at 0.1)."""
    phases = (np.arange(8) + 0.5) / 8
    for zeta in (0.0, 0.5, 0.9, 1.4):
        errs = [abs(np.mean(discrete_restitution(t, zeta, phases)) / restitution(zeta) - 1)
                for t in (0.1, 0.01)]  # fmt: skip
        assert errs[1] < 2e-2 * max(zeta, 0.1) and errs[1] < 0.2 * errs[0] + 1e-6, (zeta, errs)


@pytest.mark.parametrize("tol", [0.1, 0.02])
def test_accurate_theta_is_the_largest_meeting_the_tolerance(tol):
    zetas = (0.9, 1.2, 1.5)
    theta = accurate_theta(tol, zetas)
    assert impact_error(theta, zetas) <= tol
    assert impact_error(1.1 * theta, zetas) > tol  # not much larger would do
    assert theta < 2.0 * (math.sqrt(1 + 1.5**2) - 1.5)  # below the stability limit


def _impact_scene(beta, corner):
    config = jb.PhysicsConfig(friction="none", gravity=False)
    c, s = (np.cos(np.pi / 4), np.sin(np.pi / 4)) if corner else (1.0, 0.0)
    sq = 0.5 * SIDE * np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], float)
    sq = sq @ np.array([[c, s], [-s, c]])
    sq = sq - np.array([0.0, sq[:, 1].min() - 1e-4])  # 0.1 mm above the floor
    return jb.make_scene([sq], FLOOR, params=jb.Params(beta=beta), config=config)


def _restitution_in_the_simulator(beta, corner, dt):
    scene, q0 = _impact_scene(beta, corner)
    v0 = jnp.zeros_like(q0).at[0, 1].set(-V_IN)
    t_end = 1e-4 / V_IN + 12.0 / float(scene.params.k_c)
    # one max_steps for every dt here: one program
    sol = jb.solve(scene, jb.initial_state(scene, q0, v0), t_end, dt, max_steps=8192)
    assert int(sol.status) == 0
    return float(sol.final.v[0, 1]) / V_IN


@pytest.mark.parametrize("corner", [False, True], ids=["face_on", "corner_first"])
def test_impacts_at_the_accurate_step_meet_the_tolerance(corner):
    """A square meeting the floor face-on (two contacts: damping ratio sqrt(2) beta) or
    corner first (one, through the centroid: beta), beta = 0.9: at accurate_step(tol) the
    restitution is within tol of the closed form for tol = 0.1 and 0.03 (an impact's onset
    phase scatters single impacts about the mean the criterion uses: allowed 1.5 tol); at
    the stable step it is more than 5 % off (measured 10 % corner first, 70 % face-on)."""
    beta = 0.9
    exact = restitution(beta if corner else math.sqrt(2.0) * beta)
    scene, _ = _impact_scene(beta, corner)
    for tol in (0.1, 0.03):
        dt = jb.accurate_step(scene, tol)
        e = _restitution_in_the_simulator(beta, corner, dt)
        assert abs(e / exact - 1) < 1.5 * tol, (tol, e, exact)
    e = _restitution_in_the_simulator(beta, corner, step_for(scene, "stable"))
    assert abs(e / exact - 1) > 0.05, (e, exact)


def test_undamped_bounces_keep_their_energy_at_the_accurate_step():
    """An irregular hexagon, undamped and frictionless, dropped 5 cm onto the floor: after
    10 bounces (eccentric: spin and translation exchange) its energy is within tol of the
    start at accurate_step(tol = 0.02)."""
    a = np.linspace(0, 2 * np.pi, 7)[:-1] + np.array([0.0, 0.1, -0.05, 0.2, 0.0, -0.1]) + 0.3
    r = 0.02 * np.array([1.0, 0.8, 1.1, 0.9, 1.0, 0.85])
    hexagon = np.stack([r * np.cos(a), r * np.sin(a)], 1)
    hexagon = hexagon - np.array([0.0, hexagon[:, 1].min() - 0.05])
    config = jb.PhysicsConfig(friction="none", damping=False)
    scene, q0 = jb.make_scene([hexagon], FLOOR, config=config)
    tol = 0.02
    dt = jb.accurate_step(scene, tol)
    flight = 2.0 * math.sqrt(2 * 0.05 / 9.81)
    sol = jb.solve(scene, jb.initial_state(scene, q0), 11 * flight, dt, n_saves=1500)
    assert int(sol.status) == 0
    m, j = float(scene.shapes.mass[0]), float(scene.shapes.inertia[0])
    q, v = np.asarray(sol.q)[:, 0], np.asarray(sol.v)[:, 0]
    energy = 0.5 * m * np.sum(v[:, :2] ** 2, 1) + 0.5 * j * v[:, 2] ** 2 + m * 9.81 * q[:, 1]
    apex = np.flatnonzero((v[:-1, 1] > 0) & (v[1:, 1] <= 0)) + 1
    assert len(apex) >= 10
    assert np.max(np.abs(v[:, 2])) > 1.0  # rad/s: the impacts made it spin
    e0 = m * 9.81 * float(q0[0, 1])
    assert abs(energy[apex[9]] / e0 - 1) < tol, energy[apex[:10]] / e0


def test_new_settings_are_checked_where_they_enter():
    """``Capacity.gap`` must be in [0, skin), ``PhysicsConfig.edge_choice`` one of its two
    rules, and ``fill``'s accuracy a tolerance or 'stable', each raised naming the field
    before any work."""
    for gap in (-1e-4, 0.005, float("nan")):
        with pytest.raises(ValueError, match="Capacity.gap"):
            jb.Capacity(skin=0.005, gap=gap)
    assert jb.Capacity(skin=0.005, gap=0.0).gap == 0.0
    with pytest.raises(ValueError, match="PhysicsConfig.edge_choice"):
        jb.PhysicsConfig(edge_choice="shallowest")
    scene, q0 = _impact_scene(0.9, False)
    with pytest.raises(ValueError, match="accuracy must be"):
        fill(scene, jb.initial_state(scene, q0), t_max=0.01, accuracy=2.0)


def test_accurate_step_checks_its_arguments_and_stays_below_the_stable_step():
    scene, _ = _impact_scene(0.9, False)
    stable = float(jb.stable_step(scene))
    steps = [jb.accurate_step(scene, tol) for tol in (0.5, 0.1, 0.01)]
    assert steps[0] <= stable and steps[0] > steps[1] > steps[2] > 0
    assert steps[1] / steps[2] == pytest.approx(10.0, rel=0.25)  # first order
    for bad in (0.0, 1.0, -0.1, float("nan"), "0.1", True):
        with pytest.raises(ValueError, match="tol"):
            jb.accurate_step(scene, bad)
    with pytest.raises(ValueError, match="Scene"):
        jb.accurate_step(scene.params, 0.1)
    for bad in ("fast", 0.0, 1.5, float("nan"), None):
        with pytest.raises(ValueError, match="accuracy must be"):
            step_for(scene, bad)
    assert step_for(scene, "stable") == pytest.approx(stable)
