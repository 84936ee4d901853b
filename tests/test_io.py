"""Saving and loading scenes, states and metric series (jaxballast._io)."""

import json

import jax
import numpy as np
import pytest

import jaxballast as jb
from jaxballast import _io
from jaxballast.scenes import FillSpec, fill_scene

N_STEPS = 50


@pytest.fixture(scope="module")
def moved():
    """A tiny fill scene after 50 steps (grains falling, a live contact state) and its dt."""
    scene, state, _ = fill_scene(FillSpec(n_grains=4, seed=0))
    dt = float(jb.stable_step(scene.params, scene.shapes, scene.n_grains))
    state = jb.solve(scene, state, N_STEPS, dt).final
    return scene, state, dt


def _leaves(tree):
    return jax.tree_util.tree_leaves(tree)


def _assert_bit_equal(a, b):
    la, lb = _leaves(a), _leaves(b)
    assert len(la) == len(lb)
    for x, y in zip(la, lb, strict=True):
        assert type(x) is type(y)
        assert np.asarray(x).dtype == np.asarray(y).dtype
        assert np.asarray(x).shape == np.asarray(y).shape
        assert np.asarray(x).tobytes() == np.asarray(y).tobytes()


def test_round_trip_bit_equal(tmp_path, moved):
    scene, state, _ = moved
    scene = scene.with_config(friction="regularized", onset_ramp=True).with_params(k_c=1234.5)
    path = _io.save(tmp_path / "s.npz", scene, state)
    scene2, state2 = _io.load(path)
    assert jax.tree_util.tree_structure((scene, state)) == jax.tree_util.tree_structure(
        (scene2, state2)
    )
    _assert_bit_equal((scene, state), (scene2, state2))
    assert scene2.config == scene.config and scene2.capacity == scene.capacity
    assert scene2.n_grains == scene.n_grains == 4
    assert float(scene2.params.k_c) == 1234.5


def test_loaded_run_continues_identically(tmp_path, moved):
    scene, state, dt = moved
    _io.save(tmp_path / "s.npz", scene, state)
    scene2, state2 = _io.load(tmp_path / "s.npz")
    a = jb.solve(scene, state, N_STEPS, dt).final
    b = jb.solve(scene2, state2, N_STEPS, dt).final
    _assert_bit_equal(a, b)
    assert float(a.t) > float(state.t)  # it really moved on


def test_header_is_readable(tmp_path, moved):
    scene, state, _ = moved
    _io.save(tmp_path / "s.npz", scene, state)
    with np.load(tmp_path / "s.npz") as data:
        header = json.loads(str(data["__header__"]))
    assert header["format"] == "jaxballast-state" and header["version"] == _io.VERSION
    assert header["dtype"] == "float64" and header["n_grains"] == 4
    assert header["config"]["friction"] == scene.config.friction
    assert header["capacity"]["pairs"] == scene.capacity.pairs


def test_refuses_to_overwrite(tmp_path, moved):
    scene, state, _ = moved
    path = tmp_path / "s.npz"
    path.write_bytes(b"precious")
    with pytest.raises(FileExistsError, match="s.npz"):
        _io.save(path, scene, state)
    assert path.read_bytes() == b"precious"
    _io.save(path, scene, state, overwrite=True)
    _assert_bit_equal(_io.load(path), (scene, state))


def test_interrupted_write_leaves_nothing(tmp_path, moved, monkeypatch):
    scene, state, _ = moved

    def broken_savez(f, **entries):
        f.write(b"half an archive")
        raise KeyboardInterrupt("interrupted mid-write")

    monkeypatch.setattr(_io.np, "savez", broken_savez)
    new, old = tmp_path / "new.npz", tmp_path / "old.npz"
    old.write_bytes(b"keep me")
    with pytest.raises(KeyboardInterrupt):
        _io.save(new, scene, state)
    with pytest.raises(KeyboardInterrupt):
        _io.save(old, scene, state, overwrite=True)
    assert not new.exists()
    assert old.read_bytes() == b"keep me"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["old.npz"]  # no temp files left


def test_load_errors(tmp_path, moved):
    with pytest.raises(FileNotFoundError, match="missing.npz"):
        _io.load(tmp_path / "missing.npz")
    junk = tmp_path / "junk.npz"
    junk.write_text("not an archive")
    with pytest.raises(ValueError, match="not a jaxballast state file"):
        _io.load(junk)
    other = tmp_path / "other.npz"
    np.savez(other, x=np.zeros(3))
    with pytest.raises(ValueError, match="not a jaxballast state file"):
        _io.load(other)
    scene, state, _ = moved
    path = _io.save(tmp_path / "s.npz", scene, state)
    with np.load(path) as data:
        entries = {k: data[k] for k in data.files}
    header = json.loads(str(entries["__header__"]))
    header["version"] = 99
    entries["__header__"] = np.asarray(json.dumps(header))
    np.savez(tmp_path / "future.npz", **entries)
    with pytest.raises(ValueError, match="version 99"):
        _io.load(tmp_path / "future.npz")


def test_foreign_class_is_refused(tmp_path, moved):
    scene, state, _ = moved
    path = _io.save(tmp_path / "s.npz", scene, state)
    with np.load(path) as data:
        entries = {k: data[k] for k in data.files}
    text = str(entries["__header__"]).replace("jaxballast._scene:Scene", "os:system")
    entries["__header__"] = np.asarray(text)
    np.savez(tmp_path / "evil.npz", **entries)
    with pytest.raises(ValueError, match="not part of jaxballast"):
        _io.load(tmp_path / "evil.npz")


def _series():
    return {
        "t": np.array([0.1, 0.2, np.inf]),
        "kinetic_energy": np.array([1.0 / 3.0, 2e-300, np.nan]),
        "steps": np.array([1, 2, 3], dtype=np.int32),
    }


@pytest.mark.parametrize("suffix", [".json", ".csv"])
def test_series_round_trip(tmp_path, suffix):
    series = _series()
    path = _io.save_series(tmp_path / f"s{suffix}", series)
    back = _io.load_series(path)
    assert list(back) == list(series)
    for k in series:
        np.testing.assert_array_equal(back[k], series[k])  # exact, inf and nan included
    if suffix == ".json":
        assert back["steps"].dtype == np.int32
    with pytest.raises(FileExistsError, match=f"s{suffix}"):
        _io.save_series(path, series)
    _io.save_series(path, {"t": np.zeros(2)}, overwrite=True)
    assert list(_io.load_series(path)) == ["t"]


def test_series_in_state_file(tmp_path, moved):
    scene, state, _ = moved
    path = _io.save(tmp_path / "s.npz", scene, state, series=_series())
    back = _io.load_series(path)
    for k, v in _series().items():
        np.testing.assert_array_equal(back[k], v)


def test_series_errors(tmp_path):
    with pytest.raises(ValueError, match="same length"):
        _io.save_series(tmp_path / "s.json", {"a": np.zeros(2), "b": np.zeros(3)})
    with pytest.raises(ValueError, match="1-D"):
        _io.save_series(tmp_path / "s.json", {"a": np.zeros((2, 2))})
    with pytest.raises(ValueError, match=".json or .csv"):
        _io.save_series(tmp_path / "s.txt", {"a": np.zeros(2)})
    with pytest.raises(FileNotFoundError, match="nope.json"):
        _io.load_series(tmp_path / "nope.json")
    (tmp_path / "bad.json").write_text('{"format": "something else"}')
    with pytest.raises(ValueError, match="not a jaxballast series file"):
        _io.load_series(tmp_path / "bad.json")
    assert not (tmp_path / "s.json").exists()
