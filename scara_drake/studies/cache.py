"""A results cache keyed by the hash of a run's full configuration.

Each entry is ``<key>.npz`` (time series) plus ``<key>.json`` (spec and metrics), both
written atomically, the JSON last: an entry counts only when its JSON exists, so an
interrupted run leaves nothing that looks finished.

An entry is *verified* when it is read: a truncated, empty or bit-flipped ``.npz``, a
``.json`` that is not an object with ``spec`` and ``metrics``, or missing or inconsistent
arrays make it a miss (the run is recomputed and the entry rewritten), never a crash.

Several processes may share one cache (two sweeps into one output folder, on one machine or on
several that share the folder): a process *claims* a run before computing it
(``<key>.claim``), so the others wait for that result instead of computing it a second time.
A claim is created whole and exclusively (written to a temporary file, then hard-linked to its
name: there is never an empty or half-written claim of this version) and holds its owner: host
name, boot id, process id and the process's start time, and when it was made. Its holder
refreshes its modification time every :data:`HEARTBEAT_S` seconds while it computes. A claim
is *stale*, and taken over with a message naming its owner, when

* its process is gone, or the process id now belongs to another process (same host and boot);
* it comes from another host (or from before a restart, which changes the host name or the
  boot id) and has not been refreshed for :data:`STALE_S` seconds, measured on the folder's
  own clock (a file touched there), so two hosts' clocks need not agree;
* it cannot be read (empty, truncated, garbage: what a crash or a full disk leaves) and is
  older than :data:`UNREADABLE_GRACE_S` seconds.

So a claim left by a dead process is taken over at once on its host, and within
``STALE_S`` + a poll from anywhere else.

An entry is stored with its key and its spec; :meth:`ResultCache.get` with ``expect`` refuses
(as a miss) an entry whose key or spec fields do not match what the caller asks for.
"""

from __future__ import annotations

import errno
import json
import os
import secrets
import socket
import sys
import threading
import time
from pathlib import Path

from scara_drake.base.io import atomic_savez, atomic_write_json, ensure_writable_dir

#: the arrays every entry holds (experiments.run_one writes them)
SERIES = ("t", "x", "x_hat", "x_ref", "u", "V")
_WIDTH = {"x": 8, "x_hat": 8, "x_ref": 8, "u": 4}


def _valid_series(series: dict) -> bool:
    if set(SERIES) - set(series):
        return False
    n = len(series["t"])
    for name in SERIES:
        a = series[name]
        if a.dtype.kind != "f" or len(a) != n:
            return False
        if name in _WIDTH and (a.ndim != 2 or a.shape[1] != _WIDTH[name]):
            return False
    return series["t"].ndim == 1 and series["V"].ndim == 1


#: seconds between two refreshes of a live claim's modification time
HEARTBEAT_S = 10.0
#: a claim of another host not refreshed for this long is stale
STALE_S = 45.0
#: an unreadable claim older than this is stale (a claim of this version is never unreadable)
UNREADABLE_GRACE_S = 5.0


def _process_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    except (OverflowError, ValueError):
        return False
    return True


def _boot_id() -> str:
    try:
        return Path("/proc/sys/kernel/random/boot_id").read_text().strip()
    except OSError:
        return ""


def process_start(pid: int) -> int | None:
    """The start time of process ``pid`` in clock ticks after boot (Linux /proc), None if unknown:
    with the boot id it tells a process from a later one that got its id."""
    try:
        text = Path(f"/proc/{int(pid)}/stat").read_text()
        return int(text[text.rindex(")") + 2:].split()[19])
    except (OSError, ValueError, IndexError):
        return None


def owner_record() -> dict:
    """This process as a claim's owner."""
    return {"host": socket.gethostname(), "boot": _boot_id(), "pid": os.getpid(), "start": process_start(os.getpid()),
            "created": time.time()}


