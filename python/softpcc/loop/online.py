"""The reference computed during the run (``[ik] online = true``).

Offline, :func:`softpcc.loop.reference.build_reference` solves the IK of the whole
path before the run and :func:`softpcc.loop.control.feedforward_pressures` turns it
into the feedforward command.  :class:`OnlineReference` does the same work
inside the loop, one grid point at a time, as a controller on the hardware
would: each step solves the IK of the newest target (warm-started from the
previous solution, with the same compiled solver), differentiates the
reference, evaluates the inverse-dynamics feedforward and its lag inversion,
and interpolates the previewed command.

It works ahead of the loop by what the formulas need, in blocks: the
feedforward of step ``k`` is previewed to ``t_k + T``, and central
differences for the rates, the accelerations and the lag inversion each
look one point further, so the IK runs ``ceil(T / h) + 4`` points ahead of
the last row made; rows are made ``block`` steps at a time (0.1 s).
Every number is computed by the same operations as offline (same compiled
IK and feedforward, ``numpy.gradient``'s formulas, same edge cases), so an
online run reproduces the offline one bit for bit (``tests/test_online.py``).

The targets themselves are the trajectory evaluated on the control grid
(the trajectory is a known function of time).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from softpcc.loop.control import ControllerConfig, feedforward_function
from softpcc.loop.reference import smoothstep
from softpcc.errors import SoftPCCError
from softpcc.native import NativeFunction
from softpcc.model.robot import Robot




class OnlineReference:
    """IK, rates and feedforward of the reference, filled in as the loop advances.

    Parameters
    ----------
    robot : Robot
    dyn : softpcc.model.dynamics.Dynamics
    controller : ControllerConfig
        Feedforward terms, preview and lag (as :func:`feedforward_pressures`).
    targets_at : callable
        ``targets_at(t) -> (len(t), 3)`` desired tip positions [m].
    h : float
        Control period [s].
    n_steps : int
        Grid points (the run plus the preview margin, as offline).
    ik_options : softpcc.ik.IKOptions
        Must use the fast solver.
    rates : bool
        Reference rates and accelerations by central differences (else zero).
    q0, lead_in, hold
        As :func:`softpcc.loop.reference.build_reference`.
    params : array, optional
        Model parameters of the feedforward (default the robot's); not to be
        confused with the attribute ``p``, the desired tip positions.
    block : int
        Steps whose rows are made at once (the differences are evaluated on
        whole slices; the IK still runs point by point): 25 = 0.1 s at 250 Hz.

    Attributes
    ----------
    t, p, q, qd, qdd : arrays on the grid (NaN where not computed yet)
    rows : (n_steps, 2n + 3N) array
        The loop's reference row of each step: ``(q_d, qd_d, u_ff)``.
    """

    def __init__(self, robot: Robot, dyn, controller: ControllerConfig, targets_at, h: float,
                 n_steps: int, ik_options, rates: bool = True, q0=None, lead_in: float = 0.0,
                 hold: float = 0.0, params=None, block: int = 25):
        from softpcc.ik.fast import fast_solver
        from softpcc.ik.problem import _check_task, _task_params, _x0, robot_params

        if ik_options.solver != "fast":
            raise SoftPCCError(f"online IK needs the fast solver, not {ik_options.solver!r} "
                               "([ik] solver = \"fast\")")
        _check_task(robot, ik_options)
        self.robot, self.h, self.K = robot, float(h), int(n_steps)
        L0 = np.repeat([s.L0 for s in robot.segments], robot.n_ik)
        self.L0 = L0
        n, nu = L0.size, dyn.nu
        q0 = np.zeros(n) if q0 is None else np.asarray(q0, float)
        self.opts = dataclasses.replace(ik_options, x0=tuple(q0 * L0))
        self.x0 = _x0(robot, self.opts, None)
        self.x_start = q0 * L0  # the lead-in blends from here (unprojected, as offline)
        self.t = np.arange(self.K) * self.h
        self.targets = np.asarray(targets_at(self.t), float)
        self.p = self.targets.copy()
        nan = np.nan
        self.X = np.full((self.K, n), nan)      # IK solutions (before the lead-in blend)
        self.Xb = np.full((self.K, n), nan)     # ... after it
        self.err = np.full(self.K, nan)
        self.q = np.full((self.K, n), nan)
        self.rates = bool(rates and self.K > 2)
        self.qd = np.full((self.K, n), nan) if self.rates else np.zeros((self.K, n))
        self.qdd = np.full((self.K, n), nan) if self.rates else np.zeros((self.K, n))
        self.u = np.full((self.K, nu), nan)      # feedforward of each point
        self.ul = np.full((self.K, nu), nan)     # ... with the lag inverted
        self._ug = np.full((self.K, nu), nan)    # its time derivative
        self.rows = np.full((self.K, 2 * n + nu), nan)
        self.cfg = controller
        self.n, self.nu = n, nu
        if block < 1:
            raise ValueError(f"block must be >= 1, got {block!r}")
        self.block = int(block)
        self.n_lead = min(int(round((hold + lead_in) / self.h)), self.K)  # as build_reference
        self._hold, self._lead_in = float(hold), float(lead_in)
        fs = fast_solver(robot, self.opts)
        self.solver = fs.solver_name
        self._first, self._step = fs.point_calls()
        par = np.concatenate([robot_params(robot), _task_params(robot, self.opts)])
        for f in (self._first, self._step):
            f.inputs[2][:] = par
        self._ff = NativeFunction(feedforward_function(robot, dyn, tuple(controller.terms)))
        self._ff.inputs[3][:] = dyn.p0 if params is None else np.asarray(params, float)
        if not controller.use_reference_rates:
            self._ff.inputs[1][:] = 0.0
            self._ff.inputs[2][:] = 0.0
        self._xprev = None
        self._n_x = self._n_qd = self._n_qdd = self._n_u = self._n_ul = self._n_row = 0
        self.unreachable: list[int] = []

    # --- stages, each filled in index order, exactly once per index ----------
    # ``_<stage>_to(j)`` makes rows 0..j of that stage exist; the differences
    # are evaluated on whole new slices (numpy.gradient's formulas, so the
    # same operations as offline, whatever the slice)
    def _x_to(self, j: int) -> None:
        a = self._n_x
        if j < a:
            return
        tol, first, step = self.opts.tol, self._first, self._step
        for i in range(a, j + 1):
            f = first if i == 0 else step
            f.inputs[0][:] = self.x0 if i == 0 else self._xprev
            f.inputs[1][:] = self.targets[i]
            f.run()
            x, e = f.outputs[0].copy(), float(f.outputs[2][0])
            self._xprev = x  # the warm-start chain runs on the unpolished solutions
            if e > tol:  # re-solve as the offline path does
                for xs in (x, self.X[i - 1] if i > 0 else self.x0):
                    first.inputs[0][:] = xs
                    first.inputs[1][:] = self.targets[i]
                    first.run()
                    er = float(first.outputs[2][0])
                    if er < e:
                        x, e = first.outputs[0].copy(), er
                    if e <= tol:
                        break
            self.X[i], self.err[i] = x, e
            if e > tol:
                self.unreachable.append(i)
        b = j + 1
        self.Xb[a:b] = self.X[a:b]
        m = min(b, self.n_lead)
        if a < m:  # the lead-in blend from the start pose
            s = smoothstep((self.t[a:m] - self._hold) / max(self._lead_in, self.h))[:, None]
            self.Xb[a:m] = (1.0 - s) * self.x_start + s * self.X[a:m]
        self.q[a:b] = self.Xb[a:b] / self.L0
        self._n_x = b

    def _diff_to(self, f: np.ndarray, g: np.ndarray, a: int, j: int) -> None:
        """``g[a:j+1] = numpy.gradient(f, h, axis=0)[a:j+1]`` (rows of f up to j+1 exist)."""
        K, h = self.K, self.h
        lo, hi = max(a, 1), min(j, K - 2)
        if a == 0:
            g[0] = (f[1] - f[0]) / h
        if lo <= hi:
            g[lo:hi + 1] = (f[lo + 1:hi + 2] - f[lo - 1:hi]) / (2. * h)
        if j == K - 1:
            g[K - 1] = (f[K - 1] - f[K - 2]) / h

    def _qd_to(self, j: int) -> None:
        if j < self._n_qd:
            return
        self._x_to(min(j + 1, self.K - 1))
        self._diff_to(self.q, self.qd, self._n_qd, j)
        self._n_qd = j + 1

    def _qdd_to(self, j: int) -> None:
        if j < self._n_qdd:
            return
        self._qd_to(min(j + 1, self.K - 1))
        self._diff_to(self.qd, self.qdd, self._n_qdd, j)
        self._n_qdd = j + 1

    def _u_to(self, j: int) -> None:
        a = self._n_u
        if j < a:
            return
        if self.rates:
            self._qdd_to(j)
        else:
            self._x_to(j)
        ff, use_rates = self._ff, self.cfg.use_reference_rates
        ins, out = ff.inputs, ff.outputs[0]
        for i in range(a, j + 1):
            ins[0][:] = self.q[i]
            if use_rates:
                ins[1][:] = self.qd[i]
                ins[2][:] = self.qdd[i]
            ff.run()
            self.u[i] = out
        self._n_u = j + 1

    def _ul_to(self, j: int) -> None:
        a = self._n_ul
        if j < a:
            return
        K, lag = self.K, self.cfg.lag
        if lag > 0 and K > 2:
            self._u_to(min(j + 1, K - 1))
            g = self._ug
            self._diff_to(self.u, g, a, j)
            self.ul[a:j + 1] = self.u[a:j + 1] + lag * g[a:j + 1]
        else:
            self._u_to(j)
            self.ul[a:j + 1] = self.u[a:j + 1]
        self._n_ul = j + 1

    def fill(self, k: int) -> np.ndarray:
        """Compute what step ``k`` needs; returns its reference row ``(q_d, qd_d, u_ff)``.

        The rows are made ``block`` steps at a time (the IK ahead of the loop
        by the preview, the differences' reach and one block).

        Raises
        ------
        SoftPCCError
            When a target on the way is out of the robot's reach.
        """
        if k < self._n_row:
            return self.rows[k]
        K, n = self.K, self.n
        a, b = self._n_row, min(max(k + 1, self._n_row + self.block), K)
        i = np.arange(a, b)
        s = np.minimum(i + self.cfg.preview / self.h, K - 1)
        i0 = np.minimum(np.floor(s).astype(int), K - 2) if K > 1 else np.zeros(b - a, int)
        i1 = np.minimum(i0 + 1, K - 1)
        self._ul_to(int(i1[-1]))
        self._x_to(b - 1)
        if self.unreachable:
            j = self.unreachable[0]
            raise SoftPCCError(
                f"online IK: the target at t = {self.t[j]:.4g} s is out of the robot's reach "
                f"(IK residual {self.err[j]:.3g} m)")
        w = (s - i0)[:, None]
        rows = self.rows[a:b]
        rows[:, :n] = self.q[a:b]
        if self.cfg.use_reference_rates:
            self._qd_to(b - 1)
            rows[:, n:2 * n] = self.qd[a:b]
        else:
            rows[:, n:2 * n] = 0.0
        rows[:, 2 * n:] = (1.0 - w) * self.ul[i0] + w * self.ul[i1]
        self._n_row = b
        return self.rows[k]

    def finish(self, k_done: int) -> None:
        """After the run: desired tip positions of the lead-in (the blended configurations)."""
        from softpcc.model.kinematics import kinematics

        m = min(self.n_lead, self._n_x, k_done)
        if m:
            self.p[:m] = kinematics(self.robot, self.opts.model).tip(self.Xb[:m])

    @property
    def points_solved(self) -> int:
        """Grid points whose IK has been solved so far."""
        return self._n_x
