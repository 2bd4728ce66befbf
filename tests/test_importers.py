"""The FMUs in importers not written here: CasADi's FMU import (model exchange) and
the Open Simulation Platform's libcosim (libcosimpy, FMI 2.0 co-simulation).

A missing or broken importer skips its tests with the reason (never faked).
"""

from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np
import pytest

from softpcc.loop.fmus import fmus_for
from softpcc.loop.config import loop_config
from softpcc.loop import scenario_run
from softpcc.model import dynamics as dyn_mod
from softpcc.model import plant as plant_mod
from softpcc.model import names as names_mod
from softpcc.scenario import load_scenario
from helpers import ROOT

E1 = ROOT / "scenarios" / "e1_circle.toml"


@pytest.fixture(scope="module")
def e1(tmp_path_factory):
    out = tmp_path_factory.mktemp("imp")
    sc = load_scenario(E1, overrides={"duration": 1.0, "estimator.kind": "true"})
    robot = sc.robot()
    return dict(sc=sc, robot=robot, cfg=loop_config(sc), out=out,
                fmus=fmus_for(robot, out, 2))


# ---------------------------------------------------------------------------
# CasADi: DaeBuilder on the unzipped FMU (FMI 2.0 model exchange)
# ---------------------------------------------------------------------------
def _casadi_dae(fmu: Path, where: Path):
    ca = pytest.importorskip("casadi")
    d = where / fmu.stem
    if not d.exists():
        zipfile.ZipFile(fmu).extractall(d)
    try:
        return ca, ca.DaeBuilder(fmu.stem, str(d), {})
    except Exception as exc:  # pragma: no cover - depends on the CasADi build
        pytest.skip(f"casadi {ca.__version__}: DaeBuilder(name, unzipped FMU) failed: {exc}")


def _fmpy_me(fmu: Path, x, u, params=None):
    """Derivatives and outputs of the FMU at (x, u) by FMPy (model exchange)."""
    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Model

    md = read_model_description(str(fmu))
    vr = {v.name: v.valueReference for v in md.modelVariables}
    d = extract(str(fmu))
    m = FMU2Model(guid=md.guid, unzipDirectory=d, modelIdentifier=md.modelExchange.modelIdentifier,
                  instanceName="fmpy")
    m.instantiate()
    m.setupExperiment(startTime=0.0)
    if params:
        m.setReal([vr[k] for k in params], list(params.values()))
    m.enterInitializationMode()
    m.exitInitializationMode()
    m.newDiscreteStates()
    m.enterContinuousTimeMode()
    from ctypes import c_double
    nx = len(x)
    xs = (c_double * nx)(*x)
    m.setContinuousStates(xs, nx)
    m.setReal([vr[n] for n in md_inputs(md)], list(u))
    dx = (c_double * nx)()
    m.getDerivatives(dx, nx)
    outs = [v.name for v in md.modelVariables if v.causality == "output"]
    y = m.getReal([vr[n] for n in outs])
    m.terminate()
    m.freeInstance()
    return np.array(dx[:]), np.array(y)


def md_inputs(md):
    return [v.name for v in md.modelVariables if v.causality == "input"]


U_POINTS = [np.array([0.0, 0.0, 0.0]), np.array([2e4, 0.0, 0.0]),
            np.array([1e4, -5e3, 3e4]), np.array([-3e4, 2e4, 1e4])]


def test_casadi_imports_plant_me(e1):
    """CasADi evaluates the plant FMU's derivatives at the start state for several inputs,
    equal to FMPy's and to softpcc.model.dynamics' (CasADi's own model of the plant)."""
    ca, dae = _casadi_dae(Path(e1["fmus"]["plant"]), e1["out"])
    robot = e1["robot"]
    assert dae.x() == names_mod.state_names(robot)
    assert dae.u() == names_mod.input_names(robot)
    f = dae.create("f", ["u"], ["ode", "y"])
    model = plant_mod.plant_model(robot, disturbance=False)
    p0 = dyn_mod.dynamics(robot).p0
    x0 = np.zeros(len(dae.x()))
    for u in U_POINTS:
        r = f(u=u)
        ode_ca, y_ca = np.asarray(r["ode"]).ravel(), np.asarray(r["y"]).ravel()
        ode_fmpy, y_fmpy = _fmpy_me(Path(e1["fmus"]["plant"]), x0, u)
        ode_sym = np.asarray(model.ode(x0, u, p0)).ravel()
        assert np.abs(ode_ca).max() > 0 or not u.any()
        np.testing.assert_allclose(ode_ca, ode_fmpy, rtol=1e-13, atol=1e-9)
        np.testing.assert_allclose(ode_ca, ode_sym, rtol=1e-10, atol=1e-7)
        np.testing.assert_allclose(y_ca, y_fmpy, rtol=1e-13, atol=1e-12)


