"""The names of the plant's signals: its states, inputs and outputs.

One naming for every place a signal appears: the plant FMU's variables
(:func:`softpcc.model.plant.plant_model`), the regulator, IMU and camera FMUs
wired to them (``softpcc.fmi.components``, ``softpcc.loop.wiring.loop_connections``),
the controller and ``results.csv``.  The coordinates ``q`` of
:mod:`softpcc.model.dynamics` are laid out as :func:`state_names` lists them.
"""

from __future__ import annotations

from softpcc.model.robot import Robot

_COMP = ("eps", "kx", "ky")
_COMP_UNIT = {"eps": ("1", "1/s"), "kx": ("1/m", "1/(m.s)"), "ky": ("1/m", "1/(m.s)")}
_COMP_DESC = {"eps": "strain (L - L0)/L0", "kx": "curvature x per rest length (theta_x/L0)",
              "ky": "curvature y per rest length (theta_y/L0)"}


def state_names(robot: Robot, sections: int = 1) -> list[str]:
    """``seg<i>.eps, seg<i>.kx[, seg<i>.ky]`` for q, then the same with ``_dot`` for q'.

    With ``sections > 1`` these are the means over the segment's sections,
    each followed by the deviations ``seg<i>.sec<j>.eps_dev, ...`` of its
    sections ``j = 1 .. n-1`` (:func:`section_basis`).
    """
    comps = _COMP[:2] if robot.planar else _COMP
    qn = []
    for i in range(1, robot.n_segments + 1):
        qn += [f"seg{i}.{c}" for c in comps]
        qn += [f"seg{i}.sec{j}.{c}_dev" for j in range(1, sections) for c in comps]
    return qn + [f"{s}_dot" for s in qn]


def state_unit(name: str) -> str:
    """The unit of a state of :func:`state_names` (``seg1.kx`` -> ``1/m``, ``seg1.eps_dot`` -> ``1/s``)."""
    comp = name.rsplit(".", 1)[-1]
    rate = comp.endswith("_dot")
    return _COMP_UNIT[comp.removesuffix("_dot").removesuffix("_dev")][1 if rate else 0]


def input_names(robot: Robot) -> list[str]:
    """``seg<i>.p1 .. seg<i>.p3`` (bellow gauge pressures, Pa)."""
    return bellow_names(3 * robot.n_segments)


def bellow_names(n_bellows: int) -> list[str]:
    """Names of the first ``n_bellows`` bellow pressures: ``seg1.p1, seg1.p2, seg1.p3, seg2.p1, ...``.

    The one naming of a pressure channel: the plant's inputs, the regulator's
    outputs (``+ "_cmd"``: its inputs and the controller's outputs) and
    ``results.csv`` all use it.
    """
    return [f"seg{k // 3 + 1}.p{k % 3 + 1}" for k in range(int(n_bellows))]


def tip_rotation_names() -> list[str]:
    """The plant's outputs ``tip.R11 .. tip.R33`` (rotation world from tip, row-major)."""
    return [f"tip.R{a}{b}" for a in (1, 2, 3) for b in (1, 2, 3)]


def tip_angular_velocity_names() -> list[str]:
    """The plant's outputs ``tip.wx, tip.wy, tip.wz`` (world frame, rad/s)."""
    return [f"tip.w{c}" for c in "xyz"]


def segment_end_names(n_segments: int) -> list[str]:
    """The plant's outputs ``seg<i>.end.x/y/z`` (segment ends, the camera's markers, m)."""
    return [f"seg{i}.end.{c}" for i in range(1, int(n_segments) + 1) for c in "xyz"]


DISTURBANCE_PARAMETERS = (
    # name, unit, description, start, min, max
    ("dist.payload_mass", "kg", "payload picked up at the tip (a point mass, its weight and "
     "inertia) from dist.payload_t on", 0.0, 0.0, 10.0),
    ("dist.payload_t", "s", "time the payload is picked up", 0.0, 0.0, 1e9),
    ("dist.push_force_x", "N", "push on the tip, world x, during [dist.push_t, dist.push_t + "
     "dist.push_duration)", 0.0, -1e3, 1e3),
    ("dist.push_force_y", "N", "push on the tip, world y (same window)", 0.0, -1e3, 1e3),
    ("dist.push_force_z", "N", "push on the tip, world z (same window)", 0.0, -1e3, 1e3),
    ("dist.push_t", "s", "time the push starts", 0.0, 0.0, 1e9),
    ("dist.push_duration", "s", "duration of the push (0: no push)", 0.0, 0.0, 1e9),
    ("dist.leak_channel", "1", "bellow that leaks, 1 .. 3N in the order seg1.p1, seg1.p2, ... "
     "(0: none)", 0.0, 0.0, 1e3),
    ("dist.leak_gain", "1", "fraction of its pressure the leaking bellow still delivers",
     1.0, 0.0, 1.0),
    ("dist.leak_t", "s", "time the bellow starts to leak", 0.0, 0.0, 1e9),
)
"""The plant's disturbance parameters (``softpcc.model.plant``; ``[disturbance]`` of a
scenario sets them): a tip payload step, a tip push, a leaking bellow.  Their defaults
leave the plant undisturbed."""


def disturbance_names() -> list[str]:
    """The plant FMU's disturbance parameters ``dist.payload_mass .. dist.leak_t`` (SI)."""
    return [row[0] for row in DISTURBANCE_PARAMETERS]
