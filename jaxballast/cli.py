"""The ``jaxballast`` command. ``jaxballast fill`` drops grains into a box until they settle,
prints headline metrics and writes pictures, metrics and the final state.

The metrics are the library's (:mod:`jaxballast.metrics`), porosity in its bed region; the
series are saved inside the solve (``simulate(..., series=True)``). A bed lower than one grain
size has no region (porosity ``null``).

Checks and safety. Every argument is checked before anything is simulated, and a bad one
ends the command with exit code 2 and a one-line message that names the option: a number
out of its range; an ``--out`` that is a file, already holds a result (without
``--overwrite``) or lies in a folder that cannot be written; a ``--t-max`` shorter than one
time step, or one that would need more than :data:`MAX_STEPS` steps at the step that
``--k-c`` sets; a parameter the library refuses. The four outputs are written into a fresh
temporary folder next to ``--out`` and moved into place only once all four are complete, so a
result folder holds a whole result or is left as it was: a failure or Ctrl-C while writing
leaves no partial output and no temporary file. Ctrl-C ends the command with exit code 130.

This is a thin edge: it calls the library and never the reverse.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import math
import os
import shutil
import sys
import tempfile
import time
from collections.abc import Sequence
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from ._compile import one_shot_filter_jit
from ._timestep import DEFAULT_ACCURACY, step_for

__all__ = ["main", "build_parser", "OUTPUTS", "MAX_STEPS"]

OUTPUTS = ("fill.png", "series.png", "metrics.json", "state.npz")

MAX_STEPS = 200_000_000
"""The most time steps (``--t-max`` over the step) that ``jaxballast fill`` agrees to run:
about a day of wall time for a small scene; more is surely a mistaken ``--t-max`` or
``--k-c``."""


# --------------------------------------------------------------------------------------------
# Arguments


def _ranged(kind, low, high=math.inf, low_open=False, unit=""):
    """An argparse type: a `kind` (int or float) in ``[low, high]`` (``(low, high]`` with
    `low_open`); the error message states the allowed range."""
    bracket = "(" if low_open else "["
    hi = "inf)" if high == math.inf else f"{high:g}]"
    what = "an integer" if kind is int else "a number"
    allowed = f"{what} in {bracket}{low:g}, {hi}" + (f" {unit}" if unit else "")

    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be {allowed}; got {text!r}") from None
        ok = math.isfinite(value) and (value > low if low_open else value >= low) and value <= high
        if not ok:
            raise argparse.ArgumentTypeError(f"must be {allowed}; got {text!r}")
        return value

    parse.__name__ = kind.__name__  # argparse names the type in some messages
    return parse


_NUMBERS = (  # option, type, default, help
    ("--n", _ranged(int, 1, 100_000), 300, "number of grains"),
    ("--seed", _ranged(int, 0, 2**31 - 1), 0, "seed of the grain shapes and placement"),
    ("--t-max", _ranged(float, 0, 1e4, low_open=True, unit="s"), 3.0,
     "model time limit (s); the run stops earlier once the grains have settled"),
    ("--k-c", _ranged(float, 0, 1e6, low_open=True, unit="rad/s"), 2000.0,
     "partial contact frequency k_c (rad/s)"),
    ("--beta", _ranged(float, 0, 10), 0.9, "contact damping as a fraction of critical"),
    ("--friction", _ranged(float, 0, 10), 0.6, "Coulomb friction coefficient"),
)  # fmt: skip


def _add_fill_args(p: argparse.ArgumentParser):
    for option, kind, default, text in _NUMBERS:
        p.add_argument(option, type=kind, default=default, help=f"{text} (default {default:g})")
    prec = p.add_mutually_exclusive_group()
    prec.add_argument(
        "--float64", dest="float64", action="store_true", default=True,
        help="compute in float64 (default)",
    )  # fmt: skip
    prec.add_argument(
        "--float32", dest="float64", action="store_false",
        help="compute in float32 (faster, less accurate)",
    )  # fmt: skip
    p.add_argument(
        "--accuracy", type=_accuracy, default=DEFAULT_ACCURACY, metavar="TOL|stable",
        help="relative error allowed in an impact's restitution and energy, which sets the "
        f"time step (default {DEFAULT_ACCURACY:g}; smaller is slower); 'stable': the "
        "largest stable step, fastest, with restitution far below the force law's",
    )  # fmt: skip
    p.add_argument(
        "--color", choices=("force", "speed"), default="force",
        help="colour grains by summed contact force or by speed (default force)",
    )  # fmt: skip
    p.add_argument(
        "--out", type=Path, default=Path("runs/fill"), help="output folder (default runs/fill)"
    )
    p.add_argument("--overwrite", action="store_true", help="replace an existing result")
    p.add_argument(
        "--progress", action=argparse.BooleanOptionalAction, default=True,
        help="show a progress bar (default on)",
    )  # fmt: skip


def build_parser() -> argparse.ArgumentParser:
    """The ``jaxballast`` argument parser (subcommand ``fill``)."""
    parser = argparse.ArgumentParser(
        prog="jaxballast", description="Simulate railway ballast as rigid polygonal grains."
    )
    parser.add_argument("--version", action="version", version=f"jaxballast {_package_version()}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    fill = sub.add_parser(
        "fill", help="drop grains into a box until they settle",
        description="Drop grains into a box under gravity until they settle or --t-max; print "
        "headline metrics and write fill.png, series.png, metrics.json and state.npz to --out.",
    )  # fmt: skip
    _add_fill_args(fill)
    fill.set_defaults(func=run_fill)
    run = sub.add_parser(
        "run", help="run the stages of a TOML scene file",
        description="Run the stages of a scene file (jaxballast.scenefile: a fill, then "
        "compactions); print each stage's headline metrics and write metrics.json (the scene "
        "and every stage's metrics), series.csv (every stage's series, with a stage column), "
        "state.npz (the final state, and the series again as NPZ: jaxballast.load_series), "
        "final.png (the bed coloured by contact force, with the force chains), series.png "
        "(the series against time, stages marked), porosity_map.png, with [output] "
        "porosity_grid local_porosity.npz, and with --animate and --vtk animation.gif and "
        "final.vtu to --out. Checkpoints go to OUT.checkpoints/ "
        "while it runs (--resume continues from them).",
    )  # fmt: skip
    run.add_argument("scene", type=Path, help="the TOML scene file")
    run.add_argument("--out", type=Path, default=Path("runs/scene"), help="result folder")
    run.add_argument("--overwrite", action="store_true", help="replace an existing result")
    run.add_argument("--float32", action="store_true", help="simulate in float32")
    run.add_argument("--progress", action="store_true", help="show a progress bar")
    run.add_argument(
        "--animate", action="store_true",
        help="also write animation.gif: the grains at every saved time, coloured by speed",
    )  # fmt: skip
    run.add_argument(
        "--animation-format", choices=("gif", "mp4"), default="gif",
        help="the animation's file: animation.gif, or animation.mp4 (needs ffmpeg on the PATH)",
    )  # fmt: skip
    run.add_argument(
        "--animate-by", choices=("speed", "force"), default="speed",
        help="what --animate colours the grains by: speed, or summed contact force with the "
        "force chains drawn (normal forces exact; friction springs taken at rest per frame)",
    )  # fmt: skip
    run.add_argument(
        "--checkpoint-every", type=float, default=None, metavar="SECONDS",
        help="write a checkpoint to OUT.checkpoints/ once model time advances this much "
        "(default: after the first chunk, then every 10 s of wall-clock time); Ctrl-C "
        "leaves one too",
    )  # fmt: skip
    run.add_argument(
        "--resume", action="store_true",
        help="continue the unfinished run whose checkpoints are in OUT.checkpoints/",
    )  # fmt: skip
    run.add_argument(
        "--vtk", action="store_true",
        help="also write final.vtu (ParaView): the bodies as polygons, the contacts as lines",
    )  # fmt: skip
    run.set_defaults(func=run_scene)
    tune = sub.add_parser(
        "tune", help="tune a scene file's vibration by gradients",
        description="Run the fill stage of a scene file, then tune the frequency and amplitude "
        "of its first compaction's vibration (a vertical base without one) within the [tune] "
        "table's bounds and peak-acceleration limit, by adam on the gradient of the change of "
        "the centre-of-gravity height; print every iteration and write tune.json (the scene, "
        "the path, the best point), tune.csv (the path) and tune.png (the objective against "
        "iteration and the path in the frequency-amplitude plane) to --out.",
    )  # fmt: skip
    tune.add_argument("scene", type=Path, help="the TOML scene file, with a [tune] table")
    tune.add_argument("--out", type=Path, default=Path("runs/tune"), help="result folder")
    tune.add_argument("--overwrite", action="store_true", help="replace an existing result")
    tune.add_argument(
        "--iterations", type=int, default=None, help="override [tune] iterations (>= 1)"
    )  # fmt: skip
    tune.set_defaults(func=run_tune)
    return parser


def _package_version() -> str:
    """The installed distribution's version (``0+unknown`` when it is not installed)."""
    try:
        return version("jaxballast")
    except PackageNotFoundError:
        return "0+unknown"


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line ``jaxballast ARGS``. **Returns:** the exit code (0 fine, 1 the
    result could not be written, 2 bad arguments or an existing result, 130 interrupted by
    Ctrl-C; argparse exits with 2 itself on bad arguments)."""
    try:
        args = build_parser().parse_args(argv)
        return args.func(args)
    except KeyboardInterrupt:
        print("jaxballast: interrupted; nothing was written", file=sys.stderr)
        return 130


# --------------------------------------------------------------------------------------------
# The fill command


def _refuse(message: str, command: str = "fill", code: int = 2) -> int:
    """Print ``jaxballast COMMAND: message`` (one line) to stderr. **Returns:** `code`."""
    print(f"jaxballast {command}: {' '.join(message.splitlines())}", file=sys.stderr)
    return code


def run_fill(args: argparse.Namespace) -> int:
    """``jaxballast fill``: check the output folder and the arguments, build the scene, check
    the run's length, simulate, report, write. **Returns:** exit code."""
    problem = _check_out(args.out, args.overwrite)
    if problem:
        return _refuse(problem)
    with jax.enable_x64(args.float64):
        try:
            scene, state, box = _build_fill(args)
            dt = step_for(scene, args.accuracy)  # the step fill would pick
        except ValueError as err:  # a parameter the library refuses
            return _refuse(f"{err} (nothing was written)")
        problem = _check_duration(args, dt)
        if problem:
            return _refuse(problem)
        result = _simulate_fill(args, scene, state, box, dt)
        _print_metrics(result["metrics"])
        try:
            _write_outputs(args.out, lambda folder: _write_all(folder, result), args.overwrite)
        except OSError as err:
            print(
                f"jaxballast fill: could not write the result to {args.out}: {err} "
                "(nothing was written)",
                file=sys.stderr,
            )
            return 1
    print(f"wrote {', '.join(str(args.out / name) for name in OUTPUTS)}")
    return 0


