"""Parameter studies (softpcc.design.study): parsing, statistics, storage, Dask execution.

Independent truths: the statistics against NumPy/SciPy computed directly from the
written ``results.csv``; resume against the set of run keys; a cluster of separate
``dask scheduler``/``dask worker`` processes against a serial run of the same seeds.
"""
import csv
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from helpers import ROOT

E1 = ROOT / "scenarios" / "e1_circle.toml"
TIMING = {"wall_time_s", "realtime_factor"}  # differ between any two runs of the same thing


def _study(tmp_path):
    f = tmp_path / "tiny.toml"
    f.write_text(f'''
name = "tiny"
scenario = "{E1.as_posix()}"
[base]
duration = 0.3
[grid]
"regulator.delay" = [0.08, 0.12]
"plant_scale.mass" = [1.0]
''')
    return f


def _env(**extra):
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT / "python") + os.pathsep + env.get("PYTHONPATH", "")
    env.update(extra)
    return env


def _table(path):
    return list(csv.DictReader(open(path, newline="")))


def test_study_parsing_grid_and_monte_carlo(tmp_path):
    from softpcc.design.study import study_from_dict

    spec = {"scenario": "x.toml", "grid": {"a.b": [1, 2], "c": [3, 4, 5]},
            "monte_carlo": {"samples": 3, "seed": 4,
                            "parameters": {"d": {"dist": "uniform", "low": 0, "high": 1}}}}
    st = study_from_dict(spec, tmp_path)
    assert len(st.runs) == 18 and st.parameters == ["a.b", "c", "d"]
    again = study_from_dict(spec, tmp_path)
    assert [r["d"] for r in st.runs] == [r["d"] for r in again.runs]  # seeded


def test_statistics_match_numpy_and_scipy():
    """Percentiles per grid point and sensitivities against a direct computation."""
    from scipy import stats as sps

    from softpcc.design.study import study_from_dict
    from softpcc.design.study.stats import study_statistics

    st = study_from_dict({"scenario": "x.toml", "grid": {"g": [0.0, 1.0]},
                          "monte_carlo": {"samples": 150, "seed": 2, "parameters": {
                              "a": {"dist": "uniform", "low": 0, "high": 1},
                              "b": {"dist": "normal", "mean": 1, "std": 0.1},
                              "c": {"dist": "choice", "values": [1, 2, 2, 3]}}}}, ".")
    rng = np.random.default_rng(0)
    rows = []
    for i, p in enumerate(st.runs):
        e = 1e-3 * (2.0 * p["a"] + 0.2 * p["g"] + 0.3 * p["c"]) + 1e-4 * rng.normal()
        rows.append({"key": str(i), "index": i, "params": p, "error": None,
                     "metrics": {"rms_error_m": e, "max_error_m": 2 * e}})
    rows[3]["error"], rows[3]["metrics"] = "failed", {}
    s = study_statistics(st, rows)
    ok = [r for r in rows if not r["error"]]
    y = np.array([r["metrics"]["rms_error_m"] for r in ok])
    q = s["overall"]["rms_error_m"]
    assert q["n"] == len(ok) == 299
    assert [q["p5"], q["p50"], q["p95"], q["max"]] == pytest.approx(
        [*np.percentile(y, [5, 50, 95]), y.max()], rel=1e-12)
    for e in s["per_point"]:
        yy = [r["metrics"]["rms_error_m"] for r in ok if r["params"]["g"] == e["point"]["g"]]
        assert e["rms_error_m"]["p95"] == pytest.approx(np.percentile(yy, 95), rel=1e-12)
    X = np.array([[r["params"][k] for k in ("g", "a", "b", "c")] for r in ok])
    sens = s["sensitivity"]["rms_error_m"]["parameters"]
    for j, k in enumerate(("g", "a", "b", "c")):  # "c" has ties: average ranks
        assert sens[k]["spearman"] == pytest.approx(sps.spearmanr(X[:, j], y).statistic, abs=1e-12)
    # SRC by a second route: OLS with intercept on raw columns, scaled by std ratio
    b, *_ = np.linalg.lstsq(np.column_stack([np.ones(len(y)), X]), y, rcond=None)
    for j, k in enumerate(("g", "a", "b", "c")):
        assert sens[k]["src"] == pytest.approx(b[j + 1] * X[:, j].std() / y.std(), abs=1e-9)
    assert abs(sens["a"]["src"]) > 5 * abs(sens["b"]["src"])  # the driver is found
    assert 0.9 < s["sensitivity"]["rms_error_m"]["r2"] <= 1.0


