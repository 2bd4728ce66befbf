"""Scenario files: reading, strict validation and conversion to SI.

:func:`load_scenario` reads a TOML file into a :class:`~softpcc.scenario.schema.Scenario`;
the schema and the unit rules are in :mod:`softpcc.scenario.schema`.
"""

from __future__ import annotations

import math
import os
import tomllib
from dataclasses import asdict, fields
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from softpcc.errors import NO_VALUE, ScenarioError
from softpcc.model.robot import GRAVITY, Robot, Segment, default_segment, make_robot
from softpcc.model.trajectories import (ANGLE_UNITS, LENGTH_UNITS, PAPER_TRAJECTORIES, Trajectory,
                           evaluate_constant, expr_trajectory, to_si, load_csv_trajectory, paper_trajectory)

from softpcc.scenario.schema import (Scenario, Units, RobotSpec, TrajectorySpec, PieceSpec, IKSpec, ControllerSpec, RegulatorSpec, IMUSpec, CameraSpec, SensorsSpec, EstimatorSpec, SimulationSpec, TuningSpec, OutputsSpec, DisturbanceSpec, FEEDFORWARD_TERMS,
                                     PlantSpec, UncertaintySpec, PLANT_SCALE_KEYS, UNCERTAINTY_GROUPS)

__all__ = ["load_scenario", "scenario_from_dict"]

_REQUIRED: Any = object()


# --------------------------------------------------------------------------
# Reading helpers
# --------------------------------------------------------------------------

def _fmt_bound(v: float, scale: float, unit: str) -> str:
    x = v / scale
    s = f"{x:.6g}"
    return f"{s} {unit}" if unit else s


def _quote_hint(v: Any, choices: Sequence[Any], key: str) -> str:
    """A hint when TOML read a wanted string as a boolean or a number (``--set k=true``)."""
    if isinstance(v, str) or not all(isinstance(c, str) for c in choices):
        return ""
    text = str(v).lower() if isinstance(v, bool) else str(v)
    if text in choices:
        return (f" (TOML read {text} as a {type(v).__name__}: quote it, "
                f"--set {key}='\"{text}\"', or {key.rsplit('.', 1)[-1]} = \"{text}\" in the file)")
    return f" (got a {type(v).__name__}; the choices are strings in quotes)"


class _Section:
    """A TOML table being validated; rejects unknown keys on construction."""

    def __init__(self, file: str, label: str, data: Any, allowed: Sequence[str],
                 value_for_type_error: Any = NO_VALUE) -> None:
        self.file = file
        self.label = label
        if not isinstance(data, dict):
            raise ScenarioError(file, label or None, data if not isinstance(data, list) else NO_VALUE,
                                "must be a table" + (f" (keys: {', '.join(allowed)})" if allowed else ""))
        self.data = data
        self.allowed = tuple(allowed)
        for k, v in data.items():
            if k not in self.allowed:
                shown = NO_VALUE if isinstance(v, dict) else v
                what = "unknown section" if isinstance(v, dict) else "unknown key"
                name = self.key(k)
                if isinstance(v, dict):
                    name = f"[{self.label[1:-1]}.{k}]" if self.label.startswith("[") else f"[{k}]"
                raise ScenarioError(file, name, shown,
                                    f"{what} (allowed: {', '.join(self.allowed) or 'none'})")

    def key(self, k: str) -> str:
        if self.label:
            return f"{self.label} {k}"
        return k

    def error(self, k: str, problem: str, value: Any = _REQUIRED) -> ScenarioError:
        v = self.data.get(k, NO_VALUE) if value is _REQUIRED else value
        return ScenarioError(self.file, self.key(k), v, problem)

    def has(self, k: str) -> bool:
        return k in self.data

    def _missing(self, k: str, what: str) -> ScenarioError:
        return ScenarioError(self.file, self.key(k), NO_VALUE, f"missing (required: {what})")

    def number(self, k: str, default: Any = _REQUIRED, *, scale: float = 1.0, unit: str = "",
               ge: float | None = None, gt: float | None = None, le: float | None = None,
               lt: float | None = None, integer: bool = False, allow_inf: bool = False,
               value: Any = _REQUIRED, label: str | None = None) -> Any:
        """A number (int accepted for floats), scaled to SI, with range checks in SI."""
        what = "an integer" if integer else "a number"
        rng = self._range_text(scale, unit, ge, gt, le, lt)
        if value is _REQUIRED:
            if k not in self.data:
                if default is _REQUIRED:
                    raise self._missing(k, what + (f" {rng}" if rng else ""))
                return default
            v = self.data[k]
        else:
            v = value
        key = label or k
        if isinstance(v, bool) or not isinstance(v, (int, float)) or (integer and not isinstance(v, int)):
            raise self.error(key, f"must be {what}" + (f" {rng}" if rng else ""), v)
        if not integer and not math.isfinite(v) and not (allow_inf and v == math.inf):
            raise self.error(key, "must be a finite number" + (f" {rng}" if rng else ""), v)
        x = v if integer else to_si(float(v), scale)
        if (ge is not None and not x >= ge) or (gt is not None and not x > gt) or \
                (le is not None and not x <= le) or (lt is not None and not x < lt):
            raise self.error(key, f"must be {rng}", v)
        return x

    @staticmethod
    def _range_text(scale, unit, ge, gt, le, lt) -> str:
        lo = (">=", ge) if ge is not None else (">", gt) if gt is not None else None
        hi = ("<=", le) if le is not None else ("<", lt) if lt is not None else None
        if lo and hi:
            lb = "[" if lo[0] == ">=" else "("
            rb = "]" if hi[0] == "<=" else ")"
            return f"in {lb}{_fmt_bound(lo[1], scale, '')}, {_fmt_bound(hi[1], scale, unit)}{rb}"
        if lo:
            return f"{lo[0]} {_fmt_bound(lo[1], scale, unit)}"
        if hi:
            return f"{hi[0]} {_fmt_bound(hi[1], scale, unit)}"
        return ""

    def boolean(self, k: str, default: Any = _REQUIRED) -> bool:
        if k not in self.data:
            if default is _REQUIRED:
                raise self._missing(k, "true or false")
            return default
        v = self.data[k]
        if not isinstance(v, bool):
            raise self.error(k, "must be true or false")
        return v

    def string(self, k: str, default: Any = _REQUIRED, choices: Sequence[Any] | None = None) -> Any:
        """The string ``k`` (one of ``choices``, if given)."""
        ch = None if choices is None else ", ".join(f'"{c}"' if isinstance(c, str) else str(c)
                                                    for c in choices)
        if k not in self.data:
            if default is _REQUIRED:
                raise self._missing(k, f"one of {ch}" if ch else "a string")
            return default
        v = self.data[k]
        if choices is not None:
            if v not in choices or isinstance(v, bool) or type(v) is not type(choices[0]):
                dotted = ".".join(x for x in (self.label.strip("[]"), k) if x)
                raise self.error(k, f"must be one of {ch}" + _quote_hint(v, choices, dotted))
            return v
        if not isinstance(v, str):
            raise self.error(k, "must be a string")
        return v

    def existing_file(self, k: str, base: Path | None, what: str) -> Path | None:
        """The file named by the string ``k`` (relative to ``base``), None if absent; it must exist."""
        if not self.has(k):
            return None
        path = Path(self.string(k))
        if not path.is_absolute():
            path = (base or Path.cwd()) / path
        if not path.is_file():
            raise self.error(k, f"no such file ({what})")
        return path

    def numbers(self, k: str, n: int, default: Any = _REQUIRED, *, what: str = "", scalar_ok: bool = True,
                **kw) -> Any:
        """A scalar (broadcast to n) or a list of n numbers, each checked like :meth:`number`."""
        per = f" ({what})" if what else ""
        if k not in self.data:
            if default is _REQUIRED:
                raise self._missing(k, f"a list of {n} numbers{per}")
            return default
        v = self.data[k]
        if isinstance(v, list):
            if len(v) != n:
                raise self.error(k, f"must be {'a number or ' if scalar_ok else ''}a list of "
                                    f"{n} numbers{per}, has {len(v)}")
            out = []
            for i, x in enumerate(v):
                try:
                    out.append(self.number(k, value=x, **kw))
                except ScenarioError as e:
                    raise ScenarioError(self.file, self.key(k), v, f"entry {i + 1}: {e.problem}") from None
            return tuple(out)
        if not scalar_ok:
            raise self.error(k, f"must be a list of {n} numbers{per}")
        try:
            x = self.number(k, **kw)
        except ScenarioError:
            if isinstance(v, (int, float)) and not isinstance(v, bool):
                raise
            raise self.error(k, f"must be a number or a list of {n} numbers{per}") from None
        return (x,) * n


