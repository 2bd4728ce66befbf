"""Behaviour of the regulator, IMU and camera FMUs, measured from simulations."""

from __future__ import annotations

import ctypes
import math
import sys
from pathlib import Path

import numpy as np
import pytest
from fmpy import simulate_fmu

from softpcc.model import names as names_mod

sys.path.insert(0, str(Path(__file__).parent))
from toy_model import built_fmu  # noqa: E402

TYPES = ("CoSimulation", "ModelExchange")


def _step_input(names, t_step, before, after, stop):
    dt = [("time", float)] + [(n, float) for n in names]
    rows = [(0.0, *before), (t_step, *before), (t_step, *after), (stop, *after)]
    return np.array(rows, dtype=dt)


def _sim(fmu, ft="CoSimulation", stop=1.0, dt=1e-3, **kw):
    """Simulate; model-exchange results are reduced to the output grid (fmpy
    also records before and after each event: keep the value after it)."""
    r = simulate_fmu(str(fmu), fmi_type=ft, stop_time=stop, output_interval=dt,
                     step_size=dt, **kw)
    grid = np.arange(round(stop / dt) + 1) * dt
    idx = [np.nonzero(np.abs(r["time"] - t) < 1e-9)[0][-1] for t in grid]
    return r[idx]


# ---- regulator -----------------------------------------------------------------

T_STEP = 0.2005                    # between two 1 kHz samples: sampled at 0.201


def _reg_step(ft="CoSimulation", version=2, p_to=1e4, stop=0.6, **params):
    sig = _step_input(["seg1.p1_cmd"], T_STEP, [0.0], [p_to], stop)
    return _sim(built_fmu("regulator", version, 1), ft, stop=stop, input=sig,
                start_values=params)


@pytest.mark.parametrize("ft", TYPES)
@pytest.mark.parametrize("delay", [0.1, 0.125, 0.15])
def test_regulator_delay(ft, delay):
    r = _reg_step(ft, delay=delay)
    onset = r["time"][np.argmax(r["seg1.p1"] > 1.0)]
    # the command is sampled at 0.201; the output moves one output step later
    assert onset - 0.201 == pytest.approx(delay + 1e-3, abs=1.5e-3)


@pytest.mark.parametrize("ft", TYPES)
@pytest.mark.parametrize("delay, fs", [(0.1, 1000.0), (0.125, 1000.0), (0.12, 250.0),
                                       (0.012, 250.0)])
def test_regulator_delay_is_exact_in_samples(ft, delay, fs):
    """The whole step response against the analytic one of a delay of exactly
    D = delay * fs samples followed by the first-order lag: the command
    sampled at the first sample after the step reaches the lag D samples
    later.  One sample more or less moves the onset by 1/fs, an error of
    p_to (1 - exp(-1 / (fs tau))) -- several per cent here."""
    tau, p_to = 0.02, 1e4
    r = _reg_step(ft, delay=delay, tau=tau, rate_limit=1e12, sample_rate=fs, p_to=p_to,
                  stop=0.2 + delay + 0.1)
    t, p = r["time"], r["seg1.p1"]
    t_sample = math.ceil(T_STEP * fs) / fs              # the first sample after the step
    t_on = t_sample + round(delay * fs) / fs
    want = np.where(t > t_on, p_to * (1.0 - np.exp(-np.maximum(t - t_on, 0.0) / tau)), 0.0)
    # co-simulation integrates the lag exactly; model exchange to fmpy's solver tolerance
    tol = 1e-9 * p_to if ft == "CoSimulation" else 2e-3 * p_to
    assert np.max(np.abs(p - want)) < tol


@pytest.mark.parametrize("ft", TYPES)
@pytest.mark.parametrize("tau", [0.01, 0.02, 0.05])
def test_regulator_first_order_time_constant(ft, tau):
    r = _reg_step(ft, delay=0.0, tau=tau, rate_limit=1e12, stop=0.2 + 10 * tau)
    t, p = r["time"], r["seg1.p1"]
    t0 = 0.201                      # sample instant of the step
    sel = (t > t0 + 0.2 * tau) & (t < t0 + 3 * tau)
    est = -(t[sel] - t0) / np.log(1 - p[sel] / 1e4)
    assert np.median(est) == pytest.approx(tau, rel=0.02)
    assert p[-1] == pytest.approx(1e4, rel=1e-3)


