"""`studies/robustness.py`: its reduced version on two Dask workers, and the survival-area geometry it reports."""

from __future__ import annotations

import json
import math
import runpy
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

STUDY = Path(__file__).resolve().parents[1] / "studies" / "robustness.py"


@pytest.fixture(scope="module")
def study():
    return runpy.run_path(str(STUDY))  # the module's functions, without running main


def test_polar_cells_tile_the_disc_and_rectangular_cells_the_box(study):
    cell_areas = study["cell_areas"]
    directions = np.arange(0.0, 360.0, 45.0)
    magnitudes = np.linspace(0.0, 400.0, 9)
    polar = cell_areas(directions, magnitudes, polar=True)
    # Edges half-way between levels: the outer edge is 425 N, the inner one clipped at 0 N.
    assert polar.sum() == pytest.approx(math.pi * 425.0**2, rel=1e-12)
    assert np.allclose(polar[:, 0], math.pi * 25.0**2 / 8)  # the 0 N level: a small disc shared by the directions
    box = cell_areas([0.2, 0.5, 0.8], [0.01, 0.08], polar=False)
    assert box.sum() == pytest.approx((0.95 - 0.05) * (0.115 - (-0.025)), rel=1e-12)


def test_region_of_a_hand_built_map(study):
    """Survival 1 at the low mass, 0 at the high one, a half at the middle: the region is the cells with p >= 0.5."""
    rows = []
    for mass, alive in ((3.0, (1, 1)), (3.75, (1, 0)), (4.5, (0, 0))):
        for inertia in (0.03, 0.06):
            for seed, ok in enumerate(alive):
                rows.append({"controller": "hfa", "status": "ok" if ok else "fell", "seed": seed,
                             "plant.robot.mass": mass, "plant.robot.inertia_diag[0:2]": inertia})  # fmt: skip
    (region,) = study["region_table"](rows, "plant.robot.mass", "plant.robot.inertia_diag[0:2]", None)
    # Mass cells [2.625, 3.375], [3.375, 4.125] inside, [4.125, 4.875] not; inertia cells 0.03 wide each.
    assert region["area"] == pytest.approx(1.5 * 0.06, rel=1e-12)
    assert region["map_area"] == pytest.approx(2.25 * 0.06, rel=1e-12)
    assert region["mean_survival"] == pytest.approx(0.5)
    assert region["runs"] == 12 and region["cells"] == 6


@pytest.mark.slow
def test_reduced_study_on_two_workers(tmp_path):
    argv = ["robustness.py", "--out", str(tmp_path), "--reduced", "--controllers", "hfa,mpc", "--workers", "2", "--no-progress"]
    old = sys.argv
    sys.argv = argv
    try:
        with pytest.raises(SystemExit) as done:
            runpy.run_path(str(STUDY), run_name="__main__")
        assert done.value.code == 0
    finally:
        sys.argv = old
    report = (tmp_path / "report.md").read_text()
    results = json.loads((tmp_path / "report.json").read_text())
    assert set(results) == {"push_map", "model_error", "friction_lag"}
    for part, result in results.items():
        rows = pq.read_table(tmp_path / part / "results.parquet").to_pylist()
        assert result["outcome"]["total"] == len(rows) == result["outcome"]["computed"] + result["outcome"]["reused"]
        assert {r["status"] for r in rows} <= {"ok", "fell"}
        for region in result["regions"]:
            mine = [r for r in rows if r["controller"] == region["controller"]
                    and (region["facet"] is None or region["facet"] == f"push.phase = {r['push.phase']}")]  # fmt: skip
            # A region's mean survival is the survivors' share of its runs (one seed: one run per cell).
            assert region["runs"] == len(mine)
            assert region["mean_survival"] == pytest.approx(np.mean([r["status"] == "ok" for r in mine]))
            assert (region["share"] == 1.0) == all(r["status"] == "ok" for r in mine)
        assert (tmp_path / part / "sweep.md").is_file()
    # Hopping in place without a push for 1.2 s, both controllers stay up.
    rows = pq.read_table(tmp_path / "push_map" / "results.parquet").to_pylist()
    unpushed = [r for r in rows if r["push.magnitude_N"] == 0.0]
    assert unpushed and all(r["status"] == "ok" for r in unpushed)
    # The polar push map covers the disc of the magnitudes' cells: 0 and 300 N -> edges 0, 150, 450 N.
    push_regions = results["push_map"]["regions"]
    assert all(r["map_area"] == pytest.approx(math.pi * 450.0**2) for r in push_regions)
    assert report.count("| push_map |") == len(push_regions) and "map_push_direction_deg__push_magnitude_N.png" in report
