"""The controller as an FMU: feedforward + PD law, pressure allocation, IK reference table.

The closed loop of :mod:`softpcc.loop.master` with ``estimator = "true"`` runs with
FMUs only when the controller is one too.  The controller FMU built here

* evaluates :func:`softpcc.loop.control.control_function` -- the same CasADi
  function the Python master compiles, generated to C once more
  (``controller_casadi.c``), so there is one source of the law;
* reads the IK reference as a time table, ``resources/reference.csv``
  (columns ``t, q_d[1..n], qd_d[1..n], u_ff[1..3N]`` on the control grid;
  ``u_ff`` is :func:`softpcc.loop.control.feedforward_pressures`, already previewed
  and lag-compensated), held between rows and after the last;
* is sampled at ``sample_rate`` (time events at ``k / sample_rate``, outputs
  held between samples): at a sample instant ``t_k`` the command is the law
  of the reference at ``t_k`` and of the inputs ``q.<state>`` (the plant's
  outputs of the same names) set at ``t_k``; see ``fmus/models/controller/model.c``.

Variables (all Float64):

====================  ==========  ==============================================
name                  causality   meaning
====================  ==========  ==============================================
``q.seg1.eps`` ...    input       plant state q and q' (names of the plant's outputs)
``seg1.p1_cmd`` ...   output      commanded bellow pressure [Pa] (to the regulator)
``q_d.seg1.eps`` ...  output      reference state at the last sample
``u_ff[i]``, ``tau[i]`` local     feedforward pressure, wanted generalised force
``sample_rate``       parameter   control rate [Hz] (fixed)
``kp[i]``, ``kv[i]``  parameter   PD gains [1/s2], [1/s] (tunable)
``model.<name>``      parameter   the model the controller believes in (tunable;
                                  names of the plant's parameters)
``p_min``, ``p_max``  constant    pressure limits of the allocation [Pa]
====================  ==========  ==============================================

Entry points: :func:`build_controller_fmu` (any robot, gains and table) and
:func:`build_scenario_controller_fmu` (a closed-loop scenario: the table its
Python run would use).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from softpcc.model import dynamics as dyn_mod
from softpcc.model import plant as plant_mod
from softpcc.model import names as names_mod
from softpcc.fmi.build import (_V, _build, _constant, _identifier, _new_spec, _param, _Spec,
                               start_parameter_name)

__all__ = ["ReferenceTable", "reference_table", "scenario_reference", "build_controller_fmu",
           "build_scenario_controller_fmu", "controller_law", "EstimatorSettings",
           "estimator_settings"]


@dataclass(frozen=True)
class ReferenceTable:
    """The controller's time table (rows on the control grid).

    Attributes
    ----------
    t : (K,) [s]
    q_d, qd_d : (K, n) reference state and rate (``qd_d`` zero in the paper's law)
    u_ff : (K, 3N) feedforward pressures [Pa] to apply at ``t``
    """

    t: np.ndarray
    q_d: np.ndarray
    qd_d: np.ndarray
    u_ff: np.ndarray

    def to_csv(self, q_names, u_names) -> bytes:
        """The table as ``resources/reference.csv`` (17 significant digits: exact round trip)."""
        head = ["t"] + [f"q_d.{s}" for s in q_names] + [f"qd_d.{s}" for s in q_names] \
            + [f"u_ff.{s}" for s in u_names]
        lines = ["# softpcc controller reference: t [s], q_d, qd_d (state units), u_ff [Pa]; "
                 "held between rows and after the last",
                 ",".join(head)]
        data = np.column_stack([self.t, self.q_d, self.qd_d, self.u_ff])
        lines += [",".join(f"{x:.17g}" for x in row) for row in data]
        return ("\n".join(lines) + "\n").encode()


def controller_law(robot, dyn, config=None):
    """The feedback law of :func:`softpcc.loop.control.control_function` (``config`` unused)."""
    from softpcc.loop.control import control_function

    return control_function(robot, dyn)


def scenario_reference(sc, cfg=None):
    """The IK reference a closed-loop run of ``sc`` uses (:func:`softpcc.loop.scenario_run.scenario_reference`)."""
    from softpcc.loop.scenario_run import scenario_reference as reference

    return reference(sc, cfg)


def reference_table(robot, config, reference, h: float, p=None, correction=None) -> ReferenceTable:
    """The table of a :class:`~softpcc.loop.reference.Reference` for a controller configuration.

    ``u_ff`` is :func:`softpcc.loop.control.feedforward_pressures` of the reference
    (what the Python master applies) plus ``correction`` (K', 3N) [Pa], a
    learned feedforward (:mod:`softpcc.design.learn`, rows past its end add
    nothing), ``qd_d`` the reference rate when ``config.use_reference_rates``,
    else zero.
    """
    from softpcc.loop.control import feedforward_pressures

    dyn = dyn_mod.dynamics(robot)
    p = dyn.p0 if p is None else np.asarray(p, float)
    u_ff = feedforward_pressures(robot, dyn, config, reference.q, reference.qd, reference.qdd, h, p)
    if correction is not None:
        m = min(len(correction), len(u_ff))
        u_ff[:m] += np.asarray(correction, float)[:m]
    qd = reference.qd if config.use_reference_rates else np.zeros_like(reference.q)
    K = reference.q.shape[0]
    return ReferenceTable(np.arange(K) * h, np.asarray(reference.q, float).copy(),
                          np.asarray(qd, float).copy(), np.asarray(u_ff, float).copy())


@dataclass(frozen=True)
class EstimatorSettings:
    """The estimator inside a controller FMU (the master's, :func:`softpcc.loop.master.simulate`).

    Attributes
    ----------
    use_true : bool
        Feed the law the measured state inputs ``q.*`` (estimator "true")
        instead of the filter's estimate.
    x0 : (5n,) initial filter state ``(q, qd, P00, P01, P11)``
    r : (n + 1,) measurement variances (camera per coordinate, then IMU)
    Q : (3n,) process noise per step
    imu_rate, camera_rate : float [Hz]
    camera_latency : float [s]
    """

    use_true: bool
    x0: np.ndarray
    r: np.ndarray
    Q: np.ndarray
    imu_rate: float
    camera_rate: float
    camera_latency: float


def estimator_settings(robot, cfg, q0) -> EstimatorSettings:
    """The :class:`EstimatorSettings` of a loop configuration starting at ``q0`` (the master's)."""
    from softpcc.loop.master import filter_setup, sensor_rates

    init = filter_setup(robot, cfg, q0)
    imu_rate, fps, lat = sensor_rates(cfg)
    return EstimatorSettings(cfg.estimator == "true", np.asarray(init["x"], float),
                             np.asarray(init["r"], float), np.asarray(init["Q"], float),
                             imu_rate, fps, lat)


def _measured_at(robot, q) -> dict:
    """What noise-free sensors measure at ``q``: the camera's ``cam.seg<i>.end.*`` (segment
    ends, exact arc), ``cam.seg<i>.visible`` = 1, the IMU's ZYX ``imu.roll|pitch|yaw``."""
    from softpcc.fmi.build import IMU_OUTPUTS, camera_output_names
    from softpcc.model.kinematics import kinematics

    x = np.asarray(q, float) * np.repeat([sg.L0 for sg in robot.segments], robot.n_ik)
    _, R, ends = kinematics(robot, "arc").pose(x)
    meas, vis = camera_output_names(robot.n_segments)
    rpy = np.asarray(plant_mod._rpy_from_R(R)).ravel()
    return {**dict(zip(meas, ends.ravel())), **{v: 1.0 for v in vis},
            **dict(zip(IMU_OUTPUTS[:3], rpy))}


def _estimator_variables(s: _Spec, robot, est: EstimatorSettings, snames, unit_of) -> None:
    """Inputs (the sensors' outputs, same names), parameters and outputs of the estimator."""
    from softpcc.fmi.build import IMU_OUTPUTS, camera_output_names

    n, N, m = len(snames) // 2, robot.n_segments, s.macros
    m.update(CTRL_ESTIMATOR=1, N_XF=5 * n)
    m["VR_USE_TRUE"] = _param(s, "estimator.use_true", "1", "1: the law uses the measured state "
                              "inputs q.* (estimator true), 0: the filter's estimate",
                              float(est.use_true), 0, 1, tunable=False)
    m["VR_IMU_RATE"] = _param(s, "estimator.imu_rate", "Hz", "Sample rate of the IMU (its new "
                              "samples)", est.imu_rate, 1e-3, 1e6, tunable=False)
    m["VR_CAM_RATE"] = _param(s, "estimator.camera_rate", "Hz", "Frame rate of the camera",
                              est.camera_rate, 1e-3, 1e6, tunable=False)
    m["VR_CAM_LATENCY"] = _param(s, "estimator.camera_latency", "s", "Latency of the camera's "
                                 "frames", est.camera_latency, 0.0, 10.0, tunable=False)
    parts = [("P00", "variance of"), ("P01", "covariance of and rate of"), ("P11", "variance of rate of")]
    x0 = [_param(s, f"estimator.x0[{i + 1}]", "", f"Initial filter state {i + 1}: "
                 + (f"{snames[i]}" if i < 2 * n else f"{parts[i // n - 2][1]} {snames[i % n]}"),
                 est.x0[i], tunable=False) for i in range(5 * n)]
    r = [_param(s, f"estimator.r[{i + 1}]", "", "Measurement variance of " +
                (f"the camera's {snames[i]}" if i < n else "the IMU's tip bending"), est.r[i],
                0.0, 1e12, tunable=False) for i in range(n + 1)]
    q = [_param(s, f"estimator.Q[{i + 1}]", "", f"Process noise per step, {('q-q', 'q-qd', 'qd-qd')[i // n]} "
                f"of {snames[i % n]}", est.Q[i], 0.0, 1e12, tunable=False) for i in range(3 * n)]
    meas, vis = camera_output_names(N)
    # start values: the measurements at the filter's initial state (an importer may read
    # the command before it sets the inputs; markers at 0 would make the estimate NaN)
    start = _measured_at(robot, est.x0[:n])
    vm = [s.add(_V(nm, "m", f"Measured marker position {nm[4:]} [m] (the camera's {nm})",
                   "input", "continuous", None, start[nm])) for nm in meas]
    vv = [s.add(_V(nm, "", f"Visibility of marker {i + 1} (the camera's {nm})", "input",
                   "discrete", None, 1.0, type="Boolean")) for i, nm in enumerate(vis)]
    va = [s.add(_V(nm, "rad", f"Measured tip {nm[4:]} [rad] (the IMU's {nm})", "input",
                   "continuous", None, start[nm])) for nm in IMU_OUTPUTS[:3]]
    vh = [s.add(_V("q_hat." + snames[i], unit_of(snames[i], False), f"Estimated {snames[i]} "
                   f"[{unit_of(snames[i], False)}] at the last sample (what the law used)",
                   "output", "discrete", "calculated")) for i in range(n)]
    m.update(VR_XF0=x0[0], VR_R=r[0], VR_QN=q[0], VR_MARKERS=vm[0], VR_VISIBLE=vv[0],
             VR_RPY=va[0], VR_QHAT=vh[0])
    for v in vh:
        s.output_deps[v] = (vm + vv + va, "discrete")


def _controller_spec(robot, config, table: ReferenceTable, p, identifier: str,
                     estimator: EstimatorSettings | None = None) -> _Spec:
    from softpcc.native import densified, generate_c, source_fingerprint

    dyn = dyn_mod.dynamics(robot)
    n, nu = dyn.n, dyn.nu
    snames = names_mod.state_names(robot)
    unames = names_mod.input_names(robot)
    units = {"eps": ("1", "1/s"), "kx": ("1/m", "1/(m.s)"), "ky": ("1/m", "1/(m.s)")}
    pvars = dyn_mod.param_vars(robot)
    if table.q_d.shape[1] != n or table.qd_d.shape[1] != n or table.u_ff.shape[1] != nu:
        raise ValueError(f"reference table has {table.q_d.shape[1]}/{table.qd_d.shape[1]}/"
                         f"{table.u_ff.shape[1]} columns, the robot needs {n}/{n}/{nu}")
    if not np.all(np.diff(table.t) > 0):
        raise ValueError("reference table: times must increase")

    s = _new_spec("controller", identifier,
                  f"softpcc model-based controller ({robot.n_segments} segment(s)): "
                  + ("" if estimator is None else "Kalman estimator from IMU and camera, "
                     + "then ")
                  + "feedforward "
                  f"{'+'.join(config.terms)} + PD, pressure allocation within "
                  f"[{robot.p_min:g}, {robot.p_max:g}] Pa, IK reference table "
                  f"resources/reference.csv ({len(table.t)} rows), sampled at "
                  f"{config.rate_hz:g} Hz")
    m = s.macros
    m.update(N_Q=n, N_U=nu)
    _constant(s, "p_min", "Lowest pressure of the allocation [Pa]", robot.p_min, "Pa")
    _constant(s, "p_max", "Highest pressure of the allocation [Pa]", robot.p_max, "Pa")
    m["VR_RATE"] = _param(s, "sample_rate", "Hz", "Control rate (time events at k/sample_rate)",
                          config.rate_hz, 1e-3, 1e6, tunable=False)
    kp = np.broadcast_to(np.asarray(config.kp, float), (n,))
    kv = np.broadcast_to(np.asarray(config.kv, float), (n,))
    vkp = [_param(s, f"kp[{i + 1}]", "1/s2", f"Proportional gain of {snames[i]} (times M(q))",
                  kp[i], 0.0, 1e12) for i in range(n)]
    vkv = [_param(s, f"kv[{i + 1}]", "1/s", f"Derivative gain of {snames[i]} (times M(q))",
                  kv[i], 0.0, 1e12) for i in range(n)]
    vp = [_param(s, "model." + v.name, v.unit, "Controller model: " + v.description, p[j],
                 v.min, v.max) for j, v in enumerate(pvars)]
    m.update(VR_KP=vkp[0], VR_KV=vkv[0], VR_P0=vp[0])

    def unit_of(name, rate):
        return units[name.split(".")[-1].replace("_dot", "")][int(rate)]

    def unit_txt(name, rate):
        return f"[{unit_of(name, rate)}]"

    vq = [s.add(_V("q." + snames[i], unit_of(snames[i], False), f"Measured state {snames[i]} "
                   f"{unit_txt(snames[i], False)} (the plant's q.{snames[i]})",
                   "input", "continuous", None, 0.0)) for i in range(n)]
    vqd = [s.add(_V("q." + snames[n + i], unit_of(snames[i], True), f"Measured state "
                    f"{snames[n + i]} {unit_txt(snames[i], True)} (the plant's "
                    f"q.{snames[n + i]})", "input", "continuous", None, 0.0)) for i in range(n)]
    vu = [s.add(_V(f"{u}_cmd", "Pa", f"Commanded gauge pressure of bellow {u} [Pa] (to the "
                   "regulator; held between samples)", "output", "discrete", "calculated"))
          for u in unames]
    vref = [s.add(_V("q_d." + snames[i], unit_of(snames[i], False), f"Reference {snames[i]} "
                     f"{unit_txt(snames[i], False)} at the last sample", "output", "discrete",
                     "calculated")) for i in range(n)]
    vff = [s.add(_V(f"u_ff[{i + 1}]", "Pa", f"Feedforward pressure of {unames[i]} [Pa] at the "
                    "last sample", "local", "discrete", "calculated")) for i in range(nu)]
    m.update(VR_Q=vq[0], VR_QD=vqd[0], VR_U=vu[0], VR_QREF=vref[0], VR_UFF=vff[0])
    if estimator is None:       # (the estimator's generated function returns no tau)
        m["VR_TAU"] = [s.add(_V(f"tau[{i + 1}]", "", f"Wanted generalised force of {snames[i]} "
                                "[-] (before limits; units of the model's generalised "
                                "coordinates)", "local", "discrete", "calculated"))
                       for i in range(n)][0]
    for v in vref:
        s.output_deps[v] = ([], "")
        s.initial_deps[v] = []                                   # a row of the table
    if estimator is not None:
        _estimator_variables(s, robot, estimator, snames, unit_of)
    for v in vu:
        s.output_deps[v] = (vq + vqd + (s.output_deps[s.macros["VR_QHAT"]][0]
                                        if estimator is not None else []), "discrete")
        if estimator is None:   # the sample at t0 (with the estimator: all, undeclared)
            s.initial_deps[v] = sorted(vq + vqd + vkp + vkv + vp)

    # the law (and estimator), generated from the CasADi function the Python master compiles
    if estimator is None:
        fun = densified(controller_law(robot, dyn, config), f"{identifier}_law")
    else:
        from softpcc.loop.step import loop_step_function

        fun = densified(loop_step_function(robot, dyn), f"{identifier}_law")
    jac = _law_jacobian(fun, estimator is not None, f"{identifier}_jac")
    m["CTRL_LAW"] = f"{identifier}_law"                      # type: ignore[assignment]
    m["CTRL_JAC"] = f"{identifier}_jac"                      # type: ignore[assignment]
    m["CTRL_N_ARGS"] = fun.n_in()                  # CTRL_JAC: the seed after them
    m["CTRL_SZ_ARG"] = max(fun.sz_arg(), jac.sz_arg())
    m["CTRL_SZ_RES"] = max(fun.sz_res(), jac.sz_res())
    m["CTRL_SZ_IW"], m["CTRL_SZ_W"] = max(fun.sz_iw(), jac.sz_iw()), max(fun.sz_w(), jac.sz_w())
    s.directional_derivatives = True
    s.extra_sources.update(generate_c([fun, jac], "controller_casadi",
                                      {"with_header": True, "prefix": f"{identifier}_casadi_"}))
    s.extra_c = ("controller_casadi.c",)
    s.resources["reference.csv"] = table.to_csv(snames[:n], unames)
    # the law by content; the code generating the spec (the law, the feedforward,
    # this module) by source, like the plant's generator in fmi.build
    s.key_material = (fun.serialize().encode() + jac.serialize().encode()
                      + s.resources["reference.csv"]
                      + source_fingerprint(__name__).encode())
    s.stop_time = float(table.t[-1])
    s.step_size = 1.0 / config.rate_hz
    return s


# the law's arguments that are FMU inputs and its results that are FMU outputs:
# (q, qd) -> u of the law; (markers, visible, rpy, q_true, qd_true) -> (u, q_hat) of
# the estimator and law (softpcc.loop.step.loop_step_function)
_JAC_BLOCKS = {False: ((0, 1), (0,)), True: ((1, 2, 3, 9, 10), (1, 2))}


def _law_jacobian(fun, estimator: bool, name: str):
    """CasADi's forward derivative of the law's outputs w.r.t. its FMU inputs, for the
    FMU's directional derivatives: the same arguments as ``fun`` and a seed on the inputs
    (in the order of the arguments; ``fmus/models/controller/model.c`` maps them to value
    references), one dense result ``J seed`` with the rows (u[, q_hat]).  ``jtimes`` of
    the call uses the law's own forward function: C of the size of a few evaluations
    (the whole Jacobian, symbolically, is 13 times the law's C)."""
    import casadi as ca

    ins = [ca.MX.sym(fun.name_in(i), fun.size_in(i)) for i in range(fun.n_in())]
    outs = fun.call(ins)
    cols, rows = _JAC_BLOCKS[estimator]
    y = ca.vertcat(*(outs[i] for i in rows))
    z = ca.vertcat(*(ins[i] for i in cols))
    seed = ca.MX.sym("seed", z.shape[0])
    return ca.Function(name, [*ins, seed], [ca.densify(ca.jtimes(y, z, seed))],
                       [*fun.name_in(), "seed"], ["jac_seed"])


def build_controller_fmu(robot, config, table: ReferenceTable, out_dir, fmi_version: int = 2,
                         p=None, name: str = "softpcc_controller", cache: bool = True,
                         estimator: EstimatorSettings | None = None) -> Path:
    """Build a controller FMU (FMI 2 or 3, model exchange and co-simulation).

    Parameters
    ----------
    robot : softpcc.model.robot.Robot
    config : softpcc.loop.control.ControllerConfig
        Gains (start values of ``kp[i]``, ``kv[i]``) and rate (``sample_rate``).
    table : ReferenceTable
        The reference; written to ``resources/reference.csv``.
    out_dir : path-like
    fmi_version : {2, 3}
    p : array, optional
        The controller's model parameters (start values of ``model.*``;
        default the robot's).
    name : str
        File stem without the version suffix.
    cache : bool
    estimator : EstimatorSettings, optional
        Put the master's estimator before the law (:func:`estimator_settings`):
        the FMU then also takes the IMU's ``imu.roll|pitch|yaw`` and the camera's
        ``cam.seg<i>.end.x|y|z``, ``cam.seg<i>.visible`` (the sensor FMUs' output
        names) and outputs its estimate ``q_hat.<state>``; the generated function
        is :func:`softpcc.loop.step.loop_step_function`, the master's own.

    Returns
    -------
    Path
        ``out_dir/<name>_fmi<version>.fmu`` (model identifier = file stem).
    """
    dyn = dyn_mod.dynamics(robot)
    p = dyn.p0 if p is None else np.asarray(p, float)
    ident = _identifier(f"{name}_fmi{fmi_version}")
    return _build(_controller_spec(robot, config, table, p, ident, estimator), out_dir,
                  fmi_version, cache)


def build_scenario_controller_fmu(scenario, out_dir, fmi_version: int = 2, cfg=None,
                                  reference=None, name: str | None = None,
                                  estimator: bool = False) -> Path:
    """The controller FMU of a closed-loop scenario (its IK reference and gains).

    Parameters
    ----------
    scenario : softpcc.scenario.Scenario or path
    out_dir : path-like
    fmi_version : {2, 3}
    cfg : softpcc.loop.config.LoopConfig, optional
        Default :func:`softpcc.loop.config.loop_config` of the scenario.
    reference : softpcc.loop.reference.Reference, optional
        Default :func:`scenario_reference` (the IK solved here).
    name : str, optional
        File stem; default ``softpcc_controller_<scenario file stem>`` (with the
        estimator ``..._estimator``).
    estimator : bool
        Include the scenario's estimator (:func:`estimator_settings`; the
        loop's whole controller side, as ``softpcc run`` runs it).
    """
    from softpcc.loop.config import loop_config
    from softpcc.scenario import load_scenario

    sc = scenario if hasattr(scenario, "robot") else load_scenario(scenario)
    cfg = cfg or loop_config(sc)
    robot = sc.robot()
    ref = reference if reference is not None else scenario_reference(sc, cfg)
    table = reference_table(robot, cfg.controller, ref, cfg.step,
                            correction=cfg.feedforward_correction)
    stem = Path(str(sc.path)).stem if getattr(sc, "path", None) else "scenario"
    est = estimator_settings(robot, cfg, ref.q[0]) if estimator else None
    stem += "_estimator" if estimator else ""
    return build_controller_fmu(robot, cfg.controller, table, out_dir, fmi_version,
                                name=name or _identifier(f"softpcc_controller_{stem}"),
                                estimator=est)


def simulate_fmu_loop(robot, cfg, fmus: dict, duration: float | None = None,
                      q_start=None) -> dict:
    """Plant, regulator and controller FMUs in the data flow of :func:`softpcc.loop.master.simulate`.

    Per step ``[t_k, t_k + h]``: read the plant's outputs at ``t_k``; set them
    as the controller's inputs and read its command (the sample at ``t_k``);
    regulator <- command, plant <- delivered pressures (the regulator's output
    at ``t_k``); ``doStep`` plant, regulator and controller.  With
    ``cfg.estimator = "true"`` this is the Python master with its controller
    replaced by the FMU, so the two agree to rounding.

    Parameters
    ----------
    robot : Robot
    cfg : softpcc.loop.config.LoopConfig
        Step, regulator parameters, plant overrides, interface ("cs"/"me").
    fmus : dict
        Paths of ``"plant"``, ``"regulator"``, ``"controller"``.
    duration : float, optional
        Default ``cfg.duration``.
    q_start : array (n,), optional
        Initial q of the plant (start values of its states; the Python master
        starts where the reference starts, ``reference.q[0]``); default straight.

    Returns
    -------
    dict
        ``t`` (K,), ``tip`` (K, 3), ``q`` (K, 2n), ``u_cmd`` (K, 3N), ``p`` (K, 3N).
    """
    from softpcc.fmi.instance import Instance

    dyn = dyn_mod.dynamics(robot)
    n, nu = dyn.n, dyn.nu
    h = cfg.step
    K = int(round((cfg.duration if duration is None else duration) / h)) + 1
    snames = names_mod.state_names(robot)
    unames = names_mod.input_names(robot)
    pnames = [v.name for v in dyn_mod.param_vars(robot)]
    plant_pars = dict(zip(pnames, dyn.p0))
    if q_start is not None:
        plant_pars.update(zip(map(start_parameter_name, snames[:n]), np.asarray(q_start, float)))
    plant_pars.update(cfg.plant_parameters)
    itf = cfg.interface
    opened = []
    try:
        plant = Instance(fmus["plant"], "plant", itf, plant_pars)
        opened.append(plant)
        reg = Instance(fmus["regulator"], "regulator", itf,
                       {"p_min": robot.p_min, "p_max": robot.p_max, **cfg.regulator})
        opened.append(reg)
        ctrl = Instance(fmus["controller"], "controller", itf)
        opened.append(ctrl)
        y = plant.signals(["q." + s for s in snames] + ["tip.x", "tip.y", "tip.z"])
        u_in = plant.signals(unames)
        c_in = ctrl.signals(["q." + s for s in snames])
        c_out = ctrl.signals([u + "_cmd" for u in unames])
        r_in = reg.signals([u + "_cmd" for u in unames])
        r_out = reg.signals(unames)
        rec = {"q": np.full((K, 2 * n), np.nan), "tip": np.full((K, 3), np.nan),
               "u_cmd": np.full((K, nu), np.nan), "p": np.full((K, nu), np.nan)}
        for k in range(K):
            t = k * h
            plant.read(y)
            reg.read(r_out)
            c_in.values[:2 * n] = y.values[:2 * n]
            ctrl.write(c_in)
            ctrl.read(c_out)
            rec["q"][k] = y.values[:2 * n]
            rec["tip"][k] = y.values[2 * n:2 * n + 3]
            rec["u_cmd"][k] = c_out.values[:nu]
            rec["p"][k] = r_out.values[:nu]
            if k == K - 1:
                break
            r_in.values[:nu] = c_out.values[:nu]
            u_in.values[:nu] = r_out.values[:nu]
            reg.write(r_in)
            plant.write(u_in)
            for inst in (plant, reg, ctrl):
                inst.do_step(t, h)
    finally:
        for inst in opened:
            inst.free()
    return {"t": np.arange(K) * h, **rec}
