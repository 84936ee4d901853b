"""The load and tamping stages: a sleeper (a tool: free vertically, under a preload, a cyclic
axle load and/or a horizontal drive) placed on a settled bed, and its settlement against time
and load cycles; and a sleeper held above the bed while a pair of tamping tines penetrate the
cribs beside it, squeeze the ballast under it, hold and withdraw, vibrating.

:func:`add_boundary` appends a boundary body to a scene and its state (the contact history
of the bodies already there is kept); :func:`sleeper_on_bed` places a rectangular sleeper on
the bed's surface; :func:`load_sleeper` runs the stage.
"""

from __future__ import annotations

import dataclasses
import math

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from .. import metrics
from .._contacts import with_new_boundaries
from .._dynamics import start_tools
from .._geometry import concat_shapes, pack_shapes, world_vertices
from .._scene import Scene
from .._simulate import simulate
from .._state import Run, State, ToolState
from .._timestep import DEFAULT_ACCURACY, step_for
from .._tools import Tools
from ._compact import bed_measure, boundary_indices, held_at

__all__ = [
    "Sleeper", "Loading", "add_boundary", "sleeper_on_bed", "load_sleeper", "bed_top_over",
    "Tamping", "Tamped", "tamp", "tamping_scene", "release_sleeper",
]  # fmt: skip


@dataclasses.dataclass(frozen=True)
class Sleeper:
    """A sleeper-and-rail body loaded onto the bed: a rectangle `width` x `height` (m, > 0)
    of `mass` (kg per m thickness, > 0) centred at `x` (m; default the container's centre),
    free vertically (and in the axes `free` names: ``"y"``, ``"xy"``, ``"y,phi"``), under a
    static downward `preload` (N/m, >= 0), a cyclic downward load rising from 0 to `cyclic`
    (N/m, >= 0) and back once per period at `frequency` (Hz, >= 0; > 0 with a cyclic load), and
    a horizontal drive of amplitude `drive_amplitude` (m, >= 0) at `drive_frequency` (Hz) (a
    dynamic stabiliser; x must then not be free)."""

    width: float = 0.25
    height: float = 0.15
    mass: float = 150.0
    x: float | None = None
    free: str = "y"
    preload: float = 0.0
    cyclic: float = 0.0
    frequency: float = 0.0
    drive_amplitude: float = 0.0
    drive_frequency: float = 0.0

    def __post_init__(self):
        for name in ("width", "height", "mass"):
            _check_named("Sleeper", name, getattr(self, name), "> 0", lambda v: v > 0)
        for name in ("preload", "cyclic", "frequency", "drive_amplitude", "drive_frequency"):
            _check_named("Sleeper", name, getattr(self, name), ">= 0", lambda v: v >= 0)
        if self.x is not None:
            _check_named("Sleeper", "x", self.x, "finite", lambda v: True)
        free = Tools([0], free=self.free).free[0]  # names the axes or raises
        if not free[1]:
            raise ValueError(f"Sleeper.free must include 'y' (it settles); got {self.free!r}")
        if self.cyclic > 0 and self.frequency <= 0:
            raise ValueError(
                f"Sleeper.frequency must be > 0 (Hz) with a cyclic load; got {self.frequency!r}"
            )
        if self.drive_amplitude > 0:
            if self.drive_frequency <= 0:
                raise ValueError(
                    "Sleeper.drive_frequency must be > 0 (Hz) with a drive; got "
                    f"{self.drive_frequency!r}"
                )
            if free[0]:
                raise ValueError("Sleeper.free must not include 'x' when x is driven")

    @property
    def period(self) -> float | None:
        """The period (s) of the cyclic load, else of the drive; None for neither."""
        f = self.frequency if self.cyclic > 0 else self.drive_frequency
        return 1.0 / f if f > 0 else None


