"""Kinematics: closed forms, arc limit, analytic IK, Jacobians, orientation chain, hanging base."""

import math

import numpy as np
import pytest

from softpcc.model import kinematics as kin
from softpcc import ik
from softpcc.ik import problem as ik_problem
from softpcc.model.robot import make_robot

RNG = np.random.default_rng(1234)
THETAS = np.array([0.0, 1e-12, 1e-9, 1e-6, 1e-4, 3e-3, 9.99e-3, 1.001e-2, 0.05, 0.3, 1.0, 2.0, 2.4])


def _local_tip(robot, L, theta, phi, model="polygon"):
    """Single-segment tip for (L, theta, phi) through kinematics.kinematics."""
    seg = robot.segments[0]
    x = np.array([L - seg.L0, theta * math.cos(phi), theta * math.sin(phi)])
    return kin.kinematics(robot, model).pose(x)[0]


@pytest.mark.parametrize("m", [1, 2, 6, 10, 100])
def test_closed_form_polygon_matches_loop_sums(m):
    robot = make_robot(1, links=m)
    L = robot.segments[0].L0 * 1.05
    for theta in THETAS:
        for phi in (0.0, 0.7, -2.9, math.pi):
            S, C = kin.polygon_sums(theta, m)
            ref = (L / m) * np.array([math.cos(phi) * S, math.sin(phi) * S, C])
            got = _local_tip(robot, L, theta, phi)
            np.testing.assert_allclose(got, ref, rtol=0, atol=1e-15 + 1e-14 * abs(L))


@pytest.mark.parametrize("theta", [0.2, 1.0, 2.4])
def test_polygon_arc_gap_falls_as_inverse_m_squared(theta):
    L, phi = 0.0644, 0.4
    gaps = []
    for m in (2, 4, 10, 30, 100, 300):
        robot = make_robot(1, links=m)
        pa = _local_tip(robot, L, theta, phi, "arc")
        pp = _local_tip(robot, L, theta, phi, "polygon")
        gap = np.linalg.norm(pp - pa)
        predicted = np.linalg.norm(pa) * theta ** 2 / (24 * m ** 2)
        # a/sin(a) - 1 = a^2/6 (1 + 7 a^2/60 + ...), a = theta/(2m)
        a = theta / (2 * m)
        assert gap == pytest.approx(predicted, rel=0.15 * a * a + 1e-6)
        gaps.append(gap * m * m)
    # m^2 * gap is constant (to the next order)
    assert np.ptp(gaps) / np.mean(gaps) < 0.15 * (theta / 4) ** 2 + 1e-6


def test_arc_continuous_with_series_at_tiny_theta():
    robot = make_robot(1)
    L = 0.07
    for theta in (1e-12, 1e-8, 1e-5, 1e-3, 0.0099999, 0.0100001, 0.02):
        for phi in (0.3, -2.0):
            got = _local_tip(robot, L, theta, phi, "arc")
            t2 = theta * theta
            c = 0.5 - t2 / 24 + t2 * t2 / 720 - t2 ** 3 / 40320
            s = 1 - t2 / 6 + t2 * t2 / 120 - t2 ** 3 / 5040
            ref = L * np.array([theta * math.cos(phi) * c, theta * math.sin(phi) * c, s])
            np.testing.assert_allclose(got, ref, rtol=0, atol=5e-17)
    # no jump across the series threshold: compare to the exact, cancellation-free formula
    for theta in np.linspace(0.0099, 0.0101, 41):
        got = _local_tip(robot, L, theta, 0.0, "arc")
        ref = L * np.array([2 * math.sin(theta / 2) ** 2 / theta, 0.0, math.sin(theta) / theta])
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-16)


@pytest.mark.parametrize("model,m", [("arc", 6), ("polygon", 6), ("polygon", 10), ("polygon", 100)])
def test_analytic_ik_vs_ours(model, m):
    robot = make_robot(1, links=m)
    seg = robot.segments[0]
    n = 12
    # random arc configurations well inside the bounds
    L = seg.L0 * (1 + RNG.uniform(-0.06, 0.06, n))
    theta = RNG.uniform(0.05, 2.0, n)
    phi = RNG.uniform(-3.0, 3.0, n)
    targets = np.array([_local_tip(robot, a, b, c, "arc") for a, b, c in zip(L, theta, phi)])
    La, tha, pha = kin.analytic_ik(targets)
    np.testing.assert_allclose(La, L, rtol=1e-12)
    opt = ik.IKOptions(model=model)
    for j, p in enumerate(targets):
        res = ik.solve_point(robot, p, opt)
        if m == 100 or model == "arc" or La[j] * math.sin(tha[j] / (2 * m)) / (tha[j] / (2 * m)) > seg.L0 + seg.dL_min:
            assert res.err[0] < 1e-12
            tb = res.table
            assert tb["theta"][0, 0] == pytest.approx(tha[j], abs=1e-9)
            assert tb["phi"][0, 0] == pytest.approx(pha[j], abs=1e-9)
            a = tha[j] / (2 * m)
            gap = 0.0 if model == "arc" else La[j] * (1 - math.sin(a) / a)
            # the polygon needs less length for the same chord: L_arc - L_poly = L_arc (1 - sinc(theta/2m))
            assert La[j] - tb["L"][0, 0] == pytest.approx(gap, abs=1e-12)


