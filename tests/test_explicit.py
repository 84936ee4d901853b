"""The explicit scheme with the dashpots at the new velocity
(``SemiImplicitEuler(dashpot="implicit")``, jaxballast/integrators/_explicit.py): its impact
against the closed-form model of the scheme, its stable step, a pile at a step where the
explicit dashpot ejects grains, and Coulomb friction at that step."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import rect

import jaxballast as jb
from jaxballast import _timestep as ts

IMPLICIT = jb.SemiImplicitEuler(dashpot="implicit")
BASE = np.array([[-0.5, -0.1], [0.5, -0.1], [0.5, 0.0], [-0.5, 0.0]])  # top face at y = 0
V_IN, DT = 0.1, 1e-4  # m/s, s
BETA = 1.24  # restitution 0.1 for one contact by the closed form of the clipped law
THETAS = (0.3, 0.9)  # omega h of the face-on impacts (omega = sqrt(2) k_c)


def _bounce(theta):
    """A face-on square 2 V_IN DT (minus a hair) above the base, moving down at V_IN (no
    gravity, no friction), its two corner contacts of frequency ``omega = sqrt(2) k_c`` set
    by ``theta = omega DT``; damping ratio ``sqrt(2) BETA``."""
    config = jb.PhysicsConfig(gravity=False, friction="none")
    gap = 2.0 * V_IN * DT * (1.0 - 1e-6)
    scene, q = jb.make_scene([rect(0.0, 0.05 + gap, 0.1, 0.1)], [BASE], config=config)
    scene = scene.with_params(k_c=theta / (np.sqrt(2.0) * DT), beta=BETA, g=0.0)
    return scene, jb.initial_state(scene, q, jnp.array([[0.0, -V_IN, 0.0]]))


@jax.jit
def _rebounds(scenes, states):
    """``e = v_out / v_in`` of a batch of bounces run 400 steps with the implicit dashpot,
    and their lateral and angular speeds."""

    def one(scene, state):
        v = jb.solve(scene, state, 400 * DT, DT, solver=IMPLICIT, allow_unstable=True).final.v
        return v[0, 1] / V_IN, jnp.abs(v[0, 0]) + 0.05 * jnp.abs(v[0, 2])

    return jax.vmap(one)(scenes, states)


def test_an_impact_is_the_schemes_closed_form_and_stays_stable_past_the_explicit_limit():
    """The face-on square is the scheme's 1-D impact exactly (its two contacts decouple the
    rotation): the rebound equals :func:`discrete_restitution` with ``dashpot="implicit"``
    at the onset phase of the start (``1 - 2e-6`` of a step) to round-off, at ``omega h``
    = 0.3 and at 0.9, where the explicit dashpot is unstable (its bound at ``zeta = 1.75``
    is 0.53); the restitution stays within 60 % of the closed form there."""
    pairs = [_bounce(t) for t in THETAS]
    scenes = jax.tree.map(lambda *a: jnp.stack(a), *[p[0] for p in pairs])
    states = jax.tree.map(lambda *a: jnp.stack(a), *[p[1] for p in pairs])
    e, side = map(np.asarray, _rebounds(scenes, states))
    zeta = np.sqrt(2.0) * BETA
    model = [float(ts.discrete_restitution(t, zeta, 1.0 - 2e-6, "implicit")) for t in THETAS]
    np.testing.assert_allclose(e, model, rtol=1e-9)
    assert np.all(side < 1e-12)  # straight: no spin, no drift
    assert 2.0 * (np.sqrt(1.0 + zeta**2) - zeta) < THETAS[1]  # past the explicit bound
    exact = ts.restitution(zeta)
    assert np.all(np.abs(e / exact - 1.0) < 0.6), (e, exact)
    # the explicit dashpot at omega h = 0.9 is past its bound: the model blows the impact up
    assert float(np.mean(ts.discrete_restitution(0.9, zeta, np.linspace(0.1, 0.9, 5)))) > 1.5


def test_the_damping_that_keeps_the_restitution_at_a_step():
    """:func:`beta_for_restitution` inverts the restitution of the closed form and of the
    scheme: the damping it gives reproduces the restitution asked for, and at a coarse step
    the implicit dashpot needs more damping than the closed form says."""
    z0 = ts.beta_for_restitution(0.1)
    assert ts.restitution(z0) == pytest.approx(0.1, rel=1e-9)
    assert z0 == pytest.approx(1.2432, abs=1e-3)
    phases = (np.arange(8) + 0.5) / 8
    for theta in (0.2, 0.6):
        z = ts.beta_for_restitution(0.1, theta, "implicit")
        e = float(np.mean(ts.discrete_restitution(theta, z, phases, "implicit")))
        assert e == pytest.approx(0.1, rel=1e-6) and z > z0
    with pytest.raises(ValueError, match="e must be a restitution in"):
        ts.beta_for_restitution(1.5)
    with pytest.raises(ValueError, match="theta must be h k_c in"):
        ts.beta_for_restitution(0.1, 2.5)
    with pytest.raises(ValueError, match="dashpot must be"):
        ts.beta_for_restitution(0.1, 0.5, "half")


def test_the_stable_step_drops_the_damping_and_bad_choices_are_refused():
    """The bound the run is refused above (``safety=1``) is the undamped one; the proposed
    step keeps half of it (a pile can go unstable nearer the bound)."""
    scene, _ = _bounce(0.3)
    scene = scene.with_params(k_c=2000.0)
    bound = float(jb.stable_step(scene, solver=IMPLICIT, safety=1.0))
    undamped = float(jb.stable_step(scene.with_params(beta=0.0), safety=1.0))
    assert bound == pytest.approx(undamped, rel=1e-12)
    assert float(jb.stable_step(scene, solver=IMPLICIT)) == pytest.approx(0.5 * bound, rel=1e-12)
    ratio = bound / float(jb.stable_step(scene, safety=1.0))
    assert ratio == pytest.approx(1.0 / (np.sqrt(1.0 + BETA**2) - BETA), rel=1e-9)  # 2.83
    with pytest.raises(ValueError, match="SemiImplicitEuler.dashpot must be"):
        jb.SemiImplicitEuler(dashpot="trapezoidal")
    for bad in (0.0, -0.5, float("nan"), "0.5", True):
        with pytest.raises(ValueError, match="stable_step: safety must be"):
            jb.stable_step(scene, safety=bad)
    _, st = _bounce(0.3)
    h = 0.95 * bound
    with pytest.raises(jb.SimulationError, match="above the stable step"):
        jb.solve(scene, st, 10 * h, h)  # the explicit dashpot at the implicit one's step
    with pytest.raises(jb.SimulationError, match="above the stable step"):
        over = 1.05 * float(jb.stable_step(scene, solver=IMPLICIT, safety=1.0))
        jb.solve(scene, st, 10 * over, over, solver=IMPLICIT)


@pytest.fixture(scope="module")
def pile():
    """Twelve random grains (restitution 0.1 by the closed form) filled into a box with the
    implicit dashpot at its stable step (``safety`` 0.5, 1.6x the explicit scheme's) and at
    0.9 of its bound (2.7x), and with the explicit dashpot at that larger step (allowed past
    its bound)."""
    from jaxballast.scenes import FillSpec, fill_scene

    scene, state, _ = fill_scene(FillSpec(n_grains=12, seed=4), jb.Params(beta=BETA))
    h = float(jb.stable_step(scene, solver=IMPLICIT))
    near = 0.9 * float(jb.stable_step(scene, solver=IMPLICIT, safety=1.0))
    kw = dict(n_saves=20, series=True)
    runs = [jb.simulate(scene, state, 0.6, dt, solver=IMPLICIT, **kw) for dt in (h, near)]
    bad = jb.solve(scene, state, 0.6, near, allow_unstable=True, **kw)
    return scene, (h, near), runs, bad


def test_a_pile_settles_at_a_step_where_the_explicit_dashpot_ejects_grains(pile):
    """At its stable step, and in this pile at 0.9 of its bound too (2.7x the explicit
    stable step), the implicit dashpot fills the box: no status bit, every grain inside the
    box, the kinetic energy down to a thousandth of its peak; the explicit dashpot at 2.7x
    throws grains out at metres per second."""
    scene, (h, near), runs, bad = pile
    assert h > 1.5 * float(jb.stable_step(scene)) and near > 2.5 * float(jb.stable_step(scene))
    x0, y0, x1, _ = scene.container
    for good in runs:
        assert int(good.solution.status) == 0
        ke = np.asarray(good.solution.series["kinetic_energy"])
        assert ke[-1] < 1e-3 * ke.max(), ke
        q = np.asarray(good.final.q)
        assert np.all((q[:, 0] > x0) & (q[:, 0] < x1)) and np.all(q[:, 1] > y0)
        assert float(np.max(np.asarray(good.solution.series["max_speed"])[-5:])) < 0.05
    fast = float(np.max(np.asarray(bad.series["max_speed"])))
    assert fast > 1.0 or int(bad.status) != 0, fast


def _incline(theta):
    """A 0.1 x 0.05 m block at rest on a plank inclined at ``theta`` (rad, friction 0.6,
    restitution 0.1 by the closed form), run 0.3 s with the implicit dashpot at its stable
    step."""
    u, n = np.array([np.cos(theta), np.sin(theta)]), np.array([-np.sin(theta), np.cos(theta)])
    plank = rect(0.0, 0.0, 2.0, 0.1, theta) - 0.05 * n
    block = rect(*(0.025 + 1e-9) * n, 0.1, 0.05, theta)
    scene, q = jb.make_scene([block], [plank], params=jb.Params(beta=BETA, friction=0.6))
    return scene, jb.initial_state(scene, q), u


def test_coulomb_friction_holds_at_the_implicit_dashpots_step():
    """Below the friction angle (20 deg < atan 0.6) the block stays put (to the stick
    spring's creep, 0.1 mm); above it (35 deg) it slides at ``g (sin - f cos)``: the
    parabola through its travel after 0.1 s has that acceleration to 1 %."""
    runs = [_incline(np.deg2rad(a)) for a in (20.0, 35.0)]
    scenes = jax.tree.map(lambda *a: jnp.stack(a), *[r[0] for r in runs])
    states = jax.tree.map(lambda *a: jnp.stack(a), *[r[1] for r in runs])
    h = min(float(jb.stable_step(r[0], solver=IMPLICIT)) for r in runs)
    n_saves = 30

    @jax.jit
    def run(scenes, states):
        one = lambda sc, st: jb.solve(sc, st, 0.3, h, n_saves=n_saves, solver=IMPLICIT)
        return jax.vmap(one)(scenes, states)

    sol = run(scenes, states)
    assert np.all(np.asarray(sol.status) == 0)
    travel = [np.asarray(sol.q[i, :, 0, :2]) @ runs[i][2] for i in range(2)]
    t = np.asarray(sol.ts[1])
    assert np.max(np.abs(travel[0] - travel[0][0])) < 1e-4  # stuck
    a = 9.81 * (np.sin(np.deg2rad(35.0)) - 0.6 * np.cos(np.deg2rad(35.0)))
    late = t > 0.1  # sliding steadily: a parabola in time, down the slope
    curvature = 2.0 * np.polyfit(t[late], travel[1][late], 2)[0]
    assert curvature == pytest.approx(-a, rel=0.01), (curvature, -a)


def test_the_rebound_is_differentiable_in_the_damping():
    """Forward mode through the implicit dashpot: ``de/dbeta`` of the face-on bounce at
    ``omega h = 0.3`` against central differences in float64 (the contact's steps do not
    change within the differences' steps), and the damping lowers the rebound."""
    import diffrax

    scene, state = _bounce(0.3)

    def rebound(beta):
        sc = scene.with_params(beta=beta)
        sol = jb.solve(sc, state, 400 * DT, DT, solver=IMPLICIT, adjoint=diffrax.ForwardMode())
        return sol.final.v[0, 1] / V_IN

    e, de = jax.jvp(rebound, (jnp.asarray(BETA),), (jnp.asarray(1.0),))
    fd = [(float(rebound(BETA + h)) - float(rebound(BETA - h))) / (2 * h) for h in (1e-5, 1e-6)]
    assert float(de) < 0.0 and np.isfinite(float(e))
    assert any(abs(d - float(de)) <= 1e-6 * abs(float(de)) for d in fd), (fd, float(de))
