"""Benchmark of the sections plant (:mod:`softpcc.model.sections`) against the PCC plant.

``softpcc bench sections --json`` measures, in one process:

* ``doStep_us``: one co-simulation ``doStep`` of the plant FMU at the 4 ms
  communication step (the measurement of :mod:`softpcc.bench.fmu`: bound
  ctypes calls, process CPU time, median of ``repeats`` instances), for the
  sections plant (1 segment, ``sections`` per segment) and the PCC plant as
  the baseline;
* ``realtime_factor``: the E1 closed loop (``scenarios/e1_circle.toml``, all
  four FMUs) with the sections plant in place of the PCC plant, and with the
  PCC plant as the baseline; its tip errors beside;
* ``energy``: the undamped sections plant FMU released from a bent pose with
  unequal sections, 2 s through its own implicit-midpoint step with internal
  steps ``h_max`` = 0.1 ms, 10 us and 5 us, the largest energy change relative to
  the oscillation energy (:func:`energy_drift`).

Targets (issue 11): doStep <= 100 us for 1 segment, n = 5; E1 on it >= 20x
real time; energy conserved to 1e-6 relative over 2 s (tight integrator).
"""

from __future__ import annotations

import dataclasses
import math
import tempfile
from pathlib import Path

import numpy as np

from softpcc.bench import machine

TARGETS = {"doStep_us": 100.0, "realtime_factor": 20.0, "energy_rel": 1e-6}


def _fmus(robot, sections: int, out: Path, fmi_version: int) -> dict:
    """The loop's four FMUs with the sections plant in place of the PCC plant."""
    from softpcc.fmi.build import build_plant_fmu
    from softpcc.loop.fmus import fmus_for
    from softpcc.model.sections import sections_plant_model

    fm = dict(fmus_for(robot, out, fmi_version))
    pcc = fm["plant"]
    fm["plant"] = build_plant_fmu(sections_plant_model(robot, sections), out, fmi_version)
    return {"sections": fm, "pcc": {**fm, "plant": pcc}}


