"""Trajectories: the paper's formulas, S1/E reachability, expressions, CSV."""

import math

import numpy as np
import pytest
from scipy.optimize import least_squares

from softpcc.model import trajectories as T
from softpcc.errors import ScenarioError


# ---------------------------------------------------------------- S2, REFERENCE §8

def _s2_reference_mm(piece, t):
    c, s = math.cos(t), math.sin(t)
    if piece == 1:
        return 100 + 30 * c, 100 - 15 * abs(c), 100 + 30 * s * c
    if piece == 2:
        return 100 + 30 * s * c, 100 + 30 * c, 100 + 15 * abs(c)
    if piece == 3:
        return 100 + 30 * s * c, 100 + 30 * c, 100 - 15 * abs(c)
    return 100 + 30 * c, 100 + 15 * abs(c), 100 + 30 * s * c


def test_s2_has_four_pieces_of_250_points_over_the_printed_ranges():
    t, P = T.s2_flower()
    assert t.shape == (1000,) and P.shape == (1000, 3)
    starts = [-math.pi / 2, math.pi / 2, 3 * math.pi / 2, 5 * math.pi / 2]
    for k, a in enumerate(starts):
        piece = t[250 * k: 250 * (k + 1)]
        np.testing.assert_allclose(piece, np.linspace(a, a + math.pi, 250), rtol=0, atol=1e-15)


@pytest.mark.parametrize("index", [0, 1, 77, 249, 250, 400, 499, 500, 613, 750, 999])
def test_s2_points_match_reference_formulas(index):
    t, P = T.s2_flower()
    piece = index // 250 + 1
    expected = np.array(_s2_reference_mm(piece, t[index])) / 1000.0
    np.testing.assert_allclose(P[index], expected, rtol=0, atol=1e-15)


def test_s2_evaluated_anywhere_is_continuous_and_matches_pieces():
    u = np.linspace(-math.pi / 2, 7 * math.pi / 2, 5001)
    P = T.s2_flower_at(u)
    assert np.max(np.linalg.norm(np.diff(P, axis=0), axis=1)) < 2e-4  # steps of 0.1 mm, no jump
    for tt in (0.3, 2.0, 4.0, 9.0):
        piece = 1 + int(np.searchsorted([math.pi / 2, 3 * math.pi / 2, 5 * math.pi / 2], tt))
        np.testing.assert_allclose(T.s2_flower_at(np.array([tt]))[0],
                                   np.array(_s2_reference_mm(piece, tt)) / 1000, atol=1e-15)


# ---------------------------------------------------------------- S3, E1, E3, E4

def test_s3_circle_maps_paper_xy_to_world_xz():
    t, P = T.s3_circle()
    assert P.shape == (1000, 3)
    np.testing.assert_array_equal(P[:, 1], 0.0)
    for i in (0, 123, 999):
        np.testing.assert_allclose(P[i], [(175 + 50 * math.cos(t[i])) / 1000, 0.0,
                                          (100 + 50 * math.sin(t[i])) / 1000], atol=1e-15)
    assert t[0] == 0.0 and t[-1] < 2 * math.pi  # closed curve: start not repeated


def test_e_trajectories_match_printed_formulas():
    for tt in (0.0, 0.7, 3.3, 12.0):
        np.testing.assert_allclose(T.e1_circle_at(np.array([tt]))[0],
                                   [0.02 * math.cos(6 * tt), 0.02 * math.sin(6 * tt), 0.06], atol=1e-16)
        np.testing.assert_allclose(T.e3_spiral_at(np.array([tt]))[0],
                                   [0.05 * math.cos(0.4 * tt), 0.05 * math.sin(0.4 * tt),
                                    -0.11 - 0.0005 * tt], atol=1e-16)
        np.testing.assert_allclose(T.e4_saddle_at(np.array([tt]))[0],
                                   [0.05 * math.cos(0.4 * tt), 0.05 * math.sin(0.4 * tt),
                                    -0.11 - 0.05 * math.sin(0.4 * tt) * math.cos(0.4 * tt)], atol=1e-16)


# ---------------------------------------------------------------- S1 reachability

L0_S1 = 0.0644


def test_s1_flower_has_1000_points_and_four_petals():
    t, P = T.s1_flower()
    assert P.shape == (1000, 3)
    r = np.hypot(P[:, 0], P[:, 1])
    # four maxima of r (petal tips) at s = 0, pi/2, pi, 3pi/2
    peaks = [i for i in range(1000) if r[i] > r[i - 1] and r[i] >= r[(i + 1) % 1000]]
    assert len(peaks) == 4
    np.testing.assert_allclose(t[peaks], [0, math.pi / 2, math.pi, 3 * math.pi / 2], atol=1e-12)


