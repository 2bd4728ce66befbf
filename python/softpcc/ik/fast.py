"""The fast IK solver, ``softpcc-gn``: projected Levenberg-Marquardt / Gauss-Newton as generated C.

The iteration is one CasADi SX function (:mod:`softpcc.ik`'s docstring
derives it); point and trajectory-chunk solves are generated as C, compiled
with gcc and cached on disk (:func:`cache_dir`) by a key holding the source of
this module and of every softpcc module it imports (:func:`_cache_key`).
"""

from __future__ import annotations

import hashlib
import math
import time
from functools import lru_cache
from pathlib import Path

import casadi as ca
import numpy as np

from softpcc.ik.problem import (_RP, _TP, IKOptions, _result, _SymRobot, _task_params,
                                robot_params, static_pressure_residual)
from softpcc.model import kinematics as kin
from softpcc.model.dynamics import param_values as dyn_param_values
from softpcc.model.robot import Robot
from softpcc.native import build_shared_library, generate_c

_CFLAGS = ("-O2",)


def cache_dir() -> Path:
    """``$SOFTPCC_CACHE/ik_cache`` or ``<repo>/build/ik_cache``."""
    from softpcc.native import cache_dir as native_cache_dir

    return native_cache_dir("ik_cache")


def _cache_key(layout, model, task, priority, iters, iters0, chunk, actuation=False) -> str:
    """Key of a compiled solver: everything it is generated and compiled from.

    The solver is generated from ``softpcc.model.kinematics`` (and whatever
    else this module imports), so the key holds the source of this module
    and of every softpcc module it imports, transitively -- not the
    generated C, whose generation is the slow part a cache hit saves.
    """
    from softpcc.native import compiler_id, source_fingerprint

    src = repr((layout, model, task, priority, iters, iters0, chunk, _CFLAGS, ca.__version__,
                compiler_id(), source_fingerprint(__name__)) + ((("actuation",),) if actuation else ()))
    return hashlib.sha256(src.encode()).hexdigest()[:16]


