"""Drake's differential IK through the velocity filter, on a position-servoed arm.

  python -m ptsf_drake.examples.teleop                      # Baxter, PTSf, headless
  python -m ptsf_drake.examples.teleop --robot panda --filter esf
  python -m ptsf_drake.examples.teleop --meshcat            # sliders move the target
  python -m ptsf_drake.examples.teleop --compare --output-dir out/

The diagram (:func:`MakeTeleopDiagram`), every ``period_s``::

  pose (scripted, or Meshcat sliders) -> DifferentialInverseKinematicsSystem
      -> commanded_velocity -> VelocitySafetyFilter (or a zero-order hold)
      -> v_safe -> Integrator -> q_d -> plant.desired_state = (q_d, v_safe)

The plant is discrete; each joint actuator has PD gains
(``JointActuator.set_controller_gains``) and a gravity feedforward on the
actuation port, as a position-controlled arm's own servo. The differential
IK and the filter both read the commanded position q_d (as Drake's
``DifferentialInverseKinematicsController`` feeds back its own integral);
the integrator is continuous, so q_d(t) = q_d(t_k) + (t - t_k) v_k is exactly
the held command the filter's sampled-data margin is about. The measured arm
follows q_d through its servo, with a lag.

``--filter``: ``ptsf`` (PrescribedTimeSchedule, T the end of the scripted
path), ``esf`` (ExponentialSchedule), ``none`` (the IK alone), ``drake`` (the
IK with Drake's own ``CollisionConstraint`` in its recipe, no filter).
``--compare`` runs the four on the same scene and path
(:func:`compare`, :func:`comparison_markdown`), measuring the closest
distances of the arm and of q_d and the time to goal at every plant step
(1 ms). The filter's cost is the task-space one by default (``--objective
task``: ``|J_E (v - v_nom)|^2 + eps |v - v_nom|^2`` at the IK's end
effector, :class:`~ptsf_drake.engine.objective.TaskSpaceObjective`), or
``--objective joint`` (``|v - v_nom|^2``). Obstacles come from the
scene (``scene_barriers``); with ``--meshcat`` the filter's h bars are drawn
(:class:`~ptsf_drake.examples.hbars.HBarsVisualizer`) and the simulation runs
at real time. The PTSf's T is the end of the scripted path (2.75 s by
default) in both modes: past T its gain stays at c mu2_max = 50 s^-1 (an ESf
with rho = 50), which is what a slider session runs on after the first
seconds.
"""

import contextlib
import json
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.geometry import Meshcat, MeshcatVisualizer, MeshcatVisualizerParams, Role
from pydrake.math import RigidTransform
from pydrake.multibody.inverse_kinematics import DifferentialInverseKinematicsSystem
from pydrake.multibody.math import SpatialVelocity
from pydrake.multibody.plant import AddMultibodyPlantSceneGraph
from pydrake.planning import (
    CollisionCheckerParams,
    DofMask,
    JointLimits,
    RobotDiagramBuilder,
    SceneGraphCollisionChecker,
)
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import BusValue, DiagramBuilder, LeafSystem
from pydrake.systems.primitives import (
    ConstantVectorSource,
    Integrator,
    Multiplexer,
    VectorLogSink,
    ZeroOrderHold,
)

from ptsf_drake.baxter.meshcat_scene import MakeLocalMeshcat
from ptsf_drake.cli import exit_on_error, finite_float, make_parser
from ptsf_drake.errors import ConfigurationError
from ptsf_drake.examples.hbars import HBarsVisualizer
from ptsf_drake.examples.teleop_scene import (
    ROBOTS,
    AddTeleopScene,
    FinalizeTeleopScene,
    RobotScene,
    SetServoGains,
    panda_control_points,
    robot_scene,
)
from ptsf_drake.scene import scene_barriers
from ptsf_drake.schedules import ExponentialSchedule, PrescribedTimeSchedule
from ptsf_drake.velocity_filter import (
    QP_SOLVED_MEASURED_VIOLATION as MEASURED_VIOLATION,
)
from ptsf_drake.velocity_filter import TaskSpaceObjective, VelocitySafetyFilter

