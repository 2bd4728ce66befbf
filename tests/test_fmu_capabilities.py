"""What an importer computing *with* the FMUs needs (issue 25): the sections plant through
``build-fmus`` and ``export-ssp``, valid unit strings, SSP ``Units``, FMU state
get/set/serialize, directional derivatives and typed (integer/boolean) variables.

Each test checks the FMUs against an independent truth: the FMU's own trajectory
(state restore), CasADi's Jacobian and finite differences (derivatives), the
Modelica unit grammar, the SSP schema and the variables' references.
"""

from __future__ import annotations

import re
import xml.etree.ElementTree as ET
import zipfile
from pathlib import Path

import numpy as np
import pytest

from softpcc.cli import main
from softpcc.fmi import build
from softpcc.loop.fmus import fmus_for
from softpcc.scenario import load_scenario
from helpers import ROOT

E1 = ROOT / "scenarios" / "e1_circle.toml"
SECTIONS = 3


def _fmpy_logger(*args) -> None:
    """FMPy's logger for simulate_fmu: a module-level function, alive for the whole session
    (FMPy keeps the last one in a process-wide proxy; a freed lambda there crashes later)."""


def _md(fmu: Path) -> ET.Element:
    return ET.fromstring(zipfile.ZipFile(fmu).read("modelDescription.xml"))


# ---------------------------------------------------------------------------
# the sections plant through every command
# ---------------------------------------------------------------------------
def _sections_scenario(tmp_path: Path) -> Path:
    text = E1.read_text() + f'\n[plant]\nmodel = "sections"\nsections = {SECTIONS}\n'
    f = tmp_path / "e1_sections.toml"
    f.write_text(text)
    return f


def test_build_fmus_builds_the_sections_plant(tmp_path, capsys):
    """``[plant] model = "sections"`` gives the sections plant's FMU (it was silently the PCC one)."""
    sc = _sections_scenario(tmp_path)
    out = tmp_path / "fmus"
    assert main(["build-fmus", str(sc), "--out", str(out), "--fmi", "2"]) == 0
    plants = sorted(p.name for p in out.glob("softpcc_plant_*.fmu"))
    assert plants == [f"softpcc_plant_1seg3d_s{SECTIONS}_fmi2.fmu"]
    md = _md(out / plants[0])
    names = {v.get("name") for v in md.iter("ScalarVariable")}
    assert f"seg1.sec{SECTIONS}.eps" in names and "seg1.sec1.end.x" in names
    assert "stiff" in md.get("description")


def test_export_ssp_carries_the_sections_plant(tmp_path):
    """The SSP's plant.fmu is the sections plant, its parameters bound, and it runs."""
    from fmpy.ssp.ssd import read_ssd

    sc = load_scenario(_sections_scenario(tmp_path), overrides={"duration": 0.1})
    from softpcc.export.ssp import export_ssp

    path = export_ssp(sc, tmp_path / "s.ssp", fmu_dir=tmp_path / "f")
    z = zipfile.ZipFile(path)
    md = ET.fromstring(zipfile.ZipFile(__import__("io").BytesIO(
        z.read("resources/plant.fmu"))).read("modelDescription.xml"))
    assert md.get("modelName") == f"softpcc_plant_1seg3d_s{SECTIONS}_fmi2"
    read_ssd(str(path))                          # schema-valid
    ssd = ET.fromstring(z.read("SystemStructure.ssd"))
    plant = [c for c in ssd.iter() if c.tag.endswith("Component") and c.get("name") == "plant"]
    assert f"{SECTIONS} constant-strain sections" in plant[0].get("description")
    assert "seg1.L0" in z.read("resources/plant.ssv").decode()


# ---------------------------------------------------------------------------
# units: Modelica syntax, and every unit an SSP file references defined in it
# ---------------------------------------------------------------------------
_FACTOR = r"[A-Za-z]+(-?\d+)?"
_FACTORS = rf"{_FACTOR}(\.{_FACTOR})*"
_UNIT = re.compile(rf"(1|{_FACTORS})(/({_FACTOR}|\({_FACTORS}\)))?")


def modelica_unit_ok(u: str) -> bool:
    """Modelica 3.6 section 19.1's unit_expression (one '/', a factor or a parenthesised
    product after it), with the operand of a unit an identifier and an optional exponent."""
    return bool(_UNIT.fullmatch(u))


def test_unit_grammar_itself():
    good = ["1", "m", "1/s", "1/(m.s)", "1/(m.s2)", "m/s2", "J.m2.s", "J/rad2", "kg.m2", "Pa"]
    bad = ["1/m/s", "1/(m.s)/s", "m//s", "(m)", "m s", ""]
    assert all(modelica_unit_ok(u) for u in good)
    assert not any(modelica_unit_ok(u) for u in bad)


