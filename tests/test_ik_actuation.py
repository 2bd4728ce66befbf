"""IK that knows the actuation (issue 23 item 5).

Why: upright chains are stiffened so that they stand, but the geometric IK
(the minimal change from the previous point) spreads the bending without
regard to stiffness and weight: on a circle in the upper workspace the
three-segment chain's feedforward asked for 343 kPa on the base bellows
(+-60 kPa available), the run saturated for most of its length, and only
``check`` warned.  Now ``[ik] actuation = true`` resolves the redundancy by
the static pressures ``H u = G + K`` (a task below the position's, in its
null space), and ``check`` and ``run`` refuse a feedforward that saturates
more than 1 % of the run, saying why and what to change.
"""

from __future__ import annotations

import numpy as np
import pytest

from helpers import ROOT

from softpcc import cli, ik
from softpcc.design.checks import check_scenario
from softpcc.errors import SoftPCCError
from softpcc.loop.scenario_run import run_scenario
from softpcc.model import dynamics as dm
from softpcc.scenario import load_scenario

U3 = ROOT / "scenarios" / "u3_circle_upright_3seg.toml"


def _circle(n_seg: int, height=0.7, radius=0.3) -> dict:
    """Overrides: ``n_seg`` upright segments on U3's circle scaled to the chain's length [mm]."""
    L = 64.4 * n_seg
    return {"robot.segments": n_seg, "trajectory.z": height * L,
            "trajectory.x": f"{radius * L}*cos(2*t)", "trajectory.y": f"{radius * L}*sin(2*t)"}


def _static_max(robot, X) -> float:
    """The largest static pressure |u|, H u = G + K, over configurations X [Pa]."""
    d = dm.dynamics(robot)
    L0 = np.repeat([s.L0 for s in robot.segments], robot.n_ik)
    return max(float(np.abs(d.holding_pressures(x / L0).u).max()) for x in X)


def _targets(robot, n=400):
    """A quarter of U3's circle in ``n`` points (a trajectory: the fast solver tracks the
    optimum from point to point; on a few far-apart points its bounded iterations do not)."""
    L = robot.total_length
    a = np.linspace(0.0, np.pi / 2, n)
    return np.stack([0.3 * L * np.cos(a), 0.3 * L * np.sin(a), np.full(n, 0.7 * L)], axis=1)


@pytest.mark.parametrize("solver", ["ipopt", "slsqp"])
def test_generated_solver_and_the_nlps_agree_on_the_pressure_optimal_pose(solver):
    """The fast solver's poses along a path against the NLP's third stage (min |z|^2 at the
    fixed tip, a second implementation): same position to 1e-9 m, the same static pressures
    to 2 % of the range, all within it; without the task the same targets need more than
    twice the range."""
    robot = load_scenario(U3).robot()
    P = _targets(robot)
    fast = ik.solve_trajectory(robot, P, ik.IKOptions(actuation=True))
    every = slice(0, None, 133)
    nlp = ik.solve_trajectory(robot, P[every], ik.IKOptions(solver=solver, actuation=True))
    plain = ik.solve_trajectory(robot, P, ik.IKOptions())
    fast.x = fast.x[every]
    assert fast.err.max() < 1e-9 and nlp.err.max() < 1e-9
    assert _static_max(robot, fast.x) < robot.p_max and _static_max(robot, nlp.x) < robot.p_max
    d = dm.dynamics(robot)
    L0 = np.repeat([s.L0 for s in robot.segments], robot.n_ik)
    for xf, xn in zip(fast.x, nlp.x):
        uf, un = d.holding_pressures(xf / L0).u, d.holding_pressures(xn / L0).u
        assert np.abs(uf - un).max() < 0.02 * (robot.p_max - robot.p_min), (uf, un)
    assert _static_max(robot, plain.x) > 2 * robot.p_max


def test_check_refuses_a_saturating_upright_chain_with_the_reason():
    sc = load_scenario(U3, overrides={"ik.actuation": False})
    errors = [p for p in check_scenario(sc) if p.severity == "error"]
    assert errors and errors[0].key == "[robot] p_max", errors
    assert "ik] actuation = true" in errors[0].message and "% of the run saturates" in errors[0].message
    assert not [p for p in check_scenario(load_scenario(U3)) if p.severity == "error"]


def test_run_refuses_it_and_runs_it_only_when_told(tmp_path, capsys):
    """``softpcc run`` stops before the loop with the reason (nothing written); with
    --allow-saturation it runs, prints a warning and summary.json records the saturation."""
    sc = load_scenario(U3, overrides={"ik.actuation": False, "duration": 2.0})
    with pytest.raises(SoftPCCError, match=r"p_max: the feedforward needs .* kPa on seg1"):
        run_scenario(sc, refuse_saturation=True)
    rc = cli.main(["run", str(U3), "--out", str(tmp_path / "r"), "--quiet",
                   "--set", "ik.actuation=false", "--set", "duration=2", "--set", "outputs.figures=false"])
    assert rc != 0 and not (tmp_path / "r").exists()
    assert "[ik] actuation = true" in capsys.readouterr().err
    rc = cli.main(["run", str(U3), "--out", str(tmp_path / "s"), "--quiet", "--allow-saturation",
                   "--set", "ik.actuation=false", "--set", "duration=2", "--set", "outputs.figures=false"])
    import json

    summary = json.loads((tmp_path / "s" / "summary.json").read_text())
    assert rc == 0 and summary["saturated_fraction"] > 0.01
    assert summary["warnings"] and "sat at the regulators' limits" in summary["warnings"][0]
    assert "warning:" in capsys.readouterr().err


@pytest.mark.parametrize("n_seg", [3, pytest.param(2, marks=pytest.mark.slow),
                                   pytest.param(4, marks=pytest.mark.slow)])
def test_upright_chains_track_circles_in_the_upper_workspace(n_seg):
    """The target: 2 to 4 upright segments, no saturation and <= 5 mm RMS (measured 0.26-0.29 mm)."""
    sc = load_scenario(U3, overrides={**_circle(n_seg), "outputs.figures": False})
    res = run_scenario(sc, refuse_saturation=True)
    assert res.summary["failed"] is None
    assert res.summary["saturated_fraction"] == 0.0
    assert res.summary["rms_error_m"] < 5e-3, res.summary["rms_error_m"]
    assert res.summary["warnings"] == []
