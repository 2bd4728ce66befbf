"""The loop's steps in C (issue 26): the same run as the Python master, bit for bit.

:mod:`softpcc.loop.compiled` re-implements the Python master's hot loop
(:func:`softpcc.loop.master._run_loop`) in C; the Python master is the second
implementation it is checked against, on every scenario in ``scenarios/`` and on the
branches the scenarios do not take (the true state fed to the law, a regulator gain,
every FMU every step, FMI 3, a run that leaves its bounds, a failing FMU call).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from softpcc.errors import SoftPCCError
from softpcc.loop import master
from softpcc.loop import scenario_run
from softpcc.loop.config import loop_config
from softpcc.loop.fmus import fmus_for
from softpcc.scenario import load_scenario
from helpers import SCENARIOS

DURATION = 1.2
"""Long enough for camera frames, IMU samples and two bounds checks (every 0.5 s)."""

CLOSED_LOOP = sorted(p.name for p in SCENARIOS.glob("*.toml")
                     if load_scenario(p).closed_loop)


def _setup(name, **over):
    sc = load_scenario(SCENARIOS / name, overrides={"duration": DURATION, **over})
    cfg = loop_config(sc)
    robot = sc.robot()
    return sc, robot, cfg, scenario_run._reference(sc, cfg)


def _fmus(robot, cfg):
    return fmus_for(robot, fmi_version=cfg.fmi_version, plant_model=cfg.plant_model,
                    sections=cfg.plant_sections)


def assert_bit_identical(a, b):
    """Every signal of two runs equal bit for bit (NaN, -0.0 included), same summary metrics."""
    assert list(a.signals) == list(b.signals)
    for k in a.signals:
        x, y = np.ascontiguousarray(a.signals[k]), np.ascontiguousarray(b.signals[k])
        assert x.shape == y.shape, k
        assert np.array_equal(x.view(np.uint64), y.view(np.uint64)), k
    for k in ("rms_error_m", "max_error_m", "final_error_m", "steps", "saturated_fraction",
              "failed"):
        assert a.summary[k] == b.summary[k] or (a.summary[k] != a.summary[k]
                                                and b.summary[k] != b.summary[k]), k


def _both(robot, ref, cfg, fm):
    py = master.simulate(robot, ref, cfg, fm, master="python")
    c = master.simulate(robot, ref, cfg, fm, master="auto")
    assert py.summary["master"] == "python"
    return py, c


@pytest.mark.parametrize("name", CLOSED_LOOP)
def test_compiled_loop_equals_python_master_on_every_scenario(name):
    sc, robot, cfg, ref = _setup(name)
    py, c = _both(robot, ref, cfg, _fmus(robot, cfg))
    assert_bit_identical(py, c)
    if cfg.repetitive is None and not sc.ik.online:
        assert c.summary["master"] == "compiled", c.summary["master_fallback"]
        assert c.summary["master_fallback"] is None
    else:  # the fallback is explicit, and says why
        assert c.summary["master"] == "python"
        assert "repetitive" in c.summary["master_fallback"] or "online" in c.summary["master_fallback"]


@pytest.mark.parametrize("change", [
    {"estimator": "true"}, {"regulator_gain": 0.93}, {"multirate": False}, {"fmi_version": 3},
    {"estimator": "direct"}, {"dob_bandwidth": 10.0, "transient": 0.6},
    {"dob_bandwidth": 10.0, "transient": 0.6, "estimator": "true"},
    {"prediction": "model"}, {"prediction": "model", "dob_bandwidth": 2.0, "transient": 0.6}])
def test_compiled_loop_equals_python_master_on_every_branch(change):
    sc, robot, cfg, ref = _setup("e1_circle.toml")
    cfg = dataclasses.replace(cfg, **change)
    py, c = _both(robot, ref, cfg, _fmus(robot, cfg))
    assert c.summary["master"] == "compiled"
    assert_bit_identical(py, c)


def test_compiled_loop_stops_where_the_python_master_does():
    """A loop driven unstable leaves its bounds: same step, same message, same record."""
    # a plant 30 times heavier than the model (as tests/test_plant_spec.py)
    sc, robot, cfg, ref = _setup("e1_circle.toml", duration=3.0, **{"plant.scale.mass": 30.0})
    fm = _fmus(robot, cfg)
    py, c = _both(robot, ref, cfg, fm)
    assert py.summary["failed"], "the planted instability did not end the run"
    assert "range" in py.summary["failed"] or "diverged" in py.summary["failed"]
    assert 1 < py.summary["steps"] < 3.0 * 250
    assert c.summary["master"] == "compiled"
    assert c.summary["failed"] == py.summary["failed"]
    assert_bit_identical(py, c)
    # in blocks of the progress bar's length: the same
    bar = master.simulate(robot, ref, cfg, fm, master="compiled", progress=True)
    assert_bit_identical(py, bar)


def test_the_bounds_screen_flags_every_row_the_check_refuses():
    """``bounds.screen`` (all rows at once) is a superset of ``bounds`` (row by row) on
    rows pushed across every threshold, by a little and by much."""
    from softpcc.loop.wiring import _open_fmus
    from softpcc.model import dynamics as dyn_mod
    from softpcc.model.robot import state_range

    sc, robot, cfg, ref = _setup("e1_circle.toml")
    fm = _fmus(robot, cfg)
    res = master.simulate(robot, ref, cfg, fm)
    opened = []
    try:
        w = _open_fmus(robot, dyn_mod.dynamics(robot), ref, cfg, fm, None, opened)
        check = master._bounds_check(robot, ref, w)
    finally:
        for i in opened:
            i.free()
    K = res.summary["steps"]
    rng = np.random.default_rng(3)
    ks = rng.integers(0, K, 400)
    Y = np.stack([res.signals[f"q.{s}"] for s in w.snames], axis=1)[ks]
    Y = np.hstack([Y, np.stack([res["x"], res["y"], res["z"]], axis=1)[ks],
                   np.zeros((len(ks), w.frame[w.at["y"]].size - Y.shape[1] - 3))])
    lo, hi, th = state_range(robot)
    n = len(w.snames) // 2
    for i in range(len(ks)):
        kind, scale = i % 5, 10.0 ** rng.uniform(-12, 0)
        if kind == 0:
            Y[i, 0] = lo[0] * (1 + scale) if i % 2 else hi[0] * (1 + scale)
        elif kind == 1:
            Y[i, 1] = th[0] / robot.segments[0].L0 * (1 + scale)
        elif kind == 2:
            Y[i, 2 * n:2 * n + 3] = ref.p[ks[i]] + robot.total_length * (1 + scale) / np.sqrt(3)
        elif kind == 3:
            Y[i, rng.integers(0, Y.shape[1])] = [np.nan, np.inf, -np.inf][i % 3]
    refused = np.array([check(Y[i], int(ks[i]), ks[i] * cfg.step) is not None
                        for i in range(len(ks))])
    flagged = check.screen(Y, ks)
    assert refused.sum() > 100 and (~refused).sum() > 50
    assert not np.any(refused & ~flagged)


def test_compiled_loop_reports_a_failing_fmu_call_like_the_python_master():
    """A non-finite command makes the regulator FMU refuse its input: both end the run
    at the same step with the FMU's own message."""
    sc, robot, cfg, ref = _setup("e1_circle.toml")
    cfg = dataclasses.replace(cfg, regulator_gain=float("nan"))
    py, c = _both(robot, ref, cfg, _fmus(robot, cfg))
    assert py.summary["failed"] and "set failed" in py.summary["failed"]
    assert c.summary["failed"] == py.summary["failed"]
    assert_bit_identical(py, c)


