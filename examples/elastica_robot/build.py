"""Build the PyElastica rod FMU (``elastica_rod.py``) for a softpcc robot: ``build_rod_fmu``.

Python::

    import runpy
    build = runpy.run_path("examples/elastica_robot/build.py")
    fmu = build["build_rod_fmu"]("out/", scenario="scenarios/e1_circle.toml")

Command line::

    python examples/elastica_robot/build.py scenarios/e1_circle.toml out/

writes ``out/elastica_rod.fmu`` (FMI 3.0 co-simulation, pythonfmu3), the rod's
parameters mapped from the scenario's ``[robot]`` by :func:`rod_parameters`
(``README.md`` beside this file documents the mapping).  A scenario then puts
it in the loop with ``[plant] fmu = "out/elastica_rod.fmu"`` (relative to the
scenario file).

The FMU runs Python: it needs an interpreter with ``pyelastica`` and
``pythonfmu3`` (the package's ``test`` extra), and the importer must load it
in such a process (FMPy in softpcc's own Python does).
"""

from __future__ import annotations

import json
import math
import os
import shutil
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
SLAVE = HERE / "elastica_rod.py"

SHEAR_RATIO = 1.0
"""GA / EA: shear stiffness of the bellows segment relative to its axial stiffness."""
TORSION_RATIO = 2.0 / 3.0
"""GJ / EI: an incompressible solid's G / E = 1/3 on a polar moment 2 I."""
SETTLE_TIME = 0.5
"""Time the rod settles to rest at initialisation [s]."""


def rod_parameters(robot, elements: int = 10) -> dict:
    """The rod's parameters for a one-segment softpcc :class:`~softpcc.model.robot.Robot`.

    The rod has the segment's rest length, mass (uniform), radius (its solid
    disc sets the rotational inertia), bellow area and offset; its stiffness
    is the small-strain limit of the segment's law, ``EA = k_e(0) / L0``,
    ``EI = k_b(0) L0`` (the rod is linear elastic: the law's stiffening,
    ``a2 .. a3``, ``a5 .. a6`` away from rest, is a difference the rod keeps);
    ``GA = SHEAR_RATIO EA``, ``GJ = TORSION_RATIO EI``.  The bellows' lags
    are the PCC model's bending and axial time constants at rest
    (:func:`bellows_lags`: the segment answers a pressure change as the PCC
    model does); the rod's own damping rate (uniform, on every velocity)
    gives its first bending mode the damping ratio :data:`ROD_DAMPING_RATIO`.  The integrator's step is 0.4 of the stability
    limit ``2 / omega_max`` of its stiffest element mode; it settles at
    initialisation with critical damping of its first bending mode.

    Returns
    -------
    dict
        ``{"parameters": {...}, "base_direction": [..], "base_normal": [..]}``,
        the content of the FMU's ``rod.json`` (SI units).
    """
    import numpy as np

    if robot.n_segments != 1:
        raise ValueError(f"the rod example models one segment; the robot has {robot.n_segments}")
    seg = robot.segments[0]
    mu = seg.mass / seg.L0
    EA, EI = seg.k_e(0.0) / seg.L0, seg.k_b(0.0) * seg.L0
    GA, GJ = SHEAR_RATIO * EA, TORSION_RATIO * EI
    lag_b, lag_a = bellows_lags(robot)
    ell = seg.L0 / elements
    J = mu * seg.radius ** 2 / 4.0  # rotational inertia per length about a diameter
    omega_max = max(2.0 * math.sqrt(max(EA, GA) / mu) / ell,
                    2.0 * math.sqrt(max(EI, GJ / 2.0) / J) / ell, math.sqrt(GA / J))
    R = np.asarray(robot.base_rotation, float)
    params = {"L0": seg.L0, "mass": seg.mass, "radius": seg.radius, "EA": EA, "EI": EI,
              "GA": GA, "GJ": GJ, "bellow_area": seg.bellow_area,
              "bellow_offset": seg.bellow_offset,
              "damping": 2.0 * ROD_DAMPING_RATIO * first_bending_frequency(seg.L0, EI, mu),
              "lag_bending": lag_b, "lag_axial": lag_a,
              "gravity": robot.gravity, "elements": float(elements),
              "dt_max": 0.4 * 2.0 / omega_max, "settle_time": SETTLE_TIME,
              "settle_damping": 2.0 * first_bending_frequency(seg.L0, EI, mu)}
    return {"parameters": params, "base_direction": R[:, 2].tolist(),
            "base_normal": R[:, 0].tolist()}


