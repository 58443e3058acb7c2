"""Exact distances to convex polytopes (barriers/polytope.py) and their rows.

Every distance is checked against exact distances computed here, another
way: outside, the closest point of the hull as a QP over the convex
combinations of its vertices (Wolfe's active-set method, certified);
inside, the deepest face plane of qhull's hull of the same vertices
(scipy). Points near vertices, edges and faces, on both sides. Then the
gradient and Hessian against central differences, the block (many
polytopes of different sizes at once) against the row-by-row form, the
rows of scene_barriers against SceneGraph's point query and central
differences in q, the curvature bound against the worst Taylor shortfall
found by sampling, and the refusal of polytope pairs.
"""

import dataclasses
import subprocess
import sys
import warnings

import numpy as np
import pytest
from conftest import PLANAR_ARM_URDF
from pydrake.geometry import Box, Capsule, Convex, HalfSpace, Sphere
from pydrake.math import RigidTransform, RollPitchYaw
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import AddMultibodyPlantSceneGraph, CoulombFriction
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder, LeafSystem
from pydrake.systems.primitives import Integrator, LogVectorOutput
from scipy.spatial import ConvexHull

from ptsf_drake.barriers.curvature import row_curvature_bounds
from ptsf_drake.barriers.polytope import (
    ConvexPolytope,
    PolytopeBarrier,
    PolytopeRows,
)
from ptsf_drake.barriers.scene_distance import (
    SceneDistanceBarrier,
    SceneDistanceRows,
    SceneQueries,
)
from ptsf_drake.errors import ConfigurationError
from ptsf_drake.robot_terms import RobotTerms
from ptsf_drake.scene import scene_barriers
from ptsf_drake.schedules import ExponentialSchedule
from ptsf_drake.testing import reference_rows
from ptsf_drake.velocity_filter import AddVelocitySafetyFilter

FRICTION = CoulombFriction(0.5, 0.5)
SIZE_M = 0.1  # the hulls' size: tolerances are scaled to it
EXACT_TOL_M = 1e-9 * SIZE_M * 10  # the two exact ways agree to ~1e-10 m


def hull_points(rng, n=14, axes=(0.1, 0.07, 0.05)):
    """n points on an ellipsoid: every one a vertex of their hull."""
    u = rng.normal(size=(n, 3))
    return u / np.linalg.norm(u, axis=1, keepdims=True) * np.array(axes)


def write_obj(path, V):
    hull = ConvexHull(V)
    lines = [f"v {x:.17g} {y:.17g} {z:.17g}" for x, y, z in V]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in hull.simplices]
    path.write_text("\n".join(lines) + "\n")
    return str(path)


def qp_distance(V, x):
    """|x - closest point of conv(V)|: the QP min |sum lambda_i (v_i - x)|
    over the simplex by Wolfe's active-set method (exact in finitely many
    steps), stopped by its optimality certificate ``c . c <= min_v c . w_v``
    (c the closest point, w_v = v - x, both about x)."""
    W = V - x
    S, lam = [int(np.argmin(np.einsum("ij,ij->i", W, W)))], np.array([1.0])
    scale = float((W * W).sum(axis=1).max())
    for _ in range(100):
        c = lam @ W[S]
        j = int(np.argmin(W @ c))
        if c @ c - W[j] @ c <= 1e-13 * scale or j in S:
            return float(np.linalg.norm(c))
        S, lam = [*S, j], np.append(lam, 0.0)
        while True:
            # The affine minimiser of the active set (KKT of min |W_S' a|^2,
            # sum a = 1).
            G = W[S] @ W[S].T
            K = np.block([[G, np.ones((len(S), 1))], [np.ones((1, len(S))), 0]])
            a = np.linalg.lstsq(K, np.append(np.zeros(len(S)), 1.0), rcond=None)[0]
            a = a[: len(S)]
            if (a > 1e-14).all():
                lam = a
                break
            drop = a <= 1e-14
            theta = min(lam[drop] / (lam[drop] - a[drop]), default=1.0)
            lam = theta * a + (1 - theta) * lam
            keep = lam > 1e-14
            S, lam = [k for k, z in zip(S, keep, strict=True) if z], lam[keep]
    raise AssertionError(f"Wolfe's method did not converge at {x}")


