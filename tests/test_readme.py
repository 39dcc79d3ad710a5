"""The README's Python examples run verbatim (issue #12): every ```python block is executed,
in order, in one namespace, from a temporary working directory."""

import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def python_blocks() -> list[str]:
    return re.findall(r"^```python\n(.*?)^```", README.read_text(), re.S | re.M)


def test_the_readme_has_python_examples():
    assert len(python_blocks()) >= 1


def test_every_python_block_runs(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    namespace = {"__name__": "__readme__"}
    for block in python_blocks():
        exec(compile(block, str(README), "exec"), namespace)  # noqa: S102 - the README is ours
    assert (tmp_path / "out" / "s5" / "metrics.json").is_file()
    assert "x1" in capsys.readouterr().out


def test_the_readme_scenario_file_loads():
    from scara_drake.sim.scenario import load_scenario

    (block,) = re.findall(r"^```yaml\n(.*?)^```", README.read_text(), re.S | re.M)
    heavy = load_scenario(data=block, scenario_name="heavy")
    assert heavy.robot.payload_kg == 1.5 and heavy.robot.scale == {"m2": 1.6}


def test_the_readme_figures_exist():
    """Every figure the README shows is in the repository (docs/figures/)."""
    images = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", README.read_text())
    assert len(images) >= 5
    for image in images:
        assert (README.parent / image).is_file(), image
