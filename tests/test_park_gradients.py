"""Gradients through a full implicit (Park) run: forward mode (``jax.jvp`` with
``diffrax.ForwardMode``, Newton in a ``lax.while_loop``) and reverse mode (``jax.vjp`` with
``diffrax.RecursiveCheckpointAdjoint(checkpoints)``, ``Park(unroll=True)``: the Newton
iteration is a fixed-count ``lax.scan``), against central finite differences.

The run: three grains start 1 mm above the base of a box that vibrates vertically
(``A sin 2 pi nu t``, Gamma = A (2 pi nu)^2 / g = 8), falling at ``v0``; 300 steps of
0.1 ms (h k_c = 0.2): they land (about 10 ms), bounce and rock on the base through 3 cycles
of 100 Hz. Parameters ``theta = (v0, k_c, beta, nu, A)`` (m/s, rad/s, 1, Hz, m); outputs:
the final poses (9) and the mean centroid height over the last two cycles (saved at every
step): an average over cycles is smoother than a single final state.

Newton tolerances are tight (atol 1e-13 m, rtol 0, kappa 0.01; max_iters 40, never reached):
the Newton error of each step is then near round-off. Both AD and FD differentiate the map
of the iterations actually taken (G is stop-gradiented); only near convergence is that the
derivative of the exact Park solution (the tangents contract at the primal's rate), and
only with the same iteration counts at ``theta +- h`` is the FD quotient free of the
(non-smooth) jump of the Newton error between counts, which a loose tolerance (atol 1e-7)
makes ~1e-7 m, i.e. an FD error of 1e-7/h. The same holds for the contact topology: the
FD test checks the total iteration count and the final contact list at ``theta +- h``.
Units: m, kg per m, s.

Cost: the reverse programs dominate (the unrolled scan computes all 40 iterations of every
step, each with the block build): the reverse-mode tests (the dot test, and the comparison
with one checkpoint per step, a third program) are marked slow; forward mode against finite
differences runs in CI. Measured at load average ~9 on the 2 shared cores: 240 s
without the slow test, 376 s with it (the idle machine was not available).
"""

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import random_convex_polygon

import jaxballast as jb
from jaxballast import Park, park_solve

pytestmark = pytest.mark.optimized  # its forward and reverse runs are long (see conftest.py)

N_STEPS, DT = 300, 1e-4  # 30 ms
THETA = np.array([0.05, 2000.0, 0.9, 100.0, 2e-4])  # v0, k_c, beta, nu, A
NAMES = ("v0", "k_c", "beta", "nu", "A")
LAST = 200  # saved states averaged: the last two cycles of 100 Hz
# refresh="iteration": block Newton with the blocks rebuilt at every iterate. The default
# chord iteration (blocks from the predictor) has the same fixed point, but a step that
# converges in one or two chord iterations leaves its tangent less converged than its
# primal: its FD errors here are ~1.2e-5 in k_c and beta (4e-6 with "iteration").
TIGHT = dict(atol=1e-13, rtol=0.0, kappa=0.01, max_iters=40, refresh="iteration")
GAP = 1e-3  # initial height of the grains' lowest vertices above the base (m)
CHECKPOINTS = (16, N_STEPS + 1)  # few (memory ~ 16 states) and one per step


def _base_scene():
    """Three random convex grains (about 5 cm) 1 mm above the floor of a 0.2 m box whose
    base (boundary 0) may vibrate vertically."""
    rng = np.random.default_rng(3)
    polys = []
    for x in (0.04, 0.1, 0.16):
        p = random_convex_polygon(rng, n_points=8, scale=0.025)
        p = p - p.mean(0) + np.array([x, 0.0])
        polys.append(p - np.array([0.0, p[:, 1].min() - GAP]))
    box = jb.box_polygons(0.2, 0.2, 0.02)
    plain, _ = jb.make_scene(polys, box, max_vertices=8)
    motion = jb.Motion(plain.motion.pose0)
    config = jb.PhysicsConfig(moving_boundaries=True)
    return jb.make_scene(polys, box, max_vertices=8, motion=motion, config=config)