@pytest.mark.parametrize("ft", TYPES)
def test_regulator_second_order_overshoot(ft):
    zeta = 0.3
    r = _reg_step(ft, delay=0.0, order=2, tau=0.01, zeta=zeta, rate_limit=1e12, stop=0.5)
    overshoot = r["seg1.p1"].max() / 1e4 - 1
    assert overshoot == pytest.approx(math.exp(-math.pi * zeta / math.sqrt(1 - zeta ** 2)),
                                      rel=0.03)


@pytest.mark.parametrize("ft", TYPES)
def test_regulator_saturation(ft):
    hi = _reg_step(ft, p_to=1e5, stop=0.6)
    assert hi["seg1.p1"][-1] == pytest.approx(60e3, rel=1e-4)
    lo = _reg_step(ft, p_to=-1e5, stop=0.6)
    assert lo["seg1.p1"][-1] == pytest.approx(-60e3, rel=1e-4)
    custom = _reg_step(ft, p_to=1e5, stop=0.6, p_min=-20e3, p_max=30e3)
    assert custom["seg1.p1"][-1] == pytest.approx(30e3, rel=1e-4)
    assert custom["seg1.p1"].max() <= 30e3 * (1 + 1e-9)


@pytest.mark.parametrize("ft", TYPES)
@pytest.mark.parametrize("rate", [1e5, 4e5])
def test_regulator_rate_limit(ft, rate):
    r = _reg_step(ft, delay=0.0, tau=1e-3, rate_limit=rate, p_to=40e3, stop=0.9)
    t, p = r["time"], r["seg1.p1"]
    sel = (p > 0.25 * 40e3) & (p < 0.75 * 40e3)
    slope = np.polyfit(t[sel], p[sel], 1)[0]
    assert slope == pytest.approx(rate, rel=0.01)


def test_regulator_defaults_and_channels_independent():
    sig = _step_input(["seg1.p1_cmd", "seg1.p2_cmd", "seg1.p3_cmd"], T_STEP, [0, 0, 0],
                      [1e4, -2e4, 0], 0.6)
    r = _sim(built_fmu("regulator", 3, 3), stop=0.6, input=sig)
    assert r["seg1.p1"][-1] == pytest.approx(1e4, rel=1e-4)
    assert r["seg1.p2"][-1] == pytest.approx(-2e4, rel=1e-4)
    assert np.all(r["seg1.p3"] == 0)
    # default delay 0.125 s: nothing before 0.201 + 0.125
    assert np.all(r["seg1.p1"][r["time"] < 0.326] == 0)


def test_regulator_cs_me_fmi2_fmi3_agree():
    res = {(v, ft): _reg_step(ft, v, order=2, zeta=0.5, rate_limit=5e5, stop=0.5)
           for v in (2, 3) for ft in TYPES}
    for ft in TYPES:
        np.testing.assert_array_equal(res[(2, ft)]["seg1.p1"], res[(3, ft)]["seg1.p1"])
    np.testing.assert_allclose(res[(2, "CoSimulation")]["seg1.p1"],
                               res[(2, "ModelExchange")]["seg1.p1"], atol=1e4 * 1e-3)


def test_regulator_starts_at_rest():
    r = _sim(built_fmu("regulator", 2, 1), stop=0.3, start_values={"seg1.p1": 5e3,
                                                                   "seg1.p1_cmd": 5e3})
    np.testing.assert_allclose(r["seg1.p1"], 5e3, rtol=1e-12)


