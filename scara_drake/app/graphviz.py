"""The closed-loop diagrams as Graphviz ``.dot`` and ``.svg``, made from the code
(``scara-drake diagrams``).

Each file is ``build_closed_loop(controller=..., log=False).diagram.GetGraphvizString()``
(no loggers, no visualizer), with the plant drawn as two nodes, inputs and outputs
(Drake's ``split = I/O`` option), so the feedback loop reads left to right as in the
paper's Fig. 2. Drake numbers the graph's nodes by system ids, which depend on how many
systems the process has built before; :func:`normalize_dot` renumbers them in order of
appearance, so the text depends only on the diagram. ``tests/test_diagrams.py`` checks
that the ``.dot`` files in ``diagrams/`` equal what the code builds now.
"""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

from scara_drake.base.io import atomic_write_text, check_output_dir, check_output_file, ensure_writable_dir
from scara_drake.control import registry
from scara_drake.sim.closed_loop import build_closed_loop

GRAPHVIZ_OPTIONS = {"scara_station/scara_plant/split": "I/O"}
#: the loop, the station's and the reference's parts; the joint stops' primitives stay one box
MAX_DEPTH = 2
_IDS = re.compile(r"(?<=\bdigraph _)\d+|(?<=\bcluster)\d+|(?<=\bclusters)\d+(?=in\b|out\b)"
                  r"|(?<=\bs)\d+(?=in\b|out\b|\b)")


_EDGE = re.compile(r"^s\w+:\w+:e -> s\w+:\w+:w( \[[^\]]*\];)?$")


def normalize_dot(text: str) -> str:
    """Make Drake's Graphviz text depend only on the diagram.

    Two things in it depend on the process: the ids (``digraph _54``, ``cluster54diagram``,
    node ``s3``) are system ids, renumbered here 0, 1, 2... in order of first appearance
    (the nodes come in the order the systems were added); and the edges come in an order
    that varies from run to run (measured: two builds in one process listed them
    differently), so each run of edge lines is sorted. Ends with one newline.
    """
    mapping: dict[str, str] = {}

    def renumber(match):
        return mapping.setdefault(match.group(0), str(len(mapping)))

    lines = _IDS.sub(renumber, text).rstrip("\n").split("\n")
    out, edges = [], []
    for line in lines + [""]:
        if _EDGE.match(line):
            edges.append(line)
            continue
        out.extend(sorted(edges))
        edges = []
        out.append(line)
    return "\n".join(out[:-1]) + "\n"


def closed_loop_dot(controller: str) -> str:
    """The normalized Graphviz text of the closed loop with ``controller``."""
    loop = build_closed_loop(controller=controller, log=False)
    return normalize_dot(loop.diagram.GetGraphvizString(max_depth=MAX_DEPTH, options=GRAPHVIZ_OPTIONS))


def available_diagrams() -> dict:
    """File stem -> controller name: the registry entries that declare a drawing."""
    return {registry.get(n).diagram: n for n in registry.names() if registry.get(n).diagram}


def write_diagrams(out, dot_binary: str | None = "auto", log=print) -> list[Path]:
    """Write ``<stem>.dot`` (and ``<stem>.svg`` with Graphviz ``dot``) into ``out``; returns the paths.

    ``dot_binary="auto"`` looks ``dot`` up on PATH; ``None`` writes only the .dot files.
    """
    dot = shutil.which("dot") if dot_binary == "auto" else dot_binary
    check_output_dir(out)  # every name checked before the first file is written
    for stem in available_diagrams():
        for ext in ("dot",) + (("svg",) if dot is not None else ()):
            check_output_file(Path(out) / f"{stem}.{ext}")
    out = ensure_writable_dir(out)
    if dot is None:
        log("Graphviz 'dot' not found (Debian package graphviz): writing only the .dot files")
    written = []
    for stem, controller in available_diagrams().items():
        text = closed_loop_dot(controller)
        written.append(atomic_write_text(out / f"{stem}.dot", text))
        if dot is not None:
            svg = subprocess.run([dot, "-Tsvg"], input=text, capture_output=True, text=True, check=False)
            if svg.returncode != 0:
                raise RuntimeError(f"{dot} -Tsvg failed on {stem}.dot: {svg.stderr.strip()}")
            written.append(atomic_write_text(out / f"{stem}.svg", svg.stdout))
    return written
