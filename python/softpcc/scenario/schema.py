"""Scenario schema: what a scenario file may say, as frozen dataclasses in SI.

A scenario names everything one run needs: the robot, the desired tip
trajectory, the IK options, and, for a closed-loop co-simulation, the
controller, regulators, sensors, estimator, simulation settings and outputs.
:func:`load_scenario` reads and validates a file; every problem is a
:class:`~softpcc.errors.ScenarioError` whose one-line message names the
file, the key, its value and what is allowed::

    scenarios/e1.toml: [controller] kv = -1: must be >= 0

Unknown keys and sections are rejected with the list of allowed ones.

Units
-----
``[units]`` declares the unit of the file's own lengths (``"m"`` or
``"mm"``, default m) and angles (``"rad"`` or ``"deg"``, default rad).  They
apply to exactly these keys, which are converted to SI on load:

* lengths: ``[robot] L0, radius, bellow_offset`` (``bellow_area`` in length
  squared), the trajectory coordinates (``x, y, z`` expressions and CSV
  columns), ``[ik] tol``, ``[sensors.camera] noise_std``;
* angles: ``[robot] theta_max``, ``[ik] tip_angle``,
  ``[sensors.imu] noise_std, bias, quantisation``, ``[sensors.camera] fov``.

Everything else is SI whatever ``[units]`` says: times in s, rates in Hz,
pressures in Pa, mass in kg, gravity in m/s^2, stiffness and damping
coefficients, controller gains (1/s^2, 1/s), the initial state ``q0``
(strain, curvature in 1/m).  Trigonometric functions in expressions take
radians.

Schema (defaults in brackets; "n" is the number of segments, "nq" the
number of dynamic states, 3 n spatial or 2 n planar)
----------------------------------------------------------------------------
top level
    ``name`` (str) [file stem], ``description`` (str) [""],
    ``duration`` (s > 0) — present for closed-loop runs, absent for IK only.
``[units]``
    ``length`` = "m" | "mm" ["m"], ``angle`` = "rad" | "deg" ["rad"].
``[robot]``
    ``segments`` (int >= 1) [1, or the length of a list below],
    ``planar`` (bool) [false], ``base`` = "up" | "down" ["up"],
    ``calibration`` = "chain" | "segment" ["chain": the bending stiffness of
    an upright chain's segments is raised, where needed, to twice what holds
    the weight above them straight (:func:`softpcc.model.stability.stiffen_upright`);
    "segment": each segment calibrated for itself only; a closed-loop
    upright chain that is statically unstable is refused either way],
    ``gravity`` (m/s^2 >= 0) [9.81], ``p_min`` (Pa < 0) [-60e3],
    ``p_max`` (Pa > 0) [60e3], and any :class:`~softpcc.model.robot.Segment`
    field as a scalar or a list of n: ``L0`` [0.0644 m], ``links`` [6],
    ``strain_min`` [-0.1], ``strain_max`` [0.1], ``theta_max`` [140 deg],
    ``mass``, ``radius``, ``bellow_area``, ``bellow_offset``, ``a1`` ..
    ``a6``, ``damping_strain``, ``damping_curvature`` (defaults of
    :func:`~softpcc.model.robot.default_segment`; stiffness not given is
    calibrated from the bounds and ``p_max``).
``[trajectory]``
    ``kind`` = "expr" | "csv" | "paper" (required); ``time_scale`` (s per
    unit of ``t``, > 0) [1: ``t`` is time in seconds].  A closed-loop run at
    time ``tau`` follows the point at elapsed parameter ``tau/time_scale``
    from the start (summed over pieces) and holds the last point after the
    end.  ``t_start`` and ``t_end`` may be numbers or constant expressions
    such as ``"-pi/2"``.

    * expr: ``x``, ``y``, ``z`` (expressions in ``t`` or numbers, in the
      length unit), ``t_start`` [0], ``t_end`` [required, or
      ``t_start + (duration + 1 s)/time_scale`` for a closed-loop run], ``points``
      (int >= 2) [1000], ``endpoint`` (bool) [true]; or instead an array
      ``[[trajectory.pieces]]``, each piece with its own ``t_start``,
      ``t_end``, ``points`` (all required), ``x, y, z`` and ``endpoint``.
    * paper: ``name`` = "S1" | "S2" | "S3" | "E1" | "E3" | "E4"; optional
      ``t_start``, ``t_end``, ``points`` (not for S2, which is fixed).  For
      the time-based E1, E3, E4 in a closed-loop run ``t_end`` defaults to
      ``t_start + (duration + 1 s)/time_scale`` (the trajectory runs on past
      the end of the run, so the previewed feedforward never sees it stop).
    * csv: ``file`` (path relative to the scenario), columns ``t,x,y,z``
      named in a header line, lengths in the scenario's length unit.

    A planar robot bends in the world X-Z plane: its trajectory must have
    ``y = 0``.
``[ik]``
    ``solver`` = "fast" | "ipopt" | "slsqp" ["fast"], ``tol`` (length > 0)
    [solver default], ``max_iter`` (int >= 1) [solver default],
    ``tip_angle`` (planar only, angle) [none], ``tip_direction`` (spatial
    only, 3 numbers, normalised on load) [none], ``priority`` =
    "lexicographic" | "equal" ["lexicographic"], ``weight`` (> 0, m/rad:
    the tip error's weight at equal priority) [solver default],
    ``model`` = "polygon" | "arc" ["polygon"], ``online`` (bool) [false:
    the IK of the whole path is computed before the run; true: during the
    run, point by point, just ahead of the loop (:mod:`softpcc.loop.online`; the
    same results, bit for bit; the fast solver only)], ``actuation`` (bool)
    [false: the redundancy by the minimal change from the previous point;
    true: by the static pressures, ``H u = G + K``, kept low in the
    regulators' range (``softpcc.ik.IKOptions.actuation``)].
``[controller]``
    ``kp`` (1/s^2 >= 0) [0], ``kv`` (1/s >= 0) [0] — scalar or a list of nq,
    ``rate_hz`` (> 0) [250], ``feedforward`` (list of "K", "G", "M", "C",
    "D") [["K", "G"]], ``delay_compensation`` (bool) [false],
    ``feedback`` (bool) [true; false = open loop, feedforward only],
    ``program`` (path of a pressure-program CSV with columns ``t`` [s] and
    ``seg<i>.p<j>`` [Pa], relative to the scenario) [none: the model's
    feedforward; with a program the commanded pressures are the program's,
    held between rows; see :mod:`softpcc.design.identify`],
    ``learned_feedforward`` (path of ``feedforward.csv`` from ``softpcc
    learn``, same columns, added to the feedforward; also exported into the
    controller FMU / SSP) [none],
    ``repetitive`` (bool) [false: repetitive control, the feedforward learnt
    across the periods of a periodic reference within the run,
    :mod:`softpcc.design.learn`], ``repetitive_period`` (s > 0, required with
    it), ``repetitive_gain`` (in (0, 1]) [0.5], ``repetitive_bandwidth``
    (Hz > 0, the learning filter's cut-off) [4 Hz; ``softpcc learn``
    designs it on the linearised loop and reports it],
    ``task_ki`` (1/s >= 0) [0], ``task_kp`` (>= 0) [0]: the task-space
    outer loop (:func:`softpcc.loop.control.task_space_function`): the
    camera's measured tip error, PI in the world frame, through the IK's
    tip Jacobian to the configuration reference (0, 0: off).
    ``dob_bandwidth`` (rad/s >= 0) [0: off]: the joint-level disturbance
    observer (:func:`softpcc.loop.control.disturbance_observer_function`):
    the generalised force the model does not explain, from the estimator's
    state and the regulators' model on the commands sent, explained by a
    world-frame tip force and each bellow's lost share of pressure (least
    squares with a memory of this bandwidth), both cancelled by the command
    (:func:`softpcc.design.tuning.dob.design_dob` picks one in
    co-simulation; BENCHMARKS.md, "A disturbance observer at the joint level").
top level ``robot_file``
    (path, relative to the scenario) a TOML file with ``[units]`` and
    ``[robot]`` (e.g. ``robot.toml`` from ``softpcc identify``) used as the
    scenario's ``[robot]``; the scenario then has no ``[robot]`` of its own.
``[regulator]``
    ``delay`` (s >= 0) [0.12], ``tau`` (s >= 0) [0.03], ``order`` (1 | 2)
    [1: first-order lag with time constant tau; 2: second-order with natural
    frequency 1/tau and damping zeta], ``zeta`` (> 0) [0.7], ``rate_limit``
    (Pa/s > 0) [none], ``sample_rate`` (Hz > 0) [none: continuous].
``[sensors.imu]``
    ``rate_hz`` [100], ``noise_std`` (angle >= 0) [0.2 deg], ``bias``
    (angle, scalar or 3 for roll, pitch, yaw) [0], ``quantisation`` (angle
    >= 0) [1/16 deg, the BNO055's Euler LSB], ``seed`` (int >= 0) [derived
    from ``[simulation] seed``].
``[sensors.camera]``
    ``rate_hz`` [30], ``latency`` (s >= 0) [0.033], ``noise_std`` (length
    >= 0) [0.2 mm], ``seed`` [derived], ``fov`` (angle in (0, 180) deg)
    [70 deg].
``[estimator]``
    ``kind`` = "kalman" | "direct" | "true" ["kalman"; "direct": sensors
    inverted without filtering; "true": the plant's state, no sensors],
    ``process_noise`` (>= 0) [1.0], ``prediction`` = "constant_velocity" |
    "model" ["constant_velocity"; "model": the Kalman filter predicts with the
    robot's dynamics, driven by the pressures the regulators' model delivers and
    the disturbance observer's force, so it does not lag on the nominal plant].
``[simulation]``
    ``fmi_version`` = 2 | 3 [2], ``interface`` = "cs" | "me" ["cs"],
    ``step`` (s > 0) [1/rate_hz], ``seed`` (int >= 0) [0], ``q0`` (list of
    nq, SI) [zeros].
``[outputs]``
    ``figures`` (bool) [true], ``record`` ("all" or a list of signal names)
    ["all"], ``record_every`` (int >= 1) [1], ``animation`` (bool) [false]:
    ``animation.gif`` of the robot's backbone (``softpcc animate``),
    ``animation_frames`` (int >= 1) [60].
``[plant]`` (closed loop: the robot the loop meets, when it is not ``[robot]``)
    ``model`` = "pcc" | "sections" ["pcc": the PCC model of ``[robot]``;
    "sections": each segment divided into ``sections`` pieces of constant
    strain, :func:`softpcc.model.sections.sections_plant_model`],
    ``sections`` (int in [1, 50], only with "sections") [5].  The
    controller, IK and estimator keep the PCC model of ``[robot]``.
    ``fmu`` (path of an FMI 2.0 or 3.0 co-simulation FMU, relative to the
    scenario) [none]: the plant is that FMU, e.g. another tool's model of the
    robot (``examples/elastica_robot``); it is connected by the plant's signal
    names (``fmus/VARIABLES.md``: inputs ``seg<i>.p<j>`` [Pa], outputs
    ``tip.x|y|z`` [m], ``tip.R11 .. tip.R33`` [1], ``tip.wx|wy|wz`` [rad/s],
    ``seg<i>.end.x|y|z`` [m]), checked by name, causality and unit before the
    run (:func:`softpcc.loop.wiring.check_plant_interface`).  Such a plant has
    no PCC states: the loop runs from its sensors (``[estimator] kind =
    "true"`` needs the plant's outputs ``q.<state>``: refused without them); its
    parameters are its own (not set from ``[robot]``), and ``model``,
    ``sections``, ``[plant.scale]`` and ``[plant.uncertainty]`` (which change
    softpcc's model) do not apply.  ``[plant.regulator]`` still does.
``[plant.map]``
    With ``fmu``: the external FMU's variable names, ``"our name" = "their
    name"`` (``"seg1.p1" = "u[1]"``), for the signals it names differently.
    ``robot_file`` (path, relative to the scenario) [none: ``[robot]``]:
    the true robot, named apart from the controller's model -- a file with
    a ``[robot]`` section in its own ``[units]`` (``softpcc identify``'s
    ``robot.toml``) or a scenario, whose robot is taken; its segment
    parameters (the plant FMU's) are the nominal values that ``[plant.scale]``
    and the draw multiply.  Same segments, planar and base as ``[robot]``
    (the FMUs are built for that structure).  ``gravity`` (m/s^2) [the
    robot's].
``[plant.seg<i>]``
    Absolute values of segment ``i``'s plant FMU parameters, in the FMU's SI
    units whatever ``[units]`` says (``L0`` in m; ``softpcc sweep``'s
    ``plant.seg1.L0`` is the same key): ``L0``, ``mass``, ``radius``,
    ``bellow_area``, ``bellow_offset``, ``a1`` .. ``a6``, ``damping_strain``,
    ``damping_curvature``; the nominal value before ``[plant.scale]`` and the
    draw.  ``--set plant.seg1.a1=4.43``.
``[plant.scale]``
    Factors actual / nominal on ``[robot]``'s segment parameters, each a
    number or a list of n (one per segment) in (0, 100] [1]: ``mass``,
    ``L0`` (a rest-length error), ``a1`` .. ``a6``, ``damping_strain``,
    ``damping_curvature``, ``damping`` (both), ``bellow_area``,
    ``bellow_offset``.
``[plant.regulator]``
    The regulators the robot actually has, against ``[regulator]`` (which
    the controller assumes): ``delay_offset`` (s, added to ``delay``,
    result >= 0) [0], ``lag_scale`` (factor on ``tau``, > 0) [1], ``gain``
    (delivered / commanded pressure, > 0) [1].
``[plant.uncertainty]``
    A seeded random draw of further factors: ``seed`` (int >= 0) [0],
    ``distribution`` = "uniform" | "normal" ["uniform"], and per group a
    relative spread (the half-width of a uniform draw, in [0, 0.9]; the
    standard deviation of a normal one, in [0, 0.3]) [0]: ``mass``,
    ``elongation`` (a1, a2), ``bending`` (a4, a5), ``damping``,
    ``bellow_area``, ``bellow_offset``, ``length`` (L0), ``delay``, ``lag``,
    ``gain``; or ``all`` for every group not given.  The same seed gives
    the same plant (:func:`softpcc.scenario.plant.plant_factors`);
    ``summary.json``'s ``plant`` records what was simulated.
``[tuning]`` (``softpcc tune``; :class:`softpcc.design.tuning.Spec` has the meanings)
    ``method`` = "performance" | "pole" | "lqr" ["performance"],
    ``zeta_min`` [0.5], ``pm_min_deg`` [45], ``gm_min_db`` [6],
    ``bandwidth_max`` (rad/s > 0) [1 / (4 delay)], ``zeta_design`` [0.7],
    ``disk_alpha_min`` [0.75], ``zeta_floor`` [0.25], ``mismatch`` (relative
    plant error of the robustness cases, in [0, 0.9]) [0.2], ``points``
    (operating points, int >= 1) [7], ``pade_order`` (int in [1, 10]) [3],
    ``design_duration`` / ``cosim_duration`` (s > 0) [the scenario's
    duration], ``cosim`` (bool: prove the gains in co-simulation) [true],
    ``refine`` (bool: pick how far to go towards the design by co-simulation,
    :func:`softpcc.design.tuning.refine_in_cosim`) [true],
    ``objective`` = "nominal" | "worst" | "mean" (what the design's
    co-simulated choice minimises over the nominal and the design plants)
    ["nominal"].
``[disturbance]`` (closed-loop runs; applied by the plant FMU, whose
parameters ``dist.*`` these set: other tools importing the FMU see the same)
    ``payload_mass`` (kg >= 0: a point mass picked up at the tip, its weight
    and inertia) [0], ``payload_t`` (s >= 0) [0]; ``push_force`` (N, world
    x, y, z: a force on the tip) [0, 0, 0], ``push_t`` (s >= 0) [0],
    ``push_duration`` (s >= 0) [0: no push]; ``leak_bellow`` (int in
    1 .. 3 n, the bellows in the order seg1.p1, seg1.p2, seg1.p3, seg2.p1, ..;
    0: none) [0], ``leak_gain`` (the fraction of its pressure the leaking
    bellow still delivers, in [0, 1]) [1], ``leak_t`` (s >= 0) [0].  All SI
    whatever ``[units]`` says; ``--set disturbance.payload_mass=0.0087`` and
    studies' ``--grid``/``--sample`` reach them like any other key.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np

from softpcc.model.robot import GRAVITY, Robot, Segment
from softpcc.model.trajectories import ANGLE_UNITS, LENGTH_UNITS, Trajectory

__all__ = [
    "Scenario", "Units", "RobotSpec", "TrajectorySpec", "PieceSpec", "IKSpec",
    "ControllerSpec", "RegulatorSpec", "IMUSpec", "CameraSpec", "SensorsSpec",
    "EstimatorSpec", "SimulationSpec", "TuningSpec", "OutputsSpec", "PlantSpec",
    "UncertaintySpec", "DisturbanceSpec", "FEEDFORWARD_TERMS", "PLANT_SCALE_KEYS", "UNCERTAINTY_GROUPS",
]

PLANT_SCALE_KEYS = ("mass", "L0", "a1", "a2", "a3", "a4", "a5", "a6", "damping_strain",
                    "damping_curvature", "damping", "bellow_area", "bellow_offset")
"""``[plant.scale]`` keys: per-segment factors (actual / nominal); ``damping`` scales both dampings."""

UNCERTAINTY_GROUPS = {
    "mass": ("mass",), "elongation": ("a1", "a2"), "bending": ("a4", "a5"),
    "damping": ("damping_strain", "damping_curvature"), "bellow_area": ("bellow_area",),
    "bellow_offset": ("bellow_offset",), "length": ("L0",),
    "delay": (), "lag": (), "gain": (),
}
"""``[plant.uncertainty]`` groups and the segment parameters each draw scales together.

