"""Desired tip trajectories: the paper's, expressions in ``t``, and CSV files.

Every trajectory is returned in SI units: positions in metres, in the world
frame (Z up; a hanging robot reaches negative Z).  A trajectory is sampled
at a parameter ``t`` (``t`` is time in seconds for the paper's experiments
E1, E3, E4 and a curve parameter for S1, S2, S3).

The paper's trajectories (REFERENCE §8)
---------------------------------------
``S1``
    The "four-sided flower" of Fig. 3 for one segment (L0 = 64.4 mm, strain
    within +-10 %, ``|theta| <= 140 deg``).  The paper does not print its
    formula; softpcc defines this one, a four-petal rose lifted into 3D so
    that the segment length changes along it (mm, ``s`` in [0, 2 pi), 1000
    points without repeating the first)::

        c = cos^2(2 s)                 # 1 at the four petal tips, 0 between
        r = 8 + 17 c                   # distance from the Z axis
        x = r cos s,  y = r sin s
        z = 68 - 16 c                  # low at the petal tips, high between

    By the analytic IK of one extensible constant-curvature segment
    (REFERENCE §3), ``L = |p| (theta/2) / sin(theta/2)`` runs over
    59.67 .. 68.63 mm (strain -7.3 % .. +6.6 %) and ``theta = 2 atan2(r, z)``
    stays below 52 deg: every point is reachable with a margin of about 3 %
    of L0 to the strain bounds (``tests/test_trajectories.py`` checks it).
``S2``
    Four-petal flower around c = (100, 100, 100) mm from the authors' code,
    four pieces of 250 points each (``numpy.linspace`` including both ends,
    so consecutive pieces share their end point, the centre c).
``S3``
    Circle ``X = 175 + 50 cos t, Y = 100 + 50 sin t`` mm for the planar
    four-segment robot.  A planar robot bends in the world X-Z plane, so the
    paper's (X, Y) are the world (x, z) and y = 0.  ``t`` in [0, 2 pi),
    1000 points.
``E1``
    ``X = 20 cos 6t, Y = 20 sin 6t, Z = 60`` mm, ``t`` in seconds.
``E3``
    Hanging spiral ``X = 0.05 cos 0.4t, Y = 0.05 sin 0.4t,
    Z = -0.11 - 0.0005 t`` m.
``E4``
    Hanging saddle ``X = 0.05 cos 0.4t, Y = 0.05 sin 0.4t,
    Z = -0.11 - 0.05 sin 0.4t cos 0.4t`` m.

(E2 is the S1 flower followed in closed loop.)

Expressions
-----------
:func:`compile_expression` turns a string such as ``"0.02*cos(6*t)"`` into a
vectorised function of a NumPy array ``t``.  The string is parsed with
:mod:`ast` and only numbers, the variable ``t``, the constants ``pi`` and
``e``, the operators ``+ - * / **`` and the functions ``sin cos tan abs
sqrt exp log`` are accepted; nothing is ever passed to :func:`eval`.
Trigonometric functions take radians whatever the scenario's angle unit.
"""

from __future__ import annotations

import ast
import csv
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from softpcc.errors import NO_VALUE, ScenarioError

__all__ = [
    "LENGTH_UNITS", "ANGLE_UNITS", "Trajectory", "Piece", "Expression",
    "compile_expression", "evaluate_constant", "expr_trajectory", "load_csv_trajectory",
    "paper_trajectory", "PAPER_TRAJECTORIES",
    "s1_flower", "s1_flower_at", "s2_flower", "s2_flower_at", "s3_circle", "s3_circle_at",
    "e1_circle", "e1_circle_at", "e3_spiral", "e3_spiral_at", "e4_saddle", "e4_saddle_at",
    "single_segment_reach", "to_si",
]

LENGTH_UNITS = {"m": 1.0, "mm": 1e-3}
"""Length units a scenario may declare, with their factor to metres."""
ANGLE_UNITS = {"rad": 1.0, "deg": math.pi / 180.0}
"""Angle units a scenario may declare, with their factor to radians."""



