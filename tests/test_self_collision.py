"""Self-collision rows: the row's derivatives, the scene's pairs, a closed loop.

The arm is Baxter's right arm with the 21 collision spheres of the scale
benchmark (``ptsf_drake.tools.scale_bench.ARM_SPHERES``).

- The row of :class:`SelfCollisionBarrier` (h = |p_a - p_b|^2 - r^2 with the
  relative Jacobian and bias) against central differences of h along a
  trajectory q(t); the vectorized rows and the block against the row; with
  ``point_b`` on the world the row is the sphere obstacle's.
- ``scene_barriers(self_collision=True)``: one row per pair of spheres on two
  bodies, except the bodies a joint connects (MultibodyPlant's default
  filters), pairs excluded in SceneGraph and the user's pairs.
- A closed loop whose nominal folds the hand into the shoulder: SceneGraph's
  signed distance between the arm's own spheres goes below 0 without the
  filter and stays above -0.5 mm with it.
"""

import itertools
from types import SimpleNamespace

import numpy as np
import pytest
from pydrake.geometry import CollisionFilterDeclaration, GeometrySet, Role
from pydrake.multibody.plant import MultibodyPlant
from pydrake.systems.analysis import Simulator
from pydrake.systems.controllers import InverseDynamicsController
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource, LogVectorOutput

from ptsf_drake import (
    AddSafetyFilter,
    ConfigurationError,
    ControlPoint,
    PointBarrier,
    PrescribedTimeSchedule,
    RobotTerms,
    SelfCollisionBarrier,
    SphereBarrier,
    scene_barriers,
)
from ptsf_drake.barriers import SelfCollisionBlock, motion_matrix, self_collision_rows
from ptsf_drake.baxter.model import AddBaxterPlantSceneGraph, AddBaxterRightArm
from ptsf_drake.baxter.scenario import Q_START
from ptsf_drake.testing import reference_rows
from ptsf_drake.tools.scale_bench import (
    ARM_SPHERES,
    NEAR_JOINT_PAIRS,
    AddArmSpheres,
    ExcludeNearJointPairs,
    no_contact,
)

HAND = ControlPoint("right_hand", (0.0, 0.02, 0.12))
ELBOW = ControlPoint("right_upper_elbow", (0.01, 0.0, 0.1))
SHOULDER = ControlPoint("right_upper_shoulder", (0.03, 0.02, 0.05))


@pytest.fixture(scope="module")
def arm():
    plant = MultibodyPlant(0.0)
    AddBaxterRightArm(plant)
    plant.Finalize()
    return plant


def _row(plant, barrier, q, v):
    """The barrier's row through the filter's protocol (``bind_row``; for a
    PointBarrier, which has a block instead, the per-row reference)."""
    if not hasattr(barrier, "bind_row"):
        A, h, hdot, drift = reference_rows(plant, [barrier], q, v)
        terms = RobotTerms(plant, [barrier.point]).Update(q, v, dynamics=False)
        return A[0], h[0], hdot[0], drift[0], terms
    points = []
    fill_row = barrier.bind_row(plant, points)
    terms = RobotTerms(plant, points).Update(q, v, dynamics=False)
    P = [k.p for k in terms.points]
    K = [motion_matrix(k.J, k.Jdot_v, v) for k in terms.points]
    b = np.zeros(plant.num_velocities())
    h, hdot, drift = fill_row(b, q, v, P, K)
    return b, h, hdot, drift, terms


def _trajectory(t):
    """q(t), v(t), vdot(t): every joint moves, folding the elbow and wrist."""
    w = np.array([1.1, 0.7, 1.9, 1.3, 2.3, 1.7, 0.9])
    a = np.array([0.4, 0.3, 0.5, 0.6, 0.5, 0.7, 0.4])
    q0 = np.array([0.1, -0.6, 0.3, 1.6, -0.2, 1.3, 0.2])
    return (
        q0 + a * np.sin(w * t),
        a * w * np.cos(w * t),
        -a * w * w * np.sin(w * t),
    )


