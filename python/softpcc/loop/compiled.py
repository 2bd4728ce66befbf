"""The closed loop's communication steps in C: one crossing from Python per block of steps.

:func:`softpcc.loop.master.simulate` runs the standard wiring (plant, regulator,
IMU and camera FMUs in co-simulation, the compiled estimator + law) here: the C
driver ``compiled_loop.c`` does, step for step, what the Python master's hot loop
(:func:`softpcc.loop.master._run_loop`) does -- read the FMUs, route the loop's
inputs, call the loop step (the CasADi function compiled by :mod:`softpcc.native`,
through its pointer), record the frame into the preallocated record, write the
inputs and ``doStep`` every FMU (the FMUs' own ``fmi2GetReal``/``fmi2SetReal``/
``fmi2DoStep``, the camera's Boolean flags by ``fmi2GetBoolean``, or their FMI 3
counterparts, called through the already loaded libraries' pointers).  It works on the
very buffers the Python master uses, with the same floating-point operations in the
same order, so both give the same results
bit for bit (``tests/test_compiled_loop.py``, every scenario in ``scenarios/``).

Python keeps what is not a step: the run's bounds check (the master's own, on the
outputs recorded at every :data:`softpcc.loop.master.BOUNDS_EVERY`-th step, after each
block: the whole run without a progress bar, :data:`BLOCK_PROGRESS` steps with one),
the progress bar and the failure messages.

What the C driver does not do, the Python master does (:func:`fallback_reason` says
why, ``summary["master"]`` which one ran): an IK reference solved during the run,
repetitive control, model exchange (the master's integrator), and any wiring other
than the standard one.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import time
from ctypes import POINTER, Structure, c_double, c_longlong, c_void_p
from pathlib import Path

import numpy as np

from softpcc.errors import SoftPCCError
from softpcc.outputs import progress as progress_mod

SOURCE = Path(__file__).with_name("compiled_loop.c")
"""The C driver's source (compiled once per source, flags and compiler into the native cache)."""

FLAGS = ("-O2", "-ffp-contract=off", "-fno-fast-math")
"""No contraction into fused multiply-adds: every operation rounds as in the Python loop."""

MASTERS = ("auto", "compiled", "python")
"""``simulate(master=...)``: the C driver when it can (``auto``), always (``compiled``:
an error where it cannot), or the Python master."""

PROFILE_SLOTS = ("fmu_get.plant", "fmu_get.regulator", "fmu_get.imu", "fmu_get.camera",
                 "loop_inputs", "estimator_and_controller", "recording",
                 "fmu_set.regulator", "fmu_set.plant", "fmu_step.plant", "fmu_step.regulator",
                 "fmu_set.imu", "fmu_step.imu", "fmu_set.camera", "fmu_step.camera", "routing")
"""The C driver's profile, in the order of its ``times`` (seconds, summed over the run)."""

BLOCK_PROGRESS = 1250
"""Steps between two updates of the progress bar (5 s at 250 Hz); without a bar, one block."""

_ERR_WHAT = {1: "get", 2: "set", 3: "doStep", 4: "set/doStep", 5: "set/doStep"}


class _Fmu(Structure):
    _fields_ = [("inst", c_void_p), ("get", c_void_p), ("set", c_void_p), ("step", c_void_p),
                ("version", c_longlong)]


class _Sig(Structure):
    _fields_ = [("vr", c_void_p), ("n", c_longlong), ("v", c_void_p)]