def _do_step(paths: dict, robot, calls: int, repeats: int) -> dict:
    from softpcc.bench.fmu import _bench_cs, _plant_start

    out = {}
    for key, fm in paths.items():
        out[key] = _bench_cs(fm["plant"], _plant_start(robot), calls, repeats, 0.004,
                             max(200, calls // 4))
    out["ratio_sections_to_pcc"] = out["sections"]["doStep_us"] / out["pcc"]["doStep_us"]
    return out


def _closed_loop(paths: dict, duration: float, repeats: int) -> dict:
    from softpcc.loop.config import loop_config
    from softpcc.loop import scenario_run
    from softpcc.paths import REPO_ROOT
    from softpcc.scenario import load_scenario

    sc = load_scenario(REPO_ROOT / "scenarios" / "e1_circle.toml", overrides={"duration": duration})
    cfg = loop_config(sc)
    out = {}
    for key, fm in paths.items():
        scenario_run.run_scenario(sc, None, fmus=fm, cfg=dataclasses.replace(cfg, duration=0.5))  # warm up
        best = None
        for _ in range(repeats):
            res = scenario_run.run_scenario(sc, None, fmus=fm, cfg=cfg)
            if best is None or res.summary["wall_time_s"] < best.summary["wall_time_s"]:
                best = res
        s = best.summary
        out[key] = {k: s[k] for k in ("sim_time_s", "wall_time_s", "realtime_factor",
                                      "rms_error_m", "max_error_m", "failed")}
    out["ratio_pcc_to_sections_speed"] = (out["pcc"]["realtime_factor"]
                                          / out["sections"]["realtime_factor"])
    return out


def energy_drift(fmu: Path, sections: int = 5, duration: float = 2.0, h_max: float = 1e-5,
                 equal: bool = False) -> float:
    """Largest ``|E(t) - E(0)| / (E(0) - E_rest)`` of the undamped 1-segment sections plant FMU.

    Released at rest from 2 % strain and a (20, -10) deg bending vector
    (scaled 0.6 .. 1.4 from the first to the last section unless ``equal``),
    ``u = 0``, through the FMU's co-simulation step (implicit midpoint) with
    internal steps of ``h_max``, read every 5 ms; the energy is the model's
    (:meth:`~softpcc.model.dynamics.Dynamics.total_energy`).
    """
    from softpcc.fmi.instance import Instance
    from softpcc.model import dynamics as dy
    from softpcc.model import names as names_mod
    from softpcc.model import sections as sx
    from softpcc.model.robot import make_robot

    robot = make_robot(1)
    d = sx.sections_dynamics(robot, sections)
    p = d.p0.copy()
    for nm in ("damping_strain", "damping_curvature"):
        p[dy.param_index(robot, f"seg1.{nm}")] = 0.0
    L0 = robot.segments[0].L0
    vals = np.array([[0.02, math.radians(20) / L0, math.radians(-10) / L0]] * sections)
    if not equal:
        vals *= np.linspace(0.6, 1.4, sections)[:, None]
    q0 = sx.section_coordinates(robot, sections, vals[None])
    names = names_mod.state_names(robot, sections)
    start = {**dict(zip(names, np.concatenate([q0, np.zeros(d.n)]))), "h_max": h_max,
             "seg1.damping_strain": 0.0, "seg1.damping_curvature": 0.0}
    inst = Instance(fmu, "energy", "cs", start)
    try:
        sig = inst.signals(["q." + s for s in names])
        X = [inst.read(sig).copy()]
        for k in range(int(round(duration / 0.005))):
            inst.do_step(k * 0.005, 0.005)
            X.append(inst.read(sig).copy())
    finally:
        inst.free()
    E = np.array([d.total_energy(x[:d.n], x[d.n:], p) for x in X])
    E_rest = d.potential_energy(d.equilibrium(np.zeros(d.nu), p), p)
    return float(np.abs(E - E[0]).max() / (E[0] - E_rest))


def run(sections: int = 5, calls: int = 2000, repeats: int = 3, duration: float = 20.0,
        fmi_version: int = 2, out_dir=None) -> dict:
    """Run the benchmark (module docstring); returns a JSON-ready dict.

    Parameters
    ----------
    sections : int
        Sections per segment of the plant under test.
    calls, repeats : int
        doStep calls per repeat, and repeats (doStep: median; loop: fastest run).
    duration : float
        Simulated seconds of each E1 run [s].
    fmi_version : {2, 3}
    out_dir : path, optional
        Where the FMUs are built (default a temporary folder; the build cache
        makes repeated runs cheap, the first build of the 5-section plant
        takes a few minutes of gcc).
    """
    from softpcc.model.robot import make_robot

    robot = make_robot(1)
    with tempfile.TemporaryDirectory(prefix="softpcc_bench_sections_") as tmp:
        out = Path(out_dir) if out_dir else Path(tmp)
        paths = _fmus(robot, sections, out, fmi_version)
        res = {"machine": machine(), "sections": sections, "fmi_version": fmi_version,
               "targets": TARGETS,
               "doStep": _do_step(paths, robot, calls, repeats),
               "e1_closed_loop": _closed_loop(paths, duration, repeats),
               "energy": {f"h_max_{h:g}": energy_drift(paths["sections"]["plant"], sections, h_max=h)
                          for h in (1e-4, 1e-5, 5e-6)}}
    res["targets_met"] = {
        "doStep_le_100us": res["doStep"]["sections"]["doStep_us"] <= TARGETS["doStep_us"],
        "e1_realtime_factor_ge_20": (res["e1_closed_loop"]["sections"]["realtime_factor"]
                                     >= TARGETS["realtime_factor"]),
        "energy_le_1e-6": min(res["energy"].values()) <= TARGETS["energy_rel"]}
    return res
