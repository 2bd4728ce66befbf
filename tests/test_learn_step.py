"""Learning with trials run outside, and what ``softpcc learn`` writes (issues 22.3, 23.1).

``softpcc learn`` takes, after each simulated trial, the same step that
``softpcc learn-step`` takes from a logged trial: the step-by-step learning
on the simulated trials' ``results.csv`` must give the same corrections.
The correction ``learn`` writes must be one it ran: replaying it reproduces
the RMS it reports.
"""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from helpers import ROOT, SCENARIOS

from softpcc.design import learn as ln
from softpcc.errors import SoftPCCError
from softpcc.loop.config import loop_config
from softpcc.loop.programs import read_program, write_program
from softpcc.loop.scenario_run import run_scenario
from softpcc.outputs.results import read_csv, write_csv
from softpcc.scenario import load_scenario


def _e1(duration):
    return load_scenario(SCENARIOS / "e1_circle.toml", overrides={"duration": duration})


def test_learn_one_trial_writes_the_correction_it_ran(tmp_path):
    """23.1: `learn --trials 1` reported 0.030 mm while its feedforward.csv gave 0.169 mm."""
    sc = _e1(2.0)
    res = ln.learn(sc, tmp_path / "L", trials=1)
    replay = run_scenario(sc.with_overrides(
        {"controller.learned_feedforward": str(tmp_path / "L" / "feedforward.csv")}))
    assert replay.summary["rms_error_m"] == pytest.approx(res.summary["rms_error_m"], rel=1e-9)
    # what was written says what it is; the untried update is the state's, for a next step
    meta = json.loads(next(l for l in (tmp_path / "L" / "feedforward.csv").read_text().splitlines()
                           if l.startswith("# softpcc:"))[len("# softpcc:"):])
    assert meta["kind"] == "correction" and meta["trial"] == 1 and meta["duration_s"] == 2.0
    assert np.any(res.next_correction != 0) and not np.any(res.correction)
    assert (tmp_path / "L" / "state" / "program.csv").is_file()


def test_step_by_step_learning_equals_the_simulated_one(tmp_path):
    """22.3: the simulated trials' records through learn-step give the same corrections (1e-12).

    On the nominal robot E1's first trial is at the noise floor: trial 2 is
    rejected and trial 3 restarts from trial 1's correction and error at half
    the gain, so both branches of the step are compared.
    """
    sc = _e1(2.5)
    sim = ln.learn(sc, tmp_path / "sim", trials=3, records=True)
    s = sim.summary
    assert s["kept_trials"] == [1, 3] or s["rejected_trials"], s  # the figure's marks have data
    for r in sim.trials:
        saved = json.loads((tmp_path / "sim" / f"trial_{r['trial']:02d}" / "summary.json").read_text())
        assert saved["kept"] == r["kept"] and saved["rejected"] == (not r["kept"])
    assert s["rejected_trials"] == [r["trial"] for r in sim.trials if r["rejected"]]
    # step by step: start, then one step per logged trial (the CLI for the first two)
    for args in (["--out", str(tmp_path / "S0")],
                 ["--state", str(tmp_path / "S0"), "--record",
                  str(tmp_path / "sim" / "trial_01" / "results.csv"), "--out", str(tmp_path / "S1")]):
        p = subprocess.run([sys.executable, "-m", "softpcc.cli", "learn-step",
                            str(SCENARIOS / "e1_circle.toml"), "--set", "duration=2.5", *args],
                           capture_output=True, text=True, cwd=ROOT, timeout=300)
        assert p.returncode == 0, p.stderr
    step = None
    for j in (2, 3):
        step = ln.learn_step(sc, tmp_path / f"S{j}", state=tmp_path / f"S{j - 1}",
                             record=tmp_path / "sim" / f"trial_{j:02d}" / "results.csv")
    robot, cfg = sc.robot(), loop_config(sc)

    def corr(path):
        return read_program(path, robot, cfg.step, cfg.duration, "correction", sc.name)

    nxt, best = corr(tmp_path / "S3" / "correction.csv"), corr(tmp_path / "S3" / "best_correction.csv")
    scale = np.max(np.abs(sim.next_correction))
    assert scale > 100.0  # a correction of some kPa was learnt
    assert np.max(np.abs(nxt - sim.next_correction)) <= 1e-12 * scale
    assert np.max(np.abs(best - sim.correction)) <= 1e-12 * scale
    assert np.array_equal(corr(tmp_path / "sim" / "feedforward.csv"), best)
    assert [t["rms_error_m"] for t in step.state.trials] == s["rms_error_m_per_trial"]
    assert step.state.law.gain == s["final_gain"]
    # the program is the commanded pressures to play: feedforward + correction, in range
    cols, units = read_csv(tmp_path / "S3" / "program.csv")
    assert units["seg1.p1_cmd"] == "Pa" and "seg1.p1" not in cols
    prog = read_program(tmp_path / "S3" / "program.csv", robot, cfg.step, cfg.duration, "program")
    plain = read_program(tmp_path / "S0" / "program.csv", robot, cfg.step, cfg.duration, "program")
    inside = np.all((prog > robot.p_min + 1) & (prog < robot.p_max - 1), axis=1)
    assert np.allclose(prog[inside] - plain[inside], nxt[inside], rtol=0, atol=1e-6)


