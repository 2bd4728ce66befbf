"""Inverse kinematics of multi-segment extensible PCC robots (Eq. 2-3 of the paper).

Problem
-------
Find per-segment ``(dL, theta_x, theta_y)`` (planar: ``(dL, theta)``) that
minimise the tip position error ``||p_d - FK(x)||`` subject to the bounds
``dL_min <= dL <= dL_max`` (a box) and ``|theta| <= theta_max`` (a *disc* on
the bending vector ``(theta_x, theta_y)``).  The geometry is
:func:`softpcc.model.kinematics.chain`, the one symbolic source.  Optionally a
secondary task: a tip angle ``sum_i theta_i = theta_d`` (planar, Eq. 3) or a
tip direction ``R_tip[:, 2] = d`` (spatial), either

* ``priority="lexicographic"``: the tip task acts only in the null space of
  the position task, so it never costs position accuracy; or
* ``priority="equal"``: weighted pose control, minimise
  ``|r|^2 + weight^2 |e|^2`` (``weight`` in m per unit of the tip error).

Along a trajectory every point is warm-started from the previous solution;
the redundancy is resolved by minimum-norm (damped) steps from that warm
start, so consecutive solutions change minimally.  The bending-vector
variables make the straight pose and ``phi = +-pi`` ordinary points.
Unreachable targets never raise: the nearest reachable configuration (the
bound-constrained least-squares solution) is returned and the index reported.

Solvers (``IKOptions.solver``)
------------------------------
``"fast"`` (default): ``softpcc-gn``.  A projected Levenberg-Marquardt /
Gauss-Newton iteration written as one CasADi SX function: damped minimum-norm
step ``dx = -P J^T (J P J^T + lambda I)^-1 r`` with ``lambda = mu |r|^2 +
lambda_reg`` (so convergence is quadratic), an active set ``P`` that freezes
``dL`` at its box and the *radial* direction of a bending vector on its disc
when the step pushes outward, a projection back onto box and disc, a step
cap and an accept/reject test on ``|r|`` with an adaptive ``mu``.  The
lexicographic secondary step is ``N J2^T (J2 N J2^T + lambda2)^-1 (-(e + J2
dx1))`` with the (regularised) null-space projector ``N = P - (JP)^T (J P
J^T)^-1 J P`` of the position task.  ``K`` iterations form one point solve;
``mapaccum`` chains point solves over a chunk of the trajectory (the warm
start carried through); the first point (from ``x0``) and any point that is
not yet converged get ``K0`` iterations.  The chunk and first-point
functions are generated as C, compiled with gcc ``-O2`` into a shared
library, loaded with :func:`casadi.external`, and cached on disk under
``build/ik_cache/`` (or ``$SOFTPCC_CACHE/ik_cache``) by a hash of the
robot's layout (number of segments, planar, base), the options that shape
the code, the source of this module and of every softpcc module it imports
(``model.kinematics`` above all: the solver is generated from it), the
compiler and its flags and the CasADi version.  Segment lengths, link counts
and bounds are run-time parameters, so one library serves every ``m``.

``"ipopt"``: CasADi ``nlpsol`` with IPOPT, one call per point with the same
warm-start rule, the disc as a nonlinear constraint.  ``"slsqp"``: SciPy's
SLSQP (the nearest thing to the paper's fmincon-SQP) with exact CasADi
gradients, same objective, bounds and warm start.  Both minimise
``|r / 1 mm|^2``; the lexicographic task is a second solve that minimises the
tip error with the position fixed at the first solve's tip.
"""

from __future__ import annotations

import hashlib
import time
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Literal, Optional

import casadi as ca
import numpy as np

from softpcc.model import kinematics as kin
from softpcc.model.robot import Robot
from softpcc.native import build_shared_library, generate_c

__all__ = ["IKOptions", "IKResult", "solve_point", "solve_trajectory", "fast_solver",
           "tip_task_error", "cache_dir"]

_MM = 1e-3
_RP = 5  # run-time parameters per segment: L0, links, dL_min, dL_max, theta_max
_TP = 4  # task parameters per point: (theta_d | d[3]), weight


