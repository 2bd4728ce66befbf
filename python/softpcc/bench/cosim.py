"""Benchmark of the closed loop: real-time factors and where every microsecond goes.

``softpcc bench cosim --json`` (or ``benchmarks/bench_cosim.py``) runs the
paper's experiments as full co-simulations (all four FMUs, the compiled controller
and estimator) and reports, per case:

* the real-time factor of the compiled loop (:mod:`softpcc.loop.compiled`, the default
  master) and of the Python master (:func:`softpcc.loop.master._run_loop`), runs of the
  two alternating in this process (best of ``repeats`` each), for the whole
  ``simulate`` (``realtime_factor``: FMU reset, feedforward found, steps, result) and for
  the steps alone (``loop_realtime_factor``); the whole ``simulate`` of a reference's
  first run, which computes its feedforward (``realtime_factor_feedforward_computed``,
  compiled, best of ``repeats``);
* where a step's time goes: the Python master's split (FMU get, loop inputs,
  estimator + controller, recording, FMU set + doStep, overhead), and the C driver's
  profile, every FMU call on its own (``us_per_step_profile``; a separate run that
  reads the clock around every part, whose cost ``clock_read_us`` each read adds);
* the baseline of the multi-rate stepping: the same run with every FMU stepped every
  period (``multirate=False``).

Once, before the cases (E1): what a crossing from Python into C costs (a bound FMU call
with nothing to read, the loop step's native call, an empty ctypes call), and where a
run's set-up goes (``setup``): loading and instantiating the four FMUs against
resetting them (:class:`softpcc.fmi.instance.InstancePool`), the IK reference solved
against found (:func:`softpcc.loop.reference.solved_trajectory`), the filter's set-up,
the feedforward computed against found.  FMUs and compiled functions are built before
timing.
"""

from __future__ import annotations

import dataclasses
import time

from softpcc.paths import REPO_ROOT
from softpcc.bench import machine

CASES = (
    ("E1", "e1_circle.toml", 60.0, 500.0),
    ("E3", "e3_spiral_hanging_closed_loop.toml", 30.0, 50.0),
    ("E4", "e4_saddle_hanging_closed_loop.toml", 31.41592653589793, 50.0),
    ("S3", "s3_circle_4seg_tip30_closed_loop.toml", 20.0, 30.0),
    ("E1-online", "e1_circle.toml", 60.0, None),
    ("S3-online", "s3_circle_4seg_tip30_closed_loop.toml", 20.0, None),
)
"""(case, scenario file, simulated seconds, target real-time factor or None).

The ``-online`` cases run the IK and the feedforward inside the loop
(``[ik] online = true``, :mod:`softpcc.loop.online`): same results, bit for bit; the
compiled loop does not run them (the Python master does, ``master_fallback``).
"""


def _best_of(runs, key="wall_time_s"):
    return min(runs, key=lambda r: r.summary[key])


def _per_step(split: dict, steps: int) -> dict:
    return {k: 1e6 * v / steps for k, v in split.items() if isinstance(v, float)}


def _timed_calls(fn, n: int = 20000) -> float:
    """Seconds per call of ``fn`` (best of 3 batches of ``n``)."""
    best = float("inf")
    for _ in range(3):
        t = time.perf_counter()
        for _ in range(n):
            fn()
        best = min(best, (time.perf_counter() - t) / n)
    return best


def crossings(robot, ref, cfg, fm) -> dict:
    """What one crossing from Python into C costs [µs], on this run's FMUs and loop step."""
    import ctypes

    from softpcc.fmi.instance import Instance
    from softpcc.loop import compiled
    from softpcc.loop.step import loop_step_function
    from softpcc.model import dynamics as dyn_mod
    from softpcc.native import NativeFunction

    plant = Instance(fm["plant"], "plant")
    try:
        empty = plant.bind_read(plant.signals([]))
        y = plant.signals([v.name for v in plant.md.modelVariables if v.causality == "output"])
        read_all = plant.bind_read(y)
        step = plant.bind_step()
        t = [0.0]

        def do_step():
            step(t[0], cfg.step)
            t[0] += cfg.step
        out = {"fmu_call_nothing_to_do_us": 1e6 * _timed_calls(empty),
               "fmu_get_all_outputs_us": 1e6 * _timed_calls(read_all),
               "fmu_doStep_from_python_us": 1e6 * _timed_calls(do_step, 5000)}
    finally:
        plant.free()
    dyn = dyn_mod.dynamics(robot)
    f = NativeFunction(loop_step_function(robot, dyn))
    out["loop_step_native_call_us"] = 1e6 * _timed_calls(f.run)
    libc = ctypes.CDLL(None)
    nothing = libc.getpid
    out["empty_ctypes_call_us"] = 1e6 * _timed_calls(nothing)
    out["clock_read_in_c_us"] = 1e6 * compiled.clock_cost()
    return out


