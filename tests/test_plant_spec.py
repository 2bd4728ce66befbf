"""[plant]: the robot the loop meets; upright chains that stand; runs that say when they fail; check.

Independent truths: the uniform distribution's moments for the draw; the
regulator's delay and gain measured from the recorded pressures (cross-
correlation); a plant-only value set two ways (the study's absolute FMU
value and the scenario's factor) giving the same run; the potential energy
evaluated directly (not its Jacobian) around the straight pose.
"""

import json

import numpy as np
import pytest

from softpcc import cli
from softpcc.errors import ScenarioError
from softpcc.model import dynamics as dy
from softpcc.model.robot import make_robot
from softpcc.model.stability import static_stability, stiffen_upright
from softpcc.scenario import load_scenario
from softpcc.scenario.plant import plant_factors
from helpers import SCENARIOS

E1 = str(SCENARIOS / "e1_circle.toml")
SHORT = {"duration": 1.5, "outputs.figures": False}


# --- the draw -----------------------------------------------------------------

def _spec(**over):
    return load_scenario(E1, overrides={**SHORT, **over}).plant


def test_draw_is_reproducible_from_its_seed_and_groups_are_independent():
    a = plant_factors(_spec(**{"plant.uncertainty.all": 0.2, "plant.uncertainty.seed": 7}), 3)
    b = plant_factors(_spec(**{"plant.uncertainty.all": 0.2, "plant.uncertainty.seed": 7}), 3)
    c = plant_factors(_spec(**{"plant.uncertainty.all": 0.2, "plant.uncertainty.seed": 8}), 3)
    assert a == b and a.draw != c.draw
    # switching one group off leaves the other groups' factors as they were
    d = plant_factors(_spec(**{"plant.uncertainty.all": 0.2, "plant.uncertainty.seed": 7,
                               "plant.uncertainty.mass": 0.0}), 3)
    assert d.draw["mass"] == [1.0] * 3 and d.draw["bending"] == a.draw["bending"]
    assert a.segments[0]["a4"] == a.segments[0]["a5"] == a.draw["bending"][0]  # shape kept


def test_uniform_draw_has_the_moments_of_the_uniform_distribution():
    f = np.array(plant_factors(_spec(**{"plant.uncertainty.mass": 0.2}), 4000).draw["mass"])
    assert f.min() >= 0.8 and f.max() <= 1.2
    assert abs(f.mean() - 1.0) < 4 * 0.2 / np.sqrt(3 * 4000)
    assert f.std() == pytest.approx(0.2 / np.sqrt(3), rel=0.05)


def test_scale_and_draw_compose_and_bad_values_are_one_line():
    f = plant_factors(_spec(**{"plant.scale.mass": 1.5, "plant.scale.damping": 2.0}), 1)
    assert f.segments[0] == {"mass": 1.5, "damping_strain": 2.0, "damping_curvature": 2.0}
    for key, value, text in (("plant.scale.mass", -1.0, "must be in (0, 100]"),
                             ("plant.sections", 5, 'only with model = "sections"'),
                             ("plant.model", "fem", "must be one of"),
                             ("plant.uncertainty.mass", 0.5, "[0, 0.3]"),
                             ("plant.scale.masss", 1.0, "unknown key")):
        over = {key: value}
        if key == "plant.uncertainty.mass":
            over["plant.uncertainty.distribution"] = "normal"
        with pytest.raises(ScenarioError) as e:
            load_scenario(E1, overrides=over)
        assert text in str(e.value) and "\n" not in str(e.value), str(e.value)


# --- the plant actually simulated --------------------------------------------

def _run(tmp_path, name, sets, scenario=E1):
    out = tmp_path / name
    args = ["run", str(scenario), "--out", str(out), "--quiet"]
    for k, v in {**SHORT, **sets}.items():
        args += ["--set", f"{k}={json.dumps(v)}"]
    rc = cli.main(args)
    s = json.loads((out / "summary.json").read_text())
    from softpcc.outputs.results import read_csv
    return rc, s, read_csv(out / "results.csv")[0]


