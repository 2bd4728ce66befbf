"""Executing a study's runs: in this process, or on any Dask cluster.

Workers need not share the driver's file system.  What a run reads from files — the
scenario (and a CSV trajectory it names) and the four FMUs — travels as a
:class:`Bundle` of bytes in a Dask worker plugin (:class:`StudyPlugin`): each worker
writes it once into its own local directory, then warms up (imports, loads the FMUs
and the compiled controller) with one short run before the first task arrives, and
every later worker that joins gets the same.  Tasks carry only parameters.

Runs go to the workers in batches of decreasing size (guided self-scheduling: a
batch is half the remaining runs per worker thread, at most about
:data:`BATCH_TARGET_S` of work once the runs' times are known), with two batches per
worker thread in flight -- the threads counted again as workers join or leave: few
scheduler round trips (Dask takes ~7 ms of CPU a task, BENCHMARKS.md), no worker
left idle behind a long last batch at the end, rows on disk every second or so, and
a bounded number of results held anywhere at once (memory stays flat however many
runs a study has).
"""

from __future__ import annotations

import hashlib
import itertools
import math
import os
import pickle
import tempfile
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path

from softpcc import interrupt
from softpcc.errors import SoftPCCError

MAX_BATCH = 64          # runs a batch, at most
FIRST_BATCH = 16        # ... before any run's time is known
BATCH_TARGET_S = 1.0    # a batch's work once it is
WARMUP_DURATION_S = 0.1

# digest -> (scenario path, fmu paths, extra overrides) on this process
_LOCAL: dict = {}


@dataclass(frozen=True)
class Bundle:
    """The files a study's runs read, as bytes (see the module docstring).

    Attributes
    ----------
    digest : str
        Hash of everything below (names the worker-side copy).
    scenario : str
        The scenario's path on the driver (error messages name it).
    files : dict
        File name -> content: the scenario and, if it names one, its CSV trajectory.
    trajectory : str or None
        File name of the CSV trajectory within ``files``.
    fmus : dict
        Role (``plant``, ``regulator``, ``imu``, ``camera``) -> (file name, content);
        the plant is the scenario's own with ``[plant] fmu``.
    robot : str
        ``repr`` of the robot the FMUs were built for (runs that change the
        robot build their own).
    fmi_version : int
    """

    digest: str
    scenario: str
    files: dict
    trajectory: str | None
    fmus: dict
    robot: str
    fmi_version: int
    external_plant: bool = False
    """The plant is the scenario's ``[plant] fmu`` (its copy is named by an override)."""


def split_params(params: dict):
    """``(scenario overrides, plant.* values, plant_scale.* factors)`` of a run."""
    over, plant, scale = {}, {}, {}
    for k, v in params.items():
        if k.startswith("plant."):
            plant[k[6:]] = float(v)
        elif k.startswith("plant_scale."):
            scale[k[12:]] = float(v)
        else:
            over[k] = v
    return over, plant, scale


def make_bundle(scenario: Path, base: dict) -> Bundle:
    """Build (or find) the FMUs of the study's base scenario and pack them with its files."""
    from softpcc.loop.config import loop_config
    from softpcc.loop.fmus import fmus_for
    from softpcc.scenario import load_scenario

    over, _, _ = split_params(base)
    sc = load_scenario(scenario, overrides=over)
    cfg = loop_config(sc)
    v = cfg.fmi_version
    # an external plant ([plant] fmu) travels with the built components
    paths = fmus_for(sc.robot(), fmi_version=v, plant_model=cfg.plant_model)
    if cfg.plant_fmu is not None:
        paths["plant"] = cfg.plant_fmu
    files = {scenario.name: scenario.read_bytes()}
    traj = None
    tfile = getattr(sc.trajectory, "file", None)
    if tfile:
        traj = "trajectory_" + Path(tfile).name
        files[traj] = Path(tfile).read_bytes()
    fmus = {role: (p.name, p.read_bytes()) for role, p in paths.items()}
    h = hashlib.sha256()
    for name, blob in sorted(files.items()) + sorted((r, b) for r, (_, b) in fmus.items()):
        h.update(name.encode() + b"\0" + blob)
    h.update(repr(sc.robot()).encode())
    return Bundle(h.hexdigest()[:16], str(scenario), files, traj, fmus, repr(sc.robot()), v,
                  external_plant=cfg.plant_fmu is not None)


