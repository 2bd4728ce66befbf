"""What a new user meets first: progress messages, timing, sweeps that fail loudly,
figures redrawn from results.csv, the backbone animation (issue 13)."""

import json
import shutil
import subprocess
import sys

import numpy as np
import pytest

from softpcc import cli
from helpers import ROOT, SCENARIOS

E1 = str(SCENARIOS / "e1_circle.toml")


@pytest.fixture(scope="module")
def e1_run(tmp_path_factory):
    """A short E1 closed-loop run written by ``softpcc run`` (progress on)."""
    out = tmp_path_factory.mktemp("e1") / "run"
    import io
    import contextlib

    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        rc = cli.main(["run", E1, "--out", str(out), "--set", "duration=1.5"])
    assert rc == 0, err.getvalue()
    return out, err.getvalue()


# --------------------------------------------------------------------------
# progress and timing
# --------------------------------------------------------------------------
def test_run_says_what_it_does_on_stderr_and_quiet_silences_it(e1_run, tmp_path, capsys):
    _, err = e1_run
    assert "softpcc: simulating 1.5 s" in err
    assert "softpcc: writing figures" in err
    rc = cli.main(["run", E1, "--out", str(tmp_path / "q"), "--set", "duration=0.2", "--quiet"])
    cap = capsys.readouterr()
    assert rc == 0 and cap.err == "" and cap.out == ""


def test_summary_splits_the_process_wall_time(e1_run):
    s = json.loads((e1_run[0] / "summary.json").read_text())
    split = s["process_split_s"]
    assert set(split) == {"startup", "build", "ik", "setup", "loop", "outputs"}
    assert all(v >= 0 for v in split.values())
    # the parts follow one another inside the process: their sum cannot exceed
    # the process's age when summary.json was written (10 ms clock ticks)
    assert sum(split.values()) <= s["process_wall_time_s"] + 0.03
    assert s["realtime_factor"] == pytest.approx(s["sim_time_s"] / s["wall_time_s"])


def test_process_elapsed_counts_from_the_process_start():
    code = ("import time; time.sleep(0.4); from softpcc.outputs.progress import process_elapsed; "
            "print(process_elapsed())")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         env={"PYTHONPATH": str(ROOT / "python"), "PATH": "/usr/bin:/bin"})
    assert 0.4 <= float(out.stdout) < 10.0


def test_prebuilt_functions_match_casadi(tmp_path, monkeypatch):
    import casadi as ca

    from softpcc import native

    monkeypatch.setenv("SOFTPCC_CACHE", str(tmp_path))
    x = ca.SX.sym("x", 3)
    f = ca.Function("fc_a", [x], [ca.sin(x) * ca.exp(x[0])])
    g = ca.Function("fc_b", [x], [ca.dot(x, x) + ca.cos(x[1])])
    native.prebuild([f, g])
    assert len(list(tmp_path.rglob("*.so"))) == 2
    v = np.array([0.3, -1.2, 2.0])
    for fun in (f, g):
        got = native.NativeFunction(fun)(v)[0]
        np.testing.assert_allclose(got, np.asarray(fun(v)).ravel(), rtol=1e-14, atol=1e-15)


