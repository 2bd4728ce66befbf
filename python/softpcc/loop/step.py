"""One control period of the loop as CasADi functions, and what they take from its configuration.

:func:`loop_step_function` is the estimator and the law of one period (the
filter of :mod:`softpcc.loop.estimation`, the law of :mod:`softpcc.loop.control`);
:func:`loop_step_task_function` adds the task-space outer loop and
:func:`loop_step_dob_function` the joint-level disturbance observer.  The
Python master (:mod:`softpcc.loop.master`) and the C driver
(:mod:`softpcc.loop.compiled`) both call the one compiled function, and the
controller FMU is generated from :func:`loop_step_function`.  All of it is
derived from :mod:`softpcc.model`; nothing here steps an FMU.
"""

from __future__ import annotations

import math
from functools import lru_cache

import casadi as ca
import numpy as np

from softpcc.loop.config import LoopConfig
from softpcc.loop.control import control_function, limit_pressures
from softpcc.loop.estimation import filter_function
from softpcc.loop.reference import Reference
from softpcc.model.robot import Robot


@lru_cache(maxsize=32)
def loop_step_function(robot: Robot, dyn, accel: bool = False) -> ca.Function:
    """One control period of the master's Python side as one CasADi function.

    The estimator (:func:`softpcc.loop.estimation.filter_function`) followed by
    the feedback law (:func:`softpcc.loop.control.control_function`), composed so
    that the loop makes one native call per period; ``use_true = 1`` feeds
    the plant's true state to the law instead of the estimate.

    Returns
    -------
    casadi.Function
        Inputs: those of the filter, then ``q_true, qd_true, use_true``,
        ``ref = (q_d, qd_d, u_ff)`` and the law's ``kp, kv, p``; outputs
        ``x_next`` (filter state),
        ``u`` (commanded pressures) and ``q_hat``.  ``accel``: the filter's
        prediction input ``qdd`` (:func:`softpcc.loop.estimation.filter_function`)
        follows the filter's inputs.
    """
    F = filter_function(robot, accel)
    C = control_function(robot, dyn)
    n = dyn.n
    # SX throughout: the filter and the law are inlined into one expression
    # graph, so common subexpressions are shared across both
    f_in = [ca.SX.sym(F.name_in(i), F.size_in(i)) for i in range(F.n_in())]
    q_true, qd_true = ca.SX.sym("q_true", n), ca.SX.sym("qd_true", n)
    use_true = ca.SX.sym("use_true")
    # the reference row (q_d, qd_d, u_ff) is one input: one copy per period
    ref = ca.SX.sym("ref", 2 * n + dyn.nu)
    c_in = [ca.SX.sym(C.name_in(i), C.size_in(i)) for i in range(5, C.n_in())]
    x_next = F(*f_in)
    q_hat = ca.if_else(use_true > 0.5, q_true, x_next[:n])
    qd_hat = ca.if_else(use_true > 0.5, qd_true, x_next[n:2 * n])
    u = C(q_hat, qd_hat, ref[:n], ref[n:2 * n], ref[2 * n:], *c_in)[0]
    nx = x_next.numel()
    out = ca.cse(ca.vertcat(x_next, u, q_hat))
    ins = f_in + [q_true, qd_true, use_true, ref] + c_in
    names = list(F.name_in()) + ["q_true", "qd_true", "use_true", "ref"] + list(C.name_in())[5:]
    return ca.Function("loop_step", ins, [out[:nx], out[nx:nx + dyn.nu], out[nx + dyn.nu:]],
                       names, ["x_next", "u", "q_hat"])


