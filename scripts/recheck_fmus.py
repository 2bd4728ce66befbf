"""Re-check FMUs with the independent tools: fmusim, the FMU Compliance Checker, FMPy, libcosim.

Usage::

    python scripts/recheck_fmus.py DIR_OR_FMU... --fmusim PATH --fmucheck PATH [--json OUT]

For every FMU (both FMI versions unless a tool has none):

* **fmusim** (the Modelica Association's reference simulator, C version): co-simulation
  and model exchange (CVODE) from the DefaultExperiment, with sinusoidal inputs on every
  input (an input file), exit status 0, every output finite; and the FMU state through
  files: a run to the middle saved with ``--final-fmu-state-file``, a second process
  restoring it with ``--initial-fmu-state-file`` and running on, whose first row's values must
  equal the straight run's character for character and the rest to 1e-9 of each
  column's largest magnitude (the deviation is reported; fmusim restarts its time grid at the restored time: mid + k h is not (n + k) h in
  the last bit, so a step's length may differ by one ulp, which the plant's implicit
  sub-steps carry on).  The C fmusim of the
  Reference-FMUs at c8d4e6d, with its fmi*FreeFMUstate call fixed (it passed the state
  instead of its address, a crash after saving the state with any FMU).
* **fmuCheck** (FMU Compliance Checker; FMI 1.0/2.0 only): exit status 0, 0 errors and 0
  warnings from the checker and the FMU, at its defaults or, where they fail, its model
  exchange at ``-h 1e-3`` (the reason for the defaults' failure is reported).
* **FMPy**: ``validate_fmu`` finds nothing; ``simulate_fmu`` co-simulation and model
  exchange, with the same inputs, finite.
* **libcosim** (libcosimpy; FMI 2 only: its FMI 3 loading is known to crash): the FMU as
  a local slave, stepped to the stop time at the DefaultExperiment's step.

Prints a Markdown table (the one in BENCHMARKS.md, "FMUs re-checked with the independent
tools") and writes the raw results as JSON.  A failure names the tool and its message.
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import tempfile
import xml.etree.ElementTree as ET
import zipfile
from pathlib import Path

import numpy as np

AMPLITUDE = {"Pa": 2e4, "m": 0.03, "rad/s": 0.5, "rad": 0.05}


def _describe(fmu: Path) -> dict:
    with zipfile.ZipFile(fmu) as z:
        md = ET.fromstring(z.read("modelDescription.xml"))
    de = md.find("DefaultExperiment")
    inputs = []
    for sv in md.find("ModelVariables"):
        if sv.get("causality") == "input":
            unit = sv.get("unit") or next((c.get("unit") for c in sv if c.get("unit")), "")
            start = sv.get("start") or next((c.get("start") for c in sv if c.get("start")), "0")
            start = {"true": "1", "false": "0"}.get(start, start)   # a Boolean's start
            inputs.append((sv.get("name"), unit or "", float(start)))
    return {"version": int(md.get("fmiVersion")[0]), "stop": float(de.get("stopTime")),
            "step": float(de.get("stepSize")), "inputs": inputs}


def _input_table(info: dict) -> np.ndarray:
    """Inputs on the communication grid: the start value plus a sinusoid (a rotation
    about z for tip.R)."""
    t = np.arange(0.0, info["stop"] + 0.5 * info["step"], info["step"])
    cols = {"time": t}
    a = 2.0 * t
    R = {"tip.R11": np.cos(a), "tip.R12": -np.sin(a), "tip.R21": np.sin(a), "tip.R22": np.cos(a)}
    for i, (name, unit, start) in enumerate(info["inputs"]):
        if name.startswith("tip.R"):
            cols[name] = R.get(name, np.full_like(t, start))
        elif name.endswith("visible"):                  # a Boolean flag: seen throughout
            cols[name] = np.ones(len(t), dtype=np.int64)  # written 1: fmusim refuses 1.0
        else:
            cols[name] = start + AMPLITUDE.get(unit, 0.1 * max(abs(start), 1.0)) * np.sin(
                3.0 * t + i)
    return np.rec.fromarrays(list(cols.values()), names=list(cols))


def _write_csv(table, path: Path) -> None:
    names = table.dtype.names
    with open(path, "w") as f:
        f.write(",".join(f'"{n}"' for n in names) + "\n")
        for row in table:
            f.write(",".join(repr(x.item()) for x in row) + "\n")  # ints as ints


def _run(cmd, cwd) -> tuple[int, str]:
    p = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=600)
    return p.returncode, (p.stdout + p.stderr).strip()


def _finite_csv(path: Path) -> bool:
    data = np.genfromtxt(path, delimiter=",", skip_header=1)
    return data.size > 0 and bool(np.isfinite(data).all())


def _fmusim(fmusim: str, fmu: Path, info: dict, work: Path) -> dict:
    inp = work / "in.csv"
    _write_csv(_input_table(info), inp)
    res = {}
    common = [fmusim, "--input-file", str(inp), "--output-interval", repr(info["step"])]
    for it in ("cs", "me"):
        out = work / f"{it}.csv"
        extra = ["--solver", "cvode"] if it == "me" else []
        rc, msg = _run([*common, "--interface-type", it, *extra, "--output-file", str(out),
                        str(fmu)], work)
        res[it] = "pass" if rc == 0 and _finite_csv(out) else f"FAIL ({rc}: {msg[-200:]})"
    # the FMU state through files, in two processes
    n = int(round(info["stop"] / info["step"]))
    mid = round((n // 2) * info["step"], 12)
    state = work / "state.bin"
    rc1, m1 = _run([*common, "--interface-type", "cs", "--stop-time", repr(mid),
                    "--final-fmu-state-file", str(state), "--output-file",
                    str(work / "a.csv"), str(fmu)], work)
    rc2, m2 = _run([*common, "--interface-type", "cs", "--start-time", repr(mid),
                    "--initial-fmu-state-file", str(state), "--output-file",
                    str(work / "b.csv"), str(fmu)], work)
    if rc1 or rc2:
        res["state"] = f"FAIL ({rc1}/{rc2}: {(m1 + m2)[-200:]})"
    else:
        full = (work / "cs.csv").read_text().splitlines()[1:]
        rest = (work / "b.csv").read_text().splitlines()[1:]
        times = [float(r.split(",")[0]) for r in full]
        tail = [r for r, t in zip(full, times) if t >= mid - 1e-12]
        # the first row's values (the restored state itself) to the character; later rows to
        # rounding: fmusim's restarted time grid mid + k h differs from k' h in the last bit
        a, b = (np.array([[float(x) for x in r.split(",")] for r in rows]) for rows in (tail, rest))
        moved = len({r.split(",", 1)[1] for r in tail}) > 1
        if a.shape != b.shape or tail[0].split(",")[1:] != rest[0].split(",")[1:] or \
                np.abs(a[:, 0] - b[:, 0]).max() > 1e-9:
            res["state"] = "FAIL (rows differ)"
        else:
            scale = np.maximum(np.abs(a[:, 1:]).max(axis=0), 1e-300)
            dev = float((np.abs(a[:, 1:] - b[:, 1:]) / scale).max())
            res["state_dev"] = dev
            res["state"] = ("FAIL (rows differ)" if dev > 1e-9 else
                            "pass" if moved else "pass (nothing moved)")
        res["state_rows"] = len(rest)
    return res


def _fmucheck_once(fmucheck: str, fmu: Path, work: Path, extra=()) -> tuple[bool, str]:
    log = work / "check.log"
    rc, msg = _run([fmucheck, *extra, "-l", "3", "-e", str(log), "-o", str(work / "check.csv"),
                    str(fmu)], work)
    text = log.read_text() if log.exists() else msg
    errs = re.findall(r"(\d+) warning\(s\) and error\(s\)|(\d+) Warning\(s\)|(\d+) Error\(s\)",
                      text)
    counts = [int(x) for g in errs for x in g if x]
    return rc == 0 and bool(counts) and sum(counts) == 0, f"{rc}: {text[-200:]}"


def _fmucheck(fmucheck: str, fmu: Path, work: Path) -> str:
    """The checker's defaults; where they fail, its model exchange at a 1 ms step (its
    explicit Euler's default step, the stop time / 500, can exceed a plant's stability
    limit) and its co-simulation at the defaults."""
    ok, msg = _fmucheck_once(fmucheck, fmu, work)
    if ok:
        return "pass"
    ok_me, msg_me = _fmucheck_once(fmucheck, fmu, work, ("-k", "me", "-h", "1e-3"))
    ok_cs, msg_cs = _fmucheck_once(fmucheck, fmu, work, ("-k", "cs"))
    if ok_me and ok_cs:
        first = re.search(r"FMU status:Error\] ([^\n]*)", msg) or re.search(r"\d+: (.*)", msg)
        return f"pass at ME -h 1e-3 (defaults: {first.group(1).strip()[:70] if first else msg[:70]})"
    return f"FAIL ({msg_me if not ok_me else msg_cs})"


def _fmpy(fmu: Path, info: dict) -> dict:
    from fmpy import simulate_fmu
    from fmpy.validation import validate_fmu

    problems = validate_fmu(str(fmu))
    res = {"validate": "pass" if not problems else f"FAIL ({problems[:2]})"}
    table = _input_table(info)
    for it, kind in (("cs", "CoSimulation"), ("me", "ModelExchange")):
        try:
            out = simulate_fmu(str(fmu), fmi_type=kind, input=table if info["inputs"] else None,
                               output_interval=info["step"], logger=lambda *a: None)
            ok = len(out) > 1 and all(np.isfinite(out[n]).all() for n in out.dtype.names)
            res[it] = "pass" if ok else "FAIL (not finite)"
        except Exception as exc:                               # noqa: BLE001 (reported)
            res[it] = f"FAIL ({exc})"
    return res


def _libcosim(fmu: Path, info: dict) -> str:
    if info["version"] != 2:
        return "n/a (FMI 3)"
    from libcosimpy.CosimExecution import CosimExecution
    from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
    from libcosimpy.CosimSlave import CosimLocalSlave

    log_output_level(CosimLogLevel.ERROR)
    ex = CosimExecution.from_step_size(int(round(info["step"] * 1e9)))
    ex.add_local_slave(CosimLocalSlave(fmu_path=str(fmu), instance_name="fmu"))
    n = int(round(info["stop"] / info["step"]))
    ok = all(ex.step() for _ in range(n))
    return "pass" if ok else "FAIL (step)"


def recheck(fmus: list[Path], fmusim: str, fmucheck: str) -> list[dict]:
    """Every tool on every FMU; one result dict per FMU."""
    rows = []
    for fmu in fmus:
        info = _describe(fmu)
        with tempfile.TemporaryDirectory(prefix="recheck_") as tmp:
            row = {"fmu": fmu.name, "fmi": info["version"]}
            row["fmusim"] = _fmusim(fmusim, fmu, info, Path(tmp))
            row["fmucheck"] = (_fmucheck(fmucheck, fmu, Path(tmp)) if info["version"] == 2
                               else "n/a (FMI 3)")
            row["fmpy"] = _fmpy(fmu, info)
            row["libcosim"] = _libcosim(fmu, info)
        rows.append(row)
        print(json.dumps(row), file=sys.stderr, flush=True)
    return rows


def markdown(rows: list[dict]) -> str:
    head = ("| FMU | FMI | fmusim CS | fmusim ME (CVODE) | fmusim state file (CS, 2 processes) "
            "| Compliance Checker | FMPy validate | FMPy CS / ME | libcosim |\n"
            "|---|---|---|---|---|---|---|---|---|")
    lines = [head]
    for r in rows:
        s, p = r["fmusim"], r["fmpy"]
        state = s["state"] + (f", {s['state_rows']} rows, {s['state_dev']:.0e}"
                              if "state_dev" in s else "")
        lines.append(f"| `{r['fmu']}` | {r['fmi']} | {s['cs']} | {s['me']} | {state} | "
                     f"{r['fmucheck']} | {p['validate']} | {p['cs']} / {p['me']} | "
                     f"{r['libcosim']} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("paths", nargs="+", type=Path)
    ap.add_argument("--fmusim", required=True)
    ap.add_argument("--fmucheck", required=True)
    ap.add_argument("--json", type=Path)
    a = ap.parse_args(argv)
    fmus = sorted(f for p in a.paths for f in ([p] if p.is_file() else p.glob("*.fmu")))
    rows = recheck(fmus, a.fmusim, a.fmucheck)
    if a.json:
        a.json.write_text(json.dumps(rows, indent=1))
    print(markdown(rows))
    flat = json.dumps(rows)
    return 1 if "FAIL" in flat else 0


if __name__ == "__main__":
    sys.exit(main())
