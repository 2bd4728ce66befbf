"""State reconstruction from the tip IMU and the camera markers (REFERENCE §7).

Two stages:

1. *Reconstruction* (algebraic, exact for the PCC arc).  The camera sees the
   end of every segment; walking down the chain, the chord of segment ``i``
   in the frame of the end of segment ``i - 1`` gives its bending vector and
   length by the analytic single-segment IK (REFERENCE §3), and with it the
   next frame.  The IMU's roll-pitch-yaw (ZYX: ``R = Rz(yaw) Ry(pitch)
   Rx(roll)``) give the tip frame, hence the tip segment's bending directly
   (the paper: IMU for bending, camera for strain).
2. *Filtering*.  Each state component has a constant-velocity Kalman filter
   (position = the component of ``q``, velocity = its rate) predicted every
   control period and updated whenever a sensor delivers a sample.  The
   tip segment's bending is updated by both sensors, weighted by their noise.

With noise off and zero latency the estimate equals the true ``q`` at every
sample (the measurement variance has a floor of 1e-24 only to keep the gain
defined).
"""

from __future__ import annotations

from functools import lru_cache

import casadi as ca
import numpy as np

from softpcc.model.kinematics import analytic_ik, bending_rotation, sinc2
from softpcc.model.robot import Robot


