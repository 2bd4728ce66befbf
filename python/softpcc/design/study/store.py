"""A study's results on disk, written as they arrive (``DIR/runs.jsonl``).

One JSON line per finished run, appended and flushed at once, so a study killed at
any moment loses at most the run being written: a torn last line (the process died
mid-write) is cut off when the file is opened again, and that run is simply redone.
Re-running a study on the same directory skips every run whose key is in the file
(resume).  A run recorded twice (an older failure redone with ``retry_failed``)
counts by its last line.

Per-run time series (``DIR/runs/<key>.npz``), when a study keeps them, are written
by :meth:`RunStore.add` and never held in memory.
"""

from __future__ import annotations

import io
import json
import os
from pathlib import Path

import numpy as np

RUNS_FILE = "runs.jsonl"


def _cut_torn_tail(path: Path) -> None:
    """Drop a last line without its newline (a write interrupted by a kill)."""
    with path.open("rb+") as fh:
        fh.seek(0, os.SEEK_END)
        size = fh.tell()
        if size == 0:
            return
        fh.seek(size - 1)
        if fh.read(1) == b"\n":
            return
        # walk back to the previous newline; a line is at most a few kB
        pos = max(0, size - 65536)
        fh.seek(pos)
        tail = fh.read()
        nl = tail.rfind(b"\n")
        fh.truncate(pos + nl + 1 if nl >= 0 else 0)


def scan(path: Path):
    """``(byte offset, row)`` of each line of a ``runs.jsonl``, one at a time; unreadable lines are skipped."""
    if not path.is_file():
        return
    with path.open("rb") as fh:
        offset = 0
        for line in fh:
            try:
                row = json.loads(line)
            except (json.JSONDecodeError, UnicodeDecodeError):
                row = None
            if isinstance(row, dict) and "key" in row:
                yield offset, row
            offset += len(line)


def read_rows(path: Path) -> dict:
    """Rows of a ``runs.jsonl`` by key (last line wins); unreadable lines are skipped."""
    return {row["key"]: row for _, row in scan(path)}


class RunStore:
    """Append-only store of a study's run rows (and, optionally, their time series).

    Parameters
    ----------
    out_dir : path
        The study directory; ``runs.jsonl`` and ``runs/`` live there.
    """

    def __init__(self, out_dir):
        self.dir = Path(out_dir)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.path = self.dir / RUNS_FILE
        if self.path.is_file():
            _cut_torn_tail(self.path)
        self._fh = None

    def legacy(self) -> list:
        """Rows of an older study directory's ``runs/<key>.json`` files not in ``runs.jsonl``."""
        old = self._legacy_rows() if (self.dir / "runs").is_dir() else {}
        if not old:
            return []
        return [r for k, r in old.items() if k not in read_rows(self.path)]

    def _legacy_rows(self) -> dict:
        rows = {}
        for f in sorted((self.dir / "runs").glob("*.json")):
            try:
                row = json.loads(f.read_text(encoding="utf-8"))
            except (OSError, json.JSONDecodeError):
                continue
            if isinstance(row, dict) and "key" in row:
                rows[row["key"]] = row
        return rows

    def read_at(self, offset: int) -> dict:
        """The row whose line starts at byte ``offset`` of ``runs.jsonl``."""
        if self._fh is not None:
            self._fh.flush()
        with self.path.open("rb") as fh:
            fh.seek(offset)
            return json.loads(fh.readline())

    def finished(self) -> dict:
        """The rows already recorded, by key (also a study directory's older ``runs/<key>.json``)."""
        rows = self._legacy_rows()
        rows.update(read_rows(self.path))
        return rows

    def add(self, row: dict) -> int:
        """Record one run: its time series to ``runs/<key>.npz`` (if any), then its line.

        The line is written last, so a run whose line is present has all its files.
        The series is popped from ``row`` (``row["series_file"]`` names its file).
        Returns the byte offset of the line in ``runs.jsonl`` (for :meth:`read_at`).
        """
        series = row.pop("series", None)
        if series is not None:
            d = self.dir / "runs"
            d.mkdir(exist_ok=True)
            tmp = d / f".{row['key']}.npz.tmp"
            tmp.write_bytes(series)
            tmp.replace(d / f"{row['key']}.npz")
            row["series_file"] = f"runs/{row['key']}.npz"
        if self._fh is None:
            self._fh = self.path.open("ab")
        offset = self._fh.tell()
        self._fh.write((json.dumps(row, default=str) + "\n").encode("utf-8"))
        # flushed to the kernel per run: survives a killed process (not a power cut)
        self._fh.flush()
        return offset

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None


def pack_series(result, names=None) -> bytes:
    """A run's recorded signals as compressed ``.npz`` bytes (``t`` plus each signal).

    Parameters
    ----------
    result : softpcc.loop.master.CosimResult
    names : list of str, optional
        The signals to keep (default: all).
    """
    buf = io.BytesIO()
    keep = names if names is not None else list(result.signals)
    arrays = {"t": np.asarray(result.t)}
    arrays.update({k: np.asarray(result.signals[k]) for k in keep if k in result.signals})
    np.savez_compressed(buf, **arrays)
    return buf.getvalue()
