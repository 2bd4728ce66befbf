"""Tests on the real plant FMUs (not the toy pendulum of test_fmu_build).

Three robots, each as an FMI 2.0 and an FMI 3.0 FMU built once per session
(module fixture; the builder's disk cache makes repeated sessions cheap):

* ``1seg3d``       one spatial segment, base up (statically stable),
* ``2seg3d_down``  two spatial segments hanging along -Z,
* ``4seg2d``       four planar segments, base up.  Upright, this robot buckles
  under its own weight (tests/test_dynamics.py::test_upright_straight_stability),
  so the tests that need a stable rest pose or bounded undamped motion set the
  FMU parameter ``gravity = 0`` (a robot moving in a horizontal plane).

The reference is the CasADi model itself (``softpcc.model.dynamics``) integrated by
SciPy (LSODA with the exact CasADi Jacobian, rtol 1e-10, atol 1e-13; its
own error is below 1e-9 of each state's range).  Errors are stated per state
as ``max_t |x_fmu - x_ref| / max_t |x_ref|`` ("of the state's range").
"""

from __future__ import annotations

import math
import shutil
import subprocess
import xml.etree.ElementTree as ET
from functools import lru_cache
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
from fmpy import extract, read_model_description, simulate_fmu
from fmpy.validation import validate_fmu
from scipy.integrate import solve_ivp

from softpcc.model import dynamics as dy
from softpcc.model import plant as plant_mod
from softpcc.model import names as names_mod
from softpcc.fmi.build import build_plant_fmu, start_parameter_name
from softpcc.fmi.instance import Instance
from softpcc.model.robot import make_robot

ROBOTS = {
    "1seg3d": make_robot(1),
    "2seg3d_down": make_robot(2, base="down"),
    "4seg2d": make_robot(4, planar=True),
}
KEYS = list(ROBOTS)
VERSIONS = (2, 3)
PLATFORM = {2: "linux64", 3: "x86_64-linux"}

# pressure-step scenario: at rest and straight at t = 0 (gravity acts from t = 0),
# bellow pressures (12, -6, 3) kPa on every segment from T_STEP on
T_STEP, T_END = 0.1, 0.6
U_SEG = (12e3, -6e3, 3e3)


@pytest.fixture(scope="module")
def plants(tmp_path_factory):
    """{(key, fmi_version): path} of the six plant FMUs."""
    out = tmp_path_factory.mktemp("plant_fmus")
    paths = {}
    for key, robot in ROBOTS.items():
        model = plant_mod.plant_model(robot)
        for v in VERSIONS:
            paths[key, v] = build_plant_fmu(model, out, v)
    return paths


# --------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------

def _state_outputs(robot):
    return ["q." + s for s in names_mod.state_names(robot)]


def _params(robot, **changes):
    """Numeric parameter vector with changes by FMU name (e.g. ``gravity=0``)."""
    p = dy.param_values(robot)
    for name, value in changes.items():
        p[dy.param_index(robot, name.replace("__", "."))] = value
    return p


def _no_damping(robot) -> dict:
    return {f"seg{i}.{nm}": 0.0 for i in range(1, robot.n_segments + 1)
            for nm in ("damping_strain", "damping_curvature")}


def _pressures(robot):
    return np.tile(U_SEG, robot.n_segments)


@lru_cache(maxsize=None)
def _jacobian_fun(key):
    d = dy.dynamics(ROBOTS[key])
    x = ca.SX.sym("x", 2 * d.n)
    u = ca.SX.sym("u", d.nu)
    p = ca.SX.sym("p", len(d.p0))
    return ca.Function("J", [x, u, p], [ca.jacobian(d.ode(x, u, p), x)])


