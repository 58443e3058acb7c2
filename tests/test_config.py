"""SafetyFilterConfig: the filter from YAML, the Drake way (ptsf_drake/config.py)."""

import numpy as np
import pytest
from pydrake.common.yaml import yaml_load_typed
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import AddMultibodyPlantSceneGraph
from pydrake.systems.analysis import Simulator
from pydrake.systems.controllers import InverseDynamicsController
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource, LogVectorOutput

import ptsf_drake as ptsf
from ptsf_drake.config import (
    Esf,
    MakeSafetyFilterBarriers,
    MakeSchedule,
    Ptsf,
    SafetyFilterConfig,
)
from ptsf_drake.errors import ConfigurationError
from ptsf_drake.parsing import models_dir

EXAMPLE = models_dir() / "arm4_safety_filter.yaml"
Q_START, Q_GOAL = [-1.0, 0.7, 1.0, 0.6], [1.0, 0.7, 1.0, 0.6]
BALL_CENTER, BALL_RADIUS = np.array([0.69, 0.0, 0.46]), 0.12


def _arm4(builder):
    plant, scene_graph = AddMultibodyPlantSceneGraph(builder, time_step=1e-3)
    parser = Parser(plant)
    ptsf.ConfigureParser(parser)
    parser.AddModels(url="package://ptsf_drake/arm4.urdf")
    plant.Finalize()
    plant.SetDefaultPositions(Q_START)
    return plant, scene_graph


def _run(make_filter):
    """docs/api.md's arm4 with InverseDynamicsController to Q_GOAL; the filter
    from ``make_filter(builder, plant, scene_graph, torque_port)`` (None:
    unfiltered). Returns the logged q (rows: samples) and the plant."""
    builder = DiagramBuilder()
    plant, scene_graph = _arm4(builder)
    controller = builder.AddSystem(
        InverseDynamicsController(
            plant,
            kp=[16.0] * 4,
            ki=[0.0] * 4,
            kd=[8.0] * 4,
            has_reference_acceleration=False,
        )
    )
    goal = builder.AddSystem(ConstantVectorSource(np.r_[Q_GOAL, [0.0] * 4]))
    builder.Connect(
        plant.get_state_output_port(), controller.get_input_port_estimated_state()
    )
    builder.Connect(goal.get_output_port(), controller.get_input_port_desired_state())
    torque = controller.get_output_port_generalized_force()
    if make_filter is None:
        builder.Connect(torque, plant.get_actuation_input_port())
    else:
        make_filter(builder, plant, scene_graph, torque)
    log = LogVectorOutput(plant.get_state_output_port(), builder, 1e-3)
    simulator = Simulator(builder.Build())
    simulator.AdvanceTo(4.0)
    return log.FindLog(simulator.get_context()).data()[:4].T, plant


def _from_yaml(builder, plant, scene_graph, torque):
    config = ptsf.LoadSafetyFilterConfig(EXAMPLE)
    ptsf.ApplySafetyFilterConfig(
        config, builder, plant, scene_graph, nominal_torque=torque
    )


def _by_hand(builder, plant, scene_graph, torque):
    """The same filter written out as in docs/api.md."""
    ball = ptsf.SphereBarrier(center_m=BALL_CENTER, radius_m=BALL_RADIUS)
    table = ptsf.PlaneBarrier(normal=[0, 0, 1], offset_m=0.05)
    points = [ptsf.ControlPoint(frame="tool"), ptsf.ControlPoint(frame="link4")]
    barriers = ptsf.whole_arm_barriers([ball, table], points)
    barriers += ptsf.joint_limit_barriers(plant, margin_rad=0.1)
    ptsf.AddSafetyFilter(
        builder=builder,
        plant=plant,
        nominal_torque=torque,
        barriers=barriers,
        schedule=ptsf.PrescribedTimeSchedule(T=3.0, c=4.0, mu2_max=6.25, blend=2.5),
    )


def _ball_distance(plant, q, frame):
    context = plant.CreateDefaultContext()
    out = []
    for qk in q:
        plant.SetPositions(context, qk)
        p = plant.GetFrameByName(frame).CalcPoseInWorld(context).translation()
        out.append(np.linalg.norm(p - BALL_CENTER) - BALL_RADIUS)
    return np.array(out)


@pytest.fixture(scope="module")
def runs():
    return {
        "yaml": _run(_from_yaml),
        "hand": _run(_by_hand),
        "none": _run(None),
    }


def test_the_example_loads_with_drakes_own_loader():
    config = yaml_load_typed(schema=SafetyFilterConfig, filename=str(EXAMPLE))
    assert config == ptsf.LoadSafetyFilterConfig(EXAMPLE)
    assert config.schedule == Ptsf(T=3.0, c=4.0, mu2_max=6.25, blend=2.5)
    assert [type(o).__name__ for o in config.obstacles] == [
        "SphereObstacle",
        "PlaneObstacle",
    ]


