"""Multi-segment extensible PCC dynamics (REFERENCE §5), symbolically in CasADi.

Equations of motion::

    M(q) q'' + C(q, q') q' + G(q) + K(q) + R q' = H u

with, per segment, ``q = (eps, kx, ky)`` (planar: ``(eps, kx)``), the
curvatures per unit **rest** length (see :mod:`softpcc.model.kinematics`).  All
physical constants are a symbolic parameter vector ``p`` (layout
:func:`param_vars`), so generated code (the FMUs) exposes them as tunable
parameters; :func:`param_values` gives the robot's numbers.

Geometry
--------
A material cross-section at rest arclength ``sigma in [0, L0]`` of segment
``i`` sits at ``kinematics.segment_point((1+eps) L0, kx L0, ky L0, sigma/L0)``
in the end frame of segment ``i-1``; frames are chained exactly as
:func:`softpcc.model.kinematics.chain` does (exact arc), from
``robot.base_rotation`` (up, or hanging along -Z).

Inertia
-------
Mass per unit rest length ``mu = mass / L0`` (conserved under strain).  The
cross-section is a solid disc of radius ``r``: rotational inertia per unit
rest length ``mu diag(r^2/4, r^2/4, r^2/2)`` in the section frame.  Kinetic
energy ``T = 1/2 sum_i int (mu |v|^2 + w^T I w) dsigma`` with ``v`` the
world velocity of the backbone point and ``w`` the *body* angular velocity of
the section frame (``[w]x = R^T R'``); hence
``M = sum int (Jv^T mu Jv + Jw^T I Jw) dsigma``, integrated by Gauss-Legendre
quadrature (``quadrature`` nodes per segment, default 5).

Coriolis: Christoffel symbols, ``C = 1/2 (Mdot + d(M q')/dq - d(M q')/dq^T)``
with ``Mdot = sum_k dM/dq_k q'_k``; the vector ``C q' = Mdot q' - dT/dq``
is built directly (one forward and one reverse sweep).

Potentials
----------
Gravity along world -Z with magnitude ``g`` (parameter):
``V_g = sum int mu g z dsigma``, ``G = dV_g/dq``.
Hyperelastic (REFERENCE §5, Eq. 6-7): ``U_e = int_0^eps k_e(s) s ds +
int_0^beta k_b(s) s ds``, ``k(x) = c0 + c1 (tanh^2(c2 x) - 1)``, bending angle
``beta = L0 |k|``.  Closed form ``int_0^x k(s) s ds = c0 x^2/2 - c1 (x tanh(c2
x)/c2 - log cosh(c2 x)/c2^2)``.  ``K`` is written explicitly so it is regular
at ``k = 0``: ``K_eps = k_e(eps) eps``, ``K_kx = k_b(beta) L0^2 kx`` (same for ky).

Pressure map (Eq. 9 as corrected, derived by virtual work)
--------------------------------------------------------
A bellow whose axis is at angle ``psi`` on the cross-section, offset ``r_b``
from the backbone, has the length
``l = L0 (1 + eps - r_b (kx cos psi + ky sin psi))`` (exact for PCC: the
tangent of the offset curve is ``Phi (U + Gamma x r)``, ``Gamma x r`` is along
the section normal).  The virtual work of pressure ``p_j`` on bellow area ``A``
is ``p_j A dl``, so column ``j`` of ``H`` is ``A L0 (1, -r_b cos psi_j,
-r_b sin psi_j)``.  With ``psi_j = -gamma_j``, ``gamma_j = (j-1) 2 pi / 3``,
this is REFERENCE Eq. (9): rows ``[a_e a_e a_e]``, ``[-a_k cos gamma_j]``,
``[a_k sin gamma_j]``, ``a_e = A L0``, ``a_k = A L0 r_b``.  So bellow 1 lies on
the +X side of the section (pressurising it bends the segment towards -X),
bellow 2 at -120 deg, bellow 3 at +120 deg.  Planar robots drop the ky row
(H is 2x3 per segment; bellow 1 in the bending plane).
``tests/test_dynamics.py`` checks H against finite differences of the bellow
lengths measured on the kinematic backbone.

The plant model built from these equations (its integrator, outputs and
the FMU contract) is :mod:`softpcc.model.plant`; the names of its signals
are :mod:`softpcc.model.names`.
"""

from __future__ import annotations

import math
from functools import cached_property, lru_cache
from typing import NamedTuple

import casadi as ca
import numpy as np

from softpcc.model import kinematics as kin
from softpcc.errors import SoftPCCError
from softpcc.model.symbolic import Var
from softpcc.model.robot import Robot

