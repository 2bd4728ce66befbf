"""Benchmark: a 64-run study (2 s of E1 each) on the local Dask cluster vs serial.

    softpcc bench study --json [--runs 64] [--duration 2] [--workers 2]

Prints JSON: wall times, the median and slowest single run in each mode, and the
speed-up of the cluster over serial.
"""
import tempfile
import time
from pathlib import Path
from softpcc.bench import machine
from softpcc.paths import REPO_ROOT

ROOT = REPO_ROOT


def run_times(rows):
    """Median and slowest wall time of one run (the slowest: a process's first, cold run)."""
    w = sorted(r["run_wall_s"] for r in rows)
    return {"median": w[len(w) // 2], "max": w[-1]}


def run(runs: int = 64, duration: float = 2.0, workers: int = 2) -> dict:
    """Time one Monte Carlo study of E1 serially and on a local Dask cluster.

    Parameters
    ----------
    runs : int
        Number of runs (regulator delay drawn uniformly in [60, 150] ms).
    duration : float
        Simulated time of each run [s].
    workers : int
        Worker processes of the local cluster.

    Returns
    -------
    dict
        Wall times of both modes, their median and slowest single run, and
        ``speedup`` = serial / cluster.
    """
    from softpcc.design.study import run_study, study_from_dict

    data = {"name": "bench", "scenario": str(ROOT / "scenarios" / "e1_circle_paper_controller.toml"),
            "base": {"duration": duration},
            "monte_carlo": {"samples": runs, "seed": 1, "parameters": {
                "regulator.delay": {"dist": "uniform", "low": 0.06, "high": 0.15}}},
            "outputs": {"figures": False}}
    st = study_from_dict(data, ROOT)
    out = {"machine": machine(), "runs": runs, "duration_s": duration, "workers": workers}
    with tempfile.TemporaryDirectory() as d:
        t = time.perf_counter()
        r = run_study(st, Path(d) / "serial", scheduler="serial")
        out["serial_s"] = time.perf_counter() - t
        out["serial_failed"] = r.summary["failed"]
        out["serial_run_s"] = run_times(r.rows)
        t = time.perf_counter()
        r = run_study(st, Path(d) / "cluster", workers=workers)
        out["cluster_s"] = time.perf_counter() - t
        out["cluster_failed"] = r.summary["failed"]
        out["cluster_run_s"] = run_times(r.rows)
    out["speedup"] = out["serial_s"] / out["cluster_s"]
    return out