# ---------------------------------------------------------------------------
# options and result
# ---------------------------------------------------------------------------
@dataclass(frozen=True)
class IKOptions:
    """Options of the IK.

    Parameters
    ----------
    model : {"polygon", "arc"}
        Rigid-link polygon (each segment's ``links``) or the exact arc.
    solver : {"fast", "ipopt", "slsqp"}
        See the module docstring.
    tol : float
        Position tolerance [m]: points whose error exceeds it after solving
        are reported as unreachable (the fast solver reaches ~1e-16 m).
    max_iter : int
        Iterations of the first point (from ``x0``) and of re-solves (fast
        path), or the NLP iteration limit (ipopt, slsqp).
    iter_per_point : int
        Iterations per warm-started trajectory point (fast path).
    tip_angle : float, optional
        Desired ``sum_i theta_i`` [rad] of a planar robot (Eq. 3).
    tip_direction : 3-sequence, optional
        Desired unit tip tangent ``R_tip[:, 2]`` of a spatial robot.
    priority : {"lexicographic", "equal"}
        How the tip task ranks against the position (module docstring).
    weight : float
        ``priority="equal"``: the tip error's weight [m/rad].
    x0 : sequence, optional
        Initial configuration (stacked per-segment variables); default
        straight (all zero).
    chunk : int
        Trajectory points per compiled ``mapaccum`` call (fast path).
    """

    model: Literal["polygon", "arc"] = "polygon"
    solver: Literal["fast", "ipopt", "slsqp"] = "fast"
    tol: float = 1e-12
    max_iter: int = 60
    iter_per_point: int = 4
    tip_angle: Optional[float] = None
    tip_direction: Optional[tuple] = None
    priority: Literal["lexicographic", "equal"] = "lexicographic"
    weight: float = 0.01
    x0: Optional[tuple] = None
    chunk: int = 250

    def __post_init__(self):
        if self.model not in ("polygon", "arc"):
            raise ValueError(f"IK model must be 'polygon' or 'arc', got {self.model!r}")
        if self.solver not in ("fast", "ipopt", "slsqp"):
            raise ValueError(f"IK solver must be 'fast', 'ipopt' or 'slsqp', got {self.solver!r}")
        if self.priority not in ("lexicographic", "equal"):
            raise ValueError(f"IK priority must be 'lexicographic' or 'equal', got {self.priority!r}")
        if self.tip_angle is not None and self.tip_direction is not None:
            raise ValueError("give tip_angle (planar) or tip_direction (spatial), not both")
        if self.tip_direction is not None:
            d = np.asarray(self.tip_direction, float).ravel()
            if d.size != 3 or not np.linalg.norm(d) > 0:
                raise ValueError(f"tip_direction must be a nonzero 3-vector, got {self.tip_direction!r}")
            object.__setattr__(self, "tip_direction", tuple(float(v) for v in d / np.linalg.norm(d)))
        if self.x0 is not None:
            object.__setattr__(self, "x0", tuple(float(v) for v in np.ravel(self.x0)))
        if not self.tol > 0 or self.max_iter < 1 or self.iter_per_point < 1 or self.chunk < 1:
            raise ValueError("IK tol must be > 0 and max_iter, iter_per_point, chunk >= 1")
        if not self.weight > 0:
            raise ValueError(f"IK weight must be > 0, got {self.weight!r}")

    @property
    def task(self) -> str:
        """``"none"``, ``"angle"`` (planar tip angle) or ``"direction"`` (spatial)."""
        if self.tip_angle is not None:
            return "angle"
        if self.tip_direction is not None:
            return "direction"
        return "none"


@dataclass
class IKResult:
    """Result of a point or trajectory IK.

    Attributes
    ----------
    x : ndarray (P, n)
        Configurations (stacked per-segment IK variables).
    table : dict of ndarray (P, N)
        ``L``, ``theta``, ``phi``, ``theta_x``, ``theta_y`` per segment
        (:func:`softpcc.model.kinematics.config_table`).
    tip : ndarray (P, 3)
        Tip positions reached [m].
    err : ndarray (P,)
        Position errors [m].
    tip_err : ndarray (P,) or None
        Secondary-task error [rad] (tip angle difference, or angle between
        tip tangent and desired direction); None without a tip task.
    unreachable : ndarray of int
        Indices whose ``err > tol`` after solving (nearest configuration returned).
    solver : str
        The path that ran, e.g. ``"softpcc-gn (generated C)"``, ``"ipopt"``, ``"slsqp"``.
    wall_time_s, ms_per_point : float
        Solve time (compile time excluded) and per point.
    iterations : ndarray (P,)
        Iterations per point (fast path: iterations that still moved x).
    compile_time_s : float
        Time spent building/loading the compiled solver in this call (0 if cached in memory).
    """

    x: np.ndarray
    table: dict
    tip: np.ndarray
    err: np.ndarray
    tip_err: Optional[np.ndarray]
    unreachable: np.ndarray
    solver: str
    wall_time_s: float
    ms_per_point: float
    iterations: np.ndarray
    compile_time_s: float = 0.0

    @property
    def mean_error(self) -> float:
        """Mean position error [m]."""
        return float(np.mean(self.err))

    @property
    def max_error(self) -> float:
        """Max position error [m]."""
        return float(np.max(self.err))


# ---------------------------------------------------------------------------
# shared helpers
# ---------------------------------------------------------------------------
class _SymSegment:
    """Stand-in for :class:`Segment` with symbolic ``L0`` and ``links`` (for :func:`kin.chain`)."""

    def __init__(self, L0, links):
        self.L0 = L0
        self.links = links


class _SymRobot:
    """Duck-typed robot whose segment lengths and link counts are CasADi symbols."""

    def __init__(self, robot: Robot, L0s, links):
        self.segments = [_SymSegment(a, b) for a, b in zip(L0s, links)]
        self.n_ik = robot.n_ik
        self.n_segments = robot.n_segments
        self.planar = robot.planar
        self.base_rotation = robot.base_rotation


def robot_params(robot: Robot) -> np.ndarray:
    """Run-time parameters of the compiled solver: per segment L0, links, dL_min, dL_max, theta_max."""
    out = []
    for s in robot.segments:
        out += [s.L0, float(s.links), s.dL_min, s.dL_max, s.theta_max]
    return np.array(out)


