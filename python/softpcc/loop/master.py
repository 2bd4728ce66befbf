"""The master algorithm: closed-loop co-simulation of the FMUs (paper Fig. 2).

trajectory -> IK (CasADi, once for the whole path) -> q_d(t) -> controller
-> commanded pressures -> regulator FMU -> plant FMU -> IMU and camera FMUs
-> state estimator -> controller.

Data flow per communication step ``[t_k, t_k + h]`` (fixed, deterministic;
Jacobi-type, every FMU sees the others' outputs at ``t_k``):

1. read the outputs of all FMUs at ``t_k``;
2. estimator: predict to ``t_k``; update with any new IMU sample or camera
   frame (a sample is new when the sensor's output changed);
3. controller: pressures from the estimate and the reference at ``t_k``
   (feedforward at ``t_k + preview``);
4. record every signal at ``t_k``;
5. set inputs (regulator <- commanded pressures, plant <- delivered
   pressures, IMU <- tip rotation and body rate, camera <- segment ends);
6. ``doStep(t_k, h)`` on every FMU.

The master knows nothing of the plant's equations beyond what
:mod:`softpcc.model.dynamics` and :mod:`softpcc.model.kinematics` give it; the plant
itself is only ever the FMU.
"""

from __future__ import annotations

import math
import re
import time
from dataclasses import dataclass

import numpy as np

from softpcc.fmi import build as fmi_build
from softpcc.model import dynamics as dyn_mod
from softpcc.model import names as names_mod
from softpcc.loop.control import feedforward_pressures
from softpcc.errors import SoftPCCError
from softpcc.loop.estimation import filter_inputs
from softpcc.native import NativeFunction
from softpcc.loop.config import LoopConfig
from softpcc.loop.reference import Reference
from softpcc.loop.step import (dob_delay_steps, dob_lag_steps, dob_on, dob_parameters,
                               dob_reference_rows, loop_step_dob_function, loop_step_function,
                               loop_step_task_function, task_space_lead, task_space_on)
from softpcc.loop.wiring import _Wiring, _open_fmus
from softpcc.model.robot import Robot, state_range
from softpcc.outputs import progress as progress_mod


def _capture_steps(cfg: LoopConfig, K: int) -> np.ndarray:
    """Per step, the step whose plant output the camera frame arriving then captured (-1: none).

    A frame captured at ``c = j / fps`` saw its input of the step holding
    ``c`` in ``(t_m, t_m + h]``, the plant's output at ``t_m``; it arrives at
    the first step at or after ``c + latency`` (:func:`_sensor_schedule`).
    """
    h = cfg.step
    _, fps, lat = sensor_rates(cfg)
    tk = np.arange(K) * h
    cap = np.arange(0, int(np.ceil((tk[-1] + h) * fps)) + 2) / fps
    m = np.maximum(np.ceil(cap / h - 1e-9).astype(int) - 1, 0)
    arrive = np.searchsorted(tk, cap + lat - 1e-9)
    out = np.full(K, -1)
    ok = arrive < K
    out[arrive[ok]] = m[ok]
    return out


# ---------------------------------------------------------------------------
# configuration and results
# ---------------------------------------------------------------------------
@dataclass
class CosimResult:
    """A closed-loop run: every signal on the control grid, and its summary.

    Attributes
    ----------
    t : (K,) [s]
    signals : dict name -> (K,) array
    units : dict name -> unit string
    summary : dict
        The metrics written to ``summary.json``.
    """

    t: np.ndarray
    signals: dict
    units: dict
    summary: dict

    def __getitem__(self, name: str) -> np.ndarray:
        return self.signals[name]

    def block(self, prefix: str) -> np.ndarray:
        """All signals whose name starts with ``prefix`` as columns (K, m)."""
        cols = [k for k in self.signals if k.startswith(prefix)]
        return np.stack([self.signals[k] for k in cols], axis=1)

    def stack(self, names) -> np.ndarray:
        """The named signals as columns (K, len(names))."""
        return np.stack([self.signals[k] for k in names], axis=1)


