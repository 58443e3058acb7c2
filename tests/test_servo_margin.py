"""Safe where the arm is (docs/velocity.md, "Safe where the arm is"): the
tracking margin of a position-servoed arm, the rows' Lipschitz bounds in q,
h at the measured state and its flag, the servo's wiring and its refusals.

``python tests/test_servo_margin.py`` prints the servoed run's figures."""

import itertools
import math
import warnings

import numpy as np
import pytest
from pydrake.geometry import Role
from pydrake.multibody.plant import AddMultibodyPlantSceneGraph
from pydrake.multibody.tree import JacobianWrtVariable
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import (
    ConstantVectorSource,
    Integrator,
    LogVectorOutput,
    Multiplexer,
)

from ptsf_drake.barriers import (
    BoxBarrier,
    JointLimitBarrier,
    PlaneBarrier,
    PointBarrier,
    SceneDistanceBarrier,
    SphereBarrier,
)
from ptsf_drake.barriers.lipschitz import (
    LipschitzBoundError,
    row_hessian_bounds,
    row_lipschitz_bounds,
    row_tracking_margins,
)
from ptsf_drake.baxter.diagram import make_barriers
from ptsf_drake.baxter.model import MakeBaxterPlant
from ptsf_drake.baxter.scenario import Q_START, Scenario
from ptsf_drake.engine import QP_SOLVED, QP_SOLVED_MEASURED_VIOLATION
from ptsf_drake.errors import ConfigurationError, UnsafeInitialStateError
from ptsf_drake.examples.teleop import GravityFeedforward
from ptsf_drake.examples.teleop_scene import (
    AddTeleopScene,
    FinalizeTeleopScene,
    SetServoGains,
    panda_control_points,
    robot_scene,
)
from ptsf_drake.robot_terms import ControlPoint
from ptsf_drake.scene import scene_barriers
from ptsf_drake.schedules import ExponentialSchedule
from ptsf_drake.servo import (
    _response,
    calibrate_tracking_error,
    joint_inertia_bound,
    pd_tracking_estimate,
)
from ptsf_drake.velocity_filter import (
    AddVelocitySafetyFilter,
    MakeVelocityEngine,
    ServoWiringWarning,
    VelocitySafetyFilter,
)

PANDA = robot_scene("panda")
PLANT_STEP_S = 1e-3
PERIOD_S = 2e-3


def servoed_panda(builder=None):
    """A discrete Panda with PD gains on its actuators (the teleop scene's)
    and a gravity feedforward, as examples/teleop.py builds it."""
    builder = builder or DiagramBuilder()
    plant, scene_graph = AddMultibodyPlantSceneGraph(builder, PLANT_STEP_S)
    robot = AddTeleopScene(plant, PANDA)
    FinalizeTeleopScene(plant, scene_graph, robot)
    SetServoGains(plant, PANDA, robot)
    gravity = builder.AddSystem(GravityFeedforward(plant))
    builder.Connect(plant.get_state_output_port(), gravity.get_input_port())
    builder.Connect(gravity.get_output_port(), plant.get_actuation_input_port())
    return builder, plant, scene_graph, robot


def hand_height(plant, context, q):
    plant.SetPositions(context, q)
    frame = plant.GetFrameByName(PANDA.end_effector)
    return frame.CalcPoseInWorld(context).translation()[2]


