"""The velocity filter's task-space objective (engine/objective.py): the metric
|J_E dv|^2 + eps |dv|^2 against a finite-difference Jacobian, the QP's
solution against its closed form and against a dense QP solved directly, the
hand's motion along an obstacle kept, the default untouched, bad input."""

import numpy as np
import pytest
from pydrake.solvers import ClarabelSolver, MathematicalProgram

from ptsf_drake.barriers import PlaneBarrier, PointBarrier
from ptsf_drake.baxter.model import MakeBaxterPlant
from ptsf_drake.baxter.scenario import Q_START
from ptsf_drake.engine import FilterEngine, VelocityLevel
from ptsf_drake.engine.objective import TaskSpaceObjective
from ptsf_drake.errors import ConfigurationError
from ptsf_drake.robot_terms import ControlPoint
from ptsf_drake.schedules import ExponentialSchedule
from ptsf_drake.velocity_filter import VelocitySafetyFilter

TOOL = ControlPoint("right_tool")
EPS_M2 = 1e-3


@pytest.fixture(scope="module")
def plant():
    return MakeBaxterPlant()


def tool_position(plant, q):
    ctx = plant.CreateDefaultContext()
    plant.SetPositions(ctx, q)
    return plant.GetFrameByName("right_tool").CalcPoseInWorld(ctx).translation()


def fd_jacobian(plant, q, step=1e-6):
    """The tool's translational Jacobian by central differences of its
    position (independent of the Jacobian the metric computes)."""
    J = np.empty((3, len(q)))
    for j in range(len(q)):
        dq = np.zeros(len(q))
        dq[j] = step
        J[:, j] = (tool_position(plant, q + dq) - tool_position(plant, q - dq)) / (
            2 * step
        )
    return J


def table_rows(offset_m):
    table = PlaneBarrier(normal=[0, 0, 1], offset_m=offset_m, name="table")
    return [PointBarrier(barrier=table, point=TOOL)]


def engine(plant, barriers, objective, **kw):
    return FilterEngine(
        plant=plant,
        barriers=barriers,
        schedule=ExponentialSchedule(rho=4.0),
        level=VelocityLevel,
        period_s=1e-3,
        curvature_bounds=np.zeros(len(barriers)),
        objective=objective,
        **kw,
    )


