"""Scenes as TOML files: a bed (grading, shape statistics, density, box), its contact
parameters and the stages to run (a fill, then compactions), validated into typed objects
before any work. Every table and key is known: an unknown one is an error naming it, and a
bad value is an error naming its key and the allowed range.

.. code-block:: toml

    [bed]                      # jaxballast.scenes.FillSpec
    n_grains = 300
    seed = 0
    density = 2600.0           # kg/m^2 per m thickness
    # width = 0.8              # inner box width (m); default from the grading
    # wall_height = 0.6        # m

    # or, instead of [bed], a ballast prism on a subgrade (jaxballast.scenes.PrismSpec):
    # [prism]
    # crest_width = 0.6        # m
    # height = 0.3             # m
    # slope = 1.5              # run per unit rise of each shoulder
    # lift = 0.1               # m: placed and settled in layers of this thickness
    # (its bed height is the crest's, its porosity that of the core under the crest)

    [grading]                  # jaxballast.Grading (default: 25-60 mm railway ballast)
    sieves = [25.0, 31.5, 40.0, 50.0, 60.0]     # mm
    passing = [0.0, 0.15, 0.45, 0.8, 1.0]

    [contact]                  # jaxballast.Params
    k_c = 2000.0               # rad/s
    beta = 0.5
    friction = 0.6

    [physics]                  # jaxballast.PhysicsConfig: the effects simulated (default all)
    # gravity = true
    # damping = true
    # friction = "stick_slip"  # the friction law: "stick_slip", "regularized" or "none"

    [[stage]]
    kind = "fill"
    t_max = 3.0                # s
    accuracy = 0.1             # or "stable"

    [[stage]]
    kind = "compact"           # jaxballast.scenes.Vibration, then rest
    bodies = [0]               # 0 the base, 1 and 2 the walls
    amplitude = [0.0, 0.0005]  # m (x, y)
    frequency = 35.0           # Hz
    phase = [0.0, 0.0]         # rad (x, y)
    duration = 0.5             # s (or cycles = 17.5: the duration in periods)
    ramp = 0.05                # s
    # harmonics = [[0.0, 1e-4, 0.0, 0.0]]  # a Fourier waveform: (S_x, S_y, C_x, C_y), m, per
                                           # harmonic k = 1, 2, ... of the frequency
    rest = 1.0                 # s
    accuracy = 0.1
    # several boundaries, each with its own motion, over the stage's duration and ramp:
    # instead of bodies, amplitude, frequency, phase and harmonics in the stage, a list
    # [[stage.vibration]]               # one table per group
    # bodies = [1, 2]
    # amplitude = [0.0003, 0.0]
    # frequency = 20.0

    # a stage may load a sleeper on the bed (jaxballast.scenes.Sleeper, load_sleeper):
    # [[stage]]
    # kind = "load"
    # cycles = 10              # periods of the cyclic load (or the drive); or duration (s)
    # [stage.sleeper]
    # width = 0.26             # m
    # height = 0.2             # m
    # mass = 135.0             # kg/m
    # cyclic = 40000.0         # N/m, downward peak; preload = ... N/m static
    # frequency = 5.0          # Hz; drive_amplitude (m) and drive_frequency (Hz): stabiliser
    # or a tamping cycle beside a sleeper held above the bed (jaxballast.scenes.Tamping):
    # [[stage]]
    # kind = "tamp"
    # [stage.tamping]
    # frequency = 35.0         # Hz, the tines' vibration; amplitude (m), squeeze (m), times (s)
    # Stages run in order after the fill, one tamp stage at most and none after a load. A
    # load stage after a tamp or a load stage loads the sleeper already there (give its
    # mass, axes and loads, not its size or x): tamp, stabilise, then cyclic traffic loads.

    # what `jaxballast tune` tunes (the first compaction's frequency and amplitude):
    # [tune]
    # frequency = [15.0, 60.0]        # Hz
    # amplitude = [0.0001, 0.002]     # m
    # max_peak_acceleration = 3.0     # Gamma = A (2 pi f)^2 / g
    # duration = 0.3                  # s of vibration per evaluation
    # iterations = 8
    # starts = 3                      # a global start: 3 x 3 points first, the best one kept
    # rest = 0.05                     # s after the vibration: the window measures the bed at rest
    # harmonics = 2                   # also tune a waveform: harmonics 2 and 3 of the frequency
    # harmonic_ratio = 0.5            # each coefficient at most this x the amplitude (needs ramp)

    [output]
    n_saves = 50
    # porosity_grid = [4, 8]   # [ny, nx]: local porosity maps at every save (a box bed)

:func:`load` reads a file, :func:`parse` a dict (as ``tomllib`` gives it); :func:`run`
runs the stages in order, each from the state the last one left.
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
from pathlib import Path
from typing import Any

import jax.numpy as jnp
import numpy as np

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

from . import _io
from ._config import Params, PhysicsConfig
from ._ensemble import stack_members
from ._grading import Grading
from ._timestep import DEFAULT_ACCURACY, check_accuracy, step_for
from ._tune import (
    MEASURES,
    TUNE_MODES,
    TuneBounds,
    Tuned,
    WaveformBounds,
    compaction_objective,
    ensemble_objective,
    valid_starts,
)
from ._tune import tune as _tune_vibration
from .scenes import (
    FillSpec,
    Lift,
    PrismSpec,
    Sleeper,
    Tamping,
    Vibration,
    as_vibrations,
    bed_measure,
    compact,
    fill,
    fill_in_lifts,
    fill_members,
    fill_scene,
    load_sleeper,
    prism_measure,
    prism_scene,
    tamp,
)  # fmt: skip

__all__ = [
    "SceneFile", "FillStage", "CompactStage", "LoadStage", "TampStage", "load", "parse", "run",
    "StageResult", "check_checkpoints", "TuneSpec", "tune",
]  # fmt: skip

_TABLES = {"bed", "prism", "grading", "contact", "physics", "stage", "output", "tune"}
_BED = {f.name for f in dataclasses.fields(FillSpec)} - {"grading"}
_PRISM = {f.name for f in dataclasses.fields(PrismSpec)} - {"grading"}
_GRADING = {f.name for f in dataclasses.fields(Grading)}
_CONTACT = {"k_c", "beta", "friction", "kappa_t", "v_eps", "g"}
# the effects the file simulates (jaxballast.PhysicsConfig; the boundaries' motion and the
# tools follow the stages): what is off is never traced
_PHYSICS = {"gravity", "damping", "clip_tension", "friction", "narrow_phase", "edge_choice",
            "entry_test", "onset_ramp"}  # fmt: skip
_OUTPUT = {"n_saves", "porosity_grid"}


@dataclasses.dataclass(frozen=True)
class FillStage:
    """Pour the bed and let it settle (:func:`jaxballast.scenes.fill`): `t_max` (s, > 0),
    `accuracy` (a tolerance in (0, 1) or ``"stable"``), `settle_speed` (m/s, > 0)."""

    t_max: float = 3.0
    accuracy: float | str = DEFAULT_ACCURACY
    settle_speed: float = 0.01


@dataclasses.dataclass(frozen=True)
class CompactStage:
    """Vibrate and rest (:func:`jaxballast.scenes.compact`): the `vibration` (one, or a
    tuple: several boundaries each with its own motion), `rest` (s, > 0), `accuracy`,
    `settle_speed` (m/s, > 0)."""

    vibration: Vibration | tuple[Vibration, ...]
    rest: float = 1.0
    accuracy: float | str = DEFAULT_ACCURACY
    settle_speed: float = 0.01


@dataclasses.dataclass(frozen=True)
class LoadStage:
    """Place a sleeper on the bed and load it (:func:`jaxballast.scenes.load_sleeper`): the
    `sleeper` (:class:`~jaxballast.scenes.Sleeper`: size, mass, preload, cyclic load,
    horizontal drive), the `duration` (s, > 0; or ``cycles`` of its load's period in the
    file) and `accuracy`. After a tamp or a load stage it loads the sleeper already there
    (its size and position are that sleeper's)."""

    sleeper: Sleeper
    duration: float
    accuracy: float | str = DEFAULT_ACCURACY


@dataclasses.dataclass(frozen=True)
class TampStage:
    """One tamping cycle beside a sleeper held above the bed
    (:func:`jaxballast.scenes.tamp`): the `tamping` (:class:`~jaxballast.scenes.Tamping`:
    sleeper, tines, path times, vibration) and `accuracy`. At most one, before any load
    stage; the stages after it find its sleeper (held fixed) and its tines (withdrawn, at
    rest)."""

    tamping: Tamping
    accuracy: float | str = DEFAULT_ACCURACY


@dataclasses.dataclass(frozen=True)
class TuneSpec:
    """What ``jaxballast tune`` tunes (the ``[tune]`` table): the `bounds`
    (:class:`~jaxballast.TuneBounds`), the `start` ``(frequency, amplitude)`` (default the
    first compaction's, else the bounds' middle), the vibration's `duration` per evaluation
    (s, > 0) and its `ramp` (s, >= 0), the `iterations` (>= 1) of adam at `learning_rate`
    (> 0), the objective's `window` (in (0, 1]) of its `n_saves` (>= 1), and whether to
    `check` every gradient against differences at `check_step` (> 0, in the optimiser's
    unbounded parameters) and step on those when it fails, and the differentiation `mode`
    (``"reverse"``, the checkpointed adjoint, or ``"forward"``) (:func:`jaxballast.tune`).
    `seeds` (distinct integers; None: the bed's own seed only): the objective is then the
    mean over one bed filled per seed (:func:`jaxballast.ensemble_objective`, one vmapped
    program), which a single bed's chaotic objective needs to become smooth. `starts`
    (0, or an integer >= 2): a global start of ``starts x starts`` points over the feasible
    set, the iterations starting from the best (:func:`jaxballast.tune`). `rest` (s, >= 0):
    the objective's horizon goes on that long after the vibration, so that its window can
    measure the bed come back to rest (:func:`jaxballast.compaction_objective`).
    `harmonics` (an integer in [0, 16]; 0: a sinusoid): also tune a waveform's sine and
    cosine coefficients of harmonics ``k = 2 .. harmonics + 1`` of the frequency, each at
    most `harmonic_ratio` (in (0, 1]) times the amplitude, the whole waveform within the
    peak acceleration limit (:class:`~jaxballast.WaveformBounds`); it needs ``ramp > 0``
    (a cosine term would otherwise move the boundary by a jump when the vibration starts).
    `measure`: what the objective measures, ``"cog"`` (the centre-of-gravity height, m) or
    ``"porosity"`` (the porosity of the start's bed region, -)
    (:func:`jaxballast.compaction_objective`)."""

    bounds: TuneBounds
    start: tuple[float, float] | None = None
    duration: float = 0.3
    ramp: float = 0.0
    iterations: int = 10
    learning_rate: float = 0.3
    window: float = 0.25
    n_saves: int = 20
    check: bool = False
    check_step: float = 0.05
    mode: str = "reverse"
    seeds: tuple[int, ...] | None = None
    starts: int = 0
    rest: float = 0.0
    harmonics: int = 0
    harmonic_ratio: float = 0.5
    measure: str = "cog"

    def tuned_bounds(self) -> TuneBounds | WaveformBounds:
        """What :func:`jaxballast.tune` takes: the bounds, or the waveform's."""
        if not self.harmonics:
            return self.bounds
        return WaveformBounds(self.bounds, self.harmonics, self.harmonic_ratio)


_TUNE = {"frequency", "amplitude", "max_peak_acceleration", "start", "duration", "ramp",
         "iterations", "learning_rate", "window", "n_saves", "check", "check_step",
         "mode", "seeds", "starts", "rest", "harmonics", "harmonic_ratio",
         "measure"}  # fmt: skip


def _tune_spec(table, where: str) -> TuneSpec:
    if not isinstance(table, dict):
        raise SceneFileError(f"{where}: [tune] must be a table; got {table!r}")
    _known(table, _TUNE, f"{where}: [tune]")
    bounds = _build(
        TuneBounds,
        _tuples({k: table[k] for k in ("frequency", "amplitude", "max_peak_acceleration")
                 if k in table}),
        f"{where}: [tune]",
    )  # fmt: skip
    _positive(table.get("duration", 0.3), "duration", "s", f"{where}: [tune]")
    ramp = table.get("ramp", 0.0)
    if not (isinstance(ramp, (int, float)) and math.isfinite(ramp) and ramp >= 0):
        raise SceneFileError(f"{where}: [tune] ramp must be a number >= 0 (s); got {ramp!r}")
    _positive(table.get("learning_rate", 0.3), "learning_rate", "-", f"{where}: [tune]")
    for key, default in (("iterations", 10), ("n_saves", 20)):
        n = table.get(key, default)
        if not (isinstance(n, int) and not isinstance(n, bool) and n >= 1):
            raise SceneFileError(f"{where}: [tune] {key} must be an integer >= 1; got {n!r}")
    window = table.get("window", 0.25)
    if not (isinstance(window, (int, float)) and 0 < window <= 1):
        raise SceneFileError(f"{where}: [tune] window must be in (0, 1]; got {window!r}")
    start = table.get("start")
    if start is not None:
        ok = isinstance(start, list) and len(start) == 2
        if not ok or not all(isinstance(x, (int, float)) for x in start):
            raise SceneFileError(
                f"{where}: [tune] start must be [frequency, amplitude]; got {start!r}"
            )
        start = (float(start[0]), float(start[1]))
    check = table.get("check", False)
    if not isinstance(check, bool):
        raise SceneFileError(f"{where}: [tune] check must be true or false; got {check!r}")
    _positive(table.get("check_step", 0.05), "check_step", "-", f"{where}: [tune]")
    mode = table.get("mode", "reverse")
    if mode not in TUNE_MODES:
        raise SceneFileError(f'{where}: [tune] mode must be "reverse" or "forward"; got {mode!r}')
    seeds = table.get("seeds")
    if seeds is not None:
        ints = isinstance(seeds, list) and all(
            isinstance(x, int) and not isinstance(x, bool) and x >= 0 for x in seeds
        )
        if not ints or not seeds or len(set(seeds)) != len(seeds):
            raise SceneFileError(
                f"{where}: [tune] seeds must be a list of distinct integers >= 0; got {seeds!r}"
            )
        seeds = tuple(seeds)
    starts = table.get("starts", 0)
    if not valid_starts(starts):
        raise SceneFileError(
            f"{where}: [tune] starts must be 0 (no global start) or an integer >= 2 (a starts "
            f"x starts grid of start points); got {starts!r}"
        )
    rest = table.get("rest", 0.0)
    ok = isinstance(rest, (int, float)) and not isinstance(rest, bool) and math.isfinite(rest)
    if not (ok and rest >= 0):
        raise SceneFileError(f"{where}: [tune] rest must be a number >= 0 (s); got {rest!r}")
    harmonics = table.get("harmonics", 0)
    if not (isinstance(harmonics, int) and not isinstance(harmonics, bool)
            and 0 <= harmonics <= 16):  # fmt: skip
        raise SceneFileError(
            f"{where}: [tune] harmonics must be an integer in [0, 16]; got {harmonics!r}"
        )
    ratio = table.get("harmonic_ratio", 0.5)
    ok = isinstance(ratio, (int, float)) and not isinstance(ratio, bool) and math.isfinite(ratio)
    if not (ok and 0 < ratio <= 1):
        raise SceneFileError(f"{where}: [tune] harmonic_ratio must be in (0, 1]; got {ratio!r}")
    measure = table.get("measure", "cog")
    if measure not in MEASURES:
        raise SceneFileError(
            f'{where}: [tune] measure must be "cog" or "porosity"; got {measure!r}'
        )
    if harmonics and not ramp > 0:
        raise SceneFileError(
            f"{where}: [tune] harmonics need ramp > 0 (s): a cosine term would otherwise move "
            "the boundary by a jump when the vibration starts"
        )
    return TuneSpec(
        bounds, start, float(table.get("duration", 0.3)), float(ramp),
        table.get("iterations", 10), float(table.get("learning_rate", 0.3)), float(window),
        table.get("n_saves", 20), check, float(table.get("check_step", 0.05)), mode, seeds,
        starts, float(rest), harmonics, float(ratio), measure,
    )  # fmt: skip


@dataclasses.dataclass(frozen=True)
class SceneFile:
    """A validated scene file: the bed (a box, :class:`FillSpec`, or a ballast prism,
    :class:`PrismSpec`), the contact parameters, the stages (a fill first, then any
    compactions), the number of saves per stage and the file's own dict (recorded with a
    run's results, so that it can be replayed)."""

    bed: FillSpec | PrismSpec
    params: Params
    stages: tuple[FillStage | CompactStage, ...]
    n_saves: int
    source: dict
    porosity_grid: tuple[int, int] | None = None
    tune: TuneSpec | None = None
    config: PhysicsConfig = PhysicsConfig()


class SceneFileError(ValueError):
    """A scene file that cannot be run: the message names the file, the key and the range."""


def load(path) -> SceneFile:
    """Read and validate the TOML scene file at `path`."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            doc = tomllib.load(f)
    except tomllib.TOMLDecodeError as err:
        raise SceneFileError(f"{path}: not valid TOML: {err}") from None
    except OSError as err:
        raise SceneFileError(f"{path}: cannot be read: {err.strerror or err}") from None
    return parse(doc, where=str(path))


def parse(doc: dict, where: str = "scene") -> SceneFile:
    """Validate a scene dict (the structure of the TOML file)."""
    if not isinstance(doc, dict):
        raise SceneFileError(f"{where}: expected a table of tables; got {type(doc).__name__}")
    _known(doc, _TABLES, where)
    if "bed" in doc and "prism" in doc:
        raise SceneFileError(f"{where}: [bed] (a box) and [prism] are alternatives; give one")
    prism = _table(doc, "prism", where) if "prism" in doc else None
    bed = _table(doc, "bed", where)
    grading = _table(doc, "grading", where)
    contact = _table(doc, "contact", where)
    physics = _table(doc, "physics", where)
    output = _table(doc, "output", where)
    _known(bed, _BED, f"{where}: [bed]")
    if prism is not None:
        _known(prism, _PRISM, f"{where}: [prism]")
    _known(grading, _GRADING, f"{where}: [grading]")
    _known(contact, _CONTACT, f"{where}: [contact]")
    _known(physics, _PHYSICS, f"{where}: [physics]")
    _known(output, _OUTPUT, f"{where}: [output]")
    grading_obj = _build(Grading, _tuples(grading), f"{where}: [grading]")
    if prism is None:
        spec = _build(FillSpec, dict(bed, grading=grading_obj), f"{where}: [bed]")
    else:
        spec = _build(PrismSpec, dict(prism, grading=grading_obj), f"{where}: [prism]")
    params = _build(Params, contact, f"{where}: [contact]")
    config = _build(PhysicsConfig, physics, f"{where}: [physics]")
    n_saves = output.get("n_saves", 50)
    if not (isinstance(n_saves, int) and not isinstance(n_saves, bool) and n_saves >= 0):
        raise SceneFileError(f"{where}: [output] n_saves must be an integer >= 0; got {n_saves!r}")
    grid = output.get("porosity_grid")
    if grid is not None:
        ok = isinstance(grid, list) and len(grid) == 2
        ok = ok and all(isinstance(n, int) and not isinstance(n, bool) and n >= 1 for n in grid)
        if not ok:
            raise SceneFileError(
                f"{where}: [output] porosity_grid must be [ny, nx], integers >= 1; got {grid!r}"
            )
        if prism is not None:
            raise SceneFileError(f"{where}: [output] porosity_grid needs a box [bed]")
        grid = (grid[0], grid[1])
    stages = doc.get("stage", [{"kind": "fill"}])
    if not isinstance(stages, list) or not stages:
        raise SceneFileError(f"{where}: [[stage]] must be a list of stage tables")
    built = tuple(_stage(s, f"{where}: [[stage]] {i + 1}") for i, s in enumerate(stages))
    if not isinstance(built[0], FillStage) or any(isinstance(s, FillStage) for s in built[1:]):
        raise SceneFileError(f"{where}: the first stage, and only the first, must be a fill")
    _check_order(built, stages, where)
    if prism is not None:  # a prism is centred on x = 0: a sleeper or tines default there
        built = tuple(_centred(s) for s in built)
    tune = _tune_spec(doc["tune"], where) if "tune" in doc else None
    return SceneFile(spec, params, built, n_saves, doc, grid, tune, config)


_OWN_SIZE = ("width", "height", "x")  # a sleeper already in the scene keeps its own


def _check_order(built, tables, where: str):
    """After the fill, compact, tamp and load stages in any order, except: one tamp stage at
    most, and none after a load stage (the track has its sleeper then). A load stage after
    a tamp or a load stage loads the sleeper already there: its [stage.sleeper] must not
    give that sleeper's size or position."""
    sleeper = None  # the stage that put a sleeper in the scene
    for i, (stage, table) in enumerate(zip(built, tables, strict=True)):
        here = f"{where}: [[stage]] {i + 1}"
        if isinstance(stage, TampStage):
            if sleeper is not None:
                raise SceneFileError(
                    f"{here} (tamp): a tamp stage must come before any load or tamp stage "
                    f"(stage {sleeper} put the sleeper in the scene)"
                )
            sleeper = i + 1
        elif isinstance(stage, LoadStage):
            if sleeper is not None:
                given = [k for k in _OWN_SIZE if k in table.get("sleeper", {})]
                if given:
                    raise SceneFileError(
                        f"{here} (load): [stage.sleeper] {given[0]} is the sleeper's own "
                        f"(stage {sleeper} placed it); give only its mass, axes and loads"
                    )
            else:
                sleeper = i + 1


def _sleeper_after(stage, scene, sleeper: int | None) -> int | None:
    """The sleeper's boundary index after `stage` ran (`scene` its result): the body a tamp
    stage added first, the tool a load stage loaded; else unchanged."""
    if isinstance(stage, TampStage):
        return scene.n_boundaries - 3  # the sleeper, then the two tines (tamping_scene)
    if isinstance(stage, LoadStage):
        return int(np.asarray(scene.tools.bodies)[0])
    return sleeper


def _centred(stage):
    if isinstance(stage, LoadStage) and stage.sleeper.x is None:
        return dataclasses.replace(stage, sleeper=dataclasses.replace(stage.sleeper, x=0.0))
    if isinstance(stage, TampStage) and stage.tamping.x is None:
        return dataclasses.replace(stage, tamping=dataclasses.replace(stage.tamping, x=0.0))
    return stage


def _known(table: dict, keys: set, where: str):
    unknown = sorted(set(table) - keys)
    if unknown:
        raise SceneFileError(
            f"{where}: unknown key {unknown[0]!r} (allowed: {', '.join(sorted(keys))})"
        )


def _table(doc: dict, name: str, where: str) -> dict:
    value = doc.get(name, {})
    if not isinstance(value, dict):
        raise SceneFileError(f"{where}: [{name}] must be a table; got {value!r}")
    return value


def _tuples(table: dict) -> dict:
    return {k: tuple(v) if isinstance(v, list) else v for k, v in table.items()}


def _build(cls, fields: dict, where: str):
    """``cls(**fields)`` with its ``ValueError``/``TypeError`` re-raised naming `where`."""
    try:
        return cls(**fields)
    except (ValueError, TypeError) as err:
        raise SceneFileError(f"{where}: {err}") from None


_SLEEPER = {f.name for f in dataclasses.fields(Sleeper)}
_TAMPING = {f.name for f in dataclasses.fields(Tamping)}
_STAGE_KEYS = {
    "fill": {"kind", "t_max", "accuracy", "settle_speed"},
    "load": {"kind", "duration", "cycles", "accuracy", "sleeper"},
    "tamp": {"kind", "accuracy", "tamping"},
    "compact": {"kind", "rest", "accuracy", "settle_speed", "cycles", "vibration"}
    | {f.name for f in dataclasses.fields(Vibration)},
}
# one boundary group's own motion in a compact stage's [[stage.vibration]] list (the stage
# gives the duration, or cycles of the first group's frequency, and the ramp)
_OWN_MOTION = {"bodies", "amplitude", "frequency", "phase", "harmonics"}


def _stage(table, where: str) -> FillStage | CompactStage:
    if not isinstance(table, dict):
        raise SceneFileError(f"{where}: must be a table; got {table!r}")
    kind = table.get("kind")
    if kind not in _STAGE_KEYS:
        raise SceneFileError(f"{where}: kind must be one of {sorted(_STAGE_KEYS)}; got {kind!r}")
    _known(table, _STAGE_KEYS[kind], f"{where} ({kind})")
    common = {k: table[k] for k in ("accuracy", "settle_speed") if k in table}
    _check_common(common, where)
    if kind == "load":
        return _load_stage(table, common, where)
    if kind == "tamp":
        sub = table.get("tamping", {})
        if not isinstance(sub, dict):
            raise SceneFileError(f"{where}: [stage.tamping] must be a table; got {sub!r}")
        _known(sub, _TAMPING, f"{where} (tamp): [stage.tamping]")
        common.pop("settle_speed", None)
        return TampStage(_build(Tamping, sub, f"{where} (tamp): [stage.tamping]"), **common)
    if kind == "fill":
        t_max = table.get("t_max", 3.0)
        _positive(t_max, "t_max", "s", where)
        return FillStage(t_max=float(t_max), **common)
    vib = {k: v for k, v in table.items() if k in {f.name for f in dataclasses.fields(Vibration)}}
    groups = _motion_groups(table, where)
    if "cycles" in table:  # the vibration's length as a number of cycles
        if "duration" in table:
            raise SceneFileError(f"{where}: give duration or cycles, not both")
        _positive(table["cycles"], "cycles", "-", where)
        frequency = (groups[0] if groups else table).get("frequency", Vibration().frequency)
        _positive(frequency, "frequency", "Hz", where)
        vib["duration"] = float(table["cycles"]) / float(frequency)
    if groups:  # several boundaries, each its own motion, over the stage's duration and ramp
        timing = {k: vib[k] for k in ("duration", "ramp") if k in vib}
        vibration = tuple(
            _build(Vibration, _tuples(dict(g, **timing)), f"{where} (compact): [[stage.vibration]] "
                   f"{i + 1}")
            for i, g in enumerate(groups)
        )  # fmt: skip
        try:
            as_vibrations(vibration)
        except ValueError as err:
            raise SceneFileError(f"{where} (compact): [[stage.vibration]]: {err}") from None
    else:
        vibration = _build(Vibration, _tuples(vib), f"{where} (compact)")
    rest = table.get("rest", 1.0)
    _positive(rest, "rest", "s", where)
    return CompactStage(vibration, rest=float(rest), **common)


def _motion_groups(table: dict, where: str) -> list[dict]:
    """A compact stage's ``[[stage.vibration]]`` tables (each a boundary group's own motion;
    [] when the stage gives one motion itself); the stage's own motion keys are then refused."""
    if "vibration" not in table:
        return []
    groups = table["vibration"]
    if not (isinstance(groups, list) and groups and all(isinstance(g, dict) for g in groups)):
        raise SceneFileError(
            f"{where} (compact): [[stage.vibration]] must be a list of tables; got {groups!r}"
        )
    own = sorted(set(table) & _OWN_MOTION)
    if own:
        raise SceneFileError(
            f"{where} (compact): {own[0]} belongs in [[stage.vibration]] when the stage has "
            "that list (the stage itself gives duration or cycles, ramp and rest)"
        )
    for i, g in enumerate(groups):
        _known(g, _OWN_MOTION, f"{where} (compact): [[stage.vibration]] {i + 1}")
    return groups


def _load_stage(table: dict, common: dict, where: str) -> LoadStage:
    sub = table.get("sleeper", {})
    if not isinstance(sub, dict):
        raise SceneFileError(f"{where}: [stage.sleeper] must be a table; got {sub!r}")
    _known(sub, _SLEEPER, f"{where} (load): [stage.sleeper]")
    sleeper = _build(Sleeper, sub, f"{where} (load): [stage.sleeper]")
    if ("duration" in table) == ("cycles" in table):
        raise SceneFileError(f"{where} (load): give duration (s) or cycles, one of them")
    if "cycles" in table:
        _positive(table["cycles"], "cycles", "-", where)
        if sleeper.period is None:
            raise SceneFileError(
                f"{where} (load): cycles needs a cyclic load (cyclic, frequency) or a drive "
                "(drive_amplitude, drive_frequency) in [stage.sleeper]"
            )
        duration = float(table["cycles"]) * sleeper.period
    else:
        _positive(table["duration"], "duration", "s", where)
        duration = float(table["duration"])
    common.pop("settle_speed", None)
    return LoadStage(sleeper, duration, **common)


def _positive(value, name: str, unit: str, where: str):
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if not (ok and value > 0):
        raise SceneFileError(f"{where}: {name} must be a number > 0 ({unit}); got {value!r}")


def _check_common(common: dict, where: str):
    if "settle_speed" in common:
        _positive(common["settle_speed"], "settle_speed", "m/s", where)
    acc = common.get("accuracy", DEFAULT_ACCURACY)
    try:
        check_accuracy(acc)
    except ValueError:
        raise SceneFileError(
            f"{where}: accuracy must be a number in (0, 1) or 'stable'; got {acc!r}"
        ) from None


@dataclasses.dataclass(frozen=True)
class StageResult:
    """One stage's outcome: its kind, the run, its headline metrics (a dict of floats: end
    time, steps, bed height and porosity, and for a compaction the settlement) and the state
    it started from."""

    kind: str
    run: Any
    metrics: dict
    initial: Any


def in_precision(scene_file: SceneFile) -> SceneFile:
    """`scene_file` with its contact parameters in the floating type in force now: a file
    parsed while 64-bit floats were off holds them rounded to float32 (e.g. a friction of
    0.6000000238), which a float64 run would otherwise use as given. They are built again
    from the file's own values (already validated)."""
    now = jnp.asarray(1.0).dtype
    if scene_file.params.k_c.dtype == now:
        return scene_file
    contact = scene_file.source.get("contact", {})
    return dataclasses.replace(scene_file, params=_build(Params, contact, "[contact]"))


def run(
    scene_file: SceneFile,
    progress: bool = False,
    checkpoints=None,
    every: float | None = None,
    resume: bool = False,
    identity: dict | None = None,
) -> list[StageResult]:
    """Run the stages of `scene_file` in order, each from the state the last left.

    With a `checkpoints` folder, each stage's run writes a checkpoint there once model time
    has advanced by `every` s (None: after the first chunk, then every 10 s of wall-clock
    time; :func:`jaxballast.checkpoint_writer`) and on Ctrl-C
    (``stage-K.partial.npz``), and each finished stage its result (``stage-K.done.npz``),
    beside the scene file's contents and `identity` (what else decides the results, e.g.
    the precision; ``scene.json``). With `resume`, finished stages are
    read back and the unfinished one continues from its checkpoint: the results are bit for
    bit those of an uninterrupted run. The folder must then hold this scene file's
    checkpoints (an error otherwise); without `resume` it must not hold any."""
    from ._io import atomic_write, checkpoint_writer, load_checkpoint, load_tree, save_tree

    scene_file = in_precision(scene_file)
    folder = None if checkpoints is None else Path(checkpoints)
    if folder is not None:
        check_checkpoints(folder, scene_file, resume, identity)
        folder.mkdir(parents=True, exist_ok=True)
        text = json.dumps(_identity(scene_file, identity), sort_keys=True).encode()
        if not (folder / "scene.json").exists():
            atomic_write(folder / "scene.json", lambda f: f.write(text))

    bed = scene_file.bed
    prism = isinstance(bed, PrismSpec)
    lifted = prism and bed.lift is not None  # the fill builds its scenes lift by lift
    if prism:
        measure = lambda scene, state: prism_measure(scene, state, bed)  # noqa: E731
        scene, state, _ = (
            (None, None, None) if lifted else prism_scene(bed, scene_file.params, scene_file.config)
        )
    else:
        measure = bed_measure
        scene, state, _ = fill_scene(bed, scene_file.params, scene_file.config)
    results = []
    sleeper = None  # the boundary index of the sleeper a tamp or load stage put there
    for k, stage in enumerate(scene_file.stages, start=1):
        start = state
        # a progress bar per stage, labelled with it, over its model time
        kind = {FillStage: "fill", LoadStage: "load", TampStage: "tamp"}.get(type(stage), "compact")
        label = f"stage {k}/{len(scene_file.stages)} ({kind})" if progress else False
        done = None if folder is None else folder / f"stage-{k}.done.npz"
        partial = None if folder is None else folder / f"stage-{k}.partial.npz"
        if resume and done is not None and done.exists():
            result = load_tree(done, StageResult)
            results.append(result)
            scene, state = result.run.scene, result.run.final
            sleeper = _sleeper_after(stage, scene, sleeper)
            continue
        ckpt = dict(on_chunk=None if partial is None else checkpoint_writer(partial, every))
        ckpt["resume"] = load_checkpoint(partial) if resume and partial.exists() else None
        if isinstance(stage, FillStage):
            extra = {}
            if lifted:  # placed and settled lift by lift, each lift checkpointed as it ends
                lifts = fill_in_lifts(
                    bed, None, scene_file.params, scene_file.config, t_max=stage.t_max,
                    settle_speed=stage.settle_speed, accuracy=stage.accuracy,
                    n_saves=scene_file.n_saves, progress=label,
                    done=_done_lifts(folder, k) if resume else (),
                    on_lift=None if folder is None else _lift_writer(folder, k, partial), **ckpt,
                )  # fmt: skip
                out, start, extra = lifts[-1].run, lifts[-1].initial, dict(lifts=len(lifts))
            else:
                out = fill(
                    scene, state, t_max=stage.t_max, settle_speed=stage.settle_speed,
                    n_saves=scene_file.n_saves, progress=label,
                    series=scene_file.n_saves > 0, accuracy=stage.accuracy,
                    porosity_grid=scene_file.porosity_grid, **ckpt,
                )  # fmt: skip
            scene, state = out.scene, out.final
            height, porosity = measure(scene, state)
            summary = dict(bed_height=height, porosity=porosity, **extra)
            results.append(StageResult("fill", out, _headline(out, summary), start))
        elif isinstance(stage, LoadStage):
            loading = load_sleeper(
                scene, state, stage.sleeper, stage.duration, accuracy=stage.accuracy,
                n_saves=scene_file.n_saves, progress=label, measure=measure, body=sleeper,
                **ckpt,
            )  # fmt: skip
            out, start = loading.run, loading.initial
            scene, state = out.scene, out.final
            summary = dict(
                sleeper_settlement=loading.settlement, porosity=loading.porosity_after,
                porosity_before=loading.porosity_before,
                cycle_settlement=[float(x) for x in loading.cycle_settlement],
            )  # fmt: skip
            results.append(StageResult("load", out, _headline(out, summary), start))
        elif isinstance(stage, TampStage):
            tamped = tamp(
                scene, state, stage.tamping, accuracy=stage.accuracy, n_saves=scene_file.n_saves,
                progress=label, **ckpt,
            )  # fmt: skip
            out, start = tamped.run, tamped.initial
            scene, state = out.scene, out.final
            summary = dict(
                porosity_under_sleeper=tamped.porosity_after,
                porosity_under_sleeper_before=tamped.porosity_before,
                region_under_sleeper=list(tamped.region),
            )  # fmt: skip
            results.append(StageResult("tamp", out, _headline(out, summary), start))
        else:
            comp = compact(
                scene, state, stage.vibration, rest=stage.rest, settle_speed=stage.settle_speed,
                accuracy=stage.accuracy, n_saves=scene_file.n_saves, progress=label,
                measure=measure, porosity_grid=scene_file.porosity_grid, **ckpt,
            )  # fmt: skip
            out = comp.run
            scene, state = out.scene, out.final  # the next compaction sets its own motion
            summary = dict(
                bed_height=comp.height_after, porosity=comp.porosity_after,
                settlement=comp.settlement, porosity_before=comp.porosity_before,
                peak_acceleration=max(v.peak_acceleration for v in as_vibrations(stage.vibration)),
            )  # fmt: skip
            results.append(StageResult("compact", out, _headline(out, summary), start))
        sleeper = _sleeper_after(stage, scene, sleeper)
        if done is not None:
            save_tree(done, results[-1], overwrite=True)
            partial.unlink(missing_ok=True)
            for f in _lift_files(folder, k):  # the stage's file holds what they led to
                f.unlink()
    return results


def _lift_files(folder: Path, k: int) -> list[Path]:
    """Stage `k`'s finished lifts' checkpoints, in order."""
    return sorted(folder.glob(f"stage-{k}.lift-*.npz"))


def _done_lifts(folder: Path | None, k: int) -> list:
    if folder is None:
        return []
    return [_io.load_tree(f, Lift) for f in _lift_files(folder, k)]


def _lift_writer(folder: Path, k: int, partial: Path):
    """Write each finished lift of stage `k`; its chunk checkpoint goes first (a kill between
    the two only repeats the lift)."""

    def write(j: int, lift) -> None:
        partial.unlink(missing_ok=True)
        _io.save_tree(folder / f"stage-{k}.lift-{j:04d}.npz", lift, overwrite=True)

    return write


def _identity(scene_file: SceneFile, identity: dict | None) -> dict:
    return json.loads(json.dumps({"scene": scene_file.source, "run": identity or {}}))


def check_checkpoints(
    folder: Path, scene_file: SceneFile, resume: bool, identity: dict | None = None
):
    """The checkpoint folder suits the run: with `resume`, it holds this scene file's; without,
    it holds none (an unfinished run's checkpoints are never overwritten)."""
    saved = folder / "scene.json"
    if not resume:
        if folder.exists() and any(folder.iterdir()):
            raise SceneFileError(
                f"{folder} holds the checkpoints of an unfinished run; resume it (--resume) "
                "or remove the folder"
            )
        return
    if not saved.exists():
        raise SceneFileError(f"{folder}: no checkpoints to resume from")
    held = json.loads(saved.read_text())
    if held.get("scene") != _identity(scene_file, identity)["scene"]:
        raise SceneFileError(f"{folder} holds the checkpoints of another scene file")
    if held.get("run") != _identity(scene_file, identity)["run"]:
        raise SceneFileError(
            f"{folder} holds the checkpoints of a run with other settings ({held.get('run')}; "
            f"this one: {identity or {}})"
        )


def _headline(out, summary: dict) -> dict:
    sol = out.solution
    return dict(
        t_end=float(out.final.t), steps=int(sol.steps), settled=bool(sol.settled),
        retries=int(out.retries), **summary,
    )  # fmt: skip


def tune(
    scene_file: SceneFile, progress: bool = False, log=None
) -> tuple[StageResult | None, Tuned]:
    """``jaxballast tune``: run the file's fill stage, then tune the vibration of its first
    compaction (its bodies and direction; a vertical base without one) on the settled bed
    with :func:`jaxballast.tune` as its ``[tune]`` table says (over one bed per seed of its
    `seeds`, averaged, when it gives them: for a box, the beds are poured by
    :func:`jaxballast.scenes.fill_members` with the fill stage's settings, into the first
    seed's box, one compiled program for all). ``log(k, step)`` after each iteration.
    Returns the fill's :class:`StageResult` (None for a box's seeds: the members are no
    stage of the file) and the :class:`~jaxballast.Tuned`."""
    import diffrax
    import optax

    spec = scene_file.tune
    if spec is None:
        raise SceneFileError("the scene file has no [tune] table (what to tune and its bounds)")
    scene_file = in_precision(scene_file)
    first = scene_file.stages[0]
    only_fill = dataclasses.replace(scene_file, stages=(first,))
    if spec.seeds is not None and isinstance(scene_file.bed, FillSpec):
        filled = None  # the members, in one box, with one buffer size and vertex width
        beds = list(zip(*fill_members(
            scene_file.bed, spec.seeds, scene_file.params, scene_file.config, t_max=first.t_max,
            settle_speed=first.settle_speed, accuracy=first.accuracy, n_saves=0,
            progress=progress,
        ), strict=True))  # fmt: skip
    else:
        filled = run(only_fill, progress=progress)[0]
        own = scene_file.bed.seed
        filled_by_seed = {own: (filled.run.scene, filled.run.final)}
        for seed in spec.seeds or ():  # a prism's ensemble: one bed per seed, each its own
            if seed not in filled_by_seed:
                bed = dataclasses.replace(scene_file.bed, seed=seed)
                member = run(dataclasses.replace(only_fill, bed=bed), progress=progress)[0].run
                filled_by_seed[seed] = (member.scene, member.final)
        beds = [filled_by_seed[seed] for seed in (spec.seeds or (own,))]
    scene, state = beds[0]
    compaction = next((s for s in scene_file.stages if isinstance(s, CompactStage)), None)
    bodies, direction = (0,), (0.0, 1.0)
    start = spec.start
    if compaction is not None:
        if len(as_vibrations(compaction.vibration)) > 1:
            raise SceneFileError(
                "tune: the first compaction has several [[stage.vibration]] motions; tuning "
                "takes a stage with one"
            )
        v = compaction.vibration
        norm = math.hypot(*v.amplitude)
        bodies, direction = v.bodies, (v.amplitude[0] / norm, v.amplitude[1] / norm)
        start = start or (v.frequency, norm)
    if start is None:
        b = spec.bounds
        start = (0.5 * sum(b.frequency), 0.5 * sum(b.amplitude))
    accuracy = compaction.accuracy if compaction is not None else DEFAULT_ACCURACY
    dt = min(step_for(sc, accuracy) for sc, _ in beds)  # one step for every member
    kwargs = dict(
        duration=spec.duration, dt=dt, bodies=bodies, direction=direction, ramp=spec.ramp,
        window=spec.window, n_saves=spec.n_saves, rest=spec.rest, measure=spec.measure,
        adjoint=diffrax.ForwardMode() if spec.mode == "forward" else None,
    )  # fmt: skip
    if spec.seeds is None:
        of, on = compaction_objective, (scene, state)
    else:
        of, on = ensemble_objective, stack_members([b[0] for b in beds], [b[1] for b in beds])

    def objective(frequency, amplitude, *harmonics):  # (sine, cosine) for a waveform
        wave = dict(harmonics=harmonics) if harmonics else {}
        return of(*on, frequency, amplitude, **kwargs, **wave)[0]

    tuned = _tune_vibration(
        objective, spec.tuned_bounds(), start, n_iter=spec.iterations,
        optimizer=optax.adam(spec.learning_rate), log=log, check=spec.check,
        check_step=spec.check_step, mode=spec.mode, starts=spec.starts,
    )  # fmt: skip
    return filled, tuned
