"""A toy SymbolicModel for the FMU builder tests: a damped nonlinear pendulum.

States theta [rad], omega [rad/s]; input torque per inertia u [rad/s^2];
parameters length L [m], gravity g [m/s^2], damping c [1/s]:

    theta' = omega
    omega' = -(g/L) sin(theta) - c omega + u

Outputs: theta and the tip position (x, y) = (L sin theta, -L cos theta).
``step`` is the implicit midpoint rule solved by a fixed number of Newton
iterations (unrolled, so the generated C has no solver), ``residual`` the
infinity norm of the midpoint equations at the returned state.
"""

from __future__ import annotations

import casadi as ca

from softpcc.model.symbolic import SymbolicModel, Var


def pendulum_model(name: str = "toy_pendulum", newton_iterations: int = 4,
                   theta0: float = 1.0) -> SymbolicModel:
    x = ca.SX.sym("x", 2)
    u = ca.SX.sym("u", 1)
    p = ca.SX.sym("p", 3)
    h = ca.SX.sym("h", 1)
    L, g, c = p[0], p[1], p[2]

    def f(xx):
        return ca.vertcat(xx[1], -(g / L) * ca.sin(xx[0]) - c * xx[1] + u[0])

    xdot = f(x)
    y = ca.vertcat(x[0], L * ca.sin(x[0]), -L * ca.cos(x[0]))
    ode = ca.Function("ode", [x, u, p], [xdot], ["x", "u", "p"], ["xdot"])
    output = ca.Function("output", [x, u, p], [y], ["x", "u", "p"], ["y"])

    z = ca.SX.sym("z", 2)
    jac_f = ca.Function("jac_f", [z, u, p], [ca.jacobian(f(z), z)])
    x1 = x + h * xdot                       # explicit Euler predictor
    for _ in range(newton_iterations):
        xm = 0.5 * (x + x1)
        G = x1 - x - h * f(xm)
        J = ca.SX.eye(2) - 0.5 * h * jac_f(xm, u, p)
        x1 = x1 - ca.solve(J, G)
    G = x1 - x - h * f(0.5 * (x + x1))
    step = ca.Function("step", [x, u, p, h], [x1, ca.norm_inf(G)],
                       ["x", "u", "p", "h"], ["x_next", "residual"])
    return SymbolicModel(
        name=name,
        description="Damped nonlinear pendulum (test model)",
        states=(Var("theta", "rad", "Pendulum angle from the downward vertical", theta0),
                Var("omega", "rad/s", "Angular velocity", 0.0)),
        inputs=(Var("u", "rad/s2", "Applied torque per unit inertia", 0.0),),
        parameters=(Var("L", "m", "Pendulum length", 0.5, 0.01, 10.0),
                    Var("g", "m/s2", "Gravity", 9.81, 0.0, 100.0),
                    Var("c", "1/s", "Viscous damping rate", 0.3, 0.0, 1e3)),
        outputs=(Var("angle", "rad", "Pendulum angle"),
                 Var("tip.x", "m", "Tip x position"),
                 Var("tip.y", "m", "Tip y position")),
        ode=ode, output=output, step=step,
        default_step=1e-3,
        meta={"step_tol": 1e-9},
    )


# ---- shared helpers of the FMU tests -----------------------------------------

import functools  # noqa: E402
import tempfile  # noqa: E402
from pathlib import Path  # noqa: E402

_OUT = Path(tempfile.mkdtemp(prefix="softpcc_test_fmus_"))


@functools.lru_cache(maxsize=None)
def built_fmu(kind: str, fmi_version: int, n: int = 1) -> Path:
    """Build (once per test process, using the builder's cache) a test FMU.

    kind is "plant" (the toy pendulum), "regulator", "imu" or "camera".
    """
    from softpcc.fmi import build as fmu_build

    if kind == "plant":
        return fmu_build.build_plant_fmu(pendulum_model(), _OUT, fmi_version)
    return fmu_build.build_component_fmu(kind, n, _OUT, fmi_version)


class LogRecorder:
    """Collects (status, message) pairs from an FMU's logger callback."""

    def __init__(self) -> None:
        self.messages: list[tuple[int, str]] = []

    def _add(self, status, message) -> None:
        if isinstance(message, bytes):
            message = message.decode("utf-8", "replace")
        self.messages.append((int(status), message))

    def fmi2_callbacks(self):
        from fmpy.fmi2 import (fmi2CallbackAllocateMemoryTYPE, fmi2CallbackFreeMemoryTYPE,
                               fmi2CallbackFunctions, fmi2CallbackLoggerTYPE)
        from fmpy import calloc, free

        def logger(env, name, status, category, message):
            self._add(status, message)

        cb = fmi2CallbackFunctions()
        cb.logger = fmi2CallbackLoggerTYPE(logger)
        cb.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
        cb.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
        self._keep = cb
        return cb

    def fmi3_logger(self):
        def logger(env, status, category, message):
            self._add(status, message)
        return logger

    def errors(self) -> list[str]:
        return [m for s, m in self.messages if s >= 3]
