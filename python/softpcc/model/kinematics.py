"""PCC kinematics: rigid-link (polygon) and exact-arc forward kinematics.

This module holds the robot's geometry, written once in CasADi; the IK, the
dynamics, the controller and the FMUs are all built on it.

Configuration variables
-----------------------
Per segment the IK works with ``(dL, theta_x, theta_y)``: the length change
``dL = L - L0`` and the *bending vector* ``(theta_x, theta_y) = theta (cos phi,
sin phi)``.  Unlike ``(theta, phi)`` the bending vector is smooth through the
straight pose and around the circle, so solvers never see a jump; ``theta``
and ``phi`` are derived for output only (:func:`polar`).  A planar robot bends
in the X-Z plane: its variables are ``(dL, theta)`` with signed ``theta``
(``theta_y = 0``).

The dynamic state (Eq. 4) is ``q = (eps, kx, ky)`` with ``eps = dL / L0`` and
the curvatures taken **per unit rest length**: ``kx = theta_x / L0``,
``ky = theta_y / L0``.  This is the one documented choice of REFERENCE §1; it
matches ref. [29], whose backbone is parameterised by the rest arclength
``sigma in [0, L0]`` with ``U = (0, 0, 1 + eps)`` and ``Gamma = (-ky, kx, 0)``,
and it keeps the map between IK and dynamic variables linear.

Geometry
--------
Segment ``i`` in the frame of the end of segment ``i - 1``: its tip is at
``L [theta_x c(theta), theta_y c(theta), s(theta)]`` for the exact arc, with
``s = sin(theta)/theta`` and ``c = (1 - cos theta)/theta^2``; its end frame is
rotated by ``Rz(phi) Ry(theta) Rz(-phi)`` (minimal twist), i.e. by the angle
``theta`` about ``(-sin phi, cos phi, 0)``.  Orientation accumulates over all
previous segments (REFERENCE §2 erratum).  The m-link polygon of Eq. (1) has
the closed form ``S = sin^2(m a)/sin(a)``, ``C = sin(2 m a)/(2 sin a)``,
``a = theta/(2m)``, which is exactly the arc chord scaled by ``a / sin(a)``:
the polygon tip is the arc tip divided by ``s(theta / 2m)``.  So the cost is
independent of ``m`` and the polygon-arc gap is
``|chord| (a / sin a - 1) ~ |chord| theta^2 / (24 m^2)``.

All trigonometric ratios are written as functions of ``theta^2`` with series
below a threshold, so values and derivatives are regular at ``theta = 0``.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Literal

import casadi as ca
import numpy as np

from softpcc.model.robot import Robot

Model = Literal["polygon", "arc"]

_SERIES_T2 = 1e-4
"""Below this theta^2 [rad^2] the series are used (truncation < 1e-21)."""


# ---------------------------------------------------------------------------
# regular trigonometric ratios of theta^2 (symbolic: SX, MX or float)
# ---------------------------------------------------------------------------
def sinc2(t2):
    """``sin(theta)/theta`` as a function of ``t2 = theta^2``, regular at 0."""
    small = t2 < _SERIES_T2
    series = 1 - t2 / 6 * (1 - t2 / 20 * (1 - t2 / 42))
    th = ca.sqrt(ca.if_else(small, 1.0, t2))  # keeps the unused branch finite
    return ca.if_else(small, series, ca.sin(th) / th)


def cosc2(t2):
    """``(1 - cos theta)/theta^2`` of ``t2 = theta^2``, as ``sinc(theta/2)^2 / 2``.

    Written through the half angle so that it has no cancellation anywhere.
    """
    s = sinc2(t2 / 4)
    return 0.5 * s * s


def skew(w):
    """Cross-product matrix ``[w]x`` of a 3-vector (CasADi)."""
    return ca.vertcat(
        ca.horzcat(0, -w[2], w[1]),
        ca.horzcat(w[2], 0, -w[0]),
        ca.horzcat(-w[1], w[0], 0),
    )


def bending_rotation(tx, ty):
    """Rotation ``Rz(phi) Ry(theta) Rz(-phi)`` from the bending vector (Rodrigues)."""
    t2 = tx * tx + ty * ty
    W = skew(ca.vertcat(-ty, tx, 0))
    return ca.DM.eye(3) + sinc2(t2) * W + cosc2(t2) * (W @ W)


def segment_transform(L, tx, ty, links: int | None = None):
    """Tip position and rotation of one segment in its base frame.

    Parameters
    ----------
    L : scalar (CasADi or float)
        Current length [m].
    tx, ty : scalar
        Bending vector ``theta (cos phi, sin phi)`` [rad].
    links : int or None
        Number of rigid links of the polygon model (Eq. 1); ``None`` for the
        exact constant-curvature arc.

    Returns
    -------
    p : 3x1
        Tip position [m].
    R : 3x3
        Rotation of the tip frame.
    """
    t2 = tx * tx + ty * ty
    c = cosc2(t2)
    p = L * ca.vertcat(tx * c, ty * c, sinc2(t2))
    if links is not None:
        p = p / sinc2(t2 / (4.0 * links * links))
    return p, bending_rotation(tx, ty)


def segment_point(L, tx, ty, frac, links: int | None = None):
    """Point at fraction ``frac`` of a segment's arclength, and its frame.

    For the polygon model, ``frac = j/links`` gives joint ``j`` (the first
    ``j`` links form a ``j``-link polygon of angle ``j theta / m`` with the
    same ``a = theta/(2m)``, hence the same scale factor).
    """
    t2 = tx * tx + ty * ty
    ftx, fty = frac * tx, frac * ty
    p, R = segment_transform(frac * L, ftx, fty, None)
    if links is not None:
        p = p / sinc2(t2 / (4.0 * links * links))
    return p, R


# ---------------------------------------------------------------------------
# conversions
# ---------------------------------------------------------------------------
def polar(tx, ty):
    """Bending angle and plane ``(theta, phi)`` from the bending vector (NumPy).

    ``theta >= 0``; ``phi in (-pi, pi]``, set to 0 where ``theta = 0``.
    """
    tx, ty = np.asarray(tx, float), np.asarray(ty, float)
    return np.hypot(tx, ty), np.arctan2(ty, tx)


def bending_vector(theta, phi):
    """Bending vector ``theta (cos phi, sin phi)`` (NumPy)."""
    theta, phi = np.asarray(theta, float), np.asarray(phi, float)
    return theta * np.cos(phi), theta * np.sin(phi)


def config_to_q(dL, tx, ty, L0):
    """IK variables to dynamic state ``(eps, kx, ky)``, curvature per rest length."""
    return dL / L0, tx / L0, ty / L0


def q_to_config(eps, kx, ky, L0):
    """Dynamic state ``(eps, kx, ky)`` to IK variables ``(dL, theta_x, theta_y)``."""
    return eps * L0, kx * L0, ky * L0


def split_config(robot: Robot, x):
    """Per-segment ``(dL, theta_x, theta_y)`` from a configuration vector.

    Parameters
    ----------
    robot : Robot
    x : array (..., n_ik * N) or CasADi column
        Stacked per-segment IK variables.

    Returns
    -------
    list of (dL, tx, ty) per segment (``ty = 0`` for planar robots).
    """
    k = robot.n_ik
    out = []
    for i in range(robot.n_segments):
        if isinstance(x, (ca.SX, ca.MX, ca.DM)):
            dL, tx = x[k * i], x[k * i + 1]
            ty = x[k * i + 2] if k == 3 else 0
        else:
            x = np.asarray(x, float)
            dL, tx = x[..., k * i], x[..., k * i + 1]
            ty = x[..., k * i + 2] if k == 3 else np.zeros_like(tx)
        out.append((dL, tx, ty))
    return out


def config_table(robot: Robot, X) -> dict[str, np.ndarray]:
    """``L``, ``theta``, ``phi`` (and ``theta_x``, ``theta_y``) per segment, arrays (P, N).

    For planar robots ``theta`` is signed and ``phi = 0``.
    """
    X = np.atleast_2d(np.asarray(X, float))
    cols = {k: [] for k in ("L", "theta", "phi", "theta_x", "theta_y")}
    for seg, (dL, tx, ty) in zip(robot.segments, split_config(robot, X)):
        th, ph = polar(tx, ty)
        if robot.planar:
            th, ph = tx, np.zeros_like(tx)
        for k, v in zip(cols, (seg.L0 + dL, th, ph, tx, ty)):
            cols[k].append(v)
    return {k: np.stack(v, axis=-1) for k, v in cols.items()}


def config_from_table(robot: Robot, L, theta, phi) -> np.ndarray:
    """Inverse of :func:`config_table`: stacked configuration from (P, N) arrays."""
    L, theta, phi = (np.atleast_2d(np.asarray(a, float)) for a in (L, theta, phi))
    parts = []
    for i, seg in enumerate(robot.segments):
        tx, ty = bending_vector(theta[:, i], phi[:, i])
        parts += [L[:, i] - seg.L0, tx] + ([] if robot.planar else [ty])
    return np.stack(parts, axis=-1)


def zero_config(robot: Robot) -> np.ndarray:
    """The straight rest configuration."""
    return np.zeros(robot.n_ik * robot.n_segments)


def config_bounds(robot: Robot) -> tuple[np.ndarray, np.ndarray]:
    """Box bounds of the IK variables (per-component box on the bending vector).

    The bending-angle bound ``|theta| <= theta_max`` is a disc in the bending
    vector; the box here is its bounding square, and the IK enforces the disc
    itself.
    """
    lo, hi = [], []
    for seg in robot.segments:
        lo += [seg.dL_min] + [-seg.theta_max] * (robot.n_ik - 1)
        hi += [seg.dL_max] + [seg.theta_max] * (robot.n_ik - 1)
    return np.array(lo), np.array(hi)


# ---------------------------------------------------------------------------
# the chain
# ---------------------------------------------------------------------------
def chain(robot: Robot, x, model: Model = "polygon"):
    """Forward kinematics of the whole robot, symbolically.

    Parameters
    ----------
    robot : Robot
    x : CasADi column (n_ik * N)
        Stacked IK variables.
    model : {"polygon", "arc"}
        Rigid-link polygon with each segment's ``links``, or the exact arc.

    Returns
    -------
    ends : list of (p, R)
        Position and rotation (world frame) of the end of every segment;
        the last one is the tip.
    """
    p = ca.DM.zeros(3)
    R = ca.DM(robot.base_rotation)
    ends = []
    for seg, (dL, tx, ty) in zip(robot.segments, split_config(robot, x)):
        lp, lR = segment_transform(seg.L0 + dL, tx, ty,
                                   seg.links if model == "polygon" else None)
        p = p + R @ lp
        R = R @ lR
        ends.append((p, R))
    return ends


@dataclass(frozen=True)
class Kinematics:
    """Compiled kinematic functions of one robot and model.

    Attributes
    ----------
    fk : casadi.Function
        ``x -> (p_tip[3], R_tip[3x3], ends[3xN])``.
    jac : casadi.Function
        ``x -> (p_tip[3], J[3 x n])``, the tip Jacobian.
    backbone : casadi.Function
        ``x -> pts[3 x K]``, points along the backbone (polygon joints or
        ``per_segment`` arc samples per segment), base first.
    """

    robot: Robot
    model: str
    fk: ca.Function
    jac: ca.Function
    backbone: ca.Function

    @property
    def n(self) -> int:
        """Number of configuration variables."""
        return self.robot.n_ik * self.robot.n_segments

    def tip(self, X) -> np.ndarray:
        """Tip positions for configurations ``X`` (P, n) -> (P, 3) [m].

        Many configurations are evaluated by compiled code, ``_TIP_CHUNK`` at
        a time (the trajectory IK checks every point of a run with this).
        """
        X = np.atleast_2d(np.asarray(X, float))
        P = X.shape[0]
        if P < _TIP_CHUNK:
            return np.asarray(self.fk.map(P)(X.T)[0]).T
        f = _native_tip(self)
        out = np.empty((P, 3))
        for a in range(0, P, _TIP_CHUNK):
            m = min(_TIP_CHUNK, P - a)
            blk = X[a:a + m]
            if m < _TIP_CHUNK:  # the last chunk padded with its last row
                blk = np.concatenate([blk, np.repeat(blk[-1:], _TIP_CHUNK - m, axis=0)])
            out[a:a + m] = f(blk.T)[0].reshape(_TIP_CHUNK, 3)[:m]
        return out

    def pose(self, x) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Tip position (3,), tip rotation (3, 3) and segment ends (N, 3) of one configuration."""
        p, R, E = self.fk(np.asarray(x, float))
        return np.asarray(p).ravel(), np.asarray(R), np.asarray(E).T

    def points(self, x) -> np.ndarray:
        """Backbone points (K, 3) of one configuration, for drawing."""
        return np.asarray(self.backbone(np.asarray(x, float))).T

    def tip_jacobian(self, x) -> np.ndarray:
        """Tip Jacobian dp/dx (3, n) at one configuration."""
        return np.asarray(self.jac(np.asarray(x, float))[1])


