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
* ``plant.<key>`` of the scenario's ``[plant]`` section (``plant.model``,
  ``plant.scale.mass``, ``plant.regulator.delay_offset``,
  ``plant.uncertainty.seed`` …; :mod:`softpcc.scenario.schema`) — the robot
  the loop meets, the controller's model unchanged; ``plant_scale.<name>``
  with a ``[plant.scale]`` name (``mass``, ``a4`` …) is the same as
  ``plant.scale.<name>``;
* ``plant.<fmu parameter>`` (e.g. ``plant.seg1.mass``) — a plant-only
  absolute value of one FMU parameter, through ``LoopConfig.plant_parameters``;
  ``plant_scale.<fmu parameter>`` (``plant_scale.seg1.a4``) a factor on it.

Every run is a full co-simulation of the FMUs (:func:`softpcc.loop.master.run_scenario`),
keyed by a hash of its parameters and the scenario file's content; each
result is written to ``DIR/runs/<key>.json`` as it arrives, so a study that
is run again on the same ``DIR`` skips finished runs (resume).  A failing
run is recorded with its error and does not stop the study.  Outputs:
``results.csv`` (parameters, summary metrics, error), ``study.json`` and the
figures ``error_vs_<param>.png`` and ``heatmap.png`` (first two grid
parameters).

