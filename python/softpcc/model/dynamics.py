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

Integrator of the plant model
-----------------------------
:func:`plant_model` provides ``step(x, u, p, h)``: one implicit-midpoint step
(symplectic, A-stable) of ``x = (q, v)``::

    q1 - q0 - h v_m = 0
    M(q_m)(v1 - v0) - h (H u - C(q_m, v_m) v_m - G(q_m) - K(q_m) - R v_m) = 0

with ``q_m = (q0+q1)/2``, ``v_m = (v0+v1)/2``.  The first equation is
eliminated exactly (``q_m = q0 + h/4 (v0 + v1)``), the second is solved for
``v1`` by a fixed number of Newton iterations (an MX graph calling the SX
functions of :func:`plant_parts`: inverse dynamics, mass matrix, a generic
QR factorisation and solve of :func:`dense_solvers`: plain arithmetic, so it
code-generates, each function once).  No ``M^-1`` is formed.
"""

from __future__ import annotations

import math
from functools import cached_property, lru_cache
from typing import NamedTuple

import casadi as ca
import numpy as np

from softpcc.model import kinematics as kin
from softpcc.errors import SoftPCCError
from softpcc.model.symbolic import SymbolicModel, Var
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


def _vee(S):
    return ca.vertcat(S[2, 1], S[0, 2], S[1, 0])


def _quat_from_R(R):
    """Unit quaternion (w, x, y, z) of a rotation matrix, Shepperd's method, w >= 0."""
    r00, r11, r22 = R[0, 0], R[1, 1], R[2, 2]
    tr = r00 + r11 + r22
    tiny = 1e-300

    def s_of(a):
        return 2 * ca.sqrt(ca.fmax(a, tiny))

    s0 = s_of(1 + tr)
    q0 = ca.vertcat(s0 / 4, (R[2, 1] - R[1, 2]) / s0, (R[0, 2] - R[2, 0]) / s0, (R[1, 0] - R[0, 1]) / s0)
    s1 = s_of(1 + r00 - r11 - r22)
    q1 = ca.vertcat((R[2, 1] - R[1, 2]) / s1, s1 / 4, (R[0, 1] + R[1, 0]) / s1, (R[0, 2] + R[2, 0]) / s1)
    s2 = s_of(1 + r11 - r00 - r22)
    q2 = ca.vertcat((R[0, 2] - R[2, 0]) / s2, (R[0, 1] + R[1, 0]) / s2, s2 / 4, (R[1, 2] + R[2, 1]) / s2)
    s3 = s_of(1 + r22 - r00 - r11)
    q3 = ca.vertcat((R[1, 0] - R[0, 1]) / s3, (R[0, 2] + R[2, 0]) / s3, (R[1, 2] + R[2, 1]) / s3, s3 / 4)
    big = ca.fmax(ca.fmax(r00, r11), r22)
    q = ca.if_else(tr >= big, q0,
                   ca.if_else(r00 >= ca.fmax(r11, r22), q1,
                              ca.if_else(r11 >= r22, q2, q3)))
    return ca.if_else(q[0] < 0, -q, q)


def _rpy_from_R(R):
    """Roll-pitch-yaw, ZYX convention (R = Rz(yaw) Ry(pitch) Rx(roll))."""
    roll = ca.atan2(R[2, 1], R[2, 2])
    pitch = ca.atan2(-R[2, 0], ca.sqrt(R[0, 0] ** 2 + R[1, 0] ** 2))
    yaw = ca.atan2(R[1, 0], R[0, 0])
    return ca.vertcat(roll, pitch, yaw)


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

    ``q`` is the model's coordinate vector (layout of :func:`state_names`:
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


# ---------------------------------------------------------------------------
# the plant model for the FMU builder
# ---------------------------------------------------------------------------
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


