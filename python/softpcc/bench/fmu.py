"""FMU benchmark: cost of one co-simulation ``doStep`` and of one model-exchange
derivative evaluation, called the way the orchestrator calls them.

Cases: the plant FMU for 1-4 segments, spatial and planar, and the
component FMUs a robot of N segments needs (pressure regulator with 3N
channels, camera with N markers, one IMU).  All FMI 2.0 by default (the
orchestrator's default; FMI 3.0 runs the same C code).

* ``doStep_us``: one ``fmi2DoStep`` at the communication step ``step_s``
  (4 ms, the 250 Hz loop), called through raw ctypes function pointers bound
  once (:meth:`softpcc.fmi.instance.Instance.bind_step`), from a Python loop
  of ``calls`` steps; the plant with constant bellow pressures (a bending
  step response from the straight pose, so the implicit solver works on a
  moving robot), the regulator with a commanded pressure step, the IMU and
  camera with a fixed pose.  Microseconds per call, median over ``repeats``
  fresh instances (instantiation is not timed).  All ``*_us`` figures are
  process CPU time per call (``time.process_time``: robust on a machine whose
  cores are shared); ``*_wall_us`` the wall-clock medians of the same runs.
* ``derivatives_us`` (plant): ``fmi2SetContinuousStates`` followed by
  ``fmi2GetDerivatives`` on a model-exchange instance in Continuous-Time Mode,
  raw ctypes, the state changing every call (each call re-evaluates; note
  that the FMU computes its outputs together with the derivatives).
* ``fmpy_doStep_us`` / ``fmpy_derivatives_us``: the same calls through FMPy's
  object API (``FMU2Slave.doStep``, ``FMU2Model.setContinuousStates`` +
  ``getDerivatives``) in the same process, with the ratio to the raw call.
* ``call_overhead_us``: a bound ``fmi2GetReal`` of zero variables
  (:meth:`Instance.bind_read`, the master loop's call path) from the same
  loop, i.e. what the Python loop and ctypes add to every figure above.
* ``step_error_rel`` (plant): the co-simulation's error at this step against
  a tight reference integration (:func:`softpcc.bench.accuracy.step_error`:
  0.5 s of the same bending step response), beside its time.

Targets (issue 3): one-segment plant ``doStep`` <= 20 us, four-segment <= 100 us;
(issue 14): <= 5 us and <= 50 us (four spatial segments) at unchanged accuracy.
"""

from __future__ import annotations

import os
import statistics
import subprocess
import tempfile
import time
from ctypes import CFUNCTYPE, c_double, c_int, c_size_t, c_void_p
from pathlib import Path

import numpy as np

from softpcc.model import dynamics as dy
from softpcc.model import plant as plant_mod
from softpcc.model import names as names_mod
from softpcc.fmi.build import build_component_fmu, build_plant_fmu
from softpcc.outputs import progress
from softpcc.fmi.instance import Instance, _raw
from softpcc.model.robot import make_robot

__all__ = ["run", "machine", "TARGETS_US"]

TARGETS_US = {1: 20.0, 4: 100.0}
"""Plant doStep targets [us] by number of segments."""

_SET_X = CFUNCTYPE(c_int, c_void_p, c_void_p, c_size_t)
_GET_DX = CFUNCTYPE(c_int, c_void_p, c_void_p, c_size_t)


def machine() -> dict:
    """CPU, cores, load, versions (of Python, NumPy, SciPy, CasADi, FMPy, gcc)."""
    from softpcc.bench import machine as _m
    import fmpy

    out = _m()
    out["fmpy"] = fmpy.__version__
    try:
        out["gcc"] = subprocess.run(["gcc", "--version"], capture_output=True, text=True,
                                    check=True).stdout.splitlines()[0]
    except (OSError, subprocess.CalledProcessError):
        out["gcc"] = "?"
    try:
        out["loadavg_1min_start"] = os.getloadavg()[0]
    except OSError:
        pass
    return out


def _median_us(samples, which: int = 1) -> float:
    """Median [us] of (wall, CPU) samples; ``which`` 0 wall, 1 CPU."""
    return float(statistics.median(s[which] for s in samples)) * 1e6


def _time_loop(fn, calls: int, h: float) -> tuple[float, float]:
    """(wall, CPU) seconds per call of ``fn(t, h)`` (raises on an error status)."""
    bad = 0
    w0, c0 = time.perf_counter(), time.process_time()
    for k in range(calls):
        bad |= fn(k * h, h)
    c1, w1 = time.process_time(), time.perf_counter()
    if bad > 1:
        raise RuntimeError(f"an FMU call returned status {bad}")
    return (w1 - w0) / calls, (c1 - c0) / calls


