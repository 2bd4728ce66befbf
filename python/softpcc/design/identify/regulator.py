"""The regulator model the identification fits, and its response (:func:`regulator_response`).

The regulator samples its command at ``fs``, limits the rate of its set
point, delays it and passes it through a first-order lag; on its sample grid
``dt = 1/fs`` the lag obeys ``p[i+1] = a p[i] + c1 v[i-m-1] + c2 v[i-m]``
(:mod:`softpcc.design.identify`).  :func:`softpcc.design.identify.fit.fit_regulator`
fits ``(d, tau)`` with it; :func:`softpcc.design.identify.data.read_log` models the
delivered pressures of a log without them with it.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np

from softpcc.errors import SoftPCCError


def _lag_coefficients() -> ca.Function:
    """One regulator sample ``1/fs`` of the lag: ``p+ = a p + c1 v_old + c2 v_new`` and d/d(d, tau)."""
    d, tau, dt, m = ca.SX.sym("d"), ca.SX.sym("tau"), ca.SX.sym("dt"), ca.SX.sym("m")
    delta = d - m * dt  # m = floor(d/dt) is given: its derivative is zero
    a = ca.exp(-dt / tau)
    c2 = 1 - ca.exp(-(dt - delta) / tau)
    c = ca.vertcat(a, 1 - a - c2, c2)
    th = ca.vertcat(d, tau)
    return ca.Function("lag", [th, dt, m], [c, ca.jacobian(c, th)])


def rate_limited(u: np.ndarray, sub: int, rate: float, fs: float) -> np.ndarray:
    """The command on the regulator's sample grid (``sub`` samples per row), rate-limited.

    The regulator limits the rate of its delayed set point; a delay and a
    rate limiter on the same sample grid commute, so the limited command is
    computed once, before the delay (which is what is estimated).
    """
    v = np.repeat(u, sub, axis=0)
    dmax = rate / fs
    out = np.empty_like(v)
    r = v[0].copy()
    for i in range(len(v)):
        r += np.clip(v[i] - r, -dmax, dmax)
        out[i] = r
    return out


def regulator_response(U: np.ndarray, h: float, delay: float, tau: float,
                       sample_rate: float = 1000.0, rate_limit: float = 2e6) -> np.ndarray:
    """Delivered pressures (K, m) of the regulator model :func:`fit_regulator` fits, for commands ``U``.

    ``delay`` is the model's delay (the scenario's ``[regulator] delay`` plus
    one regulator sample, as :func:`fit_regulator` estimates it); the robot
    starts settled on the first command.  The recursion is the fit's own.
    """
    sub = int(round(h * sample_rate))
    if sub < 1 or abs(sub - h * sample_rate) > 1e-6:
        raise SoftPCCError(f"the record's step {h!r} s is not a multiple of the regulator's "
                           f"sample period 1/{sample_rate:g} s")
    dt = 1.0 / sample_rate
    V = rate_limited(np.asarray(U, float), sub, rate_limit, sample_rate)
    m = math.floor(delay / dt + 1e-9)
    c, _ = _lag_coefficients()(np.array([delay, tau]), dt, m)
    a, c1, c2 = np.asarray(c).ravel()
    Vp = np.vstack([np.repeat(V[:1], m + 1, axis=0), V])  # before the record: the first command
    p = np.empty_like(V)
    p[0] = V[0]
    for i in range(len(V) - 1):
        p[i + 1] = a * p[i] + c1 * Vp[i] + c2 * Vp[i + 1]
    return p[::sub]
