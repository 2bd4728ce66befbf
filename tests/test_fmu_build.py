"""Tests of softpcc.fmi.build: structure, validity and numerics of the FMUs."""

from __future__ import annotations

import sys
import time
import xml.etree.ElementTree as ET
import zipfile
from pathlib import Path

import numpy as np
import pytest
from fmpy import read_model_description, simulate_fmu
from fmpy.validation import validate_fmu
from scipy.integrate import solve_ivp

sys.path.insert(0, str(Path(__file__).parent))
from toy_model import built_fmu, pendulum_model  # noqa: E402

from softpcc.fmi import build as fmu_build  # noqa: E402
from softpcc.fmi import units as fmu_units  # noqa: E402
from helpers import PLATFORM, compile_from_sources  # noqa: E402

KINDS = [("plant", 1), ("regulator", 3), ("imu", 1), ("camera", 2)]
ALL = [(k, n, v) for k, n in KINDS for v in (2, 3)]


@pytest.mark.parametrize("kind,n,version", ALL)
def test_validate_fmu(kind, n, version):
    fmu = built_fmu(kind, version, n)
    assert validate_fmu(str(fmu)) == []
    md = read_model_description(str(fmu))
    assert md.fmiVersion == f"{version}.0"
    assert md.modelExchange is not None and md.coSimulation is not None
    assert md.modelExchange.modelIdentifier == md.coSimulation.modelIdentifier == fmu.stem


@pytest.mark.parametrize("kind,n,version", ALL)
def test_fmu_contents(kind, n, version):
    fmu = built_fmu(kind, version, n)
    with zipfile.ZipFile(fmu) as z:
        names = z.namelist()
        assert names == sorted(names)
        assert all(i.date_time == (1980, 1, 1, 0, 0, 0) for i in z.infolist())
        md = ET.fromstring(z.read("modelDescription.xml"))
    assert f"binaries/{PLATFORM[version]}/{fmu.stem}.so" in names
    for f in ("model.c", "model.h", "common.c", "cosimulation.c", "config.h",
              f"fmi{version}Functions.c", f"fmi{version}Functions.h"):
        assert f"sources/{f}" in names
    assert ("sources/buildDescription.xml" in names) == (version == 3)
    if kind == "plant":
        assert "sources/plant_casadi.c" in names
    # units are defined, every variable has a description
    units = {u.get("name") for u in md.iter("Unit")}
    tag = "Real" if version == 2 else "Float64"
    for el in md.iter(tag):
        if el.get("unit"):
            assert el.get("unit") in units
    variables = list(md.iter("ScalarVariable")) if version == 2 else list(md.iter("Float64"))
    assert all(v.get("description") for v in variables)
    assert md.find("ModelStructure") is not None


def test_plant_model_description():
    model = pendulum_model()
    md = read_model_description(str(built_fmu("plant", 2)))
    byname = {v.name: v for v in md.modelVariables}
    for var in model.parameters:
        v = byname[var.name]
        assert (v.causality, v.variability) == ("parameter", "tunable")
        assert v.unit == var.unit and v.description == var.description
        assert float(v.start) == var.start and float(v.min) == var.min
    assert byname["h_max"].start == str(model.default_step) or \
        float(byname["h_max"].start) == model.default_step
    assert byname["u"].causality == "input"
    assert [d.variable.name for d in md.derivatives] == ["der(theta)", "der(omega)"]
    # dependencies from the CasADi sparsity: angle depends on theta only
    out = {o.variable.name: o for o in md.outputs}
    assert [d.name for d in out["angle"].dependencies] == ["theta"]
    der = {d.variable.name: d for d in md.derivatives}
    assert [d.name for d in der["der(theta)"].dependencies] == ["omega"]
    assert sorted(d.name for d in der["der(omega)"].dependencies) == ["omega", "theta", "u"]


def _sim(fmu, fmi_type, stop=2.0, dt=1e-3, **kw):
    return simulate_fmu(str(fmu), fmi_type=fmi_type, stop_time=stop, output_interval=dt,
                        step_size=dt, **kw)


def test_plant_cs_me_fmi2_fmi3_agree_with_scipy():
    model = pendulum_model()
    res = {(v, t): _sim(built_fmu("plant", v), t, relative_tolerance=1e-8)
           for v in (2, 3) for t in ("CoSimulation", "ModelExchange")}
    p = np.array([v.start for v in model.parameters])
    x0 = np.array([v.start for v in model.states])
    sol = solve_ivp(lambda t, x: np.array(model.ode(x, 0.0, p)).ravel(), (0, 2.0), x0,
                    method="DOP853", rtol=1e-11, atol=1e-12, dense_output=True)
    t = res[(2, "CoSimulation")]["time"]
    ref = sol.sol(t)[0]
    # FMI 2 and FMI 3 are the same code: identical numbers
    for ft in ("CoSimulation", "ModelExchange"):
        np.testing.assert_array_equal(res[(2, ft)]["angle"], res[(3, ft)]["angle"])
    # implicit midpoint with h = 1 ms is second order: error ~ 1e-6
    np.testing.assert_allclose(res[(2, "CoSimulation")]["angle"], ref, atol=2e-5)
    np.testing.assert_allclose(res[(2, "ModelExchange")]["angle"], ref, atol=2e-4)
    np.testing.assert_allclose(res[(2, "CoSimulation")]["tip.x"],
                               0.5 * np.sin(ref), atol=2e-5)