@dataclasses.dataclass(frozen=True)
class Loading:
    """What :func:`load_sleeper` returns: the `run`, the sleeper's boundary index `body`,
    its height `y_start` (m) when placed (its bottom a gap above the bed) and at the end
    `y_end`, the settlement ``y_start - gap - y_end`` (m, the sinking into the bed from
    first touch), the bed's porosity before and after, and the settlement at the end of
    every full period of the load (``cycle_settlement``; times ``cycle_times``, s), and the
    `initial` state the run started from (the sleeper placed, its tool state set)."""

    run: Run
    body: int
    y_start: float
    y_end: float
    settlement: float
    porosity_before: float
    porosity_after: float
    cycle_times: np.ndarray
    cycle_settlement: np.ndarray
    initial: State


def _centre_x(scene: Scene, x: float | None, who: str) -> float:
    """`x` (m), or the container's centre when it is None."""
    if x is not None:
        return x
    if scene.container is None:
        raise ValueError(f"{who} for a scene without a container")
    return 0.5 * (scene.container[0] + scene.container[2])


def _rectangle(x0: float, y0: float, width: float, height: float) -> np.ndarray:
    """The CCW rectangle ``(4, 2)`` (m) with its lower left corner at ``(x0, y0)``."""
    return np.array([[x0, y0], [x0 + width, y0], [x0 + width, y0 + height], [x0, y0 + height]])


def _run_stage(scene, state, duration, dt, accuracy, n_saves, progress, on_chunk, resume):
    """The stage's run: `duration` s at `dt` (default the step for `accuracy`), series at
    `n_saves` times, checkpoints through `on_chunk` and `resume`."""
    dt = step_for(scene, accuracy) if dt is None else dt
    return simulate(
        scene, state, duration, dt, n_saves=n_saves, series=n_saves > 0, progress=progress,
        on_chunk=on_chunk, resume=resume,
    )  # fmt: skip


def add_boundary(
    scene: Scene, state: State, polygon: np.ndarray, zone_fraction: float = 0.2
) -> tuple[Scene, State, int]:
    """``scene`` and ``state`` with one more boundary body, the polygon ``(n, 2)`` (m,
    world coordinates; at most ``shapes.max_vertices`` vertices), at rest at its centroid.
    The contact history of every other body is kept. Returns its boundary index too."""
    cap = scene.shapes.max_vertices
    polygon = np.asarray(polygon, float)
    if polygon.ndim != 2 or polygon.shape[1] != 2 or not 3 <= len(polygon) <= cap:
        raise ValueError(
            f"add_boundary: polygon must have shape (n, 2) with 3 <= n <= {cap} (the scene's "
            f"vertex capacity); got {polygon.shape}"
        )
    new, centroid = pack_shapes([polygon], None, zone_fraction, cap, kinematic=[True])
    m = scene.motion
    pose = jnp.asarray([[centroid[0, 0], centroid[0, 1], 0.0]])

    def grow(a):  # one more body, at rest
        return None if a is None else jnp.concatenate([a, jnp.zeros((1,) + a.shape[1:])])

    motion = m.replace(
        pose0=jnp.concatenate([m.pose0, pose]), amplitude=grow(m.amplitude),
        frequency=grow(m.frequency), phase=grow(m.phase), path=grow(m.path),
        harmonic_sin=grow(m.harmonic_sin), harmonic_cos=grow(m.harmonic_cos),
    )  # fmt: skip
    nb = scene.n_boundaries
    bigger = dataclasses.replace(scene, shapes=concat_shapes(scene.shapes, new), motion=motion)
    cs = with_new_boundaries(bigger, state.contact_state, nb)
    contacts = cs if state.contacts is state.contact_state else eqx.tree_at(
        lambda c: c.contacts, state.contacts, cs
    )  # fmt: skip
    return bigger, dataclasses.replace(state, contacts=contacts), nb