# --------------------------------------------------------------------------------------------
# The tune command

TUNE_OUTPUTS = ("tune.json", "tune.csv", "tune.png")


def run_tune(args: argparse.Namespace) -> int:
    """``jaxballast tune SCENE.toml``: validate the file (it needs a ``[tune]`` table) and
    the output folder, fill, tune, report, write. **Returns:** exit code."""
    import dataclasses

    from . import scenefile

    try:
        sf = scenefile.load(args.scene)
    except scenefile.SceneFileError as err:
        return _refuse(f"{err} (nothing was run)", "tune")
    if sf.tune is None:
        return _refuse(f"{args.scene}: no [tune] table (what to tune and its bounds)", "tune")
    if args.iterations is not None:
        if args.iterations < 1:
            return _refuse(f"--iterations must be >= 1; got {args.iterations}", "tune")
        sf = dataclasses.replace(sf, tune=dataclasses.replace(sf.tune, iterations=args.iterations))
    problem = _check_out(args.out, args.overwrite, TUNE_OUTPUTS)
    if problem:
        return _refuse(problem, "tune")

    unit = "m" if sf.tune.measure == "cog" else "(porosity change)"

    def log(k, step):
        coefficients = ", ".join(f"{x:.4g}" for x in step.harmonics)
        wave = f" harmonics=[{coefficients}] m" if step.harmonics else ""
        print(f"iteration {k}: frequency={step.frequency:.4g} Hz amplitude={step.amplitude:.4g} "
              f"m{wave} peak_acceleration={step.peak_acceleration:.3g} objective={step.value:.6g}"
              f" {unit} |grad|={step.grad_norm:.3g} ({step.source}, check {step.agreement:.3g})",
              flush=True)  # fmt: skip

    with jax.enable_x64(True):
        try:
            _, tuned = scenefile.tune(sf, log=log)
        except ValueError as err:
            return _refuse(str(err), "tune", code=1)
    path = [dataclasses.asdict(s) for s in tuned.path]
    for s in tuned.starts:
        print(f"start point: frequency={s.frequency:.4g} Hz amplitude={s.amplitude:.4g} m "
              f"objective={s.value:.6g} {unit}")  # fmt: skip
    doc = {"scene": sf.source, "measure": sf.tune.measure, "path": path,
           "best": dataclasses.asdict(tuned.best),
           "starts": [dataclasses.asdict(s) for s in tuned.starts],
           "evaluations": tuned.evaluations, "version": _package_version()}  # fmt: skip
    print(f"best: frequency={tuned.best.frequency:.4g} Hz amplitude={tuned.best.amplitude:.4g} m "
          f"objective={tuned.best.value:.6g} {unit}")  # fmt: skip

    def write(folder: Path):
        from . import viz
        from ._io import atomic_write, save_series

        text = json.dumps(_json_safe(doc), indent=2).encode()
        atomic_write(folder / "tune.json", lambda f: f.write(text), False)
        skip = ("source", "harmonics")
        columns = {k: np.array([p[k] for p in path], float) for k in path[0] if k not in skip}
        h = len(path[0]["harmonics"]) // 2  # a waveform's: sine_k, then cosine_k columns
        for j in range(2 * h):
            name = f"{'sine' if j < h else 'cosine'}_{j % h + 2}"
            columns[name] = np.array([p["harmonics"][j] for p in path], float)
        columns["fd_gradient"] = np.array([float(p["source"] == "fd") for p in path])
        save_series(folder / "tune.csv", dict(iteration=np.arange(len(path), dtype=float),
                                                **columns))  # fmt: skip
        figure = viz.plot_tuning(tuned.path, sf.tune.bounds, starts=tuned.starts,
                                 measure=sf.tune.measure)  # fmt: skip
        _write_png(folder / "tune.png", figure, False)

    try:
        _write_outputs(args.out, write, args.overwrite, TUNE_OUTPUTS)
    except OSError as err:
        return _refuse(f"could not write to {args.out}: {err} (nothing was written)", "tune", 1)
    print(f"wrote {', '.join(str(args.out / n) for n in TUNE_OUTPUTS)}")
    return 0