def plane_depth(V, x):
    """max over qhull's face planes of (n . x + offset): the signed distance
    inside (<= 0), a lower bound outside."""
    eq = ConvexHull(V).equations
    return float((eq[:, :3] @ x + eq[:, 3]).max())


def exact_distance(V, x):
    depth = plane_depth(V, x)
    return depth if depth <= 0 else qp_distance(V, x)


def near_features(rng, polytope: ConvexPolytope, count=6):
    """Points near every vertex, edge midpoint and face centroid, at
    1e-4 to 1e-1 of the size, on both sides."""
    P = polytope
    features = [P.vertices_m, P.vertices_m[P.edges].mean(axis=1)]
    features.append(P.vertices_m[P.triangles].mean(axis=1))
    pts = []
    for F in features:
        for scale in (1e-4, 1e-3, 1e-2, 1e-1):
            u = rng.normal(size=F.shape)
            u /= np.linalg.norm(u, axis=1, keepdims=True)
            pts.append(F + scale * SIZE_M * u)
    pts = np.concatenate(pts)
    return pts[rng.choice(len(pts), size=min(len(pts), count * 40), replace=False)]


@pytest.fixture(scope="module")
def hull14():
    rng = np.random.default_rng(7)
    V = hull_points(rng) @ RollPitchYaw(0.3, -0.2, 0.5).ToRotationMatrix().matrix().T
    return V + np.array([0.55, 0.0, 0.5])


def polytope_of(V):
    return ConvexPolytope(V, ConvexHull(V).simplices)


def test_point_distances_are_exact_near_vertices_edges_and_faces(hull14, rng):
    P = polytope_of(hull14)
    shape = PolytopeBarrier(P)
    x = near_features(rng, P)
    d = np.array([shape.value(p) for p in x])
    ref = np.array([exact_distance(hull14, p) for p in x])
    assert (d < 0).sum() > 40 and (d > 0).sum() > 40  # both sides
    np.testing.assert_allclose(d, ref, rtol=0, atol=EXACT_TOL_M)
    # Far away too (in the face, edge and vertex regions alike).
    far = P.center_m + rng.normal(size=(60, 3)) * 3 * SIZE_M
    np.testing.assert_allclose(
        [shape.value(p) for p in far],
        [exact_distance(hull14, p) for p in far],
        rtol=0,
        atol=EXACT_TOL_M,
    )


def test_a_box_is_exact_on_both_sides(rng):
    box = Box(0.3, 0.2, 0.1)
    X = RigidTransform(RollPitchYaw(0.4, 0.1, -0.3), [0.1, -0.2, 0.3])
    shape = PolytopeBarrier(ConvexPolytope.FromShape(box, X))
    a = 0.5 * np.array([0.3, 0.2, 0.1])
    for _ in range(200):
        y = rng.uniform(-2, 2, size=3) * a  # in the box's frame
        outside = np.maximum(np.abs(y) - a, 0.0)
        ref = np.linalg.norm(outside) if outside.any() else (np.abs(y) - a).max()
        assert shape.value(X @ y) == pytest.approx(ref, abs=1e-15 + 1e-13 * SIZE_M)