_TIP_CHUNK = 256


@lru_cache(maxsize=64)
def _native_tip(k: Kinematics):
    from softpcc.native import NativeFunction

    x = ca.SX.sym("x", k.n)
    tip = ca.Function("tip_" + k.model, [x], [k.fk(x)[0]])
    return NativeFunction(tip.map(_TIP_CHUNK))


@lru_cache(maxsize=64)
def kinematics(robot: Robot, model: Model = "polygon", per_segment: int = 12) -> Kinematics:
    """Build (and cache) the kinematic functions of a robot.

    Parameters
    ----------
    robot : Robot
    model : {"polygon", "arc"}
    per_segment : int
        Backbone samples per segment for the arc model (the polygon model
        draws its joints).
    """
    if model not in ("polygon", "arc"):
        raise ValueError(f"kinematic model must be 'polygon' or 'arc', got {model!r}")
    n = robot.n_ik * robot.n_segments
    x = ca.SX.sym("x", n)
    ends = chain(robot, x, model)
    p_tip, R_tip = ends[-1]
    E = ca.horzcat(*[e[0] for e in ends])
    fk = ca.Function("fk", [x], [p_tip, R_tip, E], ["x"], ["p_tip", "R_tip", "ends"])
    jac = ca.Function("tip_jac", [x], [p_tip, ca.jacobian(p_tip, x)], ["x"], ["p_tip", "J"])
    pts = [ca.DM.zeros(3)]
    p0, R0 = ca.DM.zeros(3), ca.DM(robot.base_rotation)
    for seg, (dL, tx, ty), end in zip(robot.segments, split_config(robot, x), ends):
        links = seg.links if model == "polygon" else None
        k = seg.links if model == "polygon" else per_segment
        for j in range(1, k + 1):
            lp, _ = segment_point(seg.L0 + dL, tx, ty, j / k, links)
            pts.append(p0 + R0 @ lp)
        p0, R0 = end
    backbone = ca.Function("backbone", [x], [ca.horzcat(*pts)], ["x"], ["points"])
    return Kinematics(robot, model, fk, jac, backbone)