SCENE, Q0 = _base_scene()


def _setup(theta):
    """The scene and initial state of ``theta = (v0, k_c, beta, nu, A)``."""
    v0, k_c, beta, nu, amp = theta
    scene = SCENE.with_params(k_c=k_c, beta=beta)
    m = scene.motion
    scene = eqx.tree_at(
        lambda s: (s.motion.frequency, s.motion.amplitude),
        scene,
        (m.frequency.at[0].set(nu), m.amplitude.at[0, 1].set(amp)),
    )
    v = jnp.zeros_like(Q0).at[:, 1].set(-v0)
    return scene, jb.initial_state(scene, Q0, v)


def _outputs(sol):
    """Final poses (9,) and the mean centroid height over the last `LAST` saves (m)."""
    mean_height = jnp.mean(sol.q[-LAST:, :, 1])
    return jnp.concatenate([sol.final.q.reshape(-1), mean_height[None]])


def _run(theta, solver, adjoint):
    scene, state = _setup(theta)
    sol, park = park_solve(
        scene, state, N_STEPS, DT, solver=solver, n_saves=N_STEPS, adjoint=adjoint
    )
    aux = dict(
        iters=park.total_iters, failed=park.failed, status=sol.status,
        edge=sol.final.contact_state.edge,
    )  # fmt: skip
    return _outputs(sol), aux


FORWARD = Park(**TIGHT)
# the scan always computes max_iters iterations (masked after convergence); 16 is too few here
# (some step needs more: 567 iterations instead of 571, and the dot test then fails at 2e-10)
REVERSE = Park(unroll=True, **TIGHT)


@jax.jit
def _jvp(thetas, tangents):
    """Outputs ``(T, 10)``, their tangents ``(T, 10)`` and aux of parameters ``(T, 5)`` with
    tangents ``(T, 5)`` (a vmapped jvp). One program serves the forward-mode derivatives and
    the finite-difference primals (with zero tangents): a second, primal-only program would
    cost as much to compile as the runs take."""
    f = lambda th: _run(th, FORWARD, diffrax.ForwardMode())
    one = lambda th, t: jax.jvp(f, (th,), (t,), has_aux=True)
    return jax.vmap(one)(thetas, tangents)


def _fd_thetas():
    """The finite-difference parameters: ``THETA +- e_i s THETA_i`` for each parameter and
    relative step ``s`` in 1e-2 ... 1e-8; returns ``(plus, minus, steps)``."""
    rel_steps = 10.0 ** -np.arange(2, 9)
    plus, minus = [], []
    for i in range(5):
        for s in rel_steps:
            e = np.eye(5)[i] * s * THETA[i]
            plus.append(THETA + e)
            minus.append(THETA - e)
    return np.array(plus), np.array(minus), rel_steps


def _vjp(checkpoints):
    @jax.jit
    def vjp(theta, cotangents):
        """Outputs, cotangents ``(K, 5)`` pulled back from ``(K, 10)``, aux."""
        adjoint = diffrax.RecursiveCheckpointAdjoint(checkpoints=checkpoints)
        out, pull, aux = jax.vjp(lambda th: _run(th, REVERSE, adjoint), theta, has_aux=True)
        return out, jax.vmap(lambda w: pull(w)[0])(cotangents), aux

    return vjp


_VJP = {c: _vjp(c) for c in CHECKPOINTS}
N_OUT = 10
RNG = np.random.default_rng(0)
V_DOT = RNG.normal(size=(3, 5)) * THETA  # dot-test tangents (relative changes of theta)
W_DOT = RNG.normal(size=(3, N_OUT))


