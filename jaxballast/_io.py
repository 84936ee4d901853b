"""Saving and loading: a scene with its state in one ``.npz`` file, metric series as JSON/CSV.

**State files.** :func:`save` writes every array leaf of the ``(scene, state)`` pytree to an
``.npz`` archive (``a0000``, ``a0001``, ...) together with a JSON header (``__header__``)
holding the format name and version, the float dtype, ``n_grains``, the
:class:`~jaxballast.PhysicsConfig` and :class:`~jaxballast.Capacity` fields, and a description
of the tree (class of every node, static fields, which array goes where). :func:`load`
rebuilds the same pytree: every leaf is bit-equal and the static configuration is the same,
so a loaded run continues exactly like the original. Only classes of this package are
rebuilt; nothing is unpickled.

**Checks on load.** The header also records the name (e.g. ``state.q``), shape and dtype of
every array. :func:`load` compares each array it reads with that record and checks the
shapes that must fit together (``state.t`` a scalar, ``state.q`` and ``state.v``
``(n_grains, 3)``, every ``scene.shapes`` table ``(n_bodies, ...)``, the boundary motion
``(n_bodies - n_grains, ...)``, scalar parameters). A truncated or damaged archive, or one
whose arrays disagree with its header, raises ``ValueError`` naming the file and saying it is
corrupt (and, for a mis-shaped array, the field with the expected and the found shape), so a
bad file fails when it is read and not later inside a simulation.

**Series files.** :func:`save_series` writes a run's metric series (name -> ``(T,)`` array,
e.g. ``t`` and :func:`~jaxballast._metrics.series`) to ``.json`` (dtypes kept) or ``.csv``
(read back as float64); values round-trip exactly, ``inf`` and ``nan`` included.

**Safety.** Every writer refuses to replace an existing file unless ``overwrite=True``
(``FileExistsError`` naming the path) and writes atomically: the data goes to a temporary file
next to the target, which is renamed into place only once it is complete, so a failure never
leaves a partial file nor destroys what was there.
"""

from __future__ import annotations

import csv
import dataclasses
import importlib
import io
import json
import math
import os
import sys
import tempfile
import time
import zipfile
from collections.abc import Callable, Mapping
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._config import Capacity, PhysicsConfig
from ._geometry import world_vertices
from ._scene import Scene
from ._simulate import Checkpoint
from ._state import State
from ._version import __version__

__all__ = [
    "save", "load", "save_series", "load_series", "save_vtk", "save_checkpoint",
    "load_checkpoint", "checkpoint_writer", "save_tree", "load_tree", "atomic_write",
    "atomic_write_path", "FORMAT", "VERSION",
]  # fmt: skip

FORMAT = "jaxballast-state"
SERIES_FORMAT = "jaxballast-series"
VERSION = 1
_HEADER = "__header__"
_SERIES_PREFIX = "series/"


# --------------------------------------------------------------------------------------------
# Atomic writes


def atomic_write(path, write: Callable[[io.BufferedWriter], None], overwrite: bool = False) -> Path:
    """Write a file atomically: ``write(f)`` fills a temporary file in the target's folder,
    which then replaces `path` in one rename. Missing parent folders are created.

    Raises ``FileExistsError`` (naming `path`) if it exists and `overwrite` is False; then
    nothing is written. If ``write`` raises, the temporary file is removed and `path` is left
    as it was. **Returns:** the path written.
    """
    path = Path(path)
    _refuse_existing(path, overwrite)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.chmod(tmp, 0o666 & ~umask())  # mkstemp makes 0600; give a normal file's mode
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        _publish(Path(tmp), path, overwrite)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def atomic_write_path(path, write: Callable[[Path], None], overwrite: bool = False) -> Path:
    """:func:`atomic_write` for writers that take a file name (meshio, matplotlib's movie
    writers): ``write(tmp)`` fills a temporary file beside `path` (its suffix kept, so the
    writer sees the format), which then replaces `path` in one rename. Same guarantees:
    an existing `path` is refused without `overwrite`, and a failed write leaves nothing."""
    path = Path(path)
    _refuse_existing(path, overwrite)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=path.suffix)
    os.close(fd)
    try:
        write(Path(tmp))
        os.chmod(tmp, 0o666 & ~umask())
        _publish(Path(tmp), path, overwrite)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _refuse_existing(path: Path, overwrite: bool):
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path} exists; pass overwrite=True to replace it")


