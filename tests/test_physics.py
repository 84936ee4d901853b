"""Physics of whole runs against analytic results, in float64.

Each scene is a few grains on a kinematic base or incline, run with ``jb.solve`` at a fixed
step well below ``jb.stable_step``. Runs that share a :class:`PhysicsConfig` and table shapes
are batched with ``jax.vmap`` so that each configuration compiles once (module fixtures).

Derivations used below (``c = m* k_c^2`` and ``mu = 2 beta sqrt(c m*)`` per vertex contact,
``m* = m`` against a boundary):

- a square landing face-on has two vertex contacts in parallel: stiffness ``2c``, damping
  ``2 mu``, so ``omega = sqrt(2) k_c`` and ``zeta = sqrt(2) beta``;
- a rhombus landing on the vertex straight below its centroid has one contact whose normal
  passes through the centroid (no torque, ``m_eff = m``): ``omega = k_c``, ``zeta = beta``;
- a block resting on ``n`` vertex contacts sinks ``m g / (n c)``; on an incline its stick springs
  ``k_t = kappa_t c`` stretch by ``m g sin(theta) / (n k_t)``;
- sliding at the Coulomb cap gives ``a = g (sin(theta) - f cos(theta))``.
"""

from typing import NamedTuple

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

import jaxballast as jb  # noqa: E402

pytestmark = pytest.mark.optimized  # its fixtures run thousands of steps (see conftest.py)

K_C = 2000.0  # rad/s (the default)
G = 9.81  # m/s^2
F = 0.6  # friction coefficient (the default)
KAPPA_T = 0.5  # the default
BETAS = np.array([0.1, 0.3, 0.5, 0.7, 0.9])
BASE = np.array([[-0.5, -0.1], [0.5, -0.1], [0.5, 0.0], [-0.5, 0.0]])  # top face at y = 0
DT = 2e-5  # s, the step of all runs but the undamped ones; jb.stable_step is 1.2e-4 s here
N_STEPS, N_SAVES = 10_000, 100  # 0.2 s


# --------------------------------------------------------------------------------------------
# helpers


def rect(w, h, cx=0.0, cy=0.0):
    """CCW ``w x h`` rectangle centred at ``(cx, cy)`` (m), ``(4, 2)``."""
    return np.array([[-w / 2, -h / 2], [w / 2, -h / 2], [w / 2, h / 2], [-w / 2, h / 2]]) + [cx, cy]


def rhombus(a, b, cx, cy):
    """CCW rhombus with half-diagonals ``a`` (x) and ``b`` (y), bottom vertex below the centre."""
    return np.array([[cx, cy - b], [cx + a, cy], [cx, cy + b], [cx - a, cy]])


def turn(points, theta):
    """Rotate points ``(n, 2)`` by ``theta`` (rad) about the origin."""
    c, s = np.cos(theta), np.sin(theta)
    return np.asarray(points) @ np.array([[c, -s], [s, c]]).T


def stack_trees(trees):
    """Stack pytrees of equal structure along a new leading axis."""
    return jax.tree.map(lambda *a: jnp.stack(a), *trees)


def solve_batch(scenes, q0s, v0s, n_steps, dt, n_saves=0, contacts=False):
    """``jb.solve`` of several scenes (same config, capacity and table shapes) in one
    compiled, vmapped call. Returns the batched :class:`jb.Solution`; with `contacts`, also
    ``jb.contacts_of`` and ``jb.boundary_reactions`` of the final states (evaluated in the same
    program, so they cost no compilation of their own)."""

    def one(scene, q0, v0):
        sol = jb.solve(scene, jb.initial_state(scene, q0, v0), n_steps * dt, dt, n_saves=n_saves)
        if not contacts:
            return sol
        return sol, jb.contacts_of(scene, sol.final), jb.boundary_reactions(scene, sol.final)

    v0s = [
        jnp.zeros_like(q) if v is None else jnp.asarray(v, float)
        for q, v in zip(q0s, v0s, strict=True)
    ]
    return jax.jit(jax.vmap(one))(stack_trees(scenes), jnp.stack(q0s), jnp.stack(v0s))


