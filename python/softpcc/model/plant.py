"""The PCC plant as a symbolic model for the FMU builder, and its integrator.

:func:`plant_model` assembles, from the equations of
:mod:`softpcc.model.dynamics`, the :class:`~softpcc.model.symbolic.SymbolicModel`
that ``softpcc.fmi.build`` exports: the ODE, the outputs (tip pose, segment
ends) and the step.

Integrator
----------
:func:`plant_model` provides ``step(x, u, p, h)``: one implicit-midpoint step
(symplectic, A-stable) of ``x = (q, v)``::

    q1 - q0 - h v_m = 0
    M(q_m)(v1 - v0) - h (H u - C(q_m, v_m) v_m - G(q_m) - K(q_m) - R v_m) = 0

with ``q_m = (q0+q1)/2``, ``v_m = (v0+v1)/2``.  The first equation is
eliminated exactly (``q_m = q0 + h/4 (v0 + v1)``), the second is solved for
``v1`` by a fixed number of Newton iterations (an MX graph calling the SX
functions of :func:`plant_parts`: inverse dynamics, mass matrix, a generic
QR factorisation and solve of :func:`dense_solvers`: plain arithmetic, so it
code-generates, each function once).  No ``M^-1`` is formed.
"""

from __future__ import annotations

from typing import NamedTuple

import casadi as ca
import numpy as np

from softpcc.errors import SoftPCCError
from softpcc.model.dynamics import (Dynamics, Symbols, build_symbols, dynamics, inverse_dynamics,
                                    n_dof, param_vars, section_map)
from softpcc.model.names import (_COMP, _COMP_DESC, _COMP_UNIT, DISTURBANCE_PARAMETERS,
                                 disturbance_names, input_names, segment_end_names,
                                 state_names, tip_angular_velocity_names, tip_rotation_names)
from softpcc.model.robot import Robot
from softpcc.model.symbolic import SymbolicModel, Var


# ---------------------------------------------------------------------------
# the tip's orientation as outputs
# ---------------------------------------------------------------------------
def _vee(S):
    return ca.vertcat(S[2, 1], S[0, 2], S[1, 0])


def _quat_from_R(R):
    """Unit quaternion (w, x, y, z) of a rotation matrix, Shepperd's method, w >= 0."""
    r00, r11, r22 = R[0, 0], R[1, 1], R[2, 2]
    tr = r00 + r11 + r22
    tiny = 1e-300

    def s_of(a):
        return 2 * ca.sqrt(ca.fmax(a, tiny))

    s0 = s_of(1 + tr)
    q0 = ca.vertcat(s0 / 4, (R[2, 1] - R[1, 2]) / s0, (R[0, 2] - R[2, 0]) / s0, (R[1, 0] - R[0, 1]) / s0)
    s1 = s_of(1 + r00 - r11 - r22)
    q1 = ca.vertcat((R[2, 1] - R[1, 2]) / s1, s1 / 4, (R[0, 1] + R[1, 0]) / s1, (R[0, 2] + R[2, 0]) / s1)
    s2 = s_of(1 + r11 - r00 - r22)
    q2 = ca.vertcat((R[0, 2] - R[2, 0]) / s2, (R[0, 1] + R[1, 0]) / s2, s2 / 4, (R[1, 2] + R[2, 1]) / s2)
    s3 = s_of(1 + r22 - r00 - r11)
    q3 = ca.vertcat((R[1, 0] - R[0, 1]) / s3, (R[0, 2] + R[2, 0]) / s3, (R[1, 2] + R[2, 1]) / s3, s3 / 4)
    big = ca.fmax(ca.fmax(r00, r11), r22)
    q = ca.if_else(tr >= big, q0,
                   ca.if_else(r00 >= ca.fmax(r11, r22), q1,
                              ca.if_else(r11 >= r22, q2, q3)))
    return ca.if_else(q[0] < 0, -q, q)


def _rpy_from_R(R):
    """Roll-pitch-yaw, ZYX convention (R = Rz(yaw) Ry(pitch) Rx(roll))."""
    roll = ca.atan2(R[2, 1], R[2, 2])
    pitch = ca.atan2(-R[2, 0], ca.sqrt(R[0, 0] ** 2 + R[1, 0] ** 2))
    yaw = ca.atan2(R[1, 0], R[0, 0])
    return ca.vertcat(roll, pitch, yaw)