def materialise(bundle: Bundle, root=None) -> tuple:
    """Write a bundle's files under ``root`` (once per process); return where they are.

    Returns
    -------
    tuple
        ``(scenario path, {role: FMU path}, extra scenario overrides)``.
    """
    if bundle.digest in _LOCAL:
        return _LOCAL[bundle.digest]
    base = Path(root) if root else Path(tempfile.gettempdir()) / f"softpcc-study-{os.getuid()}"
    d = base / f"bundle-{bundle.digest}-{os.getpid()}"
    (d / "fmus").mkdir(parents=True, exist_ok=True)
    for name, blob in bundle.files.items():
        (d / name).write_bytes(blob)
    fmus = {}
    for role, (name, blob) in bundle.fmus.items():
        (d / "fmus" / name).write_bytes(blob)
        fmus[role] = d / "fmus" / name
    extra = {"trajectory.file": bundle.trajectory} if bundle.trajectory else {}
    if bundle.external_plant:  # the scenario's relative path does not hold here
        extra["plant.fmu"] = str(fmus["plant"])
    scen = d / Path(bundle.scenario).name
    _LOCAL[bundle.digest] = (scen, fmus, extra)
    return _LOCAL[bundle.digest]


def _plant_parameters(sc, cfg, plant: dict, scale: dict) -> dict:
    """The plant FMU's parameters with a run's ``plant.*`` values and ``plant_scale.*`` factors."""
    from softpcc.model import dynamics as dyn_mod

    if cfg.plant_fmu is not None:  # an external plant: plant.NAME sets its own variable NAME
        if scale:
            raise SoftPCCError(f"plant_scale.{next(iter(scale))}: scales softpcc's model "
                               f"parameters; an external plant FMU's are set by plant.NAME")
        return {**cfg.plant_parameters, **plant}
    robot = sc.robot()
    names = [v.name for v in dyn_mod.param_vars(robot)]
    nominal = dict(zip(names, dyn_mod.param_values(robot)))
    pp = dict(cfg.plant_parameters)
    for k, v in plant.items():
        if k not in nominal:
            raise SoftPCCError(f"plant.{k}: unknown plant parameter; known: {', '.join(names)}")
        pp[k] = v
    for k, f in scale.items():
        targets = [k] if k in nominal else [nm for nm in names if nm.split(".", 1)[-1] == k]
        if not targets:
            raise SoftPCCError(f"plant_scale.{k}: unknown plant parameter")
        for nm in targets:
            pp[nm] = pp.get(nm, nominal[nm]) * f
    return pp


def _where(task: dict, bundle: Bundle | None):
    """Scenario path, FMU paths (or None: build them), extra overrides for a task."""
    if bundle is not None:
        return materialise(bundle, _worker_dir())
    pre = task.get("fmus")
    fmus = None
    if pre and all(Path(v).is_file() for v in pre["paths"].values()):
        fmus = {k: Path(v) for k, v in pre["paths"].items()}
    return Path(task["scenario"]), fmus, {}


def _simulate(task: dict, bundle: Bundle | None):
    from softpcc.loop.config import loop_config
    from softpcc.loop.scenario_run import run_scenario
    from softpcc.scenario import load_scenario

    scen, fmus, extra = _where(task, bundle)
    over, plant, scale = split_params({**task["base"], **task["params"]})
    sc = load_scenario(scen, overrides={**over, **extra})
    cfg = loop_config(sc)
    if plant or scale:
        cfg.plant_parameters = _plant_parameters(sc, cfg, plant, scale)
    # the shipped FMUs are for the base robot; a run that changes the robot's
    # structure parameters finds or builds its own
    made_for = bundle.robot if bundle is not None else (task.get("fmus") or {}).get("robot")
    if fmus is not None and (made_for != repr(sc.robot())
                             or (bundle is not None and bundle.fmi_version != cfg.fmi_version)):
        fmus = None
    return run_scenario(sc, cfg=cfg, fmus=fmus)


_COSIMULATE = _simulate  # a replacement in this process is a stand-in (:class:`StandIn`)


