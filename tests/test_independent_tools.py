"""The FMUs in the independent tools of ``scripts/recheck_fmus.py`` (issue 25 item 2).

fmusim (CS, ME with CVODE, and the FMU state saved to a file by one process and restored
by another) and the FMU Compliance Checker are built from source, not installed by
``.ci/run`` (no Debian or PyPI package has them): this test runs where
``SOFTPCC_FMUSIM`` and ``SOFTPCC_FMUCHECK`` name their executables and is skipped
elsewhere.  BENCHMARKS.md, "FMUs re-checked with the independent tools (issue 25)", says
how they were built and holds the table for every FMU of ``softpcc build-fmus``.
"""

from __future__ import annotations

import json
import os
import sys

import pytest

from helpers import ROOT
from test_fmu_capabilities import e1_fmus  # noqa: F401 (the fixture)

sys.path.insert(0, str(ROOT / "scripts"))


@pytest.fixture(scope="module")
def tools():
    paths = os.environ.get("SOFTPCC_FMUSIM"), os.environ.get("SOFTPCC_FMUCHECK")
    if not all(p and os.access(p, os.X_OK) for p in paths):
        pytest.skip("set SOFTPCC_FMUSIM and SOFTPCC_FMUCHECK to the tools' executables")
    return paths


def test_every_e1_fmu_passes_the_independent_tools(e1_fmus, tools):
    """Every FMU of scenario E1's loop (plant, regulator, IMU, camera, the controller with
    its estimator), FMI 2 and 3: fmusim CS and ME, its state file round trip, the
    Compliance Checker (FMI 2), FMPy's validation and simulation, libcosim (FMI 2)."""
    import recheck_fmus

    fmus = [f for v in (2, 3) for f in e1_fmus[v].values()]
    rows = recheck_fmus.recheck(fmus, *tools)
    assert len(rows) == 10
    assert "FAIL" not in json.dumps(rows), recheck_fmus.markdown(rows)
    assert all(r["fmusim"]["state"] == "pass" for r in rows)      # and something moved
