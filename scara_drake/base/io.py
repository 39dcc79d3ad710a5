"""Output paths, atomic result files, and results folders replaced whole.

* Every file is written to a temporary file in the same folder, then renamed: a reader (or an
  interrupted run) never sees a half-written file, and a failed write (a full disk) leaves
  neither a temporary file nor a damaged result. A file that is replaced keeps its mode (a
  0600 file stays 0600); a new one gets 0666 less the umask.
* Only regular files are ever replaced: an output name that is a folder, a device node
  (``/dev/null``), a pipe or a socket is refused before anything is written. A symbolic link
  the user names as an output file is written through (the link stays); a link *inside* a
  results folder or a cache is never followed (``follow_links=False``): it is replaced.
* **A results folder is replaced whole** (:func:`results_folder`): the command writes its
  files into a new temporary sibling of the folder (``.NAME.new-PID-XXXX``, created by this
  process: no link can be planted inside it), and only when every file is written is the
  sibling swapped with the folder in one rename (Linux ``renameat2(RENAME_EXCHANGE)``; two
  renames elsewhere). What the old folder holds beside the command's own outputs (a sweep's
  ``cache/``, the user's files) is moved into the new one first; the old run's outputs are
  dropped with it, so the folder never mixes two runs. A full disk, Ctrl-C, SIGTERM or
  SIGKILL during the write phase leaves the old results as they were (a killed run leaves its
  sibling, which the next run into that folder removes, moving back anything it carried).
  Writes under the folder made while its transaction is open go to the sibling.
* Output paths are checked *before* the work (:func:`check_output_dir`,
  :func:`check_output_file`), so a two-hour sweep does not fail on its last file.
* The folders this process creates are remembered: :func:`remove_created_dirs` removes those
  still empty after a failed command, so a refused run leaves nothing behind.
"""

from __future__ import annotations

import errno
import fnmatch
import json
import os
import secrets
import shutil
import stat
import threading
from contextlib import contextmanager
from pathlib import Path

from scara_drake.base.errors import ConfigError, ScaraError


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


def _regular_target(path: Path, follow_links: bool = True) -> Path:
    """The file a write to ``path`` replaces: ``path``, or (``follow_links``) the regular file
    a symbolic link points to. Raises OutputError for anything that is not (or would not be)
    a regular file. Without ``follow_links`` a link is itself replaced."""
    if path.is_symlink():
        if not follow_links:
            return path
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
    files can be written in it. Under an open :func:`results_folder`, the folder is made in
    its new sibling instead (``path`` is returned as given)."""
    staged = _staged(path)
    if staged is not None:
        staged.mkdir(parents=True, exist_ok=True)
        return Path(path)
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


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def atomic_write_bytes(path, data: bytes, follow_links: bool = True) -> Path:
    """Write ``data`` to ``path`` through a temporary file and a rename (see the module's
    docstring); returns ``path``. Under an open :func:`results_folder` the file goes to the
    folder's new sibling, never through a link."""
    return atomic_write_with(path, lambda fh: fh.write(data), follow_links)


def atomic_write_with(path, write, follow_links: bool = True) -> Path:
    """:func:`atomic_write_bytes` for a writer: ``write(fh)`` writes the content into the open
    temporary file (binary), so a large file is never held whole in memory (a 120 s run's
    result.npz took 20 MiB more at the process's peak through a buffer)."""
    path = _as_path(path, "output file")
    staged = _staged(path)
    if staged is not None:
        staged.parent.mkdir(parents=True, exist_ok=True)
        target = _regular_target(staged, follow_links=False)
    else:
        target = _regular_target(path, follow_links)
    mode = None
    for existing in (target, path) if staged is not None else (target,):  # staged: the file it replaces
        try:
            info = os.lstat(existing)
        except OSError:
            continue
        if stat.S_ISREG(info.st_mode):
            mode = stat.S_IMODE(info.st_mode)
            break
    if mode is None:
        mode = 0o666 & ~_umask()
    fd = None
    tmp = None
    try:
        # named before it exists (mkstemp returns the name only after creating the file, so an
        # interrupt in between left it behind): whatever interrupts, the finally removes it
        while True:
            tmp = str(target.parent / f".{target.name}.{secrets.token_hex(6)}.tmp")
            try:
                fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0), 0o600)
                break
            except FileExistsError:
                tmp = None  # another writer's: not ours to remove
        with os.fdopen(fd, "wb") as fh:
            fd = None
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, mode)  # created 0600 (as mkstemp does), then the replaced file's mode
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


