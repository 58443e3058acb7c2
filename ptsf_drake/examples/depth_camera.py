"""An arm kept out of what a depth camera sees: the obstacles from a point cloud.

  python -m ptsf_drake.examples.depth_camera                 # Panda, torque filter
  python -m ptsf_drake.examples.depth_camera --robot baxter --velocity
  python -m ptsf_drake.examples.depth_camera --meshcat       # the cloud, the rows
  python -m ptsf_drake.examples.depth_camera --compare       # the three runs' table

The teleop example's robots and obstacles (``examples/teleop_scene.py``) and
a table, seen by an ``RgbdSensor`` (VTK, no GPU, 320 x 240 depth) at 30 Hz
(``RgbdSensorDiscrete``), whose ``DepthImageToPointCloud`` cloud (camera
frame) goes to the filter's ``cloud_point_cloud`` port, its capture time to
``cloud_cloud_time``. The filter is told nothing else about the obstacles
(``--obstacles camera``); ``--obstacles scene`` gives it the true geometry
from SceneGraph instead (``scene_barriers``), ``none`` runs the nominal
alone. The nominal drives the hand along a straight line through the
obstacles (a resolved-rate law): as a torque (computed torque, the
``SafetyFilter``) or, with ``--velocity``, as a joint velocity integrated into
the set point q_d of the arm's PD servo (the ``VelocitySafetyFilter`` on q_d).

``--compare`` runs the three and prints the closest true SceneGraph distance
of the measured arm over every plant step, the time to goal and the filter's
tick (``docs/perception.md``). With ``--meshcat`` the cloud (grey), the
points in rows (red) and the arm are drawn.
"""

import contextlib
import math
import sys
import time
from dataclasses import dataclass, field

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.geometry import (
    Box,
    ClippingRange,
    DepthRange,
    DepthRenderCamera,
    MakeRenderEngineVtk,
    Meshcat,
    MeshcatPointCloudVisualizer,
    MeshcatVisualizer,
    MeshcatVisualizerParams,
    RenderCameraCore,
    RenderEngineVtkParams,
    Rgba,
    Role,
)
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.plant import AddMultibodyPlantSceneGraph, MultibodyPlant
from pydrake.multibody.tree import JacobianWrtVariable
from pydrake.perception import DepthImageToPointCloud, PointCloud
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder, LeafSystem
from pydrake.systems.primitives import (
    ConstantVectorSource,
    Integrator,
    Multiplexer,
    VectorLogSink,
)
from pydrake.systems.sensors import CameraInfo, ImageDepth32F, PixelType, RgbdSensor

from ptsf_drake.barriers.point_cloud import (
    PointCloudObstacle,
    point_cloud_barriers,
    robot_geometry_spheres,
)
from ptsf_drake.baxter.meshcat_scene import MakeLocalMeshcat
from ptsf_drake.cli import exit_on_error, make_parser
from ptsf_drake.errors import ConfigurationError
from ptsf_drake.examples.teleop_scene import (
    BAXTER_SPHERES,
    FRICTION,
    PANDA_LINKS,
    ROBOTS,
    AddTeleopScene,
    FinalizeTeleopScene,
    RobotScene,
    SetServoGains,
    panda_control_points,
    robot_scene,
)
from ptsf_drake.robot_terms import ControlPoint
from ptsf_drake.safety_filter import SafetyFilter
from ptsf_drake.scene import scene_barriers
from ptsf_drake.schedules import ExponentialSchedule
from ptsf_drake.velocity_filter import VelocitySafetyFilter

