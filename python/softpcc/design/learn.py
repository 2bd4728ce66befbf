"""Iterative learning control of the feedforward over repeated trials (``softpcc learn``).

Each trial is a full co-simulation of the scenario (:func:`softpcc.loop.master.simulate`,
the same reference every time); between trials the feedforward correction is
updated from the trial's error by the learning law of
:mod:`softpcc.loop.learning`::

    du_{j+1}(t) = Q[ du_j(t) + gamma (L(t) e_j(t + lead) + L_d e_j'(t + lead)) ]

A trial whose RMS tip error exceeds the best so far is rejected: the
learning goes back to the best correction and halves ``gamma`` (the design
holds on the linearised loop; saturation or a nonlinearity can break it,
and the guard keeps the learnt error non-increasing whatever happens).

Why this filter: a Q-filtered, phase-lead ILC with the model's inverse
below its inertial modes.  The lifted (norm-optimal) form would need the
loop's K x K impulse-response matrix per state pair (2500 x 2500 x 9 for the
10 s E1), and it is only as good as the model; the frequency-domain law
needs the model only to pick three numbers, and it keeps *robust
monotonic convergence*: :func:`design_learning` evaluates the convergence
factor ``rho(f) = |Q(f)| sigma_max(I - gamma e^{j w lead} G(j w) (L + j w L_d))``
on the linearised loop (:func:`softpcc.design.tuning.linear.feedforward_frf`)
for the nominal model and for a mismatch set (stiffness +-``mismatch``,
regulator delay +-``delay_error``; for an identified model the axes of its
covariance, :mod:`softpcc.design.uncertainty`) and takes the largest
cut-off ``f_c`` (and the lead) with ``rho < 1`` at every frequency for every
model -- in the 2-norm, or in the fixed norm ``|W e|`` of
:func:`static_weight` (where a non-normal static map contracts), whichever
allows more.  Above ``f_c`` nothing is learnt, so the sensor noise, which is not
repeatable, is not accumulated beyond the filter's band, and ``gamma < 1``
averages it over trials (the learnt noise has variance
``gamma / (2 - gamma)`` of the per-trial noise in the band).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from softpcc.errors import SoftPCCError
from softpcc.design.uncertainty import (ModelUncertainty, covariance_draws,
                                        uncertainty_from_identification)
from softpcc.loop.learning import LearningLaw, inverse_model
from softpcc.model import dynamics as dyn_mod


@dataclass
class LearningDesign:
    """The law and what it was checked against."""

    law: LearningLaw
    f: np.ndarray
    """Frequencies [Hz] of the check."""
    rho: np.ndarray
    """(models, F) convergence factor with the chosen law."""
    models: list
    """Labels of the models."""
    weight: np.ndarray | None = None
    """``W`` of the norm ``|W e|`` in which the iteration contracts (None: the 2-norm)."""

    def to_dict(self) -> dict:
        return {"gain": self.law.gain, "lead_steps": self.law.lead,
                "lead_s": self.law.lead * self.law.h, "cutoff_hz": self.law.cutoff_hz,
                "order": self.law.order, "max_rho": float(self.rho.max()),
                "q_on": "update" if self.law.q_increment else "correction",
                "norm": "2-norm" if self.weight is None else
                        "weighted |W e|, W = eigenvectors^-1 of the nominal static map",
                "weight": None if self.weight is None else self.weight.tolist(),
                "models": self.models}


def _mismatch_models(sc, cfg, mismatch: float, delay_error: float, points: int,
                     uncertainty: ModelUncertainty | None = None):
    """(label, operating points, loop model) of the nominal loop and the mismatch set.

    Without ``uncertainty``: stiffness (a1, a2, a4, a5) scaled by ``1 +- mismatch``,
    the delay ``+- delay_error``.  With it: the ends of the covariance
    ellipsoid's axes (:func:`softpcc.design.uncertainty.covariance_draws`), the delay ``+- max(sigmas
    se, one control step)`` (the loop's dead time is only resolved to a step).
    """
    from softpcc.design.tuning.linear import loop_model_of, operating_points, scenario_operating_points

    robot = sc.robot()
    ops = scenario_operating_points(sc, points, cfg)
    lm = loop_model_of(cfg)
    out = [("nominal", ops, lm)]
    if uncertainty is None:
        names = [v.name for v in dyn_mod.param_vars(robot)]
        p0 = dyn_mod.param_values(robot)
        draws = []
        for f in (1 - mismatch, 1 + mismatch):
            p = p0.copy()
            for j, nm in enumerate(names):
                if nm.split(".", 1)[-1] in ("a1", "a2", "a4", "a5"):
                    p[j] *= f
            draws.append((f"stiffness x{f:.2f}", p))
    else:
        draws = covariance_draws(robot, uncertainty)
        delay_error = max(uncertainty.sigmas * uncertainty.delay_se, cfg.step)
    q0 = [o.q0 for o in ops]
    out += [(lab, operating_points(robot, q0, p), lm) for lab, p in draws]
    for dd in (-delay_error, delay_error):
        out.append((f"delay {dd * 1e3:+.0f} ms", ops, replace(lm, delay=lm.delay + dd)))
    return out


def _loop_products(models, cfg, f: np.ndarray, robot) -> list:
    """Per model and operating point, ``G(j w) (L + j w L_d)`` (W, n, n); L from the nominal model."""
    from softpcc.design.tuning.linear import feedforward_frf

    dyn = dyn_mod.dynamics(robot)
    w = 2 * np.pi * f
    kp, kv = cfg.controller.kp, cfg.controller.kv
    nominal = models[0][1]
    L, Ld = inverse_model(robot, dyn, np.array([o.q0 for o in nominal]))
    out = []
    for _, ops, lm in models:
        out.append([feedforward_frf(op, lm, kp, kv, w) @ (L[i][None] + 1j * w[:, None, None] * Ld[None])
                    for i, op in enumerate(ops)])
    return out


def convergence_factor(products, law: LearningLaw, f: np.ndarray,
                       weight: np.ndarray | None = None) -> np.ndarray:
    """``rho(f)`` per model (module docstring), from :func:`_loop_products`.

    With ``weight`` ``W``: ``sigma_max(W (I - gamma e^{j w lead} G L) W^-1)``,
    the contraction factor in the norm ``|W e|``.
    """
    w = 2 * np.pi * f
    ph = np.exp(1j * w * law.lead * law.h)[:, None, None]
    rho = np.zeros((len(products), len(f)))
    Wi = None if weight is None else np.linalg.inv(weight)
    for m, prods in enumerate(products):
        for GL in prods:
            A = np.eye(GL.shape[1])[None] - law.gain * ph * GL
            if weight is not None:
                A = weight[None] @ A @ Wi[None]
            rho[m] = np.maximum(rho[m], np.linalg.svd(A, compute_uv=False)[:, 0])
    return rho * law.q_gain(f)[None]


def static_weight(products, f: np.ndarray) -> np.ndarray:
    """``W = V^-1``, ``V`` the unit eigenvectors of the nominal static map ``G(0) L``.

    The static map of a multi-segment robot under feedback is non-normal
    (gravity couples the segments, the feedback acts per state): its
    eigenvalues lie well inside ``(0, 1]`` while ``sigma_max(I - gamma G L)``
    can exceed 1, so the 2-norm sees no contraction where there is one.
    In the coordinates of its eigenvectors the map is diagonal (normal), and
    ``|W e|`` contracts at ``1 - gamma lambda`` there.  One ``W`` for every
    frequency, model and operating point (the nominal map averaged over the
    points, at the lowest frequency checked): the monotonic convergence is
    in this one fixed norm.
    """
    M = np.mean([GL[np.argmin(f)] for GL in products[0]], axis=0)
    lam, V = np.linalg.eig(M)
    if np.max(np.abs(lam.imag)) > 1e-9 * np.max(np.abs(lam)):
        V = np.linalg.eig(M.real)[1]
    V = np.real_if_close(V, tol=1e6).real
    V = V / np.linalg.norm(V, axis=0)[None]
    return np.linalg.inv(V)


def reference_band(ref, cfg, energy: float = 0.999) -> float:
    """Frequency [Hz] below which ``energy`` of the reference's variation (after the lead-in) lies."""
    k0 = int(np.ceil(cfg.transient / cfg.step))
    K = int(round(cfg.duration / cfg.step)) + 1
    if K - k0 < 8:
        return 0.0
    q = ref.q[k0:K] - ref.q[k0:K].mean(axis=0)
    if not np.any(q):
        return 0.0
    q = q * np.hanning(len(q))[:, None]  # no leakage from the window's ends
    P = (np.abs(np.fft.rfft(q, axis=0)) ** 2).sum(axis=1)
    c = np.cumsum(P[1:]) / max(P[1:].sum(), 1e-300)
    f = np.fft.rfftfreq(len(q), cfg.step)[1:]
    return float(f[np.searchsorted(c, energy)])


def design_learning(sc, cfg, gain: float = 0.5, mismatch: float = 0.2, delay_error: float = 0.02,
                    points: int = 3, ref=None,
                    uncertainty: ModelUncertainty | None = None,
                    weighted: bool = True, q_increment: bool = False) -> LearningDesign:
    """Lead and Q cut-off: ``rho < 1`` on the mismatch set at every frequency.

    The mismatch set is the model's uncertainty: with ``uncertainty`` (an
    identified model, :func:`uncertainty_from_identification`) the ends of
    its ``sigmas``-sigma covariance ellipsoid's axes; without, a model
    nobody measured: stiffness +-``mismatch`` and delay +-``delay_error``.
    With ``weighted`` the contraction may also be sought in the norm
    ``|W e|`` of :func:`static_weight` (the design's ``weight``), the one
    whose cut-off is higher taken.

    The lead is taken from around the loop's dead time (preview + lag) so
    as to allow the highest robust cut-off; the cut-off is that highest
    robust one, but no higher than twice the band of the reference
    (:func:`reference_band`, at least 1 Hz): learning beyond the reference's
    content only learns the noise.

    With ``q_increment`` the law filters the update only (``du + Q[...]``,
    :attr:`softpcc.loop.learning.LearningLaw.q_increment`); lead and cut-off
    are chosen as for ``Q[du + ...]``, the convergence factor reported is that
    law's: in the band, where ``|Q|`` is near 1, the two contract alike.
    """
    from softpcc.loop.scenario_run import scenario_reference

    robot = sc.robot()
    h = cfg.step
    models = _mismatch_models(sc, cfg, mismatch, delay_error, points, uncertainty)
    f = np.logspace(-2, math.log10(0.5 / h), 300)
    prods = _loop_products(models, cfg, f, robot)
    dead = cfg.controller.preview + cfg.controller.lag
    best = None
    # the 2-norm, or the norm in which the nominal static map is normal (static_weight):
    # whichever allows the higher robust cut-off
    for W in (None, static_weight(prods, f)) if weighted else (None,):
        for lead in np.unique(np.round(np.linspace(0.5, 1.5, 11) * dead / h).astype(int)):
            raw = convergence_factor(prods, LearningLaw(gain, int(lead), 1e12, h), f, W).max(axis=0)
            # largest f_c with |Q(f)| raw(f) < 1 - 1e-3 everywhere: |Q| = 1/(1 + (f/fc)^4)
            need = raw / (1.0 - 1e-3) - 1.0  # (f/fc)^4 must exceed this where positive
            bad = need > 0
            fc = 0.25 / h if not bad.any() else float(np.min(f[bad] / need[bad] ** 0.25))
            if bad[0]:  # no filter helps where |Q| = 1: the static error itself would grow
                fc = 0.0
            if best is None or fc > best[1] * (1 + 1e-9):
                best = (int(lead), fc, W)
    if not best[1] > 0:
        what = (f"{uncertainty.sigmas:g}-sigma identification uncertainty" if uncertainty else
                f"+-{mismatch:.0%} stiffness, +-{delay_error * 1e3:.0f} ms")
        raise SoftPCCError(f"{sc.path}: no learning filter keeps the learning convergent on the "
                           f"mismatch set ({what}): the static error itself would grow on some "
                           "model of the set (an upright robot near its gravity limit?); learn "
                           "with --uncertainty identify.json or a lower gain")
    ref = ref if ref is not None else scenario_reference(sc, cfg)
    band = max(2.0 * reference_band(ref, cfg), 1.0)
    law = LearningLaw(gain, best[0], min(best[1], band) * (1 - 1e-6), h,
                      q_increment=bool(q_increment))
    rho = convergence_factor(prods, law, f, best[2])
    if not rho.max() < 1.0:
        what = (f"{uncertainty.sigmas:g}-sigma identification uncertainty" if uncertainty else
                f"+-{mismatch:.0%} stiffness, +-{delay_error * 1e3:.0f} ms")
        raise SoftPCCError(f"{sc.path}: no learning filter keeps the learning convergent on the "
                           f"mismatch set ({what})")
    return LearningDesign(law, f, rho, [m[0] for m in models], best[2])


@dataclass
class LearnResult:
    """Result of :func:`learn`: per-trial summaries, the learnt correction, the design.

    ``correction`` is the correction of the best trial run (the one
    ``feedforward.csv`` holds: replaying it gives the best trial's error);
    ``next_correction`` the update after the last trial, not yet tried
    (``state/correction.csv``: where a step-by-step learning would go on).
    """

    trials: list
    correction: np.ndarray
    design: LearningDesign
    summary: dict
    failed: str | None = None
    next_correction: np.ndarray | None = None
    state: object = None


def plant_label(cfg) -> str:
    """What the trials run on, in words (for the figures and ``learn.json``)."""
    rec = cfg.plant or {}
    if rec.get("fmu"):
        return f"plant FMU {Path(str(rec['fmu'])).name}"
    model = rec.get("model", cfg.plant_model or "pcc")
    what = f"{model} plant" + (f", {rec['sections']} sections" if rec.get("sections") else "")
    changed = len(cfg.plant_parameters or {})
    if changed or (cfg.regulator_gain not in (None, 1.0)):
        return f"{what} != model ({changed} parameters changed)"
    return f"{what} = model"


def learn(scenario, out_dir=None, trials: int = 10, quiet: bool = True, cfg=None, fmus=None,
          design: LearningDesign | None = None, uncertainty=None,
          records: bool = False, harmonics: int = 0, secant: str = "scalar",
          q_increment: bool = False) -> LearnResult:
    """Run a scenario ``trials`` times, learning the feedforward between the runs.

    Each trial is simulated and then given to the learning step that a robot's
    logged trial gets (:func:`softpcc.design.trials.learning_step`, its record
    read by :func:`softpcc.design.trials.read_trial`): the simulator is the robot.

    Parameters
    ----------
    scenario : Scenario or path
    out_dir : path, optional
        ``trial_<j>/summary.json`` per trial (``kept`` or ``rejected``; with
        ``records`` also its ``results.csv``), ``feedforward.csv`` (the
        correction of the best trial run, kind "correction" of
        :mod:`softpcc.loop.programs`: a scenario uses it as ``[controller]
        learned_feedforward``, which also exports it into the controller FMU
        / SSP), ``state/`` (the learning state after the last trial, from
        which ``softpcc learn-step`` goes on), ``learn.json``,
        ``summary.json`` (the last trial), ``rms_vs_trial.png`` and
        ``convergence.png``.
    trials : int
    cfg : LoopConfig, optional
        E.g. with ``plant_parameters`` (a robot that is not the model).
    design : LearningDesign, optional
        Default :func:`design_learning` of the scenario.
    uncertainty : ModelUncertainty, or path of an ``identify.json``, optional
        The controller's model is an identified one: the design's mismatch
        set is its covariance (:func:`design_learning`), not +-20 %.
    records : bool
        Write each trial's ``results.csv`` too.
    harmonics : int
        With ``harmonics`` > 0, the learning operator is corrected from the
        trials at the reference's fundamental and harmonics up to this one
        (:func:`softpcc.design.trials.harmonic_step`); 0: the model's alone.
    secant : {"scalar", "real"}
        With ``harmonics``: the response per harmonic a complex scalar, or a
        real matrix (Broyden) started from it.
    q_increment : bool
        The Q filter on the update only, not on the correction learnt so far
        (:attr:`softpcc.loop.learning.LearningLaw.q_increment`): no error floor
        from the filter when the correction is large (a poor model).
    """
    from softpcc.design import trials as tr
    from softpcc.loop.config import loop_config
    from softpcc.loop.fmus import fmus_for
    from softpcc.loop.master import simulate
    from softpcc.loop.scenario_run import scenario_reference
    from softpcc.scenario import load_scenario

    sc = scenario if hasattr(scenario, "robot") else load_scenario(scenario)
    if trials < 1:
        raise SoftPCCError(f"--trials {trials}: must be >= 1")
    check_learnable(sc)
    robot = sc.robot()
    cfg = cfg or loop_config(sc)
    if cfg.plant_fmu is not None:  # an external plant: its interface before any work
        from softpcc.loop.wiring import check_plant_interface

        check_plant_interface(robot, cfg)
    ref = scenario_reference(sc, cfg)
    fm = fmus or fmus_for(robot, fmi_version=cfg.fmi_version, plant_model=cfg.plant_model,
                          sections=cfg.plant_sections)  # the plant [plant] says
    if uncertainty is not None and not isinstance(uncertainty, ModelUncertainty):
        uncertainty = uncertainty_from_identification(uncertainty)
    design = design or design_learning(sc, cfg, ref=ref, uncertainty=uncertainty,
                                       q_increment=q_increment)
    ctx = tr.context(sc, cfg, ref)
    state = tr.start(sc, cfg, design, cfg.feedforward_correction, plant=plant_label(cfg),
                     harmonics=harmonics, ref=ref, secant=secant)
    rows, failed, last, runs = [], None, None, []
    for j in range(trials):
        t0 = time.perf_counter()
        res = simulate(robot, ref, replace(cfg, feedforward_correction=state.correction.copy()), fm)
        wall = {"trial_wall_s": time.perf_counter() - t0}
        if res.summary.get("failed"):
            s = dict(res.summary, trial=j + 1, **wall)
            rows.append(s)
            failed = f"trial {j + 1}: {s['failed']}"
            break
        rec = tr.read_trial({"t": res.t, **res.signals}, robot, cfg, file=f"trial {j + 1}")
        state, s = tr.learning_step(state, rec, ctx, extra=dict(res.summary, **wall))
        rows.append(s)
        last = res
        runs.append(res if records else None)
        if not quiet:
            print(f"softpcc learn: trial {j + 1}/{trials}: RMS tip error "
                  f"{s['rms_error_m'] * 1e3:.4g} mm ({'kept' if s['kept'] else 'rejected'})")
    ok = [r for r in rows if "kept" in r]
    best = state.best_trial
    summary = {"scenario": sc.name, "plant": state.plant, "trials": len(rows),
               "final_gain": state.law.gain,
               "best_trial": best,
               "kept_trials": [r["trial"] for r in ok if r["kept"]],
               "rejected_trials": [r["trial"] for r in ok if r["rejected"]],
               "rms_error_m_per_trial": [r["rms_error_m"] for r in rows],
               "max_error_m_per_trial": [r["max_error_m"] for r in rows],
               "rms_error_m": state.best_rms if best is not None else math.nan,
               "feedforward_csv": (f"the correction of trial {best}, the best run"
                                   if best is not None else None),
               "learning": design.to_dict(), "failed": failed}
    corr = state.best_correction if best is not None else state.correction
    out = LearnResult(rows, corr, design, summary, failed, state.correction, state)
    if out_dir is not None:
        _write(out, last, Path(out_dir), robot, cfg, ref, runs)
    return out


def check_learnable(sc) -> None:
    """Refuse a scenario whose feedforward cannot be learnt over trials (online IK, repetitive control)."""
    if sc.ik.online or sc.controller.repetitive:
        raise SoftPCCError(f"{sc.path}: [controller]/[ik]: learn needs the IK up front and no "
                           "repetitive control (both learn the same feedforward)")


def _write(res: LearnResult, last, out: Path, robot, cfg, ref, runs) -> None:
    from softpcc.design import trials as tr
    from softpcc.loop.programs import write_program
    from softpcc.outputs.results import write_csv, write_json

    out.mkdir(parents=True, exist_ok=True)
    for r, run in zip(res.trials, runs + [None] * len(res.trials)):
        d = out / f"trial_{r['trial']:02d}"
        d.mkdir(exist_ok=True)
        write_json(d / "summary.json", r)
        if run is not None:
            write_csv(d / "results.csv", {"t": run.t, **run.signals}, {"t": "s", **run.units})
    best = res.summary["best_trial"]
    write_program(out / "feedforward.csv", res.correction, cfg.step, robot, "correction",
                  res.summary["scenario"], trial=best,
                  note=(f"the correction of trial {best}, the best run "
                        f"({res.summary['rms_error_m'] * 1e3:.6g} mm RMS)") if best else "")
    if res.state is not None:
        tr.write_state(res.state, out / "state", robot,
                       tr.command_program(robot, cfg, ref, res.state.correction,
                                          tail=tr.PROGRAM_TAIL))
    _figures(res, out)
    write_json(out / "learn.json", res.summary)
    if last is not None:
        write_json(out / "summary.json", {**last.summary, "learning": res.summary})


def convergence_lines(ax, d: "LearningDesign") -> None:
    """``convergence.png``'s curves: the nominal loop on top, the mismatch set behind it.

    A legend of one entry per plant (19 for an identified model's covariance
    set) covered a third of the plot, and the colour cycle repeated: the set is
    one grey family with one legend entry, its worst plant (highest peak) and
    the nominal loop are named; ``rho = 1``, the bound, dashed.
    """
    rho = np.asarray(d.rho, float)
    others = [i for i, lab in enumerate(d.models) if lab != "nominal"]
    worst = max(others, key=lambda i: float(np.nanmax(rho[i]))) if others else None
    for n, i in enumerate(others):
        if i != worst:
            ax.semilogx(d.f, rho[i], color="0.6", lw=0.8, zorder=1,
                        label=f"mismatch set ({len(others)} plants)" if n == 0 or
                        (n == 1 and others[0] == worst) else None)
    if worst is not None:
        ax.semilogx(d.f, rho[worst], color="tab:orange", lw=1.3, zorder=2,
                    label=f"worst of the set: {d.models[worst]} (peak {np.nanmax(rho[worst]):.2f})")
    for i, lab in enumerate(d.models):
        if lab == "nominal":
            ax.semilogx(d.f, rho[i], color="k", lw=1.8, zorder=3, label="nominal model")
    ax.axhline(1.0, color="tab:red", lw=0.8, ls="--", zorder=0, label="rho = 1 (bound)")


def _figures(res: LearnResult, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from softpcc.outputs.results import save_figure

    fig, ax = plt.subplots(figsize=(6.5, 3.8))
    _rms_axes(ax, res.trials, res.summary)
    save_figure(fig, out / "rms_vs_trial.png")
    d = res.design
    fig, ax = plt.subplots(figsize=(6.5, 3.8))
    convergence_lines(ax, d)
    ax.set_xlabel("frequency [Hz]")
    ax.set_ylabel("convergence factor rho [-]")
    ax.set_title(f"gain {d.law.gain}, lead {d.law.lead * d.law.h * 1e3:.0f} ms, "
                 f"Q cut-off {d.law.cutoff_hz:.2g} Hz", fontsize=10)
    ax.grid(True, which="both", lw=0.3)
    ax.legend(fontsize=8)
    save_figure(fig, out / "convergence.png")


def _rms_axes(ax, rows: list, summary: dict) -> None:
    """RMS and max tip error per trial, kept and rejected trials marked, the best ringed."""
    from matplotlib.ticker import FuncFormatter, MaxNLocator

    j = np.array([r["trial"] for r in rows])
    rms = np.array([r["rms_error_m"] for r in rows]) * 1e3
    mx = np.array([r["max_error_m"] for r in rows]) * 1e3
    kept = np.array([bool(r.get("kept")) for r in rows])
    ax.plot(j, mx, "s--", color="tab:gray", ms=4, lw=0.8, label="max tip error")
    ax.plot(j, rms, "-", color="tab:blue", lw=1.0)
    ax.plot(j[kept], rms[kept], "o", color="tab:blue", label="RMS tip error, trial kept")
    if (~kept).any():
        ax.plot(j[~kept], rms[~kept], "x", color="tab:red", ms=8, mew=2,
                label="RMS, trial rejected (back to the best, gain halved)")
    b = summary.get("best_trial")
    if b is not None:
        ax.plot([b], [rms[j == b][0]], "o", ms=13, mfc="none", color="k",
                label=f"best: trial {b}, in {summary.get('best_file', 'feedforward.csv')}")
    vals = np.r_[rms, mx]
    vals = vals[np.isfinite(vals) & (vals > 0)]
    if vals.size and vals.max() / vals.min() > 20:  # a log axis only for a wide range
        ax.set_yscale("log")
        ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
        ax.yaxis.set_minor_formatter(FuncFormatter(lambda v, _: ""))
    else:
        ax.set_ylim(0.0, 1.15 * vals.max() if vals.size else 1.0)
        ax.yaxis.set_major_locator(MaxNLocator(6))
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("trial")
    ax.set_ylabel("tip error after the lead-in [mm]")
    ax.grid(True, which="both", lw=0.3)
    ax.legend(fontsize=7, loc="best")
    ax.set_title(f"iterative learning: {summary['scenario']}\non the {summary.get('plant', 'plant')}",
                 fontsize=9)


# ---------------------------------------------------------------------------
# learning from trials run outside: one step at a time
# ---------------------------------------------------------------------------
@dataclass
class StepResult:
    """Result of :func:`learn_step`: the new state and the trial's summary (None when starting)."""

    state: object
    trial: dict | None
    summary: dict


def learn_step(scenario, out_dir=None, record=None, state=None, cfg=None,
               uncertainty=None, gain: float = 0.5, harmonics: int = 0,
               secant: str = "scalar", q_increment: bool = False) -> StepResult:
    """One learning step from one trial run outside (``softpcc learn-step``).

    Without ``state``: start a learning (the design of :func:`design_learning`,
    no correction) and write the program of trial 1.  With ``state`` (the
    folder a previous step wrote) and ``record`` (the trial played from its
    ``program.csv``, logged as the documented CSV): the step of
    :func:`softpcc.design.trials.learning_step`, the one ``softpcc learn``
    takes after each simulated trial.

    Parameters
    ----------
    scenario : Scenario or path
        The scenario the learning is for (its reference, controller, camera).
    out_dir : path, optional
        The new state's folder (:mod:`softpcc.design.trials`): ``program.csv``
        (commanded pressures to play next), ``correction.csv``,
        ``best_correction.csv`` (for ``[controller] learned_feedforward``),
        ``learning.json``, ``trial.json`` (the trial's summary) and
        ``rms_vs_trial.png``.
    record : path
        The trial's log.
    state : path
        The folder of the previous step.
    uncertainty : ModelUncertainty or path of an ``identify.json``, optional
        For the design when starting (:func:`design_learning`).
    gain : float
        The learning gain ``gamma`` of the design when starting (checked by it).
    harmonics : int
        When starting: the secant correction at the reference's harmonics up
        to this one (:func:`softpcc.design.trials.harmonic_step`; 0 off). A
        state folder carries it on.
    secant : {"scalar", "real"}
        When starting with ``harmonics``: as :func:`learn`'s.
    q_increment : bool
        When starting: as :func:`learn`'s (a state folder carries it on).

    Raises
    ------
    SoftPCCError
        A record of another rate, length or scenario than the state's, a
        foreign state folder, a bad log (one line each).
    """
    from softpcc.design import trials as tr
    from softpcc.loop.config import loop_config
    from softpcc.loop.scenario_run import scenario_reference
    from softpcc.scenario import load_scenario

    sc = scenario if hasattr(scenario, "robot") else load_scenario(scenario)
    check_learnable(sc)
    if sc.controller.program is not None:
        raise SoftPCCError(f"{sc.path}: [controller] program = {str(sc.controller.program)!r}: "
                           "learn-step writes the program; give it the scenario without one "
                           "(the trial's scenario plays it)")
    robot = sc.robot()
    cfg = cfg or loop_config(sc)
    ref = scenario_reference(sc, cfg)
    s = None
    if state is None:
        if record is not None:
            raise SoftPCCError(f"{record}: a trial's record needs --state, the folder of the "
                               "step that wrote the program it played")
        if uncertainty is not None and not isinstance(uncertainty, ModelUncertainty):
            uncertainty = uncertainty_from_identification(uncertainty)
        design = design_learning(sc, cfg, gain=gain, ref=ref, uncertainty=uncertainty,
                                 q_increment=q_increment)
        st = tr.start(sc, cfg, design, cfg.feedforward_correction, plant="outside softpcc",
                      harmonics=harmonics, ref=ref, secant=secant)
    else:
        if record is None:
            raise SoftPCCError(f"{state}: --state needs --record, the trial played from its program.csv")
        st = tr.read_state(state, sc, cfg)
        rec = tr.read_trial(record, robot, cfg, file=str(record))
        st, s = tr.learning_step(st, rec, tr.context(sc, cfg, ref),
                                 extra={"record": str(record), "notes": rec.notes})
    summary = {"scenario": sc.name, "next_trial": len(st.trials) + 1,
               "best_trial": st.best_trial,
               "best_rms_error_m": st.best_rms if st.best_trial is not None else None,
               "gain": st.law.gain}
    if s is not None:
        summary.update(trial=s["trial"], rms_error_m=s["rms_error_m"],
                       max_error_m=s["max_error_m"], kept=s["kept"], notes=s["notes"])
    if out_dir is not None:
        _write_step(st, s, Path(out_dir), robot, cfg, ref)
    return StepResult(st, s, summary)


def _write_step(st, s, out: Path, robot, cfg, ref) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from softpcc.design import trials as tr
    from softpcc.outputs.results import save_figure, write_json

    tr.write_state(st, out, robot, tr.command_program(robot, cfg, ref, st.correction,
                                                      tail=tr.PROGRAM_TAIL))
    if s is not None:
        write_json(out / "trial.json", s)
        fig, ax = plt.subplots(figsize=(6.5, 3.8))
        _rms_axes(ax, st.trials, {"scenario": st.scenario, "plant": "robot (trials logged)",
                                  "best_trial": st.best_trial, "best_file": "best_correction.csv"})
        save_figure(fig, out / "rms_vs_trial.png")