def run_floor(tracking_error_rad=None, *, rho=20.0, speed=0.5, drop_m=0.1,
              duration_s=1.2, tracking_margin="local"):  # fmt: skip
    """The hand driven down at ``speed`` m/s (a constant joint-velocity
    nominal) onto a floor ``drop_m`` below it; the ESf's q_d brakes on it and
    the servoed arm follows. With ``tracking_error_rad``:
    ``AddVelocitySafetyFilter(set_point="integrate", ...)``; without, the
    filter on q_d with no margin (reading the measured state for its
    diagnostics). Returns the floor's h at the measured arm at every plant
    step, |q - q_d| per joint, and the filter's diagnostics."""
    builder, plant, _, robot = servoed_panda()
    n = plant.num_velocities()
    context = plant.CreateDefaultContext()
    frame = plant.GetFrameByName(PANDA.end_effector)
    floor_m = hand_height(plant, context, PANDA.q_start) - drop_m
    world = plant.world_frame()
    J = plant.CalcJacobianTranslationalVelocity(
        context, JacobianWrtVariable.kV, frame, np.zeros(3), world, world
    )
    v_nom = np.linalg.pinv(J) @ np.array([0.0, 0.0, -speed])
    nominal = builder.AddSystem(ConstantVectorSource(v_nom))
    options = dict(
        barriers=[
            PointBarrier(
                PlaneBarrier(offset_m=floor_m, name="floor"),
                ControlPoint(PANDA.end_effector),
            )
        ],
        schedule=ExponentialSchedule(rho=rho),
        period_s=PERIOD_S,
        velocity_limits=(-PANDA.velocity_limit, PANDA.velocity_limit),
        acceleration_limit=20.0,
    )
    if tracking_error_rad is not None:
        dut = AddVelocitySafetyFilter(
            builder=builder,
            plant=plant,
            nominal_velocity=nominal.get_output_port(),
            set_point="integrate",
            desired_state=plant.get_desired_state_input_port(robot),
            tracking_error_rad=tracking_error_rad,
            tracking_margin=tracking_margin,
            **options,
        )
        q_d = builder.GetSubsystemByName(
            "velocity_safety_filter_set_point"
        ).get_output_port()
    else:  # q_d certified with no margin (today's teleop wiring)
        dut = builder.AddSystem(
            VelocitySafetyFilter(plant=plant, set_point_input=True, **options)
        )
        integrator = builder.AddSystem(Integrator(n))
        integrator.set_default_integral_value(PANDA.q_start)
        q_d = integrator.get_output_port()
        v = dut.get_safe_velocity_output_port()
        builder.Connect(v, integrator.get_input_port())
        builder.Connect(q_d, dut.get_set_point_input_port())
        builder.Connect(plant.get_state_output_port(), dut.get_state_input_port())
        builder.Connect(
            nominal.get_output_port(), dut.get_nominal_velocity_input_port()
        )
        mux = builder.AddSystem(Multiplexer([n, n]))
        builder.Connect(q_d, mux.get_input_port(0))
        builder.Connect(v, mux.get_input_port(1))
        builder.Connect(
            mux.get_output_port(), plant.get_desired_state_input_port(robot)
        )
    x_log = LogVectorOutput(plant.get_state_output_port(), builder, PLANT_STEP_S)
    q_d_log = LogVectorOutput(q_d, builder, PLANT_STEP_S)
    d_log = LogVectorOutput(dut.get_diagnostics_output_port(), builder, PERIOD_S)
    diagram = builder.Build()
    simulator = Simulator(diagram)
    root = simulator.get_mutable_context()
    simulator.AdvanceTo(duration_s)
    X = x_log.FindLog(root).data().T
    Q_d = q_d_log.FindLog(root).data().T
    h = np.array([hand_height(plant, context, q) - floor_m for q in X[:, :n]])
    # Where the hand goes with q_d, to see that the run reaches the floor.
    h_d = np.array([hand_height(plant, context, q) - floor_m for q in Q_d])
    return dict(
        h=h,
        h_d=h_d,
        error=np.abs(X[:, :n] - Q_d),
        diag=d_log.FindLog(root).data()[:, 1:],  # after the initialization tick
        slices=dut.diagnostics_slices(),
        dut=dut,
    )


@pytest.fixture(scope="module")
def floor_runs():
    """The run without the margin, then with e_bar = 1.5 times its worst
    |q_j - q_d,j| per joint (a calibration with a safety factor), with the
    global margin."""
    bare = run_floor()
    e_bar = np.maximum(1.5 * bare["error"].max(axis=0), 1e-4)
    return bare, run_floor(e_bar, tracking_margin="global"), e_bar


@pytest.fixture(scope="module")
def local_floor_run(floor_runs):
    """The same run with the local margin (the default)."""
    return run_floor(floor_runs[2])


@pytest.mark.slow
def test_measured_arm_stays_clear_with_the_margin(floor_runs):
    """The ESf brakes q_d on the floor; the underdamped servo carries the arm
    past q_d. Without the margin the measured hand goes below the floor
    (while q_d stays above it); with it, h >= 0 at every 1-ms plant step,
    and the tracking bound it assumed held."""
    bare, safe, e_bar = floor_runs
    assert bare["h_d"].min() >= 0.0  # q_d is certified ...
    assert bare["h"].min() < -1e-3  # ... and the arm goes 1 mm+ in
    assert safe["h"].min() >= 0.0
    sl = safe["slices"]
    assert safe["diag"][sl["tracking_error_ratio"]].max() <= 1.0  # premise held
    assert np.all(safe["error"] <= e_bar)
    # The margin is what kept it: delta = c . e_bar (a plane: |dh/dp| = 1),
    # and h at q_d >= delta.
    dut = safe["dut"]
    delta = dut.tracking_margins[0]
    c = row_lipschitz_bounds(dut.engine.plant, dut.barriers)[0]
    assert delta == pytest.approx(c @ e_bar)
    assert safe["h_d"].min() >= delta * (1 - 1e-6)
    assert safe["h"].min() < 0.9 * delta  # the arm did use it (it came close)


@pytest.mark.slow
def test_local_margin_keeps_the_arm_clear_and_lets_q_d_closer(
    floor_runs, local_floor_run
):
    """S8-S11 on the servoed floor run: h >= 0 at the measured hand at every
    1-ms step, h(q_d) >= the margin in force at every tick, that margin never
    above the global delta and on the floor well below it, so q_d (and the
    hand) come closer than with the global margin."""
    _, safe, e_bar = floor_runs
    run = local_floor_run
    assert run["h"].min() >= 0.0
    assert np.all(run["error"] <= e_bar)  # the premise held
    sl, diag = run["slices"], run["diag"]
    margin = diag[sl["tracking_margin"]][0]
    delta = safe["dut"].tracking_margins[0]
    assert np.all(margin <= delta * (1 + 1e-12))
    ticks = np.arange(margin.size) * round(PERIOD_S / PLANT_STEP_S)
    ticks = ticks[ticks < run["h_d"].size]
    assert np.all(run["h_d"][ticks] >= margin[: ticks.size] * (1 - 1e-6))
    closest = run["h_d"].argmin() // round(PERIOD_S / PLANT_STEP_S)
    assert margin[min(closest, margin.size - 1)] < 0.9 * delta
    assert run["h_d"].min() < 0.9 * safe["h_d"].min()
    assert run["h"].min() < safe["h"].min()


