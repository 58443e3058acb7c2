"""Rows from SceneGraph's signed distance (barriers/scene_distance.py).

The planar arm of conftest.py with its own collision geometry (a ball on
link1, a Convex octahedron on link2, a ball at the tip), in front of a
Convex octahedron, a Mesh of the same file, a box, a ball and a ground half
space, all welded to the world. Checked: every row's b against central
differences of SceneGraph's distance; the rows against the closed-form
sphere and box rows; the Mesh as its convex hull; the torque filter's
refusal; scene_barriers(distance_queries=True); and a closed loop of the
velocity filter that keeps the tip ball and the link's octahedron off the
Convex obstacle between samples.
"""

import numpy as np
import pytest
from conftest import PLANAR_ARM_URDF
from pydrake.geometry import Box, Convex, GeometryFrame, HalfSpace, Mesh, Sphere
from pydrake.math import RigidTransform, RollPitchYaw
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import AddMultibodyPlantSceneGraph, CoulombFriction
from pydrake.multibody.tree import JacobianWrtVariable
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder, LeafSystem
from pydrake.systems.primitives import Integrator, LogVectorOutput

from ptsf_drake.barriers import (
    BoxBarrier,
    PointBarrier,
    SceneDistanceBarrier,
    SphereBarrier,
    inflated,
)
from ptsf_drake.barriers.curvature import row_curvature_bounds
from ptsf_drake.barriers.polytope import ConvexPolytope, PolytopeBarrier
from ptsf_drake.barriers.scene_distance import SceneQueries, scene_distance_rows
from ptsf_drake.errors import ConfigurationError, UnsafeInitialStateError
from ptsf_drake.robot_terms import ControlPoint
from ptsf_drake.safety_filter import SafetyFilter
from ptsf_drake.scene import scene_barriers
from ptsf_drake.schedules import PrescribedTimeSchedule
from ptsf_drake.testing import reference_rows
from ptsf_drake.velocity_filter import (
    AddVelocitySafetyFilter,
    VelocitySafetyFilter,
    chain_curvature_bound,
)

FRICTION = CoulombFriction(0.5, 0.5)
# An octahedron: half-diagonals 0.1, 0.1 and 0.15 m (8 faces).
OCTAHEDRON_OBJ = """v 0.1 0 0
v -0.1 0 0
v 0 0.1 0
v 0 -0.1 0
v 0 0 0.15
v 0 0 -0.15
f 1 3 5
f 3 2 5
f 2 4 5
f 4 1 5
f 3 1 6
f 2 3 6
f 4 2 6
f 1 4 6
"""
TIP_R, ELBOW_R, BALL_R = 0.03, 0.05, 0.08
BALL_C = np.array([-0.6, 0.0, 0.3])
BOX_C, BOX_SIZE = np.array([0.0, 0.0, -1.05]), (0.6, 0.4, 0.2)
OCT_X = RigidTransform(RollPitchYaw(0.5, 0.2, 0.1), [0.62, 0.0, 0.45])


@pytest.fixture(scope="module")
def obj(tmp_path_factory):
    path = tmp_path_factory.mktemp("scene_distance") / "octahedron.obj"
    path.write_text(OCTAHEDRON_OBJ)
    return str(path)


def build(obj, *, ground=False, mesh=True):
    """(diagram, plant, scene_graph, arm, ids by short name)."""
    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlantSceneGraph(builder, 0.0)
    (arm,) = Parser(plant).AddModelsFromString(PLANAR_ARM_URDF, "urdf")
    ids = {}

    def add(name, body, X, shape):
        ids[name] = plant.RegisterCollisionGeometry(body, X, shape, name, FRICTION)

    body = plant.GetBodyByName
    add("elbow", body("link1"), RigidTransform([0, 0, 0.25]), Sphere(ELBOW_R))
    add(
        "link_oct",
        body("link2"),
        RigidTransform(RollPitchYaw(0.2, 0.1, 0.3), [0.0, 0.0, 0.2]),
        Convex(obj, 0.8),
    )
    add("tip", body("tip"), RigidTransform(), Sphere(TIP_R))
    add("upper_box", body("link1"), RigidTransform([0, 0, 0.2]), Box(0.04, 0.04, 0.3))
    world = plant.world_body()
    add("oct", world, OCT_X, Convex(obj))
    if mesh:
        add("mesh", world, RigidTransform([-0.1, 0.0, -0.75]), Mesh(obj, 1.2))
    add("box", world, RigidTransform(BOX_C), Box(*BOX_SIZE))
    add("ball", world, RigidTransform(BALL_C), Sphere(BALL_R))
    if ground:
        add("ground", world, RigidTransform([0, 0, -1.5]), HalfSpace())
    plant.Finalize()
    return builder.Build(), plant, scene_graph, arm, ids


