"""IK: recovery, bounds, tip-task priority, unreachable targets, continuity, baselines."""

import math

import numpy as np
import pytest

from softpcc import ik
from softpcc.ik import fast as ik_fast, problem as ik_problem
from softpcc.model import kinematics as kin
from softpcc.model.robot import make_robot

from helpers import ROOT

RNG = np.random.default_rng(7)


def _random_config(robot, rng, shrink=0.9):
    lo, hi = kin.config_bounds(robot)
    x = rng.uniform(lo, hi) * shrink
    return ik_problem.project(robot, x * shrink)


def _in_bounds(robot, X):
    X = np.atleast_2d(X)
    lo, hi = kin.config_bounds(robot)
    k = robot.n_ik
    ok = True
    for i, s in enumerate(robot.segments):
        ok &= np.all(X[:, k * i] >= s.dL_min - 1e-16) and np.all(X[:, k * i] <= s.dL_max + 1e-16)
        th = np.abs(X[:, k * i + 1]) if k == 2 else np.hypot(X[:, k * i + 1], X[:, k * i + 2])
        ok &= np.all(th <= s.theta_max * (1 + 1e-14))
    return bool(ok)


@pytest.mark.parametrize("N", [1, 2, 3, 4])
@pytest.mark.parametrize("planar", [False, True])
def test_recovers_random_reachable_configurations(N, planar):
    robot = make_robot(N, planar=planar, L0=0.065, links=6)
    K = kin.kinematics(robot)
    for _ in range(8):
        x = _random_config(robot, RNG)
        p = K.pose(x)[0]
        res = ik.solve_point(robot, p)
        assert res.err[0] <= 1e-10, (x, res.x)
        assert len(res.unreachable) == 0
        assert _in_bounds(robot, res.x)
        assert res.solver == "softpcc-gn (generated C)"
        if N == 1 and not planar:
            # unique solution: the configuration itself
            np.testing.assert_allclose(res.x[0], x, atol=1e-9)


def test_bounds_never_violated_including_the_disc():
    for robot in (make_robot(2, L0=0.065), make_robot(3, planar=True, L0=0.065)):
        pts = RNG.normal(size=(60, 3)) * 0.15 + np.array([0, 0, 0.1])
        if robot.planar:
            pts[:, 1] = 0.0
        res = ik.solve_trajectory(robot, pts)
        assert _in_bounds(robot, res.x)
        # many of these are out of reach: some bound is active there
        assert len(res.unreachable) > 0
        for j in range(0, 60, 7):
            r = ik.solve_point(robot, pts[j])
            assert _in_bounds(robot, r.x)


def test_unreachable_returns_nearest_and_flags_index():
    robot = make_robot(1)
    seg = robot.segments[0]
    far = np.array([0.0, 0.0, 1.0])
    res = ik.solve_point(robot, far)  # no exception
    assert list(res.unreachable) == [0]
    np.testing.assert_allclose(res.x[0], [seg.dL_max, 0, 0], atol=1e-12)
    assert res.err[0] == pytest.approx(1.0 - seg.L0 - seg.dL_max, abs=1e-12)
    # a trajectory crossing out of reach: exactly the far points are flagged
    z = np.linspace(0.060, 0.075, 31)
    P = np.stack([np.full_like(z, 0.002), np.zeros_like(z), z], axis=1)
    res = ik.solve_trajectory(robot, P)
    K = kin.kinematics(robot)
    # the longest reachable tip along this line
    z_max = K.pose([seg.dL_max, 0.0, 0.0])[0][2]
    expected = np.nonzero(z > z_max - 1e-4)[0]
    assert set(expected).issubset(set(res.unreachable))
    assert np.all(res.err[res.unreachable] > 1e-12)
    assert np.all(res.err[z < z_max - 2e-3] < 1e-12)
    # nearest: no better configuration than the one returned (compare with IPOPT from it)
    j = res.unreachable[-1]
    ref = ik.solve_point(robot, P[j], ik.IKOptions(solver="ipopt"), x0=res.x[j])
    assert res.err[j] <= ref.err[0] + 1e-10
    # a multi-segment target beyond reach (tip task too): nearest config, flagged
    r4 = make_robot(4, planar=True, L0=0.065)
    res = ik.solve_point(r4, [0.5, 0, 0.1], ik.IKOptions(tip_angle=0.3))
    assert list(res.unreachable) == [0]
    base = ik.solve_point(r4, [0.5, 0, 0.1])  # same warm start, no tip task
    assert res.err[0] <= base.err[0] + 1e-15  # the tip task never costs position
    ref = ik.solve_point(r4, [0.5, 0, 0.1], ik.IKOptions(solver="ipopt"), x0=res.x[0])
    assert res.err[0] <= ref.err[0] + 1e-9
    assert _in_bounds(r4, res.x)