def _state(tmp_path, duration=2.0):
    sc = _e1(duration)
    ln.learn_step(sc, tmp_path / "S0")
    return sc


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "softpcc.cli", *map(str, args)],
                          capture_output=True, text=True, cwd=ROOT, timeout=300)


def test_learn_step_refuses_a_record_of_another_length_rate_or_scenario(tmp_path):
    sc = _state(tmp_path, 2.0)
    run = run_scenario(sc.with_overrides({"duration": 1.5}))
    cols = {"t": run.t, **run.signals}
    units = {"t": "s", **run.units}
    write_csv(tmp_path / "short.csv", cols, units)
    slow = {k: v[::2] for k, v in cols.items()}  # every other row: logged at 125 Hz
    write_csv(tmp_path / "slow.csv", slow, units)
    cases = [("short.csv", ["column t", "ends at 1.5 s", "2 s"]),
             ("slow.csv", ["column t", "0.008", "0.004 s"])]
    for name, expect in cases:
        with pytest.raises(SoftPCCError) as e:
            ln.learn_step(sc, tmp_path / "S1", state=tmp_path / "S0", record=tmp_path / name)
        msg = str(e.value)
        assert "\n" not in msg and str(tmp_path / name) in msg
        for x in expect:
            assert x in msg, msg
    # another scenario (or the same one run longer) than the state was made for
    p = _cli("learn-step", SCENARIOS / "e1_circle.toml", "--set", "duration=3", "--state",
             tmp_path / "S0", "--record", tmp_path / "short.csv", "--out", tmp_path / "S1")
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1, p.stderr
    assert "duration_s = 2.0" in p.stderr and "3.0" in p.stderr
    assert not (tmp_path / "S1").exists()


def test_programs_and_corrections_are_checked_when_read(tmp_path):
    """22.3: a 4 s correction went into a 10 s run, the identification program was a correction."""
    from softpcc.design.identify import write_experiment

    sc = _e1(10.0)
    robot, h = sc.robot(), 1.0 / sc.controller.rate_hz
    write_program(tmp_path / "c4.csv", np.zeros((1001, 3)), h, robot, "correction", sc.name)
    write_experiment(sc, tmp_path / "exp", sets=6, hold=1.0, chirp=1.0)
    cases = [(tmp_path / "c4.csv", "a correction of 4 s, the run lasts 10 s"),
             (tmp_path / "exp" / "program.csv", "a program file given as a correction")]
    for path, expect in cases:
        with pytest.raises(SoftPCCError) as e:
            loop_config(sc.with_overrides({"controller.learned_feedforward": str(path)}))
        assert expect in str(e.value) and str(path) in str(e.value) and "\n" not in str(e.value)
    # an old feedforward.csv (bare seg<i>.p<j>, no metadata) is checked by its t column
    write_csv(tmp_path / "old.csv", {"t": np.arange(1001) * h, **{f"seg1.p{j}": np.zeros(1001)
                                                                  for j in (1, 2, 3)}},
              {"t": "s", "seg1.p1": "Pa", "seg1.p2": "Pa", "seg1.p3": "Pa"})
    with pytest.raises(SoftPCCError, match="a correction of 4 s"):
        loop_config(sc.with_overrides({"controller.learned_feedforward": str(tmp_path / "old.csv")}))
    # a correction at another control rate
    write_program(tmp_path / "c500.csv", np.zeros((5001, 3)), 0.002, robot, "correction", sc.name)
    with pytest.raises(SoftPCCError, match="made at 500 Hz, the run's control rate is 250 Hz"):
        loop_config(sc.with_overrides({"controller.learned_feedforward": str(tmp_path / "c500.csv")}))
    # the experiment's own scenario still plays its program
    exp = load_scenario(tmp_path / "exp" / "experiment.toml")
    assert loop_config(exp).program.shape[1] == 3