def _h(plant, context, barrier, q):
    plant.SetPositions(context, q)
    world = plant.world_frame()
    p = [
        plant.CalcPointsPositions(
            context, plant.GetFrameByName(c.frame), np.reshape(c.p_BQ_m, (3, 1)), world
        )[:, 0]
        for c in (barrier.point_a, barrier.point_b)
    ]
    d = p[0] - p[1]
    return float(d @ d) - barrier.radius_m**2


@pytest.mark.parametrize("pair", [(HAND, ELBOW), (HAND, SHOULDER), (ELBOW, HAND)])
def test_row_matches_central_differences_along_a_trajectory(arm, pair):
    """hdot and hddot = b nu + drift (eqs. 22-24, 45) against central
    differences of h(q(t)) computed by forward kinematics alone."""
    barrier = SelfCollisionBarrier(point_a=pair[0], point_b=pair[1], radius_m=0.1)
    context = arm.CreateDefaultContext()
    dt = 1e-4
    for t in np.linspace(0.0, 3.0, 7):
        q, v, vdot = _trajectory(t)
        b, h, hdot, drift, _ = _row(arm, barrier, q, v)
        hs = [_h(arm, context, barrier, _trajectory(t + s * dt)[0]) for s in (-1, 0, 1)]
        hdot_fd = (hs[2] - hs[0]) / (2 * dt)
        hddot_fd = (hs[2] - 2 * hs[1] + hs[0]) / dt**2
        # Truncation ~dt^2 |h'''| and round-off ~eps |h| / dt^2 (~1e-8 here).
        scale = 1.0 + abs(hddot_fd)
        assert h == pytest.approx(hs[1], abs=1e-13 * (1.0 + abs(hs[1])))
        assert hdot == pytest.approx(hdot_fd, abs=1e-6 * (1.0 + abs(hdot)))
        assert b @ vdot + drift == pytest.approx(hddot_fd, abs=2e-5 * scale)


def test_row_on_a_fixed_point_is_the_sphere_obstacles_row(arm, rng):
    """With point_b on the world (J_b = 0, Jdot_b v = 0) the row is the
    sphere barrier's of eq. 56 on point_a, to round-off."""
    c = np.array([0.6, -0.5, 0.3])
    pair = SelfCollisionBarrier(
        point_a=HAND, point_b=ControlPoint("world", tuple(c)), radius_m=0.12
    )
    obstacle = PointBarrier(
        barrier=SphereBarrier(center_m=c, radius_m=0.12), point=HAND
    )
    for _ in range(5):
        q, v = rng.uniform(-1, 1, 7), rng.normal(size=7)
        got, want = _row(arm, pair, q, v), _row(arm, obstacle, q, v)
        scale = 1.0 + np.abs(want[0]).max() + np.abs(want[1:4]).max()
        np.testing.assert_allclose(got[0], want[0], rtol=0, atol=1e-13 * scale)
        np.testing.assert_allclose(got[1:4], want[1:4], rtol=0, atol=1e-13 * scale)