Execution: a :class:`dask.distributed.LocalCluster` (processes, 2 workers, 1
thread each) by default, or an existing scheduler by address; ``"serial"``
runs in this process (the benchmark's baseline).  Each worker builds or
loads the FMUs itself (they are cached on disk, :func:`softpcc.loop.master.fmus_for`).
"""

from __future__ import annotations

import csv
import hashlib
import itertools
import json
import math
import time
import tomllib
import traceback
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from softpcc.errors import SoftPCCError

METRICS = ("rms_error_m", "rms_error_total_m", "max_error_m", "final_error_m",
           "saturated_fraction", "sim_time_s", "wall_time_s", "realtime_factor")


@dataclass
class Study:
    """A parsed study: the scenario and the list of runs (parameter dicts)."""

    name: str
    scenario: Path
    base: dict
    grid: dict
    monte_carlo: dict
    runs: list
    metrics: tuple = METRICS
    figures: bool = True
    path: Path | None = None

    @property
    def parameters(self) -> list:
        keys = list(self.grid)
        for k in self.monte_carlo.get("parameters", {}):
            if k not in keys:
                keys.append(k)
        return keys


def _sample(rng, spec, key):
    if not isinstance(spec, dict):
        raise SoftPCCError(f"monte_carlo.parameters.{key}: expected a table like "
                           f"{{dist = \"uniform\", low = .., high = ..}}")
    dist = spec.get("dist", "uniform")
    if dist == "uniform":
        return float(rng.uniform(spec["low"], spec["high"]))
    if dist == "normal":
        return float(rng.normal(spec["mean"], spec["std"]))
    if dist == "lognormal":
        return float(spec.get("median", 1.0) * math.exp(rng.normal(0.0, spec["sigma"])))
    if dist == "choice":
        vals = spec["values"]
        return vals[int(rng.integers(len(vals)))]
    raise SoftPCCError(f"monte_carlo.parameters.{key}: dist {dist!r} unknown "
                       f"(uniform, normal, lognormal, choice)")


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
    points = [dict(zip(grid, combo)) for combo in itertools.product(*grid.values())] if grid else [{}]
    runs = []
    if mc.get("parameters"):
        n = int(mc.get("samples", 1))
        rng = np.random.default_rng(int(mc.get("seed", 0)))
        for p in points:
            for _ in range(n):
                q = dict(p)
                for k, spec in mc["parameters"].items():
                    q[k] = _sample(rng, spec, k)
                runs.append(q)
    else:
        runs = points
    out = data.get("outputs", {})
    return Study(name=str(data.get("name", path.stem if path else "study")), scenario=scen, base=base,
                 grid=grid, monte_carlo=mc, runs=runs,
                 metrics=tuple(out.get("metrics", METRICS)), figures=bool(out.get("figures", True)),
                 path=path)


def _read_study(p: Path) -> dict:
    try:
        return tomllib.loads(p.read_text(encoding="utf-8"))
    except OSError as e:
        raise SoftPCCError(f"{p}: cannot read study: {e.strerror or e}") from None
    except tomllib.TOMLDecodeError as e:
        raise SoftPCCError(f"{p}: invalid TOML: {e}") from None


def load_study(path) -> Study:
    """Read a study TOML file."""
    p = Path(path)
    return study_from_dict(_read_study(p), p.resolve().parent, p)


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
    data["monte_carlo"] = mc
    if "scenario" not in data:
        raise SoftPCCError("a study needs a scenario: give a study file or --scenario FILE")
    return study_from_dict(data, base_dir, path)


def run_key(scenario_text: str, base: dict, params: dict) -> str:
    """Hash of a run: scenario file content, base overrides and the run's parameters."""
    blob = json.dumps({"scenario": hashlib.sha256(scenario_text.encode()).hexdigest(),
                       "base": base, "params": params}, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _split(params: dict):
    """Scenario overrides, absolute plant FMU values and per-FMU-parameter factors.

    ``plant.<key>`` of the scenario's ``[plant]`` schema (``plant.scale.mass``,
    ``plant.uncertainty.seed`` …) and ``plant_scale.<name>`` for a
    ``[plant.scale]`` name (an alias of ``plant.scale.<name>``) are scenario
    overrides, read and validated like any other; ``plant.seg<i>.<name>``
    (an absolute FMU value) and ``plant_scale.seg<i>.<name>`` act on one
    FMU parameter.
    """
    from softpcc.scenario.schema import PLANT_SCALE_KEYS

    over, plant, scale = {}, {}, {}
    for k, v in params.items():
        if k.startswith("plant_scale.") and k[12:] in PLANT_SCALE_KEYS:
            over["plant.scale." + k[12:]] = v
        elif k.startswith("plant.") and k.split(".")[1] not in _PLANT_SECTION_KEYS:
            plant[k[6:]] = float(v)
        elif k.startswith("plant_scale."):
            scale[k[12:]] = float(v)
        else:
            over[k] = v
    return over, plant, scale


_PLANT_SECTION_KEYS = ("model", "sections", "scale", "regulator", "uncertainty")
"""Keys of the scenario's ``[plant]`` section (the rest of ``plant.*`` are FMU parameters)."""


def run_one(task: dict) -> dict:
    """One study run (executed on a worker): a full co-simulation; never raises."""
    t0 = time.perf_counter()
    row = {"key": task["key"], "index": task["index"], "params": task["params"], "error": None,
           "metrics": {}}
    try:
        from softpcc.model import dynamics as dyn_mod
        from softpcc.loop.config import loop_config
        from softpcc.loop.master import run_scenario
        from softpcc.scenario import load_scenario

        over, plant, scale = _split({**task["base"], **task["params"]})
        sc = load_scenario(task["scenario"], overrides=over)
        cfg = loop_config(sc)
        if plant or scale:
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
            cfg.plant_parameters = pp
        # the driver's FMUs, if they are this run's (a run that changes the
        # robot builds or finds its own): spares each worker building the
        # symbolic plant model just to look its FMUs up in the cache
        pre = task.get("fmus")
        fm = None
        if pre and pre["robot"] == repr(sc.robot()) and pre["fmi_version"] == cfg.fmi_version \
                and pre.get("plant") == [cfg.plant_model, cfg.plant_sections] \
                and all(Path(v).is_file() for v in pre["paths"].values()):
            fm = {k: Path(v) for k, v in pre["paths"].items()}
        res = run_scenario(sc, cfg=cfg, fmus=fm)
        row["metrics"] = {k: res.summary.get(k) for k in task["metrics"]}
        if res.summary.get("failed"):
            row["error"] = str(res.summary["failed"])
    except Exception as e:  # a failing run is recorded, the study goes on
        row["error"] = f"{type(e).__name__}: {' '.join(str(e).split())}"
        row["traceback"] = traceback.format_exc(limit=6)
    row["run_wall_s"] = time.perf_counter() - t0
    return row


def run_batch(tasks: list) -> list:
    """Several study runs one after the other (one Dask task); never raises."""
    return [run_one(t) for t in tasks]


@dataclass
class StudyResult:
    """Result of :func:`run_study`."""

    rows: list
    summary: dict
    files: list = field(default_factory=list)
    error: str | None = None


def _prepare_fmus(scenario: Path, base: dict) -> dict:
    """Build the FMUs once on the driver, for the local workers to load.

    Returns the robot they are for (its repr), the FMI version and the paths.
    """
    from softpcc.loop.config import loop_config
    from softpcc.loop.master import fmus_for
    from softpcc.scenario import load_scenario

    over, _, _ = _split(base)
    sc = load_scenario(scenario, overrides=over)
    cfg = loop_config(sc)
    v = cfg.fmi_version
    paths = fmus_for(sc.robot(), fmi_version=v, plant_model=cfg.plant_model,
                     sections=cfg.plant_sections)
    return {"robot": repr(sc.robot()), "fmi_version": v,
            "plant": [cfg.plant_model, cfg.plant_sections],
            "paths": {k: str(p) for k, p in paths.items()}}


def _client(scheduler, workers: int):
    from dask.distributed import Client, LocalCluster

    if scheduler:
        return Client(scheduler), None
    import dask

    # the workers' statistical profiler samples every thread's stack every
    # 10 ms, which taxes a Python-heavy master loop
    with dask.config.set({"distributed.worker.profile.enabled": False}):
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                               dashboard_address=None, env={"OMP_NUM_THREADS": "1",
                                                            "OPENBLAS_NUM_THREADS": "1"})
    return Client(cluster), cluster


def run_study(study, out_dir, scheduler: str | None = None, workers: int = 2,
              retry_failed: bool = False, quiet: bool = True) -> StudyResult:
    """Run a study (path or :class:`Study`) into ``out_dir``; resumes finished runs.

    Parameters
    ----------
    scheduler : str, optional
        ``None``: a LocalCluster of ``workers`` processes (1 thread each);
        ``"tcp://host:port"``: an existing Dask scheduler; ``"serial"``: in
        this process, one run after the other.
    retry_failed : bool
        Redo runs recorded with an error (default: keep them).
    """
    st = study if isinstance(study, Study) else load_study(study)
    out = Path(out_dir)
    runs_dir = out / "runs"
    runs_dir.mkdir(parents=True, exist_ok=True)
    try:
        scen_text = st.scenario.read_text(encoding="utf-8")
    except OSError as e:
        raise SoftPCCError(f"{st.scenario}: cannot read scenario: {e.strerror or e}") from None
    tasks = []
    for i, p in enumerate(st.runs):
        key = run_key(scen_text, st.base, p)
        tasks.append({"key": key, "index": i, "params": p, "base": st.base,
                      "scenario": str(st.scenario), "metrics": list(st.metrics)})
    done = {}
    for t in tasks:
        f = runs_dir / f"{t['key']}.json"
        if f.is_file():
            try:
                row = json.loads(f.read_text(encoding="utf-8"))
            except (OSError, json.JSONDecodeError):
                continue
            if row.get("error") and retry_failed:
                continue
            done[t["key"]] = row
    todo = [t for t in tasks if t["key"] not in done]
    t0 = time.perf_counter()

    def save(row):
        tmp = runs_dir / f".{row['key']}.tmp"
        tmp.write_text(json.dumps(row, indent=1, default=str), encoding="utf-8")
        tmp.replace(runs_dir / f"{row['key']}.json")
        done[row["key"]] = row
        if not quiet:
            msg = row["error"] or f"rms {row['metrics'].get('rms_error_m')}"
            print(f"run {row['index']:4d} {row['key']}: {msg}", flush=True)

    n_workers = 1
    if todo:
        if scheduler == "serial":
            for t in todo:
                save(run_one(t))
        else:
            import concurrent.futures

            from dask.distributed import as_completed

            # the cluster starts (worker processes spawning and importing) while
            # this process builds or finds the FMUs
            with concurrent.futures.ThreadPoolExecutor(1) as ex:
                starting = ex.submit(_client, scheduler, workers)
                if not scheduler:
                    try:
                        pre = _prepare_fmus(st.scenario, st.base)
                        todo = [{**t, "fmus": pre} for t in todo]
                    except Exception:  # the runs will report it
                        pass
                client, cluster = starting.result()
            try:
                n_workers = len(client.scheduler_info().get("workers", {})) or workers
                # a few runs per task: fewer scheduler round trips on the driver,
                # which shares the machine with the workers; about eight tasks
                # per worker still balance the load
                per = max(1, min(8, len(todo) // (8 * max(n_workers, 1))))
                batches = [todo[i:i + per] for i in range(0, len(todo), per)]
                futs = client.map(run_batch, batches, pure=False)
                for fut in as_completed(futs):
                    try:
                        rows_ = fut.result()
                    except Exception as e:  # worker died: record, go on
                        rows_ = [{"key": t["key"], "index": t["index"], "params": t["params"],
                                  "metrics": {}, "error": f"{type(e).__name__}: {e}"}
                                 for t in batches[futs.index(fut)]]
                    for row in rows_:
                        save(row)
            finally:
                client.close()
                if cluster is not None:
                    cluster.close()
    wall = time.perf_counter() - t0
    rows = [done[t["key"]] for t in tasks if t["key"] in done]
    files = _write_table(out, st, rows)
    if st.figures:
        files += _figures(out, st, rows)
    summary = {"name": st.name, "scenario": str(st.scenario), "runs": len(tasks),
               "executed": len(todo), "resumed": len(tasks) - len(todo),
               "failed": sum(1 for r in rows if r.get("error")), "wall_time_s": wall,
               "scheduler": scheduler or f"LocalCluster({workers} processes)", "workers": n_workers,
               "parameters": st.parameters}
    from softpcc.outputs.results import atomic_write_text

    atomic_write_text(out / "study.json", json.dumps(summary, indent=2))
    files.append("study.json")
    return StudyResult(rows, summary, files)


def _write_table(out: Path, st: Study, rows: list) -> list:
    params = st.parameters
    cols = ["index", "key"] + params + list(st.metrics) + ["error"]
    from softpcc.outputs.results import atomic_open

    with atomic_open(out / "results.csv", "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(cols)
        for r in sorted(rows, key=lambda r: r["index"]):
            w.writerow([r["index"], r["key"]] + [r["params"].get(p, "") for p in params]
                       + [r["metrics"].get(m, "") if r["metrics"].get(m) is not None else ""
                          for m in st.metrics] + [r.get("error") or ""])
    return ["results.csv"]


def _figures(out: Path, st: Study, rows: list) -> list:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    metric = "rms_error_m" if "rms_error_m" in st.metrics else st.metrics[0]
    ok = [r for r in rows if not r.get("error") and r["metrics"].get(metric) is not None]
    files = []
    for p in st.parameters:
        xs = [r["params"].get(p) for r in ok]
        if not xs or not all(isinstance(x, (int, float)) for x in xs):
            continue
        ys = [r["metrics"][metric] * 1e3 for r in ok]
        fig, ax = plt.subplots(figsize=(5, 3.5))
        ax.plot(xs, ys, "o", ms=4)
        ax.set_xlabel(p)
        ax.set_ylabel(f"{metric} [mm]")
        ax.set_title(st.name, fontsize=9)
        fig.tight_layout()
        name = "error_vs_" + p.replace(".", "_") + ".png"
        fig.savefig(out / name, dpi=100)
        plt.close(fig)
        files.append(name)
    gk = [k for k in st.grid if len(st.grid[k]) > 1]
    if len(gk) >= 2:
        a, b = gk[:2]
        va, vb = st.grid[a], st.grid[b]
        Z = np.full((len(vb), len(va)), np.nan)
        for i, x in enumerate(va):
            for j, y in enumerate(vb):
                vals = [r["metrics"][metric] for r in ok if r["params"].get(a) == x and r["params"].get(b) == y]
                if vals:
                    Z[j, i] = np.mean(vals) * 1e3
        fig, ax = plt.subplots(figsize=(5.5, 4))
        im = ax.imshow(Z, origin="lower", aspect="auto", cmap="viridis")
        ax.set_xticks(range(len(va)), [f"{x:g}" for x in va])
        ax.set_yticks(range(len(vb)), [f"{y:g}" for y in vb])
        ax.set_xlabel(a)
        ax.set_ylabel(b)
        fig.colorbar(im, ax=ax, label=f"{metric} [mm] (failed runs blank)")
        fig.tight_layout()
        fig.savefig(out / "heatmap.png", dpi=100)
        plt.close(fig)
        files.append("heatmap.png")
    return files