def dense_solvers(n: int) -> tuple[ca.Function, ca.Function, ca.Function]:
    """Generic ``n x n`` linear algebra as SX functions: ``(qr_factor, qr_solve, lin_solve)``.

    ``qr_factor(A) -> (Q, R)`` (CasADi's symbolic QR, ``R`` upper triangular),
    ``qr_solve(Q, R, b) -> A^-1 b`` (``Q^T b``, then back substitution) and
    ``lin_solve(A, b) -> A^-1 b`` (``casadi.solve`` on SX: QR, then back
    substitution).  Their entries are plain symbols, so the code is O(n^3)
    operations whatever the model; a model calls them on its own matrices
    from an MX graph instead of solving its (long) SX expressions
    symbolically, which would copy the model's expressions through the
    whole factorisation.
    """
    A = ca.SX.sym("A", n, n)
    Q, R = ca.qr(A)
    qr_factor = ca.Function("qr_factor", [A], [Q, R], ["A"], ["Q", "R"])
    Qs, Rs, b = ca.SX.sym("Q", n, n), ca.SX.sym("R", ca.Sparsity.upper(n)), ca.SX.sym("b", n)
    qr_solve = ca.Function("qr_solve", [Qs, Rs, b], [ca.solve(Rs, Qs.T @ b)],
                           ["Q", "R", "b"], ["x"])
    lin_solve = ca.Function("lin_solve", [A, b], [ca.solve(A, b)], ["A", "b"], ["x"])
    return qr_factor, qr_solve, lin_solve


class PlantParts(NamedTuple):
    """The SX functions the plant's step and ODE call (each generated once in C).

    ``ID(q, v, a, p)``: :func:`inverse_dynamics`; ``KD(q, v, u, p) = K + D - H u``;
    ``Mf(q, p) -> (M, dK/dq, dD/dq')``; the solvers of :func:`dense_solvers`.
    """

    S: Symbols
    ID: ca.Function
    KD: ca.Function
    Mf: ca.Function
    qr_factor: ca.Function
    qr_solve: ca.Function
    lin_solve: ca.Function


def plant_parts(robot: Robot, quadrature: int = 5, sections: int = 1,
                cse: bool = True, dyn: "Dynamics | None" = None) -> PlantParts:
    """Build the :class:`PlantParts` of a robot (``cse``: CasADi's common-subexpression elimination).

    ``dyn``: the robot's :class:`Dynamics` (same quadrature and sections), whose
    symbols and inverse dynamics are then reused instead of built again.
    """
    S = dyn.sym if dyn is not None else build_symbols(robot, quadrature, sections)
    tidy = ca.cse if cse else (lambda e: e)
    ID = dyn.ID if dyn is not None else inverse_dynamics(robot, quadrature, S)
    ins = [ID.sx_in(i) for i in range(ID.n_in())]
    ID = ca.Function("ID", ins, [tidy(ID(*ins))], ID.name_in(), ID.name_out())
    q, v, u, p = S.q, S.qd, S.u, S.p
    KD = ca.Function("KD", [q, v, u, p], [tidy(S.K + S.D - S.H @ u)], ["q", "v", "u", "p"], ["KD"])
    Mf = ca.Function("Mf", [q, p], [tidy(S.M), tidy(ca.jacobian(S.K, q)),
                                    ca.densify(ca.jacobian(S.D, v))],
                     ["q", "p"], ["M", "dK_dq", "dD_dv"])
    return PlantParts(S, ID, KD, Mf, *dense_solvers(n_dof(robot, sections)))


def plant_ode(robot: Robot, parts: PlantParts) -> ca.Function:
    """``ode(x, u, p) -> xdot``: ``q'' = M^-1 (H u - K - D - (C q' + G))`` as an MX graph.

    ``C q' + G`` is :func:`inverse_dynamics` at zero acceleration and ``M`` the
    mass matrix of ``Mf``; the solve is the generic :func:`dense_solvers` one,
    so generated code shares ``ID``, ``KD`` and ``Mf`` with the step.
    """
    n = parts.S.q.numel()
    x = ca.MX.sym("x", 2 * n)
    u, p = ca.MX.sym("u", parts.S.u.numel()), ca.MX.sym("p", parts.S.p.numel())
    q, v = x[:n], x[n:]
    M = parts.Mf(q, p)[0]
    rhs = -(parts.ID(q, v, ca.MX.zeros(n), p) + parts.KD(q, v, u, p))
    return ca.Function("ode", [x, u, p], [ca.vertcat(v, parts.lin_solve(M, rhs))],
                       ["x", "u", "p"], ["xdot"])