def _s3(points=300):
    t = np.linspace(0, 2 * math.pi, points, endpoint=False)
    return np.stack([0.175 + 0.05 * np.cos(t), 0 * t, 0.100 + 0.05 * np.sin(t)], axis=1)


def test_lexicographic_tip_angle_never_costs_position():
    robot = make_robot(4, planar=True, L0=0.065, links=6)
    P = _s3()
    base = ik.solve_trajectory(robot, P)
    # 0 deg looks unreachable but is not: an S-shaped chain keeps the tip vertical
    # all around the circle (found once the step metric weighs angles by L0)
    for angle, reachable in ((30, True), (20, True), (60, True), (0, True), (200, False)):
        angle = math.radians(angle)
        res = ik.solve_trajectory(robot, P, ik.IKOptions(tip_angle=angle))
        # position as good as without the task (to 1e-14 m: the two runs have different warm starts)
        assert np.all(res.err <= np.maximum(base.err, 1e-14))
        assert res.err.max() <= 1e-13
        assert _in_bounds(robot, res.x)
        if not reachable:
            assert res.tip_err.max() > 1e-3
        else:
            # reachable with the redundancy: met to 1e-6 rad everywhere
            assert res.tip_err.max() <= 1e-6
            np.testing.assert_allclose(res.table["theta"].sum(1), angle, atol=1e-6)
    # a 2-segment planar robot has no redundancy for position + angle at most targets:
    # position stays exact, the angle is only approached
    r2 = make_robot(2, planar=True, L0=0.065)
    P2 = np.array([[0.05, 0, 0.1], [0.06, 0, 0.09]])
    a = ik.solve_trajectory(r2, P2, ik.IKOptions(tip_angle=0.0))
    assert a.err.max() < 1e-13


def test_equal_priority_trades_off():
    robot = make_robot(1, planar=True)
    K = kin.kinematics(robot)
    x = np.array([0.002, 0.8])
    p = K.pose(x)[0]
    lex = ik.solve_point(robot, p, ik.IKOptions(tip_angle=0.3))
    assert lex.err[0] < 1e-13  # position first: the angle cannot be met by a single segment
    assert lex.tip_err[0] == pytest.approx(0.5, abs=1e-9)
    prev_err, prev_tip = 0.0, 0.5 + 1e-9
    for w in (1e-4, 1e-2, 1.0):
        eq = ik.solve_point(robot, p, ik.IKOptions(tip_angle=0.3, priority="equal", weight=w))
        assert eq.err[0] > prev_err and eq.tip_err[0] < prev_tip  # more weight: angle gains
        prev_err, prev_tip = eq.err[0], eq.tip_err[0]
        assert _in_bounds(robot, eq.x)
    # and with redundancy both are met at equal priority
    r4 = make_robot(4, planar=True, L0=0.065)
    res = ik.solve_trajectory(r4, _s3(50), ik.IKOptions(tip_angle=0.5, priority="equal", weight=0.01))
    assert res.err.max() < 1e-12 and res.tip_err.max() < 1e-9


def test_tip_direction_spatial():
    robot = make_robot(3, L0=0.065)
    d = np.array([1.0, 0.0, 1.0]) / math.sqrt(2)
    P = np.array([[0.08, 0.02, 0.15], [0.081, 0.021, 0.149], [0.082, 0.022, 0.148]])
    base = ik.solve_trajectory(robot, P)
    res = ik.solve_trajectory(robot, P, ik.IKOptions(tip_direction=tuple(d)))
    assert res.err.max() <= max(base.err.max(), 1e-15) + 1e-15
    assert res.tip_err.max() < 1e-6
    R = kin.kinematics(robot).pose(res.x[-1])[1]
    np.testing.assert_allclose(R[:, 2], d, atol=1e-6)


