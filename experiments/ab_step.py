"""One explicit step of a checkout, timed for an A/B comparison of two checkouts.

    python experiments/ab_step.py [--n 1000] [--cache DIR]

The settled packing of ``--n`` grains of ``bench_step.py`` (built once and cached in
``--cache``), ``SemiImplicitEuler.step`` scanned 50 times in one jitted call, 9 timed calls;
prints the checkout the package was imported from and the median and minimum ms per step.
To compare two commits, run it alternately from each (a second checkout's package first on
the path: ``cd OTHER && PYTHONPATH=OTHER python experiments/ab_step.py``), pinned to one
core (``taskset -c 0``), several times: these machines drift by half from run to run, so
compare the pairs, not single figures."""

import argparse
import pathlib
import statistics
import sys

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import bench_step as bs  # noqa: E402

import jaxballast as jb  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1000)
    ap.add_argument("--cache", type=pathlib.Path, default=bs.CACHE)
    args = ap.parse_args(argv)
    scene, state = bs.packing(args.n, args.cache)
    dt = float(jb.stable_step(scene.params, scene.shapes, scene.n_grains))
    scene, state, _ = bs.sized(scene, state, dt)
    res = bs.bench_scan(scene, state, dt, 50, 9)
    ms = [t / 50 * 1e3 for t in res["times"]]
    where = pathlib.Path(jb.__file__).parents[1]
    print(f"{where} N={args.n} ms/step median {statistics.median(ms):.3f} min {min(ms):.3f}")


if __name__ == "__main__":
    main()