class Runs(NamedTuple):
    """A batch of runs: the inputs, the batched solution and, if computed, the final contact
    forces and boundary reactions ``(batch, B, 3)``."""

    scenes: list
    q0s: list
    v0s: list
    sol: jb.Solution
    cf: jb.ContactForces | None = None
    reactions: jax.Array | None = None


def run_batch(scenes, q0s, v0s, n_steps, dt, n_saves=0, contacts=False) -> Runs:
    """:func:`solve_batch` wrapped with its inputs into :class:`Runs`."""
    out = solve_batch(scenes, q0s, v0s, n_steps, dt, n_saves, contacts)
    return Runs(scenes, q0s, v0s, *(out if contacts else (out,)))


def item(tree, i):
    """Member ``i`` of a batched pytree."""
    return jax.tree.map(lambda a: a[i], tree)


def e_clipped(zeta):
    """Restitution of the clipped linear spring-dashpot (Schwager & Poeschel 2007)."""
    if zeta < 1 / np.sqrt(2):
        s = np.sqrt(1 - zeta**2)
        return np.exp(-(zeta / s) * (np.pi - np.arctan(2 * zeta * s / (1 - 2 * zeta**2))))
    if zeta < 1:
        s = np.sqrt(1 - zeta**2)
        return np.exp(-(zeta / s) * np.arctan(2 * zeta * s / (2 * zeta**2 - 1)))
    s = np.sqrt(zeta**2 - 1)
    return np.exp(-(zeta / s) * np.log((zeta + s) / (zeta - s)))


def e_unclipped(zeta):
    """Restitution of the linear spring-dashpot with tension, ``zeta < 1``."""
    return np.exp(-np.pi * zeta / np.sqrt(1 - zeta**2))


def test_closed_forms_match_the_tabulated_restitution():
    """The closed forms of the restitution e(beta) of one contact, checked to 3 digits."""
    clipped = [e_clipped(b) for b in (0.1, 0.3, 0.5, 0.7, 0.9, 1.2)]
    np.testing.assert_allclose(clipped, [0.744, 0.451, 0.298, 0.210, 0.155, 0.105], atol=6e-4)
    unclipped = [e_unclipped(b) for b in (0.1, 0.3, 0.5, 0.7, 0.9)]
    np.testing.assert_allclose(unclipped, [0.729, 0.372, 0.163, 0.046, 0.0015], atol=6e-4)


# --------------------------------------------------------------------------------------------
# 1. restitution: face-on square (2 contacts) and corner-first rhombus (1 contact)

V_IN = 0.1  # m/s, approach speed
K_C_BOUNCE = 50.0  # rad/s: e depends on zeta and omega h only, so slow contacts share DT below
OMEGA = np.array([np.sqrt(2.0) * K_C_BOUNCE, K_C_BOUNCE])  # face-on, corner-first (rad/s)
ZETA = np.stack([np.sqrt(2.0) * BETAS, BETAS])  # (2, 5)
CLIPPED_STEPS = 4400  # 88 ms > the longest clipped contact (63 ms, corner, beta = 0.1)


def bounce_scenes(config):
    """A face-on square and a corner-first rhombus moving down at V_IN, 2 V_IN DT (minus a hair)
    above the base, so that the contact starts at a step boundary (the dashpot jumps to
    ``mu V_IN`` exactly at onset, as in the closed forms), for each of BETAS; no gravity.
    Returns lists ``scenes, q0s, v0s`` (face-on first)."""
    gap = 2.0 * V_IN * DT * (1.0 - 1e-6)
    face, qa = jb.make_scene([rect(0.1, 0.1, 0.0, 0.05 + gap)], [BASE], config=config)
    corner, qb = jb.make_scene([rhombus(0.05, 0.06, 0.0, 0.06 + gap)], [BASE], config=config)
    scenes = [s.with_params(k_c=K_C_BOUNCE, beta=b, g=0.0) for s in (face, corner) for b in BETAS]
    v0 = jnp.array([[0.0, -V_IN, 0.0]])
    return scenes, [qa] * len(BETAS) + [qb] * len(BETAS), [v0] * len(scenes)


