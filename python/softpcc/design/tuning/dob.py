"""The disturbance observer's bandwidth, chosen in co-simulation (issue 23).

:func:`design_dob` runs a scenario that has a disturbance (``[disturbance]``) once
without the observer and once per candidate bandwidth
(:func:`softpcc.loop.control.disturbance_observer_function`), and picks the bandwidth
with the smallest RMS tip error over the window after the first event whose nominal
tracking (the same run before the event) is at most ``nominal_limit`` times the run
without it -- or says that none is.  Designs are proven by running the loop: the
observer's limits are the estimate's lag and noise and the regulators' model, which
its linear model would not show (BENCHMARKS.md, "A disturbance observer at the joint
level").
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

from softpcc.errors import SoftPCCError

CANDIDATES = (0.5, 1.0, 2.0, 5.0, 10.0, 20.0, 40.0)
"""[rad/s] the bandwidths :func:`design_dob` tries by default."""

WINDOW = 2.0
"""[s] after the event over which the disturbance response's RMS is taken."""

BAND = 0.2e-3
"""[m] the error the response should come within (issue 23's target)."""


def response_metrics(t, err, t_event: float, t_start: float, window: float = WINDOW,
                     band: float = BAND) -> dict:
    """RMS over ``[t_event, t_event + window)``, nominal RMS over ``[t_start, t_event)``,
    and ``settle_s``: the time after the event from which ``err < band`` to the end of the
    run (None if it is not below by then; 0 if it always was)."""
    t, err = np.asarray(t, float), np.asarray(err, float)
    after = (t >= t_event) & (t < t_event + window)
    before = (t >= t_start) & (t < t_event)
    e = err[after]
    rest = t >= t_event
    out_of_band = np.nonzero(err[rest] >= band)[0]
    if out_of_band.size == 0:
        settle = 0.0
    elif out_of_band[-1] >= rest.sum() - 25:  # not below for the last 0.1 s at 250 Hz
        settle = None
    else:
        settle = float(t[rest][out_of_band[-1] + 1] - t_event)
    def rms(x):  # a run that stopped (failed) before the window: infinitely bad
        return float(np.sqrt(np.mean(x ** 2))) if x.size else math.inf

    return {"rms_after_m": rms(e),
            "max_after_m": float(e.max()) if e.size else math.inf,
            "nominal_rms_m": rms(err[before]),
            "settle_s": settle}


@dataclass
class DobDesign:
    """What :func:`design_dob` found.

    Attributes
    ----------
    bandwidth : float
        The chosen bandwidth [rad/s] (the best RMS after the event among those within
        the nominal limit; if none is, the one with the best nominal tracking).
    met : bool
        Whether the chosen bandwidth keeps the nominal tracking within the limit.
    baseline : dict
        :func:`response_metrics` of the run without the observer.
    rows : list of dict
        Per candidate: ``bandwidth`` and its metrics, ``improvement`` (1 - RMS after /
        the baseline's) and ``nominal_ratio``.
    """

    bandwidth: float
    met: bool
    baseline: dict
    rows: list = field(default_factory=list)
    nominal_limit: float = 1.1

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def design_dob(sc, candidates=CANDIDATES, nominal_limit: float = 1.1, cfg=None,
               fmus: dict | None = None) -> DobDesign:
    """The observer's bandwidth for a scenario with a disturbance, chosen in co-simulation.

    Parameters
    ----------
    sc : softpcc.scenario.Scenario
        Closed loop, with at least one ``[disturbance]`` event (the first is scored).
    candidates : sequence of float
        Bandwidths to try [rad/s] (> 0).
    nominal_limit : float
        The nominal tracking allowed, relative to the run without the observer.
    cfg : LoopConfig, optional
        The loop (default the scenario's); its ``dob_bandwidth`` is replaced.
    fmus : dict, optional
        FMU paths (default: built or found for the scenario's robot).
    """
    from softpcc.loop.config import loop_config
    from softpcc.loop.scenario_run import run_scenario
    from softpcc.outputs import progress

    if not sc.disturbance.events:
        raise SoftPCCError(f"{sc.path}: [disturbance]: design_dob needs a disturbance to "
                           "design against (a payload, a push or a leak)")
    bad = [w for w in candidates if not w > 0]
    if bad or not candidates:
        raise SoftPCCError(f"design_dob: candidates {list(candidates)} must be bandwidths > 0")
    cfg = cfg or loop_config(sc)
    (_, t_event), t_start = sc.disturbance.events[0], sc.simulation.lead_in + sc.regulator.delay

    def score(w):
        res = run_scenario(sc, cfg=dataclasses.replace(cfg, dob_bandwidth=float(w)), fmus=fmus)
        m = response_metrics(res.t, res["err"], t_event, t_start)
        m["failed"] = res.summary.get("failed")
        return m

    with progress.step("design_dob: the run without the observer"):
        base = score(0.0)
    rows = []
    bar = progress.Bar("design_dob: candidate bandwidths", len(candidates))
    for i, w in enumerate(candidates):
        m = score(w)
        rows.append({"bandwidth": float(w), **m,
                     "improvement": 1.0 - m["rms_after_m"] / base["rms_after_m"],
                     "nominal_ratio": m["nominal_rms_m"] / base["nominal_rms_m"]})
        bar(i + 1)
    bar.close()
    ok = [r for r in rows if r["nominal_ratio"] <= nominal_limit and not r["failed"]]
    pick = min(ok, key=lambda r: r["rms_after_m"]) if ok else min(rows, key=lambda r: r["nominal_ratio"])
    return DobDesign(pick["bandwidth"], bool(ok), base, rows, nominal_limit)
