"""The loop's wiring: which FMU variable feeds which, and the FMUs opened and wired from it.

:func:`loop_connections` lists every connection of the closed loop by name
(both ends of a connection carry the same name, ``fmus/VARIABLES.md``); the
master (:func:`_open_fmus`, called by :func:`softpcc.loop.master.simulate`)
and the SSP (:mod:`softpcc.export.ssp`) are both wired from it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from softpcc.fmi import build as fmi_build
from softpcc.loop.config import LoopConfig
from softpcc.loop.reference import Reference
from softpcc.model import dynamics as dyn_mod
from softpcc.model import names as names_mod
from softpcc.model.robot import Robot


@dataclass
class _Wiring:
    """The open FMUs, their bound signals and the per-step frame they read into.

    Every recorded signal lives in one per-step ``frame`` -- the FMU outputs
    are read into it, the loop step writes its outputs into it -- so
    recording a step is one row copy; a sensor's slots keep its last (held)
    output.  ``at`` maps a group (``y, p, u, imu, cam, q_hat``) to its slice
    of the frame.
    """

    plant: object
    reg: object
    imu: object
    cam: object
    frame: np.ndarray
    at: dict
    y_sig: object
    u_sig: object
    reg_in: object
    reg_out: object
    imu_in: object
    imu_out: object
    cam_in: object
    cam_out: object
    cam_vis: object
    """The camera's Boolean ``cam.seg<i>.visible`` (read with fmi*GetBoolean, as 0.0 / 1.0
    into the frame after ``cam_out``'s measured positions)."""
    snames: list
    unames: list
    end_names: list
    fmu_info: dict
    plant_states: bool = True
    """The plant gives its PCC states ``q.*`` (false for an external plant FMU without them:
    their slots of the frame stay NaN and ``results.csv`` has no ``q.*`` columns)."""


def loop_connections(robot: Robot) -> list[tuple[str, str, str, str]]:
    """The loop's connections: ``(source, variable, destination, variable)``, every one by name.

    Roles: the FMUs ``plant``, ``regulator``, ``imu``, ``camera`` and the
    ``controller`` (estimator + law; compiled in the master, or the controller
    FMU of :mod:`softpcc.export.controller_fmu` in an SSP).  Both ends of a
    connection carry the same name (``fmus/VARIABLES.md``): the plant's, or the
    sensor's measurement / the command.  :func:`_open_fmus` wires the FMUs from
    this list, :mod:`softpcc.export.ssp` writes it as the SSP's connections.
    """
    N = robot.n_segments
    snames = names_mod.state_names(robot)
    unames = names_mod.input_names(robot)
    cam_meas, cam_vis = fmi_build.camera_output_names(N)
    out = [("controller", u + "_cmd", "regulator", u + "_cmd") for u in unames]
    out += [("regulator", u, "plant", u) for u in unames]
    out += [("plant", nm, "imu", nm) for nm in names_mod.tip_rotation_names()
            + names_mod.tip_angular_velocity_names()]
    out += [("plant", nm, "camera", nm) for nm in names_mod.segment_end_names(N)]
    out += [("plant", "q." + s, "controller", "q." + s) for s in snames]
    out += [("imu", nm, "controller", nm) for nm in fmi_build.IMU_OUTPUTS[:3]]
    out += [("camera", nm, "controller", nm) for nm in cam_meas + cam_vis]
    return out


def plant_signals(robot: Robot, states: bool = False) -> list[tuple[str, str, str]]:
    """``(name, causality, unit)`` of every plant variable the loop connects (:func:`loop_connections`).

    The plant's inputs ``seg<i>.p<j>`` [Pa], its outputs to the IMU, the camera
    and the tip ``tip.x|y|z`` [m]; with ``states`` also the PCC states
    ``q.<state>`` the controller reads with the true-state estimator.
    """
    conns = loop_connections(robot)
    out = [(nm, "input", "Pa") for nm in _inputs_of(conns, "plant")]
    out += [(f"tip.{c}", "output", "m") for c in "xyz"]
    for src, nm, dst, _ in conns:
        if src != "plant" or (dst == "controller" and not states):
            continue
        unit = (names_mod.state_unit(nm[2:]) if nm.startswith("q.") else
                "rad/s" if nm.startswith("tip.w") else "1" if nm.startswith("tip.R") else "m")
        out.append((nm, "output", unit))
    return out


