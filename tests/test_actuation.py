"""A plant whose actuators are not in joint order (actuation matrix B != I).

A user's URDF need not declare its transmissions in joint order: Drake's B
is then a permutation, and the filter must use it in eq. 27 (``B tau_nom``),
eq. 28 (``B^-1 M``), the torque limits (one per actuator, in actuator order)
and the clip, and the observer in its residual (``B u``). The arm below has
three joints whose actuators are declared in the order (elbow, wrist,
shoulder): a 3-cycle, so that B, B' = B^-1 and I all differ. Drake's B has
no gear ratio in it (a JointActuator's gear ratio only reflects its rotor
inertia into M, which the shoulder's actuator does here).

Every check is on the real arm: the acceleration that Drake's own forward
dynamics gives for the commanded torque on the plant's actuation input.
"""

import numpy as np
import pytest
import test_disturbance
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import MultibodyPlant
from test_disturbance import H, HeldTorque, run_loop

from ptsf_drake.barriers import JointLimitBarrier, PlaneBarrier, PointBarrier
from ptsf_drake.baxter.diagram import make_filter_schedule
from ptsf_drake.baxter.scenario import Scenario
from ptsf_drake.robot_terms import ControlPoint, RobotTerms
from ptsf_drake.safety_filter import (
    QP_FAILED_UNCERTIFIED_FALLBACK,
    QP_SOLVED,
    SafetyFilter,
)
from ptsf_drake.testing import FilterHarness

_LINK = """
  <link name="{name}">
    <inertial><origin xyz="0 0 {c}"/><mass value="{m}"/>
      <inertia ixx="{i}" ixy="0" ixz="0" iyy="{i}" iyz="0" izz="0.001"/>
    </inertial>
  </link>"""
_JOINT = """
  <joint name="{name}" type="revolute">
    <parent link="{parent}"/><child link="{child}"/>
    <origin xyz="0 0 {z}"/><axis xyz="0 1 0"/>
    <limit lower="-3" upper="3" effort="1000" velocity="10"/>
    <dynamics damping="0.1"/>
  </joint>"""
_TRANSMISSION = """
  <transmission type="SimpleTransmission" name="t_{joint}">
    <actuator name="motor_{joint}"/><joint name="{joint}"/>
    <mechanicalReduction>1</mechanicalReduction>
  </transmission>"""
PERMUTED_ARM_URDF = (
    '<?xml version="1.0"?>\n<robot name="permuted_arm">\n  <link name="world"/>'
    + _LINK.format(name="l1", c=0.2, m=1.0, i=0.015)
    + _LINK.format(name="l2", c=0.15, m=0.8, i=0.008)
    + _LINK.format(name="l3", c=0.1, m=0.5, i=0.003)
    + '\n  <link name="tip"/>'
    + _JOINT.format(name="shoulder", parent="world", child="l1", z=0.0)
    + _JOINT.format(name="elbow", parent="l1", child="l2", z=0.4)
    + _JOINT.format(name="wrist", parent="l2", child="l3", z=0.3)
    + '\n  <joint name="tip_fixed" type="fixed">'
    + '<parent link="l3"/><child link="tip"/><origin xyz="0 0 0.2"/></joint>'
    + "".join(_TRANSMISSION.format(joint=j) for j in ("elbow", "wrist", "shoulder"))
    + "\n</robot>\n"
)
TIP = ControlPoint(frame="tip")
SCHEDULE = make_filter_schedule(Scenario())  # the paper's PTSf


def make_permuted_arm(time_step=0.0):
    plant = MultibodyPlant(time_step=time_step)
    Parser(plant).AddModelsFromString(PERMUTED_ARM_URDF, "urdf")
    shoulder = plant.GetJointActuatorByName("motor_shoulder")
    shoulder.set_default_rotor_inertia(1e-3)
    shoulder.set_default_gear_ratio(5.0)  # reflected inertia 0.025 kg m^2
    plant.Finalize()
    return plant


@pytest.fixture(scope="module")
def arm():
    return make_permuted_arm()


def _joint_of_actuator(plant):
    """Actuator k drives velocity index perm[k]."""
    return [
        plant.get_joint_actuator(i).joint().velocity_start()
        for i in plant.GetJointActuatorIndices()
    ]


def real_acceleration(plant, q, v, tau):
    """vdot of Drake's forward dynamics with ``tau`` on the actuation input."""
    context = plant.CreateDefaultContext()
    plant.SetPositions(context, q)
    plant.SetVelocities(context, v)
    plant.get_actuation_input_port().FixValue(context, tau)
    n = plant.num_velocities()
    return plant.EvalTimeDerivatives(context).CopyToVector()[n:]


