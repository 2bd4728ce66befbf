"""The plant's disturbances (payload, push, leak) against independent truths.

The truths use only the robot's energies and forward kinematics
(``Dynamics.V``, ``Dynamics.tip``), never the disturbance's own Jacobian
terms: a static equilibrium under a tip force ``f`` minimises
``V(q) - f . p_tip(q)``, one under a payload ``m`` minimises
``V(q) + m g z_tip(q)`` (found by SciPy from finite differences), and the
payload's inertia is ``m J^T J`` with ``J`` the finite-difference Jacobian of
``p_tip``.  The plant FMU is checked to apply the schedule itself.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import minimize, root

from softpcc.model import plant as plant_mod
from softpcc.model.dynamics import dynamics
from softpcc.model.names import DISTURBANCE_PARAMETERS, disturbance_names
from softpcc.model.robot import make_robot

ROBOT = make_robot(1)
U = np.array([8e3, -3e3, 2e3])  # Pa: a bent static pose


@pytest.fixture(scope="module")
def model():
    return plant_mod.plant_model(ROBOT)


def _dist(**kw) -> np.ndarray:
    d = {row[0]: row[3] for row in DISTURBANCE_PARAMETERS}
    d.update({f"dist.{k}": v for k, v in kw.items()})
    return np.array([d[n] for n in disturbance_names()])


def _pf(**kw) -> np.ndarray:
    return np.concatenate([dynamics(ROBOT).p0, _dist(**kw)])


def _model_equilibrium(model, pf, t, u=U) -> np.ndarray:
    """q with the model's acceleration zero at rest (its own forces)."""
    dyn = dynamics(ROBOT)
    n = dyn.n
    acc = lambda q: np.asarray(model.ode(np.r_[q, np.zeros(n)], u, pf, t)).ravel()[n:]
    sol = root(acc, dyn.equilibrium(u), tol=1e-13)
    assert sol.success, sol.message
    return sol.x


def _energy_minimum(extra, u=U) -> np.ndarray:
    """argmin of V(q) - u . (H^T q) + extra(q) by SciPy (finite-difference gradients)."""
    dyn = dynamics(ROBOT)
    H = dyn.input_matrix()
    scale = np.array([1.0, 10.0, 10.0])  # eps ~ 1e-2, curvatures ~ 1 1/m
    obj = lambda z: 1e3 * (dyn.potential_energy(z / scale) - (H @ u) @ (z / scale) + extra(z / scale))
    res = minimize(obj, dyn.equilibrium(u) * scale, method="BFGS", options={"gtol": 1e-10})
    return res.x / scale


def test_push_static_deflection_is_the_potential_minimum(model):
    f = np.array([0.05, -0.02, 0.03])
    pf = _pf(push_force_x=f[0], push_force_y=f[1], push_force_z=f[2], push_t=1.0, push_duration=2.0)
    dyn = dynamics(ROBOT)
    q_push = _model_equilibrium(model, pf, 1.5)
    q_true = _energy_minimum(lambda q: -f @ dyn.tip(q)[0])
    tip = lambda q: dyn.tip(q)[0]
    moved = np.linalg.norm(tip(q_push) - tip(dyn.equilibrium(U)))
    assert moved > 1e-3  # the push moves the tip by millimetres ...
    assert np.linalg.norm(tip(q_push) - tip(q_true)) < 1e-3 * moved  # ... where the energy says
    # outside the window the push does nothing
    for t in (0.99, 3.0):
        assert np.allclose(_model_equilibrium(model, pf, t), dyn.equilibrium(U), atol=1e-10)


def test_payload_static_sag_is_the_potential_minimum(model):
    m = 0.5 * ROBOT.segments[0].mass
    dyn = dynamics(ROBOT)
    pf = _pf(payload_mass=m, payload_t=5.0)
    q_pay = _model_equilibrium(model, pf, 5.0)
    q_true = _energy_minimum(lambda q: m * ROBOT.gravity * dyn.tip(q)[0][2])
    tip = lambda q: dyn.tip(q)[0]
    sag = np.linalg.norm(tip(q_pay) - tip(dyn.equilibrium(U)))
    assert sag > 1e-3
    assert np.linalg.norm(tip(q_pay) - tip(q_true)) < 1e-3 * sag
    assert np.allclose(_model_equilibrium(model, pf, 4.999), dyn.equilibrium(U), atol=1e-10)


