"""The public surface: every exported name is documented, and the core never depends on the
thin edges (``viz``, ``cli``, matplotlib) (the core never imports them)."""

import ast
import importlib
import inspect
import pathlib
import subprocess
import sys

import pytest

import jaxballast as jb

PACKAGE = pathlib.Path(jb.__file__).parent
EDGES = {"viz", "cli"}  # modules allowed to import matplotlib; the core must not import them
SURFACES = ["jaxballast", "jaxballast.scenes", "jaxballast.integrators"]


def own_doc(obj) -> str:
    """The docstring written for ``obj`` itself: not inherited, not a dataclass's generated
    ``Name(field, ...)`` signature."""
    if isinstance(obj, type):
        doc = obj.__dict__.get("__doc__") or ""
        return "" if doc.startswith(f"{obj.__name__}(") else doc.strip()
    return (getattr(obj, "__doc__", None) or "").strip()


def public_names():
    for surface in SURFACES:
        module = importlib.import_module(surface)
        for name in module.__all__:
            yield surface, name


@pytest.mark.parametrize("surface", SURFACES)
def test_all_lists_existing_unique_names(surface):
    module = importlib.import_module(surface)
    names = module.__all__
    assert len(names) == len(set(names)), [n for n in names if names.count(n) > 1]
    missing = [n for n in names if not hasattr(module, n)]
    assert missing == []


@pytest.mark.parametrize("surface, name", list(public_names()))
def test_every_public_name_has_a_docstring(surface, name):
    obj = getattr(importlib.import_module(surface), name)
    doc = own_doc(obj)
    assert len(doc) >= 20, f"{surface}.{name} has no docstring"


def test_own_doc_rejects_generated_and_inherited_docstrings():
    import dataclasses

    @dataclasses.dataclass
    class Bare:
        x: int = 0

    class Child(jb.Settle):
        pass

    assert own_doc(Bare) == "" and own_doc(Child) == ""
    assert own_doc(jb.Settle).startswith("Stop when")


def test_importing_the_core_does_not_import_matplotlib_or_the_edges():
    code = (
        "import sys, jaxballast, jaxballast.scenes, jaxballast.integrators\n"
        "bad = [m for m in sys.modules if m.split('.')[0] == 'matplotlib'\n"
        "       or m in ('jaxballast.viz', 'jaxballast.cli')]\n"
        "print(repr(sorted(bad)))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True
    )
    assert out.stdout.strip() == "[]", out.stdout


def imported_modules(path: pathlib.Path) -> set[str]:
    """Absolute names of every module a file imports, anywhere in it (also inside functions).
    Relative imports are resolved against the file's package."""
    package = ".".join(("jaxballast", *path.relative_to(PACKAGE).parent.parts))
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parent = package.rsplit(".", node.level - 1)[0] if node.level > 1 else package
                base = f"{parent}.{base}" if base else parent
            names.add(base)
            names |= {f"{base}.{alias.name}" for alias in node.names}
    return names


def test_core_modules_never_import_viz_cli_or_matplotlib():
    offenders = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        if path.parent == PACKAGE and (path.stem in EDGES or path.stem == "__main__"):
            continue
        bad = {
            m
            for m in imported_modules(path)
            if m.split(".")[0] == "matplotlib"
            or any(m == f"jaxballast.{e}" or m.startswith(f"jaxballast.{e}.") for e in EDGES)
        }
        if bad:
            offenders[str(path.relative_to(PACKAGE))] = sorted(bad)
    assert offenders == {}


def test_import_scan_sees_relative_imports():
    viz = imported_modules(PACKAGE / "viz.py")
    assert any(m.split(".")[0] == "matplotlib" for m in viz)
    simulate = imported_modules(PACKAGE / "_simulate.py")
    assert "jaxballast._state.Kin" in simulate
    assert inspect.ismodule(importlib.import_module("jaxballast._config"))


# Pipeline order: a module may import only modules listed before it (no import circle, and
# the types in _state sit below everything that uses them).
LAYERS = [
    "_version", "_buffers", "_diffrax_compat", "_compile", "_state", "_config", "_geometry",
    "_grading",
    "_boundaries", "_tools",
    "_scene",
    "_broadphase", "_narrowphase", "_forces", "_contacts", "_dynamics", "_metrics", "metrics",
    "integrators._base", "integrators._explicit", "integrators._park", "integrators",
    "_simulate", "_ensemble", "_tune", "_timestep", "scenes._fill", "scenes._prism",
    "scenes._packing", "scenes._compact", "scenes._loading", "scenes", "_io",
    "scenefile", "viz", "cli",
    "__main__",
]  # fmt: skip


def _own(name: str) -> str | None:
    """The layer a ``jaxballast...`` import name belongs to (None for other packages)."""
    if not name.startswith("jaxballast."):
        return None
    parts = name.split(".")[1:]
    for k in (2, 1):
        if ".".join(parts[:k]) in LAYERS:
            return ".".join(parts[:k])
    return None


def test_modules_import_only_modules_below_them():
    offenders = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(PACKAGE).with_suffix("")
        layer = ".".join(rel.parts)
        if layer == "__init__":
            continue
        layer = layer.removesuffix(".__init__")
        assert layer in LAYERS, f"{layer} is not in LAYERS"
        mine = LAYERS.index(layer)
        bad = sorted(
            {own for m in imported_modules(path) if (own := _own(m)) and own != layer
             and LAYERS.index(own) > mine and not layer.startswith(own + ".")}
        )  # fmt: skip
        if bad:
            offenders[layer] = bad
    assert offenders == {}


def test_no_private_names_are_imported_across_modules():
    """``from .module import _name`` between package modules is not allowed (private names
    stay in their module; private modules themselves, ``from . import _metrics``, are)."""
    offenders = []
    for path in sorted(PACKAGE.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.level and node.module:
                offenders += [f"{path.name}: {a.name}" for a in node.names
                              if a.name.startswith("_") and a.name != "__version__"]  # fmt: skip
    assert offenders == []
