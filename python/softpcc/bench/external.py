"""Benchmark: E1 in closed loop on an external plant FMU, the PyElastica rod (``softpcc bench external``).

The rod of ``examples/elastica_robot`` (a Cosserat rod, bellows as distributed
actuation, FMI 3.0 via pythonfmu3: Python inside the FMU) is built for E1's
robot and put in the loop with ``[plant] fmu``; E1 runs ``duration`` seconds on
it, and on softpcc's own PCC plant FMU as the baseline, in the same process
(:func:`softpcc.loop.scenario_run.run_scenario`, as ``softpcc run``).  Reported
per plant: the RMS tracking error after the lead-in (the issue's "nominal RMS":
the controller's PCC model against a robot it was not derived from), the wall
time of the run and of its loop, the real-time factors (simulated / wall: the
run's, and the loop's alone, i.e. without the one-time set-up: the rod's
instantiation imports PyElastica and JIT-compiles it with numba, then lets it
settle), and the rod's loop time over the PCC plant's.
"""

from __future__ import annotations

import os
import runpy
import tempfile
import time
from pathlib import Path

from softpcc.bench import machine
from softpcc.paths import REPO_ROOT

EXAMPLE = REPO_ROOT / "examples" / "elastica_robot"
E1 = REPO_ROOT / "scenarios" / "e1_circle.toml"


def _scenario(folder: Path, duration: float, fmu: Path | None) -> Path:
    text = E1.read_text().replace("duration = 10.0", f"duration = {duration}")
    text = text.replace("figures = true", "figures = false")
    if fmu is not None:
        text += f'\n[plant]\nfmu = "{fmu}"\n'
    f = folder / ("e1_rod.toml" if fmu is not None else "e1_pcc.toml")
    f.write_text(text)
    return f


def _case(scenario: Path) -> dict:
    from softpcc.loop.scenario_run import run_scenario

    t0 = time.perf_counter()
    res = run_scenario(scenario)
    wall = time.perf_counter() - t0
    s = res.summary
    split = s["time_split_s"]
    loop = s["loop_wall_time_s"]  # the steps alone (the compiled loop's split has other parts)
    return {"rms_error_m": s["rms_error_m"], "max_error_m": s["max_error_m"],
            "failed": s["failed"], "sim_time_s": s["sim_time_s"], "run_wall_s": wall,
            "loop_wall_s": loop, "setup_s": split["setup"], "master": s.get("master"),
            "realtime_factor_run": s["sim_time_s"] / wall,
            "realtime_factor_loop": s["sim_time_s"] / loop if loop > 0 else None,
            "fmu_set_and_step_s": split.get("fmu_set_and_step")}  # the Python master's part


def run(duration: float = 4.0, elements: int = 10) -> dict:
    """E1 for ``duration`` s on the rod FMU (``elements`` rod elements) and on the PCC plant.

    Returns
    -------
    dict
        ``machine``, ``load_1min_start``, ``rod`` and ``pcc`` (per plant: RMS and max
        error [m], wall times [s], real-time factors), ``rod_loop_over_pcc_loop``.
    """
    build = runpy.run_path(str(EXAMPLE / "build.py"))
    out = {"machine": machine(), "load_1min_start": os.getloadavg()[0], "duration_s": duration,
           "elements": elements,
           "command": f"softpcc bench external (duration={duration}, elements={elements})"}
    with tempfile.TemporaryDirectory(prefix="softpcc_bench_external_") as tmp:
        tmp = Path(tmp)
        t0 = time.perf_counter()
        fmu = build["build_rod_fmu"](tmp, scenario=E1, elements=elements)
        out["build_s"] = time.perf_counter() - t0
        out["pcc"] = _case(_scenario(tmp, duration, None))
        out["rod"] = _case(_scenario(tmp, duration, fmu))
    out["rod_loop_over_pcc_loop"] = out["rod"]["loop_wall_s"] / out["pcc"]["loop_wall_s"]
    return out


if __name__ == "__main__":
    import json

    print(json.dumps(run(), indent=1))
