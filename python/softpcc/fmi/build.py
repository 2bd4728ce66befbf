"""Build FMI 2.0 / FMI 3.0 FMUs: CasADi -> C -> modelDescription -> gcc -> .fmu.

Every FMU built here contains *both* interfaces (model exchange and
co-simulation, one binary), the C sources (``sources/``, with
``buildDescription.xml`` for FMI 3) and a linux binary compiled with gcc.
The FMI API is implemented once, by hand, in ``fmus/src`` (the style of the
FMI working group's Reference-FMUs); a model is a thin ``model.c`` in
``fmus/models/<kind>/`` plus a ``config.h`` generated here from the variable
list.

* The plant (:func:`build_plant_fmu`) comes from a
  :class:`~softpcc.model.symbolic.SymbolicModel`: its CasADi functions ``ode``,
  ``output`` and ``step`` are generated into ``plant_casadi.c`` as
  ``<id>_ode``, ``<id>_output`` and ``<id>_step`` (``<id>`` is the model
  identifier, so two FMUs never clash); ``fmus/models/plant/model.c`` calls
  them.  Co-simulation sub-steps with ``step`` (at most ``h_max``), halving
  a sub-step whose residual exceeds ``step_tol``; model exchange uses
  ``ode`` and ``output``.
* The components (:func:`build_component_fmu`): the pressure ``regulator``,
  the ``imu`` and the ``camera``, with ``n_channels`` channels / markers.

Builds are reproducible (deterministic zip entry order and time stamps) and
cached: the cache key is a hash of every input (sources, variables,
serialized CasADi functions, the source of the generating Python modules,
compiler and flags, CasADi's version), so a repeated build only copies the
cached FMU.  The cache lives in the checkout's ``build/fmu_cache`` (or
``$SOFTPCC_FMU_CACHE``; see :mod:`softpcc.native`).
"""

from __future__ import annotations

import hashlib
import os
import re
import shutil
import subprocess
import tempfile
import threading
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

from softpcc.fmi.components import (IMU_OUTPUTS, _camera_spec, _imu_spec, _regulator_spec,
                                    camera_output_names)
from softpcc.fmi.spec import _V, _Spec, _constant, _identifier, _new_spec, _param
from softpcc.fmi.description import (  # noqa: F401 (BUILDER_VERSION .. re-exported)
    _COMMON_SOURCES, BUILDER_VERSION, GENERATION_DATE, GENERATION_TOOL, _build_description,
    _config_h, _model_description, _source_files, generation_date)
from softpcc.paths import REPO_ROOT
from softpcc.model import plant as plant_mod
from softpcc.model.symbolic import SymbolicModel
from softpcc.outputs import progress

__all__ = ["build_plant_fmu", "build_component_fmu", "build_all", "COMPONENT_KINDS",
           "fmu_sources_dir", "generation_date", "start_parameter_name", "IMU_OUTPUTS",
           "camera_output_names", "PLATFORMS", "DEFAULT_PLATFORMS"]

# 2: generated C marks unused parameters (warning-free), signal names shared across FMUs;
# 3: both of those together, with the platforms and the initial unknowns' dependencies
COMPONENT_KINDS = ("regulator", "imu", "camera")

_ROOT = REPO_ROOT
_SRC = _ROOT / "fmus" / "src"
_MODELS = _ROOT / "fmus" / "models"
_COMMON_HEADERS = ("model.h", "rng.h")
_FMI_HEADERS = {
    2: ("fmi2Functions.h", "fmi2FunctionTypes.h", "fmi2TypesPlatform.h"),
    3: ("fmi3Functions.h", "fmi3FunctionTypes.h", "fmi3PlatformTypes.h"),
}
_PLATFORM = {2: "linux64", 3: "x86_64-linux"}


@dataclass(frozen=True)
class _Platform:
    """A target of the binaries: its folder per FMI version and its toolchain."""

    folder2: str | None                 # FMI 2.0 folder (None: FMI 2 defines none)
    folder3: str
    cc: str
    suffix: str
    debian_package: str
    flags: tuple[str, ...] = ()


PLATFORMS = {
    "x86_64-linux": _Platform("linux64", "x86_64-linux", "gcc", ".so", "gcc", ("-fPIC",)),
    # static libgcc: the DLL must load on a Windows without MinGW's runtime DLLs
    "x86_64-windows": _Platform("win64", "x86_64-windows", "x86_64-w64-mingw32-gcc", ".dll",
                                "gcc-mingw-w64-x86-64", ("-static-libgcc",)),
    "aarch64-linux": _Platform(None, "aarch64-linux", "aarch64-linux-gnu-gcc", ".so",
                               "gcc-aarch64-linux-gnu", ("-fPIC",)),
}
"""Supported binary platforms (FMI 3 names).  FMI 2.0 names only win32/64,
linux32/64 and darwin32/64, so ``aarch64-linux`` exists in FMI 3 FMUs only."""

