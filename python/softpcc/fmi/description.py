"""An FMU's description files from its spec: ``modelDescription.xml``, ``config.h``, ``buildDescription.xml``.

Written from an :class:`softpcc.fmi.spec._Spec` for FMI 2.0 or 3.0: the variables
with their types, units, display units and nominal values, the model structure
(exact dependencies from CasADi's sparsity), the capabilities, the default
experiment and the generator's identity.  :mod:`softpcc.fmi.build` writes, compiles
and packages them.
"""

from __future__ import annotations

import datetime
import hashlib
import math
import os
import uuid
from typing import Sequence
from xml.sax.saxutils import quoteattr

from softpcc.fmi.spec import _V, _Spec
from softpcc.fmi.units import _unit_definitions, display_unit

BUILDER_VERSION = "3"
GENERATION_DATE = "2026-12-16T00:00:00Z"    # the date of BUILDER_VERSION (see generation_date)
GENERATION_TOOL = "softpcc.fmi.build"
_COMMON_SOURCES = ("common.c", "cosimulation.c")
"""The C layer's sources every FMU compiles (``fmus/src/``)."""


def generation_date() -> str:
    """The ``generationDateAndTime`` of every FMU built here (ISO 8601, UTC).

    Builds are reproducible (same inputs, same bytes) and cached by their
    inputs, so the date is not the wall clock's: it is ``$SOURCE_DATE_EPOCH``
    when set (the reproducible-builds convention, e.g. a release's commit
    time), else :data:`GENERATION_DATE`, the date of the builder's version
    (:data:`BUILDER_VERSION`).
    """
    epoch = os.environ.get("SOURCE_DATE_EPOCH")
    if epoch is None:
        return GENERATION_DATE
    try:
        stamp = datetime.datetime.fromtimestamp(int(epoch), datetime.timezone.utc)
    except (ValueError, OverflowError, OSError):
        raise ValueError(f"SOURCE_DATE_EPOCH: {epoch!r} is not a Unix time in seconds") from None
    return stamp.strftime("%Y-%m-%dT%H:%M:%SZ")


def _num(x: float) -> str:
    return repr(float(x))


def _short(x: float) -> str:
    """A time or tolerance as written by a person: 12 significant digits (10.136, not
    10.136000000000001, the sum of the reference's time steps)."""
    return repr(float(f"{float(x):.12g}"))


FMU_AUTHOR = "the softpcc authors"
FMU_LICENSE = "MIT"


def _about() -> str:
    """``version``, ``author``, ``license`` and ``copyright`` of every FMU built here."""
    from softpcc import __version__

    return (f'version="{__version__}" author="{FMU_AUTHOR}" license="{FMU_LICENSE}" '
            f'copyright="Copyright (c) {FMU_AUTHOR}, {FMU_LICENSE} license"')


def _generation_tool() -> str:
    """The tool and its version: ``softpcc <version> (softpcc.fmi.build <builder version>)``
    (not CasADi's, which the build cache's key holds: the description stays the same
    wherever the same softpcc builds it)."""
    from softpcc import __version__

    return f"softpcc {__version__} ({GENERATION_TOOL} {BUILDER_VERSION})"


NOMINAL_BY_UNIT = {"Pa": 1e4, "Pa/s": 1e5, "Pa/s2": 1e7}
"""Default ``nominal`` of the large-magnitude units (pressures of tens of kPa beside
strains of 1e-2): an integrator's error control and CasADi's finite differences
scale by it."""


def _nominal(v: _V) -> float | None:
    if v.nominal is not None:
        return v.nominal
    return NOMINAL_BY_UNIT.get(v.unit)


def _guid(spec: _Spec, fmi_version: int) -> str:
    h = hashlib.sha256()
    h.update(f"{spec.identifier}|{fmi_version}|".encode())
    for v in spec.variables:
        h.update(repr((v.name, v.unit, v.causality, v.variability, v.initial, v.start,
                       v.min, v.max) + ((v.type, v.items) if v.type != "Real" else ())).encode())
    h.update(spec.key_material)
    return "{" + str(uuid.UUID(bytes=h.digest()[:16])) + "}"


