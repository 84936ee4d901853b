"""Saving and loading scenes, states and metric series (jaxballast._io)."""

import json

import jax
import jax.numpy as jnp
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
    state = jb.solve(scene, state, N_STEPS * dt, dt).final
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
    a = jb.solve(scene, state, N_STEPS * dt, dt).final
    b = jb.solve(scene2, state2, N_STEPS * dt, dt).final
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


def _entries(path):
    with np.load(path) as data:
        return {k: data[k] for k in data.files}


def _rewrite(src, dst, entries, header=None):
    """Write `entries` (with `header` as the JSON header, if given) to `dst` like save does."""
    entries = dict(entries)
    if header is not None:
        entries["__header__"] = np.asarray(json.dumps(header))
    np.savez(dst, **entries)
    return dst


def _key_of(entries, name):
    """The archive entry (``a0007``) holding the array called `name` (e.g. ``state.q``)."""
    records = json.loads(str(entries["__header__"]))["arrays"]
    (i,) = [i for i, r in enumerate(records) if r["name"] == name]
    return f"a{i:04d}"


def test_header_records_every_array(tmp_path, moved):
    scene, state, _ = moved
    path = _io.save(tmp_path / "s.npz", scene, state)
    entries = _entries(path)
    records = json.loads(str(entries["__header__"]))["arrays"]
    assert len(records) == len(_leaves((scene, state)))
    by_name = {r["name"]: r for r in records}
    assert by_name["state.q"] == {"name": "state.q", "shape": [4, 3], "dtype": "float64"}
    assert by_name["state.t"]["shape"] == []
    assert by_name["scene.shapes.rho"]["shape"] == list(scene.shapes.rho.shape)
    for i, r in enumerate(records):
        assert list(entries[f"a{i:04d}"].shape) == r["shape"]


@pytest.mark.parametrize("keep", [0.2, 0.5, 0.97])
def test_truncated_file_is_corrupt(tmp_path, moved, keep):
    scene, state, _ = moved
    path = _io.save(tmp_path / "s.npz", scene, state, series=_series())
    data = path.read_bytes()
    path.write_bytes(data[: int(keep * len(data))])
    with pytest.raises(ValueError, match=r"s\.npz is corrupt") as exc:
        _io.load(path)
    assert exc.value.__class__ is ValueError
    with pytest.raises(ValueError, match=r"s\.npz is corrupt"):
        _io.load_series(path)


def test_damaged_array_is_corrupt(tmp_path, moved):
    import zipfile

    scene, state, _ = moved
    path = _io.save(tmp_path / "s.npz", scene, state)
    key = _key_of(_entries(path), "scene.shapes.rho")
    with zipfile.ZipFile(path) as z:
        info = z.getinfo(f"{key}.npy")
    data = bytearray(path.read_bytes())
    # the member's data starts after its 30-byte local header, name and extra field; skip the
    # .npy header too and flip bytes of the array itself (the zip CRC no longer matches)
    start = info.header_offset + 30 + len(info.filename) + 200
    data[start : start + 8] = bytes(b ^ 0xFF for b in data[start : start + 8])
    path.write_bytes(bytes(data))
    with pytest.raises(ValueError, match=r"s\.npz is corrupt: an array cannot be read"):
        _io.load(path)


def test_wrong_shape_disagreeing_with_header(tmp_path, moved):
    scene, state, _ = moved
    entries = _entries(_io.save(tmp_path / "s.npz", scene, state))
    entries[_key_of(entries, "state.q")] = np.zeros((3, 2))
    bad = _rewrite(None, tmp_path / "bad.npz", entries)
    with pytest.raises(ValueError) as exc:
        _io.load(bad)
    msg = str(exc.value)
    assert str(bad) in msg and "corrupt" in msg
    assert "state.q has shape (3, 2), expected (4, 3)" in msg


def test_wrong_dtype_disagreeing_with_header(tmp_path, moved):
    scene, state, _ = moved
    entries = _entries(_io.save(tmp_path / "s.npz", scene, state))
    key = _key_of(entries, "state.v")
    entries[key] = entries[key].astype(np.float32)
    bad = _rewrite(None, tmp_path / "bad.npz", entries)
    with pytest.raises(ValueError, match=r"bad\.npz is corrupt: state\.v has dtype float32"):
        _io.load(bad)


def _with_record(entries, name, array):
    """`entries` with the array `name` replaced and the header edited to agree with it."""
    entries = dict(entries)
    key = _key_of(entries, name)
    entries[key] = array
    header = json.loads(str(entries["__header__"]))
    (rec,) = [r for r in header["arrays"] if r["name"] == name]
    rec["shape"], rec["dtype"] = list(array.shape), str(array.dtype)
    return entries, header