def test_gradient_and_hessian_are_central_differences(hull14, rng):
    shape = PolytopeBarrier(PolytopeBarrier(polytope_of(hull14)).polytope)
    eps = 1e-6
    checked = {"in": 0, "out": 0, "curved": 0}
    for p in near_features(rng, shape.polytope):
        d, g, H = shape.value(p), shape.gradient(p), shape.hessian(p)
        if abs(d) < 1e-4:
            continue
        fd = np.array(
            [
                (shape.value(p + eps * e) - shape.value(p - eps * e)) / (2 * eps)
                for e in np.eye(3)
            ]
        )
        # Away from a kink (inside: two faces equally deep) the gradient is
        # the difference quotient to O(eps^2 / d^2) (d's third derivative).
        tol = 1e-9 + 10 * (eps / d) ** 2
        if np.abs(fd - g).max() > tol and d < 0:
            continue  # a kink inside, within eps
        np.testing.assert_allclose(g, fd, rtol=0, atol=tol)
        assert np.linalg.norm(g) == pytest.approx(1.0, abs=1e-12)
        checked["in" if d < 0 else "out"] += 1
        if d > 0:
            fdH = np.array(
                [
                    (shape.gradient(p + eps * e) - shape.gradient(p - eps * e))
                    / (2 * eps)
                    for e in np.eye(3)
                ]
            )
            tol = 1e-7 / d + 10 * eps**2 / d**3
            if np.abs(fdH - fdH.T).max() > tol:
                continue  # the closest feature changes within eps
            np.testing.assert_allclose(H, fdH, rtol=0, atol=tol)
            checked["curved"] += np.abs(H).max() > 0
    assert checked["in"] > 20 and checked["out"] > 20 and checked["curved"] > 10


def test_the_block_equals_each_row_for_polytopes_of_different_sizes(hull14, rng):
    """Stacked with padding (8, 12 and 24 triangles), the block's rows are
    each shape's own fill_row."""
    octa = np.array(
        [
            [0.1, 0, 0],
            [-0.1, 0, 0],
            [0, 0.1, 0],
            [0, -0.1, 0],
            [0, 0, 0.15],
            [0, 0, -0.15],
        ]
    )
    shapes = [
        PolytopeBarrier(polytope_of(octa), 0.02),
        PolytopeBarrier(ConvexPolytope.FromShape(Box(0.2, 0.1, 0.3), RigidTransform())),
        PolytopeBarrier(polytope_of(hull14), 0.05),
    ] * 3
    n = 4
    centers = np.array([s.polytope.center_m for s in shapes])
    p = centers + rng.normal(size=(len(shapes), 3)) * 0.1  # in and out
    K = rng.normal(size=(len(shapes), 3, n + 2))
    b = np.zeros((len(shapes), n))
    h, hdot, drift = PolytopeRows(shapes).evaluate(p, K, b)
    for i, shape in enumerate(shapes):
        bi = np.zeros(n)
        hi, hdoti, drifti = shape.fill_row(bi, p[i], K[i])
        np.testing.assert_allclose(
            [h[i], hdot[i], drift[i]], [hi, hdoti, drifti], rtol=1e-12, atol=1e-14
        )
        np.testing.assert_allclose(b[i], bi, rtol=1e-12, atol=1e-14)
        assert hi == pytest.approx(
            exact_distance(shape.polytope.vertices_m, p[i]) - shape.clearance_m,
            abs=EXACT_TOL_M,
        )


# ---- rows on a robot ---------------------------------------------------------------

TIP_R, ELBOW_R = 0.03, 0.05
OBSTACLE_X = RigidTransform(RollPitchYaw(0.5, 0.2, 0.1), [0.45, 0.0, 0.55])


def build(obj, *, robot_convex=False, capsule=False, capsule_obstacle=False):
    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlantSceneGraph(builder, 0.0)
    (arm,) = Parser(plant).AddModelsFromString(PLANAR_ARM_URDF, "urdf")
    body = plant.GetBodyByName
    add = plant.RegisterCollisionGeometry
    add(body("link1"), RigidTransform([0, 0, 0.25]), Sphere(ELBOW_R), "elbow", FRICTION)
    add(body("tip"), RigidTransform(), Sphere(TIP_R), "tip", FRICTION)
    if robot_convex:
        add(
            body("link2"), RigidTransform([0, 0, 0.2]), Convex(obj, 0.5), "lc", FRICTION
        )
    if capsule:
        add(
            body("link2"),
            RigidTransform([0, 0, 0.2]),
            Capsule(0.02, 0.2),
            "cap",
            FRICTION,
        )
    add(plant.world_body(), OBSTACLE_X, Convex(obj), "hull", FRICTION)
    if capsule_obstacle:
        X = RigidTransform([-0.5, 0.0, 0.5])
        add(plant.world_body(), X, Capsule(0.03, 0.3), "bar", FRICTION)
    plant.Finalize()
    return builder.Build(), plant, scene_graph, arm


