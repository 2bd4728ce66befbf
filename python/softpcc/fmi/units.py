"""Units of FMU variables: parsed into SI base exponents, written as ``UnitDefinitions``."""

from __future__ import annotations

import math
import re
from typing import Iterable
from xml.sax.saxutils import quoteattr

_BASE = ("kg", "m", "s", "A", "K", "mol", "cd", "rad")
_UNITS: dict[str, tuple[dict[str, int], float]] = {
    "m": ({"m": 1}, 1.0), "kg": ({"kg": 1}, 1.0), "s": ({"s": 1}, 1.0),
    "A": ({"A": 1}, 1.0), "K": ({"K": 1}, 1.0), "mol": ({"mol": 1}, 1.0),
    "cd": ({"cd": 1}, 1.0), "rad": ({"rad": 1}, 1.0),
    "g": ({"kg": 1}, 1e-3), "mm": ({"m": 1}, 1e-3), "deg": ({"rad": 1}, math.pi / 180),
    "N": ({"kg": 1, "m": 1, "s": -2}, 1.0), "Pa": ({"kg": 1, "m": -1, "s": -2}, 1.0),
    "kPa": ({"kg": 1, "m": -1, "s": -2}, 1e3), "J": ({"kg": 1, "m": 2, "s": -2}, 1.0),
    "W": ({"kg": 1, "m": 2, "s": -3}, 1.0), "Hz": ({"s": -1}, 1.0), "1": ({}, 1.0),
}


def _parse_unit(unit: str) -> tuple[dict[str, int], float]:
    """Base-unit exponents and factor of a unit string.

    Grammar (Modelica/FMI style): factors joined by ``.`` or ``*``, ``/``
    divides by the next factor, a factor is a unit name with an optional
    integer exponent (``m2``, ``s^-1``), ``1`` or a parenthesised
    expression: ``"m/s2"``, ``"J.m2.s"``, ``"1/(m.s)"``.
    """
    tokens = re.findall(r"[A-Za-z]+\^?-?\d*|\d+|[./*()]|\S", unit.replace(" ", ""))
    pos = 0

    def factor() -> tuple[dict[str, int], float]:
        nonlocal pos
        if pos >= len(tokens):
            raise ValueError(f"unknown unit {unit!r} (unexpected end)")
        tok = tokens[pos]
        pos += 1
        if tok == "(":
            res = expr()
            if pos >= len(tokens) or tokens[pos] != ")":
                raise ValueError(f"unknown unit {unit!r} (missing ')')")
            pos += 1
            return res
        if tok == "1":
            return {}, 1.0
        mt = re.fullmatch(r"([A-Za-z]+)\^?(-?\d+)?", tok)
        if not mt or mt.group(1) not in _UNITS:
            raise ValueError(f"unknown unit {unit!r} (token {tok!r})")
        base, f = _UNITS[mt.group(1)]
        e = int(mt.group(2) or 1)
        return {b: be * e for b, be in base.items()}, f ** e

    def expr() -> tuple[dict[str, int], float]:
        nonlocal pos
        exps, fac = factor()
        exps = dict(exps)
        while pos < len(tokens) and tokens[pos] in "./*":
            op = tokens[pos]
            pos += 1
            e2, f2 = factor()
            sign = -1 if op == "/" else 1
            for b, be in e2.items():
                exps[b] = exps.get(b, 0) + sign * be
            fac *= f2 ** sign
        return exps, fac

    if unit in ("", "1"):
        return {}, 1.0
    exps, fac = expr()
    if pos != len(tokens):
        raise ValueError(f"unknown unit {unit!r} (trailing {tokens[pos]!r})")
    return {b: e for b, e in exps.items() if e}, fac


DISPLAY_UNITS = {"m": ("mm", 1e3), "rad": ("deg", 180.0 / math.pi),
                 "rad/s": ("deg/s", 180.0 / math.pi), "Pa": ("kPa", 1e-3)}
"""Display unit of an SI unit (the scenarios' mm, deg, kPa) and its factor:
value in the display unit = factor * value in the unit (FMI 2.0 2.2.2, FMI 3.0 2.4.3)."""


def display_unit(unit: str) -> str | None:
    """The display unit of ``unit`` (:data:`DISPLAY_UNITS`), or None."""
    return DISPLAY_UNITS.get(unit, (None, 1.0))[0]


def _unit_definitions(units: Iterable[str]) -> str:
    lines = ["  <UnitDefinitions>"]
    for u in sorted(set(units)):
        exps, factor = _parse_unit(u)
        attrs = "".join(f' {b}="{exps[b]}"' for b in _BASE if b in exps)
        if factor != 1.0:
            attrs += f' factor="{factor!r}"'
        lines.append(f"    <Unit name={quoteattr(u)}>")
        lines.append(f"      <BaseUnit{attrs}/>")
        if u in DISPLAY_UNITS:
            name, f = DISPLAY_UNITS[u]
            lines.append(f'      <DisplayUnit name="{name}" factor="{f!r}"/>')
        lines.append("    </Unit>")
    lines.append("  </UnitDefinitions>")
    return "\n".join(lines)


def same_unit(a: str | None, b: str | None) -> bool:
    """True when two unit strings denote the same unit (``"m/s2"`` and ``"m.s-2"``; None is ``"1"``).

    An unknown unit is the same only as the identical string.
    """
    a, b = a or "1", b or "1"
    if a == b:
        return True
    try:
        (ea, fa), (eb, fb) = _parse_unit(a), _parse_unit(b)
    except ValueError:
        return False
    return ea == eb and math.isclose(fa, fb, rel_tol=1e-12)