def test_store_cuts_a_torn_last_line_and_last_line_wins(tmp_path):
    from softpcc.design.study.store import RunStore

    st = RunStore(tmp_path)
    st.add({"key": "a", "index": 0, "error": "x"})
    st.add({"key": "b", "index": 1, "error": None})
    st.add({"key": "a", "index": 0, "error": None})  # redone
    st.close()
    with open(tmp_path / "runs.jsonl", "a") as fh:
        fh.write('{"key": "c", "ind')  # killed mid-write
    st = RunStore(tmp_path)
    rows = st.finished()
    assert sorted(rows) == ["a", "b"] and rows["a"]["error"] is None
    st.add({"key": "c", "index": 2, "error": None})
    st.close()
    assert sorted(RunStore(tmp_path).finished()) == ["a", "b", "c"]


def test_local_cluster_failure_reported_table_statistics_and_resume(tmp_path, capsys):
    """A run that fails on a worker (diverges) is recorded with its reason; exit status 1."""
    from softpcc import cli

    f = _study(tmp_path)
    # mass x 500 (8.7 kg) stays inside the FMU's range: the run starts, then diverges
    f.write_text(f.read_text().replace('"plant_scale.mass" = [1.0]', '"plant_scale.mass" = [1.0, 500.0]'))
    out = tmp_path / "out"
    rc = cli.main(["sweep", str(f), "--out", str(out), "--workers", "2", "--quiet"])
    cap = capsys.readouterr()
    assert rc == 1
    assert "failed: the loop diverged" in cap.err and "p95" in cap.out
    rows = _table(out / "results.csv")
    assert len(rows) == 4
    bad = [r for r in rows if r["error"]]
    assert [r["plant_scale.mass"] for r in bad] == ["500.0", "500.0"]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["failed"] == 2 and "diverged" in summary["failures"][0]["error"]
    # the statistics are those of the table's good rows
    good = [r for r in rows if not r["error"]]
    y = np.array([float(r["rms_error_m"]) for r in good])
    q = summary["statistics"]["overall"]["rms_error_m"]
    assert q["n"] == 2 and q["p50"] == pytest.approx(np.percentile(y, 50), rel=1e-12)
    assert (out / "error_distribution.png").is_file() and (out / "error_vs_regulator_delay.png").is_file()
    assert len(list((out / "runs").glob("*.npz"))) == 4  # a small study keeps every run's signals
    # one more grid value; resume: only the two new runs are executed, nothing redone
    lines = (out / "runs.jsonl").read_text().splitlines()
    f.write_text(f.read_text().replace("[0.08, 0.12]", "[0.08, 0.12, 0.1]"))
    res = cli.main(["sweep", str(f), "--out", str(out), "--scheduler", "serial", "--quiet"])
    s2 = json.loads((out / "summary.json").read_text())
    assert res == 1 and s2["runs"] == 6 and s2["executed"] == 2 and s2["resumed"] == 4
    assert (out / "runs.jsonl").read_text().splitlines()[:4] == lines
    assert len(_table(out / "results.csv")) == 6


def test_a_local_cluster_beside_another_one_warns_of_no_port(recwarn):
    """The scheduler's HTTP server (no dashboard: /health, /metrics) takes a free
    loopback port, not 8787: beside a cluster that holds 8787 it used to warn."""
    import socket

    from softpcc.design.study.execution import connect, dask_settings

    with socket.socket() as held:
        try:
            held.bind(("", 8787))
            held.listen()
        except OSError:
            pass  # 8787 is taken already: the case this test is about
        with dask_settings():
            client, cluster = connect(None, 1)
            try:
                host, port = cluster.scheduler.http_server.address, cluster.scheduler.http_server.port
            finally:
                client.close()
                cluster.close()
    assert host == "127.0.0.1" and port != 8787
    assert not [w for w in recwarn if "already in use" in str(w.message)]