def test_learn_step_refuses_the_trials_own_scenario(tmp_path):
    """The scenario that plays program.csv is not the learning's (the program would count twice)."""
    sc = _state(tmp_path, 1.0)
    trial = sc.with_overrides({"controller.program": str(tmp_path / "S0" / "program.csv")})
    with pytest.raises(SoftPCCError, match="learn-step writes the program"):
        ln.learn_step(trial, tmp_path / "S1")


def test_harmonic_secant_recovers_a_known_response():
    """The secant correction's pieces against a known linear response (issue 22, the rod's 1 Hz).

    The fundamental of E1's circle (6 rad/s) from 3.5 s of it; the phasors of
    a known signal; and a plant whose response at ``f0`` is a known complex
    ``alpha`` times the model's: two trials give it back exactly, and the
    error shaped by it (``E / alpha``) makes the next update the one that
    would cancel the error at ``f0``.
    """
    from softpcc.loop.learning import (harmonic_phasors, harmonic_signal, reference_fundamental,
                                       secant_alpha, secant_blend)

    h = 0.004
    t = np.arange(0.0, 4.0 + h / 2, h)
    f0 = 6.0 / (2 * np.pi)
    circle = np.stack([np.cos(6 * t + 0.3), np.sin(6 * t + 0.3), 0.1 * np.cos(12 * t)], axis=1)
    assert reference_fundamental(t, circle, 0.5) == pytest.approx(f0, rel=2e-4)
    E = harmonic_phasors(circle, t, t >= 0.5, f0, 3)
    assert np.allclose(E[1], [np.exp(0.3j), -1j * np.exp(0.3j), 0], atol=1e-9)
    assert np.allclose(E[2], [0, 0, 0.1], atol=1e-9)
    assert np.max(np.abs(harmonic_signal(E, t, f0) - circle)) < 1e-9
    # a plant off by 0.8 in gain and -70 deg in phase at f0, 1.3 at 2 f0 (the model's static error)
    alpha_true = np.array([1.0, 0.8 * np.exp(-1.2217j), 1.3, 1.0])
    gain = 0.5
    S = E.copy()
    E_next = E - gain * alpha_true[:, None] * S
    a = secant_alpha(E_next, E, S, gain, floor=1e-3)
    assert np.allclose(a[1:3], alpha_true[1:3], rtol=1e-12)
    assert np.isnan(a[3])  # nothing applied at 3 f0: nothing to tell
    # shaped by the estimate, the update cancels the error at f0 and 2 f0 with gain 1
    shaped = S / np.where(np.isnan(a), 1.0, a)[:, None]
    assert np.allclose((E - alpha_true[:, None] * shaped)[1:3], 0, atol=1e-12)
    # averaging over trials: the geometric mean, the short way round the phase; the model the prior
    m = secant_blend(np.exp(3.0j), np.exp(-3.0j), 0.5)
    assert m == pytest.approx(-1.0, abs=1e-12)
    assert secant_blend(None, 0.25 * np.exp(-1.0j), 0.5) == pytest.approx(0.5 * np.exp(-0.5j), abs=1e-12)
    assert abs(secant_blend(100.0, 100.0, 0.7)) == pytest.approx(3.0)  # clipped