def _time_fmpy_steps(inst: Instance, calls: int, h: float) -> tuple[float, float]:
    step = inst.fmu.doStep
    w0, c0 = time.perf_counter(), time.process_time()
    for k in range(calls):
        step(k * h, h)
    c1, w1 = time.process_time(), time.perf_counter()
    return (w1 - w0) / calls, (c1 - c0) / calls


def _plant_start(robot) -> dict:
    """Constant bellow pressures: 12, -6, 3 kPa on every segment (bends ~30-60 deg)."""
    return dict(zip(names_mod.input_names(robot), np.tile((12e3, -6e3, 3e3), robot.n_segments)))


def _component_start(kind: str, n_seg: int) -> dict:
    if kind == "regulator":
        return {f"{u}_cmd": 10e3 * (1 + i % 3)
                for i, u in enumerate(names_mod.bellow_names(3 * n_seg), start=1)}
    if kind == "camera":
        ends = names_mod.segment_end_names(n_seg)
        return {nm: (0.01, -0.005, 0.06)[k % 3] * (k // 3 + 1) for k, nm in enumerate(ends)}
    # IMU: a tilted orientation and a small rate
    c, s = np.cos(0.3), np.sin(0.3)
    R = [c, 0, s, 0, 1, 0, -s, 0, c]
    out = dict(zip(names_mod.tip_rotation_names(), R))
    out.update(zip(names_mod.tip_angular_velocity_names(), (0.1, -0.2, 0.05)))
    return out


def _bench_cs(path: Path, start: dict, calls: int, repeats: int, h: float,
              fmpy_calls: int) -> dict:
    raw, fm, ovh = [], [], []
    for r in range(repeats):
        inst = Instance(path, f"bench{r}", "cs", parameters=start)
        try:
            raw.append(_time_loop(inst.bind_step(), calls, h))
            get = inst.bind_read(inst.signals([]))  # the master loop's call path
            ovh.append(_time_loop(lambda t, hh: get(), calls, h))
        finally:
            inst.free()
        inst = Instance(path, f"bench_fmpy{r}", "cs", parameters=start)
        try:
            fm.append(_time_fmpy_steps(inst, fmpy_calls, h))
        finally:
            inst.free()
    d, f = _median_us(raw), _median_us(fm)
    return {"doStep_us": d, "doStep_wall_us": _median_us(raw, 0),
            "doStep_min_us": min(s[1] for s in raw) * 1e6, "fmpy_doStep_us": f,
            "fmpy_ratio": f / d, "call_overhead_us": _median_us(ovh)}


def _bench_me(path: Path, start: dict, calls: int, repeats: int, fmpy_calls: int,
              robot) -> dict:
    n = dy.n_dof(robot)
    nx = 2 * n
    # 64 states cycled through: every segment strained by up to 5 % and bent by up to
    # 60 deg in a random direction, moving (rates up to 1 1/s and 10 rad/s)
    rng = np.random.default_rng(0)
    k = 2 if robot.planar else 3
    X = np.zeros((64, nx))
    for i, seg in enumerate(robot.segments):
        th = rng.uniform(-np.pi / 3, np.pi / 3, 64)
        ph = rng.uniform(0, 2 * np.pi, 64) if k == 3 else np.zeros(64)
        X[:, k * i] = rng.uniform(-0.05, 0.05, 64)
        X[:, k * i + 1] = th * np.cos(ph) / seg.L0
        if k == 3:
            X[:, k * i + 2] = th * np.sin(ph) / seg.L0
        X[:, n + k * i] = rng.uniform(-1, 1, 64)
        X[:, n + k * i + 1:n + k * i + k] = rng.uniform(-10, 10, (64, k - 1)) / seg.L0
    X = np.ascontiguousarray(X)
    raw, fm = [], []
    for r in range(repeats):
        inst = Instance(path, f"bench_me{r}", "me", parameters=start)
        try:
            v2 = inst.fmi_version == 2
            dll = inst.fmu.dll
            setx = _raw(dll, "fmi2SetContinuousStates" if v2 else "fmi3SetContinuousStates", _SET_X)
            getdx = _raw(dll, "fmi2GetDerivatives" if v2 else "fmi3GetContinuousStateDerivatives",
                         _GET_DX)
            hd = inst._h
            dx = np.zeros(nx)
            pdx = dx.ctypes.data
            ptrs = [X[i].ctypes.data for i in range(len(X))]
            m = len(ptrs)
            bad = 0
            w0, c0 = time.perf_counter(), time.process_time()
            for k in range(calls):
                bad |= setx(hd, ptrs[k % m], nx)
                bad |= getdx(hd, pdx, nx)
            c1, w1 = time.process_time(), time.perf_counter()
            raw.append(((w1 - w0) / calls, (c1 - c0) / calls))
            if bad > 1 or not np.all(np.isfinite(dx)):
                raise RuntimeError(f"{path.name}: derivative evaluation failed")
            # FMPy's object API on the same instance
            fmu = inst.fmu
            xs = [(c_double * nx)(*x) for x in X]
            dxc = (c_double * nx)()
            if v2:
                sx, gd = fmu.setContinuousStates, fmu.getDerivatives
            else:
                sx = fmu.setContinuousStates
                gd = fmu.getContinuousStateDerivatives
            w0, c0 = time.perf_counter(), time.process_time()
            for k in range(fmpy_calls):
                sx(xs[k % m], nx)
                gd(dxc, nx)
            c1, w1 = time.process_time(), time.perf_counter()
            fm.append(((w1 - w0) / fmpy_calls, (c1 - c0) / fmpy_calls))
        finally:
            inst.free()
    dr, f = _median_us(raw), _median_us(fm)
    return {"derivatives_us": dr, "derivatives_wall_us": _median_us(raw, 0),
            "fmpy_derivatives_us": f, "fmpy_derivatives_ratio": f / dr}


def run(step: float = 0.004, calls: int = 2000, repeats: int = 5,
        segments=(1, 2, 3, 4), fmi_version: int = 2, out_dir=None,
        fmpy_calls: int | None = None, accuracy: bool = True) -> dict:
    """Run the FMU benchmark (module docstring).

    Parameters
    ----------
    step : float
        Communication step of ``doStep`` [s].
    calls : int
        Calls per repeat (>= 2000 for the recorded figures).
    repeats : int
        Repeats (fresh instances); the figures are medians.
    segments : iterable of int
        Robot sizes.
    fmi_version : {2, 3}
    out_dir : path, optional
        Where the FMUs are built (default a temporary directory; the builder's
        cache makes repeated runs cheap; the first build of a 4-segment plant
        takes ~30 s of gcc).
    fmpy_calls : int, optional
        Calls of the FMPy baseline per repeat (default ``calls``).
    accuracy : bool
        Also measure each plant's ``step_error_rel`` (a few seconds per plant).

    Returns
    -------
    dict
        ``{"machine", "step_s", "calls", "repeats", "fmi_version", "targets_us",
        "cases": [{"case", "fmu", "kind", "segments", "planar", "doStep_us",
        "derivatives_us", "fmpy_doStep_us", ...}], "targets_met"}``; ``targets_met``
        per plant layout of 1 and 4 segments.
    """
    fmpy_calls = fmpy_calls or calls
    mach = machine()
    cases = []
    with tempfile.TemporaryDirectory(prefix="softpcc_bench_fmu_") as tmp:
        out = Path(out_dir) if out_dir else Path(tmp)
        n_cases = 2 * len(segments) + 2 * len(segments) + 1
        for n in segments:
            for planar in (False, True):
                robot = make_robot(n, planar=planar)
                progress.message(f"bench fmu: case {len(cases) + 1} of {n_cases}, plant "
                                 f"{robot.layout} (build if not cached, then {repeats} x {calls} "
                                 f"doStep and derivative calls)")
                path = build_plant_fmu(plant_mod.plant_model(robot), out, fmi_version)
                start = _plant_start(robot)
                c = {"case": f"plant {robot.layout}", "fmu": path.stem, "kind": "plant",
                     "segments": n, "planar": planar}
                c.update(_bench_cs(path, start, calls, repeats, step, fmpy_calls))
                c.update(_bench_me(path, start, calls, repeats, fmpy_calls, robot))
                if accuracy:
                    from softpcc.bench.accuracy import step_error
                    c.update(step_error(path, robot, start, step))
                cases.append(c)
        comps = [("regulator", n, 3 * n) for n in segments] + \
                [("camera", n, n) for n in segments] + [("imu", 1, 1)]
        for kind, n, ch in comps:
            progress.message(f"bench fmu: case {len(cases) + 1} of {n_cases}, {kind} {ch}")
            path = build_component_fmu(kind, ch, out, fmi_version)
            c = {"case": f"{kind} {ch}", "fmu": path.stem, "kind": kind, "segments": n,
                 "channels": ch, "derivatives_us": None}
            c.update(_bench_cs(path, _component_start(kind, n), calls, repeats, step,
                               fmpy_calls))
            cases.append(c)
    try:
        mach["loadavg_1min_end"] = os.getloadavg()[0]
    except OSError:
        pass
    met = {}
    for c in cases:
        target = TARGETS_US.get(c["segments"]) if c["kind"] == "plant" else None
        if target is not None:
            layout = f"{c['segments']}seg{'2d' if c['planar'] else '3d'}"
            met[f"plant_{layout}_doStep_le_{target:g}us"] = c["doStep_us"] <= target
    return {"machine": mach, "step_s": step, "calls": calls, "repeats": repeats,
            "fmi_version": fmi_version, "targets_us": {str(k): v for k, v in TARGETS_US.items()},
            "cases": cases, "targets_met": met}
