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

Implicit variants (``--integrators``, float64 only: the Newton tolerances 1e-7 are below
float32 round-off of the poses): ``Park.step`` (block Jacobian ``park-block``, fixed point
``park-none``, dense Jacobian ``park-dense`` only for N <= ``--dense-max``, BDF2 with blocks
``bdf2``), default Newton settings, scanned the same way at fixed steps of ``dt_factor`` x the
explicit stable step (``--dt-factors``, default 1 and 4; one compiled program per integrator,
the step is traced). Also reported: Newton iterations per step (``ParkState.total_iters /
steps``), failed Newton steps, and the cost of one Newton iteration measured two ways:
``ms_per_iter = (step time - detection time) / iterations per step``, the slope
``ms_per_iter_unrolled`` of the step time of ``Park(unroll=True, max_iters=k)`` (exactly ``k``
iterations a step) between k = 2 and 8, and, apart, the jitted
residual ``R(q)`` and the increment ``-G^{-1} R`` (residual + block build + 3x3 solves for the
block iteration, residual + a division for the fixed point) at the predictor of the first
step (these derived figures use minimum times: the machine is shared).

    python experiments/bench_step.py [--sizes 250 1000 4000] [--dtypes float32 float64]
        [--integrators explicit park-block park-none bdf2 park-dense] [--dt-factors 1 4]
        [--quick] [--profile]

Prints tables and writes ``experiments/results/bench_step.csv`` and ``.json``; ``--profile``
also times the stages of one step apart (``bench_step_profile.csv``).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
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
IMPLICIT = ("park-block", "park-none", "bdf2", "park-dense")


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
    scene, q0 = jb.make_scene(list(polys), walls, allow_overlap=True)  # a settled bed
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


def scan_steps(scene: jb.Scene, n_steps: int, solver=None):
    """``(kin, solver_state, h) -> (kin, solver_state)``: ``n_steps`` fixed steps of
    `solver` (default semi-implicit Euler; a :class:`Park` takes a ParkState) in a bare
    ``lax.scan`` (what ``jb.solve`` does per step, without diffrax)."""
    from jaxballast.integrators import SemiImplicitEuler

    solver = SemiImplicitEuler() if solver is None else solver

    def run(kin, cs, h):
        def body(carry, _):
            y, c = carry
            y1, _, _, c1, _ = solver.step(None, 0.0 * h, h, y, scene, c, False)
            return (y1, c1), None

        return jax.lax.scan(body, (kin, cs), None, length=n_steps)[0]

    return run


def bench_scan(scene, state, dt, n_steps, repeats) -> dict:
    from jaxballast import Kin

    kin = Kin(state.q, state.v, jnp.zeros((), state.q.dtype))
    h = jnp.asarray(dt, state.q.dtype)
    run, compile_s = _compiled(scan_steps(scene, n_steps), kin, state.contacts, h)
    (y, cs) = run(kin, state.contacts, h)
    times = _times(run, (kin, state.contacts, h), repeats)
    status, rebuilds = int(y.status), int(cs.flags.rebuilds)
    return dict(compile_s=compile_s, times=times, status=status, rebuilds=rebuilds)


def bench_solve(scene, state, dt, n_steps, repeats) -> dict:
    h = jnp.asarray(dt, state.q.dtype)
    fn = lambda st, h: jb.solve(scene, st, n_steps * h, h, max_steps=n_steps + 1)
    run, compile_s = _compiled(fn, state, h)
    times = _times(run, (state, h), repeats)
    return dict(compile_s=compile_s, times=times, status=int(run(state, h).status))


def row(n, dtype, res, n_steps, need, cap, kind, integrator="explicit", dt=None, factor=1) -> dict:
    med, best = statistics.median(res["times"]), min(res["times"])
    return dict(
        kind=kind, N=n, dtype=dtype, steps_per_call=n_steps, compile_s=round(res["compile_s"], 2),
        ms_per_step=round(1e3 * med / n_steps, 3), ms_per_step_min=round(1e3 * best / n_steps, 3),
        body_steps_per_s=round(n * n_steps / med), status=res["status"],
        pairs=need["pairs"], contacts=need["contacts"], candidates=need["candidates"],
        pair_capacity=cap.pairs, contact_capacity=cap.contacts,
        candidate_capacity=cap.candidate_capacity,
        # columns added with the implicit rows (empty for the explicit ones)
        integrator=integrator, dt=dt, dt_factor=factor,
        iters_per_step=res.get("iters_per_step"), failed_steps=res.get("failed"),
        ms_per_iter=res.get("ms_per_iter"), ms_per_iter_unrolled=res.get("ms_per_iter_unrolled"),
        detect_ms=res.get("detect_ms"),
        residual_ms=res.get("residual_ms"), increment_ms=res.get("increment_ms"),
    )  # fmt: skip