METHODS = ("ptsf", "esf", "drake", "none")
METHOD_LABELS = {
    "ptsf": "PTSf (VelocitySafetyFilter)",
    "esf": "ESf (VelocitySafetyFilter)",
    "drake": "Drake CollisionConstraint (DiffIK recipe)",
    "none": "none (DiffIK alone)",
}
PERIOD_S = 2e-3
"""The IK's and the filter's period (both run at 500 Hz)."""
PLANT_STEP_S = 1e-3
DURATION_S = 6.0
"""Simulated seconds of a headless run: every method arrives within them on
both robots (the latest, the ESf on the Panda, at 2.90 s, and 3.68 s with
``--k-vx 1``; docs/velocity.md)."""
HOLD_S = 0.25
"""The scripted path waits this long at the start pose."""
NEAR_CONTACT_M = 0.05
"""'Near contact': the closest robot-obstacle distance below 5 cm."""
GOAL_TOLERANCE_M = 0.01
"""'Goal reached': the end effector within 1 cm of the goal position."""
TRACK_ORIENTATION = False
K_VX = 0.02
"""The IK's pose gain: Vd = K_VX (X_desired - X) / period_s = 10 s^-1 times
the pose error at 2 ms. With K_VX = 1 (dead-beat) Vd sits at its clamp
``Vd_TG_limit`` per component, which pins the end effector to the
target's line across it and pushes along it: any filter then stalls it in
front of an obstacle on that line. A proportional pull slides around."""
PTSF_C = 2.0
PTSF_MU2_MAX = 25.0
ESF_RHO = 4.0
OBJECTIVES = ("task", "joint")
"""The filter's cost: ``task`` (default), ``|J_E (v - v_nom)|^2 + eps |v -
v_nom|^2`` at the end effector (:class:`TaskSpaceObjective`, the IK's frame:
the hand keeps its commanded motion along an obstacle), or ``joint``, ``|v -
v_nom|^2``."""
OBJECTIVE_EPS_M2 = 1e-3
"""The task-space objective's eps (m^2): the joints' own weight."""
ACCELERATION_LIMIT = 20.0
"""The filter's |v - v_prev| / dt bound (rad/s^2): its sampled-data margin
then uses the tick's box v_prev +- a dt instead of the velocity limits (a
margin ~ |v|^2 of the motion, not of the limits)."""


def _check_method(method: str) -> str:
    if method not in METHODS:
        raise ConfigurationError(
            f"filter={method!r} is not one of {', '.join(METHODS)}"
        )
    return method


def _check_tracking_error(value, scene: RobotScene):
    """e_bar (rad per joint) from ``value``: ``"scene"``, None or numbers."""
    if isinstance(value, str):
        if value != "scene":
            raise ConfigurationError(
                f"tracking_error_rad={value!r} must be 'scene', None or e_bar "
                "(rad, one number or one per joint)"
            )
        return np.array(scene.tracking_error_rad)
    if value is None:
        return None
    e_bar = np.asarray(value, dtype=float)
    if e_bar.size == 1:
        e_bar = np.full(scene.q_start.shape, float(e_bar.reshape(-1)[0]))
    if e_bar.shape != scene.q_start.shape or not (
        np.all(np.isfinite(e_bar)) and np.all(e_bar > 0)
    ):
        raise ConfigurationError(
            f"tracking_error_rad={value!r} must be finite and > 0 (rad, one "
            f"number or {scene.q_start.size})"
        )
    return e_bar.copy()


def _check_positive(value, name: str) -> float:
    if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
        raise ConfigurationError(f"{name}={value!r} must be a number > 0")
    return float(value)


@contextlib.contextmanager
def _quiet_stdout():
    """Drake's OSQP (the IK's QP) prints "Polishing not needed ..." to the C
    stdout at every tick whatever its verbosity: file descriptor 1 goes to
    /dev/null meanwhile (Python's own sys.stdout is flushed first)."""
    sys.stdout.flush()
    try:
        saved = os.dup(1)
    except OSError:  # no file descriptor 1 (some embedded interpreters)
        yield
        return
    with open(os.devnull, "w") as null:
        os.dup2(null.fileno(), 1)
        try:
            yield
        finally:
            os.dup2(saved, 1)
            os.close(saved)


def min_jerk(s: float) -> float:
    """The quintic 10 s^3 - 15 s^4 + 6 s^5 on [0, 1], clamped outside."""
    s = min(max(s, 0.0), 1.0)
    return s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)


class PoseCommand(LeafSystem):
    """The desired end-effector pose, as the IK's ``BusValue``: a scripted
    straight line (minimum jerk, ``move_s`` long after ``HOLD_S``) from the
    start pose to the goal position at the start orientation, or, with
    ``meshcat``, the start pose moved by three sliders (dx, dy, dz from the
    start position)."""

    def __init__(self, key: str, X_WE0: RigidTransform, p_goal_W, move_s: float,
                 meshcat: Meshcat | None = None):  # fmt: skip
        super().__init__()
        self._key = key
        self._X0 = X_WE0
        self._p0 = X_WE0.translation().copy()
        self._p1 = np.asarray(p_goal_W, float)
        self._move_s = move_s
        self._meshcat = meshcat
        if meshcat is not None:
            for axis in "xyz":
                meshcat.AddSlider(f"target d{axis} (m)", -0.6, 0.6, 0.005, 0.0)
        self.DeclareAbstractOutputPort(
            "desired_poses", lambda: AbstractValue.Make(BusValue()), self._Calc
        )

    def position(self, t: float) -> np.ndarray:
        if self._meshcat is not None:
            return self._p0 + np.array(
                [self._meshcat.GetSliderValue(f"target d{a} (m)") for a in "xyz"]
            )
        s = min_jerk((t - HOLD_S) / self._move_s)
        return self._p0 + s * (self._p1 - self._p0)

    def _Calc(self, context, value):
        X = RigidTransform(self._X0.rotation(), self.position(context.get_time()))
        bus = value.get_mutable_value()
        bus.Set(self._key, AbstractValue.Make(X))


