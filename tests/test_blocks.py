"""The row blocks (barriers/blocks.py) against the per-row reference.

Every family's rows, computed at once with array operations, must equal the
rows computed one by one (``ptsf_drake.testing.reference_rows``: each row from
its own point's kinematics and the shape's ``fill_row``) to round-off, on
random states of Baxter's arm, for every shape, moving obstacles, joint
limits, a user's shape, an object with only ``bind_row``, margins and obstacle
parameters changed in a context.
"""

import numpy as np
import pytest
from pydrake.geometry import Box
from pydrake.math import RigidTransform, RotationMatrix

from ptsf_drake.barriers import (
    BoxBarrier,
    CapsuleBarrier,
    CylinderBarrier,
    JointLimitBarrier,
    MovingBarrier,
    MovingSphereBarrier,
    PlaneBarrier,
    PointBarrier,
    SphereBarrier,
    inflated,
)
from ptsf_drake.barriers.base import Barrier, GenericShapeRows
from ptsf_drake.barriers.blocks import _BY_ROW, BoundRows, PointRows, build_row_set
from ptsf_drake.barriers.polytope import ConvexPolytope, PolytopeBarrier
from ptsf_drake.barriers.self_collision import SelfCollisionBarrier, SelfCollisionRows
from ptsf_drake.barriers.smooth import _SCALAR_ROWS
from ptsf_drake.baxter.model import TOOL_FRAME, MakeBaxterPlant
from ptsf_drake.robot_terms import ControlPoint, RobotTerms
from ptsf_drake.safety_filter import SafetyFilter
from ptsf_drake.schedules import PrescribedTimeSchedule
from ptsf_drake.testing import reference_rows

POINTS = [
    ControlPoint(frame=TOOL_FRAME),
    ControlPoint(frame="right_hand", p_BQ_m=(0.0, 0.02, 0.05)),
    ControlPoint(frame="right_lower_forearm"),
    ControlPoint(frame="right_lower_forearm", p_BQ_m=(0.05, 0.0, 0.1)),
    ControlPoint(frame="right_upper_forearm", p_BQ_m=(0.0, 0.0, 0.135)),
]


def _rotation(rng):
    Q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    return Q * np.sign(np.linalg.det(Q))


class _Ellipsoid(Barrier):
    """A user's shape with only h, its derivatives and the distance."""

    def __init__(self, c, D):
        self.c, self.D, self.name = np.asarray(c), np.diag(D), "ellipsoid"

    def value(self, p):
        return float((p - self.c) @ self.D @ (p - self.c) - 1.0)

    def gradient(self, p):
        return 2.0 * self.D @ (p - self.c)

    def hessian(self, p):
        return 2.0 * self.D

    def distance(self, p):
        return self.value(p)


class _PairRow:
    """An object with only ``bind_row``: h = |p_a - p_b|^2 - r^2 of two points
    (both move; b = 2 (p_a - p_b)' (J_a - J_b))."""

    def __init__(self, a, b, r):
        self.a, self.b, self.r, self.label = a, b, r, "pair"

    def bind_row(self, plant, points):
        for cp in (self.a, self.b):
            if cp not in points:
                points.append(cp)
        ka, kb = points.index(self.a), points.index(self.b)
        r2 = self.r**2

        def fill_row(b, q, v, P, K):
            d = P[ka] - P[kb]
            Kd = K[ka] - K[kb]
            row = d @ Kd
            b[:] = 2.0 * row[:-2]
            jv = Kd[:, -1]
            return float(d @ d) - r2, 2.0 * row[-1], 2.0 * row[-2] + 2.0 * jv @ jv

        return fill_row


