"""Compaction map: porosity change and settlement of a poured box bed after a fixed time of
base vibration, against frequency and amplitude, for vertical, horizontal and combined
(elliptical: x and y a quarter period apart) motion of the base, at several seeds.

    python experiments/compaction_map/run.py [--preset small|paper] [--grains N]
        [--seeds 0 1 2] [--freqs 10 20 35 50] [--amps 0.5 1.0] [--out DIR]

For each seed a bed of ``--grains`` grains is poured into its box and settled
(:func:`jaxballast.scenes.fill`); then, for each direction, frequency and amplitude, the
same settled bed is vibrated by its base for ``--duration`` s (ramps of two periods, at most
a quarter of the duration) and left to rest (:func:`jaxballast.scenes.compact`). Outcomes:
the settlement of the bed height (mm) and the change of porosity of the library's bed
region (before minus after: > 0 is compaction), and ``Gamma = A (2 pi f)^2 / g``.

Writes ``<preset>.csv`` and ``<preset>.json`` (one row per run, with the seed), a table of
means and seed-to-seed spreads ``<preset>_table.md``, and the figures ``map_<preset>.png``
(mean porosity change over frequency x amplitude, one panel per direction) and
``curves_<preset>.png`` (porosity change against frequency, min-max over seeds as bars) in
``--out`` (default: ``results/`` next to this file). Wall times are recorded; this machine is
shared, so they are indications only.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import pathlib
import time

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

from jaxballast.scenes import FillSpec, Vibration, compact, fill, fill_scene  # noqa: E402

HERE = pathlib.Path(__file__).resolve().parent
PRESETS = {
    # a quick map on a laptop: small beds at the stable step (restitution overestimated, see
    # the README's accuracy table), 0.3 s of vibration
    "small": dict(grains=20, duration=0.3, rest=0.5, accuracy="stable"),
    # the shipped example's bed and vibration time, at the default accuracy (hours on 2 cores)
    "paper": dict(grains=300, duration=2.0, rest=1.0, accuracy=0.1),
}
DIRECTIONS = {  # amplitude (x, y) per unit amplitude, phase (x, y)
    "vertical": ((0.0, 1.0), (0.0, 0.0)),
    "horizontal": ((1.0, 0.0), (0.0, 0.0)),
    "combined": ((1.0, 1.0), (0.0, math.pi / 2)),
}


def vibration(direction: str, freq: float, amp: float, duration: float) -> Vibration:
    (ax, ay), phase = DIRECTIONS[direction]
    ramp = min(2.0 / freq, 0.25 * duration)
    return Vibration(bodies=(0,), amplitude=(ax * amp, ay * amp), frequency=freq, phase=phase,
                     duration=duration, ramp=ramp)  # fmt: skip


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--preset", choices=sorted(PRESETS), default="small")
    parser.add_argument("--grains", type=int, default=None)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--freqs", type=float, nargs="+", default=[10.0, 20.0, 35.0, 50.0])
    parser.add_argument("--amps", type=float, nargs="+", default=[0.5, 1.0], help="mm")
    parser.add_argument("--directions", nargs="+", default=list(DIRECTIONS))
    parser.add_argument("--out", type=pathlib.Path, default=HERE / "results")
    args = parser.parse_args(argv)
    preset = dict(PRESETS[args.preset])
    if args.grains is not None:
        preset["grains"] = args.grains
    args.out.mkdir(parents=True, exist_ok=True)
    rows = []
    for seed in args.seeds:
        scene, state, _ = fill_scene(FillSpec(n_grains=preset["grains"], seed=seed))
        t = time.perf_counter()
        poured = fill(scene, state, t_max=3.0, accuracy=preset["accuracy"])
        print(f"seed {seed}: poured, settled={bool(poured.solution.settled)} at "
              f"t = {float(poured.final.t):.3f} s ({time.perf_counter() - t:.1f} s)")  # fmt: skip
        for direction in args.directions:
            for freq in args.freqs:
                for amp in args.amps:
                    vib = vibration(direction, freq, amp * 1e-3, preset["duration"])
                    t = time.perf_counter()
                    out = compact(poured.scene, poured.final, vib, rest=preset["rest"],
                                  accuracy=preset["accuracy"], n_saves=0)  # fmt: skip
                    row = dict(
                        seed=seed, direction=direction, frequency_hz=freq, amplitude_mm=amp,
                        gamma=vib.peak_acceleration, settlement_mm=1e3 * out.settlement,
                        porosity_before=out.porosity_before, porosity_after=out.porosity_after,
                        porosity_drop=out.porosity_before - out.porosity_after,
                        settled=bool(out.run.solution.settled), wall_s=time.perf_counter() - t,
                    )  # fmt: skip
                    rows.append(row)
                    print(" ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}"
                                   for k, v in row.items()))  # fmt: skip
    _write(args, preset, rows)


def _write(args, preset, rows):
    stem = args.out / args.preset
    with open(f"{stem}.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    meta = dict(preset=args.preset, **preset, seeds=args.seeds, freqs=args.freqs,
                amps_mm=args.amps, directions=args.directions)  # fmt: skip
    pathlib.Path(f"{stem}.json").write_text(json.dumps(dict(meta=meta, rows=rows), indent=1))
    lines = ["| direction | f (Hz) | A (mm) | Gamma | porosity drop, mean (min..max) | "
             "settlement mm, mean (min..max) |", "|---|---:|---:|---:|---|---|"]  # fmt: skip
    for d in args.directions:
        for f in args.freqs:
            for a in args.amps:
                sel = [r for r in rows if (r["direction"], r["frequency_hz"],
                                           r["amplitude_mm"]) == (d, f, a)]  # fmt: skip
                drop = np.array([r["porosity_drop"] for r in sel])
                sett = np.array([r["settlement_mm"] for r in sel])
                lines.append(
                    f"| {d} | {f:g} | {a:g} | {sel[0]['gamma']:.2f} | {drop.mean():+.4f} "
                    f"({drop.min():+.4f}..{drop.max():+.4f}) | {sett.mean():.2f} "
                    f"({sett.min():.2f}..{sett.max():.2f}) |"
                )
    table = "\n".join(lines) + "\n"
    pathlib.Path(f"{stem}_table.md").write_text(table)
    print(table)
    _figures(args, rows)


def _figures(args, rows):
    from matplotlib.figure import Figure

    fig = Figure(figsize=(4.0 * len(args.directions), 3.4), layout="constrained")
    axes = fig.subplots(1, len(args.directions), squeeze=False)[0]
    grids = []
    for d in args.directions:
        grid = np.array([[np.mean([r["porosity_drop"] for r in rows if r["direction"] == d
                                   and r["frequency_hz"] == f and r["amplitude_mm"] == a])
                          for f in args.freqs] for a in args.amps])  # fmt: skip
        grids.append(grid)
    top = max(float(np.max(np.abs(g))) for g in grids) or 1.0
    for ax, d, grid in zip(axes, args.directions, grids, strict=True):
        image = ax.imshow(grid, origin="lower", cmap="RdBu", vmin=-top, vmax=top,
                          aspect="auto")  # fmt: skip
        ax.set_xticks(range(len(args.freqs)), [f"{f:g}" for f in args.freqs])
        ax.set_yticks(range(len(args.amps)), [f"{a:g}" for a in args.amps])
        ax.set_xlabel("frequency (Hz)")
        ax.set_ylabel("amplitude (mm)")
        ax.set_title(f"{d}: mean porosity drop (-)")
    fig.colorbar(image, ax=list(axes), label="porosity before - after (-)")
    fig.savefig(args.out / f"map_{args.preset}.png", dpi=120)

    fig = Figure(figsize=(6.0, 4.0), layout="constrained")
    ax = fig.add_subplot()
    for d in args.directions:
        for a in args.amps:
            stats = []
            for f in args.freqs:
                v = [
                    r["porosity_drop"]
                    for r in rows
                    if (r["direction"], r["frequency_hz"], r["amplitude_mm"]) == (d, f, a)
                ]
                stats.append((np.mean(v), np.min(v), np.max(v)))
            m, lo, hi = np.array(stats).T
            ax.errorbar(args.freqs, m, yerr=[m - lo, hi - m], capsize=3, marker="o",
                        label=f"{d}, {a:g} mm")  # fmt: skip
    ax.axhline(0.0, color="0.5", linewidth=0.8)
    ax.set_xlabel("frequency (Hz)")
    ax.set_ylabel("porosity before - after (-)")
    ax.set_title("after a fixed vibration time: mean, min-max over seeds")
    ax.legend(fontsize=7)
    fig.savefig(args.out / f"curves_{args.preset}.png", dpi=120)


if __name__ == "__main__":
    main()
