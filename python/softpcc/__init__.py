"""softpcc: co-simulation of multi-segment extensible soft pneumatic robots.

The robot's equations live once, symbolically, in :mod:`softpcc.model.kinematics`
and :mod:`softpcc.model.dynamics` (CasADi); the IK, the controller, the
linearisation and the generated FMUs all derive from them.
"""

__version__ = "0.1.0"