class _Loop(Structure):
    """The C driver's ``Loop`` (compiled_loop.c), field for field."""

    _fields_ = ([("fmu", _Fmu * 4), ("rd", _Sig * 4), ("wr", _Sig * 4)]
                + [(nm, c_void_p) for nm in ("law", "arg", "res", "iw", "w")]
                + [(nm, c_void_p) for nm in ("in_x", "in_markers", "in_visible", "in_rpy",
                                             "in_new_cam", "in_new_imu", "in_dt", "in_q_true",
                                             "in_qd_true", "in_ref", "x_next", "u")]
                + [(nm, c_longlong) for nm in ("nx", "n_end", "nq", "nref", "nu")]
                + [(nm, c_void_p) for nm in ("ref_rows", "imu_new", "cam_new", "imu_due",
                                             "cam_due", "frame")]
                + [("nframe", c_longlong), ("rec", c_void_p)]
                + [(nm, c_longlong) for nm in ("o_R", "o_w", "o_end", "use_true", "K", "profile")]
                + [("gain", c_double), ("h", c_double), ("t_imu", c_double), ("t_cam", c_double)]
                + [(nm, c_longlong) for nm in ("read_imu", "read_cam", "k_done", "err", "err_k")]
                + [("status", c_longlong * 4), ("times", c_double * len(PROFILE_SLOTS)),
                   ("calls_imu", c_longlong), ("calls_cam", c_longlong),
                   ("get_bool", c_void_p), ("cam_vis", _Sig), ("vis_raw", c_void_p)])


@functools.lru_cache(maxsize=1)
def library() -> ctypes.CDLL:
    """The compiled C driver (built into the native cache on first use)."""
    from softpcc import native

    src = SOURCE.read_text()
    key = hashlib.sha256("\0".join((src, " ".join(FLAGS), native.compiler_id()))
                         .encode()).hexdigest()[:16]
    so = native.cache_dir() / f"spcc_compiled_loop_{key}.so"
    if not so.exists():
        native.build_shared_library(SOURCE, so, FLAGS)
    lib = ctypes.CDLL(str(so))
    lib.spcc_loop_run.argtypes = [POINTER(_Loop), c_longlong, c_longlong]
    lib.spcc_loop_run.restype = ctypes.c_int
    lib.spcc_loop_clock_cost.argtypes = [c_longlong]
    lib.spcc_loop_clock_cost.restype = c_double
    return lib


def fallback_reason(w, cfg, reference, S: dict) -> str | None:
    """Why the C driver cannot run this loop (None: it can).

    Parameters
    ----------
    w : softpcc.loop.wiring._Wiring
        The opened FMUs and their signals.
    cfg : LoopConfig
    reference : Reference or OnlineReference
    S : dict
        The loop step's input buffers (:func:`softpcc.loop.master._loop_step`).
    """
    from softpcc.fmi.instance import Instance
    from softpcc.loop.wiring import _Wiring

    if any(float(g) != 0.0 for g in cfg.task_space):
        return "the task-space outer loop ([controller] task_kp, task_ki: its frames in Python)"
    if getattr(reference, "fill", None) is not None:
        return "the IK reference is solved during the run ([ik] online = true)"
    if S.get("repetitive") is not None:
        return "repetitive control (its correction is learnt in Python between periods)"
    if cfg.interface != "cs":
        return "model exchange (the master integrates the plant in Python)"
    if w.fmu_info.get("plant", {}).get("external") or not w.plant_states:
        return "an external plant FMU ([plant] fmu: the Python master wires it by name)"
    if type(w) is not _Wiring or not all(
            type(i) is Instance for i in (w.plant, w.reg, w.imu, w.cam)):
        return "a wiring other than the standard plant, regulator, IMU and camera FMUs"
    if S.get("ref_rows") is None:
        return "no reference table"
    return None


def _fmu(inst) -> _Fmu:
    names = (("fmi2GetReal", "fmi2SetReal", "fmi2DoStep") if inst.fmi_version == 2
             else ("fmi3GetFloat64", "fmi3SetFloat64", "fmi3DoStep"))
    return _Fmu(inst._h, *(inst.function_address(nm) for nm in names), inst.fmi_version)


def _sig(sig) -> _Sig:
    return _Sig(sig.vr_ptr, sig.n, sig.val_ptr)


def _ptr(a: np.ndarray) -> int:
    if not a.flags.c_contiguous:
        raise AssertionError("compiled loop: buffers must be contiguous")
    return a.ctypes.data