def to_si(value, scale: float):
    """``value * scale``, dividing by 1000 for mm so that e.g. 64.4 mm is exactly 0.0644 m."""
    if scale == 1e-3:
        return value / 1000.0
    return value * scale


# --------------------------------------------------------------------------
# Trajectory container
# --------------------------------------------------------------------------

@dataclass(frozen=True)
class Piece:
    """One piece of a piecewise trajectory: ``p(t)`` for ``t`` in ``[t_start, t_end]``.

    Parameters
    ----------
    t_start, t_end : float
        Parameter range (``t_end >= t_start``).
    points : int
        Number of samples, ``numpy.linspace`` over the range.
    func : callable
        ``func(t) -> (len(t), 3)`` positions in metres.
    endpoint : bool
        Whether the samples include ``t_end``.
    """

    t_start: float
    t_end: float
    points: int
    func: Callable[[np.ndarray], np.ndarray]
    endpoint: bool = True

    @property
    def span(self) -> float:
        """Length of the parameter range."""
        return self.t_end - self.t_start

    def sample_t(self) -> np.ndarray:
        """The piece's sample parameters."""
        return np.linspace(self.t_start, self.t_end, self.points, endpoint=self.endpoint)


@dataclass(frozen=True)
class Trajectory:
    """A sampled desired tip path, and a way to evaluate it at any instant.

    Parameters
    ----------
    name : str
        Short description.
    t : ndarray, shape (N,)
        Sample parameters (time in s for time-based trajectories).
    P : ndarray, shape (N, 3)
        Sampled positions [m].
    elapsed : ndarray, shape (N,)
        Parameter elapsed since the start at each sample, accumulated over
        pieces (equal to ``t - t[0]`` for a single piece).  A closed-loop run
        at time ``tau`` [s] follows the point whose elapsed parameter is
        ``tau / time_scale`` (see :meth:`at_elapsed`).
    pieces : tuple of Piece
        For analytic trajectories, the pieces; empty for sampled (CSV) ones,
        which are interpolated linearly.
    """

    name: str
    t: np.ndarray
    P: np.ndarray
    elapsed: np.ndarray
    pieces: tuple[Piece, ...] = field(default=())

    @property
    def span(self) -> float:
        """Total parameter range: the sum of the pieces' ranges (analytic), or
        the elapsed parameter of the last sample (sampled)."""
        if self.pieces:
            return float(sum(pc.span for pc in self.pieces))
        return float(self.elapsed[-1]) if len(self.elapsed) else 0.0

    def __len__(self) -> int:
        return len(self.t)

    def at_elapsed(self, u: np.ndarray | float) -> np.ndarray:
        """Positions [m] at elapsed parameter ``u``, shape ``(len(u), 3)``.

        ``u`` is clamped to ``[0, span]``: before the start the first point,
        after the end the last point is held.  Analytic trajectories are
        evaluated exactly, sampled ones interpolated linearly.
        """
        u = np.clip(np.atleast_1d(np.asarray(u, dtype=float)), 0.0, self.span)
        if not self.pieces:
            return np.stack([np.interp(u, self.elapsed, self.P[:, k]) for k in range(3)], axis=1)
        out = np.empty((u.size, 3))
        done = np.zeros(u.size, dtype=bool)
        offset = 0.0
        for i, pc in enumerate(self.pieces):
            last = i == len(self.pieces) - 1
            sel = ~done & ((u <= offset + pc.span) | last)
            if sel.any():
                tt = pc.t_start + (u[sel] - offset)
                out[sel] = pc.func(tt)
                done |= sel
            offset += pc.span
        return out


