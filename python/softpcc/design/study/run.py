"""Parameter studies: grids and seeded Monte Carlo of full co-simulations, on Dask.

A study file (TOML) names a closed-loop scenario and the parameters to vary::

    scenario = "../e1_circle.toml"      # relative to the study file
    name = "delay sweep"

    [base]                               # overrides applied to every run
    duration = 2.0

    [grid]                               # full factorial over these values
    "regulator.delay" = [0.08, 0.12, 0.16]
    "controller.kv" = [0.16, 20.0]

    [monte_carlo]                        # seeded samples (per grid point)
    samples = 8
    seed = 1
    [monte_carlo.parameters]
    "sensors.camera.noise_std" = {dist = "uniform", low = 0.1, high = 0.5}
    "plant_scale.mass" = {dist = "normal", mean = 1.0, std = 0.1}

Parameter keys:

* a dotted scenario key (``regulator.delay``, ``controller.kv``,
  ``robot.mass``, ``sensors.camera.noise_std`` …) — an override given to
  :func:`softpcc.scenario.load_scenario` (in the scenario's units); it changes
  the plant *and* the controller's model alike;
* ``plant.<fmu parameter>`` (e.g. ``plant.seg1.mass``) — a plant-only value
  (model mismatch), through ``LoopConfig.plant_parameters``;
* ``plant_scale.<name>`` — a plant-only factor on the nominal value, where
  ``<name>`` is an FMU parameter (``seg1.a4``) or a per-segment name applied
  to every segment (``mass``, ``a4`` …).

Every run is a full co-simulation of the FMUs (:func:`softpcc.loop.scenario_run.run_scenario`),
keyed by a hash of its parameters and the scenario file's content.  Each finished
run is appended to ``DIR/runs.jsonl`` at once (:mod:`softpcc.design.study.store`),
so a study that is killed, or run again on the same ``DIR``, skips finished runs
(resume).  A failing run is recorded with its reason and does not stop the study;
:func:`run_study` reports it (``softpcc sweep`` then exits non-zero).  Outputs:
``results.csv`` (parameters, summary metrics, error), ``summary.json`` (counts,
failures, statistics, where the time went), the figures ``error_distribution.png``,
``error_vs_<param>.png`` and ``heatmap.png`` (first two grid parameters) of
:mod:`softpcc.design.study.stats`, and, for studies of at most
:data:`SERIES_AUTO_MAX_RUNS` runs (``[outputs] series = true/false`` to choose),
each run's signals in ``runs/<key>.npz``.

Memory: the driver keeps no run's row.  The runs are made on demand from the stored
draws (:class:`Runs`), each finished run's numbers go into NumPy columns
(:class:`~softpcc.design.study.stats.StudyTable`: 8 bytes a value, the least that exact
percentiles need) beside where its line is in ``runs.jsonl``, and ``results.csv`` is
written from ``runs.jsonl`` in run order, one row at a time: about 100 bytes a run
(BENCHMARKS.md "Parameter studies").

Execution (:mod:`softpcc.design.study.execution`): a :class:`dask.distributed.LocalCluster`
(processes, 2 workers, 1 thread each) by default, or any Dask scheduler by address;
``"serial"`` runs in this process (the benchmark's baseline).  The workers get the
scenario and the FMUs from the driver through Dask, not through the file system.
"""

from __future__ import annotations

import csv
import hashlib
import json
import math
import time
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from softpcc import interrupt
from softpcc.design.study.execution import (Profile, connect, dask_settings, disconnect, make_bundle,
                                       run_on_client, run_one, split_params)
from softpcc.design.study.stats import StudyTable, figures, format_table, study_statistics
from softpcc.design.study.store import RunStore, scan
from softpcc.errors import SoftPCCError

__all__ = ["Study", "StudyResult", "load_study", "study_from_dict", "study_from_options",
           "run_study", "run_key", "run_one", "format_table"]

METRICS = ("rms_error_m", "rms_error_total_m", "max_error_m", "final_error_m",
           "saturated_fraction", "sim_time_s", "wall_time_s", "realtime_factor")