# ---------------------------------------------------------------------------
# the integrator's parts, the ODE and the step
# ---------------------------------------------------------------------------
def dense_solvers(n: int) -> tuple[ca.Function, ca.Function, ca.Function]:
    """Generic ``n x n`` linear algebra as SX functions: ``(qr_factor, qr_solve, lin_solve)``.

    ``qr_factor(A) -> (Q, R)`` (CasADi's symbolic QR, ``R`` upper triangular),
    ``qr_solve(Q, R, b) -> A^-1 b`` (``Q^T b``, then back substitution) and
    ``lin_solve(A, b) -> A^-1 b`` (``casadi.solve`` on SX: QR, then back
    substitution).  Their entries are plain symbols, so the code is O(n^3)
    operations whatever the model; a model calls them on its own matrices
    from an MX graph instead of solving its (long) SX expressions
    symbolically, which would copy the model's expressions through the
    whole factorisation.
    """
    A = ca.SX.sym("A", n, n)
    Q, R = ca.qr(A)
    qr_factor = ca.Function("qr_factor", [A], [Q, R], ["A"], ["Q", "R"])
    Qs, Rs, b = ca.SX.sym("Q", n, n), ca.SX.sym("R", ca.Sparsity.upper(n)), ca.SX.sym("b", n)
    qr_solve = ca.Function("qr_solve", [Qs, Rs, b], [ca.solve(Rs, Qs.T @ b)],
                           ["Q", "R", "b"], ["x"])
    lin_solve = ca.Function("lin_solve", [A, b], [ca.solve(A, b)], ["A", "b"], ["x"])
    return qr_factor, qr_solve, lin_solve


class PlantParts(NamedTuple):
    """The SX functions the plant's step and ODE call (each generated once in C).

    ``ID(q, v, a, p)``: :func:`inverse_dynamics`; ``KD(q, v, u, p) = K + D - H u``;
    ``Mf(q, p) -> (M, dK/dq, dD/dq')``; the solvers of :func:`dense_solvers`.
    """

    S: Symbols
    ID: ca.Function
    KD: ca.Function
    Mf: ca.Function
    qr_factor: ca.Function
    qr_solve: ca.Function
    lin_solve: ca.Function


def plant_parts(robot: Robot, quadrature: int = 5, sections: int = 1,
                cse: bool = True, dyn: "Dynamics | None" = None) -> PlantParts:
    """Build the :class:`PlantParts` of a robot (``cse``: CasADi's common-subexpression elimination).

    ``dyn``: the robot's :class:`Dynamics` (same quadrature and sections), whose
    symbols and inverse dynamics are then reused instead of built again.
    """
    S = dyn.sym if dyn is not None else build_symbols(robot, quadrature, sections)
    tidy = ca.cse if cse else (lambda e: e)
    ID = dyn.ID if dyn is not None else inverse_dynamics(robot, quadrature, S)
    ins = [ID.sx_in(i) for i in range(ID.n_in())]
    ID = ca.Function("ID", ins, [tidy(ID(*ins))], ID.name_in(), ID.name_out())
    q, v, u, p = S.q, S.qd, S.u, S.p
    KD = ca.Function("KD", [q, v, u, p], [tidy(S.K + S.D - S.H @ u)], ["q", "v", "u", "p"], ["KD"])
    Mf = ca.Function("Mf", [q, p], [tidy(S.M), tidy(ca.jacobian(S.K, q)),
                                    ca.densify(ca.jacobian(S.D, v))],
                     ["q", "p"], ["M", "dK_dq", "dD_dv"])
    return PlantParts(S, ID, KD, Mf, *dense_solvers(n_dof(robot, sections)))


