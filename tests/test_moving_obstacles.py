"""Moving obstacles: the row against finite differences along a trajectory, and
the motion input port."""

import numpy as np
import pytest
from conftest import make_planar_arm
from pydrake.systems.analysis import Simulator
from pydrake.systems.controllers import InverseDynamicsController
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import LogVectorOutput, TrajectorySource
from pydrake.trajectories import PiecewisePolynomial

from ptsf_drake.barriers import (
    BoxBarrier,
    MovingBarrier,
    MovingSphereBarrier,
    PointBarrier,
    SphereBarrier,
    whole_arm_barriers,
)
from ptsf_drake.errors import ConfigurationError, NonFiniteSignalError
from ptsf_drake.robot_terms import ControlPoint, RobotTerms
from ptsf_drake.safety_filter import SafetyFilter
from ptsf_drake.schedules import ExponentialSchedule, PrescribedTimeSchedule
from ptsf_drake.testing import FilterHarness
from ptsf_drake.wiring import AddSafetyFilter

TIP = ControlPoint(frame="tip")
ELBOW = ControlPoint(frame="link2")


def _motion(c0, cd, cdd, tau):
    """c, cdot, cddot of the parabola c(tau) = c0 + cd tau + cdd tau^2 / 2."""
    return np.concatenate([c0 + cd * tau + 0.5 * cdd * tau * tau, cd + cdd * tau, cdd])


def _h(terms, shape, q, v, w, c0, cd, cdd, tau):
    """h(p(q(tau)) - c(tau)) with q(tau) = q + v tau + w tau^2 / 2."""
    qt = q + v * tau + 0.5 * w * tau * tau
    p = terms.Update(qt, np.zeros_like(q), dynamics=False).points[0].p
    return shape.value(p - _motion(c0, cd, cdd, tau)[:3])


@pytest.mark.parametrize(
    "obstacle",
    [
        MovingSphereBarrier(radius_m=0.12, name="ball"),
        MovingSphereBarrier(radius_m=0.08, name="ball").inflated(0.03),
        MovingBarrier(
            shape=BoxBarrier(
                center_m=[0.02, 0.0, -0.01],
                half_extents_m=[0.1, 0.15, 0.08],
                clearance_m=0.02,
                smoothing_m=0.03,
            ),
            name="crate",
        ),
    ],
    ids=["sphere", "inflated sphere", "box"],
)
def test_row_matches_finite_differences_with_robot_and_obstacle_moving(
    planar_arm, obstacle
):
    """h, hdot and the row b' w - a = hddot + k1 hdot + k0 h along a curve of
    the arm and a parabola of the obstacle, both through the tick's state."""
    rng = np.random.default_rng(5)
    dut = SafetyFilter(
        plant=planar_arm,
        barriers=[PointBarrier(barrier=obstacle, point=TIP)],
        schedule=PrescribedTimeSchedule(T=6.0, c=1.2, mu2_max=6.25, blend=2.5),
    )
    context = dut.CreateDefaultContext()
    port = dut.get_motion_input_port(obstacle.name)
    assert port.get_name() == f"{obstacle.name}_motion" and port.size() == 9
    fd = RobotTerms(planar_arm, [TIP])
    eps = 1e-4
    for t in (1.0, 4.5):
        k1, k0 = dut.schedule.gains(t)
        for _ in range(6):
            q, v, w = rng.uniform(-2, 2, 2), rng.normal(size=2), rng.normal(size=2)
            p = fd.Update(q, v, dynamics=False).points[0].p
            c0 = p + rng.normal(scale=0.3, size=3)
            cd, cdd = rng.normal(size=3), rng.normal(size=3)
            port.FixValue(context, _motion(c0, cd, cdd, 0.0))
            A, a, h, hdot = (x[0] for x in dut.CalcRows(t, q, v, context))
            args = (fd, obstacle, q, v, w, c0, cd, cdd)
            hp, h0, hm = (_h(*args, tau) for tau in (eps, 0.0, -eps))
            hdot_fd = (hp - hm) / (2 * eps)
            hddot_fd = (hp - 2 * h0 + hm) / eps**2
            assert h == pytest.approx(h0, abs=1e-12)
            assert hdot == pytest.approx(hdot_fd, rel=1e-6, abs=1e-8)
            lhs = hddot_fd + k1 * hdot_fd + k0 * h0
            assert A @ w - a == pytest.approx(lhs, rel=1e-4, abs=1e-5)


