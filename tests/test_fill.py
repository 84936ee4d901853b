"""The fill stage: placement without overlap, settling under gravity, one grain to many."""

import dataclasses

import numpy as np
import pytest
import shapely

import jaxballast as jb
from jaxballast import _metrics
from jaxballast.scenes import FillSpec, fill, fill_scene, place_above

pytestmark = pytest.mark.optimized  # its fills run to rest (see conftest.py)


def test_place_above_gives_no_overlap_inside_the_box():
    polys = jb.generate_polygons(40, seed=3)
    placed = place_above(polys, x0=0.0, width=0.5, y0=0.05, gap=0.05, seed=3)
    shapes = [shapely.Polygon(p) for p in placed]
    for i, a in enumerate(shapes):
        assert a.bounds[0] >= 0.0 and a.bounds[2] <= 0.5 and a.bounds[1] >= 0.05
        for b in shapes[i + 1 :]:
            assert a.intersection(b).area == 0.0


def test_place_above_rejects_a_box_narrower_than_a_grain():
    polys = jb.generate_polygons(2, seed=0)
    with pytest.raises(ValueError, match="width"):
        place_above(polys, 0.0, 0.01, 0.0, 0.05, 0)


@pytest.mark.parametrize("field, value", [("n_grains", 0), ("width", -1.0), ("density", 0.0)])
def test_fill_spec_rejects_bad_fields(field, value):
    with pytest.raises(ValueError, match=field):
        FillSpec(**{field: value})


def test_one_grain_settles_on_the_floor():
    scene, state, box = fill_scene(FillSpec(n_grains=1, seed=1))
    run = fill(scene, state, t_max=1.0, n_saves=5)
    sol = run.solution
    assert bool(sol.settled)
    verts = jb.world_vertices(scene.shapes, _all_q(run))[0, : int(scene.shapes.count[0])]
    y_min = float(np.min(verts[:, 1]))
    assert -1e-3 < y_min < 1e-4  # resting on the floor at y = 0, a tiny elastic overlap


@pytest.fixture(scope="module")
def twenty():
    """Twenty grains filled at the default accuracy: ``(scene, state, box, run)``."""
    scene, state, box = fill_scene(FillSpec(n_grains=20, seed=2))
    return scene, state, box, fill(scene, state, t_max=2.0, n_saves=10)


def test_twenty_grains_settle_into_a_bed(twenty):
    scene, state, box, run = twenty
    sol = run.solution
    assert bool(sol.settled) and float(sol.final.t) < 2.0
    q = np.asarray(sol.final.q)
    assert np.all(q[:, 1] > 0.0) and np.all((q[:, 0] > box[0]) & (q[:, 0] < box[2]))
    ke = float(_metrics.kinetic_energy(scene.shapes, _all_v(run)))
    mass = float(np.sum(scene.shapes.mass[:20]))
    assert ke < 0.5 * mass * 0.01**2
    # grains lie in a layer: the bed is lower than the initial stack and no grain overlaps much
    assert float(_metrics.cog_height(scene.shapes, _all_q(run))) < float(np.mean(state.q[:, 1]))
    assert int(sol.final.contacts.flags.deep) == 0


def _all_q(run):
    import jax.numpy as jnp

    return jnp.concatenate([run.final.q, run.scene.motion.pose0])


def _all_v(run):
    import jax.numpy as jnp

    return jnp.concatenate([run.final.v, jnp.zeros_like(run.scene.motion.pose0)])


def _polygons(scene, q_all):
    """World polygons of every body of `scene` at poses `q_all` (grains, then boundaries)."""
    pts = np.asarray(jb.world_vertices(scene.shapes, q_all))
    return [pts[i, :c] for i, c in enumerate(np.asarray(scene.shapes.count))]


def _block_on(grains, walls, params, x0, x1, thickness=0.03):
    """A block from ``x0`` to ``x1`` (m) released flat 1 mm above `grains`, filled until it
    and the grains rest: ``(scene, q0, run)``; the block is the last grain."""
    top = max(float(p[:, 1].max()) for p in grains)
    y0, y1 = top + 1e-3, top + 1e-3 + thickness
    block = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])
    scene, q0 = jb.make_scene(grains + [block], walls, params=params, allow_overlap=True)
    # a cell of the block's size holds every grain under it: room for them from the start
    # (growing it is simulate's retry, tested in test_simulate.py; here it would compile twice)
    cell = max(scene.capacity.cell, len(grains) + 4)
    scene = scene.with_capacity(dataclasses.replace(scene.capacity, cell=cell))
    run = fill(scene, jb.initial_state(scene, q0), t_max=0.6, n_saves=0, accuracy="stable")
    return scene, q0, run  # the stable step: these tests are about contacts, not dissipation