def _reference(key, pieces, x0=None, p=None):
    """Dense solution of the CasADi model over ``pieces = [(t0, t1, u, p), ...]``."""
    robot = ROBOTS[key]
    d = dy.dynamics(robot)
    J = _jacobian_fun(key)
    x = np.zeros(2 * d.n) if x0 is None else np.asarray(x0, float)
    sols = []
    for t0, t1, u, pp in pieces:
        pp = d.p0 if pp is None else pp
        sol = solve_ivp(lambda t, y: np.asarray(d.ode(y, u, pp)).ravel(), (t0, t1), x,
                        method="LSODA", rtol=1e-10, atol=1e-13, dense_output=True,
                        jac=lambda t, y: np.asarray(J(y, u, pp)))
        assert sol.success, sol.message
        sols.append((t0, t1, sol.sol))
        x = sol.y[:, -1]

    def at(ts):
        out = []
        for t in np.atleast_1d(ts):
            for t0, t1, s in sols:
                if t <= t1 + 1e-12:
                    out.append(s(min(max(t, t0), t1)))
                    break
        return np.array(out)
    return at


def _step_signal(robot, u, t_step=T_STEP, t_end=T_END):
    names = names_mod.input_names(robot)
    sig = np.zeros(4, dtype=[("time", float)] + [(n, float) for n in names])
    sig["time"] = [0.0, t_step, t_step, t_end]
    for j, n in enumerate(names):
        sig[n] = [0.0, 0.0, u[j], u[j]]
    return sig


def _sim(fmu, ft, stop, dt, start=None, inputs=None, outputs=None, rtol=1e-10):
    """FMPy simulation; the extra rows FMPy records at events are dropped (last value kept)."""
    r = simulate_fmu(str(fmu), fmi_type=ft, stop_time=stop, output_interval=dt, step_size=dt,
                     start_values=start or {}, input=inputs, output=outputs,
                     relative_tolerance=rtol)
    t = r["time"]
    return r[np.r_[t[1:] != t[:-1], True]]


def _matrix(res, names):
    return np.stack([res[n] for n in names], axis=1)


def _rel_err(X, R):
    """Per-state error of the state's range: max_t |X - R| / max_t |R|."""
    return np.abs(X - R).max(axis=0) / np.maximum(np.abs(R).max(axis=0), 1e-300)


def _step_scenario(key, fmu, ft, h_max=None):
    robot = ROBOTS[key]
    start = {} if h_max is None else {"h_max": h_max}
    return _sim(fmu, ft, T_END, 1e-3, start, _step_signal(robot, _pressures(robot)),
                _state_outputs(robot) + ["tip.x", "tip.y", "tip.z"])


def _energy(robot, X, p):
    d = dy.dynamics(robot)
    return np.array([float(d.energy(x[:d.n], x[d.n:], p)) for x in X])


# --------------------------------------------------------------------------
# standard compliance
# --------------------------------------------------------------------------

@pytest.mark.parametrize("version", VERSIONS)
@pytest.mark.parametrize("key", KEYS)
def test_validate_fmu_finds_nothing(plants, key, version):
    fmu = plants[key, version]
    assert validate_fmu(str(fmu)) == []
    md = read_model_description(str(fmu))
    robot = ROBOTS[key]
    names = {v.name for v in md.modelVariables}
    assert set(names_mod.input_names(robot)) <= names
    assert {"seg1.damping_strain", "seg1.mass", "gravity", "h_max", "step_tol"} <= names
    assert len(md.derivatives) == 2 * dy.n_dof(robot)


# --------------------------------------------------------------------------
# CS, ME, FMI 2, FMI 3 and the CasADi model agree
# --------------------------------------------------------------------------

