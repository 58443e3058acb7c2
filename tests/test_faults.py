"""A defined answer when the QP fails: the feasible point of eq. 29.

Faults injected: a solver that reports infeasible / solver error / iteration
limit, one that reports success with a NaN solution, a barrier that turns NaN
(non-finite QP data), and a genuinely infeasible QP where the control point's
Jacobian has lost rank (Assumption 1 violated). Each test checks what the
filter then commands, what its diagnostics say, and, in closed loop, what
summary.json reports.
"""

import json
from types import SimpleNamespace

import numpy as np
import pytest
from pydrake.solvers import SolutionResult
from pydrake.systems.analysis import Simulator

from ptsf_drake.barriers import (
    PlaneBarrier,
    PointBarrier,
    SphereBarrier,
    joint_limit_barriers,
)
from ptsf_drake.baxter.metrics import obstacle_distance, summarize
from ptsf_drake.baxter.model import MakeBaxterPlant
from ptsf_drake.baxter.outputs import save_run
from ptsf_drake.baxter.scenario import Scenario
from ptsf_drake.baxter.simulation import simulate
from ptsf_drake.engine.levels import sigma_min as _sigma_min
from ptsf_drake.robot_terms import ControlPoint, RobotTerms
from ptsf_drake.safety_filter import (
    QP_FAILED_FEASIBLE_FALLBACK,
    QP_FAILED_UNCERTIFIED_FALLBACK,
    QP_SOLVED,
    SafetyFilter,
)
from ptsf_drake.schedules import PrescribedTimeSchedule
from ptsf_drake.testing import CorruptedBarrier, FailingSolver, FilterHarness

SCHEDULE = PrescribedTimeSchedule(T=6.0, c=1.2, mu2_max=6.25, blend=2.5)


@pytest.fixture(scope="module")
def plant():
    return MakeBaxterPlant()


def _paper_barriers():
    return [
        PointBarrier(
            barrier=SphereBarrier(center_m=[0.70, -0.42, 0.23], radius_m=0.15),
            point=ControlPoint(frame="right_tool"),
            name="sphere",
        ),
        PointBarrier(
            barrier=PlaneBarrier(offset_m=-0.05),
            point=ControlPoint(frame="right_tool"),
            name="table",
        ),
    ]


def _start_moving_down(plant):
    """q = A, the tool moving down at 0.05 m/s (h = 0.05 m: condition 13 holds)."""
    q = np.asarray(Scenario().q_start)
    terms = RobotTerms(plant, [ControlPoint(frame="right_tool")]).Update(
        q, np.zeros(7), dynamics=False
    )
    J_z = terms.points[0].J[2]
    return q, -0.05 * J_z / (J_z @ J_z)


def _tick(plant, barriers, q, v, tau_nom, solver=None):
    """Initializes the filter (one tick at t = 0); returns (dut, tau, diag)."""
    dut = SafetyFilter(plant=plant, barriers=barriers, schedule=SCHEDULE, solver=solver)
    context = dut.CreateDefaultContext()
    dut.get_state_input_port().FixValue(context, np.concatenate([q, v]))
    dut.get_nominal_torque_input_port().FixValue(context, tau_nom)
    simulator = Simulator(dut, context)
    simulator.Initialize()
    ctx = simulator.get_context()
    tau = dut.get_safe_torque_output_port().Eval(ctx).copy()
    diag = dut.get_diagnostics_output_port().Eval(ctx).copy()
    return dut, tau, diag


def _acceleration(plant, q, v, tau):
    """nu = M^-1 (B tau - C v - G - F): what the torque asks for (eq. 28)."""
    terms = RobotTerms(plant).Update(q, v, kinematics=False)
    return np.linalg.solve(terms.M, terms.actuation @ tau - terms.bias)


def _eq29(plant, q, v):
    """The paper's feasible point, nu = -k1 v - J+ Jdot v (eq. 29)."""
    terms = RobotTerms(plant, [ControlPoint(frame="right_tool")]).Update(
        q, v, dynamics=False
    )
    k1, _ = SCHEDULE.gains(0.0)
    point = terms.points[0]
    return -k1 * v - np.linalg.pinv(point.J) @ point.Jdot_v