def atomic_write_text(path, text: str, follow_links: bool = True) -> Path:
    return atomic_write_bytes(path, text.encode("utf-8"), follow_links)


def atomic_write_json(path, data, follow_links: bool = True) -> Path:
    return atomic_write_text(path, json.dumps(data, indent=2, sort_keys=True) + "\n", follow_links)


def atomic_savez(path, follow_links: bool = True, **arrays) -> Path:
    import numpy as np  # here: the command line imports this module at start-up

    return atomic_write_with(path, lambda fh: np.savez_compressed(fh, **arrays), follow_links)


def atomic_savefig(fig, path, **kwargs) -> Path:
    """``fig.savefig`` through :func:`atomic_write_bytes` (the format from the suffix): two
    runs writing one folder never share a temporary name."""
    path = Path(path)
    return atomic_write_with(path, lambda fh: fig.savefig(fh, format=path.suffix.lstrip(".") or "png", **kwargs))


def describe_os_error(err: OSError) -> str:
    """One line for an OS error: the file and the reason (``metrics.json: No space left on
    device``), not ``[Errno 28] ...``."""
    reason = err.strerror or str(err)
    if err.errno == errno.ENOSPC:
        reason = ("No space left on device (a results folder is replaced only whole: the previous results are "
                  "as they were; free space and rerun)")
    if err.filename is not None:
        return f"{err.filename}: {reason}"
    return reason if err.strerror else str(err)


# ---------------------------------------------------------------------- results folders
_OPEN = threading.local()  # .folders: [_Transaction], the open ones of this thread

#: the prefix of a results folder's new sibling (``.NAME.new-PID-XXXX``) and of the old one
#: it replaced (``.NAME.old-PID-XXXX``) while the swap is under way
_NEW, _OLD = ".new-", ".old-"


class _Transaction:
    def __init__(self, out: Path, owns):
        self.out = out
        self.real = Path(os.path.realpath(out))
        self.owns = set(owns)
        self.stage: Path | None = None
        self.depth = 0

    def covers(self, path: Path) -> Path | None:
        """The staged path of ``path`` if it lies in this folder (None otherwise)."""
        absolute = Path(os.path.abspath(path))
        for root in (Path(os.path.abspath(self.out)), self.real):
            try:
                rel = absolute.relative_to(root)
            except ValueError:
                continue
            return self.stage / rel if rel.parts else self.stage
        return None


def _staged(path) -> Path | None:
    for tx in reversed(getattr(_OPEN, "folders", [])):
        if tx.stage is not None:
            staged = tx.covers(Path(path))
            if staged is not None:
                return staged
    return None


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError, ValueError):
        return True
    return True


def _sibling_owner(name: str, prefix: str) -> int | None:
    try:
        return int(name[len(prefix):].split("-")[0])
    except ValueError:
        return None


def recover_results_folder(out) -> list[str]:
    """Finish or undo what a killed run left beside the results folder ``out``: an old folder
    whose swap was cut short goes back in place if the folder is missing; a new sibling of a
    dead process gives back what it had carried over from the folder, then is removed.
    Returns what was done (one line each)."""
    real = Path(os.path.realpath(out))
    parent, name = real.parent, real.name
    done = []
    try:
        entries = os.listdir(parent)
    except OSError:
        return done
    for prefix, kind in ((f".{name}{_OLD}", "old"), (f".{name}{_NEW}", "new")):
        for entry in sorted(e for e in entries if e.startswith(prefix)):
            pid = _sibling_owner(entry, prefix)
            if pid is None or (pid != os.getpid() and _pid_alive(pid)) or pid == os.getpid():
                continue
            path = parent / entry
            if kind == "old" and not os.path.lexists(real):
                os.rename(path, real)
                done.append(f"restored {real} from an interrupted replacement")
                continue
            carried = path / ".carried.json"
            try:
                names = json.loads(carried.read_text(encoding="utf-8"))
            except (OSError, ValueError):
                names = []
            for item in names if isinstance(names, list) else []:
                source = path / str(item)
                if os.path.lexists(source) and not os.path.lexists(real / str(item)) and real.is_dir():
                    os.rename(source, real / str(item))
                    done.append(f"moved {item} back into {real}")
            shutil.rmtree(path, ignore_errors=True)
            done.append(f"removed {path}, left by an interrupted run")
    return done