@pytest.fixture(scope="module")
def e1_fmus(tmp_path_factory):
    from softpcc.export.controller_fmu import build_scenario_controller_fmu

    out = tmp_path_factory.mktemp("cap")
    sc = load_scenario(E1, overrides={"duration": 0.5})
    fmus = {v: dict(fmus_for(sc.robot(), out, v)) for v in (2, 3)}
    for v in (2, 3):
        fmus[v]["controller"] = build_scenario_controller_fmu(sc, out, v, estimator=True)
    return fmus


@pytest.mark.parametrize("version", (2, 3))
def test_every_unit_is_valid_and_unique(e1_fmus, version):
    """Unit names follow Modelica's syntax, and no two names define the same unit
    (``1/m/s`` and ``1/(m.s)`` both appeared in the plant FMU)."""
    for fmu in e1_fmus[version].values():
        md = _md(fmu)
        units = {u.get("name"): tuple(sorted(u.find("BaseUnit").attrib.items()))
                 for u in md.iter("Unit")}
        assert units, fmu.name
        bad = [u for u in units if not modelica_unit_ok(u)]
        assert not bad, f"{fmu.name}: invalid unit names {bad}"
        by_def: dict = {}
        for name, d in units.items():
            by_def.setdefault(d, []).append(name)
        # a unit and its display alias (Hz and 1/s) may share base units; a duplicate
        # spelling of one unit may not
        dup = [names for names in by_def.values()
               if len({re.sub(r"[().]", "", n) for n in names}) < len(names)]
        assert not dup, f"{fmu.name}: one unit under several names {dup}"


def test_ssp_defines_the_units_it_references(tmp_path):
    """The SSD's ``Units`` holds every unit a connector names, each .ssv's every unit
    a parameter names, and nothing else (SSP 1.0: units must be defined in the file)."""
    from softpcc.export.ssp import export_ssp

    sc = load_scenario(E1, overrides={"duration": 0.1})
    z = zipfile.ZipFile(export_ssp(sc, tmp_path / "e1.ssp", fmu_dir=tmp_path / "f"))
    ns = {"ssd": "http://ssp-standard.org/SSP1/SystemStructureDescription",
          "ssc": "http://ssp-standard.org/SSP1/SystemStructureCommon",
          "ssv": "http://ssp-standard.org/SSP1/SystemStructureParameterValues"}
    ssd = ET.fromstring(z.read("SystemStructure.ssd"))
    defined = {u.get("name") for u in ssd.findall("ssd:Units/ssc:Unit", ns)}
    used = {r.get("unit") for r in ssd.iter(f"{{{ns['ssc']}}}Real") if r.get("unit")}
    assert used and defined == used
    for name in z.namelist():
        if name.endswith(".ssv"):
            ssv = ET.fromstring(z.read(name))
            d = {u.get("name") for u in ssv.findall("ssv:Units/ssc:Unit", ns)}
            u = {r.get("unit") for r in ssv.iter(f"{{{ns['ssv']}}}Real") if r.get("unit")}
            assert d == u, name


# ---------------------------------------------------------------------------
# FMU state: restoring a saved state and stepping reproduces the trajectory bit for bit
# ---------------------------------------------------------------------------
H, N_STEPS, K_SAVE = 4e-3, 40, 15


def _inputs(md, k: int) -> dict:
    """Deterministic, changing inputs at step k (a rotation for the IMU's tip.R)."""
    vals = {}
    a = 0.1 * k
    R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    for i, v in enumerate(x for x in md.modelVariables if x.causality == "input"):
        if v.name.startswith("tip.R"):
            vals[v.name] = float(R[int(v.name[-2]) - 1, int(v.name[-1]) - 1])
        elif v.type == "Boolean":       # a visibility flag: seen, and now and then lost
            vals[v.name] = bool(np.sin(0.37 * k + i) > -0.5)
        else:
            amp = {"Pa": 2e4, "m": 0.03, "rad/s": 0.5}.get(v.unit, 0.1)
            vals[v.name] = amp * np.sin(0.37 * k + i) + (0.06 if v.name.endswith(".z") else 0)
    return vals