class CompiledLoop:
    """The C driver bound to one run's FMUs, loop step and record.

    Parameters
    ----------
    w : softpcc.loop.wiring._Wiring
    step_fn : softpcc.native.NativeFunction
        The loop step (estimator + law) with its outputs bound into the frame.
    S : dict
        Its input buffers by name, ``ref_rows`` (K + preview, 2n + nu).
    sched : softpcc.loop.master._Schedule
    cfg : LoopConfig
    K : int
        Communication steps.
    profile : bool
        Time every FMU call and every part of the step in C (adds two clock reads a
        part, :func:`clock_cost`).
    """

    def __init__(self, w, step_fn, S: dict, sched, cfg, K: int, profile: bool = False):
        N = len(w.end_names) // 3
        n = len(w.snames) // 2
        frame = w.frame
        self.rec = np.full((K, frame.size), np.nan)
        ref_rows = np.ascontiguousarray(S["ref_rows"], dtype=np.float64)
        # the schedule's bool arrays as the bytes (0/1) the C side reads: no copy
        flags = [np.ascontiguousarray(x, dtype=bool).view(np.uint8)
                 for x in (sched.imu_new, sched.cam_new, sched.imu_due, sched.cam_due)]
        x_next, u, _ = step_fn.outputs
        L = _Loop()
        for i, inst in enumerate((w.plant, w.reg, w.imu, w.cam)):
            L.fmu[i] = _fmu(inst)
        for i, sig in enumerate((w.y_sig, w.reg_out, w.imu_out, w.cam_out)):
            L.rd[i] = _sig(sig)
        for i, sig in enumerate((w.u_sig, w.reg_in, w.imu_in, w.cam_in)):
            L.wr[i] = _sig(sig)
        # the camera's visibility flags are Booleans: its own Boolean getter, its raw buffer
        L.get_bool = w.cam.function_address("fmi2GetBoolean" if w.cam.fmi_version == 2
                                            else "fmi3GetBoolean")
        L.cam_vis, L.vis_raw = _sig(w.cam_vis), w.cam_vis.raw_ptr
        L.law, L.arg, L.res, L.iw, L.w = step_fn.raw_pointers()
        for nm in ("x", "markers", "visible", "rpy", "new_cam", "new_imu", "dt", "q_true",
                   "qd_true", "ref"):
            setattr(L, "in_" + nm, _ptr(S[nm]))
        L.x_next, L.u = _ptr(x_next), _ptr(u)
        L.nx, L.n_end, L.nq, L.nref, L.nu = x_next.size, N, n, S["ref"].size, u.size
        if ref_rows.shape[1] != S["ref"].size or ref_rows.shape[0] < K:
            raise AssertionError("compiled loop: the reference table does not fit the run")
        L.ref_rows = _ptr(ref_rows)
        L.imu_new, L.cam_new, L.imu_due, L.cam_due = (_ptr(f) for f in flags)
        L.frame, L.nframe, L.rec = _ptr(frame), frame.size, _ptr(self.rec)
        L.o_R, L.o_w, L.o_end = 2 * n + 3, 2 * n + 12, 2 * n + 15
        L.use_true, L.K, L.profile = cfg.estimator == "true", K, bool(profile)
        L.gain, L.h = float(cfg.regulator_gain), float(cfg.step)
        L.t_imu = L.t_cam = 0.0
        L.read_imu = L.read_cam = 1
        self.L = L
        # every buffer the C side points into stays alive as long as this object
        self._keep = (ref_rows, flags, step_fn, w, S)
        self._run = library().spcc_loop_run
        self._ref = ctypes.byref(L)

    def steps(self, k0: int, k1: int) -> int:
        """Run steps ``k0 .. k1 - 1`` in C; returns 0 or the failure's code (``L.err``)."""
        return self._run(self._ref, k0, k1)

    def profile(self) -> dict:
        """The C driver's time per part of the step [s], summed over the steps run."""
        return dict(zip(PROFILE_SLOTS, list(self.L.times)))

    def failure(self, w, t: float):
        """Raise the Python master's error for the failure the C driver reported."""
        L = self.L
        st = list(L.status)
        if L.err == 6:
            raise SoftPCCError("native function spcc_loop_step failed")
        pairs = {1: ((w.plant, st[0]), (w.reg, st[1]), (w.imu, st[2]), (w.cam, st[3])),
                 2: ((w.reg, st[0]), (w.plant, st[1])), 3: ((w.plant, st[0]), (w.reg, st[1])),
                 4: ((w.imu, st[0]), (w.imu, st[1])), 5: ((w.cam, st[0]), (w.cam, st[1]))}
        for inst, s in pairs[int(L.err)]:
            inst.check(_ERR_WHAT[int(L.err)], s, t)
        raise AssertionError(f"compiled loop: failure {L.err} without a failing status")


