"""Joint-limit barriers: the row's math, their construction, and a closed loop.

The closed loop drives a joint of the 4-dof arm towards a goal beyond its
guarded bound, with only joint-limit rows in the filter (no Jacobian at all),
under both schedules: the bound holds and the other joints still reach their
goals; without the filter the joint goes past it.
"""

import numpy as np
import pytest
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import AddMultibodyPlantSceneGraph, MultibodyPlant
from pydrake.systems.analysis import Simulator
from pydrake.systems.controllers import InverseDynamicsController
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource, LogVectorOutput

import ptsf_drake as ptsf
from ptsf_drake.baxter.model import JOINT_NAMES


def _add_arm4(plant):
    parser = Parser(plant)
    ptsf.ConfigureParser(parser)
    parser.AddModels(url="package://ptsf_drake/arm4.urdf")
    plant.Finalize()


@pytest.mark.parametrize("side, sigma", [("lower", 1.0), ("upper", -1.0)])
def test_row_is_the_second_order_cbf_condition(side, sigma):
    """b' nu - a == hddot + k1 hdot + k0 h with h = sigma (q_j - limit), in
    the filter's rows of the 4-dof arm, for random gains."""
    plant = MultibodyPlant(time_step=0.0)
    _add_arm4(plant)
    row = ptsf.JointLimitBarrier(joint="j3", side=side, limit=0.4)
    assert row.block_type.control_points(row) == ()  # needs no control point
    rng = np.random.default_rng(0)
    for _ in range(20):
        q, v, nu = rng.normal(size=(3, 4))
        schedule = ptsf.ExponentialSchedule(rho=rng.uniform(0.3, 5.0))
        k1, k0 = schedule.gains(0.0)
        dut = ptsf.SafetyFilter(plant=plant, barriers=[row], schedule=schedule)
        (b,), (a,), (h,), (hdot,) = dut.CalcRows(0.0, q, v)
        assert h == pytest.approx(sigma * (q[2] - 0.4))
        assert hdot == pytest.approx(sigma * v[2])
        hddot = sigma * nu[2]
        assert b @ nu - a == pytest.approx(hddot + k1 * hdot + k0 * h)
        np.testing.assert_array_equal(b, sigma * np.eye(4)[2])


def test_barriers_follow_the_models_limits():
    plant = ptsf.baxter.MakeBaxterPlant()
    rows = ptsf.joint_limit_barriers(plant, margin_rad=0.05)
    assert [r.label for r in rows] == [
        f"{j}:{side}" for j in JOINT_NAMES for side in ("lower", "upper")
    ]
    lo = plant.GetPositionLowerLimits()
    hi = plant.GetPositionUpperLimits()
    np.testing.assert_allclose([r.limit for r in rows[::2]], lo + 0.05)
    np.testing.assert_allclose([r.limit for r in rows[1::2]], hi - 0.05)
    # The elbow e1's range [-0.05, 2.618] (URDF).
    assert rows[6].limit == pytest.approx(-0.05 + 0.05)


def test_filter_rows_for_joint_limits_are_unit_rows():
    plant = ptsf.baxter.MakeBaxterPlant()
    rows = ptsf.joint_limit_barriers(plant, joints=["right_e1"])
    dut = ptsf.SafetyFilter(
        plant=plant, barriers=rows, schedule=ptsf.ExponentialSchedule(rho=2.0)
    )
    q = np.full(7, 0.3)
    v = np.linspace(-0.5, 0.5, 7)
    A, a, h, hdot = dut.CalcRows(0.0, q, v)
    np.testing.assert_array_equal(A[0], np.eye(7)[3])
    np.testing.assert_array_equal(A[1], -np.eye(7)[3])
    np.testing.assert_allclose(h, [0.3 + 0.05, 2.618 - 0.3])
    np.testing.assert_allclose(a, -6.0 * hdot - 8.0 * h)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"joints": ["elbow"]}, "joint='elbow' is not a joint"),
        ({"margin_rad": -0.1}, "margin_rad=-0.1 must be >= 0"),
        ({"margin_rad": 1.4}, "less than half of joint 'right_e1'"),
    ],
)
def test_bad_arguments_are_named(kwargs, match):
    with pytest.raises(ptsf.ConfigurationError, match=match):
        ptsf.joint_limit_barriers(ptsf.baxter.MakeBaxterPlant(), **kwargs)