class _Run:
    """An FMPy co-simulation or model-exchange instance of one FMU, stepped with _inputs."""

    def __init__(self, fmu: Path, version: int, me: bool, start: dict | None = None):
        from fmpy import extract, read_model_description
        from fmpy.fmi2 import FMU2Model, FMU2Slave
        from fmpy.fmi3 import FMU3Model, FMU3Slave

        self.md = md = read_model_description(str(fmu))
        self.version, self.me = version, me
        cls = {(2, 0): FMU2Slave, (2, 1): FMU2Model, (3, 0): FMU3Slave, (3, 1): FMU3Model}
        ident = (md.modelExchange if me else md.coSimulation).modelIdentifier
        self.f = cls[version, int(me)](guid=md.guid, unzipDirectory=extract(str(fmu)),
                                       modelIdentifier=ident, instanceName="state")
        # a logger of our own: FMPy's default one goes through a process-wide proxy that
        # another test may have pointed at a callback since freed (a segfault on the
        # first message, seen in the full suite)
        from toy_model import LogRecorder

        self.log = LogRecorder()
        if version == 2:
            self.f.instantiate(callbacks=self.log.fmi2_callbacks())
        else:
            self.f.instantiate(logMessage=self.log.fmi3_logger())
        self.vr = {v.name: v.valueReference for v in md.modelVariables}
        self.reals = [v.valueReference for v in md.modelVariables
                      if v.type in ("Real", "Float64") and v.causality in ("output", "local")]
        if start:  # values set before initialisation (parameters, initial states)
            self._set(start)
        if version == 2:
            self.f.setupExperiment(startTime=0.0)
            self.f.enterInitializationMode()
        else:
            self.f.enterInitializationMode(startTime=0.0)
        self.f.exitInitializationMode()
        self.nx = md.numberOfContinuousStates if me else 0
        if me:
            self._events()

    def _set(self, vals):
        flags = {k: v for k, v in vals.items() if isinstance(v, bool)}
        reals = {k: v for k, v in vals.items() if k not in flags}
        vrs = [self.vr[k] for k in reals]
        (self.f.setReal if self.version == 2 else self.f.setFloat64)(vrs, list(reals.values()))
        if flags:
            self.f.setBoolean([self.vr[k] for k in flags], list(flags.values()))

    def _get(self):
        return np.array((self.f.getReal if self.version == 2 else self.f.getFloat64)(self.reals))

    def _events(self):
        # event iteration, then continuous-time mode; returns the next time event
        update = self.f.newDiscreteStates if self.version == 2 else self.f.updateDiscreteStates
        r = update()
        while r[0]:
            r = update()
        self.next = r[5] if r[4] else np.inf
        self.f.enterContinuousTimeMode()

    def step(self, k: int) -> np.ndarray:
        self._set(_inputs(self.md, k))
        t = k * H
        if not self.me:
            self.f.doStep(t, H)
            return self._get()
        from ctypes import c_double
        # explicit Euler sub-steps of model exchange, stopping at time events
        x, dx = (c_double * self.nx)(), (c_double * self.nx)()
        t_end = t + H
        while t < t_end - 1e-12:
            h = min(t_end, self.next, t + 5e-4) - t     # explicit Euler: PCC needs < 3 ms
            self.f.getContinuousStates(x, self.nx)
            (self.f.getDerivatives if self.version == 2 else
             self.f.getContinuousStateDerivatives)(dx, self.nx)
            for i in range(self.nx):
                x[i] += h * dx[i]
            t += h
            self.f.setTime(t)
            self.f.setContinuousStates(x, self.nx)
            if t >= self.next - 1e-12:
                self.f.enterEventMode()
                self._events()
        return self._get()

    def get_state(self):
        # the importer's own state (its next time event) goes with the FMU's
        return self.f.getFMUState(), getattr(self, "next", None)

    def set_state(self, s):
        self.f.setFMUState(s[0])
        self.next = s[1]

    def serialize(self, s) -> tuple:
        return bytes(self.f.serializeFMUState(s[0])), s[1]

    def deserialize(self, b: tuple):
        return self.f.deserializeFMUState(b[0]), b[1]


@pytest.mark.parametrize("version", (2, 3))
@pytest.mark.parametrize("kind,me", [("plant", False), ("plant", True), ("regulator", False),
                                     ("regulator", True), ("imu", False), ("camera", False),
                                     ("controller", False)])
def test_restored_state_reproduces_the_trajectory(e1_fmus, kind, me, version):
    """Steps after fmi*SetFMUState(saved) equal the first run's bit for bit, also in a
    second instance that deserialises the saved bytes (the regulator's delay line, the
    sensors' noise generators and latency queues are part of the state)."""
    run = _Run(e1_fmus[version][kind], version, me)
    for k in range(K_SAVE):
        run.step(k)
    saved = run.get_state()
    data = run.serialize(saved)
    first = np.array([run.step(k) for k in range(K_SAVE, N_STEPS)])
    assert np.ptp(first, axis=0).max() > 0, "nothing moved: the test would prove nothing"
    run.set_state(saved)
    again = np.array([run.step(k) for k in range(K_SAVE, N_STEPS)])
    np.testing.assert_array_equal(again, first)
    other = _Run(e1_fmus[version][kind], version, me)
    other.set_state(other.deserialize(data))
    np.testing.assert_array_equal(np.array([other.step(k) for k in range(K_SAVE, N_STEPS)]),
                                  first)


