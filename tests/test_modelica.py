"""The Modelica package modelica/SoftPCC checked with Rumoca, and compared with the FMUs.

Default run: the generated files are up to date; the regulator, IMU, camera and
one-segment plant compile and are balanced; the regulator step response and the
plant's free response simulated by Rumoca match the FMUs (FMPy).  Slow: the
planar plants, the controllers, the closed loop, the plant under pressure and
the noise generator (whose simulation takes minutes in Rumoca 0.10).
"""

from __future__ import annotations

import numpy as np
import pytest

rumoca = pytest.importorskip("rumoca", reason="rumoca is not installed (pip install rumoca)")

from softpcc.export import modelica as mo  # noqa: E402
from softpcc.model.robot import make_robot  # noqa: E402


@pytest.fixture(scope="module")
def sess():
    return mo.session()


@pytest.fixture(scope="module")
def fmus():
    from softpcc.loop.fmus import fmus_for

    return fmus_for(make_robot(1))


def _balanced(name, sess):
    c = mo.check(name, sess)
    assert c.balanced, c
    assert c.n_equations == c.n_unknowns
    return c


# ---------------------------------------------------------------------------
# generated files
# ---------------------------------------------------------------------------
@pytest.mark.parametrize("layout", ["Seg1Spatial", "Seg2Planar"])
def test_generated_robot_package_is_up_to_date(layout):
    path = mo.PACKAGE / "Robots" / f"{layout}.mo"
    assert path.read_text() == mo.robot_package(layout), "regenerate: softpcc.export.modelica.write_all()"


def test_generated_sections_package_is_up_to_date():
    for layout in mo.SECTION_LAYOUTS:
        path = mo.PACKAGE / "Robots" / f"{layout}.mo"
        assert path.read_text() == mo.sections_robot_package(layout), \
            "regenerate: softpcc.export.modelica.write_all()"


def test_generated_example_is_up_to_date():
    path = mo.PACKAGE / "Examples" / "ClosedLoop1Seg.mo"
    assert path.read_text() == mo.closed_loop_example()


def test_package_layout():
    for d in [mo.PACKAGE, *(p for p in mo.PACKAGE.rglob("*") if p.is_dir())]:
        assert (d / "package.mo").exists() and (d / "package.order").exists(), d
        names = (d / "package.order").read_text().split()
        present = {p.stem for p in d.glob("*.mo") if p.name != "package.mo"} | \
                  {p.name for p in d.iterdir() if p.is_dir()}
        assert set(names) == present, d
    text = "\n".join(p.read_text() for p in mo.PACKAGE.rglob("*.mo"))
    import re

    assert not re.search(r"\bModelica\.[A-Z]", text), "no Modelica Standard Library"


def test_sx_to_modelica_reads_and_is_exact():
    import casadi as ca

    x = ca.SX.sym("x", 2)
    e = ca.vertcat(ca.sin(x[0]) * x[1] - 3, -x[0] / (x[1] + 2) ** 2)
    txt = mo.sx_to_modelica("f", "test", [x], [mo.FnInput("input Real x[2];", ["x[1]", "x[2]"])],
                            [e], [mo.FnOutput("y", "output Real y[2];", (2,))])
    assert "y[1] := sin(x[1])*x[2] - 3;" in txt
    assert "y[2] := (-x[1])/(x[2] + 2)^2;" in txt or "y[2] := -x[1]/(x[2] + 2)^2;" in txt


# ---------------------------------------------------------------------------
# structure (parse, flatten, balance)
# ---------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["SoftPCC.Regulator", "SoftPCC.Sensors.IMU", "SoftPCC.Sensors.Camera"])
def test_component_balanced(name, sess):
    _balanced(name, sess)


@pytest.mark.slow
@pytest.mark.parametrize("name", [
    "SoftPCC.Robots.Seg1Spatial.Plant", "SoftPCC.Robots.Seg1Spatial.Controller",
    "SoftPCC.Robots.Seg2Planar.Plant", "SoftPCC.Robots.Seg2Planar.Controller",
    "SoftPCC.Robots.Seg4Planar.Plant", "SoftPCC.Robots.Seg4Planar.Controller",
    "SoftPCC.Examples.ClosedLoop1Seg", "SoftPCC.Tests.PlantPressureStep1Seg",
    "SoftPCC.Tests.RandomSequence"])
def test_model_balanced_slow(name, sess):
    _balanced(name, sess)


