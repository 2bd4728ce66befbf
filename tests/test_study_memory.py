"""A study's driver holds O(1) memory per run (issue 15: 10 000 runs with flat memory).

The runs are cheap stand-ins (``study_exec._simulate`` replaced by a function returning
a summary), so many of them go through the real code path -- study, tasks, validation,
the Dask client and local cluster (its workers are forked and inherit the stand-in),
``runs.jsonl``, the table, ``results.csv``, the statistics -- in seconds.  Python's
allocations in the driver (all its threads: the local scheduler too) are traced with
``tracemalloc`` as the rows arrive; the growth per run is the slope of a straight
line through them.  The driver keeps a run's numbers (about 100 bytes, allocated up
front) and no row: before, it kept every row (1.4 kB a run here) and Dask kept the
last 1000 messages of every comm (task batches: 1.6 kB a run).
"""
import csv
import json
import tracemalloc
from types import SimpleNamespace

import numpy as np
import pytest
from helpers import ROOT

E1 = ROOT / "scenarios" / "e1_circle.toml"
PER_RUN_LIMIT = 400  # bytes of growth a run, after the first quarter


def _fake_simulate(task, bundle):
    d = task["params"]["regulator.delay"]
    return SimpleNamespace(summary={"rms_error_m": 1e-2 * d, "max_error_m": 2e-2 * d,
                                    "final_error_m": 1e-3, "saturated_fraction": 0.0,
                                    "sim_time_s": 2.0, "wall_time_s": 1e-3, "realtime_factor": 2e3})


@pytest.fixture
def cheap_runs(monkeypatch):
    from softpcc.design import study, study_exec

    monkeypatch.setattr(study_exec, "_simulate", _fake_simulate)
    monkeypatch.setattr(study, "local_fmus", lambda st: None)
    monkeypatch.setattr(study, "make_bundle", lambda scen, base: study_exec.Bundle(
        "fake", str(scen), {scen.name: scen.read_bytes()}, None, {}, "", 2))
    return study


def _study(n):
    from softpcc.design.study import study_from_dict

    return study_from_dict({"name": "memory", "scenario": str(E1), "base": {"duration": 2.0},
                            "monte_carlo": {"samples": n, "seed": 1, "parameters": {
                                "regulator.delay": {"dist": "uniform", "low": 0.06, "high": 0.15},
                                "plant_scale.mass": {"dist": "normal", "mean": 1.0, "std": 0.1}}},
                            "outputs": {"figures": False, "series": False}}, ROOT)


def _traced_growth(monkeypatch, study, n, out, **kw):
    """Bytes of traced memory per run over the last three quarters of the runs (fit)."""
    from softpcc.design import study_store

    add, samples = study_store.RunStore.add, []

    def traced_add(self, row):
        offset = add(self, row)
        samples.append(tracemalloc.get_traced_memory()[0])
        return offset

    monkeypatch.setattr(study_store.RunStore, "add", traced_add)
    tracemalloc.start()
    try:
        res = study.run_study(_study(n), out, **kw)
    finally:
        tracemalloc.stop()
    assert res.summary["failed"] == 0 and len(samples) == n
    k = np.arange(n // 4, n)
    return np.polyfit(k, np.asarray(samples, float)[n // 4:], 1)[0], res


def test_serial_study_driver_memory_per_run_is_bounded(cheap_runs, monkeypatch, tmp_path):
    slope, res = _traced_growth(monkeypatch, cheap_runs, 3000, tmp_path / "s", scheduler="serial")
    assert slope < PER_RUN_LIMIT, f"{slope:.0f} bytes a run"
    # and what streamed to disk is the whole study, in run order, with the numbers kept
    rows = list(csv.DictReader(open(tmp_path / "s" / "results.csv", newline="")))
    assert [int(r["index"]) for r in rows] == list(range(3000))
    delay = np.array([float(r["regulator.delay"]) for r in rows])
    np.testing.assert_array_equal(res.table.column("rms_error_m"), 1e-2 * delay)
    s = json.loads((tmp_path / "s" / "summary.json").read_text())
    assert s["statistics"]["overall"]["rms_error_m"]["p95"] == pytest.approx(
        np.percentile(1e-2 * delay, 95), rel=1e-12)


def test_cluster_study_driver_memory_per_run_is_bounded(cheap_runs, monkeypatch, tmp_path):
    """The same through a LocalCluster: Dask's bookkeeping in the driver stays bounded too."""
    slope, res = _traced_growth(monkeypatch, cheap_runs, 3000, tmp_path / "c", workers=2)
    assert slope < PER_RUN_LIMIT, f"{slope:.0f} bytes a run"
    assert res.summary["profile"]["tasks"] > 150  # many batches went through the scheduler
