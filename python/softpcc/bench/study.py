"""Benchmark: a Monte Carlo study of E1 serially and on a 2-worker Dask cluster.

    softpcc bench study --json [--runs 256] [--duration 10] [--workers 2] [--cases serial,ceiling,cold,warm,tax] [--repeats 1]

The same study (regulator delay uniform in [60, 150] ms, the paper's controller, E1
for ``duration`` seconds, no figures) is run in this process, one case after the other:

* ``serial``: one run after the other in this process (the baseline);
* ``ceiling``: the machine's own limit, no Dask: the same runs split over ``workers``
  processes forked from this one when the benchmark starts, before any Dask thread
  (each every ``workers``-th run, one after the other; three floats a run back through
  a pipe) -- what two cores give when nothing but the runs competes for them;
* ``cold``: on a new LocalCluster of ``workers`` processes, its start included
  (what ``softpcc sweep`` without ``--scheduler`` costs);
* ``warm``: on a LocalCluster started beforehand and idle (what a study on a running
  cluster costs, ``softpcc sweep --scheduler ADDRESS``);
* ``tax``: once, before the rounds: Dask's own CPU time, fixed and per task, with runs
  that return at once (:func:`dask_tax`).

Before the cases, one short run in this process imports everything and loads the FMUs
(``prewarm_s``), so that the serial case does not pay for imports the later cases
inherit.  Prints JSON: wall times, speed-ups (serial / case; ``speedup_ceiling``
counts the study's serial fixed costs -- validation, tables -- on both sides,
``speedup_ceiling_runs`` the runs alone), ``<case>_over_ceiling``, where a cluster's wall time
goes beyond the ideal ``serial compute / workers`` (cluster start, worker set-up,
slower runs when both cores work, idle workers: scheduling, transfer and load
imbalance, writing the tables; and for ``cold`` the CPU time Dask itself took in all
its processes, ``dask_cpu_s``, which other load barely stretches), and the driver's memory (peak RSS, and its RSS
sampled through the study: flat when it does not grow with the runs).
"""

from __future__ import annotations

import os
import resource
import tempfile
from contextlib import contextmanager
import threading
import time
from pathlib import Path

import numpy as np

from softpcc.bench import machine
from softpcc.errors import SoftPCCError
from softpcc.paths import REPO_ROOT

CASES = ("serial", "ceiling", "cold", "warm", "tax")
ROUND_CASES = CASES[:4]  # ``tax`` runs once, before the rounds


def _study(runs: int, duration: float):
    from softpcc.design.study import study_from_dict

    return study_from_dict({
        "name": "bench", "scenario": str(REPO_ROOT / "scenarios" / "e1_circle_paper_controller.toml"),
        "base": {"duration": duration},
        "monte_carlo": {"samples": runs, "seed": 1, "parameters": {
            "regulator.delay": {"dist": "uniform", "low": 0.06, "high": 0.15}}},
        "outputs": {"figures": False, "series": False}}, REPO_ROOT)


class _RssSampler:
    """The driver's resident memory every ``period`` seconds, in a thread, beside the
    number of runs finished by then (the lines of ``runs.jsonl``)."""

    def __init__(self, runs_file: Path, period: float = 0.5):
        import psutil

        self.proc, self.period, self.samples = psutil.Process(), period, []
        self.runs_file, self._read, self._done = runs_file, 0, 0
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)

    def _runs_done(self) -> int:
        try:
            with open(self.runs_file, "rb") as fh:
                fh.seek(self._read)
                new = fh.read()
        except OSError:
            return self._done
        self._read += len(new)
        self._done += new.count(b"\n")
        return self._done

    def _run(self):
        while not self._stop.is_set():
            self.samples.append((self._runs_done(), self.proc.memory_info().rss))
            self._stop.wait(self.period)

    def __enter__(self):
        self._t.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._t.join()

    def summary(self, runs: int) -> dict:
        """RSS when 10, 50, 100 % of the runs had finished, the peak, and the growth a run.

        The growth is the slope of a straight line through the samples taken
        while the runs went on (after the first 10 %: start-up is not growth).
        """
        s = np.array(self.samples or [(runs, self.proc.memory_info().rss)], dtype=float)
        mb = 2.0 ** 20
        at = [float(s[min(np.searchsorted(s[:, 0], f * runs), len(s) - 1), 1] / mb) for f in (0.1, 0.5, 1.0)]
        on = s[(s[:, 0] >= 0.1 * runs) & (s[:, 0] < runs)]
        slope = float(np.polyfit(on[:, 0], on[:, 1], 1)[0]) if len(on) > 2 and np.ptp(on[:, 0]) > 0 else None
        return {"rss_at_10_50_100pct_runs_mb": at, "rss_max_mb": float(s[:, 1].max() / mb),
                "rss_growth_bytes_per_run": slope, "samples": len(s)}


