"""Directional derivatives of the component FMUs (issue 25 item 1): regulator, IMU, camera
and controller, FMI 2 and 3, co-simulation and model exchange.

Each FMU's fmi*GetDirectionalDerivative (column by column, unit seeds) is checked against
two truths: central differences through the FMU itself (set a known, read the unknowns:
what the importer would see) to 1e-6, and, where the model is a function CasADi can
differentiate, CasADi's own Jacobian to 1e-12 -- of the regulator's lag written here from
its documented equations (``fmus/models/regulator/model.c``), of the controller's law
(:func:`softpcc.export.controller_fmu.controller_law`, the function the FMU's C is
generated from).  FMI 3's adjoint derivative is the transposed product.  The sensors
hold their samples: their derivatives after initialisation are 0, which the differences
confirm (a derivative through the Euler angles or the marker positions would fail it).
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
import zipfile
from ctypes import c_double

import numpy as np
import pytest

from helpers import ROOT
from softpcc.scenario import load_scenario
from test_fmu_capabilities import _Run, e1_fmus  # noqa: F401 (the fixture)

E1 = ROOT / "scenarios" / "e1_circle.toml"


class _Inst(_Run):
    """An FMPy instance with start values set before initialisation, left in
    initialisation mode (``init=False``) or, as :class:`_Run`, after it."""

    def __init__(self, fmu, version: int, me: bool, start: dict | None = None,
                 init: bool = True):
        from fmpy import extract, read_model_description
        from fmpy.fmi2 import FMU2Model, FMU2Slave
        from fmpy.fmi3 import FMU3Model, FMU3Slave
        from toy_model import LogRecorder

        self.md = md = read_model_description(str(fmu))
        self.version, self.me = version, me
        cls = {(2, 0): FMU2Slave, (2, 1): FMU2Model, (3, 0): FMU3Slave, (3, 1): FMU3Model}
        ident = (md.modelExchange if me else md.coSimulation).modelIdentifier
        self.f = cls[version, int(me)](guid=md.guid, unzipDirectory=extract(str(fmu)),
                                       modelIdentifier=ident, instanceName="dd")
        self.log = LogRecorder()
        if version == 2:
            self.f.instantiate(callbacks=self.log.fmi2_callbacks())
        else:
            self.f.instantiate(logMessage=self.log.fmi3_logger())
        self.vr = {v.name: v.valueReference for v in md.modelVariables}
        self.type = {v.name: v.type for v in md.modelVariables}
        self.reals = [v.valueReference for v in md.modelVariables
                      if v.type in ("Real", "Float64") and v.causality in ("output", "local")]
        for name, val in (start or {}).items():
            if self.type[name] in ("Real", "Float64"):
                self._set({name: float(val)})
            else:
                (self.f.setInteger if version == 2 else self.f.setInt32)(
                    [self.vr[name]], [int(val)])
        if version == 2:
            self.f.setupExperiment(startTime=0.0)
            self.f.enterInitializationMode()
        else:
            self.f.enterInitializationMode(startTime=0.0)
        self.nx = md.numberOfContinuousStates if me else 0
        if init:
            self.finish_init()

    def finish_init(self):
        self.f.exitInitializationMode()
        if self.me:
            self._events()

    def get(self, names):
        return np.array((self.f.getReal if self.version == 2 else self.f.getFloat64)(
            [self.vr[n] for n in names]))

    def jacobian(self, unknowns, knowns) -> np.ndarray:
        """fmi*GetDirectionalDerivative with unit seeds, one column per known."""
        u, k = [self.vr[n] for n in unknowns], [self.vr[n] for n in knowns]
        return np.array([self.f.getDirectionalDerivative(u, k, list(e))
                         for e in np.eye(len(k))]).reshape(len(k), len(u)).T

    def states(self):
        x = (c_double * self.nx)()
        self.f.getContinuousStates(x, self.nx)
        return np.array(x)

    def set_states(self, x):
        self.f.setContinuousStates((c_double * self.nx)(*x), self.nx)

    def differences(self, unknowns, knowns, scale) -> np.ndarray:
        """Fourth-order central differences (steps +-h, +-2h, h = 1e-6 scale(name)) of the
        unknowns w.r.t. the knowns, through the FMU: an input by fmi*Set*, a continuous
        state by fmi*SetContinuousStates (each restored after)."""
        state_names = [v.name for v in self.md.modelVariables
                       if v.valueReference in self._state_vrs()]
        J = np.zeros((len(unknowns), len(knowns)))
        for j, name in enumerate(knowns):
            h = 1e-6 * scale(name)
            vals = []
            if name in state_names:
                x0 = self.states()
                for s in (2, 1, -1, -2):
                    x = x0.copy()
                    x[state_names.index(name)] += s * h
                    self.set_states(x)
                    vals.append(self.get(unknowns))
                self.set_states(x0)
            else:
                v0 = float(self.get([name])[0])
                for s in (2, 1, -1, -2):
                    self._set({name: v0 + s * h})
                    vals.append(self.get(unknowns))
                self._set({name: v0})
            J[:, j] = (8 * (vals[1] - vals[2]) - (vals[0] - vals[3])) / (12 * h)
        return J

    def _state_vrs(self):
        if not self.me:
            return []
        return [d.variable.valueReference for d in self.md.derivatives]


def _check_adjoint(inst: _Inst, unknowns, knowns, J):
    if inst.version != 3:
        return
    w = np.random.default_rng(7).standard_normal(len(unknowns))
    adj = np.array(inst.f.getAdjointDerivative([inst.vr[n] for n in unknowns],
                                               [inst.vr[n] for n in knowns], list(w),
                                               len(knowns)))
    ref = J.T @ w
    np.testing.assert_allclose(adj, ref, rtol=1e-12, atol=1e-12 * max(np.abs(ref).max(), 1.0))


def _relative(A, B):
    scale = np.abs(B).max(axis=1, keepdims=True)
    scale[scale == 0] = 1.0
    return (np.abs(A - B) / scale).max()


# ---------------------------------------------------------------------------
# regulator: the lag's Jacobian w.r.t. its states; nothing through the delay line
# ---------------------------------------------------------------------------
def _lag_jacobian(order: int, tau: float, zeta: float) -> np.ndarray:
    """CasADi's Jacobian of one channel's (der(p), der(p_rate), p) w.r.t. (p, p_rate,
    p_cmd), from the regulator's documented equations with the set point r held."""
    import casadi as ca

    p, dp, cmd, r = (ca.SX.sym(n) for n in ("p", "dp", "cmd", "r"))
    if order == 1:
        f = ca.vertcat((r - p) / tau, -dp / tau, p)
    else:
        f = ca.vertcat(dp, (r - p) / tau ** 2 - 2 * zeta * dp / tau, p)
    J = ca.Function("J", [p, dp, cmd, r], [ca.jacobian(f, ca.vertcat(p, dp, cmd))])
    return np.array(J(1e4, 10.0, 2e4, 5e3))


