"""scara_drake.kernels.compiled: the kernels compiled ahead of time (numba.pycc) and the JIT fallback.

The module runs numba's machine code for the same functions, so the closed loops with it are
compared with numba's JIT dispatchers for bit equality. Its wrappers check no argument, so a
loop also runs with wrappers that check every argument against the declared signature. A
module is verified against the digest written beside it before it is loaded: a truncated or
altered one is refused, not mapped. The module is built once for the session (``make`` builds
it before the tests); without a C compiler these tests skip, and fail when CI is set
(``.ci/run`` installs gcc and the Python headers).
"""

import os
import re
import shutil
import subprocess
import sys
import sysconfig
import types

import numpy as np
import pytest

from scara_drake.base.errors import ConfigError
from scara_drake.kernels import compiled
from scara_drake.sim.simulate import simulate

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


def _with_kernels(monkeypatch, namespace):
    """Every entry point of the process's kernels (one namespace, :func:`compiled.kernels`)
    replaced by ``namespace``'s for the systems built inside."""
    real = compiled.kernels()
    for name in compiled.ENTRY_POINTS:
        monkeypatch.setattr(real, name, getattr(namespace, name))


@pytest.mark.parametrize("controller,disturbance", LOOPS)
def test_the_compiled_loop_equals_the_jit_loop_bit_for_bit(module, monkeypatch, controller, disturbance):
    """1 s of setpoint3 with noise, each controller and the filter's disturbance models: every
    logged series and every counter of the loop on the compiled module equals the loop on
    numba's JIT dispatchers exactly."""
    runs = {}
    compiled_ns = types.SimpleNamespace(**vars(compiled.kernels()))
    for name, namespace in (("compiled", compiled_ns), ("jit", compiled._jit_namespace())):
        with monkeypatch.context() as m:
            _with_kernels(m, namespace)
            runs[name] = simulate("setpoint3", controller=controller, duration_s=1.0, noise_std=1e-5, figures=False,
                                  estimator={"disturbance": disturbance})
    assert compiled.kernels().origin.startswith("compiled")
    a, b = runs["compiled"], runs["jit"]
    for name in ("x", "x_hat", "x_ref", "u", "V"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert a.counters == b.counters
    assert np.all(np.isfinite(a.u))


def _checking(fn, name, signature):
    dims = [0 if not b else b.count(",") + 1 for b in re.findall(r"f8(\[[^\]]*\])?", signature[signature.index("("):])]

    def check(*args):
        for i, (a, ndim) in enumerate(zip(args, dims)):
            if ndim == 0:
                assert isinstance(a, float), f"{name} argument {i}: {type(a).__name__} is not a float"
                continue
            assert isinstance(a, np.ndarray) and a.dtype == np.float64 and a.ndim == ndim and a.flags.c_contiguous, (
                f"{name} argument {i}: {type(a).__name__} {getattr(a, 'dtype', '')} "
                f"{getattr(a, 'shape', '')} is not a float64 C-contiguous array of {ndim} dimensions")
        return fn(*args)
    return check


@pytest.mark.parametrize("controller,disturbance", LOOPS)
def test_the_systems_pass_what_the_signatures_declare(module, monkeypatch, controller, disturbance):
    """The compiled wrappers take any buffer as declared (an int64 array is read as float64), so
    every call the package makes is checked against ENTRY_POINTS' signatures."""
    calls = {name: 0 for name in compiled.ENTRY_POINTS}
    real = compiled.kernels()

    def counting(name):
        check = _checking(getattr(real, name), name, compiled.ENTRY_POINTS[name][1])

        def call(*args):
            calls[name] += 1
            return check(*args)
        return call

    checked = types.SimpleNamespace(origin="checked", **{n: counting(n) for n in compiled.ENTRY_POINTS})
    _with_kernels(monkeypatch, checked)
    r = simulate("setpoint3", controller=controller, duration_s=0.2, noise_std=1e-5, figures=False,
                 estimator={"disturbance": disturbance})
    assert np.all(np.isfinite(r.u))
    assert calls["kf_step"] >= 200
    assert calls["hinf_step" if controller == "hinf" else "acceleration_law_step"] >= 200
    assert calls["mass_matrix_many"] >= 1  # the model, at build time


def test_a_simulation_on_the_compiled_kernels_imports_no_numba(module):
    """The point of the module: a process that simulates on it loads neither numba nor LLVM
    (~120 MiB)."""
    code = ("import sys\n"
            "from scara_drake.sim.simulate import simulate\n"
            "from scara_drake.kernels.compiled import kernels\n"
            "r = simulate('setpoint3', controller='hinf', duration_s=0.05, figures=False)\n"
            "assert kernels().origin.startswith('compiled'), kernels().origin\n"
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ('numba', 'llvmlite')))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=_env())
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"