def _iteration(robot: Robot, model: str, task: str, priority: str, n_pass: int = 2,
               actuation: bool = False) -> ca.Function:
    """One projected LM step as an SX function ``(x, mu, target, rp, tp) -> (x+, mu+, moved)``.

    With ``actuation`` the static pressures are a task below the position
    (and the tip) task, and ``tp`` carries ``p_min, p_max`` and the model's
    parameters after the tip task's (:func:`softpcc.ik.problem._task_params`).
    """
    N, k = robot.n_segments, robot.n_ik
    n = N * k
    x = ca.SX.sym("x", n)
    mu = ca.SX.sym("mu")
    target = ca.SX.sym("target", 3)
    rp = ca.SX.sym("rp", _RP * N)
    n_dyn = len(dyn_param_values(robot)) if actuation else 0
    tp = ca.SX.sym("tp", _TP + (2 + n_dyn if actuation else 0))
    L0s = [rp[_RP * i] for i in range(N)]
    links = [rp[_RP * i + 1] for i in range(N)]
    srob = _SymRobot(robot, L0s, links)
    scale = sum(L0s)  # characteristic length [m]

    def fk(xx):
        p, R = kin.chain(srob, xx, model)[-1]
        return p, R

    rows = [0, 2] if robot.planar else [0, 1, 2]
    p, R = fk(x)
    r = (p - target)[rows]
    J = ca.jacobian(r, x)
    nr = ca.norm_2(r)
    m_t = len(rows)
    lam = mu * nr * nr + 1e-14 * scale * scale

    if task == "angle":
        e2 = sum(x[k * i + 1] for i in range(N)) - tp[0]
        e2 = ca.vertcat(e2)
    elif task == "direction":
        e2 = R[:, 2] - tp[0:3]
    else:
        e2 = None
    J2 = ca.jacobian(e2, x) if e2 is not None else None
    w = tp[3]
    # the static pressures (model.dynamics), in units of the regulators' half range
    e3 = static_pressure_residual(robot, x, L0s, tp[_TP + 2:], tp[_TP], tp[_TP + 1]) \
        if actuation else None
    J3 = ca.jacobian(e3, x) if e3 is not None else None

    # Metric of the minimal change: a change of each variable counts by the
    # motion it causes at its own segment's tip (dL one to one, an angle by
    # the length L0), so the redundancy is not spent on whichever variable
    # has the smaller unit (in plain (m, rad) a metre of dL would cost as
    # much as a radian of bending, and lengths would saturate first).
    # W = S^2 commutes with every active-set projector Pm (the disc block of
    # S is a multiple of the identity; the bounds' mobility keeps it so).
    sc = []
    for i in range(N):
        sc += [1.0] + [1.0 / L0s[i]] * (k - 1)
    # Near its bounds a variable's weight fades (IKOptions.bound_margin), evaluated at the
    # iterate: implicit in the path's step, so a variable slows down before its bound
    # however fast it arrives (at the warm start, a step's move would overshoot the fade).
    W = ca.diag(ca.vertcat(*sc) ** 2 * bound_mobility(x, rp, tp[_TP - 1], N, k))

    def step(Pm, D):
        """Step with the variables outside ``Pm`` (n x n projector) saturated by the move ``D``."""
        if e2 is not None and priority == "equal":
            Jf = ca.vertcat(J, w * J2)
            Js = Jf @ Pm
            rs = ca.vertcat(r, w * e2) + Jf @ D
            lam_s = mu * ca.sumsqr(rs) + 1e-14 * scale * scale
            A = Js @ W @ Js.T + lam_s * ca.DM.eye(Js.shape[0])
            return D - W @ Js.T @ ca.solve(A, rs)
        Jp = J @ Pm
        A = Jp @ W @ Jp.T + lam * ca.DM.eye(m_t)
        dx1 = D - W @ Jp.T @ ca.solve(A, r + J @ D)
        if e2 is None and e3 is None:
            return dx1
        A0 = Jp @ W @ Jp.T + 1e-12 * scale * scale * ca.DM.eye(m_t)
        WJp = W @ Jp.T
        Nm = Pm @ W - WJp @ ca.solve(A0, WJp.T)  # weighted null-space projector (times W)
        dx = dx1
        if e2 is not None:
            pred = e2 + J2 @ dx1
            NJ2 = Nm @ J2.T
            lam2 = 1e-6 + 1e-2 * ca.sumsqr(pred)
            dx = dx1 + (-NJ2 @ ca.solve(J2 @ NJ2 + lam2 * ca.DM.eye(J2.shape[0]), pred)) / (1.0 + mu)
            # the pressures act in what the tip task leaves free
            A2 = J2 @ NJ2 + 1e-12 * ca.DM.eye(J2.shape[0])
            Nm = Nm - NJ2 @ ca.solve(A2, NJ2.T)
        if e3 is None:
            return dx  # rejected steps (mu up) shrink the tip step too
        # Gauss-Newton on |z|^2 in the null space (damped: |z| cannot reach 0)
        pred3 = e3 + J3 @ dx
        NJ3 = Nm @ J3.T
        dx3 = -NJ3 @ ca.solve(J3 @ NJ3 + 1e-4 * ca.DM.eye(J3.shape[0]), pred3)
        return dx + dx3 / (1.0 + mu)

    # Saturation in the null space (SNS-like active set): a variable whose step
    # would leave its box is moved exactly to the bound and removed from the
    # step; a bending vector leaving its disc loses its radial freedom.  The
    # set only grows within an iteration; it is rebuilt from scratch at the
    # next one, so variables leave their bounds when the free step points inward.
    state = []  # per segment: [dL: (sat, bound)], [theta (planar): (sat, bound)] or [disc: (sat, u)]
    for i in range(N):
        state.append([(ca.SX(0), ca.SX(0)), (ca.SX(0), ca.SX.zeros(2) if k == 3 else ca.SX(0))])

    def saturate(dx):
        blocks, D = [], []
        for i in range(N):
            dLmin, dLmax, thmax = rp[_RP * i + 2], rp[_RP * i + 3], rp[_RP * i + 4]
            lims = [(dLmin, dLmax)] + ([(-thmax, thmax)] if k == 2 else [])
            for j, (lo, hi) in enumerate(lims):
                sat0, b0 = state[i][j]
                y = x[k * i + j] + dx[k * i + j]
                out = ca.logic_or(y > hi, y < lo)
                sat = ca.logic_or(sat0, out)
                b = ca.if_else(sat0, b0, ca.if_else(y > hi, hi, lo))
                state[i][j] = (sat, b)
                blocks.append(1 - sat)
                D.append(sat * (b - x[k * i + j]))
            if k == 3:
                sat0, u0 = state[i][1]
                t = x[k * i + 1:k * i + 3]
                y = t + dx[k * i + 1:k * i + 3]
                ny = ca.norm_2(y)
                out = ny > thmax
                sat = ca.logic_or(sat0, out)
                u = ca.if_else(sat0, u0, y / ca.fmax(ny, 1e-300))
                state[i][1] = (sat, u)
                blocks.append(ca.DM.eye(2) - sat * (u @ u.T))
                Dt = sat * (thmax - ca.dot(u, t)) * u
                D += [Dt[0], Dt[1]]
        return ca.diagcat(*blocks), ca.vertcat(*D)

    dx = step(ca.DM.eye(n), ca.DM.zeros(n))
    for _ in range(n_pass):
        Pm, D = saturate(dx)
        dx = step(Pm, D)
    dx = _capped(dx, L0s, N, k)
    xn = _projected(x, dx, rp, N, k)
    # accept / reject
    pn, Rn = fk(xn)
    nrn = ca.norm_2((pn - target)[rows])
    if e2 is not None and priority == "equal":
        e2n = (sum(xn[k * i + 1] for i in range(N)) - tp[0]) if task == "angle" else (Rn[:, 2] - tp[0:3])
        m_old = nr * nr + w * w * ca.sumsqr(e2)
        m_new = nrn * nrn + w * w * ca.sumsqr(e2n)
        ok = m_new <= m_old
    elif e2 is not None or e3 is not None:
        # lexicographic: exact-penalty merit |r| + rho |e| (+ rho3 |z|) (the final choice in
        # _point_function guarantees the position is never worse than without the tasks)
        m_old, m_new = nr, nrn
        if e2 is not None:
            e2n = (sum(xn[k * i + 1] for i in range(N)) - tp[0]) if task == "angle" else (Rn[:, 2] - tp[0:3])
            rho = 0.1 * scale
            m_old, m_new = m_old + rho * ca.norm_2(e2), m_new + rho * ca.norm_2(e2n)
        if e3 is not None:
            # one half range of pressure weighs as 1 % of the robot's length (a task
            # step costs the position at second order; the position is polished after)
            e3n = ca.substitute(e3, x, xn)
            rho3 = 0.01 * scale
            m_old, m_new = m_old + rho3 * ca.norm_2(e3), m_new + rho3 * ca.norm_2(e3n)
        ok = m_new <= m_old
    else:
        ok = nrn <= nr
    x_out = ca.if_else(ok, xn, x)
    mu_out = ca.if_else(ok, ca.fmax(mu / 4.0, 1e-4), ca.fmin(mu * 8.0, 1e8))
    moved = ca.if_else(ca.logic_and(ok, ca.norm_inf(dx) > 1e-15), 1.0, 0.0)
    return ca.Function("ik_iter", [x, mu, target, rp, tp], [x_out, mu_out, moved, ca.norm_2(p - target)])


