"""Benchmark of what a new user waits for: whole ``softpcc run`` commands, wall clock.

``softpcc bench first-run --json`` times the command as a user runs it, each
in a fresh process:

* ``warm``: ``softpcc run scenarios/e1_circle.toml --out DIR`` (10 s
  simulated, figures included) with everything cached (one untimed run
  first), ``repeats`` times;
* ``cold``: the first run of a 3-segment hanging robot with every cache empty
  (FMUs, compiled IK and loop functions: fresh ``SOFTPCC_CACHE``,
  ``SOFTPCC_FMU_CACHE``, ``SOFTPCC_FMU_DIR``), 5 s simulated;
* the baseline, in the same way: ``python -c "import softpcc.cli"`` (the
  interpreter's and the imports' share of every command).

Each figure comes with the run's own ``process_split_s`` (startup, build,
ik, setup, loop, outputs) from its ``summary.json``, the CPU time of the
process and its children, and the load average, since on a shared machine
the wall clock says as much about the neighbours as about softpcc.
"""

from __future__ import annotations

import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from softpcc.bench import machine
from softpcc.paths import REPO_ROOT

__all__ = ["run"]

COLD_SCENARIO = """
name = "first run: 3 hanging segments"
duration = 5.0
[robot]
segments = 3
base = "down"
L0 = 0.0644
links = 6
[ik]
solver = "fast"
[trajectory]
kind = "paper"
name = "E3"
[controller]
feedback = false
kp = 0.0
kv = 0.0
feedforward = ["K", "G", "M", "C", "D"]
delay_compensation = true
"""


def _timed(cmd: list, env: dict) -> dict:
    """Wall and CPU time (this child and its own children) of one command."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed: {proc.stderr.strip()[-500:]}")
    return {"wall_s": wall, "cpu_s": (after.ru_utime - before.ru_utime)
            + (after.ru_stime - before.ru_stime), "load_1min": os.getloadavg()[0]}


def _run_cmd(scenario: str, out: Path, env: dict) -> dict:
    r = _timed([sys.executable, "-m", "softpcc.cli", "run", scenario, "--out", str(out),
                "--quiet"], env)
    s = json.loads((out / "summary.json").read_text())
    r.update(process_split_s=s["process_split_s"], process_wall_time_s=s["process_wall_time_s"],
             realtime_factor=s["realtime_factor"], rms_error_m=s["rms_error_m"])
    # what the process spent after writing summary.json (moving the files into
    # place, the report, the exit) and before it: the wall clock seen from outside
    # minus the process's own account
    r["after_summary_s"] = r["wall_s"] - s["process_wall_time_s"]
    return r


CASES = ("warm", "cold")


def run(repeats: int = 3, cases: tuple | list = CASES) -> dict:
    """Run the benchmark; returns a JSON-ready dict (see the module docstring).

    Parameters
    ----------
    repeats : int
        Timed warm runs (and baseline runs); the median and the best are reported.
    cases : sequence of {"warm", "cold"}
        Which runs (``softpcc bench first-run --cases warm`` leaves out the cold one).
    """
    bad = [c for c in cases if c not in CASES]
    if bad or not cases:
        from softpcc.errors import SoftPCCError
        raise SoftPCCError(f"bench first-run: cases {','.join(cases)}: allowed {', '.join(CASES)}")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        [str(REPO_ROOT / "python")] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p])}
    e1 = str(REPO_ROOT / "scenarios" / "e1_circle.toml")
    out = {"machine": machine(), "load_1min_start": os.getloadavg()[0]}
    with tempfile.TemporaryDirectory(prefix="softpcc_bench_first_") as tmp:
        tmp = Path(tmp)
        base = [_timed([sys.executable, "-c", "import softpcc.cli"], env) for _ in range(repeats)]
        _run_cmd(e1, tmp / "warmup", env)
        warm = [_run_cmd(e1, tmp / f"warm{i}", env) for i in range(repeats)] \
            if "warm" in cases else []
        cold = _cold(tmp, env) if "cold" in cases else None
    med = lambda xs: statistics.median(xs)
    out["baseline_import"] = {"wall_s_median": med([b["wall_s"] for b in base]), "runs": base}
    out["cases"] = [{"case": "import softpcc.cli (baseline)",
                     "wall_s": out["baseline_import"]["wall_s_median"]}]
    if warm:
        out["warm_e1"] = {"wall_s_median": med([w["wall_s"] for w in warm]),
                          "wall_s_best": min(w["wall_s"] for w in warm), "target_s": 1.5,
                          "cpu_s_median": med([w["cpu_s"] for w in warm]),
                          "ratio_to_import": med([w["wall_s"] for w in warm])
                          / out["baseline_import"]["wall_s_median"], "runs": warm}
        out["cases"].append({"case": "warm E1 run, 10 s, figures",
                             "wall_s": out["warm_e1"]["wall_s_median"],
                             "best_s": out["warm_e1"]["wall_s_best"], "target_s": 1.5})
    if cold:
        out["cold_3seg"] = {**cold, "target_s": 15.0}
        if warm:
            out["cold_3seg"]["ratio_to_warm_e1"] = cold["wall_s"] / out["warm_e1"]["wall_s_median"]
        out["cases"].append({"case": "cold 3-segment first run", "wall_s": cold["wall_s"],
                             "cpu_s": cold["cpu_s"], "target_s": 15.0})
    return out


def _cold(tmp: Path, env: dict) -> dict:
    """The 3-segment first run with every cache empty."""
    scen = tmp / "first_run_3seg.toml"
    scen.write_text(COLD_SCENARIO)
    cold_env = {**env, "SOFTPCC_CACHE": str(tmp / "cache"),
                "SOFTPCC_FMU_CACHE": str(tmp / "fmu_cache"), "SOFTPCC_FMU_DIR": str(tmp / "fmus")}
    return _run_cmd(str(scen), tmp / "cold", cold_env)