def sleeper_on_bed(
    scene: Scene, state: State, sleeper: Sleeper, gap: float = 1e-3
) -> tuple[Scene, State, int]:
    """Place `sleeper` (without its loads) with its bottom `gap` (m) above the highest grain
    vertex under its footprint, as a tool (:class:`~jaxballast.Tools`: free as
    ``sleeper.free`` says, of ``sleeper.mass``). Returns the scene, the state and its
    boundary index."""
    x = _centre_x(scene, sleeper.x, "sleeper_on_bed: give Sleeper.x")
    top = bed_top_over(scene, state, x - 0.5 * sleeper.width, x + 0.5 * sleeper.width)
    if top is None:
        raise ValueError(f"sleeper_on_bed: no grain under a sleeper at x = {x:g} m")
    bottom = top + gap
    rect = _rectangle(x - 0.5 * sleeper.width, bottom, sleeper.width, sleeper.height)
    scene, state, body = add_boundary(scene, state, rect)
    return _loaded(scene, body, sleeper, float(state.t)), state, body


def _loaded(scene: Scene, body: int, sleeper: Sleeper, t: float) -> Scene:
    """``scene`` with the boundary `body` the tool of `sleeper` from time `t` (s): its axes,
    mass, preload and cyclic load, and its horizontal drive, if any (from `t` on, with no
    end; every other vibration then stops)."""
    tools = Tools(
        [body], free=sleeper.free, mass=sleeper.mass, force=[0.0, -sleeper.preload, 0.0],
        cyclic=[0.0, -sleeper.cyclic, 0.0], frequency=sleeper.frequency, t_start=t,
    )  # fmt: skip
    scene = scene.with_tools(tools)
    if sleeper.drive_amplitude <= 0:
        return scene
    amp = np.zeros_like(np.asarray(scene.motion.amplitude))
    freq = np.asarray(scene.motion.frequency).copy()
    amp[body, 0], freq[body] = sleeper.drive_amplitude, sleeper.drive_frequency
    return scene.with_motion(
        amplitude=amp, frequency=freq, phase=0.0, t_start=t, t_end=math.inf, ramp=0.0
    )


def bed_top_over(scene: Scene, state: State, a: float, b: float) -> float | None:
    """The highest point (m) of any grain over the interval ``a <= x <= b`` (m): the largest
    height of the grains' edges clipped to it (None when no grain reaches over it)."""
    g = scene.n_grains
    p = np.asarray(world_vertices(scene.shapes, metrics.bodies(scene, state)[0]))[:g]
    count = np.asarray(scene.shapes.count)[:g]
    k = np.arange(p.shape[1])
    nxt = np.where(k[None] + 1 < count[:, None], k[None] + 1, 0)  # (G, V) the next vertex
    q = np.take_along_axis(p, nxt[..., None], axis=1)
    valid = k[None] < count[:, None]
    lo, hi = np.minimum(p[..., 0], q[..., 0]), np.maximum(p[..., 0], q[..., 0])
    meets = valid & (hi >= a) & (lo <= b)
    if not np.any(meets):
        return None
    best = -np.inf
    for xs in (np.clip(p[..., 0], a, b), np.clip(q[..., 0], a, b)):  # clipped ends
        span = q[..., 0] - p[..., 0]
        s = np.where(np.abs(span) > 0, (xs - p[..., 0]) / np.where(span == 0, 1.0, span), 0.0)
        s = np.clip(s, 0.0, 1.0)
        y = np.where(np.abs(span) > 0, p[..., 1] + s * (q[..., 1] - p[..., 1]),
                     np.maximum(p[..., 1], q[..., 1]))  # fmt: skip
        best = max(best, float(np.max(np.where(meets, y, -np.inf))))
    return best