@pytest.mark.parametrize("version", (2, 3))
@pytest.mark.parametrize("me,order", [(True, 1), (True, 2), (False, 1), (False, 2)],
                         ids=("me-1", "me-2", "cs-1", "cs-2"))
def test_regulator_derivatives_are_the_lags_jacobian(e1_fmus, version, me, order):
    """Mid-run (after 12 steps of changing commands): d(der(p), der(p_rate), p) /
    d(p, p_rate, p_cmd) of every channel equals CasADi's Jacobian of the lag (block
    diagonal, zero w.r.t. the command: it acts through the delay line, later) to 1e-12,
    and the FMU's own differences to 1e-6 (model exchange: states by
    fmi*SetContinuousStates; both interfaces: the commands)."""
    tau, zeta = 0.03, 0.4
    inst = _Inst(e1_fmus[version]["regulator"], version, me,
                 {"order": order, "tau": tau, "zeta": zeta})
    for k in range(12):
        inst.step(k)
    chans = [v.name for v in inst.md.modelVariables if v.causality == "output"]
    unknowns = [n for c in chans for n in (f"der({c})", f"der({c}_rate)", c)]
    knowns = [n for c in chans for n in (c, f"{c}_rate", f"{c}_cmd")]
    J = inst.jacobian(unknowns, knowns)
    J_ca = np.kron(np.eye(len(chans)), _lag_jacobian(order, tau, zeta))
    assert np.abs(J_ca).max() > 10                       # a Jacobian worth the name
    assert _relative(J, J_ca) <= 1e-12
    settable = [n for n in knowns if me or n.endswith("_cmd")]
    J_fd = inst.differences(unknowns, settable,
                            lambda n: 1.0 if n.endswith("_rate") else 1e4)
    cols = [knowns.index(n) for n in settable]
    assert _relative(J[:, cols], J_fd) <= 1e-6
    _check_adjoint(inst, unknowns, knowns, J)


