"""Accuracy of the explicit step against its cost: restitution of damped impacts, energy of an
undamped bouncing polygon, and the wall time of a box fill, at the stable step and at
``jb.accurate_step(scene, tol)`` for two tolerances (the default 0.1 and 0.02).

    python experiments/accurate_step.py [--n 100] [--tols 0.1 0.02] [--quick]

Prints a table and writes ``results/accurate_step.csv`` and ``results/accurate_step.json``
next to this file. Float64. Units: m, s, kg per m.

- **Impacts** (g = 0, no friction): a 4 cm square falling face-on at 0.1 m/s on a floor
  (two contacts at once: damping ratio ``sqrt(2) beta``) and the same square turned 45
  degrees, corner first (one contact through the centroid: ``beta``); the measured
  restitution (speed after / before) against the clipped law's closed form at that damping
  ratio, for beta = 0.5 and 0.9.
- **Bounce** (beta = 0, no friction, g = 9.81): an irregular hexagon released 5 cm above the
  floor, tilted, bounces 15 times; the relative change of its energy (kinetic + potential)
  from the start to its 15th apex.
- **Fill**: the CLI's scene (``jb.scenes.fill_scene``) with ``--n`` grains dropped until
  settled or 1.5 s; wall time (compilation excluded: a 1-step warm-up run first), steps,
  porosity of the bed region. Its wall time against the stable step's is the cost of the
  accuracy.
"""

from __future__ import annotations

import argparse
import csv
import json
import time
from pathlib import Path

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

import jaxballast as jb  # noqa: E402
from jaxballast._timestep import restitution, step_for  # noqa: E402
from jaxballast.scenes import FillSpec, fill, fill_scene  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"
FLOOR = [np.array([[-0.5, -0.1], [0.5, -0.1], [0.5, 0.0], [-0.5, 0.0]])]
SIDE = 0.04


def _square(turn: float, lowest: float = 1e-4) -> np.ndarray:
    c, s = np.cos(turn), np.sin(turn)
    sq = (
        0.5
        * SIDE
        * np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], float)
        @ np.array([[c, s], [-s, c]])
    )
    return sq - np.array([0.0, sq[:, 1].min() - lowest])


def impact(beta: float, corner: bool, accuracy) -> dict:
    """Restitution of one impact at 0.1 m/s: measured and closed form."""
    config = jb.PhysicsConfig(friction="none", gravity=False)
    poly = _square(np.pi / 4 if corner else 0.0)
    scene, q0 = jb.make_scene([poly], FLOOR, params=jb.Params(beta=beta), config=config)
    v_in = 0.1
    v0 = np.zeros_like(np.asarray(q0))
    v0[0, 1] = -v_in
    dt = step_for(scene, accuracy)
    zeta = beta if corner else np.sqrt(2.0) * beta
    t_end = 1e-4 / v_in + 12.0 / (float(scene.params.k_c))  # reach the floor, then the contact
    sol = jb.solve(scene, jb.initial_state(scene, q0, v0), t_end, dt)
    e = float(sol.final.v[0, 1]) / v_in
    exact = restitution(float(zeta))
    return dict(case=f"impact beta={beta} {'corner' if corner else 'face'}", dt=dt,
                measured=e, exact=exact, error=e / exact - 1.0)  # fmt: skip


def _hexagon() -> np.ndarray:
    a = np.linspace(0, 2 * np.pi, 7)[:-1] + np.array([0.0, 0.1, -0.05, 0.2, 0.0, -0.1])
    r = 0.02 * np.array([1.0, 0.8, 1.1, 0.9, 1.0, 0.85])
    p = np.stack([r * np.cos(a + 0.3), r * np.sin(a + 0.3)], 1)
    return p - np.array([0.0, p[:, 1].min() - 0.05])


