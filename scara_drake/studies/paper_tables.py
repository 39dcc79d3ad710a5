"""The paper's printed Tables I-X (Rigatos et al. 2023, section 7), shipped as package data.

They are the paper's published numbers (``scara_drake/data/paper_tables/*.csv``; the first
comment lines give the caption and the units: RMSE tables are printed x 1e-3, KF tables
x 1e-5), so ``scara-drake reproduce`` compares against them from any install.
``SCARA_DRAKE_PAPER_TABLES`` (or ``--paper-tables``) points at another folder of the same
files.
"""

from __future__ import annotations

import csv
import os
from pathlib import Path

from scara_drake.base.errors import ScenarioError

#: the five tables the paper prints for each controller: (file stem, kind, printed unit scale,
#: caption after the controller's label)
_KINDS = (
    ("rmse_nominal", "rmse", 1e-3, " tracking RMSE x 1e-3, disturbance-free"),
    ("rmse_m2_change", "rmse_m2", 1e-3, " tracking RMSE x 1e-3, m2 changed"),
    ("kf_rmse", "estimation_rmse", 1e-5, ": H-inf KF estimation RMSE x 1e-5"),
    ("convergence_time", "convergence_time_s", 1.0, " convergence time [s]"),
    ("power_distribution", "energy_share_percent", 1.0, " distribution of actuator energy [%]"),
)
#: Tables I-V are the H-inf controller's, VI-X the flatness controller's: (file tag, controller, label)
_CONTROLLERS = (("hinf", "hinf", "H-inf"), ("flat", "flatness", "flatness"))
#: the paper's tables: number -> (file, controller, kind, printed unit scale, caption), e.g.
#: 1: ("paper_table01_hinf_rmse_nominal.csv", "hinf", "rmse", 1e-3, "H-inf tracking RMSE x 1e-3, disturbance-free")
PAPER_TABLES = {
    n: (f"paper_table{n:02d}_{tag}_{stem}.csv", controller, kind, scale, label + caption)
    for c, (tag, controller, label) in enumerate(_CONTROLLERS)
    for n, (stem, kind, scale, caption) in enumerate(_KINDS, start=1 + len(_KINDS) * c)
}
ROMAN = {1: "I", 2: "II", 3: "III", 4: "IV", 5: "V", 6: "VI", 7: "VII", 8: "VIII", 9: "IX", 10: "X"}
PACKAGED_DIR = Path(__file__).resolve().parents[1] / "data" / "paper_tables"


def tables_dir(directory=None) -> Path:
    """Where the printed tables are read from: ``directory``, else $SCARA_DRAKE_PAPER_TABLES,
    else the copy shipped with the package."""
    chosen = directory or os.environ.get("SCARA_DRAKE_PAPER_TABLES")
    path = Path(chosen) if chosen else PACKAGED_DIR
    if not path.is_dir():
        raise ScenarioError(f"paper tables folder {path} does not exist")
    if chosen and not any((path / fname).is_file() for fname, *_ in PAPER_TABLES.values()):
        raise ScenarioError(f"paper tables folder {path} holds none of the printed tables "
                            f"({', '.join(sorted(f for f, *_ in PAPER_TABLES.values())[:2])}, ...)")
    return path


def read_paper_table(name: str, directory=None) -> dict | None:
    """{row label: {column: printed value}} of one printed table (None if the file is absent)."""
    path = tables_dir(directory) / name
    if not path.is_file():
        return None
    from scara_drake.base.numbers import parse_number

    try:
        with open(path, newline="", encoding="utf-8-sig") as fh:
            rows = [(n, r) for n, r in enumerate(csv.reader(fh), start=1) if r and not r[0].startswith("#")]
    except (UnicodeDecodeError, csv.Error) as err:
        raise ScenarioError(f"paper table {path}: not a readable UTF-8 CSV file ({err})") from None
    if not rows:
        raise ScenarioError(f"paper table {path} is empty")
    header = rows[0][1]
    table = {}
    for line, r in rows[1:]:
        if len(r) != len(header):
            raise ScenarioError(f"paper table {path}: line {line} has {len(r)} values, the header {len(header)}")
        table[r[0]] = {c: parse_number(v, f"paper table {path}: line {line}, column {c}", error=ScenarioError)
                       for c, v in zip(header[1:], r[1:])}
    return table
