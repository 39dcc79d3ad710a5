"""The checked-in diagrams/ are what the code builds now, so they never go stale.

On a failure here, regenerate with ``scara-drake diagrams`` (needs Debian's graphviz for
the .svg) and commit diagrams/.
"""

import difflib
import html
import re
from pathlib import Path

import pytest

from scara_drake.app import graphviz as diagrams
from scara_drake.app.cli import main
from scara_drake.control import registry
from scara_drake.sim.closed_loop import build_closed_loop

DIAGRAMS_DIR = Path(__file__).resolve().parents[1] / "diagrams"
REGENERATE = "diagrams/ is stale: run `scara-drake diagrams` and commit diagrams/"


DIAGRAMS = diagrams.available_diagrams()


def test_every_diagram_has_its_controller():
    # H-inf, and flatness and computed torque, the paper's comparison (section 7.2), are drawn
    assert set(DIAGRAMS.values()) == {"hinf", "flatness", "computed-torque"}
    assert all(name in registry.names() for name in DIAGRAMS.values())


@pytest.mark.parametrize("stem, controller", DIAGRAMS.items())
def test_checked_in_dot_equals_the_code(stem, controller):
    path = DIAGRAMS_DIR / f"{stem}.dot"
    assert path.is_file(), f"{path} is missing; {REGENERATE}"
    built = diagrams.closed_loop_dot(controller)
    stored = path.read_text()
    if built != stored:
        diff = "".join(list(difflib.unified_diff(stored.splitlines(True), built.splitlines(True),
                                                 f"{stem}.dot (checked in)", f"{stem}.dot (code)"))[:60])
        pytest.fail(f"{REGENERATE}\n{diff}")


def test_no_stray_diagram_files():
    files = {p.name for p in DIAGRAMS_DIR.iterdir() if p.suffix in (".dot", ".svg")}
    expected = {f"{stem}{ext}" for stem in DIAGRAMS for ext in (".dot", ".svg")}
    assert files == expected


def labels_of_dot(text):
    """The text the rendered diagram must show: system names and port names."""
    names = set(re.findall(r"name=([\w-]+)", text))
    ports = set(re.findall(r"<TD PORT=\"\w+\" BORDER=\"1\" >(?:<FONT COLOR=\"grey\">)?([\w-]+)", text))
    return names | ports


@pytest.mark.parametrize("stem", DIAGRAMS)
def test_checked_in_svg_shows_what_the_dot_says(stem):
    """Without requiring graphviz here: every system and port name of the .dot is a text of the .svg."""
    dot = (DIAGRAMS_DIR / f"{stem}.dot").read_text()
    svg = (DIAGRAMS_DIR / f"{stem}.svg").read_text()
    texts = {html.unescape(t) for t in re.findall(r"<text[^>]*>([^<]*)</text>", svg)}
    texts |= {t.split("=", 1)[1] for t in texts if t.startswith("name=")}
    labels = labels_of_dot(dot)
    assert len(labels) > 20  # the plant alone has > 20 ports: the regexes do find them
    missing = sorted(labels - texts)
    assert not missing, f"{stem}.svg lacks {missing}: {REGENERATE}"


def test_normalization_removes_the_process_dependent_ids():
    raw1 = build_closed_loop(controller="hinf", log=False).diagram.GetGraphvizString()
    build_closed_loop(controller="pd", log=False)  # more systems built: later ids shift
    raw2 = build_closed_loop(controller="hinf", log=False).diagram.GetGraphvizString()
    assert raw1 != raw2  # Drake's node ids depend on what the process built before
    assert diagrams.normalize_dot(raw1) == diagrams.normalize_dot(raw2)
    # sorting the edges: the same text whatever order Drake lists them in
    lines, shuffled, block = raw1.splitlines(), [], []
    for line in lines + [""]:  # reverse every run of edge lines (nested diagrams have several)
        if " -> " in line:
            block.append(line)
            continue
        shuffled += block[::-1] + [line]
        block = []
    assert shuffled[:-1] != lines
    assert diagrams.normalize_dot("\n".join(shuffled[:-1])) == diagrams.normalize_dot(raw1)
    text = diagrams.normalize_dot(raw1)
    assert text.startswith("digraph _0 {") and "subgraph cluster0diagram" in text
    # edges still connect the same ports: normalization is a renaming, not a loss
    assert len(re.findall(r"->", text)) == len(re.findall(r"->", raw1)) >= 10


def test_hinf_diagram_is_the_papers_loop():
    """Fig. 2 of the paper: plant -> sensor -> H-inf KF -> controller -> plant (the estimate
    through a Demultiplexer), reference -> controller; the plant and the sensor inside the
    station, reached through its ports. The filter predicts with the torque the station
    applied (its u_applied output, after any actuator limit), not with the controller's
    command."""
    text = diagrams.closed_loop_dot("hinf")
    node = {name: sid for sid, name in re.findall(r"^(s\d+) \[.*?name=([\w-]+)", text, re.S | re.M)}
    node.update({name + ":" + side: f"s{n}{side}" for n, name in
                 re.findall(r"^subgraph cluster(\d+)diagram \{.*?name=([\w-]+)", text, re.S | re.M)
                 for side in ("in", "out")})
    edges = set(re.findall(r"^(s\w+):\w+:e -> (s\w+):\w+:w", text, re.M))
    diagram_ports = {node[f"{name}:{side}"] for name in ("scara_station", "reference", "start_shaping")
                     for side in ("in", "out")}
    plant_in, plant_out = sorted(set(re.findall(r"^(s\d+(?:in|out)) \[", text, re.M)) - diagram_ports)
    sensor, kf, ctrl, command = (node[n] for n in ("sensor", "hinf_kalman_filter", "hinf_controller", "effort_limits"))
    split = node["hinf_kalman_filter_split"]  # the filter's stacked estimate, split in C++
    ref = node["reference:out"]  # the reference is a Diagram (a table or a TrajectorySource, split in C++)
    station_in, station_out = node["scara_station:in"], node["scara_station:out"]
    for src, dst in [(plant_out, sensor), (sensor, station_out), (station_out, kf), (kf, split), (split, ctrl),
                     (ctrl, station_in),
                     (station_in, command), (command, plant_in), (ref, node["start_shaping:in"]),
                     (node["start_shaping:out"], ctrl)]:
        assert (src, dst) in edges, (src, dst)
    assert (ctrl, kf) not in edges


def test_cli_writes_dot_and_svg(tmp_path, capsys):
    if diagrams.shutil.which("dot") is None:
        pytest.skip("Graphviz 'dot' is not installed (Debian package graphviz); .ci/run installs it")
    assert main(["diagrams", "--out", str(tmp_path)]) == 0
    for stem in DIAGRAMS:
        assert (tmp_path / f"{stem}.dot").read_text() == (DIAGRAMS_DIR / f"{stem}.dot").read_text()
        assert (tmp_path / f"{stem}.svg").read_text().lstrip().startswith("<?xml")
    assert "wrote" in capsys.readouterr().out


def test_cli_without_graphviz_writes_only_dot(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(diagrams.shutil, "which", lambda name: None)
    assert main(["diagrams", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "Graphviz 'dot' not found (Debian package graphviz)" in out
    assert sorted(p.suffix for p in tmp_path.iterdir()) == [".dot"] * len(DIAGRAMS)


def test_cli_unwritable_out_is_exit_2(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("")
    assert main(["diagrams", "--out", str(blocker)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("scara-drake diagrams: error: ") and str(blocker) in err and "Traceback" not in err
