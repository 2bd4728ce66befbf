"""Model-based controller (REFERENCE §6) and pressure allocation.

The control law, with the signs of Eq. (10) corrected::

    tau = tau_ff(t + preview) + M(q) [kv (qd_d - qd) + kp (q_d - q)]

    tau_ff = K(q_r) + G(q_r)                         (the paper's feedforward)
             [+ M(q_r) qdd_r + C(q_r, qd_r) qd_r + D qd_r]   (optional terms)

``q_d`` is the IK reference at the current time ``t`` and ``q_r`` the same
reference at ``t + preview``.  The reference is known for the whole run, so
the feedforward is computed once up front (:func:`feedforward_pressures`);
with delay compensation it is previewed by the regulators' transport delay
and passed through the inverse of their first-order lag
(``u + tau_reg du/dt``), so the *delivered* pressure is the one wanted.
Feedback cannot be previewed.  The paper uses ``qd_d = qdd_d = 0`` and the
terms K and G.

Pressures are ``u = H^+ tau`` per segment, then limited to the regulators'
range while keeping each segment's bending direction: the common (strain)
part is clipped first, then the differential (bending) part is scaled down
until all three bellows fit.  The law has no integrator, so saturation cannot
wind anything up.

Everything is built from :mod:`softpcc.model.dynamics` (CasADi) and compiled to
native code for the loop (:class:`softpcc.native.NativeFunction`).
"""

from __future__ import annotations

import collections
import threading
from dataclasses import dataclass
from functools import lru_cache

import casadi as ca
import numpy as np

from softpcc.model.robot import Robot

FEEDFORWARD_TERMS = ("K", "G", "M", "C", "D")
"""Model terms the feedforward may include; the paper uses K and G."""


def call_named(fun: ca.Function, **kwargs):
    """Call a CasADi function with the inputs it declares, by name."""
    return fun.call({k: kwargs[k] for k in fun.name_in()})[fun.name_out(0)]


@dataclass(frozen=True)
class ControllerConfig:
    """Gains and options of the model-based controller.

    Parameters
    ----------
    kp, kv : array (n,)
        Proportional [1/s^2] and derivative [1/s] gains per state (scaled by
        ``M(q)``, so they are accelerations per unit error).
    terms : tuple of str
        Feedforward terms, of ``FEEDFORWARD_TERMS``, evaluated on the
        (previewed) reference.
    preview : float
        Time by which the feedforward is previewed [s] (the regulators'
        transport delay when compensating it).
    lag : float
        Time constant of the regulators' first-order lag that the
        feedforward inverts [s] (0: none).
    rate_hz : float
        Control rate [Hz].
    use_reference_rates : bool
        If false (the paper), ``qd_d = qdd_d = 0`` in feedback and feedforward.
    """

    kp: np.ndarray
    kv: np.ndarray
    terms: tuple[str, ...] = ("K", "G")
    preview: float = 0.0
    lag: float = 0.0
    rate_hz: float = 250.0
    use_reference_rates: bool = False

    def __post_init__(self):
        bad = [t for t in self.terms if t not in FEEDFORWARD_TERMS]
        if bad:
            raise ValueError(f"controller terms {bad} unknown; allowed: {list(FEEDFORWARD_TERMS)}")
        object.__setattr__(self, "kp", np.asarray(self.kp, float))
        object.__setattr__(self, "kv", np.asarray(self.kv, float))
        object.__setattr__(self, "terms", tuple(self.terms))


def limit_pressures(u, p_min: float, p_max: float):
    """Limit one segment's three bellow pressures, keeping its bending direction (symbolic).

    The common part (the mean, which sets the strain) is clipped into
    ``[p_min, p_max]``; the differential part (bending) is then scaled by the
    largest factor in ``[0, 1]`` that keeps all three within the range.
    """
    common = ca.fmin(ca.fmax(ca.sum1(u) / 3.0, p_min), p_max)
    diff = u - ca.sum1(u) / 3.0
    s = 1.0
    for j in range(3):
        room_hi = (p_max - common) / ca.fmax(diff[j], 1e-300)
        room_lo = (common - p_min) / ca.fmax(-diff[j], 1e-300)
        s = ca.fmin(s, ca.if_else(diff[j] > 0, room_hi, ca.if_else(diff[j] < 0, room_lo, 1.0)))
    return common + ca.fmax(s, 0.0) * diff


def _segment_blocks(robot: Robot, H, tau):
    k = robot.n_ik
    return [(H[k * i:k * (i + 1), 3 * i:3 * (i + 1)], tau[k * i:k * (i + 1)])
            for i in range(robot.n_segments)]


