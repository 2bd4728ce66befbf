"""Repetitive control (softpcc.loop.learning.Repetitive) that helps, issue 23 item 6a.

Why it made E1 24x worse: it learnt from the loop's causal estimate, which
lags the moving robot by about 7 ms (a repeatable 0.30 1/m of bending, 300
times the true error); learning it away drove the robot 7 ms ahead of the
reference (0.8 mm).  It now learns from the camera frames at the times they
show, and only the harmonics they resolve above their noise.
"""

from __future__ import annotations

import numpy as np
import pytest

from helpers import SCENARIOS

from softpcc.bench.learn import mismatched_config
from softpcc.loop.scenario_run import run_scenario
from softpcc.scenario import load_scenario

PERIOD = 2 * np.pi / 6


def _rms(x):
    return float(np.sqrt(np.mean(np.asarray(x) ** 2)))


def test_repetitive_on_the_nominal_robot_is_within_the_noise_of_plain_e1():
    """Was 0.722 mm against 0.030 mm (the estimator's lag learnt as an error)."""
    plain = run_scenario(SCENARIOS / "e1_circle.toml").summary
    rep = run_scenario(SCENARIOS / "e1_circle_repetitive.toml").summary
    # plain E1's spread over noise seeds is ~1e-7 m: within 3 % of it is within the noise
    assert rep["rms_error_m"] < 1.03 * plain["rms_error_m"], (rep["rms_error_m"], plain["rms_error_m"])
    assert rep["max_error_m"] < 1.1 * plain["max_error_m"]


def test_repetitive_on_the_mismatched_robot_three_times_better_after_five_periods():
    over = {"controller.repetitive": True, "controller.repetitive_period": PERIOD}
    plain_sc = load_scenario(SCENARIOS / "e1_circle.toml")
    rep_sc = plain_sc.with_overrides(over)
    plain = run_scenario(plain_sc, cfg=mismatched_config(plain_sc))
    rep = run_scenario(rep_sc, cfg=mismatched_config(rep_sc))
    start = rep.summary["transient_s"]
    late = rep.t >= start + 5 * PERIOD
    assert _rms(rep["err"][late]) < _rms(plain["err"][late]) / 3.0, \
        (_rms(rep["err"][late]), _rms(plain["err"][late]))


def test_camera_states_show_the_robot_at_the_step_the_frame_was_taken():
    """The frames' configurations at the times they show: no lag against the true state.

    The causal estimate lags by ~7 ms on E1; realigned frames differ from the
    true state by their noise only, and shifting them by one step either way
    makes it worse (the time is right to the step).
    """
    from softpcc.loop.learning import camera_states

    sc = load_scenario(SCENARIOS / "e1_circle.toml", overrides={"duration": 3.0})
    res = run_scenario(sc)
    h = res.t[1] - res.t[0]
    M = np.stack([res[f"cam.seg1.end.{c}"] for c in "xyz"], axis=1)
    t_cap, q = camera_states(sc.robot(), res.t, M, sc.sensors.camera.rate_hz,
                             sc.sensors.camera.latency, h)
    keep = t_cap > 1.2
    names = [f"q.seg1.{c}" for c in ("eps", "kx", "ky")]

    def mismatch(shift):
        true = np.stack([np.interp(t_cap + shift, res.t, res[nm]) for nm in names], axis=1)
        return _rms((q - true)[keep][:, 1:])

    est = np.stack([res[nm.replace("q.", "q_hat.")] for nm in names], axis=1)
    true_grid = np.stack([res[nm] for nm in names], axis=1)
    lagged = _rms((est - true_grid)[res.t > 1.2][:, 1:])
    assert mismatch(0.0) < mismatch(h) and mismatch(0.0) < mismatch(-h)
    assert mismatch(0.0) < 0.5 * lagged, (mismatch(0.0), lagged)


def test_significant_harmonics_keeps_a_resolved_sinusoid_and_drops_noise():
    from softpcc.loop.learning import fourier_basis, significant_harmonics

    rng = np.random.default_rng(1)
    phase = np.sort(rng.uniform(0, 1, 31))
    sigma = 0.1
    signal = np.c_[0.5 * np.cos(2 * np.pi * phase + 0.3), np.zeros_like(phase)]
    e = signal + rng.normal(0, sigma, signal.shape)
    c = significant_harmonics(phase, e, 4, 18.4)
    fit = fourier_basis(phase, 4) @ c
    # the first harmonic of state 0 is kept (to its noise), everything in state 1 dropped
    assert _rms(fit[:, 0] - signal[:, 0]) < 2 * sigma * np.sqrt(3 / 31)
    assert not np.any(c[:, 1])
    # pure noise over many draws: at most a rare false harmonic (1e-4 a pair and state)
    hits = sum(np.count_nonzero(significant_harmonics(phase, rng.normal(0, sigma, (31, 3)), 4,
                                                      18.4)) for _ in range(200))
    assert hits <= 6, hits
