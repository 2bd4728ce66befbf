"""Scenario schema: every shipped scenario loads; every class of bad input is a one-line error."""

import math

import numpy as np
import pytest

from softpcc.model import trajectories as T
from softpcc.errors import ScenarioError
from softpcc.model import dynamics
from softpcc.model.robot import Robot, Segment
from softpcc.scenario import Scenario, load_scenario, scenario_from_dict
from helpers import MINIMAL_SCENARIO, ROOT

SCENARIOS = sorted((ROOT / "scenarios").glob("*.toml"))

MINIMAL = MINIMAL_SCENARIO


def write(tmp_path, text, name="s.toml"):
    f = tmp_path / name
    f.write_text(text)
    return f


def error_of(tmp_path, text, name="s.toml") -> str:
    f = write(tmp_path, text, name)
    with pytest.raises(ScenarioError) as ei:
        load_scenario(f)
    msg = str(ei.value)
    assert "\n" not in msg
    assert msg.startswith(str(f) + ": "), msg
    return msg


# ---------------------------------------------------------------- shipped scenarios

def test_all_required_scenarios_exist():
    names = {p.name for p in SCENARIOS}
    for n in ("s1_flower_m1", "s1_flower_m6", "s1_flower_m10", "s1_flower_m100", "s2_flower_3seg",
              "s3_circle_4seg", "s3_circle_4seg_tip30", "e1_circle", "e2_flower",
              "e3_spiral_hanging", "e4_saddle_hanging", "s3_circle_4seg_tip30_closed_loop"):
        assert f"{n}.toml" in names


@pytest.mark.parametrize("path", SCENARIOS, ids=lambda p: p.stem)
def test_shipped_scenario_loads(path):
    sc = load_scenario(path)
    assert isinstance(sc, Scenario) and isinstance(sc.robot(), Robot)
    t, P = sc.targets()
    assert P.shape == (len(t), 3) and np.all(np.isfinite(P))
    assert sc.description.strip()
    if sc.robot().n_segments == 1:   # single segment: every target analytically reachable
        seg = sc.robot().segments[0]
        L, theta, _ = T.single_segment_reach(P)
        assert np.all((L >= seg.L0 + seg.dL_min) & (L <= seg.L0 + seg.dL_max))
        assert np.all(theta <= seg.theta_max)
    if sc.closed_loop:
        assert sc.targets_at(np.linspace(0, sc.duration, 11)).shape == (11, 3)


def test_s1_scenarios_differ_only_in_links():
    for m in (1, 6, 10, 100):
        sc = load_scenario(ROOT / f"scenarios/s1_flower_m{m}.toml")
        r = sc.robot()
        assert r.n_segments == 1 and r.segments[0].links == m
        assert r.segments[0].L0 == 0.0644 and r.segments[0].theta_max == pytest.approx(math.radians(140))
        assert r.segments[0].strain_min == -0.1 and r.segments[0].strain_max == 0.1
        t, P = sc.targets()
        assert len(t) == 1000
        np.testing.assert_array_equal(P, T.s1_flower()[1])


def test_s2_scenario_is_the_reference_flower():
    sc = load_scenario(ROOT / "scenarios/s2_flower_3seg.toml")
    r = sc.robot()
    assert r.n_segments == 3 and all(s.L0 == 0.065 and s.links == 6 for s in r.segments)
    t, P = sc.targets()
    t2, P2 = T.s2_flower()
    np.testing.assert_allclose(t, t2, atol=1e-15)
    np.testing.assert_allclose(P, P2, atol=1e-15)


def test_s3_scenarios():
    a = load_scenario(ROOT / "scenarios/s3_circle_4seg.toml")
    b = load_scenario(ROOT / "scenarios/s3_circle_4seg_tip30.toml")
    c = load_scenario(ROOT / "scenarios/s3_circle_4seg_tip30_closed_loop.toml")
    for sc in (a, b, c):
        r = sc.robot()
        assert r.planar and r.n_segments == 4 and r.gravity == 0.0
        assert all(s.L0 == 0.065 for s in r.segments)
        np.testing.assert_array_equal(sc.targets()[1][:, 1], 0.0)
    assert a.ik.tip_angle is None
    assert b.ik.tip_angle == pytest.approx(math.radians(30)) and b.ik.priority == "lexicographic"
    # the paper's kp = 80, kv = 3 diverge with the regulator delay (scenario description)
    assert c.controller.kp == (0.0,) * 8 and c.controller.kv == (0.16,) * 8 and c.n_q == 8