def _index(vr: int) -> int:
    """FMI 2 index (1-based position in ModelVariables) of the variable with reference ``vr``.

    FMI 2 FMUs list no ``time`` variable: the standard (section 2.2.7) makes an
    independent variable ``time`` [s] implicit when none is given, and FMI
    Library logs "Start attribute is required for this causality, variability
    and initial combination" for an explicit one (it forbids nothing else).
    ``time`` is value reference 0 (:func:`_new_spec`), so the index of every
    other variable equals its value reference.
    """
    if vr < 1:
        raise ValueError("time (value reference 0) has no index in an FMI 2 description")
    return vr


def _model_description(spec: _Spec, fmi_version: int) -> str:
    guid = _guid(spec, fmi_version)
    ident = spec.identifier
    units = {v.unit for v in spec.variables if v.unit}
    out = ['<?xml version="1.0" encoding="UTF-8"?>']
    if fmi_version == 2:
        out.append(f'<fmiModelDescription fmiVersion="2.0" modelName={quoteattr(ident)} '
                   f'guid="{guid}" description={quoteattr(spec.description)} {_about()} '
                   f'generationTool="{_generation_tool()}" '
                   f'generationDateAndTime="{generation_date()}" '
                   f'variableNamingConvention="structured" numberOfEventIndicators="0">')
        files = "".join(f'\n      <File name="{f}"/>' for f in _source_files(spec, 2))
        dd = "true" if spec.directional_derivatives else "false"
        common = ('canNotUseMemoryManagementFunctions="true" canGetAndSetFMUstate="true" '
                  f'canSerializeFMUstate="true" providesDirectionalDerivative="{dd}" '
                  'canBeInstantiatedOnlyOncePerProcess="false"')
        out.append(f'  <ModelExchange modelIdentifier="{ident}" '
                   f'completedIntegratorStepNotNeeded="true" {common}>\n'
                   f'    <SourceFiles>{files}\n    </SourceFiles>\n  </ModelExchange>')
        out.append(f'  <CoSimulation modelIdentifier="{ident}" '
                   f'canHandleVariableCommunicationStepSize="true" canInterpolateInputs="false" '
                   f'maxOutputDerivativeOrder="0" canRunAsynchronuously="false" {common}>\n'
                   f'    <SourceFiles>{files}\n    </SourceFiles>\n  </CoSimulation>')
    else:
        dd3 = ('providesDirectionalDerivatives="{0}" providesAdjointDerivatives="{0}"'
               .format("true" if spec.directional_derivatives else "false"))
        out.append(f'<fmiModelDescription fmiVersion="3.0" modelName={quoteattr(ident)} '
                   f'instantiationToken="{guid}" description={quoteattr(spec.description)} '
                   f'{_about()} generationTool="{_generation_tool()}" '
                   f'generationDateAndTime="{generation_date()}" '
                   f'variableNamingConvention="structured">')
        out.append(f'  <ModelExchange modelIdentifier="{ident}" '
                   f'needsCompletedIntegratorStep="false" canGetAndSetFMUState="true" '
                   f'canSerializeFMUState="true" {dd3}/>')
        out.append(f'  <CoSimulation modelIdentifier="{ident}" '
                   f'canHandleVariableCommunicationStepSize="true" hasEventMode="false" '
                   f'canGetAndSetFMUState="true" canSerializeFMUState="true" {dd3}/>')
    out.append(_unit_definitions(units))
    types = _type_definitions(spec, fmi_version)
    if types:
        out.append(types)
    evals = ('    <Category name="logEvaluations" description="Log each evaluation of the '
             'derivatives and each directional derivative (to count them)"/>\n'
             if spec.directional_derivatives else "")
    out.append('  <LogCategories>\n'
               '    <Category name="logEvents" description="Log events"/>\n'
               f'{evals}'
               '    <Category name="logStatusError" description="Log error messages"/>\n'
               '  </LogCategories>')
    out.append(f'  <DefaultExperiment startTime="0" stopTime="{_short(spec.stop_time)}" '
               f'tolerance="{_short(spec.tolerance)}" stepSize="{_short(spec.step_size)}"/>')
    out.append("  <ModelVariables>")
    for v in spec.variables:
        if fmi_version == 2 and v.causality == "independent":
            continue        # implicit in FMI 2 (see _index)
        if v.type != "Real":
            out.append(_typed_variable(v, fmi_version))
            continue
        attrs = (f'name={quoteattr(v.name)} valueReference="{v.vr}" '
                 f'description={quoteattr(v.description)} causality="{v.causality}" '
                 f'variability="{v.variability}"')
        if v.initial:
            attrs += f' initial="{v.initial}"'
        tattrs = ""
        if v.derivative is not None:
            # FMI 2: 1-based index of the state; FMI 3: its value reference
            tattrs += f' derivative="{_index(v.derivative) if fmi_version == 2 else v.derivative}"'
        if v.unit:
            tattrs += f' unit={quoteattr(v.unit)}'
        if v.min is not None:
            tattrs += f' min="{_num(v.min)}"'
        if v.max is not None:
            tattrs += f' max="{_num(v.max)}"'
        if v.start is not None and v.initial != "calculated":
            tattrs += f' start="{_num(v.start)}"'
        if _nominal(v) is not None and v.variability == "continuous":
            tattrs += f' nominal="{_num(_nominal(v))}"'
        if v.unit and display_unit(v.unit):
            tattrs += f' displayUnit="{display_unit(v.unit)}"'
        if fmi_version == 2:
            out.append(f"    <!-- index {_index(v.vr)} -->")
            out.append(f"    <ScalarVariable {attrs}>\n      <Real{tattrs}/>\n"
                       f"    </ScalarVariable>")
        else:
            out.append(f"    <Float64 {attrs}{tattrs}/>")
    out.append("  </ModelVariables>")
    out.append(_model_structure(spec, fmi_version))
    out.append("</fmiModelDescription>")
    return "\n".join(out) + "\n"