@pytest.mark.parametrize("N,planar,model", [(1, False, "polygon"), (2, True, "polygon"),
                                            (3, False, "arc"), (3, False, "polygon"), (4, True, "arc")])
def test_jacobian_vs_central_differences(N, planar, model):
    robot = make_robot(N, planar=planar, links=5)
    K = kin.kinematics(robot, model)
    lo, hi = kin.config_bounds(robot)
    xs = [np.zeros(K.n)] + [RNG.uniform(lo, hi) * 0.6 for _ in range(4)]
    # a configuration with one segment exactly straight
    x = RNG.uniform(lo, hi) * 0.6
    x[1:robot.n_ik] = 0.0
    xs.append(x)
    h = 1e-6
    for x in xs:
        J = K.tip_jacobian(x)
        Jfd = np.empty_like(J)
        for i in range(K.n):
            e = np.zeros(K.n)
            e[i] = h
            Jfd[:, i] = (K.pose(x + e)[0] - K.pose(x - e)[0]) / (2 * h)
        np.testing.assert_allclose(J, Jfd, atol=1e-8, rtol=0)


def _Rz(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def _Ry(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1.0, 0], [-s, 0, c]])


def _numpy_chain(robot, x):
    """Independent chain: loop sums for the local tip, Rz(phi) Ry(theta) Rz(-phi) accumulated."""
    p, R = np.zeros(3), robot.base_rotation.copy()
    tb = kin.config_table(robot, x)
    for i, seg in enumerate(robot.segments):
        L, th, ph = tb["L"][0, i], tb["theta"][0, i], tb["phi"][0, i]
        S, C = kin.polygon_sums(th, seg.links)
        p = p + R @ ((L / seg.links) * np.array([math.cos(ph) * S, math.sin(ph) * S, C]))
        R = R @ _Rz(ph) @ _Ry(th) @ _Rz(-ph)
    return p, R


@pytest.mark.parametrize("N,planar,base", [(2, False, "up"), (3, False, "up"), (4, False, "up"),
                                           (4, True, "up"), (2, False, "down"), (3, True, "down")])
def test_orientation_accumulates_over_all_segments(N, planar, base):
    robot = make_robot(N, planar=planar, base=base, links=4)
    K = kin.kinematics(robot)
    lo, hi = kin.config_bounds(robot)
    for _ in range(5):
        x = ik_problem.project(robot, RNG.uniform(lo, hi))
        p, R, _ = K.pose(x)
        pr, Rr = _numpy_chain(robot, x)
        np.testing.assert_allclose(p, pr, atol=1e-14)
        np.testing.assert_allclose(R, Rr, atol=1e-13)


def test_hanging_base():
    up = make_robot(2, links=6)
    down = make_robot(2, links=6, base="down")
    Ku, Kd = kin.kinematics(up), kin.kinematics(down)
    z = np.zeros(Ku.n)
    np.testing.assert_allclose(Kd.pose(z)[0], [0, 0, -up.total_length], atol=1e-15)
    lo, hi = kin.config_bounds(up)
    B = np.diag([1.0, -1.0, -1.0])
    for _ in range(5):
        x = ik_problem.project(up, RNG.uniform(lo, hi))
        np.testing.assert_allclose(Kd.pose(x)[0], B @ Ku.pose(x)[0], atol=1e-15)
        np.testing.assert_allclose(Kd.pose(x)[1], B @ Ku.pose(x)[1], atol=1e-14)
    # the analytic IK with the base rotation inverts the hanging segment
    one = make_robot(1, base="down")
    x = np.array([0.003, 0.4, -0.2])
    p = kin.kinematics(one, "arc").pose(x)[0]
    L, th, ph = kin.analytic_ik(p, one.base_rotation)
    assert L == pytest.approx(one.segments[0].L0 + 0.003, abs=1e-14)
    assert th == pytest.approx(math.hypot(0.4, 0.2), abs=1e-12)
    assert ph == pytest.approx(math.atan2(-0.2, 0.4), abs=1e-12)
