"""Hardening (issue #14): hostile input, failures and data safety.

Every refusal is checked the same way (:func:`refused`): exit code 2, one line on stderr that
names the value and the rule, no traceback, and nothing left behind (no output folder, no
temporary file). Then: interrupts of a parallel sweep, damaged caches, two runs into one folder,
a scheduler address that is not a Dask scheduler, packaging and figures.
"""

import errno
import http.server
import json
import os
import re
import signal
import socket
import stat
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from helpers import scenario_error

from scara_drake import __version__
from scara_drake.base.errors import ModelStructureError, ScaraError, SchedulerError, SweepError, TrajectoryError

ROOT = Path(__file__).resolve().parent.parent
URDF = (ROOT / "scara_drake" / "models" / "scara.urdf").read_text()
GOOD_CSV = "t,q1,q2,q3,q4\n0,0,0,0.1,0\n0.5,0.1,0.1,0.1,0\n1.0,0.2,0.1,0.1,0\n"
ENV = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""), "MPLBACKEND": "Agg"}


def leftovers(folder: Path) -> list[str]:
    """Temporary files and claim files under ``folder`` (what a failed or finished run must not leave)."""
    return sorted(str(p.relative_to(folder)) for p in Path(folder).rglob("*")
                  if p.name.endswith(".tmp") or ".tmp." in p.name or p.suffix == ".claim")


def refused(result, *words, out=None, tmp=None):
    """Exit 2 with one line naming ``words``, no traceback; ``out`` not created; no temp files in ``tmp``."""
    assert result.code == 2, (result.code, result.out[-500:], result.err[-2000:])
    assert "Traceback" not in result.err, result.err
    lines = [line for line in result.err.strip().splitlines() if line.strip()]
    own = [line for line in lines if not line.startswith("usage:") and not line.startswith(" ")]
    assert own == [result.message], lines  # one line (argparse's usage lines aside)
    assert re.match(r"scara-drake( [a-z-]+)?: error: ", result.message), result.message
    for word in words:
        assert word in result.message, (word, result.message)
    if out is not None:
        assert not Path(out).exists(), f"{out} was left behind: {list(Path(out).rglob('*'))}"
    if tmp is not None:
        assert leftovers(tmp) == []
    return result.message


def simulate_refused(cli, tmp_path, args, *words):
    """``scara-drake simulate --out TMP/out --duration 0.2 ARGS`` is :func:`refused` (naming
    ``words``) and leaves no TMP/out behind."""
    out = tmp_path / "out"
    refused(cli("simulate", "--out", out, "--duration", "0.2", *args), *words, out=out)


# ---------------------------------------------------------------------------- numbers
@pytest.mark.parametrize("flag,value,rule", [
    ("--duration", "1e308", "(0, 86400] s"),
    ("--duration", "1e400", "(0, 86400] s"),
    ("--duration", "nan", "(0, 86400] s"),
    ("--duration", "1_0", "is not a number"),
    ("--rho", "1e300", "(0, 100000] (beyond 1e5 the Riccati weight is numerically singular)"),
    ("--r", "1e300", "[1e-06, 1e+06]"),
    ("--r", "1e-300", "[1e-06, 1e+06]"),
    ("--kf-theta", "1e300", "[0, 1e+06]"),
    ("--noise", "1e300", "[0, 1] rad or m"),
    ("--payload", "1e300", "[0, 50] kg"),
    ("--m2-change", "1e300", "(-1, 99] (the real m2 must stay > 0"),
    ("--m2-change", "-1", "(-1, 99]"),
    ("--ts", "1e-300", "[1e-05, 0.1] s"),
    ("--seed", "-1", "must be an integer within [0, 9223372036854775807]"),
    ("--seed", "99999999999999999999999999", "must be an integer within [0, 9223372036854775807]"),
])
def test_huge_or_odd_numbers_in_flags_are_refused_naming_value_and_rule(tmp_path, cli, flag, value, rule):
    out = tmp_path / "out"
    extra = [] if flag == "--duration" else ["--duration", "0.2"]
    message = refused(cli("simulate", "--out", out, f"{flag}={value}", *extra), flag, rule, out=out, tmp=tmp_path)
    assert repr(value) in message  # the value as written, not as Python rounded it


def test_controller_option_overflow_is_refused(tmp_path, cli):
    """--option rho=1e300 ended in an OverflowError traceback inside the controller."""
    simulate_refused(cli, tmp_path, ["--option", "rho=1e300"], "--option rho = '1e300'", "within [-1e+12, 1e+12]")


def test_scenario_file_controller_option_overflow_is_refused(tmp_path, cli):
    scenario = tmp_path / "s.yaml"
    scenario.write_text("controller_options: {rho: 1.0e300}\nduration_s: 0.2\n")
    out = tmp_path / "out"
    refused(cli("simulate", "--out", out, "--scenario", scenario), "controller_options.rho", "+-1e+12", out=out)


@pytest.mark.parametrize("fault,words", [
    ("spike:joint=1:t=0.1:value=1e308", "must be finite, within +-1e+12"),
    ("dropout:t=0..1e308", "times must be <= 1e+12 s"),
])
def test_fault_with_huge_numbers_is_refused(tmp_path, cli, fault, words):
    simulate_refused(cli, tmp_path, ["--fault", fault], words)


@pytest.mark.parametrize("args,words", [
    (["check-model", "--states", "1000000000"], "'1000000000': must be an integer within [1, 100000]"),
    (["check-model", "--seed", "-1"], "'-1': must be an integer within [0, "),
    (["check-model", "--timing-repeats", "1000000000000"], "within [1, 1000000]"),
    (["montecarlo", "--out", "OUT", "--runs", "1000000000"], "'1000000000': must be an integer within [1, 10000]"),
    (["montecarlo", "--out", "OUT", "--runs", "1", "--jobs", "100000"], "within [1, 256]"),
    (["reproduce", "--out", "OUT", "--jobs", "0"], "'0': must be an integer within [1, 256]"),
    (["meshcat", "--omega", "1e308"], "within (0, 1000]"),
    (["meshcat", "--duration", "1e308"], "within (0, 86400] s"),
])
def test_enormous_counts_and_rates_are_refused_at_once(tmp_path, cli, args, words):
    """--runs 1e9 hung in planning, --states 1e9 asked for 30 GiB, --timing-repeats 1e12 never ended."""
    out = tmp_path / "OUT"
    start = time.perf_counter()
    refused(cli(*[str(out) if a == "OUT" else a for a in args]), words, out=out)
    assert time.perf_counter() - start < 5


def test_parse_number_rules():
    from scara_drake.base.errors import ConfigError
    from scara_drake.base.numbers import check_number, parse_number

    assert parse_number(" 2.5 ", "x", 0, 3) == 2.5
    assert parse_number("-0", "x", 0, 3) == 0.0
    assert parse_number("1e3", "n", 0, 5000, integer=True) == 1000
    for text in ("1_000", "0x10", "inf", "-inf", "nan", "", "  ", "1e400", "\u22121"):
        with pytest.raises(ConfigError, match=re.escape(repr(text))):
            parse_number(text, "x", -1e6, 1e6)
    with pytest.raises(ConfigError, match=r"must be a finite number within \(0, 1\] kg"):
        parse_number("0", "m", 0, 1, open_lo=True, unit="kg")
    with pytest.raises(ConfigError, match="must be a finite number"):
        check_number(True, "flag")  # a boolean is not a number
    with pytest.raises(ConfigError, match="within"):
        check_number(1e300, "gain")  # the default range: +-1e12


# ---------------------------------------------------------------------------- CSV
def _csv_run(cli, tmp_path, content, duration="0.2"):
    path = tmp_path / "ref.csv"
    path.write_bytes(content if isinstance(content, bytes) else content.encode())
    out = tmp_path / "out"
    return cli("simulate", "--out", out, "--duration", duration, "--reference", path), out


def test_csv_timestamps_up_to_1e308_are_refused_not_a_segfault(tmp_path, cli_process):
    """Drake's spline crashed the process (free(): invalid pointer) on these times: run in a
    separate process, so a regression cannot take pytest down."""
    path = tmp_path / "ref.csv"
    path.write_text("t,q1,q2,q3,q4\n0,0,0,0.1,0\n1e307,0.1,0.1,0.1,0\n1e308,0.2,0.1,0.1,0\n")
    out = tmp_path / "out"
    proc = cli_process("simulate", "--out", out, "--duration", "0.2", "--reference", path, timeout=120)
    refused(proc, "line 3, column t = '1e307'", "within [0, 86400]", out=out)


@pytest.mark.parametrize("content,words", [
    ("t,q1,q2,q3,q4\n-1e308,0,0,0.1,0\n0.5,0.1,0.1,0.1,0\n1.0,0.2,0.1,0.1,0\n", "line 2, column t = '-1e308'"),
    ("t,q1,q2,q3,q4\n0,0,0,0.1,0\n1e-300,0.1,0.1,0.1,0\n2e-300,0.2,0.1,0.1,0\n", "must be at least 1e-06 s after"),
    ("t,q1,q2,q3,q4\n0,0,0,0.1,0\n0.5,1e308,0.1,0.1,0\n1.0,0.2,0.1,0.1,0\n", "column q1 = '1e308'"),
    ("t,q1,q2,q3,q4\n0,0,0,0.1,0\n0.5," + "1" * 200_000 + ",0.1,0.1,0\n1.0,0.2,0.1,0.1,0\n",
     "line 3 is not readable CSV: field larger than field limit"),
    (b"t,q1,q2,q3,q4\n0,0,0,0.1,0\n0.5,\xff\xfe,0.1,0.1,0\n1.0,0.2,0.1,0.1,0\n",
     "line 3 is not UTF-8 text (byte 0xff)"),
    (b"# caf\xe9\nt,q1,q2,q3,q4\n0,0,0,0.1,0\n", "line 1 is not UTF-8 text"),
    ("", "the header must be t,q1,q2,q3,q4, got 'an empty file'"),
    ("t,q1,q2,q3,q4\n", "at least 3 rows of data are needed, got 0"),
    ("t,q1,q2,q3,q4\n0,0,0,0.1,0\n0.5,\u22120.1,0.1,0.1,0\n1.0,0.2,0.1,0.1,0\n",
     "column q1 = '\u22120.1': is not a number"),
    ("t,q1,q2,q3,q4\n0,0,0,0.1,0\n0.5,0\x00,0.1,0.1,0\n1.0,0.2,0.1,0.1,0\n", "line 3"),
    ("t,q1,q2,q3,q4\n1e5,0,0,0.1,0\n100000.5,0.1,0.1,0.1,0\n100001,0.2,0.1,0.1,0\n", "within [0, 86400]"),
])
def test_malformed_or_huge_csv_is_refused_by_line_and_column(tmp_path, cli, content, words):
    result, out = _csv_run(cli, tmp_path, content)
    refused(result, "ref.csv", words, out=out, tmp=tmp_path)


