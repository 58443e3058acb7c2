"""The library without the study: the filter on three plants, Baxter one of them.

On each plant (the planar arm of ``conftest.py``, ``models/arm4.urdf`` and
Baxter's right arm, ``ptsf_drake.baxter.model``) Drake's
``InverseDynamicsController`` drives the arm along a straight line in joint
space, past a ball, to a goal whose tool position lies a few centimetres below
a table and whose value of one joint lies beyond a guarded limit. The scene
comes from each plant's own kinematics: the ball sits on the nominal tool
path, offset sideways by less than its radius. The filter guards the tool
against ball and table (a ``SphereBarrier`` and a ``PlaneBarrier`` on one
``ControlPoint``) and the joint (a ``JointLimitBarrier``).

Checked from the logged states with Drake's forward kinematics (not the
filter's own numbers): the nominal alone goes into the ball and the table and
past the limit; the PTSf and the ESf keep every distance >= -TOLERANCE_M and
the joint inside its limit, with each row binding at some tick; the PTSf ends
on the table at T. The plant is discrete (1 ms) and the filter's model
continuous: ``AddSafetyFilter`` gives the filter the plant's step, for the
implicit joint damping (``M + h D`` in eqs. 27-28), without which Baxter's
wrist w2 (``h D / m`` = 1.2) overshoots its limit by 17 mrad (PTSf) and 24
mrad (ESf).
"""

from dataclasses import dataclass

import numpy as np
import pytest
from conftest import add_planar_arm
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import MultibodyPlant
from pydrake.systems.analysis import Simulator
from pydrake.systems.controllers import InverseDynamicsController
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource, LogVectorOutput

import ptsf_drake as ptsf
from ptsf_drake.baxter.model import TOOL_FRAME, AddBaxterRightArm

TOLERANCE_M = 1e-4  # penetration allowed (m, or rad for the joint limit)
FINAL_GAP_M = 1e-3  # the PTSf's tool-table gap at T
T_S = 3.0
PERIOD_S = 1e-3
SCHEDULES = {
    "ptsf": ptsf.PrescribedTimeSchedule(T=T_S, c=3.0, mu2_max=6.25, blend=2.5),
    "esf": ptsf.ExponentialSchedule(rho=4.0),
}


def _add_arm4(plant: MultibodyPlant):
    parser = Parser(plant)
    ptsf.ConfigureParser(parser)
    parser.AddModels(url="package://ptsf_drake/arm4.urdf")


@dataclass(frozen=True)
class Robot:
    name: str
    add: object  # adds the robot to a MultibodyPlant
    frame: str  # the guarded tool frame
    q_start: tuple
    q_goal: tuple
    joint: str  # the joint whose goal lies beyond its guarded limit
    ball_radius_m: float
    ball_offset: float  # sideways offset of the ball's centre, in radii
    goal_below_table_m: float = 0.03
    limit_short_rad: float = 0.02  # the guarded limit lies this far short of the goal

    def plant(self, time_step: float) -> MultibodyPlant:
        plant = MultibodyPlant(time_step=time_step)
        self.add(plant)
        plant.Finalize()
        return plant


ROBOTS = [
    Robot(
        name="planar_arm",
        add=add_planar_arm,
        frame="tip",
        q_start=(0.3, 0.6),
        q_goal=(1.6, 0.5),
        joint="shoulder",
        ball_radius_m=0.06,
        ball_offset=-0.7,  # +0.5 traps this 2-dof arm in front of the ball
        # On the table, the shoulder would stop about 1.01 x 0.06 rad short of
        # its goal; a limit farther out than that but within 1.18 x 0.06 rad
        # (where the elbow can still reach the table) binds with the table at T.
        goal_below_table_m=0.06,
        limit_short_rad=0.065,
    ),
    Robot(
        name="arm4",
        add=_add_arm4,
        frame="tool",
        q_start=(-1.0, 0.7, 1.0, 0.6),
        q_goal=(1.0, 0.9, 1.0, 0.6),
        joint="j1",
        ball_radius_m=0.08,
        ball_offset=0.5,
    ),
    Robot(
        name="baxter",
        add=AddBaxterRightArm,
        frame=TOOL_FRAME,
        q_start=(-0.3975, -0.5221, 0.8921, 1.2749, -0.8152, 1.1863, -0.5399),
        q_goal=(0.4657, -0.4430, 0.8595, 1.2639, -0.8620, 1.1232, 0.2696),
        joint="right_w2",  # h D / m = 1.2 at 1 ms: M + h D in eqs. 27-28
        ball_radius_m=0.08,
        ball_offset=0.5,
    ),
]


def _tool_position(plant, context, frame: str, q) -> np.ndarray:
    plant.SetPositions(context, q)
    return plant.CalcPointsPositions(
        context, plant.GetFrameByName(frame), np.zeros(3), plant.world_frame()
    ).ravel()


@dataclass(frozen=True)
class Scene:
    ball: ptsf.SphereBarrier
    table: ptsf.PlaneBarrier
    limit: ptsf.JointLimitBarrier
    joint_index: int