def clock_cost() -> float:
    """Seconds one clock read costs the C driver (what profiling adds per part)."""
    return float(library().spcc_loop_clock_cost(100000))


def run_loop(w, step_fn, S: dict, sched, cfg, K: int, progress: bool, t_setup: float,
             bounds, bounds_every: int, profile: bool = False) -> tuple:
    """The hot loop in C, in blocks, the bounds checked after each.

    The same steps, checks and failures as :func:`softpcc.loop.master._run_loop`: a
    failed ``get`` (or a failing loop step) raises, a failed ``set``/``doStep`` ends
    the run with ``failed`` set, and the run ends at the first step ``k`` with
    ``k % bounds_every == 0`` whose recorded outputs ``bounds(y, k, t)`` refuses
    (``bounds.screen`` finds the candidates of a block at once).

    Returns
    -------
    tuple
        ``(record, steps recorded, failed or None, time split)``.
    """
    clock = time.perf_counter
    c0 = clock()
    loop = CompiledLoop(w, step_fn, S, sched, cfg, K, profile)
    c1 = clock()
    h = cfg.step
    bar = progress_mod.Bar(f"simulating {cfg.duration:g} s", K - 1) if progress else (lambda k: None)
    # long blocks (the progress bar's, when there is one); the bounds are checked after
    # each block on the recorded outputs (``bounds.screen`` at once, then ``bounds`` on
    # the rows it flags): the same steps and messages as checking between the steps,
    # the record cut after the failing one (the FMUs' steps past it are discarded)
    block = BLOCK_PROGRESS if progress else K
    y_cols = w.at["y"]
    failed = None
    t_c = 0.0
    k0 = 0
    while k0 < K:
        k1 = min(K, k0 + block)
        c_a = clock()
        err = loop.steps(k0, k1)
        t_c += clock() - c_a
        limit = int(loop.L.err_k) if err else k1  # the steps whose set + doStep succeeded
        checks = np.arange(-(-k0 // bounds_every) * bounds_every, min(limit, K - 1), bounds_every)
        if bounds is not None and checks.size:
            flagged = checks[bounds.screen(loop.rec[checks, y_cols], checks)]
            for k in flagged:
                failed = bounds(np.ascontiguousarray(loop.rec[k, y_cols]), int(k), int(k) * h)
                if failed:
                    loop.L.k_done = int(k) + 1
                    break
            if failed:
                break
        if err:
            k = int(loop.L.err_k)
            if err in (1, 6):
                loop.failure(w, k * h)  # raises, as the Python master does
            try:
                loop.failure(w, k * h)
            except SoftPCCError as exc:
                failed = str(exc)
            break
        bar(k1 - 1)
        k0 = k1
    if progress:
        bar.close()
    total = clock() - c0
    split = {"setup": t_setup + (c1 - c0), "compiled_steps": t_c,
             "python_between_blocks": max(total - (c1 - c0) - t_c, 0.0)}
    if profile:
        split["compiled_profile"] = loop.profile()
        split["compiled_calls"] = {"imu": int(loop.L.calls_imu), "camera": int(loop.L.calls_cam)}
    return loop.rec, int(loop.L.k_done), failed, split


def master_choice(master: str | None) -> str:
    """The master asked for: ``master``, else ``$SOFTPCC_MASTER``, else ``auto`` (:data:`MASTERS`)."""
    m = master or os.environ.get("SOFTPCC_MASTER") or "auto"
    if m not in MASTERS:
        raise SoftPCCError(f"master {m!r} unknown; allowed: {', '.join(MASTERS)}")
    return m
