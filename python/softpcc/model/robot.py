"""Robot and segment descriptions (SI units throughout).

A robot is a serial chain of extensible piecewise-constant-curvature (PCC)
segments mounted at a base that points up (+Z) or hangs down (-Z).  Every
number of the default segment is listed in :data:`DEFAULT_SEGMENT_SOURCES`
with its source or derivation; a scenario may override any of them.

Calibration of the default segment
----------------------------------
The IK bounds of the authors' code are a strain of +-10 % and a bending angle
of at most 140 deg.  The regulators deliver ``p_min .. p_max`` gauge pressure.
Pressure enters the dynamics through ``tau = H u`` with (REFERENCE §5, Eq. 9
as corrected, derived here from virtual work of three bellows of area ``A`` at
radius ``r_b``)::

    a_e = A * L0          (J/Pa, generalised force on the strain)
    a_k = A * L0 * r_b    (J m/Pa, generalised force on a curvature)

The stiffness scales ``a1`` (elongation) and ``a4`` (bending) are chosen so
that, *in the worst bending direction* (between two bellows, where three
bellows with a differential of +-D deliver only sqrt(3) D instead of 2 D),

* strain 0.1 needs a common pressure of ``share_strain * p_max``, and
* 140 deg needs a differential of ``share_bend * p_max``,

which leaves ``1 - share_strain - share_bend`` of the range for gravity and
dynamics.  Hence every corner of the IK box is an equilibrium within the
regulators' range; ``tests/test_dynamics.py`` checks this against the
equilibrium solver.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from typing import Sequence

import numpy as np

GRAVITY = 9.81
"""Standard gravity [m/s^2]."""


def _tanh_stiffness(x: float, c0: float, c1: float, c2: float) -> float:
    """Hyperelastic stiffness ``c0 + c1 (tanh^2(c2 x) - 1)`` of REFERENCE §5."""
    return c0 + c1 * (math.tanh(c2 * x) ** 2 - 1.0)


@dataclass(frozen=True)
class Segment:
    """One extensible PCC segment with three bellows.

    Parameters
    ----------
    L0 : float
        Rest length [m].
    links : int
        Number of rigid links ``m`` of the IK polygon model (Eq. 1).
    strain_min, strain_max : float
        Bounds of the strain ``eps = dL / L0`` used by the IK [-].
    theta_max : float
        Bound of the bending angle ``theta`` used by the IK [rad].
    mass : float
        Segment mass [kg], distributed uniformly over the rest length.
    radius : float
        Radius of the (solid-disc equivalent) cross-section; sets its
        rotational inertia ``mass/L0 * radius^2 / 4`` per unit length [m].
    bellow_area : float
        Effective pressurised area of one bellow [m^2].
    bellow_offset : float
        Distance of each bellow axis from the backbone [m].
    a1, a2, a3 : float
        Elongation stiffness ``k_e(eps) = a1 + a2 (tanh^2(a3 eps) - 1)``
        [J], [J], [-].  ``a2 = 0`` gives a linear spring.
    a4, a5, a6 : float
        Bending stiffness ``k_b(beta) = a4 + a5 (tanh^2(a6 beta) - 1)``,
        with ``beta`` the bending angle [J/rad^2], [J/rad^2], [1/rad].
    damping_strain : float
        Rayleigh damping on the strain rate [J s].
    damping_curvature : float
        Rayleigh damping on each curvature rate [J m^2 s].
    """

    L0: float = 0.0644
    links: int = 6
    strain_min: float = -0.10
    strain_max: float = 0.10
    theta_max: float = math.radians(140.0)
    mass: float = 0.0173
    radius: float = 0.012
    bellow_area: float = math.pi * 0.004**2
    bellow_offset: float = 0.0065
    a1: float = float("nan")
    a2: float = float("nan")
    a3: float = 10.0
    a4: float = float("nan")
    a5: float = float("nan")
    a6: float = 1.0
    damping_strain: float = 0.01
    damping_curvature: float = 1.05e-5

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "links":
                if not isinstance(v, (int, np.integer)) or v < 1:
                    raise ValueError(f"segment links must be an integer >= 1, got {v!r}")
                continue
            if not isinstance(v, (int, float)) or isinstance(v, bool):
                raise ValueError(f"segment {f.name} must be a number, got {v!r}")
        positive = ("L0", "theta_max", "mass", "radius", "bellow_area", "bellow_offset")
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(f"segment {name} must be > 0, got {getattr(self, name)!r}")
        if not -1.0 < self.strain_min < self.strain_max:
            raise ValueError(
                f"segment strain bounds must satisfy -1 < strain_min < strain_max, "
                f"got {self.strain_min!r}, {self.strain_max!r}")
        if self.theta_max > math.pi:
            raise ValueError(f"segment theta_max must be <= pi rad, got {self.theta_max!r}")
        for name in ("damping_strain", "damping_curvature"):
            if getattr(self, name) < 0:
                raise ValueError(f"segment {name} must be >= 0, got {getattr(self, name)!r}")

    @property
    def dL_min(self) -> float:
        """Lower bound of the length change [m]."""
        return self.strain_min * self.L0

    @property
    def dL_max(self) -> float:
        """Upper bound of the length change [m]."""
        return self.strain_max * self.L0

    @property
    def a_e(self) -> float:
        """Pressure-to-strain-force gain ``A L0`` of Eq. (9) [J/Pa]."""
        return self.bellow_area * self.L0

    @property
    def a_k(self) -> float:
        """Pressure-to-curvature-force gain ``A L0 r_b`` of Eq. (9) [J m/Pa]."""
        return self.bellow_area * self.L0 * self.bellow_offset

    def k_e(self, eps: float) -> float:
        """Elongation stiffness at strain ``eps`` [J]."""
        return _tanh_stiffness(eps, self.a1, self.a2, self.a3)

    def k_b(self, beta: float) -> float:
        """Bending stiffness at bending angle ``beta`` [J/rad^2]."""
        return _tanh_stiffness(beta, self.a4, self.a5, self.a6)


@dataclass(frozen=True)
class Robot:
    """A serial chain of PCC segments.

    Parameters
    ----------
    segments : tuple of Segment
        Base to tip.
    planar : bool
        If true the robot bends in the X-Z plane only (``phi = 0``, signed
        ``theta``); each segment then has the IK variables ``(dL, theta)``.
    base : {"up", "down", "horizontal"}
        "up": the base frame is the world frame (robot along +Z).
        "down": hanging; the base frame is ``Rx(pi)`` (robot along -Z).
        "horizontal": a cantilever; the base frame is ``Ry(pi/2)`` (robot along
        +X, its bending plane X-Z the vertical plane; used by the validation
        against a rod simulator, :mod:`softpcc.bench.elastica`).
    gravity : float
        Magnitude of gravity along world -Z [m/s^2]; 0 for a robot moving in
        a horizontal plane.
    p_min, p_max : float
        Gauge pressure range the regulators deliver to each bellow [Pa].
    """

    segments: tuple[Segment, ...]
    planar: bool = False
    base: str = "up"
    gravity: float = GRAVITY
    p_min: float = -60e3
    p_max: float = 60e3

    def __post_init__(self) -> None:
        if len(self.segments) < 1:
            raise ValueError("robot needs at least one segment")
        if self.base not in ("up", "down", "horizontal"):
            raise ValueError(f"robot base must be 'up', 'down' or 'horizontal', got {self.base!r}")
        if not self.p_min < 0 < self.p_max:
            raise ValueError(f"robot pressure range must satisfy p_min < 0 < p_max, "
                             f"got {self.p_min!r}, {self.p_max!r}")
        if self.gravity < 0:
            raise ValueError(f"robot gravity must be >= 0, got {self.gravity!r}")
        object.__setattr__(self, "segments", tuple(self.segments))

    @property
    def n_segments(self) -> int:
        """Number of segments."""
        return len(self.segments)

    @property
    def n_ik(self) -> int:
        """IK variables per segment: 2 (dL, theta) planar, 3 (dL, theta_x, theta_y) spatial."""
        return 2 if self.planar else 3

    @property
    def base_rotation(self) -> np.ndarray:
        """Rotation of the base frame in the world frame."""
        if self.base == "horizontal":
            return np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])
        return np.diag([1.0, -1.0, -1.0]) if self.base == "down" else np.eye(3)

    @property
    def layout(self) -> str:
        """Structural name, e.g. ``"3seg3d"``, ``"4seg2d"`` (used to name FMUs)."""
        return f"{self.n_segments}seg{'2d' if self.planar else '3d'}"

    @property
    def total_length(self) -> float:
        """Sum of rest lengths [m]."""
        return sum(s.L0 for s in self.segments)


def state_range(robot: Robot) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where the model is meant to hold, per segment: ``(eps_lo, eps_hi, theta_hi)``.

    The IK box widened by its own width in strain (a default segment: -30 %
    .. +30 %) and the bending angle up to ``max(pi, 1.25 theta_max)``: the
    stiffness law is fitted over the box, and a state far beyond it is a
    buckled or diverged robot, not a result.
    """
    lo = np.array([s.strain_min - (s.strain_max - s.strain_min) for s in robot.segments])
    hi = np.array([s.strain_max + (s.strain_max - s.strain_min) for s in robot.segments])
    th = np.array([max(math.pi, 1.25 * s.theta_max) for s in robot.segments])
    return np.maximum(lo, -0.95), hi, th