class GravityFeedforward(LeafSystem):
    """u_ff = -tau_g(q): the servo's gravity compensation (actuation port)."""

    def __init__(self, plant):
        super().__init__()
        self._plant = plant
        self._context = plant.CreateDefaultContext()
        n = plant.num_positions()
        self._n = n
        self.DeclareVectorInputPort("state", 2 * n)
        self.DeclareVectorOutputPort("actuation", n, self._Calc)

    def _Calc(self, context, output):
        q = self.get_input_port().Eval(context)[: self._n]
        self._plant.SetPositions(self._context, q)
        output.SetFromVector(-self._plant.CalcGravityGeneralizedForces(self._context))


@dataclass
class TeleopDiagram:
    """What :func:`MakeTeleopDiagram` returns."""

    diagram: object
    plant: object
    scene_graph: object
    robot: object
    scene: RobotScene
    method: str
    diff_ik: DifferentialInverseKinematicsSystem
    filter: VelocitySafetyFilter | None
    barriers: list
    pose: PoseCommand
    logs: dict = field(default_factory=dict)
    T: float = 0.0


def MakeTeleopDiagram(
    robot: str = "baxter",
    method: str = "ptsf",
    *,
    move_s: float = 2.5,
    period_s: float = PERIOD_S,
    k_vx: float = K_VX,
    acceleration_limit: float = ACCELERATION_LIMIT,
    objective: str = "task",
    tracking_error_rad=None,
    meshcat: Meshcat | None = None,
) -> TeleopDiagram:
    """The example's diagram (module docstring) for ``robot`` and ``method``
    (``k_vx``: the IK's pose gain K_VX; ``acceleration_limit``: the filter's,
    rad/s^2; ``objective``: the filter's cost, one of ``OBJECTIVES``;
    ``tracking_error_rad``: the servo's e_bar per joint for the filter's
    tracking margin (the rows on q_d, the measured arm's h reported), or
    ``"scene"`` for the scene's; None (default): the filter on q_d alone,
    no guarantee at the measured arm; docs/velocity.md, "Safe where the arm
    is")."""
    scene = robot_scene(robot)
    method = _check_method(method)
    e_bar = _check_tracking_error(tracking_error_rad, scene)
    move_s = _check_positive(move_s, "move_s")
    period_s = _check_positive(period_s, "period_s")
    k_vx = _check_positive(k_vx, "k_vx")
    acceleration_limit = _check_positive(acceleration_limit, "acceleration_limit")
    if objective not in OBJECTIVES:
        raise ConfigurationError(
            f"objective={objective!r} is not one of {', '.join(OBJECTIVES)}"
        )

    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlantSceneGraph(builder, PLANT_STEP_S)
    instance = AddTeleopScene(plant, scene)
    FinalizeTeleopScene(plant, scene_graph, instance)
    SetServoGains(plant, scene, instance)
    n = plant.num_positions()

    # Drake's collision checker owns its own copy of the scene.
    rdb = RobotDiagramBuilder(time_step=0.0)
    checker_robot = AddTeleopScene(rdb.plant(), scene)
    FinalizeTeleopScene(rdb.plant(), rdb.scene_graph(), checker_robot)
    checker = SceneGraphCollisionChecker(
        CollisionCheckerParams(
            model=rdb.Build(),
            robot_model_instances=[checker_robot],
            edge_step_size=0.05,
            env_collision_padding=0.0,
        )
    )
    ik_plant = checker.plant()
    active = DofMask(n, True)
    limits = JointLimits(
        ik_plant.GetPositionLowerLimits(),
        ik_plant.GetPositionUpperLimits(),
        -scene.velocity_limit,
        scene.velocity_limit,
        np.full(n, -np.inf),
        np.full(n, np.inf),
    )
    D = DifferentialInverseKinematicsSystem
    recipe = D.Recipe()
    ee_key = ik_plant.GetFrameByName(scene.end_effector).scoped_name().to_string()
    masks = {} if TRACK_ORIENTATION else {ee_key: np.array([0, 0, 0, 1, 1, 1.0])}
    recipe.AddIngredient(
        D.LeastSquaresCost(D.LeastSquaresCost.Config(cartesian_axis_masks=masks))
    )
    recipe.AddIngredient(
        D.JointCenteringCost(D.JointCenteringCost.Config(posture_gain=0.2))
    )
    recipe.AddIngredient(
        D.JointVelocityLimitConstraint(D.JointVelocityLimitConstraint.Config(), limits)
    )
    if method == "drake":
        recipe.AddIngredient(
            D.CollisionConstraint(
                D.CollisionConstraint.Config(
                    safety_distance=0.0, influence_distance=0.1
                )
            )
        )
    ee = ik_plant.GetFrameByName(scene.end_effector)
    diff_ik = builder.AddNamedSystem(
        "diff_ik",
        D(
            recipe=recipe,
            task_frame=ik_plant.world_frame().scoped_name().to_string(),
            collision_checker=checker,
            active_dof=active,
            time_step=period_s,
            K_VX=k_vx,
            Vd_TG_limit=SpatialVelocity(w=np.full(3, 1.0), v=np.full(3, 0.5)),
        ),
    )
    context = plant.CreateDefaultContext()
    X_WE0 = plant.GetFrameByName(scene.end_effector).CalcPoseInWorld(context)
    pose = builder.AddNamedSystem(
        "pose_command",
        PoseCommand(
            ee.scoped_name().to_string(), X_WE0, scene.p_goal_W, move_s, meshcat
        ),
    )
    builder.Connect(
        pose.get_output_port(), diff_ik.get_input_port_desired_cartesian_poses()
    )
    posture = builder.AddSystem(ConstantVectorSource(scene.q_start))
    builder.Connect(posture.get_output_port(), diff_ik.get_input_port_nominal_posture())

    integrator = builder.AddNamedSystem("integrator", Integrator(n))
    q_d = integrator.get_output_port()
    builder.Connect(q_d, diff_ik.get_input_port_position())
    T = HOLD_S + move_s
    barriers, dut = [], None
    if method in ("ptsf", "esf"):
        if scene.name == "panda":
            points = panda_control_points(plant, scene_graph, instance)
            # The octahedron (Convex): exact point-to-polytope rows.
            barriers = scene_barriers(
                plant, scene_graph, robot_instances=[instance], control_points=points
            )
        else:
            barriers = scene_barriers(plant, scene_graph, robot_instances=[instance])
        schedule = (
            PrescribedTimeSchedule(T=T, c=PTSF_C, mu2_max=PTSF_MU2_MAX)
            if method == "ptsf"
            else ExponentialSchedule(rho=ESF_RHO)
        )
        dut = builder.AddNamedSystem(
            "velocity_safety_filter",
            VelocitySafetyFilter(
                plant=plant,
                barriers=barriers,
                schedule=schedule,
                period_s=period_s,
                velocity_limits=(-scene.velocity_limit, scene.velocity_limit),
                acceleration_limit=acceleration_limit,
                objective=(
                    TaskSpaceObjective(scene.end_effector, eps_m2=OBJECTIVE_EPS_M2)
                    if objective == "task"
                    else None
                ),
                **(
                    {"positions_input": True}
                    if e_bar is None
                    else {"set_point_input": True, "tracking_error_rad": e_bar}
                ),
            ),
        )
        if e_bar is None:
            builder.Connect(q_d, dut.get_state_input_port())
        else:  # the rows on q_d with the margin; the measured arm's h reported
            builder.Connect(plant.get_state_output_port(), dut.get_state_input_port())
            builder.Connect(q_d, dut.get_set_point_input_port())
        builder.Connect(
            diff_ik.get_output_port_commanded_velocity(),
            dut.get_nominal_velocity_input_port(),
        )
        v_cmd = dut.get_safe_velocity_output_port()
    else:
        hold = builder.AddNamedSystem("hold", ZeroOrderHold(period_s, n))
        builder.Connect(
            diff_ik.get_output_port_commanded_velocity(), hold.get_input_port()
        )
        v_cmd = hold.get_output_port()
    builder.Connect(v_cmd, integrator.get_input_port())
    mux = builder.AddSystem(Multiplexer([n, n]))
    builder.Connect(q_d, mux.get_input_port(0))
    builder.Connect(v_cmd, mux.get_input_port(1))
    builder.Connect(mux.get_output_port(), plant.get_desired_state_input_port(instance))
    gravity = builder.AddNamedSystem("gravity_feedforward", GravityFeedforward(plant))
    builder.Connect(plant.get_state_output_port(), gravity.get_input_port())
    builder.Connect(gravity.get_output_port(), plant.get_actuation_input_port())

    logs = {}
    for name, port, size in (
        ("state", plant.get_state_output_port(), 2 * n),
        ("q_d", q_d, n),
        ("v_cmd", v_cmd, n),
        ("v_nom", diff_ik.get_output_port_commanded_velocity(), n),
    ):
        sink = builder.AddNamedSystem(f"log_{name}", VectorLogSink(size, period_s))
        builder.Connect(port, sink.get_input_port())
        logs[name] = sink
    # The arm and q_d at every plant step (the closest distances' samples).
    for name, port, size in (
        ("state_step", plant.get_state_output_port(), 2 * n),
        ("q_d_step", q_d, n),
    ):
        sink = builder.AddNamedSystem(f"log_{name}", VectorLogSink(size, PLANT_STEP_S))
        builder.Connect(port, sink.get_input_port())
        logs[name] = sink
    if dut is not None:
        size = dut.get_diagnostics_output_port().size()
        sink = builder.AddNamedSystem("log_diagnostics", VectorLogSink(size, period_s))
        builder.Connect(dut.get_diagnostics_output_port(), sink.get_input_port())
        logs["diagnostics"] = sink
    if meshcat is not None:
        MeshcatVisualizer.AddToBuilder(
            builder,
            scene_graph,
            meshcat,
            MeshcatVisualizerParams(role=Role.kIllustration),
        )
        if dut is not None:
            bars = builder.AddNamedSystem(
                "h_bars",
                HBarsVisualizer(meshcat, [b.label for b in barriers], dut),
            )
            builder.Connect(dut.get_diagnostics_output_port(), bars.get_input_port())
    diagram = builder.Build()
    return TeleopDiagram(
        diagram=diagram,
        plant=plant,
        scene_graph=scene_graph,
        robot=instance,
        scene=scene,
        method=method,
        diff_ik=diff_ik,
        filter=dut,
        barriers=barriers,
        pose=pose,
        logs=logs,
        T=T,
    )


