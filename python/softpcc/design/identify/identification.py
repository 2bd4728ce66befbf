"""Identify the robot's model from measurements (``softpcc identify``).

Input: a CSV in the format of ``results.csv`` (a header, a ``# units:`` line,
the columns ``t`` [s], the commanded and delivered bellow pressures
``seg<i>.p<j>_cmd``, ``seg<i>.p<j>`` [Pa], the tip position ``x, y, z``
[m] and, optionally, the camera's segment-end markers
``cam.seg<i>.end.{x,y,z}`` [m]).  Any run of ``softpcc run`` is valid input;
:func:`softpcc.design.identify.experiment.experiment_program` writes the
pressure program of an identification experiment (quasi-static sets spanning
the workspace, then a dynamic excitation) that a robot, or ``softpcc run`` on
the simulated plant, plays.

Three least-squares problems, each solved by Gauss-Newton with a
Levenberg-Marquardt safeguard on residuals and exact Jacobians from CasADi
(the model's equations are :mod:`softpcc.model.dynamics`, nothing is copied):

* **statics** (:func:`softpcc.design.identify.fit.fit_statics`): the
  quasi-static sets.  A set is a stretch of constant command held until the
  robot settles; its delivered pressures and marker positions are averaged
  over the settled part.  For
  parameters ``theta`` each set's configuration solves
  ``G(q) + K(q) = H u`` (:meth:`Dynamics.equilibrium`); the residual is
  predicted minus measured marker positions, and the Jacobian follows from
  the implicit function theorem, ``dq/dtheta = -(dF/dq)^-1 dF/dtheta``.
  Parameters: per segment the bellows map (``bellow_area``, ``bellow_offset``:
  the paper's alpha_1 = A L0 and alpha_2 = A L0 r_b) and the stiffness law
  (``a1, a2`` elongation, ``a4, a5`` bending).
* **regulator** (:func:`softpcc.design.identify.fit.fit_regulator`): delay
  ``d`` and lag ``tau`` from commanded vs delivered pressure.  With the command held over each control
  step ``h``, the delivered pressure of a first-order lag obeys exactly
  ``p[k+1] = a p[k] + c1 u[k-m-1] + c2 u[k-m]``, ``m = floor(d/h)``,
  ``delta = d - m h``, ``a = exp(-h/tau)``, ``c2 = 1 - exp(-(h-delta)/tau)``,
  ``c1 = 1 - a - c2``: a one-step-ahead (equation-error) residual, exact for
  noise-free delivered pressures, smooth in ``(d, tau)`` between grid points
  and continuous across them.
* **damping** (:func:`softpcc.design.identify.fit.fit_damping`): the step
  responses between the sets,
  multiple shooting with one shooting interval per step: each interval
  starts at rest (the robot settled on the previous set) from a node
  configuration that is itself a decision variable, and is integrated by the
  plant's own implicit-midpoint step (:func:`softpcc.model.plant.implicit_midpoint`)
  under the measured delivered pressures; residual: predicted minus measured
  tip positions at every control step.  Parameters: ``damping_strain`` and
  ``damping_curvature`` per segment.

Standard errors: ``sqrt(diag(s^2 (J^T J)^-1))`` with ``J`` the Jacobian at
the optimum and ``s^2 = |r|^2 / (m - p)``.  Identifiability: the singular
values of ``J`` with each column scaled by its parameter's value (a
relative change); a direction whose singular value is below
``1e-7`` of the largest cannot be identified from the data set, and the
parameters that dominate it are reported (e.g. a scale that only appears as a
ratio).  Such directions are held at their start values (truncated SVD step).

The mass (weighed) and the rest length (measured) are not estimated: with
gravity the only absolute force in the statics, the bellows map and the
stiffness are identified relative to the weight (see :func:`identify`'s
report).

The rooms: this module runs the whole identification (:func:`identify`) and
writes its files; :mod:`~softpcc.design.identify.data` reads and cuts the
record, :mod:`~softpcc.design.identify.fit` holds the three fits,
:mod:`~softpcc.design.identify.lsq` the least squares and their statistics,
:mod:`~softpcc.design.identify.experiment` the experiment's program.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from softpcc.design.identify.data import read_data, settled_sets
from softpcc.design.identify.fit import (DAMPING_PARAMETERS, STATIC_PARAMETERS, fit_damping,
                                         fit_regulator, fit_statics, prediction_band,
                                         static_prediction)
from softpcc.design.identify.lsq import Estimate
from softpcc.errors import SoftPCCError
from softpcc.model import dynamics as dyn_mod
from softpcc.model.robot import Robot

MIN_SETTLED_SETS = 6
"""Fewest settled quasi-static sets identify accepts."""

_KEYS_NOTE = ("regulator.delay.value is the delay from command to delivered pressure as "
              "measured, which includes the regulator FMU's one sample of its delay line "
              "(1/sample_rate); regulator_scenario_keys.delay = that minus 1/sample_rate is "
              "what [regulator] delay means (the FMU adds the sample itself); tau is the same")
"""identify.json's explanation of the two delays it reports."""