BOUND_MOBILITY_FLOOR = 1e-4
"""The weight a variable keeps at its bound, relative to far from it (``IKOptions.bound_margin``):
above zero so that a variable at its bound can still leave it when the others cannot move."""


def bound_mobility(x, rp, margin, N: int, k: int):
    """Per variable, its weight in the minimal change near its bounds: 1 far from them, fading to the floor.

    ``g(d) = f ** (1 - smoothstep(d / (margin range)))`` with ``d`` the
    distance to the nearer bound (a length's box, ``range = dL_max - dL_min``;
    a bending's interval or the disc's radius, ``range = theta_max``, the same
    factor on both of a disc's variables) and ``f``
    :data:`BOUND_MOBILITY_FLOOR`.  In the minimal change a variable moves in
    proportion to its weight against the others' (their Jacobian's
    conditioning): it decelerates where ``g`` passes that ratio, and since
    ``log g`` falls evenly across the margin, it does so over a like
    distance whichever the ratio, instead of in the one step where a hard
    bound stops it.  The quintic ``smoothstep`` has zero first and second
    derivatives at both ends, so ``g`` is C2 in ``x``.  ``margin = 0``: 1
    everywhere (hard bounds only, the active set).
    """
    f = BOUND_MOBILITY_FLOOR

    def g(d, width):
        s = ca.fmin(ca.fmax(d / ca.fmax(width, 1e-300), 0.0), 1.0)
        # log g from log f to 0 by the quintic smoothstep: every decade of weight between
        # the floor and 1 takes a like share of the margin, so a variable decelerates over
        # a like distance whatever the (conditioning of the) others that take over its motion
        smooth = s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)
        return ca.if_else(width > 0, ca.exp(math.log(f) * (1.0 - smooth)), 1.0)

    out = []
    for i in range(N):
        dLmin, dLmax, thmax = rp[_RP * i + 2], rp[_RP * i + 3], rp[_RP * i + 4]
        dL = x[k * i]
        out.append(g(ca.fmin(dL - dLmin, dLmax - dL), margin * (dLmax - dLmin)))
        if k == 2:
            out.append(g(thmax - ca.fabs(x[k * i + 1]), margin * thmax))
        else:
            gt = g(thmax - ca.norm_2(x[k * i + 1:k * i + 3]), margin * thmax)
            out += [gt, gt]
    return ca.vertcat(*out)


