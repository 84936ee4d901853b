"""Benchmark of the cell-list broadphase (`jaxballast._broadphase.cell_list_pairs`).

A dense packing: a jittered square grid of grains, radii 20-30 mm, spacing 50 mm (about one
diameter), skin 5 mm. For each size the capacity is sized once by `find_pairs`; then the jitted
`cell_list_pairs` is timed at that capacity: compilation apart (lower + compile), then the
median of several calls with `block_until_ready`. Cost should grow about linearly in N.

    python experiments/bench_broadphase.py [--sizes 250 1000 4000 16000] [--dtype float64]

Prints a table and writes `experiments/results/bench_broadphase.csv`.
"""

from __future__ import annotations

import argparse
import csv
import pathlib
import statistics
import time

import jax
import numpy as np

RESULTS = pathlib.Path(__file__).parent / "results" / "bench_broadphase.csv"
SPACING = 0.05  # m
SKIN = 0.005  # m


def dense_packing(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """``(centers (n, 2) m, radii (n,) m)``: a jittered square grid, spacing 50 mm, radii
    20-30 mm, centres moved by up to 5 mm (neighbouring circles overlap when grown by the skin)."""
    rng = np.random.default_rng(seed)
    side = int(np.ceil(np.sqrt(n)))
    ij = np.stack(np.divmod(np.arange(n), side), axis=-1)
    centers = SPACING * ij + rng.uniform(-0.005, 0.005, (n, 2))
    return centers, rng.uniform(0.020, 0.030, n)


def _timed(fn, repeats: int) -> float:
    """Median wall time (s) of ``fn()`` over `repeats` calls, after one warm-up call."""
    jax.block_until_ready(fn())
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def bench_one(n: int, dtype, repeats: int) -> dict:
    """Size the capacity, compile, and time one size; return a row of the table."""
    from jaxballast._broadphase import cell_list_pairs, find_pairs
    from jaxballast._config import Capacity

    c, r = dense_packing(n)
    centers, radii = jax.numpy.asarray(c, dtype), jax.numpy.asarray(r, dtype)
    pairs, cap = find_pairs(centers, radii, SKIN, Capacity(pairs=max(16, n), skin=SKIN))
    caps = dict(pair_capacity=cap.pairs, cell_capacity=cap.cell)
    t0 = time.perf_counter()
    compiled = cell_list_pairs.lower(centers, radii, SKIN, **caps).compile()
    compile_s = time.perf_counter() - t0
    run_s = _timed(lambda: compiled(centers, radii, SKIN), repeats)
    return dict(
        N=n,
        pairs=int(pairs.count),
        cell_max=int(pairs.cell_max),
        pair_capacity=cap.pairs,
        cell_capacity=cap.cell,
        compile_s=round(compile_s, 3),
        ms_per_call=round(1e3 * run_s, 3),
        ns_per_grain=round(1e9 * run_s / n, 1),
    )


def _print_table(rows: list[dict]) -> None:
    head = (
        f"{'N':>7} {'pairs':>8} {'P':>7} {'C':>3} {'compile s':>10} {'ms/call':>9} {'ns/grain':>9}"
    )
    print(head)
    for w in rows:
        print(
            f"{w['N']:>7} {w['pairs']:>8} {w['pair_capacity']:>7} {w['cell_capacity']:>3} "
            f"{w['compile_s']:>10.3f} {w['ms_per_call']:>9.3f} {w['ns_per_grain']:>9.1f}"
        )
    n = np.array([w["N"] for w in rows], float)
    t = np.array([w["ms_per_call"] for w in rows], float)
    if len(rows) > 1:
        slope = np.polyfit(np.log(n), np.log(t), 1)[0]
        print(f"log-log slope of time vs N: {slope:.2f} (1 = linear)")


def _write_csv(rows: list[dict], device: str, dtype: str, path: pathlib.Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=["device", "dtype", *rows[0]])
        writer.writeheader()
        for row in rows:
            writer.writerow(dict(device=device, dtype=dtype, **row))


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[250, 1000, 4000, 16000])
    parser.add_argument("--dtype", choices=["float32", "float64"], default="float64")
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--out", type=pathlib.Path, default=RESULTS)
    args = parser.parse_args(argv)
    jax.config.update("jax_enable_x64", args.dtype == "float64")
    device = f"{jax.devices()[0].platform}:{jax.devices()[0].device_kind}"
    print(f"device {device}, {args.dtype}, median of {args.repeats} calls")
    rows = [bench_one(n, getattr(jax.numpy, args.dtype), args.repeats) for n in args.sizes]
    _print_table(rows)
    _write_csv(rows, device, args.dtype, args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