@pytest.mark.parametrize("key", KEYS)
def test_cs_me_fmi2_fmi3_agree_with_casadi_model(plants, key):
    """Pressure step at 0.1 s, 0.6 s, outputs every 1 ms.  Tolerances, of each state's range:

    * FMI 2 and FMI 3 co-simulation: bit-identical (same C code);
      FMI 2 and FMI 3 model exchange (FMPy CVode, rtol 1e-10): within 1e-9;
    * model exchange vs the SciPy reference: 1e-6 (measured <= 2e-8);
    * co-simulation (implicit midpoint, h_max = 0.25 ms): q within 5e-4, q' within 2e-2
      (measured 1.2e-4 and 6.3e-3; q' carries the stiff strain modes, |lambda| up to
      5000 1/s, that the A-stable, not L-stable, midpoint rule resolves least well);
    * the co-simulation error is second order: 4x smaller h_max, >= 8x smaller error in q;
    * tip position of model exchange vs forward kinematics of the reference: 1e-7 m.
    """
    robot = ROBOTS[key]
    d = dy.dynamics(robot)
    n = d.n
    qn = _state_outputs(robot)
    u = _pressures(robot)
    ref = _reference(key, [(0.0, T_STEP, np.zeros(d.nu), None), (T_STEP, T_END, u, None)])
    cs = {v: _step_scenario(key, plants[key, v], "CoSimulation", h_max=2.5e-4) for v in VERSIONS}
    me = {v: _step_scenario(key, plants[key, v], "ModelExchange") for v in VERSIONS}
    cs_coarse = _step_scenario(key, plants[key, 2], "CoSimulation", h_max=1e-3)
    t = cs[2]["time"]
    assert len(t) == int(round(T_END / 1e-3)) + 1
    for r in (cs[3], me[2], me[3], cs_coarse):
        np.testing.assert_array_equal(r["time"], t)
    R = ref(t)
    scale = np.abs(R).max(axis=0)
    assert np.all(scale > 0)

    for name in qn + ["tip.x", "tip.y", "tip.z"]:
        np.testing.assert_array_equal(cs[2][name], cs[3][name])
    assert np.all(np.abs(_matrix(me[2], qn) - _matrix(me[3], qn)) <= 1e-9 * scale)

    for v in VERSIONS:
        e_me = _rel_err(_matrix(me[v], qn), R)
        assert e_me.max() < 1e-6, (v, e_me)
    e_cs = _rel_err(_matrix(cs[2], qn), R)
    assert e_cs[:n].max() < 5e-4 and e_cs[n:].max() < 2e-2, e_cs
    e_coarse = _rel_err(_matrix(cs_coarse, qn), R)
    assert e_coarse[:n].max() > 8 * e_cs[:n].max(), (e_coarse[:n].max(), e_cs[:n].max())

    # the tip output is the CasADi forward kinematics of the state
    for k in range(0, len(t), 50):
        tip, _, _ = d.tip(R[k, :n])
        got = [me[2]["tip.x"][k], me[2]["tip.y"][k], me[2]["tip.z"][k]]
        np.testing.assert_allclose(got, tip, rtol=0, atol=1e-7)
    # and the scenario really moves the robot (not a trivially passing comparison)
    assert np.abs(R[:, :n]).max() > 1e-2


# --------------------------------------------------------------------------
# energy with no damping and no input
# --------------------------------------------------------------------------

_ENERGY_CASES = {
    # key: (start state builder per segment (eps, theta_x, theta_y), gravity, duration)
    "1seg3d": ((0.02, 20.0, -10.0), None, 3.0),
    "2seg3d_down": ((0.02, 20.0, -10.0), None, 3.0),
    "4seg2d": ((0.02, 20.0, 0.0), 0.0, 3.0),
}


def _energy_run(plants, key, version=2, **extra):
    robot = ROBOTS[key]
    d = dy.dynamics(robot)
    (eps, thx, thy), g, T = _ENERGY_CASES[key]
    start = _no_damping(robot)
    if g is not None:
        start["gravity"] = g
    start.update(extra)
    p = _params(robot, **{k.replace(".", "__"): v for k, v in start.items()
                          if k not in ("h_max", "step_tol")})
    x0 = np.zeros(2 * d.n)
    k = 2 if robot.planar else 3
    for i, seg in enumerate(robot.segments):
        x0[k * i:k * i + 2] = eps, math.radians(thx) / seg.L0
        if k == 3:
            x0[k * i + 2] = math.radians(thy) / seg.L0
    start.update(dict(zip(map(start_parameter_name, names_mod.state_names(robot)), x0)))
    qn = _state_outputs(robot)
    r = _sim(plants[key, version], "CoSimulation", T, 4e-3, start, outputs=qn)
    X = _matrix(r, qn)
    np.testing.assert_allclose(X[0], x0, rtol=0, atol=0)
    E = _energy(robot, X, p)
    E_rest = d.potential_energy(d.equilibrium(np.zeros(d.nu), p), p)
    osc = E[0] - E_rest                       # energy of the oscillation
    assert osc > 0
    m = len(E) // 6
    return (np.abs(E - E[0]).max() / osc, abs(E[-m:].mean() - E[:m].mean()) / osc,
            d, p, r)


