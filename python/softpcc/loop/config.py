"""What the loop is told besides the robot and the reference: :class:`LoopConfig`.

:func:`loop_config` derives it from a closed-loop scenario (gains, the
regulators', sensors' and estimator's settings, the feedforward's preview).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from softpcc.errors import SoftPCCError
from softpcc.loop.control import ControllerConfig
from softpcc.model import dynamics as dyn_mod
from softpcc.scenario.plant import plant_factors

REPETITIVE_BANDWIDTH_HZ = 4.0
"""Default cut-off of the repetitive controller's Q filter [Hz] (E1's robust design, softpcc learn)."""

SEED_RANGE = 2 ** 31
"""The sensor FMUs' seeds are FMI Integers (32 bits): a larger scenario seed is taken modulo this."""


@dataclass
class LoopConfig:
    """Everything the loop needs besides the robot and the reference.

    Parameters
    ----------
    duration : float
        Simulated time [s].
    step : float
        Communication step = control period [s].
    controller : ControllerConfig
    regulator, imu, camera : dict
        FMU parameters by name.
    estimator : {"kalman", "true"}
        Kalman filter on the sensor FMUs, or the plant's true state.
    process_noise : float
        Estimator process noise (see :class:`StateEstimator`).
    camera_std, imu_std : float
        Noise levels the estimator assumes [m], [rad].
    fmi_version : {2, 3}
    interface : {"cs", "me"}
    plant_parameters : dict
        Plant FMU parameter overrides (model mismatch), by name.
    plant_model : {"pcc", "sections", "external"}
        The plant FMU's model (:func:`softpcc.loop.fmus.fmus_for`); "external":
        the FMU ``plant_fmu`` (``[plant] fmu``).
    plant_sections : int or None
        Sections per segment of the "sections" plant.
    regulator_gain : float
        Delivered / commanded pressure of the actual regulators (applied to
        the command the regulator FMU receives, so that it saturates after).
    plant : dict
        What ``[plant]`` made of the plant, for ``summary.json``
        (:func:`plant_setup`).
    transient : float
        Time after which the tracking error counts for ``rms_error_m`` [s].
    multirate : bool
        Step the sensor FMUs only over periods with one of their events
        (same results, fewer calls); false steps every FMU every period.
    program : (K, 3N) array, optional
        Pressure program [Pa] per control step, played instead of the model
        feedforward (``[controller] program``; an identification experiment).
    feedforward_correction : (K, 3N) array, optional
        Added to the feedforward pressures of every step [Pa] (a learned
        correction, :mod:`softpcc.design.learn`); rows past its end add 0.
    repetitive : softpcc.loop.learning.Repetitive, optional
        Repetitive control: the correction learnt across the periods of the run.
    plant_fmu : Path, optional
        An external plant FMU (``[plant] fmu``): the loop's plant, connected
        by name (:func:`softpcc.loop.wiring.check_plant_interface`); it has no
        PCC states, its parameters are its own (``plant_parameters`` sets
        variables of its own by name).
    plant_map : dict
        ``[plant.map]``: our signal name -> the external FMU's variable name.
    """

    duration: float
    step: float
    controller: ControllerConfig
    regulator: dict = field(default_factory=dict)
    imu: dict = field(default_factory=dict)
    camera: dict = field(default_factory=dict)
    estimator: str = "kalman"
    process_noise: float = 50.0
    prediction: str = "constant_velocity"
    """The estimator's prediction: ``"constant_velocity"`` or ``"model"`` (the robot's dynamics
    with the delivered pressures and the disturbance observer's force,
    :func:`softpcc.loop.control.dob_model_acceleration_function`)."""
    camera_std: float = 2e-4
    imu_std: float = 0.0035
    fmi_version: int = 2
    interface: str = "cs"
    plant_parameters: dict = field(default_factory=dict)
    plant_model: str = "pcc"
    task_space: tuple = (0.0, 0.0)
    """The task-space outer loop's ``(kt, ki)`` (:func:`softpcc.loop.control.task_space_function`)."""
    dob_bandwidth: float = 0.0
    """The joint-level disturbance observer's bandwidth [rad/s] (0: off;
    :func:`softpcc.loop.control.disturbance_observer_function`)."""
    dob_regulator: tuple = (0.121, 0.03)
    """The regulators' delay and lag [s] the observer's model assumes: the nominal ones, the
    delay with one sample of their delay line (the command is read at the next sample)."""
    ik_model: str = "polygon"
    """The IK's kinematic model, whose tip Jacobian the outer loop uses."""
    plant_sections: int | None = None
    regulator_gain: float = 1.0
    plant: dict = field(default_factory=dict)
    transient: float = 1.0
    multirate: bool = True
    program: np.ndarray | None = None
    feedforward_correction: np.ndarray | None = None
    repetitive: object | None = None
    plant_fmu: Path | None = None
    plant_map: dict = field(default_factory=dict)

    @property
    def external_plant(self) -> bool:
        """True when the plant is an external FMU (no PCC states, the Python master's path)."""
        return self.plant_fmu is not None


