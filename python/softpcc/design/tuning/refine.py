"""Co-simulation refinement: how far to go from the scenario's gains to the designed ones, measured on the FMUs."""

from __future__ import annotations

import math

import numpy as np

from softpcc.design.tuning.linear import LoopModel, Spec, analyse


def _cosim_summary(sc, cfg, kp, kv, plant_parameters=None) -> dict:
    """Co-simulate ``sc`` with gains ``kp, kv`` (on a plant with ``plant_parameters`` overrides)."""
    import dataclasses

    from softpcc.loop.scenario_run import run_scenario

    c = dataclasses.replace(cfg, controller=dataclasses.replace(
        cfg.controller, kp=np.asarray(kp, float), kv=np.asarray(kv, float)),
        # the scenario's [plant] is the nominal case; a mismatch case overrides what it sets
        plant_parameters={**cfg.plant_parameters, **(plant_parameters or {})})
    s = run_scenario(sc, cfg=c).summary
    return {k: s[k] for k in ("rms_error_m", "max_error_m", "failed", "saturated_fraction")}


REFINE_STEPS = (0.0, 0.25, 0.5, 0.75, 1.0)
"""Fractions of the way from the scenario's gains to the designed ones tried by :func:`refine_in_cosim`."""


OBJECTIVES = ("nominal", "worst", "mean")
"""What :func:`refine_in_cosim` minimises: the nominal plant's RMS error, the worst over the
design plants, or their weighted RMS.  The default (``[tuning] objective``) is "nominal"."""


def objective_cost(per: dict, cases, objective: str) -> float:
    """The cost of one candidate's RMS errors ``per`` (by case label) under ``objective``."""
    if objective == "nominal":
        return per[cases[0][0]]
    if objective == "worst":
        return max(per[lb] for lb, _w, _p in cases)
    if objective == "mean":
        wsum = sum(w for _, w, _ in cases)
        return math.sqrt(sum(w * per[lb] ** 2 for lb, w, _ in cases) / wsum)
    raise ValueError(f"objective {objective!r} unknown; allowed: {', '.join(OBJECTIVES)}")


def refine_in_cosim(sc, cfg, given, designed, cases, ops_list, lm: LoopModel, spec: Spec,
                    steps=REFINE_STEPS, objective: str = "nominal") -> dict:
    """Pick, by co-simulation, how far to go from the given gains towards the designed ones.

    The linear design predicts the tracking error; the FMUs in closed loop
    measure it.  Candidates ``g(s) = g_given + s (g_designed - g_given)``
    for ``s`` in ``steps`` are kept when the loop is stable with a disk
    margin of at least ``min(spec.disk_alpha_min, alpha(s = 1))`` on every
    plant of ``ops_list`` (model and mismatched); each is co-simulated on
    every plant of ``cases`` (``(label, weight, plant_parameters)``, the
    nominal plant first), and the one with the smallest cost wins (a failed
    run counts as infinite; ties go to the larger step): by ``objective``
    (:func:`objective_cost`), the nominal plant's RMS tip error ("nominal",
    the default: the scenario's gains are a candidate, so the result is never
    worse there than they are), the worst of the design plants' ("worst") or
    their weighted RMS ("mean").

    Returns
    -------
    dict
        ``steps``, ``objective``, ``cost_m`` (None where a candidate was not
        robust enough), ``rms_m`` (per case), ``chosen`` (the winning ``s``)
        and its ``kp``, ``kv``.
    """
    from softpcc.outputs import progress

    if objective not in OBJECTIVES:
        raise ValueError(f"objective {objective!r} unknown; allowed: {', '.join(OBJECTIVES)}")
    (kp0, kv0), (kp1, kv1) = [(np.asarray(a, float), np.asarray(b, float)) for a, b in (given, designed)]

    def alpha(kp, kv):
        worst = [analyse(o, lm, kp, kv, spec)["worst"] for o in ops_list]
        return min(w["disk_alpha"] if w["stable"] else -math.inf for w in worst)

    floor = min(spec.disk_alpha_min, alpha(kp1, kv1))
    costs, rms = [], []
    bar = progress.Bar(f"refining in co-simulation ({len(steps)} candidates x {len(cases)} "
                       f"plants, objective {objective})", len(steps) * len(cases))
    for j, s_ in enumerate(steps):
        kp, kv = kp0 + s_ * (kp1 - kp0), kv0 + s_ * (kv1 - kv0)
        if s_ != 1.0 and not alpha(kp, kv) >= floor:
            costs.append(None)
            rms.append(None)
            continue
        per = {}
        for i, (label, _w, pars) in enumerate(cases):
            r = _cosim_summary(sc, cfg, kp, kv, pars)
            per[label] = math.inf if r["failed"] else r["rms_error_m"]
            bar(j * len(cases) + i + 1)
        costs.append(objective_cost(per, cases, objective))
        rms.append(per)
    bar.close()
    best = min((c, -s_) for c, s_ in zip(costs, steps) if c is not None)
    s_best = -best[1]
    return {"steps": list(steps), "objective": objective, "cost_m": costs, "rms_m": rms,
            "chosen": s_best,
            "kp": (kp0 + s_best * (kp1 - kp0)).tolist(), "kv": (kv0 + s_best * (kv1 - kv0)).tolist()}
