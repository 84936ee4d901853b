"""Contact bookkeeping: the neighbour list with a skin, friction history keyed by
(pair, vertex), the compact list of active contacts, and the overflow and depth flags.

Slots. Every candidate pair ``p`` (grain-grain pairs from the cell list first, then every
grain-boundary pair) has ``2 V`` slots: direction 0 holds the vertices of ``idx[p, 0]`` inside
``idx[p, 1]``, direction 1 the reverse. Flat slot ``s = (p * 2 + direction) * V + vertex``.
The stick displacement ``xi`` of a slot is carried from step to step while the slot stays in
contact behind the same edge; when the neighbour list is rebuilt the rows are matched by the
pair key ``i * n_grains + j`` (both lists are sorted), and new pairs start at 0.
"""

from __future__ import annotations

import contextlib
import contextvars

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from ._broadphase import Pairs, cell_list_pairs
from ._buffers import nonzero as _nonzero
from ._forces import ContactForces, ContactList, contact_forces
from ._geometry import rotate
from ._narrowphase import (
    WorldShapes,
    bounding_boxes,
    candidate_hits,
    to_world,
    vertex_candidates,
)
from ._scene import Scene

__all__ = [
    "Flags", "ContactState", "init_contacts", "detect", "evaluate", "commit", "update_contacts",
    "refresh_pairs", "all_pairs", "resize_contacts", "overflowed", "with_new_boundaries",
    "MEMBERS", "members_axis", "any_member",
]  # fmt: skip

MEMBERS = "jaxballast_members"  # the axis name of an ensemble's jax.vmap over its members
_MEMBERS_AXIS: contextvars.ContextVar[str | None] = contextvars.ContextVar(
    "jaxballast_members_axis", default=None
)


@contextlib.contextmanager
def members_axis(name: str = MEMBERS):
    """While tracing a ``jax.vmap(..., axis_name=name)`` over the members of an ensemble:
    the neighbour-list rebuild (:func:`refresh_pairs`) is decided batch-wide. Under vmap a
    ``lax.cond`` on one member's predicate becomes a select that computes the rebuild for
    every member at every step; with the axis known, the rebuild is computed only at the
    steps where some member needs it, and each member still takes it only when it needs it
    itself (so every member's run is the run it has on its own). Not for a run that is
    differentiated: a checkpointed adjoint replays the step outside the vmap, where the
    axis is unbound (:func:`jaxballast.ensemble` is not differentiable; the ensemble
    objective does without)."""
    token = _MEMBERS_AXIS.set(name)
    try:
        yield
    finally:
        _MEMBERS_AXIS.reset(token)


def any_member(flag: Bool[Array, ""]) -> Bool[Array, ""]:
    """``flag`` or-ed over the members of the ensemble being traced (:func:`members_axis`:
    the same value for every member), or ``flag`` itself outside one."""
    axis = _MEMBERS_AXIS.get()
    if axis is None:
        return flag
    return jax.lax.psum(flag.astype(jnp.int32), axis) > 0


class Flags(eqx.Module):
    """Diagnostics that travel with the state (failures as values inside jit).

    `pairs_needed`, `cell_needed`, `contacts_needed`, `candidates_needed`: the largest sizes
    seen (compare with the capacities: larger means overflow); `max_ratio`: largest
    ``Delta / delta`` of any contact;
    `deep`: the largest number of vertices in one step found inside another body but deeper
    than its zone (no force); `nonfinite`: a non-finite pose or velocity was produced;
    `rebuilds`: neighbour-list rebuilds so far.
    """

    pairs_needed: Int[Array, ""]
    cell_needed: Int[Array, ""]
    contacts_needed: Int[Array, ""]
    candidates_needed: Int[Array, ""]
    max_ratio: Float[Array, ""]
    deep: Int[Array, ""]
    nonfinite: Bool[Array, ""]
    rebuilds: Int[Array, ""]

    @staticmethod
    def zeros(dtype) -> Flags:
        z = jnp.zeros((), jnp.int32)
        return Flags(z, z, z, z, jnp.zeros((), dtype), z, jnp.zeros((), bool), z)


