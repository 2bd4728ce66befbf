"""Benchmark: closing the gap on the robot ≠ model plant (``softpcc bench gap``).

Robot ≠ model as in README's closed-loop table (``ROBOT_NE_MODEL``): the sections
plant (5 per segment), a seeded uniform ±20 % draw (seed 1) of mass, stiffness, damping,
bellow area and offset, regulators 20 ms slower than the controller assumes, default
sensor noise.  The workflow of README, per case (``--cases E1,E3,E4,tune``):

* **data -> identify**: the scenario's identification experiment
  (:func:`softpcc.design.identify.experiment.write_experiment`) played on that plant, the PCC
  model and the regulators identified from it; held-out sets (another experiment)
  predicted by the nominal and the identified model;
* **learn -> run** (E1, E3, E4): the scenario with the nominal model, with the
  identified model, and with the identified model and ``trials`` trials of learning
  whose filter is designed for the identification's covariance
  (:func:`softpcc.design.learn.uncertainty_from_identification`); E1 also with
  learning on the nominal model (the +-20 % design);
* **tune** (E1; ``tune_E3``, ``tune_E4`` the same for those): the paper's gains against
  gains tuned by ``softpcc tune`` on the identified model, co-simulated on the robot ≠
  model plant with the identified model in the controller, same seeds (:func:`tune_case`;
  it reuses the identification of its scenario's case when both run in one call).
"""

from __future__ import annotations

import dataclasses
import tempfile
from pathlib import Path

import numpy as np

from softpcc.bench import machine
from softpcc.errors import SoftPCCError
from softpcc.paths import REPO_ROOT
from softpcc.scenario.plant import ROBOT_NE_MODEL

CASES = ("E1", "E3", "E4", "tune", "tune_E3", "tune_E4")
FILES = {"E1": "e1_circle.toml", "E3": "e3_spiral_hanging_closed_loop.toml",
         "E4": "e4_saddle_hanging_closed_loop.toml"}
PERIODS = {"E1": 2 * np.pi / 6}
"""Reference periods [s] for the last-5-turns figure (E1: the circle's turn; E4 has only two)."""


def _last_periods(res, period, n=5):
    win = res.t >= res.t[-1] - n * period
    return float(np.sqrt(np.mean(res["err"][win] ** 2)))


def identified(file: Path, tmp: Path) -> dict:
    """Identify a scenario's robot on the robot ≠ model plant; held-out prediction.

    Returns ``robot_file``, ``identify_json`` (paths in ``tmp``), the
    ``regulator`` keys, the statics/damping estimates and the held-out RMS
    marker errors of the nominal and the identified model.
    """
    from softpcc.design import identify as idf
    from softpcc.design.identify import data as identify_data, experiment as identify_experiment, fit as identify_fit
    from softpcc.loop.scenario_run import run_scenario
    from softpcc.model import dynamics as dm
    from softpcc.scenario import load_scenario

    out = {}
    for tag, off in (("fit", 0), ("held", 40)):
        ex = identify_experiment.write_experiment(file, tmp / f"exp_{tag}", offset=off)
        sc = load_scenario(ex["scenario"], overrides=ROBOT_NE_MODEL)
        r = run_scenario(sc, tmp / f"data_{tag}")
        if r.summary.get("failed"):
            raise SoftPCCError(f"{file}: identification experiment failed: {r.summary['failed']}")
        out[tag] = (ex["scenario"], tmp / f"data_{tag}" / "results.csv")
    res = idf.identify(out["fit"][0], out["fit"][1], tmp / "id")
    robot = load_scenario(out["held"][0]).robot()
    sets = identify_data.settled_sets(identify_data.read_data(out["held"][1], robot))
    e_nom = identify_fit.static_prediction(robot, sets, True)
    e_id = identify_fit.static_prediction(robot, sets, True, dm.param_values(res.robot))
    rn, ri = float(np.sqrt(np.mean(e_nom ** 2))), float(np.sqrt(np.mean(e_id ** 2)))
    return {"robot_file": str(tmp / "id" / "robot.toml"),
            "identify_json": str(tmp / "id" / "identify.json"), "regulator": res.regulator_keys,
            "statics": res.summary["statics"], "damping": res.summary["damping"],
            "held_out": {"sets": len(sets), "nominal_rms_m": rn, "identified_rms_m": ri,
                         "improvement": rn / ri}}


