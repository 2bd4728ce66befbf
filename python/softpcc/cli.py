"""The ``softpcc`` command.

Each subcommand is a thin layer over one documented Python function that
returns a results object; the function does the work and writes the files:

============================================  =====================================================
``softpcc ik SCENARIO --out DIR``             :func:`softpcc.ik.run_ik_scenario` ``(scenario, out_dir)``
``softpcc run SCENARIO --out DIR [--quiet]``  :func:`softpcc.loop.scenario_run.run_scenario` ``(scenario, out_dir, progress=...)``
``softpcc tune SCENARIO --out DIR``           :func:`softpcc.design.tuning.tune_scenario` ``(scenario, out_dir)``
``softpcc sweep [STUDY] --out DIR``           :func:`softpcc.design.study.run_study` ``(study, out_dir, scheduler=...)``
``softpcc build-fmus [SCENARIO...] [--out]``  :func:`softpcc.fmi.build.build_all` ``(robots, out_dir, fmi_versions)``
``softpcc bench KIND [--json] [options]``    ``softpcc.bench.<kind>.run(**options)`` -> dict (kinds: ``softpcc bench --help``)
``softpcc check SCENARIO...``                 :func:`softpcc.design.checks.check_scenario` ``(load_scenario(f))``
``softpcc experiment SCENARIO --out DIR``     :func:`softpcc.design.identify.experiment.write_experiment` ``(scenario, out_dir)``
``softpcc identify SCENARIO --data F --out``  :func:`softpcc.design.identify.identify` ``(scenario, data, out_dir)``
``softpcc learn SCENARIO --trials N --out``   :func:`softpcc.design.learn.learn` ``(scenario, out_dir, trials)``
``softpcc learn-step SCENARIO --out DIR``     :func:`softpcc.design.learn.learn_step` ``(scenario, out_dir, record, state)``
``softpcc export-ssp SCENARIO --out FILE``    :func:`softpcc.export.ssp.export_ssp` ``(scenario, path, whole_loop=)``
============================================  =====================================================

Scenario options ``--set section.key=VALUE`` (VALUE in TOML syntax, e.g.
``--set controller.kv=0.2 --set duration=5``) override the file.

Outputs are staged: ``ik``, ``run`` and ``tune`` give the function a hidden
staging directory next to ``DIR`` and move its files into ``DIR`` only when
the function returns; if it raises, ``DIR`` is left exactly as it was.  A
results object with a true ``failed`` attribute (or a non-empty ``error``)
is a run that stopped part-way: what it recorded is kept, the message is
printed and the exit status is 1.

Exit status: 0 success; 2 bad input — any :class:`~softpcc.errors.SoftPCCError`
(invalid scenario, unreadable file, unreachable trajectory, missing FMU) or
an :class:`OSError` on an input — reported as one line
``softpcc: error: <message>`` on stderr without a traceback (also for
command-line usage errors); 1 a run that failed part-way, or a subcommand
whose module is not available; 130 interrupted.
"""

from __future__ import annotations

import argparse
import importlib
import inspect
import json
import sys
import tomllib
from pathlib import Path
from typing import Any, Callable, Sequence

from softpcc import __version__
from softpcc.errors import SoftPCCError
from softpcc import interrupt
from softpcc.outputs import progress
from softpcc.outputs.results import StagedOutput, to_jsonable

__all__ = ["main", "build_parser", "parse_set"]

EXIT_OK, EXIT_FAILED, EXIT_INPUT, EXIT_INTERRUPT = 0, 1, 2, 130


class _Unavailable(Exception):
    """A subcommand's implementation cannot be imported."""


class _Parser(argparse.ArgumentParser):
    """argparse, but usage errors are one line and exit 2."""

    def error(self, message: str):  # noqa: D401
        print(f"softpcc: error: {message} (see '{self.prog} --help')", file=sys.stderr)
        raise SystemExit(EXIT_INPUT)


def _resolve(module: str, func: str, feature: str) -> Callable[..., Any]:
    """Import ``module.func`` lazily, turning absence into a clear one-line message."""
    try:
        mod = importlib.import_module(module)
    except ModuleNotFoundError as e:
        if e.name and (module == e.name or module.startswith(e.name + ".")):
            raise _Unavailable(f"'softpcc {feature}' is not available yet: "
                               f"module {module} is missing") from None
        raise _Unavailable(f"'softpcc {feature}' cannot start: importing {module} failed: {e}") from None
    except ImportError as e:
        raise _Unavailable(f"'softpcc {feature}' cannot start: importing {module} failed: {e}") from None
    fn = getattr(mod, func, None)
    if not callable(fn):
        raise _Unavailable(f"'softpcc {feature}' is not available yet: {module}.{func} is missing")
    return fn


def parse_set(items: Sequence[str] | None) -> dict[str, Any]:
    """``["controller.kv=0.2", ...]`` -> ``{"controller.kv": 0.2}``; values in TOML syntax.

    A value that is not valid TOML is taken as a string (``--set
    ik.solver=ipopt`` works without quotes).
    """
    out: dict[str, Any] = {}
    for item in items or ():
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise SoftPCCError(f"--set {item!r}: expected KEY=VALUE, e.g. --set controller.kv=0.2")
        try:
            value = tomllib.loads(f"v = {text.strip()}")["v"]
        except tomllib.TOMLDecodeError:
            value = text.strip()
        out[key] = value
    return out


def parse_grid(items: Sequence[str] | None) -> dict[str, list]:
    """``["regulator.delay=0.08,0.12"]`` -> ``{"regulator.delay": [0.08, 0.12]}`` (TOML values)."""
    out: dict[str, list] = {}
    for item in items or ():
        key, sep, text = item.partition("=")
        key = key.strip()
        vals = [v.strip() for v in text.split(",")] if sep else []
        if not key or not vals or not all(vals):
            raise SoftPCCError(f"--grid {item!r}: expected KEY=V1,V2,..., "
                               "e.g. --grid regulator.delay=0.08,0.12")
        out[key] = [parse_set([f"v={v}"])["v"] for v in vals]
    return out


