"""CLI errors and staging, atomic output writing, figures."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from softpcc import cli
from softpcc.outputs import results
from softpcc.errors import ScenarioError, SoftPCCError
from helpers import MINIMAL_SCENARIO, ROOT


GOOD = MINIMAL_SCENARIO

BAD_INPUTS = {
    "out_of_range": (GOOD + "[controller]\nkv = -1\n", "[controller] kv = -1: must be >= 0"),
    "missing_key": (GOOD.replace('z = 0.06\n', ''), "[trajectory] z: missing"),
    "wrong_type": (GOOD + "[robot]\nsegments = \"two\"\n", '[robot] segments = "two": must be an integer'),
    "unknown_key": (GOOD + "[ik]\nsolvr = \"fast\"\n", '[ik] solvr = "fast": unknown key (allowed:'),
    "unknown_variable": (GOOD.replace("cos(t)", "cos(w*t)"), "unknown name 'w'"),
    "unreadable_csv": ('[trajectory]\nkind = "csv"\nfile = "nope.csv"\n',
                       '[trajectory] file = "nope.csv": cannot read CSV'),
    "invalid_toml": ("[trajectory\n", "invalid TOML"),
    "bad_tuning": (GOOD + "[tuning]\nmethod = \"hinf\"\n",
                   '[tuning] method = "hinf": must be one of "performance", "pole", "lqr"'),
}


def _snapshot(d: Path) -> dict:
    return {p.relative_to(d).as_posix(): p.read_bytes() for p in d.rglob("*") if p.is_file()} \
        if d.exists() else {}


@pytest.mark.parametrize("case", sorted(BAD_INPUTS))
@pytest.mark.parametrize("command", ["ik", "run", "tune"])
def test_bad_scenario_exits_2_with_one_line_and_writes_nothing(tmp_path, capsys, case, command):
    text, fragment = BAD_INPUTS[case]
    f = tmp_path / "bad.toml"
    f.write_text(text)
    out = tmp_path / "out"
    rc = cli.main([command, str(f), "--out", str(out)])
    cap = capsys.readouterr()
    assert rc == 2
    lines = cap.err.strip("\n").split("\n")
    assert len(lines) == 1, cap.err
    assert lines[0].startswith(f"softpcc: error: {f}: ") and fragment in lines[0], lines[0]
    assert "Traceback" not in cap.err and cap.out == ""
    assert not out.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.toml"]  # no staging left behind


def test_bad_scenario_leaves_existing_output_intact(tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "ik.csv").write_text("earlier results\n")
    f = tmp_path / "bad.toml"
    f.write_text(BAD_INPUTS["out_of_range"][0])
    before = _snapshot(out)
    assert cli.main(["ik", str(f), "--out", str(out)]) == 2
    assert _snapshot(out) == before


def test_missing_scenario_file(tmp_path, capsys):
    rc = cli.main(["ik", str(tmp_path / "none.toml"), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "cannot read scenario: No such file" in err
    assert not (tmp_path / "o").exists()


def test_usage_error_is_one_line(capsys):
    with pytest.raises(SystemExit) as ei:
        cli.main(["ik"])
    err = capsys.readouterr().err
    assert ei.value.code == 2 and err.count("\n") == 1 and err.startswith("softpcc: error: ")


def test_run_rejects_kinematic_scenario(tmp_path, capsys):
    f = tmp_path / "k.toml"
    f.write_text(GOOD)
    assert cli.main(["run", str(f), "--out", str(tmp_path / "o")]) == 2
    assert "duration: missing (required for 'softpcc run'" in capsys.readouterr().err


def test_bad_set_override(tmp_path, capsys):
    f = tmp_path / "k.toml"
    f.write_text(GOOD)
    assert cli.main(["ik", str(f), "--out", str(tmp_path / "o"), "--set", "controller.kv=-3"]) == 2
    assert "[controller] kv = -3: must be >= 0" in capsys.readouterr().err
    assert cli.parse_set(["ik.solver=ipopt", "duration=5", "controller.kv=[1,2,3]"]) == \
        {"ik.solver": "ipopt", "duration": 5, "controller.kv": [1, 2, 3]}
    with pytest.raises(SoftPCCError):
        cli.parse_set(["nokey"])


# ---------------------------------------------------------------- staging around the run function

@pytest.fixture
def good(tmp_path):
    f = tmp_path / "good.toml"
    f.write_text("duration = 1.0\n" + GOOD)
    return f


def _fake(monkeypatch, fn):
    monkeypatch.setattr(cli, "_resolve", lambda module, func, feature: fn)


def test_run_failure_keeps_out_untouched(tmp_path, capsys, monkeypatch, good):
    out = tmp_path / "out"
    out.mkdir()
    (out / "results.csv").write_text("old\n")
    (out / "keep.txt").write_text("mine\n")
    before = _snapshot(out)

    def runner(scenario, out_dir):
        (Path(out_dir) / "results.csv").write_text("half-writ")
        (Path(out_dir) / "summary.json").write_text("{")
        raise ScenarioError(scenario.path, "[trajectory]", None, "target 3 unreachable")

    _fake(monkeypatch, runner)
    rc = cli.main(["run", str(good), "--out", str(out), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "target 3 unreachable" in err
    assert _snapshot(out) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["good.toml", "out"]


def test_run_failure_in_new_nested_dir_creates_nothing(tmp_path, capsys, monkeypatch, good):
    def runner(scenario, out_dir):
        (Path(out_dir) / "x.csv").write_text("x")
        raise SoftPCCError("diverged")

    _fake(monkeypatch, runner)
    out = tmp_path / "a" / "b" / "out"
    assert cli.main(["ik", str(good), "--out", str(out)]) == 2
    assert not (tmp_path / "a").exists()


def test_success_moves_files_and_keeps_others(tmp_path, capsys, monkeypatch, good):
    out = tmp_path / "out"
    out.mkdir()
    (out / "ik.csv").write_text("old\n")
    (out / "notes.txt").write_text("mine\n")
    seen = {}

    def runner(scenario, out_dir, progress=None, quiet=None):
        seen.update(progress=progress, quiet=quiet, out_dir=Path(out_dir))
        assert Path(out_dir) != out and Path(out_dir).parent == out.absolute().parent
        results.write_csv(Path(out_dir) / "ik.csv", {"t": np.arange(3.0)}, {"t": "s"})
        results.write_json(Path(out_dir) / "summary.json", {"mean_error_m": 1e-13, "solver": "fake"})
        (Path(out_dir) / "figs").mkdir()
        (Path(out_dir) / "figs" / "a.png").write_bytes(b"png")
        return {"mean_error_m": 1e-13, "solver": "fake"}

    _fake(monkeypatch, runner)
    rc = cli.main(["run", str(good), "--out", str(out), "--quiet"])
    assert rc == 0
    assert seen["quiet"] is True and seen["progress"] is False
    assert (out / "notes.txt").read_text() == "mine\n"
    assert (out / "ik.csv").read_text().startswith("t\n# units: s\n0.0\n")
    assert json.loads((out / "summary.json").read_text())["solver"] == "fake"
    assert (out / "figs" / "a.png").read_bytes() == b"png"
    assert not seen["out_dir"].exists()
    rc = cli.main(["ik", str(good), "--out", str(out)])
    assert rc == 0 and "solver = fake" in capsys.readouterr().out


def test_partial_failure_result_is_kept_and_exits_1(tmp_path, capsys, monkeypatch, good):
    class Partial:
        failed = True
        error = "controller diverged at t = 0.42 s"

    def runner(scenario, out_dir):
        (Path(out_dir) / "results.csv").write_text("t\n0.0\n")
        return Partial()

    _fake(monkeypatch, runner)
    out = tmp_path / "out"
    assert cli.main(["run", str(good), "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert "controller diverged at t = 0.42 s (partial results kept in" in err and err.count("\n") == 1
    assert (out / "results.csv").exists()


def test_missing_module_is_one_line(tmp_path, capsys, good):
    with pytest.raises(cli._Unavailable, match="module softpcc.nonexistent is missing"):
        cli._resolve("softpcc.nonexistent", "f", "x")
    with pytest.raises(cli._Unavailable, match="softpcc.outputs.results.nope is missing"):
        cli._resolve("softpcc.outputs.results", "nope", "x")


def test_build_fmus_passes_closed_loop_robots(tmp_path, capsys, monkeypatch):
    calls = {}

    def build_all(robots, out_dir, fmi_versions=(2, 3)):
        calls.update(robots=robots, out_dir=out_dir, versions=fmi_versions)
        return [Path(out_dir) / "a.fmu"]

    _fake(monkeypatch, build_all)
    monkeypatch.chdir(ROOT)
    out = tmp_path / "fmus"
    assert cli.main(["build-fmus", "--out", str(out), "--fmi", "3"]) == 0
    layouts = sorted({r.layout for r in calls["robots"]})
    # u3_circle_upright_3seg.toml (issue 23) is the closed-loop 3seg3d
    assert layouts == ["1seg3d", "2seg3d", "3seg3d", "4seg2d"] and calls["versions"] == (3,)
    assert "1 FMU(s)" in capsys.readouterr().out


def test_build_fmus_platforms(tmp_path, capsys, monkeypatch):
    calls = {}

    def build_all(robots, out_dir, fmi_versions=(2, 3), platforms=None):
        calls.update(platforms=platforms)
        return []

    _fake(monkeypatch, build_all)
    monkeypatch.chdir(ROOT)
    assert cli.main(["build-fmus", "scenarios/e1_circle.toml", "--out", str(tmp_path),
                     "--platforms", "x86_64-linux,x86_64-windows",
                     "--platforms", "aarch64-linux"]) == 0
    assert calls["platforms"] == ["x86_64-linux", "x86_64-windows", "aarch64-linux"]


def test_build_fmus_missing_toolchain_is_one_line(tmp_path, capsys, monkeypatch):
    from softpcc.fmi import build as fmu_build

    plat = fmu_build.PLATFORMS["aarch64-linux"]
    monkeypatch.setitem(fmu_build.PLATFORMS, "aarch64-linux", fmu_build._Platform(
        None, plat.folder3, "no-such-aarch64-gcc", plat.suffix, plat.debian_package))
    monkeypatch.chdir(ROOT)
    assert cli.main(["build-fmus", "scenarios/e1_circle.toml", "--out", str(tmp_path),
                     "--platforms", "x86_64-linux,aarch64-linux"]) == 2
    err = capsys.readouterr().err.strip()
    assert "no-such-aarch64-gcc" in err and "gcc-aarch64-linux-gnu" in err
    assert len(err.splitlines()) == 1
    assert not list(tmp_path.glob("*.fmu"))


def test_bench_prints_json(capsys, monkeypatch):
    _fake(monkeypatch, lambda: {"machine": {"cpu": "x"}, "cases": [
        {"case": "S1 m=10", "solvers": {"softpcc": {"ms_per_point": np.float64(0.004),
                                                    "mean_error_m": 1e-17}}}]})
    assert cli.main(["bench", "ik", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["cases"][0]["case"] == "S1 m=10"
    assert cli.main(["bench", "ik"]) == 0
    assert "S1 m=10: softpcc: 0.004 ms/pt" in capsys.readouterr().out


def test_console_script_no_traceback(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text(BAD_INPUTS["unknown_variable"][0])
    out = tmp_path / "o"
    exe = Path(sys.executable).with_name("softpcc")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "softpcc.cli"]
    p = subprocess.run(cmd + ["ik", str(f), "--out", str(out)], capture_output=True, text=True,
                       timeout=120)
    assert p.returncode == 2
    assert p.stderr.count("\n") == 1 and "unknown name 'w'" in p.stderr and "Traceback" not in p.stderr
    assert not out.exists()


@pytest.mark.slow  # the IK and the feedforward of every shipped scenario: ~1 min
def test_check_all_shipped_scenarios(capsys):
    files = sorted(str(p) for p in (ROOT / "scenarios").glob("*.toml"))
    assert cli.main(["check", *files]) == 0
    assert capsys.readouterr().out.count(": ok") == len(files)


def test_check_e1_is_ok(capsys):
    assert cli.main(["check", str(ROOT / "scenarios" / "e1_circle.toml")]) == 0
    out = capsys.readouterr().out
    assert out.count(": ok") == 1 and "error" not in out and "warning" not in out


# ---------------------------------------------------------------- atomic writes

def test_atomic_write_failure_keeps_existing_file(tmp_path):
    f = tmp_path / "summary.json"
    f.write_text('{"old": 1}\n')
    with pytest.raises(RuntimeError):
        with results.atomic_open(f) as fh:
            fh.write('{"new": ')
            raise RuntimeError("crash while writing")
    assert f.read_text() == '{"old": 1}\n'
    assert os.listdir(tmp_path) == ["summary.json"]          # no temporary left


def test_write_json_unconvertible_keeps_existing_file(tmp_path):
    f = tmp_path / "summary.json"
    f.write_text("old\n")
    with pytest.raises(TypeError):
        results.write_json(f, {"a": 1, "b": object()})
    assert f.read_text() == "old\n" and os.listdir(tmp_path) == ["summary.json"]


def test_write_csv_disk_failure_keeps_existing_file(tmp_path, monkeypatch):
    f = tmp_path / "ik.csv"
    f.write_text("old\n")

    def broken_replace(src, dst):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(results.os, "replace", broken_replace)
    with pytest.raises(OSError):
        results.write_csv(f, {"t": [0.0, 1.0]})
    monkeypatch.undo()
    assert f.read_text() == "old\n" and os.listdir(tmp_path) == ["ik.csv"]


def test_write_csv_bad_columns_keep_existing_file(tmp_path):
    f = tmp_path / "ik.csv"
    f.write_text("old\n")
    with pytest.raises(ValueError, match="shape"):
        results.write_csv(f, {"t": [0.0, 1.0], "x": [1.0]})
    assert f.read_text() == "old\n"


def test_save_figure_failure_keeps_existing_file(tmp_path):
    import matplotlib.pyplot as plt
    f = tmp_path / "fig.png"
    f.write_bytes(b"old png")
    fig = plt.figure()

    def bad_savefig(*a, **k):
        raise RuntimeError("renderer failed")

    fig.savefig = bad_savefig
    with pytest.raises(RuntimeError):
        results.save_figure(fig, f)
    assert f.read_bytes() == b"old png" and os.listdir(tmp_path) == ["fig.png"]


def test_csv_roundtrip_is_exact_with_units(tmp_path):
    rng = np.random.default_rng(1)
    cols = {"t": np.linspace(0, 1, 7), "x_d": rng.normal(size=7) * 1e-3, "err": rng.random(7) * 1e-16,
            "n": np.arange(7)}
    f = results.write_csv(tmp_path / "a.csv", cols, {"t": "s", "x_d": "m", "err": "m"})
    back, units = results.read_csv(f)
    assert units == {"t": "s", "x_d": "m", "err": "m", "n": ""}
    for k in cols:
        np.testing.assert_array_equal(back[k], cols[k])
    g = np.genfromtxt(f, delimiter=",", names=True)
    np.testing.assert_array_equal(g["x_d"], cols["x_d"])
    np.testing.assert_array_equal(np.loadtxt(f, delimiter=",", skiprows=1)[:, 2], cols["err"])


def test_ik_columns_layout():
    cols, units = results.ik_columns(np.arange(2.0), np.zeros((2, 3)), np.ones((2, 2)),
                                     np.zeros((2, 2)), np.zeros((2, 2)), np.zeros(2))
    assert list(cols) == ["t", "x_d", "y_d", "z_d", "seg1_L", "seg1_theta", "seg1_phi",
                          "seg2_L", "seg2_theta", "seg2_phi", "err"]
    assert units["seg2_theta"] == "rad" and units["err"] == "m"


def test_write_json_converts_numpy_and_nan(tmp_path):
    f = results.write_json(tmp_path / "s.json", {"a": np.float64(1.5), "b": np.arange(2),
                                                  "c": float("nan"), "d": (1, Path("x"))})
    assert json.loads(f.read_text()) == {"a": 1.5, "b": [0, 1], "c": None, "d": [1, "x"]}


# ---------------------------------------------------------------- figures

def _arc_backbone(L, th, ph, k=10):
    s = np.linspace(0, 1, k)[:, None]
    if abs(th) < 1e-9:
        return np.hstack([0 * s, 0 * s, L * s])
    r = L / th
    a = th * s
    return np.hstack([r * (1 - np.cos(a)) * np.cos(ph), r * (1 - np.cos(a)) * np.sin(ph), r * np.sin(a)])


def test_plot_ik_writes_png_3d_and_planar(tmp_path):
    from softpcc.outputs import plots
    from softpcc.model import trajectories as T
    from softpcc.model.robot import make_robot

    _, P = T.s1_flower(points=60)
    L, th, ph = T.single_segment_reach(P)
    robot = make_robot(1)
    f = plots.plot_ik(robot, P, {"L": L[:, None], "theta": th[:, None], "phi": ph[:, None]},
                      lambda i: _arc_backbone(L[i], th[i], ph[i]), tmp_path / "ik.png",
                      errors=np.full(60, 1e-15), title="S1")
    assert f.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    robot2 = make_robot(2, planar=True, gravity=0.0)
    conf = np.zeros((5, 2, 2))
    conf[:, :, 0] = 0.0644
    conf[:, :, 1] = np.linspace(0, 0.5, 5)[:, None]
    bbs = [np.array([[0, 0, 0], [0.01 * i, 0, 0.06], [0.02 * i, 0, 0.12]]) for i in range(5)]
    f2 = plots.plot_ik(robot2, np.array([b[-1] for b in bbs]), conf, bbs, tmp_path / "ik2.png",
                       t=np.arange(5.0), n_poses=3)
    assert f2.stat().st_size > 1000
    with pytest.raises(ValueError):
        plots.config_arrays(np.zeros((5, 2, 2)), 2, planar=False)


def test_closed_loop_plots_write_pngs(tmp_path):
    from softpcc.outputs import plots
    t = np.linspace(0, 1, 50)
    P = np.stack([0.02 * np.cos(6 * t), 0.02 * np.sin(6 * t), 0.06 + 0 * t], axis=1)
    assert plots.plot_tracking(t, P, P + 1e-4, tmp_path / "a.png").exists()
    assert plots.plot_error(t, np.full(50, 1e-4), tmp_path / "b.png", reference=P).exists()
    U = np.tile(np.sin(t)[:, None], (1, 6)) * 1e4
    assert plots.plot_pressures(t, U, 0.9 * U, tmp_path / "c.png", limits=(-6e4, 6e4)).exists()
    assert plots.plot_states(t, U[:, :3], U[:, :3], tmp_path / "d.png", estimated=U[:, :3]).exists()


def test_tune_takes_method_and_spec_from_the_command_line(tmp_path, capsys):
    """``--set tuning.*`` reaches the design: pole placement at the asked damping, no co-simulation."""
    out = tmp_path / "tune"
    rc = cli.main(["tune", str(ROOT / "scenarios" / "e1_circle.toml"), "--out", str(out),
                   "--set", "duration=1.0", "--set", 'tuning.method="pole"',
                   "--set", "tuning.zeta_design=0.8", "--set", "tuning.points=3",
                   "--set", "tuning.cosim=false", "--set", "tuning.refine=false"])
    assert rc == 0, capsys.readouterr().err
    g = json.loads((out / "gains.json").read_text())
    assert g["method"] == "pole" and g["spec"]["zeta_design"] == 0.8
    assert len(g["operating_points_t"]) == 3 and "cosim" not in g
    # the placed dominant pair has the asked damping at every operating point
    zetas = [p["zeta_min_dominant"] for p in g["tuned"]["per_point"]]
    assert min(zetas) == pytest.approx(0.8, abs=0.08)
