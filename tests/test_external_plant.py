"""An external plant FMU in the loop (``[plant] fmu``, issue 22 items 1-2).

The external plant is the PyElastica Cosserat rod of ``examples/elastica_robot``
(an FMI 3.0 FMU built with pythonfmu3, a model that shares no equation with
softpcc's), and softpcc's own PCC plant FMU given as if it were external.
Guarded here: the rod FMU passes FMPy's validator; its statics under
distributed actuation are the analytic constant-curvature arc; the interface
check names a missing, a renamed (fixed by ``[plant.map]``) and a wrong-unit
signal in one line and writes nothing; true-state estimation on a plant without
``q.*`` is refused with the reason; the external path wires the same loop as the
built-in one (bit-identical with the PCC FMU as the external plant); a short
closed-loop E1 on the rod through ``softpcc run``.
"""

from __future__ import annotations

import json
import math
import re
import runpy
import shutil
import zipfile
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("elastica")
pytest.importorskip("pythonfmu3")

from softpcc import cli  # noqa: E402
from softpcc.outputs.results import read_csv  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "elastica_robot"
E1 = ROOT / "scenarios" / "e1_circle.toml"


@pytest.fixture(scope="module")
def build():
    """The example's build module (``build_rod_fmu``, ``rod_parameters``)."""
    return runpy.run_path(str(EXAMPLE / "build.py"))


@pytest.fixture(scope="module")
def rod_fmu(build, tmp_path_factory):
    """The rod FMU of E1's robot, built once for the module."""
    return build["build_rod_fmu"](tmp_path_factory.mktemp("rod"), scenario=E1)


def _scenario(tmp_path: Path, fmu: Path, duration: float, extra: str = "") -> Path:
    """E1 for ``duration`` seconds with ``[plant] fmu`` (and ``extra`` TOML), in ``tmp_path``."""
    text = E1.read_text().replace("duration = 10.0", f"duration = {duration}")
    text = text.replace("figures = true", "figures = false")
    if fmu.parent != tmp_path:
        shutil.copy2(fmu, tmp_path / fmu.name)
    f = tmp_path / "e1_external.toml"
    f.write_text(text + f'\n[plant]\nfmu = "{fmu.name}"\n' + extra)
    return f


def _edit_fmu(src: Path, dst: Path, edit) -> Path:
    """A copy of an FMU with its modelDescription.xml passed through ``edit(text) -> text``."""
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for item in zin.infolist():
            data = zin.read(item.filename)
            if item.filename == "modelDescription.xml":
                data = edit(data.decode()).encode()
            zout.writestr(item, data)
    return dst


def _drop(xml: str, name: str) -> str:
    """A modelDescription without the variable ``name`` (and its ModelStructure entries)."""
    m = re.search(rf'<Float64 name="{re.escape(name)}"[^>]*?valueReference="(\d+)"[^>]*/>', xml)
    xml = xml.replace(m.group(0), "")
    return re.sub(rf'<(Output|InitialUnknown) valueReference="{m.group(1)}"[^>]*/>', "", xml)


def _run_cli(capsys, args) -> tuple[int, str]:
    rc = cli.main(args)
    return rc, capsys.readouterr().err


# ---------------------------------------------------------------------------
# the rod FMU itself
# ---------------------------------------------------------------------------
def test_rod_fmu_passes_fmpys_validator(rod_fmu):
    """FMPy's validator finds no problem in the rod's modelDescription (it failed on the
    first build, which had no ``time`` variable: FMI 3.0 needs one independent variable)."""
    from fmpy.validation import validate_fmu

    assert validate_fmu(str(rod_fmu)) == []