_DISTS = {"uniform": ("low", "high"), "normal": ("mean", "std"), "lognormal": ("median", "sigma")}


def parse_samples(items: Sequence[str] | None) -> dict[str, dict]:
    """``["plant_scale.mass=normal:1:0.1"]`` -> ``{"plant_scale.mass": {"dist": "normal", ...}}``."""
    out: dict[str, dict] = {}
    for item in items or ():
        key, sep, text = item.partition("=")
        dist, _, rest = text.partition(":")
        key, dist = key.strip(), dist.strip()
        hint = ("expected KEY=DIST:A:B with DIST uniform:LOW:HIGH, normal:MEAN:STD, "
                "lognormal:MEDIAN:SIGMA or choice:V1,V2,...")
        if not sep or not key:
            raise SoftPCCError(f"--sample {item!r}: {hint}")
        if dist == "choice":
            vals = [v.strip() for v in rest.split(",") if v.strip()]
            if not vals:
                raise SoftPCCError(f"--sample {item!r}: {hint}")
            out[key] = {"dist": "choice", "values": [parse_set([f"v={v}"])["v"] for v in vals]}
            continue
        parts = rest.split(":")
        if dist not in _DISTS or len(parts) != 2:
            raise SoftPCCError(f"--sample {item!r}: {hint}")
        try:
            a, b = (float(x) for x in parts)
        except ValueError:
            raise SoftPCCError(f"--sample {item!r}: {hint}") from None
        out[key] = {"dist": dist, _DISTS[dist][0]: a, _DISTS[dist][1]: b}
        from softpcc.design.study.run import check_spec
        try:
            check_spec(out[key], key)
        except SoftPCCError as e:  # the rule's words, said of the option as given
            raise SoftPCCError(f"--sample {item!r}: {str(e).split(': ', 1)[1]}") from None
    return out


def _load(args) -> Any:
    from softpcc.scenario import load_scenario
    return load_scenario(args.scenario, overrides=parse_set(getattr(args, "set", None)))


def _call(fn: Callable[..., Any], *args, **optional) -> Any:
    """Call ``fn(*args, **kw)`` passing only the optional keywords it accepts."""
    try:
        params = inspect.signature(fn).parameters
    except (TypeError, ValueError):
        return fn(*args)
    if any(p.kind is p.VAR_KEYWORD for p in params.values()):
        return fn(*args, **optional)
    return fn(*args, **{k: v for k, v in optional.items() if k in params})


def _failure_message(result: Any) -> str | None:
    err = getattr(result, "error", None)
    if isinstance(result, dict):
        err = result.get("error")
        if result.get("failed") and not err:
            err = "run failed"
    if getattr(result, "failed", False) and not err:
        err = "run failed"
    if not err and not isinstance(result, dict):  # a run's summary says why it stopped
        err = _summary_of(result).get("failed")
    return str(err) if err else None


def _summary_of(result: Any) -> dict:
    s = result if isinstance(result, dict) else getattr(result, "summary", None)
    if callable(s):
        s = s()
    return s if isinstance(s, dict) else {}


_SUMMARY_KEYS = ("solver", "mean_error_m", "max_error_m", "ms_per_point", "unreachable_points",
                 "rms_error_m", "final_error_m", "sim_time_s", "wall_time_s", "realtime_factor",
                 "loop_realtime_factor", "process_realtime_factor")


_TRACKING_KEYS = ("mean_error_m", "max_error_m", "rms_error_m", "final_error_m")
"""Summary keys that measure tracking a reference (left out for a played pressure program)."""


def _report(cmd: str, out: Path, result: Any, quiet: bool = False) -> None:
    if quiet:
        return
    files = sorted(p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file()) \
        if out.is_dir() else []
    summary = _summary_of(result)
    parts = []
    if summary.get("pressure_program"):  # no reference was tracked: no tracking error to print
        parts.append("pressure program played (no tip reference to track)")
    for k in _SUMMARY_KEYS:
        if summary.get("pressure_program") and k in _TRACKING_KEYS:
            continue
        if k in summary:
            v = summary[k]
            if isinstance(v, float):
                v = f"{v:.4g}"
            elif isinstance(v, (list, tuple)):
                v = len(v)
            parts.append(f"{k} = {v}")
    if parts:
        print(f"softpcc {cmd}: " + ", ".join(parts))
    print(f"softpcc {cmd}: results in {out}/" + (f" ({', '.join(files)})" if files else ""))


def _staged(cmd: str, out: str, fn: Callable[..., Any], scenario: Any, *,
            report_quiet: bool = False, **optional) -> int:
    stage = StagedOutput(out)
    path = stage.open()
    try:
        result = _call(fn, scenario, path, **optional)
    except BaseException:
        stage.discard()
        raise
    stage.commit()
    msg = _failure_message(result)
    _report(cmd, Path(out), result, quiet=report_quiet and not msg)
    for w in _summary_of(result).get("warnings") or ():
        print(f"softpcc {cmd}: warning: {w}", file=sys.stderr)
    if msg:
        print(f"softpcc: error: {' '.join(msg.split())} (partial results kept in {out})", file=sys.stderr)
        return EXIT_FAILED
    return EXIT_OK


# --------------------------------------------------------------------------
# the commands: each handler registered with the function adding its arguments
# --------------------------------------------------------------------------

_COMMANDS: dict = {}
COMMAND_ORDER = ('ik', 'run', 'experiment', 'identify', 'learn', 'learn-step', 'tune', 'sweep', 'build-fmus', 'bench', 'export-ssp', 'plot', 'animate', 'check', 'cache')
"""The commands in the order ``softpcc --help`` lists them."""


def _command(name: str, arguments: Callable[[argparse.ArgumentParser], None], **parser_kw):
    """Register the decorated handler as ``softpcc NAME``.

    ``arguments(sp)`` adds the command's arguments to its sub-parser ``sp``;
    ``parser_kw`` are ``add_parser``'s (help, description, epilog ...).
    """
    def register(handler):
        _COMMANDS[name] = (arguments, parser_kw, handler)
        return handler
    return register


