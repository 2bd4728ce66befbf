"""Build FMI 2.0 / FMI 3.0 FMUs: CasADi -> C -> modelDescription -> gcc -> .fmu.

Every FMU built here contains *both* interfaces (model exchange and
co-simulation, one binary), the C sources (``sources/``, with
``buildDescription.xml`` for FMI 3) and a linux binary compiled with gcc.
The FMI API is implemented once, by hand, in ``fmus/src`` (the style of the
FMI working group's Reference-FMUs); a model is a thin ``model.c`` in
``fmus/models/<kind>/`` plus a ``config.h`` generated here from the variable
list.

* The plant (:func:`build_plant_fmu`) comes from a
  :class:`~softpcc.model.symbolic.SymbolicModel`: its CasADi functions ``ode``,
  ``output`` and ``step`` are generated into ``plant_casadi.c`` as
  ``<id>_ode``, ``<id>_output`` and ``<id>_step`` (``<id>`` is the model
  identifier, so two FMUs never clash); ``fmus/models/plant/model.c`` calls
  them.  Co-simulation sub-steps with ``step`` (at most ``h_max``), halving
  a sub-step whose residual exceeds ``step_tol``; model exchange uses
  ``ode`` and ``output``.
* The components (:func:`build_component_fmu`): the pressure ``regulator``,
  the ``imu`` and the ``camera``, with ``n_channels`` channels / markers.

Builds are reproducible (deterministic zip entry order and time stamps) and
cached: the cache key is a hash of every input (sources, variables,
serialized CasADi functions, the source of the generating Python modules,
compiler and flags, CasADi's version), so a repeated build only copies the
cached FMU.  The cache lives in the checkout's ``build/fmu_cache`` (or
``$SOFTPCC_FMU_CACHE``; see :mod:`softpcc.native`).
"""

from __future__ import annotations

import datetime
import hashlib
import math
import os
import re
import shutil
import subprocess
import tempfile
import uuid
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Sequence
from xml.sax.saxutils import quoteattr

from softpcc.paths import REPO_ROOT
from softpcc.model import dynamics as dyn
from softpcc.model.symbolic import SymbolicModel
from softpcc.outputs import progress

__all__ = ["build_plant_fmu", "build_component_fmu", "build_all", "COMPONENT_KINDS",
           "fmu_sources_dir", "generation_date", "start_parameter_name", "IMU_OUTPUTS",
           "camera_output_names", "PLATFORMS", "DEFAULT_PLATFORMS"]

# 2: generated C marks unused parameters (warning-free), signal names shared across FMUs;
# 3: both of those together, with the platforms and the initial unknowns' dependencies
BUILDER_VERSION = "3"
GENERATION_DATE = "2026-12-16T00:00:00Z"    # the date of BUILDER_VERSION (see generation_date)
GENERATION_TOOL = "softpcc.fmi.build"
COMPONENT_KINDS = ("regulator", "imu", "camera")

_ROOT = REPO_ROOT
_SRC = _ROOT / "fmus" / "src"
_MODELS = _ROOT / "fmus" / "models"
_COMMON_SOURCES = ("common.c", "cosimulation.c")
_COMMON_HEADERS = ("model.h", "rng.h")
_FMI_HEADERS = {
    2: ("fmi2Functions.h", "fmi2FunctionTypes.h", "fmi2TypesPlatform.h"),
    3: ("fmi3Functions.h", "fmi3FunctionTypes.h", "fmi3PlatformTypes.h"),
}
_PLATFORM = {2: "linux64", 3: "x86_64-linux"}


@dataclass(frozen=True)
class _Platform:
    """A target of the binaries: its folder per FMI version and its toolchain."""

    folder2: str | None                 # FMI 2.0 folder (None: FMI 2 defines none)
    folder3: str
    cc: str
    suffix: str
    debian_package: str
    flags: tuple[str, ...] = ()


PLATFORMS = {
    "x86_64-linux": _Platform("linux64", "x86_64-linux", "gcc", ".so", "gcc", ("-fPIC",)),
    # static libgcc: the DLL must load on a Windows without MinGW's runtime DLLs
    "x86_64-windows": _Platform("win64", "x86_64-windows", "x86_64-w64-mingw32-gcc", ".dll",
                                "gcc-mingw-w64-x86-64", ("-static-libgcc",)),
    "aarch64-linux": _Platform(None, "aarch64-linux", "aarch64-linux-gnu-gcc", ".so",
                               "gcc-aarch64-linux-gnu", ("-fPIC",)),
}
"""Supported binary platforms (FMI 3 names).  FMI 2.0 names only win32/64,
linux32/64 and darwin32/64, so ``aarch64-linux`` exists in FMI 3 FMUs only."""

DEFAULT_PLATFORMS = ("x86_64-linux",)
"""Native only: a default build must not depend on which cross toolchains happen
to be installed (the same inputs give the same FMU on every machine), and stays
fast; cross binaries are asked for with ``platforms=`` / ``--platforms``."""
# -O1: the plant's generated C (2 MB for three segments) compiles in about half
# the time of -O2 and runs as fast (BENCHMARKS.md, "First contact")
CFLAGS = ("-O1", "-std=c99", "-shared", "-fvisibility=hidden", "-Wall",
          "-Wno-unused-function", "-Wno-unused-variable")
_ZIP_DATE = (1980, 1, 1, 0, 0, 0)


def generation_date() -> str:
    """The ``generationDateAndTime`` of every FMU built here (ISO 8601, UTC).

    Builds are reproducible (same inputs, same bytes) and cached by their
    inputs, so the date is not the wall clock's: it is ``$SOURCE_DATE_EPOCH``
    when set (the reproducible-builds convention, e.g. a release's commit
    time), else :data:`GENERATION_DATE`, the date of the builder's version
    (:data:`BUILDER_VERSION`).
    """
    epoch = os.environ.get("SOURCE_DATE_EPOCH")
    if epoch is None:
        return GENERATION_DATE
    try:
        stamp = datetime.datetime.fromtimestamp(int(epoch), datetime.timezone.utc)
    except (ValueError, OverflowError, OSError):
        raise ValueError(f"SOURCE_DATE_EPOCH: {epoch!r} is not a Unix time in seconds") from None
    return stamp.strftime("%Y-%m-%dT%H:%M:%SZ")


def fmu_sources_dir() -> Path:
    """Directory of the hand-written FMI layer (``fmus/src``)."""
    return _SRC


def fmu_models_dir() -> Path:
    """Directory of the models' C files (``fmus/models/<kind>/model.c``)."""
    return _MODELS


# --------------------------------------------------------------------------
# variables and model specification
# --------------------------------------------------------------------------