CALIBRATION_SHARE_STRAIN = 0.25
"""Share of p_max that holds the strain bound (see module docstring)."""
CALIBRATION_SHARE_BEND = 0.55
"""Share of p_max (as a bellow differential) that holds theta_max in the worst direction."""


def calibrate_segment(seg: Segment, p_max: float = 60e3,
                      share_strain: float = CALIBRATION_SHARE_STRAIN,
                      share_bend: float = CALIBRATION_SHARE_BEND) -> Segment:
    """Fill in the stiffness scales ``a1``, ``a4`` (and shapes ``a2``, ``a5``) of a segment.

    Any of ``a1, a2, a4, a5`` that is already a number is kept; the NaN ones
    are derived.  The shape ratios ``a2 = a1/2`` and ``a5 = a4/2`` keep the
    form of REFERENCE §5 (stiffening by 1.6x over the strain range and by 2x
    over the bending range), the scales make the IK bounds reachable with the
    shares of ``p_max`` given (module docstring).

    Parameters
    ----------
    seg : Segment
        Segment whose NaN stiffness entries are to be derived.
    p_max : float
        Regulator upper pressure [Pa].
    share_strain, share_bend : float
        Fractions of ``p_max`` spent on strain and on bending.

    Returns
    -------
    Segment
        A copy with all stiffness parameters numeric.
    """
    a3, a6 = seg.a3, seg.a6
    eps_b = max(abs(seg.strain_min), abs(seg.strain_max))
    beta_b = seg.theta_max
    # generalised forces available at the bounds
    force_e = seg.a_e * 3.0 * share_strain * p_max
    torque_b = seg.bellow_area * seg.bellow_offset * math.sqrt(3.0) * share_bend * p_max
    changes = {}
    if math.isnan(seg.a1):
        r2 = 0.5 if math.isnan(seg.a2) else None
        # k_e(eps_b) * eps_b = force_e with a2 = r2 * a1 (or the given a2)
        if r2 is not None:
            shape = 1.0 + r2 * (math.tanh(a3 * eps_b) ** 2 - 1.0)
            a1 = force_e / (eps_b * shape)
            changes.update(a1=a1, a2=r2 * a1)
        else:
            a1 = force_e / eps_b - seg.a2 * (math.tanh(a3 * eps_b) ** 2 - 1.0)
            changes.update(a1=a1)
    elif math.isnan(seg.a2):
        changes.update(a2=0.0)
    if math.isnan(seg.a4):
        if math.isnan(seg.a5):
            shape = 1.0 + 0.5 * (math.tanh(a6 * beta_b) ** 2 - 1.0)
            a4 = torque_b / (beta_b * shape)
            changes.update(a4=a4, a5=0.5 * a4)
        else:
            a4 = torque_b / beta_b - seg.a5 * (math.tanh(a6 * beta_b) ** 2 - 1.0)
            changes.update(a4=a4)
    elif math.isnan(seg.a5):
        changes.update(a5=0.0)
    out = replace(seg, **changes)
    if not (out.k_e(0.0) > 0 and out.k_b(0.0) > 0):
        raise ValueError("segment stiffness must be positive at rest: "
                         f"k_e(0) = {out.k_e(0.0)!r}, k_b(0) = {out.k_b(0.0)!r}")
    return out