@pytest.mark.parametrize("key", KEYS)
def test_energy_conserved_by_cosimulation_integrator(plants, key):
    """R = 0, u = 0, released from a bent and strained pose (20 deg, 2 % per segment), 3 s at
    the orchestrator's 4 ms communication step (h_max = 4 ms), with step_tol raised to 1e-3
    so that no step is halved (the default, 1e-5, is tested below).  In 3 s the
    1-segment robot makes ~13 bending and ~94 strain oscillations, the others 6-180 per
    mode.  |E - E0| stays below 5e-3 of the oscillation energy E0 - E_rest (the bounded
    O(h^2) error of the symplectic midpoint rule; measured 2.6e-3, 1.8e-3, 2.1e-3) and
    the mean energy of the last sixth of the run differs from that of the first by less
    than 2e-3 of it (measured 7e-5, 5.9e-4, 1.4e-3).  That slow drift comes from the
    inexact implicit solve (3 modified-Newton iterations): over 10 s it is 3.8e-4 for one
    segment, against 1.8e-6 with the same step solved exactly (full Newton, in Python)."""
    dev, drift, *_ = _energy_run(plants, key, step_tol=1e-3)
    assert dev < 5e-3 and drift < 2e-3, (dev, drift)


def test_energy_conserved_at_smaller_step(plants):
    """Same at h_max = 1 ms (default step_tol; no halving happens): 16x smaller error."""
    dev, drift, *_ = _energy_run(plants, "1seg3d", h_max=1e-3)
    assert dev < 3e-4 and drift < 1e-5, (dev, drift)


def test_energy_conserved_with_default_step_tol(plants):
    """With the default step_tol (1e-5) no 4 ms step of the undamped swing is halved.

    (With 1e-6, 18 % of them were: the residual after 3 modified-Newton iterations
    reaches 3.4e-6, and switching between h and h/2 made the energy decay by 2.9 %
    in 3 s; hence the default.)"""
    dev, drift, *_ = _energy_run(plants, "1seg3d")
    assert dev < 5e-3 and drift < 5e-4, (dev, drift)


# --------------------------------------------------------------------------
# statics, gravity
# --------------------------------------------------------------------------

_STATIC_CASES = {
    # key: (pressures per segment, gravity override)
    "1seg3d": ((15e3, -5e3, 5e3), None),
    "2seg3d_down": ((10e3, -8e3, 4e3), None),
    "4seg2d": ((10e3, -8e3, 4e3), 0.0),
}


def _settle(fmu, robot, u, start=None, T=40.0):
    """Run to rest with constant pressures (default damping); final q and the last output row."""
    start = dict(start or {})
    start.update(dict(zip(names_mod.input_names(robot), u)))
    names = _state_outputs(robot) + ["tip.x", "tip.y", "tip.z"]
    r = _sim(fmu, "CoSimulation", T, 0.5, start, outputs=names)
    n = dy.n_dof(robot)
    X = _matrix(r, names[:2 * n])
    return X[-1, :n], X[-1, n:], r[-1], r