def plant_ode(robot: Robot, parts: PlantParts, dist: "DisturbanceParts | None" = None
              ) -> ca.Function:
    """``ode(x, u, p) -> xdot``: ``q'' = M^-1 (H u - K - D - (C q' + G))`` as an MX graph.

    ``C q' + G`` is :func:`inverse_dynamics` at zero acceleration and ``M`` the
    mass matrix of ``Mf``; the solve is the generic :func:`dense_solvers` one,
    so generated code shares ``ID``, ``KD`` and ``Mf`` with the step.

    With ``dist`` (:func:`disturbance_parts`) the ODE is ``ode(x, u, p, t)``,
    ``p`` followed by the disturbance parameters, and adds the payload's
    inertia and weight, the push and the leak at time ``t``.
    """
    n = parts.S.q.numel()
    x = ca.MX.sym("x", 2 * n)
    nd = 0 if dist is None else len(DISTURBANCE_PARAMETERS)
    u, pf = ca.MX.sym("u", parts.S.u.numel()), ca.MX.sym("p", parts.S.p.numel() + nd)
    p, d, t = pf[:parts.S.p.numel()], pf[parts.S.p.numel():], ca.MX.sym("t")
    q, v = x[:n], x[n:]
    M = parts.Mf(q, p)[0]
    if dist is None:
        rhs = -(parts.ID(q, v, ca.MX.zeros(n), p) + parts.KD(q, v, u, p))
        return ca.Function("ode", [x, u, pf], [ca.vertcat(v, parts.lin_solve(M, rhs))],
                           ["x", "u", "p"], ["xdot"])
    M = M + dist.mass(q, p, d, t)
    rhs = -(parts.ID(q, v, ca.MX.zeros(n), p) + parts.KD(q, v, dist.leak(u, d, t), p)
            + dist.tip(q, v, ca.MX.zeros(n), p, d, t))
    return ca.Function("ode", [x, u, pf, t], [ca.vertcat(v, parts.lin_solve(M, rhs))],
                       ["x", "u", "p", "t"], ["xdot"])


# ---------------------------------------------------------------------------
# disturbances: a payload, a push, a leak (the parameters dist.* of names.py)
# ---------------------------------------------------------------------------
class DisturbanceParts(NamedTuple):
    """The SX functions of the disturbances (parameters ``d``, time ``t``).

    ``tip(q, v, a, p, d, t) = J^T (m (J a + J' v + g e_z) - f)``: the payload
    ``m`` at the tip (its inertia and weight) and the push ``f``, with ``J``
    the tip position's Jacobian (generalised forces by virtual work);
    ``mass(q, p, d, t) = m J^T J`` (the payload's share of the mass matrix);
    ``leak(u, d, t)``: the pressures the bellows deliver, the leaking one
    scaled by ``dist.leak_gain``.
    """

    tip: ca.Function
    mass: ca.Function
    leak: ca.Function


def disturbance_parts(robot: Robot, S: Symbols) -> DisturbanceParts:
    """Build the :class:`DisturbanceParts` on the symbols of a robot's dynamics.

    The payload is picked up at once at ``dist.payload_t`` (it then moves with
    the tip: the kinetic energy the tip's velocity gives it, ``m |v|^2 / 2``,
    is a few uJ on the paper's paths); the push is constant on
    ``[dist.push_t, dist.push_t + dist.push_duration)``.
    """
    q, v, p = S.q, S.qd, S.p
    n = q.numel()
    a, t = ca.SX.sym("a", n), ca.SX.sym("t")
    d = ca.SX.sym("d", len(DISTURBANCE_PARAMETERS))
    k = {name: d[i] for i, name in enumerate(disturbance_names())}
    J = ca.jacobian(S.ends[-1][0], q)
    m = k["dist.payload_mass"] * (t >= k["dist.payload_t"])
    push_on = (t >= k["dist.push_t"]) * (t < k["dist.push_t"] + k["dist.push_duration"])
    f = ca.vertcat(k["dist.push_force_x"], k["dist.push_force_y"], k["dist.push_force_z"]) * push_on
    g = p[p.numel() - 1]  # gravity is the last parameter (param_vars)
    acc = J @ a + ca.jtimes(J @ v, q, v) + ca.vertcat(0, 0, g)
    tip = ca.Function("dist_tip", [q, v, a, p, d, t], [ca.cse(J.T @ (m * acc - f))],
                      ["q", "v", "a", "p", "d", "t"], ["tau"])
    mass = ca.Function("dist_mass", [q, p, d, t], [ca.cse(m * (J.T @ J))], ["q", "p", "d", "t"],
                       ["M"])
    u = S.u
    leaking = t >= k["dist.leak_t"]
    w = ca.vertcat(*[1 - (1 - k["dist.leak_gain"]) * leaking
                     * (ca.fabs(k["dist.leak_channel"] - (j + 1)) < 0.5) for j in range(u.numel())])
    leak = ca.Function("dist_leak", [u, d, t], [w * u], ["u", "d", "t"], ["u_delivered"])
    return DisturbanceParts(tip, mass, leak)