# --------------------------------------------------------------------------------------------
# The run command

RUN_OUTPUTS = ("metrics.json", "series.csv", "state.npz", "final.png", "series.png")


def run_scene(args: argparse.Namespace) -> int:
    """``jaxballast run SCENE.toml``: validate the file and the output folder, run the stages,
    report, write. **Returns:** exit code."""
    from . import scenefile
    from .scenes import PrismSpec

    try:
        sf = scenefile.load(args.scene)
    except scenefile.SceneFileError as err:
        return _refuse(f"{err} (nothing was run)", "run")
    every = args.checkpoint_every
    if every is not None and not (math.isfinite(every) and every > 0):
        return _refuse(f"--checkpoint-every must be a time > 0 (s); got {every!r}", "run")
    checkpoints = Path(str(args.out).rstrip("/") + ".checkpoints")
    if args.animate and args.animation_format == "mp4" and not _has_ffmpeg():
        return _refuse("--animation-format mp4 needs ffmpeg on the PATH, which was not found; "
                       "the default (gif) does not", "run")  # fmt: skip
    animation = f"animation.{args.animation_format}" if args.animate else None
    names = RUN_OUTPUTS + ((animation,) if animation else ())
    names += ("final.vtu",) if args.vtk else ()
    names += ("porosity_map.png",)  # a box's bed region, or a prism's core
    names += ("local_porosity.npz",) if sf.porosity_grid and sf.n_saves else ()
    periodic = [s for s in sf.stages
                if isinstance(s, scenefile.LoadStage) and s.sleeper.period is not None]  # fmt: skip
    names += ("cycle_settlement.png",) if periodic and sf.n_saves else ()
    problem = _check_out(args.out, args.overwrite, names)
    if problem:
        return _refuse(problem, "run")
    identity = {"precision": "float32" if args.float32 else "float64"}
    try:
        scenefile.check_checkpoints(checkpoints, sf, args.resume, identity)
    except scenefile.SceneFileError as err:
        return _refuse(f"{err} (nothing was run)", "run")
    with jax.enable_x64(not args.float32):
        try:
            results = scenefile.run(sf, progress=args.progress, checkpoints=checkpoints,
                                    every=every, resume=args.resume,
                                    identity=identity)  # fmt: skip
        except KeyboardInterrupt:
            print(f"jaxballast run: interrupted; resume with --resume (checkpoints in "
                  f"{checkpoints})", file=sys.stderr)  # fmt: skip
            return 130
        doc = {
            "scene": sf.source,
            "stages": [dict(kind=r.kind, **r.metrics) for r in results],
            "precision": identity["precision"],
            "version": _package_version(),
        }
        for r in doc["stages"]:
            print(" ".join(f"{k}={v:.6g}" if isinstance(v, float) else f"{k}={v}"
                           for k, v in r.items()))  # fmt: skip
        last = results[-1].run
        series = _stage_series(results)

        def write(folder: Path):
            from ._io import atomic_write, save, save_series

            text = json.dumps(_json_safe(doc), indent=2).encode()
            atomic_write(folder / "metrics.json", lambda f: f.write(text), False)
            flat = {k: v for k, v in series.items() if np.ndim(v) == 1}
            save_series(folder / "series.csv", flat)
            if "local_porosity.npz" in names:  # (T, ny, nx) maps beside t and stage
                maps = dict(t=series["t"], stage=series["stage"],
                            local_porosity=series["local_porosity"])  # fmt: skip
                atomic_write(folder / "local_porosity.npz", lambda f: np.savez(f, **maps), False)
            # the series once more beside the final state, at full precision and dtype
            save(folder / "state.npz", last.scene, last.final, series=flat, overwrite=False)
            title = f"after stage {len(results)} ({results[-1].kind})"
            bed = _bed_figure(last.scene, last.final, "force", title)
            _write_png(folder / "final.png", bed.figure, False)
            _write_png(folder / "series.png", _series_figure(series, series["stage"]), False)
            if "porosity_map.png" in names:
                prism, scene, final = None, last.scene, last.final
                if isinstance(sf.bed, PrismSpec):  # measured as the stages measure a prism
                    prism, scene = sf.bed, scene.with_tools(None)
                    final = dataclasses.replace(final, tools=None)
                _write_png(folder / "porosity_map.png", _porosity_figure(scene, final, prism),
                           False)  # fmt: skip
            if "cycle_settlement.png" in names:
                _write_png(folder / "cycle_settlement.png", _cycles_figure(results), False)
            if args.animate:
                from . import viz

                if args.animate_by == "force":
                    times, qs, force, chains = _frames(results, forces=True)
                    viz.animate(last.scene.shapes, qs, times, folder / animation, force,
                                label="summed contact force (N/m)", chains=chains)  # fmt: skip
                else:
                    times, qs, speeds = _frames(results)
                    viz.animate(last.scene.shapes, qs, times, folder / animation, speeds,
                                label="speed (m/s)")  # fmt: skip
            if args.vtk:
                from ._io import save_vtk

                save_vtk(folder / "final.vtu", last.scene, last.final)

        try:
            _write_outputs(args.out, write, args.overwrite, names)
        except OSError as err:
            why = f"could not write to {args.out}: {err} (nothing was written)"
            return _refuse(why, "run", code=1)
    shutil.rmtree(checkpoints, ignore_errors=True)  # the run is complete: they are spent
    print(f"wrote {', '.join(str(args.out / n) for n in names)}")
    return 0


