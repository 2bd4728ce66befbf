"""The closed loop as an SSP 1.0 package: plant, regulator and controller FMUs (and sensors).

:func:`export_ssp` writes ``FILE.ssp``, a zip with

* ``SystemStructure.ssd`` -- one system ``loop`` with three FMI 2.0
  co-simulation components (``plant``, ``regulator``, ``controller``), their
  connectors (with units) and connections::

      controller.seg<s>.p<j>_cmd -> regulator.seg<s>.p<j>_cmd
      regulator.seg<s>.p<j>      -> plant.seg<s>.p<j>
      plant.q.<state>            -> controller.q.<state>      (estimator "true")

  every connection joins two variables of the same name (``fmus/VARIABLES.md``);
  with ``whole_loop=True`` five components, the whole loop ``softpcc run`` runs:
  also the ``imu`` and the ``camera`` (plant ``tip.R*``, ``tip.w*`` -> IMU,
  plant ``seg<i>.end.*`` -> camera, ``imu.*`` and ``cam.*`` -> controller), the
  controller FMU carrying the scenario's estimator
  (:func:`softpcc.loop.wiring.loop_connections`, all of them);

  plus ``DefaultExperiment`` (start 0, stop = the scenario's duration) and
  the communication step as annotations (``org.softpcc`` and OMSimulator's
  ``org.openmodelica`` FixedStepMaster);
* ``resources/plant.fmu``, ``resources/regulator.fmu``,
  ``resources/controller.fmu`` (the controller carries the scenario's IK
  reference in its own ``resources/reference.csv``);
* ``resources/<component>.ssv`` -- the scenario's parameter values, bound to
  each component by an ``ssd:ParameterBinding`` (names of the FMU's
  variables): the plant's model parameters and initial state, the
  regulator's delay, lag, limits, the controller's gains, rate and model.

:func:`simulate_ssp` runs the package with FMPy's SSP master
(``fmpy.ssp.simulation.simulate_ssp``), applying the parameter bindings
(FMPy reads them but leaves applying them to the caller).  FMPy's master is
Jacobi-type: every FMU is stepped with the others' outputs of the step
start, so the command reaches the regulator one communication step later
than in :func:`softpcc.loop.master.simulate` (where the controller reads the plant
and writes the regulator within the step); the tip trajectories agree
within the tolerance stated in ``tests/test_ssp.py``.
"""

from __future__ import annotations

import shutil
import tempfile
import zipfile
from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np

from softpcc.fmi.build import start_parameter_name
from softpcc.model import dynamics as dyn_mod
from softpcc.model import names as names_mod

__all__ = ["export_ssp", "simulate_ssp", "ssp_parameters", "ssp_connections", "COMPONENTS",
           "WHOLE_LOOP"]

_NS = {
    "ssd": "http://ssp-standard.org/SSP1/SystemStructureDescription",
    "ssc": "http://ssp-standard.org/SSP1/SystemStructureCommon",
    "ssv": "http://ssp-standard.org/SSP1/SystemStructureParameterValues",
}
_FMU_TYPE = "application/x-fmu-sharedlibrary"
_ZIP_DATE = (1980, 1, 1, 0, 0, 0)


def _num(x: float) -> str:
    return repr(float(x))


def _units(prefix: str, units, indent: str) -> list[str]:
    """An SSP ``Units`` element (``<prefix>:Units`` of ``ssc:Unit``) defining ``units``:
    every unit a connector or parameter names must be defined in the file (SSP 1.0, 5.3.4)."""
    from softpcc.fmi.units import _BASE, _parse_unit

    units = sorted({u for u in units if u})
    if not units:
        return []
    out = [f"{indent}<{prefix}:Units>"]
    for u in units:
        exps, factor = _parse_unit(u)
        attrs = "".join(f' {b}="{exps[b]}"' for b in _BASE if b in exps)
        if factor != 1.0:
            attrs += f' factor="{factor!r}"'
        out.append(f"{indent}  <ssc:Unit name={quoteattr(u)}><ssc:BaseUnit{attrs}/></ssc:Unit>")
    out.append(f"{indent}</{prefix}:Units>")
    return out