@dataclass
class _V:
    """A scalar Float64 FMU variable (value reference = position in the list)."""

    name: str
    unit: str
    description: str
    causality: str                      # parameter, input, output, local, independent
    variability: str                    # fixed, tunable, discrete, continuous
    initial: str | None = None          # exact, calculated, approx or None
    start: float | None = None
    min: float | None = None
    max: float | None = None
    derivative: int | None = None       # vr of the state this is the derivative of
    vr: int = -1


@dataclass
class _Spec:
    """Everything needed to write one FMU (both FMI versions)."""

    kind: str                           # plant, regulator, imu, camera
    identifier: str
    description: str
    variables: list[_V]
    macros: dict[str, int]              # name -> value (VR_* and sizes) for config.h
    states: list[tuple[int, int]]       # (state vr, derivative vr)
    output_deps: dict[int, tuple[list[int], str]]   # output vr -> (known vrs, kind)
    derivative_deps: dict[int, list[int]]           # derivative vr -> known vrs
    # initial unknown vr -> knowns at initialisation (inputs, exact start values)
    initial_deps: dict[int, list[int]] = field(default_factory=dict)
    extra_sources: dict[str, str] = field(default_factory=dict)   # generated files
    extra_c: tuple[str, ...] = ()       # extra C files among extra_sources
    resources: dict[str, bytes] = field(default_factory=dict)     # files for resources/
    stop_time: float = 1.0
    step_size: float = 1e-3
    key_material: bytes = b""

    def add(self, v: _V) -> int:
        v.vr = len(self.variables)
        self.variables.append(v)
        return v.vr


def _new_spec(kind: str, identifier: str, description: str) -> _Spec:
    spec = _Spec(kind, identifier, description, [], {}, [], {}, {})
    spec.add(_V("time", "s", "Simulation time", "independent", "continuous"))
    return spec


def _param(spec: _Spec, name, unit, desc, start, lo=None, hi=None, tunable=True) -> int:
    return spec.add(_V(name, unit, desc, "parameter", "tunable" if tunable else "fixed",
                       "exact", float(start), lo, hi))


def _constant(spec: _Spec, name, desc, value, unit: str = "1") -> int:
    return spec.add(_V(name, unit, desc, "local", "constant", "exact", float(value)))


def _identifier(name: str) -> str:
    ident = re.sub(r"[^A-Za-z0-9_]", "_", name)
    if not ident or not (ident[0].isalpha() or ident[0] == "_"):
        ident = "m_" + ident
    return ident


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


def camera_output_names(n_markers: int) -> tuple[list[str], list[str]]:
    """The camera FMU's outputs: ``cam.seg<i>.end.x|y|z`` [m] and ``cam.seg<i>.visible``."""
    return (["cam." + nm for nm in dyn.segment_end_names(n_markers)],
            [f"cam.seg{i}.visible" for i in range(1, n_markers + 1)])


def _regulator_spec(n: int, identifier: str) -> _Spec:
    s = _new_spec("regulator", identifier,
                  f"Pressure regulators (Festo VEAB-like), {n} channels: saturation, "
                  "sampled transport delay, rate limit, 1st/2nd-order lag")
    m = s.macros
    m["N_CH"] = n
    _constant(s, "n_channels", "Number of channels (bellows)", n)
    m["VR_DELAY"] = _param(s, "delay", "s", "Transport delay (rounded to whole samples)",
                           0.125, 0.0, 10.0, tunable=False)
    m["VR_ORDER"] = _param(s, "order", "1", "Order of the lag (1 or 2)", 1, 1, 2, tunable=False)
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
    chans = dyn.bellow_names(n)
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
    s.stop_time = 1.0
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
    m["VR_SEED"] = _param(s, "seed", "1", "Seed of the noise generator", 1, 0, 2.0 ** 53,
                          tunable=False)
    m["VR_OMEGA_FRAME"] = _param(s, "omega_frame", "1", "Frame of the input omega: 1 world "
                                 "(as the plant's tip.w*), 0 tip (gyroscope)", 1, 0, 1)
    eye = [1, 0, 0, 0, 1, 0, 0, 0, 1]
    vr_ = [s.add(_V(nm, "1", f"Tip rotation matrix (world from tip), row-major entry "
                    f"({nm[-2]},{nm[-1]}) [1] (the plant's {nm})", "input", "continuous", None,
                    float(eye[k]))) for k, nm in enumerate(dyn.tip_rotation_names())]
    vw = [s.add(_V(nm, "rad/s", f"Tip angular velocity, {nm[-1]} [rad/s] (frame: omega_frame; "
                   f"the plant's {nm} is world)", "input", "continuous", None, 0.0))
          for nm in dyn.tip_angular_velocity_names()]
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
    return s


