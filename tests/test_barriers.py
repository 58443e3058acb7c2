"""Barrier shapes: derivatives, convexity, smoothness, the documented bounds,
and the row each shape gives.

Every shape is checked against central finite differences (gradient from h,
Hessian from the gradient), for a PSD Hessian and midpoint convexity, for a C2
junction where the smoothing spline changes piece, and for the bounds its
docstring states between the zero set of h and the exact distance, with the
exact distance itself (to the guarded surface: the shape grown by its
clearance and by ``inflated``) checked against Drake's signed-distance query
for every shape, grown or not. Each shape's row (its closed form where it has
one) equals the generic row built from value, gradient and Hessian, on random
states of two robots; growing a shape moves its zero set and its distance out
by the growth.
"""

import math

import numpy as np
import pytest
from conftest import make_planar_arm
from pydrake.geometry import (
    Box,
    Capsule,
    Cylinder,
    GeometryInstance,
    HalfSpace,
    ProximityProperties,
    SceneGraph,
    Sphere,
)
from pydrake.math import RigidTransform, RollPitchYaw, RotationMatrix

from ptsf_drake.barriers import (
    Barrier,
    BoxBarrier,
    CapsuleBarrier,
    CylinderBarrier,
    PlaneBarrier,
    SphereBarrier,
    inflated,
    motion_matrix,
    smooth_square,
)
from ptsf_drake.baxter.model import TOOL_FRAME, MakeBaxterPlant
from ptsf_drake.errors import ConfigurationError
from ptsf_drake.robot_terms import ControlPoint, RobotTerms

R_TILT = RollPitchYaw(0.3, -0.5, 0.9).ToRotationMatrix()


def _box_aa():
    return BoxBarrier(center_m=[0.5, -0.2, 0.1], half_extents_m=[0.1, 0.2, 0.05])


def _box_tilted():
    return BoxBarrier(
        center_m=[0.2, 0.1, -0.3],
        half_extents_m=[0.15, 0.05, 0.1],
        R_WB=R_TILT,
        clearance_m=0.03,
        smoothing_m=0.02,
    )


def _capsule():
    return CapsuleBarrier(
        start_m=[0.1, 0.2, 0.0],
        end_m=[0.4, -0.1, 0.3],
        radius_m=0.07,
        smoothing_m=0.02,
    )


def _cylinder():
    return CylinderBarrier(
        start_m=[0.0, 0.0, -0.2],
        end_m=[0.1, 0.3, 0.2],
        radius_m=0.08,
        clearance_m=0.02,
        smoothing_m=0.015,
    )


SHAPES = {
    "box": _box_aa,
    "box_tilted": _box_tilted,
    "capsule": _capsule,
    "cylinder": _cylinder,
    "sphere": lambda: SphereBarrier(center_m=[0.1, 0.2, 0.3], radius_m=0.1),
    "plane": lambda: PlaneBarrier(normal=[0.2, 0.1, 1.0], offset_m=-0.05),
}
SMOOTH = ("box", "box_tilted", "capsule", "cylinder")
# Documented safe-set bounds: h >= 0 implies distance >= lo; distance >= hi
# implies h >= 0 (distance to the guarded surface: the shape grown by its
# clearance r, which the shape's own distance exceeds by r).
BOUNDS = {
    "box": lambda b: (0.0, b.smoothing_m),
    "box_tilted": lambda b: (
        0.0,
        math.hypot(b.clearance_m, b.smoothing_m) - b.clearance_m,
    ),
    "capsule": lambda b: (
        0.0,
        math.sqrt(b.radius_m**2 + b.smoothing_m**2 / 3) - b.radius_m,
    ),
    "cylinder": lambda b: (
        0.0,
        math.sqrt(b.clearance_m**2 + 2 * b.smoothing_m**2 / 3) - b.clearance_m,
    ),
}


def _centre(b) -> np.ndarray:
    if hasattr(b, "start_m"):
        return 0.5 * (b.start_m + b.end_m)
    return getattr(b, "center_m", np.zeros(3))