def _ssp_type(variable) -> str:
    """The SSP type of an FMU variable: Real, Integer or Boolean (an FMU enumeration is
    given as its Integer value, which FMPy's SSP master sets with fmi2SetInteger)."""
    t = getattr(variable, "type", "Real")
    return {"Boolean": "Boolean", "Integer": "Integer", "Enumeration": "Integer",
            "Int32": "Integer"}.get(t, "Real")


def _ssv_value(kind: str, v) -> str:
    if kind == "Boolean":
        return "true" if v else "false"
    return str(int(v)) if kind == "Integer" else _num(v)


def _ssv(name: str, values: dict, units: dict, kinds: dict | None = None) -> str:
    kinds = kinds or {}
    lines = ['<?xml version="1.0" encoding="UTF-8"?>',
             f'<ssv:ParameterSet xmlns:ssv="{_NS["ssv"]}" xmlns:ssc="{_NS["ssc"]}" version="1.0" '
             f'name={quoteattr(name)}>',
             "  <ssv:Parameters>"]
    for k, v in values.items():
        kind = kinds.get(k, "Real")
        u = f" unit={quoteattr(units[k])}" if units.get(k) and kind == "Real" else ""
        lines.append(f"    <ssv:Parameter name={quoteattr(k)}><ssv:{kind} "
                     f"value=\"{_ssv_value(kind, v)}\"{u}/></ssv:Parameter>")
    lines.append("  </ssv:Parameters>")
    lines += _units("ssv", units.values(), "  ")
    lines.append("</ssv:ParameterSet>")
    return "\n".join(lines) + "\n"


def _fmu_variables(fmu: Path) -> dict:
    from fmpy import read_model_description

    md = read_model_description(str(fmu), validate=False)
    return {v.name: v for v in md.modelVariables}


def ssp_parameters(scenario, cfg=None, reference=None, whole_loop: bool = False,
                   plant_fmu=None) -> dict:
    """The parameter values of each component for a scenario: ``{component: {name: value}}``.

    With ``whole_loop`` also the IMU's and the camera's, with the start values of
    their inputs at the plant's initial pose (as the master starts them), read
    from ``plant_fmu`` initialised with the plant's values.
    """
    from softpcc.loop.config import loop_config

    sc = scenario
    cfg = cfg or loop_config(sc)
    robot = sc.robot()
    dyn = dyn_mod.dynamics(robot)
    n = dyn.n
    snames = names_mod.state_names(robot)
    if cfg.plant_fmu is not None:  # an external plant: its own parameters
        plant = {}
    else:
        plant = {v.name: float(x) for v, x in zip(dyn_mod.param_vars(robot), dyn.p0)}
        if reference is not None:
            plant.update({start_parameter_name(s): float(x)
                          for s, x in zip(snames[:n], reference.q[0])})
    plant.update({k: float(v) for k, v in cfg.plant_parameters.items()})
    regulator = {"p_min": robot.p_min, "p_max": robot.p_max,
                 **{k: float(v) for k, v in cfg.regulator.items()}}
    c = cfg.controller
    kp = np.broadcast_to(np.asarray(c.kp, float), (n,))
    kv = np.broadcast_to(np.asarray(c.kv, float), (n,))
    controller = {"sample_rate": float(c.rate_hz)}
    controller.update({f"kp[{i + 1}]": float(kp[i]) for i in range(n)})
    controller.update({f"kv[{i + 1}]": float(kv[i]) for i in range(n)})
    controller.update({"model." + v.name: float(x)
                       for v, x in zip(dyn_mod.param_vars(robot), dyn.p0)})
    out = {"plant": plant, "regulator": regulator, "controller": controller}
    if whole_loop:
        pose = _initial_pose(robot, plant, plant_fmu, cfg.plant_map)
        out["imu"] = {**pose["imu"], **{k: float(v) for k, v in cfg.imu.items()}}
        out["camera"] = {**pose["camera"], **{k: float(v) for k, v in cfg.camera.items()}}
    return out