def _from_pieces(name: str, pieces: Sequence[Piece]) -> Trajectory:
    ts, Ps, us = [], [], []
    offset = 0.0
    for pc in pieces:
        t = pc.sample_t()
        ts.append(t)
        Ps.append(np.asarray(pc.func(t), dtype=float).reshape(len(t), 3))
        us.append(offset + (t - pc.t_start))
        offset += pc.span
    return Trajectory(name=name, t=np.concatenate(ts), P=np.concatenate(Ps),
                      elapsed=np.concatenate(us), pieces=tuple(pieces))


def _stack(x, y, z, t) -> np.ndarray:
    n = np.shape(t)
    return np.stack([np.broadcast_to(np.asarray(c, dtype=float), n) for c in (x, y, z)], axis=-1)


# --------------------------------------------------------------------------
# The paper's trajectories
# --------------------------------------------------------------------------

S1_R0_MM, S1_R1_MM, S1_Z0_MM, S1_Z1_MM = 8.0, 17.0, 68.0, -16.0
"""S1 flower: ``r = R0 + R1 c``, ``z = Z0 + Z1 c`` with ``c = cos^2(2s)`` [mm]."""


def s1_flower_at(t: np.ndarray) -> np.ndarray:
    """The S1 four-sided flower at curve parameter ``t`` [rad] (module docstring), in m."""
    t = np.asarray(t, dtype=float)
    c = np.cos(2.0 * t) ** 2
    r = S1_R0_MM + S1_R1_MM * c
    return _stack(r * np.cos(t), r * np.sin(t), S1_Z0_MM + S1_Z1_MM * c, t) / 1000.0


def s1_flower(points: int = 1000) -> tuple[np.ndarray, np.ndarray]:
    """S1: 1000-point four-sided flower for one segment of 64.4 mm.

    Returns
    -------
    t : ndarray, shape (points,)
        Curve parameter in ``[0, 2 pi)`` [rad].
    P : ndarray, shape (points, 3)
        Positions [m].
    """
    tr = paper_trajectory("S1", points=points)
    return tr.t, tr.P


def _s2_piece(k: int, t: np.ndarray) -> np.ndarray:
    c, s = np.cos(t), np.sin(t)
    if k == 0:
        return _stack(100 + 30 * c, 100 - 15 * np.abs(c), 100 + 30 * s * c, t) / 1000.0
    if k == 1:
        return _stack(100 + 30 * s * c, 100 + 30 * c, 100 + 15 * np.abs(c), t) / 1000.0
    if k == 2:
        return _stack(100 + 30 * s * c, 100 + 30 * c, 100 - 15 * np.abs(c), t) / 1000.0
    return _stack(100 + 30 * c, 100 + 15 * np.abs(c), 100 + 30 * s * c, t) / 1000.0


S2_RANGES = ((-math.pi / 2, math.pi / 2), (math.pi / 2, 3 * math.pi / 2),
             (3 * math.pi / 2, 5 * math.pi / 2), (5 * math.pi / 2, 7 * math.pi / 2))
"""Parameter ranges of the four S2 pieces [rad]."""


def s2_flower_at(t: np.ndarray) -> np.ndarray:
    """The S2 flower at parameter ``t`` in ``[-pi/2, 7 pi/2]``, piecewise, in m.

    The pieces meet at the centre (100, 100, 100) mm, so the curve is
    continuous; at a shared end the earlier piece is used.
    """
    t = np.asarray(t, dtype=float)
    flat = t.reshape(-1)
    out = np.empty((flat.size, 3))
    k = np.searchsorted([r[1] for r in S2_RANGES[:-1]], flat, side="left")
    for i in range(4):
        sel = k == i
        if sel.any():
            out[sel] = _s2_piece(i, flat[sel])
    return out.reshape(t.shape + (3,))


def s2_flower() -> tuple[np.ndarray, np.ndarray]:
    """S2: the four-petal flower of REFERENCE §8, four pieces of 250 points.

    Returns
    -------
    t : ndarray, shape (1000,)
        Parameter [rad], non-decreasing; each piece is ``linspace`` over its
        range with both ends, so the piece boundaries appear twice.
    P : ndarray, shape (1000, 3)
        Positions [m].
    """
    tr = paper_trajectory("S2")
    return tr.t, tr.P


