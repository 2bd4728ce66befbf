"""The scenario-level entry point :func:`tune_scenario`: design, prove in co-simulation, write the report."""

from __future__ import annotations

import json
import re
from dataclasses import asdict, dataclass
from pathlib import Path

import control as ct
import numpy as np

from softpcc.errors import SoftPCCError
from softpcc.design.tuning.gains import Design, design
from softpcc.design.tuning.linear import (LoopModel, Spec, _freq_grid, _jsonable, _loop_at_a_time,
                                         analyse, loop_frf, loop_model_of, loop_models,
                                         operating_points, scenario_operating_points)
from softpcc.design.tuning.performance import (_mixed_points, _param_vector, design_performance,
                                              error_model, mismatch_parameters, predict_errors)
from softpcc.design.tuning.refine import _cosim_summary, refine_in_cosim


# ---------------------------------------------------------------------------
# the scenario-level entry point
# ---------------------------------------------------------------------------
@dataclass
class TuneResult:
    """Result of :func:`tune_scenario`."""

    kp: np.ndarray
    kv: np.ndarray
    scenario: dict
    tuned: dict
    summary: dict
    files: list
    error: str | None = None


def write_tuned_toml(src: Path, dst: Path, kp, kv) -> None:
    """Copy a scenario file with ``[controller]`` kp/kv replaced (everything else verbatim)."""
    text = Path(src).read_text(encoding="utf-8")

    def fmt(v):
        v = np.asarray(v, float)
        if np.allclose(v, v[0]):
            return f"{v[0]:.6g}"
        return "[" + ", ".join(f"{x:.6g}" for x in v) + "]"

    lines = text.splitlines(keepends=True)
    out, in_ctrl, seen = [], False, set()
    for ln in lines:
        m = re.match(r"\s*\[([^\]]+)\]", ln)
        if m:
            if in_ctrl:
                for key, val in (("kp", kp), ("kv", kv)):
                    if key not in seen:
                        out.append(f"{key} = {fmt(val)}   # tuned by softpcc tune\n")
                        seen.add(key)
            in_ctrl = m.group(1).strip() == "controller"
        elif in_ctrl:
            body = ln.rstrip("\r\n")
            nl = ln[len(body):]
            km = re.match(r"(\s*)(kp|kv)(\s*=\s*)([^#]*?)\s*(#.*)?$", body)
            if km:
                key = km.group(2)
                val = kp if key == "kp" else kv
                ln = f"{km.group(1)}{key}{km.group(3)}{fmt(val)}   # tuned by softpcc tune (was {km.group(4).strip()})" + nl
                seen.add(key)
        out.append(ln)
    if in_ctrl:
        for key, val in (("kp", kp), ("kv", kv)):
            if key not in seen:
                out.append(f"{key} = {fmt(val)}   # tuned by softpcc tune\n")
    if not any(re.match(r"\s*\[controller\]", ln) for ln in lines):
        out.append(f"\n[controller]\nkp = {fmt(kp)}\nkv = {fmt(kv)}\n")
    from softpcc.outputs.results import atomic_write_text

    atomic_write_text(dst, "".join(out))


def _gain_text(kp, kv, names=None) -> str:
    """``kp``, ``kv`` per state, by name: one number for a gain equal on every state."""
    names = list(names) if names is not None else [f"q{i + 1}" for i in range(len(np.atleast_1d(kp)))]

    def one(key, v):
        v = np.broadcast_to(np.atleast_1d(np.asarray(v, float)), (len(names),))
        if np.allclose(v, v[0], rtol=1e-12, atol=0):
            return f"{key} = {v[0]:.3g} (all)"
        return f"{key}: " + ", ".join(f"{nm} {x:.3g}" for nm, x in zip(names, v))

    return f"{one('kp', kp)}; {one('kv', kv)}"


def _no_feedback(kp, kv, n: int) -> np.ndarray:
    """States whose loop has no gain at all (kp = kv = 0): nothing to draw on the Bode plot."""
    kp, kv = (np.broadcast_to(np.asarray(g, float), (n,)) for g in (kp, kv))
    return (kp == 0) & (kv == 0)


