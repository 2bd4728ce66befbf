"""Learning from trials run anywhere: one learning step from one measured trial (``softpcc learn-step``).

The robot may be the simulator (``softpcc learn`` runs every trial through
:func:`softpcc.loop.master.simulate` and calls :func:`learning_step` on its
record), another tool's FMU, or hardware: play ``program.csv``, log the
trial, and give the log to ``softpcc learn-step``.  The step is the same
code in every case:

1. the trial's record (:func:`read_trial`: the documented CSV of
   ``results.csv``, read by :func:`softpcc.design.identify.data.read_log`,
   which converts units and resamples onto the control grid) gives the tip
   error against the reference, ``e = |x - x_d|`` (its RMS after the
   lead-in is the trial's ``rms_error_m``), and the configurations measured
   by the camera's markers (:func:`measured_states`);
2. the trial is **kept** if its RMS is not above the best so far, else
   **rejected**: the learning goes back to the best trial's correction and
   error and halves the gain (:mod:`softpcc.design.learn`);
3. the learning law (:func:`softpcc.loop.learning.update`) gives the next
   correction, and the program to play is the model feedforward plus it,
   within the regulators' range (:func:`command_program`); with
   ``harmonics`` (:func:`start`) the error it learns from is first corrected
   at the reference's harmonics by the response the trials measured there
   (:func:`harmonic_step`).

The learning state is a folder (:func:`write_state`, :func:`read_state`)::

    learning.json         scenario, control rate, duration, the design, the gain,
                          the trials so far (kept / rejected), the best
    correction.csv        the correction to play next (kind "correction")
    program.csv           the command to play next (kind "program": commanded pressures)
    best_correction.csv   the correction of the best trial (kind "correction")
    best_error.csv        the best trial's configuration error (what a rejection restarts from)

``best_correction.csv`` is what a scenario uses as ``[controller]
learned_feedforward``: the correction of the best trial actually run.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from softpcc.errors import SoftPCCError
from softpcc.loop.learning import LearningLaw, update
from softpcc.model import dynamics as dyn_mod

STATE_FILE = "learning.json"


@dataclass
class LearningState:
    """Where the learning stands between two trials (the folder of the module docstring)."""

    scenario: str
    h: float
    """Control period [s]."""
    duration: float
    """Of a trial [s]."""
    law: LearningLaw
    """The law with the current gain."""
    design: dict
    """:meth:`LearningDesign.to_dict` of the design (recorded)."""
    correction: np.ndarray
    """(K, 3N) correction to play in the next trial [Pa]."""
    trials: list = field(default_factory=list)
    """One summary per trial measured so far."""
    best_trial: int | None = None
    best_rms: float = math.inf
    best_correction: np.ndarray | None = None
    best_error: np.ndarray | None = None
    """(K, n) configuration error ``q_d - q_measured`` of the best trial."""
    plant: str = ""
    """What the trials run on (recorded)."""
    harmonic: dict | None = None
    """The secant correction at the reference's harmonics (:func:`harmonic_step`), or None:
    ``f0_hz``, ``harmonics``, ``alpha`` (per harmonic ``[re, im]``; None: not
    yet measured), ``best`` (phasors of the best trial's error) and ``pending``
    (the phasors the correction now played was computed from)."""

    @property
    def steps(self) -> int:
        """Rows of a trial on the control grid."""
        return int(round(self.duration / self.h)) + 1


@dataclass
class TrialRecord:
    """A trial's record on the control grid ``k h``, ``k < K`` (SI)."""

    file: str
    t: np.ndarray
    tip: np.ndarray
    """(K, 3) measured tip position [m]."""
    frames_t: np.ndarray
    """Capture times of the camera frames [s]."""
    frames: np.ndarray
    """(F, 3N) segment-end markers of each frame [m]."""
    notes: list = field(default_factory=list)


@dataclass
class Context:
    """What a step needs from the scenario: robot, reference, model inverse, lead-in."""

    robot: object
    ref_q: np.ndarray
    """(K, n) reference configurations on the trial's grid."""
    ref_p: np.ndarray
    """(K, 3) reference tip positions [m]."""
    L: tuple
    """:func:`softpcc.loop.learning.inverse_model` along the reference."""
    transient: float
    cfg: object


def context(sc, cfg, ref) -> Context:
    """The :class:`Context` of a scenario, its loop configuration and its reference."""
    from softpcc.loop.learning import inverse_model

    robot = sc.robot()
    K = int(round(cfg.duration / cfg.step)) + 1
    L = inverse_model(robot, dyn_mod.dynamics(robot), ref.q)
    return Context(robot, ref.q[:K], ref.p[:K], (L[0][:K], L[1]), cfg.transient, cfg)


def start(sc, cfg, design, correction=None, plant: str = "", harmonics: int = 0,
          ref=None, secant: str = "scalar") -> LearningState:
    """The state before the first trial: the design's law, the given (or zero) correction.

    ``harmonics`` > 0 (with ``ref``, the scenario's reference) turns on the
    secant correction at the reference's fundamental and its harmonics up to
    ``harmonics`` (:func:`harmonic_step`).
    """
    K = int(round(cfg.duration / cfg.step)) + 1
    nu = dyn_mod.dynamics(sc.robot()).nu
    du = np.zeros((K, nu)) if correction is None else np.asarray(correction, float)[:K].copy()
    if du.shape != (K, nu):
        raise SoftPCCError(f"{sc.path}: the initial correction has {du.shape[0]} rows, "
                           f"the run {K}")
    hm = None
    if harmonics:
        from softpcc.loop.learning import reference_fundamental

        t = np.arange(K) * cfg.step
        f0 = reference_fundamental(t, np.asarray(ref.p, float)[:K], cfg.transient)
        if secant not in ("scalar", "real"):
            raise SoftPCCError(f"secant = {secant!r}: 'scalar' or 'real'")
        hm = {"f0_hz": f0, "harmonics": int(harmonics), "alpha": [None] * (harmonics + 1),
              "R": [None] * (harmonics + 1) if secant == "real" else None,
              "best": None, "pending": None}
    return LearningState(sc.name, cfg.step, cfg.duration, design.law, design.to_dict(), du,
                         plant=plant, harmonic=hm)


# ---------------------------------------------------------------------------
# the step
# ---------------------------------------------------------------------------
def tracking_error(rec: TrialRecord, ctx: Context) -> dict:
    """The trial's tip error against the reference: RMS and maximum after the lead-in [m].

    The same numbers as the loop's ``summary.json`` (:func:`softpcc.loop.master.simulate`)
    when the record is its ``results.csv``.
    """
    err = np.linalg.norm(rec.tip - ctx.ref_p[:len(rec.t)], axis=1)
    sim = float(rec.t[-1])
    after = err[rec.t >= min(ctx.transient, 0.5 * sim) - 1e-9]
    after = after[np.isfinite(after)]  # rows a slower tracker did not reach (a log's ends)
    if not after.size:
        raise SoftPCCError(f"{rec.file}: columns x, y, z: no tip position after the lead-in")
    return {"rms_error_m": float(np.sqrt(np.mean(after ** 2))),
            "max_error_m": float(np.max(after)), "final_error_m": float(err[-1])}


def measured_states(rec: TrialRecord, robot) -> np.ndarray:
    """The trial's configurations from its camera frames, at their capture times (K, n).

    Each frame's markers give ``q`` (:func:`softpcc.loop.estimation.reconstruct`),
    interpolated linearly onto the control grid; after the last frame the
    configuration is not observed (NaN: nothing is learnt there).
    """
    from softpcc.loop.estimation import reconstruct

    N = robot.n_segments
    if len(rec.frames_t) < 2:
        raise SoftPCCError(f"{rec.file}: columns cam.seg<i>.end.*: {len(rec.frames_t)} camera "
                           "frame(s) in the trial; the learning needs the markers over the run")
    Q = np.array([reconstruct(robot, m.reshape(N, 3))[0] for m in rec.frames])
    out = np.stack([np.interp(rec.t, rec.frames_t, Q[:, j]) for j in range(Q.shape[1])], axis=1)
    out[rec.t > rec.frames_t[-1] + 1e-9] = np.nan
    return out


def learning_step(state: LearningState, rec: TrialRecord, ctx: Context,
                  extra: dict | None = None) -> tuple[LearningState, dict]:
    """One learning step: the trial just measured (played with ``state.correction``) -> the next state.

    Returns the new state and the trial's summary (``trial``, ``rms_error_m``,
    ``max_error_m``, ``kept``/``rejected``, ``gain`` for the next update,
    ``correction_rms_pa`` of the correction the trial played; ``extra`` merged first).
    """
    _check_record(rec, state)
    j = len(state.trials) + 1
    du = state.correction
    s = dict(extra or {}, trial=j, **tracking_error(rec, ctx),
             correction_rms_pa=float(np.sqrt(np.mean(du ** 2))))
    law = state.law
    kept = state.best_trial is None or s["rms_error_m"] <= state.best_rms
    if kept or state.harmonic is not None:
        e = ctx.ref_q[:len(rec.t)] - measured_states(rec, ctx.robot)
        seen = ~np.isnan(e).any(axis=1)
        e[np.isnan(e)] = 0.0  # unobserved rows teach nothing
    if kept:
        best = dict(best_trial=j, best_rms=s["rms_error_m"], best_correction=du, best_error=e)
        base_du, base_e = du, e
    else:
        # the trial got worse (the linear design's promise broken by saturation or
        # nonlinearity): back to the best correction and its error, half the gain
        law = replace(law, gain=law.gain / 2)
        best = {}
        base_du, base_e = state.best_correction, state.best_error
    s.update(kept=kept, rejected=not kept, gain=law.gain)
    hm = state.harmonic
    if hm is not None:
        hm, base_e = harmonic_step(hm, e, seen, base_e, kept, rec.t, ctx, law.gain)
        s["alpha"] = hm["alpha"]
    nxt = update(base_du, base_e, ctx.L, law)
    new = replace(state, law=law, correction=nxt, trials=state.trials + [s], harmonic=hm, **best)
    return new, s


def _cplx(a) -> np.ndarray:
    return np.asarray(a, float)[..., 0] + 1j * np.asarray(a, float)[..., 1]


def _pairs(z: np.ndarray) -> list:
    return np.stack([np.real(z), np.imag(z)], axis=-1).tolist()


def harmonic_step(hm: dict, e: np.ndarray, seen: np.ndarray, base_e: np.ndarray, kept: bool,
                  t: np.ndarray, ctx: Context, gain: float) -> tuple[dict, np.ndarray]:
    """The secant correction of the learning operator at the reference's harmonics.

    The model's operator ``L`` is off in gain and phase at the reference's
    frequencies on a robot the model describes only statically (the rod at
    0.95 Hz: 0.9 in gain, -74 deg in phase, so the error there fell ~3 % a
    trial).  The trials themselves measure by how much: the correction now
    played was computed from the (shaped) error phasors ``S`` of its base
    trial; the model promised the error would change by ``-gain S`` at each
    harmonic ``h f0``, the trial measured ``E_trial - E_base``, and their
    ratio is ``alpha_h`` (:func:`softpcc.loop.learning.secant_alpha`; only
    where ``|S_h|`` is at least a tenth of the largest), averaged over the
    trials (:func:`softpcc.loop.learning.secant_blend`).  With ``hm["R"]``
    (``secant="real"``) the response is instead a real matrix per harmonic,
    started from ``alpha_h`` and updated by Broyden
    (:func:`softpcc.loop.learning.secant_broyden`).  The error the next
    update learns from is the base error with its harmonic ``h`` replaced by
    ``S_h = E_h / alpha_h`` (``R_h^-1 E_h``), after the lead-in
    (``ctx.transient``, ramped in over 0.2 s) where the reference is
    periodic; the rest of the error, the Q filter, the lead and the trial
    guard are unchanged, and so is the step when ``hm`` is None.  A rejected
    trial still measures a secant (against the base it was computed from).

    Returns the new ``hm`` and the shaped error (K, n).
    """
    from softpcc.loop.learning import (SECANT_MEMORY, harmonic_phasors, harmonic_signal,
                                       scalar_real_form,
                                       secant_alpha, secant_blend, secant_broyden,
                                       secant_solve)

    f0 = hm["f0_hz"]
    E = harmonic_phasors(e, t, seen & (t >= ctx.transient - 1e-9), f0, hm["harmonics"])
    alpha = [None if a is None else complex(*a) for a in hm["alpha"]]
    real = hm.get("R") is not None
    R = [None if r is None else np.asarray(r, float) for r in hm.get("R") or [None] * len(alpha)]
    pend = hm["pending"]
    if pend is not None:
        S, E_p = _cplx(pend["S"]), _cplx(pend["E"])
        floor = 0.1 * np.sqrt(np.sum(np.abs(S) ** 2, axis=1)).max()
        new = secant_alpha(E, E_p, S, pend["gain"], floor)
        for h, n in enumerate(new):
            if np.isnan(n):
                continue
            if R[h] is not None:
                R[h] = secant_broyden(R[h], E[h], E_p[h], S[h], pend["gain"])
            alpha[h] = secant_blend(alpha[h], n, SECANT_MEMORY)
            if R[h] is None and real:
                R[h] = scalar_real_form(alpha[h], E.shape[1])
    E_base = E if kept else _cplx(hm["best"])
    S_base = np.stack([E_base[h] if alpha[h] is None else
                       (secant_solve(R[h], E_base[h]) if R[h] is not None else E_base[h] / alpha[h])
                       for h in range(len(alpha))])
    ramp = np.clip((t - ctx.transient) / 0.2 + 1.0, 0.0, 1.0)
    ramp = np.sin(0.5 * np.pi * ramp) ** 2 * np.any(base_e != 0.0, axis=1)
    shaped = base_e + ramp[:, None] * harmonic_signal(S_base - E_base, t, f0)[:len(base_e)]
    out = dict(hm, alpha=[None if a is None else [a.real, a.imag] for a in alpha],
               R=[None if r is None else r.tolist() for r in R] if real else None,
               best=_pairs(E) if kept else hm["best"],
               pending={"E": _pairs(E_base), "S": _pairs(S_base), "gain": gain})
    return out, shaped


def _check_record(rec: TrialRecord, state: LearningState) -> None:
    K = state.steps
    if len(rec.t) < K:
        raise SoftPCCError(f"{rec.file}: column t: the trial ends at {rec.t[-1]:g} s, the "
                           f"learning's trials last {state.duration:g} s ({K} steps of {state.h:g} s)")
    if abs(rec.t[0]) > 1e-9 or np.max(np.abs(np.diff(rec.t[:K]) - state.h)) > 1e-6 * state.h:
        raise SoftPCCError(f"{rec.file}: column t: not on the learning's control grid "
                           f"(from 0 s in steps of {state.h:g} s)")


# ---------------------------------------------------------------------------
# the record
# ---------------------------------------------------------------------------
def read_trial(source, robot, cfg, file: str | None = None, regulator=None) -> TrialRecord:
    """A trial's record on the control grid, from a CSV file or from a run's signals.

    ``source`` is the path of the documented CSV (``results.csv``'s columns:
    ``t``, ``x, y, z``, ``cam.seg<i>.end.{x,y,z}``, the commands) or a
    mapping of those columns (a :class:`softpcc.loop.master.CosimResult`'s
    ``signals``, with ``file`` naming it).  The camera's frames are taken
    from the marker columns: a log with blank marker cells between frames
    has each frame at its row's time (its capture time); a record whose
    markers are held between frames (``results.csv``: what the controller
    received) is realigned to the capture times with ``[sensors.camera]``'s
    rate and latency.  A trial longer than the learning's duration is cut.
    """
    from softpcc.design.identify.data import read_log

    K = int(round(cfg.duration / cfg.step)) + 1
    log = read_log(source, robot, h=cfg.step, file=file, need_delivered=False,
                   regulator=regulator)
    med = float(np.median(np.diff(log.raw_t)))
    if abs(med - cfg.step) > 0.01 * cfg.step:
        raise SoftPCCError(f"{log.file}: column t: rows every {med:.4g} s, the learning's control "
                           f"period is {cfg.step:g} s (log at the control rate; a slower sensor "
                           "leaves its cells blank between its samples)")
    if len(log.t) < K:
        raise SoftPCCError(f"{log.file}: column t: the trial ends at {log.t[-1]:g} s, "
                           f"the run lasts {cfg.duration:g} s")
    notes = list(log.notes)
    if len(log.t) > K:
        notes.append(f"{len(log.t) - K} row(s) after {cfg.duration:g} s not used")
    ft, fr = _frames(log, robot, cfg)
    return TrialRecord(log.file, log.t[:K], log.tip[:K], ft, fr, notes)


def _frames(log, robot, cfg) -> tuple[np.ndarray, np.ndarray]:
    """Capture times and markers of the camera frames (:func:`read_trial`)."""
    M = log.raw_markers
    if M is None:
        if robot.n_segments == 1:  # the tip is the one segment's end
            M, tr = log.raw_tip, log.raw_t
        else:
            raise SoftPCCError(f"{log.file}: columns cam.seg<i>.end.{{x,y,z}}: missing; the "
                               f"learning of a {robot.n_segments}-segment robot needs every "
                               "segment's end")
    else:
        tr = log.raw_t
    seen = np.all(np.isfinite(M), axis=1)
    if not seen.all():  # a log: each frame on its own row at its capture time
        return tr[seen], M[seen]
    fps = float(cfg.camera.get("frame_rate", 30.0))
    lat = float(cfg.camera.get("latency", 1.0 / 30.0))
    new = np.r_[True, np.any(M[1:] != M[:-1], axis=1)]
    rows = np.flatnonzero(new)
    t_cap = np.floor((tr[rows] - lat) * fps + 1e-6) / fps
    keep = t_cap >= 0
    return t_cap[keep], M[rows[keep]]


# ---------------------------------------------------------------------------
# the program to play
# ---------------------------------------------------------------------------
PROGRAM_TAIL = 0.1
"""How long a learning's program runs past the trial [s]: the camera's last frames of the
trial (captured up to its end, arriving a latency later) are then in the trial's log."""


def command_program(robot, cfg, ref, correction: np.ndarray, tail: float = 0.0) -> np.ndarray:
    """The commanded pressures of a trial (K, 3N) [Pa]: feedforward plus correction, within range.

    What the loop commands with ``[controller] feedback = false``
    (:func:`softpcc.loop.control.feedforward_pressures`, previewed and
    lag-compensated as the scenario says, then limited per segment by
    :func:`softpcc.loop.control.limit_pressures`); with feedback, a
    controller on the robot adds its feedback to it.  With ``tail`` [s]
    the program goes on that long after the trial (the feedforward alone,
    as far as the reference reaches, then held): play and log it to the
    end, so that the trial's last camera frames are recorded.
    """
    import casadi as ca

    from softpcc.loop.control import feedforward_pressures, limit_pressures

    dyn = dyn_mod.dynamics(robot)
    K = len(correction)
    n = K + int(round(tail / cfg.step))
    u = feedforward_pressures(robot, dyn, cfg.controller, ref.q, ref.qd, ref.qdd, cfg.step)
    if cfg.program is not None:
        u = cfg.program
    u = u[np.minimum(np.arange(n), len(u) - 1)].copy()
    u[:K] += correction
    x = ca.SX.sym("u", 3)
    lim = ca.Function("limit", [x], [limit_pressures(x, robot.p_min, robot.p_max)]).map(n)
    return np.hstack([np.asarray(lim(u[:, 3 * i:3 * i + 3].T)).T
                      for i in range(robot.n_segments)])


# ---------------------------------------------------------------------------
# the state on file
# ---------------------------------------------------------------------------
def write_state(state: LearningState, out: Path, robot, program: np.ndarray | None = None) -> None:
    """The state's folder (module docstring); ``program`` the command to play next."""
    from softpcc.loop.programs import write_program
    from softpcc.outputs.results import write_csv, write_json

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    j = len(state.trials) + 1
    common = dict(h=state.h, robot=robot, scenario=state.scenario)
    write_program(out / "correction.csv", state.correction, kind="correction",
                  note=f"the correction to play in trial {j}", **common)
    if program is not None:
        write_program(out / "program.csv", program, kind="program",
                      note=f"the command to play in trial {j} (feedforward + correction)", **common)
    if state.best_trial is not None:
        write_program(out / "best_correction.csv", state.best_correction, kind="correction",
                      note=f"the correction of trial {state.best_trial}, the best "
                           f"({state.best_rms * 1e3:.6g} mm RMS)", trial=state.best_trial, **common)
        names = [f"e.{nm}" for nm in _state_names(robot)]
        write_csv(out / "best_error.csv",
                  {"t": np.arange(len(state.best_error)) * state.h,
                   **{nm: state.best_error[:, i] for i, nm in enumerate(names)}},
                  {"t": "s", **{nm: "1" if nm.endswith("eps") else "1/m" for nm in names}})
    write_json(out / STATE_FILE, {
        "scenario": state.scenario, "rate_hz": 1.0 / state.h, "duration_s": state.duration,
        "law": {"gain": state.law.gain, "lead_steps": state.law.lead,
                "cutoff_hz": state.law.cutoff_hz, "order": state.law.order,
                "q_increment": state.law.q_increment},
        "design": state.design, "plant": state.plant, "next_trial": j,
        "best_trial": state.best_trial,
        "best_rms_error_m": state.best_rms if state.best_trial is not None else None,
        "kept_trials": [s["trial"] for s in state.trials if s["kept"]],
        "rejected_trials": [s["trial"] for s in state.trials if s["rejected"]],
        "trials": state.trials, "harmonic": state.harmonic})


def _state_names(robot) -> list[str]:
    from softpcc.model.names import state_names

    return state_names(robot)[:dyn_mod.dynamics(robot).n]


def read_state(folder, sc, cfg) -> LearningState:
    """The state a :func:`write_state` folder holds, checked against the scenario's run.

    Raises
    ------
    SoftPCCError
        A missing or foreign folder: another scenario, rate or duration.
    """
    from softpcc.loop.programs import read_program
    from softpcc.outputs.results import read_csv

    folder = Path(folder)
    f = folder / STATE_FILE
    try:
        d = json.loads(f.read_text(encoding="utf-8"))
    except OSError as e:
        raise SoftPCCError(f"{f}: cannot read the learning state: {e.strerror or e} "
                           "(a folder written by softpcc learn-step)") from None
    except ValueError as e:
        raise SoftPCCError(f"{f}: not valid JSON: {e}") from None
    for key, have, want in (("scenario", d.get("scenario"), sc.name),
                            ("rate_hz", d.get("rate_hz"), 1.0 / cfg.step),
                            ("duration_s", d.get("duration_s"), cfg.duration)):
        if have != want and not (isinstance(have, float) and abs(have - want) <= 1e-9 * abs(want)):
            raise SoftPCCError(f"{f}: {key} = {have!r}, the scenario's run has {want!r}")
    robot = sc.robot()
    h, T = cfg.step, cfg.duration
    lw = d["law"]
    law = LearningLaw(lw["gain"], lw["lead_steps"], lw["cutoff_hz"], h, lw["order"],
                      bool(lw.get("q_increment", False)))
    du = read_program(folder / "correction.csv", robot, h, T, "correction", sc.name)
    st = LearningState(d["scenario"], h, T, law, d["design"], du, list(d["trials"]),
                       plant=d.get("plant", ""), harmonic=d.get("harmonic"))
    if d.get("best_trial") is not None:
        cols, _ = read_csv(folder / "best_error.csv")
        st.best_trial, st.best_rms = int(d["best_trial"]), float(d["best_rms_error_m"])
        st.best_correction = read_program(folder / "best_correction.csv", robot, h, T,
                                          "correction", sc.name)
        st.best_error = np.stack([cols[f"e.{nm}"] for nm in _state_names(robot)], axis=1)
    return st
