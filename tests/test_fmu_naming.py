"""FMUs that connect by name and explain themselves (issue 13, item 5).

* every connection of the master's loop and of the SSP joins two variables of the
  same name, an output to an input of the same unit, and ``results.csv`` records
  them under these names;
* the plant's initial states are parameters (``<state>_start``) that set the state;
* every description has a ``generationDateAndTime``, independent of the build time;
* libcosim (FMI Library) logs no error or warning when loading any FMU or the SSP;
* ``fmus/VARIABLES.md`` is what :mod:`softpcc.export.variables` generates.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import textwrap
import zipfile
from pathlib import Path

import numpy as np
import pytest
from fmpy import read_model_description

from softpcc.export import ssp, variables
from softpcc.fmi import build as fmi_build
from softpcc.loop import wiring
from softpcc.loop.fmus import fmus_for
from softpcc.loop.config import loop_config
from softpcc.loop import scenario_run
from softpcc.model import names as names_mod
from softpcc.scenario import load_scenario
from helpers import ROOT

E1 = ROOT / "scenarios" / "e1_circle.toml"


@pytest.fixture(scope="module")
def e1(tmp_path_factory):
    out = tmp_path_factory.mktemp("naming")
    sc = load_scenario(E1, overrides={"duration": 0.5, "estimator.kind": "true"})
    fmus = variables.reference_fmus(out)
    path = ssp.export_ssp(sc, out / "e1.ssp", fmu_dir=out / "ssp_fmus")   # its own controller
    # the whole loop as `softpcc run` runs it: sensors with noise, the Kalman estimator
    sc_w = load_scenario(E1, overrides={"duration": 2.0})
    whole = ssp.export_ssp(sc_w, out / "e1_whole.ssp", fmu_dir=out / "ssp_fmus", whole_loop=True)
    return dict(sc=sc, robot=sc.robot(), fmus=fmus, ssp=path, out=out, sc_w=sc_w, whole=whole)


def _vars(fmu) -> dict:
    return {v.name: v for v in read_model_description(str(fmu), validate=False).modelVariables}


def _check_connection(a, b, out_var, in_var):
    assert out_var.causality == "output", f"{a}: {out_var.name} is {out_var.causality}"
    assert in_var.causality == "input", f"{b}: {in_var.name} is {in_var.causality}"
    assert out_var.unit == in_var.unit, f"{out_var.name}: {out_var.unit} -> {in_var.unit}"
    assert out_var.type == in_var.type, f"{out_var.name}: {out_var.type} -> {in_var.type}"


def test_master_wiring_connects_equal_names(e1):
    """Every connection of the master's loop joins an output and an input of one name."""
    conns = wiring.loop_connections(e1["robot"])
    fv = {role: _vars(path) for role, path in e1["fmus"].items()}
    fv["controller"] = fv["controller with estimator"]     # the loop's whole controller side
    roles = {c[0] for c in conns} | {c[2] for c in conns}
    assert roles == set(ssp.WHOLE_LOOP)
    for a, ac, b, bc in conns:
        assert ac == bc, f"{a}.{ac} -> {b}.{bc}"
        _check_connection(a, b, fv[a][ac], fv[b][bc])
    # every input of the plant, regulator and sensors is driven, each exactly once
    for role in ssp.WHOLE_LOOP:
        inputs = [n for n, v in fv[role].items() if v.causality == "input"]
        driven = [bc for _, _, b, bc in conns if b == role]
        assert sorted(driven) == sorted(inputs), role