def _controller_commands(stop, rate=250.0, seed=1, offset=5e-4):
    """A sampled controller's command: a random walk of 3 pressures, new every 1/rate s
    (at k/rate + offset), steps of 2 kPa std (beyond the 2 kPa a 1 kHz sample may move
    at the default rate limit, and up to the saturation)."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, stop, 1.0 / rate) + offset
    return t, np.cumsum(rng.normal(0.0, 2e3, (len(t), 3)), axis=0)


def _me_fixed_grid(sample_events, stop=1.0, h=2.5e-4):
    """The 3-channel regulator (FMI 2, model exchange) under an importer of its own:
    explicit Euler on a fixed grid holding every sample instant, the controller's
    commands set in Continuous-Time Mode at the grid point they fall on, events at
    the FMU's time events only.  Returns (times, delivered pressures, event count)."""
    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Model

    path = built_fmu("regulator", 2, 3)
    md = read_model_description(str(path))
    fmu = FMU2Model(guid=md.guid, unzipDirectory=extract(str(path)),
                    modelIdentifier=md.modelExchange.modelIdentifier, instanceName="reg")
    fmu.instantiate()
    vr = {v.name: v.valueReference for v in md.modelVariables}
    fmu.setupExperiment(startTime=0.0)
    fmu.setInteger([vr["sample_events"]], [sample_events])
    fmu.enterInitializationMode()
    fmu.exitInitializationMode()
    cmd_vr = [vr[f"seg1.p{i}_cmd"] for i in (1, 2, 3)]
    out_vr = [vr[f"seg1.p{i}"] for i in (1, 2, 3)]
    t_cmd, cmds = _controller_commands(stop)
    n_events, nx = 0, md.numberOfContinuousStates

    def events():
        r = fmu.newDiscreteStates()
        while r[0]:
            r = fmu.newDiscreteStates()
        fmu.enterContinuousTimeMode()
        return r[5] if r[4] else np.inf

    t_next = events()
    xs, dxs = (ctypes.c_double * nx)(), (ctypes.c_double * nx)()
    times, p = [], []
    for k in range(round(stop / h) + 1):
        t = k * h
        due = np.flatnonzero(np.abs(t_cmd - t) < 1e-12)
        if due.size:
            fmu.setReal(cmd_vr, list(cmds[due[0]]))
        times.append(t)
        p.append(fmu.getReal(out_vr))
        fmu.getContinuousStates(xs, nx)
        fmu.getDerivatives(dxs, nx)
        for i in range(nx):
            xs[i] += h * dxs[i]
        fmu.setTime(t + h)
        fmu.setContinuousStates(xs, nx)
        if t + h >= t_next - 1e-12:
            fmu.enterEventMode()
            n_events += 1
            t_next = events()
    fmu.terminate()
    fmu.freeInstance()
    return np.array(times), np.array(p), n_events


def test_regulator_me_events_only_where_the_set_point_changes():
    """sample_events = on_change gives the trajectory of a time event at
    every sample bit for bit -- the same importer, commands changing between samples,
    the rate limit and the saturation active -- with fewer events: only where the
    delayed set point moves (here ~650 of 1000 a second: the commands change at
    250 Hz and the rate limit spreads some steps over several samples)."""
    t, every, n_every = _me_fixed_grid(sample_events=0)
    _, lazy, n_lazy = _me_fixed_grid(sample_events=1)
    assert np.ptp(every) > 5e4 and np.abs(every).max() == pytest.approx(6e4, rel=1e-3)
    np.testing.assert_array_equal(lazy, every)
    assert n_every == 1000
    assert n_lazy < 0.75 * n_every


def test_regulator_me_at_rest_has_one_event_per_delay():
    """A constant command: no set point moves, so a time event only every D samples
    (a command set between events reaches the set point no earlier), 8 in a second at
    the default 125 ms delay (was 1000)."""
    from fmpy import read_model_description, extract, instantiate_fmu, simulate_fmu

    path = str(built_fmu("regulator", 3, 1))
    md = read_model_description(path)
    d = extract(path)
    fmu = instantiate_fmu(d, md, fmi_type="ModelExchange")
    n = [0]
    enter = fmu.enterEventMode
    fmu.enterEventMode = lambda *a, **k: (n.__setitem__(0, n[0] + 1), enter(*a, **k))[1]
    rest = {"seg1.p1": 2e4, "seg1.p1_cmd": 2e4, "sample_events": 1}  # on_change
    r = simulate_fmu(d, model_description=md, fmu_instance=fmu, fmi_type="ModelExchange",
                     stop_time=1.0, output_interval=1e-2, start_values=rest, output=["seg1.p1"])
    fmu.freeInstance()
    assert n[0] == 7            # at 0.125, ..., 0.875 (FMPy ends at 1.0 before its event)
    np.testing.assert_array_equal(r["seg1.p1"], 2e4)


@pytest.mark.parametrize("version", (2, 3))
def test_regulator_me_on_change_matches_every_sample_in_fmpy(version):
    """FMPy's CVODE with the commands as input steps (set in Event Mode at FMPy's input
    events): on_change and every_sample agree to the solver's tolerance (measured 2.4e-4
    Pa of 90 kPa at rtol 1e-10)."""
    t_cmd, cmds = _controller_commands(1.0)
    rows = [(0.0, 0.0, 0.0, 0.0)]
    prev = np.zeros(3)
    for tk, c in zip(t_cmd, cmds):
        rows += [(tk, *prev), (tk, *c)]
        prev = c
    rows.append((1.0, *prev))
    sig = np.array(rows, dtype=[("time", float)] + [(f"seg1.p{i}_cmd", float) for i in (1, 2, 3)])
    res = {se: _sim(built_fmu("regulator", version, 3), "ModelExchange", stop=1.0, input=sig,
                    relative_tolerance=1e-10, start_values={"sample_events": se})
           for se in (0, 1)}
    for i in (1, 2, 3):
        assert np.ptp(res[0][f"seg1.p{i}"]) > 1e4
        np.testing.assert_allclose(res[1][f"seg1.p{i}"], res[0][f"seg1.p{i}"], rtol=0, atol=0.05)


