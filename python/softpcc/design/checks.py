"""What can be known about a scenario before running it (``softpcc check``).

:func:`check_scenario` returns the problems of a valid scenario (the reader,
:func:`softpcc.scenario.load_scenario`, has already rejected what breaks the
schema), each one line:

* physically implausible magnitudes -- segment lengths, sensor noise,
  rates, delays, tip speeds -- with a hint about ``[units]`` where the
  number would be plausible in the other unit (``L0 = 64.4`` without
  ``[units]`` is a 64 m segment);
* reachability of the whole trajectory by the IK (an error for a closed
  loop, which ``softpcc run`` refuses; a warning for an IK-only scenario,
  whose unreachable points ``softpcc ik`` reports);
* the pressures the feedforward needs (closed loop) against the regulators'
  ``[p_min, p_max]`` (an error when more than 1 % of the run saturates:
  ``softpcc run`` refuses it);
* the static stability of the robot's straight pose
  (:func:`softpcc.model.stability.static_stability`);
* an external plant FMU's interface (``[plant] fmu``:
  :func:`softpcc.loop.wiring.check_plant_interface`).

Errors make a run meaningless (or impossible); warnings are worth a look.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["Problem", "check_scenario", "stability_summary", "PLAUSIBLE"]

PLAUSIBLE = {
    "L0": (2e-3, 2.0),                # m: a soft segment, 2 mm .. 2 m
    "camera_noise_rel": 0.05,         # camera noise / robot length, error above
    "camera_noise_warn_rel": 0.01,    # ... warning above
    "imu_noise": (math.radians(5.0), math.radians(45.0)),  # rad: warning, error above
    "rate_hz": (10.0, 1e5),           # controller: warning outside
    "delay": 1.0,                     # s: regulator delay, camera latency: warning above
    "tip_speed": 10.0,                # m/s: warning above
}
"""Bounds of what a soft pneumatic robot's scenario plausibly says (SI)."""


@dataclass(frozen=True)
class Problem:
    """One problem of a scenario.

    Attributes
    ----------
    severity : {"error", "warning"}
    key : str
        Where: ``"[robot] L0"``, ``"[trajectory]"`` …
    message : str
        One line: the value, what is wrong and what to change.
    """

    severity: str
    key: str
    message: str

    def line(self, file: str) -> str:
        """``file: error: [robot] L0 ...: message`` (one line)."""
        return f"{file}: {self.severity}: {self.key}: {self.message}"


def _length_hint(sc, si_value: float, lo: float, hi: float) -> str:
    u = sc.units.length
    raw = si_value / sc.units.length_scale
    if u == "m" and lo <= raw * 1e-3 <= hi:
        return ' -- lengths are in m without [units]; did you mean mm? (add [units] length = "mm")'
    if u == "mm" and lo <= raw <= hi:
        return " -- [units] length = \"mm\"; did you mean m? (remove [units] length)"
    return ""


def _angle_hint(sc, si_value: float, hi: float) -> str:
    if sc.units.angle == "rad" and math.radians(si_value) <= hi:
        return ' -- angles are in rad without [units]; did you mean deg? (add [units] angle = "deg")'
    return ""


def _magnitudes(sc) -> list[Problem]:
    out = []
    robot = sc.robot()
    lo, hi = PLAUSIBLE["L0"]
    for i, s in enumerate(robot.segments, 1):
        if not lo <= s.L0 <= hi:
            out.append(Problem("error", "[robot] L0",
                               f"segment {i} is {s.L0:.4g} m long, implausible for a soft segment "
                               f"(expected {lo * 1e3:g} mm .. {hi:g} m){_length_hint(sc, s.L0, lo, hi)}"))
    length = robot.total_length
    cam, imu = sc.sensors.camera, sc.sensors.imu
    if sc.closed_loop:
        rel = cam.noise_std / length
        if rel > PLAUSIBLE["camera_noise_warn_rel"]:
            sev = "error" if rel > PLAUSIBLE["camera_noise_rel"] else "warning"
            hint = _length_hint(sc, cam.noise_std, 0.0, PLAUSIBLE["camera_noise_warn_rel"] * length)
            out.append(Problem(sev, "[sensors.camera] noise_std",
                               f"{cam.noise_std * 1e3:.4g} mm is {100 * rel:.3g} % of the robot's "
                               f"length {length * 1e3:.4g} mm (a marker camera resolves well below "
                               f"{100 * PLAUSIBLE['camera_noise_warn_rel']:g} %){hint}"))
        warn, err = PLAUSIBLE["imu_noise"]
        if imu.noise_std > warn:
            out.append(Problem("error" if imu.noise_std > err else "warning", "[sensors.imu] noise_std",
                               f"{math.degrees(imu.noise_std):.4g} deg is implausible for an IMU "
                               f"(expected < {math.degrees(warn):g} deg){_angle_hint(sc, imu.noise_std, warn)}"))
        out += _rates(sc)
    return out


def _rates(sc) -> list[Problem]:
    out = []
    r = sc.controller.rate_hz
    lo, hi = PLAUSIBLE["rate_hz"]
    if not lo <= r <= hi:
        out.append(Problem("warning", "[controller] rate_hz",
                           f"{r:g} Hz is outside the {lo:g} Hz .. {hi:g} Hz of a robot's control loop"))
    for key, rate in (("[sensors.imu] rate_hz", sc.sensors.imu.rate_hz),
                      ("[sensors.camera] rate_hz", sc.sensors.camera.rate_hz)):
        if rate > r:
            out.append(Problem("warning", key, f"{rate:g} Hz samples faster than the "
                                               f"{r:g} Hz loop reads it (samples are lost)"))
    dmax = PLAUSIBLE["delay"]
    for key, v in (("[regulator] delay", sc.regulator.delay),
                   ("[sensors.camera] latency", sc.sensors.camera.latency)):
        if v > dmax:
            out.append(Problem("warning", key, f"{v:g} s is implausibly long (expected < {dmax:g} s)"))
    if sc.regulator.delay > 0.5 * sc.duration:
        out.append(Problem("warning", "[regulator] delay",
                           f"{sc.regulator.delay:g} s is more than half the run ({sc.duration:g} s)"))
    return out