def _task_params(robot: Robot, opt: IKOptions) -> np.ndarray:
    tp = np.zeros(_TP)
    if opt.task == "angle":
        tp[0] = opt.tip_angle
    elif opt.task == "direction":
        tp[:3] = opt.tip_direction
    tp[3] = opt.weight
    return tp


def _check_task(robot: Robot, opt: IKOptions) -> None:
    if opt.task == "angle" and not robot.planar:
        raise ValueError("tip_angle is for planar robots; use tip_direction for a spatial robot")
    if opt.task == "direction" and robot.planar:
        raise ValueError("tip_direction is for spatial robots; use tip_angle for a planar robot")


def project(robot: Robot, x: np.ndarray) -> np.ndarray:
    """Project configurations (..., n) onto the bounds: dL box, theta disc (radially)."""
    x = np.array(x, float, copy=True)
    k = robot.n_ik
    for i, s in enumerate(robot.segments):
        x[..., k * i] = np.clip(x[..., k * i], s.dL_min, s.dL_max)
        if k == 2:
            x[..., k * i + 1] = np.clip(x[..., k * i + 1], -s.theta_max, s.theta_max)
        else:
            t = x[..., k * i + 1:k * i + 3]
            nrm = np.linalg.norm(t, axis=-1, keepdims=True)
            scale = np.minimum(1.0, s.theta_max / np.maximum(nrm, 1e-300))
            x[..., k * i + 1:k * i + 3] = t * scale
    return x


def tip_task_error(robot: Robot, X: np.ndarray, opt: IKOptions, model: str | None = None):
    """Secondary-task error [rad] per configuration, or None without a tip task."""
    if opt.task == "none":
        return None
    X = np.atleast_2d(X)
    if opt.task == "angle":
        th = kin.config_table(robot, X)["theta"]
        return np.abs(th.sum(axis=1) - opt.tip_angle)
    K = kin.kinematics(robot, model or opt.model)
    d = np.asarray(opt.tip_direction)
    out = np.empty(X.shape[0])
    for j, x in enumerate(X):
        z = np.asarray(K.fk(x)[1])[:, 2]
        out[j] = np.arctan2(np.linalg.norm(np.cross(z, d)), z @ d)
    return out


def _result(robot, opt, X, targets, solver, wall, iters, compile_time=0.0) -> IKResult:
    K = kin.kinematics(robot, opt.model)
    tip = K.tip(X)
    err = np.linalg.norm(tip - targets, axis=1)
    P = X.shape[0]
    return IKResult(x=X, table=kin.config_table(robot, X), tip=tip, err=err,
                    tip_err=tip_task_error(robot, X, opt), unreachable=np.nonzero(err > opt.tol)[0],
                    solver=solver, wall_time_s=wall, ms_per_point=1e3 * wall / max(P, 1),
                    iterations=np.asarray(iters, dtype=int), compile_time_s=compile_time)


# ---------------------------------------------------------------------------
# the fast path: projected LM/Gauss-Newton as generated C
# ---------------------------------------------------------------------------
_CFLAGS = ("-O2",)


def cache_dir() -> Path:
    """``$SOFTPCC_CACHE/ik_cache`` or ``<repo>/build/ik_cache``."""
    from softpcc.native import cache_dir as native_cache_dir

    return native_cache_dir("ik_cache")


def _cache_key(layout, model, task, priority, iters, iters0, chunk) -> str:
    """Key of a compiled solver: everything it is generated and compiled from.

    The solver is generated from ``softpcc.model.kinematics`` (and whatever
    else this module imports), so the key holds the source of this module
    and of every softpcc module it imports, transitively -- not the
    generated C, whose generation is the slow part a cache hit saves.
    """
    from softpcc.native import compiler_id, source_fingerprint

    src = repr((layout, model, task, priority, iters, iters0, chunk, _CFLAGS, ca.__version__,
                compiler_id(), source_fingerprint(__name__)))
    return hashlib.sha256(src.encode()).hexdigest()[:16]


