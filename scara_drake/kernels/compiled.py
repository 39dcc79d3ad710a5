"""The kernels, compiled once: :func:`kernels` is what every caller of the per-sample
arithmetic uses.

The kernels (:mod:`scara_drake.kernels.dynamics`, :mod:`scara_drake.kernels.newton_kleinman`,
:mod:`scara_drake.kernels.hinf_filter`, :mod:`scara_drake.kernels.laws`) are one implementation, compiled by
numba in one of two ways, with the same machine code:

* **ahead of time** (the default): the entry points of :data:`ENTRY_POINTS` in one C
  extension module built with ``numba.pycc`` on first use (``scara-drake build-kernels``, or
  ``make``, does it beforehand) and cached. A process that loads it imports neither numba nor
  LLVM (~120 MiB less memory) and skips numba's dispatch.
* **just in time**: numba's dispatchers (:mod:`scara_drake.base.jit`), when the module cannot be
  built (no C compiler or Python headers) or ``SCARA_DRAKE_AOT=0``; numba compiles them on
  first use and caches them on disk. Without a C compiler on PATH but with the ziglang
  package (:data:`COMPILER_EXTRA`), zig's compiler builds the module (:func:`_compiler_env`).

The module's name carries a hash of the kernels' sources, this file, the numba, numpy and
Python versions and the CPU (it is built for the host): a module of other sources, another
numba or another CPU is never loaded. A module is loaded only if its bytes match the digest
written beside it when it was built (a truncated or corrupted file would crash the process
as it is mapped): otherwise it is rebuilt.

``numba.pycc`` is pending deprecation since numba 0.57 ("replacement technology is being
developed"), so numba is pinned to the tested range in pyproject.toml. Without pycc the JIT
path above is the same code: only the first start is slower and the memory higher; the build
here is the one function to port to numba's replacement (docs/ARCHITECTURE.md).

The compiled entry points check no argument (numba's AOT wrappers read any buffer as
declared): only the package's systems call them, with C-contiguous float64 arrays.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import importlib.machinery
import importlib.metadata
import importlib.util
import os
import platform
import shlex
import shutil
import subprocess
import sys
import sysconfig
import tempfile
import time
import types
import warnings
from pathlib import Path

from scara_drake.base.errors import ConfigError
from scara_drake.base.jit import activate, source_files, user_cache
from scara_drake.kernels import dynamics, hinf_filter, laws, newton_kleinman

_1, _2, _3 = "f8[::1]", "f8[:, ::1]", "f8[:, :, ::1]"
#: name -> (module, numba signature) of everything called from Python (the function of that
#: name in the module; ``kf_step`` is :func:`scara_drake.kernels.hinf_filter.step`)
ENTRY_POINTS = {
    "kf_step": (hinf_filter, f"void({', '.join([_1] * 5)})"),
    "hinf_step": (laws, f"i8({', '.join([_1] * 10)})"),
    "hinf_output": (laws, f"void({', '.join([_1] * 9)})"),
    "acceleration_law_step": (laws, f"void({', '.join([_1] * 9)})"),
    "acceleration_law_into": (laws, f"void({', '.join([_1] * 6)})"),
    "midpoint_into": (laws, f"void({', '.join([_1] * 8)})"),
    "guard_into": (laws, f"void({', '.join([_1] * 7)})"),
    "riccati_warm": (newton_kleinman, f"i8({', '.join([_2] * 6)}, {_1}, {_2}, {_2})"),
    "mass_matrix_many": (dynamics, f"void({_2}, {_1}, {_3})"),
    "mass_matrix_inverse_many": (dynamics, f"void({_2}, {_1}, {_3})"),
    "bias_many": (dynamics, f"void({_2}, {_2}, {_1}, f8, {_2})"),
    "inverse_dynamics_many": (dynamics, f"void({_2}, {_2}, {_2}, {_1}, f8, {_2})"),
    "xdot_many": (dynamics, f"void({_2}, {_2}, {_1}, f8, {_2})"),
    "jacobians_many": (dynamics, f"void({_2}, {_2}, {_1}, f8, {_3}, {_3})"),
    "regressor_many": (dynamics, f"void({_2}, {_2}, {_2}, f8, {_3})"),
    "plausible_many": (dynamics, f"void({_2}, {_1})"),
}
#: set to 0 to run numba's JIT dispatchers instead of building the module
AOT_ENV = "SCARA_DRAKE_AOT"
#: the folder of the compiled module (default: see directory())
DIR_ENV = "SCARA_DRAKE_COMPILED_DIR"
_PREFIX = "scara_kernels_"
#: what a first build takes when this folder has none recorded (measured: `scara-drake
#: build-kernels` from a fresh clone, AMD EPYC, 2 cores, numba 0.68: 50-60 s idle, ~110 s with
#: the other core busy): said before it starts; each build records its own time beside the
#: modules (:data:`BUILD_TIME_FILE`), and the next estimate is that time on the same CPU
BUILD_ESTIMATE_S = 60
BUILD_TIME_FILE = "last_build_s.json"


def _cpu() -> str:
    """The CPU the code is built for: the machine and its feature flags (Linux), no llvmlite."""
    try:
        with open("/proc/cpuinfo") as f:
            flags = next((line for line in f if line.startswith("flags")), "")
    except OSError:
        flags = ""
    return f"{platform.machine()} {platform.processor()} {flags.strip()}"


def source_hash() -> str:
    """sha256 (16 hex digits) of the kernels' sources, this file, the numba, numpy and Python
    versions and the CPU."""
    import numpy

    try:
        numba_version = importlib.metadata.version("numba")
    except importlib.metadata.PackageNotFoundError:
        numba_version = "none"
    h = hashlib.sha256()
    for path in [*source_files(), Path(__file__)]:
        h.update(path.read_bytes())
    h.update(f"numba {numba_version} numpy {numpy.__version__} python {sys.version} cpu {_cpu()}".encode())
    return h.hexdigest()[:16]


@functools.lru_cache(maxsize=None)
def module_name() -> str:
    """``scara_kernels_<source_hash()>``, once per process."""
    return _PREFIX + source_hash()


def directory() -> Path:
    """Where the module is built: ``$SCARA_DRAKE_COMPILED_DIR``, else the package's
    ``__pycache__`` when writable, else ``~/.cache/scara_drake``, else the system's temporary
    folder (a read-only install and home)."""
    for folder in search_path():
        probe = folder if folder.exists() else folder.parent
        if os.access(probe, os.W_OK) or (not folder.exists() and _creatable(folder)):
            return folder
    return search_path()[-1]


def _creatable(folder: Path) -> bool:
    try:
        folder.mkdir(parents=True, exist_ok=True)
        return os.access(folder, os.W_OK)
    except OSError:
        return False


def search_path() -> list:
    """Where the module is looked for, in order: ``$SCARA_DRAKE_COMPILED_DIR`` alone when set,
    else the package's ``__pycache__`` (built there by whoever could write it, e.g. root in an
    image), ``~/.cache/scara_drake`` and the temporary folder."""
    if os.environ.get(DIR_ENV):
        return [Path(os.environ[DIR_ENV]).expanduser()]
    return [Path(__file__).parents[1] / "__pycache__", user_cache(),
            Path(tempfile.gettempdir()) / f"scara_drake-{os.getuid()}"]


def module_path(folder=None) -> Path:
    """The module's file in ``folder``; without one, the first of :func:`search_path` that has
    it, else where :func:`build` writes it."""
    name = module_name() + sysconfig.get_config_var("EXT_SUFFIX")
    if folder is not None:
        return Path(folder) / name
    for candidate in search_path():
        if (candidate / name).is_file():
            return candidate / name
    return directory() / name


def _digest_path(path: Path) -> Path:
    return path.with_name(path.name + ".sha256")


def _digest(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def verify(path: Path) -> str | None:
    """None when ``path`` is a module this file built, whole; else why not (a truncated or
    altered file is never mapped: that would crash the process with SIGBUS or SIGSEGV)."""
    digest = _digest_path(path)
    if not path.is_file():
        return "missing"
    if not digest.is_file():
        return "no digest beside it (not built by scara_drake, or the build was interrupted)"
    try:
        expected = digest.read_text(encoding="ascii").split()[0]
        actual = _digest(path)
    except (OSError, UnicodeDecodeError, IndexError) as exc:
        return f"unreadable ({exc})"
    return None if actual == expected else f"its bytes do not match its digest (sha256 {actual[:12]}...)"


_loaded: dict = {}


def load(folder=None, *, quiet: bool = False):
    """The compiled module of the current sources, verified, or None (a module that fails its
    check is reported and not loaded)."""
    path = module_path(folder)
    if path in _loaded:
        return _loaded[path]
    module, problem = None, verify(path)
    if problem is None:
        try:
            loader = importlib.machinery.ExtensionFileLoader(path.name.split(".")[0], str(path))
            spec = importlib.util.spec_from_file_location(loader.name, path, loader=loader)
            module = importlib.util.module_from_spec(spec)
            loader.exec_module(module)
        except ImportError as exc:
            problem, module = f"does not import ({exc})", None
    if problem is not None and problem != "missing" and not quiet:
        print(f"scara_drake: the compiled kernels {path} are not used: {problem}", file=sys.stderr)
    _loaded[path] = module
    return module


def _function(name: str):
    module = ENTRY_POINTS[name][0]
    return getattr(module, "step" if name == "kf_step" else name)


def _jit_namespace() -> types.SimpleNamespace:
    activate()
    return types.SimpleNamespace(origin="jit (numba)", **{name: _function(name) for name in ENTRY_POINTS})


@functools.lru_cache(maxsize=1)
def kernels() -> types.SimpleNamespace:
    """The entry points (:data:`ENTRY_POINTS`) with ``origin``: the compiled module's, built
    now if it is missing (once, saying so on standard error with the time it takes), else
    numba's JIT dispatchers when the module cannot be built or ``SCARA_DRAKE_AOT=0``."""
    if os.environ.get(AOT_ENV, "1").strip().lower() in ("0", "false", "no", "off"):
        return _jit_namespace()
    module = load()
    if module is None:
        try:
            build_in_subprocess()
            _loaded.pop(module_path(), None)
            module = load()
        except ConfigError as exc:
            print(f"scara_drake: {exc}; using numba's JIT kernels instead (compiled on first use, "
                  "then cached; ~120 MiB more memory)", file=sys.stderr)
    if module is None:
        return _jit_namespace()
    return types.SimpleNamespace(origin=f"compiled ({module.__file__})",
                                 **{name: getattr(module, name) for name in ENTRY_POINTS})


