"""The teleop Panda scene (a ball, a box, a Convex octahedron, a floor) wired
on Drake's ``DoDifferentialInverseKinematics`` in a small LeafSystem, through
the velocity filter with the task-space objective, on the PD-servoed arm:
the arm stays clear at every plant step and the hand reaches the goal.

``DoDifferentialInverseKinematics`` with a pose target is a dead-beat IK (V =
the pose error over one step, scaled down to the limits along its own
direction): the case where the joint-space objective stalls in front of an
obstacle (docs/velocity.md, "Arriving")."""

import numpy as np
import pytest
from pydrake.math import RigidTransform
from pydrake.multibody.inverse_kinematics import (
    DifferentialInverseKinematicsParameters,
    DoDifferentialInverseKinematics,
)
from pydrake.multibody.plant import AddMultibodyPlantSceneGraph
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder, LeafSystem
from pydrake.systems.primitives import Integrator, Multiplexer, VectorLogSink

from ptsf_drake.engine.objective import TaskSpaceObjective
from ptsf_drake.examples.teleop import GravityFeedforward, min_jerk
from ptsf_drake.examples.teleop_scene import (
    PANDA,
    AddTeleopScene,
    FinalizeTeleopScene,
    SetServoGains,
    panda_control_points,
)
from ptsf_drake.scene import scene_barriers
from ptsf_drake.schedules import PrescribedTimeSchedule
from ptsf_drake.velocity_filter import AddVelocitySafetyFilter, ServoWiringWarning

PERIOD_S = 2e-3
PLANT_STEP_S = 1e-3
HOLD_S, MOVE_S, DURATION_S = 0.25, 2.5, 4.0
GOAL_TOLERANCE_M = 0.01
SERVO_LAG_M = 5e-4
"""The measured arm may come this much closer than q_d (the servo's lag;
the same allowance as tests/test_teleop.py). q_d itself must stay >= 0 to
round-off: the filter's spheres cover the links' hulls."""


class DiffIKVelocity(LeafSystem):
    """v_nom = DoDifferentialInverseKinematics at q_d toward the scripted
    pose: the start orientation, the position on a straight minimum-jerk
    line to the goal (orientation not tracked)."""

    def __init__(self, plant, frame, X_WE0, p_goal_W, velocity_limit):
        super().__init__()
        self._plant, self._frame = plant, frame
        self._context = plant.CreateDefaultContext()
        n = plant.num_positions()
        self._X0, self._p1 = X_WE0, np.asarray(p_goal_W, float)
        self._params = DifferentialInverseKinematicsParameters(n, n)
        self._params.set_time_step(PERIOD_S)
        self._params.set_joint_velocity_limits((-velocity_limit, velocity_limit))
        self._params.set_end_effector_velocity_flag([False] * 3 + [True] * 3)
        self._params.set_end_effector_translational_velocity_limits(
            np.full(3, -0.5), np.full(3, 0.5)
        )
        self._q = self.DeclareVectorInputPort("q_d", n)
        self.DeclareVectorOutputPort("v_nom", n, self._Calc)

    def position(self, t):
        s = min_jerk((t - HOLD_S) / MOVE_S)
        p0 = self._X0.translation()
        return p0 + s * (self._p1 - p0)

    def _Calc(self, context, output):
        self._plant.SetPositions(self._context, self._q.Eval(context))
        X = RigidTransform(self._X0.rotation(), self.position(context.get_time()))
        result = DoDifferentialInverseKinematics(
            self._plant, self._context, X, self._frame, self._params
        )
        v = result.joint_velocities
        output.SetFromVector(np.zeros(self._plant.num_velocities()) if v is None else v)