@pytest.fixture(scope="module")
def obj14(tmp_path_factory):
    V = hull_points(np.random.default_rng(3), axes=(0.12, 0.09, 0.07))
    return write_obj(tmp_path_factory.mktemp("exact") / "hull14.obj", V), V


@pytest.mark.parametrize("distance_queries", [False, True])
def test_scene_rows_are_the_point_query_and_dh_dq(obj14, rng, distance_queries):
    """A robot ball against a Convex: the exact row in both modes; h is
    SceneGraph's point query minus the radius and the QP's distance; b is
    the central difference of h in q."""
    obj, V = obj14
    _, plant, scene_graph, arm = build(obj)
    rows = scene_barriers(
        plant,
        scene_graph,
        robot_instances=arm,
        margin_m=0.01,
        distance_queries=distance_queries,
    )
    assert [r.label for r in rows] == ["hull@planar_arm::elbow", "hull@planar_arm::tip"]
    assert all(isinstance(r.barrier, PolytopeBarrier) for r in rows)
    queries = SceneQueries(plant, scene_graph)
    terms = RobotTerms(plant)
    V_W = np.array([OBSTACLE_X @ v for v in V])
    for _ in range(25):
        q = rng.uniform(-1.5, 1.5, size=2)
        terms.SetState(q, np.zeros(2))
        query = queries.Update(terms.context)
        for row, radius in zip(rows, (ELBOW_R, TIP_R), strict=True):
            p = row.point.frame, row.point.p_BQ
            frame = plant.GetFrameByName(p[0])
            p_W = frame.CalcPoseInWorld(terms.context) @ np.asarray(p[1])
            h = row.barrier.value(p_W)
            (found,) = [
                r
                for r in query.ComputeSignedDistanceToPoint(p_W, 10.0)
                if scene_graph.model_inspector().GetName(r.id_G) == "hull"
            ]
            assert h == pytest.approx(found.distance - radius - 0.01, abs=1e-9)
            assert h == pytest.approx(
                exact_distance(V_W, p_W) - radius - 0.01, abs=EXACT_TOL_M
            )


def test_rows_b_is_dh_dq_by_central_differences(obj14, rng):
    _, plant, scene_graph, arm = build(obj14[0])
    rows = scene_barriers(plant, scene_graph, robot_instances=arm)
    eps = 1e-6
    for _ in range(40):
        q = rng.uniform(-1.5, 1.5, size=2)
        A, _, _, _ = reference_rows(plant, rows, q, np.zeros(2))
        fd = np.array(
            [
                (
                    reference_rows(plant, rows, q + eps * e, np.zeros(2))[1]
                    - reference_rows(plant, rows, q - eps * e, np.zeros(2))[1]
                )
                / (2 * eps)
                for e in np.eye(2)
            ]
        ).T
        # O(eps^2 |H| |J|^2) away from a switch of the closest feature.
        np.testing.assert_allclose(A, fd, atol=1e-5)


def taylor_shortfall(plant, row, q, v, steps):
    """max over s of (h + s b'v - h(q + s v)) / (s^2 / 2 |v|^2): the least
    lambda for which the sampled-data bound holds along this motion."""
    A, h, _, _ = reference_rows(plant, [row], q, np.zeros(2))
    worst = -np.inf
    for s in steps:
        hs = reference_rows(plant, [row], q + s * v, np.zeros(2))[1][0]
        worst = max(worst, (h[0] + s * A[0] @ v - hs) / (0.5 * s * s * (v @ v)))
    return worst