def test_plant_h_max_parameter_refines_cs():
    model = pendulum_model()
    p = np.array([v.start for v in model.parameters])
    sol = solve_ivp(lambda t, x: np.array(model.ode(x, 0.0, p)).ravel(), (0, 1.0),
                    [1.0, 0.0], method="DOP853", rtol=1e-12, atol=1e-12)
    errs = []
    for h in (1e-2, 1e-3):
        r = simulate_fmu(str(built_fmu("plant", 2)), fmi_type="CoSimulation", stop_time=1.0,
                         output_interval=0.05, start_values={"h_max": h})
        errs.append(abs(r["angle"][-1] - sol.y[0, -1]))
    assert errs[1] < errs[0] / 50          # second order: 100x for 10x smaller steps


def test_plant_inputs_and_parameters():
    fmu = built_fmu("plant", 3)
    sig = np.array([(0.0, 2.0), (2.0, 2.0)], dtype=[("time", float), ("u", float)])
    r = _sim(fmu, "CoSimulation", stop=2.0, input=sig, start_values={"L": 1.0, "c": 1.0})
    model = pendulum_model()
    p = np.array([1.0, 9.81, 1.0])
    sol = solve_ivp(lambda t, x: np.array(model.ode(x, 2.0, p)).ravel(), (0, 2.0),
                    [1.0, 0.0], t_eval=r["time"], rtol=1e-11, atol=1e-12)
    np.testing.assert_allclose(r["angle"], sol.y[0], atol=2e-5)


@pytest.mark.parametrize("kind,n,version", [("plant", 1, 2), ("plant", 1, 3),
                                            ("regulator", 2, 3), ("imu", 1, 2),
                                            ("camera", 1, 3)])
def test_compile_from_sources_gives_identical_numbers(kind, n, version, tmp_path):
    fmu = built_fmu(kind, version, n)
    d = compile_from_sources(fmu, version, tmp_path)
    start = {"seg1.p1_cmd": 1e4} if kind == "regulator" else {}
    for ft in ("CoSimulation", "ModelExchange"):
        a = _sim(fmu, ft, stop=0.5, start_values=start)
        b = simulate_fmu(str(d), fmi_type=ft, stop_time=0.5, output_interval=1e-3,
                         step_size=1e-3, start_values=start)
        for name in a.dtype.names:
            np.testing.assert_array_equal(a[name], b[name])


def test_reproducible_and_cached(tmp_path, monkeypatch):
    monkeypatch.setenv("SOFTPCC_FMU_CACHE", str(tmp_path / "cache"))
    a = fmu_build.build_component_fmu("regulator", 2, tmp_path / "a", 2, cache=False)
    b = fmu_build.build_component_fmu("regulator", 2, tmp_path / "b", 2)
    assert a.read_bytes() == b.read_bytes()          # bit-identical rebuild
    t0 = time.perf_counter()
    c = fmu_build.build_component_fmu("regulator", 2, tmp_path / "c", 2)
    assert time.perf_counter() - t0 < 0.5            # served from the cache
    assert c.read_bytes() == a.read_bytes()
    # a different model gives a different key
    d = fmu_build.build_component_fmu("regulator", 3, tmp_path / "c", 2)
    assert d.read_bytes() != a.read_bytes()
    assert len(list((tmp_path / "cache").glob("*.fmu"))) == 2


def test_plant_cache_and_prefix(tmp_path, monkeypatch):
    monkeypatch.setenv("SOFTPCC_FMU_CACHE", str(tmp_path / "cache"))
    m = pendulum_model(name="toy_other")
    f = fmu_build.build_plant_fmu(m, tmp_path, 2)
    t0 = time.perf_counter()
    fmu_build.build_plant_fmu(pendulum_model(name="toy_other"), tmp_path, 2)
    assert time.perf_counter() - t0 < 1.0
    with zipfile.ZipFile(f) as z:
        code = z.read("sources/plant_casadi.c").decode()
    assert "toy_other_fmi2_ode(" in code and "toy_other_fmi2_step(" in code