def _camera_spec(n: int, identifier: str) -> _Spec:
    s = _new_spec("camera", identifier,
                  f"Camera (OpenMV-like marker tracker), {n} markers: frame rate, latency, "
                  "noise, field of view (box or cone), lost-marker flag")
    m = s.macros
    m["N_MK"] = n
    _constant(s, "n_markers", "Number of tracked markers", n)
    m["VR_FPS"] = _param(s, "frame_rate", "Hz", "Frame rate", 30.0, 0.1, 1e4, tunable=False)
    m["VR_LATENCY"] = _param(s, "latency", "s", "Delay from capture to delivery of a frame",
                             1.0 / 30.0, 0.0, 10.0, tunable=False)
    m["VR_NOISE_STD"] = _param(s, "noise_std", "m", "Standard deviation of the measurement "
                               "noise per coordinate (pixel equivalent)", 3e-4, 0.0, 1.0)
    m["VR_FOV_TYPE"] = _param(s, "fov_type", "1", "Field of view: 0 axis-aligned box, 1 cone",
                              0, 0, 1)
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
    m["VR_SEED"] = _param(s, "seed", "1", "Seed of the noise generator", 1, 0, 2.0 ** 53,
                          tunable=False)
    ends = dyn.segment_end_names(n)
    meas, vis = camera_output_names(n)
    vpos = [s.add(_V(nm, "m", f"True position of marker {k // 3 + 1} (end of segment "
                     f"{k // 3 + 1}), world {nm[-1]} [m] (the plant's {nm})", "input",
                     "continuous", None, 0.0)) for k, nm in enumerate(ends)]
    vmeas = [s.add(_V(nm, "m", f"Measured position of marker {k // 3 + 1}, world {nm[-1]} [m] "
                      "(held while lost)", "output", "discrete", "calculated"))
             for k, nm in enumerate(meas)]
    vvis = [s.add(_V(nm, "1", f"1 if marker {i + 1} was seen in the last delivered frame, "
                     "else 0 [1]", "output", "discrete", "calculated"))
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
        s.output_deps[vvis[i]] = (own, "discrete")
        s.initial_deps[vvis[i]] = sorted(own + params)
    return s


# ---- plant -----------------------------------------------------------------

def start_parameter_name(state: str) -> str:
    """The plant FMU's parameter holding the initial value of ``state``: ``<state>_start``.

    (The Modelica convention of ``y_start``; e.g. ``seg1.eps_start``.)
    """
    return f"{state}_start"


def _plant_spec(model: SymbolicModel, identifier: str) -> _Spec:
    import casadi as ca

    s = _new_spec("plant", identifier, model.description)
    names = [v.name for v in (*model.states, *model.inputs, *model.parameters, *model.outputs)]
    names += [start_parameter_name(v.name) for v in model.states]
    for reserved in ("time", "h_max", "step_tol"):
        if reserved in names:
            raise ValueError(f"{model.name}: variable name {reserved!r} is reserved")
    if len(set(names)) != len(names):
        raise ValueError(f"{model.name}: variable names are not unique")
    m = s.macros
    nx, nu, np_, ny = (len(model.states), len(model.inputs), len(model.parameters),
                       len(model.outputs))
    m.update(NX=nx, NU=nu, NP=np_, NY=ny)
    _constant(s, "n_states", "Number of continuous states", nx)
    vp = [s.add(_V(v.name, v.unit, v.description, "parameter", "tunable", "exact",
                   float(v.start), v.min, v.max)) for v in model.parameters]
    tol = float(model.meta.get("step_tol", 1e-6))
    m["VR_H_MAX"] = _param(s, "h_max", "s", "Largest internal step of the co-simulation "
                           "integrator", model.default_step, 1e-9, 10.0)
    m["VR_STEP_TOL"] = _param(s, "step_tol", "1", "Largest accepted residual of an implicit "
                              "step (then the step is halved, up to 4 times)", tol, 0.0, 1e10)
    # initial states as parameters (importers and SSP tools set parameters, not locals):
    # the FMU copies them into the states when it initialises (fmus/models/plant/model.c)
    vxs = [_param(s, start_parameter_name(v.name), v.unit, f"Initial value of {v.name} "
                  f"[{v.unit}] ({v.description})", v.start, v.min, v.max, tunable=False)
           for v in model.states]
    vu = [s.add(_V(v.name, v.unit, v.description, "input", "continuous", None,
                   float(v.start), v.min, v.max)) for v in model.inputs]
    vy = [s.add(_V(v.name, v.unit, v.description, "output", "continuous", "calculated",
                   None, v.min, v.max)) for v in model.outputs]
    vx = [s.add(_V(v.name, v.unit, f"{v.description} [{v.unit}] (continuous state; initial "
                   f"value {start_parameter_name(v.name)})", "local", "continuous",
                   "calculated", None, v.min, v.max)) for v in model.states]
    vdx = [s.add(_V(f"der({v.name})", _der_unit(v.unit), f"Derivative of {v.name} "
                    f"[{_der_unit(v.unit)}]", "local", "continuous", "calculated",
                    derivative=vx[i]))
           for i, v in enumerate(model.states)]
    m.update(VR_P0=vp[0] if vp else m["VR_H_MAX"], VR_U0=vu[0] if vu else 0,
             VR_Y0=vy[0] if vy else 0, VR_X0=vx[0] if vx else 0, VR_DX0=vdx[0] if vdx else 0,
             VR_XS0=vxs[0] if vxs else 0)
    if vp and vp[-1] + 1 != m["VR_H_MAX"]:
        raise AssertionError("parameter block is not contiguous")
    s.states = list(zip(vx, vdx))

    def deps(fun, out_index: int, rows: list[int], with_params: bool = False
             ) -> dict[int, list[int]]:
        # exact structural dependencies: CasADi's Jacobian sparsity w.r.t.
        # the states (input 0), inputs (1) and, at initialisation, parameters (2)
        blocks = [(fun.jac_sparsity(out_index, 0), vx), (fun.jac_sparsity(out_index, 1), vu)]
        if with_params:
            blocks.append((fun.jac_sparsity(out_index, 2), vp))
        res = {}
        for i, vr in enumerate(rows):
            res[vr] = sorted(known[j] for sp, known in blocks for j in range(len(known))
                             if sp.has_nz(i, j))
        return res

    for vr, d in deps(model.output, 0, vy).items():
        s.output_deps[vr] = (d, "dependent")
    s.derivative_deps = deps(model.ode, 0, vdx)
    # at initialisation the states are unknowns calculated from their start
    # parameters: each depends on its own, and the other unknowns through them
    start_of = dict(zip(vx, vxs))
    init = {**deps(model.output, 0, vy, True), **deps(model.ode, 0, vdx, True)}
    s.initial_deps = {vr: sorted({start_of.get(k, k) for k in d}) for vr, d in init.items()}
    s.initial_deps.update({x: [start_of[x]] for x in vx})

    # generate C from the CasADi functions, prefixed with the model identifier
    funs = {}
    for key, fun in (("ode", model.ode), ("output", model.output), ("step", model.step)):
        syms = [ca.MX.sym(fun.name_in(i), fun.sparsity_in(i)) for i in range(fun.n_in())]
        funs[key] = ca.Function(f"{identifier}_{key}", syms, fun.call(syms),
                                [f"i{i}" for i in range(fun.n_in())],
                                [f"o{i}" for i in range(fun.n_out())])
    for key in ("ode", "output", "step"):
        m[f"PLANT_{key.upper()}"] = f"{identifier}_{key}"     # type: ignore[assignment]
    m["PLANT_SZ_ARG"] = max(f.sz_arg() for f in funs.values())
    m["PLANT_SZ_RES"] = max(f.sz_res() for f in funs.values())
    m["PLANT_SZ_IW"] = max(f.sz_iw() for f in funs.values())
    m["PLANT_SZ_W"] = max(f.sz_w() for f in funs.values())
    s.key_material = b"".join(f.serialize().encode() for f in funs.values())
    s._casadi_funs = funs                                     # type: ignore[attr-defined]
    s.extra_c = ("plant_casadi.c",)
    s.step_size = model.default_step
    return s


SPLIT_MIN_INSTRUCTIONS = 5000
"""A function the plant's step or ODE calls with at least this many operations is
compiled in a file of its own, in parallel with the rest (:func:`_generate_casadi`)."""


def _large_callees(funs) -> list:
    """SX functions the MX functions ``funs`` call (recursively), of at least
    :data:`SPLIT_MIN_INSTRUCTIONS` operations, each once."""
    import casadi as ca

    seen: dict = {}

    def walk(f) -> None:
        if not f.is_a("MXFunction"):
            return
        for k in range(f.n_instructions()):
            if f.instruction_id(k) == ca.OP_CALL:
                g = f.instruction_MX(k).which_function()
                if g.name() not in seen:
                    seen[g.name()] = g
                    walk(g)

    for f in funs:
        walk(f)
    return [g for g in seen.values()
            if g.is_a("SXFunction") and g.n_instructions() >= SPLIT_MIN_INSTRUCTIONS]


def _own_file(g, symbol: str):
    """``g`` re-traced under the name ``symbol`` (the same operations), or None if it differs."""
    import casadi as ca

    ins = [ca.SX.sym(g.name_in(i), g.sparsity_in(i)) for i in range(g.n_in())]
    h = ca.Function(symbol, ins, g.call(ins), g.name_in(), g.name_out())
    same = (h.n_instructions() == g.n_instructions() and h.sz_w() <= g.sz_w()
            and h.sz_iw() <= g.sz_iw() and h.sz_arg() <= g.sz_arg() and h.sz_res() <= g.sz_res())
    return h if same else None


def _generate_casadi(spec: _Spec, workdir: Path) -> None:
    """The plant's C: ``plant_casadi.c``, and its large callees in files of their own.

    gcc spends most of its time on the few long straight-line functions (the
    inverse dynamics, the mass matrix); each goes to ``plant_casadi_<k>.c``
    (:func:`softpcc.csource.forward_function`), so that :func:`compile_sources`
    compiles them at the same time.
    """
    funs = getattr(spec, "_casadi_funs", None)
    if not funs:
        return
    from softpcc.csource import forward_function
    from softpcc.native import generate_c

    sources = generate_c(funs.values(), "plant_casadi",
                         {"with_header": True, "prefix": f"{spec.identifier}_casadi_"})
    main, extra = sources["plant_casadi.c"], []
    for k, g in enumerate(_large_callees(funs.values()), 1):
        symbol = f"{spec.identifier}_part{k}_{g.name()}"
        h = _own_file(g, symbol)
        new = forward_function(main, g.name(), symbol) if h is not None else None
        if new is None:
            continue
        name = f"plant_casadi_{k}"
        sources[name + ".c"] = generate_c([h], name, {"with_header": False,
                                                       "prefix": f"{spec.identifier}_casadi{k}_"})[name + ".c"]
        main = new
        extra.append(name + ".c")
    sources["plant_casadi.c"] = main
    spec.extra_sources.update(sources)
    spec.extra_c = ("plant_casadi.c", *extra)


def _der_unit(unit: str) -> str:
    if unit in ("", "1"):
        return "1/s"
    m = re.fullmatch(r"(.*)/s(\d*)", unit)
    if m:
        return f"{m.group(1)}/s{int(m.group(2) or 1) + 1}"
    return f"{unit}/s"


# --------------------------------------------------------------------------
# units
# --------------------------------------------------------------------------

_BASE = ("kg", "m", "s", "A", "K", "mol", "cd", "rad")
_UNITS: dict[str, tuple[dict[str, int], float]] = {
    "m": ({"m": 1}, 1.0), "kg": ({"kg": 1}, 1.0), "s": ({"s": 1}, 1.0),
    "A": ({"A": 1}, 1.0), "K": ({"K": 1}, 1.0), "mol": ({"mol": 1}, 1.0),
    "cd": ({"cd": 1}, 1.0), "rad": ({"rad": 1}, 1.0),
    "g": ({"kg": 1}, 1e-3), "mm": ({"m": 1}, 1e-3), "deg": ({"rad": 1}, math.pi / 180),
    "N": ({"kg": 1, "m": 1, "s": -2}, 1.0), "Pa": ({"kg": 1, "m": -1, "s": -2}, 1.0),
    "kPa": ({"kg": 1, "m": -1, "s": -2}, 1e3), "J": ({"kg": 1, "m": 2, "s": -2}, 1.0),
    "W": ({"kg": 1, "m": 2, "s": -3}, 1.0), "Hz": ({"s": -1}, 1.0), "1": ({}, 1.0),
}


def _parse_unit(unit: str) -> tuple[dict[str, int], float]:
    """Base-unit exponents and factor of a unit string.

    Grammar (Modelica/FMI style): factors joined by ``.`` or ``*``, ``/``
    divides by the next factor, a factor is a unit name with an optional
    integer exponent (``m2``, ``s^-1``), ``1`` or a parenthesised
    expression: ``"m/s2"``, ``"J.m2.s"``, ``"1/(m.s)"``.
    """
    tokens = re.findall(r"[A-Za-z]+\^?-?\d*|\d+|[./*()]|\S", unit.replace(" ", ""))
    pos = 0

    def factor() -> tuple[dict[str, int], float]:
        nonlocal pos
        if pos >= len(tokens):
            raise ValueError(f"unknown unit {unit!r} (unexpected end)")
        tok = tokens[pos]
        pos += 1
        if tok == "(":
            res = expr()
            if pos >= len(tokens) or tokens[pos] != ")":
                raise ValueError(f"unknown unit {unit!r} (missing ')')")
            pos += 1
            return res
        if tok == "1":
            return {}, 1.0
        mt = re.fullmatch(r"([A-Za-z]+)\^?(-?\d+)?", tok)
        if not mt or mt.group(1) not in _UNITS:
            raise ValueError(f"unknown unit {unit!r} (token {tok!r})")
        base, f = _UNITS[mt.group(1)]
        e = int(mt.group(2) or 1)
        return {b: be * e for b, be in base.items()}, f ** e

    def expr() -> tuple[dict[str, int], float]:
        nonlocal pos
        exps, fac = factor()
        exps = dict(exps)
        while pos < len(tokens) and tokens[pos] in "./*":
            op = tokens[pos]
            pos += 1
            e2, f2 = factor()
            sign = -1 if op == "/" else 1
            for b, be in e2.items():
                exps[b] = exps.get(b, 0) + sign * be
            fac *= f2 ** sign
        return exps, fac

    if unit in ("", "1"):
        return {}, 1.0
    exps, fac = expr()
    if pos != len(tokens):
        raise ValueError(f"unknown unit {unit!r} (trailing {tokens[pos]!r})")
    return {b: e for b, e in exps.items() if e}, fac


def _unit_definitions(units: Iterable[str]) -> str:
    lines = ["  <UnitDefinitions>"]
    for u in sorted(set(units)):
        exps, factor = _parse_unit(u)
        attrs = "".join(f' {b}="{exps[b]}"' for b in _BASE if b in exps)
        if factor != 1.0:
            attrs += f' factor="{factor!r}"'
        lines.append(f"    <Unit name={quoteattr(u)}>")
        lines.append(f"      <BaseUnit{attrs}/>")
        lines.append("    </Unit>")
    lines.append("  </UnitDefinitions>")
    return "\n".join(lines)


# --------------------------------------------------------------------------
# modelDescription.xml, config.h, buildDescription.xml
# --------------------------------------------------------------------------

def _num(x: float) -> str:
    return repr(float(x))


def _guid(spec: _Spec, fmi_version: int) -> str:
    h = hashlib.sha256()
    h.update(f"{spec.identifier}|{fmi_version}|".encode())
    for v in spec.variables:
        h.update(repr((v.name, v.unit, v.causality, v.variability, v.initial, v.start,
                       v.min, v.max)).encode())
    h.update(spec.key_material)
    return "{" + str(uuid.UUID(bytes=h.digest()[:16])) + "}"


def _index(vr: int) -> int:
    """FMI 2 index (1-based position in ModelVariables) of the variable with reference ``vr``.

    FMI 2 FMUs list no ``time`` variable: the standard (section 2.2.7) makes an
    independent variable ``time`` [s] implicit when none is given, and FMI
    Library logs "Start attribute is required for this causality, variability
    and initial combination" for an explicit one (it forbids nothing else).
    ``time`` is value reference 0 (:func:`_new_spec`), so the index of every
    other variable equals its value reference.
    """
    if vr < 1:
        raise ValueError("time (value reference 0) has no index in an FMI 2 description")
    return vr


def _source_files(spec: _Spec, fmi_version: int) -> list[str]:
    return [f"fmi{fmi_version}Functions.c", *_COMMON_SOURCES, "model.c", *spec.extra_c]


def _model_description(spec: _Spec, fmi_version: int) -> str:
    guid = _guid(spec, fmi_version)
    ident = spec.identifier
    units = {v.unit for v in spec.variables if v.unit}
    out = ['<?xml version="1.0" encoding="UTF-8"?>']
    if fmi_version == 2:
        out.append(f'<fmiModelDescription fmiVersion="2.0" modelName={quoteattr(ident)} '
                   f'guid="{guid}" description={quoteattr(spec.description)} '
                   f'generationTool="{GENERATION_TOOL}" '
                   f'generationDateAndTime="{generation_date()}" '
                   f'variableNamingConvention="structured" numberOfEventIndicators="0">')
        files = "".join(f'\n      <File name="{f}"/>' for f in _source_files(spec, 2))
        common = ('canNotUseMemoryManagementFunctions="true" canGetAndSetFMUstate="false" '
                  'canSerializeFMUstate="false" providesDirectionalDerivative="false" '
                  'canBeInstantiatedOnlyOncePerProcess="false"')
        out.append(f'  <ModelExchange modelIdentifier="{ident}" '
                   f'completedIntegratorStepNotNeeded="true" {common}>\n'
                   f'    <SourceFiles>{files}\n    </SourceFiles>\n  </ModelExchange>')
        out.append(f'  <CoSimulation modelIdentifier="{ident}" '
                   f'canHandleVariableCommunicationStepSize="true" canInterpolateInputs="false" '
                   f'maxOutputDerivativeOrder="0" canRunAsynchronuously="false" {common}>\n'
                   f'    <SourceFiles>{files}\n    </SourceFiles>\n  </CoSimulation>')
    else:
        out.append(f'<fmiModelDescription fmiVersion="3.0" modelName={quoteattr(ident)} '
                   f'instantiationToken="{guid}" description={quoteattr(spec.description)} '
                   f'generationTool="{GENERATION_TOOL}" '
                   f'generationDateAndTime="{generation_date()}" '
                   f'variableNamingConvention="structured">')
        out.append(f'  <ModelExchange modelIdentifier="{ident}" '
                   f'needsCompletedIntegratorStep="false" canGetAndSetFMUState="false" '
                   f'canSerializeFMUState="false" providesDirectionalDerivatives="false"/>')
        out.append(f'  <CoSimulation modelIdentifier="{ident}" '
                   f'canHandleVariableCommunicationStepSize="true" hasEventMode="false" '
                   f'canGetAndSetFMUState="false" canSerializeFMUState="false" '
                   f'providesDirectionalDerivatives="false"/>')
    out.append(_unit_definitions(units))
    out.append('  <LogCategories>\n'
               '    <Category name="logEvents" description="Log events"/>\n'
               '    <Category name="logStatusError" description="Log error messages"/>\n'
               '  </LogCategories>')
    out.append(f'  <DefaultExperiment startTime="0" stopTime="{_num(spec.stop_time)}" '
               f'stepSize="{_num(spec.step_size)}"/>')
    out.append("  <ModelVariables>")
    for v in spec.variables:
        if fmi_version == 2 and v.causality == "independent":
            continue        # implicit in FMI 2 (see _index)
        attrs = (f'name={quoteattr(v.name)} valueReference="{v.vr}" '
                 f'description={quoteattr(v.description)} causality="{v.causality}" '
                 f'variability="{v.variability}"')
        if v.initial:
            attrs += f' initial="{v.initial}"'
        tattrs = ""
        if v.derivative is not None:
            # FMI 2: 1-based index of the state; FMI 3: its value reference
            tattrs += f' derivative="{_index(v.derivative) if fmi_version == 2 else v.derivative}"'
        if v.unit:
            tattrs += f' unit={quoteattr(v.unit)}'
        if v.min is not None:
            tattrs += f' min="{_num(v.min)}"'
        if v.max is not None:
            tattrs += f' max="{_num(v.max)}"'
        if v.start is not None and v.initial != "calculated":
            tattrs += f' start="{_num(v.start)}"'
        if fmi_version == 2:
            out.append(f"    <!-- index {_index(v.vr)} -->")
            out.append(f"    <ScalarVariable {attrs}>\n      <Real{tattrs}/>\n"
                       f"    </ScalarVariable>")
        else:
            out.append(f"    <Float64 {attrs}{tattrs}/>")
    out.append("  </ModelVariables>")
    out.append(_model_structure(spec, fmi_version))
    out.append("</fmiModelDescription>")
    return "\n".join(out) + "\n"


def _model_structure(spec: _Spec, fmi_version: int) -> str:
    ref = (lambda vr: _index(vr)) if fmi_version == 2 else (lambda vr: vr)

    def dep_attrs(known: Sequence[int], kind: str) -> str:
        s = f' dependencies="{" ".join(str(ref(k)) for k in known)}"'
        if known and kind:
            s += f' dependenciesKind="{" ".join([kind] * len(known))}"'
        return s

    def init_attrs(vr: int) -> str:
        # without the attribute an initial unknown depends on every known
        if vr not in spec.initial_deps:
            return ""
        return f' dependencies="{" ".join(str(ref(k)) for k in spec.initial_deps[vr])}"'

    outputs = [v for v in spec.variables if v.causality == "output"]
    derivs = [spec.variables[d] for _, d in spec.states]
    initial = sorted({v.vr for v in outputs if v.initial in ("calculated", "approx")}
                     | {v.vr for v in derivs}
                     | {x for x, _ in spec.states
                        if spec.variables[x].initial in ("calculated", "approx")})
    lines = ["  <ModelStructure>"]
    if fmi_version == 2:
        lines.append("    <Outputs>")
        for v in outputs:
            known, kind = spec.output_deps.get(v.vr, ([], ""))
            lines.append(f'      <Unknown index="{ref(v.vr)}"{dep_attrs(known, kind)}/>')
        lines.append("    </Outputs>")
        if derivs:
            lines.append("    <Derivatives>")
            for v in derivs:
                known = spec.derivative_deps.get(v.vr, [])
                lines.append(f'      <Unknown index="{ref(v.vr)}"'
                             f'{dep_attrs(known, "dependent")}/>')
            lines.append("    </Derivatives>")
        if initial:
            lines.append("    <InitialUnknowns>")
            for vr in initial:
                lines.append(f'      <Unknown index="{ref(vr)}"{init_attrs(vr)}/>')
            lines.append("    </InitialUnknowns>")
    else:
        for v in outputs:
            known, kind = spec.output_deps.get(v.vr, ([], ""))
            lines.append(f'    <Output valueReference="{v.vr}"{dep_attrs(known, kind)}/>')
        for v in derivs:
            known = spec.derivative_deps.get(v.vr, [])
            lines.append(f'    <ContinuousStateDerivative valueReference="{v.vr}"'
                         f'{dep_attrs(known, "dependent")}/>')
        for vr in initial:
            lines.append(f'    <InitialUnknown valueReference="{vr}"{init_attrs(vr)}/>')
    lines.append("  </ModelStructure>")
    return "\n".join(lines)


_CAUS_C = {"independent": "CAUS_INDEPENDENT", "parameter": "CAUS_PARAMETER",
           "calculatedParameter": "CAUS_CALCULATED_PARAMETER", "input": "CAUS_INPUT",
           "output": "CAUS_OUTPUT", "local": "CAUS_LOCAL"}
_VARI_C = {"constant": "VARI_CONSTANT", "fixed": "VARI_FIXED", "tunable": "VARI_TUNABLE",
           "discrete": "VARI_DISCRETE", "continuous": "VARI_CONTINUOUS"}


def _c_double(x: float | None, default: str) -> str:
    if x is None:
        return default
    if math.isinf(x):
        return "HUGE_VAL" if x > 0 else "-HUGE_VAL"
    return repr(float(x))


def _config_h(spec: _Spec, fmi_version: int) -> str:
    lines = [f"/* generated by {GENERATION_TOOL} for {spec.identifier} -- do not edit */",
             "#ifndef SOFTPCC_CONFIG_H", "#define SOFTPCC_CONFIG_H", "#include <math.h>", "",
             f"#define MODEL_IDENTIFIER {spec.identifier}",
             f'#define INSTANTIATION_TOKEN "{_guid(spec, fmi_version)}"',
             f"#define N_VARS {len(spec.variables)}",
             f"#define N_STATES {len(spec.states)}", ""]
    for k, v in spec.macros.items():
        lines.append(f"#define {k} {v}")
    lines.append("")
    nst = max(1, len(spec.states))
    sv = ", ".join(str(x) for x, _ in spec.states) or "0"
    dv = ", ".join(str(d) for _, d in spec.states) or "0"
    lines.append(f"static const unsigned STATE_VRS[{nst}] = {{{sv}}};")
    lines.append(f"static const unsigned DERIVATIVE_VRS[{nst}] = {{{dv}}};")
    lines.append("")
    lines.append("static const VarInfo VARS[N_VARS] = {")
    for v in spec.variables:
        settable = "true" if v.initial == "exact" else "false"
        lines.append(f'    {{"{v.name}", {_CAUS_C[v.causality]}, {_VARI_C[v.variability]}, '
                     f"{settable}, {_c_double(v.start, '0.0')}, {_c_double(v.min, '-HUGE_VAL')}, "
                     f"{_c_double(v.max, 'HUGE_VAL')}}},  /* vr {v.vr} */")
    lines.append("};")
    lines.append("")
    lines.append("#endif")
    return "\n".join(lines) + "\n"


def _build_description(spec: _Spec) -> str:
    files = "".join(f'\n      <SourceFile name="{f}"/>' for f in _source_files(spec, 3))
    return ('<?xml version="1.0" encoding="UTF-8"?>\n'
            '<fmiBuildDescription fmiVersion="3.0">\n'
            f'  <BuildConfiguration modelIdentifier="{spec.identifier}">\n'
            f'    <SourceFileSet language="C99">{files}\n'
            '      <IncludeDirectory name="."/>\n'
            '    </SourceFileSet>\n'
            '    <Library name="m"/>\n'
            '  </BuildConfiguration>\n'
            '</fmiBuildDescription>\n')


# --------------------------------------------------------------------------
# compile, package, cache
# --------------------------------------------------------------------------

def _gcc_version(cc: str = "gcc") -> str:
    try:
        return subprocess.run([cc, "--version"], capture_output=True, text=True,
                              check=True).stdout.splitlines()[0]
    except (OSError, subprocess.CalledProcessError) as e:  # pragma: no cover
        raise RuntimeError(f"{cc} is required to build FMUs") from e


def compile_sources(sources_dir: Path, identifier: str, c_files: Sequence[str],
                    output: Path, platform: str = "x86_64-linux") -> Path:
    """Compile an FMU's ``sources/`` into a shared library for one platform.

    Parameters
    ----------
    sources_dir : Path
        Directory holding every source and header of the FMU (flat).
    identifier : str
        Model identifier (used only for messages).
    c_files : sequence of str
        C files to compile, relative to ``sources_dir``.
    output : Path
        The shared library to write.
    platform : str
        A key of :data:`PLATFORMS` (its toolchain compiles).

    Returns
    -------
    Path
        ``output``.
    """
    from concurrent.futures import ThreadPoolExecutor

    plat = PLATFORMS[platform]
    output.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="softpcc_obj_") as objd:
        # one gcc per file, in parallel (the plant's large functions are files of
        # their own), the largest first; then one link
        objs = {c: str(Path(objd) / f"{i}_{Path(c).stem}.o") for i, c in enumerate(c_files)}
        order = sorted(c_files, key=lambda c: -(sources_dir / c).stat().st_size)
        cmds = [[plat.cc, *CFLAGS, *plat.flags, "-I", ".", "-c", c, "-o", objs[c]] for c in order]
        link = [plat.cc, *CFLAGS, *plat.flags, "-o", str(output.resolve()),
                *(objs[c] for c in c_files), "-lm"]
        with ThreadPoolExecutor(max(1, min(len(cmds), os.cpu_count() or 1))) as pool:
            procs = list(pool.map(lambda cmd: (cmd, subprocess.run(
                cmd, cwd=sources_dir, capture_output=True, text=True)), cmds))
        procs.append((link, subprocess.run(link, cwd=sources_dir, capture_output=True, text=True)
                      if all(p.returncode == 0 for _, p in procs) else None))
        for cmd, proc in procs:
            if proc is not None and proc.returncode != 0:
                raise RuntimeError(f"{plat.cc} failed for {identifier}:\n{' '.join(cmd)}\n"
                                   f"{proc.stderr}")
    return output


