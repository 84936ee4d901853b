"""The fill stage: placement without overlap, settling under gravity, one grain to many."""

import numpy as np
import pytest
import shapely

import jaxballast as jb
from jaxballast import _metrics
from jaxballast.scenes import FillSpec, fill, fill_scene, place_above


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


def test_twenty_grains_settle_into_a_bed():
    scene, state, box = fill_scene(FillSpec(n_grains=20, seed=2))
    run = fill(scene, state, t_max=2.0, n_saves=10)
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