def test_a_block_does_not_sink_into_a_random_bed(twenty):
    """A free rigid block (a sleeper-like body, half the box wide, 3 cm thick) released 1 mm
    above the settled random bed comes to rest on its grains (it may tilt: the surface is
    two grains deep and uneven): no grain is inside it beyond contact depths (1 mm^2 of
    overlap), it stays above the floor by more than a grain size, and no vertex passes its
    zone (simulate raises otherwise)."""
    scene, _, box, run = twenty
    polys = _polygons(run.scene, _all_q(run))
    grains, walls = polys[: scene.n_grains], polys[scene.n_grains :]
    width = box[2] - box[0]
    bed, _, out = _block_on(grains, walls, scene.params, 0.25 * width, 0.75 * width)
    assert int(out.solution.status) == 0 and bool(out.solution.settled)
    final = [shapely.Polygon(p) for p in _polygons(out.scene, _all_q(out))]
    block = final[scene.n_grains]
    assert max(block.intersection(g).area for g in final[: scene.n_grains]) < 1e-6
    assert block.bounds[1] > float(jb.metrics.mean_grain_size(bed))


def test_the_metrics_programs_compiled_once_per_state_match_xlas_defaults(twenty):
    """The programs a run evaluates once per state (jaxballast/_compile.py: contact forces,
    energy, porosity maps, force chains) compile without LLVM's optimisation; on the settled
    bed they give what the same functions compiled with XLA's defaults give."""
    import equinox as eqx
    import jax

    from jaxballast import _simulate
    from jaxballast._compile import ONE_SHOT_OPTIONS

    assert ONE_SHOT_OPTIONS["xla_backend_optimization_level"] == 0
    _, _, box, run = twenty
    scene, final = run.scene, run.final
    cf = jb.metrics.contacts(scene, final)
    ref = eqx.filter_jit(jb.metrics.contacts.__wrapped__)(scene, final)
    assert int(np.sum(np.asarray(cf.mask))) >= scene.n_grains  # a bed: many contacts
    for a, b in zip(jax.tree_util.tree_leaves(cf), jax.tree_util.tree_leaves(ref), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-9, atol=1e-15)
    pairs = [
        (_simulate._energy_of, (scene, final, cf)),
        (_metrics.porosity, (scene.shapes, jb.metrics.bodies(scene, final)[0], np.asarray(box))),
    ]
    for f, args in pairs:
        default = eqx.filter_jit(f.__wrapped__)(*args)
        assert float(f(*args)) == pytest.approx(float(default), rel=1e-9)
    per_grain = jb.metrics.contact_force_per_grain(scene, final, cf)
    default = jax.jit(_metrics.contact_force_per_grain.__wrapped__, static_argnames="n_bodies")(
        scene.n_bodies, cf.body_a, cf.body_b, cf.force, cf.mask
    )
    np.testing.assert_allclose(np.asarray(per_grain), np.asarray(default), rtol=1e-9)
    # inside another program (here a closure over the concrete bed, and under vmap) they are
    # the plain jitted functions: JAX takes compile options on top-level programs only
    inside = jax.jit(lambda: jb.metrics.contacts(scene, final).depth)()
    np.testing.assert_allclose(np.asarray(inside), np.asarray(ref.depth), rtol=1e-9, atol=1e-15)
    twice = jax.tree_util.tree_map(lambda a: np.stack([a, a]), final)
    ke = jax.vmap(lambda s: _simulate._energy_of(scene, s, cf))(twice)
    assert float(ke[1]) == pytest.approx(float(_simulate._energy_of(scene, final, cf)), rel=1e-9)


@pytest.mark.slow  # the block on a random bed is the CI case
def test_a_block_rests_flat_on_a_layer_of_grains():
    """Six hexagons side by side on the floor, each turned by up to 0.02 rad (their top faces
    nearly aligned with each other and with the block), settled; a block half the box wide
    released flat 1 mm above them lands on their top faces and rests there: it tilts by
    less than 0.01 rad (the tops differ by ~0.3 mm over its 18 cm) and its underside stays
    within 0.2 mm of the lowest top it covers."""
    rng = np.random.default_rng(5)
    width, r = 0.36, 0.025
    base = np.stack([np.cos(np.arange(6) * np.pi / 3), np.sin(np.arange(6) * np.pi / 3)], 1)
    grains = []
    for k in range(6):
        a = rng.uniform(-0.02, 0.02)
        p = r * base @ np.array([[np.cos(a), np.sin(a)], [-np.sin(a), np.cos(a)]])
        grains.append(p + np.array([0.03 + k * 0.06, -p[:, 1].min()]))
    walls = jb.box_polygons(width, 0.3, 0.02)
    layer, q0 = jb.make_scene(grains, walls, allow_overlap=True)
    settled = fill(layer, jb.initial_state(layer, q0), t_max=0.6, n_saves=0, accuracy="stable")
    grains = _polygons(settled.scene, _all_q(settled))[:6]
    x0, x1 = 0.25 * width, 0.75 * width
    bed, _, out = _block_on(grains, walls, layer.params, x0, x1)
    assert int(out.solution.status) == 0
    q = np.asarray(out.final.q)
    assert abs(q[-1, 2]) < 0.01, q[-1]
    final = _polygons(out.scene, _all_q(out))
    under = [p for p in final[:6] if p[:, 0].max() > x0 and p[:, 0].min() < x1]
    lowest_top = min(float(p[:, 1].max()) for p in under)
    assert float(final[6][:, 1].min()) > lowest_top - 2e-4
