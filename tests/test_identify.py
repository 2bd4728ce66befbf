"""softpcc.design.identify: parameter recovery, standard errors, bad data.

The data come from the real loop: the experiment's pressure program played
by the plant FMU with a hidden parameter draw (``LoopConfig.plant_parameters``)
and a regulator whose delay and lag differ from the scenario's; the
identification never sees the draw.  Truth is the draw itself.
"""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from helpers import ROOT, SCENARIOS

from softpcc.design import identify as idf
from softpcc.design.identify import data as identify_data
from softpcc.errors import SoftPCCError
from softpcc.outputs.results import read_csv, write_csv
from softpcc.scenario import load_scenario
from softpcc.scenario.parse import scenario_from_dict
from softpcc.bench.identify import DELAY, TAU, record

# the hidden plant (DRAW: factors on segment 1; DELAY, TAU: the regulator) and the
# record of the experiment played on it are the benchmark's (softpcc.bench.identify)
def _record(tmp, noise: bool, seed: int = 0, sets: int = 10):
    """Play the experiment on the drawn plant; returns (experiment scenario, data path, truth)."""
    scenario, data, truth, _wall = record(tmp, noise, seed=seed, sets=sets)
    return scenario, data, truth


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    return _record(tmp_path_factory.mktemp("clean"), noise=False)


def test_statics_and_regulator_recovered_without_noise(clean, tmp_path):
    scen, data, truth = clean
    res = idf.identify(scen, data, tmp_path / "id", dynamics=True)
    for nm, v in zip(res.statics.names, res.statics.values):
        assert v == pytest.approx(truth[nm], rel=0.01), nm
    # the regulator FMU picks the command up one 1 ms sample after the step start
    assert res.regulator.values[0] == pytest.approx(DELAY + 1e-3, rel=0.01)
    assert res.regulator.values[1] == pytest.approx(TAU, rel=0.01)
    assert res.regulator_keys["delay"] == pytest.approx(DELAY, abs=1e-4)
    for nm, v in zip(res.damping.names, res.damping.values):
        assert v == pytest.approx(truth[nm], rel=0.01), nm
    # the identified model predicts the sets far better than the nominal one
    assert res.prediction["identified_rms_m"] < 0.05 * res.prediction["nominal_rms_m"]
    # robot.toml is a [robot] a scenario can use as is, giving back the estimates
    data_ = dict(load_scenario(scen).raw)
    data_.pop("robot")
    data_["robot_file"] = str(tmp_path / "id" / "robot.toml")
    sc2 = scenario_from_dict(data_, file="with_robot_file.toml", base_dir=scen.parent)
    seg = sc2.robot().segments[0]
    assert seg.a4 == pytest.approx(res.robot.segments[0].a4, rel=1e-12)
    assert (tmp_path / "id" / "identify.json").is_file()
    # dynamics.png (issue 24 F11): the regulator's and the damping's fits drawn on the
    # record; noise-free, the fitted models' lines lie on the measured points
    from softpcc.design.identify.identification import _dynamics_record, dynamics_figure

    assert (tmp_path / "id" / "dynamics.png").is_file()
    sc_ = load_scenario(scen)
    d = identify_data.read_data(data, sc_.robot())
    rec = _dynamics_record(d, identify_data.settled_sets(d), res.regulator, res.damping,
                           sc_.regulator.sample_rate or 1000.0, sc_.regulator.rate_limit or 2e6)
    reg = rec["regulator"]
    step = np.ptp(reg["cmd"])
    assert step > 1e3 and np.abs(reg["model"] - reg["measured"]).max() < 0.01 * step
    assert np.abs(reg["measured"] - reg["cmd"]).max() > 0.3 * step  # a step, not a hold
    wins = rec["damping"]["windows"]
    assert wins and all(np.abs(w["model"] - w["measured"]).max() < 1e-4 for w in wins)
    moved = max(np.ptp(w["measured"], axis=0).max() for w in wins)
    assert moved > 1e-3  # the windows are responses, the tip moves a millimetre or more
    fig = dynamics_figure(rec)
    labels = [ln.get_label() for ax in fig.axes for ln in ax.get_lines()]
    assert "delivered, measured" in labels and "x, fitted model" in labels
    # identify.json's standard errors are the square roots of its covariance's diagonal
    import json

    summary = json.loads((tmp_path / "id" / "identify.json").read_text())
    for fit in ("statics", "regulator", "damping"):
        se = [p["se"] for p in summary[fit]["parameters"].values()]
        cov = np.array(summary[fit]["covariance"])
        assert np.allclose(se, np.sqrt(np.diag(cov)), rtol=1e-12, atol=0), fit


def _linear_fit(X, y):
    """The identification's estimator (Gauss-Newton, standard errors) on ``X theta = y``."""
    from softpcc.design.identify.lsq import gauss_newton

    p = X.shape[1]
    return gauss_newton(lambda th: (X @ th - y, X), np.full(p, 0.5), [f"t{i}" for i in range(p)], "m")