def test_run_accepts_plant_set_and_records_it_like_the_studys_absolute_value(tmp_path):
    from softpcc.design.study import run_one

    rc, s, r = _run(tmp_path, "scaled", {"plant.scale.mass": 1.2, "plant.scale.a4": 0.9})
    assert rc == 0 and s["failed"] is None
    m0 = load_scenario(E1).robot().segments[0]
    assert s["plant"]["parameters"]["seg1.mass"] == pytest.approx(1.2 * m0.mass, rel=1e-15)
    assert s["plant"]["parameters"]["seg1.a4"] == pytest.approx(0.9 * m0.a4, rel=1e-15)
    # the same plant by the study's other road: absolute FMU values, no [plant]
    row = run_one({"key": "k", "index": 0, "scenario": E1, "base": SHORT, "metrics": ["rms_error_m"],
                   "params": {"plant.seg1.mass": 1.2 * m0.mass, "plant.seg1.a4": 0.9 * m0.a4}})
    alias = run_one({"key": "k", "index": 0, "scenario": E1, "base": SHORT, "metrics": ["rms_error_m"],
                     "params": {"plant_scale.mass": 1.2, "plant_scale.a4": 0.9}})
    assert row["error"] is None and alias["error"] is None
    assert row["metrics"]["rms_error_m"] == s["rms_error_m"] == alias["metrics"]["rms_error_m"]
    _, s0, _ = _run(tmp_path, "nominal", {})
    assert s0["rms_error_m"] != s["rms_error_m"] and s0["plant"]["nominal"] is True


def test_summary_records_the_drawn_plant(tmp_path):
    sets = {"plant.uncertainty.all": 0.2, "plant.uncertainty.seed": 3}
    rc, s, _ = _run(tmp_path, "drawn", sets)
    f = plant_factors(load_scenario(E1, overrides=sets).plant, 1)
    rec = s["plant"]
    assert rc == 0 and rec["uncertainty"]["seed"] == 3 and rec["uncertainty"]["draw"] == f.draw
    seg = load_scenario(E1).robot().segments[0]
    for name in ("mass", "a1", "a2", "a4", "a5", "bellow_area", "L0", "damping_strain"):
        assert rec["parameters"][f"seg1.{name}"] == pytest.approx(getattr(seg, name) * f.segments[0][name],
                                                                 rel=1e-15)
    assert rec["regulator"]["delay"] == pytest.approx(0.12 * f.delay_factor, rel=1e-15)
    assert rec["regulator"]["gain"] == f.gain != 1.0


def test_actual_regulator_delay_and_gain_are_what_the_plant_receives(tmp_path):
    """tau ~ 0: delivered p(t) = gain * u_cmd(t - delay); measured by least squares over shifts."""
    rc, s, r = _run(tmp_path, "reg", {"regulator.tau": 1e-6, "plant.regulator.delay_offset": 0.02,
                                      "plant.regulator.gain": 0.9})
    assert rc == 0
    h = 1 / 250
    u, p = r["seg1.p1_cmd"], r["seg1.p1"]  # commanded, delivered
    best = None
    for shift in range(20, 60):
        a, b = u[:-shift], p[shift:]
        g = float(a @ b / (a @ a))
        res = float(np.sum((b - g * a) ** 2))
        best = min(best or (res, shift, g), (res, shift, g))
    _, shift, g = best
    assert s["plant"]["regulator"]["delay"] == pytest.approx(0.14)
    assert abs(shift * h - 0.14) <= 2 * h + 1e-12, shift * h  # + one step and one regulator sample
    assert g == pytest.approx(0.9, rel=1e-3)