# ---------------------------------------------------------------------------
# the loop
# ---------------------------------------------------------------------------
def simulate(robot: Robot, reference: Reference, cfg: LoopConfig, fmus: dict,
             progress: bool = False, logger=None, master: str | None = None,
             profile: bool = False) -> CosimResult:
    """Run the closed loop.

    Four named steps: open and wire the FMUs (:func:`softpcc.loop.wiring._open_fmus`:
    reset ones this process ran before), build the per-period native call
    (:func:`_loop_step`) and the sensors' event schedule (:func:`_sensor_schedule`),
    run the steps (:func:`_steps`: in C, or :func:`_run_loop`), and turn the recorded
    frames into a result (:func:`_result`).

    Parameters
    ----------
    robot : Robot
        The robot the controller and estimator believe in (and the plant's
        parameters, unless ``cfg.plant_parameters`` overrides them).
    reference : Reference
        On the grid ``k * cfg.step`` with at least ``K + preview`` points.
    cfg : LoopConfig
    fmus : dict
        Paths of the ``"plant"``, ``"regulator"``, ``"imu"``, ``"camera"`` FMUs.
    progress : bool
        Print a progress bar on stderr.
    master : {"auto", "compiled", "python"}, optional
        Who runs the steps (default ``$SOFTPCC_MASTER`` or ``auto``): the C driver
        (:mod:`softpcc.loop.compiled`, the same results bit for bit) wherever it can,
        always (an error where it cannot), or the Python loop (:func:`_run_loop`).
        ``summary["master"]`` says which ran, ``summary["master_fallback"]`` why not C.
    profile : bool
        The C driver times every FMU call and part of the step
        (``summary["time_split_s"]["compiled_profile"]``).

    Returns
    -------
    CosimResult
        If a step fails part-way, the result holds everything up to the
        failure and ``summary["failed"]`` says why.
    """
    from softpcc.loop import compiled as compiled_mod

    choice = compiled_mod.master_choice(master)
    h = cfg.step
    K = int(round(cfg.duration / h)) + 1
    n_pre = int(round(cfg.controller.preview / h))
    if reference.q.shape[0] < K + n_pre:
        raise SoftPCCError(f"reference has {reference.q.shape[0]} points, the run needs {K + n_pre}")
    if cfg.estimator not in ("kalman", "direct", "true"):
        raise SoftPCCError(f"estimator {cfg.estimator!r} unknown; allowed: kalman, direct, true")
    dyn = dyn_mod.dynamics(robot)
    online = getattr(reference, "fill", None)  # softpcc.loop.online.OnlineReference
    if online is not None:
        online(0)  # the points the first step needs (the start state among them)

    from softpcc.fmi.instance import POOL

    clock = time.perf_counter
    wall0, cpu0 = clock(), time.thread_time()
    opened: list = []
    healthy = False
    try:
        w = _open_fmus(robot, dyn, reference, cfg, fmus, logger, opened)
        c1 = clock()
        step_fn, S = _loop_step(robot, dyn, reference, cfg, w)
        c2 = clock()
        sched = _sensor_schedule(cfg, K)
        bounds = _bounds_check(robot, reference, w)
        setup = {"fmus": c1 - wall0, "loop_step_and_feedforward": c2 - c1,
                 "schedule_and_bounds": clock() - c2}
        run, why = _steps(w, step_fn, S, sched, reference, cfg, K, progress, clock() - wall0,
                          bounds, choice, profile)
        healthy = run.failed is None
    finally:
        # kept for the next run of this process (reset then), unless the run failed
        for inst in opened:
            POOL.release(inst, healthy)
    wall, cpu = clock() - wall0, time.thread_time() - cpu0
    if hasattr(reference, "finish"):
        reference.finish(run.k_done)
    res = _result(robot, reference, cfg, w, run, wall)
    _loop_factor(res.summary, run.time_split)
    # this thread's CPU time: unlike the wall time, not stretched by other processes
    # taking turns on the cores (a shared machine)
    res.summary["cpu_time_s"] = cpu
    res.summary["cpu_realtime_factor"] = res.summary["sim_time_s"] / cpu if cpu > 0 else math.inf
    res.summary.update(master="python" if why is not None else "compiled",
                       master_fallback=why, setup_split_s=setup)
    return res


def _steps(w: _Wiring, step_fn, S: dict, sched, reference, cfg: LoopConfig, K: int,
           progress: bool, t_setup: float, bounds, choice: str, profile: bool):
    """The communication steps, in C (:func:`softpcc.loop.compiled.run_loop`) or here
    (:func:`_run_loop`); returns the :class:`_Run` and why not C (None: C ran)."""
    from softpcc.loop import compiled as compiled_mod

    why = compiled_mod.fallback_reason(w, cfg, reference, S) if choice != "python" \
        else "asked for (master = python)"
    if why is not None and choice == "compiled":
        raise SoftPCCError(f"the compiled loop cannot run this loop: {why}")
    if why is None:
        return _Run(*compiled_mod.run_loop(w, step_fn, S, sched, cfg, K, progress, t_setup,
                                           bounds, BOUNDS_EVERY, profile)), None
    return _run_loop(w, step_fn, S, sched, reference, cfg, K, progress, t_setup, bounds), why