def _scenario_args(sp: argparse.ArgumentParser, out: bool = True) -> None:
    """SCENARIO, ``--out DIR`` (when ``out``) and ``--set KEY=VALUE``: every scenario command's."""
    sp.add_argument("scenario", metavar="SCENARIO", help="scenario TOML file")
    if out:
        sp.add_argument("--out", metavar="DIR", required=True, help="output directory")
    sp.add_argument("--set", metavar="KEY=VALUE", action="append", default=[],
                    help="override a scenario key, e.g. controller.kv=0.2 (repeatable)")


# --------------------------------------------------------------------------
# subcommands
# --------------------------------------------------------------------------

def _args_check(sp: argparse.ArgumentParser) -> None:
    """``softpcc check``'s arguments."""
    sp.add_argument("scenarios", nargs="+", metavar="SCENARIO", help="scenario TOML files")
    sp.add_argument("--set", metavar="KEY=VALUE", action="append", default=[],
                    help="override a scenario key before checking (repeatable)")


@_command('check', _args_check,
          help="check scenario files: schema, magnitudes, reachability, pressures, "
               "static stability",
          description="Check what can be known before running: the schema (every key, type, "
                      "range and unit against softpcc.scenario.schema), physically implausible "
                      "magnitudes (with a hint about [units]), reachability of the whole "
                      "trajectory by the IK, the feedforward pressures against the regulator "
                      "limits and the static stability of the robot.  One line per problem, "
                      "warnings marked; exit status 2 on an error, 0 with warnings only.")
def cmd_check(args) -> int:
    """Check scenario files: the schema, then :func:`softpcc.design.checks.check_scenario`.

    One line per problem (``FILE: error: KEY: ...`` or ``FILE: warning: ...``)
    and an ``ok`` line for a file without errors, on stdout; exit 2 if any file
    has an error, else 0 (warnings alone do not fail).  What a check does on the
    way (compiling the IK or a function on a cold cache) goes to stderr as
    progress, each file closed by a ``checking FILE: done`` line (none with
    ``--quiet``).
    """
    check = _resolve("softpcc.design.checks", "check_scenario", "check")
    stability = _resolve("softpcc.design.checks", "stability_summary", "check")
    overrides = parse_set(args.set)
    errors = 0
    for f in args.scenarios:
        with progress.step(f"checking {f}", min_report_s=0.0):
            errors += _check_file(f, overrides, check, stability)
    return EXIT_INPUT if errors else EXIT_OK


def _check_file(f, overrides, check, stability) -> int:
    """:func:`cmd_check` for one file: its result lines; 1 if it has an error, else 0."""
    from softpcc.scenario import load_scenario

    try:
        sc = load_scenario(f, overrides=overrides)
        problems = check(sc)
    except SoftPCCError as e:
        print(f"softpcc: error: {e}", file=sys.stderr)
        return 1
    for pr in problems:
        print(pr.line(f))
    if any(pr.severity == "error" for pr in problems):
        return 1
    r = sc.robot()
    t, P = sc.targets()
    if sc.closed_loop:
        loop = "closed loop" if sc.controller.feedback else "open loop"
        kind = f"co-simulation of {sc.duration:g} s, {loop}"
    else:
        kind = "IK only"
    n_warn = len(problems)
    print(f"{f}: ok — {sc.name}: {r.n_segments} segment(s) {'planar' if r.planar else '3D'}, "
          f"base {r.base}, {len(t)} targets, {kind}, {stability(sc)}"
          + (f", {n_warn} warning(s)" if n_warn else ""))
    return 0


def _args_ik(sp: argparse.ArgumentParser) -> None:
    """``softpcc ik``'s arguments."""
    _scenario_args(sp)


@_command('ik', _args_ik,
          help="trajectory IK of a scenario: ik.csv, summary.json, figures")
def cmd_ik(args) -> int:
    """``softpcc ik``: trajectory IK of a scenario."""
    sc = _load(args)
    fn = _resolve("softpcc.ik", "run_ik_scenario", "ik")
    return _staged("ik", args.out, fn, sc)


def _args_run(sp: argparse.ArgumentParser) -> None:
    """``softpcc run``'s arguments."""
    _scenario_args(sp)
    sp.add_argument("--quiet", action="store_true", help="no progress messages, no summary")
    sp.add_argument("--allow-saturation", action="store_true",
                    help="run even when the feedforward leaves the regulators' range for "
                         "more than 1 %% of the run (refused otherwise)")


@_command('run', _args_run,
          help="closed-loop co-simulation: results.csv, summary.json, figures")
def cmd_run(args) -> int:
    """``softpcc run``: closed-loop co-simulation of a scenario."""
    sc = _load(args)
    if not sc.closed_loop:
        raise SoftPCCError(f"{args.scenario}: duration: missing (required for 'softpcc run': "
                           f"a closed-loop scenario has a duration in s; use 'softpcc ik' "
                           f"for a kinematic one)")
    from softpcc.outputs import figure_workers

    # forked before the loop's modules (CasADi, FMPy) are imported: the figure
    # workers import matplotlib meanwhile, and run_scenario hands them the figures
    workers = figure_workers.start(2) if sc.outputs.figures else None
    try:
        fn = _resolve("softpcc.loop.scenario_run", "run_scenario", "run")
        return _staged("run", args.out, fn, sc, report_quiet=args.quiet, progress=not args.quiet,
                       quiet=args.quiet, figure_workers=workers,
                       refuse_saturation=not args.allow_saturation)
    finally:
        if workers is not None:
            workers.close()


def _args_plot(sp: argparse.ArgumentParser) -> None:
    """``softpcc plot``'s arguments."""
    sp.add_argument("dir", metavar="DIR", help="output directory of 'softpcc run'")
    sp.add_argument("--format", choices=("png", "pdf", "svg"), default="png",
                    help="figure format (default png)")


