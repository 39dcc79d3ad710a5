"""Which path the filter and the controllers compute with: the compiled kernels
(:mod:`scara_drake.kernels`, numba) or the numpy reference.

The kernels are the default when numba imports. ``kernels=False`` on a system, or the
environment variable ``SCARA_DRAKE_KERNELS=0`` (read when a system is built), selects the
numpy path; ``kernels=True`` insists on the kernels. This module is light (no numba import
unless asked), so the CLI's start-up does not pay for it.
"""

from __future__ import annotations

import importlib.util
import os

from scara_drake.errors import ConfigError

#: the environment variable: 0/false/no/off selects the numpy path
ENV = "SCARA_DRAKE_KERNELS"
_OFF = ("0", "false", "no", "off")


def numba_available() -> bool:
    return importlib.util.find_spec("numba") is not None


def use_kernels(option=None) -> bool:
    """True when a system built now should use the kernels: ``option`` if given (True without
    numba is an error), else the environment variable, else whether numba is installed."""
    if option is not None:
        if option and not numba_available():
            raise ConfigError("kernels=True: numba is not installed (pip install numba)")
        return bool(option)
    if os.environ.get(ENV, "").strip().lower() in _OFF:
        return False
    return numba_available()
