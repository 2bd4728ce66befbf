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
    snames: list
    unames: list
    end_names: list
    fmu_info: dict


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


def _inputs_of(conns, role: str) -> list[str]:
    return [b for _, _, dst, b in conns if dst == role]


def _outputs_of(conns, role: str, to: str) -> list[str]:
    return [a for src, a, dst, _ in conns if src == role and dst == to]


def _open_fmus(robot: Robot, dyn, reference: Reference, cfg: LoopConfig, fmus: dict,
               logger, opened: list) -> _Wiring:
    """Instantiate the four FMUs (each appended to ``opened`` at once) and resolve their signals."""
    from softpcc.fmi.instance import POOL

    N, n = robot.n_segments, robot.n_ik * robot.n_segments
    snames = names_mod.state_names(robot)
    unames = names_mod.input_names(robot)
    plant_pars = dict(zip([v.name for v in dyn_mod.param_vars(robot)], dyn.p0))
    # start where the reference starts
    plant_pars.update(zip(map(fmi_build.start_parameter_name, snames[:n]), reference.q[0]))
    plant_pars.update(cfg.plant_parameters)
    itf = cfg.interface

    def open_one(role, params):
        # reset and reused when this process ran the same FMU before (FMI Reset)
        inst = POOL.acquire(fmus[role], role, itf, params, logger=logger)
        opened.append(inst)
        return inst

    plant = open_one("plant", plant_pars)
    reg = open_one("regulator", {"p_min": robot.p_min, "p_max": robot.p_max, **cfg.regulator})
    # wired by loop_connections (both ends of the same name); the sensors start from the
    # plant's initial pose (their inputs' start values)
    conns = loop_connections(robot)
    imu_in, cam_in = _inputs_of(conns, "imu"), _inputs_of(conns, "camera")
    imu = open_one("imu", {**dict(zip(imu_in, plant.get_by_name(imu_in))), **cfg.imu})
    cam = open_one("camera", {**dict(zip(cam_in, plant.get_by_name(cam_in))), **cfg.camera})
    fmu_info = {k: {"file": str(inst.path), "fmi_version": inst.md.fmiVersion, "interface": itf}
                for k, inst in zip(("plant", "regulator", "imu", "camera"), (plant, reg, imu, cam))}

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
    return _Wiring(
        plant, reg, imu, cam, frame, at,
        y_sig=plant.signals(y_names, out=frame[at["y"]]),
        u_sig=plant.signals(_inputs_of(conns, "plant")),
        reg_in=reg.signals(_inputs_of(conns, "regulator")),
        reg_out=reg.signals(_outputs_of(conns, "regulator", "plant"), out=frame[at["p"]]),
        imu_in=imu.signals(imu_in),
        imu_out=imu.signals(_outputs_of(conns, "imu", "controller"), out=frame[at["imu"]]),
        cam_in=cam.signals(cam_in),
        cam_out=cam.signals(_outputs_of(conns, "camera", "controller"), out=frame[at["cam"]]),
        snames=snames, unames=unames, end_names=cam_in, fmu_info=fmu_info)