@_command('plot', _args_plot,
          help="redraw a run's figures from its results.csv",
          description="Redraw the figures of a 'softpcc run' output directory "
                      "(tracking, error, pressures, states) from its results.csv "
                      "and summary.json, e.g. as PDF for a paper.")
def cmd_plot(args) -> int:
    """``softpcc plot``: redraw a run's figures from its ``results.csv``."""
    fn = _resolve("softpcc.outputs.plots", "replot_run", "plot")
    paths = fn(args.dir, fmt=args.format)
    print(f"softpcc plot: {', '.join(str(p) for p in paths)}")
    return EXIT_OK


def _args_animate(sp: argparse.ArgumentParser) -> None:
    """``softpcc animate``'s arguments."""
    sp.add_argument("dir", metavar="DIR", help="output directory of 'softpcc run'")
    sp.add_argument("--frames", type=int, default=60, help="number of frames (default 60)")
    sp.add_argument("--fps", type=float, default=15.0, help="frames per second (default 15)")
    sp.add_argument("--format", choices=("gif", "mp4"), default="gif",
                    help="gif (Pillow) or mp4 (needs ffmpeg on PATH); default gif")


@_command('animate', _args_animate,
          help="animation of the robot's backbone over a run (GIF/MP4)",
          description="The robot's shape (from the recorded states), the desired "
                      "and the reached tip path over a 'softpcc run', written to "
                      "DIR/animation.gif (Pillow) or .mp4 (ffmpeg).")
def cmd_animate(args) -> int:
    """``softpcc animate``: the robot's backbone over a run, as GIF or MP4."""
    fn = _resolve("softpcc.loop.replay", "animate_run", "animate")
    path = fn(args.dir, frames=args.frames, fmt=args.format, fps=args.fps)
    print(f"softpcc animate: {path}")
    return EXIT_OK


def _args_tune(sp: argparse.ArgumentParser) -> None:
    """``softpcc tune``'s arguments."""
    _scenario_args(sp)
    sp.add_argument("--uncertainty", metavar="IDENTIFY.json", default=None,
                    help="the identify.json of the scenario's (identified) robot: the design "
                         "plants are its 3-sigma covariance draws instead of +-20 %% mass, a1, a4")


@_command('tune', _args_tune,
          help="controller design (linearised loop, margins) for a scenario",
          formatter_class=argparse.RawDescriptionHelpFormatter,
          description="Design the feedback gains kp, kv of a closed-loop scenario on models "
                      "linearised from the plant (python-control), check them in co-simulation, "
                      "and write DIR/gains.json (scenario vs designed gains, margins, damping, "
                      "bandwidth, co-simulated errors), DIR/bode.png, DIR/step.png and "
                      "DIR/tuned.toml (the scenario with the designed gains).",
          epilog="The method and specification come from the scenario's [tuning] section or "
                 "--set:\n"
                 "  --set tuning.method='\"pole\"'     performance (default) | pole | lqr\n"
                 "  --set tuning.zeta_min=0.6        damping >= 0.5 by default\n"
                 "  --set tuning.pm_min_deg=50       phase margin >= 45 deg\n"
                 "  --set tuning.gm_min_db=6         gain margin >= 6 dB\n"
                 "  --set tuning.cosim=false         skip the co-simulation proof\n"
                 "(all keys and defaults: softpcc.scenario.schema's docstring).  When no design "
                 "beats the scenario's gains in co-simulation, the scenario's are kept and "
                 "'gains unchanged' is printed.")
def cmd_tune(args) -> int:
    """``softpcc tune``: controller design for a scenario."""
    sc = _load(args)
    fn = _resolve("softpcc.design.tuning", "tune_scenario", "tune")
    return _staged("tune", args.out, lambda s, out: fn(s, out, uncertainty=args.uncertainty), sc)


def _args_experiment(sp: argparse.ArgumentParser) -> None:
    """``softpcc experiment``'s arguments."""
    _scenario_args(sp)
    sp.add_argument("--sets", type=int, default=16, help="quasi-static sets (default 16)")
    sp.add_argument("--hold", type=float, default=5.0, help="hold time per set [s] (default 5)")


@_command('experiment', _args_experiment,
          help="identification experiment: program.csv (pressures to "
               "play) and experiment.toml (plays it on the plant)")
def cmd_experiment(args) -> int:
    """``softpcc experiment``: the identification experiment's pressure program and scenario."""
    sc = _load(args)
    fn = _resolve("softpcc.design.identify.experiment", "write_experiment", "experiment")
    return _staged("experiment", args.out, lambda s, out: fn(s, out, sets=args.sets, hold=args.hold),
                   sc)


def _args_identify(sp: argparse.ArgumentParser) -> None:
    """``softpcc identify``'s arguments."""
    _scenario_args(sp)
    sp.add_argument("--data", metavar="FILE.csv", required=True,
                    help="measured record (results.csv columns with a units line)")


@_command('identify', _args_identify,
          help="identify the robot's model from measured data: "
               "robot.toml, identify.json, figures")
def cmd_identify(args) -> int:
    """``softpcc identify``: the robot's model and the regulators from measured data."""
    sc = _load(args)
    fn = _resolve("softpcc.design.identify", "identify", "identify")
    code = _staged("identify", args.out, lambda s, out: fn(s, args.data, out), sc)
    _print_identify_notes(Path(args.out) / "identify.json")
    return code


def _print_identify_notes(path: Path) -> None:
    """identify.json's notes on the data and warnings on the parameters, one line each."""
    import json

    try:
        s = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return
    for n in s.get("data_notes", []):
        print(f"softpcc identify: data: {n}")
    for w in s.get("warnings", []):
        print(f"softpcc identify: warning: {w}")


