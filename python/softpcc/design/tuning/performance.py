"""Performance design: gains of minimal predicted tracking error under plant mismatch and sensor noise."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from softpcc.design.tuning.gains import Design
from softpcc.design.tuning.linear import (LoopModel, Spec, _freq_grid, analyse, disk_margin,
                                          loop_frf, operating_points)


# ---------------------------------------------------------------------------
# performance design: minimal predicted tracking error under mismatch and noise
# ---------------------------------------------------------------------------
MISMATCH_NAMES = ("mass", "a1", "a4")
"""Per-segment plant parameters a mismatch case scales (mass, strain and bending stiffness)."""


def mismatch_parameters(robot, scale: float = 0.2, names=MISMATCH_NAMES) -> dict:
    """Plant-FMU overrides ``{"seg<i>.<name>": (1 + scale) * nominal}`` for every segment."""
    from softpcc.model.dynamics import dynamics, param_vars

    dyn = dynamics(robot)
    p = dict(zip([v.name for v in param_vars(robot)], np.asarray(dyn.p0, float)))
    return {k: float((1.0 + scale) * v) for k, v in p.items()
            if k.startswith("seg") and k.split(".", 1)[1] in names}


def _param_vector(robot, overrides: dict) -> np.ndarray:
    from softpcc.model.dynamics import dynamics, param_vars

    dyn = dynamics(robot)
    names = [v.name for v in param_vars(robot)]
    p = np.array(dyn.p0, float)
    for k, v in (overrides or {}).items():
        p[names.index(k)] = v
    return p


@dataclass
class ErrorModel:
    """What the tracking-error predictor needs (see :func:`error_model`).

    The reference on a (decimated) control grid, the estimation error
    ``n = x_hat - x`` recorded in a feedforward-only co-simulation (the
    sensors' noise and the estimator's lag as the loop sees them), and per
    mismatch case the generalised-force disturbance ``d = tau_ff,model(ref)
    - tau_true(ref)`` and the true plant linearised at the operating points.
    """

    t: np.ndarray
    q_d: np.ndarray
    n_rec: np.ndarray            # (K, 2n): position and rate estimation errors
    cases: list                  # [(label, weight, d_tau (K, n), ops_true)]
    ops: list                    # model operating points (controller's M)
    lm: LoopModel
    transient: float
    kin: object
    L0: np.ndarray
    ff_filter: bool              # feedforward not delay-compensated: delivered through F


def error_model(sc, cfg, ops, lm: LoopModel, cases=None, decimate: int = 2,
                calibration=None) -> ErrorModel:
    """Build the :class:`ErrorModel` of a scenario.

    ``cases``: list of ``(label, weight, plant_parameters)``; default the
    nominal plant and +-20 % mass, a1, a4 on every segment.  ``calibration``:
    a :class:`softpcc.loop.master.CosimResult` of the nominal plant with zero
    feedback (run here if None).
    """
    import dataclasses

    from softpcc.loop.control import feedforward_function
    from softpcc.loop.reference import build_reference
    from softpcc.loop.scenario_run import run_scenario
    from softpcc.model.dynamics import dynamics
    from softpcc.ik import IKOptions
    from softpcc.model.kinematics import kinematics

    robot = sc.robot()
    dyn = dynamics(robot)
    n = dyn.n
    if cases is None:
        cases = [("nominal", 1.0, {}), ("+20%", 1.0, mismatch_parameters(robot, 0.2)),
                 ("-20%", 1.0, mismatch_parameters(robot, -0.2))]
    if calibration is None:
        c0 = dataclasses.replace(cfg.controller, kp=np.zeros(n), kv=np.zeros(n))
        calibration = run_scenario(sc, cfg=dataclasses.replace(cfg, controller=c0, plant_parameters={}))
    names = [k[2:] for k in calibration.signals if k.startswith("q.") and not k.endswith("_dot")]
    q_true = np.stack([calibration.signals["q." + s] for s in names], axis=1)
    Kc = q_true.shape[0]
    h = cfg.step
    qh, qdh = replay_estimator(robot, cfg, calibration)
    if qh is None:  # the loop fed the true state: no estimation error
        qh, qdh = q_true, np.gradient(q_true, h, axis=0)
    nq = qh - q_true
    nr = qdh - np.stack([calibration.signals[f"q.{s}_dot"] for s in names], axis=1)
    ref = build_reference(robot, sc.targets_at, h, Kc, IKOptions(**sc.ik_kwargs()), rates=True,
                          q0=sc.simulation.q0 or None, lead_in=sc.simulation.lead_in,
                          hold=sc.regulator.delay)
    f_model = feedforward_function(robot, dyn, tuple(cfg.controller.terms)).map(Kc)
    f_full = feedforward_function(robot, dyn, ("K", "G", "M", "C", "D")).map(Kc)
    tau_m = np.asarray(f_model(ref.q.T, ref.qd.T, ref.qdd.T, np.tile(dyn.p0, Kc).reshape(Kc, -1).T)[1]).T
    sl = slice(None, None, decimate)
    out = []
    for label, wgt, pars in cases:
        p_t = _param_vector(robot, pars)
        tau_t = np.asarray(f_full(ref.q.T, ref.qd.T, ref.qdd.T, np.tile(p_t, Kc).reshape(Kc, -1).T)[1]).T
        ops_t = operating_points(robot, [op.q0 for op in ops], p=p_t, times=[op.t for op in ops])
        out.append((label, float(wgt), tau_m[sl] - tau_t[sl], ops_t, tau_m[sl]))
    return ErrorModel(ref.t[:Kc][sl], ref.q[:Kc][sl], np.hstack([nq, nr])[sl], out, ops, lm,
                      float(cfg.transient), kinematics(robot, sc.ik_kwargs().get("model", "polygon")),
                      np.repeat([s.L0 for s in robot.segments], robot.n_ik),
                      not bool(cfg.controller.preview > 0))


def replay_estimator(robot, cfg, res):
    """The loop's Kalman estimate ``(q_hat, qd_hat)`` replayed on a run's recorded sensor outputs.

    Same filter (:func:`softpcc.loop.estimation.filter_function`), inputs and
    sample-arrival rule as :func:`softpcc.loop.master.simulate`; (None, None) for
    ``estimator = "true"``.
    """
    from softpcc.loop.estimation import filter_function, filter_inputs

    if cfg.estimator == "true":
        return None, None
    N = robot.n_segments
    n = robot.n_ik * N
    h = cfg.step
    K = len(res.t)
    tk = np.arange(K) * h

    def arrivals(rate, latency=0.0):
        ev = np.arange(0, int(np.ceil((tk[-1] + h) * rate)) + 2) / rate + latency
        new = np.zeros(K, bool)
        idx = np.searchsorted(tk, ev - 1e-9)
        new[idx[idx < K]] = True
        new[0] = True
        return new

    imu_new = arrivals(float(cfg.imu.get("sample_rate", 100.0)))
    cam_new = arrivals(float(cfg.camera.get("frame_rate", 30.0)), float(cfg.camera.get("latency", 1.0 / 30.0)))
    accel = cfg.process_noise if cfg.estimator == "kalman" else 1e9
    q0 = np.array([res.signals[k][0] for k in res.signals if k.startswith("q_d.")])
    init = filter_inputs(robot, h, cfg.camera_std, cfg.imu_std, accel, q0=q0)
    F = filter_function(robot)
    cam = np.stack([v for k, v in res.signals.items() if k.startswith("cam.seg") and ".end." in k], axis=1)
    vis = np.stack([v for k, v in res.signals.items() if k.startswith("cam.") and
                    k.endswith(".visible")], axis=1)
    rpy = np.stack([res.signals["imu." + a] for a in ("roll", "pitch", "yaw")], axis=1)
    x = np.asarray(init["x"], float)
    markers, visible, ang = cam[0], np.ones(N), rpy[0]
    out = np.zeros((K, 2 * n))
    for k in range(K):
        if cam_new[k]:
            markers, visible = cam[k], vis[k]
        if imu_new[k]:
            ang = rpy[k]
        x = np.asarray(F(x, markers, visible, ang, float(cam_new[k]), float(imu_new[k]),
                         init["r"], init["Q"], 0.0 if k == 0 else h)).ravel()
        out[k] = x[:2 * n]
    return out[:, :n], out[:, n:]


def predict_errors(em: ErrorModel, kp, kv) -> dict:
    """Predicted RMS tip error [m] per mismatch case (and their weighted RMS, ``"combined"``).

    Per operating point ``j`` (true plant ``P_x``: force -> (q, q'), the
    controller's ``M``, regulator ``F`` and estimator ``E`` with exact
    delays), per frequency of the signals' FFT::

        (I + P_x F M Ka E) e_x = P_x (d - F M Ka n_rec)

    ``e_x = x - x_d``; each time sample takes the prediction of its nearest
    operating point (a frozen-time approximation of the time-varying loop),
    and the tip error is ``tip(q_d + e_q) - tip(q_d)`` (nonlinear kinematics).
    """
    t, lm = em.t, em.lm
    K = len(t)
    dt = t[1] - t[0]
    Np = 2 * K
    w = 2 * np.pi * np.fft.rfftfreq(Np, dt)
    n = em.q_d.shape[1]
    F = np.exp(-1j * w * lm.input_delay) / (1j * w * lm.tau + 1.0)
    E = np.exp(-1j * w * lm.estimator_delay)
    Ka = np.hstack([np.diag(np.broadcast_to(np.asarray(kp, float), (n,))),
                    np.diag(np.broadcast_to(np.asarray(kv, float), (n,)))])
    Nf = np.fft.rfft(em.n_rec, Np, axis=0)  # (W, 2n)
    t_ops = np.array([op.t for op in em.ops])
    owner = np.argmin(np.abs(t[:, None] - t_ops[None]), axis=1)
    after = t >= em.transient - 1e-9
    I2 = np.eye(2 * n)
    res, tot, wsum = {}, 0.0, 0.0
    for label, wgt, d, ops_t, tau_m in em.cases:
        if em.ff_filter:  # the feedforward arrives through the regulators' lag and delay
            Tm = np.fft.rfft(tau_m, Np, axis=0)
            D = np.fft.rfft(d - tau_m, Np, axis=0) + F[:, None] * Tm
        else:
            D = np.fft.rfft(d, Np, axis=0)
        eq = np.zeros((K, n))
        for j, (op_m, op_t) in enumerate(zip(em.ops, ops_t)):
            mask = owner == j
            if not mask.any():
                continue
            Bt = np.vstack([np.zeros((n, n)), np.linalg.inv(op_t.M)])
            Px = np.linalg.solve(1j * w[:, None, None] * I2[None] - op_t.A[None], Bt[None])
            G = Px @ (op_m.M @ Ka)[None] * F[:, None, None]
            lhs = I2[None] + G * E[:, None, None]
            rhs = (Px @ D[:, :, None])[..., 0] - (G @ Nf[:, :, None])[..., 0]
            ex = np.linalg.solve(lhs, rhs[..., None])[..., 0]
            eq_j = np.fft.irfft(ex[:, :n], Np, axis=0)[:K]
            eq[mask] = eq_j[mask]
        X = em.q_d * em.L0
        ep = em.kin.tip((em.q_d + eq) * em.L0) - em.kin.tip(X)
        e = np.linalg.norm(ep, axis=1)[after]
        r = float(np.sqrt(np.mean(e ** 2))) if e.size else math.nan
        res[label] = r
        tot += wgt * r * r
        wsum += wgt
    res["combined"] = math.sqrt(tot / max(wsum, 1e-300))
    return res


def state_types(robot) -> np.ndarray:
    """0 for strain states, 1 for curvature states (per segment: eps first)."""
    return np.tile(np.r_[0, np.ones(robot.n_ik - 1, int)], robot.n_segments)


def _normalisers(ops, types):
    """Per-state stiffness k_i and damping r_i (diagonal of -A) over the points (median)."""
    n = ops[0].n
    k = np.median([np.abs(np.diag(op.A[n:, :n])) for op in ops], axis=0)
    r = np.median([np.abs(np.diag(op.A[n:, n:])) for op in ops], axis=0)
    return np.maximum(k, 1e-9), np.maximum(r, 1e-9)


def _disk_ok(ops_list, lm, kp, kv, alpha_min, w):
    """Worst disk margin over every operating point of every plant (exact delays)."""
    a = math.inf
    for ops in ops_list:
        for op in ops:
            L_in, _ = loop_frf(op, lm, kp, kv, w)
            a = min(a, disk_margin(L_in)["alpha"])
            if a < alpha_min:
                return a
    return a


def _mixed_points(ops_model, ops_true):
    """Operating points of the true plant with the controller's M (the mismatched loop)."""
    import dataclasses
    return [dataclasses.replace(ot, M=om.M, H=om.H, Kq=om.Kq) for om, ot in zip(ops_model, ops_true)]


def _plant_zeta(ops, lm: LoopModel) -> float:
    """Smallest damping ratio of the open-loop plant's modes below ``2 / T_loop`` over ``ops``."""
    z = 1.0
    w_dom = 2.0 / max(lm.loop_delay, 1e-6)
    for op in ops:
        ev = np.linalg.eigvals(op.A)
        wn = np.abs(ev)
        dom = (wn > 0) & (wn <= w_dom)
        if dom.any():
            z = min(z, float(np.min(-ev.real[dom] / wn[dom])))
    return z


def design_performance(em: ErrorModel, spec: Spec | None = None, robot=None, alpha_min=None,
                       maxiter: int = 40, x0=None, refine: int = 2, scaling: str = "both") -> Design:
    """Structured gains minimising the predicted tracking error (:func:`predict_errors`).

    Parameters: normalised gains per state type (strain, curvature),
    ``kp_i = gp * k_i``, ``kv_i = gv * r_i`` (``scaling="stiffness"``:
    ``k_i, r_i`` the state's stiffness and damping per unit mass;
    ``"uniform"``: their median over the states of its type, i.e. one gain
    per type; ``"both"`` (default): both searches, the lower predicted
    error kept).  The search (Nelder-Mead on
    ``log``-scaled parameters, from the zero-feedback point) keeps the disk
    margin at least ``alpha_min`` (default ``spec.disk_alpha_min``) on the
    model and on every mismatched plant, at every operating point; the best
    point is then checked on the full specification (:func:`analyse`, Padé
    closed loops: stability, damping, loop-at-a-time margins, bandwidth) on
    the model and the mismatched plants, and scaled back along its ray until
    it meets it (factor 0.7 per step, then ``refine`` geometric bisection
    steps).  Damping: ``spec.zeta_min``, or ``spec.zeta_floor`` where the
    zero-feedback plant is itself damped less than ``zeta_min``
    (``analysis["zeta_required"]``, ``analysis["meets_design_spec"]``).
    """
    from scipy.optimize import minimize

    spec = spec or Spec()
    alpha_min = spec.disk_alpha_min if alpha_min is None else alpha_min
    lm, ops = em.lm, em.ops
    types = state_types(robot) if robot is not None else np.r_[0, np.ones(ops[0].n - 1, int)]
    kn, rn = _normalisers(ops, types)
    plants = [ops] + [_mixed_points(ops, c[3]) for c in em.cases if c[0] != "nominal"]
    wgrid = _freq_grid(lm, 150)
    sub = sorted({0, len(ops) // 2, len(ops) - 1})  # search-time check; the full one follows
    plants_s = [[pl[i] for i in sub] for pl in plants]
    hist = []

    # two gain structures: per-state stiffness/damping scaling, and one gain per state type
    # (scaled by the type's median) -- S3's curvature stiffnesses span a factor 30 along the
    # chain, and equal gains on every segment track the mismatched plant better there
    med = lambda v: np.array([np.median(v[types == j]) for j in range(int(types.max()) + 1)])[types]
    scalings = {"stiffness": (kn, rn), "uniform": (med(kn), med(rn))}
    current = {"s": "stiffness"}

    def gains(x, scaling=None):
        k_s, r_s = scalings[scaling or current["s"]]
        g = np.exp(np.asarray(x, float)) - 1e-4  # log-scaled, 0 reachable
        g = np.maximum(g, 0.0)
        gp, gv = g[0::2], g[1::2]  # (strain, curvature)
        return gp[types] * k_s, gv[types] * r_s

    base = predict_errors(em, np.zeros(ops[0].n), np.zeros(ops[0].n))["combined"]

    def cost(x):
        kp, kv = gains(x)
        a = _disk_ok(plants_s, lm, kp, kv, alpha_min, wgrid)
        if a < alpha_min:
            c = base * (1.0 + 10.0 * (alpha_min - a))
        else:
            c = predict_errors(em, kp, kv)["combined"]
        hist.append({"x": list(map(float, x)), "scaling": current["s"], "cost": c, "disk_alpha": a})
        return c / base

    n_par = 2 * (int(types.max()) + 1)
    best, best_s = None, None
    starts = [np.log(np.full(n_par, 1e-4) + 1e-4)] if x0 is None else [np.asarray(x0, float)]
    starts += [np.log(np.full(n_par, 0.1) + 1e-4)]
    from softpcc.outputs import progress

    names = list(scalings if scaling == "both" else [scaling])
    searches = [(name, s0) for name in names for s0 in starts]
    for k, (name, s0) in enumerate(searches, 1):
        current["s"] = name
        with progress.step(f"searching gains on the error model: {k} of {len(searches)} "
                           f"({name} scaling, Nelder-Mead, at most {maxiter} iterations)"):
            r = minimize(cost, s0, method="Nelder-Mead",
                         options={"maxiter": maxiter, "xatol": 1e-2, "fatol": 1e-4,
                                  "initial_simplex": None})
        if best is None or r.fun < best.fun:
            best, best_s = r, name
    current["s"] = best_s
    kp, kv = gains(best.x)
    # full check on the model and the mismatched plants; shrink until it holds.  The damping
    # check asks zeta_min, or spec.zeta_floor where the plant itself is damped less than
    # zeta_min (S3's 4-segment chain has zeta ~ 0.38 with zero feedback: a PD law of this
    # structure cannot raise it, and any position feedback lowers it a little).
    zeta_plant = min(_plant_zeta(pl, lm) for pl in plants)
    zeta_req = spec.zeta_min if zeta_plant >= spec.zeta_min else min(spec.zeta_floor, zeta_plant)

    def meets(an):
        c = dict(an["checks"])
        c["zeta"] = an["worst"]["zeta_min"] >= zeta_req
        return all(c.values())

    scale = 1.0
    for _ in range(12):
        ans = [analyse(pl, lm, scale * kp, scale * kv, spec) for pl in plants]
        a = _disk_ok(plants, lm, scale * kp, scale * kv, alpha_min, _freq_grid(lm))
        if all(meets(an) for an in ans) and a >= alpha_min:
            break
        scale *= 0.7
    else:
        scale = 0.0
        ans = [analyse(pl, lm, 0 * kp, 0 * kv, spec) for pl in plants]
    if 0.0 < scale < 1.0:  # refine the shrink factor between the passing and the failing one
        lo, hi = scale, min(1.0, scale / 0.7)
        for _ in range(refine):
            mid = math.sqrt(lo * hi)
            ans_m = [analyse(pl, lm, mid * kp, mid * kv, spec) for pl in plants]
            if all(meets(an) for an in ans_m) and \
                    _disk_ok(plants, lm, mid * kp, mid * kv, alpha_min, _freq_grid(lm)) >= alpha_min:
                lo, ans = mid, ans_m
            else:
                hi = mid
        scale = lo
    kp, kv = scale * kp, scale * kv
    an = ans[0]
    an["mismatched"] = [a_["worst"] for a_ in ans[1:]]
    an["zeta_required"] = zeta_req
    an["meets_design_spec"] = all(meets(a_) for a_ in ans)
    an["zeta_plant"] = zeta_plant
    kp_s, kv_s = gains(best.x)
    an["search_optimum"] = {"kp": kp_s.tolist(), "kv": kv_s.tolist(), "cost": float(best.fun),
                            "scaling": best_s}
    an["predicted_rms_m"] = predict_errors(em, kp, kv)
    an["predicted_rms_zero_feedback_m"] = predict_errors(em, 0 * kp, 0 * kv)
    return Design("performance", kp, kv, float(scale), "shrink_factor", an, hist)