@pytest.mark.parametrize("version", (2, 3))
def test_plant_outputs_follow_parameters_and_restored_states(e1_fmus, version):
    """The plant skips recomputing its outputs when only its inputs changed (they depend
    on the states, parameters and time alone); a parameter set between steps, and a
    state restored from a snapshot taken with the outputs stale, still give the outputs
    of a fresh instance started at the same states with the same parameters (bit for
    bit).  Fails if the plant compares only the states, or keeps its remembered outputs
    over fmi*SetFMUState."""
    from softpcc.fmi.build import start_parameter_name

    fmu = e1_fmus[version]["plant"]
    run = _Run(fmu, version, False)
    md = run.md
    outs = [v.valueReference for v in md.modelVariables if v.causality == "output"]
    get = run.f.getReal if version == 2 else run.f.getFloat64
    states = [v for v in md.modelVariables if v.derivative is None
              and any(d.derivative is v for d in md.modelVariables)]
    for k in range(K_SAVE):
        run.step(k)
    L0 = get([run.vr["seg1.L0"]])[0]
    run._set(_inputs(md, K_SAVE))          # inputs alone: the outputs stand
    before = np.array(get(outs))
    run._set({"seg1.L0": 1.1 * L0})         # the outputs are stale until the next get
    stale = run.get_state()
    after = np.array(get(outs))
    run.set_state(stale)
    restored = np.array(get(outs))
    x = dict(zip([v.name for v in states], get([v.valueReference for v in states])))
    fresh = _Run(fmu, version, False, start={"seg1.L0": 1.1 * L0, **{
        start_parameter_name(n): val for n, val in x.items()}})
    truth = np.array((fresh.f.getReal if version == 2 else fresh.f.getFloat64)(outs))
    assert np.abs(truth - before).max() > 1e-3, "L0 moves nothing: the test proves nothing"
    np.testing.assert_array_equal(after, truth)
    np.testing.assert_array_equal(restored, truth)


@pytest.mark.parametrize("version", (2, 3))
def test_foreign_state_is_refused(e1_fmus, version):
    """A state serialised by another FMU (or cut short) is refused, never restored."""
    from fmpy.fmi1 import FMICallException

    plant, reg = (_Run(e1_fmus[version][k], version, False) for k in ("plant", "regulator"))
    data, _ = plant.serialize(plant.get_state())
    with pytest.raises(FMICallException):
        reg.deserialize((data, None))
    with pytest.raises(FMICallException):
        plant.set_state(plant.deserialize((data[:-3], None)))


# ---------------------------------------------------------------------------
# directional derivatives: CasADi's Jacobian to 1e-12, the FMU's own differences to 1e-6
# ---------------------------------------------------------------------------
X_TEST = np.array([0.01, 2.0, -1.0, 0.1, 0.5, -0.3])
U_TEST = np.array([1e4, -5e3, 2e4])


def _casadi_jacobian(robot, x, u, p):
    """d(der(x), y) / d(x, u, p) of softpcc's CasADi model (the FMU's source), evaluated."""
    import casadi as ca

    from softpcc.model.plant import plant_model

    m = plant_model(robot)
    nx, nu = len(m.states), len(m.inputs)
    z = ca.MX.sym("z", nx + nu + len(m.parameters))
    a = (z[:nx], z[nx:nx + nu], z[nx + nu:])
    a += (0.0,) if m.time_input else ()  # the disturbances (off) at t = 0
    e = ca.vertcat(m.ode(*a), m.output(*a))
    # the model's own parameters after the robot's (the disturbance schedule, off)
    p = np.r_[p, [v.start for v in m.parameters[len(p):]]]
    return m, np.array(ca.Function("jac_plant", [z], [ca.jacobian(e, z)])(np.r_[x, u, p]))


def _fmu_point(run: "_Run", m, x, u):
    """Put the FMU at (x, u): the states by fmi*SetContinuousStates (ME) or, in
    co-simulation, left where initialisation put them (returned)."""
    from ctypes import c_double

    run._set({v.name: float(val) for v, val in zip(m.inputs, u)})
    if run.me:
        run.f.setContinuousStates((c_double * len(x))(*x), len(x))
        return np.asarray(x, float)
    return np.array((run.f.getReal if run.version == 2 else run.f.getFloat64)(
        [run.vr[v.name] for v in m.states]))