def disturbance_vars() -> tuple[Var, ...]:
    """The disturbance parameters as :class:`Var` (:data:`~softpcc.model.names.DISTURBANCE_PARAMETERS`)."""
    return tuple(Var(nm, unit, desc, start, lo, hi)
                 for nm, unit, desc, start, lo, hi in DISTURBANCE_PARAMETERS)


def implicit_midpoint(robot: Robot, n_newton: int = 3, quadrature: int = 5,
                      jacobian: str = "modified", cse: bool = True,
                      sections: int = 1, parts: PlantParts | None = None,
                      dist: DisturbanceParts | None = None) -> ca.Function:
    """``step(x, u, p, h) -> (x_next, residual)``: one implicit-midpoint step (the module docstring).

    The momentum residual ``r(v1) = h (ID(q_m, v_m, (v1 - v0)/h) + K(q_m) +
    R v_m - H u)`` (``= M(q_m)(v1 - v0) - h (H u - C v_m - G - K - R v_m)``)
    is evaluated by :func:`inverse_dynamics`, never forming ``M^-1``.

    The step is an MX graph over the SX functions of :class:`PlantParts` --
    the inverse dynamics, ``K + D - H u``, the mass matrix and the generic
    QR factorisation and solve -- so generated code holds one copy of each,
    called once per iteration, instead of ``n_newton + 1`` inlined copies of
    the residual and a QR factorisation written out over the mass matrix's
    expressions (BENCHMARKS.md, "Smaller generated code").

    Parameters
    ----------
    n_newton : int
        Newton iterations (fixed, unrolled); start from ``v1 = v0``.
    jacobian : {"modified", "once", "each"}
        Newton matrix.  "modified" (default): ``M(q_m) + h/2 R +
        h^2/4 dK/dq`` at the first iterate, i.e. the exact Jacobian without
        the (small, O(h |v| |dM/dq| / |M|) and O(h^2 g |d2z/dq2| / |M|))
        Coriolis and gravity-stiffness terms; factorised once (QR) and reused.
        "once": the exact CasADi Jacobian of ``r`` at the first iterate, reused.
        "each": the exact Jacobian at every iterate (full Newton).
    cse : bool
        Apply CasADi common-subexpression elimination to the SX functions.
    sections : int
        Sections per segment (:func:`build_symbols`).
    parts : PlantParts, optional
        The functions to call (:func:`plant_parts`; built here if not given).
    dist : DisturbanceParts, optional
        With it the step is ``step(x, u, p, h, t)`` from time ``t``, ``p``
        followed by the disturbance parameters (:func:`disturbance_parts`,
        evaluated at the midpoint time ``t + h/2``; the payload's ``m J^T J``
        is part of the Newton matrix).

    The ``residual`` output is ``max(|q1 - q0 - h v_m|_inf, h |r_i / M_ii|_inf)``
    at the result (``M`` at the first iterate): both in units of q; the second
    is the position error the remaining momentum residual would cause.
    """
    if n_newton < 1:
        raise SoftPCCError(f"n_newton must be >= 1, got {n_newton!r}")
    if jacobian not in ("modified", "once", "each"):
        raise SoftPCCError(f"jacobian must be 'modified', 'once' or 'each', got {jacobian!r}")
    P = parts or plant_parts(robot, quadrature, sections, cse)
    n = n_dof(robot, sections)
    x_ = ca.MX.sym("x", 2 * n)
    npar, nd = P.S.p.numel(), 0 if dist is None else len(DISTURBANCE_PARAMETERS)
    u_, pf_, h_ = ca.MX.sym("u", P.S.u.numel()), ca.MX.sym("p", npar + nd), ca.MX.sym("h")
    p_, d_, t_ = pf_[:npar], pf_[npar:], ca.MX.sym("t")
    tm_ = t_ + h_ / 2
    ud_ = u_ if dist is None else dist.leak(u_, d_, tm_)
    q0_, v0_ = x_[:n], x_[n:]

    def resid(v1):
        qm, vm, a = q0_ + h_ / 4 * (v0_ + v1), (v0_ + v1) / 2, (v1 - v0_) / h_
        r = P.ID(qm, vm, a, p_) + P.KD(qm, vm, ud_, p_)
        return h_ * (r if dist is None else r + dist.tip(qm, vm, a, p_, d_, tm_))

    M0_, Kq0_, Dv_ = P.Mf(q0_ + h_ / 2 * v0_, p_)
    if dist is not None:
        M0_ = M0_ + dist.mass(q0_ + h_ / 2 * v0_, p_, d_, tm_)
    if dist is not None and jacobian != "modified":
        raise SoftPCCError("a plant with disturbances steps with jacobian='modified' only")
    newton_matrix = _exact_newton_matrix(P, n) if jacobian != "modified" else None
    vk = v0_
    for it in range(n_newton):
        if it == 0 or jacobian == "each":
            Jk = (M0_ + h_ / 2 * Dv_ + h_ * h_ / 4 * Kq0_ if newton_matrix is None
                  else newton_matrix(vk, q0_, v0_, u_, p_, h_))
            Q_, R_ = P.qr_factor(Jk)
        vk = vk - P.qr_solve(Q_, R_, resid(vk))
    q_1 = q0_ + h_ / 2 * (v0_ + vk)
    r_q = q_1 - q0_ - h_ * (v0_ + vk) / 2
    M0_diag = ca.diag(M0_)
    resid_norm = ca.fmax(ca.mmax(ca.fabs(r_q)), ca.mmax(ca.fabs(h_ * resid(vk) / M0_diag)))
    ins, names = ([x_, u_, pf_, h_], ["x", "u", "p", "h"]) if dist is None else \
        ([x_, u_, pf_, h_, t_], ["x", "u", "p", "h", "t"])
    return ca.Function("step", ins, [ca.vertcat(q_1, vk), resid_norm], names,
                       ["x_next", "residual"])