def test_closed_loop_scenarios():
    e1 = load_scenario(ROOT / "scenarios/e1_circle.toml")
    assert e1.controller.kv == (0.16,) * 3 and e1.controller.kp == (0.0,) * 3
    assert e1.controller.rate_hz == 250 and e1.simulation.step == pytest.approx(1 / 250)
    np.testing.assert_allclose(e1.targets_at([0.0, 1.0]),
                               [[0.02, 0, 0.06], [0.02 * math.cos(6), 0.02 * math.sin(6), 0.06]],
                               atol=1e-15)
    for name in ("e3_spiral_hanging", "e4_saddle_hanging"):
        sc = load_scenario(ROOT / f"scenarios/{name}.toml")
        assert sc.robot().base == "down" and sc.robot().n_segments == 2
        assert sc.targets()[1][:, 2].max() < 0
    e2 = load_scenario(ROOT / "scenarios/e2_flower.toml")
    # the flower in 20 s: at 5 s the robot should be a quarter round (s = pi/2)
    np.testing.assert_allclose(e2.targets_at([5.0])[0], T.s1_flower_at(np.array([math.pi / 2]))[0],
                               atol=1e-12)


# ---------------------------------------------------------------- units

def test_length_unit_mm_converts_to_m(tmp_path):
    sc = load_scenario(write(tmp_path, """
[units]
length = "mm"
[robot]
L0 = [64.4, 65]
radius = 12
bellow_area = 50.0
[trajectory]
kind = "expr"
t_end = 1
points = 3
x = "20*cos(t)"
y = 0
z = 60
[ik]
tol = 1e-9
[sensors.camera]
noise_std = 0.5
"""))
    r = sc.robot()
    assert r.n_segments == 2
    assert r.segments[0].L0 == 0.0644 and r.segments[1].L0 == 0.065
    assert r.segments[0].radius == pytest.approx(0.012)
    assert r.segments[0].bellow_area == pytest.approx(50e-6)
    assert sc.ik.tol == pytest.approx(1e-12)
    assert sc.sensors.camera.noise_std == pytest.approx(0.5e-3)
    np.testing.assert_allclose(sc.targets()[1][0], [0.02, 0.0, 0.06], rtol=0, atol=1e-17)


def _length_fields() -> dict[str, float]:
    """Segment fields that are lengths or areas, by the plant FMU's parameter units.

    The units come from ``softpcc.model.dynamics.param_vars`` (the FMU's
    declared parameter units), not from the scenario reader: a length field
    the reader forgets to scale is caught.  Value: the SI factor of one mm
    (``m``) or mm^2 (``m2``).
    """
    factors = {"m": 1e-3, "m2": 1e-6}
    out = {}
    for v in dynamics.param_vars(Robot(segments=(Segment(),))):
        if v.name.startswith("seg1.") and v.unit in factors:
            out[v.name.split(".", 1)[1]] = factors[v.unit]
    return out


@pytest.mark.parametrize("field", sorted(_length_fields()))
def test_every_length_field_of_a_segment_converts_from_mm(tmp_path, field):
    factor = _length_fields()[field]
    default = getattr(Segment(), field)
    given = 1.1 * default / factor           # 10 % off the default, in mm (or mm^2)
    sc = load_scenario(write(tmp_path, f"[units]\nlength = \"mm\"\n[robot]\n{field} = {given!r}\n"
                             + MINIMAL.replace("0.01*", "10*").replace("z = 0.06", "z = 60")))
    assert getattr(sc.robot().segments[0], field) == pytest.approx(1.1 * default, rel=1e-12)


def test_length_fields_include_every_known_length():
    # guards the derivation above: an empty or shrunken table would test nothing
    assert {"L0", "radius", "bellow_area", "bellow_offset"} <= set(_length_fields())


def test_angle_unit_deg_converts_to_rad(tmp_path):
    sc = load_scenario(write(tmp_path, """
[units]
angle = "deg"
[robot]
planar = true
segments = 2
theta_max = 120
[trajectory]
kind = "expr"
t_end = 1
points = 3
x = 0.01
y = 0
z = 0.12
[ik]
tip_angle = 30
[sensors.imu]
noise_std = 1.0
bias = [0, 0, 2]
[sensors.camera]
fov = 90
"""))
    assert sc.robot().segments[1].theta_max == pytest.approx(math.radians(120))
    assert sc.ik.tip_angle == pytest.approx(math.pi / 6)
    assert sc.sensors.imu.noise_std == pytest.approx(math.radians(1.0))
    assert sc.sensors.imu.bias == pytest.approx((0.0, 0.0, math.radians(2)))
    assert sc.sensors.camera.fov == pytest.approx(math.pi / 2)


