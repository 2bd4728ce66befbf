"""The sections plant (softpcc.model.sections): a segment divided into constant-strain sections.

Independent truths: the PCC model itself (one section is the PCC plant; the
sections model restricted to equal sections is the PCC model), the static
equilibrium under pressure alone (uniform bending, where PCC is exact), the
rate of convergence of a piecewise-constant-strain Galerkin discretisation
(second order in the section length for the tip position), and energy
conservation of the undamped model.  The FMUs are checked against a SciPy
integration of the symbolic model and in the closed loop (slow tests).
"""

from __future__ import annotations

import numpy as np
import pytest

from softpcc.errors import SoftPCCError
from softpcc.model import dynamics as dy
from softpcc.model import plant as plant_mod
from softpcc.model import sections as sx
from softpcc.model.robot import make_robot

RNG = np.random.default_rng(11)


def _random_state(robot, n):
    """A bent, strained, moving PCC state and pressures (per segment: 3 %, ~35 deg, 1/s)."""
    k = 2 if robot.planar else 3
    q = np.concatenate([[0.03, 9.0, -4.0][:k] for _ in robot.segments]) * RNG.uniform(0.5, 1.0, n)
    qd = RNG.uniform(-1.0, 1.0, n) * np.tile([1.0, 30.0, 30.0][:k], robot.n_segments)
    u = RNG.uniform(-20e3, 20e3, 3 * robot.n_segments)
    return q, qd, u


@pytest.mark.parametrize("robot", [make_robot(1), make_robot(2, planar=True, base="down")],
                         ids=["1seg3d", "2seg2d_down"])
def test_one_section_is_the_pcc_plant(robot):
    """n = 1: same variables, and ode, output and step agree to the last bit (round-off)."""
    a, b = plant_mod.plant_model(robot), sx.sections_plant_model(robot, 1)
    for group in ("states", "inputs", "parameters", "outputs"):
        assert getattr(a, group) == getattr(b, group), group
    assert a.name == b.name
    n = dy.n_dof(robot)
    q, qd, u = _random_state(robot, n)
    x, p = np.concatenate([q, qd]), np.array([v.start for v in a.parameters])
    p[-3:-1] = (1, 0.5)  # the disturbances too: a leak on bellow 1 (time 0.7 s > dist.leak_t)
    for fa, fb, args in ((a.ode, b.ode, (x, u, p, 0.7)), (a.output, b.output, (x, u, p, 0.7)),
                         (a.step, b.step, (x, u, p, 4e-3, 0.7))):
        ya, yb = np.asarray(fa(*args)[0] if fa.n_out() > 1 else fa(*args)).ravel(), \
            np.asarray(fb(*args)[0] if fb.n_out() > 1 else fb(*args)).ravel()
        np.testing.assert_allclose(yb, ya, rtol=1e-14, atol=1e-14 * np.abs(ya).max())


@pytest.mark.parametrize("robot,n", [(make_robot(1), 3), (make_robot(2, planar=True, base="down"), 3)],
                         ids=["1seg3d_n3", "2seg2d_down_n3"])
def test_equal_sections_reproduce_pcc(robot, n):
    """Restricted to equal sections (q_s = E q, Galerkin) the sections model is the PCC model.

    E^T M E = M, E^T (H u - C q' - G - K - D) is the PCC right-hand side, hence the
    same accelerations, to round-off.  Both with 5 Gauss nodes per section /
    per segment: the quadrature is then converged to round-off for these
    bending angles (the check would otherwise see the quadrature error).
    """
    d1, ds = dy.dynamics(robot), sx.sections_dynamics(robot, n, quadrature=5)
    E = sx.embedding(robot, n)
    q, qd, u = _random_state(robot, d1.n)
    qs, qds = sx.equal_sections(robot, n, q), E @ qd
    np.testing.assert_allclose(sx.section_values(robot, n, qs),
                               np.repeat(q.reshape(robot.n_segments, 1, -1), n, axis=1), rtol=1e-15)
    M1, Ms = d1.mass_matrix(q), E.T @ ds.mass_matrix(qs) @ E
    np.testing.assert_allclose(Ms, M1, rtol=0, atol=1e-13 * np.abs(M1).max())

    def rhs(d, q_, qd_):
        return d.input_matrix() @ u - d.coriolis(q_, qd_) - d.gravity(q_) - d.stiffness(q_) - d.damping(qd_)

    r1, rs = rhs(d1, q, qd), E.T @ rhs(ds, qs, qds)
    np.testing.assert_allclose(rs, r1, rtol=0, atol=1e-12 * np.abs(r1).max())
    a1 = d1.acceleration(q, qd, u)
    np.testing.assert_allclose(np.linalg.solve(Ms, rs), a1, rtol=0, atol=1e-11 * np.abs(a1).max())
    # energies and pressure forces are the segment's exactly (no quadrature in them)
    Ve = float(ds.Ve(qs, ds.p0))
    assert Ve == pytest.approx(float(d1.Ve(q, d1.p0)), rel=1e-13)
    np.testing.assert_allclose(E.T @ ds.input_matrix(), d1.input_matrix(), rtol=1e-15, atol=0)