def _shapes(rng):
    """One or two obstacles of every shape, near the arm's workspace."""
    c = lambda: rng.uniform([0.4, -0.8, -0.2], [1.0, 0.2, 0.6])  # noqa: E731
    return [
        SphereBarrier(center_m=c(), radius_m=0.1, name="s0"),
        inflated(SphereBarrier(center_m=c(), radius_m=0.08, name="s1"), 0.04),
        PlaneBarrier(normal=rng.normal(size=3), offset_m=-0.3, name="table"),
        BoxBarrier(
            center_m=c(),
            half_extents_m=[0.1, 0.2, 0.15],
            R_WB=_rotation(rng),
            clearance_m=0.03,
            smoothing_m=0.02,
            name="box",
        ),
        CapsuleBarrier(start_m=c(), end_m=c(), radius_m=0.06, name="capsule"),
        CylinderBarrier(
            start_m=c(), end_m=c(), radius_m=0.07, clearance_m=0.02, name="cyl"
        ),
        _Ellipsoid(c(), [4.0, 9.0, 16.0]),
        # Two exact polytopes of different sizes (one block, padded).
        PolytopeBarrier(
            ConvexPolytope.FromShape(
                Box(0.2, 0.3, 0.25), RigidTransform(RotationMatrix(_rotation(rng)), c())
            ),
            0.05,
            name="hull_box",
        ),
        PolytopeBarrier(
            ConvexPolytope(
                c() + rng.normal(size=(4, 3)) * 0.1,
                [[0, 1, 2], [0, 1, 3], [0, 2, 3], [1, 2, 3]],
            ),
            name="tetra",
        ),
        MovingSphereBarrier(radius_m=0.1, name="ball"),
        MovingBarrier(
            shape=BoxBarrier(center_m=np.zeros(3), half_extents_m=[0.1, 0.1, 0.1]),
            name="crate",
        ),
    ]


def _barriers(rng, plant):
    """Every shape on every point, interleaved with joint limits and pair rows,
    so that a block's rows are not consecutive."""
    out = []
    for shape in _shapes(rng):
        for cp in POINTS:
            out.append(PointBarrier(barrier=shape, point=cp))
        if len(out) % 2:
            out.append(JointLimitBarrier(joint="right_e1", side="lower", limit=-0.1))
    out.insert(3, _PairRow(POINTS[0], POINTS[4], 0.1))
    out.insert(17, JointLimitBarrier(joint="right_w1", side="upper", limit=1.2))
    # Self-collision pairs (both points move; reference: their bind_row).
    out.insert(
        9, SelfCollisionBarrier(point_a=POINTS[0], point_b=POINTS[2], radius_m=0.1)
    )
    out.append(
        SelfCollisionBarrier(point_a=POINTS[4], point_b=POINTS[1], radius_m=0.12)
    )
    return out


def _states(plant, rng, count):
    lo, hi = plant.GetPositionLowerLimits(), plant.GetPositionUpperLimits()
    for _ in range(count):
        yield rng.uniform(lo, hi), rng.normal(scale=1.5, size=lo.size)


def _close(got, want, rel=1e-12):
    """Equal to round-off: ``|got - want| <= rel * max|want|`` (the data's scale)."""
    scale = max(np.abs(want).max(), 1e-300)
    assert np.abs(got - want).max() <= rel * scale, np.abs(got - want).max() / scale


@pytest.fixture(scope="module")
def plant():
    return MakeBaxterPlant()


def test_every_block_equals_the_reference_rows_on_random_states(plant):
    rng = np.random.default_rng(17)
    barriers = _barriers(rng, plant)
    rows = build_row_set(plant, barriers)
    families = {type(b) for b in rows.blocks}
    # sphere (two obstacles), plane, box, capsule, cylinder, the user shape, the
    # polytopes, the moving sphere and the moving box; the joint limits; the
    # self-collision rows; the bind_row-only pair rows.
    assert families >= {PointRows, BoundRows, SelfCollisionRows}
    assert len(rows.blocks) == 12
    terms = RobotTerms(plant, rows.points)
    m, n = len(barriers), plant.num_velocities()
    for q, v in _states(plant, rng, 20):
        motions = {name: rng.normal(size=9) for name in rows.inputs}
        for name, value in motions.items():
            rows.inputs[name][:] = value
        A, h, hdot, drift = np.full((m, n), np.nan), *np.full((3, m), np.nan)
        rows.fill(terms.Update(q, v, dynamics=False), q, v, A, h, hdot, drift)
        want = reference_rows(plant, barriers, q, v, motions)
        for got, ref in zip((A, h, hdot, drift), want, strict=True):
            _close(got, ref)