def describe_owner(owner: dict | None) -> str:
    if not owner:
        return "an unreadable claim"
    when = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(owner["created"])) if isinstance(
        owner.get("created"), (int, float)) else "an unknown time"
    return f"process {owner.get('pid')} on host {owner.get('host')!r} (claimed at {when})"


class ResultCache:
    def __init__(self, directory, notify=None):
        self.directory = ensure_writable_dir(directory)
        self._claimed: set[str] = set()
        self._heartbeat = None
        self._stop = threading.Event()
        #: receives one line per claim taken over (run_all points it at its progress lines)
        self.notify = notify or (lambda line: print(line, file=sys.stderr))

    def _paths(self, key):
        return self.directory / f"{key}.json", self.directory / f"{key}.npz"

    def get(self, key, expect: dict | None = None):
        """The stored result of ``key``, or None if it is absent or cannot be trusted: damaged,
        stored under another key, or (``expect``: spec fields, e.g. the run's scenario and
        decimation) for another spec."""
        import numpy as np

        meta_path, data_path = self._paths(key)
        if not (meta_path.is_file() and data_path.is_file()):
            return None
        try:
            meta = json.loads(meta_path.read_text(encoding="utf-8"))
            if not (isinstance(meta, dict) and isinstance(meta.get("spec"), dict)
                    and isinstance(meta.get("metrics"), dict)):
                return None
            with np.load(data_path, allow_pickle=False) as data:
                series = {k: np.array(data[k]) for k in data.files}  # reads (and CRC-checks) every array
        except Exception:  # noqa: BLE001 - any damage (zip, zlib, CRC, JSON, encoding) is a miss, never a crash
            return None
        if not _valid_series(series):
            return None
        if meta.get("key", key) != key:
            return None
        if expect and any(meta["spec"].get(name) != value for name, value in expect.items()):
            return None
        return {"spec": meta["spec"], "metrics": meta["metrics"], "series": series}

    def put(self, key, result) -> None:
        import numpy as np

        meta_path, data_path = self._paths(key)
        atomic_savez(data_path, follow_links=False, **{k: np.asarray(v) for k, v in result["series"].items()})
        atomic_write_json(meta_path, {"key": key, "spec": result["spec"], "metrics": result["metrics"]},
                          follow_links=False)

    def __contains__(self, key) -> bool:
        return self.get(key) is not None

    def keys(self):
        return sorted(p.stem for p in Path(self.directory).glob("*.json"))

    # ------------------------------------------------------------------ claims
    def _claim_path(self, key) -> Path:
        return self.directory / f"{key}.claim"

    def read_claim(self, key) -> dict | None:
        """The owner recorded in ``key``'s claim; None if it is absent; {} if unreadable."""
        try:
            text = self._claim_path(key).read_text(encoding="utf-8")
        except FileNotFoundError:
            return None
        except (OSError, UnicodeDecodeError):
            return {}
        try:
            owner = json.loads(text)
        except ValueError:
            owner = None
        if isinstance(owner, dict) and isinstance(owner.get("pid"), int) and isinstance(owner.get("host"), str):
            return owner
        parts = text.split()  # the claims of earlier versions: "host pid"
        if len(parts) == 2 and parts[1].isdigit():
            return {"host": parts[0], "pid": int(parts[1])}
        return {}

    def _age(self, path: Path) -> float | None:
        """Seconds since ``path`` was last modified, on the folder's own clock (a shared folder's
        server may keep another time than this host)."""
        clock = self.directory / ".clock"
        try:
            mtime = path.stat().st_mtime
            with open(clock, "a"):
                os.utime(clock)
            return clock.stat().st_mtime - mtime
        except FileNotFoundError:
            return None
        except OSError:
            return time.time() - mtime

    def claim(self, key) -> bool:
        """Claim ``key`` for this process: True if it is now ours (new, or taken over from a
        stale claim, with a message to ``self.notify``), False if a live process holds it."""
        path = self._claim_path(key)
        for _ in range(3):
            tmp = self.directory / f".{key}.{secrets.token_hex(6)}.claim.tmp"
            try:
                with open(tmp, "x", encoding="utf-8") as fh:
                    json.dump(owner_record(), fh)
                try:
                    os.link(tmp, path)  # exclusive, and the claim is whole from its first instant
                    created = True
                except FileExistsError:
                    created = False
                except OSError as err:  # a filesystem without hard links: exclusive create, then write
                    if err.errno not in (errno.EPERM, errno.ENOTSUP, errno.EOPNOTSUPP):
                        raise
                    created = self._claim_by_create(path, tmp)
            finally:
                try:
                    tmp.unlink()
                except FileNotFoundError:
                    pass
            if created:
                self._claimed.add(key)
                self._start_heartbeat()
                return True
            stale = self.stale_reason(key)
            if stale is None:
                return False
            try:
                path.unlink()
            except FileNotFoundError:
                pass
            self.notify(f"taking over the claim of run {key}: {stale}")
        return False

    @staticmethod
    def _claim_by_create(path: Path, tmp: Path) -> bool:
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            return False
        with os.fdopen(fd, "wb") as fh:
            fh.write(tmp.read_bytes())
        return True

    def stale_reason(self, key) -> str | None:
        """Why ``key``'s claim is stale (a sentence naming its owner), or None if it is held
        (or absent: then there is nothing to take over)."""
        owner = self.read_claim(key)
        if owner is None:
            return None
        path = self._claim_path(key)
        if not owner:
            age = self._age(path)
            if age is None or age < UNREADABLE_GRACE_S:
                return None
            return f"the claim file is unreadable (empty or damaged) and {age:.0f} s old"
        me = owner_record()
        same_host = owner["host"] == me["host"] and owner.get("boot", me["boot"]) == me["boot"]
        if same_host:
            pid = owner["pid"]
            if pid == me["pid"]:
                return None if key in self._claimed else f"{describe_owner(owner)} is this process, which lost it"
            if not _process_alive(pid):
                return f"{describe_owner(owner)} has ended"
            start = process_start(pid)
            if owner.get("start") is not None and start is not None and start != owner["start"]:
                return f"{describe_owner(owner)} has ended (its process id now belongs to another process)"
            return None
        age = self._age(path)
        if age is None or age < STALE_S:
            return None
        return (f"{describe_owner(owner)} is on another host or from before a restart and has not refreshed it "
                f"for {age:.0f} s (> {STALE_S:g} s)")

    def claim_is_live(self, key) -> bool:
        """Whether a process holds ``key``: a claim exists and is not stale (:meth:`stale_reason`)."""
        return self.read_claim(key) is not None and self.stale_reason(key) is None

    def waiting_message(self, key) -> str:
        owner = self.read_claim(key)
        return (f"run {key} is being computed by {describe_owner(owner)}: waiting for its result (a claim not "
                f"refreshed for {STALE_S:g} s, or whose process has ended, is taken over)")

    def _start_heartbeat(self) -> None:
        if self._heartbeat is not None and self._heartbeat.is_alive():
            return
        self._stop.clear()
        self._heartbeat = threading.Thread(target=self._beat, name="claim-heartbeat", daemon=True)
        self._heartbeat.start()

    def _beat(self) -> None:
        """Refresh this process's claims while it holds any (their age tells other hosts it lives)."""
        while not self._stop.wait(HEARTBEAT_S):
            for key in list(self._claimed):
                try:
                    os.utime(self._claim_path(key))
                except OSError:
                    pass
            if not self._claimed:
                return

    def release(self, key) -> None:
        if key in self._claimed:
            self._claimed.discard(key)
            try:
                self._claim_path(key).unlink()
            except FileNotFoundError:
                pass

    def release_all(self) -> None:
        for key in list(self._claimed):
            self.release(key)
        self._stop.set()
        try:
            (self.directory / ".clock").unlink()
        except OSError:
            pass