def _max_step_ratio(robot, res, P):
    """max over steps of |dx| / (|dp| * |J^+|): bounded by a small number when continuous."""
    K = kin.kinematics(robot)
    worst = 0.0
    for j in range(1, len(P)):
        J = K.tip_jacobian(res.x[j])
        if robot.planar:
            J = J[[0, 2]]
        s_min = np.linalg.svd(J, compute_uv=False)[-1]
        dp = np.linalg.norm(P[j] - P[j - 1])
        worst = max(worst, np.linalg.norm(res.x[j] - res.x[j - 1]) * s_min / max(dp, 1e-300))
    return worst


def test_continuity_through_straight_pose_and_across_phi_pi():
    robot = make_robot(1)
    L0 = robot.segments[0].L0
    # a line through the axis (theta = 0, phi jumps from pi to 0) and a circle
    # around the axis crossing phi = +-pi twice
    s = np.linspace(-0.02, 0.02, 201)
    line = np.stack([s, 0.3 * s, np.full_like(s, 0.97 * L0)], axis=1)
    t = np.linspace(0, 4 * math.pi, 400)
    circle = np.stack([0.015 * np.cos(t), 0.015 * np.sin(t), 0.95 * L0 + 0.002 * np.sin(3 * t)], axis=1)
    for P in (line, circle):
        res = ik.solve_trajectory(robot, P)
        assert res.err.max() < 1e-12
        assert _max_step_ratio(robot, res, P) < 3.0
    # the bending vector passes through 0 (phi flips by pi there) without a jump
    res = ik.solve_trajectory(robot, line)
    phi = res.table["phi"][:, 0]
    assert np.abs(np.diff(phi)).max() > 3.0          # phi itself jumps ...
    assert np.abs(np.diff(res.x[:, 1:], axis=0)).max() < 1e-2   # ... the variables do not
    # multi-segment, redundant: consecutive solutions change minimally (no flips)
    r3 = make_robot(3, L0=0.065)
    t = np.linspace(0, 2 * math.pi, 300)
    P = np.stack([0.04 * np.cos(t), 0.04 * np.sin(t), 0.17 + 0 * t], axis=1)
    res = ik.solve_trajectory(r3, P)
    assert res.err.max() < 1e-12
    assert _max_step_ratio(r3, res, P) < 3.0


def test_warm_start_and_x0():
    robot = make_robot(2, L0=0.065)
    K = kin.kinematics(robot)
    x = np.array([0.001, 0.3, -0.2, -0.002, 0.5, 0.4])
    p = K.pose(x)[0]
    # starting at the answer, the answer is kept (min-norm steps from the warm start)
    res = ik.solve_point(robot, p, ik.IKOptions(x0=tuple(x)))
    np.testing.assert_allclose(res.x[0], x, atol=1e-14)
    res = ik.solve_point(robot, p, x0=x)
    np.testing.assert_allclose(res.x[0], x, atol=1e-14)


def test_ipopt_and_slsqp_agree_with_fast_path():
    robot = make_robot(1, links=10)
    K = kin.kinematics(robot)
    X = np.array([_random_config(robot, RNG, 0.7) for _ in range(4)])
    P = K.tip(X)
    fast = ik.solve_trajectory(robot, P)
    for solver in ("ipopt", "slsqp"):
        res = ik.solve_trajectory(robot, P, ik.IKOptions(solver=solver))
        assert res.solver == solver
        assert res.err.max() < 1e-9
        np.testing.assert_allclose(res.x, fast.x, atol=1e-6)  # unique solution
        assert _in_bounds(robot, res.x)
    # redundant: all reach the targets
    r3 = make_robot(3, L0=0.065)
    P = np.array([[0.1, 0.1, 0.1], [0.101, 0.1, 0.1], [0.102, 0.099, 0.1]])
    for solver in ("ipopt", "slsqp"):
        res = ik.solve_trajectory(r3, P, ik.IKOptions(solver=solver))
        assert res.err.max() < 1e-9
        assert _in_bounds(r3, res.x)