def test_shape_blocks_equal_each_shapes_row_in_its_smoothing_band():
    """Each family's kernel against the shape's own row at points on both
    sides of its surface (within twice the smoothing), where the smooth
    shapes switch between their branches."""
    rng = np.random.default_rng(4)
    for shape in _shapes(rng)[:7]:
        N, n = 400, 7
        # Points around the surface: from the shape's centre outwards.
        centre = getattr(shape, "center_m", None)
        if centre is None:
            centre = (
                0.5 * (shape.start_m + shape.end_m)
                if hasattr(shape, "start_m")
                else getattr(shape, "c", np.zeros(3))
            )
        p = centre + rng.normal(scale=0.15, size=(N, 3))
        K = np.asfortranarray(rng.normal(size=(N, 3, n + 2)))
        b = np.zeros((N, n))
        h, hdot, drift = type(shape).block_type([shape] * N).evaluate(p, K, b)
        for i in range(N):
            bi = np.zeros(n)
            want = shape.fill_row(bi, p[i], np.asfortranarray(K[i]))
            _close(np.concatenate([b[i], [h[i], hdot[i], drift[i]]]), np.r_[bi, want])


def test_the_box_blocks_paths_are_bit_for_bit_the_same_rows():
    """A box block evaluates few rows on Python floats, many with arrays
    (only the outer branch when no coordinate is within delta of a face):
    the same rows bit for bit, for aligned and rotated boxes, and each the
    box's own row to round-off."""
    rng = np.random.default_rng(9)
    n = 7
    for R in (None, _rotation(rng)):
        box = BoxBarrier(
            center_m=[0.5, -0.2, 0.1],
            half_extents_m=[0.2, 0.1, 0.3],
            R_WB=R,
            clearance_m=0.03,
            smoothing_m=0.02,
        )
        # Every coordinate at least 2 delta from a face (the outer branch),
        # then one point within delta of one (the middle one).
        x = rng.uniform(0.05, 0.5, size=(40, 3)) * rng.choice([-1, 1], (40, 3))
        x = np.where(np.abs(np.abs(x) - box.half_extents_m) < 0.04, 0.6, x)
        band = box.half_extents_m + np.array([0.005, -0.6, 0.3])
        p = box.center_m + np.vstack([x, band]) @ box.R_WB.T
        K = np.asfortranarray(rng.normal(size=(41, 3, n + 2)))
        outs, few = [], _SCALAR_ROWS
        for N in (few, 40, 41):  # Python floats, outer branch, every branch
            b = np.zeros((N, n))
            h, hdot, drift = BoxBarrier.block_type([box] * N).evaluate(p[:N], K[:N], b)
            outs.append(np.column_stack([b, h, hdot, drift])[:few])
        assert np.array_equal(outs[0], outs[1]) and np.array_equal(outs[0], outs[2])
        for i in range(few):
            bi = np.zeros(n)
            want = box.fill_row(bi, p[i], np.asfortranarray(K[i]))
            _close(outs[0][i], np.r_[bi, want])
        b = np.zeros((1, n))
        h, _, _ = BoxBarrier.block_type([box]).evaluate(p[40:], K[40:], b)
        bi = np.zeros(n)
        want = box.fill_row(bi, p[40], np.asfortranarray(K[40]))
        _close(np.r_[b[0], h], np.r_[bi, want[0]])