@pytest.mark.slow
def test_h_measured_is_the_arm_and_a_violation_is_flagged(floor_runs):
    """The diagnostics' h_measured is h at the measured arm (the plant's
    state at each tick); where it is < 0, measured_violation is 1 and the
    status is QP_SOLVED_MEASURED_VIOLATION, never 0."""
    bare, safe, _ = floor_runs
    for run in (bare, safe):
        sl, diag = run["slices"], run["diag"]
        ticks = 1 + np.arange(diag.shape[1]) * round(PERIOD_S / PLANT_STEP_S)
        h_arm = run["h"][ticks[ticks < len(run["h"])]]
        np.testing.assert_allclose(
            diag[sl["h_measured"]][0, : len(h_arm)], h_arm, atol=1e-9
        )
    sl, diag = bare["slices"], bare["diag"]
    violated = diag[sl["h_measured"]][0] < 0
    assert violated.any()
    np.testing.assert_array_equal(diag[sl["measured_violation"]][0], violated)
    status = diag[sl["qp_status"]][0]
    assert not np.any(violated & (status == QP_SOLVED))
    assert np.any(status == QP_SOLVED_MEASURED_VIOLATION)
    assert np.all(safe["diag"][sl["measured_violation"]] == 0)


# ---- the rows' Lipschitz bounds ------------------------------------------------


def _rows_h(engine, Q):
    return np.array([engine.CalcRows(0.0, q, None, engine.built_rows)[2] for q in Q])


def _check_lipschitz(plant, barriers, seed, steps=(1e-3, 0.05, 0.5)):
    """|h(q') - h(q)| <= c . |q' - q| on random pairs: the worst ratio."""
    engine = MakeVelocityEngine(
        plant=plant,
        barriers=barriers,
        schedule=ExponentialSchedule(rho=1.0),
        period_s=1e-3,
        curvature_bound=0.0,
        velocity_limits=(-np.ones(plant.num_velocities()), np.ones(7)),
    )
    c = row_lipschitz_bounds(plant, barriers)
    rng = np.random.default_rng(seed)
    lo, hi = plant.GetPositionLowerLimits(), plant.GetPositionUpperLimits()
    worst = np.zeros(len(barriers))
    for step in steps:
        Q = rng.uniform(lo, hi, (40, len(lo)))
        D = rng.normal(size=Q.shape) * step
        dh = np.abs(_rows_h(engine, Q + D) - _rows_h(engine, Q))
        worst = np.maximum(worst, (dh / (np.abs(D) @ c.T)).max(axis=0))
    return c, worst


def test_lipschitz_bound_covers_finite_differences_baxter():
    """Point rows (sphere, table: G L_j) and joint limits (e_j) on Baxter:
    the bound is >= every finite difference found, and not loose by more
    than the chain's worst case."""
    plant = MakeBaxterPlant()
    barriers = [*make_barriers(Scenario())]
    far = SphereBarrier(center_m=(3.0, 0.0, 0.5), radius_m=0.1, name="far")
    barriers += [
        PointBarrier(far, ControlPoint("right_tool")),  # |dh/dp| ~ 6
        JointLimitBarrier("right_s0", "lower", -1.0),
        JointLimitBarrier("right_e1", "upper", 2.0),
    ]
    _, worst = _check_lipschitz(plant, barriers, seed=1)
    assert np.all(worst <= 1.0 + 1e-9), worst
    assert worst[-1] == pytest.approx(1.0) and worst[-2] == pytest.approx(1.0)
    assert np.all(worst[:3] > 0.05)  # the bound is not vacuous


@pytest.mark.slow
def test_lipschitz_bound_covers_finite_differences_panda_scene():
    """The teleop Panda's rows: its control-point spheres against the ball and
    the box, self-collision pairs and SceneGraph distances (the Panda's own
    collision geometry against the obstacles)."""
    builder, plant, scene_graph, robot = servoed_panda()
    points = panda_control_points(plant, scene_graph, robot)
    barriers = scene_barriers(
        plant, scene_graph, robot_instances=[robot], control_points=points
    )[:4]
    barriers += scene_barriers(
        plant,
        scene_graph,
        robot_instances=[robot],
        control_points=points,
        self_collision=True,
    )[-2:]
    # SceneGraph distances of the Panda's link meshes to the ball (polytope
    # pairs, the link meshes against the box, are refused by scene_barriers).
    inspector = scene_graph.model_inspector()
    proximity = inspector.GetAllGeometryIds(Role.kProximity)
    (ball,) = [g for g in proximity if inspector.GetName(g) == "ball"]
    links = [
        g
        for g in proximity
        if plant.GetBodyFromFrameId(inspector.GetFrameId(g)) is not None
        and plant.GetBodyFromFrameId(inspector.GetFrameId(g)).model_instance() == robot
        and not inspector.CollisionFiltered(g, ball)
    ]
    barriers += [
        SceneDistanceBarrier(
            scene_graph=scene_graph, geometry_a=a, geometry_b=ball, name=f"ball@{a}"
        )
        for a in links[-4:]
    ]
    builder.Build()  # the distance rows query the diagram's SceneGraph
    _, worst = _check_lipschitz(plant, barriers, seed=2)
    assert np.all(worst <= 1.0 + 1e-9), worst
    assert np.all(worst > 0.01), worst


