"""Robustness of the FMI layer: errors are returned and logged, never crash.

Uses fmpy's low-level FMU2Slave/FMU2Model/FMU3Slave/FMU3Model classes.
"""

from __future__ import annotations

import ctypes
import math
import resource
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from fmpy import extract, read_model_description
from fmpy.fmi1 import FMICallException
from fmpy.fmi2 import FMU2Model, FMU2Slave
from fmpy.fmi3 import FMU3Model, FMU3Slave

sys.path.insert(0, str(Path(__file__).parent))
from toy_model import LogRecorder, built_fmu  # noqa: E402

from softpcc.fmi.build import IMU_OUTPUTS  # noqa: E402

_UNZIPPED: dict = {}


def _open(kind, version, n=1, me=False, log=None, name="inst"):
    """Instantiate a test FMU with a recording logger; returns (fmu, vrs, log)."""
    key = (kind, version, n)
    if key not in _UNZIPPED:
        path = built_fmu(kind, version, n)
        _UNZIPPED[key] = (extract(str(path)), read_model_description(str(path)))
    d, md = _UNZIPPED[key]
    log = log or LogRecorder()
    cls = {(2, False): FMU2Slave, (2, True): FMU2Model, (3, False): FMU3Slave,
           (3, True): FMU3Model}[(version, me)]
    ident = (md.modelExchange if me else md.coSimulation).modelIdentifier
    fmu = cls(guid=md.guid, unzipDirectory=d, modelIdentifier=ident, instanceName=name)
    if version == 2:
        fmu.instantiate(callbacks=log.fmi2_callbacks())
    else:
        fmu.instantiate(logMessage=log.fmi3_logger())
    vrs = {v.name: v.valueReference for v in md.modelVariables}
    return fmu, vrs, log


def _init(fmu, version, t0=0.0):
    if version == 2:
        fmu.setupExperiment(startTime=t0)
        fmu.enterInitializationMode()
        fmu.exitInitializationMode()
    else:
        fmu.enterInitializationMode(startTime=t0)
        fmu.exitInitializationMode()


def _set(fmu, version, vrs, values):
    if version == 2:
        fmu.setReal(vrs, values)
    else:
        fmu.setFloat64(vrs, values)


def _get(fmu, version, vrs):
    return fmu.getReal(vrs) if version == 2 else fmu.getFloat64(vrs)


def _step(fmu, t, h):
    return fmu.doStep(t, h)


def _expect_error(log, call, *args):
    n = len(log.errors())
    with pytest.raises(FMICallException):
        call(*args)
    assert len(log.errors()) > n, "no message reached the logger"
    return log.errors()[-1]


VERSIONS = (2, 3)


@pytest.mark.parametrize("version", VERSIONS)
@pytest.mark.parametrize("kind,n", [("plant", 1), ("regulator", 2), ("imu", 1), ("camera", 1)])
def test_invalid_value_reference(kind, n, version):
    fmu, vrs, log = _open(kind, version, n)
    msg = _expect_error(log, _get, fmu, version, [99999])
    assert "99999" in msg
    _expect_error(log, _set, fmu, version, [99999], [1.0])
    fmu.freeInstance()


@pytest.mark.parametrize("version", VERSIONS)
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_input_rejected(version, bad):
    fmu, vrs, log = _open("regulator", version, 2)
    _init(fmu, version)
    _expect_error(log, _set, fmu, version, [vrs["seg1.p1_cmd"]], [bad])
    # the instance stays usable
    _set(fmu, version, [vrs["seg1.p1_cmd"]], [1e4])
    _step(fmu, 0.0, 0.5)
    assert _get(fmu, version, [vrs["seg1.p1"]])[0] > 0
    fmu.terminate()
    fmu.freeInstance()


