"""Controller gain tuning on models linearised from the one dynamic model (python-control).

The loop (REFERENCE §5-7, :mod:`softpcc.control`) linearised about an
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

import json
import math
import re
from dataclasses import asdict, dataclass, field
from pathlib import Path

import control as ct
import numpy as np

from .errors import SoftPCCError
from .scenario import TuningSpec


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
    """A :class:`LoopModel` from a :class:`softpcc.cosim.LoopConfig`."""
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
    """Linearise the one dynamic model (:mod:`softpcc.dynamics`) at given configurations."""
    import casadi as ca

    from .dynamics import dynamics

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
    from .cosim import build_reference, loop_config
    from .ik import IKOptions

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


# ---------------------------------------------------------------------------
# design
# ---------------------------------------------------------------------------
def _channel(op: OperatingPoint, i: int):
    """State i's loop with the other loops open: commanded acceleration a_i -> x (A, b)."""
    Ba = op.B @ op.Hpinv() @ op.M
    return op.A, Ba[:, i]


def _F(lm: LoopModel) -> ct.TransferFunction:
    """Regulator lag and all loop delays (Padé) in one SISO transfer function."""
    return regulator_model(lm) * delay_model(lm.estimator_delay, lm.pade_order)


def place_pd(op: OperatingPoint, i: int, lm: LoopModel, s_star: complex) -> tuple[float, float]:
    """Exact fixed-structure placement of ``s*`` (and its conjugate) for state i.

    ``1 + (kp + kv s) F(s) G_ii(s) = 0`` at ``s = s*`` with ``G_ii`` the
    coupled plant's response of ``q_i`` to the commanded acceleration
    ``a_i`` (other loops open) and ``F`` the lag and Padé delays: two real
    equations, linear in ``(kp, kv)``.
    """
    A, b = _channel(op, i)
    x = np.linalg.solve(s_star * np.eye(A.shape[0]) - A, b)
    Gi = x[i] * complex(_F(lm)(s_star))
    z = -1.0 / Gi
    kv = z.imag / s_star.imag
    kp = z.real - kv * s_star.real
    return float(kp), float(kv)


def augmented_channel(op: OperatingPoint, i: int, lm: LoopModel):
    """Delay-augmented state-space of state i's channel: states (q, qd, lag+Padé), input a_i."""
    A, b = _channel(op, i)
    Fs = ct.ss(_F(lm))
    Af, Bf, Cf, Df = (np.asarray(v, float) for v in (Fs.A, Fs.B, Fs.C, Fs.D))
    nx, nf = A.shape[0], Af.shape[0]
    Aa = np.zeros((nx + nf, nx + nf))
    Aa[:nx, :nx] = A
    Aa[:nx, nx:] = np.outer(b, Cf.ravel())
    Aa[nx:, nx:] = Af
    Ba = np.concatenate([b * float(Df.ravel()[0]), Bf.ravel()])[:, None]
    return ct.ss(Aa, Ba, np.eye(nx + nf), np.zeros((nx + nf, 1)))


def lqr_pd(op: OperatingPoint, i: int, lm: LoopModel, weight: float, w0: float = 1.0) -> tuple[float, float]:
    """LQR on state i's delay-augmented channel, projected onto (kp_i, kv_i).

    ``Q`` weights ``q_i`` by ``weight^2`` and ``qd_i`` by ``(weight / w0)^2 / 100``
    (the other states by 1e-9), ``R = 1``; the full-state gain is projected by
    keeping its ``q_i`` and ``qd_i`` entries.
    """
    sys_i = augmented_channel(op, i, lm)
    m = sys_i.A.shape[0]
    n = op.n
    Q = 1e-9 * np.eye(m)
    Q[i, i] = weight ** 2
    Q[n + i, n + i] = (weight / w0) ** 2 * 1e-2
    K, _, _ = ct.lqr(sys_i, Q, np.eye(1))
    K = np.asarray(K).ravel()
    return float(K[i]), float(K[n + i])


@dataclass
class Design:
    method: str
    kp: np.ndarray
    kv: np.ndarray
    parameter: float
    parameter_name: str
    analysis: dict
    history: list = field(default_factory=list)