def s3_circle_at(t: np.ndarray) -> np.ndarray:
    """The S3 circle (paper's X, Y -> world x, z; y = 0) at parameter ``t`` [rad], in m."""
    t = np.asarray(t, dtype=float)
    return _stack(175 + 50 * np.cos(t), 0.0, 100 + 50 * np.sin(t), t) / 1000.0


def s3_circle(points: int = 1000) -> tuple[np.ndarray, np.ndarray]:
    """S3: circle of radius 50 mm about (175, 0, 100) mm in the X-Z plane.

    Returns ``(t, P)``, ``t`` in ``[0, 2 pi)``, ``P`` (points, 3) in m.
    """
    tr = paper_trajectory("S3", points=points)
    return tr.t, tr.P


def e1_circle_at(t: np.ndarray) -> np.ndarray:
    """E1 circle at time ``t`` [s], in m."""
    t = np.asarray(t, dtype=float)
    return _stack(20 * np.cos(6 * t), 20 * np.sin(6 * t), 60.0, t) / 1000.0


def e1_circle(t_end: float = 2 * math.pi / 6, points: int = 1000) -> tuple[np.ndarray, np.ndarray]:
    """E1: circle of 20 mm radius at height 60 mm, 6 rad/s; ``t`` in ``[0, t_end]`` s."""
    tr = paper_trajectory("E1", t_end=t_end, points=points)
    return tr.t, tr.P


def e3_spiral_at(t: np.ndarray) -> np.ndarray:
    """E3 hanging spiral at time ``t`` [s], in m."""
    t = np.asarray(t, dtype=float)
    return _stack(0.05 * np.cos(0.4 * t), 0.05 * np.sin(0.4 * t), -0.11 - 0.0005 * t, t)


def e3_spiral(t_end: float = 2 * math.pi / 0.4, points: int = 1000) -> tuple[np.ndarray, np.ndarray]:
    """E3: descending spiral below a hanging base; ``t`` in ``[0, t_end]`` s."""
    tr = paper_trajectory("E3", t_end=t_end, points=points)
    return tr.t, tr.P


def e4_saddle_at(t: np.ndarray) -> np.ndarray:
    """E4 hanging saddle at time ``t`` [s], in m."""
    t = np.asarray(t, dtype=float)
    w = 0.4 * t
    return _stack(0.05 * np.cos(w), 0.05 * np.sin(w), -0.11 - 0.05 * np.sin(w) * np.cos(w), t)


def e4_saddle(t_end: float = 2 * math.pi / 0.4, points: int = 1000) -> tuple[np.ndarray, np.ndarray]:
    """E4: saddle below a hanging base; ``t`` in ``[0, t_end]`` s."""
    tr = paper_trajectory("E4", t_end=t_end, points=points)
    return tr.t, tr.P


@dataclass(frozen=True)
class _PaperDef:
    func: Callable[[np.ndarray], np.ndarray]
    t_start: float
    t_end: float
    points: int
    endpoint: bool
    time_based: bool
    fixed: bool
    description: str


PAPER_TRAJECTORIES: dict[str, _PaperDef] = {
    "S1": _PaperDef(s1_flower_at, 0.0, 2 * math.pi, 1000, False, False, False,
                    "S1 four-sided flower, one segment (softpcc's definition)"),
    "S2": _PaperDef(s2_flower_at, -math.pi / 2, 7 * math.pi / 2, 1000, True, False, True,
                    "S2 four-petal flower around (100, 100, 100) mm"),
    "S3": _PaperDef(s3_circle_at, 0.0, 2 * math.pi, 1000, False, False, False,
                    "S3 circle, X-Z plane"),
    "E1": _PaperDef(e1_circle_at, 0.0, 2 * math.pi / 6, 1000, True, True, False,
                    "E1 circle, 20 mm at 6 rad/s"),
    "E3": _PaperDef(e3_spiral_at, 0.0, 2 * math.pi / 0.4, 1000, True, True, False,
                    "E3 hanging spiral"),
    "E4": _PaperDef(e4_saddle_at, 0.0, 2 * math.pi / 0.4, 1000, True, True, False,
                    "E4 hanging saddle"),
}
"""The paper's trajectories by name: formula, default range and points."""