def test_the_arm_has_a_non_symmetric_permutation_for_its_actuation(arm):
    B = arm.MakeActuationMatrix()
    assert _joint_of_actuator(arm) == [1, 2, 0]
    assert not np.array_equal(B, np.eye(3)) and not np.array_equal(B, B.T)
    M = RobotTerms(arm).Update(np.zeros(3), np.zeros(3), kinematics=False).M
    assert M[0, 0] > 0.025  # the shoulder motor's reflected inertia is in M


def _rows(plant, q, v, rng):
    """A wall 3-8 cm ahead of the tip's motion, and each joint's limit 0.1-0.3
    rad ahead of it."""
    kin = RobotTerms(plant, [TIP]).Update(q, v, dynamics=False).points[0]
    ahead = kin.J @ v / np.linalg.norm(kin.J @ v)
    wall = PlaneBarrier(
        normal=(-ahead).tolist(),
        offset_m=float(-ahead @ kin.p) - rng.uniform(0.03, 0.08),
    )
    joints = ("shoulder", "elbow", "wrist")
    gaps = rng.uniform(0.1, 0.3, 3)
    return [PointBarrier(barrier=wall, point=TIP, name="wall")] + [
        JointLimitBarrier(
            joint=name,
            side="upper" if v[j] > 0 else "lower",
            limit=float(q[j] + np.sign(v[j]) * gaps[j]),
        )
        for j, name in enumerate(joints)
    ]


def _states(rng, count):
    for _ in range(count):
        yield rng.uniform(-1.0, 1.0, 3), rng.normal(0.0, 2.0, 3)


def _violation(A, a, nu):
    """The largest ``(a_i - b_i' nu) / ||b_i||`` (rad/s^2; <= 0: all met)."""
    return float(np.max((a - A @ nu) / np.linalg.norm(A, axis=1)))


def test_the_real_acceleration_meets_every_row(arm):
    """Eqs. 27-28 with B: the torque the filter commands, applied through the
    plant's actuators, gives an acceleration that meets every row; the
    nominal torque alone would violate them."""
    rng = np.random.default_rng(5)
    acted = 0
    for q, v in _states(rng, 40):
        rows = _rows(arm, q, v, rng)
        dut = FilterHarness(SafetyFilter(plant=arm, barriers=rows, schedule=SCHEDULE))
        A, a, h, _ = dut.system.CalcRows(1.0, q, v)
        assert np.all(h > 0)
        terms = RobotTerms(arm).Update(q, v, kinematics=False)
        # Gravity compensation (in actuator order) plus a push.
        tau_nom = terms.actuation.T @ terms.bias + rng.normal(0.0, 3.0, 3)
        values = dut.Tick(1.0, q, v, tau_nom)
        diag = dut.diagnostics(values)
        assert diag["qp_status"][0] == QP_SOLVED
        nu = real_acceleration(arm, q, v, dut.safe_torque(values))
        scale = 1.0 + np.abs(a / np.linalg.norm(A, axis=1)).max()
        assert _violation(A, a, nu) <= 1e-6 * scale
        if _violation(A, a, real_acceleration(arm, q, v, tau_nom)) > 1e-3 * scale:
            acted += 1
            # The QP moved nu_nom to a row (eq. 25): some row is active.
            assert _violation(A, a, nu) > -1e-6 * scale
    assert acted >= 20


def test_torque_limits_are_per_actuator_and_the_rows_still_hold(arm):
    """Limits given in actuator order (motor_elbow, motor_wrist,
    motor_shoulder), different for each: the commanded torque is within
    each actuator's own limit, and the real acceleration meets every row."""
    rng = np.random.default_rng(6)
    hi = np.array([6.0, 3.0, 30.0])  # elbow, wrist, shoulder
    limited = 0
    for q, v in _states(rng, 40):
        rows = _rows(arm, q, v, rng)
        dut = FilterHarness(
            SafetyFilter(
                plant=arm, barriers=rows, schedule=SCHEDULE, torque_limits=(-hi, hi)
            )
        )
        A, a, _, _ = dut.system.CalcRows(1.0, q, v)
        terms = RobotTerms(arm).Update(q, v, kinematics=False)
        # Gravity compensation (in actuator order) plus a push, within limits.
        tau_grav = terms.actuation.T @ terms.bias  # B^-1 = B'
        tau_nom = np.clip(tau_grav + rng.normal(0.0, 3.0, 3), -hi, hi)
        values = dut.Tick(1.0, q, v, tau_nom)
        diag = dut.diagnostics(values)
        if diag["qp_status"][0] != QP_SOLVED:
            continue  # the limits cannot hold the rows here (the relaxation)
        tau = dut.safe_torque(values)
        assert np.all(np.abs(tau) <= hi * (1 + 1e-9))
        nu = real_acceleration(arm, q, v, tau)
        scale = 1.0 + np.abs(a / np.linalg.norm(A, axis=1)).max()
        assert _violation(A, a, nu) <= 1e-6 * scale
        limited += diag["torque_limits_active"][0] > 0
    assert limited >= 5