def test_csv_with_a_byte_order_mark_is_accepted(tmp_path, cli):
    """Spreadsheets write a UTF-8 BOM; it was refused with an invisible character in the message."""
    result, out = _csv_run(cli, tmp_path, "\ufeff" + GOOD_CSV.replace("\n", "\r\n"), duration="0.1")
    assert result.code == 0, result.err
    assert (out / "result.npz").is_file()


def test_csv_spline_starts_at_rest(tmp_path, cli):
    """The spline's velocity at t0 is ~-5.6e-17 (clamped at rest, up to round-off); the loop refused
    to start ('starts moving'). It is rest within REST_TOLERANCE, and the run starts."""
    from scara_drake.robot.reference import load_csv
    from scara_drake.sim.closed_loop import REST_TOLERANCE, build_closed_loop

    path = tmp_path / "ref.csv"
    path.write_text(GOOD_CSV)
    _, qd, _ = load_csv(path).evaluate(np.array([0.0, 1.0]))
    assert np.abs(qd).max() < REST_TOLERANCE
    loop = build_closed_loop(reference=str(path), log=False)
    assert np.all(loop.x0[1::2] == 0.0)


def test_csv_directory_and_negative_zero(tmp_path, cli):
    folder = tmp_path / "dir.csv"
    folder.mkdir()
    simulate_refused(cli, tmp_path, ["--reference", folder], "is a directory")
    from scara_drake.robot.reference import load_csv

    path = tmp_path / "z.csv"
    path.write_text("t,q1,q2,q3,q4\n-0,0,0,0.1,0\n0.5,-0.0,0.1,0.1,0\n1.0,0.2,0.1,0.1,0\n")
    assert load_csv(path).duration == 1.0  # -0 is zero


def test_nan_reference_fails_the_limit_check_not_the_riccati_solver(params):
    """NaN compares False with everything: the check let it through and the Riccati solver took the blame."""
    from scara_drake.robot.reference import Trajectory

    class Broken(Trajectory):
        def evaluate(self, t):
            q = np.full(np.shape(t) + (4,), 0.1)
            q[..., 0] = np.nan
            return q, q * 0, q * 0

    with pytest.raises(TrajectoryError, match="joint 1 is not finite at t = 0.000 s"):
        Broken("broken", duration=1.0).check_limits(params)


# ---------------------------------------------------------------------------- URDF
def _urdf(tmp_path, old, new):
    assert old in URDF
    path = tmp_path / "r.urdf"
    path.write_text(URDF.replace(old, new, 1))
    return path


LIMITS = 'lower="-1.8325957145940461" upper="1.8325957145940461"'


def test_urdf_lower_above_upper_is_exit_2_and_catchable_from_the_api(tmp_path, cli):
    """Drake's assertion exited 1 from the CLI and raised SystemExit from ScaraParameters.from_urdf."""
    from scara_drake.robot.parameters import ScaraParameters

    path = _urdf(tmp_path, LIMITS, 'lower="1.8325957145940461" upper="-1.8325957145940461"')
    simulate_refused(cli, tmp_path, ["--urdf", path], "joint 'shoulder'", "the lower limit must be below the upper one")
    with pytest.raises(ModelStructureError, match="lower limit must be below"):
        ScaraParameters.from_urdf(path)
    proc = cli("check-model", "--states", "2", "--timing-repeats", "2", "--urdf", path)
    refused(proc, "the lower limit must be below the upper one")


@pytest.mark.parametrize("old,new,words", [
    ('<mass value="8.0"', '<mass value="1e30"', "<mass value> of link 'arm1' = '1e30': must be a finite number "
                                                "within (0, 1000] kg"),
    ('<mass value="8.0"', '<mass value="nan"', "<mass value> of link 'arm1' = 'nan'"),
    ('<mass value="8.0"', '<mass value="heavy"', "'heavy': is not a number"),
    ('damping="1.0"', 'damping="1e308"', "<dynamics damping> of joint 'shoulder' = '1e308'"),
    ('izz="0.07041666666666667"', 'izz="1e300"', "<inertia izz> of link 'arm1'"),
    ('<origin xyz="0.325 0 0"', '<origin xyz="1e200 0 0"', "<origin xyz> of joint 'elbow' = '1e200'"),
])
def test_urdf_numbers_are_checked_by_element_and_attribute(tmp_path, cli, old, new, words):
    """A mass of 1e30 was reported as 'I[1] = 0.0' (the inertia lost to the shift)."""
    path = _urdf(tmp_path, old, new)
    simulate_refused(cli, tmp_path, ["--urdf", path], words)


def test_urdf_file_problems(tmp_path, cli):
    from scara_drake.robot.parameters import ScaraParameters

    folder = tmp_path / "d.urdf"
    folder.mkdir()
    simulate_refused(cli, tmp_path, ["--urdf", folder], "is a directory")
    bad = tmp_path / "bad.urdf"
    bad.write_bytes(URDF.encode().replace(b"<robot", b"<!-- \xff --><robot", 1))
    simulate_refused(cli, tmp_path, ["--urdf", bad], "is not UTF-8 text")
    empty = tmp_path / "empty.urdf"
    empty.write_text("")
    simulate_refused(cli, tmp_path, ["--urdf", empty], "not well-formed XML")
    bom = tmp_path / "bom.urdf"
    bom.write_text("\ufeff" + URDF)
    assert ScaraParameters.from_urdf(bom).m == ScaraParameters.from_urdf().m  # a BOM is not an error


# ---------------------------------------------------------------------------- errors that escaped
def test_montecarlo_of_an_impossible_scenario_fails_once_before_the_workers(tmp_path, cli):
    """All runs failed in the workers, then a RuntimeError traceback."""
    out = tmp_path / "out"
    start = time.perf_counter()
    refused(cli("montecarlo", "--out", out, "--runs", "4", "--jobs", "2", "--duration", "0.2",
                "--reference", "setpoint99"), "unknown reference 'setpoint99'", out=out)
    assert time.perf_counter() - start < 10  # no worker was spawned


def test_reproduce_of_an_impossible_scenario_fails_before_the_runs(tmp_path, cli):
    scenario = tmp_path / "s.yaml"
    scenario.write_text("controller_options: {rho: 3.0}\n")  # every run of pd would refuse it
    out = tmp_path / "out"
    start = time.perf_counter()
    refused(cli("reproduce", "--out", out, "--quick", "--no-figures", "--variants", "pd", "--scenario", scenario),
            "controller 'pd': unknown option(s) rho", out=out)
    assert time.perf_counter() - start < 10
    refused(cli("reproduce", "--out", out, "--quick", "--variants", ""), "--variants ''", out=out)
    refused(cli("reproduce", "--out", out, "--quick", "--variants", "pd,"), "none empty", out=out)


def test_failed_runs_raise_a_sweep_error_or_a_runtime_error(monkeypatch):
    from scara_drake.sim.scenario import Scenario
    from scara_drake.studies import executor
    from scara_drake.studies.experiments import Run

    specs = [Run.of(Scenario(reference="setpoint99", duration_s=0.1 + i / 10), label=f"bad {i}") for i in range(2)]
    with pytest.raises(SweepError, match=r"2 of 2 run\(s\) failed: bad 0: unknown reference 'setpoint99'"):
        executor.run_all(specs)

    def bug(run):
        raise ZeroDivisionError("a bug")

    monkeypatch.setattr(executor, "run_one", bug)
    with pytest.raises(RuntimeError, match="a bug") as info:
        executor.run_all(specs[:1])
    assert not isinstance(info.value, ScaraError) and isinstance(info.value.__cause__, ZeroDivisionError)


# ---------------------------------------------------------------------------- OS errors and output paths
def test_output_name_that_is_a_directory_is_refused_before_the_run(tmp_path, cli):
    out = tmp_path / "out"
    (out / "metrics.json").mkdir(parents=True)
    start = time.perf_counter()
    refused(cli("simulate", "--out", out, "--duration", "5"), "metrics.json is a directory", tmp=tmp_path)
    assert time.perf_counter() - start < 5 and sorted(p.name for p in out.iterdir()) == ["metrics.json"]


def test_bench_json_and_reproduce_doc_that_are_directories_are_refused_first(tmp_path, cli):
    (tmp_path / "j").mkdir()
    start = time.perf_counter()
    refused(cli("bench", "--quick", "--json", tmp_path / "j"), "is a directory")
    refused(cli("reproduce", "--out", tmp_path / "r", "--quick", "--variants", "pd", "--doc", tmp_path / "j"),
            "is a directory", out=tmp_path / "r")
    out = tmp_path / "m"
    (out / "montecarlo.json").mkdir(parents=True)
    refused(cli("montecarlo", "--out", out, "--runs", "1", "--duration", "0.2"), "montecarlo.json is a directory")
    assert time.perf_counter() - start < 10  # refused before any measurement or run


def test_a_fifo_or_device_node_is_never_replaced(tmp_path, cli):
    """As root, --json /dev/null replaced the device node with a regular file."""
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    refused(cli("bench", "--quick", "--json", fifo), "is not a regular file", "refusing to replace it")
    assert stat.S_ISFIFO(os.stat(fifo).st_mode)
    out = tmp_path / "out"
    out.mkdir()
    os.mkfifo(out / "metrics.json")
    refused(cli("simulate", "--out", out, "--duration", "0.2"), "not a regular file")
    if os.geteuid() == 0:  # a real character device (a null device of our own)
        node = tmp_path / "devnull"
        os.mknod(node, 0o666 | stat.S_IFCHR, os.makedev(1, 3))
        refused(cli("reproduce", "--out", tmp_path / "r", "--quick", "--variants", "pd", "--doc", node),
                "not a regular file", out=tmp_path / "r")
        (out / "metrics.json").unlink()
        (out / "result.npz").symlink_to(node)
        refused(cli("simulate", "--out", out, "--duration", "0.2"), "which is not a regular file")
        assert stat.S_ISCHR(os.stat(node).st_mode)