def run_one(task: dict, bundle: Bundle | None = None) -> dict:
    """One study run: a full co-simulation; never raises (a failure is recorded in the row).

    Parameters
    ----------
    task : dict
        ``key``, ``index``, ``params``, ``base``, ``scenario`` (driver path),
        ``metrics`` (summary keys to keep), ``series`` (keep the time series).
    bundle : Bundle, optional
        The study's files (on a worker); without it the paths in ``task`` are read.
    """
    t0, c0 = time.perf_counter(), time.thread_time()
    row = {"key": task["key"], "index": task["index"], "params": task["params"], "error": None,
           "metrics": {}}
    try:
        res = _simulate(task, bundle)
        row["metrics"] = {k: res.summary.get(k) for k in task["metrics"]}
        if res.summary.get("failed"):
            row["error"] = str(res.summary["failed"])
        if task.get("series"):
            from softpcc.design.study.store import pack_series

            row["series"] = pack_series(res)
    except Exception as e:  # a failing run is recorded, the study goes on
        row["error"] = f"{type(e).__name__}: {' '.join(str(e).split())}"
        row["traceback"] = traceback.format_exc(limit=6)
    if bundle is not None and row["error"]:
        # name the driver's file, not the worker's copy
        local = str(materialise(bundle)[0])
        row["error"] = row["error"].replace(local, bundle.scenario)
    row["run_wall_s"] = time.perf_counter() - t0
    # CPU time of this thread: unlike the wall time, not stretched by other
    # processes taking turns on the cores
    row["run_cpu_s"] = time.thread_time() - c0
    return row


def run_batch(tasks: list, digest: str | None = None) -> dict:
    """Several runs one after the other (one Dask task); never raises.

    Returns ``{"rows": [...], "worker": pid, "t0": .., "t1": .., "busy_s": ..}``
    (wall-clock times and the batch's duration, for the study's profile of where the
    time goes).
    """
    t0, p0 = time.time(), time.perf_counter()
    bundle = _PLUGIN_BUNDLES.get(digest) if digest else None
    if digest and bundle is None:
        rows = [{"key": t["key"], "index": t["index"], "params": t["params"], "metrics": {},
                 "error": f"worker {os.getpid()}: the study's files never arrived "
                          f"(worker plugin softpcc-study-{digest} missing)"} for t in tasks]
    else:
        rows = [run_one(t, bundle) for t in tasks]
    return {"rows": rows, "worker": os.getpid(), "t0": t0, "t1": time.time(),
            "busy_s": time.perf_counter() - p0}


_PLUGIN_BUNDLES: dict = {}


def _worker_dir():
    try:
        from distributed import get_worker

        return Path(get_worker().local_directory) / "softpcc-study"
    except (ImportError, ValueError):
        return None


try:
    from distributed.diagnostics.plugin import WorkerPlugin
except ImportError:  # pragma: no cover - dask is a dependency; serial studies do without
    WorkerPlugin = object


class StudyPlugin(WorkerPlugin):
    """Gives every worker a study's files and warms it up with one short run.

    Parameters
    ----------
    bundle : Bundle
    warmup : dict, optional
        A task (as for :func:`run_one`) run once at set-up.  Its failure is
        kept (``worker.softpcc_warmup_error``), not raised: the study's own
        runs then report what is wrong, each with its reason.
    """

    def __init__(self, bundle: Bundle, warmup: dict | None = None):
        self.bundle = bundle
        self.warmup = warmup
        self.name = f"softpcc-study-{bundle.digest}"
        self.driver_pid = os.getpid()

    def setup(self, worker):
        t0 = time.perf_counter()
        if _descends_from(self.driver_pid):
            _quiet_local_worker()
        materialise(self.bundle, Path(worker.local_directory) / "softpcc-study")
        _PLUGIN_BUNDLES[self.bundle.digest] = self.bundle
        if self.warmup is not None:
            worker.softpcc_warmup_error = run_one(self.warmup, self.bundle)["error"]
        worker.softpcc_setup_s = time.perf_counter() - t0


class StandIn(WorkerPlugin):
    """Gives every worker the stand-in for a run's co-simulation that replaced :func:`_simulate` here.

    Benchmarks and tests time or test the study's machinery with runs that cost
    nothing (``study_exec._simulate`` replaced in the driver).  Local workers are
    not forked from the driver (:func:`connect`), so they do not inherit the
    replacement: :func:`connect` registers this plugin, before any study's own
    (whose warm-up run calls it), and :func:`disconnect` removes it again
    (``teardown`` puts the co-simulation back on a worker that outlives the study).
    """

    name = "softpcc-stand-in"

    def __init__(self, simulate):
        self.simulate = simulate

    def setup(self, worker):
        global _simulate
        _simulate = self.simulate

    def teardown(self, worker):
        global _simulate
        _simulate = _COSIMULATE