def _capped(dx, L0s, N: int, k: int):
    """The step ``dx`` scaled to at most 0.5 rad on any angle, 0.5 L0 on any length per iteration."""
    caps = []
    for i in range(N):
        caps.append(ca.fabs(dx[k * i]) / (0.5 * L0s[i]))
        for j in range(1, k):
            caps.append(ca.fabs(dx[k * i + j]) / 0.5)
    c = ca.mmax(ca.vertcat(*caps))
    return dx / ca.fmax(1.0, c)


def _projected(x, dx, rp, N: int, k: int):
    """``x + dx`` projected onto the dL box and the bending disc (interval, planar) of each segment."""
    xn = []
    for i in range(N):
        dLmin, dLmax, thmax = rp[_RP * i + 2], rp[_RP * i + 3], rp[_RP * i + 4]
        xi = x[k * i:k * i + k] + dx[k * i:k * i + k]
        dL = ca.fmin(ca.fmax(xi[0], dLmin), dLmax)
        if k == 2:
            xn += [dL, ca.fmin(ca.fmax(xi[1], -thmax), thmax)]
        else:
            t = xi[1:3]
            nt = ca.norm_2(t)
            s = ca.fmin(1.0, thmax / ca.fmax(nt, 1e-300))
            xn += [dL, s * t[0], s * t[1]]
    return ca.vertcat(*xn)


TASK_ITERATIONS = 3
"""With ``actuation``: iterations of the tasks per position iteration of a point (the
pressures settle below the position task; with one, the tip task chatters on S3, and
without a tip task the two-segment upright circle's feedforward leaves the regulators'
range: 230 kPa on the top segment, 47 % of the run saturated, against none with three)."""


POLISH_ITERATIONS = 3
"""Position iterations after a point's tip-task steps, with the plain metric (no bound
margin): a correction of second order in the tip steps, not a move along the path (two
left an unreachable tip task's points at 4e-14 m where the task-free IK reaches 1e-16)."""