def paper_trajectory(name: str, t_start: float | None = None, t_end: float | None = None,
                     points: int | None = None) -> Trajectory:
    """One of the paper's trajectories as a :class:`Trajectory` (metres).

    Parameters
    ----------
    name : {"S1", "S2", "S3", "E1", "E3", "E4"}
        See the module docstring.
    t_start, t_end : float, optional
        Parameter range (s for E1/E3/E4); defaults: S1, S3 ``[0, 2 pi)``,
        E1 one revolution ``[0, pi/3]``, E3/E4 one revolution ``[0, 5 pi]``.
        S2 is fixed and takes neither.
    points : int, optional
        Number of samples (default 1000).  S2 always has 4 x 250.
    """
    try:
        d = PAPER_TRAJECTORIES[name]
    except KeyError:
        raise ValueError(f"unknown paper trajectory {name!r} "
                         f"(one of {', '.join(PAPER_TRAJECTORIES)})") from None
    if d.fixed:
        if t_start is not None or t_end is not None or points is not None:
            raise ValueError(f"{name} is fixed by REFERENCE §8: no t_start, t_end or points")
        pieces = [Piece(a, b, 250, lambda t, k=k: _s2_piece(k, t)) for k, (a, b) in enumerate(S2_RANGES)]
        return _from_pieces(d.description, pieces)
    a = d.t_start if t_start is None else float(t_start)
    b = d.t_end if t_end is None else float(t_end)
    n = d.points if points is None else int(points)
    if not b > a or n < 2:
        raise ValueError(f"{name}: need t_end > t_start and points >= 2")
    # the closed curves are sampled without repeating the start when the
    # default full turn is used; a user-given range is sampled with both ends
    endpoint = d.endpoint or (t_start is not None or t_end is not None)
    piece = Piece(a, b, n, d.func, endpoint=endpoint)
    return _from_pieces(d.description, [piece])


