"""CasADi as an importer that optimises: an optimal-control problem on a model-exchange FMU.

:func:`point_to_point` imports an FMU with ``casadi.DaeBuilder`` (CasADi's own
FMI import, ``FmuFunction``) and solves a point-to-point move with IPOPT:
from ``x0`` to the equilibrium the FMU reaches under constant inputs
``u_goal`` (found first by Newton's method on the FMU's derivatives), over
``horizon`` seconds on ``intervals`` trapezoidal collocation intervals
(A-stable, so stiff models need no tiny step), the inputs bounded by the
FMU's ``min``/``max``::

    min  h sum_k |(u_k - u_goal) / u_scale|^2
    s.t. x_{k+1} = x_k + h/2 (f(x_k, u_k) + f(x_{k+1}, u_{k+1})),
         x_0 = x0,  x_N = x_goal,  u_min <= u_k <= u_max

``f`` is the FMU (``fmi2GetDerivatives`` through CasADi); its Jacobians come
from the FMU's ``fmi2GetDirectionalDerivative`` (``exact=True``; the plant
FMU's are CasADi's AD of its equations) or from CasADi's finite differences
of the FMU (``exact=False``).  CasADi sets the states and inputs with
``fmi2SetReal`` in Continuous-Time Mode; the softpcc FMUs accept that for the
continuous states (FMI 3.0.2's clarification, fmi-standard#1952) and, for
the plant (which has no events), for its tunable parameters.

With ``count=True`` the FMU's evaluations are counted from its log
(category ``logEvaluations``: one line per evaluation of the derivatives
and per directional derivative), read from the process's standard output
while the problem is solved.
"""

from __future__ import annotations

import os
import tempfile
import time
import zipfile
from contextlib import contextmanager
from pathlib import Path

import numpy as np

__all__ = ["point_to_point", "unzipped"]


def unzipped(fmu: Path | str, where: Path | str) -> Path:
    """The FMU unzipped into ``where/<stem>`` (DaeBuilder reads an unzipped FMU)."""
    fmu = Path(fmu)
    d = Path(where) / fmu.stem
    if not (d / "modelDescription.xml").is_file():
        zipfile.ZipFile(fmu).extractall(d)
    return d


@contextmanager
def _stdout_lines(active: bool):
    """The lines written to standard output (the FMU's log through CasADi) while active.

    CasADi's Python module prints through ``sys.stdout``; anything written to
    file descriptor 1 directly is caught too."""
    lines: list[str] = []
    if not active:
        yield lines
        return
    import ctypes
    import io
    import sys

    sys.stdout.flush()
    saved_fd, saved_py, buf = os.dup(1), sys.stdout, io.StringIO()
    with tempfile.TemporaryFile(mode="w+b") as tmp:
        os.dup2(tmp.fileno(), 1)
        sys.stdout = buf
        try:
            yield lines
        finally:
            sys.stdout = saved_py
            ctypes.CDLL(None).fflush(None)
            os.dup2(saved_fd, 1)
            os.close(saved_fd)
            tmp.seek(0)
            lines.extend(tmp.read().decode(errors="replace").splitlines())
            lines.extend(buf.getvalue().splitlines())


def point_to_point(fmu_dir: Path | str, x0, u_goal, horizon: float = 0.3,
                   intervals: int = 30, exact: bool = True, count: bool = False,
                   u_scale: float | None = None, ipopt: dict | None = None) -> dict:
    """Solve the point-to-point move of the module docstring on an unzipped ME FMU.

    Parameters
    ----------
    fmu_dir : path-like
        An unzipped FMU (:func:`unzipped`) with model exchange.
    x0 : array_like
        Initial state, in the order of ``DaeBuilder.x()``.
    u_goal : array_like
        Constant inputs whose equilibrium is the goal (order of ``DaeBuilder.u()``).
    horizon : float
        Duration of the move [s].
    intervals : int
        Collocation intervals.
    exact : bool
        The FMU's directional derivatives (True) or CasADi's finite differences.
    count : bool
        Count the FMU's evaluations from its log (see the module docstring).
    u_scale : float, optional
        Input scale in the cost (default the largest input bound).
    ipopt : dict, optional
        Extra IPOPT options.

    Returns
    -------
    dict
        ``x`` (intervals+1, nx), ``u`` (intervals+1, nu), ``x_goal``,
        ``success``, ``status``, ``iterations``, ``defect`` (largest
        collocation residual), ``wall_s`` and ``cpu_s`` of the solve
        (equilibrium and OCP), the NLP's callback counts ``n_call_*`` and,
        with ``count``, ``ode_evaluations`` and ``derivative_calls`` of the FMU.
    """
    import casadi as ca

    with tempfile.TemporaryDirectory(prefix="softpcc_ocp_") as tmp:
        where = fmu_dir if exact else _without_derivatives(fmu_dir, Path(tmp))
        with _stdout_lines(count):      # DaeBuilder's debug output: not the solve's
            dae = ca.DaeBuilder("fmu", str(where), {"debug": bool(count)})
            f = dae.create("f", ["x", "u"], ["ode"])
        return _point_to_point(ca, dae, f, x0, u_goal, horizon, intervals, count, u_scale,
                               ipopt)


