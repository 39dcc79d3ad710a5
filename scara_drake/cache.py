"""A results cache keyed by the hash of a run's full configuration.

Each entry is ``<key>.npz`` (time series) plus ``<key>.json`` (spec and metrics), both
written atomically, the JSON last: an entry counts only when its JSON exists, so an
interrupted run leaves nothing that looks finished.

An entry is *verified* when it is read: a truncated, empty or bit-flipped ``.npz``, a
``.json`` that is not an object with ``spec`` and ``metrics``, or missing or inconsistent
arrays make it a miss (the run is recomputed and the entry rewritten), never a crash.

Several processes may share one cache (two sweeps into one output folder): a process
*claims* a run before computing it (``<key>.claim``, created exclusively, holding its host and
process id), so the others wait for that result instead of computing it a second time. A claim
whose process is gone is stale and taken over.
"""

from __future__ import annotations

import json
import os
import socket
from pathlib import Path

from scara_drake.io import atomic_savez, atomic_write_json, ensure_writable_dir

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


def _process_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


class ResultCache:
    def __init__(self, directory):
        self.directory = ensure_writable_dir(directory)
        self._claimed: set[str] = set()

    def _paths(self, key):
        return self.directory / f"{key}.json", self.directory / f"{key}.npz"

    def get(self, key):
        """The stored result of ``key``, or None if it is absent or cannot be trusted."""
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
        return {"spec": meta["spec"], "metrics": meta["metrics"], "series": series}

    def put(self, key, result) -> None:
        import numpy as np

        meta_path, data_path = self._paths(key)
        atomic_savez(data_path, **{k: np.asarray(v) for k, v in result["series"].items()})
        atomic_write_json(meta_path, {"spec": result["spec"], "metrics": result["metrics"]})

    def __contains__(self, key) -> bool:
        return self.get(key) is not None

    def keys(self):
        return sorted(p.stem for p in Path(self.directory).glob("*.json"))

    # ------------------------------------------------------------------ claims
    def _claim_path(self, key) -> Path:
        return self.directory / f"{key}.claim"

    def claim(self, key) -> bool:
        """Claim ``key`` for this process: True if it is now ours (new, or taken over from a
        process that is gone), False if a live process holds it."""
        path = self._claim_path(key)
        owner = f"{socket.gethostname()} {os.getpid()}\n"
        for _ in range(2):
            try:
                fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                if self.claim_is_live(key):
                    return False
                try:
                    path.unlink()  # stale: its process died without releasing it
                except FileNotFoundError:
                    pass
                continue
            with os.fdopen(fd, "w") as fh:
                fh.write(owner)
            self._claimed.add(key)
            return True
        return False

    def claim_is_live(self, key) -> bool:
        """Whether a live process (on this host; any process on another host) holds ``key``."""
        try:
            host, pid = self._claim_path(key).read_text().split()
            pid = int(pid)
        except FileNotFoundError:
            return False
        except (OSError, ValueError):
            return True  # being written right now
        if host != socket.gethostname():
            return True
        return pid != os.getpid() and _process_alive(pid) or (pid == os.getpid() and key in self._claimed)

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
