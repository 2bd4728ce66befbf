"""The PCC and sections plants against PyElastica (softpcc.bench.elastica), slow.

PyElastica is an independent Cosserat-rod simulator; the rod has the
segment's length, mass per length and small-strain stiffness (REFERENCE
§10).  Its answers are Richardson-extrapolated over 20 and 40 elements.
"""

from __future__ import annotations

import pytest

pytest.importorskip("elastica")

from softpcc.bench import elastica as el  # noqa: E402

pytestmark = pytest.mark.slow


def test_end_moment_pcc_exact():
    """A pure end moment bends the rod to constant curvature: PCC and every number of
    sections agree with PyElastica to 0.1 % of L0 (measured 0.01 %)."""
    c = el.compare("end_moment", sections=(1, 2))
    for n, m in c["model"].items():
        assert m["error"] < 1e-3, (n, m)


@pytest.mark.parametrize("case", ["cantilever", "tip_load"])
def test_static_tip_within_2_percent_at_10_sections(case):
    """Non-uniform bending (own weight, tip load): the sections plant at n = 10 is within
    2 % of L0 of PyElastica (measured 0.22 %, 0.69 %), the PCC plant is not as close
    (measured 10.4 %, 6.2 %)."""
    c = el.compare(case, sections=(1, 10))
    assert c["model"][10]["error"] < 0.02, c
    assert c["model"][1]["error"] > 2 * c["model"][10]["error"], c


def test_first_frequency():
    """First natural frequency of the hanging segment: n = 10 within 2 % (measured 0.5 %),
    PCC 20 % too high (a one-mode Ritz approximation overestimates it)."""
    c = el.compare("frequency", sections=(1, 10))
    assert c["model"][10]["error"] < 0.02, c
    assert c["model"][1]["value"] > c["elastica"]["extrapolated"], c
