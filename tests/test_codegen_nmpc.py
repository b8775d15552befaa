"""The C twin of the NMPC real-time iteration (`hopopt.codegen.nmpc_export`) against the Python RTI it replicates.

The inputs are those of a closed-loop Python RTI run (indoor scenario, SRB
plant): >= 100 solver calls of both horizon layouts. The twin is expected to
return the Python RTI's primal solution, objective and status to the last
bit (it performs the same IEEE operations); the bar of issue 14 is 1e-6 on
the commanded first-interval inputs and on the full primal solution. The
library is built on first use (a few minutes) and cached per user
(`hopopt.codegen.onboard.default_cache_dir()/nmpc_rti`).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from hopopt.codegen.nmpc_export import (
    STATUS_MESSAGES,
    OnboardNMPC,
    OnboardNMPCController,
    RTIRecords,
    compare_rti,
    compare_rti_solves,
    record_rti_inputs,
    render_sources,
)
from hopopt.mpc.nmpc import NMPC, NMPCController
from hopopt.mpc.problem import SolverStatus
from hopopt.mpc.settings import load_settings, with_overrides
from hopopt.sim import simulate

BAR = 1e-6  # issue 14: the twin matches the Python RTI to 1e-6


def _settings(**overrides):
    return with_overrides(load_settings(), {"loop.solve_deadline_ms": math.inf, **overrides})


@pytest.fixture(scope="module")
def controller(params):
    return NMPCController(params, _settings(), mode="rti")


@pytest.fixture(scope="module")
def records(params, controller):
    """Solver inputs of a 2 s closed-loop Python RTI run of the indoor scenario (SRB plant)."""
    return record_rti_inputs(params, "indoor", duration=2.0, controller=controller)


@pytest.fixture(scope="module")
def onboard(controller):
    return OnboardNMPC(nmpc=controller.nmpc)


def test_recording_covers_both_layouts(records):
    assert len(records) >= 100
    counts = np.bincount(records.phase, minlength=2)
    assert counts[0] >= 50 and counts[1] >= 10, counts  # flight and stance solves
    assert not records.meta["fell"]
    # The warm starts differ from solve to solve (a real closed loop, not one input repeated).
    assert len({r.tobytes() for r in records.x0}) == len(records)


def test_twin_returns_the_python_rti_solution_bit_for_bit(records, onboard):
    comparison = compare_rti(records, onboard)
    assert comparison.n == len(records)
    assert comparison.err_u0 <= BAR and comparison.err_w <= BAR  # the bar ...
    # ... and the stronger claim: the same IEEE operations, so the same bits.
    assert comparison.n_bitwise == comparison.n, np.flatnonzero(comparison.errors_w)
    assert comparison.err_f == 0.0
    assert comparison.statuses_equal


def test_whole_solves_give_the_same_plans(records, onboard, controller):
    # The solve() mirror: preparation, status rules, first-step check and plan as NMPC.solve.
    subset = RTIRecords(phase=records.phase[::4], t=records.t[::4], x0=records.x0[::4], p=records.p[::4],
                        lbx=records.lbx[::4], ubx=records.ubx[::4], problems=records.problems[::4])  # fmt: skip
    result = compare_rti_solves(subset, onboard, controller.nmpc)
    assert result["statuses_equal"] and result["objectives_equal"]
    assert result["err_u0"] == 0.0 and result["err_plan"] == 0.0


def test_a_different_qp_setting_is_detected(records, onboard, controller, params):
    """The comparison can fail: the same library with PIQP stopped after 6 iterations (it needs ~15) is off by more than the bar."""
    loose = OnboardNMPC(params, _settings(**{"nmpc.rti.qp_max_iter": 6}))
    assert loose.library == onboard.library  # runtime options are not in the generated code
    subset = RTIRecords(phase=records.phase[::5], t=records.t[::5], x0=records.x0[::5], p=records.p[::5],
                        lbx=records.lbx[::5], ubx=records.ubx[::5])  # fmt: skip
    comparison = compare_rti(subset, loose, controller.nmpc)
    assert comparison.err_w > BAR
    # A perturbed parameter vector changes the result too: equality is not an artefact of unused inputs.
    i = int(np.flatnonzero(records.phase == 1)[0])
    p = records.p[i].copy()
    p[0] += 1e-6  # x_init: the measured CoM x
    a = onboard.step(1, records.x0[i], records.p[i], records.lbx[i], records.ubx[i])
    b = onboard.step(1, records.x0[i], p, records.lbx[i], records.ubx[i])
    assert np.max(np.abs(a.w - b.w)) > 0


def test_two_sqp_steps_match_too(params, records):
    """nmpc.rti.iterations = 2: the multipliers of the first QP enter the second step's convergence check."""
    nmpc = NMPC(params, _settings(**{"nmpc.rti.iterations": 2}), mode="rti")
    twin = OnboardNMPC(nmpc=nmpc)
    idx = np.r_[np.flatnonzero(records.phase == 0)[:6], np.flatnonzero(records.phase == 1)[:6]]
    subset = RTIRecords(phase=records.phase[idx], t=records.t[idx], x0=[records.x0[i] for i in idx],
                        p=[records.p[i] for i in idx], lbx=[records.lbx[i] for i in idx], ubx=[records.ubx[i] for i in idx])  # fmt: skip
    comparison = compare_rti(subset, twin)
    assert comparison.n_bitwise == comparison.n and comparison.statuses_equal
    step = twin.step(int(subset.phase[0]), subset.x0[0], subset.p[0], subset.lbx[0], subset.ubx[0])
    assert step.iterations == 2