# --- implicit steps ----------------------------------------------------------------------------


def implicit_solvers() -> dict:
    """The implicit variants by CLI name (default Newton settings: max_iters 8, kappa 0.05,
    atol = rtol = 1e-7)."""
    from jaxballast import Park

    return {
        "park-block": Park(),
        "park-none": Park(jacobian="none"),
        "bdf2": Park(method="bdf2"),
        "park-dense": Park(jacobian="dense"),
    }


def _repeat(fn, n: int):
    """``fn(q, *rest)`` evaluated ``n`` times in one ``lax.fori_loop``, each evaluation fed
    the last (``q + 1e-300 fn(q)``: the same values, a data dependence so that nothing is
    hoisted), to time it without the dispatch overhead of one small call."""

    def run(q, *rest):
        body = lambda _, q: q + 1e-300 * fn(q, *rest)
        return jax.lax.fori_loop(0, n, body, q)

    return run


def iteration_parts(scene, solver, kin, st, h, n, repeats) -> dict:
    """Minimum ms (the machine is shared: minima are the least noisy) of the parts of the
    first step, each jitted apart and repeated ``n`` times
    in a loop (:func:`_repeat`), at its predictor: the detection (history, predictor, frozen
    contact list), the residual ``R(q)`` and the increment ``-G^{-1} R`` (residual included)
    of `solver`'s iteration matrix."""
    import equinox as eqx

    from jaxballast._contacts import detect as detect_contacts
    from jaxballast._dynamics import all_bodies
    from jaxballast.integrators._park import _history, _increment, park_residual

    def detect(kin, st, h):
        hist = _history(kin.q, kin.v, st, h, solver.method)
        q_all, _ = all_bodies(scene, h, hist.q_pred, kin.v)
        return detect_contacts(scene, q_all, st.contacts)[0], hist

    fc, hist = eqx.filter_jit(detect)(kin, st, h)

    def detect_q(q, st, h):
        fc, _ = detect(dataclasses.replace(kin, q=q), st, h)
        return jnp.zeros_like(q).at[0, 0].set(fc.xi[0] + fc.slot[0])

    resid = lambda q, fc, hist: park_residual(scene, fc, h, q, hist)[0]

    def incr(q, fc, hist):
        return _increment(solver.jacobian, scene, fc, h, q, hist, resid(q, fc, hist))

    def med(fn, args):
        fn = eqx.filter_jit(_repeat(fn, n))
        return round(1e3 * min(_times(fn, args, repeats)) / n, 3)

    q = hist.q_pred
    return dict(
        detect_ms=med(detect_q, (kin.q, st, h)),
        residual_ms=med(resid, (q, fc, hist)),
        increment_ms=med(incr, (q, fc, hist)),
    )


def unrolled_iteration_ms(scene, solver, kin, st, h, n_steps, repeats, ks=(2, 8)) -> float:
    """ms of one Newton iteration inside the step: ``Park(unroll=True, max_iters=k)`` computes
    exactly ``k`` iterations per step, so the slope of the step time between the two ``k``."""
    out = []
    for k in ks:
        fixed = dataclasses.replace(solver, unroll=True, max_iters=k)
        run, _ = _compiled(scan_steps(scene, n_steps, fixed), kin, st, h)
        out.append(min(_times(run, (kin, st, h), repeats)) / n_steps)
    return round(1e3 * (out[1] - out[0]) / (ks[1] - ks[0]), 3)