# ---- IMU -----------------------------------------------------------------------

def _rot_zyx(roll, pitch, yaw):
    cr, sr, cp, sp, cy, sy = (math.cos(roll), math.sin(roll), math.cos(pitch),
                              math.sin(pitch), math.cos(yaw), math.sin(yaw))
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    return Rz @ Ry @ Rx


ANGLES = (0.1, -0.2, 0.3)


def _imu(ft="CoSimulation", version=2, stop=20.0, dt=0.01, omega=(0, 0, 0), **params):
    R = _rot_zyx(*ANGLES).ravel()
    start = dict(zip(names_mod.tip_rotation_names(), map(float, R)))
    start.update(zip(names_mod.tip_angular_velocity_names(), map(float, omega)))
    start.update(params)
    return _sim(built_fmu("imu", version), ft, stop=stop, dt=dt, start_values=start)


def test_imu_noise_bias_statistics():
    std = 0.02
    r = _imu(noise_std=std, quant_step=0.0, bias_pitch=0.05, stop=30.0)
    for name, true in zip(("roll", "pitch", "yaw"), ANGLES):
        x = r["imu." + name][1:]
        n = len(x)
        bias = 0.05 if name == "pitch" else 0.0
        assert abs(x.mean() - true - bias) < 4 * std / math.sqrt(n)
        assert x.std() == pytest.approx(std, rel=4 / math.sqrt(2 * n) + 0.01)
    # samples are independent: lag-1 autocorrelation ~ 0
    e = r["imu.roll"] - ANGLES[0]
    assert abs(np.corrcoef(e[:-1], e[1:])[0, 1]) < 0.1


def test_imu_noise_free_convention_and_quantisation():
    lsb = math.radians(1 / 16)
    r = _imu(noise_std=0.0, rate_noise_std=0.0, stop=0.1)
    for name, true in zip(("roll", "pitch", "yaw"), ANGLES):
        x = r["imu." + name]
        np.testing.assert_allclose(x / lsb, np.round(x / lsb), atol=1e-9)   # on the LSB grid
        assert np.all(np.abs(x - true) <= lsb / 2 + 1e-12)
        assert np.all(x != true)
    exact = _imu(noise_std=0.0, rate_noise_std=0.0, quant_step=0.0, stop=0.1)
    for name, true in zip(("roll", "pitch", "yaw"), ANGLES):
        np.testing.assert_allclose(exact["imu." + name], true, atol=1e-12)


@pytest.mark.parametrize("frame", [0, 1])
def test_imu_euler_rates(frame):
    # body rates -> ZYX Euler rates (formula in fmus/models/imu/model.c)
    w = (0.3, -0.2, 0.5)
    w_in = w if frame == 0 else tuple(_rot_zyx(*ANGLES) @ np.array(w))
    r = _imu(noise_std=0.0, rate_noise_std=0.0, quant_step=0.0, rate_quant_step=0.0,
             stop=0.05, omega=w_in, omega_frame=frame)
    roll, pitch, _ = ANGLES
    p, q, rr = w
    ref = (p + (q * math.sin(roll) + rr * math.cos(roll)) * math.tan(pitch),
           q * math.cos(roll) - rr * math.sin(roll),
           (q * math.sin(roll) + rr * math.cos(roll)) / math.cos(pitch))
    for name, val in zip(("roll_rate", "pitch_rate", "yaw_rate"), ref):
        np.testing.assert_allclose(r["imu." + name], val, atol=1e-12)


@pytest.mark.parametrize("ft", TYPES)
def test_imu_zero_order_hold_at_sample_rate(ft):
    r = _imu(ft, stop=0.5, dt=1e-3, sample_rate=50.0)
    x = r["imu.roll"]
    changes = r["time"][1:][np.diff(x) != 0]
    # changes only at multiples of 1/50 s
    np.testing.assert_allclose(np.round(changes * 50), changes * 50, atol=1e-6)
    assert len(changes) >= 20