def single_segment_reach(P: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Analytic IK of one extensible CC segment (REFERENCE §3), for reachability checks.

    Parameters
    ----------
    P : ndarray, shape (N, 3)
        Tip positions [m] in the base frame (segment along +Z at rest).

    Returns
    -------
    L : ndarray, shape (N,)
        Arc length ``|p| (theta/2) / sin(theta/2)`` [m] (``z`` at ``r = 0``).
    theta : ndarray, shape (N,)
        Bending angle ``2 atan2(r, z)`` [rad].
    phi : ndarray, shape (N,)
        Bending-plane angle ``atan2(y, x)`` [rad] (0 where ``r = 0``).
    """
    P = np.asarray(P, dtype=float).reshape(-1, 3)
    r = np.hypot(P[:, 0], P[:, 1])
    theta = 2.0 * np.arctan2(r, P[:, 2])
    half = theta / 2.0
    norm = np.linalg.norm(P, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = np.where(np.abs(half) > 1e-8, half / np.sin(half), 1.0 + half**2 / 6.0)
    L = norm * ratio
    phi = np.where(r > 0, np.arctan2(P[:, 1], P[:, 0]), 0.0)
    return L, theta, phi


# --------------------------------------------------------------------------
# Safe expressions in t
# --------------------------------------------------------------------------

_FUNCTIONS: dict[str, Callable[[np.ndarray], np.ndarray]] = {
    "sin": np.sin, "cos": np.cos, "tan": np.tan, "abs": np.abs,
    "sqrt": np.sqrt, "exp": np.exp, "log": np.log,
}
_CONSTANTS = {"pi": math.pi, "e": math.e}
_BINOPS = {ast.Add: np.add, ast.Sub: np.subtract, ast.Mult: np.multiply,
           ast.Div: np.divide, ast.Pow: np.power}
_UNOPS = {ast.UAdd: np.positive, ast.USub: np.negative}
_MAX_EXPR_CHARS = 2000
_ALLOWED_TEXT = ("numbers, t, pi, e, + - * / ** and sin cos tan abs sqrt exp log")


class Expression:
    """A compiled expression in ``t``; call it with a NumPy array.

    Use :func:`compile_expression` to build one.  ``expr(t)`` returns an
    array of ``t``'s shape (constants are broadcast) in the units the string
    was written in.
    """

    def __init__(self, source: str, fn: Callable[[np.ndarray], np.ndarray]) -> None:
        self.source = source
        self._fn = fn

    def __call__(self, t: np.ndarray | float) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        with np.errstate(all="ignore"):
            v = self._fn(t)
        return np.broadcast_to(np.asarray(v, dtype=float), t.shape).copy()

    def __repr__(self) -> str:
        return f"Expression({self.source!r})"


def compile_expression(source: str | int | float, *, file: str | os.PathLike | None = None,
                       key: str | None = None, variables: Sequence[str] = ("t",)) -> Expression:
    """Compile a formula in ``t`` into a vectorised function, safely.

    Parameters
    ----------
    source : str or number
        E.g. ``"100 + 30*cos(t)"``; a number is a constant.
    file, key : optional
        Where the expression comes from, for error messages.
    variables : sequence of str
        Names of the free variables (default just ``t``); the compiled
        function takes them positionally.

    Raises
    ------
    ScenarioError
        Syntax error, an unknown name, or a construct outside the whitelist
        (numbers, the variables, ``pi``, ``e``, ``+ - * / **``, unary ``-``,
        and ``sin cos tan abs sqrt exp log``), naming file, key and value.
    """
    if isinstance(source, bool) or not isinstance(source, (str, int, float)):
        raise ScenarioError(file, key, source, "must be a string expression in t or a number")
    if not isinstance(source, str):
        val = float(source)
        return Expression(repr(val), lambda *a, _v=val: np.full(np.shape(a[0]) if a else (), _v))
    text = source.strip()
    if not text:
        raise ScenarioError(file, key, source, "empty expression")
    if len(text) > _MAX_EXPR_CHARS:
        raise ScenarioError(file, key, source, f"expression longer than {_MAX_EXPR_CHARS} characters")
    try:
        tree = ast.parse(text, mode="eval")
    except SyntaxError as e:
        raise ScenarioError(file, key, source, f"invalid expression ({e.msg})") from None
    varnames = tuple(variables)

    def bad(problem: str):
        return ScenarioError(file, key, source, problem)

    def build(node: ast.AST, depth: int = 0):
        if depth > 100:
            raise bad("expression nested too deeply")
        if isinstance(node, ast.Expression):
            return build(node.body, depth + 1)
        if isinstance(node, ast.Constant):
            if isinstance(node.value, bool) or not isinstance(node.value, (int, float)):
                raise bad(f"constant {node.value!r} is not a number (allowed: {_ALLOWED_TEXT})")
            v = float(node.value)
            return lambda env, _v=v: _v
        if isinstance(node, ast.Name):
            if node.id in varnames:
                i = varnames.index(node.id)
                return lambda env, _i=i: env[_i]
            if node.id in _CONSTANTS:
                v = _CONSTANTS[node.id]
                return lambda env, _v=v: _v
            if node.id in _FUNCTIONS:
                raise bad(f"function {node.id!r} used without arguments")
            raise bad(f"unknown name {node.id!r} (allowed: {_ALLOWED_TEXT}; "
                      f"variable{'s' if len(varnames) > 1 else ''} {', '.join(varnames)})")
        if isinstance(node, ast.BinOp):
            op = _BINOPS.get(type(node.op))
            if op is None:
                raise bad(f"operator {type(node.op).__name__} not allowed (allowed: + - * / **)")
            lhs, rhs = build(node.left, depth + 1), build(node.right, depth + 1)
            return lambda env, _o=op, _l=lhs, _r=rhs: _o(np.asarray(_l(env), float),
                                                        np.asarray(_r(env), float))
        if isinstance(node, ast.UnaryOp):
            op = _UNOPS.get(type(node.op))
            if op is None:
                raise bad(f"operator {type(node.op).__name__} not allowed (allowed: unary + -)")
            arg = build(node.operand, depth + 1)
            return lambda env, _o=op, _a=arg: _o(np.asarray(_a(env), float))
        if isinstance(node, ast.Call):
            if not isinstance(node.func, ast.Name) or node.func.id not in _FUNCTIONS:
                name = node.func.id if isinstance(node.func, ast.Name) else ast.unparse(node.func)
                raise bad(f"unknown function {name!r} (allowed: {', '.join(_FUNCTIONS)})")
            if node.keywords or len(node.args) != 1:
                raise bad(f"function {node.func.id!r} takes exactly one argument")
            fn = _FUNCTIONS[node.func.id]
            arg = build(node.args[0], depth + 1)
            return lambda env, _f=fn, _a=arg: _f(np.asarray(_a(env), float))
        what = type(node).__name__
        raise bad(f"{what} not allowed in an expression (allowed: {_ALLOWED_TEXT})")

    fn = build(tree)
    return Expression(text, lambda *args, _fn=fn: _fn(args))


def evaluate_constant(source: str | int | float, *, file: str | os.PathLike | None = None,
                      key: str | None = None) -> float:
    """Value of a constant expression such as ``"-pi/2"`` or ``3.5`` (no variables).

    Raises
    ------
    ScenarioError
        As :func:`compile_expression`, or if the value is not finite.
    """
    ex = compile_expression(source, file=file, key=key, variables=())
    with np.errstate(all="ignore"):
        v = float(np.asarray(ex._fn()))
    if not math.isfinite(v):
        raise ScenarioError(file, key, source, f"is not finite ({v})")
    return v


def expr_trajectory(pieces: Sequence[dict], *, length_scale: float = 1.0,
                    file: str | os.PathLike | None = None,
                    piece_keys: Sequence[str] | None = None,
                    name: str = "expression trajectory") -> Trajectory:
    """Build a trajectory from expression pieces.

    Parameters
    ----------
    pieces : sequence of dict
        Each with ``t_start``, ``t_end`` (float), ``points`` (int), ``x``,
        ``y``, ``z`` (expression strings or numbers, see
        :func:`compile_expression`) and optionally ``endpoint`` (bool,
        default true).
    length_scale : float
        Factor from the expressions' length unit to metres (1e-3 for mm).
    file : optional
        Scenario file, for error messages.
    piece_keys : sequence of str, optional
        How to name each piece's table in errors (default ``"[trajectory]"``
        for one piece, ``"[[trajectory.pieces]] #k"`` for several).

    Raises
    ------
    ScenarioError
        On a bad expression or a non-finite value.
    """
    built = []
    for k, pc in enumerate(pieces):
        if piece_keys is not None:
            where = piece_keys[k]
        else:
            where = "[trajectory]" if len(pieces) == 1 else f"[[trajectory.pieces]] #{k + 1}"
        exprs = [compile_expression(pc[c], file=file, key=f"{where} {c}") for c in "xyz"]

        def func(t, _ex=exprs):
            return to_si(np.stack([e(t) for e in _ex], axis=-1), length_scale)

        p = Piece(float(pc["t_start"]), float(pc["t_end"]), int(pc["points"]), func,
                  endpoint=bool(pc.get("endpoint", True)))
        tt = p.sample_t()
        for c, e in zip("xyz", exprs):
            v = e(tt)
            bad = ~np.isfinite(v)
            if bad.any():
                i = int(np.argmax(bad))
                raise ScenarioError(file, f"{where} {c}", pc[c],
                                    f"not finite at t = {tt[i]:.6g} (value {v[i]})")
        built.append(p)
    return _from_pieces(name, built)


# --------------------------------------------------------------------------
# CSV trajectories
# --------------------------------------------------------------------------

CSV_COLUMNS = ("t", "x", "y", "z")
"""Columns a trajectory CSV must have (by header name; others are ignored)."""


def load_csv_trajectory(path: str | os.PathLike, *, length_scale: float = 1.0,
                        file: str | os.PathLike | None = None, key: str = "[trajectory] file",
                        value: object = NO_VALUE) -> Trajectory:
    """Read a trajectory CSV with a header naming the columns ``t, x, y, z``.

    Lines starting with ``#`` and blank lines are skipped; the first other
    line is the header (required); every further line a point.  Columns are
    found by name, other columns are ignored.  ``t`` must not decrease.

    Parameters
    ----------
    path : path-like
        The CSV file.
    length_scale : float
        Factor from the file's length unit (declared by the scenario) to m.
    file, key, value : optional
        The scenario file, key and value that named the CSV, for errors
        (default: the CSV path itself).

    Raises
    ------
    ScenarioError
        Unreadable file, missing header or column, a non-numeric or
        non-finite entry, fewer than two rows, or decreasing ``t``.
    """
    path = Path(path)
    if file is None:
        file, key, value = path, None, NO_VALUE
    try:
        with open(path, newline="", encoding="utf-8") as fh:
            rows = [r for r in csv.reader(fh)]
    except (OSError, UnicodeDecodeError) as e:
        reason = e.strerror if isinstance(e, OSError) and e.strerror else str(e)
        raise ScenarioError(file, key, value, f"cannot read CSV {path}: {reason}") from None
    except csv.Error as e:
        raise ScenarioError(file, key, value, f"invalid CSV {path}: {e}") from None
    numbered = [(i + 1, [c.strip() for c in r]) for i, r in enumerate(rows)]
    numbered = [(i, r) for i, r in numbered if any(r) and not r[0].startswith("#")]
    if not numbered:
        raise ScenarioError(file, key, value, f"CSV {path} is empty (header t,x,y,z required)")
    _, header = numbered[0]
    missing = [c for c in CSV_COLUMNS if c not in header]
    if missing:
        def _isnum(s):
            try:
                float(s)
                return True
            except ValueError:
                return False
        if all(_isnum(c) for c in header if c):
            problem = f"CSV {path} has no header (first line must name the columns t,x,y,z)"
        else:
            problem = (f"CSV {path} header lacks column{'s' if len(missing) > 1 else ''} "
                       f"{', '.join(missing)} (has: {', '.join(header)})")
        raise ScenarioError(file, key, value, problem)
    idx = [header.index(c) for c in CSV_COLUMNS]
    data = np.empty((len(numbered) - 1, 4))
    for j, (lineno, r) in enumerate(numbered[1:]):
        for k, (c, i) in enumerate(zip(CSV_COLUMNS, idx)):
            cell = r[i] if i < len(r) else ""
            try:
                v = float(cell)
            except ValueError:
                v = float("nan")
            if not math.isfinite(v):
                raise ScenarioError(file, key, value,
                                    f"CSV {path} line {lineno}: column {c} = {cell!r} is not a finite number")
            data[j, k] = v
    if len(data) < 2:
        raise ScenarioError(file, key, value, f"CSV {path} needs at least 2 points, has {len(data)}")
    t = data[:, 0]
    dec = np.nonzero(np.diff(t) < 0)[0]
    if dec.size:
        lineno = numbered[1 + dec[0] + 1][0]
        raise ScenarioError(file, key, value, f"CSV {path} line {lineno}: t decreases")
    P = to_si(data[:, 1:], length_scale)
    return Trajectory(name=f"CSV {path.name}", t=t, P=P, elapsed=t - t[0])