def test_rod_statics_are_the_analytic_arc(rod_fmu):
    """Without gravity, uniform distributed actuation makes a Cosserat rod a circular arc of
    the rest curvature and rest extension: the rod's tip and tip rotation at rest match the
    exact arc whose curvature follows from the bellows' moment A r_b p (bellow 1 on +X bends
    towards -X, bellow j at -(j-1) 120 deg), to its discretisation error.  (Without the
    rod's n / (n - 1) scaling of the rest curvature the tip was 10 % short of the arc's
    deflection: the clamped first element carries no curvature.)"""
    from softpcc.fmi.instance import Instance
    from softpcc.model.kinematics import segment_transform

    cfg = json.loads(zipfile.ZipFile(rod_fmu).read("resources/rod.json"))["parameters"]
    p = np.array([6000.0, -2000.0, 3000.0])
    inst = Instance(rod_fmu, "rod", "cs", {"gravity": 0.0, "seg1.p1": p[0], "seg1.p2": p[1],
                                           "seg1.p3": p[2], "settle_time": 3.0})
    try:
        names = ["tip.x", "tip.y", "tip.z"] + [f"tip.R{i}{j}" for i in (1, 2, 3) for j in (1, 2, 3)]
        got = inst.get_by_name(names)
    finally:
        inst.free()
    psi = -np.arange(3) * 2 * math.pi / 3
    ab, rb, L0 = cfg["bellow_area"], cfg["bellow_offset"], cfg["L0"]
    # PCC's bending vector theta (cos phi, sin phi): the moment about -y bends towards +x
    tx = -ab * rb * float(np.cos(psi) @ p) / cfg["EI"] * L0
    ty = -ab * rb * float(np.sin(psi) @ p) / cfg["EI"] * L0
    L = L0 * (1.0 + ab * p.sum() / cfg["EA"])
    tip, R = (np.asarray(a, float) for a in segment_transform(L, tx, ty))
    theta, n_el = math.hypot(tx, ty), cfg["elements"]
    assert theta > 0.3  # a real bend, not the straight rod
    # the discrete rod's element angles i theta / (n - 1) against the arc's (i + 1/2) theta / n:
    # a tip error of about L0 theta^2 / (12 n); allowed twice that (0.37 mm; measured 0.21 mm)
    err = np.linalg.norm(got[:3] - tip.ravel())
    assert err < L0 * theta ** 2 / (6 * n_el), (got[:3], tip.ravel())
    assert np.max(np.abs(got[3:].reshape(3, 3) - R)) < 1e-3, got[3:].reshape(3, 3) - R


# ---------------------------------------------------------------------------
# the interface check
# ---------------------------------------------------------------------------
def test_missing_signal_one_line_nothing_written(tmp_path, rod_fmu, capsys):
    """An FMU without ``tip.wz``: exit 2, one line naming the file and the variable, no output."""
    bad = _edit_fmu(rod_fmu, tmp_path / "rod_missing.fmu", lambda s: _drop(s, "tip.wz"))
    sc = _scenario(tmp_path, bad, 0.2)
    out = tmp_path / "out"
    rc, err = _run_cli(capsys, ["run", str(sc), "--out", str(out)])
    assert rc == 2
    line = err.strip().splitlines()[-1]
    assert "rod_missing.fmu" in line and "'tip.wz'" in line and "missing" in line, err
    assert len(err.strip().splitlines()) == 1, err
    assert not out.exists()
    rc = cli.main(["check", str(sc)])  # softpcc check finds it too, before any run
    got = capsys.readouterr()
    assert rc != 0 and "[plant] fmu" in got.out + got.err and "'tip.wz'" in got.out + got.err


def test_wrong_unit_one_line_nothing_written(tmp_path, rod_fmu, capsys):
    """An FMU whose ``seg1.p1`` is in kPa: refused, naming the unit found and the one expected."""
    bad = _edit_fmu(rod_fmu, tmp_path / "rod_kpa.fmu",
                    lambda s: re.sub(r'(<Float64 name="seg1\.p1"[^>]*?)unit="Pa"', r'\1unit="kPa"', s))
    sc = _scenario(tmp_path, bad, 0.2)
    out = tmp_path / "out"
    rc, err = _run_cli(capsys, ["run", str(sc), "--out", str(out)])
    assert rc == 2
    assert "'seg1.p1'" in err and "unit 'kPa', expected 'Pa'" in err, err
    assert len(err.strip().splitlines()) == 1, err
    assert not out.exists()