def _check_platforms(platforms: Sequence[str] | None, fmi_version: int) -> tuple[str, ...]:
    """The requested platforms, validated before anything is built.

    Raises SoftPCCError with one line for an unknown platform, one FMI 2
    cannot name, or a missing toolchain, so that no FMU is ever half-built.
    """
    from softpcc.errors import SoftPCCError

    plats = tuple(DEFAULT_PLATFORMS if platforms is None else platforms)
    if not plats:
        raise SoftPCCError("platforms: at least one platform is needed")
    for p in plats:
        if p not in PLATFORMS:
            raise SoftPCCError(f"platform {p!r} is not supported (choose from "
                               f"{', '.join(PLATFORMS)})")
        if fmi_version == 2 and PLATFORMS[p].folder2 is None:
            raise SoftPCCError(f"platform {p!r}: FMI 2.0 defines no binaries folder for it "
                               f"(build it as FMI 3)")
        if shutil.which(PLATFORMS[p].cc) is None:
            raise SoftPCCError(f"platform {p!r} needs the compiler {PLATFORMS[p].cc}, which is "
                               f"not installed (Debian: apt-get install "
                               f"{PLATFORMS[p].debian_package})")
    return tuple(dict.fromkeys(plats))


def _cache_dir() -> Path:
    # per checkout (<repo>/build/fmu_cache), never shared with another's
    from softpcc.native import cache_path

    return cache_path("fmu_cache")


