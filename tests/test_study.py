"""Parameter studies on a Dask LocalCluster (softpcc.design.study)."""
import csv
import json
from helpers import ROOT



def _study(tmp_path):
    f = tmp_path / "tiny.toml"
    f.write_text(f'''
name = "tiny"
scenario = "{(ROOT / "scenarios" / "e1_circle.toml").as_posix()}"
[base]
duration = 0.3
[grid]
"regulator.delay" = [0.08, 0.12, -1.0]
"plant_scale.mass" = [1.0]
''')
    return f


def test_study_parsing_grid_and_monte_carlo(tmp_path):
    from softpcc.design.study import study_from_dict

    st = study_from_dict({"scenario": "x.toml", "grid": {"a.b": [1, 2], "c": [3, 4, 5]},
                          "monte_carlo": {"samples": 3, "seed": 4,
                                          "parameters": {"d": {"dist": "uniform", "low": 0, "high": 1}}}},
                         tmp_path)
    assert len(st.runs) == 18 and st.parameters == ["a.b", "c", "d"]
    again = study_from_dict({"scenario": "x.toml", "grid": {"a.b": [1, 2], "c": [3, 4, 5]},
                             "monte_carlo": {"samples": 3, "seed": 4,
                                             "parameters": {"d": {"dist": "uniform", "low": 0, "high": 1}}}},
                            tmp_path)
    assert [r["d"] for r in st.runs] == [r["d"] for r in again.runs]  # seeded


def test_tiny_study_on_local_cluster_records_failure_and_resumes(tmp_path):
    from softpcc.design.study import run_study

    import pytest

    from softpcc.errors import SoftPCCError

    f = _study(tmp_path)
    out = tmp_path / "out"
    # a scenario value out of range stops the study before any run
    with pytest.raises(SoftPCCError, match=r"tiny.toml: \[grid\]: run 2: .*delay = -1.0: must be in"):
        run_study(f, out, workers=2)
    assert not out.exists()
    # 2 x 2 grid runs; a plant-only mass of -1 kg passes the scenario checks and fails
    # in the plant FMU: those 2 runs are recorded with their error
    f.write_text(f.read_text().replace("[0.08, 0.12, -1.0]", "[0.08, 0.12]")
                 + '"plant.seg1.mass" = [0.0173, -1.0]\n')
    res = run_study(f, out, workers=2)
    assert res.summary["runs"] == 4 and res.summary["executed"] == 4
    rows = list(csv.DictReader(open(out / "results.csv")))
    assert len(rows) == 4
    bad = [r for r in rows if r["plant.seg1.mass"] == "-1.0"]
    assert len(bad) == 2 and all("seg1.mass" in r["error"] for r in bad)
    assert res.summary["failed"] == 2 and "seg1.mass" in res.summary["first_error"]
    good = [r for r in rows if not r["error"]]
    assert len(good) == 2 and all(float(r["rms_error_m"]) > 0 for r in good)
    assert (out / "error_vs_regulator_delay.png").is_file()
    # add one delay; resume: only its runs are executed, the finished ones are not redone
    stamps = {p.name: p.stat().st_mtime_ns for p in (out / "runs").glob("*.json")}
    f.write_text(f.read_text().replace("[0.08, 0.12]", "[0.08, 0.12, 0.1]"))
    res2 = run_study(f, out, scheduler="serial")
    assert res2.summary["runs"] == 6 and res2.summary["executed"] == 2 and res2.summary["resumed"] == 4
    for name, ns in stamps.items():
        assert (out / "runs" / name).stat().st_mtime_ns == ns
    assert len(list(csv.DictReader(open(out / "results.csv")))) == 6


def test_sweep_cli(tmp_path):
    from softpcc.cli import main

    f = _study(tmp_path)
    f.write_text(f.read_text().replace("[0.08, 0.12, -1.0]", "[0.12]"))
    assert main(["sweep", str(f), "--out", str(tmp_path / "o"), "--scheduler", "serial", "--quiet"]) == 0
    assert (tmp_path / "o" / "results.csv").is_file()
    assert json.loads((tmp_path / "o" / "study.json").read_text())["runs"] == 1


def test_study_declared_on_the_command_line(tmp_path, capsys):
    """``softpcc sweep --scenario ... --grid ... --sample ...``: the runs the flags ask for."""
    from softpcc import cli

    out = tmp_path / "cli"
    rc = cli.main(["sweep", "--scenario", str(ROOT / "scenarios" / "e1_circle.toml"),
                   "--grid", "regulator.delay=0.08,0.12", "--sample", "plant_scale.mass=normal:1:0.05",
                   "--samples", "2", "--seed", "3", "--set", "duration=0.3",
                   "--scheduler", "serial", "--quiet", "--out", str(out)])
    assert rc == 0, capsys.readouterr().err
    rows = list(csv.DictReader((out / "results.csv").open()))
    assert [float(r["regulator.delay"]) for r in rows] == [0.08, 0.08, 0.12, 0.12]
    masses = [float(r["plant_scale.mass"]) for r in rows]
    assert len(set(masses)) == 4 and all(0.8 < m < 1.2 for m in masses)
    assert all(r["error"] == "" and float(r["sim_time_s"]) == 0.3 for r in rows)
    # bad flags: one line, exit 2, nothing written
    for bad in (["--grid", "regulator.delay"], ["--sample", "plant_scale.mass=gauss:1:2"]):
        rc = cli.main(["sweep", "--scenario", str(ROOT / "scenarios" / "e1_circle.toml"), *bad,
                       "--out", str(tmp_path / "bad")])
        err = capsys.readouterr().err
        assert rc == 2 and err.count("\n") == 1 and bad[1] in err
        assert not (tmp_path / "bad").exists()
    rc = cli.main(["sweep", "--grid", "a=1", "--out", str(tmp_path / "bad")])
    assert rc == 2 and "needs a scenario" in capsys.readouterr().err