# ---------------------------------------------------------------------------
# parameters
# ---------------------------------------------------------------------------
_SEG_PARAMS = (
    # name, unit, description, min, max
    ("L0", "m", "rest length", 1e-3, 1.0),
    ("mass", "kg", "mass (uniform over the rest length)", 1e-6, 10.0),
    ("radius", "m", "cross-section radius (solid-disc rotational inertia)", 0.0, 0.5),
    ("bellow_area", "m2", "effective area of one bellow", 1e-9, 1e-2),
    ("bellow_offset", "m", "distance of the bellow axes from the backbone", 0.0, 0.5),
    ("a1", "J", "elongation stiffness k_e = a1 + a2 (tanh^2(a3 eps) - 1)", 0.0, 1e6),
    ("a2", "J", "elongation stiffening term", -1e6, 1e6),
    ("a3", "1", "elongation tanh shape", -1e4, 1e4),
    ("a4", "J/rad2", "bending stiffness k_b = a4 + a5 (tanh^2(a6 beta) - 1)", 0.0, 1e3),
    ("a5", "J/rad2", "bending stiffening term", -1e3, 1e3),
    ("a6", "1/rad", "bending tanh shape", -1e4, 1e4),
    ("damping_strain", "J.s", "Rayleigh damping on the strain rate", 0.0, 1e3),
    ("damping_curvature", "J.m2.s", "Rayleigh damping on each curvature rate", 0.0, 1e3),
)
N_SEG_PARAMS = len(_SEG_PARAMS)
_SEG_INDEX = {name: k for k, (name, *_rest) in enumerate(_SEG_PARAMS)}


def param_vars(robot: Robot) -> tuple[Var, ...]:
    """The parameter vector ``p``: 13 per segment (``seg<i>.<name>``), then ``gravity``.

    Start values are the robot's numbers; ``min``/``max`` are sanity ranges.
    (Stiffness must also be positive at rest, ``a1 > a2`` and ``a4 > a5``
    for the default sign of ``a2, a5``; that coupling is not a box range.)
    """
    out = []
    for i, seg in enumerate(robot.segments, 1):
        for name, unit, desc, lo, hi in _SEG_PARAMS:
            out.append(Var(f"seg{i}.{name}", unit, f"segment {i} {desc}",
                           float(getattr(seg, name)), lo, hi))
    out.append(Var("gravity", "m/s2", "gravity magnitude along world -Z",
                   float(robot.gravity), 0.0, 100.0))
    return tuple(out)


def param_values(robot: Robot) -> np.ndarray:
    """Numeric parameter vector of a robot (layout of :func:`param_vars`)."""
    return np.array([v.start for v in param_vars(robot)], float)


def param_index(robot: Robot, name: str) -> int:
    """Index of parameter ``name`` (e.g. ``"seg2.mass"``, ``"gravity"``) in ``p``."""
    names = [v.name for v in param_vars(robot)]
    try:
        return names.index(name)
    except ValueError:
        raise SoftPCCError(f"unknown parameter {name!r}; known: {', '.join(names)}") from None


def _seg_par(p, i: int) -> dict:
    base = N_SEG_PARAMS * i
    return {name: p[base + k] for name, k in _SEG_INDEX.items()}


def _gravity_par(p, n_seg: int):
    return p[N_SEG_PARAMS * n_seg]


# ---------------------------------------------------------------------------
# elastic potential helpers (symbolic)
# ---------------------------------------------------------------------------
def _tanh_k(x, c0, c1, c2):
    """Stiffness ``c0 + c1 (tanh^2(c2 x) - 1)`` (= c0 - c1 sech^2)."""
    t = ca.tanh(c2 * x)
    return c0 + c1 * (t * t - 1)


def _logcosh(y):
    """``log cosh y`` without overflow."""
    a = ca.fabs(y)
    return a + ca.log1p(ca.exp(-2 * a)) - math.log(2.0)


def _tanh_energy(x, c0, c1, c2):
    """``int_0^x (c0 + c1 (tanh^2(c2 s) - 1)) s ds`` in closed form, regular at ``c2 = 0``."""
    y = c2 * x
    small = y * y < 1e-6
    c2s = ca.if_else(small, 1.0, c2)
    direct = x * ca.tanh(y) / c2s - _logcosh(y) / (c2s * c2s)
    y2 = y * y
    series = x * x * (0.5 - y2 / 4 + y2 * y2 / 9)
    g = ca.if_else(small, series, direct)  # = int_0^x sech^2(c2 s) s ds
    return c0 * x * x / 2 - c1 * g