def _read_tree(paths: Iterable[Path]) -> bytes:
    return b"".join(p.name.encode() + b"\0" + p.read_bytes() for p in paths)


def _layer_files(spec: _Spec, fmi_version: int) -> list[Path]:
    files = [_SRC / f"fmi{fmi_version}Functions.c"]
    files += [_SRC / f for f in (*_COMMON_SOURCES, *_COMMON_HEADERS)]
    files += [_SRC / f"fmi{fmi_version}" / h for h in _FMI_HEADERS[fmi_version]]
    files.append(_MODELS / spec.kind / "model.c")
    return files


def _cache_key(spec: _Spec, fmi_version: int,
               platforms: Sequence[str] = DEFAULT_PLATFORMS) -> str:
    """Everything an FMU is built from: its files, the C layer, the code that
    generates them (this module and what it imports, by source), the
    compilers of its platforms, their flags and CasADi (which writes the models' C)."""
    import casadi as ca

    from softpcc.native import compiler_id, source_fingerprint

    h = hashlib.sha256()
    h.update(f"{BUILDER_VERSION}|{fmi_version}|{compiler_id('gcc')}|{CFLAGS}|"
             f"{ca.__version__}|{source_fingerprint(__name__)}|".encode())
    if tuple(platforms) != DEFAULT_PLATFORMS:
        for p in platforms:
            h.update(f"{p}|{compiler_id(PLATFORMS[p].cc)}|{PLATFORMS[p].flags}|".encode())
    for name in sorted(spec.extra_sources):
        h.update(b"source\0" + name.encode() + b"\0" + spec.extra_sources[name].encode())
    h.update(_model_description(spec, fmi_version).encode())
    h.update(_config_h(spec, fmi_version).encode())
    h.update(_read_tree(_layer_files(spec, fmi_version)))
    h.update(spec.key_material)
    for name in sorted(spec.resources):
        h.update(b"resource\0" + name.encode() + b"\0" + spec.resources[name])
    return h.hexdigest()[:32]