def _loop_step(robot: Robot, dyn, reference: Reference, cfg: LoopConfig, w: _Wiring):
    """The per-period native call (estimator + law) with its inputs set up.

    Returns the :class:`NativeFunction` (its outputs ``u`` and ``q_hat``
    bound into the frame) and its input buffers by name; with an offline
    reference, ``S["ref_rows"]`` holds every period's ``(q_d, qd_d, u_ff)``.
    """
    n = robot.n_ik * robot.n_segments
    h = cfg.step
    if dob_on(cfg):
        fun = loop_step_dob_function(robot, dyn, dob_delay_steps(cfg), task_space_on(cfg),
                                     cfg.ik_model, dob_lag_steps(cfg), cfg.prediction)
    else:
        fun = (loop_step_task_function(robot, dyn, cfg.ik_model) if task_space_on(cfg)
               else loop_step_function(robot, dyn))
    step_fn = NativeFunction(fun)
    S = {step_fn.function.name_in(i): b for i, b in enumerate(step_fn.inputs)}
    if task_space_on(cfg):
        S["ts_gain"][:] = cfg.task_space
        S["ts_dt"][:] = 1.0 / sensor_rates(cfg)[1]
        S["ts_h"][:] = h
    init = filter_setup(robot, cfg, reference.q[0])
    for name, value in init.items():
        S[name][:len(np.atleast_1d(value))] = value  # x: the observer's state follows
    if dob_on(cfg):
        from softpcc.loop.control import dob_initial_state

        S["dob"][:] = dob_parameters(cfg)
        S["x"][len(init["x"]):] = dob_initial_state(robot, dyn, dob_delay_steps(cfg),
                                                    reference.q[0], dob_lag_steps(cfg))
    if "age" in S:  # the model-based prediction: how old a sample is when the law takes it
        S["age"][:] = sample_ages(cfg)
    S["dt"][:] = 0.0  # no prediction before the first sample
    S["use_true"][:] = cfg.estimator == "true"
    S["kp"][:] = np.broadcast_to(cfg.controller.kp, (n,))
    S["kv"][:] = np.broadcast_to(cfg.controller.kv, (n,))
    S["p"][:] = dyn.p0
    step_fn.bind_output(1, w.frame[w.at["u"]])
    step_fn.bind_output(2, w.frame[w.at["q_hat"]])
    if getattr(reference, "fill", None) is None:
        if cfg.program is not None:  # an experiment: the program replaces the feedforward
            P = cfg.program
            u_ff = P[np.minimum(np.arange(reference.q.shape[0]), len(P) - 1)]
        else:
            u_ff = feedforward_pressures(robot, dyn, cfg.controller, reference.q, reference.qd,
                                         reference.qdd, h, dyn.p0)
        if cfg.feedforward_correction is not None:
            dc = np.asarray(cfg.feedforward_correction, float)
            m = min(len(dc), len(u_ff))
            u_ff = u_ff.copy()
            u_ff[:m] += dc[:m]
        ref_qd = reference.qd if cfg.controller.use_reference_rates else np.zeros_like(reference.q)
        rows = [reference.q, ref_qd, u_ff] + ([dob_reference_rows(reference, cfg)]
                                              if dob_on(cfg) else [])
        S = {**S, "ref_rows": np.hstack(rows)}
        if cfg.repetitive is not None:
            S["repetitive"] = _repetitive(robot, dyn, reference, cfg)
    elif cfg.program is not None or cfg.feedforward_correction is not None \
            or cfg.repetitive is not None or dob_on(cfg):
        raise SoftPCCError("a pressure program, a learned feedforward, repetitive control, "
                           "the disturbance observer or the model-based prediction "
                           "([estimator] prediction = \"model\") needs the IK up front "
                           "([ik] online = false)")
    return step_fn, S