OBSTACLES = ("camera", "scene", "none")
PERIOD_S = 1e-3
"""The filter's period (1 kHz) and the plant's step."""
CAMERA_PERIOD_S = 1.0 / 30.0
WIDTH, HEIGHT = 320, 240
FOV_Y = math.pi / 3
VOXEL_M = 0.02
"""The cloud's voxel edge: each point's sphere is grown by its half diagonal
(17.3 mm)."""
SELF_PADDING_M = 0.01
"""The robot's own points: within its control spheres plus rho plus this
(the hand moves about 1 cm in a camera frame)."""
TIMEOUT_S = 0.1
"""A cloud older than this (3 frames) is flagged stale (its rows held)."""
HOLD_S = 0.25
MOVE_S = 2.5
DURATION_S = 5.0
GOAL_TOLERANCE_M = 0.01
K_P = 8.0
"""The nominal's pull on the hand (1/s)."""
K_NULL = 2.0
"""Its pull toward the start posture in the null space (1/s)."""
K_V = 40.0
"""The computed torque's velocity gain (1/s)."""
RHO = 4.0
"""The ESf's rate (both levels)."""
EXTRA_OBSTACLES = {
    "panda": (
        # The table, its top 1 cm under the base, and a carton on it that
        # the nominal's forearm runs 4 cm into.
        ("table", Box(1.2, 1.4, 0.04), RigidTransform([0.45, 0.0, -0.03])),
        ("carton", Box(0.08, 0.08, 0.42), RigidTransform([0.38, 0.0, 0.21])),
    ),
    "baxter": (),  # the scene's own table and ball
}
"""Obstacles the example adds to the teleop scene's."""
CAMERAS = {
    # (eye, target) of the camera, world frame.
    "panda": (np.array([1.45, -0.35, 0.95]), np.array([0.45, 0.05, 0.2])),
    "baxter": (np.array([1.65, -0.55, 0.55]), np.array([0.7, -0.4, -0.06])),
}


def camera_pose(eye, target) -> RigidTransform:
    """X_WC of a camera at ``eye`` looking at ``target`` (C: +z forward, +y
    down, as RgbdSensor's)."""
    z = np.asarray(target, float) - np.asarray(eye, float)
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    return RigidTransform(RotationMatrix(np.column_stack([x, np.cross(z, x), z])), eye)


def control_spheres(plant, scene_graph, robot, scene: RobotScene):
    """The filter's (control point, radius) pairs: Baxter's collision spheres,
    the Panda's sphere cover of its link hulls (``teleop_scene.py``)."""
    if scene.name == "panda":
        return panda_control_points(plant, scene_graph, robot)
    return [(ControlPoint(body, tuple(p)), r) for body, p, r in BAXTER_SPHERES]


def guarded_bodies(scene: RobotScene) -> tuple[str, ...]:
    """The robot's bodies the filter guards (the closest distance is theirs)."""
    if scene.name == "panda":
        return PANDA_LINKS
    return tuple(dict.fromkeys(body for body, _, _ in BAXTER_SPHERES))