@dataclass
class IdentifyResult:
    """Result of :func:`identify`.

    Attributes
    ----------
    robot : Robot
        The identified robot (the scenario's, with the estimated numbers).
    statics, regulator, damping : Estimate or None
    regulator_keys : dict
        ``[regulator]`` values for a scenario (``delay`` is the estimated
        effective delay minus the regulator's one-sample pick-up, as the
        scenario's ``delay`` means).
    prediction : dict
        RMS marker error over the settled sets of the nominal and the
        identified model [m].
    summary : dict
        What ``identify.json`` holds.
    """

    robot: Robot
    statics: Estimate
    regulator: Estimate | None
    damping: Estimate | None
    regulator_keys: dict
    prediction: dict
    summary: dict


def robot_toml(robot: Robot, header: str = "") -> str:
    """A ``[robot]`` section (SI, with its ``[units]``) holding every number of ``robot``.

    A scenario uses it with ``robot_file = "robot.toml"`` (instead of its own
    ``[robot]``), or by copying both sections in.
    """
    from dataclasses import fields as dfields

    from softpcc.model.robot import Segment

    lines = [f"# {ln}" for ln in header.splitlines()] + [
        "[units]", 'length = "m"', 'angle = "rad"', "", "[robot]",
        f"segments = {robot.n_segments}", f"planar = {str(robot.planar).lower()}",
        f'base = "{robot.base}"', f"gravity = {robot.gravity!r}",
        f"p_min = {robot.p_min!r}", f"p_max = {robot.p_max!r}"]
    for f in dfields(Segment):
        vals = [getattr(s, f.name) for s in robot.segments]
        lines.append(f"{f.name} = [{', '.join(repr(v) for v in vals)}]")
    return "\n".join(lines) + "\n"


def robot_with(robot: Robot, p: np.ndarray) -> Robot:
    """``robot`` with the per-segment numbers of a parameter vector ``p`` (layout of param_vars)."""
    from dataclasses import replace

    segs = []
    for i, seg in enumerate(robot.segments, 1):
        ch = {nm: float(p[dyn_mod.param_index(robot, f"seg{i}.{nm}")])
              for nm in STATIC_PARAMETERS + DAMPING_PARAMETERS}
        segs.append(replace(seg, **ch))
    return replace(robot, segments=tuple(segs))


