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
from softpcc.loop.scenario_run import run_scenario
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
    # the learnt correction replays: a scenario naming feedforward.csv gets the best trial back
    sc2 = sc.with_overrides({"controller.learned_feedforward": str(tmp_path / "learn" / "feedforward.csv")})
    cfg2 = _mismatched(sc2)
    again = run_scenario(sc2, cfg=cfg2)
    one_more = ln.learn(sc, None, trials=1, cfg=replace(cfg, feedforward_correction=res.correction),
                        design=res.design)
    assert again.summary["rms_error_m"] == pytest.approx(one_more.summary["rms_error_m_per_trial"][0], rel=1e-9)
    cols, units = read_csv(tmp_path / "learn" / "feedforward.csv")
    assert units["seg1.p1_corr"] == "Pa" and len(cols["t"]) == len(res.correction)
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


def test_after_a_rejected_trial_the_next_starts_from_the_best_correction(monkeypatch):
    """The trial guard: a trial worse than the best is rejected, and the next trial's
    correction is the learning step from the *best* trial with half the gain.  The law is
    linear, ``du' = Q[du_b] + gamma Q[C e_b]``, so each trial after a rejected one carries
    ``(du_rejected + Q[du_b]) / 2``: compared as arrays (a guard that halves the gain but
    keeps the rejected correction gives ``Q[du_r] + gamma/2 Q[C e_r]``)."""
    from softpcc.loop import master
    from softpcc.loop.learning import LearningLaw, update
    from softpcc.model import dynamics as dyn_mod

    sc = load_scenario(SCENARIOS / "e1_circle.toml", overrides={"duration": 2.0})
    cfg = _mismatched(sc)
    hand = lambda g: ln.LearningDesign(LearningLaw(g, 35, 4.5, cfg.step), np.array([1.0]),
                                       np.array([[0.5]]), ["set by hand"])
    start = ln.learn(sc, None, trials=2, cfg=cfg, design=hand(1.0)).correction  # a correction != 0
    tried, simulate = [], master.simulate
    monkeypatch.setattr(master, "simulate", lambda robot, ref, c, fm, **kw: (
        tried.append(c.feedforward_correction.copy()), simulate(robot, ref, c, fm, **kw))[1])
    # gamma = 8 overshoots: trials 2 and 3 are worse than trial 1 (on this plant; gamma = 4
    # no longer did twice since the merge of i22a and i22b: trial 3 at gamma 2 was kept)
    res = ln.learn(sc, None, trials=4, cfg=replace(cfg, feedforward_correction=start),
                   design=hand(8.0))
    rms, rejected = res.summary["rms_error_m_per_trial"], res.summary["rejected_trials"]
    assert rejected == [2, 3] and rms[3] < rms[0] < min(rms[1], rms[2]), (rms, rejected)
    assert np.array_equal(tried[0], start)
    # trial 1 is the best throughout; the law's step with no error: Q[du_b] with its last
    # lead rows held (learning.update: the rows acting after the trial)
    K, nu = tried[0].shape
    n = dyn_mod.dynamics(sc.robot()).n
    q_best = update(tried[0], np.zeros((K, n)), (np.zeros((K, nu, n)), np.zeros((nu, n))),
                    hand(1.0).law)
    for r in rejected:  # 1-based trial numbers: tried[r] is the trial after r
        assert not np.allclose(tried[r], tried[r - 1], rtol=0.05)
        np.testing.assert_allclose(tried[r], (tried[r - 1] + q_best) / 2, rtol=0,
                                   atol=1e-9 * np.abs(q_best).max())
    assert [row["gain"] for row in res.trials] == [8.0, 4.0, 2.0, 2.0]


@pytest.mark.slow
def test_learning_trials_meet_the_plant_of_the_plant_section():
    """A trial with no correction is the scenario's own run, on the sections plant too."""
    sc = load_scenario(SCENARIOS / "e1_circle.toml",
                       overrides={"duration": 2.0, "plant.model": "sections", "plant.sections": 5,
                                  "plant.scale.a4": 0.8})
    one = ln.learn(sc, None, trials=1)
    run = run_scenario(sc)
    assert one.summary["rms_error_m_per_trial"][0] == pytest.approx(run.summary["rms_error_m"], rel=1e-9)


# ---------------------------------------------------------------------------
# the learning design for an identified model: its covariance as the mismatch set
# ---------------------------------------------------------------------------
def _uncertainty(robot, rel: dict, sigmas=3.0):
    names = [f"seg{i}.{k}" for i in range(1, robot.n_segments + 1) for k in rel]
    p0 = dm.param_values(robot)
    s = np.array([rel[n.split(".", 1)[1]] * p0[dm.param_index(robot, n)] for n in names])
    return ln.ModelUncertainty(tuple(names), np.diag(s ** 2), delay_se=1e-4, sigmas=sigmas)