def _exact_newton_matrix(P: PlantParts, n: int) -> ca.Function:
    """``J(v1, q0, v0, u, p, h) = dr/dv1``, the exact Jacobian of the momentum residual (SX)."""
    q0, v0, u, p = P.S.q, P.S.qd, P.S.u, P.S.p
    h, v1 = ca.SX.sym("h"), ca.SX.sym("v1", n)
    qm, vm = q0 + h / 4 * (v0 + v1), (v0 + v1) / 2
    r = h * (P.ID(qm, vm, (v1 - v0) / h, p) + P.KD(qm, vm, u, p))
    return ca.Function("newton_matrix", [v1, q0, v0, u, p, h], [ca.jacobian(r, v1)])


def _state_vars(robot: Robot, sections: int) -> list[Var]:
    """The states' :class:`Var` in the order of :func:`state_names`."""
    out = []
    for name in state_names(robot, sections):
        dot = name.endswith("_dot")
        parts = name.removesuffix("_dot").split(".")
        seg, comp = parts[0][3:], parts[-1].removesuffix("_dev")
        desc = _COMP_DESC[comp]
        if len(parts) == 3:
            desc = f"deviation of section {parts[1][3:]}'s {desc} from the segment mean"
        elif sections > 1:
            desc = f"mean over the sections of the {desc}"
        out.append(Var(name, _COMP_UNIT[comp][int(dot)],
                       ("rate of " if dot else "") + desc + f" of segment {seg}", 0.0,
                       nominal=_state_nominal(robot, int(seg), comp, dot)))
    return out


def _state_nominal(robot: Robot, seg: int, comp: str, dot: bool) -> float:
    """Typical magnitude of a state: a strain of 1 %, a bend of 1 rad over the segment's
    rest length, and their rates over 0.1 s (the plant's settling time scale)."""
    x = 0.01 if comp == "eps" else 1.0 / robot.segments[seg - 1].L0
    return x / 0.1 if dot else x