DEFAULT_PLATFORMS = ("x86_64-linux",)
"""Native only: a default build must not depend on which cross toolchains happen
to be installed (the same inputs give the same FMU on every machine), and stays
fast; cross binaries are asked for with ``platforms=`` / ``--platforms``."""
# -O1: the plant's generated C (2 MB for three segments) compiles in about half
# the time of -O2 and runs as fast (BENCHMARKS.md, "First contact")
CFLAGS = ("-O1", "-std=c99", "-shared", "-fvisibility=hidden", "-Wall",
          "-Wno-unused-function", "-Wno-unused-variable")
# the plant's co-simulation step (the file of its step and outputs, and the files of
# the functions they call, not those of the derivatives): -O3 runs E1's 1-segment
# step in 4 % fewer instructions than -O1 for 1.7 s more of gcc on that file alone
# (BENCHMARKS.md, issue 26); no fast-math: the same operations in the same order,
# results bit for bit those of -O1 (x86-64 without -march has no fused multiply-add)
HOT_CFLAGS = ("-O3", "-fno-math-errno")
_ZIP_DATE = (1980, 1, 1, 0, 0, 0)




def fmu_sources_dir() -> Path:
    """Directory of the hand-written FMI layer (``fmus/src``)."""
    return _SRC


def fmu_models_dir() -> Path:
    """Directory of the models' C files (``fmus/models/<kind>/model.c``)."""
    return _MODELS


# ---- plant -----------------------------------------------------------------

def start_parameter_name(state: str) -> str:
    """The plant FMU's parameter holding the initial value of ``state``: ``<state>_start``.

    (The Modelica convention of ``y_start``; e.g. ``seg1.eps_start``.)
    """
    return f"{state}_start"