def test_standard_errors_cover_the_truth_at_their_nominal_rate():
    """The estimator's standard errors against the textbook least-squares ones and the truth.

    A linear model the size of the default experiment's statics (17 sets x 3 marker
    coordinates = 51 residuals, 6 parameters), 600 seeded noise draws: the estimates fall
    within one and two standard errors of the truth as often as Student's t with 45 degrees
    of freedom says (67.7 %, 94.8 %), and doubling the data shrinks the standard errors
    by sqrt(2).  (Planted: the errors divided by sqrt(number of residuals), ~7x too small.)"""
    from scipy import stats

    rng = np.random.default_rng(7)
    m, p, sigma = 51, 6, 1e-4
    x = np.linspace(-1.0, 1.0, m)
    X = np.column_stack([np.cos(k * np.arccos(x)) for k in range(p)]) * [1, 2, 0.5, 1, 3, 1]
    theta = np.array([1.0, -0.4, 0.25, 2.0, 0.1, -1.2])
    # one draw against the textbook formulas: s^2 (X^T X)^-1, s^2 = |r|^2 / (m - p)
    y = X @ theta + sigma * rng.standard_normal(m)
    est = _linear_fit(X, y)
    coef, rss, *_ = np.linalg.lstsq(X, y, rcond=None)
    cov = rss[0] / (m - p) * np.linalg.inv(X.T @ X)
    assert np.allclose(est.values, coef, rtol=1e-9, atol=1e-12)
    assert np.allclose(est.cov, cov, rtol=1e-8) and np.allclose(est.se, np.sqrt(np.diag(cov)), rtol=1e-8)
    z, ratio = [], []
    X2 = np.vstack([X, X])
    for _ in range(600):
        y = X @ theta + sigma * rng.standard_normal(m)
        est = _linear_fit(X, y)
        z.append((est.values - theta) / est.se)
        y2 = np.r_[y, X @ theta + sigma * rng.standard_normal(m)]
        ratio.append(_linear_fit(X2, y2).se / est.se)
    z = np.abs(np.array(z))
    for k in (1.0, 2.0):
        nominal = 1 - 2 * stats.t.sf(k, m - p)
        assert np.mean(z <= k) == pytest.approx(nominal, abs=0.035 if k == 1 else 0.02), (k, np.mean(z <= k))
    assert np.mean(ratio) == pytest.approx(1 / np.sqrt(2), rel=0.02), np.mean(ratio)


@pytest.mark.slow
def test_standard_errors_cover_the_truth_over_noisy_repeats(tmp_path):
    """Default camera noise (0.2 mm), three seeds: every estimate within 3 SE of the truth."""
    misses, z = 0, []
    for seed in (1, 2, 3):
        scen, data, truth = _record(tmp_path / f"s{seed}", noise=True, seed=seed)
        res = idf.identify(scen, data, dynamics=False)
        for nm, v, se in zip(res.statics.names, res.statics.values, res.statics.se):
            z.append((v - truth[nm]) / se)
            misses += abs(v - truth[nm]) > 3 * se
    assert misses == 0, z
    # and the standard errors are not vacuous: the estimates scatter on their scale
    assert 0.1 < np.sqrt(np.mean(np.square(z))) < 3.0, z


@pytest.mark.slow  # 30 statics fits of the real model (~10 s each on a loaded machine)
def test_statics_standard_errors_cover_the_truth_at_the_default_data_size(tmp_path):
    """The statics fit of the real model on the default experiment's sets (16 sets, their
    delivered pressures as played), the positions the model's equilibria under the hidden
    draw plus seeded noise (0.1 mm): ten repeats within their standard errors at the
    nominal rate (mean z^2 ~ 1), and the same sets twice (new noise) halve the variance."""
    from dataclasses import replace

    from softpcc.bench.identify import DRAW
    from softpcc.design.identify.fit import fit_statics
    from softpcc.model import dynamics as dm

    scen, data, _truth, _ = record(tmp_path, noise=False)  # the default data size
    robot = load_scenario(scen).robot()
    sets = identify_data.settled_sets(identify_data.read_data(data, robot))
    dyn = dm.dynamics(robot)
    p = dyn.p0.copy()
    for k, f in DRAW.items():
        p[dm.param_index(robot, "seg1." + k)] *= f
    exact = [replace(s, y=np.asarray(dyn.tip(dyn.equilibrium(s.u, p), p)[2]).ravel()) for s in sets]
    z, ratio = [], []
    for seed in range(10):
        rng = np.random.default_rng(seed)
        noisy = lambda: [replace(s, y=s.y + 1e-4 * rng.standard_normal(s.y.shape)) for s in exact]
        one = noisy()
        est, _ = fit_statics(robot, one, True, p0=p)
        z.append((est.values - p[[dm.param_index(robot, n) for n in est.names]]) / est.se)
        ratio.append(fit_statics(robot, one + noisy(), True, p0=p)[0].se / est.se)
    z = np.array(z)
    assert 0.5 < np.mean(z ** 2) < 1.8 and np.mean(np.abs(z) <= 2) >= 0.85, z
    assert np.median(ratio) == pytest.approx(1 / np.sqrt(2), rel=0.08), ratio