def test_sphere_row_is_the_closed_form_of_the_moving_centre(planar_arm):
    """hdot = 2 (p - c)'(J v - cdot) and hddot = 2 |J v - cdot|^2 + 2 (p - c)'
    (J nu + Jdot v - cddot), term by term."""
    R = 0.1
    dut = SafetyFilter(
        plant=planar_arm,
        barriers=[PointBarrier(barrier=MovingSphereBarrier(radius_m=R), point=TIP)],
        schedule=ExponentialSchedule(rho=2.0),
    )
    context = dut.CreateDefaultContext()
    q, v, nu = np.array([0.4, -0.9]), np.array([0.7, -1.1]), np.array([2.0, 1.0])
    motion = np.array([0.5, 0.1, 0.4, -0.3, 0.2, 0.5, 1.0, -2.0, 0.3])
    dut.get_motion_input_port("moving_sphere").FixValue(context, motion)
    A, a, h, hdot = (x[0] for x in dut.CalcRows(0.0, q, v, context))
    kin = RobotTerms(planar_arm, [TIP]).Update(q, v, dynamics=False).points[0]
    c, cdot, cddot = motion[:3], motion[3:6], motion[6:]
    r, rdot = kin.p - c, kin.J @ v - cdot
    assert h == pytest.approx(r @ r - R * R, abs=1e-14)
    assert hdot == pytest.approx(2 * r @ rdot, abs=1e-13)
    hddot = 2 * rdot @ rdot + 2 * r @ (kin.J @ nu + kin.Jdot_v - cddot)
    k1, k0 = dut.schedule.gains(0.0)
    assert A @ nu - a == pytest.approx(hddot + k1 * hdot + k0 * h, abs=1e-12)


def test_rows_of_one_obstacle_share_its_port(planar_arm):
    ball = MovingSphereBarrier(radius_m=0.05, name="ball")
    table = SphereBarrier(center_m=[0.0, 0.0, -1.0], radius_m=0.1, name="post")
    dut = SafetyFilter(
        plant=planar_arm,
        barriers=whole_arm_barriers([ball, table], [TIP, ELBOW], radii_m=[0.0, 0.04]),
        schedule=ExponentialSchedule(rho=2.0),
    )
    names = [dut.get_input_port(i).get_name() for i in range(dut.num_input_ports())]
    assert names.count("ball_motion") == 1
    assert [n for n in names if n.endswith("_motion")] == ["ball_motion"]
    context = dut.CreateDefaultContext()
    c = np.array([0.3, 0.0, 0.2])
    dut.get_motion_input_port("ball").FixValue(context, np.r_[c, np.zeros(6)])
    q = np.array([0.2, 0.3])
    _, _, h, _ = dut.CalcRows(0.0, q, np.zeros(2), context)
    fk = RobotTerms(planar_arm, [TIP, ELBOW]).Update(q, np.zeros(2), dynamics=False)
    for i, (kin, R) in enumerate(zip(fk.points, (0.05, 0.09), strict=True)):
        assert h[i] == pytest.approx(np.sum((kin.p - c) ** 2) - R * R, abs=1e-14)
    with pytest.raises(ConfigurationError, match="'post' is not a moving obstacle"):
        dut.get_motion_input_port("post")


def _harness(planar_arm):
    dut = SafetyFilter(
        plant=planar_arm,
        barriers=[PointBarrier(barrier=MovingSphereBarrier(radius_m=0.1), point=TIP)],
        schedule=ExponentialSchedule(rho=2.0),
    )
    return dut, FilterHarness(dut)


