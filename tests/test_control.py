"""The controller's pressure allocation and limits, and the sign of its feedback.

Independent truths: the unlimited pressures from a least-squares solve of
``H u = tau`` in NumPy (a second implementation of the allocation), the
definition of "keeps the bending direction" (the differential pressures are
a non-negative multiple of the unlimited ones), and a closed loop whose
outcome depends on the feedback sign.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from softpcc.loop.config import loop_config
from softpcc.loop import scenario_run
from softpcc.loop.control import control_function
from softpcc.model import dynamics
from softpcc.model import names as names_mod
from softpcc.model.robot import make_robot
from softpcc.scenario import load_scenario
from helpers import ROOT

E1 = ROOT / "scenarios" / "e1_circle.toml"


def _law(robot):
    dyn = dynamics.dynamics(robot)
    return dyn, control_function(robot, dyn)


def _call(law, dyn, q, u_ff):
    n = dyn.n
    z = np.zeros(n)
    u, tau = law(q, z, q, z, u_ff, z, z, dyn.p0)
    return u.full().ravel(), tau.full().ravel()


def _H(dyn, q):
    ins = {"q": q, "qd": np.zeros(dyn.n), "u": np.zeros(dyn.nu), "p": dyn.p0}
    return dyn.H.call({k: ins[k] for k in dyn.H.name_in()})[dyn.H.name_out(0)].full()


CASES = [  # unlimited pressures per bellow [kPa]: inside, common beyond, bending beyond, both
    (10.0, -20.0, 5.0),
    (90.0, 70.0, 80.0),
    (150.0, -140.0, 20.0),
    (-70.0, -150.0, -95.0),
    (200.0, 200.0, -60.0),
]


@pytest.mark.parametrize("u_kpa", CASES)
@pytest.mark.parametrize("n_segments", [1, 2])
def test_commands_stay_in_range_and_keep_the_bending_direction(u_kpa, n_segments):
    robot = make_robot(n_segments)
    dyn, law = _law(robot)
    q = np.zeros(dyn.n)
    q[1::3] = 3.0                                        # a bent pose: H is not symmetric
    want = np.tile(np.array(u_kpa) * 1e3, n_segments)    # feedforward only, no feedback
    u, tau = _call(law, dyn, q, want)
    # tau is H u_ff; the unlimited pressures from it by least squares
    H = _H(dyn, q)
    np.testing.assert_allclose(tau, H @ want, rtol=1e-12, atol=1e-12)
    free = np.linalg.lstsq(H, tau, rcond=None)[0]
    np.testing.assert_allclose(free, want, rtol=1e-9, atol=1e-6)
    for i in range(n_segments):
        ui, fi = u[3 * i:3 * i + 3], free[3 * i:3 * i + 3]
        assert np.all(ui >= robot.p_min - 1e-9) and np.all(ui <= robot.p_max + 1e-9)
        # the common pressure (strain) is the clipped mean
        assert ui.mean() == pytest.approx(np.clip(fi.mean(), robot.p_min, robot.p_max), abs=1e-9)
        # the differential pressures (bending) keep their direction: a multiple s in [0, 1]
        d_u, d_f = ui - ui.mean(), fi - fi.mean()
        s = d_u @ d_f / (d_f @ d_f)
        assert -1e-12 <= s <= 1 + 1e-12
        np.testing.assert_allclose(d_u, s * d_f, atol=1e-9 * max(1.0, abs(d_f).max()))
        inside = np.all(fi >= robot.p_min) and np.all(fi <= robot.p_max)
        if inside:
            np.testing.assert_allclose(ui, fi, rtol=1e-12, atol=1e-9)
        else:
            # scaled no more than needed: some bellow sits at a limit (unless only the
            # common part was clipped and the bending fits as it is)
            at_limit = np.isclose(ui, robot.p_min, atol=1e-6) | np.isclose(ui, robot.p_max, atol=1e-6)
            assert at_limit.any() or s == pytest.approx(1.0, abs=1e-12)


@pytest.fixture(scope="module")
def mismatched_hold(tmp_path_factory):
    """E1 holding a constant target with the paper's K + G feedforward computed on
    a model 30 % softer than the plant (plant a1, a4 x 1.3): open loop the robot
    stops short of the target by the mismatch."""
    text = E1.read_text()
    a, b = text.index("[trajectory]"), text.index("[ik]")
    text = text[:a] + '[trajectory]\nkind = "expr"\nx = 15\ny = 5\nz = 60\n\n' + text[b:]
    path = tmp_path_factory.mktemp("hold") / "hold.toml"
    path.write_text(text)

    def run(overrides):
        sc = load_scenario(path, overrides={"duration": 4.0, "controller.feedforward": ["K", "G"],
                                            **overrides})
        seg = sc.robot().segments[0]
        cfg = dataclasses.replace(loop_config(sc), plant_parameters={
            "seg1.a1": 1.3 * seg.a1, "seg1.a4": 1.3 * seg.a4})
        res = scenario_run.run_scenario(sc, None, cfg=cfg)
        return res, float(np.mean(res["err"][res.t >= 3.0]))
    return run


def test_feedback_of_the_right_sign_pulls_the_tip_to_the_target(mismatched_hold):
    _, e_open = mismatched_hold({"controller.feedback": False})
    res, e_fb = mismatched_hold({"controller.kp": 3000.0, "controller.kv": 60.0})
    assert res.summary["failed"] is None
    assert e_open > 3e-3                    # the mismatch is visible: several mm short
    # measured: 5.3 mm open loop, 2.1 mm with feedback (a flipped sign diverges)
    assert e_fb < 0.5 * e_open


def test_a_saturating_run_commands_only_pressures_in_range():
    """E1 with the pressure range cut to +-15 kPa (the stiffness kept as calibrated for
    +-60 kPa): unlimited, the law asks for up to 21.6 kPa, so the run saturates, and
    every command the controller sends (before the regulator's own clamp) is in range."""
    seg = make_robot(1).segments[0]
    stiffness = {f"robot.{k}": getattr(seg, k) for k in ("a1", "a2", "a4", "a5")}
    lim = 15e3
    sc = load_scenario(E1, overrides={"duration": 2.0, "robot.p_min": -lim, "robot.p_max": lim,
                                      **stiffness})
    res = scenario_run.run_scenario(sc, None)
    u = res.stack([c + "_cmd" for c in names_mod.input_names(sc.robot())])
    assert u.shape[1] == 3 and np.all(np.isfinite(u))
    assert np.all(u >= -lim - 1e-6) and np.all(u <= lim + 1e-6)
    at_limit = np.isclose(np.abs(u), lim, rtol=0, atol=1e-3).any(axis=1)
    assert at_limit.mean() > 0.3                          # it did saturate