def _exchange(a: Path, b: Path) -> bool:
    """Swap two paths in one rename (Linux renameat2 RENAME_EXCHANGE); False if unsupported."""
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        renameat2 = libc.renameat2
    except (OSError, AttributeError):
        return False
    renameat2.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    at_fdcwd, rename_exchange = -100, 2
    if renameat2(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.EINVAL, errno.ENOSYS, errno.ENOTSUP, errno.EOPNOTSUPP, errno.EPERM):
        return False
    raise OSError(err, os.strerror(err), str(b))


def _owned(name: str, owns) -> bool:
    return any(fnmatch.fnmatchcase(name, pattern) for pattern in owns)


@contextmanager
def _parent_lock(parent: Path):
    """Serialize the commits into one parent folder (two runs into one results folder)."""
    try:
        import fcntl

        fd = os.open(parent, os.O_RDONLY)
    except (ImportError, OSError):
        yield
        return
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)


def _commit(tx: _Transaction) -> None:
    real, stage = tx.real, tx.stage
    with _parent_lock(real.parent):
        if not os.path.lexists(real):
            os.chmod(stage, 0o777 & ~_umask())
            os.rename(stage, real)
            return
        if not real.is_dir():
            raise OutputError(f"output directory {tx.out} exists and is not a directory")
        written = set(os.listdir(stage))
        carried = [n for n in sorted(os.listdir(real)) if n not in written and not _owned(n, tx.owns)]
        moved = []
        old = real.parent / f".{real.name}{_OLD}{os.getpid()}-{secrets.token_hex(4)}"
        try:
            (stage / ".carried.json").write_text(json.dumps(carried), encoding="utf-8")
            for name in carried:  # the sweep's cache, the user's files: kept
                os.rename(real / name, stage / name)
                moved.append(name)
            os.chmod(stage, stat.S_IMODE(os.stat(real).st_mode))
            os.unlink(stage / ".carried.json")
            if _exchange(stage, real):
                os.rename(stage, old)  # the old folder, now at the stage's name
            else:
                os.rename(real, old)
                os.rename(stage, real)
        except BaseException:
            for name in moved:  # give back what was carried before the stage is removed
                if not os.path.lexists(real / name):
                    os.rename(stage / name, real / name)
            if not os.path.lexists(real) and os.path.lexists(old):
                os.rename(old, real)
            raise
    shutil.rmtree(old, ignore_errors=True)


@contextmanager
def results_folder(out, owns=()):
    """Write a results folder whole: yields the folder's new sibling, into which every write
    under ``out`` goes while the block runs (:func:`atomic_write_bytes`, :func:`ensure_writable_dir`);
    on success the sibling replaces ``out`` in one rename, keeping what ``out`` held beside
    the names matched by ``owns`` (glob patterns of the command's outputs, dropped with the
    old run); on any exception (a full disk, Ctrl-C, SIGTERM) the sibling is removed and ``out``
    is untouched. Nested calls for the same folder share the outer one's sibling.

    A folder whose parent cannot be written has no sibling: its files are then replaced one
    by one (each still atomic)."""
    out = _as_path(out, "output directory")
    folders = _OPEN.__dict__.setdefault("folders", [])
    for tx in folders:
        if tx.real == Path(os.path.realpath(out)):
            tx.owns.update(owns)
            tx.depth += 1
            try:
                yield tx.stage
            finally:
                tx.depth -= 1
            return
    check_output_dir(out)
    tx = _Transaction(out, owns)
    parent = tx.real.parent
    if not parent.is_dir():
        ensure_writable_dir(parent)
    if not os.access(parent, os.W_OK | os.X_OK):
        ensure_writable_dir(out)
        yield Path(out)  # no sibling possible: file by file, as before
        return
    recover_results_folder(out)
    tx.stage = parent / f".{tx.real.name}{_NEW}{os.getpid()}-{secrets.token_hex(4)}"
    os.mkdir(tx.stage, 0o700)
    folders.append(tx)
    try:
        yield tx.stage
        folders.remove(tx)
        _commit(tx)
    except BaseException:
        if tx in folders:
            folders.remove(tx)
        shutil.rmtree(tx.stage, ignore_errors=True)
        raise
