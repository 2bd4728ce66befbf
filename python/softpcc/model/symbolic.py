"""The contract between a symbolic (CasADi) model and the FMU builder.

A :class:`SymbolicModel` is everything :mod:`softpcc.fmi.build` needs to turn
CasADi expressions into an FMU: named, unit-carrying variables and three
CasADi functions.  The plant model of :mod:`softpcc.model.dynamics` produces one;
the builder generates C from the functions with ``casadi.CodeGenerator`` and
links it with the hand-written FMI layer in ``fmus/src``.

Function signatures (all inputs/outputs dense column vectors):

``ode(x, u, p) -> (xdot,)``
    Continuous-state derivative, for model exchange.
``output(x, u, p) -> (y,)``
    Outputs (no algebraic loops: y may depend on u only where the
    ``output_depends_on_input`` flag says so).
``step(x, u, p, h) -> (x_next, residual)``
    One implicit integration step of size ``h`` from ``x`` with ``u`` held,
    for co-simulation; ``residual`` is the infinity norm of the implicit
    equations at ``x_next`` (the FMU flags a failed step when it is large).

With ``time_input`` each of the three takes the time ``t`` [s] as one more,
last, input (the step: its start time), for models that apply a schedule of
their own (the plant's disturbances).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import casadi as ca


@dataclass(frozen=True)
class Var:
    """A scalar FMU variable.

    Parameters
    ----------
    name : str
        FMI name, e.g. ``"q[1]"`` or ``"tip.x"``.
    unit : str
        SI unit string ("m", "rad", "Pa", "1", "m/s", ...).
    description : str
        One line for the modelDescription.
    start : float
        Start value.
    min, max : float or None
        Allowed range (parameters outside it are rejected by the FMU).
    nominal : float or None
        Typical magnitude (the FMU's ``nominal``: integrators' error scaling,
        finite-difference steps); None: the builder's default for the unit.
    """

    name: str
    unit: str
    description: str
    start: float = 0.0
    min: float | None = None
    max: float | None = None
    nominal: float | None = None


@dataclass(frozen=True)
class SymbolicModel:
    """A CasADi model ready for FMU generation (see module docstring)."""

    name: str
    description: str
    states: tuple[Var, ...]
    inputs: tuple[Var, ...]
    parameters: tuple[Var, ...]
    outputs: tuple[Var, ...]
    ode: ca.Function
    output: ca.Function
    step: ca.Function
    output_depends_on_input: bool = False
    default_step: float = 1e-3
    """Largest internal step of the co-simulation integrator [s]."""
    meta: dict = field(default_factory=dict)
    time_input: bool = False
    """Whether ode, output and step take the time as their last input."""

    def __post_init__(self) -> None:
        nx, nu, np_, ny = (len(self.states), len(self.inputs),
                           len(self.parameters), len(self.outputs))
        t = [1] if self.time_input else []
        checks = [
            (self.ode, [nx, nu, np_] + t, [nx]),
            (self.output, [nx, nu, np_] + t, [ny]),
            (self.step, [nx, nu, np_, 1] + t, [nx, 1]),
        ]
        for fun, ins, outs in checks:
            got_in = [fun.size1_in(i) * fun.size2_in(i) for i in range(fun.n_in())]
            got_out = [fun.size1_out(i) * fun.size2_out(i) for i in range(fun.n_out())]
            if got_in != ins or got_out != outs:
                raise ValueError(
                    f"{self.name}: function {fun.name()} has inputs {got_in} and outputs "
                    f"{got_out}, expected {ins} and {outs}")
