"""PD gain designs on the delay-augmented linear loop: pole placement and LQR (:func:`design`)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import control as ct
import numpy as np

from softpcc.errors import SoftPCCError
from softpcc.design.tuning.linear import (LoopModel, OperatingPoint, Spec, _jsonable, analyse,
                                          delay_model, regulator_model)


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
