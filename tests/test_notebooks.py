"""The notebooks and the README example run (tiny sizes)."""

import re
import runpy
from pathlib import Path

import pytest

import jaxballast as jb

ROOT = Path(__file__).resolve().parents[1]


def test_quickstart_smoke(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("JAXBALLAST_SMOKE", "1")
    monkeypatch.setenv("JAXBALLAST_OUT", str(tmp_path))
    ns = runpy.run_path(str(ROOT / "notebooks" / "quickstart.py"), run_name="__main__")
    assert ns["SMOKE"] and ns["N_GRAINS"] == 4
    assert "continued identically: True" in capsys.readouterr().out
    assert (tmp_path / "grains.png").stat().st_size > 0
    scene, state = jb.load(tmp_path / "state.npz")
    assert scene.n_grains == 4


def _readme_example() -> str:
    text = (ROOT / "README.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, flags=re.S)
    assert blocks, "README.md has no python example"
    return blocks[0]


def test_readme_example_runs(tmp_path, monkeypatch, capsys):
    code = _readme_example()
    assert len(code.strip().splitlines()) <= 20
    for big, tiny in (("n_grains=60", "n_grains=4"), ("t_max=1.5", "t_max=0.05")):
        assert big in code
        code = code.replace(big, tiny)  # the same example, sized for the tests
    monkeypatch.chdir(tmp_path)
    exec(compile(code, "README.md", "exec"), {"__name__": "__main__"})
    out = capsys.readouterr().out
    assert "porosity" in out and "settled" in out
    assert (tmp_path / "runs" / "example" / "grains.png").is_file()
    assert jb.load(tmp_path / "runs" / "example" / "state.npz")[0].n_grains == 4


@pytest.mark.parametrize("command", ["jaxballast fill", 'pip install -e ".[test]"', "pytest"])
def test_readme_starts_with_the_commands(command):
    head = (ROOT / "README.md").read_text().split("## ")[0]
    assert command in head
