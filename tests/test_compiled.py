"""scara_drake.compiled: the per-sample kernels compiled ahead of time (numba.pycc).

The module runs numba's machine code for the same functions, so the closed loops with it are
compared with the JIT kernels for bit equality (measured: max |difference| 0.0 in every
series). Its wrappers check no argument, so the loops are also run with wrappers that check
every argument against the declared signature. The module is built once for the session
(``make`` builds it before the tests; ~45 s otherwise); without a C compiler these tests skip,
and fail when CI is set (``.ci/run`` installs gcc and the Python headers).
"""

import os
import shutil
import subprocess
import sys
import sysconfig
import types

import numpy as np
import pytest

from scara_drake import compiled
from scara_drake.errors import ConfigError
from scara_drake.simulate import simulate

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")


@pytest.fixture(scope="session")
def module():
    if compiled.load() is None:
        try:
            compiled.build()
        except ConfigError as exc:
            if os.environ.get("CI"):
                pytest.fail(f"the kernels could not be compiled ahead of time and CI is set: {exc}")
            pytest.skip(str(exc))
    mod = compiled.load()
    assert mod is not None
    return mod


def _env(**extra):
    return dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in sys.path if p), **extra)


LOOPS = [("hinf", "none"), ("hinf", "parameters+forces"), ("flatness", "none"), ("computed-torque", "forces")]


@pytest.mark.parametrize("controller,disturbance", LOOPS)
def test_the_compiled_loop_equals_the_jit_loop_bit_for_bit(module, monkeypatch, controller, disturbance):
    """1 s of setpoint3 with noise, each controller and the filter's disturbance models: every
    logged series and every counter of the loop on the compiled kernels equals the loop on
    numba's JIT kernels exactly."""
    runs = {}
    for kind in ("compiled", "jit"):
        monkeypatch.setenv("SCARA_DRAKE_KERNELS", kind)
        runs[kind] = simulate("setpoint3", controller=controller, duration_s=1.0, noise_std=1e-5, figures=False,
                              estimator={"disturbance": disturbance})
    a, b = runs["compiled"], runs["jit"]
    for name in ("x", "x_hat", "x_ref", "u", "V"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert a.counters == b.counters
    assert np.all(np.isfinite(a.u))


def _checking(fn, name):
    def check(*args):
        for i, a in enumerate(args):
            assert isinstance(a, np.ndarray) and a.dtype == np.float64 and a.ndim == 1 and a.flags.c_contiguous, (
                f"{name} argument {i}: {type(a).__name__} {getattr(a, 'dtype', '')} "
                f"{getattr(a, 'shape', '')} is not a float64 C-contiguous vector")
        return fn(*args)
    return check


@pytest.mark.parametrize("controller,disturbance", LOOPS)
def test_the_systems_pass_what_the_signatures_declare(module, monkeypatch, controller, disturbance):
    """The compiled wrappers take any buffer as declared (an int64 array is read as float64), so
    every call the systems make is checked: float64 C-contiguous vectors, as HOT_PATH says."""
    calls = {name: 0 for name in compiled.HOT_PATH}
    real = compiled.hot_path("compiled")

    def counting(name):
        check = _checking(getattr(real, name), name)

        def call(*args):
            calls[name] += 1
            return check(*args)
        return call

    checked = types.SimpleNamespace(origin="checked", **{name: counting(name) for name in compiled.HOT_PATH})
    monkeypatch.setattr(compiled, "hot_path", lambda option=None: checked)
    r = simulate("setpoint3", controller=controller, duration_s=0.2, noise_std=1e-5, figures=False,
                 estimator={"disturbance": disturbance})
    assert np.all(np.isfinite(r.u))
    assert calls["kf_step_into"] >= 200
    law = "controller_step_inplace" if controller == "hinf" else "acceleration_law_step"
    assert calls[law] >= 200


def test_a_simulation_on_the_compiled_kernels_imports_no_numba(module):
    """The point of the module: a process that simulates on it loads neither numba nor LLVM
    (~120 MiB), and still uses the kernels (not the numpy path)."""
    code = ("import sys\n"
            "from scara_drake.simulate import simulate\n"
            "from scara_drake.closed_loop import build_closed_loop\n"
            "r = simulate('setpoint3', controller='hinf', duration_s=0.05, figures=False)\n"
            "loop = build_closed_loop('setpoint3')\n"
            "assert loop.estimator.kernels and loop.controller.kernels\n"
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ('numba', 'llvmlite')))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=_env())
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"


def test_the_jit_option_and_a_missing_module_fall_back_to_numba(module, tmp_path, monkeypatch):
    """``SCARA_DRAKE_KERNELS=jit`` gives numba's dispatchers; a folder holding only a module of
    other sources (an older build) gives numba's too, and ``compiled`` then says what to run."""
    assert compiled.hot_path("jit").origin == "jit (numba)"
    assert compiled.hot_path().origin.startswith("compiled")
    stale = tmp_path / (compiled._PREFIX + "0123456789abcdef" + sysconfig.get_config_var("EXT_SUFFIX"))
    shutil.copy(module.__file__, stale)
    monkeypatch.setenv(compiled.DIR_ENV, str(tmp_path))
    assert compiled.load() is None
    assert compiled.hot_path().origin == "jit (numba)"
    with pytest.raises(ConfigError, match="build-kernels"):
        compiled.hot_path("compiled")
    with pytest.raises(ConfigError, match="'fast'"):
        compiled.hot_path("fast")


def test_the_module_name_follows_the_sources_numba_and_the_cpu(monkeypatch):
    """A change to any source the module is built from, to numba's version or to the CPU
    names another module (so a stale build, or one for another machine, is never loaded)."""
    name = compiled.module_name()
    assert name == compiled._PREFIX + compiled.source_hash() and len(name) == len(compiled._PREFIX) + 16
    digest = compiled.source_hash()
    real = compiled.Path.read_bytes
    with monkeypatch.context() as m:
        m.setattr(compiled.Path, "read_bytes", lambda self: real(self) + (b"#" if self.name == "kernels.py" else b""))
        assert compiled.source_hash() != digest
    with monkeypatch.context() as m:
        m.setattr(compiled, "_cpu", lambda: "x86_64 flags : sse2")
        assert compiled.source_hash() != digest
    with monkeypatch.context() as m:
        m.setattr(compiled.importlib.metadata, "version", lambda name: "0.0.1")
        assert compiled.source_hash() != digest
    assert compiled.source_hash() == digest


def test_build_kernels_cli(module, tmp_path, cli_process):
    """``--check`` answers 0 for the built module and 1 for a folder without it; a folder that
    cannot be created is a one-line error with exit code 2."""
    ok = cli_process("build-kernels", "--check")
    assert ok.code == 0 and "up to date" in ok.out
    missing = cli_process("build-kernels", "--check", "--dir", tmp_path)
    assert missing.code == 1 and "missing" in missing.out
    (tmp_path / "file").write_text("")
    bad = cli_process("build-kernels", "--dir", tmp_path / "file" / "sub")
    assert bad.code == 2 and "Traceback" not in bad.err
    assert "cannot create" in bad.err and "file/sub" in bad.err