def _scene(robot: Robot, model: MultibodyPlant) -> Scene:
    context = model.CreateDefaultContext()
    q0, q1 = np.array(robot.q_start), np.array(robot.q_goal)
    # The nominal's q(t) is on the segment q0 q1 (computed torque, equal gains).
    q_mid, dq = (q0 + q1) / 2, 1e-3 * (q1 - q0)
    p_mid = _tool_position(model, context, robot.frame, q_mid)
    along = _tool_position(model, context, robot.frame, q_mid + dq) - p_mid
    side = np.cross(np.cross(along, [0, 0, 1]), along)  # up, normal to the path
    side /= np.linalg.norm(side)
    z_goal = _tool_position(model, context, robot.frame, q1)[2]
    j = model.GetJointByName(robot.joint).position_start()
    upper = q1[j] > q0[j]
    return Scene(
        ball=ptsf.SphereBarrier(
            center_m=p_mid + robot.ball_offset * robot.ball_radius_m * side,
            radius_m=robot.ball_radius_m,
        ),
        table=ptsf.PlaneBarrier(
            normal=[0, 0, 1], offset_m=z_goal + robot.goal_below_table_m
        ),
        limit=ptsf.JointLimitBarrier(
            joint=robot.joint,
            side="upper" if upper else "lower",
            limit=float(q1[j] - (1 if upper else -1) * robot.limit_short_rad),
        ),
        joint_index=j,
    )


@dataclass
class Run:
    robot: Robot
    model: MultibodyPlant
    scene: Scene
    q: np.ndarray  # one row per tick, t = 0 to T
    active: np.ndarray | None  # ball, table, limit rows binding, per tick
    qp_failures: float

    def distances_m(self) -> np.ndarray:
        """Per tick: the tool's distance to the ball and to the table, and
        the joint's margin to its guarded limit (rad)."""
        context = self.model.CreateDefaultContext()
        limit = self.scene.limit
        rows = []
        for qk in self.q:
            p = _tool_position(self.model, context, self.robot.frame, qk)
            margin = limit.sign * (qk[self.scene.joint_index] - limit.limit)
            rows.append(
                [self.scene.ball.distance(p), self.scene.table.distance(p), margin]
            )
        return np.array(rows)


def _closed_loop(robot: Robot, filter_name: str) -> Run:
    model = robot.plant(0.0)
    scene = _scene(robot, model)
    builder = DiagramBuilder()
    plant = builder.AddSystem(robot.plant(PERIOD_S))
    n = plant.num_velocities()
    controller = builder.AddSystem(
        InverseDynamicsController(
            model,
            kp=[16.0] * n,
            ki=[0.0] * n,
            kd=[8.0] * n,
            has_reference_acceleration=False,
        )
    )
    goal = builder.AddSystem(ConstantVectorSource(np.r_[robot.q_goal, np.zeros(n)]))
    builder.Connect(
        plant.get_state_output_port(), controller.get_input_port_estimated_state()
    )
    builder.Connect(goal.get_output_port(), controller.get_input_port_desired_state())
    tau_nom = controller.get_output_port_generalized_force()
    if filter_name == "none":
        builder.Connect(tau_nom, plant.get_actuation_input_port())
    else:
        tool = ptsf.ControlPoint(frame=robot.frame)
        dut = ptsf.AddSafetyFilter(
            builder=builder,
            plant=plant,
            controller_plant=model,
            nominal_torque=tau_nom,
            barriers=[
                ptsf.PointBarrier(barrier=scene.ball, point=tool),
                ptsf.PointBarrier(barrier=scene.table, point=tool),
                scene.limit,
            ],
            schedule=SCHEDULES[filter_name],
            period_s=PERIOD_S,
        )
        diagnostics = LogVectorOutput(
            dut.get_diagnostics_output_port(), builder, PERIOD_S
        )
    states = LogVectorOutput(plant.get_state_output_port(), builder, PERIOD_S)
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    plant.SetPositions(plant.GetMyContextFromRoot(context), robot.q_start)
    Simulator(diagram, context).AdvanceTo(T_S)
    q = states.FindLog(context).data()[:n].T
    if filter_name == "none":
        return Run(robot, model, scene, q, None, 0.0)
    diag = diagnostics.FindLog(context).data().T
    sl = dut.diagnostics_slices()
    return Run(
        robot,
        model,
        scene,
        q,
        diag[:, sl["active"]] > 0.5,
        float(diag[-1, sl["qp_failures"]][0]),
    )


@pytest.fixture(scope="module", params=ROBOTS, ids=lambda r: r.name)
def runs(request) -> dict[str, Run]:
    return {name: _closed_loop(request.param, name) for name in ("none", *SCHEDULES)}


def test_the_nominal_alone_enters_ball_and_table_and_passes_the_limit(runs):
    d = runs["none"].distances_m()
    assert d[:, 0].min() < -0.01  # into the ball (m)
    assert d[-1, 1] < -0.02  # into the table at T (m)
    assert d[-1, 2] < -runs["none"].robot.limit_short_rad / 2  # past the limit (rad)


@pytest.mark.parametrize("filter_name", SCHEDULES)
def test_the_filter_keeps_every_row_and_each_one_binds(runs, filter_name):
    run = runs[filter_name]
    d = run.distances_m()
    assert np.all(d.min(axis=0) >= -TOLERANCE_M), d.min(axis=0)
    # ball, table and limit each constrained the arm at some tick.
    assert run.active.any(axis=0).all(), run.active.any(axis=0)
    assert run.qp_failures == 0


def test_the_ptsf_ends_on_the_table_at_T(runs):
    run = runs["ptsf"]
    assert run.distances_m()[-1, 1] <= FINAL_GAP_M
    assert run.active[-1, 1]  # the table's row binds at T