def test_regulator_refuses_what_it_does_not_differentiate(e1_fmus):
    """Parameters as knowns, and any derivative before initialisation has filled the
    delay line, are refused (an error, with the reason in the log), never a wrong 0."""
    from fmpy.fmi1 import FMICallException

    inst = _Inst(e1_fmus[2]["regulator"], 2, True, init=False)
    with pytest.raises(FMICallException):
        inst.jacobian(["der(seg1.p1)"], ["seg1.p1"])
    assert "after initialisation" in inst.log.messages[-1][1]
    inst.finish_init()
    with pytest.raises(FMICallException):
        inst.jacobian(["der(seg1.p1)"], ["tau"])
    assert "tau" in inst.log.messages[-1][1]


# ---------------------------------------------------------------------------
# sensors: held samples
# ---------------------------------------------------------------------------
def _sensor_names(inst: _Inst):
    outs = [v.name for v in inst.md.modelVariables
            if v.causality == "output" and v.type in ("Real", "Float64")]
    ins = [v.name for v in inst.md.modelVariables if v.causality == "input"]
    return outs, ins


def _input_scale(name: str) -> float:
    return 0.1 if name.startswith("tip.R") else 1.0


@pytest.mark.parametrize("version", (2, 3))
@pytest.mark.parametrize("kind", ("imu", "camera"))
@pytest.mark.parametrize("me", (True, False), ids=("me", "cs"))
def test_sensor_derivatives_are_zero_through_the_hold(e1_fmus, version, kind, me):
    """After initialisation a sensor's outputs are samples taken earlier: their
    derivatives w.r.t. the current inputs are exactly 0, and so are the FMU's own
    differences (setting an input moves no output until the next sample)."""
    inst = _Inst(e1_fmus[version][kind], version, me)
    for k in range(7):
        inst.step(k)
    outs, ins = _sensor_names(inst)
    J = inst.jacobian(outs, ins)
    np.testing.assert_array_equal(J, 0.0)
    np.testing.assert_array_equal(inst.differences(outs, ins, _input_scale), 0.0)
    _check_adjoint(inst, outs, ins, J)


@pytest.mark.parametrize("version", (2, 3))
def test_camera_in_initialisation_measures_its_inputs(e1_fmus, version):
    """In initialisation the camera's measured positions are the markers' positions at t0:
    the identity, as the differences through the FMU show; the visibility flags are
    Booleans (no derivative: refused)."""
    from fmpy.fmi1 import FMICallException

    inst = _Inst(e1_fmus[version]["camera"], version, False, init=False)
    inst._set({n: v for n, v in zip(_sensor_names(inst)[1], (0.01, -0.02, 0.06))})
    outs, ins = _sensor_names(inst)
    meas = [n for n in outs if ".end." in n]
    J = inst.jacobian(outs, ins)
    expect = np.array([[1.0 if o.replace("cam.", "") == i else 0.0 for i in ins]
                       for o in outs])
    np.testing.assert_array_equal(J, expect)
    J_fd = inst.differences(meas, ins, lambda n: 1.0)
    np.testing.assert_allclose(J_fd, expect[:len(meas)], atol=1e-6)
    _check_adjoint(inst, outs, ins, J)
    with pytest.raises(FMICallException):
        inst.jacobian(["cam.seg1.visible"], ins[:1])
    assert "cam.seg1.visible" in inst.log.errors()[-1]


