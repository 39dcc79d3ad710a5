"""Which path the filter and the controllers compute with: the compiled kernels
(:mod:`scara_drake.kernels`, numba) or the numpy reference.

The kernels are the default when numba imports or their ahead-of-time compiled module is
built (:mod:`scara_drake.compiled`, which then runs them). ``kernels=False`` on a system, or
the environment variable ``SCARA_DRAKE_KERNELS=0`` (read when a system is built), selects the
numpy path; ``kernels=True`` insists on the kernels; ``SCARA_DRAKE_KERNELS=jit`` on numba's
JIT ones. This module is light (no numba import unless asked), so the CLI's start-up does not
pay for it.
"""

from __future__ import annotations

import importlib.util
import os

from scara_drake.errors import ConfigError

#: the environment variable: 0/false/no/off selects the numpy path, 1/true/yes/on or unset the
#: kernels; ``jit`` or ``compiled`` also say which kernels (:func:`scara_drake.compiled.hot_path`)
ENV = "SCARA_DRAKE_KERNELS"
OFF = ("0", "false", "no", "off")
ON = ("1", "true", "yes", "on")


def env_option() -> str:
    """The value of :data:`ENV`, stripped and lower-cased ("" when unset)."""
    return os.environ.get(ENV, "").strip().lower()


def numba_available() -> bool:
    return importlib.util.find_spec("numba") is not None


def kernels_available() -> bool:
    """numba is installed, or the compiled module of the kernels is built."""
    if numba_available():
        return True
    from scara_drake.compiled import load

    return load() is not None


def use_kernels(option=None) -> bool:
    """True when a system built now should use the kernels: ``option`` if given (True without
    numba or the compiled module is an error), else the environment variable, else whether
    the kernels are available."""
    if option is not None:
        if option and not kernels_available():
            raise ConfigError("kernels=True: numba is not installed (pip install numba) and the kernels "
                              "are not compiled")
        return bool(option)
    if env_option() in OFF:
        return False
    return kernels_available()