def _tip_speed(sc, ref) -> list[Problem]:
    """The desired trajectory's speed, as the scenario gives it (not the reference's lead-in,
    which ends where the IK reached: a jump from there to an unreachable target is not a
    speed of the trajectory -- the reach check reports it)."""
    P = np.asarray(sc.targets_at(ref.t), float)
    v = np.linalg.norm(np.diff(P, axis=0), axis=1) / (ref.t[1] - ref.t[0])
    vmax = PLAUSIBLE["tip_speed"]
    if v.max() > vmax:
        k = int(np.argmax(v))
        return [Problem("warning", "[trajectory]",
                        f"the desired tip moves at up to {v.max():.3g} m/s (t = {ref.t[k]:.4g} s), "
                        f"implausible for a soft robot (expected < {vmax:g} m/s); check "
                        f"time_scale and the length unit")]
    return []


def _reach(where: str, t, err, bad, n, severity: str = "error") -> list[Problem]:
    if len(bad) == 0:
        return []
    return [Problem(severity, "[trajectory]",
                    f"{len(bad)} of {n} {where} points are out of the robot's reach (first at "
                    f"t = {t[bad[0]]:.4g}, IK residual up to {1e3 * float(np.max(err)):.4g} mm)")]


def _pressures(sc, ref, cfg) -> list[Problem]:
    """The feedforward against the regulators' range: an error beyond 1 % of the run (``run`` refuses it)."""
    from softpcc.loop.scenario_run import SATURATION_LIMIT, feedforward_saturation

    sat = feedforward_saturation(sc, ref, cfg)
    if sat is None:
        return []
    sev = "error" if sat["share"] > SATURATION_LIMIT else "warning"
    return [Problem(sev, f"[robot] {sat['label']}", sat["message"])]


def _stability(sc) -> list[Problem]:
    from softpcc.model.stability import static_stability

    robot = sc.robot()
    if robot.gravity == 0 or robot.base != "up":  # hanging is stable; horizontal is not straight
        return []
    st = static_stability(robot)
    if st.stable:
        return []
    i = st.weakest
    return [Problem("error" if sc.closed_loop else "warning", "[robot] a4",
                    f"the upright robot is statically unstable when straight (segment {i + 1}'s "
                    f"bending stiffness is {st.ratio[i]:.3g}x softened by the weight above it); "
                    f'raise its a4 (and a5) {st.required_factor[i]:.3g}x or use [robot] '
                    f'calibration = "chain"')]


def stability_summary(sc) -> str:
    """One phrase on the static stability of the scenario's robot, for ``softpcc check``'s ok line."""
    from softpcc.model.stability import static_stability

    robot = sc.robot()
    if robot.base == "down":
        return "hanging: stable under gravity"
    if robot.gravity == 0 or robot.base != "up":
        return "statically stable (no gravity along the chain)" if robot.gravity == 0 else \
            "horizontal: sags under gravity (stability not assessed)"
    st = static_stability(robot)
    if not st.stable:
        return "statically UNSTABLE when straight"
    return (f"statically stable upright (gravity leaves {100 * st.reserve:.0f} % of the "
            f"bending stiffness in the weakest mode)")


def check_scenario(sc) -> list[Problem]:
    """The problems of a scenario that can be known before running it.

    Parameters
    ----------
    sc : softpcc.scenario.Scenario

    Returns
    -------
    list of Problem
        Errors first; empty when nothing was found.
    """
    problems = _magnitudes(sc) + _stability(sc) + _external_plant(sc)
    if not any(p.severity == "error" and p.key == "[robot] L0" for p in problems):
        problems += _trajectory(sc)
    return sorted(problems, key=lambda p: p.severity != "error")


def _external_plant(sc) -> list[Problem]:
    """``[plant] fmu``: the signals the loop connects, by name, causality and unit."""
    if sc.plant.fmu is None:
        return []
    from softpcc.errors import SoftPCCError
    from softpcc.loop.config import loop_config
    from softpcc.loop.wiring import check_plant_interface

    try:
        check_plant_interface(sc.robot(), loop_config(sc))
    except SoftPCCError as exc:
        return [Problem("error", "[plant] fmu", str(exc))]
    return []


def _trajectory(sc) -> list[Problem]:
    """Reachability (and, closed loop, tip speed and feedforward pressures)."""
    if not sc.closed_loop:
        from softpcc import ik

        t, P = sc.targets()
        res = ik.solve_trajectory(sc.robot(), P, ik.IKOptions(**sc.ik_kwargs()))
        # 'softpcc ik' reports unreachable targets (nearest pose) rather than failing: a warning
        return _reach("target", t, res.err, res.unreachable, len(t), "warning")
    from softpcc.loop.config import loop_config
    from softpcc.loop.scenario_run import scenario_reference

    cfg = loop_config(sc)
    ref = scenario_reference(sc, cfg)
    out = _reach("reference", ref.t, ref.ik.err, ref.ik.unreachable, len(ref.t))
    out += _tip_speed(sc, ref)
    if not out or all(p.severity == "warning" for p in out):
        out += _pressures(sc, ref, cfg)
    return out