def test_renamed_signal_refused_then_fixed_by_plant_map(tmp_path, rod_fmu, capsys):
    """An FMU calling ``seg1.p2`` ``u2``: refused with the hint; ``[plant.map] "seg1.p2" = "u2"``
    runs it, and the run equals the one on the unrenamed FMU (value references unchanged)."""
    ren = _edit_fmu(rod_fmu, tmp_path / "rod_renamed.fmu",
                    lambda s: s.replace('name="seg1.p2"', 'name="u2"'))
    sc = _scenario(tmp_path, ren, 0.2)
    rc, err = _run_cli(capsys, ["run", str(sc), "--out", str(tmp_path / "no")])
    assert rc == 2 and "'seg1.p2'" in err and "[plant.map]" in err, err
    assert not (tmp_path / "no").exists()
    mapped = _scenario(tmp_path, ren, 0.2, '\n[plant.map]\n"seg1.p2" = "u2"\n')
    rc, err = _run_cli(capsys, ["run", str(mapped), "--out", str(tmp_path / "mapped"), "--quiet"])
    assert rc == 0, err
    plain = tmp_path / "plain"
    plain.mkdir()
    rc, err = _run_cli(capsys, ["run", str(_scenario(plain, rod_fmu, 0.2)), "--out",
                                str(tmp_path / "plain_out"), "--quiet"])
    assert rc == 0, err
    a, _ = read_csv(tmp_path / "mapped" / "results.csv")
    b, _ = read_csv(tmp_path / "plain_out" / "results.csv")
    for k in ("x", "y", "z", "seg1.p2", "imu.roll"):
        np.testing.assert_array_equal(a[k], b[k])


def test_true_state_estimation_refused_without_states(tmp_path, rod_fmu, capsys):
    """``[estimator] kind = "true"`` on the rod (no ``q.*`` outputs): refused, saying why."""
    sc = _scenario(tmp_path, rod_fmu, 0.2)
    sc.write_text(sc.read_text().replace('kind = "kalman"', 'kind = "true"'))
    rc, err = _run_cli(capsys, ["run", str(sc), "--out", str(tmp_path / "out")])
    assert rc == 2
    assert "q.seg1.eps" in err and "sensors" in err and "kalman" in err, err
    assert not (tmp_path / "out").exists()


def test_animation_refused_without_states(tmp_path, rod_fmu, capsys):
    """The animation draws the robot from q.*: refused before the run on the rod, nothing written
    (before, the whole run went through, then failed with '0 state columns q.*')."""
    sc = _scenario(tmp_path, rod_fmu, 0.2, "")
    sc.write_text(sc.read_text().replace("[outputs]", "[outputs]\nanimation = true"))
    rc, err = _run_cli(capsys, ["run", str(sc), "--out", str(tmp_path / "out")])
    assert rc == 2 and "[outputs] animation" in err and "q.*" in err, err
    assert not (tmp_path / "out").exists()


def test_map_of_an_unknown_signal_refused(tmp_path, rod_fmu, capsys):
    sc = _scenario(tmp_path, rod_fmu, 0.2, '\n[plant.map]\n"seg1.p9" = "u9"\n')
    rc, err = _run_cli(capsys, ["run", str(sc), "--out", str(tmp_path / "out")])
    assert rc == 2 and "[plant.map] seg1.p9" in err, err


def test_scenario_errors_of_an_external_plant(tmp_path, rod_fmu):
    """A missing file, and softpcc-model keys beside ``fmu``: one-line scenario errors."""
    from softpcc.errors import ScenarioError
    from softpcc.scenario import load_scenario

    sc = _scenario(tmp_path, rod_fmu, 0.2)
    text = sc.read_text()
    sc.write_text(text.replace(f'fmu = "{rod_fmu.name}"', 'fmu = "nowhere.fmu"'))
    with pytest.raises(ScenarioError, match=r'\[plant\] fmu = "nowhere.fmu": file not found'):
        load_scenario(sc)
    sc.write_text(text + "\n[plant.scale]\nmass = 1.1\n")
    with pytest.raises(ScenarioError, match=r"\[plant.scale\].*does not apply to an external"):
        load_scenario(sc)