def loop_config(sc) -> LoopConfig:
    """The :class:`LoopConfig` of a closed-loop scenario."""
    robot = sc.robot()
    n = robot.n_ik * robot.n_segments
    c = sc.controller
    kp = np.broadcast_to(np.asarray(c.kp or (0.0,), float), (n,)) if len(c.kp) in (0, 1) \
        else np.asarray(c.kp, float)
    kv = np.broadcast_to(np.asarray(c.kv or (0.0,), float), (n,)) if len(c.kv) in (0, 1) \
        else np.asarray(c.kv, float)
    if not c.feedback:
        kp, kv = np.zeros(n), np.zeros(n)
    reg = sc.regulator
    pars, delay, tau, gain, record = plant_setup(sc)
    if sc.disturbance.active:  # the plant FMU applies the schedule (its parameters dist.*)
        pars = {**pars, **sc.disturbance.plant_parameters()}
        record = {**record, "disturbance": sc.to_dict()["disturbance"]}
    # the regulator FMU is the actual one; the controller's preview below keeps the nominal
    regulator = {"delay": delay, "tau": tau, "order": reg.order, "zeta": reg.zeta}
    if reg.rate_limit is not None:
        regulator["rate_limit"] = reg.rate_limit
    if reg.sample_rate is not None:
        regulator["sample_rate"] = reg.sample_rate
    im, cm = sc.sensors.imu, sc.sensors.camera
    imu = {"sample_rate": im.rate_hz, "noise_std": im.noise_std, "quant_step": im.quantisation,
           "bias_roll": im.bias[0], "bias_pitch": im.bias[1], "bias_yaw": im.bias[2],
           "seed": im.seed % SEED_RANGE}
    # camera on the robot's axis, 0.6 m from the base, looking at it
    down = robot.base == "down"
    camera = {"frame_rate": cm.rate_hz, "latency": cm.latency, "noise_std": cm.noise_std,
              "seed": cm.seed % SEED_RANGE, "fov_type": 1, "cone_half_angle": cm.fov / 2,
              "cam_pos[3]": -0.6 if down else 0.6, "cam_axis[3]": 1.0 if down else -1.0}
    comp = c.delay_compensation
    lag = reg.tau if reg.order == 1 else 2.0 * reg.zeta * reg.tau
    # the loop's dead time: the regulators' transport delay, plus one
    # communication step (the command and the delivered pressure are each
    # held over a step: half a step each) plus one sample of the regulators'
    # delay line (measured optimum; tests/test_cosim.py)
    dead = reg.delay + 1.0 / c.rate_hz + 1.0 / (reg.sample_rate or 1000.0)
    ctrl = ControllerConfig(kp=kp, kv=kv, terms=tuple(c.feedforward),
                            preview=dead if comp else 0.0, lag=lag if comp else 0.0,
                            rate_hz=c.rate_hz,
                            use_reference_rates=bool({"M", "C", "D"} & set(c.feedforward)))
    program = read_program(c.program, robot, 1.0 / c.rate_hz, sc.duration, "program") \
        if c.program is not None else None
    learned = read_program(c.learned_feedforward, robot, 1.0 / c.rate_hz, sc.duration,
                           "correction", sc.name) if c.learned_feedforward is not None else None
    rep = {"period": c.repetitive_period, "gain": c.repetitive_gain,
           "bandwidth_hz": c.repetitive_bandwidth or REPETITIVE_BANDWIDTH_HZ} \
        if c.repetitive else None
    return LoopConfig(duration=sc.duration, step=1.0 / c.rate_hz, controller=ctrl,
                      program=program, repetitive=rep, feedforward_correction=learned,
                      regulator=regulator, imu=imu, camera=camera,
                      estimator=sc.estimator.kind, process_noise=50.0 * sc.estimator.process_noise,
                      prediction=sc.estimator.prediction,
                      camera_std=cm.noise_std, imu_std=im.noise_std,
                      fmi_version=sc.simulation.fmi_version, interface=sc.simulation.interface,
                      plant_parameters=pars,
                      plant_model="external" if sc.plant.fmu is not None else sc.plant.model,
                      task_space=(c.task_kp, c.task_ki) if c.feedback else (0.0, 0.0),
                      dob_bandwidth=c.dob_bandwidth if c.feedback else 0.0,
                      dob_regulator=(reg.delay + 1.0 / (reg.sample_rate or 1000.0), lag),
                      ik_model=sc.ik.model,
                      plant_sections=sc.plant.sections, regulator_gain=gain, plant=record,
                      transient=reg.delay + sc.simulation.lead_in, plant_fmu=sc.plant.fmu,
                      plant_map=dict(sc.plant.map))