def test_defaults_are_si(tmp_path):
    sc = load_scenario(write(tmp_path, MINIMAL))
    assert sc.name == "s" and sc.duration is None and not sc.closed_loop
    assert sc.units.length == "m" and sc.robot().n_segments == 1
    assert sc.robot().segments[0].theta_max == pytest.approx(math.radians(140))
    assert sc.ik.solver == "fast" and sc.ik_kwargs() == {"model": "polygon", "solver": "fast",
                                                          "priority": "lexicographic"}
    assert sc.controller.rate_hz == 250.0 and sc.controller.feedforward == ("K", "G")
    assert sc.simulation.fmi_version == 2 and sc.simulation.q0 == (0.0, 0.0, 0.0)
    d = sc.to_dict()
    assert d["robot"]["segment_parameters"][0]["L0"] == 0.0644
    assert hash(sc) == hash(load_scenario(tmp_path / "s.toml"))   # usable as a cache key


# ---------------------------------------------------------------- error classes

def test_missing_key_names_file_key(tmp_path):
    msg = error_of(tmp_path, """
[trajectory]
kind = "expr"
t_end = 1
x = 0
y = 0
""")
    assert msg.endswith("[trajectory] z: missing (required: an expression in t (string) or a number)")


def test_missing_trajectory_section(tmp_path):
    msg = error_of(tmp_path, 'name = "x"\n')
    assert "[trajectory]: missing section" in msg


def test_missing_t_end_without_duration(tmp_path):
    msg = error_of(tmp_path, MINIMAL.replace("t_end = 1.0\n", ""))
    assert "[trajectory] t_end: missing" in msg


def test_wrong_type_names_file_key_value(tmp_path):
    msg = error_of(tmp_path, MINIMAL + '[controller]\nkv = "fast"\n')
    assert msg.endswith('[controller] kv = "fast": must be a number or a list of 3 numbers '
                        '(one per state, 3 states)')
    msg = error_of(tmp_path, MINIMAL + "[robot]\nplanar = 1\n")
    assert msg.endswith("[robot] planar = 1: must be true or false")
    msg = error_of(tmp_path, MINIMAL + "[robot]\nlinks = 6.5\n")
    assert "[robot] links = 6.5: must be an integer >= 1" in msg


def test_out_of_range_names_file_key_value(tmp_path):
    msg = error_of(tmp_path, MINIMAL + "[controller]\nkv = -1\n")
    assert msg == f"{tmp_path / 's.toml'}: [controller] kv = -1: must be >= 0"
    msg = error_of(tmp_path, "[units]\nangle = \"deg\"\n" + MINIMAL + "[robot]\ntheta_max = 200\n")
    assert msg.endswith("[robot] theta_max = 200: must be in (0, 180 deg]")
    msg = error_of(tmp_path, MINIMAL + "[robot]\nstrain_min = 0.2\n")
    assert "[robot] strain_min = 0.2: strain_min must be < strain_max" in msg
    msg = error_of(tmp_path, "duration = -3\n" + MINIMAL)
    assert msg.endswith("duration = -3: must be > 0 s")
    msg = error_of(tmp_path, MINIMAL + "[controller]\nkp = [1, 2]\n")
    assert "[controller] kp = [1, 2]: must be a number or a list of 3 numbers" in msg
    msg = error_of(tmp_path, MINIMAL + "[controller]\nkp = [1, -2, 3]\n")
    assert msg.endswith("[controller] kp = [1, -2, 3]: entry 2: must be >= 0")
    msg = error_of(tmp_path, MINIMAL + "[simulation]\nfmi_version = 4\n")
    assert msg.endswith("[simulation] fmi_version = 4: must be one of 2, 3")
    msg = error_of(tmp_path, MINIMAL + '[ik]\nsolver = "newton"\n')
    assert msg.endswith('[ik] solver = "newton": must be one of "fast", "ipopt", "slsqp"')
    msg = error_of(tmp_path, MINIMAL + "[ik]\nbound_margin = 0.7\n")
    assert msg.endswith("[ik] bound_margin = 0.7: must be in [0, 0.5]")
    msg = error_of(tmp_path, MINIMAL + "[robot]\nL0 = nan\n")
    assert "[robot] L0 = nan: must be a finite number > 0" in msg