def identify(scenario, data, out_dir=None, dynamics: bool = True,
             min_sets: int = MIN_SETTLED_SETS) -> IdentifyResult:
    """Identify the robot's model and the regulators from a measured record.

    Parameters
    ----------
    scenario : Scenario or path
        Gives the robot's layout and nominal numbers (the start values, and
        the fixed mass and rest lengths) and the regulator's sample rate and
        rate limit.
    data : path
        The measured CSV (module docstring), e.g. a ``results.csv``.
    out_dir : path, optional
        Writes ``robot.toml``, ``identify.json``, ``fit.png`` and
        ``residuals.png`` and, with ``dynamics``, ``dynamics.png`` (the regulator's and the
        damping's fits; staged: nothing is written if anything fails).
    dynamics : bool
        Also fit the regulators and the damping (the dynamic records).
    min_sets : int
        Fewest settled sets accepted.

    Raises
    ------
    SoftPCCError
        Bad data (one line naming file, row and column) or too few settled sets.
    """
    from softpcc.scenario import load_scenario

    sc = scenario if hasattr(scenario, "robot") else load_scenario(scenario)
    robot = sc.robot()
    fs = sc.regulator.sample_rate or 1000.0
    rate = sc.regulator.rate_limit or 2e6
    d = read_data(data, robot, regulator={"delay": sc.regulator.delay + 1.0 / fs,
                                          "tau": sc.regulator.tau, "sample_rate": fs,
                                          "rate_limit": rate})
    sets = settled_sets(d)
    if len(sets) < min_sets:
        raise SoftPCCError(f"{d.file}: columns seg<i>.p<j>_cmd: {len(sets)} settled quasi-static sets "
                           f"(commands held >= 1 s), at least {min_sets} needed")
    use_m = d.markers is not None
    st, p = fit_statics(robot, sets, use_m)
    reg = dmp = None
    keys = {}
    if dynamics:
        if not d.p_modelled:  # modelled delivered pressures would only return the model
            reg = fit_regulator(d, sample_rate=fs, rate_limit=rate)
            keys = {"delay": float(reg.values[0] - 1.0 / fs), "tau": float(reg.values[1])}
        dmp = fit_damping(robot, p, d, sets)
        for nm, v in zip(dmp.names, dmp.values):
            p[dyn_mod.param_index(robot, nm)] = v
    ident = robot_with(robot, p)
    e_nom = static_prediction(robot, sets, use_m)
    e_id = static_prediction(robot, sets, use_m, p)
    _, band = prediction_band(robot, st, sets, use_m, p)
    pred = {"nominal_rms_m": float(np.sqrt(np.mean(e_nom ** 2))),
            "identified_rms_m": float(np.sqrt(np.mean(e_id ** 2))), "sets": len(sets),
            "positions": "segment-end markers" if use_m else "tip",
            "model_error_m": float(np.sqrt(float(st.residuals @ st.residuals)
                                           / max(len(st.residuals) - len(st.names), 1))),
            "band_1sigma_m_median": float(np.median(band)),
            "band": "a static prediction's 1-sigma band: sqrt(j C j^T + model_error^2) "
                    "(softpcc.design.identify.fit.prediction_band)"}
    warnings = parameter_warnings(robot, st)
    summary = {"data": d.file, "scenario": str(sc.path) if sc.path else sc.name,
               "settled_sets": len(sets), "data_notes": list(d.notes or []),
               "statics": st.to_dict(),
               "regulator": reg.to_dict() if reg else None,
               "regulator_scenario_keys": keys,
               "regulator_scenario_keys_note": _KEYS_NOTE if keys else None,
               "damping": dmp.to_dict() if dmp else None, "prediction": pred,
               "warnings": warnings,
               "fixed": ["mass", "L0", "radius", "a3", "a6"],
               "how_to_use": "robot_file = \"robot.toml\" in a scenario (instead of its "
                             "[robot]); --set regulator.delay=... regulator.tau=... from "
                             "regulator_scenario_keys"}
    res = IdentifyResult(ident, st, reg, dmp, keys, pred, summary)
    if out_dir is not None:
        write_identification(res, robot, sets, e_nom, e_id, out_dir,
                             dynamics=_dynamics_record(d, sets, reg, dmp, fs, rate))
    return res