# ---- a run and its measures ----------------------------------------------------


@dataclass
class TeleopRun:
    """A simulated run: its logs (every ``period_s``; the arm and q_d also
    at every plant step, ``PLANT_STEP_S``) and :func:`measure`'s summary."""

    robot: str
    method: str
    t: np.ndarray
    q: np.ndarray
    v: np.ndarray
    q_d: np.ndarray
    v_cmd: np.ndarray
    v_nom: np.ndarray
    distance_m: np.ndarray
    """Closest SceneGraph signed distance robot-obstacle, measured arm (at
    ``t``)."""
    distance_commanded_m: np.ndarray
    """The same at the commanded position q_d."""
    p_ee: np.ndarray
    summary: dict
    t_step: np.ndarray = field(default_factory=lambda: np.empty(0))
    """Every plant step's time."""
    q_step: np.ndarray = field(default_factory=lambda: np.empty((0, 0)))
    q_d_step: np.ndarray = field(default_factory=lambda: np.empty((0, 0)))
    distance_step_m: np.ndarray = field(default_factory=lambda: np.empty(0))
    """The measured arm's closest distance at every plant step."""
    distance_commanded_step_m: np.ndarray = field(default_factory=lambda: np.empty(0))
    """q_d's at every plant step."""
    p_ee_step: np.ndarray = field(default_factory=lambda: np.empty((0, 3)))