@pytest.mark.slow
def test_the_curvature_bound_covers_the_worst_shortfall_found(obj14, rng):
    """lambda = the point's chain bound times |dh/dp| = 1 (V2, V9) is at least
    the Taylor shortfall of h along sampled held commands, near and in the
    hull, across feature switches; and the shortfall is a fair part of it
    (the test would see a bound too small)."""
    _, plant, scene_graph, arm = build(obj14[0])
    rows = scene_barriers(plant, scene_graph, robot_instances=arm)
    lam = row_curvature_bounds(plant, rows)
    assert np.all(lam > 0)
    steps = np.linspace(0.002, 0.2, 12)
    worst = np.zeros(len(rows))
    for _ in range(150):
        q = rng.uniform(-1.5, 1.5, size=2)
        v = rng.normal(size=2)
        v /= np.linalg.norm(v)
        for i, row in enumerate(rows):
            worst[i] = max(worst[i], taylor_shortfall(plant, row, q, v, steps))
    assert np.all(worst <= lam * (1 + 1e-9))
    print(f"worst shortfall / lambda: {worst / lam}")
    assert np.all(worst >= 0.3 * lam), (worst, lam)


# ---- what scene_barriers refuses or warns about --------------------------------------


def test_polytope_pairs_are_refused_naming_the_pair_and_the_alternative(obj14):
    _, plant, scene_graph, arm = build(obj14[0], robot_convex=True)
    with pytest.raises(
        ConfigurationError,
        match=r"'hull@planar_arm::lc' is a pair of polytopes \(a Convex and a "
        r"Convex\).*first order in the period.*sphere_cover",
    ):
        scene_barriers(plant, scene_graph, robot_instances=arm, distance_queries=True)
    with pytest.warns(UserWarning, match="pair of polytopes"):
        rows = scene_barriers(
            plant,
            scene_graph,
            robot_instances=arm,
            distance_queries=True,
            skip_unsupported=True,
        )
    assert [r.label for r in rows] == ["hull@planar_arm::elbow", "hull@planar_arm::tip"]


def test_a_capsule_gets_its_sphere_covers_exact_rows_and_a_capsule_pair_warns(obj14):
    """With distance queries a robot Capsule against a Convex is its sphere
    cover's exact rows (no SceneGraph pair, no warning), each ball's h the
    exact distance of its centre minus its radius; against a Capsule
    obstacle it stays a SceneGraph row, with a warning naming the pair."""
    obj, V = obj14
    _, plant, scene_graph, arm = build(obj, capsule=True)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        rows = scene_barriers(
            plant, scene_graph, robot_instances=arm, distance_queries=True
        )
    cover = [r for r in rows if "cap#" in r.label]
    assert len(cover) >= 2 and all(
        isinstance(r.barrier, PolytopeBarrier) for r in cover
    )
    assert len(rows) == len(cover) + 2  # the two balls' exact rows
    q = np.array([0.4, -0.3])
    _, h, _, _ = reference_rows(plant, cover, q, np.zeros(2))
    context = plant.CreateDefaultContext()
    plant.SetPositions(context, q)
    V_W = np.array([OBSTACLE_X @ v for v in V])
    for row, hi in zip(cover, h, strict=True):
        p = plant.GetFrameByName(row.point.frame).CalcPoseInWorld(context) @ np.asarray(
            row.point.p_BQ
        )
        assert hi == pytest.approx(
            exact_distance(V_W, p) - row.barrier.clearance_m, abs=EXACT_TOL_M
        )
    _, plant, scene_graph, arm = build(obj, capsule=True, capsule_obstacle=True)
    with pytest.warns(
        UserWarning,
        match=r"iteratively.*'bar@planar_arm::cap' \(a Capsule and a Capsule\)",
    ):
        rows = scene_barriers(
            plant, scene_graph, robot_instances=arm, distance_queries=True
        )
    kinds = {r.label: type(r).__name__ for r in rows}
    assert kinds["bar@planar_arm::cap"] == "SceneDistanceBarrier"


# ---- the broadphase of SceneGraph rows ----------------------------------------


