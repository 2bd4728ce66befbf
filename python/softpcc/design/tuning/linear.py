"""Controller gain tuning on models linearised from the one dynamic model (python-control).

The loop (REFERENCE §5-7, :mod:`softpcc.loop.control`) linearised about an
operating point ``q0`` of the scenario's IK reference, ``qd0 = 0``, with the
feedforward holding ``q0`` (``u0 = H^+ (K + G)(q0)``)::

    plant      x' = A x + B du,  x = (dq, dqd)       (Dynamics.linearise at (q0, 0, u0))
    regulator  du = e^{-s (T + h/2)} / (tau s + 1) du_cmd   per pressure channel
    estimator  x_hat = e^{-s T_est} x                (optional lag of the Kalman estimate)
    controller du_cmd = H^+ M(q0) [kp (dq_d - dq_hat) - kv dqd_hat]
                        + H^+ (dK/dq + dG/dq)(q0) dq_d      (linearised K+G feedforward)

``T`` is the regulators' transport delay, ``h/2`` the zero-order-hold
equivalent of sampling at the control rate ``1/h``, ``T_est`` the
estimator's lag (default: camera latency + half a camera frame; 0 to drop
it).  In state space (:func:`loop_models`) each delay is a Padé
approximation of configurable order (``control.pade``); frequency-domain
quantities (margins, bandwidth) use the exact delays ``e^{-j w T}``.

Analysis (:func:`analyse`): closed-loop poles, damping ratio and natural
frequency per mode, loop-at-a-time gain/phase margins with the loop broken
at the plant input (per pressure channel, using the identity
``[(I + L)^{-1}]_ii = 1 / (1 + L_i)``) and per state (the loop broken at the
commanded acceleration of one state), the balanced MIMO disk margin
``alpha = 1 / max_w sigma_max(S - I/2)`` (a lower bound of the multiloop disk
margin), the bandwidth (largest gain crossover of the per-state loops) and
the step response of ``q`` to a step of ``q_d`` (feedforward included) — at
every operating point, worst case reported.

Design (:func:`design`): diagonal ``kp, kv`` per state.  Each state's
decoupled loop ``q'' = -r q' - k q + F(s) a`` (``k, r`` the diagonal of
``-A`` at the nominal operating point, ``F`` the lag and Padé delays) is
designed as a SISO loop, then the gains are verified on the *coupled* model
at *every* operating point, and a single aggressiveness parameter is
bisected for the most aggressive design that meets the specification
everywhere:

* ``"pole"`` — fixed-structure pole placement: with the PD law the
  characteristic polynomial ``den(s) + (kp + kv s) num(s)`` is linear in
  ``(kp, kv)``, so the dominant pair ``s* = wn (-zeta +- j sqrt(1-zeta^2))``
  is placed *exactly* on the delay-augmented model by two real equations;
  bisection on ``wn``.
* ``"lqr"`` — LQR on the delay-augmented SISO model (states q, q', lag,
  Padé states), projected onto PD by keeping the ``q, q'`` gains (the
  actuator-state gains form a predictor a PD law cannot realise); the
  projection voids LQR's guarantees, hence the verification; bisection on
  the state weight.

Why not a full-order design: the controller's structure is fixed (diagonal
PD scaled by ``M(q)``), and the robust specification has to hold on the
coupled model over the whole reference; designing the two numbers per state
on an exact SISO model and bisecting one scalar against the full check keeps
every returned design verified.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import control as ct
import numpy as np

from softpcc.scenario import TuningSpec


# ---------------------------------------------------------------------------
# specification and loop description
# ---------------------------------------------------------------------------
@dataclass
class Spec:
    """Design specification (defaults a control engineer accepts).

    zeta_min : minimum damping ratio of the dominant closed-loop modes
        (natural frequency below ``2 / T_loop``, where the Padé model is valid).
    pm_min_deg : minimum loop-at-a-time phase margin at the plant input [deg].
    gm_min_db : minimum loop-at-a-time gain margin [dB].
    bandwidth_max : maximum gain crossover [rad/s]; None = ``1 / (4 T)``,
        T the regulators' transport delay.
    zeta_design : damping ratio of the placed dominant pair ("pole").
    disk_alpha_min : minimum balanced MIMO disk margin (alpha) on the model and
        on every mismatched plant ("performance").
    zeta_floor : the "performance" design's damping requirement where the
        plant itself (zero feedback) is damped less than ``zeta_min`` (S3's
        4-segment chain: zeta ~ 0.38): feedback may then lower the dominant
        damping to ``zeta_floor``, robustness being carried by the disk margin.
    """

    # the numbers live in one place: the scenario's [tuning] section defaults
    zeta_min: float = TuningSpec.zeta_min
    pm_min_deg: float = TuningSpec.pm_min_deg
    gm_min_db: float = TuningSpec.gm_min_db
    bandwidth_max: float | None = TuningSpec.bandwidth_max
    zeta_design: float = TuningSpec.zeta_design
    disk_alpha_min: float = TuningSpec.disk_alpha_min
    zeta_floor: float = TuningSpec.zeta_floor


@dataclass
class LoopModel:
    """The numbers of the loop besides the plant (from a scenario's LoopConfig)."""

    delay: float = 0.12
    tau: float = 0.03
    h: float = 0.004
    estimator_delay: float = 0.0
    pade_order: int = 3

    @property
    def input_delay(self) -> float:
        """Regulator delay + ZOH-equivalent half period [s]."""
        return self.delay + self.h / 2

    @property
    def loop_delay(self) -> float:
        return self.input_delay + self.estimator_delay


@dataclass
class OperatingPoint:
    """Linearisation at one point of the reference."""

    t: float
    q0: np.ndarray
    u0: np.ndarray
    A: np.ndarray
    B: np.ndarray
    M: np.ndarray
    H: np.ndarray
    Kq: np.ndarray  # d(K + G)/dq at q0

    @property
    def n(self) -> int:
        return len(self.q0)

    def Hpinv(self) -> np.ndarray:
        return _pinv_blocks(self.H, self.n, self.H.shape[1])


def _pinv_blocks(H, n, nu):
    """Per-segment pseudo-inverse of H (as the controller allocates)."""
    N = nu // 3
    k = n // N
    P = np.zeros((nu, n))
    for i in range(N):
        P[3 * i:3 * i + 3, k * i:k * i + k] = np.linalg.pinv(H[k * i:k * i + k, 3 * i:3 * i + 3])
    return P


def loop_model_of(cfg, pade_order: int = 3, estimator_delay: float | None = None) -> LoopModel:
    """A :class:`LoopModel` from a :class:`softpcc.loop.config.LoopConfig`."""
    reg = cfg.regulator
    order = int(reg.get("order", 1))
    tau = float(reg.get("tau", 0.03))
    if order == 2:  # second-order regulator: its equivalent first-order lag (as the feedforward)
        tau = 2.0 * float(reg.get("zeta", 0.7)) * tau
    if estimator_delay is None:
        if cfg.estimator == "true":
            estimator_delay = 0.0
        else:
            fr = float(cfg.camera.get("frame_rate", 30.0))
            estimator_delay = float(cfg.camera.get("latency", 1.0 / 30.0)) + 0.5 / fr
    return LoopModel(delay=float(reg.get("delay", 0.12)), tau=tau, h=float(cfg.step),
                     estimator_delay=float(estimator_delay), pade_order=int(pade_order))


def operating_points(robot, q_points, p=None, times=None) -> list[OperatingPoint]:
    """Linearise the one dynamic model (:mod:`softpcc.model.dynamics`) at given configurations."""
    import casadi as ca

    from softpcc.model.dynamics import dynamics

    dyn = dynamics(robot)
    p = dyn.p0 if p is None else np.asarray(p, float)
    qs = ca.SX.sym("q", dyn.n)
    kg = dyn.K(qs, p) + dyn.G(qs, p)
    dKG = ca.Function("dKG", [qs], [ca.jacobian(kg, qs)])
    H = dyn.input_matrix(p)
    out = []
    for j, q0 in enumerate(np.atleast_2d(q_points)):
        q0 = np.asarray(q0, float)
        u0 = dyn.holding_pressures(q0, p).u
        A, B = dyn.linearise(q0, np.zeros(dyn.n), u0, p)
        out.append(OperatingPoint(float(times[j]) if times is not None else float(j), q0, u0, A, B,
                                  dyn.mass_matrix(q0, p), H, np.asarray(dKG(q0))))
    return out


def scenario_operating_points(sc, n_points: int = 7, cfg=None) -> list[OperatingPoint]:
    """``n_points`` operating points evenly along the scenario's IK reference (``build_reference``)."""
    from softpcc.loop.config import loop_config
    from softpcc.loop.reference import build_reference
    from softpcc.ik import IKOptions

    robot = sc.robot()
    cfg = cfg or loop_config(sc)
    K = int(round(sc.duration / cfg.step)) + 1
    ref = build_reference(robot, sc.targets_at, cfg.step, K, IKOptions(**sc.ik_kwargs()), rates=False)
    idx = np.unique(np.linspace(0, K - 1, n_points).round().astype(int))
    return operating_points(robot, ref.q[idx], times=ref.t[idx])


# ---------------------------------------------------------------------------
# python-control models
# ---------------------------------------------------------------------------
def delay_model(T: float, order: int) -> ct.TransferFunction:
    """Padé approximation of ``e^{-sT}`` (``control.pade``); 1 if T = 0 or order = 0."""
    if T <= 0 or order <= 0:
        return ct.tf([1.0], [1.0])
    num, den = ct.pade(T, order)
    return ct.tf(num, den)


def regulator_model(lm: LoopModel) -> ct.TransferFunction:
    """One pressure channel: Padé(T + h/2) / (tau s + 1)."""
    lag = ct.tf([1.0], [lm.tau, 1.0]) if lm.tau > 0 else ct.tf([1.0], [1.0])
    return delay_model(lm.input_delay, lm.pade_order) * lag


def _blockdiag_siso(sys1: ct.TransferFunction, m: int) -> ct.StateSpace:
    s = ct.ss(sys1)
    A, B, C, D = (np.asarray(x) for x in (s.A, s.B, s.C, s.D))
    I = np.eye(m)
    return ct.ss(np.kron(I, A), np.kron(I, B), np.kron(I, C), np.kron(I, D))


def gain_matrices(op: OperatingPoint, kp, kv):
    """``Kfb`` (nu x 2n, on (q, qd) errors) and ``Kff`` (nu x n, on q_d) in pressures."""
    n = op.n
    Hp = op.Hpinv()
    Kfb = Hp @ op.M @ np.hstack([np.diag(np.broadcast_to(kp, (n,))), np.diag(np.broadcast_to(kv, (n,)))])
    Kff = Hp @ op.Kq
    return Kfb, Kff


@dataclass
class LoopModels:
    """python-control objects of the loop at one operating point."""

    plant: ct.StateSpace          # du -> (q, qd)
    regulator: ct.StateSpace      # du_cmd -> du (all channels)
    estimator: ct.StateSpace      # (q, qd) -> (q_hat, qd_hat)
    controller: ct.StateSpace     # static gain (q, qd) errors -> du_cmd
    open_loop: ct.StateSpace      # loop broken at the plant input (nu x nu), Padé delays
    closed_loop: ct.StateSpace    # q_d -> q (feedforward + feedback)
    segments: list                # per segment: (plant_i, closed_loop_i), other segments frozen


def loop_models(op: OperatingPoint, lm: LoopModel, kp, kv, per_segment: bool = True) -> LoopModels:
    """State-space models of the linearised loop (Padé delays of ``lm.pade_order``)."""
    n, nu = op.n, op.B.shape[1]
    P = ct.ss(op.A, op.B, np.eye(2 * n), np.zeros((2 * n, nu)))
    R = _blockdiag_siso(regulator_model(lm), nu)
    E = _blockdiag_siso(delay_model(lm.estimator_delay, lm.pade_order), 2 * n)
    Kfb, Kff = gain_matrices(op, kp, kv)
    Kc = ct.ss(np.zeros((0, 0)), np.zeros((0, 2 * n)), np.zeros((nu, 0)), Kfb)
    G = P * R                      # du_cmd -> x
    L = Kc * E * G                 # loop broken at the plant (regulator) input
    Kr = Kfb[:, :n] + Kff          # q_d -> du_cmd
    Cq = np.hstack([np.eye(n), np.zeros((n, n))])
    cl = ct.feedback(G, Kc * E, sign=-1)
    T = ct.ss(np.zeros((0, 0)), np.zeros((0, 2 * n)), np.zeros((n, 0)), Cq) * cl * \
        ct.ss(np.zeros((0, 0)), np.zeros((0, n)), np.zeros((nu, 0)), Kr)
    segs = []
    if per_segment:
        N = nu // 3
        k = n // N
        for i in range(N):
            sel = np.r_[k * i:k * i + k, n + k * i:n + k * i + k]
            ui = np.r_[3 * i:3 * i + 3]
            Pi = ct.ss(op.A[np.ix_(sel, sel)], op.B[np.ix_(sel, ui)], np.eye(2 * k), np.zeros((2 * k, 3)))
            segs.append(Pi)
    return LoopModels(P, R, E, Kc, L, T, segs)


# ---------------------------------------------------------------------------
# frequency responses with exact delays
# ---------------------------------------------------------------------------
def _freq_grid(lm: LoopModel, n: int = 500) -> np.ndarray:
    return np.logspace(-2, math.log10(math.pi / lm.h), n)


def _plant_frf(op: OperatingPoint, w: np.ndarray) -> np.ndarray:
    """(len(w), 2n, nu) response of (q, qd) to du (kept on ``op`` for the last grid)."""
    key = (w.size, float(w[0]), float(w[-1]), op.A.tobytes(), op.B.tobytes())
    hit = getattr(op, "_frf", None)
    if hit is not None and hit[0] == key:
        return hit[1]
    n2 = op.A.shape[0]
    P = np.linalg.solve(1j * w[:, None, None] * np.eye(n2)[None] - op.A[None],
                        np.broadcast_to(op.B, (w.size, *op.B.shape)))
    op._frf = (key, P)
    return P


def loop_frf(op: OperatingPoint, lm: LoopModel, kp, kv, w: np.ndarray):
    """Loop responses with exact delays.

    Returns ``(L_in, L_state)``: the loop broken at the plant input
    (pressures, (W, nu, nu)) and at the commanded accelerations ((W, n, n)).
    """
    n = op.n
    P = _plant_frf(op, w)
    dl = np.exp(-1j * w * lm.loop_delay)
    lag = 1.0 / (1j * w * lm.tau + 1.0)
    F = (dl * lag)[:, None, None]
    Kfb, _ = gain_matrices(op, kp, kv)
    L_in = F * (Kfb[None] @ P)
    Ka = np.hstack([np.diag(np.broadcast_to(kp, (n,))), np.diag(np.broadcast_to(kv, (n,)))])
    Ba = op.Hpinv() @ op.M  # acceleration command -> pressures
    L_st = F * (Ka[None] @ P @ Ba[None])
    return L_in, L_st


def _loop_at_a_time(L: np.ndarray) -> np.ndarray:
    """(W, m) SISO loops ``L_i`` with the other loops closed."""
    m = L.shape[1]
    S = np.linalg.inv(np.eye(m)[None] + L)
    d = np.einsum("wii->wi", S)
    with np.errstate(divide="ignore", invalid="ignore"):
        return 1.0 / d - 1.0


def siso_margins(Lw: np.ndarray, w: np.ndarray) -> dict:
    """Gain/phase margins, crossovers of one SISO frequency response (exact data)."""
    mag = np.abs(Lw)
    ph = np.angle(Lw)
    out = {"gm_db": math.inf, "pm_deg": math.inf, "wgc": 0.0, "wpc": math.nan}
    # gain crossovers
    s = np.sign(mag - 1.0)
    idx = np.nonzero(s[:-1] * s[1:] < 0)[0]
    pms, wgcs = [], []
    for i in idx:
        a = (1.0 - mag[i]) / (mag[i + 1] - mag[i])
        wc = w[i] * (w[i + 1] / w[i]) ** a
        Lc = Lw[i] + a * (Lw[i + 1] - Lw[i])
        pm = (math.degrees(np.angle(Lc)) + 180.0) % 360.0
        pms.append(pm - 360.0 if pm > 180.0 else pm)
        wgcs.append(wc)
    if pms:
        out["pm_deg"] = float(min(pms))
        out["wgc"] = float(max(wgcs))
    # phase crossovers: Im L changes sign with Re L < 0
    im = Lw.imag
    idx = np.nonzero((np.sign(im[:-1]) * np.sign(im[1:]) < 0))[0]
    gms = []
    for i in idx:
        a = im[i] / (im[i] - im[i + 1])
        Lc = Lw[i] + a * (Lw[i + 1] - Lw[i])
        if Lc.real < 0 and abs(Lc) > 0:
            gms.append((20 * math.log10(1.0 / abs(Lc)), w[i]))
    if gms:
        g, wp = min(gms)
        out["gm_db"], out["wpc"] = float(g), float(wp)
    del ph
    return out


def disk_margin(L: np.ndarray) -> dict:
    """Balanced MIMO disk margin from the input loop response (W, m, m)."""
    m = L.shape[1]
    S = np.linalg.inv(np.eye(m)[None] + L)
    peak = float(np.max(np.linalg.svd(S - 0.5 * np.eye(m)[None], compute_uv=False)[:, 0]))
    alpha = 1.0 / peak if peak > 0 else math.inf
    if alpha >= 2:
        return {"alpha": alpha, "gm_db": math.inf, "pm_deg": 90.0}
    return {"alpha": alpha, "gm_db": 20 * math.log10((1 + alpha / 2) / (1 - alpha / 2)),
            "pm_deg": math.degrees(2 * math.atan(alpha / 2))}


# ---------------------------------------------------------------------------
# analysis
# ---------------------------------------------------------------------------
def analyse_point(op: OperatingPoint, lm: LoopModel, kp, kv, w=None) -> dict:
    """Every figure of merit at one operating point (see module docstring)."""
    w = _freq_grid(lm) if w is None else w
    models = loop_models(op, lm, kp, kv, per_segment=False)
    poles = np.linalg.eigvals(np.asarray(models.closed_loop.A))
    wn = np.abs(poles)
    with np.errstate(divide="ignore", invalid="ignore"):
        zeta = np.where(wn > 0, -poles.real / wn, 1.0)
    w_dom = 2.0 / max(lm.loop_delay, 1e-6)
    dom = wn <= w_dom
    L_in, L_st = loop_frf(op, lm, kp, kv, w)
    ch = [siso_margins(Li, w) for Li in _loop_at_a_time(L_in).T]
    st = [siso_margins(Li, w) for Li in _loop_at_a_time(L_st).T]
    ch = [c for c, act in zip(ch, np.abs(L_in).max(axis=(0, 1)) > 1e-12) if act] or ch
    dm = disk_margin(L_in)
    S_st = np.linalg.inv(np.eye(op.n)[None] + L_st)
    sdiag = np.abs(np.einsum("wii->wi", S_st))
    # Skogestad bandwidth: |S| first crosses 1/sqrt2 from below
    wbs = []
    for col in sdiag.T:
        above = np.nonzero(col >= 1 / math.sqrt(2))[0]
        wbs.append(float(w[above[0]]) if len(above) and above[0] > 0 else 0.0)
    return {
        "t": op.t,
        "stable": bool(np.max(poles.real) < 0),
        "max_real_pole": float(np.max(poles.real)),
        "poles": poles,
        "zeta_min_dominant": float(np.min(zeta[dom])) if dom.any() else 1.0,
        "dominant_modes": [{"wn": float(a), "zeta": float(b)} for a, b in
                           sorted(zip(wn[dom], zeta[dom])) if True][:40],
        "pm_deg": float(min(c["pm_deg"] for c in ch)),
        "gm_db": float(min(c["gm_db"] for c in ch)),
        "pm_state_deg": [c["pm_deg"] for c in st],
        "gm_state_db": [c["gm_db"] for c in st],
        "bandwidth": float(max(c["wgc"] for c in st)),
        "bandwidth_S": float(max(wbs)),
        "disk": dm,
        "peak_S": float(np.max(np.abs(np.linalg.inv(np.eye(op.n)[None] + L_st)), initial=0.0)),
    }


def analyse(ops, lm: LoopModel, kp, kv, spec: Spec | None = None) -> dict:
    """Analyse gains at every operating point; worst case and pass/fail against ``spec``."""
    spec = spec or Spec()
    bw_max = spec.bandwidth_max if spec.bandwidth_max is not None else 1.0 / (4.0 * lm.delay)
    w = _freq_grid(lm)
    pts = [analyse_point(op, lm, kp, kv, w) for op in ops]
    worst = {
        "stable": all(p["stable"] for p in pts),
        "max_real_pole": max(p["max_real_pole"] for p in pts),
        "zeta_min": min(p["zeta_min_dominant"] for p in pts),
        "pm_deg": min(p["pm_deg"] for p in pts),
        "gm_db": min(p["gm_db"] for p in pts),
        "pm_state_deg": min(min(p["pm_state_deg"]) for p in pts),
        "gm_state_db": min(min(p["gm_state_db"]) for p in pts),
        "disk_alpha": min(p["disk"]["alpha"] for p in pts),
        "disk_gm_db": min(p["disk"]["gm_db"] for p in pts),
        "disk_pm_deg": min(p["disk"]["pm_deg"] for p in pts),
        "bandwidth": max(p["bandwidth"] for p in pts),
        "bandwidth_min": min(p["bandwidth"] for p in pts),
        "peak_S": max(p["peak_S"] for p in pts),
    }
    checks = {
        "stable": worst["stable"],
        "zeta": worst["zeta_min"] >= spec.zeta_min - 1e-9,
        "phase_margin": worst["pm_deg"] >= spec.pm_min_deg and worst["pm_state_deg"] >= spec.pm_min_deg,
        "gain_margin": worst["gm_db"] >= spec.gm_min_db and worst["gm_state_db"] >= spec.gm_min_db,
        "bandwidth": worst["bandwidth"] <= bw_max * (1 + 1e-6),
        "disk_margin": worst["disk_alpha"] >= spec.disk_alpha_min,
    }
    return {"points": pts, "worst": worst, "checks": checks, "meets_spec": all(checks.values()),
            "bandwidth_max": bw_max}


def _jsonable(obj):
    if isinstance(obj, dict):
        return {k: _jsonable(v) for k, v in obj.items() if k != "poles"}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, (np.floating, float)):
        v = float(obj)
        return v if math.isfinite(v) else ("inf" if v > 0 else ("-inf" if v < 0 else "nan"))
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, complex):
        return [obj.real, obj.imag]
    return obj


