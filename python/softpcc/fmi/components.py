"""The component FMUs' specifications: pressure regulator, IMU and camera.

Each function returns the :class:`softpcc.fmi.spec._Spec` of one FMU; the C
models are in ``fmus/models/<kind>/model.c`` and :mod:`softpcc.fmi.build`
writes, compiles and packages them.
"""

from __future__ import annotations

import math

from softpcc.fmi.spec import _V, _Spec, _constant, _enum_param, _int_param, _new_spec, _param
from softpcc.model import names as names_mod

# ---- components ------------------------------------------------------------
#
# Naming: a signal has one name on every FMU that produces or consumes it --
# the plant's (softpcc.model.dynamics): the regulator delivers seg<i>.p<j> to
# the plant and takes seg<i>.p<j>_cmd from the controller; the IMU takes the
# plant's tip.R11..R33, tip.wx..wz, the camera its seg<i>.end.x|y|z.  What a
# sensor measures carries the sensor's prefix (imu.roll, cam.seg1.end.x), as
# in results.csv.

IMU_OUTPUTS = ("imu.roll", "imu.pitch", "imu.yaw",
               "imu.roll_rate", "imu.pitch_rate", "imu.yaw_rate")
"""The IMU FMU's outputs: measured ZYX angles [rad], then their rates [rad/s]."""

SEED_MAX = 2 ** 31 - 1
"""Largest seed of the sensors' noise generators (an FMI Integer, 32 bits)."""


def camera_output_names(n_markers: int) -> tuple[list[str], list[str]]:
    """The camera FMU's outputs: ``cam.seg<i>.end.x|y|z`` [m] and ``cam.seg<i>.visible``."""
    return (["cam." + nm for nm in names_mod.segment_end_names(n_markers)],
            [f"cam.seg{i}.visible" for i in range(1, n_markers + 1)])