@dataclass
class Study:
    """A parsed study: the scenario and its runs (a :class:`Runs`, parameter dicts on demand)."""

    name: str
    scenario: Path
    base: dict
    grid: dict
    monte_carlo: dict
    runs: Sequence
    metrics: tuple = METRICS
    figures: bool = True
    path: Path | None = None
    series: bool | None = None  # keep each run's time series (None: only for small studies)
    sources: dict = field(default_factory=dict)
    """Where each parameter key was given (:func:`softpcc.design.study.check.key_sources`)."""

    @property
    def parameters(self) -> list:
        keys = list(self.grid)
        for k in self.monte_carlo.get("parameters", {}):
            if k not in keys:
                keys.append(k)
        return keys


_SPEC_RULES = {"uniform": (("low", None), ("high", None)),
               "normal": (("mean", None), ("std", ">= 0")),
               "lognormal": (("median", "> 0"), ("sigma", ">= 0"))}
"""Each distribution's numbers and the range each must be in (None: any finite number)."""


def check_spec(spec, key) -> None:
    """Refuse a Monte-Carlo spec whose numbers cannot be drawn, in one line naming the key.

    Raises
    ------
    SoftPCCError
        ``monte_carlo.parameters.KEY: normal std = -0.1: must be >= 0`` and the like.
    """
    where = f"monte_carlo.parameters.{key}"
    if not isinstance(spec, dict):
        raise SoftPCCError(f"{where}: expected a table like "
                           f"{{dist = \"uniform\", low = .., high = ..}}")
    dist = spec.get("dist", "uniform")
    if dist == "choice":
        if not isinstance(spec.get("values"), list) or not spec["values"]:
            raise SoftPCCError(f"{where}: choice needs a non-empty list of values")
        return
    if dist not in _SPEC_RULES:
        raise SoftPCCError(f"{where}: dist {dist!r} unknown (uniform, normal, lognormal, choice)")
    for name, rule in _SPEC_RULES[dist]:
        v = spec.get(name, 1.0 if name == "median" else None)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise SoftPCCError(f"{where}: {dist} {name} = {v!r}: must be a finite number")
        if (rule == ">= 0" and v < 0) or (rule == "> 0" and v <= 0):
            raise SoftPCCError(f"{where}: {dist} {name} = {v!r}: must be {rule}")
    if dist == "uniform" and spec["low"] > spec["high"]:
        raise SoftPCCError(f"{where}: uniform low = {spec['low']!r} > high = {spec['high']!r}")


def _sample(rng, spec, key) -> float:
    """One draw of ``spec`` (checked by :func:`check_spec`); a ``choice`` gives the index of its value."""
    dist = spec.get("dist", "uniform")
    if dist == "uniform":
        return float(rng.uniform(spec["low"], spec["high"]))
    if dist == "normal":
        return float(rng.normal(spec["mean"], spec["std"]))
    if dist == "lognormal":
        return float(spec.get("median", 1.0) * math.exp(rng.normal(0.0, spec["sigma"])))
    if dist == "choice":
        return float(rng.integers(len(spec["values"])))
    raise SoftPCCError(f"monte_carlo.parameters.{key}: dist {dist!r} unknown "
                       f"(uniform, normal, lognormal, choice)")