def simulate_teleop(
    robot: str = "baxter",
    method: str = "ptsf",
    *,
    duration_s: float = DURATION_S,
    move_s: float = 2.5,
    period_s: float = PERIOD_S,
    k_vx: float = K_VX,
    acceleration_limit: float = ACCELERATION_LIMIT,
    objective: str = "task",
    tracking_error_rad=None,
    meshcat: Meshcat | None = None,
    realtime_rate: float = 0.0,
    tick_samples: int = 200,
) -> TeleopRun:
    """Builds and simulates the example; returns the run with its measures."""
    duration_s = _check_positive(duration_s, "duration_s")
    teleop = MakeTeleopDiagram(
        robot,
        method,
        move_s=move_s,
        period_s=period_s,
        k_vx=k_vx,
        acceleration_limit=acceleration_limit,
        objective=objective,
        tracking_error_rad=tracking_error_rad,
        meshcat=meshcat,
    )
    plant, diagram = teleop.plant, teleop.diagram
    simulator = Simulator(diagram)
    context = simulator.get_mutable_context()
    integrator = diagram.GetSubsystemByName("integrator")
    integrator.set_integral_value(
        integrator.GetMyMutableContextFromRoot(context), teleop.scene.q_start
    )
    simulator.set_target_realtime_rate(realtime_rate)
    with _quiet_stdout():
        simulator.Initialize()
        simulator.AdvanceTo(duration_s)
    logs = {k: s.FindLog(context) for k, s in teleop.logs.items()}
    t = logs["state"].sample_times()
    n = plant.num_positions()
    x = logs["state"].data().T
    q, v = x[:, :n], x[:, n:]
    k = min(len(t), logs["q_d"].data().shape[1])
    run = TeleopRun(
        robot=robot,
        method=method,
        t=t[:k],
        q=q[:k],
        v=v[:k],
        q_d=logs["q_d"].data().T[:k],
        v_cmd=logs["v_cmd"].data().T[:k],
        v_nom=logs["v_nom"].data().T[:k],
        distance_m=np.empty(0),
        distance_commanded_m=np.empty(0),
        p_ee=np.empty((0, 3)),
        summary={},
    )
    run.t_step = logs["state_step"].sample_times()
    k = min(len(run.t_step), logs["q_d_step"].data().shape[1])
    run.t_step = run.t_step[:k]
    run.q_step = logs["state_step"].data().T[:k, :n]
    run.q_d_step = logs["q_d_step"].data().T[:k]
    run.distance_step_m, run.p_ee_step = _distances(teleop, run.q_step)
    run.distance_commanded_step_m, _ = _distances(teleop, run.q_d_step)
    # The 2 ms samples are plant steps: their distances are the steps'.
    at = np.minimum(np.searchsorted(run.t_step, run.t - 1e-9), k - 1)
    if np.allclose(run.t_step[at], run.t, atol=1e-9, rtol=0) and np.allclose(
        run.q_step[at], run.q, atol=1e-12, rtol=0
    ):
        run.distance_m, run.p_ee = run.distance_step_m[at], run.p_ee_step[at]
        run.distance_commanded_m = run.distance_commanded_step_m[at]
    else:  # a period that is no multiple of the plant step
        run.distance_m, run.p_ee = _distances(teleop, run.q)
        run.distance_commanded_m, _ = _distances(teleop, run.q_d)
    run.summary = measure(teleop, run, period_s)
    with _quiet_stdout():
        run.summary.update(_ticks(teleop, run, tick_samples))
    run.summary.update(
        h_measured_min=None, measured_violation_ticks=0, tracking_error_ratio_max=None
    )
    if "diagnostics" in logs:
        sl = teleop.filter.diagnostics_slices()
        diag = logs["diagnostics"].data()[:, 1:]  # the t = 0 sample precedes the
        # filter's initialization tick
        run.summary["h_min"] = float(diag[sl["h"]].min())
        run.summary["h_measured_min"] = float(diag[sl["h_measured"]].min())
        run.summary["measured_violation_ticks"] = int(
            np.count_nonzero(diag[sl["measured_violation"]][0] > 0)
        )
        run.summary["tracking_error_ratio_max"] = (
            float(diag[sl["tracking_error_ratio"]].max())
            if teleop.filter.tracking_error_rad is not None
            else None
        )
        run.summary["qp_failures"] = int(diag[sl["qp_failures"]].max())
        status = diag[sl["qp_status"]][0]
        # Solved, but a row is violated at the measured arm: not a failure of
        # the QP (counted in measured_violation_ticks).
        failed = np.flatnonzero((status != 0) & (status != MEASURED_VIOLATION))
        run.summary["qp_failures_note"] = qp_failures_note(
            logs["diagnostics"].sample_times()[1:][failed], status[failed]
        )
    return run