@pytest.mark.parametrize("whole_loop", [False, True])
def test_ssp_connections_are_the_masters_and_connect_equal_names(e1, whole_loop):
    """The SSP's connections (walked in its SystemStructure.ssd) are the master's among its
    components (all of them for the whole loop), each between connectors of the same name,
    output to input, equal units."""
    comps = ssp.WHOLE_LOOP if whole_loop else ssp.COMPONENTS
    with zipfile.ZipFile(e1["whole" if whole_loop else "ssp"]) as z:
        ssd = z.read("SystemStructure.ssd").decode()
        assert sorted(n[len("resources/"):-4] for n in z.namelist() if n.endswith(".fmu")) \
            == sorted(comps)
        fv = {c: _vars_from_bytes(z.read(f"resources/{c}.fmu"),
                                  e1["out"] / f"{c}_{whole_loop}_ssp.fmu") for c in comps}
    found = re.findall(r'<ssd:Connection startElement="(\w+)" startConnector="([^"]+)" '
                       r'endElement="(\w+)" endConnector="([^"]+)"/>', ssd)
    assert found and found == ssp.ssp_connections(e1["robot"], whole_loop)
    if whole_loop:
        assert found == wiring.loop_connections(e1["robot"])
    assert set(found) <= set(wiring.loop_connections(e1["robot"]))
    # each component's connectors and their SSP types (Real; the visibility flags Boolean)
    blocks = {m[1]: m[2] for m in re.finditer(r'<ssd:Component name="(\w+)"(.*?)</ssd:Component>',
                                               ssd, re.S)}
    ssp_type = {"Real": "Real", "Float64": "Real", "Boolean": "Boolean"}
    for a, ac, b, bc in found:
        assert ac == bc
        _check_connection(a, b, fv[a][ac], fv[b][bc])
        for comp, name, kind in ((a, ac, "output"), (b, bc, "input")):
            assert f'<ssd:Connector name="{name}" kind="{kind}">' in ssd, (comp, name)
            t = re.search(f'<ssd:Connector name="{re.escape(name)}" kind="{kind}"><ssc:(\\w+)',
                          blocks[comp])
            assert t and t[1] == ssp_type[fv[comp][name].type], (comp, name, t and t[1])
    assert any(ac.endswith(".visible") for _, ac, _, _ in found) == whole_loop


def _vars_from_bytes(data: bytes, path: Path) -> dict:
    path.write_bytes(data)
    return _vars(path)


def test_results_columns_carry_the_fmu_names(e1):
    """results.csv records each connected signal under its FMU name."""
    res = scenario_run.run_scenario(e1["sc"], None, fmus=e1["fmus"])
    for a, ac, b, bc in wiring.loop_connections(e1["robot"]):
        if a == "plant" and b in ("imu", "camera"):
            continue                        # the true pose: recorded as the tip x, y, z
        assert ac in res.signals, ac
    # a rate recorded as the plant outputs it, and equal to the slope of its position
    r, q = res["q.seg1.kx_dot"], res["q.seg1.kx"]
    slope = np.gradient(q, res.t)
    assert np.abs(r).max() > 0.1
    assert np.abs(slope - r)[5:-5].max() < 0.05 * np.abs(r).max()


def test_initial_states_are_parameters(e1):
    """``<state>_start`` are parameters and set the states (read back through the outputs)."""
    from softpcc.fmi.instance import Instance

    robot = e1["robot"]
    fv = _vars(e1["fmus"]["plant"])
    snames = names_mod.state_names(robot)
    for s in snames:
        v = fv[fmi_build.start_parameter_name(s)]
        assert v.causality == "parameter" and v.variability == "fixed"
        assert fv[s].causality == "local" and fv[s].initial == "calculated"
    x0 = np.array([0.01, 2.0, -1.5, 0.02, 0.3, -0.4])
    for itf in ("cs", "me"):
        inst = Instance(e1["fmus"]["plant"], "plant", itf,
                        {fmi_build.start_parameter_name(s): x for s, x in zip(snames, x0)})
        try:
            np.testing.assert_array_equal(inst.get_by_name(["q." + s for s in snames]), x0)
            np.testing.assert_array_equal(inst.get_by_name(snames), x0)
        finally:
            inst.free()


def test_generation_date_is_set_and_reproducible(e1, tmp_path, monkeypatch):
    """Every FMU states when it was generated; the date is the builder's (or
    SOURCE_DATE_EPOCH), so rebuilding gives identical bytes."""
    for path in e1["fmus"].values():
        md = read_model_description(str(path), validate=False)
        assert md.generationDateAndTime == fmi_build.GENERATION_DATE
    monkeypatch.setenv("SOURCE_DATE_EPOCH", "1700000000")
    assert fmi_build.generation_date() == "2023-11-14T22:13:20Z"
    a = fmi_build.build_component_fmu("imu", 1, tmp_path / "a", cache=False)
    b = fmi_build.build_component_fmu("imu", 1, tmp_path / "b", cache=False)
    assert a.read_bytes() == b.read_bytes()
    assert read_model_description(str(a)).generationDateAndTime == "2023-11-14T22:13:20Z"
    monkeypatch.setenv("SOURCE_DATE_EPOCH", "soon")
    with pytest.raises(ValueError, match="SOURCE_DATE_EPOCH"):
        fmi_build.generation_date()


def test_descriptions_state_units(e1):
    """Every real signal of every FMU has a unit and a description naming it (a Boolean,
    the camera's cam.seg<i>.visible, has no unit in FMI)."""
    for role, path in e1["fmus"].items():
        for v in _vars(path).values():
            assert v.description, (role, v.name)
            if v.causality in ("input", "output") and v.type not in ("Real", "Float64"):
                assert v.type == "Boolean" and v.unit is None, (role, v.name, v.type)
            elif v.causality in ("input", "output"):
                assert v.unit, (role, v.name)
                assert f"[{v.unit}]" in v.description, (role, v.name, v.description)