_FMI3_TYPE = {"Real": "Float64", "Integer": "Int32", "Boolean": "Boolean",
              "Enumeration": "Enumeration"}


def _fmi_type(v: _V, fmi_version: int) -> str:
    """The variable's type in a description of ``fmi_version``.  An FMI 2 enumeration is
    written as an Integer (its items in the description): libcosim ignores FMI 2
    Enumeration variables (and so a parameter set naming one); the C layer sets it with
    fmi2SetInteger either way.  FMI 3 has the Enumeration type."""
    if fmi_version == 2 and v.type == "Enumeration":
        return "Integer"
    return v.type


def _typed_variable(v: _V, fmi_version: int) -> str:
    """An Integer, Boolean or Enumeration variable (whole-number min, max and start)."""
    t = _fmi_type(v, fmi_version)
    desc = v.description
    if v.type == "Enumeration" and t != v.type:
        desc += " (" + ", ".join(f"{k} {n}" for k, (n, _) in enumerate(v.items)) + ")"
    attrs = (f'name={quoteattr(v.name)} valueReference="{v.vr}" '
             f'description={quoteattr(desc)} causality="{v.causality}" '
             f'variability="{v.variability}"')
    if v.initial:
        attrs += f' initial="{v.initial}"'
    tattrs = f' declaredType="{v.declared_type}"' if t == "Enumeration" else ""
    if v.type != "Boolean":
        for key, x in (("min", v.min), ("max", v.max)):
            if x is not None:
                tattrs += f' {key}="{int(x)}"'
    if v.start is not None and v.initial != "calculated":
        start = ("true" if v.start else "false") if v.type == "Boolean" else str(int(v.start))
        tattrs += f' start="{start}"'
    if fmi_version == 2:
        return (f"    <!-- index {_index(v.vr)} -->\n    <ScalarVariable {attrs}>\n"
                f"      <{t}{tattrs}/>\n    </ScalarVariable>")
    return f"    <{_FMI3_TYPE[t]} {attrs}{tattrs}/>"


