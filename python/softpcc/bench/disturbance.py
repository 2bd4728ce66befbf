"""Benchmark: disturbances where feedback decides (``softpcc bench disturbance``).

Cases (``--cases``): E1 (one segment, the circle) and E3 (two hanging
segments, the spiral), each with a payload picked up at the tip (+50 % of a
segment's mass), a push on the tip (0.05 N along x for 0.5 s) and a bellow
that leaks (bellow 1 delivers 70 %), all at t = 5 s and applied by the plant
FMU (``[disturbance]``).  Per case, four controllers, each co-simulated once:

* ``scenario``: the scenario's gains (the paper's), no outer loop;
* ``tuned``: the joint loop's gains of ``softpcc tune`` on that scenario
  (:func:`softpcc.design.tuning.tune_scenario`, performance design,
  co-simulated refinement; computed here, or ``gains`` given);
* ``scenario+dob``: the scenario's gains with the disturbance observer, its bandwidth
  chosen in co-simulation by :func:`softpcc.design.tuning.dob.design_dob` (the best RMS
  after the event with the nominal tracking within 10 %, else the best nominal);
  ``scenario+dob(true state)``: the same fed the plant's state (a perfect estimate);
  ``scenario+dob(model estimate)``: the same on the Kalman filter that predicts with the
  robot's dynamics (``[estimator] prediction = "model"``), and ``scenario(model
  estimate)`` that filter alone;
* ``scenario+task`` and ``tuned+task``: the same with the task-space outer
  loop, its integral gain designed by python-control for that joint loop
  (:func:`softpcc.design.tuning.linear.design_task_space`: phase margin
  >= 45 deg, gain margin >= 6 dB with the camera's latency and frame hold).

Figures per run: the RMS tip error over the 2 s after the event, the time
after the event from which the error stays below 0.2 mm, and the nominal
tracking (RMS from the end of the lead-in to the event: the same run before
its disturbance).  ``out``: a figure per case (error against time around the
event), ``disturbance_<case>.png``.
"""

from __future__ import annotations

import dataclasses
import math
import tempfile
from pathlib import Path

import numpy as np

from softpcc.bench import machine
from softpcc.design.tuning.dob import BAND, WINDOW, response_metrics  # noqa: F401 (users')
from softpcc.errors import SoftPCCError
from softpcc.paths import REPO_ROOT

PUSH = {"disturbance.payload_mass": 0.0, "disturbance.push_force": [0.05, 0.0, 0.0],
        "disturbance.push_t": 5.0, "disturbance.push_duration": 0.5}
LEAK = {"disturbance.payload_mass": 0.0, "disturbance.leak_bellow": 1,
        "disturbance.leak_gain": 0.7, "disturbance.leak_t": 5.0}
CASES = {"E1_payload": ("e1_payload.toml", {}), "E1_push": ("e1_push.toml", {}),
         "E1_leak": ("e1_leak.toml", {}), "E3_payload": ("e3_payload.toml", {}),
         "E3_push": ("e3_payload.toml", PUSH), "E3_leak": ("e3_payload.toml", LEAK)}


def design_dob(sc, cfg):
    """The observer's bandwidth for this case (:func:`softpcc.design.tuning.dob.design_dob`)."""
    from softpcc.design.tuning.dob import design_dob as design

    return design(sc, cfg=cfg)


def task_design(sc, cfg, kp, kv) -> dict:
    """The outer loop's integral gain for a joint loop ``kp, kv`` (python-control)."""
    from softpcc.design.tuning.linear import (Spec, azimuth_rates, design_task_space,
                                             loop_model_of, scenario_operating_points,
                                             tip_jacobians)

    lm = loop_model_of(cfg)
    ops = scenario_operating_points(sc, 5, cfg)[1:]  # the first is the start, before the path
    cam = sc.sensors.camera
    d = design_task_space(ops, lm, kp, kv, tip_jacobians(sc.robot(), ops, sc.ik.model),
                          cam.latency, cam.rate_hz,
                          Spec(pm_min_deg=sc.tuning.pm_min_deg, gm_min_db=sc.tuning.gm_min_db),
                          azimuth_rates=azimuth_rates(sc, ops))
    out = d.to_dict()
    out.pop("scanned")
    return out





def _run(sc, cfg, kp, kv, task=(0.0, 0.0), dob=0.0, estimator=None, prediction=None):
    from softpcc.loop.scenario_run import run_scenario

    c = dataclasses.replace(cfg, task_space=tuple(task), dob_bandwidth=float(dob),
                            estimator=estimator or cfg.estimator,
                            prediction=prediction or cfg.prediction,
                            controller=dataclasses.replace(
        cfg.controller, kp=np.broadcast_to(np.asarray(kp, float), cfg.controller.kp.shape).copy(),
        kv=np.broadcast_to(np.asarray(kv, float), cfg.controller.kv.shape).copy()))
    return run_scenario(sc, cfg=c)


