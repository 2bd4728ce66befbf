"""The closed loop: master algorithm, controller, estimator, scenarios (issue 4)."""

from __future__ import annotations

import dataclasses
import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from softpcc.loop import master as cosim
from softpcc.loop.config import loop_config
from softpcc.loop import scenario_run
from softpcc.model import dynamics
from softpcc.model import names as names_mod
from softpcc.errors import SoftPCCError
from softpcc.loop.estimation import StateEstimator
from softpcc.model.kinematics import kinematics
from softpcc.model.robot import make_robot
from softpcc.scenario import load_scenario
from helpers import ROOT

E1 = ROOT / "scenarios" / "e1_circle.toml"
S3 = ROOT / "scenarios" / "s3_circle_4seg_tip30_closed_loop.toml"


def run(path, overrides=None, **cfg_changes):
    sc = load_scenario(path, overrides=overrides or {})
    cfg = dataclasses.replace(loop_config(sc), **cfg_changes)
    return sc, scenario_run.run_scenario(sc, None, cfg=cfg)


def constant_target(tmp_path, x, y, z) -> Path:
    """E1 with its trajectory replaced by a constant target (mm)."""
    text = E1.read_text()
    a, b = text.index("[trajectory]"), text.index("[ik]")
    text = text[:a] + f'[trajectory]\nkind = "expr"\nx = {x}\ny = {y}\nz = {z}\n\n' + text[b:]
    path = tmp_path / "hold.toml"
    path.write_text(text)
    return path


@pytest.fixture(scope="module")
def e1_short():
    return run(E1, {"duration": 3.0})


def test_e1_tracks_within_a_tenth_of_a_millimetre(e1_short):
    sc, res = e1_short
    s = res.summary
    assert s["failed"] is None
    # the paper's hardware: < 3 mm; softpcc's target: <= 1 mm RMS after the transient
    assert s["rms_error_m"] < 1e-4
    assert s["max_error_m"] < 2e-4
    # every signal recorded on the control grid
    assert len(res.t) == int(round(3.0 * 250)) + 1
    for name in ("x", "err", "seg1.p1_cmd", "seg1.p3", "imu.roll", "cam.seg1.end.z",
                 "cam.seg1.visible", "q.seg1.kx", "q_hat.seg1.kx", "q_d.seg1.eps",
                 "q.seg1.ky_dot"):
        assert np.all(np.isfinite(res[name])), name
    assert set(s["fmus"]) == {"plant", "regulator", "imu", "camera"}


def test_delay_compensation_is_what_makes_e1_track(e1_short):
    _, ours = e1_short
    _, paper = run(ROOT / "scenarios" / "e1_circle_paper_controller.toml", {"duration": 3.0})
    # the paper's K + G feedforward without delay compensation lags the 1 Hz circle
    assert paper.summary["rms_error_m"] > 100 * ours.summary["rms_error_m"]
    assert paper.summary["rms_error_m"] > 5e-3


def test_regulator_delay_is_visible_in_the_pressures(e1_short):
    sc, res = e1_short
    u, p = res["seg1.p1_cmd"], res["seg1.p1"]
    h = 1.0 / 250.0
    # delivered pressure best matches the command shifted by delay + lag
    lags = np.arange(20, 45)
    err = [np.mean((p[60 + d:] - u[60:len(u) - d]) ** 2) for d in lags]
    best = lags[int(np.argmin(err))] * h
    assert sc.regulator.delay < best < sc.regulator.delay + 3 * sc.regulator.tau


def test_same_seed_same_results_bit_for_bit(e1_short):
    _, a = e1_short
    _, b = run(E1, {"duration": 3.0})
    for name in a.signals:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)
    _, c = run(E1, {"duration": 3.0, "sensors.camera.seed": 99})
    assert not np.array_equal(a["cam.seg1.end.x"], c["cam.seg1.end.x"])


def test_multirate_sensor_stepping_changes_nothing(e1_short):
    _, a = e1_short
    _, b = run(E1, {"duration": 3.0}, multirate=False)
    for name in a.signals:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)


def test_fmi2_fmi3_identical_and_me_agrees():
    _, cs2 = run(E1, {"duration": 1.5, "simulation.fmi_version": 2})
    _, cs3 = run(E1, {"duration": 1.5, "simulation.fmi_version": 3})
    _, me2 = run(E1, {"duration": 1.5, "simulation.interface": "me"})
    np.testing.assert_array_equal(cs2["x"], cs3["x"])
    np.testing.assert_array_equal(cs2["q.seg1.kx"], cs3["q.seg1.kx"])
    # model exchange under the master's RK4 vs the FMU's implicit midpoint
    for c in ("x", "y", "z"):
        assert np.max(np.abs(me2[c] - cs2[c])) < 2e-5
    assert cs3.summary["fmus"]["plant"]["fmi_version"].startswith("3")