def feedforward_frf(op: OperatingPoint, lm: LoopModel, kp, kv, w: np.ndarray) -> np.ndarray:
    """(W, n, nu) response of ``q`` to an added feedforward pressure, the feedback loop closed.

    ``x = (I + P F Kfb E)^-1 P F du_ff`` with exact delays: ``F`` the
    regulators (delay + ZOH half step, lag), ``E`` the estimator's lag,
    ``Kfb`` the PD law (:func:`gain_matrices`); what iterative learning
    control acts through (:mod:`softpcc.design.learn`).
    """
    n = op.n
    P = _plant_frf(op, w)
    F = (np.exp(-1j * w * lm.input_delay) / (1j * w * lm.tau + 1.0))[:, None, None]
    E = np.exp(-1j * w * lm.estimator_delay)[:, None, None]
    Kfb, _ = gain_matrices(op, kp, kv)
    PF = F * P
    X = np.linalg.solve(np.eye(2 * n)[None] + PF @ (E * Kfb[None]), PF)
    return X[:, :n, :]


# ---------------------------------------------------------------------------
# the task-space outer loop (softpcc.loop.control.task_space_function)
# ---------------------------------------------------------------------------
@dataclass
class TaskSpaceDesign:
    """The outer loop's gains and what the linear model says of them (:func:`design_task_space`)."""

    ki: float
    kt: float
    pm_deg: float
    gm_db: float
    crossover: float
    noise_gain: float
    scanned: list

    def to_dict(self) -> dict:
        return {"ki": self.ki, "kt": self.kt, "pm_deg": self.pm_deg, "gm_db": self.gm_db,
                "crossover_rad_s": self.crossover, "noise_gain": self.noise_gain,
                "scanned": self.scanned}


