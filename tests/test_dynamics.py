"""Physics tests of softpcc.model.dynamics (REFERENCE §5; issue 3, "Tests that can fail")."""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from softpcc.model import dynamics as dy
from softpcc.model import plant as plant_mod
from softpcc.model import kinematics as kin
from softpcc.model.symbolic import SymbolicModel
from softpcc.model.robot import make_robot

LAYOUTS = [(n, planar) for n in (1, 2, 3, 4) for planar in (False, True)]


def rand_q(robot, rng, scale=1.0):
    """Random configuration inside the IK box (strain +-10 %, |theta| <~ 140 deg)."""
    q = []
    for seg in robot.segments:
        eps = rng.uniform(seg.strain_min, seg.strain_max) * scale
        th = rng.uniform(0, seg.theta_max) * scale
        phi = rng.uniform(-math.pi, math.pi)
        if robot.planar:
            q += [eps, th * math.copysign(1.0, phi) / seg.L0]
        else:
            q += [eps, th * math.cos(phi) / seg.L0, th * math.sin(phi) / seg.L0]
    return np.array(q)


def no_damping(robot):
    p = dy.param_values(robot).copy()
    for i in range(1, robot.n_segments + 1):
        p[dy.param_index(robot, f"seg{i}.damping_strain")] = 0.0
        p[dy.param_index(robot, f"seg{i}.damping_curvature")] = 0.0
    return p


def with_gravity(robot, g):
    p = dy.param_values(robot).copy()
    p[dy.param_index(robot, "gravity")] = g
    return p


# ---------------------------------------------------------------------------
# inertia
# ---------------------------------------------------------------------------
@pytest.mark.parametrize("n_seg,planar", LAYOUTS)
def test_mass_matrix_symmetric_positive_definite(n_seg, planar):
    robot = make_robot(n_seg, planar=planar)
    d = dy.dynamics(robot)
    rng = np.random.default_rng(n_seg + 10 * planar)
    for _ in range(10):
        M = d.mass_matrix(rand_q(robot, rng))
        assert np.allclose(M, M.T, rtol=0, atol=1e-14 * np.abs(M).max())
        w = np.linalg.eigvalsh(M)
        assert w[0] > 1e-8 * w[-1] > 0