class ContactState(eqx.Module):
    """What contact detection and friction carry across steps.

    `pairs`: grain-grain neighbour list (cutoff = radii + skin); `q_ref` ``(grains, 3)`` poses
    at the last rebuild; `xi` ``(slots,)`` stick displacement (m); `edge` ``(slots,)`` the edge a
    slot was behind (-1: no contact); `flags`: :class:`Flags`.
    """

    pairs: Pairs
    q_ref: Float[Array, "grains 3"]
    xi: Float[Array, " slots"]
    edge: Int[Array, " slots"]
    flags: Flags


def _n_slots(scene: Scene) -> int:
    n_pairs = scene.capacity.pairs + scene.n_grains * scene.n_boundaries
    return n_pairs * 2 * scene.shapes.max_vertices


def _build_pairs(scene: Scene, q: Float[Array, "grains 3"]) -> Pairs:
    cap = scene.capacity
    return cell_list_pairs(
        q[:, :2],
        scene.shapes.radius[: scene.n_grains],
        jnp.asarray(cap.skin, q.dtype),
        pair_capacity=cap.pairs,
        cell_capacity=cap.cell,
    )


def init_contacts(scene: Scene, q: Float[Array, "grains 3"]) -> ContactState:
    """A fresh contact state for grain poses ``q``: neighbour list built, no history."""
    pairs = _build_pairs(scene, q)
    n = _n_slots(scene)
    flags = _pair_flags(Flags.zeros(q.dtype), pairs)
    return ContactState(pairs, q, jnp.zeros(n, q.dtype), jnp.full(n, -1, jnp.int32), flags)


def _pair_flags(flags: Flags, pairs: Pairs) -> Flags:
    return eqx.tree_at(
        lambda f: (f.pairs_needed, f.cell_needed),
        flags,
        (
            jnp.maximum(flags.pairs_needed, pairs.count.astype(jnp.int32)),
            jnp.maximum(flags.cell_needed, pairs.cell_max.astype(jnp.int32)),
        ),
    )


def _pair_keys(pairs: Pairs, n_grains: int) -> Int[Array, " P"]:
    key = pairs.idx[:, 0] * n_grains + pairs.idx[:, 1]
    return jnp.where(pairs.mask, key, jnp.iinfo(jnp.int32).max)


def _remap(
    scene: Scene, cs: ContactState, new: Pairs
) -> tuple[Float[Array, " s"], Int[Array, " s"]]:
    """Carry slot history from the old pair list to ``new`` (of any capacity) by matching
    sorted pair keys; grain-boundary slots keep their places."""
    width = 2 * scene.shapes.max_vertices
    n_gg = cs.pairs.idx.shape[0] * width
    old_keys = _pair_keys(cs.pairs, scene.n_grains)
    new_keys = _pair_keys(new, scene.n_grains)
    pos = jnp.clip(jnp.searchsorted(old_keys, new_keys), 0, old_keys.shape[0] - 1)
    found = (old_keys[pos] == new_keys) & new.mask
    rows = lambda a: a[:n_gg].reshape(-1, width)
    xi = jnp.where(found[:, None], rows(cs.xi)[pos], 0.0).reshape(-1)
    edge = jnp.where(found[:, None], rows(cs.edge)[pos], -1).reshape(-1)
    return jnp.concatenate([xi, cs.xi[n_gg:]]), jnp.concatenate([edge, cs.edge[n_gg:]])


