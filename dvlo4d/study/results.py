"""The study's results JSON: what the study shares and one record per finished (row, seed).

``{"format": "dvlo4d-study/1", "study": {...}, "records": [{...}, ...]}``. Every change is one
read-modify-write under an exclusive ``flock`` on ``<file>.lock`` (SLURM array tasks of one study
append to the same file), written to a temporary file and renamed over the old one, so a reader
or a killed writer never sees half a file. NaN is stored as null (strict JSON).
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
from collections.abc import Iterator
from pathlib import Path

from dvlo4d.runtime.files import json_ready, write_json

FORMAT = "dvlo4d-study/1"
# a resumed study must agree on these (rows and seeds may be added)
SHARED = ("config", "budget", "overrides", "preset")
ADDED_LATER = ("preset",)  # a study stored before these keys existed is not checked on them


class Results:
    """One results file: ``format`` names its kind, ``key`` the fields that identify a record
    (the study's (row, seed); the diagnosis adds the intervention)."""

    def __init__(self, path: str | os.PathLike, format: str = FORMAT, key: tuple[str, ...] = ("row", "seed")):
        self.path = Path(path)
        self.lock_path = self.path.with_name(self.path.name + ".lock")
        self.format = format
        self.key = key

    @contextlib.contextmanager
    def _locked(self) -> Iterator[None]:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with open(self.lock_path, "a") as fh:
            fcntl.flock(fh, fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(fh, fcntl.LOCK_UN)

    def load(self) -> dict:
        if not self.path.is_file():
            return {"format": self.format, "study": None, "records": []}
        data = json.loads(self.path.read_text())
        if data.get("format") != self.format:
            from dvlo4d.errors import ConfigError

            raise ConfigError(f"{self.path}: not a {self.format} file (format {data.get('format')!r})")
        return data

    def _write(self, data: dict) -> None:
        write_json(self.path, json_ready(data))

    def begin(self, meta: dict) -> None:
        """Store the study's shared settings, or check that a resumed study has the same ones."""
        from dvlo4d.errors import ConfigError

        with self._locked():
            data = self.load()
            if data["study"] is None:
                data["study"] = json_ready(meta)
                self._write(data)
                return
            stored = data["study"]
            for key in SHARED:
                if key in ADDED_LATER and key not in stored:
                    continue
                if stored.get(key) != json_ready(meta).get(key):
                    raise ConfigError(
                        f"{self.path} holds a study with {key} = {stored.get(key)!r}, this one has "
                        f"{meta.get(key)!r}: a resumed study keeps the base config, budget and overrides of "
                        f"its runs (rows and seeds may be added); use another --out for another study"
                    )

    def _key(self, record: dict) -> tuple:
        return tuple(record[k] for k in self.key)

    def has(self, *key: object) -> bool:
        """Whether a record with these values of :attr:`key` (in its order) is there."""
        return any(self._key(r) == key for r in self.load()["records"])

    def append(self, record: dict) -> bool:
        """Add a record unless one with its key is there already (False then)."""
        with self._locked():
            data = self.load()
            if any(self._key(r) == self._key(record) for r in data["records"]):
                return False
            data["records"].append(json_ready(record))
            self._write(data)
            return True