def identified_scenario(file: Path, ident: dict, overrides: dict | None = None):
    """``(scenario, cfg, fmus)``: the identified model (robot, regulator) in the controller, the same plant.

    The plant is the robot ≠ model plant of the nominal scenario, given to
    the loop as absolute parameters (the controller's robot is now another),
    and its FMUs are the nominal robot's: every parameter is set, so the
    start values baked into an FMU built for the identified robot would
    change nothing but cost a build.
    """
    from softpcc.loop.config import loop_config
    from softpcc.loop.fmus import fmus_for
    from softpcc.model import dynamics as dm
    from softpcc.scenario import load_scenario
    from softpcc.scenario.parse import scenario_from_dict

    sc = load_scenario(file, overrides={**ROBOT_NE_MODEL, **(overrides or {})})
    cfg = loop_config(sc)
    data = {k: v for k, v in dict(sc.raw).items() if k not in ("robot", "plant")}
    data["robot_file"] = ident["robot_file"]
    data["regulator"] = dict(data.get("regulator", {}), delay=ident["regulator"]["delay"],
                             tau=ident["regulator"]["tau"])
    sc_id = scenario_from_dict(data, file=str(file), base_dir=file.parent, path=file)
    nominal = dict(zip([v.name for v in dm.param_vars(sc.robot())], dm.param_values(sc.robot())))
    cfg_id = dataclasses.replace(loop_config(sc_id),
                                 plant_parameters={**nominal, **cfg.plant_parameters},
                                 plant_model=cfg.plant_model, plant_sections=cfg.plant_sections,
                                 regulator=dict(cfg.regulator), regulator_gain=cfg.regulator_gain)
    fm = fmus_for(sc.robot(), fmi_version=cfg.fmi_version, plant_model=cfg.plant_model,
                  sections=cfg.plant_sections)
    return sc_id, cfg_id, fm


def _learning(sc, cfg, trials, period, uncertainty=None, fmus=None) -> dict:
    from softpcc.design.learn import learn
    from softpcc.loop.scenario_run import run_scenario

    lr = learn(sc, None, trials=trials, cfg=cfg, uncertainty=uncertainty, fmus=fmus)
    out = {"per_trial_m": lr.summary["rms_error_m_per_trial"],
           "after_trials_m": lr.summary["rms_error_m_per_trial"][-1],
           "rejected": lr.summary["rejected_trials"], "learning": lr.summary["learning"]}
    if period:
        last = run_scenario(sc, cfg=dataclasses.replace(cfg, feedforward_correction=lr.correction),
                            fmus=fmus)
        out["last5_m"] = _last_periods(last, period)
    return out


def _plain(sc, cfg, period, fmus=None) -> dict:
    from softpcc.loop.scenario_run import run_scenario

    r = run_scenario(sc, cfg=cfg, fmus=fmus)
    out = {"rms_m": r.summary["rms_error_m"]}
    if period:
        out["last5_m"] = _last_periods(r, period)
    return out


def learning_case(name: str, tmp: Path, trials: int) -> dict:
    """One of E1, E3, E4: identify, then run with the nominal / identified model, then learn."""
    from softpcc.loop.config import loop_config
    from softpcc.scenario import load_scenario

    file = REPO_ROOT / "scenarios" / FILES[name]
    period = PERIODS.get(name)
    ident = identified(file, tmp / name)
    sc = load_scenario(file, overrides=ROBOT_NE_MODEL)
    cfg = loop_config(sc)
    sc_id, cfg_id, fm = identified_scenario(file, ident)
    out = {"identification": ident, "nominal_model": _plain(sc, cfg, period),
           "identified_model": _plain(sc_id, cfg_id, period, fm)}
    if name == "E1":
        out["nominal_model_learning"] = _learning(sc, cfg, trials, period)
    out["identified_model_learning"] = _learning(sc_id, cfg_id, trials, period,
                                                 uncertainty=ident["identify_json"], fmus=fm)
    return out