# --------------------------------------------------------------------------
# Sections
# --------------------------------------------------------------------------

RUN_OUT = 1.0
"""How far [s] a closed-loop trajectory's default end lies past the run's end."""

_TOP_KEYS = ("name", "description", "duration", "units", "robot", "trajectory", "ik",
             "controller", "regulator", "sensors", "estimator", "simulation", "outputs",
             "tuning", "plant", "robot_file", "disturbance")
_SEGMENT_FIELDS = tuple(f.name for f in fields(Segment))
_ROBOT_KEYS = ("segments", "planar", "base", "gravity", "p_min", "p_max", "calibration") + _SEGMENT_FIELDS

# per-segment fields: unit kind and range (in SI)
_SEGMENT_RULES: dict[str, dict] = {
    "L0": dict(unit="length", gt=0.0),
    "links": dict(integer=True, ge=1),
    "strain_min": dict(gt=-1.0, lt=1.0),
    "strain_max": dict(gt=-1.0, lt=10.0),
    "theta_max": dict(unit="angle", gt=0.0, le=math.pi),
    "mass": dict(gt=0.0),
    "radius": dict(unit="length", gt=0.0),
    "bellow_area": dict(unit="area", gt=0.0),
    "bellow_offset": dict(unit="length", gt=0.0),
    "a1": dict(), "a2": dict(), "a3": dict(), "a4": dict(), "a5": dict(), "a6": dict(),
    "damping_strain": dict(ge=0.0),
    "damping_curvature": dict(ge=0.0),
}
assert set(_SEGMENT_RULES) == set(_SEGMENT_FIELDS), "keep _SEGMENT_RULES in step with Segment"


def _parse_units(file: str, data: Any) -> Units:
    s = _Section(file, "[units]", data, ("length", "angle"))
    return Units(length=s.string("length", "m", tuple(LENGTH_UNITS)),
                 angle=s.string("angle", "rad", tuple(ANGLE_UNITS)))