@pytest.mark.parametrize(
    "name, make, found, expected",
    [
        ("state.q", lambda a: np.zeros((3, 2)), "(3, 2)", "(4, 3)"),
        ("state.v", lambda a: np.zeros((5, 3)), "(5, 3)", "(4, 3)"),
        ("state.t", lambda a: np.zeros(2), "(2,)", "()"),
        ("scene.shapes.radius", lambda a: a[:-1], "({nb1},)", "({nb},)"),
        ("scene.shapes.length", lambda a: a[:, :-1], "({nb}, {v1})", "({nb}, {v})"),
        ("scene.motion.pose0", lambda a: a[:-1], "({b1}, 3)", "({b}, 3)"),
        ("scene.params.k_c", lambda a: np.full(3, a), "(3,)", "()"),
    ],
)
def test_wrong_shape_agreeing_with_header(tmp_path, moved, name, make, found, expected):
    """Even a header edited to agree with a mis-shaped array does not get it loaded."""
    scene, state, _ = moved
    entries = _entries(_io.save(tmp_path / "s.npz", scene, state))
    array = make(entries[_key_of(entries, name)])
    bad = _rewrite(None, tmp_path / "bad.npz", *_with_record(entries, name, array))
    nb, v, b = scene.n_bodies, scene.shapes.max_vertices, scene.n_boundaries
    sizes = dict(nb=nb, nb1=nb - 1, v=v, v1=v - 1, b=b, b1=b - 1)
    with pytest.raises(ValueError) as exc:
        _io.load(bad)
    msg = str(exc.value)
    assert str(bad) in msg and "corrupt" in msg
    assert f"{name} has shape {found.format(**sizes)}, expected {expected.format(**sizes)}" in msg


def test_header_and_archive_disagree_on_count(tmp_path, moved):
    scene, state, _ = moved
    entries = _entries(_io.save(tmp_path / "s.npz", scene, state))
    last = max(k for k in entries if k.startswith("a"))
    del entries[last]
    bad = _rewrite(None, tmp_path / "bad.npz", entries)
    n = len(_leaves((scene, state)))
    with pytest.raises(ValueError, match=rf"bad\.npz is corrupt: the header lists {n} arrays"):
        _io.load(bad)


def test_garbled_header_is_corrupt(tmp_path, moved):
    scene, state, _ = moved
    entries = _entries(_io.save(tmp_path / "s.npz", scene, state))
    header = json.loads(str(entries["__header__"]))
    del header["tree"]["sequence"][1]["fields"]["q"]
    bad = _rewrite(None, tmp_path / "bad.npz", entries, header)
    with pytest.raises(ValueError, match=r"bad\.npz is corrupt"):
        _io.load(bad)
    entries["__header__"] = np.asarray('{"format": "jaxballast-state", "version": 1, ')
    bad = _rewrite(None, tmp_path / "bad2.npz", entries)
    with pytest.raises(ValueError, match=r"bad2\.npz is corrupt: its header cannot be read"):
        _io.load(bad)


def test_vtk_file_holds_the_bodies_and_the_contact_lines(tmp_path):
    """Two squares pressed into each other and the floor: one polygon per body at its world
    vertices (grains then boundaries, with kind, body, speed, force), one line per acting
    pair between the centroids carrying the pair's force; written whole, never over an
    existing file, only as .vtu (meshio reads it back)."""
    import meshio
    from helpers import square_on

    floor = [np.array([[-0.1, -0.02], [0.3, -0.02], [0.3, 0.0], [-0.1, 0.0]])]
    grains = [square_on(0.05, -1e-4, 0.04), square_on(0.0899, -1e-4, 0.04)]
    scene, q0 = jb.make_scene(grains, floor, allow_overlap=True)
    state = jb.initial_state(scene, q0, jnp.array([[0.1, 0.0, 1.0], [0.0, -0.2, 0.0]]))
    path = jb.save_vtk(tmp_path / "bed.vtu", scene, state)
    mesh = meshio.read(path)
    polys = [(c.data, i) for i, c in enumerate(mesh.cells) if c.type == "polygon"]
    lines = [(c.data, i) for i, c in enumerate(mesh.cells) if c.type == "line"]
    bodies = np.concatenate([mesh.cell_data["body"][i] for _, i in polys])
    assert sorted(bodies.tolist()) == [0, 1, 2]
    verts = np.asarray(jb.world_vertices(scene.shapes, jb.metrics.bodies(scene, state)[0]))
    speed = np.hypot(*np.asarray(state.v)[:, :2].T)
    for data, i in polys:
        for nodes, b, kind, v in zip(data, mesh.cell_data["body"][i], mesh.cell_data["kind"][i],
                                     mesh.cell_data["speed"][i], strict=True):  # fmt: skip
            np.testing.assert_allclose(mesh.points[nodes, :2], verts[b][: len(nodes)])
            assert kind == (0 if b < 2 else 1)
            assert v == pytest.approx(speed[b] if b < 2 else 0.0)
    chains = jb.metrics.force_chains(scene, state, grains_only=False)
    keep = np.asarray(chains.mask)
    assert len(lines) == 1 and len(lines[0][0]) == int(keep.sum()) >= 2  # grain-grain, floor
    np.testing.assert_allclose(
        np.sort(mesh.cell_data["force"][lines[0][1]]), np.sort(np.asarray(chains.magnitude)[keep])
    )
    with pytest.raises(FileExistsError):
        jb.save_vtk(path, scene, state)
    with pytest.raises(ValueError, match=".vtu"):
        jb.save_vtk(tmp_path / "bed.vtk", scene, state)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bed.vtu"]
