"""Identify the robot's model from measurements (``softpcc identify``).

Input: a CSV in the format of ``results.csv`` (a header, a ``# units:`` line,
the columns ``t`` [s], the commanded and delivered bellow pressures
``seg<i>.p<j>_cmd``, ``seg<i>.p<j>`` [Pa], the tip position ``x, y, z``
[m] and, optionally, the camera's segment-end markers
``cam.seg<i>.end.{x,y,z}`` [m]).  Any run of ``softpcc run`` is valid input;
:func:`experiment_program` writes the pressure program of an identification
experiment (quasi-static sets spanning the workspace, then a dynamic
excitation) that a robot, or ``softpcc run`` on the simulated plant, plays.

Three least-squares problems, each solved by Gauss-Newton with a
Levenberg-Marquardt safeguard on residuals and exact Jacobians from CasADi
(the model's equations are :mod:`softpcc.model.dynamics`, nothing is copied):

* **statics** (:func:`fit_statics`): the quasi-static sets.  A set is a
  stretch of constant command held until the robot settles; its delivered
  pressures and marker positions are averaged over the settled part.  For
  parameters ``theta`` each set's configuration solves
  ``G(q) + K(q) = H u`` (:meth:`Dynamics.equilibrium`); the residual is
  predicted minus measured marker positions, and the Jacobian follows from
  the implicit function theorem, ``dq/dtheta = -(dF/dq)^-1 dF/dtheta``.
  Parameters: per segment the bellows map (``bellow_area``, ``bellow_offset``:
  the paper's alpha_1 = A L0 and alpha_2 = A L0 r_b) and the stiffness law
  (``a1, a2`` elongation, ``a4, a5`` bending).
* **regulator** (:func:`fit_regulator`): delay ``d`` and lag ``tau`` from
  commanded vs delivered pressure.  With the command held over each control
  step ``h``, the delivered pressure of a first-order lag obeys exactly
  ``p[k+1] = a p[k] + c1 u[k-m-1] + c2 u[k-m]``, ``m = floor(d/h)``,
  ``delta = d - m h``, ``a = exp(-h/tau)``, ``c2 = 1 - exp(-(h-delta)/tau)``,
  ``c1 = 1 - a - c2``: a one-step-ahead (equation-error) residual, exact for
  noise-free delivered pressures, smooth in ``(d, tau)`` between grid points
  and continuous across them.
* **damping** (:func:`fit_damping`): the step responses between the sets,
  multiple shooting with one shooting interval per step: each interval
  starts at rest (the robot settled on the previous set) from a node
  configuration that is itself a decision variable, and is integrated by the
  plant's own implicit-midpoint step (:func:`softpcc.model.plant.implicit_midpoint`)
  under the measured delivered pressures; residual: predicted minus measured
  tip positions at every control step.  Parameters: ``damping_strain`` and
  ``damping_curvature`` per segment.

Standard errors: ``sqrt(diag(s^2 (J^T J)^-1))`` with ``J`` the Jacobian at
the optimum and ``s^2 = |r|^2 / (m - p)``.  Identifiability: the singular
values of ``J`` with each column scaled by its parameter's value (a
relative change); a direction whose singular value is below
``1e-7`` of the largest cannot be identified from the data set, and the
parameters that dominate it are reported (e.g. a scale that only appears as a
ratio).  Such directions are held at their start values (truncated SVD step).

The mass (weighed) and the rest length (measured) are not estimated: with
gravity the only absolute force in the statics, the bellows map and the
stiffness are identified relative to the weight (see :func:`identify`'s
report).
"""

from __future__ import annotations

import math
from functools import lru_cache
from dataclasses import dataclass, field
from pathlib import Path

import casadi as ca
import numpy as np

from softpcc.errors import SoftPCCError
from softpcc.model import dynamics as dyn_mod
from softpcc.model import plant as plant_mod
from softpcc.model import names as names_mod
from softpcc.model.robot import Robot

STATIC_PARAMETERS = ("bellow_area", "bellow_offset", "a1", "a2", "a4", "a5")
"""Per-segment parameters the statics estimate."""
DAMPING_PARAMETERS = ("damping_strain", "damping_curvature")
"""Per-segment parameters the step responses estimate."""
MIN_SETTLED_SETS = 6
"""Fewest settled quasi-static sets identify accepts."""
RANK_TOL = 1e-7
"""Relative singular value below which a direction counts as not identifiable."""