DEFAULT_SEGMENT_SOURCES = {
    "L0": "paper §3.2: relaxation length l0 = 64.4 mm (S2/S3 use 65 mm, authors' IK code)",
    "links": "authors' IK code: m = 6 rigid links per segment",
    "strain_min/max": "authors' IK code: dL within +-10 % of the rest length",
    "theta_max": "authors' IK code: |theta| <= 140 deg",
    "mass": "paper §3.2: m0 = 17.3 g",
    "radius": "assumption: 24 mm outer diameter; only enters the small rotational inertia",
    "bellow_area": "assumption: 8 mm effective bellow diameter, A = pi (4 mm)^2",
    "bellow_offset": "assumption: bellow axes 6.5 mm from the backbone",
    "a_e, a_k": "derived: virtual work of the bellow pressures, a_e = A L0, a_k = A L0 r_b",
    "a1, a2, a4, a5": "calibrated: calibrate_segment(), the regulator range spans the IK bounds",
    "a3, a6": "assumption: tanh shape of REFERENCE §5 softened to act over the IK range",
    "damping": "ref [29]: Rayleigh damping R = diag(0.01, 1.05e-5, 1.05e-5) in the same q",
    "p_min, p_max": "assumption: regulator with vacuum ejector, -60 .. +60 kPa gauge",
}
"""Where each default number comes from."""