def _regulator_spec(n: int, identifier: str) -> _Spec:
    s = _new_spec("regulator", identifier,
                  f"Pressure regulators (Festo VEAB-like), {n} channels: saturation, "
                  "sampled transport delay, rate limit, 1st/2nd-order lag; model exchange "
                  "has a time event per sample (sample_rate 1 kHz; sample_events = "
                  "every_sample, the default), or with sample_events = on_change only "
                  "where the delayed set point changes (and one per delay at rest), for a "
                  "command that changes at events or communication points")
    m = s.macros
    m["N_CH"] = n
    _constant(s, "n_channels", "Number of channels (bellows)", n, type="Integer")
    m["VR_DELAY"] = _param(s, "delay", "s", "Transport delay (rounded to whole samples)",
                           0.125, 0.0, 10.0, tunable=False)
    m["VR_ORDER"] = _int_param(s, "order", "Order of the lag (1 or 2)", 1, 1, 2, tunable=False)
    m["VR_TAU"] = _param(s, "tau", "s", "Lag time constant (2nd order: 1/natural frequency)",
                         0.02, 1e-6, 100.0)
    m["VR_ZETA"] = _param(s, "zeta", "1", "Damping ratio of the 2nd-order lag", 0.7, 0.01, 100.0)
    m["VR_P_MIN"] = _param(s, "p_min", "Pa", "Lowest deliverable pressure (saturation)",
                           -60e3, -1e7, 1e7)
    m["VR_P_MAX"] = _param(s, "p_max", "Pa", "Highest deliverable pressure (saturation)",
                           60e3, -1e7, 1e7)
    m["VR_RATE"] = _param(s, "rate_limit", "Pa/s", "Largest rate of change of the set point",
                          2e6, 1e-3, 1e12)
    m["VR_FS"] = _param(s, "sample_rate", "Hz", "Internal sample rate of the delay line",
                        1000.0, 1.0, 1e6, tunable=False)
    m["VR_SAMPLE_EVENTS"] = _enum_param(
        s, "sample_events", "Model exchange: which delay-line samples are time events "
        "(co-simulation takes every sample internally either way)", 0, "SampleEvents",
        (("every_sample", "every sample (exact for a continuously varying command)"),
         ("on_change", "only samples where the delayed set point changes, and at least one per "
          "delay: the command is held as last set (exact for a command that changes at events "
          "or communication points, e.g. a sampled controller's)")), tunable=False)
    chans = names_mod.bellow_names(n)
    vin = [s.add(_V(f"{c}_cmd", "Pa", f"Commanded gauge pressure of bellow {c} [Pa] (from the "
                    "controller)", "input", "continuous", None, 0.0)) for c in chans]
    vp = [s.add(_V(c, "Pa", f"Delivered gauge pressure of bellow {c} [Pa] (to the plant; a "
                   "state, its start value is the pressure at rest before t0)", "output",
                   "continuous", "exact", 0.0)) for c in chans]
    vdp = [s.add(_V(f"{c}_rate", "Pa/s", f"Rate of the delivered pressure {c} [Pa/s] (state of "
                    "the 2nd-order lag)", "local", "continuous", "exact", 0.0)) for c in chans]
    vderp = [s.add(_V(f"der({c})", "Pa/s", f"Derivative of {c} [Pa/s]", "local",
                      "continuous", "calculated", derivative=vp[i])) for i, c in enumerate(chans)]
    vderdp = [s.add(_V(f"der({c}_rate)", "Pa/s2", f"Derivative of {c}_rate [Pa/s2]", "local",
                       "continuous", "calculated", derivative=vdp[i]))
              for i, c in enumerate(chans)]
    m.update(VR_P_CMD=vin[0], VR_P=vp[0], VR_DP=vdp[0], VR_DER_P=vderp[0], VR_DER_DP=vderdp[0])
    s.states = [(vp[i], vderp[i]) for i in range(n)] + [(vdp[i], vderdp[i]) for i in range(n)]
    # p[i] is the state itself; the command acts on der(p) only through the
    # sampled, held set point (at events, not instantaneously)
    params = [v.vr for v in s.variables if v.causality == "parameter"]
    for i in range(n):
        s.output_deps[vp[i]] = ([vp[i]], "")
        s.derivative_deps[vderp[i]] = [vp[i], vdp[i]]
        s.derivative_deps[vderdp[i]] = [vp[i], vdp[i]]
        # at t0 the set point r is the first sample of p_cmd[i] (rate limited
        # from the rest pressure p[i]), so the derivatives depend on it there
        for d in (vderp[i], vderdp[i]):
            s.initial_deps[d] = sorted([vp[i], vdp[i], vin[i], *params])
    # DefaultExperiment: a command step's whole response at the defaults (the delay,
    # then ten lag time constants); the delay line's 1 ms sample as the step
    s.directional_derivatives = True     # model.c: the partials at the current instant
    s.stop_time = 0.125 + 10 * 0.02
    s.step_size = 1e-3
    return s