def _iteration(robot: Robot, model: str, task: str, priority: str, n_pass: int = 2) -> ca.Function:
    """One projected LM step as an SX function ``(x, mu, target, rp, tp) -> (x+, mu+, moved)``."""
    N, k = robot.n_segments, robot.n_ik
    n = N * k
    x = ca.SX.sym("x", n)
    mu = ca.SX.sym("mu")
    target = ca.SX.sym("target", 3)
    rp = ca.SX.sym("rp", _RP * N)
    tp = ca.SX.sym("tp", _TP)
    L0s = [rp[_RP * i] for i in range(N)]
    links = [rp[_RP * i + 1] for i in range(N)]
    srob = _SymRobot(robot, L0s, links)
    scale = sum(L0s)  # characteristic length [m]

    def fk(xx):
        p, R = kin.chain(srob, xx, model)[-1]
        return p, R

    rows = [0, 2] if robot.planar else [0, 1, 2]
    p, R = fk(x)
    r = (p - target)[rows]
    J = ca.jacobian(r, x)
    nr = ca.norm_2(r)
    m_t = len(rows)
    lam = mu * nr * nr + 1e-14 * scale * scale

    if task == "angle":
        e2 = sum(x[k * i + 1] for i in range(N)) - tp[0]
        e2 = ca.vertcat(e2)
    elif task == "direction":
        e2 = R[:, 2] - tp[0:3]
    else:
        e2 = None
    J2 = ca.jacobian(e2, x) if e2 is not None else None
    w = tp[3]

    # Metric of the minimal change: a change of each variable counts by the
    # motion it causes at its own segment's tip (dL one to one, an angle by
    # the length L0), so the redundancy is not spent on whichever variable
    # has the smaller unit (in plain (m, rad) a metre of dL would cost as
    # much as a radian of bending, and lengths would saturate first).
    # W = S^2 commutes with every active-set projector Pm (the disc block of
    # S is a multiple of the identity).
    sc = []
    for i in range(N):
        sc += [1.0] + [1.0 / L0s[i]] * (k - 1)
    W = ca.diag(ca.vertcat(*sc) ** 2)

    def step(Pm, D):
        """Step with the variables outside ``Pm`` (n x n projector) saturated by the move ``D``."""
        if e2 is not None and priority == "equal":
            Jf = ca.vertcat(J, w * J2)
            Js = Jf @ Pm
            rs = ca.vertcat(r, w * e2) + Jf @ D
            lam_s = mu * ca.sumsqr(rs) + 1e-14 * scale * scale
            A = Js @ W @ Js.T + lam_s * ca.DM.eye(Js.shape[0])
            return D - W @ Js.T @ ca.solve(A, rs)
        Jp = J @ Pm
        A = Jp @ W @ Jp.T + lam * ca.DM.eye(m_t)
        dx1 = D - W @ Jp.T @ ca.solve(A, r + J @ D)
        if e2 is None:
            return dx1
        A0 = Jp @ W @ Jp.T + 1e-12 * scale * scale * ca.DM.eye(m_t)
        WJp = W @ Jp.T
        Nm = Pm @ W - WJp @ ca.solve(A0, WJp.T)  # weighted null-space projector (times W)
        pred = e2 + J2 @ dx1
        NJ2 = Nm @ J2.T
        lam2 = 1e-6 + 1e-2 * ca.sumsqr(pred)
        dx2 = -NJ2 @ ca.solve(J2 @ NJ2 + lam2 * ca.DM.eye(J2.shape[0]), pred)
        return dx1 + dx2 / (1.0 + mu)  # rejected steps (mu up) shrink the tip step too

    # Saturation in the null space (SNS-like active set): a variable whose step
    # would leave its box is moved exactly to the bound and removed from the
    # step; a bending vector leaving its disc loses its radial freedom.  The
    # set only grows within an iteration; it is rebuilt from scratch at the
    # next one, so variables leave their bounds when the free step points inward.
    state = []  # per segment: [dL: (sat, bound)], [theta (planar): (sat, bound)] or [disc: (sat, u)]
    for i in range(N):
        state.append([(ca.SX(0), ca.SX(0)), (ca.SX(0), ca.SX.zeros(2) if k == 3 else ca.SX(0))])

    def saturate(dx):
        blocks, D = [], []
        for i in range(N):
            dLmin, dLmax, thmax = rp[_RP * i + 2], rp[_RP * i + 3], rp[_RP * i + 4]
            lims = [(dLmin, dLmax)] + ([(-thmax, thmax)] if k == 2 else [])
            for j, (lo, hi) in enumerate(lims):
                sat0, b0 = state[i][j]
                y = x[k * i + j] + dx[k * i + j]
                out = ca.logic_or(y > hi, y < lo)
                sat = ca.logic_or(sat0, out)
                b = ca.if_else(sat0, b0, ca.if_else(y > hi, hi, lo))
                state[i][j] = (sat, b)
                blocks.append(1 - sat)
                D.append(sat * (b - x[k * i + j]))
            if k == 3:
                sat0, u0 = state[i][1]
                t = x[k * i + 1:k * i + 3]
                y = t + dx[k * i + 1:k * i + 3]
                ny = ca.norm_2(y)
                out = ny > thmax
                sat = ca.logic_or(sat0, out)
                u = ca.if_else(sat0, u0, y / ca.fmax(ny, 1e-300))
                state[i][1] = (sat, u)
                blocks.append(ca.DM.eye(2) - sat * (u @ u.T))
                Dt = sat * (thmax - ca.dot(u, t)) * u
                D += [Dt[0], Dt[1]]
        return ca.diagcat(*blocks), ca.vertcat(*D)

    dx = step(ca.DM.eye(n), ca.DM.zeros(n))
    for _ in range(n_pass):
        Pm, D = saturate(dx)
        dx = step(Pm, D)
    # cap: at most 0.5 rad on any angle, 0.5 L0 on any length per iteration
    caps = []
    for i in range(N):
        caps.append(ca.fabs(dx[k * i]) / (0.5 * L0s[i]))
        for j in range(1, k):
            caps.append(ca.fabs(dx[k * i + j]) / 0.5)
    c = ca.mmax(ca.vertcat(*caps))
    dx = dx / ca.fmax(1.0, c)
    # projection onto box and disc
    xn = []
    for i in range(N):
        dLmin, dLmax, thmax = rp[_RP * i + 2], rp[_RP * i + 3], rp[_RP * i + 4]
        xi = x[k * i:k * i + k] + dx[k * i:k * i + k]
        dL = ca.fmin(ca.fmax(xi[0], dLmin), dLmax)
        if k == 2:
            xn += [dL, ca.fmin(ca.fmax(xi[1], -thmax), thmax)]
        else:
            t = xi[1:3]
            nt = ca.norm_2(t)
            s = ca.fmin(1.0, thmax / ca.fmax(nt, 1e-300))
            xn += [dL, s * t[0], s * t[1]]
    xn = ca.vertcat(*xn)
    # accept / reject
    pn, Rn = fk(xn)
    nrn = ca.norm_2((pn - target)[rows])
    if e2 is not None and priority == "equal":
        e2n = (sum(xn[k * i + 1] for i in range(N)) - tp[0]) if task == "angle" else (Rn[:, 2] - tp[0:3])
        m_old = nr * nr + w * w * ca.sumsqr(e2)
        m_new = nrn * nrn + w * w * ca.sumsqr(e2n)
        ok = m_new <= m_old
    elif e2 is not None:
        # lexicographic: exact-penalty merit |r| + rho |e| (the final choice in
        # _point_function guarantees the position is never worse than without the task)
        e2n = (sum(xn[k * i + 1] for i in range(N)) - tp[0]) if task == "angle" else (Rn[:, 2] - tp[0:3])
        rho = 0.1 * scale
        ok = nrn + rho * ca.norm_2(e2n) <= nr + rho * ca.norm_2(e2)
    else:
        ok = nrn <= nr
    x_out = ca.if_else(ok, xn, x)
    mu_out = ca.if_else(ok, ca.fmax(mu / 4.0, 1e-4), ca.fmin(mu * 8.0, 1e8))
    moved = ca.if_else(ca.logic_and(ok, ca.norm_inf(dx) > 1e-15), 1.0, 0.0)
    return ca.Function("ik_iter", [x, mu, target, rp, tp], [x_out, mu_out, moved, ca.norm_2(p - target)])