def _initial_pose(robot, plant: dict, plant_fmu, plant_map=None) -> dict:
    """Start values of the sensors' inputs: the plant's initial pose, as the master starts
    them (read from the plant FMU initialised with the plant's values; an external plant's
    variables by their ``[plant.map]`` names)."""
    from softpcc.fmi.instance import Instance
    from softpcc.loop.wiring import loop_connections

    conns = loop_connections(robot)
    names = {role: [b for _, _, dst, b in conns if dst == role] for role in ("imu", "camera")}
    pm = plant_map or {}
    inst = Instance(plant_fmu, "plant", "cs", plant)
    try:
        return {role: dict(zip(nm, map(float, inst.get_by_name([pm.get(x, x) for x in nm]))))
                for role, nm in names.items()}
    finally:
        inst.free()


def export_ssp(scenario, path, cfg=None, fmu_dir=None, whole_loop: bool = False) -> Path:
    """Write the closed loop of a scenario as an SSP 1.0 package.

    Parameters
    ----------
    scenario : softpcc.scenario.Scenario or path
        A closed-loop scenario; the FMUs are FMI 2.0 co-simulation (SSP 1.0).
        With ``[plant] fmu`` the external FMU is the plant component as it is
        (an FMI 3.0 one, like the PyElastica rod's, needs an SSP tool that
        loads FMI 3.0), connected by its ``[plant.map]`` names; without
        ``whole_loop`` it must have the PCC states ``q.*`` the controller reads.
        Without ``whole_loop`` its estimator is taken as ``"true"`` (the
        controller reads the plant's state).
    path : path-like
        The ``.ssp`` file to write (parent directories are created).
    cfg : softpcc.loop.config.LoopConfig, optional
        Default :func:`softpcc.loop.config.loop_config` of the scenario.
    fmu_dir : path-like, optional
        Where to build the FMUs (default a temporary directory; the build
        cache makes a repeated export fast).
    whole_loop : bool
        The whole loop ``softpcc run`` runs: plant, regulator, IMU, camera and
        the controller FMU with the scenario's estimator
        (:func:`softpcc.export.controller_fmu.build_scenario_controller_fmu`
        with ``estimator=True``), connected as
        :func:`softpcc.loop.wiring.loop_connections`.

    Returns
    -------
    Path
        ``path``.
    """
    from softpcc.export.controller_fmu import build_scenario_controller_fmu, scenario_reference
    from softpcc.loop.config import loop_config
    from softpcc.loop.fmus import fmus_for
    from softpcc.errors import SoftPCCError
    from softpcc.scenario import load_scenario

    sc = scenario if hasattr(scenario, "robot") else load_scenario(scenario)
    if not sc.closed_loop:
        raise SoftPCCError(f"{sc.path}: duration: missing (export-ssp needs a closed-loop scenario)")
    cfg = cfg or loop_config(sc)
    robot = sc.robot()
    dyn = dyn_mod.dynamics(robot)
    n = dyn.n
    snames = names_mod.state_names(robot)
    if cfg.plant_fmu is not None:  # [plant] fmu: its interface, before anything is built
        _check_external_plant(robot, cfg, whole_loop)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = None
    if fmu_dir is None:
        tmp = tempfile.mkdtemp(prefix="softpcc_ssp_")
        fmu_dir = tmp
    try:
        ref = scenario_reference(sc, cfg)
        comps = WHOLE_LOOP if whole_loop else COMPONENTS
        # the plant the loop meets ([plant] model = "sections" included), as softpcc run
        fm = fmus_for(robot, Path(fmu_dir), fmi_version=2, plant_model=cfg.plant_model,
                      sections=cfg.plant_sections)
        if cfg.plant_fmu is not None:  # [plant] fmu: the external FMU is the plant component
            fm["plant"] = cfg.plant_fmu
        files = {c: Path(fm[c]) for c in comps if c != "controller"}
        files["controller"] = build_scenario_controller_fmu(sc, fmu_dir, 2, cfg=cfg,
                                                            reference=ref, estimator=whole_loop)
        params = ssp_parameters(sc, cfg, ref, whole_loop, files["plant"])
        variables = {k: _fmu_variables(f) for k, f in files.items()}
        for comp, vals in params.items():
            missing = [k for k in vals if k not in variables[comp]]
            if missing:
                raise SoftPCCError(f"export-ssp: {comp} FMU has no variables {missing}")
        conns = ssp_connections(robot, whole_loop)
        if cfg.plant_fmu is not None:  # the controller's q.* inputs stay open without states
            pm = cfg.plant_map
            conns = [c for c in conns if c[0] != "plant" or pm.get(c[1], c[1]) in variables["plant"]]
        if cfg.plant_map:  # the external plant's connectors carry its own names
            pm = cfg.plant_map
            conns = [(a, pm.get(ac, ac) if a == "plant" else ac, b,
                      pm.get(bc, bc) if b == "plant" else bc) for a, ac, b, bc in conns]
        ssd = _ssd(sc, cfg, variables, params, conns, snames, n)
        tmpf = path.with_suffix(path.suffix + ".tmp")
        with zipfile.ZipFile(tmpf, "w", zipfile.ZIP_DEFLATED) as z:
            def put(name, data):
                info = zipfile.ZipInfo(name, date_time=_ZIP_DATE)
                info.compress_type = zipfile.ZIP_DEFLATED
                info.external_attr = 0o644 << 16
                z.writestr(info, data)
            put("SystemStructure.ssd", ssd)
            for comp in comps:
                put(f"resources/{comp}.fmu", files[comp].read_bytes())
            for comp, vals in params.items():
                units = {k: getattr(variables[comp][k], "unit", None) for k in vals}
                kinds = {k: _ssp_type(variables[comp][k]) for k in vals}
                put(f"resources/{comp}.ssv", _ssv(f"{comp} parameters", vals, units, kinds))
        tmpf.replace(path)
    finally:
        if tmp:
            shutil.rmtree(tmp, ignore_errors=True)
    return path