@pytest.fixture(scope="module")
def derivatives():
    """Forward mode: the Jacobian ``(10, 5)`` (one jvp per parameter) and ``J v`` for the
    dot-test tangents; the primal outputs and aux; the outputs and aux at the
    finite-difference parameters (:func:`_fd_thetas`), all from one batched call."""
    plus, minus, rel_steps = _fd_thetas()
    tangents = np.concatenate([np.eye(5), V_DOT])
    n_t, n_fd = len(tangents), len(plus)
    thetas = np.concatenate([np.tile(THETA, (n_t, 1)), plus, minus])
    tangents = np.concatenate([tangents, np.zeros((2 * n_fd, 5))])
    out, d_out, aux = _jvp(jnp.asarray(thetas), jnp.asarray(tangents))
    out, d_out = np.asarray(out), np.asarray(d_out)
    aux = jax.tree_util.tree_map(np.asarray, aux)
    head = jax.tree_util.tree_map(lambda a: a[0], aux)
    fd = lambda a, b: jax.tree_util.tree_map(lambda x: x[n_t + a : n_t + b], aux)
    return dict(
        fwd=d_out[:5].T, jv=d_out[5:n_t], out=out[0], aux=head, rel_steps=rel_steps,
        plus=(out[n_t : n_t + n_fd], fd(0, n_fd)), minus=(out[n_t + n_fd :], fd(n_fd, 2 * n_fd)),
    )  # fmt: skip


@pytest.fixture(scope="module")
def reverse(derivatives):
    """Reverse mode (16 checkpoints): ``J^T w`` for the dot-test cotangents and the gradient
    of the mean height; the primal outputs and aux; with the forward-mode entries."""
    w = jnp.concatenate([jnp.asarray(W_DOT), jnp.eye(N_OUT)[-1:]])
    out_r, g, aux_r = _VJP[CHECKPOINTS[0]](jnp.asarray(THETA), w)
    g = np.asarray(g)
    return dict(derivatives, jtw=g[:-1], grad=g[-1], out_r=np.asarray(out_r), aux_r=aux_r)


def test_run_is_a_contact_run(derivatives):
    """The scene does what the tests assume: contacts act, Newton converges every step."""
    d = derivatives
    out, aux = d["out"], d["aux"]
    assert int(aux["status"]) == 0 and int(aux["failed"]) == 0
    assert int(jnp.sum(aux["edge"] >= 0)) >= 2  # contacts at the end
    assert int(aux["iters"]) > 1.5 * N_STEPS  # the iteration works (not one increment a step)
    assert np.all(out[1:9:3] < np.asarray(Q0[:, 1]))  # the grains fell and landed


@pytest.mark.slow  # the reverse-mode programs are the largest of the suite (~45 s to compile)
def test_dot_test_forward_equals_reverse(reverse):
    """Both solvers take the same iterations and reach the same state; ``<w, J v>`` (jvp,
    while-loop Newton) equals ``<J^T w, v>`` (vjp, unrolled Newton, 16 checkpoints) to 1e-10
    relative for random ``v``, ``w``; so does the mean height's gradient."""
    d = reverse
    assert int(d["aux"]["iters"]) == int(d["aux_r"]["iters"])
    # the two loops round differently; the bouncing amplifies it (measured 2e-12 m)
    np.testing.assert_allclose(d["out_r"], d["out"], rtol=0, atol=1e-10)
    for v, w, jv, jtw in zip(V_DOT, W_DOT, d["jv"], d["jtw"], strict=True):
        assert float(w @ jv) == pytest.approx(float(jtw @ v), rel=1e-10)
    g, fwd = d["grad"], d["fwd"][-1]  # the mean height's gradient both ways
    np.testing.assert_allclose(g, fwd, rtol=1e-9, atol=1e-12 * np.max(np.abs(fwd)))