# What the filter commanded on a tick whose QP had no solution (the
# VelocitySafetyFilter's qp_status; its module docstring).
_FALLBACKS = {
    1: "stopped (v = 0, certified: every h unchanged over the tick)",
    2: "stopped (v = 0, not certified: a moving obstacle approaches)",
    3: "relaxed (the least violation of the rows)",
}


def qp_failures_note(t: np.ndarray, status: np.ndarray) -> str:
    """What ``qp_failures`` means for a run: the ticks (times ``t``, statuses
    ``status`` != 0) whose QP had no solution (the rows, the velocity limits
    and the acceleration bound could not all hold) and what the filter did.
    A certified stop is safe; a few are expected where the acceleration
    bound meets a binding row; uncertified stops or relaxations are not."""
    if not len(t):
        return "none: every tick's QP had a solution"
    kinds = ", ".join(
        f"{int(np.sum(status == s))} {what}"
        for s, what in _FALLBACKS.items()
        if np.any(status == s)
    )
    when = ", ".join(f"{x:.3f}" for x in t[:5]) + (" ..." if len(t) > 5 else "")
    verdict = (
        "safe: a certified stop keeps every static row exactly"
        if np.all(status == 1)
        else "check the run: not every fallback is certified"
    )
    return (
        f"{len(t)} tick(s) whose QP had no solution (the rows with the velocity "
        f"and acceleration bounds), at t = {when} s: {kinds}; {verdict}"
    )


def _distances(teleop: TeleopDiagram, Q: np.ndarray):
    """Per row of Q: the least signed distance between a robot's collision
    geometry and an obstacle (SceneGraph, ComputeSignedDistancePairwiseClosestPoints;
    the robot's self pairs are filtered out), and the end effector's position."""
    plant, scene_graph = teleop.plant, teleop.scene_graph
    context = teleop.diagram.CreateDefaultContext()
    plant_context = plant.GetMyMutableContextFromRoot(context)
    sg_context = scene_graph.GetMyContextFromRoot(context)
    frame = plant.GetFrameByName(teleop.scene.end_effector)
    d = np.empty(len(Q))
    p = np.empty((len(Q), 3))
    for k, qk in enumerate(Q):
        plant.SetPositions(plant_context, teleop.robot, qk)
        query = scene_graph.get_query_output_port().Eval(sg_context)
        pairs = query.ComputeSignedDistancePairwiseClosestPoints(1.0)
        d[k] = min((x.distance for x in pairs), default=np.inf)
        p[k] = frame.CalcPoseInWorld(plant_context).translation()
    return d, p


SUMMARY_FIELDS = (
    "robot",
    "method",
    "closest_distance_mm",
    "closest_distance_commanded_mm",
    "time_near_contact_s",
    "peak_accel_near_contact",
    "peak_jerk_near_contact",
    "time_to_goal_s",
    "final_goal_error_mm",
    "ik_tick_us",
    "filter_tick_us",
    "rows",
    "h_measured_min",
    "measured_violation_ticks",
    "tracking_error_ratio_max",
)


def measure(teleop: TeleopDiagram, run: TeleopRun, period_s: float) -> dict:
    """The comparison's measures of a run.

    - ``closest_distance_mm``: the least robot-obstacle signed distance of the
      measured arm (SceneGraph; < 0: in contact) over every plant step
      (``PLANT_STEP_S``); ``closest_distance_commanded_mm`` the same at q_d.
    - ``peak_accel_near_contact``, ``peak_jerk_near_contact``: max over joints
      and over the samples "near contact" (closest distance < ``NEAR_CONTACT_M``
      = 5 cm) of |a_j| and |j_j|, from finite differences of the measured joint
      velocities sampled every ``period_s`` (rad/s^2, rad/s^3); None if the
      run never comes near.
    - ``time_to_goal_s``: the first plant step at which the end effector is
      within ``GOAL_TOLERANCE_M`` = 1 cm of the goal position (None: never).
    - ``final_goal_error_mm``: at the end of the run.
    """
    t, d = run.t, run.distance_m
    a = np.diff(run.v, axis=0) / period_s
    j = np.diff(a, axis=0) / period_s
    near = d < NEAR_CONTACT_M
    near_a = near[1:] | near[:-1]
    near_j = near[2:] | near[1:-1] | near[:-2]
    fine = len(run.t_step) > 0
    t_goal, p_ee = (run.t_step, run.p_ee_step) if fine else (t, run.p_ee)
    err = np.linalg.norm(p_ee - teleop.scene.p_goal_W, axis=1)
    reached = np.flatnonzero(err <= GOAL_TOLERANCE_M)
    d_arm = run.distance_step_m if fine else d
    d_cmd = run.distance_commanded_step_m if fine else run.distance_commanded_m
    return {
        "robot": run.robot,
        "method": run.method,
        "closest_distance_mm": float(d_arm.min() * 1e3),
        "closest_distance_commanded_mm": float(d_cmd.min() * 1e3),
        "time_near_contact_s": float(near.sum() * period_s),
        "peak_accel_near_contact": float(np.abs(a[near_a]).max())
        if near_a.any()
        else None,
        "peak_jerk_near_contact": float(np.abs(j[near_j]).max())
        if near_j.any()
        else None,
        "time_to_goal_s": float(t_goal[reached[0]]) if reached.size else None,
        "final_goal_error_mm": float(err[-1] * 1e3),
    }