def _args_learn(sp: argparse.ArgumentParser) -> None:
    """``softpcc learn``'s arguments."""
    _scenario_args(sp)
    sp.add_argument("--trials", type=int, default=10, help="number of runs (default 10)")
    sp.add_argument("--uncertainty", metavar="IDENTIFY.json", default=None,
                    help="the identify.json of the scenario's (identified) robot: the learning "
                         "filter is designed for its 3-sigma covariance ellipsoid instead of "
                         "+-20 %% stiffness")
    sp.add_argument("--records", action="store_true",
                    help="also write each trial's results.csv (trial_<j>/)")
    sp.add_argument("--harmonics", type=int, default=0, metavar="H",
                    help="correct the learning operator from the trials at the reference's "
                         "fundamental and harmonics up to H (secant; default 0: the model's alone)")
    sp.add_argument("--q-increment", action="store_true",
                    help="Q-filter the update only, not the correction learnt so far (no error "
                         "floor from the filter when a poor model needs a large correction)")
    sp.add_argument("--quiet", action="store_true", help="no progress, no summary")


@_command('learn', _args_learn,
          help="iterative learning control of the feedforward over "
               "repeated runs: per-trial summaries, learned feedforward")
def cmd_learn(args) -> int:
    """``softpcc learn``: iterative learning of the feedforward over repeated runs."""
    sc = _load(args)
    fn = _resolve("softpcc.design.learn", "learn", "learn")
    return _staged("learn", args.out, lambda s, out: fn(s, out, trials=args.trials,
                                                        quiet=args.quiet,
                                                        uncertainty=args.uncertainty,
                                                        records=args.records,
                                                        harmonics=args.harmonics,
                                                        q_increment=args.q_increment),
                   sc, report_quiet=args.quiet)


def _args_learn_step(sp: argparse.ArgumentParser) -> None:
    """``softpcc learn-step``'s arguments."""
    _scenario_args(sp)
    sp.add_argument("--record", metavar="TRIAL.csv", default=None,
                    help="the trial just played from the state's program.csv, logged as the "
                         "documented CSV (results.csv's columns, a units line)")
    sp.add_argument("--state", metavar="DIR", default=None,
                    help="the folder of the previous step (omit both to start: the program of "
                         "trial 1)")
    sp.add_argument("--uncertainty", metavar="IDENTIFY.json", default=None,
                    help="when starting: design the learning filter for this identification's "
                         "covariance instead of +-20 %% stiffness")
    sp.add_argument("--gain", type=float, default=0.5,
                    help="when starting: the learning gain (default 0.5; the design checks it)")
    sp.add_argument("--harmonics", type=int, default=0, metavar="H",
                    help="when starting: correct the learning operator from the trials at the "
                         "reference's fundamental and harmonics up to H (default 0: off)")
    sp.add_argument("--q-increment", action="store_true",
                    help="when starting: Q-filter the update only, not the correction learnt so "
                         "far (no error floor from the filter when the correction is large)")


@_command('learn-step', _args_learn_step,
          help="one learning step from a trial run outside (hardware, another tool): "
               "the next program.csv and the learning state",
          description="Learning with trials run outside softpcc. Start: softpcc learn-step "
                      "SCENARIO --out S1 writes S1/program.csv (commanded pressures at the "
                      "control rate). Play it, log the trial, then softpcc learn-step SCENARIO "
                      "--state S1 --record trial1.csv --out S2, and so on. "
                      "S<j>/best_correction.csv is the best trial's correction, for "
                      "[controller] learned_feedforward. softpcc learn takes the same step "
                      "after each simulated trial.")
def cmd_learn_step(args) -> int:
    """``softpcc learn-step``: one learning step from a logged trial."""
    sc = _load(args)
    fn = _resolve("softpcc.design.learn", "learn_step", "learn-step")
    return _staged("learn-step", args.out,
                   lambda s, out: fn(s, out, record=args.record, state=args.state,
                                     uncertainty=args.uncertainty, gain=args.gain,
                                     harmonics=args.harmonics,
                                     q_increment=args.q_increment), sc)


def _args_sweep(sp: argparse.ArgumentParser) -> None:
    """``softpcc sweep``'s arguments."""
    sp.add_argument("study", metavar="STUDY", nargs="?", default=None,
                    help="study TOML file (optional with --scenario)")
    sp.add_argument("--scenario", metavar="FILE", default=None, help="closed-loop scenario to vary")
    sp.add_argument("--grid", metavar="KEY=V1,V2,...", action="append", default=[],
                    help="grid values of a parameter (repeatable; full factorial)")
    sp.add_argument("--sample", metavar="KEY=DIST:A:B", action="append", default=[],
                    help="Monte-Carlo parameter: uniform:LOW:HIGH, normal:MEAN:STD, "
                         "lognormal:MEDIAN:SIGMA or choice:V1,V2,... (repeatable)")
    sp.add_argument("--samples", type=int, default=None, help="Monte-Carlo samples per grid point")
    sp.add_argument("--seed", type=int, default=None, help="Monte-Carlo seed")
    sp.add_argument("--set", metavar="KEY=VALUE", action="append", default=[],
                    help="override applied to every run, e.g. duration=3 (repeatable)")
    sp.add_argument("--out", metavar="DIR", required=True, help="output directory (resumed if present)")
    sp.add_argument("--scheduler", metavar="ADDRESS", default=None,
                    help="existing Dask scheduler, e.g. tcp://host:8786, or 'serial' "
                         "(default: a local cluster)")
    sp.add_argument("--workers", type=int, default=2, help="local cluster processes (default 2)")
    sp.add_argument("--retry-failed", action="store_true", help="redo runs recorded as failed")
    sp.add_argument("--quiet", action="store_true", help="no line per run")


@_command('sweep', _args_sweep,
          help="parameter study (grid / Monte Carlo) of co-simulations on Dask",
          description="A study from a TOML file, from the command line, or both: "
                      "softpcc sweep --scenario scenarios/e1_circle.toml "
                      "--grid regulator.delay=0.08,0.12,0.16 "
                      "--sample plant_scale.mass=normal:1:0.1 --samples 8 --out DIR")
