"""The parabolic reference: smoothness, the waypoints and the table."""

import numpy as np
import pytest

from ptsf_drake.baxter.model import TOOL_FRAME, MakeBaxterPlant
from ptsf_drake.baxter.scenario import Q_APEX, Q_GOAL, Q_START, Scenario
from ptsf_drake.reference import ParabolicReference, phase
from ptsf_drake.robot_terms import ControlPoint, RobotTerms

T = 6.0


@pytest.fixture(scope="module")
def dut():
    return ParabolicReference(
        q_start=Q_START, q_apex=Q_APEX, q_goal=Q_GOAL, duration_s=T
    )


def test_derivatives_match_finite_differences(dut):
    eps = 1e-5
    for t in np.linspace(0.05, 5.95, 37):
        _q0, v0, a0, j0 = dut.Evaluate(t)
        qp, vp, ap, _ = dut.Evaluate(t + eps)
        qm, vm, am, _ = dut.Evaluate(t - eps)
        np.testing.assert_allclose((qp - qm) / (2 * eps), v0, atol=1e-8)
        np.testing.assert_allclose((vp - vm) / (2 * eps), a0, atol=1e-7)
        np.testing.assert_allclose((ap - am) / (2 * eps), j0, atol=1e-6)


def test_rest_to_rest_and_C3_at_the_ends(dut):
    for t in (0.0, T):
        _, v, a, j = dut.Evaluate(t)
        np.testing.assert_array_equal(v, 0.0)
        np.testing.assert_array_equal(a, 0.0)
        np.testing.assert_array_equal(j, 0.0)
    # Approaching the ends, velocity, acceleration and jerk go to zero
    # continuously (C3), not just at the end points.
    for t0, sign in ((0.0, 1.0), (T, -1.0)):
        j_far = np.max(np.abs(dut.Evaluate(t0 + sign * 1e-2)[3]))
        j_near = np.max(np.abs(dut.Evaluate(t0 + sign * 1e-3)[3]))
        assert j_near < 0.15 * j_far  # jerk vanishes linearly at the ends


def test_waypoints_and_phase(dut):
    np.testing.assert_allclose(dut.Evaluate(0.0)[0], Q_START)
    np.testing.assert_allclose(dut.Evaluate(T / 2)[0], Q_APEX, atol=1e-12)
    np.testing.assert_allclose(dut.Evaluate(T)[0], Q_GOAL)
    np.testing.assert_allclose(dut.Evaluate(T + 1.0)[0], Q_GOAL)
    s = [phase(t, T)[0] for t in np.linspace(0, T, 200)]
    assert np.all(np.diff(s) >= 0)


def test_tool_path_rises_turns_and_lands_on_the_table(dut):
    terms = RobotTerms(MakeBaxterPlant(), [ControlPoint(frame=TOOL_FRAME)])
    scenario = Scenario()

    def tool(q):
        return terms.Update(q, np.zeros(7), dynamics=False).points[0].p

    np.testing.assert_allclose(tool(dut.Evaluate(0)[0]), [0.60, -0.70, 0.00], atol=1e-4)
    np.testing.assert_allclose(
        tool(dut.Evaluate(T / 2)[0]), [0.68, -0.43, 0.20], atol=1e-4
    )
    np.testing.assert_allclose(
        tool(dut.Evaluate(T)[0]), [0.75, -0.15, -0.05], atol=1e-4
    )
    z = np.array([tool(dut.Evaluate(t)[0])[2] for t in np.linspace(0, T, 241)])
    table = scenario.planes[0].offset_m
    assert z.max() == pytest.approx(0.20, abs=0.005)
    assert np.all(z >= table - 1e-4)  # the reference never goes through the table
    # The reference passes through the sphere (it is in the way).
    c, R = np.array(scenario.spheres[0].center_m), scenario.spheres[0].radius_m
    d = [
        np.linalg.norm(tool(dut.Evaluate(t)[0]) - c) - R for t in np.linspace(0, T, 241)
    ]
    assert min(d) < -0.1


def test_output_ports(dut):
    context = dut.CreateDefaultContext()
    context.SetTime(2.0)
    q, v, a, _ = dut.Evaluate(2.0)
    np.testing.assert_array_equal(dut.get_q_desired_output_port().Eval(context), q)
    np.testing.assert_array_equal(dut.get_v_desired_output_port().Eval(context), v)
    np.testing.assert_array_equal(dut.get_vdot_desired_output_port().Eval(context), a)


def test_the_stacked_port_is_the_three_ports(dut):
    """``desired`` is (q_desired, v_desired, vdot_desired), bit for bit, before
    0, during the task, at T/2 and after T."""
    context = dut.CreateDefaultContext()
    for t in (0.0, 0.37, 1.9, T / 2, 4.41, T, T + 1.0):
        context.SetTime(t)
        stacked = dut.get_desired_output_port().Eval(context)
        np.testing.assert_array_equal(
            stacked,
            np.concatenate(
                [
                    dut.get_q_desired_output_port().Eval(context),
                    dut.get_v_desired_output_port().Eval(context),
                    dut.get_vdot_desired_output_port().Eval(context),
                ]
            ),
        )


def test_the_nominal_reads_the_stacked_port_as_the_three():
    """PrescribedTimeController with ``desired`` connected gives the torque and
    the acceleration of the three inputs, bit for bit; the three are then not
    read."""
    from ptsf_drake.baxter.diagram import MakeControllerPlant, make_nominal_schedule
    from ptsf_drake.nominal import PrescribedTimeController

    plant = MakeControllerPlant()
    scenario = Scenario()
    three = PrescribedTimeController(
        plant=plant, schedule=make_nominal_schedule(scenario)
    )
    stacked = PrescribedTimeController(
        plant=plant, schedule=make_nominal_schedule(scenario)
    )
    ref = ParabolicReference(q_start=Q_START, q_apex=Q_APEX, q_goal=Q_GOAL)
    rng = np.random.default_rng(7)
    c3, cs = three.CreateDefaultContext(), stacked.CreateDefaultContext()
    for t in (0.1, 2.2, 3.7, 5.9):
        q_d, v_d, vdot_d, _ = ref.Evaluate(t)
        x = np.concatenate(
            [q_d + 0.05 * rng.standard_normal(7), rng.standard_normal(7)]
        )
        for context in (c3, cs):
            context.SetTime(t)
        three.get_state_input_port().FixValue(c3, x)
        three.GetInputPort("q_desired").FixValue(c3, q_d)
        three.GetInputPort("v_desired").FixValue(c3, v_d)
        three.GetInputPort("vdot_desired").FixValue(c3, vdot_d)
        stacked.get_state_input_port().FixValue(cs, x)
        stacked.get_desired_input_port().FixValue(
            cs, np.concatenate([q_d, v_d, vdot_d])
        )
        for name in ("q_desired", "v_desired", "vdot_desired"):  # not read
            stacked.GetInputPort(name).FixValue(cs, np.full(7, np.nan))
        for port in ("torque", "acceleration"):
            np.testing.assert_array_equal(
                stacked.GetOutputPort(port).Eval(cs), three.GetOutputPort(port).Eval(c3)
            )