def _ticks(teleop: TeleopDiagram, run: TeleopRun, samples: int) -> dict:
    """Wall time of one tick of the IK (its commanded_velocity) and of the
    filter (its discrete update), replayed on ``samples`` logged inputs
    spread over the run (each a fresh input, so nothing is cached): median
    and max, in microseconds."""
    out = {}
    index = np.linspace(0, len(run.t) - 1, min(samples, len(run.t))).astype(int)
    ik = teleop.diff_ik
    ik_context = ik.CreateDefaultContext()
    ik.get_input_port_nominal_posture().FixValue(ik_context, teleop.scene.q_start)
    pose_context = teleop.pose.CreateDefaultContext()
    times = []
    for k in index:
        pose_context.SetTime(run.t[k])
        ik.get_input_port_desired_cartesian_poses().FixValue(
            ik_context, teleop.pose.get_output_port().Eval(pose_context)
        )
        ik.get_input_port_position().FixValue(ik_context, run.q_d[k])
        start = time.perf_counter()
        ik.get_output_port_commanded_velocity().Eval(ik_context)
        times.append(time.perf_counter() - start)
    out["ik_tick_us"] = _median_max(times)
    dut = teleop.filter
    if dut is not None:
        ctx = dut.CreateDefaultContext()
        servo = dut.tracking_error_rad is not None
        times = []
        for k in index:
            ctx.SetTime(run.t[k])
            if servo:  # the measured arm on state, q_d on set_point
                dut.get_state_input_port().FixValue(
                    ctx, np.concatenate([run.q[k], run.v[k]])
                )
                dut.get_set_point_input_port().FixValue(ctx, run.q_d[k])
            else:
                dut.get_state_input_port().FixValue(ctx, run.q_d[k])
            dut.get_nominal_velocity_input_port().FixValue(ctx, run.v_nom[k])
            # The command of the tick before: the acceleration bound's start.
            dut.SetHeldOutput(ctx, run.v_cmd[k - 1] if k else np.zeros(run.q.shape[1]))
            start = time.perf_counter()
            dut.EvalUniquePeriodicDiscreteUpdate(ctx)
            times.append(time.perf_counter() - start)
        out["filter_tick_us"] = _median_max(times)
        out["rows"] = len(teleop.barriers)
    else:
        out["filter_tick_us"] = None
        out["rows"] = 0
    return out


def _median_max(seconds) -> dict:
    us = np.asarray(seconds) * 1e6
    return {"median": float(np.median(us)), "max": float(us.max())}


# ---- the comparison -------------------------------------------------------------


def compare(
    robot: str = "baxter", *, duration_s: float = DURATION_S, move_s: float = 2.5,
    k_vx: float = K_VX, acceleration_limit: float = ACCELERATION_LIMIT,
    objective: str = "task", tracking_error_rad=None, tick_samples: int = 200,
    progress: bool = False,
) -> list[dict]:  # fmt: skip
    """The four methods (``METHODS``) on the same scene and scripted path:
    each run's :func:`measure` summary and ticks. ``progress``: a line on
    stderr as each method starts and ends."""
    rows = []
    start = time.perf_counter()
    for k, m in enumerate(METHODS, 1):
        if progress:
            print(f"[{k}/{len(METHODS)}] {METHOD_LABELS[m]} ...", file=sys.stderr)
        rows.append(
            simulate_teleop(
                robot,
                m,
                duration_s=duration_s,
                move_s=move_s,
                k_vx=k_vx,
                acceleration_limit=acceleration_limit,
                objective=objective,
                tracking_error_rad=tracking_error_rad,
                tick_samples=tick_samples,
            ).summary
        )
        if progress:
            print(
                f"[{k}/{len(METHODS)}] done, {time.perf_counter() - start:.0f} s "
                "elapsed",
                file=sys.stderr,
            )
    return rows


def _fmt(x, digits=1):
    return "never" if x is None else f"{x:.{digits}f}"


