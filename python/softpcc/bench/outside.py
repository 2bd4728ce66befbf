"""Learning from trials run outside: every trial a ``results.csv`` on disk (issue 22's target).

Each trial plays the learning's ``program.csv`` open loop on a robot (the
scenario's plant, or with ``plant_fmu`` another tool's FMU: the PyElastica
rod of ``examples/elastica_robot``) through :func:`softpcc.loop.scenario_run.run_scenario`,
which writes the trial's ``results.csv``; the next step reads only that file and
the state folder (:func:`softpcc.design.learn.learn_step`), as on hardware.
Reported per trial: the RMS tip error after the lead-in and over the last
period of the reference, kept or rejected, the wall time of the trial.

Command line (from a checkout that has ``[plant] fmu``, issue 22.1)::

    python -m softpcc.bench.outside SCENARIO [--plant-fmu ROD.fmu] [--trials 10] --out DIR
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np

from softpcc.bench import machine


def run(scenario, out, plant_fmu=None, trials: int = 10, duration: float = 4.0,
        period: float = 2 * math.pi / 6, uncertainty=None, gain: float = 0.5,
        quiet: bool = True, harmonics: int = 0, secant: str = "scalar",
        feedback: bool = False, q_increment: bool = False) -> dict:
    """Start a learning, then ``trials`` times: play the program, log, take a step.

    ``scenario`` is the learning's (the controller's model, feedback off:
    the program is played open loop); ``period`` the reference's period [s]
    (E1: 2 pi / 6) for the last-period RMS.
    """
    from softpcc.design.learn import learn_step
    from softpcc.design.trials import PROGRAM_TAIL
    from softpcc.loop.scenario_run import run_scenario
    from softpcc.scenario import load_scenario

    out = Path(out)
    sc = load_scenario(scenario, overrides={"duration": float(duration), "controller.feedback": bool(feedback),
                                            "outputs.figures": False})
    learn_step(sc, out / "S00", uncertainty=uncertainty, gain=gain, harmonics=harmonics,
               secant=secant, q_increment=q_increment)
    rows = []
    for j in range(1, trials + 1):
        # the trial is logged to the program's end (PROGRAM_TAIL past the learnt part): the
        # camera's last frames of the learnt part arrive within it
        over = {"controller.program": str(out / f"S{j - 1:02d}" / "program.csv"),
                "duration": float(duration) + PROGRAM_TAIL}
        if plant_fmu is not None:
            over["plant.fmu"] = str(Path(plant_fmu).resolve())
        t0 = time.perf_counter()
        res = run_scenario(sc.with_overrides(over), out / f"T{j:02d}")
        wall = time.perf_counter() - t0
        step = learn_step(sc, out / f"S{j:02d}", record=out / f"T{j:02d}" / "results.csv",
                          state=out / f"S{j - 1:02d}")
        err = _learnt_error(sc, res, duration)
        last = res.t[:len(err)] >= duration - period - 1e-9
        row = {"trial": j, "rms_error_mm": step.trial["rms_error_m"] * 1e3,
               "last_period_rms_mm": float(np.sqrt(np.mean(err[last] ** 2))) * 1e3,
               "max_error_mm": step.trial["max_error_m"] * 1e3, "kept": step.trial["kept"],
               "gain": step.trial["gain"], "trial_wall_s": wall,
               "realtime_factor": res.summary.get("realtime_factor")}
        rows.append(row)
        if not quiet:
            print(json.dumps(row))
    best = min(rows, key=lambda r: r["rms_error_mm"])
    return {"scenario": str(scenario), "plant_fmu": str(plant_fmu) if plant_fmu else None,
            "gain": gain, "harmonics": harmonics, "q_increment": bool(q_increment), "secant": secant, "feedback": bool(feedback), "uncertainty": str(uncertainty) if uncertainty else None,
            "duration_s": duration, "trials": rows, "best_trial": best["trial"],
            "best_rms_error_mm": best["rms_error_mm"],
            "best_last_period_rms_mm": best["last_period_rms_mm"],
            "min_last_period_rms_mm": min(r["last_period_rms_mm"] for r in rows),
            "machine": machine()}


def _learnt_error(sc, res, duration) -> np.ndarray:
    """The trial's tip error against the learning's reference, over the learnt part [m]."""
    from softpcc.loop.config import loop_config
    from softpcc.loop.scenario_run import scenario_reference

    ref = scenario_reference(sc, loop_config(sc))
    K = len(np.flatnonzero(res.t <= duration + 1e-9))
    tip = np.stack([res["x"], res["y"], res["z"]], axis=1)[:K]
    return np.linalg.norm(tip - ref.p[:K], axis=1)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(prog="python -m softpcc.bench.outside", description=__doc__.split("\n")[0])
    ap.add_argument("scenario")
    ap.add_argument("--out", required=True)
    ap.add_argument("--plant-fmu", default=None)
    ap.add_argument("--trials", type=int, default=10)
    ap.add_argument("--duration", type=float, default=4.0)
    ap.add_argument("--uncertainty", default=None)
    ap.add_argument("--gain", type=float, default=0.5)
    ap.add_argument("--harmonics", type=int, default=0,
                    help="secant correction at the reference's harmonics up to this one (0: off)")
    ap.add_argument("--secant", choices=("scalar", "real"), default="scalar")
    ap.add_argument("--feedback", action="store_true",
                    help="the scenario's feedback on in the trials (default: open loop)")
    ap.add_argument("--q-increment", action="store_true",
                    help="Q-filter the update only (learn's --q-increment)")
    a = ap.parse_args(argv)
    r = run(a.scenario, a.out, a.plant_fmu, a.trials, a.duration, uncertainty=a.uncertainty,
            gain=a.gain, quiet=False, harmonics=a.harmonics,
            secant=a.secant, feedback=a.feedback, q_increment=a.q_increment)
    Path(a.out, "outside.json").write_text(json.dumps(r, indent=2))
    print(json.dumps({k: v for k, v in r.items() if k not in ("trials", "machine")}, indent=2))


if __name__ == "__main__":
    main()


def plot(results: list, labels: list, path) -> None:
    """The RMS tip error per trial (after the lead-in, and over the last period) of :func:`run` results."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from softpcc.outputs.results import save_figure

    fig, axs = plt.subplots(1, 2, figsize=(11, 3.9), sharey=True)
    for r, lab in zip(results, labels):
        j = [t["trial"] for t in r["trials"]]
        for ax, key in zip(axs, ("rms_error_mm", "last_period_rms_mm")):
            line, = ax.plot(j, [t[key] for t in r["trials"]], "o-", ms=4, label=lab)
            bad = [t for t in r["trials"] if not t["kept"]]
            if bad:
                ax.plot([t["trial"] for t in bad], [t[key] for t in bad], "x", color="tab:red",
                        ms=8, mew=2)
    for ax, what in zip(axs, ("after the lead-in", "over the last period (1.05 s)")):
        ax.axhline(0.5, color="k", ls="--", lw=0.8)
        ax.set_yscale("log")
        ax.yaxis.set_major_formatter(matplotlib.ticker.FuncFormatter(lambda v, _: f"{v:g}"))
        ax.yaxis.set_minor_formatter(matplotlib.ticker.FuncFormatter(lambda v, _: ""))
        ax.set_yticks([0.2, 0.5, 1, 2, 5, 10, 20])
        ax.set_xlabel("trial")
        ax.set_title(f"RMS tip error {what}", fontsize=10)
        ax.grid(True, which="both", lw=0.3)
        ax.set_xticks(range(1, max(len(r["trials"]) for r in results) + 1))
    axs[0].set_ylabel("RMS tip error [mm]")
    axs[0].legend(fontsize=8)
    axs[1].text(1.1, 0.53, "target 0.5 mm", fontsize=8)
    fig.suptitle("open-loop E1 (4 s) on the PyElastica rod FMU, learnt step by step from its "
                 "results.csv (x: trial rejected)", fontsize=10)
    fig.tight_layout()
    save_figure(fig, path)