def _step_response(tmp_path, name, lag_scale, amplitude=20e3, t_step=0.2):
    """A 20 kPa step on bellow 1 (open loop, a pressure program) through the plant's regulator:
    ``(gain, dead time, lag)`` [-, s, s] of the delivered pressure, fitted to the first-order
    step response ``A g (1 - exp(-(t - t_step - dead) / lag))`` (``ln`` of the distance
    to the end value is a straight line in ``t``), and the largest misfit [Pa]."""
    prog = tmp_path / "step.csv"
    # held to the run's end (a program shorter than the run is refused)
    prog.write_text(f"t,seg1.p1,seg1.p2,seg1.p3\n0,0,0,0\n{t_step},{amplitude},0,0\n"
                    f"{SHORT['duration']},{amplitude},0,0\n")
    rc, s, r = _run(tmp_path, name, {"controller.feedback": False, "controller.program": str(prog),
                                     "plant.regulator.lag_scale": lag_scale})
    assert rc == 0 and np.all(r["seg1.p1_cmd"] == np.where(r["t"] >= t_step - 1e-12, amplitude, 0.0))
    t, p = r["t"], r["seg1.p1"]
    first = np.flatnonzero(p > 1e-9 * amplitude)[0]
    assert np.all(p[:first] == 0.0)
    gain = p[-1] / amplitude
    y = 1.0 - p / p[-1]
    fit = (t >= t[first]) & (y > 0.05) & (y < 0.9)
    slope, icpt = np.polyfit(t[fit], np.log(y[fit]), 1)
    lag, start = -1.0 / slope, icpt * -1.0 / slope  # ln y = -(t - start) / lag
    model = np.where(t > start, amplitude * gain * (1.0 - np.exp(-(t - start) / lag)), 0.0)
    return gain, start - t_step, lag, float(np.max(np.abs(p - model)[t > start + 0.01]))


def test_lag_scale_scales_the_regulators_lag_and_nothing_else(tmp_path):
    """``[plant.regulator] lag_scale = 3``: the delivered pressure's step response has three
    times the lag (tau 30 -> 90 ms), the same dead time and the same gain as the nominal
    regulator's own step response; each is a first-order response after its dead time."""
    g1, d1, lag1, miss1 = _step_response(tmp_path, "lag1", 1.0)
    g3, d3, lag3, miss3 = _step_response(tmp_path, "lag3", 3.0)
    assert lag1 == pytest.approx(0.03, rel=1e-3) and lag3 == pytest.approx(3 * lag1, rel=1e-3)
    # the regulator's delay (120 ms) plus the loop's hold of a step (4 ms), in both
    assert d1 == pytest.approx(0.124, abs=2e-3) and d3 == pytest.approx(d1, abs=2e-4)
    assert g1 == pytest.approx(1.0, rel=1e-4) and g3 == pytest.approx(g1, rel=1e-4)
    assert miss1 < 20.0 and miss3 < 20.0  # Pa of 20 kPa: first order, nothing else


def test_a_diverging_run_stops_keeps_its_records_and_exits_nonzero(tmp_path, capsys):
    rc, s, r = _run(tmp_path, "div", {"duration": 3.0, "plant.scale.mass": 30.0})
    assert rc == 1 and s["failed"] and ("diverged" in s["failed"] or "range" in s["failed"])
    assert 1 < s["steps"] < 3.0 * 250 and len(r["t"]) == s["steps"]
    assert "partial results kept" in capsys.readouterr().err


# open loop, a tip 68 mm above the base (strain +5.6 %): on a plant with a tenth of the
# axial stiffness the segment stretches past the model's range (strain > 0.3) while its
# tip stays ~20 mm from the desired point, well within the robot's 64.4 mm length
STRETCH = """
duration = 2.0
[trajectory]
kind = "expr"
x = "0.01 * cos(6 * t)"
y = "0.01 * sin(6 * t)"
z = 0.068
[controller]
feedback = false
"""


def test_a_run_stopped_by_its_bounds_check_is_marked_failed(tmp_path, capsys):
    """A segment leaves the model's range with a tip error the after-run divergence check
    (``divergent``) does not see: only the loop's bounds check stops it.  The run exits 1
    with ``failed`` and its reason, its records end there, and every figure marks it."""
    from softpcc.loop.master import divergent
    from softpcc.model.robot import state_range
    from softpcc.outputs.plots import replot_run

    f = tmp_path / "stretch.toml"
    f.write_text(STRETCH)
    rc, s, r = _run(tmp_path, "stretch", {"duration": 2.0, "outputs.figures": True,
                                          "plant.scale.a1": 0.1, "plant.scale.a2": 0.1}, scenario=f)
    robot = load_scenario(f).robot()
    assert not divergent({"max_error_m": float(np.max(r["err"]))}, robot)  # < 64.4 mm
    assert rc == 1 and s["failed"] and "segment 1 left the model's range" in s["failed"], s["failed"]
    assert "partial results kept" in capsys.readouterr().err
    # stopped at a bounds check (every 0.5 s), where the recorded strain is out of range
    assert 1 < s["steps"] < 2.0 * 250 and len(r["t"]) == s["steps"] and (s["steps"] - 1) % 125 == 0
    assert r["q.seg1.eps"][-1] > state_range(robot)[1][0] >= np.max(r["q.seg1.eps"][:-125])
    out = tmp_path / "stretch"
    assert all((out / f"{n}.png").is_file() for n in ("tracking", "states", "error", "pressures"))
    mark = f"run failed: stopped at t = {r['t'][-1]:.4g} s"
    for svg in replot_run(out, "svg"):  # the same figures, their text legible in the SVG
        assert mark in svg.read_text(), svg.name


