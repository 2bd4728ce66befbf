"""Validation of the PCC and sections plants against PyElastica, a Cosserat-rod simulator.

``softpcc bench elastica`` (or ``python -m softpcc.bench.elastica``) sets up
the same rod in softpcc and in PyElastica (REFERENCE §10) and compares:

``cantilever``
    a horizontal cantilever under its own weight (static tip position);
``tip_load``
    a hanging segment under its own weight and a lateral tip force equal to
    half its weight (static tip position);
``end_moment``
    a pure end moment, no gravity (PCC is exact here: constant curvature);
``frequency``
    the first natural frequency of small oscillations of the hanging segment.

The rod (:func:`rod_parameters`): the default segment's length and mass per
length; bending and axial stiffness the small-strain limit of its law,
``EI = k_b(0) L0``, ``EA = k_e(0) / L0``; shear stiffness ``100 EA``; a disc
cross-section of the segment's radius (density ``mu / (pi r^2)``, so the
rotational inertia per length is the model's ``mu r^2 / 4``).  softpcc's side
is a planar one-segment robot whose law is that same linear one (``a2 = a5 =
0``, :func:`validation_robot`), so both simulators model the same rod.

The remaining modelling difference, stated: PyElastica divides the internal
force by the dilatation ``e`` and the bending couple by ``e^3``; softpcc's law
has no such coupling.  Here the strain stays below 1.3 %, so the difference
is of that order relative to the deflection.  PyElastica's statics are its
dynamics damped to rest (``AnalyticalLinearDamper``); its tip errors converge
to first order in element length, so its answer is the Richardson
extrapolation ``2 X(2 n_e) - X(n_e)`` over two resolutions.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, replace

import casadi as ca
import numpy as np

from softpcc.errors import SoftPCCError
from softpcc.model import dynamics as dy
from softpcc.model.robot import GRAVITY, Robot, make_robot
from softpcc.model.sections import sections_dynamics

CASES = ("cantilever", "tip_load", "end_moment", "frequency")
SECTIONS = (1, 2, 5, 10)
"""Sections per segment compared (1 = the PCC plant)."""


@dataclass(frozen=True)
class Rod:
    """The Cosserat rod equivalent to one segment (REFERENCE §10), SI units."""

    L0: float
    mu: float
    """mass per rest length [kg/m]"""
    EI: float
    """bending stiffness [N m^2]"""
    EA: float
    """axial stiffness [N]"""
    GA: float
    """shear stiffness [N]"""
    radius: float
    density: float
    gravity: float = GRAVITY


def rod_parameters(robot: Robot | None = None) -> Rod:
    """The rod of the robot's first segment (default: the default segment)."""
    seg = (robot or make_robot(1)).segments[0]
    mu = seg.mass / seg.L0
    EA = seg.k_e(0.0) / seg.L0
    return Rod(L0=seg.L0, mu=mu, EI=seg.k_b(0.0) * seg.L0, EA=EA, GA=100.0 * EA,
               radius=seg.radius, density=mu / (math.pi * seg.radius ** 2))


def validation_robot(base: str, gravity: float = GRAVITY) -> Robot:
    """A planar one-segment robot with the linear (small-strain) law of the default segment."""
    seg = make_robot(1).segments[0]
    lin = replace(seg, a1=seg.k_e(0.0), a2=0.0, a4=seg.k_b(0.0), a5=0.0,
                  damping_strain=0.0, damping_curvature=0.0)
    return Robot((lin,), planar=True, base=base, gravity=gravity)


def _case_setup(case: str, rod: Rod) -> dict:
    """Base, gravity, tip force and end moment (world frame) of a case."""
    w = rod.mu * rod.L0 * rod.gravity  # the segment's weight [N]
    if case == "cantilever":
        return dict(base="horizontal", gravity=rod.gravity, force=np.zeros(3), moment=np.zeros(3))
    if case in ("tip_load", "frequency"):
        force = np.array([0.5 * w, 0.0, 0.0]) if case == "tip_load" else np.zeros(3)
        return dict(base="down", gravity=rod.gravity, force=force, moment=np.zeros(3))
    if case == "end_moment":
        # one radian of bending: M = EI theta / L0, about +Y (bends +Z towards +X)
        return dict(base="up", gravity=0.0, force=np.zeros(3),
                    moment=np.array([0.0, rod.EI / rod.L0, 0.0]))
    raise SoftPCCError(f"case {case!r} unknown; allowed: {', '.join(CASES)}")