def rebound(sol, n=2 * BETAS.size):
    """``e = v_out / v_in`` ``(2, 5)`` of the first ``n`` runs of a batch and their largest
    lateral speed plus angular speed times 5 cm (m/s)."""
    v = np.asarray(sol.final.v[:n, 0])  # (10, 3)
    side = max(np.abs(v[:, 0]).max(), np.abs(v[:, 2]).max() * 0.05)
    return (v[:, 1] / V_IN).reshape(2, -1), side


@pytest.fixture(scope="module")
def clipped_bounce():
    cfg = jb.PhysicsConfig(gravity=False, friction="none")
    return rebound(solve_batch(*bounce_scenes(cfg), CLIPPED_STEPS, DT))


@pytest.fixture(scope="module")
def tension_runs():
    """One compiled configuration, tension kept and regularized friction, for two checks: the
    unclipped bounces (g = 0; straight, so v_t = 0 and friction is zero) and a block sliding
    on the 35 deg incline (steady contact, never in tension). Runs N_STEPS of DT."""
    cfg = jb.PhysicsConfig(clip_tension=False, friction="regularized")
    scenes, q0s, v0s = bounce_scenes(cfg)
    incline, q_incline = incline_scene(THETA_SLIDE, cfg, 1)
    scenes, q0s, v0s = scenes + [incline], q0s + [q_incline], v0s + [None]
    return run_batch(scenes, q0s, v0s, N_STEPS, DT, N_SAVES)


def test_restitution_clipped_law(clipped_bounce):
    """e(zeta) of the compression-only law, face-on (zeta = sqrt(2) beta, all three branches
    of the closed form) and corner-first (zeta = beta). The explicit scheme's error is first
    order, measured -1.7 zeta omega h; tolerance 3 zeta omega h (<= 0.55 %)."""
    e, side = clipped_bounce
    ref = np.vectorize(e_clipped)(ZETA)
    tol = 3.0 * ZETA * OMEGA[:, None] * DT
    print("clipped e measured\n", e, "\nanalytic\n", ref, "\nrel err\n", e / ref - 1)
    assert np.all(np.abs(e / ref - 1) <= tol)
    assert side < 1e-12  # straight bounce: no sliding, no spin


@pytest.mark.slow  # the unclipped law is an option; the default clipped law is checked
def test_restitution_unclipped_law(tension_runs):
    """With tension kept, e = exp(-pi zeta / sqrt(1 - zeta^2)) for zeta < 1 (release when the
    vertex leaves the body, after half a damped period). A first-order error in zeta is
    amplified by d ln e / d zeta = -pi / (1 - zeta^2)^1.5; tolerance
    2 zeta omega h (1 + (1 - zeta^2)^-1.5) (0.05 % to 2.4 %). The overdamped face-on case
    (zeta = 1.27) never lets go: at the end of the run it is still in contact, creeping back
    with the overdamped velocity ``v(t) = v_in (r1 e^{r1 t} - r2 e^{r2 t}) / (r1 - r2)``,
    ``r = -omega (zeta -+ sqrt(zeta^2 - 1))``, t from onset (tolerance 1 %)."""
    e, side = rebound(tension_runs.sol)
    under = ZETA < 0.95
    z = np.where(under, ZETA, 0.5)
    ref = e_unclipped(z)
    tol = 2.0 * z * OMEGA[:, None] * DT * (1.0 + (1.0 - z**2) ** -1.5)
    print("unclipped e measured\n", e, "\nanalytic\n", ref, "\nrel err\n", e / ref - 1)
    assert np.all(np.abs(e / ref - 1)[under] <= tol[under])
    z, w = ZETA[0, -1], OMEGA[0]
    r1, r2 = -w * (z - np.sqrt(z**2 - 1)), -w * (z + np.sqrt(z**2 - 1))
    t = (N_STEPS - 2) * DT
    creep = -(r1 * np.exp(r1 * t) - r2 * np.exp(r2 * t)) / (r1 - r2)
    print("overdamped creep", e[0, -1], creep)
    assert abs(e[0, -1] / creep - 1) < 0.01
    assert side < 1e-12


# --------------------------------------------------------------------------------------------
# 2-4. resting, stacked, inclined and colliding grains, stick-slip friction (one batch)

