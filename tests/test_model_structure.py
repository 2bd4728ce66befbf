"""ModelStructure of the FMUs: the declared dependencies are the real ones.

The dependencies of outputs, state derivatives and initial unknowns (FMI 2
and 3) are read back with FMPy's parser and checked against

* finite perturbations of the toy pendulum FMU (model exchange): every
  declared known changes its unknown, no undeclared known does; and
* CasADi's Jacobian sparsity of the real plant model (``softpcc.model.dynamics``).

FMPy's validation of these modelDescription files is in
``tests/test_fmu_build.py::test_validate_fmu`` (and for the real plants in
``tests/test_plant_fmu.py``); it is repeated here on the real plant.
"""

from __future__ import annotations

import sys
from ctypes import c_double
from pathlib import Path

import numpy as np
import pytest
from fmpy import extract, read_model_description
from fmpy.fmi2 import FMU2Model
from fmpy.fmi3 import FMU3Model
from fmpy.validation import validate_fmu

sys.path.insert(0, str(Path(__file__).parent))
from toy_model import built_fmu  # noqa: E402

VERSIONS = (2, 3)


def _deps(md):
    """{'output'|'derivative'|'initial': {unknown name: set of known names | None}}."""
    def table(unknowns):
        return {u.variable.name: (None if u.dependencies is None
                                  else {d.name for d in u.dependencies}) for u in unknowns}
    return {"output": table(md.outputs), "derivative": table(md.derivatives),
            "initial": table(md.initialUnknowns)}


class _ME:
    """The pendulum FMU as model exchange, values by name."""

    def __init__(self, path, version):
        self.md = read_model_description(str(path))
        self.vr = {v.name: v.valueReference for v in self.md.modelVariables}
        self.version = version
        cls = FMU2Model if version == 2 else FMU3Model
        self.fmu = cls(guid=self.md.guid, unzipDirectory=extract(str(path)),
                       modelIdentifier=self.md.modelExchange.modelIdentifier,
                       instanceName="deps")
        self.fmu.instantiate()
        if version == 2:
            self.fmu.setupExperiment(startTime=0.0)

    def set(self, values):
        f = self.fmu.setReal if self.version == 2 else self.fmu.setFloat64
        f([self.vr[k] for k in values], list(values.values()))

    def get(self, names):
        f = self.fmu.getReal if self.version == 2 else self.fmu.getFloat64
        return dict(zip(names, f([self.vr[k] for k in names])))

    def enter_init(self):
        if self.version == 2:
            self.fmu.enterInitializationMode()
        else:
            self.fmu.enterInitializationMode(startTime=0.0)

    def to_continuous(self):
        self.fmu.exitInitializationMode()
        if self.version == 2:
            self.fmu.newDiscreteStates()
        else:
            self.fmu.updateDiscreteStates()
        self.fmu.enterContinuousTimeMode()

    def set_states(self, x):
        self.fmu.setContinuousStates((c_double * len(x))(*x), len(x))

    def free(self):
        self.fmu.terminate()
        self.fmu.freeInstance()


STATES = ("theta", "omega")
INPUTS = ("u",)
PARAMS = ("L", "g", "c")
BASE = {"theta": 0.7, "omega": -0.4, "u": 0.3, "L": 0.5, "g": 9.81, "c": 0.3}


def _changed(base, new):
    return {k for k in base if abs(new[k] - base[k]) > 1e-12 * (1 + abs(base[k]))}


@pytest.mark.parametrize("version", VERSIONS)
def test_pendulum_runtime_dependencies_are_exact(version):
    """Outputs and derivatives in continuous-time mode: perturbing a state or input
    changes exactly the unknowns that declare it."""
    path = built_fmu("plant", version)
    m = _ME(path, version)
    deps = _deps(m.md)
    unknowns = list(deps["output"]) + list(deps["derivative"])
    m.set({k: BASE[k] for k in PARAMS})
    m.enter_init()
    m.to_continuous()
    x0 = [BASE[k] for k in STATES]
    m.set_states(x0)
    m.set({"u": BASE["u"]})
    base = m.get(unknowns)
    for known in STATES + INPUTS:
        if known in STATES:
            x = list(x0)
            x[STATES.index(known)] += 1e-3
            m.set_states(x)
            new = m.get(unknowns)
            m.set_states(x0)
        else:
            m.set({known: BASE[known] + 1e-3})
            new = m.get(unknowns)
            m.set({known: BASE[known]})
        moved = _changed(base, new)
        declared = {u for kind in ("output", "derivative") for u, d in deps[kind].items()
                    if d is None or known in d}
        assert moved == declared, (known, moved, declared)
    m.free()


