"""Accuracy beside speed: the plant FMU's co-simulation error against a tight
reference integration of the same CasADi model.

Used by :mod:`softpcc.bench.fmu`, so that a faster step is never reported
without the error it makes.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from softpcc.model import dynamics as dy
from softpcc.model import names as names_mod

__all__ = ["step_error"]


def step_error(path, robot, start: dict, step: float, duration: float = 0.5) -> dict:
    """Error of the plant FMU's co-simulation against a tight reference.

    The FMU runs from the straight pose at rest with the constant inputs
    ``start`` for ``duration`` seconds at communication step ``step`` (FMPy,
    co-simulation); the reference integrates ``softpcc.model.dynamics``' ODE with
    SciPy's LSODA (exact CasADi Jacobian, rtol 1e-10, atol 1e-13).

    Parameters
    ----------
    path : path-like
        The plant FMU.
    robot : softpcc.model.robot.Robot
        Its robot.
    start : dict
        Input values by name (the bellow pressures).
    step : float
        Communication step [s].
    duration : float
        Simulated time [s].

    Returns
    -------
    dict
        ``step_error_rel``: max over states of ``max_t |x_fmu - x_ref| /
        max_t |x_ref|`` on the communication grid; ``step_error_q_rel`` and
        ``step_error_qd_rel`` the same over the positions q and the rates q'
        (an implicit-midpoint step of a few ms follows the slow motion but
        not the fast, lightly damped bending modes, which show in q');
        ``step_error_s``: the simulated time compared.
    """
    from fmpy import simulate_fmu
    from scipy.integrate import solve_ivp

    d = dy.dynamics(robot)
    names = names_mod.state_names(robot)
    r = simulate_fmu(str(path), fmi_type="CoSimulation", stop_time=duration,
                     step_size=step, output_interval=step, start_values=start,
                     output=[f"q.{n}" for n in names])
    t = r["time"]
    X = np.stack([r[f"q.{n}"] for n in names], axis=1)
    u = np.array([start[n] for n in names_mod.input_names(robot)], float)
    p = np.asarray(d.p0, float)
    xs = ca.MX.sym("x", 2 * d.n)
    jac = ca.Function("J", [xs], [ca.jacobian(d.ode(xs, u, p), xs)])
    sol = solve_ivp(lambda _t, y: np.asarray(d.ode(y, u, p)).ravel(), (0.0, t[-1]),
                    np.zeros(2 * d.n), method="LSODA", rtol=1e-10, atol=1e-13,
                    t_eval=t, jac=lambda _t, y: np.asarray(jac(y)))
    if not sol.success:
        raise RuntimeError(f"reference integration failed: {sol.message}")
    R = sol.y.T
    scale = np.maximum(np.abs(R).max(axis=0), 1e-300)
    err = np.abs(X - R).max(axis=0) / scale
    return {"step_error_rel": float(err.max()), "step_error_q_rel": float(err[:d.n].max()),
            "step_error_qd_rel": float(err[d.n:].max()), "step_error_s": float(t[-1])}