# --------------------------------------------------------------------------
# sweeps validate before they run, and fail loudly
# --------------------------------------------------------------------------
@pytest.mark.parametrize("grid, where, says", [
    ("plant_scale.mas=1,2", "--grid", "plant_scale.mas: unknown plant parameter"),
    ("regulator.delay=0.1,abc", "--grid", 'delay = "abc": must be a number'),
    ("regulator.dealy=0.1,0.2", "--grid", "dealy = 0.1: unknown key"),
])
def test_sweep_typo_on_the_command_line_stops_before_any_run(tmp_path, capsys, grid, where, says):
    out = tmp_path / "sw"
    rc = cli.main(["sweep", "--scenario", E1, "--grid", grid, "--out", str(out),
                   "--scheduler", "serial", "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2
    assert err.count("\n") == 1 and err.startswith(f"softpcc: error: {where}: run ")
    assert says in err
    assert not out.exists()


def test_sweep_typo_in_a_study_file_names_the_file(tmp_path, capsys):
    study = tmp_path / "typo.toml"
    study.write_text(f'scenario = "{E1}"\n[grid]\n"regulator.dealy" = [0.1, 0.2]\n')
    rc = cli.main(["sweep", str(study), "--out", str(tmp_path / "sw"), "--scheduler", "serial"])
    err = capsys.readouterr().err
    assert rc == 2 and f"{study}: [grid]: run 0" in err and "unknown key" in err
    assert not (tmp_path / "sw").exists()


def test_sweep_with_failed_runs_exits_nonzero_with_count_reason_and_no_figure(tmp_path, capsys):
    out = tmp_path / "sw"
    # a plant 200 times heavier: in the FMU's range (the pre-check passes it), but it
    # collapses at run time (negative masses are refused before any run, issue 24 D8)
    rc = cli.main(["sweep", "--scenario", E1, "--grid", "plant.seg1.mass=10,9",
                   "--set", "duration=1", "--out", str(out), "--scheduler", "serial", "--quiet"])
    err = capsys.readouterr().err
    assert rc == 1
    assert "2 of 2 runs failed; the first:" in err and "segment 1 left the model's range" in err
    assert not list(out.glob("*.png"))
    assert json.loads((out / "summary.json").read_text())["failed"] == 2


# --------------------------------------------------------------------------
# figures from results.csv, animation
# --------------------------------------------------------------------------
@pytest.mark.parametrize("fmt", ["pdf", "svg"])
def test_plot_redraws_the_figures_from_results_csv(e1_run, capsys, fmt):
    out = e1_run[0]
    rc = cli.main(["plot", str(out), "--format", fmt, "--quiet"])
    assert rc == 0
    for name in ("tracking", "error", "pressures", "states"):
        f = out / f"{name}.{fmt}"
        head = f.read_bytes()[:200]
        assert (head.startswith(b"%PDF") if fmt == "pdf" else b"<svg" in f.read_bytes()[:2000]), f


def test_plot_of_a_directory_without_results_is_one_line_exit_2(tmp_path, capsys):
    rc = cli.main(["plot", str(tmp_path)])
    err = capsys.readouterr().err
    assert rc == 2 and "results.csv: no such file" in err and err.count("\n") == 1


def test_animation_has_the_frames_asked_for(e1_run, capsys):
    from PIL import Image

    out = e1_run[0]
    assert cli.main(["animate", str(out), "--frames", "7", "--quiet"]) == 0
    with Image.open(out / "animation.gif") as im:
        assert im.n_frames == 7


@pytest.mark.skipif(shutil.which("ffmpeg") is None or shutil.which("ffprobe") is None,
                    reason="MP4 needs ffmpeg (and ffprobe to read it back): apt-get install ffmpeg")
def test_mp4_animation_has_the_frames_and_size_asked_for(e1_run, capsys):
    """ffprobe (an independent reader) decodes every frame of the MP4 and counts them."""
    out = e1_run[0]
    assert cli.main(["animate", str(out), "--format", "mp4", "--frames", "9", "--fps", "6",
                     "--quiet"]) == 0
    probe = subprocess.run(
        ["ffprobe", "-v", "error", "-select_streams", "v:0", "-count_frames", "-show_entries",
         "stream=codec_name,width,height,nb_read_frames,pix_fmt,avg_frame_rate", "-of", "json",
         str(out / "animation.mp4")], capture_output=True, text=True, check=True)
    st = json.loads(probe.stdout)["streams"][0]
    assert int(st["nb_read_frames"]) == 9
    assert st["codec_name"] == "h264" and st["pix_fmt"] == "yuv420p"
    assert st["avg_frame_rate"] == "6/1"
    # the spatial robot's frame: two views, 9.6 x 4.8 in at 100 dpi (even, as H.264 needs)
    assert (int(st["width"]), int(st["height"])) == (960, 480)


def test_backbone_from_recorded_states_ends_at_the_plant_fmus_tip(e1_run):
    """The animation's shape (CasADi kinematics of the recorded q) against the plant
    FMU's own tip output (its generated C): two implementations of the same arc."""
    from softpcc.loop.replay import backbones, load_run
    from softpcc.model.robot import robot_from_dict

    cols, _, summary = load_run(e1_run[0])
    robot = robot_from_dict(summary["robot"])
    qn = [k for k in cols if k.startswith("q.") and not k.endswith("_dot")]
    idx = np.linspace(0, len(cols["t"]) - 1, 9).astype(int)
    B = backbones(robot, np.stack([cols[k] for k in qn], axis=1)[idx])
    tip = np.stack([cols[c] for c in "xyz"], axis=1)[idx]
    np.testing.assert_allclose(B[:, -1, :], tip, atol=1e-9)
    np.testing.assert_allclose(B[:, 0, :], 0.0, atol=1e-15)


def test_animation_option_in_the_scenario_file(tmp_path):
    from softpcc.loop import scenario_run
    from softpcc.scenario import load_scenario

    sc = load_scenario(E1, overrides={"duration": 0.3, "outputs.animation": True,
                                      "outputs.animation_frames": 4, "outputs.figures": False})
    scenario_run.run_scenario(sc, tmp_path)
    from PIL import Image

    with Image.open(tmp_path / "animation.gif") as im:
        assert im.n_frames == 4
    assert not list(tmp_path.glob("*.png"))


# --------------------------------------------------------------------------
# smaller items
# --------------------------------------------------------------------------
def test_a_string_read_as_a_boolean_gets_a_hint(capsys):
    rc = cli.main(["check", E1, "--set", "estimator.kind=true"])
    err = capsys.readouterr().err
    assert rc == 2
    assert "TOML read true as a bool" in err and """--set estimator.kind='"true"'""" in err
    assert cli.main(["check", E1, "--set", """estimator.kind="true\""""]) == 0


def test_bench_without_json_prints_lines_not_json():
    lines = cli.bench_lines({"cases": [
        {"case": "E1", "realtime_factor": 120.0, "us_per_step": {"fmu_get": 2.5},
         "baseline": {"speedup": 1.22, "nested": {"deep": {"x": 1}}}}],
        "targets_met": {"E1_ge_100x": True}})
    assert lines[0] == "E1: realtime_factor = 120, us_per_step.fmu_get = 2.5, baseline.speedup = 1.22"
    assert lines[1] == "targets met: E1_ge_100x = True"
    assert not any(c in "".join(lines) for c in "{}")


@pytest.mark.parametrize("command", ["check", "bench", "tune"])
def test_help_says_what_the_command_does(command, capsys):
    with pytest.raises(SystemExit):
        cli.main([command, "--help"])
    text = capsys.readouterr().out
    assert len(text.split()) > 60


def test_the_parsed_imports_memo_follows_each_files_content(tmp_path, monkeypatch):
    """Cache keys read the imports of ~20 sources; the parse is memoised on disk by
    content: an edited file is parsed again, an unchanged one is not."""
    from softpcc import native

    monkeypatch.setenv("SOFTPCC_CACHE", str(tmp_path / "cache"))
    monkeypatch.setattr(native, "_AST_MEMO", {})
    pkg = tmp_path / "root" / "softpcc"
    pkg.mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "b.py").write_text("x = 1\n")
    (pkg / "c.py").write_text("y = 2\n")
    (pkg / "a.py").write_text("from softpcc import b\n")
    names = lambda: [p.name for p in native.source_closure("softpcc.a", root=tmp_path / "root")]
    assert names() == ["__init__.py", "a.py", "b.py"]
    assert (tmp_path / "cache" / "native" / "ast_imports.json").is_file()
    (pkg / "a.py").write_text("def f():\n    from softpcc import c  # a lazy import counts\n")
    assert names() == ["__init__.py", "a.py", "c.py"]
    parsed = []
    monkeypatch.setattr(native, "_parsed_imports",
                        lambda *a: parsed.append(a) or ([], []))
    monkeypatch.setattr(native, "_AST_MEMO", {})  # a new process: only the file on disk
    native._softpcc_imports.cache_clear()
    assert names() == ["__init__.py", "a.py", "c.py"] and parsed == []