def _parse_robot(file: str, data: Any, units: Units) -> tuple[RobotSpec, Robot]:
    s = _Section(file, "[robot]", data, _ROBOT_KEYS)
    list_lengths = {k: len(v) for k, v in s.data.items() if k in _SEGMENT_FIELDS and isinstance(v, list)}
    if s.has("segments"):
        n = s.number("segments", integer=True, ge=1, le=64)
    elif list_lengths:
        n = next(iter(list_lengths.values()))
    else:
        n = 1
    planar = s.boolean("planar", False)
    base = s.string("base", "up", ("up", "down"))
    gravity = s.number("gravity", GRAVITY, ge=0.0, unit="m/s^2")
    p_min = s.number("p_min", -60e3, lt=0.0, unit="Pa")
    p_max = s.number("p_max", 60e3, gt=0.0, unit="Pa")
    scales = {"length": (units.length_scale, units.length), "angle": (units.angle_scale, units.angle),
              "area": (units.length_scale ** 2, f"{units.length}^2")}
    per_seg: list[dict] = [dict() for _ in range(n)]
    for name in _SEGMENT_FIELDS:
        if not s.has(name):
            continue
        rule = dict(_SEGMENT_RULES[name])
        ukind = rule.pop("unit", None)
        scale, unit = scales[ukind] if ukind else (1.0, "")
        vals = s.numbers(name, n, what="one per segment", scale=scale, unit=unit, **rule)
        for i, v in enumerate(vals):
            per_seg[i][name] = v
    # cross checks per segment
    for i, ov in enumerate(per_seg):
        lo = ov.get("strain_min", Segment.strain_min)
        hi = ov.get("strain_max", Segment.strain_max)
        if not lo < hi:
            key = "strain_max" if "strain_max" in ov else "strain_min"
            raise s.error(key, f"strain_min must be < strain_max (segment {i + 1}: {lo:g} >= {hi:g})")
    calibration = s.string("calibration", "chain", ("chain", "segment"))
    try:
        segs = tuple(default_segment(p_max=p_max, **ov) for ov in per_seg)
        robot = make_robot(n_segments=n, planar=planar, base=base, gravity=gravity,
                           p_min=p_min, p_max=p_max, segment=segs)
    except ValueError as e:
        raise ScenarioError(file, "[robot]", NO_VALUE, str(e)) from None
    if calibration == "chain" and n > 1 and base == "up" and gravity > 0:
        from softpcc.model.stability import stiffen_upright
        # only the bending stiffness the file leaves to the calibration
        robot = stiffen_upright(robot, keep=[("a4" in ov or "a5" in ov) for ov in per_seg])
    spec = RobotSpec(segments=n, planar=planar, base=base, gravity=gravity, p_min=p_min, p_max=p_max,
                     segment_overrides=tuple(tuple(sorted(ov.items())) for ov in per_seg),
                     calibration=calibration)
    return spec, robot


def _require_stable(file: str, rspec: RobotSpec, robot: Robot) -> None:
    """Refuse a closed-loop upright chain that buckles under its own weight, saying what to change."""
    if not (robot.base == "up" and robot.gravity > 0 and robot.n_segments > 1):
        return
    from softpcc.model.stability import static_stability
    st = static_stability(robot)
    if st.stable:
        return
    i = st.weakest
    need = robot.segments[i].a4 * st.required_factor[i]
    given = any("a4" in dict(ov) or "a5" in dict(ov) for ov in rspec.segment_overrides)
    how = ("raise [robot] a4 (and a5) of the lower segments" if given else
           'leave [robot] calibration at "chain" (the default)')
    raise ScenarioError(file, "[robot] a4", [s.a4 for s in robot.segments],
                        f"the upright chain buckles under its own weight (straight pose unstable, "
                        f"segment {i + 1} needs a4 >= {need:.3g} J/rad^2 to hold the weight above "
                        f"it with a margin of 2); {how}, or hang it (base = \"down\")")


_PLANT_KEYS = ("model", "sections", "scale", "regulator", "uncertainty", "fmu", "map")


def _parse_plant(file: str, data: Any, n: int, base: Path | None = None,
                 robot: Robot | None = None) -> PlantSpec:
    seg_keys = tuple(f"seg{i}" for i in range(1, n + 1))
    s = _Section(file, "[plant]", data, _PLANT_KEYS + _PLANT_TRUE_KEYS + seg_keys)
    if s.has("fmu") or s.has("map"):
        return _parse_external_plant(file, s, base or Path.cwd(), seg_keys)
    true_robot, true_file = _plant_robot(file, s, base or Path.cwd(), robot)
    parameters = _plant_values(file, s, seg_keys, robot)
    model = s.string("model", "pcc", ("pcc", "sections"))
    if s.has("sections") and model != "sections":
        raise s.error("sections", 'only with model = "sections"')
    sections = s.number("sections", 5, integer=True, ge=1, le=50) if model == "sections" else None
    sc = _Section(file, "[plant.scale]", s.data.get("scale", {}), PLANT_SCALE_KEYS)
    per_seg: list[dict] = [dict() for _ in range(n)]
    for name in PLANT_SCALE_KEYS:
        if sc.has(name):
            vals = sc.numbers(name, n, what="one per segment", gt=0.0, le=100.0)
            targets = ("damping_strain", "damping_curvature") if name == "damping" else (name,)
            for i, v in enumerate(vals):
                for t in targets:
                    per_seg[i][t] = per_seg[i].get(t, 1.0) * v
    rg = _Section(file, "[plant.regulator]", s.data.get("regulator", {}),
                  ("delay_offset", "lag_scale", "gain"))
    un = _Section(file, "[plant.uncertainty]", s.data.get("uncertainty", {}),
                  ("seed", "distribution", "all") + tuple(UNCERTAINTY_GROUPS))
    dist = un.string("distribution", "uniform", ("uniform", "normal"))
    hi = 0.9 if dist == "uniform" else 0.3
    default = un.number("all", 0.0, ge=0.0, le=hi)
    spreads = tuple((g, un.number(g, default, ge=0.0, le=hi)) for g in UNCERTAINTY_GROUPS)
    return PlantSpec(model=model, sections=sections,
                     scale=tuple(tuple(sorted(ov.items())) for ov in per_seg),
                     robot_file=true_file, robot=true_robot, parameters=parameters,
                     delay_offset=rg.number("delay_offset", 0.0, ge=-10.0, le=10.0, unit="s"),
                     lag_scale=rg.number("lag_scale", 1.0, gt=0.0, le=100.0),
                     gain=rg.number("gain", 1.0, gt=0.0, le=10.0),
                     uncertainty=UncertaintySpec(seed=un.number("seed", 0, integer=True, ge=0),
                                                 distribution=dist,
                                                 spreads=tuple((g, v) for g, v in spreads if v > 0)))