def test_casadi_imports_fmi3_plant_me(e1):
    """CasADi's DaeBuilder imports the FMI 3.0 plant like the FMI 2.0 one: the same
    states and inputs, and derivatives and outputs equal to the FMI 2.0 import's and
    to softpcc.model.dynamics'."""
    robot = e1["robot"]
    fmu3 = Path(fmus_for(robot, e1["out"], 3)["plant"])
    ca, dae3 = _casadi_dae(fmu3, e1["out"])
    _, dae2 = _casadi_dae(Path(e1["fmus"]["plant"]), e1["out"])
    assert dae3.x() == dae2.x() == names_mod.state_names(robot)
    assert dae3.u() == dae2.u() == names_mod.input_names(robot)
    f3 = dae3.create("f3", ["u"], ["ode", "y"])
    f2 = dae2.create("f2", ["u"], ["ode", "y"])
    model = plant_mod.plant_model(robot, disturbance=False)
    p0 = dyn_mod.dynamics(robot).p0
    x0 = np.zeros(len(dae3.x()))
    for u in U_POINTS:
        r3, r2 = f3(u=u), f2(u=u)
        ode3 = np.asarray(r3["ode"]).ravel()
        assert np.abs(ode3).max() > 0 or not u.any()
        np.testing.assert_allclose(ode3, np.asarray(r2["ode"]).ravel(), rtol=1e-13, atol=1e-9)
        np.testing.assert_allclose(np.asarray(r3["y"]).ravel(), np.asarray(r2["y"]).ravel(),
                                   rtol=1e-13, atol=1e-12)
        np.testing.assert_allclose(ode3, np.asarray(model.ode(x0, u, p0)).ravel(),
                                   rtol=1e-10, atol=1e-7)


def test_casadi_imports_plant_with_parameters(e1):
    """Parameters set through DaeBuilder (before initialisation) reach the FMU."""
    ca, dae = _casadi_dae(Path(e1["fmus"]["plant"]), e1["out"])
    robot = e1["robot"]
    names = [v.name for v in dyn_mod.param_vars(robot)]
    p = dyn_mod.dynamics(robot).p0.copy()
    p[names.index("gravity")] = 3.0
    p[names.index("seg1.mass")] *= 1.5
    dae.set("gravity", 3.0)
    dae.set("seg1.mass", float(p[names.index("seg1.mass")]))
    f = dae.create("fp", ["u"], ["ode"])
    u = U_POINTS[2]
    ode_ca = np.asarray(f(u=u)["ode"]).ravel()
    x0 = np.zeros(len(dae.x()))
    ode_sym = np.asarray(plant_mod.plant_model(robot, disturbance=False).ode(x0, u, p)).ravel()
    np.testing.assert_allclose(ode_ca, ode_sym, rtol=1e-10, atol=1e-7)
    ode_fmpy, _ = _fmpy_me(Path(e1["fmus"]["plant"]), x0, u,
                           {"gravity": 3.0, "seg1.mass": float(p[names.index("seg1.mass")])})
    np.testing.assert_allclose(ode_ca, ode_fmpy, rtol=1e-13, atol=1e-9)


def test_casadi_states_as_inputs(e1):
    """CasADi's FmuFunction with the states x as inputs (derivatives at several states).

    CasADi 3.8 sets x with fmi2SetReal in Continuous-Time Mode; the FMI layer
    accepts it for the continuous states (FMI 3.0.2's clarification applied to
    FMI 2, issue 25; it refused them before, and this test skipped).
    """
    ca, dae = _casadi_dae(Path(e1["fmus"]["plant"]), e1["out"])
    robot = e1["robot"]
    f = dae.create("fx", ["x", "u"], ["ode"])
    x = np.array([0.002, 3.0, -2.0, 0.01, 0.5, -0.3])
    u = U_POINTS[2]
    try:
        ode_ca = np.asarray(f(x=x, u=u)["ode"]).ravel()
    except RuntimeError as exc:
        pytest.skip(f"casadi {ca.__version__} FmuFunction sets the states with fmi2SetReal in "
                    f"continuous-time mode; the FMU answers 'setFloat64: variable seg1.eps "
                    f"... cannot be set in the current state (8)' ({' '.join(str(exc).split())[:120]})")
    p0 = dyn_mod.dynamics(robot).p0
    np.testing.assert_allclose(ode_ca, np.asarray(plant_mod.plant_model(robot, disturbance=False).ode(x, u, p0)).ravel(),
                               rtol=1e-10, atol=1e-7)


# ---------------------------------------------------------------------------
# libcosim (Open Simulation Platform) via libcosimpy
# ---------------------------------------------------------------------------
def _libcosim():
    try:
        from libcosimpy.CosimExecution import CosimExecution
        from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
        from libcosimpy.CosimObserver import CosimObserver
        from libcosimpy.CosimSlave import CosimLocalSlave
    except Exception as exc:
        pytest.skip(f"libcosimpy not usable (pip install libcosimpy): {exc}")
    log_output_level(CosimLogLevel.ERROR)
    return CosimExecution, CosimObserver, CosimLocalSlave


def _vrs(fmu):
    from fmpy import read_model_description

    return {v.name: v.valueReference for v in read_model_description(str(fmu)).modelVariables}