@lru_cache(maxsize=32)
def loop_step_task_function(robot: Robot, dyn, model: str = "polygon",
                            accel: bool = False) -> ca.Function:
    """:func:`loop_step_function` with the task-space outer loop before the law.

    :func:`softpcc.loop.control.task_space_function` corrects the reference
    row (``q_d + dq``, ``u_ff + du_ff``) that the law then follows.  Extra
    inputs ``ts_pre`` (the reference rows before, at and after where the
    correction will act: :func:`task_space_lead` ahead), ``ts_h`` (their
    spacing), ``ts_e`` (the camera's tip error, m), ``ts_p_cap`` (the desired
    tip at the frame's capture), ``ts_new`` (1 on a new
    frame), ``ts_z`` (the integral), ``ts_gain = (kt, ki)``, ``ts_dt`` (the
    frame period); extra output ``ts_z_next`` (held while a command is at the regulators'
    limit: conditional integration, no windup).
    """
    from softpcc.loop.control import task_space_function

    L = loop_step_function(robot, dyn, accel)
    T = task_space_function(robot, dyn, model)
    n = dyn.n
    ins = [ca.SX.sym(L.name_in(i), L.size_in(i)) for i in range(L.n_in())]
    by = dict(zip(L.name_in(), ins))
    e, new, z = ca.SX.sym("ts_e", 3), ca.SX.sym("ts_new"), ca.SX.sym("ts_z", 3)
    p_cap = ca.SX.sym("ts_p_cap", 3)
    gain, dt = ca.SX.sym("ts_gain", 2), ca.SX.sym("ts_dt")
    ref, pre, h = by["ref"], ca.SX.sym("ts_pre", 3 * n), ca.SX.sym("ts_h")
    dq, du, z_next = T(pre[:n], pre[n:2 * n], pre[2 * n:], h, e, p_cap, new, z, gain[0],
                       gain[1], dt, by["p"])
    ref_c = ca.vertcat(ref[:n] + dq, ref[n:2 * n], ref[2 * n:] + du)
    outs = L(*[ref_c if nm == "ref" else x for nm, x in zip(L.name_in(), ins)])
    # anti-windup: while a bellow's command is at the regulators' limit the integral holds
    # (a payload the pressures cannot lift would otherwise wind it up without bound)
    u = outs[1]
    margin = 1e-3 * (robot.p_max - robot.p_min)
    pinned = ca.mmax(ca.fmax(robot.p_min + margin - u, u - (robot.p_max - margin))) > 0
    z_out = ca.if_else(pinned, z, z_next)
    return ca.Function("loop_step_task", ins + [pre, h, e, p_cap, new, z, gain, dt],
                       [*outs, z_out],
                       list(L.name_in()) + ["ts_pre", "ts_h", "ts_e", "ts_p_cap", "ts_new", "ts_z",
                                            "ts_gain", "ts_dt"],
                       list(L.name_out()) + ["ts_z_next"])


@lru_cache(maxsize=32)
def loop_step_dob_function(robot: Robot, dyn, n_delay: int, task: bool = False,
                           model: str = "polygon", n_lag: int = 0,
                           prediction: str = "constant_velocity") -> ca.Function:
    """:func:`loop_step_function` (or, ``task``, :func:`loop_step_task_function`) with the
    joint-level disturbance observer (:func:`softpcc.loop.control.disturbance_observer_function`).

    The observer's state rides at the end of the filter state ``x`` (and ``x_next``),
    so whoever carries ``x`` from one period to the next (the Python master, the C
    driver) carries it too; so does the reference row ``ref``, which ends with the
    reference previewed by the regulators' delay and lag (``q_r``: where this
    period's command will act, :func:`dob_reference_rows`).  The compensation is
    added to the row's feedforward pressures before the law; the state is then
    updated with this period's estimate (the true state when ``use_true``) and
    command.  Extra input ``dob`` = ``(alpha, a, k_on, f)``.

    ``prediction = "model"``: the estimator predicts with the model's acceleration
    (:func:`softpcc.loop.control.dob_model_acceleration_function`: the pressure the
    observer's regulator model delivers, the force it estimates) instead of constant
    velocity.
    """
    from softpcc.loop.control import (disturbance_observer_function,
                                      dob_model_acceleration_function)

    accel = prediction == "model"
    L = (loop_step_task_function(robot, dyn, model, accel) if task
         else loop_step_function(robot, dyn, accel))
    B = disturbance_observer_function(robot, dyn, n_delay, n_lag)
    n, nu = dyn.n, dyn.nu
    nf = L.size_in(L.index_in("x"))[0]
    ns = B.size_in(0)[0]
    nr = L.size_in(L.index_in("ref"))[0]
    grow = {"x": nf + ns, "ref": nr + n}
    ins = [ca.SX.sym(L.name_in(i), grow.get(L.name_in(i), L.size_in(i)))
           for i in range(L.n_in()) if L.name_in(i) != "qdd"]
    names = [nm for nm in L.name_in() if nm != "qdd"]
    by = dict(zip(names, ins))
    par = ca.SX.sym("dob", 4)
    x, ref, p, dt = by["x"], by["ref"], by["p"], by["dt"]
    s, q_r = x[nf:], ref[nr:]
    _, du, g, _ = B(s, ca.SX.zeros(n), ca.SX.zeros(n), ca.SX.zeros(nu), q_r, par, 1.0, p)
    ref_c = ca.vertcat(ref[:2 * n], ref[2 * n:nr] + du)
    swap = {"x": x[:nf], "ref": ref_c}
    if accel:
        A = dob_model_acceleration_function(robot, dyn, n_delay, n_lag)
        swap["qdd"] = A(s, x[:n], x[n:2 * n], par, dt, p)
    outs = L(*[swap.get(nm, by.get(nm)) for nm in L.name_in()])
    # the command made up for what the bellows lose, within the regulators' range
    u = ca.vertcat(*[limit_pressures(outs[1][3 * i:3 * i + 3] / (1 - g[3 * i:3 * i + 3]),
                                     robot.p_min, robot.p_max)
                     for i in range(robot.n_segments)])
    xf_next = outs[0]
    use = by["use_true"] > 0.5
    q_hat = ca.if_else(use, by["q_true"], xf_next[:n])
    qd_hat = ca.if_else(use, by["qd_true"], xf_next[n:2 * n])
    # dt, the period, is 0 at the first step, where the observer only stores the
    # estimate and the command (its step count is then 0: no update)
    s_next = B(s, q_hat, qd_hat, u, q_r, par, ca.fmax(dt, 1e-300), p)[0]
    return ca.Function("loop_step_dob", ins + [par], [ca.vertcat(xf_next, s_next), u, *outs[2:]],
                       names + ["dob"], list(L.name_out()))