W, H = 0.1, 0.05  # block on the incline (m): low, so it slides without tipping
N_BLOCKS = 4  # blocks per incline (independent, spaced along it), as many as N_STACK
THETA_STICK, THETA_SLIDE = np.deg2rad(20.0), np.deg2rad(35.0)  # tan = 0.36 < f < 0.70
SIDE = 0.1  # stacked squares (m)
N_STACK = 4
GAP = 1e-9  # m, grains start this far above their support


def incline_scene(theta, config, n_blocks=N_BLOCKS):
    """``n_blocks`` W x H blocks at rest just above a kinematic plank inclined at ``theta``
    (rad, surface through the origin); returns ``(scene, q0)``."""
    plank = turn(rect(2.0, 0.1, 0.0, -0.05), theta)
    blocks = [turn(rect(W, H, -0.45 + 0.2 * k, H / 2 + GAP), theta) for k in range(n_blocks)]
    return jb.make_scene(blocks, [plank], config=config)


def stack_scene(config):
    """``N_STACK`` equal squares on the base, every other one shifted by a tenth of a side so
    that no two corners coincide (each interface: one vertex of either block)."""
    squares = [
        rect(SIDE, SIDE, 0.1 * SIDE * (k % 2), SIDE / 2 + k * (SIDE + GAP) + GAP)
        for k in range(N_STACK)
    ]
    return jb.make_scene(squares, [BASE], config=config)


QUAD = np.array([[0.0, 0.0], [0.09, -0.012], [0.105, 0.075], [-0.01, 0.068]])  # convex, CCW


def collision_scene(config, n_grains):
    """``n_grains`` irregular quadrilaterals thrown at a common point off-centre and spinning,
    far above the base (run with ``g = 0``); returns ``(scene, q0, v0)``."""
    ang = 2 * np.pi * np.arange(n_grains) / n_grains
    centres = 0.12 * np.stack([np.cos(ang), np.sin(ang)], 1)
    quads = [turn(QUAD - QUAD.mean(0), 0.7 * k) + c for k, c in enumerate(centres)]
    scene, q0 = jb.make_scene(quads, [BASE - [0.0, 5.0]], config=config)
    aim = -centres + 0.03 * np.stack([-np.sin(ang), np.cos(ang)], 1)  # miss the centre by 3 cm
    v0 = np.concatenate([2.0 * aim, 4.0 * (-1.0) ** np.arange(n_grains)[:, None]], 1)
    return scene.with_params(g=0.0), q0, jnp.asarray(v0)


@pytest.fixture(scope="module")
def friction_runs():
    """Flat plank, sticking incline, sliding incline, stack, and a four-grain collision, all
    ``stick_slip`` with damping (defaults), 0.2 s; every scene has four grains and one
    boundary, so they batch. Returns :class:`Runs` with the final contacts."""
    cfg = jb.PhysicsConfig(friction="stick_slip")
    runs = [incline_scene(th, cfg) + (None,) for th in (0.0, THETA_STICK, THETA_SLIDE)]
    runs.append(stack_scene(cfg) + (None,))
    runs.append(collision_scene(cfg, 4))
    scenes, q0s, v0s = map(list, zip(*runs, strict=True))
    return run_batch(scenes, q0s, v0s, N_STEPS, DT, N_SAVES, contacts=True)


def _contacts(friction_runs, i):
    """The active contacts of run ``i`` at the end, as a dict of numpy arrays."""
    cf = item(friction_runs.cf, i)
    keep = np.asarray(cf.mask)
    return {
        k: np.asarray(getattr(cf, k))[keep]
        for k in ("body_a", "body_b", "depth", "normal_force", "tangential_force", "stick")
    }


def test_resting_depth_is_weight_over_contact_stiffness(friction_runs):
    """Each block on the flat plank rests on its two bottom vertices, each sunk
    ``m g / (2 c) = g / (2 k_c^2)`` (rel. 1e-6)."""
    scenes, sol = friction_runs.scenes, friction_runs.sol
    assert int(sol.status[0]) == 0
    c = _contacts(friction_runs, 0)
    assert np.array_equal(np.sort(c["body_a"]), np.repeat(np.arange(N_BLOCKS), 2))
    assert np.all(c["body_b"] == N_BLOCKS)  # the plank
    depth = G / (2 * K_C**2)
    print("resting depth", c["depth"], "analytic", depth)
    np.testing.assert_allclose(c["depth"], depth, rtol=1e-6)
    mass = np.asarray(scenes[0].shapes.mass[0])
    np.testing.assert_allclose(c["normal_force"], mass * G / 2, rtol=1e-6)