@pytest.mark.parametrize("version", VERSIONS)
def test_pendulum_initial_dependencies_are_exact(version):
    """Initial unknowns in initialization mode: perturbing a parameter, an exact
    state start value or an input changes exactly the unknowns that declare it."""
    path = built_fmu("plant", version)
    deps = _deps(read_model_description(str(path)))["initial"]
    assert deps and all(d is not None for d in deps.values())   # declared, not "all"
    names = list(deps)

    # at initialisation the states are unknowns, set through their start parameters
    start = {f"{x}_start": BASE[x] for x in STATES}
    init_base = {**start, **{k: v for k, v in BASE.items() if k not in STATES}}

    def values(changes):
        m = _ME(path, version)
        m.set({**init_base, **changes})
        m.enter_init()
        v = m.get(names)
        m.fmu.freeInstance()
        return v

    base = values({})
    for known in tuple(start) + INPUTS + PARAMS:
        moved = _changed(base, values({known: init_base[known] * 1.01 + 1e-3}))
        declared = {u for u, d in deps.items() if known in d}
        assert moved == declared, (known, moved, declared)


@pytest.fixture(scope="module")
def real_plant(tmp_path_factory):
    from softpcc.model import plant as plant_mod
    from softpcc.fmi.build import build_plant_fmu
    from softpcc.model.robot import make_robot

    robot = make_robot(2, base="down")
    model = plant_mod.plant_model(robot)
    out = tmp_path_factory.mktemp("ms")
    return model, {v: build_plant_fmu(model, out, v) for v in VERSIONS}


@pytest.mark.parametrize("version", VERSIONS)
def test_real_plant_dependencies_match_casadi_sparsity(real_plant, version):
    model, fmus = real_plant
    path = fmus[version]
    assert validate_fmu(str(path)) == []
    deps = _deps(read_model_description(str(path)))
    xs = [v.name for v in model.states]
    us = [v.name for v in model.inputs]
    ps = [v.name for v in model.parameters]

    def expected(fun, rows, with_p):
        knowns = [(0, xs), (1, us)] + ([(2, ps)] if with_p else [])
        res = {}
        for i, name in enumerate(rows):
            res[name] = {k[j] for a, k in knowns for j in range(len(k))
                         if fun.jac_sparsity(0, a).has_nz(i, j)}
        return res

    ys = [v.name for v in model.outputs]
    ders = [f"der({x})" for x in xs]
    assert deps["output"] == expected(model.output, ys, False)
    assert deps["derivative"] == expected(model.ode, ders, False)
    # at initialisation a state is known through its start parameter
    init = {**expected(model.output, ys, True), **expected(model.ode, ders, True)}
    init = {u: {f"{k}_start" if k in xs else k for k in d} for u, d in init.items()}
    assert deps["initial"] == {**init, **{x: {f"{x}_start"} for x in xs}}
    # the sparsity is informative: not every derivative depends on everything
    n_known = len(xs) + len(us)
    assert any(len(d) < n_known for d in deps["derivative"].values())


@pytest.mark.parametrize("version", VERSIONS)
@pytest.mark.parametrize("kind,n", [("regulator", 2), ("imu", 1), ("camera", 2)])
def test_component_initial_unknowns_declare_dependencies(kind, n, version):
    """Every initial unknown of the components lists its knowns (never 'all')."""
    md = read_model_description(str(built_fmu(kind, version, n)))
    deps = _deps(md)["initial"]
    assert deps and all(d is not None for d in deps.values())
    if kind == "regulator":        # channels are independent
        assert "seg1.p2_cmd" not in deps["der(seg1.p1)"] and "seg1.p1_cmd" in deps["der(seg1.p1)"]


@pytest.mark.parametrize("version", VERSIONS)
def test_cosimulation_derivatives_are_current_when_read(version):
    """In co-simulation the plant computes der(x) only when read: the values read
    after a step are those of the ODE at the state reached."""
    from fmpy.fmi2 import FMU2Slave
    from fmpy.fmi3 import FMU3Slave

    path = built_fmu("plant", version)
    md = read_model_description(str(path))
    vr = {v.name: v.valueReference for v in md.modelVariables}
    cls = FMU2Slave if version == 2 else FMU3Slave
    fmu = cls(guid=md.guid, unzipDirectory=extract(str(path)),
              modelIdentifier=md.coSimulation.modelIdentifier, instanceName="cs")
    fmu.instantiate()
    get = fmu.getReal if version == 2 else fmu.getFloat64
    set_ = fmu.setReal if version == 2 else fmu.setFloat64
    if version == 2:
        fmu.setupExperiment(startTime=0.0)
        fmu.enterInitializationMode()
    else:
        fmu.enterInitializationMode(startTime=0.0)
    fmu.exitInitializationMode()
    set_([vr["u"]], [0.7])
    L, g, c = get([vr["L"], vr["g"], vr["c"]])
    t = 0.0
    for k in range(3):
        fmu.doStep(t, 0.05)
        t += 0.05
        th, om, dth, dom = get([vr["theta"], vr["omega"], vr["der(theta)"], vr["der(omega)"]])
        assert dth == om
        assert dom == pytest.approx(-(g / L) * np.sin(th) - c * om + 0.7, rel=1e-14, abs=1e-14)
    fmu.terminate()
    fmu.freeInstance()
