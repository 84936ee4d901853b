"""Unit tests of the contact laws in ``jaxballast._forces``, in float64.

Conventions checked: vertex x of A behind edge k of B, ``n`` B's outward
normal, ``t = e_k``; ``lambda = max(0, c Delta + mu dDelta/dt)`` with ``c = m* k_c^2`` and
``mu = 2 beta sqrt(c m*)``; stick ``F* = -(k_t (xi + v_t h) + d_t v_t)`` capped at
``f lambda``, ``k_t = kappa_t c``, ``d_t = 2 beta sqrt(k_t m*)``.
"""

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from jax.test_util import check_grads  # noqa: E402

import jaxballast as jb  # noqa: E402
from jaxballast._forces import (  # noqa: E402
    ContactList,
    body_loads,
    contact_forces,
    contact_kinematics,
    friction_force,
    normal_force,
)

PARAMS = jb.Params(k_c=1500.0, beta=0.4, friction=0.5, kappa_t=0.7, v_eps=2e-3, ramp=1e-4)
M_STAR = 3.0  # kg per m
C = M_STAR * 1500.0**2  # N/m per m
MU = 2 * 0.4 * np.sqrt(C * M_STAR)
K_T = 0.7 * C
D_T = 2 * 0.4 * np.sqrt(K_T * M_STAR)
H = 1e-5  # s


def cfg(**kw):
    return jb.PhysicsConfig(**kw)


# --------------------------------------------------------------------------------------------
# normal force


def test_normal_force_is_spring_plus_dashpot():
    """lambda = c Delta + mu dDelta (rel. 1e-14); without damping only the spring."""
    delta = jnp.array([1e-4, 3e-4, 2e-5])
    ddelta = jnp.array([0.05, -0.01, 0.0])
    lam = normal_force(delta, ddelta, M_STAR, PARAMS, cfg())
    np.testing.assert_allclose(lam, C * delta + MU * ddelta, rtol=1e-14)
    spring = normal_force(delta, ddelta, M_STAR, PARAMS, cfg(damping=False))
    np.testing.assert_allclose(spring, C * delta, rtol=1e-14)


def test_normal_force_clips_tension():
    """A separating contact whose dashpot outweighs the spring pulls only when tension is
    kept; the clipped law gives exactly 0 (and never less)."""
    delta, ddelta = jnp.array([1e-4, 1e-4]), jnp.array([-1.0, -0.5 * C * 1e-4 / MU])
    raw = C * delta + MU * ddelta
    assert raw[0] < 0 < raw[1]
    clipped = normal_force(delta, ddelta, M_STAR, PARAMS, cfg())
    np.testing.assert_array_equal(clipped[0], 0.0)
    np.testing.assert_allclose(clipped[1], raw[1], rtol=1e-14)
    kept = normal_force(delta, ddelta, M_STAR, PARAMS, cfg(clip_tension=False))
    np.testing.assert_allclose(kept, raw, rtol=1e-14)


def test_normal_force_onset_ramp_scales_the_dashpot_only():
    """With the onset ramp the dashpot is scaled by min(1, Delta / Delta_r): a quarter at
    Delta_r / 4, full beyond Delta_r; the spring is unchanged; at Delta = 0 the force is 0
    instead of the jump mu dDelta."""
    ramp = 1e-4
    delta = jnp.array([0.0, ramp / 4, ramp, 3 * ramp])
    ddelta = jnp.full(4, 0.02)
    lam = normal_force(delta, ddelta, M_STAR, PARAMS, cfg(onset_ramp=True))
    scale = np.array([0.0, 0.25, 1.0, 1.0])
    np.testing.assert_allclose(lam, C * delta + scale * MU * ddelta, rtol=1e-14, atol=1e-300)
    jump = normal_force(delta[:1], ddelta[:1], M_STAR, PARAMS, cfg())
    np.testing.assert_allclose(jump, MU * 0.02, rtol=1e-14)


# --------------------------------------------------------------------------------------------
# friction


