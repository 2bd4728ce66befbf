"""The task-space outer loop (issue 23, item 4): the camera's tip error through the IK's Jacobian.

Why (issue 23): the controller's feedback acts on the PCC-model estimate of the
configuration and cannot see the task-space error the camera measures; with the
paper's gains (kp = 0) a payload's sag stays for ever.  The law's parts are checked
against finite differences and the forward kinematics; the python-control design's
margins against a gain just above it; and in co-simulation the outer loop removes
the steady error a payload leaves.
"""

from __future__ import annotations

import numpy as np
import pytest
from helpers import ROOT

E1_PAYLOAD = ROOT / "scenarios" / "e1_payload.toml"


@pytest.fixture(scope="module")
def e1():
    from softpcc.loop.config import loop_config
    from softpcc.loop.scenario_run import scenario_reference
    from softpcc.model.dynamics import dynamics
    from softpcc.scenario import load_scenario

    sc = load_scenario(E1_PAYLOAD, overrides={"duration": 3.0})
    cfg = loop_config(sc)
    return sc, cfg, scenario_reference(sc, cfg), dynamics(sc.robot())


def _T(e1):
    from softpcc.loop.control import task_space_function

    sc, _, _, dyn = e1
    return task_space_function(sc.robot(), dyn, sc.ik.model)


def test_correction_moves_the_tip_by_the_asked_amount(e1):
    """Static (zero rates): FK(q + dq) - FK(q) = v to first order; H du = d(K+G)/dq dq."""
    from softpcc.model.kinematics import kinematics

    sc, _, ref, dyn = e1
    robot = sc.robot()
    L0 = robot.segments[0].L0
    kin = kinematics(robot, sc.ik.model)
    q = ref.q[500]
    z0 = np.zeros(3)
    e = np.array([2e-5, -1e-5, 3e-5])  # the azimuth frame at p_cap = FK(q) takes it as it is
    p = kin.pose(L0 * q)[0]
    h = 4e-3
    dq, du, zn = (np.asarray(x).ravel() for x in _T(e1)(q, q, q, h, e, p, 1, z0, 0.0, 1.0,
                                                          1.0, dyn.p0))
    assert np.allclose(np.linalg.norm(zn), np.linalg.norm(e), rtol=1e-2)  # dt e, turned
    # radial and tangential fade near the axis: r^2 / (r^2 + TASK_AXIS_RADIUS^2)
    from softpcc.loop.control import TASK_AXIS_RADIUS
    r2 = p[0] ** 2 + p[1] ** 2
    fade = np.array([1.0, 1.0, 0.0]) * r2 / (r2 + TASK_AXIS_RADIUS ** 2) + np.array([0, 0, 1.0])
    moved = kin.pose(L0 * (q + dq))[0] - p
    assert np.allclose(moved, fade * e, atol=1e-3 * np.linalg.norm(e))
    F = lambda x: dyn.gravity(x) + dyn.stiffness(x)
    assert np.allclose(dyn.input_matrix() @ du, F(q + dq) - F(q), rtol=1e-3, atol=1e-9)
    zero = [np.asarray(x).ravel() for x in _T(e1)(ref.q[499], q, ref.q[501], h, e, p, 1, z0,
                                                   0.0, 0.0, 1.0, dyn.p0)][:2]
    assert all(np.all(x == 0) for x in zero)  # no gain, no correction: bit for bit


def test_correction_rates_are_its_derivatives_along_the_reference(e1):
    """du = M dq'' + D dq' + d(K+G)/dq dq, with dq', dq'' the derivatives in time of the
    correction at rest in the azimuth frame (on a finer grid than the law's rows)."""
    sc, cfg, ref, dyn = e1
    h = cfg.step
    T = _T(e1)
    w = np.array([1e-3, 0.5e-3, 0.2e-3])
    p_cap = np.array([1.0, 0.0, 0.0])  # azimuth 0: e_local = e
    k = 400
    row = lambda j: ref.q[j - 1:j + 2]
    du = np.asarray(T(*row(k), h, w, p_cap, 1, np.zeros(3), 0.0, 1.0, 1.0, dyn.p0)[1]).ravel()
    # dq at t_k and t_k +- h/2 (the reference interpolated by its own rates): half the step
    qm = lambda s: ref.q[k] + s * ref.qd[k] + 0.5 * s * s * ref.qdd[k]
    dqs = [np.asarray(T(qm(s), qm(s), qm(s), h, w, p_cap, 1, np.zeros(3), 0.0, 1.0, 1.0,
                        dyn.p0)[0]).ravel() for s in (-h / 2, 0.0, h / 2)]
    rate, acc = (dqs[2] - dqs[0]) / h, (dqs[2] - 2 * dqs[1] + dqs[0]) / (h / 2) ** 2
    q = ref.q[k]
    F = lambda x: dyn.gravity(x) + dyn.stiffness(x)
    tau = dyn.mass_matrix(q) @ acc + dyn.damping(rate) + F(q + dqs[1]) - F(q)
    assert np.allclose(dyn.input_matrix() @ du, tau, rtol=2e-2, atol=1e-9)
    # on the bending coordinates the rate's damping outweighs the stiffness: a static-only
    # correction would meet the robot's phase at the path's speed
    bend = slice(1, 3)
    assert np.linalg.norm(dyn.damping(rate)[bend]) > np.linalg.norm((F(q + dqs[1]) - F(q))[bend])