def _plant_spec(model: SymbolicModel, identifier: str) -> _Spec:
    import casadi as ca

    s = _new_spec("plant", identifier, model.description)
    names = [v.name for v in (*model.states, *model.inputs, *model.parameters, *model.outputs)]
    names += [start_parameter_name(v.name) for v in model.states]
    for reserved in ("time", "h_max", "step_tol"):
        if reserved in names:
            raise ValueError(f"{model.name}: variable name {reserved!r} is reserved")
    if len(set(names)) != len(names):
        raise ValueError(f"{model.name}: variable names are not unique")
    m = s.macros
    nx, nu, np_, ny = (len(model.states), len(model.inputs), len(model.parameters),
                       len(model.outputs))
    m.update(NX=nx, NU=nu, NP=np_, NY=ny, PLANT_TIME_ARG=int(model.time_input),
             PLANT_OUTPUT_DEPENDS_ON_INPUT=int(model.output_depends_on_input))
    _constant(s, "n_states", "Number of continuous states", nx, type="Integer")
    vp = [s.add(_V(v.name, v.unit, v.description, "parameter", "tunable", "exact",
                   float(v.start), v.min, v.max)) for v in model.parameters]
    tol = float(model.meta.get("step_tol", 1e-6))
    m["VR_H_MAX"] = _param(s, "h_max", "s", "Largest internal step of the co-simulation "
                           "integrator", model.default_step, 1e-9, 10.0)
    m["VR_STEP_TOL"] = _param(s, "step_tol", "1", "Largest accepted residual of an implicit "
                              "step (then the step is halved, up to 4 times)", tol, 0.0, 1e10)
    # initial states as parameters (importers and SSP tools set parameters, not locals):
    # the FMU copies them into the states when it initialises (fmus/models/plant/model.c)
    vxs = [_param(s, start_parameter_name(v.name), v.unit, f"Initial value of {v.name} "
                  f"[{v.unit}] ({v.description})", v.start, v.min, v.max, tunable=False)
           for v in model.states]
    for vr, v in zip(vxs, model.states):
        s.variables[vr].nominal = v.nominal
    vu = [s.add(_V(v.name, v.unit, v.description, "input", "continuous", None,
                   float(v.start), v.min, v.max)) for v in model.inputs]
    vy = [s.add(_V(v.name, v.unit, v.description, "output", "continuous", "calculated",
                   None, v.min, v.max)) for v in model.outputs]
    vx = [s.add(_V(v.name, v.unit, f"{v.description} [{v.unit}] (continuous state; initial "
                   f"value {start_parameter_name(v.name)})", "local", "continuous",
                   "calculated", None, v.min, v.max, nominal=v.nominal)) for v in model.states]
    vdx = [s.add(_V(f"der({v.name})", _der_unit(v.unit), f"Derivative of {v.name} "
                    f"[{_der_unit(v.unit)}]", "local", "continuous", "calculated",
                    derivative=vx[i]))
           for i, v in enumerate(model.states)]
    m.update(VR_P0=vp[0] if vp else m["VR_H_MAX"], VR_U0=vu[0] if vu else 0,
             VR_Y0=vy[0] if vy else 0, VR_X0=vx[0] if vx else 0, VR_DX0=vdx[0] if vdx else 0,
             VR_XS0=vxs[0] if vxs else 0)
    if vp and vp[-1] + 1 != m["VR_H_MAX"]:
        raise AssertionError("parameter block is not contiguous")
    s.states = list(zip(vx, vdx))

    def deps(fun, out_index: int, rows: list[int], with_params: bool = False
             ) -> dict[int, list[int]]:
        # exact structural dependencies: CasADi's Jacobian sparsity w.r.t.
        # the states (input 0), inputs (1) and, at initialisation, parameters (2)
        blocks = [(fun.jac_sparsity(out_index, 0), vx), (fun.jac_sparsity(out_index, 1), vu)]
        if with_params:
            blocks.append((fun.jac_sparsity(out_index, 2), vp))
        res = {}
        for i, vr in enumerate(rows):
            res[vr] = sorted(known[j] for sp, known in blocks for j in range(len(known))
                             if sp.has_nz(i, j))
        return res

    for vr, d in deps(model.output, 0, vy).items():
        s.output_deps[vr] = (d, "dependent")
    s.derivative_deps = deps(model.ode, 0, vdx)
    # at initialisation the states are unknowns calculated from their start
    # parameters: each depends on its own, and the other unknowns through them
    start_of = dict(zip(vx, vxs))
    init = {**deps(model.output, 0, vy, True), **deps(model.ode, 0, vdx, True)}
    s.initial_deps = {vr: sorted({start_of.get(k, k) for k in d}) for vr, d in init.items()}
    s.initial_deps.update({x: [start_of[x]] for x in vx})

    # generate C from the CasADi functions, prefixed with the model identifier
    funs = {}
    for key, fun in (("ode", model.ode), ("output", model.output), ("step", model.step)):
        syms = [ca.MX.sym(fun.name_in(i), fun.sparsity_in(i)) for i in range(fun.n_in())]
        funs[key] = ca.Function(f"{identifier}_{key}", syms,
                                [ca.densify(r) for r in fun.call(syms)],
                                [f"i{i}" for i in range(fun.n_in())],
                                [f"o{i}" for i in range(fun.n_out())])
    funs.update(_derivative_functions(model, identifier))
    for key in funs:
        m[f"PLANT_{key.upper()}"] = f"{identifier}_{key}"     # type: ignore[assignment]
    s.directional_derivatives = True
    m["TUNABLE_IN_CONTINUOUS_TIME"] = 1     # no events: see fmus/src/common.c, mayBeSet
    m["PLANT_SZ_ARG"] = max(f.sz_arg() for f in funs.values())
    m["PLANT_SZ_RES"] = max(f.sz_res() for f in funs.values())
    m["PLANT_SZ_IW"] = max(f.sz_iw() for f in funs.values())
    m["PLANT_SZ_W"] = max(f.sz_w() for f in funs.values())
    s.key_material = b"".join(f.serialize().encode() for f in funs.values())
    s._casadi_funs = funs                                     # type: ignore[attr-defined]
    s.extra_c = ("plant_casadi.c",)
    s.step_size = model.default_step
    s.stop_time = float(model.meta.get("stop_time", 2.0))
    s.tolerance = 1e-6
    return s


