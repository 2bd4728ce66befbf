"""Benchmark of the identification (``softpcc bench identify``).

Data: the experiment of :func:`softpcc.design.identify.experiment.write_experiment`
(16 sets of 5 s and a chirp, E1's one-segment robot) played by the plant
FMU with a hidden parameter draw and a regulator that is not the
scenario's.  Reported: every estimate's relative error without sensor noise,
the errors in standard errors over seeded noisy repeats (default camera
noise), the scaled Jacobian's singular values (identifiability), and the
prediction of held-out sets (a second experiment with other pressures) by
the nominal and the identified model.  Speed: identify's wall time relative
to the co-simulation that produced the data, same process.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from softpcc.bench import machine
from softpcc.paths import REPO_ROOT

DRAW = {"a1": 1.10, "a2": 1.10, "a4": 0.85, "a5": 0.90, "bellow_area": 1.05,
        "bellow_offset": 1.05, "damping_strain": 1.30, "damping_curvature": 0.80}
DELAY, TAU = 0.14, 0.035


def record(tmp: Path, noise: bool, seed: int = 0, offset: int = 0, sets: int = 16,
           scenario: str = "e1_circle.toml", draws: tuple = (DRAW,)):
    """Play the experiment on the drawn plant: (experiment scenario, data file, truth, wall s).

    Segment ``i`` of the scenario's robot carries ``draws[(i - 1) % len(draws)]``.
    """
    from softpcc.design.identify.experiment import write_experiment
    from softpcc.loop.config import loop_config
    from softpcc.loop.scenario_run import run_scenario
    from softpcc.model import dynamics as dm
    from softpcc.scenario import load_scenario

    ex = write_experiment(REPO_ROOT / "scenarios" / scenario, tmp / "exp", sets=sets,
                          offset=offset)
    over = {"simulation.seed": seed}
    if not noise:
        over.update({"sensors.camera.noise_std": 0.0, "sensors.imu.noise_std": 0.0})
    sc = load_scenario(ex["scenario"], overrides=over)
    cfg = loop_config(sc)
    robot = sc.robot()
    nominal = dict(zip([v.name for v in dm.param_vars(robot)], dm.param_values(robot)))
    truth = {f"seg{i}.{k}": nominal[f"seg{i}.{k}"] * f
             for i in range(1, robot.n_segments + 1)
             for k, f in draws[(i - 1) % len(draws)].items()}
    cfg.plant_parameters = dict(truth)
    cfg.regulator.update(delay=DELAY, tau=TAU)
    t0 = time.perf_counter()
    run_scenario(sc, tmp / "data", cfg=cfg)
    return ex["scenario"], tmp / "data" / "results.csv", truth, time.perf_counter() - t0


def run(seeds: int = 5) -> dict:
    """Run the benchmark; returns a JSON-ready dict."""
    from softpcc.design import identify as idf
    from softpcc.design.identify import data as identify_data, fit as identify_fit
    from softpcc.scenario import load_scenario

    out = {"machine": machine(), "draw": DRAW, "regulator_truth": {"delay": DELAY, "tau": TAU}}
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        scen, data, truth, t_sim = record(d / "clean", noise=False)
        t0 = time.perf_counter()
        res = idf.identify(scen, data)
        t_id = time.perf_counter() - t0
        est = dict(zip(res.statics.names, res.statics.values))
        est.update(zip(res.damping.names, res.damping.values))
        out["noise_free"] = {
            "relative_error": {k: float(est[k] / v - 1) for k, v in truth.items()},
            "regulator_delay_s": res.regulator_keys["delay"], "regulator_tau_s": res.regulator_keys["tau"],
            "statics_singular_values": [float(x) for x in res.statics.singular_values],
            "statics_weakest_direction": res.statics.weakest_direction(),
            "not_identifiable": res.statics.not_identifiable,
            "identify_wall_over_cosim": t_id / t_sim}
        z = {k: [] for k in res.statics.names}
        for s in range(1, seeds + 1):
            sc_, data_, _, _ = record(d / f"noisy{s}", noise=True, seed=s)
            r = idf.identify(sc_, data_, dynamics=False)
            for k, v, se in zip(r.statics.names, r.statics.values, r.statics.se):
                z[k].append(float((v - truth[k]) / se))
            last = r
        out["noisy"] = {"seeds": seeds, "error_in_se": z,
                        "max_abs_z": float(max(abs(x) for v in z.values() for x in v)),
                        "relative_se": {k: float(s_ / abs(v)) for k, v, s_ in
                                        zip(last.statics.names, last.statics.values, last.statics.se)},
                        "statics_singular_values": [float(x) for x in last.statics.singular_values]}
        # held-out sets: other pressures, same drawn plant, noise on
        hs, hdata, _, _ = record(d / "held", noise=True, seed=9, offset=40)
        robot = load_scenario(hs).robot()
        hd = identify_data.read_data(hdata, robot)
        sets = identify_data.settled_sets(hd)
        p_id = np.array(robot_params(res.robot))
        e_nom = identify_fit.static_prediction(robot, sets, True)
        e_id = identify_fit.static_prediction(robot, sets, True, p_id)
        rn, ri = float(np.sqrt(np.mean(e_nom ** 2))), float(np.sqrt(np.mean(e_id ** 2)))
        out["held_out"] = {"sets": len(sets), "nominal_rms_m": rn, "identified_rms_m": ri,
                           "improvement": rn / ri}
    return out


def robot_params(robot):
    from softpcc.model import dynamics as dm

    return dm.param_values(robot)