def test_ball_margin_keeps_the_arm_out_of_the_ball():
    """S3 for a ball row: h(q_d) = delta and |q_j - q_d,j| <= e_bar_j give
    h(q) >= 0, over random q_d, ball directions and errors (corners of the
    error box: the largest displacements); and it is tight within 10x."""
    plant = MakeBaxterPlant()
    context = plant.CreateDefaultContext()
    frame = plant.GetFrameByName("right_tool")
    e_bar = np.full(7, 0.01)
    radius = 0.1
    ball = SphereBarrier(center_m=(0.0, 0.0, 0.0), radius_m=radius)
    (delta,) = row_tracking_margins(
        plant, [PointBarrier(ball, ControlPoint("right_tool"))], e_bar
    )
    rng = np.random.default_rng(4)
    lo, hi = plant.GetPositionLowerLimits(), plant.GetPositionUpperLimits()

    def tool(q):
        plant.SetPositions(context, q)
        return frame.CalcPoseInWorld(context).translation()

    worst = np.inf
    for q_d in rng.uniform(lo, hi, (30, 7)):
        p_d = tool(q_d)
        for _ in range(3):
            u = rng.normal(size=3)
            c = p_d + u / np.linalg.norm(u) * math.sqrt(radius**2 + delta)
            for sign in rng.choice([-1.0, 1.0], (20, 7)):
                d = tool(q_d + sign * e_bar) - c
                worst = min(worst, d @ d - radius**2)
    assert worst >= 0.0
    assert worst <= 0.9 * delta


def test_box_margin_keeps_the_arm_out_of_the_box():
    """S3 for a box row: the tool at q_d right above the top face with h(q_d)
    = delta, the corners of the error box: h(q) >= 0."""
    plant = MakeBaxterPlant()
    context = plant.CreateDefaultContext()
    frame = plant.GetFrameByName("right_tool")
    e_bar = np.full(7, 0.01)
    a, r, smoothing = np.array([0.3, 0.3, 0.1]), 0.02, 0.01
    shape = BoxBarrier(center_m=(0, 0, 0), half_extents_m=a, clearance_m=r,
                       smoothing_m=smoothing)  # fmt: skip
    (delta,) = row_tracking_margins(
        plant, [PointBarrier(shape, ControlPoint("right_tool"))], e_bar
    )
    # On the top face (far from edges): h = s^2 + d^2/3 - d^2 - r^2.
    height = math.sqrt(delta + r**2 + 2 * smoothing**2 / 3)
    rng = np.random.default_rng(5)
    lo, hi = plant.GetPositionLowerLimits(), plant.GetPositionUpperLimits()

    def tool(q):
        plant.SetPositions(context, q)
        return frame.CalcPoseInWorld(context).translation()

    worst = np.inf
    for q_d in rng.uniform(lo, hi, (30, 7)):
        center = tool(q_d) - np.array([0.0, 0.0, a[2] + height])
        box = BoxBarrier(
            center_m=center, half_extents_m=a, clearance_m=r, smoothing_m=smoothing
        )
        assert box.value(tool(q_d)) == pytest.approx(delta, rel=1e-9)
        for sign in rng.choice([-1.0, 1.0], (40, 7)):
            worst = min(worst, box.value(tool(q_d + sign * e_bar)))
    assert worst >= 0.0
    assert worst <= 0.9 * delta


def test_lipschitz_bound_of_an_unknown_row_names_it():
    plant = MakeBaxterPlant()

    class Mine:
        label = "mine"

    with pytest.raises(LipschitzBoundError, match=r"row 0 \(mine\).*lipschitz_bound"):
        row_lipschitz_bounds(plant, [Mine()])
    c = row_lipschitz_bounds(plant, [Mine()], given={"mine": 0.5})
    np.testing.assert_array_equal(c, np.full((1, 7), 0.5))
    with pytest.raises(ConfigurationError, match="name no row"):
        row_lipschitz_bounds(plant, [Mine()], given={"yours": 0.5})


# ---- the row and the flag, with no diagram --------------------------------------


def _baxter_engine(**options):
    return MakeVelocityEngine(
        plant=MakeBaxterPlant(),
        barriers=make_barriers(Scenario()),
        schedule=ExponentialSchedule(rho=4.0),
        period_s=1e-3,
        velocity_limits=(-np.ones(7), np.ones(7)),
        **options,
    )


def test_tracking_margin_tightens_each_row_by_alpha_delta():
    """S4: b' v >= -alpha (h - delta) - e + mu: the bound moves by alpha
    delta_i, and b, h stay as they are. delta (S3): the ball's 2 r rho +
    rho^2, rho = sum_j L_j e_bar_j the tool's displacement bound (L_j from
    the joints' origins, recomputed here); the table's rho (|dh/dp| = 1)."""
    e_bar = np.array([1, 2, 3, 4, 5, 6, 7]) * 1e-3
    plain = _baxter_engine()
    tracked = _baxter_engine(tracking_error_rad=e_bar, tracking_margin="global")
    q = np.array(Q_START)
    A0, lb0, h0, _ = plain.CalcRows(0.0, q, None, plain.built_rows)
    A1, lb1, h1, _ = tracked.CalcRows(0.0, q, None, tracked.built_rows)
    delta = tracked.level.tracking_margins
    plant = plain.plant
    context = plant.CreateDefaultContext()
    tool = plant.GetFrameByName("right_tool").CalcPoseInWorld(context).translation()
    joints = [plant.get_joint(i) for i in plant.GetJointIndices()]
    joints = [j for j in joints if j.num_velocities() == 1]
    origins = [
        j.frame_on_child().CalcPoseInWorld(context).translation() for j in joints
    ]
    path = [*origins, tool]
    steps = [np.linalg.norm(b - a) for a, b in itertools.pairwise(path)]
    L = np.cumsum(steps[::-1])[::-1]  # along the chain: joint j's origin to the tool
    rho = L @ e_bar
    ball = plain.barriers[0].barrier
    np.testing.assert_allclose(
        delta, [2 * ball.radius_m * rho + rho**2, rho], rtol=1e-9
    )
    np.testing.assert_array_equal(A0, A1)
    np.testing.assert_array_equal(h0, h1)
    np.testing.assert_allclose(lb1 - lb0, 4.0 * delta, rtol=1e-12)


