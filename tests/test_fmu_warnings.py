"""Every FMU's ``sources/`` compiles warning-free with gcc and clang.

Flags: ``-std=c99 -Wall -Wextra -pedantic -O2`` (optimisation on, since some
warnings, e.g. maybe-uninitialized, need the optimiser's data flow).  A
compiler that is not installed skips its cases with the reason;
``.ci/run`` installs clang so CI covers both.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))
from toy_model import built_fmu  # noqa: E402

STRICT = ("-std=c99", "-Wall", "-Wextra", "-pedantic", "-O2", "-fPIC")
COMPILERS = ("gcc", "clang")
TEST_FMUS = [("plant", 1), ("regulator", 3), ("imu", 1), ("camera", 2)]


@pytest.fixture(scope="module")
def real_fmus(tmp_path_factory):
    """The E1 scenario's plant and controller FMUs (FMI 2 and 3).

    Built exactly as tests/test_controller_fmu.py builds them, so that the
    FMU cache serves both.
    """
    from softpcc.export import controller_fmu as cf
    from softpcc.loop.fmus import fmus_for
    from softpcc.loop.config import loop_config
    from softpcc.scenario import load_scenario

    out = tmp_path_factory.mktemp("warn")
    sc = load_scenario(Path(__file__).resolve().parents[1] / "scenarios" / "e1_circle.toml",
                       overrides={"duration": 1.0, "estimator.kind": "true"})
    cfg = loop_config(sc)
    ref = cf.scenario_reference(sc, cfg)
    res = {}
    for v in (2, 3):
        res[("plant", v)] = fmus_for(sc.robot(), out, v)["plant"]
        res[("controller", v)] = cf.build_scenario_controller_fmu(sc, out, v, cfg=cfg,
                                                                  reference=ref)
    return res


def _compile_all(fmu: Path, cc: str, where: Path) -> str:
    d = where / f"{fmu.stem}_{cc}"
    with zipfile.ZipFile(fmu) as z:
        for name in z.namelist():
            if name.startswith("sources/"):
                z.extract(name, d)
    src = d / "sources"
    c_files = sorted(p.name for p in src.glob("*.c"))
    assert c_files, f"{fmu.name}: no C sources"
    messages = []
    for c in c_files:
        proc = subprocess.run([cc, *STRICT, "-I", ".", "-c", c, "-o", f"{c}.o"], cwd=src,
                              capture_output=True, text=True, timeout=600)
        assert proc.returncode == 0, f"{cc} failed on {fmu.name}/{c}:\n{proc.stderr}"
        messages.append(proc.stderr.strip())
    return "\n".join(m for m in messages if m)


def _need(cc):
    if shutil.which(cc) is None:
        pytest.skip(f"{cc} is not installed (apt-get install {cc}; .ci/run installs it)")


@pytest.mark.parametrize("cc", COMPILERS)
@pytest.mark.parametrize("version", (2, 3))
@pytest.mark.parametrize("kind,n", TEST_FMUS)
def test_component_sources_compile_without_warnings(kind, n, version, cc, tmp_path):
    _need(cc)
    warnings = _compile_all(built_fmu(kind, version, n), cc, tmp_path)
    assert warnings == "", warnings


@pytest.mark.parametrize("cc", COMPILERS)
@pytest.mark.parametrize("version", (2, 3))
@pytest.mark.parametrize("which", ["plant", "controller"])
def test_real_sources_compile_without_warnings(real_fmus, which, version, cc, tmp_path):
    _need(cc)
    warnings = _compile_all(real_fmus[(which, version)], cc, tmp_path)
    assert warnings == "", warnings


def test_mark_unused_parameters():
    from softpcc.csource import mark_unused_parameters

    src = ("static int f(const double** arg, double* w, int mem) {\n  return 0;\n}\n"
           "void g(void) {\n}\n  if (a) {\n")
    out = mark_unused_parameters(src)
    assert "(void)arg; (void)w; (void)mem;" in out
    assert "void g(void) {\n}\n" in out        # nothing for g(void) ...
    assert out.endswith("  if (a) {\n")       # ... nor for a statement