@pytest.mark.parametrize("version", VERSIONS)
def test_calls_in_wrong_state(version):
    fmu, vrs, log = _open("plant", version)
    _expect_error(log, _step, fmu, 0.0, 0.1)                 # before initialization
    if version == 2:
        fmu.setupExperiment(startTime=0.0)
        fmu.enterInitializationMode()
        _expect_error(log, _step, fmu, 0.0, 0.1)             # in initialization mode
        fmu.exitInitializationMode()
    else:
        fmu.enterInitializationMode(startTime=0.0)
        _expect_error(log, _step, fmu, 0.0, 0.1)
        fmu.exitInitializationMode()
    _expect_error(log, _set, fmu, version, [vrs["n_states"]], [3.0])   # a constant
    _expect_error(log, _set, fmu, version, [vrs.get("time", 0)], [1.0])  # the independent
    # (value reference 0; FMI 2 descriptions leave it implicit)
    _expect_error(log, _set, fmu, version, [vrs["angle"]], [1.0])      # an output
    _expect_error(log, _set, fmu, version, [vrs["theta"]], [1.0])      # a state after init
    _expect_error(log, _step, fmu, 0.5, 0.1)                 # wrong communication point
    _step(fmu, 0.0, 0.1)
    fmu.terminate()
    _expect_error(log, _step, fmu, 0.1, 0.1)                 # after terminate
    fmu.freeInstance()


@pytest.mark.parametrize("version", VERSIONS)
def test_fixed_parameter_after_init_rejected(version):
    fmu, vrs, log = _open("regulator", version, 1)
    _init(fmu, version)
    _expect_error(log, _set, fmu, version, [vrs["delay"]], [0.1])      # fixed
    _set(fmu, version, [vrs["tau"]], [0.05])                            # tunable: fine
    fmu.terminate()
    fmu.freeInstance()


@pytest.mark.parametrize("version", VERSIONS)
@pytest.mark.parametrize("kind,name,value", [("plant", "L", 0.0), ("plant", "L", 100.0),
                                             ("plant", "h_max", -1.0),
                                             ("regulator", "tau", 0.0),
                                             ("regulator", "order", 3.0),
                                             ("imu", "noise_std", -0.1),
                                             ("camera", "fov_type", 2.0)])
def test_out_of_range_parameter(kind, name, value, version):
    fmu, vrs, log = _open(kind, version, 1)
    msg = _expect_error(log, _set, fmu, version, [vrs[name]], [value])
    assert name in msg
    fmu.freeInstance()


@pytest.mark.parametrize("version", VERSIONS)
def test_inconsistent_parameters_fail_initialization(version):
    fmu, vrs, log = _open("regulator", version, 1)
    _set(fmu, version, [vrs["p_min"], vrs["p_max"]], [1e4, -1e4])
    if version == 2:
        fmu.setupExperiment(startTime=0.0)
    with pytest.raises(FMICallException):
        if version == 2:
            fmu.enterInitializationMode()
        else:
            fmu.enterInitializationMode(startTime=0.0)
        fmu.exitInitializationMode()
    assert any("p_min" in m for m in log.errors())
    fmu.reset()                          # reset recovers the instance
    _init(fmu, version)
    fmu.terminate()
    fmu.freeInstance()


@pytest.mark.parametrize("version", VERSIONS)
def test_failed_integration_step_then_reset(version):
    fmu, vrs, log = _open("plant", version)
    _set(fmu, version, [vrs["step_tol"]], [0.0])   # no residual is small enough
    _init(fmu, version)
    msg = _expect_error(log, _step, fmu, 0.0, 0.01)
    assert "residual" in msg and "halving" in msg
    _expect_error(log, _step, fmu, 0.0, 0.01)      # the instance stays failed ...
    fmu.reset()                                    # ... until reset
    _init(fmu, version)
    t = 0.0
    for _ in range(10):
        _step(fmu, t, 0.01)
        t += 0.01
    assert np.isfinite(_get(fmu, version, [vrs["angle"]])[0])
    fmu.terminate()
    fmu.freeInstance()