def _derivative_functions(model: SymbolicModel, identifier: str) -> dict:
    """CasADi's AD of the ODE and the outputs, for the FMU's directional derivatives.

    Forward mode (``<id>_ode_fwd``, ``<id>_output_fwd``): ``(x, u, p, dx, du,
    dp[, t]) -> J (dx; du; dp)``, one call per fmi*GetDirectionalDerivative;
    reverse mode (``<id>_ode_adj``, ``<id>_output_adj``): ``(x, u, p, w[, t]) ->
    J^T w`` split into its x, u and p parts, for fmi3GetAdjointDerivative.
    Derived from the same expressions as ``ode`` and ``output`` (no second
    copy of the equations); ``jtimes`` of a call uses the callee's own
    forward/reverse functions, so the C is of the size of a few evaluations.
    """
    import casadi as ca

    nx, nu, np_ = len(model.states), len(model.inputs), len(model.parameters)
    x, u, p = ca.MX.sym("x", nx), ca.MX.sym("u", nu), ca.MX.sym("p", np_)
    d = [ca.MX.sym("dx", nx), ca.MX.sym("du", nu), ca.MX.sym("dp", np_)]
    # a model with a time input (the disturbance schedule) takes it last here too:
    # (x, u, p, dx, du, dp, t) and (x, u, p, w, t); derivatives at that time, not in it
    t = [ca.MX.sym("t")] if model.time_input else []
    z, dz = ca.vertcat(x, u, p), ca.vertcat(*d)
    out = {}
    for key, fun in (("ode", model.ode), ("output", model.output)):
        y = fun(x, u, p, *t)
        w = ca.MX.sym("w", y.shape[0])
        adj = ca.jtimes(y, z, w, True)
        # dense results: the C writes every entry (a structural zero as 0), read by index
        out[f"{key}_fwd"] = ca.Function(f"{identifier}_{key}_fwd", [x, u, p, *d, *t],
                                        [ca.densify(ca.jtimes(y, z, dz))])
        out[f"{key}_adj"] = ca.Function(f"{identifier}_{key}_adj", [x, u, p, w, *t],
                                        [ca.densify(adj[:nx]), ca.densify(adj[nx:nx + nu]),
                                         ca.densify(adj[nx + nu:])])
    return out


SPLIT_MIN_INSTRUCTIONS = 5000
"""A function the plant's step or ODE calls with at least this many operations is
compiled in a file of its own, in parallel with the rest (:func:`_generate_casadi`)."""


def _large_callees(funs) -> list:
    """SX functions the MX functions ``funs`` call (recursively), of at least
    :data:`SPLIT_MIN_INSTRUCTIONS` operations, each once."""
    import casadi as ca

    seen: dict = {}

    def walk(f) -> None:
        if not f.is_a("MXFunction"):
            return
        for k in range(f.n_instructions()):
            if f.instruction_id(k) == ca.OP_CALL:
                g = f.instruction_MX(k).which_function()
                if g.name() not in seen:
                    seen[g.name()] = g
                    walk(g)

    for f in funs:
        walk(f)
    return [g for g in seen.values()
            if g.is_a("SXFunction") and g.n_instructions() >= SPLIT_MIN_INSTRUCTIONS]


def _own_file(g, symbol: str):
    """``g`` re-traced under the name ``symbol`` (the same operations), or None if it differs."""
    import casadi as ca

    ins = [ca.SX.sym(g.name_in(i), g.sparsity_in(i)) for i in range(g.n_in())]
    h = ca.Function(symbol, ins, g.call(ins), g.name_in(), g.name_out())
    same = (h.n_instructions() == g.n_instructions() and h.sz_w() <= g.sz_w()
            and h.sz_iw() <= g.sz_iw() and h.sz_arg() <= g.sz_arg() and h.sz_res() <= g.sz_res())
    return h if same else None


def _generate_casadi(spec: _Spec, workdir: Path) -> None:
    """The plant's C: ``plant_casadi.c``, and its large callees in files of their own.

    gcc spends most of its time on the few long straight-line functions (the
    inverse dynamics, the mass matrix); each goes to ``plant_casadi_<k>.c``
    (:func:`softpcc.csource.forward_function`), so that :func:`compile_sources`
    compiles them at the same time.
    """
    funs = getattr(spec, "_casadi_funs", None)
    if not funs:
        return
    from softpcc.csource import forward_function
    from softpcc.native import generate_c

    sources = generate_c(funs.values(), "plant_casadi",
                         {"with_header": True, "prefix": f"{spec.identifier}_casadi_"})
    main, extra, hot = sources["plant_casadi.c"], [], []
    stepping = {g.name() for g in _large_callees([funs["step"], funs["output"]])}
    for k, g in enumerate(_large_callees(funs.values()), 1):
        symbol = f"{spec.identifier}_part{k}_{g.name()}"
        h = _own_file(g, symbol)
        new = forward_function(main, g.name(), symbol) if h is not None else None
        if new is None:
            continue
        name = f"plant_casadi_{k}"
        sources[name + ".c"] = generate_c([h], name, {"with_header": False,
                                                       "prefix": f"{spec.identifier}_casadi{k}_"})[name + ".c"]
        main = new
        if g.name() in stepping:
            hot.append(len(extra))
        extra.append(name + ".c")
    sources["plant_casadi.c"] = main
    spec.extra_sources.update(sources)
    spec.extra_c = ("plant_casadi.c", *extra)
    spec.hot_c = ("plant_casadi.c", *(extra[i] for i in hot))