def _section_outputs(robot: Robot, S: Symbols) -> tuple[list[Var], list]:
    """Extra outputs of a sectioned plant: every section's strain, curvatures and end point."""
    n = S.sections
    if n == 1:
        return [], []
    comps = _COMP[:2] if robot.planar else _COMP
    qs = ca.mtimes(ca.DM(section_map(robot, n)), S.q)
    names, exprs = [], [qs]
    for i in range(1, robot.n_segments + 1):
        for j in range(1, n + 1):
            names += [Var(f"seg{i}.sec{j}.{c}", _COMP_UNIT[c][0],
                          f"{_COMP_DESC[c][0].upper()}{_COMP_DESC[c][1:]} of section {j} of "
                          f"segment {i} [{_COMP_UNIT[c][0]}]", 0.0) for c in comps]
    for i in range(1, robot.n_segments + 1):
        for j in range(1, n + 1):
            names += [Var(f"seg{i}.sec{j}.end.{c}", "m",
                          f"End of section {j} of segment {i}, world {c} [m]", 0.0) for c in "xyz"]
    exprs += [e[0] for e in S.section_ends]
    return names, exprs


def _output_vars(robot: Robot, snames: list, states: list, sec_vars: list) -> list[Var]:
    """The plant's outputs as :class:`Var` (start values 0), in :func:`plant_model`'s order."""
    outs = [Var("q." + s, st.unit, f"{st.description[0].upper()}{st.description[1:]} "
                f"[{st.unit}] (the state {s})", 0.0) for s, st in zip(snames, states)]
    outs += [Var(f"tip.{c}", "m", f"Tip position, world {c} [m] (exact arc)", 0.0) for c in "xyz"]
    outs += [Var(nm, "1", f"Tip rotation matrix (world from tip), entry ({nm[-2]},{nm[-1]}) [1]", 0.0)
             for nm in tip_rotation_names()]
    outs += [Var(f"tip.q{c}", "1", f"Tip orientation quaternion, {c} [1] (w >= 0)", 0.0)
             for c in "wxyz"]
    outs += [Var(f"tip.{c}", "rad", f"Tip {c} [rad] (ZYX: R = Rz(yaw) Ry(pitch) Rx(roll))", 0.0)
             for c in ("roll", "pitch", "yaw")]
    outs += [Var(nm, "rad/s", f"Tip angular velocity, world {nm[-1]} [rad/s]", 0.0)
             for nm in tip_angular_velocity_names()]
    outs += [Var(nm, "m", f"End of segment {nm[3:nm.index('.')]}, world {nm[-1]} [m] (camera "
                 "marker)", 0.0) for nm in segment_end_names(robot.n_segments)]
    outs += sec_vars
    return outs