def test_each_frame_is_compared_with_the_reference_where_it_was_captured(e1):
    from softpcc.loop.master import _capture_steps

    _, cfg, _, _ = e1
    K, h = 750, cfg.step
    fps, lat = cfg.camera["frame_rate"], cfg.camera["latency"]
    cap = _capture_steps(cfg, K)
    k = np.nonzero(cap >= 0)[0]
    assert 0.9 * K * h * fps < len(k) <= K * h * fps + 2
    c = np.round((cap[k] + 1) * h * fps) / fps  # the capture instant in (t_m, t_m + h]
    assert np.all((c > cap[k] * h - 1e-12) & (c <= (cap[k] + 1) * h + 1e-12))
    assert np.all(k * h >= c + lat - 1e-9) and np.all(k * h < c + lat + h + 1e-9)


def test_design_meets_the_margins_and_a_larger_gain_does_not(e1):
    from softpcc.design.tuning.linear import (azimuth_rates, design_task_space, loop_model_of,
                                             scenario_operating_points, tip_jacobians)

    sc, cfg, _, _ = e1
    lm = loop_model_of(cfg)
    ops = scenario_operating_points(sc, 3, cfg)[1:]
    J = tip_jacobians(sc.robot(), ops, sc.ik.model)
    om = azimuth_rates(sc, ops)
    assert om == pytest.approx([6.0, 6.0], rel=1e-6)  # E1's circle, 6 rad/s round the axis
    cam = sc.sensors.camera
    d = design_task_space(ops, lm, cfg.controller.kp, cfg.controller.kv, J, cam.latency,
                          cam.rate_hz, azimuth_rates=om)
    assert d.ki > 0 and d.pm_deg >= 45 and d.gm_db >= 6
    i = [s["ki"] for s in d.scanned].index(d.ki)
    assert not d.scanned[i + 1]["meets"]
    # the camera's latency and hold are in the loop: without them, more phase margin
    d0 = design_task_space(ops, lm, cfg.controller.kp, cfg.controller.kv, J, 0.0, 1e4,
                           ki_grid=[d.ki], azimuth_rates=om)
    assert d0.pm_deg > d.pm_deg + 2
    # the rotating frame is in it too: without it the design allows more than rings (1.26/s)
    d_still = design_task_space(ops, lm, cfg.controller.kp, cfg.controller.kv, J, cam.latency,
                                cam.rate_hz)
    assert d_still.ki > 1.2 > d.ki


def test_outer_loop_removes_the_payloads_steady_error():
    """E1 with the payload at 2 s, the paper's gains: the sag stays without the outer loop;
    with it (the designed gain, 0.79/s) the error of the last second is under a third."""
    import dataclasses

    from softpcc.loop.config import loop_config
    from softpcc.loop.scenario_run import run_scenario
    from softpcc.scenario import load_scenario

    sc = load_scenario(E1_PAYLOAD, overrides={"duration": 7.0, "disturbance.payload_t": 2.0})
    cfg = loop_config(sc)
    errs = {}
    for ki in (0.0, 0.79):
        res = run_scenario(sc, cfg=dataclasses.replace(cfg, task_space=(0.0, ki)))
        assert res.summary["failed"] is None
        last = res.t >= 6.0
        errs[ki] = float(np.sqrt(np.mean(res["err"][last] ** 2)))
    assert errs[0.0] > 1e-3  # millimetres of sag the paper's gains never see
    assert errs[0.79] < errs[0.0] / 3