def test_unknown_key_lists_allowed_keys(tmp_path):
    msg = error_of(tmp_path, MINIMAL + "[controller]\nkd = 1\n")
    assert msg.endswith("[controller] kd = 1: unknown key (allowed: kp, kv, rate_hz, feedforward, "
                        "delay_compensation, feedback, program, learned_feedforward, repetitive, "
                        "repetitive_period, repetitive_gain, repetitive_bandwidth, task_ki, task_kp, "
                        "dob_bandwidth)")
    msg = error_of(tmp_path, MINIMAL + "[controler]\nkv = 1\n")
    assert "[controler]: unknown section (allowed: name, description, duration, units" in msg
    msg = error_of(tmp_path, MINIMAL + "[sensors.imu]\nrate = 100\n")
    assert "[sensors.imu] rate = 100: unknown key (allowed: rate_hz," in msg
    msg = error_of(tmp_path, "durattion = 3\n" + MINIMAL)
    assert msg.endswith(": durattion = 3: unknown key (allowed: name, description, duration, units, "
                        "robot, trajectory, ik, controller, regulator, sensors, estimator, "
                        "simulation, outputs, tuning, plant, robot_file, disturbance)")
    # keys of another trajectory kind are unknown for this one
    msg = error_of(tmp_path, MINIMAL + 'file = "a.csv"\n')
    assert '[trajectory] file = "a.csv": unknown key (allowed: kind, time_scale, t_start' in msg


def test_unknown_trajectory_variable(tmp_path):
    msg = error_of(tmp_path, MINIMAL.replace('x = "0.01*cos(t)"', 'x = "0.01*cos(s)"'))
    assert msg.endswith("""[trajectory] x = "0.01*cos(s)": unknown name 's' (allowed: numbers, t, pi, e, """
                        """+ - * / ** and sin cos tan abs sqrt exp log; variable t)""")


def test_unknown_variable_in_a_piece(tmp_path):
    msg = error_of(tmp_path, """
[trajectory]
kind = "expr"
[[trajectory.pieces]]
t_start = 0
t_end = "pi"
points = 4
x = "cos(t)"
y = 0
z = 1
[[trajectory.pieces]]
t_start = 0
t_end = 1
points = 4
x = "cos(t)"
y = "omega*t"
z = 1
""")
    assert '[[trajectory.pieces]] #2 y = "omega*t": unknown name \'omega\'' in msg


def test_unreadable_csv(tmp_path):
    msg = error_of(tmp_path, '[trajectory]\nkind = "csv"\nfile = "missing.csv"\n')
    assert '[trajectory] file = "missing.csv": cannot read CSV' in msg and "No such file" in msg
    (tmp_path / "bad.csv").write_text("t,x,y,z\n0,0,0,0\n1,zz,0,0\n")
    msg = error_of(tmp_path, '[trajectory]\nkind = "csv"\nfile = "bad.csv"\n')
    assert '[trajectory] file = "bad.csv": CSV' in msg and "column x = 'zz' is not a finite number" in msg


def test_csv_relative_to_scenario_with_units(tmp_path):
    sub = tmp_path / "sub"
    sub.mkdir()
    (sub / "p.csv").write_text("t,x,y,z\n0,20,0,60\n2,0,20,60\n")
    sc = load_scenario(write(sub, '[units]\nlength = "mm"\n[trajectory]\nkind = "csv"\nfile = "p.csv"\n'
                                  "time_scale = 0.5\n"))
    t, P = sc.targets()
    np.testing.assert_allclose(P, [[0.02, 0, 0.06], [0, 0.02, 0.06]], atol=1e-17)
    # time_scale 0.5 s per unit: the 2-unit path takes 1 s
    np.testing.assert_allclose(sc.targets_at([0.5])[0], [0.01, 0.01, 0.06], atol=1e-17)


def test_invalid_toml_and_missing_file(tmp_path):
    msg = error_of(tmp_path, "name = \n")
    assert ": invalid TOML: " in msg and "line 1" in msg
    with pytest.raises(ScenarioError, match="nope.toml: cannot read scenario: No such file"):
        load_scenario(tmp_path / "nope.toml")