@pytest.fixture(scope="module")
def scene(obj):
    return build(obj)


def rows_of(scene_graph, ids, pairs):
    return [
        SceneDistanceBarrier(
            scene_graph=scene_graph,
            geometry_a=ids[a],
            geometry_b=ids[b],
            name=f"{b}@{a}",
        )
        for a, b in pairs
    ]


# Pairs whose SceneGraph distance is exact to round-off (its table: Convex
# and Box with Convex or Box, Sphere with Box or Sphere), and self pairs.
EXACT = [
    ("link_oct", "oct"),
    ("link_oct", "box"),
    ("link_oct", "mesh"),
    ("tip", "box"),
    ("tip", "ball"),
    ("elbow", "ball"),
    ("tip", "upper_box"),  # both on the robot: J_Ca - J_Cb
    ("link_oct", "upper_box"),
    ("oct", "link_oct"),  # asked (obstacle, robot): SceneGraph answers swapped
    ("box", "tip"),
]


def test_rows_are_dh_dq_by_central_differences(scene, rng):
    """b = nhat' (J_Ca - J_Cb) equals d(phi)/dq of SceneGraph's own distance,
    on random configurations, to the differences' truncation (step 1e-5 rad,
    h'' of order 1: about 1e-10) times a margin."""
    _, plant, scene_graph, _, ids = scene
    rows = rows_of(scene_graph, ids, EXACT)
    step = 1e-5
    checked = 0
    for q in rng.uniform(-2.5, 2.5, size=(25, 2)):
        h, A = scene_distance_rows(plant, rows, q)
        fd = np.column_stack(
            [
                (
                    scene_distance_rows(plant, rows, q + step * e)[0]
                    - scene_distance_rows(plant, rows, q - step * e)[0]
                )
                / (2 * step)
                for e in np.eye(2)
            ]
        )
        ok = h > 1e-3  # away from contact (the normal is undefined there)
        scale = 1.0 + np.abs(A).max()
        np.testing.assert_allclose(A[ok], fd[ok], rtol=0, atol=1e-6 * scale)
        checked += ok.sum()
    assert checked > 100


def test_rows_equal_the_closed_form_sphere_and_box_rows(scene, rng):
    """Where both exist: the tip ball against the ball obstacle, phi = |p - c|
    - rho, is the closed-form row h_c = |p - c|^2 - rho^2 = phi (phi + 2 rho)
    with b_c = 2 (phi + rho) b (eq. 56); against the box, phi is the smooth
    BoxBarrier's exact ``distance`` and b is its unit-gradient row."""
    _, plant, scene_graph, _, ids = scene
    rows = rows_of(scene_graph, ids, [("tip", "ball"), ("tip", "box")])
    tip = ControlPoint("tip")
    rho = BALL_R + TIP_R
    sphere = PointBarrier(
        barrier=inflated(SphereBarrier(center_m=BALL_C, radius_m=BALL_R), TIP_R),
        point=tip,
    )
    box = inflated(
        BoxBarrier(center_m=BOX_C, half_extents_m=np.array(BOX_SIZE) / 2), TIP_R
    )
    closed = VelocitySafetyFilter(
        plant=plant,
        barriers=[sphere],
        schedule=PrescribedTimeSchedule(T=2.0, c=1.0, mu2_max=4.0),
    )
    context = plant.CreateDefaultContext()
    world = plant.world_frame()
    for q in rng.uniform(-2.5, 2.5, size=(20, 2)):
        h, A = scene_distance_rows(plant, rows, q)
        A_c, _, h_c, _ = closed.CalcRows(0.0, q)
        phi = h[0]
        np.testing.assert_allclose(
            h_c[0], phi * (phi + 2 * rho), rtol=1e-12, atol=1e-14
        )
        np.testing.assert_allclose(A_c[0], 2 * (phi + rho) * A[0], rtol=0, atol=1e-12)
        plant.SetPositions(context, q)
        p = plant.GetFrameByName("tip").CalcPoseInWorld(context).translation()
        J = plant.CalcJacobianTranslationalVelocity(
            context,
            JacobianWrtVariable.kV,
            plant.GetFrameByName("tip"),
            np.zeros(3),
            world,
            world,
        )
        np.testing.assert_allclose(h[1], box.distance(p), rtol=0, atol=1e-12)
        # Outside the box, the distance's gradient is (p - closest) / |..|.
        closest = np.clip(p - BOX_C, -np.array(BOX_SIZE) / 2, np.array(BOX_SIZE) / 2)
        n = (p - BOX_C - closest) / np.linalg.norm(p - BOX_C - closest)
        np.testing.assert_allclose(A[1], n @ J, rtol=0, atol=1e-12)