_LOADER = textwrap.dedent("""
    import sys
    from libcosimpy.CosimExecution import CosimExecution
    from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
    from libcosimpy.CosimSlave import CosimLocalSlave

    log_output_level(CosimLogLevel.DEBUG)
    step = int(sys.argv[1])
    for path in sys.argv[3:]:
        ex = CosimExecution.from_step_size(step)
        ex.add_local_slave(CosimLocalSlave(fmu_path=path, instance_name="fmu"))
        assert ex.simulate_until(5 * step), path
    for d in sys.argv[2].split(","):
        ex = CosimExecution.from_ssp_file(d, step_size=step)
        assert ex.simulate_until(5 * step), d
    print("loaded", len(sys.argv) - 3, "FMUs and the SSPs")
""")


def test_libcosim_logs_no_error_or_warning(e1, tmp_path):
    """libcosim loads and initialises every FMU and both SSPs (their parameter sets applied)
    with its log captured (a subprocess's output): no error or warning line."""
    pytest.importorskip("libcosimpy")
    dirs = []
    for key in ("ssp", "whole"):
        dirs.append(tmp_path / key)
        zipfile.ZipFile(e1[key]).extractall(dirs[-1])
    h = int(round(loop_config(e1["sc"]).step * 1e9))
    fmus = [str(p) for p in e1["fmus"].values()]
    proc = subprocess.run([sys.executable, "-c", _LOADER, str(h), ",".join(map(str, dirs)),
                           *fmus],
                          capture_output=True, text=True, timeout=300,
                          env={**os.environ, "PYTHONUNBUFFERED": "1"})
    log = proc.stdout + proc.stderr
    assert proc.returncode == 0, log[-3000:]
    assert f"loaded {len(fmus)} FMUs and the SSPs" in log
    # the log is captured: FMI Library's parser reports at debug level
    assert log.count("Parsing model description XML") >= len(fmus)
    bad = [ln for ln in log.splitlines() if re.search(r"\[(warning|error|fatal)\]", ln)]
    assert not bad, "\n".join(bad[:10])


def test_variable_reference_is_up_to_date(e1):
    """fmus/VARIABLES.md is the reference generated from the FMUs of scenario E1
    (regenerate: ``python -c "from softpcc.export.variables import *; write_variable_reference()"``)."""
    text = variables.variable_reference(e1["fmus"])
    assert variables.DEFAULT_PATH.read_text() == text
    for role in variables.ROLES:
        assert f"## {role}: " in text
    assert "| `seg1.p1_cmd` | input |" in text and "| `seg1.eps_start` | parameter |" in text


def test_libcosim_runs_the_whole_loop_like_softpcc_run(e1, tmp_path):
    """The whole-loop SSP (plant, regulator, IMU, camera, controller FMU with the Kalman
    estimator; E1 with its sensor noise) run by libcosim follows ``softpcc run``'s tip.

    libcosim's fixed-step master is Jacobi-type: the command reaches the regulator one
    step (4 ms) later than in the master, which reads the plant and writes the regulator
    within the step; the sensors' noise is the same (same seeds, same sample instants).
    Tolerance: max 5e-5 m, rms 1e-5 m of the tip over 2 s (measured 7.4e-6 m and
    1.2e-6 m, against a circle of 20 mm radius)."""
    pytest.importorskip("libcosimpy")
    from libcosimpy.CosimExecution import CosimExecution
    from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
    from libcosimpy.CosimObserver import CosimObserver

    log_output_level(CosimLogLevel.ERROR)
    sc, cfg = e1["sc_w"], loop_config(e1["sc_w"])
    assert cfg.estimator == "kalman"
    d = tmp_path / "whole"
    zipfile.ZipFile(e1["whole"]).extractall(d)
    h = cfg.step
    ex = CosimExecution.from_ssp_file(str(d), step_size=int(round(h * 1e9)))
    idx = {s.name.decode(): s.index for s in ex.slave_infos()}
    assert set(idx) == set(ssp.WHOLE_LOOP)
    vp = {n: v.valueReference for n, v in _vars(d / "resources" / "plant.fmu").items()}
    obs = CosimObserver.create_last_value()
    ex.add_observer(obs)
    rows = []
    for _ in range(int(round(cfg.duration / h))):
        assert ex.step()
        rows.append(obs.last_real_values(idx["plant"], [vp["tip.x"], vp["tip.y"], vp["tip.z"]]))
    res = scenario_run.run_scenario(sc, None, fmus=fmus_for(sc.robot(), e1["out"], 2))
    tip = np.stack([res["x"], res["y"], res["z"]], axis=1)[1:]
    assert np.ptp(tip[:, 0]) > 0.03                       # it tracks the circle
    dev = np.linalg.norm(np.array(rows) - tip, axis=1)
    print(f"libcosim whole loop vs softpcc run: tip max {dev.max():.3g} m, "
          f"rms {np.sqrt(np.mean(dev ** 2)):.3g} m")
    assert dev.max() <= 5e-5 and np.sqrt(np.mean(dev ** 2)) <= 1e-5