def cmd_sweep(args) -> int:
    """``softpcc sweep``: a parameter study on Dask (resumes finished runs found in DIR)."""
    fn = _resolve("softpcc.design.study", "run_study", "sweep")
    from softpcc.design.study import format_table, study_from_options

    st = study_from_options(args.study, scenario=args.scenario, grid=parse_grid(args.grid),
                            sample=parse_samples(args.sample), samples=args.samples,
                            seed=args.seed, base=parse_set(args.set))
    res = fn(st, args.out, scheduler=args.scheduler, workers=args.workers,
             retry_failed=args.retry_failed, quiet=args.quiet)
    s = res.summary
    print(format_table(s["statistics"]))
    print(f"softpcc sweep: {s['runs']} runs ({s['executed']} executed, {s['resumed']} resumed, "
          f"{s['failed']} failed) in {s['wall_time_s']:.1f} s; results in {args.out}/results.csv")
    if s["failed"]:
        first = " ".join(str(s["failures"][0]["error"] if s.get("failures") else "?").split())
        print(f"softpcc: error: {s['failed']} of {s['runs']} runs failed; the first: {first}",
              file=sys.stderr)
        for f in s["failures"][:10]:
            print(f"softpcc sweep: run {f['index']} ({f['key']}) failed: {f['error']}", file=sys.stderr)
        more = s["failed"] - min(10, len(s["failures"]))
        if more > 0:
            print(f"softpcc sweep: ... and {more} more (summary.json, results.csv)", file=sys.stderr)
        return EXIT_FAILED
    return EXIT_OK


def _args_build_fmus(sp: argparse.ArgumentParser) -> None:
    """``softpcc build-fmus``'s arguments."""
    sp.add_argument("scenarios", nargs="*", metavar="SCENARIO",
                    help="scenarios whose robots to build for (default: every closed-loop "
                         "scenario in ./scenarios)")
    sp.add_argument("--out", metavar="DIR", default="fmus", help="output directory (default: fmus)")
    sp.add_argument("--fmi", type=int, choices=(2, 3), action="append",
                    help="FMI version (repeatable; default both)")
    sp.add_argument("--platforms", action="append", metavar="P1,P2",
                    help="binary platforms: x86_64-linux, x86_64-windows, aarch64-linux "
                         "(comma separated or repeated; default x86_64-linux only; "
                         "aarch64-linux goes into FMI 3 FMUs only)")


@_command('build-fmus', _args_build_fmus,
          help="build the plant, regulator and sensor FMUs")
def cmd_build_fmus(args) -> int:
    """``softpcc build-fmus``: build the FMUs of the given (or all closed-loop) scenarios."""
    from softpcc.scenario import load_scenario
    fn = _resolve("softpcc.fmi.build", "build_all", "build-fmus")
    files = list(args.scenarios)
    if not files:
        files = sorted(str(p) for p in Path("scenarios").glob("*.toml"))
        if not files:
            raise SoftPCCError("build-fmus: no scenarios given and none found in ./scenarios")
    robots, sections = [], []      # the plant each loop meets: [plant] model, sections
    for f in files:
        sc = load_scenario(f)
        n_sec = sc.plant.sections if sc.plant.model == "sections" else None
        if (args.scenarios or sc.closed_loop) and (sc.robot(), n_sec) not in zip(robots, sections):
            robots.append(sc.robot())
            sections.append(n_sec)
    versions = tuple(args.fmi) if args.fmi else (2, 3)
    Path(args.out).mkdir(parents=True, exist_ok=True)
    kw = {}
    if args.platforms:      # only when asked for: the default is build_all's
        kw["platforms"] = [p.strip() for item in args.platforms for p in item.split(",")
                           if p.strip()]
    if any(n is not None for n in sections):
        kw["plant_sections"] = sections
    paths = fn(robots, args.out, fmi_versions=versions, **kw)
    for p in paths or ():
        print(p)
    print(f"softpcc build-fmus: {len(paths or ())} FMU(s) in {args.out}/")
    return EXIT_OK


def _args_export_ssp(sp: argparse.ArgumentParser) -> None:
    """``softpcc export-ssp``'s arguments."""
    sp.add_argument("scenario", metavar="SCENARIO", help="scenario TOML file")
    sp.add_argument("--out", metavar="FILE.ssp", required=True, help="the .ssp file to write")
    sp.add_argument("--whole-loop", action="store_true",
                    help="the whole loop of 'softpcc run': also the IMU and camera FMUs, and "
                         "the scenario's estimator in the controller FMU (default: plant, "
                         "regulator and controller reading the plant's state)")
    sp.add_argument("--set", metavar="KEY=VALUE", action="append", default=[],
                    help="override a scenario key, e.g. duration=2 (repeatable)")


@_command('export-ssp', _args_export_ssp,
          help="the closed loop (plant, regulator, controller FMUs) "
               "as an SSP 1.0 package")
def cmd_export_ssp(args) -> int:
    """``softpcc export-ssp``: the closed loop of a scenario as an SSP 1.0 package."""
    sc = _load(args)
    if not sc.closed_loop:
        raise SoftPCCError(f"{args.scenario}: duration: missing (export-ssp needs a closed-loop "
                           f"scenario)")
    fn = _resolve("softpcc.export.ssp", "export_ssp", "export-ssp")
    path = fn(sc, args.out, whole_loop=args.whole_loop)
    print(f"softpcc export-ssp: {path}")
    return EXIT_OK