def _type_definitions(spec: _Spec, fmi_version: int) -> str:
    """The enumerations' types (FMI 2: SimpleType/Enumeration; FMI 3: EnumerationType)."""
    enums = {v.declared_type: v.items for v in spec.variables
             if _fmi_type(v, fmi_version) == "Enumeration"}
    if not enums:
        return ""
    lines = ["  <TypeDefinitions>"]
    for name, items in sorted(enums.items()):
        its = [f'      <Item name="{n}" value="{k}" description={quoteattr(d)}/>'
               for k, (n, d) in enumerate(items)]
        if fmi_version == 2:
            lines += [f'    <SimpleType name="{name}">', "      <Enumeration>",
                      *("  " + i for i in its), "      </Enumeration>", "    </SimpleType>"]
        else:
            lines += [f'    <EnumerationType name="{name}">', *its, "    </EnumerationType>"]
    lines.append("  </TypeDefinitions>")
    return "\n".join(lines)


def _model_structure(spec: _Spec, fmi_version: int) -> str:
    ref = (lambda vr: _index(vr)) if fmi_version == 2 else (lambda vr: vr)

    def dep_attrs(known: Sequence[int], kind: str) -> str:
        s = f' dependencies="{" ".join(str(ref(k)) for k in known)}"'
        if known and kind:
            s += f' dependenciesKind="{" ".join([kind] * len(known))}"'
        return s

    def init_attrs(vr: int) -> str:
        # without the attribute an initial unknown depends on every known
        if vr not in spec.initial_deps:
            return ""
        return f' dependencies="{" ".join(str(ref(k)) for k in spec.initial_deps[vr])}"'

    outputs = [v for v in spec.variables if v.causality == "output"]
    derivs = [spec.variables[d] for _, d in spec.states]
    initial = sorted({v.vr for v in outputs if v.initial in ("calculated", "approx")}
                     | {v.vr for v in derivs}
                     | {x for x, _ in spec.states
                        if spec.variables[x].initial in ("calculated", "approx")})
    lines = ["  <ModelStructure>"]
    if fmi_version == 2:
        lines.append("    <Outputs>")
        for v in outputs:
            known, kind = spec.output_deps.get(v.vr, ([], ""))
            lines.append(f'      <Unknown index="{ref(v.vr)}"{dep_attrs(known, kind)}/>')
        lines.append("    </Outputs>")
        if derivs:
            lines.append("    <Derivatives>")
            for v in derivs:
                known = spec.derivative_deps.get(v.vr, [])
                lines.append(f'      <Unknown index="{ref(v.vr)}"'
                             f'{dep_attrs(known, "dependent")}/>')
            lines.append("    </Derivatives>")
        if initial:
            lines.append("    <InitialUnknowns>")
            for vr in initial:
                lines.append(f'      <Unknown index="{ref(vr)}"{init_attrs(vr)}/>')
            lines.append("    </InitialUnknowns>")
    else:
        for v in outputs:
            known, kind = spec.output_deps.get(v.vr, ([], ""))
            lines.append(f'    <Output valueReference="{v.vr}"{dep_attrs(known, kind)}/>')
        for v in derivs:
            known = spec.derivative_deps.get(v.vr, [])
            lines.append(f'    <ContinuousStateDerivative valueReference="{v.vr}"'
                         f'{dep_attrs(known, "dependent")}/>')
        for vr in initial:
            lines.append(f'    <InitialUnknown valueReference="{vr}"{init_attrs(vr)}/>')
    lines.append("  </ModelStructure>")
    return "\n".join(lines)