def test_s1_flower_reachable_by_analytic_single_segment_ik():
    _, P = T.s1_flower()
    r = np.hypot(P[:, 0], P[:, 1])
    theta = 2 * np.arctan2(r, P[:, 2])
    L = np.linalg.norm(P, axis=1) * (theta / 2) / np.sin(theta / 2)
    assert np.all(L >= 0.9 * L0_S1 + 1e-3), L.min()       # >= 1 mm inside the bounds
    assert np.all(L <= 1.1 * L0_S1 - 1e-3), L.max()
    assert np.all(theta <= math.radians(140.0))
    assert np.all(r > 0)                                    # never through the singular axis
    # with length change along it (E2 needs it): at least +-5 % of L0
    assert L.min() < 0.95 * L0_S1 and L.max() > 1.05 * L0_S1
    # the module's helper agrees with the formula
    L2, th2, _ = T.single_segment_reach(P)
    np.testing.assert_allclose(L2, L, rtol=1e-14)
    np.testing.assert_allclose(th2, theta, rtol=1e-14)


def _arc_tip(L, theta, phi):
    if abs(theta) < 1e-12:
        return np.array([0.0, 0.0, L])
    k = L / theta
    return np.array([k * math.cos(phi) * (1 - math.cos(theta)),
                     k * math.sin(phi) * (1 - math.cos(theta)), k * math.sin(theta)])


def test_single_segment_reach_inverts_the_exact_arc():
    rng = np.random.default_rng(0)
    for _ in range(50):
        L = rng.uniform(0.05, 0.08)
        th = rng.uniform(0.01, math.radians(140))
        ph = rng.uniform(-math.pi, math.pi)
        L2, th2, ph2 = T.single_segment_reach(_arc_tip(L, th, ph)[None])
        assert abs(L2[0] - L) < 1e-14 and abs(th2[0] - th) < 1e-12 and abs(ph2[0] - ph) < 1e-12


def test_e1_circle_reachable_by_one_segment():
    _, P = T.e1_circle(t_end=10.0, points=500)
    L, theta, _ = T.single_segment_reach(P)
    assert np.all((L > 0.9 * L0_S1) & (L < 1.1 * L0_S1)) and np.all(theta < math.radians(140))


# ---------------------------------------------------------------- E3/E4: 2 hanging segments