def _der_unit(unit: str) -> str:
    """The unit of the time derivative of a quantity in ``unit``, in Modelica syntax.

    Modelica (and FMI) allow one ``/`` with a single factor or a parenthesised
    product after it (``1/(m.s)``, not ``1/m/s``): the ``s`` joins the
    denominator, whose ``s`` exponent grows (``m/s`` -> ``m/s2``,
    ``1/(m.s)`` -> ``1/(m.s2)``).
    """
    if unit in ("", "1"):
        return "1/s"
    num, _, den = unit.partition("/")
    factors = [f for f in den.strip("()").split(".") if f] if den else []
    for i, f in enumerate(factors):
        m = re.fullmatch(r"s(\d*)", f)
        if m:
            factors[i] = f"s{int(m.group(1) or 1) + 1}"
            break
    else:
        factors.append("s")
    return f"{num}/{factors[0]}" if len(factors) == 1 else f"{num}/({'.'.join(factors)})"


# --------------------------------------------------------------------------
# modelDescription.xml, config.h, buildDescription.xml
# --------------------------------------------------------------------------


# --------------------------------------------------------------------------
# compile, package, cache
# --------------------------------------------------------------------------

def _gcc_version(cc: str = "gcc") -> str:
    try:
        return subprocess.run([cc, "--version"], capture_output=True, text=True,
                              check=True).stdout.splitlines()[0]
    except (OSError, subprocess.CalledProcessError) as e:  # pragma: no cover
        raise RuntimeError(f"{cc} is required to build FMUs") from e


def compile_sources(sources_dir: Path, identifier: str, c_files: Sequence[str],
                    output: Path, platform: str = "x86_64-linux",
                    hot: Sequence[str] = ()) -> Path:
    """Compile an FMU's ``sources/`` into a shared library for one platform.

    Parameters
    ----------
    sources_dir : Path
        Directory holding every source and header of the FMU (flat).
    identifier : str
        Model identifier (used only for messages).
    c_files : sequence of str
        C files to compile, relative to ``sources_dir``.
    output : Path
        The shared library to write.
    platform : str
        A key of :data:`PLATFORMS` (its toolchain compiles).
    hot : sequence of str
        Of ``c_files``: compiled with :data:`HOT_CFLAGS` after :data:`CFLAGS`.

    Returns
    -------
    Path
        ``output``.
    """
    from concurrent.futures import ThreadPoolExecutor

    plat = PLATFORMS[platform]
    output.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="softpcc_obj_") as objd:
        # one gcc per file, in parallel (the plant's large functions are files of
        # their own), the largest first; then one link
        objs = {c: str(Path(objd) / f"{i}_{Path(c).stem}.o") for i, c in enumerate(c_files)}
        order = sorted(c_files, key=lambda c: -(sources_dir / c).stat().st_size)
        cmds = [[plat.cc, *CFLAGS, *(HOT_CFLAGS if c in hot else ()), *plat.flags, "-I", ".",
                 "-c", c, "-o", objs[c]] for c in order]
        link = [plat.cc, *CFLAGS, *plat.flags, "-o", str(output.resolve()),
                *(objs[c] for c in c_files), "-lm"]
        with ThreadPoolExecutor(max(1, min(len(cmds), os.cpu_count() or 1))) as pool:
            procs = list(pool.map(lambda cmd: (cmd, subprocess.run(
                cmd, cwd=sources_dir, capture_output=True, text=True)), cmds))
        procs.append((link, subprocess.run(link, cwd=sources_dir, capture_output=True, text=True)
                      if all(p.returncode == 0 for _, p in procs) else None))
        for cmd, proc in procs:
            if proc is not None and proc.returncode != 0:
                raise RuntimeError(f"{plat.cc} failed for {identifier}:\n{' '.join(cmd)}\n"
                                   f"{proc.stderr}")
    return output


def _check_platforms(platforms: Sequence[str] | None, fmi_version: int) -> tuple[str, ...]:
    """The requested platforms, validated before anything is built.

    Raises SoftPCCError with one line for an unknown platform, one FMI 2
    cannot name, or a missing toolchain, so that no FMU is ever half-built.
    """
    from softpcc.errors import SoftPCCError

    plats = tuple(DEFAULT_PLATFORMS if platforms is None else platforms)
    if not plats:
        raise SoftPCCError("platforms: at least one platform is needed")
    for p in plats:
        if p not in PLATFORMS:
            raise SoftPCCError(f"platform {p!r} is not supported (choose from "
                               f"{', '.join(PLATFORMS)})")
        if fmi_version == 2 and PLATFORMS[p].folder2 is None:
            raise SoftPCCError(f"platform {p!r}: FMI 2.0 defines no binaries folder for it "
                               f"(build it as FMI 3)")
        if shutil.which(PLATFORMS[p].cc) is None:
            raise SoftPCCError(f"platform {p!r} needs the compiler {PLATFORMS[p].cc}, which is "
                               f"not installed (Debian: apt-get install "
                               f"{PLATFORMS[p].debian_package})")
    return tuple(dict.fromkeys(plats))