# ---------------------------------------------------------------------------
# softpcc side
# ---------------------------------------------------------------------------
def _load_residual(d: dy.Dynamics) -> ca.Function:
    """``F(q, p, force, moment, lam) = G + K - lam Q_ext`` and its Jacobian, Q_ext of tip loads.

    The generalised force of a world tip force ``f`` and moment ``m`` is
    ``Jp^T f + Jw^T m``, ``Jw`` the world angular-velocity Jacobian of the tip
    frame (column ``j`` = vee(dR/dq_j R^T)).
    """
    S = d.sym
    p_tip, R_tip = S.ends[-1]
    JR = ca.jacobian(ca.vec(R_tip), S.q)
    cols = []
    for j in range(d.n):
        W = ca.reshape(JR[:, j], 3, 3) @ R_tip.T
        cols.append(ca.vertcat(W[2, 1], W[0, 2], W[1, 0]))
    f, m, lam = ca.SX.sym("f", 3), ca.SX.sym("m", 3), ca.SX.sym("lam")
    Q = ca.jacobian(p_tip, S.q).T @ f + ca.horzcat(*cols).T @ m
    F = S.G + S.K - lam * Q
    return ca.Function("F", [S.q, S.p, f, m, lam], [F, ca.jacobian(F, S.q)])


def model_statics(robot: Robot, sections: int, force, moment, steps: int = 20) -> np.ndarray:
    """Static coordinates of a robot under gravity and tip loads (Newton, load continuation)."""
    d = sections_dynamics(robot, sections)
    Fj = _load_residual(d)
    p = d.p0.copy()
    g_idx = dy.param_index(robot, "gravity")
    q = np.zeros(d.n)
    for lam in np.linspace(1.0 / steps, 1.0, steps):
        p[g_idx] = lam * robot.gravity
        for _ in range(50):
            F, J = (np.asarray(a) for a in Fj(q, p, force, moment, lam))
            dq = -np.linalg.solve(J, F.ravel())
            q = q + dq
            if np.max(np.abs(dq)) < 1e-13 * max(1.0, np.max(np.abs(q))):
                break
        else:
            raise SoftPCCError(f"statics of {robot.layout} ({sections} sections) did not converge")
    return q


def model_tip(robot: Robot, sections: int, q) -> np.ndarray:
    """World tip position [m] at coordinates ``q``."""
    return sections_dynamics(robot, sections).tip(q)[0]


def model_frequency(robot: Robot, sections: int, q0) -> float:
    """Lowest natural frequency [Hz] of the undamped model linearised at ``q0``."""
    d = sections_dynamics(robot, sections)
    A, _ = d.linearise(q0, np.zeros(d.n), np.zeros(d.nu))
    lam = np.linalg.eigvals(A)
    return float(np.min(np.abs(lam.imag[lam.imag > 1e-9]))) / (2 * math.pi)


# ---------------------------------------------------------------------------
# PyElastica side
# ---------------------------------------------------------------------------
def _elastica():
    try:
        import elastica
    except ImportError as e:  # a test dependency, not a runtime one
        raise SoftPCCError("PyElastica is not installed (pip install pyelastica, "
                           "or the package's 'test' extra)") from e
    return elastica


def _make_rod(ea, rod: Rod, n_el: int, direction, normal):
    r = ea.CosseratRod.straight_rod(n_el, np.zeros(3), np.asarray(direction, float),
                                    np.asarray(normal, float), rod.L0, rod.radius, rod.density,
                                    youngs_modulus=1.0, shear_modulus=1.0)
    # the stiffness matrices set directly: no single modulus fits both EI and EA
    r.bend_matrix[0, 0, :] = rod.EI
    r.bend_matrix[1, 1, :] = rod.EI
    r.bend_matrix[2, 2, :] = rod.EI  # twist: not excited in these planar cases
    r.shear_matrix[0, 0, :] = rod.GA
    r.shear_matrix[1, 1, :] = rod.GA
    r.shear_matrix[2, 2, :] = rod.EA
    return r