# ---------------------------------------------------------------------------
# numbers against the FMUs
# ---------------------------------------------------------------------------
def test_regulator_step_matches_fmu(sess, fmus):
    import fmpy

    m = mo.load("SoftPCC.Tests.RegulatorStep", sess)
    assert m.structure().is_balanced
    res = mo.simulate("", 0.4, 1e-4, m=m)
    ts, steps = 0.0505, (30e3, 80e3, -75e3)
    dt = np.dtype([("time", float)] + [(f"seg1.p{i}_cmd", float) for i in (1, 2, 3)])
    inp = np.array([(0, 0, 0, 0), (ts, 0, 0, 0), (ts, *steps), (1, *steps)], dtype=dt)
    ref = fmpy.simulate_fmu(str(fmus["regulator"]), stop_time=0.4, output_interval=1e-4, input=inp,
                            output=["seg1.p1", "seg1.p2", "seg1.p3"])
    t = np.linspace(0.0, 0.4, 4001)
    for i in (1, 2, 3):
        yf = np.interp(t, ref["time"], ref[f"seg1.p{i}"])
        ym = np.interp(t, res.time, res[f"reg.p[{i}]"])
        assert np.max(np.abs(yf - ym)) < 0.5, i  # Pa, of 60 kPa (measured 0.02 Pa)
    # delay, saturation: nothing before 0.0505 + 0.125, limits held at the end
    assert np.allclose(ym[t < ts + 0.125], 0.0)
    assert abs(res["reg.p[2]"][-1] - 60e3) < 5 and abs(res["reg.p[3]"][-1] + 60e3) < 5


def _plant_compare(model, start, u, sess, fmus, stop=1.0):
    import fmpy

    m = mo.load(model, sess)
    assert m.structure().is_balanced
    res = mo.simulate("", stop, 0.01, m=m)
    dt = np.dtype([("time", float)] + [(f"seg1.p{j}", float) for j in (1, 2, 3)])
    inp = np.array([(0.0, *u), (stop, *u)], dtype=dt)
    ref = fmpy.simulate_fmu(str(fmus["plant"]), fmi_type="ModelExchange", start_values=start,
                            stop_time=stop, output_interval=0.01, solver="CVode",
                            relative_tolerance=1e-8, input=inp,
                            output=["q.seg1.eps", "q.seg1.kx", "q.seg1.ky", "tip.x", "tip.y", "tip.z"])
    # the Modelica names from the package's mapping (fmus/VARIABLES.md), not written here
    where = {v: m for f, v, _, m in mo.fmu_names_in_modelica() if f == "plant"}
    tols = {"q.seg1.eps": 1e-5, "q.seg1.kx": 1e-3, "q.seg1.ky": 1e-3,
            "tip.x": 1e-6, "tip.y": 1e-6, "tip.z": 1e-6}
    pairs = [(a, "plant." + where[a], tol) for a, tol in tols.items()]
    errs = {}
    for a, b, tol in pairs:
        yf = np.interp(res.time, ref["time"], ref[a])
        errs[a] = float(np.max(np.abs(yf - res[b])))
        assert errs[a] < tol, (a, errs[a])
    return errs


def test_plant_free_response_matches_fmu(sess, fmus):
    errs = _plant_compare("SoftPCC.Tests.PlantFreeResponse1Seg",
                          {"seg1.eps_start": 0.03, "seg1.kx_start": 8.0, "seg1.ky_start": -5.0}, (0.0, 0.0, 0.0),
                          sess, fmus)
    assert errs["q.seg1.kx"] < 1e-4  # measured 2.5e-6 1/m of 8 1/m


@pytest.mark.slow
def test_plant_pressure_step_matches_fmu(sess, fmus):
    _plant_compare("SoftPCC.Tests.PlantPressureStep1Seg", {}, (20e3, -10e3, 5e3), sess, fmus)


def _sections_rhs_casadi(q, qd, u):
    """The sections plant's q'' from the model its FMU is generated from (Seg1PlanarS3's robot)."""
    from softpcc.model.sections import sections_plant_model

    robot, sections = mo.sections_layout_robot("Seg1PlanarS3")
    model = sections_plant_model(robot, sections)
    p0 = np.array([v.start for v in model.parameters])
    t = (0.0,) if model.time_input else ()
    xdot = np.array(model.ode(np.concatenate([q, qd]), u, p0, *t)).ravel()
    return xdot[len(q):]


@pytest.mark.slow
def test_sections_plant_rate_matches_casadi(sess):
    """The generated Modelica sections plant (Rumoca's compile of its M, C q', G, K, D q', H)
    has the CasADi model's right-hand side at random states and pressures."""
    m = mo.load("SoftPCC.Tests.SectionsRate1Seg", sess)
    assert m.structure().is_balanced
    rng = np.random.default_rng(25)
    scale_q, scale_qd = np.array([0.05, 10, 0.01, 3, 0.01, 3]), np.array([0.5, 20, 0.1, 5, 0.1, 5])
    for _ in range(2):
        q, qd = rng.uniform(-1, 1, 6) * scale_q, rng.uniform(-1, 1, 6) * scale_qd
        u = rng.uniform(-60e3, 60e3, 3)
        kw = {**{f"q{i + 1}": q[i] for i in range(6)}, **{f"qd{i + 1}": qd[i] for i in range(6)},
              **{f"u{i + 1}": u[i] for i in range(3)}}
        res = m.with_params(**{k: float(v) for k, v in kw.items()}).simulate(t=(0.0, 1e-7), dt=1e-7)
        got = np.array([res[f"qdd[{i}]"][0] for i in range(1, 7)])
        want = _sections_rhs_casadi(q, qd, u)
        # accelerations up to ~1e6 (the stiff deviation modes); Rumoca's initial solve
        # reproduces them to ~1e-9 relative (measured)
        assert np.max(np.abs(got - want)) < 1e-7 * np.max(np.abs(want)), (got, want)