def _samples(b, n=400, seed=0) -> np.ndarray:
    """Points in a shell around the shape, dense near its surface and features."""
    rng = np.random.default_rng(seed)
    c = _centre(b)
    pts = c + rng.uniform(-0.35, 0.35, size=(n, 3))
    near = [p for p in pts if abs(b.distance(p)) < 0.05]
    return np.array(list(pts) + near)


def _fd_gradient(b, p, eps=1e-6):
    return np.array(
        [(b.value(p + eps * e) - b.value(p - eps * e)) / (2 * eps) for e in np.eye(3)]
    )


def _fd_hessian(b, p, eps=1e-6):
    cols = [
        (b.gradient(p + eps * e) - b.gradient(p - eps * e)) / (2 * eps)
        for e in np.eye(3)
    ]
    return np.array(cols).T


@pytest.mark.parametrize("name", sorted(SHAPES))
def test_gradient_and_hessian_match_finite_differences(name):
    dut = SHAPES[name]()
    for p in _samples(dut):
        g = dut.gradient(p)
        assert g.shape == (3,)
        np.testing.assert_allclose(g, _fd_gradient(dut, p), rtol=1e-6, atol=1e-8)
        H = dut.hessian(p)
        assert H.shape == (3, 3)
        np.testing.assert_allclose(H, _fd_hessian(dut, p), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("name", sorted(SHAPES))
def test_hessian_is_symmetric_psd_and_h_is_convex(name):
    dut = SHAPES[name]()
    pts = _samples(dut, seed=1)
    for p in pts:
        H = dut.hessian(p)
        np.testing.assert_allclose(H, H.T, atol=1e-12)
        assert np.linalg.eigvalsh(H).min() >= -1e-12
    rng = np.random.default_rng(2)
    for _ in range(300):
        x, y = pts[rng.integers(len(pts), size=2)]
        mid = dut.value(0.5 * (x + y))
        assert mid <= 0.5 * (dut.value(x) + dut.value(y)) + 1e-12


def test_smooth_square_is_c2_convex_and_bounded():
    d = 0.01
    for s0 in (-d, d):  # the spline's junctions
        below, above = smooth_square(s0 - 1e-12, d), smooth_square(s0 + 1e-12, d)
        np.testing.assert_allclose(below, above, atol=1e-9)
    s = np.linspace(-3 * d, 3 * d, 2001)
    psi = np.array([smooth_square(x, d) for x in s])
    exact = np.maximum(s, 0.0) ** 2
    assert np.all(psi[:, 2] >= 0) and np.all(np.diff(psi[:, 0]) >= 0)
    assert np.all(psi[:, 0] >= exact - 1e-15)
    assert np.all(psi[:, 0] <= exact + d * d / 3 + 1e-15)
    np.testing.assert_allclose(psi[s >= d, 0], exact[s >= d] + d * d / 3)


def _spline_arguments(b):
    """Each ``s`` given to psi_delta, as (s(p), ds/dp(p)): the box's ``+-x_k -
    a_k``, the capsule's ``t - L`` and ``-t``, the cylinder's ``rho - R`` and
    ``+-t - L/2`` (t from the middle)."""
    if isinstance(b, BoxBarrier):
        R, c, a = b.R_WB, b.center_m, b.half_extents_m
        return [
            (
                lambda p, k=k, sg=sg: sg * R[:, k] @ (p - c) - a[k],
                lambda p, k=k, sg=sg: sg * R[:, k],
            )
            for k in range(3)
            for sg in (1.0, -1.0)
        ]
    u, p0, L = b.axis, b.start_m, b.length_m
    if isinstance(b, CapsuleBarrier):
        return [
            (lambda p: u @ (p - p0) - L, lambda p: u),
            (lambda p: -u @ (p - p0), lambda p: -u),
        ]

    def radial(p):
        r = p - p0
        return r - (u @ r) * u

    return [
        (
            lambda p: np.linalg.norm(radial(p)) - b.radius_m,
            lambda p: radial(p) / np.linalg.norm(radial(p)),
        )
    ] + [
        (lambda p, sg=sg: sg * (u @ (p - p0) - L / 2) - L / 2, lambda p, sg=sg: sg * u)
        for sg in (1.0, -1.0)
    ]


@pytest.mark.parametrize("name", SMOOTH)
def test_hessian_is_continuous_at_the_spline_junctions(name):
    """C2: on each side of every surface where a psi_delta changes piece (its
    argument s at -delta and +delta) and where the exact squared distance's
    Hessian jumps (s = 0: a face meets an edge, the side a cap), 1e-7 apart,
    the Hessians differ by O(1e-7 / delta), not by the exact distance's jump
    of ~2."""
    dut = SHAPES[name]()
    delta, step = dut.smoothing_m, 1e-7
    rng = np.random.default_rng(3)
    worst, count = 0.0, 0
    for s, grad in _spline_arguments(dut):
        for level in (-delta, 0.0, delta):
            for p in _samples(dut, n=60, seed=int(rng.integers(1 << 30))):
                # Onto the surface s = level (one Newton step: s is affine
                # along its gradient), then 1e-7 across it.
                g = grad(p)
                p = p - (s(p) - level) * g / (g @ g)
                n = grad(p) / np.linalg.norm(grad(p))
                assert abs(s(p) - level) < 1e-12
                jump = dut.hessian(p + 0.5 * step * n) - dut.hessian(p - 0.5 * step * n)
                worst = max(worst, np.abs(jump).max())
                count += 1
    assert count > 300
    assert worst < 100 * step / delta  # psi''' = 1 / delta; the rest is smooth


@pytest.mark.parametrize("name", SMOOTH)
def test_zero_set_lies_between_the_documented_distances(name):
    dut = SHAPES[name]()
    lo, hi = BOUNDS[name](dut)
    rng = np.random.default_rng(5)
    c = _centre(dut)
    pts = c + rng.uniform(-0.4, 0.4, size=(20000, 3))
    d = np.array([dut.distance(p) for p in pts])
    h = np.array([dut.value(p) for p in pts])
    assert np.all(d[h >= 0] >= lo - 1e-12), "a safe point is closer than documented"
    assert np.all(h[d >= hi] >= -1e-12), "a far point is not safe"
    assert np.all(h[d <= 0] < 0), "a point of the obstacle is safe"
    # The band is really used: points inside it exist on both sides.
    band = (d > lo) & (d < hi)
    assert band.any()


def _drake_distance(shape, X_WG):
    sg = SceneGraph()
    source = sg.RegisterSource("test")
    gid = sg.RegisterAnchoredGeometry(source, GeometryInstance(X_WG, shape, "g"))
    sg.AssignRole(source, gid, ProximityProperties())
    context = sg.CreateDefaultContext()
    query = sg.get_query_output_port().Eval(context)

    def distance(p, _keep_alive=(sg, context)):
        # The query object refers to the context and the system: keep them.
        return query.ComputeSignedDistanceToPoint(p)[0].distance

    return distance


def _along(start, end):
    """A transform at the segment's midpoint with z along the segment."""
    z = (end - start) / np.linalg.norm(end - start)
    return RigidTransform(RotationMatrix.MakeFromOneVector(z, 2), 0.5 * (start + end))


def _scene_graph_distance(grown):
    """SceneGraph's signed distance to the surface ``grown`` guards: to the
    grown shape itself (a ball, a capsule, a half space: Drake shapes), or,
    for a box or cylinder grown by its clearance r (no Drake shape), to the
    box or cylinder minus r (exact: they are convex)."""
    if isinstance(grown, SphereBarrier):
        return _drake_distance(Sphere(grown.radius_m), RigidTransform(grown.center_m))
    if isinstance(grown, PlaneBarrier):
        X_WG = HalfSpace.MakePose(grown.normal, grown.offset_m * grown.normal)
        return _drake_distance(HalfSpace(), RigidTransform(X_WG))
    if isinstance(grown, CapsuleBarrier):
        return _drake_distance(
            Capsule(grown.radius_m, grown.length_m), _along(grown.start_m, grown.end_m)
        )
    if isinstance(grown, BoxBarrier):
        shape = _drake_distance(
            Box(*(2 * grown.half_extents_m)),
            RigidTransform(RotationMatrix(grown.R_WB), grown.center_m),
        )
    else:
        shape = _drake_distance(
            Cylinder(grown.radius_m, grown.length_m), _along(grown.start_m, grown.end_m)
        )
    return lambda p: shape(p) - grown.clearance_m


@pytest.mark.parametrize("growth_m", [0.0, 0.03], ids=["as_built", "inflated"])
@pytest.mark.parametrize("name", sorted(SHAPES))
def test_distance_is_scene_graphs_to_the_guarded_surface(name, growth_m):
    """``distance`` of every shape, as built (the box and cylinder with their
    clearances) and inflated: SceneGraph's signed distance to the grown shape,
    inside and out, near the surface and its features; and inflating by r
    takes exactly r off it."""
    dut = SHAPES[name]()
    grown = inflated(dut, growth_m)
    drake = _scene_graph_distance(grown)
    pts = _samples(grown, n=200, seed=6)
    d = np.array([grown.distance(p) for p in pts])
    ref = np.array([drake(p) for p in pts])
    assert (d < 0).any() and (d > 0).any()
    np.testing.assert_allclose(d, ref, rtol=0, atol=1e-9)
    shrunk = np.array([dut.distance(p) for p in pts]) - growth_m
    np.testing.assert_allclose(d, shrunk, rtol=0, atol=1e-12)


def test_tilted_box_is_the_rotated_axis_aligned_box():
    aligned = BoxBarrier(
        center_m=[0, 0, 0],
        half_extents_m=[0.15, 0.05, 0.1],
        clearance_m=0.03,
        smoothing_m=0.02,
    )
    tilted = _box_tilted()
    R = R_TILT.matrix()
    for x in np.random.default_rng(7).uniform(-0.3, 0.3, size=(50, 3)):
        p = tilted.center_m + R @ x
        assert tilted.value(p) == pytest.approx(aligned.value(x), abs=1e-14)
        np.testing.assert_allclose(
            tilted.gradient(p), R @ aligned.gradient(x), atol=1e-12
        )


@pytest.mark.parametrize(
    "make, match",
    [
        (
            lambda: BoxBarrier(center_m=[0, 0, 0], half_extents_m=[0.1, 0.0, 0.1]),
            "half_extents_m",
        ),
        (
            lambda: BoxBarrier(
                center_m=[0, 0, 0], half_extents_m=[0.1] * 3, smoothing_m=0.2
            ),
            r"smoothing_m=0\.2 must be in \(0, 0\.1\)",
        ),
        (
            lambda: BoxBarrier(
                center_m=[0, 0, 0], half_extents_m=[0.1] * 3, R_WB=2 * np.eye(3)
            ),
            "proper rotation",
        ),
        (
            lambda: BoxBarrier(
                center_m=[0, 0, 0], half_extents_m=[0.1] * 3, clearance_m=-1
            ),
            "clearance_m=-1",
        ),
        (
            lambda: CapsuleBarrier(start_m=[0, 0, 0], end_m=[0, 0, 0], radius_m=0.1),
            "must differ",
        ),
        (
            lambda: CapsuleBarrier(start_m=[0, 0, 0], end_m=[0, 0, 0.01], radius_m=0.1),
            "half the capsule's length",
        ),
        (
            lambda: CylinderBarrier(start_m=[0, 0, 0], end_m=[0, 0, 1], radius_m=0.01),
            "smaller of the radius",
        ),
        (
            lambda: CylinderBarrier(start_m=[0, 0, 0], end_m=[0, 0, 1], radius_m=-1),
            "radius_m=-1",
        ),
    ],
)
def test_bad_parameters_are_named(make, match):
    with pytest.raises(ConfigurationError, match=match):
        make()


# ---- the row of a shape on a control point (barriers/base.py) ---------------


class _UserShape(Barrier):
    """A user's shape, defining only h, its derivatives and the distance: an
    ellipsoid ``(p - c)' D (p - c) - 1`` (not a sphere, so H != 2 I)."""

    def __init__(self):
        self.c, self.D = np.array([0.3, -0.1, 0.4]), np.diag([4.0, 9.0, 16.0])

    def value(self, p):
        return float((p - self.c) @ self.D @ (p - self.c) - 1.0)

    def gradient(self, p):
        return 2.0 * self.D @ (p - self.c)

    def hessian(self, p):
        return 2.0 * self.D

    def distance(self, p):
        return self.value(p)  # not a distance; unused here


ROW_SHAPES = {**SHAPES, "user": _UserShape}


def _robot_motions(robot, n_states=25, seed=8):
    """(p, K) of a control point at random states of the planar arm (its tip)
    or of Baxter (its tool), positions within the joint limits."""
    if robot == "planar":
        plant, point = make_planar_arm(), ControlPoint(frame="tip")
    else:
        plant, point = MakeBaxterPlant(), ControlPoint(frame=TOOL_FRAME)
    terms = RobotTerms(plant, [point])
    rng = np.random.default_rng(seed)
    lo, hi = plant.GetPositionLowerLimits(), plant.GetPositionUpperLimits()
    for _ in range(n_states):
        q, v = rng.uniform(lo, hi), rng.normal(scale=1.5, size=lo.size)
        kin = terms.Update(q, v, dynamics=False).points[0]
        yield kin.p, motion_matrix(kin.J, kin.Jdot_v, v)


@pytest.fixture(scope="module", params=["planar", "baxter"])
def motions(request):
    return list(_robot_motions(request.param))


@pytest.mark.parametrize("name", sorted(ROW_SHAPES))
def test_each_shapes_row_equals_the_generic_row(name, motions):
    """``fill_row`` (a closed form for spheres and planes) equals the row from
    value, gradient and Hessian (``Barrier.fill_row``) to 1e-12 relative."""
    dut = ROW_SHAPES[name]()
    for p, K in motions:
        fast, generic = np.zeros(K.shape[1] - 2), np.zeros(K.shape[1] - 2)
        fast_terms = dut.fill_row(fast, p, K)
        generic_terms = Barrier.fill_row(dut, generic, p, K)
        got = np.concatenate([fast, fast_terms])
        want = np.concatenate([generic, generic_terms])
        assert np.abs(got - want).max() <= 1e-12 * np.abs(want).max()


@pytest.mark.parametrize("name", sorted(ROW_SHAPES))
def test_generic_row_is_the_chain_rule(name, motions):
    """The generic row against its definition: b = dh/dp J, hdot = dh/dp J v,
    hddot_drift = v'J'HJv + dh/dp Jdot v, each product formed separately."""
    dut = ROW_SHAPES[name]()
    for p, K in motions:
        J, Jdot_v, Jv = K[:, :-2], K[:, -2], K[:, -1]
        g, H = dut.gradient(p), dut.hessian(p)
        b = np.zeros(J.shape[1])
        h, hdot, drift = Barrier.fill_row(dut, b, p, K)
        np.testing.assert_allclose(b, g @ J, rtol=1e-12, atol=1e-14)
        assert h == dut.value(p)
        assert hdot == pytest.approx(g @ Jv, rel=1e-12, abs=1e-14)
        assert drift == pytest.approx(Jv @ H @ Jv + g @ Jdot_v, rel=1e-12, abs=1e-13)


def test_a_subclass_redefining_h_gets_the_generic_row():
    """A parent's closed form never describes another h."""

    class Shifted(SphereBarrier):
        def value(self, p):
            return super().value(p) + 0.25

    class Named(SphereBarrier):
        name = "named"

    K = motion_matrix(np.arange(6.0).reshape(3, 2), np.ones(3), np.array([0.5, -1.0]))
    p = np.array([0.4, 0.1, 0.2])
    b = np.zeros(2)
    args = dict(center_m=[0.1, 0.2, 0.3], radius_m=0.1)
    assert Shifted(**args).fill_row(b, p, K)[0] == Shifted(**args).value(p)
    assert Named.fill_row is SphereBarrier.fill_row


@pytest.mark.parametrize("name", sorted(SHAPES))
def test_inflated_moves_the_safe_set_out_by_the_growth(name):
    dut = SHAPES[name]()
    r = 0.03
    grown = inflated(dut, r)
    assert type(grown) is type(dut) and grown.name == dut.name
    assert inflated(dut, 0.0) is dut
    pts = _samples(dut, n=2000, seed=9)
    safe = np.array([grown.value(p) >= 0 for p in pts])
    d = np.array([dut.distance(p) for p in pts])
    assert safe.any() and (~safe).any()
    assert np.all(d[safe] >= r - 1e-12)  # h_grown >= 0: farther than r
    d_grown = np.array([grown.distance(p) for p in pts])
    assert np.all(d_grown[safe] >= -1e-12)  # outside the grown surface
    with pytest.raises(ConfigurationError, match=r"radius_m=-0\.1 must be >= 0"):
        dut.inflated(-0.1)


def test_a_shape_without_inflated_says_so():
    with pytest.raises(ConfigurationError, match="_UserShape does not define inflated"):
        inflated(_UserShape(), 0.1)
    user = _UserShape()
    assert inflated(user, 0.0) is user


# ---- the shapes in the Baxter study (Scenario.boxes, .capsules) -------------

BOX_AND_POLE = {
    "boxes": [
        {
            "center_m": [0.66, -0.48, 0.12],
            "half_extents_m": [0.06, 0.06, 0.06],
            "rpy_rad": [0.0, 0.0, 0.5],
            "clearance_m": 0.01,
        },
    ],
    "capsules": [
        {
            "start_m": [0.74, -0.30, -0.05],
            "end_m": [0.74, -0.30, 0.10],
            "radius_m": 0.04,
        },
    ],
}


@pytest.fixture(scope="module")
def shape_runs(tmp_path_factory):
    """The study with a tilted box and a short pole on the tool's path, from YAML."""
    from ptsf_drake.baxter.diagram import make_obstacles
    from ptsf_drake.baxter.metrics import summarize
    from ptsf_drake.baxter.scenario import (
        BoxSpec,
        CapsuleSpec,
        Scenario,
        load_scenario,
        save_scenario,
    )
    from ptsf_drake.baxter.simulation import simulate
    from ptsf_drake.baxter.whole_arm import point_distances

    out = {}
    for name in ("none", "ptsf", "esf"):
        path = tmp_path_factory.mktemp("s") / "scenario.yaml"
        written = Scenario(
            filter=name,
            spheres=[],
            boxes=[BoxSpec(**b) for b in BOX_AND_POLE["boxes"]],
            capsules=[CapsuleSpec(**c) for c in BOX_AND_POLE["capsules"]],
        )
        save_scenario(written, path)
        assert "capsules:" in path.read_text()
        scenario = load_scenario(path)
        log = simulate(scenario)
        obstacles = make_obstacles(scenario)
        d = {
            ob.name: float(
                point_distances(log, scenario.control_points, obstacles=[ob]).min()
            )
            for ob in obstacles
        }
        out[name] = (scenario, summarize(log), d)
    return out


@pytest.mark.slow
def test_yaml_shapes_become_the_documented_barriers(shape_runs):
    scenario, _, d = shape_runs["ptsf"]
    assert list(d) == ["plane0", "box0", "capsule0"]
    assert scenario.boxes[0].rpy_rad == [0.0, 0.0, 0.5]


@pytest.mark.slow
def test_nominal_goes_into_the_box_and_the_pole(shape_runs):
    _, _, d = shape_runs["none"]
    assert d["box0"] < -0.005 and d["capsule0"] < -0.005


@pytest.mark.slow
@pytest.mark.parametrize("name", ["ptsf", "esf"])
def test_filters_keep_the_tool_out_and_finish_the_task(shape_runs, name):
    scenario, summary, d = shape_runs[name]
    # The box's guarded set keeps its clearance: distance (to the box grown by
    # its clearance, the guarded surface) >= 0 (documented).
    assert scenario.boxes[0].clearance_m > 0
    assert d["box0"] >= -5e-4
    assert d["capsule0"] >= -5e-4
    assert summary["qp_failures"] == 0
    assert summary["final_table_gap_m"] <= 3e-3
    assert summary["final_tool_error_m"] <= 3e-3