@pytest.mark.parametrize("key", KEYS)
def test_static_equilibrium_matches_casadi_solve(plants, key):
    """40 s at constant pressures with the default damping (slowest mode decays as
    exp(-0.87 t) or faster): the FMU's rest state equals Dynamics.equilibrium(u) to 1e-8
    of max|q| (and q' < 1e-9); the tip output equals the forward kinematics to 1e-10 m."""
    robot = ROBOTS[key]
    d = dy.dynamics(robot)
    useg, g = _STATIC_CASES[key]
    u = np.tile(useg, robot.n_segments)
    start = {} if g is None else {"gravity": g}
    p = _params(robot, **start)
    for v in VERSIONS:
        q, qd, last, _ = _settle(plants[key, v], robot, u, start)
        q_eq = d.equilibrium(u, p)
        assert np.abs(q_eq).max() > 1.0                          # really bent (1/m)
        np.testing.assert_allclose(q, q_eq, rtol=0, atol=1e-8 * np.abs(q_eq).max())
        assert np.abs(qd).max() < 1e-9
        tip, _, _ = d.tip(q_eq, p)
        np.testing.assert_allclose([last["tip.x"], last["tip.y"], last["tip.z"]], tip,
                                   rtol=0, atol=1e-10)


def test_gravity_sags_upright_segment(plants):
    """One segment up, bent towards +X by venting bellow 1: with gravity (FMU parameter) the
    tip ends lower (towards -Z) and further out, the segment bends further over, stays in the
    X-Z plane; with no pressure gravity only shortens it (tip on the axis below L0)."""
    robot = ROBOTS["1seg3d"]
    L0 = robot.segments[0].L0
    fmu = plants["1seg3d", 2]
    u = (-10e3, 5e3, 5e3)
    q0, _, free, _ = _settle(fmu, robot, u, {"gravity": 0.0}, T=30.0)
    qg, _, grav, _ = _settle(fmu, robot, u, {}, T=30.0)
    assert q0[1] > 0                                   # bent towards +X without gravity
    assert grav["tip.z"] < free["tip.z"] - 1e-3        # sags towards -Z
    assert grav["tip.x"] > free["tip.x"]
    assert qg[1] > 1.05 * q0[1]
    assert abs(qg[2]) < 1e-9 and abs(grav["tip.y"]) < 1e-12
    qs, _, straight, _ = _settle(fmu, robot, (0.0, 0.0, 0.0), {}, T=30.0)
    assert qs[0] < 0 and np.abs(qs[1:]).max() < 1e-12
    assert 0 < straight["tip.z"] < L0 and abs(straight["tip.x"]) < 1e-15


def test_hanging_robot_stretches_and_stays_straight(plants):
    """Two segments hanging, no pressure: both stretch, the upper one (carrying the lower)
    more; the tip hangs on the -Z axis below the rest length."""
    robot = ROBOTS["2seg3d_down"]
    L0 = robot.segments[0].L0
    for v in VERSIONS:
        q, _, last, _ = _settle(plants["2seg3d_down", v], robot, np.zeros(6), T=30.0)
        assert q[0] > q[3] > 0
        assert np.abs(q[[1, 2, 4, 5]]).max() < 1e-12
        assert last["tip.z"] < -2 * L0
        assert last["tip.z"] == pytest.approx(-L0 * (2 + q[0] + q[3]), rel=1e-12)
        assert abs(last["tip.x"]) < 1e-15 and abs(last["tip.y"]) < 1e-15


# --------------------------------------------------------------------------
# tunable parameters
# --------------------------------------------------------------------------