def test_open_loop_settles_at_the_model_equilibrium(tmp_path):
    """Constant target, feedback off: the K + G feedforward holds the IK solution.

    The plant FMU must come to rest where the CasADi equilibrium solver puts
    the pressures that the controller commands.
    """
    path = constant_target(tmp_path, 15.0, -10.0, 58.0)
    ov = {"duration": 10.0, "controller.feedback": False, "controller.feedforward": ["K", "G"],
          "controller.delay_compensation": False, "sensors.imu.noise_std": 0.0,
          "sensors.camera.noise_std": 0.0}
    sc, res = run(path, ov)
    robot = sc.robot()
    dyn = dynamics.dynamics(robot)
    unames = names_mod.input_names(robot)
    u = res.stack([c + "_cmd" for c in unames])[-1]
    q_eq = dyn.equilibrium(u)
    q_end = res.stack(["q." + s for s in names_mod.state_names(robot)[:dyn.n]])[-1]
    np.testing.assert_allclose(q_end, q_eq, rtol=1e-5, atol=1e-6)
    # the (exact-arc) plant misses the target of the m = 6 polygon IK by the
    # polygon-arc gap of the IK configuration, and by nothing else
    x_ik = q_end * np.repeat([s.L0 for s in robot.segments], robot.n_ik)
    gap = np.linalg.norm(kinematics(robot, "arc").pose(x_ik)[0] - [0.015, -0.010, 0.058])
    assert 1e-6 < gap < 1e-4
    assert res["err"][-1] == pytest.approx(gap, rel=1e-3)
    np.testing.assert_allclose(res.stack(unames)[-1], u, rtol=1e-9, atol=1e-6)


def test_s3_four_planar_segments_track_the_circle():
    sc, res = run(S3, {"duration": 6.0})
    s = res.summary
    assert s["failed"] is None
    rel = res["err"] / np.linalg.norm(np.stack([res["x_d"], res["y_d"], res["z_d"]], 1), axis=1)
    after = res.t >= s["transient_s"]
    assert np.sqrt(np.mean(rel[after] ** 2)) < 0.05  # the paper: error norm < 12 %
    assert s["rms_error_m"] < 3e-3


def test_noise_free_estimator_reconstructs_the_state_exactly():
    rng = np.random.default_rng(4)
    for robot in (make_robot(1), make_robot(3, base="down"), make_robot(4, planar=True)):
        kin = kinematics(robot, "arc")
        k = robot.n_ik
        n = k * robot.n_segments
        L0 = np.repeat([s.L0 for s in robot.segments], k)
        est = StateEstimator(robot, 0.004, camera_std=0.0, imu_std=0.0)
        for step in range(5):
            x = rng.uniform(-0.8, 0.8, n)
            x[::k] *= 0.006
            p, R, ends = kin.pose(x)
            yaw = np.arctan2(R[1, 0], R[0, 0])
            pitch = np.arcsin(-R[2, 0])
            roll = np.arctan2(R[2, 1], R[2, 2])
            est.step(ends, np.ones(robot.n_segments), np.array([roll, pitch, yaw]))
            np.testing.assert_allclose(est.q, x / L0, atol=1e-9)


def test_unreachable_trajectory_is_a_clear_error(tmp_path):
    path = constant_target(tmp_path, 0.0, 0.0, 200.0)
    sc = load_scenario(path, overrides={"duration": 1.0})
    with pytest.raises(SoftPCCError, match=r"out of the robot's reach"):
        scenario_run.run_scenario(sc, None)
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "softpcc.cli", "run", str(path), "--out", str(out)],
                          capture_output=True, text=True, cwd=ROOT)
    assert proc.returncode == 2
    assert len(proc.stderr.strip().splitlines()) == 1 and "reach" in proc.stderr
    assert not out.exists()  # nothing half-written


def test_missing_and_incompatible_fmus_are_clear_errors(tmp_path, e1_short):
    sc, res = e1_short
    fm = dict((k, Path(v["file"])) for k, v in res.summary["fmus"].items())
    with pytest.raises(SoftPCCError, match="FMU not found"):
        scenario_run.run_scenario(sc, None, fmus={**fm, "plant": tmp_path / "nope.fmu"})
    with pytest.raises(SoftPCCError, match="no variable named"):
        scenario_run.run_scenario(sc, None, fmus={**fm, "plant": fm["camera"]})


