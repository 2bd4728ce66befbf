"""A feedforward without end-of-trajectory jumps (issue 23 item 6b).

Why it jumped: a path that ends holds its last point, a step in the rate;
the feedforward previewed by the regulator delay met it ``preview`` before
the end (E1 as an expression ending at the run's end: 42.5 kPa in one 4 ms
step, then -56.6 kPa, and a glitch in max_error_m).  The reference now slows
the path's clock to a stop around its end (softpcc.loop.reference.smooth_stop).
The test is on the command's rate: no step beyond what the regulators can
follow in a control period (rate limit x period, 8 kPa at 2e6 Pa/s, 250 Hz).
The same rate mid-run, where the minimal-change IK's rate jumped at a strain
bound (E4, S3; softpcc.ik.IKOptions.bound_margin).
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


@pytest.mark.parametrize("file", [
    "e1_circle.toml", "e2_flower.toml",
    pytest.param("e3_spiral_hanging_closed_loop.toml", marks=pytest.mark.slow),
    # E4 and S3: the minimal-change IK's rate jumped where a strain reaches its bound
    # (issue 23): E4 40.3 kPa in one period at 4.23 s (and 12.3, 28.0 s), S3 59.9 kPa at
    # 5.50 s (and 14.65, 17.24 s; with the path's end, -54 -> +56 kPa at 19.86 s before
    # smooth_stop); the IK's bound margin keeps the path's rates continuous.  Whole runs
    # (every time a step was), 3-7 s each on a quiet machine
    "e4_saddle_hanging_closed_loop.toml",
    "s3_circle_4seg_tip30_closed_loop.toml",
])
def test_shipped_scenarios_command_within_the_regulator_rate(file):
    """The largest commanded step in one control period, over the whole closed-loop run."""
    sc = load_scenario(SC / file, overrides={"outputs.figures": False})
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