def test_options_validation_and_result_fields():
    with pytest.raises(ValueError):
        ik.IKOptions(solver="fmincon")
    with pytest.raises(ValueError):
        ik.IKOptions(tip_angle=0.1, tip_direction=(0, 0, 1))
    with pytest.raises(ValueError):
        ik.solve_point(make_robot(1), [0, 0, 0.06], ik.IKOptions(tip_angle=0.1))  # spatial robot
    robot = make_robot(2, L0=0.065)
    res = ik.solve_trajectory(robot, [[0.02, 0.0, 0.12], [0.021, 0.0, 0.12]])
    assert res.x.shape == (2, 6) and res.tip.shape == (2, 3) and res.err.shape == (2,)
    assert res.tip_err is None
    assert set(res.table) == {"L", "theta", "phi", "theta_x", "theta_y"}
    assert res.table["L"].shape == (2, 2)
    assert res.ms_per_point > 0 and res.wall_time_s > 0


def test_compiled_solver_cache_on_disk(tmp_path, monkeypatch):
    robot = make_robot(1)
    fs = ik_fast.fast_solver(robot)
    assert fs.library.exists() and fs.library.parent == ik_fast.cache_dir()
    o = ik.IKOptions()
    fs2 = ik_fast.FastSolver(ik_fast._layout_robot(robot), "polygon", "none", "-", o.iter_per_point, o.max_iter, o.chunk)
    assert fs2.cached and fs2.library == fs.library


@pytest.mark.slow
def test_benchmark_targets():
    from softpcc.bench import ik as bench_ik
    out = bench_ik.run(cases=["S1 m=10", "S2", "S3 tip=30deg"], baseline_points=20, repeats=3)
    c = {e["case"]: e for e in out["cases"]}
    s1 = c["S1 m=10"]["solvers"]["softpcc"]
    assert s1["ms_per_point"] <= 0.010 and s1["mean_error_m"] <= 1e-12
    assert c["S1 m=10"]["speedup"]["slsqp"] >= 100
    s2 = c["S2"]["solvers"]["softpcc"]
    assert s2["ms_per_point"] <= 0.05 and s2["mean_error_m"] <= 1e-12
    s3 = c["S3 tip=30deg"]["solvers"]["softpcc"]
    assert s3["ms_per_point"] <= 0.1 and s3["max_tip_err_rad"] <= 1e-6


def _largest_rate_change(robot, targets, opts, h):
    """The largest change in one step of a variable's rate along the IK path [m/s] (angles by L0)."""
    L0 = np.repeat([s.L0 for s in robot.segments], robot.n_ik)
    scale = np.where(np.arange(L0.size) % robot.n_ik == 0, 1.0, L0)
    X = ik.solve_trajectory(robot, targets, opts).x * scale
    return float(np.abs(np.diff(np.diff(X, axis=0), axis=0)).max() / h)


@pytest.mark.parametrize("file", ["e4_saddle_hanging_closed_loop.toml",
                                  "s3_circle_4seg_tip30_closed_loop.toml"])
def test_the_path_keeps_its_rate_where_a_strain_reaches_its_bound(file):
    """E4's and S3's IK reach the strain bounds (E4 at 4.36, 12.4, 28.1 s, S3 at 5.6 s).
    A path whose rate is continuous (C1) changes its rate per step in proportion to the
    step: halving h halves it.  With hard bounds (``bound_margin = 0``, the IK before
    issue 23) the rate jumped in one point (E4 0.27 m/s, S3 0.06 m/s at any h: up to 20x
    the rate before), which the feedforward's damping term and lag inversion turned
    into 40-60 kPa steps in one control period.  The whole run, three steps."""
    from softpcc.scenario import load_scenario

    sc = load_scenario(ROOT / "scenarios" / file)
    robot, kw = sc.robot(), sc.ik_kwargs()
    for margin, c1 in ((ik.IKOptions().bound_margin, True), (0.0, False)):
        opts = ik.IKOptions(**kw, bound_margin=margin)
        dv = [_largest_rate_change(robot, sc.targets_at(np.arange(0.0, sc.duration, h)), opts, h)
              for h in (0.004, 0.002, 0.001)]
        ratios = dv[0] / dv[1], dv[1] / dv[2]
        if c1:
            assert min(ratios) > 1.8, (dv, ratios)
        else:  # the kink: about the same jump at every h (the test sees it)
            assert min(ratios) < 1.3 and dv[-1] > 0.04, (dv, ratios)


def test_bound_margin_is_checked():
    with pytest.raises(ValueError, match="bound_margin"):
        ik.IKOptions(bound_margin=0.6)
