"""The benchmark's accuracy figure: the plant FMU against a tight reference."""

from __future__ import annotations

import pytest

from softpcc.model import plant as plant_mod
from softpcc.bench.accuracy import step_error
from softpcc.bench.fmu import _plant_start
from softpcc.fmi.build import build_plant_fmu
from softpcc.model.robot import make_robot


def test_step_error_is_small_and_resolves_the_step(tmp_path):
    robot = make_robot(1)
    fmu = build_plant_fmu(plant_mod.plant_model(robot), tmp_path, 2)
    start = _plant_start(robot)
    coarse = step_error(fmu, robot, start, 0.004, duration=0.2)      # h_max = 4 ms
    assert coarse["step_error_s"] == pytest.approx(0.2)
    assert coarse["step_error_rel"] == max(coarse["step_error_q_rel"],
                                           coarse["step_error_qd_rel"])
    # a pressure step excites the fast bending modes: at 4 ms the implicit
    # midpoint rule follows q within a few per cent of its range
    assert 0 < coarse["step_error_q_rel"] < 0.05
    # second order: sub-steps 4x smaller, error in q at least 8x smaller
    fine = step_error(fmu, robot, {**start, "h_max": 1e-3}, 0.004, duration=0.2)
    assert fine["step_error_q_rel"] < coarse["step_error_q_rel"] / 8
