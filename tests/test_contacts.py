"""Contact bookkeeping: capacity growth."""

import jax.numpy as jnp
import numpy as np
import pytest

import jaxballast as jb


def test_capacity_grows_what_overflowed_and_scales_what_it_truncated():
    cap = jb.Capacity(pairs=10, cell=4, contacts=20, candidates=30)
    # only the candidates overflowed: nothing upstream of them, the rest stays
    grown = cap.grown(pairs_needed=5, cell_needed=4, contacts_needed=20, candidates_needed=31)
    assert (grown.pairs, grown.cell, grown.contacts) == (10, 4, 20) and grown.candidates >= 31
    # the cells overflowed 2.25x: the pairs, candidates and contacts seen through them were
    # truncated and are scaled by that ratio (one retry instead of one per stage)
    grown = cap.grown(pairs_needed=5, cell_needed=9, contacts_needed=9, candidates_needed=14)
    assert grown.cell >= 9 and grown.pairs >= 12
    assert grown.contacts >= 21 and grown.candidates >= 32
    assert jb.Capacity(contacts=50).grown(candidates_needed=80).candidates >= 80


@pytest.mark.parametrize("field", ["pairs", "cell", "contacts", "candidates"])
def test_capacity_rejects_non_positive_sizes(field):
    with pytest.raises(ValueError, match=field):
        jb.Capacity(**{field: 0})


# --------------------------------------------------------------------------------------------
# detect -> evaluate -> commit


def _stack():
    """A square resting 1 mm deep on another, the lower one on the floor of a box."""
    from helpers import square

    grains = [square(0.1, 0.0249, 0.05), square(0.1, 0.0739, 0.05)]
    scene, q0 = jb.make_scene(grains, jb.box_polygons(0.2, 0.2, 0.02), allow_overlap=True)
    return scene, jb.initial_state(scene, q0)


def test_detect_evaluate_commit_compose_to_update_contacts():
    import equinox as eqx

    from jaxballast._contacts import commit, detect, evaluate, update_contacts
    from jaxballast._dynamics import all_bodies

    detect, evaluate, commit = map(eqx.filter_jit, (detect, evaluate, commit))
    update_contacts = eqx.filter_jit(update_contacts)
    scene, state = _stack()
    q_all, v_all = all_bodies(scene, state.t, state.q, state.v)
    h = jnp.asarray(1e-4)
    found, cs = detect(scene, q_all, state.contacts)
    assert isinstance(found, jb.ContactList) and int(jnp.sum(found.mask)) >= 4
    # a contact list is sorted by slot, so the contacts of one pair are adjacent
    slots = np.asarray(found.slot)[np.asarray(found.mask)]
    assert np.all(np.diff(slots) > 0)
    cf = evaluate(scene, found, q_all, v_all, h)
    committed = commit(cs, found, cf)
    cf2, cs2 = update_contacts(scene, q_all, v_all, state.contacts, h)
    np.testing.assert_array_equal(np.asarray(cf.force), np.asarray(cf2.force))
    np.testing.assert_array_equal(np.asarray(committed.xi), np.asarray(cs2.xi))
    np.testing.assert_array_equal(np.asarray(committed.edge), np.asarray(cs2.edge))
    # commit writes the history of exactly the acting contacts
    assert int(jnp.sum(committed.edge >= 0)) == int(jnp.sum(cf.mask))
    # a second detect picks the committed stick history back up for the same contacts
    again, _ = detect(scene, q_all, committed)
    np.testing.assert_array_equal(np.asarray(again.xi), np.asarray(cf.xi))


def test_gravity_is_applied_once_and_reactions_balance_the_loads():
    import equinox as eqx

    from jaxballast._dynamics import fresh_loads, mass_matrix

    fresh_loads = eqx.filter_jit(fresh_loads)
    scene, state = _stack()
    off = scene.with_config(gravity=False)
    h = jnp.zeros(())
    with_g = fresh_loads(scene, state.t, state.q, state.v, state.contacts, h)[0]
    without = fresh_loads(off, state.t, state.q, state.v, state.contacts, h)[0]
    m = mass_matrix(scene)
    np.testing.assert_allclose(np.asarray(with_g - without)[:, 1], -np.asarray(m[:, 0]) * 9.81)
    np.testing.assert_allclose(np.asarray(m[:, 2]), np.asarray(scene.shapes.inertia[:2]))
    load, _, reactions, _, _ = fresh_loads(off, state.t, state.q, state.v, state.contacts, h)
    total = jnp.sum(load[:, :2], 0) + jnp.sum(reactions[:, :2], 0)  # Newton's third law
    np.testing.assert_allclose(np.asarray(total), 0.0, atol=1e-9 * float(jnp.abs(load).max()))


def test_an_ensembles_rebuild_is_decided_batch_wide_and_taken_only_where_needed():
    """Under :func:`members_axis` a vmap of :func:`refresh_pairs` over two members, one of
    which has moved past its skin, stays a ``cond`` on the batch-wide need (no select of
    both branches), and each member's contact state is the one it gets on its own."""
    import jax

    from jaxballast._contacts import MEMBERS, members_axis, refresh_pairs

    scene, state = _stack()
    cs = state.contacts
    still = jnp.asarray(state.q)
    moved = still.at[1, 0].add(scene.capacity.skin)  # past half the skin: a rebuild
    qs = jnp.stack([still, moved])
    stack = lambda *a: jnp.stack(a)  # noqa: E731
    css = jax.tree_util.tree_map(stack, cs, cs)

    def batched(qs, css):
        with members_axis():
            return jax.vmap(lambda q, c: refresh_pairs(scene, q, c), axis_name=MEMBERS)(qs, css)

    jaxpr = str(jax.make_jaxpr(batched)(qs, css))
    assert "psum" in jaxpr and "cond[" in jaxpr
    out = batched(qs, css)
    for i, q in enumerate((still, moved)):
        alone = refresh_pairs(scene, q, cs)
        for a, b in zip(jax.tree_util.tree_leaves(alone), jax.tree_util.tree_leaves(out),
                        strict=True):  # fmt: skip
            np.testing.assert_array_equal(np.asarray(b)[i], np.asarray(a))
    assert [int(r) for r in out.flags.rebuilds] == [0, 1]