def _repetitive(robot: Robot, dyn, reference: Reference, cfg: LoopConfig):
    """The :class:`softpcc.loop.learning.Repetitive` of ``cfg.repetitive`` (a dict)."""
    from softpcc.loop.learning import LearningLaw, Repetitive, inverse_model

    rc, h = cfg.repetitive, cfg.step
    lead = int(round((cfg.controller.preview + cfg.controller.lag) / h))
    law = LearningLaw(rc["gain"], lead, rc["bandwidth_hz"], h)
    start = int(np.ceil(cfg.transient / h))
    _, fps, latency = sensor_rates(cfg)
    return Repetitive(int(round(rc["period"] / h)), start, inverse_model(robot, dyn, reference.q),
                      law, dyn.n, camera=(robot, fps, latency))


def filter_setup(robot: Robot, cfg: LoopConfig, q0) -> dict:
    """The estimator's initial state and noise inputs for a loop starting at ``q0``
    (:func:`softpcc.loop.estimation.filter_inputs` with the loop's step and noise levels)."""
    # "direct": the sensors' reconstruction as it comes (unbounded process noise)
    accel = cfg.process_noise if cfg.estimator == "kalman" else 1e9
    return filter_inputs(robot, cfg.step, cfg.camera_std, cfg.imu_std, accel, q0=q0)


def sensor_rates(cfg: LoopConfig) -> tuple[float, float, float]:
    """The IMU's sample rate [Hz], the camera's frame rate [Hz] and latency [s] of a loop."""
    return (float(cfg.imu.get("sample_rate", 100.0)), float(cfg.camera.get("frame_rate", 30.0)),
            float(cfg.camera.get("latency", 1.0 / 30.0)))


def sample_ages(cfg: LoopConfig) -> tuple[float, float]:
    """[s] how old a camera frame and an IMU sample are, on average, when the estimator takes
    them (the model-based prediction's ``age``, :func:`softpcc.loop.estimation.filter_function`).

    A frame captured at ``c`` holds the plant's output at the start of the period holding
    ``c`` (half a period earlier on average), arrives ``latency`` later and is read at the
    next period's start (half a period later): ``latency + h``.  An IMU sample is read one
    period after the step that sampled it: ``h``.  (Measured on E1, noise on: with the IMU's
    age 0 the bending's estimate lags 4 ms, with ``h`` 0 ms; the camera's ``latency + h``
    against ``latency`` takes the observer's nominal cost at 2 rad/s from 1.6x to 1.17x,
    BENCHMARKS.md.)
    """
    return sensor_rates(cfg)[2] + cfg.step, cfg.step


@dataclass
class _Schedule:
    """Per communication step: does a sensor sample arrive, must a sensor FMU be stepped.

    Boolean arrays (K,): the C driver reads them as they are, the Python master as lists.
    """

    imu_new: np.ndarray
    cam_new: np.ndarray
    imu_due: np.ndarray
    cam_due: np.ndarray


def _sensor_schedule(cfg: LoopConfig, K: int) -> _Schedule:
    """When the sensors' samples arrive and when their FMUs must be stepped.

    A sampled output changes at its sample instants t = j / rate (camera:
    captured at j / fps, delivered ``latency`` later); the estimator takes a
    sample at the first step after it arrived.  Multi-rate stepping: a
    sensor FMU is stepped only over communication steps that contain one of
    its events, in one doStep from where it stands; its input at the event is
    the value of the step start, as with stepping every period (bit-identical
    results, checked by tests/test_cosim.py).
    """
    h = cfg.step
    tk = np.arange(K) * h

    def instants(rate, latency=0.0):
        j = np.arange(0, int(np.ceil((tk[-1] + h) * rate)) + 2)
        return j / rate + latency

    def arrivals(events):
        new = np.zeros(K, bool)
        idx = np.searchsorted(tk, events - 1e-9)  # first step at or after each event
        new[idx[idx < K]] = True
        new[0] = True
        return new

    def due(events):
        # an event in (t_k, t_k + h]: the FMU must be stepped over [t_k, t_k + h]
        d = np.zeros(K, bool)
        idx = np.searchsorted(tk + h, events - 1e-9)  # step whose end is at/after the event
        ok = (idx < K) & (events > tk[np.minimum(idx, K - 1)] + 1e-9)
        d[idx[ok]] = True
        return d if cfg.multirate else np.ones(K, bool)

    imu_rate, fps, lat = sensor_rates(cfg)
    imu_events = instants(imu_rate)
    cam_capture, cam_deliver = instants(fps), instants(fps, lat)
    return _Schedule(arrivals(imu_events), arrivals(cam_deliver), due(imu_events),
                     due(cam_capture) | due(cam_deliver))