def test_a_mesh_is_its_convex_hull_and_a_convex_row_matches_the_point_query(
    scene, obj, rng
):
    """The Mesh obstacle's row is the Convex row of the same file at the same
    pose (SceneGraph measures a Mesh's hull); and the tip ball's exact row
    against the Convex octahedron (``PolytopeBarrier``, what scene_barriers
    gives that pair) is SceneGraph's point query minus the ball's radius,
    its b that query's gradient times the tip's Jacobian. (SceneGraph's pair
    query for that pair is iterative and not this exact: its normal was
    seen 1 % off, only after other test files had run;
    docs/velocity.md, Accuracy.)"""
    _, plant, scene_graph, _, ids = scene
    # The same mesh file as a Convex, in a second scene, at the Mesh's pose.
    rows_mesh = rows_of(scene_graph, ids, [("link_oct", "mesh")])
    inspector = scene_graph.model_inspector()
    polytope = ConvexPolytope.FromShape(
        inspector.GetShape(ids["oct"]), OCT_X, inspector.GetConvexHull(ids["oct"])
    )
    tip_row = PointBarrier(
        barrier=PolytopeBarrier(polytope, TIP_R), point=ControlPoint("tip")
    )
    builder = DiagramBuilder()
    plant3, sg3 = AddMultibodyPlantSceneGraph(builder, 0.0)
    Parser(plant3).AddModelsFromString(PLANAR_ARM_URDF, "urdf")
    link = plant3.RegisterCollisionGeometry(
        plant3.GetBodyByName("link2"),
        RigidTransform(RollPitchYaw(0.2, 0.1, 0.3), [0.0, 0.0, 0.2]),
        Convex(obj, 0.8),
        "link_oct",
        FRICTION,
    )
    hull = plant3.RegisterCollisionGeometry(
        plant3.world_body(),
        RigidTransform([-0.1, 0.0, -0.75]),
        Convex(obj, 1.2),
        "hull",
        FRICTION,
    )
    plant3.Finalize()
    builder.Build()
    row_hull = [SceneDistanceBarrier(scene_graph=sg3, geometry_a=link, geometry_b=hull)]
    queries = SceneQueries(plant, scene_graph)
    context = plant.CreateDefaultContext()
    tip, world = plant.GetFrameByName("tip"), plant.world_frame()
    for q in rng.uniform(-2.5, 2.5, size=(20, 2)):
        h, A = scene_distance_rows(plant, rows_mesh, q)
        h3, A3 = scene_distance_rows(plant3, row_hull, q)
        np.testing.assert_allclose(h[0], h3[0], rtol=0, atol=1e-12)
        np.testing.assert_allclose(A[0], A3[0], rtol=0, atol=1e-12)
        plant.SetPositions(context, q)
        p = tip.CalcPoseInWorld(context).translation()
        (point,) = [
            d
            for d in queries.Update(context).ComputeSignedDistanceToPoint(p)
            if d.id_G == ids["oct"]
        ]
        J = plant.CalcJacobianTranslationalVelocity(
            context, JacobianWrtVariable.kV, tip, np.zeros(3), world, world
        )
        A1, h1, _, _ = reference_rows(plant, [tip_row], q, np.zeros(2))
        np.testing.assert_allclose(h1[0], point.distance - TIP_R, rtol=0, atol=1e-12)
        np.testing.assert_allclose(A1[0], point.grad_W @ J, rtol=0, atol=1e-12)