def _has_ffmpeg() -> bool:
    """Whether matplotlib can write MP4 here (ffmpeg on the PATH)."""
    from matplotlib import animation

    return animation.writers.is_available("ffmpeg")


def _frames(results, forces: bool = False):
    """The animation frames of a run's stages: times ``(T,)`` (s), all bodies' poses
    ``(T, bodies, 3)`` and the grains' speeds ``(T, grains)`` (m/s), from each stage's
    initial state and saved states (the times a settle stop left unreached are skipped).
    With `forces`, the grains' summed contact forces ``(T, grains)`` (N/m) instead of their
    speeds, and each frame's force chains (a list of ``T``): evaluated from the frame's
    poses and velocities with the friction springs at rest (a saved frame holds no friction
    history), so the normal forces are the run's and the tangential ones are not."""
    from . import metrics
    from ._simulate import initial_state
    from ._state import State, ToolState

    times, qs, values, chains = [], [], [], []
    for r in results:
        sol, scene = r.run.solution, r.run.scene
        states = [(r.initial.t, r.initial.q, r.initial.v)]
        states += [(t, q, v) for t, q, v in zip(sol.ts, sol.q, sol.v, strict=True)
                   if np.isfinite(float(t))]  # fmt: skip
        tools = [r.initial.tools] + [
            None if scene.tools is None else ToolState(tq, tv)
            for t, tq, tv in zip(sol.ts, *_tool_series(sol), strict=True)
            if np.isfinite(float(t))
        ]
        for (t, q, v), ts in zip(states, tools, strict=True):
            q_all, _ = metrics.bodies(scene, State(t, q, v, None, ts))
            times.append(float(t))
            qs.append(np.asarray(q_all))
            if not forces:
                values.append(np.hypot(np.asarray(v)[:, 0], np.asarray(v)[:, 1]))
                continue
            state = dataclasses.replace(initial_state(scene, q, v, t), tools=ts)
            cf = metrics.contacts(scene, state)
            per_body = metrics.contact_force_per_grain(scene, state, cf)
            values.append(np.asarray(per_body)[: scene.n_grains])
            chain = metrics.force_chains(scene, state, cf=cf)
            chains.append(jax.tree_util.tree_map(np.asarray, chain))
    n_bodies = max(q.shape[0] for q in qs)  # a body added by a later stage: absent before
    pad = lambda q: np.concatenate([q, np.full((n_bodies - q.shape[0], 3), np.nan)])
    out = np.array(times), np.stack([pad(q) for q in qs]), np.stack(values)
    return out + (chains,) if forces else out


