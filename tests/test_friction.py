"""Joint Coulomb friction (ptsf_drake/friction.py) against the physics.

- The torque is ``-F_c tanh(v / v_s)``: opposite to v, at most F_c, within
  0.5 % of F_c beyond 3 v_s, linear with slope F_c / v_s near 0.
- A free 1-dof turntable (no gravity torque, no damping) released at v0
  decelerates at F_c / I and stops at ``I v0 / F_c`` (continuous plant).
- On the planar arm under gravity the energy lost equals the work of the
  friction and damping torques.
- On a discrete plant the stated floor of v_s separates a monotone stop from
  the chatter at ``+-h F_c / (2 m + h D)``.
"""

import numpy as np
import pytest
from conftest import add_planar_arm
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import MultibodyPlant
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import LogVectorOutput

from ptsf_drake.baxter.model import MakeBaxterPlant
from ptsf_drake.baxter.scenario import Q_START
from ptsf_drake.errors import ConfigurationError
from ptsf_drake.friction import JointFriction, velocity_scale_floor

INERTIA = 0.02  # kg m^2 about the joint axis

TURNTABLE_URDF = f"""<?xml version="1.0"?>
<robot name="turntable">
  <link name="world"/>
  <link name="disc">
    <inertial><origin xyz="0 0 0"/><mass value="1.0"/>
      <inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="{INERTIA}"/>
    </inertial>
  </link>
  <joint name="spin" type="revolute">
    <parent link="world"/><child link="disc"/>
    <axis xyz="0 0 1"/>
    <limit lower="-100" upper="100" effort="100" velocity="100"/>
    <dynamics damping="{{damping}}"/>
  </joint>
</robot>
"""


def test_torque_is_the_smoothed_coulomb_law(rng):
    F_c, v_s = np.array([0.5, 1.0, 0.2]), np.array([0.01, 0.02, 0.05])
    dut = JointFriction(
        num_positions=3, num_velocities=3, friction_nm=F_c, velocity_scale_rad_s=v_s
    )
    context = dut.CreateDefaultContext()
    for _ in range(20):
        v = rng.uniform(-0.3, 0.3, 3)
        q = rng.uniform(-1, 1, 3)
        dut.get_state_input_port().FixValue(context, np.r_[q, v])
        tau = dut.get_friction_torque_output_port().Eval(context)
        np.testing.assert_allclose(tau, -F_c * np.tanh(v / v_s), rtol=1e-14)
        assert np.all(tau * v <= 0.0) and np.all(np.abs(tau) <= F_c)
        fast = np.abs(v) >= 3 * v_s
        assert np.all(np.abs(tau[fast]) >= 0.995 * F_c[fast])
    # Near zero: linear, slope F_c / v_s; q does not matter.
    dut.get_state_input_port().FixValue(context, np.r_[5.0, -3.0, 1.0, 1e-6 * v_s])
    np.testing.assert_allclose(
        dut.get_friction_torque_output_port().Eval(context), -1e-6 * F_c, rtol=1e-9
    )


def turntable(time_step, damping=0.0):
    plant = MultibodyPlant(time_step=time_step)
    Parser(plant).AddModelsFromString(TURNTABLE_URDF.format(damping=damping), "urdf")
    plant.Finalize()
    return plant


def spin_down(plant, *, F_c, v_s, v0, duration_s, period_s=1e-3):
    builder = DiagramBuilder()
    builder.AddSystem(plant)
    dut = builder.AddSystem(
        JointFriction(
            num_positions=1, num_velocities=1, friction_nm=F_c, velocity_scale_rad_s=v_s
        )
    )
    builder.Connect(plant.get_state_output_port(), dut.get_state_input_port())
    builder.Connect(
        dut.get_friction_torque_output_port(),
        plant.get_applied_generalized_force_input_port(),
    )
    log = LogVectorOutput(plant.get_state_output_port(), builder, period_s)
    simulator = Simulator(builder.Build())
    ctx = plant.GetMyMutableContextFromRoot(simulator.get_mutable_context())
    plant.SetVelocities(ctx, [v0])
    if plant.time_step() == 0.0:
        simulator.get_mutable_integrator().set_target_accuracy(1e-9)
    simulator.AdvanceTo(duration_s)
    data = log.FindLog(simulator.get_context())
    return data.sample_times(), data.data()[1]


def test_free_joint_decelerates_at_friction_over_inertia():
    F_c, v0, v_s = 0.4, 2.0, 0.005
    t, v = spin_down(turntable(0.0), F_c=F_c, v_s=v_s, v0=v0, duration_s=0.15)
    t_stop = INERTIA * v0 / F_c  # 0.1 s
    sliding = v > 3 * v_s
    # While sliding the deceleration is F_c / I within tanh's 0.5 %.
    decel = -np.diff(v[sliding]) / np.diff(t[sliding])
    np.testing.assert_allclose(decel, F_c / INERTIA, rtol=5e-3)
    np.testing.assert_allclose(
        v[sliding], v0 - F_c / INERTIA * t[sliding], atol=0.005 * v0
    )
    # It stops at I v0 / F_c (within the time the last 3 v_s take) and stays.
    assert abs(t[np.argmax(v < 3 * v_s)] - t_stop) < 3 * v_s * INERTIA / F_c + 1e-3
    assert np.all(np.abs(v[t > t_stop + 0.02]) < v_s)


