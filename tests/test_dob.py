"""The disturbance observer (issue 23) against independent truths.

* The observer fed the plant's true states and the pressures its regulator model
  delivers estimates a constant tip push as the force applied (the plant FMU's model
  ``dist.push_force_*``), in the world frame, and its compensation is the pressure of
  ``J^T F`` with ``J`` the tip Jacobian by central differences of the forward kinematics.
* In closed loop (E1, a payload at t = 5 s, the true state fed to the observer), it
  removes a large share of the payload's error over the 2 s after the event.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from softpcc.loop.control import disturbance_observer_function, dob_state_size
from softpcc.model import plant as plant_mod
from softpcc.model.dynamics import dynamics
from softpcc.model.names import DISTURBANCE_PARAMETERS, disturbance_names
from softpcc.model.robot import make_robot

ROBOT = make_robot(1)
F = np.array([0.03, -0.02, 0.01])  # N on the tip, world frame
U = np.array([6e3, -2e3, 1e3])     # Pa, the command held


def _pf(**kw):
    d = {row[0]: row[3] for row in DISTURBANCE_PARAMETERS}
    d.update(kw)
    return np.concatenate([dynamics(ROBOT).p0, [d[n] for n in disturbance_names()]])


def _tip_jacobian_fd(q, eps=1e-7):
    dyn = dynamics(ROBOT)
    tip = lambda x: np.asarray(dyn.fk(x, dyn.p0)[0]).ravel()
    return np.stack([(tip(q + eps * e) - tip(q - eps * e)) / (2 * eps) for e in np.eye(len(q))], 1)


def test_observer_estimates_a_constant_tip_push_as_the_force_applied():
    dyn = dynamics(ROBOT)
    n, nu, h, n_delay = dyn.n, dyn.nu, 4e-3, 5
    step = plant_mod.plant_model(ROBOT).step
    pf = _pf(**{"dist.push_force_x": F[0], "dist.push_force_y": F[1],
                "dist.push_force_z": F[2], "dist.push_t": 0.0, "dist.push_duration": 1e9})
    B = disturbance_observer_function(ROBOT, dyn, n_delay)
    s = np.zeros(dob_state_size(dyn, n_delay))
    x = np.zeros(2 * n)
    par = [-math.expm1(-20.0 * h), math.exp(-h / 0.03), 0.0]
    o = 2 * n + 3 + (n_delay + 1) * nu  # where the regulator model's y_k sits in the state
    for k in range(300):
        y = s[o:o + nu].copy()  # the pressure the modelled regulator delivers over step k
        s = np.asarray(B(s, x[:n], x[n:], U, x[:n], par, h, dyn.p0)[0]).ravel()
        x = np.asarray(step(x, y, pf, h, k * h)[0]).ravel()
    f_hat = s[2 * n:2 * n + 3]
    np.testing.assert_allclose(f_hat, F, rtol=1e-6, atol=1e-9)
    # its compensation: the pressure of J^T F at the pose given, J by finite differences
    q = x[:n]
    du = np.asarray(B(s, q, x[n:], U, q, par, h, dyn.p0)[1]).ravel()
    H = np.asarray(dyn.H(dyn.p0))
    np.testing.assert_allclose(H @ du, -_tip_jacobian_fd(q).T @ f_hat, rtol=1e-6, atol=1e-12)


def test_observer_without_a_disturbance_estimates_no_force():
    """The nominal plant: the estimate stays at round-off (no model error to see)."""
    dyn = dynamics(ROBOT)
    n, nu, h, n_delay = dyn.n, dyn.nu, 4e-3, 5
    step = plant_mod.plant_model(ROBOT).step
    B = disturbance_observer_function(ROBOT, dyn, n_delay)
    s, x = np.zeros(dob_state_size(dyn, n_delay)), np.zeros(2 * n)
    par = [-math.expm1(-20.0 * h), math.exp(-h / 0.03), 0.0]
    o = 2 * n + 3 + (n_delay + 1) * nu
    worst = 0.0
    for k in range(200):
        y = s[o:o + nu].copy()
        s = np.asarray(B(s, x[:n], x[n:], U, x[:n], par, h, dyn.p0)[0]).ravel()
        x = np.asarray(step(x, y, _pf(), h, k * h)[0]).ravel()
        worst = max(worst, float(np.abs(s[2 * n:2 * n + 3]).max()))
    assert worst < 1e-9  # N; the push above is 1e-2 N


@pytest.mark.slow
def test_observer_removes_most_of_the_payloads_error_on_e1():
    """E1, a payload at t = 5 s, the observer on the true state: the RMS error over the
    2 s after the event at least 40 % below the scenario's gains alone (measured 53 %)."""
    from softpcc.bench.disturbance import response_metrics
    from softpcc.loop.scenario_run import run_scenario
    from softpcc.scenario import load_scenario
    from helpers import SCENARIOS

    rms = {}
    for w in (0.0, 10.0):
        sc = load_scenario(SCENARIOS / "e1_payload.toml", overrides={
            "duration": 7.0, "estimator.kind": "true", "controller.dob_bandwidth": w})
        res = run_scenario(sc)
        m = response_metrics(res.t, res["err"], 5.0, sc.simulation.lead_in + sc.regulator.delay)
        rms[w] = m["rms_after_m"]
    assert rms[10.0] < 0.6 * rms[0.0], rms