def _scene_rows(scene_graph, plant, influence):
    inspector = scene_graph.model_inspector()
    ids = {inspector.GetName(g): g for g in inspector.GetAllGeometryIds()}
    return [
        SceneDistanceBarrier(
            scene_graph=scene_graph,
            geometry_a=ids[f"planar_arm::{a}"] if f"planar_arm::{a}" in ids else ids[a],
            geometry_b=ids["hull"],
            name=a,
            influence_distance_m=influence,
        )
        for a in ("elbow", "tip", "lc")
    ]


class _Block:
    """A SceneDistanceRows block kept across ticks (its broadphase state)."""

    def __init__(self, plant, rows):
        self.plant, self.terms = plant, RobotTerms(plant)
        self.block = SceneDistanceRows(rows, np.arange(len(rows)), plant, [], {})
        self.m, self.n = len(rows), plant.num_velocities()

    def __call__(self, q):
        self.terms.SetState(q, np.zeros(self.n))
        A, h = np.zeros((self.m, self.n)), np.zeros(self.m)
        self.block.fill(self.terms, q, np.zeros(self.n), A, h, h.copy(), h.copy())
        return h, A


def test_the_lipschitz_bound_of_a_scene_row_holds(obj14, rng):
    """|h(q') - h(q)| <= sum_j L_j |q'_j - q_j| for the ball and link rows,
    near each other and far; and it is not loose by orders of magnitude."""
    _, plant, scene_graph, _ = build(obj14[0], robot_convex=True)
    rows = _scene_rows(scene_graph, plant, 0.05)
    L = _Block(plant, rows).block._L
    full = _Block(plant, _scene_rows(scene_graph, plant, np.inf))
    ratio = np.zeros(len(rows))
    for _ in range(300):
        q = rng.uniform(-2, 2, size=2)
        dq = rng.normal(size=2) * 10.0 ** rng.uniform(-3, 0)
        h0, h1 = full(q)[0], full(q + dq)[0]
        ratio = np.maximum(ratio, np.abs(h1 - h0) / (L @ np.abs(dq)))
    assert np.all(ratio <= 1 + 1e-9), ratio
    print(f"largest |dh| / (L |dq|): {ratio}")
    assert np.all(ratio > 0.2), ratio


def test_the_broadphase_gives_a_lower_bound_and_measures_the_near_rows(obj14, rng):
    """Along a random walk: a skipped row's h is <= its true h and its b is
    0; a measured row is the full block's; rows are skipped, then measured
    again as the arm comes near."""
    _, plant, scene_graph, _ = build(obj14[0], robot_convex=True)
    culled = _Block(plant, _scene_rows(scene_graph, plant, 0.05))
    full = _Block(plant, _scene_rows(scene_graph, plant, np.inf))
    q = np.array([-1.5, 0.3])
    skipped = measured_near = 0
    for _ in range(400):
        q = q + np.array([0.01, 0.004]) + rng.normal(size=2) * 0.005
        h, A = culled(q)
        h_true, A_true = full(q)
        near = culled.block.evaluated
        np.testing.assert_array_equal(h[near], h_true[near])
        np.testing.assert_array_equal(A[near], A_true[near])
        assert np.all(h[~near] <= h_true[~near] + 1e-12)
        assert np.all(h[~near] > 0.05) and not A[~near].any()
        skipped += int((~near).sum())
        measured_near += int((near & (h_true < 0.05)).sum())
    assert skipped > 300 and measured_near > 20


# ---- the tools ---------------------------------------------------------------


@pytest.mark.slow
def test_the_accuracy_tool_prints_exact_rows_within_1e_6():
    out = subprocess.run(
        [sys.executable, "-m", "ptsf_drake.tools.distance_accuracy", "--samples", "4"],
        capture_output=True,
        text=True,
        check=True,
        timeout=600,
    ).stdout
    rows = [line.split("|")[1:-1] for line in out.splitlines()[2:]]
    exact = [r for r in rows if r[1].strip() == "exact row"]
    assert len(exact) == 6  # three balls' pairs, outside and inside
    assert all(float(r[3]) <= 1e-6 and float(r[6]) <= 1e-9 for r in exact)
    assert any(r[1].strip() == "SceneGraph pair" for r in rows)


