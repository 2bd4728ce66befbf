"""Inverse kinematics of multi-segment extensible PCC robots (Eq. 2-3 of the paper).

Problem
-------
Find per-segment ``(dL, theta_x, theta_y)`` (planar: ``(dL, theta)``) that
minimise the tip position error ``||p_d - FK(x)||`` subject to the bounds
``dL_min <= dL <= dL_max`` (a box) and ``|theta| <= theta_max`` (a *disc* on
the bending vector ``(theta_x, theta_y)``).  The geometry is
:func:`softpcc.model.kinematics.chain`, the one symbolic source.  Optionally a
secondary task: a tip angle ``sum_i theta_i = theta_d`` (planar, Eq. 3) or a
tip direction ``R_tip[:, 2] = d`` (spatial), either

* ``priority="lexicographic"``: the tip task acts only in the null space of
  the position task, so it never costs position accuracy; or
* ``priority="equal"``: weighted pose control, minimise
  ``|r|^2 + weight^2 |e|^2`` (``weight`` in m per unit of the tip error).

Along a trajectory every point is warm-started from the previous solution;
the redundancy is resolved by minimum-norm (damped) steps from that warm
start, so consecutive solutions change minimally.  The bending-vector
variables make the straight pose and ``phi = +-pi`` ordinary points.
Unreachable targets never raise: the nearest reachable configuration (the
bound-constrained least-squares solution) is returned and the index reported.

Solvers (``IKOptions.solver``)
------------------------------
``"fast"`` (default): ``softpcc-gn``.  A projected Levenberg-Marquardt /
Gauss-Newton iteration written as one CasADi SX function: damped minimum-norm
step ``dx = -P J^T (J P J^T + lambda I)^-1 r`` with ``lambda = mu |r|^2 +
lambda_reg`` (so convergence is quadratic), an active set ``P`` that freezes
``dL`` at its box and the *radial* direction of a bending vector on its disc
when the step pushes outward, a projection back onto box and disc, a step
cap and an accept/reject test on ``|r|`` with an adaptive ``mu``.  The
lexicographic secondary step is ``N J2^T (J2 N J2^T + lambda2)^-1 (-(e + J2
dx1))`` with the (regularised) null-space projector ``N = P - (JP)^T (J P
J^T)^-1 J P`` of the position task.  ``K`` iterations form one point solve;
``mapaccum`` chains point solves over a chunk of the trajectory (the warm
start carried through).  Along the trajectory the metric of the minimal
change gives a variable near its bound less weight, fading smoothly to 1e-4
of it at the bound (``IKOptions.bound_margin``,
:func:`softpcc.ik.fast.bound_mobility`): with the active set alone a
variable stopped at its bound in one point and the others' rates jumped
(up to 20x), a kink the feedforward turned into pressure steps.  The first
point (from ``x0``) and any point that is not yet converged get ``K0``
iterations, with the plain metric.  The chunk and first-point
functions are generated as C, compiled with gcc ``-O2`` into a shared
library, loaded with :func:`casadi.external`, and cached on disk under
``build/ik_cache/`` (or ``$SOFTPCC_CACHE/ik_cache``) by a hash of the
robot's layout (number of segments, planar, base), the options that shape
the code, the source of :mod:`softpcc.ik.fast` and of every softpcc module it imports
(``model.kinematics`` above all: the solver is generated from it), the
compiler and its flags and the CasADi version.  Segment lengths, link counts
and bounds are run-time parameters, so one library serves every ``m``.

``"ipopt"``: CasADi ``nlpsol`` with IPOPT, one call per point with the same
warm-start rule, the disc as a nonlinear constraint.  ``"slsqp"``: SciPy's
SLSQP (the nearest thing to the paper's fmincon-SQP) with exact CasADi
gradients, same objective, bounds and warm start.  Both minimise
``|r / 1 mm|^2``; the lexicographic task is a second solve that minimises the
tip error with the position fixed at the first solve's tip.

Rooms: :mod:`softpcc.ik.problem` (options, result, bounds, the tip task),
:mod:`softpcc.ik.fast` (the generated solver and its cache),
:mod:`softpcc.ik.nlp` (IPOPT and SLSQP); this package holds the entry points
(:func:`solve_trajectory`, :func:`solve_point`, :func:`run_ik_scenario`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from softpcc.ik.fast import _fast_trajectory
from softpcc.ik.nlp import _nlp_trajectory
from softpcc.ik.problem import IKOptions, IKResult, _check_task, _x0
from softpcc.model.robot import Robot

__all__ = ["IKOptions", "IKResult", "solve_point", "solve_trajectory", "run_ik_scenario"]


# ---------------------------------------------------------------------------
# public API
# ---------------------------------------------------------------------------
def solve_trajectory(robot: Robot, targets, options: IKOptions = IKOptions(), x0=None) -> IKResult:
    """IK of a tip trajectory, each point warm-started from the previous solution.

    Parameters
    ----------
    robot : Robot
    targets : array (P, 3)
        Tip targets in the world frame [m].
    options : IKOptions
    x0 : sequence, optional
        Initial configuration of the first point (overrides ``options.x0``).

    Returns
    -------
    IKResult
    """
    _check_task(robot, options)
    targets = np.atleast_2d(np.asarray(targets, float))
    if targets.ndim != 2 or targets.shape[1] != 3 or not np.all(np.isfinite(targets)):
        raise ValueError(f"targets must be a finite (P, 3) array, got shape {targets.shape}")
    xs = _x0(robot, options, x0)
    if options.solver == "fast":
        return _fast_trajectory(robot, targets, options, xs)
    return _nlp_trajectory(robot, targets, options, xs)


def solve_point(robot: Robot, target, options: IKOptions = IKOptions(), x0=None) -> IKResult:
    """IK of one tip target [m], from ``x0`` (default ``options.x0``, else straight).

    Returns an :class:`IKResult` with ``P = 1``.
    """
    return solve_trajectory(robot, np.asarray(target, float).reshape(1, 3), options, x0)


# ---------------------------------------------------------------------------
# scenario runs (``softpcc ik``)
# ---------------------------------------------------------------------------
@dataclass
class IKRun:
    """An IK scenario run: the solution and its summary (``summary.json``)."""

    result: IKResult
    t: np.ndarray
    targets: np.ndarray
    summary: dict


def run_ik_scenario(scenario, out_dir=None) -> IKRun:
    """Solve a scenario's trajectory IK and write ``ik.csv``, ``summary.json`` and figures.

    Parameters
    ----------
    scenario : softpcc.scenario.Scenario or path
    out_dir : path, optional
        Output directory; nothing is written without it.

    Returns
    -------
    IKRun
    """
    from softpcc.model.kinematics import kinematics
    from softpcc.scenario import load_scenario

    sc = scenario if hasattr(scenario, "robot") else load_scenario(scenario)
    robot = sc.robot()
    opt = IKOptions(**sc.ik_kwargs())
    t, P = sc.targets()
    res = solve_trajectory(robot, P, opt)
    tip_err = None if res.tip_err is None else np.asarray(res.tip_err)
    summary = {
        "scenario": sc.name,
        "points": int(len(t)),
        "solver": res.solver,
        "model": opt.model,
        "mean_error_m": res.mean_error,
        "max_error_m": res.max_error,
        "ms_per_point": res.ms_per_point,
        "wall_time_s": res.wall_time_s,
        "compile_time_s": res.compile_time_s,
        "unreachable_points": [int(i) for i in res.unreachable],
        "tol_m": opt.tol,
        "tip_task": opt.task,
        "priority": opt.priority if opt.task != "none" else None,
        "max_tip_error_rad": None if tip_err is None else float(np.max(tip_err)),
    }
    run = IKRun(res, t, P, summary)
    if out_dir is not None:
        write_ik_outputs(run, robot, Path(out_dir), kinematics(robot, opt.model),
                         figures=sc.outputs.figures, title=sc.name, times=sc.target_times())
    return run


def write_ik_outputs(run: IKRun, robot: Robot, out: Path, kin, figures: bool = True,
                     title: str | None = None, times=None) -> None:
    """``ik.csv`` (a row per point, SI), ``summary.json`` and the IK figure.

    ``times`` [s]: when each point is due (:meth:`Scenario.target_times`), the
    figure's x-axis; without it, the path parameter ``t``.
    """
    from softpcc.outputs.results import write_csv, write_json

    res = run.result
    cols = {"t": run.t, "x_d": run.targets[:, 0], "y_d": run.targets[:, 1], "z_d": run.targets[:, 2]}
    units = {"x_d": "m", "y_d": "m", "z_d": "m"}
    for i in range(robot.n_segments):
        for key, name, unit in (("L", "L", "m"), ("theta", "theta", "rad"), ("phi", "phi", "rad"),
                                ("theta_x", "theta_x", "rad"), ("theta_y", "theta_y", "rad")):
            c = f"seg{i + 1}_{name}"
            cols[c] = res.table[key][:, i]
            units[c] = unit
    cols["err"] = res.err
    units["err"] = "m"
    if res.tip_err is not None:
        cols["tip_err"] = res.tip_err
        units["tip_err"] = "rad"
    out.mkdir(parents=True, exist_ok=True)
    write_csv(out / "ik.csv", cols, units)
    if figures:
        from softpcc.outputs import progress
        from softpcc.outputs.plots import plot_ik

        with progress.step("writing figures"):
            plot_ik(robot, run.targets, res.table, lambda i: kin.points(res.x[i]), out / "ik.png",
                    t=run.t if times is None else times, errors=res.err, reached=res.tip,
                    title=title, t_label="t [s]" if times is not None else "path parameter t")
    write_json(out / "summary.json", run.summary)
