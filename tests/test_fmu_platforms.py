"""Binaries for x86_64-linux, x86_64-windows and aarch64-linux, and that they agree.

The cross-compiled binaries are run here: the Windows DLLs under Wine
(``wine64``), the aarch64 shared objects under ``qemu-aarch64 -L
/usr/aarch64-linux-gnu``, each driven by the same small C importer
(``tests/data/platform_harness.c``) compiled for that platform.  It closes
the loop pressure program -> regulator -> plant -> IMU, camera for 1 s and
prints every output; each platform's numbers must equal the native ones to
1e-12 relative.  Those tests are slow (three builds per FMU, Wine's start);
the checks of the build options are fast.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import zipfile
from pathlib import Path

import numpy as np
import pytest
from fmpy import read_model_description

from softpcc.fmi import build as fmu_build
from softpcc.fmi.build import IMU_OUTPUTS
from softpcc.errors import SoftPCCError

HERE = Path(__file__).parent
ALL = ("x86_64-linux", "x86_64-windows", "aarch64-linux")
WINE = shutil.which("wine64") or ("/usr/lib/wine/wine64" if os.access("/usr/lib/wine/wine64",
                                                                    os.X_OK) else None)
QEMU = shutil.which("qemu-aarch64")
AARCH64_ROOT = Path("/usr/aarch64-linux-gnu")


def _missing_toolchains():
    return [fmu_build.PLATFORMS[p].cc for p in ALL
            if shutil.which(fmu_build.PLATFORMS[p].cc) is None]


# ---- fast: the build options ---------------------------------------------

def test_missing_toolchain_is_one_line_error_and_builds_nothing(tmp_path, monkeypatch):
    plat = fmu_build.PLATFORMS["x86_64-windows"]
    monkeypatch.setitem(fmu_build.PLATFORMS, "x86_64-windows",
                        fmu_build._Platform(plat.folder2, plat.folder3, "no-such-mingw-gcc",
                                            plat.suffix, plat.debian_package))
    with pytest.raises(SoftPCCError) as exc:
        fmu_build.build_component_fmu("imu", 1, tmp_path, 3, cache=False,
                                      platforms=("x86_64-linux", "x86_64-windows"))
    msg = str(exc.value)
    assert "\n" not in msg and "no-such-mingw-gcc" in msg and "gcc-mingw-w64-x86-64" in msg
    assert list(tmp_path.iterdir()) == []            # never a half-built FMU


def test_unknown_platform_and_fmi2_aarch64_are_errors(tmp_path):
    with pytest.raises(SoftPCCError, match="not supported"):
        fmu_build.build_component_fmu("imu", 1, tmp_path, 3, platforms=("riscv64-linux",))
    with pytest.raises(SoftPCCError, match="FMI 2.0 defines no binaries folder"):
        fmu_build.build_component_fmu("imu", 1, tmp_path, 2, platforms=("aarch64-linux",))
    assert list(tmp_path.iterdir()) == []


def test_default_is_native_only(tmp_path):
    fmu = fmu_build.build_component_fmu("imu", 1, tmp_path, 3)
    bins = [n for n in zipfile.ZipFile(fmu).namelist() if n.startswith("binaries/")]
    assert bins == ["binaries/x86_64-linux/imu_fmi3.so"]


# ---- slow: build for every platform and run there ------------------------

@pytest.fixture(scope="module")
def fmus(tmp_path_factory):
    missing = _missing_toolchains()
    if missing:
        pytest.skip(f"cross compilers missing: {', '.join(missing)} (apt-get install "
                    "gcc-mingw-w64-x86-64 gcc-aarch64-linux-gnu)")
    from softpcc.model import plant as plant_mod
    from softpcc.model.robot import make_robot

    out = tmp_path_factory.mktemp("plat")
    robot = make_robot(1)
    res = {
        "plant": fmu_build.build_plant_fmu(plant_mod.plant_model(robot), out, 3, platforms=ALL),
        "regulator": fmu_build.build_component_fmu("regulator", 3, out, 3, platforms=ALL),
        "imu": fmu_build.build_component_fmu("imu", 1, out, 3, platforms=ALL),
        "camera": fmu_build.build_component_fmu("camera", 1, out, 3, platforms=ALL),
    }
    fmu2 = fmu_build.build_component_fmu("imu", 1, out, 2, platforms=ALL[:2])
    return out, res, fmu2


@pytest.mark.slow
def test_every_fmu_has_every_binary(fmus):
    _, res, fmu2 = fmus
    for kind, fmu in res.items():
        names = set(zipfile.ZipFile(fmu).namelist())
        ident = fmu.stem
        assert {f"binaries/x86_64-linux/{ident}.so", f"binaries/x86_64-windows/{ident}.dll",
                f"binaries/aarch64-linux/{ident}.so"} <= names, (kind, sorted(names))
    names = set(zipfile.ZipFile(fmu2).namelist())
    assert {"binaries/linux64/imu_fmi2.so", "binaries/win64/imu_fmi2.dll"} <= names


def _vrs_header(res) -> str:
    md = {k: read_model_description(str(p)) for k, p in res.items()}
    vr = {k: {v.name: v.valueReference for v in m.modelVariables} for k, m in md.items()}
    outs = [v.name for v in md["plant"].modelVariables if v.causality == "output"]
    inputs = [v.name for v in md["plant"].modelVariables if v.causality == "input"]
    n_p = len(inputs)
    r = [f"tip.R{i}{j}" for i in (1, 2, 3) for j in (1, 2, 3)]
    imu_from = [outs.index(n) for n in r + ["tip.wx", "tip.wy", "tip.wz"]]
    cam_from = [outs.index(n) for n in ("tip.x", "tip.y", "tip.z")]

    def arr(name, values):
        return (f"static const fmi3ValueReference {name}[{len(values)}] = "
                f"{{{', '.join(str(v) for v in values)}}};")

    lines = ["#define T_END 1.0", f"#define N_P {n_p}", f"#define N_Y {len(outs)}",
             arr("REG_PCMD", [vr["regulator"][f"{n}_cmd"] for n in inputs]),
             arr("REG_P", [vr["regulator"][n] for n in inputs]),
             arr("PLANT_U", [vr["plant"][n] for n in inputs]),
             arr("PLANT_Y", [vr["plant"][n] for n in outs]),
             f"static const int IMU_FROM[12] = {{{', '.join(map(str, imu_from))}}};",
             f"static const int CAM_FROM[3] = {{{', '.join(map(str, cam_from))}}};",
             arr("IMU_U", [vr["imu"][n] for n in r + ["tip.wx", "tip.wy", "tip.wz"]]),
             arr("IMU_Y", [vr["imu"][n] for n in IMU_OUTPUTS]),
             arr("CAM_U", [vr["camera"][f"seg1.end.{a}"] for a in "xyz"]),
             arr("CAM_Y", [vr["camera"][n] for n in ("cam.seg1.end.x", "cam.seg1.end.y",
                                                      "cam.seg1.end.z", "cam.seg1.visible")])]
    return "\n".join(lines) + "\n"


def _run_platform(fmus, platform) -> str:
    out, res, _ = fmus
    work = out / f"run_{platform}"
    work.mkdir(exist_ok=True)
    for kind, fmu in res.items():
        with zipfile.ZipFile(fmu) as z:
            z.extractall(work / kind)
    src = work / "plant" / "sources"
    (work / "harness_vrs.h").write_text(_vrs_header(res))
    plat = fmu_build.PLATFORMS[platform]
    exe = work / ("harness.exe" if platform == "x86_64-windows" else "harness")
    cmd = [plat.cc, "-std=c99", "-Wall", "-Wextra", "-pedantic", "-O1", "-I", str(src),
           "-I", str(work), "-o", str(exe), str(HERE / "data" / "platform_harness.c"), "-lm"]
    if platform != "x86_64-windows":
        cmd.append("-ldl")
    else:
        cmd.append("-static")            # no MinGW runtime DLLs needed under Wine
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0 and not proc.stderr, proc.stderr
    args = []
    for kind, fmu in res.items():
        lib = work / kind / "binaries" / plat.folder3 / f"{fmu.stem}{plat.suffix}"
        assert lib.is_file(), lib
        path = str(lib)
        if platform == "x86_64-windows":
            path = "Z:" + path.replace("/", "\\")
        args += [path, read_model_description(str(fmu)).guid]
    env = dict(os.environ)
    if platform == "x86_64-windows":
        env.update(WINEPREFIX=str(out / "wineprefix"), WINEDEBUG="-all", WINEDLLOVERRIDES=
                   "mscoree,mshtml=")
        run = [WINE, str(exe), *args]
    elif platform == "aarch64-linux":
        run = [QEMU, "-L", str(AARCH64_ROOT), str(exe), *args]
    else:
        run = [str(exe), *args]
    proc = subprocess.run(run, capture_output=True, text=True, timeout=600, env=env)
    assert proc.returncode == 0, (proc.returncode, proc.stderr[-2000:])
    return proc.stdout


def _parse(text: str) -> dict[str, np.ndarray]:
    rows: dict[str, list] = {}
    for line in text.splitlines():
        tag, *vals = line.split()
        rows.setdefault(tag, []).append([float(v) for v in vals])
    return {k: np.array(v) for k, v in rows.items()}


@pytest.fixture(scope="module")
def native_run(fmus):
    return _parse(_run_platform(fmus, "x86_64-linux"))


def _compare(native, other, rtol=1e-12):
    assert native.keys() == other.keys()
    worst = {}
    for tag in native:
        a, b = native[tag], other[tag]
        assert a.shape == b.shape, tag
        scale = np.maximum(np.abs(a).max(axis=0), 1e-300)    # per signal
        worst[tag] = float((np.abs(a - b) / scale).max())
    assert all(w <= rtol for w in worst.values()), worst
    return worst


@pytest.mark.slow
def test_native_harness_runs_the_loop(native_run):
    assert native_run["t"].shape == (20, 1)
    assert np.abs(native_run["plant"]).max() > 0 and np.abs(native_run["imu"]).max() > 0
    assert np.all(np.isfinite(native_run["plant"]))


@pytest.mark.slow
def test_aarch64_binaries_match_native_under_qemu(fmus, native_run):
    if QEMU is None or not AARCH64_ROOT.is_dir():
        pytest.skip("qemu-aarch64 or /usr/aarch64-linux-gnu missing (apt-get install qemu-user "
                    "gcc-aarch64-linux-gnu)")
    _compare(native_run, _parse(_run_platform(fmus, "aarch64-linux")))


@pytest.mark.slow
def test_windows_binaries_match_native_under_wine(fmus, native_run):
    if WINE is None:
        pytest.skip("wine64 missing (apt-get install wine64)")
    _compare(native_run, _parse(_run_platform(fmus, "x86_64-windows")))
