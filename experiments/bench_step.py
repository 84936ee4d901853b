"""Benchmark of one explicit step (broadphase check + narrow phase + forces + update) on a
settled dense packing, and of the overhead of ``diffrax.diffeqsolve`` over a bare ``lax.scan``.

The packing (:func:`jaxballast.scenes.settled_packing`): 250 grains filled into a box for real
(1 s), the settled bed tiled side by side and stacked into a box wide enough for N grains and
relaxed for 0.1 s. It is built once in float64 and cached (``--cache``). Capacities are sized
from the packing: 1.5x (pairs 1.2x) the sizes a relaxation step needed, so the buffers are
what :func:`jaxballast.simulate` would have grown them to; a run that overflows is reported.

For each N and dtype: ``SemiImplicitEuler.step`` (what ``jb.solve`` calls once per step) is
scanned ``--steps`` times inside one jitted call; compilation is timed apart (lower + compile),
then the median (and the minimum) of ``--repeats`` calls after one warm-up, with
``block_until_ready``. Body-steps/s = N x steps / time. At N = 1000 (float64) the same number
of steps through ``jb.solve`` gives the diffrax overhead per step.

    python experiments/bench_step.py [--sizes 250 1000 4000] [--dtypes float32 float64]
        [--quick] [--profile]

Prints a table and writes ``experiments/results/bench_step.csv`` and ``.json``; ``--profile``
also times the stages of one step apart (``bench_step_profile.csv``).
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import pathlib
import platform
import statistics
import tempfile
import time

import jax

jax.config.update("jax_enable_x64", True)  # float32 runs cast every float array

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import jaxballast as jb  # noqa: E402

RESULTS = pathlib.Path(__file__).parent / "results"
CACHE = pathlib.Path(tempfile.gettempdir()) / "jaxballast-bench"


# --- the packing --------------------------------------------------------------------------------


_BED = []


def packing(n: int, cache: pathlib.Path) -> tuple[jb.Scene, jb.State]:
    """The settled packing of ``n`` grains (float64), built by ``settled_packing`` (one fill of
    250 grains shared by all sizes) or read from the cache (world polygons, box, velocities)."""
    path = cache / f"packing_{n}.npz"
    if not path.exists():
        from jaxballast.scenes._packing import filled_bed, grain_polygons, settled_packing

        t0 = time.perf_counter()
        if not _BED:
            _BED.append(filled_bed())
        scene, state, box = settled_packing(n, bed=_BED[0])
        print(f"  built packing N={n} in {time.perf_counter() - t0:.0f} s")
        polys = grain_polygons(scene, state.q)
        cache.mkdir(parents=True, exist_ok=True)
        np.savez(
            path, n_vertices=[len(p) for p in polys], vertices=np.concatenate(polys),
            box=np.asarray(box), v=np.asarray(state.v),
        )  # fmt: skip
    return _load(path)


def _load(path: pathlib.Path) -> tuple[jb.Scene, jb.State]:
    d = np.load(path)
    polys = np.split(d["vertices"], np.cumsum(d["n_vertices"])[:-1])
    x0, y0, x1, y1 = d["box"]
    walls = jb.box_polygons(x1 - x0, y1 - y0, thickness=0.05 * (x1 - x0))
    scene, q0 = jb.make_scene(list(polys), walls)
    # make_scene puts each body frame at its centroid with angle 0: the same bodies, same
    # poses as in the packing, so only the velocities need restoring.
    return scene, jb.initial_state(scene, q0, jnp.asarray(d["v"]))


def sized(scene: jb.Scene, state: jb.State, dt: float) -> tuple[jb.Scene, jb.State, dict]:
    """The scene with capacities sized from the sizes 20 steps needed (grown to fit first)."""
    run = jb.simulate(scene, state, 20 * dt, dt)
    f = run.final.contacts.flags
    need = dict(
        pairs=int(f.pairs_needed), cell=int(f.cell_needed), contacts=int(f.contacts_needed),
        candidates=int(f.candidates_needed),
    )  # fmt: skip
    cap = jb.Capacity(
        pairs=int(1.2 * need["pairs"]) + 16,
        cell=need["cell"] + 2,
        skin=scene.capacity.skin,
        contacts=int(1.5 * need["contacts"]) + 32,
        candidates=int(1.5 * need["candidates"]) + 32,
    )
    scene = scene.with_capacity(cap)
    return scene, jb.initial_state(scene, state.q, state.v), need


def cast(tree, dtype):
    """Every floating array of ``tree`` in ``dtype``."""
    to = lambda a: a.astype(dtype) if jnp.issubdtype(jnp.asarray(a).dtype, jnp.floating) else a
    return jax.tree_util.tree_map(to, tree)


# --- timing ------------------------------------------------------------------------------------


def _times(fn, args, repeats: int) -> list[float]:
    jax.block_until_ready(fn(*args))
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        out.append(time.perf_counter() - t0)
    return out


def _compiled(fn, *args):
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    return compiled, time.perf_counter() - t0


def scan_steps(scene: jb.Scene, n_steps: int):
    """``(kin, contacts, h) -> (kin, contacts)``: ``n_steps`` semi-implicit Euler steps in a
    bare ``lax.scan`` (what ``jb.solve`` does per step, without diffrax)."""
    from jaxballast.integrators import SemiImplicitEuler

    solver = SemiImplicitEuler()

    def run(kin, cs, h):
        def body(carry, _):
            y, c = carry
            y1, _, _, c1, _ = solver.step(None, 0.0 * h, h, y, scene, c, False)
            return (y1, c1), None

        return jax.lax.scan(body, (kin, cs), None, length=n_steps)[0]

    return run


def bench_scan(scene, state, dt, n_steps, repeats) -> dict:
    from jaxballast._dynamics import Kin

    kin = Kin(state.q, state.v, jnp.zeros((), state.q.dtype))
    h = jnp.asarray(dt, state.q.dtype)
    run, compile_s = _compiled(scan_steps(scene, n_steps), kin, state.contacts, h)
    (y, cs) = run(kin, state.contacts, h)
    times = _times(run, (kin, state.contacts, h), repeats)
    status, rebuilds = int(y.status), int(cs.flags.rebuilds)
    return dict(compile_s=compile_s, times=times, status=status, rebuilds=rebuilds)


def bench_solve(scene, state, dt, n_steps, repeats) -> dict:
    h = jnp.asarray(dt, state.q.dtype)
    fn = lambda st, h: jb.solve(scene, st, n_steps, h)
    run, compile_s = _compiled(fn, state, h)
    times = _times(run, (state, h), repeats)
    return dict(compile_s=compile_s, times=times, status=int(run(state, h).status))


def row(n, dtype, res, n_steps, need, cap, kind) -> dict:
    med, best = statistics.median(res["times"]), min(res["times"])
    return dict(
        kind=kind, N=n, dtype=dtype, steps_per_call=n_steps, compile_s=round(res["compile_s"], 2),
        ms_per_step=round(1e3 * med / n_steps, 3), ms_per_step_min=round(1e3 * best / n_steps, 3),
        body_steps_per_s=round(n * n_steps / med), status=res["status"],
        pairs=need["pairs"], contacts=need["contacts"], candidates=need["candidates"],
        pair_capacity=cap.pairs, contact_capacity=cap.contacts,
        candidate_capacity=cap.candidate_capacity,
    )  # fmt: skip


# --- stage profile -----------------------------------------------------------------------------


def profile(scene, state, dt, repeats) -> list[dict]:
    """Time the stages of one step apart (each jitted alone; fusion across stages is lost, so
    the parts add up to more than the whole)."""
    from jaxballast import _contacts as C
    from jaxballast import _dynamics as D
    from jaxballast import _forces as F
    from jaxballast import _narrowphase as NP

    h = jnp.asarray(dt, state.q.dtype)
    cs = state.contacts
    q_all, v_all = D.all_bodies(scene, state.t, state.q, state.v)
    world = NP.to_world(scene.shapes, q_all)
    idx, mask = C.all_pairs(scene, q_all, cs)
    cand = NP.vertex_candidates(world, idx, mask)
    n_slots, nv = cand.size, scene.shapes.max_vertices
    k_cap = scene.capacity.candidate_capacity
    cand_slot = C._nonzero(cand, k_cap)

    def hits_of(w, idx, cand_slot):
        p, d, v = C._split_slot(jnp.minimum(cand_slot, n_slots - 1), nv)
        return NP.candidate_hits(w, idx[p, d], idx[p, 1 - d], v, cand_slot < n_slots, scene.config)

    hits = hits_of(world, idx, cand_slot)
    cf, _ = C.update_contacts(scene, q_all, v_all, cs, h)
    stages = {
        "maybe_rebuild (no rebuild)": (lambda q, c: C._maybe_rebuild(scene, q, c), (state.q, cs)),
        "neighbour list build (on rebuild)": (lambda q: C._build_pairs(scene, q), (state.q,)),
        "to_world": (lambda q: NP.to_world(scene.shapes, q), (q_all,)),
        "all_pairs (grain-boundary mask)": (lambda q, c: C.all_pairs(scene, q, c), (q_all, cs)),
        "vertex_candidates (box filter)": (NP.vertex_candidates, (world, idx, mask)),
        "compaction of candidates": (lambda c: C._nonzero(c, k_cap), (cand,)),
        "candidate_hits (edge tests)": (hits_of, (world, idx, cand_slot)),
        "compaction of contacts": (
            lambda a: C._nonzero(a, scene.capacity.contacts),
            (hits.active,),
        ),
        "contact_forces": (
            lambda q, v: F.contact_forces(
                scene.shapes,
                scene.params,
                scene.config,
                q,
                v,
                cf.body_a,
                cf.body_b,
                jnp.zeros_like(cf.body_a),
                jnp.zeros_like(cf.body_a),
                cf.mask,
                cf.xi,
                h,
            ),  # fmt: skip
            (q_all, v_all),
        ),
        "body_loads (scatter)": (lambda q, c: F.body_loads(scene.n_bodies, q, c), (q_all, cf)),
        "update_contacts (all of the above)": (
            lambda q, v, c: C.update_contacts(scene, q, v, c, h),
            (q_all, v_all, cs),
        ),
        "loads": (lambda q, v, c: D.loads(scene, 0.0, q, v, c, h), (state.q, state.v, cs)),
    }
    out = []
    for name, (fn, args) in stages.items():
        times = _times(jax.jit(fn), args, repeats)
        out.append(dict(stage=name, ms=round(1e3 * statistics.median(times), 3),
                        ms_min=round(1e3 * min(times), 3)))  # fmt: skip
    return out


# --- output ------------------------------------------------------------------------------------


def print_table(rows):
    head = (
        f"{'kind':>6} {'N':>6} {'dtype':>8} {'compile s':>9} {'ms/step':>8} {'min':>8} "
        f"{'body-steps/s':>13} {'contacts':>8} {'cand':>6} {'status':>6}"
    )
    print(head)
    for r in rows:
        print(
            f"{r['kind']:>6} {r['N']:>6} {r['dtype']:>8} {r['compile_s']:>9.2f} "
            f"{r['ms_per_step']:>8.3f} {r['ms_per_step_min']:>8.3f} {r['body_steps_per_s']:>13,} "
            f"{r['contacts']:>8} {r['candidates']:>6} {r['status']:>6}"
        )


def write(rows, path: pathlib.Path, meta: dict):
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.with_suffix(".csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    path.with_suffix(".json").write_text(json.dumps(dict(meta=meta, rows=rows), indent=1))


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[250, 1000, 4000])
    parser.add_argument("--dtypes", nargs="+", default=["float32", "float64"])
    parser.add_argument("--steps", type=int, default=20, help="steps per jitted call")
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--quick", action="store_true", help="N=250 and 1000, 3 repeats")
    parser.add_argument("--profile", action="store_true", help="time the stages at N=1000")
    parser.add_argument("--cache", type=pathlib.Path, default=CACHE)
    parser.add_argument("--out", type=pathlib.Path, default=RESULTS / "bench_step")
    args = parser.parse_args(argv)
    if args.quick:
        args.sizes, args.repeats = [s for s in args.sizes if s <= 1000] or [250], 3
    meta = dict(
        device=str(jax.devices()[0]), cpus=os.cpu_count(), jax=jax.__version__,
        machine=platform.machine(), xla_flags=os.environ.get("XLA_FLAGS", ""),
        steps_per_call=args.steps, repeats=args.repeats,
    )  # fmt: skip
    print(json.dumps(meta))
    rows, prof = [], []
    for n in args.sizes:
        scene64, state64 = packing(n, args.cache)
        dt = float(jb.stable_step(scene64.params, scene64.shapes, scene64.n_grains))
        scene64, state64, need = sized(scene64, state64, dt)
        for dtype in args.dtypes:
            scene, state = cast(scene64, getattr(jnp, dtype)), cast(state64, getattr(jnp, dtype))
            res = bench_scan(scene, state, dt, args.steps, args.repeats)
            rows.append(row(n, dtype, res, args.steps, need, scene.capacity, "scan"))
            print_table(rows[-1:]) if len(rows) > 1 else print_table(rows)
            if n == 1000 and dtype == "float64":
                res = bench_solve(scene, state, dt, args.steps, args.repeats)
                rows.append(row(n, dtype, res, args.steps, need, scene.capacity, "solve"))
                print_table(rows[-1:])
                if args.profile:
                    prof = profile(scene, state, dt, args.repeats)
    print()
    print_table(rows)
    scan = {(r["N"], r["dtype"]): r for r in rows if r["kind"] == "scan"}
    for r in rows:
        if r["kind"] == "solve":
            base = scan[(r["N"], r["dtype"])]
            extra = r["ms_per_step"] - base["ms_per_step"]
            meta["solve_overhead_ms_per_step"] = round(extra, 3)
            print(f"diffrax (jb.solve) over lax.scan at N={r['N']}: {extra:+.3f} ms/step "
                  f"({100 * extra / base['ms_per_step']:+.1f} %)")  # fmt: skip
    write(rows, args.out, meta)
    if prof:
        print()
        for p in prof:
            print(f"{p['stage']:>38} {p['ms']:9.3f} ms (min {p['ms_min']:.3f})")
        write(prof, args.out.with_name(args.out.name + "_profile"), meta)
    print(f"wrote {args.out.with_suffix('.csv')}")


if __name__ == "__main__":
    main()