@dataclass
class _Run:
    """What the loop recorded: the frames, how far it got, why it stopped, where time went."""

    rec: np.ndarray
    k_done: int
    failed: str | None
    time_split: dict


BOUNDS_EVERY = 125
"""Communication steps between two checks of the run's bounds (:func:`_bounds_check`): 0.5 s at 250 Hz, under 1 µs per step."""


def _bounds_check(robot: Robot, reference: Reference, w: _Wiring):
    """``check(y, k) -> message or None``: has the run left its bounds at step ``k``?

    A run stops when the plant's outputs are not finite, its tip is farther
    from the desired point than the robot is long (diverged), or a state
    leaves the model's range (:func:`softpcc.model.robot.state_range`:
    buckled, or driven beyond the stiffness law).
    """
    N, k_ik = robot.n_segments, robot.n_ik
    lo, hi, th = state_range(robot)
    L0 = np.array([s.L0 for s in robot.segments])
    length = robot.total_length
    n = len(w.snames) // 2
    o_tip = 2 * n
    P = reference.p
    # an online reference knows its lead-in's desired tip only after the run
    # (OnlineReference.finish): the tip error counts from the end of the lead-in
    k_err = getattr(reference, "n_lead", 0) if getattr(reference, "fill", None) is not None else 0

    y0 = 0 if w.plant_states else 2 * n  # an external plant may give no states

    def check(y, k, t):
        if not np.isfinite(y[y0:]).all():
            return f"plant outputs are not finite at t = {t:.6g} s (the loop diverged)"
        bad = _out_of_range(y[:n], t) if not y0 else None
        if bad:
            return bad
        err = float(np.linalg.norm(y[o_tip:o_tip + 3] - P[k])) if k >= k_err else 0.0
        if err > length:
            return (f"the loop diverged: tip error {err:.3g} m at t = {t:.6g} s, more than the "
                    f"robot's length {length:.3g} m")
        return None

    def _out_of_range(q, t):
        q = q.reshape(N, k_ik)
        theta = L0 * np.sqrt(np.sum(q[:, 1:] ** 2, axis=1))
        bad = np.flatnonzero((q[:, 0] < lo) | (q[:, 0] > hi) | (theta > th))
        if not bad.size:
            return None
        i = int(bad[0])
        return (f"segment {i + 1} left the model's range at t = {t:.6g} s (strain "
                f"{q[i, 0]:.3g}, allowed [{lo[i]:.3g}, {hi[i]:.3g}]; bending "
                f"{math.degrees(theta[i]):.4g} deg, allowed <= {math.degrees(th[i]):.4g} deg): "
                f"the robot buckled or the loop diverged")

    def screen(Y, ks):
        """The rows of ``Y`` (outputs at steps ``ks``) that ``check`` may refuse, at once.

        A superset (every threshold loosened by 1e-9 of itself): ``check`` itself
        decides on the rows flagged, so that its message and step are the same.
        """
        tol = 1e-9
        bad = ~np.isfinite(Y[:, y0:]).all(axis=1)
        if not y0:
            q = Y[:, :n].reshape(len(Y), N, k_ik)
            theta = L0 * np.sqrt(np.sum(q[:, :, 1:] ** 2, axis=2))
            bad |= ((q[:, :, 0] < lo + tol * np.abs(lo)) | (q[:, :, 0] > hi - tol * np.abs(hi))
                    | (theta > th * (1 - tol))).any(axis=1)
        err = np.linalg.norm(Y[:, o_tip:o_tip + 3] - P[ks], axis=1)
        return bad | ((err > length * (1 - tol)) & (ks >= k_err))
    check.screen = screen
    return check