def test_two_plants_in_one_process(tmp_path):
    """Two different generated plants loaded side by side do not clash."""
    other = fmu_build.build_plant_fmu(pendulum_model(name="toy_long", theta0=0.5), tmp_path, 2)
    a = _sim(built_fmu("plant", 2), "CoSimulation", stop=0.5)
    b = _sim(other, "CoSimulation", stop=0.5)
    a2 = _sim(built_fmu("plant", 2), "CoSimulation", stop=0.5)
    assert a["angle"][0] == 1.0 and b["angle"][0] == 0.5
    np.testing.assert_array_equal(a["angle"], a2["angle"])


def test_bad_arguments(tmp_path):
    with pytest.raises(ValueError):
        fmu_build.build_component_fmu("lidar", 1, tmp_path, 2)
    with pytest.raises(ValueError):
        fmu_build.build_component_fmu("regulator", 0, tmp_path, 2)
    with pytest.raises(ValueError):
        fmu_build.build_component_fmu("regulator", 1, tmp_path, 4)


def test_unit_parser():
    assert fmu_units._parse_unit("Pa") == ({"kg": 1, "m": -1, "s": -2}, 1.0)
    assert fmu_units._parse_unit("m/s2") == ({"m": 1, "s": -2}, 1.0)
    assert fmu_units._parse_unit("1/s") == ({"s": -1}, 1.0)
    assert fmu_units._parse_unit("N.m") == ({"kg": 1, "m": 2, "s": -2}, 1.0)
    with pytest.raises(ValueError):
        fmu_units._parse_unit("furlong")


def test_build_all_with_real_plant(tmp_path):
    """build_all on a one-segment robot (softpcc.model.plant.plant_model)."""
    from softpcc.model.robot import make_robot

    paths = fmu_build.build_all([make_robot(1)], tmp_path, fmi_versions=(2,))
    names = sorted(p.name for p in paths)
    assert names == sorted(["camera1_fmi2.fmu", "imu_fmi2.fmu", "regulator3_fmi2.fmu",
                            f"{paths[0].stem}.fmu"])
    for p in paths:
        assert validate_fmu(str(p)) == []
    plant = paths[0]
    md = read_model_description(str(plant))
    inputs = [v.name for v in md.modelVariables if v.causality == "input"]
    assert len(inputs) == 3
    a = simulate_fmu(str(plant), fmi_type="CoSimulation", stop_time=0.3, output_interval=0.01,
                     start_values={inputs[0]: 2e4})
    b = simulate_fmu(str(plant), fmi_type="ModelExchange", stop_time=0.3, output_interval=0.01,
                     start_values={inputs[0]: 2e4})
    np.testing.assert_allclose(a["tip.x"], b["tip.x"], atol=1e-5)


def _plant_library(spec, d: Path) -> Path:
    import subprocess

    d.mkdir()
    for name, text in spec.extra_sources.items():
        (d / name).write_text(text)
    so = d / "plant.so"
    subprocess.run(["gcc", "-O1", "-std=c99", "-shared", "-fPIC", "-o", str(so), *spec.extra_c,
                    "-lm"], cwd=d, check=True, capture_output=True)
    return so


def test_plant_functions_in_files_of_their_own_compute_the_same_bits(tmp_path, monkeypatch):
    """The plant's large callees moved to their own files: the same step, bit for bit."""
    import casadi as ca

    from softpcc.model import dynamics as dy
    from softpcc.model import plant as plant_mod
    from softpcc.model.robot import make_robot

    robot = make_robot(1)
    model = plant_mod.plant_model(robot)
    rng = np.random.default_rng(3)
    x = np.concatenate([[0.05, 4.0, -3.0], rng.normal(size=3)])
    u = rng.uniform(-30e3, 30e3, size=3)
    p = np.array([v.start for v in model.parameters])  # the robot's, then the disturbances' (off)
    assert np.array_equal(p[:len(dy.param_values(robot))], dy.param_values(robot))
    results = []
    for threshold in (10 ** 9, 50):        # never split; split every callee of 50+ operations
        monkeypatch.setattr(fmu_build, "SPLIT_MIN_INSTRUCTIONS", threshold)
        spec = fmu_build._plant_spec(model, "tsplit")
        fmu_build._generate_casadi(spec, tmp_path)
        so = _plant_library(spec, tmp_path / str(threshold))
        step = ca.external("tsplit_step", str(so))
        results.append((spec.extra_c, [np.asarray(o) for o in step(x, u, p, 4e-3, 0.5)]))
    (files0, out0), (files1, out1) = results
    assert files0 == ("plant_casadi.c",) and len(files1) >= 3
    assert all(np.array_equal(a, b) for a, b in zip(out0, out1))
    ref = [np.asarray(o) for o in model.step(x, u, p, 4e-3, 0.5)]
    assert np.allclose(out1[0], ref[0], rtol=1e-12, atol=1e-15)