def _publish(tmp: Path, path: Path, overwrite: bool):
    """Move the finished temporary file into place; without `overwrite`, never clobber a file
    that appeared meanwhile (a hard link fails if the target exists)."""
    if overwrite:
        os.replace(tmp, path)
        return
    try:
        os.link(tmp, path)
    except FileExistsError:
        raise FileExistsError(f"{path} exists; pass overwrite=True to replace it") from None
    except OSError:  # file system without hard links
        _refuse_existing(path, overwrite)
        os.replace(tmp, path)
        return
    tmp.unlink()


# --------------------------------------------------------------------------------------------
# Pytree <-> (JSON description, arrays)


def _class_name(obj) -> str:
    cls = type(obj)
    return f"{cls.__module__}:{cls.__qualname__}"


def _encode(node, arrays: list[np.ndarray], names: list[str], where: str):
    """JSON description of `node` (found at `where`, e.g. ``state.contacts``); array leaves
    are appended to `arrays`, their names to `names`, and referenced by index."""
    if isinstance(node, (jax.Array, np.ndarray)):
        arrays.append(np.asarray(node))
        names.append(where)
        return {"array": len(arrays) - 1, "jax": isinstance(node, jax.Array)}
    if node is None or isinstance(node, (bool, int, float, str)):
        return {"value": _encode_scalar(node)}
    if isinstance(node, dict) and all(isinstance(k, str) for k in node):
        return {"dict": {k: _encode(v, arrays, names, f"{where}[{k!r}]") for k, v in node.items()}}
    if dataclasses.is_dataclass(node):
        keys = [f.name for f in dataclasses.fields(node)]
    elif isinstance(node, tuple) and hasattr(node, "_fields"):  # NamedTuple
        keys = list(node._fields)
    elif isinstance(node, (tuple, list)):
        items = [_encode(x, arrays, names, f"{where}[{i}]") for i, x in enumerate(node)]
        return {"sequence": items, "tuple": isinstance(node, tuple)}
    else:
        raise TypeError(f"save: cannot store a {type(node).__name__} in a state file")
    fields = {k: _encode(getattr(node, k), arrays, names, f"{where}.{k}") for k in keys}
    return {"class": _class_name(node), "fields": fields}


def _encode_scalar(x):
    if isinstance(x, float) and not math.isfinite(x):
        return {"float": repr(x)}
    return x


def _decode_scalar(x):
    return float(x["float"]) if isinstance(x, dict) else x


class _Refused(ValueError):
    """A well-formed state file that names something :func:`load` will not build."""


def _resolve(name: str) -> type:
    module, _, qualname = name.partition(":")
    if not (module == "jaxballast" or module.startswith("jaxballast.")):
        raise _Refused(f"state file names class {name!r}, which is not part of jaxballast")
    obj = importlib.import_module(module)
    for part in qualname.split("."):
        obj = getattr(obj, part)
    return obj


def _decode(spec, arrays):
    if "array" in spec:
        a = arrays[spec["array"]]
        return jnp.asarray(a) if spec["jax"] else a
    if "value" in spec:
        return _decode_scalar(spec["value"])
    if "sequence" in spec:
        items = [_decode(s, arrays) for s in spec["sequence"]]
        return tuple(items) if spec["tuple"] else items
    if "dict" in spec:
        return {k: _decode(s, arrays) for k, s in spec["dict"].items()}
    cls = _resolve(spec["class"])
    fields = {k: _decode(s, arrays) for k, s in spec["fields"].items()}
    return _build(cls, fields)