FAULTS = {
    "infeasible": dict(result_code=SolutionResult.kInfeasibleConstraints),
    "solver error": dict(result_code=SolutionResult.kSolverSpecificError),
    "iteration limit": dict(result_code=SolutionResult.kIterationLimit),
    "nan solution": dict(nan_solution=True),
}


@pytest.mark.parametrize("fault", FAULTS)
def test_failed_qp_uses_eq29_and_it_holds_every_row(plant, fault):
    q, v = _start_moving_down(plant)
    tau_nom = np.zeros(7)  # the arm would fall onto the table
    barriers = _paper_barriers()
    _, tau_qp, diag_qp = _tick(plant, barriers, q, v, tau_nom)
    dut, tau, diag = _tick(
        plant, barriers, q, v, tau_nom, solver=FailingSolver(**FAULTS[fault])
    )
    s = dut.diagnostics_slices()
    assert diag_qp[s["qp_status"]][0] == QP_SOLVED
    assert diag[s["qp_status"]][0] == QP_FAILED_FEASIBLE_FALLBACK
    assert diag[s["qp_failures"]][0] == 1
    A, a, _, _ = dut.CalcRows(0.0, q, v)
    nu_nom = _acceleration(plant, q, v, tau_nom)
    assert np.min(A @ nu_nom - a) < -1.0  # the nominal torque is unsafe here
    nu = _acceleration(plant, q, v, tau)
    np.testing.assert_allclose(nu, _eq29(plant, q, v), rtol=1e-9, atol=1e-9)
    assert np.all(A @ nu - a >= -1e-9)  # the fallback holds the constraint rows
    # Not a pass-through of the nominal torque, and reported as such.
    assert np.linalg.norm(tau - tau_nom) == pytest.approx(diag[s["delta_tau_norm"]][0])
    assert diag[s["delta_tau_norm"]][0] > 1.0
    # Eq. 55: the QP's optimum is no farther from nu_nom than this feasible point.
    nu_qp = _acceleration(plant, q, v, tau_qp)
    assert np.all(A @ nu_qp - a >= -1e-7)
    assert np.linalg.norm(nu_qp - nu_nom) < np.linalg.norm(nu - nu_nom)


def test_non_finite_barrier_data_gives_a_finite_uncertified_fallback(plant):
    q, v = _start_moving_down(plant)
    broken = CorruptedBarrier(PlaneBarrier(offset_m=-0.05), after_calls=1)
    barriers = [
        PointBarrier(
            barrier=broken, point=ControlPoint(frame="right_tool"), name="table"
        )
    ]
    solver = FailingSolver(fail=lambda k: False)  # counts the solves only
    dut, tau, diag = _tick(plant, barriers, q, v, np.zeros(7), solver=solver)
    s = dut.diagnostics_slices()
    assert broken.corrupted and np.isnan(diag[s["h"]][0])
    assert solver.calls == 0  # NaN rows never reach the solver
    assert diag[s["qp_status"]][0] == QP_FAILED_UNCERTIFIED_FALLBACK
    assert diag[s["qp_failures"]][0] == 1
    assert np.all(np.isfinite(tau))
    np.testing.assert_allclose(
        _acceleration(plant, q, v, tau), _eq29(plant, q, v), atol=1e-9
    )


