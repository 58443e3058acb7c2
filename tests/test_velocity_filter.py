"""The velocity filter (relative degree 1): rows, the sampled-data margin, the
held command on Baxter with the paper's sphere and table, errors, options."""

import inspect

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder, LeafSystem
from pydrake.systems.primitives import (
    ConstantVectorSource,
    Integrator,
    LogVectorOutput,
)

from ptsf_drake.barriers import (
    Barrier,
    JointLimitBarrier,
    MovingSphereBarrier,
    PlaneBarrier,
    PointBarrier,
)
from ptsf_drake.barriers.curvature import point_curvature_bound, row_curvature_bounds
from ptsf_drake.barriers.self_collision import SelfCollisionBarrier
from ptsf_drake.baxter.diagram import make_barriers
from ptsf_drake.baxter.model import MakeBaxterPlant
from ptsf_drake.baxter.scenario import Q_APEX, Q_GOAL, Q_START, Scenario
from ptsf_drake.errors import (
    ConfigurationError,
    NonFiniteSignalError,
    UnsafeInitialStateError,
)
from ptsf_drake.robot_terms import ControlPoint, RobotTerms
from ptsf_drake.schedules import ExponentialSchedule, PrescribedTimeSchedule
from ptsf_drake.velocity_filter import (
    FORWARDED_OPTIONS,
    QP_RELAXED,
    QP_SOLVED,
    STOP_CERTIFIED,
    STOP_UNCERTIFIED,
    WIRED_OPTIONS,
    AddVelocitySafetyFilter,
    VelocitySafetyFilter,
    chain_curvature_bound,
)

TOOL = ControlPoint("right_tool")


@pytest.fixture(scope="module")
def plant():
    return MakeBaxterPlant()


def tool_positions(plant, Q):
    ctx = plant.CreateDefaultContext()
    frame = plant.GetFrameByName("right_tool")
    out = np.empty((len(Q), 3))
    for k, q in enumerate(Q):
        plant.SetPositions(ctx, q)
        out[k] = frame.CalcPoseInWorld(ctx).translation()
    return out


def one_tick(dut, q, v_nom, motion=None):
    """The filter's first command (its initialization tick at t = 0)."""
    sim = Simulator(dut)
    ctx = sim.get_mutable_context()
    dut.get_state_input_port().FixValue(ctx, q)
    dut.get_nominal_velocity_input_port().FixValue(ctx, v_nom)
    for name, value in (motion or {}).items():
        dut.get_motion_input_port(name).FixValue(ctx, value)
    sim.Initialize()
    return (
        dut.get_safe_velocity_output_port().Eval(ctx).copy(),
        dut.get_diagnostics_output_port().Eval(ctx).copy(),
    )


# ---- the curvature bound and the rows ----------------------------------------


def test_chain_curvature_bound_bounds_jdot_v(plant):
    """|Jdot(q, v) v| = |v' d2p/dq2 v| <= kappa |v|^2 at random (q, v), and
    the bound is not vacuous (the worst sample reaches a fair share of it)."""
    kappa = chain_curvature_bound(plant, TOOL)
    ctx = plant.CreateDefaultContext()
    frame = plant.GetFrameByName("right_tool")
    from pydrake.multibody.tree import JacobianWrtVariable

    rng = np.random.default_rng(1)
    lo, hi = plant.GetPositionLowerLimits(), plant.GetPositionUpperLimits()
    worst = 0.0
    for _ in range(2000):
        v = rng.normal(size=7)
        plant.SetPositions(ctx, rng.uniform(lo, hi))
        plant.SetVelocities(ctx, v)
        a = plant.CalcBiasTranslationalAcceleration(
            ctx,
            JacobianWrtVariable.kV,
            frame,
            np.zeros(3),
            plant.world_frame(),
            plant.world_frame(),
        )[:, 0]
        worst = max(worst, np.linalg.norm(a) / (v @ v))
    assert worst <= kappa
    assert worst > 0.2 * kappa


