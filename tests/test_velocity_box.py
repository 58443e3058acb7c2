"""The velocity filter on the tick's box when the arm is moving.

With an acceleration bound the tick's box is ``[v_prev - a dt, v_prev + a
dt]`` within the limits: not symmetric about 0 once the arm moves, and not
holding v = 0 when it moves fast. Two things use that box and not the
velocity limits: the sampled-data margin ``mu_i = (dt / 2) lambda_i v_max^2``
(``v_max^2`` the sum over joints of the box's largest square), and the
relaxation's first stage (the least violation over the box). Checked on
the LeafSystem's ports and diagnostics.
"""

import numpy as np
import pytest
from pydrake.solvers import MathematicalProgram, Solve

from ptsf_drake.barriers import MovingSphereBarrier, PlaneBarrier, PointBarrier
from ptsf_drake.baxter.model import MakeBaxterPlant
from ptsf_drake.baxter.scenario import Q_START
from ptsf_drake.robot_terms import ControlPoint
from ptsf_drake.schedules import ExponentialSchedule
from ptsf_drake.velocity_filter import QP_RELAXED, VelocitySafetyFilter

TOOL = ControlPoint(frame="right_tool")
WRIST = ControlPoint(frame="right_wrist")
DT, ACCEL = 1e-3, 2.0
V_PREV = np.array([0.3, -0.2, 0.25, 0.1, -0.15, 0.2, 0.05])  # rad/s, moving
LIMITS = (-np.full(7, 1.5), np.full(7, 1.5))


@pytest.fixture(scope="module")
def plant():
    return MakeBaxterPlant()


def _tick(dut, q, v_nom, v_prev, t=0.0, motion=None):
    """One periodic update from the state ``v_prev``: (v, diagnostics, ctx)."""
    ctx = dut.CreateDefaultContext()
    ctx.SetTime(t)
    dut.get_state_input_port().FixValue(ctx, q)
    dut.get_nominal_velocity_input_port().FixValue(ctx, v_nom)
    for name, value in (motion or {}).items():
        dut.get_motion_input_port(name).FixValue(ctx, value)
    ctx.SetDiscreteState(0, v_prev)
    assert np.array_equal(dut.get_safe_velocity_output_port().Eval(ctx), v_prev)
    ctx.SetDiscreteState(dut.EvalUniquePeriodicDiscreteUpdate(ctx))
    return (
        dut.get_safe_velocity_output_port().Eval(ctx).copy(),
        dut.get_diagnostics_output_port().Eval(ctx).copy(),
        ctx,
    )


def test_the_margin_counts_every_joint_of_the_ticks_box(plant):
    lam = 3.0
    table = PlaneBarrier(offset_m=-0.3, name="table")
    dut = VelocitySafetyFilter(
        plant=plant,
        barriers=[PointBarrier(barrier=table, point=p) for p in (TOOL, WRIST)],
        schedule=ExponentialSchedule(rho=4.0),
        period_s=DT,
        curvature_bound=lam,
        velocity_limits=LIMITS,
        acceleration_limit=ACCEL,
        positions_input=True,
    )
    sl = dut.diagnostics_slices()
    q = np.array(Q_START)
    for v_prev in (V_PREV, np.zeros(7), np.r_[1.499, np.zeros(6)]):
        v, diag, ctx = _tick(dut, q, v_prev, v_prev)
        lo = np.maximum(LIMITS[0], v_prev - ACCEL * DT)
        hi = np.minimum(LIMITS[1], v_prev + ACCEL * DT)
        v_max2 = np.sum(np.maximum(lo**2, hi**2))  # every joint of the box
        np.testing.assert_allclose(
            diag[sl["margin"]], 0.5 * DT * lam * v_max2, rtol=1e-12
        )
        # The command meets each row with its margin (eqs. 12, 14 + mu).
        A, _, h, e = dut.CalcRows(0.0, q, ctx)
        alpha = dut.schedule.first_order_gain(0.0)
        lb = -alpha * h - e + diag[sl["margin"]]
        assert np.all(A @ v - lb >= -1e-9 * (1 + np.abs(lb)))
        assert np.all(lo - 1e-12 <= v) and np.all(v <= hi + 1e-12)