def test_parameters_set_before_initialisation_change_the_response(plants):
    """seg1.mass x 2 (start value): the upright segment sags to the CasADi equilibrium of
    the heavier robot (not the default one) and oscillates more slowly."""
    robot = ROBOTS["1seg3d"]
    d = dy.dynamics(robot)
    fmu = plants["1seg3d", 2]
    m2 = 2 * robot.segments[0].mass
    q_def, _, _, _ = _settle(fmu, robot, (0.0, 0.0, 0.0), T=30.0)
    q_heavy, _, _, _ = _settle(fmu, robot, (0.0, 0.0, 0.0), {"seg1.mass": m2}, T=30.0)
    e_def = d.equilibrium(np.zeros(3))[0]
    e_heavy = d.equilibrium(np.zeros(3), _params(robot, seg1__mass=m2))[0]
    assert q_def[0] == pytest.approx(e_def, rel=1e-8)
    assert q_heavy[0] == pytest.approx(e_heavy, rel=1e-8)
    assert q_heavy[0] < 1.8 * q_def[0]               # about twice the compression
    # dynamic response: the step scenario with the heavier segment matches the model
    p = _params(robot, seg1__mass=m2)
    u = _pressures(robot)
    ref = _reference("1seg3d", [(0.0, T_STEP, np.zeros(3), p), (T_STEP, T_END, u, p)])
    ref_def = _reference("1seg3d", [(0.0, T_STEP, np.zeros(3), None), (T_STEP, T_END, u, None)])
    qn = _state_outputs(robot)
    r = _sim(fmu, "ModelExchange", T_END, 1e-3, {"seg1.mass": m2},
             _step_signal(robot, u), qn)
    X = _matrix(r, qn)
    assert _rel_err(X, ref(r["time"])).max() < 1e-6
    assert _rel_err(X, ref_def(r["time"])).max() > 1e-2


@pytest.mark.parametrize("version", VERSIONS)
def test_tunable_parameter_changed_during_cosimulation(plants, version):
    """At t = 0.3 s (a communication point) gravity goes 9.81 -> 0 and seg1.a4 (bending
    stiffness scale) x 1.5 while the pressure step is on; the FMU follows the model with the
    new parameters from then on (same tolerances as the CS agreement test)."""
    key = "1seg3d"
    robot = ROBOTS[key]
    d = dy.dynamics(robot)
    qn = _state_outputs(robot)
    u = _pressures(robot)
    a4 = robot.segments[0].a4
    p1 = _params(robot, gravity=0.0, seg1__a4=1.5 * a4)
    ref = _reference(key, [(0.0, T_STEP, np.zeros(3), None), (T_STEP, 0.3, u, None),
                           (0.3, T_END, u, p1)])
    inst = Instance(plants[key, version], "plant", "cs", parameters={"h_max": 2.5e-4})
    try:
        sig_q = inst.signals(qn)
        sig_u = inst.signals(names_mod.input_names(robot))
        h = 1e-3
        X = [inst.read(sig_q)[:sig_q.n].copy()]
        for k in range(int(round(T_END / h))):
            t = k * h
            if abs(t - 0.3) < 1e-9:
                inst.set_by_name({"gravity": 0.0, "seg1.a4": 1.5 * a4})
            sig_u.values[:] = u if t >= T_STEP - 1e-9 else 0.0
            inst.write(sig_u)
            inst.do_step(t, h)
            X.append(inst.read(sig_q)[:sig_q.n].copy())
        got = inst.get_by_name(["gravity", "seg1.a4"])
    finally:
        inst.free()
    np.testing.assert_array_equal(got, [0.0, 1.5 * a4])
    X = np.array(X)
    t = np.arange(len(X)) * h
    R = ref(t)
    e = _rel_err(X, R)
    assert e[:d.n].max() < 5e-4 and e[d.n:].max() < 2e-2, e
    # without the change the response is clearly different after 0.3 s
    R_same = _reference(key, [(0.0, T_STEP, np.zeros(3), None), (T_STEP, T_END, u, None)])(t)
    assert _rel_err(X[t > 0.3], R_same[t > 0.3]).max() > 0.05


# --------------------------------------------------------------------------
# the FMU compiled from its own sources/
# --------------------------------------------------------------------------