@pytest.mark.slow  # a long friction run (4 s)
def test_energy_lost_is_the_work_of_friction_and_damping():
    plant = MultibodyPlant(time_step=0.0)
    add_planar_arm(plant)
    plant.Finalize()
    F_c, v_s, damping = np.array([0.3, 0.2]), 0.05, 0.1  # the URDF's damping
    builder = DiagramBuilder()
    builder.AddSystem(plant)
    dut = builder.AddSystem(
        JointFriction(
            num_positions=2, num_velocities=2, friction_nm=F_c, velocity_scale_rad_s=v_s
        )
    )
    builder.Connect(plant.get_state_output_port(), dut.get_state_input_port())
    builder.Connect(
        dut.get_friction_torque_output_port(),
        plant.get_applied_generalized_force_input_port(),
    )
    h = 1e-4
    log = LogVectorOutput(plant.get_state_output_port(), builder, h)
    simulator = Simulator(builder.Build())
    simulator.get_mutable_integrator().set_target_accuracy(1e-10)
    root = simulator.get_mutable_context()
    ctx = plant.GetMyMutableContextFromRoot(root)
    plant.SetPositions(ctx, [1.0, -0.5])  # released from rest, under gravity

    def energy():
        return plant.CalcKineticEnergy(ctx) + plant.CalcPotentialEnergy(ctx)

    E0 = energy()
    simulator.AdvanceTo(1.0)
    E1 = energy()
    x = log.FindLog(simulator.get_context()).data().T
    v = x[:, 2:]
    power = np.sum(-F_c * np.tanh(v / v_s) * v - damping * v * v, axis=1)
    work = np.sum(0.5 * (power[1:] + power[:-1])) * h  # trapezoid
    assert work < -0.1  # friction and damping really dissipate here
    np.testing.assert_allclose(E1 - E0, work, rtol=2e-3)


@pytest.mark.parametrize("ratio", [1.2, 0.2])
def test_discrete_plant_floor_separates_stop_from_chatter(ratio):
    """v+ = (m - h F_c / v_s) / (m + h D) v near 0: monotone above the floor
    h F_c / m, chatter at +-h F_c / (2 m + h D) well below it."""
    h, F_c, damping = 1e-3, 0.5, 0.7
    plant = turntable(h, damping)
    (floor,) = velocity_scale_floor(plant=plant, friction_nm=F_c, time_step_s=h)
    assert floor == pytest.approx(h * F_c / INERTIA, rel=1e-12)
    _, v = spin_down(plant, F_c=F_c, v_s=ratio * floor, v0=0.3, duration_s=0.2)
    tail = v[-50:]
    if ratio > 1:
        assert np.all(np.diff(v) <= 0) and np.all(v >= 0)  # never reverses
        assert np.abs(tail).max() < 1e-6
    else:
        amplitude = h * F_c / (2 * INERTIA + h * damping)
        assert np.all(np.sign(tail[1:]) == -np.sign(tail[:-1]))  # every step
        np.testing.assert_allclose(np.abs(tail), amplitude, rtol=0.05)


def test_baxter_floor_is_set_by_the_light_wrist():
    floor = velocity_scale_floor(
        plant=MakeBaxterPlant(), friction_nm=0.5, time_step_s=1e-3, q=Q_START
    )
    assert np.all(floor[:4] < 0.01) and np.all(floor[4:6] > 0.01)
    assert floor[6] > 0.5  # w2: m = 5.5e-4 kg m^2


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"friction_nm": -0.1}, r"friction_nm=-0.1 must be finite and >= 0"),
        ({"friction_nm": [0.1, np.nan]}, "friction_nm="),
        ({"friction_nm": [0.1, 0.2, 0.3]}, "one number or 2"),
        ({"friction_nm": "x"}, "must be a number"),
        ({"friction_nm": 0.1, "velocity_scale_rad_s": 0.0}, r"must be finite and > 0"),
        ({"friction_nm": 0.1, "velocity_scale_rad_s": np.inf}, "velocity_scale"),
        ({"friction_nm": 0.1, "num_velocities": -1}, "num_velocities=-1"),
    ],
)
def test_bad_parameters_are_refused_naming_the_value(kwargs, message):
    args = {"num_positions": 2, "num_velocities": 2, **kwargs}
    with pytest.raises(ConfigurationError, match=message):
        JointFriction(**args)


def test_bad_floor_arguments_are_refused():
    with pytest.raises(ConfigurationError, match="time_step_s=0"):
        velocity_scale_floor(plant=turntable(0.0), friction_nm=0.1, time_step_s=0)
