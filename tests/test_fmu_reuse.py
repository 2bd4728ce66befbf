"""FMUs instantiated once per process and reset between runs (issue 26).

A reset instance (FMI ``Reset``, then its parameters and initialisation) must give the
run of a freshly instantiated one, bit for bit, even when the run before it had other
parameters and left the FMU in another state; the master's runs reuse them
(:class:`softpcc.fmi.instance.InstancePool`).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from softpcc.fmi.instance import POOL, Instance, InstancePool
from softpcc.loop import master
from softpcc.loop import scenario_run
from softpcc.loop.config import loop_config
from softpcc.loop.fmus import fmus_for
from softpcc.scenario import load_scenario
from helpers import SCENARIOS
from test_compiled_loop import assert_bit_identical


@pytest.fixture(scope="module")
def e1():
    sc = load_scenario(SCENARIOS / "e1_circle.toml", overrides={"duration": 1.2})
    cfg = loop_config(sc)
    robot = sc.robot()
    return sc, robot, cfg, fmus_for(robot, fmi_version=cfg.fmi_version)


def _drive(inst: Instance, steps: int = 200, h: float = 0.004) -> np.ndarray:
    """A pressure ramp into the plant; every output at every step."""
    outs = [v.name for v in inst.md.modelVariables if v.causality == "output"]
    ins = [v.name for v in inst.md.modelVariables if v.causality == "input"]
    rows = []
    for k in range(steps):
        inst.set_by_name({nm: 2000.0 + 40.0 * k * (j + 1) for j, nm in enumerate(ins)})
        inst.do_step(k * h, h)
        rows.append(inst.get_by_name(outs))
    return np.array(rows)


@pytest.mark.parametrize("version", [2, 3])
def test_a_reset_plant_runs_as_a_fresh_one(e1, version):
    sc, robot, cfg, _ = e1
    path = fmus_for(robot, fmi_version=version)["plant"]
    first = {"seg1.eps_start": 0.02, "seg1.kx_start": 3.0}  # another start, other parameters
    used = Instance(path, "plant", parameters=first)
    _drive(used, 150)
    used.reset({"seg1.eps_start": 0.01})
    again = _drive(used)
    fresh = Instance(path, "plant", parameters={"seg1.eps_start": 0.01})
    ref = _drive(fresh)
    used.free()
    fresh.free()
    assert np.array_equal(again.view(np.uint64), ref.view(np.uint64))
    assert np.ptp(ref[:, 0]) > 0  # the run moved


def test_a_reset_camera_draws_the_fresh_ones_noise(e1):
    """The camera's noise generator starts again from the new run's seed."""
    sc, robot, cfg, fm = e1
    pars = {**cfg.camera, "noise_std": 1e-3, "seed": 2}
    used = Instance(fm["camera"], "camera", parameters={**pars, "seed": 5})
    other = _drive(used, 90)
    used.reset(pars)
    again = _drive(used, 90)
    used.free()
    fresh = Instance(fm["camera"], "camera", parameters=pars)
    ref = _drive(fresh, 90)
    fresh.free()
    assert np.array_equal(again.view(np.uint64), ref.view(np.uint64))
    assert not np.array_equal(other, ref)  # the seed matters: the noise is there


def test_the_masters_reused_fmus_give_the_fresh_run(e1):
    """simulate with fresh FMUs, then with FMUs reset after a run of a different plant
    (30 % heavier, a different start): the same record, bit for bit; the pool reused them."""
    sc, robot, cfg, fm = e1
    ref = scenario_run._reference(sc, cfg)
    POOL.clear()
    POOL.enabled = False
    try:
        fresh = master.simulate(robot, ref, cfg, fm)
    finally:
        POOL.enabled = True
    other = dataclasses.replace(cfg, plant_parameters={"seg1.eps_start": 0.015})
    master.simulate(robot, ref, other, fm)
    reused0 = POOL.reused
    again = master.simulate(robot, ref, cfg, fm)
    assert POOL.reused - reused0 == 4  # plant, regulator, IMU, camera
    assert_bit_identical(fresh, again)
    py = master.simulate(robot, ref, cfg, fm, master="python")
    assert_bit_identical(fresh, py)


def test_the_pool_frees_what_it_does_not_keep(e1):
    sc, robot, cfg, fm = e1
    pool = InstancePool(max_idle=1)
    a = pool.acquire(fm["regulator"], "regulator")
    b = pool.acquire(fm["regulator"], "regulator")
    assert a is not b
    pool.release(a)
    pool.release(b)  # one idle at most: freed
    c = pool.acquire(fm["regulator"], "regulator")
    assert c is a and pool.reused == 1
    pool.release(c, healthy=False)  # a failed run's instance is not kept
    assert pool.acquire(fm["regulator"], "regulator") is not a
    pool.clear()


def test_the_ik_of_a_path_is_solved_once_per_process(e1, monkeypatch):
    """A second run of the same path reuses its IK (the same numbers bit for bit, a copy
    the caller may change); another path, or another robot, is solved afresh."""
    from softpcc.loop import reference as ref_mod

    sc, robot, cfg, _ = e1
    calls = []
    real = ref_mod.solve_trajectory
    monkeypatch.setattr(ref_mod, "solve_trajectory", lambda *a: calls.append(1) or real(*a))
    monkeypatch.setattr(ref_mod, "_SOLVED", None)
    a = scenario_run.scenario_reference(sc, cfg)
    a.ik.x[:] = 0.0  # the caller's copy
    b = scenario_run.scenario_reference(sc, cfg)
    assert len(calls) == 1
    monkeypatch.setattr(ref_mod, "_SOLVED", None)
    fresh = scenario_run.scenario_reference(sc, cfg)
    assert len(calls) == 2
    for k in ("t", "p", "q", "qd", "qdd"):
        assert np.array_equal(getattr(b, k).view(np.uint64), getattr(fresh, k).view(np.uint64))
    assert np.array_equal(b.ik.x, fresh.ik.x)
    held = load_scenario(SCENARIOS / "e1_circle.toml", overrides={"duration": 1.2,
                                                                  "regulator.delay": 0.1})
    c = scenario_run.scenario_reference(held, cfg)  # same path, another hold: same IK
    assert len(calls) == 2 and not np.array_equal(c.q, b.q)
    other = load_scenario(SCENARIOS / "e1_circle.toml", overrides={"duration": 1.2,
                                                                   "robot.L0": 0.11})
    scenario_run.scenario_reference(other, loop_config(other))
    assert len(calls) == 3


def test_the_feedforward_of_a_reference_is_computed_once_per_process(e1, monkeypatch):
    """A second feedforward of the same inputs is the first's numbers bit for bit (a copy
    the caller may change) without computing again; a change of anything it depends on
    (the model parameters, one reference row, the lag, the preview, the terms, the period,
    the rates when used) computes afresh, and each of those is the computed one."""
    from softpcc.loop import control
    from softpcc.model import dynamics as dyn_mod

    sc, robot, cfg, _ = e1
    dyn = dyn_mod.dynamics(robot)
    ref = scenario_run.scenario_reference(sc, cfg)
    calls = []
    real = control._compute_feedforward
    monkeypatch.setattr(control, "_compute_feedforward", lambda *a: calls.append(1) or real(*a))
    monkeypatch.setattr(control, "_FF_CACHE", type(control._FF_CACHE)())
    c = cfg.controller

    def ff(config=c, q=ref.q, qd=ref.qd, qdd=ref.qdd, h=cfg.step, p=dyn.p0):
        return control.feedforward_pressures(robot, dyn, config, q, qd, qdd, h, p)

    a = ff()
    a[:] = 0.0  # the caller's copy
    b = ff()
    assert len(calls) == 1
    assert np.array_equal(b.view(np.uint64),
                          real(robot, dyn, c, ref.q, ref.qd, ref.qdd, cfg.step, dyn.p0).view(np.uint64))
    q1 = ref.q.copy()
    q1[7, 1] = np.nextafter(q1[7, 1], 1.0)
    p1 = dyn.p0.copy()
    p1[3] *= 1.01
    rates = dataclasses.replace(c, use_reference_rates=True)
    plain = dataclasses.replace(c, use_reference_rates=False)
    changes = [dict(p=p1), dict(q=q1), dict(h=cfg.step / 2),
               dict(config=dataclasses.replace(c, lag=c.lag + 0.01)),
               dict(config=dataclasses.replace(c, preview=c.preview + 0.004)),
               dict(config=dataclasses.replace(c, terms=("K", "G"))),
               dict(config=plain), dict(config=rates, qdd=2 * ref.qdd)]
    if not c.use_reference_rates:
        changes[-2] = dict(config=rates)
    for n, change in enumerate(changes, start=2):
        got = ff(**change)
        assert len(calls) == n, change
        kw = {**dict(config=c, q=ref.q, qd=ref.qd, qdd=ref.qdd, h=cfg.step, p=dyn.p0), **change}
        want = real(robot, dyn, kw["config"], kw["q"], kw["qd"], kw["qdd"], kw["h"], kw["p"])
        assert np.array_equal(got.view(np.uint64), want.view(np.uint64)), change
    # the rates do not count where they are not used
    ff(config=plain, qd=2 * ref.qd, qdd=2 * ref.qdd)
    assert len(calls) == len(changes) + 1


def test_an_fmu_of_the_cache_is_unpacked_once_on_disk(e1, monkeypatch, tmp_path):
    """A new process (here: an empty in-process table) finds the extracted FMU and its
    parsed description on disk; an FMU elsewhere is extracted into a temporary folder."""
    import shutil

    from softpcc import native
    from softpcc.fmi import instance as inst_mod

    sc, robot, cfg, fm = e1
    monkeypatch.setattr(inst_mod, "_UNPACKED", {})
    md, d = inst_mod._unpacked(fm["plant"])
    assert native.cache_path("unpacked").resolve() in Path(d).resolve().parents
    assert (Path(d) / "softpcc_model_description.pickle").is_file()
    monkeypatch.setattr(inst_mod, "_UNPACKED", {})
    md2, d2 = inst_mod._unpacked(fm["plant"])
    assert d2 == d
    assert [(v.name, v.valueReference, v.causality, v.start) for v in md2.modelVariables] == \
        [(v.name, v.valueReference, v.causality, v.start) for v in md.modelVariables]

    # beyond UNPACKED_KEEP, the folders of FMU files that are gone go first
    monkeypatch.setattr(inst_mod, "UNPACKED_KEEP", 1)
    gone = tmp_path / fm["regulator"].name
    shutil.copy(fm["regulator"], gone)
    _, d_gone = inst_mod._unpacked(gone)
    gone.unlink()
    elsewhere = tmp_path / ("x" + fm["imu"].name)
    shutil.copy(fm["imu"], elsewhere)
    _, d3 = inst_mod._unpacked(elsewhere)
    assert not Path(d_gone).exists() and Path(d).exists() and Path(d3).exists()
