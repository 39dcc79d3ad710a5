"""``@njit``: numba's compiler, imported on the first call of a kernel, not at import.

The package's per-sample arithmetic (:data:`KERNEL_FILES`: the dynamics, the Riccati
equation's warm Newton-Kleinman, the filter's step, the control laws) is written once, in
plain numpy-style Python decorated with :func:`njit`. A decorated function is a
:class:`LazyKernel` until a kernel is called (or a dispatcher attribute read): then numba is
imported and every kernel of every module imported so far becomes a numba dispatcher at once
(:func:`activate`), so a kernel that calls another, in any module, is compiled against a
dispatcher (a module imports the modules whose kernels it calls).

Why lazy: numba and its LLVM take ~120 MiB of a process. A process that runs the kernels
compiled ahead of time (:mod:`scara_drake.kernels.compiled`) imports the modules for their Python
side (configurations, layouts) and never loads numba.

numba's on-disk cache is per source file and does not notice a change in another file that
a kernel calls, so the cache lives in a folder named by the hash of every kernel module's
source and numba's version (:func:`cache_dir`): any change to any of them starts a fresh
cache, nothing stale is ever loaded. With ``NUMBA_DISABLE_JIT=1`` the kernels run as plain
Python (slow, for debugging).
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import os
import threading
from pathlib import Path

#: the files of the package's kernels (their hash names numba's cache and the compiled module)
KERNEL_FILES = ("kernels/dynamics.py", "kernels/newton_kleinman.py", "kernels/hinf_filter.py", "kernels/laws.py",
                "base/jit.py")
#: numba's options for every kernel: cached, no GIL, numpy's error model (1/0 is inf, not an
#: exception: the filter and the controllers check finiteness themselves)
OPTIONS = dict(cache=True, nogil=True, error_model="numpy")

_LOCK = threading.Lock()
_HERE = Path(__file__).resolve().parents[1]
#: the globals of every module that defined a kernel (activate rebinds their names)
_SPACES: dict[int, dict] = {}


class LazyKernel:
    """A kernel, compiled by numba on first use (see the module)."""

    def __init__(self, py_func):
        _SPACES[id(py_func.__globals__)] = py_func.__globals__
        self.py_func = py_func
        self.dispatcher = None
        self.__name__ = py_func.__name__
        self.__qualname__ = py_func.__qualname__
        self.__doc__ = py_func.__doc__
        self.__module__ = py_func.__module__
        self.__wrapped__ = py_func

    def __call__(self, *args):
        if self.dispatcher is None:
            activate()
        return self.dispatcher(*args)

    def __getattr__(self, name):  # dispatcher attributes (signatures, stats, ...): activate first
        if name.startswith("__"):
            raise AttributeError(name)
        activate()
        return getattr(self.dispatcher, name)

    def __repr__(self) -> str:
        state = "compiled by numba" if self.dispatcher is not None else "numba not loaded yet"
        return f"<kernel {self.__qualname__} ({state})>"


def njit(py_func):
    """Stands for ``numba.njit(**OPTIONS)``; see the module."""
    return LazyKernel(py_func)


def source_files() -> list[Path]:
    """The source files of the kernels (:data:`KERNEL_FILES`)."""
    return [_HERE / name for name in KERNEL_FILES]


def source_hash(extra: str = "") -> str:
    """sha256 (16 hex digits) of the kernels' sources, numba's version and ``extra``."""
    try:
        numba_version = importlib.metadata.version("numba")
    except importlib.metadata.PackageNotFoundError:
        numba_version = "none"
    h = hashlib.sha256()
    for path in source_files():
        h.update(path.read_bytes())
    h.update(f"numba {numba_version} {extra}".encode())
    return h.hexdigest()[:16]


def user_cache() -> Path:
    """``$XDG_CACHE_HOME/scara_drake`` (default ``~/.cache/scara_drake``)."""
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "scara_drake"


def cache_dir() -> Path:
    """numba's cache for the current sources: ``<user cache>/numba/<source_hash>``."""
    return user_cache() / "numba" / source_hash()


def writable_cache_dir() -> Path | None:
    """:func:`cache_dir` if it can be created and written, else the same under the system's
    temporary folder (a read-only home), else None."""
    import tempfile

    for folder in (cache_dir(), Path(tempfile.gettempdir()) / f"scara_drake-{os.getuid()}" / "numba" / source_hash()):
        try:
            folder.mkdir(parents=True, exist_ok=True)
            if os.access(folder, os.W_OK):
                return folder
        except OSError:
            continue
    return None


def activate() -> None:
    """Import numba, make every kernel defined so far a numba dispatcher (compiled, or loaded
    from the cache, on its first call as usual) and rebind the names of the modules that hold
    them (imported kernels included) to the dispatchers. Idempotent and thread-safe."""
    with _LOCK:
        spaces = list(_SPACES.values())
        lazy = {id(v): v for space in spaces for v in space.values() if isinstance(v, LazyKernel)}
        if not lazy:
            return
        import numba

        options = dict(OPTIONS)
        folder = writable_cache_dir()
        if folder is None:  # a read-only home and /tmp: compile in every process
            options["cache"] = False
        else:
            numba.config.CACHE_DIR = str(folder)
        # every dispatcher first, then the names: no kernel is compiled against a LazyKernel
        for kernel in lazy.values():
            if kernel.dispatcher is None:
                kernel.dispatcher = numba.njit(**options)(kernel.py_func)
        for space in spaces:
            for name, value in list(space.items()):
                if isinstance(value, LazyKernel):
                    space[name] = value.dispatcher