def _imu_spec(identifier: str) -> _Spec:
    s = _new_spec("imu", identifier,
                  "IMU (BNO055-like fusion output): ZYX roll-pitch-yaw and Euler rates, "
                  "sampled, biased, noisy and quantised")
    m = s.macros
    lsb = math.radians(1.0 / 16.0)
    m["VR_FS"] = _param(s, "sample_rate", "Hz", "Output data rate", 100.0, 0.1, 1e5,
                        tunable=False)
    m["VR_NOISE_STD"] = _param(s, "noise_std", "rad", "Standard deviation of the white noise "
                               "on each Euler angle", 0.01, 0.0, 10.0)
    vb = [_param(s, f"bias_{a}", "rad", f"Constant bias of {a}", 0.0, -10.0, 10.0)
          for a in ("roll", "pitch", "yaw")]
    m["VR_BIAS"] = vb[0]
    m["VR_QUANT"] = _param(s, "quant_step", "rad", "Quantisation step of the angles "
                           "(BNO055 Euler LSB 1/16 deg; 0 disables)", lsb, 0.0, 1.0)
    m["VR_RATE_NOISE_STD"] = _param(s, "rate_noise_std", "rad/s", "Standard deviation of the "
                                    "white noise on each Euler rate", 0.0025, 0.0, 100.0)
    m["VR_RATE_QUANT"] = _param(s, "rate_quant_step", "rad/s", "Quantisation step of the "
                                "rates (BNO055 gyro LSB 1/16 deg/s; 0 disables)", lsb, 0.0, 10.0)
    m["VR_SEED"] = _int_param(s, "seed", "Seed of the noise generator", 1, 0, SEED_MAX,
                              tunable=False)
    m["VR_OMEGA_FRAME"] = _enum_param(s, "omega_frame", "Frame of the input omega: world "
                                      "(as the plant's tip.w*) or tip (gyroscope)", 1,
                                      "OmegaFrame", (("tip", "the tip's frame (gyroscope)"),
                                                     ("world", "the world frame")))
    eye = [1, 0, 0, 0, 1, 0, 0, 0, 1]
    vr_ = [s.add(_V(nm, "1", f"Tip rotation matrix (world from tip), row-major entry "
                    f"({nm[-2]},{nm[-1]}) [1] (the plant's {nm})", "input", "continuous", None,
                    float(eye[k]))) for k, nm in enumerate(names_mod.tip_rotation_names())]
    vw = [s.add(_V(nm, "rad/s", f"Tip angular velocity, {nm[-1]} [rad/s] (frame: omega_frame; "
                   f"the plant's {nm} is world)", "input", "continuous", None, 0.0))
          for nm in names_mod.tip_angular_velocity_names()]
    va = [s.add(_V(nm, "rad", f"Measured {nm[4:]} [rad] (ZYX: R = Rz(yaw) Ry(pitch) Rx(roll))",
                   "output", "discrete", "calculated")) for nm in IMU_OUTPUTS[:3]]
    vrt = [s.add(_V(nm, "rad/s", f"Measured rate of {nm[4:-5]} [rad/s]", "output", "discrete",
                    "calculated")) for nm in IMU_OUTPUTS[3:]]
    m.update(VR_R=vr_[0], VR_OMEGA=vw[0], VR_ANGLES=va[0], VR_RATES=vrt[0])
    # roll = atan2(R32, R33), pitch = -asin(R31), yaw = atan2(R21, R11)
    angle_r = ([vr_[7], vr_[8]], [vr_[6]], [vr_[0], vr_[3]])
    # the measurement at t0 adds bias, noise (seed, std) and quantisation
    noise = [m["VR_NOISE_STD"], m["VR_QUANT"], m["VR_SEED"]]
    rate_noise = [m["VR_RATE_NOISE_STD"], m["VR_RATE_QUANT"], m["VR_SEED"], m["VR_OMEGA_FRAME"]]
    for i, v in enumerate(va):
        s.output_deps[v] = (angle_r[i], "discrete")
        s.initial_deps[v] = sorted(angle_r[i] + [vb[i]] + noise)
    for v in vrt:
        s.output_deps[v] = (vr_ + vw, "discrete")
        s.initial_deps[v] = sorted(vr_ + vw + rate_noise)
    s.directional_derivatives = True     # model.c: the partials at the current instant
    s.stop_time, s.step_size = 0.5, 0.01      # 50 samples at the default 100 Hz
    return s