def _check_external_plant(robot, cfg, whole_loop: bool) -> None:
    """:func:`softpcc.loop.wiring.check_plant_interface` for the SSP: without the whole
    loop the controller reads the plant's PCC states, so they are needed."""
    from dataclasses import replace

    from softpcc.errors import SoftPCCError
    from softpcc.loop.wiring import check_plant_interface

    try:
        check_plant_interface(robot, cfg if whole_loop else replace(cfg, estimator="true"))
    except SoftPCCError as exc:
        raise SoftPCCError(f"export-ssp: {exc}" + ("" if whole_loop else
                           " (without --whole-loop the controller reads the plant's "
                           "PCC states: export the whole loop, whole_loop=True)")) from None


def _connector(name: str, kind: str, unit: str | None, ssp_type: str = "Real") -> str:
    u = f" unit={quoteattr(unit)}" if unit and ssp_type == "Real" else ""
    return (f"          <ssd:Connector name={quoteattr(name)} kind=\"{kind}\">"
            f"<ssc:{ssp_type}{u}/></ssd:Connector>")


COMPONENTS = ("plant", "regulator", "controller")
"""The components of the default SSP (the controller reads the plant's state)."""
WHOLE_LOOP = ("plant", "regulator", "imu", "camera", "controller")
"""The components of the whole loop (``export_ssp(..., whole_loop=True)``)."""


def ssp_connections(robot, whole_loop: bool = False) -> list[tuple[str, str, str, str]]:
    """The SSP's connections: those of :func:`softpcc.loop.wiring.loop_connections` among
    its components (:data:`COMPONENTS` or :data:`WHOLE_LOOP`)."""
    from softpcc.loop.wiring import loop_connections

    comps = WHOLE_LOOP if whole_loop else COMPONENTS
    return [c for c in loop_connections(robot) if c[0] in comps and c[2] in comps]