@pytest.mark.parametrize("kind", ["ptsf", "esf"])
def test_rows_are_dh_dq_and_the_first_order_gain(plant, kind):
    """A = dh/dq (finite differences of h(q)), lb = -alpha(t) h + mu with
    mu = (dt/2) lambda v_max^2 (0 on joint-limit rows)."""
    dt, lam = 2e-3, 3.0
    schedule = (
        PrescribedTimeSchedule(T=6.0, c=1.2, mu2_max=6.25)
        if kind == "ptsf"
        else ExponentialSchedule(rho=4.0)
    )
    barriers = [
        *make_barriers(Scenario()),
        JointLimitBarrier(joint="right_e1", side="lower", limit=0.5),
        SelfCollisionBarrier(
            point_a=TOOL, point_b=ControlPoint("right_upper_shoulder"), radius_m=0.2
        ),
    ]
    limits = (-np.full(7, 1.5), np.full(7, 2.0))
    dut = VelocitySafetyFilter(
        plant=plant,
        barriers=barriers,
        schedule=schedule,
        period_s=dt,
        curvature_bound=lam,
        velocity_limits=limits,
    )
    q = np.array(Q_START)
    t = 2.0
    A, lb, h, e = dut.CalcRows(t, q)
    eps = 1e-6
    fd = np.empty_like(A)
    for j in range(7):
        dq = np.zeros(7)
        dq[j] = eps
        fd[:, j] = (dut.CalcRows(t, q + dq)[2] - dut.CalcRows(t, q - dq)[2]) / (2 * eps)
    assert np.max(np.abs(A - fd)) < 1e-7 * np.max(np.abs(A))
    mu = 0.5 * dt * lam * 7 * 2.0**2
    alpha = schedule.first_order_gain(t)
    np.testing.assert_allclose(lb, -alpha * h + np.array([mu, mu, 0.0, mu]), rtol=1e-13)
    assert np.all(h > 0)
    assert np.all(e == 0.0)


def test_moving_obstacle_row_has_its_explicit_time_derivative(plant):
    """e = dh/dt = -dh/dp cdot of a moving ball (finite difference in c),
    and the row's margin from the bound computed in the ball's region."""
    ball = MovingSphereBarrier(radius_m=0.1, name="ball")
    barriers = [PointBarrier(barrier=ball, point=TOOL)]
    region = ([0.9, -0.5, 0.1], 0.4)
    dut = VelocitySafetyFilter(
        plant=plant,
        barriers=barriers,
        schedule=ExponentialSchedule(rho=4.0),
        obstacle_region_m=region,
        positions_input=True,
    )
    lam = row_curvature_bounds(plant, barriers, obstacle_region_m=region)
    assert lam[0] > 0
    np.testing.assert_array_equal(dut.curvature_bounds, lam)
    lo, hi = dut.velocity_limits
    mu = 0.5 * dut.period_s * lam[0] * np.sum(np.maximum(lo**2, hi**2))
    ctx = dut.CreateDefaultContext()
    c, cdot = np.array([0.9, -0.5, 0.1]), np.array([0.3, -0.2, 0.5])
    port = dut.get_motion_input_port("ball")
    port.FixValue(ctx, np.r_[c, cdot, np.zeros(3)])
    q = np.array(Q_START)
    _, lb, h, e = dut.CalcRows(0.0, q, ctx)
    d = 1e-6
    port.FixValue(ctx, np.r_[c + d * cdot, cdot, np.zeros(3)])
    h_plus = dut.CalcRows(0.0, q, ctx)[2]
    assert e[0] == pytest.approx((h_plus[0] - h[0]) / d, rel=1e-5)
    assert lb[0] == pytest.approx(-4.0 * h[0] - e[0] + mu, rel=1e-14)


# ---- a held command: safe at and between samples -------------------------------


class TwoTargets(LeafSystem):
    """v_nom = K (target - q): the apex (inside the sphere) until 1.5 s, then
    a point below the table."""

    def __init__(self, K=2.0):
        super().__init__()
        qs, qg = np.array(Q_START), np.array(Q_GOAL)
        self.K = K
        self.targets = (np.array(Q_APEX), qs + 1.3 * (qg - qs))
        self.DeclareVectorInputPort("q", 7)
        self.DeclareVectorOutputPort("v", 7, self._calc)

    def _calc(self, context, out):
        q = self.get_input_port().Eval(context)
        target = self.targets[int(context.get_time() >= 1.5)]
        out.SetFromVector(self.K * (target - q))


def run_held(plant, schedule, dt, lam, duration=3.0):
    """The filter on an integrator plant q' = v_safe (the fine step: 0.1 ms,
    exact for a held v), logged every 0.1 ms; returns the rows' h along the
    run (sphere, table) and the filter's diagnostics."""
    barriers = make_barriers(Scenario())
    builder = DiagramBuilder()
    arm = builder.AddSystem(Integrator(7))
    nominal = builder.AddSystem(TwoTargets())
    dut = AddVelocitySafetyFilter(
        builder=builder,
        plant=plant,
        nominal_velocity=nominal.get_output_port(),
        barriers=barriers,
        schedule=schedule,
        period_s=dt,
        state=arm.get_output_port(),
        safe_velocity=arm.get_input_port(),
        curvature_bound=lam,
        velocity_limits=(-np.ones(7), np.ones(7)),
        positions_input=True,
    )
    builder.Connect(arm.get_output_port(), nominal.get_input_port())
    q_log = LogVectorOutput(arm.get_output_port(), builder, publish_period=1e-4)
    d_log = LogVectorOutput(dut.get_diagnostics_output_port(), builder, dt)
    diagram = builder.Build()
    sim = Simulator(diagram)
    ctx = sim.get_mutable_context()
    arm.set_integral_value(arm.GetMyMutableContextFromRoot(ctx), np.array(Q_START))
    sim.get_mutable_integrator().set_maximum_step_size(1e-4)
    sim.AdvanceTo(duration)
    P = tool_positions(plant, q_log.FindLog(ctx).data().T)
    h = np.array([[b.barrier.value(p) for b in barriers] for p in P])
    center = np.array(Scenario().spheres[0].center_m)
    return h, d_log.FindLog(ctx).data(), dut.diagnostics_slices(), P, center