def _write_zip(tree: Path, fmu: Path) -> None:
    entries = sorted(p for p in tree.rglob("*") if p.is_file())
    tmp = fmu.with_suffix(".fmu.tmp")
    with zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as z:
        for p in entries:
            info = zipfile.ZipInfo(p.relative_to(tree).as_posix(), date_time=_ZIP_DATE)
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = (0o755 if p.suffix in (".so", ".dll") else 0o644) << 16
            info.create_system = 3
            z.writestr(info, p.read_bytes())
    os.replace(tmp, fmu)


def _build(spec: _Spec, out_dir: Path | str, fmi_version: int, cache: bool = True,
           platforms: Sequence[str] | None = None) -> Path:
    if fmi_version not in (2, 3):
        raise ValueError(f"fmi_version must be 2 or 3, got {fmi_version!r}")
    plats = _check_platforms(platforms, fmi_version)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    fmu = out_dir / f"{spec.identifier}.fmu"
    key = _cache_key(spec, fmi_version, plats)
    cached = _cache_dir() / f"{spec.identifier}-{key}.fmu"
    if cache and cached.is_file():
        if not (fmu.is_file() and fmu.read_bytes() == cached.read_bytes()):
            shutil.copyfile(cached, fmu)
        return fmu
    with progress.step(f"building FMU {spec.identifier} (C code and gcc; cached for next time)"):
        _build_uncached(spec, fmu, fmi_version, plats)
    if cache:
        _cache_dir().mkdir(parents=True, exist_ok=True)
        tmpc = cached.with_suffix(f".{os.getpid()}.tmp")
        shutil.copyfile(fmu, tmpc)
        os.replace(tmpc, cached)
    return fmu