@pytest.mark.parametrize("version", (2, 3))
def test_imu_in_initialisation(e1_fmus, version):
    """In initialisation the IMU's outputs are its quantised sample at t0: derivative 0
    (the differences agree); unquantised, the derivative through the Euler angles is
    not provided and is refused with the reason, never returned as 0."""
    from fmpy.fmi1 import FMICallException

    inst = _Inst(e1_fmus[version]["imu"], version, False, init=False)
    outs, ins = _sensor_names(inst)
    np.testing.assert_array_equal(inst.jacobian(outs, ins), 0.0)
    np.testing.assert_array_equal(inst.differences(outs, ins, _input_scale), 0.0)
    raw = _Inst(e1_fmus[version]["imu"], version, False, {"quant_step": 0.0}, init=False)
    with pytest.raises(FMICallException):
        raw.jacobian(["imu.roll"], ["tip.R32"])
    assert "quant_step = 0" in raw.log.messages[-1][1]
    raw.jacobian(["imu.roll_rate"], ["tip.wx"])          # the rates are still quantised


# ---------------------------------------------------------------------------
# controller: CasADi's Jacobian of the law at a sample instant, 0 between samples
# ---------------------------------------------------------------------------
def _reference_row(fmu) -> np.ndarray:
    with zipfile.ZipFile(fmu) as z:
        lines = z.read("resources/reference.csv").decode().splitlines()
    rows = [ln for ln in lines if ln and not ln.startswith("#") and not ln[0].isalpha()]
    return np.array([float(x) for x in rows[0].split(",")])


def _law_jacobian_at(fmu, inst: _Inst, q, qd) -> np.ndarray:
    """CasADi's Jacobian d u / d (q, qd) of the law (controller_law, in Python) at the
    FMU's first reference row, gains and model parameters (its start values)."""
    import casadi as ca

    from softpcc.export.controller_fmu import controller_law
    from softpcc.model import dynamics as dyn_mod

    sc = load_scenario(E1, overrides={"duration": 0.5})
    robot = sc.robot()
    dyn = dyn_mod.dynamics(robot)
    law = controller_law(robot, dyn)
    n = dyn.n
    row = _reference_row(fmu)[1:]
    starts = {v.name: float(v.start) for v in inst.md.modelVariables if v.start is not None}
    kp = [starts[f"kp[{i + 1}]"] for i in range(n)]
    kv = [starts[f"kv[{i + 1}]"] for i in range(n)]
    p = [starts["model." + v.name] for v in dyn_mod.param_vars(robot)]
    zq, zqd = ca.MX.sym("q", n), ca.MX.sym("qd", n)
    u = law(zq, zqd, row[:n], row[n:2 * n], row[2 * n:], kp, kv, p)[0]
    J = ca.Function("J", [zq, zqd], [ca.jacobian(u, ca.vertcat(zq, zqd))])
    return np.array(J(q, qd))


def _controller_names(inst: _Inst, estimator: bool):
    outs = [v.name for v in inst.md.modelVariables if v.causality == "output"
            and (v.name.endswith("_cmd") or v.name.startswith("q_hat."))]
    ins = [v.name for v in inst.md.modelVariables if v.causality == "input"
           and v.type in ("Real", "Float64")]     # not the Boolean cam.seg<i>.visible
    return outs, ins


def _controller_point(inst: _Inst):
    """Real inputs near the start values, every one moved (q, qd; the estimator's sensors)."""
    vals = {}
    for i, v in enumerate(x for x in inst.md.modelVariables if x.causality == "input"
                          and x.type in ("Real", "Float64")):
        base = float(v.start or 0.0)
        if v.name.startswith("q."):
            base += (0.002 if v.name.endswith("eps") else 0.05) * np.sin(i + 1)
        elif v.name.startswith("imu."):
            base += 0.003 * np.cos(i)
        elif ".end." in v.name:
            base += 1e-4 * np.sin(3 * i)
        vals[v.name] = base
    inst._set(vals)
    return vals


@pytest.fixture(scope="module")
def plain_controllers(tmp_path_factory):
    from softpcc.export.controller_fmu import build_scenario_controller_fmu

    out = tmp_path_factory.mktemp("ctrl")
    sc = load_scenario(E1, overrides={"duration": 0.5})
    return {v: build_scenario_controller_fmu(sc, out, v) for v in (2, 3)}