def _tool_series(sol):
    """The saved tool poses and velocities ``(T, tools, 3)`` (Nones without tools)."""
    if "tool_q" in sol.series:
        return sol.series["tool_q"], sol.series["tool_v"]
    n = len(sol.ts)
    return [None] * n, [None] * n


def _stage_series(results) -> dict[str, np.ndarray]:
    """The series of every stage one after the other (each led by its initial state's values),
    with a ``stage`` column (1, 2, ...); only ``t`` and ``stage`` when nothing was saved."""
    parts = []
    for k, r in enumerate(results, start=1):
        if r.run.solution.series:
            part = _series(r.run, r.initial)
        else:
            part = {"t": np.array([float(r.initial.t), float(r.run.final.t)])}
        part["stage"] = np.full(len(part["t"]), float(k))
        parts.append(part)
    keys = list(dict.fromkeys(k for p in parts for k in p))  # NaN where a stage has none
    shape = {k: next(p[k].shape[1:] for p in parts if k in p) for k in keys}
    fill = lambda p, k: p[k] if k in p else np.full((len(p["t"]),) + shape[k], np.nan)
    return {k: np.concatenate([fill(p, k) for p in parts]) for k in keys}


# --------------------------------------------------------------------------------------------
# Checks before the run


def _check_out(out: Path, overwrite: bool, names=OUTPUTS) -> str | None:
    """Why the results cannot go to `out` (None if they can): it is not a folder, already
    holds an output (without `overwrite`), or it or the folder the results are first written
    to cannot be written."""
    if out.exists() or out.is_symlink():
        if not out.is_dir():
            return f"--out {out} exists and is not a folder; name a folder for the results"
        existing = [str(out / name) for name in names if _present(out / name)]
        if existing and not overwrite:
            return (
                f"{out} already holds a result ({', '.join(existing)}); pass --overwrite to "
                "replace it (nothing was written)"
            )
        folders = [out, _real(out).parent]  # outputs move into out, via a folder beside it
    else:
        ancestor = _nearest_existing(out)
        if not ancestor.is_dir():
            return f"--out {out} cannot be made: {ancestor} is not a folder"
        folders = [ancestor]
    for folder in folders:
        why = _unwritable(folder)
        if why:
            return f"--out {out} cannot be written: {why} (nothing was written)"
    return None


def _present(path: Path) -> bool:
    return path.exists() or path.is_symlink()


def _real(path: Path) -> Path:
    """`path` made absolute with symbolic links resolved (so its parent is the real one)."""
    return Path(os.path.realpath(path))


def _nearest_existing(path: Path) -> Path:
    """`path` or its nearest ancestor that exists."""
    path = Path(os.path.abspath(path))
    while not _present(path) and path != path.parent:
        path = path.parent
    return path


