"""The disturbance observer (issue 23) against independent truths.

The observer is fed the plant's own steps (:func:`softpcc.model.plant.plant_model`, the
plant FMU's model with its disturbances ``dist.*``), its true states and the pressures
its regulator model delivers, while the command turns the robot round its axis:

* a constant push on the tip is estimated as the force applied, in the world frame, and
  its compensation is the pressure of ``-J^T F`` with ``J`` the tip Jacobian by central
  differences of the forward kinematics;
* a leaking bellow is estimated as the share of its pressure it loses (no force);
* without a disturbance it estimates nothing.

In closed loop (E1, a payload at t = 5 s, the true state fed to the observer) it
removes most of the payload's error over the 2 s after the event, and the nominal
tracking stays within 10 %.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from softpcc.loop.control import (disturbance_observer_function, dob_initial_state,
                                  dob_parameter_count)
from softpcc.model import plant as plant_mod
from softpcc.model.dynamics import dynamics
from softpcc.model.names import DISTURBANCE_PARAMETERS, disturbance_names
from softpcc.model.robot import make_robot

ROBOT = make_robot(1)
F = np.array([0.03, -0.02, 0.01])  # N on the tip, world frame
H_STEP, N_DELAY = 4e-3, 5


def _pf(**kw):
    d = {row[0]: row[3] for row in DISTURBANCE_PARAMETERS}
    d.update(kw)
    return np.concatenate([dynamics(ROBOT).p0, [d[n] for n in disturbance_names()]])


def _command(t):
    """Pa: the bending turned round the axis at 6 rad/s (the robot sweeps a cone, as E1)."""
    ph = 6.0 * t + np.array([0.0, -2.0, 2.0]) * np.pi / 3
    return 4e3 + 8e3 * np.cos(ph)


def _tip_jacobian_fd(q, eps=1e-7):
    dyn = dynamics(ROBOT)
    tip = lambda x: np.asarray(dyn.fk(x, dyn.p0)[0]).ravel()
    return np.stack([(tip(q + eps * e) - tip(q - eps * e)) / (2 * eps) for e in np.eye(len(q))], 1)


def _observe(pf, steps=1500, omega=2.0):
    """The observer along the plant's steps; returns its last state, estimate and pose."""
    dyn = dynamics(ROBOT)
    n, nu, h = dyn.n, dyn.nu, H_STEP
    step = plant_mod.plant_model(ROBOT).step
    B = disturbance_observer_function(ROBOT, dyn, N_DELAY)
    s, x = dob_initial_state(ROBOT, dyn, N_DELAY, np.zeros(n)), np.zeros(2 * n)
    par = [-math.expm1(-omega * h), math.exp(-h / 0.03), 0.0, 0.3]
    m = dob_parameter_count(dyn)
    o = 2 * n + m * m + m + (N_DELAY + 1) * nu  # where the regulator model's y_k sits in the state
    theta = None
    for k in range(steps):
        y = s[o:o + nu].copy()  # the pressure the modelled regulator delivers over step k
        out = B(s, x[:n], x[n:], _command(k * h), x[:n], par, h, dyn.p0)
        s, theta = np.asarray(out[0]).ravel(), np.asarray(out[3]).ravel()
        x = np.asarray(step(x, y, pf, h, k * h)[0]).ravel()
    return B, s, theta, x, par


def test_observer_estimates_a_constant_tip_push_as_the_force_applied():
    pf = _pf(**{"dist.push_force_x": F[0], "dist.push_force_y": F[1],
                "dist.push_force_z": F[2], "dist.push_t": 0.0, "dist.push_duration": 1e9})
    B, s, theta, x, par = _observe(pf)
    np.testing.assert_allclose(theta[:3], F, rtol=0, atol=1e-3 * np.abs(F).max())
    np.testing.assert_allclose(theta[3:], 0.0, atol=1e-4)
    # its compensation: the pressure of -J^T f at the pose given, J by finite differences
    dyn = dynamics(ROBOT)
    q = x[:dyn.n]
    du = np.asarray(B(s, q, x[dyn.n:], _command(0.0), q, par, H_STEP, dyn.p0)[1]).ravel()
    f_hat = np.asarray(np.linalg.solve(
        s[2 * dyn.n:2 * dyn.n + 36].reshape(6, 6), s[2 * dyn.n + 36:2 * dyn.n + 42]))[:3]
    H = np.asarray(dyn.H(dyn.p0))
    np.testing.assert_allclose(H @ du, -_tip_jacobian_fd(q).T @ f_hat, rtol=1e-6, atol=1e-12)


def test_observer_estimates_a_leak_as_the_share_of_pressure_lost():
    pf = _pf(**{"dist.leak_channel": 2, "dist.leak_gain": 0.7, "dist.leak_t": 0.0})
    _, _, theta, _, _ = _observe(pf)
    np.testing.assert_allclose(theta[3:], [0.0, 0.3, 0.0], atol=1e-3)
    np.testing.assert_allclose(theta[:3], 0.0, atol=1e-4)  # N


def test_observer_without_a_disturbance_estimates_nothing():
    _, _, theta, _, _ = _observe(_pf(), steps=300)
    np.testing.assert_allclose(theta, 0.0, atol=1e-9)


def test_observer_removes_most_of_the_payloads_error_on_e1():
    """E1, a payload at t = 5 s, the observer on the true state: the RMS error over the
    2 s after the event at least 50 % below the scenario's gains alone (measured 72 %),
    the nominal tracking before it no more than 10 % worse (measured 6 %)."""
    from softpcc.design.tuning.dob import response_metrics
    from softpcc.loop.scenario_run import run_scenario
    from softpcc.scenario import load_scenario
    from helpers import SCENARIOS

    rms, nominal = {}, {}
    for w in (0.0, 10.0):
        sc = load_scenario(SCENARIOS / "e1_payload.toml", overrides={
            "duration": 7.0, "estimator.kind": "true", "controller.dob_bandwidth": w})
        res = run_scenario(sc)
        m = response_metrics(res.t, res["err"], 5.0, sc.simulation.lead_in + sc.regulator.delay)
        rms[w], nominal[w] = m["rms_after_m"], m["nominal_rms_m"]
    assert rms[10.0] < 0.5 * rms[0.0], rms
    assert nominal[10.0] < 1.1 * nominal[0.0], nominal


def test_design_picks_a_bandwidth_within_the_nominal_limit_and_says_when_none_is():
    """On the true state 10 rad/s keeps E1's nominal within 10 % (measured 6 %); on the
    Kalman estimate 2 rad/s does not (measured 9.9x): the design says it is not met."""
    from softpcc.design.tuning.dob import design_dob
    from softpcc.errors import SoftPCCError
    from softpcc.scenario import load_scenario
    from helpers import SCENARIOS

    over = {"duration": 7.0}
    sc = load_scenario(SCENARIOS / "e1_payload.toml", overrides={**over, "estimator.kind": "true"})
    d = design_dob(sc, candidates=(10.0,))
    assert d.met and d.bandwidth == 10.0 and d.rows[0]["improvement"] > 0.5, d.rows
    sc = load_scenario(SCENARIOS / "e1_payload.toml", overrides=over)
    d = design_dob(sc, candidates=(2.0,))
    assert not d.met and d.rows[0]["nominal_ratio"] > 1.1, d.rows
    with pytest.raises(SoftPCCError, match="needs a disturbance"):
        design_dob(load_scenario(SCENARIOS / "e1_circle.toml"))
