"""The measured records of an identification: reading, validating, cutting into sets.

A record is a CSV in the format of ``results.csv`` (:mod:`softpcc.design.identify`
lists its columns); :func:`read_data` reads it into a :class:`DataSet`,
:func:`settled_sets` finds its quasi-static sets and :func:`step_windows`
the step responses between them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from softpcc.errors import SoftPCCError
from softpcc.model import names as names_mod
from softpcc.model.robot import Robot


@dataclass
class DataSet:
    """A measured record on a uniform grid (SI).

    Attributes
    ----------
    t : (K,) [s]
    u_cmd, p : (K, 3N) commanded and delivered pressures [Pa]
    tip : (K, 3) tip position [m]
    markers : (K, 3N) segment-end positions [m], or None (tip only)
    file : str
    """

    t: np.ndarray
    u_cmd: np.ndarray
    p: np.ndarray
    tip: np.ndarray
    markers: np.ndarray | None
    file: str

    @property
    def h(self) -> float:
        """Sampling period [s]."""
        return float(self.t[1] - self.t[0])

    def positions(self) -> np.ndarray:
        """What the statics compare: the markers if measured, else the tip (K, 3 or 3N)."""
        return self.markers if self.markers is not None else self.tip


def _bad(file, row, col, problem) -> SoftPCCError:
    where = f"row {row}, column {col}" if row is not None else f"column {col}"
    return SoftPCCError(f"{file}: {where}: {problem}")


def read_data(path, robot: Robot) -> DataSet:
    """Read and validate a measured data set (:mod:`softpcc.design.identify`'s docstring for the columns).

    Raises
    ------
    SoftPCCError
        One line naming the file, the row (1-based, data rows after the
        header and the units line) and the column: a missing column, a wrong
        or missing units line, a value that is not a finite number, a time
        column that is not uniform.
    """
    from softpcc.outputs.results import read_csv

    file = str(path)
    try:
        cols, units = read_csv(path)
    except (OSError, UnicodeDecodeError) as e:
        raise SoftPCCError(f"{file}: cannot read the data: {getattr(e, 'strerror', None) or e}") from None
    N = robot.n_segments
    unames = names_mod.input_names(robot)
    need = {"t": "s", "x": "m", "y": "m", "z": "m"}
    need.update({f"{u}_cmd": "Pa" for u in unames})
    need.update({u: "Pa" for u in unames})
    mk = [f"cam.seg{i}.end.{c}" for i in range(1, N + 1) for c in "xyz"]
    has_markers = all(m in cols for m in mk)
    want = dict(need, **({m: "m" for m in mk} if has_markers else {}))
    if not units:
        raise _bad(file, None, "t", "no units line ('# units: s,...' after the header, as results.csv has)")
    for nm, unit in want.items():
        if nm not in cols:
            raise _bad(file, None, nm, f"missing (needed: t, x, y, z, seg<i>.p<j>_cmd, seg<i>.p<j> "
                                       f"for {N} segment(s))")
        if units.get(nm) != unit:
            raise _bad(file, None, nm, f"unit {units.get(nm)!r} in the units line, expected {unit!r}")
        v = cols[nm]
        if v.dtype.kind not in "f":
            bad = next(i for i, x in enumerate(v) if not _is_float(x))
            raise _bad(file, bad + 1, nm, f"value {v[bad]!r} is not a number")
        nan = np.flatnonzero(~np.isfinite(v))
        if nan.size:
            raise _bad(file, nan[0] + 1, nm, f"value {v[nan[0]]!r} is not a finite number")
    t = cols["t"]
    if t.size < 3:
        raise _bad(file, None, "t", f"{t.size} rows; a data set needs many")
    dt = np.diff(t)
    h = float(np.median(dt))
    off = np.flatnonzero(np.abs(dt - h) > 1e-6 * max(h, 1e-12) + 1e-12)
    if not h > 0 or off.size:
        r = int(off[0]) + 2 if off.size else 2
        raise _bad(file, r, "t", f"time step {dt[r - 2]!r} s; the rows must be uniformly spaced")

    def block(names):
        return np.stack([cols[c] for c in names], axis=1)

    return DataSet(t, block([f"{u}_cmd" for u in unames]), block(unames),
                   block(["x", "y", "z"]), block(mk) if has_markers else None, file)


def _is_float(x) -> bool:
    try:
        float(x)
        return True
    except ValueError:
        return False


@dataclass
class SettledSet:
    """One quasi-static set: its rows and averages over the settled part."""

    start: int
    """First row of the constant command."""
    settled: slice
    """Rows averaged."""
    u: np.ndarray
    """Mean delivered pressures [Pa]."""
    y: np.ndarray
    """Mean measured positions (markers or tip) [m]."""
    spread: float
    """Largest standard deviation of a position coordinate over the settled rows [m]."""


def settled_sets(data: DataSet, min_hold: float = 1.0, settle_fraction: float = 0.2,
                 pressure_tol: float = 20.0) -> list[SettledSet]:
    """The quasi-static sets in a record: runs of constant command held at least ``min_hold``.

    The settled part of a run is its last ``settle_fraction``, from where the
    delivered pressures have also come within ``pressure_tol`` [Pa] of their
    final values; runs whose settled part is empty are dropped.
    """
    U = data.u_cmd
    change = np.flatnonzero(np.any(np.abs(np.diff(U, axis=0)) > 1e-9, axis=1)) + 1
    starts = np.r_[0, change]
    ends = np.r_[change, len(U)]
    hold = int(round(min_hold / data.h))
    Y = data.positions()
    out = []
    for s, e in zip(starts, ends):
        if e - s < hold:
            continue
        s2 = s + int((e - s) * (1.0 - settle_fraction))
        P = data.p[s2:e]
        near = np.all(np.abs(P - P[-1]) <= pressure_tol, axis=1)
        first = s2 + int(np.argmax(near)) if near.any() else e
        if e - first < 3:
            continue
        sl = slice(first, e)
        out.append(SettledSet(int(s), sl, data.p[sl].mean(axis=0), Y[sl].mean(axis=0),
                              float(Y[sl].std(axis=0).max())))
    return out


def step_windows(data: DataSet, sets: list, length: float = 0.4) -> list[tuple[int, int]]:
    """Rows ``(k0, k1)`` of each step response: from the last row at rest to ``length`` later.

    A window starts where the delivered pressures begin to move after a
    set's command change, the robot still settled on the previous set.
    """
    W = int(round(length / data.h))
    out = []
    for a, b in zip(sets[:-1], sets[1:]):
        if a.settled.stop != b.start:  # the previous set must have held until the change
            continue
        moved = np.flatnonzero(np.any(np.abs(data.p[b.start:] - data.p[b.start]) > 1.0, axis=1))
        if not moved.size:
            continue
        k0 = b.start + int(moved[0]) - 1
        if k0 + W < len(data.t):
            out.append((k0, k0 + W))
    return out