def test_the_torque_filter_refuses_distance_rows(scene):
    _, plant, scene_graph, _, ids = scene
    rows = rows_of(scene_graph, ids, [("tip", "oct")])
    with pytest.raises(
        ConfigurationError, match=r"relative degree 1.*VelocitySafetyFilter"
    ):
        SafetyFilter(
            plant=plant,
            barriers=rows,
            schedule=PrescribedTimeSchedule(T=2.0, c=1.0, mu2_max=4.0),
        )


def test_scene_barriers_distance_queries(obj):
    """One row per (obstacle, robot geometry) pair, the self pairs, the
    half space only against the robot's balls, a pair of polytopes refused,
    a ball against a Convex or Mesh the exact row (tests/test_exact_distance.py),
    explicit points refused."""
    _, plant, scene_graph, arm, _ = build(obj, ground=True)
    with pytest.warns(UserWarning) as caught:
        rows = scene_barriers(
            plant,
            scene_graph,
            robot_instances=[arm],
            distance_queries=True,
            self_collision=True,
            skip_unsupported=True,
            margin_m=0.01,
        )
    text = " ".join(str(w.message) for w in caught)
    assert "HalfSpace is measured only against a Sphere" in text
    assert "'box@planar_arm::link_oct' is a pair of polytopes" in text
    labels = [r.label for r in rows]
    robot = ("elbow", "link_oct", "tip", "upper_box")
    polytopes = ("link_oct", "upper_box")
    expected = [
        f"{o}@planar_arm::{r}"
        for o in ("oct", "mesh", "box", "ball", "ground")
        for r in robot
        if not (o != "ball" and r in polytopes)
    ]
    # link1 -- link2 and link2 -- tip are joined (filtered): the self pairs
    # are link1's geometry against the tip's.
    expected += [
        "planar_arm::elbow|planar_arm::tip",
        "planar_arm::tip|planar_arm::upper_box",
    ]
    assert labels == expected
    exact = [r for r in rows if isinstance(r, PointBarrier)]
    assert [r.label.split("@")[0] for r in exact] == ["oct"] * 2 + ["mesh"] * 2
    scene = [r for r in rows if not isinstance(r, PointBarrier)]
    assert all(r.margin_m == 0.01 for r in scene)
    # Every SceneGraph row's h is the SceneGraph distance minus the margin.
    q = np.array([0.3, -0.4])
    h, _ = scene_distance_rows(plant, scene, q)
    queries = SceneQueries(plant, scene_graph)
    context = plant.CreateDefaultContext()
    plant.SetPositions(context, q)
    query = queries.Update(context)
    for row, hi in zip(scene, h, strict=True):
        phi = query.ComputeSignedDistancePairClosestPoints(
            row.geometry_a, row.geometry_b
        ).distance
        assert hi == pytest.approx(phi - 0.01, abs=1e-12)
    with pytest.raises(
        ConfigurationError, match="'oct@planar_arm::link_oct' is a pair"
    ):
        scene_barriers(plant, scene_graph, robot_instances=[arm], distance_queries=True)
    with pytest.raises(
        ConfigurationError, match="control_points with distance_queries"
    ):
        scene_barriers(
            plant,
            scene_graph,
            robot_instances=[arm],
            distance_queries=True,
            control_points=[(ControlPoint("tip"), 0.03)],
        )


