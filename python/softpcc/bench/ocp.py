"""CasADi optimising through the plant FMU: exact derivatives against finite differences.

CasADi imports the one-segment plant FMU (FMI 2.0 model exchange,
``casadi.DaeBuilder``) and solves the point-to-point move of
:func:`softpcc.fmi.optimal_control.point_to_point` with IPOPT: from the
straight pose at rest to the equilibrium under ``u_goal`` in ``horizon``
seconds, trapezoidal collocation on ``intervals`` intervals, least input
effort.  Twice on the same FMU binary: with the FMU's directional derivatives
(``fmi2GetDirectionalDerivative``, CasADi's AD of the plant's equations
inside the FMU) and with CasADi's finite differences of the FMU (its
description declaring no directional derivatives, as before issue 25).

Reported per case: IPOPT's iterations and status, the FMU's evaluations of
its derivatives (``ode_evaluations``) and its directional-derivative calls
(``derivative_calls``), counted from the FMU's ``logEvaluations`` log
lines, in a run of its own); the process CPU and wall time of the solve
(median of ``repeats`` runs without the log); and the ratios exact / finite
differences.  Target (issue 25): the exact
case converges in fewer than half the function evaluations.
"""

from __future__ import annotations

import statistics
import tempfile
from pathlib import Path

import numpy as np

from softpcc.bench import machine

U_GOAL = (2.0e4, 0.0, 0.0)
"""Bellow pressures whose equilibrium is the goal [Pa]: a bend of about 30 degrees."""


def run(repeats: int = 1, fmi_version: int = 2, horizon: float = 0.3, intervals: int = 30,
        out_dir=None) -> dict:
    """Run the benchmark (module docstring); returns a JSON-ready dict.

    Parameters
    ----------
    repeats : int
        Solves per case (times: the median; counts are the same every time).
    fmi_version : {2, 3}
        FMI version of the plant FMU.
    horizon, intervals
        The move's duration [s] and collocation intervals.
    out_dir : path, optional
        Where the FMU is built and unzipped (default a temporary folder).
    """
    from softpcc.fmi.optimal_control import point_to_point, unzipped
    from softpcc.loop.fmus import fmus_for
    from softpcc.model.robot import make_robot

    robot = make_robot(1)
    with tempfile.TemporaryDirectory(prefix="softpcc_bench_ocp_") as tmp:
        out = Path(out_dir) if out_dir else Path(tmp)
        fmu = fmus_for(robot, out, fmi_version)["plant"]
        d = unzipped(fmu, out / "unzipped")
        cases, inputs = {}, {}
        for name, exact in (("exact", True), ("finite_differences", False)):
            # the counts from the FMU's log, the times from runs without it (logging
            # formats and prints a line per evaluation)
            r = point_to_point(d, np.zeros(2 * len(U_GOAL)), U_GOAL, horizon, intervals,
                               exact=exact, count=True)
            runs = [point_to_point(d, np.zeros(2 * len(U_GOAL)), U_GOAL, horizon, intervals,
                                   exact=exact) for _ in range(max(1, repeats))]
            inputs[name] = r["u"]
            cases[name] = {"success": r["success"], "status": r["status"],
                           "iterations": r["iterations"], "defect": r["defect"],
                           "ode_evaluations": r["ode_evaluations"],
                           "derivative_calls": r["derivative_calls"],
                           "fmu_calls": r["ode_evaluations"] + r["derivative_calls"],
                           "n_call_nlp_jac_g": r["n_call_nlp_jac_g"],
                           "cpu_s": statistics.median(x["cpu_s"] for x in runs),
                           "wall_s": statistics.median(x["wall_s"] for x in runs)}
        ex, fd = cases["exact"], cases["finite_differences"]
    ratios = {k: ex[k] / fd[k] for k in ("ode_evaluations", "fmu_calls", "cpu_s", "wall_s",
                                          "iterations")}
    return {"machine": machine(), "fmi_version": fmi_version, "horizon_s": horizon,
            "intervals": intervals, "u_goal_Pa": list(U_GOAL), "cases": cases,
            "ratio_exact_to_fd": ratios,
            "u_max_difference_Pa": float(np.abs(inputs["exact"] - inputs["finite_differences"])
                                         .max()),
            "target": "exact derivatives: fewer than half the function evaluations",
            "target_met": bool(ex["success"] and fd["success"]
                               and ratios["ode_evaluations"] < 0.5)}
