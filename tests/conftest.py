"""Shared fixtures and markers of the test suite.

Fixtures: ``params`` and ``model`` (the packaged robot's ScaraParameters and ScaraModel, one
per session), ``cli`` (the ``scara-drake`` command run in-process: exit code, stdout,
stderr) and ``cli_process`` (the same in a fresh interpreter, for what needs a real process:
signals, start-up time, workers).

Markers (pyproject.toml): ``slow`` (closed-loop sweeps, minutes), ``browser`` (headless
Chromium), ``dask`` (a local Dask cluster). ``make test`` runs everything; for a quick
pass: ``pytest -m "not slow and not browser and not dask"``.
"""

import os
import subprocess
import sys
from dataclasses import dataclass

os.environ.setdefault("MPLBACKEND", "Agg")
# one BLAS thread: the matrices are tiny, and threads only contend on two cores
for _name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_name, "1")

import pytest  # noqa: E402


@dataclass
class CliResult:
    code: int
    out: str
    err: str

    @property
    def message(self) -> str:
        """The last line of stderr (the one-line error of a refused input)."""
        lines = self.err.strip().splitlines()
        return lines[-1] if lines else ""


@pytest.fixture(scope="session")
def params():
    from scara_drake.robot.parameters import ScaraParameters

    return ScaraParameters.from_urdf()


@pytest.fixture(scope="session")
def model(params):
    from scara_drake.robot.model import ScaraModel

    return ScaraModel(params)


@pytest.fixture
def cli(capsys):
    """Run ``scara-drake ARGS...`` in this process; returns a CliResult (argparse's own exits
    included)."""
    from scara_drake.app.cli import main

    def run(*args) -> CliResult:
        capsys.readouterr()
        try:
            code = main([str(a) for a in args])
        except SystemExit as exit_:
            code = exit_.code if isinstance(exit_.code, int) else (0 if exit_.code is None else 2)
        out, err = capsys.readouterr()
        return CliResult(int(code), out, err)

    return run


@pytest.fixture
def cli_process():
    """Run ``python -m scara_drake ARGS...`` in a fresh interpreter; returns a CliResult."""

    def run(*args, timeout: float = 600, cwd=None, env=None) -> CliResult:
        done = subprocess.run([sys.executable, "-m", "scara_drake", *map(str, args)], capture_output=True,
                              text=True, timeout=timeout, cwd=cwd, env=env)
        return CliResult(done.returncode, done.stdout, done.stderr)

    return run