def _build(cls: type, fields: dict):
    """An instance of `cls` with exactly these field values. Modules are rebuilt the way
    :mod:`equinox` unflattens them (no ``__init__``, which may convert values); plain
    dataclasses and named tuples through their constructors (which validate)."""
    if issubclass(cls, eqx.Module):
        expected = {f.name for f in dataclasses.fields(cls)}
        for f in dataclasses.fields(cls):  # a field added since the file was written
            if f.name not in fields and f.default is None:
                fields = {**fields, f.name: None}
        if set(fields) != expected:
            raise TypeError(
                f"{cls.__qualname__} has fields {sorted(expected)}; the file gives {sorted(fields)}"
            )
        obj = object.__new__(cls)
        for k, v in fields.items():
            object.__setattr__(obj, k, v)
        return obj
    if dataclasses.is_dataclass(cls):
        return cls(**fields)
    return cls(**fields)  # NamedTuple


# --------------------------------------------------------------------------------------------
# Scene + state files


def _header(scene: Scene, state: State, tree, series_names, arrays, names) -> dict:
    return {
        "format": FORMAT,
        "version": VERSION,
        "jaxballast_version": _package_version(),
        "dtype": str(np.asarray(state.q).dtype),
        "n_grains": scene.n_grains,
        "config": dataclasses.asdict(scene.config),
        "capacity": dataclasses.asdict(scene.capacity),
        "series": list(series_names),
        "tree": tree,
        "arrays": [
            {"name": n, "shape": list(a.shape), "dtype": str(a.dtype)}
            for n, a in zip(names, arrays, strict=True)
        ],
    }


def _package_version() -> str:
    return __version__


def save(
    path,
    scene: Scene,
    state: State,
    series: Mapping[str, np.ndarray] | None = None,
    overwrite: bool = False,
) -> Path:
    """Write a scene and its state (and optionally a run's metric series) to one ``.npz`` file.

    **Arguments:**

    - `path`: target file (written exactly there; ``.npz`` is the customary suffix).
    - `scene`: the :class:`~jaxballast.Scene` (arrays and static config).
    - `state`: the :class:`~jaxballast.State` (time, poses, velocities, contact history).
    - `series`: optional name -> ``(T,)`` arrays, read back with :func:`load_series`.
    - `overwrite`: replace an existing file (otherwise ``FileExistsError``).

    The write is atomic. **Returns:** the path written.
    """
    if not isinstance(scene, Scene) or not isinstance(state, State):
        raise TypeError(
            f"save: expected a Scene and a State; got {type(scene).__name__}, "
            f"{type(state).__name__}"
        )
    arrays: list[np.ndarray] = []
    names: list[str] = []
    parts = [_encode(scene, arrays, names, "scene"), _encode(state, arrays, names, "state")]
    tree = {"sequence": parts, "tuple": True}
    series = {} if series is None else _check_series(series)
    entries = {f"a{i:04d}": a for i, a in enumerate(arrays)}
    entries.update({_SERIES_PREFIX + k: v for k, v in series.items()})
    header = _header(scene, state, tree, series, arrays, names)
    entries[_HEADER] = np.asarray(json.dumps(header))
    return atomic_write(path, lambda f: np.savez(f, **entries), overwrite)


_ZIP_MAGIC = b"PK"

_READ_ERRORS = (
    zipfile.BadZipFile, OSError, EOFError, KeyError, IndexError, TypeError, AttributeError,
    ImportError, ValueError, json.JSONDecodeError, UnicodeDecodeError,
)  # fmt: skip
"""What reading a damaged archive, entry or header may raise (zipfile, numpy, json)."""


def _corrupt(path, what: str) -> ValueError:
    return ValueError(f"{path} is corrupt: {what}")


