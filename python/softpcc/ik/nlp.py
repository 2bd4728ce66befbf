"""The general IK paths: IPOPT and SciPy's SLSQP, one NLP per point.

Both minimise ``|r / 1 mm|^2`` under the same bounds and warm start as the
fast solver (:mod:`softpcc.ik`'s docstring); the lexicographic task is a
second solve with the position fixed at the first solve's tip, the
actuation (``IKOptions.actuation``) a third with the tip task fixed too,
minimising the static pressures' ``|z|^2``
(:func:`softpcc.ik.problem.static_pressure_residual`).
"""

from __future__ import annotations

import time
from functools import lru_cache

import casadi as ca
import numpy as np

from softpcc.ik.problem import _MM, IKOptions, _result, project, static_pressure_residual
from softpcc.model import kinematics as kin
from softpcc.model.robot import Robot


class _NLP:
    """Symbolic pieces shared by the IPOPT and SLSQP paths (objective in mm^2)."""

    def __init__(self, robot: Robot, opt: IKOptions):
        N, k = robot.n_segments, robot.n_ik
        self.n = n = N * k
        x = ca.SX.sym("x", n)
        target = ca.SX.sym("target", 3)
        p, R = kin.chain(robot, x, opt.model)[-1]
        r = (p - target) / _MM
        f = ca.sumsqr(r)
        disc = ca.vertcat(*[x[k * i + 1] ** 2 + x[k * i + 2] ** 2 for i in range(N)]) if k == 3 else ca.SX(0, 1)
        self.disc_ub = np.array([s.theta_max ** 2 for s in robot.segments]) if k == 3 else np.zeros(0)
        self.lb, self.ub = kin.config_bounds(robot)
        if opt.task == "angle":
            e2 = ca.vertcat(sum(x[k * i + 1] for i in range(N)) - opt.tip_angle)
        elif opt.task == "direction":
            e2 = R[:, 2] - ca.DM(opt.tip_direction)
        else:
            e2 = None
        self.x, self.target, self.r, self.f, self.disc, self.e2, self.p = x, target, r, f, disc, e2, p
        self.f_fun = ca.Function("f", [x, target], [f, ca.gradient(f, x)])
        self.disc_fun = ca.Function("g", [x], [disc, ca.jacobian(disc, x)])
        rows = [0, 2] if robot.planar else [0, 1, 2]  # a planar robot's y is identically 0
        self.p_task = p[rows] / _MM
        self.p_fun = ca.Function("p", [x], [self.p_task, ca.jacobian(self.p_task, x)])
        if e2 is not None:
            f2 = ca.sumsqr(e2)
            if opt.priority == "equal":
                fe = f + (opt.weight / _MM) ** 2 * f2
                self.f_fun = ca.Function("f", [x, target], [fe, ca.gradient(fe, x)])
                self.f = fe
            self.f2 = f2
            self.f2_fun = ca.Function("f2", [x], [f2, ca.gradient(f2, x)])
        self.f3 = None
        if opt.actuation:
            from softpcc.model import dynamics as dyn_mod

            z = static_pressure_residual(robot, x, [s.L0 for s in robot.segments],
                                         dyn_mod.param_values(robot), robot.p_min, robot.p_max)
            self.f3 = ca.sumsqr(z)
            self.f3_fun = ca.Function("f3", [x], [self.f3, ca.gradient(self.f3, x)])
            self.e2_fun = ca.Function("e2", [x], [e2 if e2 is not None else ca.SX(0, 1)])
            # what the third solve holds: the tip, and the tip task's error
            self.fixed = ca.vertcat(self.p_task, e2 if e2 is not None else ca.SX(0, 1))
            self.fixed_fun = ca.Function("fixed", [x], [self.fixed, ca.jacobian(self.fixed, x)])


@lru_cache(maxsize=16)
def _nlp(robot: Robot, opt: IKOptions) -> _NLP:
    return _NLP(robot, opt)


@lru_cache(maxsize=16)
def _ipopt_solvers(robot: Robot, opt: IKOptions):
    nl = _nlp(robot, opt)
    ipopt = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes",
             "ipopt.tol": 1e-12, "ipopt.acceptable_tol": 1e-10, "ipopt.acceptable_iter": 3,
             "ipopt.max_iter": max(opt.max_iter, 200),
             "ipopt.mu_strategy": "adaptive"}
    s1 = ca.nlpsol("ik1", "ipopt", {"x": nl.x, "p": nl.target, "f": nl.f, "g": nl.disc}, ipopt)
    s2 = s3 = None
    if nl.e2 is not None and opt.priority == "lexicographic":
        g = ca.vertcat(nl.disc, nl.p_task)
        s2 = ca.nlpsol("ik2", "ipopt", {"x": nl.x, "p": nl.target, "f": nl.f2, "g": g}, ipopt)
    if nl.f3 is not None:
        g = ca.vertcat(nl.disc, nl.fixed)
        s3 = ca.nlpsol("ik3", "ipopt", {"x": nl.x, "p": nl.target, "f": nl.f3, "g": g}, ipopt)
    return nl, s1, s2, s3


