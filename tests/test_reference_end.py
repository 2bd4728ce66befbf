"""A feedforward without end-of-trajectory jumps (issue 23 item 6b).

Why it jumped: a path that ends holds its last point, a step in the rate;
the feedforward previewed by the regulator delay met it ``preview`` before
the end (E1 as an expression ending at the run's end: 42.5 kPa in one 4 ms
step, then -56.6 kPa, and a glitch in max_error_m).  The reference now slows
the path's clock to a stop around its end (softpcc.loop.reference.smooth_stop).
The test is on the command's rate: no step beyond what the regulators can
follow in a control period (rate limit x period, 8 kPa at 2e6 Pa/s, 250 Hz).
"""

from __future__ import annotations

import numpy as np
import pytest

from helpers import ROOT

from softpcc.loop.scenario_run import run_scenario
from softpcc.model import names as names_mod
from softpcc.scenario import load_scenario

SC = ROOT / "scenarios"
REGULATOR_RATE = 2e6
"""The regulator FMU's default rate limit [Pa/s] (softpcc.fmi.components)."""

E1_EXPR = """
name = "E1 as an expression ending at the run's end"
duration = {duration}
[units]
length = "mm"
[robot]
segments = 1
L0 = 64.4
links = 6
[trajectory]
kind = "expr"
x = "20*cos(6*t)"
y = "20*sin(6*t)"
z = "60"
t_end = {duration}
points = 1000
[controller]
kv = 0.16
feedforward = ["K", "G", "M", "C", "D"]
delay_compensation = true
[regulator]
delay = 0.12
tau = 0.03
[outputs]
figures = false
"""


def largest_command_step(res, robot) -> tuple[float, float]:
    """The largest change of a commanded pressure in one control period [Pa], and when [s]."""
    u = np.stack([res[c + "_cmd"] for c in names_mod.input_names(robot)], axis=1)
    du = np.abs(np.diff(u, axis=0)).max(axis=1)
    k = int(np.argmax(du))
    return float(du[k]), float(res.t[k])


def _limit(sc) -> float:
    return (sc.regulator.rate_limit or REGULATOR_RATE) / sc.controller.rate_hz


def test_e1_as_an_expression_ending_at_the_run_end_has_no_command_jump(tmp_path):
    """Was 42.5 kPa at t = 9.868 s (duration - preview), max_error_m 0.074 mm against 0.030."""
    f = tmp_path / "e1_expr.toml"
    f.write_text(E1_EXPR.format(duration=4.0))
    sc = load_scenario(f)
    res = run_scenario(sc)
    step, t = largest_command_step(res, sc.robot())
    assert step < _limit(sc), (step, t)
    assert res.summary["max_error_m"] < 1.2 * res.summary["rms_error_m"] + 5e-6, res.summary


def test_a_path_that_ends_slows_to_a_stop_on_the_same_path():
    from softpcc.loop.reference import smooth_stop

    t = np.linspace(0.0, 6.0, 60001)
    tau = smooth_stop(t, 4.0, 1.0)
    rate = np.gradient(tau, t)
    assert np.array_equal(tau[t <= 3.5], t[t <= 3.5])       # nothing changes before the stop
    assert np.all(np.diff(tau) >= 0) and tau[-1] == pytest.approx(4.0, abs=1e-12)
    assert rate.max() <= 1.0 + 1e-9 and abs(rate[-1]) < 1e-9  # slows down, ends at rest
    acc = np.gradient(rate, t)
    assert np.max(np.abs(np.diff(acc))) < 1e-3                # no step in the acceleration


def test_online_reference_stops_the_same_way():
    """Offline and online share the stopping targets: the same run, bit for bit."""
    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory() as d:
        f = Path(d) / "e1_expr.toml"
        f.write_text(E1_EXPR.format(duration=1.5))
        off = run_scenario(load_scenario(f))
        on = run_scenario(load_scenario(f, overrides={"ik.online": True}))
    for k in off.signals:
        assert np.array_equal(on.signals[k], off.signals[k], equal_nan=True), k


@pytest.mark.slow
def test_s3_closed_loop_command_has_no_jump_at_the_end():
    """Was -54 -> +56 kPa within 16 ms at t = 19.86-19.89 s (the circle ends at the run's end).

    The last second only: S3's IK has velocity kinks mid-run where a strain
    reaches its bound (5.5 s), not the end's doing (issue 23, not fixed here).
    """
    sc = load_scenario(SC / "s3_circle_4seg_tip30_closed_loop.toml", overrides={"outputs.figures": False})
    res = run_scenario(sc)
    u = np.stack([res[c + "_cmd"] for c in names_mod.input_names(sc.robot())], axis=1)
    last = res.t >= res.t[-1] - 1.0
    du = np.abs(np.diff(u[last], axis=0)).max()
    assert du < _limit(sc), du


@pytest.mark.parametrize("file, duration", [
    ("e1_circle.toml", None), ("e2_flower.toml", None),
    pytest.param("e3_spiral_hanging_closed_loop.toml", None, marks=pytest.mark.slow),
    # the minimal-change IK's velocity kink where a strain reaches its bound (4.36 s):
    # 40 kPa in one period (README, known limitations); strict: passes once it is fixed
    pytest.param("e4_saddle_hanging_closed_loop.toml", 6.0,
                 marks=[pytest.mark.slow, pytest.mark.xfail(strict=True, reason="IK kink at a strain bound")]),
])
def test_shipped_scenarios_command_within_the_regulator_rate(file, duration):
    over = {"outputs.figures": False} if duration is None else {"duration": duration}
    sc = load_scenario(SC / file, overrides=over)
    res = run_scenario(sc)
    step, t = largest_command_step(res, sc.robot())
    assert step < _limit(sc), (step, t)


def test_a_run_shorter_than_the_lead_in_has_no_spike_at_its_end():
    """The lead-in blend left the grid's last point unblended when the grid was shorter
    than hold + lead_in: E1 for 0.2 s asked -723 kPa at its last step (check warned;
    now that is an error of check and a refusal of run)."""
    from softpcc.design.checks import check_scenario

    sc = load_scenario(SC / "e1_circle.toml", overrides={"duration": 0.2, "outputs.figures": False})
    assert not [p for p in check_scenario(sc) if p.key.startswith("[robot] p_")]
    off = run_scenario(sc, refuse_saturation=True)
    on = run_scenario(sc.with_overrides({"ik.online": True}))
    step, t = largest_command_step(off, sc.robot())
    assert step < _limit(sc), (step, t)
    for k in off.signals:
        assert np.array_equal(on.signals[k], off.signals[k], equal_nan=True), k