def _point_function(it: ca.Function, n: int, iters: int, name: str,
                    it_primary: ca.Function | None = None) -> ca.Function:
    """``iters`` iterations from a warm start: ``(x, target, par) -> (x, iters_moved, err)``.

    With ``it_primary`` (the lexicographic tip task), ``iters`` position-only
    iterations run first, then ``iters`` iterations with the tip task from
    their result, and the tip-task result is kept only if its position error
    is not larger: the tip task can never cost position accuracy, even at
    unreachable targets where the two could end in different local minima.
    """
    N_rp = it.size1_in(3)
    x = ca.MX.sym("x", n)
    target = ca.MX.sym("target", 3)
    par = ca.MX.sym("par", N_rp + _TP)
    rp, tp = par[:N_rp], par[N_rp:]

    def run(f, xx, cnt, iters=iters):
        mu = ca.MX(1e-2)
        for _ in range(iters):
            xx, mu, mv, _e = f(xx, mu, target, rp, tp)
            cnt = cnt + mv
        return xx, cnt, f(xx, mu, target, rp, tp)[3]  # error of the returned x

    if it_primary is None:
        xx, cnt, err = run(it, x, ca.MX(0))
    else:
        xa, cnt, ea = run(it_primary, x, ca.MX(0))
        xb, cnt, eb = run(it, xa, cnt)
        xb, cnt, eb = run(it_primary, xb, cnt, 2)  # polish the position after the tip steps
        keep = eb <= ea + 1e-15
        xx, err = ca.if_else(keep, xb, xa), ca.if_else(keep, eb, ea)
    return ca.Function(name, [x, target, par], [xx, cnt, err], ["x0", "target", "par"],
                       ["x", "iters", "err"])


class FastSolver:
    """The compiled fast IK of one robot layout and option set (see the module docstring)."""

    def __init__(self, robot: Robot, model: str, task: str, priority: str,
                 iters: int, iters0: int, chunk: int):
        self.layout = (robot.n_segments, robot.planar, robot.base)
        self.n = robot.n_ik * robot.n_segments
        self.chunk = chunk
        t0 = time.perf_counter()
        key = _cache_key(self.layout, model, task, priority, iters, iters0, chunk)
        name = f"softpcc_ik_{key}"
        so = cache_dir() / f"{name}.so"
        self.cached = so.exists()
        if not so.exists():
            it = _iteration(robot, model, task, priority)
            itp = _iteration(robot, model, "none", "-") if (task != "none" and priority == "lexicographic") else None
            step = _point_function(it, self.n, iters, "ik_step", itp)
            first = _point_function(it, self.n, iters0, "ik_first", itp)
            traj = step.mapaccum("ik_chunk", chunk)
            src = generate_c([first, step, traj], name, {"with_header": False})[name + ".c"]
            c_file = cache_dir() / (name + ".c")
            c_file.write_text(src)
            build_shared_library(c_file, so, _CFLAGS)
        self.library = so
        self.first = ca.external("ik_first", str(so))
        self.traj = ca.external("ik_chunk", str(so))
        self.build_time_s = time.perf_counter() - t0
        self.solver_name = "softpcc-gn (generated C)"

    def point_calls(self):
        """``(first, step)`` as :class:`~softpcc.native.NativeFunction` s of this library.

        One warm-started point per call, with the iterations of ``ik_first``
        (``max_iter``) or of one trajectory point (``iter_per_point``): the
        same compiled code as :func:`solve_trajectory`'s, for the IK computed
        during a closed-loop run (:mod:`softpcc.loop.online`).
        """
        from softpcc.native import NativeFunction

        return NativeFunction.load(self.library, "ik_first"), NativeFunction.load(self.library, "ik_step")