def _tip_loads_class(ea):
    class TipLoads(ea.NoForces):
        """A constant world force on the last node and world moment on the last element."""

        def __init__(self, force, moment):
            super().__init__()
            self.force = np.asarray(force, float)
            self.moment = np.asarray(moment, float)

        def apply_forces(self, system, time=0.0):
            system.external_forces[:, -1] += self.force

        def apply_torques(self, system, time=0.0):
            # external torques are in the element's material frame
            system.external_torques[:, -1] += system.director_collection[:, :, -1] @ self.moment

    return TipLoads


def _time_step(rod: Rod, n_el: int) -> float:
    """Position-Verlet step: 0.4 of the fastest (shear/axial) wave's element transit time."""
    c = math.sqrt(max(rod.GA, rod.EA) / rod.mu)
    return 0.4 * rod.L0 / n_el / c


_DIRECTION = {"horizontal": ((1.0, 0.0, 0.0), (0.0, 0.0, 1.0)),
              "down": ((0.0, 0.0, -1.0), (1.0, 0.0, 0.0)),
              "up": ((0.0, 0.0, 1.0), (1.0, 0.0, 0.0))}


def elastica_run(case: str, rod: Rod, n_el: int, duration: float, damping: float,
                 tip_velocity: float = 0.0, record_every: float = 0.0):
    """Run PyElastica on one case; the rod's final tip, and ``(t, tip x)`` records if asked.

    ``damping`` is the uniform damping rate [1/s] of ``AnalyticalLinearDamper``
    (0: undamped); ``tip_velocity`` starts the rod with a lateral (X)
    velocity growing as ``(s/L0)^2`` to that value at the tip.
    """
    ea = _elastica()
    setup = _case_setup(case, rod)

    class Sim(ea.BaseSystemCollection, ea.Constraints, ea.Forcing, ea.Damping, ea.CallBacks):
        pass

    sim = Sim()
    direction, normal = _DIRECTION[setup["base"]]
    r = _make_rod(ea, rod, n_el, direction, normal)
    sim.append(r)
    sim.constrain(r).using(ea.OneEndFixedBC, constrained_position_idx=(0,),
                           constrained_director_idx=(0,))
    if setup["gravity"]:
        sim.add_forcing_to(r).using(ea.GravityForces,
                                    acc_gravity=np.array([0.0, 0.0, -setup["gravity"]]))
    if np.any(setup["force"]) or np.any(setup["moment"]):
        sim.add_forcing_to(r).using(_tip_loads_class(ea), setup["force"], setup["moment"])
    dt = _time_step(rod, n_el)
    if damping > 0:
        sim.dampen(r).using(ea.AnalyticalLinearDamper, uniform_damping_constant=damping,
                            time_step=dt)
    rec = {"t": [], "x": []}
    if record_every > 0:
        every = max(1, int(round(record_every / dt)))

        class Tip(ea.CallBackBaseClass):
            def make_callback(self, system, time, current_step):
                if current_step % every == 0:
                    rec["t"].append(time)
                    rec["x"].append(system.position_collection[0, -1])

        sim.collect_diagnostics(r).using(Tip)
    sim.finalize()
    if tip_velocity:
        s = np.linspace(0.0, 1.0, n_el + 1)
        r.velocity_collection[0, :] = tip_velocity * s ** 2
    steps = int(math.ceil(duration / dt))
    ea.integrate(ea.PositionVerlet(), sim, steps * dt, steps, progress_bar=False)
    return r.position_collection[:, -1].copy(), np.array(rec["t"]), np.array(rec["x"]), r


def elastica_static(case: str, rod: Rod, n_el: int) -> np.ndarray:
    """Static tip position [m] of a case: the dynamics damped to rest.

    The damping rate, 2.5 times the bending mode's natural frequency
    ``3.5 sqrt(EI / (mu L0^4))``, is near-critical for the first mode; 1.2 s
    is then over 25 time constants of every mode.
    """
    w1 = 3.516 * math.sqrt(rod.EI / (rod.mu * rod.L0 ** 4))
    tip, *_rest, r = elastica_run(case, rod, n_el, 1.2, 2.5 * w1)
    if np.max(np.abs(r.velocity_collection)) > 1e-6:
        raise SoftPCCError(f"PyElastica {case}: not at rest after 1.2 s "
                           f"(|v| = {np.max(np.abs(r.velocity_collection)):.2e} m/s)")
    return tip