def setup_split(sc, cfg, fm, repeats: int = 5) -> dict:
    """Where a run's set-up goes [s] (best of ``repeats``): fresh against reused."""
    from softpcc.fmi.instance import POOL, Instance
    from softpcc.loop import master, reference as ref_mod, scenario_run
    from softpcc.loop.control import _compute_feedforward, feedforward_pressures
    from softpcc.model import dynamics as dyn_mod

    robot = sc.robot()
    dyn = dyn_mod.dynamics(robot)
    out = {}

    def best(fn):
        times = []
        for _ in range(repeats):
            t = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t)
        return min(times)

    def fresh_fmus():
        for role in ("plant", "regulator", "imu", "camera"):
            Instance(fm[role], role).free()

    def reused_fmus():
        insts = [POOL.acquire(fm[r], r) for r in ("plant", "regulator", "imu", "camera")]
        for i in insts:
            POOL.release(i)

    reused_fmus()
    out["fmus_instantiated_s"] = best(fresh_fmus)
    out["fmus_reset_s"] = best(reused_fmus)

    def ik_fresh():
        ref_mod._SOLVED = None
        scenario_run.scenario_reference(sc, cfg)
    out["ik_reference_solved_s"] = best(ik_fresh)
    out["ik_reference_found_s"] = best(lambda: scenario_run.scenario_reference(sc, cfg))
    ref = scenario_run.scenario_reference(sc, cfg)
    out["filter_setup_s"] = best(lambda: master.filter_setup(robot, cfg, ref.q[0]))
    out["feedforward_s"] = best(lambda: _compute_feedforward(
        robot, dyn, cfg.controller, ref.q, ref.qd, ref.qdd, cfg.step, dyn.p0))
    feedforward_pressures(robot, dyn, cfg.controller, ref.q, ref.qd, ref.qdd, cfg.step, dyn.p0)
    out["feedforward_found_s"] = best(lambda: feedforward_pressures(
        robot, dyn, cfg.controller, ref.q, ref.qd, ref.qdd, cfg.step, dyn.p0))
    return out


def run(cases=None, repeats: int = 2) -> dict:
    """Run the benchmark; returns a JSON-ready dict.

    Parameters
    ----------
    cases : sequence of str, optional
        Subset of ``CASES`` by name.
    repeats : int
        Timed runs per case and master, alternating (the fastest is reported).
    """
    from softpcc.loop.config import loop_config
    from softpcc.loop import control, master, scenario_run
    from softpcc.loop.fmus import fmus_for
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
        progress.message(f"bench cosim: {name} ({repeats} timed runs of {duration:g} s a master)")
        sc = load_scenario(root / file, overrides=over)
        cfg = loop_config(sc)
        robot = sc.robot()
        scenario_run.run_scenario(sc, None, cfg=dataclasses.replace(cfg, duration=1.0))  # build + warm up
        fm = fmus_for(robot, fmi_version=cfg.fmi_version)
        if "crossings_us" not in out:
            ref0 = scenario_run.scenario_reference(sc, cfg)
            out["crossings_us"] = crossings(robot, ref0, cfg, fm)
            out["setup_s"] = {"case": name, **setup_split(sc, cfg, fm)}
        ref = scenario_run._reference(sc, cfg)
        runs = {"compiled": [], "python": []}
        for _ in range(repeats):
            for m in ("python", "auto"):
                if name.endswith("-online"):
                    ref = scenario_run._reference(sc, cfg)  # an online reference runs once
                res = master.simulate(robot, ref, cfg, fm, master=m)
                runs["compiled" if m == "auto" else "python"].append(res)
        best, py = _best_of(runs["compiled"]), _best_of(runs["python"])
        # the first run of a reference computes its feedforward (later runs find it)
        first = []
        for _ in range(repeats if not name.endswith("-online") else 0):
            control._FF_CACHE.clear()
            first.append(master.simulate(robot, ref, cfg, fm, master="auto"))
        if name.endswith("-online"):
            ref = scenario_run._reference(sc, cfg)
        prof = master.simulate(robot, ref, cfg, fm, profile=True)
        if name.endswith("-online"):
            ref = scenario_run._reference(sc, cfg)
        base = master.simulate(robot, ref, dataclasses.replace(cfg, multirate=False), fm)
        s, sp = best.summary, py.summary
        steps = s["steps"]
        row = {
            "case": name, "scenario": file, "sim_time_s": s["sim_time_s"], "steps": steps,
            "master": s["master"], "master_fallback": s["master_fallback"],
            "wall_time_s": s["wall_time_s"], "realtime_factor": s["realtime_factor"],
            "loop_realtime_factor": s["loop_realtime_factor"],
            "cpu_realtime_factor": s["cpu_realtime_factor"],
            "realtime_factor_feedforward_computed": (
                _best_of(first).summary["realtime_factor"] if first else None),
            "target_realtime_factor": target,
            "rms_error_m": s["rms_error_m"], "max_error_m": s["max_error_m"],
            "us_per_step": _per_step(s["time_split_s"], steps),
            "setup_split_s": s["setup_split_s"],
            "python_master": {"realtime_factor": sp["realtime_factor"],
                              "cpu_realtime_factor": sp["cpu_realtime_factor"],
                              "loop_realtime_factor": sp["loop_realtime_factor"],
                              "us_per_step": _per_step(sp["time_split_s"], steps)},
            "speedup_over_python_master": sp["wall_time_s"] / s["wall_time_s"],
            "loop_speedup_over_python_master": sp["loop_wall_time_s"] / s["loop_wall_time_s"],
            "baseline_every_fmu_every_step": {
                "wall_time_s": base.summary["wall_time_s"],
                "realtime_factor": base.summary["realtime_factor"],
                "speedup": base.summary["wall_time_s"] / s["wall_time_s"]},
        }
        tp = prof.summary["time_split_s"]
        if "compiled_profile" in tp:
            row["us_per_step_profile"] = _per_step(tp["compiled_profile"], steps)
            row["us_per_step_profile"]["steps_total"] = 1e6 * tp["compiled_steps"] / steps
            row["sensor_steps"] = tp["compiled_calls"]
        out["cases"].append(row)
    return out