def bellows_lags(robot) -> tuple[float, float]:
    """The bellows' lags [s]: the PCC model's slowest bending and axial time constants at rest.

    The PCC model linearised at rest (default segment: roots -1.28 1/s for
    bending, -137 1/s axial, both overdamped) relaxes to a pressure change
    as ``D q' + K q = H u``: a first-order lag ``D / K`` per mode.  The rod
    gets the same lag between the pressures and the rest curvature /
    extension they set; its own (light) damping is :data:`ROD_DAMPING_RATIO`.
    """
    import numpy as np

    from softpcc.model import dynamics as dyn_mod

    d = dyn_mod.dynamics(robot)
    A, _ = d.linearise(np.zeros(d.n), np.zeros(d.n), np.zeros(d.nu))
    lam, vec = np.linalg.eig(A)
    # each root's mode: the coordinate its eigenvector moves most, in position or
    # rate (0: the strain, else a curvature)
    k = 2 if robot.planar else 3
    coord = np.argmax(np.abs(vec[:k, :]) + np.abs(vec[d.n:d.n + k, :]), axis=0)
    slow = lambda sel: 1.0 / float(np.min(-lam.real[sel]))
    return slow(coord != 0), slow(coord == 0)


ROD_DAMPING_RATIO = 0.5
"""Damping ratio of the rod's first bending mode from its uniform damping rate (2 zeta omega_1)."""


def first_bending_frequency(L0: float, EI: float, mu: float) -> float:
    """First natural frequency [rad/s] of a uniform Euler-Bernoulli cantilever (no gravity)."""
    return 3.516 * math.sqrt(EI / (mu * L0 ** 4))


def scenario_robot(path):
    """The ``[robot]`` of a scenario file, read without its ``[plant]`` (which may name this FMU)."""
    import tomllib

    from softpcc.scenario import scenario_from_dict

    path = Path(path)
    data = tomllib.loads(path.read_text(encoding="utf-8"))
    data.pop("plant", None)
    return scenario_from_dict(data, file=path, base_dir=path.parent, path=path).robot()


def build_rod_fmu(out_dir, robot=None, scenario=None, elements: int = 10,
                  name: str = "elastica_rod") -> Path:
    """Build ``<out_dir>/<name>.fmu``, the rod of ``robot`` (or of ``scenario``'s ``[robot]``).

    Parameters
    ----------
    out_dir : path
        Created if missing; an existing FMU of that name is replaced atomically.
    robot : softpcc.model.robot.Robot, optional
    scenario : path or softpcc.scenario.Scenario, optional
        Where the robot comes from when ``robot`` is not given (default: the
        default one-segment robot).
    elements : int
        Rod elements.

    Returns
    -------
    Path
        The ``.fmu`` file.
    """
    from pythonfmu3 import FmuBuilder

    if robot is None:
        if scenario is not None:
            robot = scenario.robot() if hasattr(scenario, "robot") else scenario_robot(scenario)
        else:
            from softpcc.model.robot import make_robot

            robot = make_robot(1)
    cfg = rod_parameters(robot, elements)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="elastica_rod_") as tmp:
        tmp = Path(tmp)
        src = tmp / "src"
        src.mkdir()
        shutil.copy2(SLAVE, src / SLAVE.name)
        (src / "rod.json").write_text(json.dumps(cfg, indent=1))
        built = FmuBuilder.build_FMU(src / SLAVE.name, dest=tmp, project_files=[src / "rod.json"],
                                     canHandleVariableCommunicationStepSize=True)
        target = out / f"{name}.fmu"
        staged = out / f".{name}.{os.getpid()}.fmu"
        shutil.copy2(built, staged)
        os.replace(staged, target)
    return target


def main(argv=None) -> int:
    """``python build.py SCENARIO OUT_DIR [ELEMENTS]``: build the rod FMU of a scenario's robot."""
    args = sys.argv[1:] if argv is None else argv
    if len(args) not in (2, 3):
        print(__doc__.split("\n\n")[0], file=sys.stderr)
        print("usage: python examples/elastica_robot/build.py SCENARIO OUT_DIR [ELEMENTS]",
              file=sys.stderr)
        return 2
    fmu = build_rod_fmu(args[1], scenario=args[0], elements=int(args[2]) if len(args) > 2 else 10)
    print(fmu)
    return 0


if __name__ == "__main__":
    sys.exit(main())