def test_pressure_alone_bends_uniformly():
    """Without gravity the static pose under pressure is of constant curvature (PCC exact):

    the sections plant's equilibrium has zero deviations and the PCC means."""
    robot = make_robot(1, gravity=0.0)
    u = np.array([15e3, -5e3, 5e3])
    q1 = dy.dynamics(robot).equilibrium(u)
    ds = sx.sections_dynamics(robot, 3)
    qs = ds.equilibrium(u)
    np.testing.assert_allclose(qs, sx.equal_sections(robot, 3, q1), rtol=0, atol=1e-9 * np.abs(q1).max())


@pytest.mark.slow
def test_convergence_second_order_in_section_length():
    """Horizontal cantilever under its own weight (mu g L0^3 / EI = 2.8): tip positions at
    n = 2, 4, 8, 16.  Piecewise-constant strain is a Galerkin method whose tip position
    (a smooth functional of the strain) converges as h^2: successive differences fall
    by 4 per halving (measured 4.03 and 4.01)."""
    from softpcc.bench.elastica import model_statics, model_tip, validation_robot

    robot = validation_robot("horizontal")
    tips = []
    for n in (2, 4, 8, 16):
        q = model_statics(robot, n, np.zeros(3), np.zeros(3))
        tips.append(model_tip(robot, n, q))
    d = [np.linalg.norm(tips[i + 1] - tips[i]) for i in range(3)]
    rates = [d[i] / d[i + 1] for i in range(2)]
    assert all(3.3 < r < 4.7 for r in rates), rates
    assert np.log2(rates[-1]) == pytest.approx(2.0, abs=0.1)


@pytest.mark.parametrize("bad", [0, -1, 2.5, sx.MAX_SECTIONS + 1])
def test_bad_number_of_sections(bad):
    with pytest.raises(SoftPCCError, match=r"sections = .*must be an integer in \[1, 50\]"):
        sx.sections_plant_model(make_robot(1), bad)


# --------------------------------------------------------------------------
# the FMU (slow: the first build of a 5-section plant takes minutes of gcc)
# --------------------------------------------------------------------------

@pytest.fixture(scope="module")
def sections_fmus(tmp_path_factory):
    from softpcc.fmi.build import build_plant_fmu
    from softpcc.loop.fmus import fmus_for

    out = tmp_path_factory.mktemp("sections_fmus")
    robot = make_robot(1)
    fm = dict(fmus_for(robot, out, 2))
    fm["plant"] = build_plant_fmu(sx.sections_plant_model(robot, 5), out, 2)
    return fm


@pytest.mark.slow
def test_sections_fmu_energy(sections_fmus):
    """Undamped FMU (implicit midpoint, h_max = 10 us), unequal sections, 2 s: the energy
    error relative to the oscillation energy is the midpoint rule's bounded O(h^2) one
    (measured in BENCHMARKS.md; bound here 1e-5)."""
    from softpcc.bench.sections import energy_drift

    rel = energy_drift(sections_fmus["plant"], 5, h_max=1e-5)
    assert rel < 1e-5, rel


@pytest.mark.slow
def test_sections_plant_in_the_closed_loop(sections_fmus):
    """The E1 loop drives the sections plant FMU unchanged (same inputs and outputs):
    the run completes, and the tip error stays of the size of the PCC plant's + the
    sections' non-uniform bending under gravity (< 2 mm), i.e. the loop tracks."""
    import dataclasses

    from softpcc.loop.config import loop_config
    from softpcc.loop import scenario_run
    from softpcc.paths import REPO_ROOT
    from softpcc.scenario import load_scenario

    sc = load_scenario(REPO_ROOT / "scenarios" / "e1_circle.toml", overrides={"duration": 3.0})
    cfg = loop_config(sc)
    res = scenario_run.run_scenario(sc, None, fmus=sections_fmus, cfg=dataclasses.replace(cfg))
    s = res.summary
    assert not s["failed"], s["failed"]
    assert s["max_error_m"] < 2e-3, s["max_error_m"]
