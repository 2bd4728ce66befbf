"""The Kalman filter's gains against a hand-computed filter (second implementation).

``softpcc.loop.estimation.filter_function`` writes each component's two-state
filter as scalar algebra on ``(P00, P01, P11)``.  Here the same period is
computed with the textbook matrix form -- ``P = F P F' + Q``,
``K = P H' / (H P H' + r)``, ``P = (I - K H) P`` -- for a camera and an IMU
of very different variances, so a filter that weights one sensor by the
other's variance (or skips a sensor's update) differs by far more than
rounding.
"""

from __future__ import annotations

import numpy as np
import pytest

from softpcc.loop.estimation import filter_function, reconstruction_function, rpy_to_matrix
from softpcc.model.robot import make_robot


def kalman_period(q, qd, P, Qm, dt, updates):
    """One constant-velocity period per component in matrix form.

    ``P``: (n, 2, 2) covariances; ``Qm``: (n, 2, 2) process noise;
    ``updates``: list of ``(component, measurement, variance)`` in order.
    """
    F = np.array([[1.0, dt], [0.0, 1.0]])
    H = np.array([[1.0, 0.0]])
    s = np.stack([q, qd], axis=1)[:, :, None]          # (n, 2, 1)
    s = F @ s
    P = F @ P @ F.T + Qm
    for i, z, r in updates:
        K = P[i] @ H.T / (H @ P[i] @ H.T + r)           # (2, 1)
        s[i] = s[i] + K * (z - (H @ s[i]).item())
        P[i] = (np.eye(2) - K @ H) @ P[i]
    return s[:, 0, 0], s[:, 1, 0], P


def test_each_sensor_is_weighted_by_its_own_variance():
    robot = make_robot(1)
    n = 3
    dt = 0.004
    q = np.array([0.01, 2.0, -1.0])
    qd = np.array([0.1, -3.0, 5.0])
    P = np.array([[[2e-4, 1e-3], [1e-3, 4e-2]],
                  [[3.0, 10.0], [10.0, 900.0]],
                  [[1.5, -4.0], [-4.0, 500.0]]])
    Qm = np.array([[[1e-8, 2e-7], [2e-7, 4e-5]]] * n)
    r_cam = np.array([1e-5, 0.2, 0.3])                  # camera: strain and curvatures
    r_imu = 0.02                                        # IMU: ten times better on bending
    markers = np.array([0.008, -0.004, 0.062])
    rpy = np.array([0.05, -0.12, 0.3])
    Rt = rpy_to_matrix(*rpy).reshape(-1)                # row-major, as the filter builds it
    z_cam, z_imu = (v.full().ravel() for v in reconstruction_function(robot)(markers, Rt))
    assert np.all(np.abs(z_cam - q) > 0.01) and np.all(np.abs(z_imu - z_cam[1:]) > 0.1)

    want_q, want_qd, want_P = kalman_period(
        q, qd, P.copy(), Qm, dt,
        [(i, z_cam[i], r_cam[i]) for i in range(n)] + [(1 + j, z_imu[j], r_imu) for j in range(2)])

    x = np.concatenate([q, qd, P[:, 0, 0], P[:, 0, 1], P[:, 1, 1]])
    Q = np.concatenate([Qm[:, 0, 0], Qm[:, 0, 1], Qm[:, 1, 1]])
    out = filter_function(robot)(x, markers, np.ones(1), rpy, 1.0, 1.0,
                                          np.append(r_cam, r_imu), Q, dt).full().ravel()
    np.testing.assert_allclose(out[:n], want_q, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(out[n:2 * n], want_qd, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(out[2 * n:3 * n], want_P[:, 0, 0], rtol=1e-11)
    np.testing.assert_allclose(out[3 * n:4 * n], want_P[:, 0, 1], rtol=1e-11)
    np.testing.assert_allclose(out[4 * n:], want_P[:, 1, 1], rtol=1e-11)


@pytest.mark.parametrize("new_cam, new_imu", [(0.0, 0.0), (1.0, 0.0), (0.0, 1.0)])
def test_only_the_sensors_that_delivered_update(new_cam, new_imu):
    robot = make_robot(1)
    n, dt = 3, 0.004
    q, qd = np.array([0.0, 1.0, 1.0]), np.zeros(3)
    P = np.array([[[1.0, 0.5], [0.5, 2.0]]] * n)
    Qm = np.zeros((n, 2, 2))
    r_cam, r_imu = np.array([0.1, 0.2, 0.3]), 0.05
    markers, rpy = np.array([0.005, 0.002, 0.06]), np.array([0.1, -0.1, 0.0])
    Rt = rpy_to_matrix(*rpy).reshape(-1)
    z_cam, z_imu = (v.full().ravel() for v in reconstruction_function(robot)(markers, Rt))
    ups = ([(i, z_cam[i], r_cam[i]) for i in range(n)] if new_cam else []) + \
          ([(1 + j, z_imu[j], r_imu) for j in range(2)] if new_imu else [])
    want_q, _, _ = kalman_period(q, qd, P.copy(), Qm, dt, ups)
    x = np.concatenate([q, qd, P[:, 0, 0], P[:, 0, 1], P[:, 1, 1]])
    out = filter_function(robot)(x, markers, np.ones(1), rpy, new_cam, new_imu,
                                          np.append(r_cam, r_imu), np.zeros(3 * n), dt).full().ravel()
    np.testing.assert_allclose(out[:n], want_q, rtol=1e-12, atol=1e-15)


def test_measurement_variances_follow_each_sensors_noise():
    """``filter_inputs``' variances: each sensor's noise propagated through the
    reconstruction, by finite differences at the straight pose (first order)."""
    from softpcc.loop.estimation import filter_inputs

    robot = make_robot(1)
    L0 = robot.segments[0].L0
    cam_std, imu_std = 2e-4, 3e-3                       # [m], [rad]: distinct on purpose
    rec = reconstruction_function(robot)
    m0 = np.array([0.0, 0.0, L0])
    R0 = np.eye(3).reshape(-1)

    def q_of(markers, rpy):
        Rt = rpy_to_matrix(*rpy).reshape(-1)
        return [v.full().ravel() for v in rec(markers, Rt)]

    h = 1e-7
    J_cam = np.stack([(q_of(m0 + h * e, np.zeros(3))[0] - q_of(m0 - h * e, np.zeros(3))[0]) / (2 * h)
                      for e in np.eye(3)], axis=1)      # d q_cam / d marker
    J_imu = np.stack([(q_of(m0, h * e)[1] - q_of(m0, -h * e)[1]) / (2 * h)
                      for e in np.eye(3)], axis=1)      # d bend / d (roll, pitch, yaw)
    assert np.allclose(rec(m0, R0)[0].full().ravel(), 0.0, atol=1e-15)
    r = filter_inputs(robot, 0.004, cam_std, imu_std)["r"]
    np.testing.assert_allclose(r[:3], cam_std**2 * np.sum(J_cam**2, axis=1), rtol=1e-6)
    # the IMU's bending: one angle per component (roll -> ky, pitch -> kx)
    np.testing.assert_allclose(r[3], imu_std**2 * np.max(J_imu**2), rtol=1e-6)