def test_batches_in_flight_follow_the_clusters_threads(tmp_path, monkeypatch):
    """A worker of 4 threads runs 4 batches at once (two per thread in flight); counting
    workers, not threads, kept 2 in flight and left half of it idle."""
    from types import SimpleNamespace

    import dask
    from dask.distributed import LocalCluster

    from softpcc.design.study import run as study  # the module run_study looks its helpers up in
    from softpcc.design.study import execution as study_exec

    def sleeping_run(task, bundle):  # sleep: the GIL is free, the threads run at once
        time.sleep(0.02)
        return SimpleNamespace(summary={"rms_error_m": 1.0, "max_error_m": 1.0})

    monkeypatch.setattr(study_exec, "_simulate", sleeping_run)  # to the workers by StandIn
    monkeypatch.setattr(study, "make_bundle", lambda scen, base: study_exec.Bundle(
        "threads", str(scen), {scen.name: scen.read_bytes()}, None, {}, "", 2))
    spans, done = [], study_exec.Profile.batch_done
    monkeypatch.setattr(study_exec.Profile, "batch_done",
                        lambda self, out: (spans.append((out["t0"], out["t1"])), done(self, out)))
    st = study.study_from_dict({"name": "threads", "scenario": str(E1), "base": {"duration": 0.2},
                                "monte_carlo": {"samples": 160, "seed": 1, "parameters": {
                                    "regulator.delay": {"dist": "uniform", "low": 0.06, "high": 0.15}}},
                                "outputs": {"figures": False, "series": False}}, ROOT)
    method = study_exec._start_method()  # never a fork of this multi-threaded process
    with study_exec.dask_settings(), dask.config.set({"distributed.worker.multiprocessing-method": method}):
        if method == "forkserver":
            study_exec._preload_forkserver()
        cluster = LocalCluster(n_workers=1, threads_per_worker=4, processes=True, dashboard_address=None,
                               scheduler_kwargs={"dashboard_address": "127.0.0.1:0"})
        try:
            res = study.run_study(st, tmp_path / "out", scheduler=cluster.scheduler_address)
        finally:
            cluster.close()
    assert res.summary["failed"] == 0 and res.summary["executed"] == 160
    events = sorted([(t0, 1) for t0, _ in spans] + [(t1, -1) for _, t1 in spans])
    at_once = max(np.cumsum([e for _, e in events]))
    assert at_once == 4, f"{at_once} batches ran at once on 4 threads"


def test_local_workers_are_not_forked_from_the_multi_threaded_driver():
    """A study's local workers come from multiprocessing's forkserver, a process of its own:
    forked from the driver (its event-loop and Dask threads running) a worker could
    inherit a lock held for ever -- the hangs of issue 27."""
    import psutil

    from softpcc.design.study.execution import connect, dask_settings, disconnect

    with dask_settings():
        client, cluster = connect(None, 1)
        try:
            parents = set(client.run(os.getppid).values())
        finally:
            disconnect(client, cluster)
    assert len(parents) == 1 and os.getpid() not in parents
    server = psutil.Process(parents.pop())
    assert server.ppid() == os.getpid() and "forkserver" in " ".join(server.cmdline())


def test_a_hung_test_fails_with_the_stacks_of_its_threads(tmp_path):
    """The suite's time bound (pytest-timeout, pyproject's settings): a test that waits for
    ever on a lock held by another thread fails, the waiting thread's stack printed."""
    f = tmp_path / "test_hang.py"
    f.write_text("import threading\n\ndef test_hang():\n    held = threading.Lock()\n"
                 "    held.acquire()\n    threading.Thread(target=held.acquire, daemon=True).start()\n"
                 "    held.acquire()\n")
    p = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-c",
                        str(ROOT / "pyproject.toml"), "--rootdir", str(tmp_path), "-o", "timeout=3",
                        str(f)], capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert p.returncode == 1 and "1 failed" in p.stdout, p.stdout + p.stderr
    assert "Timeout" in p.stdout and "held.acquire()" in p.stdout, p.stdout
    import tomllib

    ini = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["pytest"]["ini_options"]
    assert 0 < ini["timeout"] <= 1800 and ini["timeout_method"] == "signal"