def test_step_by_step_equals_simulated_with_the_harmonic_secant(tmp_path):
    """22: with ``harmonics`` the simulated learn and learn-step still give the same corrections (1e-12)."""
    sc = _e1(2.5)
    cfg = loop_config(sc)
    # a robot that is not the model (bellows 30 % larger, stiffer): the learning has work to do
    from softpcc.model import dynamics as dm

    nom = dict(zip([v.name for v in dm.param_vars(sc.robot())], dm.param_values(sc.robot())))
    cfg.plant_parameters = {"seg1.bellow_area": 1.3 * nom["seg1.bellow_area"],
                            "seg1.a1": 1.2 * nom["seg1.a1"]}
    sim = ln.learn(sc, tmp_path / "sim", trials=3, records=True, cfg=cfg, harmonics=2)
    ln.learn_step(sc, tmp_path / "S0", harmonics=2, cfg=cfg)
    step = None
    for j in (1, 2, 3):
        step = ln.learn_step(sc, tmp_path / f"S{j}", state=tmp_path / f"S{j - 1}", cfg=cfg,
                             record=tmp_path / "sim" / f"trial_{j:02d}" / "results.csv")
    robot = sc.robot()
    nxt = read_program(tmp_path / "S3" / "correction.csv", robot, cfg.step, cfg.duration,
                       "correction", sc.name)
    scale = np.max(np.abs(sim.next_correction))
    assert scale > 100.0
    assert np.max(np.abs(nxt - sim.next_correction)) <= 1e-12 * scale
    hm = step.state.harmonic
    assert hm["f0_hz"] == pytest.approx(6.0 / (2 * np.pi), rel=2e-4)
    assert hm["alpha"][1] is not None  # the secant was measured (trials 1 -> 2)
    assert hm == sim.state.harmonic
    # and the correction differs from the model's alone (the secant did something)
    plain = ln.learn(sc, None, trials=3, cfg=cfg)
    assert np.max(np.abs(plain.next_correction - sim.next_correction)) > 1e-3 * scale


def test_step_by_step_equals_simulated_with_the_q_filter_on_the_update(tmp_path):
    """22: with ``q_increment`` (the Q filter on the update only) learn = learn-step to 1e-12,
    the option carried by the state folder (``learning.json``'s law) from the first step on."""
    sc = _e1(2.5)
    cfg = loop_config(sc)
    from softpcc.model import dynamics as dm

    nom = dict(zip([v.name for v in dm.param_vars(sc.robot())], dm.param_values(sc.robot())))
    cfg.plant_parameters = {"seg1.bellow_area": 1.3 * nom["seg1.bellow_area"],
                            "seg1.a1": 1.2 * nom["seg1.a1"]}
    sim = ln.learn(sc, tmp_path / "sim", trials=3, records=True, cfg=cfg, q_increment=True)
    ln.learn_step(sc, tmp_path / "S0", cfg=cfg, q_increment=True)
    for j in (1, 2, 3):
        step = ln.learn_step(sc, tmp_path / f"S{j}", state=tmp_path / f"S{j - 1}", cfg=cfg,
                             record=tmp_path / "sim" / f"trial_{j:02d}" / "results.csv")
    assert step.state.law.q_increment
    assert json.loads((tmp_path / "S3" / "learning.json").read_text())["law"]["q_increment"]
    nxt = read_program(tmp_path / "S3" / "correction.csv", sc.robot(), cfg.step, cfg.duration,
                       "correction", sc.name)
    scale = np.max(np.abs(sim.next_correction))
    assert scale > 100.0
    assert np.max(np.abs(nxt - sim.next_correction)) <= 1e-12 * scale
    plain = ln.learn(sc, None, trials=3, cfg=cfg)  # Q on the whole correction: another law
    assert np.max(np.abs(plain.next_correction - sim.next_correction)) > 1e-3 * scale