# --------------------------------------------------------------------------
# the Modelica package: arrays, mapped to the FMUs' names
# --------------------------------------------------------------------------
def _modelica_declarations(component: str, sizes: dict) -> dict:
    """``{name: (dims, declaration line)}`` of a component of modelica/SoftPCC, read from its text."""
    from softpcc.export import modelica as mo

    parts = component.split(".")
    if parts[0] == "Robots":
        text = (mo.PACKAGE / "Robots" / f"{parts[1]}.mo").read_text()
        text = re.search(rf"\n\s*(model|block) {parts[2]}\b(.*?)\n\s*end {parts[2]};", text, re.S)[2]
    else:
        text = (mo.PACKAGE.joinpath(*parts[:-1]) / f"{parts[-1]}.mo").read_text()
    decl = {}
    for line in text.splitlines():
        m = re.match(r"\s*(?:(?:parameter|discrete|constant|input|output)\s+)*([\w.]+)\s+(\w+)"
                     r"(?:\[([^\]]+)\])?", line)
        if m and m[1] not in ("equation", "algorithm", "end", "annotation", "model", "block"):
            try:  # sizes in N, n and literals (others, ":" or of local arrays, not needed here)
                dims = tuple(int(eval(d, {}, dict(sizes))) for d in m[3].split(",")) if m[3] else ()
            except (NameError, SyntaxError):
                dims = None
            decl[m[2]] = (dims, line)
    return decl


def test_modelica_names_map_onto_the_fmus_variables(e1):
    """Each row of the mapping (and of fmus/VARIABLES.md) joins a variable that the FMU
    has, with the causality it must have, to an element that the Modelica component
    declares, inside its array, as an input or output connector to match."""
    from softpcc.export import modelica as mo

    rows = mo.fmu_names_in_modelica(e1["robot"])
    N = e1["robot"].n_segments
    fmu_vars = {role: _vars(e1["fmus"][role]) for role in ("plant", "regulator", "imu", "camera",
                                                           "controller")}
    sizes = {"N": N, "n": 3 * N}
    for fmu, name, comp, mname in rows:
        v = fmu_vars[fmu].get(name)
        assert v is not None, (fmu, name)
        m = re.fullmatch(r"(\w+)(?:\[([\d, ]+)\])?(\.start)?", mname)
        assert m, mname
        decl = _modelica_declarations(comp, {**sizes, "n": N if comp.endswith("Camera") else 3 * N})
        assert m[1] in decl, (comp, mname)
        dims, line = decl[m[1]]
        idx = tuple(int(i) for i in m[2].split(",")) if m[2] else ()
        assert dims is not None and len(idx) == len(dims) and all(1 <= i <= d for i, d in zip(idx, dims)), (mname, line)
        if m[3]:  # an initial state: a parameter <state>_start of the FMU, the start of a state here
            assert v.causality == "parameter" and "start" in line and "fixed=true" in line, line
        elif v.causality == "parameter":
            assert "parameter" in line, line
        elif fmu == "plant" and name.startswith("q."):  # a state, read as plant.eps (no connector)
            assert v.causality == "output" and "fixed=true" in line and "Output" not in line, line
        elif fmu == "controller" and name.startswith("q_d."):  # the FMU computes the reference
            assert v.causality == "output" and "Input" in line, line
        else:
            assert v.causality in ("input", "output"), (fmu, name, v.causality)
            assert ("Input" if v.causality == "input" else "Output") in line, (name, line)
    # every connected variable of the FMUs has its place in the package
    mapped = {(f, n) for f, n, _, _ in rows}
    for role in ("plant", "regulator", "imu", "camera"):
        for name, v in fmu_vars[role].items():
            if v.causality in ("input",) or (v.causality == "output" and not re.match(
                    r"tip\.(q[wxyz]|roll|pitch|yaw)$", name)):
                assert (role, name) in mapped, (role, name)
    assert "## The same signals in the Modelica package" in variables.DEFAULT_PATH.read_text()