def test_stick_below_the_cap():
    """Small stretch: the elastic-viscous trial force is applied and xi advances by v_t h."""
    lam = jnp.array(100.0)
    xi, v_t = jnp.array(1e-6), jnp.array(1e-4)
    f_t, new_xi = friction_force(lam, v_t, xi, M_STAR, H, PARAMS, cfg())
    trial = -(K_T * (xi + v_t * H) + D_T * v_t)
    assert abs(trial) < 0.5 * lam
    np.testing.assert_allclose(f_t, trial, rtol=1e-14)
    np.testing.assert_allclose(new_xi, xi + v_t * H, rtol=1e-14)
    f_t, _ = friction_force(lam, v_t, xi, M_STAR, H, PARAMS, cfg(damping=False))
    np.testing.assert_allclose(f_t, -K_T * (xi + v_t * H), rtol=1e-14)


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_slip_at_the_cap_resets_xi(sign):
    """Large stretch: the force is f lambda in the direction of the trial force, and xi is
    reset to -F_t / k_t, the stretch that carries exactly the cap."""
    lam = jnp.array(100.0)
    xi, v_t = jnp.array(sign * 1e-3), jnp.array(sign * 0.01)
    f_t, new_xi = friction_force(lam, v_t, xi, M_STAR, H, PARAMS, cfg())
    np.testing.assert_allclose(f_t, -sign * 0.5 * lam, rtol=1e-14)
    np.testing.assert_allclose(new_xi, -f_t / K_T, rtol=1e-14)
    np.testing.assert_allclose(abs(K_T * new_xi), 0.5 * lam, rtol=1e-14)


def test_slip_direction_follows_the_trial_force():
    """A stretch one way with a fast slip the other: the dashpot dominates the trial force,
    so the friction opposes the velocity."""
    lam = jnp.array(10.0)
    xi, v_t = jnp.array(1e-6), jnp.array(-1.0)
    f_t, new_xi = friction_force(lam, v_t, xi, M_STAR, H, PARAMS, cfg())
    assert -(K_T * (xi + v_t * H) + D_T * v_t) > 0.5 * lam
    np.testing.assert_allclose(f_t, 0.5 * lam, rtol=1e-14)
    np.testing.assert_allclose(new_xi, -0.5 * lam / K_T, rtol=1e-14)


def test_no_friction_without_compression():
    """The cap uses max(lambda, 0): a tensile contact (unclipped law) carries no friction."""
    f_t, _ = friction_force(jnp.array(-5.0), jnp.array(0.1), jnp.array(1e-4), M_STAR, H,
                            PARAMS, cfg())  # fmt: skip
    assert float(f_t) == 0.0
    f_t, _ = friction_force(jnp.array(-5.0), jnp.array(0.1), jnp.array(0.0), M_STAR, H,
                            PARAMS, cfg(friction="regularized"))  # fmt: skip
    assert float(f_t) == 0.0


def test_regularized_law():
    """-f lambda v_t / sqrt(v_t^2 + v_eps^2): linear (viscous) for |v_t| << v_eps, Coulomb for
    |v_t| >> v_eps, odd in v_t; xi passes through unchanged."""
    lam = jnp.array(50.0)
    v_t = jnp.array([-1.0, -2e-3, 0.0, 1e-6, 2e-3, 1.0])
    xi = jnp.linspace(-1e-5, 1e-5, 6)
    f_t, new_xi = friction_force(lam, v_t, xi, M_STAR, H, PARAMS, cfg(friction="regularized"))
    f_t = np.asarray(f_t)
    expect = -0.5 * lam * v_t / np.sqrt(v_t**2 + 2e-3**2)
    np.testing.assert_allclose(f_t, expect, rtol=1e-14, atol=1e-300)
    np.testing.assert_allclose(f_t[[1, 4]], [0.5 * lam / np.sqrt(2), -0.5 * lam / np.sqrt(2)])
    np.testing.assert_allclose(f_t[3], -0.5 * lam * 1e-6 / 2e-3, rtol=1e-6)
    assert abs(f_t[-1] + 0.5 * lam) < 1e-5 * lam
    np.testing.assert_array_equal(new_xi, xi)