def _read_npz(path) -> tuple[dict, np.lib.npyio.NpzFile]:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no state file at {path}")
    try:
        data = np.load(path, allow_pickle=False)
    except Exception as err:  # noqa: BLE001 - any reader failure means "not our format"
        with open(path, "rb") as f:
            looks_zip = f.read(len(_ZIP_MAGIC)) == _ZIP_MAGIC
        if looks_zip:  # an archive, but not a whole one (e.g. truncated)
            raise _corrupt(path, f"not a readable .npz archive ({err})") from err
        raise ValueError(f"{path} is not a jaxballast state file (not an .npz archive)") from err
    if not isinstance(data, np.lib.npyio.NpzFile) or _HEADER not in data.files:
        if isinstance(data, np.lib.npyio.NpzFile):
            data.close()
        raise ValueError(f"{path} is not a jaxballast state file (no {_HEADER} entry)")
    try:
        header = json.loads(str(data[_HEADER]))
    except _READ_ERRORS as err:
        data.close()
        raise _corrupt(path, f"its header cannot be read ({err})") from err
    if not isinstance(header, dict):
        data.close()
        raise _corrupt(path, "its header is not a JSON object")
    if header.get("format") != FORMAT:
        raise ValueError(f"{path} is not a jaxballast state file (format {header.get('format')!r})")
    if header.get("version") != VERSION:
        raise ValueError(
            f"{path} has state-file version {header.get('version')!r}; this jaxballast reads "
            f"version {VERSION}"
        )
    return header, data


def _check_dtype(path, header):
    if header["dtype"] == "float64" and not jax.config.jax_enable_x64:
        raise ValueError(
            f"{path} holds a float64 state but JAX runs in float32; enable float64 first with "
            "jax.config.update('jax_enable_x64', True)"
        )


def load(path) -> tuple[Scene, State]:
    """Read a file written by :func:`save`. **Returns:** ``(scene, state)``, every array leaf
    bit-equal to what was saved and the same static config.

    Raises ``FileNotFoundError`` for a missing file and ``ValueError`` (naming the file) for a
    file that is not a state file, has another format version, holds float64 data while JAX
    runs in float32, or is corrupt: a damaged archive, or an array whose shape or dtype
    disagrees with the header or with the scene (the message names the field, e.g.
    ``state.q``, and the expected and found shapes).
    """
    path = Path(path)
    header, data = _read_npz(path)
    with data:
        try:
            _check_dtype(path, header)
            arrays = [data[f"a{i:04d}"] for i in range(_count_arrays(data))]
        except _READ_ERRORS as err:
            if _names(err, path):
                raise
            raise _corrupt(path, f"an array cannot be read ({type(err).__name__}: {err})") from err
    _check_arrays(path, header, arrays)
    try:
        scene, state = _decode(header["tree"], arrays)
        _check_static(path, header, scene)
    except _Refused as err:
        raise ValueError(f"{path}: {err}") from None
    except (*_READ_ERRORS, RuntimeError) as err:
        if _names(err, path):
            raise
        raise _corrupt(path, f"its tree cannot be rebuilt ({type(err).__name__}: {err})") from err
    if not isinstance(scene, Scene) or not isinstance(state, State):
        raise _corrupt(path, f"it holds a {type(scene).__name__} and a {type(state).__name__}")
    _check_shapes(path, scene, state)
    return scene, state


def _names(err: BaseException, path) -> bool:
    """Whether `err` is one of this module's errors about `path` (pass it on unchanged)."""
    return isinstance(err, ValueError) and str(err).startswith(str(path))


def _count_arrays(data) -> int:
    return sum(1 for k in data.files if k.startswith("a") and k[1:].isdigit())


def _shape_text(shape) -> str:
    return str(tuple(int(n) for n in shape))