def tune_case(tmp: Path, ident: dict | None = None, name: str = "E1") -> dict:
    """The paper's gains vs gains tuned on the identified model, on the robot ≠ model plant.

    Tuned twice, both on the identified model: with the default design plants
    (+-20 % mass, a1, a4) and with the identification's covariance draws
    (``tune_scenario(..., uncertainty=identify.json)``); each set of gains is
    then co-simulated on the robot ≠ model plant, the identified model in the
    controller, same seeds.
    """
    from softpcc.design.tuning.tune import tune_scenario
    from softpcc.loop.scenario_run import run_scenario

    file = REPO_ROOT / "scenarios" / FILES[name]
    ident = ident or identified(file, tmp / name)
    sc_id, cfg_id, fm = identified_scenario(file, ident)
    period = PERIODS.get(name)
    gains = {"paper": (cfg_id.controller.kp, cfg_id.controller.kv)}
    for label, unc in (("tuned_20_percent", None), ("tuned_identified", ident["identify_json"])):
        res = tune_scenario(sc_id, tmp / f"tune_{name}_{label}", quiet=True, uncertainty=unc)
        gains[label] = (np.asarray(res.kp), np.asarray(res.kv))
    out = {}
    for label, (kp, kv) in gains.items():
        c = dataclasses.replace(cfg_id, controller=dataclasses.replace(cfg_id.controller, kp=kp, kv=kv))
        r = run_scenario(sc_id, cfg=c, fmus=fm)
        out[label] = {"kp": np.asarray(kp).tolist(), "kv": np.asarray(kv).tolist(),
                      "rms_m": r.summary["rms_error_m"]}
        if period:
            out[label]["last5_m"] = _last_periods(r, period)
    for label in ("tuned_20_percent", "tuned_identified"):
        out[f"ratio_{label}_over_paper"] = out[label]["rms_m"] / out["paper"]["rms_m"]
    return out


def run(trials: int = 10, cases=CASES) -> dict:
    """Run the benchmark's ``cases`` (module docstring); returns a JSON-ready dict."""
    bad = [c for c in cases if c not in CASES]
    if bad:
        raise SoftPCCError(f"bench gap: --cases {','.join(bad)} unknown; allowed: {','.join(CASES)}")
    out = {"machine": machine(), "robot_ne_model": ROBOT_NE_MODEL, "trials": trials}
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        for name in cases:
            if name.startswith("tune"):
                which = name.split("_", 1)[1] if "_" in name else "E1"
                ident = out.get(which, {}).get("identification")
                out[name] = tune_case(d, ident, which)
            else:
                out[name] = learning_case(name, d, trials)
    return out


def figure(result: dict, path) -> None:
    """RMS tip error against trial, per case of a :func:`run` result (the README's figure)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from softpcc.outputs.results import save_figure

    fig, ax = plt.subplots(figsize=(7.0, 4.2))
    colours = {"E1": "tab:blue", "E3": "tab:green", "E4": "tab:red"}
    for name in ("E1", "E3", "E4"):
        r = result.get(name)
        if not r:
            continue
        c = colours[name]
        il = r["identified_model_learning"]
        y = np.array(il["per_trial_m"]) * 1e3
        j = np.arange(1, len(y) + 1)
        ax.semilogy(j, y, "o-", color=c, label=f"{name}: identified model + learning")
        rej = np.array(il["rejected"], int)
        if rej.size:  # trials worse than the best so far: their correction was dropped
            ax.semilogy(rej, y[rej - 1], "x", color="k", ms=7,
                        label=f"{name}: trial rejected (noise floor)")
        ax.axhline(r["nominal_model"]["rms_m"] * 1e3, color=c, ls=":", lw=1.2,
                   label=f"{name}: nominal model, no learning")
        if "nominal_model_learning" in r:
            y0 = np.array(r["nominal_model_learning"]["per_trial_m"]) * 1e3
            ax.semilogy(j, y0, "s--", color=c, mfc="none", label=f"{name}: nominal model + learning")
    ax.axhline(1.0, color="k", lw=0.8, ls="-.", label="E3/E4 target 1 mm")
    ax.axhline(0.5, color="0.4", lw=0.8, ls="--", label="E1 target 0.5 mm")
    from matplotlib.ticker import FuncFormatter, NullFormatter

    ax.set_yticks([0.1, 0.2, 0.5, 1, 2, 5, 10])
    ax.set_ylim(0.1, 10)
    ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
    ax.yaxis.set_minor_formatter(NullFormatter())
    ax.set_xticks(np.arange(1, 1 + max(len(result[n]["identified_model_learning"]["per_trial_m"])
                                       for n in ("E1", "E3", "E4") if n in result)))
    ax.set_xlabel("trial (1 = no learning yet)")
    ax.set_ylabel("RMS tip error after the lead-in [mm]")
    ax.set_title("robot ≠ model (sections plant n = 5, ±20 % draw, +20 ms regulators)", fontsize=10)
    ax.grid(True, which="both", lw=0.3)
    ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.01, 0.5))
    fig.tight_layout()
    save_figure(fig, path)
