"""Output paths and atomic result files.

* Every file is written to a temporary file in the same folder, then renamed: a reader (or an
  interrupted run) never sees a half-written file, and a failed write (a full disk) leaves
  neither a temporary file nor a damaged result.
* Only regular files are ever replaced: an output name that is a folder, a device node
  (``/dev/null``), a pipe or a socket is refused before anything is written; a symbolic link
  to a regular file is written through (the link stays).
* Output paths are checked *before* the work (:func:`check_output_dir`,
  :func:`check_output_file`), so a two-hour sweep does not fail on its last file.
* The folders this process creates are remembered: :func:`remove_created_dirs` removes those
  still empty after a failed command, so a refused run leaves nothing behind.
"""

from __future__ import annotations

import errno
import io
import json
import os
import secrets
import stat
from pathlib import Path

from scara_drake.errors import ConfigError, ScaraError


class OutputError(ScaraError):
    """An output path that cannot take a file (a folder, a device node, an empty name...)."""


#: folders created by :func:`ensure_writable_dir` in this process, in creation order
_CREATED: list[Path] = []


def _as_path(path, what: str) -> Path:
    if path is None or (isinstance(path, str) and not path.strip()):
        raise ConfigError(f"{what} {path!r}: give a name (an empty name would write into the current folder)")
    return Path(path)


def _nearest_existing(path: Path) -> Path:
    probe = path.absolute()
    while not os.path.lexists(probe):
        if probe.parent == probe:
            break
        probe = probe.parent
    return probe


def check_output_dir(path, what: str = "output directory") -> Path:
    """``path`` can be (or already is) a writable folder: checked without creating anything."""
    path = _as_path(path, what)
    if path.exists():
        if not path.is_dir():
            raise OutputError(f"{what} {path} exists and is not a directory")
        if not os.access(path, os.W_OK | os.X_OK):
            raise PermissionError(f"{what} {path} is not writable")
        return path
    anchor = _nearest_existing(path)
    if not anchor.is_dir():
        raise PermissionError(f"{what} {path} cannot be created: {anchor} is not a directory")
    if not os.access(anchor, os.W_OK | os.X_OK):
        raise PermissionError(f"{what} {path} cannot be created: {anchor} is not writable")
    return path


def _regular_target(path: Path) -> Path:
    """The file a write to ``path`` replaces: ``path``, or the regular file a symbolic link
    points to. Raises OutputError for anything that is not (or would not be) a regular file."""
    if path.is_symlink():
        resolved = path.resolve()
        if resolved.exists() and not resolved.is_file():
            raise OutputError(f"output file {path} is a link to {resolved}, which is not a regular file: "
                              "refusing to replace it")
        return resolved
    try:
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        return path
    if stat.S_ISDIR(mode):
        raise OutputError(f"output file {path} is a directory: remove it or choose another name")
    if not stat.S_ISREG(mode):
        raise OutputError(f"output file {path} is not a regular file (a device, a pipe or a socket): "
                          "refusing to replace it")
    return path


def check_output_file(path, what: str = "output file") -> Path:
    """``path`` can take a file: its folder can be created or written, and ``path`` is absent
    or a regular file (or a link to one). Creates nothing."""
    path = _as_path(path, what)
    target = _regular_target(path)
    check_output_dir(target.parent, "the folder of " + str(path))
    if target.exists() and not os.access(target, os.W_OK) and not os.access(target.parent, os.W_OK):
        raise PermissionError(f"{what} {path} is not writable")
    return path


def ensure_writable_dir(path) -> Path:
    """Create ``path`` if needed (remembered for :func:`remove_created_dirs`) and check that
    files can be written in it."""
    path = check_output_dir(path)
    missing = []
    probe = path.absolute()
    while not os.path.lexists(probe) and probe.parent != probe:
        missing.append(probe)
        probe = probe.parent
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise PermissionError(f"output directory {path} cannot be created: {err.strerror}") from None
    _CREATED.extend(reversed(missing))
    if not path.is_dir():
        raise OutputError(f"output path {path} is not a directory")
    if not os.access(path, os.W_OK | os.X_OK):
        raise PermissionError(f"output directory {path} is not writable")
    return path


def created_dirs() -> list[Path]:
    """The folders this process created, in creation order."""
    return list(_CREATED)


def remove_created_dirs() -> list[Path]:
    """Remove the folders this process created that are still empty (deepest first): what a
    failed command calls so that a refused run leaves no empty output folder. Returns them."""
    removed = []
    for path in sorted(set(_CREATED), key=lambda p: len(p.parts), reverse=True):
        try:
            path.rmdir()  # only an empty folder: results and caches stay
        except OSError:
            continue
        removed.append(path)
    _CREATED.clear()
    return removed


def forget_created_dirs() -> None:
    """After a successful command: its folders are results, not debris."""
    _CREATED.clear()


def atomic_write_bytes(path, data: bytes) -> Path:
    path = _as_path(path, "output file")
    target = _regular_target(path)
    fd = None
    tmp = None
    try:
        # named before it exists (mkstemp returns the name only after creating the file, so an
        # interrupt in between left it behind): whatever interrupts, the finally removes it
        while True:
            tmp = str(target.parent / f".{target.name}.{secrets.token_hex(6)}.tmp")
            try:
                fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
                break
            except FileExistsError:
                tmp = None  # another writer's: not ours to remove
        with os.fdopen(fd, "wb") as fh:
            fd = None
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, 0o644)  # created 0600 (as mkstemp does); results are meant to be shared
        os.replace(tmp, target)
        tmp = None
    except OSError as err:
        if err.filename is None:  # a full disk says "No space left on device": name the file
            raise type(err)(err.errno, err.strerror or str(err), str(path)) from None
        raise
    finally:
        if fd is not None:
            os.close(fd)
        if tmp is not None and os.path.exists(tmp):
            os.unlink(tmp)
    return path


def atomic_write_text(path, text: str) -> Path:
    return atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path, data) -> Path:
    return atomic_write_text(path, json.dumps(data, indent=2, sort_keys=True) + "\n")


def atomic_savez(path, **arrays) -> Path:
    import numpy as np  # here: the command line imports this module at start-up

    buffer = io.BytesIO()
    np.savez_compressed(buffer, **arrays)
    return atomic_write_bytes(path, buffer.getvalue())


def atomic_savefig(fig, path, **kwargs) -> Path:
    """``fig.savefig`` through :func:`atomic_write_bytes` (the format from the suffix): two
    runs writing one folder never share a temporary name."""
    path = Path(path)
    buffer = io.BytesIO()
    fig.savefig(buffer, format=path.suffix.lstrip(".") or "png", **kwargs)
    return atomic_write_bytes(path, buffer.getvalue())


def describe_os_error(err: OSError) -> str:
    """One line for an OS error: the file and the reason (``metrics.json: No space left on
    device``), not ``[Errno 28] ...``."""
    reason = err.strerror or str(err)
    if err.errno == errno.ENOSPC:
        reason = "No space left on device (nothing was written; free space and rerun)"
    if err.filename is not None:
        return f"{err.filename}: {reason}"
    return reason if err.strerror else str(err)
