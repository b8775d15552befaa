"""The onboard twin's exact QP solvers against its ProxSuite reference, QP by QP (`hopopt.codegen.qp_fuzz`, `runtime/hfa_qp_fuzz.cpp`).

10^5 seeded QPs (5 x 10^4 stance QPs `eq:stance_force_qp` on the friction
disk, 5 x 10^4 propeller QPs `eq:prop_residual_lsq`), 70 % plausible, 10 %
infeasible, 20 % degenerate (parallel, zero and equality rows, tangent lines,
g = 0, tiny curvature, vertices, fixed thrusts, optima exactly on a bound),
each solved by the default build's solvers (`hfa_disk_qp.hpp`,
`hfa_small_qp.hpp`) and by the HFA_SOLVER=proxsuite path (ProxSuite dense +
polish, + the disk finish with the polished active set as its hint): the
same outcome and points within 1e-9 (times max(1, |x|_inf)) on every case;
every branch of both exact solvers taken; the work within the documented
bounds. (The disk finish of the reference is the exact solver itself, so for
the stance QP this checks that ProxSuite's hint never changes the result;
the independent check of the disk optimum is Clarabel, tests/test_hfa_disk.py.)
"""

from __future__ import annotations

import pytest

from hopopt.codegen import OnboardHFAController
from hopopt.codegen.qp_fuzz import build_qp_harness, run_qp_harness

COUNT = 50_000  # per QP kind: 10^5 cases in all


@pytest.fixture(scope="module")
def qp_harness(params):
    """Compiled against the cached default build's exported folder (its config and solver headers)."""
    return build_qp_harness(OnboardHFAController(params).library_path.parent)


@pytest.fixture(scope="module")
def counts(qp_harness):
    return run_qp_harness(qp_harness, count=COUNT, seed=1)


def test_exact_solvers_equal_the_proxsuite_reference_on_1e5_cases(counts):
    for kind in ("stance", "propeller"):
        c = counts[kind]
        assert c["cases"] == COUNT
        assert c["mismatches"] == 0 and c["status_mismatches"] == 0, (kind, c)
        assert c["max_difference"] <= 1e-9, (kind, c["max_difference"])
        assert c["plausible"] == 0.7 * COUNT and c["infeasible_class"] == 0.1 * COUNT and c["degenerate_class"] == 0.2 * COUNT
        # Compared: every case both solved, but the few whose reference polish was rejected (ProxSuite's own point).
        assert c["compared"] + c["reference_polish_failed"] >= c["solved"] - c["reference_polish_failed"]
        assert c["reference_polish_failed"] <= COUNT // 1000, (kind, c["reference_polish_failed"])
        assert c["infeasible"] >= 0.1 * COUNT  # the infeasible class, and the degenerate cases that are
        assert c["not_convex"] == 0


def test_every_branch_of_both_exact_solvers_is_taken(counts):
    assert all(n > 100 for n in counts["disk_branches"].values()), counts["disk_branches"]
    assert all(n > 100 for n in counts["small_working_set_sizes"]), counts["small_working_set_sizes"]
    # The small solver's two stages: the walk from the (here mostly wrong) warm set, the enumeration after it.
    assert counts["small_stages"]["walk"] > 1000 and counts["small_stages"]["enumeration"] > 1000, counts["small_stages"]
    assert counts["stance"]["unverified"] > 0  # tangent lines: the least-objective fallback
    assert counts["stance"]["infeasible"] > 0 and counts["propeller"]["infeasible"] > 0


def test_work_stays_within_the_documented_bounds(counts):
    assert counts["disk_max_candidates"] <= counts["disk_candidate_bound"] == 36
    assert counts["disk_max_newton_iterations"] <= counts["disk_newton_bound"] == 128
    assert counts["small_max_candidates"] <= counts["small_candidate_bound"] == 8 + 65


def test_harness_counts_a_corrupted_point(qp_harness):
    c = run_qp_harness(qp_harness, count=2000, seed=3, corrupt=True)
    assert c["stance"]["mismatches"] > 0 and c["propeller"]["mismatches"] > 0


def test_harness_is_deterministic_by_seed(qp_harness):
    a, b = (run_qp_harness(qp_harness, count=1000, seed=7) for _ in range(2))
    a.pop("wall_s"), b.pop("wall_s")
    assert a == b


def test_bad_arguments_raise(qp_harness, tmp_path):
    with pytest.raises(ValueError, match="count"):
        run_qp_harness(qp_harness, count=0)
    with pytest.raises(ValueError, match="tolerance"):
        run_qp_harness(qp_harness, tolerance=-1.0)
    with pytest.raises(FileNotFoundError, match="not an exported onboard folder"):
        build_qp_harness(tmp_path)
    with pytest.raises(FileNotFoundError, match="not found"):
        run_qp_harness(tmp_path / "missing")