def task_space_frf(op: OperatingPoint, lm: LoopModel, kp, kv, J: np.ndarray,
                   w: np.ndarray, omega: float = 0.0) -> np.ndarray:
    """(W, 3, 3): the tip's response to a correction ``v`` of the task reference.

    The correction enters as ``dq = J^+ v`` with its static pressures fed
    forward (the loop's closed-loop ``q_d -> q`` of :func:`loop_models`:
    linearised K + G feedforward, PD feedback, regulators, Padé delays) and
    is seen at the tip through ``J``.

    ``omega`` [rad/s]: the azimuth frame's rate (the reference sweeping round
    the base axis).  The outer loop lives in that frame and feeds forward the
    corrected reference's dynamics for a correction at rest in it, so what it
    meets at its frequency ``w`` is the robot at ``w + omega`` relative to the
    robot at ``omega``: ``T(j(w + omega)) T(j omega)^-1`` (``w < 0`` is another
    branch: in the rotating frame radial and tangential are one complex signal).
    """
    T = loop_models(op, lm, kp, kv, per_segment=False).closed_loop
    Tw = np.moveaxis(np.asarray(T(1j * (w + omega))), -1, 0)  # (W, n, n)
    if omega:
        Tw = Tw @ np.linalg.inv(np.asarray(T(1j * omega)))[None]
    Jp = np.linalg.pinv(J)
    return J[None] @ Tw @ Jp[None]