def _parse_external_plant(file: str, s: _Section, base: Path, seg_keys: tuple = ()) -> PlantSpec:
    """``[plant] fmu`` (an external plant FMU) and ``[plant.map]``; softpcc's model keys refused."""
    if not s.has("fmu"):
        raise ScenarioError(file, "[plant.map]", NO_VALUE,
                            "only with [plant] fmu (an external plant FMU)")
    for k in ("model", "sections", "scale", "uncertainty", *_PLANT_TRUE_KEYS, *seg_keys):
        if s.has(k):
            table = isinstance(s.data[k], dict)
            raise ScenarioError(file, f"[plant.{k}]" if table else f"[plant] {k}",
                                NO_VALUE if table else s.data[k],
                                "does not apply to an external plant FMU ([plant] fmu): "
                                "it changes softpcc's own model")
    name = s.string("fmu")
    path = Path(name) if Path(name).is_absolute() else base / name
    if not path.is_file():
        raise s.error("fmu", f"file not found ({path})")
    mp = s.data.get("map", {})
    if not isinstance(mp, dict):
        raise ScenarioError(file, "[plant.map]", NO_VALUE,
                            'must be a table of "our name" = "their name"')
    for k, v in mp.items():
        if not isinstance(v, str) or not v:
            raise ScenarioError(file, f"[plant.map] {k}", v,
                                "must be the external FMU's variable name (a string)")
    rg = _Section(file, "[plant.regulator]", s.data.get("regulator", {}),
                  ("delay_offset", "lag_scale", "gain"))
    return PlantSpec(fmu=path.resolve(), map=tuple(sorted(mp.items())),
                     delay_offset=rg.number("delay_offset", 0.0, ge=-10.0, le=10.0, unit="s"),
                     lag_scale=rg.number("lag_scale", 1.0, gt=0.0, le=100.0),
                     gain=rg.number("gain", 1.0, gt=0.0, le=10.0))


_PLANT_TRUE_KEYS = ("robot_file", "gravity")
"""``[plant]``'s keys for the true robot (besides ``seg<i>`` tables of FMU values)."""


def _read_robot_file(s, base: Path) -> tuple[Path, dict]:
    """The TOML file a section's ``robot_file`` names (relative to ``base``): its path and data."""
    name = s.string("robot_file")
    path = Path(name) if Path(name).is_absolute() else base / name
    try:
        return path, tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as e:
        raise s.error("robot_file", f"cannot read: {e.strerror or e}") from None
    except tomllib.TOMLDecodeError as e:
        raise s.error("robot_file", f"invalid TOML: {e}") from None


def _plant_robot(file: str, s: _Section, base: Path, model: Robot | None) -> tuple:
    """``[plant] robot_file``'s robot and its path, or ``(None, None)``.

    The file is a ``robot.toml`` (``[robot]`` and ``[units]``) or a scenario,
    whose robot (its ``[robot]`` or its own ``robot_file``) is taken.
    """
    if not s.has("robot_file"):
        return None, None
    path, data = _read_robot_file(s, base)
    if "trajectory" in data:  # a scenario: its robot, wherever it comes from
        top = _Section(str(path), "", data, tuple(data))
        units = _parse_units(str(path), data.get("units", {}))
        _, robot = _parse_robot(*_robot_source(str(path), top, units, path.resolve().parent))
    else:
        inc = _Section(str(path), "", data, ("units", "robot"))
        if not inc.has("robot"):
            raise ScenarioError(str(path), "[robot]", NO_VALUE,
                                "missing ([plant] robot_file needs a [robot] section)")
        _, robot = _parse_robot(str(path), inc.data["robot"],
                                _parse_units(str(path), inc.data.get("units", {})))
    if model is not None:
        for what in ("n_segments", "planar", "base"):
            if getattr(robot, what) != getattr(model, what):
                raise s.error("robot_file", f"its robot has {what} = {getattr(robot, what)!r}, "
                                            f"[robot] {getattr(model, what)!r}: the plant FMU is "
                                            f"built for [robot]'s structure; they must agree")
    return robot, path


def _plant_values(file: str, s: _Section, seg_keys: tuple, robot: Robot | None) -> tuple:
    """``[plant.seg<i>]`` and ``[plant] gravity``: absolute plant FMU values (SI), range-checked."""
    from softpcc.model.dynamics import param_vars

    if robot is None or not (s.has("gravity") or any(s.has(k) for k in seg_keys)):
        return ()
    variables = {v.name: v for v in param_vars(robot)}
    names = sorted({nm.split(".", 1)[1] for nm in variables if "." in nm})
    out = {}
    if s.has("gravity"):
        out["gravity"] = s.number("gravity", ge=0.0, le=100.0, unit="m/s^2")
    for k in seg_keys:
        if not s.has(k):
            continue
        sec = _Section(file, f"[plant.{k}]", s.data[k], names)
        for name in sec.data:
            v = variables[f"{k}.{name}"]
            x = sec.number(name, unit=v.unit)
            if not v.min <= x <= v.max:
                raise sec.error(name, f"must be in [{v.min:g}, {v.max:g}] {v.unit} (the plant FMU's "
                                      f"value in SI, whatever [units] says)")
            out[v.name] = x
    return tuple(sorted(out.items()))


_TRAJ_COMMON = ("kind", "time_scale")
_EXPR_KEYS = ("t_start", "t_end", "points", "endpoint", "x", "y", "z", "pieces")
_PIECE_KEYS = ("t_start", "t_end", "points", "endpoint", "x", "y", "z")
_PAPER_KEYS = ("name", "t_start", "t_end", "points")
_CSV_KEYS = ("file",)


def _expr_value(sec: _Section, k: str) -> str | float:
    if k not in sec.data:
        raise sec._missing(k, "an expression in t (string) or a number")
    v = sec.data[k]
    if isinstance(v, bool) or not isinstance(v, (str, int, float)):
        raise sec.error(k, "must be an expression in t (string) or a number")
    return v