def implicit_midpoint(robot: Robot, n_newton: int = 3, quadrature: int = 5,
                      jacobian: str = "modified", cse: bool = True,
                      sections: int = 1, parts: PlantParts | None = None) -> ca.Function:
    """``step(x, u, p, h) -> (x_next, residual)``: one implicit-midpoint step (module docstring).

    The momentum residual ``r(v1) = h (ID(q_m, v_m, (v1 - v0)/h) + K(q_m) +
    R v_m - H u)`` (``= M(q_m)(v1 - v0) - h (H u - C v_m - G - K - R v_m)``)
    is evaluated by :func:`inverse_dynamics`, never forming ``M^-1``.

    The step is an MX graph over the SX functions of :class:`PlantParts` --
    the inverse dynamics, ``K + D - H u``, the mass matrix and the generic
    QR factorisation and solve -- so generated code holds one copy of each,
    called once per iteration, instead of ``n_newton + 1`` inlined copies of
    the residual and a QR factorisation written out over the mass matrix's
    expressions (BENCHMARKS.md, "Smaller generated code").

    Parameters
    ----------
    n_newton : int
        Newton iterations (fixed, unrolled); start from ``v1 = v0``.
    jacobian : {"modified", "once", "each"}
        Newton matrix.  "modified" (default): ``M(q_m) + h/2 R +
        h^2/4 dK/dq`` at the first iterate, i.e. the exact Jacobian without
        the (small, O(h |v| |dM/dq| / |M|) and O(h^2 g |d2z/dq2| / |M|))
        Coriolis and gravity-stiffness terms; factorised once (QR) and reused.
        "once": the exact CasADi Jacobian of ``r`` at the first iterate, reused.
        "each": the exact Jacobian at every iterate (full Newton).
    cse : bool
        Apply CasADi common-subexpression elimination to the SX functions.
    sections : int
        Sections per segment (:func:`build_symbols`).
    parts : PlantParts, optional
        The functions to call (:func:`plant_parts`; built here if not given).

    The ``residual`` output is ``max(|q1 - q0 - h v_m|_inf, h |r_i / M_ii|_inf)``
    at the result (``M`` at the first iterate): both in units of q; the second
    is the position error the remaining momentum residual would cause.
    """
    if n_newton < 1:
        raise SoftPCCError(f"n_newton must be >= 1, got {n_newton!r}")
    if jacobian not in ("modified", "once", "each"):
        raise SoftPCCError(f"jacobian must be 'modified', 'once' or 'each', got {jacobian!r}")
    P = parts or plant_parts(robot, quadrature, sections, cse)
    n = n_dof(robot, sections)
    x_ = ca.MX.sym("x", 2 * n)
    u_, p_, h_ = ca.MX.sym("u", P.S.u.numel()), ca.MX.sym("p", P.S.p.numel()), ca.MX.sym("h")
    q0_, v0_ = x_[:n], x_[n:]

    def resid(v1):
        qm, vm = q0_ + h_ / 4 * (v0_ + v1), (v0_ + v1) / 2
        return h_ * (P.ID(qm, vm, (v1 - v0_) / h_, p_) + P.KD(qm, vm, u_, p_))

    M0_, Kq0_, Dv_ = P.Mf(q0_ + h_ / 2 * v0_, p_)
    newton_matrix = _exact_newton_matrix(P, n) if jacobian != "modified" else None
    vk = v0_
    for it in range(n_newton):
        if it == 0 or jacobian == "each":
            Jk = (M0_ + h_ / 2 * Dv_ + h_ * h_ / 4 * Kq0_ if newton_matrix is None
                  else newton_matrix(vk, q0_, v0_, u_, p_, h_))
            Q_, R_ = P.qr_factor(Jk)
        vk = vk - P.qr_solve(Q_, R_, resid(vk))
    q_1 = q0_ + h_ / 2 * (v0_ + vk)
    r_q = q_1 - q0_ - h_ * (v0_ + vk) / 2
    M0_diag = ca.diag(M0_)
    resid_norm = ca.fmax(ca.mmax(ca.fabs(r_q)), ca.mmax(ca.fabs(h_ * resid(vk) / M0_diag)))
    return ca.Function("step", [x_, u_, p_, h_], [ca.vertcat(q_1, vk), resid_norm],
                       ["x", "u", "p", "h"], ["x_next", "residual"])


def _exact_newton_matrix(P: PlantParts, n: int) -> ca.Function:
    """``J(v1, q0, v0, u, p, h) = dr/dv1``, the exact Jacobian of the momentum residual (SX)."""
    q0, v0, u, p = P.S.q, P.S.qd, P.S.u, P.S.p
    h, v1 = ca.SX.sym("h"), ca.SX.sym("v1", n)
    qm, vm = q0 + h / 4 * (v0 + v1), (v0 + v1) / 2
    r = h * (P.ID(qm, vm, (v1 - v0) / h, p) + P.KD(qm, vm, u, p))
    return ca.Function("newton_matrix", [v1, q0, v0, u, p, h], [ca.jacobian(r, v1)])