def comparison_markdown(rows: list[dict]) -> str:
    """The comparison as a markdown table."""
    lines = [
        "| robot | method | closest distance, arm, every 1 ms step (mm) "
        "| at q_d (mm) "
        "| peak accel. near contact (rad/s²) | peak jerk near contact (rad/s³) "
        "| time to goal (s) | IK tick (µs, median/max) "
        "| filter tick (µs, median/max) | rows | tracking error / e_bar (max) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        ft = r["filter_tick_us"]
        lines.append(
            f"| {r['robot']} | {METHOD_LABELS[r['method']]} "
            f"| {_fmt(r['closest_distance_mm'], 2)} "
            f"| {_fmt(r['closest_distance_commanded_mm'], 2)} "
            f"| {_fmt(r['peak_accel_near_contact'])} "
            f"| {_fmt(r['peak_jerk_near_contact'], 0)} "
            f"| {_fmt(r['time_to_goal_s'], 2)} "
            f"| {r['ik_tick_us']['median']:.0f} / {r['ik_tick_us']['max']:.0f} "
            f"| {'-' if ft is None else f'{ft["median"]:.0f} / {ft["max"]:.0f}'} "
            f"| {r['rows']} "
            f"| {_fmt(r.get('tracking_error_ratio_max'), 2).replace('never', '-')} |"
        )
    return "\n".join(lines) + "\n"


# ---- the command line -------------------------------------------------------------


def main(argv=None) -> int:
    parser = make_parser("python -m ptsf_drake.examples.teleop", __doc__)
    parser.add_argument("--robot", choices=ROBOTS, default="baxter")
    parser.add_argument("--filter", choices=METHODS, default="ptsf")
    parser.add_argument(
        "--compare", action="store_true", help="run the four methods; print the table"
    )
    parser.add_argument("--meshcat", action="store_true", help="sliders, h bars")
    parser.add_argument(
        "--duration", type=finite_float, default=None,
        help=f"simulated seconds (default {DURATION_S:g}: every method arrives; "
        "60 with --meshcat)",
    )  # fmt: skip
    parser.add_argument(
        "--move", type=finite_float, default=2.5,
        help="seconds of the scripted path from start to goal",
    )  # fmt: skip
    parser.add_argument(
        "--k-vx", type=finite_float, default=K_VX,
        help=f"the IK's pose gain K_VX (default {K_VX})",
    )  # fmt: skip
    parser.add_argument(
        "--acceleration-limit", type=finite_float, default=ACCELERATION_LIMIT,
        help="the filter's |v - v_prev| / dt bound, rad/s^2 "
        f"(default {ACCELERATION_LIMIT:g})",
    )  # fmt: skip
    parser.add_argument(
        "--objective", choices=OBJECTIVES, default="task",
        help="the filter's cost: task (|J_E dv|^2 + eps |dv|^2 at the end "
        "effector, default) or joint (|dv|^2)",
    )  # fmt: skip
    parser.add_argument(
        "--tracking-error", choices=("none", "scene"), default="none",
        help="the filter's tracking margin for the servo: none (the rows on "
        "q_d, default) or scene (the scene's e_bar per joint: the rows on q_d "
        "with the margin that keeps h >= 0 at the measured arm while "
        "|q - q_d| <= e_bar)",
    )  # fmt: skip
    parser.add_argument("--output-dir", type=Path, default=None)
    args = parser.parse_args(argv)
    e_bar = None if args.tracking_error == "none" else "scene"
    with exit_on_error(parser):
        if args.compare and args.meshcat:
            raise ConfigurationError("--compare runs headless: drop --meshcat")
        duration = args.duration
        if duration is None:
            duration = 60.0 if args.meshcat else DURATION_S
        _check_positive(duration, "--duration")
        _check_positive(args.move, "--move")
        _check_positive(args.k_vx, "--k-vx")
        _check_positive(args.acceleration_limit, "--acceleration-limit")
        if args.compare:
            rows = compare(
                args.robot,
                duration_s=duration,
                move_s=args.move,
                k_vx=args.k_vx,
                acceleration_limit=args.acceleration_limit,
                objective=args.objective,
                tracking_error_rad=e_bar,
                progress=True,
            )
            table = comparison_markdown(rows)
            print(table, end="")
            if args.output_dir is not None:
                args.output_dir.mkdir(parents=True, exist_ok=True)
                (args.output_dir / "comparison.json").write_text(
                    json.dumps(rows, indent=2) + "\n"
                )
                (args.output_dir / "comparison.md").write_text(table)
            return 0
        meshcat = None
        if args.meshcat:
            meshcat = MakeLocalMeshcat(port=None, quiet=False)
            print(f"Meshcat: {meshcat.web_url()} (the sliders move the target)")
        run = simulate_teleop(
            args.robot,
            args.filter,
            duration_s=duration,
            move_s=args.move,
            k_vx=args.k_vx,
            acceleration_limit=args.acceleration_limit,
            objective=args.objective,
            tracking_error_rad=e_bar,
            meshcat=meshcat,
            realtime_rate=1.0 if meshcat is not None else 0.0,
        )
        print(json.dumps(run.summary, indent=2))
        if args.output_dir is not None:
            args.output_dir.mkdir(parents=True, exist_ok=True)
            (args.output_dir / "summary.json").write_text(
                json.dumps(run.summary, indent=2) + "\n"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
