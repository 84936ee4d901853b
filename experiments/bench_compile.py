"""Compile time of a small run program: what every new scene, configuration or solver costs
before its first step, and most of what the test suite spends.

Each sample is a fresh process (so nothing is cached in memory, and the persistent cache is
off) that builds a 20-grain fill scene, then traces and lowers the run program exactly as
:func:`jaxballast.simulate` builds it (``_solve`` with ``n_saves=4``) and compiles it with
XLA:CPU: the explicit scheme at the stable step and Park at twice that. Reported per solver:
trace + lower seconds, XLA compile seconds and the instruction count of the optimised
program, as the median and minimum over ``--repeats`` processes. ``--xla-flags`` is added to
``XLA_FLAGS`` (the test suite compiles with ``--xla_cpu_use_fusion_emitters=false``, the
default here).

    python experiments/bench_compile.py [--repeats 5] [--solvers explicit park]
        [--src CHECKOUT] [--out experiments/results/bench_compile]

Prints a table and writes ``OUT.csv`` and ``OUT.json``. To compare two versions of the code
on this noisy machine, run the script from each checkout in turn (e.g. a ``git worktree``
of the older commit) and quote the ratio of the medians.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import pathlib
import statistics
import subprocess
import sys
import time

RESULTS = pathlib.Path(__file__).resolve().parent / "results"
SUITE_FLAGS = "--xla_cpu_use_fusion_emitters=false"


def _use_source(src: str | None):
    """Import ``jaxballast`` from the checkout `src` instead of the installed package (an
    editable install's import hook is taken out of the way)."""
    if src:
        sys.meta_path[:] = [f for f in sys.meta_path if "editable" not in type(f).__name__]
        sys.path.insert(0, str(pathlib.Path(src).resolve()))


def sample(solver: str) -> dict:
    """One measurement in this process (called in a fresh one by :func:`main`)."""
    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np

    import jaxballast as jb
    from jaxballast import _simulate as S
    from jaxballast.scenes import FillSpec, fill_scene

    scene, state, _ = fill_scene(FillSpec(n_grains=20, seed=2))
    h = float(jb.stable_step(scene)) * (2.0 if solver == "park" else 1.0)
    chosen = jb.Park() if solver == "park" else None
    duration, n_saves = 0.01, 4
    run = S._prepare(scene, state, duration, h, chosen, n_saves, False, None, "dt", True, None)
    steps = S._max_steps(None, S._chunk(scene, None) * h, h, run.adaptive)
    steps, adjoint = S._loop(None, steps, run.adaptive, None)
    dtype = state.q.dtype
    n_total = max(1, round(duration / h))
    grid = S.save_times(jnp.asarray(0.0, dtype), jnp.asarray(h, dtype), n_total, n_saves)
    start = S._begin(run.solver, scene, state, jnp.asarray(h, dtype))
    t0 = time.perf_counter()
    lowered = S._solve.lower(
        scene, start, jnp.asarray(duration, dtype), jnp.asarray(h, dtype),
        run.first_step(dtype), jnp.asarray(np.asarray(grid), dtype), solver=run.solver,
        n_saves=n_saves, series=False, n_columns=run.n_columns, grid=run.grid, settle=None,
        controller=run.controller, max_steps=steps, adjoint=adjoint, progress=0,
        adaptive=run.adaptive, t_origin=jnp.asarray(0.0, dtype),
    ).lowered  # fmt: skip
    t1 = time.perf_counter()
    compiled = lowered.compile()
    t2 = time.perf_counter()
    text = compiled.as_text()
    return dict(
        solver=solver, trace_lower_s=t1 - t0, compile_s=t2 - t1,
        instructions=sum(" = " in line for line in text.splitlines()),
    )  # fmt: skip


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--solvers", nargs="+", default=["explicit", "park"])
    parser.add_argument("--xla-flags", default=SUITE_FLAGS)
    parser.add_argument("--out", type=pathlib.Path, default=RESULTS / "bench_compile")
    parser.add_argument("--src", help="a checkout whose jaxballast to measure (default: installed)")
    parser.add_argument("--sample", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.sample:
        _use_source(args.src)
        print(json.dumps(dict(sample(args.sample), source=__import__("jaxballast").__file__)))
        return
    if args.repeats < 1:
        parser.error(f"--repeats must be >= 1; got {args.repeats}")
    if args.src and not (pathlib.Path(args.src) / "jaxballast" / "__init__.py").is_file():
        parser.error(f"--src must be a checkout holding jaxballast/; got {args.src!r}")
    env = dict(os.environ, JAX_ENABLE_COMPILATION_CACHE="false", EQX_ON_ERROR="nan")
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " " + args.xla_flags).strip()
    rows = []
    for solver in args.solvers:
        samples = []
        for _ in range(args.repeats):
            out = subprocess.run(
                [sys.executable, __file__, "--sample", solver]
                + (["--src", args.src] if args.src else []), env=env, check=True,
                capture_output=True, text=True,
            ).stdout  # fmt: skip
            samples.append(json.loads(out.strip().splitlines()[-1]))
        row = dict(solver=solver, repeats=args.repeats, instructions=samples[0]["instructions"])
        for key in ("trace_lower_s", "compile_s"):
            values = [s[key] for s in samples]
            row[key + "_median"] = statistics.median(values)
            row[key + "_min"] = min(values)
        rows.append(row)
    head = ("solver", "instr", "trace+lower s", "min", "compile s", "min")
    print(" ".join(f"{h:>{w}}" for h, w in zip(head, (9, 6, 14, 6, 10, 6), strict=True)))
    for r in rows:
        print(
            f"{r['solver']:>9} {r['instructions']:>6} {r['trace_lower_s_median']:>14.2f} "
            f"{r['trace_lower_s_min']:>6.2f} {r['compile_s_median']:>10.2f} "
            f"{r['compile_s_min']:>6.2f}"
        )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    with open(args.out.with_suffix(".csv"), "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    meta = dict(
        xla_flags=env["XLA_FLAGS"], python=sys.version.split()[0], source=args.src or "installed"
    )
    args.out.with_suffix(".json").write_text(json.dumps(dict(meta=meta, rows=rows), indent=2))
    print(f"wrote {args.out.with_suffix('.csv')}")


if __name__ == "__main__":
    main()