@pytest.mark.parametrize("version", (2, 3))
@pytest.mark.parametrize("me", (True, False), ids=("me", "cs"))
def test_controller_derivatives_are_the_laws_jacobian(plain_controllers, version, me):
    """At the sample instant t0 (initialisation, then after it): d p_cmd / d(q, qd) equals
    CasADi's Jacobian of the law (evaluated in Python) to 1e-12 and the FMU's differences
    to 1e-6; half a sample later the command is held: 0, and differences 0."""
    fmu = plain_controllers[version]
    inst = _Inst(fmu, version, me, init=False)
    vals = _controller_point(inst)
    outs, ins = _controller_names(inst, False)
    n = len(ins) // 2
    J_ca = _law_jacobian_at(fmu, inst, [vals[k] for k in ins[:n]], [vals[k] for k in ins[n:]])
    assert np.abs(J_ca).max() > 0.1        # E1's gains: kp = 0, kv = 0.16 /s
    for phase in ("initialisation", "t0"):
        if phase == "t0":
            inst.finish_init()
        J = inst.jacobian(outs, ins)
        assert _relative(J, J_ca) <= 1e-12, phase
        J_fd = inst.differences(outs, ins, lambda k: 100.0)   # h = 1e-4: commands ~500 Pa
        assert _relative(J, J_fd) <= 1e-6, phase
        _check_adjoint(inst, outs, ins, J)
    half = 0.5 / float(next(v.start for v in inst.md.modelVariables
                            if v.name == "sample_rate"))
    if me:
        inst.f.setTime(half)
    else:
        inst.f.doStep(0.0, half)
    np.testing.assert_array_equal(inst.jacobian(outs, ins), 0.0)
    np.testing.assert_array_equal(
        inst.differences(outs, ins, lambda k: 100.0), 0.0)


@pytest.mark.parametrize("version", (2, 3))
def test_estimator_controller_derivatives_match_differences(e1_fmus, version):
    """The controller with the Kalman estimator: at t0 d(p_cmd, q_hat) / d(markers,
    rpy, q, qd) (CasADi's Jacobian of the estimator and law, generated) equals
    the FMU's differences to 1e-6; the estimate moves with the sensors (not 0).  The
    Boolean visibility flags have no derivative: refused with the reason."""
    from fmpy.fmi1 import FMICallException

    inst = _Inst(e1_fmus[version]["controller"], version, False)
    _controller_point(inst)
    outs, ins = _controller_names(inst, True)
    J = inst.jacobian(outs, ins)
    qhat = [i for i, n in enumerate(outs) if n.startswith("q_hat.")]
    sensors = [j for j, n in enumerate(ins) if not n.startswith("q.")]
    assert np.abs(J[np.ix_(qhat, sensors)]).max() > 1.0
    J_fd = inst.differences(outs, ins, lambda k: 100.0)
    assert _relative(J, J_fd) <= 1e-6
    _check_adjoint(inst, outs, ins, J)
    with pytest.raises(FMICallException):
        inst.jacobian(outs[:1], ["cam.seg1.visible"])
    assert "cam.seg1.visible" in inst.log.errors()[-1]


@pytest.mark.parametrize("version", (2, 3))
def test_every_fmu_declares_its_derivatives(e1_fmus, version):
    """Every FMU of the loop declares directional (FMI 3: and adjoint) derivatives on both
    interfaces, and FMPy (FMI 2) reads the capability."""
    from fmpy import read_model_description

    attr = "providesDirectionalDerivative" if version == 2 else "providesDirectionalDerivatives"
    for kind, fmu in e1_fmus[version].items():
        with zipfile.ZipFile(fmu) as z:
            md = ET.fromstring(z.read("modelDescription.xml"))
        for el in (md.find("ModelExchange"), md.find("CoSimulation")):
            assert el.get(attr) == "true", (kind, el.tag)
            if version == 3:
                assert el.get("providesAdjointDerivatives") == "true", (kind, el.tag)
        if version == 2:     # (FMPy reads the FMI 2 attribute only)
            assert read_model_description(str(fmu)).coSimulation.providesDirectionalDerivative