@contextlib.contextmanager
def _build_lock(folder: Path):
    """One build at a time per folder (the workers of a sweep start together)."""
    import fcntl

    folder.mkdir(parents=True, exist_ok=True)
    with open(folder / ".build.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


def build_in_subprocess(folder=None) -> Path:
    """Build the module in a child process (so that this one never loads numba), saying so
    first; under a lock, so that processes starting together build it once. Raises ConfigError
    with the child's last line when it cannot be built."""
    folder = Path(folder or directory())
    path = module_path(folder)
    try:
        lock = _build_lock(folder)
        lock.__enter__()
    except OSError as exc:
        raise ConfigError(f"cannot build the kernels in {folder}: {exc.strerror}") from None
    try:
        if verify(path) is None:  # another process built it while this one waited
            return path
        print(f"scara_drake: compiling the per-sample kernels once, about {build_estimate_s(folder):.0f} s "
              f"(cached in {folder}; `scara-drake build-kernels` does it beforehand)", file=sys.stderr, flush=True)
        t0 = time.perf_counter()
        child = _build_child(folder)
        if child.returncode != 0 or verify(path) is not None:
            lines = (child.stderr or child.stdout or "no output").strip().splitlines()
            raise ConfigError(f"the kernels could not be compiled ahead of time ({lines[-1] if lines else '?'})")
        print(f"scara_drake: kernels compiled in {time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)
        return path
    finally:
        lock.__exit__(None, None, None)


def build_estimate_s(folder=None) -> float:
    """What the next build should take: the last build's time in ``folder`` on this CPU, else
    :data:`BUILD_ESTIMATE_S`."""
    import json

    try:
        last = json.loads((Path(folder or directory()) / BUILD_TIME_FILE).read_text(encoding="utf-8"))
        if last.get("cpu") == _cpu() and 0 < float(last["seconds"]) < 3600:
            return float(last["seconds"])
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        pass  # none recorded, or not readable: the stated default
    return float(BUILD_ESTIMATE_S)


def _record_build_time(folder: Path, seconds: float) -> None:
    import json

    with contextlib.suppress(OSError):  # only an estimate: a read-only folder keeps the default
        tmp = folder / f".{BUILD_TIME_FILE}.{os.getpid()}"
        tmp.write_text(json.dumps({"seconds": round(seconds, 1), "cpu": _cpu()}), encoding="utf-8")
        os.replace(tmp, folder / BUILD_TIME_FILE)


def _build_child(folder: Path) -> subprocess.CompletedProcess:
    """``scara-drake build-kernels --dir folder`` in a child process."""
    return subprocess.run([sys.executable, "-m", "scara_drake", "build-kernels", "--dir", str(folder)],
                          capture_output=True, text=True)


#: the optional extra that brings a C compiler (the ziglang package: zig's clang and lld)
COMPILER_EXTRA = "pip install 'scara_drake[compiler]'"
_ZIG_CC = """#!/bin/sh
# zig's compiler as distutils' CC: C++ for C++ sources (numba's runtime, nrt.cpp)
mode={mode}
for arg in "$@"; do case "$arg" in *.cpp|*.cc|*.cxx) mode=c++;; esac; done
exec "{python}" -m ziglang "$mode" "$@"
"""


def _cc_command() -> str:
    """The C compiler distutils will call: $CC, else the one Python was built with."""
    return os.environ.get("CC") or sysconfig.get_config_var("CC") or "cc"


def _has_compiler() -> bool:
    """:func:`_cc_command` is on PATH."""
    words = shlex.split(_cc_command())
    return bool(words) and shutil.which(words[0]) is not None


def _zig_available() -> bool:
    """The ziglang package (:data:`COMPILER_EXTRA`) is installed."""
    return importlib.util.find_spec("ziglang") is not None


@contextlib.contextmanager
def _compiler_env(folder: Path):
    """Without a C compiler but with the ziglang package (:data:`COMPILER_EXTRA`), distutils'
    CC, CXX and LDSHARED are zig's (two small scripts in ``folder``; a C++ link, for numba's
    runtime); otherwise nothing changes. Measured: zig 0.17.1 builds the module in 51.5 s
    (gcc: 27-42 s), and its runs are bit-identical to the gcc-built module's."""
    if _has_compiler() or not _zig_available():
        yield None
        return
    scripts = {}
    for mode in ("cc", "c++"):
        script = folder / f"zig-{mode}"
        script.write_text(_ZIG_CC.format(mode=mode, python=sys.executable), encoding="utf-8")
        script.chmod(0o755)
        scripts[mode] = str(script)
    saved = {key: os.environ.get(key) for key in ("CC", "CXX", "LDSHARED")}
    os.environ.update(CC=scripts["cc"], CXX=scripts["c++"], LDSHARED=f"{scripts['c++']} -shared")
    try:
        yield "zig"
    finally:
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value


def build(folder=None, force: bool = False) -> tuple[Path, float]:
    """Compile :data:`ENTRY_POINTS` with ``numba.pycc`` into :func:`module_path` (a temporary
    folder, then a rename; its digest written beside it last) and remove the modules of older
    sources there. Returns (path, seconds); a verified module is kept unless ``force``. Needs
    numba, setuptools, a C compiler and the Python headers."""
    folder = Path(folder or directory())
    path = module_path(folder)
    if verify(path) is None and not force:
        return path, 0.0
    if not _creatable(folder):
        raise ConfigError(f"build-kernels: {folder} cannot be created or is not writable")
    include = Path(sysconfig.get_paths()["include"]) / "Python.h"
    if not include.is_file():
        raise ConfigError(f"build-kernels: the Python headers are missing ({include}; Debian: python3-dev)")
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # numba.pycc's pending-deprecation notice (numba is pinned)
        try:
            from numba.pycc import CC
        except ImportError as exc:  # numba, or setuptools (which pycc needs), missing
            raise ConfigError(f"build-kernels: {exc} (pip install numba setuptools)") from None
        activate()
        with tempfile.TemporaryDirectory(dir=folder, prefix=".build-") as tmp, _compiler_env(Path(tmp)) as via:
            if via is None and not _has_compiler():  # numba's own check raises a RuntimeError about conda
                raise ConfigError(f"build-kernels: no C compiler ({_cc_command()!r} is not on PATH): install one "
                                  f"(Debian: gcc), or {COMPILER_EXTRA} (zig's compiler, ~100 MB)")
            cc = CC(module_name())  # reads CC, CXX and LDSHARED here
            cc.output_dir = tmp
            cc.target_cpu = "host"  # built where it runs (the CPU is in the module's name)
            cc.verbose = False
            for name, (_, signature) in ENTRY_POINTS.items():
                cc.export(name, signature)(_entry_point(name, _function(name)))
            try:
                cc.compile()
            except Exception as exc:
                if not (isinstance(exc, OSError) or "distutils" in type(exc).__module__):
                    raise  # numba's typing or lowering: a bug in the kernels, with its traceback
                raise ConfigError(f"build-kernels: compiling failed ({type(exc).__name__}: {exc}); it needs a "
                                  "C compiler (Debian: gcc, or without one: " + COMPILER_EXTRA + ") and the "
                                  "Python headers (python3-dev)") from None
            built = Path(tmp) / path.name
            digest = _digest(built)
            _digest_path(path).unlink(missing_ok=True)  # no digest while the module is replaced
            os.replace(built, path)
            note = Path(tmp) / "digest"
            note.write_text(f"{digest}  {path.name}\n", encoding="ascii")
            os.replace(note, _digest_path(path))
    _remove_old_builds(folder, path)
    _loaded.pop(path, None)
    seconds = time.perf_counter() - t0
    _record_build_time(folder, seconds)
    return path, seconds


def _entry_point(name: str, dispatcher):
    """A function that calls ``dispatcher``, for pycc to export: pycc compiles what it exports
    with numba's "python" error model; the kernel is then a callee with its own options
    (jit.OPTIONS: ``error_model="numpy"``, as the JIT path)."""
    import inspect

    args = ", ".join(inspect.signature(dispatcher.py_func).parameters)
    namespace = {"_kernel": dispatcher}
    exec(f"def {name}({args}):\n    return _kernel({args})\n", namespace)  # noqa: S102 - our own names
    return namespace[name]


#: builds of other sources older than this are removed after a build (a folder shared by
#: several checkouts keeps each one's current module)
OLD_BUILD_S = 7 * 24 * 3600.0


def _remove_old_builds(folder: Path, keep: Path) -> None:
    now = time.time()
    for old in folder.glob(_PREFIX + "*" + sysconfig.get_config_var("EXT_SUFFIX")):
        try:
            if old != keep and now - old.stat().st_mtime > OLD_BUILD_S:
                old.unlink()
                _digest_path(old).unlink(missing_ok=True)
        except OSError:
            continue