def _sqrt_reg(t2):
    """``sqrt(t2)`` whose unused branch at 0 keeps derivatives finite (for energies only)."""
    return ca.sqrt(ca.if_else(t2 > 0, t2, 1.0)) * ca.if_else(t2 > 0, 1.0, 0.0)


# ---------------------------------------------------------------------------
# the symbolic model
# ---------------------------------------------------------------------------
def gauss_legendre(order: int) -> tuple[np.ndarray, np.ndarray]:
    """Nodes in [0, 1] and weights (summing to 1) of Gauss-Legendre quadrature."""
    if order < 1:
        raise SoftPCCError(f"quadrature order must be >= 1, got {order!r}")
    x, w = np.polynomial.legendre.leggauss(order)
    return (x + 1) / 2, w / 2


class Symbols(NamedTuple):
    """Symbolic variables and expressions of a robot's dynamics (SX)."""

    q: ca.SX
    qd: ca.SX
    u: ca.SX
    p: ca.SX
    M: ca.SX
    Cqd: ca.SX
    G: ca.SX
    K: ca.SX
    D: ca.SX
    H: ca.SX
    T: ca.SX
    Vg: ca.SX
    Ve: ca.SX
    ends: list  # [(p, R)] per segment end, world frame
    pts: list  # quadrature points (p_world, R_world, weight*L0, mu, inertia diag)
    sections: int = 1  # sections per segment
    section_ends: list = ()  # [(p, R)] per section end, world frame


def section_basis(sections: int) -> np.ndarray:
    """Map ``B`` (sections x sections) from a segment's coordinates to its sections' values.

    A segment of ``n`` sections has, per component (eps, kx, ky), the mean
    over its sections ``c`` and the deviations ``d_1 .. d_{n-1}`` of the first
    ``n - 1`` sections from it; the last section's deviation is ``-sum d_j``,
    so that the mean stays ``c``.  Section ``j``'s value is ``(B @ (c, d))[j]``.
    With ``d = 0`` all sections are equal: the PCC segment.  ``n = 1``: ``B = [[1]]``.
    """
    if sections < 1:
        raise SoftPCCError(f"sections must be >= 1, got {sections!r}")
    B = np.zeros((sections, sections))
    B[:, 0] = 1.0
    for j in range(1, sections):
        B[j - 1, j] = 1.0
        B[sections - 1, j] = -1.0
    return B


def section_map(robot: Robot, sections: int = 1) -> np.ndarray:
    """Constant matrix ``T`` with ``q_sections = T q``: all sections' ``(eps, kx[, ky])``.

    ``q`` is the model's coordinate vector (layout of :func:`softpcc.model.names.state_names`:
    per segment, the ``k`` mean components, then ``k`` deviations per section
    but the last); ``q_sections`` lists per segment, per section, its ``k``
    components.  Built from :func:`section_basis`, one block per component.
    """
    k = 2 if robot.planar else 3
    B = section_basis(sections)
    blk = np.kron(B, np.eye(k))  # (n k) x (n k): section-major in both
    N = robot.n_segments
    return np.kron(np.eye(N), blk)


def _split_q(robot: Robot, q, sections: int = 1):
    """Per segment, per section, ``(eps, kx, ky)`` of the coordinates ``q`` (``ky = 0`` planar)."""
    k = 2 if robot.planar else 3
    qs = q if sections == 1 else ca.mtimes(ca.DM(section_map(robot, sections)), q)
    out = []
    for i in range(robot.n_segments):
        secs = []
        for j in range(sections):
            b = k * (sections * i + j)
            secs.append((qs[b], qs[b + 1], qs[b + 2] if k == 3 else ca.SX(0)))
        out.append(secs)
    return out


def n_dof(robot: Robot, sections: int = 1) -> int:
    """Number of generalised coordinates (2 or 3 per segment and section)."""
    return (2 if robot.planar else 3) * robot.n_segments * sections


def _section_elastic(sp: dict, eps, kx, ky, L0, sections: int, k: int, K: list):
    """Elastic energy of one section; appends its ``K`` rows (section coordinates) to ``K``.

    ``K`` is written explicitly so it is regular at zero curvature.  The
    ``1/n`` factors are left out for one section so that the PCC model's
    expressions are unchanged.
    """
    t2 = kx * kx + ky * ky
    beta = _sqrt_reg(L0 * L0 * t2)
    kb = _tanh_k(beta, sp["a4"], sp["a5"], sp["a6"])
    ke = _tanh_k(eps, sp["a1"], sp["a2"], sp["a3"])
    Ve = _tanh_energy(eps, sp["a1"], sp["a2"], sp["a3"]) \
        + _tanh_energy(beta, sp["a4"], sp["a5"], sp["a6"])
    rows = [ke * eps, kb * L0 * L0 * kx] + ([kb * L0 * L0 * ky] if k == 3 else [])
    if sections == 1:
        K += rows
        return Ve
    K += [r_ / sections for r_ in rows]
    return Ve / sections