def _parse_trajectory(file: str, data: Any, units: Units, duration: float | None,
                      base_dir: Path) -> tuple[TrajectorySpec, Trajectory]:
    if data is None:
        raise ScenarioError(file, "[trajectory]", NO_VALUE, "missing section (required: kind = "
                            '"expr", "csv" or "paper")')
    if not isinstance(data, dict):
        raise ScenarioError(file, "[trajectory]", NO_VALUE, "must be a table")
    kind_sec = _Section(file, "[trajectory]", {k: v for k, v in data.items() if k == "kind"}, ("kind",))
    kind = kind_sec.string("kind", choices=("expr", "csv", "paper"))
    extra = {"expr": _EXPR_KEYS, "paper": _PAPER_KEYS, "csv": _CSV_KEYS}[kind]
    s = _Section(file, "[trajectory]", data, _TRAJ_COMMON + extra)
    time_scale = s.number("time_scale", 1.0, gt=0.0, unit="s")
    # a closed-loop run's trajectory goes on one second past the run's end, so
    # that the feedforward previewed by the regulator delay never sees it stop
    span_default = None if duration is None else (duration + RUN_OUT) / time_scale
    Ls = units.length_scale

    if kind == "expr":
        if s.has("pieces"):
            others = [k for k in _PIECE_KEYS if s.has(k)]
            if others:
                raise s.error(others[0], "not allowed together with [[trajectory.pieces]] "
                                         "(give it in each piece)")
            raw = s.data["pieces"]
            if not isinstance(raw, list) or not raw or not all(isinstance(p, dict) for p in raw):
                raise ScenarioError(file, "[trajectory] pieces", NO_VALUE,
                                    "must be a non-empty array of tables [[trajectory.pieces]]")
            pieces, keys = [], []
            for i, p in enumerate(raw):
                label = f"[[trajectory.pieces]] #{i + 1}"
                ps = _Section(file, label, p, _PIECE_KEYS)
                pieces.append(_piece(ps, None, None))
                keys.append(label)
        else:
            t0 = _param(s, "t_start", 0.0)
            t_end_default = _REQUIRED if span_default is None else t0 + span_default
            pieces, keys = [_piece(s, t0, t_end_default)], ["[trajectory]"]
        traj = expr_trajectory([asdict(p) for p in pieces], length_scale=Ls, file=file,
                               piece_keys=keys, name="expression trajectory")
        spec = TrajectorySpec(kind=kind, time_scale=time_scale, pieces=tuple(pieces))
    elif kind == "paper":
        name = s.string("name", choices=tuple(PAPER_TRAJECTORIES))
        d = PAPER_TRAJECTORIES[name]
        if d.fixed:
            for k in ("t_start", "t_end", "points"):
                if s.has(k):
                    raise s.error(k, f"not allowed: {name} is fixed by REFERENCE §8 (4 x 250 points)")
        t0 = _param(s, "t_start", None)
        t_end_default = None
        if d.time_based and span_default is not None:
            t_end_default = (d.t_start if t0 is None else t0) + span_default
        t1 = _param(s, "t_end", t_end_default)
        pts = s.number("points", None, integer=True, ge=2, le=10_000_000)
        a = d.t_start if t0 is None else t0
        b = d.t_end if t1 is None else t1
        if not b > a:
            raise s.error("t_end" if s.has("t_end") else "t_start",
                          f"t_end must be > t_start (t_start = {a:g}, t_end = {b:g})")
        traj = paper_trajectory(name, t0, t1, pts)
        spec = TrajectorySpec(kind=kind, time_scale=time_scale, name=name, t_start=t0, t_end=t1, points=pts)
    else:
        rel = s.string("file")
        path = Path(rel)
        if not path.is_absolute():
            path = base_dir / path
        traj = load_csv_trajectory(path, length_scale=Ls, file=file, key="[trajectory] file", value=rel)
        spec = TrajectorySpec(kind=kind, time_scale=time_scale, file=path)
    return spec, traj


def _param(s: _Section, k: str, default: Any = _REQUIRED) -> Any:
    """A parameter bound: a number or a constant expression string such as "2*pi"."""
    if k in s.data and isinstance(s.data[k], str):
        return evaluate_constant(s.data[k], file=s.file, key=s.key(k))
    if k not in s.data and default is _REQUIRED:
        raise s._missing(k, 'a number or a constant expression such as "2*pi"')
    return s.number(k, default)


def _piece(s: _Section, t0: float | None, t_end_default: Any) -> PieceSpec:
    if t0 is None:
        t0 = _param(s, "t_start")
        t_end_default = _REQUIRED
    t1 = _param(s, "t_end", t_end_default)
    if not t1 > t0:
        raise s.error("t_end", f"must be > t_start = {t0:g}", t1 if not s.has("t_end") else _REQUIRED)
    pts = s.number("points", 1000 if s.label == "[trajectory]" else _REQUIRED, integer=True, ge=2,
                   le=10_000_000)
    endpoint = s.boolean("endpoint", True)
    xyz = [_expr_value(s, c) for c in "xyz"]
    return PieceSpec(t_start=t0, t_end=t1, points=pts, x=xyz[0], y=xyz[1], z=xyz[2], endpoint=endpoint)


def _parse_ik(file: str, data: Any, units: Units, planar: bool) -> IKSpec:
    s = _Section(file, "[ik]", data, ("solver", "tol", "max_iter", "tip_angle", "tip_direction",
                                      "priority", "weight", "model", "online", "actuation",
                                      "bound_margin"))
    tip_angle = None
    if s.has("tip_angle"):
        if not planar:
            raise s.error("tip_angle", "only for a planar robot ([robot] planar = true); "
                                       "use tip_direction in 3D")
        tip_angle = s.number("tip_angle", scale=units.angle_scale, unit=units.angle,
                             ge=-4 * math.pi, le=4 * math.pi)
    tip_direction = None
    if s.has("tip_direction"):
        if planar:
            raise s.error("tip_direction", "only for a spatial robot; use tip_angle for a planar one")
        vec = s.numbers("tip_direction", 3, scalar_ok=False, what="x, y, z")
        norm = math.sqrt(sum(c * c for c in vec))
        if not norm > 1e-12:
            raise s.error("tip_direction", "must be a non-zero vector")
        tip_direction = tuple(c / norm for c in vec)
    return IKSpec(
        solver=s.string("solver", "fast", ("fast", "ipopt", "slsqp")),
        tol=s.number("tol", None, scale=units.length_scale, unit=units.length, gt=0.0),
        max_iter=s.number("max_iter", None, integer=True, ge=1, le=1_000_000),
        tip_angle=tip_angle, tip_direction=tip_direction,
        priority=s.string("priority", "lexicographic", ("lexicographic", "equal")),
        weight=s.number("weight", None, gt=0.0),
        model=s.string("model", "polygon", ("polygon", "arc")),
        online=s.boolean("online", False),
        actuation=s.boolean("actuation", False),
        bound_margin=s.number("bound_margin", None, ge=0.0, le=0.5))


