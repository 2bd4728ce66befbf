"""Atomic output writing: nothing half-written, nothing destroyed by a failure.

Every writer here writes to a temporary file in the target's directory and
renames it over the target only when the content is complete
(:func:`os.replace` is atomic on POSIX and Windows).  A failure while
writing — an exception in the caller's data, a full disk — leaves the
target as it was (an earlier file stays intact) and removes the temporary.

:class:`StagedOutput` does the same for a whole output directory: a run
writes into a hidden staging directory next to ``--out`` and its files are
moved into ``--out`` only when the run returns; if it raises, the staging
directory is deleted and ``--out`` is untouched.

CSV layout (:func:`write_csv`)::

    t,x_d,y_d,...                        <- header: the column names
    # units: s,m,m,...                   <- units line (when units are given; "-" none)
    0.0,0.02,0.0,...                     <- shortest round-trip repr of each value

``numpy.genfromtxt(path, delimiter=",", names=True)``,
``numpy.loadtxt(path, delimiter=",", skiprows=1)`` and
``pandas.read_csv(path, comment="#")`` read it; :func:`read_csv` also
returns the units.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import sys
import shutil
import tempfile
from pathlib import Path
from typing import Any, Iterator, Mapping

import numpy as np

from softpcc.errors import SoftPCCError

__all__ = ["ik_columns", "atomic_write_bytes", "atomic_write_text", "atomic_open", "write_csv", "read_csv",
           "write_json", "to_jsonable", "save_figure", "StagedOutput"]


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike, mode: str = "w", **kwargs) -> Iterator[Any]:
    """Open a temporary file next to ``path``; on success rename it to ``path``.

    Parameters
    ----------
    path : path-like
        Target file; its directory must exist.
    mode : {"w", "wb"}
        Text or binary.
    **kwargs
        Passed to :func:`open` (e.g. ``encoding``, ``newline``).

    Yields
    ------
    file object
        Write the content to it.  If the ``with`` block raises, the target
        is left as it was and the temporary file is removed.
    """
    if mode not in ("w", "wb"):
        raise ValueError("atomic_open mode must be 'w' or 'wb'")
    path = Path(path)
    if "b" not in mode:
        kwargs.setdefault("encoding", "utf-8")
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, mode, **kwargs) as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        _match_umask(tmp)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def _match_umask(tmp: str) -> None:
    # mkstemp creates 0600 files; give the result the usual permissions
    umask = os.umask(0)
    os.umask(umask)
    with contextlib.suppress(OSError):
        os.chmod(tmp, 0o666 & ~umask)


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically; returns the path."""
    with atomic_open(path, "wb") as fh:
        fh.write(data)
    return Path(path)


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically; returns the path."""
    with atomic_open(path, "w", newline="") as fh:
        fh.write(text)
    return Path(path)


def _cell_strings(values: Any, n: int, name: str) -> list[str]:
    arr = np.asarray(values)
    if arr.ndim != 1 or arr.shape[0] != n:
        raise ValueError(f"write_csv: column {name!r} has shape {arr.shape}, expected ({n},)")
    if arr.dtype.kind == "f":
        return [repr(v) for v in arr.tolist()]
    if arr.dtype.kind == "b":
        return ["1" if v else "0" for v in arr.tolist()]
    if arr.dtype.kind in "iu":
        return [str(v) for v in arr.tolist()]
    out = []
    for v in arr.tolist():
        s = repr(v) if isinstance(v, float) else str(v)
        if any(c in s for c in ',"\n\r'):
            s = '"' + s.replace('"', '""') + '"'
        out.append(s)
    return out


def write_csv(path: str | os.PathLike, columns: Mapping[str, Any],
              units: Mapping[str, str] | None = None) -> Path:
    """Write equal-length columns to a CSV, atomically.

    Parameters
    ----------
    path : path-like
        Target file.
    columns : mapping of str to 1-D array
        Column name to values, in order.  Floats are written with their
        shortest round-trip representation (``repr``), so reading the file
        back gives the same numbers bit for bit.
    units : mapping of str to str, optional
        Unit of each column (e.g. ``{"t": "s", "x_d": "m"}``); when given, a
        comment line ``# units: s,m,...`` after the header records them in
        column order (``-`` for columns without a unit).

    Returns
    -------
    Path

    Raises
    ------
    ValueError
        Columns of different lengths, a name with a comma, or a unit for
        an unknown column.  The target is not touched.
    """
    names = list(columns)
    if not names:
        raise ValueError("write_csv: no columns")
    for nm in names:
        if not nm or any(c in nm for c in ',"\n\r'):
            raise ValueError(f"write_csv: bad column name {nm!r}")
    if units:
        extra = [k for k in units if k not in columns]
        if extra:
            raise ValueError(f"write_csv: units for unknown columns {extra}")
    n = len(np.asarray(columns[names[0]]))
    cells = [_cell_strings(columns[nm], n, nm) for nm in names]
    lines = [",".join(names)]
    if units is not None:
        for nm in names:
            if any(c in (units.get(nm) or "") for c in ',"\n\r'):
                raise ValueError(f"write_csv: bad unit {units[nm]!r} for column {nm!r}")
        lines.append("# units: " + ",".join(units.get(nm) or "-" for nm in names))
    lines.extend(",".join(row) for row in zip(*cells))
    return atomic_write_text(path, "\n".join(lines) + "\n")


def read_csv(path: str | os.PathLike) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """Read a CSV written by :func:`write_csv`.

    Returns
    -------
    columns : dict of str to ndarray
        Float columns (non-numeric columns are returned as string arrays).
    units : dict of str to str
        From the units line; empty if there is none.
    """
    import csv

    with open(path, newline="", encoding="utf-8") as fh:
        text = fh.read().splitlines()
    unit_line = None
    body = []
    for line in text:
        if line.startswith("#"):
            if unit_line is None and line.startswith("# units:"):
                unit_line = line[len("# units:"):].strip()
            continue
        body.append(line)
    rows = list(csv.reader(body))
    if not rows:
        return {}, {}
    header, data = rows[0], rows[1:]
    units: dict[str, str] = {}
    if unit_line is not None:
        for nm, u in zip(header, unit_line.split(",")):
            units[nm] = "" if u.strip() == "-" else u.strip()
    cols: dict[str, np.ndarray] = {}
    for j, nm in enumerate(header):
        vals = [r[j] if j < len(r) else "" for r in data]
        try:
            cols[nm] = np.array([float(v) for v in vals])
        except ValueError:
            cols[nm] = np.array(vals)
    return cols, units


def to_jsonable(obj: Any) -> Any:
    """Plain JSON data from numpy scalars/arrays, paths, tuples, dataclasses.

    Non-finite floats become ``null`` (JSON has no NaN or infinity).
    """
    import dataclasses

    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        v = float(obj)
        return v if math.isfinite(v) else None
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return to_jsonable(dataclasses.asdict(obj))
    if obj is None or isinstance(obj, str):
        return obj
    raise TypeError(f"write_json: cannot write a {type(obj).__name__}")


def write_json(path: str | os.PathLike, obj: Any, *, indent: int = 2) -> Path:
    """Write ``obj`` as JSON atomically (numpy types converted, NaN -> null).

    The object is converted completely before anything is written, so an
    unconvertible value raises :class:`TypeError` with the target untouched.
    """
    text = json.dumps(to_jsonable(obj), indent=indent, allow_nan=False) + "\n"
    return atomic_write_text(path, text)


def save_figure(fig: Any, path: str | os.PathLike, *, dpi: int = 120, close: bool = True) -> Path:
    """Save a matplotlib figure atomically (format from the suffix, e.g. ``.png``).

    The figure is rendered into memory first; only a complete image is
    renamed over ``path``.  With ``close`` the figure is closed afterwards
    (also when saving fails).
    """
    path = Path(path)
    fmt = path.suffix.lstrip(".").lower() or "png"
    try:
        buf = io.BytesIO()
        # a figure with a layout engine (constrained) is laid out already; a
        # tight bounding box would draw it twice
        tight = None if fig.get_layout_engine() is not None else "tight"
        # zlib level 1: a PNG a third larger, written in a fraction of the time
        extra = {"pil_kwargs": {"compress_level": 1}} if fmt == "png" else {}
        fig.savefig(buf, format=fmt, dpi=dpi, bbox_inches=tight, **extra)
        return atomic_write_bytes(path, buf.getvalue())
    finally:
        if close and "matplotlib.pyplot" in sys.modules:  # figures made outside pyplot need no closing
            import matplotlib.pyplot as plt
            plt.close(fig)


class StagedOutput:
    """Write a run's files into a staging directory; move them into place on success.

    Use as a context manager::

        with StagedOutput("out/e1") as stage:
            write_csv(stage / "results.csv", ...)
            write_json(stage / "summary.json", ...)
        # here out/e1 holds the files; had the block raised, out/e1 would
        # be exactly as before (not even created) and the staging gone.

    The staging directory is a hidden sibling of the output directory (same
    file system, so the moves are renames).  On commit every staged file
    replaces the file of the same name in the output directory, each
    atomically, ``summary.json`` last; other files already in the output
    directory are kept.  Parent directories created for the staging are
    removed again when the run fails.

    Parameters
    ----------
    out_dir : path-like
        The output directory.

    Raises
    ------
    SoftPCCError
        ``out_dir`` exists and is not a directory, or cannot be created.
    """

    LAST = ("summary.json",)
    """Files moved last, so that their presence means the rest is in place."""

    def __init__(self, out_dir: str | os.PathLike) -> None:
        self.out_dir = Path(out_dir)
        self.path: Path | None = None
        self._created: list[Path] = []

    def __enter__(self) -> Path:
        return self.open()

    def __exit__(self, exc_type, exc, tb) -> bool:
        if exc_type is None:
            self.commit()
        else:
            self.discard()
        return False

    def open(self) -> Path:
        """Create the staging directory and return its path."""
        out = self.out_dir
        if out.exists() and not out.is_dir():
            raise SoftPCCError(f"{out}: output path exists and is not a directory")
        parent = out.absolute().parent
        missing = []
        p = parent
        while not p.exists():
            missing.append(p)
            p = p.parent
        try:
            for d in reversed(missing):
                d.mkdir()
                self._created.append(d)
            self.path = Path(tempfile.mkdtemp(prefix=f".{out.name or 'out'}.staging-", dir=parent))
        except OSError as e:
            self._remove_created()
            raise SoftPCCError(f"{out}: cannot create output directory: {e.strerror or e}") from None
        return self.path

    def commit(self) -> Path:
        """Move the staged files into the output directory; returns it."""
        assert self.path is not None, "StagedOutput.commit() before open()"
        try:
            self.out_dir.mkdir(exist_ok=True)
            files = sorted((p for p in self.path.rglob("*") if p.is_file()),
                           key=lambda p: (p.name in self.LAST, str(p)))
            for src in files:
                dst = self.out_dir / src.relative_to(self.path)
                dst.parent.mkdir(parents=True, exist_ok=True)
                os.replace(src, dst)
        except OSError as e:
            raise SoftPCCError(f"{self.out_dir}: cannot write outputs: {e.strerror or e}") from None
        finally:
            shutil.rmtree(self.path, ignore_errors=True)
            self.path = None
        return self.out_dir

    def discard(self) -> None:
        """Delete the staging directory (and parents created for it); the output is untouched."""
        if self.path is not None:
            shutil.rmtree(self.path, ignore_errors=True)
            self.path = None
        if not self.out_dir.exists():
            self._remove_created()

    def _remove_created(self) -> None:
        for d in reversed(self._created):
            with contextlib.suppress(OSError):
                d.rmdir()  # only if empty
        self._created = []


def ik_columns(t: Any, targets: Any, L: Any, theta: Any, phi: Any, err: Any, *,
               t_unit: str = "s") -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """Columns and units of ``ik.csv`` (issue 2 layout), for :func:`write_csv`.

    ``t, x_d, y_d, z_d``, then for each segment ``i`` (from 1)
    ``seg{i}_L, seg{i}_theta, seg{i}_phi`` in m and rad, then ``err`` in m::

        write_csv(out / "ik.csv", *ik_columns(t, P, res.table["L"],
                  res.table["theta"], res.table["phi"], res.err))

    Parameters
    ----------
    t : (N,) trajectory parameter (unit ``t_unit``: s, or rad for a curve
    parameter such as S1's); targets : (N, 3) [m];
    L, theta, phi : (N, n_segments) [m, rad, rad]; err : (N,) [m].
    """
    P = np.asarray(targets, float).reshape(-1, 3)
    n = P.shape[0]
    L, theta, phi = (np.asarray(a, float).reshape(n, -1) for a in (L, theta, phi))
    cols: dict[str, np.ndarray] = {"t": np.asarray(t, float).reshape(n),
                                   "x_d": P[:, 0], "y_d": P[:, 1], "z_d": P[:, 2]}
    units = {"t": t_unit, "x_d": "m", "y_d": "m", "z_d": "m"}
    for i in range(L.shape[1]):
        for name, arr, unit in (("L", L, "m"), ("theta", theta, "rad"), ("phi", phi, "rad")):
            cols[f"seg{i + 1}_{name}"] = arr[:, i]
            units[f"seg{i + 1}_{name}"] = unit
    cols["err"] = np.asarray(err, float).reshape(n)
    units["err"] = "m"
    return cols, units
