"""The IK problem: options, result, bounds, the secondary task and the symbolic robot.

What every solver of :mod:`softpcc.ik` shares: :class:`IKOptions` and
:class:`IKResult`, the projection onto the bounds (:func:`project`), the task's
parameters and error (:func:`tip_task_error`), and the robot whose segment
lengths and link counts are CasADi symbols (the run-time parameters of the
generated solver, :func:`robot_params`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Optional

import numpy as np

from softpcc.model import kinematics as kin
from softpcc.model.robot import Robot

_MM = 1e-3
_RP = 5  # run-time parameters per segment: L0, links, dL_min, dL_max, theta_max
_TP = 5  # task parameters per point: (theta_d | d[3]), weight, bound_margin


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
        See :mod:`softpcc.ik`'s docstring.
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
        How the tip task ranks against the position (:mod:`softpcc.ik`'s docstring).
    weight : float
        ``priority="equal"``: the tip error's weight [m/rad].
    actuation : bool
        Resolve the redundancy for the actuation: in the null space of the
        position (and tip) task, minimise the static pressures that hold the
        pose, ``u = H^+ (G + K)(q)`` (:func:`static_pressure_residual`),
        normalised to the regulators' range, so that the IK spreads the
        bending by stiffness and weight (:mod:`softpcc.ik`'s docstring).
        Without it, the minimal change from the warm start.
    x0 : sequence, optional
        Initial configuration (stacked per-segment variables); default
        straight (all zero).
    bound_margin : float
        Fast solver, along a trajectory: the share of each bound's range (a
        length's ``dL_max - dL_min``, a bending's ``theta_max``) next to the
        bound over which the variable's weight in the minimal change fades
        smoothly to :data:`softpcc.ik.fast.BOUND_MOBILITY_FLOOR`
        (:func:`softpcc.ik.fast.bound_mobility`): a variable slows down
        before its bound and the others take its motion over gradually, so
        the path's rates stay continuous where a bound is reached or left.
        With hard bounds alone (0) the active set switched them in one point,
        up to 20x (a strain reaching its bound on E4 and S3), which the
        feedforward's damping term and lag inversion turned into 40-60 kPa
        steps in one control period.  The first point (from ``x0``) and
        re-solves use the plain metric.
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
    actuation: bool = False
    x0: Optional[tuple] = None
    bound_margin: float = 0.2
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
        if not 0.0 <= self.bound_margin <= 0.5:
            raise ValueError(f"IK bound_margin must be within [0, 0.5], got {self.bound_margin!r}")
        if self.actuation and self.task != "none" and self.priority == "equal":
            raise ValueError("IK actuation needs priority = 'lexicographic' with a tip task")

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
    """The task's run-time parameters and the bounds' margin.

    With ``actuation`` then ``p_min, p_max`` and the model's ``p``.
    """
    tp = np.zeros(_TP)
    if opt.task == "angle":
        tp[0] = opt.tip_angle
    elif opt.task == "direction":
        tp[:3] = opt.tip_direction
    tp[3] = opt.weight
    tp[4] = opt.bound_margin
    if opt.actuation:
        from softpcc.model import dynamics as dyn_mod

        tp = np.concatenate([tp, [robot.p_min, robot.p_max], dyn_mod.param_values(robot)])
    return tp


def static_pressure_residual(robot, x, L0s, p, p_min, p_max):
    """The static pressures of configurations ``x`` in units of the regulators' half range (symbolic).

    ``z = (u - p_mid) / p_half``, ``u = H_i^+ (G + K)_i(q)`` per segment (the
    controller's allocation, :func:`softpcc.loop.control.control_function`),
    ``q = x / L0`` (``eps = dL / L0``, ``k = theta / L0``); ``|z| <= 1`` is
    within ``[p_min, p_max]``.  ``G, K, H`` are :mod:`softpcc.model.dynamics`'s
    with the parameters ``p`` (symbols of the generated solver, or numbers).
    ``robot`` gives the layout (segments, planar, base).
    """
    import casadi as ca

    from softpcc.model import dynamics as dyn_mod

    dyn = dyn_mod.dynamics(robot)
    N, k = robot.n_segments, robot.n_ik
    q = ca.vertcat(*[x[k * i + j] / L0s[i] for i in range(N) for j in range(k)])
    tau = dyn.G(q, p) + dyn.K(q, p)
    H = dyn.H(p)
    us = []
    for i in range(N):
        Hi, ti = H[k * i:k * (i + 1), 3 * i:3 * (i + 1)], tau[k * i:k * (i + 1)]
        us.append(ca.solve(Hi, ti) if k == 3 else ca.mtimes(ca.pinv(Hi), ti))
    mid, half = 0.5 * (p_max + p_min), 0.5 * (p_max - p_min)
    return (ca.vertcat(*us) - mid) / half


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


def _x0(robot: Robot, opt: IKOptions, x0) -> np.ndarray:
    n = robot.n_ik * robot.n_segments
    if x0 is None:
        x0 = opt.x0
    x0 = np.zeros(n) if x0 is None else np.asarray(x0, float).ravel()
    if x0.size != n:
        raise ValueError(f"x0 must have {n} entries, got {x0.size}")
    return project(robot, x0)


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