# ---------------------------------------------------------------------------
# analytic IK of one extensible constant-curvature segment (REFERENCE §3)
# ---------------------------------------------------------------------------
def analytic_ik(p, base_rotation=None):
    """Exact-arc IK of a single extensible segment.

    Parameters
    ----------
    p : array (..., 3)
        Tip targets in the world frame [m].
    base_rotation : (3, 3) array, optional
        Rotation of the segment's base frame (identity: pointing up).

    Returns
    -------
    L, theta, phi : arrays (...)
        Arc length [m], bending angle in ``[0, pi)`` [rad] and bending plane
        [rad].  At ``r = 0`` (straight) ``phi = 0``.
    """
    p = np.asarray(p, float)
    if base_rotation is not None:
        p = p @ np.asarray(base_rotation)  # world -> base: R^T p, row-wise
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    r = np.hypot(x, y)
    phi = np.arctan2(y, x)
    theta = 2.0 * np.arctan2(r, z)
    half = theta / 2.0
    # L = |p| (theta/2)/sin(theta/2), regular at theta -> 0
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = np.where(half > 1e-8, half / np.sin(np.where(half > 1e-8, half, 1.0)), 1.0)
    L = np.linalg.norm(p, axis=-1) * ratio
    return L, theta, phi


def polygon_sums(theta, links: int):
    """Reference loop sums ``S = sum sin(a_j)``, ``C = sum cos(a_j)`` of Eq. (1) (NumPy).

    Used to check the closed forms; ``a_j = (2j - 1) theta / (2m)``.
    """
    j = np.arange(1, links + 1)
    a = np.multiply.outer(np.asarray(theta, float), (2 * j - 1) / (2.0 * links))
    return np.sin(a).sum(-1), np.cos(a).sum(-1)