def _cache_dir() -> Path:
    # per checkout (<repo>/build/fmu_cache), never shared with another's
    from softpcc.native import cache_path

    return cache_path("fmu_cache")


def _read_tree(paths: Iterable[Path]) -> bytes:
    return b"".join(p.name.encode() + b"\0" + p.read_bytes() for p in paths)


def _layer_files(spec: _Spec, fmi_version: int) -> list[Path]:
    files = [_SRC / f"fmi{fmi_version}Functions.c"]
    files += [_SRC / f for f in (*_COMMON_SOURCES, *_COMMON_HEADERS)]
    files += [_SRC / f"fmi{fmi_version}" / h for h in _FMI_HEADERS[fmi_version]]
    files.append(_MODELS / spec.kind / "model.c")
    return files


def _cache_key(spec: _Spec, fmi_version: int,
               platforms: Sequence[str] = DEFAULT_PLATFORMS) -> str:
    """Everything an FMU is built from: its files, the C layer, the code that
    generates them (this module and what it imports, by source), the
    compilers of its platforms, their flags and CasADi (which writes the models' C)."""
    import casadi as ca

    from softpcc.native import compiler_id, source_fingerprint

    h = hashlib.sha256()
    h.update(f"{BUILDER_VERSION}|{fmi_version}|{compiler_id('gcc')}|{CFLAGS}|{HOT_CFLAGS}|"
             f"{ca.__version__}|{source_fingerprint(__name__)}|".encode())
    if tuple(platforms) != DEFAULT_PLATFORMS:
        for p in platforms:
            h.update(f"{p}|{compiler_id(PLATFORMS[p].cc)}|{PLATFORMS[p].flags}|".encode())
    for name in sorted(spec.extra_sources):
        h.update(b"source\0" + name.encode() + b"\0" + spec.extra_sources[name].encode())
    h.update(_model_description(spec, fmi_version).encode())
    h.update(_config_h(spec, fmi_version).encode())
    h.update(_read_tree(_layer_files(spec, fmi_version)))
    h.update(spec.key_material)
    for name in sorted(spec.resources):
        h.update(b"resource\0" + name.encode() + b"\0" + spec.resources[name])
    return h.hexdigest()[:32]


def _private_tmp(path: Path) -> Path:
    """A temporary name beside ``path`` that no other process or thread writes to.

    Two runs building or copying the same FMU into one folder at once each write
    their own file and rename it into place (``os.replace`` is atomic): with one
    shared ``.tmp`` name their writes interleaved into a corrupt FMU, which the
    cache then kept.
    """
    return path.with_name(f"{path.name}.{os.getpid()}.{threading.get_ident()}.tmp")


def _copy_atomic(src: Path, dst: Path) -> None:
    tmp = _private_tmp(dst)
    shutil.copyfile(src, tmp)
    os.replace(tmp, dst)


def _write_zip(tree: Path, fmu: Path) -> None:
    entries = sorted(p for p in tree.rglob("*") if p.is_file())
    tmp = _private_tmp(fmu)
    with zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as z:
        for p in entries:
            info = zipfile.ZipInfo(p.relative_to(tree).as_posix(), date_time=_ZIP_DATE)
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = (0o755 if p.suffix in (".so", ".dll") else 0o644) << 16
            info.create_system = 3
            z.writestr(info, p.read_bytes())
    os.replace(tmp, fmu)


def _build(spec: _Spec, out_dir: Path | str, fmi_version: int, cache: bool = True,
           platforms: Sequence[str] | None = None) -> Path:
    if fmi_version not in (2, 3):
        raise ValueError(f"fmi_version must be 2 or 3, got {fmi_version!r}")
    plats = _check_platforms(platforms, fmi_version)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    fmu = out_dir / f"{spec.identifier}.fmu"
    key = _cache_key(spec, fmi_version, plats)
    cached = _cache_dir() / f"{spec.identifier}-{key}.fmu"
    if cache and cached.is_file():
        if not (fmu.is_file() and fmu.read_bytes() == cached.read_bytes()):
            _copy_atomic(cached, fmu)
        return fmu
    with progress.step(f"building FMU {spec.identifier} (C code and gcc; cached for next time)"):
        _build_uncached(spec, fmu, fmi_version, plats)
    if cache:
        _cache_dir().mkdir(parents=True, exist_ok=True)
        _copy_atomic(fmu, cached)
    return fmu


