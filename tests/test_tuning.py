"""Tuning: linearisation, Padé, pole placement, co-simulated improvement (softpcc.design.tuning)."""
import math

import numpy as np
import pytest
from helpers import ROOT, SCENARIOS

E1 = ROOT / "scenarios" / "e1_circle.toml"
E1_PAPER = ROOT / "scenarios" / "e1_circle_paper_controller.toml"


@pytest.fixture(scope="module")
def e1():
    from softpcc.design import tuning as tu
    from softpcc.loop.config import loop_config
    from softpcc.scenario import load_scenario

    sc = load_scenario(E1, overrides={"duration": 1.0})
    cfg = loop_config(sc)
    lm = tu.loop_model_of(cfg)
    ops = tu.scenario_operating_points(sc, 3, cfg)
    return sc, cfg, lm, ops


def test_linearisation_matches_finite_differences(e1):
    from softpcc.model.dynamics import dynamics

    sc, _, _, ops = e1
    dyn = dynamics(sc.robot())
    op = ops[1]
    x0 = np.concatenate([op.q0, np.zeros(op.n)])
    f = lambda x, u: np.asarray(dyn.ode(x, u, dyn.p0)).ravel()
    A_fd = np.zeros_like(op.A)
    for j in range(len(x0)):
        d = 1e-6 * max(1.0, abs(x0[j]))
        e = np.zeros_like(x0); e[j] = d
        A_fd[:, j] = (f(x0 + e, op.u0) - f(x0 - e, op.u0)) / (2 * d)
    B_fd = np.zeros_like(op.B)
    for j in range(len(op.u0)):
        e = np.zeros_like(op.u0); e[j] = 1.0
        B_fd[:, j] = (f(x0, op.u0 + e) - f(x0, op.u0 - e)) / 2.0
    assert np.allclose(op.A, A_fd, rtol=1e-4, atol=1e-6 * np.abs(op.A).max())
    assert np.allclose(op.B, B_fd, rtol=1e-4, atol=1e-9 * np.abs(op.B).max())
    # the feedforward holds the operating point: zero acceleration there
    assert np.abs(f(x0, op.u0)[op.n:]).max() < 1e-6 * np.abs(op.A).max()


@pytest.mark.parametrize("order", [1, 3, 5])
def test_pade_phase_matches_delay_at_low_frequency(order):
    from softpcc.design.tuning import delay_model

    T = 0.12
    D = delay_model(T, order)
    for w in (0.1, 1.0, 2.0):
        val = complex(D(1j * w))
        assert abs(abs(val) - 1.0) < 1e-9  # all-pass
        assert abs(np.angle(val) + w * T) < (w * T) ** (2 * order + 1) + 1e-12
    assert len(np.atleast_1d(D.den[0][0])) == order + 1


def test_designed_poles_land_where_asked(e1):
    from softpcc.design import tuning as tu

    _, _, lm, ops = e1
    op = ops[1]
    for i in (1, 2):
        s_star = 3.0 * complex(-0.7, math.sqrt(1 - 0.49))
        kp, kv = tu.place_pd(op, i, lm, s_star)
        sys_i = tu.augmented_channel(op, i, lm)
        K = np.zeros((1, sys_i.A.shape[0]))
        K[0, i], K[0, op.n + i] = kp, kv
        poles = np.linalg.eigvals(np.asarray(sys_i.A) - np.asarray(sys_i.B) @ K)
        assert np.min(np.abs(poles - s_star)) < 1e-6 * abs(s_star)
        assert np.min(np.abs(poles - s_star.conjugate())) < 1e-6 * abs(s_star)


def test_analysis_of_given_gains(e1):
    from softpcc.design import tuning as tu

    _, cfg, lm, ops = e1
    an = tu.analyse(ops, lm, cfg.controller.kp, cfg.controller.kv)
    assert an["worst"]["stable"]
    assert len(an["points"]) == len(ops)
    # a gain far beyond what the delay allows is flagged unstable, with negative margins
    bad = tu.analyse(ops, lm, np.full(3, 3e4), np.full(3, 50.0))
    assert not bad["worst"]["stable"] and not bad["meets_spec"]
    assert bad["worst"]["pm_state_deg"] < 0 or bad["worst"]["gm_state_db"] < 0