def _build_uncached(spec: _Spec, fmu: Path, fmi_version: int, plats: tuple) -> None:
    """Generate, compile and zip one FMU into ``fmu``."""
    with tempfile.TemporaryDirectory(prefix="softpcc_fmu_") as tmpd:
        tmp = Path(tmpd)
        gen = tmp / "gen"
        gen.mkdir()
        _generate_casadi(spec, gen)
        tree = tmp / "fmu"
        src = tree / "sources"
        src.mkdir(parents=True)
        for f in _layer_files(spec, fmi_version):
            shutil.copyfile(f, src / f.name)
        for name, text in spec.extra_sources.items():
            (src / name).write_text(text)
        (src / "config.h").write_text(_config_h(spec, fmi_version))
        if fmi_version == 3:
            (src / "buildDescription.xml").write_text(_build_description(spec))
        (tree / "modelDescription.xml").write_text(_model_description(spec, fmi_version))
        for name, data in spec.resources.items():
            (tree / "resources").mkdir(exist_ok=True)
            (tree / "resources" / name).write_bytes(data)
        for p in plats:       # every binary first: a failure leaves no FMU behind
            plat = PLATFORMS[p]
            folder = plat.folder2 if fmi_version == 2 else plat.folder3
            lib = tree / "binaries" / folder / f"{spec.identifier}{plat.suffix}"
            compile_sources(src, spec.identifier, _source_files(spec, fmi_version), lib, p)
        _write_zip(tree, fmu)


