"""IK benchmark: softpcc's compiled solver against SciPy SLSQP and CasADi+IPOPT.

All solvers run in the same process, on the same targets, with the same
warm-start rule (each point from the previous solution; the first from the
straight pose).  The baselines are slow, so by default they solve the first
``baseline_points`` consecutive points of each trajectory (the warm start
is then exactly the one the full run would use); ms/point is per point
solved either way, so the figures compare.  The fast solver's compile time is
reported separately and is not in its ms/point.

Cases (REFERENCE §8, trajectories from :mod:`softpcc.model.trajectories`):

* ``S1 m=1|10|100``: one 64.4 mm segment, the S1 four-sided flower, 1000 points.
* ``S2``: three 65 mm segments, m = 6, the S2 flower, 4 x 250 points.
* ``S3``, ``S3 tip=30deg``: four 65 mm planar segments, m = 6, the S3 circle,
  1000 points, without and with the lexicographic tip angle of 30 deg (Eq. 3).
* ``U3``, ``U3 actuation``: three upright 64.4 mm segments,
  ``scenarios/u3_circle_upright_3seg.toml``'s circle, 1000 points, the redundancy
  by the minimal change or by the static pressures (``IKOptions.actuation``).
"""

from __future__ import annotations

import math
import time

import numpy as np

from softpcc import ik
from softpcc.ik import fast as ik_fast
from softpcc.model import trajectories as tr
from softpcc.bench import machine
from softpcc.model.robot import make_robot

__all__ = ["CASES", "case", "run", "scaling"]

CASES = ("S1 m=1", "S1 m=10", "S1 m=100", "S2", "S3", "S3 tip=30deg", "U3", "U3 actuation")
"""Benchmark case names."""


def case(name: str):
    """``(robot, targets (P, 3), IKOptions)`` of a benchmark case."""
    if name.startswith("S1"):
        m = int(name.split("m=")[1])
        _, P = tr.s1_flower()
        return make_robot(1, links=m), P, ik.IKOptions()
    if name == "S2":
        _, P = tr.s2_flower()
        return make_robot(3, L0=0.065, links=6), P, ik.IKOptions()
    if name in ("S3", "S3 tip=30deg"):
        _, P = tr.s3_circle()
        opt = ik.IKOptions(tip_angle=math.radians(30.0)) if "tip" in name else ik.IKOptions()
        return make_robot(4, planar=True, L0=0.065, links=6), P, opt
    if name in ("U3", "U3 actuation"):
        # scenarios/u3_circle_upright_3seg.toml's robot and circle (1000 points, 8 s),
        # the redundancy by the minimal change or by the static pressures (issue 23)
        from softpcc.paths import REPO_ROOT
        from softpcc.scenario import load_scenario

        sc = load_scenario(REPO_ROOT / "scenarios" / "u3_circle_upright_3seg.toml")
        P = sc.targets_at(np.linspace(0.0, 8.0, 1000))
        return sc.robot(), P, ik.IKOptions(actuation="actuation" in name)
    raise ValueError(f"unknown IK benchmark case {name!r} (one of {', '.join(CASES)})")


def _stats(res: ik.IKResult) -> dict:
    out = {"ms_per_point": res.ms_per_point, "mean_error_m": res.mean_error,
           "max_error_m": res.max_error, "points_solved": int(res.x.shape[0]),
           "unreachable_points": int(len(res.unreachable)), "solver": res.solver}
    if res.tip_err is not None:
        out["mean_tip_err_rad"] = float(np.mean(res.tip_err))
        out["max_tip_err_rad"] = float(np.max(res.tip_err))
    return out


def _best_of(fn, repeats: int):
    best = None
    for _ in range(repeats):
        r = fn()
        if best is None or r.wall_time_s < best.wall_time_s:
            best = r
    return best


def run(cases=None, points=None, baseline_points: int | None = 100, repeats: int = 5,
        baselines=("slsqp", "ipopt"), with_scaling: bool = False) -> dict:
    """Run the benchmark; returns the JSON-ready dict.

    Parameters
    ----------
    cases : sequence of str, optional
        Subset of :data:`CASES`.
    points : int, optional
        Use only the first ``points`` targets of each case (default all).
    baseline_points : int or None
        Points solved by each baseline (the first ones); None for all.
    repeats : int
        The fast solver's time is the best of this many runs.
    baselines : sequence of str
        Which baselines to run.
    with_scaling : bool
        Also time the fast solver against the number of segments and links
        (:func:`scaling`), under ``"scaling"``.
    """
    out = {"machine": machine(), "cases": []}
    for name in (cases or CASES):
        robot, P, opt = case(name)
        if points is not None:
            P = P[:points]
        t0 = time.perf_counter()
        fs = ik_fast.fast_solver(robot, opt)
        build = time.perf_counter() - t0
        res = _best_of(lambda: ik.solve_trajectory(robot, P, opt), repeats)
        entry = {"case": name, "points": int(P.shape[0]), "solvers": {"softpcc": _stats(res)},
                 "speedup": {}, "softpcc_compile_s": build,
                 "softpcc_compiled_from_disk_cache": bool(fs.cached)}
        entry["solvers"]["softpcc"]["mean_iterations"] = float(res.iterations.mean())
        if res.tip_err is not None:
            base = ik.solve_trajectory(robot, P, ik.IKOptions(model=opt.model))
            entry["softpcc_without_tip_task"] = {"mean_error_m": base.mean_error,
                                                 "max_error_m": base.max_error}
        nb = P.shape[0] if baseline_points is None else min(baseline_points, P.shape[0])
        for b in baselines:
            bo = ik.IKOptions(**{**opt.__dict__, "solver": b})
            rb = ik.solve_trajectory(robot, P[:nb], bo)
            entry["solvers"][b] = _stats(rb)
            entry["speedup"][b] = rb.ms_per_point / res.ms_per_point
        out["cases"].append(entry)
    if with_scaling:
        out["scaling"] = scaling(repeats=repeats)
    return out


def scaling(points: int = 1000, repeats: int = 5) -> dict:
    """Fast-path ms/point vs number of segments (1-4, spatial, m = 6) and vs m (1, 10, 100)."""
    _, P1 = tr.s1_flower(points)
    res = {"segments": [], "links": []}
    for N in (1, 2, 3, 4):
        robot = make_robot(N, L0=0.065, links=6)
        # the S1 flower scaled to the robot's length, so it stays reachable
        P = P1 * (N * 0.065 / 0.0644)
        opt = ik.IKOptions()
        ik_fast.fast_solver(robot, opt)
        r = _best_of(lambda: ik.solve_trajectory(robot, P, opt), repeats)
        res["segments"].append({"segments": N, "ms_per_point": r.ms_per_point,
                                "mean_error_m": r.mean_error, "max_error_m": r.max_error})
    for m in (1, 10, 100):
        robot = make_robot(1, links=m)
        opt = ik.IKOptions()
        r = _best_of(lambda: ik.solve_trajectory(robot, P1, opt), repeats)
        res["links"].append({"m": m, "ms_per_point": r.ms_per_point, "mean_error_m": r.mean_error})
    return res
