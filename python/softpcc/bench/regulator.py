"""The regulator FMU in model exchange: time events and time, on_change against every_sample.

The 3-channel regulator FMU (defaults: 1 kHz delay line, 125 ms delay) simulated
by FMPy's CVODE (model exchange), once with ``sample_events = every_sample``
(a time event at every sample, the FMU before issue 25) and once with
``on_change`` (events only where the delayed set point moves, and one per
delay), on the same binary, in alternation in one process:

* ``rest``: a constant command the regulator already delivers;
* ``controller``: a 250 Hz controller's command, a random walk of 2 kPa steps
  (FMPy's input steps, set in Event Mode at its input events) -- a new set
  point every 4 ms, and the rate limit (2 kPa per sample) spreading some steps.

Reported per case and mode: event-mode entries per simulated second (counted
on FMPy's instance), the wall time of the simulation (median of ``repeats``),
the largest difference of the delivered pressures between the modes, and the
ratios on_change / every_sample.
"""

from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from softpcc.bench import machine

MODES = {"every_sample": 0, "on_change": 1}
"""The values of the FMU's ``sample_events`` enumeration."""


def controller_command(duration: float, rate: float = 250.0, seed: int = 1) -> np.ndarray:
    """FMPy input table: 3 pressures stepping every 1/rate s by N(0, 2 kPa) each."""
    rng = np.random.default_rng(seed)
    rows, prev = [], np.zeros(3)
    for t in np.arange(0.0, duration, 1.0 / rate):
        new = prev + rng.normal(0.0, 2e3, 3)
        rows += [(t, *prev), (t, *new)]
        prev = new
    rows.append((duration, *prev))
    names = [("time", float)] + [(f"seg1.p{i}_cmd", float) for i in (1, 2, 3)]
    return np.array(rows, dtype=names)


def _simulate(d, md, mode: int, duration: float, inputs, start: dict):
    """One ME simulation; returns (events, wall seconds, delivered pressures on the grid)."""
    from fmpy import instantiate_fmu, simulate_fmu

    fmu = instantiate_fmu(d, md, fmi_type="ModelExchange")
    count = [0]
    enter = fmu.enterEventMode

    def counted(*a, **k):
        count[0] += 1
        return enter(*a, **k)

    fmu.enterEventMode = counted
    outs = [f"seg1.p{i}" for i in (1, 2, 3)]
    t0 = time.perf_counter()
    r = simulate_fmu(d, model_description=md, fmu_instance=fmu, fmi_type="ModelExchange",
                     stop_time=duration, output_interval=1e-3, input=inputs,
                     start_values={**start, "sample_events": mode}, output=outs,
                     relative_tolerance=1e-8)
    wall = time.perf_counter() - t0
    fmu.freeInstance()
    grid = np.arange(round(duration / 1e-3) + 1) * 1e-3
    idx = [np.nonzero(np.abs(r["time"] - t) < 1e-9)[0][-1] for t in grid]
    return count[0], wall, np.stack([r[o][idx] for o in outs], axis=1)


def run(repeats: int = 3, duration: float = 2.0, fmi_version: int = 2, out_dir=None) -> dict:
    """Run the benchmark (module docstring); returns a JSON-ready dict.

    Parameters
    ----------
    repeats : int
        Simulations per case and mode (wall time: the median).
    duration : float
        Simulated seconds per simulation [s].
    fmi_version : {2, 3}
    out_dir : path, optional
        Where the FMU is built and unzipped (default a temporary folder).
    """
    from fmpy import extract, read_model_description

    from softpcc.fmi.build import build_component_fmu

    cases = {"rest": (None, {"seg1.p1": 2e4, "seg1.p1_cmd": 2e4}),
             "controller": (controller_command(duration), {})}
    out_cases = []
    with tempfile.TemporaryDirectory(prefix="softpcc_bench_regulator_") as tmp:
        out = Path(out_dir) if out_dir else Path(tmp)
        path = str(build_component_fmu("regulator", 3, out, fmi_version))
        md, d = read_model_description(path), extract(path, str(out / "unzipped"))
        for case, (inputs, start) in cases.items():
            walls = {m: [] for m in MODES}
            events, p = {}, {}
            for _ in range(repeats):
                for m, v in MODES.items():        # alternated: the load hits both alike
                    events[m], w, p[m] = _simulate(d, md, v, duration, inputs, start)
                    walls[m].append(w)
            row = {"case": case}
            for m in MODES:
                row[m] = {"events_per_s": events[m] / duration,
                          "wall_s": statistics.median(walls[m])}
            row["events_ratio"] = events["on_change"] / events["every_sample"]
            row["wall_ratio"] = row["on_change"]["wall_s"] / row["every_sample"]["wall_s"]
            row["max_difference_Pa"] = float(np.abs(p["on_change"] - p["every_sample"]).max())
            out_cases.append(row)
    return {"machine": machine(), "fmi_version": fmi_version, "duration_s": duration,
            "repeats": repeats, "cases": out_cases}