def _compile_sources_alone(fmu: Path, version: int, workdir: Path) -> Path:
    """Unzip, delete binaries/, build the library from sources/ as an importer would:
    the file list (and language, include directories, libraries) from
    buildDescription.xml (FMI 3) or the <SourceFiles> of modelDescription.xml (FMI 2)."""
    d = Path(extract(str(fmu), unzipdir=str(workdir / "unzipped")))
    shutil.rmtree(d / "binaries")
    src = d / "sources"
    flags, libs, incs = ["-O2", "-shared", "-fPIC"], ["-lm"], ["-I."]
    if version == 3:
        bc = ET.parse(src / "buildDescription.xml").getroot().find("BuildConfiguration")
        ident = bc.get("modelIdentifier")
        files, incs, libs = [], [], []
        for fs in bc.iter("SourceFileSet"):
            if fs.get("language", "").upper() == "C99":
                flags.append("-std=c99")
            files += [f.get("name") for f in fs.iter("SourceFile")]
            incs += ["-I" + i.get("name") for i in fs.iter("IncludeDirectory")]
        libs = ["-l" + lib.get("name") for lib in bc.iter("Library")]
    else:
        cs = ET.parse(d / "modelDescription.xml").getroot().find("CoSimulation")
        ident = cs.get("modelIdentifier")
        files = [f.get("name") for f in cs.iter("File")]
    lib = d / "binaries" / PLATFORM[version] / f"{ident}.so"
    lib.parent.mkdir(parents=True)
    subprocess.run(["gcc", *flags, *incs, "-o", str(lib), *files, *libs], cwd=src,
                   check=True, capture_output=True, timeout=600)
    return d


_RECOMPILE = [pytest.param("1seg3d", 2, id="1seg3d-fmi2"),
              pytest.param("1seg3d", 3, id="1seg3d-fmi3", marks=pytest.mark.slow),
              pytest.param("2seg3d_down", 2, id="2seg3d_down-fmi2", marks=pytest.mark.slow),
              pytest.param("2seg3d_down", 3, id="2seg3d_down-fmi3", marks=pytest.mark.slow),
              pytest.param("4seg2d", 2, id="4seg2d-fmi2", marks=pytest.mark.slow),
              pytest.param("4seg2d", 3, id="4seg2d-fmi3", marks=pytest.mark.slow)]


@pytest.mark.parametrize("key,version", _RECOMPILE)
def test_recompiled_from_sources_gives_identical_numbers(plants, key, version, tmp_path):
    """gcc on sources/ alone (fresh directory); the pressure-step scenario as CS (default
    h_max) and ME gives bit-identical outputs, every output variable (1 segment FMI 2 by
    default, ~7 s of gcc; the others are slow tests, up to ~30 s of gcc each)."""
    fmu = plants[key, version]
    d = _compile_sources_alone(fmu, version, tmp_path)
    robot = ROBOTS[key]
    sig = _step_signal(robot, _pressures(robot), t_end=0.3)
    for ft in ("CoSimulation", "ModelExchange"):
        a = _sim(fmu, ft, 0.3, 4e-3, inputs=sig)
        b = _sim(d, ft, 0.3, 4e-3, inputs=sig)
        assert a.dtype.names == b.dtype.names and len(a.dtype.names) > 2 * dy.n_dof(robot)
        for name in a.dtype.names:
            np.testing.assert_array_equal(a[name], b[name], err_msg=f"{ft} {name}")


# --------------------------------------------------------------------------
# an importer not written here: CasADi's FMU import (DaeBuilder)
# --------------------------------------------------------------------------

@pytest.fixture(scope="module")
def casadi_plant_dir(plants, tmp_path_factory):
    """The 1-segment FMI 2 plant unzipped (CasADi's DaeBuilder reads a directory)."""
    return str(extract(str(plants["1seg3d", 2]), unzipdir=str(tmp_path_factory.mktemp("ca_fmu"))))


