"""Benchmark of learning control on a robot that is not the model (``softpcc bench learn``).

The plant FMU carries a hidden draw (elongation stiffness +20 %, bending
stiffness -20 %, bellows area -10 %, bending damping +20 %) and a regulator
20 ms slower than the controller's model; default sensor noise.  Per case:
the RMS tip error of every trial of :func:`softpcc.design.learn.learn`
(trial 1 is the controller without learning), the error over the last five
periods of the last trial for the periodic E1, and, as the speed figure, the
wall time of a trial relative to a plain run of the same scenario in the
same process.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from softpcc.bench import machine
from softpcc.paths import REPO_ROOT

DRAW = {"a1": 1.2, "a2": 1.2, "a4": 0.8, "a5": 0.8, "bellow_area": 0.9, "damping_curvature": 1.2}
"""Plant factors on the nominal values, every segment."""
CASES = (("E1", "e1_circle.toml", 2 * np.pi / 6), ("E3", "e3_spiral_hanging_closed_loop.toml", None),
         ("E4", "e4_saddle_hanging_closed_loop.toml", None))


def mismatched_config(sc, delay_error: float = 0.02):
    """The scenario's LoopConfig with the plant draw of :data:`DRAW` and a slower regulator."""
    from softpcc.loop.config import loop_config
    from softpcc.model import dynamics as dm

    cfg = loop_config(sc)
    r = sc.robot()
    nom = dict(zip([v.name for v in dm.param_vars(r)], dm.param_values(r)))
    cfg.plant_parameters = {f"seg{i}.{k}": nom[f"seg{i}.{k}"] * f for k, f in DRAW.items()
                            for i in range(1, r.n_segments + 1)}
    cfg.regulator["delay"] = sc.regulator.delay + delay_error
    return cfg


def run(cases=None, trials: int = 10) -> dict:
    """Run the benchmark; returns a JSON-ready dict."""
    from softpcc.design.learn import learn
    from softpcc.loop.scenario_run import run_scenario
    from softpcc.scenario import load_scenario

    out = {"machine": machine(), "trials": trials, "draw": DRAW, "delay_error_s": 0.02, "cases": []}
    for name, file, period in CASES:
        if cases and name not in cases:
            continue
        sc = load_scenario(REPO_ROOT / "scenarios" / file)
        cfg = mismatched_config(sc)
        run_scenario(sc, cfg=dataclasses.replace(cfg, duration=1.0))  # build the FMUs, warm up
        t0 = time.perf_counter()
        plain = run_scenario(sc, cfg=cfg)
        t_plain = time.perf_counter() - t0
        t0 = time.perf_counter()
        res = learn(sc, None, trials=trials, cfg=cfg)
        t_learn = time.perf_counter() - t0
        row = {"case": name, "rms_error_m": res.summary["rms_error_m_per_trial"],
               "max_error_m": res.summary["max_error_m_per_trial"], "learning": res.summary["learning"],
               "rejected_trials": res.summary["rejected_trials"],
               "plain_run_rms_error_m": plain.summary["rms_error_m"],
               "trial_wall_over_plain_run": t_learn / trials / t_plain}
        if period is not None:
            last = run_scenario(sc, cfg=dataclasses.replace(cfg, feedforward_correction=res.correction))
            # the error of the last trial run again with its own correction: the learnt state
            prev = dataclasses.replace(cfg, feedforward_correction=None)
            t_end = last.t[-1]
            win = last.t >= t_end - 5 * period
            base = run_scenario(sc, cfg=prev)
            row["last5_periods_rms_m"] = {
                "without_learning": float(np.sqrt(np.mean(base["err"][win] ** 2))),
                "learnt_feedforward": float(np.sqrt(np.mean(last["err"][win] ** 2)))}
        out["cases"].append(row)
    return out