def bench_park(scene, state, solver, dts, n_steps, repeats, unrolled=False) -> list[dict]:
    """Compile once (the step is traced), then time each step of `dts` (s); with `unrolled`
    also the in-step cost of one iteration (:func:`unrolled_iteration_ms`, first step)."""
    from jaxballast import Kin, park_state

    kin = Kin(state.q, state.v, jnp.zeros((), state.q.dtype))
    hs = [jnp.asarray(dt, state.q.dtype) for dt in dts]
    sts = [park_state(scene, state, h).contacts for h in hs]
    run, compile_s = _compiled(scan_steps(scene, n_steps, solver), kin, sts[0], hs[0])
    out = []
    for i, (h, st) in enumerate(zip(hs, sts, strict=True)):
        y, fin = run(kin, st, h)
        times = _times(run, (kin, st, h), repeats)
        iters = int(fin.total_iters) / int(fin.steps)
        parts = iteration_parts(scene, solver, kin, st, h, n_steps, repeats)
        best = 1e3 * min(times) / n_steps
        res = dict(
            compile_s=compile_s, times=times, status=int(y.status), iters_per_step=round(iters, 3),
            failed=int(fin.failed), ms_per_iter=round((best - parts["detect_ms"]) / iters, 3),
            **parts,
        )  # fmt: skip
        if unrolled and i == 0:
            res["ms_per_iter_unrolled"] = unrolled_iteration_ms(
                scene, solver, kin, st, h, n_steps, repeats
            )
        out.append(res)
    return out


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
    found, _ = C.detect(scene, q_all, cs)
    stages = {
        "refresh_pairs (no rebuild)": (lambda q, c: C.refresh_pairs(scene, q, c), (state.q, cs)),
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
                scene.shapes, scene.params, scene.config, q, v, found, h
            ),  # fmt: skip
            (q_all, v_all),
        ),
        "body_loads (scatter)": (lambda q, c: F.body_loads(scene.n_bodies, q, c), (q_all, cf)),
        "update_contacts (all of the above)": (
            lambda q, v, c: C.update_contacts(scene, q, v, c, h),
            (q_all, v_all, cs),
        ),
        "fresh_loads (detection + forces + loads)": (
            lambda q, v, c: D.fresh_loads(scene, 0.0, q, v, c, h)[0],
            (state.q, state.v, cs),
        ),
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


def print_implicit(rows):
    head = (
        f"{'integrator':>11} {'N':>5} {'dt x':>4} {'compile s':>9} {'ms/step':>8} {'min':>8} "
        f"{'body-steps/s':>12} {'it/step':>7} {'failed':>6} {'ms/it':>7} {'unroll':>7} "
        f"{'detect':>7} {'R ms':>7} {'dq ms':>7} {'status':>6}"
    )
    print(head)
    for r in rows:
        if r["kind"] != "scan":
            continue
        imp = r["integrator"] != "explicit"

        def f(k, w=7, r=r, imp=imp):
            return f"{r[k]:>{w}.3f}" if imp else f"{'-':>{w}}"

        print(
            f"{r['integrator']:>11} {r['N']:>5} {r['dt_factor']:>4} {r['compile_s']:>9.2f} "
            f"{r['ms_per_step']:>8.3f} {r['ms_per_step_min']:>8.3f} {r['body_steps_per_s']:>12,} "
            f"{f('iters_per_step')} {(r['failed_steps'] if imp else '-'):>6} {f('ms_per_iter')} "
            f"{f('ms_per_iter_unrolled') if r['ms_per_iter_unrolled'] is not None else '-':>7} "
            f"{f('detect_ms')} {f('residual_ms')} {f('increment_ms')} {r['status']:>6}"
        )