@pytest.mark.parametrize("dt", [1e-3, 5e-3, 1e-2])
@pytest.mark.parametrize("kind", ["ptsf", "esf"])
def test_held_command_is_safe_between_samples(plant, kind, dt):
    """h >= 0 at every 0.1 ms between the samples, for the PTSf (alpha
    saturated at 1/dt) and the ESf, with a nominal that drives through the
    sphere and into the table; the rows bind (the filter did work)."""
    kappa = chain_curvature_bound(plant, TOOL)
    # lambda: the plane's |dh/dp| = 1; the sphere's |dh/dp| = 2 |p - c| <= 2 m
    # (checked below on the run).
    lam = [2.0 * kappa * 1.0, kappa]
    schedule = (
        PrescribedTimeSchedule(T=3.0, c=1.2, mu2_max=1.0 / (1.2 * dt))
        if kind == "ptsf"
        else ExponentialSchedule(rho=4.0)
    )
    h, diag, sl, P, center = run_held(plant, schedule, dt, lam)
    assert np.max(np.linalg.norm(P - center, axis=1)) <= 1.0  # lambda's bound held
    assert h.min() >= 0.0
    assert np.all(diag[sl["qp_status"]] == QP_SOLVED)
    active = diag[sl["active"]]
    assert active[0].any() and active[1].any()  # both obstacles bound the command
    # Without the filter the same nominal goes through both.
    assert TwoTargetsPenetrates.checked(plant)


class TwoTargetsPenetrates:
    _result = None

    @classmethod
    def checked(cls, plant):
        if cls._result is None:
            nominal = TwoTargets()
            p_apex, p_low = tool_positions(plant, nominal.targets)
            sphere, table = (b.barrier for b in make_barriers(Scenario()))
            cls._result = sphere.value(p_apex) < 0 and table.value(p_low) < 0
        return cls._result


# A state near the table and a nominal found by a seeded search (400 random
# draws with 1 mm < h < 30 mm, 31 of which went below h = 0 without the margin).
Q_CURVED = np.array([0.0008132, 0.5083536, -0.5912797, 0.2883399, -1.4584144,
                     1.1021227, -2.9323471])  # fmt: skip
V_CURVED = np.array([-1.2728718, 3.3052460, 4.5794551, -0.1187642, 2.7068713,
                     1.7490877, -0.5504515])  # fmt: skip


def test_without_the_margin_a_held_command_goes_below_zero(plant):
    """alpha dt = 1 on the table's row: the continuous-time row (lambda = 0)
    lets h(q + s v) < 0 within the period; with lambda = kappa it stays >= 0."""
    dt = 0.02
    table = PlaneBarrier(normal=[0, 0, 1], offset_m=-0.05, name="table")
    rows = [PointBarrier(barrier=table, point=TOOL)]
    limits = (-np.full(7, 3.0), np.full(7, 3.0))

    def h_along(lam):
        dut = VelocitySafetyFilter(
            plant=plant,
            barriers=rows,
            schedule=ExponentialSchedule(rho=1.0 / dt),
            period_s=dt,
            curvature_bound=lam,
            velocity_limits=limits,
            positions_input=True,
        )
        v, _ = one_tick(dut, Q_CURVED, V_CURVED)
        s = np.linspace(0.0, dt, 201)
        P = tool_positions(plant, Q_CURVED + s[:, None] * v)
        return np.array([table.value(p) for p in P])

    h0 = h_along(0.0)
    assert 1e-3 < h0[0] < 0.03
    assert h0.min() < -0.1 * h0[0]
    assert h_along(chain_curvature_bound(plant, TOOL)).min() >= 0.0


# ---- fallback, joint limits, parameters -----------------------------------------