@pytest.mark.parametrize("version", (2, 3))
@pytest.mark.parametrize("me", (True, False), ids=("me", "cs"))
def test_directional_derivatives_are_casadis_jacobian(e1_fmus, version, me):
    """The plant FMU's fmi*GetDirectionalDerivative, column by column, equals CasADi's
    Jacobian of the model's ODE and outputs to 1e-12 (relative to each row's largest
    entry) and the FMU's own central differences to 1e-6; FMI 3's adjoint derivative
    is the transposed product.  Knowns: states, inputs, parameters; unknowns: der(x), y."""
    from softpcc.model import dynamics as dy

    robot = load_scenario(E1).robot()
    p0 = dy.dynamics(robot).p0
    run = _Run(e1_fmus[version]["plant"], version, me)
    m, _ = _casadi_jacobian(robot, X_TEST, U_TEST, p0)
    x = _fmu_point(run, m, X_TEST, U_TEST)
    _, J_ca = _casadi_jacobian(robot, x, U_TEST, p0)
    knowns = [run.vr[v.name] for v in (*m.states, *m.inputs, *m.parameters)]
    unknowns = [run.vr[f"der({v.name})"] for v in m.states] + [run.vr[v.name] for v in m.outputs]
    dd = run.f.getDirectionalDerivative
    J = np.array([dd(unknowns, knowns, list(e)) for e in np.eye(len(knowns))]).T
    scale = np.abs(J_ca).max(axis=1, keepdims=True)
    scale[scale == 0] = 1.0
    assert np.abs(J_ca).max() > 1e3                # a Jacobian worth the name
    assert (np.abs(J - J_ca) / scale).max() <= 1e-12
    # the FMU's own central differences, for the knowns an importer may set here
    # CS: states are not settable; the disturbance schedule's parameters are fixed
    n_robot = len(m.states) + len(m.inputs) + len(p0)
    settable = [j for j, k in enumerate(knowns)
                if (j >= len(m.states) or run.me) and j < n_robot]
    z0 = np.r_[x, U_TEST, p0, [v.start for v in m.parameters[len(p0):]]]  # disturbances off
    names = [v.name for v in (*m.states, *m.inputs, *m.parameters)]
    J_fd = np.zeros((len(unknowns), len(settable)))
    get = run.f.getReal if version == 2 else run.f.getFloat64
    for c, j in enumerate(settable):
        h = 1e-6 * max(abs(z0[j]), 1e-2 if names[j].endswith(("eps", "eps_dot")) else 1.0)
        vals = []
        for s in (1, -1):
            z = z0.copy()
            z[j] += s * h
            _fmu_point(run, m, z[:len(x)], z[len(x):len(x) + len(U_TEST)]) if run.me else \
                run._set({v.name: float(val) for v, val in zip(m.inputs, z[len(x):len(x) + 3])})
            if j >= len(x) + len(U_TEST):
                run._set({names[j]: float(z[j])})
            vals.append(np.array(get(unknowns)))
        run._set({names[j]: float(z0[j])}) if j >= len(x) else None
        _fmu_point(run, m, z0[:len(x)], U_TEST)
        J_fd[:, c] = (vals[0] - vals[1]) / (2 * h)
    err = np.abs(J[:, settable] - J_fd) / scale
    assert err.max() <= 1e-6, f"largest relative difference {err.max():.2e}"
    if version == 3:
        rng = np.random.default_rng(3)
        w = rng.standard_normal(len(unknowns))
        adj = np.array(run.f.getAdjointDerivative(unknowns, knowns, list(w), len(knowns)))
        np.testing.assert_allclose(adj, J.T @ w, rtol=1e-12,
                                   atol=1e-12 * np.abs(J.T @ w).max())


@pytest.mark.parametrize("version", (2, 3))
def test_derivatives_are_declared(e1_fmus, version):
    """The plant declares its directional (and, FMI 3, adjoint) derivatives, both
    interfaces; so do the components (tests/test_component_derivatives.py checks theirs)."""
    md = _md(e1_fmus[version]["plant"])
    attr = "providesDirectionalDerivative" if version == 2 else "providesDirectionalDerivatives"
    for kind in ("ModelExchange", "CoSimulation"):
        el = md.find(kind)
        assert el.get(attr) == "true"
        assert el.get("canGetAndSetFMUstate" if version == 2 else "canGetAndSetFMUState") == "true"
        if version == 3:
            assert el.get("providesAdjointDerivatives") == "true"
    assert _md(e1_fmus[version]["regulator"]).find("CoSimulation").get(attr) == "true"


def test_unknown_derivative_variable_is_refused(e1_fmus):
    """A known that is not a state, input or parameter is refused with the FMI 2 name."""
    from fmpy.fmi1 import FMICallException

    run = _Run(e1_fmus[2]["plant"], 2, True)
    with pytest.raises(FMICallException):
        run.f.getDirectionalDerivative([run.vr["tip.x"]], [run.vr["tip.y"]], [1.0])