@pytest.mark.parametrize("n_seg,planar", [(1, False), (3, False), (2, True)])
def test_mdot_minus_2c_skew_symmetric(n_seg, planar):
    robot = make_robot(n_seg, planar=planar)
    d = dy.dynamics(robot)
    rng = np.random.default_rng(3)
    for _ in range(5):
        q = rand_q(robot, rng)
        qd = rng.normal(size=d.n) * np.tile([0.5] + [5.0] * (d.n // n_seg - 1), n_seg)
        dl = 1e-6
        Mdot = (d.mass_matrix(q + dl * qd) - d.mass_matrix(q - dl * qd)) / (2 * dl)  # FD along qd
        S = Mdot - 2 * d.coriolis_matrix(q, qd)
        scale = np.abs(Mdot).max()
        assert np.abs(S + S.T).max() < 1e-6 * scale
        # the cheap vector C qd agrees with the Christoffel matrix
        assert np.allclose(d.coriolis(q, qd), d.coriolis_matrix(q, qd) @ qd,
                           rtol=1e-9, atol=1e-12 * np.abs(d.coriolis(q, qd)).max())


def test_inverse_dynamics_matches_matrices():
    robot = make_robot(3)
    d = dy.dynamics(robot)
    ID = dy.inverse_dynamics(robot)
    rng = np.random.default_rng(4)
    q, v, a = rand_q(robot, rng), rng.normal(size=d.n) * 3, rng.normal(size=d.n) * 30
    ref = d.mass_matrix(q) @ a + d.coriolis(q, v) + d.gravity(q)
    got = np.asarray(ID(q, v, a, d.p0)).ravel()
    assert np.allclose(got, ref, rtol=1e-10, atol=1e-12 * np.abs(ref).max())


@pytest.mark.parametrize("planar", [False, True])
def test_mass_times_matches_the_formed_mass_matrix(planar):
    # two implementations: M from the point Jacobians, M a from the inverse dynamics
    robot = make_robot(3, planar=planar, base="down")
    d = dy.dynamics(robot)
    rng = np.random.default_rng(7)
    q, a = rand_q(robot, rng), rng.normal(size=d.n) * 30
    p = d.p0.copy()
    p[-1] = 50.0          # gravity must not enter M a
    ref = d.mass_matrix(q, p) @ a
    got = np.asarray(d.Ma(q, a, p)).ravel()
    assert np.allclose(got, ref, rtol=1e-11, atol=1e-13 * np.abs(ref).max())


def test_plant_ode_matches_the_dynamics_forward_solve():
    # the plant's ODE (inverse dynamics at zero acceleration, generic QR solve)
    # against Dynamics.ode (C q' and G from the Christoffel form, casadi.solve on M)
    robot = make_robot(3, base="down")
    d = dy.dynamics(robot)
    ode = plant_mod.plant_ode(robot, plant_mod.plant_parts(robot))
    rng = np.random.default_rng(8)
    x = np.concatenate([rand_q(robot, rng), rng.normal(size=d.n) * 3])
    u = rng.uniform(-50e3, 50e3, size=d.nu)
    ref = np.asarray(d.ode(x, u, d.p0)).ravel()
    got = np.asarray(ode(x, u, d.p0)).ravel()
    assert np.allclose(got, ref, rtol=1e-10, atol=1e-12 * np.abs(ref).max())


def test_quadrature_converged_and_rigid_limit():
    """5 Gauss points per segment vs 12 agree; straight M matches the rod integrals."""
    robot = make_robot(2)
    q = rand_q(robot, np.random.default_rng(5))
    M5 = dy.dynamics(robot, 5).mass_matrix(q)
    M12 = dy.dynamics(robot, 12).mass_matrix(q)
    assert np.abs(M5 - M12).max() < 1e-6 * np.abs(M12).max()
    one = make_robot(1)
    s = one.segments[0]
    M0 = dy.dynamics(one).mass_matrix(np.zeros(3))
    # straight: x = sigma^2 kx / 2 (+ rotation sigma kx), z = sigma (1 + eps)
    m_eps = s.mass * s.L0 ** 2 / 3
    m_k = s.mass * s.L0 ** 4 / 20 + s.mass * s.radius ** 2 / 4 * s.L0 ** 2 / 3
    assert M0[0, 0] == pytest.approx(m_eps, rel=1e-12)
    assert M0[1, 1] == pytest.approx(m_k, rel=1e-12)
    assert M0[2, 2] == pytest.approx(m_k, rel=1e-12)
    assert abs(M0[0, 1]) < 1e-20


# ---------------------------------------------------------------------------
# energy
# ---------------------------------------------------------------------------
def _energy_setup():
    robot = make_robot(1)
    d = dy.dynamics(robot)
    p = no_damping(robot)
    s = robot.segments[0]
    q0 = np.array([0.06, math.radians(60) / s.L0, math.radians(-30) / s.L0])
    x0 = np.concatenate([q0, np.zeros(3)])
    return robot, d, p, x0


def _energy_run(robot, d, p, x0, step, h, n_steps, res_tol):
    n = d.n
    E_eq = d.potential_energy(d.equilibrium(np.zeros(d.nu), p), p)
    E0 = d.total_energy(x0[:n], x0[n:], p)
    x, E = x0.copy(), []
    for _ in range(n_steps):
        x, res = step(x, np.zeros(d.nu), p, h)
        assert float(res) < res_tol
        x = np.asarray(x).ravel()
        E.append(d.total_energy(x[:n], x[n:], p))
    E = np.array(E)
    osc = E0 - E_eq
    assert osc > 0
    k = n_steps // 6
    return np.abs(E - E0).max() / osc, abs(E[-k:].mean() - E[:k].mean()) / osc


def test_energy_conserved_implicit_midpoint():
    """R = 0, u = 0, gravity on, released from 60 deg / 6 % strain: implicit midpoint with
    full Newton at h = 2 ms keeps |E - E0| < 5e-3 of the oscillation energy over 3 s
    (~15 bending and ~90 strain oscillations; bounded O(h^2) error of a symplectic
    scheme), and the mean energy drifts by < 1e-5."""
    robot, d, p, x0 = _energy_setup()
    step = plant_mod.implicit_midpoint(robot, n_newton=3, jacobian="each")
    dev, drift = _energy_run(robot, d, p, x0, step, 2e-3, 1500, 1e-10)
    assert dev < 5e-3 and drift < 1e-5


def test_energy_conserved_default_plant_step():
    """The FMU's step as built (modified Newton, 3 iterations, 4 ms), undamped, released
    from 20 deg / 2 % strain: |E - E0| < 5e-3 of the oscillation energy, drift < 2e-4."""
    robot = make_robot(1)
    d = dy.dynamics(robot)
    p = no_damping(robot)
    s = robot.segments[0]
    x0 = np.concatenate([[0.02, math.radians(20) / s.L0, math.radians(-10) / s.L0], np.zeros(3)])
    pm = plant_mod.plant_model(robot, disturbance=False)
    dev, drift = _energy_run(robot, d, p, x0, pm.step, pm.default_step, 750, 1e-5)
    assert dev < 5e-3 and drift < 2e-4


def test_energy_conserved_rk45():
    robot, d, p, x0 = _energy_setup()
    n = d.n
    f = lambda t, x: np.asarray(d.ode(x, np.zeros(3), p)).ravel()
    sol = solve_ivp(f, (0, 1.0), x0, method="RK45", rtol=1e-9, atol=1e-12, t_eval=np.linspace(0, 1, 200))
    assert sol.success
    E = np.array([d.total_energy(x[:n], x[n:], p) for x in sol.y.T])
    E_eq = d.potential_energy(d.equilibrium(np.zeros(3), p), p)
    assert np.abs(E - E[0]).max() < 1e-6 * (E[0] - E_eq)


def test_potential_gradients_are_the_forces():
    """K = dU_e/dq (closed-form tanh antiderivative) and G = dV_g/dq."""
    for robot in (make_robot(2), make_robot(2, planar=True, base="down")):
        d = dy.dynamics(robot)
        S = d.sym
        dVe = ca.Function("dVe", [S.q, S.p], [ca.gradient(S.Ve, S.q)])
        dVg = ca.Function("dVg", [S.q, S.p], [ca.gradient(S.Vg, S.q)])
        q = rand_q(robot, np.random.default_rng(6))
        K = d.stiffness(q)
        assert np.allclose(np.asarray(dVe(q, d.p0)).ravel(), K, rtol=1e-10, atol=1e-14)
        assert np.allclose(np.asarray(dVg(q, d.p0)).ravel(), d.gravity(q), rtol=1e-10, atol=1e-16)
        # and the closed form against quadrature of int k(s) s ds
        s = robot.segments[0]
        e = q[0]
        xs = np.linspace(0, e, 4001)
        Ue = np.trapezoid([s.k_e(x) * x for x in xs], xs)
        beta = abs(q[1]) * s.L0
        bs = np.linspace(0, beta, 4001)
        Ub = np.trapezoid([s.k_b(b) * b for b in bs], bs)
        q1 = q.copy()
        q1[2:] = 0.0  # only segment 1 bent/strained
        assert float(d.Ve(q1, d.p0)) == pytest.approx(Ue + Ub, rel=1e-6)


# ---------------------------------------------------------------------------
# statics
# ---------------------------------------------------------------------------
@pytest.mark.parametrize("n_seg,planar,base", [(1, False, "up"), (2, False, "down"),
                                               (3, True, "down"), (1, True, "up")])
def test_equilibrium_of_holding_pressures(n_seg, planar, base):
    robot = make_robot(n_seg, planar=planar, base=base)
    d = dy.dynamics(robot)
    rng = np.random.default_rng(7)
    for _ in range(4):
        # large multi-segment curls under gravity have several equilibria: stay moderate
        q = rand_q(robot, rng, scale=0.6 if n_seg == 1 else 0.3)
        hp = d.holding_pressures(q)
        assert hp.residual < 1e-12
        H = d.input_matrix()
        assert np.allclose(H @ hp.u, d.gravity(q) + d.stiffness(q), rtol=1e-10, atol=1e-12)
        q_eq = d.equilibrium(hp.u)
        assert np.allclose(q_eq, q, rtol=0, atol=1e-8 * max(1.0, np.abs(q).max()))


def test_calibration_ik_box_held_within_regulator_range():
    """Default single segment, up, with gravity: every corner of the IK box (strain +-10 %,
    theta = 140 deg in 12 directions) is held by pressures inside [p_min, p_max]."""
    robot = make_robot(1)
    d = dy.dynamics(robot)
    s = robot.segments[0]
    for eps in (s.strain_min, s.strain_max):
        for k in range(12):
            phi = k * math.pi / 6
            q = np.array([eps, s.theta_max * math.cos(phi) / s.L0, s.theta_max * math.sin(phi) / s.L0])
            hp = d.holding_pressures(q)
            assert hp.within_range, (eps, math.degrees(phi), hp.u)
            assert np.all(hp.u > robot.p_min) and np.all(hp.u < robot.p_max)
    # and the statics solve recovers one corner from its pressures
    q = np.array([s.strain_max, s.theta_max / s.L0 * math.cos(0.5), s.theta_max / s.L0 * math.sin(0.5)])
    assert np.allclose(d.equilibrium(d.holding_pressures(q).u), q, atol=1e-8)


def test_gravity_sags_upright_robot():
    """One default segment up (statically stable: >= 2 default segments up buckle, see
    test_upright_straight_stability)."""
    robot = make_robot(1)
    d = dy.dynamics(robot)
    p0, pg = with_gravity(robot, 0.0), dy.param_values(robot)
    # bend towards +X with a bellow differential (bellow 1 is on +X: vent it)
    u = np.array([-10e3, 5e3, 5e3])
    q_free = d.equilibrium(u, p0)
    q_grav = d.equilibrium(u, pg)
    tip_free, _, _ = d.tip(q_free, p0)
    tip_grav, _, _ = d.tip(q_grav, pg)
    assert q_free[1] > 0                              # bent towards +X
    assert tip_grav[2] < tip_free[2] - 1e-3           # tip lowers
    assert q_grav[1] > 1.05 * q_free[1]               # bends further over (towards -Z)
    assert tip_grav[0] > tip_free[0]
    assert abs(q_grav[2]) < 1e-9                      # stays in the X-Z plane


def test_upright_straight_stability():
    """Static stiffness d(G+K)/dq at the straight equilibrium: one default segment up is
    stable, hanging robots are stable, and two or more default segments up buckle under
    their own weight (the calibration of robot.py is per segment)."""
    for n_seg, base, stable in ((1, "up", True), (2, "up", False), (4, "up", False),
                                (2, "down", True), (4, "down", True)):
        robot = make_robot(n_seg, base=base)
        d = dy.dynamics(robot)
        u0 = np.zeros(3 * n_seg)
        q = np.zeros(d.n)
        q[::3] = d.equilibrium(u0)[::3]
        dF = np.asarray(d._static(q, u0, d.p0)[1])
        assert np.allclose(dF, dF.T, atol=1e-12 * np.abs(dF).max())
        assert (np.linalg.eigvalsh(dF)[0] > 0) == stable, (n_seg, base)


    # straight: gravity only compresses, k_e(eps) eps = -m g L0/2 (1 segment)
    one = make_robot(1)
    s = one.segments[0]
    q = dy.dynamics(one).equilibrium(np.zeros(3))
    assert np.allclose(q[1:], 0, atol=1e-12) and q[0] < 0
    assert s.k_e(q[0]) * q[0] == pytest.approx(-s.mass * one.gravity * s.L0 / 2, rel=1e-9)


def test_hanging_robot_stays_straight_and_stretches():
    robot = make_robot(2, base="down")
    d = dy.dynamics(robot)
    q = d.equilibrium(np.zeros(6))
    s = robot.segments[0]
    assert np.allclose(q[[1, 2, 4, 5]], 0, atol=1e-12)
    assert q[0] > q[3] > 0
    mgL = s.mass * robot.gravity * s.L0
    # segment 1 carries its own half plus all of segment 2, segment 2 its own half
    assert s.k_e(q[0]) * q[0] == pytest.approx(1.5 * mgL, rel=1e-9)
    assert s.k_e(q[3]) * q[3] == pytest.approx(0.5 * mgL, rel=1e-9)
    tip, R, _ = d.tip(q)
    assert tip[2] == pytest.approx(-s.L0 * (2 + q[0] + q[3]), rel=1e-12)
    assert np.allclose(tip[:2], 0, atol=1e-15)


@pytest.mark.parametrize("planar", [False, True])
def test_linear_beam_limit_pure_moment(planar):
    """g = 0, equal-and-opposite bellow pressures: a pure moment, constant curvature
    kx = tau / (k_b(0) L0^2) in the small-deflection limit, and no strain."""
    robot = make_robot(1, planar=planar)
    d = dy.dynamics(robot)
    p = with_gravity(robot, 0.0)
    s = robot.segments[0]
    H = d.input_matrix(p)
    for dp in (1.0, 10.0):
        u = np.array([2 * dp, -dp, -dp])  # sum zero -> no strain force
        tau = H @ u
        assert abs(tau[0]) < 1e-20 and tau[1] < 0
        q = d.equilibrium(u, p)
        assert abs(q[0]) < 1e-14
        k_lin = tau[1] / (s.k_b(0.0) * s.L0 ** 2)
        assert q[1] == pytest.approx(k_lin, rel=1e-6 * dp)
        if not planar:
            assert abs(q[2]) < 1e-14 * abs(q[1])
            u2 = np.array([0.0, dp, -dp])  # pure ky moment
            q2 = d.equilibrium(u2, p)
            assert q2[2] == pytest.approx((H @ u2)[2] / (s.k_b(0.0) * s.L0 ** 2), rel=1e-6 * dp)
            assert abs(q2[1]) < 1e-12 * abs(q2[2])


@pytest.mark.parametrize("base,sign", [("up", -1.0), ("down", 1.0)])
def test_gravity_loaded_small_deflection_linear_prediction(base, sign):
    """Small moment with gravity: PCC linear prediction
    (k_b(0) L0^2 -+ m g (1 + eps_g) L0^3 / 12) kx = tau, gravity softening (up) or
    stiffening (hanging), eps_g the gravity strain k_e(eps_g) eps_g = -+ m g L0 / 2."""
    robot = make_robot(1, base=base)
    d = dy.dynamics(robot)
    s = robot.segments[0]
    m, g, L0 = s.mass, robot.gravity, s.L0
    eps_g = d.equilibrium(np.zeros(3))[0]
    assert s.k_e(eps_g) * eps_g == pytest.approx(sign * m * g * L0 / 2, rel=1e-9)
    u = np.array([2.0, -1.0, -1.0]) * 5.0
    tau = d.input_matrix() @ u
    q = d.equilibrium(u)
    k_pred = tau[1] / (s.k_b(0.0) * L0 ** 2 + sign * m * g * (1 + eps_g) * L0 ** 3 / 12)
    k_nograv = tau[1] / (s.k_b(0.0) * L0 ** 2)
    assert q[1] == pytest.approx(k_pred, rel=1e-5)
    assert abs(q[1] - k_nograv) > 100 * abs(q[1] - k_pred)  # the gravity term is resolved


# ---------------------------------------------------------------------------
# input map
# ---------------------------------------------------------------------------
def _bellow_length(q, seg, psi, n=4000):
    """Length of the offset curve of a bellow at angle psi, on the kinematic backbone."""
    L, tx, ty = (1 + q[0]) * seg.L0, q[1] * seg.L0, q[2] * seg.L0
    f = ca.SX.sym("f")
    pp, R = kin.segment_point(L, tx, ty, f, None)
    c = pp + R @ ca.DM([seg.bellow_offset * math.cos(psi), seg.bellow_offset * math.sin(psi), 0])
    F = ca.Function("c", [f], [c]).map(n + 1)
    pts = np.asarray(F(np.linspace(0, 1, n + 1)[None, :]))
    return np.linalg.norm(np.diff(pts, axis=1), axis=0).sum()


def test_input_matrix_sign_from_virtual_work():
    """H column j = A dl_j/dq with bellow j at angle -gamma_j, l_j measured on the backbone."""
    robot = make_robot(1)
    d = dy.dynamics(robot)
    s = robot.segments[0]
    H = d.input_matrix()
    q = np.array([0.03, 8.0, -5.0])
    for j in range(3):
        psi = -j * 2 * math.pi / 3
        grad = np.zeros(3)
        for i in range(3):
            dq = np.zeros(3)
            dq[i] = 1e-4 * (1 if i == 0 else 10)
            grad[i] = (_bellow_length(q + dq, s, psi) - _bellow_length(q - dq, s, psi)) / (2 * dq[i])
        assert np.allclose(s.bellow_area * grad, H[:, j], rtol=1e-5, atol=1e-6 * np.abs(H).max())
    # bellow 1 on +X: pressurising it alone bends the (weightless) segment towards -X
    p = with_gravity(robot, 0.0)
    q1 = d.equilibrium(np.array([20e3, 0, 0]), p)
    assert q1[0] > 0 and q1[1] < 0 and abs(q1[2]) < 1e-12
    assert d.tip(q1, p)[0][0] < 0


def test_planar_input_matrix_is_2x3_per_segment():
    robot = make_robot(2, planar=True)
    H = dy.dynamics(robot).input_matrix()
    H3 = dy.dynamics(make_robot(2)).input_matrix()
    assert H.shape == (4, 6)
    assert np.allclose(H, H3[[0, 1, 3, 4]])


# ---------------------------------------------------------------------------
# derivatives and regularity
# ---------------------------------------------------------------------------
def _fd_jac(f, q, h=1e-6):
    cols = []
    for i in range(len(q)):
        dq = np.zeros(len(q))
        dq[i] = h * max(1.0, abs(q[i]))
        cols.append((f(q + dq) - f(q - dq)) / (2 * dq[i]))
    return np.stack(cols, axis=-1)


@pytest.mark.parametrize("n_seg,planar", [(1, False), (2, False), (2, True)])
def test_jacobians_against_finite_differences(n_seg, planar):
    robot = make_robot(n_seg, planar=planar)
    d = dy.dynamics(robot)
    S = d.sym
    rng = np.random.default_rng(8)
    q = rand_q(robot, rng)
    for name, expr, f in (("K", S.K, d.stiffness), ("G", S.G, d.gravity)):
        J = np.asarray(ca.Function("J", [S.q, S.p], [ca.jacobian(expr, S.q)])(q, d.p0))
        Jfd = _fd_jac(f, q)
        assert np.allclose(J, Jfd, rtol=1e-5, atol=1e-6 * np.abs(J).max()), name
    dM = ca.Function("dM", [S.q, S.p], [ca.jacobian(ca.vec(S.M), S.q)])
    J = np.asarray(dM(q, d.p0))
    Jfd = _fd_jac(lambda x: d.mass_matrix(x).ravel(order="F"), q)
    assert np.allclose(J, Jfd, rtol=1e-5, atol=1e-6 * np.abs(J).max())
    # linearisation of the forward dynamics
    qd = rng.normal(size=d.n)
    u = rng.uniform(-20e3, 20e3, size=3 * n_seg)
    A, B = d.linearise(q, qd, u)
    x0 = np.concatenate([q, qd])
    fx = lambda x: np.asarray(d.ode(x, u, d.p0)).ravel()
    Afd = _fd_jac(fx, x0, 1e-7)
    assert np.allclose(A, Afd, rtol=1e-4, atol=1e-5 * np.abs(A).max())
    Bfd = _fd_jac(lambda uu: np.asarray(d.ode(x0, uu, d.p0)).ravel(), u, 1e-4)
    assert np.allclose(B, Bfd, rtol=1e-6, atol=1e-9 * np.abs(B).max())


@pytest.mark.parametrize("planar", [False, True])
def test_regular_at_straight(planar):
    robot = make_robot(2, planar=planar)
    d = dy.dynamics(robot)
    S = d.sym
    x = ca.vertcat(S.q, S.qd)
    rhs = ca.vertcat(S.M[:], S.Cqd, S.G, S.K, d.qdd(S.q, S.qd, S.u, S.p))
    F = ca.Function("F", [S.q, S.qd, S.u, S.p], [rhs, ca.jacobian(rhs, x), ca.jacobian(S.K, S.q)])
    u = np.full(6, 1e3)
    vals0 = [np.asarray(v) for v in F(np.zeros(d.n), np.zeros(d.n), u, d.p0)]
    tiny = np.full(d.n, 1e-9)
    vals1 = [np.asarray(v) for v in F(tiny, tiny, u, d.p0)]
    for a, b in zip(vals0, vals1):
        assert np.all(np.isfinite(a))
        assert np.allclose(a, b, rtol=1e-6, atol=1e-6 * max(np.abs(a).max(), 1e-300))
    # K at 0 is the linear stiffness: dK/dkx = k_b(0) L0^2
    s = robot.segments[0]
    assert vals0[2][1, 1] == pytest.approx(s.k_b(0.0) * s.L0 ** 2, rel=1e-12)
    assert vals0[2][0, 0] == pytest.approx(s.k_e(0.0), rel=1e-12)
    assert math.isfinite(d.total_energy(np.zeros(d.n), np.zeros(d.n)))


# ---------------------------------------------------------------------------
# the plant model and its integrator (without the disturbance parameters: with them at
# their defaults the step is the same bit for bit, tests/test_disturbance.py)
# ---------------------------------------------------------------------------
def test_plant_model_contract_and_outputs():
    robot = make_robot(2)
    pm = plant_mod.plant_model(robot, disturbance=False)
    assert isinstance(pm, SymbolicModel)
    names = [v.name for v in pm.states]
    assert names[:3] == ["seg1.eps", "seg1.kx", "seg1.ky"] and names[6] == "seg1.eps_dot"
    assert [v.name for v in pm.inputs] == [f"seg{i}.p{j}" for i in (1, 2) for j in (1, 2, 3)]
    assert len({v.name for v in pm.outputs} | set(names)) == len(pm.outputs) + len(names)
    d = dy.dynamics(robot)
    rng = np.random.default_rng(9)
    q, qd = rand_q(robot, rng), rng.normal(size=6)
    y = np.asarray(pm.output(np.concatenate([q, qd]), np.zeros(6), d.p0)).ravel()
    on = {v.name: k for k, v in enumerate(pm.outputs)}
    tip, R, ends = d.tip(q)
    assert np.allclose(y[[on["tip.x"], on["tip.y"], on["tip.z"]]], tip)
    Rrow = y[on["tip.R11"]:on["tip.R33"] + 1].reshape(3, 3)
    assert np.allclose(Rrow, R)
    # agrees with kinematics.chain on the exact arc
    x_ik = np.concatenate([kin.q_to_config(*q[3 * i:3 * i + 3], robot.segments[i].L0) for i in range(2)])
    p_k, R_k, E_k = kin.kinematics(robot, "arc").pose(x_ik)
    assert np.allclose(p_k, tip, atol=1e-15) and np.allclose(R_k, R, atol=1e-14)
    assert np.allclose(E_k, ends, atol=1e-15)
    assert np.allclose(y[on["seg1.end.x"]:on["seg1.end.z"] + 1], ends[0])
    # quaternion and rpy reproduce R
    w, x, yy, z = y[on["tip.qw"]:on["tip.qz"] + 1]
    Rq = np.array([[1 - 2 * (yy * yy + z * z), 2 * (x * yy - z * w), 2 * (x * z + yy * w)],
                   [2 * (x * yy + z * w), 1 - 2 * (x * x + z * z), 2 * (yy * z - x * w)],
                   [2 * (x * z - yy * w), 2 * (yy * z + x * w), 1 - 2 * (x * x + yy * yy)]])
    assert np.allclose(Rq, R, atol=1e-12)
    r_, p_, y_ = y[on["tip.roll"]], y[on["tip.pitch"]], y[on["tip.yaw"]]
    Rz = np.array([[math.cos(y_), -math.sin(y_), 0], [math.sin(y_), math.cos(y_), 0], [0, 0, 1]])
    Ry = np.array([[math.cos(p_), 0, math.sin(p_)], [0, 1, 0], [-math.sin(p_), 0, math.cos(p_)]])
    Rx = np.array([[1, 0, 0], [0, math.cos(r_), -math.sin(r_)], [0, math.sin(r_), math.cos(r_)]])
    assert np.allclose(Rz @ Ry @ Rx, R, atol=1e-12)
    # angular velocity: R' R^T by finite differences along qd
    dl = 1e-7
    Rd = (d.tip(q + dl * qd)[1] - d.tip(q - dl * qd)[1]) / (2 * dl)
    Wm = Rd @ R.T
    assert np.allclose(y[on["tip.wx"]:on["tip.wz"] + 1], [Wm[2, 1], Wm[0, 2], Wm[1, 0]], rtol=1e-5, atol=1e-8)
    # hanging, straight: quaternion of Rx(pi)
    ph = plant_mod.plant_model(make_robot(1, base="down"), disturbance=False)
    yh = np.asarray(ph.output(np.zeros(6), np.zeros(3), dy.param_values(make_robot(1, base="down")))).ravel()
    onh = {v.name: k for k, v in enumerate(ph.outputs)}
    assert np.allclose(yh[onh["tip.qw"]:onh["tip.qz"] + 1], [0, 1, 0, 0], atol=1e-15)


def test_step_matches_rk45_reference():
    """The CS step at its default step (4 ms) vs RK45 (rtol 1e-10): pressures rising with the
    regulator's lag (first order, 50 ms) from rest, input sampled at the step midpoints.
    Error per coordinate < 5e-3 of its peak value (strain, first steps), < 1e-4 after 0.5 s."""
    robot = make_robot(1)
    pm = plant_mod.plant_model(robot, disturbance=False)
    d = dy.dynamics(robot)
    u_end = np.array([30e3, -10e3, 5e3])
    u_of = lambda t: u_end * (1 - math.exp(-t / 0.05))
    f = lambda t, x: np.asarray(d.ode(x, u_of(t), d.p0)).ravel()
    T = 0.5
    ref = solve_ivp(f, (0, T), np.zeros(6), method="RK45", rtol=1e-10, atol=1e-12, dense_output=True)
    h = pm.default_step
    x = np.zeros(6)
    err = []
    for k in range(1, int(round(T / h)) + 1):
        x, res = pm.step(x, u_of((k - 0.5) * h), d.p0, h)
        x = np.asarray(x).ravel()
        assert float(res) < pm.meta["residual_tol"]
        err.append(np.abs(x[:3] - ref.sol(k * h)[:3]))
    qmax = np.abs(ref.sol(np.linspace(0, T, 400))[:3]).max(axis=1)
    err = np.array(err)
    assert np.all(err.max(axis=0) < 5e-3 * qmax)
    assert np.all(err[-1] < 1e-4 * qmax)


def test_step_converges_to_static_equilibrium():
    """Stepping the CS integrator (with damping) settles at equilibrium(u)."""
    robot = make_robot(1)
    pm = plant_mod.plant_model(robot, disturbance=False)
    d = dy.dynamics(robot)
    u = np.array([25e3, -15e3, 10e3])
    q_eq = d.equilibrium(u)
    x = np.zeros(6)
    for _ in range(3000):  # 12 s, the slow bending mode has tau ~ R/K ~ 0.7 s
        x, _res = pm.step(x, u, d.p0, pm.default_step)
    x = np.asarray(x).ravel()
    assert np.allclose(x[:3], q_eq, rtol=1e-6, atol=1e-9 * np.abs(q_eq).max())
    assert np.abs(x[3:]).max() < 1e-5


def test_param_vars_layout():
    robot = make_robot(2, planar=True)
    pv = dy.param_vars(robot)
    assert len(pv) == 2 * dy.N_SEG_PARAMS + 1 and pv[-1].name == "gravity"
    assert pv[0].name == "seg1.L0" and pv[0].start == robot.segments[0].L0 and pv[0].unit == "m"
    names = [v.name for v in pv]
    for i in (1, 2):
        for k in ("mass", "radius", "bellow_area", "bellow_offset", "a1", "a2", "a3", "a4", "a5",
                  "a6", "damping_strain", "damping_curvature"):
            assert f"seg{i}.{k}" in names
    for v in pv:
        assert v.min is None or v.min <= v.start
        assert v.max is None or v.start <= v.max
    assert np.allclose(dy.param_values(robot), [v.start for v in pv])


@pytest.mark.parametrize("n_seg", [1, 4])
def test_parameters_are_live_in_generated_functions(n_seg):
    """Changing p (not the robot) changes the model: the FMU's parameters are tunable."""
    robot = make_robot(n_seg)
    d = dy.dynamics(robot)
    q = rand_q(robot, np.random.default_rng(10))
    p = dy.param_values(robot)
    p2 = p.copy()
    p2[dy.param_index(robot, "seg1.mass")] *= 2
    p2[dy.param_index(robot, "seg1.a4")] *= 3
    heavier = make_robot(n_seg, segment=[robot.segments[0].__class__(**{
        **{f: getattr(robot.segments[0], f) for f in robot.segments[0].__dataclass_fields__},
        "mass": robot.segments[0].mass * 2, "a4": robot.segments[0].a4 * 3})] + list(robot.segments[1:]))
    d2 = dy.dynamics(heavier)
    assert np.allclose(d.mass_matrix(q, p2), d2.mass_matrix(q), rtol=1e-12)
    assert np.allclose(d.stiffness(q, p2), d2.stiffness(q), rtol=1e-12)
    assert np.allclose(d.gravity(q, p2), d2.gravity(q), rtol=1e-12)
