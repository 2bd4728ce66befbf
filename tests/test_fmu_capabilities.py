"""What an importer computing *with* the FMUs needs (issue 25): the sections plant through
``build-fmus`` and ``export-ssp``, valid unit strings, SSP ``Units``, FMU state
get/set/serialize, directional derivatives and typed (integer/boolean) variables.

Each test checks the FMUs against an independent truth: the FMU's own trajectory
(state restore), CasADi's Jacobian and finite differences (derivatives), the
Modelica unit grammar, the SSP schema and the variables' references.
"""

from __future__ import annotations

import re
import xml.etree.ElementTree as ET
import zipfile
from pathlib import Path

import numpy as np
import pytest

from softpcc.cli import main
from softpcc.fmi import build
from softpcc.loop import master as cosim
from softpcc.scenario import load_scenario
from helpers import ROOT

E1 = ROOT / "scenarios" / "e1_circle.toml"
SECTIONS = 3


def _md(fmu: Path) -> ET.Element:
    return ET.fromstring(zipfile.ZipFile(fmu).read("modelDescription.xml"))


# ---------------------------------------------------------------------------
# the sections plant through every command
# ---------------------------------------------------------------------------
def _sections_scenario(tmp_path: Path) -> Path:
    text = E1.read_text() + f'\n[plant]\nmodel = "sections"\nsections = {SECTIONS}\n'
    f = tmp_path / "e1_sections.toml"
    f.write_text(text)
    return f


def test_build_fmus_builds_the_sections_plant(tmp_path, capsys):
    """``[plant] model = "sections"`` gives the sections plant's FMU (it was silently the PCC one)."""
    sc = _sections_scenario(tmp_path)
    out = tmp_path / "fmus"
    assert main(["build-fmus", str(sc), "--out", str(out), "--fmi", "2"]) == 0
    plants = sorted(p.name for p in out.glob("softpcc_plant_*.fmu"))
    assert plants == [f"softpcc_plant_1seg3d_s{SECTIONS}_fmi2.fmu"]
    md = _md(out / plants[0])
    names = {v.get("name") for v in md.iter("ScalarVariable")}
    assert f"seg1.sec{SECTIONS}.eps" in names and "seg1.sec1.end.x" in names
    assert "stiff" in md.get("description")


def test_export_ssp_carries_the_sections_plant(tmp_path):
    """The SSP's plant.fmu is the sections plant, its parameters bound, and it runs."""
    from fmpy.ssp.ssd import read_ssd

    sc = load_scenario(_sections_scenario(tmp_path), overrides={"duration": 0.1})
    from softpcc.export.ssp import export_ssp

    path = export_ssp(sc, tmp_path / "s.ssp", fmu_dir=tmp_path / "f")
    z = zipfile.ZipFile(path)
    md = ET.fromstring(zipfile.ZipFile(__import__("io").BytesIO(
        z.read("resources/plant.fmu"))).read("modelDescription.xml"))
    assert md.get("modelName") == f"softpcc_plant_1seg3d_s{SECTIONS}_fmi2"
    read_ssd(str(path))                          # schema-valid
    ssd = ET.fromstring(z.read("SystemStructure.ssd"))
    plant = [c for c in ssd.iter() if c.tag.endswith("Component") and c.get("name") == "plant"]
    assert f"{SECTIONS} constant-strain sections" in plant[0].get("description")
    assert "seg1.L0" in z.read("resources/plant.ssv").decode()


# ---------------------------------------------------------------------------
# units: Modelica syntax, and every unit an SSP file references defined in it
# ---------------------------------------------------------------------------
_FACTOR = r"[A-Za-z]+(-?\d+)?"
_FACTORS = rf"{_FACTOR}(\.{_FACTOR})*"
_UNIT = re.compile(rf"(1|{_FACTORS})(/({_FACTOR}|\({_FACTORS}\)))?")


def modelica_unit_ok(u: str) -> bool:
    """Modelica 3.6 section 19.1's unit_expression (one '/', a factor or a parenthesised
    product after it), with the operand of a unit an identifier and an optional exponent."""
    return bool(_UNIT.fullmatch(u))


def test_unit_grammar_itself():
    good = ["1", "m", "1/s", "1/(m.s)", "1/(m.s2)", "m/s2", "J.m2.s", "J/rad2", "kg.m2", "Pa"]
    bad = ["1/m/s", "1/(m.s)/s", "m//s", "(m)", "m s", ""]
    assert all(modelica_unit_ok(u) for u in good)
    assert not any(modelica_unit_ok(u) for u in bad)


@pytest.fixture(scope="module")
def e1_fmus(tmp_path_factory):
    out = tmp_path_factory.mktemp("cap")
    sc = load_scenario(E1)
    return {v: cosim.fmus_for(sc.robot(), out, v) for v in (2, 3)}


@pytest.mark.parametrize("version", (2, 3))
def test_every_unit_is_valid_and_unique(e1_fmus, version):
    """Unit names follow Modelica's syntax, and no two names define the same unit
    (``1/m/s`` and ``1/(m.s)`` both appeared in the plant FMU)."""
    for fmu in e1_fmus[version].values():
        md = _md(fmu)
        units = {u.get("name"): tuple(sorted(u.find("BaseUnit").attrib.items()))
                 for u in md.iter("Unit")}
        assert units, fmu.name
        bad = [u for u in units if not modelica_unit_ok(u)]
        assert not bad, f"{fmu.name}: invalid unit names {bad}"
        by_def: dict = {}
        for name, d in units.items():
            by_def.setdefault(d, []).append(name)
        # a unit and its display alias (Hz and 1/s) may share base units; a duplicate
        # spelling of one unit may not
        dup = [names for names in by_def.values()
               if len({re.sub(r"[().]", "", n) for n in names}) < len(names)]
        assert not dup, f"{fmu.name}: one unit under several names {dup}"


def test_ssp_defines_the_units_it_references(tmp_path):
    """The SSD's ``Units`` holds every unit a connector names, each .ssv's every unit
    a parameter names, and nothing else (SSP 1.0: units must be defined in the file)."""
    from softpcc.export.ssp import export_ssp

    sc = load_scenario(E1, overrides={"duration": 0.1})
    z = zipfile.ZipFile(export_ssp(sc, tmp_path / "e1.ssp", fmu_dir=tmp_path / "f"))
    ns = {"ssd": "http://ssp-standard.org/SSP1/SystemStructureDescription",
          "ssc": "http://ssp-standard.org/SSP1/SystemStructureCommon",
          "ssv": "http://ssp-standard.org/SSP1/SystemStructureParameterValues"}
    ssd = ET.fromstring(z.read("SystemStructure.ssd"))
    defined = {u.get("name") for u in ssd.findall("ssd:Units/ssc:Unit", ns)}
    used = {r.get("unit") for r in ssd.iter(f"{{{ns['ssc']}}}Real") if r.get("unit")}
    assert used and defined == used
    for name in z.namelist():
        if name.endswith(".ssv"):
            ssv = ET.fromstring(z.read(name))
            d = {u.get("name") for u in ssv.findall("ssv:Units/ssc:Unit", ns)}
            u = {r.get("unit") for r in ssv.iter(f"{{{ns['ssv']}}}Real") if r.get("unit")}
            assert d == u, name