def _check_arrays(path, header, arrays: list[np.ndarray]):
    """Compare every array read with the name, shape and dtype the header records for it."""
    if "arrays" not in header:  # written before the header recorded them; shapes checked later
        return
    records = header["arrays"]
    if not isinstance(records, list) or len(records) != len(arrays):
        n = len(records) if isinstance(records, list) else "?"
        raise _corrupt(path, f"the header lists {n} arrays, the archive holds {len(arrays)}")
    for i, (rec, a) in enumerate(zip(records, arrays, strict=True)):
        try:
            name, shape, dtype = str(rec["name"]), tuple(rec["shape"]), str(rec["dtype"])
        except (KeyError, TypeError) as err:
            raise _corrupt(path, f"the header's record of array a{i:04d} is malformed") from err
        if a.shape != shape:
            raise _corrupt(
                path, f"{name} has shape {_shape_text(a.shape)}, expected {_shape_text(shape)}"
            )
        if str(a.dtype) != dtype:
            raise _corrupt(path, f"{name} has dtype {a.dtype}, expected {dtype}")


def _check_shapes(path, scene: Scene, state):
    """Check the shapes that must fit together, whatever the header says."""
    n = scene.n_grains

    def expect(name, a, shape):
        found = np.shape(a)
        fits = len(found) == len(shape) and all(
            e is None or e == f for e, f in zip(shape, found, strict=True)
        )
        if not fits:
            want = "(" + ", ".join("*" if e is None else str(e) for e in shape)
            want += ",)" if len(shape) == 1 else ")"
            raise _corrupt(path, f"{name} has shape {_shape_text(found)}, expected {want}")

    expect("state.t", state.t, ())
    expect("state.q", state.q, (n, 3))
    expect("state.v", state.v, (n, 3))
    rho = scene.shapes.rho
    expect("scene.shapes.rho", rho, (None, None, 2))
    n_bodies, n_vertices = np.shape(rho)[:2]
    if n_bodies < n:
        raise _corrupt(path, f"scene.shapes has {n_bodies} bodies, fewer than {n} grains")
    for f in dataclasses.fields(scene.shapes):
        a = getattr(scene.shapes, f.name)
        lead = (n_bodies, n_vertices)[: max(1, min(2, np.ndim(a)))]
        expect(f"scene.shapes.{f.name}", a, lead + (None,) * max(0, np.ndim(a) - len(lead)))
    b = n_bodies - n
    motion = {"pose0": (b, 3), "amplitude": (b, 3), "frequency": (b,), "phase": (b, 3)}
    for name, shape in (motion | {"t_start": (), "t_end": (), "ramp": ()}).items():
        if hasattr(scene.motion, name):
            expect(f"scene.motion.{name}", getattr(scene.motion, name), shape)
    for name in ("path", "harmonic_sin", "harmonic_cos"):
        if getattr(scene.motion, name, None) is not None:
            expect(f"scene.motion.{name}", getattr(scene.motion, name), (b, None, 3))
    for f in dataclasses.fields(scene.params):
        a = getattr(scene.params, f.name)
        if isinstance(a, (jax.Array, np.ndarray)):
            expect(f"scene.params.{f.name}", a, ())


def _check_static(path, header, scene: Scene):
    same = (
        header["n_grains"] == scene.n_grains
        and PhysicsConfig(**header["config"]) == scene.config
        and Capacity(**header["capacity"]) == scene.capacity
    )
    if not same:
        raise _corrupt(path, "the header and the stored scene disagree")


# --------------------------------------------------------------------------------------------
# Metric series