def test_failing_fmu_keeps_the_record_and_says_so(tmp_path):
    """A step the plant cannot take (tolerance 0): error message, partial results written."""
    sc = load_scenario(E1, overrides={"duration": 2.0})
    cfg = dataclasses.replace(loop_config(sc), plant_parameters={"step_tol": 0.0})
    res = scenario_run.run_scenario(sc, tmp_path, cfg=cfg)
    failed = res.summary["failed"]
    assert "softpcc_plant_1seg3d" in failed and "residual" in failed
    t_fail = float(re.search(r"doStep failed at t = (\S+) s", failed).group(1))
    assert t_fail < 0.1  # the first step that moves cannot meet a zero tolerance
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["failed"] == failed
    rows = (tmp_path / "results.csv").read_text().splitlines()[2:]  # after header, units
    assert len(rows) == res.summary["steps"]
    assert float(rows[-1].split(",")[0]) == pytest.approx(t_fail)  # recorded up to the failure


def test_divergence_is_detected():
    """The criterion: a tip error beyond the robot's length, or a non-finite record."""
    robot = make_robot(1)
    assert cosim.divergent({"max_error_m": 0.1}, robot)
    assert cosim.divergent({"max_error_m": float("nan")}, robot)
    assert not cosim.divergent({"max_error_m": 0.01}, robot)


def test_cli_run_writes_results_with_units(tmp_path):
    out = tmp_path / "e1"
    cmd = [sys.executable, "-m", "softpcc.cli", "run", str(E1), "--out", str(out), "--quiet",
           "--set", "duration=1"]
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    head = (out / "results.csv").read_text().splitlines()[:2]
    cols, units = head[0].split(","), head[1].removeprefix("# units: ").split(",")
    unit = dict(zip(cols, units))
    assert unit["t"] == "s" and unit["x"] == "m" and unit["seg1.p1_cmd"] == "Pa"
    assert unit["q.seg1.kx"] == "1/m" and unit["imu.roll"] == "rad"
    s = json.loads((out / "summary.json").read_text())
    for key in ("rms_error_m", "max_error_m", "final_error_m", "sim_time_s", "wall_time_s",
                "realtime_factor", "fmus"):
        assert key in s
    for fig in ("tracking.png", "error.png", "pressures.png", "states.png"):
        assert (out / fig).stat().st_size > 1000


# ---------------------------------------------------------------- camera timing in the loop

# frame rates and latencies whose capture and delivery instants never fall on
# the 4 ms control grid within the run (so "the first step at or after" is
# unambiguous): 31 Hz and 27 Hz frames, latencies below and above one frame
CAMERA_TIMINGS = [(31.0, 0.0517), (31.0, 0.0131), (27.0, 0.0905)]


@pytest.mark.parametrize("fps, latency", CAMERA_TIMINGS)
def test_camera_frames_reach_the_loop_at_capture_plus_latency(fps, latency):
    """Noise-free camera in the closed loop: the recorded measurement is, at every
    control step, the marker position the plant reported at the step in which
    the latest delivered frame was captured (the camera's input is held over a
    step, Jacobi), a frame being delivered at the first step at or after its
    capture + latency."""
    duration = 0.9
    _, res = run(E1, {"duration": duration, "sensors.camera.noise_std": 0.0,
                      "sensors.camera.rate_hz": fps, "sensors.camera.latency": latency})
    h = 1.0 / 250.0
    meas, truth = res["cam.seg1.end.x"], res["x"]      # one segment: its end is the tip
    captures = np.arange(1, int(duration * fps) + 1) / fps
    deliveries = captures + latency
    instants = np.concatenate([captures, deliveries])
    assert np.all(np.abs(instants / h - np.round(instants / h)) > 1e-6)
    k_deliver = np.ceil(deliveries / h).astype(int)    # first step at or after delivery
    k_capture = np.ceil(captures / h).astype(int) - 1  # the step whose interval holds it
    # the frame captured at t = 0 (the start pose) until the first delivery
    want = np.full(len(res.t), truth[0])
    for kd, kc in zip(k_deliver, k_capture):
        want[kd:] = truth[kc]
    np.testing.assert_array_equal(meas, want)
    assert len(np.unique(want[k_deliver[k_deliver < len(want)]])) > 10  # the robot moves


@pytest.mark.parametrize("fps, latency, imu_hz", [(31.0, 0.0517, 100.0), (27.0, 0.0905, 77.0),
                                                  (50.0, 0.0, 250.0), (30.0, 0.2, 40.0)])
def test_multirate_stepping_is_bit_identical_at_other_rates_and_latencies(fps, latency, imu_hz):
    ov = {"duration": 1.0, "sensors.camera.rate_hz": fps, "sensors.camera.latency": latency,
          "sensors.imu.rate_hz": imu_hz}
    _, a = run(E1, ov)
    _, b = run(E1, ov, multirate=False)
    for name in a.signals:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)
