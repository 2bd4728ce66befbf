"""Controller gain tuning with python-control on models linearised from the one dynamic model.

The rooms, in the order they build on each other:

* :mod:`.linear` -- the linearised loop (plant, regulator lag and delay,
  estimator lag, PD law) at operating points of the reference; python-control
  models, exact-delay frequency responses, margins and :func:`analyse`;
* :mod:`.gains` -- fixed-structure PD designs on that loop (pole placement,
  LQR projected onto PD), verified on the coupled model (:func:`design`);
* :mod:`.performance` -- the default design: minimal predicted tracking
  error under plant mismatch and sensor noise, subject to a disk margin;
* :mod:`.refine` -- co-simulation on the FMUs picks how far to go from the
  scenario's gains towards the design;
* :mod:`.tune` -- :func:`tune_scenario`, the scenario-level entry point;
* :mod:`.dob` -- the disturbance observer's bandwidth, chosen in co-simulation
  (:func:`design_dob`).
"""

from softpcc.design.tuning.linear import (
    Spec, LoopModel, OperatingPoint, loop_model_of, operating_points, scenario_operating_points,
    delay_model, regulator_model, gain_matrices, LoopModels, loop_models, loop_frf,
    siso_margins, disk_margin, analyse_point, analyse)
from softpcc.design.tuning.gains import (
    place_pd, augmented_channel, lqr_pd, Design, design)
from softpcc.design.tuning.performance import (
    MISMATCH_NAMES, mismatch_parameters, ErrorModel, error_model, replay_estimator,
    predict_errors, state_types, design_performance)
from softpcc.design.tuning.refine import (
    REFINE_STEPS, refine_in_cosim)
from softpcc.design.tuning.tune import (
    TuneResult, write_tuned_toml, tune_scenario)
from softpcc.design.tuning.dob import DobDesign, design_dob, response_metrics

__all__ = [
    "Spec", "LoopModel", "OperatingPoint", "loop_model_of", "operating_points",
    "scenario_operating_points", "delay_model", "regulator_model", "gain_matrices",
    "LoopModels", "loop_models", "loop_frf", "siso_margins", "disk_margin", "analyse_point",
    "analyse", "place_pd", "augmented_channel", "lqr_pd", "Design", "design",
    "MISMATCH_NAMES", "mismatch_parameters", "ErrorModel", "error_model",
    "replay_estimator", "predict_errors", "state_types", "design_performance",
    "REFINE_STEPS", "refine_in_cosim", "TuneResult", "write_tuned_toml", "tune_scenario",
    "DobDesign", "design_dob", "response_metrics"]