@lru_cache(maxsize=32)
def _fast_solver_cached(layout_robot: Robot, model, task, priority, iters, iters0, chunk):
    return FastSolver(layout_robot, model, task, priority, iters, iters0, chunk)


def _layout_robot(robot: Robot) -> Robot:
    """A canonical robot with only the layout of ``robot`` (so the cache ignores the numbers)."""
    from softpcc.model.robot import Segment
    return Robot(segments=(Segment(),) * robot.n_segments, planar=robot.planar, base=robot.base)


def fast_solver(robot: Robot, opt: IKOptions = IKOptions()) -> FastSolver:
    """The compiled solver for ``robot``'s layout and ``opt`` (built or loaded once)."""
    return _fast_solver_cached(_layout_robot(robot), opt.model, opt.task,
                               opt.priority if opt.task != "none" else "-",
                               opt.iter_per_point, opt.max_iter, opt.chunk)


def _x0(robot: Robot, opt: IKOptions, x0) -> np.ndarray:
    n = robot.n_ik * robot.n_segments
    if x0 is None:
        x0 = opt.x0
    x0 = np.zeros(n) if x0 is None else np.asarray(x0, float).ravel()
    if x0.size != n:
        raise ValueError(f"x0 must have {n} entries, got {x0.size}")
    return project(robot, x0)


def _fast_trajectory(robot, targets, opt, x0):
    t_c = time.perf_counter()
    fs = fast_solver(robot, opt)
    compile_time = time.perf_counter() - t_c
    t0 = time.perf_counter()
    P = targets.shape[0]
    par = np.concatenate([robot_params(robot), _task_params(robot, opt)])
    X = np.empty((P, fs.n))
    iters = np.zeros(P)
    err = np.empty(P)
    xw, c0, e0 = fs.first(x0, targets[0], par)
    X[0] = np.asarray(xw).ravel()
    iters[0], err[0] = float(c0), float(e0)
    C = fs.chunk
    parC = np.tile(par[:, None], (1, C))
    i = 1
    xprev = X[0]
    while i < P:
        m = min(C, P - i)
        T = targets[i:i + m].T
        if m < C:
            T = np.concatenate([T, np.repeat(T[:, -1:], C - m, axis=1)], axis=1)
        Xc, cc, ec = fs.traj(xprev, T, parC)
        X[i:i + m] = np.asarray(Xc)[:, :m].T
        iters[i:i + m] = np.asarray(cc).ravel()[:m]
        err[i:i + m] = np.asarray(ec).ravel()[:m]
        xprev = X[i + m - 1]
        i += m
    # points not converged within iter_per_point: re-solve with max_iter from where they are
    for j in np.nonzero(err > opt.tol)[0]:
        start = X[j - 1] if j > 0 else x0
        for xs in (X[j], start):
            xr, cr, e = fs.first(xs, targets[j], par)
            xr, e = np.asarray(xr).ravel(), float(e)
            iters[j] += float(cr)
            if e < err[j]:
                X[j], err[j] = xr, e
            if err[j] <= opt.tol:
                break
    wall = time.perf_counter() - t0
    return _result(robot, opt, X, targets, fs.solver_name, wall, iters, compile_time)


# ---------------------------------------------------------------------------
# the general paths: IPOPT and SLSQP, one NLP per point
# ---------------------------------------------------------------------------
class _NLP:
    """Symbolic pieces shared by the IPOPT and SLSQP paths (objective in mm^2)."""

    def __init__(self, robot: Robot, opt: IKOptions):
        N, k = robot.n_segments, robot.n_ik
        self.n = n = N * k
        x = ca.SX.sym("x", n)
        target = ca.SX.sym("target", 3)
        p, R = kin.chain(robot, x, opt.model)[-1]
        r = (p - target) / _MM
        f = ca.sumsqr(r)
        disc = ca.vertcat(*[x[k * i + 1] ** 2 + x[k * i + 2] ** 2 for i in range(N)]) if k == 3 else ca.SX(0, 1)
        self.disc_ub = np.array([s.theta_max ** 2 for s in robot.segments]) if k == 3 else np.zeros(0)
        self.lb, self.ub = kin.config_bounds(robot)
        if opt.task == "angle":
            e2 = ca.vertcat(sum(x[k * i + 1] for i in range(N)) - opt.tip_angle)
        elif opt.task == "direction":
            e2 = R[:, 2] - ca.DM(opt.tip_direction)
        else:
            e2 = None
        self.x, self.target, self.r, self.f, self.disc, self.e2, self.p = x, target, r, f, disc, e2, p
        self.f_fun = ca.Function("f", [x, target], [f, ca.gradient(f, x)])
        self.disc_fun = ca.Function("g", [x], [disc, ca.jacobian(disc, x)])
        rows = [0, 2] if robot.planar else [0, 1, 2]  # a planar robot's y is identically 0
        self.p_task = p[rows] / _MM
        self.p_fun = ca.Function("p", [x], [self.p_task, ca.jacobian(self.p_task, x)])
        if e2 is not None:
            f2 = ca.sumsqr(e2)
            if opt.priority == "equal":
                fe = f + (opt.weight / _MM) ** 2 * f2
                self.f_fun = ca.Function("f", [x, target], [fe, ca.gradient(fe, x)])
                self.f = fe
            self.f2 = f2
            self.f2_fun = ca.Function("f2", [x], [f2, ca.gradient(f2, x)])