def test_the_cost_is_the_hand_velocity_error_plus_eps_the_joints(plant):
    """|x - x_nom|^2 with x = L' v (the QP's cost) equals |J dv|^2 + eps
    |dv|^2, J the finite-difference Jacobian of the tool."""
    rng = np.random.default_rng(3)
    metric = TaskSpaceObjective("right_tool", eps_m2=EPS_M2).Bind(plant)
    ctx = plant.CreateDefaultContext()
    for _ in range(5):
        q = np.array(Q_START) + rng.normal(scale=0.3, size=7)
        plant.SetPositions(ctx, q)
        metric.Update(plant, ctx)
        J = fd_jacobian(plant, q)
        for _ in range(3):
            v, v_nom = rng.normal(size=7), rng.normal(size=7)
            dv = v - v_nom
            expected = np.sum((J @ dv) ** 2) + EPS_M2 * (dv @ dv)
            dx = metric.ToX(v) - metric.ToX(v_nom)
            assert dx @ dx == pytest.approx(expected, rel=1e-7)
            np.testing.assert_allclose(metric.ToV(metric.ToX(v)), v, rtol=1e-10)
        # The rows in x: (A L^-T) (L' v) = A v.
        A = rng.normal(size=(4, 7))
        A_x = metric.RowsToX(A, np.zeros((4, 7)))
        np.testing.assert_allclose(A_x @ metric.ToX(v), A @ v, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(metric.BoxMap() @ metric.ToX(v), v, rtol=1e-9)


def test_one_active_row_has_the_metric_s_closed_form(plant):
    """min (v - v_nom)' Q (v - v_nom) s.t. b' v >= lb: v = v_nom + t Q^-1 b,
    t = (lb - b' v_nom) / (b' Q^-1 b), Q = J' J + eps I from the finite-
    difference Jacobian: the tool keeps its motion along the table."""
    q = np.array(Q_START)
    dut = engine(plant, table_rows(-0.05), TaskSpaceObjective("right_tool", EPS_M2))
    A, lb, _, _ = dut.CalcRows(0.0, q, None, dut.BindRows())
    b = A[0]
    J = fd_jacobian(plant, q)
    # The tool down into the table and sideways along it.
    u_nom = np.array([0.2, 0.1, -0.3])
    v_nom = np.linalg.lstsq(J, u_nom, rcond=None)[0]
    assert b @ v_nom < lb[0]  # the row binds
    v = dut.Solve(0.0, q, None, v_nom).v_safe
    Q = J.T @ J + EPS_M2 * np.eye(7)
    Qinv_b = np.linalg.solve(Q, b)
    t = (lb[0] - b @ v_nom) / (b @ Qinv_b)
    np.testing.assert_allclose(v, v_nom + t * Qinv_b, rtol=2e-6, atol=1e-8)
    # The tool's sideways motion is the IK's; the joint-space cost loses it.
    u = J @ v
    np.testing.assert_allclose(u[:2], u_nom[:2], rtol=0.02)
    plain = engine(plant, table_rows(-0.05), None)
    u_plain = J @ plain.Solve(0.0, q, None, v_nom).v_safe
    assert np.linalg.norm(u_plain[:2] - u_nom[:2]) > 10 * np.linalg.norm(
        u[:2] - u_nom[:2]
    )


def test_with_the_box_it_is_the_dense_qp(plant):
    """With tight velocity limits and the acceleration bound (the box as the
    general rows lo <= L^-T x <= hi), the filter's v is the solution of the
    dense QP on v: feasible, its cost no more than an interior-point
    solver's, the two within 1e-6 |v_nom| in the metric."""
    q = np.array(Q_START)
    lo, hi = -np.full(7, 0.3), np.full(7, 0.25)
    a_max, dt = 100.0, 1e-3
    # The table 1 mm under the tool: the row binds with the box.
    rows = table_rows(tool_position(plant, q)[2] - 1e-3)
    dut = engine(
        plant,
        rows,
        TaskSpaceObjective("right_tool", EPS_M2),
        velocity_limits=(lo, hi),
        acceleration_limit=a_max,
    )
    A, lb, _, _ = dut.CalcRows(0.0, q, None, dut.BindRows())
    J = fd_jacobian(plant, q)
    v_nom = np.linalg.lstsq(J, np.array([0.2, 0.1, -0.6]), rcond=None)[0]
    previous = np.full(7, 0.02)
    v = dut.Solve(0.0, q, None, v_nom, previous=previous).v_safe
    Q = J.T @ J + EPS_M2 * np.eye(7)
    prog = MathematicalProgram()
    x = prog.NewContinuousVariables(7)
    prog.AddQuadraticCost(2 * Q, -2 * Q @ v_nom, x, is_convex=True)
    prog.AddLinearConstraint(A, lb, np.full(len(lb), np.inf), x)
    step = a_max * dt
    box_lo = np.maximum(lo, previous - step)
    box_hi = np.minimum(hi, previous + step)
    prog.AddBoundingBoxConstraint(box_lo, box_hi, x)
    result = ClarabelSolver().Solve(prog)
    assert result.is_success()
    expected = result.GetSolution(x)
    # Both the row and the box bind.
    assert A[0] @ expected - lb[0] < 1e-7 * (1 + abs(lb[0]))
    assert np.any(np.minimum(expected - box_lo, box_hi - expected) < 1e-7)
    # v is feasible and at least as good as the direct solve.
    assert A[0] @ v - lb[0] >= -1e-9 * (1 + abs(lb[0]))
    assert np.all(v >= box_lo - 1e-9) and np.all(v <= box_hi + 1e-9)
    cost = (v - v_nom) @ Q @ (v - v_nom)
    assert cost <= (expected - v_nom) @ Q @ (expected - v_nom) * (1 + 1e-7)
    # Close in the metric (joint 7 turns the tool about itself: it costs only
    # eps, where the interior-point solve is loosest).
    d = v - expected
    assert np.sqrt(d @ Q @ d) <= 1e-6 * np.sqrt(v_nom @ Q @ v_nom)


def test_the_default_is_the_joint_space_cost(plant):
    """objective=None: the joint-space projection v = v_nom + t b / |b|^2."""
    q = np.array(Q_START)
    dut = engine(plant, table_rows(-0.05), None)
    A, lb, _, _ = dut.CalcRows(0.0, q, None, dut.BindRows())
    b = A[0]
    v_nom = -0.3 * b / (b @ b)
    v = dut.Solve(0.0, q, None, v_nom).v_safe
    np.testing.assert_allclose(
        v, v_nom + (lb[0] - b @ v_nom) * b / (b @ b), rtol=1e-8, atol=1e-12
    )


def test_the_filter_takes_a_frame_and_reports_it(plant):
    frame = plant.GetFrameByName("right_tool")
    objective = TaskSpaceObjective(frame, eps_m2=EPS_M2)
    dut = VelocitySafetyFilter(
        plant=plant,
        barriers=table_rows(-0.05),
        schedule=ExponentialSchedule(rho=4.0),
        objective=objective,
        positions_input=True,
    )
    assert dut.objective is objective
    assert (
        VelocitySafetyFilter(
            plant=plant,
            barriers=table_rows(-0.05),
            schedule=ExponentialSchedule(rho=4.0),
        ).objective
        is None
    )


def test_bad_objectives_give_clear_errors(plant):
    with pytest.raises(
        ConfigurationError, match=r"eps_m2=0 must be a finite number > 0"
    ):
        TaskSpaceObjective("right_tool", eps_m2=0)
    with pytest.raises(ConfigurationError, match=r"angular_weight_m=-1"):
        TaskSpaceObjective("right_tool", angular_weight_m=-1)
    with pytest.raises(ConfigurationError, match=r"p_EQ_m=\(1, 2\)"):
        TaskSpaceObjective("right_tool", p_EQ_m=(1, 2))
    with pytest.raises(ConfigurationError, match=r"frame='hand' is not a frame"):
        engine(plant, table_rows(-0.05), TaskSpaceObjective("hand"))
    with pytest.raises(ConfigurationError, match=r"weights=2.0 and objective="):
        engine(plant, table_rows(-0.05), TaskSpaceObjective("right_tool"), weights=2.0)
    with pytest.raises(ConfigurationError, match=r"objective='task' must be None"):
        engine(plant, table_rows(-0.05), "task")


def test_the_spatial_metric_weighs_the_rotation(plant):
    """angular_weight_m = w: the cost adds w^2 |J_w dv|^2 (the angular rows)."""
    from pydrake.multibody.tree import JacobianWrtVariable

    q = np.array(Q_START)
    ctx = plant.CreateDefaultContext()
    plant.SetPositions(ctx, q)
    w = 0.3
    metric = TaskSpaceObjective("right_tool", EPS_M2, angular_weight_m=w).Bind(plant)
    metric.Update(plant, ctx)
    Jw = plant.CalcJacobianSpatialVelocity(
        ctx,
        JacobianWrtVariable.kV,
        plant.GetFrameByName("right_tool"),
        np.zeros(3),
        plant.world_frame(),
        plant.world_frame(),
    )[:3]
    dv = np.random.default_rng(0).normal(size=7)
    J = fd_jacobian(plant, q)
    expected = np.sum((J @ dv) ** 2) + w * w * np.sum((Jw @ dv) ** 2)
    expected += EPS_M2 * (dv @ dv)
    dx = metric.ToX(dv)
    assert dx @ dx == pytest.approx(expected, rel=1e-7)


def test_the_relaxation_works_in_the_metric(plant):
    """A ball coming at the tool faster than the acceleration bound lets it
    get away (tests/test_velocity_filter.py's case, with the objective): the
    QP is infeasible and the relaxation (in x = R^-1 v, the box as general
    rows) commands the box's vertex that violates the one row least, within
    the box, less violated than the stop."""
    from ptsf_drake.barriers import MovingSphereBarrier
    from ptsf_drake.engine import QP_RELAXED

    ball = MovingSphereBarrier(radius_m=0.05, name="ball")
    dt, a = 1e-3, 2.0
    dut = engine(
        plant,
        [PointBarrier(barrier=ball, point=TOOL)],
        TaskSpaceObjective("right_tool", EPS_M2),
        acceleration_limit=a,
    )
    q = np.array(Q_START)
    p = tool_position(plant, q)
    c = p + np.array([0.2, 0.0, 0.0])
    motion = {"ball": np.r_[c, [-5.0, 0.0, 0.0], np.zeros(3)]}
    v_nom = np.zeros(7)
    v_nom[6] = 0.5 * a * dt
    result = dut.Solve(0.0, q, None, v_nom, motions=motion, previous=np.zeros(7))
    assert result.status == QP_RELAXED
    rows = dut.BindRows()
    rows.inputs["ball_motion"][:] = motion["ball"]
    A, lb, _, _ = dut.CalcRows(0.0, q, None, rows)
    b, step = A[0], a * dt
    v = result.v_safe
    assert np.all(np.abs(v) <= step * (1 + 1e-6))
    # b' v at its largest over the box (the vertex sign(b) step), to the
    # relaxation's and DAQP's tolerances in x (1e-9 there; the box rows R =
    # L^-T have entries up to 1 / sqrt(eps) ~ 30: 1e-5 of b' v here).
    assert step * np.abs(b).sum() - b @ v <= 1e-5 * step * np.abs(b).sum()
    assert step * np.abs(b).sum() - b @ v >= -1e-9 * step * np.abs(b).sum()
    assert lb[0] - b @ v < lb[0]  # less violated than the stop


def test_a_nominal_meeting_every_row_skips_the_metric_and_the_next_qp_has_its_own(
    plant,
):
    """A nominal inside every row and the box is the QP's solution in any
    metric: returned as it is, the tick's metric not computed. Ticks that
    solve before and after such a tick (one workspace) equal a fresh
    engine's at their own q: the rows back in x = L' v with L at that q."""
    rng = np.random.default_rng(11)
    objective = TaskSpaceObjective("right_tool", EPS_M2)
    offset = tool_position(plant, np.array(Q_START))[2] - 0.02
    dut = engine(plant, table_rows(offset), objective)
    q0 = np.array(Q_START)
    down = np.linalg.lstsq(fd_jacobian(plant, q0), [0.02, 0.0, -0.2], rcond=None)[0]
    L_before = None  # the metric's factor after the tick before
    for k in range(6):
        q = q0 + rng.normal(scale=0.02, size=7)
        v_nom = (1.0 if k % 2 == 0 else -1.0) * down
        fresh = engine(plant, table_rows(offset), objective)  # a new workspace
        want = fresh.Solve(0.0, q, None, v_nom)
        got = dut.Solve(0.0, q, None, v_nom)
        metric = dut._solve_workspace.metric
        if k % 2:  # away from the table: every row met
            np.testing.assert_array_equal(got.v_safe, v_nom)
            np.testing.assert_array_equal(metric.L, L_before)  # not computed
        else:  # into the table: the row binds (closed form, Q at this q)
            A, lb, _, _ = fresh.CalcRows(0.0, q, None, fresh.BindRows())
            b = A[0]
            assert b @ v_nom < lb[0]
            np.testing.assert_array_equal(got.v_safe, want.v_safe)
            J = fd_jacobian(plant, q)
            Qinv_b = np.linalg.solve(J.T @ J + EPS_M2 * np.eye(7), b)
            t = (lb[0] - b @ v_nom) / (b @ Qinv_b)
            np.testing.assert_allclose(
                got.v_safe, v_nom + t * Qinv_b, rtol=2e-6, atol=1e-8
            )
        L_before = metric.L.copy()