def test_the_clipped_fallback_reports_the_real_accelerations_violation(arm):
    """Eq. 29 clipped to the limits (status 2: a violated row no acceleration
    changes, a point on the first link pulled inward by the centripetal
    acceleration): the commanded torque is within the limits, and the
    reported violation and active rows are those of the acceleration that
    clipped torque really gives."""
    point = ControlPoint(frame="l1", p_BQ_m=(0.0, 0.0, 0.3))
    q, v = np.array([0.3, -0.4, 0.5]), np.array([3.0, 2.0, -2.5])
    kin = RobotTerms(arm, [point]).Update(q, v, dynamics=False).points[0]
    outward = -kin.Jdot_v / np.linalg.norm(kin.Jdot_v)
    wall = PlaneBarrier(normal=outward.tolist(), offset_m=float(outward @ kin.p) - 0.01)
    rows = [
        PointBarrier(barrier=wall, point=point, name="wall"),
        JointLimitBarrier(joint="elbow", side="upper", limit=-0.4 + 0.05),
        JointLimitBarrier(joint="wrist", side="lower", limit=0.5 - 0.05),
    ]
    hi = np.array([2.0, 1.0, 40.0])  # elbow, wrist, shoulder
    dut = FilterHarness(
        SafetyFilter(
            plant=arm, barriers=rows, schedule=SCHEDULE, torque_limits=(-hi, hi)
        )
    )
    A, a, _, _ = dut.system.CalcRows(1.0, q, v)
    # b = n' J = 0 to round-off (unreachable), and violated.
    assert np.linalg.norm(A[0]) < 1e-12 * np.linalg.norm(kin.J, 2) and a[0] > 0
    values = dut.Tick(1.0, q, v, np.zeros(3))
    diag = dut.diagnostics(values)
    assert diag["qp_status"][0] == QP_FAILED_UNCERTIFIED_FALLBACK
    assert diag["unreachable_rows"][0] == 1
    tau = dut.safe_torque(values)
    assert np.all(np.abs(tau) <= hi)
    assert diag["torque_limits_active"][0] >= 1  # eq. 29 was clipped
    nu = real_acceleration(arm, q, v, tau)
    t = np.maximum(a[1:] - A[1:] @ nu, 0.0)  # joint rows: ||b|| = 1
    assert t.max() > 1.0  # the clip costs a real violation
    np.testing.assert_allclose(diag["max_violation"][0], t.max(), rtol=1e-9)
    slack = A @ nu - a
    active = slack <= 1e-6 * (1.0 + np.abs(a))
    np.testing.assert_array_equal(diag["active"], active.astype(float))


class _HeldActuatorTorque(HeldTorque):
    """test_disturbance.py's held torque, given to the actuators (B' u)."""

    def _Update(self, context, discrete_state):
        super()._Update(context, discrete_state)
        u = discrete_state.get_mutable_vector(0)
        u.SetFromVector(self._model.MakeActuationMatrix().T @ u.CopyToVector())


def test_the_observer_estimates_a_joint_torque_through_permuted_actuators(
    monkeypatch,
):
    """A constant generalized force d on the discrete plant, the torque fed
    through the permuted actuators: the observer's error is exactly
    ``(1 - L h)^k d`` (as for the planar arm in test_disturbance.py)."""
    monkeypatch.setattr(test_disturbance, "HeldTorque", _HeldActuatorTorque)
    model, L = make_permuted_arm(), 80.0
    d = np.array([0.7, -0.3, 0.2])
    t, x, u, r = run_loop(
        make_permuted_arm(H), model, [0.4, -0.7, 0.5], gain=L, duration_s=0.3, d_const=d
    )
    assert np.ptp(x[:, 3:], axis=0).min() > 0.1  # the arm really moves
    B = model.MakeActuationMatrix()
    assert np.abs((B - np.eye(3)) @ u.T).max() > 1.0  # B matters for these u
    k = np.arange(t.size)[:, None]
    np.testing.assert_allclose(d - r, (1.0 - L * H) ** k * d, atol=1e-10)
