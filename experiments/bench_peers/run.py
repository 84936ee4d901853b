"""jaxballast beside Box2D and pymunk on the standard scene (``scene.py``), in one run.

    python experiments/bench_peers/run.py [--sizes 1000] [--variants implicit explicit]
        [--dtypes float64 float32] [--peer-python PYTHON] [--duration 2.0]

For each size: the peers (``peers.py``, run with ``--peer-python``, default this Python;
an engine that is not installed there is reported as missing) at their usual fixed step of
1 ms, then jaxballast's explicit scheme, each configuration in a fresh process:

- ``implicit``: ``SemiImplicitEuler(dashpot="implicit")`` at ``stable_step(scene,
  solver=...)`` (the dashpot does not limit the step), with the damping ratio that keeps
  the restitution of an impact at 0.1 *at that step* (:func:`beta_for_restitution` at
  ``theta = h k_c``);
- ``explicit``: the explicit dashpot at its own stable step, with ``beta = 1.24`` (the
  clipped law's closed form for restitution 0.1): the setting of the project's first
  measurement.

Contact frequency ``k_c = 2 pi 1000`` rad/s, friction 0.6, density 2600 kg/m^2; the box's
walls 0.1 m thick. jaxballast runs through :func:`jaxballast.simulate` (chunks, buffers grown
as the pile needs); ``wall_s`` is the whole call, what a user waits, and ``compile_s`` the
XLA compilation inside it (``jax.monitoring``), so ``wall_s - compile_s`` is the stepping.
Every row is timed on the same machine in the same run; the table gives each one's time to
solution over Box2D's (these machines are shared and noisy: quote the ratios).

Writes ``experiments/results/bench_peers.csv`` and ``.json`` (``--name`` another name).
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import pathlib
import subprocess
import sys
import time

HERE = pathlib.Path(__file__).resolve().parent
RESULTS = HERE.parent / "results"
sys.path.insert(0, str(HERE))


def one_jaxballast(n: int, variant: str, dtype: str, duration: float) -> dict:
    """Run jaxballast on the standard scene of ``n`` grains (in this process)."""
    import jax

    jax.config.update("jax_enable_x64", dtype == "float64")
    import numpy as np
    import scene as sc

    import jaxballast as jb

    compiles = []
    jax.monitoring.register_event_duration_secs_listener(
        lambda event, d, **kw: (
            compiles.append(d) if event == "/jax/core/compile/backend_compile_duration" else None
        )
    )
    s = sc.make_scene(n)
    grains = [s.world(i) for i in range(n)]
    box = jb.box_polygons(s.width, s.wall_height, 0.1)
    solver = jb.SemiImplicitEuler(dashpot=variant)
    scene, q0 = jb.make_scene(
        grains, box, density=sc.DENSITY, params=jb.Params(k_c=sc.OMEGA_C, friction=sc.FRICTION),
        container=(0.0, 0.0, s.width, s.wall_height),
    )  # fmt: skip
    if variant == "implicit":  # the step does not depend on beta: keep e = 0.1 at it
        h = float(jb.stable_step(scene, solver=solver))
        beta = jb.beta_for_restitution(sc.RESTITUTION, h * sc.OMEGA_C, variant)
        scene = scene.with_params(beta=beta)
    else:  # the closed form's 1.24, and the step it allows
        beta = jb.beta_for_restitution(sc.RESTITUTION)
        scene = scene.with_params(beta=beta)
        h = float(jb.stable_step(scene, solver=solver))
    state = jb.initial_state(scene, q0)
    t0 = time.perf_counter()
    run = jb.simulate(scene, state, duration, h, solver=solver)
    wall = time.perf_counter() - t0
    q = np.asarray(run.final.q, float)
    phi, top = sc.porosity(s, q[:, :2], q[:, 2])
    inside = (q[:, 0] > 0) & (q[:, 0] < s.width) & (q[:, 1] > 0)
    steps = int(round(duration / h))
    return dict(
        engine=f"jaxballast {variant} dashpot", version=f"jaxballast {jb.__version__}",
        dtype=dtype, N=n, dt=h, steps=steps, wall_s=wall, compile_s=float(sum(compiles)),
        body_steps_per_s=n * steps / (wall - sum(compiles)), beta=beta,
        theta=h * sc.OMEGA_C, porosity=phi, pile_h=top, escaped=int((~inside).sum()),
        status=str(jb.Status.of(run.solution.status).describe()),
    )  # fmt: skip


def _child(args: list[str], python: str | None = None) -> dict | None:
    cmd = [python or sys.executable, *args]
    out = subprocess.run(cmd, capture_output=True, text=True, cwd=HERE)
    if out.returncode != 0:
        print(f"  failed: {' '.join(args)}\n{out.stderr.strip()[-600:]}", file=sys.stderr)
        return None
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[1000])
    ap.add_argument("--variants", nargs="+", default=["implicit"],
                    choices=["implicit", "explicit"])  # fmt: skip
    ap.add_argument("--dtypes", nargs="+", default=["float64"], choices=["float64", "float32"])
    ap.add_argument("--peer-python", default=None)
    ap.add_argument("--duration", type=float, default=2.0)
    ap.add_argument("--name", default="bench_peers", help="results file name (no suffix)")
    ap.add_argument("--one", nargs=3, metavar=("N", "VARIANT", "DTYPE"), help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.one:
        print(json.dumps(one_jaxballast(int(a.one[0]), a.one[1], a.one[2], a.duration)))
        return
    rows = []
    for n in a.sizes:
        for engine in ("box2d", "pymunk"):
            peer = [str(HERE / "peers.py"), engine, str(n), "1/1000", str(a.duration)]
            r = _child(peer, a.peer_python)
            rows.append(r or dict(engine=engine, N=n, missing=True))
            _report(rows[-1])
        for variant in a.variants:
            for dtype in a.dtypes:
                args = [str(HERE / "run.py"), "--duration", str(a.duration)]
                r = _child([*args, "--one", str(n), variant, dtype])
                rows.append(r or dict(engine=f"jaxballast {variant}", N=n, dtype=dtype,
                                      missing=True))  # fmt: skip
                _report(rows[-1])
    _table(rows)
    RESULTS.mkdir(exist_ok=True)
    meta = dict(host=os.uname().nodename, cpus=os.cpu_count(), loadavg=os.getloadavg(),
                time=time.strftime("%Y-%m-%d %H:%M:%S"), duration=a.duration)  # fmt: skip
    (RESULTS / f"{a.name}.json").write_text(json.dumps(dict(meta=meta, rows=rows), indent=1))
    keys = sorted({k for r in rows for k in r})
    with open(RESULTS / f"{a.name}.csv", "w", newline="") as f:
        w = csv.DictWriter(f, keys)
        w.writeheader()
        w.writerows(rows)


def _report(r: dict) -> None:
    if r.get("missing"):
        print(f"{r['engine']:>30s} N={r['N']}: not run", flush=True)
    else:
        print(f"{r['engine']:>30s} N={r['N']} {r.get('dtype', ''):7s} wall {r['wall_s']:8.2f} s "
              f"porosity {r['porosity']:.3f}", flush=True)  # fmt: skip


def _table(rows: list[dict]) -> None:
    print(
        "\n| engine | dtype | N | dt (s) | steps | wall (s) | compile (s) | body-steps/s "
        "| porosity | x Box2D |"
    )
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        if r.get("missing"):
            continue
        base = next((b for b in rows if b["engine"] == "Box2D" and b["N"] == r["N"]
                     and not b.get("missing")), None)  # fmt: skip
        ratio = f"{r['wall_s'] / base['wall_s']:.1f}" if base else "-"
        comp = f"{r['compile_s']:.1f}" if "compile_s" in r else "-"
        print(f"| {r['engine']} | {r.get('dtype', 'float64')} | {r['N']} | {r['dt']:.3g} | "
              f"{r['steps']} | {r['wall_s']:.1f} | {comp} | {r['body_steps_per_s'] / 1e6:.3f} M"
              f" | {r['porosity']:.3f} | {ratio} |")  # fmt: skip


if __name__ == "__main__":
    main()