def test_vectorized_rows_and_block_equal_the_row(arm, rng):
    """self_collision_rows and SelfCollisionBlock over stacked kinematics
    equal each SelfCollisionBarrier's row, to round-off."""
    frames = list(ARM_SPHERES)
    points = [ControlPoint(f, tuple(p)) for f in frames for p, _ in ARM_SPHERES[f][:1]]
    barriers = [
        SelfCollisionBarrier(point_a=a, point_b=b, radius_m=0.1 + 0.01 * k)
        for k, (a, b) in enumerate(itertools.combinations(points, 2))
    ]
    m, n = len(barriers), arm.num_velocities()
    order = []
    block = SelfCollisionBlock.from_barriers(barriers, np.arange(m)[::-1], order)
    for _ in range(3):
        q, v = rng.uniform(-1.5, 1.5, n), rng.normal(size=n)
        terms = RobotTerms(arm, order).Update(q, v, dynamics=False)
        kin = SimpleNamespace(
            P=np.array([k.p for k in terms.points]),
            J=np.array([k.J for k in terms.points]),
            Jdot_v=np.array([k.Jdot_v for k in terms.points]),
            Jv=np.array([k.J @ v for k in terms.points]),
        )
        want = [_row(arm, b, q, v) for b in barriers]
        A_want = np.array([w[0] for w in want])
        rest_want = np.array([w[1:4] for w in want])
        scale = 1.0 + np.abs(A_want).max() + np.abs(rest_want).max()
        A, h, hdot, drift = np.zeros((m, n)), np.zeros(m), np.zeros(m), np.zeros(m)
        block.fill(kin, q, v, A, h, hdot, drift)
        rows = block.rows
        np.testing.assert_allclose(A[rows], A_want, rtol=0, atol=1e-13 * scale)
        np.testing.assert_allclose(
            np.column_stack([h, hdot, drift])[rows],
            rest_want,
            rtol=0,
            atol=1e-13 * scale,
        )
        i = [order.index(b.point_a) for b in barriers]
        j = [order.index(b.point_b) for b in barriers]
        r = np.array([b.radius_m for b in barriers])
        A2, h2, hd2, dr2 = np.zeros((m, n)), np.zeros(m), np.zeros(m), np.zeros(m)
        self_collision_rows(kin.P, kin.J, kin.Jdot_v, kin.Jv, i, j, r, A2, h2, hd2, dr2)
        np.testing.assert_allclose(A2, A_want, rtol=0, atol=1e-13 * scale)
        np.testing.assert_allclose(
            np.column_stack([h2, hd2, dr2]), rest_want, rtol=0, atol=1e-13 * scale
        )


def test_bad_pairs_are_refused():
    with pytest.raises(ConfigurationError, match="same point"):
        SelfCollisionBarrier(point_a=HAND, point_b=HAND, radius_m=0.1)
    with pytest.raises(ConfigurationError, match=r"radius_m=0.*> 0"):
        SelfCollisionBarrier(point_a=HAND, point_b=ELBOW, radius_m=0.0)
    with pytest.raises(ConfigurationError, match="must be a ControlPoint"):
        SelfCollisionBarrier(point_a="right_hand", point_b=ELBOW, radius_m=0.1)


# ---- the scene's pairs ---------------------------------------------------------


def _scene(extra_filter=()):
    builder = DiagramBuilder()
    plant, scene_graph = AddBaxterPlantSceneGraph(builder, 1e-3)
    AddArmSpheres(plant)
    plant.Finalize()
    manager = scene_graph.collision_filter_manager()
    for a, b in extra_filter:
        sets = [
            GeometrySet(plant.GetCollisionGeometriesForBody(plant.GetBodyByName(x)))
            for x in (a, b)
        ]
        manager.Apply(CollisionFilterDeclaration().ExcludeBetween(*sets))
    return builder, plant, scene_graph


def _expected_pairs(plant, excluded_bodies):
    """Every pair of spheres on two bodies that no joint connects, outside
    ``excluded_bodies``: labels "<link>_<k>|<link>_<k>" in sphere order."""
    adjacent = {
        frozenset((j.parent_body().name(), j.child_body().name()))
        for j in (plant.get_joint(i) for i in plant.GetJointIndices())
    }
    skip = adjacent | {frozenset(p) for p in excluded_bodies}
    spheres = [
        (link, f"baxter_right_arm::{link}_{k}", r)
        for link, items in ARM_SPHERES.items()
        for k, (_, r) in enumerate(items)
    ]
    return {
        f"{na}|{nb}": ra + rb
        for (la, na, ra), (lb, nb, rb) in itertools.combinations(spheres, 2)
        if la != lb and frozenset((la, lb)) not in skip
    }