def test_design_meets_spec_at_every_operating_point(e1):
    from softpcc.design import tuning as tu

    _, _, lm, ops = e1
    d = tu.design(ops, lm, method="pole", iters=2, n_scan=8)
    assert d.analysis["meets_spec"]
    w = d.analysis["worst"]
    assert w["pm_state_deg"] >= 45 and w["zeta_min"] >= 0.5
    assert w["bandwidth"] <= 1 / (4 * 0.12) * (1 + 1e-6)


def test_tuned_toml_keeps_everything_else(tmp_path):
    from softpcc.scenario import load_scenario
    from softpcc.design.tuning import write_tuned_toml

    dst = tmp_path / "tuned.toml"
    write_tuned_toml(E1, dst, [1.0, 2.0, 3.0], [0.5, 0.5, 0.5])
    a, b = E1.read_text().splitlines(), dst.read_text().splitlines()
    assert len(a) == len(b)
    assert sum(x != y for x, y in zip(a, b)) == 2
    sc = load_scenario(dst)
    assert sc.controller.kp == (1.0, 2.0, 3.0) and sc.controller.kv == (0.5, 0.5, 0.5)


def test_tuned_gains_improve_cosimulated_error_on_e1(tmp_path):
    """Proof in co-simulation on 3 s of E1 with the paper's controller (K + G feedforward,
    q'_d = 0, no delay compensation) and the paper's gains kv = 0.16, kp = 0: the performance
    design lowers the RMS tip error on the nominal plant and on the plant with mass, a1, a4
    +20 %, and meets every margin of the specification on both."""
    import json

    from softpcc.design import tuning as tu

    spec = tu.Spec()
    r = tu.tune_scenario(E1_PAPER, tmp_path, spec=spec, method="performance", n_points=7,
                         cosim_duration=3.0, quiet=True)
    g = json.loads((tmp_path / "gains.json").read_text())
    assert g["scenario"]["kp"] == [0.0] * 3 and g["scenario"]["kv"] == [0.16] * 3
    cs = g["cosim"]
    for plant in ("nominal", "+20%"):
        assert cs["scenario"][plant]["failed"] is None and cs["tuned"][plant]["failed"] is None
        assert cs["tuned"][plant]["rms_error_m"] < 0.97 * cs["scenario"][plant]["rms_error_m"]
        m = g["margins"]["tuned"][plant]
        assert m["stable"] and m["disk_alpha"] >= spec.disk_alpha_min
        assert float(m["gm_db"]) >= spec.gm_min_db and float(m["pm_deg"]) >= spec.pm_min_deg
        assert m["zeta_min"] >= spec.zeta_min
    assert g["tuned"]["meets_spec"]
    assert r.kv.max() > 0.16  # the improvement comes from feedback the paper's gains lack


S3 = ROOT / "scenarios" / "s3_circle_4seg_tip30_closed_loop.toml"


def test_performance_design_beats_scenario_gains_on_mismatched_s3(tmp_path):
    """S3 (4 planar segments), 8 s: the disk-margin-constrained performance design beats the
    scenario's kp = 0, kv = 0.16 in co-simulation on the plant with mass, a1, a4 of every
    segment +20 %, with disk margin >= spec on the nominal and the mismatched plant; the
    paper's kp = 80, kv = 3 are unstable."""
    import json

    from softpcc.design import tuning as tu

    spec = tu.Spec()
    r = tu.tune_scenario(S3, tmp_path, spec=spec, method="performance", n_points=5,
                         cosim_duration=8.0, quiet=True)
    g = json.loads((tmp_path / "gains.json").read_text())
    assert g["scenario"]["kp"] == [0.0] * 8 and g["scenario"]["kv"] == [0.16] * 8
    cs = g["cosim"]
    assert cs["scenario"]["+20%"]["failed"] is None and cs["tuned"]["+20%"]["failed"] is None
    assert cs["tuned"]["+20%"]["rms_error_m"] < cs["scenario"]["+20%"]["rms_error_m"]
    for plant in ("nominal", "+20%"):
        assert g["margins"]["tuned"][plant]["disk_alpha"] >= spec.disk_alpha_min
        assert g["margins"]["tuned"][plant]["stable"]
    assert np.any(r.kp > 0)
    assert {"tuned.toml", "gains.json", "bode.png", "step.png"} <= set(r.files)
    # the paper's S3 gains kp = 80, kv = 3: unstable in the linear analysis (with the
    # regulator delay and the sensors) and divergent in co-simulation
    from softpcc.loop.config import loop_config
    from softpcc.loop.scenario_run import run_scenario
    from softpcc.scenario import load_scenario

    sc = load_scenario(S3, overrides={"duration": 8.0, "controller.kp": 80.0, "controller.kv": 3.0})
    cfg = loop_config(sc)
    ops = tu.scenario_operating_points(sc, 5, cfg)
    paper = tu.analyse(ops, tu.loop_model_of(cfg), np.full(8, 80.0), np.full(8, 3.0), spec)
    assert not paper["worst"]["stable"]
    assert "diverged" in (run_scenario(sc).summary["failed"] or "")