class Runs(Sequence):
    """A study's runs, each a parameter dict made when it is asked for.

    The runs are the grid points (full factorial, the first key varying slowest)
    times ``samples`` seeded Monte-Carlo draws per point.  Only the draws are
    stored, 8 bytes each (a ``choice`` as the index of its value): a
    10 000-run study does not hold 10 000 dicts.  The draws are those of one
    seeded generator in the order point, sample, parameter.
    """

    def __init__(self, grid: dict, mc: dict):
        self.grid = grid
        self.shape = tuple(len(v) for v in grid.values())
        self.points = math.prod(self.shape)
        self.specs = dict(mc.get("parameters") or {})
        self.samples = int(mc.get("samples", 1)) if self.specs else 1
        for k, spec in self.specs.items():
            check_spec(spec, k)
        rng = np.random.default_rng(int(mc.get("seed", 0)))
        self._draws = np.empty((self.points * self.samples, len(self.specs)))
        for i in range(len(self._draws)):
            for j, (k, spec) in enumerate(self.specs.items()):
                self._draws[i, j] = _sample(rng, spec, k)

    def __len__(self) -> int:
        return len(self._draws)

    def point(self, i: int) -> int:
        """Index of run ``i``'s grid point (in :func:`itertools.product` order)."""
        return i // self.samples

    def representatives(self) -> list:
        """Indices of runs that hold, between them, every grid point, every ``choice`` value
        and each other draw's smallest and largest value (what ``validate_study`` reads).

        Scenario keys are checked one at a time against an allowed range, so a draw
        inside its extremes is valid when they are.
        """
        idx = {p * self.samples for p in range(self.points) if self.samples}
        for j, spec in enumerate(self.specs.values()):
            col = self._draws[:, j]
            if spec.get("dist") == "choice":
                idx.update(np.unique(col, return_index=True)[1].tolist())
            elif col.size:
                idx.update((int(col.argmin()), int(col.argmax())))
        return sorted(idx)

    def __getitem__(self, i):
        if isinstance(i, slice):
            return [self[j] for j in range(*i.indices(len(self)))]
        if not -len(self) <= i < len(self):
            raise IndexError(f"run {i} of {len(self)}")
        i %= len(self)
        coords = np.unravel_index(self.point(i), self.shape) if self.shape else ()
        q = {k: vals[int(c)] for (k, vals), c in zip(self.grid.items(), coords)}
        for (k, spec), v in zip(self.specs.items(), self._draws[i]):
            q[k] = spec["values"][int(v)] if spec.get("dist") == "choice" else float(v)
        return q


def study_from_dict(data: dict, base_dir: Path = Path("."), path: Path | None = None) -> Study:
    """Build a :class:`Study` from the parsed TOML (see module docstring)."""
    if "scenario" not in data:
        raise SoftPCCError(f"{path or 'study'}: 'scenario' missing (path of a closed-loop scenario)")
    scen = Path(data["scenario"])
    if not scen.is_absolute():
        scen = (Path(base_dir) / scen).resolve()
    base = dict(data.get("base", {}))
    grid = {k: list(v) if isinstance(v, (list, tuple)) else [v] for k, v in data.get("grid", {}).items()}
    mc = dict(data.get("monte_carlo", {}))
    out = data.get("outputs", {})
    return Study(name=str(data.get("name", path.stem if path else "study")), scenario=scen, base=base,
                 grid=grid, monte_carlo=mc, runs=Runs(grid, mc),
                 metrics=tuple(out.get("metrics", METRICS)), figures=bool(out.get("figures", True)),
                 path=path, series=None if out.get("series") is None else bool(out["series"]))


def _read_study(p: Path) -> dict:
    try:
        return tomllib.loads(p.read_text(encoding="utf-8"))
    except OSError as e:
        raise SoftPCCError(f"{p}: cannot read study: {e.strerror or e}") from None
    except tomllib.TOMLDecodeError as e:
        raise SoftPCCError(f"{p}: invalid TOML: {e}") from None


def load_study(path) -> Study:
    """Read a study TOML file."""
    from softpcc.design.study.check import key_sources

    p = Path(path)
    data = _read_study(p)
    st = study_from_dict(data, p.resolve().parent, p)
    st.sources = key_sources(p, file_data=data)
    return st