def test_imu_seed_determinism():
    a = _imu(stop=2.0, seed=7)
    b = _imu(stop=2.0, seed=7)
    c = _imu(stop=2.0, seed=8)
    for name in ("roll", "pitch", "yaw", "roll_rate"):
        np.testing.assert_array_equal(a["imu." + name], b["imu." + name])
    assert np.any(a["imu.roll"] != c["imu.roll"])


def test_imu_cs_me_fmi2_fmi3_identical():
    res = [_imu(ft, v, stop=1.0, dt=1e-3) for v in (2, 3) for ft in TYPES]
    for other in res[1:]:
        for name in ("roll", "pitch", "yaw", "yaw_rate"):
            np.testing.assert_array_equal(res[0]["imu." + name], other["imu." + name])


# ---- camera --------------------------------------------------------------------

def _cam(ft="CoSimulation", version=2, stop=20.0, dt=1 / 30, positions=((0.1, 0.2, 0.3),),
         sig=None, **params):
    n = len(positions)
    start = {f"seg{i+1}.end.{ax}": float(positions[i][j])
             for i in range(n) for j, ax in enumerate("xyz")}
    start.update(params)
    return _sim(built_fmu("camera", version, n), ft, stop=stop, dt=dt, start_values=start,
                input=sig)


def test_camera_noise_statistics():
    std = 3e-4
    r = _cam(stop=40.0)
    for ax, true in zip("xyz", (0.1, 0.2, 0.3)):
        x = r[f"cam.seg1.end.{ax}"][2:]
        n = len(x)
        assert abs(x.mean() - true) < 4 * std / math.sqrt(n)
        assert x.std() == pytest.approx(std, rel=4 / math.sqrt(2 * n) + 0.01)
    assert np.all(r["cam.seg1.visible"] == 1)


@pytest.mark.parametrize("ft", TYPES)
@pytest.mark.parametrize("latency", [0.0, 1 / 30, 0.1])
def test_camera_latency_and_frame_rate(ft, latency):
    sig = _step_input(["seg1.end.x"], 0.51, [0.0], [0.2], 1.0)
    r = _cam(ft, stop=1.0, dt=1e-3, positions=((0.0, 0.0, 0.0),), sig=sig,
             noise_std=0.0, latency=latency)
    t, x = r["time"], r["cam.seg1.end.x"]
    first = t[np.argmax(x > 0.1)]
    capture = math.ceil(0.51 * 30) / 30            # first frame after the move
    assert first == pytest.approx(capture + latency, abs=1.5e-3)
    changes = t[1:][np.abs(np.diff(x)) > 1e-9]
    assert len(changes) == 1


def test_camera_lost_marker_box_and_cone():
    # marker 2 leaves the box at t = 0.5: visible drops to 0, position held
    n = 2
    sig = _step_input(["seg2.end.x"], 0.5, [0.5], [2.0], 1.0)
    r = _cam(stop=1.0, dt=1e-3, positions=((0.0, 0.0, 0.0), (0.5, 0.0, 0.0)), sig=sig,
             noise_std=0.0, latency=0.0)
    t = r["time"]
    assert np.all(r["cam.seg1.visible"] == 1)
    assert np.all(r["cam.seg2.visible"][t < 0.5] == 1)
    assert np.all(r["cam.seg2.visible"][t > 0.54] == 0)
    assert np.all(r["cam.seg2.end.x"] == 0.5)            # last seen position held
    assert n == 2
    # cone looking down from z = 0.5 with 35 deg half angle
    inside = _cam(stop=0.2, positions=((0.1, 0.0, 0.0),), fov_type=1)
    outside = _cam(stop=0.2, positions=((0.5, 0.0, 0.0),), fov_type=1)
    behind = _cam(stop=0.2, positions=((0.0, 0.0, 0.7),), fov_type=1)
    assert np.all(inside["cam.seg1.visible"] == 1)
    assert np.all(outside["cam.seg1.visible"] == 0)
    assert np.all(behind["cam.seg1.visible"] == 0)


def test_camera_seed_determinism_and_versions():
    a = _cam(stop=2.0, seed=3)
    b = _cam(stop=2.0, seed=3, version=3)
    c = _cam(stop=2.0, seed=4)
    d = _cam("ModelExchange", stop=2.0, seed=3)
    np.testing.assert_array_equal(a["cam.seg1.end.x"], b["cam.seg1.end.x"])
    np.testing.assert_array_equal(a["cam.seg1.end.x"], d["cam.seg1.end.x"])
    assert np.any(a["cam.seg1.end.x"] != c["cam.seg1.end.x"])
