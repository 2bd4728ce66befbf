"""The build caches: keyed by everything an artefact is generated from, per checkout, clearable.

Independent truth: a changed input really changes what is used -- a copy of
the package in a temporary checkout is edited (a module the IK solver is
generated from, an FMU's C source, the compiler) and a fresh process must
rebuild instead of reusing the old artefact.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from softpcc import cli, native
from softpcc.fmi import build as fmu_build
from helpers import ROOT


def copy_checkout(tmp_path: Path) -> Path:
    """A copy of this checkout's ``python/`` and ``fmus/`` sources (a second checkout)."""
    dst = tmp_path / "checkout"
    shutil.copytree(ROOT / "python", dst / "python",
                    ignore=shutil.ignore_patterns("__pycache__", "*.egg-info"))
    shutil.copytree(ROOT / "fmus" / "src", dst / "fmus" / "src")
    shutil.copytree(ROOT / "fmus" / "models", dst / "fmus" / "models")
    return dst


_IK_PROBE = """
import json
from softpcc import native
from softpcc.ik import fast
from softpcc.model.robot import make_robot
s = fast.fast_solver(make_robot(1))
print(json.dumps({"cached": s.cached, "library": str(s.library),
                  "fmu_cache": str(native.cache_path("fmu_cache"))}))
"""


