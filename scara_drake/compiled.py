"""The per-sample kernels compiled ahead of time: a C extension that needs no numba to run.

The filter and the controllers call four kernels of :mod:`scara_drake.kernels` at every
sample (:data:`HOT_PATH`). ``scara-drake build-kernels`` (``make`` runs it) compiles them with
``numba.pycc`` into one extension module; a process that finds it imports neither numba nor
LLVM, which is ~120 MiB less memory (a 120 s ``simulate`` with figures: measured in
docs/DEVELOPERS.md "Speed and memory"), and the calls skip numba's dispatch. The machine code
is numba's, so the results are bit-identical to the JIT kernels (tests/test_compiled.py).

The module's name carries a hash of the kernels' source, this file, the numba, numpy and
Python versions and the CPU (:func:`module_name`; the code is built for the host CPU): a
module built from other sources, by another numba or for another CPU is never loaded, and a
stale one is simply not found; the JIT kernels are used then. ``SCARA_DRAKE_KERNELS=jit``
insists on the JIT kernels.

The compiled entry points check nothing (numba's AOT wrappers take any buffer as declared):
they are called only by the systems, with the float64 C-contiguous 1-D arrays the
signatures below declare (tests/test_compiled.py runs the loops with checking wrappers).
"""

from __future__ import annotations

import functools
import hashlib
import importlib.machinery
import importlib.metadata
import importlib.util
import os
import platform
import sys
import sysconfig
import tempfile
import time
import types
import warnings
from pathlib import Path

from scara_drake import fastpath
from scara_drake.errors import ConfigError

_A = "f8[::1]"
#: the kernels the systems call per sample -> their numba signature (every argument a
#: float64 C-contiguous vector)
HOT_PATH = {
    "kf_step_into": f"void({', '.join([_A] * 5)})",
    "controller_step_inplace": f"i8({', '.join([_A] * 10)})",
    "controller_output_inplace": f"void({', '.join([_A] * 9)})",
    "acceleration_law_step": f"void({', '.join([_A] * 9)})",
}
#: the environment variable naming the folder of the compiled module (default: see directory())
DIR_ENV = "SCARA_DRAKE_COMPILED_DIR"
_PREFIX = "scara_kernels_"
_SOURCES = ("kernels.py", "jit.py", "compiled.py")


def _cpu() -> str:
    """The CPU the code is built for: the machine and its feature flags (Linux), no llvmlite."""
    try:
        with open("/proc/cpuinfo") as f:
            flags = next((line for line in f if line.startswith("flags")), "")
    except OSError:
        flags = ""
    return f"{platform.machine()} {platform.processor()} {flags.strip()}"


def source_hash() -> str:
    """sha256 (16 hex digits) of the sources the module is built from, the numba, numpy and
    Python versions and the CPU, read now."""
    import numpy

    try:
        numba_version = importlib.metadata.version("numba")
    except importlib.metadata.PackageNotFoundError:
        numba_version = "none"
    h = hashlib.sha256()
    here = Path(__file__).parent
    for name in _SOURCES:
        h.update((here / name).read_bytes())
    h.update(f"numba {numba_version} numpy {numpy.__version__} python {sys.version} cpu {_cpu()}".encode())
    return h.hexdigest()[:16]


@functools.lru_cache(maxsize=None)
def module_name() -> str:
    """``scara_kernels_<source_hash()>``, computed once per process (the sources this process
    imported)."""
    return _PREFIX + source_hash()


def _user_cache() -> Path:
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "scara_drake"


def directory() -> Path:
    """Where the module is built: ``$SCARA_DRAKE_COMPILED_DIR``, else the package's
    ``__pycache__`` when writable (numba keeps its cache there too), else
    ``~/.cache/scara_drake``."""
    if os.environ.get(DIR_ENV):
        return Path(os.environ[DIR_ENV]).expanduser()
    cache = Path(__file__).parent / "__pycache__"
    if os.access(cache if cache.exists() else cache.parent, os.W_OK):
        return cache
    return _user_cache()


def search_path() -> list:
    """Where the module is looked for: ``$SCARA_DRAKE_COMPILED_DIR`` alone when set, else the
    package's ``__pycache__`` (built there by whoever could write it, e.g. root in an image)
    and ``~/.cache/scara_drake``."""
    if os.environ.get(DIR_ENV):
        return [Path(os.environ[DIR_ENV]).expanduser()]
    return [Path(__file__).parent / "__pycache__", _user_cache()]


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


_loaded: dict = {}