def _descends_from(pid: int, levels: int = 4) -> bool:
    """True when this process is ``pid``'s child, grandchild ... (``/proc``; False elsewhere)."""
    me = os.getpid()
    for _ in range(levels):
        try:
            me = int(Path(f"/proc/{me}/stat").read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, ValueError, IndexError):
            return False
        if me == pid:
            return True
    return False


def _quiet_local_worker() -> None:
    """A local cluster's worker: deaf to Ctrl-C and to Dask's log below CRITICAL.

    The terminal's Ctrl-C reaches every process of the command's group; the
    driver ends its local workers itself (through their nannies), so a worker
    that took the signal too only printed tracebacks.  Its Dask log at
    shutdown (cancelled tasks, a heartbeat to the scheduler just closed) is
    noise on a successful sweep: what goes wrong in a run is in its row.
    Workers of a user's own cluster are left alone.
    """
    import logging
    import signal
    import threading

    logging.getLogger("distributed").setLevel(logging.CRITICAL)
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, signal.SIG_IGN)


def warmup_task(task: dict) -> dict:
    """A short copy of a study's first run, with its base parameters only."""
    return {**task, "key": "warmup", "index": -1, "params": {}, "series": False,
            "base": {**task["base"], "duration": WARMUP_DURATION_S}}


@dataclass
class Profile:
    """Where a cluster study's time went (seconds, bytes)."""

    connect_s: float = 0.0          # cluster start (or connecting to a scheduler)
    setup_s: float = 0.0            # plugin: files to every worker + warm-up run
    compute_s: float = 0.0          # first submit to last result
    close_s: float = 0.0            # closing the client (and stopping a local cluster)
    busy_s: dict = field(default_factory=dict)   # worker pid -> time inside run_batch
    between_runs_s: float = 0.0     # time inside run_batch outside the runs' own timings
    span: dict = field(default_factory=dict)     # worker pid -> [first start, last end] (epoch s)
    tasks: int = 0
    bytes_sent: int = 0             # pickled task batches
    bytes_received: int = 0         # pickled results
    driver_cpu_s: float = 0.0       # this process's CPU time (all threads) from first submit to last result
    t_submit: float = 0.0           # epoch time of the first submit

    def batch_done(self, out: dict) -> None:
        """Account for one finished batch (``run_batch``'s result)."""
        w = out["worker"]
        busy = out.get("busy_s", out["t1"] - out["t0"])
        self.busy_s[w] = self.busy_s.get(w, 0.0) + busy
        self.between_runs_s += busy - sum(r.get("run_wall_s") or 0.0 for r in out["rows"])
        first, last = self.span.get(w, (out["t0"], out["t1"]))
        self.span[w] = (min(first, out["t0"]), max(last, out["t1"]))

    def as_dict(self, n_workers: int) -> dict:
        busy = sum(self.busy_s.values())
        ends = sorted(e for _, e in self.span.values())
        return {"connect_s": self.connect_s, "setup_s": self.setup_s,
                "compute_s": self.compute_s, "close_s": self.close_s, "worker_busy_s": busy,
                # worker time not spent running: scheduling, transfer, load imbalance
                "worker_idle_s": max(0.0, n_workers * self.compute_s - busy),
                "between_runs_s": self.between_runs_s,
                # of it: first submit -> a worker's first batch starts (summed over workers)
                "worker_start_lag_s": sum(max(0.0, s - self.t_submit) for s, _ in self.span.values()),
                # the last batches: first worker done -> last worker done
                "tail_s": ends[-1] - ends[0] if ends else 0.0,
                # the driver (its scheduler, if local, and the result handling) competes
                # with the workers for the cores
                "driver_cpu_s": self.driver_cpu_s,
                "tasks": self.tasks, "bytes_sent": self.bytes_sent,
                "bytes_received": self.bytes_received}


def _batch_size(remaining: int, n_threads: int, run_s: float | None = None) -> int:
    """Runs in the next batch: half the remaining runs per thread, about
    :data:`BATCH_TARGET_S` of work for runs of ``run_s`` seconds (unknown: :data:`FIRST_BATCH`)."""
    cap = FIRST_BATCH if not run_s else int(BATCH_TARGET_S / run_s)
    return max(1, min(MAX_BATCH, cap, math.ceil(remaining / (2 * max(n_threads, 1)))))