def _check_series(series: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    out = {str(k): np.asarray(v) for k, v in series.items()}
    lengths = {k: v.shape for k, v in out.items()}
    if any(v.ndim != 1 for v in out.values()):
        raise ValueError(f"series must be 1-D arrays; got shapes {lengths}")
    if len({v.shape[0] for v in out.values()}) > 1:
        raise ValueError(f"series must all have the same length; got shapes {lengths}")
    for k in out:
        if not k or "," in k or "\n" in k:
            raise ValueError(f"series name {k!r} must be non-empty, without commas or newlines")
    return out


def _json_value(x):
    x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return repr(x)  # 'inf', '-inf', 'nan'; float() reads them back
    return x


def _series_json(series: dict[str, np.ndarray]) -> bytes:
    doc = {
        "format": SERIES_FORMAT,
        "version": VERSION,
        "dtypes": {k: str(v.dtype) for k, v in series.items()},
        "columns": {k: [_json_value(x) for x in v] for k, v in series.items()},
    }
    return json.dumps(doc, indent=1).encode()


def _series_csv(series: dict[str, np.ndarray]) -> bytes:
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(series)
    for row in zip(*series.values(), strict=True):
        writer.writerow(repr(x.item()) for x in row)
    return buf.getvalue().encode()


def save_series(path, series: Mapping[str, np.ndarray], overwrite: bool = False) -> Path:
    """Write metric series (name -> ``(T,)`` array, all the same length) to ``.json`` or
    ``.csv`` (chosen by the suffix), atomically; refuses to replace a file unless `overwrite`.

    JSON keeps each column's dtype; CSV has one header row of names and is read back as
    float64. Values are written with ``repr`` so they read back exactly. **Returns:** the path.
    """
    path = Path(path)
    encoders = {".json": _series_json, ".csv": _series_csv}
    if path.suffix.lower() not in encoders:
        raise ValueError(f"save_series: {path} must end in .json or .csv")
    content = encoders[path.suffix.lower()](_check_series(series))
    return atomic_write(path, lambda f: f.write(content), overwrite)


def load_series(path) -> dict[str, np.ndarray]:
    """Read metric series written by :func:`save_series` (``.json``, ``.csv``) or stored in a
    state file by :func:`save` (``.npz``). **Returns:** name -> ``(T,)`` numpy array."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no series file at {path}")
    suffix = path.suffix.lower()
    if suffix == ".npz":
        header, data = _read_npz(path)
        with data:
            try:
                return {k: data[_SERIES_PREFIX + k] for k in header["series"]}
            except _READ_ERRORS as err:
                what = f"a series cannot be read ({type(err).__name__}: {err})"
                raise _corrupt(path, what) from err
    if suffix == ".json":
        return _read_series_json(path)
    if suffix == ".csv":
        return _read_series_csv(path)
    raise ValueError(f"load_series: {path} must end in .json, .csv or .npz")


def _read_series_json(path: Path) -> dict[str, np.ndarray]:
    try:
        doc = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"{path} is not a jaxballast series file (not JSON)") from err
    if not isinstance(doc, dict) or doc.get("format") != SERIES_FORMAT:
        raise ValueError(f"{path} is not a jaxballast series file")
    if doc.get("version") != VERSION:
        raise ValueError(
            f"{path} has series-file version {doc.get('version')!r}; this jaxballast reads "
            f"version {VERSION}"
        )
    to_float = lambda x: float(x) if isinstance(x, str) else x
    return {
        k: np.asarray([to_float(x) for x in col], dtype=doc["dtypes"][k])
        for k, col in doc["columns"].items()
    }


def _read_series_csv(path: Path) -> dict[str, np.ndarray]:
    rows = list(csv.reader(io.StringIO(path.read_text())))
    if not rows:
        raise ValueError(f"{path} is empty; expected a header row of series names")
    names, body = rows[0], rows[1:]
    try:
        values = np.asarray([[float(x) for x in r] for r in body], dtype=np.float64)
    except ValueError as err:
        raise ValueError(f"{path}: every value below the header must be a number") from err
    values = values.reshape(len(body), len(names))
    return {k: values[:, i] for i, k in enumerate(names)}


# --------------------------------------------------------------------------------------------
# VTK (ParaView)


def save_vtk(path, scene: Scene, state: State, overwrite: bool = False) -> Path:
    """Write the bed at `state` as a VTK unstructured grid (``.vtu``, through meshio) for
    ParaView: every body a polygon cell (grains, then boundaries at the state's time) and
    every acting contact pair a line between the two bodies' centroids (z = 0; m).

    Cell data, one value per cell: ``kind`` (0 grain, 1 boundary, 2 contact line), ``body``
    (the body's index; -1 on a line), ``speed`` (centroid speed, m/s; 0 on a line),
    ``force`` (summed contact force magnitude on the body, or the pair's force on a line,
    N/m). Point data: ``velocity`` ``(3,)`` of each vertex as a point of its rigid body (m/s).

    The file is written beside `path` and renamed into place (whole or not at all); an
    existing file is refused unless `overwrite`. **Returns:** the path written."""
    import meshio

    from .metrics import bodies, contact_force_per_grain, force_chains

    path = Path(path)
    if path.suffix.lower() != ".vtu":
        raise ValueError(f"save_vtk: path must end in .vtu; got {path.name!r}")
    _refuse_existing(path, overwrite)
    q_all, v_all = (np.asarray(a) for a in bodies(scene, state))
    shapes = scene.shapes
    verts = np.asarray(world_vertices(shapes, jnp.asarray(q_all)))
    vmask, n_bodies = np.asarray(shapes.vmask), scene.n_bodies
    per_body = np.asarray(contact_force_per_grain(scene, state))
    chains = force_chains(scene, state, grains_only=False)
    keep = np.asarray(chains.mask, bool)
    start, end = np.asarray(chains.start)[keep], np.asarray(chains.end)[keep]
    points, blocks, offset = [], {}, 0
    point_v = []
    for b in range(n_bodies):
        p = verts[b][vmask[b]]
        rel = p - q_all[b, :2]
        vel = v_all[b, :2] + v_all[b, 2] * np.stack([-rel[:, 1], rel[:, 0]], -1)
        points.append(p)
        point_v.append(vel)
        blocks.setdefault(len(p), []).append((b, np.arange(offset, offset + len(p))))
        offset += len(p)
    line_pts = np.concatenate([start, end]) if len(start) else np.zeros((0, 2))
    points.append(line_pts)
    point_v.append(np.zeros_like(line_pts))
    xyz = np.concatenate(points)
    xyz = np.concatenate([xyz, np.zeros((len(xyz), 1))], 1)
    vel = np.concatenate(point_v)
    vel = np.concatenate([vel, np.zeros((len(vel), 1))], 1)
    speed = np.hypot(v_all[:, 0], v_all[:, 1])
    grain = np.asarray(shapes.inv_mass) > 0
    cells, data = [], {"kind": [], "body": [], "speed": [], "force": []}
    for _, members in sorted(blocks.items()):
        ids = np.array([b for b, _ in members])
        cells.append(("polygon", np.stack([nodes for _, nodes in members])))
        data["kind"].append(np.where(grain[ids], 0, 1).astype(np.int32))
        data["body"].append(ids.astype(np.int32))
        data["speed"].append(speed[ids])
        data["force"].append(per_body[ids])
    n_lines = len(start)
    if n_lines:
        first = offset + np.arange(n_lines)
        cells.append(("line", np.stack([first, first + n_lines], 1)))
        data["kind"].append(np.full(n_lines, 2, np.int32))
        data["body"].append(np.full(n_lines, -1, np.int32))
        data["speed"].append(np.zeros(n_lines))
        data["force"].append(np.asarray(chains.magnitude, float)[keep])
    mesh = meshio.Mesh(xyz, cells, point_data={"velocity": vel}, cell_data=data)
    return atomic_write_path(path, lambda tmp: meshio.write(tmp, mesh, file_format="vtu"),
                             overwrite)  # fmt: skip


# --------------------------------------------------------------------------------------------
# Checkpoints of long runs

_CHECKPOINT = "jaxballast-checkpoint"


def save_tree(path, obj, overwrite: bool = False) -> Path:
    """Write a tree of jaxballast objects (dataclasses and modules of the package, tuples,
    lists, str-keyed dicts, arrays, scalars) to one ``.npz`` file, atomically. Read it back
    with :func:`load_tree`. **Returns:** the path written."""
    arrays: list[np.ndarray] = []
    names: list[str] = []
    tree = _encode(obj, arrays, names, "tree")
    header = {"format": _CHECKPOINT, "version": _package_version(), "tree": tree,
              "names": names}  # fmt: skip
    entries = {f"a{i:04d}": a for i, a in enumerate(arrays)}
    entries[_HEADER] = np.asarray(json.dumps(header))
    return atomic_write(path, lambda f: np.savez(f, **entries), overwrite)


def load_tree(path, cls: type | None = None):
    """Read a file written by :func:`save_tree`; ``ValueError`` naming the file for one
    that is not whole, or (with `cls`) does not hold a `cls`."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no such file")
    try:
        with np.load(path, allow_pickle=False) as data:
            header = json.loads(str(data[_HEADER][()]))
            if header.get("format") != _CHECKPOINT:
                raise ValueError("not a jaxballast checkpoint file")
            arrays = [data[f"a{i:04d}"] for i in range(len(header["names"]))]
            obj = _decode(header["tree"], arrays)
    except _READ_ERRORS as err:
        raise _corrupt(path, f"cannot be read ({err})") from None
    if cls is not None and not isinstance(obj, cls):
        raise _corrupt(path, f"it does not hold a {cls.__name__}")
    return obj


def save_checkpoint(path, checkpoint: Checkpoint, overwrite: bool = False) -> Path:
    """Write a :class:`~jaxballast.Checkpoint` of a :func:`~jaxballast.simulate` run to one
    ``.npz`` file, atomically (the file is whole or the old one is left). **Returns:** the
    path written."""
    if not isinstance(checkpoint, Checkpoint):
        raise TypeError(f"save_checkpoint: expected a Checkpoint; got {type(checkpoint).__name__}")
    return save_tree(path, checkpoint, overwrite)


def load_checkpoint(path) -> Checkpoint:
    """Read a checkpoint written by :func:`save_checkpoint` (or :func:`checkpoint_writer`);
    ``ValueError`` naming the file for one that is not a whole checkpoint."""
    return load_tree(path, Checkpoint)


def checkpoint_writer(path, every: float | None = None, wall: float = 10.0):
    """A callback for :func:`~jaxballast.simulate`'s ``on_chunk``: it writes the checkpoint
    to `path` (replacing the previous one, atomically) once model time has advanced by
    `every` seconds since the last write, and always on Ctrl-C (the last completed chunk).
    With `every` None: after the first chunk, then once `wall` seconds (> 0) of wall-clock
    time have passed since the last write, so that a kill loses at most about that much
    work (a checkpoint after every chunk, about a second of work each, cost a 300-grain
    compaction 4-5 % of its time). When a checkpoint is written does not change what a
    resumed run computes: every checkpoint resumes to the uninterrupted run, bit for bit."""
    if every is not None and not (isinstance(every, (int, float)) and math.isfinite(every)
                                  and every > 0):  # fmt: skip
        raise ValueError(f"checkpoint_writer: every must be a time > 0 (s) or None; got {every!r}")
    if not (isinstance(wall, (int, float)) and math.isfinite(wall) and wall > 0):
        raise ValueError(f"checkpoint_writer: wall must be a time > 0 (s); got {wall!r}")
    last = {"t": -math.inf, "clock": -math.inf}

    def write(ckpt: Checkpoint):
        t, now = float(ckpt.state.t), time.monotonic()
        interrupted = sys.exc_info()[0] is not None  # called from the Ctrl-C handler
        due = now >= last["clock"] + wall if every is None else t >= last["t"] + every
        if interrupted or due:
            save_checkpoint(path, ckpt, overwrite=True)
            last["t"], last["clock"] = t, now

    return write