def design(ops, lm: LoopModel, spec: Spec | None = None, method: str = "pole",
           nominal: int | None = None, iters: int = 6, n_scan: int = 12) -> Design:
    """Diagonal kp, kv meeting ``spec`` at every operating point (module docstring)."""
    spec = spec or Spec()
    if method not in ("pole", "lqr"):
        raise SoftPCCError(f"design method {method!r} unknown; allowed: pole, lqr")
    bw_max = spec.bandwidth_max if spec.bandwidth_max is not None else 1.0 / (4.0 * lm.delay)
    op0 = ops[len(ops) // 2 if nominal is None else nominal]
    zd = spec.zeta_design

    def gains(par):
        kp, kv = np.zeros(op0.n), np.zeros(op0.n)
        for i in range(op0.n):
            if method == "pole":
                s = par * complex(-zd, math.sqrt(1 - zd * zd))
                kp[i], kv[i] = place_pd(op0, i, lm, s)
            else:
                kp[i], kv[i] = lqr_pd(op0, i, lm, par, w0=bw_max)
        return np.maximum(kp, 0.0), np.maximum(kv, 0.0)

    hist = []

    def ok(par):
        kp, kv = gains(par)
        an = analyse(ops, lm, kp, kv, spec)
        hist.append({"parameter": par, "kp": kp.tolist(), "kv": kv.tolist(),
                     "meets_spec": an["meets_spec"], "worst": _jsonable(an["worst"])})
        return an["meets_spec"], an, kp, kv

    if method == "pole":
        lo, hi, name = 0.05 * bw_max, 20.0 * bw_max, "wn_rad_s"
    else:
        lo, hi, name = 1e-2, 1e5, "q_weight"

    def slack(an):  # the smallest normalised margin to the spec (>= 0: met)
        w = an["worst"]
        return min(w["zeta_min"] - spec.zeta_min,
                   (min(w["pm_deg"], w["pm_state_deg"], 180.0) - spec.pm_min_deg) / 90.0,
                   (min(w["gm_db"], w["gm_state_db"], 60.0) - spec.gm_min_db) / 20.0,
                   (bw_max - w["bandwidth"]) / bw_max,
                   -w["max_real_pole"] if not w["stable"] else 1.0)

    grid = np.geomspace(lo, hi, n_scan)
    scan = [(par, ok(par)) for par in grid]
    passing = [i for i, (_, r) in enumerate(scan) if r[0]]
    if passing:
        # the passing design with the largest worst-case bandwidth (ties: the larger parameter)
        i = max(passing, key=lambda j: (round(scan[j][1][1]["worst"]["bandwidth"], 6), j))
        best = scan[i]
        if i + 1 < len(grid) and scan[i + 1][1][0]:
            iters = 0
        a, b = math.log(grid[i]), math.log(grid[min(i + 1, len(grid) - 1)])
        for _ in range(iters if i + 1 < len(grid) else 0):
            mid = 0.5 * (a + b)
            res = ok(math.exp(mid))
            if res[0]:
                a, best = mid, (math.exp(mid), res)
            else:
                b = mid
    else:  # nothing meets the spec: the design closest to it, reported as failing
        best = max(scan, key=lambda pr: slack(pr[1][1]))
    par, (_, an, kp, kv) = best
    return Design(method, kp, kv, par, name, an, hist)


# ---------------------------------------------------------------------------
# performance design: minimal predicted tracking error under mismatch and noise
# ---------------------------------------------------------------------------
MISMATCH_NAMES = ("mass", "a1", "a4")
"""Per-segment plant parameters a mismatch case scales (mass, strain and bending stiffness)."""


def mismatch_parameters(robot, scale: float = 0.2, names=MISMATCH_NAMES) -> dict:
    """Plant-FMU overrides ``{"seg<i>.<name>": (1 + scale) * nominal}`` for every segment."""
    from .dynamics import dynamics, param_vars

    dyn = dynamics(robot)
    p = dict(zip([v.name for v in param_vars(robot)], np.asarray(dyn.p0, float)))
    return {k: float((1.0 + scale) * v) for k, v in p.items()
            if k.startswith("seg") and k.split(".", 1)[1] in names}


def _param_vector(robot, overrides: dict) -> np.ndarray:
    from .dynamics import dynamics, param_vars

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
    a :class:`softpcc.cosim.CosimResult` of the nominal plant with zero
    feedback (run here if None).
    """
    import dataclasses

    from .control import feedforward_function
    from .cosim import build_reference, run_scenario
    from .dynamics import dynamics
    from .ik import IKOptions
    from .kinematics import kinematics

    robot = sc.robot()
    dyn = dynamics(robot)
    n = dyn.n
    if cases is None:
        cases = [("nominal", 1.0, {}), ("+20%", 1.0, mismatch_parameters(robot, 0.2)),
                 ("-20%", 1.0, mismatch_parameters(robot, -0.2))]
    if calibration is None:
        c0 = dataclasses.replace(cfg.controller, kp=np.zeros(n), kv=np.zeros(n))
        calibration = run_scenario(sc, cfg=dataclasses.replace(cfg, controller=c0, plant_parameters={}))
    names = [k[2:] for k in calibration.signals if k.startswith("q.")]
    q_true = np.stack([calibration.signals["q." + s] for s in names], axis=1)
    Kc = q_true.shape[0]
    h = cfg.step
    qh, qdh = replay_estimator(robot, cfg, calibration)
    if qh is None:  # the loop fed the true state: no estimation error
        qh, qdh = q_true, np.gradient(q_true, h, axis=0)
    nq = qh - q_true
    nr = qdh - np.stack([calibration.signals["qd." + s] for s in
                         [k[3:] for k in calibration.signals if k.startswith("qd.")]], axis=1)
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

    Same filter (:func:`softpcc.estimation.filter_function`), inputs and
    sample-arrival rule as :func:`softpcc.cosim.simulate`; (None, None) for
    ``estimator = "true"``.
    """
    from .estimation import filter_function, filter_inputs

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
    cam = np.stack([v for k, v in res.signals.items() if k.startswith("cam.seg")], axis=1)
    vis = np.stack([v for k, v in res.signals.items() if k.startswith("cam.visible")], axis=1)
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
    for name in (scalings if scaling == "both" else [scaling]):
        current["s"] = name
        for s0 in starts:
            r = minimize(cost, s0, method="Nelder-Mead",
                         options={"maxiter": maxiter, "xatol": 1e-2, "fatol": 1e-4, "initial_simplex": None})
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


# ---------------------------------------------------------------------------
# the scenario-level entry point
# ---------------------------------------------------------------------------
@dataclass
class TuneResult:
    """Result of :func:`tune_scenario`."""

    kp: np.ndarray
    kv: np.ndarray
    paper: dict
    tuned: dict
    summary: dict
    files: list
    error: str | None = None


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
    from .results import atomic_write_text

    atomic_write_text(dst, "".join(out))


def _figures(ops, lm, gains: dict, out: Path) -> list:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .results import save_figure

    files = []
    op = ops[len(ops) // 2]
    w = _freq_grid(lm, 600)
    fig, axes = plt.subplots(2, len(gains), figsize=(6 * len(gains), 6), squeeze=False, sharex=True)
    for j, (label, (kp, kv)) in enumerate(gains.items()):
        _, L_st = loop_frf(op, lm, kp, kv, w)
        La = _loop_at_a_time(L_st)
        for i in range(op.n):
            axes[0, j].semilogx(w, 20 * np.log10(np.abs(La[:, i]) + 1e-300), label=f"state {i + 1}")
            axes[1, j].semilogx(w, np.degrees(np.unwrap(np.angle(La[:, i]))))
        axes[0, j].axhline(0, color="k", lw=0.5)
        axes[1, j].axhline(-180, color="k", lw=0.5)
        axes[0, j].set_title(f"{label}: loop at a time (per state), exact delays")
        axes[0, j].set_ylabel("|L| [dB]")
        axes[1, j].set_ylabel("phase [deg]")
        axes[1, j].set_xlabel("w [rad/s]")
        axes[0, j].legend(fontsize=7)
        axes[0, j].set_ylim(-80, 40)
    fig.tight_layout()
    save_figure(fig, out / "bode.png", dpi=110)
    files.append("bode.png")
    fig, axes = plt.subplots(1, len(gains), figsize=(6 * len(gains), 4), squeeze=False, sharey=True)
    for j, (label, (kp, kv)) in enumerate(gains.items()):
        for op_k in ops:
            T = loop_models(op_k, lm, kp, kv, per_segment=False).closed_loop
            t = np.linspace(0, 3.0, 600)
            try:
                resp = ct.step_response(T, t)
                y = np.asarray(resp.outputs)  # (n_out, n_in, t)
                for i in range(op.n):
                    axes[0, j].plot(t, y[i, i], lw=0.8, color=f"C{i}")
            except Exception:  # pragma: no cover - plotting must not stop a design
                pass
        axes[0, j].axhline(1, color="k", lw=0.5)
        axes[0, j].set_title(f"{label}: step of q_d,i -> q_i (all operating points)")
        axes[0, j].set_xlabel("t [s]")
        axes[0, j].set_ylim(-0.5, 2.0)
    fig.tight_layout()
    save_figure(fig, out / "step.png", dpi=110)
    files.append("step.png")
    return files


def _table(rows: dict) -> str:
    keys = ["stable", "zeta_min", "pm_deg", "gm_db", "pm_state_deg", "disk_alpha", "disk_pm_deg",
            "bandwidth", "peak_S", "rms_error_m", "rms_mismatch_m", "rms_mismatch_minus_m"]
    head = f"{'metric':<22}" + "".join(f"{k:>16}" for k in rows)
    lines = [head, "-" * len(head)]
    for key in keys:
        cells = []
        for r in rows.values():
            v = r.get(key, "")
            cells.append(f"{v:>16.4g}" if isinstance(v, float) else f"{str(v):>16}")
        lines.append(f"{key:<22}" + "".join(cells))
    return "\n".join(lines)


def _cosim_summary(sc, cfg, kp, kv, plant_parameters=None) -> dict:
    """Co-simulate ``sc`` with gains ``kp, kv`` (on a plant with ``plant_parameters`` overrides)."""
    import dataclasses

    from .cosim import run_scenario

    c = dataclasses.replace(cfg, controller=dataclasses.replace(
        cfg.controller, kp=np.asarray(kp, float), kv=np.asarray(kv, float)),
        plant_parameters=dict(plant_parameters or {}))
    s = run_scenario(sc, cfg=c).summary
    return {k: s[k] for k in ("rms_error_m", "max_error_m", "failed", "saturated_fraction")}


REFINE_STEPS = (0.0, 0.25, 0.5, 0.75, 1.0)
"""Fractions of the way from the scenario's gains to the designed ones tried by :func:`refine_in_cosim`."""


def refine_in_cosim(sc, cfg, given, designed, cases, ops_list, lm: LoopModel, spec: Spec,
                    steps=REFINE_STEPS) -> dict:
    """Pick, by co-simulation, how far to go from the given gains towards the designed ones.

    The linear design predicts the tracking error; the FMUs in closed loop
    measure it.  Candidates ``g(s) = g_given + s (g_designed - g_given)``
    for ``s`` in ``steps`` are kept when the loop is stable with a disk
    margin of at least ``min(spec.disk_alpha_min, alpha(s = 1))`` on every
    plant of ``ops_list`` (model and mismatched); each is co-simulated on
    every plant of ``cases`` (``(label, weight, plant_parameters)``), and the
    one with the smallest weighted RMS of the RMS tip errors wins (a failed
    run counts as infinite).

    Returns
    -------
    dict
        ``steps``, ``cost_m`` (None where a candidate was not robust
        enough), ``rms_m`` (per case), ``chosen`` (the winning ``s``) and
        its ``kp``, ``kv``.
    """
    (kp0, kv0), (kp1, kv1) = [(np.asarray(a, float), np.asarray(b, float)) for a, b in (given, designed)]

    def alpha(kp, kv):
        worst = [analyse(o, lm, kp, kv, spec)["worst"] for o in ops_list]
        return min(w["disk_alpha"] if w["stable"] else -math.inf for w in worst)

    floor = min(spec.disk_alpha_min, alpha(kp1, kv1))
    costs, rms = [], []
    for s_ in steps:
        kp, kv = kp0 + s_ * (kp1 - kp0), kv0 + s_ * (kv1 - kv0)
        if s_ != 1.0 and not alpha(kp, kv) >= floor:
            costs.append(None)
            rms.append(None)
            continue
        per = {}
        for label, _w, pars in cases:
            r = _cosim_summary(sc, cfg, kp, kv, pars)
            per[label] = math.inf if r["failed"] else r["rms_error_m"]
        wsum = sum(w for _, w, _ in cases)
        costs.append(math.sqrt(sum(w * per[lb] ** 2 for lb, w, _ in cases) / wsum))
        rms.append(per)
    best = min((c, -s_) for c, s_ in zip(costs, steps) if c is not None)
    s_best = -best[1]
    return {"steps": list(steps), "cost_m": costs, "rms_m": rms, "chosen": s_best,
            "kp": (kp0 + s_best * (kp1 - kp0)).tolist(), "kv": (kv0 + s_best * (kv1 - kv0)).tolist()}


def _margins(worst: dict) -> dict:
    return {k: worst[k] for k in ("disk_alpha", "disk_gm_db", "disk_pm_deg", "gm_db", "pm_deg",
                                  "gm_state_db", "pm_state_deg", "zeta_min", "bandwidth", "stable")}


def tune_scenario(scenario, out_dir, spec: Spec | None = None, method: str | None = None,
                  n_points: int | None = None, pade_order: int | None = None,
                  estimator_delay: float | None = None, cosim: bool | None = None,
                  cosim_duration: float | None = None, quiet: bool = False,
                  mismatch: float | None = None, design_duration: float | None = None,
                  maxiter: int = 40, refine: bool | None = None) -> TuneResult:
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
    smallest co-simulated error over the design plants is returned -- the
    scenario's own gains if nothing on that line does better.

    Writes into ``out_dir``: ``gains.json`` (paper vs tuned gains, the
    specification table, worst-case margins on the nominal and the
    mismatched plant, damping, bandwidth, and the co-simulated RMS tracking
    errors on the nominal plant and on the plants with mass, a1, a4 of every
    segment scaled by ``1 + mismatch`` ("mismatched") and ``1 - mismatch``
    ("mismatched_minus") when ``cosim``), ``bode.png``,
    ``step.png`` and ``tuned.toml`` (the scenario with the tuned gains);
    with ``refine``, ``gains.json`` has the candidates' co-simulated errors
    under ``"refinement"``.  "paper" gains are the scenario's ``[controller]``
    gains.
    """
    from .cosim import loop_config
    from .scenario import load_scenario

    sc = scenario if hasattr(scenario, "robot") else load_scenario(scenario)
    if not sc.closed_loop:
        raise SoftPCCError(f"{sc.path}: tuning needs a closed-loop scenario (a duration)")
    ts = sc.tuning
    method = ts.method if method is None else method
    if method not in ("performance", "pole", "lqr"):
        raise SoftPCCError(f"design method {method!r} unknown; allowed: performance, pole, lqr")
    spec = spec or Spec(**{f: getattr(ts, f) for f in Spec.__dataclass_fields__})
    n_points = ts.points if n_points is None else n_points
    pade_order = ts.pade_order if pade_order is None else pade_order
    cosim = ts.cosim if cosim is None else cosim
    cosim_duration = ts.cosim_duration if cosim_duration is None else cosim_duration
    design_duration = ts.design_duration if design_duration is None else design_duration
    mismatch = ts.mismatch if mismatch is None else mismatch
    refine = ts.refine if refine is None else refine
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    cfg = loop_config(sc)
    lm = loop_model_of(cfg, pade_order, estimator_delay)
    ops = scenario_operating_points(sc, n_points, cfg)
    robot = sc.robot()
    kp0, kv0 = np.array(cfg.controller.kp, float), np.array(cfg.controller.kv, float)
    mis = mismatch_parameters(robot, mismatch) if mismatch else {}
    paper = analyse(ops, lm, kp0, kv0, spec)
    dd = design_duration or cosim_duration
    sc_d = sc.with_overrides({"duration": dd}) if dd else sc
    cfg_d = loop_config(sc_d)
    cases = [("nominal", 1.0, {})]
    if mismatch:
        cases += [(f"+{100 * mismatch:g}%", 1.0, mis),
                  (f"-{100 * mismatch:g}%", 1.0, mismatch_parameters(robot, -mismatch))]
    em = None
    if method == "performance":
        em = error_model(sc_d, cfg_d, ops, lm, cases=cases)
        des = design_performance(em, spec, robot=robot, maxiter=maxiter)
    else:
        des = design(ops, lm, spec, method)
    ops_mis = _mixed_points(ops, operating_points(robot, [op.q0 for op in ops],
                                                  p=_param_vector(robot, mis),
                                                  times=[op.t for op in ops])) if mis else None
    refinement = None
    if refine:
        refinement = refine_in_cosim(sc_d, cfg_d, (kp0, kv0), (des.kp, des.kv), cases,
                                     [ops] + ([ops_mis] if ops_mis is not None else []), lm, spec)
        if refinement["chosen"] != 1.0:
            import dataclasses

            an = analyse(ops, lm, refinement["kp"], refinement["kv"], spec)
            for key in ("zeta_plant", "zeta_required"):
                if key in des.analysis:
                    an[key] = des.analysis[key]
            if em is not None:
                an["predicted_rms_m"] = predict_errors(em, refinement["kp"], refinement["kv"])
            des = dataclasses.replace(des, kp=np.asarray(refinement["kp"], float),
                                      kv=np.asarray(refinement["kv"], float), analysis=an)
    tuned = des.analysis
    margins = {"paper": {"nominal": _margins(paper["worst"])},
               "tuned": {"nominal": _margins(tuned["worst"])}}
    if ops_mis is not None:
        margins["paper"]["mismatched"] = _margins(analyse(ops_mis, lm, kp0, kv0, spec)["worst"])
        margins["tuned"]["mismatched"] = _margins(analyse(ops_mis, lm, des.kp, des.kv, spec)["worst"])
    rows = {"paper": dict(paper["worst"]), "tuned": dict(tuned["worst"])}
    result = {
        "scenario": sc.name, "file": str(sc.path) if sc.path else None, "method": method,
        "design_parameter": {des.parameter_name: des.parameter},
        "spec": {**asdict(spec), "bandwidth_max": tuned["bandwidth_max"]},
        "loop_model": asdict(lm), "operating_points_t": [op.t for op in ops],
        "mismatch": {"scale": mismatch, "plant_parameters": mis},
        "paper": {"kp": kp0.tolist(), "kv": kv0.tolist(), "worst": paper["worst"],
                  "checks": paper["checks"], "meets_spec": paper["meets_spec"]},
        "tuned": {"kp": des.kp.tolist(), "kv": des.kv.tolist(), "worst": tuned["worst"],
                  "checks": tuned["checks"], "meets_spec": tuned["meets_spec"],
                  "per_point": [{k: v for k, v in p.items() if k != "poles"} for p in tuned["points"]]},
        "margins": margins,
    }
    if refinement is not None:
        result["refinement"] = {k: v for k, v in refinement.items() if k not in ("kp", "kv")}
    if method == "performance":
        for key in ("zeta_plant", "zeta_required", "meets_design_spec", "search_optimum"):
            result["tuned"][key] = tuned.get(key)
        result["tuned"]["predicted_rms_m"] = tuned.get("predicted_rms_m")
        result["tuned"]["predicted_rms_zero_feedback_m"] = tuned.get("predicted_rms_zero_feedback_m")
        result["paper"]["predicted_rms_m"] = predict_errors(em, kp0, kv0)
    files = []
    write_tuned_toml(sc.path, out / "tuned.toml", des.kp, des.kv)
    files.append("tuned.toml")
    if cosim:
        sc_c = sc.with_overrides({"duration": cosim_duration}) if cosim_duration else sc
        cfg_c = loop_config(sc_c)
        plants = {"nominal": {}}
        if mis:
            plants["mismatched"] = mis
            plants["mismatched_minus"] = mismatch_parameters(robot, -mismatch)
        cs = {"duration_s": sc_c.duration}
        for label, (kp, kv) in (("paper", (kp0, kv0)), ("tuned", (des.kp, des.kv))):
            cs[label] = {pl: _cosim_summary(sc_c, cfg_c, kp, kv, pp) for pl, pp in plants.items()}
        cs["improvement"] = {pl: 1.0 - cs["tuned"][pl]["rms_error_m"] / cs["paper"][pl]["rms_error_m"]
                             for pl in plants}
        result["cosim"] = cs
        for label in ("paper", "tuned"):
            rows[label]["rms_error_m"] = cs[label]["nominal"]["rms_error_m"]
            if mis:
                rows[label]["rms_mismatch_m"] = cs[label]["mismatched"]["rms_error_m"]
                rows[label]["rms_mismatch_minus_m"] = cs[label]["mismatched_minus"]["rms_error_m"]
    table = _table(rows)
    result["table"] = table.splitlines()
    files += _figures(ops, lm, {"paper": (kp0, kv0), "tuned": (des.kp, des.kv)}, out)
    from .results import atomic_write_text

    atomic_write_text(out / "gains.json", json.dumps(_jsonable(result), indent=2))
    files.append("gains.json")
    if not quiet:
        print(f"tuned gains ({method}): kp = {np.round(des.kp, 4).tolist()}, kv = {np.round(des.kv, 4).tolist()}")
        print(table)
    return TuneResult(des.kp, des.kv, result["paper"], result["tuned"],
                      {"rms_error_m": result.get("cosim", {}).get("tuned", {}).get("nominal", {}).get("rms_error_m"),
                       "rms_mismatch_m": result.get("cosim", {}).get("tuned", {}).get("mismatched", {}).get("rms_error_m")},
                      files)