def _dynamics_record(d, sets, reg, dmp, fs: float, rate: float) -> dict | None:
    """What ``dynamics.png`` draws: the regulator's and the damping's fits on the record.

    The regulator: the largest command step (of any bellow), the measured and the fitted
    model's delivered pressure (:func:`~softpcc.design.identify.regulator.regulator_response`
    with the estimated delay and lag).  The damping: the tip over each step window
    the fit used, measured and predicted by the fitted model (measured plus the
    fit's own residuals, the multiple-shooting prediction at its optimum).
    """
    from softpcc.design.identify.data import step_windows
    from softpcc.design.identify.regulator import regulator_response

    if reg is None and dmp is None:
        return None
    out = {"t": d.t}
    wins = step_windows(d, sets, 0.3)
    if reg is not None and wins:
        # the largest command step of any bellow in the 0.5 s before a window starts
        # (a window starts where the delivered pressure moves: the delay after it)
        back = int(round(0.5 / d.h))
        jumps = []
        for k, _ in wins:
            a = max(k - back, 1)
            du = np.abs(np.diff(d.u_cmd[a - 1:k + 1], axis=0))
            i, c = np.unravel_index(int(np.argmax(du)), du.shape)
            jumps.append((float(du[i, c]), a + int(i), int(c)))
        _, ks, c = max(jumps)
        k0 = max(ks - int(round(0.1 / d.h)), 0)
        k1 = min(ks + int(round(0.5 / d.h)), len(d.t))
        model = regulator_response(d.u_cmd[k0:k1, c:c + 1], d.h, float(reg.values[0]),
                                   float(reg.values[1]), fs, rate)
        out["regulator"] = {"k": (k0, k1), "channel": c, "cmd": d.u_cmd[k0:k1, c],
                            "measured": d.p[k0:k1, c], "model": model[:, 0],
                            "delay": float(reg.values[0]), "tau": float(reg.values[1])}
    if dmp is not None and dmp.residuals is not None:
        used = wins[:len(wins)]
        r = np.asarray(dmp.residuals, float)
        tracks, o = [], 0
        for k0, k1 in used:
            m = 3 * (k1 - k0)
            if o + m > r.size:
                break
            meas = d.tip[k0 + 1:k1 + 1]
            tracks.append({"k": (k0 + 1, k1 + 1), "measured": meas,
                           "model": meas + r[o:o + m].reshape(-1, 3)})
            o += m
        out["damping"] = {"windows": tracks, "names": list(dmp.names),
                          "values": [float(v) for v in dmp.values]}
    return out


WEAK_MOVE = 0.2
"""A move along the weakest direction beyond this (relative, ~ the +-20 % known before
identifying) is reported."""