class _Slots:
    """The cluster's worker threads, asked of the scheduler at most every ``refresh_s``.

    A cluster's workers may have several threads each, and may join during a study
    (``dask-jobqueue`` workers start as the batch system grants them) or leave: the
    batches in flight follow the threads there are, not those there were at the start.
    """

    def __init__(self, client, refresh_s: float = 1.0):
        self.client, self.refresh_s = client, refresh_s
        self.n, self.t = 1, -math.inf

    def __call__(self) -> int:
        now = time.monotonic()
        if now - self.t >= self.refresh_s:
            self.n = max(1, sum(self.client.nthreads().values()))
            self.t = now
        return self.n


def run_on_client(client, todo, on_row, bundle: Bundle, prof: Profile, count: int | None = None) -> None:
    """Run the tasks ``todo`` on a connected cluster, calling ``on_row`` for every finished row.

    ``todo`` may be an iterator of ``count`` tasks, taken from as batches go out:
    at any moment only the batches in flight are held here.
    """
    from dask.distributed import as_completed

    if count is None:
        todo = list(todo)
        count = len(todo)
    it = iter(todo)
    first = next(it)
    it = itertools.chain([first], it)
    slots = _Slots(client)
    t = time.perf_counter()
    client.register_plugin(StudyPlugin(bundle, warmup_task(first)))
    prof.setup_s = time.perf_counter() - t
    t, c = time.perf_counter(), time.process_time()
    prof.t_submit = time.time()
    remaining = count
    inflight: dict = {}
    ran, ran_s = 0, 0.0  # runs back with their times, and the sum of these [s]

    def submit():
        nonlocal remaining
        run_s = ran_s / ran if ran else None
        batch = list(itertools.islice(it, _batch_size(remaining, slots(), run_s)))
        remaining -= len(batch)
        prof.bytes_sent += len(pickle.dumps(batch))
        prof.tasks += 1
        fut = client.submit(run_batch, batch, bundle.digest, pure=False)
        inflight[fut.key] = batch
        return fut

    ac = as_completed([submit() for _ in range(2 * slots()) if remaining > 0])
    for fut in ac:
        interrupt.check()  # a Ctrl-C swallowed in Dask's clean-up stops the study here
        batch = inflight.pop(fut.key)
        try:
            out = fut.result()
            rows = out["rows"]
            prof.batch_done(out)
            prof.bytes_received += len(pickle.dumps(out))
        except Exception as e:  # the worker died or the task was lost: record, go on
            rows = [{"key": t["key"], "index": t["index"], "params": t["params"], "metrics": {},
                     "error": f"on the cluster: {type(e).__name__}: {' '.join(str(e).split())}"}
                    for t in batch]
        fut.release()
        for row in rows:
            on_row(row)
            if row.get("run_wall_s") is not None:
                ran, ran_s = ran + 1, ran_s + row["run_wall_s"]
        # two batches per thread in flight, as threads join (or leave) the cluster
        while remaining > 0 and len(inflight) < 2 * slots():
            ac.add(submit())
    prof.compute_s = time.perf_counter() - t
    prof.driver_cpu_s = time.process_time() - c


# Dask settings while a study's client and local cluster live (measured, BENCHMARKS.md
# "Parameter studies"): with the defaults an idle 2-worker LocalCluster took 42 ms of CPU
# a second in the driver and 23 ms in each worker -- 4 % of two cores the runs need --
# and 10 ms / 4 ms with these; and every comm kept its last 1000 messages, which for a
# study are batches of tasks: the driver grew by ~1.6 kB a run, now bounded.
DASK_SETTINGS = {
    # the workers' statistical profiler samples every thread's stack every 10 ms
    "distributed.worker.profile.enabled": False,
    # event-loop health check of every server: 20 ms by default
    "distributed.admin.tick.interval": "1s",
    "distributed.admin.system-monitor.interval": "5s",
    "distributed.admin.system-monitor.log-length": 120,
    "distributed.worker.memory.monitor-interval": "1s",
    # tasks are queued on the scheduler and handed out as threads free up: nothing to steal
    "distributed.scheduler.work-stealing": False,
    # messages (task batches), transitions and events each comm/server keeps for debugging
    "distributed.admin.low-level-log-length": 20,
    "distributed.admin.log-length": 1000,
    "distributed.diagnostics.computations.max-history": 10,
}


def dask_settings():
    """A context in which :data:`DASK_SETTINGS` apply (``dask.config.set``)."""
    import dask

    return dask.config.set(DASK_SETTINGS)