def _children_cpu() -> float:
    """CPU time [s] of this process's exited (and waited-for) child processes.

    A local cluster's workers are children of multiprocessing's forkserver
    (``study_exec.connect``), which reaps them: its reaped children count too.
    """
    import psutil

    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    total = r.ru_utime + r.ru_stime
    for p in psutil.Process().children():
        try:
            if "forkserver" in " ".join(p.cmdline()):
                c = p.cpu_times()
                total += c.children_user + c.children_system
        except psutil.Error:  # it ended meanwhile
            pass
    return total


def _timed(st, out: Path, **kw) -> dict:
    from softpcc.design.study import run_study

    with _RssSampler(Path(out) / "runs.jsonl") as rss:
        t, c, k = time.perf_counter(), time.process_time(), _children_cpu()
        r = run_study(st, out, **kw)
        wall, cpu_driver = time.perf_counter() - t, time.process_time() - c
        cpu_children = _children_cpu() - k
    walls = np.sort(r.table.column("run_wall_s")[r.table.done])
    cpu = np.sort(np.nan_to_num(r.table.column("run_cpu_s")[r.table.done]))
    return {"wall_s": wall, "failed": r.summary["failed"], "run_s_sum": float(walls.sum()),
            "run_s_median": float(walls[len(walls) // 2]), "run_s_max": float(walls[-1]),
            "run_cpu_s_sum": float(cpu.sum()), "run_cpu_s_median": float(cpu[len(cpu) // 2]),
            # the driver's own CPU time over the study (all its threads; with a local
            # cluster: its scheduler, the result handling, the tables)
            "driver_cpu_s": cpu_driver,
            # a local cluster's worker processes, counted once they have exited
            "children_cpu_s": cpu_children,
            "profile": r.summary["profile"], "driver_memory": rss.summary(len(st.runs))}


def _serve(tasks: list, fmus: dict, conn) -> None:
    """A ceiling process: on each request, its share of the runs one after the other.

    Replies ``(rows, cpu_s)``: three floats a run and this process's CPU time
    for the round; ``None`` ends it.
    """
    from softpcc.design.study.execution import run_one

    try:
        while conn.recv() is not None:
            r0 = resource.getrusage(resource.RUSAGE_SELF)
            out = []
            for t in tasks:
                row = run_one({**t, "fmus": fmus})
                out.append((row["run_wall_s"], row["run_cpu_s"], bool(row["error"])))
            r1 = resource.getrusage(resource.RUSAGE_SELF)
            conn.send((out, r1.ru_utime + r1.ru_stime - r0.ru_utime - r0.ru_stime))
    finally:
        conn.close()


class _Ceiling:
    """The ceiling case's processes: the study's runs split over ``workers`` forked processes.

    No scheduler, no files: every ``workers``-th run to each process, results
    (three floats a run) back through a pipe.  The processes are forked once,
    when the benchmark starts -- from this warm process and before any Dask
    cluster has started threads here (a fork beside running threads can leave
    a lock held in the child for ever) -- and serve every round.
    """

    def __init__(self, st, workers: int):
        import multiprocessing

        from softpcc.design.study import local_fmus, study_tasks

        tasks = list(study_tasks(st))
        fmus = local_fmus(st)
        ctx = multiprocessing.get_context("fork")
        self.procs, self.conns = [], []
        for k in range(workers):
            mine, theirs = ctx.Pipe()
            p = ctx.Process(target=_serve, args=(tasks[k::workers], fmus, theirs))
            p.start()
            theirs.close()
            self.procs.append(p)
            self.conns.append(mine)

    def run(self) -> dict:
        """One ceiling case (see the module docstring)."""
        t = time.perf_counter()
        for conn in self.conns:
            conn.send(True)
        replies = [conn.recv() for conn in self.conns]
        wall = time.perf_counter() - t
        res = [r for rows, _ in replies for r in rows]
        walls = sorted(r[0] for r in res)
        cpu = sorted(r[1] for r in res)
        return {"wall_s": wall, "failed": sum(r[2] for r in res), "run_s_sum": sum(walls),
                "run_s_median": walls[len(walls) // 2], "run_s_max": walls[-1],
                "run_cpu_s_sum": sum(cpu), "run_cpu_s_median": cpu[len(cpu) // 2],
                "children_cpu_s": sum(c for _, c in replies)}

    def close(self) -> None:
        for conn in self.conns:
            conn.send(None)
            conn.close()
        for p in self.procs:
            p.join()


def _where(case: dict, serial: dict, workers: int) -> dict:
    """A cluster case's wall time split into the ideal and what comes on top [s]."""
    p = case["profile"]
    ideal = serial["run_s_sum"] / workers
    return {"ideal_s": ideal,
            # the study's own serial part (validation, tables, statistics), as in serial
            "study_fixed_s": serial["wall_s"] - serial["run_s_sum"],
            # the driver's CPU while the workers ran (its scheduler, the result
            # handling): taken from the workers' cores
            "driver_cpu_during_runs_s": p.get("driver_cpu_s", 0.0) / workers,
            "tail_s": p.get("tail_s", 0.0), "cluster_start_s": p["connect_s"], "worker_setup_s": p["setup_s"],
            # both cores busy (and the driver beside them): each run is slower
            "slower_runs_s": (case["run_s_sum"] - serial["run_s_sum"]) / workers,
            # workers waiting: scheduler round trips, (de)serialisation, the last batches
            "idle_workers_s": p["worker_idle_s"] / workers,
            "cluster_close_s": p["close_s"],
            "finish_s": case["wall_s"] - p["connect_s"] - p["setup_s"] - p["compute_s"] - p["close_s"],
            # of slower_runs_s, what the runs' own CPU time explains (the rest: the
            # cores shared with other processes)
            "slower_runs_cpu_s": (case["run_cpu_s_sum"] - serial["run_cpu_s_sum"]) / workers,
            **_dask_cpu(case, serial)}


def _dask_cpu(case: dict, serial: dict) -> dict:
    """The CPU time Dask itself took in a cold cluster case (all its processes) [s].

    Driver and workers' CPU time less the runs' own and less the study's serial
    part (the serial case's driver CPU beyond its runs).  A sum of CPU times, it is
    barely stretched by other processes taking turns on the cores, unlike the wall
    times.  Only where the workers exited within the case (``cold``).
    """
    if not case.get("children_cpu_s"):
        return {}
    study = serial["driver_cpu_s"] - serial["run_cpu_s_sum"]
    tax = case["driver_cpu_s"] + case["children_cpu_s"] - case["run_cpu_s_sum"] - study
    tasks = case["profile"]["tasks"]
    return {"dask_cpu_s": tax, "dask_cpu_of_runs": tax / case["run_cpu_s_sum"],
            "dask_cpu_per_task_s": tax / tasks if tasks else None}


def _projection(case: dict, serial: dict, workers: int) -> float:
    """Serial / cluster wall time if no other process took the cores (an estimate).

    Both sides' runs at their CPU times, the study's serial part (validation,
    tables) on both, the cluster's measured fixed costs on top (start, set-up,
    shutdown, idle workers); not a measurement -- the lead re-measures on a quiet
    machine.  For the ceiling case (no cluster): its runs' CPU time over ``workers``.
    """
    study = serial["wall_s"] - serial["run_s_sum"]
    p = case.get("profile") or {}
    fixed = (p.get("connect_s", 0.0) + p.get("setup_s", 0.0) + p.get("close_s", 0.0)
             + p.get("worker_idle_s", 0.0) / workers)
    return (serial["run_cpu_s_sum"] + study) / (study + fixed + case["run_cpu_s_sum"] / workers)


def _ratios(out: dict, workers: int) -> None:
    """Speed-ups against ``serial``, the ceiling's, each cluster's share of it."""
    serial = out["serial"]
    if "ceiling" in out:
        c = out["ceiling"]
        out["speedup_ceiling_runs"] = serial["run_s_sum"] / c["wall_s"]
        # a perfect scheduler still has the study's serial part (validation, tables)
        out["speedup_ceiling"] = serial["wall_s"] / (c["wall_s"] + serial["wall_s"] - serial["run_s_sum"])
        # CPU time a run takes with two side by side over one alone: the cores'
        # shared resources (caches, memory bandwidth, the hypervisor), not Dask
        out["ceiling_run_cpu_over_serial"] = c["run_cpu_s_sum"] / serial["run_cpu_s_sum"]
        out["projected_idle_machine_speedup_ceiling"] = _projection(c, serial, workers)
    for case in ("cold", "warm"):
        if case in out:
            out[f"speedup_{case}"] = serial["wall_s"] / out[case]["wall_s"]
            out[f"where_{case}"] = _where(out[case], serial, workers)
            out[f"projected_idle_machine_speedup_{case}"] = _projection(out[case], serial, workers)
            if "ceiling" in out:
                out[f"{case}_over_ceiling"] = out[f"speedup_{case}"] / out["speedup_ceiling"]
                out[f"projected_idle_machine_{case}_over_ceiling"] = (
                    out[f"projected_idle_machine_speedup_{case}"]
                    / out["projected_idle_machine_speedup_ceiling"])


def _case(case: str, st, out: Path, workers: int, ceiling: "_Ceiling | None") -> dict:
    """One case of the benchmark (see the module docstring)."""
    from softpcc.design.study.execution import connect, dask_settings, disconnect

    if case == "serial":
        return _timed(st, out, scheduler="serial")
    if case == "ceiling":
        return ceiling.run()
    if case == "cold":
        return _timed(st, out, workers=workers)
    with dask_settings():
        client, cluster = connect(None, workers)
        try:
            return _timed(st, out, scheduler=cluster.scheduler_address)
        finally:
            disconnect(client, cluster)


def _instant_run(task, bundle):
    """A stand-in for a run's co-simulation that returns at once (``tax``)."""
    from types import SimpleNamespace

    return SimpleNamespace(summary={"rms_error_m": 0.0, "max_error_m": 0.0})


@contextmanager
def _instant_runs():
    """Within: every run returns at once, also in local workers forked meanwhile."""
    from softpcc.design.study import execution as study_exec

    real, study_exec._simulate = study_exec._simulate, _instant_run
    try:
        yield
    finally:
        study_exec._simulate = real


def _cpu_of_study(st, out: Path, **kw) -> tuple:
    """``(CPU time [s] of this process and the workers it reaped, number of tasks)`` of a study."""
    from softpcc.design.study import run_study

    c, k = time.process_time(), _children_cpu()
    r = run_study(st, out, **kw)
    return time.process_time() - c + _children_cpu() - k, (r.summary["profile"] or {}).get("tasks", 0)


def _idle_cpu_per_s(workers: int, seconds: float = 5.0) -> dict:
    """CPU time a second [s/s] an idle local cluster takes: this process, each worker."""
    import psutil

    from softpcc.design.study.execution import connect, dask_settings, disconnect

    with dask_settings():
        client, cluster = connect(None, workers)
        try:
            # the workers, not the forkserver they are forked from
            procs = [psutil.Process()] + [psutil.Process(pid) for pid in client.run(os.getpid).values()]
            t0 = [sum(p.cpu_times()[:2]) for p in procs]
            time.sleep(seconds)
            used = [(sum(p.cpu_times()[:2]) - a) / seconds for p, a in zip(procs, t0)]
        finally:
            disconnect(client, cluster)
    return {"driver": used[0], "workers": used[1:]}


def dask_tax(runs: int, workers: int, out: Path) -> dict:
    """What Dask itself costs in CPU time: the cold case's study with runs that return at once.

    The study's whole path -- cluster start, plugin, batches, results, ``runs.jsonl``,
    tables, shutdown -- with each run's co-simulation replaced by a stand-in that
    returns at once (in the driver and in the workers forked from it).  Run serially,
    that leaves the study's own CPU; on a cold cluster, at the default batch cap and at
    one run a batch, the study plus Dask's.  The two cluster studies differ only in
    their number of tasks: their difference gives Dask's CPU time per task, the rest
    its fixed cost (the cluster's start and shutdown, the set-up).  Also the CPU time
    an idle cluster takes a second.  CPU times: barely stretched by other load.
    """
    from softpcc.design.study import execution as study_exec

    st = _study(runs, 10.0)
    with _instant_runs():
        study, _ = _cpu_of_study(st, out / "serial", scheduler="serial")
        default, n_default = _cpu_of_study(st, out / "default", workers=workers)
        cap, study_exec.MAX_BATCH = study_exec.MAX_BATCH, 1
        try:
            single, n_single = _cpu_of_study(st, out / "single", workers=workers)
        finally:
            study_exec.MAX_BATCH = cap
    per_task = (single - default) / (n_single - n_default)
    return {"runs": runs, "study_cpu_s": study, "tasks": [n_default, n_single],
            "dask_cpu_s": [default - study, single - study], "per_task_cpu_s": per_task,
            "fixed_cpu_s": default - study - per_task * n_default,
            "idle_cpu_s_per_s": _idle_cpu_per_s(workers)}


def round_order(cases, r: int) -> tuple:
    """The cases in round ``r``'s order: as given in even rounds, reversed in odd ones.

    Each pair of rounds then runs every case once before and once after every
    other (A B C C B A), so a drift of the machine's speed that is linear over
    the pair slows each case alike; in one order only, the last case would
    always run on the machine as it had drifted to by then.
    """
    return tuple(cases) if r % 2 == 0 else tuple(reversed(cases))


def _round_figures(one: dict, cases) -> dict:
    """A round's ratios, its cases' wall times and its clusters' splits (``where_cold.tail_s``, ...)."""
    fig = {k: v for k, v in one.items() if isinstance(v, float)}
    fig |= {f"{c}_wall_s": one[c]["wall_s"] for c in cases}
    for c in ("cold", "warm"):
        fig |= {f"where_{c}.{k}": v for k, v in one.get(f"where_{c}", {}).items()}
    return fig


def run(runs: int = 256, duration: float = 10.0, workers: int = 2, cases=CASES,
        repeats: int = 1) -> dict:
    """Time one Monte Carlo study of E1 serially and on local Dask clusters.

    Parameters
    ----------
    runs : int
        Number of runs (regulator delay drawn uniformly in [60, 150] ms).
    duration : float
        Simulated time of each run [s].
    workers : int
        Worker processes of the local clusters.
    cases : sequence of str
        Any of ``serial``, ``ceiling``, ``cold``, ``warm`` (see the module docstring).
    repeats : int
        Rounds of the cases, one after the other, in the order of
        :func:`round_order` (serial, ceiling, cold, cold, ceiling, serial, ...):
        the machine's speed drifts over minutes (BENCHMARKS.md), so the ratios
        of each round compare cases run close together; ``rounds`` lists every
        round's ratios (and ``round_orders`` their orders), ``median_over_rounds``
        their medians.  The top-level figures are round 1's.

    Returns
    -------
    dict
        Per case: wall time, the sum/median/slowest of the runs' own times, the
        cluster profile and the driver's memory; ``speedup_<case>`` = serial /
        case, ``where_<case>`` (the split of its wall time) and ``<case>_over_ceiling``
        when ``serial`` (and ``ceiling``) ran;
        ``driver_peak_rss_mb`` (the process's peak over all cases); with
        ``repeats > 1``, ``rounds`` and ``median_over_rounds``.
    """
    from softpcc.design.study import run_study

    bad = [c for c in cases if c not in CASES]
    if bad:
        raise SoftPCCError(f"bench study: cases {','.join(bad)} unknown; allowed: {', '.join(CASES)}")
    if repeats < 1:
        raise SoftPCCError(f"bench study: --repeats {repeats}: must be >= 1")
    st = _study(runs, duration)
    out = {"machine": machine(), "runs": runs, "duration_s": duration, "workers": workers,
           "repeats": repeats}
    rounds = []
    with tempfile.TemporaryDirectory() as d:
        t = time.perf_counter()
        run_study(_study(1, 0.2), Path(d) / "prewarm", scheduler="serial")
        out["prewarm_s"] = time.perf_counter() - t
        ceiling = _Ceiling(st, workers) if "ceiling" in cases else None
        if "tax" in cases:
            out["tax"] = dask_tax(runs, workers, Path(d) / "tax")
        cases = tuple(c for c in cases if c in ROUND_CASES)
        try:
            for r in range(repeats if cases else 0):
                one = {}
                for case in round_order(cases, r):
                    one[case] = _case(case, st, Path(d) / f"{case}{r}", workers, ceiling)
                if "serial" in one:
                    _ratios(one, workers)
                rounds.append(one)
        finally:
            if ceiling is not None:
                ceiling.close()
    out.update(rounds[0] if rounds else {})
    if repeats > 1 and rounds:
        out["rounds"] = [_round_figures(one, cases) for one in rounds]
        out["round_orders"] = [list(round_order(cases, r)) for r in range(repeats)]
        keys = out["rounds"][0].keys()
        out["median_over_rounds"] = {k: float(np.median([x[k] for x in out["rounds"]])) for k in keys}
    out["driver_peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return out