def test_bad_distance_rows(scene, obj):
    _, plant, scene_graph, _, ids = scene
    with pytest.raises(ConfigurationError, match="same geometry"):
        SceneDistanceBarrier(
            scene_graph=scene_graph, geometry_a=ids["tip"], geometry_b=ids["tip"]
        )
    with pytest.raises(ConfigurationError, match="margin_m"):
        SceneDistanceBarrier(
            scene_graph=scene_graph,
            geometry_a=ids["tip"],
            geometry_b=ids["oct"],
            margin_m=-1.0,
        )
    with pytest.raises(ConfigurationError, match="welded to the world"):
        scene_distance_rows(plant, rows_of(scene_graph, ids, [("oct", "box")]), [0, 0])
    # An unsafe start names the row: the tip ball inside the octahedron.
    dut = VelocitySafetyFilter(
        plant=plant,
        barriers=rows_of(scene_graph, ids, [("tip", "oct")]),
        schedule=PrescribedTimeSchedule(T=2.0, c=1.0, mu2_max=4.0),
        positions_input=True,
    )
    sim = Simulator(dut)
    dut.get_state_input_port().FixValue(sim.get_mutable_context(), [0.456, 1.113])
    dut.get_nominal_velocity_input_port().FixValue(sim.get_mutable_context(), [0, 0])
    with pytest.raises(UnsafeInitialStateError, match="oct@tip"):
        sim.Initialize()
    # A scene with another geometry source with frames (its poses unset).
    builder = DiagramBuilder()
    plant2, sg2 = AddMultibodyPlantSceneGraph(builder, 0.0)
    Parser(plant2).AddModelsFromString(PLANAR_ARM_URDF, "urdf")
    tip = plant2.RegisterCollisionGeometry(
        plant2.GetBodyByName("tip"), RigidTransform(), Sphere(TIP_R), "tip", FRICTION
    )
    ball = plant2.RegisterCollisionGeometry(
        plant2.world_body(), RigidTransform(BALL_C), Sphere(BALL_R), "ball", FRICTION
    )
    source = sg2.RegisterSource("other")
    sg2.RegisterFrame(source, GeometryFrame("moving"))
    plant2.Finalize()
    row = SceneDistanceBarrier(scene_graph=sg2, geometry_a=tip, geometry_b=ball)
    with pytest.raises(
        ConfigurationError, match=r"other sources with frames \(other\)"
    ):
        scene_distance_rows(plant2, [row], [0.0, 0.0])
    # A filter on another plant than the scene's.
    _, other, _, _, _ = build(obj)
    with pytest.raises(ConfigurationError, match="not registered"):
        VelocitySafetyFilter(
            plant=other,
            barriers=rows_of(scene_graph, ids, [("tip", "oct")]),
            schedule=PrescribedTimeSchedule(T=2.0, c=1.0, mu2_max=4.0),
        )


class Toward(LeafSystem):
    """v_nom = K (q_target - q)."""

    def __init__(self, target, K=1.5):
        super().__init__()
        self.target, self.K = np.asarray(target, float), K
        self.DeclareVectorInputPort("q", 2)
        self.DeclareVectorOutputPort("v", 2, self._calc)

    def _calc(self, context, out):
        out.SetFromVector(self.K * (self.target - self.get_input_port().Eval(context)))


def test_the_velocity_filter_bounds_scene_rows_by_default_or_names_the_kink(scene):
    """The default curvature bound is row_curvature_bounds' (> 0 on a moving
    ball's rows); a Convex on the robot has kinks: construction fails, naming
    the row and the options that resolve it, each of which then works."""
    _, plant, scene_graph, _, ids = scene
    kw = dict(
        plant=plant,
        schedule=PrescribedTimeSchedule(T=2.0, c=1.0, mu2_max=100.0),
        period_s=5e-3,
        velocity_limits=(-np.ones(2), np.ones(2)),
    )
    smooth = rows_of(scene_graph, ids, [("tip", "ball"), ("elbow", "box")])
    lam = row_curvature_bounds(plant, smooth)
    assert np.all(lam > 0)
    np.testing.assert_array_equal(
        VelocitySafetyFilter(barriers=smooth, **kw).curvature_bounds, lam
    )
    kinked = rows_of(scene_graph, ids, [("tip", "ball"), ("link_oct", "oct")])
    with pytest.raises(
        ConfigurationError,
        match=r"row 1 \(oct@link_oct\): a Convex on a moving body.*"
        r"kinks='between'.*curvature_bound=\{label: lambda\}",
    ):
        VelocitySafetyFilter(barriers=kinked, **kw)
    between = VelocitySafetyFilter(barriers=kinked, kinks="between", **kw)
    np.testing.assert_array_equal(
        between.curvature_bounds,
        row_curvature_bounds(plant, kinked, kinks="between"),
    )
    given = VelocitySafetyFilter(
        barriers=kinked, curvature_bound={"oct@link_oct": 0.25}, **kw
    )
    np.testing.assert_array_equal(given.curvature_bounds, [lam[0], 0.25])


