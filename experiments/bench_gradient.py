"""The cost of the compaction objective's gradient relative to the objective itself, in reverse
mode (checkpointed adjoint) and forward mode (one jvp per parameter, vmapped), against the
horizon.

The bed: ``--grains`` grains poured into a box (``FillSpec(seed=0)``, friction 0.6) and
settled at the stable step. The objective: :func:`jaxballast.compaction_objective` of a
vertical base vibration (35 Hz, 0.5 mm) from that bed, for each ``--durations`` horizon at
the stable step, 20 saves. For each horizon and each of

- ``primal``: the objective alone,
- ``reverse``: ``jax.value_and_grad`` over (frequency, amplitude),
- ``forward``: ``jaxballast.tune``'s forward mode (two jvps in one vmapped program, the solve in
  ``diffrax.ForwardMode``),

the first call (trace + compile + run) and the median of ``--repeats`` calls after it are
timed (``block_until_ready``). The ratio is the median over the primal's median; the
gradients of the two modes are compared as a check.

    python experiments/bench_gradient.py [--grains 40] [--durations 0.02 0.05 0.1]
        [--repeats 3] [--out experiments/results/bench_gradient]

Prints a table and writes ``<out>.csv`` and ``<out>.json``.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import pathlib
import platform
import statistics
import time

import jax

jax.config.update("jax_enable_x64", True)

import diffrax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import jaxballast as jb  # noqa: E402
from jaxballast._tune import forward_value_and_grad  # noqa: E402
from jaxballast.scenes import FillSpec, fill, fill_scene  # noqa: E402

RESULTS = pathlib.Path(__file__).parent / "results"
POINT = (35.0, 5e-4)  # Hz, m


def bed(n_grains: int):
    scene, state, _ = fill_scene(FillSpec(n_grains=n_grains, seed=0), jb.Params(friction=0.6))
    run = fill(scene, state, t_max=1.5, accuracy="stable")
    return run.scene, run.final


def timed(fn, repeats: int) -> tuple[float, float, object]:
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn())
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return first, statistics.median(times), out


def bench(scene, state, duration: float, repeats: int) -> list[dict]:
    dt = float(jb.stable_step(scene))
    kw = dict(duration=duration, dt=dt, n_saves=20)
    reverse_obj = lambda f, a: jb.compaction_objective(scene, state, f, a, **kw)[0]
    forward_obj = lambda f, a: jb.compaction_objective(
        scene, state, f, a, adjoint=diffrax.ForwardMode(), **kw
    )[0]
    u = jnp.asarray(POINT)
    cases = {
        "primal": lambda: reverse_obj(*POINT),
        "reverse": lambda: jax.value_and_grad(lambda u: reverse_obj(u[0], u[1]))(u),
        "forward": lambda: forward_value_and_grad(lambda u: forward_obj(u[0], u[1]))(u),
    }
    rows, grads = [], {}
    for name, fn in cases.items():
        first, median, out = timed(fn, repeats)
        if name != "primal":
            grads[name] = np.asarray(out[1])
        rows.append(dict(duration_s=duration, steps=round(duration / dt), mode=name,
                         first_call_s=round(first, 3), median_s=round(median, 4)))  # fmt: skip
    base = rows[0]["median_s"]
    rel = float(np.max(np.abs(grads["forward"] - grads["reverse"]) / np.abs(grads["reverse"])))
    for r in rows:
        r["ratio_to_primal"] = round(r["median_s"] / base, 2)
        r["forward_vs_reverse_rel_diff"] = rel
    return rows


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--grains", type=int, default=40)
    parser.add_argument("--durations", type=float, nargs="+", default=[0.02, 0.05, 0.1])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", type=pathlib.Path, default=RESULTS / "bench_gradient")
    args = parser.parse_args(argv)
    if args.grains < 1 or args.repeats < 1 or min(args.durations) <= 0:
        parser.error("--grains and --repeats must be >= 1 and every duration > 0")
    meta = dict(
        device=str(jax.devices()[0]), jax=jax.__version__, machine=platform.machine(),
        cpus=os.cpu_count(), xla_flags=os.environ.get("XLA_FLAGS"), grains=args.grains,
        point=POINT, repeats=args.repeats, load_average=os.getloadavg(),
    )  # fmt: skip
    print(json.dumps(meta), flush=True)
    scene, state = bed(args.grains)
    rows = []
    for d in args.durations:
        rows += bench(scene, state, d, args.repeats)
        for r in rows[-3:]:
            print(r, flush=True)
    cols = list(rows[0])
    print(" | ".join(f"{c:>14s}" for c in cols))
    for r in rows:
        print(" | ".join(f"{str(r[c])[:14]:>14s}" for c in cols))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    with open(args.out.with_suffix(".csv"), "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols)
        w.writeheader()
        w.writerows(rows)
    args.out.with_suffix(".json").write_text(json.dumps(dict(meta=meta, rows=rows), indent=1))
    print(f"wrote {args.out.with_suffix('.csv')} and {args.out.with_suffix('.json')}")


if __name__ == "__main__":
    main()