def test_a_non_finite_motion_names_the_port(planar_arm):
    dut, harness = _harness(planar_arm)
    bad = np.array([2.0, 0.0, 0.0, np.nan, 0.0, 0.0, 0.0, 0.0, 0.0])
    dut.get_motion_input_port("moving_sphere").FixValue(harness.context, bad)
    with pytest.raises(NonFiniteSignalError, match="'moving_sphere_motion'"):
        harness.Tick(0.1, np.zeros(2), np.zeros(2), np.zeros(2))


def test_an_unconnected_motion_port_is_named_at_initialization(planar_arm):
    dut, harness = _harness(planar_arm)
    dut.get_state_input_port().FixValue(harness.context, np.zeros(4))
    dut.get_nominal_torque_input_port().FixValue(harness.context, np.zeros(2))
    with pytest.raises(ConfigurationError, match="'moving_sphere_motion' is not"):
        Simulator(dut, harness.context).Initialize()
    with pytest.raises(ConfigurationError, match="needs the filter's context"):
        dut.CalcRows(0.0, np.zeros(2), np.zeros(2))


def test_a_trajectory_source_drives_the_ball_past_the_arm(planar_arm):
    """Closed loop on the planar arm held still by its nominal torque: a ball
    thrown at the tip in the arm's plane, 3 cm off its line. Unfiltered it
    passes through the tip; filtered, the tip steps aside and the distance
    stays >= 0 while the ball passes."""
    R = 0.08
    q0 = np.array([0.5, 0.6])
    tip0 = RobotTerms(planar_arm, [TIP]).Update(q0, np.zeros(2), dynamics=False)
    p0 = tip0.points[0].p
    start = p0 + np.array([-0.6, 0.0, 0.03])
    path = PiecewisePolynomial.FirstOrderHold(
        [0.0, 3.0], np.column_stack([start, start + np.array([1.2, 0.0, 0.0])])
    )

    def run(filtered):
        builder = DiagramBuilder()
        plant = builder.AddSystem(make_planar_arm(time_step=1e-3))
        plant.SetDefaultPositions(q0)
        ctrl = builder.AddSystem(
            InverseDynamicsController(
                make_planar_arm(), [25.0] * 2, [0.0] * 2, [10.0] * 2, False
            )
        )
        builder.Connect(
            plant.get_state_output_port(), ctrl.get_input_port_estimated_state()
        )
        goal = builder.AddSystem(TrajectorySource(PiecewisePolynomial(np.r_[q0, 0, 0])))
        builder.Connect(goal.get_output_port(), ctrl.get_input_port_desired_state())
        ball = builder.AddSystem(TrajectorySource(path, output_derivative_order=2))
        if filtered:
            dut = AddSafetyFilter(
                builder=builder,
                plant=plant,
                nominal_torque=ctrl.get_output_port_generalized_force(),
                barriers=[
                    PointBarrier(barrier=MovingSphereBarrier(radius_m=R), point=TIP)
                ],
                schedule=ExponentialSchedule(rho=6.0),
            )
            builder.Connect(
                ball.get_output_port(), dut.get_motion_input_port("moving_sphere")
            )
        else:
            builder.Connect(
                ctrl.get_output_port_generalized_force(),
                plant.get_actuation_input_port(),
            )
        state = LogVectorOutput(plant.get_state_output_port(), builder, 1e-3)
        diagram = builder.Build()
        simulator = Simulator(diagram)
        simulator.AdvanceTo(3.0)
        log = state.FindLog(simulator.get_context())
        fk = RobotTerms(planar_arm, [TIP])
        return np.array(
            [
                np.linalg.norm(
                    fk.Update(x[:2], np.zeros(2), dynamics=False).points[0].p
                    - path.value(t).ravel()
                )
                - R
                for t, x in zip(log.sample_times(), log.data().T, strict=True)
            ]
        )

    assert run(filtered=False).min() < -0.04  # the ball passes through the tip
    assert run(filtered=True).min() > -5e-4  # 5.9 mm here