def test_refinement_picks_the_best_robust_candidate_and_its_figures_reproduce():
    """refine_in_cosim on 1 s of E1 (paper controller): the chosen step minimises the cost
    over the robust candidates, and re-running the chosen gains reproduces its errors."""
    import dataclasses

    from softpcc.design import tuning as tu
    from softpcc.loop.config import loop_config
    from softpcc.loop.scenario_run import run_scenario
    from softpcc.scenario import load_scenario

    sc = load_scenario(E1_PAPER, overrides={"duration": 1.0})
    cfg = loop_config(sc)
    lm = tu.loop_model_of(cfg)
    ops = tu.scenario_operating_points(sc, 3, cfg)
    robot = sc.robot()
    cases = [("nominal", 1.0, {}), ("+20%", 1.0, tu.mismatch_parameters(robot, 0.2))]
    given = (np.zeros(3), np.full(3, 0.16))
    designed = (np.array([2000.0, 60.0, 60.0]), np.array([20.0, 300.0, 300.0]))
    ref = tu.refine_in_cosim(sc, cfg, given, designed, cases, [ops], lm, tu.Spec())
    costs = ref["cost_m"]
    assert costs[-1] is not None  # the design itself is always tried
    i = ref["steps"].index(ref["chosen"])
    assert costs[i] == min(c for c in costs if c is not None)
    s = ref["chosen"]
    assert np.allclose(ref["kp"], given[0] + s * (designed[0] - given[0]))
    for label, _w, pars in cases:
        c = dataclasses.replace(cfg, controller=dataclasses.replace(
            cfg.controller, kp=np.array(ref["kp"]), kv=np.array(ref["kv"])), plant_parameters=pars)
        assert run_scenario(sc, cfg=c).summary["rms_error_m"] == ref["rms_m"][i][label]


def test_design_plants_of_an_identified_model_are_its_covariance_draws():
    """tune --uncertainty: the nominal plant, then every covariance axis end, weighted to count once."""
    from softpcc.design.tuning.tune import _design_cases
    from softpcc.design.uncertainty import ModelUncertainty
    from softpcc.model import dynamics as dm
    from softpcc.scenario import load_scenario

    robot = load_scenario(SCENARIOS / "e1_circle.toml").robot()
    p0 = dm.param_values(robot)
    names = ("seg1.a4", "seg1.a1")
    s = np.array([0.01, 0.02]) * p0[[dm.param_index(robot, n) for n in names]]
    unc = ModelUncertainty(names, np.diag(s ** 2), sigmas=3.0)
    cases = _design_cases(robot, 0.2, {}, unc)
    assert cases[0] == ("nominal", 1.0, {})
    assert len(cases) == 5 and sum(w for _, w, _ in cases[1:]) == pytest.approx(1.0)
    a4 = sorted(c[2]["seg1.a4"] / p0[dm.param_index(robot, "seg1.a4")] for c in cases[1:])
    assert a4 == pytest.approx([np.exp(-0.03), 1.0, 1.0, np.exp(0.03)], rel=1e-9)