def test_compiled_master_refuses_what_it_cannot_run():
    sc, robot, cfg, ref = _setup("e1_circle_repetitive.toml")
    with pytest.raises(SoftPCCError, match="compiled loop cannot run this loop: repetitive"):
        master.simulate(robot, ref, cfg, _fmus(robot, cfg), master="compiled")
    with pytest.raises(SoftPCCError, match="master 'fast' unknown"):
        master.simulate(robot, ref, cfg, _fmus(robot, cfg), master="fast")


def test_compiled_profile_accounts_for_the_steps():
    """The C driver's per-call profile: every slot non-negative, the sensors stepped at their
    rates (IMU 100 Hz, camera at capture and delivery), summing to about its steps' time."""
    sc, robot, cfg, ref = _setup("e1_circle.toml")
    c = master.simulate(robot, ref, cfg, _fmus(robot, cfg), profile=True)
    split = c.summary["time_split_s"]
    prof = split["compiled_profile"]
    assert all(v >= 0 for v in prof.values())
    assert sum(prof.values()) <= split["compiled_steps"] * 1.05
    steps = c.summary["steps"]
    assert split["compiled_calls"]["imu"] == pytest.approx(100 * DURATION, abs=2)
    assert split["compiled_calls"]["camera"] < steps / 3


@pytest.mark.slow
def test_compiled_loop_equals_python_master_on_the_sections_plant():
    """Another plant FMU behind the same wiring (3 constant-strain sections): the same."""
    sc, robot, cfg, ref = _setup("e1_circle.toml", **{"plant.model": "sections",
                                                      "plant.sections": 3})
    py, c = _both(robot, ref, cfg, _fmus(robot, cfg))
    assert c.summary["master"] == "compiled"
    assert_bit_identical(py, c)
