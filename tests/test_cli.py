"""The ``jaxballast`` command line (jaxballast.cli) on a tiny scene."""

import contextlib
import io
import json

import numpy as np
import pytest

from jaxballast import _io, cli

TINY = ["fill", "--n", "4", "--t-max", "0.05", "--no-progress"]


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """One tiny ``jaxballast fill`` run: its output folder, exit code and captured stdout."""
    out = tmp_path_factory.mktemp("cli") / "fill"
    stdout = io.StringIO()
    with contextlib.redirect_stdout(stdout):
        code = cli.main([*TINY, "--out", str(out)])
    return out, code, stdout.getvalue()


def test_fill_writes_all_outputs(tiny_run):
    out, code, _ = tiny_run
    assert code == 0
    assert sorted(p.name for p in out.iterdir()) == sorted(cli.OUTPUTS)
    for name in ("fill.png", "series.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    doc = json.loads((out / "metrics.json").read_text())
    m = doc["metrics"]
    assert m["grains"] == 4 and m["steps"] > 0
    assert m["model_time_s"] == pytest.approx(0.05, rel=1e-3)
    assert doc["config"]["dtype"] == "float64" and doc["config"]["n_grains"] == 4
    scene, state = _io.load(out / "state.npz")
    assert scene.n_grains == 4 and float(state.t) == m["model_time_s"]
    series = _io.load_series(out / "state.npz")
    assert series["t"][0] == 0.0 and np.all(np.diff(series["t"]) > 0)
    assert series["kinetic_energy"][-1] == pytest.approx(m["kinetic_energy_J_per_m"])


def test_fill_prints_metrics(tiny_run):
    _, _, text = tiny_run
    for label in ("grains: 4", "model time reached", "settled: no", "wall time", "steps",
                  "porosity", "bed height", "kinetic energy", "COG height", "mean speed",
                  "max speed", "coordination number", "max contact force"):  # fmt: skip
        assert label in text


def test_refuses_second_run(tiny_run, capsys):
    out, _, _ = tiny_run
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    assert cli.main([*TINY, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "--overwrite" in err and str(out) in err
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before


def test_refuses_if_any_output_exists(tmp_path, capsys):
    (tmp_path / "metrics.json").write_text("{}")
    assert cli.main([*TINY, "--out", str(tmp_path)]) == 2
    assert "metrics.json" in capsys.readouterr().err
    assert [p.name for p in tmp_path.iterdir()] == ["metrics.json"]


@pytest.mark.parametrize(
    "args, option, hint",
    [
        (["--n", "0"], "--n", "[1, 100000]"),
        (["--n", "2.5"], "--n", "integer"),
        (["--t-max", "-1"], "--t-max", "(0, 10000] s"),
        (["--t-max", "nan"], "--t-max", "(0"),
        (["--k-c", "0"], "--k-c", "rad/s"),
        (["--beta", "-0.1"], "--beta", "[0, 10]"),
        (["--friction", "x"], "--friction", "[0, 10]"),
        (["--seed", "-3"], "--seed", "[0,"),
        (["--float32", "--float64"], "--float64", "not allowed"),
    ],
)
def test_bad_arguments(tmp_path, capsys, args, option, hint):
    with pytest.raises(SystemExit) as exc:
        cli.main(["fill", *args, "--out", str(tmp_path / "x")])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert option in err and hint in err
    assert not (tmp_path / "x").exists()


def test_needs_a_command(capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main([])
    assert exc.value.code == 2
    assert "COMMAND" in capsys.readouterr().err


def test_defaults_and_precision_flags():
    parse = lambda *a: cli.build_parser().parse_args(["fill", *a])
    args = parse()
    assert (args.n, args.seed, args.t_max, args.k_c, args.beta, args.friction) == (
        300, 0, 3.0, 2000.0, 0.9, 0.6
    )
    assert args.float64 and args.progress and not args.overwrite
    assert str(args.out) == "runs/fill"
    assert parse("--float32").float64 is False and parse("--float64").float64 is True
    assert parse("--no-progress").progress is False
