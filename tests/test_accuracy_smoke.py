"""Smoke test of the accuracy-vs-time study (experiments/accuracy_vs_time/run.py) on its
tiny ``smoke`` preset: 4 grains dropped into a box for 0.08 s (they land at ~0.045 s),
regularised friction, explicit and Park block runs against a Park reference at a quarter of
the smallest step (~60-90 s, mostly compilation; the Kvaerno5 variant, another ~30 s of
compilation, is tested under ``-m slow``). Units: m, s."""

import csv
import importlib.util
import math
import sys
from pathlib import Path

import pytest

import jaxballast as jb

pytestmark = pytest.mark.slow  # the study's own run; ~60-90 s of compilation

RUN = Path(__file__).resolve().parents[1] / "experiments" / "accuracy_vs_time" / "run.py"
FIG6 = {"explicit": [4, 8], "park_block": [2, 4]}  # Kvaerno5: the slow test below
NEWTON = int(jb.Status.NEWTON)  # a step whose Newton iteration did not converge (accepted)


def _load():
    spec = importlib.util.spec_from_file_location("accuracy_vs_time_run", RUN)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    mod = _load()
    out = tmp_path_factory.mktemp("accuracy")
    rows = mod.study("smoke", out=out, figures=("fig6",), quiet=True, fig6=FIG6)
    return mod, out, rows


def _runs(rows, name):
    return sorted((r for r in rows if r["label"] == "run" and r["variant"] == name),
                  key=lambda r: -r["dt"])  # fmt: skip


def test_every_run_finishes(study):
    """Reference, chaos floor and 4 runs, all to t_end with no status bit raised but the
    Newton-failure flag of the Park runs (counted in `newton_failed`)."""
    _, _, rows = study
    assert [r["label"] for r in rows[:2]] == ["reference", "chaos_floor"]
    assert len(rows) == 2 + 4
    for r in rows:
        assert r["finished"] and r["status"] & ~NEWTON == 0, r
        assert (r["status"] == NEWTON) == bool(r["newton_failed"]), r
        assert r["wall_s"] > 0 and r["cpu_s"] >= 0
        assert math.isclose(r["t_end"], 0.08)


def test_errors(study):
    """Explicit (order 1) errors halve with the step within a factor 1.5; Park at twice the
    explicit step beats it; the chaos floor of a 1e-9 m displacement is ~1e-9 m over the
    first 0.06 s (4 grains: not yet chaotic) and every error is finite."""
    _, _, rows = study
    e4, e8 = _runs(rows, "explicit")
    ratio = e8["err_traj"] / e4["err_traj"]
    assert 1 / 3 < ratio < 0.75, ratio
    p2, p4 = _runs(rows, "park_block")
    assert p4["err_traj"] < e8["err_traj"] and p2["err_traj"] < e4["err_traj"]
    floor = rows[1]
    assert 0.5e-9 < floor["err_traj"] < 1e-7, floor["err_traj"]
    for r in rows[1:]:
        for k in ("err_cog", "err_porosity", "err_surface", "err_traj"):
            assert math.isfinite(r[k]) and r[k] >= 0, (r["variant"], k, r[k])


def test_counters(study):
    """Newton counters: 1 to max_iters iterations per step, few failed steps (4 grains
    landing)."""
    _, _, rows = study
    for r in _runs(rows, "park_block"):
        assert 1 <= r["iters_per_step"] <= 8  # max_iters
        assert 0 <= r["newton_failed"] < 0.2 * r["accepted"]
        # steps: CHUNK per call; diffrax may add a round-off step at the end of a call
        assert r["steps"] == round(0.08 / r["dt"])
        assert r["steps"] <= r["accepted"] <= 1.05 * r["steps"]
        assert r["time_per_iter_ms"] > 0


def test_outputs(study):
    """CSV with the study's columns and one line per run; JSON, table and figures written."""
    mod, out, rows = study
    with open(out / "results" / "smoke.csv") as f:
        reader = csv.DictReader(f)
        lines = list(reader)
    assert reader.fieldnames == mod.COLUMNS
    assert len(lines) == len(rows)
    assert {"jax", "machine", "load_end"} <= set(
        __import__("json").loads((out / "results" / "smoke.json").read_text())["meta"]
    )
    assert (out / "results" / "smoke_table.md").read_text().count("\n") == len(rows) + 2
    assert (out / "fig6_smoke.png").stat().st_size > 1000
    assert (out / "pareto_smoke.png").stat().st_size > 1000


@pytest.mark.slow
def test_kvaerno5(tmp_path):
    """The Kvaerno5 variant (``reference_solve``) finishes, reports its accepted and rejected
    steps and stays within 1e-4 m of the Park reference over the first 0.06 s."""
    rows = _load().study("smoke", out=tmp_path, figures=("fig6",), quiet=True,
                         fig6={"kvaerno5": [1e-4]})  # fmt: skip
    (kv,) = [r for r in rows if r["variant"] == "kvaerno5"]
    assert kv["finished"] and kv["status"] == 0, kv
    assert kv["accepted"] > 0 and kv["steps"] == kv["accepted"] + kv["rejected"]
    assert kv["err_traj"] < 1e-4, kv["err_traj"]