def rpy_to_matrix(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Rotation ``Rz(yaw) Ry(pitch) Rx(roll)`` (ZYX convention of the IMU)."""
    cr, sr, cp, sp, cy, sy = (np.cos(roll), np.sin(roll), np.cos(pitch),
                              np.sin(pitch), np.cos(yaw), np.sin(yaw))
    return np.array([
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ])


def _bending_rotation(tx: float, ty: float) -> np.ndarray:
    """NumPy Rodrigues rotation of a bending vector (as kinematics.bending_rotation)."""
    th = np.hypot(tx, ty)
    if th < 1e-12:
        return np.eye(3)
    k = np.array([-ty, tx, 0.0]) / th
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * (K @ K)


def reconstruct(robot: Robot, markers: np.ndarray, tip_rotation: np.ndarray | None = None):
    """Dynamic state ``q`` from segment-end markers (and optionally the tip frame).

    Parameters
    ----------
    robot : Robot
    markers : array (N, 3)
        World positions of the ends of the segments [m].
    tip_rotation : (3, 3) array, optional
        World rotation of the tip frame; if given, the tip segment's bending
        comes from it instead of from its chord.

    Returns
    -------
    q_cam : array (n,)
        State from the markers alone.
    bend_imu : array (k,) or None
        ``(kx, ky)`` (planar: ``kx``) of the tip segment from ``tip_rotation``.
    """
    p, R = np.zeros(3), robot.base_rotation
    q = []
    bend = None
    for i, seg in enumerate(robot.segments):
        chord = R.T @ (np.asarray(markers[i], float) - p)
        L, th, ph = analytic_ik(chord)
        tx, ty = th * np.cos(ph), th * np.sin(ph)
        if robot.planar:
            q += [L / seg.L0 - 1.0, tx / seg.L0]
            ty = 0.0
        else:
            q += [L / seg.L0 - 1.0, tx / seg.L0, ty / seg.L0]
        if i == robot.n_segments - 1 and tip_rotation is not None:
            t = R.T @ np.asarray(tip_rotation)[:, 2]  # tip tangent in the segment's base frame
            th_i = np.arctan2(np.hypot(t[0], t[1]), t[2])
            ph_i = np.arctan2(t[1], t[0])
            bend = np.array([th_i * np.cos(ph_i), th_i * np.sin(ph_i)]) / seg.L0
            if robot.planar:
                bend = bend[:1]
        p = np.asarray(markers[i], float)
        R = R @ _bending_rotation(tx, ty)
    return np.array(q), bend


def _chord_to_bending(c, doubled: bool):
    """Bending vector (and arc length) of a chord ``c`` (``doubled``) or tangent (symbolic).

    For a chord the bending angle is ``2 atan2(r, z)`` (REFERENCE §3), for a
    tip tangent ``atan2(r, z)``; the bending vector is ``theta (x, y) / r``,
    written regular at ``r = 0``.
    """
    r2 = c[0] ** 2 + c[1] ** 2
    small = r2 < 1e-24
    r = ca.sqrt(ca.if_else(small, 1.0, r2))
    k = 2.0 if doubled else 1.0
    scale = ca.if_else(small, k / c[2], k * ca.atan2(r, c[2]) / r)
    tx, ty = c[0] * scale, c[1] * scale
    th2 = tx * tx + ty * ty
    length = ca.norm_2(c) / sinc2(th2 / 4.0)
    return tx, ty, length


@lru_cache(maxsize=32)
def reconstruction_function(robot: Robot) -> ca.Function:
    """:func:`reconstruct` as one CasADi function (compiled for the loop).

    Returns
    -------
    casadi.Function
        ``(markers[3N], R_tip[9, row-major]) -> (q_cam[n], bend_imu[k-1])``.
    """
    N, k = robot.n_segments, robot.n_ik
    m = ca.SX.sym("markers", 3 * N)
    Rt = ca.SX.sym("R_tip", 9)
    R_tip = ca.reshape(Rt, 3, 3).T  # row-major input
    p, R = ca.DM.zeros(3), ca.DM(robot.base_rotation)
    q, bend = [], None
    for i, seg in enumerate(robot.segments):
        mi = m[3 * i:3 * i + 3]
        tx, ty, L = _chord_to_bending(R.T @ (mi - p), True)
        if robot.planar:
            ty = 0.0
        q += [L / seg.L0 - 1.0, tx / seg.L0] + ([] if robot.planar else [ty / seg.L0])
        if i == N - 1:
            bx, by, _ = _chord_to_bending(R.T @ R_tip[:, 2], False)
            bend = ca.vertcat(bx, by)[: k - 1] / seg.L0
        p, R = mi, R @ bending_rotation(tx, ty)
    return ca.Function("reconstruct", [m, Rt], [ca.vertcat(*q), bend],
                       ["markers", "R_tip"], ["q_cam", "bend_imu"])


def rpy_matrix_sym(rpy):
    """``Rz(yaw) Ry(pitch) Rx(roll)`` from a CasADi 3-vector (as :func:`rpy_to_matrix`)."""
    cr, sr = ca.cos(rpy[0]), ca.sin(rpy[0])
    cp, sp = ca.cos(rpy[1]), ca.sin(rpy[1])
    cy, sy = ca.cos(rpy[2]), ca.sin(rpy[2])
    return ca.vertcat(
        ca.horzcat(cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr),
        ca.horzcat(sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr),
        ca.horzcat(-sp, cp * sr, cp * cr),
    )


@lru_cache(maxsize=32)
def filter_function(robot: Robot, accel: bool = False) -> ca.Function:
    """One estimator period as a CasADi function (compiled for the loop).

    Inputs: ``x = (q, qd, P00, P01, P11)`` (5n), the camera frame
    ``markers`` (3N) with its ``visible`` flags (N), the IMU angles ``rpy``,
    the flags ``new_cam``, ``new_imu`` (1 when a new sample arrived), the
    noise parameters ``r`` (n camera variances, then the IMU variance),
    ``Q`` (3n process noise) and ``dt``.  Output: the updated ``x``.

    Order: predict by ``dt``; camera update of every segment whose marker
    and all earlier markers are visible; IMU update of the tip segment's
    bending (its base frame from the camera frame).

    ``accel``: one more input, ``qdd`` (n), the state's acceleration over the
    period, by which the prediction moves (``q += dt qd + dt^2 qdd / 2``, ``qd +=
    dt qdd``): the model-based prediction (``[estimator] prediction = "model"``,
    the acceleration from :mod:`softpcc.model.dynamics` in
    :func:`softpcc.loop.step.loop_step_dob_function`); with ``qdd = 0`` the
    constant-velocity one.  With ``accel`` also ``age`` = (camera, IMU): how old
    their samples are when they arrive [s] (the camera's latency); a sample is
    compared with the estimate back-predicted to when it was taken (``q - a qd +
    a^2 qdd / 2``), the correction applied now.  The covariance is propagated as for constant velocity
    either way (the model's Jacobian left out: the gains stay those of the filter
    the noise levels were chosen for).
    """
    N, k = robot.n_segments, robot.n_ik
    n = N * k
    x = ca.SX.sym("x", 5 * n)
    markers = ca.SX.sym("markers", 3 * N)
    visible = ca.SX.sym("visible", N)
    rpy = ca.SX.sym("rpy", 3)
    new_cam, new_imu = ca.SX.sym("new_cam"), ca.SX.sym("new_imu")
    r = ca.SX.sym("r", n + 1)
    Q = ca.SX.sym("Q", 3 * n)
    dt = ca.SX.sym("dt")
    qdd, age = ca.SX.sym("qdd", n), ca.SX.sym("age", 2)
    q, qd, P00, P01, P11 = (x[i * n:(i + 1) * n] for i in range(5))
    # predict (constant velocity, or by the acceleration given)
    if accel:
        q, qd = q + dt * qd + (0.5 * dt * dt) * qdd, qd + dt * qdd
    else:
        q = q + dt * qd
    P00 = P00 + dt * (2 * P01 + dt * P11) + Q[:n]
    P01 = P01 + dt * P11 + Q[n:2 * n]
    P11 = P11 + Q[2 * n:]
    Rt = ca.vec(rpy_matrix_sym(rpy).T)  # row-major, as reconstruction_function expects
    q_cam, bend = reconstruction_function(robot)(markers, Rt)

    qdd_s = ca.vertsplit(qdd)

    def update(idx, z, rv, gate, a=0.0):
        nonlocal q, qd, P00, P01, P11
        q, qd, P00, P01, P11 = (ca.vertsplit(v) for v in (q, qd, P00, P01, P11))
        for i, zi, ri, gi in zip(idx, z, rv, gate):
            S = P00[i] + ri
            k0, k1 = gi * P00[i] / S, gi * P01[i] / S
            # a sample ``a`` old is compared with the estimate back-predicted to when it was taken
            seen = q[i] - a * qd[i] + (0.5 * a * a) * qdd_s[i] if accel else q[i]
            innov = ca.if_else(gi > 0.5, zi - seen, 0.0)  # no NaN from an unused sample
            q[i] += k0 * innov
            qd[i] += k1 * innov
            P11[i] -= k1 * P01[i]
            P00[i], P01[i] = (1 - k0) * P00[i], (1 - k0) * P01[i]
        q, qd, P00, P01, P11 = (ca.vertcat(*v) for v in (q, qd, P00, P01, P11))

    seen = 1
    gates = []
    for i in range(N):
        seen = seen * (visible[i] > 0.5)
        gates += [new_cam * seen] * k
    update(range(n), ca.vertsplit(q_cam), ca.vertsplit(r[:n]), gates, age[0])
    tip = range((N - 1) * k + 1, n)
    update(tip, ca.vertsplit(bend), [r[n]] * (k - 1), [new_imu] * (k - 1), age[1])
    out = ca.vertcat(q, qd, P00, P01, P11)
    ins = [x, markers, visible, rpy, new_cam, new_imu, r, Q, dt] + ([qdd, age] if accel else [])
    names = ["x", "markers", "visible", "rpy", "new_cam", "new_imu", "r", "Q", "dt"]
    return ca.Function("kalman", ins, [out], names + (["qdd", "age"] if accel else []),
                       ["x_next"])


def filter_inputs(robot: Robot, dt: float, camera_std: float, imu_std: float,
                  accel_std: float = 50.0, q0=None) -> dict:
    """Initial state and noise inputs of :func:`filter_function` (see :class:`StateEstimator`).

    Returns
    -------
    dict
        ``x`` (initial filter state), ``visible`` (all 1), ``r``, ``Q``, ``dt``.
    """
    k = robot.n_ik
    n = k * robot.n_segments
    L0 = np.repeat([s.L0 for s in robot.segments], k)
    strain = np.tile(np.eye(k)[0], robot.n_segments).astype(bool)
    r_cam = np.where(strain, camera_std / L0, 2.0 * camera_std / L0**2) ** 2 + 1e-24
    r_imu = (imu_std / robot.segments[-1].L0) ** 2 + 1e-24
    qa2 = np.where(strain, accel_std, accel_std / L0) ** 2
    scale = np.where(strain, 1.0, 1.0 / L0**2)
    x = np.zeros(5 * n)
    x[:n] = 0.0 if q0 is None else np.asarray(q0, float)
    x[2 * n:3 * n] = 1e-2 * scale
    x[4 * n:5 * n] = 1.0 * scale
    return {"x": x, "visible": np.ones(robot.n_segments), "r": np.append(r_cam, r_imu),
            "Q": np.concatenate([qa2 * dt**4 / 4, qa2 * dt**3 / 2, qa2 * dt**2]), "dt": dt}


class StateEstimator:
    """Constant-velocity Kalman filters over the reconstructed state.

    Parameters
    ----------
    robot : Robot
    dt : float
        Prediction period (the control period) [s].
    camera_std : float
        Camera position noise [m] (per coordinate).
    imu_std : float
        IMU angle noise [rad].
    accel_std : float
        Process noise: white acceleration of the strain [1/s^2]; curvatures
        use ``accel_std / L0``.
    q0 : array (n,), optional
        Initial state (default straight).

    Notes
    -----
    Each component is an independent two-state filter (so the covariance
    is the three vectors ``P00, P01, P11``).  The measurement variances come
    from the sensor noise to first order (strain ``(sigma_c / L0)^2``,
    curvature ``(2 sigma_c / L0^2)^2``, IMU bending ``(sigma_i / L0)^2``);
    they have a floor of 1e-24 only to keep the gains defined, so with noise
    off the estimate equals the reconstruction exactly.  One period is one
    compiled call (:func:`filter_function`).
    """

    def __init__(self, robot: Robot, dt: float, camera_std: float, imu_std: float,
                 accel_std: float = 50.0, q0=None):
        from softpcc.native import NativeFunction

        self.robot, self.dt = robot, dt
        self._f = NativeFunction(filter_function(robot))
        ins = self._f.inputs
        init = filter_inputs(robot, dt, camera_std, imu_std, accel_std, q0)
        for name, value in init.items():
            ins[self._f.function.index_in(name)][:] = value
        x = ins[0]
        k = robot.n_ik
        n = k * robot.n_segments
        self.n, self.k = n, k
        self._x = x
        self._first = True

    @property
    def q(self) -> np.ndarray:
        """Estimated configuration (a view)."""
        return self._x[: self.n]

    @property
    def qd(self) -> np.ndarray:
        """Estimated rates (a view)."""
        return self._x[self.n: 2 * self.n]

    def step(self, markers=None, visible=None, rpy=None) -> None:
        """One period: predict, then update with whatever sensor delivered.

        Parameters
        ----------
        markers : array (N, 3) or (3N,), optional
            A new camera frame [m] (None: no new frame).
        visible : array (N,), optional
            Its visibility flags (default all visible).
        rpy : array (3,), optional
            A new IMU sample (roll, pitch, yaw) [rad] (None: none).  The tip
            segment's base frame comes from the latest camera frame.
        """
        ins = self._f.inputs
        ins[8][0] = 0.0 if self._first else self.dt
        self._first = False
        if markers is not None:
            ins[1][:] = np.ravel(markers)
            ins[2][:] = 1.0 if visible is None else visible
        ins[4][0] = markers is not None
        if rpy is not None:
            ins[3][:] = rpy
        ins[5][0] = rpy is not None
        self._f.run()
        self._x[:] = self._f.outputs[0]