def bounce(accuracy, n_bounces: int = 15) -> dict:
    """Relative energy change of an undamped, frictionless hexagon after `n_bounces`."""
    config = jb.PhysicsConfig(friction="none", damping=False)
    scene, q0 = jb.make_scene([_hexagon()], FLOOR, config=config)
    dt = step_for(scene, accuracy)
    sh = scene.shapes
    m, j = float(sh.mass[0]), float(sh.inertia[0])
    n_saves = 3000
    t_end = n_bounces * 2.0 * np.sqrt(2 * 0.05 / 9.81) * 1.25
    sol = jb.solve(scene, jb.initial_state(scene, q0), t_end, dt, n_saves=n_saves)
    q, v = np.asarray(sol.q)[:, 0], np.asarray(sol.v)[:, 0]
    energy = 0.5 * m * np.sum(v[:, :2] ** 2, 1) + 0.5 * j * v[:, 2] ** 2 + m * 9.81 * q[:, 1]
    e0 = m * 9.81 * float(q0[0, 1])
    apex = np.flatnonzero((v[:-1, 1] > 0) & (v[1:, 1] <= 0)) + 1  # top of each flight
    if len(apex) < n_bounces:
        raise RuntimeError(f"only {len(apex)} bounces at dt={dt}")
    k = apex[n_bounces - 1]
    return dict(case=f"bounce x{n_bounces} beta=0", dt=dt, measured=energy[k] / e0,
                exact=1.0, error=energy[k] / e0 - 1.0)  # fmt: skip


def fill_cost(n: int, accuracy) -> dict:
    """Wall time, steps and porosity of a fill of `n` grains at the step for `accuracy`."""
    scene, state, _ = fill_scene(FillSpec(n_grains=n, seed=0), jb.Params())
    dt = step_for(scene, accuracy)
    fill(scene, state, t_max=dt, dt=dt, n_saves=1, accuracy=accuracy)  # compile
    start = time.perf_counter()
    run = fill(scene, state, t_max=1.5, dt=dt, n_saves=10, accuracy=accuracy)
    jax.block_until_ready(run.final.q)
    wall = time.perf_counter() - start
    return dict(case=f"fill n={n}", dt=dt, wall_s=wall, steps=int(run.solution.steps),
                settled=bool(run.solution.settled), model_time_s=float(run.final.t),
                porosity=float(jb.metrics.porosity(run.scene, run.final)))  # fmt: skip


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=100, help="grains of the fill (default 100)")
    parser.add_argument("--tols", type=float, nargs="+", default=[0.1, 0.02])
    parser.add_argument("--quick", action="store_true", help="impacts and bounce only")
    args = parser.parse_args(argv)
    settings = ["stable", *args.tols]
    rows = []
    for acc in settings:
        for beta in (0.5, 0.9):
            for corner in (False, True):
                rows.append(dict(accuracy=acc, **impact(beta, corner, acc)))
        rows.append(dict(accuracy=acc, **bounce(acc)))
        if not args.quick:
            rows.append(dict(accuracy=acc, **fill_cost(args.n, acc)))
    _report(rows, settings)
    RESULTS.mkdir(exist_ok=True)
    keys = sorted({k for r in rows for k in r})
    with open(RESULTS / "accurate_step.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)
    meta = dict(jax=jax.__version__, devices=str(jax.devices()), argv=argv or [], rows=rows)
    (RESULTS / "accurate_step.json").write_text(json.dumps(meta, indent=1, default=str))


def _report(rows, settings):
    cases = list(dict.fromkeys(r["case"] for r in rows))
    head = "| case | " + " | ".join(f"{s}" for s in settings) + " |"
    print(head)
    print("|" + "---|" * (len(settings) + 1))
    for c in cases:
        cells = []
        for s in settings:
            r = next(r for r in rows if r["case"] == c and r["accuracy"] == s)
            if "wall_s" in r:
                cells.append(f"{r['wall_s']:.1f} s, {r['steps']} steps, n={r['porosity']:.3f}")
            else:
                cells.append(f"{100 * r['error']:+.2f} %")
        print(f"| {c} | " + " | ".join(cells) + " |")
    print("| dt (s) | " + " | ".join(
        f"{next(r['dt'] for r in rows if r['accuracy'] == s and 'fill' in r['case']):.3g}"
        if any('fill' in r['case'] for r in rows) else "-" for s in settings) + " |")  # fmt: skip


if __name__ == "__main__":
    main()
