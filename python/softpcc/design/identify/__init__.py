"""Model and regulator identification from measured data (``softpcc identify``).

The rooms, in the order they build on each other:

* :mod:`.data` -- the measured record (:func:`read_data`), its quasi-static sets
  (:func:`settled_sets`) and the step responses between them;
* :mod:`.lsq` -- Gauss-Newton with a Levenberg-Marquardt safeguard, standard errors
  and identifiability (:class:`Estimate`, :func:`gauss_newton`);
* :mod:`.fit` -- the three fits: statics, regulator, damping;
* :mod:`.experiment` -- the identification experiment (``program.csv``,
  ``experiment.toml``);
* :mod:`.identification` -- :func:`identify`, the whole identification and its files.
"""

from softpcc.design.identify.data import DataSet, SettledSet, read_data, settled_sets, step_windows
from softpcc.design.identify.lsq import Estimate, gauss_newton
from softpcc.design.identify.fit import (
    DAMPING_PARAMETERS, STATIC_PARAMETERS, fit_damping, fit_regulator, fit_statics,
    static_prediction)
from softpcc.design.identify.experiment import experiment_program, write_experiment
from softpcc.design.identify.identification import (
    MIN_SETTLED_SETS, IdentifyResult, identify, robot_toml, robot_with, write_identification)

__all__ = [
    "DataSet", "SettledSet", "read_data", "settled_sets", "step_windows", "Estimate",
    "gauss_newton", "DAMPING_PARAMETERS", "STATIC_PARAMETERS", "fit_damping", "fit_regulator",
    "fit_statics", "static_prediction", "experiment_program", "write_experiment",
    "MIN_SETTLED_SETS", "IdentifyResult", "identify", "robot_toml", "robot_with",
    "write_identification"]