@lru_cache(maxsize=16)
def _nlp(robot: Robot, opt: IKOptions) -> _NLP:
    return _NLP(robot, opt)


@lru_cache(maxsize=16)
def _ipopt_solvers(robot: Robot, opt: IKOptions):
    nl = _nlp(robot, opt)
    ipopt = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes",
             "ipopt.tol": 1e-12, "ipopt.acceptable_tol": 1e-10, "ipopt.acceptable_iter": 3,
             "ipopt.max_iter": max(opt.max_iter, 200),
             "ipopt.mu_strategy": "adaptive"}
    s1 = ca.nlpsol("ik1", "ipopt", {"x": nl.x, "p": nl.target, "f": nl.f, "g": nl.disc}, ipopt)
    s2 = None
    if nl.e2 is not None and opt.priority == "lexicographic":
        g = ca.vertcat(nl.disc, nl.p_task)
        s2 = ca.nlpsol("ik2", "ipopt", {"x": nl.x, "p": nl.target, "f": nl.f2, "g": g}, ipopt)
    return nl, s1, s2


def _ipopt_point(robot, opt, target, xw):
    nl, s1, s2 = _ipopt_solvers(robot, opt)
    lbg = -np.inf * np.ones(len(nl.disc_ub))
    sol = s1(x0=xw, p=target, lbx=nl.lb, ubx=nl.ub, lbg=lbg, ubg=nl.disc_ub)
    it = s1.stats()["iter_count"]
    x = np.asarray(sol["x"]).ravel()
    if s2 is not None:
        pa = np.asarray(nl.p_fun(x)[0]).ravel()
        sol2 = s2(x0=x, p=target, lbx=nl.lb, ubx=nl.ub, lbg=np.concatenate([lbg, pa]),
                  ubg=np.concatenate([nl.disc_ub, pa]))
        x2 = np.asarray(sol2["x"]).ravel()
        it += s2.stats()["iter_count"]
        if np.linalg.norm(np.asarray(nl.p_fun(x2)[0]).ravel() - pa) < 1e-6:  # 1 nm
            x = x2
    return project(robot, x), it


def _slsqp_point(robot, opt, target, xw):
    from scipy.optimize import minimize
    nl = _nlp(robot, opt)
    bounds = list(zip(nl.lb, nl.ub))
    cons = []
    if robot.n_ik == 3:
        def g(x):
            return nl.disc_ub - np.asarray(nl.disc_fun(x)[0]).ravel()

        def gj(x):
            return -np.asarray(nl.disc_fun(x)[1])
        cons.append({"type": "ineq", "fun": g, "jac": gj})

    def f(x):
        v, gr = nl.f_fun(x, target)
        return float(v), np.asarray(gr).ravel()
    res = minimize(f, xw, jac=True, method="SLSQP", bounds=bounds, constraints=cons,
                   options={"ftol": 1e-16, "maxiter": max(opt.max_iter, 100)})
    x, it = project(robot, res.x), res.nit
    if opt.task != "none" and opt.priority == "lexicographic":
        pa = np.asarray(nl.p_fun(x)[0]).ravel()

        def f2(x):
            v, gr = nl.f2_fun(x)
            return float(v), np.asarray(gr).ravel()
        eq = {"type": "eq", "fun": lambda x: np.asarray(nl.p_fun(x)[0]).ravel() - pa,
              "jac": lambda x: np.asarray(nl.p_fun(x)[1])}
        res2 = minimize(f2, x, jac=True, method="SLSQP", bounds=bounds, constraints=cons + [eq],
                        options={"ftol": 1e-16, "maxiter": max(opt.max_iter, 100)})
        it += res2.nit
        x2 = project(robot, res2.x)
        if np.linalg.norm(np.asarray(nl.p_fun(x2)[0]).ravel() - pa) < 1e-6:
            x = x2
    return x, it


def _nlp_trajectory(robot, targets, opt, x0):
    point = _ipopt_point if opt.solver == "ipopt" else _slsqp_point
    t_c = time.perf_counter()
    if opt.solver == "ipopt":
        _ipopt_solvers(robot, opt)
    else:
        _nlp(robot, opt)
    compile_time = time.perf_counter() - t_c
    t0 = time.perf_counter()
    P = targets.shape[0]
    X = np.empty((P, robot.n_ik * robot.n_segments))
    iters = np.zeros(P)
    xw = x0
    for j in range(P):
        X[j], iters[j] = point(robot, opt, targets[j], xw)
        xw = X[j]
    wall = time.perf_counter() - t0
    return _result(robot, opt, X, targets, opt.solver, wall, iters, compile_time)