# options of `softpcc bench`, each passed to the kinds whose run() takes it
_BENCH_FLAGS = {
    "--cases": dict(default=None, help="ik, cosim, study, first-run, learn, gap, disturbance: "
                                       "comma-separated subset of the cases (study: serial,ceiling,"
                                       "cold,warm,tax; first-run: warm,cold; gap: E1,E3,E4,tune,"
                                       "tune_E3,tune_E4; disturbance: E1_payload,E1_push,E1_leak,"
                                       "E3_payload,E3_push,E3_leak)"),
    "--repeats": dict(type=int, default=None,
                      help="ik, fmu, cosim, first-run, ocp, peers, regulator: repeats (median reported; cosim, peers: best); study: rounds of the cases in alternation (each round's ratios and their median)"),
    "--points": dict(type=int, default=None, help="ik: targets per case (default all)"),
    "--baseline-points": dict(default=None, help="ik: points each baseline solves, or 'all' (default 100)"),
    "--with-scaling": dict(action="store_true", help="ik: also the segments/m scaling study"),
    "--calls": dict(type=int, default=None, help="fmu: calls per repeat (default 2000)"),
    "--step": dict(type=float, default=None, help="fmu: communication step [s] (default 0.004)"),
    "--segments": dict(default=None, help="fmu, plant_step: robot sizes, e.g. 1,2,3,4"),
    "--fmi": dict(type=int, choices=(2, 3), default=None, help="fmu, ocp, regulator: FMI version (default 2)"),
    "--runs": dict(type=int, default=None, help="study: number of runs (default 256)"),
    "--duration": dict(type=float, default=None, help="study: simulated time per run [s] (default 10); "
                                                            "external: E1's duration (default 4); "
                                                            "peers: simulated time (default 10 and 60); "
                                                            "regulator: simulated time (default 2)"),
    "--workers": dict(type=int, default=None, help="study: Dask workers (default 2)"),
    "--trials": dict(type=int, default=None, help="learn, gap: trials per case (default 10)"),
    "--seeds": dict(type=int, default=None, help="identify: noisy repeats (default 5)"),
    "--out": dict(default=None, help="disturbance: folder for the figures"),
    "--without-tune": dict(action="store_true",
                           help="disturbance: the scenario's gains' variants only (no tune)"),
}


def _bench_options(args) -> dict:
    """The ``softpcc bench`` flags given on the command line, as ``run()`` keyword arguments."""
    def csv(s):
        return [c.strip() for c in s.split(",") if c.strip()]
    conv = {"cases": csv, "segments": lambda s: tuple(int(c) for c in csv(s)),
            "baseline_points": lambda s: None if s == "all" else int(s), "fmi": None}
    out = {}
    for flag in _BENCH_FLAGS:
        key = flag[2:].replace("-", "_")
        v = getattr(args, key)
        if v is None or v is False:
            continue
        if key == "fmi":
            out["fmi_version"] = v
        else:
            out[key] = conv[key](v) if key in conv else v
    kind = args.kind
    allowed = set(inspect.signature(_resolve(f"softpcc.bench.{kind.replace('-', '_')}", "run",
                                             f"bench {kind}")).parameters)
    bad = sorted(k for k in out if k not in allowed)
    if bad:
        raise SoftPCCError(f"bench {kind}: option(s) {', '.join(bad)} not taken; "
                           f"allowed: {', '.join(sorted(allowed))}")
    return out



def _cell(k: str, v: Any) -> str | None:
    if isinstance(v, bool) or v is None:
        return None if v is None else f"{k} = {v}"
    if isinstance(v, float):
        return f"{k} = {v:.4g}"
    if isinstance(v, (int, str)):
        return f"{k} = {v}"
    return None


def _flat(d: dict, prefix: str = "", depth: int = 2):
    """``(dotted key, value)`` of a nested dict's non-dict entries, ``depth`` levels down."""
    for k, v in d.items():
        if isinstance(v, dict):
            if depth > 0:
                yield from _flat(v, f"{prefix}{k}.", depth - 1)
        else:
            yield f"{prefix}{k}", v


def bench_lines(result: Any) -> list[str]:
    """A benchmark's result as lines of text: one per case, its scalar figures.

    Nested figures (per-solver tables, time splits) are shown with dotted
    keys (``solvers.scipy.ms_per_point = ...``); ``--json`` prints everything.
    """
    if not isinstance(result, dict):
        return [str(result)]
    lines = []
    for c in result.get("cases") or []:
        if not isinstance(c, dict):
            continue
        if isinstance(c.get("solvers"), dict):  # bench ik: ms per point and error per solver
            cells = [f"{name}: " + (f"{st['ms_per_point']:.4g} ms/pt"
                                    if isinstance(st.get("ms_per_point"), (int, float)) else "?")
                     + (f", mean err {st['mean_error_m']:.2e} m"
                        if isinstance(st.get("mean_error_m"), (int, float)) else "")
                     for name, st in c["solvers"].items() if isinstance(st, dict)]
            lines.append(f"{c.get('case', '?')}: " + "; ".join(cells))
            continue
        cells = [x for k, v in _flat(c) if k != "case" for x in [_cell(k, v)] if x]
        lines.append(f"{c.get('case', '?')}: " + ", ".join(cells))
    met = result.get("targets_met")
    if isinstance(met, dict) and met:
        lines.append("targets met: " + ", ".join(f"{k} = {v}" for k, v in met.items()))
    lines.append("(all figures, with the machine's description: --json)")
    return lines


def _args_bench(sp: argparse.ArgumentParser) -> None:
    """``softpcc bench``'s arguments."""
    sp.add_argument("kind", choices=("ik", "fmu", "cosim", "study", "plant_step", "first-run",
                                       "sections", "elastica", "learn", "identify", "gap", "ocp",
                                       "external", "peers", "disturbance", "regulator"),
                    help="which benchmark")
    sp.add_argument("--json", action="store_true", help="print the full JSON")
    for flag, kw in _BENCH_FLAGS.items():
        sp.add_argument(flag, **kw)


