"""Helpers shared by the test files (import as ``from helpers import ...``).

pytest puts this folder on ``sys.path`` (``rootdir``-relative, no package),
so every test file can import it, as they import ``toy_model``.
"""

from __future__ import annotations

import shutil
import subprocess
import xml.etree.ElementTree as ET
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
"""The checkout."""

SCENARIOS = ROOT / "scenarios"

MINIMAL_SCENARIO = """
[trajectory]
kind = "expr"
t_end = 1.0
points = 5
x = "0.01*cos(t)"
y = "0.01*sin(t)"
z = 0.06
"""
"""The smallest valid (IK-only) scenario: a 10 mm circle 60 mm above the base."""

PLATFORM = {2: "linux64", 3: "x86_64-linux"}
"""The native binary folder by FMI version."""


def compile_from_sources(fmu: Path, version: int, workdir: Path) -> Path:
    """Unzip ``fmu``, delete its binaries and compile ``sources/`` alone with gcc.

    Returns the unzipped directory, now holding the freshly compiled native
    binary, for FMPy to simulate beside the original.
    """
    from fmpy import extract

    d = Path(extract(str(fmu), unzipdir=str(workdir / "x")))
    shutil.rmtree(d / "binaries")
    src = d / "sources"
    if version == 3:
        bd = ET.parse(src / "buildDescription.xml").getroot()
        files = [f.get("name") for f in bd.iter("SourceFile")]
        ident = bd.find("BuildConfiguration").get("modelIdentifier")
    else:
        cs = ET.parse(d / "modelDescription.xml").getroot().find("CoSimulation")
        files = [f.get("name") for f in cs.iter("File")]
        ident = cs.get("modelIdentifier")
    lib = d / "binaries" / PLATFORM[version] / f"{ident}.so"
    lib.parent.mkdir(parents=True)
    subprocess.run(["gcc", "-O2", "-shared", "-fPIC", "-I.", "-o", str(lib), *files, "-lm"],
                   cwd=src, check=True, capture_output=True, timeout=120)
    return d