@pytest.mark.slow
def test_checkpoints_do_not_change_the_gradient(reverse):
    """Reverse mode with 16 checkpoints (recomputing the steps between them) equals one
    checkpoint per step, to 1e-9 relative (the recomputation is another compiled program:
    round-off differs and grows through the run; measured 5e-11)."""
    w = jnp.eye(N_OUT)[-1:]  # the mean height
    _, g_all, _ = _VJP[CHECKPOINTS[1]](jnp.asarray(THETA), w)
    g = reverse["grad"]
    np.testing.assert_allclose(np.asarray(g_all)[0], g, rtol=1e-9, atol=1e-12 * np.max(np.abs(g)))


def test_matches_central_finite_differences(derivatives):
    """Central FD of every output against every parameter, relative step ``s`` swept 1e-2 ...
    1e-8, error against forward mode as a fraction of the column's largest entry. Where the
    runs at ``theta +- h`` take the same iterations and end with the same contact list the
    error is below 3e-5 over a plateau of two decades (three steps), one decade for ``nu``,
    and its smallest value is below 1e-5.

    Measured (s = 1e-2 ... 1e-8): v0 5.9e-1 3.3e-4 2.9e-8 5.4e-7 3.1e-6 4.7e-5 4.6e-4;
    k_c 1.0e-2 7.8e-4 4.4e-6 5.8e-6 2.4e-5 3.1e-4 3.3e-3; beta 7.9e-4 2.8e-6 4.2e-6 4.1e-6
    4.6e-5 8.4e-4 4.7e-3; nu 7.3e-1 5.4 1.5e-2 9.4e-5 9.5e-7 6.4e-6 7.5e-5; A 6.7e-1 2.8e-8
    6.0e-8 1.1e-7 1.7e-6 2.7e-5 6.4e-4 (the round-off end of the plateau moves between
    versions of the code: k_c at s = 1e-6 was 9.9e-6 in another build, 2.4e-5 here).
    Large steps cross contact events (the iteration counts differ); at small steps the
    error grows like 1/h from a round-off floor of
    about 1e-12 m in the outputs: ``v = (a1/h) q + hq`` loses ``eps |q| / h`` per step and the
    bouncing amplifies it. For ``nu`` the events are crossed down to s = 1e-5 (h = 1 mHz:
    the base phase at 30 ms moves by 2 pi h t = 2e-4 rad), so its plateau is s = 1e-6 ... 1e-7.
    """
    fwd, rel_steps = derivatives["fwd"], derivatives["rel_steps"]
    (op, ap), (om, am) = derivatives["plus"], derivatives["minus"]
    shape = (5, len(rel_steps))
    op, om = np.asarray(op).reshape(*shape, -1), np.asarray(om).reshape(*shape, -1)
    h = (rel_steps[None, :] * THETA[:, None])[..., None]
    fd = (op - om) / (2 * h)  # (5, steps, 10)
    scale = np.max(np.abs(fwd), axis=0)  # per parameter
    err = np.max(np.abs(fd - fwd.T[:, None, :]), axis=-1) / scale[:, None]  # (5, steps)
    same = (np.asarray(ap["iters"]) == np.asarray(am["iters"])).reshape(shape)
    same &= np.all(np.asarray(ap["edge"]) == np.asarray(am["edge"]), axis=-1).reshape(shape)
    same &= (np.asarray(ap["failed"]) == 0).reshape(shape) & (
        np.asarray(am["failed"]) == 0
    ).reshape(shape)
    print("relative FD error (param x step 1e-2..1e-8):\n", np.array2string(err, precision=1))
    print("same iterations and contacts at theta +- h:\n", same)
    for i, name in enumerate(NAMES):
        good = (err[i] < 3e-5) & same[i]
        width = 2 if name == "nu" else 3
        run = np.convolve(good.astype(int), np.ones(width, int), mode="valid")
        assert np.any(run == width), (name, err[i], same[i])
        assert np.min(err[i][same[i]]) < 1e-5, (name, err[i])