def ik_probe(checkout: Path, env_extra: dict) -> dict:
    env = {k: v for k, v in os.environ.items()
           if k not in ("SOFTPCC_CACHE", "SOFTPCC_FMU_CACHE", "PYTHONPATH")}
    env.update(PYTHONPATH=str(checkout / "python"), **env_extra)
    out = subprocess.run([sys.executable, "-c", _IK_PROBE], env=env, capture_output=True,
                         text=True, timeout=300, check=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def test_ik_solver_is_rebuilt_when_the_kinematics_change(tmp_path):
    checkout = copy_checkout(tmp_path)
    env = {"SOFTPCC_CACHE": str(tmp_path / "cache")}
    first = ik_probe(checkout, env)
    again = ik_probe(checkout, env)
    assert not first["cached"] and again["cached"] and again["library"] == first["library"]
    kin = checkout / "python" / "softpcc" / "model" / "kinematics.py"
    kin.write_text(kin.read_text() + "\n# a change to the geometry module\n")
    changed = ik_probe(checkout, env)
    assert not changed["cached"] and changed["library"] != first["library"]


def test_caches_default_to_the_checkout(tmp_path):
    """With no environment override every cache is under the checkout's own build/."""
    checkout = copy_checkout(tmp_path)
    probe = ik_probe(checkout, {})
    assert Path(probe["library"]).parent == checkout / "build" / "ik_cache"
    assert Path(probe["fmu_cache"]) == checkout / "build" / "fmu_cache"


def test_source_fingerprint_follows_imports_inside_functions(tmp_path):
    checkout = copy_checkout(tmp_path)
    root = checkout / "python"
    # the IK solver's key (softpcc.ik.fast): its own source, the problem it is generated
    # over and the kinematics it is generated from
    files = {p.relative_to(root).as_posix() for p in native.source_closure("softpcc.ik.fast", root=root)}
    assert {"softpcc/ik/fast.py", "softpcc/ik/problem.py", "softpcc/model/kinematics.py",
            "softpcc/model/robot.py", "softpcc/native.py"} <= files
    # the plant's C code derives from model.plant (the integrator, the outputs), which
    # derives from model.dynamics (the equations) and model.names: all in fmi.build's key
    build_files = {p.name for p in native.source_closure("softpcc.fmi.build", root=root)}
    assert {"plant.py", "dynamics.py", "names.py"} <= build_files
    for name in ("plant.py", "dynamics.py"):
        before = native.source_fingerprint("softpcc.fmi.build", root=root)
        src = root / "softpcc" / "model" / name
        src.write_text(src.read_text() + "\n# changed\n")
        assert native.source_fingerprint("softpcc.fmi.build", root=root) != before, name


def _fake_gcc(tmp_path: Path) -> Path:
    """A different compiler: a wrapper script around gcc that reports another version."""
    d = tmp_path / "bin"
    d.mkdir()
    gcc = d / "gcc"
    real = shutil.which("gcc")
    gcc.write_text(f'#!/bin/sh\nif [ "$1" = --version ]; then echo "fake-gcc 99.0"; exit 0; fi\n'
                   f'exec {real} "$@"\n')
    gcc.chmod(0o755)
    return d


def test_fmu_is_rebuilt_when_its_c_source_compiler_or_casadi_change(tmp_path, monkeypatch):
    monkeypatch.setenv("SOFTPCC_FMU_CACHE", str(tmp_path / "cache"))
    models = tmp_path / "models"
    shutil.copytree(ROOT / "fmus" / "models", models)
    monkeypatch.setattr(fmu_build, "_MODELS", models)
    spec = fmu_build._regulator_spec(1, "regulator1_fmi2")
    key0 = fmu_build._cache_key(spec, 2)
    a = fmu_build.build_component_fmu("regulator", 1, tmp_path / "a", 2).read_bytes()
    # the C source of the model
    c = models / "regulator" / "model.c"
    c.write_text(c.read_text() + "\n/* changed */\n")
    key1 = fmu_build._cache_key(spec, 2)
    b = fmu_build.build_component_fmu("regulator", 1, tmp_path / "b", 2).read_bytes()
    assert key1 != key0 and a != b
    assert len(list((tmp_path / "cache").glob("regulator1_fmi2-*.fmu"))) == 2
    # the compiler
    monkeypatch.setenv("PATH", f"{_fake_gcc(tmp_path)}{os.pathsep}{os.environ['PATH']}")
    key2 = fmu_build._cache_key(spec, 2)
    assert key2 != key1
    # CasADi, which writes the models' C
    monkeypatch.setattr(ca, "__version__", ca.__version__ + ".post1")
    assert fmu_build._cache_key(spec, 2) != key2


def test_native_function_is_rebuilt_for_another_compiler(tmp_path, monkeypatch):
    monkeypatch.setenv("SOFTPCC_CACHE", str(tmp_path / "cache"))
    x = ca.SX.sym("x", 2)
    f = ca.Function("cache_probe", [x], [ca.sin(x) * 3.0])
    lib0 = native.NativeFunction(f).library
    monkeypatch.setenv("CC", str(_fake_gcc(tmp_path) / "gcc"))
    g = native.NativeFunction(ca.Function("cache_probe", [x], [ca.sin(x) * 3.0]))
    assert g.library != lib0 and g.library.exists()
    assert g(ca.DM([0.5, 1.0]).full().ravel())[0] == pytest.approx(3.0 * ca.sin(ca.DM([0.5, 1.0])).full().ravel())


def test_cache_clear_removes_every_cache_and_lists_it(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("SOFTPCC_CACHE", str(tmp_path / "cache"))
    monkeypatch.delenv("SOFTPCC_FMU_CACHE", raising=False)
    fmu_build.build_component_fmu("imu", 1, tmp_path / "out", 2)
    x = ca.SX.sym("x")
    native.NativeFunction(ca.Function("clear_probe", [x], [2 * x]))
    files = sorted(p for p in (tmp_path / "cache").rglob("*") if p.is_file())
    assert any(p.parent.name == "fmu_cache" for p in files)
    assert any(p.parent.name == "native" for p in files)
    assert cli.main(["cache", "clear"]) == 0
    out = capsys.readouterr().out
    for p in files:
        assert f"removed {p}" in out
    assert not any((tmp_path / "cache" / n).exists() for n in native.CACHE_NAMES)
    assert cli.main(["cache", "dirs"]) == 0
    assert f"fmu_cache: {tmp_path / 'cache' / 'fmu_cache'}" in capsys.readouterr().out


def test_controller_fmu_key_follows_the_law_and_its_generator_source(monkeypatch):
    from softpcc.export import controller_fmu as cf
    from softpcc.loop.control import ControllerConfig
    from softpcc.model import dynamics
    from softpcc.model.robot import make_robot

    robot = make_robot(1)
    config = ControllerConfig(kp=[0.0] * 3, kv=[0.16] * 3)
    table = cf.ReferenceTable(np.array([0.0, 0.004]), np.zeros((2, 3)), np.zeros((2, 3)),
                              np.zeros((2, 3)))

    p0 = dynamics.param_values(robot)

    def key():
        return fmu_build._cache_key(cf._controller_spec(robot, config, table, p0, "ctrl_fmi2"), 2)

    k0 = key()
    assert key() == k0                                   # deterministic
    # the law and the feedforward are generated by loop.control: its source is in the key
    root = ROOT / "python"
    assert root / "softpcc" / "loop" / "control.py" in native.source_closure(
        "softpcc.export.controller_fmu", root=root)
    real = native.source_fingerprint
    monkeypatch.setattr(native, "source_fingerprint",
                        lambda *m, **kw: real(*m, **kw) + ("x" if "softpcc.export.controller_fmu" in m else ""))
    assert key() != k0
    # and the reference table by content
    monkeypatch.undo()
    table.u_ff[1, 0] = 1.0
    assert key() != k0


def test_fmus_found_again_without_building_the_plant_model_while_nothing_changed(tmp_path,
                                                                                 monkeypatch):
    """The cross-process lookup of a robot's FMUs (softpcc.loop.fmus.lookup_key): found
    without the symbolic model while robot, sources and files are unchanged; any change
    to one of them misses."""
    from softpcc.loop import fmus as loop_fmus
    from softpcc.model.robot import make_robot

    monkeypatch.setenv("SOFTPCC_FMU_CACHE", str(tmp_path / "cache"))
    robot = make_robot(1)
    first = loop_fmus.fmus_for(robot, tmp_path / "fmus")
    loop_fmus._fmus_for.cache_clear()  # as in a new process

    def no_build(*a, **k):
        raise AssertionError("built the FMUs although nothing changed")

    with monkeypatch.context() as m:
        m.setattr(loop_fmus, "_fmus_for", no_build)
        assert loop_fmus.fmus_for(robot, tmp_path / "fmus") == first
    key = loop_fmus.lookup_key(robot, tmp_path / "fmus", 2, ("pcc", None))
    # another robot parameter, another plant model, FMI version or folder: another key
    assert loop_fmus.lookup_key(make_robot(1, mass=0.1), tmp_path / "fmus", 2, ("pcc", None)) != key
    assert loop_fmus.lookup_key(robot, tmp_path / "fmus", 2, ("sections", 3)) != key
    assert loop_fmus.lookup_key(robot, tmp_path / "fmus", 3, ("pcc", None)) != key
    assert loop_fmus.lookup_key(robot, tmp_path / "other", 2, ("pcc", None)) != key
    # the C layer of a model
    models = tmp_path / "models"
    shutil.copytree(ROOT / "fmus" / "models", models)
    (models / "imu" / "model.c").write_text((models / "imu" / "model.c").read_text() + "\n")
    with monkeypatch.context() as m:
        m.setattr(fmu_build, "_MODELS", models)
        assert loop_fmus.lookup_key(robot, tmp_path / "fmus", 2, ("pcc", None)) != key
    # a file changed since (e.g. another build of the same name): not taken
    assert loop_fmus._looked_up(key) is not None
    first["imu"].write_bytes(first["imu"].read_bytes() + b"\0")
    assert loop_fmus._looked_up(key) is None


def test_two_writes_of_one_fmu_at_once_leave_a_valid_fmu(tmp_path):
    """Each writer zips into its own temporary file and renames it into place (a shared
    ``.fmu.tmp`` let two runs' writes interleave into a corrupt FMU, which the cache kept).

    The tree is large (incompressible 16 MB) so that the two writes overlap.
    """
    import os
    import zipfile
    from concurrent.futures import ThreadPoolExecutor

    from softpcc.fmi.build import _write_zip

    tree = tmp_path / "tree"
    (tree / "binaries").mkdir(parents=True)
    (tree / "modelDescription.xml").write_text("<fmiModelDescription/>")
    (tree / "binaries" / "blob.so").write_bytes(os.urandom(16 << 20))
    fmu = tmp_path / "out" / "x.fmu"
    fmu.parent.mkdir()
    with ThreadPoolExecutor(2) as pool:
        list(pool.map(lambda _: _write_zip(tree, fmu), range(2)))
    with zipfile.ZipFile(fmu) as z:
        assert z.testzip() is None
        assert sorted(z.namelist()) == ["binaries/blob.so", "modelDescription.xml"]
    assert not list(fmu.parent.glob("*.tmp"))