def _unwritable(folder: Path) -> str | None:
    """Why files cannot be created in `folder` (None if they can), by asking the system and
    by creating and removing a probe file."""
    if not os.access(folder, os.W_OK | os.X_OK):
        return f"the folder {folder} is not writable"
    try:
        fd, probe = tempfile.mkstemp(dir=folder, prefix=".jaxballast-probe-")
    except OSError as err:
        return f"cannot create a file in {folder} ({err.strerror or err})"
    os.close(fd)
    os.unlink(probe)
    return None


def _build_fill(args):
    """The fill scene of the arguments: ``(scene, state, box)``; ``ValueError`` for a
    parameter the library refuses."""
    from . import Params
    from .scenes import FillSpec, fill_scene

    params = Params(k_c=args.k_c, beta=args.beta, friction=args.friction)
    return fill_scene(FillSpec(n_grains=args.n, seed=args.seed), params)


def _accuracy(text: str):
    """``--accuracy``: a tolerance in (0, 1) or ``stable``."""
    if text == "stable":
        return text
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (0.0 < value < 1.0):
        raise argparse.ArgumentTypeError(
            f"must be a number in (0, 1) or 'stable'; got {text!r}"
        ) from None
    return value


def _at_least(x: float) -> str:
    """`x` with 3 significant digits, rounded up (a printed minimum that is really enough)."""
    text, unit = f"{x:.3g}", 10.0 ** (math.floor(math.log10(x)) - 2)
    while float(text) < x:
        text = f"{float(text) + unit:.3g}"
    return text


def _check_duration(args, dt: float) -> str | None:
    """Why ``--t-max`` does not fit the step `dt` (None if it does): shorter than one step,
    or more than :data:`MAX_STEPS` steps."""
    if args.t_max < dt:
        return (
            f"--t-max {args.t_max:g} s is shorter than one time step; it must be at least "
            f"{_at_least(dt)} s (one step at --k-c {args.k_c:g} rad/s)"
        )
    steps = args.t_max / dt
    if steps > MAX_STEPS:
        return (
            f"--t-max {args.t_max:g} s at --k-c {args.k_c:g} rad/s needs {steps:.3g} time steps "
            f"of {dt:.3g} s, more than the {MAX_STEPS:.3g} allowed; lower --t-max or --k-c"
        )
    return None


# --------------------------------------------------------------------------------------------
# The run


def _simulate_fill(args, scene, state, box, dt) -> dict:
    from .scenes import fill

    start = time.perf_counter()
    run = fill(
        scene, state, t_max=args.t_max, dt=dt, n_saves=50, progress=args.progress, series=True
    )
    jax.block_until_ready(run.final.q)
    wall = time.perf_counter() - start
    metrics = _headline(run, state, wall)
    series = _series(run, state)
    config = _run_config(args, run, dt)
    return dict(run=run, metrics=metrics, series=series, config=config, color=args.color,
                scene=fill_scene_file(args))  # fmt: skip


def fill_scene_file(args) -> dict:
    """The scene file (as a dict, :mod:`jaxballast.scenefile`) that ``jaxballast run``
    runs to the same fill as ``jaxballast fill`` with these arguments (recorded in its
    ``metrics.json``: the fill is one such scene, and can be replayed from its outputs)."""
    return {
        "bed": {"n_grains": args.n, "seed": args.seed},
        "contact": {"k_c": args.k_c, "beta": args.beta, "friction": args.friction},
        "stage": [{"kind": "fill", "t_max": args.t_max, "accuracy": args.accuracy}],
        "output": {"n_saves": 50},
    }


def _headline(run, initial, wall: float) -> dict:
    """Headline metrics of the final bed (SI units; :func:`jaxballast.metrics.summary`)."""
    from . import metrics

    scene, final, sol = run.scene, run.final, run.solution
    s = metrics.summary(scene, final)
    h0 = float(metrics.bed_height(scene, initial))
    return {
        "grains": scene.n_grains,
        "model_time_s": float(final.t),
        "settled": bool(sol.settled),
        "wall_time_s": wall,
        "steps": int(sol.steps),
        "porosity": s["porosity"],
        "bed_height_m": s["bed_height"],
        "settlement_m": h0 - s["bed_height"],
        "kinetic_energy_J_per_m": s["kinetic_energy"],
        "cog_height_m": s["cog_height"],
        "mean_speed_m_per_s": s["mean_speed"],
        "max_speed_m_per_s": s["max_speed"],
        "coordination_number": s["coordination_number"],
        "contacts": int(s["contacts"]),
        "max_contact_force": s["max_contact_force"],
    }


_BOUNDARY_NAMES = ("base", "left_wall", "right_wall")