def read_program(path, robot, h: float, duration: float, kind: str = "program",
                 scenario: str | None = None) -> np.ndarray:
    """A program or correction CSV on the control grid (:func:`softpcc.loop.programs.read_program`)."""
    from softpcc.loop.programs import read_program as read

    return read(path, robot, h, duration, kind, scenario)


def plant_setup(sc) -> tuple[dict, float, float, float, dict]:
    """The plant a scenario's loop meets: ``[robot]`` changed by ``[plant]``.

    Returns
    -------
    parameters : dict
        Plant FMU parameters that differ from ``[robot]``'s, by name (``seg1.mass``).
    delay, tau : float
        The actual regulators' delay and lag [s].
    gain : float
        Their delivered / commanded pressure.
    record : dict
        For ``summary.json``: model, sections, the factors per segment, the
        draw, the actual regulator and the parameter values set.

    Raises
    ------
    SoftPCCError
        The factors make a stiffness non-positive at rest, or a parameter
        leaves the plant FMU's range.
    """
    robot, spec = sc.robot(), sc.plant
    fac = plant_factors(spec, robot.n_segments)
    variables = {v.name: v for v in dyn_mod.param_vars(robot)}
    nominal = _true_values(robot, spec)
    pars = {k: x for k, x in nominal.items() if x != variables[k].start}
    for i, f in enumerate(fac.segments, 1):
        for name, factor in f.items():
            v = variables[f"seg{i}.{name}"]
            pars[v.name] = nominal[v.name] * factor
            if not v.min <= pars[v.name] <= v.max:
                raise SoftPCCError(f"{sc.path}: [plant]: {v.name} = {pars[v.name]:.6g} {v.unit} "
                                   f"(factor {factor:.4g}) is outside [{v.min:g}, {v.max:g}]")
        for c0, c1 in (("a1", "a2"), ("a4", "a5")):  # k(0) = c0 - c1 must stay positive
            k0 = pars.get(f"seg{i}.{c0}", variables[f"seg{i}.{c0}"].start) \
                - pars.get(f"seg{i}.{c1}", variables[f"seg{i}.{c1}"].start)
            if not k0 > 0:
                raise SoftPCCError(f"{sc.path}: [plant.scale]: segment {i}'s {c0} - {c1} = {k0:.3g} "
                                   f"makes its stiffness at rest non-positive; scale {c0} and {c1} alike")
    delay, tau = fac.regulator(sc.regulator.delay, sc.regulator.tau)
    record = {"model": spec.model, "sections": spec.sections, "nominal": spec.nominal,
              "factors": [dict(f) for f in fac.segments],
              "uncertainty": {"seed": spec.uncertainty.seed,
                              "distribution": spec.uncertainty.distribution,
                              "spreads": dict(spec.uncertainty.spreads), "draw": fac.draw},
              "regulator": {"delay": delay, "tau": tau, "gain": fac.gain,
                            "nominal_delay": sc.regulator.delay, "nominal_tau": sc.regulator.tau},
              "parameters": dict(pars)}
    if spec.fmu is not None:
        record.update({"model": "external", "fmu": str(spec.fmu), "map": dict(spec.map)})
    if spec.robot_file is not None:
        record["robot_file"] = str(spec.robot_file)
    return pars, delay, tau, fac.gain, record


def _true_values(robot, spec) -> dict:
    """The plant FMU's parameters before ``[plant.scale]`` and the draw, by name.

    ``[robot]``'s values, or those of ``[plant] robot_file``'s robot (the
    true robot, named apart from the controller's model), then the absolute
    ``[plant.seg<i>]`` values.
    """
    true = spec.robot if spec.robot is not None else robot
    values = {v.name: v.start for v in dyn_mod.param_vars(true)}
    values.update(dict(spec.parameters))
    return values