class HandPathNominal(LeafSystem):
    """The nominal: a resolved-rate law on the hand's straight path,
    ``v_des = J+ (pdot_d + K_P (p_d - p)) + (I - J+ J) K_NULL (q0 - q)``
    clipped to the velocity limits; the output is v_des (``velocity``) or the
    computed torque ``M K_V (v_des - v) + C v - tau_g``."""

    def __init__(self, plant: MultibodyPlant, scene: RobotScene, *, torque: bool):
        super().__init__()
        self._plant = plant
        self._context = plant.CreateDefaultContext()
        self._frame = plant.GetFrameByName(scene.end_effector)
        n = plant.num_positions()
        self._n = n
        self._q0 = scene.q_start.copy()
        self._limit = scene.velocity_limit
        plant.SetPositions(self._context, self._q0)
        self._p0 = self._frame.CalcPoseInWorld(self._context).translation().copy()
        self._p1 = np.asarray(scene.p_goal_W, float)
        self._torque = torque
        self._state = self.DeclareVectorInputPort("state", 2 * n)
        self.DeclareVectorOutputPort("nominal", n, self._Calc)

    def desired(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """p_d(t) and its rate: minimum jerk from the start to the goal."""
        s = min(max((t - HOLD_S) / MOVE_S, 0.0), 1.0)
        ds = 0.0 if s in (0.0, 1.0) else 1.0 / MOVE_S
        f = s**3 * (10 - 15 * s + 6 * s * s)
        df = 30 * s * s * (1 - s) ** 2 * ds
        return self._p0 + f * (self._p1 - self._p0), df * (self._p1 - self._p0)

    def _Calc(self, context, output):
        x = self._state.Eval(context)
        q, v = x[: self._n], x[self._n :]
        plant, ctx = self._plant, self._context
        plant.SetPositionsAndVelocities(ctx, x)
        J = plant.CalcJacobianTranslationalVelocity(
            ctx,
            JacobianWrtVariable.kV,
            self._frame,
            np.zeros(3),
            plant.world_frame(),
            plant.world_frame(),
        )
        p = self._frame.CalcPoseInWorld(ctx).translation()
        p_d, pdot_d = self.desired(context.get_time())
        J_pinv = np.linalg.pinv(J, rcond=1e-3)
        v_des = J_pinv @ (pdot_d + K_P * (p_d - p))
        v_des += (np.eye(self._n) - J_pinv @ J) @ (K_NULL * (self._q0 - q))
        v_des = np.clip(v_des, -self._limit, self._limit)
        if not self._torque:
            output.SetFromVector(v_des)
            return
        M = plant.CalcMassMatrix(ctx)
        tau = M @ (K_V * (v_des - v)) + plant.CalcBiasTerm(ctx)
        output.SetFromVector(tau - plant.CalcGravityGeneralizedForces(ctx))


class GravityCompensation(LeafSystem):
    """-tau_g(q) on the actuation port: the PD servo's feedforward."""

    def __init__(self, plant: MultibodyPlant):
        super().__init__()
        self._plant = plant
        self._context = plant.CreateDefaultContext()
        self._n = plant.num_positions()
        self._state = self.DeclareVectorInputPort("state", 2 * self._n)
        self.DeclareVectorOutputPort("actuation", self._n, self._Calc)

    def _Calc(self, context, output):
        self._plant.SetPositions(self._context, self._state.Eval(context)[: self._n])
        output.SetFromVector(-self._plant.CalcGravityGeneralizedForces(self._context))


@dataclass
class DepthCameraDiagram:
    """What :func:`MakeDepthCameraDiagram` returns."""

    diagram: object
    plant: MultibodyPlant
    scene_graph: object
    robot: object
    scene: RobotScene
    obstacles: str
    velocity: bool
    filter: object
    cloud: PointCloudObstacle | None
    converter: object
    nominal: HandPathNominal
    X_WC: RigidTransform
    logs: dict = field(default_factory=dict)


class DepthSampler(LeafSystem):
    """A 30 Hz camera: samples a depth image and the time it was taken (a
    zero-order hold of the depth image alone, so that nothing else renders)."""

    def __init__(self, period_s: float):
        super().__init__()
        image = AbstractValue.Make(ImageDepth32F(WIDTH, HEIGHT))
        self._image_in = self.DeclareAbstractInputPort("depth_image", image)
        self._image = self.DeclareAbstractState(image)
        # Before the first sample: a time no frame has (the filter then takes
        # the first frame, of t = 0, for a new one).
        self._time = self.DeclareDiscreteState([-1.0])
        self.DeclareInitializationUnrestrictedUpdateEvent(self._Sample)
        self.DeclarePeriodicUnrestrictedUpdateEvent(period_s, 0.0, self._Sample)
        self.DeclareStateOutputPort("depth_image_32f", self._image)
        self.DeclareStateOutputPort("image_time", self._time)

    def _Sample(self, context, state):
        state.get_mutable_abstract_state(self._image).set_value(
            self._image_in.Eval(context)
        )
        state.get_mutable_discrete_state(self._time).SetAtIndex(0, context.get_time())


def AddDepthCamera(builder, scene_graph, X_WC: RigidTransform) -> DepthSampler:
    """A 320 x 240 depth camera at X_WC (VTK), sampled at 30 Hz."""
    if not scene_graph.HasRenderer("vtk"):
        scene_graph.AddRenderer("vtk", MakeRenderEngineVtk(RenderEngineVtkParams()))
    core = RenderCameraCore(
        "vtk",
        CameraInfo(WIDTH, HEIGHT, FOV_Y),
        ClippingRange(0.05, 5.0),
        RigidTransform(),
    )
    sensor = builder.AddNamedSystem(
        "rgbd_sensor",
        RgbdSensor(
            parent_id=scene_graph.world_frame_id(),
            X_PB=X_WC,
            depth_camera=DepthRenderCamera(core, DepthRange(0.1, 4.0)),
            show_window=False,
        ),
    )
    builder.Connect(
        scene_graph.get_query_output_port(), sensor.query_object_input_port()
    )
    camera = builder.AddNamedSystem("depth_camera", DepthSampler(CAMERA_PERIOD_S))
    builder.Connect(sensor.depth_image_32F_output_port(), camera.get_input_port())
    return camera


def MakeDepthCameraDiagram(
    robot: str = "panda",
    obstacles: str = "camera",
    *,
    velocity: bool = False,
    meshcat: Meshcat | None = None,
    record_timing: bool = True,
    voxel_m: float = VOXEL_M,
    self_padding_m: float = SELF_PADDING_M,
) -> DepthCameraDiagram:
    """The example's diagram (module docstring)."""
    scene = robot_scene(robot)
    if obstacles not in OBSTACLES:
        raise ConfigurationError(
            f"obstacles={obstacles!r} must be one of {', '.join(OBSTACLES)}"
        )
    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlantSceneGraph(builder, PERIOD_S)
    instance = AddTeleopScene(plant, scene)
    for name, shape, X_WG in EXTRA_OBSTACLES[scene.name]:
        plant.RegisterCollisionGeometry(plant.world_body(), X_WG, shape, name, FRICTION)
        plant.RegisterVisualGeometry(
            plant.world_body(), X_WG, shape, name, [0.6, 0.5, 0.4, 1.0]
        )
    FinalizeTeleopScene(plant, scene_graph, instance)
    n = plant.num_positions()
    if velocity:
        SetServoGains(plant, scene, instance)
    X_WC = camera_pose(*CAMERAS[scene.name])
    camera = AddDepthCamera(builder, scene_graph, X_WC)
    converter = builder.AddNamedSystem(
        "depth_to_cloud",
        DepthImageToPointCloud(
            camera_info=CameraInfo(WIDTH, HEIGHT, FOV_Y),
            pixel_type=PixelType.kDepth32F,
        ),
    )
    builder.Connect(camera.get_output_port(0), converter.depth_image_input_port())
    nominal = builder.AddNamedSystem(
        "nominal", HandPathNominal(plant, scene, torque=not velocity)
    )
    spheres = control_spheres(plant, scene_graph, instance, scene)
    cloud = None
    if obstacles == "camera":
        cloud = PointCloudObstacle(
            frame="world",
            X_FC=X_WC,
            voxel_m=voxel_m,
            self_padding_m=self_padding_m,
            timeout_s=TIMEOUT_S,
            # The robot's parts without control spheres (the Panda's base
            # links) are removed by their bounding spheres.
            self_spheres=robot_geometry_spheres(
                plant,
                scene_graph,
                [instance],
                exclude_bodies=guarded_bodies(scene) if scene.name == "panda" else (),
            ),
        )
        barriers = point_cloud_barriers(
            cloud, [p for p, _ in spheres], radii_m=[r for _, r in spheres]
        )
    elif obstacles == "scene":
        barriers = scene_barriers(
            plant, scene_graph, robot_instances=[instance], control_points=spheres
        )
    else:
        barriers = []
    schedule = ExponentialSchedule(rho=RHO)
    dut = None
    if velocity:
        integrator = builder.AddNamedSystem("integrator", Integrator(n))
        q_d = integrator.get_output_port()
        state_d = builder.AddSystem(Multiplexer([n, n]))
        if barriers:
            dut = VelocitySafetyFilter(
                plant=plant,
                barriers=barriers,
                schedule=schedule,
                period_s=PERIOD_S,
                velocity_limits=(-scene.velocity_limit, scene.velocity_limit),
                acceleration_limit=20.0,
                positions_input=True,
                record_timing=record_timing,
            )
            dut = builder.AddNamedSystem("velocity_safety_filter", dut)
            builder.Connect(q_d, dut.get_state_input_port())
            builder.Connect(
                nominal.get_output_port(), dut.get_nominal_velocity_input_port()
            )
            v_cmd = dut.get_safe_velocity_output_port()
        else:
            v_cmd = nominal.get_output_port()
        # The nominal reads the set point q_d, as the filter does (its
        # velocity input unused at this level: zero, no algebraic loop).
        nominal_state = builder.AddSystem(Multiplexer([n, n]))
        zero = builder.AddSystem(ConstantVectorSource(np.zeros(n)))
        builder.Connect(q_d, nominal_state.get_input_port(0))
        builder.Connect(zero.get_output_port(), nominal_state.get_input_port(1))
        builder.Connect(nominal_state.get_output_port(), nominal.get_input_port())
        builder.Connect(q_d, state_d.get_input_port(0))
        builder.Connect(v_cmd, state_d.get_input_port(1))
        builder.Connect(v_cmd, integrator.get_input_port())
        builder.Connect(
            state_d.get_output_port(), plant.get_desired_state_input_port(instance)
        )
        gravity = builder.AddNamedSystem("gravity", GravityCompensation(plant))
        builder.Connect(plant.get_state_output_port(), gravity.get_input_port())
        builder.Connect(gravity.get_output_port(), plant.get_actuation_input_port())
    else:
        builder.Connect(plant.get_state_output_port(), nominal.get_input_port())
        if barriers:
            dut = SafetyFilter(
                plant=plant,
                barriers=barriers,
                schedule=schedule,
                period_s=PERIOD_S,
                record_timing=record_timing,
            )
            dut = builder.AddNamedSystem("safety_filter", dut)
            builder.Connect(plant.get_state_output_port(), dut.get_state_input_port())
            builder.Connect(
                nominal.get_output_port(), dut.get_nominal_torque_input_port()
            )
            builder.Connect(
                dut.get_safe_torque_output_port(), plant.get_actuation_input_port()
            )
        else:
            builder.Connect(nominal.get_output_port(), plant.get_actuation_input_port())
    if cloud is not None:
        builder.Connect(
            converter.point_cloud_output_port(),
            dut.get_point_cloud_input_port(cloud.name),
        )
        builder.Connect(
            camera.get_output_port(1), dut.get_cloud_time_input_port(cloud.name)
        )
    logs = {}
    sink = builder.AddNamedSystem("log_state", VectorLogSink(2 * n, PERIOD_S))
    builder.Connect(plant.get_state_output_port(), sink.get_input_port())
    logs["state"] = sink
    if meshcat is not None:
        MeshcatVisualizer.AddToBuilder(
            builder,
            scene_graph,
            meshcat,
            MeshcatVisualizerParams(role=Role.kIllustration),
        )
        cloud_viz = builder.AddNamedSystem(
            "cloud_visualizer",
            MeshcatPointCloudVisualizer(meshcat, "cloud", CAMERA_PERIOD_S),
        )
        cloud_viz.set_point_size(0.008)
        cloud_viz.set_default_rgba(Rgba(0.5, 0.5, 0.5, 1.0))
        builder.Connect(
            converter.point_cloud_output_port(), cloud_viz.cloud_input_port()
        )
        pose = builder.AddSystem(_ConstantPose(X_WC))
        builder.Connect(pose.get_output_port(), cloud_viz.pose_input_port())
    return DepthCameraDiagram(
        diagram=builder.Build(),
        plant=plant,
        scene_graph=scene_graph,
        robot=instance,
        scene=scene,
        obstacles=obstacles,
        velocity=velocity,
        filter=dut,
        cloud=cloud,
        converter=converter,
        nominal=nominal,
        X_WC=X_WC,
        logs=logs,
    )


class _ConstantPose(LeafSystem):
    def __init__(self, X: RigidTransform):
        super().__init__()
        self.DeclareAbstractOutputPort(
            "pose",
            lambda: AbstractValue.Make(RigidTransform()),
            lambda context, value: value.set_value(X),
        )


def rows_cloud(setup: DepthCameraDiagram, root_context) -> PointCloud:
    """The centres in the filter's rows at its last tick, as a PointCloud."""
    dut = setup.filter
    context = dut.GetMyContextFromRoot(root_context)
    centres = dut.GetCloudRowPoints(context, setup.cloud.name)
    out = PointCloud(len(centres))
    out.mutable_xyzs()[:] = centres.T
    return out


@dataclass
class DepthCameraRun:
    """A simulated run and its measures."""

    robot: str
    obstacles: str
    velocity: bool
    t: np.ndarray
    q: np.ndarray
    distance_m: np.ndarray
    """The measured arm's closest true SceneGraph signed distance (guarded
    bodies vs every obstacle), at every plant step."""
    summary: dict


def closest_distances(setup: DepthCameraDiagram, Q: np.ndarray) -> np.ndarray:
    """Per row of Q, the least signed distance between a guarded body's
    collision geometry and an obstacle (SceneGraph's pairwise query)."""
    plant, scene_graph = setup.plant, setup.scene_graph
    context = setup.diagram.CreateDefaultContext()
    plant_context = plant.GetMyMutableContextFromRoot(context)
    sg_context = scene_graph.GetMyContextFromRoot(context)
    inspector = scene_graph.model_inspector()
    guarded = {
        plant.GetBodyByName(name, setup.robot).index()
        for name in guarded_bodies(setup.scene)
    }

    def body_of(gid):
        return plant.GetBodyFromFrameId(inspector.GetFrameId(gid))

    d = np.empty(len(Q))
    for k, qk in enumerate(Q):
        plant.SetPositions(plant_context, setup.robot, qk)
        query = scene_graph.get_query_output_port().Eval(sg_context)
        best = np.inf
        for pair in query.ComputeSignedDistancePairwiseClosestPoints(0.5):
            a, b = body_of(pair.id_A), body_of(pair.id_B)
            if a.index() in guarded or b.index() in guarded:
                best = min(best, pair.distance)
        d[k] = best
    return d


def simulate(
    robot: str = "panda",
    obstacles: str = "camera",
    *,
    velocity: bool = False,
    duration_s: float = DURATION_S,
    meshcat: Meshcat | None = None,
    voxel_m: float = VOXEL_M,
    self_padding_m: float = SELF_PADDING_M,
) -> DepthCameraRun:
    """One run of the example and its measures (closest distance at every
    plant step, time to goal, the filter's tick: median and max)."""
    setup = MakeDepthCameraDiagram(
        robot,
        obstacles,
        velocity=velocity,
        meshcat=meshcat,
        voxel_m=voxel_m,
        self_padding_m=self_padding_m,
    )
    simulator = Simulator(setup.diagram)
    root = simulator.get_mutable_context()
    setup.plant.SetPositions(
        setup.plant.GetMyMutableContextFromRoot(root), setup.robot, setup.scene.q_start
    )
    if velocity:
        integrator = setup.diagram.GetSubsystemByName("integrator")
        integrator.set_integral_value(
            integrator.GetMyMutableContextFromRoot(root), setup.scene.q_start
        )
    if meshcat is not None:
        simulator.set_target_realtime_rate(1.0)
        _draw_rows_while_running(simulator, setup, meshcat)
        meshcat.StartRecording()
    start = time.perf_counter()
    simulator.AdvanceTo(duration_s)
    wall_s = time.perf_counter() - start
    if meshcat is not None:
        meshcat.StopRecording()
        meshcat.PublishRecording()
    log = setup.logs["state"].FindLog(root)
    t, x = log.sample_times(), log.data().T
    n = setup.plant.num_positions()
    q = x[:, :n]
    d = closest_distances(setup, q)
    frame = setup.plant.GetFrameByName(setup.scene.end_effector)
    pctx = setup.plant.CreateDefaultContext()
    err = np.empty(len(q))
    for k, qk in enumerate(q):
        setup.plant.SetPositions(pctx, qk)
        p = frame.CalcPoseInWorld(pctx).translation()
        err[k] = np.linalg.norm(p - setup.scene.p_goal_W)
    reached = np.flatnonzero(err <= GOAL_TOLERANCE_M)
    summary = {
        "robot": robot,
        "obstacles": obstacles,
        "level": "velocity" if velocity else "torque",
        "closest_distance_mm": float(d.min() * 1e3),
        "time_to_goal_s": float(t[reached[0]]) if reached.size else None,
        "final_goal_error_mm": float(err[-1] * 1e3),
        "wall_s": wall_s,
    }
    dut = setup.filter
    if dut is not None:
        ticks = dut.tick_durations_s(dut.GetMyContextFromRoot(root))
        summary["filter_tick_us"] = float(np.median(ticks) * 1e6)
        summary["filter_tick_max_us"] = float(ticks.max() * 1e6)
        summary["rows"] = len(dut.barriers)
    if setup.cloud is not None:
        status = dut.GetCloudStatus(dut.GetMyContextFromRoot(root), setup.cloud.name)
        summary["clouds"] = status.clouds
        summary["cloud_points"] = status.points
        summary["cloud_process_ms"] = status.process_s * 1e3
    return DepthCameraRun(robot, obstacles, velocity, t, q, d, summary)


def _draw_rows_while_running(simulator, setup, meshcat) -> None:
    """A monitor that draws the centres in rows (red) every camera frame."""
    if setup.cloud is None:
        return
    last = [-math.inf]

    def monitor(root):
        t = root.get_time()
        if t - last[0] >= CAMERA_PERIOD_S:
            last[0] = t
            meshcat.SetObject("rows", rows_cloud(setup, root), 0.02, Rgba(1, 0, 0, 1))
        from pydrake.systems.framework import EventStatus

        return EventStatus.Succeeded()

    simulator.set_monitor(monitor)


def comparison_markdown(rows: list[dict]) -> str:
    """The three runs' table."""

    def fmt(x, digits=1):
        return "never" if x is None else f"{x:.{digits}f}"

    lines = [
        "| obstacles | level | closest true distance (mm) | time to goal (s) | "
        "filter tick, median / max (us) | rows |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        tick = (
            f"{r['filter_tick_us']:.0f} / {r['filter_tick_max_us']:.0f}"
            if "filter_tick_us" in r
            else "-"
        )
        lines.append(
            f"| {r['obstacles']} | {r['level']} | {fmt(r['closest_distance_mm'])} | "
            f"{fmt(r['time_to_goal_s'], 2)} | {tick} | {r.get('rows', '-')} |"
        )
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = make_parser("python -m ptsf_drake.examples.depth_camera", __doc__)
    parser.add_argument("--robot", choices=ROBOTS, default="panda")
    parser.add_argument("--obstacles", choices=OBSTACLES, default="camera")
    parser.add_argument("--velocity", action="store_true")
    parser.add_argument("--meshcat", action="store_true")
    parser.add_argument("--compare", action="store_true")
    parser.add_argument("--duration", type=float, default=DURATION_S)
    args = parser.parse_args(argv)
    with exit_on_error(parser):
        meshcat = MakeLocalMeshcat() if args.meshcat else None
        if meshcat is not None:
            print(f"Meshcat: {meshcat.web_url()}")
        which = OBSTACLES[::-1] if args.compare else (args.obstacles,)
        rows = []
        for obstacles in which:
            with contextlib.redirect_stdout(sys.stderr):
                run = simulate(
                    args.robot,
                    obstacles,
                    velocity=args.velocity,
                    duration_s=args.duration,
                    meshcat=meshcat if not args.compare else None,
                )
            rows.append(run.summary)
        print(comparison_markdown(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
