"""The controller FMU: one source of the law (CasADi), sampled, the loop with FMUs only."""

from __future__ import annotations

import dataclasses
import zipfile

import numpy as np
import pytest
from fmpy import simulate_fmu
from fmpy.validation import validate_fmu

from softpcc.export import controller_fmu as cf
from softpcc.loop import master as cosim
from softpcc.loop.fmus import fmus_for
from softpcc.loop.config import loop_config
from softpcc.model import dynamics as dyn_mod
from softpcc.model import names as names_mod
from softpcc.scenario import load_scenario
from helpers import ROOT, compile_from_sources

E1 = ROOT / "scenarios" / "e1_circle.toml"
DURATION = 1.0


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    out = tmp_path_factory.mktemp("ctrl")
    sc = load_scenario(E1, overrides={"duration": DURATION, "estimator.kind": "true"})
    cfg = loop_config(sc)
    robot = sc.robot()
    ref = cf.scenario_reference(sc, cfg)
    fmus = {v: {**fmus_for(robot, out, v),
                "controller": cf.build_scenario_controller_fmu(sc, out, v, cfg=cfg, reference=ref)}
            for v in (2, 3)}
    return dict(sc=sc, cfg=cfg, robot=robot, ref=ref, fmus=fmus, out=out)


@pytest.mark.parametrize("version", [2, 3])
def test_validate_and_contents(setup, version):
    fmu = setup["fmus"][version]["controller"]
    assert validate_fmu(str(fmu)) == []
    names = zipfile.ZipFile(fmu).namelist()
    assert "resources/reference.csv" in names
    assert "sources/controller_casadi.c" in names and "sources/model.c" in names
    assert fmu.name == f"softpcc_controller_e1_circle_fmi{version}.fmu"


def test_table_round_trips(setup):
    """reference.csv holds exactly the Python master's reference and feedforward."""
    robot, cfg, ref = setup["robot"], setup["cfg"], setup["ref"]
    text = zipfile.ZipFile(setup["fmus"][2]["controller"]).read("resources/reference.csv").decode()
    rows = np.array([[float(x) for x in ln.split(",")] for ln in text.splitlines()
                     if ln and not ln.startswith("#") and not ln[0].isalpha()])
    tab = cf.reference_table(robot, cfg.controller, ref, cfg.step)
    assert np.array_equal(rows, np.column_stack([tab.t, tab.q_d, tab.qd_d, tab.u_ff]))


def _law_numpy(setup, q, qd, k):
    robot = setup["robot"]
    dyn = dyn_mod.dynamics(robot)
    c = setup["cfg"].controller
    tab = cf.reference_table(robot, c, setup["ref"], setup["cfg"].step)
    f = cf.controller_law(robot, dyn, c)
    n = dyn.n
    out = f(q, qd, tab.q_d[k], tab.qd_d[k], tab.u_ff[k], np.broadcast_to(c.kp, (n,)),
            np.broadcast_to(c.kv, (n,)), dyn.p0)
    return np.asarray(out[0]).ravel()


@pytest.mark.parametrize("version", [2, 3])
def test_law_equals_casadi_function(setup, version):
    """The FMU's command at t0 for given inputs is control_function's (CasADi, evaluated here)."""
    snames = names_mod.state_names(setup["robot"])
    x = np.array([0.002, 3.0, -2.0, 0.01, 0.5, -0.3])
    start = {"q." + s: v for s, v in zip(snames, x)}
    r = simulate_fmu(str(setup["fmus"][version]["controller"]), stop_time=0.0, step_size=0.004,
                     output_interval=0.004, start_values=start, fmi_type="CoSimulation",
                     output=[f"seg1.p{i}_cmd" for i in (1, 2, 3)])
    got = np.array([r[f"seg1.p{i}_cmd"][0] for i in (1, 2, 3)])
    want = _law_numpy(setup, x[:3], x[3:], 0)
    assert np.allclose(got, want, rtol=1e-12, atol=1e-9)