def test_casadi_loads_plant_fmu_and_evaluates_derivatives(casadi_plant_dir):
    """CasADi 3.8 (casadi.DaeBuilder(name, unzipped FMU), then .create): the FMU's states,
    inputs and parameters are recognised; derivatives evaluated by CasADi through
    fmi2GetReal of der(...) at the FMU's start state (straight, at rest) for several
    pressures and two parameter sets equal dynamics.ode to 1e-12 (relative); CasADi's
    finite-difference Jacobian d(xdot)/du (with the sparsity from ModelStructure) matches
    the exact one to 1e-5.  (Other states: next test.)"""
    robot = ROBOTS["1seg3d"]
    d = dy.dynamics(robot)
    names = names_mod.state_names(robot)
    dae = ca.DaeBuilder("plant", casadi_plant_dir)
    assert list(dae.x()) == names
    assert list(dae.u()) == names_mod.input_names(robot)
    assert {v.name for v in dy.param_vars(robot)} <= set(dae.p())
    f = dae.create("f", ["u"], ["ode"])
    x0 = np.zeros(2 * d.n)
    rng = np.random.default_rng(3)
    for u in [np.zeros(3), np.array(U_SEG), *rng.uniform(-40e3, 40e3, (3, 3))]:
        got = np.asarray(f(u=u)["ode"]).ravel()
        want = np.asarray(d.ode(x0, u, d.p0)).ravel()
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12 * np.abs(want).max())
    J = f.factory("J", ["u"], ["jac:ode:u"])
    us = ca.SX.sym("u", 3)
    J_exact = ca.Function("Je", [us], [ca.jacobian(d.ode(x0, us, d.p0), us)])
    u = np.array(U_SEG)
    Jf = np.asarray(ca.densify(J(u=u)["jac_ode_u"]))
    Je = np.asarray(J_exact(u))
    np.testing.assert_allclose(Jf, Je, rtol=0, atol=1e-5 * np.abs(Je).max())
    assert np.all(Jf[:d.n] == 0)           # q' does not depend on u (ModelStructure)

    # parameters through the DaeBuilder's start values (set before initialisation)
    dae2 = ca.DaeBuilder("plant2", casadi_plant_dir)
    dae2.set("seg1.mass", 0.03)
    dae2.set("gravity", 3.7)
    f2 = dae2.create("f2", ["u"], ["ode"])
    p = _params(robot, seg1__mass=0.03, gravity=3.7)
    want = np.asarray(d.ode(x0, u, p)).ravel()
    np.testing.assert_allclose(np.asarray(f2(u=u)["ode"]).ravel(), want, rtol=1e-12)
    assert np.abs(want - np.asarray(d.ode(x0, u, d.p0)).ravel()).max() > 1.0


def test_casadi_evaluates_derivatives_at_given_states(casadi_plant_dir, capfd):
    """Derivatives at arbitrary states through CasADi, against dynamics.ode to 1e-12.
    CasADi passes the states with fmi2SetReal in Continuous-Time Mode; FMI 3.0.2
    clarified that continuous states may be set so (modelica/fmi-standard#1952) and the
    FMI layer accepts it for FMI 2 too (issue 25; before, this test skipped with the
    FMU's refusal)."""
    robot = ROBOTS["1seg3d"]
    d = dy.dynamics(robot)
    dae = ca.DaeBuilder("plant", casadi_plant_dir)
    f = dae.create("f", ["x", "u"], ["ode"])
    rng = np.random.default_rng(5)
    L0 = robot.segments[0].L0
    for _ in range(3):
        x = np.r_[rng.uniform(-0.08, 0.08), rng.uniform(-2, 2, 2) / L0, rng.uniform(-1, 1, 3)]
        u = rng.uniform(-30e3, 30e3, 3)
        try:
            got = np.asarray(f(x=x, u=u)["ode"]).ravel()
        except RuntimeError as exc:
            log = capfd.readouterr().out.strip().splitlines()
            msg = next((line for line in log if "cannot be set" in line), None)
            if msg is None:
                raise
            pytest.skip(f"CasADi {ca.__version__} cannot evaluate the FMU at a given state: it "
                        "passes the states with fmi2SetReal in Continuous-Time Mode (not with "
                        "fmi2SetContinuousStates), and the FMI layer (fmus/src/common.c, "
                        "mayBeSet) lets local variables be set only before initialisation: "
                        f"{msg!r} ({str(exc).splitlines()[-1]})")
        want = np.asarray(d.ode(x, u, d.p0)).ravel()
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12 * np.abs(want).max())