def test_rank_loss_makes_the_qp_infeasible_and_is_reported(plant):
    """A point 0.1 m out on the first link (only joint s0 moves it): J has rank
    1, sigma_min(J) = 0. Turning s0 at 1 rad/s, its centripetal acceleration
    (0.1 m/s^2) points at a plane 1 cm behind it, and no torque can push the
    point radially: the QP is infeasible (b = 0, a > 0), and eq. 29 cannot
    hold the row. The filter reports status 2 and sigma_min(J) = 0."""
    point = ControlPoint(frame="right_upper_shoulder", p_BQ_m=(0.1, 0.0, 0.0))
    q = np.zeros(7)
    v = np.zeros(7)
    v[0] = 1.0
    kin = RobotTerms(plant, [point]).Update(q, v, dynamics=False).points[0]
    outward = -kin.Jdot_v / np.linalg.norm(kin.Jdot_v)  # away from the s0 axis
    plane = PlaneBarrier(normal=outward, offset_m=float(outward @ kin.p) - 0.01)
    barriers = [PointBarrier(barrier=plane, point=point, name="wall")]
    dut, tau, diag = _tick(plant, barriers, q, v, np.zeros(7))
    s = dut.diagnostics_slices()
    A, a, h, _ = dut.CalcRows(0.0, q, v)
    assert h[0] == pytest.approx(0.01)
    # b = n' J = 0 to round-off of J (0 nu >= a > 0: infeasible).
    assert np.linalg.norm(A) < 1e-12 * np.linalg.norm(kin.J, 2) and a[0] > 0.05
    # Rank 1: sigma_min is 0 to the round-off of J's largest singular value.
    eps_scale = np.finfo(float).eps * np.linalg.norm(kin.J, 2)
    assert diag[s["sigma_min_J"]][0] <= 64 * eps_scale
    assert diag[s["qp_status"]][0] == QP_FAILED_UNCERTIFIED_FALLBACK
    assert diag[s["qp_failures"]][0] == 1
    assert np.all(np.isfinite(tau))


# ---- closed loop ----------------------------------------------------------


@pytest.fixture(scope="module")
def periodic_failures():
    """The paper's PTSf run with every 50th QP failing (from the 8th on)."""
    solver = FailingSolver(fail=lambda k: k % 50 == 7)
    log = simulate(Scenario(), solver=solver)
    return log, solver


def test_closed_loop_failures_are_counted_and_stay_safe(periodic_failures):
    log, solver = periodic_failures
    # The solver runs only on ticks where nu_nom violates a row (elsewhere
    # nu_nom is the QP's solution); every 50th of those solves fails.
    assert solver.failures == sum(1 for k in range(solver.calls) if k % 50 == 7)
    assert solver.failures >= 20
    assert log.qp_failures == solver.failures
    failed = np.flatnonzero(log.qp_status != QP_SOLVED)
    assert failed.size == solver.failures
    assert np.all(log.qp_status[failed] == QP_FAILED_FEASIBLE_FALLBACK)
    assert np.all(np.isfinite(log.tau_safe))
    assert obstacle_distance(log).min() >= -5e-4


def test_summary_json_reports_qp_failures(periodic_failures, tmp_path):
    log, solver = periodic_failures
    summary = summarize(log)
    save_run(tmp_path / "run", log, summary, overwrite=False)
    written = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert written["qp_failures"] == solver.failures >= 20
    assert written["qp_uncertified_fallbacks"] == 0
    assert written["min_sigma_min_J"] == pytest.approx(log.sigma_min_J.min())
    assert written["min_sigma_min_J"] > 0.3  # Assumption 1 holds on this task


def test_filter_on_fallback_alone_keeps_the_arm_safe():
    """Every QP fails for 2 s: eq. 29 alone (it brakes the tool) is safe.

    The solver is called only where nu_nom violates a row; there, every call
    fails and eq. 29 is applied; elsewhere nu_nom is applied unchanged."""
    solver = FailingSolver()
    log = simulate(Scenario(sim_duration_s=2.0), solver=solver)
    assert log.qp_failures == solver.calls == solver.failures > 100
    assert (
        np.count_nonzero(log.qp_status == QP_FAILED_FEASIBLE_FALLBACK) == solver.calls
    )
    assert np.all(np.isin(log.qp_status, [QP_SOLVED, QP_FAILED_FEASIBLE_FALLBACK]))
    assert np.all(np.isfinite(log.tau_safe))
    assert obstacle_distance(log).min() > 0.0


