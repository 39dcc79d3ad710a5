"""numba's ``njit``, imported on the first call of a kernel, not when the kernels are imported.

:mod:`scara_drake.kernels` decorates its functions with :func:`njit` from here. A decorated
function is a :class:`LazyKernel` until one of them is called (or a dispatcher attribute is
read, ``.signatures``, ``.stats``): then numba is imported, every kernel of the module becomes a
real numba dispatcher, and the module's globals are rebound to them, so a kernel that calls
another is compiled against the dispatcher, as with numba's own decorator.

Why: numba and its LLVM take ~120 MiB of a process (measured: ``import numba`` 65 MiB, the
first kernel loaded from numba's cache 58 MiB more). A process that runs the ahead-of-time
compiled kernels (:mod:`scara_drake.compiled`) still needs the kernels' constants, layouts and
Python-side helpers (``kf_config``, ``ControllerKernel``), and with this it gets them without
numba. numba's on-disk cache is unchanged: it is keyed by the same functions in the same file.
"""

from __future__ import annotations

import threading

_LOCK = threading.Lock()


class LazyKernel:
    """A function of a kernels module, compiled by numba on first use (see the module)."""

    def __init__(self, py_func, options: dict):
        self.py_func = py_func
        self.options = options
        self.dispatcher = None
        self.__name__ = py_func.__name__
        self.__qualname__ = py_func.__qualname__
        self.__doc__ = py_func.__doc__
        self.__module__ = py_func.__module__
        self.__wrapped__ = py_func

    def __call__(self, *args, **kwargs):
        if self.dispatcher is None:
            activate(self.py_func.__globals__)
        return self.dispatcher(*args, **kwargs)

    def __getattr__(self, name):  # dispatcher attributes (signatures, stats, ...): activate first
        if name.startswith("__"):
            raise AttributeError(name)
        activate(self.py_func.__globals__)
        return getattr(self.dispatcher, name)

    def __repr__(self) -> str:
        state = "compiled by numba" if self.dispatcher is not None else "numba not loaded yet"
        return f"<kernel {self.__qualname__} ({state})>"


def njit(**options):
    """Stands for ``numba.njit(**options)`` (keyword form only); see the module."""
    def decorate(py_func):
        return LazyKernel(py_func, options)
    return decorate


def activate(module_globals: dict):
    """Import numba, make every LazyKernel in ``module_globals`` a numba dispatcher (compiled,
    or loaded from numba's cache, on its first call as usual) and rebind the module's names to
    the dispatchers. Idempotent and thread-safe."""
    with _LOCK:
        lazy = {name: v for name, v in module_globals.items() if isinstance(v, LazyKernel)}
        if not lazy:  # already active
            return
        import numba

        # all dispatchers first, then the globals, then the LazyKernels' own references (which
        # a caller outside the lock reads): a kernel is never compiled against a LazyKernel
        made = {name: kernel.dispatcher or numba.njit(**kernel.options)(kernel.py_func)
                for name, kernel in lazy.items()}
        module_globals.update(made)
        for name, kernel in lazy.items():
            kernel.dispatcher = made[name]