def _parse_controller(file: str, data: Any, n_q: int, base: Path | None = None) -> ControllerSpec:
    s = _Section(file, "[controller]", data, ("kp", "kv", "rate_hz", "feedforward",
                                              "delay_compensation", "feedback", "program",
                                              "learned_feedforward", "repetitive", "repetitive_period",
                                              "repetitive_gain", "repetitive_bandwidth",
                                              "task_ki", "task_kp", "dob_bandwidth"))
    what = f"one per state, {n_q} states"
    kp = s.numbers("kp", n_q, (0.0,) * n_q, what=what, ge=0.0)
    kv = s.numbers("kv", n_q, (0.0,) * n_q, what=what, ge=0.0)
    ff = ("K", "G")
    if s.has("feedforward"):
        v = s.data["feedforward"]
        allowed = ", ".join(f'"{t}"' for t in FEEDFORWARD_TERMS)
        if not isinstance(v, list) or not all(isinstance(x, str) for x in v):
            raise s.error("feedforward", f"must be a list of terms from {allowed}")
        bad = [x for x in v if x not in FEEDFORWARD_TERMS]
        if bad:
            raise s.error("feedforward", f'unknown term "{bad[0]}" (allowed: {allowed})')
        if len(set(v)) != len(v):
            raise s.error("feedforward", "lists a term twice")
        ff = tuple(v)
    program = s.existing_file("program", base, "a pressure program CSV: t [s], seg<i>.p<j> [Pa]")
    learned = s.existing_file("learned_feedforward", base, "feedforward.csv of softpcc learn")
    repetitive = s.boolean("repetitive", False)
    period = s.number("repetitive_period", None, gt=0.0, unit="s")
    if repetitive and period is None:
        raise s.error("repetitive", "needs repetitive_period (s > 0): the reference's period")
    return ControllerSpec(kp=kp, kv=kv, rate_hz=s.number("rate_hz", 250.0, gt=0.0, le=1e6, unit="Hz"),
                          feedforward=ff, delay_compensation=s.boolean("delay_compensation", False),
                          feedback=s.boolean("feedback", True), program=program,
                          learned_feedforward=learned,
                          repetitive=repetitive, repetitive_period=period,
                          repetitive_gain=s.number("repetitive_gain", 0.5, gt=0.0, le=1.0),
                          repetitive_bandwidth=s.number("repetitive_bandwidth", None, gt=0.0,
                                                        unit="Hz"),
                          task_ki=s.number("task_ki", 0.0, ge=0.0, le=1e3, unit="1/s"),
                          task_kp=s.number("task_kp", 0.0, ge=0.0, le=10.0),
                          dob_bandwidth=s.number("dob_bandwidth", 0.0, ge=0.0, le=1e4,
                                                 unit="rad/s"))


def _parse_regulator(file: str, data: Any) -> RegulatorSpec:
    s = _Section(file, "[regulator]", data, ("delay", "tau", "order", "zeta", "rate_limit", "sample_rate"))
    d = RegulatorSpec()
    return RegulatorSpec(
        delay=s.number("delay", d.delay, ge=0.0, le=10.0, unit="s"),
        tau=s.number("tau", d.tau, ge=0.0, le=10.0, unit="s"),
        order=s.string("order", d.order, (1, 2)),
        zeta=s.number("zeta", d.zeta, gt=0.0, le=10.0),
        rate_limit=s.number("rate_limit", None, gt=0.0, unit="Pa/s"),
        sample_rate=s.number("sample_rate", None, gt=0.0, unit="Hz"))


def _parse_sensors(file: str, data: Any, units: Units, seed: int) -> SensorsSpec:
    s = _Section(file, "[sensors]", data, ("imu", "camera"))
    a, au = units.angle_scale, units.angle
    L, lu = units.length_scale, units.length
    di, dc = IMUSpec(), CameraSpec()
    si = _Section(file, "[sensors.imu]", s.data.get("imu", {}),
                  ("rate_hz", "noise_std", "bias", "quantisation", "seed"))
    imu = IMUSpec(
        rate_hz=si.number("rate_hz", di.rate_hz, gt=0.0, le=1e6, unit="Hz"),
        noise_std=si.number("noise_std", di.noise_std, scale=a, unit=au, ge=0.0),
        bias=si.numbers("bias", 3, di.bias, what="roll, pitch, yaw", scale=a, unit=au),
        quantisation=si.number("quantisation", di.quantisation, scale=a, unit=au, ge=0.0),
        seed=si.number("seed", seed * 1000 + 1, integer=True, ge=0))
    sc = _Section(file, "[sensors.camera]", s.data.get("camera", {}),
                  ("rate_hz", "latency", "noise_std", "seed", "fov"))
    cam = CameraSpec(
        rate_hz=sc.number("rate_hz", dc.rate_hz, gt=0.0, le=1e6, unit="Hz"),
        latency=sc.number("latency", dc.latency, ge=0.0, le=10.0, unit="s"),
        noise_std=sc.number("noise_std", dc.noise_std, scale=L, unit=lu, ge=0.0),
        seed=sc.number("seed", seed * 1000 + 2, integer=True, ge=0),
        fov=sc.number("fov", dc.fov, scale=a, unit=au, gt=0.0, lt=math.pi))
    return SensorsSpec(imu=imu, camera=cam)