def task_space_lead(cfg: LoopConfig) -> float:
    """How far ahead [s] the outer loop's correction acts: the regulators' delay and lag
    (the controller's preview and inverted lag, or the regulator's own without compensation)."""
    c = cfg.controller
    if c.preview > 0:
        return c.preview + c.lag
    return float(cfg.regulator.get("delay", 0.0)) + float(cfg.regulator.get("tau", 0.0))


def task_space_on(cfg: LoopConfig) -> bool:
    """Whether the loop runs the task-space outer loop (a non-zero ``cfg.task_space`` gain)."""
    return any(float(g) != 0.0 for g in cfg.task_space)


def dob_on(cfg: LoopConfig) -> bool:
    """Whether the loop runs the joint-level disturbance observer's state (``cfg.dob_bandwidth
    > 0``, or the estimator's model-based prediction, which takes the delivered pressure from
    the observer's regulator model: then, without a bandwidth, it never compensates)."""
    return cfg.dob_bandwidth > 0.0 or cfg.prediction == "model"


def dob_delay_steps(cfg: LoopConfig) -> int:
    """The regulators' transport delay in whole control periods, as the observer's model
    holds it (the fraction of a period beyond: :func:`dob_parameters`)."""
    return int(math.floor(cfg.dob_regulator[0] / cfg.step + 1e-9))


DOB_ESTIMATE_LAG = 0.02
"""[s] how far the Kalman estimate lags the state, as the disturbance observer takes it
(:func:`dob_lag_steps`): on E1 (IMU 100 Hz, camera 30 Hz and 33 ms) the nominal run's
force estimate is least wrong with the delivered pressure 16-20 ms back (measured: 2.8
against 9.4 mN RMS sideways without, filtered at 2 rad/s)."""


def dob_lag_steps(cfg: LoopConfig) -> int:
    """:data:`DOB_ESTIMATE_LAG` in control periods; 0 when the law is fed the true state or
    the estimator predicts with the model (its estimate does not lag: BENCHMARKS.md)."""
    if cfg.estimator == "true" or cfg.prediction == "model":
        return 0
    return int(round(DOB_ESTIMATE_LAG / cfg.step))


def dob_reference_rows(reference: Reference, cfg: LoopConfig) -> np.ndarray:
    """Per step, the reference pose where that step's command acts: previewed by the
    regulators' delay and lag (:func:`task_space_lead`), the last row held."""
    n_lead = int(round(task_space_lead(cfg) / cfg.step))
    q = reference.q
    return q[np.minimum(np.arange(len(q)) + n_lead, len(q) - 1)]


def dob_parameters(cfg: LoopConfig) -> np.ndarray:
    """The observer's ``(alpha, a, k_on, f)``: its memory's and the regulator lag's discrete
    poles, the step from which it compensates (the end of the loop's transient) and the
    delay's fraction of a period beyond :func:`dob_delay_steps`."""
    h, lag = cfg.step, cfg.dob_regulator[1]
    frac = min(max(cfg.dob_regulator[0] / h - dob_delay_steps(cfg), 0.0), 1.0)
    # without a bandwidth (the model-based prediction alone) the observer never acts
    k_on = math.ceil(cfg.transient / h - 1e-9) if cfg.dob_bandwidth > 0 else 1e300
    return np.array([-math.expm1(-cfg.dob_bandwidth * h), math.exp(-h / lag) if lag > 0 else 0.0,
                     k_on, frac])