def test_the_papers_shapes_rows_are_bit_for_bit_a_single_rows():
    """The sphere and plane blocks compute each row exactly as the shape's
    ``fill_row`` does (the paper's runs stay identical)."""
    plant = MakeBaxterPlant()
    rng = np.random.default_rng(5)
    shapes = [
        SphereBarrier(center_m=[0.7, -0.4, 0.2], radius_m=0.15),
        PlaneBarrier(normal=[0, 0, 1], offset_m=-0.2),
    ]
    barriers = [PointBarrier(barrier=s, point=POINTS[0]) for s in shapes]
    rows = build_row_set(plant, barriers)
    terms = RobotTerms(plant, rows.points)
    for q, v in _states(plant, rng, 50):
        A, out = np.zeros((2, 7)), np.zeros((3, 2))
        terms.Update(q, v, dynamics=False)
        rows.fill(terms, q, v, A, *out)
        # The stacked arrays the blocks read (views, in their memory layout).
        J, Jdot_v, p = terms.J[0], terms.Jdot_v[0], terms.P[0]
        K = np.zeros((3, 9), order="F")
        K[:, :7], K[:, 7], K[:, 8] = J, Jdot_v, np.dot(J, v)
        for i, shape in enumerate(shapes):
            b = np.zeros(7)
            assert np.array_equal(shape.fill_row(b, p.copy(), K), out[:, i])
            assert np.array_equal(b, A[i])


def test_the_papers_shapes_kernels_are_bit_for_bit_each_rows():
    """Blocks of more rows than ``_BY_ROW`` (the kernel's array operations)
    compute each sphere and plane row exactly as ``fill_row`` does, so the
    row-by-row threshold can move without changing a run."""
    plant = MakeBaxterPlant()
    rng = np.random.default_rng(6)
    shapes = [
        SphereBarrier(center_m=[0.7, -0.4, 0.2], radius_m=0.15),
        PlaneBarrier(normal=[0, 0, 1], offset_m=-0.2),
    ]
    points = POINTS[: _BY_ROW + 1]
    barriers = [PointBarrier(barrier=s, point=p) for s in shapes for p in points]
    rows = build_row_set(plant, barriers)
    assert all(block._by_row is None for block in rows.blocks)
    terms = RobotTerms(plant, rows.points)
    m = len(barriers)
    for q, v in _states(plant, rng, 30):
        A, out = np.zeros((m, 7)), np.zeros((3, m))
        terms.Update(q, v, dynamics=False)
        rows.fill(terms, q, v, A, *out)
        for i, barrier in enumerate(barriers):
            k = rows.points.index(barrier.point)
            b = np.zeros(7)
            row = barrier.barrier.fill_row(b, terms.P[k].copy(), terms.K[k])
            assert np.array_equal(row, out[:, i]) and np.array_equal(b, A[i])


def test_a_subclass_redefining_h_gets_the_generic_block():
    class Shifted(SphereBarrier):
        def value(self, p):
            return super().value(p) + 0.25

    class Named(SphereBarrier):
        name = "named"

    assert Shifted.block_type is GenericShapeRows
    assert Named.block_type is SphereBarrier.block_type


def test_a_context_with_changed_obstacles_and_a_margin_gives_the_reference_rows(
    plant,
):
    """SetObstacleParameters rebuilds the context's blocks; CalcRows then
    gives the reference rows of the new geometry, with the gains (eq. 23)
    and the margin ``eps ||b_i||``."""
    rng = np.random.default_rng(23)
    shapes = _shapes(rng)
    fixed = MovingBarrier | _Ellipsoid | PolytopeBarrier  # no parameters
    statics = [s for s in shapes if not isinstance(s, fixed)]
    barriers = [PointBarrier(barrier=s, point=cp) for s in statics for cp in POINTS]
    schedule = PrescribedTimeSchedule(T=2.0, c=1.5, mu2_max=1e3)
    eps = 0.3
    sf = SafetyFilter(
        plant=plant, barriers=barriers, schedule=schedule, margin_rad_s2=eps
    )
    context = sf.CreateDefaultContext()
    sf.SetObstacleParameters(context, "s0", center_m=[0.2, -0.3, 0.4], radius_m=0.2)
    sf.SetObstacleParameters(context, "box", half_extents_m=[0.05, 0.3, 0.1])
    moved = [
        item.with_parameters(
            item.barrier.parameter_vector(
                sf.GetObstacleParameters(context, item.barrier.name)
            )
        )
        for item in barriers
    ]
    for q, v in _states(plant, rng, 10):
        t = rng.uniform(0.0, 1.9)
        A, a, h, hdot = sf.CalcRows(t, q, v, context)
        A0, h0, hdot0, drift0 = reference_rows(plant, moved, q, v)
        k1, k0 = schedule.gains(t)
        a0 = -drift0 - k1 * hdot0 - k0 * h0 + eps * np.linalg.norm(A0, axis=1)
        for got, ref in ((A, A0), (h, h0), (hdot, hdot0), (a, a0)):
            _close(got, ref, rel=1e-11)
        assert not np.allclose(h, reference_rows(plant, barriers, q, v)[1])


