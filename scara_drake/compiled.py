"""The per-sample kernels compiled ahead of time: a C extension that needs no numba to run.

The filter and the controllers call four kernels of :mod:`scara_drake.kernels` at every
sample (:data:`HOT_PATH`). ``scara-drake build-kernels`` (``make`` runs it) compiles them with
``numba.pycc`` into one extension module; a process that finds it imports neither numba nor
LLVM, which is ~120 MiB less memory (a 120 s ``simulate`` with figures: measured in
docs/DEVELOPERS.md "Speed and memory"), and the calls skip numba's dispatch. The machine code
is numba's, so the results are bit-identical to the JIT kernels (tests/test_compiled.py).

The module's name carries a hash of the kernels' source, this file and the numpy and Python
versions (:func:`module_name`): a module built from other sources is never loaded, and a
stale one is simply not found; the JIT kernels are used then. ``SCARA_DRAKE_KERNELS=jit``
insists on the JIT kernels.

The compiled entry points check nothing (numba's AOT wrappers take any buffer as declared):
they are called only by the systems, with the float64 C-contiguous 1-D arrays the
signatures below declare (tests/test_compiled.py runs the loops with checking wrappers).
"""

from __future__ import annotations

import hashlib
import importlib.machinery
import importlib.util
import os
import sys
import sysconfig
import tempfile
import time
import types
import warnings
from pathlib import Path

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


def module_name() -> str:
    """``scara_kernels_<hash>``: sha256 of the sources the module is built from, numpy's and
    Python's versions."""
    import numpy

    h = hashlib.sha256()
    here = Path(__file__).parent
    for name in _SOURCES:
        h.update((here / name).read_bytes())
    h.update(f"numpy {numpy.__version__} python {sys.version}".encode())
    return _PREFIX + h.hexdigest()[:16]


def directory() -> Path:
    """Where the module is built and looked for: ``$SCARA_DRAKE_COMPILED_DIR``, else the
    package's ``__pycache__`` when writable (numba keeps its cache there too), else
    ``~/.cache/scara_drake``."""
    if os.environ.get(DIR_ENV):
        return Path(os.environ[DIR_ENV]).expanduser()
    cache = Path(__file__).parent / "__pycache__"
    if os.access(cache if cache.exists() else cache.parent, os.W_OK):
        return cache
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "scara_drake"


def module_path(folder=None) -> Path:
    return Path(folder or directory()) / (module_name() + sysconfig.get_config_var("EXT_SUFFIX"))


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
        option = os.environ.get("SCARA_DRAKE_KERNELS", "").strip().lower()
    if option not in ("", "jit", "compiled", "1", "true", "yes", "on", "0", "false", "no", "off"):
        raise ConfigError(f"SCARA_DRAKE_KERNELS={option!r}: one of 0, 1, 'jit', 'compiled' (unset: compiled "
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
        from numba.pycc import CC

        from scara_drake import kernels
        from scara_drake.jit import activate

        activate(vars(kernels))
        with tempfile.TemporaryDirectory(dir=folder, prefix=".build-") as tmp:
            cc = CC(module_name())
            cc.output_dir = tmp
            cc.target_cpu = "host"  # the machine that builds is the machine that runs
            cc.verbose = False
            for name, signature in HOT_PATH.items():
                cc.export(name, signature)(getattr(kernels, name).py_func)
            try:
                cc.compile()
            except Exception as exc:  # distutils' CompileError/LinkError: no compiler, ...
                raise ConfigError(f"build-kernels: compiling failed ({type(exc).__name__}: {exc}); it needs a "
                                  "C compiler (Debian: gcc) and the Python headers (python3-dev)") from None
            os.replace(Path(tmp) / path.name, path)
    for old in folder.glob(_PREFIX + "*" + sysconfig.get_config_var("EXT_SUFFIX")):
        if old != path:
            old.unlink(missing_ok=True)
    _loaded.pop(path, None)
    return path, time.perf_counter() - t0