def refresh_pairs(scene: Scene, q: Float[Array, "grains 3"], cs: ContactState) -> ContactState:
    """Rebuild the neighbour list once any grain has moved more than ``(skin - gap) / 2``: a
    pair left out is then still farther apart than its radii plus the approach gap.

    Bounding circles sit at the centroids, so rotation never invalidates the list."""
    moved = jnp.max(jnp.sum((q[:, :2] - cs.q_ref[:, :2]) ** 2, axis=1))
    need = moved > (0.5 * (scene.capacity.skin - scene.capacity.gap)) ** 2

    def rebuild(cs):
        new = _build_pairs(scene, q)
        xi, edge = _remap(scene, cs, new)
        flags = _pair_flags(cs.flags, new)
        flags = eqx.tree_at(lambda f: f.rebuilds, flags, flags.rebuilds + 1)
        return ContactState(new, q, xi, edge, flags)

    if _MEMBERS_AXIS.get() is None:
        return jax.lax.cond(need, rebuild, lambda cs: cs, cs)

    def where_needed(cs):
        new = rebuild(cs)
        return jax.tree_util.tree_map(lambda a, b: jnp.where(need, a, b), new, cs)

    return jax.lax.cond(any_member(need), where_needed, lambda cs: cs, cs)


def all_pairs(scene: Scene, q_all: Float[Array, "bodies 3"], cs: ContactState):
    """Grain-grain pairs of the neighbour list followed by every grain-boundary pair, with a
    mask: a grain-boundary pair is kept when the grain's bounding circle (plus skin) meets the
    boundary's world bounding box. Returns ``idx (P_all, 2)``, ``mask (P_all,)``."""
    g, nb = scene.n_grains, scene.n_boundaries
    if nb == 0:
        return cs.pairs.idx, cs.pairs.mask
    grains = jnp.repeat(jnp.arange(g), nb)
    bounds = jnp.tile(jnp.arange(g, g + nb), g)
    shapes = scene.shapes
    pts = rotate(q_all[g:, 2, None], shapes.rho[g:]) + q_all[g:, None, :2]
    valid = shapes.vmask[g:, :, None]
    lo = jnp.min(jnp.where(valid, pts, jnp.inf), axis=1)
    hi = jnp.max(jnp.where(valid, pts, -jnp.inf), axis=1)
    c = q_all[:g, None, :2]  # (G, 1, 2), against (1, B, 2) boxes: rows grain-major
    reach = (shapes.radius[:g] + scene.capacity.skin)[:, None, None]
    near = jnp.all((c + reach >= lo[None]) & (c - reach <= hi[None]), axis=-1).reshape(-1)
    gb = jnp.stack([grains, bounds], 1).astype(cs.pairs.idx.dtype)
    idx = jnp.concatenate([cs.pairs.idx, gb])
    return idx, jnp.concatenate([cs.pairs.mask, near])


def _candidates(
    scene: Scene, world: WorldShapes, cs: ContactState, mask
) -> tuple[Bool[Array, "P 2 V"], ...]:
    """:func:`vertex_candidates` of the rows of :func:`all_pairs` (``mask`` its mask), as the
    grain-grain rows and the grain-boundary rows apart (their concatenation is the slot mask;
    :func:`_nonzero` takes the parts): the grain-boundary rows by broadcasting every grain
    against every boundary, without gathers."""
    g, nb = scene.n_grains, scene.n_boundaries
    gap = scene.capacity.gap
    gg = vertex_candidates(world, cs.pairs.idx, cs.pairs.mask, gap)
    if nb == 0:
        return (gg,)
    lo, hi = bounding_boxes(world, gap)
    p, valid = world.p, world.vmask

    def in_box(x, lo, hi):
        return (
            (x[..., 0] >= lo[..., 0])
            & (x[..., 0] <= hi[..., 0])
            & ((x[..., 1] >= lo[..., 1]) & (x[..., 1] <= hi[..., 1]))
        )

    grain_in_bound = in_box(p[:g, None], lo[None, g:, None], hi[None, g:, None]) & valid[:g, None]
    bound_in_grain = in_box(p[None, g:], lo[:g, None, None], hi[:g, None, None]) & valid[None, g:]
    gb = jnp.stack([grain_in_bound, bound_in_grain], axis=2)  # (G, B, 2, V)
    gb = gb.reshape(g * nb, 2, -1) & mask[cs.pairs.idx.shape[0] :, None, None]
    return gg, gb