def _run_plant(fmu, version, vrs, n=50, h=0.01, u=0.0):
    _set(fmu, version, [vrs["u"]], [u])
    out, t = [], 0.0
    for _ in range(n):
        _step(fmu, t, h)
        t += h
        out.append(_get(fmu, version, [vrs["angle"]])[0])
    return np.array(out)


@pytest.mark.parametrize("version", VERSIONS)
def test_reset_and_reinitialisation_reproduce(version):
    fmu, vrs, log = _open("plant", version)
    _init(fmu, version)
    a = _run_plant(fmu, version, vrs)
    fmu.terminate()
    fmu.reset()
    _init(fmu, version)
    b = _run_plant(fmu, version, vrs)
    np.testing.assert_array_equal(a, b)
    # a changed start value after reset takes effect
    fmu.terminate()
    fmu.reset()
    _set(fmu, version, [vrs["theta_start"]], [0.2])          # the initial-state parameter
    _init(fmu, version)
    c = _run_plant(fmu, version, vrs)
    assert abs(c[0] - 0.2) < 0.01
    fmu.terminate()
    fmu.freeInstance()
    assert not log.errors()


@pytest.mark.parametrize("version", VERSIONS)
def test_instances_side_by_side(version):
    """Several instances in one process keep separate states (no globals)."""
    a, vrs, _ = _open("plant", version, name="a")
    b, _, _ = _open("plant", version, name="b")
    _init(a, version)
    _set(b, version, [vrs["L"]], [2.0])
    _init(b, version)
    ra, rb = [], []
    t = 0.0
    for _ in range(30):                 # interleaved
        _step(a, t, 0.01)
        _step(b, t, 0.01)
        t += 0.01
        ra.append(_get(a, version, [vrs["angle"]])[0])
        rb.append(_get(b, version, [vrs["angle"]])[0])
    c, _, _ = _open("plant", version, name="c")
    _init(c, version)
    rc = _run_plant(c, version, vrs, n=30)
    np.testing.assert_array_equal(ra, rc)
    assert not np.allclose(ra, rb)
    for f in (a, b, c):
        f.terminate()
        f.freeInstance()


@pytest.mark.parametrize("version", VERSIONS)
def test_model_exchange_argument_checks(version):
    fmu, vrs, log = _open("plant", version, me=True)
    _init(fmu, version)
    if version == 2:
        fmu.enterContinuousTimeMode()
        x = (ctypes.c_double * 2)()
        fmu.getContinuousStates(x, 2)
        assert x[0] == 1.0
        with pytest.raises(FMICallException):
            fmu.getDerivatives((ctypes.c_double * 3)(), 3)
        with pytest.raises(FMICallException):
            fmu.setContinuousStates((ctypes.c_double * 2)(math.nan, 0.0), 2)
    else:
        fmu.enterContinuousTimeMode()
        x = (ctypes.c_double * 2)()
        fmu.getContinuousStates(x, 2)
        assert x[0] == 1.0
        with pytest.raises(FMICallException):
            fmu.getContinuousStateDerivatives((ctypes.c_double * 3)(), 3)
        with pytest.raises(FMICallException):
            fmu.setContinuousStates((ctypes.c_double * 2)(math.nan, 0.0), 2)
    assert len(log.errors()) >= 2
    fmu.terminate()
    fmu.freeInstance()


def _rss_kb() -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss


@pytest.mark.parametrize("version", VERSIONS)
def test_no_leak_over_instantiate_free_cycles(version):
    """Thousands of instantiate/initialize/step/free cycles: RSS stays flat."""
    from fmpy import extract
    path = built_fmu("camera", version, 1)
    md = read_model_description(str(path))
    d = extract(str(path))
    cls = FMU2Slave if version == 2 else FMU3Slave
    fmu = cls(guid=md.guid, unzipDirectory=d, modelIdentifier=md.coSimulation.modelIdentifier,
              instanceName="leak")
    log = LogRecorder()

    def cycle(n):
        for _ in range(n):
            if version == 2:
                fmu.instantiate(callbacks=log.fmi2_callbacks())
            else:
                fmu.instantiate(logMessage=log.fmi3_logger())
            _init(fmu, version)
            fmu.doStep(0.0, 0.1)
            fmu.reset()
            _init(fmu, version)
            fmu.terminate()
            fmu.fmi2FreeInstance(fmu.component) if version == 2 else \
                fmu.fmi3FreeInstance(fmu.component)

    cycle(300)                                   # warm up allocator and ctypes
    before = _rss_kb()
    cycle(3000)
    grown = _rss_kb() - before
    assert grown < 2000, f"RSS grew by {grown} kB over 3000 cycles"
    fmu.freeLibrary()


_HARNESS = r"""
#include <dlfcn.h>
#include <stdio.h>
#include <stdarg.h>
#include <stdlib.h>
#include "fmi2Functions.h"
static void logger(fmi2ComponentEnvironment e, fmi2String n, fmi2Status s, fmi2String c,
                   fmi2String m, ...) { (void)e; (void)n; (void)s; (void)c; (void)m; }
#define LOAD(f) f##TYPE *f = (f##TYPE *)dlsym(h, #f); if (!f) return 2;
int main(int argc, char **argv) {
    void *h = dlopen(argv[1], RTLD_NOW);
    if (!h) return 1;
    LOAD(fmi2Instantiate) LOAD(fmi2FreeInstance) LOAD(fmi2SetupExperiment)
    LOAD(fmi2EnterInitializationMode) LOAD(fmi2ExitInitializationMode) LOAD(fmi2DoStep)
    LOAD(fmi2Reset) LOAD(fmi2GetReal) LOAD(fmi2SetReal) LOAD(fmi2Terminate)
    fmi2CallbackFunctions cb = {logger, calloc, free, NULL, NULL};
    for (int i = 0; i < 200; i++) {
        fmi2Component c = fmi2Instantiate("x", i % 2 ? fmi2CoSimulation : fmi2ModelExchange,
                                          argv[2], "", &cb, 0, 0);
        if (!c) return 3;
        fmi2SetupExperiment(c, 0, 0, 0, 0, 0);
        fmi2EnterInitializationMode(c);
        fmi2ExitInitializationMode(c);
        fmi2ValueReference bad = 99999; double v = 0;
        fmi2GetReal(c, &bad, 1, &v);
        if (i % 2) { fmi2DoStep(c, 0, 0.05, 1); fmi2Reset(c);
                     fmi2SetupExperiment(c, 0, 0, 0, 0, 0);
                     fmi2EnterInitializationMode(c); fmi2ExitInitializationMode(c);
                     fmi2DoStep(c, 0, 0.05, 1); }
        fmi2Terminate(c);
        fmi2FreeInstance(c);
    }
    (void)fmi2SetReal;
    dlclose(h);
    return 0;
}
"""


