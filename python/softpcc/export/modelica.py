"""The Modelica package ``modelica/SoftPCC``: generation from CasADi and checks with Rumoca.

What is generated and what is written by hand
---------------------------------------------
The package is hand-written except for one file per robot layout,
``SoftPCC/Robots/<Layout>.mo`` (e.g. ``Seg1Spatial.mo``), which
:func:`write_robot_package` generates from :mod:`softpcc.model.dynamics`:

* the functions ``massMatrix``, ``coriolisForces``, ``gravityForces`` and
  ``tipKinematics``, whose bodies are CasADi's SX graph of ``M(q)``,
  ``C(q, q') q'``, ``G(q)`` and the forward kinematics written out as Modelica
  algorithm statements (single assignment, ``w[k] := ...``, inputs by their
  names, single-use intermediates inlined) -- see :func:`sx_to_modelica`;
* the models ``Plant`` and ``Controller``, which are short templates: named,
  typed states and parameters with the robot's numbers and the hand-readable
  equation ``M(q) der(q') + C(q, q') q' + G(q) + K(q) + D q' = H u``, where
  ``K``, ``D`` and ``H`` are the hand-written functions of
  ``SoftPCC.Plant`` (closed forms of :mod:`softpcc.model.dynamics`).

The sections plant (:mod:`softpcc.model.sections`) has packages of its own
(:data:`SECTION_LAYOUTS`, :func:`sections_robot_package`, e.g.
``Seg1PlanarS3.mo``) in which every term, K, D q' and H too, is generated
from ``build_symbols(..., sections=n)``: a ``Plant`` only (the controller
is the PCC one, as in the co-simulation).

Rumoca
------
:func:`session`, :func:`load` and :func:`check` compile a model of the
package with Rumoca (``pip install rumoca``) and report its structure
(equations, unknowns, balance); :func:`simulate` runs Rumoca's simulator.
Rumoca 0.10 rejects time-varying ``inputs=`` in ``Model.simulate``, so the
test models in ``SoftPCC.Tests`` drive the components with sources written in
Modelica.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np

from softpcc.paths import REPO_ROOT
from softpcc.model import dynamics as dyn_mod
from softpcc.model import plant as plant_mod
from softpcc.model import names as names_mod
from softpcc.model.robot import Robot, make_robot

ROOT = REPO_ROOT / "modelica"
"""Directory holding the package ``SoftPCC`` (the Modelica library root)."""
PACKAGE = ROOT / "SoftPCC"

# ---------------------------------------------------------------------------
# SX graph -> Modelica algorithm
# ---------------------------------------------------------------------------
# operator -> (Modelica template, precedence of the result, min precedence of each operand)
# precedences: 1 additive (also unary minus), 2 multiplicative, 3 power, 9 atom / call;
# a right operand of the same level is parenthesised, so CasADi's evaluation order is kept
_BIN = {ca.OP_ADD: ("{0} + {1}", 1, (1, 2)), ca.OP_SUB: ("{0} - {1}", 1, (1, 2)),
        ca.OP_MUL: ("{0}*{1}", 2, (2, 3)), ca.OP_DIV: ("{0}/{1}", 2, (2, 3)),
        ca.OP_POW: ("{0}^{1}", 3, (9, 9)), ca.OP_CONSTPOW: ("{0}^{1}", 3, (9, 9)),
        ca.OP_ATAN2: ("atan2({0}, {1})", 9, (0, 0)), ca.OP_FMIN: ("min({0}, {1})", 9, (0, 0)),
        ca.OP_FMAX: ("max({0}, {1})", 9, (0, 0)), ca.OP_FMOD: ("rem({0}, {1})", 9, (0, 0)),
        ca.OP_LT: ("(if {0} < {1} then 1 else 0)", 9, (1, 1)),
        ca.OP_LE: ("(if {0} <= {1} then 1 else 0)", 9, (1, 1)),
        ca.OP_EQ: ("(if {0} >= {1} and {0} <= {1} then 1 else 0)", 9, (1, 1)),
        ca.OP_NE: ("(if {0} < {1} or {0} > {1} then 1 else 0)", 9, (1, 1)),
        ca.OP_AND: ("(if {0} <> 0 and {1} <> 0 then 1 else 0)", 9, (1, 1)),
        ca.OP_OR: ("(if {0} <> 0 or {1} <> 0 then 1 else 0)", 9, (1, 1)),
        ca.OP_IF_ELSE_ZERO: ("(if {0} <> 0 then {1} else 0)", 9, (1, 0)),
        ca.OP_COPYSIGN: ("(if {1} < 0 then -abs({0}) else abs({0}))", 9, (0, 1)),
        ca.OP_HYPOT: ("sqrt({0}^2 + {1}^2)", 9, (9, 9))}
_UN = {ca.OP_NEG: ("-{0}", 1, 2), ca.OP_EXP: ("exp({0})", 9, 0), ca.OP_LOG: ("log({0})", 9, 0),
       ca.OP_SQRT: ("sqrt({0})", 9, 0), ca.OP_SQ: ("{0}^2", 3, 9), ca.OP_TWICE: ("2*{0}", 2, 3),
       ca.OP_SIN: ("sin({0})", 9, 0), ca.OP_COS: ("cos({0})", 9, 0), ca.OP_TAN: ("tan({0})", 9, 0),
       ca.OP_ASIN: ("asin({0})", 9, 0), ca.OP_ACOS: ("acos({0})", 9, 0),
       ca.OP_ATAN: ("atan({0})", 9, 0), ca.OP_NOT: ("(if {0} <> 0 then 0 else 1)", 9, 1),
       ca.OP_FLOOR: ("floor({0})", 9, 0), ca.OP_CEIL: ("ceil({0})", 9, 0),
       ca.OP_FABS: ("abs({0})", 9, 0), ca.OP_SIGN: ("sign({0})", 9, 0),
       ca.OP_INV: ("1/{0}", 2, 3), ca.OP_SINH: ("sinh({0})", 9, 0), ca.OP_COSH: ("cosh({0})", 9, 0),
       ca.OP_TANH: ("tanh({0})", 9, 0), ca.OP_LOG1P: ("log(1 + {0})", 9, 2),
       ca.OP_EXPM1: ("(exp({0}) - 1)", 9, 0), ca.OP_ASSIGN: ("{0}", None, 0)}
_ATOMIC_OPS = (ca.OP_INPUT, ca.OP_CONST)
_IF_OPS = (ca.OP_LT, ca.OP_LE, ca.OP_EQ, ca.OP_NE, ca.OP_AND, ca.OP_OR, ca.OP_IF_ELSE_ZERO,
           ca.OP_COPYSIGN, ca.OP_NOT)


def _operand(v: tuple[str, int], need: int) -> str:
    text, prec = v
    return text if prec >= need else f"({text})"


def _const(v: float) -> str:
    if v == int(v) and abs(v) < 1e15:
        s = str(int(v))
    else:
        s = repr(float(v))
        if "e" in s and "." not in s.split("e")[0]:
            m, e = s.split("e")
            s = f"{m}.0e{e}"
    return f"({s})" if v < 0 else s  # negative literals are atoms in parentheses


@dataclass
class FnInput:
    """A function input: Modelica declaration and the text of each scalar element."""

    decl: str
    refs: list[str]


@dataclass
class FnOutput:
    """A function output: its name, Modelica declaration and dense shape."""

    name: str
    decl: str
    shape: tuple[int, ...]  # () scalar, (n,) vector, (n, m) matrix


def sx_to_modelica(name: str, doc: str, sx_in: list, inputs: list[FnInput], sx_out: list,
                   outputs: list[FnOutput], inline_chars: int = 72, info: str = "") -> str:
    """Write a CasADi SX expression graph as a Modelica function.

    Every SX operation becomes one single-assignment statement ``w[k] := ...``
    in the order of CasADi's algorithm (after common-subexpression
    elimination); inputs appear by their Modelica names (``q[1]``,
    ``L0[1]``), constants as literals, and an intermediate used only once is
    inlined into its user while the expression stays shorter than
    ``inline_chars``.  Outputs are dense: zero-initialised, then their
    structural non-zeros assigned.
    """
    outs = ca.cse([ca.SX(o) for o in sx_out])
    f = ca.Function(name, sx_in, outs, {"live_variables": False})
    nins = f.n_instructions()
    ops = [(f.instruction_id(k), f.instruction_input(k), f.instruction_output(k)) for k in range(nins)]
    uses: dict[int, int] = {}
    for op, i, o in ops:
        if op == ca.OP_OUTPUT:
            uses[i[0]] = uses.get(i[0], 0) + 1
        elif op not in _ATOMIC_OPS:
            for w in i:
                uses[w] = uses.get(w, 0) + 1
    val: dict[int, tuple[str, int]] = {}
    body: list[str] = []
    nw = 0
    for k, (op, i, o) in enumerate(ops):
        if op == ca.OP_INPUT:
            val[o[0]] = (inputs[i[0]].refs[i[1]], 9)
            continue
        if op == ca.OP_CONST:
            val[o[0]] = (_const(f.instruction_constant(k)), 9)
            continue
        if op == ca.OP_OUTPUT:
            oi, nz = o
            spec = outputs[oi]
            sp = f.sparsity_out(oi)
            row = sp.row()[nz]
            col = int(np.searchsorted(sp.colind(), nz, side="right") - 1)
            if len(spec.shape) == 2:
                tgt = f"{spec.name}[{row + 1}, {col + 1}]"
            elif len(spec.shape) == 1:
                tgt = f"{spec.name}[{row + 1}]"
            else:
                tgt = spec.name
            body.append(f"  {tgt} := {val[i[0]][0]};")
            continue
        if op in _BIN:
            tpl, prec, (n0, n1) = _BIN[op]
            expr = tpl.format(_operand(val[i[0]], n0), _operand(val[i[1]], n1))
        elif op in _UN:
            tpl, prec, n0 = _UN[op]
            if prec is None:
                val[o[0]] = val[i[0]]
                continue
            expr = tpl.format(_operand(val[i[0]], n0))
        else:
            raise NotImplementedError(f"CasADi operation {op} has no Modelica translation")
        if op in _IF_OPS:  # a whole right-hand side needs no parentheses
            stmt_expr = expr[1:-1]
        else:
            stmt_expr = expr
        if uses.get(o[0], 0) <= 1 and len(expr) <= inline_chars:
            val[o[0]] = (expr, prec)
        else:
            nw += 1
            body.append(f"  w[{nw}] := {stmt_expr};")
            val[o[0]] = (f"w[{nw}]", 9)
    lines = [f"function {name}", f"  \"{doc}\""]
    lines += [f"  {inp.decl}" for inp in inputs]
    lines += [f"  {out.decl}" for out in outputs]
    if nw:
        lines += ["protected", f"  Real w[{nw}] \"intermediates (single assignment, mixed units)\";"]
    lines.append("algorithm")
    for out in outputs:
        if len(out.shape) == 2:
            lines.append(f"  {out.name} := zeros({out.shape[0]}, {out.shape[1]});")
        elif len(out.shape) == 1:
            lines.append(f"  {out.name} := zeros({out.shape[0]});")
        else:
            lines.append(f"  {out.name} := 0;")
    lines += body
    ann = ("  annotation(Documentation(info=\"<html><p>Generated by softpcc.export.modelica from "
           "CasADi (softpcc.model.dynamics); do not edit.</p>" + info + "</html>\"));")
    lines += [ann, f"end {name};"]
    return "\n".join(lines)


# ---------------------------------------------------------------------------
# robot packages
# ---------------------------------------------------------------------------
_PTYPES = {"L0": "Length", "mass": "Mass", "radius": "Length", "bellow_area": "Area",
           "bellow_offset": "Length", "a1": "Energy", "a2": "Energy", "a3": "Real",
           "a4": "BendingStiffness", "a5": "BendingStiffness", "a6": "InverseAngle",
           "damping_strain": "StrainDamping", "damping_curvature": "CurvatureDamping"}
_MNAME = {"L0": "L0", "mass": "mass", "radius": "radius", "bellow_area": "A_b",
          "bellow_offset": "r_b", "a1": "a1", "a2": "a2", "a3": "a3", "a4": "a4", "a5": "a5",
          "a6": "a6", "damping_strain": "d_eps", "damping_curvature": "d_kappa"}

LAYOUTS = {
    "Seg1Spatial": dict(n_segments=1, planar=False),
    "Seg2Planar": dict(n_segments=2, planar=True),
    "Seg4Planar": dict(n_segments=4, planar=True),
}
"""Robot packages generated into ``SoftPCC/Robots`` (name -> :func:`make_robot` arguments)."""


def layout_robot(layout: str) -> Robot:
    """The default robot of a generated layout package."""
    return make_robot(**LAYOUTS[layout])


def _ptype(name: str) -> str:
    t = _PTYPES[name]
    return "Real" if t == "Real" else f"SoftPCC.Types.{t}"


def _param_inputs(robot: Robot, p_sx, used: set[str]):
    """FnInput per parameter name used, with refs for every element of p."""
    N = robot.n_segments
    refs = {}
    ins = []
    names = [nm for nm, *_ in dyn_mod._SEG_PARAMS]
    for nm in names:
        if nm in used:
            mn = _MNAME[nm]
            ins.append((nm, FnInput(f"input {_ptype(nm)} {mn}[{N}] \"per segment: "
                                    f"{dict((a, d) for a, _u, d, *_r in dyn_mod._SEG_PARAMS)[nm]}\";",
                                    [])))
    if "gravity" in used:
        ins.append(("gravity", FnInput("input SoftPCC.Types.Acceleration g "
                                       "\"gravity magnitude along world -Z\";", [])))
    for j in range(p_sx.numel()):
        if j == dyn_mod.N_SEG_PARAMS * N:
            refs[j] = "g"
        else:
            i, k = divmod(j, dyn_mod.N_SEG_PARAMS)
            refs[j] = f"{_MNAME[names[k]]}[{i + 1}]"
    return ins, refs


def _used_params(robot: Robot, p_sx, expr) -> set[str]:
    dep = np.asarray(ca.DM(ca.jacobian(ca.vec(ca.SX(expr)), p_sx).sparsity(), 1)).any(axis=0)
    names = [nm for nm, *_ in dyn_mod._SEG_PARAMS]
    out = set()
    for j in np.flatnonzero(dep):
        out.add("gravity" if j == dyn_mod.N_SEG_PARAMS * robot.n_segments
                else names[j % dyn_mod.N_SEG_PARAMS])
    return out


def _fn(robot: Robot, name: str, doc: str, qs: list, qnames: list[str], expr_outs, outputs,
        S, info: str = "", qdesc: dict | None = None) -> str:
    """Function of (q[, qd], used parameters) -> outputs."""
    n = S.q.numel()
    allexpr = ca.vertcat(*[ca.vec(ca.SX(e)) for e in expr_outs])
    used = _used_params(robot, S.p, allexpr)
    pins, refs = _param_inputs(robot, S.p, used)
    # one SX input per parameter array that is used; build it from S.p entries
    ins = []
    sx_in = []
    for qv, qn in zip(qs, qnames):
        desc = (qdesc or {"q": "generalised coordinates (eps, kx[, ky]) per segment, 1 and 1/m",
                          "qd": "their rates, 1/s and 1/(m.s)"})[qn]
        ins.append(FnInput(f"input Real {qn}[{n}] \"{desc}\";", [f"{qn}[{k + 1}]" for k in range(n)]))
        sx_in.append(qv)
    # parameters: pass p as separate inputs; elements of p not used are substituted by 0
    N = robot.n_segments
    names = [nm for nm, *_ in dyn_mod._SEG_PARAMS]
    p_parts = []
    for nm, fin in pins:
        if nm == "gravity":
            idx = [dyn_mod.N_SEG_PARAMS * N]
        else:
            k = names.index(nm)
            idx = [dyn_mod.N_SEG_PARAMS * i + k for i in range(N)]
        fin.refs = [refs[j] for j in idx]
        sym = ca.SX.sym(nm, len(idx))
        p_parts.append((idx, sym))
        ins.append(fin)
        sx_in.append(sym)
    pfull = ca.SX.zeros(S.p.numel())
    for idx, sym in p_parts:
        for a, j in enumerate(idx):
            pfull[j] = sym[a]
    subs = [ca.substitute(ca.SX(e), S.p, pfull) for e in expr_outs]
    return sx_to_modelica(name, doc, sx_in, ins, subs, outputs, info=info)


def _vec(names):
    return "{" + ", ".join(names) + "}"


def robot_package(layout: str, robot: Robot | None = None, quadrature: int = 5) -> str:
    """Text of ``SoftPCC/Robots/<layout>.mo`` for a robot (default: :data:`LAYOUTS`)."""
    robot = robot or layout_robot(layout)
    S = dyn_mod.build_symbols(robot, quadrature)
    n = S.q.numel()
    N = robot.n_segments
    planar = robot.planar
    comps = ["eps", "kx"] + ([] if planar else ["ky"])
    qn = [f"{c}[{i}]" for i in range(1, N + 1) for c in comps]
    qdn = [f"{c}_dot[{i}]" for i in range(1, N + 1) for c in comps]
    p_tip, R_tip = S.ends[-1]
    Rdot = ca.reshape(ca.jtimes(ca.vec(R_tip), S.q, S.qd), 3, 3)
    w_world = plant_mod._vee(Rdot @ R_tip.T)
    ends = ca.horzcat(*[e[0] for e in S.ends]).T  # N x 3
    fns = [
        _fn(robot, "massMatrix", "Mass matrix M(q), Gauss-Legendre quadrature of the backbone Jacobians",
            [S.q], ["q"], [S.M], [FnOutput("M", f"output Real M[{n}, {n}] \"mass matrix, kg.m2 per unit q^2\";", (n, n))], S),
        _fn(robot, "coriolisForces", "Coriolis and centrifugal generalised forces C(q, q') q'",
            [S.q, S.qd], ["q", "qd"], [S.Cqd], [FnOutput("Cqd", f"output Real Cqd[{n}] \"C(q, qd) qd\";", (n,))], S),
        _fn(robot, "gravityForces", "Gravity generalised forces G(q) = dVg/dq (gravity along world -Z)",
            [S.q], ["q"], [S.G], [FnOutput("G", f"output Real G[{n}] \"gravity forces\";", (n,))], S),
        _fn(robot, "tipKinematics", "Tip position, rotation and world angular velocity (exact arc)",
            [S.q, S.qd], ["q", "qd"], [p_tip, R_tip, w_world],
            [FnOutput("p_tip", "output SoftPCC.Types.Position p_tip[3] \"tip position (world)\";", (3,)),
             FnOutput("R_tip", "output Real R_tip[3, 3](each unit=\"1\") \"tip rotation, world <- tip\";", (3, 3)),
             FnOutput("w_tip", "output SoftPCC.Types.AngularVelocity w_tip[3] \"tip angular velocity (world)\";", (3,))],
            S),
        _fn(robot, "segmentEnds", "Position of the end of each segment (camera markers, exact arc)",
            [S.q], ["q"], [ends],
            [FnOutput("p_end", f"output SoftPCC.Types.Position p_end[{N}, 3] \"end of each segment (world)\";", (N, 3))],
            S),
        f"""function inputMatrix
  "Pressure map H of this robot (fixed size; body: SoftPCC.Plant.inputMatrix)"
  input SoftPCC.Types.Length L0[{N}] "rest lengths";
  input SoftPCC.Types.Area A_b[{N}] "effective area of one bellow";
  input SoftPCC.Types.Length r_b[{N}] "distance of the bellow axes from the backbone";
  output Real H[{n}, {3 * N}] "tau = H u";