def parameter_warnings(robot: Robot, est: Estimate) -> list[str]:
    """What the identified values say about the model, in words (``identify.json["warnings"]``).

    * a value outside the physical range of :func:`softpcc.model.dynamics.param_vars`,
      a stiffness at rest ``a1 - a2`` or ``a4 - a5`` that is not positive, or
      bellows (``bellow_offset / bellow_area``) outside the cross-section:
      the values are effective ones, fitted to a robot the model does not describe;
    * a move of more than :data:`WEAK_MOVE` from the start values along the
      weakest direction (the combination the data determine least): the data
      hardly fix it, so the fit may have spent it on absorbing the model's misfit;
    * a covariance the misfit widened (the grouped jackknife against the noise alone).
    """
    out = []
    val = dict(zip(est.names, est.values))
    pv = {v.name: v for v in dyn_mod.param_vars(robot)}
    full = dict(zip([v.name for v in dyn_mod.param_vars(robot)], dyn_mod.param_values(robot)))
    full.update(val)
    for nm, v in val.items():
        var = pv[nm]
        if not var.min <= v <= var.max:
            out.append(f"{nm} = {v:.4g} {var.unit} is outside its physical range "
                       f"[{var.min:g}, {var.max:g}]: an effective value, not the robot's")
    for i in range(1, robot.n_segments + 1):
        g = lambda k: full[f"seg{i}.{k}"]  # noqa: E731
        for c0, c1, what in (("a1", "a2", "elongation"), ("a4", "a5", "bending")):
            if not g(c0) - g(c1) > 0:
                out.append(f"segment {i}: {what} stiffness at rest {c0} - {c1} = "
                           f"{g(c0) - g(c1):.4g} is not positive: the fitted law is unphysical "
                           "near the straight pose")
        off = g("bellow_offset")
        if not 0 <= off <= 1.5 * g("radius") and g("radius") > 0:
            out.append(f"segment {i}: bellow_offset = {off * 1e3:.4g} mm lies outside the "
                       f"cross-section (radius {g('radius') * 1e3:.4g} mm): an effective value")
    z = {nm: float(np.log(v / s0)) for nm, v, s0 in zip(est.names, est.values, est.start)
         if v > 0 and s0 > 0}
    w = est.weakest_direction().get("direction", {})
    move = sum(load * z.get(nm, 0.0) for nm, load in w.items())
    if abs(move) > WEAK_MOVE:
        top = ", ".join(f"{nm} {100 * (np.exp(z[nm]) - 1):+.0f} %" for nm in list(w)[:4] if nm in z)
        out.append(f"the parameters moved {abs(move):.0%} from the start values along the weakest "
                   f"direction ({top}): the data hardly determine this combination, so its values "
                   "are effective ones that absorb what the model lacks; trust the predictions "
                   "inside the identified workspace, not these parameters one by one")
    if est.cov_noise is not None and est.cov is not est.cov_noise:
        se0 = np.sqrt(np.maximum(np.diag(est.cov_noise), 1e-300))
        grow = float(np.max(est.se[np.isfinite(est.se)] / se0[np.isfinite(est.se)]))
        if grow > 2.0:
            out.append(f"the standard errors are up to {grow:.3g} x those of the noise alone: "
                       "the residuals are mostly the model's misfit, which the covariance "
                       "(grouped jackknife over the sets) now covers")
    return out


def write_identification(res: IdentifyResult, nominal: Robot, sets, e_nom, e_id, out_dir,
                         dynamics: dict | None = None) -> None:
    """``robot.toml``, ``identify.json`` and the figures of an identification (staged).

    ``dynamics`` (:func:`_dynamics_record`): also ``dynamics.png``, the regulator's
    and the damping's fits on the record.
    """
    from softpcc.outputs.results import StagedOutput, atomic_write_text, write_json

    with StagedOutput(out_dir) as out:
        atomic_write_text(out / "robot.toml", robot_toml(
            res.robot, f"identified by softpcc identify from {res.summary['data']}"))
        from softpcc.outputs import progress
        with progress.step("drawing fit.png and residuals.png"):
            _plot_fit(sets, e_nom, e_id, out / "fit.png", out / "residuals.png",
                      res.prediction.get("positions", "tip"))
        if dynamics is not None:
            with progress.step("drawing dynamics.png"):
                from softpcc.outputs.results import save_figure
                save_figure(dynamics_figure(dynamics), out / "dynamics.png")
        write_json(out / "identify.json", res.summary)


def _plot_fit(sets, e_nom, e_id, path_fit, path_res, positions: str = "tip") -> None:
    import matplotlib

    matplotlib.use("Agg")
    from softpcc.outputs.results import save_figure

    fit, res = fit_figures(sets, e_nom, e_id, positions)
    save_figure(fit, path_fit)
    save_figure(res, path_res)