# a CPU-time measurement (24 tasks against fewer, ~0.1 s apart): on a loaded machine the
# two can swap, so it runs with the slow tests, where the machine is given to it
@pytest.mark.slow
def test_bench_dask_tax_separates_per_task_and_fixed_cpu(tmp_path):
    """``bench study --cases tax``: one run a batch makes a task of every run, and costs
    more than the default batches by Dask's CPU per task; the real runs come back after."""
    from softpcc.bench import study as bench_study
    from softpcc.design.study import execution as study_exec

    real, cap = study_exec._simulate, study_exec.MAX_BATCH
    tax = bench_study.dask_tax(24, 2, tmp_path)
    assert study_exec._simulate is real and study_exec.MAX_BATCH == cap
    assert tax["tasks"][1] == 24 and tax["tasks"][0] < 24
    assert tax["dask_cpu_s"][1] > tax["dask_cpu_s"][0] > 0
    assert 0 < tax["per_task_cpu_s"] < 0.1 and tax["fixed_cpu_s"] > 0
    assert tax["idle_cpu_s_per_s"]["driver"] < 0.1 and len(tax["idle_cpu_s_per_s"]["workers"]) == 2


def test_study_declared_on_the_command_line(tmp_path, capsys):
    """``softpcc sweep --scenario ... --grid ... --sample ...``: the runs the flags ask for."""
    from softpcc import cli

    out = tmp_path / "cli"
    rc = cli.main(["sweep", "--scenario", str(E1),
                   "--grid", "regulator.delay=0.08,0.12", "--sample", "plant_scale.mass=normal:1:0.05",
                   "--samples", "2", "--seed", "3", "--set", "duration=0.3",
                   "--scheduler", "serial", "--quiet", "--out", str(out)])
    assert rc == 0, capsys.readouterr().err
    rows = _table(out / "results.csv")
    assert [float(r["regulator.delay"]) for r in rows] == [0.08, 0.08, 0.12, 0.12]
    masses = [float(r["plant_scale.mass"]) for r in rows]
    assert len(set(masses)) == 4 and all(0.8 < m < 1.2 for m in masses)
    assert all(r["error"] == "" and float(r["sim_time_s"]) == 0.3 for r in rows)
    assert json.loads((out / "summary.json").read_text())["runs"] == 4
    # bad flags: one line, exit 2, nothing written
    for bad in (["--grid", "regulator.delay"], ["--sample", "plant_scale.mass=gauss:1:2"]):
        rc = cli.main(["sweep", "--scenario", str(E1), *bad, "--out", str(tmp_path / "bad")])
        err = capsys.readouterr().err
        assert rc == 2 and err.count("\n") == 1 and bad[1] in err
        assert not (tmp_path / "bad").exists()
    rc = cli.main(["sweep", "--grid", "a=1", "--out", str(tmp_path / "bad")])
    assert rc == 2 and "needs a scenario" in capsys.readouterr().err


def _sweep_cmd(out, *extra):
    return [sys.executable, "-m", "softpcc.cli", "sweep", "--scenario", str(E1),
            "--sample", "regulator.delay=uniform:0.06:0.15", "--sample", "plant_scale.mass=normal:1:0.1",
            "--seed", "5", "--set", "duration=0.5", "--out", str(out), "--quiet", *extra]