@pytest.mark.slow
@pytest.mark.parametrize("kind,n", [("plant", 1), ("regulator", 3), ("imu", 1), ("camera", 2)])
def test_valgrind_no_leaks(kind, n, tmp_path):
    import shutil
    if not shutil.which("valgrind"):
        pytest.skip("valgrind not installed")
    path = built_fmu(kind, 2, n)
    md = read_model_description(str(path))
    d = Path(extract(str(path), unzipdir=str(tmp_path / "x")))
    src = tmp_path / "h.c"
    src.write_text(textwrap.dedent(_HARNESS))
    exe = tmp_path / "h"
    subprocess.run(["gcc", "-O1", "-I", str(d / "sources"), "-o", str(exe), str(src), "-ldl"],
                   check=True, timeout=120)
    lib = d / "binaries" / "linux64" / f"{md.coSimulation.modelIdentifier}.so"
    proc = subprocess.run(["valgrind", "--leak-check=full", "--errors-for-leak-kinds=definite",
                           "--error-exitcode=9", str(exe), str(lib), md.guid],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "definitely lost: 0 bytes" in proc.stderr or "no leaks are possible" in proc.stderr


# --------------------------------------------------------------------------
# hostile calls: every one returns fmi2Error/fmi3Error with a logged reason
# and none hangs.  Each case runs in a forked child with a time bound, so a
# hang or a crash fails the one case (and cannot take the test run with it).
# --------------------------------------------------------------------------

import multiprocessing  # noqa: E402
import traceback  # noqa: E402
from ctypes import byref, c_double, c_size_t, c_void_p  # noqa: E402

# [s] far above the bounded work of any refused call (lower it to check old FMUs quickly)
_CHILD_TIMEOUT = float(__import__("os").environ.get("SOFTPCC_TEST_CHILD_TIMEOUT", "120"))
_ALL_KINDS = [("plant", 1), ("regulator", 2), ("imu", 1), ("camera", 1)]
_SAMPLED = [("regulator", 2), ("imu", 1), ("camera", 1)]


def _forked(fn, *args):
    """Run ``fn(*args)`` in a forked child; return its (picklable) result.

    Fails the test if the child does not finish within ``_CHILD_TIMEOUT``
    (a hang) or dies without a result (a crash).
    """
    for key in ((k, v, n) for k, n in _ALL_KINDS for v in VERSIONS):
        if key not in _UNZIPPED:          # extract in the parent, once
            _open(*key)[0].freeInstance()
    ctx = multiprocessing.get_context("fork")
    rx, tx = ctx.Pipe(duplex=False)

    def child():
        try:
            tx.send(("ok", fn(*args)))
        except BaseException:  # noqa: BLE001 - report everything to the parent
            tx.send(("raised", traceback.format_exc()))
        finally:
            tx.close()

    p = ctx.Process(target=child)
    p.start()
    tx.close()
    ready = rx.poll(_CHILD_TIMEOUT)
    if not ready:
        p.kill()
        p.join()
        pytest.fail(f"{fn.__name__}{args}: no answer within {_CHILD_TIMEOUT} s (hang)")
    try:
        tag, res = rx.recv()
    except EOFError:
        p.join()
        pytest.fail(f"{fn.__name__}{args}: the child died (exit code {p.exitcode})")
    p.join()
    if tag == "raised":
        pytest.fail(res)
    return res


def _outcome(log, call, *args):
    """('error', last logged error) if the call fails with a logged reason,
    ('ok', None) if it succeeds, ('silent-error', None) if it fails unlogged."""
    n = len(log.errors())
    try:
        call(*args)
    except FMICallException:
        return ("error", log.errors()[-1]) if len(log.errors()) > n else ("silent-error", None)
    return ("ok", None)


def _init_stop(fmu, version, t0=0.0, stop=None):
    if version == 2:
        fmu.setupExperiment(startTime=t0, stopTime=stop)
        fmu.enterInitializationMode()
        fmu.exitInitializationMode()
    else:
        fmu.enterInitializationMode(startTime=t0, stopTime=stop)
        fmu.exitInitializationMode()


def _case_step(kind, n, version, t0, h, stop=None):
    fmu, vrs, log = _open(kind, version, n)
    res = _outcome(log, _init_stop, fmu, version, t0, stop)
    if res[0] != "ok":
        return ("init-" + res[0], res[1])
    return _outcome(log, fmu.doStep, t0, h)


@pytest.mark.parametrize("version", VERSIONS)
@pytest.mark.parametrize("kind,n", _ALL_KINDS)
@pytest.mark.parametrize("h", [0.0, -0.0, -1e-3])
def test_step_size_must_be_positive(kind, n, version, h):
    """FMI 3.0 4.2.1: communicationStepSize must be > 0.0 (h = 0 and -0.0 too)."""
    status, msg = _forked(_case_step, kind, n, version, 0.0, h)
    assert status == "error", (status, msg)
    assert "> 0" in msg or "must be" in msg


@pytest.mark.parametrize("version", VERSIONS)
@pytest.mark.parametrize("kind,n", _ALL_KINDS)
def test_step_past_stop_time(kind, n, version):
    """'if the environment tries to compute past stopTime the FMU has to return Error'."""
    status, msg = _forked(_case_step, kind, n, version, 0.0, 0.25, 0.2)
    assert status == "error", (status, msg)
    assert "stopTime" in msg
    # reaching stopTime exactly is fine
    assert _forked(_case_step, kind, n, version, 0.0, 0.2, 0.2) == ("ok", None)


@pytest.mark.parametrize("version", VERSIONS)
@pytest.mark.parametrize("kind,n", _ALL_KINDS)
@pytest.mark.parametrize("h", [1e4, 1e6, 1e300])
def test_huge_step_refused_not_hung(kind, n, version, h):
    """A step needing more than the documented work bound is refused at once.

    1e4 s is within the bound of the 100 Hz IMU (1e6 samples) and the 30 fps
    camera: it may succeed, but within the child's time bound.
    """
    status, msg = _forked(_case_step, kind, n, version, 0.0, h)
    if h == 1e4 and kind in ("imu", "camera"):
        assert status in ("ok", "error"), (status, msg)
        return
    assert status == "error", (status, msg)
    assert "sub-steps" in msg or "sample events" in msg or "resolve" in msg


def _case_huge_step_then_usable(kind, n, version):
    fmu, vrs, log = _open(kind, version, n)
    _init(fmu, version)
    refused = _outcome(log, fmu.doStep, 0.0, 1e6)
    fmu.doStep(0.0, 0.01)                   # the refused step changed nothing
    return refused


@pytest.mark.parametrize("version", VERSIONS)
@pytest.mark.parametrize("kind,n", _ALL_KINDS)
def test_refused_step_leaves_instance_usable(kind, n, version):
    assert _forked(_case_huge_step_then_usable, kind, n, version)[0] == "error"


@pytest.mark.parametrize("version", VERSIONS)
@pytest.mark.parametrize("kind,n", _ALL_KINDS)
@pytest.mark.parametrize("t0", [1e22, 1e300])
def test_huge_start_time_never_hangs(kind, n, version, t0):
    """At t0 >= 1e22, t0 + k/fs rounds back to t0: refused, never an endless loop."""
    status, msg = _forked(_case_step, kind, n, version, t0, 1e-3)
    if kind == "plant":                      # no sampling: the step itself is unresolvable
        assert status == "error" and "resolution" in msg, (status, msg)
    else:
        assert status in ("init-error", "error") and "resolve" in msg, (status, msg)


def _case_me_only_on_cs(kind, n, version):
    fmu, vrs, log = _open(kind, version, n)
    _init(fmu, version)
    nx = 2 if kind == "plant" else (4 if kind == "regulator" else 0)
    buf = (c_double * max(nx, 1))()
    comp = c_void_p(fmu.component)
    out = {}
    if version == 3:
        calls = {
            "GetNumberOfContinuousStates": lambda: fmu.fmi3GetNumberOfContinuousStates(
                fmu.component, byref(c_size_t())),
            "GetNumberOfEventIndicators": lambda: fmu.fmi3GetNumberOfEventIndicators(
                fmu.component, byref(c_size_t())),
            "GetContinuousStates": lambda: fmu.fmi3GetContinuousStates(fmu.component, buf, nx),
            "GetContinuousStateDerivatives": lambda: fmu.fmi3GetContinuousStateDerivatives(
                fmu.component, buf, nx),
            "GetEventIndicators": lambda: fmu.fmi3GetEventIndicators(fmu.component, buf, 0),
            "GetNominalsOfContinuousStates": lambda: fmu.fmi3GetNominalsOfContinuousStates(
                fmu.component, buf, nx),
            "EnterStepMode": lambda: fmu.enterStepMode(),
        }
        for name, call in calls.items():
            out[name] = _outcome(log, call)
    else:
        def raw(name, *args):
            f = getattr(fmu.dll, name)
            f.restype = ctypes.c_int
            n_err = len(log.errors())
            s = f(comp, *args)
            return ("error" if s == 3 and len(log.errors()) > n_err else f"status {s}", None)
        out["GetContinuousStates"] = raw("fmi2GetContinuousStates", buf, c_size_t(nx))
        out["GetDerivatives"] = raw("fmi2GetDerivatives", buf, c_size_t(nx))
        out["GetEventIndicators"] = raw("fmi2GetEventIndicators", buf, c_size_t(0))
        out["GetNominalsOfContinuousStates"] = raw("fmi2GetNominalsOfContinuousStates", buf,
                                                   c_size_t(nx))
        out["SetTime"] = raw("fmi2SetTime", c_double(0.5))
    return out


@pytest.mark.parametrize("version", VERSIONS)
@pytest.mark.parametrize("kind,n", _ALL_KINDS)
def test_model_exchange_calls_on_cosimulation_instance(kind, n, version):
    """ME functions and (FMI 3) fmi3EnterStepMode in Step Mode are errors in co-simulation."""
    out = _forked(_case_me_only_on_cs, kind, n, version)
    bad = {k: v for k, v in out.items() if v[0] != "error"}
    assert not bad, bad


def _case_imu_inputs(value):
    fmu, vrs, log = _open("imu", 3, 1)
    _init(fmu, 3)
    names = [f"tip.R{i}{j}" for i in (1, 2, 3) for j in (1, 2, 3)] + ["tip.wx", "tip.wy", "tip.wz"]
    fmu.setFloat64([vrs[k] for k in names], [value] * len(names))
    st = _outcome(log, fmu.doStep, 0.0, 0.05)
    outs = fmu.getFloat64([vrs[k] for k in IMU_OUTPUTS])
    return st, list(outs)


@pytest.mark.parametrize("value", [1e154, -1e200, 1e308])
def test_imu_never_reports_non_finite_with_ok(value):
    (status, msg), outs = _forked(_case_imu_inputs, value)
    if status == "ok":
        assert np.all(np.isfinite(outs)), outs
    else:
        assert status == "error" and "not finite" in msg, (status, msg)
    assert status == "error"            # these inputs overflow the Euler rates


def _case_instantiate(version, name, token_ok):
    path = built_fmu("regulator", version, 2)
    d, md = _UNZIPPED[("regulator", version, 2)]
    log = LogRecorder()
    cls = FMU2Slave if version == 2 else FMU3Slave
    fmu = cls(guid=md.guid, unzipDirectory=d, modelIdentifier=md.coSimulation.modelIdentifier,
              instanceName="x")
    token = md.guid.encode() if token_ok else None
    nm = None if name is None else name.encode()
    if version == 2:
        cb = log.fmi2_callbacks()
        c = fmu.fmi2Instantiate(nm, 1, token, b"", byref(cb), 0, 0)
    else:
        from fmpy.fmi3 import (fmi3InstanceEnvironment, fmi3IntermediateUpdateCallback,
                               fmi3LogMessageCallback, fmi3ValueReference)
        lm = fmi3LogMessageCallback(log.fmi3_logger())
        c = fmu.fmi3InstantiateCoSimulation(nm, token, b"", False, False, False, False,
                                            (fmi3ValueReference * 0)(), 0,
                                            fmi3InstanceEnvironment(), lm,
                                            fmi3IntermediateUpdateCallback())
    del path
    return bool(c), log.errors()


@pytest.mark.parametrize("version", VERSIONS)
@pytest.mark.parametrize("name,token_ok", [("", True), ("   ", True), (None, True),
                                           ("ok", False)])
def test_instantiate_rejects_blank_name_and_null_token(version, name, token_ok):
    created, errors = _forked(_case_instantiate, version, name, token_ok)
    assert not created
    assert errors and ("instanceName" in errors[-1] or "token" in errors[-1]), errors
    assert _forked(_case_instantiate, version, "ok", True)[0]      # the control case


def _case_vr_bounds(kind, n, version):
    fmu, vrs, log = _open(kind, version, n)
    # dense 0..N_VARS-1; the FMI 2 descriptions leave out time, which keeps reference 0
    n_vars = max(vrs.values()) + 1
    assert sorted(set(vrs.values()) | {0}) == list(range(n_vars))
    out = {}
    # the last reference read with its own type's getter (the camera's last is a Boolean flag)
    md = _UNZIPPED[(kind, version, n)][1]
    last = next(v for v in md.modelVariables if v.valueReference == n_vars - 1)
    get_last = _get if last.type in ("Real", "Float64") else (
        lambda f, v, r: f.getBoolean(r)) if last.type == "Boolean" else (
        lambda f, v, r: f.getInteger(r) if v == 2 else f.getInt32(r))
    out["last-get"] = _outcome(log, get_last, fmu, version, [n_vars - 1])
    for label, vr in (("N_VARS", n_vars), ("N_VARS+1", n_vars + 1), ("-1", -1),
                      ("UINT_MAX", 0xFFFFFFFF), ("UINT_MAX-1", 0xFFFFFFFE)):
        out[f"get {label}"] = _outcome(log, _get, fmu, version, [vr])
        out[f"set {label}"] = _outcome(log, _set, fmu, version, [vr], [0.0])
        out[f"get valid+{label}"] = _outcome(log, _get, fmu, version, [0, vr])
    _init(fmu, version)
    out["get N_VARS after init"] = _outcome(log, _get, fmu, version, [n_vars])
    out["set N_VARS after init"] = _outcome(log, _set, fmu, version, [n_vars], [0.0])
    return out


@pytest.mark.parametrize("version", VERSIONS)
@pytest.mark.parametrize("kind,n", _ALL_KINDS + [("regulator", 6), ("camera", 3)])
def test_value_reference_boundaries(kind, n, version):
    """Exactly N_VARS (one past the last), -1 and UINT_MAX are rejected; N_VARS-1 is not."""
    if (kind, version, n) not in _UNZIPPED:
        _open(kind, version, n)[0].freeInstance()
    out = _forked(_case_vr_bounds, kind, n, version)
    assert out.pop("last-get") == ("ok", None)
    bad = {k: v for k, v in out.items() if v[0] != "error"}
    assert not bad, bad


def _case_me_time_jump(kind, n, version, t):
    fmu, vrs, log = _open(kind, version, n, me=True)
    _init(fmu, version)
    if version == 2:
        fmu.enterEventMode()
        fmu.newDiscreteStates()
        fmu.enterContinuousTimeMode()
        fmu.setTime(t)
        fmu.enterEventMode()
        return _outcome(log, fmu.newDiscreteStates)
    fmu.updateDiscreteStates()
    fmu.enterContinuousTimeMode()
    fmu.setTime(t)
    fmu.enterEventMode()
    return _outcome(log, fmu.updateDiscreteStates)


@pytest.mark.parametrize("version", VERSIONS)
@pytest.mark.parametrize("kind,n", _SAMPLED)
@pytest.mark.parametrize("t", [1e6, 1e22])
def test_model_exchange_time_jump_is_bounded(kind, n, version, t):
    """Model exchange: an event update after a jump far ahead in time is refused
    (too many samples to catch up, or an unresolvable time), never an endless loop."""
    status, msg = _forked(_case_me_time_jump, kind, n, version, t)
    assert status == "error", (status, msg)
    assert "sample events" in msg or "resolve" in msg