def _pseudo_inverse_pressures(robot: Robot, H, tau):
    """Unlimited pressures ``H^+ tau`` per segment (symbolic)."""
    us = []
    for Hi, ti in _segment_blocks(robot, H, tau):
        us.append(ca.solve(Hi, ti) if not robot.planar else ca.mtimes(ca.pinv(Hi), ti))
    return ca.vertcat(*us)


@lru_cache(maxsize=32)
def feedforward_function(robot: Robot, dyn, terms: tuple) -> ca.Function:
    """Feedforward generalised forces and pressures of one reference point.

    The inertial, Coriolis and gravity terms come from one evaluation of
    :func:`softpcc.model.dynamics.inverse_dynamics` (``M a + C v + G`` without
    forming ``M``; a term left out is a zero rate, a zero acceleration or
    zero gravity there), followed by common-subexpression elimination.

    Returns
    -------
    casadi.Function
        ``(q_r, qd_r, qdd_r, p) -> (u_ff, tau_ff)``; ``u_ff = H^+ tau_ff``
        (not limited: limits apply to the total command).
    """

    n = dyn.n
    q, qd, qdd = (ca.SX.sym(nm, n) for nm in ("q_r", "qd_r", "qdd_r"))
    p = ca.SX.sym("p", len(dyn.p0))
    kw = dict(q=q, qd=qd, u=ca.SX.zeros(dyn.nu), p=p)
    tau = ca.SX.zeros(n)
    if "K" in terms:
        tau += call_named(dyn.K, **kw)
    if "M" in terms or "C" in terms:
        # gravity is the last parameter (dynamics.param_vars)
        p_id = p if "G" in terms else ca.vertcat(p[:-1], 0)
        zero = ca.SX.zeros(n)
        ID = dyn.ID
        tau += ID(q, qd if "C" in terms else zero, qdd if "M" in terms else zero, p_id)
    elif "G" in terms:
        tau += call_named(dyn.G, **kw)
    if "D" in terms:
        tau += call_named(dyn.D, **kw)
    u = _pseudo_inverse_pressures(robot, call_named(dyn.H, **kw), tau)
    out = ca.cse(ca.vertcat(u, tau))
    return ca.Function("feedforward", [q, qd, qdd, p], [out[:dyn.nu], out[dyn.nu:]],
                       ["q_r", "qd_r", "qdd_r", "p"], ["u_ff", "tau_ff"])


@lru_cache(maxsize=32)
def _mapped(f: ca.Function, n: int) -> ca.Function:
    return f.map(n)


FF_CHUNK = 256
"""Points per call of the compiled feedforward (one map of fixed size serves any
length, the last chunk padded)."""

FF_FLAGS = ("-Og",)
"""gcc flags of the compiled feedforward.  It runs once per run, over the whole
trajectory: at ``-Og`` the 3-segment map compiles in about a third of the CPU time of
``-O1`` (1.3 against 4.3 s) and runs 10 % slower (5.7 against 5.2 us per point, i.e.
under a millisecond for 10 s at 250 Hz; BENCHMARKS.md, "Smaller generated code")."""


def feedforward_map(robot: Robot, dyn, config: ControllerConfig) -> ca.Function:
    """The feedforward of :data:`FF_CHUNK` points per call, as compiled by
    :func:`feedforward_pressures` (for :func:`softpcc.native.prebuild`)."""
    return _mapped(feedforward_function(robot, dyn, tuple(config.terms)), FF_CHUNK)