@pytest.mark.parametrize("ft", ["CoSimulation", "ModelExchange"])
def test_sampled_and_held(setup, ft):
    """Outputs change only at k / sample_rate; q_d follows the table (zero-order hold)."""
    robot, cfg = setup["robot"], setup["cfg"]
    tab = cf.reference_table(robot, cfg.controller, setup["ref"], cfg.step)
    r = simulate_fmu(str(setup["fmus"][2]["controller"]), stop_time=0.1, step_size=1e-3,
                     output_interval=1e-3, fmi_type=ft, output=["q_d.seg1.kx", "seg1.p1_cmd"])
    grid = np.arange(101) * 1e-3
    idx = [np.nonzero(np.abs(r["time"] - t) < 1e-9)[0][-1] for t in grid]
    kx, u1 = r["q_d.seg1.kx"][idx], r["seg1.p1_cmd"][idx]
    k = np.floor(grid * cfg.controller.rate_hz + 1e-9).astype(int)
    assert np.array_equal(kx, tab.q_d[k, 1])
    change = np.nonzero(np.diff(u1) != 0)[0] + 1
    assert len(change) > 5
    assert np.allclose((grid[change] * cfg.controller.rate_hz) % 1.0, 0.0, atol=1e-6)


def test_missing_table_is_an_instantiation_error(setup, tmp_path):
    src = setup["fmus"][2]["controller"]
    bad = tmp_path / src.name
    with zipfile.ZipFile(src) as zi, zipfile.ZipFile(bad, "w") as zo:
        for item in zi.infolist():
            if item.filename != "resources/reference.csv":
                zo.writestr(item, zi.read(item.filename))
    msgs = []
    with pytest.raises(Exception):
        simulate_fmu(str(bad), stop_time=0.01, logger=lambda *a: msgs.append(a[-1]))
    assert any(b"reference table" in (m if isinstance(m, bytes) else str(m).encode())
               for m in msgs)


@pytest.mark.parametrize("version", [2, 3])
def test_fmu_loop_equals_python_master_cs(setup, version):
    """Co-simulation: the FMU-only loop reproduces softpcc.loop.master.simulate bit for bit."""
    robot, cfg, ref, fm = setup["robot"], setup["cfg"], setup["ref"], setup["fmus"][version]
    cfg = dataclasses.replace(cfg, fmi_version=version, interface="cs")
    res = cosim.simulate(robot, ref, cfg, fm)
    out = cf.simulate_fmu_loop(robot, cfg, fm, q_start=ref.q[0])
    tip = np.stack([res["x"], res["y"], res["z"]], axis=1)
    assert np.ptp(tip[:, 0]) > 5e-3                      # the robot moves
    assert np.array_equal(out["tip"], tip)
    assert np.array_equal(out["u_cmd"], res.stack([u + "_cmd" for u in names_mod.input_names(robot)]))


def test_fmu_loop_equals_python_master_me(setup):
    """Model exchange (the master's RK4 for every FMU): agreement to rounding."""
    robot, cfg, ref, fm = setup["robot"], setup["cfg"], setup["ref"], setup["fmus"][2]
    cfg = dataclasses.replace(cfg, interface="me")
    res = cosim.simulate(robot, ref, cfg, fm)
    out = cf.simulate_fmu_loop(robot, cfg, fm, q_start=ref.q[0])
    tip = np.stack([res["x"], res["y"], res["z"]], axis=1)
    assert np.abs(out["tip"] - tip).max() < 1e-12
    assert np.abs(out["u_cmd"] - res.stack([u + "_cmd" for u in names_mod.input_names(robot)])).max() < 1e-6


@pytest.mark.parametrize("version", [2, 3])
def test_compile_from_sources(setup, tmp_path, version):
    """sources/ alone (the files the FMU lists) compile with plain gcc to the same numbers."""
    src_fmu = setup["fmus"][version]["controller"]
    d = compile_from_sources(src_fmu, version, tmp_path)
    kw = dict(stop_time=0.05, step_size=4e-3, output_interval=4e-3, output=["seg1.p1_cmd"],
              start_values={"q.seg1.kx": 2.0})
    a = simulate_fmu(str(src_fmu), **kw)
    b = simulate_fmu(str(d), **kw)
    np.testing.assert_array_equal(a["seg1.p1_cmd"], b["seg1.p1_cmd"])