def plant_model(robot: Robot, n_newton: int = 3, quadrature: int = 5,
                default_step: float = 4e-3, jacobian: str = "modified",
                sections: int = 1, disturbance: bool = True) -> SymbolicModel:
    """The PCC plant as a :class:`~softpcc.model.symbolic.SymbolicModel` (FMU builder contract).

    States ``x = (q, q')`` named by :func:`state_names`; inputs the bellow
    pressures (:func:`input_names`, Pa, 3 per segment also planar); parameters
    :func:`param_vars`.  Outputs, in order:

    * ``q.<state>`` for every state, positions and rates (copies of the states,
      e.g. ``q.seg1.eps``, ``q.seg1.eps_dot``),
    * ``tip.x, tip.y, tip.z`` [m] (exact arc),
    * ``tip.R11 .. tip.R33`` rotation matrix row-major,
    * ``tip.qw, tip.qx, tip.qy, tip.qz`` unit quaternion (w >= 0),
    * ``tip.roll, tip.pitch, tip.yaw`` ZYX Euler angles [rad],
    * ``tip.wx, tip.wy, tip.wz`` angular velocity in the world frame [rad/s],
    * ``seg<i>.end.x/y/z`` every segment end (camera markers) [m].

    ``sections > 1`` gives the higher-fidelity plant of
    :func:`softpcc.model.sections.sections_plant_model` (``quadrature`` nodes
    per section), whose ``seg<i>.eps, seg<i>.kx ..`` states are the segment
    means (so a master sets and reads them as for the PCC plant) and which
    also outputs ``seg<i>.sec<j>.eps/kx/ky`` and ``seg<i>.sec<j>.end.x/y/z``.

    ``disturbance`` (default): the parameters end with the disturbances
    ``dist.*`` (:func:`disturbance_vars`: a tip payload, a push, a leaking
    bellow, each from a time on, all off by default) and the functions take
    the time as their last input (``SymbolicModel.time_input``), so the FMU
    applies the schedule itself.
    """
    dyn = dynamics(robot, quadrature, sections)
    S = dyn.sym
    n = dyn.n
    q, qd, u, p = S.q, S.qd, S.u, S.p
    x = ca.vertcat(q, qd)
    snames = state_names(robot, sections)
    states = _state_vars(robot, sections)
    inputs = tuple(Var(nm, "Pa", f"Gauge pressure of bellow {nm[-1]} of segment "
                       f"{nm[3:nm.index('.')]} [Pa] (from the regulator)",
                       0.0, robot.p_min, robot.p_max) for nm in input_names(robot))
    params = param_vars(robot) + (disturbance_vars() if disturbance else ())
    p_tip, R_tip = S.ends[-1]
    Rdot = ca.reshape(ca.jtimes(ca.vec(R_tip), q, qd), 3, 3)
    w_world = _vee(Rdot @ R_tip.T)
    ends = ca.vertcat(*[e[0] for e in S.ends])
    sec_vars, sec_exprs = _section_outputs(robot, S)
    y = ca.vertcat(q, qd, p_tip, ca.vec(R_tip.T), _quat_from_R(R_tip), _rpy_from_R(R_tip),
                   w_world, ends, *sec_exprs)
    outs = _output_vars(robot, snames, states, sec_vars)
    # start values of outputs at the straight rest pose
    y0 = np.asarray(ca.Function("y0", [x, u, p], [y])(np.zeros(2 * n), np.zeros(3 * robot.n_segments),
                                                        dyn.p0)).ravel()
    nd = len(DISTURBANCE_PARAMETERS) if disturbance else 0
    pf, t = ca.vertcat(p, ca.SX.sym("d", nd)), ca.SX.sym("t")  # outputs do not depend on them
    outs = [Var(o.name, o.unit, o.description, float(v)) for o, v in zip(outs, y0)]
    outs[:2 * n] = [Var(o.name, o.unit, o.description, 0.0) for o in outs[:2 * n]]
    # the ODE and the step call the same functions (generated once in C)
    parts = plant_parts(robot, quadrature, sections, dyn=dyn)
    dist = disturbance_parts(robot, S) if disturbance else None
    ode = plant_ode(robot, parts, dist)
    output = (ca.Function("output", [x, u, pf, t], [y], ["x", "u", "p", "t"], ["y"]) if disturbance
              else ca.Function("output", [x, u, p], [y], ["x", "u", "p"], ["y"]))
    step = implicit_midpoint(robot, n_newton=n_newton, quadrature=quadrature, jacobian=jacobian,
                             sections=sections, parts=parts, dist=dist)
    kind = "PCC" if sections == 1 else f"piecewise-constant-strain ({sections} sections per segment)"
    return SymbolicModel(
        name=f"softpcc_plant_{robot.layout}" + (f"_{robot.base}" if robot.base != "up" else "")
        + (f"_s{sections}" if sections > 1 else ""),
        description=(f"extensible {kind} soft robot, {robot.n_segments} segment(s), "
                     f"{'planar' if robot.planar else 'spatial'}, base {robot.base}"),
        states=tuple(states), inputs=inputs, parameters=params, outputs=tuple(outs),
        ode=ode, output=output, step=step, output_depends_on_input=False,
        default_step=default_step, time_input=disturbance,
        meta={"n_newton": n_newton, "quadrature": quadrature, "jacobian": jacobian,
              **({"sections": sections} if sections > 1 else {}),
              "integrator": "implicit midpoint, Newton (fixed iterations), QR solve",
              "residual": "max(|q1-q0-h vm|, h |r_i/M_ii|), units of q; "
                          "flag a failed step above ~1e-6",
              "residual_tol": 1e-6,
              # a step whose residual exceeds this is halved by the FMU: 1e-5 (units of
              # q) lies well below the 4 ms midpoint step's own error, and above the
              # worst residual of its 3 modified-Newton iterations in an undamped swing
              # (3.4e-6; with 1e-6, 18 % of such steps were halved and energy decayed)
              "step_tol": 1e-5,
              "state_names": snames},
    )
