"""The learning law of iterative learning and repetitive control (used by the loop and by ``learn``).

Q-filtered, phase-lead learning in the bellow pressures::

    du_{j+1}(t) = Q[ du_j(t) + gamma (L(t) e_j(t + lead) + L_d e_j'(t + lead)) ]

``e = q_d - q_hat`` is the controller's error in the dynamic state (the
estimate: what a controller on the hardware has), ``L(t) = H^+ (dK/dq +
dG/dq)(q_d(t))`` the pressures that hold a unit change of ``q`` statically
and ``L_d = H^+ R`` those that drive it against the damping (together the
model's inverse below its inertial modes: the slow bending mode of a soft
segment, ``tau ~ R/K ~ 0.4 s``, lies right in the band of the paper's
references; per segment as the controller allocates),
``lead`` the loop's dead time in steps (regulator delay, lag, estimator)
and ``Q`` a zero-phase low-pass (Butterworth applied forwards and
backwards, ``|Q|^2 = 1/(1 + (f/f_c)^(2 order))``) that stops learning above
``f_c``, where the model error and the noise would make the update grow.
:func:`softpcc.design.learn.design_learning` picks ``gamma, lead, f_c`` on
the linearised loop so that ``|Q| sigma_max(I - gamma e^{j w lead} G L) < 1``
at every frequency for every model of the mismatch set (robust monotonic
convergence of the error's spectrum).

Repetitive control (:class:`Repetitive`) is the same law applied within one
run, a trial being one period of a periodic reference: at each period
boundary the correction of the next period is updated from the error of
the period just ended (circularly: a periodic signal), with ``Q`` applied in
the frequency domain.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class LearningLaw:
    """Gain ``gamma`` (0, 1], lead [steps], Q cut-off [Hz] and order, control period [s]."""

    gain: float
    lead: int
    cutoff_hz: float
    h: float
    order: int = 2

    def q_gain(self, f: np.ndarray) -> np.ndarray:
        """|Q| at frequencies ``f`` [Hz] (forward-backward Butterworth)."""
        return 1.0 / (1.0 + (np.asarray(f, float) / self.cutoff_hz) ** (2 * self.order))


def q_filter(x: np.ndarray, law: LearningLaw, periodic: bool = False) -> np.ndarray:
    """Zero-phase low-pass of the rows of ``x`` (time along axis 0)."""
    if periodic:
        X = np.fft.rfft(x, axis=0)
        f = np.fft.rfftfreq(x.shape[0], law.h)
        return np.fft.irfft(X * law.q_gain(f)[:, None], n=x.shape[0], axis=0)
    from scipy.signal import butter, filtfilt

    wn = min(law.cutoff_hz * 2.0 * law.h, 0.99)
    b, a = butter(law.order, wn)
    pad = min(3 * max(len(a), len(b)), x.shape[0] - 1)
    return filtfilt(b, a, x, axis=0, padlen=pad)


def shifted(e: np.ndarray, lead: int, periodic: bool = False) -> np.ndarray:
    """``e(t + lead)``: rows moved ``lead`` earlier (wrapped, periodic).

    Past the end of a trial the error is unknown; it counts as zero there
    (nothing is learnt from it): holding the last value instead learns a
    ramp that grows from trial to trial in the last ``lead`` of the run.
    """
    if lead <= 0:
        return e
    if periodic:
        return np.roll(e, -lead, axis=0)
    return np.vstack([e[lead:], np.zeros((min(lead, len(e)), e.shape[1]))])[:len(e)]


def update(du: np.ndarray, e: np.ndarray, L, law: LearningLaw,
           periodic: bool = False) -> np.ndarray:
    """One learning step (module docstring).

    Parameters
    ----------
    du : (K, nu) correction of the trial just run [Pa]
    e : (K, n) its error ``q_d - q_hat``
    L : tuple ``(L, L_d)``: (K, nu, n) static inverse along the reference
        [Pa per unit q] and (nu, n) damping inverse [Pa per unit q/s]
        (:func:`inverse_model`)
    """
    Ls, Ld = L
    es = shifted(e, law.lead, periodic)
    if periodic:
        de = (np.roll(es, -1, axis=0) - np.roll(es, 1, axis=0)) / (2 * law.h)
    else:
        de = np.gradient(es, law.h, axis=0)
    corr = np.einsum("kij,kj->ki", Ls, es) + de @ Ld.T
    return q_filter(du + law.gain * corr, law, periodic)


class Repetitive:
    """Repetitive control: the learning law across the periods of one run.

    Parameters
    ----------
    period : int
        Steps per period of the reference.
    start : int
        First step from which the reference is periodic (after the lead-in).
    L : tuple
        ``(L, L_d)`` of :func:`inverse_model` along the reference.
    law : LearningLaw
    n : int
        Number of dynamic states.
    """

    def __init__(self, period: int, start: int, L: np.ndarray, law: LearningLaw, n: int):
        self.period, self.start, self.L, self.law, self.n = int(period), int(start), L, law, n
        self.du = np.zeros((self.period, L[0].shape[1]))
        self.base = None
        self.next = self.start + self.period
        self.updates = 0

    def __call__(self, k: int, q_hat: np.ndarray, ref_rows: np.ndarray) -> int:
        """At step ``k`` (a period boundary): update the next period's feedforward; returns the next boundary.

        ``q_hat`` are the recorded estimates (K, n) up to ``k``; ``ref_rows``
        the loop's reference rows, whose feedforward part is overwritten
        for the coming period.
        """
        n, P = self.n, self.period
        if self.base is None:
            self.base = ref_rows[:, 2 * n:].copy()
        e = ref_rows[k - P:k, :n] - q_hat[k - P:k]
        self.du = update(self.du, e, (self.L[0][k - P:k], self.L[1]), self.law, periodic=True)
        hi = min(k + P, len(ref_rows))
        ref_rows[k:hi, 2 * n:] = self.base[k:hi] + self.du[:hi - k]
        self.updates += 1
        self.next = k + P
        return self.next


def inverse_model(robot, dyn, q_ref: np.ndarray, p=None) -> tuple[np.ndarray, np.ndarray]:
    """``L(t) = H^+ (dK/dq + dG/dq)(q_ref(t))`` along a reference (K, nu, n), and ``L_d = H^+ R``.

    ``H^+`` per segment, as the controller allocates
    (:func:`softpcc.loop.control.control_function`).
    """
    import casadi as ca

    p = dyn.p0 if p is None else np.asarray(p, float)
    q = ca.SX.sym("q", dyn.n)
    kg = dyn.K(q, p) + dyn.G(q, p)
    f = ca.Function("dKG", [q], [ca.vec(ca.jacobian(kg, q))]).map(len(q_ref))
    Kq = np.asarray(f(np.asarray(q_ref, float).T)).T.reshape(len(q_ref), dyn.n, dyn.n, order="F")
    H = dyn.input_matrix(p)
    N, k = robot.n_segments, robot.n_ik
    Hp = np.zeros((dyn.nu, dyn.n))
    for i in range(N):
        Hp[3 * i:3 * i + 3, k * i:k * i + k] = np.linalg.pinv(H[k * i:k * i + k, 3 * i:3 * i + 3])
    R = np.asarray(ca.Function("R", [dyn.sym.qd, dyn.sym.p],
                               [ca.jacobian(dyn.sym.D, dyn.sym.qd)])(np.zeros(dyn.n), p))
    return np.einsum("ij,kjl->kil", Hp, Kq), Hp @ R
