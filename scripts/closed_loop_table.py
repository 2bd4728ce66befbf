"""Regenerate README's closed-loop table: each scenario on its own model and on a robot that is not.

Usage (from the repository root)::

    python scripts/closed_loop_table.py [--out out/closed_loop_table] [SCENARIO ...]

For every closed-loop scenario it runs two co-simulations with
:func:`softpcc.loop.scenario_run.run_scenario` and prints a Markdown table of the
RMS / max tip error after the lead-in:

* **model = robot**: the scenario as it is (the PCC plant of ``[robot]``,
  the nominal regulators, the default sensor noise);
* **robot ≠ model**: the same controller, IK and estimator against the
  overrides :data:`ROBOT_NE_MODEL` -- the sections plant (5 per segment),
  a seeded uniform ±20 % draw of every segment's mass, elongation and
  bending stiffness, damping, bellow area and offset, and regulators 20 ms
  slower than the controller assumes (same sensor noise).

The same overrides on the command line::

    softpcc run SCENARIO --out DIR --set plant.model='"sections"' --set plant.sections=5 \\
        --set plant.uncertainty.all=0.2 --set plant.uncertainty.length=0 \\
        --set plant.uncertainty.delay=0 --set plant.uncertainty.lag=0 \\
        --set plant.uncertainty.gain=0 --set plant.uncertainty.seed=1 \\
        --set plant.regulator.delay_offset=0.02

Each run's summary is written to ``OUT/<scenario>_{matched,mismatched}.json``
and the table to ``OUT/table.md``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from softpcc.scenario.plant import ROBOT_NE_MODEL

ROOT = Path(__file__).resolve().parents[1]

SCENARIOS = ("e1_circle", "e1_circle_paper_controller", "e2_flower", "e3_spiral_hanging",
             "e3_spiral_hanging_closed_loop", "e4_saddle_hanging",
             "e4_saddle_hanging_closed_loop", "s3_circle_4seg_tip30_closed_loop")

"""The "robot ≠ model" overrides (scenario keys, as ``--set`` takes them)."""


def run_pair(path: Path, out: Path) -> dict:
    """Both runs of one scenario; their summaries."""
    from softpcc.loop.scenario_run import run_scenario
    from softpcc.scenario import load_scenario

    rows = {}
    for label, over in (("matched", {}), ("mismatched", ROBOT_NE_MODEL)):
        sc = load_scenario(path, overrides={**over, "outputs.figures": False})
        t0 = time.perf_counter()
        s = run_scenario(sc).summary
        s["process_wall_s"] = time.perf_counter() - t0
        (out / f"{path.stem}_{label}.json").write_text(json.dumps(s, indent=2, default=str))
        rows[label] = s
        print(f"{path.stem} {label}: rms {1e3 * s['rms_error_m']:.3g} mm, failed {s['failed']}",
              file=sys.stderr)
    return rows


def _cell(s: dict) -> str:
    if s.get("failed"):
        return f"failed ({s['failed'][:60]})"
    return f"{1e3 * s['rms_error_m']:.3g} / {1e3 * s['max_error_m']:.3g} mm"


def table(results: dict) -> str:
    """The Markdown table of ``{scenario: {"matched": summary, "mismatched": summary}}``."""
    lines = ["| scenario | model = robot: RMS / max | robot ≠ model: RMS / max |", "|---|---|---|"]
    for name, r in results.items():
        lines.append(f"| `{name}.toml` | {_cell(r['matched'])} | {_cell(r['mismatched'])} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenarios", nargs="*", default=[str(ROOT / "scenarios" / f"{s}.toml") for s in SCENARIOS])
    ap.add_argument("--out", default="out/closed_loop_table")
    a = ap.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    results = {Path(f).stem: run_pair(Path(f), out) for f in a.scenarios}
    md = table(results)
    (out / "table.md").write_text(md)
    print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