def _ipopt_point(robot, opt, target, xw):
    nl, s1, s2, s3 = _ipopt_solvers(robot, opt)
    lbg = -np.inf * np.ones(len(nl.disc_ub))
    sol = s1(x0=xw, p=target, lbx=nl.lb, ubx=nl.ub, lbg=lbg, ubg=nl.disc_ub)
    it = s1.stats()["iter_count"]
    x = np.asarray(sol["x"]).ravel()
    if s2 is not None:
        pa = np.asarray(nl.p_fun(x)[0]).ravel()
        sol2 = s2(x0=x, p=target, lbx=nl.lb, ubx=nl.ub, lbg=np.concatenate([lbg, pa]),
                  ubg=np.concatenate([nl.disc_ub, pa]))
        x2 = np.asarray(sol2["x"]).ravel()
        it += s2.stats()["iter_count"]
        if np.linalg.norm(np.asarray(nl.p_fun(x2)[0]).ravel() - pa) < 1e-6:  # 1 nm
            x = x2
    if s3 is not None:
        fa = np.asarray(nl.fixed_fun(x)[0]).ravel()
        sol3 = s3(x0=x, p=target, lbx=nl.lb, ubx=nl.ub, lbg=np.concatenate([lbg, fa]),
                  ubg=np.concatenate([nl.disc_ub, fa]))
        x3 = np.asarray(sol3["x"]).ravel()
        it += s3.stats()["iter_count"]
        if np.linalg.norm(np.asarray(nl.fixed_fun(x3)[0]).ravel() - fa) < 1e-6:
            x = x3
    return project(robot, x), it


def _slsqp_point(robot, opt, target, xw):
    from scipy.optimize import minimize
    nl = _nlp(robot, opt)
    bounds = list(zip(nl.lb, nl.ub))
    cons = []
    if robot.n_ik == 3:
        def g(x):
            return nl.disc_ub - np.asarray(nl.disc_fun(x)[0]).ravel()

        def gj(x):
            return -np.asarray(nl.disc_fun(x)[1])
        cons.append({"type": "ineq", "fun": g, "jac": gj})

    def f(x):
        v, gr = nl.f_fun(x, target)
        return float(v), np.asarray(gr).ravel()
    res = minimize(f, xw, jac=True, method="SLSQP", bounds=bounds, constraints=cons,
                   options={"ftol": 1e-16, "maxiter": max(opt.max_iter, 100)})
    x, it = project(robot, res.x), res.nit
    stages = []
    if opt.task != "none" and opt.priority == "lexicographic":
        stages.append((nl.f2_fun, nl.p_fun))      # the tip task, the position held
    if nl.f3 is not None:
        stages.append((nl.f3_fun, nl.fixed_fun))  # the actuation, position (and task) held
    for objective, held in stages:
        x, n_it = _held_stage(robot, x, objective, held, bounds, cons, opt.max_iter)
        it += n_it
    return x, it


def _nlp_trajectory(robot, targets, opt, x0):
    point = _ipopt_point if opt.solver == "ipopt" else _slsqp_point
    t_c = time.perf_counter()
    if opt.solver == "ipopt":
        _ipopt_solvers(robot, opt)
    else:
        _nlp(robot, opt)
    compile_time = time.perf_counter() - t_c
    t0 = time.perf_counter()
    P = targets.shape[0]
    X = np.empty((P, robot.n_ik * robot.n_segments))
    iters = np.zeros(P)
    xw = x0
    for j in range(P):
        X[j], iters[j] = point(robot, opt, targets[j], xw)
        xw = X[j]
    wall = time.perf_counter() - t0
    return _result(robot, opt, X, targets, opt.solver, wall, iters, compile_time)


def _held_stage(robot, x, objective, held, bounds, cons, max_iter: int):
    """A lower-priority SLSQP stage: ``objective`` minimised with ``held``'s value at ``x`` kept.

    ``objective(x)`` and ``held(x)`` return ``(value, gradient)`` and ``(value,
    Jacobian)``; the stage's answer is taken only if it kept ``held`` (to 1e-6),
    else ``x`` stays.  Returns ``(x, iterations)``.
    """
    from scipy.optimize import minimize

    kept = np.asarray(held(x)[0]).ravel()

    def f(z):
        v, gr = objective(z)
        return float(v), np.asarray(gr).ravel()
    eq = {"type": "eq", "fun": lambda z: np.asarray(held(z)[0]).ravel() - kept,
          "jac": lambda z: np.asarray(held(z)[1])}
    res = minimize(f, x, jac=True, method="SLSQP", bounds=bounds, constraints=cons + [eq],
                   options={"ftol": 1e-16, "maxiter": max(max_iter, 100)})
    xn = project(robot, res.x)
    if np.linalg.norm(np.asarray(held(xn)[0]).ravel() - kept) < 1e-6:
        return xn, res.nit
    return x, res.nit