# ---- the local margin (S7-S11) -------------------------------------------------


def _panda_scene_engine(**options):
    """The teleop Panda scene's rows (balls and boxes on 10 spheres)."""
    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlantSceneGraph(builder, 1e-3)
    robot = AddTeleopScene(plant, PANDA)
    FinalizeTeleopScene(plant, scene_graph, robot)
    points = panda_control_points(plant, scene_graph, robot)
    # The ball and box rows (the octahedron's exact polytope rows keep the
    # global margin: not the local margin's family).
    barriers = [
        b
        for b in scene_barriers(
            plant, scene_graph, robot_instances=[robot], control_points=points
        )
        if b.label.split("@")[0] in ("ball", "box")
    ]
    return MakeVelocityEngine(
        plant=plant,
        barriers=barriers,
        schedule=ExponentialSchedule(rho=20.0),
        period_s=PERIOD_S,
        velocity_limits=(-PANDA.velocity_limit, PANDA.velocity_limit),
        acceleration_limit=20.0,
        **options,
    )


def _near_contact(engine, q0, rng, count):
    """Configurations around q0 with some row close to its zero set: a
    step along -b until the lowest row's h is small."""
    out = []
    for _ in range(count):
        q = q0 + rng.normal(size=q0.size) * 0.3
        for _ in range(20):
            A, _, h, _ = engine.CalcRows(0.0, q, None, engine.built_rows)
            i = int(np.argmin(h))
            if h[i] < 2e-3:
                break
            q = q - 0.5 * h[i] * A[i] / (A[i] @ A[i])
        out.append(q)
    return out


def _worst_drop(engine, q_d, e_bar, rng, samples=300):
    """max over sampled |e_j| <= e_bar_j (the box's corners and inside) of
    h(q_d) - h(q_d + e), per row."""
    n = q_d.size
    corners = np.array(list(itertools.product((-1.0, 1.0), repeat=n)))
    E = np.vstack([corners, rng.uniform(-1, 1, (samples, n))]) * e_bar
    h0 = engine.CalcRows(0.0, q_d, None, engine.built_rows)[2]
    return (h0 - _rows_h(engine, q_d + E)).max(axis=0)


@pytest.mark.parametrize("scene", ["baxter", "panda"])
def test_local_margin_is_sound_and_below_the_global(scene):
    """S8: beta(q_d) >= the worst h(q_d) - h(q) over sampled |q - q_d| <=
    e_bar (box corners included), on configurations near contact; and below
    the global delta there (the reason for it), by 2x on some row."""
    rng = np.random.default_rng(3)
    e_bar = np.full(7, 0.01)
    if scene == "baxter":
        engine = _baxter_engine(tracking_error_rad=e_bar)
        Q = _near_contact(engine, np.array(Q_START), rng, 4)
    else:
        engine = _panda_scene_engine(tracking_error_rad=e_bar)
        Q = _near_contact(engine, np.array(PANDA.q_start), rng, 3)
    level, delta = engine.level, engine.level.tracking_margins
    assert level._local.all()
    ratios = []
    for q_d in Q:
        A, _, h, _ = engine.CalcRows(0.0, q_d, None, engine.built_rows)
        beta = level.LocalMargins(A, h)[0]
        worst = _worst_drop(engine, q_d, e_bar, rng)
        scale = 1e-9 * (1.0 + np.abs(h))
        assert np.all(beta >= worst - scale), (beta - worst).min()
        near = h < 3.0 * delta  # where the margin decides
        ratios.extend((beta / delta)[near])
        np.testing.assert_array_less(0.0, beta)
    ratios = np.array(ratios)
    assert ratios.size and np.all(ratios < 1.0)
    assert ratios.min() < 0.5


