"""The scenario-level run: a scenario file in, the closed loop run, its files out (``softpcc run``).

:func:`run_scenario` reads the scenario, builds (or finds) its FMUs, solves the IK
reference (:func:`scenario_reference`, or :func:`scenario_online_reference` during the
run), compiles the loop's functions, runs the co-simulation master
(:func:`softpcc.loop.master.simulate`) and writes ``results.csv``, the figures and
``summary.json`` (:func:`write_outputs`).  The master itself knows nothing of scenario
files or outputs.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np

from softpcc.errors import SoftPCCError
from softpcc.loop.config import LoopConfig, loop_config
from softpcc.loop.fmus import _fmus_in_background
from softpcc.loop.master import CosimResult, simulate
from softpcc.loop.step import loop_step_function
from softpcc.loop.reference import Reference, build_reference
from softpcc.loop.wiring import check_plant_interface, plant_has_states
from softpcc.model import dynamics as dyn_mod
from softpcc.model.robot import Robot
from softpcc.outputs import figure_workers as figure_workers_mod, progress as progress_mod


def scenario_reference(sc, cfg: LoopConfig | None = None) -> Reference:
    """The IK reference of a closed-loop scenario on its control grid.

    The grid covers the run plus the feedforward's preview; the reference
    starts at the scenario's ``q0``, holds it for the regulator delay and
    blends into the trajectory over ``lead_in`` (:func:`build_reference`);
    a path that ends on the grid stops smoothly (:func:`reference_targets`).
    """
    from softpcc.ik import IKOptions

    cfg = cfg or loop_config(sc)
    h = cfg.step
    K = int(round(cfg.duration / h)) + 1 + int(np.ceil(cfg.controller.preview / h)) + 2
    return build_reference(sc.robot(), reference_targets(sc, K * h), h, K,
                           IKOptions(**sc.ik_kwargs()),
                           rates=cfg.controller.use_reference_rates,
                           q0=sc.simulation.q0 or None, lead_in=sc.simulation.lead_in,
                           hold=sc.regulator.delay)


def reference_targets(sc, t_grid: float):
    """``targets_at(t)`` of the reference: the scenario's path, stopping smoothly where it ends.

    A path that ends before ``t_grid`` (the end of the reference's grid: the
    run and the preview) is slowed to a stop over ``[simulation] lead_in``
    around its end (:func:`softpcc.loop.reference.smooth_stop`); the same
    targets for the offline and the online reference.
    """
    from softpcc.loop.reference import smooth_stop

    t_end = sc.reference().span * sc.trajectory.time_scale
    D = sc.simulation.lead_in
    if not D > 0 or t_end - 0.5 * D >= t_grid:
        return sc.targets_at
    return lambda t: sc.targets_at(smooth_stop(t, t_end, D))


def scenario_online_reference(sc, cfg: LoopConfig | None = None):
    """The reference of :func:`scenario_reference`, computed during the run instead.

    Returns a :class:`softpcc.loop.online.OnlineReference` (``[ik] online = true``):
    same grid, start, hold and lead-in, same numbers; the IK and the
    feedforward of each point are computed when the loop needs them.
    """
    from softpcc.ik import IKOptions
    from softpcc.loop.online import OnlineReference

    cfg = cfg or loop_config(sc)
    h = cfg.step
    K = int(round(cfg.duration / h)) + 1 + int(np.ceil(cfg.controller.preview / h)) + 2
    robot = sc.robot()
    return OnlineReference(robot, dyn_mod.dynamics(robot), cfg.controller,
                           reference_targets(sc, K * h), h, K,
                           IKOptions(**sc.ik_kwargs()), rates=cfg.controller.use_reference_rates,
                           q0=sc.simulation.q0 or None, lead_in=sc.simulation.lead_in,
                           hold=sc.regulator.delay)


SATURATION_LIMIT = 0.01
"""Share of a run whose commanded pressures may sit at the regulators' limits before
``softpcc check`` / ``softpcc run`` refuse (feedforward) or warn (the run's commands)."""


def feedforward_saturation(sc, ref: Reference, cfg: LoopConfig) -> dict | None:
    """Where the reference's feedforward leaves the regulators' range, or None.

    Returns ``{"share", "message"}``: the share of the run's steps with a
    feedforward pressure beyond ``[p_min, p_max]`` (1 Pa of round-off
    allowed) and one line naming the worst channel, when and by how much,
    and what to change (``[ik] actuation = true`` for a chain whose IK does
    not know it yet).
    """
    from softpcc.loop.control import feedforward_pressures
    from softpcc.model import names as names_mod

    robot = sc.robot()
    dyn = dyn_mod.dynamics(robot)
    u = feedforward_pressures(robot, dyn, cfg.controller, ref.q, ref.qd, ref.qdd, cfg.step, dyn.p0)
    u = u[:int(round(sc.duration / cfg.step)) + 1]
    over = np.maximum(u - robot.p_max, robot.p_min - u)
    if not over.max() > 1.0:
        return None
    k, j = np.unravel_index(int(np.argmax(over)), over.shape)
    share = float(np.mean(np.any(over > 1.0, axis=1)))
    label, bound = ("p_max", robot.p_max) if u[k, j] > robot.p_max else ("p_min", robot.p_min)
    redundant = robot.n_segments > 1
    fix = ("set [ik] actuation = true (the IK then spreads the bending by the static pressures), "
           "slow the trajectory" if redundant and not sc.ik.actuation else "slow the trajectory")
    return {"share": share, "label": label,
            "message": f"the feedforward needs {u[k, j] / 1e3:.4g} kPa on "
                       f"{names_mod.input_names(robot)[j]} at t = {k * cfg.step:.4g} s, beyond "
                       f"{label} = {bound / 1e3:g} kPa ({100 * share:.3g} % of the run saturates); "
                       f"{fix}, keep it nearer the straight pose, or widen the regulators' range"}


def run_scenario(scenario, out_dir=None, progress: bool = False, quiet: bool = True,
                 fmus: dict | None = None, cfg: LoopConfig | None = None,
                 figure_workers: "figure_workers_mod.FigureWorkers | None" = None,
                 refuse_saturation: bool = False) -> CosimResult:
    """Run a closed-loop scenario, and write its results if ``out_dir`` is given.

    Four named steps, each timed in ``summary["process_split_s"]``: the FMUs
    (``build``: found in the cache or built, in a forked process while this
    one goes on), the IK reference (``ik``), the loop's compiled estimator,
    law and feedforward (``setup``), the loop (``loop``) and the files
    (``outputs``); ``startup`` is the process's time before this call
    (interpreter, imports, reading the scenario).

    Parameters
    ----------
    scenario : softpcc.scenario.Scenario or path
    out_dir : path, optional
        Writes ``results.csv`` (time and every signal, units in the header),
        ``summary.json`` and the figures there.
    progress : bool
        Progress bar on stderr (when :func:`softpcc.outputs.progress.enable` is on).
    fmus : dict, optional
        FMU paths (default: built for the scenario's robot).
    cfg : LoopConfig, optional
        Overrides the configuration derived from the scenario.
    figure_workers : softpcc.outputs.figure_workers.FigureWorkers, optional
        Workers the caller started earlier (``softpcc run`` does, before importing
        this module), which draw the figures; by default they are started here
        when there are figures to write.  Ended when this returns.
    refuse_saturation : bool
        Raise :class:`SoftPCCError` before the loop when the feedforward
        leaves the regulators' range for more than :data:`SATURATION_LIMIT`
        of the run (:func:`feedforward_saturation`; ``softpcc run`` does).
        Either way, a run whose commands sit at the limits for more than
        that share has a line in ``summary["warnings"]``.

    Returns
    -------
    CosimResult
    """
    from softpcc.scenario import load_scenario

    t_start = progress_mod.process_elapsed()
    sc = scenario if hasattr(scenario, "robot") else load_scenario(scenario)
    if not sc.closed_loop:
        raise SoftPCCError(f"{sc.path}: duration: missing (needed for a closed-loop run)")
    robot = sc.robot()
    cfg = cfg or loop_config(sc)
    # forked before any thread starts, they import matplotlib on the other core
    # while this process sets up and runs the loop
    workers = figure_workers
    if workers is None and out_dir is not None and sc.outputs.figures:
        workers = figure_workers_mod.start(2)
    try:
        return _run(sc, robot, cfg, out_dir, fmus, progress, workers, t_start, refuse_saturation)
    finally:
        if workers is not None:
            workers.close()


def _run(sc, robot: Robot, cfg: LoopConfig, out_dir, fmus, progress: bool, workers,
         t_start: float, refuse_saturation: bool = False) -> CosimResult:
    """:func:`run_scenario`'s steps, timed."""
    clock = time.perf_counter
    c0 = clock()
    if cfg.plant_fmu is not None:  # an external plant: its interface before anything else
        check_plant_interface(robot, cfg)
        if out_dir is not None and sc.outputs.animation and not plant_has_states(robot, cfg):
            raise SoftPCCError(f"{sc.path}: [outputs] animation: the animation draws the robot "
                               f"from the plant's PCC states q.*, which {cfg.plant_fmu.name} "
                               f"does not give; set animation = false")
    pending = None if fmus else _fmus_in_background(robot, cfg.fmi_version, cfg.plant_model,
                                                       cfg.plant_sections)
    c1 = clock()
    try:
        # the loop's functions compile (gcc in threads) while the IK is solved
        compiled = _prebuild_loop(robot, cfg, online=sc.ik.online)
        c2 = clock()
        ref = _reference(sc, cfg)
        if refuse_saturation and not sc.ik.online and cfg.program is None:
            sat = feedforward_saturation(sc, ref, cfg)
            if sat is not None and sat["share"] > SATURATION_LIMIT:
                raise SoftPCCError(f"{sc.path}: [robot] {sat['label']}: {sat['message']}")
        c3 = clock()
        compiled()
        c4 = clock()
        fm = dict(fmus or pending())
        if cfg.plant_fmu is not None:
            fm["plant"] = cfg.plant_fmu
        c5 = clock()
    except BaseException:
        # a refused reference or Ctrl-C: the forked build must be ended, or
        # the process's exit waits for it forever
        if pending is not None:
            pending.cancel()
        raise
    res = simulate(robot, ref, cfg, fm, progress=progress)
    c6 = clock()
    # online: the IK ran inside the loop (its time is the split's "reference_online")
    res.summary["ik_online"] = bool(sc.ik.online)
    res.summary["ik_time_s"] = c3 - c2
    res.summary["ik_unreachable_points"] = int(len(ref.unreachable if sc.ik.online
                                                   else ref.ik.unreachable))
    res.summary["ik_solver"] = ref.solver if sc.ik.online else ref.ik.solver
    res.summary["scenario"] = sc.name
    # a played pressure program has no tip reference to track (the trajectory
    # only holds a target for the IK): its "tracking error" means nothing
    res.summary["pressure_program"] = cfg.program is not None
    if sc.ik.tip_angle is not None:
        res.summary["tip_angle"] = tip_angle_record(robot, sc.ik.tip_angle)
    res.summary.update(robot_summary(robot))
    # the FMUs build alongside the IK and the loop set-up: "build" is the wait left
    res.summary["process_split_s"] = {"startup": t_start, "build": (c1 - c0) + (c5 - c4),
                                      "ik": c3 - c2, "setup": (c2 - c1) + (c4 - c3),
                                      "loop": c6 - c5}
    res.summary["plant"] = cfg.plant or {"model": cfg.plant_model, "sections": cfg.plant_sections}
    _process_factor(res.summary)
    res.summary["warnings"] = saturation_warnings(res.summary)
    if out_dir is not None:
        write_outputs(res, Path(out_dir), robot, figures=sc.outputs.figures,
                      animation=sc.outputs.animation and sc.outputs.animation_frames,
                      workers=workers)
    return res


def _process_factor(summary: dict) -> None:
    """``process_realtime_factor``: simulated time over the process's age so far
    (interpreter start, imports, FMU builds or lookup, IK, set-up, loop and, once
    :func:`write_outputs` has run, the files) -- what a user waits for, beside the
    master's ``realtime_factor`` and the steps' ``loop_realtime_factor``."""
    age = progress_mod.process_elapsed()
    summary["process_realtime_factor"] = summary["sim_time_s"] / age if age > 0 else math.inf


def tip_angle_record(robot: Robot, target: float) -> dict:
    """``summary.json``'s ``tip_angle``: the IK's tip-angle task and how to read it from the states.

    A planar robot's tip angle is the sum of its segments' bending angles,
    ``theta_i = kx_i L0_i`` (``kx`` the curvature per rest length,
    :mod:`softpcc.model.names`): ``weights`` maps each state column of
    ``results.csv`` to its factor, so that the figures (which know no robot)
    draw the desired and the reached tip angle.
    """
    weights = {f"q.seg{i}.kx": float(seg.L0) for i, seg in enumerate(robot.segments, 1)}
    return {"target_rad": float(target), "weights": weights}


def saturation_warnings(summary: dict) -> list:
    """A line when the run's commands sat at the regulators' limits for more than :data:`SATURATION_LIMIT`."""
    share = summary.get("saturated_fraction", 0.0)
    if not share > SATURATION_LIMIT:
        return []
    return [f"{100 * share:.3g} % of the commanded pressures sat at the regulators' limits "
            f"(saturated_fraction, more than {100 * SATURATION_LIMIT:g} %): the controller asked "
            f"for more than the robot has; see 'softpcc check'"]


def robot_summary(robot: Robot) -> dict:
    """What ``summary.json`` keeps of the robot, enough for ``softpcc plot`` and ``animate``."""
    import dataclasses

    return {"planar": robot.planar, "pressure_range_pa": [robot.p_min, robot.p_max],
            "robot": dataclasses.asdict(robot)}


def _reference(sc, cfg: LoopConfig):
    """The scenario's IK reference (offline, or online), unreachable points an error."""
    if sc.ik.online:
        try:
            return scenario_online_reference(sc, cfg)
        except ValueError as exc:
            raise SoftPCCError(f"{sc.path}: [ik]: {exc}") from None
    ref = scenario_reference(sc, cfg)
    bad = ref.ik.unreachable
    if len(bad):
        raise SoftPCCError(
            f"{sc.path}: [trajectory]: {len(bad)} of {len(ref.t)} points are out of the "
            f"robot's reach (first at t = {ref.t[bad[0]]:.4g} s, IK residual up to "
            f"{float(ref.ik.err.max()):.3g} m)")
    return ref


def _prebuild_loop(robot: Robot, cfg: LoopConfig, online: bool):
    """Start compiling the loop step and the feedforward (gcc in parallel, in threads).

    Returns the call that waits for them (:func:`softpcc.native.prebuild`).
    """
    from softpcc.loop.control import FF_FLAGS, feedforward_map
    from softpcc.native import prebuild

    dyn = dyn_mod.dynamics(robot)
    waits = [prebuild([loop_step_function(robot, dyn)], wait=False)]
    if not online:  # its own flags (control.FF_FLAGS), compiled at the same time
        waits.append(prebuild([feedforward_map(robot, dyn, cfg.controller)], FF_FLAGS, wait=False))
    return lambda: [w() for w in waits]


def write_outputs(res: CosimResult, out: Path, robot: Robot, figures: bool = True,
                  animation: int = 0, workers=None) -> None:
    """``results.csv``, the figures (and an animation of ``animation`` frames), then ``summary.json``.

    The figures are drawn by ``workers`` (:mod:`softpcc.outputs.figure_workers`,
    started by :func:`run_scenario`; forked now when None) while this process writes
    ``results.csv``.  ``summary.json`` is written last so that its
    ``process_split_s["outputs"]`` and ``process_wall_time_s`` include the figures.
    """
    from softpcc.outputs.results import write_csv, write_json

    t0 = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    cols = {"t": res.t, **res.signals}
    units = {"t": "s", **res.units}
    if figures and len(res.t) > 1:
        with progress_mod.step("writing figures"):
            drawn = start_figures(res, out, robot, workers=workers)
            write_csv(out / "results.csv", cols, units)
            drawn()
    else:
        write_csv(out / "results.csv", cols, units)
    if animation and len(res.t) > 1:
        from softpcc.loop.replay import animate_run

        animate_run(out, frames=int(animation), res=res, robot=robot)
    split = res.summary.setdefault("process_split_s", {})
    split["outputs"] = time.perf_counter() - t0
    res.summary["process_wall_time_s"] = progress_mod.process_elapsed()
    res.summary["process_realtime_factor"] = (res.summary["sim_time_s"]
                                              / max(res.summary["process_wall_time_s"], 1e-9))
    write_json(out / "summary.json", res.summary)


def start_figures(res: CosimResult, out: Path, robot: Robot, fmt: str = "png", workers=None):
    """Start drawing a run's paper-style figures (Figs. 5-8); returns the call that waits.

    See :func:`softpcc.outputs.plots.start_run_figures`.
    """
    from softpcc.outputs import plots

    info = {**res.summary, "planar": robot.planar, "pressure_range_pa": [robot.p_min, robot.p_max]}
    return plots.start_run_figures({"t": res.t, **res.signals}, {"t": "s", **res.units}, info, out,
                                   fmt, workers)


def write_figures(res: CosimResult, out: Path, robot: Robot, fmt: str = "png") -> list:
    """The paper-style figures (Figs. 5-8) of a run (:func:`softpcc.outputs.plots.run_figures`)."""
    return start_figures(res, out, robot, fmt)()