def elastica_frequency(rod: Rod, n_el: int, duration: float = 1.0) -> float:
    """First natural frequency [Hz] of the hanging rod: mean period of the tip's X swing.

    Started straight with a small lateral velocity (1 mm/s at the tip; the
    swing is ~10 um: linear), undamped; the period is the time between the
    first and last upward zero crossings over their number.
    """
    _tip, t, x, _r = elastica_run("frequency", rod, n_el, duration, 0.0,
                                  tip_velocity=1e-3, record_every=2e-5)
    up = np.nonzero((x[:-1] < 0) & (x[1:] >= 0))[0]
    if len(up) < 3:
        raise SoftPCCError("PyElastica frequency: fewer than three periods recorded")
    tc = t[up] - x[up] * (t[up + 1] - t[up]) / (x[up + 1] - x[up])
    return float((len(tc) - 1) / (tc[-1] - tc[0]))


def richardson(coarse, fine):
    """First-order Richardson extrapolation from resolutions ``n`` and ``2 n``."""
    return 2.0 * np.asarray(fine) - np.asarray(coarse)


# ---------------------------------------------------------------------------
# the comparison
# ---------------------------------------------------------------------------
def compare(case: str, sections=SECTIONS, n_el: int = 20, rod: Rod | None = None) -> dict:
    """One case: softpcc at each number of sections vs PyElastica (Richardson over n_el, 2 n_el).

    Returns a dict with the PyElastica value(s) at both resolutions and
    extrapolated, and per number of sections the model's value and its error:
    for static cases the tip position [m] and the distance to PyElastica's in
    units of ``L0``; for ``frequency`` the frequency [Hz] and the relative error.
    """
    rod = rod or rod_parameters()
    setup = _case_setup(case, rod)
    robot = validation_robot(setup["base"], setup["gravity"])
    out = {"case": case, "n_elements": [n_el, 2 * n_el], "model": {}}
    t0 = time.perf_counter()
    if case == "frequency":
        coarse, fine = elastica_frequency(rod, n_el), elastica_frequency(rod, 2 * n_el)
    else:
        coarse, fine = elastica_static(case, rod, n_el), elastica_static(case, rod, 2 * n_el)
    ref = richardson(coarse, fine)
    out["elastica_seconds"] = time.perf_counter() - t0
    out["elastica"] = {"coarse": np.asarray(coarse).tolist(), "fine": np.asarray(fine).tolist(),
                       "extrapolated": np.asarray(ref).tolist(),
                       "discretisation": float(np.linalg.norm(np.asarray(fine) - ref))
                       / (1.0 if case == "frequency" else rod.L0)}
    for n in sections:
        q = model_statics(robot, n, setup["force"], setup["moment"])
        if case == "frequency":
            f = model_frequency(robot, n, q)
            out["model"][n] = {"value": f, "error": abs(f - ref) / ref}
        else:
            tip = model_tip(robot, n, q)
            out["model"][n] = {"value": tip.tolist(),
                               "error": float(np.linalg.norm(tip - ref)) / rod.L0}
    return out


def run(cases=CASES, sections=SECTIONS, n_el: int = 20) -> dict:
    """All cases (:func:`compare`); JSON-ready, with the rod's parameters."""
    rod = rod_parameters()
    return {"rod": rod.__dict__, "sections": list(sections),
            "cases": {c: compare(c, sections, n_el, rod) for c in cases}}


def table(result: dict) -> str:
    """The README table: per case, the error of PCC and of each number of sections."""
    secs = result["sections"]
    head = "| case | PyElastica | " + " | ".join(
        "PCC" if n == 1 else f"sections n = {n}" for n in secs) + " |"
    lines = [head, "|---" * (len(secs) + 2) + "|"]
    for case, c in result["cases"].items():
        ref = c["elastica"]["extrapolated"]
        if case == "frequency":
            refs = f"{ref:.3f} Hz"
            cells = [f"{c['model'][n]['value']:.3f} Hz ({100 * c['model'][n]['error']:.2f} %)"
                     for n in secs]
        else:
            refs = "(" + ", ".join(f"{1e3 * v:.2f}" for v in ref) + ") mm"
            cells = [f"{100 * c['model'][n]['error']:.2f} % L0" for n in secs]
        lines.append(f"| {case} | {refs} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> None:
    """``python -m softpcc.bench.elastica``: print the comparison as JSON, then the table."""
    res = run()
    print(json.dumps(res, indent=1, default=float))
    print(table(res))


if __name__ == "__main__":
    main()
