"""The higher-fidelity "sections" plant: each segment a chain of constant-strain sections.

The PCC plant (:func:`softpcc.model.plant.plant_model`) gives every
segment one strain and one curvature vector.  Under gravity or a tip load a
real segment bends non-uniformly; this module's plant divides each segment
into ``n`` sections of equal rest length, each with its own ``(eps, kx, ky)``
(a piecewise-constant-strain discretisation of the extensible rod, ref. [29]
and Renda et al.'s PCS model), chained exactly like segments.

It is the same model, not a second copy: :func:`softpcc.model.dynamics.build_symbols`
with ``sections = n``.  Per section, the law is the segment's (REFERENCE §5)
per unit rest length -- ``1/n`` of the segment's elastic energy at the
section's strain and at the bending angle ``L0 |k|`` the whole segment would
have at the section's curvature, ``1/n`` of its damping and of its bellows'
virtual work (the three bellows of a segment run along all of its sections,
so its pressures act on every section).  Hence:

* ``n = 1`` is the PCC plant (same expressions, same FMU variables);
* with all sections equal (the deviation states zero) energy, damping and
  pressure forces are the PCC segment's, and the dynamics projected on equal
  sections (Galerkin) are the PCC dynamics (``tests/test_sections.py``).

Coordinates: per segment the means over its sections (named as the PCC
states, ``seg<i>.eps, seg<i>.kx, seg<i>.ky``: a master sets the start pose
and reads ``q.seg<i>.eps ..`` exactly as for the PCC plant), then the
deviations of sections ``1 .. n-1`` from the mean
(:func:`softpcc.model.dynamics.section_basis`).  The mean strain is the
segment's length change over ``L0`` exactly; the mean curvature is its
bending angle over ``L0`` exactly for a planar robot (and to second order in
the sections' angles in space).
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from softpcc.errors import SoftPCCError
from softpcc.model import dynamics as dy
from softpcc.model import plant as plant_mod
from softpcc.model.robot import Robot
from softpcc.model.symbolic import SymbolicModel

MAX_SECTIONS = 50
"""Largest number of sections per segment accepted (beyond it code generation is slow)."""

_NODES_PER_SEGMENT = 5
"""Gauss nodes per segment of the PCC plant; the sections plant spreads them over the sections."""


def default_quadrature(sections: int) -> int:
    """Gauss nodes per section: 5 for one section, else ``max(2, ceil(5/n))``.

    Within a section the backbone is an arc of angle ``beta/n``; two nodes
    integrate its mass matrix and gravity to a relative error of order
    ``(beta/n)^4 / 4320``, below 1e-6 for ``beta/n < 0.25`` rad.
    """
    _check(sections)
    if sections == 1:
        return _NODES_PER_SEGMENT
    return max(2, math.ceil(_NODES_PER_SEGMENT / sections))


def _check(sections) -> None:
    if not isinstance(sections, (int, np.integer)) or not 1 <= sections <= MAX_SECTIONS:
        raise SoftPCCError(f"sections = {sections!r}: must be an integer in [1, {MAX_SECTIONS}]")


def sections_dynamics(robot: Robot, sections: int, quadrature: int | None = None) -> dy.Dynamics:
    """The (cached) :class:`~softpcc.model.dynamics.Dynamics` of the sections plant.

    Its coordinates are those of :func:`softpcc.model.names.state_names`
    with ``sections``; :func:`equal_sections` and :func:`section_values` map
    to and from the PCC coordinates and the per-section values.
    """
    _check(sections)
    return dy.dynamics(robot, quadrature or default_quadrature(sections), int(sections))


def sections_plant_model(robot: Robot, sections: int, n_newton: int = 3,
                         quadrature: int | None = None, default_step: float = 4e-3,
                         jacobian: str = "modified") -> SymbolicModel:
    """The sections plant as a :class:`~softpcc.model.symbolic.SymbolicModel`.

    Same contract as :func:`softpcc.model.plant.plant_model` -- same
    inputs (bellow pressures), parameters (the segments' law, unchanged),
    tip-pose and segment-end outputs, and ``q.seg<i>.eps ..`` outputs (the
    segment means) -- plus the deviation states ``seg<i>.sec<j>.eps_dev ..``
    and the outputs ``seg<i>.sec<j>.eps/kx/ky`` and ``seg<i>.sec<j>.end.x/y/z``.
    :func:`softpcc.fmi.build.build_plant_fmu` exports it unchanged.

    Parameters
    ----------
    robot : Robot
    sections : int
        Sections per segment, 1 .. :data:`MAX_SECTIONS` (1: the PCC plant).
    quadrature : int, optional
        Gauss nodes per section (default :func:`default_quadrature`).
    n_newton, default_step, jacobian
        As for :func:`softpcc.model.plant.plant_model`.
    """
    _check(sections)
    model = plant_mod.plant_model(robot, n_newton=n_newton,
                                  quadrature=quadrature or default_quadrature(sections),
                                  default_step=default_step, jacobian=jacobian,
                                  sections=int(sections))
    if sections == 1:
        return model
    lam = fastest_eigenvalue(model)
    note = (f"; stiff: fastest eigenvalue {lam:.2g} /s at rest (the sections' deviation "
            f"modes), so model exchange needs an implicit solver (CVODE BDF) -- explicit "
            f"Euler is stable only for h < {2 / abs(lam):.1e} s; co-simulation integrates "
            f"with its implicit midpoint step at h_max = {default_step:g} s")
    return replace(model, description=model.description + note,
                   meta={**model.meta, "fastest_eigenvalue": lam})


def fastest_eigenvalue(model) -> float:
    """The most negative real part of the eigenvalues of ``d ode / d x`` at the rest state
    (zero states and pressures, the nominal parameters) [1/s]: the plant's stiffness."""
    import casadi as ca

    nx, nu = len(model.states), len(model.inputs)
    x = ca.MX.sym("x", nx)
    p0 = np.array([v.start for v in model.parameters])
    t = (0.0,) if model.time_input else ()  # at rest: no disturbance acts
    jac = ca.Function("jac_x", [x], [ca.jacobian(model.ode(x, np.zeros(nu), p0, *t), x)])
    return float(np.linalg.eigvals(np.array(jac(np.zeros(nx)))).real.min())


def embedding(robot: Robot, sections: int) -> np.ndarray:
    """Matrix ``E`` (n_sections_dof x n_pcc_dof): PCC coordinates to equal sections.

    ``E q_pcc`` puts every segment's ``(eps, kx, ky)`` in its mean and zero
    deviations; ``E^T M E`` etc. are the sections model restricted to equal
    sections.
    """
    _check(sections)
    k = 2 if robot.planar else 3
    E = np.zeros((dy.n_dof(robot, sections), dy.n_dof(robot)))
    for i in range(robot.n_segments):
        E[k * sections * i:k * sections * i + k, k * i:k * i + k] = np.eye(k)
    return E


def equal_sections(robot: Robot, sections: int, q_pcc) -> np.ndarray:
    """The sections coordinates of a PCC configuration (all sections of a segment equal)."""
    return embedding(robot, sections) @ np.asarray(q_pcc, float)


def section_values(robot: Robot, sections: int, q) -> np.ndarray:
    """Every section's ``(eps, kx[, ky])``, shape ``(N, sections, k)``, from coordinates ``q``."""
    k = 2 if robot.planar else 3
    qs = dy.section_map(robot, sections) @ np.asarray(q, float)
    return qs.reshape(robot.n_segments, sections, k)


def section_coordinates(robot: Robot, sections: int, values) -> np.ndarray:
    """Inverse of :func:`section_values`: coordinates ``q`` from ``(N, sections, k)`` values."""
    qs = np.asarray(values, float).reshape(-1)
    return np.linalg.solve(dy.section_map(robot, sections), qs)