# ---------------------------------------------------------------------------
# CasADi as an importer that optimises
# ---------------------------------------------------------------------------
def test_casadi_solves_a_point_to_point_move(e1_fmus, tmp_path):
    """CasADi imports the plant FMU (DaeBuilder), finds the equilibrium under 20 kPa in
    bellow 1 by Newton on the FMU's derivatives, and IPOPT moves the robot there in
    0.3 s with the FMU's exact derivatives.  Checked independently: the FMU's
    derivatives vanish at the goal (FMPy), and the FMU's own co-simulation, driven by
    the optimal inputs, arrives there."""
    from softpcc.fmi.optimal_control import point_to_point, unzipped

    fmu = e1_fmus[2]["plant"]
    u_goal = np.array([2e4, 0.0, 0.0])
    r = point_to_point(unzipped(fmu, tmp_path), np.zeros(6), u_goal, horizon=0.3,
                       intervals=30, exact=True, count=True)
    assert r["success"] and r["defect"] < 1e-6
    assert r["derivative_calls"] > 0                    # the FMU's derivatives were used
    assert abs(r["x_goal"][1]) > 1.0                    # a real bend (kx [1/m])
    run = _Run(fmu, 2, True)
    from softpcc.model.plant import plant_model

    m = plant_model(load_scenario(E1).robot())
    _fmu_point(run, m, r["x_goal"], u_goal)
    from ctypes import c_double
    dx = (c_double * 6)()
    run.f.getDerivatives(dx, 6)
    assert np.abs(np.array(dx[:])).max() < 1e-6
    # the co-simulation (implicit midpoint, 1 ms steps) under the optimal inputs,
    # linearly interpolated, ends at the goal; the collocation's own error is O(h^2)
    cs = _Run(fmu, 2, False)
    t_nodes = np.linspace(0.0, 0.3, 31)
    h = 1e-3
    for k in range(300):
        t = (k + 0.5) * h
        u = [np.interp(t, t_nodes, r["u"][:, i]) for i in range(3)]
        cs._set({v.name: float(val) for v, val in zip(m.inputs, u)})
        cs.f.doStep(k * h, h)
    x_end = np.array(cs.f.getReal([cs.vr[v.name] for v in m.states]))
    scale = np.abs(r["x_goal"]).max()
    assert np.abs(x_end[:3] - r["x_goal"][:3]).max() < 0.02 * scale


def test_fmi2_log_names_fmi2_functions_and_states(e1_fmus):
    """An FMI 2 FMU's messages name the FMI 2 function and the state by name (they said
    'setFloat64 ... in the current state (8)')."""
    from fmpy.fmi1 import FMICallException

    from toy_model import LogRecorder
    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Model

    fmu = e1_fmus[2]["plant"]
    md = read_model_description(str(fmu))
    log = LogRecorder()
    f = FMU2Model(guid=md.guid, unzipDirectory=extract(str(fmu)),
                  modelIdentifier=md.modelExchange.modelIdentifier, instanceName="log")
    f.instantiate(callbacks=log.fmi2_callbacks())
    f.setupExperiment(startTime=0.0)
    f.enterInitializationMode()
    f.exitInitializationMode()
    f.newDiscreteStates()
    f.enterContinuousTimeMode()
    vr = {v.name: v.valueReference for v in md.modelVariables}
    with pytest.raises(FMICallException):
        f.setReal([vr["tip.x"]], [1.0])
    msg = log.errors()[-1]
    assert "fmi2SetReal" in msg and "Continuous-Time Mode" in msg and "Float64" not in msg
    with pytest.raises(FMICallException):
        f.doStep(0.0, 0.1) if hasattr(f, "doStep") else f.enterInitializationMode()
    assert "fmi2EnterInitializationMode: not allowed in Continuous-Time Mode" in log.errors()[-1]


# ---------------------------------------------------------------------------
# types and metadata
# ---------------------------------------------------------------------------
TYPED = {"plant": {"n_states": "Integer"},
         "regulator": {"n_channels": "Integer", "order": "Integer"},
         "imu": {"seed": "Integer", "omega_frame": "Enumeration"},
         "camera": {"n_markers": "Integer", "seed": "Integer", "fov_type": "Enumeration",
                    "cam.seg1.visible": "Boolean"},
         "controller": {"cam.seg1.visible": "Boolean"}}


@pytest.mark.parametrize("version", (2, 3))
def test_whole_quantities_have_whole_types(e1_fmus, version):
    """Counts, orders, seeds and choices are Integer (FMI 3: Int32, and its choices
    Enumerations; FMI 2 writes those as Integer, as libcosim ignores FMI 2 enumerations),
    not Real."""
    from fmpy import read_model_description

    as_type = {2: {"Integer": "Integer", "Enumeration": "Integer", "Boolean": "Boolean"},
               3: {"Integer": "Int32", "Enumeration": "Enumeration",
                   "Boolean": "Boolean"}}[version]
    for kind, want in TYPED.items():
        md = read_model_description(str(e1_fmus[version][kind]))     # FMPy validates
        types = {v.name: v.type for v in md.modelVariables}
        for name, t in want.items():
            assert types[name] == as_type[t], (kind, name)
    md = read_model_description(str(e1_fmus[version]["camera"]))
    fov = next(v for v in md.modelVariables if v.name == "fov_type")
    if version == 3:
        assert [i.name for i in fov.declaredType.items] == ["box", "cone"]
    else:
        assert "0 box, 1 cone" in fov.description and (str(fov.min), str(fov.max)) == ("0", "1")