def feedforward_pressures(robot: Robot, dyn, config: ControllerConfig, q_ref, qd_ref, qdd_ref,
                          h: float, p=None) -> np.ndarray:
    """Feedforward pressure command on the whole control grid.

    Parameters
    ----------
    q_ref, qd_ref, qdd_ref : arrays (K, n)
        Reference on the grid ``k h``; it must extend ``preview`` past the
        last step (the last point is held beyond it).
    h : float
        Control period [s].
    p : array, optional
        Model parameters (default the robot's).

    Returns
    -------
    u_ff : array (K, 3N)
        Command for step ``k``: the feedforward pressures of ``k h + preview``
        plus ``lag`` times their rate (inverse of the regulators' lag).

    Notes
    -----
    Computed once per process for the same inputs (compared bit for bit: the
    robot, the terms, preview, lag, ``h``, ``p`` and the reference rows it
    uses, the rows in full: a compare costs a tenth of a hash); the last
    :data:`FF_CACHE_MAX` are kept.  Runs of one path that vary
    anything else (gains, the plant, the regulators, noise: a study, a tuning
    proof, a learning trial) then find it: over a 60 s reference it costs as
    much as a fifth of the run's steps.
    """
    p = dyn.p0 if p is None else np.asarray(p, float)
    f = feedforward_function(robot, dyn, tuple(config.terms))
    rows = [np.ascontiguousarray(a, dtype=float)
            for a in ((q_ref, qd_ref, qdd_ref) if config.use_reference_rates else (q_ref,))]
    key = _feedforward_key(robot, config, rows, h, p)
    with _FF_LOCK:
        hit = _FF_CACHE.get(key)
        if hit is not None and hit[0] is f and all(map(_same_bits, hit[1], rows)):
            _FF_CACHE.move_to_end(key)
            return hit[2].copy()
    u = _compute_feedforward(robot, dyn, config, q_ref, qd_ref, qdd_ref, h, p)
    with _FF_LOCK:
        # f kept alive: the identity compared stays unique
        _FF_CACHE[key] = (f, [r.copy() for r in rows], u.copy())
        while len(_FF_CACHE) > FF_CACHE_MAX:
            _FF_CACHE.popitem(last=False)
    return u


FF_CACHE_MAX = 8
"""Feedforwards kept per process (:func:`feedforward_pressures`)."""

_FF_CACHE: "collections.OrderedDict" = collections.OrderedDict()
_FF_LOCK = threading.Lock()