def test_infeasible_rows_stop_the_arm(plant):
    """A margin no v within the limits can meet: the QP fails, v = 0, which
    keeps every static row exactly (status 1)."""
    dut = VelocitySafetyFilter(
        plant=plant,
        barriers=make_barriers(Scenario()),
        schedule=ExponentialSchedule(rho=4.0),
        curvature_bound=1e4,
        velocity_limits=(-np.full(7, 0.1), np.full(7, 0.1)),
        positions_input=True,
    )
    v, diag = one_tick(dut, np.array(Q_START), np.ones(7))
    sl = dut.diagnostics_slices()
    assert np.all(v == 0.0)
    assert diag[sl["qp_status"]][0] == STOP_CERTIFIED
    assert diag[sl["qp_failures"]][0] == 1


@pytest.mark.parametrize("weights", [None, np.arange(1.0, 8.0)])
def test_relaxation_beats_the_stop_when_a_ball_approaches(plant, weights):
    """A ball coming at the tool faster than the acceleration bound lets the
    arm get away: the QP is infeasible, v = 0 does not meet the row either,
    and the relaxation moves away as far as the box allows (status 3).
    Weighted, the engine's relaxation works in u = W^(1/2) v, its box scaled
    alike: the least violation is at the same vertex of the box.

    For one row and the box |v_j| <= a dt, the least violation is at the
    box's vertex ``v_j = a dt sign(b_j)``: it violates the row by
    ``(lb - a dt ||b||_1) / ||b||``, less than the stop's ``lb / ||b||``.
    w2 does not move the tool (b_7 = 0): stage 2 sets it to v_nom's. One
    period later the ball is farther from the relaxed tool than from a
    stopped one."""
    ball = MovingSphereBarrier(radius_m=0.05, name="ball")
    dt, a = 1e-3, 2.0
    dut = VelocitySafetyFilter(
        plant=plant,
        barriers=[PointBarrier(barrier=ball, point=TOOL)],
        schedule=ExponentialSchedule(rho=1.0),
        period_s=dt,
        curvature_bound=0.0,  # the rows of CalcRows are the tick's (no margin)
        acceleration_limit=a,
        weights=weights,
        positions_input=True,
    )
    q = np.array(Q_START)
    p = tool_positions(plant, [q])[0]
    c, cdot = p + np.array([0.2, 0.0, 0.0]), np.array([-5.0, 0.0, 0.0])
    motion = {"ball": np.r_[c, cdot, np.zeros(3)]}
    v_nom = np.zeros(7)
    v_nom[6] = 0.5 * a * dt
    v, diag = one_tick(dut, q, v_nom, motion)
    sl = dut.diagnostics_slices()
    assert diag[sl["qp_status"]][0] == QP_RELAXED
    ctx = dut.CreateDefaultContext()
    dut.get_motion_input_port("ball").FixValue(ctx, motion["ball"])
    A, lb, _, _ = dut.CalcRows(0.0, q, ctx)
    b, step = A[0], a * dt
    assert abs(b[6]) < 1e-12 * np.abs(b).max()
    # At the vertex, up to stage 2's loosening of the row by the relaxation's
    # tolerance 1e-9 (1 + |lb / ||b|||) (twice, for the solvers' accuracy).
    norm = np.linalg.norm(b)
    tol = 2e-9 * (1 + abs(lb[0] / norm)) * norm
    assert np.all(np.abs(v) <= step * (1 + 1e-9))
    assert 0 <= step * np.abs(b).sum() - b @ v <= tol
    assert v[6] == pytest.approx(v_nom[6], rel=1e-6)
    relaxed, stop = (lb[0] - b @ v) / norm, lb[0] / norm
    assert 0 < relaxed < stop
    assert diag[sl["max_violation"]][0] == pytest.approx(relaxed, rel=1e-9)
    # One period on: the ball has moved; h along the relaxed command > stopped.
    dut.get_motion_input_port("ball").FixValue(ctx, np.r_[c + dt * cdot, cdot, [0] * 3])
    h_relaxed = dut.CalcRows(dt, q + dt * v, ctx)[2][0]
    A_next, _, h_stop, _ = dut.CalcRows(dt, q, ctx)
    h_stop = h_stop[0]
    assert h_relaxed - h_stop == pytest.approx(dt * (A_next[0] @ v), rel=1e-3)
    assert h_relaxed > h_stop