# ---------------------------------------------------------------------------
# data
# ---------------------------------------------------------------------------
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
    """Read and validate a measured data set (module docstring for the columns).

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


# ---------------------------------------------------------------------------
# least squares
# ---------------------------------------------------------------------------
@dataclass
class Estimate:
    """One least-squares fit.

    Attributes
    ----------
    names : list of str
    values, start, se : (p,) estimates, start values, standard errors
    rms_residual : float
        RMS of the residuals (their unit: ``residual_unit``).
    residual_unit : str
    singular_values : (p,) of the Jacobian with columns scaled by the values
    not_identifiable : list of dict
        Per unidentifiable direction: its relative singular value and the
        parameters that dominate it (loadings).
    iterations : int
    residuals : (m,) at the optimum
    cov : (p, p) covariance of the estimates (absolute units; the square of ``se``
        on its diagonal), ``s^2 (J^T J)^-1`` on the identifiable part
    """

    names: list
    values: np.ndarray
    start: np.ndarray
    se: np.ndarray
    rms_residual: float
    residual_unit: str
    singular_values: np.ndarray
    not_identifiable: list
    iterations: int
    residuals: np.ndarray = field(repr=False, default=None)
    _weak: dict = field(repr=False, default_factory=dict)
    cov: np.ndarray = field(repr=False, default=None)

    def to_dict(self) -> dict:
        return {
            "parameters": {nm: {"value": float(v), "se": float(s), "start": float(s0),
                                "relative_se": float(s / abs(v)) if v else math.inf}
                           for nm, v, s, s0 in zip(self.names, self.values, self.se, self.start)},
            "rms_residual": self.rms_residual, "residual_unit": self.residual_unit,
            "singular_values_scaled": [float(x) for x in self.singular_values],
            "condition_number": float(self.singular_values[0] / max(self.singular_values[-1], 1e-300)),
            "not_identifiable": self.not_identifiable,
            "weakest_direction": self.weakest_direction(), "iterations": self.iterations,
            "covariance": None if self.cov is None else np.asarray(self.cov, float).tolist(),
        }

    def weakest_direction(self) -> dict:
        """The least determined combination of (relative) parameters: its singular value and loadings."""
        if self.residuals is None or not len(self.names):
            return {}
        return {"relative_singular_value": float(self.singular_values[-1]),
                "direction": self._weak}


def gauss_newton(fun, x0: np.ndarray, names: list, unit: str, max_iter: int = 40,
                 tol: float = 1e-10, scale: np.ndarray | None = None) -> Estimate:
    """Levenberg-Marquardt on ``fun(x) -> (r, J)``; standard errors and identifiability at the end.

    Steps are taken in relative parameters ``x = x0 (1 + z)`` (``scale``
    overrides ``|x0|``); directions whose scaled singular value is below
    :data:`RANK_TOL` of the largest are not moved (truncated SVD).
    """
    x = np.array(x0, float)
    S = np.abs(x0) if scale is None else np.asarray(scale, float)
    S = np.where(S > 0, S, 1.0)
    r, J = fun(x)
    cost = float(r @ r)
    lam = 1e-6
    it = 0
    for it in range(1, max_iter + 1):
        Js = J * S
        U, sv, Vt = np.linalg.svd(Js, full_matrices=False)
        keep = sv > RANK_TOL * sv[0]
        g = U[:, keep].T @ r
        while True:
            dz = -Vt[keep].T @ (sv[keep] * g / (sv[keep] ** 2 + lam * sv[0] ** 2))
            xn = x + S * dz
            try:
                rn, Jn = fun(xn)
                cn = float(rn @ rn)
            except SoftPCCError:
                cn = math.inf
            if cn <= cost:
                break
            lam *= 10.0
            if lam > 1e6:
                break
        if not cn <= cost:
            break
        rel = abs(cost - cn) / max(cost, 1e-300)
        x, r, J, cost = xn, rn, Jn, cn
        lam = max(lam / 10.0, 1e-12)
        if rel < tol or np.max(np.abs(dz)) < 1e-12:
            break
    return _finish(x, np.array(x0, float), r, J, names, unit, it, S)


def _finish(x, x0, r, J, names, unit, it, S) -> Estimate:
    m, p = J.shape
    Js = J * S
    U, sv, Vt = np.linalg.svd(Js, full_matrices=False)
    keep = sv > RANK_TOL * sv[0]
    s2 = float(r @ r) / max(m - int(keep.sum()), 1)
    # covariance of the identifiable part (pseudo-inverse): scaled back
    cov_z = (Vt[keep].T / sv[keep] ** 2) @ Vt[keep] * s2
    se = np.sqrt(np.maximum(np.diag(cov_z), 0.0)) * S
    notid = []
    for k in np.flatnonzero(~keep):
        v = Vt[k]
        order = np.argsort(-np.abs(v))
        load = {names[j]: round(float(v[j]), 4) for j in order if abs(v[j]) > 0.1}
        notid.append({"relative_singular_value": float(sv[k] / sv[0]), "direction": load})
        se[np.abs(v) > 0.1] = math.inf
    rms = float(np.sqrt(np.mean(r ** 2))) if m else math.nan
    v = Vt[-1] * np.sign(Vt[-1][np.argmax(np.abs(Vt[-1]))])
    weak = {names[j]: round(float(v[j]), 4) for j in np.argsort(-np.abs(v)) if abs(v[j]) > 0.05}
    cov = cov_z * S[:, None] * S[None, :]
    return Estimate(list(names), x, x0, se, rms, unit, sv / sv[0], notid, it, r, weak, cov)


# ---------------------------------------------------------------------------
# statics
# ---------------------------------------------------------------------------
def _free_indices(robot: Robot, per_segment: tuple) -> tuple[list, list]:
    names, idx = [], []
    for i in range(1, robot.n_segments + 1):
        for nm in per_segment:
            full = f"seg{i}.{nm}"
            names.append(full)
            idx.append(dyn_mod.param_index(robot, full))
    return names, idx


def _static_functions(robot: Robot, use_markers: bool) -> ca.Function:
    """``(q, u, p) -> (F, dF/dq, dF/dp, y, dy/dq, dy/dp)``, ``F = G + K - H u``, ``y`` the markers/tip."""
    dyn = dyn_mod.dynamics(robot)
    S = dyn.sym
    F = S.G + S.K - S.H @ S.u
    y = ca.vertcat(*[e[0] for e in S.ends]) if use_markers else S.ends[-1][0]
    return ca.Function("statics", [S.q, S.u, S.p],
                       [F, ca.jacobian(F, S.q), ca.jacobian(F, S.p), y,
                        ca.jacobian(y, S.q), ca.jacobian(y, S.p)])


def fit_statics(robot: Robot, sets: list, use_markers: bool, p0: np.ndarray | None = None,
                free: tuple = STATIC_PARAMETERS) -> tuple[Estimate, np.ndarray]:
    """Least squares of marker positions over the quasi-static equilibria.

    Returns
    -------
    Estimate, and the full parameter vector at the optimum.
    """
    dyn = dyn_mod.dynamics(robot)
    base = dyn.p0.copy() if p0 is None else np.array(p0, float)
    names, idx = _free_indices(robot, free)
    f = _static_functions(robot, use_markers)
    Y = np.concatenate([s.y for s in sets])
    qs = [None] * len(sets)

    def fun(theta):
        p = base.copy()
        p[idx] = theta
        r, J = [], []
        for j, s in enumerate(sets):
            qs[j] = _equilibrium(dyn, s.u, p, qs[j])
            F, Fq, Fp, y, yq, yp = (np.asarray(a) for a in f(qs[j], s.u, p))
            dq = -np.linalg.solve(Fq, Fp[:, idx])
            r.append(y.ravel())
            J.append(yq @ dq + yp[:, idx])
        return np.concatenate(r) - Y, np.vstack(J)

    est = gauss_newton(fun, base[idx], names, "m")
    p = base.copy()
    p[idx] = est.values
    return est, p


def _equilibrium(dyn, u, p, q_warm):
    if q_warm is not None:
        try:
            return dyn.equilibrium(u, p, q0=q_warm, continuation=1)
        except SoftPCCError:
            pass
    return dyn.equilibrium(u, p)


# ---------------------------------------------------------------------------
# regulator
# ---------------------------------------------------------------------------
def _lag_coefficients() -> ca.Function:
    """One regulator sample ``1/fs`` of the lag: ``p+ = a p + c1 v_old + c2 v_new`` and d/d(d, tau)."""
    d, tau, dt, m = ca.SX.sym("d"), ca.SX.sym("tau"), ca.SX.sym("dt"), ca.SX.sym("m")
    delta = d - m * dt  # m = floor(d/dt) is given: its derivative is zero
    a = ca.exp(-dt / tau)
    c2 = 1 - ca.exp(-(dt - delta) / tau)
    c = ca.vertcat(a, 1 - a - c2, c2)
    th = ca.vertcat(d, tau)
    return ca.Function("lag", [th, dt, m], [c, ca.jacobian(c, th)])


def rate_limited(u: np.ndarray, sub: int, rate: float, fs: float) -> np.ndarray:
    """The command on the regulator's sample grid (``sub`` samples per row), rate-limited.

    The regulator limits the rate of its delayed set point; a delay and a
    rate limiter on the same sample grid commute, so the limited command is
    computed once, before the delay (which is what is estimated).
    """
    v = np.repeat(u, sub, axis=0)
    dmax = rate / fs
    out = np.empty_like(v)
    r = v[0].copy()
    for i in range(len(v)):
        r += np.clip(v[i] - r, -dmax, dmax)
        out[i] = r
    return out


def fit_regulator(data: DataSet, delay0: float = 0.1, tau0: float = 0.03,
                  sample_rate: float = 1000.0, rate_limit: float = 2e6) -> Estimate:
    """Regulator delay and first-order lag from commanded vs delivered pressure.

    The regulator samples the command at ``sample_rate`` and limits the rate
    of its set point to ``rate_limit`` (both known, from its data sheet or
    the scenario's ``[regulator]``).  On that grid (``dt = 1/fs``) the lag
    obeys ``p[i+1] = a p[i] + c1 v[i-m-1] + c2 v[i-m]`` (module docstring);
    a data row spans ``sub = h fs`` samples, so the one-step-ahead prediction
    of a row is that recursion composed ``sub`` times from the measured
    ``p`` at the row before.
    """
    h = data.h
    sub = int(round(h * sample_rate))
    if sub < 1 or abs(sub - h * sample_rate) > 1e-6:
        raise SoftPCCError(f"{data.file}: column t: step {h!r} s is not a multiple of the "
                           f"regulator's sample period 1/{sample_rate:g} s")
    dt = 1.0 / sample_rate
    U, P = data.u_cmd, data.p
    if not np.any(np.abs(np.diff(U, axis=0)) > 0):
        raise SoftPCCError(f"{data.file}: columns seg<i>.p<j>_cmd: the command never changes; "
                           "the regulator cannot be identified")
    V = rate_limited(U, sub, rate_limit, sample_rate)
    coef = _lag_coefficients()
    K = len(U)

    def fun(th):
        d, tau = float(th[0]), float(th[1])
        if not (d >= 0 and tau > 0):
            raise SoftPCCError("regulator parameters out of range")
        m = math.floor(d / dt + 1e-9)
        c, dc = (np.asarray(x) for x in coef(th, dt, m))
        a, c1, c2 = c.ravel()
        ks = np.arange((m + 1) // sub + 1, K - 1)
        pred = P[ks].copy()
        dpred = [np.zeros_like(pred), np.zeros_like(pred)]
        for s_ in range(sub):  # compose the sub-steps: p <- a p + c1 v_old + c2 v_new
            i = ks * sub + s_
            vo, vn = V[i - m - 1], V[i - m]
            for j in range(2):
                dpred[j] = dc[0, j] * pred + a * dpred[j] + dc[1, j] * vo + dc[2, j] * vn
            pred = a * pred + c1 * vo + c2 * vn
        r = (pred - P[ks + 1]).ravel()
        return r, np.stack([dp.ravel() for dp in dpred], axis=1)

    return gauss_newton(fun, np.array([delay0, tau0]), ["regulator.delay", "regulator.tau"], "Pa",
                        max_iter=60)


# ---------------------------------------------------------------------------
# damping: multiple shooting over the step responses
# ---------------------------------------------------------------------------
@lru_cache(maxsize=8)
def _step_sensitivity(robot: Robot):
    """``(x, u, p, h) -> (x+, dx+/dx, dx+/dp, tip(x+), dtip/dx, dtip/dp)``: one plant step, native.

    The plant's own implicit-midpoint step with its exact Jacobians,
    compiled (:class:`softpcc.native.NativeFunction`); shooting sensitivities
    are chained from these step by step (forward mode: few parameters, many
    steps).
    """
    from softpcc.native import NativeFunction

    dyn = dyn_mod.dynamics(robot)
    n = dyn.n
    step = plant_mod.implicit_midpoint(robot)
    x, u, p, h = (ca.MX.sym("x", 2 * n), ca.MX.sym("u", dyn.nu), ca.MX.sym("p", len(dyn.p0)),
                  ca.MX.sym("h"))
    # derivatives only with respect to the damping parameters: a quarter of the work
    _, idx = _free_indices(robot, DAMPING_PARAMETERS)
    th = ca.MX.sym("th", len(idx))
    pf = ca.vertcat(*[th[idx.index(i)] if i in idx else p[i] for i in range(len(dyn.p0))])
    xn = step(x, u, pf, h)[0]
    fk = ca.Function("tip", [dyn.sym.q, dyn.sym.p], [dyn.sym.ends[-1][0]])
    y = fk(xn[:n], pf)
    f = ca.Function("step_sens", [x, u, th, p, h],
                    [xn, ca.jacobian(xn, x), ca.jacobian(xn, th), y, ca.jacobian(y, x),
                     ca.jacobian(y, th)])
    return NativeFunction(f)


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


def fit_damping(robot: Robot, p_static: np.ndarray, data: DataSet, sets: list,
                windows_max: int = 3, length: float = 0.3) -> Estimate:
    """Damping from the step responses (multiple shooting, module docstring)."""
    dyn = dyn_mod.dynamics(robot)
    wins = step_windows(data, sets, length)[:windows_max]
    if not wins:
        raise SoftPCCError(f"{data.file}: no step response between settled sets; "
                           "the damping cannot be identified")
    sens = _step_sensitivity(robot)
    names, idx = _free_indices(robot, DAMPING_PARAMETERS)
    n = dyn.n
    q_start = [_equilibrium(dyn, data.p[k0], p_static, None) for k0, _ in wins]
    nth = len(idx)

    def shoot(q0, p, k0, k1):
        """Predicted tip rows k0+1..k1 from rest at q0, and their Jacobians (theta, q0)."""
        x = np.concatenate([q0, np.zeros(n)])
        Sx = np.vstack([np.eye(n), np.zeros((n, n))])  # dx/dq0
        Sp = np.zeros((2 * n, nth))                    # dx/dtheta
        ys, Jt, Jq = [], [], []
        for k in range(k0, k1):
            sens(x, data.p[k], p[idx], p, data.h)
            xn, A, B, y, C, D = (sens.output_matrix(i) for i in range(6))
            Sx, Sp = A @ Sx, A @ Sp + B
            x = xn.ravel()
            ys.append(y.ravel())
            Jt.append(C @ Sp + D)
            Jq.append(C @ Sx)
        return np.concatenate(ys), np.vstack(Jt), np.vstack(Jq)

    def fun(z):
        thv = z[:nth]
        if np.any(thv < 0):
            raise SoftPCCError("negative damping")
        p = p_static.copy()
        p[idx] = thv
        r, rows = [], []
        for j, (k0, k1) in enumerate(wins):
            y, Jt, Jq = shoot(z[nth + j * n:nth + (j + 1) * n], p, k0, k1)
            r.append(y - data.tip[k0 + 1:k1 + 1].ravel())
            blk = np.zeros((y.size, len(z)))
            blk[:, :nth] = Jt
            blk[:, nth + j * n:nth + (j + 1) * n] = Jq
            rows.append(blk)
        return np.concatenate(r), np.vstack(rows)

    z0 = np.concatenate([p_static[idx]] + q_start)
    # node configurations are scaled by the robot's typical state size
    zscale = np.concatenate([np.abs(p_static[idx]), np.full(n * len(wins), 0.05)])
    all_names = names + [f"node{j + 1}.q{i + 1}" for j in range(len(wins)) for i in range(n)]
    est = gauss_newton(fun, z0, all_names, "m", scale=zscale, max_iter=15, tol=1e-8)
    keep = slice(0, nth)
    return Estimate(names, est.values[keep], est.start[keep], est.se[keep], est.rms_residual,
                    "m", est.singular_values,
                    [d for d in est.not_identifiable
                     if any(k in names for k in d["direction"])], est.iterations, est.residuals,
                    est._weak, est.cov[keep, keep])


# ---------------------------------------------------------------------------
# the identification experiment
# ---------------------------------------------------------------------------
def _halton(k: int, base: int) -> float:
    f, r = 1.0, 0.0
    while k > 0:
        f /= base
        r += f * (k % base)
        k //= base
    return r


def experiment_program(robot: Robot, sets: int = 16, hold: float = 5.0, chirp: float = 4.0,
                       h: float = 0.004, common: float = 0.35, differential: float = 0.45,
                       offset: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """The pressure program of an identification experiment.

    ``sets`` quasi-static sets, each held ``hold`` seconds, then a chirp of
    ``chirp`` seconds.  Set ``j`` gives bellow ``k`` of each segment
    ``c + D cos(phi - psi_k)`` (``psi_k`` the bellow's angle, Eq. 9): a
    common pressure ``c`` (strain) and a differential ``D`` in the
    direction ``phi`` (bending), spread over ``|c| <= common p_max``,
    ``D <= differential p_max``, all directions, by a Halton sequence (bases
    2, 3, 5, from index ``offset``: another offset gives held-out sets;
    other segments shifted along it), the first set at rest.  The
    chirp sweeps 0.2 -> 4 Hz on the common and differential parts.

    Returns
    -------
    t : (K,) [s], on the grid ``k h``
    U : (K, 3N) [Pa]
    """
    N = robot.n_segments
    pm = min(robot.p_max, -robot.p_min)
    psi = np.array([0.0, -2 * np.pi / 3, 2 * np.pi / 3])
    nh = int(round(hold / h))
    rows = []
    for j in range(sets):
        u = np.zeros(3 * N)
        if j > 0:
            for i in range(N):
                k = j + offset + 7 * i
                c = (2 * _halton(k, 2) - 1) * common * pm
                D = _halton(k, 3) * differential * pm
                phi = 2 * np.pi * _halton(k, 5)
                if robot.planar:
                    phi = 0.0 if _halton(k, 5) < 0.5 else np.pi
                u[3 * i:3 * i + 3] = c + D * np.cos(phi - psi)
        rows.append(np.repeat(u[None], nh, axis=0))
    tc = np.arange(int(round(chirp / h))) * h
    if tc.size:
        f0, f1 = 0.2, 4.0
        ph = 2 * np.pi * (f0 * tc + (f1 - f0) * tc ** 2 / (2 * chirp))
        ch = np.zeros((tc.size, 3 * N))
        for i in range(N):
            ch[:, 3 * i:3 * i + 3] = 0.2 * pm * (np.sin(ph + i)[:, None]
                                                 + np.cos(ph[:, None] + i - psi[None]))
        rows.append(ch)
    rows.append(np.zeros((nh, 3 * N)))  # back to rest
    U = np.vstack(rows)
    return np.arange(len(U)) * h, U


def robot_toml(robot: Robot, header: str = "") -> str:
    """A ``[robot]`` section (SI, with its ``[units]``) holding every number of ``robot``.

    A scenario uses it with ``robot_file = "robot.toml"`` (instead of its own
    ``[robot]``), or by copying both sections in.
    """
    from dataclasses import fields as dfields

    from softpcc.model.robot import Segment

    lines = [f"# {ln}" for ln in header.splitlines()] + [
        "[units]", 'length = "m"', 'angle = "rad"', "", "[robot]",
        f"segments = {robot.n_segments}", f"planar = {str(robot.planar).lower()}",
        f'base = "{robot.base}"', f"gravity = {robot.gravity!r}",
        f"p_min = {robot.p_min!r}", f"p_max = {robot.p_max!r}"]
    for f in dfields(Segment):
        vals = [getattr(s, f.name) for s in robot.segments]
        lines.append(f"{f.name} = [{', '.join(repr(v) for v in vals)}]")
    return "\n".join(lines) + "\n"


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return str(v).lower()
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, float):
        return repr(v)
    return str(v)


def _toml_tables(data: dict, prefix: str = "") -> list[str]:
    plain = {k: v for k, v in data.items() if not isinstance(v, dict)}
    lines = [f"[{prefix}]"] if prefix and plain else []
    lines += [f"{k} = {_toml_value(v)}" for k, v in plain.items()]
    for k, v in data.items():
        if isinstance(v, dict):
            lines += [""] + _toml_tables(v, f"{prefix}.{k}" if prefix else k)
    return lines


def write_experiment(scenario, out_dir, sets: int = 16, hold: float = 5.0,
                     chirp: float = 4.0, offset: int = 0) -> dict:
    """Write an identification experiment for a scenario's robot.

    ``DIR/program.csv`` is the pressure program (``t`` [s], ``seg<i>.p<j>``
    [Pa], a units line): play it on the hardware's regulators and log
    ``results.csv``-style columns.  ``DIR/experiment.toml`` is a scenario
    that plays it on the simulated plant (``softpcc run DIR/experiment.toml
    --out DATA``): the scenario's robot, regulators and sensors, feedback off,
    the program in place of the feedforward.

    Returns
    -------
    dict
        ``{"program": path, "scenario": path, "duration": s, "sets": n}``.
    """
    from softpcc.outputs.results import StagedOutput, atomic_write_text, write_csv
    from softpcc.scenario import load_scenario

    sc = scenario if hasattr(scenario, "robot") else load_scenario(scenario)
    robot = sc.robot()
    h = sc.controller.period
    t, U = experiment_program(robot, sets, hold, chirp, h, offset=offset)
    raw = {k: v for k, v in dict(sc.raw).items()
           if k not in ("trajectory", "controller", "ik", "tuning", "duration", "name",
                        "description", "outputs")}
    if "robot_file" in raw and sc.path is not None:
        raw["robot_file"] = str((sc.path.resolve().parent / raw["robot_file"]).resolve())
    ls = sc.units.length_scale
    z = robot.total_length * (-1 if robot.base == "down" else 1) / ls
    data = {"name": f"identification experiment for {sc.name}",
            "description": f"{sets} quasi-static sets of {hold} s, a {chirp} s chirp "
                           "(softpcc.design.identify.experiment_program)",
            "duration": float(t[-1]), **raw,
            "trajectory": {"kind": "expr", "x": 0.0, "y": 0.0, "z": z},
            "controller": {"feedback": False, "program": "program.csv",
                           "rate_hz": sc.controller.rate_hz},
            "outputs": {"figures": False}}
    names = ["t"] + names_mod.input_names(robot)
    cols = {"t": t, **{nm: U[:, j] for j, nm in enumerate(names[1:])}}
    with StagedOutput(out_dir) as out:
        write_csv(out / "program.csv", cols, {nm: ("s" if nm == "t" else "Pa") for nm in names})
        atomic_write_text(out / "experiment.toml", "\n".join(_toml_tables(data)) + "\n")
    out = Path(out_dir)
    return {"program": out / "program.csv", "scenario": out / "experiment.toml",
            "duration": float(t[-1]), "sets": sets}


# ---------------------------------------------------------------------------
# the whole identification
# ---------------------------------------------------------------------------
@dataclass
class IdentifyResult:
    """Result of :func:`identify`.

    Attributes
    ----------
    robot : Robot
        The identified robot (the scenario's, with the estimated numbers).
    statics, regulator, damping : Estimate or None
    regulator_keys : dict
        ``[regulator]`` values for a scenario (``delay`` is the estimated
        effective delay minus the regulator's one-sample pick-up, as the
        scenario's ``delay`` means).
    prediction : dict
        RMS marker error over the settled sets of the nominal and the
        identified model [m].
    summary : dict
        What ``identify.json`` holds.
    """

    robot: Robot
    statics: Estimate
    regulator: Estimate | None
    damping: Estimate | None
    regulator_keys: dict
    prediction: dict
    summary: dict


def static_prediction(robot: Robot, sets: list, use_markers: bool, p=None) -> np.ndarray:
    """Predicted minus measured positions (S, 3 or 3N) of the sets' equilibria under ``p``."""
    dyn = dyn_mod.dynamics(robot)
    p = dyn.p0 if p is None else np.asarray(p, float)
    out = []
    for s in sets:
        q = dyn.equilibrium(s.u, p)
        pt, _, E = dyn.tip(q, p)
        out.append((E.ravel() if use_markers else pt) - s.y)
    return np.array(out)


def robot_with(robot: Robot, p: np.ndarray) -> Robot:
    """``robot`` with the per-segment numbers of a parameter vector ``p`` (layout of param_vars)."""
    from dataclasses import replace

    segs = []
    for i, seg in enumerate(robot.segments, 1):
        ch = {nm: float(p[dyn_mod.param_index(robot, f"seg{i}.{nm}")])
              for nm in STATIC_PARAMETERS + DAMPING_PARAMETERS}
        segs.append(replace(seg, **ch))
    return replace(robot, segments=tuple(segs))


def identify(scenario, data, out_dir=None, dynamics: bool = True,
             min_sets: int = MIN_SETTLED_SETS) -> IdentifyResult:
    """Identify the robot's model and the regulators from a measured record.

    Parameters
    ----------
    scenario : Scenario or path
        Gives the robot's layout and nominal numbers (the start values, and
        the fixed mass and rest lengths) and the regulator's sample rate and
        rate limit.
    data : path
        The measured CSV (module docstring), e.g. a ``results.csv``.
    out_dir : path, optional
        Writes ``robot.toml``, ``identify.json``, ``fit.png`` and
        ``residuals.png`` (staged: nothing is written if anything fails).
    dynamics : bool
        Also fit the regulators and the damping (the dynamic records).
    min_sets : int
        Fewest settled sets accepted.

    Raises
    ------
    SoftPCCError
        Bad data (one line naming file, row and column) or too few settled sets.
    """
    from softpcc.scenario import load_scenario

    sc = scenario if hasattr(scenario, "robot") else load_scenario(scenario)
    robot = sc.robot()
    d = read_data(data, robot)
    sets = settled_sets(d)
    if len(sets) < min_sets:
        raise SoftPCCError(f"{d.file}: columns seg<i>.p<j>_cmd: {len(sets)} settled quasi-static sets "
                           f"(commands held >= 1 s), at least {min_sets} needed")
    use_m = d.markers is not None
    st, p = fit_statics(robot, sets, use_m)
    reg = dmp = None
    keys = {}
    if dynamics:
        fs = sc.regulator.sample_rate or 1000.0
        rate = sc.regulator.rate_limit or 2e6
        reg = fit_regulator(d, sample_rate=fs, rate_limit=rate)
        keys = {"delay": float(reg.values[0] - 1.0 / fs), "tau": float(reg.values[1])}
        dmp = fit_damping(robot, p, d, sets)
        for nm, v in zip(dmp.names, dmp.values):
            p[dyn_mod.param_index(robot, nm)] = v
    ident = robot_with(robot, p)
    e_nom = static_prediction(robot, sets, use_m)
    e_id = static_prediction(robot, sets, use_m, p)
    pred = {"nominal_rms_m": float(np.sqrt(np.mean(e_nom ** 2))),
            "identified_rms_m": float(np.sqrt(np.mean(e_id ** 2))), "sets": len(sets),
            "positions": "segment-end markers" if use_m else "tip"}
    summary = {"data": d.file, "scenario": str(sc.path) if sc.path else sc.name,
               "settled_sets": len(sets), "statics": st.to_dict(),
               "regulator": reg.to_dict() if reg else None,
               "regulator_scenario_keys": keys,
               "damping": dmp.to_dict() if dmp else None, "prediction": pred,
               "fixed": ["mass", "L0", "radius", "a3", "a6"],
               "how_to_use": "robot_file = \"robot.toml\" in a scenario (instead of its "
                             "[robot]); --set regulator.delay=... regulator.tau=... from "
                             "regulator_scenario_keys"}
    res = IdentifyResult(ident, st, reg, dmp, keys, pred, summary)
    if out_dir is not None:
        write_identification(res, robot, sets, e_nom, e_id, out_dir)
    return res


def write_identification(res: IdentifyResult, nominal: Robot, sets, e_nom, e_id, out_dir) -> None:
    """``robot.toml``, ``identify.json`` and the figures of an identification (staged)."""
    from softpcc.outputs.results import StagedOutput, atomic_write_text, write_json

    with StagedOutput(out_dir) as out:
        atomic_write_text(out / "robot.toml", robot_toml(
            res.robot, f"identified by softpcc identify from {res.summary['data']}"))
        _plot_fit(sets, e_nom, e_id, out / "fit.png", out / "residuals.png")
        write_json(out / "identify.json", res.summary)


def _plot_fit(sets, e_nom, e_id, path_fit, path_res) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from softpcc.outputs.results import save_figure

    Y = np.array([s.y for s in sets]) * 1e3
    fig, axs = plt.subplots(1, 3, figsize=(12, 4))
    for c, ax in enumerate(axs):
        lab = "xyz"[c % 3]
        ax.plot(Y[:, c::3].ravel(), (Y + e_nom * 1e3)[:, c::3].ravel(), "s", mfc="none",
                color="tab:gray", label="nominal model")
        ax.plot(Y[:, c::3].ravel(), (Y + e_id * 1e3)[:, c::3].ravel(), "o", ms=4,
                color="tab:blue", label="identified model")
        lo, hi = Y[:, c::3].min(), Y[:, c::3].max()
        ax.plot([lo, hi], [lo, hi], "k--", lw=0.8, label="measured = predicted")
        ax.set_xlabel(f"measured {lab} [mm]")
        ax.set_ylabel(f"predicted {lab} [mm]")
        ax.grid(True, lw=0.3)
    axs[0].legend(fontsize=8)
    fig.suptitle("quasi-static sets: marker positions, measured vs predicted")
    fig.tight_layout()
    save_figure(fig, path_fit)
    fig, ax = plt.subplots(figsize=(8, 3.5))
    j = np.arange(1, len(sets) + 1)
    ax.semilogy(j, np.linalg.norm(e_nom, axis=1) * 1e3, "s-", color="tab:gray", label="nominal model")
    ax.semilogy(j, np.maximum(np.linalg.norm(e_id, axis=1) * 1e3, 1e-6), "o-", color="tab:blue",
                label="identified model")
    ax.set_xlabel("quasi-static set")
    ax.set_ylabel("|predicted - measured| [mm]")
    ax.grid(True, which="both", lw=0.3)
    ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.2), ncol=2)
    fig.tight_layout()
    save_figure(fig, path_res)
