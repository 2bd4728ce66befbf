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
    """A scalar Float64 FMU variable (value reference = position in the list)."""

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
    resources: dict[str, bytes] = field(default_factory=dict)     # files for resources/
    stop_time: float = 1.0
    step_size: float = 1e-3
    key_material: bytes = b""
    # fmi2GetDirectionalDerivative / fmi3GetDirectionalDerivative and GetAdjointDerivative
    # (the model's C implements them: the plant, from CasADi's AD of its equations)
    directional_derivatives: bool = False

    def add(self, v: _V) -> int:
        v.vr = len(self.variables)
        self.variables.append(v)
        return v.vr


def _new_spec(kind: str, identifier: str, description: str) -> _Spec:
    spec = _Spec(kind, identifier, description, [], {}, [], {}, {})
    spec.add(_V("time", "s", "Simulation time", "independent", "continuous"))
    return spec


def _param(spec: _Spec, name, unit, desc, start, lo=None, hi=None, tunable=True) -> int:
    return spec.add(_V(name, unit, desc, "parameter", "tunable" if tunable else "fixed",
                       "exact", float(start), lo, hi))


def _constant(spec: _Spec, name, desc, value, unit: str = "1") -> int:
    return spec.add(_V(name, unit, desc, "local", "constant", "exact", float(value)))


def _identifier(name: str) -> str:
    ident = re.sub(r"[^A-Za-z0-9_]", "_", name)
    if not ident or not (ident[0].isalpha() or ident[0] == "_"):
        ident = "m_" + ident
    return ident
