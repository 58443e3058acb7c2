"""Actuator torque limits as rows of the filter's QP.

``lower <= tau_nom + B^-1 M (w - nu_nom) <= upper`` (eq. 28): the tick is the
QP with both sets of rows (against an independent solve), the nominal torque
passes only when it meets every row and limit, and in a closed loop with a
heavy known payload every commanded torque in ``log.npz`` is within the
50/15 N m limits while the run stays safe.
"""

import numpy as np
import pytest
from pydrake.solvers import ClarabelSolver, MathematicalProgram

from ptsf_drake.baxter.diagram import (
    MakeStudyDiagram,
    actuator_torque_limits,
    make_barriers,
    make_filter_schedule,
)
from ptsf_drake.baxter.metrics import summarize
from ptsf_drake.baxter.model import EFFORT_LIMITS_NM, MakeBaxterPlant
from ptsf_drake.baxter.outputs import write_run
from ptsf_drake.baxter.robustness import TORQUE_LIMIT_CASE, closest_approach_m
from ptsf_drake.baxter.scenario import Q_START, Scenario
from ptsf_drake.baxter.simulation import simulate
from ptsf_drake.robot_terms import ControlPoint, RobotTerms
from ptsf_drake.safety_filter import QP_SOLVED, SafetyFilter
from ptsf_drake.testing import FilterHarness

SCHEDULE = make_filter_schedule(Scenario())
TOOL = ControlPoint(frame="right_tool")
LIMITS = (-EFFORT_LIMITS_NM, EFFORT_LIMITS_NM)


@pytest.fixture(scope="module")
def plant():
    return MakeBaxterPlant()


def _rows():
    """The paper's sphere and table on the tool."""
    return make_barriers(Scenario())


def _check_is_the_qp(plant, rows_filter, t, q, v, tau_nom, tau, lo, hi):
    """tau is eqs. 25-28 with the limits: its nu meets every row and limit,
    and no feasible nu is closer to nu_nom (an independent solve by a fresh
    program and another solver, Clarabel)."""
    A, a, _, _ = rows_filter.CalcRows(t, q, v)
    terms = RobotTerms(plant).Update(q, v, kinematics=False)
    nu_nom = np.linalg.solve(terms.M, tau_nom - terms.bias)
    nu = nu_nom + np.linalg.solve(terms.M, tau - tau_nom)  # eq. 28 inverted
    assert np.all(A @ nu - a >= -1e-6 * (1 + np.abs(a)))
    assert np.all(tau >= lo) and np.all(tau <= hi)
    prog = MathematicalProgram()
    w = prog.NewContinuousVariables(7)
    prog.AddQuadraticCost(np.eye(7), -nu_nom, w)
    prog.AddLinearConstraint(A, a, np.full(a.size, np.inf), w)
    c = terms.M @ nu_nom - tau_nom
    prog.AddLinearConstraint(terms.M, lo + c, hi + c, w)  # tau within the limits
    result = ClarabelSolver().Solve(prog)
    assert result.is_success()
    best = result.GetSolution(w)
    cost = np.sum((nu - nu_nom) ** 2)
    assert cost <= np.sum((best - nu_nom) ** 2) * (1 + 1e-6) + 1e-9
    np.testing.assert_allclose(nu, best, atol=1e-3 * (1 + np.abs(best).max()))


def test_the_tick_is_the_qp_with_the_torque_rows(plant, rng):
    """Tool moving down at the table, gravity uncompensated: the limits bind."""
    lo, hi = -np.full(7, 20.0), np.full(7, 20.0)
    dut = SafetyFilter(
        plant=plant, barriers=_rows(), schedule=SCHEDULE, torque_limits=(lo, hi)
    )
    harness = FilterHarness(dut)
    binding = 0
    for k in range(5):
        q = np.asarray(Q_START) + 0.02 * rng.normal(size=7)
        J_z = RobotTerms(plant, [TOOL]).Update(q, q * 0, dynamics=False).points[0].J[2]
        v = -(0.1 + 0.1 * k) * J_z / (J_z @ J_z)
        tau_nom = 3.0 * rng.normal(size=7)
        values = harness.Tick(1.0, q, v, tau_nom)
        tau = harness.safe_torque(values)
        diag = harness.diagnostics(values)
        assert diag["qp_status"][0] == QP_SOLVED
        _check_is_the_qp(plant, dut, 1.0, q, v, tau_nom, tau, lo, hi)
        binding += int(diag["torque_limits_active"][0] > 0)
    assert binding >= 2


def test_the_nominal_torque_passes_only_within_the_limits(plant):
    """Far from the obstacles (every row met): tau_nom within the limits
    passes unchanged; beyond them it is replaced by the nearest acceleration
    whose torque is within them (an independent solve)."""
    lo, hi = LIMITS
    dut = SafetyFilter(
        plant=plant, barriers=_rows(), schedule=SCHEDULE, torque_limits=LIMITS
    )
    harness = FilterHarness(dut)
    q, v = np.asarray(Q_START), np.zeros(7)
    gravity = RobotTerms(plant).Update(q, v, kinematics=False).bias
    values = harness.Tick(0.5, q, v, gravity)
    assert np.array_equal(harness.safe_torque(values), gravity)
    assert harness.diagnostics(values)["delta_tau_norm"][0] == 0.0
    too_much = gravity + np.array([0, -30.0, 0, 0, 20.0, 0, 0])  # s1, w0 beyond
    assert np.any(too_much < lo) and np.any(too_much > hi)
    values = harness.Tick(0.5, q, v, too_much)
    tau = harness.safe_torque(values)
    assert np.linalg.norm(tau - too_much) > 1.0
    _check_is_the_qp(plant, dut, 0.5, q, v, too_much, tau, lo, hi)
    assert harness.diagnostics(values)["torque_limits_active"][0] >= 1


def test_the_study_gives_the_filter_the_models_effort_limits():
    study = MakeStudyDiagram(Scenario(torque_limits=True))
    lower, upper = study.safety_filter.torque_limits
    np.testing.assert_array_equal(upper, EFFORT_LIMITS_NM)
    np.testing.assert_array_equal(lower, -EFFORT_LIMITS_NM)
    np.testing.assert_array_equal(
        actuator_torque_limits(study.controller_plant)[1], upper
    )
    assert MakeStudyDiagram(Scenario()).safety_filter.torque_limits is None


@pytest.mark.slow
def test_heavy_payload_with_known_limits_is_safe_and_within_them(tmp_path):
    """Issue 11's case: a known 1.5-kg payload, the plant clamped at 50/15 N m
    and the filter knowing it. Without the limits in the filter the command
    exceeds them (the plant clamps it); with them every commanded torque in
    log.npz is within them, the run is safe, and the miss at T is reported."""
    scenario = Scenario(**TORQUE_LIMIT_CASE)
    log = simulate(scenario)
    summary = summarize(log)
    write_run(tmp_path / "run", log, summary)
    tau = np.load(tmp_path / "run" / "log.npz")["tau_safe"]
    assert np.all(np.abs(tau) <= EFFORT_LIMITS_NM)
    assert summary["max_torque_over_limit_nm"] == 0.0
    assert summary["torque_limit_ticks"] > 100  # the limits bind (s1 at 50)
    assert closest_approach_m(summary) >= -5e-4
    assert summary["qp_failures"] == 0
    # The miss at T is reported: the limits cost the goal (measured: 34 mm).
    assert summary["final_tool_error_m"] > 5e-3
    blind = summarize(simulate(scenario.replace(torque_limits=False)))
    assert blind["max_torque_over_limit_nm"] > 10.0  # 66.7 N m asked of s1