def _build_uncached(spec: _Spec, fmu: Path, fmi_version: int, plats: tuple) -> None:
    """Generate, compile and zip one FMU into ``fmu``."""
    with tempfile.TemporaryDirectory(prefix="softpcc_fmu_") as tmpd:
        tmp = Path(tmpd)
        gen = tmp / "gen"
        gen.mkdir()
        _generate_casadi(spec, gen)
        tree = tmp / "fmu"
        src = tree / "sources"
        src.mkdir(parents=True)
        for f in _layer_files(spec, fmi_version):
            shutil.copyfile(f, src / f.name)
        for name, text in spec.extra_sources.items():
            (src / name).write_text(text)
        (src / "config.h").write_text(_config_h(spec, fmi_version))
        if fmi_version == 3:
            (src / "buildDescription.xml").write_text(_build_description(spec))
        (tree / "modelDescription.xml").write_text(_model_description(spec, fmi_version))
        for name, data in spec.resources.items():
            (tree / "resources").mkdir(exist_ok=True)
            (tree / "resources" / name).write_bytes(data)
        for p in plats:       # every binary first: a failure leaves no FMU behind
            plat = PLATFORMS[p]
            folder = plat.folder2 if fmi_version == 2 else plat.folder3
            lib = tree / "binaries" / folder / f"{spec.identifier}{plat.suffix}"
            compile_sources(src, spec.identifier, _source_files(spec, fmi_version), lib, p,
                            spec.hot_c)
        _write_zip(tree, fmu)


# --------------------------------------------------------------------------
# public API
# --------------------------------------------------------------------------

def build_plant_fmu(model: SymbolicModel, out_dir: Path | str, fmi_version: int = 2,
                    cache: bool = True, platforms: Sequence[str] | None = None) -> Path:
    """Build the plant FMU of a symbolic model.

    Parameters
    ----------
    model : SymbolicModel
        States, inputs, parameters and outputs (with units, descriptions,
        start values and ranges) and the CasADi functions ``ode``, ``output``
        and ``step``.  ``model.meta["step_tol"]`` (default 1e-6) is the default
        of the FMU parameter ``step_tol``; ``model.default_step`` [s] that of
        ``h_max``.
    out_dir : path-like
        Directory for the ``.fmu`` (created if needed).
    fmi_version : {2, 3}
        FMI version of the FMU.
    cache : bool
        Reuse a cached FMU built from identical inputs.
    platforms : sequence of str, optional
        Binary platforms, keys of :data:`PLATFORMS` (default
        :data:`DEFAULT_PLATFORMS`, native only).  A missing cross compiler
        raises :class:`~softpcc.errors.SoftPCCError` before anything is built.

    Returns
    -------
    Path
        ``out_dir/<model.name>_fmi<version>.fmu``; the model identifier is the
        file's stem.  Model exchange and co-simulation are both provided.
    """
    ident = _identifier(f"{model.name}_fmi{fmi_version}")
    return _build(_plant_spec(model, ident), out_dir, fmi_version, cache, platforms)