def bode_figure(ops, lm, gains: dict, names: list | None = None):
    """The loop at a time per state, unwrapped phase (``bode.png``), as a Figure.

    A state whose loop has no gain (kp = kv = 0) has L = 0: it is left out and
    the panel says so (its phase would be round-off).  The phase is unwrapped
    (the delays' phase falls without bound) and -180 deg, -540 deg drawn, the
    crossings that matter (the axis stops at -900 deg: below, only the delays' phase).
    """
    from matplotlib.figure import Figure

    op = ops[len(ops) // 2]
    names = list(names or [f"state {i + 1}" for i in range(op.n)])
    w = _freq_grid(lm, 600)
    fig = Figure(figsize=(6.4 * len(gains), 6.8), layout="constrained")
    axes = fig.subplots(2, len(gains), squeeze=False, sharex=True)
    for j, (label, (kp, kv)) in enumerate(gains.items()):
        _, L_st = loop_frf(op, lm, kp, kv, w)
        La = _loop_at_a_time(L_st)
        off = _no_feedback(kp, kv, op.n)
        lows = []
        for i in range(op.n):
            if off[i]:
                continue
            mag = np.abs(La[:, i])
            axes[0, j].semilogx(w, 20 * np.log10(mag + 1e-300), label=names[i], color=f"C{i % 10}")
            axes[1, j].semilogx(w, np.degrees(np.unwrap(np.angle(La[:, i]))), color=f"C{i % 10}",
                                lw=0.9)
            lows.append(20 * np.log10(mag.min() + 1e-300))
        axes[0, j].axhline(0, color="k", lw=0.5)
        for y in (-180, -540):
            axes[1, j].axhline(y, color="k", lw=0.5, ls="--")
        # the crossings that matter lie above -2 turns; below, the delays' phase falls on
        axes[1, j].set_ylim(-900, 180)
        axes[1, j].set_yticks(range(-900, 181, 180))
        if off.any():
            axes[0, j].text(0.02, 0.03, "no feedback (kp = kv = 0), not drawn: "
                            + ", ".join(n_ for n_, o_ in zip(names, off) if o_),
                            transform=axes[0, j].transAxes, fontsize=8)
        axes[0, j].set_title(f"{label}\n{_gain_text(kp, kv, names)}", fontsize=9)
        axes[0, j].set_ylabel("|L| [dB]")
        axes[1, j].set_ylabel("∠L [deg], unwrapped (dashed: -180°, -540°)")
        axes[1, j].set_xlabel("ω [rad/s]")
        lo = min(min(lows) if lows else -20.0, -20.0)
        axes[0, j].set_ylim(max(lo - 5.0, -200.0), 40)
        for a in axes[:, j]:
            a.grid(True, which="both", lw=0.3)
    h, lab = [], []
    for a in axes[0]:
        for hh, ll in zip(*a.get_legend_handles_labels()):
            if ll not in lab:
                h.append(hh)
                lab.append(ll)
    if h:
        fig.legend(h, lab, loc="outside lower center", ncol=min(len(h), 6), fontsize=8,
                   frameon=False)
    fig.suptitle(f"Loop transfer, one loop at a time (others closed), exact delays, "
                 f"operating point t = {op.t:.3g} s")
    return fig


def step_figure(ops, lm, gains: dict, names: list | None = None):
    """Closed-loop unit steps of each state's reference at every operating point (``step.png``).

    Operating points are told apart by line style and shade (legend below);
    a state with kp = 0 follows the step by the (linearised K + G)
    feedforward alone, which each panel says.
    """
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D

    n = ops[0].n
    names = list(names or [f"state {i + 1}" for i in range(n)])
    fig = Figure(figsize=(6.4 * len(gains), 4.9), layout="constrained")
    axes = fig.subplots(1, len(gains), squeeze=False, sharey=True)
    t = np.linspace(0, 3.0, 600)
    styles = ["-", "--", "-.", ":"]
    shades = np.linspace(1.0, 0.45, max(len(ops), 1))
    for j, (label, (kp, kv)) in enumerate(gains.items()):
        for k, op_k in enumerate(ops):
            T = loop_models(op_k, lm, kp, kv, per_segment=False).closed_loop
            try:
                y = np.asarray(ct.step_response(T, t).outputs)  # (n_out, n_in, t)
            except Exception:  # pragma: no cover - plotting must not stop a design
                continue
            for i in range(n):
                axes[0, j].plot(t, y[i, i], lw=0.9, color=f"C{i % 10}", alpha=float(shades[k]),
                                ls=styles[k % len(styles)], label=names[i] if k == 0 else None)
        axes[0, j].axhline(1, color="k", lw=0.5)
        kp_ = np.broadcast_to(np.asarray(kp, float), (n,))
        ff = [nm for nm, g in zip(names, kp_) if g == 0]
        if ff:
            axes[0, j].text(0.98, 0.03, "kp = 0 on " + ", ".join(ff) + ":\nthe step is followed by "
                            "the K + G feedforward alone", transform=axes[0, j].transAxes,
                            ha="right", fontsize=8)
        axes[0, j].set_title(f"{label}\n{_gain_text(kp, kv, names)}", fontsize=9)
        axes[0, j].set_xlabel("t [s]")
        axes[0, j].set_ylim(-0.5, 2.0)
        axes[0, j].grid(True, lw=0.3)
    axes[0, 0].set_ylabel("q_i / q_d,i (unit step) [–]")
    h, lab = axes[0, 0].get_legend_handles_labels()
    h += [Line2D([], [], color="0.3", ls=styles[k % len(styles)], alpha=float(shades[k]))
          for k in range(len(ops))]
    lab += [f"t = {op_k.t:.3g} s" for op_k in ops]
    fig.legend(h, lab, loc="outside lower center", ncol=min(len(h), 7), fontsize=8, frameon=False)
    fig.suptitle(f"Closed-loop step of each state's reference, at all {len(ops)} operating points "
                 f"(line style and shade: operating point)")
    return fig


def _figures(ops, lm, gains: dict, out: Path, names: list | None = None) -> list:
    """``bode.png`` (:func:`bode_figure`) and ``step.png`` (:func:`step_figure`)."""
    from softpcc.outputs.results import save_figure

    save_figure(bode_figure(ops, lm, gains, names), out / "bode.png", dpi=110)
    save_figure(step_figure(ops, lm, gains, names), out / "step.png", dpi=110)
    return ["bode.png", "step.png"]


def _table(rows: dict) -> str:
    keys = ["stable", "zeta_min", "pm_deg", "gm_db", "pm_state_deg", "disk_alpha", "disk_pm_deg",
            "bandwidth", "peak_S"]
    keys += [k for r in rows.values() for k in r if k.startswith("rms ")]
    keys = list(dict.fromkeys(keys))  # the design plants' co-simulated errors, in order
    head = f"{'metric':<22}" + "".join(f"{k:>16}" for k in rows)
    lines = [head, "-" * len(head)]
    for key in keys:
        cells = []
        for r in rows.values():
            v = r.get(key, "")
            cells.append(f"{v:>16.4g}" if isinstance(v, float) else f"{str(v):>16}")
        lines.append(f"{key:<22}" + "".join(cells))
    return "\n".join(lines)



def _margins(worst: dict) -> dict:
    return {k: worst[k] for k in ("disk_alpha", "disk_gm_db", "disk_pm_deg", "gm_db", "pm_deg",
                                  "gm_state_db", "pm_state_deg", "zeta_min", "bandwidth", "stable")}


def tune_scenario(scenario, out_dir, spec: Spec | None = None, method: str | None = None,
                  n_points: int | None = None, pade_order: int | None = None,
                  estimator_delay: float | None = None, cosim: bool | None = None,
                  cosim_duration: float | None = None, quiet: bool = False,
                  mismatch: float | None = None, design_duration: float | None = None,
                  maxiter: int = 40, refine: bool | None = None,
                  uncertainty=None) -> TuneResult:
    """Design gains for a closed-loop scenario and prove them in co-simulation.

    Every option left as None comes from the scenario's ``[tuning]`` section
    (:class:`softpcc.scenario.TuningSpec`; its defaults are :class:`Spec`'s).

    ``method``: ``"performance"`` (default; :func:`design_performance`: the
    gains minimising the predicted tracking error on the nominal and the
    +-``mismatch`` plants, disk margin at least ``spec.disk_alpha_min`` on
    each), ``"pole"`` or ``"lqr"`` (:func:`design`).  The performance
    design's error model is calibrated on ``design_duration`` seconds of the
    scenario (default ``cosim_duration``, else the whole scenario).

    With ``refine`` the design is then checked in co-simulation
    (:func:`refine_in_cosim`): of the gains on the line from the scenario's
    to the designed ones that keep the loop's robustness, the one with the
    smallest co-simulated cost wins, by ``[tuning] objective``: the nominal
    plant's RMS error ("nominal", the default: never worse there than the
    scenario's gains when those are robust enough to be a candidate), the
    worst design plant's ("worst") or their weighted RMS ("mean").  A result
    worse than the scenario's gains on the nominal plant is never silent: it
    is printed as a warning and ``gains.json["worse_on_nominal"]`` says so.

    Writes into ``out_dir``: ``gains.json`` (the scenario's ("scenario") and
    the tuned gains, ``design_plants``: every plant the design used with its
    weight and plant parameters (the +-``mismatch`` ones, or the covariance
    draws with ``uncertainty``), the specification table, worst-case margins
    on each design plant, damping, bandwidth, and with ``cosim`` the
    co-simulated RMS tracking errors of both gains on the nominal and every
    design plant, side by side), ``bode.png``, ``step.png`` and
    ``tuned.toml`` (the scenario with the tuned gains); with ``refine``,
    ``gains.json`` has the candidates' co-simulated errors under
    ``"refinement"``.  The printed report lists the design plants first.

    ``uncertainty`` (a :class:`softpcc.design.uncertainty.ModelUncertainty`
    or an ``identify.json``): the scenario's robot was identified, and the
    design plants are the ends of its covariance ellipsoid's axes
    (:func:`softpcc.design.uncertainty.draw_overrides`) instead of
    +-``mismatch`` on mass, a1, a4.  Why: the +-20 % set is the right one for
    a model nobody measured; for an identified one it is a mismatch ten times
    what is left, and gains that are robust to it give away the accuracy that
    the identification bought (``softpcc bench gap --cases tune``).
    """
    from softpcc.scenario import load_scenario

    sc = scenario if hasattr(scenario, "robot") else load_scenario(scenario)
    if not sc.closed_loop:
        raise SoftPCCError(f"{sc.path}: tuning needs a closed-loop scenario (a duration)")
    o = _options(sc, spec, method, n_points, pade_order, estimator_delay, cosim, cosim_duration,
                 mismatch, design_duration, maxiter, refine)
    if uncertainty is not None:
        from softpcc.design.uncertainty import ModelUncertainty, uncertainty_from_identification

        if not isinstance(uncertainty, ModelUncertainty):
            uncertainty = uncertainty_from_identification(uncertainty)
        o.uncertainty = uncertainty
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    from softpcc.outputs import progress

    with progress.step(f"designing gains ({o.method}, models linearised at {o.n_points} "
                       f"operating points, {len(_cases_of(sc, o))} design plants, objective "
                       f"{o.objective})"):
        d = _design_gains(sc, o)
        result, rows = _report(sc, o, d)
    files = []
    write_tuned_toml(sc.path, out / "tuned.toml", d.des.kp, d.des.kv)
    files.append("tuned.toml")
    if o.cosim:
        with progress.step(f"co-simulating the scenario's and the designed gains on the "
                           f"{len(d.cases)} design plants"):
            result["cosim"] = _prove_in_cosim(sc, o, d, rows)
    table = _table(rows)
    result["table"] = table.splitlines()
    verdict = _nominal_verdict(result.get("cosim"), o.objective)
    result["worse_on_nominal"] = verdict is not None
    from softpcc.model.names import state_names

    kept = np.allclose(d.des.kp, d.kp0) and np.allclose(d.des.kv, d.kv0)
    result["kept_scenario_gains"] = bool(kept)
    names = state_names(sc.robot())[:d.ops[0].n]
    with progress.step("writing figures"):
        files += _figures(d.ops, d.lm, {"scenario's gains": (d.kp0, d.kv0),
                                        f"{o.method} design" + (" = scenario's" if kept else ""):
                                        (d.des.kp, d.des.kv)}, out, names)
    from softpcc.outputs.results import atomic_write_text

    atomic_write_text(out / "gains.json", json.dumps(_jsonable(result), indent=2))
    files.append("gains.json")
    if not quiet:
        _print_report(o, d, kept, table, verdict)
    tuned_cs = result.get("cosim", {}).get("tuned", {})
    return TuneResult(d.des.kp, d.des.kv, result["scenario"], result["tuned"],
                      {"rms_error_m": tuned_cs.get("nominal", {}).get("rms_error_m"),
                       "rms_design_plants_m": {k: v.get("rms_error_m")
                                               for k, v in tuned_cs.items()},
                       "worse_on_nominal": result["worse_on_nominal"]},
                      files)


def _print_report(o, d, kept: bool, table: str, verdict: str | None) -> None:
    """What ``softpcc tune`` prints: the design plants, the gains, the table, the verdict."""
    print(f"design plants ({len(d.cases)}; objective = {o.objective}"
          + (", refined in co-simulation" if o.refine else "") + "):")
    for label, w, pars in d.cases:
        what = ", ".join(f"{k} = {v:.4g}" for k, v in pars.items()) or "the scenario's plant"
        print(f"  {label:<14} weight {w:.3g}: {what}")
    if kept:
        print(f"gains unchanged ({o.method}): no design did better than the scenario's "
              f"kp = {np.round(d.des.kp, 4).tolist()}, kv = {np.round(d.des.kv, 4).tolist()}"
              + (f" in co-simulation (refine, objective {o.objective})" if o.refine else ""))
    else:
        print(f"tuned gains ({o.method}): kp = {np.round(d.des.kp, 4).tolist()}, "
              f"kv = {np.round(d.des.kv, 4).tolist()}")
    print(table)
    if verdict:
        print(verdict)


def _nominal_verdict(cosim: dict | None, objective: str) -> str | None:
    """A warning when the tuned gains co-simulate worse than the scenario's on the nominal plant."""
    if not cosim:
        return None
    a = cosim["scenario"]["nominal"]["rms_error_m"]
    b = cosim["tuned"]["nominal"]["rms_error_m"]
    if cosim["tuned"]["nominal"]["failed"] is None and b <= a * (1 + 1e-9):
        return None
    why = {"nominal": "the scenario's gains were not robust enough to be a candidate",
           "worst": "objective = worst chose them for the worst design plant",
           "mean": "objective = mean chose them for the design plants together"}[objective]
    return (f"warning: the tuned gains are worse than the scenario's on the nominal plant: "
            f"RMS {1e3 * b:.4g} mm against {1e3 * a:.4g} mm ({why}); "
            f"--set tuning.objective='\"nominal\"' keeps the nominal plant first")


@dataclass
class _Options:
    """:func:`tune_scenario`'s options, those left as None taken from the scenario's ``[tuning]``."""

    spec: Spec
    method: str
    n_points: int
    pade_order: int
    estimator_delay: float | None
    cosim: bool
    cosim_duration: float | None
    mismatch: float
    design_duration: float | None
    maxiter: int
    refine: bool
    objective: str = "nominal"
    uncertainty: object = None


def _options(sc, spec, method, n_points, pade_order, estimator_delay, cosim, cosim_duration,
             mismatch, design_duration, maxiter, refine) -> _Options:
    ts = sc.tuning

    def pick(given, key):
        return getattr(ts, key) if given is None else given

    method = pick(method, "method")
    if method not in ("performance", "pole", "lqr"):
        raise SoftPCCError(f"design method {method!r} unknown; allowed: performance, pole, lqr")
    spec = spec or Spec(**{f: getattr(ts, f) for f in Spec.__dataclass_fields__})
    return _Options(spec, method, pick(n_points, "points"), pick(pade_order, "pade_order"),
                    estimator_delay, pick(cosim, "cosim"), pick(cosim_duration, "cosim_duration"),
                    pick(mismatch, "mismatch"), pick(design_duration, "design_duration"), maxiter,
                    pick(refine, "refine"), ts.objective)


@dataclass
class _Designed:
    """The loop model, its operating points, the scenario's gains and the design."""

    cfg: object
    lm: LoopModel
    ops: list
    ops_mis: list | None
    mis: dict
    kp0: np.ndarray
    kv0: np.ndarray
    paper: dict
    des: Design
    em: object
    refinement: dict | None
    cases: list = ()
    """The design plants ``(label, weight, plant_parameters)``, the nominal one first."""
    ops_by_plant: dict | None = None
    """The operating points of every design plant but the nominal (its model in the loop)."""


def _design_cases(robot, mismatch: float, mis: dict, uncertainty=None) -> list:
    """The design plants ``(label, weight, plant_parameters)``: nominal and +-mismatch.

    With ``uncertainty``: the nominal plant and the covariance draws, these
    weighted so that together they count as much as the nominal one.
    """
    cases = [("nominal", 1.0, {})]
    if uncertainty is not None:
        from softpcc.design.uncertainty import draw_overrides

        draws = draw_overrides(robot, uncertainty)
        return cases + [(lab, 1.0 / len(draws), pp) for lab, pp in draws]
    if mismatch:
        cases += [(f"+{100 * mismatch:g}%", 1.0, mis),
                  (f"-{100 * mismatch:g}%", 1.0, mismatch_parameters(robot, -mismatch))]
    return cases


def _cases_of(sc, o: _Options) -> list:
    """The design plants of a scenario's tuning (:func:`_design_cases`)."""
    robot = sc.robot()
    mis = mismatch_parameters(robot, o.mismatch) if o.mismatch else {}
    return _design_cases(robot, o.mismatch, mis, o.uncertainty)


def _design_gains(sc, o: _Options) -> _Designed:
    """Linearise, design by ``o.method``, then (``o.refine``) refine in co-simulation."""
    from softpcc.loop.config import loop_config

    cfg = loop_config(sc)
    if cfg.plant_fmu is not None:  # an external plant: its interface before any work
        from softpcc.loop.wiring import check_plant_interface

        check_plant_interface(sc.robot(), cfg)
    lm = loop_model_of(cfg, o.pade_order, o.estimator_delay)
    ops = scenario_operating_points(sc, o.n_points, cfg)
    robot = sc.robot()
    kp0, kv0 = np.array(cfg.controller.kp, float), np.array(cfg.controller.kv, float)
    mis = mismatch_parameters(robot, o.mismatch) if o.mismatch else {}
    paper = analyse(ops, lm, kp0, kv0, o.spec)
    dd = o.design_duration or o.cosim_duration
    sc_d = sc.with_overrides({"duration": dd}) if dd else sc
    cfg_d = loop_config(sc_d)
    cases = _design_cases(robot, o.mismatch, mis, o.uncertainty)
    # an external plant ([plant] fmu) has no PCC states and no PCC parameters to
    # mismatch: the error model is calibrated on the controller's model, and the
    # co-simulations that choose and prove the gains run on the external plant itself
    external = cfg.plant_fmu is not None
    sc_m = _model_scenario(sc_d) if external else sc_d
    em = None
    if o.method == "performance":
        em = error_model(sc_m, loop_config(sc_m) if external else cfg_d, ops, lm, cases=cases)
        des = design_performance(em, o.spec, robot=robot, maxiter=o.maxiter)
    else:
        des = design(ops, lm, o.spec, o.method)
    # every design plant's operating points (the model's reference, that plant's dynamics)
    by_plant = {lab: _mixed_points(ops, operating_points(robot, [op.q0 for op in ops],
                                                         p=_param_vector(robot, pars),
                                                         times=[op.t for op in ops]))
                for lab, _w, pars in cases[1:]}
    ops_mis = by_plant.get(cases[1][0]) if len(cases) > 1 else None
    refinement = None
    if o.refine:
        refinement = refine_in_cosim(sc_d, cfg_d, (kp0, kv0), (des.kp, des.kv),
                                     [("external plant", 1.0, {})] if external else cases,
                                     [ops] + ([] if external else list(by_plant.values())),
                                     lm, o.spec, objective=o.objective)
        if refinement["chosen"] != 1.0:
            des = _refined_design(des, refinement, ops, lm, o.spec, em)
    return _Designed(cfg, lm, ops, ops_mis, mis, kp0, kv0, paper, des, em, refinement,
                     cases, by_plant)


def _model_scenario(sc):
    """The scenario with softpcc's PCC plant of ``[robot]`` in place of an external plant FMU
    (its ``[plant.regulator]`` kept)."""
    import dataclasses

    from softpcc.scenario.schema import PlantSpec

    p = sc.plant
    return dataclasses.replace(sc, plant=PlantSpec(delay_offset=p.delay_offset,
                                                   lag_scale=p.lag_scale, gain=p.gain))


def _refined_design(des: Design, refinement: dict, ops, lm, spec: Spec, em) -> Design:
    """The design moved to the refinement's chosen gains, re-analysed."""
    import dataclasses

    an = analyse(ops, lm, refinement["kp"], refinement["kv"], spec)
    for key in ("zeta_plant", "zeta_required"):
        if key in des.analysis:
            an[key] = des.analysis[key]
    if em is not None:
        an["predicted_rms_m"] = predict_errors(em, refinement["kp"], refinement["kv"])
    return dataclasses.replace(des, kp=np.asarray(refinement["kp"], float),
                               kv=np.asarray(refinement["kv"], float), analysis=an)


def _report(sc, o: _Options, d: _Designed) -> tuple[dict, dict]:
    """``gains.json``'s content, and the rows of the printed table."""
    des, tuned, paper = d.des, d.des.analysis, d.paper
    margins = {"scenario": {"nominal": _margins(paper["worst"])},
               "tuned": {"nominal": _margins(tuned["worst"])}}
    for lab, ops_p in (d.ops_by_plant or {}).items():
        margins["scenario"][lab] = _margins(analyse(ops_p, d.lm, d.kp0, d.kv0, o.spec)["worst"])
        margins["tuned"][lab] = _margins(analyse(ops_p, d.lm, des.kp, des.kv, o.spec)["worst"])
    rows = {"scenario": dict(paper["worst"]), "tuned": dict(tuned["worst"])}
    result = {
        "scenario_name": sc.name, "file": str(sc.path) if sc.path else None, "method": o.method,
        "objective": o.objective,
        "design_parameter": {des.parameter_name: des.parameter},
        "spec": {**asdict(o.spec), "bandwidth_max": tuned["bandwidth_max"]},
        "loop_model": asdict(d.lm), "operating_points_t": [op.t for op in d.ops],
        "design_plants": [{"label": lab, "weight": w, "plant_parameters": dict(pars)}
                          for lab, w, pars in d.cases],
        "scenario": {"kp": d.kp0.tolist(), "kv": d.kv0.tolist(), "worst": paper["worst"],
                     "checks": paper["checks"], "meets_spec": paper["meets_spec"]},
        "tuned": {"kp": des.kp.tolist(), "kv": des.kv.tolist(), "worst": tuned["worst"],
                  "checks": tuned["checks"], "meets_spec": tuned["meets_spec"],
                  "per_point": [{k: v for k, v in p.items() if k != "poles"} for p in tuned["points"]]},
        "margins": margins,
    }
    if o.uncertainty is None and d.mis:  # the +-mismatch plants (with an identification: its draws)
        result["mismatch"] = {"scale": o.mismatch, "plant_parameters": d.mis}
    if d.refinement is not None:
        result["refinement"] = {k: v for k, v in d.refinement.items() if k not in ("kp", "kv")}
    if o.method == "performance":
        for key in ("zeta_plant", "zeta_required", "meets_design_spec", "search_optimum"):
            result["tuned"][key] = tuned.get(key)
        result["tuned"]["predicted_rms_m"] = tuned.get("predicted_rms_m")
        result["tuned"]["predicted_rms_zero_feedback_m"] = tuned.get("predicted_rms_zero_feedback_m")
        result["scenario"]["predicted_rms_m"] = predict_errors(d.em, d.kp0, d.kv0)
    return result, rows


def _prove_in_cosim(sc, o: _Options, d: _Designed, rows: dict) -> dict:
    """Co-simulated RMS errors of the scenario's and the tuned gains on the design plants.

    Also adds them to the table ``rows``.
    """
    from softpcc.loop.config import loop_config

    sc_c = sc.with_overrides({"duration": o.cosim_duration}) if o.cosim_duration else sc
    cfg_c = loop_config(sc_c)
    # the nominal first, then the design plants (an external plant has no PCC
    # parameters to mismatch)
    plants = ({lab: pars for lab, _w, pars in d.cases} if cfg_c.plant_fmu is None
              else {"nominal": {}})
    cs = {"duration_s": sc_c.duration}
    for label, (kp, kv) in (("scenario", (d.kp0, d.kv0)), ("tuned", (d.des.kp, d.des.kv))):
        cs[label] = {pl: _cosim_summary(sc_c, cfg_c, kp, kv, pp) for pl, pp in plants.items()}
    cs["improvement"] = {pl: 1.0 - cs["tuned"][pl]["rms_error_m"] / cs["scenario"][pl]["rms_error_m"]
                         for pl in plants}
    for label in ("scenario", "tuned"):
        for pl in plants:
            rows[label][f"rms {pl} [m]"] = cs[label][pl]["rms_error_m"]
    return cs