def _without_derivatives(fmu_dir: Path | str, tmp: Path) -> Path:
    """A copy of the unzipped FMU whose description declares no directional derivatives,
    so that CasADi differentiates the same binary by finite differences (CasADi 3.8's
    ``uses_directional_derivatives=False`` option of ``DaeBuilder.create`` has no effect on
    the Jacobians an NLP asks for)."""
    import shutil

    d = tmp / Path(fmu_dir).name
    shutil.copytree(fmu_dir, d)
    md = d / "modelDescription.xml"
    text = md.read_text()
    for attr in ("providesDirectionalDerivative", "providesDirectionalDerivatives",
                 "providesAdjointDerivatives"):
        text = text.replace(f'{attr}="true"', f'{attr}="false"')
    md.write_text(text)
    return d


def _point_to_point(ca, dae, f, x0, u_goal, horizon, intervals, count, u_scale, ipopt):
    nx, nu = len(dae.x()), len(dae.u())
    u_lo = np.array([dae.min(n) for n in dae.u()], float)
    u_hi = np.array([dae.max(n) for n in dae.u()], float)
    x0, u_goal = np.asarray(x0, float), np.asarray(u_goal, float)
    scale = float(u_scale or np.max(np.abs(np.r_[u_lo, u_hi][np.isfinite(np.r_[u_lo, u_hi])])))
    h = horizon / intervals
    t0, c0 = time.perf_counter(), time.process_time()
    with _stdout_lines(count) as lines:
        x_goal = _equilibrium(ca, f, x0, u_goal)
        sol, stats, defect = _solve(ca, f, nx, nu, intervals, h, x0, x_goal, u_goal,
                                    u_lo, u_hi, scale, ipopt or {})
    out = {"x": sol[0], "u": sol[1], "x_goal": x_goal, "success": bool(stats["success"]),
           "status": stats["return_status"], "iterations": int(stats["iter_count"]),
           "defect": defect, "wall_s": time.perf_counter() - t0,
           "cpu_s": time.process_time() - c0}
    out.update({k: int(v) for k, v in stats.items() if k.startswith("n_call_")})
    if count:
        out["ode_evaluations"] = sum(1 for ln in lines if ln.endswith("logEvaluations] ode"))
        out["derivative_calls"] = sum(1 for ln in lines if ln.endswith("directional derivative"))
    return out


def _equilibrium(ca, f, x0: np.ndarray, u_goal: np.ndarray) -> np.ndarray:
    """The state where the FMU's derivatives vanish under ``u_goal`` (Newton from ``x0``)."""
    x = ca.MX.sym("x", len(x0))
    g = ca.Function("g", [x], [f(x, u_goal)])
    rf = ca.rootfinder("equilibrium", "newton", g, {"abstol": 1e-10, "max_iter": 50})
    return np.asarray(rf(x0)).ravel()


def _solve(ca, f, nx, nu, n, h, x0, x_goal, u_goal, u_lo, u_hi, scale, ipopt):
    X, U = ca.MX.sym("X", nx, n + 1), ca.MX.sym("U", nu, n + 1)
    Xdot = f.map(n + 1)(X, U)
    defects = X[:, 1:] - X[:, :-1] - h / 2 * (Xdot[:, :-1] + Xdot[:, 1:])
    g = ca.vertcat(ca.vec(defects), X[:, 0] - x0, X[:, n] - x_goal)
    cost = h * ca.sumsqr((U - u_goal) / scale)
    w = ca.vertcat(ca.vec(X), ca.vec(U))
    opts = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes",
            "ipopt.hessian_approximation": "limited-memory", "ipopt.tol": 1e-8,
            "ipopt.max_iter": 300, **{f"ipopt.{k}": v for k, v in ipopt.items()}}
    solver = ca.nlpsol("ocp", "ipopt", {"x": w, "f": cost, "g": g}, opts)
    guess_x = np.linspace(x0, x_goal, n + 1).T
    guess_u = np.tile(u_goal[:, None], (1, n + 1))
    lbw = np.r_[np.full(nx * (n + 1), -np.inf), np.tile(u_lo, n + 1)]
    ubw = np.r_[np.full(nx * (n + 1), np.inf), np.tile(u_hi, n + 1)]
    r = solver(x0=np.r_[guess_x.ravel(order="F"), guess_u.ravel(order="F")], lbx=lbw, ubx=ubw,
               lbg=0, ubg=0)
    wopt = np.asarray(r["x"]).ravel()
    xs = wopt[:nx * (n + 1)].reshape(n + 1, nx)
    us = wopt[nx * (n + 1):].reshape(n + 1, nu)
    defect = float(np.abs(np.asarray(r["g"]).ravel()).max())
    return (xs, us), solver.stats(), defect