def _parse_estimator(file: str, data: Any) -> EstimatorSpec:
    s = _Section(file, "[estimator]", data, ("kind", "process_noise", "prediction"))
    return EstimatorSpec(kind=s.string("kind", "kalman", ("kalman", "direct", "true")),
                         process_noise=s.number("process_noise", 1.0, ge=0.0),
                         prediction=s.string("prediction", "constant_velocity",
                                             ("constant_velocity", "model")))


def _parse_simulation(file: str, data: Any, rate_hz: float, n_q: int) -> SimulationSpec:
    s = _Section(file, "[simulation]", data,
                 ("fmi_version", "interface", "step", "seed", "q0", "lead_in"))
    step = s.number("step", 1.0 / rate_hz, gt=0.0, le=10.0, unit="s")
    if abs(step * rate_hz - 1.0) > 1e-9:
        raise ScenarioError(file, "[simulation] step", step,
                            f"must equal the control period 1/rate_hz = {1.0 / rate_hz:g} s "
                            "(the communication step is the control period)")
    return SimulationSpec(
        fmi_version=s.string("fmi_version", 2, (2, 3)),
        interface=s.string("interface", "cs", ("cs", "me")),
        step=step,
        seed=s.number("seed", 0, integer=True, ge=0),
        q0=s.numbers("q0", n_q, (0.0,) * n_q, what=f"one per state, {n_q} states"),
        lead_in=s.number("lead_in", 1.0, ge=0.0, le=1e3, unit="s"))


def _parse_tuning(file: str, data: Any) -> TuningSpec:
    s = _Section(file, "[tuning]", data, tuple(f.name for f in fields(TuningSpec)))
    d = TuningSpec()
    return TuningSpec(
        method=s.string("method", d.method, ("performance", "pole", "lqr")),
        zeta_min=s.number("zeta_min", d.zeta_min, ge=0.0, le=1.0),
        pm_min_deg=s.number("pm_min_deg", d.pm_min_deg, ge=0.0, lt=90.0),
        gm_min_db=s.number("gm_min_db", d.gm_min_db, ge=0.0, le=60.0),
        bandwidth_max=s.number("bandwidth_max", None, gt=0.0, unit="rad/s"),
        zeta_design=s.number("zeta_design", d.zeta_design, gt=0.0, le=2.0),
        disk_alpha_min=s.number("disk_alpha_min", d.disk_alpha_min, gt=0.0, lt=2.0),
        zeta_floor=s.number("zeta_floor", d.zeta_floor, ge=0.0, le=1.0),
        mismatch=s.number("mismatch", d.mismatch, ge=0.0, le=0.9),
        points=s.number("points", d.points, integer=True, ge=1, le=100),
        pade_order=s.number("pade_order", d.pade_order, integer=True, ge=1, le=10),
        design_duration=s.number("design_duration", None, gt=0.0, unit="s"),
        cosim_duration=s.number("cosim_duration", None, gt=0.0, unit="s"),
        cosim=s.boolean("cosim", d.cosim),
        refine=s.boolean("refine", d.refine),
        objective=s.string("objective", d.objective, ("nominal", "worst", "mean")))


def _parse_disturbance(file: str, data: Any, n_segments: int, duration: float | None
                       ) -> DisturbanceSpec:
    s = _Section(file, "[disturbance]", data, tuple(f.name for f in fields(DisturbanceSpec)))
    if s.data and duration is None:
        raise ScenarioError(file, "[disturbance]", NO_VALUE, "only for a closed-loop run (give a duration)")
    t = dict(ge=0.0, le=1e6, unit="s")
    return DisturbanceSpec(
        payload_mass=s.number("payload_mass", 0.0, ge=0.0, le=10.0, unit="kg"),
        payload_t=s.number("payload_t", 0.0, **t),
        push_force=s.numbers("push_force", 3, (0.0, 0.0, 0.0), what="N, world x, y, z",
                             scalar_ok=False, ge=-1e3, le=1e3, unit="N"),
        push_t=s.number("push_t", 0.0, **t),
        push_duration=s.number("push_duration", 0.0, **t),
        leak_bellow=s.number("leak_bellow", 0, integer=True, ge=0, le=3 * n_segments),
        leak_gain=s.number("leak_gain", 1.0, ge=0.0, le=1.0),
        leak_t=s.number("leak_t", 0.0, **t))


def _parse_outputs(file: str, data: Any) -> OutputsSpec:
    s = _Section(file, "[outputs]", data, ("figures", "record", "record_every", "animation",
                                           "animation_frames"))
    record: str | tuple[str, ...] = "all"
    if s.has("record"):
        v = s.data["record"]
        if v == "all":
            record = "all"
        elif isinstance(v, list) and v and all(isinstance(x, str) and x for x in v):
            record = tuple(v)
        else:
            raise s.error("record", 'must be "all" or a non-empty list of signal names')
    return OutputsSpec(figures=s.boolean("figures", True), record=record,
                       record_every=s.number("record_every", 1, integer=True, ge=1),
                       animation=s.boolean("animation", False),
                       animation_frames=s.number("animation_frames", 60, integer=True, ge=1))


# --------------------------------------------------------------------------
# Entry points
# --------------------------------------------------------------------------