def _point_function(it: ca.Function, n: int, iters: int, name: str,
                    it_primary: ca.Function | None = None, task_iters: int = 1,
                    path: bool = True) -> ca.Function:
    """``iters`` iterations from a warm start: ``(x, target, par) -> (x, iters_moved, err)``.

    ``path``: a step along a trajectory, whose minimal change keeps the bounds' margin
    (``IKOptions.bound_margin``); else (the first point from ``x0``, a re-solve) a solve
    with the plain metric, whose iterates may pass near a bound on their way.

    With ``it_primary`` (the lexicographic tip task), ``iters`` position-only
    iterations run first, then ``iters`` iterations with the tip task from
    their result, and the tip-task result is kept only if its position error
    is not larger: the tip task can never cost position accuracy, even at
    unreachable targets where the two could end in different local minima.
    """
    N_rp = it.size1_in(3)
    x = ca.MX.sym("x", n)
    target = ca.MX.sym("target", 3)
    par = ca.MX.sym("par", N_rp + it.size1_in(4))
    rp, tp_all = par[:N_rp], par[N_rp:]

    def run(f, xx, cnt, iters=iters, margin=path):
        mu = ca.MX(1e-2)
        tp = tp_all[:f.size1_in(4)]  # the position-only iteration takes the tip task's part
        if not margin:
            tp = ca.vertcat(tp[:_TP - 1], 0.0, tp[_TP:])
        for _ in range(iters):
            xx, mu, mv, _e = f(xx, mu, target, rp, tp)
            cnt = cnt + mv
        return xx, cnt, f(xx, mu, target, rp, tp)[3]  # error of the returned x

    if it_primary is None:
        xx, cnt, err = run(it, x, ca.MX(0))
    else:
        xa, cnt, ea = run(it_primary, x, ca.MX(0))
        # the pressures are a task below the tip's: it needs more iterations to settle
        # (with as many as the position, the tip task chatters on S3)
        xb, cnt, eb = run(it, xa, cnt, iters * task_iters)
        # polish the position after the tip steps (the plain metric: a correction of second
        # order in the tip step, not a move along the path)
        xb, cnt, eb = run(it_primary, xb, cnt, POLISH_ITERATIONS, margin=False)
        keep = eb <= ea + 1e-15
        xx, err = ca.if_else(keep, xb, xa), ca.if_else(keep, eb, ea)
    return ca.Function(name, [x, target, par], [xx, cnt, err], ["x0", "target", "par"],
                       ["x", "iters", "err"])


class FastSolver:
    """The compiled fast IK of one robot layout and option set (see :mod:`softpcc.ik`'s docstring)."""

    def __init__(self, robot: Robot, model: str, task: str, priority: str,
                 iters: int, iters0: int, chunk: int, actuation: bool = False):
        self.layout = (robot.n_segments, robot.planar, robot.base)
        self.n = robot.n_ik * robot.n_segments
        self.chunk = chunk
        t0 = time.perf_counter()
        self.actuation = bool(actuation)
        key = _cache_key(self.layout, model, task, priority, iters, iters0, chunk, self.actuation)
        name = f"softpcc_ik_{key}"
        so = cache_dir() / f"{name}.so"
        self.cached = so.exists()
        if not so.exists():
            from softpcc.outputs import progress

            with progress.step(f"compiling the IK for {robot.n_segments} segment(s) "
                               f"({'planar' if robot.planar else '3D'}, base {robot.base}; "
                               f"cached for next time)"):
                self._build(robot, model, task, priority, iters, iters0, chunk, name, so)
        self.library = so
        self.first = ca.external("ik_first", str(so))
        self.traj = ca.external("ik_chunk", str(so))
        self.build_time_s = time.perf_counter() - t0
        self.solver_name = "softpcc-gn (generated C)"

    def _build(self, robot, model, task, priority, iters, iters0, chunk, name, so) -> None:
        """Generate the solver's C and compile it into ``so``."""
        it = _iteration(robot, model, task, priority, actuation=self.actuation)
        lexi = (task != "none" and priority == "lexicographic") or self.actuation
        itp = _iteration(robot, model, "none", "-") if lexi else None
        task_iters = TASK_ITERATIONS if self.actuation else 1
        step = _point_function(it, self.n, iters, "ik_step", itp, task_iters)
        first = _point_function(it, self.n, iters0, "ik_first", itp, task_iters, path=False)
        traj = step.mapaccum("ik_chunk", chunk)
        src = generate_c([first, step, traj], name, {"with_header": False})[name + ".c"]
        c_file = cache_dir() / (name + ".c")
        c_file.write_text(src)
        build_shared_library(c_file, so, _CFLAGS)

    def point_calls(self):
        """``(first, step)`` as :class:`~softpcc.native.NativeFunction` s of this library.

        One warm-started point per call, with the iterations of ``ik_first``
        (``max_iter``) or of one trajectory point (``iter_per_point``): the
        same compiled code as :func:`solve_trajectory`'s, for the IK computed
        during a closed-loop run (:mod:`softpcc.loop.online`).
        """
        from softpcc.native import NativeFunction

        return NativeFunction.load(self.library, "ik_first"), NativeFunction.load(self.library, "ik_step")