def test_an_arm_from_yaml_alone_stays_clear(runs):
    """The unfiltered arm drives its tool into the ball; from the YAML file,
    the tool and link4 stay outside it (h >= 0 up to the 1-ms sampling: within
    1 mm) and every joint inside its limits less the 0.1-rad margin."""
    q_none, plant = runs["none"]
    q, _ = runs["yaml"]
    assert _ball_distance(plant, q_none, "tool").min() < -0.05
    for frame in ("tool", "link4"):
        assert _ball_distance(plant, q, frame).min() > -1e-3, frame
    lower = plant.GetPositionLowerLimits() + 0.1
    upper = plant.GetPositionUpperLimits() - 0.1
    assert np.all(q >= lower - 1e-3) and np.all(q <= upper + 1e-3)
    # It still reaches the goal.
    assert np.abs(q[-1] - Q_GOAL).max() < 0.05


def test_the_yaml_filter_is_the_hand_written_one(runs):
    """Same rows, same order, same gains: the same run to the last bit."""
    np.testing.assert_array_equal(runs["yaml"][0], runs["hand"][0])


def test_rows_follow_the_config():
    builder = DiagramBuilder()
    plant, _ = _arm4(builder)
    config = ptsf.LoadSafetyFilterConfig(EXAMPLE)
    rows = MakeSafetyFilterBarriers(config, plant)
    labels = [r.label for r in rows]
    assert labels[:4] == ["ball@tool", "ball@link4", "table@tool", "table@link4"]
    assert len(rows) == 4 + 2 * 4  # a lower and an upper row per joint
    # radius_m grows the obstacle for that point only: its distance drops by it.
    config.control_points[1].radius_m = 0.05
    grown = MakeSafetyFilterBarriers(config, plant)
    p = np.array([1.0, 0.2, 0.3])
    d = [row.barrier.distance(p) for row in rows[:4]]
    d_grown = [row.barrier.distance(p) for row in grown[:4]]
    np.testing.assert_allclose(
        d_grown, [d[0], d[1] - 0.05, d[2], d[3] - 0.05], rtol=0, atol=1e-15
    )


def test_schedules():
    ptsf_schedule = MakeSchedule(Ptsf(T=3.0, c=4.0, mu2_max=6.25, blend=2.5))
    reference = ptsf.PrescribedTimeSchedule(T=3.0, c=4.0, mu2_max=6.25, blend=2.5)
    esf = MakeSchedule(Esf(rho=1.5))
    # Through the blend into the saturation (mu2 from 5 to 7.5: 1.66-1.90 s).
    for t in np.linspace(0.0, 3.5, 71):
        assert ptsf_schedule.gains(t) == reference.gains(t)
        assert esf.gains(t) == ptsf.ExponentialSchedule(rho=1.5).gains(t)


def test_observer_and_options_from_yaml():
    text = EXAMPLE.read_text().replace("margin_rad_s2: 0.0", "") + (
        "torque_limits: {}\n"
        "disturbance_observer: {gain_per_s: [40.0]}\n"
        "margin_rad_s2: 0.02\n"
        "record_timing: true\n"
    )
    config = ptsf.LoadSafetyFilterConfig(data=text)
    builder = DiagramBuilder()
    plant, scene_graph = _arm4(builder)
    tau = builder.AddSystem(ConstantVectorSource([0.0] * 4))
    systems = ptsf.ApplySafetyFilterConfig(
        config, builder, plant, scene_graph, nominal_torque=tau.get_output_port()
    )
    dut, observer = systems.safety_filter, systems.observer
    assert dut.margin_rad_s2 == 0.02
    effort = [
        plant.get_joint_actuator(i).effort_limit()
        for i in plant.GetJointActuatorIndices()
    ]
    np.testing.assert_array_equal(dut.torque_limits[1], effort)
    np.testing.assert_array_equal(dut.torque_limits[0], -np.array(effort))
    np.testing.assert_array_equal(observer.gain_per_s, [40.0] * 4)
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    # The observer's estimate is the filter's disturbance input.
    filter_context = dut.GetMyContextFromRoot(context)
    observer_context = observer.GetMyContextFromRoot(context)
    np.testing.assert_array_equal(
        dut.get_disturbance_torque_input_port().Eval(filter_context),
        observer.get_disturbance_torque_output_port().Eval(observer_context),
    )
    assert observer.get_applied_torque_input_port().HasValue(observer_context)
    assert dut.tick_durations_s(filter_context).shape == (0,)