def study_from_options(study_file=None, scenario=None, grid: dict | None = None,
                       sample: dict | None = None, samples: int | None = None,
                       seed: int | None = None, base: dict | None = None,
                       name: str | None = None) -> Study:
    """A study declared in code or on the command line, optionally on top of a study file.

    Parameters
    ----------
    study_file : path, optional
        A study TOML file to start from (its ``scenario``, ``[base]``,
        ``[grid]`` and ``[monte_carlo]``); the other options add to or
        replace its entries.
    scenario : path, optional
        The closed-loop scenario (required without ``study_file``).
    grid : dict, optional
        ``{"regulator.delay": [0.08, 0.12]}``: grid values per parameter.
    sample : dict, optional
        ``{"plant_scale.mass": {"dist": "normal", "mean": 1.0, "std": 0.1}}``.
    samples, seed : int, optional
        Monte-Carlo samples per grid point and the generator's seed.
    base : dict, optional
        Overrides applied to every run (``{"duration": 3.0}``).
    """
    data: dict = {}
    base_dir = Path.cwd()
    path = None
    if study_file is not None:
        path = Path(study_file)
        data = _read_study(path)
        base_dir = path.resolve().parent
    if scenario is not None:
        data["scenario"] = str(Path(scenario).resolve())
    if name is not None:
        data["name"] = name
    data["base"] = {**data.get("base", {}), **(base or {})}
    data["grid"] = {**data.get("grid", {}), **(grid or {})}
    mc = dict(data.get("monte_carlo", {}))
    mc["parameters"] = {**mc.get("parameters", {}), **(sample or {})}
    if samples is not None:
        if samples < 1:
            raise SoftPCCError(f"samples = {samples}: must be >= 1")
        mc["samples"] = samples
    if seed is not None:
        mc["seed"] = seed
    file_data = {k: dict(v) if isinstance(v, dict) else v for k, v in data.items()} \
        if study_file is not None else None
    data["monte_carlo"] = mc
    if "scenario" not in data:
        raise SoftPCCError("a study needs a scenario: give a study file or --scenario FILE")
    from softpcc.design.study.check import key_sources

    st = study_from_dict(data, base_dir, path)
    st.sources = key_sources(study_file, base, grid, sample, file_data)
    return st