def test_a_non_finite_input_gives_sqpmethods_status(records, onboard, controller):
    """A NaN in the warm start: sqpmethod stops with Non_Regular_Sensitivities at x0; so does the twin; solve() -> ERROR."""
    nlp = controller.nmpc.layout(1)
    i = int(np.flatnonzero(records.phase == 1)[0])
    x0 = records.x0[i].copy()
    x0[nlp.x_index[3, 2]] = np.nan
    sol = nlp.solver(x0=x0, p=records.p[i], lbx=records.lbx[i], ubx=records.ubx[i], lbg=nlp.lbg, ubg=nlp.ubg)
    python_status = nlp.solver.stats()["return_status"]
    step = onboard.step(1, x0, records.p[i], records.lbx[i], records.ubx[i])
    assert step.message == python_status == STATUS_MESSAGES[-1]
    np.testing.assert_array_equal(step.w, np.array(sol["x"]).ravel())
    assert controller.nmpc._status({"return_status": step.message}, np.nan_to_num(step.w)) == SolverStatus.ERROR


def test_closed_loop_runs_are_identical(params):
    """The twin in the loop: every logged signal but the wall-clock ones equals the Python RTI run's."""
    duration = 1.0
    python = simulate(params, "indoor", NMPCController(params, _settings(), mode="rti"), duration=duration, progress=False)
    twin = simulate(params, "indoor", OnboardNMPCController(params, _settings()), duration=duration, progress=False)
    a, b = python.log, twin.log
    names = a.reproducible_names
    assert names == b.reproducible_names and len(a) == len(b)
    differ = [name for name in names if not np.array_equal(a[name], b[name], equal_nan=True)]
    assert not differ, differ
    assert int(np.sum(b["diag_solved_this_tick"] > 0)) >= 90


def test_records_round_trip(tmp_path, records):
    path = records.save(tmp_path / "rti_inputs.npz")
    loaded = RTIRecords.load(path)
    assert len(loaded) == len(records) and np.array_equal(loaded.phase, records.phase)
    for key in ("x0", "p", "lbx", "ubx"):
        assert all(np.array_equal(a, b) for a, b in zip(getattr(loaded, key), getattr(records, key)))
    for phase in (0, 1):
        assert np.array_equal(loaded.lbg[phase], records.lbg[phase]) and np.array_equal(loaded.ubg[phase], records.ubg[phase])
    assert loaded.meta["scenario"] == "indoor" and loaded.problems == []


def test_only_the_piqp_rti_is_replicated(params, onboard):
    with pytest.raises(ValueError, match="piqp"):
        render_sources(NMPC(params, _settings(**{"nmpc.rti.qpsol": "qrqp"}), mode="rti"))
    with pytest.raises(ValueError, match="rti"):
        OnboardNMPC(nmpc=NMPC(params, _settings(), mode="full"))
    with pytest.raises(ValueError, match="entries"):
        onboard.step(0, np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3))
    with pytest.raises(ValueError, match="phase"):
        onboard.step(2, np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3))