# ---------------------------------------------------------------------------
# the loop on an external plant
# ---------------------------------------------------------------------------
def test_pcc_fmu_as_external_plant_is_the_builtin_loop(tmp_path):
    """softpcc's own PCC plant FMU given as ``[plant] fmu`` (with its q.* outputs, so even
    true-state estimation is allowed): the run is bit-identical to the built-in plant's
    (the same connections by name, the FMU's start values = the nominal robot)."""
    from softpcc.loop.fmus import fmus_for
    from softpcc.loop.scenario_run import run_scenario
    from softpcc.scenario import load_scenario

    base = load_scenario(E1, overrides={"duration": 0.4, "outputs.figures": False})
    pcc = fmus_for(base.robot())["plant"]
    ext = load_scenario(_scenario(tmp_path, pcc, 0.4))
    a, b = run_scenario(base), run_scenario(ext)
    assert b.summary["fmus"]["plant"]["external"] is True
    assert not a.summary["failed"] and not b.summary["failed"]
    for k in a.signals:
        np.testing.assert_array_equal(a.signals[k], b.signals[k], err_msg=k)


def test_short_closed_loop_e1_on_the_rod(tmp_path, rod_fmu, capsys):
    """0.3 s of E1 on the rod through ``softpcc run``: runs, no q.* columns (the rod has no
    PCC states; the estimate q_hat.* is there), the tip stays within 5 mm of the
    reference during the lead-in, and summary.json records the external plant."""
    sc = _scenario(tmp_path, rod_fmu, 0.3)
    out = tmp_path / "out"
    rc, err = _run_cli(capsys, ["run", str(sc), "--out", str(out), "--quiet"])
    assert rc == 0, err
    cols, units = read_csv(out / "results.csv")
    assert not [k for k in cols if k.startswith("q.")]
    assert "q_hat.seg1.kx" in cols and "imu.roll" in cols and "cam.seg1.end.x" in cols
    summary = json.loads((out / "summary.json").read_text())
    assert summary["plant"]["model"] == "external"
    assert summary["fmus"]["plant"]["fmi_version"] == "3.0"
    assert summary["failed"] is None
    assert np.max(np.asarray(cols["err"], float)) < 5e-3


@pytest.mark.slow
def test_e1_closed_loop_on_the_rod_4s(tmp_path, rod_fmu):
    """E1 for 4 s on the rod (the issue's target: the nominal RMS reported; BENCHMARKS.md):
    the loop holds the circle (RMS after the lead-in under 15 mm; 8.2 mm measured) and does
    not fail."""
    from softpcc.loop.scenario_run import run_scenario

    res = run_scenario(_scenario(tmp_path, rod_fmu, 4.0))
    assert res.summary["failed"] is None
    assert res.summary["rms_error_m"] < 15e-3, res.summary["rms_error_m"]


# ---------------------------------------------------------------------------
# the other commands on an external plant
# ---------------------------------------------------------------------------
def test_sweep_ships_the_external_fmu_to_workers(tmp_path, rod_fmu, capsys):
    """The study's bundle carries the external FMU's bytes and a worker's copy is what its
    scenario names (``plant.fmu`` override); ``plant.NAME`` the FMU does not have is refused
    before any run, in one line."""
    from softpcc.design.study.execution import make_bundle, materialise
    from softpcc.scenario import load_scenario

    sc = _scenario(tmp_path, rod_fmu, 0.2)
    bundle = make_bundle(sc, {})
    assert bundle.external_plant and bundle.fmus["plant"][1] == rod_fmu.read_bytes()
    scen, fmus, extra = materialise(bundle, tmp_path / "worker")
    assert load_scenario(scen, overrides=extra).plant.fmu == Path(fmus["plant"]).resolve()
    assert Path(fmus["plant"]).read_bytes() == rod_fmu.read_bytes()
    rc = cli.main(["sweep", "--scenario", str(sc), "--grid", "plant.seg1.a4=1,2",
                   "--scheduler", "serial", "--out", str(tmp_path / "bad")])
    err = capsys.readouterr().err
    assert rc == 2 and "plant.seg1.a4: not a parameter of" in err and err.count("\n") == 1, err
    assert not (tmp_path / "bad").exists()


