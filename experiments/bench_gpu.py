"""Explicit-step throughput and memory per grain on an accelerator (or the CPU), from 10^4 to
10^6 grains, in float32 and float64: the GPU benchmark, sized to fit one call of a lent
device machine (a wall-clock budget, checked before each size).

The scene at each size is :func:`jaxballast.scenes.settled_packing`: a real fill of
``--base`` (250) grains, built once, tiled side by side into a box wide enough for N
grains and relaxed for ``--relax`` s (default 0.005 s: the seams between tiles close, the
bed keeps its contacts). Its buffers are sized from 20 steps (``bench_step.sized``: what
:func:`jaxballast.simulate` would have grown them to). ``SemiImplicitEuler.step`` is then
scanned ``--steps`` times in one jitted call (``bench_step.bench_scan``: compile timed
apart, the median of ``--repeats`` calls after a warm-up, ``block_until_ready``).
Body-steps/s = N x steps / time.

Memory, two figures per row: ``state_bytes_per_grain`` (the scene and state arrays the run
carries: shapes, boundaries, poses, contact buffers, divided by N) and, where the device
reports it (GPUs), ``peak_bytes_per_grain`` (the device's peak bytes in use after the size's
runs, divided by N; the peak only grows, so it is the largest size's so far).

    python experiments/bench_gpu.py [--sizes 10000 30000 100000 300000 1000000]
        [--dtypes float32 float64] [--steps 50] [--repeats 3] [--budget 480] [--base 250]
        [--out DIR]

A size whose packing is not built before ``--budget`` s have passed is skipped (and said
so): the run ends inside one device call. Prints a table and writes ``bench_gpu.csv`` and
``bench_gpu.json`` (device, jax version, flags, the rows) under ``--out`` (default
``$OUT`` when it is set, e.g. on the device machine, else ``experiments/results``).
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import pathlib
import platform
import statistics
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)  # float64 runs need it; float32 ones are cast

import jax.numpy as jnp  # noqa: E402

sys.path.insert(0, str(pathlib.Path(__file__).parent))
import bench_step  # noqa: E402

import jaxballast as jb  # noqa: E402
from jaxballast.scenes._packing import filled_bed, settled_packing  # noqa: E402

RESULTS = pathlib.Path(__file__).parent / "results"
SIZES = [10_000, 30_000, 100_000, 300_000, 1_000_000]


def state_bytes(scene: jb.Scene, state: jb.State) -> int:
    """Bytes of every array the run carries (scene and state pytrees)."""
    leaves = jax.tree_util.tree_leaves((scene, state))
    return int(sum(x.nbytes for x in leaves if hasattr(x, "nbytes")))


def peak_bytes() -> int | None:
    """The device's peak bytes in use so far (None where it does not report it: the CPU)."""
    stats = jax.devices()[0].memory_stats()
    return None if not stats else stats.get("peak_bytes_in_use")


def bench_size(n: int, bed, args) -> list[dict]:
    t0 = time.perf_counter()
    scene64, state64, _ = settled_packing(n, bed=bed, relax_time=args.relax)
    dt = float(jb.stable_step(scene64))
    scene64, state64, need = bench_step.sized(scene64, state64, dt)
    build_s = time.perf_counter() - t0
    print(f"  N={n}: packing and sizing {build_s:.0f} s", flush=True)
    rows = []
    for dtype in args.dtypes:
        scene = bench_step.cast(scene64, getattr(jnp, dtype))
        state = bench_step.cast(state64, getattr(jnp, dtype))
        res = bench_step.bench_scan(scene, state, dt, args.steps, args.repeats)
        r = bench_step.row(n, dtype, res, args.steps, need, scene.capacity, "scan")
        peak = peak_bytes()
        rows.append(dict(
            N=n, dtype=dtype, dt=dt, steps_per_call=args.steps, compile_s=r["compile_s"],
            ms_per_step=r["ms_per_step"], ms_per_step_min=r["ms_per_step_min"],
            body_steps_per_s=r["body_steps_per_s"], status=r["status"],
            contacts=need["contacts"], pair_capacity=scene.capacity.pairs,
            state_bytes_per_grain=round(state_bytes(scene, state) / n, 1),
            peak_bytes_per_grain=None if peak is None else round(peak / n, 1),
            build_s=round(build_s, 1),
        ))  # fmt: skip
        print(f"    {dtype}: {r['body_steps_per_s'] / 1e6:.3f} M body-steps/s", flush=True)
    return rows


