"""The figure workers (softpcc.outputs.figure_workers): forked early, the jobs balanced,
a failed or dead worker's figures redrawn in the parent, and the run's own process
never importing matplotlib (issue 13, the warm run)."""

import json
import os
import subprocess
import sys

import pytest

from softpcc.outputs import figure_workers as fw
from helpers import ROOT, SCENARIOS

pytestmark = pytest.mark.skipif(not hasattr(os, "fork"), reason="figure workers need fork")


def _touch(path, text="drawn"):
    with open(path, "w") as f:
        f.write(f"{text} by {os.getpid()}")


def _fail(path):
    raise ValueError(f"cannot draw {path}")


def _die_unless_in(path, pid):
    if os.getpid() != pid:
        os._exit(3)
    _touch(path)


def test_balance_puts_the_longest_first_each_on_the_least_loaded():
    shares = fw.balance(["a", "b", "c", "d"], [0.24, 0.24, 0.15, 0.13], 2)
    loads = [sum({"a": 0.24, "b": 0.24, "c": 0.15, "d": 0.13}[j] for j in s) for s in shares]
    assert sorted(j for s in shares for j in s) == ["a", "b", "c", "d"]
    assert abs(loads[0] - loads[1]) <= 0.02 + 1e-12
    with pytest.raises(ValueError):
        fw.balance(["a"], [1.0, 2.0], 2)


def test_jobs_run_in_the_workers_not_here(tmp_path):
    w = fw.start(2)
    assert w is not None
    files = [tmp_path / f"f{i}" for i in range(4)]
    w.submit([(_touch, (f,), {}) for f in files])
    w.wait()
    pids = {f.read_text().split()[-1] for f in files}
    assert str(os.getpid()) not in pids and len(pids) == 2  # two workers, none of them us
    w.close()  # a no-op after wait


def test_a_failed_job_is_redone_here_where_its_error_is_raised(tmp_path):
    w = fw.start(2)
    w.submit([(_touch, (tmp_path / "ok",), {}), (_fail, (tmp_path / "bad",), {})])
    with pytest.raises(ValueError, match="cannot draw"):
        w.wait()
    assert (tmp_path / "ok").read_text().split()[-1] != str(os.getpid())


def test_a_dead_workers_share_is_redrawn_here(tmp_path):
    w = fw.start(2)
    # the costs put both jobs on one worker, which dies in the first
    w.submit([(_die_unless_in, (tmp_path / "x", os.getpid()), {}), (_touch, (tmp_path / "y",), {})],
             costs=[1.0, 0.0])
    w.wait()
    assert (tmp_path / "x").read_text().split()[-1] == str(os.getpid())
    assert (tmp_path / "y").exists()


def test_closed_without_jobs_the_workers_end(tmp_path):
    w = fw.start(2)
    w.close()
    with pytest.raises(ChildProcessError):
        os.waitpid(-1, os.WNOHANG)  # nothing left to reap: the first worker was reaped


def test_a_run_draws_its_figures_without_importing_matplotlib(tmp_path):
    """The process of ``softpcc run`` leaves matplotlib to the forked workers."""
    code = ("import sys; from softpcc.loop.scenario_run import run_scenario; "
            "from softpcc.scenario import load_scenario; "
            f"run_scenario(load_scenario({str(SCENARIOS / 'e1_circle.toml')!r}, "
            "overrides={'duration': 0.4}), sys.argv[1]); "
            "print(json.dumps('matplotlib' in sys.modules))")
    out = subprocess.run([sys.executable, "-c", "import json; " + code, str(tmp_path)],
                         capture_output=True, text=True, env={**os.environ,
                                                              "PYTHONPATH": str(ROOT / "python")})
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout) is False
    for name in ("tracking", "error", "pressures", "states"):
        assert (tmp_path / f"{name}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_the_command_ends_with_everything_written_and_its_exit_status(tmp_path):
    """``python -m softpcc.cli`` ends with os._exit (console_main): the report on stdout,
    the files and the exit status must all be there as with a normal exit."""
    env = {**os.environ, "PYTHONPATH": str(ROOT / "python")}
    out = tmp_path / "run"
    p = subprocess.run([sys.executable, "-m", "softpcc.cli", "run", str(SCENARIOS / "e1_circle.toml"),
                        "--out", str(out), "--set", "duration=0.4"],
                       capture_output=True, text=True, env=env)
    assert p.returncode == 0, p.stderr
    assert p.stdout.rstrip().endswith("tracking.png)") and "softpcc: writing figures" in p.stderr
    s = json.loads((out / "summary.json").read_text())
    assert s["sim_time_s"] == pytest.approx(0.4)
    assert not [q for q in tmp_path.rglob(".*") if q.name != "run"]  # no staging left behind
    bad = subprocess.run([sys.executable, "-m", "softpcc.cli", "run", str(tmp_path / "none.toml"),
                          "--out", str(tmp_path / "x")], capture_output=True, text=True, env=env)
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and "none.toml" in bad.stderr


def test_a_run_that_fails_ends_its_workers_and_writes_nothing(tmp_path):
    """A run failing after the workers were forked (here: in the IK reference) terminates
    and reaps them; nothing is written, the error is one line, the status 2."""
    code = f"""
import os, sys, time
from softpcc import cli
from softpcc.errors import SoftPCCError
from softpcc.loop import scenario_run
def fail(*a, **k):
    raise SoftPCCError("unreachable (test)")
scenario_run._reference = fail
t = time.perf_counter()
rc = cli.main(["run", {str(SCENARIOS / 'e1_circle.toml')!r}, "--out", sys.argv[1]])
try:
    os.waitpid(-1, os.WNOHANG)
    left = True
except ChildProcessError:
    left = False
print(rc, left, time.perf_counter() - t)
"""
    p = subprocess.run([sys.executable, "-c", code, str(tmp_path / "out")], capture_output=True,
                       text=True, env={**os.environ, "PYTHONPATH": str(ROOT / "python")})
    rc, left, _ = p.stdout.split()
    assert (rc, left) == ("2", "False"), p.stderr
    lines = p.stderr.strip().splitlines()
    assert lines[-1] == "softpcc: error: unreachable (test)" and sum("error" in ln for ln in lines) == 1
    assert not (tmp_path / "out").exists()
