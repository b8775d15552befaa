"""Soak, full length: 10 simulated minutes on the SRB plant with the onboard twin, 1 minute on the multibody plant.

The same as `python benchmarks/soak.py` (whose numbers are in the README);
both fit in CI (about 30 s and 15 s on an idle 2-core machine). Criteria (`check`): no fall, the per-hop apex height and
period of the last minute within one pooled standard deviation of the first (after 3 s of settling)
(no drift beyond their scatter), resident memory after the first minute
growing no more than the log rows kept plus 20 MB, loop-closure residual of
the multibody plant below 1e-6 m.
"""

from __future__ import annotations

import runpy
from pathlib import Path

import pytest

SOAK = Path(__file__).resolve().parents[1] / "benchmarks" / "soak.py"


@pytest.fixture(scope="module")
def soak():
    return runpy.run_path(str(SOAK))


@pytest.mark.slow
@pytest.mark.parametrize("plant, minutes", [("srb", 10.0), ("multibody", 1.0)])
def test_soak_hops_in_place_without_drift_or_leak(soak, plant, minutes):
    result = soak["soak"](plant, minutes)
    assert soak["check"](result) == [], result
    assert result["simulated_s"] == pytest.approx(60 * minutes)
    assert result["hops"] > 40 * minutes  # hopping, not standing: about 1.9 hops per second
    assert result["apex_m"]["first_minute"]["n"] > 10 and result["apex_m"]["last_minute"]["n"] > 10
    if plant == "multibody":
        assert 0 <= result["closure_residual_max_m"] < 1e-6


def test_soak_criteria_fail_on_a_fall_a_drift_and_a_leak(soak):
    base = {"fell": False, "fall_time_s": None, "rss_growth_beyond_log_mb": 1.0,
            "apex_m": {"drift_sd": 0.2}, "period_s": {"drift_sd": -0.3}}
    assert soak["check"](base) == []
    assert soak["check"]({**base, "fell": True, "fall_time_s": 3.0}) == ["fell at 3.00 s"]
    assert "apex_m drift" in soak["check"]({**base, "apex_m": {"drift_sd": 1.4}})[0]
    assert "memory grew" in soak["check"]({**base, "rss_growth_beyond_log_mb": 25.0})[0]
    assert "closure" in soak["check"]({**base, "closure_residual_max_m": 1e-5})[0]