def test_sigma_min_is_the_stacked_jacobians_smallest_singular_value():
    """Two tool-side points (6 rows <= 7 joints): the smallest singular value
    of the stacked J; three (9 rows): 0, J J' being singular."""
    plant = MakeBaxterPlant()
    frames = ["right_tool", "right_lower_forearm", "right_upper_elbow"]
    points = [ControlPoint(frame=f, p_BQ_m=(0.05, 0.04, 0.1)) for f in frames]
    x = np.concatenate([np.full(7, 0.3), np.full(7, 0.1)])
    for k, expected_zero in ((2, False), (3, True)):
        terms = RobotTerms(plant, points[:k]).UpdateFromState(x)
        J = np.vstack([p.J for p in terms.points])
        singular = np.linalg.svd(J, compute_uv=False)
        sigma = _sigma_min(terms)
        if expected_zero:
            assert sigma == 0.0
            eigenvalues = np.linalg.eigvalsh(J @ J.T)
            assert eigenvalues[0] < 1e-12 * eigenvalues[-1]  # singular indeed
        else:
            assert singular.min() > 1e-4  # full row rank
            assert sigma == pytest.approx(singular.min(), rel=1e-9)


def test_sigma_min_of_a_rank_one_jacobian_is_round_off_after_ulp_perturbations():
    """A rank-1 J (two zero singular values) perturbed by 1-4 ulps per entry:
    sigma_min stays at round-off of sigma_max. The square root of J J''s
    smallest eigenvalue would be about sqrt(eps) sigma_max (1e-8 here)."""
    rng = np.random.default_rng(3)
    u, w = rng.normal(size=3), rng.normal(size=7)
    base = np.outer(u, w)
    for _ in range(200):
        ulps = rng.integers(-4, 5, size=base.shape)
        J = base + ulps * np.spacing(base)
        terms = SimpleNamespace(P=np.zeros((1, 3)), J=J[np.newaxis], nv=7)
        sigma = _sigma_min(terms)
        bound = 64 * np.finfo(float).eps * np.linalg.norm(J, 2)
        # The perturbation itself moves sigma_min by at most ||dJ||_2.
        assert sigma <= bound + np.linalg.norm(J - base, 2)
        assert sigma <= 1e-12 * np.linalg.norm(J, 2)


@pytest.mark.parametrize("fault", FAULTS)
def test_failed_qp_on_joint_limit_rows_alone_uses_minus_k1_v(plant, fault):
    """Joint-limit rows only (no control point): eq. 29 is ``nu = -k1 v``,
    and ``b' nu - a = k0 h >= 0`` on every row (status 1)."""
    rng = np.random.default_rng(8)
    rows = joint_limit_barriers(plant, margin_rad=0.05)
    dut = SafetyFilter(
        plant=plant,
        barriers=rows,
        schedule=SCHEDULE,
        solver=FailingSolver(**FAULTS[fault]),
    )
    harness = FilterHarness(dut)
    t = 1.0
    k1, k0 = SCHEDULE.gains(t)
    for _ in range(5):
        q = np.asarray(Scenario().q_start) + rng.uniform(-0.2, 0.2, 7)
        v = rng.normal(0.0, 1.0, 7)
        tau_nom = rng.normal(0.0, 10.0, 7)
        A, a, h, _ = dut.CalcRows(t, q, v)
        assert np.all(h > 0)
        values = harness.Tick(t, q, v, tau_nom)
        diag = harness.diagnostics(values)
        assert diag["qp_status"][0] == QP_FAILED_FEASIBLE_FALLBACK
        nu = _acceleration(plant, q, v, harness.safe_torque(values))
        nu_nom = _acceleration(plant, q, v, tau_nom)
        # nu = M^-1 (B tau - bias) of tau = tau_nom + M (nu_safe - nu_nom):
        # round-off relative to the accelerations and M's conditioning.
        M = RobotTerms(plant).Update(q, v, kinematics=False).M
        scale = 1e-13 * np.linalg.cond(M) * (1.0 + np.abs(nu_nom).max())
        np.testing.assert_allclose(nu, -k1 * v, rtol=0, atol=scale)
        np.testing.assert_allclose(A @ nu - a, k0 * h, rtol=0, atol=scale)
        assert diag["max_violation"][0] == 0.0