algorithm
  H := SoftPCC.Plant.inputMatrix({N}, {'true' if robot.planar else 'false'}, {n}, L0, A_b, r_b);
end inputMatrix;""",
    ]
    seg = robot.segments
    pdecl = []
    for nm, unit, desc, *_r in dyn_mod._SEG_PARAMS:
        vals = ", ".join(repr(float(getattr(s, nm))) for s in seg)
        pdecl.append(f"  parameter {_ptype(nm)} {_MNAME[nm]}[N] = {{{vals}}} \"{desc}\";")
    pdecl.append(f"  parameter SoftPCC.Types.Acceleration g = {robot.gravity!r} \"gravity along world -Z\";")
    base = "hanging (along -Z)" if robot.base == "down" else "upright (along +Z)"
    kind = "planar (X-Z plane)" if planar else "spatial"
    Q, Qd = _vec(qn), _vec(qdn)
    Qdd = _vec([f"der({x})" for x in qdn])
    call_args = {}
    for fname, expr in (("massMatrix", S.M), ("coriolisForces", S.Cqd), ("gravityForces", S.G),
                        ("tipKinematics", ca.vertcat(p_tip, ca.vec(R_tip), w_world)),
                        ("segmentEnds", ca.vec(ends))):
        used = _used_params(robot, S.p, expr)
        args = [_MNAME[nm] for nm, *_ in dyn_mod._SEG_PARAMS if nm in used]
        if "gravity" in used:
            args.append("g")
        call_args[fname] = args

    def call(fname, *qargs):
        return f"{fname}({', '.join(list(qargs) + call_args[fname])})"

    pl = "true" if planar else "false"
    state_decl = []
    units = {"eps": ("Strain", "StrainRate"), "kx": ("Curvature", "CurvatureRate"),
             "ky": ("Curvature", "CurvatureRate")}
    descs = {"eps": "strain (L - L0)/L0", "kx": "curvature x per rest length (theta_x/L0)",
             "ky": "curvature y per rest length (theta_y/L0)"}
    for c in comps:
        state_decl.append(f"  SoftPCC.Types.{units[c][0]} {c}[N](each start=0, each fixed=true) \"{descs[c]}\";")
    for c in comps:
        state_decl.append(f"  SoftPCC.Types.{units[c][1]} {c}_dot[N](each start=0, each fixed=true) \"rate of {c}\";")
    der_eqs = "\n".join(f"  der({c}) = {c}_dot;" for c in comps)
    plant = f"""model Plant
  "PCC plant, {N} segment(s), {kind}, {base}: M(q) q'' + C q' + G + K + D q' = H u"
  parameter Integer N = {N} "number of segments";
  constant Boolean planar = {pl} "planar robot (2 coordinates per segment)";
  constant Integer n = {n} "number of generalised coordinates";
{chr(10).join(pdecl)}
  SoftPCC.Interfaces.PressureInput u[3*N] "bellow gauge pressures, 3 per segment";
{chr(10).join(state_decl)}
  SoftPCC.Interfaces.PositionOutput p_tip[3] "tip position (world)";
  SoftPCC.Interfaces.RealOutput R_tip[3, 3](each unit="1") "tip rotation matrix, world <- tip";
  SoftPCC.Interfaces.AngularVelocityOutput w_tip[3] "tip angular velocity (world frame)";
  SoftPCC.Interfaces.PositionOutput p_end[N, 3] "end of each segment (camera markers, world)";