def test_cross_checks(tmp_path):
    msg = error_of(tmp_path, MINIMAL + "[ik]\ntip_angle = 0.5\n")
    assert "[ik] tip_angle = 0.5: only for a planar robot" in msg
    msg = error_of(tmp_path, MINIMAL + "[ik]\ntip_direction = [0, 0, 0]\n")
    assert "[ik] tip_direction = [0, 0, 0]: must be a non-zero vector" in msg
    msg = error_of(tmp_path, MINIMAL + "[robot]\nplanar = true\n")
    assert "[trajectory]: a planar robot bends in the X-Z plane, so y must be 0" in msg
    msg = error_of(tmp_path, MINIMAL + "[robot]\nsegments = 2\nL0 = [0.06, 0.06, 0.06]\n")
    assert "[robot] L0 = [0.06, 0.06, 0.06]: must be a number or a list of 2 numbers" in msg
    msg = error_of(tmp_path, '[trajectory]\nkind = "paper"\nname = "S2"\npoints = 10\n')
    assert "[trajectory] points = 10: not allowed: S2 is fixed" in msg
    msg = error_of(tmp_path, '[trajectory]\nkind = "paper"\nname = "E5"\n')
    assert 'name = "E5": must be one of "S1", "S2", "S3", "E1", "E3", "E4"' in msg
    msg = error_of(tmp_path, MINIMAL + '[controller]\nfeedforward = ["K", "Q"]\n')
    assert 'unknown term "Q"' in msg


def test_tip_direction_normalised_and_overrides(tmp_path):
    f = write(tmp_path, MINIMAL + "[ik]\ntip_direction = [0, 3, 4]\n")
    sc = load_scenario(f)
    assert sc.ik.tip_direction == pytest.approx((0, 0.6, 0.8))
    assert "bound_margin" not in sc.ik_kwargs()  # the IK's own default
    assert load_scenario(f, overrides={"ik.bound_margin": 0}).ik_kwargs()["bound_margin"] == 0
    sc2 = load_scenario(f, overrides={"controller.kv": 0.2, "duration": 4.0})
    assert sc2.controller.kv == (0.2,) * 3 and sc2.duration == 4.0
    with pytest.raises(ScenarioError, match=r"\[controller\] kv = -0.2: must be >= 0"):
        load_scenario(f, overrides={"controller.kv": -0.2})


def test_closed_loop_time_defaults(tmp_path):
    sc = load_scenario(write(tmp_path, """
duration = 4.0
[trajectory]
kind = "expr"
points = 9
x = "t"
y = 0
z = 1
time_scale = 2.0
"""))
    t, P = sc.targets()
    assert t[-1] == pytest.approx(2.5)              # t_end = (duration + 1 s) / time_scale
    np.testing.assert_allclose(sc.targets_at([0.0, 2.0, 4.0, 9.0])[:, 0], [0, 1, 2, 2.5])
    np.testing.assert_allclose(sc.target_times(), np.linspace(0, 5, 9))


def test_robot_segment_overrides(tmp_path):
    sc = load_scenario(write(tmp_path, MINIMAL + """
[robot]
segments = 2
base = "down"
gravity = 0
mass = [0.02, 0.01]
a1 = 500.0
p_max = 80e3
"""))
    r = sc.robot()
    assert r.base == "down" and r.gravity == 0 and r.p_max == 80e3
    assert [s.mass for s in r.segments] == [0.02, 0.01]
    assert all(s.a1 == 500.0 for s in r.segments)
    assert dict(sc.robot_spec.segment_overrides[1]) == {"mass": 0.01, "a1": 500.0}
    assert sc.to_dict()["robot"]["segment_overrides"][0] == {"mass": 0.02, "a1": 500.0}


def test_scenario_from_dict_reports_given_file_name():
    with pytest.raises(ScenarioError, match=r"^mem: \[trajectory\] kind: missing"):
        scenario_from_dict({"trajectory": {}}, file="mem")


def test_robot_file_include(tmp_path):
    (tmp_path / "robot.toml").write_text('[units]\nlength = "mm"\n[robot]\nsegments = 2\nL0 = 50.0\n')
    sc = load_scenario(write(tmp_path, 'robot_file = "robot.toml"\n' + MINIMAL))
    assert sc.robot().n_segments == 2
    assert sc.robot().segments[1].L0 == pytest.approx(0.05)
    msg = error_of(tmp_path, 'robot_file = "robot.toml"\n[robot]\nsegments = 1\n' + MINIMAL)
    assert "robot_file" in msg and "must not have a [robot]" in msg
    msg = error_of(tmp_path, 'robot_file = "nope.toml"\n' + MINIMAL)
    assert 'robot_file = "nope.toml": cannot read' in msg


