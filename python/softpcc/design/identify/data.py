"""The measured records of an identification: reading, validating, cutting into sets.

A record is a CSV in the format of ``results.csv`` (:mod:`softpcc.design.identify`
lists its columns), as a robot logs it (:func:`read_log`: units, rates, gaps);
:func:`read_data` reads it into a :class:`DataSet`,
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
    p_modelled: bool = False
    """The delivered pressures were not logged: modelled from the commands."""
    notes: list = None
    """What :func:`read_log` did to the log (resampled, converted, modelled)."""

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


UNITS = {"s": {"s": 1.0, "ms": 1e-3},
         "m": {"m": 1.0, "cm": 1e-2, "mm": 1e-3},
         "Pa": {"Pa": 1.0, "hPa": 1e2, "kPa": 1e3, "mbar": 1e2, "bar": 1e5, "MPa": 1e6}}
"""The units a log may give per quantity (in its ``# units:`` line) and their factor to SI."""


@dataclass
class Log:
    """A robot's log read into SI on a uniform grid (:func:`read_log`).

    Attributes
    ----------
    t : (K,) [s] the grid
    u_cmd : (K, 3N) commanded pressures [Pa] (held between samples)
    p : (K, 3N) delivered pressures [Pa] (measured, or modelled: ``p_modelled``)
    tip : (K, 3) tip position [m] (interpolated between samples)
    markers : (K, 3N) segment ends [m], or None
    raw_t, raw_tip, raw_markers : the rows as logged (SI, blank cells NaN)
    notes : list of str
        What was done to the log (resampled, modelled, converted).
    """

    file: str
    t: np.ndarray
    u_cmd: np.ndarray
    p: np.ndarray
    tip: np.ndarray
    markers: np.ndarray | None
    raw_t: np.ndarray
    raw_tip: np.ndarray
    raw_markers: np.ndarray | None
    p_modelled: bool = False
    notes: list = None


def read_log(source, robot: Robot, h: float | None = None, file: str | None = None,
             need_delivered: bool = True, regulator=None) -> Log:
    """Read a robot's log as hardware writes it: units converted, resampled onto a uniform grid.

    Parameters
    ----------
    source : path or mapping of column name to array
        The CSV (a header, a ``# units:`` line, the columns of
        :mod:`softpcc.design.identify`'s docstring), or its columns (a run's
        signals, already SI: no units line needed).
    h : float, optional
        The grid's step [s] (the control period); default the log's median step.
    need_delivered : bool
        Refuse a log without the delivered pressures ``seg<i>.p<j>``;
        otherwise (and with ``regulator``) they are modelled from the commands.
    regulator : dict, optional
        ``delay, tau, sample_rate, rate_limit`` of the regulator model
        (:func:`softpcc.design.identify.fit.regulator_response`) for a log
        without delivered pressures.

    What a log may be:

    * units ``s``/``ms``, ``m``/``cm``/``mm``, ``Pa``/``kPa``/``bar``/... in
      its units line (converted to SI); a value whose magnitude does not fit
      its unit (pressures of tens where the regulators reach tens of
      thousands of Pa, positions of hundreds of metres) is refused with a hint;
    * rows not uniformly spaced, or samples dropped: the log is resampled
      onto the grid (commands held, positions and pressures interpolated
      linearly), with a note;
    * sensors at their own rates (a 30-120 Hz motion capture): blank cells
      in the position columns between their samples, interpolated onto the
      grid (``raw_*`` keep the samples as logged);
    * no delivered pressures: modelled from the commands (a note says so).

    Raises
    ------
    SoftPCCError
        One line naming the file, the row (1-based, data rows after the
        header and the units line) and the column.
    """
    cols, units, file = _columns(source, file)
    N = robot.n_segments
    unames = names_mod.input_names(robot)
    cmd = [f"{u}_cmd" for u in unames]
    mk = [f"cam.seg{i}.end.{c}" for i in range(1, N + 1) for c in "xyz"]
    has_m = all(m in cols for m in mk)
    has_p = any(u in cols for u in unames)  # then all of them
    need = {"t": "s", "x": "m", "y": "m", "z": "m", **{c: "Pa" for c in cmd}}
    if has_p or need_delivered:
        need.update({u: "Pa" for u in unames})
    if has_m:
        need.update({m: "m" for m in mk})
    notes = []
    for nm in need:
        if nm not in cols:
            raise _bad(file, None, nm, f"missing (needed: t, x, y, z, seg<i>.p<j>_cmd, seg<i>.p<j> "
                                       f"for {N} segment(s))")
    conv = []
    si = {nm: _si_column(file, nm, cols[nm], units, need[nm], conv) for nm in need}
    for a, b in sorted({(a, b) for a, b, _ in conv}):
        which = [nm for x, y, nm in conv if (x, y) == (a, b)]
        notes.append(f"{a} converted to {b}: column{'s' if len(which) > 1 else ''} "
                     f"{', '.join(which[:4])}{', ...' if len(which) > 4 else ''}")
    _check_magnitudes(file, si, robot, cmd + [u for u in unames if u in si], ["x", "y", "z"] + mk)
    t = _check_time(file, si["t"])
    for nm in cmd + [u for u in unames if u in si]:
        nan = np.flatnonzero(~np.isfinite(si[nm]))
        if nan.size:
            raise _bad(file, nan[0] + 1, nm, f"value {_show(cols[nm][nan[0]])} is not a finite number")
    grid, note = _grid(file, t, h)
    if note:
        notes.append(note)
    U = np.stack([_held(t, si[c], grid) for c in cmd], axis=1)
    raw_tip = np.stack([si[c] for c in "xyz"], axis=1)
    raw_m = np.stack([si[m] for m in mk], axis=1) if has_m else None
    for nm, X in (("x, y, z", raw_tip), ("cam.seg<i>.end.*", raw_m)):
        if X is not None and not np.all(np.isfinite(X)):
            seen = np.flatnonzero(np.all(np.isfinite(X), axis=1))
            if seen.size < 2:
                raise _bad(file, None, nm.split(",")[0], f"{seen.size} row(s) with values")
            rate = (seen.size - 1) / (t[seen[-1]] - t[seen[0]])
            notes.append(f"columns {nm}: {seen.size} of {len(t)} rows measured (about {rate:.3g} Hz), "
                         "interpolated onto the grid")
    tip = _interpolated(raw_tip, t, grid)
    markers = _interpolated(raw_m, t, grid) if has_m else None
    if has_p:
        P = np.stack([_interpolated(si[u][:, None], t, grid)[:, 0] for u in unames], axis=1)
    elif regulator is None:  # not needed (learning): none
        P = None
    else:
        P = _modelled_delivery(file, U, grid, regulator)
        notes.append("no delivered pressures seg<i>.p<j>: modelled from the commands by the "
                     f"regulator model (delay {regulator['delay']:g} s, lag {regulator['tau']:g} s)")
    return Log(file, grid, U, P, tip, markers, t, raw_tip, raw_m, P is not None and not has_p, notes)


def _columns(source, file) -> tuple[dict, dict, str]:
    from softpcc.outputs.results import read_csv

    if isinstance(source, dict) or hasattr(source, "keys"):
        return {k: np.asarray(v) for k, v in source.items()}, None, file or "the record"
    file = file or str(source)
    try:
        cols, units = read_csv(source)
    except (OSError, UnicodeDecodeError) as e:
        raise SoftPCCError(f"{file}: cannot read the data: {getattr(e, 'strerror', None) or e}") from None
    if not units:
        raise _bad(file, None, "t", "no units line ('# units: s,...' after the header, as results.csv has)")
    return cols, units, file


def _show(v) -> str:
    """A cell's value as the log has it (no NumPy repr)."""
    if isinstance(v, (str, np.str_)):
        return repr(str(v))
    return repr(float(v))


def _si_column(file, nm, v, units, quantity, notes) -> np.ndarray:
    """A column as floats in SI: blank cells NaN, the units line's unit converted."""
    if v.dtype.kind != "f":
        out = np.empty(len(v))
        for i, x in enumerate(v):
            x = str(x).strip()
            if x == "":
                out[i] = np.nan
            elif _is_float(x):
                out[i] = float(x)
            else:
                raise _bad(file, i + 1, nm, f"value {x!r} is not a number")
        v = out
    v = np.asarray(v, float)
    if units is None:
        return v
    unit = units.get(nm, "")
    table = UNITS[quantity]
    if unit not in table:
        allowed = ", ".join(repr(u) for u in table)
        raise _bad(file, None, nm, f"unit {unit!r} in the units line, expected one of {allowed}")
    if unit != quantity:
        notes.append((unit, quantity, nm))
    return v * table[unit]


def _check_magnitudes(file, si, robot, pressures, lengths) -> None:
    """Refuse a column whose values cannot be in the unit its units line says."""
    span = max(robot.p_max, -robot.p_min)
    for nm in pressures:
        top = float(np.nanmax(np.abs(si[nm]))) if np.isfinite(si[nm]).any() else 0.0
        if top > 20 * span or 0 < top < span / 500:
            raise _bad(file, None, nm, f"values reach {top:.4g} Pa, the regulators' range is "
                                       f"{robot.p_min:g}..{robot.p_max:g} Pa: is its unit in the "
                                       "units line right (Pa, kPa, bar)?")
    L = robot.total_length
    for nm in lengths:
        if nm not in si:
            continue
        top = float(np.nanmax(np.abs(si[nm]))) if np.isfinite(si[nm]).any() else 0.0
        if top > 20 * L:
            raise _bad(file, None, nm, f"values reach {top:.4g} m, the robot is {L:g} m long: "
                                       "is its unit in the units line right (m, mm)?")
    tip = np.stack([si[c] for c in "xyz"], axis=1)
    reach = np.linalg.norm(tip, axis=1)
    reach = float(np.nanmax(reach)) if np.isfinite(reach).any() else 0.0
    if 0 < reach < L / 50:
        raise _bad(file, None, "x", f"the tip is never more than {reach:.4g} m from the base, the "
                                    f"robot is {L:g} m long: is the unit in the units line right (m, mm)?")


def _check_time(file, t) -> np.ndarray:
    bad = np.flatnonzero(~np.isfinite(t))
    if bad.size:
        raise _bad(file, bad[0] + 1, "t", "not a finite number")
    if t.size < 3:
        raise _bad(file, None, "t", f"{t.size} rows; a data set needs many")
    dt = np.diff(t)
    back = np.flatnonzero(dt <= 0)
    if back.size:
        r = int(back[0]) + 2
        what = "repeats" if dt[back[0]] == 0 else "goes back to"
        raise _bad(file, r, "t", f"{what} {float(t[r - 1]):.6g} s after {float(t[r - 2]):.6g} s: "
                                 "the rows must be in time order (sort the log by t)")
    if float(np.median(dt)) > 0.5:
        raise _bad(file, None, "t", f"median step {float(np.median(dt)):.4g} s: is the time in "
                                    "ms while the units line says s?")
    return t


def _grid(file, t, h) -> tuple[np.ndarray, str | None]:
    """The uniform grid (and a note when the log is resampled onto it)."""
    dt = np.diff(t)
    step = float(np.median(dt)) if h is None else float(h)
    uniform = np.max(np.abs(dt - step)) <= 1e-6 * step + 1e-12
    if uniform:
        return t, None
    K = int(np.floor((t[-1] - t[0]) / step + 0.5)) + 1  # to the grid point nearest the last row
    grid = t[0] + np.arange(K) * step
    gaps = int(np.sum(dt > 1.5 * step))
    return grid, (f"column t: rows not uniformly spaced (steps {float(dt.min()):.4g} to "
                  f"{float(dt.max()):.4g} s, {gaps} gap(s) over 1.5 steps): resampled onto a "
                  f"grid of {step:g} s ({K} rows)")


def _held(t, v, grid) -> np.ndarray:
    """At each grid time the value of the nearest logged row: commands are piecewise constant,
    switched at control instants that a jittered time stamp moves by less than half a step."""
    if len(grid) == len(t) and np.array_equal(grid, t):
        return v
    i = np.clip(np.searchsorted(t, grid), 1, len(t) - 1)
    nearer_left = grid - t[i - 1] <= t[i] - grid
    return v[np.where(nearer_left, i - 1, i)]


def _interpolated(X, t, grid) -> np.ndarray:
    """Linear interpolation of each column over its finite samples (NaN more than half a
    grid step outside them; within it, the end value)."""
    if X is None:
        return None
    if len(grid) == len(t) and np.array_equal(grid, t) and np.all(np.isfinite(X)):
        return X
    half = 0.5 * (grid[1] - grid[0]) if len(grid) > 1 else 0.0
    out = np.full((len(grid), X.shape[1]), np.nan)
    for j in range(X.shape[1]):
        ok = np.isfinite(X[:, j])
        if ok.sum() >= 2:
            inside = (grid >= t[ok][0] - half) & (grid <= t[ok][-1] + half)
            out[inside, j] = np.interp(grid[inside], t[ok], X[ok, j])
    return out


def _modelled_delivery(file, U, grid, regulator) -> np.ndarray:
    from softpcc.design.identify.regulator import regulator_response

    if regulator is None:
        raise _bad(file, None, "seg1.p1", "missing (the delivered pressures; without them "
                                          "the regulator model needs the scenario's [regulator])")
    h = float(grid[1] - grid[0])
    try:
        return regulator_response(U, h, regulator["delay"], regulator["tau"],
                                  regulator["sample_rate"], regulator["rate_limit"])
    except SoftPCCError as e:
        raise SoftPCCError(f"{file}: {e}") from None


def read_data(path, robot: Robot, regulator=None) -> DataSet:
    """Read a measured data set (:func:`read_log`) for identification.

    Rows where a position is not measured at the log's ends (a camera that
    starts late) are dropped.  With ``regulator`` (:func:`read_log`) a log
    without delivered pressures is accepted: they are modelled from the
    commands (``DataSet.notes`` says so; the regulator is then not identified).

    Raises
    ------
    SoftPCCError
        One line naming the file, the row (1-based, data rows after the
        header and the units line) and the column: a missing column, a wrong
        or missing units line, a value that is not a finite number, a time
        column out of order, a magnitude its unit cannot have.
    """
    log = read_log(path, robot, need_delivered=regulator is None, regulator=regulator)
    Y = log.tip if log.markers is None else np.hstack([log.tip, log.markers])
    ok = np.flatnonzero(np.all(np.isfinite(Y), axis=1))
    sl = slice(int(ok[0]), int(ok[-1]) + 1) if ok.size else slice(0, 0)
    if ok.size < 3:
        raise _bad(log.file, None, "x", "fewer than 3 rows with the positions measured")
    notes = list(log.notes)
    if sl.start > 0 or sl.stop < len(log.t):
        notes.append(f"rows before {log.t[sl.start]:g} s or after {log.t[sl.stop - 1]:g} s "
                     "without positions dropped")
    return DataSet(log.t[sl], log.u_cmd[sl], log.p[sl], log.tip[sl],
                   None if log.markers is None else log.markers[sl], log.file,
                   log.p_modelled, notes)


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
