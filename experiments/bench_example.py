"""Time a shipped example as a user runs it, and what its step's accuracy costs and buys.

    python experiments/bench_example.py [--scene box_compaction_vertical]
        [--accuracy 0.1 0.2] [--seeds 0 1] [--float32] [--name NAME]

Each run is ``python -m jaxballast run FILE --out DIR`` in a fresh process (compiles
included), on a copy of the example with every stage's ``accuracy`` (the relative impact
error the explicit step is chosen for) and the bed's ``seed`` set. The wall time, the
steps and each stage's porosity and settlement are printed as a table and written to
``experiments/results/NAME.{csv,json}``: the change from one accuracy to the other is set
beside the change from one seed to the other, so the step's effect on the result can be
read against the bed-to-bed spread.
"""

from __future__ import annotations

import argparse
import csv
import json
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jaxballast as jb

EXAMPLES = Path(jb.__file__).parent / "scenes" / "examples"
RESULTS = Path(__file__).parent / "results"


def variant(text: str, accuracy: float, seed: int) -> str:
    """The example's text with every stage's accuracy and the bed's seed set (the shipped
    examples give neither an accuracy per stage nor more than one ``seed =`` line)."""
    if re.search(r"^\s*accuracy\s*=", text, re.M):
        raise SystemExit("bench_example: the example sets an accuracy itself; edit it by hand")
    out, n = re.subn(r'^(kind = "(fill|compact|load|tamp)")$', rf"\1\naccuracy = {accuracy}",
                     text, flags=re.M)  # fmt: skip
    out, m = re.subn(r"^seed = \d+$", f"seed = {seed}", out, count=1, flags=re.M)
    if n == 0 or m != 1:
        raise SystemExit("bench_example: no stage or no seed line found in the example")
    return out


def run_one(text: str, folder: Path, float32: bool) -> dict:
    scene = folder / "scene.toml"
    scene.write_text(text)
    cmd = [sys.executable, "-m", "jaxballast", "run", str(scene), "--out", str(folder / "out")]
    cmd += ["--float32"] if float32 else []
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    stages = json.loads((folder / "out" / "metrics.json").read_text())["stages"]
    return {"wall_s": wall, "stages": stages}


def row(seed, accuracy, float32, result) -> dict:
    stages = result["stages"]  # metrics.json: one flat table per stage
    first, last = stages[0], stages[-1]
    return {
        "seed": seed, "accuracy": accuracy, "precision": "float32" if float32 else "float64",
        "wall_s": round(result["wall_s"], 1),
        "steps": sum(int(s["steps"]) for s in stages),
        "fill_porosity": first.get("porosity"), "porosity": last.get("porosity"),
        "settlement_mm": None if last.get("settlement") is None else 1e3 * last["settlement"],
    }  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scene", default="box_compaction_vertical")
    ap.add_argument("--accuracy", type=float, nargs="+", default=[0.1, 0.2])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--float32", action="store_true", help="also each run in float32")
    ap.add_argument("--name", default=None)
    args = ap.parse_args()
    text = (EXAMPLES / f"{args.scene}.toml").read_text()
    rows = []
    header = f"{'seed':>4} {'accuracy':>8} {'precision':>9} {'wall s':>7} {'steps':>7} "
    header += f"{'fill n':>7} {'n':>7} {'settle mm':>9}"
    print(header)
    for seed in args.seeds:
        for acc in args.accuracy:
            for f32 in (False, True) if args.float32 else (False,):
                with tempfile.TemporaryDirectory() as tmp:
                    r = row(seed, acc, f32, run_one(variant(text, acc, seed), Path(tmp), f32))
                rows.append(r)
                settle = "" if r["settlement_mm"] is None else f"{r['settlement_mm']:9.2f}"
                print(f"{seed:4d} {acc:8.3g} {r['precision']:>9} {r['wall_s']:7.1f} "
                      f"{r['steps']:7d} {r['fill_porosity']:7.4f} {r['porosity']:7.4f} {settle}",
                      flush=True)  # fmt: skip
    name = args.name or f"bench_example_{args.scene}"
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / f"{name}.json").write_text(json.dumps({"scene": args.scene, "rows": rows}, indent=1))
    with open(RESULTS / f"{name}.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    print(f"wrote {RESULTS / name}.{{csv,json}}")


if __name__ == "__main__":
    main()
