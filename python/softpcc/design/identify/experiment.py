"""The identification experiment: a pressure program, and a scenario that plays it.

:func:`experiment_program` is the program (quasi-static sets spanning the
workspace, then a chirp); :func:`write_experiment` writes it as
``program.csv`` for a robot's regulators and ``experiment.toml`` for
``softpcc run`` on the simulated plant (``softpcc experiment``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from softpcc.model.robot import Robot


def _halton(k: int, base: int) -> float:
    f, r = 1.0, 0.0
    while k > 0:
        f /= base
        r += f * (k % base)
        k //= base
    return r


def experiment_program(robot: Robot, sets: int = 16, hold: float = 5.0, chirp: float = 4.0,
                       h: float = 0.004, common: float = 0.35, differential: float = 0.45,
                       offset: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """The pressure program of an identification experiment.

    ``sets`` quasi-static sets, each held ``hold`` seconds, then a chirp of
    ``chirp`` seconds.  Set ``j`` gives bellow ``k`` of each segment
    ``c + D cos(phi - psi_k)`` (``psi_k`` the bellow's angle, Eq. 9): a
    common pressure ``c`` (strain) and a differential ``D`` in the
    direction ``phi`` (bending), spread over ``|c| <= common p_max``,
    ``D <= differential p_max``, all directions, by a Halton sequence (bases
    2, 3, 5, from index ``offset``: another offset gives held-out sets;
    other segments shifted along it), the first set at rest.  The
    chirp sweeps 0.2 -> 4 Hz on the common and differential parts.

    Returns
    -------
    t : (K,) [s], on the grid ``k h``
    U : (K, 3N) [Pa]
    """
    N = robot.n_segments
    pm = min(robot.p_max, -robot.p_min)
    psi = np.array([0.0, -2 * np.pi / 3, 2 * np.pi / 3])
    nh = int(round(hold / h))
    rows = []
    for j in range(sets):
        u = np.zeros(3 * N)
        if j > 0:
            for i in range(N):
                k = j + offset + 7 * i
                c = (2 * _halton(k, 2) - 1) * common * pm
                D = _halton(k, 3) * differential * pm
                phi = 2 * np.pi * _halton(k, 5)
                if robot.planar:
                    phi = 0.0 if _halton(k, 5) < 0.5 else np.pi
                u[3 * i:3 * i + 3] = c + D * np.cos(phi - psi)
        rows.append(np.repeat(u[None], nh, axis=0))
    tc = np.arange(int(round(chirp / h))) * h
    if tc.size:
        f0, f1 = 0.2, 4.0
        ph = 2 * np.pi * (f0 * tc + (f1 - f0) * tc ** 2 / (2 * chirp))
        ch = np.zeros((tc.size, 3 * N))
        for i in range(N):
            ch[:, 3 * i:3 * i + 3] = 0.2 * pm * (np.sin(ph + i)[:, None]
                                                 + np.cos(ph[:, None] + i - psi[None]))
        rows.append(ch)
    rows.append(np.zeros((nh, 3 * N)))  # back to rest
    U = np.vstack(rows)
    return np.arange(len(U)) * h, U


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return str(v).lower()
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, float):
        return repr(v)
    return str(v)


def _toml_tables(data: dict, prefix: str = "") -> list[str]:
    plain = {k: v for k, v in data.items() if not isinstance(v, dict)}
    lines = [f"[{prefix}]"] if prefix and plain else []
    lines += [f"{k} = {_toml_value(v)}" for k, v in plain.items()]
    for k, v in data.items():
        if isinstance(v, dict):
            lines += [""] + _toml_tables(v, f"{prefix}.{k}" if prefix else k)
    return lines


def _check_design(sets: int, hold: float) -> None:
    """Refuse an experiment whose data ``identify`` would refuse, before it is played."""
    from softpcc.design.identify.identification import MIN_SETTLED_SETS
    from softpcc.errors import SoftPCCError

    if sets < MIN_SETTLED_SETS:
        raise SoftPCCError(f"sets = {sets}: identify needs at least {MIN_SETTLED_SETS} settled "
                           f"quasi-static sets; give sets >= {MIN_SETTLED_SETS} (--sets)")
    if not hold >= 1.0:
        raise SoftPCCError(f"hold = {hold:g} s: identify counts a set as settled when its "
                           f"command is held >= 1 s; give hold >= 1 (--hold)")


def write_experiment(scenario, out_dir, sets: int = 16, hold: float = 5.0,
                     chirp: float = 4.0, offset: int = 0) -> dict:
    """Write an identification experiment for a scenario's robot.

    ``DIR/program.csv`` is the pressure program (``t`` [s], ``seg<i>.p<j>_cmd``
    [Pa], a units line, its metadata: :mod:`softpcc.loop.programs`): play it on the hardware's regulators and log
    ``results.csv``-style columns.  ``DIR/experiment.toml`` is a scenario
    that plays it on the simulated plant (``softpcc run DIR/experiment.toml
    --out DATA``): the scenario's robot, regulators and sensors, feedback off,
    the program in place of the feedforward.

    Returns
    -------
    dict
        ``{"program": path, "scenario": path, "duration": s, "sets": n}``.

    Raises
    ------
    SoftPCCError
        ``sets`` below what :func:`softpcc.design.identify.identify` accepts
        (:data:`~softpcc.design.identify.identification.MIN_SETTLED_SETS`), or
        ``hold`` too short for a set to count as settled (1 s).
    """
    _check_design(sets, hold)
    from softpcc.loop.programs import write_program
    from softpcc.outputs.results import StagedOutput, atomic_write_text
    from softpcc.scenario import load_scenario

    sc = scenario if hasattr(scenario, "robot") else load_scenario(scenario)
    robot = sc.robot()
    h = sc.controller.period
    t, U = experiment_program(robot, sets, hold, chirp, h, offset=offset)
    raw = {k: v for k, v in dict(sc.raw).items()
           if k not in ("trajectory", "controller", "ik", "tuning", "duration", "name",
                        "description", "outputs")}
    if "robot_file" in raw and sc.path is not None:
        raw["robot_file"] = str((sc.path.resolve().parent / raw["robot_file"]).resolve())
    ls = sc.units.length_scale
    z = robot.total_length * (-1 if robot.base == "down" else 1) / ls
    data = {"name": f"identification experiment for {sc.name}",
            "description": f"{sets} quasi-static sets of {hold} s, a {chirp} s chirp "
                           "(softpcc.design.identify.experiment.experiment_program)",
            "duration": float(t[-1]), **raw,
            "trajectory": {"kind": "expr", "x": 0.0, "y": 0.0, "z": z},
            "controller": {"feedback": False, "program": "program.csv",
                           "rate_hz": sc.controller.rate_hz},
            "outputs": {"figures": False}}
    with StagedOutput(out_dir) as out:
        write_program(out / "program.csv", U, h, robot, "program", data["name"],
                      note=data["description"])
        atomic_write_text(out / "experiment.toml", "\n".join(_toml_tables(data)) + "\n")
    out = Path(out_dir)
    return {"program": out / "program.csv", "scenario": out / "experiment.toml",
            "duration": float(t[-1]), "sets": sets}