def test_robot_terms_points_are_copies_the_next_update_leaves_alone():
    """``points`` is a snapshot: a list of them over several states holds each
    state's kinematics (the stacked P, J are overwritten in place)."""
    plant = MakeBaxterPlant()
    terms = RobotTerms(plant, POINTS[:2])
    rng = np.random.default_rng(3)
    states = list(_states(plant, rng, 3))
    snapshots = [terms.Update(q, v, dynamics=False).points for q, v in states]
    fresh = RobotTerms(plant, POINTS[:2])
    for (q, v), points in zip(states, snapshots, strict=True):
        fresh.Update(q, v, dynamics=False)
        for k, point in enumerate(points):
            np.testing.assert_array_equal(point.p, fresh.P[k])
            np.testing.assert_array_equal(point.J, fresh.J[k])
            np.testing.assert_array_equal(point.Jdot_v, fresh.Jdot_v[k])


def test_h_from_the_points_positions_alone_is_bit_for_bit_the_filled_h(plant):
    """``RowSet.values`` after ``RobotTerms.UpdatePositions`` (the servo's
    h at the measured arm: Jacobians stale, from another state) gives the h
    of a full fill at v = 0 bit for bit, for every point-shape family, a
    moving obstacle and a block of two rows filled row by row."""
    rng = np.random.default_rng(23)
    every = [
        PointBarrier(barrier=shape, point=cp) for shape in _shapes(rng) for cp in POINTS
    ]
    lone = SphereBarrier(center_m=[0.7, -0.3, 0.2], radius_m=0.05, name="lone")
    pair = [PointBarrier(barrier=lone, point=cp) for cp in POINTS[:2]]
    limit = JointLimitBarrier(joint="right_e1", side="lower", limit=-0.1)
    assert not build_row_set(plant, [*pair, limit]).positions_only
    for barriers in (every, pair):
        rows = build_row_set(plant, barriers)
        assert rows.positions_only
        by_row = [b._by_row is not None for b in rows.blocks]
        assert by_row == [barriers is pair] * len(by_row)
        terms, full = RobotTerms(plant, rows.points), RobotTerms(plant, rows.points)
        m, n = len(barriers), plant.num_velocities()
        zero = np.zeros(n)
        for (q, _v), (q_stale, v_stale) in zip(
            _states(plant, rng, 10), _states(plant, rng, 10), strict=True
        ):
            for name in rows.inputs:
                rows.inputs[name][:] = rng.normal(size=9)
            terms.Update(q_stale, v_stale, dynamics=False)
            h = np.full(m, np.nan)
            rows.values(terms.UpdatePositions(q), q, np.zeros((m, n)), h)
            A, want, hdot, drift = np.zeros((m, n)), *np.full((3, m), np.nan)
            kin = full.Update(q, zero, dynamics=False, bias_acceleration=False)
            rows.fill(kin, q, zero, A, want, hdot, drift)
            np.testing.assert_array_equal(terms.P, kin.P)
            np.testing.assert_array_equal(h, want)
