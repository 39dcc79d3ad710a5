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

#: the paper's tables: number -> (file, controller, kind, printed unit scale, caption)
PAPER_TABLES = {
    1: ("paper_table01_hinf_rmse_nominal.csv", "hinf", "rmse", 1e-3,
        "H-inf tracking RMSE x 1e-3, disturbance-free"),
    2: ("paper_table02_hinf_rmse_m2_change.csv", "hinf", "rmse_m2", 1e-3,
        "H-inf tracking RMSE x 1e-3, m2 changed"),
    3: ("paper_table03_hinf_kf_rmse.csv", "hinf", "estimation_rmse", 1e-5,
        "H-inf: H-inf KF estimation RMSE x 1e-5"),
    4: ("paper_table04_hinf_convergence_time.csv", "hinf", "convergence_time_s", 1.0, "H-inf convergence time [s]"),
    5: ("paper_table05_hinf_power_distribution.csv", "hinf", "energy_share_percent", 1.0,
        "H-inf distribution of actuator energy [%]"),
    6: ("paper_table06_flat_rmse_nominal.csv", "flatness", "rmse", 1e-3,
        "flatness tracking RMSE x 1e-3, disturbance-free"),
    7: ("paper_table07_flat_rmse_m2_change.csv", "flatness", "rmse_m2", 1e-3,
        "flatness tracking RMSE x 1e-3, m2 changed"),
    8: ("paper_table08_flat_kf_rmse.csv", "flatness", "estimation_rmse", 1e-5,
        "flatness: H-inf KF estimation RMSE x 1e-5"),
    9: ("paper_table09_flat_convergence_time.csv", "flatness", "convergence_time_s", 1.0,
        "flatness convergence time [s]"),
    10: ("paper_table10_flat_power_distribution.csv", "flatness", "energy_share_percent", 1.0,
         "flatness distribution of actuator energy [%]"),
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