def default_segment(**overrides) -> Segment:
    """The documented default segment, calibrated (see :data:`DEFAULT_SEGMENT_SOURCES`).

    Parameters
    ----------
    **overrides
        Any :class:`Segment` field.  Stiffness entries not overridden are
        re-calibrated for the overridden geometry.
    """
    p_max = overrides.pop("p_max", 60e3)
    return calibrate_segment(Segment(**overrides), p_max=p_max)


def make_robot(n_segments: int = 1, planar: bool = False, base: str = "up",
               gravity: float = GRAVITY, p_min: float = -60e3, p_max: float = 60e3,
               segment: Segment | Sequence[Segment] | None = None, **segment_overrides) -> Robot:
    """Build a robot of identical (or given) segments.

    Parameters
    ----------
    n_segments : int
        Number of segments (ignored when ``segment`` is a sequence).
    planar, base, gravity, p_min, p_max
        See :class:`Robot`.
    segment : Segment or sequence of Segment, optional
        Segment(s) to use; by default :func:`default_segment` with
        ``segment_overrides`` and ``p_max``.
    """
    if segment is None:
        segs = tuple(default_segment(p_max=p_max, **segment_overrides) for _ in range(n_segments))
    elif isinstance(segment, Segment):
        segs = (segment,) * n_segments
    else:
        segs = tuple(segment)
    return Robot(segments=segs, planar=planar, base=base, gravity=gravity,
                 p_min=p_min, p_max=p_max)


def robot_from_dict(d: dict) -> Robot:
    """The robot of ``dataclasses.asdict(robot)`` (as kept in a run's ``summary.json``)."""
    names = {f.name for f in fields(Segment) if f.init}
    segs = tuple(Segment(**{k: v for k, v in s.items() if k in names}) for s in d["segments"])
    rest = {k: v for k, v in d.items() if k != "segments"}
    return Robot(segments=segs, **rest)