def test_stop_is_uncertified_when_no_velocity_changes_the_row(plant):
    """A ball coming at a point the joints do not move (the base): b = 0, no
    command helps, the relaxation is skipped and the stop is kept, without a
    guarantee (status 2)."""
    ball = MovingSphereBarrier(radius_m=0.05, name="ball")
    base = ControlPoint("base")
    dut = VelocitySafetyFilter(
        plant=plant,
        barriers=[PointBarrier(barrier=ball, point=base)],
        schedule=ExponentialSchedule(rho=1.0),
        positions_input=True,
    )
    motion = {"ball": np.r_[0.3, 0.0, 0.0, -5.0, 0.0, 0.0, np.zeros(3)]}
    v, diag = one_tick(dut, np.array(Q_START), np.ones(7), motion)
    assert np.all(v == 0.0)
    assert diag[dut.diagnostics_slices()["qp_status"]][0] == STOP_UNCERTIFIED


def test_joint_limit_rows_and_acceleration_bound(plant):
    """Joint-limit rows get no margin and bind exactly: at h = q_j - limit the
    command meets v_j >= -alpha h; the acceleration bound caps |v - v_prev|."""
    limit = Q_START[3] - 0.01
    dut = VelocitySafetyFilter(
        plant=plant,
        barriers=[JointLimitBarrier(joint="right_e1", side="lower", limit=limit)],
        schedule=ExponentialSchedule(rho=4.0),
        curvature_bound=100.0,
        positions_input=True,
        acceleration_limit=50.0,
        period_s=0.01,
    )
    v_nom = np.zeros(7)
    v_nom[3] = -1.0
    v, diag = one_tick(dut, np.array(Q_START), v_nom)
    sl = dut.diagnostics_slices()
    assert diag[sl["margin"]][0] == 0.0
    # v_prev = 0: |v_j| <= 50 * 0.01 = 0.5; the row asks v_3 >= -4 * 0.01.
    assert v[3] == pytest.approx(-0.04, rel=1e-9)
    bounded = VelocitySafetyFilter(
        plant=plant,
        barriers=[JointLimitBarrier(joint="right_e1", side="lower", limit=-0.05)],
        schedule=ExponentialSchedule(rho=4.0),
        positions_input=True,
        acceleration_limit=50.0,
        period_s=0.01,
    )
    v, _ = one_tick(bounded, np.array(Q_START), np.full(7, 2.0))
    np.testing.assert_allclose(v, 0.5, rtol=1e-9)


def test_weights_change_which_joint_moves(plant):
    """min (v - v_nom)' W (v - v_nom) s.t. b' v >= lb: v = v_nom + t W^-1 b,
    t = (lb - b' v_nom) / (b' W^-1 b) (closed form for one active row)."""
    table = PlaneBarrier(normal=[0, 0, 1], offset_m=-0.05, name="table")
    w = np.array([1.0, 2.0, 3.0, 0.5, 1.0, 4.0, 1.0])
    dut = VelocitySafetyFilter(
        plant=plant,
        barriers=[PointBarrier(barrier=table, point=TOOL)],
        schedule=ExponentialSchedule(rho=4.0),
        positions_input=True,
        weights=w,
    )
    q = np.array(Q_START)
    A, lb, _, _ = dut.CalcRows(0.0, q)
    b = A[0]
    v_nom = -0.3 * b / (b @ b)  # drives the tool down at 0.3 m/s
    v, _ = one_tick(dut, q, v_nom)
    t = (lb[0] - b @ v_nom) / (b @ (b / w))
    np.testing.assert_allclose(v, v_nom + t * b / w, rtol=1e-8, atol=1e-10)
    assert b @ v == pytest.approx(lb[0], rel=1e-8)


def test_obstacle_parameters_move_the_rows(plant):
    dut = VelocitySafetyFilter(
        plant=plant,
        barriers=make_barriers(Scenario()),
        schedule=ExponentialSchedule(rho=4.0),
        positions_input=True,
    )
    ctx = dut.CreateDefaultContext()
    q = np.array(Q_START)
    h_before = dut.CalcRows(0.0, q, ctx)[2]
    dut.SetObstacleParameters(ctx, "sphere0", radius_m=0.2)
    assert dut.GetObstacleParameters(ctx, "sphere0")["radius_m"] == 0.2
    h_after = dut.CalcRows(0.0, q, ctx)[2]
    assert h_after[0] == pytest.approx(h_before[0] - (0.2**2 - 0.15**2), rel=1e-12)
    assert h_after[1] == h_before[1]
    with pytest.raises(ConfigurationError, match="radius_m"):
        dut.SetObstacleParameters(ctx, "sphere0", radius_m=-1.0)


# ---- the default bound: computed for every row ---------------------------------


def default_rows(plant):
    """The study's sphere and table, a self-collision pair, a joint limit."""
    pair = SelfCollisionBarrier(
        point_a=TOOL, point_b=ControlPoint("right_upper_shoulder"), radius_m=0.2
    )
    joint = JointLimitBarrier(joint="right_e1", side="lower", limit=-1.0)
    return [*make_barriers(Scenario()), pair, joint]