def test_stack_interfaces_carry_the_weight_above(friction_runs):
    """Interface j (counted from the top) of a settled stack of equal squares carries j m g
    (normal forces summed per interface, rel. 1e-4: the stack's slow rocking mode, ~30 Hz and
    lightly damped, is still ringing at 1e-5 m/s); the base's reaction is the total weight
    (downwards, rel. 1e-4) with no net horizontal load."""
    scenes, sol = friction_runs.scenes, friction_runs.sol
    assert int(sol.status[3]) == 0
    c = _contacts(friction_runs, 3)
    mass = float(scenes[3].shapes.mass[0])
    lower = np.minimum(c["body_a"], c["body_b"])  # the block below the interface, or the base
    lower = np.where(np.maximum(c["body_a"], c["body_b"]) == N_STACK, -1, lower)
    for j in range(1, N_STACK + 1):
        here = lower == N_STACK - 1 - j
        load = c["normal_force"][here].sum()
        print(f"interface {j}: {here.sum()} contacts, load {load:.6f} N/m vs {j * mass * G:.6f}")
        assert here.sum() == 2
        np.testing.assert_allclose(load, j * mass * G, rtol=1e-4)
    reaction = np.asarray(friction_runs.reactions[3, 0])  # (Fx, Fy, Mz) on the base
    print("base reaction", reaction)
    np.testing.assert_allclose(reaction[1], -N_STACK * mass * G, rtol=1e-4)
    assert abs(reaction[0]) < 1e-3 * N_STACK * mass * G  # the ringing rocking mode


def _slope_travel(friction_runs, i, theta):
    """Down-slope displacement ``(T, blocks)`` (m) of the blocks of run ``i`` and the times."""
    q0s, sol = friction_runs.q0s, friction_runs.sol
    down = -np.array([np.cos(theta), np.sin(theta)])
    q = np.asarray(sol.q[i])  # (T, blocks, 3)
    return (q[:, :, :2] - np.asarray(q0s[i])[None, :, :2]) @ down, np.asarray(sol.ts[i])


def test_block_sticks_below_the_friction_angle(friction_runs):
    """tan(theta) = 0.36 < f: the blocks only stretch their stick springs. Down-slope drift of
    the centroid = elastic offset ``m g sin(theta) / (n k_t)`` (n = 2) plus the rocking of the
    block under the friction moment, which moves the centroid by a further
    ``kappa_t (H / W)^2`` of it: drift = offset (1 + kappa_t (H/W)^2) within 1 % (measured
    3e-6);
    no creep after 50 ms (< 1e-12 m); every contact sticking with sum F_t = m g sin(theta) and
    sum lambda = m g cos(theta) (rel. 1e-6)."""
    scenes, sol = friction_runs.scenes, friction_runs.sol
    assert int(sol.status[1]) == 0
    s, ts = _slope_travel(friction_runs, 1, THETA_STICK)
    offset = G * np.sin(THETA_STICK) / (2 * KAPPA_T * K_C**2)
    drift = s[-1]
    print(
        "stick drift",
        drift,
        "elastic offset",
        offset,
        "x (1 + kappa (H/W)^2) =",
        offset * (1 + KAPPA_T * (H / W) ** 2),
    )
    np.testing.assert_allclose(drift, offset * (1 + KAPPA_T * (H / W) ** 2), rtol=0.01)
    assert np.all(np.abs(s[-1] - s[ts >= 0.05][0]) < 1e-12)
    c = _contacts(friction_runs, 1)
    assert np.all(c["stick"])
    mass = float(scenes[1].shapes.mass[0])
    for k in range(N_BLOCKS):
        mine = c["body_a"] == k
        assert mine.sum() == 2
        np.testing.assert_allclose(
            -c["tangential_force"][mine].sum(), mass * G * np.sin(THETA_STICK), rtol=1e-6
        )
        np.testing.assert_allclose(
            c["normal_force"][mine].sum(), mass * G * np.cos(THETA_STICK), rtol=1e-6
        )