def _series(run, initial) -> dict[str, np.ndarray]:
    """The series saved by the solve (finite times only), after the initial state's values;
    boundary reactions as one ``(T,)`` series per body and component."""
    from . import metrics

    scene, sol = run.scene, run.solution
    keep = np.isfinite(np.asarray(sol.ts))
    columns = metrics.bed_columns(scene) if scene.container is not None else None
    grid = sol.series["local_porosity"].shape[1:] if "local_porosity" in sol.series else None
    first = _first_row(scene, initial, metrics.observed(scene, initial), columns, grid)
    out = {"t": np.concatenate([[float(initial.t)], np.asarray(sol.ts)[keep]])}
    for key, values in sol.series.items():
        both = np.concatenate([np.asarray(first[key])[None], np.asarray(values)[keep]])
        if key == "reactions":
            for b in range(both.shape[1]):
                name = _BOUNDARY_NAMES[b] if b < len(_BOUNDARY_NAMES) else f"boundary_{b}"
                for c, comp in enumerate(("fx", "fy", "mz")):
                    out[f"{name}_{comp}"] = both[:, b, c]
        elif key in ("tool_q", "tool_v"):  # tool0_y, tool0_vy, ...
            out.update(metrics.tool_columns(key, both))
        else:
            out[key] = both
    return out


@one_shot_filter_jit
def _first_row(scene, initial, obs, columns, grid):
    """The series' values at a stage's initial state, in one program (op by op, each of
    their operations compiled a program of its own)."""
    from . import metrics

    t, q, v, tools = initial.t, initial.q, initial.v, initial.tools
    return metrics.snapshot_series(scene, t, q, v, obs, columns, grid, tools)


def _run_config(args, run, dt: float) -> dict:
    from . import metrics

    scene = run.scene
    region = [float(x) for x in metrics.bed_region(scene, run.final)]
    return {
        "n_grains": args.n,
        "seed": args.seed,
        "t_max_s": args.t_max,
        "k_c_rad_per_s": args.k_c,
        "beta": args.beta,
        "friction": args.friction,
        "accuracy": args.accuracy,
        "dt_s": dt,
        "dtype": str(run.final.q.dtype),
        "physics": dataclasses.asdict(scene.config),
        "capacity": dataclasses.asdict(scene.capacity),
        "buffer_retries": run.retries,
        "mean_grain_size_m": float(metrics.mean_grain_size(scene)),
        "bed_region_m": region if region[3] > region[1] else None,
    }


# --------------------------------------------------------------------------------------------
# Output


_LABELS = {
    "grains": ("grains", "{}"),
    "model_time_s": ("model time reached", "{:.4g} s"),
    "settled": ("settled", "{}"),
    "wall_time_s": ("wall time", "{:.1f} s"),
    "steps": ("steps", "{}"),
    "porosity": ("porosity (bed region)", "{:.4f}"),
    "bed_height_m": ("bed height", "{:.4g} m"),
    "settlement_m": ("settlement of the surface", "{:.4g} m"),
    "kinetic_energy_J_per_m": ("kinetic energy", "{:.3g} J/m"),
    "cog_height_m": ("COG height", "{:.4g} m"),
    "mean_speed_m_per_s": ("mean speed", "{:.3g} m/s"),
    "max_speed_m_per_s": ("max speed", "{:.3g} m/s"),
    "coordination_number": ("coordination number", "{:.3f}"),
    "contacts": ("active contact points", "{}"),
    "max_contact_force": ("max contact force", "{:.4g} N/m"),
}


def _print_metrics(metrics: dict):
    for key, value in metrics.items():
        label, fmt = _LABELS[key]
        text = "n/a (bed lower than one grain)" if value is None else fmt.format(value)
        if key == "settled":
            text = "yes" if value else "no"
        print(f"{label:>27}: {text}")


def _json_safe(x):
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_safe(v) for v in x]
    return x


def _fill_figure(result):
    run = result["run"]
    return _bed_figure(run.scene, run.final, result["color"], "fill")


def _bed_figure(scene, final, color: str, title: str):
    """The bed at `final`: grains coloured by speed or summed contact force (`color`), with
    the force chains; titled `title` and the grain count and time."""
    from . import metrics, viz

    q_all, v_all = metrics.bodies(scene, final)
    if color == "force":
        values = metrics.contact_force_per_grain(scene, final)
        label = "summed contact force (N/m)"
    else:
        values, label = jnp.linalg.norm(v_all[:, :2], axis=-1), "speed (m/s)"
    ax = viz.plot_grains(scene.shapes, q_all, values, label=label)
    viz.plot_force_chains(metrics.force_chains(scene, final), ax=ax)
    ax.set_title(f"{title}: {scene.n_grains} grains at t = {float(final.t):.3g} s")
    return ax


def _porosity_figure(scene, final, prism=None):
    """The local porosity of the bed region (:func:`jaxballast.metrics.bed_region`; for a
    `prism` (:class:`~jaxballast.scenes.PrismSpec`), its core under the crest up to a grain
    size below its crest height, as :func:`~jaxballast.scenes.prism_measure` measures) in
    windows about two mean grain sizes square."""
    from . import metrics, viz
    from .scenes import prism_core, prism_measure

    d = float(metrics.mean_grain_size(scene))
    if prism is None:
        region = np.asarray(metrics.bed_region(scene, final))
    else:
        top = prism_measure(scene, final, prism)[0] - d
        region = np.asarray(prism_core(prism, top=top) if top > 0 else (0.0, 0.0, 0.0, 0.0))
    if region[3] <= region[1]:  # a bed lower than a grain has no bed region
        ax = viz.plot_grains(scene.shapes, metrics.bodies(scene, final)[0])
        ax.set_title("no local porosity: the bed is lower than a grain")
        return ax.figure
    nx = max(1, round((region[2] - region[0]) / (2 * d)))
    ny = max(1, round((region[3] - region[1]) / (2 * d)))
    grid = metrics.local_porosity(scene, final, nx, ny, region)
    ax = viz.plot_porosity_map(grid, region)
    ax.set_title(f"local porosity, {ny} x {nx} windows of about 2 grain sizes")
    return ax.figure