equation
{der_eqs}
  // the equations of motion, Eq. (5)-(9), q = {Q}
  {call("massMatrix", Q)}*{Qdd}
    + {call("coriolisForces", Q, Qd)}
    + {call("gravityForces", Q)}
    + SoftPCC.Plant.stiffnessForces(N, planar, n, {Q}, L0, a1, a2, a3, a4, a5, a6)
    + SoftPCC.Plant.dampingForces(N, planar, n, {Qd}, d_eps, d_kappa)
    = inputMatrix(L0, A_b, r_b)*u;
  (p_tip, R_tip, w_tip) = {call("tipKinematics", Q, Qd)};
  p_end = {call("segmentEnds", Q)};
  annotation(Documentation(info="<html>
<p>Extensible piecewise-constant-curvature soft robot of softpcc
(<code>softpcc.model.plant.plant_model(make_robot({N}, planar={planar}))</code>), the same equations
as the plant FMU <code>softpcc_plant_{robot.layout}</code>. The state of segment i is
(eps[i], kx[i]{'' if planar else ', ky[i]'}) with the curvatures per unit rest length;
M, C q' and G are the generated functions of this package, K, D and H the hand-written
closed forms of <code>SoftPCC.Plant</code>. Parameters default to <code>softpcc.model.robot.make_robot</code>.</p>
</html>"));
end Plant;"""
    controller = _controller_text(robot, Q, Qd, call, comps, pdecl, units, n, N, pl)
    text = ["within SoftPCC.Robots;",
            f"package {layout}",
            f"  \"Generated model of the default {N}-segment {kind} robot (plant, controller, dynamics functions)\"",
            "", _indent(plant), "", _indent(controller), ""]
    for fx in fns:
        text += [_indent(fx), ""]
    text += [f"  annotation(Documentation(info=\"<html><p>Generated by "
             f"<code>softpcc.export.modelica.write_robot_package('{layout}')</code> from the CasADi model "
             f"(softpcc.model.dynamics, quadrature = {quadrature}); do not edit: regenerate.</p></html>\"));",
             f"end {layout};", ""]
    return "\n".join(text)


def _controller_text(robot, Q, Qd, call, comps, pdecl, units, n, N, pl):
    qdes = []
    for c in comps:
        qdes.append(f"  SoftPCC.Interfaces.RealInput {c}_ref[N](each unit=\"{'1' if c == 'eps' else '1/m'}\") \"reference {c}\";")
    for c in comps:
        qdes.append(f"  SoftPCC.Interfaces.RealInput {c}_meas[N](each unit=\"{'1' if c == 'eps' else '1/m'}\") \"estimated {c}\";")
        qdes.append(f"  SoftPCC.Interfaces.RealInput {c}_dot_meas[N](each unit=\"{'1/s' if c == 'eps' else '1/(m.s)'}\") \"estimated rate of {c}\";")
    Qm = _vec([f"{c}_meas[{i}]" for i in range(1, N + 1) for c in comps])
    Qdm = _vec([f"{c}_dot_meas[{i}]" for i in range(1, N + 1) for c in comps])
    Qr = _vec([f"{c}_ref[{i}]" for i in range(1, N + 1) for c in comps])
    return f"""block Controller
  "Model-based controller (REFERENCE 6): feedforward K(q_d) + G(q_d), PD scaled by M(q), pressure allocation"
  parameter Integer N = {N} "number of segments";
  constant Boolean planar = {pl} "planar robot";
  constant Integer n = {n} "number of generalised coordinates";
{chr(10).join(pdecl)}
  parameter Real kp[n](each unit="1/s2") = fill(0, n) "proportional gains (accelerations per unit error)";
  parameter Real kv[n](each unit="1/s") = fill(0, n) "derivative gains";
  parameter SoftPCC.Types.Pressure p_min = {robot.p_min!r} "lowest deliverable pressure";
  parameter SoftPCC.Types.Pressure p_max = {robot.p_max!r} "highest deliverable pressure";
  parameter SoftPCC.Types.Time Ts = 0.004 "control period (250 Hz)";
{chr(10).join(qdes)}
  SoftPCC.Interfaces.PressureOutput u[3*N](each start=0, each fixed=true) "commanded bellow pressures";
equation
  when sample(0, Ts) then
    u = SoftPCC.Control.allocate(N, planar, n,
      inputMatrix(L0, A_b, r_b),
      SoftPCC.Plant.stiffnessForces(N, planar, n, {Qr}, L0, a1, a2, a3, a4, a5, a6)
        + {call("gravityForces", Qr)}
        + {call("massMatrix", Qm)}*(kv .* (zeros(n) - {Qdm}) + kp .* ({Qr} - {Qm})),
      p_min, p_max);
  end when;
  annotation(Documentation(info="<html>
<p>The law of <code>softpcc.loop.control</code> with the paper's choices (feedforward terms K and G,
q'_d = 0): tau = K(q_d) + G(q_d) + M(q) (kv (0 - q') + kp (q_d - q)), u = H^+ tau per segment,
limited by <code>SoftPCC.Control.limitPressures</code> (strain part clipped, bending part scaled).
Sampled at Ts; the reference is read at the sample instant (no preview).</p>
</html>"));
end Controller;"""


def _indent(s: str, k: int = 2) -> str:
    return "\n".join((" " * k + ln) if ln else ln for ln in s.splitlines())


def write_robot_package(layout: str, root: Path | None = None) -> Path:
    """Generate ``SoftPCC/Robots/<layout>.mo``; returns its path."""
    root = Path(root) if root else PACKAGE
    path = root / "Robots" / f"{layout}.mo"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(robot_package(layout))
    return path


def write_all(root: Path | None = None) -> list[Path]:
    """Regenerate every generated robot package (PCC :data:`LAYOUTS`, then :data:`SECTION_LAYOUTS`)."""
    return [write_robot_package(k, root) for k in LAYOUTS] + \
        [write_sections_package(k, root) for k in SECTION_LAYOUTS]


# ---------------------------------------------------------------------------
# the closed-loop example (reference table from the analytic IK)
# ---------------------------------------------------------------------------
def circle_reference(duration: float = 2.0, dt: float = 0.05, robot: Robot | None = None) -> np.ndarray:
    """Table ``(t, eps, kx, ky)`` of experiment E1 (REFERENCE §8): X = 20 cos 6t, Y = 20 sin 6t, Z = 60 mm.

    One segment, exact arc (the dynamics' kinematics): :func:`softpcc.model.kinematics.analytic_ik`.
    """
    from softpcc.model.kinematics import analytic_ik

    robot = robot or layout_robot("Seg1Spatial")
    L0 = robot.segments[0].L0
    t = np.arange(0.0, duration + 0.5 * dt, dt)
    P = np.stack([0.02 * np.cos(6 * t), 0.02 * np.sin(6 * t), np.full_like(t, 0.06)], axis=1)
    L, th, ph = analytic_ik(P)
    return np.stack([t, L / L0 - 1.0, th * np.cos(ph) / L0, th * np.sin(ph) / L0], axis=1)


def closed_loop_example(duration: float = 2.0, dt: float = 0.05) -> str:
    """Text of ``SoftPCC/Examples/ClosedLoop1Seg.mo`` (generated: its table comes from the IK)."""
    tab = circle_reference(duration, dt)
    rows = ",\n      ".join("{" + ", ".join(f"{v:.10g}" for v in r) + "}" for r in tab)
    return f'''within SoftPCC.Examples;
model ClosedLoop1Seg "Closed loop of experiment E1: one segment tracks a 20 mm circle at 60 mm height"
  parameter Real table[:, 4] = {{
      {rows}}}
    "reference (time [s], eps [1], kx [1/m], ky [1/m]) from the analytic IK of the circle";
  SoftPCC.Robots.Seg1Spatial.Controller ctrl(kv = fill(0.16, 3), kp = fill(0, 3),
    eps_ref = {{SoftPCC.Control.interpolate(table, 2, time)}},
    kx_ref = {{SoftPCC.Control.interpolate(table, 3, time)}},
    ky_ref = {{SoftPCC.Control.interpolate(table, 4, time)}},
    eps_meas = plant.eps, kx_meas = plant.kx, ky_meas = plant.ky,
    eps_dot_meas = plant.eps_dot, kx_dot_meas = plant.kx_dot, ky_dot_meas = plant.ky_dot)
    "model-based controller, the paper's single-segment gains (kv = 0.16, kp = 0)";
  SoftPCC.Regulator reg(n = 3, p_cmd = ctrl.u) "pressure regulators";
  SoftPCC.Robots.Seg1Spatial.Plant plant(u = reg.p) "the robot";
  SoftPCC.Sensors.IMU imu(R = {{plant.R_tip[1, 1], plant.R_tip[1, 2], plant.R_tip[1, 3], plant.R_tip[2, 1],
    plant.R_tip[2, 2], plant.R_tip[2, 3], plant.R_tip[3, 1], plant.R_tip[3, 2], plant.R_tip[3, 3]}},
    omega = plant.w_tip) "IMU at the tip";
  SoftPCC.Sensors.Camera camera(n = 1, marker = {{plant.p_end[1, 1], plant.p_end[1, 2], plant.p_end[1, 3]}})
    "camera tracking the tip marker";
  annotation(experiment(StopTime = {duration}), Documentation(info = "<html>
<p>Generated by <code>softpcc.export.modelica.write_examples()</code> (the table comes from
<code>softpcc.model.kinematics.analytic_ik</code>). The loop of softpcc's co-simulation with the
Modelica components: reference table, controller (feedforward K + G at the reference, PD scaled
by M(q)), regulators, plant, IMU and camera. The controller is fed the plant's true state (the
orchestrator's <code>estimator = \\"true\\"</code>); the sensors' outputs are there to be read and
for a state estimator, which is not modelled in Modelica.</p></html>"));
end ClosedLoop1Seg;
'''


def write_examples(root: Path | None = None) -> Path:
    """Generate ``SoftPCC/Examples/ClosedLoop1Seg.mo``."""
    root = Path(root) if root else PACKAGE
    path = root / "Examples" / "ClosedLoop1Seg.mo"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(closed_loop_example())
    return path


# ---------------------------------------------------------------------------
# Rumoca
# ---------------------------------------------------------------------------
MODELS = {
    # model: (what it is, simulated by the tests?)
    "SoftPCC.Robots.Seg1Spatial.Plant": "plant, 1 spatial segment",
    "SoftPCC.Robots.Seg1Spatial.Controller": "controller, 1 spatial segment",
    "SoftPCC.Robots.Seg2Planar.Plant": "plant, 2 planar segments",
    "SoftPCC.Robots.Seg2Planar.Controller": "controller, 2 planar segments",
    "SoftPCC.Robots.Seg4Planar.Plant": "plant, 4 planar segments",
    "SoftPCC.Robots.Seg4Planar.Controller": "controller, 4 planar segments",
    "SoftPCC.Robots.Seg1PlanarS3.Plant": "sections plant, 1 planar segment of 3 sections",
    "SoftPCC.Regulator": "pressure regulators",
    "SoftPCC.Sensors.IMU": "IMU",
    "SoftPCC.Sensors.Camera": "camera",
    "SoftPCC.Examples.ClosedLoop1Seg": "closed loop, experiment E1",
    "SoftPCC.Tests.PlantFreeResponse1Seg": "test: plant free response",
    "SoftPCC.Tests.PlantPressureStep1Seg": "test: plant under constant pressures",
    "SoftPCC.Tests.RegulatorStep": "test: regulator steps",
    "SoftPCC.Tests.RandomSequence": "test: noise generator",
    "SoftPCC.Tests.SectionsRate1Seg": "test: sections plant's accelerations at a state",
}
"""Every model of the package that the tests compile with Rumoca."""


def session():
    """A Rumoca session with the package root on its library path."""
    import rumoca

    return rumoca.Session(roots=[str(ROOT)])


def load(model: str, sess=None):
    """Compile ``model`` (e.g. ``"SoftPCC.Regulator"``) with Rumoca; returns a ``rumoca.Model``."""
    sess = sess or session()
    return sess.load(str(PACKAGE / "package.mo"), model=model)


@dataclass
class Check:
    """Structure of a compiled model as Rumoca reports it."""

    model: str
    n_equations: int
    n_unknowns: int
    balanced: bool
    summary: str


def check(model: str, sess=None) -> Check:
    """Compile a model and report Rumoca's structural analysis (raises Rumoca's errors)."""
    m = load(model, sess)
    st = m.structure()
    return Check(model, st.n_equations, st.n_unknowns, bool(st.is_balanced), m.summary())


def simulate(model: str, stop: float, dt: float, sess=None, m=None):
    """Simulate with Rumoca; returns the ``rumoca.Result`` (``.time``, ``result[name]``)."""
    m = m or load(model, sess)
    return m.simulate(t=(0.0, stop), dt=dt)


# ---------------------------------------------------------------------------
# names: the FMUs' scalar variables and the package's arrays
# ---------------------------------------------------------------------------
def fmu_names_in_modelica(robot: Robot | None = None) -> list[tuple[str, str, str, str]]:
    """Where each connected variable of the FMUs is in the Modelica package.

    The FMUs name every scalar as the signal it carries (``seg1.p2``, ``tip.R12``,
    :mod:`softpcc.model.dynamics`), so that FMUs connect by name; the package's
    components have array connectors (``u[3*N]``, ``R_tip[3, 3]``), which a Modelica
    user connects in one ``connect`` or binding per array.  Both are derived here
    from the same name functions and from the declarations this module writes.

    Parameters
    ----------
    robot : Robot, optional
        Default: the one-segment spatial robot of ``Robots.Seg1Spatial``.

    Returns
    -------
    list of (FMU, FMU variable, Modelica component, Modelica variable)
        E.g. ``("plant", "seg1.p2", "Robots.Seg1Spatial.Plant", "u[2]")``.
    """
    from softpcc.fmi.build import IMU_OUTPUTS, camera_output_names

    robot = robot or layout_robot("Seg1Spatial")
    N, layout = robot.n_segments, robot_layout_name(robot)
    plant, ctrl = f"Robots.{layout}.Plant", f"Robots.{layout}.Controller"
    bellows = names_mod.input_names(robot)
    states = names_mod.state_names(robot)
    rows = [("plant", f"seg{i}.{nm}", plant, f"{_MNAME[nm]}[{i}]")
            for i in range(1, N + 1) for nm, *_ in dyn_mod._SEG_PARAMS]
    rows.append(("plant", "gravity", plant, "g"))
    arr = lambda s: f"{s.split('.', 1)[1]}[{s.split('.', 1)[0][3:]}]"  # seg2.kx_dot -> kx_dot[2]
    rows += [("plant", f"{s}_start", plant, f"{arr(s)}.start") for s in states]
    rows += [("plant", b, plant, f"u[{k}]") for k, b in enumerate(bellows, 1)]
    rows += [("plant", f"q.{s}", plant, arr(s)) for s in states]
    rows += [("plant", f"tip.{c}", plant, f"p_tip[{k}]") for k, c in enumerate("xyz", 1)]
    R, W = names_mod.tip_rotation_names(), names_mod.tip_angular_velocity_names()
    rows += [("plant", r, plant, f"R_tip[{r[-2]}, {r[-1]}]") for r in R]
    rows += [("plant", w, plant, f"w_tip[{k}]") for k, w in enumerate(W, 1)]
    ends = names_mod.segment_end_names(N)
    rows += [("plant", e, plant, f"p_end[{k // 3 + 1}, {k % 3 + 1}]") for k, e in enumerate(ends)]
    rows += [("regulator", b + "_cmd", "Regulator", f"p_cmd[{k}]") for k, b in enumerate(bellows, 1)]
    rows += [("regulator", b, "Regulator", f"p[{k}]") for k, b in enumerate(bellows, 1)]
    rows += [("imu", r, "Sensors.IMU", f"R[{k}]") for k, r in enumerate(R, 1)]
    rows += [("imu", w, "Sensors.IMU", f"omega[{k}]") for k, w in enumerate(W, 1)]
    rows += [("imu", m, "Sensors.IMU", f"{'rates' if k > 3 else 'angles'}[{(k - 1) % 3 + 1}]")
             for k, m in enumerate(IMU_OUTPUTS, 1)]
    meas, vis = camera_output_names(N)
    rows += [("camera", e, "Sensors.Camera", f"marker[{k}]") for k, e in enumerate(ends, 1)]
    rows += [("camera", m, "Sensors.Camera", f"meas[{k}]") for k, m in enumerate(meas, 1)]
    rows += [("camera", v, "Sensors.Camera", f"visible[{k}]") for k, v in enumerate(vis, 1)]
    q = states[:len(states) // 2]
    rows += [("controller", f"q.{s}", ctrl, arr(s).replace("[", "_meas[")) for s in states]
    rows += [("controller", f"q_d.{s}", ctrl, arr(s).replace("[", "_ref[")) for s in q]
    rows += [("controller", b + "_cmd", ctrl, f"u[{k}]") for k, b in enumerate(bellows, 1)]
    return rows


def robot_layout_name(robot: Robot) -> str:
    """The generated package of ``robot``'s layout (:data:`LAYOUTS`), e.g. ``"Seg1Spatial"``."""
    for name, kw in LAYOUTS.items():
        if kw["n_segments"] == robot.n_segments and kw["planar"] == robot.planar:
            return name
    raise ValueError(f"no generated Modelica package for {robot.n_segments} "
                     f"{'planar' if robot.planar else 'spatial'} segment(s); have {', '.join(LAYOUTS)}")


# ---------------------------------------------------------------------------
# the sections plant (softpcc.model.sections): every term generated
# ---------------------------------------------------------------------------
SECTION_LAYOUTS = {
    "Seg1PlanarS3": dict(n_segments=1, planar=True, sections=3),
}
"""Sections-plant packages generated into ``SoftPCC/Robots`` (name -> robot and ``sections``).

Small on purpose: Rumoca's compile time grows steeply with the size of the
expressions (this 6-coordinate plant: 147 kB of Modelica, ~15 s to compile);
:func:`sections_robot_package` writes any layout -- the scenarios' default, one
spatial segment of 5 sections (15 coordinates), is 1.05 MB of Modelica (about
a minute to generate), not compiled by the tests.
"""


def sections_layout_robot(layout: str) -> tuple[Robot, int]:
    """The default robot and its number of sections of a generated sections layout."""
    kw = dict(SECTION_LAYOUTS[layout])
    sections = kw.pop("sections")
    return make_robot(**kw), sections


def _sections_coordinates(robot: Robot, sections: int) -> tuple[list[str], list[str]]:
    """The Modelica text of each coordinate and rate, in the order of
    :func:`softpcc.model.names.state_names` (segment means, then deviations)."""
    comps = ["eps", "kx"] + ([] if robot.planar else ["ky"])
    q = []
    for i in range(1, robot.n_segments + 1):
        q += [f"{c}[{i}]" for c in comps]
        q += [f"{c}_dev[{i}, {j}]" for j in range(1, sections) for c in comps]
    qd = [x.replace("[", "_dot[", 1) for x in q]
    return q, qd


def _sections_functions(robot: Robot, S, n: int, N: int) -> list[str]:
    """Every term of the equation of motion and the outputs, as generated functions."""
    p_tip, R_tip = S.ends[-1]
    Rdot = ca.reshape(ca.jtimes(ca.vec(R_tip), S.q, S.qd), 3, 3)
    w_world = plant_mod._vee(Rdot @ R_tip.T)
    ends = ca.horzcat(*[e[0] for e in S.ends]).T
    vec = lambda nm, doc: [FnOutput(nm, f"output Real {nm}[{n}] \"{doc}\";", (n,))]
    info = (f"<p>The sections plant's term: softpcc.model.dynamics.build_symbols(robot, "
            f"sections = {S.sections}).</p>")
    spec = [
        ("massMatrix", "Mass matrix M(q), Gauss-Legendre quadrature over every section",
         [S.q], ["q"], [S.M], [FnOutput("M", f"output Real M[{n}, {n}] \"mass matrix\";", (n, n))]),
        ("coriolisForces", "Coriolis and centrifugal generalised forces C(q, q') q'",
         [S.q, S.qd], ["q", "qd"], [S.Cqd], vec("Cqd", "C(q, qd) qd")),
        ("gravityForces", "Gravity generalised forces G(q) (gravity along world -Z)",
         [S.q], ["q"], [S.G], vec("G", "gravity forces")),
        ("stiffnessForces", "Elastic generalised forces K(q): each section 1/n of its segment's law",
         [S.q], ["q"], [S.K], vec("K", "elastic forces")),
        ("dampingForces", "Damping generalised forces D q': each section 1/n of its segment's damping",
         [S.qd], ["qd"], [S.D], vec("Dqd", "damping forces")),
        ("inputMatrix", "Pressure map H: every bellow acts on each section of its segment",
         [], [], [S.H], [FnOutput("H", f"output Real H[{n}, {3 * N}] \"tau = H u\";", (n, 3 * N))]),
        ("tipKinematics", "Tip position, rotation and world angular velocity (exact arcs)",
         [S.q, S.qd], ["q", "qd"], [p_tip, R_tip, w_world],
         [FnOutput("p_tip", "output SoftPCC.Types.Position p_tip[3] \"tip position (world)\";", (3,)),
          FnOutput("R_tip", "output Real R_tip[3, 3](each unit=\"1\") \"tip rotation, world <- tip\";", (3, 3)),
          FnOutput("w_tip", "output SoftPCC.Types.AngularVelocity w_tip[3] \"tip angular velocity (world)\";", (3,))]),
        ("segmentEnds", "Position of the end of each segment (exact arcs)", [S.q], ["q"], [ends],
         [FnOutput("p_end", f"output SoftPCC.Types.Position p_end[{N}, 3] \"end of each segment (world)\";", (N, 3))]),
    ]
    qdesc = {"q": "coordinates per segment: mean (eps, kx[, ky]), then the deviations of "
                  "sections 1 .. n-1; 1 and 1/m", "qd": "their rates, 1/s and 1/(m.s)"}
    texts, calls = [], {}
    for name, doc, qs, qnames, exprs, outs in spec:
        texts.append(_fn(robot, name, doc, qs, qnames, exprs, outs, S, info=info, qdesc=qdesc))
        used = _used_params(robot, S.p, ca.vertcat(*[ca.vec(ca.SX(e)) for e in exprs]))
        calls[name] = [_MNAME[nm] for nm, *_ in dyn_mod._SEG_PARAMS if nm in used] + \
            (["g"] if "gravity" in used else [])
    return texts, calls


def sections_robot_package(layout: str, robot: Robot | None = None, sections: int | None = None,
                           quadrature: int | None = None) -> str:
    """Text of ``SoftPCC/Robots/<layout>.mo`` for the sections plant.

    Unlike the PCC packages, whose K, D and H are the hand-written closed forms
    of ``SoftPCC.Plant``, every term here -- M, C q', G, K, D q', H and the
    kinematics -- is CasADi's graph of :func:`softpcc.model.dynamics.build_symbols`
    with ``sections`` (the expressions the sections plant FMU is generated from):
    the per-section law has no hand-written form to check against.

    Parameters
    ----------
    layout : str
        Package name, a key of :data:`SECTION_LAYOUTS` unless ``robot`` is given.
    robot, sections : optional
        Default: :func:`sections_layout_robot` of ``layout``.
    quadrature : int, optional
        Gauss nodes per section (default :func:`softpcc.model.sections.default_quadrature`).
    """
    from softpcc.model.sections import default_quadrature

    if robot is None:
        robot, sections = sections_layout_robot(layout)
    quadrature = quadrature or default_quadrature(sections)
    S = dyn_mod.build_symbols(robot, quadrature, sections)
    n, N = S.q.numel(), robot.n_segments
    fns, calls = _sections_functions(robot, S, n, N)
    qn, qdn = _sections_coordinates(robot, sections)
    Q, Qd, Qdd = _vec(qn), _vec(qdn), _vec([f"der({x})" for x in qdn])
    call = lambda f, *a: f"{f}({', '.join(list(a) + calls[f])})"
    plant = _sections_plant_text(robot, sections, quadrature, n, Q, Qd, Qdd, call)
    text = ["within SoftPCC.Robots;", f"package {layout}",
            f"  \"Generated sections plant: {N} segment(s) of {sections} constant-strain sections\"",
            "", _indent(plant), ""]
    text += [t for fx in fns for t in (_indent(fx), "")]
    text += [f"  annotation(Documentation(info=\"<html><p>Generated by "
             f"<code>softpcc.export.modelica.write_sections_package('{layout}')</code> from the CasADi "
             f"model (softpcc.model.dynamics.build_symbols, sections = {sections}, quadrature = "
             f"{quadrature}); do not edit: regenerate.</p></html>\"));", f"end {layout};", ""]
    return "\n".join(text)


def _sections_plant_text(robot: Robot, sections: int, quadrature: int, n: int, Q: str, Qd: str,
                         Qdd: str, call) -> str:
    from softpcc.model.sections import fastest_eigenvalue, sections_plant_model

    N, planar = robot.n_segments, robot.planar
    comps = ["eps", "kx"] + ([] if planar else ["ky"])
    units = {"eps": ("Strain", "StrainRate"), "kx": ("Curvature", "CurvatureRate"),
             "ky": ("Curvature", "CurvatureRate")}
    decl = [f"  parameter {_ptype(nm)} {_MNAME[nm]}[N] = "
            f"{{{', '.join(repr(float(getattr(s, nm))) for s in robot.segments)}}} \"{desc}\";"
            for nm, _u, desc, *_r in dyn_mod._SEG_PARAMS]
    decl.append(f"  parameter SoftPCC.Types.Acceleration g = {robot.gravity!r} \"gravity along world -Z\";")
    for k, what in ((0, ""), (1, "_dot")):
        for c in comps:
            decl.append(f"  SoftPCC.Types.{units[c][k]} {c}{what}[N](each start=0, each fixed=true) "
                        f"\"{'rate of the ' if k else ''}mean {c} over the segment's sections\";")
        for c in comps:
            decl.append(f"  SoftPCC.Types.{units[c][k]} {c}_dev{what}[N, S - 1](each start=0, each fixed=true) "
                        f"\"{'rate of the ' if k else ''}deviation of section j's {c} from the mean\";")
    der_eqs = "\n".join(f"  der({c}{d}) = {c}{d}_dot;" for d in ("", "_dev") for c in comps)
    lam = fastest_eigenvalue(sections_plant_model(robot, sections, quadrature=quadrature))
    kind = "planar (X-Z plane)" if planar else "spatial"
    return f"""model Plant
  "Sections plant, {N} segment(s) of {sections} sections, {kind}: M(q) q'' + C q' + G + K + D q' = H u"
  parameter Integer N = {N} "number of segments";
  constant Integer S = {sections} "sections per segment";
  constant Boolean planar = {'true' if planar else 'false'} "planar robot (2 coordinates per section)";
  constant Integer n = {n} "number of generalised coordinates";
{chr(10).join(decl[:len(dyn_mod._SEG_PARAMS) + 1])}
  SoftPCC.Interfaces.PressureInput u[3*N] "bellow gauge pressures, 3 per segment (act on all its sections)";
{chr(10).join(decl[len(dyn_mod._SEG_PARAMS) + 1:])}
  SoftPCC.Interfaces.PositionOutput p_tip[3] "tip position (world)";
  SoftPCC.Interfaces.RealOutput R_tip[3, 3](each unit="1") "tip rotation matrix, world <- tip";
  SoftPCC.Interfaces.AngularVelocityOutput w_tip[3] "tip angular velocity (world frame)";
  SoftPCC.Interfaces.PositionOutput p_end[N, 3] "end of each segment (world)";
equation
{der_eqs}
  // the equations of motion, q = {Q}
  {call("massMatrix", Q)}*{Qdd}
    + {call("coriolisForces", Q, Qd)}
    + {call("gravityForces", Q)}
    + {call("stiffnessForces", Q)}
    + {call("dampingForces", Qd)}
    = {call("inputMatrix")}*u;
  (p_tip, R_tip, w_tip) = {call("tipKinematics", Q, Qd)};
  p_end = {call("segmentEnds", Q)};
  annotation(Documentation(info="<html>
<p>The sections plant of softpcc (<code>softpcc.model.sections.sections_plant_model(make_robot({N},
planar={planar}), sections={sections})</code>), the same expressions as its plant FMU
<code>softpcc_plant_{robot.layout}_s{sections}</code>: each segment is {sections} sections of equal rest
length, each an exact arc with its own strain and curvatures. The states are the segment's means
(eps[i], kx[i]{'' if planar else ', ky[i]'}) and the deviations of sections 1 .. S-1 from them (the last
section's deviation is minus their sum).</p>
<p><b>Stiff</b>: the fastest eigenvalue of the linearisation at rest is {lam:.3g} /s (the deviation
modes), so simulate it with an implicit solver (BDF/DASSL); an explicit method is stable only for
steps below {2 / abs(lam):.1e} s.</p>
</html>"));
end Plant;"""


def write_sections_package(layout: str, root: Path | None = None) -> Path:
    """Generate ``SoftPCC/Robots/<layout>.mo`` of a :data:`SECTION_LAYOUTS` layout; returns its path."""
    root = Path(root) if root else PACKAGE
    path = root / "Robots" / f"{layout}.mo"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(sections_robot_package(layout))
    return path