def test_a_module_of_other_sources_is_not_loaded(module, tmp_path, monkeypatch):
    stale = tmp_path / (compiled._PREFIX + "0123456789abcdef" + sysconfig.get_config_var("EXT_SUFFIX"))
    shutil.copy(module.__file__, stale)
    monkeypatch.setenv(compiled.DIR_ENV, str(tmp_path))
    assert compiled.load() is None


@pytest.mark.parametrize("damage", ["truncated", "flipped", "no digest"])
def test_a_damaged_module_is_refused_before_it_is_mapped(module, tmp_path, monkeypatch, capsys, damage):
    """A truncated or altered module crashed the process with SIGBUS or SIGSEGV as it was
    imported (even for ``build-kernels --check``); it is now compared with its digest first."""
    path = compiled.module_path(tmp_path)
    data = open(module.__file__, "rb").read()
    if damage == "truncated":
        data = data[:len(data) // 3]
    elif damage == "flipped":
        data = data[:4096] + bytes([data[4096] ^ 0xFF]) + data[4097:]
    path.write_bytes(data)
    if damage != "no digest":
        shutil.copy(compiled._digest_path(compiled.module_path(os.path.dirname(module.__file__))),
                    compiled._digest_path(path))
    monkeypatch.setenv(compiled.DIR_ENV, str(tmp_path))
    assert compiled.verify(path) is not None
    assert compiled.load() is None
    assert "are not used" in capsys.readouterr().err
    # the command line says so in one line, exit 1, and does not crash
    check = subprocess.run([sys.executable, "-m", "scara_drake", "build-kernels", "--check"], capture_output=True,
                           text=True, env=_env(**{compiled.DIR_ENV: str(tmp_path)}))
    assert check.returncode == 1 and "Traceback" not in check.stderr, check.stderr


def _first_use_in_child(setup: str, folder):
    """A fresh interpreter's first ``compiled.kernels()`` with the module folder ``folder``,
    after ``setup`` (code that stands in for part of the build): its CompletedProcess, which
    printed the kernels' origin and exited 0."""
    code = "from scara_drake.kernels import compiled\n" + setup + "print(compiled.kernels().origin)\n"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env=_env(**{compiled.DIR_ENV: str(folder)}))
    assert out.returncode == 0, out.stderr
    return out


def test_a_missing_module_is_built_on_first_use_and_said(module, tmp_path):
    """A pip user's first run: one line saying what happens and how long it takes, before the
    build, then the compiled module (here copied in by a stand-in for the build, so that the
    test does not compile for minutes)."""
    out = _first_use_in_child("import shutil, subprocess\n"
                              f"src = compiled.Path({module.__file__!r})\n"
                              "def child(folder):\n"
                              "    path = compiled.module_path(folder)\n"
                              "    shutil.copy(src, path)\n"
                              "    shutil.copy(compiled._digest_path(src), compiled._digest_path(path))\n"
                              "    return subprocess.CompletedProcess([], 0, '', '')\n"
                              "compiled._build_child = child\n", tmp_path)
    assert out.stdout.startswith("compiled")
    first = out.stderr.strip().splitlines()[0]
    assert first.startswith("scara_drake: compiling the per-sample kernels once, about ") and "s (cached in" in first


def test_the_estimate_is_the_last_build_on_this_cpu(tmp_path):
    """The first-run line's estimate: the stated default until a build here records its time,
    then that time; another CPU's record or an unreadable one is not used."""
    import json

    assert compiled.build_estimate_s(tmp_path) == compiled.BUILD_ESTIMATE_S
    compiled._record_build_time(tmp_path, 52.34)
    assert compiled.build_estimate_s(tmp_path) == pytest.approx(52.3)
    (tmp_path / compiled.BUILD_TIME_FILE).write_text(json.dumps({"seconds": 20.0, "cpu": "another CPU"}))
    assert compiled.build_estimate_s(tmp_path) == compiled.BUILD_ESTIMATE_S
    (tmp_path / compiled.BUILD_TIME_FILE).write_text("{not json")
    assert compiled.build_estimate_s(tmp_path) == compiled.BUILD_ESTIMATE_S