def test_side_must_be_lower_or_upper():
    with pytest.raises(ptsf.ConfigurationError, match="side='above'"):
        ptsf.JointLimitBarrier(joint="j1", side="above", limit=0.0)


def _closed_loop(schedule, *, filtered=True, q0=(0.0, 0.3, 0.5, 0.0)):
    builder = DiagramBuilder()
    plant, _ = AddMultibodyPlantSceneGraph(builder, time_step=1e-3)
    _add_arm4(plant)
    plant.SetDefaultPositions(list(q0))
    controller = builder.AddSystem(
        InverseDynamicsController(
            plant,
            kp=[25.0] * 4,
            ki=[0.0] * 4,
            kd=[10.0] * 4,
            has_reference_acceleration=False,
        )
    )
    # j3's goal 2.45 lies beyond its guarded bound 2.5 - 0.2 = 2.3.
    q_goal = np.array([0.6, -0.4, 2.45, -0.5])
    goal = builder.AddSystem(ConstantVectorSource(np.concatenate([q_goal, [0] * 4])))
    builder.Connect(
        plant.get_state_output_port(), controller.get_input_port_estimated_state()
    )
    builder.Connect(goal.get_output_port(), controller.get_input_port_desired_state())
    tau = controller.get_output_port_generalized_force()
    if filtered:
        ptsf.AddSafetyFilter(
            builder=builder,
            plant=plant,
            nominal_torque=tau,
            barriers=ptsf.joint_limit_barriers(plant, margin_rad=0.2),
            schedule=schedule,
        )
    else:
        builder.Connect(tau, plant.get_actuation_input_port())
    log = LogVectorOutput(plant.get_state_output_port(), builder, 1e-3)
    simulator = Simulator(builder.Build())
    simulator.AdvanceTo(3.0)
    return log.FindLog(simulator.get_context()).data()[:4].T, q_goal


SCHEDULES = {
    "ptsf": ptsf.PrescribedTimeSchedule(T=2.0, c=2.0, mu2_max=6.25, blend=2.5),
    "esf": ptsf.ExponentialSchedule(rho=4.0),
}


def test_without_the_filter_the_joint_passes_its_bound():
    q, _ = _closed_loop(None, filtered=False)
    assert q[:, 2].max() > 2.4


@pytest.mark.slow  # a full closed loop per filter (3 s)
@pytest.mark.parametrize("name", sorted(SCHEDULES))
def test_the_filter_holds_the_bound_and_the_other_joints_converge(name):
    q, q_goal = _closed_loop(SCHEDULES[name])
    bound = 2.5 - 0.2
    # Sampled-data overshoot of a 1 ms hold stays far below a millimetre-radian.
    assert q[:, 2].max() <= bound + 5e-4
    assert q[-1, 2] == pytest.approx(bound, abs=2e-3)  # pressed against it
    others = [0, 1, 3]
    q_rest = q_goal[others] + _offsets_at_rest(q_goal, bound)
    np.testing.assert_allclose(q[-1, others], q_rest, atol=1e-4)


def _offsets_at_rest(q_goal, bound):
    """Where the other joints rest: the filter keeps their part of the
    acceleration the 1-ms plant realises from the nominal torque, ``(M + h
    D)^-1 M a`` with a = kp (q_goal - q) at rest (implicit damping, eqs.
    27-28), and j3's demand kp (q_goal_3 - bound), held off by its row,
    couples into them: the others rest where theirs vanish (3 mrad on j4)."""
    plant = MultibodyPlant(time_step=0.0)
    _add_arm4(plant)
    q = q_goal.copy()
    q[2] = bound
    terms = ptsf.RobotTerms(plant).Update(q, np.zeros(4))
    S = np.linalg.solve(terms.M + 1e-3 * np.diag(terms.damping), terms.M)
    others = [0, 1, 3]
    a3 = 25.0 * (q_goal[2] - bound)
    return np.linalg.solve(25.0 * S[np.ix_(others, others)], S[others, 2] * a3)


