"""Logs as robots write them (issue 22.4): units, rates, gaps, missing columns, bad logs.

:func:`softpcc.design.identify.data.read_log` (identify's and the learning
step's reader) resamples a log onto the control grid; these tests check it
against signals known in closed form, the regulator model against the
regulator FMU, and that each bad log gets its one-line error.
"""

from __future__ import annotations

import numpy as np
import pytest

from helpers import SCENARIOS

from softpcc.design.identify.data import read_data, read_log
from softpcc.errors import SoftPCCError
from softpcc.outputs.results import write_csv
from softpcc.scenario import load_scenario

H = 0.004


@pytest.fixture(scope="module")
def robot():
    return load_scenario(SCENARIOS / "e1_circle.toml").robot()


def _signals(t):
    """Smooth positions [m], a staircase command and a smooth delivered pressure [Pa]."""
    tip = np.stack([0.01 * np.sin(2.0 * t), 0.01 * np.cos(3.0 * t), 0.06 + 0.002 * np.sin(t)], axis=1)
    cmd = 5000.0 * np.floor(t / 0.5)
    return tip, cmd, 20000.0 * np.sin(1.5 * t)


def _log(path, t, tip, cmd, p, units=("s", "m", "Pa"), scale=(1.0, 1.0, 1.0)):
    cols = {"t": t / scale[0], **{c: tip[:, i] / scale[1] for i, c in enumerate("xyz")}}
    u = {"t": units[0], **{c: units[1] for c in "xyz"}}
    for j in (1, 2, 3):
        cols[f"seg1.p{j}_cmd"], u[f"seg1.p{j}_cmd"] = cmd / scale[2], units[2]
        if p is not None:
            cols[f"seg1.p{j}"], u[f"seg1.p{j}"] = p / scale[2], units[2]
    write_csv(path, cols, u)
    return path


def test_resampling_recovers_a_known_signal(tmp_path, robot):
    """Jittered rows, 40 dropped samples and a 60 Hz camera (blank cells) onto the 250 Hz grid."""
    rng = np.random.default_rng(3)
    t = np.arange(2000) * H + rng.uniform(-0.3, 0.3, 2000) * H  # +-30 % jitter
    t[0] = 0.0
    keep = np.ones(2000, bool)
    keep[rng.choice(np.arange(10, 1990), 40, replace=False)] = False
    t = t[keep]
    tip, cmd, p = _signals(t)
    cam = np.zeros(len(t), bool)
    cam[np.unique(np.searchsorted(t, np.arange(0, t[-1], 1 / 60.0)))] = True  # the camera's rows
    tip[~cam] = np.nan
    # the command changes only at control-grid instants (a controller's output)
    cmd = 5000.0 * np.floor(np.round(t / H) * H / 0.5 + 1e-9)
    log = read_log(_log(tmp_path / "log.csv", t, tip, cmd, p), robot, h=H)
    g = log.t
    assert g[0] == 0.0 and np.allclose(np.diff(g), H, rtol=0, atol=1e-12)
    tip_g, _, p_g = _signals(g)
    inside = np.isfinite(log.tip[:, 0]) & (g <= t[cam][-1])
    assert inside.mean() > 0.99
    # linear interpolation between samples d apart: error <= d^2/8 max|x''| (0.09 m/s^2 here)
    bound = np.max(np.diff(t[cam])) ** 2 / 8 * 0.01 * 9.0 * (1 + 1e-9)
    assert np.max(np.abs(log.tip[inside] - tip_g[inside])) < bound
    w = g <= t[-1]  # the last grid point may lie half a step past the last row (held there)
    assert np.max(np.abs(log.p[w, 0] - p_g[w])) < np.max(np.diff(t)) ** 2 / 8 * 20000.0 * 2.25 * (1 + 1e-9)
    # the commands switch at the grid instants, not blurred (unknowable only where a row was dropped)
    sure = np.r_[keep, False][:len(g)]
    assert np.array_equal(log.u_cmd[sure, 0], 5000.0 * np.floor(g[sure] / 0.5 + 1e-9))
    assert any("resampled" in n for n in log.notes) and any("60" in n or "59" in n for n in log.notes)


def test_mm_and_kpa_columns_are_converted(tmp_path, robot):
    t = np.arange(500) * H
    tip, cmd, p = _signals(t)
    si = read_log(_log(tmp_path / "si.csv", t, tip, cmd, p), robot)
    mm = read_log(_log(tmp_path / "mm.csv", t, tip, cmd, p, ("ms", "mm", "kPa"), (1e-3, 1e-3, 1e3)), robot)
    assert np.allclose(mm.t, si.t, rtol=1e-14, atol=0)
    for a, b in ((mm.tip, si.tip), (mm.u_cmd, si.u_cmd), (mm.p, si.p)):
        assert np.allclose(a, b, rtol=1e-14, atol=1e-12)
    assert any(n.startswith("mm converted to m: columns x, y, z") for n in mm.notes), mm.notes