def test_without_a_compiler_the_jit_kernels_run_and_it_is_said(module, tmp_path):
    out = _first_use_in_child("from scara_drake.base.errors import ConfigError\n"
                              "def no_build(folder=None):\n"
                              "    raise ConfigError('build-kernels: compiling failed (no gcc)')\n"
                              "compiled.build_in_subprocess = no_build\n", tmp_path)
    assert out.stdout.strip() == "jit (numba)"
    assert "using numba's JIT kernels instead" in out.stderr


def test_without_a_c_compiler_the_build_says_what_to_install(tmp_path, monkeypatch):
    """No C compiler on PATH and no ziglang: one line naming the command it looked for and
    the two remedies (numba's own check raised a RuntimeError about conda, with a traceback)."""
    monkeypatch.setattr(compiled, "_has_compiler", lambda: False)
    monkeypatch.setattr(compiled, "_zig_available", lambda: False)
    with pytest.raises(ConfigError, match=r"no C compiler \(.* is not on PATH\): install one \(Debian: gcc\), or "
                                          r"pip install 'scara_drake\[compiler\]'"):
        compiled.build(tmp_path, force=True)
    assert not compiled.module_path(tmp_path).exists()


def test_without_a_c_compiler_zig_is_distutils_compiler(tmp_path, monkeypatch):
    """With the ziglang package and no C compiler, CC, CXX and LDSHARED are zig's for the
    build (C++ for nrt.cpp and the link) and restored after; with a compiler nothing changes."""
    monkeypatch.setenv("CC", "my-cc")
    monkeypatch.delenv("CXX", raising=False)
    monkeypatch.setattr(compiled, "_zig_available", lambda: True)
    monkeypatch.setattr(compiled, "_has_compiler", lambda: True)
    with compiled._compiler_env(tmp_path) as via:
        assert via is None and os.environ["CC"] == "my-cc"
    monkeypatch.setattr(compiled, "_has_compiler", lambda: False)
    with compiled._compiler_env(tmp_path) as via:
        assert via == "zig"
        cc, cxx, ld = os.environ["CC"], os.environ["CXX"], os.environ["LDSHARED"]
        assert ld == f"{cxx} -shared" and cc != cxx
        for script, mode in ((cc, "cc"), (cxx, "c++")):
            text = open(script).read()
            assert os.access(script, os.X_OK) and f"mode={mode}\n" in text and f'"{sys.executable}" -m ziglang' in text
    assert os.environ["CC"] == "my-cc" and "CXX" not in os.environ and os.environ.get("LDSHARED") is None


@pytest.mark.skipif(not compiled._zig_available(), reason="the ziglang package is not installed")
def test_zig_builds_the_module_where_there_is_no_c_compiler(tmp_path, monkeypatch):
    """End to end, where the ziglang package is installed (not by make: ~100 MB; measured by
    hand with ziglang 0.17.1: built, loaded, runs bit-identical to the gcc-built module)."""
    monkeypatch.setattr(compiled, "_has_compiler", lambda: False)
    path, _ = compiled.build(tmp_path, force=True)
    assert compiled.verify(path) is None


def test_the_module_name_follows_the_sources_numba_and_the_cpu(monkeypatch):
    """A change to any source the module is built from, to numba's version or to the CPU
    names another module (so a stale build, or one for another machine, is never loaded)."""
    name = compiled.module_name()
    assert name == compiled._PREFIX + compiled.source_hash() and len(name) == len(compiled._PREFIX) + 16
    digest = compiled.source_hash()
    real = compiled.Path.read_bytes
    for source in ("dynamics.py", "hinf_filter.py", "laws.py", "newton_kleinman.py", "jit.py", "compiled.py"):
        with monkeypatch.context() as m:
            m.setattr(compiled.Path, "read_bytes",
                      lambda self, s=source: real(self) + (b"#" if self.name == s else b""))
            assert compiled.source_hash() != digest, source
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
    assert "cannot be created" in bad.err and "file/sub" in bad.err
