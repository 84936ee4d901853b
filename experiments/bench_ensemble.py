"""Throughput of an ensemble: B poured beds run as one vmapped program (:func:`jb.ensemble`)
against a Python loop of single runs of the same members (one compiled program, the
members padded to the same shapes), on one device.

    python experiments/bench_ensemble.py [--members 8] [--grains 20] [--duration 0.2]

For each way the run is timed after a warm-up call (compilation apart), ``--repeats`` times,
and the minimum is kept (the machine is shared). Prints a table and writes
``experiments/results/bench_ensemble.csv`` and ``.json``: member-seconds of model time per
wall second, and the ratio.
"""

from __future__ import annotations

import argparse
import csv
import json
import pathlib
import time

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

import jaxballast as jb  # noqa: E402
from jaxballast.scenes import FillSpec, fill_scene  # noqa: E402

RESULTS = pathlib.Path(__file__).resolve().parent / "results"


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--members", type=int, default=8)
    parser.add_argument("--grains", type=int, default=20)
    parser.add_argument("--duration", type=float, default=0.2, help="model time (s)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", type=pathlib.Path, default=RESULTS / "bench_ensemble")
    args = parser.parse_args(argv)
    built = [fill_scene(FillSpec(n_grains=args.grains, seed=s, width=0.6, wall_height=0.8))
             for s in range(args.members)]  # fmt: skip
    scenes, states = [b[0] for b in built], [b[1] for b in built]
    dt = float(min(float(jb.stable_step(s)) for s in scenes))
    warm = jb.ensemble(scenes, states, args.duration, dt, n_saves=4)  # compiles
    batch = warm.scene  # the members as the ensemble padded them: one shape for the loop
    member = lambda i: jax.tree_util.tree_map(lambda a: a[i], batch)  # noqa: E731
    singles = [member(i) for i in range(args.members)]
    starts = [jb.initial_state(s, st.q, st.v, st.t) for s, st in zip(singles, states,
                                                                    strict=True)]  # fmt: skip
    jax.block_until_ready(jb.solve(singles[0], starts[0], args.duration, dt, n_saves=4).q)

    def loop():
        for s, st in zip(singles, starts, strict=True):
            jax.block_until_ready(jb.solve(s, st, args.duration, dt, n_saves=4).q)

    def batched():
        jax.block_until_ready(jb.ensemble(scenes, states, args.duration, dt, n_saves=4)
                              .solution.q)  # fmt: skip

    rows = []
    for name, fn in (("python loop of single runs", loop), ("jb.ensemble (vmap)", batched)):
        times = []
        for _ in range(args.repeats):
            t = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t)
        wall = min(times)
        rows.append(dict(way=name, members=args.members, grains=args.grains,
                         duration_s=args.duration, dt_s=dt, wall_s=wall,
                         member_seconds_per_s=args.members * args.duration / wall))  # fmt: skip
    ratio = rows[0]["wall_s"] / rows[1]["wall_s"]
    print(f"{'way':<30} {'wall s':>8} {'member-s/s':>11}")
    for r in rows:
        print(f"{r['way']:<30} {r['wall_s']:8.2f} {r['member_seconds_per_s']:11.3f}")
    print(f"ensemble over loop: {ratio:.2f}x ({args.members} members of {args.grains} grains, "
          f"{args.duration} s, {len(jax.devices())} device)")  # fmt: skip
    args.out.parent.mkdir(parents=True, exist_ok=True)
    with open(f"{args.out}.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    meta = dict(ratio=ratio, devices=[str(d) for d in jax.devices()])
    pathlib.Path(f"{args.out}.json").write_text(json.dumps(dict(meta=meta, rows=rows), indent=1))
    return np.asarray(ratio)


if __name__ == "__main__":
    main()
