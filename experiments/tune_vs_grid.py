"""Gradient tuning against a grid search of the same objective, judged on held-out beds.

    python experiments/tune_vs_grid.py [--grains 12] [--train 4] [--held-out 4]
        [--horizon 0.05] [--grid 5] [--iterations 8] [--starts 0] [--no-check]
        [--rest 0] [--ramp 0] [--first-seed 0] [--harmonics 0]
        [--out experiments/results/tune_vs_grid]

Beds of ``--grains`` grains (seeds ``--first-seed`` on: the first ``--train`` to tune on,
the next ``--held-out`` to judge on) are poured into one box and settled. The objective is
:func:`jaxballast.ensemble_objective` over the training beds: the mean change of the
centre-of-gravity height (m) after ``--horizon`` s of vertical base vibration (lower is
more compaction), within frequency 20-50 Hz, amplitude 0.1-1 mm and peak acceleration
``Gamma <= 3``.

- **Grid:** ``--grid`` x ``--grid`` points over the feasible box (points above the
  acceleration limit are skipped); the best training value is the grid optimum.
- **Tuning:** :func:`jaxballast.tune` in forward mode from the middle of the box, with the
  gradient check (:func:`jaxballast.gradient_check`, steps on differences when the gradient
  fails it; ``--no-check``: without), ``--iterations`` iterations; with ``--starts n``, a
  global start of ``n x n`` points over the feasible set first; the best point seen is the
  tuned point. With ``--harmonics H`` (needs ``--ramp``), the tuning also moves a
  waveform's harmonics ``k = 2 .. H + 1`` (:class:`jaxballast.WaveformBounds`, the whole
  waveform within the acceleration limit); the grid stays a grid of sinusoids.

Both points are then evaluated on the held-out beds. Reported: each point's training and
held-out objective, the held-out beds' seed-to-seed spread at the grid optimum (the standard
error of the held-out mean), and how many objective evaluations each method used (a
start point counts one, a gradient iteration one plus the check's four). Prints a table and
writes ``<out>.json``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import pathlib
import time

import jax

jax.config.update("jax_enable_x64", True)

import diffrax  # noqa: E402
import numpy as np  # noqa: E402

import jaxballast as jb  # noqa: E402
from jaxballast._tune import peak_acceleration  # noqa: E402
from jaxballast.scenes import FillSpec, fill_members  # noqa: E402

RESULTS = pathlib.Path(__file__).parent / "results"
BOUNDS = jb.TuneBounds(frequency=(20.0, 50.0), amplitude=(1e-4, 1e-3), max_peak_acceleration=3.0)
DT = 5e-5  # s


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--grains", type=int, default=12)
    ap.add_argument("--first-seed", type=int, default=0, help="the first bed's seed")
    ap.add_argument("--train", type=int, default=4)
    ap.add_argument("--held-out", type=int, default=4)
    ap.add_argument("--horizon", type=float, default=0.05)
    ap.add_argument("--grid", type=int, default=5)
    ap.add_argument("--iterations", type=int, default=8)
    ap.add_argument(
        "--starts",
        type=int,
        default=0,
        help="a global start of STARTS x STARTS points first (0: none)",
    )
    ap.add_argument(
        "--rest", type=float, default=0.0,
        help="s of rest after the vibration, inside the objective's horizon",
    )  # fmt: skip
    ap.add_argument("--ramp", type=float, default=0.0, help="s of the vibration's ramps")
    ap.add_argument(
        "--no-check",
        action="store_true",
        help="step on the forward-mode gradient without the difference check",
    )
    ap.add_argument("--harmonics", type=int, default=0, help="tune a waveform's harmonics too")
    ap.add_argument("--out", type=pathlib.Path, default=RESULTS / "tune_vs_grid")
    args = ap.parse_args()
    if args.harmonics and args.ramp <= 0:
        ap.error("--harmonics needs --ramp > 0 (a cosine term would move the base by a jump)")
    if min(args.grains, args.train, args.held_out, args.grid, args.iterations) < 1:
        ap.error("--grains, --train, --held-out, --grid and --iterations must be >= 1")
    if args.starts == 1 or args.starts < 0:
        ap.error(f"--starts must be 0 or >= 2; got {args.starts}")
    t0 = time.perf_counter()
    if args.first_seed < 0:
        ap.error(f"--first-seed must be >= 0; got {args.first_seed}")
    seeds = list(range(args.first_seed, args.first_seed + args.train + args.held_out))
    stacked = jb.stack_members(*fill_members(  # every bed in the first one's box
        FillSpec(n_grains=args.grains), seeds, jb.Params(), t_max=2.0, accuracy="stable"
    ))  # fmt: skip
    take = lambda idx: jax.tree_util.tree_map(lambda a: a[np.asarray(idx)], stacked)  # noqa: E731
    train_b, held_b = take(range(args.train)), take(range(args.train, len(seeds)))
    print(f"{len(seeds)} beds settled in {time.perf_counter() - t0:.0f} s", flush=True)
    kw = dict(duration=args.horizon, dt=DT, n_saves=20, rest=args.rest, ramp=args.ramp)
    forward = dict(kw, adjoint=diffrax.ForwardMode())

    def mean_on(batch, f, a, *harmonics, **extra):
        wave = dict(harmonics=tuple(harmonics)) if harmonics else {}
        return jb.ensemble_objective(*batch, f, a, **(extra or kw), **wave)

    # the grid
    t = time.perf_counter()
    grid = []
    for f in np.linspace(*BOUNDS.frequency, args.grid):
        for a in np.linspace(*BOUNDS.amplitude, args.grid):
            if peak_acceleration(f, a) <= BOUNDS.max_peak_acceleration:
                grid.append((float(f), float(a), float(mean_on(train_b, f, a)[0])))
    grid_wall = time.perf_counter() - t
    f_g, a_g, v_g = min(grid, key=lambda p: p[2])
    # the tuning (forward mode, checked against differences)
    t = time.perf_counter()
    start = (0.5 * sum(BOUNDS.frequency), 0.5 * sum(BOUNDS.amplitude))
    bounds = jb.WaveformBounds(BOUNDS, args.harmonics) if args.harmonics else BOUNDS
    tuned = jb.tune(
        lambda f, a, *h: mean_on(train_b, f, a, *h, **forward)[0], bounds, start,
        n_iter=args.iterations, mode="forward", check=not args.no_check, starts=args.starts,
        log=lambda k, s: print(f"  iteration {k}: {s.frequency:.4g} Hz {s.amplitude:.4g} m "
                               f"J={s.value:.5g} ({s.source}, check {s.agreement:.3g})",
                               flush=True),
    )  # fmt: skip
    tune_wall = time.perf_counter() - t
    best = tuned.best
    # judged on the held-out beds
    held_grid = np.asarray(mean_on(held_b, f_g, a_g)[1])
    held_tuned = np.asarray(mean_on(held_b, best.frequency, best.amplitude, *best.coefficients)[1])
    sem = float(np.std(held_grid, ddof=1) / math.sqrt(len(held_grid)))
    fd_sources = sum(s.source == "fd" for s in tuned.path)
    result = dict(
        grains=args.grains, train_seeds=seeds[: args.train], held_out_seeds=seeds[args.train :],
        horizon_s=args.horizon, rest_s=args.rest, ramp_s=args.ramp,
        bounds=dict(frequency=BOUNDS.frequency, amplitude=BOUNDS.amplitude, max_gamma=3.0),
        grid=dict(point=(f_g, a_g), train=v_g, held_out=float(held_grid.mean()),
                  held_out_sem=sem, evaluations=len(grid), wall_s=round(grid_wall, 1)),
        tuned=dict(point=(best.frequency, best.amplitude), harmonics=best.harmonics,
                   peak_acceleration=best.peak_acceleration, train=best.value,
                   held_out=float(held_tuned.mean()), evaluations=tuned.evaluations,
                   fd_steps=fd_sources, wall_s=round(tune_wall, 1), starts=args.starts,
                   checked=not args.no_check, iterations=args.iterations),
        path=[dataclasses.asdict(s) for s in tuned.path],
        start_points=[dataclasses.asdict(s) for s in tuned.starts], cpus=os.cpu_count(),
        jax=jax.__version__,
    )  # fmt: skip
    gap = result["tuned"]["held_out"] - result["grid"]["held_out"]
    result["held_out_gap_in_sem"] = gap / sem if sem else float("nan")
    print("| method | point (Hz, mm) | train J (mm) | held-out J (mm) | evaluations | wall (s) |")
    print("|---|---|---:|---:|---:|---:|")
    for name in ("grid", "tuned"):
        r = result[name]
        print(f"| {name} | {r['point'][0]:.3g}, {1e3 * r['point'][1]:.3g} | {1e3 * r['train']:.4g} "
              f"| {1e3 * r['held_out']:.4g} | {r['evaluations']} | {r['wall_s']} |")  # fmt: skip
    print(
        f"held-out spread (standard error) at the grid optimum: {1e3 * sem:.3g} mm; "
        f"tuned - grid on held-out: {result['held_out_gap_in_sem']:.2g} standard errors"
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".json").write_text(json.dumps(result, indent=1))
    print(f"wrote {args.out.with_suffix('.json')}")


if __name__ == "__main__":
    main()