def test_payload_inertia_is_a_point_mass_at_the_tip(model):
    """M_total - M = m J^T J, J by central differences of the tip position."""
    m = 0.01
    dyn = dynamics(ROBOT)
    q = dyn.equilibrium(U)
    n = dyn.n
    J = np.empty((3, n))
    for j in range(n):
        e = np.zeros(n)
        e[j] = 1e-6
        J[:, j] = (dyn.tip(q + e)[0] - dyn.tip(q - e)[0]) / 2e-6
    # the ODE's response to a generalised force H du, with the payload
    x = np.r_[q, np.zeros(n)]
    H, M = dyn.input_matrix(), dyn.mass_matrix(q)
    pf = _pf(payload_mass=m)
    for k in range(n):
        tau = np.zeros(n)
        tau[k] = 1e-3
        du = np.linalg.solve(H, tau)
        da = (np.asarray(model.ode(x, U + du, pf, 0.0)).ravel()[n:]
              - np.asarray(model.ode(x, U, pf, 0.0)).ravel()[n:])
        assert np.allclose((M + m * J.T @ J) @ da, tau, rtol=0, atol=1e-6 * 1e-3)
        assert not np.allclose(M @ da, tau, rtol=0, atol=0.1 * 1e-3)  # the payload matters


def test_leak_scales_the_delivered_pressure(model):
    dyn = dynamics(ROBOT)
    pf = _pf(leak_channel=2, leak_gain=0.25, leak_t=2.0)
    u_true = U * np.array([1.0, 0.25, 1.0])
    assert np.allclose(_model_equilibrium(model, pf, 2.5), dyn.equilibrium(u_true), atol=1e-10)
    assert np.allclose(_model_equilibrium(model, pf, 1.9), dyn.equilibrium(U), atol=1e-10)


def test_undisturbed_step_is_the_plain_plant(model):
    """Defaults leave the step bit-for-bit where the plant without dist.* puts it."""
    plain = plant_mod.plant_model(ROBOT, disturbance=False)
    x = np.r_[dynamics(ROBOT).equilibrium(U) * 0.7, 0.1, -0.3, 0.2]
    a = np.asarray(model.step(x, U, _pf(), 4e-3, 3.0)[0]).ravel()
    b = np.asarray(plain.step(x, U, dynamics(ROBOT).p0, 4e-3)[0]).ravel()
    assert np.array_equal(a, b)


@pytest.mark.parametrize("fmi_version", [2, 3])
def test_plant_fmu_applies_the_schedule(tmp_path, fmi_version):
    """The FMU (generated C, time passed to the step) picks the payload up when told."""
    from fmpy import simulate_fmu

    from softpcc.fmi.build import build_plant_fmu, start_parameter_name
    from softpcc.model.names import input_names, state_names

    dyn = dynamics(ROBOT)
    fmu = build_plant_fmu(plant_mod.plant_model(ROBOT), tmp_path, fmi_version)
    q0 = dyn.equilibrium(U)
    m, t_pick = 0.5 * ROBOT.segments[0].mass, 0.3
    start = {start_parameter_name(s): v for s, v in zip(state_names(ROBOT), np.r_[q0, 0, 0, 0])}
    start.update(dict(zip(input_names(ROBOT), U)))
    start.update({"dist.payload_mass": m, "dist.payload_t": t_pick})
    res = simulate_fmu(str(fmu), start_values=start, stop_time=6.0, output_interval=0.01,
                       output=["tip.x", "tip.y", "tip.z"], fmi_type="CoSimulation")
    tip = np.stack([res["tip.x"], res["tip.y"], res["tip.z"]], axis=1)
    before = tip[res["time"] < t_pick - 1e-9]
    assert np.allclose(before, dyn.tip(q0)[0], atol=1e-9)  # nothing before the pick-up
    q_true = _energy_minimum(lambda q: m * ROBOT.gravity * dyn.tip(q)[0][2])
    sag = np.linalg.norm(dyn.tip(q_true)[0] - dyn.tip(q0)[0])
    assert sag > 1e-3
    assert np.linalg.norm(tip[-1] - dyn.tip(q_true)[0]) < 0.01 * sag  # settled where the energy says