def test_the_default_curvature_bound_is_computed_for_every_row(plant):
    """No curvature_bound: each row's lambda is row_curvature_bounds' (> 0
    but for the joint limit), in the filter, in AddVelocitySafetyFilter and
    in the rows' margin mu = (dt / 2) lambda v_max^2."""
    rows = default_rows(plant)
    lam = row_curvature_bounds(plant, rows)
    assert np.all(lam[:-1] > 0) and lam[-1] == 0.0
    schedule = ExponentialSchedule(rho=4.0)
    dut = VelocitySafetyFilter(plant=plant, barriers=rows, schedule=schedule)
    np.testing.assert_array_equal(dut.curvature_bounds, lam)
    q = np.array(Q_START)
    _, lb, h, e = dut.CalcRows(0.0, q)
    lo, hi = dut.velocity_limits
    mu = 0.5 * dut.period_s * lam * np.sum(np.maximum(lo**2, hi**2))
    np.testing.assert_allclose(lb, -4.0 * h - e + mu, rtol=1e-13, atol=1e-15)
    builder = DiagramBuilder()
    source = builder.AddSystem(ConstantVectorSource(np.zeros(7)))
    added = AddVelocitySafetyFilter(
        builder=builder,
        plant=plant,
        nominal_velocity=source.get_output_port(),
        barriers=rows,
        schedule=schedule,
        state=builder.AddSystem(ConstantVectorSource(q)).get_output_port(),
        positions_input=True,
    )
    np.testing.assert_array_equal(added.curvature_bounds, lam)
    # Given for some rows by label, computed for the others; 0 is allowed.
    given = VelocitySafetyFilter(
        plant=plant, barriers=rows, schedule=schedule, curvature_bound={"plane0": 0.0}
    )
    np.testing.assert_array_equal(given.curvature_bounds, np.r_[lam[0], 0, lam[2:]])
    assert (
        VelocitySafetyFilter(
            plant=plant, barriers=rows, schedule=schedule, curvature_bound=0.0
        ).curvature_bounds.max()
        == 0.0
    )


def test_chain_curvature_bound_is_the_point_bound():
    """One implementation: the exported name is point_curvature_bound."""
    assert chain_curvature_bound is point_curvature_bound


class Egg(Barrier):
    """A user's shape, h = |(p - c) / a|^2 - 1, with no gradient_bound."""

    def __init__(self, center_m, semi_axes_m):
        self.center_m = np.asarray(center_m, float)
        self.A2 = 1.0 / np.asarray(semi_axes_m, float) ** 2
        self.name = "egg"

    def value(self, p):
        d = p - self.center_m
        return float(d @ (self.A2 * d) - 1.0)

    def gradient(self, p):
        return 2.0 * self.A2 * (p - self.center_m)

    def hessian(self, p):
        return np.diag(2.0 * self.A2)

    def distance(self, p):
        return self.value(p)


class Mine:
    """A row of the user's own, with no curvature_bound(plant)."""

    label = "mine"

    def bind_row(self, plant, points):
        return None


def test_rows_with_no_computed_bound_fail_at_construction_naming_the_fix(plant):
    """A moving ball without a region, a user's shape without gradient_bound,
    a row of the user's own: ConfigurationError at construction (the filter
    and AddVelocitySafetyFilter), naming the row and the filter's options."""
    schedule = ExponentialSchedule(rho=4.0)
    table = make_barriers(Scenario())[1]
    moving = PointBarrier(
        barrier=MovingSphereBarrier(radius_m=0.05, name="ball"), point=TOOL
    )
    user = PointBarrier(barrier=Egg([0.5, 0, 0.3], [0.1, 0.2, 0.3]), point=TOOL)
    cases = (
        (moving, r"row 1 \(ball\).*obstacle_region_m=\(center_m, radius_m\)"),
        (user, r"row 1 \(egg.*\).*Egg.gradient_bound\(center_m"),
        (Mine(), r"row 1 \(mine\).*Mine.curvature_bound\(plant\)"),
    )
    for row, match in cases:
        match += r".*curvature_bound=\{label: lambda\}"
        with pytest.raises(ConfigurationError, match=match):
            VelocitySafetyFilter(plant=plant, barriers=[table, row], schedule=schedule)
        builder = DiagramBuilder()
        source = builder.AddSystem(ConstantVectorSource(np.zeros(7)))
        with pytest.raises(ConfigurationError, match=match):
            AddVelocitySafetyFilter(
                builder=builder,
                plant=plant,
                nominal_velocity=source.get_output_port(),
                barriers=[table, row],
                schedule=schedule,
            )
    # Each resolves with the option named.
    region = VelocitySafetyFilter(
        plant=plant,
        barriers=[table, moving],
        schedule=schedule,
        obstacle_region_m=([0.9, -0.5, 0.1], 0.5),
    )
    assert region.curvature_bounds[1] > 0
    for row in (user, Mine()):
        dut = VelocitySafetyFilter(
            plant=plant,
            barriers=[table, row],
            schedule=schedule,
            curvature_bound={row.label: 3.0},
        )
        assert dut.curvature_bounds[1] == 3.0
    with pytest.raises(ConfigurationError, match=r"given has \['tabel'\]"):
        VelocitySafetyFilter(
            plant=plant,
            barriers=[table],
            schedule=schedule,
            curvature_bound={"tabel": 1},
        )
    with pytest.raises(ConfigurationError, match=r"velocity_limits=\(lower, upper\)"):
        VelocitySafetyFilter(
            plant=plant,
            barriers=[table],
            schedule=schedule,
            velocity_limits=(np.full(7, -np.inf), np.full(7, np.inf)),
        )