def test_closed_loop_stays_off_a_convex_obstacle_between_samples(obj):
    """The nominal drives the arm through the Convex octahedron; the
    velocity filter (PTSf, a command held 5 ms, the margin with the tip's
    chain bound) keeps the tip ball and the link's octahedron off it at every
    0.25 ms, and the arm comes close (the row is not idle)."""
    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlantSceneGraph(builder, 0.0)
    Parser(plant).AddModelsFromString(PLANAR_ARM_URDF, "urdf")
    tip = plant.RegisterCollisionGeometry(
        plant.GetBodyByName("tip"), RigidTransform(), Sphere(TIP_R), "tip", FRICTION
    )
    link = plant.RegisterCollisionGeometry(
        plant.GetBodyByName("link2"),
        RigidTransform(RollPitchYaw(0.2, 0.1, 0.3), [0.0, 0.0, 0.2]),
        Convex(obj, 0.8),
        "link_oct",
        FRICTION,
    )
    oct_id = plant.RegisterCollisionGeometry(
        plant.world_body(), OCT_X, Convex(obj), "oct", FRICTION
    )
    plant.Finalize()
    rows = [
        SceneDistanceBarrier(scene_graph=scene_graph, geometry_a=g, geometry_b=oct_id)
        for g in (tip, link)
    ]
    q0, target = np.array([0.0, 0.0]), np.array([0.456, 1.113])  # the tip inside
    h0, _ = scene_distance_rows(plant, rows, q0)
    h1, _ = scene_distance_rows(plant, rows, target)
    assert np.all(h0 > 0.05) and h1.min() < -0.05
    # The arm's farthest point (the link's octahedron reaches past the tip).
    lam = chain_curvature_bound(plant, ControlPoint("tip", (0.0, 0.0, 0.1)))
    dt = 5e-3
    arm = builder.AddSystem(Integrator(2))
    nominal = builder.AddSystem(Toward(target))
    dut = AddVelocitySafetyFilter(
        builder=builder,
        plant=plant,
        nominal_velocity=nominal.get_output_port(),
        barriers=rows,
        schedule=PrescribedTimeSchedule(T=2.0, c=1.0, mu2_max=1.0 / dt),
        period_s=dt,
        state=arm.get_output_port(),
        safe_velocity=arm.get_input_port(),
        curvature_bound=lam,
        velocity_limits=(-np.ones(2), np.ones(2)),
        positions_input=True,
    )
    builder.Connect(arm.get_output_port(), nominal.get_input_port())
    # q' = v_safe, held: exact between the events at any step; logged every
    # 0.25 ms (20 points between two samples).
    q_log = LogVectorOutput(arm.get_output_port(), builder, publish_period=2.5e-4)
    diagram = builder.Build()
    sim = Simulator(diagram)
    ctx = sim.get_mutable_context()
    arm.set_integral_value(arm.GetMyMutableContextFromRoot(ctx), q0)
    sim.AdvanceTo(2.0)
    Q = q_log.FindLog(ctx).data().T
    queries, context = SceneQueries(plant, scene_graph), plant.CreateDefaultContext()
    h = []
    for q in Q:
        plant.SetPositions(context, q)
        query = queries.Update(context)
        h.append(
            [
                query.ComputeSignedDistancePairClosestPoints(
                    r.geometry_a, r.geometry_b
                ).distance
                for r in rows
            ]
        )
    h = np.array(h)
    # SceneGraph's accuracy for a Sphere and a Convex: about 3e-6 m.
    assert h.min() >= -1e-5, h.min(axis=0)
    assert h.min() < 0.01  # it came close: the rows did the work
    del dut
