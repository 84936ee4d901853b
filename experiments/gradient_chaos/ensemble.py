"""The ensemble-averaged gradient against ensemble size: does averaging over beds make the
gradient of a long horizon informative again?

    python experiments/gradient_chaos/ensemble.py [--grains 12] [--members 8]
        [--horizons 0.025 0.05] [--out DIR]

``--members`` beds (seeds 0, 1, ...) of ``--grains`` grains are poured into one box (the
seed-0 bed's) and settled, then stacked (:func:`jaxballast.stack_members`). For each
horizon ``T`` (the defaults share one compiled program per mode), the base vibrates at
35 Hz, 0.5 mm, as in ``run.py``, and in one vmapped program each member's reverse-mode
derivative ``dJ_i/dA`` and its common-random-number central difference at 5 % of the
amplitude are computed. For each ensemble size ``M`` (1, 2, 4, ... up to ``--members``)
the members are split into disjoint groups of ``M``: the group means of the derivatives
estimate the ensemble gradient ``d mean(J)/dA`` that :func:`jaxballast.ensemble_objective`
gives (the mean of the members' gradients), and the difference of the group mean. Recorded
per (T, M): the spread of the group-mean AD derivative across groups (relative to the
all-member FD mean) and the ratio of each group's AD mean to its FD mean. Writes
``ensemble.csv``, ``ensemble.json`` and ``ensemble_table.md`` in ``--out`` (default
``results/`` next to this file).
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
from jaxballast.scenes import FillSpec, fill_members  # noqa: E402

HERE = pathlib.Path(__file__).resolve().parent
F0, A0, DT = 35.0, 5e-4, 5e-5  # Hz, m, s


def beds(n_grains: int, members: int):
    """The settled beds of seeds 0 .. members-1, every one in the seed-0 bed's box, stacked."""
    spec = FillSpec(n_grains=n_grains)
    return jb.stack_members(*fill_members(spec, range(members), jb.Params(), t_max=2.0))


def per_member(scene_b, state_b, T: float):
    """Each member's reverse-mode dJ/dA and its CRN central difference at 5 % (both (B,))."""

    def obj(sc, st, a):
        return jb.compaction_objective(sc, st, F0, a, duration=T, dt=DT, n_saves=20)[0]

    grad = jax.vmap(jax.grad(obj, argnums=2), in_axes=(0, 0, None))(scene_b, state_b, A0)
    values = jax.vmap(obj, in_axes=(0, 0, None))
    da = 0.05 * A0
    fd = (values(scene_b, state_b, A0 + da) - values(scene_b, state_b, A0 - da)) / (2 * da)
    return np.asarray(grad), np.asarray(fd)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--grains", type=int, default=12)
    ap.add_argument("--members", type=int, default=8)
    ap.add_argument("--horizons", type=float, nargs="+", default=[0.025, 0.05])
    ap.add_argument("--out", type=pathlib.Path, default=HERE / "results")
    args = ap.parse_args()
    if args.members < 2 or args.grains < 1:
        ap.error("--members must be >= 2 and --grains >= 1")
    args.out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    scene_b, state_b = beds(args.grains, args.members)
    print(f"{args.members} beds settled in {time.perf_counter() - t0:.0f} s", flush=True)
    sizes = [m for m in (1, 2, 4, 8, 16, 32) if m <= args.members]
    rows, members = [], []
    for T in args.horizons:
        t = time.perf_counter()
        ad, fd = per_member(scene_b, state_b, T)
        wall = time.perf_counter() - t
        members += [dict(horizon=T, seed=i, ad=float(a), fd=float(f)) for i, (a, f)
                    in enumerate(zip(ad, fd, strict=True))]  # fmt: skip
        reference = float(np.mean(fd))  # the all-member difference: the smooth target
        for m in sizes:
            groups = args.members // m
            ad_m = ad[: groups * m].reshape(groups, m).mean(1)
            fd_m = fd[: groups * m].reshape(groups, m).mean(1)
            rows.append(dict(
                horizon=T, M=m, groups=groups, fd_mean_all=reference,
                ad_group_means=[float(x) for x in ad_m],
                ratio_ad_to_fd=[float(a / f) if f else float("nan") for a, f in zip(ad_m, fd_m,
                                                                                      strict=True)],
                spread_ad=float(np.std(ad_m) / abs(reference)) if groups > 1 else float("nan"),
                wall_s=round(wall, 1),
            ))  # fmt: skip
            print(rows[-1], flush=True)
    with open(args.out / "ensemble.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(members[0]))
        w.writeheader()
        w.writerows(members)
    doc = dict(grains=args.grains, members=args.members, rows=rows, per_member=members)
    (args.out / "ensemble.json").write_text(json.dumps(doc, indent=1))
    table = ["| T (s) | M | groups | AD/FD of each group's mean | "
             "spread of group-mean AD / FD mean |", "|---:|---:|---:|---|---:|"]  # fmt: skip
    for r in rows:
        ratios = ", ".join(f"{x:.2g}" for x in r["ratio_ad_to_fd"])
        table.append(f"| {r['horizon']:g} | {r['M']} | {r['groups']} | {ratios} | "
                     f"{r['spread_ad']:.2g} |")  # fmt: skip
    (args.out / "ensemble_table.md").write_text("\n".join(table) + "\n")
    print("\n".join(table))


if __name__ == "__main__":
    main()
