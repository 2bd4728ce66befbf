"""Benchmark of the closed loop: real-time factors and where the time goes.

``softpcc bench cosim --json`` (or ``benchmarks/bench_cosim.py``) runs the
paper's experiments as full co-simulations (all four FMUs, the Python
controller and estimator) and reports, per case, the real-time factor, the
tracking error and the split of the wall time (FMU get, estimator,
controller, recording, FMU set + doStep, setup).  The baseline in the same
process is the same run with every FMU stepped every period
(``multirate=False``).  FMUs and compiled functions are built before timing.
"""

from __future__ import annotations

import dataclasses

from softpcc.paths import REPO_ROOT
from softpcc.bench import machine

CASES = (
    ("E1", "e1_circle.toml", 60.0, 100.0),
    ("E3", "e3_spiral_hanging_closed_loop.toml", 30.0, 50.0),
    ("E4", "e4_saddle_hanging_closed_loop.toml", 31.41592653589793, 50.0),
    ("S3", "s3_circle_4seg_tip30_closed_loop.toml", 20.0, 30.0),
    ("E1-online", "e1_circle.toml", 60.0, None),
    ("S3-online", "s3_circle_4seg_tip30_closed_loop.toml", 20.0, None),
)
"""(case, scenario file, simulated seconds, target real-time factor or None).

The ``-online`` cases run the IK and the feedforward inside the loop
(``[ik] online = true``, :mod:`softpcc.loop.online`): same results, bit for bit.
"""


def run(cases=None, repeats: int = 2) -> dict:
    """Run the benchmark; returns a JSON-ready dict.

    Parameters
    ----------
    cases : sequence of str, optional
        Subset of ``CASES`` by name.
    repeats : int
        Timed runs per case (the fastest is reported).
    """
    from softpcc.loop.config import loop_config
    from softpcc.loop import scenario_run
    from softpcc.outputs import progress
    from softpcc.scenario import load_scenario

    root = REPO_ROOT / "scenarios"
    out = {"machine": machine(), "cases": []}
    for name, file, duration, target in CASES:
        if cases and name not in cases:
            continue
        over = {"duration": duration}
        if name.endswith("-online"):
            over["ik.online"] = True
        progress.message(f"bench cosim: {name} ({repeats} timed runs of {duration:g} s)")
        sc = load_scenario(root / file, overrides=over)
        cfg = loop_config(sc)
        scenario_run.run_scenario(sc, None, cfg=dataclasses.replace(cfg, duration=1.0))  # build + warm up
        best = None
        for _ in range(repeats):
            res = scenario_run.run_scenario(sc, None, cfg=cfg)
            if best is None or res.summary["wall_time_s"] < best.summary["wall_time_s"]:
                best = res
        base = scenario_run.run_scenario(sc, None, cfg=dataclasses.replace(cfg, multirate=False))
        s = best.summary
        steps = s["steps"]
        out["cases"].append({
            "case": name, "scenario": file, "sim_time_s": s["sim_time_s"], "steps": steps,
            "wall_time_s": s["wall_time_s"], "realtime_factor": s["realtime_factor"],
            "target_realtime_factor": target,
            "rms_error_m": s["rms_error_m"], "max_error_m": s["max_error_m"],
            "us_per_step": {k: 1e6 * v / steps for k, v in s["time_split_s"].items()},
            "baseline_every_fmu_every_step": {
                "wall_time_s": base.summary["wall_time_s"],
                "realtime_factor": base.summary["realtime_factor"],
                "speedup": base.summary["wall_time_s"] / s["wall_time_s"]},
            "ik_time_s": s["ik_time_s"],
        })
    return out