def test_scene_pairs_skip_joined_filtered_and_excluded_bodies():
    user = [
        ("right_hand", "right_upper_shoulder"),
        ("right_lower_elbow", "right_wrist"),
    ]
    _, plant, scene_graph = _scene(extra_filter=NEAR_JOINT_PAIRS)
    arm = plant.GetModelInstanceByName("baxter_right_arm")
    rows = scene_barriers(
        plant,
        scene_graph,
        robot_instances=arm,
        self_collision=True,
        self_collision_exclude=user,
        margin_m=0.004,
    )
    pairs = {b.label: b.radius_m for b in rows if isinstance(b, SelfCollisionBarrier)}
    want = _expected_pairs(plant, [*NEAR_JOINT_PAIRS, *user])
    assert set(pairs) == set(want)
    assert len(pairs) > 80  # a whole arm's pairs, not a handful
    for label, r in want.items():
        assert pairs[label] == pytest.approx(r + 0.004, abs=1e-15)
    # No obstacle in this scene: the rows are the pairs alone.
    assert len(rows) == len(pairs)
    # Without the SceneGraph exclusions, those bodies' pairs come back.
    _, plant2, scene_graph2 = _scene()
    rows2 = scene_barriers(
        plant2,
        scene_graph2,
        robot_instances=plant2.GetModelInstanceByName("baxter_right_arm"),
        self_collision=True,
    )
    assert {b.label for b in rows2} == set(_expected_pairs(plant2, []))
    # Bodies are also accepted as objects.
    body = plant.GetBodyByName
    rows3 = scene_barriers(
        plant,
        scene_graph,
        robot_instances=arm,
        self_collision=True,
        self_collision_exclude=[(body(a), body(b)) for a, b in user],
    )
    assert {b.label for b in rows3} == set(want)


def test_scene_self_collision_arguments_are_checked():
    _, plant, scene_graph = _scene()
    arm = plant.GetModelInstanceByName("baxter_right_arm")
    with pytest.raises(ConfigurationError, match="no supported obstacle"):
        scene_barriers(plant, scene_graph, robot_instances=arm)
    with pytest.raises(ConfigurationError, match=r"'right_elbow'.*right_upper_elbow"):
        scene_barriers(
            plant,
            scene_graph,
            robot_instances=arm,
            self_collision=True,
            self_collision_exclude=[("right_elbow", "right_hand")],
        )
    with pytest.raises(ConfigurationError, match="self_collision is False"):
        scene_barriers(
            plant,
            scene_graph,
            robot_instances=arm,
            self_collision_exclude=[("right_hand", "right_upper_elbow")],
        )
    with pytest.raises(ConfigurationError, match="pair"):
        scene_barriers(
            plant,
            scene_graph,
            robot_instances=arm,
            self_collision=True,
            self_collision_exclude=["right_hand"],
        )


# ---- a closed loop that folds the arm into itself ----------------------------

FOLD_GOAL = np.array([-0.874, -0.008, 0.623, 2.197, -0.518, 1.449, -0.726])
"""The hand in the upper shoulder (their spheres 50 mm into each other)."""