# --- upright chains ----------------------------------------------------------

def _energy_rises_around_straight(robot, directions):
    d = dy.dynamics(robot)
    q0 = np.zeros(d.n)
    q0[::3] = d.equilibrium(np.zeros(d.nu))[::3]
    V0 = float(d.V(q0, d.p0))
    return [float(d.V(q0 + 1e-3 * v, d.p0)) - V0 > 0 for v in directions]


def test_default_upright_chain_is_calibrated_stable_by_its_energy():
    weak = make_robot(2)  # each segment calibrated for itself: buckles
    st = static_stability(weak)
    assert not st.stable
    strong = stiffen_upright(weak)
    assert static_stability(strong).stable and static_stability(strong).reserve >= 0.25
    assert strong.segments[1] == weak.segments[1]  # the top segment carries nothing above it
    rng = np.random.default_rng(0)
    dirs = [v / np.linalg.norm(v) for v in rng.standard_normal((20, 6))]
    dirs += [np.array([0, 1.0, 0, 0, -0.4, 0]), np.array([0, 1.0, 0, 0, 0.3, 0])]
    assert not all(_energy_rises_around_straight(weak, dirs))   # a way down exists
    assert all(_energy_rises_around_straight(strong, dirs))
    # the scenario reader applies it by default, and refuses the per-segment calibration
    sc = load_scenario(E1, overrides={"robot.segments": 2})
    assert sc.robot() == stiffen_upright(make_robot(2))
    with pytest.raises(ScenarioError) as e:
        load_scenario(E1, overrides={"robot.segments": 2, "robot.calibration": "segment"})
    assert "buckles under its own weight" in str(e.value) and "a4 >=" in str(e.value)


# --- softpcc check ------------------------------------------------------------

def _check(tmp_path, text, capsys):
    f = tmp_path / "s.toml"
    f.write_text(text)
    rc = cli.main(["check", str(f)])
    out = capsys.readouterr()
    return rc, out.out + out.err, out.out


CIRCLE = """
duration = 2.0
[trajectory]
kind = "expr"
x = "{r} * cos(6 * t)"
y = "{r} * sin(6 * t)"
z = {z}
"""


@pytest.mark.parametrize("text, rc, words", [
    (CIRCLE.format(r=20, z=60) + "[units]\nlength = \"mm\"\n", 0, "ok"),
    (CIRCLE.format(r=0.02, z=0.06), 0, "ok"),
    (CIRCLE.format(r=0.08, z=0.06), 2, "out of the robot's reach"),
    (CIRCLE.format(r=0.02, z=0.06) + "[robot]\nL0 = 64.4\n", 2, "did you mean mm"),
    (CIRCLE.format(r=20, z=60) + "[units]\nlength = \"mm\"\n[sensors.camera]\nnoise_std = 5000\n",
     2, "[sensors.camera] noise_std"),
    # a feedforward beyond the range for more than 1 % of the run: refused (issue 23)
    (CIRCLE.format(r=0.02, z=0.06) + "[robot]\np_min = -1000\n", 2, "error: [robot] p_min"),
    (CIRCLE.format(r=0.02, z=0.06) + "[sensors.imu]\nnoise_std = 0.2\n", 0, "did you mean deg"),
])
def test_check_catches_each_case(tmp_path, capsys, text, rc, words):
    got, out, result = _check(tmp_path, text, capsys)
    assert got == rc and words in out, out
    # the result lines on stdout, whatever the caches held (progress goes to stderr)
    for line in result.strip().splitlines():
        assert ": ok — " in line or ": error: " in line or ": warning: " in line, line