def run_panda(objective):
    scene = PANDA
    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlantSceneGraph(builder, PLANT_STEP_S)
    robot = AddTeleopScene(plant, scene)
    FinalizeTeleopScene(plant, scene_graph, robot)
    SetServoGains(plant, scene, robot)
    n = plant.num_positions()
    frame = plant.GetFrameByName(scene.end_effector)
    X_WE0 = frame.CalcPoseInWorld(plant.CreateDefaultContext())
    ik = builder.AddNamedSystem(
        "diff_ik",
        DiffIKVelocity(plant, frame, X_WE0, scene.p_goal_W, scene.velocity_limit),
    )
    integrator = builder.AddNamedSystem("integrator", Integrator(n))
    q_d = integrator.get_output_port()
    builder.Connect(q_d, ik.get_input_port())
    barriers = scene_barriers(
        plant,
        scene_graph,
        robot_instances=[robot],
        control_points=panda_control_points(plant, scene_graph, robot),
    )
    # The filter on q_d alone (no tracking margin): warned as such.
    with pytest.warns(ServoWiringWarning, match="certifies the set point"):
        dut = AddVelocitySafetyFilter(
            builder=builder,
            plant=plant,
            nominal_velocity=ik.get_output_port(),
            barriers=barriers,
            schedule=PrescribedTimeSchedule(T=HOLD_S + MOVE_S, c=2.0, mu2_max=25.0),
            period_s=PERIOD_S,
            state=q_d,
            safe_velocity=integrator.get_input_port(),
            velocity_limits=(-scene.velocity_limit, scene.velocity_limit),
            acceleration_limit=20.0,
            objective=objective,
            positions_input=True,
        )
    mux = builder.AddSystem(Multiplexer([n, n]))
    builder.Connect(q_d, mux.get_input_port(0))
    builder.Connect(dut.get_safe_velocity_output_port(), mux.get_input_port(1))
    builder.Connect(mux.get_output_port(), plant.get_desired_state_input_port(robot))
    gravity = builder.AddSystem(GravityFeedforward(plant))
    builder.Connect(plant.get_state_output_port(), gravity.get_input_port())
    builder.Connect(gravity.get_output_port(), plant.get_actuation_input_port())
    logs = {}
    for name, port, size in (
        ("state", plant.get_state_output_port(), 2 * n),
        ("q_d", q_d, n),
    ):
        logs[name] = builder.AddSystem(VectorLogSink(size, PLANT_STEP_S))
        builder.Connect(port, logs[name].get_input_port())
    diagram = builder.Build()
    simulator = Simulator(diagram)
    context = simulator.get_mutable_context()
    integrator.set_integral_value(
        integrator.GetMyMutableContextFromRoot(context), scene.q_start
    )
    simulator.AdvanceTo(DURATION_S)
    q = logs["state"].FindLog(context).data().T[:, :n]
    Q_d = logs["q_d"].FindLog(context).data().T
    t = logs["state"].FindLog(context).sample_times()
    # Closest distances (SceneGraph, the link meshes' hulls) and the hand.
    eval_context = diagram.CreateDefaultContext()
    plant_context = plant.GetMyMutableContextFromRoot(eval_context)
    sg_context = scene_graph.GetMyContextFromRoot(eval_context)

    def closest(Q):
        d, p = np.empty(len(Q)), np.empty((len(Q), 3))
        for k, qk in enumerate(Q):
            plant.SetPositions(plant_context, robot, qk)
            query = scene_graph.get_query_output_port().Eval(sg_context)
            pairs = query.ComputeSignedDistancePairwiseClosestPoints(1.0)
            d[k] = min(x.distance for x in pairs)
            p[k] = frame.CalcPoseInWorld(plant_context).translation()
        return d, p

    d_arm, p_ee = closest(q)
    d_cmd, _ = closest(Q_d)
    diag = dut.get_diagnostics_output_port().Eval(dut.GetMyContextFromRoot(context))
    failures = diag[dut.diagnostics_slices()["qp_failures"]][0]
    return t, d_arm, d_cmd, p_ee, scene.p_goal_W, failures


@pytest.mark.slow
def test_diffik_through_the_filter_is_clear_and_arrives():
    t, d_arm, d_cmd, p_ee, p_goal, failures = run_panda(
        TaskSpaceObjective(PANDA.end_effector, eps_m2=1e-3)
    )
    # Every plant step (1 ms) is logged.
    assert np.allclose(np.diff(t), PLANT_STEP_S)
    assert d_cmd.min() >= -1e-6, d_cmd.min()
    assert d_arm.min() >= -SERVO_LAG_M, d_arm.min()
    # The path goes by the obstacles: the rows had work to do.
    assert d_cmd.min() < 0.05
    err = np.linalg.norm(p_ee - p_goal, axis=1)
    assert err.min() <= GOAL_TOLERANCE_M, err.min()
    assert err[-1] <= GOAL_TOLERANCE_M, err[-1]
    assert failures == 0