def write(rows, path: pathlib.Path, meta: dict):
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.with_suffix(".csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    path.with_suffix(".json").write_text(json.dumps(dict(meta=meta, rows=rows), indent=1))


def blocks_cost(rows, meta):
    """Print and record the cost of the blocks per Newton iteration: park-block over
    park-none, from the step times (``ms_per_iter``) and from the parts (``increment_ms``)."""
    imp = {(r["N"], r["dt_factor"], r["integrator"]): r for r in rows if r["kind"] == "scan"}
    for (n, f, name), blk in imp.items():
        fp = imp.get((n, f, "park-none"))
        if name != "park-block" or fp is None:
            continue
        by_step = blk["ms_per_iter"] / fp["ms_per_iter"] - 1.0
        by_parts = blk["increment_ms"] / fp["increment_ms"] - 1.0
        cost = dict(by_step=round(by_step, 3), by_parts=round(by_parts, 3))
        if blk["ms_per_iter_unrolled"] is not None and fp["ms_per_iter_unrolled"] is not None:
            by_unrolled = blk["ms_per_iter_unrolled"] / fp["ms_per_iter_unrolled"] - 1.0
            cost["by_unrolled"] = round(by_unrolled, 3)
        meta[f"block_cost_N{n}_x{f:g}"] = cost
        print(
            f"blocks per Newton iteration at N={n}, dt x{f:g}: {100 * by_step:+.0f} % "
            f"(step time / iterations), {100 * by_parts:+.0f} % (increment timed apart)"
        )
        if "by_unrolled" in cost:
            print(
                f"  fixed-count iterations (slope 2 -> 8): {100 * cost['by_unrolled']:+.0f} % "
                f"({blk['ms_per_iter_unrolled']} vs {fp['ms_per_iter_unrolled']} ms/iter)"
            )


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[250, 1000, 4000])
    parser.add_argument("--dtypes", nargs="+", default=["float32", "float64"])
    parser.add_argument("--steps", type=int, default=20, help="steps per jitted call")
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--quick", action="store_true", help="N=250 and 1000, 3 repeats")
    parser.add_argument("--profile", action="store_true", help="time the stages at N=1000")
    parser.add_argument(
        "--integrators", nargs="+", default=["explicit", *IMPLICIT],
        choices=["explicit", *IMPLICIT], help="explicit: SemiImplicitEuler; others: Park variants",
    )  # fmt: skip
    parser.add_argument("--dt-factors", type=float, nargs="+", default=[1.0, 4.0],
                        help="implicit steps as multiples of the explicit stable step")  # fmt: skip
    parser.add_argument("--dense-max", type=int, default=250, help="largest N for park-dense")
    parser.add_argument("--dense-steps", type=int, default=4, help="steps per call, park-dense")
    parser.add_argument("--cache", type=pathlib.Path, default=CACHE)
    parser.add_argument("--out", type=pathlib.Path, default=RESULTS / "bench_step")
    args = parser.parse_args(argv)
    if args.quick:
        args.sizes, args.repeats = [s for s in args.sizes if s <= 1000] or [250], 3
    meta = dict(
        device=str(jax.devices()[0]), cpus=os.cpu_count(), jax=jax.__version__,
        machine=platform.machine(), xla_flags=os.environ.get("XLA_FLAGS", ""),
        steps_per_call=args.steps, repeats=args.repeats, load_average=os.getloadavg(),
        integrators=args.integrators, dt_factors=args.dt_factors,
    )  # fmt: skip
    print(json.dumps(meta))
    rows, prof = [], []
    for n in args.sizes:
        scene64, state64 = packing(n, args.cache)
        dt = float(jb.stable_step(scene64.params, scene64.shapes, scene64.n_grains))
        scene64, state64, need = sized(scene64, state64, dt)
        meta[f"dt_explicit_N{n}"] = dt
        for dtype in args.dtypes:
            scene, state = cast(scene64, getattr(jnp, dtype)), cast(state64, getattr(jnp, dtype))
            if "explicit" in args.integrators:
                res = bench_scan(scene, state, dt, args.steps, args.repeats)
                rows.append(row(n, dtype, res, args.steps, need, scene.capacity, "scan", dt=dt))
                print_table(rows[-1:]) if len(rows) > 1 else print_table(rows)
            if "explicit" in args.integrators and n == 1000 and dtype == "float64":
                res = bench_solve(scene, state, dt, args.steps, args.repeats)
                rows.append(row(n, dtype, res, args.steps, need, scene.capacity, "solve", dt=dt))
                print_table(rows[-1:])
                if args.profile:
                    prof = profile(scene, state, dt, args.repeats)
            for name in args.integrators:
                if name == "explicit":
                    continue
                if dtype != "float64":
                    print(f"  skip {name} {dtype}: Newton tolerances 1e-7 need float64")
                    continue
                steps, reps = args.steps, args.repeats
                if name == "park-dense":
                    if n > args.dense_max:
                        print(
                            f"  skip park-dense at N={n} > --dense-max {args.dense_max}: "
                            f"the 3N x 3N Jacobian (jacfwd, {3 * n} tangents) per iteration"
                        )
                        continue
                    steps, reps = min(args.dense_steps, steps), min(3, reps)
                dts = [f * dt for f in args.dt_factors]
                solver = implicit_solvers()[name]
                for f, h, res in zip(args.dt_factors, dts,
                                     bench_park(scene, state, solver, dts, steps, reps,
                                                name in ("park-block", "park-none")),
                                     strict=True):  # fmt: skip
                    rows.append(row(n, dtype, res, steps, need, scene.capacity, "scan",
                                    integrator=name, dt=h, factor=f))  # fmt: skip
                    print_implicit(rows[-1:])
    print()
    print_table(rows)
    print()
    print_implicit(rows)
    scan = {
        (r["N"], r["dtype"]): r
        for r in rows
        if r["kind"] == "scan" and r["integrator"] == "explicit"
    }
    for r in rows:
        if r["kind"] == "solve":
            base = scan[(r["N"], r["dtype"])]
            extra = r["ms_per_step"] - base["ms_per_step"]
            meta["solve_overhead_ms_per_step"] = round(extra, 3)
            print(f"diffrax (jb.solve) over lax.scan at N={r['N']}: {extra:+.3f} ms/step "
                  f"({100 * extra / base['ms_per_step']:+.1f} %)")  # fmt: skip
    blocks_cost(rows, meta)
    write(rows, args.out, meta)
    if prof:
        print()
        for p in prof:
            print(f"{p['stage']:>38} {p['ms']:9.3f} ms (min {p['ms_min']:.3f})")
        write(prof, args.out.with_name(args.out.name + "_profile"), meta)
    print(f"wrote {args.out.with_suffix('.csv')}")


if __name__ == "__main__":
    main()