@pytest.mark.parametrize("quiet", [False, True])
def test_check_on_a_cold_cache_keeps_progress_off_its_result_lines(tmp_path, quiet):
    """A fresh process and an empty cache: the IK and the feedforward are compiled on
    the way, announced on stderr (closed by the file's done line; nothing with
    ``--quiet``); stdout holds the result line alone."""
    import os
    import subprocess
    import sys

    from helpers import ROOT

    f = tmp_path / "s.toml"
    f.write_text(CIRCLE.format(r=0.02, z=0.06))
    env = {**os.environ, "SOFTPCC_CACHE": str(tmp_path / "cache"),
           "PYTHONPATH": str(ROOT / "python") + os.pathsep + os.environ.get("PYTHONPATH", "")}
    p = subprocess.run([sys.executable, "-m", "softpcc.cli", "check", str(f)] + ["--quiet"] * quiet,
                       env=env, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    assert p.stdout.splitlines() == [p.stdout.strip()] and p.stdout.startswith(f"{f}: ok — ")
    assert any((tmp_path / "cache").rglob("*.so"))  # the cache was cold: the check compiled
    if quiet:
        assert p.stderr == ""
        return
    err = p.stderr.splitlines()
    assert all(line.startswith("softpcc: ") for line in err), err
    assert any("compiling" in line for line in err), err
    assert err[0] == f"softpcc: checking {f} ..." and err[-1].startswith(f"softpcc: checking {f}: done in ")


def test_check_reports_an_unstable_ik_only_chain_as_a_warning(tmp_path, capsys):
    text = ('[robot]\nsegments = 2\ncalibration = "segment"\n[trajectory]\nkind = "expr"\n'
            'x = "0.02 * cos(t)"\ny = "0.02 * sin(t)"\nz = 0.12\nt_end = 6.0\npoints = 50\n')
    rc, out, _ = _check(tmp_path, text, capsys)
    assert rc == 0 and "warning: [robot] a4: the upright robot is statically unstable" in out
    assert "statically UNSTABLE when straight" in out  # the ok line says it too
    rc, out, _ = _check(tmp_path, text.replace('calibration = "segment"', 'calibration = "chain"'), capsys)
    assert rc == 0 and "warning" not in out and "statically stable upright (gravity leaves" in out


# --- slow: the plant-model choice and an upright chain in closed loop -----------

@pytest.mark.slow  # builds a sections FMU (n = 1)
def test_sections_plant_with_one_section_runs_the_pcc_loop(tmp_path):
    """n = 1 is the PCC plant (the same model, hence the same FMU): the loop gives the PCC run."""
    rc0, s0, r0 = _run(tmp_path, "pcc", {})
    rc1, s1, r1 = _run(tmp_path, "sec1", {"plant.model": "sections", "plant.sections": 1})
    assert rc0 == rc1 == 0 and s1["plant"]["model"] == "sections" and s1["plant"]["sections"] == 1
    for k in ("x", "y", "z", "q.seg1.kx", "seg1.p1"):
        assert np.allclose(r1[k], r0[k], rtol=1e-9, atol=1e-12 * max(1.0, np.abs(r0[k]).max())), k


@pytest.mark.slow  # builds a 2-segment upright PCC FMU
def test_two_upright_segments_stand_and_track(tmp_path):
    """The issue's case: two upright segments used to buckle (61 mm, "failed": null, exit 0)."""
    f = tmp_path / "up2.toml"
    f.write_text(CIRCLE.format(r=0.01, z=0.12).replace("duration = 2.0", "duration = 4.0")
                 + "[robot]\nsegments = 2\n[controller]\nfeedforward = [\"K\", \"G\", \"M\", \"C\", \"D\"]\n"
                 "delay_compensation = true\nkv = 0.16\n")
    rc, s, r = _run(tmp_path, "up2", {"duration": 4.0}, scenario=f)
    assert rc == 0 and s["failed"] is None
    assert s["rms_error_m"] < 2e-3, s["rms_error_m"]