One factor is drawn per group and segment (``a1, a2`` share one, keeping the
stiffness law's shape; so do ``a4, a5`` and the two dampings); ``delay``,
``lag`` and ``gain`` are drawn once, for the regulators of the whole robot.
"""

FEEDFORWARD_TERMS = ("K", "G", "M", "C", "D")
"""Terms of Eq. (10) the controller may feed forward (stiffness, gravity, inertia, Coriolis, damping)."""


# --------------------------------------------------------------------------
# Specs (all SI)
# --------------------------------------------------------------------------

@dataclass(frozen=True)
class Units:
    """Units of the file's own numbers (see module docstring)."""

    length: str = "m"
    angle: str = "rad"

    @property
    def length_scale(self) -> float:
        """Factor from the file's length unit to m."""
        return LENGTH_UNITS[self.length]

    @property
    def angle_scale(self) -> float:
        """Factor from the file's angle unit to rad."""
        return ANGLE_UNITS[self.angle]


@dataclass(frozen=True)
class RobotSpec:
    """``[robot]``: robot-level settings and per-segment overrides (SI).

    ``segment_overrides[i]`` holds the :class:`~softpcc.model.robot.Segment`
    fields given for segment ``i`` as sorted ``(name, value)`` pairs (use
    ``dict(...)``); the rest are the defaults.
    """

    segments: int = 1
    planar: bool = False
    base: str = "up"
    gravity: float = GRAVITY
    p_min: float = -60e3
    p_max: float = 60e3
    segment_overrides: tuple[tuple[tuple[str, Any], ...], ...] = ((),)
    calibration: str = "chain"


@dataclass(frozen=True)
class PieceSpec:
    """One expression piece (``x, y, z`` as written, in the file's length unit)."""

    t_start: float
    t_end: float
    points: int
    x: str | float
    y: str | float
    z: str | float
    endpoint: bool = True


@dataclass(frozen=True)
class TrajectorySpec:
    """``[trajectory]`` as validated.

    Attributes
    ----------
    kind : {"expr", "csv", "paper"}
    time_scale : float
        Seconds per unit of the parameter ``t``.
    pieces : tuple of PieceSpec
        For kind "expr".
    name : str or None
        For kind "paper".
    t_start, t_end : float or None; points : int or None
        For kind "paper" (None: the trajectory's default).
    file : Path or None
        For kind "csv": the resolved path.
    """

    kind: str
    time_scale: float = 1.0
    pieces: tuple[PieceSpec, ...] = ()
    name: str | None = None
    t_start: float | None = None
    t_end: float | None = None
    points: int | None = None
    file: Path | None = None


@dataclass(frozen=True)
class IKSpec:
    """``[ik]``: solver options (tol in m, tip_angle in rad, tip_direction unit).

    ``None`` means the solver's own default (:class:`softpcc.ik.IKOptions`).
    """

    solver: str = "fast"
    tol: float | None = None
    max_iter: int | None = None
    tip_angle: float | None = None
    tip_direction: tuple[float, float, float] | None = None
    priority: str = "lexicographic"
    weight: float | None = None
    model: str = "polygon"
    online: bool = False
    actuation: bool = False
    bound_margin: float | None = None
    """Share of a bound's range over which the fast IK slows a variable down before the bound."""


@dataclass(frozen=True)
class ControllerSpec:
    """``[controller]``: Eq. (10) gains per dynamic state (1/s^2, 1/s) and options."""

    kp: tuple[float, ...] = ()
    kv: tuple[float, ...] = ()
    rate_hz: float = 250.0
    feedforward: tuple[str, ...] = ("K", "G")
    delay_compensation: bool = False
    feedback: bool = True
    program: Path | None = None
    """A pressure program (CSV ``t, seg<i>.p<j>``) played instead of the model feedforward."""
    learned_feedforward: Path | None = None
    """A learned feedforward correction (CSV ``t, seg<i>.p<j>`` [Pa], ``softpcc learn``)."""
    repetitive: bool = False
    """Repetitive control: learn the feedforward across periods within the run."""
    task_ki: float = 0.0
    """Task-space outer loop: integral gain on the camera's tip error [1/s] (0: off)."""
    task_kp: float = 0.0
    """Task-space outer loop: proportional gain on the camera's tip error [1] (0: off)."""
    dob_bandwidth: float = 0.0
    """Joint-level disturbance observer: its low-pass filter's bandwidth [rad/s] (0: off)."""
    repetitive_period: float | None = None
    """Period of the reference [s] (required with ``repetitive``)."""
    repetitive_gain: float = 0.5
    """Learning gain of the repetitive update, in (0, 1]."""
    repetitive_bandwidth: float | None = None
    """Cut-off of the learning (Q) filter [Hz] (default: from the linearised loop)."""

    @property
    def period(self) -> float:
        """Control period [s]."""
        return 1.0 / self.rate_hz


@dataclass(frozen=True)
class RegulatorSpec:
    """``[regulator]``: pressure regulator model (s, -, Pa/s, Hz)."""

    delay: float = 0.12
    tau: float = 0.03
    order: int = 1
    zeta: float = 0.7
    rate_limit: float | None = None
    sample_rate: float | None = None


@dataclass(frozen=True)
class IMUSpec:
    """``[sensors.imu]``: tip IMU giving roll-pitch-yaw (rad)."""

    rate_hz: float = 100.0
    noise_std: float = math.radians(0.2)
    bias: tuple[float, float, float] = (0.0, 0.0, 0.0)
    quantisation: float = math.radians(1.0 / 16.0)
    seed: int = 1


@dataclass(frozen=True)
class CameraSpec:
    """``[sensors.camera]``: marker camera giving backbone positions (s, m, rad)."""

    rate_hz: float = 30.0
    latency: float = 0.033
    noise_std: float = 0.2e-3
    seed: int = 2
    fov: float = math.radians(70.0)


@dataclass(frozen=True)
class SensorsSpec:
    """``[sensors]``: the IMU and the camera."""

    imu: IMUSpec = field(default_factory=IMUSpec)
    camera: CameraSpec = field(default_factory=CameraSpec)


@dataclass(frozen=True)
class EstimatorSpec:
    """``[estimator]``: state reconstruction."""

    kind: str = "kalman"
    process_noise: float = 1.0
    prediction: str = "constant_velocity"


@dataclass(frozen=True)
class SimulationSpec:
    """``[simulation]``: FMI version, interface, communication step (s), seed, q0 (SI)."""

    fmi_version: int = 2
    interface: str = "cs"
    step: float = 1.0 / 250.0
    seed: int = 0
    q0: tuple[float, ...] = ()
    lead_in: float = 1.0
    """Closed loop: time over which the reference blends from q0 into the trajectory [s]."""


@dataclass(frozen=True)
class TuningSpec:
    """``[tuning]``: design method and specification of ``softpcc tune`` (SI, deg, dB)."""

    method: str = "performance"
    zeta_min: float = 0.5
    pm_min_deg: float = 45.0
    gm_min_db: float = 6.0
    bandwidth_max: float | None = None
    zeta_design: float = 0.7
    disk_alpha_min: float = 0.75
    zeta_floor: float = 0.25
    mismatch: float = 0.2
    points: int = 7
    pade_order: int = 3
    design_duration: float | None = None
    cosim_duration: float | None = None
    cosim: bool = True
    refine: bool = True
    objective: str = "nominal"


@dataclass(frozen=True)
class OutputsSpec:
    """``[outputs]``: what a run writes."""

    figures: bool = True
    record: str | tuple[str, ...] = "all"
    record_every: int = 1
    animation: bool = False
    animation_frames: int = 60


@dataclass(frozen=True)
class UncertaintySpec:
    """``[plant.uncertainty]``: relative spreads by group (:data:`UNCERTAINTY_GROUPS`) and the seed."""

    seed: int = 0
    distribution: str = "uniform"
    spreads: tuple[tuple[str, float], ...] = ()

    @property
    def active(self) -> bool:
        """True when any group has a non-zero spread."""
        return any(v > 0 for _, v in self.spreads)


@dataclass(frozen=True)
class PlantSpec:
    """``[plant]``: the robot the closed loop meets (see module docstring).

    ``scale[i]`` holds segment ``i``'s factors (actual / nominal) as sorted
    ``(name, factor)`` pairs of :data:`PLANT_SCALE_KEYS` (``damping`` already
    split into its two parameters); absent names are 1.  ``robot`` is the
    true robot of ``robot_file`` (None: ``[robot]``), ``parameters`` the
    ``[plant.seg<i>]`` (and ``gravity``) values as sorted ``(FMU name, SI
    value)`` pairs.
    """

    model: str = "pcc"
    sections: int | None = None
    scale: tuple[tuple[tuple[str, float], ...], ...] = ((),)
    robot_file: Path | None = None
    robot: Robot | None = None
    parameters: tuple[tuple[str, float], ...] = ()
    delay_offset: float = 0.0
    lag_scale: float = 1.0
    gain: float = 1.0
    uncertainty: UncertaintySpec = field(default_factory=UncertaintySpec)
    fmu: Path | None = None
    """An external plant FMU (absolute path), or None: softpcc's model."""
    map: tuple[tuple[str, str], ...] = ()
    """``[plant.map]``: (our name, the external FMU's name) pairs, sorted."""

    @property
    def nominal(self) -> bool:
        """True when the plant is ``[robot]``'s PCC model with the nominal regulators."""
        return (self.model == "pcc" and self.fmu is None and not any(self.scale)
                and self.delay_offset == 0.0 and self.lag_scale == 1.0 and self.gain == 1.0
                and not self.uncertainty.active and self.robot is None
                and not self.parameters)


@dataclass(frozen=True)
class DisturbanceSpec:
    """``[disturbance]``: a payload, a push, a leaking bellow (SI; see module docstring)."""

    payload_mass: float = 0.0
    payload_t: float = 0.0
    push_force: tuple[float, float, float] = (0.0, 0.0, 0.0)
    push_t: float = 0.0
    push_duration: float = 0.0
    leak_bellow: int = 0
    leak_gain: float = 1.0
    leak_t: float = 0.0

    @property
    def active(self) -> bool:
        """True when any disturbance acts."""
        return (self.payload_mass > 0 or (self.push_duration > 0 and any(self.push_force))
                or (self.leak_bellow > 0 and self.leak_gain < 1))

    @property
    def events(self) -> tuple[tuple[str, float], ...]:
        """``(kind, time)`` of each disturbance that acts: "payload", "push", "leak"."""
        out = []
        if self.payload_mass > 0:
            out.append(("payload", self.payload_t))
        if self.push_duration > 0 and any(self.push_force):
            out.append(("push", self.push_t))
        if self.leak_bellow > 0 and self.leak_gain < 1:
            out.append(("leak", self.leak_t))
        return tuple(out)

    def plant_parameters(self) -> dict:
        """The plant FMU's parameters ``dist.*`` (:data:`softpcc.model.names.DISTURBANCE_PARAMETERS`)."""
        fx, fy, fz = self.push_force
        return {"dist.payload_mass": self.payload_mass, "dist.payload_t": self.payload_t,
                "dist.push_force_x": fx, "dist.push_force_y": fy, "dist.push_force_z": fz,
                "dist.push_t": self.push_t, "dist.push_duration": self.push_duration,
                "dist.leak_channel": float(self.leak_bellow), "dist.leak_gain": self.leak_gain,
                "dist.leak_t": self.leak_t}


@dataclass(frozen=True)
class Scenario:
    """A validated scenario, all numbers in SI.

    Use :func:`load_scenario` to build one.  ``duration`` is None for an
    IK-only (kinematic) scenario.
    """

    name: str
    description: str
    duration: float | None
    units: Units
    robot_spec: RobotSpec
    trajectory: TrajectorySpec
    ik: IKSpec
    controller: ControllerSpec
    regulator: RegulatorSpec
    sensors: SensorsSpec
    estimator: EstimatorSpec
    simulation: SimulationSpec
    outputs: OutputsSpec
    tuning: TuningSpec = field(default_factory=TuningSpec)
    plant: PlantSpec = field(default_factory=PlantSpec)
    disturbance: DisturbanceSpec = field(default_factory=DisturbanceSpec)
    path: Path | None = None
    raw: Mapping[str, Any] = field(default_factory=dict, repr=False, compare=False)
    _robot: Robot | None = field(default=None, repr=False, compare=False)
    _reference: Trajectory | None = field(default=None, repr=False, compare=False)
    # the reader, so that with_overrides re-reads without the schema importing it
    _reread: Callable[["Scenario", Mapping[str, Any]], "Scenario"] | None = field(
        default=None, repr=False, compare=False)

    @property
    def closed_loop(self) -> bool:
        """True when the scenario is a closed-loop run (it has a duration)."""
        return self.duration is not None

    @property
    def n_q(self) -> int:
        """Number of dynamic states: 3 per segment (eps, kx, ky), 2 planar (eps, kappa)."""
        return self.robot_spec.segments * (2 if self.robot_spec.planar else 3)

    def robot(self) -> Robot:
        """The :class:`~softpcc.model.robot.Robot` (built by :func:`~softpcc.model.robot.make_robot`)."""
        assert self._robot is not None
        return self._robot

    def reference(self) -> Trajectory:
        """The desired tip trajectory as a :class:`~softpcc.model.trajectories.Trajectory` (m)."""
        assert self._reference is not None
        return self._reference

    def targets(self) -> tuple[np.ndarray, np.ndarray]:
        """Sampled desired tip positions.

        Returns
        -------
        t : ndarray, shape (N,)
            The trajectory parameter at each point (time in s for
            time-based trajectories with ``time_scale = 1``).
        P : ndarray, shape (N, 3)
            Desired tip positions in the world frame [m].
        """
        ref = self.reference()
        return ref.t.copy(), ref.P.copy()

    def target_times(self) -> np.ndarray:
        """Closed-loop time [s] at which each sample of :meth:`targets` is due."""
        return self.reference().elapsed * self.trajectory.time_scale

    def targets_at(self, time: np.ndarray | float) -> np.ndarray:
        """Desired tip positions [m] at closed-loop times ``time`` [s], shape (len, 3).

        Follows the trajectory from its start, ``time / time_scale`` of
        parameter per second, holding its last point after the end.
        """
        return self.reference().at_elapsed(np.asarray(time, dtype=float) / self.trajectory.time_scale)

    def ik_kwargs(self) -> dict:
        """The ``[ik]`` options given (None ones left out), as keyword arguments.

        For ``softpcc.ik.IKOptions(**scenario.ik_kwargs())``; ``online`` is
        not included (it concerns the closed loop, not the solver).
        """
        d = {k: getattr(self.ik, k) for k in ("model", "solver", "tol", "max_iter", "tip_angle",
                                               "tip_direction", "priority", "weight",
                                               "bound_margin")}
        if self.ik.actuation:
            d["actuation"] = True
        return {k: v for k, v in d.items() if v is not None}

    def with_overrides(self, overrides: Mapping[str, Any]) -> "Scenario":
        """The same scenario (its data after any earlier overrides) with more overrides.

        ``overrides`` as for :func:`~softpcc.scenario.load_scenario`, e.g.
        ``{"duration": 3.0}``; the reader that built this scenario reads it again.
        """
        assert self._reread is not None, "a Scenario comes from softpcc.scenario.load_scenario"
        return self._reread(self, overrides)

    def to_dict(self) -> dict:
        """The resolved settings (SI) as plain data, e.g. for ``summary.json``."""
        def conv(v):
            if isinstance(v, Path):
                return str(v)
            if isinstance(v, tuple):
                return [conv(x) for x in v]
            if isinstance(v, dict):
                return {k: conv(x) for k, x in v.items()}
            return v
        out = {"name": self.name, "description": self.description, "duration": self.duration,
               "file": None if self.path is None else str(self.path)}
        for f in ("robot_spec", "trajectory", "ik", "controller", "regulator", "sensors",
                  "estimator", "simulation", "outputs", "tuning", "plant", "disturbance"):
            out[f.replace("_spec", "")] = conv(asdict(getattr(self, f)))
        out["robot"]["segment_overrides"] = [dict(ov) for ov in self.robot_spec.segment_overrides]
        out["plant"]["scale"] = [dict(sc) for sc in self.plant.scale]
        out["plant"]["uncertainty"]["spreads"] = dict(self.plant.uncertainty.spreads)
        out["robot"]["segment_parameters"] = [
            {f.name: getattr(s, f.name) for f in fields(Segment)} for s in self.robot().segments]
        return out


