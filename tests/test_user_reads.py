"""What a user reads (issue 24): refusals that end, numbers that say what they are, figures.

Each test was seen failing on the code before issue 24's fix it guards (see
tests/README.md).
"""

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from helpers import ROOT, SCENARIOS

PY = [sys.executable, "-m", "softpcc.cli"]


def _env(**extra) -> dict:
    env = dict(os.environ, PYTHONPATH=str(ROOT / "python"))
    env.update({k: str(v) for k, v in extra.items()})
    return env


def _run_cli(args, env, timeout: float):
    """The CLI in its own session, killed (group and all) if it outlives ``timeout``."""
    proc = subprocess.Popen(PY + list(args), env=env, cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out, err = proc.communicate()
        pytest.fail(f"softpcc {' '.join(args)} still running after {timeout} s:\n{err}")
    return proc.returncode, out, err


# -- D1: a refused run with an uncached FMU ends -----------------------------------------

def test_refused_run_with_uncached_fmus_exits_2_and_leaves_nothing_running(tmp_path):
    """The refusal comes while the forked FMU build runs: the process ends, exit 2.

    The IK solver is compiled here first (the checkout's cache), so that the
    refusal comes seconds before the plant FMU is built into the empty FMU
    cache: before the fix, the exit waited forever on the build's worker.
    """
    from softpcc.loop.scenario_run import scenario_reference
    from softpcc.scenario import load_scenario

    sc = load_scenario(SCENARIOS / "e1_circle.toml", {"robot.L0": 0.0644})
    assert len(scenario_reference(sc).ik.unreachable)  # the refusal to come
    tmpd = tmp_path / "tmp"
    tmpd.mkdir()
    env = _env(SOFTPCC_FMU_CACHE=tmp_path / "fmu_cache", SOFTPCC_FMU_DIR=tmp_path / "fmus",
               TMPDIR=tmpd)
    rc, out, err = _run_cli(["run", str(SCENARIOS / "e1_circle.toml"), "--set", "robot.L0=0.0644",
                             "--out", str(tmp_path / "out")], env, timeout=60)
    assert rc == 2, err
    assert "out of the robot's reach" in err
    assert not (tmp_path / "out").exists()
    assert list(tmpd.iterdir()) == []  # the build's temporary folders removed
    # nothing of the run left: no process still holds the test's folder open
    left = subprocess.run(["pgrep", "-f", str(tmp_path / "out")], capture_output=True, text=True)
    assert left.stdout.strip() == ""