def _run_loop(w: _Wiring, step_fn, S: dict, sched: _Schedule, reference: Reference,
              cfg: LoopConfig, K: int, progress: bool, t_setup: float, bounds=None) -> _Run:
    """The hot loop: read, estimate and control, record, write, step; K periods.

    Everything it touches is bound to locals first: the loop makes no
    Python-level FMU wrapper calls and no attribute look-ups it can avoid.
    """
    h = cfg.step
    N = len(w.end_names) // 3
    n = len(w.snames) // 2
    online = getattr(reference, "fill", None)
    plant, reg, imu, cam = w.plant, w.reg, w.imu, w.cam
    frame = w.frame
    x_next, u, q_hat = step_fn.outputs[:3]
    # the task-space outer loop: from the transient's end on, each camera frame's tip error
    task = task_space_on(cfg)
    if task:
        z_next, in_ts_z, in_ts_e, in_ts_new = step_fn.outputs[3], S["ts_z"], S["ts_e"], S["ts_new"]
        in_ts_p, in_ts_pre = S["ts_p_cap"], S["ts_pre"]
        n_lead = int(round(task_space_lead(cfg) / h))
        q_all, last = reference.q, len(reference.q) - 1
        cap_step = _capture_steps(cfg, K)
        k_task = int(np.ceil(cfg.transient / h))
        p_des = reference.p
    rec = np.full((K, frame.size), np.nan)
    bar = progress_mod.Bar(f"simulating {cfg.duration:g} s", K - 1) if progress else (lambda k: None)
    failed = None
    k_done = 0
    # Python bools: indexing a list is faster than an array in this loop
    imu_new, cam_new, imu_due, cam_due = (x.tolist() for x in (sched.imu_new, sched.cam_new,
                                                                sched.imu_due, sched.cam_due))
    rd_plant, rd_reg = plant.bind_read(w.y_sig), reg.bind_read(w.reg_out)
    rd_imu, rd_cam_m = imu.bind_read(w.imu_out), cam.bind_read(w.cam_out)
    rd_cam_v = cam.bind_read(w.cam_vis)  # the Boolean flags: fmi*GetBoolean, as 0.0 / 1.0

    def rd_cam():
        s_m = rd_cam_m()
        return s_m if s_m > 1 else max(s_m, rd_cam_v())
    wr_reg, wr_plant = reg.bind_write(w.reg_in), plant.bind_write(w.u_sig)
    wr_imu, wr_cam = imu.bind_write(w.imu_in), cam.bind_write(w.cam_in)
    st_plant, st_reg = plant.bind_step(), reg.bind_step()
    st_imu, st_cam = imu.bind_step(), cam.bind_step()
    # the whole plant block of the frame (w.y_sig may fill only its part after the states)
    y, p_del, ang = w.frame[w.at["y"]], w.reg_out.values, w.imu_out.values
    reg_v, u_v, imu_v, cam_v = w.reg_in.values, w.u_sig.values, w.imu_in.values, w.cam_in.values
    o_q, o_R, o_w, o_end = 0, 2 * n + 3, 2 * n + 12, 2 * n + 15
    sl_R, sl_w, sl_e = slice(o_R, o_R + 9), slice(o_w, o_w + 3), slice(o_end, o_end + 3 * N)
    sl_q, sl_qd = slice(o_q, o_q + n), slice(o_q + n, o_q + 2 * n)
    cam_m, cam_vis = w.cam_out.values, w.cam_vis.values
    in_x, in_markers, in_visible, in_rpy = S["x"], S["markers"], S["visible"], S["rpy"]
    in_new_cam, in_new_imu, in_dt = S["new_cam"], S["new_imu"], S["dt"]
    in_q_true, in_qd_true = S["q_true"], S["qd_true"]
    in_ref = S["ref"]
    ref_rows = S.get("ref_rows")
    rc = S.get("repetitive")
    rc_next = rc.next if rc is not None else K + 1  # the step after a period's end
    q_hat_rec = rec[:, w.at["q_hat"]]
    cam_rec = rec[:, w.at["cam"]]  # views: what the repetitive update reads
    use_true = cfg.estimator == "true"
    gain = float(cfg.regulator_gain)
    clock = time.perf_counter
    # wall time per part of the period: FMU get, loop-step inputs, loop step,
    # record, FMU set + doStep (Python floats: cheaper than numpy in the loop)
    t_get = t_in = t_law = t_rec = t_fmu = t_ref = 0.0
    t_loop0 = clock()
    t_imu = t_cam = 0.0  # where the multi-rate sensor FMUs stand
    read_imu = read_cam = True

    def fail(what, pairs, t):
        for inst, st in pairs:
            inst.check(what, st, t)

    for k in range(K):
        t = k * h
        c0 = clock()
        s1, s2 = rd_plant(), rd_reg()
        s3 = rd_imu() if read_imu else 0
        s4 = rd_cam() if read_cam else 0
        if s1 > 1 or s2 > 1 or s3 > 1 or s4 > 1:
            fail("get", ((plant, s1), (reg, s2), (imu, s3), (cam, s4)), t)
        c1 = clock()
        new_c = cam_new[k]
        if new_c:
            in_markers[:] = cam_m
            in_visible[:] = cam_vis
        in_new_cam[0] = new_c
        if task:
            m = cap_step[k] if new_c and k >= k_task and cam_vis[N - 1] > 0.5 else -1
            in_ts_new[0] = m >= 0
            j = max(1, min(k + n_lead, last - 1))
            in_ts_pre[:n] = q_all[j - 1]
            in_ts_pre[n:2 * n] = q_all[j]
            in_ts_pre[2 * n:] = q_all[j + 1]
            if m >= 0:
                in_ts_p[:] = p_des[m]
                np.subtract(p_des[m], cam_m[3 * N - 3:], out=in_ts_e)
        if imu_new[k]:
            in_rpy[:] = ang
        in_new_imu[0] = imu_new[k]
        if use_true:
            in_q_true[:] = y[sl_q]
            in_qd_true[:] = y[sl_qd]
        if online is None:
            in_ref[:] = ref_rows[k]
        else:  # the IK and feedforward of the points this step needs, now
            c_r = clock()
            try:
                in_ref[:] = online(k)
            except SoftPCCError as exc:
                failed = str(exc)
                break
            t_ref += clock() - c_r
        c2 = clock()
        step_fn.run()
        in_x[:] = x_next
        if task:
            in_ts_z[:] = z_next
        in_dt[0] = h
        c3 = clock()
        rec[k] = frame
        k_done = k + 1
        if k_done == rc_next:  # repetitive control: the next period's feedforward
            rc_next = rc(k_done, q_hat_rec, ref_rows, cam_rec)
        c4 = clock()
        t_get += c1 - c0
        t_in += c2 - c1
        t_law += c3 - c2
        t_rec += c4 - c3
        if k == K - 1:
            break
        if gain == 1.0:
            reg_v[:] = u
        else:  # the actual regulators deliver gain x the command (saturating after)
            np.multiply(u, gain, out=reg_v)
        u_v[:] = p_del
        try:
            s1, s2 = wr_reg(), wr_plant()
            if s1 > 1 or s2 > 1:
                fail("set", ((reg, s1), (plant, s2)), t)
            s1, s2 = st_plant(t, h), st_reg(t, h)
            if s1 > 1 or s2 > 1:
                fail("doStep", ((plant, s1), (reg, s2)), t)
            read_imu, read_cam = imu_due[k], cam_due[k]
            if read_imu:
                imu_v[:9] = y[sl_R]
                imu_v[9:12] = y[sl_w]  # world frame (the IMU's omega_frame = 1)
                s1 = wr_imu()
                s2 = st_imu(t_imu, t + h - t_imu)
                if s1 > 1 or s2 > 1:
                    fail("set/doStep", ((imu, s1), (imu, s2)), t)
                t_imu = t + h
            if read_cam:
                cam_v[:] = y[sl_e]
                s1 = wr_cam()
                s2 = st_cam(t_cam, t + h - t_cam)
                if s1 > 1 or s2 > 1:
                    fail("set/doStep", ((cam, s1), (cam, s2)), t)
                t_cam = t + h
        except SoftPCCError as exc:
            failed = str(exc)
            break
        t_fmu += clock() - c4
        if k % BOUNDS_EVERY == 0:
            # y still holds the outputs read at t_k (recorded above)
            failed = bounds(y, k, t) if bounds is not None else None
            if failed:
                break
            bar(k)
    if progress:
        bar.close()
    loop = clock() - t_loop0
    split = {"setup": t_setup, "fmu_get": t_get, "loop_inputs": t_in - t_ref,
             "reference_online": t_ref, "estimator_and_controller": t_law, "recording": t_rec,
             "fmu_set_and_step": t_fmu,
             "master_overhead": max(loop - (t_get + t_in + t_law + t_rec + t_fmu), 0.0)}
    return _Run(rec, k_done, failed, split)