# --------------------------------------------------------------------------
# public API
# --------------------------------------------------------------------------

def build_plant_fmu(model: SymbolicModel, out_dir: Path | str, fmi_version: int = 2,
                    cache: bool = True, platforms: Sequence[str] | None = None) -> Path:
    """Build the plant FMU of a symbolic model.

    Parameters
    ----------
    model : SymbolicModel
        States, inputs, parameters and outputs (with units, descriptions,
        start values and ranges) and the CasADi functions ``ode``, ``output``
        and ``step``.  ``model.meta["step_tol"]`` (default 1e-6) is the default
        of the FMU parameter ``step_tol``; ``model.default_step`` [s] that of
        ``h_max``.
    out_dir : path-like
        Directory for the ``.fmu`` (created if needed).
    fmi_version : {2, 3}
        FMI version of the FMU.
    cache : bool
        Reuse a cached FMU built from identical inputs.
    platforms : sequence of str, optional
        Binary platforms, keys of :data:`PLATFORMS` (default
        :data:`DEFAULT_PLATFORMS`, native only).  A missing cross compiler
        raises :class:`~softpcc.errors.SoftPCCError` before anything is built.

    Returns
    -------
    Path
        ``out_dir/<model.name>_fmi<version>.fmu``; the model identifier is the
        file's stem.  Model exchange and co-simulation are both provided.
    """
    ident = _identifier(f"{model.name}_fmi{fmi_version}")
    return _build(_plant_spec(model, ident), out_dir, fmi_version, cache, platforms)


def build_component_fmu(kind: str, n_channels: int, out_dir: Path | str,
                        fmi_version: int = 2, cache: bool = True,
                        platforms: Sequence[str] | None = None) -> Path:
    """Build a regulator, IMU or camera FMU.

    Parameters
    ----------
    kind : {"regulator", "imu", "camera"}
        Variables are named as the plant's signals they carry (see
        ``fmus/VARIABLES.md``).  ``"regulator"``: ``n_channels`` pressure
        regulators (inputs ``seg<i>.p<j>_cmd``, outputs ``seg<i>.p<j>`` [Pa],
        channel k is bellow ``k % 3 + 1`` of segment ``k // 3 + 1``).
        ``"imu"``: one BNO055-like IMU (``n_channels`` must be 1; inputs
        ``tip.R11 .. tip.R33``, ``tip.wx|wy|wz``, outputs :data:`IMU_OUTPUTS`
        ``imu.roll|pitch|yaw`` [rad] and their ``*_rate``).  ``"camera"``:
        tracking of ``n_channels`` markers, the segment ends (inputs
        ``seg<i>.end.x|y|z``, outputs ``cam.seg<i>.end.x|y|z`` [m],
        ``cam.seg<i>.visible``).
    n_channels : int
        Number of channels (regulator) or markers (camera), >= 1.
    out_dir : path-like
        Directory for the ``.fmu``.
    fmi_version : {2, 3}
        FMI version of the FMU.
    cache : bool
        Reuse a cached FMU built from identical inputs.
    platforms : sequence of str, optional
        Binary platforms, as for :func:`build_plant_fmu`.

    Returns
    -------
    Path
        ``out_dir/<kind><n>_fmi<version>.fmu`` (IMU: ``imu_fmi<version>.fmu``).
    """
    if kind not in COMPONENT_KINDS:
        raise ValueError(f"kind must be one of {COMPONENT_KINDS}, got {kind!r}")
    n = int(n_channels)
    if n < 1 or n != n_channels:
        raise ValueError(f"n_channels must be a positive integer, got {n_channels!r}")
    if kind == "regulator":
        spec = _regulator_spec(n, f"regulator{n}_fmi{fmi_version}")
    elif kind == "imu":
        if n != 1:
            raise ValueError("an IMU FMU has exactly one channel (use one FMU per IMU)")
        spec = _imu_spec(f"imu_fmi{fmi_version}")
    else:
        spec = _camera_spec(n, f"camera{n}_fmi{fmi_version}")
    return _build(spec, out_dir, fmi_version, cache, platforms)


def build_all(robots: Sequence, out_dir: Path | str,
              fmi_versions: Sequence[int] = (2, 3),
              platforms: Sequence[str] | None = None) -> list[Path]:
    """Build every FMU the given robots need.

    For each robot: its plant (``softpcc.model.dynamics.plant_model(robot)``), a
    regulator with one channel per bellow (3 per segment) and a camera with
    one marker per segment tip; plus one IMU.  Each in every FMI version of
    ``fmi_versions``; FMUs shared by several robots are built once.

    Parameters
    ----------
    robots : sequence of softpcc.model.robot.Robot
        The robots.
    out_dir : path-like
        Directory for the ``.fmu`` files.
    fmi_versions : sequence of {2, 3}
        FMI versions to build.
    platforms : sequence of str, optional
        Binary platforms of every FMU (see :func:`build_plant_fmu`).  FMI 2
        FMUs get those FMI 2 can name (``aarch64-linux`` only goes into FMI 3);
        every toolchain is checked before the first FMU is built.

    Returns
    -------
    list of Path
        The FMUs, in build order, without duplicates.
    """
    per_version = {}
    for v in fmi_versions:
        plats = None if platforms is None else tuple(
            p for p in platforms if v == 3 or PLATFORMS.get(p, PLATFORMS["x86_64-linux"]).folder2)
        # nothing FMI 2 can name: let the check say so for the platforms asked for
        per_version[v] = _check_platforms(plats or platforms, v)

    paths: list[Path] = []
    for v in fmi_versions:
        for robot in robots:
            paths.append(build_plant_fmu(dyn.plant_model(robot), out_dir, v,
                                         platforms=per_version[v]))
            paths.append(build_component_fmu("regulator", 3 * robot.n_segments, out_dir, v,
                                             platforms=per_version[v]))
            paths.append(build_component_fmu("camera", robot.n_segments, out_dir, v,
                                             platforms=per_version[v]))
        paths.append(build_component_fmu("imu", 1, out_dir, v, platforms=per_version[v]))
    seen: set[Path] = set()
    return [p for p in paths if not (p in seen or seen.add(p))]