def _bellows_columns(H, sp: dict, i: int, k: int, sections: int) -> None:
    """Fill segment ``i``'s rows of ``H`` (section coordinates): each section ``1/n`` of Eq. (9)."""
    ae = sp["bellow_area"] * sp["L0"]
    if sections > 1:
        ae = ae / sections
    ak = ae * sp["bellow_offset"]
    for j in range(sections):
        row = k * (sections * i + j)
        for c in range(3):
            gam = c * 2 * math.pi / 3
            H[row, 3 * i + c] = ae
            H[row + 1, 3 * i + c] = -ak * math.cos(gam)
            if k == 3:
                H[row + 2, 3 * i + c] = ak * math.sin(gam)


def build_symbols(robot: Robot, quadrature: int = 5, sections: int = 1) -> Symbols:
    """Build the SX expressions of M, C q', G, K, D, H, T, V (see module docstring).

    ``sections > 1`` divides every segment into that many sections of equal
    rest length, each an exact arc with its own strain and curvatures
    (coordinates :func:`section_map`), chained like segments.  Their law is
    the segment's written per unit rest length: section ``j`` of a segment
    of rest length ``L0`` carries ``1/n`` of the segment's elastic energy at
    its own strain and bending angle ``beta_j = L0 |k_j|`` (the angle the
    whole segment would have at that curvature), ``1/n`` of its damping, and
    ``1/n`` of its bellows' virtual work (each bellow runs along all
    sections).  So equal sections have exactly the segment's energy, damping
    and pressure forces, and ``sections = 1`` is the PCC model itself.
    ``quadrature`` is the number of Gauss nodes per section.
    """
    n = n_dof(robot, sections)
    N = robot.n_segments
    q = ca.SX.sym("q", n)
    qd = ca.SX.sym("qd", n)
    u = ca.SX.sym("u", 3 * N)
    p = ca.SX.sym("p", N_SEG_PARAMS * N + 1)
    g = _gravity_par(p, N)
    nodes, weights = gauss_legendre(quadrature)
    Tm = None if sections == 1 else ca.DM(section_map(robot, sections))
    qds = qd if Tm is None else ca.mtimes(Tm, qd)

    pb = ca.SX.zeros(3)
    Rb = ca.SX(ca.DM(robot.base_rotation))
    pts = []  # (world position, world rotation, weight * section rest length, mu, inertia diag)
    Ve = ca.SX(0)
    K = []
    D = []
    H = ca.SX.zeros(n, 3 * N)
    ends = []
    section_ends = []
    k = 2 if robot.planar else 3
    for i, secs in enumerate(_split_q(robot, q, sections)):
        sp = _seg_par(p, i)
        L0 = sp["L0"]
        mu = sp["mass"] / L0
        r = sp["radius"]
        inertia = ca.vertcat(r * r / 4, r * r / 4, r * r / 2) * mu
        ls = L0 if sections == 1 else L0 / sections  # section rest length
        for j, (eps, kx, ky) in enumerate(secs):
            L = (1 + eps) * ls
            tx, ty = kx * ls, ky * ls
            for s, w in zip(nodes, weights):
                lp, lR = kin.segment_point(L, tx, ty, float(s), None)
                pts.append((pb + Rb @ lp, Rb @ lR, float(w) * ls, mu, inertia))
            lp, lR = kin.segment_transform(L, tx, ty, None)
            pb = pb + Rb @ lp
            Rb = Rb @ lR
            section_ends.append((pb, Rb))
            Ve = Ve + _section_elastic(sp, eps, kx, ky, L0, sections, k, K)
            b = k * (sections * i + j)
            cd = [sp["damping_strain"]] + [sp["damping_curvature"]] * (k - 1)
            D += [c * qds[b + m] if sections == 1 else c / sections * qds[b + m]
                  for m, c in enumerate(cd)]
        ends.append((pb, Rb))
        _bellows_columns(H, sp, i, k, sections)
    K, D = ca.vertcat(*K), ca.vertcat(*D)
    if Tm is not None:  # generalised forces of the coordinates q from the sections'
        K, D, H = ca.mtimes(Tm.T, K), ca.mtimes(Tm.T, D), ca.mtimes(Tm.T, H)
    # one Jacobian sweep over all quadrature points (shared chain terms computed once)
    P = ca.vertcat(*[pt[0] for pt in pts])
    Rv = ca.vertcat(*[ca.vec(pt[1]) for pt in pts])
    JP = ca.jacobian(P, q)
    JR = ca.jacobian(Rv, q)
    M = ca.SX.zeros(n, n)
    Vg = ca.SX(0)
    G = ca.SX.zeros(n)
    Jvs, Jws = [], []
    for m, (pw, Rw, wl, mu, inertia) in enumerate(pts):
        Jv = JP[3 * m:3 * m + 3, :]
        dR = JR[9 * m:9 * m + 9, :]
        # body angular velocity Jacobian: column j = vee(R^T dR/dq_j)
        # vec is column-major: dR[3*c + r, j] = d R[r, c] / dq_j
        c0, c1, c2 = Rw[:, 0], Rw[:, 1], Rw[:, 2]
        Jw = ca.vertcat(c2.T @ dR[3:6, :], c0.T @ dR[6:9, :], c1.T @ dR[0:3, :])
        Jvs.append(Jv)
        Jws.append(Jw)
        M = M + wl * (mu * (Jv.T @ Jv) + Jw.T @ (ca.repmat(inertia, 1, n) * Jw))
        Vg = Vg + wl * mu * g * pw[2]
        G = G + (wl * mu * g) * Jv[2, :].T
    M = 0.5 * (M + M.T)
    Mqd = M @ qd
    T = 0.5 * ca.dot(qd, Mqd)
    # Coriolis/centrifugal vector from the velocity-product accelerations:
    # C q' = sum w (mu Jv^T (dJv q') q' + Jw^T (I (dJw q') q' + w x I w))
    V = ca.vertcat(*[Jv @ qd for Jv in Jvs])
    W = ca.vertcat(*[Jw @ qd for Jw in Jws])
    A = ca.jtimes(V, q, qd)
    Al = ca.jtimes(W, q, qd)
    Cqd = ca.SX.zeros(n)
    for m, (pw, Rw, wl, mu, inertia) in enumerate(pts):
        a = A[3 * m:3 * m + 3]
        om = W[3 * m:3 * m + 3]
        al = Al[3 * m:3 * m + 3]
        Iw = inertia * om
        Cqd = Cqd + wl * (mu * (Jvs[m].T @ a) + Jws[m].T @ (inertia * al + ca.cross(om, Iw)))
    return Symbols(q, qd, u, p, M, Cqd, G, K, D, H, T, Vg, Ve, ends, pts, sections, section_ends)