def scenario_from_dict(data: Mapping[str, Any], *, file: str | os.PathLike = "<scenario>",
                       base_dir: str | os.PathLike | None = None, path: Path | None = None,
                       default_name: str = "scenario") -> Scenario:
    """Validate parsed TOML data and build a :class:`Scenario`.

    Parameters
    ----------
    data : mapping
        As returned by :func:`tomllib.loads`.
    file : str or path-like
        Name used in error messages.
    base_dir : path-like, optional
        Directory relative CSV paths are resolved against (default: cwd).
    default_name : str
        ``name`` when the data has none.

    Raises
    ------
    ScenarioError
    """
    file = str(file)
    base = Path(base_dir) if base_dir is not None else Path.cwd()
    top = _Section(file, "", dict(data), _TOP_KEYS)
    name = top.string("name", default_name)
    description = top.string("description", "")
    duration = top.number("duration", None, gt=0.0, unit="s")
    units = _parse_units(file, top.data.get("units", {}))
    rspec, robot = _parse_robot(*_robot_source(file, top, units, base))
    n_q = rspec.segments * (2 if rspec.planar else 3)
    tspec, ref = _parse_trajectory(file, top.data.get("trajectory"), units, duration, base)
    if rspec.planar:
        ymax = float(np.max(np.abs(ref.P[:, 1])))
        if ymax > 1e-12:
            raise ScenarioError(file, "[trajectory]", NO_VALUE,
                                f"a planar robot bends in the X-Z plane, so y must be 0 "
                                f"(|y| reaches {ymax / units.length_scale:g} {units.length})")
    ik = _parse_ik(file, top.data.get("ik", {}), units, rspec.planar)
    ctrl = _parse_controller(file, top.data.get("controller", {}), n_q, base)
    reg = _parse_regulator(file, top.data.get("regulator", {}))
    sim = _parse_simulation(file, top.data.get("simulation", {}), ctrl.rate_hz, n_q)
    sensors = _parse_sensors(file, top.data.get("sensors", {}), units, sim.seed)
    est = _parse_estimator(file, top.data.get("estimator", {}))
    outs = _parse_outputs(file, top.data.get("outputs", {}))
    tuning = _parse_tuning(file, top.data.get("tuning", {}))
    if top.has("plant") and duration is None:
        raise ScenarioError(file, "[plant]", NO_VALUE, "only for a closed-loop run (give a duration)")
    plant = _parse_plant(file, top.data.get("plant", {}), rspec.segments, base, robot)
    disturbance = _parse_disturbance(file, top.data.get("disturbance", {}), rspec.segments, duration)
    if plant.delay_offset + reg.delay < 0:
        raise ScenarioError(file, "[plant.regulator] delay_offset", plant.delay_offset,
                            f"must be >= -[regulator] delay = {-reg.delay:g} s (the actual delay is >= 0)")
    if duration is not None:
        _require_stable(file, rspec, robot)
    return Scenario(name=name, description=description, duration=duration, units=units,
                    robot_spec=rspec, trajectory=tspec, ik=ik, controller=ctrl, regulator=reg,
                    sensors=sensors, estimator=est, simulation=sim, outputs=outs,
                    tuning=tuning, plant=plant, disturbance=disturbance, path=path,
                    raw=dict(data), _robot=robot, _reference=ref, _reread=_with_overrides)


def _robot_source(file: str, top: _Section, units: Units, base: Path) -> tuple:
    """Where ``[robot]`` comes from: the scenario, or the file ``robot_file`` names.

    ``robot_file`` (e.g. the ``robot.toml`` that ``softpcc identify`` writes)
    holds a ``[robot]`` section in its own ``[units]``; a scenario that names
    it must not have a ``[robot]`` of its own (one place for the robot).
    """
    if not top.has("robot_file"):
        return file, top.data.get("robot", {}), units
    if top.has("robot"):
        raise top.error("robot_file", "a scenario with robot_file must not have a [robot] section")
    path, data = _read_robot_file(top, base)
    inc = _Section(str(path), "", data, ("units", "robot"))
    if not inc.has("robot"):
        raise ScenarioError(str(path), "[robot]", NO_VALUE, "missing (robot_file needs a [robot] section)")
    return str(path), inc.data["robot"], _parse_units(str(path), inc.data.get("units", {}))


def _with_overrides(sc: Scenario, overrides: Mapping[str, Any]) -> Scenario:
    """``sc`` read again from its data (after any earlier overrides) with more overrides."""
    file = str(sc.path) if sc.path is not None else "<scenario>"
    base = sc.path.resolve().parent if sc.path is not None else None
    data = _apply_overrides(file, dict(sc.raw), overrides)
    return scenario_from_dict(data, file=file, base_dir=base, path=sc.path, default_name=sc.name)


def _apply_overrides(file: str, data: dict, overrides: Mapping[str, Any]) -> dict:
    import copy
    data = copy.deepcopy(data)
    for dotted, value in overrides.items():
        parts = dotted.split(".")
        if not all(parts):
            raise ScenarioError(file, dotted, value, "override key must be 'section.key' or 'key'")
        node = data
        for p in parts[:-1]:
            nxt = node.setdefault(p, {})
            if not isinstance(nxt, dict):
                raise ScenarioError(file, dotted, value, f"cannot override: {p} is not a table")
            node = nxt
        node[parts[-1]] = value
    return data


def load_scenario(path: str | os.PathLike, overrides: Mapping[str, Any] | None = None) -> Scenario:
    """Read, validate and convert a scenario file.

    Parameters
    ----------
    path : path-like
        The TOML file.  Relative CSV paths inside it are resolved against
        its directory.
    overrides : mapping, optional
        ``{"controller.kv": 0.2, "duration": 5.0, ...}``: values that
        replace (or add) keys before validation, as from ``--set``.

    Returns
    -------
    Scenario

    Raises
    ------
    ScenarioError
        The file cannot be read, is not valid TOML, or breaks the schema;
        the message is one line naming the file, key and value.
    """
    p = Path(path)
    file = str(path)
    try:
        text = p.read_bytes().decode("utf-8")
    except OSError as e:
        raise ScenarioError(file, None, NO_VALUE, f"cannot read scenario: {e.strerror or e}") from None
    except UnicodeDecodeError as e:
        raise ScenarioError(file, None, NO_VALUE, f"not UTF-8 text: {e.reason}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ScenarioError(file, None, NO_VALUE, f"invalid TOML: {e}") from None
    if overrides:
        data = _apply_overrides(file, data, overrides)
    return scenario_from_dict(data, file=file, base_dir=p.resolve().parent, path=p,
                              default_name=p.stem)
