"""Pressure programs and learned corrections on file: what they hold, checked when read.

Two kinds of file feed the loop's command besides the model feedforward:

* a **program** (``[controller] program``, ``softpcc experiment``'s and
  ``softpcc learn-step``'s ``program.csv``): the commanded pressures
  themselves, columns ``seg<i>.p<j>_cmd`` [Pa], played in place of the
  feedforward (on hardware: sent to the regulators as they are);
* a **correction** (``[controller] learned_feedforward``, ``softpcc learn``'s
  ``feedforward.csv``): added to the feedforward, columns ``seg<i>.p<j>_corr``
  [Pa].

Neither is named like the plant's delivered pressure ``seg<i>.p<j>``.  Both
have a column ``t`` [s] on the control grid (row ``k`` at ``k h``, zero-order
hold), a units line, and a metadata line::

    t,seg1.p1_corr,seg1.p2_corr,seg1.p3_corr
    # units: s,Pa,Pa,Pa
    # softpcc: {"kind": "correction", "scenario": "e1_circle", "rate_hz": 250.0, "duration_s": 4.0, ...}

which :func:`read_program` checks against the run that reads it: the kind
(a program is not a correction, nor the other way round), the control rate,
and the duration (a correction must span the run exactly, a program at least
the run).  Files without the metadata line (written before it existed, or
by hand) are read by their columns (``seg<i>.p<j>`` accepted for both kinds)
and their ``t`` column, which must then say the same.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from softpcc.errors import SoftPCCError
from softpcc.model.names import input_names

KINDS = {"program": ("_cmd", "commanded pressure of bellow {j} of segment {i}, played as it is [Pa]"),
         "correction": ("_corr", "correction added to the model feedforward of bellow {j} of "
                                 "segment {i} [Pa]")}
"""The two kinds of file: column suffix and what a column means."""

META_PREFIX = "# softpcc:"


def column_names(robot, kind: str) -> list[str]:
    """The pressure columns of a file of ``kind`` (``seg1.p1_cmd`` or ``seg1.p1_corr``, ...)."""
    return [nm + KINDS[kind][0] for nm in input_names(robot)]


def write_program(path, U: np.ndarray, h: float, robot, kind: str, scenario: str,
                  note: str = "", **extra) -> Path:
    """Write a program or correction ``U`` (K, 3N) [Pa], row ``k`` at ``k h``, atomically.

    Parameters
    ----------
    kind : {"program", "correction"}
    scenario : str
        Name of the scenario it was made for (recorded, checked on reading).
    note : str
        What it is (``"correction of trial 3, the best"``), recorded.
    **extra
        More metadata, JSON-serialisable.
    """
    from softpcc.outputs.results import atomic_write_text, write_csv

    U = np.asarray(U, float)
    path = Path(path)
    names = column_names(robot, kind)
    t = np.arange(len(U)) * h
    meta = {"kind": kind, "scenario": scenario, "rate_hz": 1.0 / h,
            "duration_s": float(t[-1]) if len(t) else 0.0,
            "columns": {"t": "time from the start of the run [s]",
                        **{nm: KINDS[kind][1].format(i=k // 3 + 1, j=k % 3 + 1)
                           for k, nm in enumerate(names)}},
            "note": note, **extra}
    write_csv(path, {"t": t, **{nm: U[:, i] for i, nm in enumerate(names)}},
              {"t": "s", **{nm: "Pa" for nm in names}})
    lines = path.read_text(encoding="utf-8").split("\n")
    lines.insert(2, META_PREFIX + " " + json.dumps(meta))
    atomic_write_text(path, "\n".join(lines))
    return path


def read_meta(path) -> dict | None:
    """The metadata line of a program or correction file, or None."""
    with open(path, encoding="utf-8") as fh:
        fh.readline()  # the header
        for line in fh:
            if not line.startswith("#"):
                return None  # the data rows: no metadata before them
            if line.startswith(META_PREFIX):
                try:
                    return json.loads(line[len(META_PREFIX):])
                except ValueError:
                    raise SoftPCCError(f"{path}: the '{META_PREFIX}' line is not valid JSON") from None
    return None


def _check_meta(path, meta: dict, kind: str, h: float, duration: float, scenario) -> None:
    got = meta.get("kind")
    if got != kind:
        use = {"program": "[controller] program", "correction": "[controller] learned_feedforward"}
        raise SoftPCCError(f"{path}: a {got} file given as a {kind} (use it as {use.get(got, '?')})")
    rate = float(meta.get("rate_hz", 1.0 / h))
    if abs(rate * h - 1.0) > 1e-9:
        raise SoftPCCError(f"{path}: made at {rate:g} Hz, the run's control rate is {1.0 / h:g} Hz")
    _check_duration(path, float(meta.get("duration_s", duration)), kind, h, duration)
    if scenario is not None and meta.get("scenario") not in (None, scenario):
        raise SoftPCCError(f"{path}: made for scenario {meta['scenario']!r}, read by {scenario!r}")


def _check_duration(path, have: float, kind: str, h: float, duration: float) -> None:
    if kind == "correction" and abs(have - duration) > 0.5 * h:
        raise SoftPCCError(f"{path}: a correction of {have:g} s, the run lasts {duration:g} s "
                           "(a correction is learnt for one run's duration)")
    if kind == "program" and have < duration - 0.5 * h:
        raise SoftPCCError(f"{path}: a program of {have:g} s, the run lasts {duration:g} s")


def read_program(path, robot, h: float, duration: float, kind: str = "program",
                 scenario: str | None = None) -> np.ndarray:
    """A program or correction on the control grid (K, 3N) [Pa]: row ``k`` at ``k h``.

    Each value holds from its time to the next (zero-order hold), the last
    one to the end.  The metadata, when present, must be of ``kind``, at the
    control rate, of the run's ``duration`` (module docstring) and, with
    ``scenario``, made for it.

    Raises
    ------
    SoftPCCError
        One line naming the file, the row or column and what is wrong.
    """
    from softpcc.outputs.results import read_csv

    try:
        cols, units = read_csv(path)
        meta = read_meta(path)
    except (OSError, UnicodeDecodeError) as e:
        raise SoftPCCError(f"{path}: cannot read the {kind}: {getattr(e, 'strerror', None) or e}") from None
    if meta is not None:
        _check_meta(path, meta, kind, h, duration, scenario)
    names = _pressure_columns(path, cols, robot, kind)
    for nm in ["t"] + names:
        want = "s" if nm == "t" else "Pa"
        if units and units.get(nm, want) != want:
            raise SoftPCCError(f"{path}: column {nm}: unit {units[nm]!r}, expected {want!r}")
        v = cols[nm]
        if v.dtype.kind != "f":
            raise SoftPCCError(f"{path}: column {nm}: {str(v[0]) if v.size else 'empty'!r}... "
                               "is not a number")
        bad = np.flatnonzero(~np.isfinite(v))
        if bad.size:
            raise SoftPCCError(f"{path}: row {bad[0] + 1}, column {nm}: not a finite number")
    t = np.asarray(cols["t"], float)
    if t.size == 0 or t[0] != 0.0 or np.any(np.diff(t) <= 0):
        raise SoftPCCError(f"{path}: column t: must start at 0 and increase")
    if meta is None:
        _check_duration(path, float(t[-1]), kind, h, duration)
    if kind == "correction" and (len(t) < 2 or np.max(np.abs(np.diff(t) - h)) > 1e-6 * h):
        raise SoftPCCError(f"{path}: column t: a correction is on the control grid, step {h:g} s")
    U = np.stack([np.asarray(cols[nm], float) for nm in names], axis=1)
    grid = np.arange(int(round(duration / h)) + 1) * h
    return U[np.searchsorted(t, grid + 1e-9, side="right") - 1]


def _pressure_columns(path, cols, robot, kind: str) -> list[str]:
    """The file's pressure columns: the kind's names, or the bare ``seg<i>.p<j>`` of older files."""
    for names in (column_names(robot, kind), input_names(robot)):
        if all(nm in cols for nm in names):
            if "t" not in cols:
                raise SoftPCCError(f"{path}: column t: missing")
            return names
    other = [k for k in KINDS if k != kind][0]
    if all(nm in cols for nm in column_names(robot, other)):
        raise SoftPCCError(f"{path}: columns {column_names(robot, other)[0]}...: a {other} "
                           f"file given as a {kind}")
    want = ", ".join(["t"] + column_names(robot, kind))
    miss = next(nm for nm in column_names(robot, kind) if nm not in cols)
    raise SoftPCCError(f"{path}: column {miss}: missing (a {kind} for {robot.n_segments} "
                       f"segment(s) has {want})")