def detect(
    scene: Scene, q_all: Float[Array, "bodies 3"], cs: ContactState
) -> tuple[ContactList, ContactState]:
    """Find the contacts at body poses ``q_all`` ``(bodies, 3)``: rebuild the neighbour list
    when due, then the compact contact list with the friction history ``xi`` each contact
    carries into the step (its slot's, when the vertex is behind the same edge as before).

    Two compactions keep the cost near the number of contacts: the slots whose vertex lies in
    the other body's bounding box (capacity ``capacity.candidate_capacity``) get the edge test
    of the narrow phase, and the active ones among them form the contact list (capacity
    ``capacity.contacts``). Slots are visited in increasing order, so the list is the one a
    test of every slot would give, sorted by slot (the contacts of one pair are adjacent).

    Returns the list and the contact state with the new pair list and flags (its slot history
    is still that of the last step: :func:`commit` writes the new one)."""
    g = scene.n_grains
    cs = refresh_pairs(scene, q_all[:g], cs)
    idx, mask = all_pairs(scene, q_all, cs)
    world = to_world(scene.shapes, q_all)
    cand = _candidates(scene, world, cs, mask)
    n_slots = sum(c.size for c in cand)
    nv = scene.shapes.max_vertices
    cand_slot = _nonzero(cand, scene.capacity.candidate_capacity)
    cand_in = cand_slot < n_slots
    pair, direction, vertex = _split_slot(jnp.minimum(cand_slot, n_slots - 1), nv)
    owner, other = idx[pair, direction], idx[pair, 1 - direction]
    hits = candidate_hits(
        world, owner, other, vertex, cand_in, scene.config, scene.capacity.gap, direction == 0
    )
    n_cand = cand_slot.shape[0]
    row = _nonzero(hits.active, scene.capacity.contacts)
    in_list = row < n_cand
    r = jnp.minimum(row, n_cand - 1)
    slot = jnp.where(in_list, cand_slot[r], n_slots)
    s = jnp.minimum(slot, n_slots - 1)
    pair, direction, vertex = _split_slot(s, nv)
    edge = jnp.where(in_list, hits.edge[r], 0)
    xi = jnp.where(in_list & (cs.edge[s] == edge), cs.xi[s], 0.0)
    found = ContactList(
        body_a=idx[pair, direction], body_b=idx[pair, 1 - direction], vertex=vertex,
        edge=edge, mask=in_list, xi=xi, pair=jnp.where(in_list, pair, -1), slot=slot,
        touching=in_list & (hits.depth[r] > 0.0),
    )  # fmt: skip
    flags = _contact_flags(cs.flags, hits, sum(jnp.sum(c, dtype=jnp.int32) for c in cand))
    return found, eqx.tree_at(lambda c: c.flags, cs, flags)


def evaluate(
    scene: Scene,
    contacts: ContactList,
    q_all: Float[Array, "bodies 3"],
    v_all: Float[Array, "bodies 3"],
    h: Float[Array, ""],
) -> ContactForces:
    """The forces of a contact list at body poses and velocities ``(bodies, 3)``; ``h`` (s)
    is the step of the stick law (0: no stick increment)."""
    return contact_forces(scene.shapes, scene.params, scene.config, q_all, v_all, contacts, h)


def commit(cs: ContactState, contacts: ContactList, cf: ContactForces) -> ContactState:
    """Write the new stick displacements and edges of the acting contacts to their slots;
    every other slot is reset (no contact, no history)."""
    xi = jnp.zeros_like(cs.xi).at[contacts.slot].set(cf.xi, mode="drop")
    edge = jnp.where(cf.mask, contacts.edge, -1)
    edge = jnp.full_like(cs.edge, -1).at[contacts.slot].set(edge, mode="drop")
    return ContactState(cs.pairs, cs.q_ref, xi, edge, cs.flags)