def _fit_acceleration(s, ts, t_from):
    """Twice the quadratic coefficient of a least-squares fit of ``s(t)`` for ``t >= t_from``."""
    keep = ts >= t_from
    return np.array([2 * np.polyfit(ts[keep], col[keep], 2)[0] for col in s.T])


def test_block_slides_above_the_friction_angle(friction_runs):
    """tan(theta) = 0.70 > f: every contact slips at the cap and the blocks accelerate at
    g (sin(theta) - f cos(theta)) (fit after 20 ms; rel. 1e-4, measured ~1e-14: constant
    forces are integrated exactly by the explicit scheme)."""
    sol = friction_runs.sol
    assert int(sol.status[2]) == 0
    s, ts = _slope_travel(friction_runs, 2, THETA_SLIDE)
    a = _fit_acceleration(s, ts, 0.02)
    a_ref = G * (np.sin(THETA_SLIDE) - F * np.cos(THETA_SLIDE))
    print("stick-slip sliding a", a, "analytic", a_ref)
    np.testing.assert_allclose(a, a_ref, rtol=1e-4)
    c = _contacts(friction_runs, 2)
    assert not np.any(c["stick"])
    np.testing.assert_allclose(-c["tangential_force"], F * c["normal_force"], rtol=1e-12)


def test_regularized_friction_slides_at_the_same_rate(tension_runs):
    """The history-free law ``-f lambda v_t / sqrt(v_t^2 + v_eps^2)`` gives the same sliding
    acceleration once ``v_t >> v_eps`` (fit after 50 ms, v_t > 0.04 m/s; rel. 2 %)."""
    q0s, sol = tension_runs.q0s, tension_runs.sol
    assert int(sol.status[-1]) == 0
    down = -np.array([np.cos(THETA_SLIDE), np.sin(THETA_SLIDE)])
    s = (np.asarray(sol.q[-1, :, :, :2]) - np.asarray(q0s[-1])[None, :, :2]) @ down
    a = _fit_acceleration(s, np.asarray(sol.ts[-1]), 0.05)
    a_ref = G * (np.sin(THETA_SLIDE) - F * np.cos(THETA_SLIDE))
    print("regularized sliding a", a, "analytic", a_ref)
    np.testing.assert_allclose(a, a_ref, rtol=0.02)


def _momenta(scene, q, v):
    """Linear momentum ``(T, 2)`` and angular momentum about the origin ``(T,)`` of the grains,
    ``sum m v`` and ``sum m r x v + J omega``, and a scale ``sum m |r||v| + J |omega|``."""
    g = scene.n_grains
    m = np.asarray(scene.shapes.mass[:g])
    j = np.asarray(scene.shapes.inertia[:g])
    p = np.sum(m[:, None] * v[..., :2], axis=-2)
    r, u = q[..., :2], v[..., :2]
    ang = np.sum(m * (r[..., 0] * u[..., 1] - r[..., 1] * u[..., 0]) + j * v[..., 2], axis=-1)
    scale = np.sum(
        m * np.linalg.norm(r, axis=-1) * np.linalg.norm(u, axis=-1) + j * np.abs(v[..., 2]), axis=-1
    )
    return p, ang, scale


def _check_momenta(scene, q0, v0, q, v):
    """Momenta of every saved frame equal the initial ones to 1e-10 of their scale, and the
    collision happened (velocities changed by > 10 % of their size)."""
    q = np.concatenate([np.asarray(q0)[None], q])
    v = np.concatenate([np.asarray(v0)[None], v])
    p, ang, scale = _momenta(scene, q, v)
    m = np.asarray(scene.shapes.mass[: scene.n_grains])
    p_scale = np.sum(m * np.linalg.norm(np.asarray(v0)[:, :2], axis=1))
    dp = np.abs(p - p[0]).max() / p_scale
    dl = np.abs(ang - ang[0]).max() / scale[0]
    print(f"momentum drift {dp:.2e}, angular momentum drift {dl:.2e}")
    assert dp < 1e-10 and dl < 1e-10
    assert np.abs(v[-1] - v[0]).max() > 0.1 * np.abs(v[0]).max()