def test_killed_study_resumes_without_repeating_or_losing_a_run(tmp_path):
    """SIGKILL a running ``softpcc sweep`` mid-way; running it again completes every run once."""
    out = tmp_path / "k"
    cmd = _sweep_cmd(out, "--samples", "40", "--scheduler", "serial")
    proc = subprocess.Popen(cmd, env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    runs = out / "runs.jsonl"
    deadline = time.monotonic() + 120
    try:
        while time.monotonic() < deadline and proc.poll() is None:
            if runs.is_file() and runs.read_text().count("\n") >= 5:
                break
            time.sleep(0.02)
        assert proc.poll() is None, "the study finished before it could be killed"
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
    before = [json.loads(line) for line in runs.read_text().splitlines() if line.endswith("}")]
    assert 5 <= len(before) < 40 and not (out / "summary.json").exists()
    done = subprocess.run(cmd, env=_env(), capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    s = json.loads((out / "summary.json").read_text())
    assert s["runs"] == 40 and s["resumed"] == len(before) and s["executed"] == 40 - len(before)
    keys = [json.loads(line)["key"] for line in runs.read_text().splitlines()]
    assert len(keys) == len(set(keys)) == 40  # none repeated, none lost
    assert sorted(int(r["index"]) for r in _table(out / "results.csv")) == list(range(40))


@pytest.fixture
def loopback_cluster(tmp_path):
    """``dask scheduler`` + two ``dask worker`` processes on 127.0.0.1, in their own
    directory and with empty FMU folders (they cannot read the driver's FMUs)."""
    dask = [sys.executable, "-m", "distributed.cli.dask_scheduler"]
    sched_file = tmp_path / "scheduler.json"
    wdir = tmp_path / "worker_home"
    wdir.mkdir()
    wenv = _env(SOFTPCC_FMU_DIR=str(wdir / "fmus"), SOFTPCC_FMU_CACHE=str(wdir / "fmu_cache"))
    procs = [subprocess.Popen(dask + ["--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                                      "--scheduler-file", str(sched_file)],
                              env=_env(), cwd=tmp_path, stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL, start_new_session=True)]
    try:
        deadline = time.monotonic() + 60
        while not sched_file.is_file() or not sched_file.read_text().strip():
            assert time.monotonic() < deadline and procs[0].poll() is None, "scheduler did not start"
            time.sleep(0.1)
        address = json.loads(sched_file.read_text())["address"]
        assert address.startswith("tcp://127.0.0.1:")
        for i in range(2):
            procs.append(subprocess.Popen(
                [sys.executable, "-m", "distributed.cli.dask_worker", address, "--nthreads", "1",
                 "--nworkers", "1", "--no-dashboard", "--host", "127.0.0.1",
                 "--local-directory", str(wdir / f"local{i}")],
                env=wenv, cwd=wdir, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                start_new_session=True))
        # both workers registered before the study: a study starts with the workers
        # there are, and a spawned worker that imports for seconds might get no run
        from dask.distributed import Client

        with Client(address, timeout="60s") as client:
            client.wait_for_workers(2, timeout=120)
        yield address, wdir
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
        for p in procs:
            try:
                p.wait(20)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait(5)


def test_separate_process_cluster_gives_the_serial_table(tmp_path, loopback_cluster):
    """``softpcc sweep --scheduler tcp://127.0.0.1:PORT`` = a serial run of the same seeds."""
    from softpcc import cli

    address, wdir = loopback_cluster
    cmd = _sweep_cmd(tmp_path / "cluster", "--samples", "12", "--scheduler", address)
    # the driver is a process of its own too; the serial reference runs here meanwhile
    proc = subprocess.Popen(cmd, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, cwd=tmp_path)
    assert cli.main(_sweep_cmd(tmp_path / "serial", "--samples", "12", "--scheduler", "serial")[3:]) == 0
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err
    runs = {m: _table(tmp_path / m / "results.csv") for m in ("serial", "cluster")}
    a, b = runs["serial"], runs["cluster"]
    assert len(a) == len(b) == 12
    for ra, rb in zip(a, b):
        assert {k: v for k, v in ra.items() if k not in TIMING} == \
            {k: v for k, v in rb.items() if k not in TIMING}
    s = json.loads((tmp_path / "cluster" / "summary.json").read_text())
    assert s["workers"] == 2 and s["profile"]["tasks"] >= 2
    # the workers got the scenario and FMUs through Dask: they built nothing,
    # and their copies of the study's files are in their own local directories
    assert not (wdir / "fmus").exists() or not any((wdir / "fmus").iterdir())
    assert not (wdir / "fmu_cache").exists() or not any((wdir / "fmu_cache").iterdir())
    copies = list(wdir.glob("local*/**/bundle-*/e1_circle.toml"))
    assert len(copies) == 2, "\n".join(sorted(str(p) for p in wdir.rglob("*")))
    assert all(len(list(c.parent.glob("fmus/*.fmu"))) == 4 for c in copies)


def test_runs_are_made_on_demand_with_the_draws_of_one_seeded_generator(tmp_path):
    """``Study.runs`` holds only the draws: the same values as drawing run by run (resume keys)."""
    from softpcc.design.study import Runs, study_from_dict

    spec = {"grid": {"g": [0.1, 0.2], "h": ["x", "y", "z"]},
            "monte_carlo": {"samples": 4, "seed": 7, "parameters": {
                "u": {"dist": "uniform", "low": 1, "high": 2},
                "c": {"dist": "choice", "values": ["a", "b", "c"]},
                "n": {"dist": "normal", "mean": 0, "std": 1}}}}
    st = study_from_dict({"scenario": "x.toml", **spec}, tmp_path)
    assert isinstance(st.runs, Runs) and len(st.runs) == 24
    rng = np.random.default_rng(7)
    expected = []
    for g in (0.1, 0.2):
        for h in ("x", "y", "z"):
            for _ in range(4):
                expected.append({"g": g, "h": h, "u": float(rng.uniform(1, 2)),
                                 "c": ["a", "b", "c"][int(rng.integers(3))],
                                 "n": float(rng.normal(0, 1))})
    assert list(st.runs) == expected and st.runs[-1] == expected[-1]
    assert [st.runs.point(i) for i in (0, 3, 4, 23)] == [0, 0, 1, 5]
    picks = st.runs.representatives()
    u = [r["u"] for r in expected]
    assert {u.index(min(u)), u.index(max(u))} <= set(picks)
    assert {expected[i]["c"] for i in picks} == {"a", "b", "c"}
    assert {(expected[i]["g"], expected[i]["h"]) for i in picks} == {(g, h) for g in (0.1, 0.2) for h in "xyz"}


def test_a_sampled_value_out_of_range_stops_the_study_before_any_run(tmp_path, capsys):
    """Validation reads each draw's extremes: a negative delay among 500 draws is caught."""
    from softpcc import cli

    out = tmp_path / "bad"
    rc = cli.main(["sweep", "--scenario", str(E1), "--sample", "regulator.delay=uniform:-0.05:0.1",
                   "--samples", "500", "--seed", "1", "--out", str(out), "--scheduler", "serial", "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "--sample: run " in err and "delay" in err
    assert not out.exists()


def test_bench_study_rounds_alternate_the_cases_and_report_their_medians():
    """``repeats`` rounds: each round's ratios from its own cases, the median over them, bad values one line."""
    from softpcc.bench import study as bench_study
    from softpcc.errors import SoftPCCError

    # serial only: the ceiling's processes are forked, and this test process has
    # Dask threads left from the tests before it
    out = bench_study.run(runs=4, duration=0.2, cases=("serial",), repeats=3)
    rounds = out["rounds"]
    assert len(rounds) == 3 and len({r["serial_wall_s"] for r in rounds}) == 3
    for k, v in out["median_over_rounds"].items():
        assert v == pytest.approx(float(np.median([r[k] for r in rounds])))
    assert out["serial"]["wall_s"] == rounds[0]["serial_wall_s"]
    # the order alternates, so a linear drift over two rounds slows every case alike
    cases = ("serial", "ceiling", "cold")
    assert [bench_study.round_order(cases, r) for r in range(3)] == [cases, cases[::-1], cases]
    assert out["round_orders"] == [["serial"]] * 3
    with pytest.raises(SoftPCCError, match="--repeats 0: must be >= 1"):
        bench_study.run(runs=4, duration=0.2, cases=("serial",), repeats=0)