def test_controller_program_learned_and_repetitive_keys(tmp_path):
    msg = error_of(tmp_path, MINIMAL + '[controller]\nprogram = "missing.csv"\n')
    assert '[controller] program = "missing.csv": no such file' in msg
    msg = error_of(tmp_path, MINIMAL + '[controller]\nlearned_feedforward = "ff.csv"\n')
    assert '[controller] learned_feedforward = "ff.csv": no such file' in msg
    msg = error_of(tmp_path, MINIMAL + "[controller]\nrepetitive = true\n")
    assert "[controller] repetitive = true: needs repetitive_period" in msg
    msg = error_of(tmp_path, MINIMAL + "[controller]\nrepetitive = true\nrepetitive_period = 1.0\n"
                   "repetitive_gain = 1.5\n")
    assert "[controller] repetitive_gain = 1.5: must be in (0, 1]" in msg


# ---------------------------------------------------------------- [plant] fmu (issue 22)

CLOSED = MINIMAL + "duration = 0.5\n"


def test_plant_fmu_path_relative_to_the_scenario_and_map(tmp_path):
    """``[plant] fmu`` resolves against the scenario's folder; ``[plant.map]`` pairs kept sorted."""
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "robot.fmu").write_bytes(b"not checked here")
    f = write(tmp_path, 'duration = 0.5\n' + MINIMAL + '[plant]\nfmu = "sub/robot.fmu"\n'
              '[plant.map]\n"seg1.p2" = "u2"\n"seg1.p1" = "u1"\n')
    sc = load_scenario(f)
    assert sc.plant.fmu == (tmp_path / "sub" / "robot.fmu").resolve()
    assert sc.plant.map == (("seg1.p1", "u1"), ("seg1.p2", "u2"))
    assert not sc.plant.nominal


@pytest.mark.parametrize("extra, words", [
    ('[plant.map]\n"seg1.p1" = "u1"\n', "[plant.map]: only with [plant] fmu"),
    ('[plant]\nfmu = "missing.fmu"\n', '[plant] fmu = "missing.fmu": file not found'),
    ('[plant]\nfmu = "r.fmu"\nmodel = "sections"\n', '[plant] model = "sections": does not apply'),
    ('[plant]\nfmu = "r.fmu"\n[plant.map]\n"seg1.p1" = 3\n', "[plant.map] seg1.p1 = 3: must be"),
])
def test_plant_fmu_errors(tmp_path, extra, words):
    (tmp_path / "r.fmu").write_bytes(b"")
    msg = error_of(tmp_path, "duration = 0.5\n" + MINIMAL + extra)
    assert words in msg, msg


def test_disturbance_section_in_si_and_through_overrides(tmp_path):
    """[disturbance] is SI whatever [units] says; --set reaches it; bad values are one line."""
    from softpcc.scenario import load_scenario
    path = tmp_path / "d.toml"
    path.write_text("duration = 1.0\n" + MINIMAL + "[units]\nlength = \"mm\"\n[disturbance]\npayload_mass = 0.01\n"
                    "payload_t = 2.0\npush_force = [0.1, 0, 0]\npush_t = 1\npush_duration = 0.2\n")
    sc = load_scenario(path)
    d = sc.disturbance
    assert (d.payload_mass, d.payload_t, d.push_force, d.push_duration) == (0.01, 2.0, (0.1, 0, 0), 0.2)
    assert d.events == (("payload", 2.0), ("push", 1.0))
    assert sc.with_overrides({"disturbance.leak_bellow": 2, "disturbance.leak_gain": 0.5}
                             ).disturbance.plant_parameters()["dist.leak_channel"] == 2.0
    msg = error_of(tmp_path, "duration = 1.0\n" + MINIMAL + "[disturbance]\nleak_bellow = 4\n")
    assert msg.endswith("[disturbance] leak_bellow = 4: must be in [0, 3]")
    msg = error_of(tmp_path, "duration = 1.0\n" + MINIMAL + "[disturbance]\nleak_gain = 1.5\n")
    assert msg.endswith("[disturbance] leak_gain = 1.5: must be in [0, 1]")
    msg = error_of(tmp_path, MINIMAL + "[disturbance]\npayload_mass = 0.1\n")
    assert msg.endswith("[disturbance]: only for a closed-loop run (give a duration)")