@pytest.mark.slow
def test_sections_plant_trajectory_matches_fmu(sess, tmp_path):
    """Rumoca's simulation of the generated sections plant (its own stiff solver) follows the
    sections plant FMU (FMPy's CVODE, ME) from Tests.SectionsRate1Seg's state under its
    pressures: 0.3 s, the deviation modes (~1e5 /s) and the bending swing (kx over 12 1/m)."""
    import fmpy

    from softpcc.fmi.build import build_plant_fmu
    from softpcc.model.sections import sections_plant_model

    robot, sections = mo.sections_layout_robot("Seg1PlanarS3")
    fmu = build_plant_fmu(sections_plant_model(robot, sections), tmp_path, 2)
    m = mo.load("SoftPCC.Tests.SectionsRate1Seg", sess)
    par = {p: float(m.parameters[p].value) for p in m.parameters.names if p[0] in "qu"}
    names = ["seg1.eps", "seg1.kx", "seg1.sec1.eps_dev", "seg1.sec1.kx_dev", "seg1.sec2.eps_dev",
             "seg1.sec2.kx_dev"]
    start = {**{f"{n}_start": par[f"q{k}"] for k, n in enumerate(names, 1)},
             **{f"{n}_dot_start": par[f"qd{k}"] for k, n in enumerate(names, 1)}}
    stop, u = 0.3, [par[f"u{j}"] for j in (1, 2, 3)]
    inp = np.array([(0.0, *u), (stop, *u)],
                   dtype=[("time", float)] + [(f"seg1.p{j}", float) for j in (1, 2, 3)])
    ref = fmpy.simulate_fmu(str(fmu), fmi_type="ModelExchange", start_values=start, stop_time=stop,
                            output_interval=1e-3, solver="CVode", relative_tolerance=1e-9, input=inp,
                            output=["q." + n for n in names] + ["tip.x", "tip.z"])
    res = mo.simulate("", stop, 1e-3, m=m)
    where = ["eps[1]", "kx[1]", "eps_dev[1,1]", "kx_dev[1,1]", "eps_dev[1,2]", "kx_dev[1,2]"]
    # measured: eps 7e-8, kx 7e-6 1/m, deviations <= 8e-6 1/m, tip 1.5e-8 m
    tols = [1e-6, 1e-4, 1e-6, 1e-4, 1e-6, 1e-4]
    for n, w, tol in zip(names, where, tols):
        assert np.ptp(ref["q." + n]) > 100 * tol, n        # it moves
        err = np.max(np.abs(np.interp(res.time, ref["time"], ref["q." + n]) - res[f"plant.{w}"]))
        assert err < tol, (n, err)
    for k, c in ((1, "x"), (3, "z")):
        err = np.max(np.abs(np.interp(res.time, ref["time"], ref[f"tip.{c}"]) - res[f"plant.p_tip[{k}]"]))
        assert err < 1e-6, (c, err)


def _rng_reference(seed, n):
    """Python transcription of fmus/src/rng.h (splitmix64, xoshiro256**, Box-Muller)."""
    M = (1 << 64) - 1

    def splitmix(x):
        x = (x + 0x9E3779B97F4A7C15) & M
        z = x
        z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & M
        z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & M
        return z ^ (z >> 31), x

    s, x = [], seed
    for _ in range(4):
        z, x = splitmix(x)
        s.append(z)

    def rotl(v, k):
        return ((v << k) | (v >> (64 - k))) & M

    def nxt():
        r = (rotl((s[1] * 5) & M, 7) * 9) & M
        t = (s[1] << 17) & M
        s[2] ^= s[0]; s[3] ^= s[1]; s[1] ^= s[2]; s[0] ^= s[3]; s[2] ^= t  # noqa: E702
        s[3] = rotl(s[3], 45)
        return r

    out, spare = [], None
    while len(out) < n:
        if spare is not None:
            out.append(spare)
            spare = None
            continue
        u1 = ((nxt() >> 11) + 0.5) / 9007199254740992.0
        u2 = ((nxt() >> 11) + 0.5) / 9007199254740992.0
        rad = np.sqrt(-2.0 * np.log(u1))
        spare = rad * np.sin(6.283185307179586476925 * u2)
        out.append(rad * np.cos(6.283185307179586476925 * u2))
    return np.array(out)


@pytest.mark.slow
def test_random_matches_fmu_generator(sess):
    """SoftPCC.Random draws the numbers of rng.h (Rumoca's simulation takes ~4 min)."""
    res = mo.simulate("SoftPCC.Tests.RandomSequence", 0.35, 0.05, sess)
    t = np.asarray(res.time)
    z = np.stack([res[f"z[{i}]"] for i in (1, 2, 3)], axis=1)
    got = np.concatenate([z[np.searchsorted(t, tk, side="right") - 1] for tk in (0.0, 0.1, 0.2, 0.3)])
    assert np.allclose(got, _rng_reference(1, 12), rtol=0, atol=1e-14)