def _fmpy_plant_regulator(e1, cmd, n_steps, h):
    """The same open loop (constant command -> regulator -> plant, Jacobi) with FMPy."""
    from softpcc.fmi.instance import Instance

    robot, cfg = e1["robot"], e1["cfg"]
    dyn = dyn_mod.dynamics(robot)
    plant = Instance(e1["fmus"]["plant"], "plant", "cs",
                     dict(zip([v.name for v in dyn_mod.param_vars(robot)], dyn.p0)))
    reg = Instance(e1["fmus"]["regulator"], "regulator", "cs",
                   {"p_min": robot.p_min, "p_max": robot.p_max, **cfg.regulator,
                    **{f"{u}_cmd": c for u, c in zip(names_mod.input_names(robot), cmd)}})
    r_out = reg.signals(names_mod.input_names(robot))
    u_in = plant.signals(names_mod.input_names(robot))
    tip = plant.signals(["tip.x", "tip.y", "tip.z"])
    rows = []
    try:
        for k in range(n_steps):
            reg.read(r_out)
            u_in.values[:3] = r_out.values[:3]
            plant.write(u_in)
            plant.do_step(k * h, h)
            reg.do_step(k * h, h)
            rows.append(plant.read(tip)[:3].copy())
    finally:
        plant.free()
        reg.free()
    return np.array(rows)


def test_libcosim_plant_and_regulator(e1):
    """libcosim runs plant + regulator (scenario E1's regulator, a pressure step) like FMPy."""
    CosimExecution, CosimObserver, CosimLocalSlave = _libcosim()
    robot, cfg = e1["robot"], e1["cfg"]
    h, T = cfg.step, 0.6
    n = int(round(T / h))
    cmd = [2e4, 0.0, 5e3]
    fp, fr = e1["fmus"]["plant"], e1["fmus"]["regulator"]
    vp, vr = _vrs(fp), _vrs(fr)
    ex = CosimExecution.from_step_size(int(round(h * 1e9)))
    ip = ex.add_local_slave(CosimLocalSlave(fmu_path=str(fp), instance_name="plant"))
    ir = ex.add_local_slave(CosimLocalSlave(fmu_path=str(fr), instance_name="regulator"))
    for k, v in {"p_min": robot.p_min, "p_max": robot.p_max, **cfg.regulator}.items():
        ex.real_initial_value(ir, vr[k], float(v))
    for u, c in zip(names_mod.input_names(robot), cmd):
        ex.real_initial_value(ir, vr[u + "_cmd"], float(c))
    for u in names_mod.input_names(robot):
        ex.connect_real_variables(ir, vr[u], ip, vp[u])         # the same name on both
    obs = CosimObserver.create_last_value()
    ex.add_observer(obs)
    rows = []
    for _ in range(n):
        assert ex.step()
        rows.append(obs.last_real_values(ip, [vp["tip.x"], vp["tip.y"], vp["tip.z"]]))
    lc = np.array(rows)
    ref = _fmpy_plant_regulator(e1, cmd, n, h)
    assert np.ptp(ref[:, 0]) > 5e-3                      # the step bends the robot
    np.testing.assert_allclose(lc, ref, rtol=0, atol=1e-12)


def test_libcosim_runs_the_ssp(e1, tmp_path):
    """libcosim loads the exported SSP (FMUs, connections, parameter bindings) and its tip
    matches run_scenario within the SSP tolerance of tests/test_ssp.py."""
    CosimExecution, CosimObserver, _ = _libcosim()
    from softpcc.export import ssp

    sc, cfg = e1["sc"], e1["cfg"]
    path = ssp.export_ssp(sc, tmp_path / "e1.ssp", fmu_dir=e1["out"])
    d = tmp_path / "e1"
    zipfile.ZipFile(path).extractall(d)
    h = cfg.step
    ex = CosimExecution.from_ssp_file(str(d), step_size=int(round(h * 1e9)))
    idx = {s.name.decode(): s.index for s in ex.slave_infos()}
    assert set(idx) == {"plant", "regulator", "controller"}
    vp, vr = _vrs(d / "resources" / "plant.fmu"), _vrs(d / "resources" / "regulator.fmu")
    obs = CosimObserver.create_last_value()
    ex.add_observer(obs)
    n = int(round(cfg.duration / h))
    rows = []
    for _ in range(n):
        assert ex.step()
        rows.append(obs.last_real_values(idx["plant"], [vp["tip.x"], vp["tip.y"], vp["tip.z"]]))
    # the bindings were applied (FMU defaults: delay 0.125 s, tau 0.02 s)
    assert obs.last_real_values(idx["regulator"], [vr["delay"], vr["tau"]]) == \
        pytest.approx([sc.regulator.delay, sc.regulator.tau])
    res = scenario_run.run_scenario(sc, None, fmus=e1["fmus"])
    tip = np.stack([res["x"], res["y"], res["z"]], axis=1)[1:]
    dev = np.linalg.norm(np.array(rows) - tip, axis=1)
    print(f"libcosim SSP vs run_scenario: tip max {dev.max():.3g} m, "
          f"rms {np.sqrt(np.mean(dev**2)):.3g} m")
    assert dev.max() <= 1e-4 and np.sqrt(np.mean(dev ** 2)) <= 2e-5