def load(folder=None):
    """The compiled module built from the current sources, or None when there is none (or it
    does not import: then with a warning)."""
    path = module_path(folder)
    if path in _loaded:
        return _loaded[path]
    module = None
    if path.is_file():
        try:
            loader = importlib.machinery.ExtensionFileLoader(path.name.split(".")[0], str(path))
            spec = importlib.util.spec_from_file_location(loader.name, path, loader=loader)
            module = importlib.util.module_from_spec(spec)
            loader.exec_module(module)
        except ImportError as exc:
            warnings.warn(f"{path}: the compiled kernels do not import ({exc}); using numba's", stacklevel=2)
            module = None
    _loaded[path] = module
    return module


def hot_path(option: str | None = None):
    """The per-sample kernels (:data:`HOT_PATH`) as a namespace with ``origin``: the compiled
    module's when it is built for these sources, else numba's JIT dispatchers. ``option`` (or
    ``$SCARA_DRAKE_KERNELS``) ``"jit"`` insists on numba's, ``"compiled"`` on the module."""
    if option is None:
        # on/off values select between the kernels and numpy (fastpath.py); here they mean either
        option = fastpath.env_option()
    if option not in ("", "jit", "compiled", *fastpath.ON, *fastpath.OFF):
        raise ConfigError(f"{fastpath.ENV}={option!r}: one of 0, 1, 'jit', 'compiled' (unset: compiled "
                          "when built, else jit)")
    module = None if option == "jit" else load()
    if module is None and option == "compiled":
        raise ConfigError(f"kernels 'compiled': no module {module_path()} (run `scara-drake build-kernels`)")
    if module is not None:
        return types.SimpleNamespace(origin=f"compiled ({module.__file__})",
                                     **{name: getattr(module, name) for name in HOT_PATH})
    from scara_drake import kernels
    from scara_drake.jit import activate

    activate(vars(kernels))
    return types.SimpleNamespace(origin="jit (numba)", **{name: getattr(kernels, name) for name in HOT_PATH})


def build(folder=None, force: bool = False) -> tuple[Path, float]:
    """Compile :data:`HOT_PATH` with ``numba.pycc`` into :func:`module_path` (atomically: a
    temporary folder, then a rename) and remove the modules of older sources there. Returns
    (path, seconds); an up-to-date module is kept unless ``force``. Needs numba, a C
    compiler and the Python headers."""
    folder = Path(folder or directory())
    path = module_path(folder)
    if path.is_file() and not force:
        return path, 0.0
    if load() is not None and not force and folder == directory():
        return module_path(), 0.0  # up to date where it is looked for
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"build-kernels: cannot create {folder}: {exc.strerror}") from None
    if not os.access(folder, os.W_OK):
        raise ConfigError(f"build-kernels: {folder} is not writable")
    include = Path(sysconfig.get_paths()["include"]) / "Python.h"
    if not include.is_file():
        raise ConfigError(f"build-kernels: the Python headers are missing ({include}; Debian: python3-dev)")
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # numba.pycc's pending-deprecation notice
        try:
            from numba.pycc import CC
        except ImportError as exc:  # numba, or setuptools (which pycc needs), missing
            raise ConfigError(f"build-kernels: {exc} (pip install numba setuptools)") from None

        from scara_drake import kernels
        from scara_drake.jit import activate

        activate(vars(kernels))
        with tempfile.TemporaryDirectory(dir=folder, prefix=".build-") as tmp:
            cc = CC(module_name())
            cc.output_dir = tmp
            cc.target_cpu = "host"  # built where it runs (the CPU is in the module's name)
            cc.verbose = False
            for name, signature in HOT_PATH.items():
                cc.export(name, signature)(_entry_point(name, getattr(kernels, name)))
            try:
                cc.compile()
            except Exception as exc:
                if not (isinstance(exc, OSError) or "distutils" in type(exc).__module__):
                    raise  # numba's typing or lowering: a bug in the kernels, with its traceback
                raise ConfigError(f"build-kernels: compiling failed ({type(exc).__name__}: {exc}); it needs a "
                                  "C compiler (Debian: gcc) and the Python headers (python3-dev)") from None
            os.replace(Path(tmp) / path.name, path)
    _remove_old_builds(folder, path)
    _loaded.pop(path, None)
    return path, time.perf_counter() - t0


def _entry_point(name: str, dispatcher):
    """A function that calls ``dispatcher``, for pycc to export: pycc compiles what it exports
    with numba's default ("python") error model, the kernel itself is then compiled as a
    callee with its own options (kernels._JIT: ``error_model="numpy"``, as the JIT path)."""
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
        except OSError:
            continue
