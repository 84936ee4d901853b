"""What accuracy costs in time: CPU time of a box fill against integration accuracy (paper
Fig. 6), against the contact frequency ``k_c`` (Fig. 7), and the error of each run on the
outcomes a user reads (Pareto front), for the explicit, Park (block / fixed-point / dense
Jacobian, fixed and adaptive step), BDF2 and diffrax Kvaerno5 integrators.

    python experiments/accuracy_vs_time/run.py --preset smoke|small|paper [--n N] [--t-end T]

Writes ``results/<preset>.csv`` (one row per run), ``results/<preset>.json`` (metadata and
the rows), ``results/<preset>_table.md`` and ``fig6_<preset>.png``, ``fig7_<preset>.png``,
``pareto_<preset>.png`` next to this file (``--out`` elsewhere).

**Runs.** Every run of a preset starts from the same grains and placement
(:func:`jaxballast.scenes.fill_scene`) and integrates to ``t_end`` in *chunks*: calls of
``jb.solve`` / ``park_solve`` of a fixed number of steps ``CHUNK`` with a traced ``dt``, so
each variant compiles once per scene whatever its step (a continued Park run carries its
:class:`ParkState`, history and counters included). The states at ``save_dt`` intervals
over the first ``traj_t`` seconds are kept for the trajectory error. Fixed steps are
``dt = save_dt / (CHUNK p)`` for integers ``p`` (so every run passes through the save
times). Adaptive runs call ``park_solve`` with a ``diffrax.PIDController`` once per save
interval (first step ``save_dt / ADAPT_STEPS``).

**Timing.** The first chunk of each variant is run once before timing (compilation apart);
then the whole run is timed with ``time.perf_counter`` (wall) and ``time.process_time``
(CPU of this process, all threads), after ``block_until_ready``. The 1-minute load average
is recorded before and after each run.

**Errors** against the preset's reference run (a tight run of one variant, see PRESETS):
final centre-of-gravity height (m), porosity of the reference bed region (-), mean surface
height (m; the settlement error is the same number, the initial surface being common), and
the trajectory error: the largest over grains and saved times ``t <= traj_t`` of the
position error (m). The chaos floor is the same error between the reference and a rerun of
it with one grain displaced by ``perturb`` (m).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import math
import os
import platform
import sys
import time
from pathlib import Path

import diffrax
import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import jaxballast as jb  # noqa: E402
from jaxballast import (  # noqa: E402
    HARD,
    Park,
    _metrics,  # noqa: E402
    park_solve,
)
from jaxballast._config import Capacity  # noqa: E402
from jaxballast._dynamics import all_bodies  # noqa: E402
from jaxballast.scenes import FillSpec, fill_scene  # noqa: E402

HERE = Path(__file__).resolve().parent
CHUNK = 20  # fixed steps per jitted call (static: one compile per variant)
ADAPT_STEPS = 50  # an adaptive call's first step is save_dt / ADAPT_STEPS
ADAPT_MAX_STEPS = 20_000  # accepted + rejected steps per adaptive call (one save interval)
KV_MAX_STEPS = 2_000  # the same for Kvaerno5 (~0.1-0.3 s a step at 30 grains)
SHORT = 64  # status bit (this script's): an adaptive call ended before its interval did
TIMEOUT = 128  # status bit (this script's): the run was stopped after `max_wall` seconds
STOP = int(HARD) | SHORT | TIMEOUT
COLUMNS = [
    "preset", "figure", "variant", "label", "n_grains", "friction", "k_c", "dt", "rtol",
    "t_end", "status", "finished", "wall_s", "cpu_s", "compile_s", "load_before",
    "load_after", "steps", "accepted", "rejected", "newton_iters", "iters_per_step",
    "newton_failed", "time_per_step_ms", "time_per_iter_ms", "cog_height", "porosity",
    "surface_height", "err_cog", "err_porosity", "err_surface", "err_traj",
]  # fmt: skip


# --- variants -------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Variant:
    """One integrator configuration. `kind`: ``"explicit"`` (semi-implicit Euler),
    ``"park"`` (Park / BDF2 with `jacobian` and `method`), ``"kvaerno5"``
    (``jaxballast.integrators.reference_solve``); `adaptive`: a PID controller at `rtol`
    (Park) instead of fixed steps."""

    name: str
    kind: str
    jacobian: str = "block"
    method: str = "park"
    adaptive: bool = False


VARIANTS = {
    "explicit": Variant("explicit", "explicit"),
    "park_block": Variant("park_block", "park", "block"),
    "park_block_adaptive": Variant("park_block_adaptive", "park", "block", adaptive=True),
    "park_none": Variant("park_none", "park", "none"),
    "park_dense": Variant("park_dense", "park", "dense"),
    "bdf2_block": Variant("bdf2_block", "park", "block", "bdf2"),
    "kvaerno5": Variant("kvaerno5", "kvaerno5", adaptive=True),
}

# Each preset: the scene, the Fig. 6 runs (fixed step: multipliers p, dt = save_dt/(CHUNK p);
# adaptive: rtol), the Fig. 7 runs (k_c values; explicit at the largest ladder step <=
# stable_step, implicit at IMPLICIT_MULT times that step, rounded to the ladder), the
# reference (variant, p) and the perturbation of the chaos floor.
PRESETS = {
    "smoke": dict(
        n=4, t_end=0.08, save_dt=0.01, traj_t=0.06, friction="regularized",
        fig6={"explicit": [4, 8], "park_block": [2, 4], "park_none": [2, 4],
              "park_dense": [2, 4], "bdf2_block": [2, 4], "park_block_adaptive": [1e-3],
              "kvaerno5": [1e-4]},
        fig7=dict(k_c=[2000.0, 4000.0], variants=["explicit", "park_block"]),
        reference=("park_block", 16), perturb=1e-9,
    ),
    "small": dict(
        n=30, t_end=0.5, save_dt=0.01, traj_t=0.1, friction="regularized", max_wall=90.0,
        fig6={"explicit": [4, 8, 16], "park_block": [1, 2, 4, 8], "park_none": [1, 2, 4],
              "park_dense": [1, 2], "bdf2_block": [1, 2, 4],
              "park_block_adaptive": [1e-2, 1e-3], "kvaerno5": [1e-3]},
        fig7=dict(k_c=[1000.0, 2000.0, 5000.0, 10000.0],
                  variants=["explicit", "park_block", "bdf2_block"]),
        reference=("park_block", 32), perturb=1e-9,
    ),
    "paper": dict(
        n=100, t_end=0.5, save_dt=0.01, traj_t=0.1, friction="stick_slip", max_wall=120.0,
        fig6={"explicit": [4, 8, 16], "park_block": [1, 2, 4], "park_none": [2, 4],
              "bdf2_block": [2, 4], "park_block_adaptive": [1e-2]},
        fig7=dict(k_c=[1000.0, 2000.0, 5000.0],
                  variants=["explicit", "park_block", "bdf2_block"]),
        reference=("park_block", 16), perturb=1e-9,
    ),
}  # fmt: skip
IMPLICIT_MULT = 4  # implicit step of Fig. 7 = this times the explicit stable step
FIG7_REF_MULT = 4  # Fig. 7 reference: explicit at the stable step / this (no chaos floor)


# --- scene ----------------------------------------------------------------------------------


def build_scene(n: int, friction: str, k_c: float = 2000.0, seed: int = 0):
    """The fill scene of `n` grains (default grading) with generous buffers (every run
    asserts no overflow). Returns ``(scene, state, box)``."""
    spec = FillSpec(n_grains=n, seed=seed)
    cap = Capacity(pairs=6 * n + 32, cell=16, skin=0.002, contacts=6 * n + 64,
                   candidates=12 * n + 128)  # fmt: skip
    return fill_scene(
        spec, params=jb.Params(k_c=k_c), config=jb.PhysicsConfig(friction=friction),
        capacity=cap,
    )  # fmt: skip


def ladder_dt(save_dt: float, p: int) -> float:
    """The fixed step (s) with ``CHUNK p`` steps per save interval."""
    return save_dt / (CHUNK * p)


def stable_p(scene, save_dt: float) -> int:
    """The smallest ladder multiplier whose step is <= ``jb.stable_step``."""
    h = float(jb.stable_step(scene))
    return max(1, math.ceil(save_dt / (CHUNK * h) - 1e-9))


# --- integration in chunks --------------------------------------------------------------------


class Runner:
    """Advances a state by whole save intervals with one variant; accumulates the status
    bits and the step and Newton counters."""

    def __init__(self, variant: Variant, scene, dt: float | None, rtol: float | None):
        self.v, self.scene, self.dt, self.rtol = variant, scene, dt, rtol
        self.status, self.calls_steps, self.accepted, self.rejected = 0, 0, 0, 0
        self.park = None
        if variant.kind == "park":
            tight = 1e-9 if variant.adaptive else 1e-7  # Newton below the controller's tol
            self.solver = Park(jacobian=variant.jacobian, method=variant.method,
                               atol=tight, rtol=tight)  # fmt: skip

    def advance(self, state, interval: float):
        """`state` (a :class:`jb.State`, contacts a ContactState or ParkState) one save
        interval of `interval` s further."""
        if self.v.kind == "explicit":
            return self._fixed_explicit(state, interval)
        if self.v.kind == "kvaerno5":
            return self._kvaerno(state, interval)
        if self.v.adaptive:
            return self._adaptive(state, interval)
        return self._fixed_park(state, interval)

    def _n_calls(self, interval):
        n = round(interval / (CHUNK * self.dt))
        assert abs(n * CHUNK * self.dt - interval) < 1e-9 * interval, (interval, self.dt)
        return n

    def _fixed_explicit(self, state, interval):
        for _ in range(self._n_calls(interval)):
            sol = jb.solve(self.scene, state, CHUNK * self.dt, self.dt, max_steps=CHUNK + 1)
            self.status |= int(sol.status)
            self.calls_steps += CHUNK
            state = sol.final
        return state

    def _park_call(self, state, n, dt, **kw):
        dt = jnp.asarray(dt, state.q.dtype)  # traced (a python float would recompile)
        sol, park = park_solve(self.scene, state, n, dt, solver=self.solver, **kw)
        self.status |= int(sol.status)
        self.park = park
        return sol, jb.State(sol.final.t, sol.final.q, sol.final.v, park)

    def _fixed_park(self, state, interval):
        for _ in range(self._n_calls(interval)):
            _, state = self._park_call(state, CHUNK, self.dt)
            self.calls_steps += CHUNK
        return state

    def _adaptive(self, state, interval):
        ctrl = diffrax.PIDController(
            rtol=jnp.asarray(self.rtol), atol=jnp.asarray(self.rtol * 1e-2), pcoeff=0.3,
            icoeff=0.3, dtmin=jnp.asarray(1e-8), force_dtmin=True,
        )  # fmt: skip
        t1 = state.t + interval
        sol, state = self._park_call(
            state, ADAPT_STEPS, interval / ADAPT_STEPS, stepsize_controller=ctrl,
            max_steps=ADAPT_MAX_STEPS,
        )  # fmt: skip
        self.calls_steps += int(sol.steps)
        if abs(float(state.t) - float(t1)) > 1e-9:
            self.status |= SHORT
        return state

    def _kvaerno(self, state, interval):
        from jaxballast import reference_solve

        t1 = float(state.t) + interval
        sol, stats = reference_solve(
            self.scene, state, t1, rtol=self.rtol, atol=self.rtol * 1e-2,
            max_steps=KV_MAX_STEPS,
        )  # fmt: skip
        if abs(float(sol.final.t) - t1) > 1e-9 or int(stats["result"]) != 0:
            self.status |= SHORT
        self.status |= int(sol.status)
        self.accepted += int(stats["accepted"])
        self.rejected += int(stats["rejected"])
        self.calls_steps += int(stats["steps"])
        return sol.final

    def counters(self) -> dict:
        """Steps, accepted / rejected steps and Newton counters of the run so far."""
        out = dict(steps=self.calls_steps, accepted=self.accepted, rejected=self.rejected,
                   newton_iters=None, newton_failed=None, iters_per_step=None)  # fmt: skip
        if self.park is not None:
            acc = int(self.park.steps)
            out.update(accepted=acc, rejected=self.calls_steps - acc if self.v.adaptive else 0,
                       newton_iters=int(self.park.total_iters),
                       newton_failed=int(self.park.failed),
                       iters_per_step=int(self.park.total_iters) / max(acc, 1))  # fmt: skip
        elif self.v.kind == "explicit":
            out.update(accepted=self.calls_steps)
        return out


def integrate(
    runner: Runner, state, t_end: float, save_dt: float, traj_t: float, max_wall: float = math.inf
):
    """Integrate to `t_end` in save intervals (stopping after `max_wall` s of wall time).
    Returns the final state and the grain positions ``(T, grains, 2)`` at the save times
    ``<= traj_t``."""
    n_int = round(t_end / save_dt)
    n_traj = round(traj_t / save_dt)
    traj = []
    w0 = time.perf_counter()
    for k in range(n_int):
        state = runner.advance(state, save_dt)
        if time.perf_counter() - w0 > max_wall and k < n_int - 1:
            runner.status |= TIMEOUT
        if runner.status & STOP:
            break
        if k < n_traj:
            traj.append(np.asarray(state.q[:, :2]))
    jax.block_until_ready(state.q)
    return state, np.stack(traj) if traj else np.zeros((0,) + state.q[:, :2].shape)


def _load() -> float:
    return os.getloadavg()[0]


def timed_run(variant, scene, state, dt, rtol, cfg, warm: set):
    """One run: warm up (compile) the variant once per scene, then integrate and time it.
    Returns ``(final state, trajectory, row dict)``."""
    key = (variant.name, id(scene))
    compile_s = 0.0
    if key not in warm:
        t0 = time.perf_counter()
        r = Runner(variant, scene, dt, rtol)
        s1 = r.advance(state, cfg["save_dt"])  # compiles the ContactState start
        jax.block_until_ready(r.advance(s1, cfg["save_dt"]).q)  # and the continuation
        compile_s = time.perf_counter() - t0
        warm.add(key)
    runner = Runner(variant, scene, dt, rtol)
    load0 = _load()
    w0, c0 = time.perf_counter(), time.process_time()
    final, traj = integrate(
        runner, state, cfg["t_end"], cfg["save_dt"], cfg["traj_t"], cfg.get("max_wall", math.inf)
    )
    wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    cnt = runner.counters()
    finished = abs(float(final.t) - cfg["t_end"]) < 1e-9 and not runner.status & STOP
    iters = cnt["newton_iters"]
    row = dict(
        variant=variant.name, n_grains=scene.n_grains, k_c=float(scene.params.k_c), dt=dt,
        rtol=rtol, t_end=cfg["t_end"], status=runner.status, finished=finished, wall_s=wall,
        cpu_s=cpu, compile_s=compile_s, load_before=load0, load_after=_load(), **cnt,
        time_per_step_ms=1e3 * wall / max(cnt["accepted"] or cnt["steps"], 1),
        time_per_iter_ms=1e3 * wall / iters if iters else None,
    )  # fmt: skip
    return final, traj, row


# --- outcomes and errors ----------------------------------------------------------------------


def outcomes(scene, state, x_edges, region) -> dict:
    """cog height (m), porosity of `region` (-) and mean surface height (m) of `state`."""
    q_all, _ = all_bodies(scene, state.t, state.q, state.v)
    h = _metrics.surface_height(scene.shapes, q_all, x_edges)
    return dict(
        cog_height=float(_metrics.cog_height(scene.shapes, q_all)),
        porosity=float(_metrics.porosity(scene.shapes, q_all, jnp.asarray(region))),
        surface_height=float(jnp.mean(jnp.where(jnp.isfinite(h), h, 0.0))),
    )


def bed_geometry(scene, state, box):
    """Columns (about one mean grain size wide) and the bed region ``(x0, y0, x1, h - d)``
    from a (reference) final state."""
    x0, y0, x1, _ = box
    d = float(2.0 * jnp.mean(scene.shapes.radius[: scene.n_grains]))
    x_edges = jnp.linspace(x0, x1, max(1, round((x1 - x0) / d)) + 1)
    q_all, _ = all_bodies(scene, state.t, state.q, state.v)
    h = _metrics.surface_height(scene.shapes, q_all, x_edges)
    height = float(jnp.mean(jnp.where(jnp.isfinite(h), h, 0.0)))
    return x_edges, (x0, y0, x1, max(height - d, y0 + 0.5 * d))


def errors(out: dict, traj, ref_out: dict, ref_traj) -> dict:
    """Absolute errors of the outcomes and the trajectory error (m) against the reference."""
    names = {"cog_height": "err_cog", "porosity": "err_porosity", "surface_height": "err_surface"}
    e = {err: abs(out[k] - ref_out[k]) for k, err in names.items()}
    n = min(len(traj), len(ref_traj))
    e["err_traj"] = (
        float(np.max(np.linalg.norm(traj[:n] - ref_traj[:n], axis=-1))) if n else math.nan
    )
    return e


# --- the study --------------------------------------------------------------------------------


def _has_kvaerno() -> bool:
    try:
        from jaxballast import reference_solve  # noqa: F401
    except ImportError:
        return False
    return True


def _perturbed(state, dx: float):
    """`state` with grain 0 moved by `dx` (m) in x."""
    return dataclasses.replace(state, q=state.q.at[0, 0].add(dx))


def _run_set(cfg, scene, state, box, runs, figure, preset, warm, log, ref, floor=True):
    """The reference ``ref = (variant, p)`` of `scene` and (with `floor`) its chaos floor,
    then `runs` [(variant, dt, rtol)]. Returns rows (with errors)."""
    rv, rp = ref
    ref_dt = ladder_dt(cfg["save_dt"], rp)
    ref_final, ref_traj, ref_row = timed_run(VARIANTS[rv], scene, state, ref_dt, None, cfg, warm)
    x_edges, region = bed_geometry(scene, ref_final, box)
    ref_out = outcomes(scene, ref_final, x_edges, region)
    rows = [dict(ref_row, label="reference", **ref_out, **errors(ref_out, ref_traj, ref_out,
                                                                  ref_traj))]  # fmt: skip
    log(rows[-1])
    if floor:
        pert = _perturbed(state, cfg["perturb"])
        p_final, p_traj, p_row = timed_run(VARIANTS[rv], scene, pert, ref_dt, None, cfg, warm)
        p_out = outcomes(scene, p_final, x_edges, region)
        rows.append(dict(p_row, label="chaos_floor", **p_out,
                         **errors(p_out, p_traj, ref_out, ref_traj)))  # fmt: skip
        log(rows[-1])
    for name, dt, rtol in runs:
        try:
            final, traj, row = timed_run(VARIANTS[name], scene, state, dt, rtol, cfg, warm)
        except Exception as exc:  # noqa: BLE001 - record and go on (e.g. a missing variant)
            rows.append(dict(variant=name, label=f"error: {type(exc).__name__}: {exc}"[:200],
                             dt=dt, rtol=rtol, n_grains=scene.n_grains,
                             k_c=float(scene.params.k_c), finished=False))  # fmt: skip
            log(rows[-1])
            continue
        out = outcomes(scene, final, x_edges, region)
        rows.append(dict(row, label="run", **out, **errors(out, traj, ref_out, ref_traj)))
        log(rows[-1])
    for r in rows:
        r.update(preset=preset, figure=figure, friction=cfg["friction"])
    return rows


def fig6_runs(cfg, kvaerno_ok: bool):
    """[(variant, dt, rtol)] of Fig. 6."""
    runs = []
    for name, points in cfg["fig6"].items():
        v = VARIANTS[name]
        if v.kind == "kvaerno5" and not kvaerno_ok:
            runs += [(name, None, r) for r in points[:1]]  # recorded as an error row
            continue
        for x in points:
            runs.append((name, None, x) if v.adaptive else (name, ladder_dt(cfg["save_dt"], x),
                                                             None))  # fmt: skip
    return runs


def fig7_runs(cfg, scene):
    """[(variant, dt, rtol)] of Fig. 7 at the scene's k_c: explicit at the largest ladder
    step <= stable_step, implicit at IMPLICIT_MULT times it (on the ladder)."""
    p = stable_p(scene, cfg["save_dt"])
    runs = []
    for name in cfg["fig7"]["variants"]:
        q = p if VARIANTS[name].kind == "explicit" else max(1, round(p / IMPLICIT_MULT))
        runs.append((name, ladder_dt(cfg["save_dt"], q), None))
    return runs


def study(
    preset: str,
    n: int | None = None,
    t_end: float | None = None,
    out: Path = HERE,
    figures: tuple[str, ...] = ("fig6", "fig7"),
    quiet: bool = False,
    **overrides,
) -> list[dict]:
    """Run a preset (entries of its config replaced by `overrides`, e.g. ``fig6={...}``);
    write the CSV, JSON, table and figures under `out`. Returns the rows."""
    cfg = dict(PRESETS[preset], **overrides)
    if n is not None:
        cfg["n"] = n
    if t_end is not None:
        cfg["t_end"] = t_end
    cfg["traj_t"] = min(cfg["traj_t"], cfg["t_end"])
    log = (lambda r: None) if quiet else _log
    warm: set = set()
    kv = _has_kvaerno()
    rows: list[dict] = []
    t0 = time.perf_counter()
    if "fig6" in figures:
        scene, state, box = build_scene(cfg["n"], cfg["friction"])
        rows += _run_set(cfg, scene, state, box, fig6_runs(cfg, kv), "fig6", preset, warm, log,
                         cfg["reference"])  # fmt: skip
        write_results(rows, cfg, preset, out, time.perf_counter() - t0, kv)  # partial
    if "fig7" in figures:
        for k_c in cfg["fig7"]["k_c"]:
            scene, state, box = build_scene(cfg["n"], cfg["friction"], k_c=k_c)
            ref = ("explicit", FIG7_REF_MULT * stable_p(scene, cfg["save_dt"]))
            rows += _run_set(cfg, scene, state, box, fig7_runs(cfg, scene), "fig7", preset,
                             warm, log, ref, floor=False)  # fmt: skip
            write_results(rows, cfg, preset, out, time.perf_counter() - t0, kv)  # partial
    total = time.perf_counter() - t0
    write_results(rows, cfg, preset, out, total, kv)
    return rows


def _log(r: dict):
    keys = ("figure", "variant", "label", "k_c", "dt", "rtol", "status", "wall_s", "steps",
            "iters_per_step", "err_cog", "err_traj")  # fmt: skip
    print("  ".join(f"{k}={_fmt(r.get(k))}" for k in keys), flush=True)


def _fmt(x):
    return f"{x:.4g}" if isinstance(x, float) else str(x)


# --- output ---------------------------------------------------------------------------------


def write_results(rows, cfg, preset, out: Path, total_s: float, kvaerno_ok: bool):
    """CSV, JSON metadata, markdown table and the three figures."""
    res = out / "results"
    res.mkdir(parents=True, exist_ok=True)
    with open(res / f"{preset}.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=COLUMNS, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: r.get(k) for k in COLUMNS})
    meta = dict(
        preset=preset, config={k: v for k, v in cfg.items()}, chunk=CHUNK,
        implicit_mult=IMPLICIT_MULT, jax=jax.__version__, python=sys.version.split()[0],
        machine=platform.platform(), processor=platform.processor(), cpus=os.cpu_count(),
        load_end=os.getloadavg(), total_wall_s=total_s, kvaerno5_available=kvaerno_ok,
        date=time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
    )  # fmt: skip
    (res / f"{preset}.json").write_text(json.dumps(dict(meta=meta, rows=rows), indent=1,
                                                   default=str))  # fmt: skip
    (res / f"{preset}_table.md").write_text(markdown_table(rows))
    plot_all(rows, preset, out)


def markdown_table(rows) -> str:
    """The results as a markdown table."""
    head = ["fig", "variant", "run", "k_c", "dt (s)", "rtol", "status", "wall s", "cpu s",
            "steps", "rej", "it/step", "fail", "ms/iter", "err cog (m)", "err poros",
            "err surf (m)", "err traj (m)"]  # fmt: skip
    keys = ["figure", "variant", "label", "k_c", "dt", "rtol", "status", "wall_s", "cpu_s",
            "steps", "rejected", "iters_per_step", "newton_failed", "time_per_iter_ms",
            "err_cog", "err_porosity", "err_surface", "err_traj"]  # fmt: skip
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = []
        for k in keys:
            x = r.get(k)
            cells.append("" if x is None else (f"{x:.3g}" if isinstance(x, float) else str(x)))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _ok(r):
    return r.get("label") == "run" and r.get("finished")


def plot_all(rows, preset, out: Path):
    """fig6 (CPU time against step / tolerance), fig7 (against k_c) and the Pareto plot
    (error against CPU time, four outcomes, chaos floor dashed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    f6 = [r for r in rows if r.get("figure") == "fig6"]
    names = list(dict.fromkeys(r["variant"] for r in f6 if _ok(r)))
    if f6:
        fig, ax = plt.subplots(1, 2, figsize=(10, 4))
        for name in names:
            rs = [r for r in f6 if _ok(r) and r["variant"] == name]
            fixed = [r for r in rs if r.get("dt")]
            adapt = [r for r in rs if r.get("rtol")]
            if fixed:
                ax[0].loglog([r["dt"] for r in fixed], [r["cpu_s"] for r in fixed], "o-",
                             label=name)  # fmt: skip
            if adapt:
                ax[1].loglog([r["rtol"] for r in adapt], [r["cpu_s"] for r in adapt], "s-",
                             label=name)  # fmt: skip
        ax[0].set(xlabel="step size h (s)", ylabel="CPU time (s)", title="fixed step")
        ax[1].set(xlabel="rtol", ylabel="CPU time (s)", title="adaptive")
        for a in ax:
            if a.get_legend_handles_labels()[0]:
                a.legend(fontsize=7)
            a.grid(True, which="both", alpha=0.3)
        fig.suptitle(f"Fig. 6 ({preset}): CPU time vs accuracy, {f6[0]['n_grains']} grains")
        fig.tight_layout()
        fig.savefig(out / f"fig6_{preset}.png", dpi=110)
        plt.close(fig)
        _pareto(plt, f6, names, preset, out)
    f7 = [r for r in rows if r.get("figure") == "fig7" and _ok(r)]
    if f7:
        fig, ax = plt.subplots(figsize=(5.5, 4))
        for name in dict.fromkeys(r["variant"] for r in f7):
            rs = sorted((r for r in f7 if r["variant"] == name), key=lambda r: r["k_c"])
            ax.loglog([r["k_c"] for r in rs], [r["cpu_s"] for r in rs], "o-", label=name)
        ax.set(xlabel="k_c (rad/s)", ylabel="CPU time (s)",
               title=f"Fig. 7 ({preset}): CPU time vs contact frequency")  # fmt: skip
        ax.legend(fontsize=7)
        ax.grid(True, which="both", alpha=0.3)
        fig.tight_layout()
        fig.savefig(out / f"fig7_{preset}.png", dpi=110)
        plt.close(fig)


def _pareto(plt, f6, names, preset, out):
    floor = next((r for r in f6 if r.get("label") == "chaos_floor"), None)
    errs = [
        ("err_traj", "trajectory, first 0.1 s (m)"),
        ("err_cog", "final cog height (m)"),
        ("err_porosity", "porosity (-)"),
        ("err_surface", "surface height (m)"),
    ]
    fig, axs = plt.subplots(2, 2, figsize=(10, 8))
    for ax, (k, lab) in zip(axs.flat, errs, strict=True):
        for name in names:
            rs = sorted((r for r in f6 if _ok(r) and r["variant"] == name and r[k] is not None),
                        key=lambda r: r["cpu_s"])  # fmt: skip
            ax.loglog([r["cpu_s"] for r in rs], [max(r[k], 1e-16) for r in rs], "o-",
                      label=name)  # fmt: skip
        if floor is not None and floor.get(k):
            ax.axhline(floor[k], ls="--", c="k", lw=1, label="chaos floor")
        ax.set(xlabel="CPU time (s)", ylabel=f"error: {lab}")
        ax.grid(True, which="both", alpha=0.3)
    axs[0, 0].legend(fontsize=7)
    fig.suptitle(f"Error vs CPU time ({preset})")
    fig.tight_layout()
    fig.savefig(out / f"pareto_{preset}.png", dpi=110)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--preset", choices=sorted(PRESETS), default="smoke")
    ap.add_argument("--n", type=int, default=None, help="grains (overrides the preset)")
    ap.add_argument("--t-end", type=float, default=None, help="model time (s)")
    ap.add_argument("--figures", default="fig6,fig7", help="comma list: fig6,fig7")
    ap.add_argument("--out", type=Path, default=HERE)
    a = ap.parse_args(argv)
    t0 = time.perf_counter()
    study(a.preset, a.n, a.t_end, a.out, tuple(a.figures.split(",")))
    print(f"total {time.perf_counter() - t0:.1f} s", flush=True)


if __name__ == "__main__":
    main()