def _least_violation(A, lb, lo, hi):
    """Stage 1 done plainly: t* = argmin ||t||^2, b_i' v / ||b_i|| + t_i >=
    lb_i / ||b_i||, t >= 0, lo <= v <= hi."""
    m, n = A.shape
    norms = np.linalg.norm(A, axis=1)
    prog = MathematicalProgram()
    v = prog.NewContinuousVariables(n, "v")
    t = prog.NewContinuousVariables(m, "t")
    prog.AddQuadraticCost(np.eye(m), np.zeros(m), t, is_convex=True)
    A_hat = np.hstack([A / norms[:, None], np.eye(m)])
    prog.AddLinearConstraint(A_hat, lb / norms, np.full(m, np.inf), np.r_[v, t])
    prog.AddBoundingBoxConstraint(0.0, np.inf, t)
    prog.AddBoundingBoxConstraint(lo, hi, v)
    result = Solve(prog)
    assert result.is_success()
    return result.GetSolution(t)


@pytest.mark.parametrize(
    "v_prev", [V_PREV, 0.6 * ACCEL * DT * np.sign(V_PREV)], ids=["fast", "slow"]
)
def test_the_relaxation_least_violation_is_over_the_ticks_box(plant, v_prev):
    # A ball coming at the tool (two rows: tool and wrist) faster than the
    # arm, moving at v_prev, can get away within a period: the QP is
    # infeasible, and the stop violates the rows too. Fast: the box holds no
    # v = 0; slow: it does, off centre. Every tick is relaxed (never the
    # uncertified stop) and its violations are stage 1's over the tick's box.
    ball = MovingSphereBarrier(radius_m=0.05, name="ball")
    dut = VelocitySafetyFilter(
        plant=plant,
        barriers=[PointBarrier(barrier=ball, point=p) for p in (TOOL, WRIST)],
        schedule=ExponentialSchedule(rho=1.0),
        period_s=DT,
        velocity_limits=LIMITS,
        acceleration_limit=ACCEL,
        positions_input=True,
        curvature_bound=0.0,  # the relaxation under test, not the margin
    )
    sl = dut.diagnostics_slices()
    q = np.array(Q_START)
    ctx = plant.CreateDefaultContext()
    plant.SetPositions(ctx, q)
    p_tool = plant.GetFrameByName("right_tool").CalcPoseInWorld(ctx).translation()
    lo = np.maximum(LIMITS[0], v_prev - ACCEL * DT)
    hi = np.minimum(LIMITS[1], v_prev + ACCEL * DT)
    rng = np.random.default_rng(5)
    for k in range(12):
        direction = rng.normal(size=3)
        direction /= np.linalg.norm(direction)
        c = p_tool + 0.2 * direction
        motion = {"ball": np.r_[c, -5.0 * direction, np.zeros(3)]}
        v, diag, fctx = _tick(dut, q, v_prev, v_prev, motion=motion)
        assert diag[sl["qp_status"]][0] == QP_RELAXED, k
        A, lb, _, _ = dut.CalcRows(0.0, q, fctx)
        norms = np.linalg.norm(A, axis=1)
        t_star = _least_violation(A, lb, lo, hi)
        t_got = np.maximum(lb - A @ v, 0.0) / norms
        # The least violation (in ||t||, stage 1's measure) up to the
        # solvers' accuracy and stage 2's tolerance 1e-9 (1 + |lb / ||b|||).
        tol = 1e-6 * np.linalg.norm(t_star) + 2e-9 * np.sum(1 + np.abs(lb / norms))
        assert np.linalg.norm(t_got) <= np.linalg.norm(t_star) + tol, (k, t_got, t_star)
        assert np.all(lo - 1e-12 <= v) and np.all(v <= hi + 1e-12)
        np.testing.assert_allclose(
            diag[sl["max_violation"]][0], t_got.max(), rtol=1e-6, atol=1e-12
        )