def _fold_run(filtered):
    builder, plant, scene_graph = _scene()
    for index in plant.GetJointActuatorIndices():
        plant.get_joint_actuator(index).set_effort_limit(np.inf)
    ExcludeNearJointPairs(plant, scene_graph)
    plant.SetDefaultPositions(np.asarray(Q_START))
    n = plant.num_velocities()
    controller = builder.AddSystem(
        InverseDynamicsController(
            plant, kp=[25.0] * n, ki=[0.0] * n, kd=[10.0] * n,
            has_reference_acceleration=False,
        )
    )  # fmt: skip
    goal = builder.AddSystem(ConstantVectorSource(np.concatenate([FOLD_GOAL, [0] * n])))
    state = plant.get_state_output_port()
    builder.Connect(state, controller.get_input_port_estimated_state())
    builder.Connect(goal.get_output_port(), controller.get_input_port_desired_state())
    torque = controller.get_output_port_generalized_force()
    rows = scene_barriers(
        plant,
        scene_graph,
        robot_instances=plant.GetModelInstanceByName("baxter_right_arm"),
        self_collision=True,
    )
    if filtered:
        AddSafetyFilter(
            builder=builder,
            plant=plant,
            nominal_torque=torque,
            barriers=rows,
            schedule=PrescribedTimeSchedule(T=3.0, c=4.0, mu2_max=6.25, blend=2.5),
        )
    else:
        builder.Connect(torque, plant.get_actuation_input_port())
    log = LogVectorOutput(state, builder, 5e-3)
    diagram = builder.Build()
    simulator = Simulator(diagram)
    no_contact(scene_graph, simulator.get_mutable_context())
    simulator.AdvanceTo(1.5)
    q = log.FindLog(simulator.get_context()).data()[:n].T
    # SceneGraph's signed distance between the arm's own geometries (the
    # pairs its model's collision filters keep: the scene holds nothing
    # else); the simulation had no contact, so the spheres may go through.
    context = diagram.CreateDefaultContext()
    plant_context = plant.GetMyMutableContextFromRoot(context)
    sg_context = scene_graph.GetMyContextFromRoot(context)
    closest = np.inf
    for qk in q:
        plant.SetPositions(plant_context, qk)
        query = scene_graph.get_query_output_port().Eval(sg_context)
        pairs = query.ComputeSignedDistancePairwiseClosestPoints()
        closest = min(closest, min(p.distance for p in pairs))
    inspector = scene_graph.model_inspector()
    assert len(inspector.GetAllGeometryIds(Role.kProximity)) == 21
    return closest, q


@pytest.mark.slow  # a closed loop with self-collision rows (6 s)
def test_filter_keeps_a_folding_arm_off_itself():
    unfiltered, _ = _fold_run(False)
    filtered, q = _fold_run(True)
    assert unfiltered < -0.01  # the nominal folds the hand into the shoulder
    assert filtered >= -0.5e-3
    assert np.linalg.norm(q[-1] - q[0]) > 0.5  # and the arm did move


def test_explicit_points_pair_unless_their_bodies_are_filtered():
    """With control_points, a pair of points on two bodies gets a row unless
    the collision filters exclude every pair of their bodies' geometries."""
    _, plant, scene_graph = _scene()
    hand2 = ControlPoint("right_hand", (0.0, 0.0, 0.05))
    wrist = ControlPoint("right_wrist", (0.0, 0.0, 0.02))
    tool = [ControlPoint("right_tool", (0.0, 0.0, z)) for z in (0.0, -0.05)]
    points = [(HAND, 0.04), (hand2, 0.03), (ELBOW, 0.06), (wrist, 0.05)]
    points += [(t, 0.02) for t in tool]  # right_tool: a body without geometry
    rows = scene_barriers(
        plant,
        scene_graph,
        robot_instances=plant.GetModelInstanceByName("baxter_right_arm"),
        control_points=points,
        self_collision=True,
    )
    got = {b.label: (b.point_a, b.point_b, b.radius_m) for b in rows}
    # hand-hand, tool-tool: one body; hand-wrist: a joint connects them
    # (filtered); the tool has no geometry: only the joint to the hand
    # excludes a pair.
    assert got == {
        "right_hand#0|right_upper_elbow": (HAND, ELBOW, 0.1),
        "right_hand#1|right_upper_elbow": (hand2, ELBOW, 0.09),
        "right_upper_elbow|right_wrist": (ELBOW, wrist, 0.11),
        **{
            f"{a}|right_tool#{k}": (p, t, r + 0.02)
            for k, t in enumerate(tool)
            for a, p, r in (
                ("right_upper_elbow", ELBOW, 0.06),
                ("right_wrist", wrist, 0.05),
            )
        },
    }