def fit_figures(sets, e_nom, e_id, positions: str = "tip"):
    """``fit.png`` and ``residuals.png`` of an identification, as matplotlib figures.

    ``fit``: per coordinate, predicted - measured against the measured value
    (the residual on its own scale, not lost on the scale of the positions);
    ``residuals``: per set, the distance predicted - measured on a linear axis.
    Every settled set is fitted (none is held out: held-out prediction is
    ``softpcc bench identify``'s); the titles say so, and which positions
    (``positions``: "tip" or "segment-end markers") were fitted.
    """
    import matplotlib.pyplot as plt

    Y = np.array([s.y for s in sets]) * 1e3
    # one segment's end marker is the tip
    what = "tip positions" if positions == "tip" or Y.shape[1] == 3 else positions
    n = len(sets)
    fit, axs = plt.subplots(1, 3, figsize=(12, 4), sharey=True)
    for c, ax in enumerate(axs):
        lab = "xyz"[c]
        x = Y[:, c::3].ravel()
        ax.axhline(0.0, color="k", lw=0.8)
        ax.plot(x, e_nom[:, c::3].ravel() * 1e3, "s", mfc="none", color="tab:gray",
                label="nominal model")
        ax.plot(x, e_id[:, c::3].ravel() * 1e3, "o", ms=4, color="tab:blue",
                label="identified model")
        ax.set_xlabel(f"measured {lab} [mm]")
        ax.grid(True, lw=0.3)
    axs[0].set_ylabel("predicted - measured [mm]")
    axs[0].legend(fontsize=8)
    fit.suptitle(f"quasi-static sets: {what}, residual of the prediction ({n} sets, all fitted)")
    fit.tight_layout()
    res, ax = plt.subplots(figsize=(8, 3.5))
    j = np.arange(1, n + 1)
    w = 0.38
    ax.bar(j - w / 2, np.linalg.norm(e_nom, axis=1) * 1e3, w, color="tab:gray", label="nominal model")
    ax.bar(j + w / 2, np.linalg.norm(e_id, axis=1) * 1e3, w, color="tab:blue",
           label="identified model")
    ax.set_xlabel("quasi-static set (all fitted; none held out)")
    ax.set_ylabel("|predicted - measured| [mm]")
    ax.set_title(f"{what}: distance predicted - measured per set")
    ax.set_xticks(j)
    ax.grid(True, axis="y", lw=0.3)
    ax.legend(fontsize=8)
    res.tight_layout()
    return fit, res


def held_out(res: IdentifyResult, nominal: Robot, data, figure=None) -> dict:
    """An identification checked on sets it did not fit: tips vs nominal, errors vs the 3-sigma band.

    ``data`` is another record (e.g. ``experiment_program(..., offset=40)``
    played on the robot); its settled sets are predicted by the nominal and
    by the identified model, the latter with its band
    (:func:`softpcc.design.identify.fit.prediction_band`).  With ``figure``
    (a path): each held-out coordinate's error against its 3-sigma band.
    """
    d = read_data(data, nominal)
    sets = settled_sets(d)
    use_m = d.markers is not None
    p = dyn_mod.param_values(res.robot)
    e_id, sig = prediction_band(nominal, res.statics, sets, use_m, p)
    e_nom = static_prediction(nominal, sets, use_m)
    tip = np.linalg.norm(e_id[:, -3:], axis=1), np.linalg.norm(e_nom[:, -3:], axis=1)
    z = np.abs(e_id) / sig
    out = {"data": d.file, "sets": len(sets),
           "nominal_tip_rms_m": float(np.sqrt(np.mean(tip[1] ** 2))),
           "identified_tip_rms_m": float(np.sqrt(np.mean(tip[0] ** 2))),
           "inside_3_sigma": float(np.mean(z <= 3.0)), "max_error_over_sigma": float(z.max())}
    out["tip_improvement"] = out["nominal_tip_rms_m"] / out["identified_tip_rms_m"]
    if figure is not None:
        _plot_held_out(e_id, sig, figure)
    return out