@lru_cache(maxsize=32)
def _fast_solver_cached(layout_robot: Robot, model, task, priority, iters, iters0, chunk,
                        actuation=False):
    return FastSolver(layout_robot, model, task, priority, iters, iters0, chunk, actuation)


def _layout_robot(robot: Robot) -> Robot:
    """A canonical robot with only the layout of ``robot`` (so the cache ignores the numbers)."""
    from softpcc.model.robot import Segment
    return Robot(segments=(Segment(),) * robot.n_segments, planar=robot.planar, base=robot.base)


def fast_solver(robot: Robot, opt: IKOptions = IKOptions()) -> FastSolver:
    """The compiled solver for ``robot``'s layout and ``opt`` (built or loaded once)."""
    return _fast_solver_cached(_layout_robot(robot), opt.model, opt.task,
                               opt.priority if opt.task != "none" else "-",
                               opt.iter_per_point, opt.max_iter, opt.chunk, opt.actuation)


def _fast_trajectory(robot, targets, opt, x0):
    t_c = time.perf_counter()
    fs = fast_solver(robot, opt)
    compile_time = time.perf_counter() - t_c
    t0 = time.perf_counter()
    P = targets.shape[0]
    par = np.concatenate([robot_params(robot), _task_params(robot, opt)])
    X = np.empty((P, fs.n))
    iters = np.zeros(P)
    err = np.empty(P)
    xw, c0, e0 = fs.first(x0, targets[0], par)
    X[0] = np.asarray(xw).ravel()
    iters[0], err[0] = float(c0), float(e0)
    C = fs.chunk
    parC = np.tile(par[:, None], (1, C))
    i = 1
    xprev = X[0]
    while i < P:
        m = min(C, P - i)
        T = targets[i:i + m].T
        if m < C:
            T = np.concatenate([T, np.repeat(T[:, -1:], C - m, axis=1)], axis=1)
        Xc, cc, ec = fs.traj(xprev, T, parC)
        X[i:i + m] = np.asarray(Xc)[:, :m].T
        iters[i:i + m] = np.asarray(cc).ravel()[:m]
        err[i:i + m] = np.asarray(ec).ravel()[:m]
        xprev = X[i + m - 1]
        i += m
    # points not converged within iter_per_point: re-solve with max_iter from where they are
    for j in np.nonzero(err > opt.tol)[0]:
        start = X[j - 1] if j > 0 else x0
        for xs in (X[j], start):
            xr, cr, e = fs.first(xs, targets[j], par)
            xr, e = np.asarray(xr).ravel(), float(e)
            iters[j] += float(cr)
            if e < err[j]:
                X[j], err[j] = xr, e
            if err[j] <= opt.tol:
                break
    wall = time.perf_counter() - t0
    return _result(robot, opt, X, targets, fs.solver_name, wall, iters, compile_time)