def _slave(fmu, version, name):
    """An FMPy co-simulation instance of ``fmu`` (instantiated) and its log."""
    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Slave
    from fmpy.fmi3 import FMU3Slave
    from toy_model import LogRecorder

    md = read_model_description(str(fmu))
    f = (FMU2Slave if version == 2 else FMU3Slave)(
        guid=md.guid, unzipDirectory=extract(str(fmu)),
        modelIdentifier=md.coSimulation.modelIdentifier, instanceName=name)
    log = LogRecorder()
    if version == 2:
        f.instantiate(callbacks=log.fmi2_callbacks())
    else:
        f.instantiate(logMessage=log.fmi3_logger())
    return f, {v.name: v for v in md.modelVariables}, log


@pytest.mark.parametrize("version", (2, 3))
def test_visibility_flags_are_booleans(e1_fmus, version):
    """The camera's ``cam.seg<i>.visible`` and the estimator controller's input of that
    name are Booleans (they were Reals): the FMUs refuse them through the Real getter and
    setter, FMPy's simulation records the camera's as booleans (true: E1's marker is in
    view), and the controller takes one set with the Boolean setter."""
    from fmpy import simulate_fmu
    from fmpy.fmi1 import FMICallException

    get_real = "getReal" if version == 2 else "getFloat64"
    set_real = "setReal" if version == 2 else "setFloat64"
    cam, cv, clog = _slave(e1_fmus[version]["camera"], version, "cam")
    vis = cv["cam.seg1.visible"]
    assert (vis.causality, vis.variability, vis.type) == ("output", "discrete", "Boolean")
    if version == 2:
        cam.setupExperiment(startTime=0.0)
        cam.enterInitializationMode()
    else:
        cam.enterInitializationMode(startTime=0.0)
    cam.exitInitializationMode()
    cam.doStep(0.0, 0.1)
    with pytest.raises(FMICallException):
        getattr(cam, get_real)([vis.valueReference])
    assert "is of type Boolean" in clog.errors()[-1]
    assert cam.getBoolean([vis.valueReference]) == [True]    # FMI 2: fmi2Boolean 1
    cam.freeInstance()
    res = simulate_fmu(str(e1_fmus[version]["camera"]), stop_time=0.2,
                       output=["cam.seg1.visible", "cam.seg1.end.z"])
    assert res["cam.seg1.visible"].dtype == np.bool_ and res["cam.seg1.visible"].all()
    ctl, kv, _ = _slave(e1_fmus[version]["controller"], version, "ctl")
    cin = kv["cam.seg1.visible"]
    assert (cin.causality, cin.variability, cin.type, str(cin.start).lower()) == (
        "input", "discrete", "Boolean", "true")
    with pytest.raises(FMICallException):
        getattr(ctl, set_real)([cin.valueReference], [0.0])
    ctl.setBoolean([cin.valueReference], [False])
    assert ctl.getBoolean([cin.valueReference]) == [False]
    ctl.freeInstance()


@pytest.mark.parametrize("version", (2, 3))
def test_seed_one_and_a_half_is_refused(e1_fmus, version):
    """``seed = 1.5`` is refused (it was accepted as a Real): by the FMU through the
    Real setter, and by softpcc's importer before it reaches the FMU."""
    from fmpy.fmi1 import FMICallException

    from softpcc.errors import SoftPCCError
    from softpcc.fmi.instance import Instance

    run = _Run.__new__(_Run)
    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Slave
    from fmpy.fmi3 import FMU3Slave

    fmu = e1_fmus[version]["imu"]
    md = read_model_description(str(fmu))
    f = (FMU2Slave if version == 2 else FMU3Slave)(
        guid=md.guid, unzipDirectory=extract(str(fmu)),
        modelIdentifier=md.coSimulation.modelIdentifier, instanceName="seed")
    from toy_model import LogRecorder

    log = LogRecorder()
    if version == 2:
        f.instantiate(callbacks=log.fmi2_callbacks())
    else:
        f.instantiate(logMessage=log.fmi3_logger())
    vr = {v.name: v.valueReference for v in md.modelVariables}
    with pytest.raises(FMICallException):
        (f.setReal if version == 2 else f.setFloat64)([vr["seed"]], [1.5])
    (f.setInteger if version == 2 else f.setInt32)([vr["seed"]], [7])
    assert (f.getInteger if version == 2 else f.getInt32)([vr["seed"]]) == [7]
    f.freeInstance()
    with pytest.raises(SoftPCCError, match="seed = 1.5"):
        Instance(fmu, "imu", "cs", {"seed": 1.5})
    inst = Instance(fmu, "imu", "cs", {"seed": 3, "omega_frame": 0})
    assert list(inst.get_by_name(["seed", "omega_frame"])) == [3.0, 0.0]
    inst.free()
    del run


