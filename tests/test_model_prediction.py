"""The estimator's model-based prediction (``[estimator] prediction = "model"``, issue 23).

Against the plant's own state (the truth the plant FMU records, ``q.*``), on E1's circle
with the sensors' noise off, so that what is left is the filter's lag: the
constant-velocity filter follows the camera's 33 ms old frames and the IMU's samples as
if they were current; the model-based one predicts with the robot's dynamics and
compares each sample with its estimate back-predicted to when the sample was taken.
Then the disturbance observer on each estimate, on the nominal plant: what it reads as a
force there costs nominal tracking.
"""

from __future__ import annotations

import numpy as np

from helpers import SCENARIOS

QUIET = {"sensors.camera.noise_std": 0.0, "sensors.imu.noise_std": 0.0,
         "sensors.imu.quantisation": 0.0}


def _run(file, **over):
    from softpcc.loop.scenario_run import run_scenario
    from softpcc.scenario import load_scenario

    return run_scenario(load_scenario(SCENARIOS / file, overrides=over))


def _lag_and_error(res, name, t0=1.5):
    """The shift [s] of the estimate that best matches the state, and the RMS error unshifted."""
    h = res.t[1] - res.t[0]
    k0 = int(t0 / h)
    a, b = res[f"q.{name}"][k0:], res[f"q_hat.{name}"][k0:]
    shifts = np.arange(-5, 16)
    err = [np.sqrt(np.mean((a[s:] - b[:len(b) - s] if s >= 0 else a[:s] - b[-s:]) ** 2))
           for s in shifts]
    return -shifts[int(np.argmin(err))] * h, err[int(np.where(shifts == 0)[0][0])]


def test_model_prediction_lags_the_state_less_than_constant_velocity():
    """E1, noise off: the bending's estimate lags the state 4 ms with constant velocity
    (measured; 8 ms with the noise on), 0 ms with the model; its RMS error falls at least
    5x (measured 1.97 -> 0.08 1/m)."""
    out = {}
    for pred in ("constant_velocity", "model"):
        res = _run("e1_circle.toml", duration=3.0, **QUIET, **{"estimator.prediction": pred})
        out[pred] = [_lag_and_error(res, f"seg1.{c}") for c in ("kx", "ky")]
    for (lag_cv, e_cv), (lag_m, e_m) in zip(out["constant_velocity"], out["model"]):
        assert lag_cv >= 3.9e-3, out
        assert abs(lag_m) < lag_cv, out
        assert e_m < 0.2 * e_cv, out


def test_observer_on_the_model_estimate_costs_little_nominal_tracking():
    """E1's payload scenario before the payload, the observer at 2 rad/s: on the
    constant-velocity estimate it reads the estimate's lag as a force and the nominal
    tracking is 9.9x worse than without it (measured); on the model-based estimate 1.17x
    (measured).  The model-based prediction alone leaves the nominal within 5 %."""
    from softpcc.design.tuning.dob import response_metrics

    nominal = {}
    for pred, w in (("constant_velocity", 0.0), ("constant_velocity", 2.0), ("model", 0.0),
                    ("model", 2.0)):
        res = _run("e1_payload.toml", duration=5.5, **{"estimator.prediction": pred,
                                                        "controller.dob_bandwidth": w})
        nominal[pred, w] = response_metrics(res.t, res["err"], 5.0, 1.12)["nominal_rms_m"]
    base = nominal["constant_velocity", 0.0]
    assert nominal["model", 0.0] < 1.05 * base, nominal
    assert nominal["constant_velocity", 2.0] > 5.0 * base, nominal
    assert nominal["model", 2.0] < 1.5 * base, nominal
    assert nominal["model", 2.0] < 0.2 * nominal["constant_velocity", 2.0], nominal