def test_a_link_to_a_regular_file_is_written_through(tmp_path):
    from scara_drake.base.io import atomic_write_text

    target = tmp_path / "real.json"
    target.write_text("old")
    link = tmp_path / "link.json"
    link.symlink_to(target)
    atomic_write_text(link, "new")
    assert link.is_symlink() and target.read_text() == "new" and leftovers(tmp_path) == []


def test_an_interrupt_as_the_temporary_file_appears_leaves_nothing(tmp_path, monkeypatch):
    """Ctrl-C between the temporary file's creation and the return of its name (inside
    tempfile.mkstemp) left a .tmp in a sweep's cache (seen once in CI: the interrupt test
    below)."""
    from scara_drake.base.io import atomic_write_text

    real_open, fds = os.open, []

    def open_then_interrupt(*args, **kwargs):
        fds.append(real_open(*args, **kwargs))  # the file exists; its descriptor is never returned
        raise KeyboardInterrupt

    monkeypatch.setattr(os, "open", open_then_interrupt)
    with pytest.raises(KeyboardInterrupt):
        atomic_write_text(tmp_path / "metrics.json", "{}")
    monkeypatch.undo()
    for fd in fds:
        os.close(fd)
    assert len(fds) == 1 and list(tmp_path.iterdir()) == []