def check_plant_interface(robot: Robot, cfg: LoopConfig) -> None:
    """Check an external plant FMU (``cfg.plant_fmu``) has every signal the loop connects.

    By name (after ``cfg.plant_map``, our name -> its name), causality and
    unit (:func:`plant_signals`; the PCC states only with ``[estimator] kind =
    "true"``), read from its ``modelDescription.xml``, and that it is a
    co-simulation FMU of FMI 2.0 or 3.0.

    Raises
    ------
    SoftPCCError
        One line naming the file, the variable and what was expected and found.
    """
    import difflib

    from fmpy import read_model_description

    from softpcc.errors import SoftPCCError
    from softpcc.fmi.units import same_unit

    path = cfg.plant_fmu
    try:
        md = read_model_description(str(path), validate=False)
    except Exception as exc:  # fmpy raises many kinds
        raise SoftPCCError(f"{path}: not a readable FMU ({exc})") from None
    if md.fmiVersion.split(".")[0] not in ("2", "3") or md.coSimulation is None:
        raise SoftPCCError(f"{path}: FMI {md.fmiVersion} without a co-simulation interface; "
                           f"the loop needs an FMI 2.0 or 3.0 co-simulation plant")
    found = {v.name: v for v in md.modelVariables}
    need = plant_signals(robot, states=cfg.estimator == "true")
    ours = {nm for nm, _, _ in plant_signals(robot, states=True)}  # q.* it may have, mapped
    for k in cfg.plant_map:
        if k not in ours:
            raise SoftPCCError(f"[plant.map] {k}: not a plant signal the loop connects "
                               f"(allowed: {', '.join(sorted(ours))})")
    for name, causality, unit in need:
        theirs = cfg.plant_map.get(name, name)
        label = f"{name!r}" if theirs == name else f"{theirs!r} ([plant.map] {name})"
        v = found.get(theirs)
        if v is None:
            why = (" ([estimator] kind = \"true\" feeds the plant's PCC states to the law: "
                   "an external plant runs from its sensors, use \"kalman\" or \"direct\")"
                   if name.startswith("q.") else "")
            near = difflib.get_close_matches(theirs, list(found), n=1)
            hint = (f"; has {near[0]!r}: name it in [plant.map], \"{name}\" = \"{near[0]}\""
                    if near and not why else "")
            raise SoftPCCError(f"{path}: variable {label}: missing (expected an {causality} "
                               f"[{unit}]){why}{hint}")
        if v.causality != causality:
            raise SoftPCCError(f"{path}: variable {label}: causality {v.causality!r}, "
                               f"expected {causality!r}")
        if v.type not in ("Real", "Float64", "Float32"):
            raise SoftPCCError(f"{path}: variable {label}: type {v.type}, expected a real "
                               f"(Real / Float64)")
        got = v.unit or (v.declaredType.unit if v.declaredType is not None else None)
        if not same_unit(got, unit):
            raise SoftPCCError(f"{path}: variable {label}: unit {got or 'none'!r}, "
                               f"expected {unit!r}")


def plant_has_states(robot: Robot, cfg: LoopConfig) -> bool:
    """True when the loop's plant gives the PCC states ``q.*`` (softpcc's plants always do;
    an external FMU when it has them as outputs, by their ``[plant.map]`` names)."""
    if cfg.plant_fmu is None:
        return True
    from fmpy import read_model_description

    found = {v.name: v.causality for v in
             read_model_description(str(cfg.plant_fmu), validate=False).modelVariables}
    return all(found.get(cfg.plant_map.get(nm, nm)) == "output"
               for nm, _, _ in plant_signals(robot, states=True) if nm.startswith("q."))


def _inputs_of(conns, role: str) -> list[str]:
    return [b for _, _, dst, b in conns if dst == role]


def _outputs_of(conns, role: str, to: str) -> list[str]:
    return [a for src, a, dst, _ in conns if src == role and dst == to]


