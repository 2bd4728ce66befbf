"""The reference the loop follows: the IK of the desired tip path on the control grid.

:func:`build_reference` solves the IK of the whole run once (offline);
:mod:`softpcc.loop.online` computes the same numbers during the run.
Both start at the robot's initial state and blend into the path with
:func:`smoothstep`.
"""

from __future__ import annotations

import collections
import copy
import dataclasses
import hashlib
import threading
from dataclasses import dataclass

import numpy as np

from softpcc.ik import solve_trajectory
from softpcc.model.kinematics import kinematics
from softpcc.model.robot import Robot


@dataclass
class Reference:
    """The IK reference on the control grid.

    Attributes
    ----------
    t : (K,) times [s] (``k h``, with extra points past the end for preview)
    p : (K, 3) desired tip positions [m]
    q, qd, qdd : (K, n) desired dynamic state, rate and acceleration
    ik : softpcc.ik.IKResult
    """

    t: np.ndarray
    p: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    ik: object


def ik_to_q(robot: Robot, X: np.ndarray) -> np.ndarray:
    """IK configurations (P, n) to dynamic states (P, n): ``eps = dL/L0``, ``k = theta/L0``."""
    L0 = np.repeat([s.L0 for s in robot.segments], robot.n_ik)
    return np.asarray(X, float) / L0


def smoothstep(s):
    """Quintic blend 0 -> 1 with zero first and second derivatives at both ends."""
    s = np.clip(s, 0.0, 1.0)
    # products, not a power: the same bits for any array length (no SIMD pow)
    return s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)


_SOLVED: "collections.OrderedDict" = None
_SOLVED_MAX = 8
_SOLVED_LOCK = threading.Lock()


def solved_trajectory(robot: Robot, P: np.ndarray, options):
    """:func:`softpcc.ik.solve_trajectory` of ``P``, solved once per process.

    The IK is deterministic: the same robot, targets (compared bit for bit) and
    options give the same solution, so the runs of a study that share a path (every
    run but those that change the robot or the path) solve it once.  A copy is
    returned; the last :data:`_SOLVED_MAX` paths are kept.
    """
    global _SOLVED
    key = hashlib.sha256(b"\0".join((repr(robot).encode(), repr(options).encode(),
                                      str(P.shape).encode(),
                                      np.ascontiguousarray(P).tobytes()))).digest()
    with _SOLVED_LOCK:
        if _SOLVED is None:
            _SOLVED = collections.OrderedDict()
        hit = _SOLVED.get(key)
        if hit is not None:
            _SOLVED.move_to_end(key)
            return copy.deepcopy(hit)
    res = solve_trajectory(robot, P, options)
    with _SOLVED_LOCK:
        _SOLVED[key] = copy.deepcopy(res)
        while len(_SOLVED) > _SOLVED_MAX:
            _SOLVED.popitem(last=False)
    return res


def smooth_stop(t, t_end: float, duration: float) -> np.ndarray:
    """The time at which the reference is on the path at run time ``t``: a path that ends stops smoothly.

    A trajectory that ends at ``t_end`` and holds its last point asks for a
    step in the rate there (an infinite acceleration): the feedforward,
    previewed by the regulators' delay, turns it into a pressure jump before
    the end (42.5 kPa in one 4 ms step on E1 ending at the run's end).  Over
    ``duration`` around the end the path's clock slows down instead::

        tau(t) = t_a + D (x - (5/2 x^4 - 3 x^5 + x^6)),  x = (t - t_a) / D in [0, 1]

    with ``t_a = t_end - D / 2``: ``dtau/dt = 1 - smoothstep(x)`` goes from 1
    to 0 with zero first and second derivatives at both ends, ``tau`` reaches
    ``t_end`` at ``t_a + D`` (``D / 2`` late) and holds it.  The path is the
    same, only its timing; before ``t_a`` nothing changes.
    """
    t = np.asarray(t, float)
    D = min(float(duration), 2.0 * float(t_end))
    if not D > 0:
        return t
    t_a = t_end - 0.5 * D
    x = np.clip((t - t_a) / D, 0.0, 1.0)
    x2 = x * x
    warped = t_a + D * (x - x2 * x2 * (2.5 - 3.0 * x + x2))
    return np.where(t <= t_a, t, warped)


def build_reference(robot: Robot, targets_at, h: float, n_steps: int, ik_options,
                    rates: bool = True, q0=None, lead_in: float = 0.0,
                    hold: float = 0.0) -> Reference:
    """Solve the IK once for the whole run on the control grid.

    Parameters
    ----------
    robot : Robot
    targets_at : callable
        ``targets_at(t) -> (len(t), 3)`` desired tip positions [m], ``t``
        measured from the trajectory's start.
    h : float
        Control period [s].
    n_steps : int
        Number of grid points (including any preview margin).
    ik_options : softpcc.ik.IKOptions
    rates : bool
        If true, ``qd``/``qdd`` by central differences; else zero (the paper).
    q0 : array (n,), optional
        Initial state of the robot (default straight).
    lead_in : float
        Time [s] over which the reference blends (quintic, in configuration
        space, so within the bounds) from ``q0`` into the moving trajectory:
        ``x(t) = (1 - s(t)) x0 + s(t) x_ik(t)``; no step in position or rate.
    hold : float
        Time [s] the reference stays at ``q0`` before the blend starts (the
        regulators' delay: no pressure can arrive earlier).
    """
    L0 = np.repeat([s.L0 for s in robot.segments], robot.n_ik)
    n = L0.size
    q0 = np.zeros(n) if q0 is None else np.asarray(q0, float)
    t = np.arange(n_steps) * h
    opts = dataclasses.replace(ik_options, x0=tuple(q0 * L0))
    P = np.asarray(targets_at(t), float)
    res = solved_trajectory(robot, P, opts)
    X = res.x.copy()
    # a grid shorter than the lead-in is blended to its last point (its last point left
    # unblended was a jump, a pressure spike at the end of a short run)
    n_lead = min(int(round((hold + lead_in) / h)), n_steps)
    if n_lead:
        s = smoothstep((t[:n_lead] - hold) / max(lead_in, h))[:, None]
        X[:n_lead] = (1.0 - s) * (q0 * L0) + s * X[:n_lead]
        P = P.copy()
        P[:n_lead] = kinematics(robot, ik_options.model).tip(X[:n_lead])
    q = ik_to_q(robot, X)
    if rates and n_steps > 2:
        qd = np.gradient(q, h, axis=0)
        qdd = np.gradient(qd, h, axis=0)
    else:
        qd = np.zeros_like(q)
        qdd = np.zeros_like(q)
    return Reference(t, P, q, qd, qdd, res)