# ---- errors ----------------------------------------------------------------------


def test_errors(plant):
    rows = make_barriers(Scenario())
    sched = PrescribedTimeSchedule(T=6.0, c=1.2, mu2_max=6.25)
    with pytest.raises(
        ConfigurationError, match=r"alpha dt <= 1.*mu2_max <= 1 / \(c dt\)"
    ):
        VelocitySafetyFilter(plant=plant, barriers=rows, schedule=sched, period_s=0.2)
    with pytest.raises(ConfigurationError, match="curvature_bound"):
        VelocitySafetyFilter(
            plant=plant, barriers=rows, schedule=sched, curvature_bound=[1.0]
        )
    with pytest.raises(ConfigurationError, match="velocity_limits"):
        VelocitySafetyFilter(
            plant=plant, barriers=rows, schedule=sched, velocity_limits=([0.0], [1.0])
        )
    with pytest.raises(ConfigurationError, match="lower limit must be <= 0"):
        VelocitySafetyFilter(
            plant=plant,
            barriers=rows,
            schedule=sched,
            velocity_limits=(np.full(7, 0.1), np.ones(7)),
        )
    with pytest.raises(ConfigurationError, match="acceleration_limit"):
        VelocitySafetyFilter(
            plant=plant, barriers=rows, schedule=sched, acceleration_limit=-1.0
        )
    dut = VelocitySafetyFilter(
        plant=plant, barriers=rows, schedule=sched, positions_input=True
    )
    q = np.array(Q_START)
    with pytest.raises(NonFiniteSignalError, match="nominal_velocity"):
        one_tick(dut, q, np.full(7, np.nan))
    inside = np.array(Q_APEX)  # the tool inside the sphere
    with pytest.raises(UnsafeInitialStateError, match="sphere0"):
        one_tick(dut, inside, np.zeros(7))


def test_add_forwards_every_option(plant):
    builder = DiagramBuilder()
    source = builder.AddSystem(ConstantVectorSource(np.zeros(7)))
    q_source = builder.AddSystem(ConstantVectorSource(np.array(Q_START)))
    dut = AddVelocitySafetyFilter(
        builder=builder,
        plant=plant,
        nominal_velocity=source.get_output_port(),
        barriers=make_barriers(Scenario()),
        schedule=ExponentialSchedule(rho=4.0),
        period_s=0.004,
        state=q_source.get_output_port(),
        positions_input=True,
        curvature_bound=2.0,
        velocity_limits=(-np.full(7, 0.5), np.full(7, 0.5)),
        acceleration_limit=3.0,
        weights=2.0,
    )
    assert dut.period_s == 0.004
    _lo, hi = dut.velocity_limits
    assert np.all(hi == 0.5)
    assert np.all(dut.curvature_bounds == 2.0)
    assert np.all(dut.acceleration_limit == 3.0)
    assert np.all(dut.weights == 2.0)
    builder.Build()


def test_every_filter_keyword_is_forwarded_with_its_default():
    """A new VelocitySafetyFilter keyword must be added to
    AddVelocitySafetyFilter (keyword-only, same name, same default) and to
    its FORWARDED_OPTIONS (or, set from its wiring, WIRED_OPTIONS)."""
    own = inspect.signature(VelocitySafetyFilter.__init__).parameters
    wired = inspect.signature(AddVelocitySafetyFilter).parameters
    assert set(own) - {"self", "plant", "barriers", "schedule", "period_s"} == set(
        FORWARDED_OPTIONS
    ) | set(WIRED_OPTIONS)
    assert not set(FORWARDED_OPTIONS) & set(WIRED_OPTIONS)
    assert not set(WIRED_OPTIONS) & set(wired)  # set by set_point, not given
    for key in (*FORWARDED_OPTIONS, "period_s"):
        assert own[key].kind is inspect.Parameter.KEYWORD_ONLY, key
        assert wired[key].kind is inspect.Parameter.KEYWORD_ONLY, key
        assert wired[key].default == own[key].default, key
    # The bound's default is "computed" (None), with the computation's options.
    assert own["curvature_bound"].default is None
    assert {"obstacle_region_m", "kinks"} <= set(FORWARDED_OPTIONS)