def release_sleeper(scene: Scene, state: State, body: int, sleeper: Sleeper) -> tuple[Scene, State]:
    """``scene`` and ``state`` with the boundary body `body` made the sleeper of a load
    stage: a tool (:class:`~jaxballast.Tools`) free in ``sleeper.free``, of
    ``sleeper.mass``, under its preload and cyclic load (from ``state.t``) and its drive, if
    any. It starts from its pose and velocity in ``state`` (its reference pose moves there;
    the velocity of its prescribed axes goes to zero), and every other vibration of the
    scene stops: the tamping unit that held it, or an earlier stage's drive, has let go.
    Its size and position are the body's own (``sleeper.width``, ``height`` and ``x`` are
    not used). The scene may already have this body, and only it, as its tool."""
    (body,) = boundary_indices(scene, [body], "release_sleeper: body must be a boundary index")
    tools = None if scene.tools is None else [int(b) for b in np.asarray(scene.tools.bodies)]
    if tools is not None and tools != [body]:
        raise ValueError(
            f"release_sleeper: the scene's tools are the boundary bodies {tools}; the sleeper "
            f"(body {body}) must be its only tool"
        )
    q_all, v_all = (np.asarray(a) for a in metrics.bodies(scene, state))
    pose, vel = q_all[scene.n_grains + body], v_all[scene.n_grains + body]
    held = held_at(scene, q_all, [body]).motion
    still = held.replace(  # every vibration stops
        amplitude=np.zeros_like(np.asarray(held.amplitude)), harmonic_sin=None,
        harmonic_cos=None,
    )  # fmt: skip
    released = _loaded(dataclasses.replace(scene, motion=still), body, sleeper, float(state.t))
    free = np.asarray(released.tools.free[0], bool)
    dtype = state.q.dtype
    start = ToolState(
        jnp.asarray(pose[None], dtype), jnp.asarray(np.where(free, vel, 0.0)[None], dtype)
    )
    return released, dataclasses.replace(state, tools=start)


def load_sleeper(
    scene: Scene,
    state: State,
    sleeper: Sleeper,
    duration: float,
    *,
    dt: float | None = None,
    accuracy: float | str = DEFAULT_ACCURACY,
    n_saves: int = 50,
    progress: bool = False,
    measure=None,
    on_chunk=None,
    resume=None,
    body: int | None = None,
) -> Loading:
    """Place `sleeper` on the bed of ``state`` (:func:`sleeper_on_bed`) and run `duration`
    s (> 0) of its loads. The bed's porosity before and after comes from ``measure(scene,
    state) -> (height, porosity)`` (default that of the library's bed region; needs a
    container). Series are saved at `n_saves` times (the sleeper's pose is ``tool_q``).

    With `body` (a boundary index of ``scene``), no sleeper is added: that body is the
    sleeper (the one a tamping cycle held, or an earlier load stage loaded), released from
    where it is with `sleeper`'s mass, axes and loads (:func:`release_sleeper`; its size and
    position are its own), and its settlement is counted from its height at the start."""
    if not (isinstance(duration, (int, float)) and math.isfinite(duration) and duration > 0):
        raise ValueError(f"load_sleeper: duration must be > 0 (s); got {duration!r}")
    measure = bed_measure if measure is None else measure
    before = measure(scene.with_tools(None), dataclasses.replace(state, tools=None))
    if body is None:
        gap = 1e-3  # m: the sleeper's bottom above the highest grain under it, when placed
        loaded, state0, body = sleeper_on_bed(scene, state, sleeper, gap)
        state0 = dataclasses.replace(state0, tools=start_tools(loaded, state0.t, state0.q.dtype))
        y0 = float(np.asarray(loaded.motion.pose0)[body, 1])
    else:
        gap = 0.0
        loaded, state0 = release_sleeper(scene, state, body, sleeper)
        y0 = float(state0.tools.q[0, 1])
    run = _run_stage(
        loaded, state0, duration, dt, accuracy, n_saves, progress, on_chunk, resume
    )  # fmt: skip
    y1 = float(run.final.tools.q[0, 1])
    after = measure(run.scene.with_tools(None), dataclasses.replace(run.final, tools=None))
    times, settled = _per_cycle(run, sleeper, y0 - gap, float(state0.t), n_saves)
    return Loading(
        run, body, y0, y1, y0 - gap - y1, before[1], after[1], times, settled, state0,
    )  # fmt: skip


