"""Text encoding under an ASCII locale (``LANG=C``, ``LC_ALL=C`` with ``PYTHONUTF8=0``, or a
Latin-1 locale).

pydrake's ``__init__`` reads a UTF-8 Python file of its own with ``open()`` and no encoding,
which decodes it with the locale's codec: under an ASCII locale ``import pydrake`` fails with
"ImportError: initialization failed" (a UnicodeDecodeError inside). :func:`ensure_utf8`, run
when :mod:`scara_drake` is imported, switches the process's ``LC_CTYPE`` to a UTF-8 locale
(C.UTF-8, which glibc always has, or another) when the current one is not UTF-8, so files
opened without an encoding are UTF-8 and pydrake imports; the standard streams keep their
encoding but replace what they cannot show instead of failing. Where no UTF-8 locale exists,
:data:`PROBLEM` says so and the command line prints it as one line.
"""

from __future__ import annotations

import codecs
import locale
import sys

_CANDIDATES = ("C.UTF-8", "C.utf8", "en_US.UTF-8", "en_US.utf8", "UTF-8")

#: why pydrake cannot be imported in this locale (None when it can)
PROBLEM: str | None = None


def _is_utf8(name: str | None) -> bool:
    try:
        return codecs.lookup(name or "ascii").name == "utf-8"
    except LookupError:
        return False


def ensure_utf8() -> None:
    """Make ``open()``'s default encoding UTF-8 in this process if the locale's is not."""
    global PROBLEM
    if sys.flags.utf8_mode or _is_utf8(locale.getpreferredencoding(False)):
        return
    for name in _CANDIDATES:
        try:
            locale.setlocale(locale.LC_CTYPE, name)
        except locale.Error:
            continue
        if _is_utf8(locale.getpreferredencoding(False)):
            break
    else:
        PROBLEM = (f"the locale's text encoding is {locale.getpreferredencoding(False)} and this system has no "
                   "UTF-8 locale, so pydrake cannot start: run with PYTHONUTF8=1 (or LC_ALL=C.UTF-8)")
    for stream in (sys.stdout, sys.stderr):
        try:
            if not _is_utf8(getattr(stream, "encoding", None)):
                stream.reconfigure(errors="replace")
        except (AttributeError, ValueError):
            pass