def test_disk_full_is_one_line_naming_the_file_and_leaves_nothing(tmp_path, cli, monkeypatch):
    import scara_drake.base.io as sio

    def full(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(sio.os, "fsync", full)
    out = tmp_path / "out"
    refused(cli("simulate", "--out", out, "--duration", "0.1"), "result.npz: No space left on device",
            out=out, tmp=tmp_path)


def test_disk_full_on_a_real_small_filesystem(tmp_path, cli):
    if os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root")
    mount = tmp_path / "small"
    mount.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=16k", "tmpfs", str(mount)], capture_output=True).returncode:
        pytest.skip("cannot mount a tmpfs here")
    try:
        out = mount / "out"
        refused(cli("simulate", "--out", out, "--duration", "0.3"), "No space left on device", out=out, tmp=mount)
        assert list(mount.iterdir()) == []
    finally:
        subprocess.run(["umount", str(mount)], check=False)


@pytest.mark.parametrize("command", [["simulate", "--duration", "0.1"], ["diagrams"]])
def test_empty_output_name_is_refused(tmp_path, cli, monkeypatch, command):
    """--out '' wrote into the current folder."""
    monkeypatch.chdir(tmp_path)
    refused(cli(*command[:1], "--out", "", *command[1:]), "give a name")
    assert list(tmp_path.iterdir()) == []


def test_output_under_a_file_and_unicode_names(tmp_path, cli):
    (tmp_path / "afile").write_text("x")
    refused(cli("simulate", "--out", tmp_path / "afile" / "sub", "--duration", "0.1"), "afile is not a directory")
    out = tmp_path / "ñ ✓ out"
    assert cli("simulate", "--out", out, "--duration", "0.1").code == 0 and (out / "metrics.json").is_file()


def test_closed_stdout_ends_quietly(tmp_path):
    """| head closed the pipe: '[Errno 32] Broken pipe', exit 2, and an ignored-exception message."""
    proc = subprocess.Popen([sys.executable, "-m", "scara_drake", "scenarios"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, env=ENV, cwd=tmp_path)
    proc.stdout.close()  # before it writes: its first write meets a closed pipe
    err = proc.stderr.read().decode()
    assert proc.wait(60) == 141 and err == "", err


def test_every_rejected_run_leaves_no_folder(tmp_path, cli):
    out = tmp_path / "a" / "b" / "out"
    refused(cli("simulate", "--out", out, "--duration", "0.2", "--reference", "setpoint99"), "setpoint99")
    assert list(tmp_path.iterdir()) == []  # the parents it created are gone too


def test_meshcat_empty_host_is_refused(cli):
    """--host '' bound every interface and printed localhost."""
    refused(cli("meshcat", "--host", "", "--duration", "0.1"), "Meshcat host ''", "0.0.0.0 for every interface")


# ---------------------------------------------------------------------------- interrupts
def _start_montecarlo(out, runs=16):
    # SIGINT back to its default in the child: a test run started in the background by a
    # non-interactive shell inherits it ignored, and Python then installs no Ctrl-C handler
    return subprocess.Popen([sys.executable, "-m", "scara_drake", "montecarlo", "--runs", str(runs), "--jobs", "2",
                             "--duration", "0.3", "--out", str(out)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=ENV, start_new_session=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_interrupting_a_parallel_sweep(tmp_path, signum):
    """Ctrl-C waited minutes for the queued runs and then discarded them; SIGTERM orphaned the workers."""
    psutil = pytest.importorskip("psutil")
    out = tmp_path / "mc"
    proc = _start_montecarlo(out)
    try:
        for line in proc.stdout:
            if line.startswith("[1/"):
                break  # one run is finished (and cached)
        workers = psutil.Process(proc.pid).children(recursive=True)
        assert len(workers) >= 2
        sent = time.monotonic()
        proc.send_signal(signum)
        _, err = proc.communicate(timeout=30)
        elapsed = time.monotonic() - sent
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 130, err
    assert elapsed < 3.0, elapsed
    assert err.strip().splitlines()[-1] == "scara-drake montecarlo: interrupted"
    time.sleep(0.3)
    alive = [w.pid for w in workers if w.is_running() and w.status() != psutil.STATUS_ZOMBIE]
    assert alive == []
    cached = list((out / "cache").glob("*.json"))
    assert len(cached) >= 1 and leftovers(out) == []
    from scara_drake.studies.cache import ResultCache

    assert all(ResultCache(out / "cache").get(p.stem) is not None for p in cached)


# ---------------------------------------------------------------------------- the cache
def _one_cached_run(tmp_path):
    from scara_drake.sim.scenario import Scenario
    from scara_drake.studies.cache import ResultCache
    from scara_drake.studies.executor import run_all
    from scara_drake.studies.experiments import Run

    cache = ResultCache(tmp_path / "cache")
    spec = Run.of(Scenario(reference="setpoint2", duration_s=0.05), decimate=1)
    first = run_all([spec], cache=cache)[0]
    return cache, spec, spec.key(), first


def _flip(data: bytes) -> bytes:
    b = bytearray(data)
    b[len(b) // 2] ^= 0xFF
    return bytes(b)


@pytest.mark.parametrize("damage", ["truncated npz", "zero-byte npz", "bit-flipped npz", "json {}", "json []",
                                    "json not JSON", "json not UTF-8", "npz missing arrays", "npz wrong shape"])
def test_a_damaged_cache_entry_is_recomputed(tmp_path, damage):
    """Each of these crashed every rerun until deleted by hand (or crashed later, in the plots)."""
    from scara_drake.studies.executor import run_all

    cache, spec, key, first = _one_cached_run(tmp_path)
    npz, meta = cache.directory / f"{key}.npz", cache.directory / f"{key}.json"
    kind, what = damage.split(" ", 1)
    if damage == "truncated npz":
        npz.write_bytes(npz.read_bytes()[:100])
    elif damage == "zero-byte npz":
        npz.write_bytes(b"")
    elif damage == "bit-flipped npz":
        npz.write_bytes(_flip(npz.read_bytes()))
    elif damage == "json not UTF-8":
        meta.write_bytes(b"\xff\xfe{")
    elif kind == "json":
        meta.write_text({"{}": "{}", "[]": "[]", "not JSON": "{spec"}[what])
    elif damage == "npz missing arrays":
        np.savez(npz, t=np.zeros(3))
    else:
        series = dict(np.load(npz))
        series["x"] = series["x"][:, :3]
        np.savez(npz, **series)
    assert cache.get(key) is None  # a miss, not a crash
    lines = []
    again = run_all([spec], cache=cache, progress=lines.append)[0]
    assert lines[0] == "0/1 runs already in the cache, 1 to run"
    assert again["metrics"]["rmse"] == first["metrics"]["rmse"]
    assert cache.get(key) is not None and leftovers(tmp_path) == []


def test_damaged_cache_through_the_cli(tmp_path, cli):
    out = tmp_path / "mc"
    args = ("montecarlo", "--out", out, "--runs", "1", "--duration", "0.1")
    assert cli(*args).code == 0
    for meta in (out / "cache").glob("*.json"):
        meta.write_text("{}")
    again = cli(*args)
    assert again.code == 0, again.err
    assert "0/1 runs already in the cache, 1 to run" in again.out


def test_claims(tmp_path):
    from scara_drake.studies.cache import ResultCache

    cache = ResultCache(tmp_path)
    assert cache.claim("k1") and cache.claim_is_live("k1")
    other = ResultCache(tmp_path)
    (tmp_path / "k2.claim").write_text(f"{socket.gethostname()} {os.getppid()}\n")  # a live process
    assert not other.claim("k2")
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    (tmp_path / "k3.claim").write_text(f"{socket.gethostname()} {dead.stdout.strip()}\n")
    assert other.claim("k3")  # stale: taken over
    cache.release_all()
    other.release_all()
    assert sorted(p.name for p in tmp_path.glob("*.claim")) == ["k2.claim"]
    assert cache.keys() == []


def test_two_sweeps_into_one_folder_share_the_work(tmp_path):
    """They failed on plots.py's fixed temporary name, and computed every run twice."""
    out = tmp_path / "mc"
    args = [sys.executable, "-m", "scara_drake", "montecarlo", "--runs", "6", "--jobs", "1", "--duration", "0.2",
            "--out", str(out)]
    procs = [subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV)
             for _ in range(2)]
    outputs = [p.communicate(timeout=600) for p in procs]
    for p, (_, e) in zip(procs, outputs):
        assert p.returncode == 0, e[-2000:]
    run_lines = [line for o, _ in outputs for line in o.splitlines() if re.match(r"\[\d+/6\]", line)]
    computed = [line for line in run_lines if "computed by another process" not in line]
    assert len(computed) == 6, run_lines  # every run computed once, by one of the two
    for o, _ in outputs:
        assert "scara-drake montecarlo: 6 runs" in o
    assert len(list((out / "cache").glob("*.json"))) == 6 and leftovers(out) == []


def test_two_simulations_into_one_folder(tmp_path):
    """plots.py wrote every figure through one fixed temporary name: the second run's rename failed."""
    out = tmp_path / "out"
    args = [sys.executable, "-m", "scara_drake", "simulate", "--duration", "0.3", "--out", str(out)]
    procs = [subprocess.Popen(args + ["--seed", str(i)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                              env=ENV) for i in range(2)]
    for p in procs:
        _, err = p.communicate(timeout=300)
        assert p.returncode == 0, err[-2000:]
    assert len(list(out.glob("*.png"))) == 5 and leftovers(out) == []


def test_concurrent_writers_of_one_file_never_share_a_temporary_name(tmp_path):
    from scara_drake.base.io import atomic_write_bytes

    errors = []

    def write(tag):
        try:
            for _ in range(100):
                atomic_write_bytes(tmp_path / "figure.png", tag * 1000)
        except Exception as err:  # noqa: BLE001
            errors.append(err)

    threads = [threading.Thread(target=write, args=(tag,)) for tag in (b"a", b"b")]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    assert errors == [] and leftovers(tmp_path) == []
    assert (tmp_path / "figure.png").read_bytes() in (b"a" * 1000, b"b" * 1000)


# ---------------------------------------------------------------------------- hostile schedulers
class _Quiet(http.server.BaseHTTPRequestHandler):
    def do_GET(self):  # noqa: N802
        self.send_response(200)
        self.end_headers()
        self.wfile.write(b"hello")

    def log_message(self, *args):
        pass


@pytest.fixture
def http_server():
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _Quiet)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    yield f"tcp://127.0.0.1:{server.server_address[1]}"
    server.shutdown()
    server.server_close()


def test_an_http_server_is_not_a_dask_scheduler(tmp_path, cli, http_server):
    """Dask waited more than 90 s on it (or allocated 3 EiB reading its answer)."""
    out = tmp_path / "out"
    start = time.perf_counter()
    refused(cli("montecarlo", "--out", out, "--runs", "1", "--duration", "0.2", "--scheduler", http_server),
            "sent nothing in 5 s: it is not a Dask scheduler", out=out)
    assert time.perf_counter() - start < 15


def test_a_server_that_talks_first_but_is_not_dask(tmp_path):
    from scara_drake.studies.executor import check_scheduler

    listener = socket.socket()
    listener.bind(("127.0.0.1", 0))
    listener.listen(1)

    def banner():
        conn, _ = listener.accept()
        conn.sendall(b"HTTP/1.0 400 Bad request\r\n\r\n")  # 'HTTP/1.0' read as a frame count is 3 EiB
        conn.close()

    threading.Thread(target=banner, daemon=True).start()
    with pytest.raises(SchedulerError, match="answered 'HTTP/1.0 400 Bad request"):
        check_scheduler(f"tcp://127.0.0.1:{listener.getsockname()[1]}", timeout=3)
    listener.close()


@pytest.mark.parametrize("address,words", [
    ("::::", "an IPv6 address is written tcp://[ADDRESS]:PORT"),
    ("tcp://host", "write tcp://HOST:PORT"),
    ("tcp://127.0.0.1:99999", "a port in 1..65535"),
    ("gopher://x:1", "unknown protocol 'gopher'"),
])
def test_malformed_scheduler_addresses(tmp_path, cli, address, words):
    out = tmp_path / "out"
    refused(cli("montecarlo", "--out", out, "--runs", "1", "--duration", "0.2", "--scheduler", address), words,
            out=out)


def test_unreachable_scheduler_is_named(tmp_path, cli):
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    sock.close()  # nothing listens there now
    out = tmp_path / "out"
    refused(cli("montecarlo", "--out", out, "--runs", "1", "--duration", "0.2", "--scheduler",
                f"tcp://127.0.0.1:{port}"), "cannot reach the Dask scheduler", out=out)


def test_readme_says_the_scheduler_must_be_trusted():
    text = (ROOT / "README.md").read_text()
    assert re.search(r"--scheduler.{0,300}trusted.{0,300}unpickles", text, re.S)


# ---------------------------------------------------------------------------- minor
def test_montecarlo_robots_are_perturbed_and_reported(tmp_path, cli):
    """The per-run lines once said 'm2 +0%' for perturbed robots."""
    out = tmp_path / "mc"
    result = cli("montecarlo", "--out", out, "--runs", "2", "--duration", "0.1")
    assert result.code == 0, result.err
    assert "m2 +0%" not in result.out and "[2/2] hinf/setpoint3/robot 1" in result.out and "ETA" in result.out
    rows = json.loads((out / "montecarlo.json").read_text())["all"]
    from scara_drake.studies.montecarlo import draw_robot

    for i, row in enumerate(rows):
        assert row["robot"]["m2"] == pytest.approx(draw_robot(0, i)["m2"]) and row["robot"]["m2"] != 1.0


def test_scenario_file_with_a_bom_and_one_that_is_not_utf8(tmp_path, cli):
    good = tmp_path / "good.yaml"
    good.write_text("\ufeffduration_s: 0.1\n")
    assert cli("simulate", "--out", tmp_path / "o", "--scenario", good).code == 0
    bad = tmp_path / "bad.yaml"
    bad.write_bytes(b"a: {description: \xff}\n")
    refused(cli("scenarios", bad), "is not UTF-8 text")


# ---------------------------------------------------------------------------- progress
def test_progress_lines_have_an_eta_and_no_bar_off_a_terminal(capsys):
    from scara_drake.base.progress import Progress

    lines = []
    with Progress(4, lines=lines.append) as meter:
        assert meter._bar is None  # pytest's stderr is not a terminal
        for _ in range(4):
            meter.advance(1)
            meter.line(f"[{meter.done}/4] {meter.status()}")
    assert lines[-1].startswith("[4/4] elapsed 0:00, ETA 0:00") and "ETA" in lines[0]
    assert capsys.readouterr().err == ""
    with Progress(2, lines=None, bar=True) as meter:  # a forced bar goes to stderr through tqdm
        meter.advance(2)
    assert "/2" in capsys.readouterr().err


# ---------------------------------------------------------------------------- figures
def test_figures_have_units_and_words(tmp_path):
    import matplotlib.pyplot as plt

    from scara_drake.sim import plots
    from scara_drake.studies.experiments import series_to_result

    t = np.linspace(0, 1, 20)
    data = {"series": {"t": t, "x": np.zeros((20, 8)), "x_hat": np.zeros((20, 8)), "x_ref": np.zeros((20, 8)),
                       "u": np.zeros((20, 4)), "V": np.zeros(20)},
            "spec": {"controller": "hinf", "reference": "setpoint3"}}
    seen = []
    real_save = plots._save

    def spy(fig, path):
        for ax in fig.axes:
            seen.append((path.name, ax.get_title(), ax.get_xlabel(), ax.get_ylabel()))
        return real_save(fig, path)

    plots._save = spy
    try:
        paths = plots.plot_result(series_to_result(data), tmp_path, figure_format="svg")
    finally:
        plots._save = real_save
    assert [p.suffix for p in paths] == [".svg"] * 5 and all(p.is_file() for p in paths)
    for name, title, xlabel, ylabel in seen:
        assert re.search(r"\[.+\]|dimensionless", ylabel), (name, ylabel)  # a unit on every y axis
        if xlabel:
            assert xlabel == "time t [s]"
        assert "x1" not in title and "setpoint3" not in title and "hinf" not in title, title
    assert any("nonlinear H-infinity controller, setpoint test 3" in s[1] for s in seen)
    assert any(s[0] == "errors.svg" and s[3] == r"quill $|e_5|$ [m]" for s in seen)
    plots.plot_result(series_to_result(data), tmp_path, figure_format="pdf")
    assert (tmp_path / "errors.pdf").read_bytes().startswith(b"%PDF")
    with pytest.raises(ScaraError, match="figure format 'gif'"):
        plots.plot_result(series_to_result(data), tmp_path, figure_format="gif")
    plt.close("all")


def test_simulate_figure_format_flag(tmp_path, cli):
    out = tmp_path / "out"
    assert cli("simulate", "--out", out, "--duration", "0.1", "--figure-format", "pdf").code == 0
    assert sorted(p.suffix for p in out.iterdir()) == [".json", ".npz"] + [".pdf"] * 5 + [".yaml"]
    refused(cli("simulate", "--out", tmp_path / "x", "--figure-format", "gif"), "invalid choice: 'gif'")


# ---------------------------------------------------------------------------- packaging
def test_version_and_module_entry_point(cli, cli_process):
    assert cli("--version").out.strip() == f"scara-drake {__version__}"
    proc = cli_process("--version", timeout=60)
    assert proc.code == 0 and proc.out.strip() == f"scara-drake {__version__}"


def test_packaging_metadata():
    import tomllib

    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert meta["build-system"]["requires"] == ["setuptools>=77"]
    project = meta["project"]
    assert project["license"] == "BSD-3-Clause" and project["license-files"] == ["LICENSE"]
    deps = project["dependencies"]
    assert "drake>=1.51.1,<2" in deps and any(d.startswith("tqdm") for d in deps)
    assert (ROOT / "LICENSE").read_text().startswith("BSD 3-Clause License")


# ---------------------------------------------------------------------------- more of our own
def test_scenario_initial_q_and_string_numbers(tmp_path, cli):
    """initial_q: [1e300, ...] ran (and overflowed in the metrics); rho: 1.0e300 is a *string* to
    YAML 1.1 and reached the controller as one (TypeError)."""
    out = tmp_path / "out"
    for text, words in (("initial_q: [1.0e+300, 0, 0, 0]\nduration_s: 0.2\n", "initial_q"),
                        ("controller_options: {rho: 1.0e300}\nduration_s: 0.2\n",
                         "controller_options.rho = '1.0e300'")):
        scenario = tmp_path / "s.yaml"
        scenario.write_text(text)
        refused(cli("simulate", "--out", out, "--scenario", scenario), words, out=out)
    from scara_drake.control import registry

    assert registry.number_text("1.0e3") == 1000.0 and registry.number_text("paper") is None


def test_paper_tables_folder_problems(tmp_path, cli):
    out = tmp_path / "out"
    empty = tmp_path / "empty"
    empty.mkdir()
    refused(cli("reproduce", "--out", out, "--quick", "--variants", "hinf", "--paper-tables", empty),
            "holds none of the printed tables", out=out)
    from scara_drake.base.errors import ScenarioError
    from scara_drake.studies.paper_tables import PACKAGED_DIR, read_paper_table

    bad = tmp_path / "bad"
    bad.mkdir()
    name = sorted(p.name for p in PACKAGED_DIR.glob("*.csv"))[0]
    (bad / name).write_text("test,x1\n1,1e308\n")
    with pytest.raises(ScenarioError, match="line 2, column x1 = '1e308'"):
        read_paper_table(name, bad)
    (bad / name).write_bytes(b"test,x1\n1,\xff\n")
    with pytest.raises(ScenarioError, match="not a readable UTF-8 CSV"):
        read_paper_table(name, bad)


def test_the_package_exports_the_simulate_function_whatever_was_imported_first():
    import scara_drake
    import scara_drake.sim.simulate  # noqa: F401 - the submodule import that used to shadow the function
    from scara_drake import simulate

    assert callable(simulate) and simulate.__name__ == "simulate" and scara_drake.simulate is simulate


def test_scenario_directory_and_missing_files(tmp_path, cli):
    folder = tmp_path / "d.yaml"
    folder.mkdir()
    out = tmp_path / "out"
    refused(cli("simulate", "--out", out, "--scenario", folder), "d.yaml", out=out)
    refused(cli("scenarios", tmp_path / "missing.yaml"), "scenario file not found")


def test_run_all_rejects_bad_jobs_and_dedupes():
    from scara_drake.base.errors import ConfigError
    from scara_drake.sim.scenario import Scenario
    from scara_drake.studies.executor import run_all
    from scara_drake.studies.experiments import Run

    for jobs in (0, -1, True, 1.5):
        with pytest.raises(ConfigError, match="jobs"):
            run_all([], jobs=jobs)
    spec = Run.of(Scenario(reference="setpoint2", duration_s=0.05))
    lines = []
    a, b = run_all([spec, spec], progress=lines.append)
    assert a is b and lines[0] == "0/1 runs already in the cache, 1 to run"  # one run, not two


def test_symlinked_output_folder_and_loop(tmp_path, cli):
    real = tmp_path / "real"
    real.mkdir()
    (tmp_path / "link").symlink_to(real)
    assert cli("simulate", "--out", tmp_path / "link", "--duration", "0.1").code == 0
    assert (real / "metrics.json").is_file()
    loop = tmp_path / "loop.csv"
    loop.symlink_to(loop)
    out = tmp_path / "out"
    refused(cli("simulate", "--out", out, "--duration", "0.1", "--reference", loop), "loop.csv", out=out)


@pytest.mark.parametrize("args", [
    ["bench", "--quick", "--json", ""],
    ["reproduce", "--out", "OUT", "--quick", "--doc", ""],
    ["reproduce", "--out", "OUT", "--quick", "--paper-tables", " "],
    ["montecarlo", "--out", "OUT", "--runs", "1", "--scheduler", ""],
    ["simulate", "--out", "OUT", "--urdf", ""],
    ["simulate", "--out", "OUT", "--scenario", ""],
])
def test_an_empty_name_is_not_the_default(tmp_path, cli, args):
    """--doc '' wrote the default REPRODUCTION.md, --json '' wrote nothing, --scheduler '' ran locally."""
    out = tmp_path / "OUT"
    refused(cli(*[str(out) if a == "OUT" else a for a in args]), "give a name (omit the flag for the default)",
            out=out)


def test_option_values_that_are_words_or_empty(tmp_path, cli):
    out = tmp_path / "out"
    refused(cli("simulate", "--out", out, "--duration", "0.1", "--option", "rho="), "write KEY=VALUE", out=out)
    refused(cli("simulate", "--out", out, "--duration", "0.1", "--option", "rho=abc"),
            "controller 'hinf': option rho = 'abc': must be a number", out=out)


# ============================================================================ round 3 (issue #27)
# Each probe ends cleanly: a clear message, a non-zero exit or a correct success; no traceback,
# no crash, nothing half-written, nothing lost.

def _tiny_runs(n, duration=0.05, **fields):
    from scara_drake.sim.scenario import Scenario
    from scara_drake.studies.experiments import Run

    return [Run.of(Scenario(reference="setpoint3", duration_s=duration, seed=i, **fields), label=f"tiny {i}")
            for i in range(n)]


def _age(path, seconds):
    t = time.time() - seconds
    os.utime(path, (t, t))


# ---------------------------------------------------------------------------- 1. claims
def test_an_empty_claim_is_taken_over_once_it_is_older_than_the_grace(tmp_path):
    from scara_drake.studies import cache as C

    lines = []
    cache = C.ResultCache(tmp_path, notify=lines.append)
    (tmp_path / "k.claim").write_text("")  # what a crash or a full disk leaves
    assert not cache.claim("k") and cache.claim_is_live("k")  # maybe being written by an old version: wait
    _age(tmp_path / "k.claim", C.UNREADABLE_GRACE_S + 1)
    assert cache.claim("k") and lines and "unreadable" in lines[0]
    cache.release_all()
    assert not (tmp_path / "k.claim").exists()


def test_a_claim_of_another_host_is_waited_for_then_taken_over_when_not_refreshed(tmp_path):
    from scara_drake.studies import cache as C

    lines = []
    cache = C.ResultCache(tmp_path, notify=lines.append)
    claim = tmp_path / "k.claim"
    claim.write_text(json.dumps({"host": "elsewhere-" + socket.gethostname(), "pid": 1, "created": time.time()}))
    assert not cache.claim("k")  # fresh: a live process there, as far as anyone can tell
    assert "elsewhere-" in cache.waiting_message("k")
    _age(claim, C.STALE_S + 1)  # a container restart changes the host name; the claim is no longer refreshed
    assert cache.claim("k")
    assert "another host" in lines[0] and f"{C.STALE_S:g} s" in lines[0]
    cache.release_all()


def test_a_claim_of_a_dead_process_on_this_host_is_taken_over_at_once(tmp_path):
    from scara_drake.studies import cache as C

    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    lines = []
    cache = C.ResultCache(tmp_path, notify=lines.append)
    record = {**C.owner_record(), "pid": int(dead.stdout)}
    (tmp_path / "k.claim").write_text(json.dumps(record))
    assert cache.claim("k") and "has ended" in lines[0]
    (tmp_path / "old.claim").write_text(f"{socket.gethostname()} {int(dead.stdout)}\n")  # an earlier version's
    assert cache.claim("old")
    cache.release_all()


def test_a_claim_whose_pid_now_belongs_to_another_process_is_stale(tmp_path):
    from scara_drake.studies import cache as C

    lines = []
    cache = C.ResultCache(tmp_path, notify=lines.append)
    record = {**C.owner_record(), "pid": os.getppid(), "start": -1}  # a live pid, not the claimant's start time
    (tmp_path / "k.claim").write_text(json.dumps(record))
    assert cache.claim("k") and "another process" in lines[0]
    (tmp_path / "live.claim").write_text(json.dumps({**C.owner_record(), "pid": os.getppid(),
                                                      "start": C.process_start(os.getppid())}))
    assert not cache.claim("live")  # the same process: held
    cache.release_all()


def test_a_claim_is_whole_from_its_first_instant_and_names_its_owner(tmp_path):
    from scara_drake.studies.cache import ResultCache

    cache = ResultCache(tmp_path)
    assert cache.claim("k")
    owner = json.loads((tmp_path / "k.claim").read_text())
    assert owner["host"] == socket.gethostname() and owner["pid"] == os.getpid()
    assert isinstance(owner["start"], int) and owner["created"] <= time.time()
    assert leftovers(tmp_path) == ["k.claim"]  # no temporary file beside it
    cache.release_all()


def test_a_live_claim_is_refreshed_by_its_holder(tmp_path, monkeypatch):
    from scara_drake.studies import cache as C

    monkeypatch.setattr(C, "HEARTBEAT_S", 0.05)
    cache = C.ResultCache(tmp_path)
    assert cache.claim("k")
    _age(tmp_path / "k.claim", 1000)
    deadline = time.time() + 5
    while time.time() < deadline and time.time() - (tmp_path / "k.claim").stat().st_mtime > 100:
        time.sleep(0.05)
    assert time.time() - (tmp_path / "k.claim").stat().st_mtime < 100
    cache.release_all()


def test_a_sweep_with_a_stale_empty_claim_finishes_with_a_message(tmp_path):
    """The issue's example (``: > OUT/cache/<key>.claim``: it stopped at 23/24 for ever)."""
    from scara_drake.studies import cache as C
    from scara_drake.studies.executor import run_all

    specs = _tiny_runs(2)
    claim = tmp_path / f"{specs[1].key()}.claim"
    claim.write_text("")
    _age(claim, C.UNREADABLE_GRACE_S + 1)
    lines = []
    results = run_all(specs, cache=C.ResultCache(tmp_path), progress=lines.append)
    assert len(results) == 2
    assert any("taking over the claim" in line and "unreadable" in line for line in lines), lines
    assert leftovers(tmp_path) == []


def test_a_sweep_waits_for_a_live_claim_with_a_message_then_uses_its_result(tmp_path):
    from scara_drake.studies.cache import ResultCache
    from scara_drake.studies.executor import run_all
    from scara_drake.studies.experiments import run_one

    spec = _tiny_runs(1)[0]
    other = ResultCache(tmp_path)
    assert other.claim(spec.key())
    result = run_one(spec.to_dict())
    lines = []

    def finish():
        time.sleep(1.0)
        other.put(spec.key(), result)
        other.release_all()

    threading.Thread(target=finish).start()
    mine = ResultCache(tmp_path)
    mine._claimed = set()  # another process's claim, as far as this cache knows
    (tmp_path / f"{spec.key()}.claim").write_text(json.dumps({"host": socket.gethostname(), "pid": os.getppid(),
                                                              "created": time.time()}))
    (out,) = run_all([spec], cache=mine, progress=lines.append)
    assert any("being computed by process" in line for line in lines), lines
    assert any("computed by another process" in line for line in lines), lines
    assert out["metrics"] == result["metrics"]


# ---------------------------------------------------------------------------- 2. cache keys over contents
@pytest.mark.parametrize("field", ["reference", "robot.urdf", "reference.waypoints_file"])
def test_the_cache_key_changes_when_a_file_the_run_reads_changes(tmp_path, field):
    from scara_drake.studies.experiments import Run

    if field == "reference":
        path, text = tmp_path / "ref.csv", GOOD_CSV
        yaml_text = f"reference: {path}\nduration_s: 1.0\n"
    elif field == "robot.urdf":
        path, text = tmp_path / "robot.urdf", URDF
        yaml_text = f"robot: {{urdf: {path}}}\n"
    else:
        path, text = tmp_path / "path.csv", "x,y,z,yaw\n0.3,0.2,0.1,0\n0.3,-0.2,0.1,0\n"
        yaml_text = f"reference: {{waypoints_file: {path}}}\n"
    path.write_text(text)
    run = Run(yaml_text)
    before = run.key()
    path.write_text(text + "\n")  # one byte more: another file
    os.utime(path, (time.time() + 5, time.time() + 5))
    assert run.key() != before


def test_a_relative_path_is_keyed_on_the_file_it_resolves_to(tmp_path, monkeypatch):
    from scara_drake.studies.experiments import Run

    for name, row in (("a", "0.2"), ("b", "0.3")):
        (tmp_path / name).mkdir()
        (tmp_path / name / "ref.csv").write_text(GOOD_CSV.replace("0.2", row))
    run = Run("reference: ref.csv\n")
    monkeypatch.chdir(tmp_path / "a")
    in_a = run.key()
    monkeypatch.chdir(tmp_path / "b")
    assert run.key() != in_a


@pytest.mark.parametrize("planted", ["another run's entry", "another key"])
def test_an_entry_that_does_not_match_its_key_or_spec_is_a_miss(tmp_path, planted):
    from scara_drake.studies.cache import ResultCache
    from scara_drake.studies.executor import run_all

    a, b = _tiny_runs(2)
    cache = ResultCache(tmp_path)
    (ra,) = run_all([a], cache=cache)
    for suffix in (".json", ".npz"):  # a's result stored under b's key
        (tmp_path / f"{b.key()}{suffix}").write_bytes((tmp_path / f"{a.key()}{suffix}").read_bytes())
    if planted == "another key":  # a consistent spec, but the entry says it is a's
        meta = json.loads((tmp_path / f"{b.key()}.json").read_text())
        meta["spec"]["scenario_yaml"] = b.scenario_yaml
        (tmp_path / f"{b.key()}.json").write_text(json.dumps(meta))
    assert cache.get(b.key(), {"scenario_yaml": b.scenario_yaml, "decimate": b.decimate}) is None
    lines = []
    (rb,) = run_all([b], cache=cache, progress=lines.append)
    assert rb["spec"]["scenario_yaml"] == b.scenario_yaml and rb["spec"]["seed"] == 1
    assert "0/1 runs already in the cache" in lines[0]


# ---------------------------------------------------------------------------- 3. results folders replaced whole
def _first_run(cli, out):
    assert cli("simulate", "--out", out, "--duration", "0.1").code == 0
    return {p.name: p.read_bytes() for p in out.iterdir()}


@pytest.mark.parametrize("failure", ["disk full", "interrupt"])
def test_a_failure_while_writing_leaves_the_old_results_whole(tmp_path, cli, monkeypatch, failure):
    from scara_drake.sim import plots

    out = tmp_path / "out"
    old = _first_run(cli, out)
    calls = []

    def failing(*args, **kwargs):  # the data files are written; the figures fail
        calls.append(1)
        if failure == "disk full":
            raise OSError(errno.ENOSPC, "No space left on device", str(out / "errors.png"))
        raise KeyboardInterrupt

    monkeypatch.setattr(plots, "plot_result", failing)
    result = cli("simulate", "--out", out, "--duration", "0.2", "--seed", "7")
    assert calls and result.code == (2 if failure == "disk full" else 130)
    assert {p.name: p.read_bytes() for p in out.iterdir()} == old  # every old file, byte for byte
    assert [p.name for p in tmp_path.iterdir()] == ["out"]  # no temporary sibling left
    if failure == "disk full":
        assert "previous results are as they were" in result.message and "nothing was written" not in result.message


def test_a_planted_link_inside_out_is_replaced_not_written_through(tmp_path, cli):
    out = tmp_path / "out"
    _first_run(cli, out)
    outside = tmp_path / "precious.txt"
    outside.write_text("mine")
    outside.chmod(0o600)
    (out / "metrics.json").unlink()
    (out / "metrics.json").symlink_to(outside)
    assert cli("simulate", "--out", out, "--duration", "0.1").code == 0
    assert outside.read_text() == "mine" and stat.S_IMODE(outside.stat().st_mode) == 0o600
    assert not (out / "metrics.json").is_symlink() and json.loads((out / "metrics.json").read_text())


def test_a_link_inside_a_cache_is_replaced_not_written_through(tmp_path):
    from scara_drake.studies.cache import ResultCache
    from scara_drake.studies.executor import run_all

    (spec,) = _tiny_runs(1)
    outside = tmp_path / "precious.json"
    outside.write_text("{}")
    cache_dir = tmp_path / "cache"
    cache_dir.mkdir()
    (cache_dir / f"{spec.key()}.json").symlink_to(outside)
    run_all([spec], cache=ResultCache(cache_dir))
    assert outside.read_text() == "{}" and not (cache_dir / f"{spec.key()}.json").is_symlink()


def test_the_users_files_stay_and_the_old_runs_outputs_go(tmp_path, cli):
    out = tmp_path / "out"
    _first_run(cli, out)
    (out / "notes.txt").write_text("my notes")
    (out / "metrics.json").chmod(0o600)
    assert cli("simulate", "--out", out, "--duration", "0.1", "--figure-format", "pdf").code == 0
    names = sorted(p.name for p in out.iterdir())
    assert "notes.txt" in names and not [n for n in names if n.endswith(".png")]  # no figure of the old run
    assert (out / "notes.txt").read_text() == "my notes"
    assert stat.S_IMODE((out / "metrics.json").stat().st_mode) == 0o600  # a replaced file keeps its mode


def test_what_a_killed_run_left_beside_the_folder_is_recovered(tmp_path, cli):
    out = tmp_path / "out"
    _first_run(cli, out)
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    stage = tmp_path / f".out.new-{int(dead.stdout)}-abcd"
    stage.mkdir()
    (stage / "cache").mkdir()  # it had carried the sweep's cache over when it was killed
    (stage / "cache" / "entry.json").write_text("{}")
    (stage / ".carried.json").write_text('["cache"]')
    assert cli("simulate", "--out", out, "--duration", "0.1").code == 0
    assert (out / "cache" / "entry.json").read_text() == "{}"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_an_interrupted_swap_is_undone(tmp_path):
    from scara_drake.base.io import recover_results_folder

    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    old = tmp_path / f".out.old-{int(dead.stdout)}-abcd"
    old.mkdir()
    (old / "metrics.json").write_text("{}")
    done = recover_results_folder(tmp_path / "out")
    assert (tmp_path / "out" / "metrics.json").read_text() == "{}" and done


def test_montecarlo_keeps_its_cache_across_the_swap(tmp_path, cli):
    out = tmp_path / "mc"
    args = ("montecarlo", "--runs", "2", "--duration", "0.1", "--out", out)
    assert cli(*args).code == 0
    entries = sorted(p.name for p in (out / "cache").iterdir())
    second = cli(*args)
    assert second.code == 0 and "2/2 runs already in the cache" in second.out + second.err
    assert sorted(p.name for p in (out / "cache").iterdir()) == entries
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mc"]


# ---------------------------------------------------------------------------- 4. Meshcat
@pytest.fixture(scope="module")
def gated_meshcat():
    from scara_drake.app.meshcat_utils import session_gate, start_meshcat

    meshcat = start_meshcat()
    yield meshcat, session_gate(meshcat)
    session_gate(meshcat).close()


def _http(gate, head: str, read: int = 4096) -> bytes:
    with socket.create_connection(("127.0.0.1", gate.port), timeout=10) as s:
        s.sendall(head.encode("latin-1"))
        data = b""
        while len(data) < read:
            try:
                chunk = s.recv(read)
            except socket.timeout:
                break
            if not chunk:
                break
            data += chunk
            if b"\r\n\r\n" in data and (data.startswith(b"HTTP/1.1 101") or data.startswith(b"HTTP/1.1 3")
                                        or data.startswith(b"HTTP/1.1 403")):
                break
        return data


def _ws_head(gate, extra=""):
    return (f"GET / HTTP/1.1\r\nHost: localhost:{gate.port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
            f"Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n{extra}\r\n")


@pytest.mark.parametrize("case,expected", [
    ("page without token", b"HTTP/1.1 403"),
    ("page with a wrong token", b"HTTP/1.1 403"),
    ("page with the token", b"HTTP/1.1 303"),
    ("page with the cookie", b"HTTP/1.1 200"),
    ("post with the cookie", b"HTTP/1.1 403"),
    ("websocket from another origin, with the cookie", b"HTTP/1.1 403"),
    ("websocket from this origin, without token", b"HTTP/1.1 403"),
    ("websocket from this origin, with the cookie", b"HTTP/1.1 101"),
    ("websocket with the token and no origin (a script)", b"HTTP/1.1 101"),
])
def test_the_meshcat_gate(gated_meshcat, case, expected):
    meshcat, gate = gated_meshcat
    cookie = f"Cookie: {gate.cookie}={gate.token}\r\n"
    origin = f"Origin: http://localhost:{gate.port}\r\n"
    host = f"Host: localhost:{gate.port}\r\n"
    heads = {
        "page without token": f"GET / HTTP/1.1\r\n{host}\r\n",
        "page with a wrong token": f"GET /?token=x{gate.token} HTTP/1.1\r\n{host}\r\n",
        "page with the token": f"GET /?token={gate.token} HTTP/1.1\r\n{host}\r\n",
        "page with the cookie": f"GET / HTTP/1.1\r\n{host}{cookie}Connection: close\r\n\r\n",
        "post with the cookie": f"POST / HTTP/1.1\r\n{host}{cookie}Content-Length: 0\r\n\r\n",
        "websocket from another origin, with the cookie": _ws_head(gate, "Origin: http://evil.example\r\n" + cookie),
        "websocket from this origin, without token": _ws_head(gate, origin),
        "websocket from this origin, with the cookie": _ws_head(gate, origin + cookie),
        "websocket with the token and no origin (a script)": _ws_head(gate).replace("GET / ", f"GET /?token="
                                                                                    f"{gate.token} ", 1),
    }
    answer = _http(gate, heads[case])
    assert answer.startswith(expected), (case, answer[:200])
    if case == "page with the token":
        assert b"HttpOnly; SameSite=Strict" in answer and b"Location: /\r\n" in answer


def test_the_printed_meshcat_url_carries_the_token_and_the_default_stays_local(gated_meshcat):
    from scara_drake.app.meshcat_utils import session_url

    meshcat, gate = gated_meshcat
    assert session_url(meshcat) == f"http://localhost:{gate.port}/?token={gate.token}"
    assert gate.sock.getsockname()[0] in ("127.0.0.1", "::1") and len(gate.token) >= 20


def test_an_endless_request_head_is_cut(gated_meshcat):
    meshcat, gate = gated_meshcat
    with socket.create_connection(("127.0.0.1", gate.port), timeout=10) as s:
        try:
            s.sendall(b"GET / HTTP/1.1\r\nX: " + b"a" * 64 * 1024)
            assert s.recv(100) == b""  # closed without an answer
        except (ConnectionResetError, BrokenPipeError):
            pass


# ---------------------------------------------------------------------------- 5. leaks and workers
def test_simulate_releases_its_diagram():
    import gc

    from scara_drake.sim.simulate import simulate

    simulate("setpoint3", duration_s=0.05, figures=False)
    gc.collect()
    before = len(gc.get_objects())
    for _ in range(3):
        simulate("setpoint3", duration_s=0.05, figures=False)
    gc.collect()
    # was 385 objects per run (whole builders, plants and ports), then 9 (the callbacks C++
    # held, release.py); measured now: 0 a run (-1.7, 0, 0 over three sets of 3); bound 1 a run
    assert (len(gc.get_objects()) - before) / 3 <= 1


def test_simulate_leaves_no_python_system_behind():
    """Every system of a finished simulate() is freed (its filter, controllers and reference
    declare their callbacks weakly, release.py); systems other tests keep alive are not counted."""
    import gc

    from pydrake.systems.framework import LeafSystem

    from scara_drake.sim.simulate import simulate

    gc.collect()
    before = {id(o) for o in gc.get_objects() if isinstance(o, LeafSystem)}
    simulate("setpoint3", duration_s=0.05, figures=False)
    gc.collect()
    assert not [o for o in gc.get_objects() if isinstance(o, LeafSystem) and id(o) not in before]


def _kept_mib() -> float:
    """The process's resident memory [MiB] after a collection and glibc's malloc_trim: what is
    kept, not the freed heap malloc holds on to for reuse."""
    import ctypes
    import gc

    gc.collect()
    ctypes.CDLL("libc.so.6").malloc_trim(0)
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def _glibc_linux() -> bool:
    import ctypes

    try:
        return os.path.exists("/proc/self/statm") and hasattr(ctypes.CDLL("libc.so.6"), "malloc_trim")
    except OSError:
        return False


needs_statm = pytest.mark.skipif(not _glibc_linux(), reason="RSS read from /proc/self/statm, glibc's malloc_trim")


@needs_statm
def test_a_stations_plant_is_freed_with_its_diagram():
    """pydrake 1.51's AddMultibodyPlantSceneGraph(builder, time_step) made a plant nothing ever
    deleted (plant.add_scara_plant now hands it one). Measured, 200 builds after 5: +26.8 MiB
    with that overload, +0.3 MiB now (three processes); bound 3 MiB (+2.7 margin; the leak it
    catches is nine times that)."""
    from pydrake.systems.framework import DiagramBuilder

    from scara_drake.robot.plant import add_scara_plant

    def build():
        builder = DiagramBuilder()
        add_scara_plant(builder)
        builder.Build()

    for _ in range(5):
        build()
    before = _kept_mib()
    for _ in range(200):
        build()
    grown = _kept_mib() - before
    assert grown <= 3.0, f"200 builds of the station's plant kept {grown:.1f} MiB"


@needs_statm
def test_simulate_keeps_no_memory_run_after_run():
    """Issue #27: 200 simulate() calls in one process grow RSS by <= 20 MB. Measured after 5
    warm-up runs (the first run's imports and caches are once per process: +17 MiB), default
    scenario, 0.05 s: 200 runs +30.5 MiB before the plant fix (0.15 MiB a run), +1.4 MiB after
    (+1.5 at 400). Here 60 runs after 3 (0.13 s a run idle; ~24 s at load 7 on 2 cores):
    measured +0.6 MiB (three processes), bound 2.5 MiB (+1.9 margin; the old code: +9.1 and
    +10.0)."""
    from scara_drake.sim.simulate import simulate

    for _ in range(3):
        simulate(None, duration_s=0.05, figures=False)
    before = _kept_mib()
    for _ in range(60):
        simulate(None, duration_s=0.05, figures=False)
    grown = _kept_mib() - before
    assert grown <= 2.5, f"60 simulate() calls kept {grown:.1f} MiB"


def test_workers_are_recycled(monkeypatch):
    from scara_drake.studies import executor

    made = []

    class FakePool:
        def __init__(self, **kwargs):
            made.append(self)
            self._broken = False

        def submit(self, fn, arg):
            return arg

        def shutdown(self, **kwargs):
            pass

    monkeypatch.setattr(executor.cf, "ProcessPoolExecutor", FakePool)
    pool = executor._LocalPool(2, recycle_every=3)

    class Spec:
        def to_dict(self):
            return {}

    for _ in range(13):
        pool.submit(Spec())
    assert len(made) == 3  # 2 workers x 3 runs per pool: pools for runs 1-6, 7-12, 13
    assert executor.RECYCLE_EVERY >= 1


@pytest.mark.slow
def test_a_killed_worker_is_replaced_and_its_run_rerun(tmp_path):
    import multiprocessing

    from scara_drake.studies.cache import ResultCache
    from scara_drake.studies.executor import run_all

    specs = _tiny_runs(4, duration=1.0)
    lines, box = [], {}

    def sweep():
        try:
            box["results"] = run_all(specs, cache=ResultCache(tmp_path), jobs=2, progress=lines.append)
        except BaseException as err:  # noqa: BLE001 - reported below
            box["error"] = err

    thread = threading.Thread(target=sweep)
    thread.start()
    deadline = time.time() + 240
    killed = False
    while time.time() < deadline and not killed and thread.is_alive():
        children = multiprocessing.active_children()
        if len(children) >= 2 and any(line.startswith("[1/4]") for line in lines):  # workers busy with runs
            os.kill(children[0].pid, signal.SIGKILL)
            killed = True
        time.sleep(0.05)
    thread.join(300)
    assert killed and "error" not in box, (box.get("error"), lines)
    assert len(box["results"]) == 4
    assert any("worker process died" in line for line in lines), lines


# ---------------------------------------------------------------------------- 6. shapes
@pytest.mark.parametrize("text,words", [
    ("robot: {scale: [1, 2]}", "scenario field robot.scale = [1, 2]: must be a mapping of names to numbers"),
    ("simulator_config: {integration_scheme: bogus}", "integration_scheme = 'bogus': choose one of"),
    ("simulator_config: {accuracy: 1.0e-30}", "simulator_config.accuracy = 1e-30: must be within [1e-12, 1]"),
    ("duration_s: [1, 2]", "scenario field duration_s = [1, 2]: must be a number"),
    ("seed: [1]", "scenario field seed = [1]: must be an integer"),
    ("disturbance: {kind: sine}", "scenario field disturbance = {'kind': 'sine'}: must be a list of mappings"),
    ("disturbance: [{kind: sine, amplitude: [1]}]", "scenario field disturbance[0].amplitude = [1]: must be"),
    ("robot: {payload_events: [{t_s: 1, payload_kg: heavy}]}", "robot.payload_events[0].payload_kg = 'heavy'"),
    ("robot: {payload_events: [3]}", "robot.payload_events[0] = 3: must be a mapping of PayloadEvent fields"),
    ("robot: {bogus: 1}", "robot.bogus = 1: RobotConfig has no field 'bogus'; its fields are urdf"),
    ("sensor: {bias: 3}", "scenario field sensor.bias = 3: must be a list of numbers"),
    ("faults: sensor-nan", "scenario field faults = 'sensor-nan': must be a list of strings"),
    ("reference: {waypoints_file: 3}", "reference.waypoints_file = 3: must be a string"),
    ("reference: [1, 2]", "scenario field reference = [1, 2]: must be a mapping of TaskReference fields or a string"),
    ("estimator: 3", "scenario field estimator = 3: must be a mapping of EstimatorConfig fields"),
    ("controller_options: {rho: [1, x]}", "controller_options.rho[1] = 'x': must be a number"),
    ("simulator_config: {use_error_control: maybe}", "use_error_control = 'maybe': must be true or false"),
    ("? [1, 2]\n: 3", "a mapping key must be a plain value"),
    ("seed:", "scenario field seed = None: must be an integer (remove the field for its default)"),
    ("initial_q: [[1], 2, 3, 4]", "scenario field initial_q[0] = [1]: must be a number"),  # was "for '_'"
    ("robot: {coulomb: [[1], 0, 0, 0]}", "scenario field robot.coulomb[0] = [1]: must be a number"),
])
def test_scenario_shapes_are_named_with_their_path(text, words):
    from scara_drake.base.errors import ScenarioError

    message = scenario_error(text, ScenarioError)
    assert words in message and "'_'" not in message and len(message) < 400


def test_nested_yaml_is_refused_not_a_recursion_error(tmp_path, cli):
    path = tmp_path / "deep.yaml"
    path.write_text("robot: " + "[" * 10000 + "]" * 10000 + "\n")
    refused(cli("simulate", "--scenario", path, "--out", tmp_path / "o"), "nested deeper than 32 levels",
            out=tmp_path / "o")


@pytest.mark.parametrize("data,words", [(123, "got int 123"), (b"seed: 1", "got bytes"),
                                        (["seed: 1"], "got list")])
def test_load_scenario_data_must_be_text(data, words):
    from scara_drake.base.errors import ScenarioError
    from scara_drake.sim.scenario import load_scenario

    with pytest.raises(ScenarioError, match="load_scenario: data must be YAML text") as info:
        load_scenario(data=data)
    assert words in str(info.value)


def test_load_scenario_other_arguments_are_checked():
    from scara_drake.base.errors import ScenarioError
    from scara_drake.sim.scenario import load_scenario

    with pytest.raises(ScenarioError, match="scenario_name must be a str"):
        load_scenario(data="a: {seed: 1}", scenario_name=5)
    with pytest.raises(ScenarioError, match="defaults must be a Scenario"):
        load_scenario(data="seed: 1", defaults={"seed": 2})


def test_an_ascii_locale_runs(tmp_path):
    env = {**ENV, "LC_ALL": "C", "LANG": "C", "PYTHONUTF8": "0", "PYTHONCOERCECLOCALE": "0"}
    done = subprocess.run([sys.executable, "-m", "scara_drake", "simulate", "--duration", "0.05", "--out",
                           tmp_path / "o"], capture_output=True, text=True, env=env, timeout=600)
    assert "Traceback" not in done.stderr
    assert done.returncode == 0 or (done.returncode == 2 and len(done.stderr.strip().splitlines()) == 1), done.stderr


def test_a_truncated_compiled_kernel_module_is_refused_not_a_sigbus(tmp_path):
    """A compiled module cut short (a full disk during the build, a copy interrupted) where
    the package looks for it: loading must refuse it (verified before it is loaded) and fall
    back, not die of SIGBUS. (compiled.verify: the module's sha256 against the digest written
    beside it when it was built; tests/test_compiled.py damages a module that has one.)"""
    import numpy

    donor = next(Path(numpy.__file__).parent.rglob("_multiarray_umath*.so"))
    code = ("import sys; from pathlib import Path; from scara_drake.kernels import compiled; "
            "p = compiled.module_path(sys.argv[1]); d = Path(sys.argv[2]).read_bytes(); "
            "p.write_bytes(d[: len(d) // 2]); print(compiled.load(sys.argv[1]))")
    done = subprocess.run([sys.executable, "-c", code, str(tmp_path), str(donor)], capture_output=True, text=True,
                          env=ENV, timeout=300)
    assert done.returncode == 0 and done.stdout.strip() == "None", (done.returncode, done.stderr[-2000:])
    assert "digest" in done.stderr  # refused by a check, not by luck ("no digest beside it")


# ---------------------------------------------------------------------------- 7. unbounded work
def test_a_huge_yaml_is_refused_at_once(tmp_path, cli):
    path = tmp_path / "big.yaml"
    path.write_text("description: '" + "x" * (2 << 20) + "'\n")
    start = time.perf_counter()
    refused(cli("simulate", "--scenario", path, "--out", tmp_path / "o"), "more than the 1048576 bytes",
            out=tmp_path / "o")
    assert time.perf_counter() - start < 10


def test_an_alias_bomb_is_refused_with_a_short_message(tmp_path, cli):
    lines = ["a: &a [1,1,1,1,1,1,1,1,1,1]"] + [f"{c}: &{c} [" + ",".join([f"*{p}"] * 10) + "]"
                                               for p, c in zip("abcdefgh", "bcdefghi")]
    path = tmp_path / "bomb.yaml"
    path.write_text("\n".join(lines) + "\n")
    assert len(path.read_bytes()) < 1000
    message = refused(cli("simulate", "--scenario", path, "--out", tmp_path / "o"), "aliases are expanded")
    assert len(message) < 300


def test_a_huge_value_is_quoted_short(tmp_path, cli):
    path = tmp_path / "long.yaml"
    path.write_text("seed: [" + ",".join(["1"] * 50000) + "]\n")
    message = refused(cli("simulate", "--scenario", path, "--out", tmp_path / "o"), "seed = [1, 1,")
    assert len(message) < 300


@pytest.mark.parametrize("rows,words", [(100_000, "bytes; a waypoint file may have at most 1048576 bytes"),
                                         (1001, "1001 waypoints; a path may have at most 1000")])
def test_a_huge_waypoint_file_is_refused_at_once(tmp_path, cli, rows, words):
    path = tmp_path / "path.csv"
    body = "0.3,0.2,0.1,0\n0.3,-0.2,0.1,0\n" * (rows // 2) + ("0.3,0,0.1,0\n" if rows % 2 else "")
    path.write_text("x,y,z,yaw\n" + body)
    start = time.perf_counter()
    message = refused(cli("cycle", "--waypoints", path, "--out", tmp_path / "o"), out=tmp_path / "o")
    assert words in message and time.perf_counter() - start < 20  # was > 115 s and 1 GB


@pytest.mark.parametrize("what", ["scenario", "waypoints", "mesh", "urdf"])
def test_a_pipe_where_a_file_belongs_is_refused_not_waited_on(tmp_path, cli, what):
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    if what == "scenario":
        args, words = ("simulate", "--scenario", tmp_path / "p.yaml"), "not a regular file"
        os.rename(fifo, tmp_path / "p.yaml")
    elif what == "waypoints":
        args, words = ("cycle", "--waypoints", fifo), "not a regular file"
    else:
        urdf = tmp_path / "robot.urdf"
        text = URDF if what == "mesh" else ""
        if what == "mesh":
            link = text.index("</link>")
            text = (text[:link] + '<visual><geometry><mesh filename="pipe"/></geometry></visual>' + text[link:])
            urdf.write_text(text)
        else:
            os.rename(fifo, urdf)
        scenario = tmp_path / "s.yaml"
        scenario.write_text(f"robot: {{urdf: {urdf}}}\nduration_s: 0.05\n")
        args, words = ("simulate", "--scenario", scenario), "not a regular file"
    result = []
    thread = threading.Thread(target=lambda: result.append(cli(*args, "--out", tmp_path / "o")))
    thread.start()
    thread.join(120)
    if thread.is_alive():  # unblock it before failing
        with open(fifo if fifo.exists() else tmp_path / "p.yaml", "w"):
            pass
        thread.join(30)
        pytest.fail(f"{what}: blocked on the pipe")
    refused(result[0], words, out=tmp_path / "o")


def test_a_stop_request_lost_in_a_callback_still_stops_the_run():
    from scara_drake.base import interrupts
    from scara_drake.sim.simulate import simulate

    interrupts.request(signal.SIGTERM)  # what the handler records before its exception dies in C++
    with pytest.raises(KeyboardInterrupt):
        simulate("setpoint3", duration_s=2.0, figures=False)
    assert interrupts.pending() is None


def test_the_cli_reports_a_stop_that_died_in_a_callback(tmp_path, cli, monkeypatch):
    from scara_drake.app.commands import scenarios
    from scara_drake.base import interrupts

    def lost(args):  # the command finished, but a SIGTERM arrived while C++ was calling back
        interrupts.request(signal.SIGTERM)
        return 0

    monkeypatch.setattr(scenarios, "run", lost)
    result = cli("scenarios")
    assert result.code == 130 and result.message == "scara-drake scenarios: interrupted"
    assert interrupts.pending() is None


# ---------------------------------------------------------------------------- 8. silently accepted
@pytest.mark.parametrize("text,words", [
    ("simulator_config: {target_realtime_rate: -5}", "target_realtime_rate = -5.0: must be 0 (as fast as possible)"),
    ("simulator_config: {target_realtime_rate: 0.01}", "target_realtime_rate = 0.01: must be 0"),
    ("simulator_config: {start_time: 3}", "simulator_config.start_time = 3.0: must be 0"),
    ("seed: 1\nseed: 2\n", "key 'seed' is given twice in one mapping (lines 1 and 2)"),
    ("robot: {payload_kg: 1, payload_kg: 2}", "key 'payload_kg' is given twice"),
    ("faults: ['spike:joint=1:t=0.1:value=0.05:value=1']", "value= is given twice"),
    ("faults: ['dropout:t=0...1']", "must be T or T0..T1 (two dots)"),
    ("faults: ['dropout:t=0..1..2']", "must be T or T0..T1 (two dots)"),
])
def test_values_that_were_silently_accepted_are_refused(text, words):
    assert words in scenario_error(text)


def test_yaml_merge_keys_are_not_duplicates():
    from scara_drake.sim.scenario import load_scenario

    s = load_scenario(data="robot:\n  <<: {payload_kg: 1.0}\n  payload_kg: 2.0\n")
    assert s.robot.payload_kg == 2.0


def test_a_fault_after_the_end_is_refused_before_the_run(tmp_path, cli):
    refused(cli("simulate", "--duration", "1", "--fault", "sensor-nan:joint=1:t=5", "--out", tmp_path / "o"),
            "starts at t = 5 s, after the run's end at 1 s: it would never fire", out=tmp_path / "o")


def test_the_rejected_or_gated_share_never_exceeds_all_samples():
    from scara_drake.sim.health import assess

    health = assess({"kf_rejected_measurements": 500, "kf_gated_measurements": 44}, 500)
    assert health["measurements"]["rejected_or_gated_share"] == 1.0
    assert any("500 of 500 samples" in r and "100.00%" in r and "500 rejected, 44 gated" in r
               for r in health["reasons"]), health["reasons"]
    own = assess({"kf_rejected_measurements": 5, "kf_gated_measurements": 5,
                  "kf_rejected_or_gated_measurements": 7}, 1000)
    assert own["measurements"]["rejected_or_gated"] == 7


# ---------------------------------------------------------------------------- 9. unclear messages
def test_initial_q_that_is_not_a_list_names_the_field(tmp_path, cli):
    path = tmp_path / "s.yaml"
    path.write_text("initial_q: abc\n")
    message = refused(cli("simulate", "--scenario", path, "--out", tmp_path / "o"),
                      "field initial_q = 'abc': must be a list of numbers", out=tmp_path / "o")
    assert "could not convert" not in message


def test_a_list_for_a_scalar_names_the_field_not_underscore(tmp_path, cli):
    path = tmp_path / "s.yaml"
    path.write_text("estimator: {theta: [0.1, 0.2]}\n")
    message = refused(cli("simulate", "--scenario", path, "--out", tmp_path / "o"),
                      "field estimator.theta = [0.1, 0.2]: must be a number", out=tmp_path / "o")
    assert "'_'" not in message
