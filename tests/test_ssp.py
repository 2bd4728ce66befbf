"""The whole loop as an SSP 1.0 package, run by FMPy's SSP master.

Tolerance.  FMPy's master (fmpy.ssp.simulation.simulate_ssp) is Jacobi-type
and starts every connector at 0: the controller's command reaches the
regulator one communication step (4 ms) later in the feedback path than in
softpcc.loop.master.simulate, and the regulator sees 0 instead of the first
command during the first step.  On E1 (1.5 s, 250 Hz, tip moving ~38 mm)
the tip then differs from run_scenario's by at most 3.1e-5 m (rms 4.5e-6 m);
the test asserts max <= 1e-4 m and rms <= 2e-5 m.
"""

from __future__ import annotations

import zipfile

import numpy as np
import pytest

from softpcc.loop.fmus import fmus_for
from softpcc.loop import scenario_run
from softpcc.export import ssp
from softpcc.cli import main
from softpcc.scenario import load_scenario
from helpers import ROOT

E1 = ROOT / "scenarios" / "e1_circle.toml"
DURATION = 1.5
TOL_MAX, TOL_RMS = 1e-4, 2e-5


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    out = tmp_path_factory.mktemp("ssp")
    sc = load_scenario(E1, overrides={"duration": DURATION, "estimator.kind": "true"})
    path = ssp.export_ssp(sc, out / "e1.ssp", fmu_dir=out / "fmus")
    res = scenario_run.run_scenario(sc, None, fmus=fmus_for(sc.robot(), out / "fmus", 2))
    return sc, path, res


def test_package_contents(exported):
    from fmpy.ssp.ssd import find_components, read_ssd

    sc, path, _ = exported
    names = zipfile.ZipFile(path).namelist()
    assert names[0] == "SystemStructure.ssd"
    for c in ("plant", "regulator", "controller"):
        assert f"resources/{c}.fmu" in names and f"resources/{c}.ssv" in names
    ssd = read_ssd(str(path))                   # validates against the SSP 1.0 schema
    comps = {c.name: c for c in find_components(ssd.system)}
    assert set(comps) == {"plant", "regulator", "controller"}
    assert len(ssd.system.connections) == 3 + 3 + 6
    reg = {p.name: float(p.value) for p in comps["regulator"].parameterBindings[0]
           .parameterValues[0].parameters}
    assert reg["delay"] == pytest.approx(sc.regulator.delay)
    assert reg["tau"] == pytest.approx(sc.regulator.tau)
    ctrl = {p.name: float(p.value) for p in comps["controller"].parameterBindings[0]
            .parameterValues[0].parameters}
    assert ctrl["kv[1]"] == pytest.approx(0.16) and ctrl["sample_rate"] == 250.0


def _tip(r):
    return np.stack([r["plant.tip.x"], r["plant.tip.y"], r["plant.tip.z"]], axis=1)


def test_fmpy_runs_ssp_and_matches_run_scenario(exported):
    _, path, res = exported
    r = ssp.simulate_ssp(path)
    h = 1.0 / 250.0
    assert len(r) == round(DURATION / h)
    assert np.allclose(r["time"], (np.arange(len(r)) + 1) * h)
    tip = np.stack([res["x"], res["y"], res["z"]], axis=1)[1:]
    assert np.ptp(tip[:, 0]) > 0.02
    d = np.linalg.norm(_tip(r) - tip, axis=1)
    print(f"FMPy SSP vs run_scenario: tip max {d.max():.3g} m, rms {np.sqrt(np.mean(d**2)):.3g} m")
    assert d.max() <= TOL_MAX
    assert np.sqrt(np.mean(d**2)) <= TOL_RMS


def test_parameter_bindings_take_effect(exported):
    """Without the bindings (FMU defaults: regulator delay 0.125 s, tau 0.02 s) the run differs."""
    from fmpy.ssp.simulation import simulate_ssp as fmpy_simulate_ssp

    _, path, res = exported
    h = 1.0 / 250.0
    r = fmpy_simulate_ssp(str(path), stop_time=DURATION - h / 2, step_size=h)
    tip = np.stack([res["x"], res["y"], res["z"]], axis=1)[1:]
    assert np.linalg.norm(_tip(r) - tip, axis=1).max() > 5 * TOL_MAX     # 6.3e-4 m


def test_cli_export_ssp(tmp_path, capsys):
    out = tmp_path / "cli" / "e1.ssp"
    rc = main(["export-ssp", str(E1), "--out", str(out), "--set", "duration=0.5"])
    assert rc == 0 and out.is_file()
    assert "export-ssp" in capsys.readouterr().out
    text = zipfile.ZipFile(out).read("SystemStructure.ssd").decode()
    assert 'stopTime="0.5"' in text
    assert 'name="imu"' not in text


def test_cli_export_ssp_whole_loop(tmp_path, capsys):
    """``--whole-loop`` adds the sensors and the estimator (its run: tests/test_fmu_naming.py)."""
    out = tmp_path / "cli" / "e1_whole.ssp"
    rc = main(["export-ssp", str(E1), "--out", str(out), "--whole-loop", "--set", "duration=0.5"])
    assert rc == 0
    z = zipfile.ZipFile(out)
    assert {f"resources/{c}.fmu" for c in ssp.WHOLE_LOOP} <= set(z.namelist())
    text = z.read("SystemStructure.ssd").decode()
    assert 'estimator="kalman"' in text and 'endElement="imu" endConnector="tip.R11"' in text


def test_cli_export_ssp_needs_closed_loop(tmp_path, capsys):
    rc = main(["export-ssp", str(ROOT / "scenarios" / "s2_flower_3seg.toml"),
               "--out", str(tmp_path / "x.ssp")])
    assert rc == 2 and "duration" in capsys.readouterr().err