def test_state_input_reads_the_positions_only(plant):
    """``state`` (2n; its velocities unused) commands as ``positions`` does."""
    kw = dict(
        plant=plant,
        barriers=make_barriers(Scenario()),
        schedule=ExponentialSchedule(rho=4.0),
    )
    q = np.array(Q_START)
    b = VelocitySafetyFilter(**kw).CalcRows(0.0, q)[0][1]
    v_nom = -0.5 * b / (b @ b)  # down into the table at 0.5 m/s
    v_state, _ = one_tick(VelocitySafetyFilter(**kw), np.r_[q, np.ones(7)], v_nom)
    v_q, _ = one_tick(VelocitySafetyFilter(**kw, positions_input=True), q, v_nom)
    np.testing.assert_array_equal(v_state, v_q)
    assert not np.allclose(v_q, v_nom)  # a row binds


def test_kinematics_without_the_bias_acceleration_are_those_at_v_zero(plant):
    """``RobotTerms.Update(..., bias_acceleration=False)`` (the velocity
    filter's, at v = 0) gives the same P and J as the full update, and
    Jdot v = 0, which is the full update's at v = 0 (and not its value at
    another v, so a stale Jdot v would show)."""
    points = [ControlPoint(f) for f in ("right_tool", "right_wrist")]
    points.append(ControlPoint("right_wrist", (0.0, 0.05, 0.1)))
    full, lean = RobotTerms(plant, points), RobotTerms(plant, points)
    rng = np.random.default_rng(3)
    for q in rng.uniform(-1.0, 1.0, size=(5, 7)):
        lean.Update(q, rng.normal(size=7), dynamics=False)  # a stale Jdot v
        assert np.abs(lean.Jdot_v).max() > 1e-3
        lean.Update(q, np.zeros(7), dynamics=False, bias_acceleration=False)
        full.Update(q, np.zeros(7), dynamics=False)
        np.testing.assert_array_equal(lean.P, full.P)
        np.testing.assert_array_equal(lean.J, full.J)
        np.testing.assert_array_equal(lean.Jdot_v, 0.0)
        np.testing.assert_allclose(full.Jdot_v, 0.0, atol=1e-12)


def test_record_timing_gives_every_ticks_duration_and_phases(plant):
    """With record_timing, one duration per tick (the initialization's too),
    each the sum of its five phases; the acceleration bound reads the last
    command from the context's state, so a cloned context continues it."""
    dut = VelocitySafetyFilter(
        plant=plant,
        barriers=make_barriers(Scenario()),
        schedule=ExponentialSchedule(rho=4.0),
        positions_input=True,
        acceleration_limit=10.0,
        record_timing=True,
    )
    sim = Simulator(dut)
    ctx = sim.get_mutable_context()
    dut.get_state_input_port().FixValue(ctx, np.array(Q_START))
    dut.get_nominal_velocity_input_port().FixValue(ctx, np.full(7, 1.0))
    sim.AdvanceTo(4.5e-3)  # the initialization tick and 5 periodic ones
    durations = dut.tick_durations_s(ctx)
    phases = dut.tick_phases_s(ctx)
    assert durations.shape == (6,) and np.all(durations > 0)
    np.testing.assert_allclose(sum(phases.values()), durations, rtol=1e-9)
    # |v - v_prev| <= a dt per tick from v = 0: after 6 ticks, 6 a dt.
    v = dut.get_safe_velocity_output_port().Eval(ctx)
    np.testing.assert_allclose(v, np.full(7, 6 * 10.0 * 1e-3), rtol=1e-9)
    clone = ctx.Clone()
    step = dut.EvalUniquePeriodicDiscreteUpdate(clone).get_vector(0).value()
    np.testing.assert_allclose(step, np.full(7, 7 * 10.0 * 1e-3), rtol=1e-9)
    quiet = VelocitySafetyFilter(
        plant=plant,
        barriers=make_barriers(Scenario()),
        schedule=ExponentialSchedule(rho=4.0),
        positions_input=True,
    )
    with pytest.raises(ConfigurationError, match="record_timing=True"):
        quiet.tick_durations_s(quiet.CreateDefaultContext())