@pytest.mark.slow
def test_the_tick_tool_runs():
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "ptsf_drake.tools.distance_tick",
            "--states",
            "5",
            "--repeats",
            "1",
        ],
        capture_output=True,
        text=True,
        check=True,
        timeout=600,
    ).stdout
    assert "scene+broadphase / scene" in out and "exact" in out


# ---- a closed loop ---------------------------------------------------------------


class _Toward(LeafSystem):
    """v_nom = k (target - q), saturated at 1 rad/s."""

    def __init__(self, target):
        super().__init__()
        self._target = np.asarray(target, float)
        self._q = self.DeclareVectorInputPort("q", 2)
        self.DeclareVectorOutputPort("v", 2, self._calc)

    def _calc(self, context, output):
        v = 10.0 * (self._target - self._q.Eval(context))
        output.SetFromVector(2.0 * v / max(1.0, np.abs(v).max()))


@pytest.mark.slow
def test_closed_loop_keeps_the_balls_off_the_hull_between_samples(obj14):
    """The nominal drives the tip into the 14-vertex hull; the velocity
    filter on the exact rows, with their computed curvature bounds (V9), the
    ESf at alpha dt = 1 and a command held 10 ms at up to 2 rad/s, keeps
    both balls off it at every 0.25 ms, measured by SceneGraph's point
    query (exact, independent of the rows), and the tip comes within 5 mm.
    With lambda = 0 (no margin) the tip goes into the hull."""
    obj, _ = obj14
    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlantSceneGraph(builder, 0.0)
    Parser(plant).AddModelsFromString(PLANAR_ARM_URDF, "urdf")
    body, add = plant.GetBodyByName, plant.RegisterCollisionGeometry
    add(body("link1"), RigidTransform([0, 0, 0.25]), Sphere(ELBOW_R), "elbow", FRICTION)
    add(body("tip"), RigidTransform(), Sphere(TIP_R), "tip", FRICTION)
    add(plant.world_body(), OBSTACLE_X, Convex(obj), "hull", FRICTION)
    plant.Finalize()
    rows = scene_barriers(
        plant, scene_graph, robot_instances=plant.GetModelInstanceByName("planar_arm")
    )
    # A target that puts the tip well inside the hull.
    grid = [
        np.array([a, b])
        for a in np.linspace(-1.5, 1.5, 61)
        for b in np.linspace(-2, 2, 81)
    ]
    h_grid = [reference_rows(plant, rows, q, np.zeros(2))[1][1] for q in grid]
    target = grid[int(np.argmin(h_grid))]
    q0 = np.zeros(2)
    assert (
        min(h_grid) < -0.04
        and reference_rows(plant, rows, q0, np.zeros(2))[1].min() > 0.05
    )
    dt = 1e-2
    arm = builder.AddSystem(Integrator(2))
    nominal = builder.AddSystem(_Toward(target))
    AddVelocitySafetyFilter(
        builder=builder,
        plant=plant,
        nominal_velocity=nominal.get_output_port(),
        barriers=rows,
        schedule=ExponentialSchedule(rho=1.0 / dt),  # alpha dt = 1: no slack
        period_s=dt,
        state=arm.get_output_port(),
        safe_velocity=arm.get_input_port(),
        velocity_limits=(-2 * np.ones(2), 2 * np.ones(2)),
        positions_input=True,
    )
    builder.Connect(arm.get_output_port(), nominal.get_input_port())
    q_log = LogVectorOutput(arm.get_output_port(), builder, publish_period=2.5e-4)
    diagram = builder.Build()
    sim = Simulator(diagram)
    ctx = sim.get_mutable_context()
    arm.set_integral_value(arm.GetMyMutableContextFromRoot(ctx), q0)
    sim.AdvanceTo(2.0)
    queries, context = SceneQueries(plant, scene_graph), plant.CreateDefaultContext()
    inspector = scene_graph.model_inspector()
    frames = [plant.GetFrameByName("link1"), plant.GetFrameByName("tip")]
    offsets = [np.array([0, 0, 0.25]), np.zeros(3)]
    clearance = []
    for q in q_log.FindLog(ctx).data().T:
        plant.SetPositions(context, q)
        query = queries.Update(context)
        row = []
        for frame, offset, radius in zip(
            frames, offsets, (ELBOW_R, TIP_R), strict=True
        ):
            p = frame.CalcPoseInWorld(context) @ offset
            (hit,) = [
                r
                for r in query.ComputeSignedDistanceToPoint(p, 10.0)
                if inspector.GetName(r.id_G) == "hull"
            ]
            row.append(hit.distance - radius)
        clearance.append(row)
    clearance = np.array(clearance)
    assert clearance.min() >= -1e-12, clearance.min(axis=0)
    assert clearance[:, 1].min() < 5e-3