def _per_cycle(run: Run, sleeper: Sleeper, touch: float, t0: float, n_saves: int):
    """The settlement ``touch - y`` at the saves nearest the end of each full period."""
    period = sleeper.period
    sol = run.solution
    if period is None or n_saves == 0:
        return np.zeros(0), np.zeros(0)
    ts = np.asarray(sol.ts)
    ys = np.asarray(sol.series["tool_q"])[:, 0, 1]
    ok = np.isfinite(ts)
    ts, ys = ts[ok], ys[ok]
    n = int(np.floor((float(run.final.t) - t0) / period + 1e-3))
    out_t, out_s = [], []
    for k in range(1, n + 1):
        i = int(np.argmin(np.abs(ts - (t0 + k * period))))
        out_t.append(ts[i])
        out_s.append(touch - ys[i])
    return np.array(out_t), np.array(out_s)


@dataclasses.dataclass(frozen=True)
class Tamping:
    """A tamping cycle beside one sleeper (all lengths in m, times in s, each finite and > 0
    unless said otherwise).

    - The sleeper (`sleeper_width` x `sleeper_height`, centred at `x`, default the
      container's centre) is held fixed with its bottom `lift` (>= 0) above the highest grain
      under it, as the machine's lifting unit holds the track.
    - Two tines (`tine_width` x `tine_length`) start above the bed, their inner faces `gap`
      from the sleeper's sides, and move on a keyframed path: down in `penetrate` s until
      their tips are `below` (>= 0) under the sleeper's underside; towards the sleeper by
      `squeeze` in `squeeze_time` s; `hold` s (>= 0) at rest; up in `withdraw` s.
    - Throughout, they vibrate horizontally in antiphase at `frequency` Hz with `amplitude`
      (>= 0).

    The porosity reported is that of the region under the sleeper, `below` deep.
    """

    sleeper_width: float = 0.26
    sleeper_height: float = 0.2
    x: float | None = None
    lift: float = 0.01
    tine_width: float = 0.03
    tine_length: float = 0.4
    gap: float = 0.12
    below: float = 0.05
    squeeze: float = 0.08
    penetrate: float = 0.3
    squeeze_time: float = 0.8
    hold: float = 0.1
    withdraw: float = 0.3
    frequency: float = 35.0
    amplitude: float = 0.004

    def __post_init__(self):
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.name == "x":
                if value is not None:
                    _check_named("Tamping", "x", value, "finite", lambda v: True)
                continue
            at_least = f.name in ("lift", "below", "hold", "amplitude")
            what = ">= 0" if at_least else "> 0"
            _check_named("Tamping", f.name, value, what, (lambda v: v >= 0) if at_least
                         else (lambda v: v > 0))  # fmt: skip
        if self.squeeze >= self.gap:
            raise ValueError(
                f"Tamping.squeeze must be less than gap = {self.gap:g} m (the tines stop short "
                f"of the sleeper); got {self.squeeze!r}"
            )

    @property
    def duration(self) -> float:
        """The whole cycle (s)."""
        return self.penetrate + self.squeeze_time + self.hold + self.withdraw


def _check_named(owner, name, value, what, ok):
    good = isinstance(value, (int, float)) and not isinstance(value, bool)
    if not (good and math.isfinite(value) and ok(value)):
        raise ValueError(f"{owner}.{name} must be a finite number {what}; got {value!r}")


