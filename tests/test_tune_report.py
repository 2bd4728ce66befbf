"""softpcc tune says what it did and lets the user choose (issue 23, item 2; issue 24 F3, F4).

Each test reproduces one complaint of issue 23's "Why" on tune and fails on the code before:
the objective (there was none: the design plants' weighted RMS, whatever the nominal plant
said), the design plants recorded and co-simulated (the +-20 % plants were reported even
when the covariance draws were designed for), the "paper" label, the silence during the
design and the silent worse-on-nominal result; and the figures' data (phase comb, zero-gain
phase noise, titles without state names, indistinguishable operating points).
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from helpers import ROOT

E1 = ROOT / "scenarios" / "e1_circle.toml"


def _fake_refinement(monkeypatch, table):
    """refine_in_cosim on a table ``{step: {case: rms}}`` instead of co-simulations."""
    from softpcc.design.tuning import refine

    monkeypatch.setattr(refine, "analyse", lambda *a, **k: {"worst": {"disk_alpha": 1.0,
                                                                      "stable": True}})

    def fake(sc, cfg, kp, kv, pars=None):
        s = round(float(kp[0]), 6)
        return {"rms_error_m": table[s][pars["label"]], "max_error_m": 0.0, "failed": None,
                "saturated_fraction": 0.0}

    monkeypatch.setattr(refine, "_cosim_summary", fake)
    return [("nominal", 1.0, {"label": "nominal"}), ("+20%", 1.0, {"label": "+20%"}),
            ("-20%", 1.0, {"label": "-20%"})]


# the design gets better on the mismatched plants and worse on the nominal one as s grows
TABLE = {0.0: {"nominal": 1.0, "+20%": 5.0, "-20%": 5.0},
         0.25: {"nominal": 1.1, "+20%": 3.0, "-20%": 4.0},
         0.5: {"nominal": 1.5, "+20%": 2.0, "-20%": 3.0},
         0.75: {"nominal": 2.5, "+20%": 2.4, "-20%": 2.2},
         1.0: {"nominal": 4.0, "+20%": 1.0, "-20%": 1.2}}


@pytest.mark.parametrize("objective,chosen", [("nominal", 0.0), ("worst", 0.75), ("mean", 0.5)])
def test_refinement_minimises_the_objective_the_user_chose(monkeypatch, objective, chosen):
    from softpcc.design.tuning import Spec, refine

    cases = _fake_refinement(monkeypatch, TABLE)
    r = refine.refine_in_cosim(None, None, (np.zeros(3), np.zeros(3)), (np.ones(3), np.ones(3)),
                               cases, [[]], None, Spec(), objective=objective)
    assert r["chosen"] == chosen and r["objective"] == objective
    want = {s: refine.objective_cost(row, cases, objective) for s, row in TABLE.items()}
    assert min(want, key=want.get) == chosen


def test_default_objective_is_nominal_and_stated():
    from softpcc.design.tuning import refine
    from softpcc.scenario import TuningSpec

    assert TuningSpec().objective == "nominal"
    import inspect
    assert inspect.signature(refine.refine_in_cosim).parameters["objective"].default == "nominal"
    from softpcc.scenario import schema
    assert '``objective`` = "nominal" | "worst" | "mean"' in schema.__doc__


def test_refinement_announces_itself(monkeypatch, capsys):
    from softpcc.design.tuning import Spec, refine
    from softpcc.outputs import progress

    cases = _fake_refinement(monkeypatch, TABLE)
    progress.enable(True)
    try:
        refine.refine_in_cosim(None, None, (np.zeros(3), np.zeros(3)), (np.ones(3), np.ones(3)),
                               cases, [[]], None, Spec())
    finally:
        progress.enable(False)
    assert "refining in co-simulation (5 candidates x 3 plants, objective nominal)" in \
        capsys.readouterr().err


def test_a_result_worse_on_nominal_is_never_silent():
    from softpcc.design.tuning.tune import _nominal_verdict

    cs = lambda a, b: {"scenario": {"nominal": {"rms_error_m": a, "failed": None}},
                       "tuned": {"nominal": {"rms_error_m": b, "failed": None}}}
    assert _nominal_verdict(cs(0.03e-3, 0.03e-3), "nominal") is None
    msg = _nominal_verdict(cs(0.030e-3, 0.526e-3), "worst")
    assert "worse than the scenario's on the nominal plant" in msg and "0.526 mm" in msg
    assert "objective = worst" in msg


def test_tune_records_prints_and_cosimulates_the_design_plants_it_used(tmp_path, capsys):
    """With --uncertainty: the covariance draws are the design plants, recorded in gains.json,
    printed, and both gains are co-simulated on each of them; the scenario's gains are
    labelled "scenario"."""
    from softpcc.design.tuning import tune_scenario
    from softpcc.design.uncertainty import ModelUncertainty
    from softpcc.model import dynamics as dm
    from softpcc.scenario import load_scenario

    sc = load_scenario(E1, overrides={"duration": 1.5, "tuning.method": "pole",
                                      "tuning.points": 2, "tuning.refine": False})
    robot = sc.robot()
    p0 = dm.param_values(robot)
    names = ("seg1.a4", "seg1.mass")
    s = np.array([0.05, 0.05]) * p0[[dm.param_index(robot, n) for n in names]]
    unc = ModelUncertainty(names, np.diag(s ** 2), sigmas=3.0)
    tune_scenario(sc, tmp_path, uncertainty=unc)
    g = json.loads((tmp_path / "gains.json").read_text())
    labels = [p["label"] for p in g["design_plants"]]
    assert labels[0] == "nominal" and len(labels) == 5
    assert "mismatch" not in g  # the +-20 % plants were not designed for
    drawn = {round(p["plant_parameters"]["seg1.a4"] / p0[dm.param_index(robot, "seg1.a4")], 9)
             for p in g["design_plants"][1:]}
    assert drawn == {round(math.exp(x), 9) for x in (-0.15, 0.0, 0.15)}
    for gains in ("scenario", "tuned"):
        assert list(g["cosim"][gains]) == labels
    assert "paper" not in g and g["scenario"]["kv"] == [0.16] * 3
    out = capsys.readouterr().out
    assert out.startswith("design plants (5; objective = nominal):")
    for lab in labels:
        assert lab in out
    assert all(f"rms {lab} [m]" in out for lab in labels)


@pytest.fixture(scope="module")
def e1_ops():
    from softpcc.design.tuning import loop_model_of, scenario_operating_points
    from softpcc.loop.config import loop_config
    from softpcc.scenario import load_scenario

    sc = load_scenario(E1, overrides={"duration": 2.0})
    cfg = loop_config(sc)
    return loop_model_of(cfg), scenario_operating_points(sc, 4, cfg)


GAINS = {"scenario's gains": (np.zeros(3), np.full(3, 0.16)),
         "design": (np.array([2.07, 0.0, 0.0]), np.array([0.0, 175.0, 175.0]))}
NAMES = ["seg1.eps", "seg1.kx", "seg1.ky"]


def test_bode_phase_is_unwrapped_names_its_states_and_skips_zero_gain_loops(e1_ops):
    from softpcc.design.tuning.tune import bode_figure

    lm, ops = e1_ops
    gains = {**GAINS, "eps open": (np.array([0.0, 10.0, 10.0]), np.array([0.0, 1.0, 1.0]))}
    fig = bode_figure(ops, lm, gains, NAMES)
    axes = np.array(fig.axes).reshape(2, 3)
    for j in range(3):
        for line in axes[1, j].get_lines():
            y = np.asarray(line.get_ydata(), float)
            if len(y) > 2:  # continuous, past -180 deg: no comb of wrapped jumps, no gaps
                assert np.all(np.isfinite(y)) and y.min() < -180
                assert np.allclose(np.degrees(np.unwrap(np.radians(y))), y)
    # the third panel's eps loop has no gain: drawn neither in magnitude nor phase
    assert len([ln for ln in axes[1, 2].get_lines() if len(ln.get_ydata()) > 2]) == 2
    assert "no feedback" in " ".join(t.get_text() for t in axes[0, 2].texts)
    assert "kp: seg1.eps 2.07, seg1.kx 0, seg1.ky 0" in axes[0, 1].get_title()
    assert "kv = 0.16 (all)" in axes[0, 0].get_title()


def test_step_figure_tells_operating_points_apart_and_says_feedforward_alone(e1_ops):
    from softpcc.design.tuning.tune import step_figure

    lm, ops = e1_ops
    fig = step_figure(ops, lm, GAINS, NAMES)
    ax = fig.axes[0]
    styles = {(ln.get_linestyle(), ln.get_alpha()) for ln in ax.get_lines()
              if ln.get_color() == "C1"}
    assert len(styles) == len(ops)  # one look per operating point
    assert "the K + G feedforward alone" in " ".join(t.get_text() for t in ax.texts)
    legend = [t.get_text() for lg in fig.legends for t in lg.get_texts()]
    assert all(f"t = {op.t:.3g} s" in legend for op in ops)


@pytest.mark.slow
def test_tune_on_e1_is_not_worse_where_the_user_looks(tmp_path):
    """Issue 23: on E1, tune shipped kv = 175 on bending, nominal RMS 0.526 mm against the
    scenario's 0.030 mm.  With the default objective ("nominal") the co-simulated result on
    the nominal plant is never worse than the scenario's gains, and says so."""
    from softpcc.design.tuning import tune_scenario

    tune_scenario(E1, tmp_path, cosim_duration=4.0, design_duration=4.0, quiet=True)
    g = json.loads((tmp_path / "gains.json").read_text())
    cs = g["cosim"]
    assert g["objective"] == "nominal" and not g["worse_on_nominal"]
    assert cs["tuned"]["nominal"]["rms_error_m"] <= cs["scenario"]["nominal"]["rms_error_m"]