def test_covariance_draws_are_the_ellipsoid_axes_ends_capped_by_the_prior():
    robot = load_scenario(SCENARIOS / "e1_circle.toml").robot()
    unc = _uncertainty(robot, {"a4": 0.02, "a1": 0.5})
    draws = ln.covariance_draws(robot, unc)
    p0 = dm.param_values(robot)
    i4, i1 = dm.param_index(robot, "seg1.a4"), dm.param_index(robot, "seg1.a1")
    ratios = np.array(sorted((p[i4] / p0[i4], p[i1] / p0[i1]) for _, p in draws))
    # a1's 3 sigma (150 %) is beyond the +-20 % known before identifying: capped there
    expect = sorted([(1.0, 1 / 1.2), (np.exp(-0.06), 1.0), (np.exp(0.06), 1.0), (1.0, 1.2)])
    assert np.allclose(ratios, expect, rtol=1e-9, atol=0), ratios


def _random_models(sc, cfg, robot, names, spread, count, seed=0):
    """The nominal loop and ``count`` plants with each of ``names`` scaled by a factor in 1 +- spread."""
    from softpcc.design.tuning.linear import operating_points

    nominal = ln._mismatch_models(sc, cfg, 0.2, 0.02, 3)[0]
    rng = np.random.default_rng(seed)
    idx = [dm.param_index(robot, n) for n in names]
    p0 = dm.param_values(robot)
    models = [nominal]
    for _ in range(count):
        p = p0.copy()
        p[idx] *= 1 + rng.uniform(-spread, spread, len(idx))
        models.append(("draw", operating_points(robot, [o.q0 for o in nominal[1]], p), nominal[2]))
    return models


def test_weighted_norm_design_learns_e4_in_its_band_where_the_2_norm_cannot():
    """E4 (two hanging segments): the nominal static map is non-normal.

    In the 2-norm the +-20 % stiffness set leaves no cut-off at all (rho >= 1
    at the lowest frequency, where no Q filter helps: the design refuses);
    in the norm of the static map's eigenvectors the same set contracts up to
    twice the reference's band.  The promise is checked beyond the models it
    was designed on: plants with every stiffness and bellows parameter of each
    segment drawn independently within +-15 % keep rho < 1 in that norm.
    """
    # the reference of the hard-bound IK (bound_margin = 0), whose poses this was measured
    # on: the IK's bound margin (issue 23) keeps E4's strains off their bounds, other poses
    # with another static map (there the 2-norm design finds 1.72 Hz, rho 0.957)
    sc = load_scenario(SCENARIOS / "e4_saddle_hanging_closed_loop.toml",
                       overrides={"ik.bound_margin": 0.0})
    cfg = loop_config(sc)
    robot = sc.robot()
    with pytest.raises(ln.SoftPCCError, match="no learning filter keeps the learning convergent"):
        ln.design_learning(sc, cfg, weighted=False)
    wtd = ln.design_learning(sc, cfg)
    assert wtd.weight is not None and wtd.law.cutoff_hz > 0.6  # the saddle: 0.064 Hz fundamental
    assert wtd.rho.max() < 1.0
    names = [f"seg{i}.{k}" for i in (1, 2) for k in ("a1", "a2", "a4", "a5", "bellow_area")]
    models = _random_models(sc, cfg, robot, names, 0.15, 6)
    prods = ln._loop_products(models, cfg, wtd.f, robot)
    assert ln.convergence_factor(prods, wtd.law, wtd.f, wtd.weight).max() < 1.0
    # and the 2-norm of the same law does not contract: the weighting is what makes it
    assert ln.convergence_factor(prods, wtd.law, wtd.f).max() > 1.0


@pytest.mark.slow
def test_ilc_e4_error_non_increasing_in_the_weighted_norm_design():
    """E4 on the mismatched plant (one revolution): the weighted-norm law learns, monotonically."""
    sc = load_scenario(SCENARIOS / "e4_saddle_hanging_closed_loop.toml",
                       overrides={"duration": 5 * np.pi})
    res = ln.learn(sc, None, trials=4, cfg=_mismatched(sc))
    rms = res.summary["rms_error_m_per_trial"]
    assert res.design.weight is not None and res.design.law.cutoff_hz > 0.6
    assert all(b <= a for a, b in zip(rms, rms[1:])), rms
    assert rms[-1] < 0.5 * rms[0], rms