def _result(robot: Robot, reference: Reference, cfg: LoopConfig, w: _Wiring, run: _Run,
            wall: float) -> CosimResult:
    """The recorded frames as named signals with units, and the run's summary."""
    kd, rec, at = run.k_done, run.rec, w.at
    n = len(w.snames) // 2
    N = len(w.end_names) // 3
    o_q, o_tip = 0, 2 * n
    snames, unames = w.snames, w.unames
    y = rec[:kd, at["y"]]
    signals = {
        "x_d": reference.p[:kd, 0], "y_d": reference.p[:kd, 1], "z_d": reference.p[:kd, 2],
        "x": y[:, o_tip], "y": y[:, o_tip + 1], "z": y[:, o_tip + 2],
    }
    signals["err"] = np.linalg.norm(y[:, o_tip:o_tip + 3] - reference.p[:kd], axis=1)
    # columns carry the names of the FMU variables they record (fmus/VARIABLES.md)
    cam_meas, cam_vis = fmi_build.camera_output_names(N)
    blocks = [(["q_d." + s for s in snames[:n]], reference.q[:kd]),
              (["q." + s for s in snames[:n]], y[:, o_q:o_q + n]),
              (["q_hat." + s for s in snames[:n]], rec[:kd, at["q_hat"]]),
              (["q." + s for s in snames[n:]], y[:, o_q + n:o_q + 2 * n]),
              ([u + "_cmd" for u in unames], rec[:kd, at["u"]]), (unames, rec[:kd, at["p"]]),
              (list(fmi_build.IMU_OUTPUTS[:3]), rec[:kd, at["imu"]]),
              (cam_meas + cam_vis, rec[:kd, at["cam"]])]
    if not w.plant_states:  # an external plant FMU without PCC states: no q.* columns
        blocks = [b for b in blocks if not b[0] or not b[0][0].startswith("q.")]
    for names, arr in blocks:
        for j, nm in enumerate(names):
            signals[nm] = arr[:, j]
    tt = np.arange(kd) * cfg.step
    units = _units(list(signals))
    summary = _summary(tt, signals["err"], cfg, wall, w.fmu_info, run.failed, signals, robot)
    summary["time_split_s"] = run.time_split
    if divergent(summary, robot):
        summary["failed"] = summary["failed"] or (
            f"the loop diverged: tip error {summary['max_error_m']:.3g} m, more than the "
            f"robot's length {robot.total_length:.3g} m")
    return CosimResult(tt, signals, units, summary)