# ---------------------------------------------------------------------------
# bad data: one line naming file, row and column; nothing written
# ---------------------------------------------------------------------------
def _synthetic(path, sets=8, hold=1.5, h=0.004, drop=None, unit=None, nan_at=None):
    """A data file in results.csv's format (values arbitrary but well formed)."""
    K = int(sets * hold / h)
    t = np.arange(K) * h
    level = np.repeat(np.arange(sets) * 1000.0, int(hold / h))[:K]
    cols = {"t": t, "x": np.zeros(K), "y": np.zeros(K), "z": np.full(K, 0.064)}
    units = {"t": "s", "x": "m", "y": "m", "z": "m"}
    for j in (1, 2, 3):
        cols[f"seg1.p{j}_cmd"] = level
        cols[f"seg1.p{j}"] = level
        units[f"seg1.p{j}_cmd"] = units[f"seg1.p{j}"] = "Pa"
    if nan_at is not None:
        cols[nan_at[1]] = cols[nan_at[1]].copy()
        cols[nan_at[1]][nan_at[0] - 1] = np.nan
    if unit is not None:
        units[unit[0]] = unit[1]
    if drop:
        cols.pop(drop)
        units.pop(drop)
    write_csv(path, cols, units)
    return path


@pytest.mark.parametrize("kind, expect", [
    ("missing", ["column seg1.p2:", "missing"]),
    ("unit", ["column x", "'inch'", "expected one of 'm', 'cm', 'mm'"]),
    ("magnitude", ["column seg1.p1_cmd", "7e+06 Pa", "units line"]),
    ("nan", ["row 17, column seg1.p1_cmd", "not a finite number"]),
    ("few", ["columns seg<i>.p<j>_cmd", "3 settled", "at least 6"]),
])
def test_identify_rejects_bad_data_and_writes_nothing(tmp_path, kind, expect):
    f = tmp_path / "data.csv"
    opts = {"missing": dict(drop="seg1.p2"), "unit": dict(unit=("x", "inch")),
            "magnitude": dict(unit=("seg1.p1_cmd", "kPa")),
            "nan": dict(nan_at=(17, "seg1.p1_cmd")), "few": dict(sets=3)}[kind]
    _synthetic(f, **opts)
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "softpcc.cli", "identify",
                           str(SCENARIOS / "e1_circle.toml"), "--data", str(f), "--out", str(out)],
                          capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert str(f) in lines[0]
    for e in expect:
        assert e in lines[0], lines[0]
    assert not out.exists()


def test_units_line_required(tmp_path):
    f = _synthetic(tmp_path / "d.csv")
    text = f.read_text().splitlines()
    f.write_text("\n".join([text[0]] + text[2:]) + "\n")
    robot = load_scenario(SCENARIOS / "e1_circle.toml").robot()
    with pytest.raises(SoftPCCError, match="no units line"):
        identify_data.read_data(f, robot)


def test_settled_sets_average_the_held_part(tmp_path):
    f = _synthetic(tmp_path / "d.csv", sets=8)
    robot = load_scenario(SCENARIOS / "e1_circle.toml").robot()
    sets = identify_data.settled_sets(identify_data.read_data(f, robot))
    assert len(sets) == 8
    assert [s.u[0] for s in sets] == [1000.0 * j for j in range(8)]
    cols, _ = read_csv(f)
    assert sets[3].settled.stop == 4 * int(1.5 / 0.004)


# the second segment of a two-segment robot carries another draw than the first
DRAW2 = {"a1": 0.92, "a2": 0.95, "a4": 1.12, "a5": 1.08, "bellow_area": 0.96,
         "bellow_offset": 0.97, "damping_strain": 0.85, "damping_curvature": 1.25}


@pytest.mark.slow
def test_two_segment_hanging_robot_recovered_without_noise(tmp_path):
    """E4's robot (two segments, base down): the experiment plays and identify recovers both."""
    from softpcc.bench.identify import DRAW

    scen, data, truth, _ = record(tmp_path, noise=False, sets=12,
                                  scenario="e4_saddle_hanging_closed_loop.toml", draws=(DRAW, DRAW2))
    res = idf.identify(scen, data, tmp_path / "id", dynamics=True)
    assert len(res.statics.names) == 12
    for nm, v in zip(res.statics.names, res.statics.values):
        assert v == pytest.approx(truth[nm], rel=0.01), nm
    for nm, v in zip(res.damping.names, res.damping.values):
        assert v == pytest.approx(truth[nm], rel=0.01), nm
    assert res.regulator_keys["delay"] == pytest.approx(DELAY, abs=1e-4)
    # the covariance is the standard errors' square on its diagonal (the learning design uses it)
    assert np.allclose(np.sqrt(np.diag(res.statics.cov)), res.statics.se, rtol=1e-9)
