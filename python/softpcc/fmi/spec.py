"""The description of one FMU before it is written: its variables and their dependencies.

:class:`_Spec` is what :mod:`softpcc.fmi.components` and the plant's spec in
:mod:`softpcc.fmi.build` fill in and what the writers of modelDescription.xml
and config.h (:mod:`softpcc.fmi.build`) read.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

@dataclass
class _V:
    """A scalar FMU variable (value reference = position in the list).

    ``type`` is the FMI 2 name (Real, Integer, Boolean, Enumeration; FMI 3:
    Float64, Int32, Boolean, Enumeration); every value is a double in the C layer."""

    name: str
    unit: str
    description: str
    causality: str                      # parameter, input, output, local, independent
    variability: str                    # fixed, tunable, discrete, continuous
    initial: str | None = None          # exact, calculated, approx or None
    start: float | None = None
    min: float | None = None
    max: float | None = None
    derivative: int | None = None       # vr of the state this is the derivative of
    vr: int = -1
    nominal: float | None = None        # magnitude (solvers' scaling); default by unit
    type: str = "Real"                  # Real, Integer, Boolean or Enumeration
    items: tuple[tuple[str, str], ...] = ()     # Enumeration: (name, description), value = index
    declared_type: str | None = None    # Enumeration: the name of its type


@dataclass
class _Spec:
    """Everything needed to write one FMU (both FMI versions)."""

    kind: str                           # plant, regulator, imu, camera
    identifier: str
    description: str
    variables: list[_V]
    macros: dict[str, int]              # name -> value (VR_* and sizes) for config.h
    states: list[tuple[int, int]]       # (state vr, derivative vr)
    output_deps: dict[int, tuple[list[int], str]]   # output vr -> (known vrs, kind)
    derivative_deps: dict[int, list[int]]           # derivative vr -> known vrs
    # initial unknown vr -> knowns at initialisation (inputs, exact start values)
    initial_deps: dict[int, list[int]] = field(default_factory=dict)
    extra_sources: dict[str, str] = field(default_factory=dict)   # generated files
    extra_c: tuple[str, ...] = ()       # extra C files among extra_sources
    hot_c: tuple[str, ...] = ()         # of extra_c: compiled with build.HOT_CFLAGS too
    resources: dict[str, bytes] = field(default_factory=dict)     # files for resources/
    stop_time: float = 1.0
    step_size: float = 1e-3
    tolerance: float = 1e-6             # DefaultExperiment: a model-exchange solver's tolerance
    key_material: bytes = b""
    # fmi2GetDirectionalDerivative / fmi3GetDirectionalDerivative and GetAdjointDerivative
    # (the model's C implements them: the plant and the controller from CasADi's AD of
    # their generated functions, the regulator and sensors as their partials at the
    # current instant, productOfPartials in fmus/src/common.c)
    directional_derivatives: bool = False

    def add(self, v: _V) -> int:
        v.vr = len(self.variables)
        self.variables.append(v)
        return v.vr


def _new_spec(kind: str, identifier: str, description: str) -> _Spec:
    spec = _Spec(kind, identifier, description, [], {}, [], {}, {})
    spec.add(_V("time", "s", "Simulation time", "independent", "continuous"))
    return spec


def _param(spec: _Spec, name, unit, desc, start, lo=None, hi=None, tunable=True,
           type: str = "Real", items: tuple = (), declared_type: str | None = None) -> int:
    return spec.add(_V(name, unit, desc, "parameter", "tunable" if tunable else "fixed",
                       "exact", float(start), lo, hi, type=type, items=items,
                       declared_type=declared_type))


def _int_param(spec: _Spec, name, desc, start, lo, hi, tunable=True) -> int:
    """An Integer parameter (FMI 3: Int32): whole numbers in [lo, hi] only."""
    return _param(spec, name, "", desc, start, lo, hi, tunable, type="Integer")


def _enum_param(spec: _Spec, name, desc, start, type_name: str, items, tunable=True) -> int:
    """An Enumeration parameter of the type ``type_name`` with ``items`` ((name, description),
    values 0, 1, ...)."""
    return _param(spec, name, "", desc, start, 0, len(items) - 1, tunable, type="Enumeration",
                  items=tuple(items), declared_type=type_name)


def _constant(spec: _Spec, name, desc, value, unit: str = "1", type: str = "Real") -> int:
    return spec.add(_V(name, "" if type != "Real" else unit, desc, "local", "constant",
                       "exact", float(value), type=type))


def _identifier(name: str) -> str:
    ident = re.sub(r"[^A-Za-z0-9_]", "_", name)
    if not ident or not (ident[0].isalpha() or ident[0] == "_"):
        ident = "m_" + ident
    return ident