def _loop_factor(summary: dict, split: dict) -> None:
    """``loop_wall_time_s`` and ``loop_realtime_factor``: the communication steps alone.

    ``wall_time_s`` (and ``realtime_factor``) count the whole :func:`simulate`: the
    FMUs' loading or reset, the feedforward, the result; the loop's figure counts only
    the steps (every part of ``time_split_s`` but ``setup``).
    """
    loop = sum(v for k, v in split.items() if k != "setup" and isinstance(v, float))
    summary["loop_wall_time_s"] = loop
    summary["loop_realtime_factor"] = summary["sim_time_s"] / loop if loop > 0 else math.inf


def divergent(summary: dict, robot: Robot) -> bool:
    """True when the recorded error shows a divergent loop (error beyond the robot's length)."""
    e = summary["max_error_m"]
    return not math.isfinite(e) or e > robot.total_length


def _units(cols) -> dict:
    out = {}
    for c in cols:
        if c.startswith("cam.") and c.endswith(".visible"):
            out[c] = "1"
        elif c in ("x_d", "y_d", "z_d", "x", "y", "z", "err") or c.startswith("cam.seg"):
            out[c] = "m"
        elif re.fullmatch(r"seg\d+\.p\d(_cmd)?", c):
            out[c] = "Pa"
        elif c.startswith("imu."):
            out[c] = "rad"
        elif c.endswith(".eps"):
            out[c] = "1"
        elif c.endswith("_dot"):
            out[c] = "1/s" if ".eps" in c else "1/(m.s)"
        else:
            out[c] = "1/m"
    return out


def _summary(t, err, cfg: LoopConfig, wall, fmus, failed, signals, robot) -> dict:
    sim = float(t[-1]) if len(t) else 0.0
    after = err[t >= min(cfg.transient, 0.5 * sim) - 1e-9] if len(t) else err
    u = np.stack([signals[c + "_cmd"] for c in names_mod.input_names(robot)], axis=1) \
        if len(t) else np.zeros((0, 1))
    sat = float(np.mean((u <= robot.p_min + 1.0) | (u >= robot.p_max - 1.0))) if u.size else 0.0
    return {
        "rms_error_m": float(np.sqrt(np.mean(after**2))) if after.size else math.nan,
        "rms_error_total_m": float(np.sqrt(np.mean(err**2))) if err.size else math.nan,
        "max_error_m": float(np.max(after)) if after.size else math.nan,
        "final_error_m": float(err[-1]) if err.size else math.nan,
        "transient_s": float(min(cfg.transient, 0.5 * sim)),
        "sim_time_s": sim,
        "wall_time_s": wall,
        "realtime_factor": sim / wall if wall > 0 else math.inf,
        "steps": int(len(t)),
        "saturated_fraction": sat,
        "fmus": fmus,
        "failed": failed,
    }