def _rz(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def _ry(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _fk_hanging(q):
    """Exact-arc FK of a chain along -Z (base Rx(pi)), q = (L, theta_x, theta_y) per segment."""
    R = np.diag([1.0, -1.0, -1.0])
    p = np.zeros(3)
    for L, tx, ty in q.reshape(-1, 3):
        th, ph = math.hypot(tx, ty), math.atan2(ty, tx)
        p = p + R @ _arc_tip(L, th, ph)
        R = R @ _rz(ph) @ _ry(th) @ _rz(-ph)
    return p


def _max_residual(P, L0, strain_max, strain_min=-0.10, nseg=2):
    thmax = math.radians(140)
    lo = np.tile([L0 * (1 + strain_min), -thmax, -thmax], nseg)
    hi = np.tile([L0 * (1 + strain_max), thmax, thmax], nseg)
    x = np.tile([L0, 0.3, 0.0], nseg)
    worst = 0.0
    for p in P:
        r = least_squares(lambda q: _fk_hanging(q) - p, np.clip(x, lo, hi), bounds=(lo, hi),
                          xtol=1e-15, ftol=1e-15, gtol=1e-15)
        x = r.x
        worst = max(worst, float(np.linalg.norm(r.fun)))
    return worst


def test_e3_spiral_reachable_by_two_hanging_segments_for_30_s():
    _, P = T.e3_spiral(t_end=30.0, points=25)
    assert _max_residual(P, 0.0644, 0.10) < 1e-9


def test_e4_saddle_needs_strain_max_020_for_two_hanging_segments():
    _, P = T.e4_saddle(points=25)
    deepest = P[np.argsort(P[:, 2])[:2]]
    assert _max_residual(deepest, 0.0644, 0.10) > 1e-3    # why the scenario widens the bound
    assert _max_residual(P, 0.0644, 0.20) < 1e-9


# ---------------------------------------------------------------- expressions

def test_expression_is_vectorised_and_correct():
    e = T.compile_expression("100 + 30*sin(t)*cos(t) - abs(-2)**2 / sqrt(4) + exp(0)*log(e) + pi*0")
    t = np.linspace(0, 3, 7)
    np.testing.assert_allclose(e(t), 100 + 30 * np.sin(t) * np.cos(t) - 2 + 1, rtol=1e-15)
    assert T.compile_expression("60")(t).shape == t.shape
    assert T.compile_expression(2.5)(t).tolist() == [2.5] * 7
    np.testing.assert_allclose(T.compile_expression("-t**2 + tan(t/10)")(t), -t**2 + np.tan(t / 10))


@pytest.mark.parametrize("src, fragment", [
    ("cos(u)", "unknown name 'u'"),
    ("__import__('os').system('true')", "unknown function"),
    ("__import__('os')", "unknown function '__import__'"),
    ("t.real", "Attribute not allowed"),
    ("[t]", "List not allowed"),
    ("t if t else 1", "IfExp not allowed"),
    ("t // 2", "operator FloorDiv not allowed"),
    ("sin(t, t)", "exactly one argument"),
    ("sin", "used without arguments"),
    ("'a'", "is not a number"),
    ("t +", "invalid expression"),
    ("", "empty expression"),
])
def test_expression_rejects_everything_outside_the_whitelist(src, fragment):
    with pytest.raises(ScenarioError) as ei:
        T.compile_expression(src, file="f.toml", key="[trajectory] x")
    msg = str(ei.value)
    assert msg.startswith("f.toml: [trajectory] x = ") and fragment in msg and "\n" not in msg


def test_expression_overflow_is_reported_not_hung():
    with pytest.raises(ScenarioError, match="not finite"):
        T.expr_trajectory([dict(t_start=0, t_end=1, points=3, x="9**9**9", y=0, z=0)], file="f.toml")
    with pytest.raises(ScenarioError, match=r"\[trajectory\] z = \"log\(t\)\": not finite at t = 0"):
        T.expr_trajectory([dict(t_start=0, t_end=1, points=3, x=0, y=0, z="log(t)")], file="f.toml")


def test_evaluate_constant():
    assert T.evaluate_constant("-pi/2") == -math.pi / 2
    assert T.evaluate_constant(3) == 3.0
    with pytest.raises(ScenarioError, match="unknown name 't'"):
        T.evaluate_constant("2*t", file="f.toml", key="[trajectory] t_end")


# ---------------------------------------------------------------- CSV and the Trajectory container

def test_csv_trajectory_reads_named_columns_and_scales(tmp_path):
    f = tmp_path / "p.csv"
    f.write_text("# a comment\nz,t,x,y,extra\n60,0,20,0,a\n60,0.5,0,20,b\n")
    tr = T.load_csv_trajectory(f, length_scale=1e-3)
    np.testing.assert_array_equal(tr.t, [0, 0.5])
    np.testing.assert_allclose(tr.P, [[0.02, 0, 0.06], [0, 0.02, 0.06]], atol=1e-17)
    np.testing.assert_allclose(tr.at_elapsed([0.25, 9.0]), [[0.01, 0.01, 0.06], [0, 0.02, 0.06]])


@pytest.mark.parametrize("content, fragment", [
    ("0,0,0,0\n1,1,1,1\n", "has no header"),
    ("t,x,y\n0,0,0\n1,1,1\n", "lacks column z"),
    ("t,x,y,z\n0,0,0,0\n1,abc,1,1\n", "line 3: column x = 'abc' is not a finite number"),
    ("t,x,y,z\n0,0,0,0\n", "needs at least 2 points"),
    ("t,x,y,z\n1,0,0,0\n0,0,0,0\n", "line 3: t decreases"),
    ("", "is empty"),
])
def test_csv_errors(tmp_path, content, fragment):
    f = tmp_path / "bad.csv"
    f.write_text(content)
    with pytest.raises(ScenarioError) as ei:
        T.load_csv_trajectory(f, file="s.toml", key="[trajectory] file", value="bad.csv")
    msg = str(ei.value)
    assert msg.startswith('s.toml: [trajectory] file = "bad.csv": ') and fragment in msg


def test_csv_missing_file(tmp_path):
    with pytest.raises(ScenarioError, match="cannot read CSV .*No such file"):
        T.load_csv_trajectory(tmp_path / "nope.csv")


def test_at_elapsed_follows_pieces_and_holds_the_end():
    tr = T.paper_trajectory("S2")
    assert tr.span == pytest.approx(4 * math.pi)
    np.testing.assert_allclose(tr.at_elapsed(tr.elapsed), tr.P, atol=1e-16)
    np.testing.assert_allclose(tr.at_elapsed([100.0])[0], tr.P[-1], atol=1e-16)
    np.testing.assert_allclose(tr.at_elapsed([-1.0])[0], tr.P[0], atol=1e-16)
    s1 = T.paper_trajectory("S1")
    assert s1.span == pytest.approx(2 * math.pi)      # the full closed curve, not the last sample
    np.testing.assert_allclose(s1.at_elapsed([2 * math.pi])[0], s1.P[0], atol=1e-15)


def test_paper_trajectory_rejects_bad_arguments():
    with pytest.raises(ValueError, match="fixed"):
        T.paper_trajectory("S2", points=10)
    with pytest.raises(ValueError, match="unknown paper trajectory"):
        T.paper_trajectory("S9")
