"""Iterative learning and repetitive control on a plant that is not the model.

The plant FMU carries a hidden +-20 % draw of stiffness and bellows map and
a regulator 20 ms slower than the scenario says; the learning only sees its
sensors.  The learning law's robust-convergence check is on the linearised
loop (softpcc.design.learn.design_learning); these tests check what it
promises in co-simulation.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from helpers import SCENARIOS

from softpcc.design import learn as ln
from softpcc.loop.config import loop_config
from softpcc.loop.master import run_scenario
from softpcc.model import dynamics as dm
from softpcc.outputs.results import read_csv
from softpcc.scenario import load_scenario

DRAW = {"a1": 1.2, "a2": 1.2, "a4": 0.8, "a5": 0.8, "bellow_area": 0.9, "damping_curvature": 1.2}


def _mismatched(sc):
    cfg = loop_config(sc)
    r = sc.robot()
    nom = dict(zip([v.name for v in dm.param_vars(r)], dm.param_values(r)))
    cfg.plant_parameters = {f"seg{i}.{k}": nom[f"seg{i}.{k}"] * f for k, f in DRAW.items()
                            for i in range(1, r.n_segments + 1)}
    cfg.regulator["delay"] = sc.regulator.delay + 0.02
    return cfg


def test_ilc_error_non_increasing_on_the_mismatched_plant(tmp_path):
    sc = load_scenario(SCENARIOS / "e1_circle.toml", overrides={"duration": 5.0})
    cfg = _mismatched(sc)
    res = ln.learn(sc, tmp_path / "learn", trials=5, cfg=cfg)
    rms = res.summary["rms_error_m_per_trial"]
    assert all(b <= a for a, b in zip(rms, rms[1:])), rms
    assert rms[-1] < 0.35 * rms[0], rms
    # the design's promise on the linearised mismatch set
    assert res.design.rho.max() < 1.0
    # the learnt correction replays: a scenario naming feedforward.csv gets the last error back
    sc2 = sc.with_overrides({"controller.learned_feedforward": str(tmp_path / "learn" / "feedforward.csv")})
    cfg2 = _mismatched(sc2)
    again = run_scenario(sc2, cfg=cfg2)
    one_more = ln.learn(sc, None, trials=1, cfg=replace(cfg, feedforward_correction=res.correction),
                        design=res.design)
    assert again.summary["rms_error_m"] == pytest.approx(one_more.summary["rms_error_m_per_trial"][0], rel=1e-9)
    cols, units = read_csv(tmp_path / "learn" / "feedforward.csv")
    assert units["seg1.p1"] == "Pa" and len(cols["t"]) == len(res.correction)
    for j in range(1, 6):
        assert (tmp_path / "learn" / f"trial_{j:02d}" / "summary.json").is_file()


def test_repetitive_control_reduces_the_error_within_one_run():
    base = load_scenario(SCENARIOS / "e1_circle.toml", overrides={"duration": 12.0})
    rep = base.with_overrides({"controller.repetitive": True,
                               "controller.repetitive_period": 2 * np.pi / 6})
    out = {}
    for name, sc in (("off", base), ("on", rep)):
        r = run_scenario(sc, cfg=_mismatched(sc))
        late = r.t >= 9.0
        out[name] = float(np.sqrt(np.mean(r["err"][late] ** 2)))
    assert out["on"] < 0.3 * out["off"], out


def test_learned_feedforward_goes_into_the_controller_fmu_table(tmp_path):
    from softpcc.export.controller_fmu import reference_table, scenario_reference

    sc = load_scenario(SCENARIOS / "e1_circle.toml", overrides={"duration": 1.0})
    cfg = loop_config(sc)
    ref = scenario_reference(sc, cfg)
    dc = np.random.default_rng(0).normal(0.0, 500.0, (100, 3))
    plain = reference_table(sc.robot(), cfg.controller, ref, cfg.step)
    learnt = reference_table(sc.robot(), cfg.controller, ref, cfg.step, correction=dc)
    assert np.array_equal(learnt.u_ff[:100] - plain.u_ff[:100], dc) or \
        np.allclose(learnt.u_ff[:100] - plain.u_ff[:100], dc, rtol=0, atol=1e-9)
    assert np.array_equal(learnt.u_ff[100:], plain.u_ff[100:])


@pytest.mark.slow
def test_learning_trials_meet_the_plant_of_the_plant_section():
    """A trial with no correction is the scenario's own run, on the sections plant too."""
    sc = load_scenario(SCENARIOS / "e1_circle.toml",
                       overrides={"duration": 2.0, "plant.model": "sections", "plant.sections": 5,
                                  "plant.scale.a4": 0.8})
    one = ln.learn(sc, None, trials=1)
    run = run_scenario(sc)
    assert one.summary["rms_error_m_per_trial"][0] == pytest.approx(run.summary["rms_error_m"], rel=1e-9)