def _tuned_gains(sc) -> tuple[np.ndarray, np.ndarray]:
    from softpcc.design.tuning import tune_scenario

    with tempfile.TemporaryDirectory() as tmp:
        r = tune_scenario(sc, tmp, quiet=True, cosim=False)
    return np.asarray(r.kp, float), np.asarray(r.kv, float)


def run_case(name: str, gains=None, out: Path | None = None, tuned: bool = True) -> dict:
    """One case: the controllers, their metrics and (``out``) the figure.

    The scenario's gains alone, with the outer loop (``+task``), with the disturbance
    observer (``+dob``: on the Kalman estimate; ``+dob(true state)``: fed the plant's
    state, what the observer does with a perfect estimate); ``tuned`` adds ``tune``'s
    gains with and without the outer loop (minutes a case, unless ``gains`` are given).
    """
    from softpcc.loop.config import loop_config
    from softpcc.scenario import load_scenario

    file, overrides = CASES[name]
    sc = load_scenario(REPO_ROOT / "scenarios" / file, overrides)
    (kind, t_event), = sc.disturbance.events
    cfg = loop_config(sc)
    kp0, kv0 = cfg.controller.kp, cfg.controller.kv
    sets = [("scenario", (kp0, kv0))]
    if tuned:
        sets.append(("tuned", gains if gains is not None else _tuned_gains(sc)))
    t_start = sc.simulation.lead_in + sc.regulator.delay
    rows, curves = {}, {}
    for lab, est, pred in (("scenario+dob", None, None),
                           ("scenario+dob(true state)", "true", None),
                           ("scenario(model estimate)", None, "model"),
                           ("scenario+dob(model estimate)", None, "model")):
        c = dataclasses.replace(cfg, estimator=est or cfg.estimator,
                                prediction=pred or cfg.prediction)
        design = design_dob(sc, cfg=c) if "+dob" in lab else None
        w = design.bandwidth if design is not None else 0.0
        res = _run(sc, cfg, kp0, kv0, dob=w, estimator=est, prediction=pred)
        m = response_metrics(res.t, res["err"], t_event, t_start)
        rows[lab] = {**m, "failed": res.summary.get("failed"), "kp": np.asarray(kp0).tolist(),
                     "kv": np.asarray(kv0).tolist(), "task_ki": 0.0,
                     "dob_bandwidth": w, "estimator": est or cfg.estimator,
                     "prediction": pred or cfg.prediction}
        if design is not None:
            rows[lab]["dob_design"] = design.to_dict()
        curves[lab] = (res.t, res["err"])
    for label, (kp, kv) in sets:
        design = task_design(sc, cfg, kp, kv)
        for task in (False, True):
            lab = label + ("+task" if task else "")
            res = _run(sc, cfg, kp, kv, (0.0, design["ki"]) if task else (0.0, 0.0))
            failed = res.summary.get("failed")
            m = response_metrics(res.t, res["err"], t_event, t_start)
            rows[lab] = {**m, "failed": failed, "kp": np.asarray(kp).tolist(),
                         "kv": np.asarray(kv).tolist(),
                         "task_ki": design["ki"] if task else 0.0}
            if task:
                rows[lab]["task_design"] = design
            curves[lab] = (res.t, res["err"])
    base = rows["scenario"]
    for lab, r in rows.items():
        r["improvement_after"] = 1.0 - r["rms_after_m"] / base["rms_after_m"]
        r["nominal_ratio"] = r["nominal_rms_m"] / base["nominal_rms_m"]
    result = {"case": name, "scenario": str(file), "overrides": overrides, "event": kind,
              "t_event": t_event, "runs": rows}
    if out is not None:
        result["figure"] = str(_figure(name, sc, t_event, curves, rows, Path(out)))
    return result