def task_space_loop(op, lm: LoopModel, kp, kv, J, w, ki: float, kt: float,
                    camera_delay: float) -> np.ndarray:
    """(W, 3): the outer loop broken at each task axis, others open (exact camera delay)."""
    Mw = task_space_frf(op, lm, kp, kv, J, w)
    C = kt + ki / (1j * w)
    diag = np.stack([Mw[:, i, i] for i in range(3)], axis=1)
    return (C * np.exp(-1j * w * camera_delay))[:, None] * diag


def design_task_space(ops, lm: LoopModel, kp, kv, jacobians, camera_latency: float,
                      frame_rate: float, spec: Spec | None = None, kt: float = 0.0,
                      ki_grid=None, azimuth_rates=None) -> TaskSpaceDesign:
    """The largest integral gain of the outer loop meeting the phase and gain margins everywhere.

    The loop (:func:`task_space_loop`) includes the camera's latency and the
    hold of its frames (half a frame period) as an exact delay, and the
    inner joint loop with gains ``kp, kv`` closed; it is checked at every
    operating point and task axis with the tip Jacobian of that point
    (``jacobians``, dp/dq).  Returned with its worst margins, crossover and
    the camera-noise gain: the RMS of the complementary sensitivity
    ``|L / (1 + L)|`` over the camera's Nyquist band ``[0, pi fps]`` (white
    noise on the frames), so the tip's noise is about ``noise_gain x`` the
    camera's noise.  ``ki = 0`` when no gain on the grid meets the margins.
    ``azimuth_rates`` [rad/s, one per operating point]: the reference's rate
    round the base axis (:func:`task_space_frf`, :func:`azimuth_rates`); both
    branches ``w > 0`` and ``w < 0`` of the loop in the rotating frame are
    checked (without them the design allowed a gain that rang at about the
    path's own rate in co-simulation, measured on E1).
    """
    spec = spec or Spec()
    w = np.logspace(-2, math.log10(math.pi * frame_rate), 400)
    delay = camera_latency + 0.5 / frame_rate
    grid = np.logspace(-2, 1.5, 36) if ki_grid is None else np.asarray(ki_grid, float)
    best = None
    scanned = []
    # the plant's part of the loop does not depend on the gains: once per operating point
    rates = [0.0] * len(ops) if azimuth_rates is None else list(azimuth_rates)
    plant = []
    for op, J, om in zip(ops, jacobians, rates):
        for sign in ((1.0, -1.0) if om else (1.0,)):
            Mw = task_space_frf(op, lm, kp, kv, J, sign * w, om)
            P = np.stack([Mw[:, i, i] for i in range(3)], axis=1) \
                * np.exp(-1j * sign * w * delay)[:, None]
            # the negative branch conjugated: C(-jw) = conj(C(jw)), the same arithmetic on w > 0
            plant.append(P if sign > 0 else np.conj(P))
    for ki in grid:
        pm, gm, wc, ng = math.inf, math.inf, 0.0, 0.0
        for P in plant:
            L = (kt + float(ki) / (1j * w))[:, None] * P
            for i in range(3):
                if np.max(np.abs(L[:, i])) < 1e-9:  # an axis the robot cannot move (planar y)
                    continue
                m = siso_margins(L[:, i], w)
                pm, gm, wc = min(pm, m["pm_deg"]), min(gm, m["gm_db"]), max(wc, m["wgc"])
                T2 = np.abs(L[:, i] / (1 + L[:, i])) ** 2
                ng = max(ng, float(np.sqrt(np.trapezoid(T2, w) / w[-1])))
        ok = pm >= spec.pm_min_deg and gm >= spec.gm_min_db
        scanned.append({"ki": float(ki), "pm_deg": pm, "gm_db": gm, "crossover": wc,
                        "noise_gain": ng, "meets": bool(ok)})
        if ok:
            best = scanned[-1]
    if best is None:
        return TaskSpaceDesign(0.0, kt, math.inf, math.inf, 0.0, 0.0, scanned)
    return TaskSpaceDesign(best["ki"], kt, best["pm_deg"], best["gm_db"], best["crossover"],
                           best["noise_gain"], scanned)


def azimuth_rates(sc, ops, dt: float = 1e-3) -> list[float]:
    """The desired tip's rate round the base axis [rad/s] at each operating point's time
    (0 within 1 mm of the axis, where the azimuth frame fades out)."""
    out = []
    for op in ops:
        P = sc.targets_at(np.array([op.t - dt, op.t + dt]))
        a = np.arctan2(P[:, 1], P[:, 0])
        near = np.hypot(P[:, 0], P[:, 1]).min() < 1e-3
        out.append(0.0 if near else float(np.angle(np.exp(1j * (a[1] - a[0])))) / (2 * dt))
    return out


def tip_jacobians(robot, ops, model: str = "polygon") -> list[np.ndarray]:
    """The IK's tip Jacobian dp/dq (3, n) at each operating point (as the outer loop uses it)."""
    from softpcc.model.kinematics import kinematics

    L0 = np.repeat([s.L0 for s in robot.segments], robot.n_ik)
    kin = kinematics(robot, model)
    return [kin.tip_jacobian(L0 * op.q0) * L0[None, :] for op in ops]
