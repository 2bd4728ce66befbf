"""What a user reads (issue 24): refusals that end, numbers that say what they are, figures.

Each test was seen failing on the code before issue 24's fix it guards (see
tests/README.md).
"""

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from helpers import ROOT, SCENARIOS

PY = [sys.executable, "-m", "softpcc.cli"]


def _env(**extra) -> dict:
    env = dict(os.environ, PYTHONPATH=str(ROOT / "python"))
    env.update({k: str(v) for k, v in extra.items()})
    return env


def _run_cli(args, env, timeout: float):
    """The CLI in its own session, killed (group and all) if it outlives ``timeout``."""
    proc = subprocess.Popen(PY + list(args), env=env, cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out, err = proc.communicate()
        pytest.fail(f"softpcc {' '.join(args)} still running after {timeout} s:\n{err}")
    return proc.returncode, out, err


# -- D1: a refused run with an uncached FMU ends -----------------------------------------

def test_refused_run_with_uncached_fmus_exits_2_and_leaves_nothing_running(tmp_path):
    """The refusal comes while the forked FMU build runs: the process ends, exit 2.

    The IK solver is compiled here first (the checkout's cache), so that the
    refusal comes seconds before the plant FMU is built into the empty FMU
    cache: before the fix, the exit waited forever on the build's worker.
    """
    from softpcc.loop.scenario_run import scenario_reference
    from softpcc.scenario import load_scenario

    sc = load_scenario(SCENARIOS / "e1_circle.toml", {"robot.L0": 0.0644})
    assert len(scenario_reference(sc).ik.unreachable)  # the refusal to come
    tmpd = tmp_path / "tmp"
    tmpd.mkdir()
    env = _env(SOFTPCC_FMU_CACHE=tmp_path / "fmu_cache", SOFTPCC_FMU_DIR=tmp_path / "fmus",
               TMPDIR=tmpd)
    rc, out, err = _run_cli(["run", str(SCENARIOS / "e1_circle.toml"), "--set", "robot.L0=0.0644",
                             "--out", str(tmp_path / "out")], env, timeout=60)
    assert rc == 2, err
    assert "out of the robot's reach" in err
    assert not (tmp_path / "out").exists()
    assert list(tmpd.iterdir()) == []  # the build's temporary folders removed
    # nothing of the run left: no process still holds the test's folder open
    left = subprocess.run(["pgrep", "-f", str(tmp_path / "out")], capture_output=True, text=True)
    assert left.stdout.strip() == ""


# -- D4: the true robot named apart from the controller's model; plant.seg<i> in run -------

def _fmu_values(sc) -> dict:
    """Every plant FMU parameter the loop of ``sc`` sets or leaves at its start value."""
    from softpcc.loop.config import loop_config
    from softpcc.model import dynamics as dyn_mod

    pars = loop_config(sc).plant_parameters
    return {v.name: pars.get(v.name, v.start) for v in dyn_mod.param_vars(sc.robot())}


def _identified_scenario(tmp_path, robot) -> Path:
    """E1 with ``robot_file = "robot.toml"`` (``robot``, as identify writes it) for its [robot]."""
    from softpcc.design.identify import robot_toml

    (tmp_path / "robot.toml").write_text(robot_toml(robot))
    text = (SCENARIOS / "e1_circle.toml").read_text()
    section = "[robot]\nsegments = 1\nL0 = 64.4\nlinks = 6\n"
    assert section in text
    f = tmp_path / "my_identified.toml"
    f.write_text('robot_file = "robot.toml"\n' + text.replace(section, ""))
    return f


def test_plant_robot_file_keeps_the_true_robot_when_the_model_is_identified(tmp_path):
    """Two roads to one plant: E1's robot != model plant, from E1 itself and from a scenario
    whose [robot] is an identified (different) robot but whose [plant] robot_file is E1."""
    import dataclasses

    from softpcc.scenario import load_scenario
    from softpcc.scenario.plant import ROBOT_NE_MODEL

    e1 = load_scenario(SCENARIOS / "e1_circle.toml", ROBOT_NE_MODEL)
    seg = e1.robot().segments[0]
    ident = dataclasses.replace(e1.robot(), segments=(dataclasses.replace(
        seg, a1=seg.a1 * 1.3, bellow_area=seg.bellow_area * 1.1, damping_strain=seg.damping_strain * 2),))
    f = _identified_scenario(tmp_path, ident)
    model_moves = load_scenario(f, ROBOT_NE_MODEL)
    assert model_moves.robot().segments[0].a1 == pytest.approx(seg.a1 * 1.3)
    # without [plant] robot_file, the plant is drawn around the identified model
    assert _fmu_values(model_moves)["seg1.a1"] != pytest.approx(_fmu_values(e1)["seg1.a1"])
    pinned = load_scenario(f, {**ROBOT_NE_MODEL, "plant.robot_file": str(SCENARIOS / "e1_circle.toml")})
    assert pinned.robot().segments[0].a1 == pytest.approx(seg.a1 * 1.3)  # the model is unchanged
    want, got = _fmu_values(e1), _fmu_values(pinned)
    assert set(got) == set(want)
    for k in want:
        assert got[k] == pytest.approx(want[k], rel=1e-12), k
    # the same with the identified robot.toml format (a [robot] file) for the true robot
    from softpcc.design.identify import robot_toml
    (tmp_path / "true.toml").write_text(robot_toml(e1.robot()))
    also = load_scenario(f, {**ROBOT_NE_MODEL, "plant.robot_file": "true.toml"})
    assert _fmu_values(also) == pytest.approx(want, rel=1e-12)


def test_plant_robot_file_of_another_structure_is_refused_in_one_line(tmp_path):
    from softpcc.errors import ScenarioError
    from softpcc.scenario import load_scenario

    with pytest.raises(ScenarioError) as e:
        load_scenario(SCENARIOS / "e1_circle.toml",
                      {"plant.robot_file": str(SCENARIOS / "e3_spiral_hanging_closed_loop.toml")})
    msg = str(e.value)
    assert "\n" not in msg and "[plant] robot_file" in msg and "n_segments = 2" in msg, msg


def test_set_plant_segment_value_in_run_sets_that_fmu_parameter(tmp_path):
    """``--set plant.seg1.a1=...`` (README: one FMU parameter's absolute value) in ``run``."""
    from softpcc import cli
    from softpcc.scenario import load_scenario

    sc = load_scenario(SCENARIOS / "e1_circle.toml", {"plant.seg1.a1": 4.43, "plant.scale.a1": 1.5})
    vals = _fmu_values(sc)
    assert vals["seg1.a1"] == pytest.approx(4.43 * 1.5)  # the factor on the true value
    assert vals["seg1.mass"] == sc.robot().segments[0].mass
    out = tmp_path / "out"
    rc = cli.main(["run", str(SCENARIOS / "e1_circle.toml"), "--set", "plant.seg1.a1=4.43",
                   "--set", "duration=0.3", "--set", "outputs.figures=false", "--quiet",
                   "--out", str(out)])
    assert rc == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["plant"]["parameters"] == {"seg1.a1": 4.43}


@pytest.mark.parametrize("key, value, fragment", [
    ("plant.seg1.L0", 64.4, "[plant.seg1] L0 = 64.4: must be in [0.001, 1] m (the plant FMU's value in SI"),
    ("plant.seg2.a1", 4.0, "[plant.seg2]: unknown section (allowed:"),
    ("plant.seg1.a7", 4.0, "[plant.seg1] a7 = 4.0: unknown key (allowed:"),
])
def test_bad_plant_segment_value_is_one_line(key, value, fragment):
    from softpcc.errors import ScenarioError
    from softpcc.scenario import load_scenario

    with pytest.raises(ScenarioError) as e:
        load_scenario(SCENARIOS / "e1_circle.toml", {key: value})
    assert fragment in str(e.value) and "\n" not in str(e.value), str(e.value)


# -- D8/D9: studies' pre-check covers the plant's values -----------------------------------

@pytest.mark.parametrize("option, fragments", [
    (["--sample", "plant_scale.mass=normal:1:2", "--samples", "20"],
     ["--sample: run ", "plant_scale.mass = -", "the plant's seg1.mass = -", "outside the FMU's range [1e-06, 10]"]),
    (["--sample", "plant_scale.mass=normal:1:-0.1", "--samples", "4"],
     ["--sample 'plant_scale.mass=normal:1:-0.1': normal std = -0.1: must be >= 0"]),
    (["--sample", "plant_scale.mass=uniform:1.2:0.8"],
     ["--sample 'plant_scale.mass=uniform:1.2:0.8': uniform low = 1.2 > high = 0.8"]),
    (["--grid", "plant.seg1.L0=0.0644,64.4"],
     ["--grid: run 1: plant.seg1.L0 = 64.4", "seg1.L0 = 64.4 m", "range [0.001, 1]",
      'in SI (m) whatever [units] says (length = "mm")', "64400 mm"]),
])
def test_sweep_refuses_bad_plant_values_before_any_run(tmp_path, capsys, option, fragments):
    from softpcc import cli

    out = tmp_path / "sweep"
    rc = cli.main(["sweep", "--scenario", str(SCENARIOS / "e1_circle.toml"), *option,
                   "--set", "duration=0.3", "--scheduler", "serial", "--quiet", "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    for f in fragments:
        assert f in lines[0], lines[0]
    assert not (out / "runs.jsonl").exists()


def test_study_file_spec_that_cannot_be_drawn_is_one_line(tmp_path):
    from softpcc.design.study import study_from_dict
    from softpcc.errors import SoftPCCError

    with pytest.raises(SoftPCCError) as e:
        study_from_dict({"scenario": str(SCENARIOS / "e1_circle.toml"),
                         "monte_carlo": {"samples": 3, "parameters": {
                             "plant_scale.mass": {"dist": "lognormal", "median": 1.0, "sigma": -1}}}})
    assert str(e.value) == "monte_carlo.parameters.plant_scale.mass: lognormal sigma = -1: must be >= 0"


# -- D17, D21: the identification experiment ------------------------------------------------

def test_experiment_with_fewer_sets_than_identify_needs_is_refused(tmp_path, capsys):
    from softpcc import cli
    from softpcc.design.identify import MIN_SETTLED_SETS

    out = tmp_path / "exp"
    rc = cli.main(["experiment", str(SCENARIOS / "e1_circle.toml"), "--sets", "3", "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2 and not out.exists()
    assert err.strip() == (f"softpcc: error: sets = 3: identify needs at least {MIN_SETTLED_SETS} "
                           f"settled quasi-static sets; give sets >= {MIN_SETTLED_SETS} (--sets)")
    rc = cli.main(["experiment", str(SCENARIOS / "e1_circle.toml"), "--hold", "0.5", "--out", str(out)])
    assert rc == 2 and "hold = 0.5 s" in capsys.readouterr().err and not out.exists()


def test_run_of_a_pressure_program_prints_no_tracking_error(tmp_path, capsys):
    """The experiment's target is a constant the program never tracks: no 'rms_error_m'."""
    from softpcc import cli

    exp = tmp_path / "exp"
    assert cli.main(["experiment", str(SCENARIOS / "e1_circle.toml"), "--sets", "6",
                     "--out", str(exp), "--quiet"]) == 0
    capsys.readouterr()
    rc = cli.main(["run", str(exp / "experiment.toml"), "--set", "duration=0.5",
                   "--out", str(tmp_path / "data")])
    out = capsys.readouterr().out
    assert rc == 0
    assert "pressure program played (no tip reference to track)" in out
    assert "error_m" not in out, out
    assert json.loads((tmp_path / "data" / "summary.json").read_text())["pressure_program"] is True


# -- D22: identify.json's weakest directions name the parameters, not internal variables -----

def test_profiled_weakest_direction_is_the_svd_of_the_jacobian_with_the_nuisance_projected_out():
    """Second implementation: the SVD of (I - B B+) A, scaled, against the fit's covariance."""
    from softpcc.design.identify.lsq import gauss_newton, profiled_weakest

    rng = np.random.default_rng(3)
    m, k, q = 60, 3, 4  # rows, parameters, nuisance variables
    A = rng.standard_normal((m, k)) @ np.diag([1.0, 0.3, 0.02])  # one weak direction
    B = rng.standard_normal((m, q)) + 0.5 * A[:, :1]              # the nuisance mixes in
    J = np.hstack([A, B])
    x_true = np.concatenate([[2.0, 0.5, 1.5], rng.standard_normal(q)])
    y = J @ x_true + 1e-3 * rng.standard_normal(m)
    x0 = np.concatenate([[1.8, 0.6, 1.2], np.full(q, 0.3)])
    names = ["a", "b", "c"] + [f"node.q{i}" for i in range(q)]
    est = gauss_newton(lambda x: (J @ x - y, J), x0, names, "m")
    S = np.abs(x0)
    direction, sv = profiled_weakest(est.cov, S, k, names[:k], est.singular_values)
    As, Bs = A * S[:k], B * S[k:]
    P = As - Bs @ np.linalg.lstsq(Bs, As, rcond=None)[0]
    _, s, Vt = np.linalg.svd(P)
    v = Vt[-1] * np.sign(Vt[-1][np.argmax(np.abs(Vt[-1]))])
    assert sv == pytest.approx(s[-1] / np.linalg.svd(J * S, compute_uv=False)[0], rel=1e-6)
    assert set(direction) <= {"a", "b", "c"}
    for nm, j in zip("abc", range(k)):
        if abs(v[j]) > 0.05:
            assert direction[nm] == pytest.approx(v[j], abs=1e-4)


def test_identify_json_explains_its_delays_and_figures_show_residuals(tmp_path, capsys):
    """identify.json: the damping's weakest direction among damping parameters, the two
    delays explained; fit.png: residuals on their own scale, titles saying what was fitted."""
    import matplotlib
    matplotlib.use("Agg")

    from softpcc.bench.identify import record
    from softpcc.design import identify as idf
    from softpcc.design.identify.identification import fit_figures

    from softpcc import cli

    scen, data, truth, _ = record(tmp_path, noise=False, sets=7)
    capsys.readouterr()
    assert cli.main(["identify", str(scen), "--data", str(data), "--out", str(tmp_path / "id")]) == 0
    err = capsys.readouterr().err
    # D19: each fit announces itself (identify takes 15-46 s)
    for what in ("fitting the statics (", "fitting the regulators' delay and lag ...",
                 "fitting the damping (", "drawing fit.png and residuals.png ..."):
        assert f"softpcc: {what}" in err, err
    res = idf.identify(scen, data)
    doc = json.loads((tmp_path / "id" / "identify.json").read_text())
    weak = doc["damping"]["weakest_direction"]["direction"]
    assert weak and set(weak) <= set(doc["damping"]["parameters"]), weak
    assert 0 < doc["damping"]["weakest_direction"]["relative_singular_value"] <= 1
    delay, key = doc["regulator"]["parameters"]["regulator.delay"]["value"], \
        doc["regulator_scenario_keys"]["delay"]
    assert delay - key == pytest.approx(1e-3, abs=1e-9)  # one sample of the 1 kHz delay line
    note = doc["regulator_scenario_keys_note"]
    assert "1/sample_rate" in note and "regulator.delay.value" in note

    from softpcc.design.identify.data import settled_sets, read_data
    from softpcc.design.identify.fit import static_prediction
    robot = res.robot
    d = read_data(data, load_scenario_robot(scen))
    sets = settled_sets(d)
    e_nom = static_prediction(load_scenario_robot(scen), sets, d.markers is not None)
    fit, resid = fit_figures(sets, e_nom, e_nom * 0.1, res.prediction["positions"])
    assert "tip positions" in fit._suptitle.get_text() and "all fitted" in fit._suptitle.get_text()
    ax = fit.axes[0]
    lo, hi = ax.get_ylim()
    span = 1e3 * np.abs(e_nom).max()
    assert hi - lo < 4 * span, (lo, hi, span)  # the residuals' scale, not the positions'
    assert ax.get_ylabel() == "predicted - measured [mm]"
    rax = resid.axes[0]
    assert rax.get_yscale() == "linear" and rax.get_ylim()[0] == 0.0
    assert "none held out" in rax.get_xlabel()
    assert robot.n_segments == 1


def load_scenario_robot(path):
    from softpcc.scenario import load_scenario
    return load_scenario(path).robot()


# -- D13-D15, D18: sweeps ---------------------------------------------------------------------

def test_ctrl_c_on_a_cluster_sweep_is_one_line_exit_130(tmp_path):
    """SIGINT to the command's whole process group (what the terminal's Ctrl-C does)."""
    import time

    out = tmp_path / "sweep"
    proc = subprocess.Popen(PY + ["sweep", "--scenario", str(SCENARIOS / "e1_circle.toml"),
                                  "--grid", "regulator.delay=0.08,0.1,0.12,0.14,0.16,0.18",
                                  "--sample", "plant_scale.mass=normal:1:0.05", "--samples", "4",
                                  "--set", "duration=10", "--out", str(out)],
                            env=_env(), cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True)
    try:
        first = proc.stdout.readline()  # a run finished: the cluster is busy with the others
        assert first.startswith("run 1/24 (#"), first
        time.sleep(1.0)
        os.killpg(proc.pid, signal.SIGINT)
        out_rest, err = proc.communicate(timeout=90)
    except BaseException:
        os.killpg(proc.pid, signal.SIGKILL)
        raise
    assert proc.returncode == 130, err
    assert err == "softpcc: interrupted\n", err  # no Dask traceback, no worker log
    assert (out / "runs.jsonl").is_file()


def test_run_lines_count_and_speak_mm():
    from softpcc.design.study.run import run_line

    row = {"index": 17, "key": "9820f7ad0eac340e", "error": None,
           "metrics": {"rms_error_m": 3.0911e-05, "max_error_m": 5.2e-05}}
    assert run_line(row, 3, 24) == "run 3/24 (#17 9820f7ad0eac340e): rms 0.03091 mm, max 0.052 mm"
    bad = {**row, "error": "segment 1 left\nthe model's range"}
    assert run_line(bad, 4, 24) == "run 4/24 (#17 9820f7ad0eac340e): failed: segment 1 left the model's range"


def test_sweep_table_labels_are_not_cut():
    from softpcc.design.study.stats import format_table

    q = {"n": 3, "p5": 1e-4, "p50": 2e-4, "p95": 3e-4, "max": 4e-4}
    pts = [{"point": {"regulator.delay": 0.12, "sensors.camera.noise_std": v}, "rms_error_m": q}
           for v in (0.1, 0.2, 0.3)]
    text = format_table({"metrics": ["rms_error_m"], "overall": {"rms_error_m": q}, "per_point": pts,
                         "sensitivity": {"rms_error_m": {"parameters": {}, "r2": None}}})
    labels = [ln.split("  ")[1].strip() for ln in text.splitlines()[3:]]
    assert labels[0].startswith("regulator.delay=0.12, sensors.camera.noise_std=0.1")
    assert len(set(labels)) == 3, labels


def test_a_folder_of_another_study_is_refused_and_the_same_study_resumes(tmp_path, capsys):
    from softpcc import cli

    out = tmp_path / "sweep"
    common = ["sweep", "--scenario", str(SCENARIOS / "e1_circle.toml"), "--set", "duration=0.2",
              "--set", "outputs.figures=false", "--scheduler", "serial", "--quiet", "--out", str(out)]
    assert cli.main(common + ["--grid", "regulator.delay=0.1,0.12"]) == 0
    before = (out / "runs.jsonl").read_bytes()
    capsys.readouterr()
    rc = cli.main(common + ["--grid", "controller.kv=0.1,0.2"])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1, err
    assert f"{out}: holds the runs of another study (parameters regulator.delay)" in err
    assert (out / "runs.jsonl").read_bytes() == before  # nothing appended
    # more values of the same study: resumed in the same folder
    assert cli.main(common + ["--grid", "regulator.delay=0.1,0.12,0.14"]) == 0
    assert json.loads((out / "summary.json").read_text())["resumed"] == 2


# -- figures: F5 error.png, F7 pressures.png, F12 the animation ------------------------------

@pytest.fixture
def drawn(monkeypatch):
    """The figures plots.py draws, kept (save_figure replaced) for their artists."""
    import matplotlib
    matplotlib.use("Agg")
    from softpcc.outputs import plots

    figs = []
    monkeypatch.setattr(plots, "save_figure", lambda fig, path, **kw: figs.append(fig) or Path(path))
    return figs


def test_error_legend_sits_above_the_axes_not_on_a_steady_error(drawn, tmp_path):
    from softpcc.outputs import plots

    t = np.linspace(0, 10, 2501)
    e = np.where(t < 1.1, 0.024 * t / 1.1, 0.0245)  # E1 paper controller: 24 mm from 1.5 s on
    ref = np.tile([0.02, 0.0, 0.06], (t.size, 1))
    plots.plot_error(t, e, tmp_path / "error.png", reference=ref, transient=1.1, title="E1")
    fig = drawn[-1]
    fig.canvas.draw()
    ax = fig.axes[0]
    leg = ax.get_legend().get_window_extent()
    box = ax.get_window_extent()
    assert leg.y0 >= box.y1 - 1, (leg, box)  # above the plotting area
    assert "RMS 24.5 mm" in " ".join(tx.get_text() for tx in ax.get_legend().get_texts())


def test_equal_bellow_pressures_are_said_and_both_visible(drawn, tmp_path):
    from softpcc.outputs import plots

    t = np.linspace(0, 2, 201)
    p1 = 2e4 * np.sin(t)
    V = np.stack([p1, -p1 / 2, -p1 / 2], axis=1)  # a planar robot: bellows 2 and 3 alike
    plots.plot_pressures(t, V, V, tmp_path / "p.png", limits=(-6e4, 6e4))
    ax = drawn[-1].axes[0]
    notes = [tx.get_text() for tx in ax.texts]
    assert any(n.startswith("bellow 2 = bellow 3") for n in notes), notes
    delivered = [ln for ln in ax.get_lines() if ln.get_linestyle() == "-" and len(ln.get_xdata()) == t.size]
    widths = [ln.get_linewidth() for ln in delivered]
    assert len(widths) == 3 and widths[1] < widths[0] and widths[2] < widths[1], widths


def test_animation_frames_are_readable_and_the_reached_tip_on_top(capsys):
    from softpcc.outputs import animate, progress

    F, K = 3, 5
    times = np.linspace(0, 1, F)
    B = np.zeros((F, K, 3))
    B[:, :, 2] = np.linspace(0, 0.064, K)
    D = np.tile([0.02, 0.0, 0.06], (50, 1))
    fig, lines, head, _ = animate.frame_artists(times, B, D, D, planar=False, title="E1")
    w, h = fig.get_size_inches() * fig.dpi
    assert (round(w), round(h)) == (960, 480)
    assert min(tx.get_fontsize() for tx in fig.legends[0].get_texts()) >= 9
    for _, _, desired, reached, backbone in lines:
        assert reached.get_zorder() > desired.get_zorder()
    progress.enable(True)
    try:
        images = animate._render(times, B, D, D, False, "E1")
    finally:
        progress.enable(False)
    assert images[0].size == (960, 480)
    assert "softpcc: drawing 3 animation frames ..." in capsys.readouterr().err  # D19


# -- D23: check's speed warning is the trajectory's speed -----------------------------------

def test_check_speed_is_the_trajectorys_not_the_jump_to_an_unreachable_target():
    """A slow circle 30 cm above a 64 mm robot: unreachable (an error), but 0.06 m/s."""
    from softpcc.design.checks import check_scenario
    from softpcc.scenario import scenario_from_dict
    import tomllib

    text = """
duration = 2.0
[trajectory]
kind = "expr"
t_end = 2.0
points = 200
x = "0.01*cos(6*t)"
y = "0.01*sin(6*t)"
z = 0.3
"""
    sc = scenario_from_dict(tomllib.loads(text), file="far.toml")
    problems = check_scenario(sc)
    msgs = [f"{p.severity}: {p.key}: {p.message}" for p in problems]
    assert any("out of the robot's reach" in m for m in msgs), msgs
    assert not any("m/s" in m for m in msgs), msgs
    # a trajectory that is fast (a unit slip: 20 m/s) is still warned of
    fast = scenario_from_dict(tomllib.loads(text.replace('x = "0.01*cos(6*t)"', 'x = "20*t"')),
                              file="fast.toml")
    speed = [p.message for p in check_scenario(fast) if "m/s" in p.message]
    assert speed and "up to 20 m/s" in speed[0] and "implausible" in speed[0], speed


# -- D25: an FMU folder that cannot be made says it is the FMU folder -------------------------

def test_unusable_fmu_dir_is_named_in_one_line(tmp_path, capsys, monkeypatch):
    from softpcc import cli

    monkeypatch.setenv("SOFTPCC_FMU_DIR", "/proc/x")
    rc = cli.main(["run", str(SCENARIOS / "e1_circle.toml"), "--set", "duration=0.2", "--quiet",
                   "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert rc == 2 and not (tmp_path / "out").exists()
    assert err == ("softpcc: error: SOFTPCC_FMU_DIR=/proc/x: cannot create the folder built FMUs "
                   "go to: No such file or directory\n"), err


# -- F1 convergence.png, F9 ik.png ------------------------------------------------------------

def test_convergence_figure_names_three_things_not_nineteen():
    import types

    import matplotlib
    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    from softpcc.design.learn import convergence_lines

    f = np.logspace(-2, 2, 50)
    models = ["nominal"] + [f"{s} sigma axis {k}" for k in range(1, 10) for s in ("-3", "+3")]
    rho = np.array([0.5 * np.ones_like(f)] + [(0.5 + 0.001 * i) * np.ones_like(f)
                                              for i in range(1, len(models))])
    rho[7] += 0.2  # the worst plant
    d = types.SimpleNamespace(f=f, rho=rho, models=models)
    ax = Figure().subplots()
    convergence_lines(ax, d)
    handles, labels = ax.get_legend_handles_labels()
    assert len(labels) == 4, labels
    assert labels[0] == "mismatch set (18 plants)" and labels[2] == "nominal model"
    assert labels[1].startswith(f"worst of the set: {models[7]} (peak 0.71")
    lines = {ln.get_label(): ln for ln in ax.get_lines()}
    assert lines["nominal model"].get_zorder() == max(ln.get_zorder() for ln in ax.get_lines())
    greys = [ln for ln in ax.get_lines() if ln.get_color() == "0.6"]
    assert len(greys) == 17  # every plant of the set but the worst, one colour


def test_ik_error_panel_has_no_round_off_decades_nor_gaps():
    import matplotlib
    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    from softpcc.outputs.plots import IK_ERROR_FLOOR_MM, _ik_error_axes

    x = np.arange(5.0)
    a = Figure().subplots()
    _ik_error_axes(a, x, np.array([0.0, 1e-34, 1e-17, 0.0, 2e-16]))  # round-off, exact zeros
    assert a.get_yscale() == "linear" and a.get_ylabel().endswith("[nm]")
    y = a.get_lines()[0].get_ydata()
    assert np.all(np.isfinite(y))  # no gaps
    assert any("round-off" in t.get_text() for t in a.texts)
    b = Figure().subplots()
    _ik_error_axes(b, x, np.array([0.0, 1e-34, 1e-6, 2e-3, 0.0]))  # a real error of 2 mm
    assert b.get_yscale() == "log" and b.get_ylim()[0] >= IK_ERROR_FLOOR_MM / 3
    y = b.get_lines()[0].get_ydata()
    assert np.all(np.isfinite(y)) and y.min() == IK_ERROR_FLOOR_MM
    assert any("1 nm" in t.get_text() for t in b.get_legend().get_texts())


def test_ik_figure_legends_clear_the_poses_and_name_the_bounds(drawn, tmp_path):
    from helpers import MINIMAL_SCENARIO
    from softpcc import cli

    f = tmp_path / "s.toml"
    f.write_text(MINIMAL_SCENARIO)
    assert cli.main(["ik", str(f), "--out", str(tmp_path / "out"), "--quiet"]) == 0
    fig = drawn[-1]
    fig.canvas.draw()
    poses = fig.axes[0]
    leg = poses.get_legend().get_window_extent()
    assert leg.y1 <= poses.get_window_extent().y0 + 1  # below the 3D axes, not over them
    L = fig.axes[1]
    assert "bounds (dotted)" in [t.get_text() for t in L.get_legend().get_texts()]


# -- F10: sweep figures -------------------------------------------------------------------------

def test_sweep_axis_labels_carry_the_units_the_values_are_in():
    from softpcc.design.study.stats import param_label
    from softpcc.scenario import load_scenario

    units = load_scenario(SCENARIOS / "e1_circle.toml").units  # mm, deg
    assert param_label("sensors.camera.noise_std", units) == "sensors.camera.noise_std [mm]"
    assert param_label("sensors.imu.noise_std", units) == "sensors.imu.noise_std [deg]"
    assert param_label("plant.seg1.L0", units) == "plant.seg1.L0 [m]"  # the FMU's SI value
    assert param_label("plant.seg1.mass", units) == "plant.seg1.mass [kg]"
    assert param_label("regulator.delay", units) == "regulator.delay [s]"
    assert "scenario units" not in param_label("controller.rate_hz", units)


def test_distribution_of_one_run_stays_at_positive_errors_and_counts_failures(monkeypatch, tmp_path):
    import types

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from softpcc.design.study import stats as st_mod

    q = {"n": 1, "p5": 2.6e-3, "p50": 2.6e-3, "p95": 2.6e-3, "max": 2.6e-3}
    study = types.SimpleNamespace(name="one run")
    fig = st_mod.distribution_figure(plt, study, np.array([2.6e-3]), {"overall": {"rms_error_m": q}},
                                     "rms_error_m", failed=3)
    ax = fig.axes[0]
    assert ax.get_xlim()[0] >= 0.0
    ticks = [v for v in ax.get_yticks() if ax.get_ylim()[0] <= v <= ax.get_ylim()[1]]
    assert all(float(v).is_integer() for v in ticks), ticks
    assert "1 runs (3 failed, no error to show)" in [t.get_text() for t in ax.get_legend().get_texts()]
    plt.close(fig)
    # heatmap.png has a title
    kept = []
    monkeypatch.setattr(plt, "close", lambda fig=None: kept.append(fig))
    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", lambda self, *a, **k: None)
    t = types.SimpleNamespace(grid={"a": [1, 2], "b": [3, 4]}, coords=lambda: [np.array([0, 1, 0, 1]),
                                                                               np.array([0, 0, 1, 1])],
                              column=lambda m: np.array([1e-3, 2e-3, 3e-3, 4e-3]))
    st_mod._heatmap(plt, tmp_path, t, np.ones(4, bool), "rms_error_m", study)
    assert kept[-1].axes[0].get_title() == "one run: median RMS tip error [mm] per grid point"


# -- README: what it says of libcosim and the binaries ----------------------------------------

def test_readme_says_libcosim_is_fmi2_only_and_what_binaries_exist():
    text = (ROOT / "README.md").read_text()
    assert "**FMI 2 only**: libcosim loads FMI 2 FMUs" in text
    limits = text[text.index("## Known limitations"):]
    limits = limits[:limits.index("\n## ", 1)]
    assert "Binaries are built for Linux x86-64;" not in limits
    assert "x86_64-windows" in limits and "aarch64-linux" in limits
    assert "to 1e-15" not in text and "7.2e-14" in text


@pytest.mark.skipif(not os.environ.get("SOFTPCC_LIBCOSIM_FMI3"),
                    reason="set SOFTPCC_LIBCOSIM_FMI3=1 to watch libcosim crash on an FMI 3 FMU")
def test_libcosim_crashes_on_an_fmi3_fmu(tmp_path):
    """What README's 'FMI 2 only' rests on (opt-in: it is a crash, in a child process)."""
    from softpcc.fmi.build import build_component_fmu

    fmu = build_component_fmu("imu", 1, tmp_path, 3)
    code = ("import sys\nfrom libcosimpy.CosimExecution import CosimExecution\n"
            "from libcosimpy.CosimSlave import CosimLocalSlave\n"
            "ex = CosimExecution.from_step_size(step_size=10000000)\n"
            f"ex.add_local_slave(local_slave=CosimLocalSlave(fmu_path={str(fmu)!r}, instance_name='x'))\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, timeout=120)
    assert proc.returncode == -signal.SIGSEGV


# -- F8: a tip-angle task is plotted ------------------------------------------------------------

def test_tip_angle_figure_reads_the_angle_the_ik_task_constrains():
    """The figure's tip angle from results.csv's states = the IK's own sum of bending angles."""
    from softpcc.loop.reference import ik_to_q
    from softpcc.loop.scenario_run import tip_angle_record
    from softpcc.model import kinematics as kin
    from softpcc.model.robot import make_robot
    from softpcc.outputs import plots

    robot = make_robot(n_segments=3, planar=True)
    rng = np.random.default_rng(1)
    K = 40
    X = np.column_stack([rng.uniform(-0.003, 0.003, K) if j % 2 == 0 else rng.uniform(-0.8, 0.8, K)
                         for j in range(6)])  # (dL, theta) per segment
    q = ik_to_q(robot, X)
    cols = {"t": np.arange(K) * 0.01, "x_d": np.zeros(K), "y_d": np.zeros(K), "z_d": np.zeros(K),
            "x": np.zeros(K), "y": np.zeros(K), "z": np.zeros(K), "err": np.zeros(K)}
    for i in range(3):
        for j, comp in enumerate(("eps", "kx")):
            cols[f"q_d.seg{i + 1}.{comp}"] = q[:, 2 * i + j]
            cols[f"q.seg{i + 1}.{comp}"] = 0.9 * q[:, 2 * i + j]
            cols[f"q_hat.seg{i + 1}.{comp}"] = 0.9 * q[:, 2 * i + j]
        for b in range(1, 4):
            cols[f"seg{i + 1}.p{b}_cmd"] = cols[f"seg{i + 1}.p{b}"] = np.zeros(K)
    info = {"planar": True, "tip_angle": tip_angle_record(robot, 0.5)}
    jobs, costs = plots.run_figure_jobs(cols, {}, info, "/nonexistent")
    fn, args, kw = jobs[-1]
    assert fn is plots.plot_tip_angle and len(costs) == len(jobs)
    truth = kin.config_table(robot, X)["theta"].sum(axis=1)
    np.testing.assert_allclose(args[1], truth, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(args[2], 0.9 * truth, rtol=1e-12, atol=1e-15)
    assert args[3] == 0.5
    no_task = plots.run_figure_jobs(cols, {}, {"planar": True}, "/nonexistent")[0]
    assert len(no_task) == len(jobs) - 1
