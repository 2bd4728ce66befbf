"""A study's driver holds O(1) memory per run (issue 15: 10 000 runs with flat memory).

The runs are cheap stand-ins (``study_exec._simulate`` replaced by a function returning
a summary), so many of them go through the real code path -- study, tasks, validation,
the Dask client and local cluster (its workers get the stand-in by `study_exec.StandIn`),
``runs.jsonl``, the table, ``results.csv``, the statistics -- in seconds.  Python's
allocations in the driver (all its threads: the local scheduler too) are traced with
``tracemalloc`` as the rows arrive; the growth per run is the slope of a straight
line through them, with one step allowed (:func:`growth_per_run`).  The driver keeps a
run's numbers (about 100 bytes, allocated up front) and no row: before, it kept every
row (1.4 kB a run here) and Dask kept the last 1000 messages of every comm (task
batches: 1.6 kB a run).

Why a step: CPython keeps one process-wide table of interned strings, and msgpack
interns every string key of the dicts it decodes -- Dask's messages are such dicts,
many keyed by task names -- so the driver's scheduler and client insert ~19
short-lived strings a task (a batch of runs; measured: 3 848 of a 3000-run study's
3 852 insertions, 205 tasks with the batches of 16 then, inside distributed's ``msgpack.loads``), which die soon
but use up the table's free slots (a deleted entry's slot is not reused).  When none is left the table is rebuilt at the size its live strings need: at most
once in a study (a rebuilt table has free slots for as many strings as it holds, tens
of thousands; a 3000-run study uses ~4000), at a run that depends on everything the
process did before, and 1.9 or 3.8 MB at once when it doubles -- all of it counted by
``tracemalloc``, which did not see the old table allocated and does not count its
release.  A plain line through that step read it as 2.6 kB a run after
``test_cli.py`` and ``test_architecture.py`` had filled the table to 3 000 free slots
of 87 000 (the table doubled at run ~2230 of 3000), and ~350 B a run alone when
the table doubled from 2**16 slots at run 800.
"""
import csv
import gc
import json
import sys
import tracemalloc
import weakref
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
    from softpcc.design.study import run as study  # the module run_study looks its helpers up in
    from softpcc.design.study import execution as study_exec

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


def growth_per_run(samples) -> float:
    """Bytes a run: the slope of a line with one step, fitted to the last three quarters of ``samples``.

    Least squares over every place of the step (the best one wins): a one-off
    allocation -- the rebuild of a process-wide table (module docstring) -- is the
    step, memory that grows with the runs is the slope.
    """
    y = np.asarray(samples, float)[len(samples) // 4:]
    k = np.arange(len(y), dtype=float)
    best = (np.inf, np.polyfit(k, y, 1)[0])
    for j in range(1, len(y)):
        coef, rss, *_ = np.linalg.lstsq(np.column_stack([np.ones_like(k), k, k >= j]), y, rcond=None)
        if rss.size and rss[0] < best[0]:
            best = (rss[0], coef[1])
    return best[1]


def line_slope(samples) -> float:
    """The slope of a plain straight line through the last three quarters of ``samples``."""
    y = np.asarray(samples, float)[len(samples) // 4:]
    return np.polyfit(np.arange(len(y)), y, 1)[0]


def _traced_growth(monkeypatch, study, n, out, plant=None, **kw):
    """Traced memory per run over the last three quarters of the runs (:func:`growth_per_run`).

    ``plant(i, row)``, if given, runs in the driver as run ``i`` is stored.  Returns
    ``(bytes a run, study result, the samples)``.
    """
    from softpcc.design.study import store as study_store

    # the record is allocated up front: it does not grow with the runs it records
    add, samples, stored = study_store.RunStore.add, np.zeros(n), [0]

    def traced_add(self, row):
        offset = add(self, row)
        if plant is not None:
            plant(stored[0], row)
        samples[stored[0]] = tracemalloc.get_traced_memory()[0]
        stored[0] += 1
        return offset

    with monkeypatch.context() as m:  # undone at once: a test may trace several studies
        m.setattr(study_store.RunStore, "add", traced_add)
        tracemalloc.start()
        try:
            res = study.run_study(_study(n), out, **kw)
        finally:
            tracemalloc.stop()
    assert res.summary["failed"] == 0 and stored[0] == n
    return growth_per_run(samples), res, samples


def test_serial_study_driver_memory_per_run_is_bounded(cheap_runs, monkeypatch, tmp_path):
    slope, res, _ = _traced_growth(monkeypatch, cheap_runs, 3000, tmp_path / "s", scheduler="serial")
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
    slope, res, _ = _traced_growth(monkeypatch, cheap_runs, 3000, tmp_path / "c", workers=2)
    assert slope < PER_RUN_LIMIT, f"{slope:.0f} bytes a run"
    assert res.summary["profile"]["tasks"] > 50  # many batches went through the scheduler


def _rebuild_interned_strings_table(i, row):
    """At run 1500: intern 300 000 new strings, then let them go.

    CPython's interned-string table grows to hold them (at least 2**19 slots, 7.6 MB)
    and stays that size: a one-off step, as the table doubling in a study after
    other work had filled it (module docstring).
    """
    if i == 1500:
        strings = [sys.intern(f"softpcc-planted-{i}-{j}") for j in range(300_000)]
        del strings


def test_a_table_rebuilt_once_in_a_study_is_not_growth_per_run(cheap_runs, monkeypatch, tmp_path):
    slope, _, samples = _traced_growth(monkeypatch, cheap_runs, 3000, tmp_path / "s",
                                       plant=_rebuild_interned_strings_table, scheduler="serial")
    # the plain line reads the step as growth per run (as it did after test_cli.py and
    # test_architecture.py); the step is taken for what it is
    assert line_slope(samples) > 4 * PER_RUN_LIMIT, f"{line_slope(samples):.0f} bytes a run"
    assert slope < PER_RUN_LIMIT, f"{slope:.0f} bytes a run"


def test_memory_kept_by_every_run_is_growth_per_run(cheap_runs, monkeypatch, tmp_path):
    """A planted leak of 1000 bytes a run is measured, with or without a step the fit may take."""
    kept = []
    slope, _, _ = _traced_growth(monkeypatch, cheap_runs, 3000, tmp_path / "s",
                                 plant=lambda i, row: kept.append(bytearray(1000)), scheduler="serial")
    # each bytearray's object and buffer, and the list's slot for it
    planted = sys.getsizeof(bytearray(1000)) + 8
    assert slope == pytest.approx(planted, abs=PER_RUN_LIMIT / 4), f"{slope:.0f} bytes a run, {planted} planted"


def test_a_finished_studys_local_scheduler_is_freed(cheap_runs, monkeypatch, tmp_path):
    """A session running study after study does not keep each one's closed scheduler
    (Dask's handler cache did: ``study_exec.disconnect``)."""
    from softpcc.design.study import execution as study_exec

    schedulers, connect = [], study_exec.connect

    def recording_connect(scheduler, workers):
        client, cluster = connect(scheduler, workers)
        schedulers.append(weakref.ref(cluster.scheduler))
        return client, cluster

    monkeypatch.setattr(cheap_runs, "connect", recording_connect)
    for i in range(2):
        assert cheap_runs.run_study(_study(20), tmp_path / f"c{i}", workers=2).summary["failed"] == 0
    gc.collect()
    assert len(schedulers) == 2 and [s() for s in schedulers] == [None, None]
