"""A recorded closed-loop run, replayed: the robot's shape over time from ``results.csv``.

:func:`animate_run` is what ``softpcc animate DIR`` and ``[outputs] animation =
true`` call.  The backbone of each frame comes from the recorded plant states
``q.*`` through :mod:`softpcc.model.kinematics` (the exact-arc model the plant
uses), with the robot stored in the run's ``summary.json``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from softpcc.errors import SoftPCCError
from softpcc.model.kinematics import kinematics
from softpcc.model.robot import Robot, robot_from_dict

__all__ = ["animate_run", "backbones", "load_run"]


def load_run(run_dir) -> tuple[dict, dict, dict]:
    """``(columns, units, summary)`` of a ``softpcc run`` output directory."""
    from softpcc.outputs.results import read_csv

    run_dir = Path(run_dir)
    csv, summ = run_dir / "results.csv", run_dir / "summary.json"
    for f in (csv, summ):
        if not f.is_file():
            raise SoftPCCError(f"{f}: no such file (a directory written by 'softpcc run' holds it)")
    cols, units = read_csv(csv)
    return cols, units, json.loads(summ.read_text())


def backbones(robot: Robot, q: np.ndarray) -> np.ndarray:
    """Backbone points (F, K, 3) [m] of dynamic states ``q`` (F, n): ``(eps, kx, ky)`` per segment.

    The IK variables are ``dL = eps L0``, ``theta = k L0``
    (:func:`softpcc.model.kinematics.q_to_config`).
    """
    L0 = np.repeat([s.L0 for s in robot.segments], robot.n_ik)
    kin = kinematics(robot, "arc")
    return np.stack([kin.points(x) for x in np.atleast_2d(q) * L0])


def animate_run(run_dir, frames: int = 60, fmt: str = "gif", fps: float = 15.0,
                res=None, robot: Robot | None = None) -> Path:
    """Write ``run_dir/animation.<fmt>``: the backbone, desired and reached tip path over a run.

    Parameters
    ----------
    run_dir : path-like
        Output directory of ``softpcc run`` (``results.csv``, ``summary.json``).
    frames : int
        Number of frames, >= 1, evenly spaced over the run.
    fmt : {"gif", "mp4"}
    fps : float
        Frames per second.
    res : CosimResult, optional
        The run itself (instead of reading ``run_dir``; then ``robot`` too).

    Returns
    -------
    Path
    """
    from softpcc.outputs.animate import write_animation

    if int(frames) != frames or frames < 1:
        raise SoftPCCError(f"animation frames = {frames!r}: allowed an integer >= 1")
    if res is not None:
        cols, info = {"t": res.t, **res.signals}, res.summary
    else:
        cols, _, info = load_run(run_dir)
    if robot is None:
        if "robot" not in info:
            raise SoftPCCError(f"{Path(run_dir) / 'summary.json'}: no 'robot' (written by an "
                               f"older softpcc; run the scenario again)")
        robot = robot_from_dict(info["robot"])
    t = np.asarray(cols["t"], float)
    qcols = [k for k in cols if k.startswith("q.") and not k.endswith("_dot")]
    if len(qcols) != robot.n_ik * robot.n_segments:
        raise SoftPCCError(f"{run_dir}: {len(qcols)} state columns q.* for a robot with "
                           f"{robot.n_ik * robot.n_segments} states")
    idx = np.unique(np.round(np.linspace(0, t.size - 1, int(frames))).astype(int))
    if idx.size < frames:  # fewer samples than frames: repeat the samples
        idx = np.round(np.linspace(0, t.size - 1, int(frames))).astype(int)
    Q = np.stack([np.asarray(cols[k], float) for k in qcols], axis=1)[idx]
    xyz = lambda pre: np.stack([np.asarray(cols[pre + c], float) for c in "xyz"], axis=1)
    D = np.stack([cols["x_d"], cols["y_d"], cols["z_d"]], axis=1)
    # write_animation shows a bar over the frames it draws
    return write_animation(Path(run_dir) / f"animation.{fmt}", t[idx], backbones(robot, Q),
                           D, xyz(""), planar=robot.planar, fps=fps,
                           title=info.get("scenario"))