class HoldingPressures(NamedTuple):
    """Result of :meth:`Dynamics.holding_pressures`."""

    u: np.ndarray
    """Minimum-norm bellow pressures [Pa] with ``H u = G + K``."""
    within_range: bool
    """Whether all pressures lie in ``[p_min, p_max]``."""
    residual: float
    """``|H u - G - K|_inf`` (non-zero only if H cannot produce G + K, e.g. planar out-of-plane)."""


class Dynamics:
    """Compiled dynamics of one robot (use :func:`dynamics` to get a cached instance).

    CasADi functions (inputs always named and in the order q, qd, u, p,
    each function taking only those it uses):

    ``M(q,p)``, ``Ma(q,a,p)`` (``M a`` without forming M, :func:`mass_times`),
    ``C(q,qd,p)`` (matrix), ``Cqd(q,qd,p)`` (the vector C q'), ``G(q,p)``, ``K(q,p)``, ``D(qd,p)``, ``H(p)``, ``T(q,qd,p)`` (kinetic),
    ``V(q,p)`` (gravity + elastic), ``Vg(q,p)``, ``Ve(q,p)``,
    ``energy(q,qd,p)``, ``qdd(q,qd,u,p)`` (forward dynamics, linear solve
    with M, no inverse), ``ode(x,u,p)`` with ``x = (q, qd)``.
    """

    def __init__(self, robot: Robot, quadrature: int = 5, sections: int = 1):
        self.robot = robot
        self.quadrature = quadrature
        self.sections = sections
        self.n = n_dof(robot, sections)
        self.nu = 3 * robot.n_segments
        self.p0 = param_values(robot)
        S = build_symbols(robot, quadrature, sections)
        self.sym = S
        q, qd, u, p = S.q, S.qd, S.u, S.p
        n = self.n
        rhs = S.H @ u - S.Cqd - S.G - S.K - S.D
        acc = ca.solve(S.M, rhs)
        V = S.Vg + S.Ve
        F = ca.Function
        self.M = F("M", [q, p], [S.M], ["q", "p"], ["M"])
        self.Cqd = F("Cqd", [q, qd, p], [S.Cqd], ["q", "qd", "p"], ["Cqd"])
        self.G = F("G", [q, p], [S.G], ["q", "p"], ["G"])
        self.K = F("K", [q, p], [S.K], ["q", "p"], ["K"])
        self.D = F("D", [qd, p], [S.D], ["qd", "p"], ["D"])
        self.H = F("H", [p], [S.H], ["p"], ["H"])
        self.T = F("T", [q, qd, p], [S.T], ["q", "qd", "p"], ["T"])
        self.V = F("V", [q, p], [V], ["q", "p"], ["V"])
        self.Vg = F("Vg", [q, p], [S.Vg], ["q", "p"], ["Vg"])
        self.Ve = F("Ve", [q, p], [S.Ve], ["q", "p"], ["Ve"])
        self.energy = F("energy", [q, qd, p], [S.T + V], ["q", "qd", "p"], ["E"])
        self.qdd = F("qdd", [q, qd, u, p], [acc], ["q", "qd", "u", "p"], ["qdd"])
        x = ca.vertcat(q, qd)
        self.ode = F("ode", [x, u, p], [ca.vertcat(qd, acc)], ["x", "u", "p"], ["xdot"])
        ends = ca.horzcat(*[e[0] for e in S.ends])
        self.fk = F("fk", [q, p], [S.ends[-1][0], S.ends[-1][1], ends],
                    ["q", "p"], ["p_tip", "R_tip", "ends"])

    # the Jacobians below cost most of the construction and many users never
    # need them (a run's loop, the FMU builder): built on first use
    @cached_property
    def ID(self) -> ca.Function:
        """``ID(q, v, a, p) = M a + C v + G`` without forming M (:func:`inverse_dynamics`)."""
        return inverse_dynamics(self.robot, self.quadrature, self.sym)

    @cached_property
    def Ma(self) -> ca.Function:
        """``Ma(q, a, p) = M(q) a`` without forming M (:func:`mass_times`)."""
        return mass_times(self.robot, self.quadrature, self.sym, self.ID)

    @cached_property
    def C(self) -> ca.Function:
        """``C(q, qd, p)``, the Coriolis matrix (Christoffel symbols)."""
        S, n = self.sym, self.n
        J = ca.jacobian(S.M @ S.qd, S.q)
        Mdot = ca.reshape(ca.jacobian(ca.vec(S.M), S.q) @ S.qd, n, n)
        return ca.Function("C", [S.q, S.qd, S.p], [0.5 * (Mdot + J - J.T)],
                           ["q", "qd", "p"], ["C"])

    @cached_property
    def _static(self) -> ca.Function:
        S = self.sym
        return ca.Function("static", [S.q, S.u, S.p], [S.G + S.K - S.H @ S.u,
                                                       ca.jacobian(S.G + S.K, S.q)],
                           ["q", "u", "p"], ["F", "dF"])

    @cached_property
    def _lin(self) -> ca.Function:
        S = self.sym
        x = ca.vertcat(S.q, S.qd)
        f = ca.vertcat(S.qd, ca.solve(S.M, S.H @ S.u - S.Cqd - S.G - S.K - S.D))
        return ca.Function("lin", [x, S.u, S.p], [ca.jacobian(f, x), ca.jacobian(f, S.u)],
                           ["x", "u", "p"], ["A", "B"])

    # ---- numpy helpers ---------------------------------------------------
    def _p(self, p):
        return self.p0 if p is None else np.asarray(p, float)

    def mass_matrix(self, q, p=None) -> np.ndarray:
        """M(q) (n, n)."""
        return np.asarray(self.M(q, self._p(p)))

    def coriolis_matrix(self, q, qd, p=None) -> np.ndarray:
        """C(q, q') (n, n) (Christoffel symbols)."""
        return np.asarray(self.C(q, qd, self._p(p)))

    def coriolis(self, q, qd, p=None) -> np.ndarray:
        """The vector C(q, q') q' (n,)."""
        return np.asarray(self.Cqd(q, qd, self._p(p))).ravel()

    def gravity(self, q, p=None) -> np.ndarray:
        """G(q) = dV_g/dq (n,)."""
        return np.asarray(self.G(q, self._p(p))).ravel()

    def stiffness(self, q, p=None) -> np.ndarray:
        """K(q) = dU_e/dq (n,)."""
        return np.asarray(self.K(q, self._p(p))).ravel()

    def damping(self, qd, p=None) -> np.ndarray:
        """D = R q' (n,)."""
        return np.asarray(self.D(qd, self._p(p))).ravel()

    def input_matrix(self, p=None) -> np.ndarray:
        """H (n, 3N): tau = H u, u the bellow pressures [Pa]."""
        return np.asarray(self.H(self._p(p)))

    def kinetic_energy(self, q, qd, p=None) -> float:
        return float(self.T(q, qd, self._p(p)))

    def potential_energy(self, q, p=None) -> float:
        """Gravity + elastic potential [J]."""
        return float(self.V(q, self._p(p)))

    def total_energy(self, q, qd, p=None) -> float:
        return float(self.energy(q, qd, self._p(p)))

    def acceleration(self, q, qd, u, p=None) -> np.ndarray:
        """Forward dynamics q'' (n,)."""
        return np.asarray(self.qdd(q, qd, u, self._p(p))).ravel()

    def tip(self, q, p=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Tip position (3,), tip rotation (3,3), segment ends (N,3) on the exact arc."""
        pt, R, E = self.fk(q, self._p(p))
        return np.asarray(pt).ravel(), np.asarray(R), np.asarray(E).T

    # ---- statics, linearisation ----------------------------------------
    def equilibrium(self, u, p=None, q0=None, tol: float = 1e-10, max_iter: int = 100,
                    continuation: int = 8) -> np.ndarray:
        """Static configuration with ``G(q) + K(q) = H u``.

        Damped Newton (exact CasADi Jacobian), followed from the straight pose
        (or ``q0``) along ``lam u``, ``lam = 1/continuation .. 1``, so that the
        branch connected to the unloaded pose is found even where gravity
        makes the upright robot's statics non-unique.  Raises
        :class:`SoftPCCError` if no equilibrium is found.
        """
        p = self._p(p)
        u = np.asarray(u, float)
        q = np.zeros(self.n) if q0 is None else np.array(q0, float)
        steps = max(1, int(continuation))
        for lams in (np.linspace(1.0 / steps, 1.0, steps), np.linspace(0.02, 1.0, 50)):
            qk = q.copy()
            for lam in lams:
                ok, qk = self._newton(qk, lam * u, p, tol, max_iter)
                if not ok:
                    break
            if ok:
                return qk
        raise SoftPCCError("static equilibrium not found for the given pressures "
                           "(the robot may buckle or the pressures are out of reach)")

    def _newton(self, q, u, p, tol, max_iter):
        h = np.abs(self.input_matrix(p)).max(axis=1)
        if self.sections > 1:  # deviation rows have no pressure force: their component's mean row
            k = 2 if self.robot.planar else 3
            idx = np.arange(self.n)
            h = h[(idx // (k * self.sections)) * (k * self.sections) + idx % k]
        scale = np.maximum(h, 1e-30) * 1e3  # residual scale ~ 1 kPa
        for _ in range(max_iter):
            F, dF = self._static(q, u, p)
            F = np.asarray(F).ravel()
            dF = np.asarray(dF)
            f0 = np.max(np.abs(F) / scale)
            if f0 < tol:
                return True, q
            try:
                dq = -np.linalg.solve(dF, F)
            except np.linalg.LinAlgError:
                return False, q
            t = 1.0
            while t > 1e-4:
                qn = q + t * dq
                Fn = np.asarray(self._static(qn, u, p)[0]).ravel()
                if np.all(np.isfinite(Fn)) and np.max(np.abs(Fn) / scale) < (1 - 1e-4 * t) * f0:
                    break
                t /= 2
            else:
                return False, q
            q = qn
        F = np.asarray(self._static(q, u, p)[0]).ravel()
        return bool(np.max(np.abs(F) / scale) < 1e3 * tol), q

    def holding_pressures(self, q, p=None) -> HoldingPressures:
        """Minimum-norm pressures ``u = H^+ (G(q) + K(q))`` that hold ``q`` statically."""
        p = self._p(p)
        H = self.input_matrix(p)
        tau = self.gravity(q, p) + self.stiffness(q, p)
        u = np.linalg.pinv(H) @ tau
        inside = bool(np.all(u >= self.robot.p_min) and np.all(u <= self.robot.p_max))
        res = float(np.max(np.abs(H @ u - tau)))
        return HoldingPressures(u, inside, res)

    def linearise(self, q0, qd0, u0, p=None) -> tuple[np.ndarray, np.ndarray]:
        """``A = df/dx``, ``B = df/du`` of ``x' = f(x, u)``, ``x = (q, q')`` at a point."""
        x0 = np.concatenate([np.asarray(q0, float), np.asarray(qd0, float)])
        A, B = self._lin(x0, np.asarray(u0, float), self._p(p))
        return np.asarray(A), np.asarray(B)


@lru_cache(maxsize=32)
def dynamics(robot: Robot, quadrature: int = 5, sections: int = 1) -> Dynamics:
    """The (cached) :class:`Dynamics` of a robot (``sections`` per segment, :func:`build_symbols`)."""
    return Dynamics(robot, quadrature, sections)


def inverse_dynamics(robot: Robot, quadrature: int = 5, S: Symbols | None = None) -> ca.Function:
    """``ID(q, v, a, p) -> M(q) a + C(q, v) v + G(q)`` without forming M (SX).

    Point accelerations and section angular accelerations come from forward
    directional derivatives, the projection ``sum Jv^T f + Jw^T tau`` from one
    reverse sweep (the virtual work of frozen forces): the cost is a few
    evaluations of the backbone, independent of the number of coordinates.
    """
    S = S or build_symbols(robot, quadrature)
    q, p = S.q, S.p
    n = S.q.numel()
    v = ca.SX.sym("v", n)
    a = ca.SX.sym("a", n)
    g = _gravity_par(p, robot.n_segments)
    npt = len(S.pts)
    P = ca.vertcat(*[pt[0] for pt in S.pts])
    Rv = ca.vertcat(*[ca.vec(pt[1]) for pt in S.pts])
    Pd = ca.jtimes(P, q, v)
    Pdd = ca.jtimes(Pd, q, v) + ca.jtimes(P, q, a)
    Rd = ca.jtimes(Rv, q, v)
    Ra = ca.jtimes(Rv, q, a)

    def vee_rt(m, dR):  # vee(R_m^T dR_m), dR stacked vec (column-major)
        R = S.pts[m][1]
        d = dR[9 * m:9 * m + 9]
        return ca.vertcat(ca.dot(R[:, 2], d[3:6]), ca.dot(R[:, 0], d[6:9]), ca.dot(R[:, 1], d[0:3]))

    Om = ca.vertcat(*[vee_rt(m, Rd) for m in range(npt)])
    Al = ca.jtimes(Om, q, v) + ca.vertcat(*[vee_rt(m, Ra) for m in range(npt)])
    F, Tq = [], []
    ez = ca.DM([0, 0, 1])
    for m, (pw, Rw, wl, mu, inertia) in enumerate(S.pts):
        om = Om[3 * m:3 * m + 3]
        F.append(wl * mu * (Pdd[3 * m:3 * m + 3] + g * ez))
        Tq.append(wl * (inertia * Al[3 * m:3 * m + 3] + ca.cross(om, inertia * om)))
    # virtual work of frozen forces/torques: gradient gives sum Jv^T f + Jw^T tau
    Fs = ca.SX.sym("F", 3 * npt)
    Ts = ca.SX.sym("T", 3 * npt)
    Rb = ca.SX.sym("Rbar", 9 * npt)
    s = ca.dot(Fs, P)
    for m in range(npt):
        Rbar = ca.reshape(Rb[9 * m:9 * m + 9], 3, 3)
        R = S.pts[m][1]
        Wm = Rbar.T @ R
        s = s + ca.dot(Ts[3 * m:3 * m + 3], ca.vertcat(Wm[2, 1], Wm[0, 2], Wm[1, 0]))
    proj = ca.Function("proj", [q, p, Fs, Ts, Rb], [ca.gradient(s, q)])
    Q = proj(q, p, ca.vertcat(*F), ca.vertcat(*Tq), Rv)
    return ca.Function("ID", [q, v, a, p], [Q], ["q", "v", "a", "p"], ["tau"])


def mass_times(robot: Robot, quadrature: int = 5, S: Symbols | None = None,
               ID: ca.Function | None = None) -> ca.Function:
    """``Ma(q, a, p) -> M(q) a`` without forming ``M`` (SX, common subexpressions eliminated).

    :func:`inverse_dynamics` at zero velocity and zero gravity: one forward
    sweep of the backbone along ``a`` and one reverse sweep (about 60 % of
    the operations of ``M`` itself for three segments), for laws that need
    ``M`` only applied to a vector.
    """
    S = S or build_symbols(robot, quadrature)
    ID = ID or inverse_dynamics(robot, quadrature, S)
    n = S.q.numel()
    a = ca.SX.sym("a", n)
    p_g0 = ca.vertcat(S.p[:-1], 0)  # gravity is the last parameter (param_vars)
    return ca.Function("Ma", [S.q, a, S.p], [ca.cse(ID(S.q, ca.SX.zeros(n), a, p_g0))],
                       ["q", "a", "p"], ["Ma"])
