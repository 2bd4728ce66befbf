"""Benchmark: a 64-run study (2 s of E1 each) on the local Dask cluster vs serial.

    .venv/bin/python benchmarks/bench_study.py [--runs 64] [--duration 2] [--workers 2]

Prints JSON: wall times, the median and slowest single run in each mode, and the
speed-up of the cluster over serial.
"""
import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def run_times(rows):
    """Median and slowest wall time of one run (the slowest: a process's first, cold run)."""
    w = sorted(r["run_wall_s"] for r in rows)
    return {"median": w[len(w) // 2], "max": w[-1]}


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=64)
    ap.add_argument("--duration", type=float, default=2.0)
    ap.add_argument("--workers", type=int, default=2)
    a = ap.parse_args(argv)
    from softpcc.study import run_study, study_from_dict

    data = {"name": "bench", "scenario": str(ROOT / "scenarios" / "e1_circle_paper_controller.toml"),
            "base": {"duration": a.duration},
            "monte_carlo": {"samples": a.runs, "seed": 1, "parameters": {
                "regulator.delay": {"dist": "uniform", "low": 0.06, "high": 0.15}}},
            "outputs": {"figures": False}}
    st = study_from_dict(data, ROOT)
    out = {"runs": a.runs, "duration_s": a.duration, "workers": a.workers, "cpus": os.cpu_count()}
    with tempfile.TemporaryDirectory() as d:
        t = time.perf_counter()
        r = run_study(st, Path(d) / "serial", scheduler="serial")
        out["serial_s"] = time.perf_counter() - t
        out["serial_failed"] = r.summary["failed"]
        out["serial_run_s"] = run_times(r.rows)
        t = time.perf_counter()
        r = run_study(st, Path(d) / "cluster", workers=a.workers)
        out["cluster_s"] = time.perf_counter() - t
        out["cluster_failed"] = r.summary["failed"]
        out["cluster_run_s"] = run_times(r.rows)
    out["speedup"] = out["serial_s"] / out["cluster_s"]
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