def run_key(scenario_text: str, base: dict, params: dict) -> str:
    """Hash of a run: scenario file content, base overrides and the run's parameters."""
    blob = json.dumps({"scenario": hashlib.sha256(scenario_text.encode()).hexdigest(),
                       "base": base, "params": params}, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


@dataclass
class StudyResult:
    """Result of :func:`run_study`.

    Attributes
    ----------
    table : softpcc.design.study.stats.StudyTable
        The runs' parameters and metrics as NumPy columns (``table.column("rms_error_m")``).
    summary : dict
        What ``summary.json`` holds.
    files : list of str
        The files written into the study directory.
    error : str or None
        The first failed run's reason.
    """

    table: StudyTable
    summary: dict
    files: list = field(default_factory=list)
    error: str | None = None
    runs_file: Path | None = None
    offsets: np.ndarray | None = None

    @property
    def rows(self) -> "RunRows":
        """Every run's full row (a dict), in run order: a view that reads ``runs.jsonl``
        one line at a time as it is iterated (nothing held)."""
        return RunRows(self.runs_file, self.offsets)


class RunRows:
    """The rows of a study's runs, read from ``runs.jsonl`` each time they are iterated."""

    def __init__(self, path: Path | None, offsets: np.ndarray | None):
        self.path = path
        self.offsets = offsets if offsets is not None else np.zeros(0, dtype=np.int64)

    def __len__(self) -> int:
        return int((self.offsets >= 0).sum())

    def __iter__(self):
        return (row for _, row in _rows_in_order(self.path, self.offsets))


# above this many runs a study keeps only the summary row of each run, unless its
# [outputs] series says otherwise: a 10 s E1 run's signals are ~1 MB compressed
SERIES_AUTO_MAX_RUNS = 50
MAX_FAILURES_LISTED = 200


def _task(st: Study, scen_text: str, i: int, series: bool) -> dict:
    p = st.runs[i]
    return {"key": run_key(scen_text, st.base, p), "index": i, "params": p, "base": st.base,
            "scenario": str(st.scenario), "metrics": list(st.metrics), "series": series}


def study_tasks(st: Study, series: bool = False, which=None):
    """The study's runs as tasks for :func:`run_one` (``key``, ``index``, ``params`` ...), made one at a time.

    ``which``: the run indices (default: all).
    """
    scen_text = st.scenario.read_text(encoding="utf-8")
    return (_task(st, scen_text, int(i), series) for i in (range(len(st.runs)) if which is None else which))


def local_fmus(st: Study) -> dict | None:
    """The base robot's FMUs for runs in this process (the ``fmus`` entry of a task for :func:`run_one`)."""
    from softpcc.loop.config import loop_config
    from softpcc.loop.fmus import fmus_for
    from softpcc.scenario import load_scenario

    over, _, _ = split_params(st.base)
    sc = load_scenario(st.scenario, overrides=over)
    cfg = loop_config(sc)
    paths = fmus_for(sc.robot(), fmi_version=cfg.fmi_version, plant_model=cfg.plant_model)
    if cfg.plant_fmu is not None:  # [plant] fmu: the external plant
        paths["plant"] = cfg.plant_fmu
    return {"robot": repr(sc.robot()), "paths": {k: str(p) for k, p in paths.items()}}


def _run_cluster(st: Study, todo, count: int, save, scheduler, workers: int) -> tuple:
    """Run the ``count`` tasks of ``todo`` on Dask; returns ``(profile dict, number of workers)``."""
    prof = Profile()
    # first the FMUs and the imports they need, then the cluster: a local
    # cluster's workers are forked from this process and inherit both
    bundle = make_bundle(st.scenario, st.base)
    with dask_settings():
        t = time.perf_counter()
        client, cluster = connect(scheduler, workers)
        prof.connect_s = time.perf_counter() - t
        try:
            n_workers = len(client.scheduler_info().get("workers", {})) or workers
            run_on_client(client, todo, save, bundle, prof, count=count)
            # workers that joined during the study count too
            n_workers = max(n_workers, len(prof.busy_s))
        except KeyboardInterrupt:
            # the cluster is closed with tasks in flight: its log of them is not news
            import logging
            logging.getLogger("distributed").setLevel(logging.CRITICAL)
            raise
        finally:
            t = time.perf_counter()
            disconnect(client, cluster)
            prof.close_s = time.perf_counter() - t
    return prof.as_dict(n_workers), n_workers


class _Ledger:
    """Where each run's line is in ``runs.jsonl`` and its numbers: 8 bytes a value, no row kept."""

    def __init__(self, st: Study, store: RunStore):
        self.store = store
        self.table = StudyTable(st)
        self.offsets = np.full(len(st.runs), -1, dtype=np.int64)

    def record(self, i: int, row: dict, offset: int) -> None:
        self.offsets[i] = offset
        self.table.set(i, row)

    def forget(self, i: int) -> None:
        self.offsets[i] = -1
        self.table.done[i] = False

    def resume(self, st: Study, scen_text: str, retry_failed: bool) -> None:
        """Mark the runs already in the store, by key (its last line wins)."""
        for row in self.store.legacy():  # an older directory's runs/<key>.json
            self.store.add(row)
        if not self.store.path.is_file():
            return
        keys = np.array([int(run_key(scen_text, st.base, p), 16) for p in st.runs], dtype=np.uint64)
        order = np.argsort(keys, kind="stable")
        keys = keys[order]
        for offset, row in scan(self.store.path):
            try:
                k = np.uint64(int(row["key"], 16))
            except (TypeError, ValueError):
                continue
            for i in order[np.searchsorted(keys, k):np.searchsorted(keys, k, side="right")]:
                if retry_failed and row.get("error"):
                    self.forget(int(i))
                else:
                    self.record(int(i), row, offset)


def _rows_in_order(path: Path, offsets: np.ndarray):
    """``(index, row)`` of every recorded run, in run order, read from ``runs.jsonl`` by offset."""
    which = np.flatnonzero(offsets >= 0)
    if not which.size:
        return
    with open(path, "rb") as fh:
        for i in which:
            fh.seek(int(offsets[i]))
            yield int(i), {**json.loads(fh.readline()), "index": int(i)}


def run_study(study, out_dir, scheduler: str | None = None, workers: int = 2,
              retry_failed: bool = False, quiet: bool = True) -> StudyResult:
    """Run a study (path or :class:`Study`) into ``out_dir``; resumes finished runs.

    Every finished run is appended to ``out_dir/runs.jsonl`` at once
    (:class:`~softpcc.design.study.store.RunStore`); at the end come
    ``results.csv`` (one row per run: parameters, metrics, error),
    ``summary.json`` (counts, failures with their reasons, the statistics of
    :func:`~softpcc.design.study.stats.study_statistics`, where the time went)
    and the figures.  The driver keeps no run's row: only its numbers (a
    :class:`~softpcc.design.study.stats.StudyTable`) and where its line is in
    ``runs.jsonl``, from which ``results.csv`` is then written in run order --
    a study's memory grows by about 100 bytes a run, whatever the runs hold.

    Parameters
    ----------
    scheduler : str, optional
        ``None``: a LocalCluster of ``workers`` processes (1 thread each);
        ``"tcp://host:port"``: an existing Dask scheduler (its workers need
        softpcc installed, not the driver's files); ``"serial"``: in this
        process, one run after the other.
    retry_failed : bool
        Redo runs recorded with an error (default: keep them).

    Returns
    -------
    StudyResult
        ``summary["failed"]`` counts the runs that failed (``summary["failures"]``
        says why); the caller decides what that means for its exit status.
    """
    from softpcc.design.study.check import validate_study
    from softpcc.design.study.execution import start_forkserver

    if scheduler is None:  # a local cluster: its workers' forkserver starts meanwhile
        start_forkserver()
    st = study if isinstance(study, Study) else load_study(study)
    validate_study(st, st.sources)
    out = Path(out_dir)
    try:
        scen_text = st.scenario.read_text(encoding="utf-8")
    except OSError as e:
        raise SoftPCCError(f"{st.scenario}: cannot read scenario: {e.strerror or e}") from None
    series = st.series if st.series is not None else len(st.runs) <= SERIES_AUTO_MAX_RUNS
    _claim(out, st, scen_text)
    store = RunStore(out)
    ledger = _Ledger(st, store)
    ledger.resume(st, scen_text, retry_failed)
    todo = np.flatnonzero(~ledger.table.done)
    t0 = time.perf_counter()

    done = [0]

    def save(row):
        ledger.record(row["index"], row, store.add(row))
        done[0] += 1
        if not quiet:
            print(run_line(row, done[0], int(todo.size), st.metrics), flush=True)

    profile, n_workers = None, 1
    tasks = study_tasks(st, series, todo)
    try:
        if todo.size and scheduler == "serial":
            pre = local_fmus(st)
            for t in tasks:
                interrupt.check()
                save(run_one({**t, "fmus": pre}))
        elif todo.size:
            profile, n_workers = _run_cluster(st, tasks, int(todo.size), save, scheduler, workers)
    finally:
        store.close()
    wall = time.perf_counter() - t0
    return _finish(out, st, ledger, {
        "name": st.name, "scenario": str(st.scenario), "runs": len(st.runs), "executed": int(todo.size),
        "resumed": len(st.runs) - int(todo.size), "wall_time_s": wall, "series": series,
        "scheduler": scheduler or f"LocalCluster({workers} processes)", "workers": n_workers,
        "parameters": st.parameters, "profile": profile})


def run_line(row: dict, k: int, n: int, metrics=METRICS) -> str:
    """A finished run's line: ``run 3/24 (#17 9820f7ad0eac340e): rms 0.0309 mm, max 0.0521 mm``.

    ``k`` of the ``n`` runs this call executes; errors in mm, as the tables.
    """
    head = f"run {k}/{n} (#{row['index']} {row['key']})"
    if row.get("error"):
        return f"{head}: failed: {' '.join(str(row['error']).split())}"
    shown = [(m.replace("_error_m", ""), row["metrics"].get(m)) for m in metrics
             if m in ("rms_error_m", "max_error_m")]
    vals = ", ".join(f"{name} {v * 1e3:.4g} mm" for name, v in shown if v is not None)
    return f"{head}: {vals or 'done'}"


def _claim(out: Path, st: Study, scen_text: str) -> None:
    """Refuse an output folder that holds another study's runs; mark it as this study's.

    A study is its scenario (the file's text), its base overrides and the names
    of its parameters: more grid values or samples of the same study resume in
    the same folder; anything else would mix two studies' runs in
    ``runs.jsonl`` and leave the other's figures behind.
    """
    from softpcc.outputs.results import atomic_write_text

    ident = {"scenario": str(st.scenario),
             "scenario_sha256": hashlib.sha256(scen_text.encode()).hexdigest(),
             "base": json.loads(json.dumps(st.base, sort_keys=True, default=str)),
             "parameters": sorted(st.parameters)}
    f = out / "study.json"
    old = None
    if f.is_file():
        try:
            old = json.loads(f.read_text())
        except (OSError, ValueError):
            old = None
    elif (out / "runs.jsonl").is_file():  # a folder from before study.json
        row = next((r for _, r in scan(out / "runs.jsonl")), None)
        if row is not None and sorted(row.get("params", {})) != ident["parameters"]:
            old = {**ident, "parameters": sorted(row.get("params", {}))}
    if old is not None:
        diff = [k for k in ("scenario_sha256", "base", "parameters") if old.get(k) != ident[k]]
        if diff:
            what = {"scenario_sha256": f"scenario {old.get('scenario')}",
                    "base": f"base {old.get('base')}",
                    "parameters": f"parameters {', '.join(old.get('parameters') or []) or 'none'}"}
            raise SoftPCCError(f"{out}: holds the runs of another study ({'; '.join(what[k] for k in diff)}); "
                               f"give another --out, or remove {out} to start it clean")
    if not f.is_file() or old != ident:
        out.mkdir(parents=True, exist_ok=True)
        atomic_write_text(f, json.dumps(ident, indent=2) + "\n")


def _finish(out: Path, st: Study, ledger: _Ledger, summary: dict) -> StudyResult:
    """Table, statistics, figures and ``summary.json`` of a study's runs."""
    from softpcc.outputs.results import atomic_write_text

    files = _write_table(out, st, ledger)
    t = ledger.table
    stats = study_statistics(st, t)
    if st.figures:
        files += figures(out, st, t, stats)
    bad = np.flatnonzero(t.done & t.failed)
    first = np.where(t.done & t.failed, ledger.offsets, -1)
    first[bad[MAX_FAILURES_LISTED:]] = -1  # summary.json lists the first ones
    failures = [{"index": i, "key": row["key"], "error": row["error"]}
                for i, row in _rows_in_order(ledger.store.path, first)]
    summary = {**summary, "failed": int(bad.size), "failures": failures, "statistics": stats}
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=2, default=str))
    files.append("summary.json")
    return StudyResult(t, summary, files, error=failures[0]["error"] if failures else None,
                       runs_file=ledger.store.path, offsets=ledger.offsets)


def _write_table(out: Path, st: Study, ledger: _Ledger) -> list:
    """``results.csv`` in run order, streamed from ``runs.jsonl`` (one row in memory at a time)."""
    from softpcc.outputs.results import atomic_open

    params = st.parameters
    cols = ["index", "key"] + params + list(st.metrics) + ["error"]
    with atomic_open(out / "results.csv", "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(cols)
        for i, r in _rows_in_order(ledger.store.path, ledger.offsets):
            w.writerow([i, r["key"]] + [r["params"].get(p, "") for p in params]
                       + [r["metrics"].get(m, "") if r["metrics"].get(m) is not None else ""
                          for m in st.metrics] + [r.get("error") or ""])
    return ["results.csv"]