def test_missing_delivered_pressure_is_the_regulator_model_of_the_commands(tmp_path):
    """The regulator model on a run's commands against the regulator FMU's delivered pressure."""
    from softpcc.design.identify import write_experiment
    from softpcc.loop.scenario_run import run_scenario

    sc = load_scenario(SCENARIOS / "e1_circle.toml")
    write_experiment(sc, tmp_path / "exp", sets=6, hold=1.0, chirp=1.0)  # the least identify takes
    run = run_scenario(tmp_path / "exp" / "experiment.toml")
    robot = sc.robot()
    cols = {"t": run.t, **{k: v for k, v in run.signals.items() if not k.startswith("seg1.p")
                           or k.endswith("_cmd")}}
    reg = sc.regulator
    fs = reg.sample_rate or 1000.0
    log = read_log(cols, robot, need_delivered=False,
                   regulator={"delay": reg.delay + 1 / fs, "tau": reg.tau, "sample_rate": fs,
                              "rate_limit": reg.rate_limit or 2e6})
    measured = np.stack([run[f"seg1.p{j}"] for j in (1, 2, 3)], axis=1)
    assert log.p_modelled and any("modelled" in n for n in log.notes)
    assert np.max(np.abs(log.p - measured)) < 1e-6 * np.max(np.abs(measured)), \
        np.max(np.abs(log.p - measured))


BAD = {
    "unsorted": ("swap", ["row 101, column t", "goes back to", "sort the log by t"]),
    "repeated": ("repeat", ["row 101, column t", "repeats"]),
    "kPa as Pa": ("kpa_as_pa", ["column seg1.p1_cmd", "values reach 15 Pa", "units line"]),
    "mm as m": ("mm_as_m", ["column x", "values reach 10 m", "(m, mm)"]),
    "ms as s": ("ms_as_s", ["column t", "median step 4 s", "ms"]),
    "text": ("text", ["row 7, column seg1.p2_cmd", "value 'n/a' is not a number"]),
    "nan command": ("nan", ["row 9, column seg1.p3_cmd", "value nan is not a finite number"]),
    "unit": ("furlong", ["column y", "unit 'furlong'", "expected one of 'm', 'cm', 'mm'"]),
}


@pytest.mark.parametrize("case", list(BAD))
def test_each_bad_log_gets_its_one_line_error(tmp_path, robot, case):
    kind, expect = BAD[case]
    t = np.arange(400) * H
    tip, cmd, p = _signals(t)
    units, scale = ("s", "m", "Pa"), (1.0, 1.0, 1.0)
    if kind == "swap":
        t[[99, 100]] = t[[100, 99]]
    elif kind == "repeat":
        t[100] = t[99]
    elif kind == "kpa_as_pa":
        scale = (1.0, 1.0, 1e3)
    elif kind == "mm_as_m":
        scale = (1.0, 1e-3, 1.0)
    elif kind == "ms_as_s":
        scale = (1e-3, 1.0, 1.0)
    f = _log(tmp_path / "bad.csv", t, tip, cmd, p, units, scale)
    text = f.read_text().splitlines()
    if kind == "text":
        row = text[2 + 6].split(",")
        row[6] = "n/a"
        text[2 + 6] = ",".join(row)
    elif kind == "nan":
        row = text[2 + 8].split(",")
        row[8] = "nan"
        text[2 + 8] = ",".join(row)
    elif kind == "furlong":
        u = text[1].split(",")
        u[2] = "furlong"
        text[1] = ",".join(u)
    f.write_text("\n".join(text) + "\n")
    with pytest.raises(SoftPCCError) as e:
        read_data(f, robot)
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith(str(f)) and "np." not in msg, msg
    for x in expect:
        assert x in msg, msg


def test_learn_step_from_a_hardware_log_equals_the_exact_record(tmp_path):
    """The simulated trial logged as hardware does: jittered time, the 30 Hz camera's frames on
    their own rows at their capture times (blank cells between), mm and kPa, no delivered
    pressure.  The learning step gives the correction of the exact record."""
    from softpcc.design import learn as ln
    from softpcc.design import trials as tr
    from softpcc.loop.config import loop_config
    from softpcc.outputs.results import read_csv

    sc = load_scenario(SCENARIOS / "e1_circle.toml", overrides={"duration": 2.0,
                                                                "plant.scale.a4": 0.8})
    cfg = loop_config(sc)
    ln.learn(sc, tmp_path / "sim", trials=1, records=True)
    exact = tmp_path / "sim" / "trial_01" / "results.csv"
    cols, _ = read_csv(exact)
    rec = tr.read_trial(exact, sc.robot(), cfg)
    rng = np.random.default_rng(0)
    t = cols["t"] + rng.uniform(-0.1, 0.1, len(cols["t"])) * cfg.step
    t[0] = 0.0
    M = np.full((len(t), 3), np.nan)
    for tc, m in zip(rec.frames_t, rec.frames):
        k = int(round(tc / cfg.step))
        t[k], M[k] = tc, m
    log = {"t": t, **{c: M[:, i] * 1e3 for i, c in enumerate("xyz")},
           **{f"cam.seg1.end.{c}": M[:, i] * 1e3 for i, c in enumerate("xyz")},
           **{f"seg1.p{j}_cmd": cols[f"seg1.p{j}_cmd"] / 1e3 for j in (1, 2, 3)}}
    units = {"t": "s", **{k: "mm" for k in list(log)[1:7]}, **{k: "kPa" for k in list(log)[7:]}}
    write_csv(tmp_path / "hw.csv", log, units)
    ln.learn_step(sc, tmp_path / "S0")
    a = ln.learn_step(sc, tmp_path / "A", state=tmp_path / "S0", record=exact)
    b = ln.learn_step(sc, tmp_path / "B", state=tmp_path / "S0", record=tmp_path / "hw.csv")
    da, db = a.state.correction, b.state.correction
    assert np.max(np.abs(da)) > 100.0
    assert np.max(np.abs(da - db)) <= 1e-9 * np.max(np.abs(da))
    assert any("resampled" in n for n in b.summary["notes"])
    # the tip from the 30 Hz camera: the RMS is the measured one, near the true tip's
    assert b.summary["rms_error_m"] == pytest.approx(a.summary["rms_error_m"], rel=0.2)