def test_local_margin_is_b_at_q_d_and_its_rate_is_in_the_row():
    """S9-S10 in the rows: with the measured arm elsewhere, the margin in
    force is |b(q_d)| . e_bar + G e' D e / 2 with b by finite differences of h
    at q_d (not at q), and lb = the plain row's + alpha beta + the rate term
    (positive, and zero for a box that only holds v = 0)."""
    e_bar = np.full(7, 2e-3)
    plain = _baxter_engine(acceleration_limit=20.0)
    local = _baxter_engine(tracking_error_rad=e_bar, acceleration_limit=20.0)
    q_d = np.array(Q_START)
    q = q_d + 0.02  # the measured arm, away from q_d
    h = lambda x: plain.CalcRows(0.0, x, None, plain.built_rows)[2]  # noqa: E731
    eps = 1e-6
    b = np.array([(h(q_d + eps * u) - h(q_d - eps * u)) / (2 * eps) for u in np.eye(7)])
    level = local.level
    G = level.LocalMargins(plain.CalcRows(0.0, q_d, None, plain.built_rows)[0], h(q_d))[
        1
    ]
    D = level._hessian.D
    expected = np.abs(b.T) @ e_bar + 0.5 * G * np.einsum("j,ijk,k->i", e_bar, D, e_bar)
    previous = np.zeros(7)  # a box of |v_j| <= a_max dt
    result = local.Solve(0.0, q_d, None, np.zeros(7), measured_positions=q,
                         previous=previous)  # fmt: skip
    margin = result.diagnostics["tracking_margin"]
    np.testing.assert_allclose(margin, expected, rtol=1e-6)
    assert np.all(margin < level.tracking_margins)
    _, lb0, _, _ = plain.CalcRows(0.0, q_d, None, plain.built_rows, previous)
    _, lb1, _, _ = local.CalcRows(0.0, q_d, None, local.built_rows, previous)
    rate = lb1 - lb0 - 4.0 * margin
    assert np.all(rate > 1e-3 * np.abs(lb0).max() * 1e-3)
    # The rate is e' |Hess h| |v| bounded over the tick's box: recompute it.
    v_abs = np.minimum(np.abs(previous) + 20.0 * 1e-3, 1.0)
    L = level._hessian.lengths
    expected_rate = (
        2.0 * (L @ e_bar) * (L @ v_abs) * np.array([1.0, 0.0])
        + G * np.einsum("j,ijk,k->i", e_bar, D, v_abs)
        + np.einsum("j,ijk,k->i", e_bar, D, e_bar) * (L @ v_abs) * [1.0, 0.0]
    )
    np.testing.assert_allclose(rate, expected_rate, rtol=1e-6)


def test_hessian_bound_covers_second_differences():
    """S7 two-sided, near contact (where G is small and H_p's term counts):
    |d^2 h / ds^2| <= |w|' (|H_p| L L' + G D) |w| along random lines, by
    central second differences; and the global Lambda over random q."""
    rng = np.random.default_rng(5)
    e_bar = np.full(7, 1e-3)
    for engine, q0 in (
        (_baxter_engine(tracking_error_rad=e_bar), np.array(Q_START)),
        (_panda_scene_engine(tracking_error_rad=e_bar), np.array(PANDA.q_start)),
    ):
        level, plant = engine.level, engine.plant
        terms = level._hessian
        worst = np.zeros(len(engine.barriers))
        s = 1e-3
        for q in _near_contact(engine, q0, rng, 4):
            A, _, h, _ = engine.CalcRows(0.0, q, None, engine.built_rows)
            G = level.LocalMargins(A, h)[1]
            for _ in range(5):
                w = rng.normal(size=7)
                w /= np.linalg.norm(w)
                H = _rows_h(engine, [q + s * w, q, q - s * w])
                d2 = (H[0] - 2 * H[1] + H[2]) / s**2
                Lw = terms.lengths @ np.abs(w)
                bound = terms.hessian_p * Lw**2 + G * np.einsum(
                    "j,ijk,k->i", np.abs(w), terms.D, np.abs(w)
                )
                worst = np.maximum(worst, np.abs(d2) / bound)
        assert np.all(worst <= 1.0 + 1e-3), worst.max()
        assert worst.max() > 0.1  # not vacuous
        Lambda = row_hessian_bounds(plant, engine.barriers)
        lo, hi = plant.GetPositionLowerLimits(), plant.GetPositionUpperLimits()
        for q in rng.uniform(lo, hi, (10, 7)):
            w = rng.normal(size=7)
            w /= np.linalg.norm(w)
            H = _rows_h(engine, [q + s * w, q, q - s * w])
            assert np.all(np.abs(H[0] - 2 * H[1] + H[2]) / s**2 <= Lambda * (1 + 1e-3))


def test_tracking_margin_option_is_checked():
    with pytest.raises(ConfigurationError, match=r"tracking_margin='loc'.*local"):
        _baxter_engine(tracking_error_rad=1e-3, tracking_margin="loc")
    engine = _baxter_engine(tracking_error_rad=1e-3, tracking_margin="global")
    assert engine.level._local is None


def test_flag_when_the_measured_state_violates_a_row():
    """q_d clear of the table, the measured q below it: the QP solves, and
    the status is QP_SOLVED_MEASURED_VIOLATION with h_measured the row's h at
    the measured q; with q_d == q, status 0 and h_measured == h."""
    engine = _baxter_engine(tracking_error_rad=1e-3)
    q_d = np.array(Q_START)
    _, _, h_d, _ = engine.CalcRows(0.0, q_d, None, engine.built_rows)
    b_table = engine.CalcRows(0.0, q_d, None, engine.built_rows)[0][1]
    # Move the measured q straight down through the table (h_table linear in p).
    q = q_d - 1.5 * h_d[1] * b_table / (b_table @ b_table)
    _, _, h_q, _ = engine.CalcRows(0.0, q, None, engine.built_rows)
    assert h_q[1] < 0 < h_d[1]
    result = engine.Solve(0.0, q_d, None, np.zeros(7), measured_positions=q)
    assert result.status == QP_SOLVED_MEASURED_VIOLATION
    d = result.diagnostics
    np.testing.assert_allclose(d["h_measured"], h_q, rtol=1e-12)
    assert d["measured_violation"][0] == 1
    assert d["qp_status"][0] == QP_SOLVED_MEASURED_VIOLATION
    np.testing.assert_allclose(d["h"], h_d, rtol=1e-12)
    assert d["tracking_error_ratio"][0] == pytest.approx(np.abs(q - q_d).max() / 1e-3)
    ok = engine.Solve(0.0, q_d, None, np.zeros(7), measured_positions=q_d)
    assert ok.status == QP_SOLVED and ok.diagnostics["measured_violation"][0] == 0
    np.testing.assert_array_equal(ok.diagnostics["h_measured"], ok.h)
    # The filter on the measured state itself (no set point) flags it too.
    plain = _baxter_engine()
    assert plain.Solve(0.0, q, None, np.zeros(7)).status == (
        QP_SOLVED_MEASURED_VIOLATION
    )