def test_collision_with_friction_and_damping_conserves_momenta(friction_runs):
    """Four spinning grains collide with friction and damping (g = 0): contact forces are equal,
    opposite and collinear at P, so the linear momentum and the angular momentum about the
    origin keep their initial values (rel. 1e-10) while energy is lost."""
    scenes, q0s, v0s, sol, _, _ = friction_runs
    assert int(sol.status[4]) == 0
    _check_momenta(scenes[4], q0s[4], v0s[4], np.asarray(sol.q[4]), np.asarray(sol.v[4]))


# --------------------------------------------------------------------------------------------
# 4. conservative contacts: undamped, frictionless bounces and collisions (one batch)

N_ELASTIC, N_SAVES_ELASTIC = 15_000, 3000  # 0.3 s of DT (omega h <= 2 k_c DT = 0.08)
DROP = 0.02  # m, lowest vertex above the base at the start


def bounce_scene(config):
    """A square tilted 20 deg and a quadrilateral tilted -35 deg, far apart, lowest vertex DROP
    above a wide base; returns ``(scene, q0)``."""
    grains = []
    for shape, tilt, x in ((rect(0.1, 0.1), 0.35, -0.6), (QUAD - QUAD.mean(0), -0.6, 0.6)):
        p = turn(shape, tilt)
        grains.append(p + [x, DROP - p[:, 1].min()])
    return jb.make_scene(grains, [rect(2.0, 0.1, 0.0, -0.05)], config=config)


@pytest.fixture(scope="module")
def elastic_runs():
    """Bounces under gravity and a two-grain collision (g = 0), no damping, no friction."""
    cfg = jb.PhysicsConfig(damping=False, friction="none")
    bounce, qb = bounce_scene(cfg)
    collide, qc, vc = collision_scene(cfg, 2)
    scenes, q0s, v0s = [bounce, collide], [qb, qc], [None, vc]
    return run_batch(scenes, q0s, v0s, N_ELASTIC, DT, N_SAVES_ELASTIC)


def test_bounces_without_damping_conserve_energy(elastic_runs):
    """Each grain's energy ``m v^2/2 + J omega^2/2 + m g y`` (y from the base top), sampled
    whenever it is clear of the base, stays within 1e-3 of its start over >= 3 bounces (the
    impacts are eccentric, so spin is exchanged with translation; measured ~1e-4)."""
    scenes, q0s, _, sol, _, _ = elastic_runs
    assert int(sol.status[0]) == 0
    scene = scenes[0]
    q, v = np.asarray(sol.q[0]), np.asarray(sol.v[0])  # (T, 2, 3)
    m, j = np.asarray(scene.shapes.mass[:2]), np.asarray(scene.shapes.inertia[:2])
    energy = 0.5 * m * np.sum(v[..., :2] ** 2, -1) + 0.5 * j * v[..., 2] ** 2 + m * G * q[..., 1]
    rho = np.asarray(scene.shapes.rho[:2])  # (2, 4, 2) body frame
    phi = q[..., 2, None]
    lowest = (q[..., 1, None] + np.sin(phi) * rho[..., 0] + np.cos(phi) * rho[..., 1]).min(-1)
    free = lowest > 0.0  # (T, 2)
    bounces = np.sum(np.diff(free.astype(int), axis=0) == -1, axis=0)
    print("bounces", bounces, "spin range", v[..., 2].min(0), v[..., 2].max(0))
    assert np.all(bounces >= 3)
    assert np.all(np.abs(v[..., 2]).max(0) > 1.0)  # rad/s: the bounces made them spin
    e0 = m * G * np.asarray(q0s[0])[:, 1]  # at rest at the start
    for k in range(2):
        rel = np.abs(energy[free[:, k], k] / e0[k] - 1)
        print(f"grain {k}: max rel energy change when clear of the base {rel.max():.2e}")
        assert rel.max() < 1e-3


def test_collision_without_damping_conserves_momenta(elastic_runs):
    """Two spinning grains collide off-centre, undamped and frictionless (g = 0): linear and
    angular momentum about the origin conserved to 1e-10 relative."""
    scenes, q0s, v0s, sol, _, _ = elastic_runs
    assert int(sol.status[1]) == 0
    _check_momenta(scenes[1], q0s[1], v0s[1], np.asarray(sol.q[1]), np.asarray(sol.v[1]))
