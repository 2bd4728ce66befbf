"""IK computed during the run (softpcc.loop.online): the same run as offline, bit for bit."""

import numpy as np
import pytest

from softpcc.loop.config import loop_config
from softpcc.loop import scenario_run
from softpcc.errors import SoftPCCError
from softpcc.scenario import load_scenario
from helpers import ROOT

SC = ROOT / "scenarios"


@pytest.mark.parametrize("file, duration", [
    ("e1_circle.toml", 2.0),                          # inverse-dynamics feedforward, lag inverted
    ("e1_circle_paper_controller.toml", 1.5),         # K + G, no rates, no preview
    ("s3_circle_4seg_tip30_closed_loop.toml", 1.5),   # 4 planar segments, lexicographic tip angle
])
def test_online_ik_reproduces_the_offline_run(file, duration):
    off = scenario_run.run_scenario(load_scenario(SC / file, overrides={"duration": duration}))
    on = scenario_run.run_scenario(load_scenario(SC / file, overrides={"duration": duration,
                                                                "ik.online": True}))
    assert off.summary["failed"] is None and on.summary["failed"] is None
    assert on.summary["ik_online"] and not off.summary["ik_online"]
    assert on.summary["time_split_s"]["reference_online"] > 0
    assert list(on.signals) == list(off.signals)
    for k in off.signals:  # the reference, the commands, the plant: every recorded signal
        assert np.array_equal(on.signals[k], off.signals[k], equal_nan=True), k


def test_online_reference_rows_equal_the_offline_reference():
    """Row by row, block size 1 and 7: the online reference's q_d, qd_d and u_ff are the
    offline build_reference + feedforward_pressures numbers."""
    from softpcc.model import dynamics
    from softpcc.loop.control import feedforward_pressures
    from softpcc.ik import IKOptions
    from softpcc.loop.online import OnlineReference

    sc = load_scenario(SC / "e1_circle.toml", overrides={"duration": 1.5})
    cfg = loop_config(sc)
    ref = scenario_run.scenario_reference(sc, cfg)
    robot = sc.robot()
    dyn = dynamics.dynamics(robot)
    u_ff = feedforward_pressures(robot, dyn, cfg.controller, ref.q, ref.qd, ref.qdd, cfg.step)
    rows = np.hstack([ref.q, ref.qd, u_ff])
    K = ref.q.shape[0]
    for block in (1, 7):
        on = OnlineReference(robot, dyn, cfg.controller, sc.targets_at, cfg.step, K,
                             IKOptions(**sc.ik_kwargs()), rates=True, q0=None,
                             lead_in=sc.simulation.lead_in, hold=sc.regulator.delay, block=block)
        for k in range(K):
            assert np.array_equal(on.fill(k), rows[k]), (block, k)
        assert on.points_solved <= K


def test_online_ik_fails_part_way_at_an_unreachable_target(tmp_path):
    """A target that leaves the workspace at t = 1.5 s: offline refuses the run up front;
    online, the run stops when the IK meets it, keeping what it recorded."""
    text = (SC / "e1_circle.toml").read_text()
    a, b = text.index("[trajectory]"), text.index("[ik]")
    path = tmp_path / "away.toml"
    path.write_text(text[:a] + '[trajectory]\nkind = "expr"\nx = 0\ny = 0\n'
                    'z = "60 + 100 * (t - 1.5 + abs(t - 1.5))"\n\n' + text[b:])
    with pytest.raises(SoftPCCError, match="out of the robot's reach"):
        scenario_run.run_scenario(load_scenario(path, overrides={"duration": 3.0}))
    res = scenario_run.run_scenario(load_scenario(path, overrides={"duration": 3.0, "ik.online": True}))
    failed = res.summary["failed"]
    assert failed and "online IK" in failed and "out of the robot's reach" in failed
    t_fail = float(failed.split("t = ")[1].split(" s")[0])
    assert 1.5 <= t_fail < 1.6
    # stopped before the unreachable target was due, by no more than the look-ahead
    assert 1.0 < res.t[-1] < t_fail


def test_online_ik_needs_the_fast_solver():
    sc = load_scenario(SC / "e1_circle.toml", overrides={"duration": 0.5, "ik.online": True,
                                                         "ik.solver": "slsqp"})
    with pytest.raises(SoftPCCError, match="online IK needs the fast solver"):
        scenario_run.run_scenario(sc)