# --------------------------------------------------------------------------------------------
# kinematics


def _random_contact(rng):
    """Poses, velocities and body-frame vertex/edge data of a generic contact."""
    qa = jnp.asarray(rng.normal(size=3) * [0.1, 0.1, 1.0])
    qb = jnp.asarray(rng.normal(size=3) * [0.1, 0.1, 1.0])
    va = jnp.asarray(rng.normal(size=3) * [0.3, 0.3, 5.0])
    vb = jnp.asarray(rng.normal(size=3) * [0.3, 0.3, 5.0])
    rho_a, rho_b = jnp.asarray(rng.normal(size=2) * 0.05), jnp.asarray(rng.normal(size=2) * 0.05)
    ang = rng.uniform(0, 2 * np.pi)
    e_b = jnp.array([np.cos(ang), np.sin(ang)])
    return qa, qb, va, vb, rho_a, rho_b, e_b


def _rot(phi):
    return np.array([[np.cos(phi), -np.sin(phi)], [np.sin(phi), np.cos(phi)]])


def test_kinematics_matches_an_independent_computation(rng):
    """Delta = nu . (x - p) with nu = perp(e), n = -nu, P = x + Delta/2 n, t = e and
    v_t = t . (v_A(P) - v_B(P)), computed here in plain numpy (rel. 1e-12)."""
    for _ in range(10):
        qa, qb, va, vb, rho_a, rho_b, e_b = _random_contact(rng)
        delta, _, point, n, t, v_t = contact_kinematics(qa, qb, va, vb, rho_a, rho_b, e_b)
        qa_, qb_, va_, vb_ = map(np.asarray, (qa, qb, va, vb))
        x = qa_[:2] + _rot(qa_[2]) @ np.asarray(rho_a)
        p = qb_[:2] + _rot(qb_[2]) @ np.asarray(rho_b)
        e = _rot(qb_[2]) @ np.asarray(e_b)
        nu = np.array([-e[1], e[0]])
        d = nu @ (x - p)
        pt = x - 0.5 * d * nu
        perp = lambda r: np.array([-r[1], r[0]])
        v_rel = (va_[:2] + va_[2] * perp(pt - qa_[:2])) - (vb_[:2] + vb_[2] * perp(pt - qb_[:2]))
        np.testing.assert_allclose(delta, d, rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(point, pt, rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(n, -nu, rtol=1e-14, atol=1e-15)
        np.testing.assert_allclose(t, e, rtol=1e-14, atol=1e-15)
        np.testing.assert_allclose(v_t, e @ v_rel, rtol=1e-10, atol=1e-13)


def test_depth_rate_equals_finite_difference(rng):
    """dDelta/dt from the jvp equals a central difference of Delta along the velocity,
    ``(Delta(q + s v) - Delta(q - s v)) / 2s`` at s = 1e-6 s (rel. 1e-7; the O(s^2) error)."""
    s = 1e-6
    for _ in range(10):
        qa, qb, va, vb, rho_a, rho_b, e_b = _random_contact(rng)
        _, ddelta, *_ = contact_kinematics(qa, qb, va, vb, rho_a, rho_b, e_b)
        ahead = contact_kinematics(qa + s * va, qb + s * vb, va, vb, rho_a, rho_b, e_b)[0]
        behind = contact_kinematics(qa - s * va, qb - s * vb, va, vb, rho_a, rho_b, e_b)[0]
        np.testing.assert_allclose(ddelta, (ahead - behind) / (2 * s), rtol=1e-7, atol=1e-10)


def test_depth_rate_of_pure_approach():
    """A vertex moving straight into a fixed horizontal edge at speed u: Delta grows at u and
    v_t is the sliding speed along the edge."""
    qa, qb = jnp.array([0.0, 0.0, 0.0]), jnp.array([0.0, 0.0, 0.0])
    rho_a, rho_b, e_b = jnp.array([0.1, 0.001]), jnp.array([0.0, 0.0]), jnp.array([1.0, 0.0])
    va, vb = jnp.array([0.3, 0.2, 0.0]), jnp.zeros(3)
    delta, ddelta, point, n, _, v_t = contact_kinematics(qa, qb, va, vb, rho_a, rho_b, e_b)
    np.testing.assert_allclose([delta, ddelta, v_t], [0.001, 0.2, 0.3], rtol=1e-14)
    np.testing.assert_allclose(n, [0.0, -1.0])
    np.testing.assert_allclose(point, [0.1, 0.0005], rtol=1e-14)


# --------------------------------------------------------------------------------------------
# gradients of the contact force with respect to the poses


RHO_A, RHO_B = jnp.array([0.02, -0.03]), jnp.array([-0.04, 0.01])  # body frames (m)
E_B = jnp.array([0.6, 0.8])
VA, VB = jnp.array([0.05, -0.02, 0.3]), jnp.array([-0.01, 0.03, -0.2])


def _terms(qa, qb, config, xi):
    """``(force on A (2,), lambda, F_t, stick trial F*)`` of one generic contact with the fixed
    velocities VA, VB."""
    delta, ddelta, _, n, t, v_t = contact_kinematics(qa, qb, VA, VB, RHO_A, RHO_B, E_B)
    lam = normal_force(delta, ddelta, M_STAR, PARAMS, config)
    f_t, _ = friction_force(lam, v_t, jnp.asarray(xi), M_STAR, H, PARAMS, config)
    trial = -(K_T * (xi + v_t * H) + D_T * v_t)
    return lam * n + f_t * t, lam, f_t, trial


def _smooth_point():
    """Poses that put A's vertex 1 mm behind B's edge, 1 cm from its start."""
    phi_b, phi_a = 0.4, -0.7
    qb = jnp.array([0.3, -0.1, phi_b])
    e = _rot(phi_b) @ np.asarray(E_B)
    nu = np.array([-e[1], e[0]])
    x = np.asarray(qb[:2]) + _rot(phi_b) @ np.asarray(RHO_B) + 0.01 * e + 1e-3 * nu
    qa = jnp.array([*(x - _rot(phi_a) @ np.asarray(RHO_A)), phi_a])
    return qa, qb


GRAD_CONFIGS = (
    cfg(friction="regularized"),
    cfg(friction="stick_slip"),
    cfg(friction="none", damping=False),
)


def test_contact_force_gradients():
    """check_grads of the force on A w.r.t. both poses, order 2, forward and reverse, for the
    regularized, stick and undamped frictionless laws (stacked into one function, so the
    transformed programs compile once), at a smooth point: compressed (lambda > c Delta / 2,
    far from the clip), the stick law strictly inside its cap, no onset ramp."""
    qa, qb = _smooth_point()
    xi = 1e-6
    delta = contact_kinematics(qa, qb, VA, VB, RHO_A, RHO_B, E_B)[0]
    np.testing.assert_allclose(delta, 1e-3, rtol=1e-10)
    for config in GRAD_CONFIGS:
        _, lam, f_t, trial = _terms(qa, qb, config, xi)
        assert lam > 0.5 * C * 1e-3
        if config.friction == "stick_slip":
            assert abs(trial) < 0.9 * 0.5 * lam
            np.testing.assert_allclose(f_t, trial, rtol=1e-14)
    force = jax.jit(lambda qa, qb: jnp.stack([_terms(qa, qb, c, xi)[0] for c in GRAD_CONFIGS]))
    check_grads(force, (qa, qb), order=2, modes=("fwd", "rev"), eps=1e-7, rtol=1e-5)


def test_body_loads_gradients_and_balance():
    """Generalised loads from ``contact_forces`` + ``body_loads`` on a two-grain contact:
    equal and opposite forces, zero net torque about the origin (collinear at P), and
    check_grads w.r.t. all poses (order 1, fwd and rev; order 2 is checked per contact above)."""
    a = np.array([[0.0, 0.0], [0.1, 0.0], [0.1, 0.1], [0.0, 0.1]])
    b = np.array([[0.05, 0.098], [0.12, 0.15], [0.04, 0.2], [0.0, 0.14]])  # one vertex 2 mm in
    scene, q0 = jb.make_scene(
        [a, b], [], params=PARAMS, config=cfg(friction="regularized"), allow_overlap=True
    )
    v = jnp.array([[0.02, 0.01, 0.5], [-0.03, -0.05, -0.4]])
    body_a, body_b = jnp.array([1]), jnp.array([0])
    vertex, edge = jnp.array([0]), jnp.array([2])  # b's vertex 0 behind a's top edge (2)
    mask, xi, h = jnp.array([True]), jnp.zeros(1), jnp.asarray(H)

    def loads(q):
        contacts = ContactList(body_a, body_b, vertex, edge, mask, xi, jnp.zeros(1, int),
                               jnp.zeros(1, int))  # fmt: skip
        cf = contact_forces(scene.shapes, scene.params, scene.config, q, v, contacts, h)
        return body_loads(2, q, cf), cf

    load, cf = loads(q0)
    np.testing.assert_allclose(cf.depth, 0.002, rtol=1e-10)
    assert float(cf.normal_force[0]) > 0
    np.testing.assert_allclose(load[0, :2], -load[1, :2], rtol=1e-14)
    torque = lambda k: load[k, 2] + q0[k, 0] * load[k, 1] - q0[k, 1] * load[k, 0]
    np.testing.assert_allclose(torque(0) + torque(1), 0.0, atol=1e-12 * float(jnp.abs(load).max()))
    check_grads(
        jax.jit(lambda q: loads(q)[0]), (q0,), order=1, modes=("fwd", "rev"), eps=1e-7, rtol=1e-5
    )


# --------------------------------------------------------------------------------------------
# stick-slip with f = 0 is frictionless


def _pile(config):
    """Three quadrilaterals dropped onto each other and a base, with an initial spin."""
    quad = np.array([[0.0, 0.0], [0.09, -0.012], [0.105, 0.075], [-0.01, 0.068]])
    grains = [quad + [0.0, 0.001], quad @ _rot(0.3).T + [0.03, 0.09], quad + [-0.04, 0.2]]
    base = np.array([[-0.5, -0.1], [0.5, -0.1], [0.5, 0.0], [-0.5, 0.0]])
    scene, q0 = jb.make_scene(grains, [base], config=config, allow_overlap=True)
    v0 = jnp.array([[0.0, -0.5, 2.0], [0.1, -0.8, -3.0], [-0.2, -1.0, 1.0]])
    return scene, jb.initial_state(scene, q0, v0)


@pytest.fixture(scope="module")
def pile_runs():
    """800 steps of 2e-5 s: friction "none", and "stick_slip" with f = 0 and f = 0.6."""
    run = lambda scene, state: jb.solve(scene, state, 800 * 2e-5, 2e-5, n_saves=40)
    none = run(*_pile(cfg(friction="none")))
    scene, state = _pile(cfg(friction="stick_slip"))
    batch = jax.tree.map(lambda *a: jnp.stack(a), scene.with_params(friction=0.0),
                         scene.with_params(friction=0.6))  # fmt: skip
    sticky = jax.jit(jax.vmap(run, in_axes=(0, None)))(batch, state)
    return none, sticky


@pytest.mark.slow  # test_effects checks friction with a zero coefficient against friction off
def test_zero_friction_stick_slip_is_frictionless(pile_runs):
    """f = 0 reproduces the frictionless trajectory to round-off (1e-13 m, 1e-11 m/s); f = 0.6
    differs by far more, so the comparison has teeth."""
    none, sticky = pile_runs
    assert int(none.status) == 0 and np.all(np.asarray(sticky.status) == 0)
    dq = np.abs(np.asarray(sticky.q[0]) - np.asarray(none.q)).max()
    dv = np.abs(np.asarray(sticky.v[0]) - np.asarray(none.v)).max()
    print("f = 0 vs none: max |dq|", dq, "max |dv|", dv)
    assert dq < 1e-13 and dv < 1e-11
    assert np.abs(np.asarray(sticky.v[1]) - np.asarray(none.v)).max() > 1e-3