@_command('bench', _args_bench,
          help="benchmarks: ik, fmu, cosim, study, ... (figures in BENCHMARKS.md)",
          formatter_class=argparse.RawDescriptionHelpFormatter,
          description="Run a benchmark and print one line per case (--json: everything, with "
                      "the machine's description and load).  Each is softpcc.bench.KIND.run(...).",
          epilog="kinds:\n"
                 "  ik     trajectory IK of S1/S2/S3: softpcc vs SciPy SLSQP vs CasADi+IPOPT\n"
                 "         (same points, same warm start; baselines on --baseline-points)\n"
                 "  fmu    doStep and derivative calls of the plant/regulator/IMU/camera FMUs,\n"
                 "         1-4 segments (builds the FMUs it lacks first: minutes when uncached)\n"
                 "  cosim  closed-loop real-time factors of E1, E3, E4, S3 (offline and online IK)\n"
                 "  study  a Dask parameter study against the same runs in series\n"
                 "  plant_step  where the plant FMU's co-simulation step spends its time\n"
                 "  first-run  whole 'softpcc run' commands: warm E1 and a cold 3-segment\n"
                 "         first run (empty caches), wall clock and CPU\n"
                 "  sections  the sections plant against the PCC plant: doStep, E1 loop, energy\n"
                 "  elastica  PCC and sections plants against PyElastica (statics, frequency)\n"
                 "  identify  parameter recovery from synthetic data (PCC, sections plants)\n"
                 "  learn  ILC over trials on mismatched plants (E1, E3, E4)\n"
                 "  ocp   CasADi's optimal control through the plant FMU: its exact derivatives\n"
                 "         against finite differences (IPOPT iterations, FMU evaluations)\n"
                 "  gap   data -> identify -> tune -> learn -> run on the robot != model plant\n"
                 "         (--cases E1,E3,E4,tune,tune_E3,tune_E4; tune is E1; a tune case reuses\n"
                 "         its scenario's identification when both run)\n"
                 "  peers  E1's loop in softpcc against libcosim and FMPy's SSP master on the\n"
                 "         exported SSP, one process, 10 s and 60 s (--duration: one of them)\n"
                 "  disturbance  payload, push, leak on E1 and two-segment E3: scenario vs tuned\n"
                 "         gains, with and without the task-space outer loop (--cases E1_payload,\n"
                 "         ..., E3_leak; --out DIR for the figures)\n"
                 "  regulator  the regulator FMU in model exchange: time events and wall time,\n"
                 "         sample_events on_change against every_sample (FMPy's CVODE)\n"
                 "options apply to the kinds listed in their help; others are refused.")
def cmd_bench(args) -> int:
    """``softpcc bench``: run a benchmark, print its JSON (``--json``) or a summary."""
    fn = _resolve(f"softpcc.bench.{args.kind.replace('-', '_')}", "run", f"bench {args.kind}")
    result = to_jsonable(fn(**_bench_options(args)))
    if args.json:
        print(json.dumps(result, indent=2))
        return EXIT_OK
    for line in bench_lines(result):
        print(line)
    return EXIT_OK


def _args_cache(sp: argparse.ArgumentParser) -> None:
    """``softpcc cache``'s arguments."""
    sp.add_argument("action", choices=("clear", "dirs"))


@_command('cache', _args_cache,
          help="the build caches (compiled functions, IK, FMUs): "
               "clear them, or print their folders")
def cmd_cache(args) -> int:
    """``softpcc cache {clear,dirs}``: empty the build caches, or print where they are."""
    from softpcc import native

    if args.action == "dirs":
        for name in native.CACHE_NAMES:
            print(f"{name}: {native.cache_path(name)}")
        return EXIT_OK
    removed = native.clear_caches()
    for path in removed:
        print(f"removed {path}")
    print(f"softpcc cache clear: {len(removed)} files removed")
    return EXIT_OK


# --------------------------------------------------------------------------
# parser and entry point
# --------------------------------------------------------------------------

def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``softpcc``: each command's arguments from its ``_args_*``."""
    p = _Parser(prog="softpcc", description="Soft PCC robots: geometric IK and FMI co-simulation "
                                            "(Keyvanara et al., Sensors 2023, reimplemented).")
    p.add_argument("--version", action="version", version=f"softpcc {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True
    for name in COMMAND_ORDER:
        arguments, parser_kw, handler = _COMMANDS[name]
        sp = sub.add_parser(name, **parser_kw)
        arguments(sp)
        if not any("--quiet" in a.option_strings for a in sp._actions):
            sp.add_argument("--quiet", action="store_true", help="no progress messages on stderr")
        sp.set_defaults(func=handler)
    return p


def _one_line(e: BaseException) -> str:
    if isinstance(e, OSError) and e.strerror:
        where = f"{e.filename}: " if e.filename else ""
        return f"{where}{e.strerror}"
    return " ".join(str(e).split()) or type(e).__name__


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``softpcc`` console script; returns the exit status."""
    args = build_parser().parse_args(argv)
    progress.enable(not getattr(args, "quiet", False))
    interrupt.install()
    try:
        code = args.func(args)
        interrupt.check()  # a Ctrl-C swallowed on the way (interrupt's docstring)
        return code
    except SoftPCCError as e:
        print(f"softpcc: error: {_one_line(e)}", file=sys.stderr)
        return EXIT_INPUT
    except OSError as e:
        print(f"softpcc: error: {_one_line(e)}", file=sys.stderr)
        return EXIT_INPUT
    except _Unavailable as e:
        print(f"softpcc: error: {e}", file=sys.stderr)
        return EXIT_FAILED
    except KeyboardInterrupt:
        print("softpcc: interrupted", file=sys.stderr)
        return EXIT_INTERRUPT


def console_main() -> None:
    """The ``softpcc`` console script (and ``python -m softpcc.cli``): :func:`main`, then exit.

    When :func:`main` returns, every output is written, closed and renamed
    into place; the exit handlers (``atexit``: temporary directories,
    multiprocessing's clean-up) run here and the standard streams are flushed.
    What is left of a normal exit is the interpreter freeing every object of
    every module (CasADi's, NumPy's, matplotlib's), 0.1-0.2 s of a short
    command that nothing needs, so the process ends with :func:`os._exit`.
    """
    import atexit
    import os

    code = main()
    atexit._run_exitfuncs()
    try:
        sys.stdout.flush()
        sys.stderr.flush()
    except (OSError, ValueError):  # a closed pipe (``softpcc ... | head``)
        code = code or EXIT_FAILED
    os._exit(code)


if __name__ == "__main__":  # pragma: no cover
    console_main()