def update_contacts(
    scene: Scene,
    q_all: Float[Array, "bodies 3"],
    v_all: Float[Array, "bodies 3"],
    cs: ContactState,
    h: Float[Array, ""],
) -> tuple[ContactForces, ContactState]:
    """:func:`detect`, :func:`evaluate` and :func:`commit` in one: the forces at
    ``(q_all, v_all)`` and the contact state after the step."""
    found, cs = detect(scene, q_all, cs)
    cf = evaluate(scene, found, q_all, v_all, h)
    return cf, commit(cs, found, cf)


def _split_slot(s, nv: int):
    """``(pair, direction, vertex)`` of flat slots ``s = (pair * 2 + direction) * V + vertex``
    (``s >= 0``: truncating division, which lowers to fewer operations than ``//``)."""
    s = jnp.asarray(s)
    pair_dir = jax.lax.div(s, jnp.asarray(nv, s.dtype))  # pair * 2 + direction
    two = jnp.asarray(2, s.dtype)
    return jax.lax.div(pair_dir, two), jax.lax.rem(pair_dir, two), s - pair_dir * nv


def _contact_flags(flags: Flags, hits, n_candidates) -> Flags:
    """Sizes and depths seen at this step; ``hits`` are those of the candidate slots (every
    other slot is inactive, not deep, ratio 0)."""
    return eqx.tree_at(
        lambda f: (f.contacts_needed, f.candidates_needed, f.max_ratio, f.deep),
        flags,
        (
            jnp.maximum(flags.contacts_needed, jnp.sum(hits.active).astype(jnp.int32)),
            jnp.maximum(flags.candidates_needed, n_candidates.astype(jnp.int32)),
            jnp.maximum(flags.max_ratio, jnp.max(hits.ratio, initial=0.0)),
            jnp.maximum(flags.deep, jnp.sum(hits.deep).astype(jnp.int32)),
        ),
    )


def resize_contacts(scene: Scene, cs: ContactState) -> ContactState:
    """Move a contact state built for other capacities to ``scene.capacity`` (after growing a
    buffer), keeping the friction history."""
    new = _build_pairs(scene, cs.q_ref)
    xi, edge = _remap(scene, cs, new)
    flags = Flags.zeros(cs.xi.dtype)
    flags = eqx.tree_at(lambda f: f.rebuilds, _pair_flags(flags, new), cs.flags.rebuilds)
    return ContactState(new, cs.q_ref, xi, edge, flags)


def with_new_boundaries(scene: Scene, cs: ContactState, n_old: int) -> ContactState:
    """Move a contact state of a scene with `n_old` boundary bodies to ``scene``, which has
    the same grains and pair capacity and more boundary bodies after them: the grain-grain
    slots and the slots of the old boundaries keep their history, the new ones start
    empty."""
    width = 2 * scene.shapes.max_vertices
    g, nb = scene.n_grains, scene.n_boundaries
    n_gg = cs.pairs.idx.shape[0] * width
    if cs.xi.shape[0] != n_gg + g * n_old * width or nb < n_old:
        raise ValueError(
            f"with_new_boundaries: the contact state has {cs.xi.shape[0]} slots, not those of "
            f"{g} grains and {n_old} boundaries with this pair capacity"
        )

    def grow(a, fill):
        gb = a[n_gg:].reshape(g, n_old, width)
        pad = jnp.full((g, nb - n_old, width), fill, a.dtype)
        return jnp.concatenate([a[:n_gg], jnp.concatenate([gb, pad], axis=1).reshape(-1)])

    return ContactState(cs.pairs, cs.q_ref, grow(cs.xi, 0.0), grow(cs.edge, -1), cs.flags)


def overflowed(scene: Scene, flags: Flags) -> Bool[Array, ""]:
    """Whether any fixed-capacity buffer was too small."""
    cap = scene.capacity
    return (
        (flags.pairs_needed > cap.pairs)
        | (flags.cell_needed > cap.cell)
        | (flags.contacts_needed > cap.contacts)
        | (flags.candidates_needed > cap.candidate_capacity)
    )