def test_initial_set_point_inside_the_margin_is_refused():
    """h(q_d(0)) must exceed the margin delta: the guarantee starts there."""
    plant = MakeBaxterPlant()
    dut = VelocitySafetyFilter(
        plant=plant,
        barriers=make_barriers(Scenario()),
        schedule=ExponentialSchedule(rho=4.0),
        velocity_limits=(-np.ones(7), np.ones(7)),
        set_point_input=True,
        tracking_error_rad=0.5,  # delta larger than h(q_start)
    )
    context = dut.CreateDefaultContext()
    dut.get_set_point_input_port().FixValue(context, np.array(Q_START))
    dut.get_state_input_port().FixValue(context, np.r_[Q_START, np.zeros(7)])
    dut.get_nominal_velocity_input_port().FixValue(context, np.zeros(7))
    simulator = Simulator(dut, context)
    with pytest.raises(UnsafeInitialStateError, match="tracking margin"):
        simulator.Initialize()


# ---- the wiring ---------------------------------------------------------------------


def _wiring(**kwargs):
    builder, plant, _, robot = servoed_panda()
    nominal = builder.AddSystem(ConstantVectorSource(np.zeros(7)))
    integrator = builder.AddSystem(Integrator(7))
    options = dict(
        builder=builder,
        plant=plant,
        nominal_velocity=nominal.get_output_port(),
        barriers=[JointLimitBarrier("panda_joint1", "lower", -2.0)],
        schedule=ExponentialSchedule(rho=4.0),
        velocity_limits=(-np.ones(7), np.ones(7)),
    )
    return builder, plant, robot, integrator, options


def test_a_command_integrated_into_an_unread_set_point_is_refused():
    *_, integrator, options = _wiring()
    with pytest.raises(ConfigurationError, match="does not move directly"):
        AddVelocitySafetyFilter(safe_velocity=integrator.get_input_port(), **options)


def test_a_filter_on_q_d_of_a_pd_servo_is_warned_against():
    *_, integrator, options = _wiring()
    with pytest.warns(ServoWiringWarning, match="certifies the set point"):
        AddVelocitySafetyFilter(
            safe_velocity=integrator.get_input_port(),
            state=integrator.get_output_port(),
            positions_input=True,
            **options,
        )


def test_a_set_point_the_command_does_not_move_is_refused():
    builder, plant, robot, integrator, options = _wiring()
    other = builder.AddSystem(Integrator(7))
    with pytest.raises(ConfigurationError, match="not the integral"):
        AddVelocitySafetyFilter(
            set_point=other.get_output_port(),
            safe_velocity=integrator.get_input_port(),
            tracking_error_rad=1e-3,
            **options,
        )
    with pytest.raises(ConfigurationError, match="same port"):
        AddVelocitySafetyFilter(
            set_point=plant.get_state_output_port(),
            tracking_error_rad=1e-3,
            **options,
        )
    with pytest.raises(ConfigurationError, match="twice"):
        AddVelocitySafetyFilter(
            set_point="integrate",
            safe_velocity=integrator.get_input_port(),
            tracking_error_rad=1e-3,
            **options,
        )
    with pytest.raises(ConfigurationError, match="needs tracking_error_rad"):
        AddVelocitySafetyFilter(set_point="integrate", **options)
    with pytest.raises(ConfigurationError, match="'integrate'"):
        AddVelocitySafetyFilter(set_point="integral", tracking_error_rad=1, **options)
    with pytest.raises(ConfigurationError, match="give set_point too"):
        AddVelocitySafetyFilter(
            desired_state=plant.get_desired_state_input_port(robot), **options
        )


def test_the_right_wirings_pass_without_a_warning():
    """set_point as the user's integrator (the command its input), a
    kinematic arm (an Integrator as the plant, no servo), and the default."""
    _, plant, _, integrator, options = _wiring()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        dut = AddVelocitySafetyFilter(
            set_point=integrator.get_output_port(),
            safe_velocity=integrator.get_input_port(),
            tracking_error_rad=[1e-3] * 7,
            **options,
        )
        assert dut.get_set_point_input_port().size() == 7
        *_, integrator2, options2 = _wiring()
        options2["plant"] = MakeBaxterPlant()  # no PD servo: the integrator is q
        options2["barriers"] = []
        AddVelocitySafetyFilter(
            safe_velocity=integrator2.get_input_port(),
            state=integrator2.get_output_port(),
            positions_input=True,
            **options2,
        )
    with pytest.raises(ConfigurationError, match="set_point_input=True"):
        VelocitySafetyFilter(
            plant=plant,
            barriers=options["barriers"],
            schedule=options["schedule"],
            tracking_error_rad=1e-3,
        )
    with pytest.raises(ConfigurationError, match=r"tracking_error_rad=.*> 0"):
        VelocitySafetyFilter(
            plant=plant,
            barriers=options["barriers"],
            schedule=options["schedule"],
            set_point_input=True,
            tracking_error_rad=-1.0,
        )


