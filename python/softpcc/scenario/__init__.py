"""Scenario files: the schema (:mod:`.schema`) and the reader (:mod:`.parse`).

A scenario names everything one run needs: the robot, the desired tip
trajectory, the IK options and, for a closed-loop run, the controller,
regulators, sensors, estimator, simulation settings and outputs.  The keys,
their units and their defaults are documented in :mod:`softpcc.scenario.schema`.
"""

from softpcc.scenario.parse import load_scenario, scenario_from_dict
from softpcc.scenario.schema import (FEEDFORWARD_TERMS, CameraSpec, ControllerSpec, EstimatorSpec,
                                     IKSpec, IMUSpec, OutputsSpec, PieceSpec, RegulatorSpec,
                                     RobotSpec, Scenario, SensorsSpec, SimulationSpec,
                                     TrajectorySpec, TuningSpec, Units)

__all__ = ["load_scenario", "scenario_from_dict", "Scenario", "Units", "RobotSpec",
           "TrajectorySpec", "PieceSpec", "IKSpec", "ControllerSpec", "RegulatorSpec",
           "IMUSpec", "CameraSpec", "SensorsSpec", "EstimatorSpec", "SimulationSpec",
           "TuningSpec", "OutputsSpec", "FEEDFORWARD_TERMS"]