def _connectors(connections, snames, n, plant_map: dict | None = None) -> dict:
    """Each component's connectors ``(name, kind)``: its connected variables, plus the
    outputs worth recording (the plant's tip, the controller's reference)."""
    plant_map = plant_map or {}
    conns = {c: [] for c in WHOLE_LOOP if any(c in (a, b) for a, _, b, _ in connections)}
    for a, ac, b, bc in connections:
        conns[b].append((bc, "input"))
        if (ac, "output") not in conns[a]:
            conns[a].append((ac, "output"))
    conns["plant"] += [(plant_map.get(f"tip.{c}", f"tip.{c}"), "output") for c in "xyz"]
    conns["controller"] += [("q_d." + s, "output") for s in snames[:n]]
    if "imu" in conns:
        conns["controller"] += [("q_hat." + s, "output") for s in snames[:n]]
    return conns


def _ssd(sc, cfg, variables, params, connections, snames, n) -> str:
    h = cfg.step
    conns = _connectors(connections, snames, n, cfg.plant_map)
    plant = ("PCC soft robot" if cfg.plant_model != "sections" else
             f"soft robot, {cfg.plant_sections} constant-strain sections per segment (stiff: "
             "implicit solver)")
    descr = {"plant": f"{plant} (CasADi model, implicit midpoint)" if cfg.plant_fmu is None
             else f"external plant FMU {Path(cfg.plant_fmu).name} ([plant] fmu)",
             "regulator": "pressure regulators: delay, rate limit, lag, saturation",
             "imu": "IMU at the tip: sampled, biased, noisy, quantised ZYX angles",
             "camera": "camera tracking the segment ends: frame rate, latency, noise, FOV",
             "controller": "feedforward + PD, pressure allocation, IK reference table"
                           + (", Kalman estimator" if "imu" in conns else "")}
    est = cfg.estimator if "imu" in conns else "true"
    out = ['<?xml version="1.0" encoding="UTF-8"?>',
           f'<ssd:SystemStructureDescription xmlns:ssd="{_NS["ssd"]}" xmlns:ssc="{_NS["ssc"]}" '
           f'xmlns:ssv="{_NS["ssv"]}" version="1.0" name={quoteattr(sc.name)} '
           f'generationTool="softpcc.export.ssp">',
           f'  <ssd:System name="loop" description={quoteattr(f"closed loop of {sc.name} (estimator {est})")}>',
           "    <ssd:Elements>"]
    for comp in conns:
        out.append(f'      <ssd:Component name="{comp}" type="{_FMU_TYPE}" '
                   f'source="resources/{comp}.fmu" description={quoteattr(descr[comp])}>')
        out.append("        <ssd:Connectors>")
        for name, kind in conns[comp]:
            v = variables[comp][name]
            out.append(_connector(name, kind, getattr(v, "unit", None), _ssp_type(v)))
        for name in params[comp]:
            v = variables[comp][name]
            if v.causality == "parameter":
                out.append(_connector(name, "parameter", getattr(v, "unit", None), _ssp_type(v)))
        out.append("        </ssd:Connectors>")
        out.append("        <ssd:ParameterBindings>")
        out.append(f'          <ssd:ParameterBinding source="resources/{comp}.ssv"/>')
        out.append("        </ssd:ParameterBindings>")
        out.append("      </ssd:Component>")
    out.append("    </ssd:Elements>")
    out.append("    <ssd:Connections>")
    for a, ac, b, bc in connections:
        out.append(f'      <ssd:Connection startElement="{a}" startConnector={quoteattr(ac)} '
                   f'endElement="{b}" endConnector={quoteattr(bc)}/>')
    out.append("    </ssd:Connections>")
    out.append("    <ssd:Annotations>")
    out.append('      <ssc:Annotation type="org.openmodelica">')
    out.append('        <oms:Annotations xmlns:oms="https://raw.githubusercontent.com/OpenModelica/'
               'OMSimulator/master/schema/oms.xsd">')
    out.append("          <oms:SimulationInformation>")
    out.append(f'            <oms:FixedStepMaster description="oms-ma" stepSize="{_num(h)}" '
               'absoluteTolerance="1e-4" relativeTolerance="1e-4"/>')
    out.append("          </oms:SimulationInformation>")
    out.append("        </oms:Annotations>")
    out.append("      </ssc:Annotation>")
    out.append('      <ssc:Annotation type="org.softpcc">')
    out.append(f'        <softpcc:Experiment xmlns:softpcc="urn:softpcc" stepSize="{_num(h)}" '
               f'estimator="{est}" scenario={quoteattr(str(sc.path))}/>')
    out.append("      </ssc:Annotation>")
    out.append("    </ssd:Annotations>")
    out.append("  </ssd:System>")
    used = [getattr(variables[c][nm], "unit", None) for c in conns for nm, _ in conns[c]]
    used += [getattr(variables[c][nm], "unit", None) for c in conns for nm in params[c]
             if _ssp_type(variables[c][nm]) == "Real"]
    out += _units("ssd", used, "  ")
    out.append(f'  <ssd:DefaultExperiment startTime="0" stopTime="{_num(cfg.duration)}"/>')
    out.append("</ssd:SystemStructureDescription>")
    return "\n".join(out) + "\n"