_TYPE_C = {"Real": "T_FLOAT64", "Integer": "T_INT32", "Boolean": "T_BOOLEAN",
           "Enumeration": "T_ENUMERATION"}
_CAUS_C = {"independent": "CAUS_INDEPENDENT", "parameter": "CAUS_PARAMETER",
           "calculatedParameter": "CAUS_CALCULATED_PARAMETER", "input": "CAUS_INPUT",
           "output": "CAUS_OUTPUT", "local": "CAUS_LOCAL"}
_VARI_C = {"constant": "VARI_CONSTANT", "fixed": "VARI_FIXED", "tunable": "VARI_TUNABLE",
           "discrete": "VARI_DISCRETE", "continuous": "VARI_CONTINUOUS"}


def _c_double(x: float | None, default: str) -> str:
    if x is None:
        return default
    if math.isinf(x):
        return "HUGE_VAL" if x > 0 else "-HUGE_VAL"
    return repr(float(x))


def _config_h(spec: _Spec, fmi_version: int) -> str:
    lines = [f"/* generated by {GENERATION_TOOL} for {spec.identifier} -- do not edit */",
             "#ifndef SOFTPCC_CONFIG_H", "#define SOFTPCC_CONFIG_H", "#include <math.h>", "",
             f"#define MODEL_IDENTIFIER {spec.identifier}",
             f'#define INSTANTIATION_TOKEN "{_guid(spec, fmi_version)}"',
             f"#define N_VARS {len(spec.variables)}",
             f"#define N_STATES {len(spec.states)}", ""]
    for k, v in spec.macros.items():
        lines.append(f"#define {k} {v}")
    if spec.directional_derivatives:
        lines.append("#define PROVIDES_DIRECTIONAL_DERIVATIVES 1")
    lines.append("")
    nst = max(1, len(spec.states))
    sv = ", ".join(str(x) for x, _ in spec.states) or "0"
    dv = ", ".join(str(d) for _, d in spec.states) or "0"
    lines.append(f"static const unsigned STATE_VRS[{nst}] = {{{sv}}};")
    lines.append(f"static const unsigned DERIVATIVE_VRS[{nst}] = {{{dv}}};")
    nom = ", ".join(_num(_nominal(spec.variables[x]) or 1.0) for x, _ in spec.states) or "1.0"
    lines.append(f"static const double STATE_NOMINALS[{nst}] = {{{nom}}};")
    lines.append("")
    lines.append("static const VarInfo VARS[N_VARS] = {")
    for v in spec.variables:
        settable = "true" if v.initial == "exact" else "false"
        lines.append(f'    {{"{v.name}", {_TYPE_C[v.type]}, {_CAUS_C[v.causality]}, '
                     f'{_VARI_C[v.variability]}, '
                     f"{settable}, {_c_double(v.start, '0.0')}, {_c_double(v.min, '-HUGE_VAL')}, "
                     f"{_c_double(v.max, 'HUGE_VAL')}}},  /* vr {v.vr} */")
    lines.append("};")
    lines.append("")
    lines.append("#endif")
    return "\n".join(lines) + "\n"


def _build_description(spec: _Spec) -> str:
    files = "".join(f'\n      <SourceFile name="{f}"/>' for f in _source_files(spec, 3))
    return ('<?xml version="1.0" encoding="UTF-8"?>\n'
            '<fmiBuildDescription fmiVersion="3.0">\n'
            f'  <BuildConfiguration modelIdentifier="{spec.identifier}">\n'
            f'    <SourceFileSet language="C99">{files}\n'
            '      <IncludeDirectory name="."/>\n'
            '    </SourceFileSet>\n'
            '    <Library name="m"/>\n'
            '  </BuildConfiguration>\n'
            '</fmiBuildDescription>\n')


def _source_files(spec: _Spec, fmi_version: int) -> list[str]:
    return [f"fmi{fmi_version}Functions.c", *_COMMON_SOURCES, "model.c", *spec.extra_c]
