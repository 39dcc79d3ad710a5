"""A results cache keyed by the hash of a run's full configuration.

Each entry is ``<key>.npz`` (time series) plus ``<key>.json`` (spec and metrics), both
written atomically, the JSON last: an entry counts only when its JSON exists, so an
interrupted run leaves nothing that looks finished.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from scara_drake.io import atomic_savez, atomic_write_json, ensure_writable_dir


class ResultCache:
    def __init__(self, directory):
        self.directory = ensure_writable_dir(directory)

    def _paths(self, key):
        return self.directory / f"{key}.json", self.directory / f"{key}.npz"

    def get(self, key):
        meta_path, data_path = self._paths(key)
        if not (meta_path.is_file() and data_path.is_file()):
            return None
        try:
            meta = json.loads(meta_path.read_text())
            with np.load(data_path) as data:
                series = {k: data[k] for k in data.files}
        except (OSError, ValueError, json.JSONDecodeError):
            return None  # a damaged entry is recomputed, not trusted
        return {"spec": meta["spec"], "metrics": meta["metrics"], "series": series}

    def put(self, key, result) -> None:
        meta_path, data_path = self._paths(key)
        atomic_savez(data_path, **{k: np.asarray(v) for k, v in result["series"].items()})
        atomic_write_json(meta_path, {"spec": result["spec"], "metrics": result["metrics"]})

    def __contains__(self, key) -> bool:
        return self.get(key) is not None

    def keys(self):
        return sorted(p.stem for p in Path(self.directory).glob("*.json"))