def _state_vars(robot: Robot, sections: int) -> list[Var]:
    """The states' :class:`Var` in the order of :func:`state_names`."""
    out = []
    for name in state_names(robot, sections):
        dot = name.endswith("_dot")
        parts = name.removesuffix("_dot").split(".")
        seg, comp = parts[0][3:], parts[-1].removesuffix("_dev")
        desc = _COMP_DESC[comp]
        if len(parts) == 3:
            desc = f"deviation of section {parts[1][3:]}'s {desc} from the segment mean"
        elif sections > 1:
            desc = f"mean over the sections of the {desc}"
        out.append(Var(name, _COMP_UNIT[comp][int(dot)],
                       ("rate of " if dot else "") + desc + f" of segment {seg}", 0.0))
    return out


def _section_outputs(robot: Robot, S: Symbols) -> tuple[list[Var], list]:
    """Extra outputs of a sectioned plant: every section's strain, curvatures and end point."""
    n = S.sections
    if n == 1:
        return [], []
    comps = _COMP[:2] if robot.planar else _COMP
    qs = ca.mtimes(ca.DM(section_map(robot, n)), S.q)
    names, exprs = [], [qs]
    for i in range(1, robot.n_segments + 1):
        for j in range(1, n + 1):
            names += [Var(f"seg{i}.sec{j}.{c}", _COMP_UNIT[c][0],
                          f"{_COMP_DESC[c][0].upper()}{_COMP_DESC[c][1:]} of section {j} of "
                          f"segment {i} [{_COMP_UNIT[c][0]}]", 0.0) for c in comps]
    for i in range(1, robot.n_segments + 1):
        for j in range(1, n + 1):
            names += [Var(f"seg{i}.sec{j}.end.{c}", "m",
                          f"End of section {j} of segment {i}, world {c} [m]", 0.0) for c in "xyz"]
    exprs += [e[0] for e in S.section_ends]
    return names, exprs