@dataclasses.dataclass(frozen=True)
class Tamped:
    """What :func:`tamp` returns: the `run`, the boundary indices of the sleeper and the two
    tines `bodies`, the region under the sleeper ``(x0, y0, x1, y1)`` (m) and its porosity
    before and after the cycle, and the `initial` state the run started from."""

    run: Run
    bodies: tuple[int, int, int]
    region: tuple[float, float, float, float]
    porosity_before: float
    porosity_after: float
    initial: State


def tamp(
    scene: Scene,
    state: State,
    tamping: Tamping,
    *,
    dt: float | None = None,
    accuracy: float | str = DEFAULT_ACCURACY,
    n_saves: int = 50,
    progress: bool = False,
    on_chunk=None,
    resume=None,
) -> Tamped:
    """Run one tamping cycle (:class:`Tamping`) on the bed of ``state``: the sleeper and the
    two tines are added as boundary bodies (:func:`tamping_scene`), then the cycle runs for
    ``tamping.duration`` s."""
    tp = tamping
    scene, state, bodies, region, before = tamping_scene(scene, state, tp)
    run = _run_stage(
        scene, state, tp.duration, dt, accuracy, n_saves, progress, on_chunk, resume
    )  # fmt: skip
    after = float(metrics.porosity(run.scene, run.final, region))
    return Tamped(run, bodies, region, before, after, state)


def tamping_scene(scene: Scene, state: State, tamping: Tamping):
    """The scene and state of a tamping cycle from the bed of ``state``: the sleeper (fixed)
    and the two tines (on their keyframed path from ``state.t``, vibrating) added as boundary
    bodies. Returns ``(scene, state, (sleeper, tine, tine), region, porosity)``: the region
    under the sleeper ``(x0, y0, x1, y1)`` (m) and its porosity before the cycle."""
    tp = tamping
    x = _centre_x(scene, tp.x, "tamp: give Tamping.x")
    half = 0.5 * tp.sleeper_width
    top = bed_top_over(scene, state, x - half, x + half)
    if top is None:
        raise ValueError(f"tamp: no grain under a sleeper at x = {x:g} m")
    bottom = top + tp.lift
    region = (x - half, bottom - tp.below, x + half, bottom)
    before = float(metrics.porosity(scene, state, region))
    scene, state, sleeper = add_boundary(
        scene, state, _rectangle(x - half, bottom, tp.sleeper_width, tp.sleeper_height)
    )
    tines = []
    for side in (-1.0, 1.0):
        inner = x + side * (half + tp.gap)
        x0 = inner if side > 0 else inner - tp.tine_width
        lo = bed_top_over(scene, state, x0, x0 + tp.tine_width)
        start = (bottom if lo is None else max(lo, bottom)) + 0.01
        tine = _rectangle(x0, start, tp.tine_width, tp.tine_length)
        scene, state, b = add_boundary(scene, state, tine)
        tines.append((b, side, start))
    t0 = float(state.t)
    times = t0 + np.cumsum([0.0, tp.penetrate, tp.squeeze_time, tp.hold, tp.withdraw])
    path = np.zeros((scene.n_boundaries, 5, 3))
    amp = np.zeros((scene.n_boundaries, 3))
    phase = np.zeros((scene.n_boundaries, 3))
    for b, side, start in tines:
        down = (bottom - tp.below) - start  # the tip's travel (negative: down)
        toward = -side * tp.squeeze
        path[b, :, 0] = [0.0, 0.0, toward, toward, toward]
        path[b, :, 1] = [0.0, down, down, down, 0.0]
        amp[b, 0] = tp.amplitude
        phase[b, 0] = 0.0 if side < 0 else math.pi
    freq = np.where(amp[:, 0] > 0, tp.frequency, 0.0)
    scene = scene.with_path(times, path).with_motion(  # the tines stop with the cycle
        amplitude=amp, frequency=freq, phase=phase, t_start=t0, t_end=float(times[-1])
    )  # fmt: skip
    return scene, state, (sleeper, tines[0][0], tines[1][0]), region, before
