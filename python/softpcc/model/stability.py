"""Static stability of the straight pose, and a calibration under which upright chains stand.

A segment calibrated for itself (:func:`softpcc.model.robot.calibrate_segment`)
holds its own weight, but an upright chain's lower segments also carry the
weight of everything above them on a lever arm: gravity softens their
bending by ``-d G/d q``, and two default 17.3 g segments upright buckle.

The straight pose (zero pressure, the strain gravity leaves) is statically
stable when the stiffness matrix ``d(G + K)/dq`` there is positive definite.
Both parts come from :mod:`softpcc.model.dynamics` (no second copy of the
equations): the elastic part ``dK/dq`` is ``d(G + K)/dq`` with gravity set to
zero, the rest is gravity's.  :func:`stiffen_upright` scales each segment's
bending stiffness ``(a4, a5)`` (which keeps the law's shape) so that its own
bending stiffness is at least ``margin`` times the softening the weight above
it causes, then checks the whole matrix.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Sequence

import numpy as np
import scipy.linalg

from softpcc.model import dynamics as dyn_mod
from softpcc.model.robot import Robot

__all__ = ["Stability", "static_stability", "stiffen_upright", "STABILITY_MARGIN", "CHAIN_RESERVE"]

STABILITY_MARGIN = 2.0
"""Bending stiffness / gravity's softening each upright segment is given at least."""

CHAIN_RESERVE = 0.25
"""Share of the elastic stiffness the calibrated chain's weakest coupled mode keeps at least."""


@dataclass(frozen=True)
class Stability:
    """Static stability of a robot's straight pose.

    Attributes
    ----------
    stable : bool
        ``d(G + K)/dq`` at the straight equilibrium is positive definite.
    min_eigenvalue : float
        Its smallest eigenvalue (units of the states mixed: a sign test).
    reserve : float
        Smallest generalised eigenvalue of ``(d(G + K)/dq, dK/dq)``: the
        share of the elastic stiffness gravity leaves in the weakest mode
        (1: gravity does not soften it, 0: it buckles, < 0: unstable).
    ratio : ndarray, shape (n_segments,)
        Per segment, gravity's softening / the elastic bending stiffness
        (worst bending direction); the segment alone buckles above 1.
    required_factor : ndarray, shape (n_segments,)
        Factor on ``(a4, a5)`` that brings ``ratio`` to ``1/margin`` (>= 1).
    weakest : int
        Index of the segment with the largest ``ratio``.
    mode_share : ndarray, shape (n_segments,)
        The weakest mode's bending energy per segment, relative to its largest.
    """

    stable: bool
    min_eigenvalue: float
    reserve: float
    ratio: np.ndarray
    required_factor: np.ndarray
    weakest: int
    mode_share: np.ndarray


def _bending_dofs(robot: Robot, i: int) -> list[int]:
    k = robot.n_ik
    return [k * i + j for j in range(1, k)]


def _stiffness_parts(robot: Robot, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(dK/dq, dG/dq)`` at the straight equilibrium of zero pressure, parameters ``p``."""
    d = dyn_mod.dynamics(robot)
    u0 = np.zeros(d.nu)
    q = np.zeros(d.n)
    q[::robot.n_ik] = d.equilibrium(u0, p)[::robot.n_ik]  # straight, strained by gravity
    dF = np.asarray(d._static(q, u0, p)[1])
    p_free = np.array(p, float)
    p_free[dyn_mod.param_index(robot, "gravity")] = 0.0
    dK = np.asarray(d._static(q, u0, p_free)[1])
    return dK, dF - dK


def _assess(robot: Robot, p: np.ndarray, margin: float) -> Stability:
    dK, dG = _stiffness_parts(robot, p)
    ratio = np.array([max(-dG[j, j] / dK[j, j] for j in _bending_dofs(robot, i))
                      for i in range(robot.n_segments)])
    sym = 0.5 * (dK + dG + (dK + dG).T)
    lam = float(np.linalg.eigvalsh(sym)[0])
    w, v = scipy.linalg.eigh(sym, 0.5 * (dK + dK.T))
    mode = v[:, 0]
    share = np.array([sum(mode[j] ** 2 * dK[j, j] for j in _bending_dofs(robot, i))
                      for i in range(robot.n_segments)])
    return Stability(stable=lam > 0, min_eigenvalue=lam, reserve=float(w[0]), ratio=ratio,
                     mode_share=share / max(share.max(), 1e-300),
                     required_factor=np.maximum(1.0, margin * ratio), weakest=int(np.argmax(ratio)))


def static_stability(robot: Robot, margin: float = STABILITY_MARGIN) -> Stability:
    """Is the robot's straight pose statically stable, and what would make it so.

    Parameters
    ----------
    robot : Robot
    margin : float
        For :attr:`Stability.required_factor`.

    Returns
    -------
    Stability
    """
    return _assess(robot, dyn_mod.param_values(robot), margin)


def stiffen_upright(robot: Robot, keep: Sequence[bool] | None = None,
                    margin: float = STABILITY_MARGIN, reserve: float = CHAIN_RESERVE,
                    max_rounds: int = 40) -> Robot:
    """The robot with its segments' bending stiffness raised to carry the weight above them.

    Each segment not in ``keep`` gets ``(a4, a5)`` times
    :attr:`Stability.required_factor` (segments stiff enough already are
    unchanged; a single default segment is); if the coupled chain's weakest
    mode still keeps less than ``reserve`` of its elastic stiffness
    (:attr:`Stability.reserve`), the free segments that mode bends grow by up
    to 25 % (by their share of it) until it does.

    Parameters
    ----------
    robot : Robot
    keep : sequence of bool, optional
        Per segment: leave its stiffness as given (the user chose it).
    margin : float
        Target bending stiffness / gravity's softening per segment.
    reserve : float
        Target :attr:`Stability.reserve` of the whole chain.
    max_rounds : int
        Growth rounds before giving up (the robot is returned as far as it got).

    Returns
    -------
    Robot
    """
    keep = list(keep) if keep is not None else [False] * robot.n_segments
    p = dyn_mod.param_values(robot).copy()
    idx = [(dyn_mod.param_index(robot, f"seg{i + 1}.a4"), dyn_mod.param_index(robot, f"seg{i + 1}.a5"))
           for i in range(robot.n_segments)]
    factor = np.ones(robot.n_segments)
    st = _assess(robot, p, margin)
    for _ in range(max_rounds):
        grow = np.where(keep, 1.0, st.required_factor)
        if st.reserve >= reserve - 1e-9 and np.all(grow <= 1.0 + 1e-9):
            break
        if np.all(grow <= 1.0 + 1e-9):  # the weakest coupled mode falls short: stiffen
            grow = np.where(keep, 1.0, 1.0 + 0.25 * st.mode_share)  # the segments it bends
            if np.all(grow == 1.0):
                break
        factor *= grow
        for g, (i4, i5) in zip(grow, idx):
            p[i4] *= g
            p[i5] *= g
        st = _assess(robot, p, margin)
    segs = tuple(seg if f == 1.0 else replace(seg, a4=seg.a4 * f, a5=seg.a5 * f)
                 for seg, f in zip(robot.segments, factor))
    return replace(robot, segments=segs)