def plant_model(robot: Robot, n_newton: int = 3, quadrature: int = 5,
                default_step: float = 4e-3, jacobian: str = "modified",
                sections: int = 1) -> SymbolicModel:
    """The PCC plant as a :class:`~softpcc.model.symbolic.SymbolicModel` (FMU builder contract).

    States ``x = (q, q')`` named by :func:`state_names`; inputs the bellow
    pressures (:func:`input_names`, Pa, 3 per segment also planar); parameters
    :func:`param_vars`.  Outputs, in order:

    * ``q.<state>`` for every state, positions and rates (copies of the states,
      e.g. ``q.seg1.eps``, ``q.seg1.eps_dot``),
    * ``tip.x, tip.y, tip.z`` [m] (exact arc),
    * ``tip.R11 .. tip.R33`` rotation matrix row-major,
    * ``tip.qw, tip.qx, tip.qy, tip.qz`` unit quaternion (w >= 0),
    * ``tip.roll, tip.pitch, tip.yaw`` ZYX Euler angles [rad],
    * ``tip.wx, tip.wy, tip.wz`` angular velocity in the world frame [rad/s],
    * ``seg<i>.end.x/y/z`` every segment end (camera markers) [m].

    ``sections > 1`` gives the higher-fidelity plant of
    :func:`softpcc.model.sections.sections_plant_model` (``quadrature`` nodes
    per section), whose ``seg<i>.eps, seg<i>.kx ..`` states are the segment
    means (so a master sets and reads them as for the PCC plant) and which
    also outputs ``seg<i>.sec<j>.eps/kx/ky`` and ``seg<i>.sec<j>.end.x/y/z``.
    """
    dyn = dynamics(robot, quadrature, sections)
    S = dyn.sym
    n = dyn.n
    q, qd, u, p = S.q, S.qd, S.u, S.p
    x = ca.vertcat(q, qd)
    snames = state_names(robot, sections)
    states = _state_vars(robot, sections)
    inputs = tuple(Var(nm, "Pa", f"Gauge pressure of bellow {nm[-1]} of segment "
                       f"{nm[3:nm.index('.')]} [Pa] (from the regulator)",
                       0.0, robot.p_min, robot.p_max) for nm in input_names(robot))
    params = param_vars(robot)
    p_tip, R_tip = S.ends[-1]
    Rdot = ca.reshape(ca.jtimes(ca.vec(R_tip), q, qd), 3, 3)
    w_world = _vee(Rdot @ R_tip.T)
    ends = ca.vertcat(*[e[0] for e in S.ends])
    sec_vars, sec_exprs = _section_outputs(robot, S)
    y = ca.vertcat(q, qd, p_tip, ca.vec(R_tip.T), _quat_from_R(R_tip), _rpy_from_R(R_tip),
                   w_world, ends, *sec_exprs)
    outs = [Var("q." + s, st.unit, f"{st.description[0].upper()}{st.description[1:]} "
                f"[{st.unit}] (the state {s})", 0.0) for s, st in zip(snames, states)]
    outs += [Var(f"tip.{c}", "m", f"Tip position, world {c} [m] (exact arc)", 0.0) for c in "xyz"]
    outs += [Var(nm, "1", f"Tip rotation matrix (world from tip), entry ({nm[-2]},{nm[-1]}) [1]", 0.0)
             for nm in tip_rotation_names()]
    outs += [Var(f"tip.q{c}", "1", f"Tip orientation quaternion, {c} [1] (w >= 0)", 0.0)
             for c in "wxyz"]
    outs += [Var(f"tip.{c}", "rad", f"Tip {c} [rad] (ZYX: R = Rz(yaw) Ry(pitch) Rx(roll))", 0.0)
             for c in ("roll", "pitch", "yaw")]
    outs += [Var(nm, "rad/s", f"Tip angular velocity, world {nm[-1]} [rad/s]", 0.0)
             for nm in tip_angular_velocity_names()]
    outs += [Var(nm, "m", f"End of segment {nm[3:nm.index('.')]}, world {nm[-1]} [m] (camera "
                 "marker)", 0.0) for nm in segment_end_names(robot.n_segments)]
    outs += sec_vars
    # start values of outputs at the straight rest pose
    y0 = np.asarray(ca.Function("y0", [x, u, p], [y])(np.zeros(2 * n), np.zeros(3 * robot.n_segments),
                                                        dyn.p0)).ravel()
    outs = [Var(o.name, o.unit, o.description, float(v)) for o, v in zip(outs, y0)]
    outs[:2 * n] = [Var(o.name, o.unit, o.description, 0.0) for o in outs[:2 * n]]
    # the ODE and the step call the same functions (generated once in C)
    parts = plant_parts(robot, quadrature, sections, dyn=dyn)
    ode = plant_ode(robot, parts)
    output = ca.Function("output", [x, u, p], [y], ["x", "u", "p"], ["y"])
    step = implicit_midpoint(robot, n_newton=n_newton, quadrature=quadrature, jacobian=jacobian,
                             sections=sections, parts=parts)
    kind = "PCC" if sections == 1 else f"piecewise-constant-strain ({sections} sections per segment)"
    return SymbolicModel(
        name=f"softpcc_plant_{robot.layout}" + (f"_{robot.base}" if robot.base != "up" else "")
        + (f"_s{sections}" if sections > 1 else ""),
        description=(f"extensible {kind} soft robot, {robot.n_segments} segment(s), "
                     f"{'planar' if robot.planar else 'spatial'}, base {robot.base}"),
        states=tuple(states), inputs=inputs, parameters=params, outputs=tuple(outs),
        ode=ode, output=output, step=step, output_depends_on_input=False,
        default_step=default_step,
        meta={"n_newton": n_newton, "quadrature": quadrature, "jacobian": jacobian,
              **({"sections": sections} if sections > 1 else {}),
              "integrator": "implicit midpoint, Newton (fixed iterations), QR solve",
              "residual": "max(|q1-q0-h vm|, h |r_i/M_ii|), units of q; "
                          "flag a failed step above ~1e-6",
              "residual_tol": 1e-6,
              # a step whose residual exceeds this is halved by the FMU: 1e-5 (units of
              # q) lies well below the 4 ms midpoint step's own error, and above the
              # worst residual of its 3 modified-Newton iterations in an undamped swing
              # (3.4e-6; with 1e-6, 18 % of such steps were halved and energy decayed)
              "step_tol": 1e-5,
              "state_names": snames},
    )