def _feedforward_key(robot: Robot, config: ControllerConfig, rows, h: float, p) -> tuple:
    """What the feedforward depends on but the reference rows (compared in full on a hit),
    with their shapes and a few rows as a fingerprint."""
    def probe(a):
        return (a.shape, a[:: max(1, len(a) // 4)].tobytes()) if a.size else (a.shape,)

    return (repr((robot, tuple(config.terms), float(config.preview), float(config.lag),
                  bool(config.use_reference_rates), float(h))),
            np.ascontiguousarray(p, dtype=float).tobytes(), tuple(probe(a) for a in rows))


def _same_bits(a: np.ndarray, b: np.ndarray) -> bool:
    """Equal shapes and equal bits (a NaN equals itself, -0.0 differs from 0.0)."""
    return a.shape == b.shape and np.array_equal(a.view(np.uint64), b.view(np.uint64))


def _compute_feedforward(robot: Robot, dyn, config: ControllerConfig, q_ref, qd_ref, qdd_ref,
                          h: float, p=None) -> np.ndarray:
    """The feedforward of :func:`feedforward_pressures`, computed."""
    p = dyn.p0 if p is None else np.asarray(p, float)
    Kn = q_ref.shape[0]
    if not config.use_reference_rates:
        qd_ref, qdd_ref = np.zeros_like(q_ref), np.zeros_like(q_ref)
    from softpcc.native import NativeFunction

    chunk = FF_CHUNK
    f = NativeFunction(feedforward_map(robot, dyn, config), FF_FLAGS)
    f.inputs[3][:] = np.tile(p, chunk)
    n_pad = -Kn % chunk
    qs = [np.concatenate([a, np.repeat(a[-1:], n_pad, axis=0)]) for a in (q_ref, qd_ref, qdd_ref)]
    u = np.empty((Kn + n_pad, dyn.nu))
    for c in range(0, Kn + n_pad, chunk):
        out = f(*(a[c:c + chunk].T for a in qs))[0]
        u[c:c + chunk] = out.reshape(chunk, dyn.nu)
    u = u[:Kn]
    if config.lag > 0 and Kn > 2:
        u = u + config.lag * np.gradient(u, h, axis=0)
    # previewed by a fraction of steps too: linear interpolation on the grid
    s = np.minimum(np.arange(Kn) + config.preview / h, Kn - 1)
    i0 = np.minimum(np.floor(s).astype(int), Kn - 2) if Kn > 1 else np.zeros(Kn, int)
    w = (s - i0)[:, None]
    return (1.0 - w) * u[i0] + w * u[np.minimum(i0 + 1, Kn - 1)]


@lru_cache(maxsize=32)
def control_function(robot: Robot, dyn) -> ca.Function:
    """The feedback law plus allocation as one CasADi function.

    Returns
    -------
    casadi.Function
        ``(q, qd, q_d, qd_d, u_ff, kp, kv, p) -> (u, tau)``: ``u`` the
        commanded bellow pressures within the regulators' range [Pa],
        ``tau`` the wanted generalised forces (before limits).
    """
    n = dyn.n
    q, qd, q_d, qd_d, kp, kv = (ca.SX.sym(nm, n) for nm in ("q", "qd", "q_d", "qd_d", "kp", "kv"))
    u_ff = ca.SX.sym("u_ff", dyn.nu)
    p = ca.SX.sym("p", len(dyn.p0))
    kw = dict(q=q, qd=qd, u=ca.SX.zeros(dyn.nu), p=p)
    H = call_named(dyn.H, **kw)
    # M applied to the wanted acceleration without forming M: less code to compile
    tau = dyn.Ma(q, kv * (qd_d - qd) + kp * (q_d - q), p) + ca.mtimes(H, u_ff)
    u = _pseudo_inverse_pressures(robot, H, tau)
    us = [limit_pressures(u[3 * i:3 * i + 3], robot.p_min, robot.p_max)
          for i in range(robot.n_segments)]
    names = ["q", "qd", "q_d", "qd_d", "u_ff", "kp", "kv", "p"]
    out = ca.cse(ca.vertcat(*us, tau))
    return ca.Function("controller", [q, qd, q_d, qd_d, u_ff, kp, kv, p],
                       [out[:dyn.nu], out[dyn.nu:]], names, ["u", "tau"])


# ---------------------------------------------------------------------------
# the task-space outer loop (issue 23): the camera's tip error, PI, through the IK's Jacobian
# ---------------------------------------------------------------------------
TASK_DAMPING = 1e-3
"""Damping of the outer loop's inverse of the tip Jacobian, relative to the tip's mean
compliance (``d^2 = TASK_DAMPING^2 trace(J K^-1 J^T) / 3``): a correction of a few mm
never asks for a large configuration change near a singular pose."""


TASK_AXIS_RADIUS = 1e-3
"""[m]: near the base axis (the desired tip closer than this to it) the outer loop's
radial and tangential directions fade out instead of turning arbitrarily fast."""


def _azimuth_frame(p):
    """Rotation about the base axis to the desired tip's azimuth (radial, tangential, axial)."""
    r = ca.sqrt(p[0] ** 2 + p[1] ** 2 + TASK_AXIS_RADIUS ** 2)
    c, s_ = p[0] / r, p[1] / r
    return ca.vertcat(ca.horzcat(c, -s_, 0), ca.horzcat(s_, c, 0), ca.horzcat(0, 0, 1))


@lru_cache(maxsize=32)
def task_space_function(robot: Robot, dyn, model: str = "polygon") -> ca.Function:
    """The task-space outer loop as one CasADi function (compiled into the loop's step).

    The tip error ``e`` (world frame, m: the desired tip at the camera's
    capture instant, ``p_cap``, minus the camera's tip marker) is expressed
    in the desired tip's azimuth frame about the base axis (radial,
    tangential, axial: :func:`_azimuth_frame`), where the error a weight
    makes on a robot sweeping round its axis stands still, and integrated
    there, ``z += dt e_local`` when a frame arrives (``new = 1``);
    ``w = kt e_local + ki z`` is the correction in that frame.

    It corrects the reference ``q_r`` where the correction will act (the
    reference previewed by the regulators' delay and lag, with its rates
    ``qd_r, qdd_r``) by the compliance-weighted inverse ``dq(q_r) = K^-1 J^T
    (J K^-1 J^T + d^2 I)^-1 R(q_r) w``: ``R`` the azimuth frame of the
    reference's tip, ``J`` the IK's tip Jacobian
    (:func:`softpcc.model.kinematics.kinematics`, in the IK's ``x = (dL,
    theta_x, theta_y) = L0 q``, times ``L0``), ``K = d(K + G)/dq`` the static
    stiffness, ``d`` = :data:`TASK_DAMPING` (relative): ``dq`` is the
    deflection a tip force would make and
    ``J dq = v`` (one segment, ``J`` square: ``J^-1 v``).
    With ``w`` held, ``dq`` moves with the reference: its rates along it,
    ``dq'`` and ``dq''``, are central differences over the reference's
    neighbouring rows ``q_prev, q_next`` (``h`` apart; the exact
    directional derivatives of this ``dq`` cost 20 times the operations on
    two segments), and the pressures of the corrected
    reference are fed forward, linearised: ``du_ff = H^+ (M(q_r) dq'' +
    D dq' + d(K + G)/dq dq)``.  So the outer loop's plant is the model's
    identity at every speed of the path (without the rates, a correction
    standing still in the azimuth frame of a 6 rad/s circle meets the
    robot's phase at 6 rad/s and the integral loop rings, measured), and
    the inner loop's static gain from ``dq`` is 1 whatever its ``kp``.

    Returns
    -------
    casadi.Function
        ``(q_prev, q_r, q_next, h, e, p_cap, new, z, kt, ki, dt, p) -> (dq, du_ff, z_next)``;
        with ``kt = ki = 0``, ``dq`` and ``du_ff`` are exactly zero.
    """
    from softpcc.model.kinematics import kinematics

    n = dyn.n
    q_prev, q_r, q_next = (ca.SX.sym(nm, n) for nm in ("q_prev", "q_r", "q_next"))
    h = ca.SX.sym("h")
    z, e, p_cap, new = ca.SX.sym("z", 3), ca.SX.sym("e", 3), ca.SX.sym("p_cap", 3), ca.SX.sym("new")
    kt, ki, dt = ca.SX.sym("kt"), ca.SX.sym("ki"), ca.SX.sym("dt")
    p = ca.SX.sym("p", len(dyn.p0))
    L0 = ca.DM(np.repeat([s.L0 for s in robot.segments], robot.n_ik))
    e_loc = ca.mtimes(_azimuth_frame(p_cap).T, e)
    z_next = z + new * dt * e_loc
    # dq(q, w) once as a function, called at the three rows
    q, w = ca.SX.sym("q", n), ca.SX.sym("w", 3)
    p_q, Jx = kinematics(robot, model).jac(L0 * q)
    J = Jx * ca.repmat(L0.T, 3, 1)  # dp/dq
    kw = dict(q=q, qd=ca.SX.zeros(n), u=ca.SX.zeros(dyn.nu), p=p)
    Kq = ca.jacobian(call_named(dyn.K, **kw) + call_named(dyn.G, **kw), q)
    # compliance-weighted inverse (Kq, a Hessian of the potential, is symmetric): the dq a
    # tip force would make, so the correction asks the pressures of that force (the
    # payload's, the push's), not a minimum-norm dq that a multi-segment chain holds only
    # with pressures out of range (measured on E3)
    KJ = ca.solve(Kq, J.T)
    C = ca.mtimes(J, KJ)
    dq_w = ca.mtimes(KJ, ca.solve(C + TASK_DAMPING ** 2 * ca.trace(C) / 3 * ca.DM.eye(3),
                                  ca.mtimes(_azimuth_frame(p_q), w)))
    dq_fun = ca.Function("task_dq", [q, w, p], [ca.cse(dq_w), ca.cse(ca.mtimes(Kq, dq_w))])
    w_now = kt * e_loc + ki * z_next
    (dq_a, _), (dq, Kdq), (dq_b, _) = (dq_fun(x, w_now, p) for x in (q_prev, q_r, q_next))
    dq_rate = (dq_b - dq_a) / (2 * h)
    dq_acc = (dq_b - 2 * dq + dq_a) / (h * h)
    tau = dyn.Ma(q_r, dq_acc, p) + call_named(dyn.D, qd=dq_rate, p=p) + Kdq
    du = _pseudo_inverse_pressures(robot, call_named(dyn.H, p=p), tau)
    out = ca.cse(ca.vertcat(dq, du, z_next))
    names = ["q_prev", "q_r", "q_next", "h", "e", "p_cap", "new", "z", "kt", "ki", "dt", "p"]
    return ca.Function("task_space", [q_prev, q_r, q_next, h, e, p_cap, new, z, kt, ki, dt, p],
                       [out[:n], out[n:n + dyn.nu], out[n + dyn.nu:]], names,
                       ["dq", "du_ff", "z_next"])


# ---------------------------------------------------------------------------
# the disturbance observer (issue 23): the external force from the estimate, as a tip
# force and the bellows' delivered share
# ---------------------------------------------------------------------------
DOB_PRIOR = 1e-4
"""Weight of the observer's prior (no force, no leak), in control periods' worth of data
(against ``1 / (omega h)`` periods in its memory: 125 at 2 rad/s, so its bias on the
estimate is negligible where the path excites it): it keeps the
estimate defined where the path does not tell a tip force from a leak (a robot at rest)."""

DOB_GAIN_RANGE = (-0.5, 0.8)
"""The share of its pressure a bellow may be estimated to lose (a leak: 0.3 delivers 70 %),
clipped before the command is divided by what remains."""


def dob_parameter_count(dyn) -> int:
    """The observer's unknowns: a tip force (3, world frame) and a lost share per bellow."""
    return 3 + dyn.nu


def dob_state_size(dyn, n_delay: int, n_lag: int = 0) -> int:
    """Length of the disturbance observer's state (:func:`disturbance_observer_function`)."""
    m = dob_parameter_count(dyn)
    return 2 * dyn.n + m * m + m + (n_delay + n_lag + 3) * dyn.nu + 1


def _tip_jacobian(dyn) -> ca.Function:
    x, p = ca.SX.sym("x", dyn.n), ca.SX.sym("p", len(dyn.p0))
    return ca.Function("J_tip", [x, p], [ca.jacobian(dyn.fk(x, p)[0], x)])


def _dob_prior(robot: Robot, dyn) -> np.ndarray:
    """The prior's information matrix, ``DOB_PRIOR`` periods of unit-scale data: each
    unknown scaled by the pressure it makes (a tip force at the straight pose, a full
    share of the regulators' half range)."""
    H = np.asarray(call_named(dyn.H, p=dyn.p0))
    J = np.asarray(_tip_jacobian(dyn)(np.zeros(dyn.n), dyn.p0))
    w_f = np.linalg.norm(np.linalg.pinv(H) @ J.T) / np.sqrt(3.0)
    w_g = 0.5 * (robot.p_max - robot.p_min)
    return DOB_PRIOR * np.diag(np.r_[np.full(3, w_f), np.full(dyn.nu, w_g)] ** 2)


def dob_initial_state(robot: Robot, dyn, n_delay: int, q0, n_lag: int = 0) -> np.ndarray:
    """The observer's state at the start: at ``q0``, at rest, the prior alone (no force,
    no leak), the regulators at 0 Pa (their FMU's start) with no command sent."""
    m = dob_parameter_count(dyn)
    s = np.zeros(dob_state_size(dyn, n_delay, n_lag))
    s[:dyn.n] = q0
    s[2 * dyn.n:2 * dyn.n + m * m] = _dob_prior(robot, dyn).ravel()
    return s


@lru_cache(maxsize=32)
def disturbance_observer_function(robot: Robot, dyn, n_delay: int, n_lag: int = 0
                                  ) -> ca.Function:
    """The disturbance observer (DOB) at the joint level, as one CasADi function.

    The external generalised force on the robot, the part of the momentum
    balance over the last control period ``[t_{k-1}, t_k]`` the model does not
    explain, from the state estimate and the pressures the regulators delivered::

        tau_raw = M(q_m) (qd_k - qd_{k-1}) / h + C(q_m, qd_m) qd_m + G(q_m) + K(q_m)
                  + D qd_m - H u_del_{k-1}

    (``q_m, qd_m`` the means of the estimates at ``t_{k-1}`` and ``t_k``; the
    inertial, Coriolis and gravity terms by :func:`softpcc.model.dynamics.inverse_dynamics`;
    with the true state the plant's implicit-midpoint step makes ``tau_raw`` its
    disturbance's generalised force to round-off).  ``u_del`` is not measured: it
    is the regulators' model on the commands already sent, a transport delay of
    ``n_delay + f`` periods (``f`` in [0, 1): the commands interpolated) and a
    first-order lag (``y_{k+1} = a y_k + (1 - a) ((1 - f) u_{k - n_delay} + f
    u_{k - n_delay - 1})``, ``a = exp(-h / tau)``), so the observer sees its own
    compensation arrive and the estimate does not loop through the dead time.
    ``n_lag``: the estimate lags the state by that many periods (a filter on
    sampled sensors), so it is balanced against the pressure delivered then,
    ``u_del_{k-1-n_lag}``.

    The force is explained, in pressures (``H^+``), by the unknowns that stand
    still while the robot moves: a tip force ``f`` in the world frame (a
    payload's weight ``-m g e_z``, a push) and the share ``g_j`` of its pressure
    each bellow loses (a leak)::

        H^+ tau_raw = H^+ J(q_m)^T f - diag(u_del) g,    theta = (f, g)

    (``J`` the tip's Jacobian of :mod:`softpcc.model.dynamics`' exact arc),
    estimated by least squares over an exponentially fading memory of bandwidth
    ``omega`` (``R = lambda R + Phi^T Phi + (1 - lambda) R_0``, ``b = lambda b +
    Phi^T z``, ``theta = R^-1 b``, ``lambda = 1 - alpha = exp(-omega h)``, ``R_0``
    the prior :func:`_dob_prior`): a rotating path tells the force from the
    leak.  The generalised force itself would turn with a robot sweeping round
    its axis and, filtered and applied 0.15 s later (the regulators' delay and
    lag), push the wrong way (measured on E1: no better than no compensation).

    The compensation: the pressure of ``f`` where the command will act, ``du =
    -H^+ J(q_r)^T f``, ``q_r`` the reference previewed by the regulators' delay
    and lag, added to the feedforward; and the command divided by what each
    bellow delivers, ``1 - g`` (``g`` clipped to :data:`DOB_GAIN_RANGE`).  Both are
    off before ``k_on`` steps (the estimator's and the regulators' start) and
    depend on ``s``, ``q_r`` and ``p`` alone, so a loop step takes them before
    its law and updates the state with the command it then sends.

    State ``s`` (:func:`dob_state_size`): ``q_{k-1}, qd_{k-1}``, ``R`` and ``b``,
    the command line ``u_{k-1} .. u_{k-n_delay-1}``, the delivered ``y_k ..
    y_{k-1-n_lag}`` and the step count (:func:`dob_initial_state`).

    Returns
    -------
    casadi.Function
        ``(s, q, qd, u, q_r, par, h, p) -> (s_next, du, g, theta)`` with ``par =
        (alpha, a, k_on, f)``; ``q, qd`` the estimate at ``t_k``, ``u`` the command
        sent at ``t_k`` (within the regulators' range); ``g`` the shares the
        command makes up for (clipped, 0 before ``k_on``); ``theta = (f [N, world
        frame], g)`` the updated estimate (that of ``s_next``).
    """
    n, nu = dyn.n, dyn.nu
    m = dob_parameter_count(dyn)
    s = ca.SX.sym("s", dob_state_size(dyn, n_delay, n_lag))
    q, qd, u, q_r = (ca.SX.sym(nm, k) for nm, k in (("q", n), ("qd", n), ("u", nu), ("q_r", n)))
    par, h = ca.SX.sym("par", 4), ca.SX.sym("h")
    p = ca.SX.sym("p", len(dyn.p0))
    alpha, a_lag, k_on, frac = par[0], par[1], par[2], par[3]
    q_prev, qd_prev = s[:n], s[n:2 * n]
    o = 2 * n
    R, b = ca.reshape(s[o:o + m * m], m, m), s[o + m * m:o + m * m + m]
    o += m * m + m
    line = s[o:o + (n_delay + 1) * nu]  # u_{k-1}, .., u_{k-n_delay-1}
    ys = s[o + (n_delay + 1) * nu:-1]  # y_k, y_{k-1}, .., y_{k-1-n_lag}
    y_now, y_prev = ys[:nu], ys[(n_lag + 1) * nu:]
    count = s[-1]
    qm, qdm = (q + q_prev) / 2, (qd + qd_prev) / 2
    H = call_named(dyn.H, p=p)
    raw = (dyn.ID(qm, qdm, (qd - qd_prev) / h, p) + call_named(dyn.K, q=qm, p=p)
           + call_named(dyn.D, qd=qdm, p=p) - ca.mtimes(H, y_prev))
    Jf = _tip_jacobian(dyn)
    z = _pseudo_inverse_pressures(robot, H, raw)
    JT = Jf(qm, p).T
    Phi = ca.horzcat(*[_pseudo_inverse_pressures(robot, H, JT[:, j]) for j in range(3)],
                     -ca.diag(y_prev))
    lam = 1 - alpha
    R0 = ca.DM(_dob_prior(robot, dyn))
    # the first step has no previous estimate: no update
    go = count > 0.5
    R_next = ca.if_else(go, lam * R + ca.mtimes(Phi.T, Phi) + alpha * R0, R)
    b_next = ca.if_else(go, lam * b + ca.mtimes(Phi.T, z), b)
    theta = ca.solve(R, b)
    theta_next = ca.solve(R_next, b_next)
    hist = ca.vertcat(u, line)  # u_k, u_{k-1}, ..
    oldest = ((1 - frac) * hist[n_delay * nu:(n_delay + 1) * nu]
              + frac * hist[(n_delay + 1) * nu:(n_delay + 2) * nu])
    y_next = a_lag * y_now + (1 - a_lag) * oldest
    line_next = hist[:(n_delay + 1) * nu]
    on = count >= k_on
    tau_c = ca.mtimes(Jf(q_r, p).T, theta[:3])
    du = _pseudo_inverse_pressures(robot, H, ca.if_else(on, -tau_c, ca.SX.zeros(n)))
    g = ca.if_else(on, ca.fmin(ca.fmax(theta[3:], DOB_GAIN_RANGE[0]), DOB_GAIN_RANGE[1]),
                   ca.SX.zeros(nu))
    s_next = ca.vertcat(q, qd, ca.vec(R_next), b_next, line_next, y_next,
                        ys[:(n_lag + 1) * nu], count + 1)
    out = ca.cse(ca.vertcat(s_next, du, g, theta_next))
    ns = s.numel()
    return ca.Function("dob", [s, q, qd, u, q_r, par, h, p],
                       [out[:ns], out[ns:ns + nu], out[ns + nu:ns + 2 * nu], out[ns + 2 * nu:]],
                       ["s", "q", "qd", "u", "q_r", "par", "h", "p"],
                       ["s_next", "du", "g", "theta"])


@lru_cache(maxsize=32)
def dob_model_acceleration_function(robot: Robot, dyn, n_delay: int, n_lag: int = 0
                                    ) -> ca.Function:
    """The model's mean acceleration over the period ahead, for the estimator's prediction.

    From the estimate ``q, qd`` at ``t_{k-1}``, the pressure delivered over
    ``[t_{k-1}, t_k]`` as the observer's regulator model holds it (``y_{k-1}``,
    the one :func:`disturbance_observer_function` balances that period against
    when ``n_lag = 0``) and the observer's current estimate ``theta = (f, g)``,
    the generalised force the model does not hold in its state::

        F(q, qd) = H (y (1 - g)) + J(q)^T f - C(q, qd) qd - G(q) - K(q) - D qd

    (all from :mod:`softpcc.model.dynamics`; ``f`` and ``g`` taken only from
    ``k_on`` steps on, ``par`` as the observer's: a ``k_on`` never reached gives
    the model with the delivered pressure alone), one step of the implicit
    midpoint rule (the plant's), linearised about ``q, qd`` in the stiffness
    ``K_q = d(G + K)/dq`` and the damping ``D_v = dD/dqd``::

        (M + h/2 D_v + h^2/4 K_q) dqd = h (F(q, qd) - h/2 K_q qd)

    returned as ``qdd = dqd / h`` (so ``qd + h qdd`` and ``q + h qd + h^2/2 qdd``
    are the midpoint rule's ``qd_{k}`` and ``q_k``).  An explicit step is unstable at
    the loop's rate: E1's bending damping makes a pole at -670 /s, ``h lambda`` = -2.7
    at 250 Hz; the midpoint rule is A-stable.  With ``h = 0``: the forward dynamics.

    Returns
    -------
    casadi.Function
        ``(s, q, qd, par, h, p) -> qdd``; ``s`` the observer's state
        (:func:`dob_state_size`).
    """
    n, nu = dyn.n, dyn.nu
    m = dob_parameter_count(dyn)
    s = ca.SX.sym("s", dob_state_size(dyn, n_delay, n_lag))
    q, qd = ca.SX.sym("q", n), ca.SX.sym("qd", n)
    par, h, p = ca.SX.sym("par", 4), ca.SX.sym("h"), ca.SX.sym("p", len(dyn.p0))
    o = 2 * n
    R, b = ca.reshape(s[o:o + m * m], m, m), s[o + m * m:o + m * m + m]
    ys = s[o + m * m + m + (n_delay + 1) * nu:-1]  # y_k, y_{k-1}, ..
    on = s[-1] >= par[2]
    theta = ca.if_else(on, ca.solve(R, b), ca.SX.zeros(m))
    y = ys[nu:2 * nu] * (1 - theta[3:])
    kw = dict(q=q, qd=qd, p=p)
    GK = call_named(dyn.G, **kw) + call_named(dyn.K, **kw)
    D = call_named(dyn.D, **kw)
    F = (ca.mtimes(call_named(dyn.H, **kw), y) + ca.mtimes(_tip_jacobian(dyn)(q, p).T, theta[:3])
         - call_named(dyn.Cqd, **kw) - GK - D)
    Kq, Dv = ca.jacobian(GK, q), ca.jacobian(D, qd)
    A = call_named(dyn.M, **kw) + (h / 2) * Dv + (h * h / 4) * Kq
    qdd = ca.solve(A, F - (h / 2) * ca.mtimes(Kq, qd))
    return ca.Function("dob_qdd", [s, q, qd, par, h, p], [ca.cse(qdd)],
                       ["s", "q", "qd", "par", "h", "p"], ["qdd"])