def print_table(rows):
    cols = ("N", "dtype", "compile_s", "ms_per_step", "body_steps_per_s", "status",
            "state_bytes_per_grain", "peak_bytes_per_grain")  # fmt: skip
    print(" | ".join(f"{c:>21s}" for c in cols))
    for r in rows:
        print(" | ".join(f"{str(r[c]):>21s}" for c in cols))


def write(rows, meta, out: pathlib.Path):
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "bench_gpu.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]) if rows else ["N"])
        w.writeheader()
        w.writerows(rows)
    (out / "bench_gpu.json").write_text(json.dumps(dict(meta=meta, rows=rows), indent=1))
    print(f"wrote {out / 'bench_gpu.csv'} and {out / 'bench_gpu.json'}")


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=SIZES)
    parser.add_argument("--dtypes", nargs="+", default=["float32", "float64"],
                        choices=["float32", "float64"])  # fmt: skip
    parser.add_argument("--steps", type=int, default=50, help="steps per jitted call")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--relax", type=float, default=0.005, help="relaxation of the tiles (s)")
    parser.add_argument("--base", type=int, default=250, help="grains of the bed that is tiled")
    parser.add_argument("--budget", type=float, default=480.0, help="wall seconds for all sizes")
    default_out = pathlib.Path(os.environ["OUT"]) if os.environ.get("OUT") else RESULTS
    parser.add_argument("--out", type=pathlib.Path, default=default_out)
    args = parser.parse_args(argv)
    for name in ("steps", "repeats"):
        if getattr(args, name) < 1:
            parser.error(f"--{name} must be >= 1")
    if not (args.relax > 0 and args.budget > 0) or min(args.sizes) < 1 or args.base < 1:
        parser.error("--relax and --budget must be > 0, --base and every size >= 1")
    start = time.perf_counter()
    meta = dict(
        device=str(jax.devices()[0]), platform=jax.default_backend(), jax=jax.__version__,
        machine=platform.machine(), cpus=os.cpu_count(), xla_flags=os.environ.get("XLA_FLAGS"),
        steps_per_call=args.steps, repeats=args.repeats, relax_s=args.relax, skipped=[],
    )  # fmt: skip
    print(json.dumps(meta), flush=True)
    bed = filled_bed(args.base)
    took = time.perf_counter() - start
    print(f"  base bed ({args.base} grains) filled in {took:.0f} s", flush=True)
    rows = []
    for n in sorted(args.sizes):
        if time.perf_counter() - start > args.budget:
            print(f"  N={n}: skipped (the {args.budget:.0f} s budget is spent)")
            meta["skipped"].append(n)
            continue
        try:
            rows += bench_size(n, bed, args)
        except Exception as err:  # e.g. out of device memory: report it, keep what we have
            print(f"  N={n}: failed: {type(err).__name__}: {str(err)[:300]}")
            meta["skipped"].append(n)
            break
        write(rows, meta, args.out)  # after every size: a killed run keeps what it measured
    meta["wall_s"] = round(time.perf_counter() - start, 1)
    print_table(rows)
    if rows:
        best = {d: max(r["body_steps_per_s"] for r in rows if r["dtype"] == d)
                for d in args.dtypes if any(r["dtype"] == d for r in rows)}  # fmt: skip
        print("best body-steps/s:", {d: f"{v / 1e6:.2f} M" for d, v in best.items()})
        print("median ms/step:", statistics.median(r["ms_per_step"] for r in rows))
    write(rows, meta, args.out)


if __name__ == "__main__":
    main()