# ---- the PD servo's tracking bound -----------------------------------------------


@pytest.mark.slow
def test_calibrate_tracking_error_is_the_scaled_worst_per_joint(floor_runs):
    """e_bar = 1.5 x the worst |q - q_d| per joint of a logged run (as the
    floor runs' fixture computes it by hand), floored; bad input refused."""
    rng = np.random.default_rng(2)
    q_d = rng.normal(size=(50, 3))
    err = np.zeros((50, 3))
    err[7] = [0.01, -0.002, 0.0]
    np.testing.assert_allclose(
        calibrate_tracking_error(q_d + err, q_d), [0.015, 0.003, 1e-4], rtol=1e-9
    )
    bare, _, e_bar = floor_runs
    n = e_bar.size
    # The fixture's e_bar from the same |q - q_d| samples.
    np.testing.assert_allclose(
        calibrate_tracking_error(bare["error"], np.zeros_like(bare["error"])), e_bar
    )
    with pytest.raises(ConfigurationError, match=r"same non-empty"):
        calibrate_tracking_error(np.zeros((4, n)), np.zeros((5, n)))
    with pytest.raises(ConfigurationError, match=r"factor=0.5"):
        calibrate_tracking_error(q_d, q_d, factor=0.5)


def test_servo_response_integrals_match_the_closed_forms():
    """Critically damped (kd^2 = 4 m kp): int g = m / kp... with g the
    response of 1 / (s^2 + 2 w s + w^2), int |g| = 1 / w^2, TV(|g|) =
    2 max g = 2 / (e w), int |g'| = 2 / (e w)."""
    m, kp = 2.0, 800.0
    w = math.sqrt(kp / m)
    integral, variation, integral_dg = _response(m, kp, 2.0 * math.sqrt(kp * m))
    assert integral == pytest.approx(1.0 / w**2, rel=1e-3)
    assert variation == pytest.approx(2.0 / (math.e * w), rel=1e-3)
    assert integral_dg == pytest.approx(2.0 / (math.e * w), rel=1e-3)
    # Underdamped: |g| oscillates, int |g| exceeds 1 / w^2.
    assert _response(m, kp, 0.2 * math.sqrt(kp * m))[0] > 1.2 / w**2


def test_joint_inertia_bound_covers_the_mass_matrix():
    _, plant, _, robot = servoed_panda()
    context = plant.CreateDefaultContext()
    rng = np.random.default_rng(3)
    lo, hi = plant.GetPositionLowerLimits(), plant.GetPositionUpperLimits()
    bound = np.array(
        [
            joint_inertia_bound(plant, plant.get_joint_actuator(i).joint().index())
            for i in plant.GetJointActuatorIndices(robot)
        ]
    )
    worst = np.zeros(7)
    for q in rng.uniform(lo, hi, (200, 7)):
        plant.SetPositions(context, q)
        worst = np.maximum(worst, np.diag(plant.CalcMassMatrix(context)))
    assert np.all(worst <= bound)
    assert np.all(worst >= 0.2 * bound)  # not vacuous


@pytest.mark.slow
def test_pd_tracking_estimate_against_the_servoed_run(floor_runs):
    """The decoupled PD estimate (S5-S6) against the run's worst |q_j -
    q_d,j|: the proximal joints' with room (it takes a_max all the time), and
    the wrist's joint 6 above it: the neglected coupling (M's off-diagonal
    terms) moves it. An estimate, not a bound (docs/velocity.md)."""
    _, plant, _, _ = servoed_panda()
    e = pd_tracking_estimate(
        plant,
        period_s=PERIOD_S,
        velocity_limits=(-PANDA.velocity_limit, PANDA.velocity_limit),
        acceleration_limit=20.0,
    )
    bare, _, _ = floor_runs
    worst = bare["error"].max(axis=0)
    assert np.all(worst[:4] <= 0.5 * e[:4])
    assert worst[5] > e[5]
    with pytest.raises(ConfigurationError, match="no PD-controlled actuator"):
        pd_tracking_estimate(MakeBaxterPlant(), period_s=PERIOD_S)


def _figures():
    """The servoed floor run without a margin, with the global margin and with
    the local one (the note's figures)."""
    bare = run_floor()
    e_bar = np.maximum(1.5 * bare["error"].max(axis=0), 1e-4)
    runs = (
        ("no margin", bare),
        ("global margin", run_floor(e_bar, tracking_margin="global")),
        ("local margin", run_floor(e_bar)),
    )
    for name, run in runs:
        sl = run["slices"]
        margin = run["diag"][sl["tracking_margin"]][0]
        print(
            f"{name}: measured hand min h {1e3 * run['h'].min():.2f} mm, "
            f"q_d min {1e3 * run['h_d'].min():.2f} mm, margin at the end "
            f"{1e3 * margin[-1]:.2f} mm (min {1e3 * margin.min():.2f}), worst "
            f"|q - q_d| {np.round(1e3 * run['error'].max(axis=0), 2).tolist()} "
            f"mrad, violation ticks {int(run['diag'][sl['measured_violation']].sum())}"
        )
    print(f"e_bar {np.round(1e3 * e_bar, 2).tolist()} mrad")


if __name__ == "__main__":
    _figures()