BAD = [
    ("periodic_s: 0.001", r"periodic_s is not a field of SafetyFilterConfig"),
    (
        "obstacles: [!SphereObstacle {center_m: [0, 0, 1], radius: 0.1}]",
        r"obstacles\[0\]\.radius is not a field of SphereObstacle",
    ),
    ("period_s: fast", r"period_s='fast' must be of type float"),
    ("record_timing: 1", r"record_timing=1 must be of type bool"),
    ("obstacles: [!Ball {radius_m: 0.1}]", r"obstacles\[0\]: the tag !Ball is unknown"),
    ("schedule: !Esf {rho: 4, T: 3}", r"schedule\.T is not a field of Esf"),
    ("control_points: {frame: tool}", r"control_points=.* must be a list"),
    ("schedule: 3", r"schedule=3 must be one of !Ptsf \{\.\.\.\}, !Esf"),
    ("[1, 2]", r"the top level \(\[1, 2\]\) must be a mapping of Safety"),
    ("# nothing\n", r"is empty; it needs at least a schedule"),
    ("", r"is empty"),
]


@pytest.mark.parametrize(("text", "message"), BAD)
def test_bad_yaml_names_the_field(text, message):
    with pytest.raises(ConfigurationError, match=message):
        ptsf.LoadSafetyFilterConfig(data=text)


BAD_VALUES = [
    ("schedule: !Ptsf {c: 4.0}", r"schedule\.T=nan must be given"),
    ("schedule: !Esf {rho: -1}", r"schedule\.rho=-1"),
    ("period_s: -0.001", r"period_s=-0.001 must be > 0"),
    ("solver: cplex", r"solver='cplex' is unknown; allowed: daqp"),
    ("margin_rad_s2: -1", r"margin_rad_s2=-1.0 must be a finite number >= 0"),
    (
        "control_points: [{frame: elbow}]\n"
        "obstacles: [!SphereObstacle {center_m: [0, 0, 1], radius_m: 0.1}]",
        r"control_points: the plant has no frame 'elbow'",
    ),
    (
        "control_points: [{frame: tool}]\n"
        "obstacles: [!SphereObstacle {center_m: [0, 0, 1], radius_m: -0.1}]",
        r"obstacles\[0\] \(sphere0\): radius_m=-0.1",
    ),
    (
        "obstacles: [!SphereObstacle {center_m: [0, 0, 1], radius_m: 0.1}]",
        r"control_points must not be empty",
    ),
    ("torque_limits: {lower: [1, 2], upper: [3, 4]}", r"torque_limits=.*4 numbers"),
    ("disturbance_observer: {gain_per_s: [5000]}", r"disturbance_observer\.gain"),
    ("scene_barriers: {robot_instances: [arm5]}", r"no model instance 'arm5'"),
    ("joint_limits: {joints: [j9]}", r"joint_limits\."),
]


@pytest.mark.parametrize(("text", "message"), BAD_VALUES)
def test_bad_values_name_the_field(text, message):
    base = "schedule: !Ptsf {T: 3.0}\n"
    config = ptsf.LoadSafetyFilterConfig(
        data=text if text.startswith("schedule") else base + text
    )
    builder = DiagramBuilder()
    plant, scene_graph = _arm4(builder)
    tau = builder.AddSystem(ConstantVectorSource([0.0] * 4))
    with pytest.raises(ConfigurationError, match=message):
        ptsf.ApplySafetyFilterConfig(
            config, builder, plant, scene_graph, nominal_torque=tau.get_output_port()
        )


def test_scene_barriers_from_yaml():
    """``scene_barriers`` with model instances by name gives the rows of
    ``ptsf.scene_barriers`` itself: a ball registered as collision geometry
    on the world, guarded on the tool."""
    from pydrake.geometry import Sphere
    from pydrake.math import RigidTransform
    from pydrake.multibody.plant import CoulombFriction

    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlantSceneGraph(builder, time_step=1e-3)
    parser = Parser(plant)
    ptsf.ConfigureParser(parser)
    (arm,) = parser.AddModels(url="package://ptsf_drake/arm4.urdf")
    plant.RegisterCollisionGeometry(
        plant.world_body(),
        RigidTransform(BALL_CENTER),
        Sphere(BALL_RADIUS),
        "ball",
        CoulombFriction(1.0, 1.0),
    )
    plant.Finalize()
    config = ptsf.LoadSafetyFilterConfig(
        data="schedule: !Ptsf {T: 3.0}\n"
        f"scene_barriers: {{robot_instances: [{plant.GetModelInstanceName(arm)}], "
        "control_points: [{frame: tool, radius_m: 0.02}], margin_m: 0.01}\n"
    )
    rows = MakeSafetyFilterBarriers(config, plant, scene_graph)
    expected = ptsf.scene_barriers(
        plant,
        scene_graph,
        robot_instances=[arm],
        control_points=[(ptsf.ControlPoint(frame="tool"), 0.02)],
        margin_m=0.01,
    )
    assert [r.label for r in rows] == [r.label for r in expected]
    p = np.array([0.9, 0.1, 0.5])
    assert [r.barrier.distance(p) for r in rows] == [
        r.barrier.distance(p) for r in expected
    ]
    # The grown ball: 0.12 + 0.02 + 0.01 m about its centre.
    assert rows[0].barrier.distance(p) == pytest.approx(
        np.linalg.norm(p - BALL_CENTER) - 0.15, abs=1e-12
    )