@pytest.mark.slow
def test_sweep_on_a_local_cluster_sets_the_rods_own_parameter(tmp_path, rod_fmu, capsys):
    """``softpcc sweep`` on a local Dask cluster (the bundle's FMU on the worker) runs the rod
    for each value of its own parameter ``plant.seg1.EI`` (35 s under load: slow)."""
    sc = _scenario(tmp_path, rod_fmu, 0.2)
    out = tmp_path / "sweep"
    # plant.NAME sets the external FMU's own parameter NAME (here the rod's bending stiffness)
    rc = cli.main(["sweep", "--scenario", str(sc), "--grid", "plant.seg1.EI=0.0002,0.0003",
                   "--workers", "1", "--quiet", "--out", str(out)])
    assert rc == 0, capsys.readouterr().err
    rows = read_csv(out / "results.csv")[0]
    assert list(rows["error"]) == ["", ""], rows["error"]
    assert len(set(np.asarray(rows["rms_error_m"], float))) == 2


def test_learn_on_the_rod(tmp_path, rod_fmu, capsys):
    """``softpcc learn`` on the rod: two trials of 1.5 s, the second better than the first
    (measured 7.9 -> 4.4 mm)."""
    sc = _scenario(tmp_path, rod_fmu, 1.5)
    out = tmp_path / "learn"
    rc = cli.main(["learn", str(sc), "--trials", "2", "--quiet", "--out", str(out)])
    assert rc == 0, capsys.readouterr().err
    res = json.loads((out / "learn.json").read_text())
    rms = res["rms_error_m_per_trial"]
    assert rms[1] < rms[0], rms


def test_export_ssp_has_the_external_plant(tmp_path, rod_fmu, capsys):
    """``export-ssp --whole-loop``: the rod FMU is the plant component (its bytes), the
    controller's q.* inputs are not connected (the rod has none); without --whole-loop
    (the controller would read q.*) refused in one line."""
    sc = _scenario(tmp_path, rod_fmu, 0.5)
    ssp = tmp_path / "loop.ssp"
    rc = cli.main(["export-ssp", str(sc), "--whole-loop", "--out", str(ssp)])
    assert rc == 0, capsys.readouterr().err
    with zipfile.ZipFile(ssp) as z:
        assert z.read("resources/plant.fmu") == rod_fmu.read_bytes()
        ssd = z.read("SystemStructure.ssd").decode()
    assert 'startConnector="tip.R11"' in ssd and 'startConnector="q.seg1.eps"' not in ssd
    capsys.readouterr()  # the first export's progress (FMU builds on a cold cache)
    rc = cli.main(["export-ssp", str(sc), "--out", str(tmp_path / "no.ssp")])
    err = capsys.readouterr().err
    assert rc == 2 and "q.seg1.eps" in err and "--whole-loop" in err and err.count("\n") == 1
    assert not (tmp_path / "no.ssp").exists()


@pytest.mark.slow
def test_tune_on_the_rod(tmp_path, rod_fmu, capsys):
    """``softpcc tune`` on the rod: designed on the PCC model, refined and proven by
    co-simulation on the rod (1.5 s: paper gains 7.9 mm, tuned 7.4 mm measured)."""
    sc = _scenario(tmp_path, rod_fmu, 1.5)
    out = tmp_path / "tune"
    rc = cli.main(["tune", str(sc), "--quiet", "--out", str(out)])
    assert rc == 0, capsys.readouterr().err
    g = json.loads((out / "gains.json").read_text())
    cs = g["cosim"]
    assert set(cs["paper"]) == {"nominal"}
    assert cs["tuned"]["nominal"]["rms_error_m"] < cs["paper"]["nominal"]["rms_error_m"]


def test_bench_external_case_reads_the_summary_of_either_master(tmp_path):
    """`bench external`'s row on the PCC plant, which the compiled loop runs (its split has no
    Python parts: the row read ``fmu_set_and_step`` and failed with a KeyError)."""
    from softpcc.bench.external import _case, _scenario

    row = _case(_scenario(tmp_path, 1.0, None))
    assert row["master"] == "compiled" and row["failed"] is None
    assert 0 < row["loop_wall_s"] < row["run_wall_s"]
    assert row["realtime_factor_loop"] == pytest.approx(1.0 / row["loop_wall_s"])
    assert row["rms_error_m"] < 1e-4