def _figure(name, sc, t_event, curves, rows, out: Path) -> Path:
    from matplotlib.figure import Figure

    from softpcc.outputs.results import save_figure

    fig = Figure(figsize=(9, 6.4), layout="constrained")
    ax = fig.subplots()
    styles = {"scenario": ("C0", "-"), "tuned": ("C1", "-"), "scenario+task": ("C0", "--"),
              "tuned+task": ("C1", "--"), "scenario+dob": ("C2", "-"),
              "scenario+dob(true state)": ("C3", "-."), "scenario(model estimate)": ("C4", ":"),
              "scenario+dob(model estimate)": ("C5", "-")}
    same = "tuned" in rows and (rows["tuned"]["kp"] == rows["scenario"]["kp"]
                                and rows["tuned"]["kv"] == rows["scenario"]["kv"])
    for lab, (t, e) in curves.items():
        if same and lab.startswith("tuned"):
            continue  # the same runs as the scenario's (tune kept its gains): said in the title
        win = (t >= t_event - 1.0) & (t <= t_event + 3.0)
        r = rows[lab]
        settle = "not by the end" if r["settle_s"] is None else f"from {r['settle_s']:.2f} s on"
        c, ls = styles[lab]
        failed = ", FAILED" if r.get("failed") else ""
        w = f" ({r['dob_bandwidth']:g} rad/s)" if r.get("dob_bandwidth") else ""
        ax.plot(t[win] - t_event, 1e3 * e[win], color=c, ls=ls, lw=1.1,
                label=f"{lab}{w}: RMS over 2 s {1e3 * r['rms_after_m']:.3g} mm, "
                      f"< 0.2 mm {settle}{failed}")
    ax.axvline(0, color="k", lw=0.6)
    ax.axvspan(0, WINDOW, color="0.92", zorder=0, label="the 2 s after the event (RMS window)")
    ax.axhline(1e3 * BAND, color="C3", lw=0.8, ls=":", label="0.2 mm")
    ax.set_yscale("log")
    ax.set_xlabel("t − t_event [s]")
    ax.set_ylabel("tip error ‖x − x_d‖ [mm]")
    file, overrides = CASES[name]
    robot = f"{sc.robot_spec.segments} segment(s), base {sc.robot_spec.base}"
    ax.set_title(f"{name.split('_')[0]}: {name.split('_')[1]} at t = {t_event:g} s — {robot} "
                 f"({file}{' + overrides' if overrides else ''})"
                 + ("\ntune kept the scenario's gains: 'tuned' = 'scenario'" if same else ""),
                 fontsize=10)
    ax.grid(True, which="both", lw=0.3)
    fig.legend(*ax.get_legend_handles_labels(), fontsize=8, loc="outside lower center", ncol=1,
               frameon=False)
    path = out / f"disturbance_{name}.png"
    out.mkdir(parents=True, exist_ok=True)
    save_figure(fig, path, dpi=110)
    return path


def redraw(result: dict, out) -> list[Path]:
    """The figures of a finished :func:`run` again (its controllers re-run, same seeds)."""
    from softpcc.loop.config import loop_config
    from softpcc.scenario import load_scenario

    paths = []
    for case in result["cases"]:
        name = case["case"]
        file, overrides = CASES[name]
        sc = load_scenario(REPO_ROOT / "scenarios" / file, overrides)
        cfg = loop_config(sc)
        curves = {}
        for lab, r in case["runs"].items():
            est = "true" if r.get("estimator") == "true" else None
            res = _run(sc, cfg, r["kp"], r["kv"], (0.0, r["task_ki"]), r.get("dob_bandwidth", 0.0),
                       est, r.get("prediction"))
            curves[lab] = (res.t, res["err"])
        paths.append(_figure(name, sc, case["t_event"], curves, case["runs"], Path(out)))
    return paths


def run(cases=None, out: str | None = None, tuned_from: str | None = None,
        without_tune: bool = False) -> dict:
    """All cases (``cases``: a subset of :data:`CASES`); figures into ``out`` if given.

    ``tuned_from``: the JSON of an earlier run whose "tuned" gains are used instead of
    running ``tune`` again (it is deterministic: the same gains, 2-5 min a case saved).
    ``without_tune``: the scenario's gains' variants only (seconds a case).
    """
    names = list(cases) if cases else list(CASES)
    bad = [c for c in names if c not in CASES]
    if bad:
        raise SoftPCCError(f"bench disturbance: unknown case(s) {', '.join(bad)}; "
                           f"known: {', '.join(CASES)}")
    from softpcc.outputs import progress

    earlier = {}
    if tuned_from:
        import json

        for c in json.loads(Path(tuned_from).read_text())["cases"]:
            r = c["runs"]["tuned"]
            earlier[c["case"]] = (np.asarray(r["kp"], float), np.asarray(r["kv"], float))
    results = []
    for name in names:
        with progress.step(f"bench disturbance: {name}"):
            results.append(run_case(name, gains=earlier.get(name), out=Path(out) if out else None,
                                    tuned=not without_tune))
    return {"machine": machine(), "cases": results}