def test_an_initial_state_past_a_bound_is_refused():
    with pytest.raises(ptsf.UnsafeInitialStateError, match="j3:upper"):
        _closed_loop(SCHEDULES["esf"], q0=(0.0, 0.3, 2.4, 0.0))


def test_joint_limit_rows_on_an_unknown_joint_are_refused():
    plant = MultibodyPlant(0.0)
    _add_arm4(plant)
    with pytest.raises(ptsf.ConfigurationError, match="joint='right_e1'"):
        ptsf.SafetyFilter(
            plant=plant,
            barriers=[ptsf.JointLimitBarrier(joint="right_e1", side="lower", limit=0)],
            schedule=SCHEDULES["esf"],
        )


@pytest.mark.slow
def test_baxter_study_with_joint_limits_stops_w1_at_its_bound():
    """The scenario option: the reference's goal puts w1 past its guarded bound."""
    from ptsf_drake.baxter.scenario import Q_GOAL, Scenario
    from ptsf_drake.baxter.simulation import simulate

    goal = list(Q_GOAL)
    goal[5] = 2.05  # w1's limit is 2.094; the bound 2.094 - 0.1
    base = Scenario(spheres=[], planes=[], q_goal=goal, joint_limit_margin_rad=0.1)
    free = simulate(base)
    held = simulate(base.replace(joint_limits=True))
    assert free.q[:, 5].max() > 2.04
    assert len(held.barrier_names) == 14 and held.qp_failures == 0
    bound = 2.094 - 0.1
    assert held.q[:, 5].max() <= bound + 1e-4
    assert held.q[-1, 5] == pytest.approx(bound, abs=1e-3)
    # The other joints still track: only w1 is held back.
    others = [0, 1, 2, 3, 4, 6]
    np.testing.assert_allclose(held.q[-1, others], np.array(goal)[others], atol=2e-3)


def test_tick_meets_every_row_with_point_and_joint_rows_mixed():
    """The filter's tick (its workspace) against CalcRows (a fresh context),
    and the tick's torque meets every row."""
    from ptsf_drake.baxter.scenario import Q_START
    from ptsf_drake.tools.bench import FilterHarness

    plant = ptsf.baxter.MakeBaxterPlant()
    rows = [
        ptsf.PointBarrier(
            barrier=ptsf.SphereBarrier(center_m=[0.7, -0.42, 0.23], radius_m=0.15),
            point=ptsf.ControlPoint("right_tool"),
        ),
        *ptsf.joint_limit_barriers(
            plant, joints=["right_e1", "right_w1"], margin_rad=0.1
        ),
    ]
    schedule = ptsf.PrescribedTimeSchedule(T=6.0, c=1.2, mu2_max=6.25, blend=2.5)
    dut = ptsf.SafetyFilter(plant=plant, barriers=rows, schedule=schedule)
    harness = FilterHarness(dut)
    q = np.array(Q_START)
    q[3] = 0.1  # e1 0.15 rad above its guarded bound -0.05 + 0.1
    v = np.zeros(7)
    v[3] = -1.5  # ... and closing at 1.5 rad/s
    tau_nom = np.zeros(7)  # gravity would pull the arm down freely
    t = 1.0
    values = harness.Tick(t, q, v, tau_nom)
    diag = harness.diagnostics(values)
    A, a, h, hdot = dut.CalcRows(t, q, v)
    np.testing.assert_allclose(diag["h"], h, atol=1e-12)
    np.testing.assert_allclose(diag["hdot"], hdot, atol=1e-12)
    terms = ptsf.RobotTerms(plant).Update(q, v)
    nu = np.linalg.solve(terms.M, harness.safe_torque(values) - terms.bias)
    assert np.all(A @ nu - a >= -1e-6 * (1 + np.abs(a)))
    assert diag["active"][1] > 0.5  # the e1 lower bound binds and brakes it
    assert nu[3] > 0