def test_bad_polytopes_and_influence_distances_are_refused(obj14):
    cube = ConvexPolytope.FromShape(Box(1, 1, 1), RigidTransform())
    with pytest.raises(ConfigurationError, match=r"vertices_m of shape \(3, 3\)"):
        ConvexPolytope(np.eye(3), [[0, 1, 2]])
    with pytest.raises(ConfigurationError, match="indices into the 8 vertices"):
        ConvexPolytope(cube.vertices_m, [[0, 1, 8]])
    dent = cube.vertices_m.copy()
    dent[0] *= 0.5  # a corner pushed in: not convex
    with pytest.raises(ConfigurationError, match="not convex"):
        ConvexPolytope(dent, cube.triangles)
    with pytest.raises(ConfigurationError, match="no area"):
        ConvexPolytope(cube.vertices_m, [[0, 0, 1], *cube.triangles])
    with pytest.raises(ConfigurationError, match="must be a ConvexPolytope"):
        PolytopeBarrier("hull")
    _, plant, scene_graph, _ = build(obj14[0])
    with pytest.raises(ConfigurationError, match=r"influence_distance_m=-0.1"):
        _scene_rows(scene_graph, plant, -0.1)


def test_a_row_with_no_lipschitz_bound_is_always_measured(obj14, rng):
    """A ball against a half space on a moving link has no bound on the
    plane's side (L = inf): with an influence distance it is still measured
    every tick (not given a NaN bound)."""
    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlantSceneGraph(builder, 0.0)
    Parser(plant).AddModelsFromString(PLANAR_ARM_URDF, "urdf")
    tip = plant.RegisterCollisionGeometry(
        plant.GetBodyByName("tip"), RigidTransform(), Sphere(TIP_R), "tip", FRICTION
    )
    floor = plant.RegisterCollisionGeometry(
        plant.GetBodyByName("link1"),
        RigidTransform([0, 0, -0.3]),
        HalfSpace(),
        "floor",
        FRICTION,
    )
    plant.Finalize()
    row = SceneDistanceBarrier(
        scene_graph=scene_graph,
        geometry_a=tip,
        geometry_b=floor,
        influence_distance_m=0.01,
    )
    block = _Block(plant, [row])
    full = _Block(plant, [dataclasses.replace(row, influence_distance_m=np.inf)])
    for q in np.repeat(rng.uniform(-1, 1, size=(3, 2)), 2, axis=0):  # still, too
        h, _ = block(q)
        assert block.block.evaluated.all() and h == full(q)[0]


def test_scene_barriers_passes_the_influence_distance(obj14):
    _, plant, scene_graph, arm = build(obj14[0], capsule=True, capsule_obstacle=True)
    with pytest.warns(UserWarning, match="iteratively"):
        rows = scene_barriers(
            plant,
            scene_graph,
            robot_instances=arm,
            distance_queries=True,
            influence_distance_m=0.2,
        )
    scene = [r for r in rows if isinstance(r, SceneDistanceBarrier)]
    assert scene and all(r.influence_distance_m == 0.2 for r in scene)
    with pytest.raises(ConfigurationError, match=r"influence_distance_m=0\.2 is for"):
        scene_barriers(
            plant, scene_graph, robot_instances=arm, influence_distance_m=0.2
        )