def build_component_fmu(kind: str, n_channels: int, out_dir: Path | str,
                        fmi_version: int = 2, cache: bool = True,
                        platforms: Sequence[str] | None = None) -> Path:
    """Build a regulator, IMU or camera FMU.

    Parameters
    ----------
    kind : {"regulator", "imu", "camera"}
        Variables are named as the plant's signals they carry (see
        ``fmus/VARIABLES.md``).  ``"regulator"``: ``n_channels`` pressure
        regulators (inputs ``seg<i>.p<j>_cmd``, outputs ``seg<i>.p<j>`` [Pa],
        channel k is bellow ``k % 3 + 1`` of segment ``k // 3 + 1``).
        ``"imu"``: one BNO055-like IMU (``n_channels`` must be 1; inputs
        ``tip.R11 .. tip.R33``, ``tip.wx|wy|wz``, outputs :data:`IMU_OUTPUTS`
        ``imu.roll|pitch|yaw`` [rad] and their ``*_rate``).  ``"camera"``:
        tracking of ``n_channels`` markers, the segment ends (inputs
        ``seg<i>.end.x|y|z``, outputs ``cam.seg<i>.end.x|y|z`` [m],
        ``cam.seg<i>.visible``).
    n_channels : int
        Number of channels (regulator) or markers (camera), >= 1.
    out_dir : path-like
        Directory for the ``.fmu``.
    fmi_version : {2, 3}
        FMI version of the FMU.
    cache : bool
        Reuse a cached FMU built from identical inputs.
    platforms : sequence of str, optional
        Binary platforms, as for :func:`build_plant_fmu`.

    Returns
    -------
    Path
        ``out_dir/<kind><n>_fmi<version>.fmu`` (IMU: ``imu_fmi<version>.fmu``).
    """
    if kind not in COMPONENT_KINDS:
        raise ValueError(f"kind must be one of {COMPONENT_KINDS}, got {kind!r}")
    n = int(n_channels)
    if n < 1 or n != n_channels:
        raise ValueError(f"n_channels must be a positive integer, got {n_channels!r}")
    if kind == "regulator":
        spec = _regulator_spec(n, f"regulator{n}_fmi{fmi_version}")
    elif kind == "imu":
        if n != 1:
            raise ValueError("an IMU FMU has exactly one channel (use one FMU per IMU)")
        spec = _imu_spec(f"imu_fmi{fmi_version}")
    else:
        spec = _camera_spec(n, f"camera{n}_fmi{fmi_version}")
    return _build(spec, out_dir, fmi_version, cache, platforms)


def build_all(robots: Sequence, out_dir: Path | str,
              fmi_versions: Sequence[int] = (2, 3),
              platforms: Sequence[str] | None = None,
              plant_sections: Sequence[int | None] | None = None) -> list[Path]:
    """Build every FMU the given robots need.

    For each robot: its plant (``softpcc.model.plant.plant_model(robot)``, or
    the sections plant :func:`softpcc.model.sections.sections_plant_model`
    where ``plant_sections`` asks for it), a regulator with one channel per
    bellow (3 per segment) and a camera with one marker per segment tip; plus
    one IMU.  Each in every FMI version of ``fmi_versions``; FMUs shared by
    several robots are built once.

    Parameters
    ----------
    robots : sequence of softpcc.model.robot.Robot
        The robots.
    out_dir : path-like
        Directory for the ``.fmu`` files.
    fmi_versions : sequence of {2, 3}
        FMI versions to build.
    platforms : sequence of str, optional
        Binary platforms of every FMU (see :func:`build_plant_fmu`).  FMI 2
        FMUs get those FMI 2 can name (``aarch64-linux`` only goes into FMI 3);
        every toolchain is checked before the first FMU is built.
    plant_sections : sequence of (int or None), optional
        One per robot: the sections per segment of its plant (a scenario's
        ``[plant] model = "sections"``, ``sections``), None for the PCC plant
        (the default for every robot).  The sections plant's FMU is named
        ``<plant>_s<sections>_fmi<v>.fmu``.

    Returns
    -------
    list of Path
        The FMUs, in build order, without duplicates.
    """
    per_version = {}
    for v in fmi_versions:
        plats = None if platforms is None else tuple(
            p for p in platforms if v == 3 or PLATFORMS.get(p, PLATFORMS["x86_64-linux"]).folder2)
        # nothing FMI 2 can name: let the check say so for the platforms asked for
        per_version[v] = _check_platforms(plats or platforms, v)

    sections = list(plant_sections) if plant_sections is not None else [None] * len(robots)
    if len(sections) != len(robots):
        raise ValueError(f"plant_sections: {len(sections)} entries for {len(robots)} robots")
    models: dict = {}
    paths: list[Path] = []
    for v in fmi_versions:
        for robot, n_sec in zip(robots, sections):
            if (robot, n_sec) not in models:
                models[robot, n_sec] = _plant_of(robot, n_sec)
            paths.append(build_plant_fmu(models[robot, n_sec], out_dir, v,
                                         platforms=per_version[v]))
            paths.append(build_component_fmu("regulator", 3 * robot.n_segments, out_dir, v,
                                             platforms=per_version[v]))
            paths.append(build_component_fmu("camera", robot.n_segments, out_dir, v,
                                             platforms=per_version[v]))
        paths.append(build_component_fmu("imu", 1, out_dir, v, platforms=per_version[v]))
    seen: set[Path] = set()
    return [p for p in paths if not (p in seen or seen.add(p))]


def _plant_of(robot, sections: int | None) -> SymbolicModel:
    """The plant model a loop meets: the PCC plant, or the sections plant with ``sections``."""
    if sections is None:
        return plant_mod.plant_model(robot)
    from softpcc.model.sections import sections_plant_model

    return sections_plant_model(robot, int(sections))
