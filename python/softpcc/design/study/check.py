"""A study's runs checked before any of them starts (``softpcc sweep``'s first step).

Every distinct set of a run's overrides is read as the run will read it --
scenario keys through :func:`softpcc.scenario.load_scenario`, ``plant.*`` and
``plant_scale.*`` against the plant's parameters -- so a typo in a study file,
in ``--grid``/``--sample`` or ``--set`` stops the study at once, with the
scenario's one-line error and where the key was given.
"""

from __future__ import annotations

from pathlib import Path

import json

from softpcc.errors import SoftPCCError

__all__ = ["validate_study", "key_sources"]


def key_sources(study_file=None, base=None, grid=None, sample=None, file_data=None) -> dict:
    """Where each parameter key was given: ``"<file>: [grid]"``, ``"--grid"``, ``"--set"`` ...

    ``file_data``: the study file's parsed TOML (its keys are the file's).
    """
    out = {}
    if file_data is not None:
        where = str(study_file)
        for section, keys in (("[base]", file_data.get("base", {})),
                              ("[grid]", file_data.get("grid", {})),
                              ("[monte_carlo.parameters]",
                               file_data.get("monte_carlo", {}).get("parameters", {}))):
            out.update({k: f"{where}: {section}" for k in keys})
    out.update({k: "--set" for k in base or {}})
    out.update({k: "--grid" for k in grid or {}})
    out.update({k: "--sample" for k in sample or {}})
    return out


def validate_study(st, sources: dict | None = None) -> None:
    """Check the overrides of ``st``'s runs (a :class:`softpcc.design.study.Study`).

    Every distinct run of a plain list; of a study's :class:`~softpcc.design.study.Runs`,
    the runs of ``Runs.representatives`` (every grid point, every ``choice`` value,
    each continuous draw at its extremes: a 10 000-run Monte Carlo reads a handful,
    not 10 000 scenarios).  A combination of keys that the scenario rejects only
    together, inside those extremes, is not caught here: that run then fails with
    the reason and the study reports it.

    Raises
    ------
    SoftPCCError
        One line: where the key was given (``sources``), the run, and the
        scenario's own message (file, key, value, allowed range).
    """
    from softpcc.design.study.execution import split_params
    from softpcc.scenario import load_scenario

    sources = sources or {}
    seen = set()
    pick = getattr(st.runs, "representatives", None)
    for i in (pick() if pick else range(len(st.runs))):
        params = st.runs[i]
        merged = {**st.base, **params}
        sig = json.dumps(merged, sort_keys=True, default=str)
        if sig in seen:
            continue
        seen.add(sig)
        try:
            try:
                over, plant, scale = split_params(merged)
            except (TypeError, ValueError):
                bad = next(k for k, v in merged.items() if k.startswith(("plant.", "plant_scale."))
                           and not _is_number(v))
                raise SoftPCCError(f"{bad} = {merged[bad]!r}: must be a number") from None
            sc = load_scenario(st.scenario, overrides=over)
            if not sc.closed_loop:
                raise SoftPCCError(f"{st.scenario}: duration: missing (a study runs closed-loop "
                                   f"scenarios)")
            if sc.plant.fmu is not None:
                _check_external_plant_keys(sc.plant.fmu, plant, scale)
            else:
                _check_plant_keys(sc.robot(), plant, scale)
                if plant or scale:
                    _check_plant_values(sc, plant, scale)
        except SoftPCCError as e:
            key = _culprit(str(e), merged)
            where = sources.get(key, str(st.path or "study")) if key else str(st.path or "study")
            shown = f"{key} = {merged[key]!r}: " if key and not str(e).startswith(key) else ""
            raise SoftPCCError(f"{where}: run {i}: {shown}{' '.join(str(e).split())}") from None


def _is_number(v) -> bool:
    try:
        float(v)
        return True
    except (TypeError, ValueError):
        return False


def _check_external_plant_keys(fmu, plant: dict, scale: dict) -> None:
    """An external plant FMU's ``plant.NAME`` must be one of its parameters; no ``plant_scale``."""
    from fmpy import read_model_description

    if scale:
        raise SoftPCCError(f"plant_scale.{next(iter(scale))}: scales softpcc's model parameters; "
                           f"an external plant FMU's are set by plant.NAME")
    pars = sorted(v.name for v in read_model_description(str(fmu), validate=False).modelVariables
                  if v.causality == "parameter")
    for k in plant:
        if k not in pars:
            raise SoftPCCError(f"plant.{k}: not a parameter of {Path(fmu).name}; its parameters: "
                               f"{', '.join(pars)}")


def _check_plant_keys(robot, plant: dict, scale: dict) -> None:
    from softpcc.model import dynamics as dyn_mod

    names = [v.name for v in dyn_mod.param_vars(robot)]
    per_segment = sorted({nm.split(".", 1)[-1] for nm in names})
    for k in plant:
        if k not in names:
            raise SoftPCCError(f"plant.{k}: unknown plant parameter; known: {', '.join(names)}")
    for k in scale:
        if k not in names and k not in per_segment:
            raise SoftPCCError(f"plant_scale.{k}: unknown plant parameter; known: "
                               f"{', '.join(per_segment)} (every segment) or one of "
                               f"{', '.join(names)}")


def _check_plant_values(sc, plant: dict, scale: dict) -> None:
    """The plant FMU's parameters as the run will set them, each inside the FMU's range.

    A value out of range would fail only when the run sets it; a length (the
    FMU's values are SI) far above its range in a scenario whose ``[units]``
    are not metres gets the hint that ``plant.*`` is in metres.
    """
    from softpcc.design.study.execution import _plant_parameters
    from softpcc.loop.config import loop_config
    from softpcc.model import dynamics as dyn_mod

    robot = sc.robot()
    variables = {v.name: v for v in dyn_mod.param_vars(robot)}
    values = _plant_parameters(sc, loop_config(sc), plant, scale)
    for name, x in values.items():
        v = variables[name]
        if v.min <= x <= v.max:
            continue
        key = f"plant.{name}" if name in plant else next(
            (f"plant_scale.{k}" for k in scale if k in (name, name.split(".", 1)[-1])), f"plant.{name}")
        hint = ""
        if v.unit in ("m", "m2") and x > v.max and sc.units.length != "m":
            hint = (f"; plant.* values are the FMU's, in SI ({v.unit}) whatever [units] says "
                    f"(length = \"{sc.units.length}\"): {x:g} {v.unit} is "
                    f"{x / sc.units.length_scale ** (2 if v.unit == 'm2' else 1):g} "
                    f"{sc.units.length}{'^2' if v.unit == 'm2' else ''}")
        raise SoftPCCError(f"makes the plant's {name} = {x:.6g} {v.unit} ({key}), outside the "
                           f"FMU's range [{v.min:g}, {v.max:g}]{hint}")


def _culprit(message: str, merged: dict) -> str | None:
    """The override key a scenario error is about (it, or its last dotted part, named)."""
    for k in merged:
        last = k.rsplit(".", 1)[-1]
        if k in message or f" {last} = " in message or f"{last}:" in message:
            return k
    return None