def _open_fmus(robot: Robot, dyn, reference: Reference, cfg: LoopConfig, fmus: dict,
               logger, opened: list) -> _Wiring:
    """Instantiate the four FMUs (each appended to ``opened`` at once) and resolve their signals."""
    from softpcc.fmi.instance import POOL, Instance

    N, n = robot.n_segments, robot.n_ik * robot.n_segments
    snames = names_mod.state_names(robot)
    unames = names_mod.input_names(robot)
    itf = cfg.interface
    external = cfg.plant_fmu is not None
    if external:
        check_plant_interface(robot, cfg)
        # its own parameters (its start values; plant_parameters names its variables)
        plant_pars = dict(cfg.plant_parameters)
        theirs = lambda names: [cfg.plant_map.get(nm, nm) for nm in names]
    else:
        plant_pars = dict(zip([v.name for v in dyn_mod.param_vars(robot)], dyn.p0))
        # start where the reference starts
        plant_pars.update(zip(map(fmi_build.start_parameter_name, snames[:n]), reference.q[0]))
        plant_pars.update(cfg.plant_parameters)
        states = True
        theirs = list

    def open_one(role, params, interface=itf, path=None):
        if path is not None:  # an external FMU: opened afresh, never pooled
            inst = Instance(path, role, interface, params, logger=logger)
        else:  # reset and reused when this process ran the same FMU before (FMI Reset)
            inst = POOL.acquire(fmus[role], role, interface, params, logger=logger)
        opened.append(inst)
        return inst

    # an external plant is a co-simulation FMU whatever the components are
    plant = open_one("plant", plant_pars, *(("cs", cfg.plant_fmu) if external else ()))
    if external:  # its PCC states are read and recorded if it has them (checked for "true")
        states = all(plant.vars.get(nm) is not None and plant.vars[nm].causality == "output"
                     for nm in theirs(["q." + s_ for s_ in snames]))
    reg = open_one("regulator", {"p_min": robot.p_min, "p_max": robot.p_max, **cfg.regulator})
    # wired by loop_connections (both ends of the same name); the sensors start from the
    # plant's initial pose (their inputs' start values)
    conns = loop_connections(robot)
    imu_in, cam_in = _inputs_of(conns, "imu"), _inputs_of(conns, "camera")
    imu = open_one("imu", {**dict(zip(imu_in, plant.get_by_name(theirs(imu_in)))), **cfg.imu})
    cam = open_one("camera", {**dict(zip(cam_in, plant.get_by_name(theirs(cam_in)))),
                              **cfg.camera})
    fmu_info = {k: {"file": str(inst.path), "fmi_version": inst.md.fmiVersion,
                    "interface": inst.interface}
                for k, inst in zip(("plant", "regulator", "imu", "camera"), (plant, reg, imu, cam))}
    if external:
        fmu_info["plant"].update(external=True, map=dict(cfg.plant_map))

    # the plant's outputs the loop reads, in the order the frame keeps them
    y_names = (_outputs_of(conns, "plant", "controller") + ["tip.x", "tip.y", "tip.z"]
               + imu_in + cam_in)
    if y_names[:2 * n] != ["q." + s for s in snames]:
        raise AssertionError("loop_connections: the controller reads q and q' first")
    nch = 3 * N
    sizes = {"y": len(y_names), "p": nch, "u": nch, "imu": 3, "cam": 4 * N, "q_hat": n}
    at, o = {}, 0
    for key, size in sizes.items():
        at[key] = slice(o, o + size)
        o += size
    frame = np.full(o, np.nan)
    y0 = 0 if states else 2 * n  # without the states their slots stay NaN
    cam_meas, cam_vis = fmi_build.camera_output_names(N)
    if _outputs_of(conns, "camera", "controller") != cam_meas + cam_vis:
        raise AssertionError("loop_connections: the camera gives its positions, then its flags")
    return _Wiring(
        plant, reg, imu, cam, frame, at,
        y_sig=plant.signals(theirs(y_names[y0:]), out=frame[at["y"]][y0:]),
        u_sig=plant.signals(theirs(_inputs_of(conns, "plant"))),
        reg_in=reg.signals(_inputs_of(conns, "regulator")),
        reg_out=reg.signals(_outputs_of(conns, "regulator", "plant"), out=frame[at["p"]]),
        imu_in=imu.signals(imu_in),
        imu_out=imu.signals(_outputs_of(conns, "imu", "controller"), out=frame[at["imu"]]),
        cam_in=cam.signals(cam_in),
        cam_out=cam.signals(cam_meas, out=frame[at["cam"]][:3 * N]),
        cam_vis=cam.bool_signals(cam_vis, out=frame[at["cam"]][3 * N:]),
        snames=snames, unames=unames, end_names=cam_in, fmu_info=fmu_info, plant_states=states)
