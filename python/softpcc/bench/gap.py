"""Benchmark: closing the gap on the robot ≠ model plant (``softpcc bench gap``).

Robot ≠ model as in README's closed-loop table (``ROBOT_NE_MODEL``): the sections
plant (5 per segment), a seeded uniform ±20 % draw (seed 1) of mass, stiffness, damping,
bellow area and offset, regulators 20 ms slower than the controller assumes, default
sensor noise.  Per case:

* identification (E1's robot): the experiment played on that plant, the PCC model
  identified from it; held-out sets (another experiment) predicted by the nominal and
  the identified model;
* E1 with the nominal model, with learning, and with the identified model + learning;
* E3, E4 with learning.
"""

from __future__ import annotations

import dataclasses
import tempfile
from pathlib import Path

import numpy as np

from softpcc.bench import machine
from softpcc.paths import REPO_ROOT
from softpcc.scenario.plant import ROBOT_NE_MODEL



def _last_periods(res, period, n=5):
    win = res.t >= res.t[-1] - n * period
    return float(np.sqrt(np.mean(res["err"][win] ** 2)))


def identified_e1(tmp: Path) -> dict:
    """Identify E1's robot on the robot ≠ model plant; held-out prediction; the robot file."""
    from softpcc.design import identify as idf
    from softpcc.loop.master import run_scenario
    from softpcc.model import dynamics as dm
    from softpcc.scenario import load_scenario

    out = {}
    for tag, off in (("fit", 0), ("held", 40)):
        ex = idf.write_experiment(REPO_ROOT / "scenarios" / "e1_circle.toml", tmp / f"exp_{tag}",
                                  offset=off)
        sc = load_scenario(ex["scenario"], overrides=ROBOT_NE_MODEL)
        run_scenario(sc, tmp / f"data_{tag}")
        out[tag] = (ex["scenario"], tmp / f"data_{tag}" / "results.csv")
    res = idf.identify(out["fit"][0], out["fit"][1], tmp / "id")
    robot = load_scenario(out["held"][0]).robot()
    hd = idf.read_data(out["held"][1], robot)
    sets = idf.settled_sets(hd)
    e_nom = idf.static_prediction(robot, sets, True)
    e_id = idf.static_prediction(robot, sets, True, dm.param_values(res.robot))
    rn, ri = float(np.sqrt(np.mean(e_nom ** 2))), float(np.sqrt(np.mean(e_id ** 2)))
    return {"robot_file": str(tmp / "id" / "robot.toml"), "regulator": res.regulator_keys,
            "statics": res.summary["statics"], "damping": res.summary["damping"],
            "held_out": {"sets": len(sets), "nominal_rms_m": rn, "identified_rms_m": ri,
                         "improvement": rn / ri}}


def run(trials: int = 10) -> dict:
    """Run the benchmark; returns a JSON-ready dict."""
    from softpcc.design.learn import learn
    from softpcc.loop.config import loop_config
    from softpcc.loop.master import run_scenario
    from softpcc.model import dynamics as dm
    from softpcc.scenario import load_scenario
    from softpcc.scenario.parse import scenario_from_dict

    out = {"machine": machine(), "robot_ne_model": ROBOT_NE_MODEL, "trials": trials}
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        ident = identified_e1(d)
        out["identification"] = ident
        e1 = REPO_ROOT / "scenarios" / "e1_circle.toml"
        sc = load_scenario(e1, overrides=ROBOT_NE_MODEL)
        cfg = loop_config(sc)
        period = 2 * np.pi / 6
        plain = run_scenario(sc, cfg=cfg)
        lr = learn(sc, None, trials=trials, cfg=cfg)
        last = run_scenario(sc, cfg=dataclasses.replace(cfg, feedforward_correction=lr.correction))
        # the identified model in the controller, the same plant (absolute parameters)
        data = dict(sc.raw)
        data.pop("robot")
        data["robot_file"] = ident["robot_file"]
        data.setdefault("regulator", {})
        data["regulator"] = dict(data["regulator"], delay=ident["regulator"]["delay"],
                                 tau=ident["regulator"]["tau"])
        data = {k: v for k, v in data.items() if k != "plant"}
        sc_id = scenario_from_dict(data, file=str(e1), base_dir=e1.parent, path=e1)
        cfg_id = loop_config(sc_id)
        nominal = dict(zip([v.name for v in dm.param_vars(sc.robot())], dm.param_values(sc.robot())))
        cfg_id = dataclasses.replace(cfg_id, plant_parameters={**nominal, **cfg.plant_parameters},
                                     plant_model=cfg.plant_model, plant_sections=cfg.plant_sections,
                                     regulator=dict(cfg.regulator), regulator_gain=cfg.regulator_gain)
        id_plain = run_scenario(sc_id, cfg=cfg_id)
        lr_id = learn(sc_id, None, trials=trials, cfg=cfg_id)
        id_last = run_scenario(sc_id, cfg=dataclasses.replace(cfg_id, feedforward_correction=lr_id.correction))
        out["E1"] = {
            "nominal_model": {"rms_m": plain.summary["rms_error_m"], "last5_m": _last_periods(plain, period)},
            "nominal_model_learning": {"per_trial_m": lr.summary["rms_error_m_per_trial"],
                                       "last5_m": _last_periods(last, period),
                                       "rejected": lr.summary["rejected_trials"]},
            "identified_model": {"rms_m": id_plain.summary["rms_error_m"],
                                 "last5_m": _last_periods(id_plain, period)},
            "identified_model_learning": {"per_trial_m": lr_id.summary["rms_error_m_per_trial"],
                                          "last5_m": _last_periods(id_last, period),
                                          "rejected": lr_id.summary["rejected_trials"],
                                          "learning": lr_id.summary["learning"]}}
        for name, file in (("E3", "e3_spiral_hanging_closed_loop.toml"),
                           ("E4", "e4_saddle_hanging_closed_loop.toml")):
            s2 = load_scenario(REPO_ROOT / "scenarios" / file, overrides=ROBOT_NE_MODEL)
            r = learn(s2, None, trials=trials, cfg=loop_config(s2))
            out[name] = {"per_trial_m": r.summary["rms_error_m_per_trial"],
                         "rejected": r.summary["rejected_trials"], "learning": r.summary["learning"]}
    return out