@pytest.mark.parametrize("version", (2, 3))
def test_metadata_importers_read(e1_fmus, version):
    """version, author, license, a versioned generationTool; a DefaultExperiment with a
    tolerance and a stop time of its own per FMU (no 10.136000000000001); nominal on the
    states and pressures; mm, deg and kPa as display units."""
    from softpcc import __version__

    stops = set()
    for kind, fmu in e1_fmus[version].items():
        md = _md(fmu)
        assert md.get("version") == __version__ and md.get("license") == "MIT"
        assert md.get("author") and re.search(r"softpcc \d+\.\d+", md.get("generationTool"))
        de = md.find("DefaultExperiment")
        assert float(de.get("tolerance")) > 0 and float(de.get("stepSize")) > 0
        assert len(de.get("stopTime")) <= 12, de.get("stopTime")
        stops.add((kind, float(de.get("stopTime"))))
    assert len({s for _, s in stops}) >= 3, stops
    md = _md(e1_fmus[version]["plant"])
    tag = "ScalarVariable" if version == 2 else "Float64"
    nominal = {}
    for v in md.iter(tag):
        el = v.find("Real") if version == 2 else v
        if el is not None and el.get("nominal"):
            nominal[v.get("name")] = float(el.get("nominal"))
    assert nominal["seg1.eps"] == pytest.approx(0.01)
    assert nominal["seg1.kx"] > 1 and nominal["seg1.p1"] == pytest.approx(1e4)
    display = {u.get("name"): u.find("DisplayUnit").get("name")
               for u in md.iter("Unit") if u.find("DisplayUnit") is not None}
    assert display == {"m": "mm", "rad": "deg", "rad/s": "deg/s", "Pa": "kPa"}


def test_fmpy_validates_and_simulates_every_fmu(e1_fmus):
    """FMPy's validation of every modelDescription (both versions) finds nothing, and FMPy
    simulates each FMU from its DefaultExperiment (co-simulation)."""
    from fmpy import simulate_fmu
    from fmpy.validation import validate_fmu

    for version in (2, 3):
        for kind, fmu in e1_fmus[version].items():
            assert validate_fmu(str(fmu)) == [], (version, kind)
            res = simulate_fmu(str(fmu), fmi_type="CoSimulation", logger=_fmpy_logger)
            assert len(res) > 1 and np.isfinite(res["time"]).all()


def test_stiff_sections_plant_runs_in_a_stiff_me_solver(tmp_path):
    """The README's recommendation for the stiff sections plant: FMPy's CVODE (BDF) runs its
    model exchange and agrees with its own co-simulation (implicit midpoint, 4 ms); the
    stiffness stated in the description is the model's (fastest eigenvalue of d ode/dx)."""
    from fmpy import simulate_fmu

    from softpcc.model.robot import make_robot
    from softpcc.model.sections import fastest_eigenvalue, sections_plant_model

    model = sections_plant_model(make_robot(1), SECTIONS)
    lam = fastest_eigenvalue(model)
    assert lam < -1e5                                   # stiff: PCC's is -666 /s
    fmu = build.build_plant_fmu(model, tmp_path, 2)
    assert f"{lam:.2g}" in _md(fmu).get("description")
    u = np.array([(0.0, 2e4, 0.0, 0.0), (0.3, 2e4, 0.0, 0.0)],
                 dtype=[("time", float), ("seg1.p1", float), ("seg1.p2", float),
                        ("seg1.p3", float)])
    me = simulate_fmu(str(fmu), fmi_type="ModelExchange", stop_time=0.3, input=u,
                      output=["tip.x", "seg1.kx"], logger=_fmpy_logger)
    cs = simulate_fmu(str(fmu), fmi_type="CoSimulation", stop_time=0.3, input=u,
                      output_interval=4e-3, output=["tip.x", "seg1.kx"], logger=_fmpy_logger)
    assert abs(me["seg1.kx"][-1]) > 1.0
    assert me["tip.x"][-1] == pytest.approx(cs["tip.x"][-1], rel=1e-4)
    assert me["seg1.kx"][-1] == pytest.approx(cs["seg1.kx"][-1], rel=1e-4)