def connect(scheduler: str | None, workers: int):
    """A Dask client: to ``scheduler`` (an address), or to a new LocalCluster of ``workers`` processes.

    The local cluster's worker processes are never forked from this one: it
    runs threads (the cluster's event loop, the FMU builds, Dask's own), and a
    child forked beside them can inherit a lock held for ever -- seen as study
    tests hung at 0 % CPU, a worker's main thread waiting on a file-write lock.
    They are forked by multiprocessing's forkserver (where the platform has one,
    else spawned), a single-threaded process started once, which has imported
    :data:`WORKER_PRELOAD` (CasADi, FMPy, softpcc's loop): every worker after the
    first cluster of a process starts without importing them again.  A stand-in
    for the runs set in this process reaches the workers by :class:`StandIn`.
    As with any Dask ``LocalCluster`` started this way, a script that calls it
    needs the ``if __name__ == "__main__":`` guard (a worker imports the main
    module again).
    Call it within :func:`dask_settings` for the client's whole life (its comms
    read the settings when they open).

    Returns ``(client, cluster or None)``.
    """
    import dask
    from dask.distributed import Client, LocalCluster

    if scheduler:
        client = Client(scheduler, timeout="30s")
        client.wait_for_workers(1, timeout=60)
        return _with_stand_in(client), None
    method = _start_method()
    with dask_settings(), dask.config.set({"distributed.worker.multiprocessing-method": method}):
        if method == "forkserver":
            _preload_forkserver()
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                               dashboard_address=None, worker_dashboard_address=None,
                               # without a dashboard the scheduler still serves /health
                               # and /metrics, by default on port 8787: beside another
                               # cluster that warned of a port in use; a free port here
                               scheduler_kwargs={"dashboard_address": "127.0.0.1:0"},
                               env={"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"})
    return _with_stand_in(Client(cluster)), cluster


WORKER_PRELOAD = ("distributed", "numpy", "casadi", "fmpy", "softpcc.design.study.execution",
                  "softpcc.loop.master", "softpcc.loop.scenario_run")
"""What the forkserver imports once, so that local workers forked from it start warm."""


def _start_method() -> str:
    """``forkserver`` where the platform has it (POSIX), else ``spawn``: never ``fork``."""
    import multiprocessing

    return "forkserver" if "forkserver" in multiprocessing.get_all_start_methods() else "spawn"


def _preload_forkserver() -> None:
    """Have the forkserver import :data:`WORKER_PRELOAD` (once, before it starts).

    Dask sets its own list the first time it asks for the forkserver context;
    asked first here, it keeps ours, which starts with its ``distributed``.
    """
    from distributed.utils import get_mp_context

    get_mp_context().set_forkserver_preload(list(WORKER_PRELOAD))


def start_forkserver() -> None:
    """Start the forkserver of :func:`connect`'s local workers now, if it is not running.

    Its imports (:data:`WORKER_PRELOAD`, seconds) then overlap the driver's set-up
    (the study's checks, the FMUs) instead of delaying the cluster's start.
    """
    import dask

    if _start_method() != "forkserver":
        return
    with dask.config.set({"distributed.worker.multiprocessing-method": "forkserver"}):
        _preload_forkserver()
    from multiprocessing import forkserver

    forkserver.ensure_running()


def _with_stand_in(client):
    """``client``, with :class:`StandIn` registered when :func:`_simulate` is replaced here."""
    if _simulate is not _COSIMULATE:
        client.register_plugin(StandIn(_simulate))
        client._softpcc_stand_in = True
    return client


def disconnect(client, cluster=None) -> None:
    """Close what :func:`connect` opened; a local cluster's scheduler is then freed.

    ``distributed.core`` remembers, for every handler its servers have called, whether
    the handler takes a comm (``_expects_comm``, a ``functools.cache``, distributed
    2026.11).  The handlers are bound methods of the local cluster's scheduler, which
    runs in this process: the cache kept every study's closed scheduler alive, with
    its task history, for the life of the process -- measured, 7 closed schedulers
    after 7 studies and ~190 kB more held after each, 10–20 kB with the cache emptied.
    The cache only spares an ``inspect.signature`` a handler; emptied, it fills again.
    """
    if getattr(client, "_softpcc_stand_in", False):
        client.unregister_worker_plugin(StandIn.name)
    client.close()
    if cluster is not None:
        cluster.close()
        try:
            from distributed.core import _expects_comm
        except ImportError:  # a distributed without the cache
            return
        getattr(_expects_comm, "cache_clear", lambda: None)()