# ---------------------------------------------------------------------------
# public API
# ---------------------------------------------------------------------------
def solve_trajectory(robot: Robot, targets, options: IKOptions = IKOptions(), x0=None) -> IKResult:
    """IK of a tip trajectory, each point warm-started from the previous solution.

    Parameters
    ----------
    robot : Robot
    targets : array (P, 3)
        Tip targets in the world frame [m].
    options : IKOptions
    x0 : sequence, optional
        Initial configuration of the first point (overrides ``options.x0``).

    Returns
    -------
    IKResult
    """
    _check_task(robot, options)
    targets = np.atleast_2d(np.asarray(targets, float))
    if targets.ndim != 2 or targets.shape[1] != 3 or not np.all(np.isfinite(targets)):
        raise ValueError(f"targets must be a finite (P, 3) array, got shape {targets.shape}")
    xs = _x0(robot, options, x0)
    if options.solver == "fast":
        return _fast_trajectory(robot, targets, options, xs)
    return _nlp_trajectory(robot, targets, options, xs)


def solve_point(robot: Robot, target, options: IKOptions = IKOptions(), x0=None) -> IKResult:
    """IK of one tip target [m], from ``x0`` (default ``options.x0``, else straight).

    Returns an :class:`IKResult` with ``P = 1``.
    """
    return solve_trajectory(robot, np.asarray(target, float).reshape(1, 3), options, x0)


# ---------------------------------------------------------------------------
# scenario runs (``softpcc ik``)
# ---------------------------------------------------------------------------
@dataclass
class IKRun:
    """An IK scenario run: the solution and its summary (``summary.json``)."""

    result: IKResult
    t: np.ndarray
    targets: np.ndarray
    summary: dict


def run_ik_scenario(scenario, out_dir=None) -> IKRun:
    """Solve a scenario's trajectory IK and write ``ik.csv``, ``summary.json`` and figures.

    Parameters
    ----------
    scenario : softpcc.scenario.Scenario or path
    out_dir : path, optional
        Output directory; nothing is written without it.

    Returns
    -------
    IKRun
    """
    from softpcc.model.kinematics import kinematics
    from softpcc.scenario import load_scenario

    sc = scenario if hasattr(scenario, "robot") else load_scenario(scenario)
    robot = sc.robot()
    opt = IKOptions(**sc.ik_kwargs())
    t, P = sc.targets()
    res = solve_trajectory(robot, P, opt)
    tip_err = None if res.tip_err is None else np.asarray(res.tip_err)
    summary = {
        "scenario": sc.name,
        "points": int(len(t)),
        "solver": res.solver,
        "model": opt.model,
        "mean_error_m": res.mean_error,
        "max_error_m": res.max_error,
        "ms_per_point": res.ms_per_point,
        "wall_time_s": res.wall_time_s,
        "compile_time_s": res.compile_time_s,
        "unreachable_points": [int(i) for i in res.unreachable],
        "tol_m": opt.tol,
        "tip_task": opt.task,
        "priority": opt.priority if opt.task != "none" else None,
        "max_tip_error_rad": None if tip_err is None else float(np.max(tip_err)),
    }
    run = IKRun(res, t, P, summary)
    if out_dir is not None:
        write_ik_outputs(run, robot, Path(out_dir), kinematics(robot, opt.model),
                         figures=sc.outputs.figures, title=sc.name)
    return run


def write_ik_outputs(run: IKRun, robot: Robot, out: Path, kin, figures: bool = True,
                     title: str | None = None) -> None:
    """``ik.csv`` (a row per point, SI), ``summary.json`` and the IK figure."""
    from softpcc.outputs.results import write_csv, write_json

    res = run.result
    cols = {"t": run.t, "x_d": run.targets[:, 0], "y_d": run.targets[:, 1], "z_d": run.targets[:, 2]}
    units = {"x_d": "m", "y_d": "m", "z_d": "m"}
    for i in range(robot.n_segments):
        for key, name, unit in (("L", "L", "m"), ("theta", "theta", "rad"), ("phi", "phi", "rad"),
                                ("theta_x", "theta_x", "rad"), ("theta_y", "theta_y", "rad")):
            c = f"seg{i + 1}_{name}"
            cols[c] = res.table[key][:, i]
            units[c] = unit
    cols["err"] = res.err
    units["err"] = "m"
    if res.tip_err is not None:
        cols["tip_err"] = res.tip_err
        units["tip_err"] = "rad"
    out.mkdir(parents=True, exist_ok=True)
    write_csv(out / "ik.csv", cols, units)
    if figures:
        from softpcc.outputs.plots import plot_ik

        plot_ik(robot, run.targets, res.table, lambda i: kin.points(res.x[i]), out / "ik.png",
                t=run.t, errors=res.err, reached=res.tip, title=title)
    write_json(out / "summary.json", run.summary)