def _camera_spec(n: int, identifier: str) -> _Spec:
    s = _new_spec("camera", identifier,
                  f"Camera (OpenMV-like marker tracker), {n} markers: frame rate, latency, "
                  "noise, field of view (box or cone), lost-marker flag")
    m = s.macros
    m["N_MK"] = n
    _constant(s, "n_markers", "Number of tracked markers", n, type="Integer")
    m["VR_FPS"] = _param(s, "frame_rate", "Hz", "Frame rate", 30.0, 0.1, 1e4, tunable=False)
    m["VR_LATENCY"] = _param(s, "latency", "s", "Delay from capture to delivery of a frame",
                             1.0 / 30.0, 0.0, 10.0, tunable=False)
    m["VR_NOISE_STD"] = _param(s, "noise_std", "m", "Standard deviation of the measurement "
                               "noise per coordinate (pixel equivalent)", 3e-4, 0.0, 1.0)
    m["VR_FOV_TYPE"] = _enum_param(s, "fov_type", "Field of view: an axis-aligned box or a cone",
                                   0, "FovType", (("box", "axis-aligned box"),
                                                  ("cone", "cone from cam_pos along cam_axis")))
    box = []
    for ax in "xyz":
        box.append(_param(s, f"box_{ax}min", "m", f"Field-of-view box, lower {ax}", -1.0))
        box.append(_param(s, f"box_{ax}max", "m", f"Field-of-view box, upper {ax}", 1.0))
    m["VR_BOX"] = box[0]
    cam = [_param(s, f"cam_pos[{k+1}]", "m", f"Cone apex (camera position), {'xyz'[k]}", v)
           for k, v in enumerate((0.0, 0.0, 0.5))]
    axis = [_param(s, f"cam_axis[{k+1}]", "1", f"Cone axis (viewing direction), {'xyz'[k]}", v)
            for k, v in enumerate((0.0, 0.0, -1.0))]
    m.update(VR_CAM_POS=cam[0], VR_CAM_AXIS=axis[0])
    m["VR_CONE_HALF_ANGLE"] = _param(s, "cone_half_angle", "rad", "Half opening angle of the "
                                     "cone", math.radians(35.0), 0.0, math.pi)
    m["VR_CONE_RANGE"] = _param(s, "cone_range", "m", "Largest distance seen by the camera",
                                2.0, 0.0, 1e3)
    m["VR_SEED"] = _int_param(s, "seed", "Seed of the noise generator", 1, 0, SEED_MAX,
                              tunable=False)
    ends = names_mod.segment_end_names(n)
    meas, vis = camera_output_names(n)
    vpos = [s.add(_V(nm, "m", f"True position of marker {k // 3 + 1} (end of segment "
                     f"{k // 3 + 1}), world {nm[-1]} [m] (the plant's {nm})", "input",
                     "continuous", None, 0.0)) for k, nm in enumerate(ends)]
    vmeas = [s.add(_V(nm, "m", f"Measured position of marker {k // 3 + 1}, world {nm[-1]} [m] "
                      "(held while lost)", "output", "discrete", "calculated"))
             for k, nm in enumerate(meas)]
    vvis = [s.add(_V(nm, "", f"True if marker {i + 1} was seen in the last delivered frame",
                     "output", "discrete", "calculated", type="Boolean"))
            for i, nm in enumerate(vis)]
    m.update(VR_POS=vpos[0], VR_MEAS=vmeas[0], VR_VISIBLE=vvis[0])
    # a coordinate is held while its marker is lost, so it depends on all
    # three (through the field of view); at t0 also on the field of view's
    # parameters, the noise and, through a zero latency, the frame delivery
    params = [v.vr for v in s.variables if v.causality == "parameter"]
    for i in range(n):
        own = vpos[3 * i: 3 * i + 3]
        for j in range(3):
            s.output_deps[vmeas[3 * i + j]] = (own, "discrete")
            s.initial_deps[vmeas[3 * i + j]] = sorted(own + params)
        # FMI 2 allows the kinds constant/fixed/tunable/discrete for Real unknowns only
        s.output_deps[vvis[i]] = (own, "")
        s.initial_deps[vvis[i]] = sorted(own + params)
    s.directional_derivatives = True     # model.c: the partials at the current instant
    s.stop_time, s.step_size = 2.0, 1.0 / 30  # 60 frames at the default 30 Hz
    return s