def _step_size(ssp: Path) -> float | None:
    import re

    with zipfile.ZipFile(ssp) as z:
        text = z.read("SystemStructure.ssd").decode()
    m = re.search(r'<softpcc:Experiment[^>]*stepSize="([^"]+)"', text)
    return float(m.group(1)) if m else None


def _stop_time(ssp: Path) -> float | None:
    import re

    with zipfile.ZipFile(ssp) as z:
        text = z.read("SystemStructure.ssd").decode()
    m = re.search(r'<ssd:DefaultExperiment[^>]*stopTime="([^"]+)"', text)
    return float(m.group(1)) if m else None


def simulate_ssp(path, stop_time: float | None = None, step_size: float | None = None):
    """Run an SSP with FMPy's SSP master, with its parameter bindings applied.

    FMPy (``fmpy.ssp.simulation.simulate_ssp``) parses component-level
    ``ParameterBinding``\\ s but applies only the ``parameter_set`` it is
    given (names ``<component>.<variable>``); this passes them.  Its result
    rows hold the connector values *after* the step starting at the row's
    ``time``; the returned array's ``time`` is shifted by one step so that
    each row is labelled with the time its values belong to, and a first row
    at the start time is not available (FMPy does not record it).

    Parameters
    ----------
    path : path-like
    stop_time, step_size : float, optional
        Default: the SSD's ``DefaultExperiment`` stop time and softpcc's
        step-size annotation.

    Returns
    -------
    numpy structured array
        ``time`` and every connector as ``<component>.<connector>``.
    """
    from fmpy.ssp.simulation import simulate_ssp as fmpy_simulate_ssp
    from fmpy.ssp.ssd import Parameter, ParameterSet, find_components, read_ssd

    path = Path(path)
    ssd = read_ssd(str(path))
    ps = ParameterSet(name="bindings")
    for comp in find_components(ssd.system):
        for b in comp.parameterBindings:
            prefix = b.prefix or ""
            for pv in b.parameterValues:
                for p in pv.parameters:
                    q = Parameter(name=f"{comp.name}.{prefix}{p.name}")
                    q.type, q.value = p.type, p.value
                    q.unit = getattr(p, "unit", None)
                    ps.parameters.append(q)
    h = step_size or _step_size(path)
    stop = stop_time if stop_time is not None else _stop_time(path)
    if h is None or stop is None:
        raise ValueError(f"{path}: give stop_time and step_size (no defaults in the SSD)")
    # FMPy steps while time < stop_time with time += h: stop half a step early
    # so that round-off does not add a step past the stop time
    res = fmpy_simulate_ssp(str(path), stop_time=stop - 0.5 * h, step_size=h, parameter_set=ps)
    res = res.copy()
    res["time"] = res["time"] + h
    return res
