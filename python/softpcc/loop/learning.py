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
With :attr:`LearningLaw.q_increment` the filter acts on the update only,
``du_{j+1} = du_j + Q[gamma (...)]`` (no error floor when a poor model needs a
large correction); the last ``lead`` rows of a trial's update, which act on
the robot only after it, hold the last learnt row (:func:`update`).
:func:`softpcc.design.learn.design_learning` picks ``gamma, lead, f_c`` on
the linearised loop so that ``|Q| sigma_max(I - gamma e^{j w lead} G L) < 1``
at every frequency for every model of the mismatch set (robust monotonic
convergence of the error's spectrum).

Repetitive control (:class:`Repetitive`) is the same law applied within one
run, a trial being one period of a periodic reference: at each period
boundary the correction of the next period is updated from the error of
the period just ended (circularly: a periodic signal), with ``Q`` applied in
the frequency domain.  Its error is, as for ``learn``, that of the camera
frames realigned to their capture times (:func:`camera_states`), over the
last period they cover: the loop's causal estimate lags a moving robot
(about 7 ms on E1, 0.30 1/m of bending, ten times its noise and 300 times
the true error), and learning from it drives the robot ahead of the
reference by that lag (0.8 mm on E1, the fault of the first design).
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
    q_increment: bool = False
    """Filter the update only (``du + Q[gamma L e]``), not the correction learnt so far:
    ``Q[du + ...]`` takes ``(1 - |Q|) du`` off the correction every trial, an error
    floor ``~ (1 - |Q|) du / (gamma L)`` that grows with the correction a poor model needs."""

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
    if periodic:
        es = shifted(e, law.lead, periodic)
        de = (np.roll(es, -1, axis=0) - np.roll(es, 1, axis=0)) / (2 * law.h)
        corr = np.einsum("kij,kj->ki", Ls, es) + de @ Ld.T
        return q_filter(du + law.gain * corr, law, periodic)
    if law.q_increment:
        step = _held_tail(np.zeros_like(du, dtype=float), e, Ls, Ld, law)
        return du + q_filter(step, law)
    return q_filter(_held_tail(du, e, Ls, Ld, law), law)


def _held_tail(du: np.ndarray, e: np.ndarray, Ls: np.ndarray, Ld: np.ndarray,
               law: LearningLaw) -> np.ndarray:
    """``du + gamma (L e(t + lead) + L_d e'(t + lead))`` before the Q filter, its last ``lead`` rows held.

    The rows within ``lead`` of a trial's end act on the robot only after the
    trial: nothing measured says what they should be.  They hold the last
    learnt row (a continuation without a step), and the error's rate is that
    of the measured error, shifted: a zero error past the end (or a rate taken
    across the step to it) is a step that the zero-phase Q filter spreads
    back over the last ~1 / f_c of the trial, where it is learnt wrongly
    every trial (the end of the trial was not learnt: on the rod the last
    0.1 s of E1 kept 1.2-1.5 mm RMS while the rest of the last turn was at
    0.2-0.3 mm).
    """
    K, lead = len(e), max(int(law.lead), 0)
    m = K - lead
    if m < 2:  # a trial shorter than the lead: nothing is learnt
        return du.copy()
    de = np.gradient(e, law.h, axis=0)
    corr = np.einsum("kij,kj->ki", Ls[:m], e[lead:]) + de[lead:] @ Ld.T
    out = du.astype(float, copy=True)
    out[:m] += law.gain * corr
    out[m:] = out[m - 1]
    return out


def camera_states(robot, t: np.ndarray, markers: np.ndarray, fps: float, latency: float,
                  h: float | None = None):
    """The camera frames' configurations at their capture times.

    Parameters
    ----------
    robot : Robot
    t : (K,) times of the recorded rows [s]
    markers : (K, 3 N) the camera's recorded marker outputs (held between frames)
    fps, latency : the camera's frame rate [Hz] and latency [s]
    h : float, optional
        The master's communication step [s]: a frame captured inside a step
        shows the robot at the step's start (the master holds the camera's
        inputs over a step), and that is the time given.

    Returns
    -------
    t_cap : (F,) times the delivered frames show [s]
    q : (F, n) each frame's configuration (:func:`softpcc.loop.estimation.reconstruct`)

    A frame arrives ``latency`` after its capture at ``j / fps``; its row is
    the first at which the markers change.  Between trials or periods the
    record is at hand, so the learning need not use the causal estimate,
    which lags a moving robot.
    """
    from softpcc.loop.estimation import reconstruct

    N = robot.n_segments
    M = np.asarray(markers, float)
    new = np.r_[True, np.any(M[1:] != M[:-1], axis=1)] & np.isfinite(M).all(axis=1)
    rows = np.flatnonzero(new)
    t_cap = np.floor((np.asarray(t, float)[rows] - latency) * fps + 1e-6) / fps
    keep = t_cap >= 0
    rows, t_cap = rows[keep], t_cap[keep]
    if h is not None:  # the step start before the capture instant
        t_cap = (np.ceil(t_cap / h - 1e-6) - 1.0) * h
    q = np.array([reconstruct(robot, M[r].reshape(N, 3))[0] for r in rows]).reshape(len(rows), -1)
    return t_cap, q


SIGNIFICANCE = 18.4
"""Wald statistic above which a harmonic of a period's measured error is learnt (chi-square, 1e-4 for a pair)."""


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
    camera : tuple, optional
        ``(robot, frame_rate [Hz], latency [s])``: learn from the camera
        frames realigned to their capture times (:func:`camera_states`, the
        default of the loop); without it from the loop's estimate.
    """

    def __init__(self, period: int, start: int, L: np.ndarray, law: LearningLaw, n: int,
                 camera: tuple | None = None):
        self.period, self.start, self.L, self.law, self.n = int(period), int(start), L, law, n
        self.camera = camera
        self.threshold = SIGNIFICANCE
        self.learnt = False
        self.du = np.zeros((self.period, L[0].shape[1]))
        self.base = None
        self.next = self.start + self.period
        self.updates = 0

    def __call__(self, k: int, q_hat: np.ndarray, ref_rows: np.ndarray,
                 cam: np.ndarray | None = None) -> int:
        """At step ``k`` (a period boundary): update the next period's feedforward; returns the next boundary.

        ``q_hat`` are the recorded estimates (K, n) up to ``k``, ``cam`` the
        recorded camera outputs (K, >= 3 N); ``ref_rows`` the loop's
        reference rows, whose feedforward part (the ``nu`` columns after ``q_d,
        qd_d``; the disturbance observer's previewed pose may follow) is
        overwritten for the coming period.
        """
        n, P = self.n, self.period
        ff = slice(2 * n, 2 * n + self.du.shape[1])
        if self.base is None:
            self.base = ref_rows[:, ff].copy()
        e = self.period_error(k, q_hat, ref_rows, cam)
        self.du = update(self.du, e, (self.phase_rows(self.L[0], k), self.L[1]), self.law,
                         periodic=True)
        hi = min(k + P, len(ref_rows))
        ref_rows[k:hi, ff] = self.base[k:hi] + self.du[:hi - k]
        self.updates += 1
        self.next = k + P
        return self.next

    def phase_rows(self, x: np.ndarray, k: int) -> np.ndarray:
        """The rows ``k - P .. k - 1`` of ``x``: one period, in phase order (phase 0 first)."""
        return x[k - self.period:k]

    def period_error(self, k: int, q_hat, ref_rows, cam) -> np.ndarray:
        """``q_d - q`` over one period in phase order, ``q`` measured (camera) or estimated.

        The camera has seen the robot up to the capture time of its last
        frame, a latency and up to a frame before ``k``: the frames of the
        last period it covers, each at its phase (the reference is periodic),
        give the error's harmonics (:func:`significant_harmonics`); only
        those the frames resolve above their noise are learnt.
        """
        n, P, h = self.n, self.period, self.law.h
        if self.camera is None or cam is None:
            return ref_rows[k - P:k, :n] - q_hat[k - P:k]
        robot, fps, lat = self.camera
        N = robot.n_segments
        lo = max(k - P - int(np.ceil((lat + 2.0 / fps) / h)), 0)
        t_cap, q = camera_states(robot, np.arange(lo, k) * h, cam[lo:k, :3 * N], fps, lat, h)
        T = P * h
        last = t_cap > t_cap[-1] - T + 1e-9 if len(t_cap) else t_cap > 0
        t_cap, q = t_cap[last], q[last]
        rows = np.rint(t_cap / h).astype(int)
        e = ref_rows[rows, :n] - q
        harmonics = int(np.floor(self.law.cutoff_hz * T + 1e-9))
        c = significant_harmonics((t_cap - (k - P) * h) / T, e, harmonics, self.threshold)
        self.learnt = c is not None and bool(np.any(c))
        if c is None:
            return np.zeros((P, n))
        return fourier_basis(np.arange(P) / P, harmonics) @ c


def fourier_basis(phase: np.ndarray, harmonics: int) -> np.ndarray:
    """Columns ``1, cos 2 pi m x, sin 2 pi m x`` (m = 1 .. harmonics) at phases ``x`` [periods]."""
    x = 2 * np.pi * np.asarray(phase, float)[:, None] * np.arange(1, harmonics + 1)[None]
    return np.hstack([np.ones((len(phase), 1)), np.cos(x), np.sin(x)])


def significant_harmonics(phase: np.ndarray, e: np.ndarray, harmonics: int,
                          threshold: float) -> np.ndarray | None:
    """The error's Fourier coefficients over one period, those within its noise set to zero.

    Least squares of the samples ``e`` (F, n) at ``phase`` [periods] on
    :func:`fourier_basis`; per state and harmonic (DC; the cos/sin pair)
    the coefficients count only when their Wald statistic ``c' C^-1 c``
    (``C`` their covariance, from the residual's variance) exceeds
    ``threshold`` (chi-square: 18.4 is the 1e-4 level for a pair).  The
    noise (the camera's, 0.2 mm a frame) is not repeatable: what it adds
    to one period's harmonics would be learnt and kept; a harmonic the
    data do not resolve is left as it is.  Returns (2 m + 1, n), or None
    when the samples are too few.
    """
    A = fourier_basis(phase, harmonics)
    F, m = A.shape
    if F < m + 3:
        return None
    AtA_inv = np.linalg.inv(A.T @ A)
    c = AtA_inv @ A.T @ e
    s2 = np.sum((e - A @ c) ** 2, axis=0) / (F - m)  # residual variance per state
    out = np.zeros_like(c)
    groups = [[0]] + [[i, i + harmonics] for i in range(1, harmonics + 1)]
    for g in groups:
        Ci = np.linalg.inv(AtA_inv[np.ix_(g, g)])
        for j in range(e.shape[1]):
            cg = c[g, j]
            if s2[j] > 0 and cg @ Ci @ cg / s2[j] > threshold:
                out[g, j] = cg
    return out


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


# ---------------------------------------------------------------------------
# the data-based (secant) correction at the reference's harmonics
# ---------------------------------------------------------------------------
ALPHA_RANGE = (0.33, 3.0)
"""Bounds of ``|alpha|``: a secant estimate beyond them is clipped (noise, not plant)."""
SECANT_MEMORY = 0.5
"""Weight of the previous estimate of ``alpha`` in each new one (:func:`secant_blend`)."""


def harmonic_basis(t: np.ndarray, f0: float, harmonics: int) -> np.ndarray:
    """(K, 1 + 2H) columns ``1, cos(2 pi h f0 t), sin(2 pi h f0 t)``, ``h = 1..H``."""
    w = 2.0 * np.pi * f0 * np.asarray(t, float)[:, None] * np.arange(1, harmonics + 1)[None, :]
    return np.hstack([np.ones((len(t), 1)), np.cos(w), np.sin(w)])


def harmonic_phasors(e: np.ndarray, t: np.ndarray, mask: np.ndarray, f0: float,
                     harmonics: int) -> np.ndarray:
    """(H + 1, n) complex amplitudes of ``e`` at ``h f0``, ``h = 0..H`` (least squares on ``mask``).

    ``e(t) ~ Re sum_h E_h exp(i 2 pi h f0 t)``: ``E_0`` the mean, ``E_h = a_h - i b_h``
    for ``a_h cos + b_h sin``.
    """
    B = harmonic_basis(t[mask], f0, harmonics)
    c, *_ = np.linalg.lstsq(B, e[mask], rcond=None)
    H = harmonics
    return np.vstack([c[:1] + 0j, c[1:H + 1] - 1j * c[H + 1:]])


def harmonic_signal(E: np.ndarray, t: np.ndarray, f0: float) -> np.ndarray:
    """The (K, n) signal ``Re sum_h E_h exp(i 2 pi h f0 t)`` of :func:`harmonic_phasors`."""
    h = np.arange(E.shape[0])
    z = np.exp(2j * np.pi * f0 * np.asarray(t, float)[:, None] * h[None, :])
    return np.real(z @ E)


def secant_alpha(E_new: np.ndarray, E_base: np.ndarray, S_base: np.ndarray, gain: float,
                 floor: float) -> np.ndarray:
    """Per harmonic, the plant's response to the update relative to the model's, from two trials.

    The update from the (shaped) error phasors ``S_base`` changes the
    correction by ``gain L S``; were the model exact, the error would change
    by ``-gain S``.  The trials measured ``E_new - E_base``; the complex
    ``alpha_h = -S_h^H (E_new - E_base)_h / (gain |S_h|^2)`` is their
    least-squares ratio over the states (1: the model is right at ``h f0``;
    its phase is the operator's phase error; for a circle, whose bending
    errors are one co-rotating phasor, a rotationally symmetric robot's
    response is exactly such a scalar).  NaN where ``|S_h|`` is at most
    ``floor`` (too little was applied to tell).
    """
    d = E_new - E_base
    num = -np.sum(np.conj(S_base) * d, axis=1)
    n2 = np.sum(np.abs(S_base) ** 2, axis=1)
    a = np.full(E_new.shape[0], np.nan + 0j)
    ok = np.sqrt(n2) > floor
    a[ok] = num[ok] / (gain * n2[ok])
    return a


def secant_blend(old, new: complex, memory: float) -> complex:
    """``old^memory new^(1 - memory)`` (log-polar), ``|.|`` within :data:`ALPHA_RANGE`.

    A secant from two trials is noisy (what the harmonic fit leaves, the
    plant's nonlinearity): the estimate is averaged over the trials, and the
    model is its prior (``old`` None: 1), so the first secant moves the
    operator only part of the way (a full first step, a 74 deg rotation on
    the rod, made the next trial worse).
    """
    lo = np.log(complex(1.0 if old is None else old))
    ln = np.log(complex(new))
    dphi = (ln.imag - lo.imag + np.pi) % (2 * np.pi) - np.pi  # the short way round
    z = complex(memory * lo.real + (1 - memory) * ln.real, lo.imag + (1 - memory) * dphi)
    mag = float(np.clip(np.exp(z.real), *ALPHA_RANGE))
    return complex(mag * np.exp(1j * z.imag))


def real_form(z: np.ndarray) -> np.ndarray:
    """A complex n-vector as the real 2n-vector ``[Re z, Im z]``."""
    return np.concatenate([np.real(z), np.imag(z)])


def scalar_real_form(alpha: complex, n: int) -> np.ndarray:
    """The (2n, 2n) real matrix of ``z -> alpha z`` on :func:`real_form` vectors."""
    eye = np.eye(n)
    return np.block([[alpha.real * eye, -alpha.imag * eye], [alpha.imag * eye, alpha.real * eye]])


def secant_broyden(R: np.ndarray, E_new: np.ndarray, E_base: np.ndarray, S_base: np.ndarray,
                   gain: float) -> np.ndarray:
    """Broyden's rank-one update of the real response ``R`` at one harmonic from two trials.

    ``R`` (2n, 2n) maps the real form of the shaped error phasor ``S`` to
    ``-(E_new - E_base) / gain``.  Real, not complex: a robot whose response
    at ``f0`` depends on the correction's phase relative to the reference
    (a real-linear ``a S + b conj(S)``, not ``alpha S``) is one such ``R``
    and no complex ``alpha``.  The update makes ``R`` reproduce the last
    secant and leaves the directions not excited unchanged.
    """
    s = real_form(S_base)
    y = -real_form(E_new - E_base) / gain
    return R + np.outer(y - R @ s, s) / float(s @ s)


def secant_solve(R: np.ndarray, E: np.ndarray) -> np.ndarray:
    """``S`` with ``R S = E`` (real forms), ``R``'s singular values clipped to :data:`ALPHA_RANGE`."""
    U, sv, Vt = np.linalg.svd(R)
    x = (Vt.T / np.clip(sv, *ALPHA_RANGE)) @ (U.T @ real_form(E))
    n = len(E)
    return x[:n] + 1j * x[n:]


def reference_fundamental(t: np.ndarray, x: np.ndarray, t0: float) -> float:
    """The fundamental frequency [Hz] of a reference ``x`` (K, m) after ``t0``: the best-fitting sinusoid.

    A scan of one-harmonic least-squares fits (0.05 Hz to a fifth of the
    sampling rate), refined around its best: a trial holds only a few
    periods, too few for an FFT's resolution.
    """
    t = np.asarray(t, float)
    sel = t >= t0
    ts, xs = t[sel], np.asarray(x, float)[sel]
    xs = xs - xs.mean(axis=0)

    def captured(f):
        B = harmonic_basis(ts, f, 1)
        c, *_ = np.linalg.lstsq(B, xs, rcond=None)
        return float(np.sum((B @ c) ** 2))

    span = ts[-1] - ts[0]
    grid = np.arange(max(0.05, 0.5 / span), 0.2 / (t[1] - t[0]), 0.25 / span)
    f = grid[int(np.argmax([captured(g) for g in grid]))]
    for step in (0.05 / span, 0.01 / span, 0.002 / span):
        fine = f + step * np.arange(-6, 7)
        f = fine[int(np.argmax([captured(g) for g in fine]))]
    return float(f)
