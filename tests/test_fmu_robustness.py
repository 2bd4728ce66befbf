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
