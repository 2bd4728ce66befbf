"""The fits of an identification: statics, regulator and damping (:mod:`softpcc.design.identify`).

Each is a least-squares problem solved by :func:`softpcc.design.identify.lsq.gauss_newton`
on residuals and exact Jacobians from CasADi (the model's equations are
:mod:`softpcc.model.dynamics`, nothing is copied): :func:`fit_statics` on the
quasi-static sets, :func:`fit_regulator` on commanded vs delivered pressure,
:func:`fit_damping` on the step responses (multiple shooting with the plant's
own implicit-midpoint step).  The module docstring of
:mod:`softpcc.design.identify` derives each residual.
"""

from __future__ import annotations

import math
from functools import lru_cache

import casadi as ca
import numpy as np

from softpcc.design.identify.data import DataSet, step_windows
from softpcc.design.identify.lsq import Estimate, gauss_newton, profiled_weakest
from softpcc.design.identify.regulator import _lag_coefficients, rate_limited
from softpcc.errors import SoftPCCError
from softpcc.model import dynamics as dyn_mod
from softpcc.model import plant as plant_mod
from softpcc.model.robot import Robot

STATIC_PARAMETERS = ("bellow_area", "bellow_offset", "a1", "a2", "a4", "a5")
"""Per-segment parameters the statics estimate."""
DAMPING_PARAMETERS = ("damping_strain", "damping_curvature")
"""Per-segment parameters the step responses estimate."""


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

    groups = np.concatenate([np.full(len(s.y), j) for j, s in enumerate(sets)])
    est = gauss_newton(fun, base[idx], names, "m", groups=groups,
                       what=f"fitting the statics ({len(names)} parameters, {len(sets)} sets)")
    p = base.copy()
    p[idx] = est.values
    return est, p


def prediction_band(robot: Robot, est: Estimate, sets: list, use_markers: bool,
                    p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Predicted minus measured positions (S, 3 or 3N) under ``p``, and their 1-sigma band.

    The band of a position is ``sqrt(j C j^T + s_m^2)``: ``j`` its sensitivity
    to the estimated parameters (implicit function theorem at the
    equilibrium), ``C`` the estimate's covariance (``est.cov``, which covers
    the misfit: :func:`softpcc.design.identify.lsq.misfit_covariance`) and
    ``s_m`` the fit's residual standard deviation (what the model cannot
    fit: a new set misses by as much as the fitted ones did).
    """
    dyn = dyn_mod.dynamics(robot)
    _, idx = _free_indices(robot, tuple(nm.split(".", 1)[1] for nm in est.names[:len(est.names)
                                                                            // robot.n_segments]))
    f = _static_functions(robot, use_markers)
    m = len(est.residuals)
    k = int(np.sum(np.isfinite(est.se)))
    s_m2 = float(est.residuals @ est.residuals) / max(m - k, 1)
    C = np.where(np.isfinite(est.cov), est.cov, 0.0)
    err, sig = [], []
    for st in sets:
        q = dyn.equilibrium(st.u, p)
        F, Fq, Fp, y, yq, yp = (np.asarray(a) for a in f(q, st.u, p))
        Jy = yq @ -np.linalg.solve(Fq, Fp[:, idx]) + yp[:, idx]
        err.append(y.ravel() - st.y)
        sig.append(np.sqrt(np.maximum(np.einsum("ij,jk,ik->i", Jy, C, Jy), 0.0) + s_m2))
    return np.array(err), np.array(sig)


def _equilibrium(dyn, u, p, q_warm):
    if q_warm is not None:
        try:
            return dyn.equilibrium(u, p, q0=q_warm, continuation=1)
        except SoftPCCError:
            pass
    return dyn.equilibrium(u, p)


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


# ---------------------------------------------------------------------------
# regulator
# ---------------------------------------------------------------------------
def fit_regulator(data: DataSet, delay0: float = 0.1, tau0: float = 0.03,
                  sample_rate: float = 1000.0, rate_limit: float = 2e6) -> Estimate:
    """Regulator delay and first-order lag from commanded vs delivered pressure.

    The regulator samples the command at ``sample_rate`` and limits the rate
    of its set point to ``rate_limit`` (both known, from its data sheet or
    the scenario's ``[regulator]``).  On that grid (``dt = 1/fs``) the lag
    obeys ``p[i+1] = a p[i] + c1 v[i-m-1] + c2 v[i-m]`` (:mod:`softpcc.design.identify`);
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
                        what="fitting the regulators' delay and lag",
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


def fit_damping(robot: Robot, p_static: np.ndarray, data: DataSet, sets: list,
                windows_max: int = 3, length: float = 0.3) -> Estimate:
    """Damping from the step responses (multiple shooting, :mod:`softpcc.design.identify`)."""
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
    est = gauss_newton(fun, z0, all_names, "m", scale=zscale, max_iter=15, tol=1e-8,
                       what=f"fitting the damping ({len(wins)} step responses, multiple shooting)")
    keep = slice(0, nth)
    # the weakest direction of the damping itself, the nodes profiled out (the
    # full fit's is among the node states, which nobody asked about)
    weak, weak_sv = profiled_weakest(est.cov, zscale, nth, names, est.singular_values)
    return Estimate(names, est.values[keep], est.start[keep], est.se[keep], est.rms_residual,
                    "m", est.singular_values,
                    [d for d in est.not_identifiable
                     if any(k in names for k in d["direction"])], est.iterations, est.residuals,
                    weak, est.cov[keep, keep], _weak_sv=weak_sv)