def _plot_held_out(e, sig, path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from softpcc.outputs.results import save_figure

    fig, ax = plt.subplots(figsize=(8, 3.6))
    S, C = e.shape
    x = np.arange(S)
    for c in range(C):
        xs = x + (c - (C - 1) / 2) * 0.8 / C
        ax.bar(xs, 3 * sig[:, c] * 1e3, width=0.8 / C, color="0.85", edgecolor="0.6", lw=0.5,
               label="3-sigma band" if c == 0 else None)
        ax.plot(xs, np.abs(e[:, c]) * 1e3, "o", ms=4, color=("tab:red", "tab:green", "tab:blue")[c % 3],
                label=f"|error| {'xyz'[c % 3]}" if c < 3 else None)
    ax.set_ylim(0.0, 1.3 * max(3 * sig.max(), np.abs(e).max()) * 1e3)
    ax.set_xticks(x, [str(i + 1) for i in x])
    ax.set_xlabel("held-out quasi-static set")
    ax.set_ylabel("identified model's |error| [mm]")
    ax.legend(fontsize=8, ncol=4, loc="upper left")
    ax.grid(True, axis="y", lw=0.3)
    ax.set_title("held-out sets: prediction errors inside the reported 3-sigma band", fontsize=10)
    fig.tight_layout()
    save_figure(fig, path)


def dynamics_figure(rec: dict):
    """``dynamics.png``: the regulator's fit (left) and the damping's (right), as a figure.

    ``rec`` is :func:`_dynamics_record`'s.  Left: a bellow's commanded, measured
    and modelled delivered pressure around a step [kPa]; right: the tip's
    displacement over each step window the damping fit used, measured (points) and
    predicted by the fitted model (lines) [mm].
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = np.asarray(rec["t"], float)
    fig, (ar, ad) = plt.subplots(1, 2, figsize=(12, 4))
    reg = rec.get("regulator")
    if reg is not None:
        k0, k1 = reg["k"]
        tt = t[k0:k1] - t[k0]
        ar.step(tt, reg["cmd"] / 1e3, where="post", color="0.4", lw=1.0, label="commanded")
        ar.plot(tt, reg["measured"] / 1e3, "o", ms=2.5, color="tab:blue", label="delivered, measured")
        ar.plot(tt, reg["model"] / 1e3, "-", color="tab:red", lw=1.2,
                label=f"delivered, model (delay {reg['delay'] * 1e3:.1f} ms, lag {reg['tau'] * 1e3:.1f} ms)")
        ar.set_xlabel(f"time from t = {t[k0]:.3g} s [s]")
        j = reg.get("channel", 0)
        ar.set_ylabel(f"seg{j // 3 + 1}, bellow {j % 3 + 1} pressure [kPa]")
        ar.legend(fontsize=8, loc="best")
    else:
        ar.text(0.5, 0.5, "regulator not fitted\n(delivered pressures modelled from the commands)",
                ha="center", va="center", transform=ar.transAxes)
    ar.set_title("regulator: the largest command step of the record", fontsize=10)
    ar.grid(True, lw=0.3)
    dmp = rec.get("damping")
    if dmp is not None:
        cols, styles = ("tab:red", "tab:green", "tab:blue"), ("-", "--", ":", "-.")
        for j, w in enumerate(dmp["windows"]):
            k0, k1 = w["k"]
            tt = t[k0:k1] - t[k0]
            m0 = w["measured"][0]  # displacements from the window's first (rest) position
            for c in range(3):
                ad.plot(tt, (w["measured"][:, c] - m0[c]) * 1e3, ".", ms=2.5, color=cols[c],
                        label=f"{'xyz'[c]}, measured" if j == 0 else None)
                ad.plot(tt, (w["model"][:, c] - m0[c]) * 1e3, styles[j % 4], lw=1.0,
                        color=cols[c], label=f"{'xyz'[c]}, fitted model" if j == 0 else None)
        vals = ", ".join(f"{n} = {v:.3g}" for n, v in zip(dmp["names"], dmp["values"]))
        ad.set_title(f"damping: the {len(dmp['windows'])} step responses fitted (line style: "
                     f"step)\n({vals})", fontsize=10)
        ad.legend(fontsize=8, ncol=3, loc="best")
    else:
        ad.set_title("damping not fitted", fontsize=10)
    ad.set_xlabel("time from the response's start [s]")
    ad.set_ylabel("tip displacement [mm]")
    ad.grid(True, lw=0.3)
    fig.tight_layout()
    return fig