def _cycles_figure(results):
    """The sleeper's settlement (mm) at the end of every full period of each load stage's
    cyclic load (or drive), against the cycle number."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.0, 3.6), layout="constrained")
    ax = fig.add_subplot()
    for k, r in enumerate(results, start=1):
        cycles = r.metrics.get("cycle_settlement") if r.kind == "load" else None
        if cycles:
            n = np.arange(1, len(cycles) + 1)
            ax.plot(n, 1e3 * np.asarray(cycles), marker="o", label=f"stage {k} (load)")
    from matplotlib.ticker import MaxNLocator

    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("cycle (-)")
    ax.set_ylabel("sleeper settlement (mm)")
    ax.set_title("settlement at the end of each cycle, from first touch")
    if ax.lines:
        ax.legend(fontsize=8)
    else:
        ax.text(0.5, 0.5, "no full cycle was run", ha="center", transform=ax.transAxes)
    return fig


def _write_png(path: Path, fig, overwrite: bool):
    from ._io import atomic_write

    atomic_write(
        path, lambda f: fig.savefig(f, format="png", dpi=150, bbox_inches="tight"), overwrite
    )


def _write_outputs(out: Path, write, overwrite: bool, names=OUTPUTS):
    """Write the outputs `names` to the folder `out` as a whole or not at all:
    ``write(folder)`` writes them into a fresh temporary folder next to `out`, and they are
    moved into place (:func:`_commit`) only once all are complete. On any failure, Ctrl-C
    included, the temporary folder and any folders made for `out` are removed and what `out`
    held is left as it was."""
    from ._io import umask

    target = _real(out)
    made = _make_parents(target.parent)
    tmp = Path(tempfile.mkdtemp(dir=target.parent, prefix=f".{target.name}.tmp-"))
    done = False
    try:
        os.chmod(tmp, 0o777 & ~umask())  # mkdtemp makes 0700; give a normal folder's mode
        write(tmp)
        _commit(tmp, target, overwrite, names)
        done = True
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
        if not done:
            for folder in reversed(made):
                with contextlib.suppress(OSError):  # best effort
                    folder.rmdir()


def _write_all(folder: Path, result: dict):
    """Write the four outputs into the (fresh, empty) `folder`."""
    from ._io import atomic_write, save

    paths = {name: folder / name for name in OUTPUTS}
    run = result["run"]
    _write_png(paths["fill.png"], _fill_figure(result).figure, False)
    _write_png(paths["series.png"], _series_figure(result["series"]), False)
    doc = {"metrics": result["metrics"], "config": result["config"], "scene": result["scene"]}
    text = json.dumps(_json_safe(doc), indent=2).encode()
    atomic_write(paths["metrics.json"], lambda f: f.write(text), False)
    save(paths["state.npz"], run.scene, run.final, series=result["series"], overwrite=False)


def _make_parents(folder: Path) -> list[Path]:
    """Make `folder` and its missing ancestors. **Returns:** the folders made, outermost
    first."""
    missing = []
    while not _present(folder) and folder != folder.parent:
        missing.append(folder)
        folder = folder.parent
    made = []
    for path in reversed(missing):
        path.mkdir(exist_ok=True)
        made.append(path)
    return made


def _commit(tmp: Path, target: Path, overwrite: bool, names=OUTPUTS):
    """Move the complete outputs in `tmp` to `target`. A missing `target` is `tmp` renamed;
    into an existing folder (its other files are kept) the old outputs are first moved aside
    into `tmp`, then the new ones in; if a move fails, the moves done are undone."""
    if not _present(target):
        os.rename(tmp, target)
        return
    old = [name for name in names if _present(target / name)]
    if old and not overwrite:  # appeared while the run went on
        raise FileExistsError(f"{target} now holds {', '.join(old)}; pass --overwrite")
    aside = tmp / ".old"
    aside.mkdir()
    moved, placed = [], []
    try:
        for name in old:
            os.replace(target / name, aside / name)
            moved.append(name)
        for name in names:
            os.replace(tmp / name, target / name)
            placed.append(name)
    except BaseException:
        for name in reversed(placed):
            with contextlib.suppress(OSError):  # best effort
                os.replace(target / name, tmp / name)
        for name in reversed(moved):
            with contextlib.suppress(OSError):  # best effort
                os.replace(aside / name, target / name)
        raise


_PLOTTED = (  # series.png; every series is in state.npz
    "bed_height", "porosity", "kinetic_energy", "cog_height", "mean_speed", "max_speed",
    "coordination", "max_force", "base_fy",
)  # fmt: skip


def _series_figure(series: dict, stages=None):
    from . import viz

    shown = {k: series[k] for k in _PLOTTED if k in series}
    return viz.plot_series(series["t"], shown, stages=stages)


if __name__ == "__main__":
    sys.exit(main())
